#!/usr/bin/env python
"""Time per call of the fluid surface measurement (`FluidBlock.surface`), for A/B runs.

    OMP_NUM_THREADS=1 python scripts/dev/surface_timing.py [OUT.pt]

Three seeded fluids, each a block's lattice jittered by a fifth of a spacing: the Quickstart's
(1,600 particles, 400 columns), an sph_tank-sized walled block measured on 4,096 columns, and a
2 m deep block (16,000 particles, 400 columns). Prints the median of 5 calls after one. With
OUT.pt it saves the heights; run it against two trees (PYTHONPATH=OTHER_TREE) and compare the
files to see how far their heights differ.
"""

import statistics
import sys
import time

import torch

from torchfluid.guidance.fluid import FluidBlock

CASES = {
    # name: (extent m, spacing m, depth m, periodic, columns per side)
    "quickstart": (1.0, 0.05, 0.2, True, 20),
    "tank truth": (0.6, 0.03, 0.18, False, 64),
    "deep block": (1.0, 0.05, 2.0, True, 20),
}


def main() -> None:
    torch.set_num_threads(1)
    heights = {}
    for name, (extent, spacing, depth, periodic, side) in CASES.items():
        block = FluidBlock.fit(extent, extent, spacing, depth, 0.0, 2.0, periodic)
        lattice = block.lattice()
        noise = torch.randn(lattice.shape, generator=torch.Generator().manual_seed(0))
        positions = lattice + 0.2 * spacing * noise.to(lattice.dtype)
        centres = (torch.arange(side, dtype=lattice.dtype) + 0.5) * (extent / side)
        columns = torch.cartesian_prod(centres, centres)
        block.surface(positions, columns)
        times = []
        for _ in range(5):
            start = time.perf_counter()
            heights[name] = block.surface(positions, columns)
            times.append(time.perf_counter() - start)
        print(f"{name:10s}  {positions.shape[0]:6d} particles  {columns.shape[0]:5d} columns  "
              f"{1e3 * statistics.median(times):8.1f} ms", flush=True)
    if len(sys.argv) > 1:
        torch.save(heights, sys.argv[1])


if __name__ == "__main__":
    main()
