"""The run directory: a new one (``runs/<name>/<timestamp>/`` or ``--out``), or an existing one to
resume, whose config must be the one given.

A :class:`RunDirectory` holds an exclusive lock on its directory (``.lock``, with the owner's
process id) from when it is opened until it is closed: a second run into the same directory stops
at once, naming the process that holds it. The lock is an ``flock``, which the kernel releases when
the process ends however it ends, so a lock left by a killed run is stale and taken over. A new
directory that fails before its run wrote anything is removed (:meth:`RunDirectory.discard`), with
any parent folders the run created for it: a run that fails before its first frame leaves nothing.
It also holds back a little of its disk (:meth:`RunDirectory.hold_space`), released to write the
last metrics.json when the disk fills up (:meth:`RunDirectory.release_space`).
"""

from __future__ import annotations

import fcntl
import fnmatch
import os
import shutil
from datetime import datetime
from pathlib import Path
from typing import Any

from torchfluid.config import dump_yaml, load_config, to_dict
from torchfluid.errors import UserError
from torchfluid.runtime import write_text

LOCK_FILE = ".lock"
#: Space held back on the run's disk (``.reserve``) so that a run which fills the disk can still
#: write the metrics.json that says so; released at the end of the run.
RESERVE_FILE = ".reserve"
RESERVE_BYTES = 1 << 20


def default_run_dir(name: str) -> Path:
    """``runs/<name>/<timestamp>/``, numbered when that exists already.

    Raises:
        UserError: ``name`` is empty, absolute or climbs out of ``runs/`` (``..``): a run
            elsewhere takes ``--out``.
    """
    parts = Path(name).parts
    if not parts or Path(name).is_absolute() or ".." in parts:
        raise UserError(
            f"name = {name!r} must be a relative name under runs/ (no leading /, no '..'); "
            "give --out DIR for a run directory elsewhere"
        )
    stamp = datetime.now().strftime("%Y-%m-%d_%H%M%S")
    path = Path("runs") / name / stamp
    n = 1
    while path.exists():
        path = Path("runs") / name / f"{stamp}_{n}"
        n += 1
    return path


def flat_config(cfg: Any) -> dict[str, Any]:
    """The config as ``{"a.b": value}``."""

    def flat(data: dict[str, Any], prefix: str) -> dict[str, Any]:
        out = {}
        for key, value in data.items():
            if isinstance(value, dict):
                out.update(flat(value, f"{prefix}{key}."))
            else:
                out[f"{prefix}{key}"] = value
        return out

    return flat(to_dict(cfg), "")


def check_resume_config(cfg: Any, run_dir: Path) -> None:
    """Raise a :class:`UserError` naming the keys where ``cfg`` differs from the run's config
    (``cfg``: an experiment config, or another config tree that
    :func:`~torchfluid.config.load_config` builds)."""
    saved_file = run_dir / "config.yaml"
    if not saved_file.is_file():
        raise UserError(f"cannot resume {run_dir}: it holds no config.yaml (not a run directory)")
    saved = flat_config(load_config(saved_file, root=type(cfg)))
    given = flat_config(cfg)
    diff = [k for k in given if given[k] != saved.get(k)]
    if diff:
        shown = ", ".join(f"{k} ({given[k]!r}, run: {saved.get(k)!r})" for k in diff[:5])
        more = f" and {len(diff) - 5} more" if len(diff) > 5 else ""
        raise UserError(
            f"cannot resume {run_dir}: the config differs from its config.yaml at {shown}{more}; "
            f"give the first run's CONFIG and --set, or {saved_file}"
        )


def _highest_missing(path: Path) -> Path | None:
    """The highest folder of ``path`` (itself included) that does not exist yet, or None."""
    missing = None
    for folder in [path, *path.parents]:
        if folder.exists():
            break
        missing = folder
    return missing


