"""Linear shape from shading in the Fourier domain (after Pentland 1990), batched, in torch.

"Linear shape from shading", A. P. Pentland, IJCV 4, 1990. For gentle slopes the reflectance
of a height field ``z`` (pixel units) under light ``l`` is, to first order in the slopes,

    R = n . l ~ cos(sigma) - sin(sigma) (cos(tau) dz/dx + sin(tau) dz/dy),

a linear filter of ``z``. With the central-difference derivative of the renderer (transfer
``i sin(k)`` per axis) its transfer function is
``G(k) = -i sin(sigma) (cos(tau) sin(kx) + sin(tau) sin(ky))``, and

    z_hat = conj(G) e_hat / (|G|^2 + lambda sin(sigma)^2),     e = R - mean(R)

is the Tikhonov-regularized inverse (``lambda`` = ``heightfield.regularization``). Frames are
zero-padded to twice their size so the periodic FFT does not wrap one border onto the other.

The weight damps the longest waves, which the frame holds least of and its borders and mean
disturb most: a wave along the light is halved at ``|k| = sqrt(lambda)`` (radians a pixel).
``auto`` (:func:`frame_regularization`) lowers it for frames larger than 128 px, so that the same
waves of the same patch are damped alike at any larger pixel count (waves 1.1 frame lengths long,
along its longer side, are halved): a fixed weight would read a patch filmed at four times the
pixels at a third of its heights. Smaller frames keep the 128 px weight.

The mean slope (the zero frequency of the gradient, e.g. a sloshing tank's tilt) is invisible to
the Fourier inverse. With an absolute reflectance (the camera known: ``brightness: shading``) it is
recovered from the mean reflectance by solving the exact Lambertian
``(cos(sigma) - sin(sigma) s) / sqrt(1 + s^2) = mean(R)`` for the slope ``s`` along the light (the
least-norm plane: its component at right angles to the light cannot be seen). A relative
reflectance (``mean``: the albedo read from the frame's mean brightness, which assumes a level
mean) says nothing about it, and no plane is added (``plane=False``).

What it cannot see: wave components travelling at right angles to the light (``G = 0``), and the
second-order term ``-cos(sigma) |grad z|^2 / 2``, which dominates the image when the light is near
overhead (``sin(sigma)`` small) -- there no linear method does well. At an oblique light (slant
45 deg) it recovers gentle waves closely.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from torchfluid.config import Config
from torchfluid.heightfield.stage import ShadingStage, register_stage
from torchfluid.imaging import NEAR_OVERHEAD_SIN, ImageModel, Light, check_frames

#: Largest mean slope (rise over run) the plane estimate may return.
MAX_PLANE_SLOPE = 0.5
#: Below this sin(slant) (about 3 deg) the plane is not estimated.
MIN_PLANE_SLANT_SIN = NEAR_OVERHEAD_SIN
#: :func:`with_agreed_mean_slope`: two readings of a plane agree when they differ by at most this
#: fraction of the larger.
PLANE_AGREEMENT = 0.5
#: ``regularization: auto``: the Tikhonov weight of a frame whose longer side is
#: :data:`REFERENCE_SIDE` pixels or fewer (waves 1.1 frame lengths long halved at that side);
#: larger frames take it scaled as ``side^-2``.
REFERENCE_REGULARIZATION = 0.002
REFERENCE_SIDE = 128


def frame_regularization(height: int, width: int) -> float:
    """The Tikhonov weight of ``heightfield.regularization: auto`` for (height, width) frames:
    from 128 px up, the same damping in frame lengths at every size.

    Smaller frames keep the 128 px weight: four times it at 64 px took the 64 px sph_tank's
    heights from 3.3 to 4.2 mm (docs/BENCHMARKS.md, 'The same patch at other pixel counts').

    >>> frame_regularization(64, 64), frame_regularization(128, 128)
    (0.002, 0.002)
    >>> frame_regularization(256, 512) * 16
    0.002
    """
    side = max(height, width, REFERENCE_SIDE)
    return REFERENCE_REGULARIZATION * (REFERENCE_SIDE / side) ** 2


def pentland_sfs(
    reflectance: torch.Tensor,
    light: Light,
    regularization: float | None = None,
    pad: bool = True,
    plane: bool = True,
) -> torch.Tensor:
    """Heights (T, 1, H, W) in pixel units from reflectance images (T, 1, H, W).

    Args:
        reflectance: ``R = n . l`` per pixel (see
            :meth:`~torchfluid.imaging.ImageModel.reflectance`).
        light: the light.
        regularization: Tikhonov weight relative to ``sin(slant)^2``; None: the frame size's
            (:func:`frame_regularization`).
        pad: zero-pad to twice the size before the FFT.
        plane: add the mean slope read from the mean reflectance (only meaningful when the
            reflectance is absolute).

    >>> z = pentland_sfs(torch.rand(2, 1, 16, 16), Light(45.0, 45.0))
    >>> z.shape
    torch.Size([2, 1, 16, 16])
    """
    check_frames(reflectance)
    t, _, h, w = reflectance.shape
    if regularization is None:
        regularization = frame_regularization(h, w)
    if regularization <= 0:
        raise ValueError(f"regularization must be > 0, got {regularization}")
    e = reflectance - reflectance.mean(dim=(-2, -1), keepdim=True)
    hp, wp = (2 * h, 2 * w) if pad else (h, w)
    if pad:
        e = F.pad(e, (0, wp - w, 0, hp - h))
    sin_s = math.sin(light.slant)
    if sin_s == 0.0:
        sin_s = 1e-6  # an exactly overhead light: nothing is linear in z; keep the maths finite
    ky = 2 * math.pi * torch.fft.fftfreq(hp, device=e.device, dtype=e.dtype)
    kx = 2 * math.pi * torch.fft.rfftfreq(wp, device=e.device, dtype=e.dtype)
    # G = -i sin(s) (cos t sin kx + sin t sin ky) = i * g with g real
    g = -sin_s * (
        math.cos(light.tilt) * torch.sin(kx)[None, :]
        + math.sin(light.tilt) * torch.sin(ky)[:, None]
    )
    e_hat = torch.fft.rfft2(e)
    # conj(G) = -i g
    z_hat = (-1j * g) * e_hat / (g * g + regularization * sin_s * sin_s)
    z_hat[..., 0, 0] = 0
    z = torch.fft.irfft2(z_hat, s=(hp, wp))[..., :h, :w]
    z = z.to(reflectance.dtype)
    return with_mean_slope(z, reflectance, light) if plane else z


def with_mean_slope(waves: torch.Tensor, reflectance: torch.Tensor, light: Light) -> torch.Tensor:
    """``waves`` (T, 1, H, W, pixel units, no mean slope) plus the plane along the light's tilt
    that the mean of the absolute ``reflectance`` shows (:func:`mean_slope_along_light`).

    >>> light = Light(0.0, 45.0)
    >>> s = torch.tensor(0.2)
    >>> r = (math.cos(light.slant) - math.sin(light.slant) * s) / torch.sqrt(1 + s * s)
    >>> z = with_mean_slope(torch.zeros(1, 1, 4, 4), r.expand(1, 1, 4, 4), light)
    >>> along, across = z[0, 0, 0, 1] - z[0, 0, 0, 0], z[0, 0, 1, 0] - z[0, 0, 0, 0]
    >>> round(float(along), 4), round(float(across), 4)
    (0.2, 0.0)
    """
    return _add_plane(waves, mean_slope_along_light(reflectance, waves, light), light)


def with_agreed_mean_slope(
    waves: torch.Tensor,
    reflectance: torch.Tensor,
    light: Light,
    regularization: float | None = None,
    frames_ok: torch.Tensor | None = None,
) -> torch.Tensor:
    """:func:`with_mean_slope` for heights from another stage, where two readings of the plane
    agree.

    The mean brightness falls with the waves' own slope energy as well as with a tilt, so the
    plane read from it is only as good as the waves' darkening. It is read twice: with
    ``waves``' darkening and with that of this module's linear heights of the same frames. A
    frame gets ``waves``' plane only where the two have the same sign and differ by at most
    :data:`PLANE_AGREEMENT` of the larger; and not where ``frames_ok`` (T,) is False.

    >>> light = Light(0.0, 45.0)
    >>> s = torch.tensor(0.2)
    >>> r = (math.cos(light.slant) - math.sin(light.slant) * s) / torch.sqrt(1 + s * s)
    >>> z = with_agreed_mean_slope(torch.zeros(1, 1, 8, 8), r.expand(1, 1, 8, 8), light)
    >>> round(float(z[0, 0, 0, 1] - z[0, 0, 0, 0]), 4)  # flat waves: both readings agree
    0.2
    """
    slope = mean_slope_along_light(reflectance, waves, light)
    linear = pentland_sfs(reflectance, light, regularization, plane=False)
    other = mean_slope_along_light(reflectance, linear, light)
    agree = (slope * other > 0) & (
        (slope - other).abs() <= PLANE_AGREEMENT * torch.maximum(slope.abs(), other.abs())
    )
    if frames_ok is not None:
        agree = agree & frames_ok.view(-1, 1, 1, 1)
    return _add_plane(waves, torch.where(agree, slope, torch.zeros_like(slope)), light)


def _add_plane(waves: torch.Tensor, slope: torch.Tensor, light: Light) -> torch.Tensor:
    """``waves`` plus the zero-mean plane of slope ``slope`` (T, 1, 1, 1) along the light's tilt."""
    h, w = waves.shape[-2:]
    cols = torch.arange(w, device=waves.device, dtype=waves.dtype)
    rows = torch.arange(h, device=waves.device, dtype=waves.dtype)
    ramp = math.cos(light.tilt) * cols[None, :] + math.sin(light.tilt) * rows[:, None]
    return waves + slope * (ramp - ramp.mean())


