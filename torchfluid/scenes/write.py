"""``torchfluid synth``: render a scene to video and save its ground truth."""

from __future__ import annotations

import logging
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from torchfluid.config import Config, dump_yaml
from torchfluid.errors import ConfigError, UserError
from torchfluid.io.npz import NpzStreamWriter
from torchfluid.io.video import write_video
from torchfluid.runtime import resolve_device, seed_everything, write_text
from torchfluid.scenes.base import build_scene

#: Frames rendered and written per chunk.
CHUNK = 16

log = logging.getLogger(__name__)


def write_scene(cfg: Config, out_dir: str | Path, progress: bool = True) -> Path:
    """Render ``cfg.scene`` and write its video and ground truth into ``out_dir``.

    Writes (each file atomically):

    * ``video.mp4`` -- the rendered frames (mp4v, lossy);
    * ``frames/000000.png ...`` -- the same frames, lossless 8-bit (when ``scene.write_frames``);
    * ``ground_truth.npz`` -- ``heights`` (T, 1, H, W) float32 metres relative to the mean water
      level (a simulated scene's: its settled fluid's mean surface),
      ``times`` (T,) s, ``x`` (W,) and ``y`` (H,) pixel centres in metres, ``pixel_size``,
      ``extent``, ``fps``, ``light_tilt_deg``, ``light_slant_deg``, ``albedo``, ``ambient``,
      ``kind``, plus the scene's :meth:`~torchfluid.scenes.base.Scene.ground_truth_extras`;
    * ``config.yaml`` -- the resolved config.

    Returns:
        ``out_dir`` as a Path.
    """
    if cfg.scene.resolution % 2:
        raise ConfigError(
            f"scene.resolution = {cfg.scene.resolution} must be even: the video encoders here "
            "(mp4v, MJPG) need even frame sizes"
        )
    seed_everything(cfg.seed)
    device = resolve_device(cfg.device)
    scene = build_scene(cfg)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise UserError(f"output path {out} exists and is not a directory")
    if (out / "metrics.json").exists() or (out / "checkpoints").is_dir():
        raise UserError(f"{out} holds a run (metrics.json, checkpoints/); synth writes a scene's "
                        "video and ground truth into a folder of its own: choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / "config.yaml", dump_yaml(cfg))
    frames_tmp = (
        Path(tempfile.mkdtemp(prefix=".frames.", dir=out)) if cfg.scene.write_frames else None
    )
    npz = NpzStreamWriter(out / "ground_truth.npz")
    try:
        bar = tqdm(total=scene.frames, desc=f"synth {scene.name}", unit="frame", leave=False,
                   disable=not progress)

        def video_chunks():
            for chunk in scene.chunks(CHUNK, device=device):
                npz.append("heights", chunk.heights.cpu().numpy())
                images = chunk.frames.cpu().numpy()
                if frames_tmp is not None:
                    for k, img in enumerate(images):
                        png = np.round(np.clip(img[0], 0, 1) * 255).astype(np.uint8)
                        cv2.imwrite(str(frames_tmp / f"{chunk.start + k:06d}.png"), png)
                bar.update(images.shape[0])
                yield images

        write_video(out / "video.mp4", video_chunks(), fps=scene.fps)
        bar.close()
        x, y = scene.pixel_centers()
        npz.set("times", scene.times().numpy())
        npz.set("x", x.numpy())
        npz.set("y", y.numpy())
        for key, value in scene.describe().items():
            npz.set(key, value)
        npz.set("albedo", scene.shading.albedo)
        npz.set("ambient", scene.shading.ambient)
        for key, value in scene.ground_truth_extras().items():
            npz.set(key, value)
        npz.close()
        if frames_tmp is not None:
            final = out / "frames"
            if final.exists():
                shutil.rmtree(final)
            frames_tmp.chmod(0o755)  # mkdtemp makes 0700; the frames are an ordinary folder
            frames_tmp.rename(final)
            frames_tmp = None
    finally:
        npz.abort()
        if frames_tmp is not None:
            shutil.rmtree(frames_tmp, ignore_errors=True)
    log.info("synth: %s", scene)
    return out
