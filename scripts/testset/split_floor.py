#!/usr/bin/env python
"""The floor that the two-scale split puts under the test set's height-field scores.

    python scripts/testset/split_floor.py OUT [--frames 10]

score.py scores a stage's low-frequency field (what the fluid follows) against the whole truth.
Per video this prints the truth's own low field (``torchfluid.heightfield.two_scale`` at the
config's kernel and sigma, its mean removed) against the truth, as RMSE over the truth's
standard deviation, mean over the first ``--frames`` frames: no stage can score below it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from torchfluid.config import TwoScaleConfig
from torchfluid.heightfield.two_scale import two_scale


def split_floor(truth: np.ndarray, split: TwoScaleConfig) -> float:
    """Mean over frames (T, H, W) of the low field's RMSE against the frame, over its std."""
    out = []
    for z in truth:
        z = z - z.mean()
        low = two_scale(torch.from_numpy(z)[None, None], split.kernel_size, split.sigma).low
        low = low.numpy()[0, 0]
        out.append(np.sqrt(((low - low.mean() - z) ** 2).mean()) / z.std())
    return float(np.mean(out))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="the test set folder")
    parser.add_argument("--frames", type=int, default=10)
    args = parser.parse_args()
    manifest = json.loads((args.out / "manifest.json").read_text())
    floors = {}
    for entry in manifest:
        truth = np.load(args.out / entry["name"] / "ground_truth.npz")["heights"]
        floors[entry["name"]] = split_floor(truth[: args.frames, 0].astype(np.float64),
                                            TwoScaleConfig())
        print(f"{entry['name']:36s} {floors[entry['name']]:.3f}")
    oblique = [floors[e["name"]] for e in manifest if not e["across_light"]]
    print(f"{'mean, oblique seas':36s} {np.mean(oblique):.3f}")


if __name__ == "__main__":
    main()
