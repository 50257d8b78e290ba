"""``torchfluid batch``: one reconstruction per video, and a table of all of them.

``torchfluid batch CONFIG --videos GLOB|PATH ... --out DIR [--set k=v ...]`` runs CONFIG on every
video: each ``--videos`` argument is a video file, an image folder, or a glob pattern of them
(quoted, ``'clips/*.mp4'``; its matches in name order). Each video gets its own run directory,
``DIR/runs/<name>/``, named by its file name without the suffix (numbered ``-2``, ``-3`` where
two videos share one), and ``DIR`` gets:

* ``batch.csv`` and ``batch.json`` - one row per video, in the order given: the run's name, the
  video, its status (``ok``, or ``failed`` with the error's message: an unreadable video or a
  diverged run is recorded and the others go on), the run's ``seconds_per_frame``,
  ``particles``, ``surface_to_target_rmse_mean`` and ``gap_closed_mean`` (what a video without
  ground truth can say of how the fluid followed its targets), the fluid's sizes, the counts of
  held, over-bright and noisy frames, and its warnings. Both are rewritten atomically as each
  run ends.

The config must say what a video does not (``video.pixel_size``, and the light). ``--resume``,
``--engine local|ray``, ``--address``, ``--cpus-per-run`` and ``--gpus-per-run`` are those of
``torchfluid sweep`` (:mod:`torchfluid.points`): a rerun reads complete runs back and continues
the others from their checkpoints, on this machine or as Ray tasks.
"""

from __future__ import annotations

import glob
import json
import logging
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torchfluid.config import Config, load_config
from torchfluid.errors import ConfigError, UserError
from torchfluid.io.video import natural_key
from torchfluid.points import (
    EngineOptions,
    Outcome,
    csv_text,
    earlier_walls,
    open_engine,
    plan_points,
    run_points,
)
from torchfluid.runtime import write_json, write_text

log = logging.getLogger(__name__)

#: Summary fields of a run's metrics.json copied into its row.
BATCH_FIELDS = (
    "seconds_per_frame",
    "frames",
    "particles",
    "spacing",
    "depth",
    "surface_to_target_rmse_mean",
    "gap_closed_mean",
    "target_alpha_mean",
    "surface_rmse_mean",
    "depth_rmse_mean",
    "held_frames",
    "overbright_frames",
    "noisy_frames",
    "rollbacks",
    "device",
)

OK = "ok"
FAILED = "failed"


def expand_videos(specs: Sequence[str]) -> list[Path]:
    """The videos of ``--videos``: paths as given, glob patterns expanded in name order; each
    video once, absolute (the runs may run elsewhere, on a shared file system).

    Raises:
        UserError: no video, an empty path, a path that does not exist, or a pattern that
            matches nothing.

    >>> expand_videos(["/"])
    [PosixPath('/')]
    """
    videos: list[Path] = []
    for spec in specs:
        if not spec.strip():  # an unset shell variable: not the current folder
            raise UserError("--videos is empty; give a path")
        if glob.has_magic(spec):
            matches = sorted(glob.glob(spec), key=natural_key)
            if not matches:
                raise UserError(f"--videos {spec!r} matches no file or folder")
            videos.extend(Path(m) for m in matches)
        elif Path(spec).exists():
            videos.append(Path(spec))
        else:
            raise UserError(f"--videos {spec!r}: no such video file or image folder")
    unique = list(dict.fromkeys(v.absolute() for v in videos))
    if not unique:
        raise UserError("batch needs at least one video (--videos GLOB|PATH ...)")
    return unique


def run_names(videos: Sequence[Path]) -> list[str]:
    """A run directory name per video: its file name without the suffix, file-name safe,
    numbered where two share one.

    >>> run_names([Path("a/clip.mp4"), Path("b/clip.mp4"), Path("frames 2")])
    ['clip', 'clip-2', 'frames-2']
    """
    names: list[str] = []
    for video in videos:
        base = re.sub(r"[^A-Za-z0-9._=+-]+", "-", video.stem or video.name)[:120] or "video"
        name, n = base, 1
        while name in names:
            n += 1
            name = f"{base}-{n}"
        names.append(name)
    return names


