#!/usr/bin/env python
"""The same scene's heights at several pixel counts: the scale and error of a stage's heights.

    OMP_NUM_THREADS=1 python scripts/dev/heights_across_resolutions.py [STAGE] [KEY=VALUE ...]

Runs ``torchfluid heights configs/gentle_waves.yaml`` (4 frames of the 1 m patch) at 64, 128,
256 and 512 px with ``heightfield.stage=STAGE`` (default ``pentland``) and the overrides, and
prints for the whole heights and the low field: the gain (the least-squares scale of the heights
against the truth, their means removed) and the RMSE over the truth's std.
"""

import subprocess
import sys
import tempfile

import numpy as np

RESOLUTIONS = (64, 128, 256, 512)


def main() -> None:
    stage, overrides = (sys.argv[1:2] or ["pentland"])[0], sys.argv[2:]
    print("| px | heights: gain | heights: RMSE / std | low: gain | low: RMSE / std |")
    print("| ---: | ---: | ---: | ---: | ---: |")
    for res in RESOLUTIONS:
        with tempfile.TemporaryDirectory() as tmp:
            subprocess.run(
                [sys.executable, "-m", "torchfluid.cli", "-q", "heights",
                 "configs/gentle_waves.yaml", "--out", f"{tmp}/run", "--set",
                 f"scene.resolution={res}", "scene.frames=4", f"heightfield.stage={stage}",
                 *overrides],
                check=True, stdout=subprocess.DEVNULL,
            )
            data = np.load(f"{tmp}/run/heights.npz")
            truth = data["ground_truth"].astype(np.float64)
            cells = [str(res)]
            for key in ("heights", "low"):
                z = data[key].astype(np.float64)
                z = z - z.mean(axis=(2, 3), keepdims=True)
                gain = (z * truth).sum() / (truth * truth).sum()
                rel = np.sqrt(((z - truth) ** 2).mean(axis=(1, 2, 3))
                              / truth.var(axis=(1, 2, 3))).mean()
                cells += [f"{gain:.3f}", f"{rel:.3f}"]
            print("| " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
