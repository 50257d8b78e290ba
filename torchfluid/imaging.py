"""The image model: how the camera turns a height field into pixel values, and pixel values back
into the reflectance that shape from shading inverts.

Conventions (used everywhere in torchfluid):

* The camera is orthographic and looks straight down on the water; ``z`` is height, up towards
  the camera. Image column ``j`` runs along ``x``, image row ``i`` along ``y`` (see
  :mod:`torchfluid.grid`).
* The light is a direction at infinity given by tilt ``tau`` (azimuth in the image plane, measured
  from ``+x`` towards ``+y``) and slant ``sigma`` (angle from the view axis ``+z``). The unit vector
  towards the light is ``l = (cos tau sin sigma, sin tau sin sigma, cos sigma)``.
* Tsai and Shah (1994) work with depth ``Z = -z`` (away from the camera) in pixel units, with
  ``p = dZ/dx``, ``q = dZ/dy``, and the Lambertian reflectance map

      R(p, q) = (1 + p Ps + q Qs) / (sqrt(1 + p^2 + q^2) sqrt(1 + Ps^2 + Qs^2)),
      Ps = cos tau tan sigma,   Qs = sin tau tan sigma,

  which equals ``n . l`` for the upward normal ``n = (-dz/dx, -dz/dy, 1) / |.|`` of the height
  field ``z`` (:func:`lambert_cosine`).

The paper's light, tilt 45 deg and slant 0.81 deg, gives ``Ps = Qs = 0.0100``: the value the
original Tsai-Shah code substitutes for an overhead light (``Ps = Qs = 0``, where its update
never moves away from ``Z = 0``). :meth:`Light.gradient_space` applies the same fallback.

An :class:`ImageModel` holds the light and the camera. Forwards
(:func:`torchfluid.render.lambert.render_lambert`), a height field becomes the image

    I_lin = exposure (albedo max(0, n . l) + ambient + specular max(0, n . h)^shininess) (+ noise)
    I     = encode(clip(I_lin, 0, 1))                           (then 8 bits if quantize)

with the Blinn-Phong half vector ``h = (l + v) / |l + v|`` for the view direction ``v = +z`` and
the camera's tone curve ``encode`` (:func:`encode_tone`: linear, sRGB, or a power law
``I = I_lin ** (1 / gamma)``). Backwards (:meth:`ImageModel.reflectance`), frames are first
linearized (:func:`decode_tone`), and the ``brightness`` mode turns ``I_lin`` into the reflectance
``R = n . l``: ``shading`` with the albedo known, ``mean`` with the albedo read from each frame's
mean brightness. With noise, specular and quantization off, ``shading`` reads back exactly the
``n . l`` rendered.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from torchfluid.errors import ConfigError

#: Ps = Qs used by the original Tsai-Shah code when the light is exactly overhead.
OVERHEAD_FALLBACK = 0.01
#: Below this sin(slant) (about 2.9 deg) the light counts as overhead: the image's linear term in
#: the slopes, which the Lambertian stages invert, is then smaller than its quadratic term for
#: slopes above 0.1 (docs/BENCHMARKS.md, "Failure cases").
NEAR_OVERHEAD_SIN = 0.05

#: How :meth:`ImageModel.reflectance` turns linear brightness into reflectance.
BRIGHTNESS_MODES = ("shading", "mean", "raw")
#: Named tone curves (besides a power law, given as its exponent).
TONE_CURVES = ("linear", "srgb")


def _check_tone(gamma: float | str) -> None:
    if isinstance(gamma, str):
        if gamma not in TONE_CURVES:
            raise ValueError(f"gamma must be one of {TONE_CURVES} or a number > 0, got {gamma!r}")
    elif not (isinstance(gamma, (int, float)) and math.isfinite(gamma) and gamma > 0):
        raise ValueError(f"gamma must be one of {TONE_CURVES} or a number > 0, got {gamma!r}")


def decode_tone(frames: torch.Tensor, gamma: float | str) -> torch.Tensor:
    """Linear brightness of stored frames in [0, 1]: the inverse of the camera's tone curve.

    ``gamma`` is ``"linear"`` (or 1), ``"srgb"`` (IEC 61966-2-1) or the exponent ``g`` of a
    power law, ``I_lin = I ** g``.

    >>> decode_tone(torch.tensor([0.0, 0.5, 1.0]), "srgb")
    tensor([0.0000, 0.2140, 1.0000])
    """
    _check_tone(gamma)
    if gamma == "linear" or gamma == 1.0:
        return frames
    if gamma == "srgb":
        return torch.where(frames <= 0.04045, frames / 12.92, ((frames + 0.055) / 1.055) ** 2.4)
    return frames.clamp(min=0.0) ** float(gamma)


def encode_tone(linear: torch.Tensor, gamma: float | str) -> torch.Tensor:
    """The camera's tone curve of linear brightness in [0, 1] (the inverse of
    :func:`decode_tone`); black stays black with a finite (zero) gradient.

    >>> encode_tone(decode_tone(torch.tensor([0.2, 0.7]), "srgb"), "srgb")
    tensor([0.2000, 0.7000])
    """
    _check_tone(gamma)
    if gamma == "linear" or gamma == 1.0:
        return linear
    safe = linear.clamp(min=torch.finfo(linear.dtype).tiny)
    if gamma == "srgb":
        encoded = torch.where(safe <= 0.0031308, 12.92 * safe,
                              1.055 * safe ** (1 / 2.4) - 0.055)
    else:
        encoded = safe ** (1.0 / float(gamma))
    return torch.where(linear > 0.0, encoded, linear)
#: Reflectance above which a pixel is brighter than a Lambertian surface can be
#: (``R = n . l <= 1``), with 2 % for sensor noise.
OVERBRIGHT_REFLECTANCE = 1.02
#: A pixel at or above this brightness (250 of 255) is clipped by the sensor, its true
#: brightness unknown (a sun glint, an exposure too long); a codec brings a clipped 255 back a
#: code or two lower (an H.264 or MPEG-4 file: 254).
CLIPPED_BRIGHTNESS = 250 / 255


def clipped_pixels(frames: torch.Tensor) -> torch.Tensor:
    """Which pixels of the frames are at the sensor's ceiling (:data:`CLIPPED_BRIGHTNESS`)."""
    return frames >= CLIPPED_BRIGHTNESS