class RunDirectory:
    """A locked run directory (see the module doc). Open it with :meth:`create` or
    :meth:`resume`; close it (or use it as a context manager) to release the lock.

    Attributes:
        path: the directory.
        created: the folder this run created for it (``path`` or an ancestor), or None.
        found: the names ``path`` held before a run was created in it (an existing, empty or
            run-less folder), or None.
    """

    #: What runs write into their directory (glob patterns; atomic writes' temporary names start
    #: with a dot and the file's stem): in a folder that existed, a failed run removes these only.
    OUTPUTS = ("config.yaml", "metrics.json", "events.out.tfevents.*", "checkpoints", "meshes",
               "particles", "render_frames", "render.mp4", "heights.npz", "learned.pt",
               ".config.*", ".metrics.*", ".heights.*", ".learned.*", LOCK_FILE, RESERVE_FILE)

    def __init__(self, path: Path, created: Path | None,
                 found: frozenset[str] | None = None) -> None:
        self.path = path
        self.created = created
        self.found = found
        self._lock_fd: int | None = None

    @classmethod
    def create(
        cls, cfg: Any, out: str | Path | None, holds_run, resumable: bool = True
    ) -> RunDirectory:
        """A new run directory ``out`` (default :func:`default_run_dir`) with its config.yaml.

        ``holds_run(path)`` says whether a directory holds a run already: then this is an error
        (resume it where the command can, ``resumable``, or choose another).

        Raises:
            UserError: ``out`` is a file, holds a run, or is locked by another run.
            OSError: the directory cannot be created or written.
        """
        path = Path(out) if out is not None else default_run_dir(cfg.name)
        if path.exists() and not path.is_dir():
            raise UserError(f"output path {path} exists and is not a directory")
        created = _highest_missing(path)
        try:
            path.mkdir(parents=True, exist_ok=True)
            found = None if created is not None else frozenset(os.listdir(path))
        except OSError as exc:
            raise UserError(f"cannot create the run directory {path}: {exc.strerror}") from None
        run = cls(path, created, found)
        try:
            run._lock()
            if holds_run(path):
                cure = f"continue it with --resume {path} or choose" if resumable else "choose"
                raise UserError(f"{path} already holds a run; {cure} another --out")
            if found is not None and "config.yaml" in found:  # not to be overwritten
                raise UserError(f"{path} holds a config.yaml but no run (no metrics.json, no "
                                "checkpoints); choose another --out, or remove it")
            write_text(path / "config.yaml", dump_yaml(cfg))
        except BaseException:
            run.discard()
            raise
        return run

    @classmethod
    def resume(cls, cfg: Any, out: str | Path | None) -> RunDirectory:
        """The existing run directory ``out``, to continue with ``cfg`` (its config.yaml's).

        Raises:
            UserError: no such run directory, another config, or locked by another run.
        """
        if out is None:
            raise UserError("resume needs the run directory")
        path = Path(out)
        if not path.is_dir():
            what = "it is a file, not a run directory" if path.exists() else "no such directory"
            raise UserError(f"cannot resume {path}: {what}")
        run = cls(path, None)
        run._lock()
        try:
            check_resume_config(cfg, path)
        except BaseException:
            run.close()
            raise
        return run

    def _lock(self) -> None:
        fd = os.open(self.path / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 64).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise UserError(
                f"{self.path} is in use by another run (process {holder}); wait for it to end or "
                "choose another --out"
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._lock_fd = fd

    def hold_space(self, nbytes: int = RESERVE_BYTES) -> None:
        """Hold back ``nbytes`` of the run's disk (best effort: a disk already full holds none)."""
        try:
            with open(self.path / RESERVE_FILE, "wb") as f:
                f.truncate(0)
                f.write(b"\0" * nbytes)
        except OSError:
            (self.path / RESERVE_FILE).unlink(missing_ok=True)

    def release_space(self) -> None:
        """Give the held-back space to the run's last writes."""
        (self.path / RESERVE_FILE).unlink(missing_ok=True)

    def discard(self) -> None:
        """Remove what this run created (in a folder that existed, the run outputs it added,
        :attr:`OUTPUTS`; nothing when it resumed a run), and release the lock."""
        self.close()
        if self.created is not None:
            shutil.rmtree(self.created, ignore_errors=True)
            self.created = None
        elif self.found is not None:
            try:
                added = set(os.listdir(self.path)) - self.found
            except OSError:  # the folder went meanwhile: nothing to remove
                added = set()
            for name in added:
                if not any(fnmatch.fnmatchcase(name, pattern) for pattern in self.OUTPUTS):
                    continue  # not a run's: someone else's
                target = self.path / name
                if target.is_dir() and not target.is_symlink():
                    shutil.rmtree(target, ignore_errors=True)
                else:
                    target.unlink(missing_ok=True)
            self.found = None

    def close(self) -> None:
        """Release the held-back space and the lock (the lock file goes with it)."""
        if self._lock_fd is None:
            return
        self.release_space()
        try:
            (self.path / LOCK_FILE).unlink(missing_ok=True)
        except OSError:
            pass
        fcntl.flock(self._lock_fd, fcntl.LOCK_UN)
        os.close(self._lock_fd)
        self._lock_fd = None

    def __enter__(self) -> RunDirectory:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
