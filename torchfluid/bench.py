"""Whole-pipeline benchmarks: ``torchfluid bench pipeline``, ``tank``, ``failures`` and ``learned``.

``pipeline`` reconstructs every analytic scene of ``configs/`` under an oblique light (the
default stage ``pentland``) and under the paper's light with its Tsai-Shah stage, and reports
the surface RMSE against ground truth, what the height field alone loses
(``heightfield_rmse``), and seconds per frame. ``tank`` runs the SPH ground-truth experiment
(``configs/sph_tank.yaml``) and reports Eq. 7 per frame next to the unguided baseline, the
paper's Table 1, with the config's guidance and the paper's, and the ground truth's own
reproducibility (its rerun from jittered initial particles).

``learned`` runs the Quickstart, the tank's Table 1 and the failure cases with the learned
height-field stage beside ``pentland``. ``compile`` runs the Quickstart eagerly, compiled with an
empty compile cache and compiled again with the cache that run filled, each in its own process,
and derives what compiling costs and saves (the constants of ``sph.compile: auto``). All run the
real configs; ``--quick`` shrinks frames and resolution for a smoke test.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from torchfluid.checks import benchmark, machine
from torchfluid.config import load_config
from torchfluid.errors import UserError
from torchfluid.runtime import (
    COMPILE_SAVING_PER_PARTICLE_STEP,
    COMPILE_SECONDS,
    read_json,
)

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
ANALYTIC_SCENES = ("gentle_waves", "slight_waves", "fountain", "surge")
LIGHTS = {
    "oblique": [],
    "paper": ["light.slant_deg=0.81", "heightfield.stage=tsai_shah"],
}
#: Frames per analytic-scene run (the finest scenes need ~35k particles at auto sizing).
PIPELINE_FRAMES = 5
SUMMARY_KEYS = (
    "surface_rmse_mean", "surface_rmse_rel", "heightfield_rmse_mean",
    "surface_to_target_rmse_mean", "depth_rmse_mean", "depth_rmse_rel_width",
    "depth_rmse_static", "depth_rmse_gain", "seconds_per_frame", "particles", "spacing", "depth",
    "rollbacks",
)


#: Overrides that keep a benchmark's runs from writing what it does not read.
QUIET_OUTPUTS = ("output.render_video=false", "output.image_every=0", "output.points_every=0",
                 "output.particles=false", "output.meshes=false")


def _run(config: str, overrides: list[str], device: torch.device) -> dict:
    from torchfluid.run import reconstruct

    quiet = [*QUIET_OUTPUTS, "output.checkpoint_every=0"]
    cfg = load_config(CONFIGS / f"{config}.yaml", [*quiet, *overrides, f"device={device.type}"])
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = reconstruct(cfg, Path(tmp) / "run", progress=False)
        return read_json(run_dir / "metrics.json")


def _quick(quick: bool, frames: int) -> list[str]:
    if not quick:
        return [f"scene.frames={frames}"]
    return ["scene.frames=2", "scene.resolution=32", "guidance.settle_time=0.05",
            "fluid.spacing=0.1", "fluid.depth=0.2"]


@benchmark("pipeline")
def bench_pipeline(quick: bool, device: torch.device) -> dict:
    """Every analytic scene under both lights: accuracy and seconds per frame."""
    rows = []
    scenes = ANALYTIC_SCENES[:1] if quick else ANALYTIC_SCENES
    for scene in scenes:
        for light, overrides in LIGHTS.items():
            summary = _run(scene, [*overrides, *_quick(quick, PIPELINE_FRAMES)], device)["summary"]
            rows.append(
                {"scene": scene, "light": light, **{k: summary.get(k) for k in SUMMARY_KEYS}}
            )
    frames = 2 if quick else PIPELINE_FRAMES
    return {"machine": machine(), "device": str(device), "frames": frames, "runs": rows}


#: The guidance of the paper (Sec. 4), run by ``bench tank`` beside the config's own.
PAPER_GUIDANCE = [
    "guidance.target_velocity=vertical", "guidance.w_a=0.5", "guidance.w_m=0.015",
    "guidance.w_flow=0", "guidance.initial_shape=flat", "guidance.dt=0.001",
]
#: Jitters of the initial particles for the ground truth's own reproducibility, metres: 10 um
#: (the chaos floor) and 1 mm (1/30 of the tank's spacing, the size of a reconstruction's error
#: after its first frames).
TWIN_PERTURBATIONS = (1e-5, 1e-3)


@benchmark("tank")
def bench_tank(quick: bool, device: torch.device) -> dict:
    """The SPH ground-truth tank: Eq. 7 per frame (Table 1) against the unguided fluid, with the
    config's guidance and with the paper's, and the ground truth's own reproducibility."""
    from torchfluid.scenes.sph_tank import SphTankScene

    overrides = ["scene.frames=3", "scene.resolution=32", "guidance.settle_time=0.05",
                 "scene.tank.spacing=0.06"] if quick else []
    # Table 1 is the paper's protocol: the reconstruction starts from the tank's own particles.
    scene = SphTankScene(load_config(CONFIGS / "sph_tank.yaml", overrides))
    overrides = [*overrides, f"fluid.spacing={scene.block.spacing}",
                 f"fluid.depth={scene.block.depth}"]
    metrics = _run("sph_tank", overrides, device)
    paper = _run("sph_tank", [*overrides, *PAPER_GUIDANCE], device)
    twins = [scene.twin_depth_rmse(eps) for eps in TWIN_PERTURBATIONS]
    frames = [
        {
            **{k: row[k] for k in ("frame", "depth_rmse", "depth_rmse_static", "surface_rmse")},
            "depth_rmse_paper_guidance": paper_row["depth_rmse"],
            "depth_rmse_twins": [twin[i] for twin in twins],
        }
        for i, (row, paper_row) in enumerate(zip(metrics["frames"], paper["frames"], strict=True))
    ]
    return {
        "machine": machine(),
        "device": str(device),
        "summary": {k: metrics["summary"].get(k) for k in SUMMARY_KEYS},
        "paper_guidance": {
            "overrides": PAPER_GUIDANCE,
            "summary": {k: paper["summary"].get(k) for k in SUMMARY_KEYS},
        },
        "twins": [
            {"perturbation_m": eps, "depth_rmse_mean": sum(twin) / len(twin)}
            for eps, twin in zip(TWIN_PERTURBATIONS, twins, strict=True)
        ],
        "twins_note": "the ground truth rerun from its initial particles jittered by "
        "perturbation_m (per coordinate): index-matched SPH paths are chaotic, so this bounds "
        "what Eq. 7 can reach",
        "frames": frames,
    }


