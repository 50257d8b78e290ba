"""``fluid.spacing: auto`` and ``fluid.depth: auto``: a model no larger than the scene needs.

The spacing resolves the finest wavelength the low-frequency field carries, and no finer; the
depth follows the longest: deep-water motion decays as ``exp(-k z)``, so below about half a
wavelength (``exp(-pi)``, 4 % of the surface amplitude) more fluid adds cost and no visible
motion. Both wavelengths come from the power spectrum ``E(f)`` of the first frames'
low-frequency heights, as energy-weighted RMS values that lean towards either end:

* finest: ``1 / sqrt(sum E f^2 / sum E)`` (the RMS frequency);
* longest: ``sqrt(sum E / f^2 / sum E)`` (the RMS wavelength, at most the patch size).

For a single wave both are its wavelength; for a spectrum they bracket its energetic part.

How fast the surface moves does not enter the sizes: the interior flow guidance
(:mod:`torchfluid.guidance.flow`) closes the gap to each frame's targets within the frame, so a
coarse fluid does not lag a fast surface (docs/BENCHMARKS.md, "Is auto sizing at the knee?").
It enters the speed of sound, through :func:`surface_speed`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from torchfluid.config import FluidConfig
from torchfluid.grid import remove_plane


@dataclass(frozen=True)
class WavelengthRange:
    """Finest and longest wavelength (metres) carrying the field's variance."""

    finest: float
    longest: float


@dataclass(frozen=True)
class SizeChoice:
    """The chosen spacing and depth (metres) and why, in words (logged with the run)."""

    spacing: float
    depth: float
    wavelengths: WavelengthRange
    reason: str


def wavelength_range(low: Tensor, pixel_size: float) -> WavelengthRange:
    """Wavelength range of (T, 1, H, W) heights from their power spectrum (see the module doc).

    Each frame's least-squares plane is removed (a tilt is no wave, and it would fill the lowest
    frequencies) and a Hann window tapers the borders (a patch is not periodic).

    >>> x = (torch.arange(64) + 0.5) / 64
    >>> wave = torch.sin(2 * math.pi * x / 0.25).expand(64, 64)[None, None]
    >>> r = wavelength_range(wave, 1 / 64)
    >>> round(r.finest, 2), round(r.longest, 2)
    (0.25, 0.27)
    """
    if low.ndim != 4 or low.shape[1] != 1:
        raise ValueError(f"heights must be (T, 1, H, W), got {tuple(low.shape)}")
    _, _, h, w = low.shape
    z = remove_plane(low.double())
    window = torch.outer(
        torch.hann_window(h, periodic=False, dtype=z.dtype, device=z.device),
        torch.hann_window(w, periodic=False, dtype=z.dtype, device=z.device),
    )
    power = torch.fft.rfft2(z * window).abs().pow(2).mean(dim=(0, 1))  # (H, W//2+1)
    ky = torch.fft.fftfreq(h, d=pixel_size, dtype=z.dtype, device=z.device)[:, None]
    kx = torch.fft.rfftfreq(w, d=pixel_size, dtype=z.dtype, device=z.device)[None, :]
    freq = torch.sqrt(kx * kx + ky * ky)  # cycles per metre
    # rfft keeps half the kx axis: columns other than 0 and Nyquist stand for two.
    weight = torch.full_like(power, 2.0)
    weight[:, 0] = 1.0
    if w % 2 == 0:
        weight[:, -1] = 1.0
    energy = (power * weight)[freq > 0]
    freq = freq.expand_as(power)[freq > 0]
    patch = max(h, w) * pixel_size
    total = energy.sum()
    if not total > 0:
        return WavelengthRange(patch, patch)
    finest = float(1.0 / torch.sqrt((energy * freq**2).sum() / total))
    longest = float(torch.sqrt((energy / freq**2).sum() / total))
    return WavelengthRange(finest=min(finest, patch), longest=min(longest, patch))


