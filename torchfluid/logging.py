"""The TensorBoard logger of a run, with the tags of DESIGN.md.

``metrics/<name>`` per video frame, ``sim/<name>`` per SPH step or frame, ``time/<stage>`` seconds,
``summary/<name>`` the run's means so far, ``frames/<name>`` images, ``particles/<name>`` point
clouds, ``run/<name>`` text, and the HPARAMS plugin's records once at the end
(:meth:`RunLogger.hparams`).
"""

from __future__ import annotations

import functools
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import Tensor


def _wait_past_event_files(run_dir: Path) -> None:
    """Sleep until the clock is past the creation second of the newest event file in ``run_dir``.

    TensorBoard reads a directory's event files in name order, and a name starts with the second
    its file was created: a resumed run's file must sort after the files it purges.
    """
    stamps = []
    for path in run_dir.glob("events.out.tfevents.*"):
        field = path.name.split(".")[3]
        if field.isdigit():
            stamps.append(int(field))
    if stamps:
        time.sleep(max(0.0, max(stamps) + 1 - time.time()))


#: The class of TensorBoard's thread that writes the event file.
_EVENT_WRITER_THREAD = "_AsyncWriterThread"
_thread_hook = threading.excepthook


def _quiet_event_writer(args: threading.ExceptHookArgs) -> None:
    """``threading.excepthook``: TensorBoard's writer thread keeps a failed write (a full disk)
    for the writer's next call and then re-raises it, which would print a traceback; the run
    reports the error at that call, in one line."""
    if type(args.thread).__name__ == _EVENT_WRITER_THREAD and isinstance(args.exc_value, OSError):
        return
    _thread_hook(args)


def _names_event_file(method: Callable[..., Any]) -> Callable[..., Any]:
    """A logger method whose file system errors name the run's event file."""

    @functools.wraps(method)
    def logged(self: RunLogger, *args: Any, **kwargs: Any) -> Any:
        try:
            return method(self, *args, **kwargs)
        except OSError as exc:
            if exc.filename is not None:
                raise
            where = str(self.run_dir / "events.out.tfevents.*")
            raise OSError(exc.errno, exc.strerror or str(exc), where) from None

    return logged


class RunLogger:
    """A thin wrapper of ``SummaryWriter`` that keeps the tag scheme in one place.

    Args:
        run_dir: the run directory (event files are written into it).
        enabled: False makes every call a no-op (benchmarks, sweeps' inner runs).
        purge_step: the first step this writer logs; it starts a TensorBoard session there, and
            TensorBoard drops the events of earlier sessions in ``run_dir`` from that step on
            (they are being recomputed). TensorBoard takes only the second and later sessions of
            a run as restarts, so give a new run ``purge_step=0`` for a later resume to purge.
    """

    def __init__(self, run_dir: str | Path, enabled: bool = True, purge_step: int | None = None):
        self.enabled = enabled
        self.run_dir = Path(run_dir)
        self._writer = None
        if enabled:
            threading.excepthook = _quiet_event_writer
            from torch.utils.tensorboard import SummaryWriter

            if purge_step is not None:
                _wait_past_event_files(Path(run_dir))
            self._writer = SummaryWriter(log_dir=str(run_dir), purge_step=purge_step)

    @_names_event_file
    def scalars(self, group: str, values: dict[str, Any], step: int) -> None:
        """``group/<name>`` for every finite number in ``values`` (None and NaN are skipped)."""
        if self._writer is None:
            return
        for name, value in values.items():
            if isinstance(value, Tensor):
                value = value.item()
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                if math.isfinite(value):
                    self._writer.add_scalar(f"{group}/{name}", value, step)

    @_names_event_file
    def image(self, name: str, image: Tensor, step: int) -> None:
        """``frames/<name>``: a (C, H, W) image in [0, 1] (NaN pixels, of a corrupt input frame,
        black)."""
        if self._writer is not None:
            image = torch.nan_to_num(image.detach(), nan=0.0).clamp(0, 1).cpu()
            self._writer.add_image(f"frames/{name}", image, step)

    @_names_event_file
    def points(self, name: str, positions: Tensor, step: int, colors: Tensor | None = None) -> None:
        """``particles/<name>``: an (N, 3) point cloud; colours (N, 3) uint8, default by height."""
        if self._writer is None:
            return
        pos = positions.detach().float().cpu()
        if colors is None:
            z = pos[:, 2]
            t = (z - z.min()) / (z.max() - z.min()).clamp_min(1e-12)
            colors = torch.stack([40 + 60 * t, 90 + 120 * t, 200 + 55 * t], dim=1)
        self._writer.add_mesh(
            f"particles/{name}", vertices=pos[None], colors=colors.to(torch.uint8)[None],
            global_step=step,
        )

    @_names_event_file
    def figure(self, name: str, figure: Any, step: int = 0) -> None:
        """A matplotlib figure under ``frames/<name>``."""
        if self._writer is not None:
            self._writer.add_figure(f"frames/{name}", figure, step)

    @_names_event_file
    def text(self, name: str, text: str, step: int = 0) -> None:
        """``run/<name>``: text (markdown) in the TEXT tab, e.g. the resolved config."""
        if self._writer is not None:
            self._writer.add_text(f"run/{name}", text, step)

    @_names_event_file
    def hparams(self, hparams: dict[str, Any], metric_tags: list[str]) -> None:
        """Once at the end: the run's settings for the HPARAMS tab, against ``metric_tags``.

        Only the HPARAMS plugin's three records are written (the experiment, the session's start
        with the settings, its end). The metric columns name scalar series the run logs anyway
        (e.g. ``summary/surface_rmse_mean``): TensorBoard shows the last value of each, so no
        one-point chart is added to the SCALARS tab (``SummaryWriter.add_hparams`` adds one per
        metric).

        Args:
            hparams: the settings (int, float, str or bool values; others are left out).
            metric_tags: scalar tags shown as the metric columns.
        """
        if self._writer is None:
            return
        from torch.utils.tensorboard.summary import hparams as hparams_summaries

        hp = {k: v for k, v in hparams.items() if isinstance(v, (int, float, str, bool))}
        records = hparams_summaries(hp, dict.fromkeys(metric_tags, 0.0))
        writer = self._writer.file_writer
        for record in records:
            writer.add_summary(record)

    @_names_event_file
    def flush(self) -> None:
        """Write pending events to disk (a killed run keeps what was flushed)."""
        if self._writer is not None:
            self._writer.flush()

    @_names_event_file
    def close(self) -> None:
        """Flush and close the event file (further calls are no-ops)."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None