#: The height-field stage's failure cases (issue "Speed against accuracy"), as config overrides of
#: configs/gentle_waves.yaml; each is reconstructed and must neither crash nor emit NaN.
FAILURE_CASES = {
    "baseline (oblique light)": [],
    "paper light, tsai_shah": ["light.slant_deg=0.81", "heightfield.stage=tsai_shah"],
    "paper light, pentland": ["light.slant_deg=0.81"],
    "specular highlights": ["scene.shading.specular=0.5", "scene.shading.shininess=20"],
    "sensor noise (std 0.03)": ["scene.shading.noise_std=0.03"],
    "low contrast (albedo 0.05)": ["scene.shading.albedo=0.05", "scene.shading.ambient=0.4"],
    "all-black frame 4": ["scene.faults.black_frames=[4]"],
    "saturated frame 4": ["scene.faults.saturated_frames=[4]"],
    "dropped frame 5": ["scene.faults.dropped_frames=[5]"],
}


@benchmark("failures")
def bench_failures(quick: bool, device: torch.device) -> dict:
    """Each failure case: accuracy, frames held, and whether everything stayed finite."""
    rows = []
    cases = dict(list(FAILURE_CASES.items())[:2]) if quick else FAILURE_CASES
    frames = ["scene.frames=3", "scene.resolution=32", "guidance.settle_time=0.05",
              "fluid.spacing=0.1"] if quick else ["scene.frames=12"]
    if quick:
        cases = {**cases, "all-black frame 1": ["scene.faults.black_frames=[1]"]}
    for name, overrides in cases.items():
        metrics = _run("gentle_waves", [*overrides, *frames], device)
        s = metrics["summary"]
        finite = all(
            v is None or (isinstance(v, (int, float)) and v == v)
            for row in metrics["frames"] for v in row.values() if not isinstance(v, str)
        )
        rows.append({
            "case": name,
            "heightfield_rmse_mean": s.get("heightfield_rmse_mean"),
            "surface_rmse_mean": s.get("surface_rmse_mean"),
            "surface_rmse_rel": s.get("surface_rmse_rel"),
            "held_frames": s.get("held_frames"),
            "overbright_frames": s.get("overbright_frames"),
            "noisy_frames": s.get("noisy_frames"),
            "warnings": s.get("warnings"),
            "particles": s.get("particles"),
            "rollbacks": s.get("rollbacks"),
            "finite": finite,
        })
    return {"machine": machine(), "device": str(device), "cases": rows}


