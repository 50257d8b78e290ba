"""``torchfluid reconstruct``: stream the input through the Reconstructor and write the run
directory.

Run directory:

* ``config.yaml`` - the resolved config (enough to rerun, and what ``--resume`` continues);
* ``metrics.json`` - ``{"status": ..., "summary": {...}, "frames": [...]}``, rewritten atomically
  after every frame; ``status`` is ``in_progress`` (also what a killed run leaves), ``stopped``
  (``stop_after``), ``interrupted`` (Ctrl-C), ``aborted`` (a second Ctrl-C), ``failed`` (an
  error) or ``complete``; a figure the input cannot give (ground truth missing, a frame not
  rendered) is null;
* ``particles/frame_NNNNN.ply`` - the fluid particles of every frame (``output.particles``);
* ``meshes/frame_NNNNN.ply`` - the fluid's surface mesh of every frame (``output.meshes``,
  :mod:`torchfluid.mesh`);
* ``render.mp4`` - input | reconstruction (the top-view render) | error, one frame per video frame
  (``output.render_video``), H.264 (:func:`~torchfluid.io.video.write_video`), at most
  ``output.video_max_width`` pixels wide. Each frame is first written as a lossless PNG into
  ``render_frames/``; the video is encoded from them (streamed, one frame in memory) at the end and
  on Ctrl-C and after an error, and ``render_frames/`` is deleted once the run is complete;
* ``checkpoints/checkpoint_NNNNN.pt`` - the state after ``NNNNN`` frames
  (:mod:`torchfluid.run.checkpoint`), every ``output.checkpoint_every`` frames, on Ctrl-C and at
  the end;
* TensorBoard events: ``metrics/*`` per frame (with ``metrics/light_*``, the light the
  ``learned`` stage estimated), ``sim/*`` per frame, ``time/*`` per stage,
  ``summary/*`` (the summary's means so far) per frame, labelled ``frames/*`` images and
  ``particles/*`` point clouds at the first frame, every ``output.image_every`` /
  ``output.points_every`` frames and at the last frame, ``run/config`` text, and the HPARAMS
  records once at the end (the settings against the last ``summary/*`` values).

The run directory is created once the input is open, the Reconstructor built and the fluid
settled: a run that fails before its first frame leaves nothing behind.

Resume (``reconstruct(cfg, run_dir, resume=True)``, ``torchfluid reconstruct CONFIG --resume
RUN_DIR``): the config must equal ``RUN_DIR/config.yaml`` (else a :class:`UserError` names the
keys that differ); the run continues from the newest checkpoint, re-reads the input, skips the
frames already done (the height fields of the chunk it resumes in are recomputed: whole chunks, as
in the first run) and writes into the same directory; TensorBoard drops the first run's events from
the resume frame on (``purge_step``). The result equals an uninterrupted run's, bit for bit on the
CPU: the checkpoint holds the whole state that the next frames read
(:class:`~torchfluid.pipeline.ReconstructionState` with the neighbour list its frame hands on,
the RNG states, the per-frame rows), and every frame starts the solver from that state and list
alone (:meth:`~torchfluid.pipeline.Reconstructor.advance_frame`).
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import signal
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor
from tqdm import tqdm

from torchfluid.config import Config, dump_yaml, to_dict
from torchfluid.errors import UserError, VideoError, error_line
from torchfluid.io.source import Chunk, Source, open_source
from torchfluid.logging import RunLogger
from torchfluid.memory import FRAMES_ADVICE, MemoryBudget, frames_bytes
from torchfluid.mesh import MeshProcess
from torchfluid.pipeline import (
    FrameResult,
    HeightFields,
    InputPlan,
    ReconstructionState,
    Reconstructor,
    quality_notes,
)
from torchfluid.render.views import render_perspective, render_top_view
from torchfluid.run.checkpoint import (
    checkpoints,
    load_checkpoint,
    restore_rng_states,
    rng_states,
    save_checkpoint,
)
from torchfluid.run.outputs import FrameOutputs, RenderFrames
from torchfluid.run.rundir import RunDirectory
from torchfluid.run.summary import (
    SUMMARY_KEYS,
    error_text,
    frame_metrics,
    given_light,
    heights_metrics,
    hparams,
    image_metrics,
    light_metrics,
    material_match,
    summarize,
)
from torchfluid.run.writer import BackgroundWriter
from torchfluid.runtime import (
    CompileChoice,
    ThreadChoice,
    available_cores,
    busy_cores,
    choose_threads,
    cpu_threads,
    resolve_device,
    seed_everything,
    write_json,
)

log = logging.getLogger(__name__)


class RunInterrupted(KeyboardInterrupt):
    """Ctrl-C or SIGTERM stopped the run after a whole frame; the run directory is complete up to
    it.

    Attributes:
        run_dir: the run directory (resumable with ``--resume``).
        frames_done: frames reconstructed and saved (``unit``: what was done, e.g. the steps of
            ``torchfluid train``).
        signum: the signal that asked for the stop.
        exit_code: what the command exits with, ``128 + signum`` (130 for Ctrl-C, 143 for
            SIGTERM).
    """

    def __init__(
        self, run_dir: Path, frames_done: int, signum: int = signal.SIGINT, unit: str = "frames"
    ) -> None:
        super().__init__(f"interrupted after {frames_done} {unit}, saved in {run_dir}")
        self.run_dir = run_dir
        self.frames_done = frames_done
        self.signum = int(signum)
        self.exit_code = 128 + self.signum


class StageClock:
    """Wall seconds per stage (``time/<stage>``), synchronizing CUDA around each stage."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.seconds: dict[str, float] = {}

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    @contextlib.contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        self._sync()
        start = time.perf_counter()
        try:
            yield
        finally:
            self._sync()
            self.seconds[stage] = self.seconds.get(stage, 0.0) + time.perf_counter() - start

    def take(self) -> dict[str, float]:
        """The seconds since the last call, by stage."""
        seconds, self.seconds = self.seconds, {}
        return seconds


