#!/usr/bin/env python
"""Tensor operations and wall time per SPH step of the `bench sph` dam break, eager.

    python scripts/dev/ops_per_step.py [SIDE ...]      # default 12 25 40: 1.7k, 15.6k, 64k

Operations are the aten calls one step dispatches (counted by a TorchDispatchMode, views
included), after warm-up steps; the time is the median of ``STEPS`` steps on one thread.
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
    for side in [int(a) for a in sys.argv[1:]] or [12, 25, 40]:
        solver, state = dam_break_solver((side, side, side), torch.device("cpu"), compile=False)
        cache = None
        for _ in range(WARMUP):
            state, cache, _ = solver.step(state, cache)
        with CountOps() as ops:
            after, _, stats = solver.step(state, cache)
        times = []
        for _ in range(STEPS):
            t0 = time.perf_counter()
            state, cache, _ = solver.step(state, cache)
            times.append(time.perf_counter() - t0)
        top = ", ".join(f"{k} {v}" for k, v in ops.counts.most_common(5))
        print(f"{state.n:6d} particles: {sum(ops.counts.values())} ops/step "
              f"(rebuilt: {stats.rebuilt}; {top}), {1e3 * statistics.median(times):.1f} ms/step")


if __name__ == "__main__":
    main()