def choose_size(
    cfg: FluidConfig, low: Tensor, pixel_size: float, valid: Tensor | None = None
) -> SizeChoice:
    """Spacing and depth for ``cfg`` (each ``auto`` or metres) from the first frames' low field.

    ``valid`` (T,) marks the frames to size from: a black, saturated or dropped frame's heights
    are no wave.

    >>> from torchfluid.config import FluidConfig
    >>> x = (torch.arange(64) + 0.5) / 64
    >>> wave = 0.01 * torch.sin(2 * math.pi * x / 0.4).expand(64, 64)[None, None]
    >>> c = choose_size(FluidConfig(spacing="auto", depth="auto"), wave, 1 / 64)
    >>> round(c.spacing, 3), round(c.depth, 3)
    (0.058, 0.211)
    """
    if valid is not None and bool(valid.any()):
        waves = wavelength_range(low[valid], pixel_size)
    else:  # every frame (none usable: their fields, zero where not finite, give the bounds)
        waves = wavelength_range(torch.nan_to_num(low, nan=0.0, posinf=0.0, neginf=0.0),
                                 pixel_size)
    why = []
    if cfg.spacing == "auto":
        lo, hi = cfg.spacing_bounds
        raw = waves.finest / cfg.points_per_wavelength
        reason = f"finest wavelength {waves.finest:.3g} m / {cfg.points_per_wavelength:g}"
        spacing = min(max(raw, lo), hi)
        why.append(
            f"spacing {spacing:.4g} m = {reason}"
            + (" (clamped to bounds)" if spacing != raw else "")
        )
    else:
        spacing = float(cfg.spacing)
    if cfg.depth == "auto":
        lo, hi = cfg.depth_bounds
        raw = 0.5 * waves.longest
        depth = min(max(raw, lo, 2 * spacing), hi)
        why.append(
            f"depth {depth:.4g} m = half the longest wavelength {waves.longest:.3g} m"
            + (" (clamped)" if depth != raw else "")
        )
    else:
        depth = float(cfg.depth)
    if not math.isfinite(spacing) or not math.isfinite(depth):
        raise ValueError(f"could not size the fluid: spacing {spacing}, depth {depth}")
    return SizeChoice(spacing, depth, waves, "; ".join(why) or "fixed sizes")


#: The share of a frame pair's pixels that :func:`surface_speed` lets rise faster than it says:
#: a few bad pixels of a height field (a glint, a dead pixel) are no flow.
SPEED_QUANTILE = 0.999


def surface_speed(low: Tensor, fps: float, valid: Tensor | None = None) -> float | None:
    """The largest vertical speed (m/s) of (T, 1, H, W) heights between consecutive frames at
    ``fps``: for each pair of frames that ``valid`` (T,) marks usable, the rise rate that all
    but 0.1 % of its finite pixels stay under (:data:`SPEED_QUANTILE`), and the largest over
    the pairs; None without such a pair (one frame, or none usable in a row).

    It is the targets' largest speed (their vertical velocity is the low field's rate), and in
    deep water the particles' too: a linear wave's orbits turn at the constant speed ``a w``
    that the surface reaches vertically.

    >>> t = torch.arange(3.0)[:, None, None, None] / 25  # 1 cm at 1 Hz: a w = 0.0628 m/s
    >>> v = surface_speed(0.01 * torch.sin(2 * math.pi * t).expand(3, 1, 4, 4), 25.0)
    >>> abs(v / (0.01 * 2 * math.pi) - 1) < 0.02  # a difference over 1/25 of the period
    True
    """
    pairs = torch.ones(max(low.shape[0] - 1, 0), dtype=torch.bool, device=low.device)
    if valid is not None and pairs.numel():
        pairs &= valid[1:] & valid[:-1]
    speeds = []
    for k in torch.nonzero(pairs).flatten().tolist():
        rate = (low[k + 1] - low[k]).abs().flatten() * fps
        rate = rate[torch.isfinite(rate)]
        if rate.numel():  # an order statistic: a selection, where a quantile would sort
            rank = max(1, math.ceil(SPEED_QUANTILE * rate.numel()))
            speeds.append(float(torch.kthvalue(rate, rank).values))
    return max(speeds) if speeds else None