class StopRequest:
    """Ctrl-C (SIGINT) or SIGTERM (what schedulers and ``timeout`` send) asks the run to stop
    after the current frame; a second signal aborts at once.

    Only installs its handlers in the main thread (signals cannot be handled elsewhere).

    Attributes:
        signum: the signal that asked for the stop, or None.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    @property
    def requested(self) -> bool:
        return self.signum is not None

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.signum = signum
        log.warning("stopping after this frame (%s again to abort at once)",
                    "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name)


@dataclass
class RunProgress:
    """Where a run stands: the reconstruction's state and what the run has recorded.

    Attributes:
        state: the reconstruction's state (what the next frame depends on).
        rows: the per-frame metrics rows so far.
        settle_seconds: wall time of the settling.
        threads: the run's thread choice (:class:`~torchfluid.runtime.ThreadChoice` as a dict).
        compiled: the run's compile choice (:class:`~torchfluid.runtime.CompileChoice` as a
            dict).
        schedule: the run's speed of sound and guided steps (:func:`schedule_record`).
    """

    state: ReconstructionState
    rows: list[dict[str, Any]] = field(default_factory=list)
    settle_seconds: float = 0.0
    threads: dict[str, Any] | None = None
    compiled: dict[str, Any] | None = None
    schedule: dict[str, Any] | None = None

    @property
    def frames_done(self) -> int:
        return self.state.frames_done

    def payload(self, cfg: Config, complete: bool) -> dict[str, Any]:
        """The checkpoint of this progress (:mod:`torchfluid.run.checkpoint`)."""
        return {
            "complete": complete, "frames_done": self.frames_done,
            "reconstruction": self.state.to_payload(), "rows": self.rows,
            "settle_seconds": float(self.settle_seconds), "rng": rng_states(),
            "config": to_dict(cfg), "threads": self.threads, "compiled": self.compiled,
            "schedule": self.schedule,
        }

    @classmethod
    def from_payload(cls, payload: dict[str, Any], device: torch.device) -> RunProgress:
        return cls(
            ReconstructionState.from_payload(payload["reconstruction"], device),
            list(payload["rows"]), payload["settle_seconds"], payload.get("threads"),
            payload.get("compiled"), payload.get("schedule"),
        )


class ReconstructionRun:
    """One run's frames and outputs: frame by frame reconstruction, logging and checkpoints.

    Args:
        cfg: the config.
        rec: the Reconstructor of the input.
        plan: what :meth:`Reconstructor.for_input` decided.
        run_dir: the run directory.
        source: the input.
        progress: where the run stands (fresh after settling, or a checkpoint's).
        last_frame: the index of the input's last frame, whose images are logged (None: not
            known). A run stopped early logs no images at its own last frame, as the
            uninterrupted run does not: the resumed run then gives the same rows.
    """

    def __init__(
        self, cfg: Config, rec: Reconstructor, plan: InputPlan, run_dir: Path, source: Source,
        progress: RunProgress, last_frame: int | None = None,
    ) -> None:
        self.cfg = cfg
        self.rec = rec
        self.plan = plan
        self.run_dir = run_dir
        self.truth = source.truth
        self.progress = progress
        self.clock = StageClock(rec.device)
        self.view = rec.patch_view(progress.state.still_level)
        # Every run starts a TensorBoard session at its first frame: on resume, TensorBoard drops
        # the earlier attempts' events from that frame on.
        self.logger = RunLogger(run_dir, purge_step=progress.frames_done)
        self.outputs = FrameOutputs(cfg, run_dir, self.logger, source.info.fps, last_frame)
        self.finish_clock = StageClock(rec.device)  # the writer thread's stages
        self.writer = BackgroundWriter(enabled=cfg.output.background)
        # splashsurf holds the interpreter lock: on the writer's thread it would stop the loop
        self.mesh_process = MeshProcess() if cfg.output.background and cfg.output.meshes else None
        if cfg.output.meshes:
            rec.mesh_settings()  # the iso level's calibration meshes here, before the writer
        self.material = material_match(
            rec, self.truth.initial_positions, progress.state.static_positions
        )

    def frame(self, chunk: Chunk, fields: HeightFields, k: int) -> None:
        """Reconstruct video frame ``progress.frames_done`` (chunk row ``k``) and hand it on.

        The loop's thread runs the frame's guided simulation only. What is derived from its
        result (the surface mesh, the metrics row, the views) and what is written (files,
        events, metrics.json, the checkpoint) are jobs of the run's
        :class:`~torchfluid.run.writer.BackgroundWriter`, in that order, while the loop
        simulates the next frame: a checkpoint never lands before its frame's files and row.
        ``time/io`` is the time the loop waited to hand the frame before over (a full queue).
        """
        p, rec = self.progress, self.rec
        frame = chunk.frames[k]
        offset, level, static = p.state.target_offset, p.state.still_level, p.state.static_positions
        with self.clock("guided_sph"):
            state, result = rec.reconstruct_frame(p.state, frame, fields, k)
        for text in result.notes:
            log.warning(text)
        p.state = state
        times = {"heightfield": fields.seconds_per_frame, "io": 0.0, **self.clock.take()}
        with self.clock("io"):
            self.writer.submit(self._finish_frame, chunk, fields, k, result, offset, level,
                               static, times)
            self.write_metrics("in_progress")
            every = self.cfg.output.checkpoint_every
            if every and p.frames_done % every == 0:
                self.checkpoint()

    def _finish_frame(
        self, chunk: Chunk, fields: HeightFields, k: int, result: FrameResult, offset: float,
        still_level: float, static: Tensor, times: dict[str, float],
    ) -> None:
        """A simulated frame's mesh, metrics row, views, files and events (a writer job)."""
        p, rec, clock = self.progress, self.rec, self.finish_clock
        frame, index = chunk.frames[k], result.frame
        mesh = None
        if self.cfg.output.meshes:
            with clock("mesh"):
                mesh = rec.surface_mesh(result.state, self.mesh_process)
        with clock("metrics"):
            truth_k = None if chunk.heights is None else chunk.heights[k]
            row = frame_metrics(
                rec, result, offset, still_level, truth_k, fields.low[k],
                self.truth.particles(index), static, self.material, mesh,
            )
        top, perspective = None, None
        if self.outputs.wants_top_view(index):
            with clock("render"):
                top = render_top_view(self.view, frame, result.state.positions, fields.high[k])
                if self.outputs.wants_images(index):
                    surface = result.surface.view(rec.column_shape)[None]
                    perspective = render_perspective(
                        self.view, frame, result.state.positions, fields.high[k], surface
                    )
        row.update(heights_metrics(fields, k))
        row.update(image_metrics(top))
        row.update(light_metrics(fields.light, k, given_light(self.cfg),
                                 chunk.heights is not None))
        row["seconds"] = times["heightfield"] + times["guided_sph"]
        for text in quality_notes(row, p.rows):
            log.warning(text)
        p.rows.append(row)
        self.outputs.write(frame, fields, k, result, top, perspective, mesh)
        self.outputs.log_scalars(row, {**times, **clock.take()}, self.summary())
        self.logger.flush()

    def checkpoint(self, complete: bool = False) -> None:
        """Queue the checkpoint of the progress now (its state and RNG states taken now, its
        rows when the writer reaches it: those of the frames done by then)."""
        payload = self.progress.payload(self.cfg, complete)
        self.writer.submit(self._save_checkpoint, payload)

    def _save_checkpoint(self, payload: dict[str, Any]) -> None:
        rows, done = list(self.progress.rows), payload["frames_done"]
        if len(rows) != done:  # the jobs run in order: this would be a bug, not a user error
            raise RuntimeError(f"a checkpoint of {done} frames found {len(rows)} rows")
        save_checkpoint(self.run_dir, {**payload, "rows": rows}, self.cfg.output.keep_checkpoints)

    def summary(self) -> dict[str, Any]:
        """The run's summary over the rows written so far."""
        p = self.progress
        return summarize(
            self.rec, self.plan, p.rows, p.state.target_offset, p.state.still_level,
            p.settle_seconds, p.threads
        )

    def latest_row(self) -> dict[str, Any] | None:
        """The metrics row of the last frame the writer has finished, or None."""
        rows = self.progress.rows
        return rows[-1] if rows else None

    def write_metrics(self, status: str, error: str | None = None) -> None:
        """Queue a rewrite of metrics.json (atomic): the status (and for a failed run, why), the
        summary and every frame's row as they are when the writer reaches it."""
        self.writer.submit(self.write_metrics_now, status, error)

    def write_metrics_now(self, status: str, error: str | None = None) -> None:
        """Rewrite metrics.json in the calling thread (the writer's, or the loop's once the
        writer is closed)."""
        data: dict[str, Any] = {"status": status}
        if error is not None:
            data["error"] = error
        rows = list(self.progress.rows)
        write_json(self.run_dir / "metrics.json",
                   {**data, "summary": self.summary(), "frames": rows})

    def stop(self, status: str) -> None:
        """End early (resumable): checkpoint, metrics.json, render.mp4 of the frames so far."""
        self.checkpoint()
        self.write_metrics(status)
        self.writer.flush()
        if self.cfg.output.render_video:
            self.outputs.video.encode(self.progress.frames_done)

    def encode_video(self) -> None:
        """render.mp4 of the frames written so far, for a run that failed (resumable, as one
        stopped): a failure to encode is logged, not raised over the run's own error."""
        if not self.cfg.output.render_video:
            return
        try:
            self.outputs.video.encode(self.progress.frames_done)
        except Exception as exc:  # noqa: BLE001 - the run's error is the one to report
            log.warning("render.mp4 of the frames done could not be written: %s", error_line(exc))

    def finish(self) -> dict[str, Any]:
        """End a complete run: render.mp4, final checkpoint, metrics.json, hparams; the summary."""
        self.writer.flush()  # the frames' images, before they are encoded
        if self.cfg.output.render_video:
            self.outputs.video.encode(self.progress.frames_done)
        self.checkpoint(complete=True)
        self.write_metrics("complete")
        self.writer.flush()
        summary = self.summary()
        logged = [f"summary/{k}" for k in SUMMARY_KEYS if summary[k] is not None]
        self.logger.hparams(hparams(self.cfg, self.rec), logged)
        self.outputs.video.remove()
        return summary

    def close(self, raise_errors: bool = True, discard: bool = False) -> None:
        """Finish what the writer holds (``discard``: only its job running now), then close the
        logger; ``raise_errors=False`` (a run already failing) logs a writer's error instead of
        raising it over the first one."""
        try:
            self.writer.close(discard)
        except Exception as exc:  # noqa: BLE001 - only when told not to raise
            if raise_errors:
                raise
            log.warning("writing the run's last outputs failed too: %s", error_line(exc))
        finally:
            if self.mesh_process is not None:
                self.mesh_process.close()
            self.logger.close()


