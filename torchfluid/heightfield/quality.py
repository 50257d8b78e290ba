"""Frame quality: which frames can guide the fluid, and how far their heights can be trusted.

Three judgements of a frame, made from the frame itself (and its stage's image model), recorded
in one frozen :class:`FrameQuality` per chunk and carried with its height fields:

* **unusable** (:func:`frame_problem`): all black, saturated, no brighter than the camera's
  ambient (with the albedo read from the frame), without contrast, a repeat of the previous frame
  (a dropped frame), non-finite pixels or heights. Its heights are discarded; the
  previous targets are held still.
* **over-bright** (:func:`is_overbright`): more than :data:`OVERBRIGHT_WARN_FRACTION` of the pixels
  clipped by the sensor (:func:`~torchfluid.imaging.clipped_fraction`: glints, an exposure that
  clips) or, with the camera model known, brighter than a Lambertian surface can be (reflectance
  above :data:`~torchfluid.imaging.OVERBRIGHT_REFLECTANCE`): specular highlights. Measured by the
  stage (:meth:`~torchfluid.heightfield.stage.HeightFieldStage.overbright_fraction`).
* **noisy** (:func:`is_noisy`): brightness varies by less than :data:`NOISY_SIGNAL_TO_NOISE` times
  the sensor noise (Immerkaer 1996, :func:`noise_sigma`).

An unusable, over-bright or noisy frame is not *trusted*: it guides the fluid without the interior
flow (:meth:`FrameQuality.trusted`).

>>> q = assess_frames(torch.zeros(2, 1, 8, 8), torch.zeros(2, 1, 8, 8))
>>> q.problems, q.trusted(0)
(('all black', 'all black'), False)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import kornia
import torch
from torch import Tensor

from torchfluid.imaging import OVERBRIGHT_REFLECTANCE

#: A frame darker than this everywhere is "all black"; brighter everywhere, "saturated".
DARK_LEVEL, BRIGHT_LEVEL = 0.02, 0.98
#: A frame whose pixels vary less than this (a quarter of an 8-bit grey level) has no contrast.
MIN_CONTRAST = 0.25 / 255
#: A frame with more than this share of such pixels is reported (``summary.warnings``).
OVERBRIGHT_WARN_FRACTION = 0.01
#: A frame whose brightness varies by less than this many times its sensor noise is reported
#: as noisy, and guides without the interior flow: on gentle_waves the flow helps up to this
#: signal-to-noise ratio and hurts below it (docs/BENCHMARKS.md, "Failure cases").
NOISY_SIGNAL_TO_NOISE = 4.0
#: Immerkaer's (1996) noise mask: the difference of two Laplacians, blind to planes and to
#: smooth shading, about 6 sigma (mean absolute response sqrt(2/pi) 6 sigma) for white noise.
_NOISE_MASK = ((1.0, -2.0, 1.0), (-2.0, 4.0, -2.0), (1.0, -2.0, 1.0))


def noise_sigma(frames: Tensor) -> Tensor:
    """Standard deviation of white sensor noise in each of (T, 1, H, W) frames (Immerkaer 1996).

    >>> g = torch.Generator().manual_seed(0)
    >>> flat = 0.5 + 0.03 * torch.randn(2, 1, 64, 64, generator=g)
    >>> [round(float(s), 2) for s in noise_sigma(flat)]
    [0.03, 0.03]
    """
    if frames.ndim != 4 or frames.shape[1] != 1 or min(frames.shape[-2:]) < 3:
        raise ValueError(f"frames must be (T, 1, H, W) with H, W >= 3, got {tuple(frames.shape)}")
    mask = torch.tensor(_NOISE_MASK, dtype=frames.dtype, device=frames.device)[None]
    response = kornia.filters.filter2d(frames, mask, border_type="replicate")[..., 1:-1, 1:-1]
    return math.sqrt(math.pi / 2) / 6 * response.abs().mean(dim=(1, 2, 3))


def signal_to_noise(frames: Tensor) -> Tensor:
    """(T,) brightness standard deviation of each frame over its :func:`noise_sigma`."""
    sigma = noise_sigma(frames)
    return frames.std(dim=(1, 2, 3)) / sigma.clamp_min(torch.finfo(frames.dtype).tiny)


def is_overbright(share: float | None) -> bool:
    """Whether a frame's share of over-bright pixels (or None: not measured) is reported."""
    return share is not None and share > OVERBRIGHT_WARN_FRACTION


def is_noisy(snr: float | None) -> bool:
    """Whether a frame's signal-to-noise ratio (or None: not measured) is reported as noisy."""
    return snr is not None and snr < NOISY_SIGNAL_TO_NOISE


