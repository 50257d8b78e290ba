"""Throughput benchmark of the SPH engine: ``torchfluid bench sph [--quick] [--json FILE]``.

Two 3D scenes (spacing 1 cm, ``smoothing_ratio`` 2: about 30 neighbors within h, 57 in the
Verlet list with the default skin), float32: ``resting``, a block of fluid at rest in a tank of
the same footprint (16k, 64k, 256k particles), and ``dam_break``, a moving fluid: the column of
:func:`dam_break_solver` timed from :data:`DAM_BREAK_WARMUP_S` into its collapse, where its
Verlet lists are rebuilt as it flows (1.6k, 16k, 64k particles; 1.6k is the Quickstart's size,
where a step's fixed cost decides). For each scene, size and execution mode (``compiled`` =
``sph.compile``, ``eager``) it measures:

* ``particle_steps_per_s``: fluid particles x steps / wall time over the timed steps (adaptive dt,
  neighbor rebuilds included as they happen), after warm-up steps (compilation, first build);
* ``step_ms_median``: median wall time of one step, and ``particle_steps_per_s_median_step``, the
  throughput it stands for (robust to the odd slow step of a shared machine);
* ``rebuild_ms``: median time to build the fluid + boundary Verlet list from scratch, and
  ``rebuilds_during_timing``, the rebuilds the timed steps made (none for the resting block);
* the scaling exponent ``b`` of ``step time ~ N^b`` across the sizes (1 = linear);
* in the same run, an O(N^2) brute-force neighbor search driving the same solver at small N, and
  the ratio of the cell-list throughput to it.

The machine is shared and noisy: every figure is a median over repeats, and ratios are taken
between figures of the same run.
"""

from __future__ import annotations

import math
import os
import platform
import statistics
import time
from typing import Any

import torch
from torch import Tensor

from torchfluid.checks import benchmark
from torchfluid.config import SPHConfig
from torchfluid.runtime import available_cores, busy_cores, choose_threads, cpu_threads
from torchfluid.sph._compile import compile_available
from torchfluid.sph.neighbors import (
    NeighborList,
    brute_force_pairs,
    neighbor_list_from_pairs,
)
from torchfluid.sph.solver import StepCache, WCSPHSolver

SPACING = 0.01


class BruteForceSolver(WCSPHSolver):
    """The same solver with an O(N^2) neighbor search at every new position (the reference)."""

    def neighbor_list(
        self, positions: Tensor, cache: StepCache | None = None, step_length: float | None = None
    ) -> NeighborList:
        if cache is not None and cache.positions is positions:
            return cache.neighbors
        sources = torch.cat([positions, self.boundary_positions])
        i, j = brute_force_pairs(positions, sources, self.h, box=self.box)
        return neighbor_list_from_pairs(
            i, j, positions, self.h, static_sources=self.boundary_positions, box=self.box
        )


def _block_in_tank(
    shape: tuple[int, int, int], tank: tuple[float, float, float], device: torch.device,
    compile: bool, cls: type, settings: dict[str, Any],
) -> tuple[WCSPHSolver, Any]:
    """A block of ``shape`` particles at rest at :data:`SPACING` in the tank's corner at the
    origin (walled, ``tank`` metres), the solver of class ``cls`` with ``SPHConfig`` fields
    ``settings``, and its initial state."""
    extent = [n * SPACING for n in shape]
    cfg = SPHConfig(compile=compile, periodic=False, **settings)
    solver = cls((0.0, 0.0, 0.0), tank, SPACING, cfg, device=device, fluid_height=extent[2])
    state = solver.initial_state(solver.lattice((0.0, 0.0, 0.0), extent))
    return solver, state


def block_solver(
    shape: tuple[int, int, int], device: torch.device, compile: bool, cls: type = WCSPHSolver,
    **settings: Any,
) -> tuple[WCSPHSolver, Any]:
    """The benchmark's block: ``shape`` particles (x, y, z) at rest at :data:`SPACING` in a tank
    of the same footprint with two spacings of headroom; returns the solver (of class ``cls``,
    with ``SPHConfig`` fields ``settings``) and the initial state."""
    x, y, z = (n * SPACING for n in shape)
    return _block_in_tank(shape, (x, y, z + 2 * SPACING), device, compile, cls, settings)