def _chunks_with_fields(
    rec: Reconstructor, plan: InputPlan, first: Chunk, rest: Iterator[Chunk],
    progress: RunProgress,
) -> Iterator[tuple[Chunk, HeightFields]]:
    """The chunks that hold frames not done yet, each with its height fields (the first chunk's
    from the plan; a chunk wholly done before a resume is skipped unread by the stage)."""
    if first.start + len(first) > progress.frames_done:
        yield first, plan.first
    for chunk in rest:
        if chunk.start + len(chunk) <= progress.frames_done:
            continue
        yield chunk, rec.height_fields(chunk.frames, progress.state.frame_previous)


def _run_frames(run: ReconstructionRun, chunks, stop: StopRequest, stop_after, bar) -> str:
    """Reconstruct the frames not done yet; returns how the loop ended (the status)."""
    for chunk, fields in chunks:
        for k in range(run.progress.frames_done - chunk.start, len(chunk)):
            run.frame(chunk, fields, k)
            row = run.latest_row()
            if row is not None:
                bar.set_postfix(s_per_frame=f"{row['seconds']:.2f}", err=error_text(row))
            bar.update(1)
            if stop.requested:
                return "interrupted"
            if stop_after is not None and run.progress.frames_done >= stop_after:
                return "stopped"
    return "complete"


