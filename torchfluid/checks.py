"""Registries of the ``torchfluid validate`` and ``torchfluid bench`` commands.

A validation or benchmark is a function ``fn(quick: bool, device: torch.device) -> dict``. A
validation's dict holds ``"passed": bool``, each measured figure under a descriptive name and the
target it was checked against; ``quick=True`` is the small size the tests run. Modules register
their functions with the decorators below; :data:`CHECK_MODULES` lists the modules to import.
"""

from __future__ import annotations

import importlib
import os
import platform
from collections.abc import Callable
from typing import Any

import torch

CheckFn = Callable[[bool, torch.device], dict[str, Any]]

VALIDATIONS: dict[str, CheckFn] = {}
BENCHMARKS: dict[str, CheckFn] = {}

# Modules that register validations and benchmarks (imported on first use, keeping CLI start fast).
CHECK_MODULES = (
    "torchfluid.sph.validate",
    "torchfluid.sph.bench",
    "torchfluid.sph.peers.bench",
    "torchfluid.heightfield.bench",
    "torchfluid.render.bench",
    "torchfluid.bench",
    "torchfluid.stability",
)


def validation(name: str) -> Callable[[CheckFn], CheckFn]:
    """Register ``fn`` as ``torchfluid validate NAME``."""

    def register(fn: CheckFn) -> CheckFn:
        VALIDATIONS[name] = fn
        return fn

    return register


def benchmark(name: str) -> Callable[[CheckFn], CheckFn]:
    """Register ``fn`` as ``torchfluid bench NAME``."""

    def register(fn: CheckFn) -> CheckFn:
        BENCHMARKS[name] = fn
        return fn

    return register


def machine() -> str:
    """A one-line description of this machine's CPU (and GPU)."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    text = (
        f"{cpu}, {os.cpu_count()} cores visible, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads"
    )
    if torch.cuda.is_available():
        text += f", GPU {torch.cuda.get_device_name()}"
    return text


def load_all() -> None:
    """Import every module that registers checks (missing ones are skipped)."""
    for module in CHECK_MODULES:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name != module:
                raise
