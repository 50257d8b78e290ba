"""The :class:`HeightFieldStage` interface, the stage registry, and the shading stages' base class
(:class:`ShadingStage`, which inverts a known :class:`~torchfluid.imaging.ImageModel`)."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable

import torch
from torch import nn

from torchfluid.config import Config
from torchfluid.errors import ConfigError
from torchfluid.imaging import NEAR_OVERHEAD_SIN, ImageModel, check_frames, clipped_fraction

StageBuilder = Callable[[Config], "HeightFieldStage"]

#: Registered stages: name -> builder ``fn(cfg) -> HeightFieldStage``.
STAGES: dict[str, StageBuilder] = {}
#: Names of the classical (non-learned) stages, the ones ``bench sfs`` measures.
CLASSICAL_STAGES: list[str] = []


def register_stage(name: str, classical: bool = True) -> Callable[[StageBuilder], StageBuilder]:
    """Register a builder ``fn(cfg) -> HeightFieldStage`` as ``heightfield.stage = name``."""

    def register(fn: StageBuilder) -> StageBuilder:
        STAGES[name] = fn
        if classical and name not in CLASSICAL_STAGES:
            CLASSICAL_STAGES.append(name)
        return fn

    return register


def build_stage(cfg: Config, device: torch.device | str = "cpu") -> HeightFieldStage:
    """The stage ``cfg.heightfield.stage``, on ``device``, in eval mode.

    >>> from torchfluid.config import load_config
    >>> build_stage(load_config(None)).__class__.__name__
    'Pentland'
    """
    name = cfg.heightfield.stage
    if name not in STAGES:
        raise ConfigError(
            f"heightfield.stage = {name!r} is not a registered stage; choose one of: "
            f"{', '.join(sorted(STAGES))}"
        )
    return STAGES[name](cfg).to(device).eval()


def stage_warnings(cfg: Config) -> list[str]:
    """What makes ``cfg``'s height-field stage unreliable before any frame is seen (empty if
    nothing): a near-overhead light for a Lambertian (classical) stage.

    Under such a light brightness reads as ``|grad z|^2`` rather than slope. The stages then
    return heights of the wrong shape, and the guided fluid follows them: at the paper's light
    (slant 0.81 deg) the fluid surface ends 1.1-3.4x the waves' standard deviation from the
    truth, against 0.5 at an oblique light.

    >>> from torchfluid.config import load_config
    >>> stage_warnings(load_config(None, ["light.slant_deg=45"]))
    []
    >>> stage_warnings(load_config(None, ["light.slant_deg=0.81"]))[0][:47]
    'light.slant_deg = 0.81: the light is within 2.9'
    """
    if cfg.heightfield.stage not in CLASSICAL_STAGES:
        return []
    slant = math.radians(cfg.light.slant_deg)
    if math.sin(slant) >= NEAR_OVERHEAD_SIN:
        return []
    limit = math.degrees(math.asin(NEAR_OVERHEAD_SIN))
    return [
        f"light.slant_deg = {cfg.light.slant_deg:g}: the light is within {limit:.1f} deg of "
        "overhead, where the shading carries almost no slope signal; heightfield.stage "
        f"{cfg.heightfield.stage} returns unreliable heights there and the fluid follows them "
        "(docs/BENCHMARKS.md, 'Failure cases'); use a light at least 3 deg oblique"
    ]


class HeightFieldStage(nn.Module, ABC):
    """Frames (T, 1, H, W) in [0, 1] -> heights (T, 1, H, W) in metres, relative to rest level.

    Subclasses implement :meth:`estimate`, which returns heights in pixel units (one unit = the
    width of a pixel, height up towards the camera). :meth:`forward` scales them to metres by
    ``pixel_size * height_scale`` and removes each frame's mean: the input says nothing about the
    absolute level, so the rest level is taken as the frame's mean height.

    Args:
        pixel_size: pixel size in metres.
        height_scale: extra multiplier of the heights (calibration).
    """

    def __init__(self, pixel_size: float, height_scale: float = 1.0) -> None:
        super().__init__()
        if pixel_size <= 0 or height_scale <= 0:
            raise ValueError(
                f"pixel_size and height_scale must be > 0, got {pixel_size}, {height_scale}"
            )
        self.pixel_size = float(pixel_size)
        self.height_scale = float(height_scale)

    @abstractmethod
    def estimate(self, frames: torch.Tensor) -> torch.Tensor:
        """Heights (T, 1, H, W) in pixel units (any offset) from checked frames."""

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        check_frames(frames)
        lo, hi = float(frames.min()), float(frames.max())
        if lo < -1e-3 or hi > 1.0 + 1e-3:
            raise ValueError(f"frames must be in [0, 1], got values in [{lo:.4g}, {hi:.4g}]")
        z = self.estimate(frames) * (self.pixel_size * self.height_scale)
        return z - z.mean(dim=(-2, -1), keepdim=True)

    def overbright_fraction(self, frames: torch.Tensor) -> torch.Tensor:
        """(T,) share of each frame's pixels brighter than the stage can read: those the sensor
        clipped (:func:`~torchfluid.imaging.clipped_fraction`), and for a
        :class:`ShadingStage` those brighter than its image model allows."""
        return clipped_fraction(frames)

    def extra_repr(self) -> str:
        return f"pixel_size={self.pixel_size:g}, height_scale={self.height_scale:g}"


class ShadingStage(HeightFieldStage):
    """A classical stage that inverts a known light: it turns brightness into reflectance with its
    :class:`~torchfluid.imaging.ImageModel` (:meth:`~torchfluid.imaging.ImageModel.reflectance`)
    before its own inversion.

    Args:
        model: the light and camera assumed (the scene's); gives the pixel size.
        height_scale: multiplier from pixel units to ``pixel_size`` metres.

    Raises:
        TypeError: ``model`` is not an :class:`~torchfluid.imaging.ImageModel`.
    """

    def __init__(self, model: ImageModel, height_scale: float = 1.0) -> None:
        if not isinstance(model, ImageModel):
            raise TypeError(f"model must be an ImageModel, got {type(model).__name__}")
        super().__init__(model.pixel_size, height_scale)
        self.model = model

    def overbright_fraction(self, frames: torch.Tensor) -> torch.Tensor:
        """(T,) share of each frame's pixels brighter than the image model allows
        (:meth:`~torchfluid.imaging.ImageModel.overbright_fraction`)."""
        return self.model.overbright_fraction(frames)

    def extra_repr(self) -> str:
        return f"{self.model}, height_scale={self.height_scale:g}"
