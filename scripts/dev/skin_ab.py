#!/usr/bin/env python
"""Step time of a moving fluid (the `bench sph` dam break) with a fixed Verlet skin against
``sph.skin: auto``, interleaved in one process (one thread, eager).

    python scripts/dev/skin_ab.py [SIDE ...]      # default sides 12 24: 1,728 and 13,824 particles

Each round runs ``STEPS`` adaptive steps from the same collapsing state, once per setting, in
alternating order; the figure per setting is the median over rounds of the mean step time.
"""

import statistics
import sys
import time

import torch

from torchfluid.sph.bench import dam_break_solver

SETTINGS = (0.2, "auto")
ROUNDS, STEPS, WARMUP = 7, 20, 30


def main() -> None:
    torch.set_num_threads(1)
    sides = [int(a) for a in sys.argv[1:]] or [12, 24]
    for side in sides:
        built = {
            skin: dam_break_solver((side, side, side), torch.device("cpu"), False, skin=skin)
            for skin in SETTINGS
        }
        solvers = {skin: solver for skin, (solver, _) in built.items()}
        state, cache = built[0.2][1], None
        for _ in range(WARMUP):  # the block is collapsing: particles move at 0.1-0.5 m/s
            state, cache, _ = solvers[0.2].step(state, cache)
        times = {k: [] for k in SETTINGS}
        rebuilds = {k: 0 for k in SETTINGS}
        widths = {k: [] for k in SETTINGS}
        for r in range(ROUNDS):
            order = SETTINGS if r % 2 == 0 else SETTINGS[::-1]
            for skin in order:
                solver, s, c = solvers[skin], state, None
                t0 = time.perf_counter()
                for _ in range(STEPS):
                    s, c, stats = solver.step(s, c)
                    rebuilds[skin] += int(stats.rebuilt)
                times[skin].append((time.perf_counter() - t0) / STEPS)
                widths[skin].append(c.matrix.shape[1])
        base_ms = 1e3 * statistics.median(times[SETTINGS[0]])
        for skin in SETTINGS:
            ms = 1e3 * statistics.median(times[skin])
            print(f"{state.n:6d} particles  skin {skin!s:>4}: {ms:7.1f} ms/step  "
                  f"({base_ms / ms:.2f}x of skin {SETTINGS[0]})  list width "
                  f"{statistics.median(widths[skin]):.0f}  rebuilds/step "
                  f"{rebuilds[skin] / (ROUNDS * STEPS):.2f}")


if __name__ == "__main__":
    main()
