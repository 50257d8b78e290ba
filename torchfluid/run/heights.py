"""``torchfluid heights``: the height-field stage and the two-scale split alone, streamed chunk by
chunk.

Input: ``cfg.video.path`` (video file or image folder) when set, else the synthetic scene
``cfg.scene`` rendered in memory (which also gives ground truth). Run directory:

* ``config.yaml`` -- the resolved config;
* ``heights.npz`` -- ``heights``, ``low``, ``high`` (T, 1, H, W) float32 metres (relative to the
  rest level; ``low + high = heights``), ``ground_truth`` (synthetic scenes only), ``pixel_size``,
  ``fps``, ``times``, ``stage``;
* ``metrics.json`` -- per-frame ``height_rmse`` / ``height_corr`` (after a least-squares
  scale-and-offset fit, :func:`torchfluid.metrics.fit_heights`; null without ground truth),
  ``overbright_fraction``, ``signal_to_noise``, the stage's light estimate
  (``light_tilt_est_deg``, ``light_slant_est_deg``, and ``light_error_deg`` against a given
  light with ground truth; null for a stage that does not estimate it), and a summary with
  ``seconds_per_frame``, ``light_estimate`` ...;
* TensorBoard events: ``frames/input_height_low_high`` (input | height | low | high, captioned,
  each panel min-max normalized for display), ``metrics/height_rmse``, ``metrics/height_corr``
  and ``metrics/light_*`` per frame, ``time/heightfield`` seconds per frame, ``summary/*`` (the
  summary's means so far) per frame, and the HPARAMS records once at the end (the settings
  against ``summary/*``).
"""

from __future__ import annotations

import itertools
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from torchfluid.config import Config
from torchfluid.errors import VideoError, error_line
from torchfluid.io.npz import NpzStreamWriter
from torchfluid.io.source import open_source
from torchfluid.logging import RunLogger
from torchfluid.memory import FRAMES_ADVICE, MemoryBudget, frames_bytes
from torchfluid.metrics import fit_heights
from torchfluid.pipeline import (
    HeightFieldPass,
    light_warnings,
    photometric_warnings,
    quality_counts,
    resolve_light,
)
from torchfluid.render.views import panel_strip
from torchfluid.run.rundir import RunDirectory
from torchfluid.run.summary import (
    LIGHT_KEYS,
    given_light,
    heights_metrics,
    light_metrics,
    light_summary,
)
from torchfluid.runtime import (
    ThreadChoice,
    available_cores,
    choose_threads,
    cpu_threads,
    resolve_device,
    seed_everything,
    write_json,
)

log = logging.getLogger(__name__)

#: The per-frame figures logged as ``metrics/<name>``.
HEIGHT_KEYS = ("height_rmse", "height_rmse_rel", "height_corr", "photometric_residual",
               "photometric_psnr", "photometric_ssim", "signal_to_noise", "albedo")


def _mean(rows: list[dict[str, Any]], key: str) -> float | None:
    values = [r[key] for r in rows if r.get(key) is not None]
    return float(np.mean(values)) if values else None


def _holds_heights(run_dir: Path) -> bool:
    return (run_dir / "heights.npz").exists() or (run_dir / "metrics.json").exists()


def run_heights(
    cfg: Config, out: str | Path | None = None, progress: bool = True,
    max_memory: int | None = None,
) -> Path:
    """Run the height-field stage and the two-scale split on the config's input; returns the run
    directory.

    The run directory is created once the input's first chunk is read; a run that fails later
    leaves its metrics.json with ``status: failed`` and the error, and no heights.npz.

    >>> from torchfluid.config import load_config
    >>> cfg = load_config(None, ["scene.frames=2", "scene.resolution=32"])
    >>> run_heights(cfg, "/tmp/h")  # doctest: +SKIP

    Threads: ``threads`` (``--threads``), else ``OMP_NUM_THREADS``, else one: ``auto``'s rule
    is measured on the SPH step (:func:`~torchfluid.runtime.choose_threads`), and this stage has
    no fluid; one thread is the choice that cannot wait on a busy core.
    """
    env = os.environ.get("OMP_NUM_THREADS")
    if cfg.threads == "auto" and not env:
        choice = ThreadChoice(1, "auto", available_cores(), None, 0,
                              "the height-field stage: one thread (no fluid to size it by)")
    else:
        choice = choose_threads(0, available_cores(), None, cfg.threads, env)
    with cpu_threads(choice.threads):
        return _run_heights(cfg, out, progress, max_memory, choice)