def latest_checkpoint(run_dir: Path) -> dict[str, Any] | None:
    """The newest readable checkpoint of ``run_dir`` (an unreadable one, e.g. truncated by a full
    disk, is named and skipped), or None when there is none."""
    found = checkpoints(run_dir)
    skipped = []
    for path in reversed(found):
        try:
            payload = load_checkpoint(path)
        except UserError as exc:
            log.warning("%s; skipping it", exc)
            skipped.append(path.name)
            continue
        if skipped:
            log.warning("resuming from %s (the newest readable checkpoint)", path.name)
        return payload
    if skipped:
        log.warning("no readable checkpoint in %s: the run starts over", run_dir)
    return None


def run_threads(
    cfg: Config, particles: int, checkpoint: dict[str, Any] | None
) -> ThreadChoice:
    """The thread count of a run (:func:`~torchfluid.runtime.choose_threads`). A resumed run
    with ``threads: auto`` keeps the count its start chose (the results are bitwise those of
    one thread count), whatever the load is now."""
    recorded = (checkpoint or {}).get("threads")
    if cfg.threads == "auto" and recorded:
        return ThreadChoice(
            int(recorded["threads"]), "checkpoint", available_cores(), None, particles,
            f"resumed: the count the run's start chose ({recorded['source']}: "
            f"{recorded['reason']})",
        )
    env = os.environ.get("OMP_NUM_THREADS")
    busy = None if cfg.threads != "auto" or env else busy_cores()
    return choose_threads(particles, available_cores(), busy, cfg.threads, env)


