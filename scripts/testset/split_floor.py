#!/usr/bin/env python
"""What the two-scale split takes from the test set's height-field scores.

    python scripts/testset/split_floor.py OUT [--frames 10]

score.py scores a stage's low-frequency field (what the fluid follows) against the whole truth.
Per video this prints the score of the truth's own low field (``torchfluid.heightfield.two_scale``
at the ``two_scale`` section's defaults), as score.py measures it (RMSE over the truth's standard
deviation, mean over the first ``--frames`` frames): what a stage that read the heights exactly
would score.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from score import relative_rmse  # this folder

from torchfluid.config import TwoScaleConfig
from torchfluid.heightfield.two_scale import two_scale


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="the test set folder")
    parser.add_argument("--frames", type=int, default=10)
    args = parser.parse_args()
    split = TwoScaleConfig()
    manifest = json.loads((args.out / "manifest.json").read_text())
    scores = {}
    for entry in manifest:
        truth = np.load(args.out / entry["name"] / "ground_truth.npz")["heights"]
        truth = truth[: args.frames].astype(np.float64)
        low = two_scale(torch.from_numpy(truth), split.kernel_size, split.sigma).low.numpy()
        scores[entry["name"]] = relative_rmse(low, truth)
        print(f"{entry['name']:36s} {scores[entry['name']]:.3f}")
    oblique = [scores[e["name"]] for e in manifest if not e["across_light"]]
    print(f"{'mean, oblique seas':36s} {np.mean(oblique):.3f}")


if __name__ == "__main__":
    main()