#: The stages ``bench learned`` compares: label -> overrides.
LEARNED_STAGES = {
    "pentland": ["heightfield.stage=pentland"],
    "learned": ["heightfield.stage=learned"],
    "learned@estimate": ["heightfield.stage=learned", "heightfield.light_input=estimate"],
}


@benchmark("learned")
def bench_learned(quick: bool, device: torch.device) -> dict:
    """The whole pipeline with the learned stage beside ``pentland``: the Quickstart
    (configs/gentle_waves.yaml, all its frames), the tank's Table 1 (Eq. 7, index-matched as in
    ``bench tank``) and every failure case of ``bench failures``."""
    from torchfluid.scenes.sph_tank import SphTankScene

    small = ["scene.frames=3", "scene.resolution=32", "guidance.settle_time=0.05",
             "fluid.spacing=0.1"] if quick else []
    quickstart = []
    for label, stage in LEARNED_STAGES.items():
        s = _run("gentle_waves", [*stage, *small], device)["summary"]
        quickstart.append({"stage": label, **{k: s.get(k) for k in (*SUMMARY_KEYS,
                                                                   "light_error_deg_mean")}})
    tank_over = ["scene.frames=3", "scene.resolution=32", "guidance.settle_time=0.05",
                 "scene.tank.spacing=0.06"] if quick else []
    scene = SphTankScene(load_config(CONFIGS / "sph_tank.yaml", tank_over))
    tank_over = [*tank_over, f"fluid.spacing={scene.block.spacing}",
                 f"fluid.depth={scene.block.depth}"]
    tank = []
    for label, stage in LEARNED_STAGES.items():
        s = _run("sph_tank", [*stage, *tank_over], device)["summary"]
        tank.append({"stage": label, **{k: s.get(k) for k in (*SUMMARY_KEYS,
                                                             "light_error_deg_mean")}})
    cases = dict(list(FAILURE_CASES.items())[:2]) if quick else FAILURE_CASES
    frames = ["scene.frames=3", "scene.resolution=32", "guidance.settle_time=0.05",
              "fluid.spacing=0.1"] if quick else ["scene.frames=12"]
    failures = []
    for name, overrides in cases.items():
        for label in ("pentland", "learned"):
            stage = [] if label == "pentland" else LEARNED_STAGES["learned"]
            metrics = _run("gentle_waves", [*overrides, *stage, *frames], device)
            s = metrics["summary"]
            failures.append({
                "case": name, "stage": s.get("heightfield_stage"),
                "heightfield_rmse_mean": s.get("heightfield_rmse_mean"),
                "surface_rmse_mean": s.get("surface_rmse_mean"),
                "surface_rmse_rel": s.get("surface_rmse_rel"),
                "held_frames": s.get("held_frames"),
                "particles": s.get("particles"),
                "light_error_deg_mean": s.get("light_error_deg_mean"),
                "finite": all(
                    v is None or (isinstance(v, (int, float)) and v == v)
                    for row in metrics["frames"] for v in row.values()
                    if not isinstance(v, str)
                ),
            })
    return {"machine": machine(), "device": str(device), "quickstart": quickstart,
            "tank": tank, "failures": failures}


