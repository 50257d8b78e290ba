"""The input of a run: frames in chunks (a video file, an image folder or a synthetic scene) and
what is known of its truth.

:func:`open_source` picks the input from the config: ``video.path`` when set, else the scene
``scene.kind`` rendered in memory. A :class:`Source` describes the input (:class:`SourceInfo`),
hands out its frames ``video.chunk_size`` at a time (:meth:`Source.chunks`, streamed: a long video
is never held whole) and holds its :class:`GroundTruth` (heights per chunk, and particles for a
simulated scene; nothing for a video).

>>> from torchfluid.config import load_config
>>> source = open_source(load_config(None, ["scene.resolution=16", "scene.frames=3"]))
>>> source.info.frames, source.info.frame_size
(3, (16, 16))
>>> [tuple(c.frames.shape) for c in source.chunks(2)]
[(2, 1, 16, 16), (1, 1, 16, 16)]
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from torchfluid.config import Config
from torchfluid.errors import VideoError

log = logging.getLogger(__name__)

#: A truth whose mean lies this many of its standard deviations from zero is warned about: its
#: heights are scored as heights above the mean water level.
TRUTH_MEAN_WARN_STDS = 3.0

#: The smallest frame side a run accepts, pixels (the two-scale split and the noise estimate
#: need a few pixels around each one; ``scene.resolution`` has the same floor).
MIN_FRAME_SIDE = 8


@dataclass(frozen=True)
class SourceInfo:
    """What the input is.

    Attributes:
        input: the video path, or ``scene:<kind>``.
        frames: frames handed out (None where a video file does not say).
        fps: their frame rate.
        frame_size: (H, W) pixels of the frames handed out.
        pixel_size: metres per pixel on the water surface.
        synthetic: whether the input is a scene rendered by torchfluid itself.
    """

    input: str
    frames: int | None
    fps: float
    frame_size: tuple[int, int]
    pixel_size: float
    synthetic: bool

    def patch_note(self) -> str | None:
        """The patch a video's frames cover at ``video.pixel_size``, for the run's log (every
        length follows from it, and a video cannot say it); None for a scene.

        >>> SourceInfo("v.mp4", 10, 25.0, (64, 128), 0.01, False).patch_note()
        'v.mp4: 128 x 64 px at 0.01 m a pixel (video.pixel_size): a 1.28 x 0.64 m patch'
        """
        if self.synthetic:
            return None
        h, w = self.frame_size
        return (f"{self.input}: {w} x {h} px at {self.pixel_size:g} m a pixel (video.pixel_size): "
                f"a {w * self.pixel_size:.3g} x {h * self.pixel_size:.3g} m patch")

    def describe(self) -> dict[str, Any]:
        """Plain types, for metrics.json."""
        return {
            "input": self.input, "frames": self.frames, "fps": self.fps,
            "frame_size": list(self.frame_size), "pixel_size": self.pixel_size,
        }


@dataclass(frozen=True)
class Chunk:
    """Consecutive frames of the input: ``frames[k]`` is frame ``start + k``.

    Attributes:
        start: index of the first frame.
        frames: (T, 1, H, W) float32 in [0, 1].
        heights: (T, 1, H, W) ground-truth heights in metres, or None (a video).
    """

    start: int
    frames: Tensor
    heights: Tensor | None = None

    def __len__(self) -> int:
        return self.frames.shape[0]


class GroundTruth:
    """What a synthetic input knows beyond its heights: its particles, for simulated scenes.

    A simulated scene runs its simulation on first use, so building a GroundTruth costs nothing.

    Args:
        scene: the synthetic scene, or None (a video: nothing is known).
    """

    def __init__(self, scene: Any | None = None) -> None:
        self._scene = scene

    @property
    def has_particles(self) -> bool:
        """Whether the truth holds particles (Eq. 7 can be measured)."""
        return hasattr(self._scene, "particle_positions")

    def particles(self, frame: int) -> Tensor | None:
        """(N, 3) ground-truth particles at video frame ``frame``, or None."""
        return self._scene.particle_positions(frame) if self.has_particles else None

    @property
    def initial_positions(self) -> Tensor | None:
        """(N, 3) where the ground-truth particles started, or None."""
        return getattr(self._scene, "initial_positions", None)

    def shared_initial_positions(self, particles: int) -> Tensor | None:
        """The truth's settled particles for a reconstruction of ``particles`` particles to start
        from (Eq. 7 matched by index), or None when the sets differ (another spacing)."""
        x = self.initial_positions
        return x if x is not None and x.shape[0] == particles else None


class Source:
    """An opened input: its description, its frames in chunks and its ground truth.

    Build it with :func:`open_source`.
    """

    def __init__(self, info: SourceInfo, chunks, truth: GroundTruth) -> None:
        self.info = info
        self.truth = truth
        self._chunks = chunks

    def chunks(self, size: int, device: torch.device | str = "cpu") -> Iterator[Chunk]:
        """The frames ``size`` at a time, on ``device``, from the first frame on."""
        if size < 1:
            raise ValueError(f"chunk size must be >= 1, got {size}")
        return self._chunks(size, torch.device(device))


def open_source(cfg: Config) -> Source:
    """The input of ``cfg``: the video or image folder ``cfg.video.path``, else the synthetic scene
    ``cfg.scene``.

    Raises:
        VideoError: the video cannot be read as frames, or its frames are smaller than
            :data:`MIN_FRAME_SIDE` pixels.
        ConfigError: the scene kind is unknown or its settings are inconsistent.
    """
    source = _video_source(cfg) if cfg.video.path is not None else _scene_source(cfg)
    h, w = source.info.frame_size
    if min(h, w) < MIN_FRAME_SIDE:
        raise VideoError(
            f"{source.info.input}: frames of {h}x{w} (HxW) pixels are too small; at least "
            f"{MIN_FRAME_SIDE}x{MIN_FRAME_SIDE} are needed (video.resize can enlarge them)"
        )
    return source


def _video_source(cfg: Config) -> Source:
    from torchfluid.io.video import VideoSource

    video = VideoSource.from_config(cfg.video)
    info = SourceInfo(
        input=str(video.path), frames=video.frame_count, fps=float(video.fps),
        frame_size=tuple(video.frame_size), pixel_size=float(cfg.video.pixel_size),
        synthetic=False,
    )
    # an image folder's count is exact (a video file's is the container's say-so)
    exact = video.kind != "video"
    truth = None if cfg.video.truth is None else _video_truth(cfg.video, info, exact)

    def chunks(size: int, device: torch.device) -> Iterator[Chunk]:
        start = 0
        for frames in video.chunks(size):
            n = frames.shape[0]
            heights = None
            if truth is not None:
                if start + n > truth.shape[0]:
                    raise VideoError(
                        f"video.truth {cfg.video.truth} holds the heights of {truth.shape[0]} "
                        "selected frames, but the video has more; give one per frame"
                    )
                heights = torch.from_numpy(truth[start : start + n]).to(device)
            yield Chunk(start, frames.to(device), heights)
            start += n

    return Source(info, chunks, GroundTruth())


def _video_truth(video_cfg, info: SourceInfo, exact_count: bool):
    """The selected frames' ground-truth heights of ``video.truth`` (float32 numpy), checked
    against the frames handed out where ``exact_count`` says their count is known exactly."""
    import numpy as np

    path = video_cfg.truth
    if not Path(path).exists():
        raise VideoError(f"video.truth not found: {path}")
    if not Path(path).is_file():
        raise VideoError(f"video.truth {path} is a folder or not a regular file; give an .npz file")
    try:
        with np.load(path) as data:
            heights = np.asarray(data["heights"])
        if heights.dtype.kind not in "biuf":
            raise ValueError(f"dtype {heights.dtype}")
    except OSError:
        raise  # a file that cannot be read (permissions): its own one line
    except Exception as exc:  # noqa: BLE001 (a truncated zip, a corrupt header: a bad file)
        raise VideoError(
            f"video.truth {path} is not an .npz of numbers holding 'heights' (T, 1, H, W) "
            f"({type(exc).__name__})"
        ) from None
    heights = heights.astype(np.float32)
    if heights.ndim != 4 or heights.shape[1] != 1 or heights.shape[2:] != info.frame_size:
        raise VideoError(
            f"video.truth {path}: heights of shape {heights.shape}, expected (T, 1, "
            f"{info.frame_size[0]}, {info.frame_size[1]}) for the frames read"
        )
    selected = heights[video_cfg.start : video_cfg.stop : video_cfg.step]
    bad = int((~np.isfinite(selected)).sum())
    if bad:
        raise VideoError(f"video.truth {path}: {bad:,} heights of the selected frames are NaN or "
                         "inf; the truth must be finite wherever it is given")
    if exact_count and selected.shape[0] < (info.frames or 0):
        raise VideoError(
            f"video.truth {path} holds the heights of {selected.shape[0]} selected frames, but "
            f"the video hands out {info.frames}; give one per frame"
        )
    mean, std = float(selected.mean(dtype=np.float64)), float(selected.std(dtype=np.float64))
    if abs(mean) > TRUTH_MEAN_WARN_STDS * std:
        log.warning(
            "video.truth %s: its heights average %.3g m against a spread of %.3g m; they are "
            "scored as heights above the mean water level (subtract the level they were "
            "measured from)", path, mean, std,
        )
    return selected


def _scene_source(cfg: Config) -> Source:
    from torchfluid.scenes import build_scene

    scene = build_scene(cfg)
    info = SourceInfo(
        input=f"scene:{scene.name}", frames=scene.frames, fps=float(scene.fps),
        frame_size=tuple(scene.shape), pixel_size=float(scene.pixel_size), synthetic=True,
    )

    def chunks(size: int, device: torch.device) -> Iterator[Chunk]:
        for chunk in scene.chunks(size, device=device):
            yield Chunk(chunk.start, chunk.frames, chunk.heights)

    return Source(info, chunks, GroundTruth(scene))
