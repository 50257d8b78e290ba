#!/usr/bin/env python
"""The crest asymmetry of the test set's seas: the skewness of each video's true heights.

    python scripts/testset/skewness.py OUT [--frames 10]

``light: auto`` takes the light's side from the sign of the heights' skewness (crests sharper
than troughs: positive). A Lambertian image cannot show the side otherwise, so where the truth's
own skewness is small beside its spread, no estimator can find the side. Printed per video:

* the mean skewness over the first ``--frames`` frames (the frames score.py scores), and its
  standard error over them (the frames are correlated: it understates the spread);
* the skewness the generator gives the video's sea on average over its random phases (to second
  order: :func:`expected_skewness`), for the second order and the number of components the
  manifest records (``components`` and 48 where it records none: the set as first made).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
from make_testset import video_components, videos


def skewness(z: np.ndarray) -> float:
    """Skewness of one (H, W) field."""
    d = z - z.mean()
    return float((d**3).mean() / (d**2).mean() ** 1.5)


def expected_skewness(k: np.ndarray, a: np.ndarray, second_order: str) -> float:
    """``3 E[z1^2 z2] / sigma^3`` of components with wavenumbers ``k`` and amplitudes ``a``.

    With the kernels of :func:`make_testset.surface` a pair adds ``a_i^2 a_j^2 min(k_i, k_j) / 4``
    to ``E[z1^2 z2]`` (its sum and difference terms together) and a component alone
    ``a^4 k / 8``; ``components`` keeps only the latter.
    """
    a2 = a * a
    alone = (a2 * a2 * k).sum() / 8
    pairs = 0.0
    if second_order == "interactions":
        pairs = (np.outer(a2, a2) * np.minimum.outer(k, k)).sum() / 4 - (a2 * a2 * k).sum() / 4
    sigma = math.sqrt(a2.sum() / 2)
    return 3 * (alone + pairs) / sigma**3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="the test set folder")
    parser.add_argument("--frames", type=int, default=10)
    args = parser.parse_args()
    made = {v.name: v for v in videos()}
    manifest = json.loads((args.out / "manifest.json").read_text())
    print(f"{'video':36s} {'skewness':>9s} {'+-':>6s} {'expected':>9s}")
    for entry in manifest:
        heights = np.load(args.out / entry["name"] / "ground_truth.npz")["heights"]
        per_frame = [skewness(z[0]) for z in heights[: args.frames]]
        error = np.std(per_frame) / math.sqrt(len(per_frame))
        kx, ky, a = video_components(made[entry["name"]], entry.get("components", 48))[:3]
        expected = expected_skewness(np.hypot(kx, ky), a, entry.get("second_order", "components"))
        print(f"{entry['name']:36s} {np.mean(per_frame):+9.3f} {error:6.3f} {expected:+9.3f}")


if __name__ == "__main__":
    main()