def resumed_compile(cfg: Config, checkpoint: dict[str, Any] | None) -> CompileChoice | None:
    """The compile choice a resumed run with ``sph.compile: auto`` keeps (compiled and eager
    steps round differently; a resumed run continues bitwise), or None to decide anew."""
    recorded = (checkpoint or {}).get("compiled")
    if cfg.sph.compile != "auto" or not recorded:
        return None
    return CompileChoice(
        bool(recorded["enabled"]), "checkpoint", recorded["particle_steps"], recorded["cache"],
        f"resumed: the choice the run's start made ({recorded['source']}: {recorded['reason']})",
    )


def schedule_record(rec: Reconstructor) -> dict[str, Any]:
    """The speed of sound and the guided steps a run takes (what a resume must take too)."""
    return {"sound_speed": rec.solver.sound_speed, "steps_per_frame":
            rec.schedule.steps_per_frame, "dt": rec.schedule.dt}


def check_resumed_schedule(recorded: dict[str, Any], rec: Reconstructor, run_dir: Path) -> None:
    """Refuse a resume whose input and code give another speed of sound or other guided steps
    than the run's start took: its frames would not continue the same simulation.

    Raises:
        UserError: they differ.
    """
    now = schedule_record(rec)
    if (recorded["steps_per_frame"] == now["steps_per_frame"]
            and math.isclose(recorded["sound_speed"], now["sound_speed"], rel_tol=1e-9)):
        return
    raise UserError(
        f"{run_dir} was started at a speed of sound of {recorded['sound_speed']:.4g} m/s and "
        f"{recorded['steps_per_frame']} guided steps a frame; its input with this torchfluid "
        f"gives {now['sound_speed']:.4g} m/s and {now['steps_per_frame']}: resume it with the "
        "torchfluid that started it, or start a new run"
    )


