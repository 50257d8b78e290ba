#!/usr/bin/env python
"""Where a run's height-field error lies: by direction to the light and by wavelength.

    python scripts/testset/error_directions.py RUN [--field low|heights]

``RUN`` is the folder of a ``torchfluid heights`` run of a video with ``video.truth`` (its
heights.npz holds ``ground_truth``) and the light given; the light comes from its config.yaml.
Printed: the error as score.py measures it (RMSE over the truth's std, per frame, then the mean),
then for bands of ``|cos phi|`` (``phi`` the angle between a wavevector and the light's tilt; 0
is at right angles to the light, which shades nothing to first order) and of spatial frequency,
each band's share of the error's power and of the truth's, and the error over the truth within
the band. The spectra are the 2D FFT under a Hann window, summed over the frames; the
zero-frequency bin (the window's mean, no direction) is left out.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import yaml
from score import relative_rmse  # this folder

COS_BANDS = ((0.0, 0.17), (0.17, 0.5), (0.5, 0.87), (0.87, 1.01))
FREQUENCY_BANDS = ((0.0, 0.01), (0.01, 0.02), (0.02, 0.04), (0.04, 0.08), (0.08, 0.71))


def power(fields: np.ndarray) -> np.ndarray:
    """Windowed power spectrum of fields (T, H, W), summed over T."""
    h, w = fields.shape[1:]
    window = np.outer(np.hanning(h), np.hanning(w))
    return (np.abs(np.fft.fft2(fields * window)) ** 2).sum(0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--field", choices=("low", "heights"), default="low",
                        help="the low field (what the fluid follows) or the whole height field")
    args = parser.parse_args()
    data = np.load(args.run / "heights.npz")
    tilt = math.radians(float(yaml.safe_load((args.run / "config.yaml").read_text())
                              ["light"]["tilt_deg"]))
    estimate = data[args.field].astype(np.float64)
    truth = data["ground_truth"].astype(np.float64)
    print(f"error / truth std: {relative_rmse(estimate, truth):.3f}")
    error = (estimate - estimate.mean(axis=(2, 3), keepdims=True) - truth)[:, 0]
    truth = truth[:, 0]
    h, w = truth.shape[1:]
    fy, fx = np.fft.fftfreq(h)[:, None], np.fft.fftfreq(w)[None, :]
    frequency = np.hypot(fx, fy)
    cos_phi = np.abs(fx * math.cos(tilt) + fy * math.sin(tilt)) / np.maximum(frequency, 1e-12)
    pe, pt = power(error), power(truth)
    pe[0, 0] = pt[0, 0] = 0.0
    for name, values, bands in (("|cos phi|", cos_phi, COS_BANDS),
                                ("cycles/px", frequency, FREQUENCY_BANDS)):
        for lo, hi in bands:
            band = (values >= lo) & (values < hi)
            ratio = math.sqrt(pe[band].sum() / pt[band].sum()) if pt[band].sum() > 0 else math.nan
            print(f"{name} {lo:.2f}-{hi:.2f}: error share {pe[band].sum() / pe.sum():.2f}, "
                  f"truth share {pt[band].sum() / pt.sum():.2f}, error / truth {ratio:.2f}")


if __name__ == "__main__":
    main()