def dam_break_solver(
    shape: tuple[int, int, int], device: torch.device, compile: bool, cls: type = WCSPHSolver,
    **settings: Any,
) -> tuple[WCSPHSolver, Any]:
    """A moving fluid of ``shape`` particles: a 3D dam break, the block at rest against the
    tank's x = 0 wall in a tank three blocks long (x) and twice as high; the block collapses
    from the first step (neighbour lists are rebuilt as it flows). ``settings`` are
    ``SPHConfig`` fields."""
    x, y, z = (n * SPACING for n in shape)
    return _block_in_tank(shape, (3 * x, y, 2 * z), device, compile, cls, settings)


#: The scenes of ``bench sph`` and ``bench threads``: a block at rest, and a dam break.
SCENES = {"resting": block_solver, "dam_break": dam_break_solver}
#: Simulated seconds a dam break of ``bench sph`` and ``bench peers`` runs before it is timed:
#: the column is collapsing and its neighbour lists are rebuilt as it flows.
DAM_BREAK_WARMUP_S = 0.03


def collapsing_dam_break(
    shape: tuple[int, int, int], device: torch.device, seconds: float = DAM_BREAK_WARMUP_S
) -> Any:
    """The state of the dam break of ``shape`` after ``seconds`` of its collapse (eager solver,
    adaptive dt, the thread count a run would choose): the moving fluid that the timed steps
    start from."""
    solver, state = dam_break_solver(shape, device, compile=False)
    threads = choose_threads(state.n, available_cores(), busy_cores()).threads
    cache = None
    with cpu_threads(threads):
        while state.time < seconds:
            state, cache, _ = solver.step(state, cache)
    return state


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _run(solver: WCSPHSolver, state: Any, warmup: int, steps: int, device: torch.device) -> dict:
    cache = None
    for _ in range(warmup):
        state, cache, _ = solver.step(state, cache)
    _sync(device)
    times, rebuilds = [], 0
    start = time.perf_counter()
    for _ in range(steps):
        t0 = time.perf_counter()
        state, cache, stats = solver.step(state, cache)
        _sync(device)
        times.append(time.perf_counter() - t0)
        rebuilds += int(stats.rebuilt)
    total = time.perf_counter() - start
    return {
        "particles": state.n,
        "boundary_particles": solver.n_boundary,
        "steps": steps,
        "particle_steps_per_s": state.n * steps / total,
        "step_ms_median": 1e3 * statistics.median(times),
        "particle_steps_per_s_median_step": state.n / statistics.median(times),
        "step_ms_min": 1e3 * min(times),
        "rebuilds_during_timing": rebuilds,
        "mean_neighbors_within_h": stats.mean_neighbors,
        "verlet_list_width": cache.neighbors.max_count if cache is not None else None,
        "state": state,
    }


def _rebuild_ms(
    solver: WCSPHSolver, positions: Tensor, repeats: int, device: torch.device
) -> float:
    times = []
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        solver.build_neighbors(positions)
        _sync(device)
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def _exponent(rows: list[dict[str, Any]]) -> float | None:
    if len(rows) < 2:
        return None
    xs = [math.log(r["particles"]) for r in rows]
    ys = [math.log(r["step_ms_median"]) for r in rows]
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    den = sum((x - mx) ** 2 for x in xs)
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / den


def _steps_ms(solver: WCSPHSolver, state: Any, cache: Any, steps: int) -> float:
    """Mean wall ms of ``steps`` steps from ``state`` and ``cache`` (both left unchanged)."""
    t0 = time.perf_counter()
    for _ in range(steps):
        state, cache, _ = solver.step(state, cache)
    return 1e3 * (time.perf_counter() - t0) / steps


#: A second thread pays where it makes the step this many times faster.
PAYS_SPEEDUP = 1.1


def pays_from(rows: list[dict[str, Any]]) -> int | None:
    """The smallest ``particles`` of ``rows`` from which every larger size has a ``speedup`` of
    :data:`PAYS_SPEEDUP` or more (None: the largest does not)."""
    sized = sorted(rows, key=lambda r: r["particles"])
    for k, r in enumerate(sized):
        if all(x["speedup"] >= PAYS_SPEEDUP for x in sized[k:]):
            return r["particles"]
    return None