def clipped_fraction(frames: torch.Tensor) -> torch.Tensor:
    """(T,) share of each of (T, 1, H, W) frames' pixels at the sensor's ceiling
    (:func:`clipped_pixels`).

    >>> clipped_fraction(torch.tensor([1.0, 0.5, 0.996, 0.2]).view(1, 1, 2, 2)).tolist()
    [0.5]
    """
    return clipped_pixels(frames).float().mean(dim=(1, 2, 3))


@dataclass(frozen=True)
class Light:
    """A directional light given by tilt and slant in degrees.

    Args:
        tilt_deg: azimuth tau in the image plane, from +x towards +y, degrees.
        slant_deg: angle sigma between the light and the view axis, degrees, in [0, 90).

    >>> Light(45.0, 0.81).gradient_space()
    (0.0099..., 0.0099...)
    """

    tilt_deg: float = 45.0
    slant_deg: float = 0.81

    def __post_init__(self) -> None:
        if not 0.0 <= self.slant_deg < 90.0:
            raise ValueError(f"slant_deg must be in [0, 90), got {self.slant_deg}")

    @classmethod
    def from_config(cls, cfg) -> Light:
        """From a :class:`~torchfluid.config.LightConfig` whose angles are given (``auto`` ones
        are estimated from the frames first: :mod:`torchfluid.heightfield.light_estimate`)."""
        if cfg.tilt_deg == "auto" or cfg.slant_deg == "auto":
            raise ConfigError(
                "the light is 'auto' here: it is estimated from an input's frames "
                "(torchfluid.pipeline.Reconstructor.for_input); give light.tilt_deg and "
                "light.slant_deg to use it without an input"
            )
        return cls(float(cfg.tilt_deg), float(cfg.slant_deg))

    @classmethod
    def from_direction(cls, direction) -> Light:
        """From a vector towards the light ``(lx, ly, lz)`` (any length, ``lz > 0``); the tilt
        in [0, 360) deg.

        >>> Light.from_direction((0.0, 1.0, 1.0))
        Light(tilt_deg=90.0, slant_deg=45.0)
        """
        lx, ly, lz = (float(v) for v in direction)
        norm = math.sqrt(lx * lx + ly * ly + lz * lz)
        if not norm > 0 or not lz > 0:
            raise ValueError(f"a light direction needs lz > 0, got {(lx, ly, lz)}")
        tilt = math.degrees(math.atan2(ly, lx)) % 360.0
        slant = math.degrees(math.acos(min(1.0, lz / norm)))
        return cls(round(tilt, 10), round(slant, 10))

    def angle_to(self, other: Light) -> float:
        """Angle in degrees between this light's direction and ``other``'s.

        >>> round(Light(0.0, 45.0).angle_to(Light(180.0, 45.0)), 6)
        90.0
        """
        a, b = self.direction(), other.direction()
        dot = sum(x * y for x, y in zip(a, b, strict=True))
        return math.degrees(math.acos(max(-1.0, min(1.0, dot))))

    @property
    def tilt(self) -> float:
        """Tilt tau in radians."""
        return math.radians(self.tilt_deg)

    @property
    def slant(self) -> float:
        """Slant sigma in radians."""
        return math.radians(self.slant_deg)

    def direction(self) -> tuple[float, float, float]:
        """Unit vector towards the light, ``(lx, ly, lz)`` in (x, y, z-up)."""
        s = math.sin(self.slant)
        return (math.cos(self.tilt) * s, math.sin(self.tilt) * s, math.cos(self.slant))

    def gradient_space(self, overhead_fallback: bool = True) -> tuple[float, float]:
        """Tsai-Shah's ``(Ps, Qs) = (cos tau tan sigma, sin tau tan sigma)``.

        Args:
            overhead_fallback: for an exactly overhead light (slant 0) return
                ``(0.01, 0.01)`` as the original code does; otherwise ``(0, 0)``.
        """
        if self.slant_deg == 0.0 and overhead_fallback:
            return (OVERHEAD_FALLBACK, OVERHEAD_FALLBACK)
        t = math.tan(self.slant)
        return (math.cos(self.tilt) * t, math.sin(self.tilt) * t)


