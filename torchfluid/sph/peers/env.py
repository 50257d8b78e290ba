"""The peers' own virtual environment, made on first use: ``bench peers`` never installs into
torchfluid's environment, and the peers are no dependency of torchfluid.

The environment lives under :func:`peers_dir` (``$TORCHFLUID_PEERS_DIR``, default
``~/.cache/torchfluid/peers``); each peer is pip-installed there at its pinned version the first
time it is asked for, and checked by importing it there. A peer that cannot be installed or
imported is reported by a one-line reason, never raised.
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

#: Each peer: the pip requirement, the module its script imports, the script (next to this file).
PEERS = {
    "warp": ("warp-lang==1.20.1", "warp", "warp_sph.py"),
    "splishsplash": ("pysplishsplash==2.19.0", "pysplishsplash", "splishsplash_sph.py"),
}
#: Seconds an install may take (the two wheels are about 150 MB).
INSTALL_TIMEOUT_S = 900
#: The pysplishsplash wheel bundles a libGLdispatch that the system's libGLX, which the wheel
#: also loads, cannot use (a segfault on import on Debian 12); preloading the system's own copy
#: avoids the clash. The simulator draws nothing: GL is only linked.
SYSTEM_GLDISPATCH = (
    "/lib/x86_64-linux-gnu/libGLdispatch.so.0",
    "/usr/lib/x86_64-linux-gnu/libGLdispatch.so.0",
    "/usr/lib64/libGLdispatch.so.0",
)


@dataclass(frozen=True)
class Peer:
    """A peer ready to run: its name, the venv's python, the script, the environment."""

    name: str
    python: Path
    script: Path
    env: dict[str, str] = field(repr=False)


def peers_dir() -> Path:
    """Where the peers' venv lives."""
    default = Path.home() / ".cache" / "torchfluid" / "peers"
    return Path(os.environ.get("TORCHFLUID_PEERS_DIR", default))


def peer_env(name: str) -> dict[str, str]:
    """The environment a peer's script runs in."""
    # torchfluid's own path settings are no business of the peers' interpreter
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    if name == "splishsplash":
        found = next((p for p in SYSTEM_GLDISPATCH if Path(p).exists()), None)
        if found:
            env["LD_PRELOAD"] = " ".join(filter(None, [found, env.get("LD_PRELOAD")]))
    return env


def _run(cmd: list, env: dict[str, str] | None = None, timeout: float = 120) -> str | None:
    """None if ``cmd`` succeeds, else its last line of output (or why it could not run)."""
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return str(exc).splitlines()[0]
    if done.returncode == 0:
        return None
    lines = [ln for ln in (done.stderr + done.stdout).splitlines() if ln.strip()]
    errors = [ln for ln in lines if "error" in ln.lower()]
    return (errors or lines or [f"exit code {done.returncode}"])[-1].strip()


def ensure_peer(name: str, root: Path | None = None) -> Peer | str:
    """The peer ``name`` of :data:`PEERS`, installed into the peers' venv if need be, or a
    one-line reason why it is unavailable."""
    requirement, module, script = PEERS[name]
    root = peers_dir() if root is None else root
    venv = root / "venv"
    python = venv / "bin" / "python"
    env = peer_env(name)
    if not python.exists():
        failed = _run([sys.executable, "-m", "venv", str(venv)])
        if failed:
            return f"{name}: could not create the peers' venv {venv}: {failed}"
    if _run([str(python), "-c", f"import {module}"], env=env) is not None:
        failed = _run([str(python), "-m", "pip", "install", "-q", requirement],
                      timeout=INSTALL_TIMEOUT_S)
        if failed:
            return f"{name}: pip install {requirement} into {venv} failed: {failed}"
        failed = _run([str(python), "-c", f"import {module}"], env=env)
        if failed:
            return f"{name}: {requirement} is installed in {venv} but does not import: {failed}"
    return Peer(name, python, Path(__file__).resolve().parent / script, env)