@benchmark("threads")
def bench_threads(quick: bool, device: torch.device) -> dict[str, Any]:
    """Where a second CPU thread starts to pay: step time at 1 and 2 threads by fluid size, for
    the resting block and the dam break (eager, the default path).

    Each size runs ``rounds`` interleaved measurements (1 then 2 threads, then 2 then 1, ...),
    each of ``steps`` steps from the same warmed-up state and cache; the figure per thread count
    is the median, and ``speedup`` = 1-thread time / 2-thread time of the same run. The load
    (other jobs) is measured before and after: the crossover holds for a quiet machine only.
    """
    start = time.perf_counter()
    shapes = [(6, 6, 6), (8, 8, 8)] if quick else [
        (12, 12, 12), (16, 16, 16), (24, 24, 16), (32, 32, 16), (40, 40, 20), (64, 32, 32)
    ]
    rounds, steps = (2, 1) if quick else (5, 4)
    threads_default = torch.get_num_threads()
    busy_before = busy_cores(0.5)
    load_before = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    rows = []
    try:
        for scene, make in SCENES.items():
            for shape in shapes:
                solver, state = make(shape, device, compile=False)
                torch.set_num_threads(1)
                cache = None
                for _ in range(3):
                    state, cache, _ = solver.step(state, cache)
                times: dict[int, list[float]] = {1: [], 2: []}
                for r in range(rounds):
                    for t in ((1, 2) if r % 2 == 0 else (2, 1)):
                        torch.set_num_threads(t)
                        times[t].append(_steps_ms(solver, state, cache, steps))
                one, two = statistics.median(times[1]), statistics.median(times[2])
                rows.append({
                    "scene": scene, "particles": state.n, "step_ms_1_thread": one,
                    "step_ms_2_threads": two, "speedup": one / two,
                    "step_ms_1_thread_all": times[1], "step_ms_2_threads_all": times[2],
                })
    finally:
        torch.set_num_threads(threads_default)
    return {
        "rows": rows,
        "two_threads_pay_from_particles": {
            scene: pays_from([r for r in rows if r["scene"] == scene]) for scene in SCENES
        },
        "criterion": f"smallest size from which every larger size runs >= "
        f"{PAYS_SPEEDUP - 1:.0%} faster at 2 threads",
        "mode": "eager",
        "rounds": rounds,
        "steps_per_measurement": steps,
        "machine": {
            "cpu_count": os.cpu_count(),
            "torch": torch.__version__,
            "busy_cores_before": busy_before,
            "busy_cores_after": busy_cores(0.5),
            "load_average_1min_before": load_before,
            "load_average_1min_after": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        },
        "seconds": time.perf_counter() - start,
    }


#: ``bench sph``'s fluid shapes per scene (full size): the resting block at 16k, 64k and 256k;
#: the dam break at 1.6k (the Quickstart's size, where a step's fixed cost decides), 16k, 64k.
SPH_SHAPES = {
    "resting": [(32, 32, 16), (64, 32, 32), (64, 64, 64)],
    "dam_break": [(16, 10, 10), (32, 32, 16), (64, 32, 32)],
}
#: The same at ``--quick``.
SPH_SHAPES_QUICK = {"resting": [(8, 8, 8), (16, 16, 8)], "dam_break": [(8, 8, 8)]}