def compile_figures(eager: dict, compiled: dict, steps_per_frame: int) -> dict:
    """What compiling cost and saved, from an eager and a compiled run of the same input (each a
    dict of ``wall_s``, ``frame_s``: the median frame's guided seconds, ``frames`` and
    ``particles``): the saving per particle-step of the steady frames, and the compile cost, the
    compiled run's extra wall time over the eager one plus what its steady steps saved.

    Example:
        >>> e = {"wall_s": 60.0, "frame_s": 1.6, "frames": 25, "particles": 1_600}
        >>> c = {"wall_s": 80.0, "frame_s": 1.2, "frames": 25, "particles": 1_600}
        >>> f = compile_figures(e, c, steps_per_frame=40)
        >>> round(f["compile_seconds"], 1), round(f["saving_per_particle_step"] * 1e6, 2)
        (30.0, 6.25)
    """
    saved_per_frame = eager["frame_s"] - compiled["frame_s"]
    extra_wall = compiled["wall_s"] - eager["wall_s"]
    return {
        "saving_per_particle_step": saved_per_frame / (steps_per_frame * eager["particles"]),
        "compile_seconds": extra_wall + compiled["frames"] * saved_per_frame,
    }


def _reconstruct_process(overrides: list[str], cache: Path, out: Path) -> dict:
    """The Quickstart in a fresh process (compiled kernels live per process) with its compile
    cache in ``cache``, on one thread: wall seconds and the figures of its metrics.json."""
    env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": str(cache), "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "torchfluid.cli", "reconstruct",
               str(CONFIGS / "gentle_waves.yaml"), "--out", str(out)]
    for item in [*QUIET_OUTPUTS, *overrides]:
        command += ["--set", item]
    start = time.perf_counter()
    done = subprocess.run(command, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["no message"])[-1]
        raise UserError(f"bench compile: the run {' '.join(overrides)} failed: {last}")
    metrics = read_json(out / "metrics.json")
    summary = metrics["summary"]
    return {
        "wall_s": wall, "settle_s": summary["settle_seconds"],
        "frame_s": statistics.median(r["seconds"] for r in metrics["frames"]),
        "frames": summary["frames"], "particles": summary["particles"],
        "steps_per_frame": summary["steps_per_frame"],
    }


@benchmark("compile")
def bench_compile(quick: bool, device: torch.device) -> dict:
    """The Quickstart (one thread) eager, compiled with an empty cache and compiled with the
    cache that run filled: wall time, settle, median frame, and the compile cost and saving per
    particle-step against ``sph.compile: auto``'s constants (CPU only)."""
    sizes = ["scene.frames=3", "scene.resolution=32"] if quick else []
    runs = {}
    with tempfile.TemporaryDirectory() as tmp:
        cache = Path(tmp) / "cache"
        for label, setting in (("eager", "false"), ("cold", "true"), ("warm", "true")):
            runs[label] = _reconstruct_process(
                [*sizes, f"sph.compile={setting}"], cache, Path(tmp) / label
            )
    steps = runs["eager"]["steps_per_frame"]
    figures = {k: compile_figures(runs["eager"], runs[k], steps) for k in ("cold", "warm")}
    return {
        "machine": machine(), "load_after": os.getloadavg()[0], "runs": runs,
        "figures": figures,
        "auto_constants": {"compile_seconds": COMPILE_SECONDS,
                           "saving_per_particle_step": COMPILE_SAVING_PER_PARTICLE_STEP},
    }