def _holds_run(run_dir: Path) -> bool:
    return bool(checkpoints(run_dir)) or (run_dir / "metrics.json").exists()


def reconstruct(
    cfg: Config,
    out: str | Path | None = None,
    progress: bool = True,
    *,
    resume: bool = False,
    stop_after: int | None = None,
    max_memory: int | None = None,
) -> Path:
    """Run the whole reconstruction of ``cfg``'s input; returns the run directory.

    Args:
        cfg: the experiment config.
        out: the run directory (default ``runs/<name>/<timestamp>/``); with ``resume``, the run to
            continue.
        progress: show the tqdm progress bar.
        resume: continue the run in ``out`` from its newest readable checkpoint (``cfg`` must
            equal its config.yaml); a run without a checkpoint yet starts over, a complete one is
            left as it is.
        stop_after: stop (resumable, ``status: stopped``) once this many frames are done.
        max_memory: bytes the run may use (default: the memory available on its device); a plan
            estimated above it is refused before it is allocated (:mod:`torchfluid.memory`).

    Raises:
        RunInterrupted: Ctrl-C or SIGTERM stopped the run after a whole frame (everything
            written).
        UserError: a bad config, input or run directory, or a plan too large for the memory.

    Threads: one until the fluid's size is known (the input is opened and its first chunk read
    on one thread), then :func:`run_threads`'s count; the caller's count is restored after.
    """
    with cpu_threads(1):
        return _reconstruct(cfg, out, progress, resume, stop_after, max_memory)


