"""Checkpoints of a run: ``checkpoints/checkpoint_NNNNN.pt``, the state after ``NNNNN`` frames.

A checkpoint holds tensors (on the CPU) and plain types only, so it loads with
``torch.load(path, weights_only=True)``: the format version, whether the run was complete, the
reconstruction's state (:meth:`torchfluid.pipeline.ReconstructionState.to_payload`), the
per-frame metrics rows so far, the RNG states and the config. Files are written atomically; the
newest ``output.keep_checkpoints`` are kept.
"""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchfluid.errors import UserError, error_line
from torchfluid.runtime import write_torch

#: Version of the checkpoint layout (checked on resume).
CHECKPOINT_FORMAT = 6


def rng_states() -> dict[str, Any]:
    """The torch, NumPy and Python RNG states as tensors and plain types."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    states = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "kind": str(kind), "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
            "has_gauss": int(has_gauss), "gauss": float(gauss),
        },
        "python": {"version": version, "internal": list(internal), "gauss_next": gauss_next},
    }
    if torch.cuda.is_available():
        states["cuda"] = torch.cuda.get_rng_state_all()
    return states


def restore_rng_states(states: dict[str, Any]) -> None:
    """Set the RNGs back to :func:`rng_states`'s result."""
    torch.set_rng_state(states["torch"])
    n = states["numpy"]
    keys = n["keys"].numpy().astype(np.uint32)
    np.random.set_state((n["kind"], keys, n["pos"], n["has_gauss"], n["gauss"]))
    p = states["python"]
    random.setstate((p["version"], tuple(p["internal"]), p["gauss_next"]))
    if "cuda" in states and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])


def checkpoint_path(run_dir: str | Path, frames_done: int) -> Path:
    """``checkpoints/checkpoint_NNNNN.pt``: the state after ``frames_done`` frames."""
    return Path(run_dir) / "checkpoints" / f"checkpoint_{frames_done:05d}.pt"


def checkpoints(run_dir: str | Path) -> list[Path]:
    """The run's checkpoints, oldest first."""
    folder = Path(run_dir) / "checkpoints"
    return sorted(folder.glob("checkpoint_*.pt")) if folder.is_dir() else []


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """A checkpoint's payload (tensors on the CPU).

    Raises:
        UserError: the file is not a readable checkpoint of this format.
    """
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except OSError as exc:
        raise UserError(f"cannot read checkpoint {path}: {error_line(exc)}") from exc
    except Exception as exc:  # a foreign or damaged file: tell the user which one
        raise UserError(f"cannot read checkpoint {path}: the file is damaged or not a torch.save "
                        f"file ({type(exc).__name__})") from exc
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise UserError(
            f"checkpoint {path} has format {found!r}, not {CHECKPOINT_FORMAT}: it was written by "
            "another torchfluid version"
        )
    return payload


def save_checkpoint(run_dir: str | Path, payload: dict[str, Any], keep: int) -> Path:
    """Write ``payload`` (with ``frames_done``) atomically; keep the newest ``keep`` checkpoints."""
    path = checkpoint_path(run_dir, payload["frames_done"])
    write_torch(path, {"format": CHECKPOINT_FORMAT, **payload})
    for old in checkpoints(run_dir)[:-keep]:
        old.unlink(missing_ok=True)
    return path
