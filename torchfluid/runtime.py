"""Run-time plumbing shared by every command: messages, device choice, seeding, atomic writes.

Messages. Modules tell the user things through the ``logging`` module (loggers under
``torchfluid``): notes at INFO (the fluid's sizing), warnings at WARNING (what makes the input
unreliable). The ``torchfluid`` command sends them to stderr (:func:`configure_messages`), so that
stdout carries only a command's result (the run directory); used as a library, Python's default
shows the warnings only.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import logging
import math
import os
import random
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchfluid.errors import UserError

#: The parent of every torchfluid logger.
LOGGER_NAME = "torchfluid"


class _MessageHandler(logging.Handler):
    """One line per message on stderr, written around any progress bar (``tqdm.write``)."""

    PREFIX = {logging.WARNING: "warning: ", logging.ERROR: "error: ", logging.DEBUG: "debug: "}

    def emit(self, record: logging.LogRecord) -> None:
        from tqdm import tqdm

        try:
            prefix = self.PREFIX.get(record.levelno, "")
            tqdm.write(f"torchfluid: {prefix}{record.getMessage()}", file=sys.stderr)
        except Exception:  # pragma: no cover - logging must never raise
            self.handleError(record)


def configure_messages(level: int = logging.INFO) -> None:
    """Send torchfluid's messages of ``level`` and above to stderr, one line each (the CLI's
    ``--quiet``: WARNING, default: INFO, ``--verbose``: DEBUG)."""
    logger = logging.getLogger(LOGGER_NAME)
    for handler in list(logger.handlers):
        if isinstance(handler, _MessageHandler):
            logger.removeHandler(handler)
    logger.addHandler(_MessageHandler())
    logger.setLevel(level)


def resolve_device(name: str) -> torch.device:
    """``auto`` -> CUDA when available, else CPU; ``cuda`` without a GPU is a user error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise UserError("device 'cuda' requested but no CUDA device is available; use cpu or auto")
    if name not in ("cpu", "cuda"):
        raise UserError(f"device {name!r} is not accepted; choose one of: auto, cpu, cuda")
    return torch.device(name)


#: Fluid particles from which ``auto`` gives a run a second thread, where two cores are free.
#: `torchfluid bench threads` (docs/BENCHMARKS.md "Threads", 2 cores): on free cores 2 threads
#: gain 1.1-1.4x below 16k particles and 1.6-1.7x from 16k; a second thread that meets a busy
#: core costs 2-25x, most at small sizes. So a second thread is taken only where it gains 1.5x.
#: Past two threads, one more per ``TWO_THREADS_FROM / 2`` particles is an assumption (measured
#: on 2 cores only).
TWO_THREADS_FROM = 16_000
#: A core counts as free when at most this share of it is busy.
BUSY_MARGIN = 0.25