def _reconstruct(
    cfg: Config, out: str | Path | None, progress: bool, resume: bool, stop_after: int | None,
    max_memory: int | None,
) -> Path:
    seed_everything(cfg.seed)
    device = resolve_device(cfg.device)
    budget = MemoryBudget.for_device(device, max_memory)
    source = open_source(cfg)
    budget.check(frames_bytes(source.info, cfg.video.chunk_size), FRAMES_ADVICE)
    chunks = source.chunks(cfg.video.chunk_size, device)
    first = next(chunks, None)
    if first is None:
        raise VideoError(f"{source.info.input}: no frames to reconstruct")
    if resume:
        directory = RunDirectory.resume(cfg, out)
    else:
        directory = RunDirectory.create(cfg, out, _holds_run)
    run: ReconstructionRun | None = None
    status = "failed"
    directory.hold_space()
    try:
        checkpoint = latest_checkpoint(directory.path) if resume else None
        if checkpoint is not None and checkpoint["complete"]:
            RenderFrames(directory.path, 1.0).remove()
            log.info("%s is complete (%d frames)", directory.path, checkpoint["frames_done"])
            return directory.path
        rec, plan = Reconstructor.for_input(
            cfg, source.info, first.frames, device, budget, resumed_compile(cfg, checkpoint)
        )
        if checkpoint is not None:  # before the notes: a refused resume stays one line
            check_resumed_schedule(checkpoint["schedule"], rec, directory.path)
        note = source.info.patch_note()
        if note is not None:  # after the checks: a bad input stays one line
            log.info(note)
        if plan.sizing != "fixed sizes":
            log.info("fluid sizing: %s", plan.sizing)
        log.info("speed of sound %.4g m/s (%s): %d guided steps of %.3g ms a frame",
                 rec.solver.sound_speed,
                 rec.sound_speed_source(),
                 rec.schedule.steps_per_frame, 1e3 * rec.schedule.dt)
        log.info("SPH steps %s (%s)", "compiled" if plan.compiled.enabled else "eager",
                 plan.compiled.reason)
        choice = run_threads(cfg, rec.block.particle_count(), checkpoint)
        torch.set_num_threads(choice.threads)
        log.info("%d CPU thread%s (%s)", choice.threads, "" if choice.threads == 1 else "s",
                 choice.reason)
        if device.type == "cpu" and choice.threads > choice.cores:
            log.warning("%d CPU threads on %d cores: each waits for the others (docs/BENCHMARKS.md "
                        "'Threads'); --threads %d or fewer is faster", choice.threads,
                        choice.cores, choice.cores)
        for warning in plan.warnings:
            log.warning(warning)
        if checkpoint is not None:
            start = RunProgress.from_payload(checkpoint, device)
            restore_rng_states(checkpoint["rng"])
        else:
            t0 = time.perf_counter()
            state = rec.start(source.truth.shared_initial_positions(rec.block.particle_count()))
            start = RunProgress(state, settle_seconds=time.perf_counter() - t0)
        start.threads = choice.as_dict()
        start.compiled = plan.compiled.as_dict()
        start.schedule = schedule_record(rec)
        # the input's last frame, not stop_after's: a stopped run then renders and logs what the
        # uninterrupted one does, and its resume gives the same rows
        count = source.info.frames  # None where a video does not say
        last = None if count is None else count - 1
        run = ReconstructionRun(cfg, rec, plan, directory.path, source, start, last)
        if checkpoint is None:
            run.logger.scalars("time", {"settle": start.settle_seconds}, 0)
            run.logger.text("config", f"```yaml\n{dump_yaml(cfg)}```")
        bar = tqdm(
            total=source.info.frames, initial=start.frames_done, unit="frame", desc=cfg.name,
            disable=not progress,
        )
        with StopRequest() as stop:
            frames = _chunks_with_fields(rec, plan, first, chunks, run.progress)
            try:
                status = _run_frames(run, frames, stop, stop_after, bar)
            finally:  # an error's line then starts a line of its own, after the bar
                bar.close()
            if status == "complete":
                run.finish()
            else:
                run.stop(status)
    except BaseException as exc:
        status = "aborted" if isinstance(exc, KeyboardInterrupt) else "failed"
        if run is not None:
            directory.release_space()
            # the writer finishes the frames it holds; an abort keeps only what is written
            run.close(raise_errors=False, discard=status == "aborted")
        if run is not None and run.progress.rows:
            run.write_metrics_now(status, error=error_line(exc))
            if status == "failed" and not isinstance(exc, OSError):  # a full disk takes no video
                run.encode_video()
        elif not resume:
            directory.discard()  # nothing reconstructed: leave nothing behind
        raise
    finally:
        try:
            if run is not None:
                run.close()
        finally:
            directory.close()  # the lock goes even where closing the run fails (a full disk)
    if status == "interrupted":
        raise RunInterrupted(directory.path, run.progress.frames_done, stop.signum)
    return directory.path
