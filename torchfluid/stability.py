"""Stability maps: where WCSPH and the guidance forces fail (``torchfluid bench stability``).

Two maps, each cell one run classified by the solver's divergence guard
(:meth:`~torchfluid.sph.solver.WCSPHSolver.step`):

* **stable** - no guard rollback;
* **recovered** - the guard rolled back (and halved dt) at least once, but the run finished;
* **failed** - :class:`~torchfluid.errors.SimulationDiverged` (``sph.max_failures`` halvings in
  one step were not enough).

Map (a), WCSPH alone: a 2D dam break (a 0.1 m x 0.2 m column in a 0.4 m x 0.3 m tank, spacing
5 mm, 800 particles, 0.3 s simulated: collapse, surge and impact on the far wall) at a fixed
step dt against the speed of sound c, i.e. the stiffness ``B = rho_0 c^2 / gamma``. Too large a
dt for the stiffness breaks the acoustic (CFL) condition; too small a c lets the impact compress
the fluid past the guard's density error.

Map (b), guided SPH: the tiny periodic block of the pipeline tests (0.2 m patch, 16 x 16 px,
spacing 0.025 m, 0.1 m deep, 256 particles), settled once, then guided by a standing wave of
12 mm amplitude and 0.4 s period for 10 frames at 25 fps, at a guided step ``guidance.dt``
against a common multiplier k of both guidance weights (``w_a = 0.5 k``, ``w_m = 0.015 k``, in
the paper's units of 1/h; k = 1 is the paper's setting). A cell also reports how well the
surface tracked its targets (RMSE over the second half of the frames), since a run the guard
rescued may still have thrown the fluid about.

Quick mode (the tests) runs a 2 x 2 corner of each map at a coarser size in a few seconds and
draws no chart; the full run writes ``docs/stability_map.png`` (under the current directory).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from torchfluid.checks import benchmark
from torchfluid.config import SPHConfig, load_config
from torchfluid.errors import SimulationDiverged
from torchfluid.runtime import atomic_path
from torchfluid.sph.solver import WCSPHSolver

STABLE, RECOVERED, FAILED = "stable", "recovered", "failed"
CLASSES = (STABLE, RECOVERED, FAILED)
CLASS_COLORS = {STABLE: "#4caf50", RECOVERED: "#ffb300", FAILED: "#d32f2f"}

#: Where the full run draws both maps.
CHART_PATH = Path("docs/stability_map.png")


def classify(rollbacks: int, diverged: bool) -> str:
    """The class of a run from its guard rollbacks and whether it diverged.

    >>> classify(0, False), classify(3, False), classify(3, True)
    ('stable', 'recovered', 'failed')
    """
    if diverged:
        return FAILED
    return RECOVERED if rollbacks > 0 else STABLE


@dataclass(frozen=True)
class CellResult:
    """One cell of a map.

    Attributes:
        outcome: stable | recovered | failed.
        rollbacks: guard rollbacks over the run (up to the failure).
        steps: solver steps taken.
        time_reached: simulated time reached, s (of the run's duration).
        seconds: wall time of the run.
        tracking_rmse: guided map only: surface-to-target RMSE, m (None when failed).
        max_speed: largest particle speed at the end (or at the last accepted step), m/s.
        message: the divergence message, or "".
        frames: guided map only: video frames completed.
        clock_lag: guided map only: how far the simulated clock fell behind the video's, s
            (a check: a guided frame keeps stepping until its interval is covered, so 0).
    """

    outcome: str
    rollbacks: int
    steps: int
    time_reached: float
    seconds: float
    tracking_rmse: float | None = None
    max_speed: float | None = None
    message: str = ""
    frames: int | None = None
    clock_lag: float | None = None


# --------------------------------------------------------------------------- (a) WCSPH


@dataclass(frozen=True)
class DamBreak:
    """The 2D dam break of map (a); lengths in metres, times in seconds."""

    tank: tuple[float, float] = (0.4, 0.3)
    column: tuple[float, float] = (0.1, 0.2)
    spacing: float = 0.005
    duration: float = 0.3

    def particles(self) -> int:
        return round(self.column[0] / self.spacing) * round(self.column[1] / self.spacing)


def dam_break_run(
    setup: DamBreak, sound_speed: float, dt: float, device: torch.device
) -> CellResult:
    """Simulate ``setup`` at a fixed step ``dt`` (the last one shortened) and speed of sound."""
    cfg = SPHConfig(sound_speed=float(sound_speed), periodic=False)
    solver = WCSPHSolver(
        (0.0, 0.0), setup.tank, setup.spacing, cfg, device=device, fluid_height=setup.column[1]
    )
    state = solver.initial_state(solver.lattice((0.0, 0.0), setup.column))
    rollbacks, steps, message = 0, 0, ""
    t0 = time.perf_counter()
    eps = 1e-9 * setup.duration
    cache = None
    try:
        while state.time < setup.duration - eps:
            state, cache, stats = solver.step(state, cache, min(dt, setup.duration - state.time))
            rollbacks += stats.rollbacks
            steps += 1
    except SimulationDiverged as exc:
        message = str(exc).splitlines()[0]
    speed = float(state.velocities.norm(dim=1).max()) if state.n else 0.0
    return CellResult(
        classify(rollbacks, bool(message)), rollbacks, steps, float(state.time),
        time.perf_counter() - t0, None, speed, message,
    )


def cfl_dt(setup: DamBreak, sound_speed: float, cfl: float = 0.4) -> float:
    """The solver's acoustic bound ``cfl h' / (c + v)`` with ``v = sqrt(2 g H)`` of the column."""
    cfg = SPHConfig(periodic=False)
    h_smooth = 0.5 * cfg.smoothing_ratio * setup.spacing
    return cfl * h_smooth / (sound_speed + math.sqrt(2.0 * cfg.gravity * setup.column[1]))


def wcsph_map(
    setup: DamBreak, sound_speeds: Sequence[float], dts: Sequence[float], device: torch.device
) -> dict[str, Any]:
    """Map (a): one dam break per (speed of sound, dt) cell."""
    cells = [
        {"sound_speed": c, "dt": dt, **asdict(dam_break_run(setup, c, dt, device))}
        for c in sound_speeds
        for dt in dts
    ]
    return {
        "setup": {**asdict(setup), "particles": setup.particles(), "dimensions": 2},
        "sound_speeds": list(sound_speeds),
        "dts": list(dts),
        "cfl_dt_default": {str(c): cfl_dt(setup, c) for c in sound_speeds},
        "cells": cells,
    }


# --------------------------------------------------------------------------- (b) guidance


@dataclass(frozen=True)
class GuidedBlock:
    """The tiny guided block of map (b) and the standing wave that guides it."""

    extent: float = 0.2
    pixels: int = 16
    spacing: float = 0.025
    depth: float = 0.1
    settle_time: float = 0.1
    frames: int = 10
    fps: float = 25.0
    amplitude: float = 0.012
    period: float = 0.4

    @property
    def surface_speed(self) -> float:
        """The standing wave's largest vertical speed, ``2 pi A / period``, m/s (what a run
        measures on its input for the speed of sound)."""
        return 2 * math.pi * self.amplitude / self.period

    def overrides(self) -> list[str]:
        """The config of the block (``load_config(None, ...)`` overrides)."""
        return [
            "guidance.target_velocity=vertical",  # the paper's guidance, scaled by the map
            "guidance.w_flow=0",
            "sph.periodic=true",
            f"scene.extent={self.extent}",
            f"scene.resolution={self.pixels}",
            f"scene.fps={self.fps}",
            f"fluid.spacing={self.spacing}",
            f"fluid.depth={self.depth}",
            f"guidance.settle_time={self.settle_time}",
        ]


def standing_wave(block: GuidedBlock, t: float) -> Tensor:
    """(1, H, W) low field ``A cos(2 pi x / L) sin(2 pi t / period)``, metres."""
    n = block.pixels
    x = (torch.arange(n, dtype=torch.float32) + 0.5) * (block.extent / n)
    row = block.amplitude * torch.cos(2 * math.pi * x / block.extent)
    return (row * math.sin(2 * math.pi * t / block.period)).expand(n, n)[None].clone()


def guided_reconstructor(block: GuidedBlock, device: torch.device, *overrides: str):
    """A :class:`~torchfluid.pipeline.Reconstructor` of the block with extra overrides, at the
    speed of sound a run of the standing wave's video takes."""
    from torchfluid.guidance.fluid import block_from_config
    from torchfluid.pipeline import PAIR_SKIN, Reconstructor

    cfg = load_config(None, [*block.overrides(), *overrides])
    pixel = block.extent / block.pixels
    fluid = replace(block_from_config(cfg, block.extent, block.extent, PAIR_SKIN),
                    flow_speed=block.surface_speed)
    return Reconstructor(cfg, (block.pixels, block.pixels), pixel, block.fps, device, block=fluid)


