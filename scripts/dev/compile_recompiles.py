#!/usr/bin/env python
"""Graphs compiled and time over a compiled dam break whose neighbour lists grow.

    python scripts/dev/compile_recompiles.py [SIDE] [STEPS]    # default 12 1900: 1.7k, t = 0.44 s

Steps `bench sph`'s dam break (SIDE^3 particles) with `sph.compile` on one thread and prints, at
a few steps, the seconds since the first step (which compiles), the list builds, the graphs
dynamo compiled and the widths the neighbour matrix took. Run with `TORCH_LOGS=recompiles` to
see why a kernel recompiled. The bench's tank overflows its far wall after about 0.4 s (the
run-up passes the wall's top), so the run stops at the first failed step and prints the highest
particle's height beside the walls'.
"""

import sys
import time

import torch
from torch._dynamo.utils import counters

from torchfluid.errors import SimulationDiverged
from torchfluid.sph.bench import dam_break_solver


def main() -> None:
    torch.set_num_threads(1)
    side = int(sys.argv[1]) if len(sys.argv) > 1 else 12
    steps = int(sys.argv[2]) if len(sys.argv) > 2 else 1900
    marks = {1, 10, 100, 500, 1000, 1500, steps}
    solver, state = dam_break_solver((side, side, side), torch.device("cpu"), compile=True)
    cache, widths, start = None, set(), time.perf_counter()
    for step in range(1, steps + 1):
        try:
            state, cache, _ = solver.step(state, cache)
        except SimulationDiverged as error:
            top = float(state.positions[:, 2].max())
            print(f"step {step}: {str(error)[:100]}... (highest particle at z = {top:.3f} m, "
                  f"the walls' top at {solver.box.hi[2]:.3f} m)")
            break
        widths.add(int(cache.matrix.shape[1]))
        if step == 1:
            start = time.perf_counter()
        if step in marks:
            print(
                f"step {step:5d}  t = {state.time:.3f} s  {time.perf_counter() - start:6.1f} s  "
                f"builds {cache.neighbors.builds}  graphs {counters['stats']['unique_graphs']}  "
                f"widths {min(widths)}-{max(widths)} ({len(widths)})",
                flush=True,
            )


if __name__ == "__main__":
    main()
