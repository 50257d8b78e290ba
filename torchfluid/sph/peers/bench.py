"""``torchfluid bench peers``: torchfluid's 3D dam break against the same scene in NVIDIA Warp's
CPU SPH example and in SPlisHSPlasH's WCSPH, on this machine, in one run.

Scene (:mod:`.scene`): torchfluid's ``dam_break_solver`` at 1.6k, 16k and 64k fluid particles
(spacing 1 cm, support radius 2 cm, the column against the x = 0 wall of a tank three columns
long). Each code sets it up and takes the same warm-up steps (the first
:data:`~torchfluid.sph.bench.DAM_BREAK_WARMUP_S` seconds of the collapse), untimed; then every
round times :data:`STEPS` steps of each size in each code, in turn (torchfluid, Warp,
SPlisHSPlasH, then the next size, then the next round), so that the load of a shared machine
falls on all of them alike. The figure per code and size is the
median over the rounds of particles x steps / wall time.

torchfluid runs in this process with its default settings (eager, ``threads: auto``, adaptive
dt); the peers run in their own venv (:mod:`.env`, installed on first use), each size a
subprocess (:mod:`.warp_sph`, :mod:`.splishsplash_sph`) speaking :mod:`.worker`'s protocol,
with the scene's time step fixed (torchfluid's first adaptive step). A peer that cannot be
installed or run is named in one line and left out; the other rows are still reported.
"""

from __future__ import annotations

import json
import logging
import math
import os
import queue
import statistics
import subprocess
import threading
import time
from typing import Any

import torch

from torchfluid.checks import benchmark
from torchfluid.runtime import available_cores, busy_cores, choose_threads, cpu_threads
from torchfluid.sph.bench import DAM_BREAK_WARMUP_S, dam_break_solver
from torchfluid.sph.peers.env import PEERS, Peer, ensure_peer
from torchfluid.sph.peers.scene import PeerScene, peer_scene
from torchfluid.sph.peers.worker import MARKER

log = logging.getLogger(__name__)

#: Fluid shapes by label (the 1.6k one is the Quickstart's size, where a step's fixed cost
#: decides).
SHAPES = {"1.6k": (16, 10, 10), "16k": (32, 32, 16), "64k": (64, 32, 32)}
#: Timed steps per round, by label: a second or more of each code's time, and several of
#: torchfluid's Verlet-list rebuilds per size over the rounds.
STEPS = {"1.6k": 40, "16k": 15, "64k": 8}
ROUNDS = 7
#: The issue's goal: torchfluid at least this many times the throughput of each peer.
GOAL_RATIO = 3.0
#: Seconds a peer may take to set up and warm up, and to answer one round.
START_TIMEOUT_S, ROUND_TIMEOUT_S = 900, 300


class PeerError(RuntimeError):
    """A peer's process failed; the message is one line."""


class PeerProcess:
    """One peer's script on one scene, in its own process, set up and warmed up on start."""

    def __init__(self, peer: Peer, scene: PeerScene) -> None:
        self.name = peer.name
        self.max_speed: float | None = None
        self._lines: queue.Queue[str | None] = queue.Queue()
        self._tail: list[str] = []
        self._proc = subprocess.Popen(
            [str(peer.python), str(peer.script), json.dumps(scene.as_dict())],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True, env=peer.env,
        )
        # a reader thread: the peer prints lines of its own between the protocol's
        threading.Thread(target=self._read, daemon=True).start()
        self.info = self._answer(START_TIMEOUT_S)

    def _read(self) -> None:
        for line in self._proc.stdout:
            self._lines.put(line)
        self._lines.put(None)

    def _answer(self, timeout: float) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while True:
            try:
                line = self._lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                self.close()
                raise PeerError(f"{self.name}: no answer within {timeout:.0f} s") from None
            if line is None:
                last = self._tail[-1] if self._tail else "no output"
                raise PeerError(f"{self.name}: exited ({self._proc.wait()}): {last}")
            if line.startswith(MARKER):
                return json.loads(line[len(MARKER):])
            if line.strip():
                self._tail = [*self._tail[-20:], line.strip()]

    def seconds(self, steps: int) -> float:
        """Wall seconds of ``steps`` steps (and :attr:`max_speed` after them)."""
        try:
            self._proc.stdin.write(f"steps {steps}\n")
            self._proc.stdin.flush()
        except OSError as exc:
            raise PeerError(f"{self.name}: {exc}") from None
        got = self._answer(ROUND_TIMEOUT_S)
        self.max_speed = got["max_speed"]
        return got["seconds"]

    def close(self) -> None:
        if self._proc.poll() is None:
            try:
                self._proc.stdin.write("quit\n")
                self._proc.stdin.flush()
                self._proc.wait(timeout=30)
            except (OSError, subprocess.TimeoutExpired):
                self._proc.kill()
                self._proc.wait()


