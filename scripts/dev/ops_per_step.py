#!/usr/bin/env python
"""Tensor operations and wall time per SPH step of the `bench sph` dam break, on one thread.

    python scripts/dev/ops_per_step.py [--compiled] [SIDE ...]   # default 12 25 40: 1.7k-64k

Operations are the aten calls one eager step dispatches (counted by a TorchDispatchMode, views
included), after warm-up steps; the time is the median of ``STEPS`` steps. ``--compiled`` times
the step with ``sph.compile`` on (its operations are fused kernels, not counted).
"""

import collections
import statistics
import sys
import time

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from torchfluid.sph.bench import dam_break_solver

WARMUP, STEPS = 10, 10


class CountOps(TorchDispatchMode):
    def __init__(self) -> None:
        super().__init__()
        self.counts: collections.Counter[str] = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.counts[str(func.overloadpacket)] += 1
        return func(*args, **(kwargs or {}))


def main() -> None:
    torch.set_num_threads(1)
    args = sys.argv[1:]
    compiled = "--compiled" in args
    sides = [int(a) for a in args if a != "--compiled"] or [12, 25, 40]
    for side in sides:
        solver, state = dam_break_solver((side, side, side), torch.device("cpu"), compile=compiled)
        cache = None
        for _ in range(WARMUP):
            state, cache, _ = solver.step(state, cache)
        ops = "compiled"
        if not compiled:
            with CountOps() as counter:
                _, _, stats = solver.step(state, cache)
            top = ", ".join(f"{k} {v}" for k, v in counter.counts.most_common(5))
            ops = f"{sum(counter.counts.values())} ops/step (rebuilt: {stats.rebuilt}; {top})"
        times = []
        for _ in range(STEPS):
            t0 = time.perf_counter()
            state, cache, _ = solver.step(state, cache)
            times.append(time.perf_counter() - t0)
        print(f"{state.n:6d} particles: {ops}, {1e3 * statistics.median(times):.1f} ms/step",
              flush=True)


if __name__ == "__main__":
    main()