def guided_run(
    block: GuidedBlock, settled: Tensor, multiplier: float, dt: float, device: torch.device
) -> CellResult:
    """Guide the settled block with weights ``k x`` the paper's at guided step ``dt``."""
    rec = guided_reconstructor(
        block, device, f"guidance.w_a={0.5 * multiplier}", f"guidance.w_m={0.015 * multiplier}",
        f"guidance.dt={dt}",
    )
    start = rec.start(settled)
    state, offset, level = start.fluid, start.target_offset, start.still_level
    rollbacks, steps, message = 0, 0, ""
    errors: list[float] = []
    previous = None
    t0 = time.perf_counter()
    try:
        for frame in range(block.frames):
            low = standing_wave(block, (frame + 1) / block.fps).to(device)
            targets = rec.targets(low, previous, offset, level)
            result = rec.advance_frame(state, frame, targets, offset)
            state, previous = result.state, low
            rollbacks += sum(s.rollbacks for s in result.steps)
            steps += len(result.steps)
            goal = rec.target_surface(targets, offset)
            errors.append(float((result.surface - goal).pow(2).mean().sqrt()))
    except SimulationDiverged as exc:
        message = str(exc).splitlines()[0]
    half = errors[len(errors) // 2:]
    tracking = sum(half) / len(half) if half and not message else None
    speed = float(state.velocities.norm(dim=1).max())
    video_time = (len(errors) - 1) / block.fps
    return CellResult(
        classify(rollbacks, bool(message)), rollbacks, steps, float(state.time),
        time.perf_counter() - t0, tracking, speed, message, frames=len(errors),
        clock_lag=video_time - float(state.time) if errors else None,
    )


def guidance_map(
    block: GuidedBlock, multipliers: Sequence[float], dts: Sequence[float], device: torch.device
) -> dict[str, Any]:
    """Map (b): one guided run per (weight multiplier, guided dt) cell, from one settled block."""
    rec = guided_reconstructor(block, device)
    settled = rec.start().fluid.positions
    wave = torch.stack([standing_wave(block, (k + 1) / block.fps) for k in range(block.frames)])
    cells = [
        {"multiplier": k, "w_a": 0.5 * k, "w_m": 0.015 * k, "dt": dt,
         **asdict(guided_run(block, settled, k, dt, device))}
        for k in multipliers
        for dt in dts
    ]
    h_smooth = 0.5 * rec.block.h
    return {
        "setup": {**asdict(block), "particles": rec.block.particle_count(),
                  "sound_speed": rec.solver.sound_speed, "h": rec.block.h},
        "target_rms": float(wave.pow(2).mean().sqrt()),
        "multipliers": list(multipliers),
        "dts": list(dts),
        "acoustic_dt": {
            "cfl_0.4": 0.4 * h_smooth / rec.solver.sound_speed,
            "cfl_1": h_smooth / rec.solver.sound_speed,
        },
        "cells": cells,
    }


# --------------------------------------------------------------------------- chart


def log_edges(values: Sequence[float]) -> list[float]:
    """Cell edges around sorted positive ``values``: geometric midpoints, extended at the ends.

    >>> [round(e, 3) for e in log_edges([1.0, 4.0])]
    [0.5, 2.0, 8.0]
    """
    v = sorted(values)
    if len(v) == 1:
        return [v[0] / math.sqrt(2.0), v[0] * math.sqrt(2.0)]
    mids = [math.sqrt(a * b) for a, b in zip(v[:-1], v[1:], strict=True)]
    return [v[0] ** 2 / mids[0], *mids, v[-1] ** 2 / mids[-1]]


def class_grid(cells: Sequence[dict[str, Any]], rows: str, row_values, cols: str, col_values):
    """(len(rows), len(cols)) class indices (into :data:`CLASSES`) of the cells."""
    grid = [[math.nan] * len(col_values) for _ in row_values]
    for c in cells:
        grid[list(row_values).index(c[rows])][list(col_values).index(c[cols])] = CLASSES.index(
            c["outcome"]
        )
    return grid


def _draw_map(ax, cells, rows, row_values, cols, col_values, annotate) -> None:
    from matplotlib.colors import BoundaryNorm, ListedColormap

    cmap = ListedColormap([CLASS_COLORS[c] for c in CLASSES])
    norm = BoundaryNorm([-0.5, 0.5, 1.5, 2.5], cmap.N)
    ax.pcolormesh(log_edges(col_values), log_edges(row_values),
                  class_grid(cells, rows, row_values, cols, col_values),
                  cmap=cmap, norm=norm, edgecolors="white", linewidth=0.8)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xticks(col_values, [f"{v:g}" for v in col_values], rotation=45)
    ax.set_yticks(row_values, [f"{v:g}" for v in row_values])
    ax.minorticks_off()
    for c in cells:
        ax.text(c[cols], c[rows], annotate(c), ha="center", va="center", fontsize=6.5)


def _wcsph_note(cell: dict[str, Any]) -> str:
    if cell["outcome"] == FAILED:
        return f"t={1e3 * cell['time_reached']:.0f} ms"
    return f"{cell['rollbacks']} rb" if cell["rollbacks"] else ""


def _guided_note(cell: dict[str, Any]) -> str:
    if cell["outcome"] == FAILED:
        return f"f{cell['frames']}"
    note = f"{1e3 * cell['tracking_rmse']:.1f}"
    if cell["clock_lag"] is not None and cell["clock_lag"] > 0.5 * cell["dt"]:
        note += f"\nlag {cell['clock_lag']:.2f}s"
    return note


def _legend_below(ax) -> None:
    ax.legend(fontsize=7.5, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=2,
              frameon=False)


def stability_figure(wcsph: dict[str, Any], guided: dict[str, Any]):
    """Both maps side by side, a colour per class, the acoustic bounds drawn over them."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    fig = Figure(figsize=(13.0, 6.4), layout="constrained")
    ax_a, ax_b = fig.subplots(1, 2)
    speeds, dts = wcsph["sound_speeds"], wcsph["dts"]
    _draw_map(ax_a, wcsph["cells"], "sound_speed", speeds, "dt", dts, _wcsph_note)
    s = wcsph["setup"]
    fine = [speeds[0] * (speeds[-1] / speeds[0]) ** (i / 50) for i in range(51)] if len(
        speeds) > 1 else speeds
    setup = DamBreak(tuple(s["tank"]), tuple(s["column"]), s["spacing"], s["duration"])
    ax_a.plot([cfl_dt(setup, c) for c in fine], fine, "--", color="navy", linewidth=1.5,
              label="the solver's adaptive bound at sph.cfl = 0.4: 0.4 h' / (c + sqrt(2 g H))")
    ax_a.set_xlim(*log_edges(dts)[::len(dts)])
    ax_a.set_ylim(*log_edges(speeds)[::len(speeds)])
    _legend_below(ax_a)
    ax_a.set_xlabel("fixed time step dt (s)")
    ax_a.set_ylabel("speed of sound c (m/s); stiffness B = rho0 c^2 / 7")
    ax_a.set_title(
        f"(a) WCSPH 2D dam break: {s['particles']} particles, spacing {1e3 * s['spacing']:g} mm,"
        f" {s['duration']:g} s\ncell text: guard rollbacks, or the time of failure", fontsize=9)

    g = guided["setup"]
    mults, gdts = guided["multipliers"], guided["dts"]
    _draw_map(ax_b, guided["cells"], "multiplier", mults, "dt", gdts, _guided_note)
    for name, style in (("cfl_0.4", ":"), ("cfl_1", "--")):
        ax_b.axvline(guided["acoustic_dt"][name], color="navy", linestyle=style, linewidth=1.5,
                     label=f"c dt / h' = {name.split('_')[1]} (c = {g['sound_speed']:.1f} m/s)")
    _legend_below(ax_b)
    ax_b.set_xlabel("guided time step guidance.dt (s)")
    ax_b.set_ylabel("weight multiplier k: w_a = 0.5 k, w_m = 0.015 k (x 1/h)")
    ax_b.set_title(
        f"(b) guided 3D block: {g['particles']} particles, spacing {1e3 * g['spacing']:g} mm, "
        f"standing wave {1e3 * g['amplitude']:g} mm, {g['frames']} frames\ncell text: tracking "
        f"RMSE mm (targets' rms {1e3 * guided['target_rms']:.1f}), clock lag, or f<failed frame>",
        fontsize=9)
    fig.legend(handles=[Patch(color=CLASS_COLORS[c], label=c) for c in CLASSES],
               loc="outside lower center", ncol=3, fontsize=9)
    return fig


def write_stability_chart(wcsph: dict[str, Any], guided: dict[str, Any], path: str | Path) -> Path:
    """Draw both maps into ``path`` (PNG, atomically)."""
    path = Path(path)
    fig = stability_figure(wcsph, guided)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    return path


# --------------------------------------------------------------------------- the benchmark

FULL = {
    "dam_break": DamBreak(),
    "sound_speeds": (5.0, 10.0, 20.0, 40.0, 80.0, 160.0),
    "dts": (5e-5, 1e-4, 2e-4, 4e-4, 8e-4, 1.6e-3, 3.2e-3),
    "block": GuidedBlock(),
    "multipliers": (0.25, 1.0, 4.0, 16.0, 64.0, 256.0),
    "guided_dts": (0.0005, 0.001, 0.002, 0.004, 0.008, 0.02, 0.04),
}

QUICK = {
    "dam_break": DamBreak(spacing=0.01, duration=0.05),
    "sound_speeds": (20.0, 80.0),
    "dts": (1e-4, 2e-2),
    "block": replace(GuidedBlock(), frames=3),
    "multipliers": (1.0, 256.0),
    "guided_dts": (0.002, 0.04),
}


def class_counts(cells: Sequence[dict[str, Any]]) -> dict[str, int]:
    """How many cells fall in each class."""
    return {c: sum(cell["outcome"] == c for cell in cells) for c in CLASSES}


@benchmark("stability")
def bench_stability(quick: bool, device: torch.device) -> dict[str, Any]:
    """Both stability maps; the full run also draws :data:`CHART_PATH`."""
    start = time.perf_counter()
    grid = QUICK if quick else FULL
    wcsph = wcsph_map(grid["dam_break"], grid["sound_speeds"], grid["dts"], device)
    guided = guidance_map(grid["block"], grid["multipliers"], grid["guided_dts"], device)
    chart = None if quick else str(write_stability_chart(wcsph, guided, CHART_PATH))
    return {
        "device": str(device),
        "classes": {
            STABLE: "no guard rollback",
            RECOVERED: "the guard rolled back (halved dt) but the run finished",
            FAILED: "SimulationDiverged",
        },
        "wcsph": {**wcsph, "counts": class_counts(wcsph["cells"])},
        "guidance": {**guided, "counts": class_counts(guided["cells"])},
        "chart": chart,
        "torch_threads": torch.get_num_threads(),
        "seconds": time.perf_counter() - start,
    }