class TorchfluidRun:
    """torchfluid's dam break with a run's defaults: eager, ``threads: auto`` (chosen once at
    the start, as a run does), adaptive dt."""

    name = "torchfluid"

    def __init__(self, scene: PeerScene) -> None:
        self.solver, self.state = dam_break_solver(scene.shape, torch.device("cpu"), compile=False)
        env = os.environ.get("OMP_NUM_THREADS")
        busy = None if env else busy_cores()
        self.choice = choose_threads(self.state.n, available_cores(), busy, "auto", env)
        self.cache = None
        self.rebuilds = 0
        self.max_speed: float | None = None
        self._steps(scene.warmup_steps)
        self.rebuilds = 0
        self.info = {"particles": self.state.n, "boundary_particles": self.solver.n_boundary,
                     "threads": self.choice.threads, "threads_reason": self.choice.reason}

    def _steps(self, n: int) -> None:
        with cpu_threads(self.choice.threads):
            for _ in range(n):
                self.state, self.cache, stats = self.solver.step(self.state, self.cache)
                self.rebuilds += int(stats.rebuilt)

    def seconds(self, steps: int) -> float:
        start = time.perf_counter()
        self._steps(steps)
        seconds = time.perf_counter() - start
        self.max_speed = float(self.state.velocities.norm(dim=1).max())
        return seconds

    def close(self) -> None:
        pass


def ratio_rows(rows: list[dict[str, Any]], peers: list[str]) -> list[dict[str, Any]]:
    """torchfluid's throughput over each peer's, per size, and whether it meets
    :data:`GOAL_RATIO` (None where a figure is missing)."""
    out = []
    for label in dict.fromkeys(r["size"] for r in rows):
        by_code = {r["code"]: r["particle_steps_per_s"] for r in rows if r["size"] == label}
        ratios = {}
        for peer in peers:
            mine, theirs = by_code.get("torchfluid"), by_code.get(peer)
            ratios[f"torchfluid_over_{peer}"] = mine / theirs if mine and theirs else None
        known = [v for v in ratios.values() if v is not None]
        met = all(v >= GOAL_RATIO for v in known) if len(known) == len(peers) else None
        out.append({"size": label, **ratios, "goal": GOAL_RATIO, "met": met})
    return out


def _load() -> float | None:
    return os.getloadavg()[0] if hasattr(os, "getloadavg") else None


@benchmark("peers")
def bench_peers(quick: bool, device: torch.device) -> dict[str, Any]:
    """Particle-steps/s of the 3D dam break in torchfluid, Warp and SPlisHSPlasH (module doc)."""
    start = time.perf_counter()
    if device.type != "cpu":
        log.warning("bench peers compares CPU codes: running torchfluid on the CPU")
    shapes = {"512": (8, 8, 8)} if quick else SHAPES
    steps = {"512": 2} if quick else STEPS
    rounds = 1 if quick else ROUNDS
    load_before, busy_before = _load(), busy_cores(0.5)
    unavailable: dict[str, str] = {}
    peers = {}
    for name in PEERS:
        got = ensure_peer(name)
        if isinstance(got, str):
            log.warning("peer unavailable: %s", got)
            unavailable[name] = got
        else:
            peers[name] = got
    scenes = {}
    runs: dict[tuple[str, str], Any] = {}
    try:
        # set-up and warm-up, one code at a time: nothing is timed while another one works
        for label, shape in shapes.items():
            scene = peer_scene(shape, 2)
            if not quick:
                scene = peer_scene(shape, math.ceil(DAM_BREAK_WARMUP_S / scene.dt))
            scenes[label] = scene
            runs[label, "torchfluid"] = TorchfluidRun(scene)
            for name, peer in list(peers.items()):
                try:
                    runs[label, name] = PeerProcess(peer, scene)
                except (PeerError, OSError) as exc:
                    log.warning("peer unavailable: %s", exc)
                    unavailable[name] = str(exc)
                    del peers[name]
        codes = ["torchfluid", *peers]
        seconds: dict[tuple[str, str], list[float]] = {key: [] for key in runs}
        for _ in range(rounds):
            for label in shapes:
                for code in codes:
                    if (label, code) not in runs or code in unavailable:
                        continue
                    try:
                        seconds[label, code].append(runs[label, code].seconds(steps[label]))
                    except PeerError as exc:
                        log.warning("peer failed: %s", exc)
                        unavailable[code] = str(exc)
    finally:
        for run in runs.values():
            run.close()
    rows = []
    for (label, code), times in seconds.items():
        if code in unavailable or not times:
            continue
        run = runs[label, code]
        n = run.info["particles"]  # each code's own count of the scene's particles
        rows.append({
            "size": label, "code": code, "particles": n,
            "boundary_particles": run.info["boundary_particles"],
            "threads": run.info["threads"],
            "particle_steps_per_s": statistics.median(n * steps[label] / t for t in times),
            "particle_steps_per_s_all": [n * steps[label] / t for t in times],
            "max_speed_m_s": run.max_speed,
            **({"rebuilds_during_timing": run.rebuilds, "threads_reason": run.info[
                "threads_reason"]} if code == "torchfluid" else {}),
        })
    return {
        "rows": rows,
        "ratios": ratio_rows(rows, list(PEERS)),
        "unavailable": unavailable,
        "scenes": {label: s.as_dict() for label, s in scenes.items()},
        "rounds": rounds,
        "steps_per_round": {label: steps[label] for label in shapes},
        "peers": {name: PEERS[name][0] for name in PEERS},
        "machine": {
            "cpu_count": os.cpu_count(),
            "torch": torch.__version__,
            "load_average_1min_before": load_before,
            "load_average_1min_after": _load(),
            "busy_cores_before": busy_before,
            "busy_cores_after": busy_cores(0.5),
        },
        "seconds": time.perf_counter() - start,
    }