def load_run_configs(config: str | Path, overrides: Sequence[str],
                     videos: Sequence[Path]) -> list[Config]:
    """Every run's config (``video.path`` its video), loaded before anything runs.

    Raises:
        UserError: the config cannot be loaded (unknown key, wrong type, value out of range).
    """
    configs = []
    for video in videos:
        path = f"video.path={json.dumps(str(video))}"  # quoted: any file name is a YAML string
        try:
            configs.append(load_config(config, [*overrides, path]))
        except ConfigError as exc:
            raise ConfigError(f"batch run of {video}: {exc}") from exc
    return configs


def batch_record(name: str, video: Path, outcome: Outcome) -> dict[str, Any]:
    """One row of the batch's tables."""
    summary = outcome.summary or {}
    return {
        "run": name,
        "video": str(video),
        "status": OK if outcome.ok else FAILED,
        **{k: summary.get(k) for k in BATCH_FIELDS},
        "wall_seconds": outcome.wall_seconds,
        "warnings": "; ".join(summary.get("warnings") or []),
        "message": outcome.message,
    }


#: Columns of batch.csv.
COLUMNS = ("run", "video", "status", *BATCH_FIELDS, "wall_seconds", "warnings", "message")


def write_tables(out: Path, config: str | Path, overrides: Sequence[str],
                 videos: Sequence[Path], records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """batch.csv and batch.json (atomically); returns the JSON data."""
    data = {
        "config": str(config),
        "overrides": list(overrides),
        "videos": [str(v) for v in videos],
        "runs": list(records),
    }
    write_text(out / "batch.csv", csv_text(records, COLUMNS))
    write_json(out / "batch.json", data)
    return data


@dataclass(frozen=True)
class BatchResult:
    """What :func:`run_batch` wrote.

    Attributes:
        out: the batch directory.
        records: one row per video (as in batch.json), in the order given.
    """

    out: Path
    records: list[dict[str, Any]]


def run_batch(
    config: str | Path,
    videos: Sequence[str],
    out: str | Path,
    overrides: Sequence[str] = (),
    device: str | None = None,
    resume: bool = False,
    progress: bool = True,
    engine: EngineOptions | None = None,
) -> BatchResult:
    """Reconstruct every video with ``config`` and write the tables into ``out``.

    Args:
        config: the YAML config file every run starts from.
        videos: video files, image folders or glob patterns of them.
        out: the batch directory (runs go to ``out/runs/<name>/``).
        overrides: ``key=value`` strings applied to every run.
        device: ``auto | cpu | cuda`` for every run.
        resume: continue a batch in ``out``: complete runs are read back, others continue.
        progress: show a progress bar over the runs.
        engine: where the runs run (default: here, one after another).

    Raises:
        UserError: no video or a missing one, a bad config, ``out`` holding an earlier batch
            (without ``resume``), Ray asked for and missing, or every run failing.
    """
    out = Path(out)
    paths = expand_videos(videos)
    base = [*overrides, *([f"device={device}"] if device else [])]
    configs = load_run_configs(config, base, paths)
    names = run_names(paths)
    tasks = plan_points(out, "runs", names, configs, resume, "batch run")
    earlier = earlier_walls(out / "batch.json", "runs", "run") if resume else {}
    records: list[dict[str, Any] | None] = [None] * len(paths)

    def record(i: int, outcome: Outcome) -> None:
        records[i] = batch_record(names[i], paths[i], outcome)
        write_tables(out, config, base, paths, [r for r in records if r is not None])

    with open_engine(engine or EngineOptions()) as runner:
        out.mkdir(parents=True, exist_ok=True)
        run_points(tasks, runner, record, resume=resume, earlier=earlier, labels=names,
                   what=f"batch {Path(config).stem}", progress=progress)
    done = [r for r in records if r is not None]
    write_tables(out, config, base, paths, done)
    if not any(r["status"] == OK for r in done):
        raise UserError(f"every batch run failed; the first: {done[0]['message']}")
    return BatchResult(out, done)