@benchmark("sph")
def bench_sph(quick: bool, device: torch.device) -> dict[str, Any]:
    """Steady-state throughput, rebuild time, scaling and a brute-force ratio (see module doc)."""
    start = time.perf_counter()
    shapes = SPH_SHAPES_QUICK if quick else SPH_SHAPES
    modes = ["eager"] if quick or not compile_available() else ["compiled", "eager"]
    warmup, steps = (2, 4) if quick else (4, 20)
    threads_default = torch.get_num_threads()
    thread_counts = [1] if quick or device.type != "cpu" else sorted({1, threads_default})
    load_before = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    results: list[dict[str, Any]] = []
    # every mode times the dam break from the same collapsing state (one eager warm-up)
    moving = {
        shape: collapsing_dam_break(shape, device, 0.002 if quick else DAM_BREAK_WARMUP_S)
        for shape in shapes["dam_break"]
    }
    try:
        for mode in modes:
            # eager is the fallback path: measured single-threaded only
            for threads in thread_counts if mode == modes[0] else [1]:
                if device.type == "cpu":
                    torch.set_num_threads(threads)
                for scene, make in SCENES.items():
                    for shape in shapes[scene]:
                        n = math.prod(shape)
                        n_steps = steps if n <= 70_000 or mode == "compiled" else max(4, steps // 3)
                        solver, state = make(shape, device, compile=mode == "compiled")
                        if scene == "dam_break":
                            state = moving[shape]
                        row = _run(solver, state, warmup, n_steps, device)
                        final = row.pop("state")
                        row["rebuild_ms"] = _rebuild_ms(solver, final.positions, 3, device)
                        row["scene"] = scene
                        row["mode"] = mode
                        row["threads"] = torch.get_num_threads()
                        results.append(row)
        if device.type == "cpu":
            torch.set_num_threads(1)
        # brute-force reference at small N, same run
        bf_shape = (6, 6, 6) if quick else (16, 16, 16)
        bf_steps = 2 if quick else 4
        solver, state = block_solver(bf_shape, device, compile=False, cls=BruteForceSolver)
        brute = _run(solver, state, 1, bf_steps, device)
        brute.pop("state")
        solver, state = block_solver(bf_shape, device, compile=False)
        cell = _run(solver, state, 1, bf_steps, device)
        cell.pop("state")
    finally:
        torch.set_num_threads(threads_default)
    main_mode = modes[0]
    main_threads = max(thread_counts)
    main_mode = modes[0]
    main_threads = max(thread_counts)
    main = [r for r in results if r["mode"] == main_mode and r["threads"] == main_threads]
    one = [r for r in results if r["mode"] == main_mode and r["threads"] == 1]

    def at_64k(scene: str) -> dict[str, Any] | None:
        rows = [r for r in main if r["scene"] == scene and 60_000 <= r["particles"] <= 70_000]
        return rows[0] if rows else None

    def table(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
        return [
            {
                "scene": r["scene"],
                "particles": r["particles"],
                "particle_steps_per_s": r["particle_steps_per_s"],
                "particle_steps_per_s_median_step": r["particle_steps_per_s_median_step"],
                "rebuilds_during_timing": r["rebuilds_during_timing"],
                "mode": r["mode"],
                "threads": r["threads"],
            }
            for r in rows
        ]

    exponents = {}
    for scene in SCENES:
        for m in modes:
            for t in thread_counts:
                rows = [r for r in results
                        if r["scene"] == scene and r["mode"] == m and r["threads"] == t]
                if rows:
                    exponents[f"{scene}_{m}_{t}_threads"] = _exponent(rows)
    resting, dam_64k = at_64k("resting"), at_64k("dam_break")
    return {
        "particle_steps_per_s": table(main),
        "mode": main_mode,
        "threads": main_threads,
        "particle_steps_per_s_1_thread": table(one),
        "scaling_exponent": _exponent([r for r in main if r["scene"] == "resting"]),
        "scaling_exponents": exponents,
        "rebuild_ms_64k": resting["rebuild_ms"] if resting else None,
        "particle_steps_per_s_64k": resting["particle_steps_per_s"] if resting else None,
        "particle_steps_per_s_64k_median_step": (
            resting["particle_steps_per_s_median_step"] if resting else None
        ),
        "dam_break_64k": None if dam_64k is None else {
            k: dam_64k[k] for k in ("particle_steps_per_s", "particle_steps_per_s_median_step",
                                    "rebuild_ms", "rebuilds_during_timing", "steps")
        },
        "dam_break_warmup_s": 0.002 if quick else DAM_BREAK_WARMUP_S,
        "goal_particle_steps_per_s_64k": 1.5e6,
        "goal_rebuild_ms_64k": 50.0,
        "brute_force": {
            "particles": brute["particles"],
            "brute_force_particle_steps_per_s": brute["particle_steps_per_s"],
            "cell_list_particle_steps_per_s": cell["particle_steps_per_s"],
            "cell_list_over_brute_force": cell["particle_steps_per_s"]
            / brute["particle_steps_per_s"],
            "mode": "eager",
            "threads": 1 if device.type == "cpu" else None,
        },
        "results": results,
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(),
            "torch": torch.__version__,
            "threads_default": threads_default,
            "device": str(device),
            "load_average_1min_before": load_before,
            "load_average_1min_after": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        },
        "seconds": time.perf_counter() - start,
    }
