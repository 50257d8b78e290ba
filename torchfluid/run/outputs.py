"""What a reconstruction writes per frame besides its metrics: particle and mesh files, the frames
of render.mp4, TensorBoard scalars, labelled images and point clouds."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from torch import Tensor

from torchfluid.config import Config
from torchfluid.io.ply import write_mesh_ply, write_ply
from torchfluid.io.video import write_video
from torchfluid.logging import RunLogger
from torchfluid.mesh import SurfaceMesh
from torchfluid.pipeline import FrameResult, HeightFields
from torchfluid.render.views import ERROR_GAIN, TopView, labelled_strip, panel_strip, video_frame
from torchfluid.run.summary import METRIC_KEYS, SIM_KEYS, SUMMARY_KEYS
from torchfluid.runtime import atomic_path

RENDER_FRAMES_DIR = "render_frames"


def due(index: int, every: int) -> bool:
    """Whether frame ``index`` is one of every ``every`` (0: never)."""
    return every > 0 and index % every == 0


class RenderFrames:
    """``render.mp4`` built from one lossless PNG per frame in ``render_frames/``.

    The PNGs survive a kill and a resume overwrites the ones it recomputes; :meth:`encode` streams
    them into the video (one frame in memory), written under a temporary name and renamed.
    """

    def __init__(self, run_dir: Path, fps: float) -> None:
        self.folder = run_dir / RENDER_FRAMES_DIR
        self.video = run_dir / "render.mp4"
        self.fps = fps

    def path(self, frame: int) -> Path:
        return self.folder / f"{frame:05d}.png"

    def write(self, frame: int, image: Tensor) -> None:
        """Save the (3, H, W) image in [0, 1] of video frame ``frame`` (NaN pixels black)."""
        rgb = (image.nan_to_num(nan=0.0).permute(1, 2, 0).numpy() * 255.0).round()
        rgb = rgb.clip(0, 255).astype(np.uint8)
        with atomic_path(self.path(frame)) as tmp:
            if not cv2.imwrite(str(tmp), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
                raise OSError(f"cannot write {tmp}")

    def _frames(self, count: int) -> Iterator[np.ndarray]:
        for k in range(count):
            if not self.path(k).exists():  # OpenCV would print a warning of its own
                continue
            bgr = cv2.imread(str(self.path(k)), cv2.IMREAD_COLOR)
            if bgr is not None:
                yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).transpose(2, 0, 1)[None]

    def encode(self, count: int) -> int:
        """Encode frames ``0 .. count-1`` (those saved) into ``render.mp4``; the frame count."""
        if count == 0 or not self.path(0).exists():
            return 0
        return write_video(self.video, self._frames(count), fps=self.fps)

    def remove(self) -> None:
        """Delete the PNGs (the run is complete and encoded)."""
        shutil.rmtree(self.folder, ignore_errors=True)


#: The captions of the panels of ``frames/input_height_low_high_render_error``.
PANEL_NAMES = ("input", "height", "low", "high", "render", "error")


def fig6_strip(top: TopView) -> Tensor:
    """The paper's Fig. 6 (input | low only | low + high) captioned with each render's PSNR and
    SSIM against the input."""
    c = top.comparison
    w = c.image.shape[-1] // 3
    panels = [c.image[..., k * w : (k + 1) * w] for k in range(3)]
    return labelled_strip([
        ("input", panels[0]),
        (f"low only: {c.psnr_low:.1f} dB, SSIM {c.ssim_low:.3f}", panels[1]),
        (f"low + high: {c.psnr_detail:.1f} dB, SSIM {c.ssim_detail:.3f}", panels[2]),
    ])


class FrameOutputs:
    """The per-frame files and TensorBoard events of a run (as ``cfg.output`` asks).

    Images (``output.image_every``) and point clouds (``output.points_every``) are logged at the
    first frame, every k frames and at ``last_frame``.

    Args:
        cfg: the config (``output.*``).
        run_dir: the run directory.
        logger: the run's TensorBoard logger.
        fps: the input's frame rate (render.mp4).
        last_frame: the index of the input's last frame (None: not known).
    """

    def __init__(
        self, cfg: Config, run_dir: Path, logger: RunLogger, fps: float,
        last_frame: int | None = None,
    ) -> None:
        self.out = cfg.output
        self.run_dir = run_dir
        self.logger = logger
        self.video = RenderFrames(run_dir, fps)
        self.last_frame = last_frame

    def _due(self, index: int, every: int) -> bool:
        return due(index, every) or (every > 0 and index == self.last_frame)

    def wants_top_view(self, index: int) -> bool:
        """Whether frame ``index`` is rendered from above (render.mp4 or its images)."""
        return self.out.render_video or self.wants_images(index)

    def wants_images(self, index: int) -> bool:
        """Whether frame ``index``'s images are logged."""
        return self._due(index, self.out.image_every)

    def write(
        self, frame: Tensor, fields: HeightFields, k: int, result: FrameResult,
        top: TopView | None, perspective: Tensor | None, mesh: SurfaceMesh | None = None,
    ) -> None:
        """The frame's PLY files, render.mp4 frame, images and point clouds."""
        index, state = result.frame, result.state
        if self.out.particles:
            path = self.run_dir / "particles" / f"frame_{index:05d}.ply"
            write_ply(path, state.positions, state.velocities)
        if mesh is not None:
            write_mesh_ply(self.run_dir / "meshes" / f"frame_{index:05d}.ply", mesh.vertices,
                           mesh.faces)
        if self.out.render_video and top is not None:
            self.video.write(index, video_frame(frame, top, self.out.video_max_width))
        if perspective is not None and top is not None:
            panels = panel_strip(
                frame, fields.heights[k], fields.low[k], fields.high[k], top.reconstruction,
                top.error, names=PANEL_NAMES,
            )
            self.logger.image("input_height_low_high_render_error", panels, index)
            error = (ERROR_GAIN * top.error).clamp(0, 1)
            self.logger.image("input_render_error", labelled_strip([
                ("input", frame), ("render", top.reconstruction),
                (f"error x {ERROR_GAIN:g}", error),
            ]), index)
            self.logger.image("fig6", fig6_strip(top), index)
            self.logger.image("perspective", perspective, index)
        if self._due(index, self.out.points_every):
            self.logger.points("fluid", state.positions, index)
            self.logger.points("targets", result.targets.positions, index)

    def log_scalars(
        self, row: dict[str, Any], times: dict[str, float], summary: dict[str, Any]
    ) -> None:
        """``metrics/*``, ``sim/*`` and ``time/*`` of a frame's row, ``summary/*`` of the run's
        summary after it."""
        step = row["frame"]
        self.logger.scalars("metrics", {k: row[k] for k in METRIC_KEYS}, step)
        self.logger.scalars("sim", {k: row[k] for k in SIM_KEYS}, step)
        self.logger.scalars("time", times, step)
        self.logger.scalars("summary", {k: summary[k] for k in SUMMARY_KEYS}, step)
