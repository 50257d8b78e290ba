"""Optional ``torch.compile`` of hot functions, with a clean fallback to eager execution.

The compiled and eager paths run the same Python function; compilation only fuses its tensor ops.
If compilation (or the first compiled call) fails, for instance because no C++ compiler is
installed, a warning is issued once and the function runs eagerly from then on.

Inductor's kernels are cached in :func:`compile_cache_dir` (``TORCHINDUCTOR_CACHE_DIR`` when set,
else ``~/.cache/torchfluid/inductor``), which outlives the machine's temporary files, so that
only the first compiled run of a torch version pays for building them;
:func:`compile_cache_warm` says whether that has happened.
"""

from __future__ import annotations

import functools
import json
import os
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

_DISABLED = os.environ.get("TORCHFLUID_NO_COMPILE", "") not in ("", "0")


#: The file in the compile cache that records the torch version whose kernels it holds.
_WARM_MARKER = "torchfluid-warm.json"


def compile_available() -> bool:
    """Whether ``torch.compile`` may be tried (False when ``TORCHFLUID_NO_COMPILE=1``)."""
    return not _DISABLED and hasattr(torch, "compile")


def compile_cache_dir() -> Path:
    """Where inductor caches compiled kernels: ``TORCHINDUCTOR_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/torchfluid/inductor`` (``~/.cache`` without ``XDG_CACHE_HOME``)."""
    if os.environ.get("TORCHINDUCTOR_CACHE_DIR"):
        return Path(os.environ["TORCHINDUCTOR_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "torchfluid" / "inductor"


def compile_cache_warm() -> bool:
    """Whether :func:`compile_cache_dir` holds kernels that this torch version compiled."""
    try:
        marker = json.loads((compile_cache_dir() / _WARM_MARKER).read_text())
    except (OSError, ValueError):
        return False
    return marker.get("torch") == torch.__version__


def _mark_warm() -> None:
    try:
        (compile_cache_dir() / _WARM_MARKER).write_text(json.dumps({"torch": torch.__version__}))
    except OSError:  # a read-only cache only costs the next run its warm estimate
        pass


class CompileUnavailable(RuntimeError):
    """A function compiled with ``eager_fallback=False`` could not be compiled (or run compiled)."""


class _Compiled:
    """A function that runs compiled when it can and eagerly (or not at all) when it cannot."""

    def __init__(self, fn: Callable[..., Any], eager_fallback: bool = True) -> None:
        self.fn = fn
        self.eager_fallback = eager_fallback
        self.compiled: Callable[..., Any] | None = None
        self.failed = False
        functools.update_wrapper(self, fn)

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        if self.failed:
            if not self.eager_fallback:
                raise CompileUnavailable(f"{self.fn.__name__} could not be compiled")
            return self.fn(*args, **kwargs)
        first = self.compiled is None
        if first:
            cache = compile_cache_dir()
            try:
                cache.mkdir(parents=True, exist_ok=True)
                os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", str(cache))
            except OSError:  # inductor keeps its own temporary cache
                pass
            # Indices fed to these functions are built in range by construction (neighbor lists).
            self.compiled = torch.compile(
                self.fn, dynamic=True, options={"assert_indirect_indexing": False}
            )
        try:
            result = self.compiled(*args, **kwargs)
            if first:
                _mark_warm()
            return result
        except Exception as exc:  # noqa: BLE001 - any backend failure falls back
            self.failed = True
            fallback = "running it eagerly" if self.eager_fallback else "using the eager path"
            warnings.warn(
                f"torch.compile of {self.fn.__name__} failed ({type(exc).__name__}: "
                f"{str(exc).splitlines()[0] if str(exc) else ''}); {fallback}",
                RuntimeWarning,
                stacklevel=2,
            )
            if not self.eager_fallback:
                raise CompileUnavailable(f"{self.fn.__name__} could not be compiled") from exc
            return self.fn(*args, **kwargs)


_CACHE: dict[tuple[Callable[..., Any], bool], _Compiled] = {}


def maybe_compile(
    fn: Callable[..., Any], enabled: bool, eager_fallback: bool = True
) -> Callable[..., Any]:
    """``fn`` itself, or its compiled twin (shared per function) when ``enabled``.

    With ``eager_fallback=False`` a failed compilation raises :class:`CompileUnavailable` (then and
    at every later call) instead of running ``fn`` eagerly: for functions written for the compiler
    that an eager run would make slow or memory-hungry, whose callers have another eager path.

    Example:
        >>> import torch
        >>> f = maybe_compile(torch.sin, enabled=False)
        >>> f is torch.sin
        True
    """
    if not enabled or not compile_available():
        return fn
    key = (fn, eager_fallback)
    if key not in _CACHE:
        _CACHE[key] = _Compiled(fn, eager_fallback)
    return _CACHE[key]
