"""Scenes with ground truth: the :class:`Scene` interface, analytic scenes and the registry.

A scene is a water patch seen from above by the synthetic camera of
:mod:`torchfluid.render.lambert`: it knows its height field at any point and time, renders its
video chunk by chunk and lists its ground truth. Heights are metres relative to the rest level,
on the pixel grid of :mod:`torchfluid.grid`; the patch is ``extent x extent`` metres,
``resolution x resolution`` pixels, so ``pixel_size = extent / resolution``.

New kinds register a builder ``fn(cfg: Config) -> Scene`` with :func:`register_scene`; kinds
listed in :data:`LAZY_SCENES` live in modules imported on first use.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from torchfluid.config import Config, FaultConfig, ShadingConfig
from torchfluid.errors import ConfigError
from torchfluid.grid import pixel_centers, pixel_grid
from torchfluid.imaging import ImageModel, Light
from torchfluid.render.lambert import LambertRenderer

SceneBuilder = Callable[[Config], "Scene"]

#: Registered scene kinds: name -> builder ``fn(cfg) -> Scene``.
SCENES: dict[str, SceneBuilder] = {}

#: Kinds whose module is imported only when the kind is asked for (it may not exist yet).
LAZY_SCENES: dict[str, str] = {"sph_tank": "torchfluid.scenes.sph_tank"}


def register_scene(name: str) -> Callable[[SceneBuilder], SceneBuilder]:
    """Register ``fn(cfg) -> Scene`` as scene kind ``name`` (``scene.kind``; :func:`build_scene`
    rejects a kind that is not registered)."""

    def register(fn: SceneBuilder) -> SceneBuilder:
        SCENES[name] = fn
        return fn

    return register


def available_scenes() -> list[str]:
    """Names of every scene kind that can be built now (importing the lazy ones)."""
    for kind in LAZY_SCENES:
        _import_lazy(kind)
    return sorted(SCENES)


def _import_lazy(kind: str) -> None:
    module = LAZY_SCENES.get(kind)
    if module is None or kind in SCENES:
        return
    try:
        importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name != module:
            raise


def build_scene(cfg: Config) -> Scene:
    """The scene ``cfg.scene.kind`` built from the config.

    Raises:
        ConfigError: the kind is not registered (or its module is not available).

    >>> from torchfluid.config import load_config
    >>> build_scene(load_config(None, ["scene.resolution=16"])).pixel_size
    0.0625
    """
    kind = cfg.scene.kind
    if "auto" in (cfg.light.tilt_deg, cfg.light.slant_deg):
        raise ConfigError(
            "light: auto estimates a video's light from its frames; a synthetic scene is "
            "rendered under the light it is given: set light.tilt_deg and light.slant_deg"
        )
    if kind not in SCENES:
        _import_lazy(kind)
    if kind not in SCENES:
        have = ", ".join(sorted(SCENES))
        raise ConfigError(f"scene.kind = {kind!r} is not a registered scene; choose one of: {have}")
    return SCENES[kind](cfg)


@dataclass(frozen=True)
class SceneChunk:
    """Consecutive frames of a scene: ``frames[k]`` is frame ``start + k``."""

    start: int
    frames: torch.Tensor  # (T, 1, H, W) rendered images in [0, 1]
    heights: torch.Tensor  # (T, 1, H, W) ground-truth heights, metres


class Scene(ABC):
    """A water patch with known heights, its light and its camera.

    Subclasses implement :meth:`height_at`; :meth:`heights` evaluates it on the pixel grid and
    may be overridden where the heights come on a grid already (simulated scenes).

    Attributes:
        name: scene kind.
        extent: side of the square patch, metres.
        resolution: pixels per side.
        frames: number of video frames.
        fps: frame rate; frame ``k`` is at time ``k / fps`` seconds.
        light: the light of the video.
        shading: the camera and surface model of the video.
        seed: seed of the scene's random choices and of the sensor noise.
        faults: broken frames to inject into the rendered video, or None.
    """

    def __init__(
        self,
        name: str,
        extent: float,
        resolution: int,
        frames: int,
        fps: float,
        light: Light,
        shading: ShadingConfig,
        seed: int = 0,
        faults: FaultConfig | None = None,
    ) -> None:
        self.name = name
        self.extent = float(extent)
        self.resolution = int(resolution)
        self.frames = int(frames)
        self.fps = float(fps)
        self.light = light
        self.shading = shading
        self.seed = int(seed)
        self.faults = faults
        for name in ("black_frames", "saturated_frames", "dropped_frames"):
            late = [] if faults is None else [k for k in getattr(faults, name) if k >= self.frames]
            if late:
                raise ConfigError(f"scene.faults.{name} = {late} names frames past the scene's "
                                  f"{self.frames} (scene.frames; frames count from 0)")

    @property
    def pixel_size(self) -> float:
        """Pixel size in metres."""
        return self.extent / self.resolution

    @property
    def image_model(self) -> ImageModel:
        """The light and camera of the video (its frames read back with ``shading``)."""
        return ImageModel.from_shading(self.light, self.shading, self.pixel_size)

    @property
    def shape(self) -> tuple[int, int]:
        """Frame size (H, W) in pixels."""
        return (self.resolution, self.resolution)

    def times(self, start: int = 0, stop: int | None = None) -> torch.Tensor:
        """Times in seconds of frames ``start..stop-1`` (float64)."""
        stop = self.frames if stop is None else stop
        return torch.arange(start, stop, dtype=torch.float64) / self.fps

    def pixel_centers(self, device=None, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
        """Pixel-centre coordinates ``x`` (W,), ``y`` (H,) in metres."""
        return pixel_centers(*self.shape, self.pixel_size, device, dtype)

    @abstractmethod
    def height_at(self, x: torch.Tensor, y: torch.Tensor, t: float | torch.Tensor) -> torch.Tensor:
        """Ground-truth height in metres at points ``(x, y)`` (metres) and time(s) ``t`` (s).

        ``t`` is one time, or a tensor broadcastable with ``x``. The result has the broadcast
        shape and ``x``'s dtype and device.
        """

    def heights(
        self,
        start: int = 0,
        stop: int | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> torch.Tensor:
        """Ground-truth heights (T, 1, H, W) in metres of frames ``start..stop-1``."""
        stop = self.frames if stop is None else min(stop, self.frames)
        X, Y = pixel_grid(*self.shape, self.pixel_size, device, torch.float64)
        out = [self.height_at(X, Y, float(t)) for t in self.times(start, stop)]
        return torch.stack(out)[:, None].to(dtype)

    def render(self, heights: torch.Tensor, start: int = 0) -> torch.Tensor:
        """Render heights (T, 1, H, W) of frames ``start..`` with the scene's light and camera.

        Sensor noise is seeded per frame from ``(seed, frame)``, so a frame renders the same
        whatever the chunking.
        """
        renderer = LambertRenderer(self.image_model)
        out = []
        for k in range(heights.shape[0]):
            gen = None
            if self.shading.noise_std > 0:
                gen = torch.Generator(device=heights.device)
                gen.manual_seed(self.seed * 1_000_003 + start + k)
            out.append(renderer(heights[k : k + 1], generator=gen))
        return torch.cat(out)

    def chunks(
        self, size: int = 16, device: torch.device | str | None = None
    ) -> Iterator[SceneChunk]:
        """Rendered frames and ground truth, ``size`` frames at a time."""
        if size < 1:
            raise ValueError(f"chunk size must be >= 1, got {size}")
        for start in range(0, self.frames, size):
            h = self.heights(start, start + size, device=device)
            yield SceneChunk(start, self._with_faults(self.render(h, start), start, device), h)

    def _with_faults(self, frames: torch.Tensor, start: int, device) -> torch.Tensor:
        """Apply the configured broken frames (``scene.faults``) to rendered frames."""
        faults = self.faults
        if faults is None:
            return frames
        frames = frames.clone()
        for k in range(frames.shape[0]):
            index = start + k
            if index in faults.dropped_frames and index > 0:
                frames[k] = self.render(self.heights(index - 1, index, device=device), index - 1)[0]
            if index in faults.black_frames:
                frames[k] = 0.0
            if index in faults.saturated_frames:
                frames[k] = 1.0
        return frames

    def ground_truth_extras(self) -> dict[str, np.ndarray]:
        """Further ground truth saved in ground_truth.npz (e.g. particles); none by default."""
        return {}

    def describe(self) -> dict[str, Any]:
        """Plain-type summary (for JSON and npz metadata)."""
        return {
            "kind": self.name,
            "extent": self.extent,
            "resolution": self.resolution,
            "frames": self.frames,
            "fps": self.fps,
            "pixel_size": self.pixel_size,
            "light_tilt_deg": self.light.tilt_deg,
            "light_slant_deg": self.light.slant_deg,
        }

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}({self.name!r}, {self.resolution}x{self.resolution} px, "
            f"{self.extent} m, {self.frames} frames @ {self.fps} fps, {self.light})"
        )


HeightFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


class AnalyticScene(Scene):
    """A scene whose surface is a closed-form field ``eta(x, y, t)`` made zero-mean.

    The rest level is the mean of ``eta`` over the scene's pixel grid at each time: heights are
    ``eta(x, y, t) - mean_grid(eta(., ., t))``, so every rendered frame's heights average to zero
    (to float precision), and :meth:`height_at` uses the same offset at any point.

    Args:
        field: ``eta(x, y, t)`` on float64 tensors (broadcasting), metres.
        **kwargs: see :class:`Scene`.
    """

    def __init__(self, field: HeightFn, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.field = field
        self._grid: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}

    def _grid_on(self, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        key = str(device)
        if key not in self._grid:
            self._grid[key] = pixel_grid(*self.shape, self.pixel_size, device, torch.float64)
        return self._grid[key]

    def rest_offset(self, t: torch.Tensor) -> torch.Tensor:
        """Grid mean of ``eta`` at times ``t`` (any shape, float64), same shape."""
        X, Y = self._grid_on(t.device)
        flat = t.reshape(-1)
        unique, inverse = torch.unique(flat, return_inverse=True)
        means = torch.stack([self.field(X, Y, tu).mean() for tu in unique])
        return means[inverse].reshape(t.shape)

    def height_at(self, x: torch.Tensor, y: torch.Tensor, t: float | torch.Tensor) -> torch.Tensor:
        x = torch.as_tensor(x)
        y = torch.as_tensor(y, device=x.device)
        out_dtype = x.dtype if x.is_floating_point() else torch.float32
        x64 = x.to(torch.float64)
        y64 = y.to(torch.float64)
        t64 = torch.as_tensor(t, dtype=torch.float64, device=x.device)
        eta = self.field(x64, y64, t64)
        return (eta - self.rest_offset(t64)).to(out_dtype)

    def heights(
        self,
        start: int = 0,
        stop: int | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> torch.Tensor:
        stop = self.frames if stop is None else min(stop, self.frames)
        device = torch.device(device) if device is not None else torch.device("cpu")
        X, Y = self._grid_on(device)
        t = self.times(start, stop).to(device)[:, None, None]
        eta = self.field(X, Y, t)  # (T, H, W)
        eta = eta - eta.mean(dim=(-2, -1), keepdim=True)
        return eta[:, None].to(dtype)