@dataclass(frozen=True)
class ThreadChoice:
    """How many CPU threads a run uses, and why (reported in metrics.json).

    Attributes:
        threads: the thread count set (``torch.set_num_threads``).
        source: ``setting`` (``threads`` in the config, ``--threads``), ``OMP_NUM_THREADS``,
            ``auto`` (:func:`choose_threads`) or ``checkpoint`` (a resumed run keeps the count
            its start chose: results are bitwise those of one thread count).
        cores: CPU cores this process may run on.
        free_cores: cores not busy with other work when the choice was made, or None (not
            measured).
        particles: the fluid's particle count the choice was made for.
        reason: the rule that decided, in words.
    """

    threads: int
    source: str
    cores: int
    free_cores: float | None
    particles: int
    reason: str

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def available_cores() -> int:
    """CPU cores this process may run on (its affinity mask, else the machine's count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def _cpu_times() -> tuple[float, float] | None:
    """(busy, total) jiffies of all CPUs from /proc/stat, or None where there is none."""
    try:
        with open("/proc/stat") as f:
            fields = [float(v) for v in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    if len(fields) < 4:
        return None
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0.0)  # idle + iowait
    total = sum(fields[:8])
    return total - idle, total


def busy_cores(interval: float = 0.2) -> float | None:
    """Cores busy with other work: the larger of the busy share of all CPUs over ``interval``
    seconds (this process sleeps meanwhile) and the 1-minute load average, or None where neither
    can be read. The larger, because a shared machine's load comes in bursts and a second thread
    that meets a busy core costs far more than one thread too few."""
    cores = os.cpu_count() or 1
    estimates = []
    before = _cpu_times()
    if before is not None:
        time.sleep(interval)
        after = _cpu_times()
        if after is not None and after[1] > before[1]:
            estimates.append(cores * (after[0] - before[0]) / (after[1] - before[1]))
    if hasattr(os, "getloadavg"):
        estimates.append(os.getloadavg()[0])
    return min(float(cores), max(estimates)) if estimates else None


def choose_threads(
    particles: int, cores: int, busy: float | None, setting: int | str = "auto",
    environment: str | None = None,
) -> ThreadChoice:
    """The thread count of a run of ``particles`` fluid particles.

    An integer ``setting`` (``--threads N``) wins, then ``OMP_NUM_THREADS`` (``environment``).
    Otherwise (``auto``) a thread must pay for itself and find a core: one thread below
    :data:`TWO_THREADS_FROM` particles, else as many as the fluid is large (one more thread per
    ``TWO_THREADS_FROM / 2`` particles) but no more than the cores that are free (at most
    :data:`BUSY_MARGIN` of a core busy elsewhere). Unknown load counts as a free machine.

    Example:
        >>> choose_threads(1_600, cores=2, busy=0.0).threads  # the Quickstart: too small
        1
        >>> choose_threads(64_000, cores=2, busy=0.1).threads  # large, machine idle
        2
        >>> choose_threads(64_000, cores=2, busy=1.0).threads  # another job holds a core
        1
        >>> choose_threads(1_600, cores=2, busy=0.0, setting=2).source
        'setting'
    """
    free = None if busy is None else max(0.0, cores - busy)

    def made(threads: int, source: str, reason: str) -> ThreadChoice:
        return ThreadChoice(max(1, int(threads)), source, cores, free, int(particles), reason)

    if setting != "auto":
        return made(int(setting), "setting", f"threads = {setting} was asked for")
    if environment:
        try:
            return made(int(environment), "OMP_NUM_THREADS", f"OMP_NUM_THREADS={environment}")
        except ValueError:
            pass
    if particles < TWO_THREADS_FROM:
        return made(1, "auto", f"{particles:,} particles: below {TWO_THREADS_FROM:,} a second "
                    "thread costs more than it saves")
    useful = max(1, math.floor(2 * particles / TWO_THREADS_FROM))
    if free is None:
        return made(min(cores, useful), "auto", "load unknown: the machine counted as free")
    usable = max(1, math.floor(free + BUSY_MARGIN))
    threads = min(cores, useful, usable)
    return made(threads, "auto", f"{particles:,} particles would use {min(cores, useful)} "
                f"threads; {free:.2f} of {cores} cores free")


@contextlib.contextmanager
def cpu_threads(threads: int) -> Iterator[int]:
    """Run the block with ``threads`` torch CPU threads, then restore the previous count."""
    old = torch.get_num_threads()
    torch.set_num_threads(max(1, int(threads)))
    try:
        yield torch.get_num_threads()
    finally:
        torch.set_num_threads(old)


#: Seconds ``torch.compile`` adds to a run before its steps pay: tracing and building the
#: solver's functions with the compile cache empty (``cold``) or filled by an earlier run of the
#: same torch (``warm``: tracing and loading only). The Quickstart with ``sph.compile=true``, one
#: thread, on the 2-core VM (docs/BENCHMARKS.md "Compilation"): about 300 s cold, 33 s warm.
COMPILE_SECONDS = {"cold": 300.0, "warm": 40.0}
#: Seconds a compiled step saves per fluid particle against an eager one on one CPU thread: at
#: 1,600 particles (the Quickstart) a guided step takes about 31 ms compiled against 38 ms eager.
#: Larger fluids save more per particle (`bench sph`), so the figure errs on the side of eager.
COMPILE_SAVING_PER_PARTICLE_STEP = 4e-6


@dataclass(frozen=True)
class CompileChoice:
    """Whether a run's SPH steps go through ``torch.compile``, and why (in metrics.json).

    Attributes:
        enabled: the solver's pair passes and neighbor search are compiled.
        source: ``setting`` (``sph.compile: true|false``), ``auto`` (:func:`choose_compile`) or
            ``checkpoint`` (a resumed run keeps its start's choice: compiled and eager steps
            round differently, and a resumed run continues bitwise).
        particle_steps: fluid particles x SPH steps the run is expected to take (None: the
            input does not say how many frames it has).
        cache: ``warm`` or ``cold``: the compile cache held this torch's kernels already, or not.
        reason: the rule that decided, in words.
    """

    enabled: bool
    source: str
    particle_steps: int | None
    cache: str
    reason: str

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def choose_compile(
    setting: bool | str, particle_steps: int | None, cache_warm: bool, available: bool
) -> CompileChoice:
    """Whether a run of ``particle_steps`` fluid particle-steps compiles its SPH steps.

    ``true`` or ``false`` wins (``true`` still runs eagerly where compilation is unavailable,
    with a warning then). ``auto`` compiles only where the seconds the compiled steps save
    (:data:`COMPILE_SAVING_PER_PARTICLE_STEP` per particle-step) exceed what compiling costs
    (:data:`COMPILE_SECONDS` of the cache's state); a run of unknown length runs eagerly.

    Example:
        >>> choose_compile("auto", 1_600 * 1_000, cache_warm=True, available=True).enabled
        False
        >>> choose_compile("auto", 64_000 * 4_000, cache_warm=False, available=True).enabled
        True
        >>> choose_compile(True, 1_000, cache_warm=False, available=True).source
        'setting'
    """
    cache = "warm" if cache_warm else "cold"

    def made(enabled: bool, source: str, reason: str) -> CompileChoice:
        return CompileChoice(enabled, source, particle_steps, cache, reason)

    if setting is not None and setting != "auto":
        return made(bool(setting), "setting", f"sph.compile = {str(bool(setting)).lower()}")
    if not available:
        return made(False, "auto", "torch.compile is unavailable (TORCHFLUID_NO_COMPILE)")
    if particle_steps is None:
        return made(False, "auto", "the run's length is unknown: compiling may not pay")
    saving = COMPILE_SAVING_PER_PARTICLE_STEP * particle_steps
    cost = COMPILE_SECONDS[cache]
    pays = saving > cost
    return made(pays, "auto", f"{particle_steps:,} particle-steps save about {saving:.0f} s "
                f"compiled; compiling with a {cache} cache costs about {cost:.0f} s")


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy and torch (all devices) once at the start of a run."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def check_file_target(path: str | Path) -> Path:
    """``path`` as a file to write later, checked now so that long work is not done for
    nothing: not a folder, a device, a pipe or a socket, and no file where a folder of its path
    should be (nothing is created).

    Raises:
        UserError: ``path`` is not a regular file where it exists.
        NotADirectoryError: a file stands where a folder of the path should be.
    """
    path = Path(path)
    if path.exists() and not path.is_file():
        what = "a folder" if path.is_dir() else "not a regular file (a device, pipe or socket)"
        raise UserError(f"{path} is {what}; give the path of a file to write")
    parent = next((p for p in path.parents if p.exists()), None)
    if parent is not None and not parent.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, "Not a directory (a file is in the way)",
                                 str(parent))
    return path


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds.

    A crash or kill mid-write leaves the previous file (or none), never a half-written one.

    Raises:
        UserError: ``path`` is a folder, a device, a pipe or a socket (the rename would replace
            it, ``/dev/null`` included).
    """
    path = check_file_target(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if tmp_path.exists():
            os.chmod(tmp_path, 0o644)  # mkstemp makes 0600; outputs are ordinary files
        os.replace(tmp_path, path)
    except OSError as exc:
        if exc.filename is None:  # e.g. a full disk inside a library's writer: name the file
            raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from None
        raise
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_torch(path: str | Path, data: Any) -> None:
    """``torch.save`` ``data`` atomically. Serialized in memory and written by Python: a full
    disk is then an OSError naming the file (torch's own file writer reports it as an internal
    assertion)."""
    buffer = io.BytesIO()
    torch.save(data, buffer)
    with atomic_path(path) as tmp:
        tmp.write_bytes(buffer.getbuffer())


def write_json(path: str | Path, data: Any) -> None:
    """Write JSON atomically (NaN/inf are written as null: a figure that cannot be computed)."""
    text = json.dumps(_finite(data), indent=2)
    with atomic_path(path) as tmp:
        tmp.write_text(text + "\n")


def read_json(path: str | Path) -> Any:
    """Read a JSON file written by :func:`write_json`."""
    return json.loads(Path(path).read_text())


def write_text(path: str | Path, text: str) -> None:
    """Write a text file atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def _finite(data: Any) -> Any:
    if isinstance(data, float):
        return data if np.isfinite(data) else None
    if isinstance(data, dict):
        return {k: _finite(v) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return [_finite(v) for v in data]
    if isinstance(data, (np.floating, np.integer)):
        return _finite(data.item())
    return data