def frame_problem(
    frame: Tensor, previous: Tensor | None, heights: Tensor, unlit: bool = False
) -> str | None:
    """Why a frame cannot guide the fluid, or None when it can.

    Args:
        frame: (1, H, W) the input frame in [0, 1].
        previous: the previous input frame, or None.
        heights: (1, H, W) the height-field stage's output for it.
        unlit: the frame is no brighter on average than the camera's ambient, where its albedo
            is read from it (:meth:`~torchfluid.imaging.ImageModel.unlit`).

    >>> frame_problem(torch.zeros(1, 4, 4), None, torch.zeros(1, 4, 4))
    'all black'
    """
    if not bool(torch.isfinite(frame).all()):
        return "non-finite pixels"
    if float(frame.max()) < DARK_LEVEL:
        return "all black"
    if float(frame.min()) > BRIGHT_LEVEL:
        return "saturated"
    if unlit:
        return "no brighter than video.camera.ambient (no albedo to read)"
    if float(frame.std()) < MIN_CONTRAST:
        return "no contrast"
    if previous is not None and torch.equal(frame, previous):
        return "repeated frame (dropped)"
    if not bool(torch.isfinite(heights).all()):
        return "non-finite heights"
    return None


@dataclass(frozen=True)
class FrameQuality:
    """The quality of each frame of a chunk.

    Attributes:
        problems: per frame, why it cannot guide the fluid (:func:`frame_problem`), or None.
        overbright: (T,) share of over-bright pixels per frame (the stage's
            :meth:`~torchfluid.heightfield.stage.HeightFieldStage.overbright_fraction`), or None
            where it was not measured.
        signal_to_noise: (T,) brightness std over sensor noise per frame.
    """

    problems: tuple[str | None, ...]
    overbright: Tensor | None
    signal_to_noise: Tensor

    def overbright_fraction(self, k: int) -> float | None:
        """Frame ``k``'s share of over-bright pixels, or None (not measured)."""
        return None if self.overbright is None else float(self.overbright[k])

    def snr(self, k: int) -> float:
        """Frame ``k``'s signal-to-noise ratio."""
        return float(self.signal_to_noise[k])

    def trusted(self, k: int) -> bool:
        """Whether frame ``k``'s heights are trusted: usable, not over-bright and not noisy."""
        return (
            self.problems[k] is None and not is_overbright(self.overbright_fraction(k))
            and not is_noisy(self.snr(k))
        )


def assess_frames(
    frames: Tensor, heights: Tensor, previous: Tensor | None = None,
    overbright: Tensor | None = None, unlit: Tensor | None = None,
) -> FrameQuality:
    """The :class:`FrameQuality` of a chunk.

    Args:
        frames: (T, 1, H, W) the chunk's frames.
        heights: (T, 1, H, W) the stage's heights for them.
        previous: (1, H, W) the frame before the chunk (to spot a dropped first frame), or None.
        overbright: (T,) share of over-bright pixels (the stage's image model), or None.
        unlit: (T,) frames no brighter than the ambient (the image model's
            :meth:`~torchfluid.imaging.ImageModel.unlit`), or None.
    """
    problems = []
    for k in range(frames.shape[0]):
        before = frames[k - 1] if k else previous
        dark = unlit is not None and bool(unlit[k])
        problems.append(frame_problem(frames[k], before, heights[k], dark))
    return FrameQuality(tuple(problems), overbright, signal_to_noise(frames))


def overbright_warning(fractions: list[float], frames: int) -> str:
    """The run's warning for the over-bright ``fractions`` among ``frames`` frames."""
    return (
        f"{len(fractions)} of {frames} frames have more than {100 * OVERBRIGHT_WARN_FRACTION:g} % "
        f"of their pixels (up to {100 * max(fractions):.1f} %) clipped by the sensor or brighter "
        f"than a Lambertian surface can be (reflectance > {OVERBRIGHT_REFLECTANCE:g}): glints, "
        "specular highlights, an exposure that clips, or an albedo or ambient that is not the "
        "camera's; the heights there are unreliable, and those frames guide the fluid without "
        "the interior flow"
    )


def noisy_warning(ratios: list[float], frames: int) -> str:
    """The run's warning for the noisy frames' signal-to-noise ``ratios`` among ``frames``."""
    return (
        f"{len(ratios)} of {frames} frames vary in brightness by less than "
        f"{NOISY_SIGNAL_TO_NOISE:g} times their sensor noise (down to {min(ratios):.1f} times): "
        "the heights carry the noise, and those frames guide the fluid without the interior flow"
    )


def first_overbright_note(frame: int, fraction: float) -> str:
    """What is printed at the first over-bright frame of a run."""
    return (
        f"frame {frame}: {100 * fraction:.1f} % of the pixels are clipped by the sensor or "
        f"brighter than a Lambertian surface can be (reflectance > {OVERBRIGHT_REFLECTANCE:g}); "
        "later frames are counted in summary.overbright_frames"
    )


def first_noisy_note(frame: int, snr: float) -> str:
    """What is printed at the first noisy frame of a run."""
    return (
        f"frame {frame}: its brightness varies by only {snr:.1f} times its sensor noise (below "
        f"{NOISY_SIGNAL_TO_NOISE:g}); later frames are counted in summary.noisy_frames"
    )
