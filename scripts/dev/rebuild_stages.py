#!/usr/bin/env python
"""Stage times of the compiled Verlet-list build (`bench sph`'s 64k block, CPU).

    python scripts/dev/rebuild_stages.py THREADS

Wraps the stages of `torchfluid.sph.neighbors._fused_rows` with timers and prints their medians
over 5 builds (after 3 that compile): the grid and sort, the windows (the compiled keys inside),
the hit words, the word table and the fill. docs/BENCHMARKS.md ("Session 6") lists the figures.
"""

import statistics
import sys
import time
from collections import defaultdict

import torch

from torchfluid.sph import neighbors as nb
from torchfluid.sph.bench import _block_solver

TIMES: dict[str, list[float]] = defaultdict(list)


def timed(name, fn):
    def run(*args, **kwargs):
        t = time.perf_counter()
        out = fn(*args, **kwargs)
        TIMES[name].append(time.perf_counter() - t)
        return out

    return run


def main() -> None:
    torch.set_num_threads(int(sys.argv[1]))
    solver, state = _block_solver((64, 32, 32), torch.device("cpu"), compile=False)
    nb._search_grid = timed("grid and sort", nb._search_grid)
    nb._SearchGrid.windows = timed("windows", nb._SearchGrid.windows)
    compile_fn = nb.maybe_compile
    nb.maybe_compile = lambda fn, *a, **k: timed(fn.__name__, compile_fn(fn, *a, **k))
    for _ in range(8):
        t = time.perf_counter()
        nb.build_neighbor_list(
            state.positions, solver.h, skin=0.2 * solver.h,
            static_sources=solver.boundary_positions, compile=True,
        )
        TIMES["total"].append(time.perf_counter() - t)
    print({k: round(1e3 * statistics.median(v[3:]), 1) for k, v in TIMES.items()}, "ms")


if __name__ == "__main__":
    main()