def lambert_cosine(dzdx: torch.Tensor, dzdy: torch.Tensor, light: Light) -> torch.Tensor:
    """``n . l`` (not clamped) for slopes ``dz/dx``, ``dz/dy``; equals Tsai-Shah's R(p, q).

    >>> light = Light(0.0, 60.0)
    >>> round(float(lambert_cosine(torch.tensor(0.0), torch.tensor(0.0), light)), 4)  # cos 60
    0.5
    """
    return _cosine_and_inverse_norm(dzdx, dzdy, light)[0]


def _cosine_and_inverse_norm(
    dzdx: torch.Tensor, dzdy: torch.Tensor, light: Light
) -> tuple[torch.Tensor, torch.Tensor]:
    lx, ly, lz = light.direction()
    inv_norm = torch.rsqrt(1.0 + dzdx * dzdx + dzdy * dzdy)
    return (lz - lx * dzdx - ly * dzdy) * inv_norm, inv_norm


def lambert_cosine_and_derivatives(
    dzdx: torch.Tensor, dzdy: torch.Tensor, light: Light
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`lambert_cosine` and its derivatives with respect to ``dz/dx`` and ``dz/dy``.

    >>> p = torch.tensor(0.3, requires_grad=True)
    >>> c, dc_dp, _ = lambert_cosine_and_derivatives(p, torch.tensor(-0.2), Light(30.0, 40.0))
    >>> bool(torch.isclose(torch.autograd.grad(c, p)[0], dc_dp))
    True
    """
    lx, ly, _ = light.direction()
    cosine, inv_norm = _cosine_and_inverse_norm(dzdx, dzdy, light)
    return (cosine, -(lx + cosine * dzdx * inv_norm) * inv_norm,
            -(ly + cosine * dzdy * inv_norm) * inv_norm)


def check_frames(frames: torch.Tensor) -> None:
    """Raise TypeError/ValueError unless ``frames`` is a (T, 1, H, W) float tensor, H, W >= 2."""
    if not isinstance(frames, torch.Tensor):
        raise TypeError(f"frames must be a torch.Tensor, got {type(frames).__name__}")
    if frames.ndim != 4 or frames.shape[1] != 1:
        raise ValueError(f"frames must have shape (T, 1, H, W), got {tuple(frames.shape)}")
    if not frames.is_floating_point():
        raise TypeError(f"frames must be floating point in [0, 1], got {frames.dtype}")
    if frames.shape[-1] < 2 or frames.shape[-2] < 2:
        raise ValueError(f"frames need at least 2x2 pixels, got {tuple(frames.shape)}")


def input_pixel_size(cfg) -> float:
    """Pixel size in metres of the input of a :class:`~torchfluid.config.Config`: the video's
    ``video.pixel_size``, or the scene's ``extent / resolution``.

    >>> from torchfluid.config import load_config
    >>> input_pixel_size(load_config(None, ["scene.extent=2", "scene.resolution=64"]))
    0.03125
    """
    if cfg.video.path is not None:
        return float(cfg.video.pixel_size)
    return float(cfg.scene.extent) / int(cfg.scene.resolution)


def brightness_mode(cfg) -> str:
    """``heightfield.brightness`` with ``auto`` resolved: ``shading`` for a scene and for a video
    whose camera albedo is given (``video.camera.albedo``), ``mean`` for a video otherwise.

    >>> from torchfluid.config import load_config
    >>> brightness_mode(load_config(None)), brightness_mode(load_config(None, ["video.path=a.mp4"]))
    ('shading', 'mean')
    >>> brightness_mode(load_config(None, ["video.path=a.mp4", "video.camera.albedo=0.7"]))
    'shading'
    """
    mode = cfg.heightfield.brightness
    if mode != "auto":
        return mode
    if cfg.video.path is None:
        return "shading"
    return "mean" if cfg.video.camera.albedo == "auto" else "shading"


@dataclass(frozen=True)
class ImageModel:
    """How the camera turns a height field into pixel values and back (see the module doc).

    The defaults beyond the light and the pixel size are the ideal camera of the original
    Tsai-Shah code: albedo 1, no ambient, linear, frames read as reflectance (``raw``).

    Args:
        light: the light.
        pixel_size: pixel size in metres.
        albedo: brightness of a surface facing the light (linear units, before the exposure).
        ambient: constant added to every pixel (linear units, before the exposure).
        gamma: the tone curve of the stored frames (:func:`decode_tone`): ``"linear"``,
            ``"srgb"`` or the exponent of a power law (1 = linear).
        brightness: how :meth:`reflectance` reads linear brightness ``B = I_lin / exposure``:
            ``"shading"`` ``(B - ambient) / albedo``, clipped at 1 (the camera is known);
            ``"mean"`` ``(B - ambient) / a`` with each frame's own albedo
            ``a = (mean(B) - ambient) / cos(slant)`` (:meth:`frame_albedo`: a level surface
            reflects ``cos(slant)``, which small zero-mean waves keep on average; the frame's mean
            slope, a plane, is then zero by construction); ``"raw"`` ``I_lin``.
        exposure: multiplier of the linear brightness (``I_lin = exposure B``).
        specular: weight of a Blinn-Phong highlight in rendered frames (0 = none).
        shininess: Blinn-Phong exponent.
        noise_std: std of the additive Gaussian sensor noise of rendered frames (0 = none).
        quantize: rendered frames are rounded to 8 bits.

    >>> model = ImageModel(Light(0.0, 60.0), 0.01, albedo=0.8, ambient=0.1, brightness="shading")
    >>> model.reflectance(torch.full((1, 1, 2, 2), 0.5)).flatten().tolist()
    [0.5, 0.5, 0.5, 0.5]
    """

    light: Light
    pixel_size: float
    albedo: float = 1.0
    ambient: float = 0.0
    gamma: float | str = 1.0
    brightness: str = "raw"
    specular: float = 0.0
    shininess: float = 50.0
    noise_std: float = 0.0
    quantize: bool = False
    exposure: float = 1.0

    def __post_init__(self) -> None:
        if not isinstance(self.light, Light):
            raise TypeError(f"light must be a Light, got {type(self.light).__name__}")
        if self.brightness not in BRIGHTNESS_MODES:
            raise ValueError(
                f"brightness mode must be one of {BRIGHTNESS_MODES}, got {self.brightness!r}"
            )
        _check_tone(self.gamma)
        if not self.pixel_size > 0 or not self.shininess > 0 or not self.exposure > 0:
            raise ValueError(
                "pixel_size, shininess and exposure must be > 0, got "
                f"{self.pixel_size}, {self.shininess}, {self.exposure}"
            )
        if min(self.albedo, self.ambient, self.specular, self.noise_std) < 0:
            raise ValueError(
                "albedo, ambient, specular and noise_std must be >= 0, got "
                f"{self.albedo}, {self.ambient}, {self.specular}, {self.noise_std}"
            )

    @classmethod
    def from_config(cls, cfg) -> ImageModel:
        """The camera the height-field stages of a :class:`~torchfluid.config.Config` assume.

        The light is ``cfg.light``, the pixel size the input's (:func:`input_pixel_size`), the
        mode ``heightfield.brightness`` with ``auto`` resolved (:func:`brightness_mode`). For a
        scene the camera is ``cfg.scene.shading`` (albedo, ambient; linear frames); for a video
        it is ``cfg.video.camera`` (tone curve, exposure, albedo, ambient). No specular, noise or
        quantization.

        Raises:
            ConfigError: ``brightness: shading`` for a video whose albedo is not given.

        >>> from torchfluid.config import load_config
        >>> ImageModel.from_config(load_config(None, ["scene.resolution=64"])).pixel_size
        0.015625
        """
        mode = brightness_mode(cfg)
        common = {"light": Light.from_config(cfg.light), "pixel_size": input_pixel_size(cfg),
                  "brightness": mode}
        if cfg.video.path is None:
            shading = cfg.scene.shading
            return cls(**common, albedo=float(shading.albedo), ambient=float(shading.ambient))
        camera = cfg.video.camera
        if camera.albedo == "auto" and mode == "shading":
            raise ConfigError(
                "heightfield.brightness = 'shading' reads the camera's albedo: set "
                "video.camera.albedo (or use brightness auto or mean to read it from the frames)"
            )
        return cls(
            **common, albedo=1.0 if camera.albedo == "auto" else float(camera.albedo),
            ambient=float(camera.ambient), gamma=camera.gamma, exposure=float(camera.exposure),
        )

    @classmethod
    def from_shading(cls, light: Light, shading, pixel_size: float) -> ImageModel:
        """The synthetic camera of a scene: a light, a :class:`~torchfluid.config.ShadingConfig`
        and the pixel size; its frames read back with the camera known (``shading``).

        >>> from torchfluid.config import ShadingConfig
        >>> ImageModel.from_shading(Light(), ShadingConfig(), 0.01).quantize
        True
        """
        return cls(
            light=light,
            pixel_size=float(pixel_size),
            albedo=float(shading.albedo),
            ambient=float(shading.ambient),
            brightness="shading",
            specular=float(shading.specular),
            shininess=float(shading.shininess),
            noise_std=float(shading.noise_std),
            quantize=bool(shading.quantize),
        )

    @property
    def absolute(self) -> bool:
        """Whether the reflectance is absolute (``shading``: the albedo is known), so that a
        frame's mean brightness says something about its mean slope (a plane)."""
        return self.brightness == "shading"

    def linearize(self, frames: torch.Tensor) -> torch.Tensor:
        """Linear brightness of the frames (:func:`decode_tone`): the frames themselves when the
        tone curve is linear.

        >>> ImageModel(Light(), 0.01, gamma=2.0).linearize(torch.tensor([0.5, 1.0]))
        tensor([0.2500, 1.0000])
        """
        return decode_tone(frames, self.gamma)

    def frame_albedo(self, frames: torch.Tensor) -> torch.Tensor:
        """(T,) each frame's albedo as ``mean`` reads it: ``(mean(B) - ambient) / cos(slant)``
        with ``B`` the linear brightness over the exposure.

        >>> model = ImageModel(Light(0.0, 60.0), 0.01, ambient=0.1, brightness="mean")
        >>> [round(a, 4) for a in model.frame_albedo(torch.full((1, 1, 4, 4), 0.5)).tolist()]
        [0.8]
        """
        brightness = self.linearize(frames) / self.exposure
        mean = brightness.mean(dim=(-3, -2, -1)) - self.ambient
        return mean.clamp(min=1e-6) / math.cos(self.light.slant)

    def unlit(self, frames: torch.Tensor) -> torch.Tensor | None:
        """(T,) whether each frame's mean linear brightness is no more than the ambient, so that
        ``mean`` has no albedo to read from it (:meth:`frame_albedo` is then ~0, and the
        reflectance it divides by it is noise magnified a millionfold); None unless ``mean``.

        >>> ImageModel(Light(), 0.01, ambient=0.1, brightness="mean").unlit(
        ...     torch.tensor([0.05, 0.5]).view(2, 1, 1, 1)).tolist()
        [True, False]
        """
        if self.brightness != "mean":
            return None
        brightness = self.linearize(frames) / self.exposure
        return brightness.mean(dim=(-3, -2, -1)) <= self.ambient

    def _reflectance(self, frames: torch.Tensor) -> torch.Tensor:
        """:meth:`reflectance` before the clip at 1."""
        check_frames(frames)
        if self.brightness == "raw":
            return self.linearize(frames)
        brightness = self.linearize(frames) / self.exposure
        if self.brightness == "shading":
            if self.albedo <= 0:
                raise ValueError(f"albedo must be > 0 to read shading, got {self.albedo}")
            return (brightness - self.ambient) / self.albedo
        albedo = self.frame_albedo(frames)[:, None, None, None]
        return (brightness - self.ambient) / albedo

    def reflectance(self, frames: torch.Tensor) -> torch.Tensor:
        """The reflectance ``R = n . l`` of (T, 1, H, W) frames, for shape from shading to invert.

        With the camera known (``shading``), ``R`` is clipped at 1: no Lambertian surface is
        brighter than one facing the light, and a specular highlight read as slope would be
        inverted into a spike (clipping lowers the height error of the specular failure case from
        87 to 63 mm, docs/BENCHMARKS.md). :meth:`overbright_fraction` reports what was clipped.

        Raises:
            ValueError: ``frames`` is not (T, 1, H, W), or ``shading`` with albedo 0.
        """
        r = self._reflectance(frames)
        return r.clamp(max=1.0) if self.brightness == "shading" else r

    def overbright_fraction(self, frames: torch.Tensor) -> torch.Tensor:
        """(T,) share of each frame's pixels brighter than the model can explain: clipped by
        the sensor (:func:`clipped_fraction`; a glint, an exposure too long) in every mode, and
        with ``shading`` also those whose reflectance exceeds ``OVERBRIGHT_REFLECTANCE``
        (specular highlights, or a camera model that is not the camera's); the other modes have
        no absolute scale for that.

        >>> frames = torch.full((2, 1, 2, 2), 0.5)
        >>> frames[0, 0, 0, 0] = 0.95
        >>> model = ImageModel(Light(), 0.01, albedo=0.8, ambient=0.1, brightness="shading")
        >>> model.overbright_fraction(frames)  # (0.95 - 0.1) / 0.8 > 1.02 in one pixel of four
        tensor([0.2500, 0.0000])
        >>> ImageModel(Light(), 0.01, brightness="mean").overbright_fraction(frames).tolist()
        [0.0, 0.0]
        """
        bright = clipped_pixels(frames)
        if self.brightness == "shading":
            bright = bright | (self._reflectance(frames) > OVERBRIGHT_REFLECTANCE)
        return bright.float().mean(dim=(1, 2, 3))