def _run_heights(
    cfg: Config, out: str | Path | None, progress: bool, max_memory: int | None,
    threads: ThreadChoice,
) -> Path:
    seed_everything(cfg.seed)
    device = resolve_device(cfg.device)
    source = open_source(cfg)
    MemoryBudget.for_device(device, max_memory).check(
        frames_bytes(source.info, cfg.video.chunk_size), FRAMES_ADVICE
    )
    chunks = source.chunks(cfg.video.chunk_size, device)
    first = next(chunks, None)
    if first is None:
        raise VideoError(f"{source.info.input}: no frames")
    cfg_used, light = resolve_light(cfg, first.frames)
    fields_pass = HeightFieldPass(cfg_used, device)
    warnings = [*fields_pass.warnings, *light_warnings(light)]
    for warning in warnings:
        log.warning(warning)
    with RunDirectory.create(cfg, out, _holds_heights, resumable=False) as directory:
        note = source.info.patch_note()
        if note is not None:  # after the checks: a bad input stays one line
            log.info(note)
        rows: list[dict[str, Any]] = []
        try:
            seconds = _write_heights(
                cfg, fields_pass, itertools.chain([first], chunks), source, directory.path, rows,
                progress,
            )
        except BaseException as exc:
            if not rows:
                directory.discard()
            else:
                write_json(directory.path / "metrics.json",
                           {"status": "failed", "error": error_line(exc), "frames": rows})
            raise
        quality = quality_counts(rows)
        rmse = [r["height_rmse"] for r in rows if r["height_rmse"] is not None]
        corr = [r["height_corr"] for r in rows if r["height_corr"] is not None]
        summary = {
            "stage": cfg.heightfield.stage,
            "input": source.info.input,
            "frames": len(rows),
            "device": str(device),
            "pixel_size": source.info.pixel_size,
            "seconds_per_frame": seconds / max(len(rows), 1),
            "height_rmse_mean": float(np.mean(rmse)) if rmse else None,
            "height_rmse_rel_mean": _mean(rows, "height_rmse_rel"),
            "height_corr_mean": float(np.mean(corr)) if corr else None,
            "photometric_residual_mean": _mean(rows, "photometric_residual"),
            "camera": fields_pass.camera(),
            "light": light.describe(),
            "held_frames": quality["held_frames"],
            "overbright_frames": quality["overbright_frames"],
            "noisy_frames": quality["noisy_frames"],
            "threads": threads.as_dict(),
            **light_summary(rows),
            "warnings": [*warnings, *quality["warnings"], *photometric_warnings(rows)],
        }
        write_json(directory.path / "metrics.json",
                   {"status": "complete", "summary": summary, "frames": rows})
        logger = RunLogger(directory.path)
        logger.hparams(
            {
                "stage": cfg.heightfield.stage, "input": source.info.input,
                "light_tilt_deg": cfg_used.light.tilt_deg,
                "light_slant_deg": cfg_used.light.slant_deg,
                "kernel_size": cfg.two_scale.kernel_size, "sigma": cfg.two_scale.sigma,
            },
            [f"summary/{k}" for k in HEIGHTS_SUMMARY_KEYS if summary[k] is not None],
        )
        logger.close()
    log.info("heights: %d frames, %.4f s per frame", len(rows), summary["seconds_per_frame"])
    return directory.path


#: The summary's figures logged every frame as ``summary/<name>`` (the means so far): the metric
#: columns of the HPARAMS tab.
HEIGHTS_SUMMARY_KEYS = ("height_rmse_mean", "height_corr_mean", "seconds_per_frame")


def _running_means(rows: list[dict], seconds: float) -> dict[str, float | None]:
    """:data:`HEIGHTS_SUMMARY_KEYS` over ``rows`` so far (``seconds``: the pass's, so far)."""
    out: dict[str, float | None] = {"seconds_per_frame": seconds / max(len(rows), 1)}
    for key in ("height_rmse", "height_corr"):
        values = [r[key] for r in rows if r[key] is not None]
        out[f"{key}_mean"] = float(np.mean(values)) if values else None
    return out


def _write_heights(cfg, fields_pass, chunks, source, run_dir: Path, rows: list, progress) -> float:
    """Stream the chunks through the pass into heights.npz and TensorBoard; fills ``rows``;
    returns the pass's seconds."""
    logger = RunLogger(run_dir)
    light = given_light(cfg)
    npz = NpzStreamWriter(run_dir / "heights.npz")
    seconds = 0.0
    previous = None
    bar = tqdm(total=source.info.frames, desc=f"heights {cfg.heightfield.stage}", unit="frame",
               leave=False, disable=not progress)
    try:
        for chunk in chunks:
            fields = fields_pass(chunk.frames, previous)
            previous = chunk.frames[-1]
            n = len(chunk)
            seconds += fields.seconds_per_frame * n
            npz.append("heights", fields.heights.cpu().numpy())
            npz.append("low", fields.low.cpu().numpy())
            npz.append("high", fields.high.cpu().numpy())
            fit = None
            if chunk.heights is not None:
                npz.append("ground_truth", chunk.heights.cpu().numpy())
                fit = fit_heights(fields.heights, chunk.heights)
            for k in range(n):
                step = chunk.start + k
                row = {"frame": step, "height_rmse": None, "height_rmse_rel": None,
                       "height_corr": None, **heights_metrics(fields, k)}
                if fit is not None:
                    row["height_rmse"] = float(fit.rmse[k])
                    row["height_rmse_rel"] = float(fit.rmse[k] / fit.truth_std[k].clamp_min(1e-12))
                    row["height_corr"] = float(fit.corr[k])
                row.update(light_metrics(fields.light, k, light, chunk.heights is not None))
                logger.scalars("metrics", {key: row[key] for key in (*HEIGHT_KEYS, *LIGHT_KEYS)},
                               step)
                logger.scalars("time", {"heightfield": fields.seconds_per_frame}, step)
                image = panel_strip(
                    chunk.frames[k], fields.heights[k], fields.low[k], fields.high[k],
                    names=("input", "height", "low", "high"),
                )
                logger.image("input_height_low_high", image, step)
                rows.append(row)
                done = seconds - (n - 1 - k) * fields.seconds_per_frame  # up to this frame
                logger.scalars("summary", _running_means(rows, done), step)
            bar.update(n)
        npz.set("pixel_size", source.info.pixel_size)
        npz.set("fps", source.info.fps)
        npz.set("times", np.arange(len(rows)) / source.info.fps)
        npz.set("stage", cfg.heightfield.stage)
        npz.close()
    finally:
        bar.close()
        npz.abort()
        logger.close()
    return seconds