def mean_slope_along_light(
    reflectance: torch.Tensor, waves: torch.Tensor, light: Light, iterations: int = 5
) -> torch.Tensor:
    """Slope ``s`` (T, 1, 1, 1) of the plane along the light's tilt that, added to ``waves``
    (zero-mean-slope heights, pixel units), gives the mean of ``reflectance`` under the exact
    Lambertian ``(cos(sigma) - sin(sigma) (cos(tau) p + sin(tau) q)) / sqrt(1 + p^2 + q^2)``.

    The waves' own slopes darken the mean image (the second-order term); solving with them in
    keeps that from being read as a tilt. Newton's method, bounded to
    ``|s| <= MAX_PLANE_SLOPE``; zero under a near-overhead light (no first-order signal).

    >>> light = Light(0.0, 45.0)
    >>> flat = torch.zeros(1, 1, 8, 8)
    >>> s = torch.tensor(0.3)
    >>> r = (math.cos(light.slant) - math.sin(light.slant) * s) / torch.sqrt(1 + s * s)
    >>> round(float(mean_slope_along_light(r.expand(1, 1, 8, 8), flat, light)), 5)
    0.3
    """
    if math.sin(light.slant) < MIN_PLANE_SLANT_SIN:
        # Near-overhead light: a tilt changes the mean brightness by second order only, and
        # the mean says nothing reliable about it.
        return torch.zeros_like(reflectance.mean(dim=(-2, -1), keepdim=True))
    c, sn = math.cos(light.slant), math.sin(light.slant)
    ct, st = math.cos(light.tilt), math.sin(light.tilt)
    zy, zx = torch.gradient(waves.double(), dim=(-2, -1))
    # With the plane's slope s along the light, the slope along the light is a + s and the
    # squared gradient g + 2 a s + s^2: two fields computed once, then one pass per iteration.
    along = ct * zx + st * zy
    squared = zx * zx + zy * zy
    target = reflectance.double().mean(dim=(-2, -1), keepdim=True)

    def mean_r_and_slope(s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The mean reflectance at plane slope ``s`` and its derivative in ``s``."""
        numerator = c - sn * (along + s)
        inv_norm = torch.rsqrt(1 + squared + 2 * s * along + s * s)
        r = numerator * inv_norm
        dr = (-sn - numerator * (along + s) * inv_norm * inv_norm) * inv_norm
        return r.mean(dim=(-2, -1), keepdim=True), dr.mean(dim=(-2, -1), keepdim=True)

    # The mean is monotone in s on [-MAX_PLANE_SLOPE, MAX_PLANE_SLOPE] (slopes < 1 here); a mean
    # outside its range there (a saturated or specular frame) pins the slope to the bound.
    at_zero, _ = mean_r_and_slope(torch.zeros_like(target))
    slope = ((at_zero - target) / sn).clamp(-MAX_PLANE_SLOPE, MAX_PLANE_SLOPE)
    for _ in range(iterations):
        f, df = mean_r_and_slope(slope)
        step = (f - target) / torch.where(df.abs() > 1e-9, df, torch.full_like(df, -sn))
        slope = (slope - step).clamp(-MAX_PLANE_SLOPE, MAX_PLANE_SLOPE)
    return slope.to(reflectance.dtype)


class Pentland(ShadingStage):
    """Linear Fourier-domain SFS (see the module doc) as a height-field stage.

    Args:
        model: the light and camera assumed (the scene's); gives the pixel size.
        height_scale: multiplier from pixel units to ``pixel_size`` metres.
        regularization: Tikhonov weight relative to ``sin(slant)^2``; None: the frame size's
            (:func:`frame_regularization`).

    >>> stage = Pentland(ImageModel(Light(45.0, 45.0), 0.01), regularization=0.01)
    >>> stage(torch.rand(2, 1, 16, 16)).mean(dim=(1, 2, 3)).abs().max() < 1e-6  # zero-mean
    tensor(True)
    """

    def __init__(
        self, model: ImageModel, *, height_scale: float = 1.0,
        regularization: float | None = None,
    ) -> None:
        super().__init__(model, height_scale)
        self.regularization = None if regularization is None else float(regularization)

    def estimate(self, frames: torch.Tensor) -> torch.Tensor:
        e = self.model.reflectance(frames)
        return pentland_sfs(e, self.model.light, self.regularization, plane=self.model.absolute)

    def extra_repr(self) -> str:
        weight = "auto" if self.regularization is None else f"{self.regularization:g}"
        return f"regularization={weight}, " + super().extra_repr()


def configured_regularization(cfg: Config) -> float | None:
    """``heightfield.regularization`` as the stages take it (None: ``auto``)."""
    weight = cfg.heightfield.regularization
    return None if weight == "auto" else float(weight)


@register_stage("pentland")
def _build_pentland(cfg: Config) -> Pentland:
    return Pentland(
        ImageModel.from_config(cfg), height_scale=cfg.heightfield.height_scale,
        regularization=configured_regularization(cfg),
    )
