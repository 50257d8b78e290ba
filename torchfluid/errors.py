"""Errors a user can cause.

The CLI turns a :class:`UserError` into one line on stderr and exit code 2 (:func:`error_line`
writes it), as it does a file system error (``OSError``) and running out of memory; anything else
is a bug and keeps its traceback.
"""

import sys


class UserError(Exception):
    """Bad input from the user: a path, a video, a config key or value, a CLI argument."""


class ConfigError(UserError, ValueError):
    """A config key that does not exist, or a value of the wrong type or out of range."""


class UnknownConfigKey(ConfigError):
    """A config key that does not exist; ``key`` is its dotted name."""

    def __init__(self, message: str, key: str) -> None:
        super().__init__(message)
        self.key = key


class VideoError(UserError, ValueError):
    """A video file or image folder that cannot be read as frames."""


class SimulationDiverged(UserError, RuntimeError):
    """The SPH solver failed its divergence guard more often than allowed.

    A user error because the cure is in the config (smaller dt, larger stiffness, weaker guidance).
    """


def error_line(exc: BaseException) -> str:
    """One line saying what went wrong.

    >>> error_line(OSError(28, "No space left on device", "runs/x/metrics.json"))
    'runs/x/metrics.json: No space left on device'
    """
    if isinstance(exc, OSError) and exc.strerror:
        where = exc.filename if exc.filename is not None else ""
        return f"{where}: {exc.strerror}" if where else exc.strerror
    text = str(exc).strip().splitlines()
    first = text[0] if text else type(exc).__name__
    if isinstance(exc, MemoryError) or out_of_memory(exc):
        return (
            f"out of memory ({first}); use fewer particles (a larger fluid.spacing), smaller "
            "frames (video.resize) or fewer frames per chunk (video.chunk_size)"
        )
    return first


def out_of_memory(exc: BaseException) -> bool:
    """Whether ``exc`` is torch's out-of-memory error (torch is not imported for it), or its CPU
    allocator's, which is a plain ``RuntimeError``.

    >>> out_of_memory(RuntimeError("DefaultCPUAllocator: can't allocate memory: you tried ..."))
    True
    """
    if isinstance(exc, RuntimeError) and "DefaultCPUAllocator: can't allocate memory" in str(exc):
        return True
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(exc, torch.OutOfMemoryError)
