#!/usr/bin/env python
"""The crest asymmetry of the test set's seas: the skewness of each video's true heights.

    python scripts/testset/skewness.py OUT [--frames 10]

``light: auto`` takes the light's side from the sign of the heights' skewness (crests sharper
than troughs: positive). A Lambertian image cannot show the side otherwise, so where the truth's
own skewness is small beside its spread over frames, no estimator can find the side. Printed per
video: the mean skewness over the first ``--frames`` frames (the frames score.py scores), its
standard error over them (the frames are correlated: it understates the spread), and ``3 k_p sigma``, what second-order theory gives a narrow-band sea
(Longuet-Higgins 1963) at the peak wavenumber of its first sea.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np


def skewness(z: np.ndarray) -> float:
    """Skewness of one (H, W) field."""
    d = z - z.mean()
    return float((d**3).mean() / (d**2).mean() ** 1.5)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="the test set folder")
    parser.add_argument("--frames", type=int, default=10)
    args = parser.parse_args()
    manifest = json.loads((args.out / "manifest.json").read_text())
    print(f"{'video':36s} {'skewness':>9s} {'+-':>6s} {'3 k_p sigma':>12s}")
    for entry in manifest:
        heights = np.load(args.out / entry["name"] / "ground_truth.npz")["heights"]
        per_frame = [skewness(z[0]) for z in heights[: args.frames]]
        error = np.std(per_frame) / math.sqrt(len(per_frame))
        k_p = 2 * math.pi / entry["seas"][0]["peak_wavelength"]
        theory = 3 * k_p * float(heights[: args.frames].std())
        print(f"{entry['name']:36s} {np.mean(per_frame):+9.3f} {error:6.3f} {theory:12.3f}")


if __name__ == "__main__":
    main()
