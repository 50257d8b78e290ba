"""The light estimated from the frames (``light.tilt_deg: auto``, ``light.slant_deg: auto``).

**Tilt.** To first order the image of a height field is a linear filter of it,
``e(k) = -i sin(slant) (cos(tau) kx + sin(tau) ky) z(k)`` (:mod:`~torchfluid.heightfield.pentland`):
the image holds no energy at wavevectors at right angles to the light, whatever the waves. The tilt
is the one whose regularized inverse leaves the least of the frames' energy unexplained,
``sum_k E(k) lambda / (g_tau(k)^2 + lambda)`` over the frames' power spectrum ``E`` (a Hann
window against the borders), scanned every half degree. Two limits are exact and reported:

* waves from a narrow range of directions (a swell) show the light only along themselves: every
  tilt but the one across them explains the frames, and the minimum is broad. The uncertainty is
  the half-width of the tilts whose unexplained energy is within :data:`TILT_TOLERANCE` of the
  scan's range above its minimum.
* a Lambertian image of a height field is the same under ``tau`` and ``tau + 180`` with the heights
  inverted: the side is chosen by the heights' skewness (wave crests are sharper than their
  troughs), a weak cue for gentle seas, and the summary says so (``tilt_side``).

**Slant.** With the camera known (``video.camera.albedo``, or a synthetic scene's shading), the
mean brightness gives it: a surface of small slopes reflects ``albedo cos(slant)`` on average
(with the second-order darkening of its slopes taken out, from the heights at the first
estimate). Without the albedo the slant and the heights' scale trade against each other exactly
(to first order), and ``slant_deg: auto`` is refused.

>>> import kornia
>>> from torchfluid.imaging import lambert_cosine
>>> noise = torch.randn(2, 1, 64, 64, generator=torch.Generator().manual_seed(0))
>>> z = 0.01 * kornia.filters.gaussian_blur2d(noise, (15, 15), (3.0, 3.0))  # waves of all headings
>>> light = Light(30.0, 40.0)
>>> frames = 0.8 * lambert_cosine(*surface_gradients(z, 1 / 64), light)
>>> scan = estimate_tilt(frames)
>>> abs((scan.axis_deg - 30.0 + 90) % 180 - 90) < 3, scan.uncertainty_deg < 20
(True, True)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from torchfluid.grid import surface_gradients
from torchfluid.imaging import ImageModel, Light

#: Tikhonov weight of the tilt scan's inverse (relative: the light's transfer is at most 1).
TILT_REGULARIZATION = 1e-3
#: A tilt leaving at most this many times the least unexplained energy explains the frames too.
TILT_TOLERANCE = 1.5
#: Step of the tilt scan, degrees.
TILT_STEP = 0.5


@dataclass(frozen=True)
class TiltScan:
    """The tilt scan of a chunk of frames.

    Attributes:
        axis_deg: the light's axis in the image plane, [0, 180) degrees.
        uncertainty_deg: half-width of the tilts that explain the frames as well (see the module
            doc).
        tilts_deg: (K,) the scanned tilts.
        unexplained: (K,) the share of the frames' energy each tilt leaves unexplained.
    """

    axis_deg: float
    uncertainty_deg: float
    tilts_deg: Tensor
    unexplained: Tensor


@dataclass(frozen=True)
class LightEstimate:
    """The light a run estimated, and how well it is known (reported in metrics.json).

    Attributes:
        light: the light used.
        tilt_estimated, slant_estimated: which angles were estimated (the others were given).
        tilt_uncertainty_deg: the tilt scan's uncertainty (0 when given).
        slant_uncertainty_deg: the spread of the per-frame slants over sqrt(frames) (0 when
            given).
        tilt_side: how the side of the tilt was chosen (``given`` or the heights' skewness).
        estimator: ``classical`` (:func:`estimate_light`), ``learned`` (the learned stage's
            network: :func:`torchfluid.heightfield.learned.estimate_light_learned`),
            ``learned (the slant from the mean brightness)`` (with the camera's albedo given), or
            ``given`` (nothing estimated).
    """

    light: Light
    tilt_estimated: bool
    slant_estimated: bool
    tilt_uncertainty_deg: float
    slant_uncertainty_deg: float
    tilt_side: str
    estimator: str = "classical"

    def describe(self) -> dict[str, Any]:
        """Plain types, for metrics.json."""
        return {
            "tilt_deg": self.light.tilt_deg, "slant_deg": self.light.slant_deg,
            "tilt": "estimated" if self.tilt_estimated else "given",
            "slant": "estimated" if self.slant_estimated else "given",
            "tilt_uncertainty_deg": self.tilt_uncertainty_deg,
            "slant_uncertainty_deg": self.slant_uncertainty_deg, "tilt_side": self.tilt_side,
            "estimator": self.estimator,
        }


def estimate_tilt(brightness: Tensor) -> TiltScan:
    """The light's axis from (T, 1, H, W) linear brightness (any scale and offset).

    Raises:
        ValueError: ``brightness`` is not (T, 1, H, W).
    """
    if brightness.ndim != 4 or brightness.shape[1] != 1:
        raise ValueError(f"frames must be (T, 1, H, W), got {tuple(brightness.shape)}")
    e = brightness.double()
    e = e - e.mean(dim=(-2, -1), keepdim=True)
    _, _, h, w = e.shape
    window = torch.outer(torch.hann_window(h, periodic=False, dtype=e.dtype),
                         torch.hann_window(w, periodic=False, dtype=e.dtype)).to(e.device)
    power = torch.fft.rfft2(e * window).abs().pow(2).mean(dim=(0, 1))
    power[..., 1:] *= 2.0  # rfft keeps half the kx axis
    total = power.sum().clamp_min(1e-30)
    sky = torch.sin(2 * math.pi * torch.fft.fftfreq(h, dtype=e.dtype, device=e.device))[:, None]
    skx = torch.sin(2 * math.pi * torch.fft.rfftfreq(w, dtype=e.dtype, device=e.device))[None]
    tilts = torch.arange(0.0, 180.0, TILT_STEP, dtype=e.dtype, device=e.device)
    lam = TILT_REGULARIZATION
    unexplained = []
    for tau in torch.deg2rad(tilts).tolist():
        g = math.cos(tau) * skx + math.sin(tau) * sky
        unexplained.append((power * (lam / (g * g + lam))).sum() / total)
    unexplained = torch.stack(unexplained)
    best = int(unexplained.argmin())
    near = unexplained <= TILT_TOLERANCE * unexplained.min()
    # half-width of the run of tilts around the best one that explain as well (circular, 180)
    n = tilts.numel()
    width = 1
    while width < n and bool(near[(best + width) % n]) and bool(near[(best - width) % n]):
        width += 1
    return TiltScan(float(tilts[best]), float(width * TILT_STEP), tilts, unexplained)


def frame_skewness(heights: Tensor) -> Tensor:
    """(T,) skewness of each of (T, 1, H, W) heights (float64; > 0: crests sharper than troughs).

    >>> x = torch.linspace(0, 2 * math.pi, 64)
    >>> wave = torch.cos(x) + 0.2 * torch.cos(2 * x)  # a Stokes wave: sharp crests
    >>> bool(frame_skewness(wave.expand(1, 1, 64, 64))[0] > 0)
    True
    """
    z = heights.double() - heights.double().mean(dim=(-2, -1), keepdim=True)
    m2 = z.pow(2).mean(dim=(-3, -2, -1)).clamp_min(1e-30)
    return z.pow(3).mean(dim=(-3, -2, -1)) / m2.pow(1.5)


def heights_skewness(heights: Tensor) -> float:
    """Mean skewness of (T, 1, H, W) heights over their frames."""
    return float(frame_skewness(heights).mean())


def slant_from_mean(brightness: Tensor, model: ImageModel, heights: Tensor | None = None) -> Tensor:
    """(T,) the slant in degrees each frame's mean brightness gives with the camera of ``model``
    known: ``cos(slant) = mean((B - ambient) / albedo) / mean(1 / sqrt(1 + |grad z|^2))``, the
    second factor from ``heights`` (metres) when given, else 1."""
    reflectance = (brightness / model.exposure - model.ambient) / model.albedo
    mean = reflectance.mean(dim=(-3, -2, -1))
    if heights is not None:
        zx, zy = surface_gradients(heights, model.pixel_size)
        mean = mean / torch.rsqrt(1.0 + zx * zx + zy * zy).mean(dim=(-3, -2, -1))
    return torch.rad2deg(torch.acos(mean.clamp(0.0, 1.0)))


def lambertian_heights(reflectance: Tensor, light: Light, pixel_size: float) -> Tensor:
    """(T, 1, H, W) heights in metres of the linear (Pentland) inverse, without a plane."""
    from torchfluid.heightfield.pentland import pentland_sfs

    return pentland_sfs(reflectance, light, plane=False) * pixel_size


def estimate_light(frames: Tensor, model: ImageModel, tilt: float | None,
                   slant: float | None) -> LightEstimate:
    """The light of ``frames`` (T, 1, H, W): the given angles as they are, the others estimated
    (see the module doc). ``model`` is the camera (its own light is ignored).

    Raises:
        ValueError: the slant is to be estimated and the model's reflectance is not absolute.
    """
    brightness = model.linearize(frames)
    tilt_side, tilt_unc, slant_unc = "given", 0.0, 0.0
    tilt_estimated, slant_estimated = tilt is None, slant is None
    slant_guess = 45.0 if slant is None else float(slant)
    if tilt is None:
        scan = estimate_tilt(brightness)
        tilt_unc = scan.uncertainty_deg
        flat = ImageModel(Light(scan.axis_deg, slant_guess), model.pixel_size, brightness="mean",
                          ambient=model.ambient, exposure=model.exposure, gamma=model.gamma)
        z = lambertian_heights(flat.reflectance(frames), flat.light, model.pixel_size)
        skew = heights_skewness(z)
        tilt = scan.axis_deg if skew >= 0 else scan.axis_deg + 180.0
        tilt_side = f"the heights' skewness ({abs(skew):.3f}; crests are sharper than troughs)"
    if slant is None:
        if not model.absolute:
            raise ValueError(
                "light.slant_deg = auto needs the camera's albedo (video.camera.albedo): without "
                "it the slant and the heights' scale cannot be told apart"
            )
        first = slant_from_mean(brightness, model)
        guess = Light(float(tilt), float(first.mean()))
        shaded = ImageModel(guess, model.pixel_size, albedo=model.albedo, ambient=model.ambient,
                            exposure=model.exposure, gamma=model.gamma, brightness="shading")
        z = lambertian_heights(shaded.reflectance(frames), guess, model.pixel_size)
        per_frame = slant_from_mean(brightness, model, z)
        slant = float(per_frame.mean())
        spread = float(per_frame.std()) if per_frame.numel() > 1 else 0.0
        slant_unc = spread / math.sqrt(per_frame.numel())
    light = Light(float(tilt) % 360.0, min(float(slant), 89.0))
    return LightEstimate(light, tilt_estimated, slant_estimated, tilt_unc, slant_unc, tilt_side)
