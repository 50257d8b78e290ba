"""``torchfluid bench sfs``: accuracy and speed of the height-field stages.

For each analytic scene, and each wave family held out of the learned stage's training (four
draws each, :data:`FAMILY_KINDS`), rendered by the Lambertian camera (albedo 0.8, ambient 0.1,
8-bit, no noise) at the paper's light (tilt 45 deg, slant 0.81 deg) and at an oblique light (tilt
45 deg, slant 45 deg) -- and, to tell the physics from the 8-bit quantization, at the paper's light
without quantization (``paper_float``) -- every stage recovers the heights: the classical ones
with the light and the camera known, ``learned`` with the light known (not the camera),
``learned@estimate`` with nothing known (it estimates the light: ``light_error_deg``),
``lambert_fit@learned`` the render fit started from the learned heights. Height RMSE and
correlation are measured against ground truth after a least-squares scale (>= 0) and offset fit
per frame, averaged over frames; ``rmse_over_std`` is the mean RMSE over the truth's mean std;
``image_corr`` is the correlation of the estimate with the input image itself (near -1: the
estimate is the brightness, rescaled and negated). Speed: frames per second of each stage on
16-frame chunks at 128 x 128 (median of 3 runs). ``light_sides``: ``learned@estimate`` again at
the oblique slant, under a light from each quadrant (:data:`SIDE_TILTS`).
"""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np
import torch

from torchfluid.checks import benchmark, machine
from torchfluid.config import load_config
from torchfluid.heightfield.learned import light_angle_deg
from torchfluid.heightfield.stage import CLASSICAL_STAGES, build_stage
from torchfluid.imaging import Light
from torchfluid.metrics import fit_heights
from torchfluid.scenes import build_scene

SCENE_KINDS = ("gentle_waves", "slight_waves", "fountain", "surge")
#: The wave families held out of the learned stage's training (torchfluid.scenes.families), scored
#: beside the analytic scenes over ``FAMILY_SEEDS`` draws each.
FAMILY_KINDS = ("crossing_swells", "standing_waves", "broadband")
FAMILY_SEEDS = (0, 1, 2, 3)
#: Frames per family draw (the analytic scenes: ``n_frames``).
FAMILY_FRAMES = 8
#: name -> (tilt deg, slant deg, 8-bit quantization)
CONDITIONS = {
    "paper": (45.0, 0.81, True),
    "paper_float": (45.0, 0.81, False),
    "oblique": (45.0, 45.0, True),
}
#: Tilts of the light-unknown rows (``light_sides``), one a quadrant at the oblique slant: a light
#: and its mirror give the same image of inverted heights, so one tilt alone cannot tell an
#: estimator that reads the side from one biased towards that tilt's half of the circle.
SIDE_TILTS = (45.0, 135.0, 225.0, 315.0)
#: Extra variants measured beside each stage's defaults: label -> (stage, overrides).
VARIANTS = {"tsai_shah@100it": ("tsai_shah", ["heightfield.iterations=100"])}
#: The learned stage's rows: label -> overrides (its shipped checkpoint unless the bench is given
#: another, ``TORCHFLUID_BENCH_CHECKPOINT``).
LEARNED = {
    "learned": ["heightfield.stage=learned"],
    "learned@estimate": ["heightfield.stage=learned", "heightfield.light_input=estimate"],
    "lambert_fit@learned": ["heightfield.stage=lambert_fit", "heightfield.fit_start=learned"],
}


def _stages(quick: bool) -> dict[str, tuple[str, list[str]]]:
    """label -> (stage, overrides); the quick (smoke) run keeps the iterations few."""
    checkpoint = os.environ.get("TORCHFLUID_BENCH_CHECKPOINT")
    learned_extra = [f"heightfield.checkpoint={checkpoint}"] if checkpoint else []
    learned = {
        label: (over[0].split("=")[1], [*over[1:], *learned_extra])
        for label, over in LEARNED.items()
    }
    if quick:
        out = {name: (name, ["heightfield.fit_iterations=5"]) for name in CLASSICAL_STAGES}
        out.update({k: (n, [*o, "heightfield.fit_iterations=5"]) for k, (n, o) in learned.items()})
        return out
    out = {name: (name, []) for name in CLASSICAL_STAGES}
    out.update({k: v for k, v in VARIANTS.items() if v[0] in CLASSICAL_STAGES})
    out.update(learned)
    return out


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _draw(kind: str, resolution: int, frames: int, seed: int,
          condition: tuple[float, float, bool], device: torch.device) -> list[str]:
    """The overrides of one rendered draw: a scene under a light ``(tilt, slant, quantize)``."""
    tilt, slant, quantize = condition
    return [f"scene.kind={kind}", f"scene.resolution={resolution}", f"scene.frames={frames}",
            f"scene.seed={seed}", f"light.tilt_deg={tilt}", f"light.slant_deg={slant}",
            f"scene.shading.quantize={str(quantize).lower()}", f"device={device.type}"]


def _light_error(stage, light: Light) -> float | None:
    """Mean angle (degrees) of the stage's light estimate of its last frames to ``light``."""
    estimate = getattr(stage, "light_estimate", None)
    if estimate is None:
        return None
    return float(light_angle_deg(estimate.cpu(), torch.tensor(light.direction())).mean())


@benchmark("sfs")
def bench_sfs(quick: bool, device: torch.device) -> dict[str, Any]:
    """Height RMSE / correlation per scene, light and stage, and frames/s at 128 x 128."""
    resolution = 32 if quick else 128
    n_frames = 3 if quick else 25
    stages = _stages(quick)
    kinds = [(kind, (0,), n_frames) for kind in SCENE_KINDS]
    seeds = FAMILY_SEEDS[:1] if quick else FAMILY_SEEDS
    kinds += [(kind, seeds, 3 if quick else FAMILY_FRAMES) for kind in FAMILY_KINDS]
    rows = []
    for kind, kind_seeds, frames_n in kinds:
        for condition, (tilt, slant, quantize) in CONDITIONS.items():
            acc: dict[str, dict[str, list]] = {}
            for seed in kind_seeds:
                base = _draw(kind, resolution, frames_n, seed, (tilt, slant, quantize), device)
                scene = build_scene(load_config(None, base))
                truth = scene.heights(device=device)
                frames = scene.render(truth)
                for label, (name, extra) in stages.items():
                    cfg = load_config(None, [*base, f"heightfield.stage={name}", *extra])
                    stage = build_stage(cfg, device)
                    with torch.no_grad():
                        est = stage(frames)
                    fit = fit_heights(est, truth)
                    a = acc.setdefault(label, {"rmse": [], "corr": [], "image_corr": [],
                                               "std": [], "light": []})
                    a["rmse"].append(fit.rmse)
                    a["corr"].append(fit.corr)
                    a["image_corr"].append(fit_heights(est, frames).corr)
                    a["std"].append(fit.truth_std)
                    inner = getattr(stage, "start", None) or stage
                    err = _light_error(inner, Light(tilt, slant))
                    if err is not None:
                        a["light"].append(err)
            for label, a in acc.items():
                rmse, std = torch.cat(a["rmse"]), torch.cat(a["std"])
                rows.append(
                    {
                        "scene": kind,
                        "light": condition,
                        "tilt_deg": tilt,
                        "slant_deg": slant,
                        "quantize": quantize,
                        "stage": label,
                        "seeds": len(kind_seeds),
                        "height_rmse_mm": 1e3 * float(rmse.mean()),
                        "height_corr": float(torch.cat(a["corr"]).mean()),
                        "image_corr": float(torch.cat(a["image_corr"]).mean()),
                        "truth_std_mm": 1e3 * float(std.mean()),
                        "rmse_over_std": float(rmse.mean() / std.mean()),
                        "light_error_deg": float(np.mean(a["light"])) if a["light"] else None,
                    }
                )
    speed_res = 32 if quick else 128
    chunk = 4 if quick else 16
    scene = build_scene(
        load_config(None, [f"scene.resolution={speed_res}", f"scene.frames={chunk}"])
    )
    frames = scene.render(scene.heights(device=device))
    fps = {}
    for label, (name, extra) in stages.items():
        cfg = load_config(
            None, [f"scene.resolution={speed_res}", f"heightfield.stage={name}", *extra]
        )
        stage = build_stage(cfg, device)
        times = []
        with torch.no_grad():
            stage(frames)
            for _ in range(3):
                _sync(device)
                t0 = time.perf_counter()
                stage(frames)
                _sync(device)
                times.append(time.perf_counter() - t0)
        fps[label] = chunk / sorted(times)[1]
    name, extra = stages["learned@estimate"]
    sides = light_sides(kinds, resolution, device, [f"heightfield.stage={name}", *extra],
                        [f"heightfield.stage={stages['learned'][0]}", *stages["learned"][1]])
    return {
        "machine": machine(),
        "device": str(device),
        "resolution": resolution,
        "frames_per_scene": n_frames,
        "family_seeds": list(seeds),
        "speed_resolution": speed_res,
        "rows": rows,
        "frames_per_second": fps,
        "summary": held_out_summary(rows),
        "table": markdown_table(rows, fps, speed_res),
        "ratio_table": ratio_table(rows, fps, speed_res),
        "light_sides": sides,
        "light_sides_table": light_sides_table(sides),
    }


def light_sides(kinds: list[tuple[str, tuple[int, ...], int]], resolution: int,
                device: torch.device, overrides: list[str],
                given: list[str]) -> list[dict[str, Any]]:
    """``learned@estimate`` at the oblique slant under each of :data:`SIDE_TILTS`, per scene:
    ``rmse_over_std`` (pooled over the tilts and draws), the mean light error and how many
    estimates were on the light's side (tilt within 90 deg); and ``rmse_over_std_given``, the
    same network told the light. ``overrides``, ``given``: the two stages' settings."""
    _, slant, quantize = CONDITIONS["oblique"]
    rows = []
    for kind, kind_seeds, frames_n in kinds:
        rmse, rmse_given, std, errors, sided = [], [], [], [], 0
        for tilt in SIDE_TILTS:
            for seed in kind_seeds:
                base = _draw(kind, resolution, frames_n, seed, (tilt, slant, quantize), device)
                scene = build_scene(load_config(None, base))
                truth = scene.heights(device=device)
                frames = scene.render(truth)
                stage = build_stage(load_config(None, [*base, *overrides]), device)
                told = build_stage(load_config(None, [*base, *given]), device)
                with torch.no_grad():
                    fit = fit_heights(stage(frames), truth)
                    rmse_given.append(fit_heights(told(frames), truth).rmse)
                rmse.append(fit.rmse)
                std.append(fit.truth_std)
                errors.append(_light_error(stage, Light(tilt, slant)))
                found = Light.from_direction(stage.light_estimate[0].tolist()).tilt_deg
                sided += abs((found - tilt + 180.0) % 360.0 - 180.0) < 90.0
        rows.append({
            "scene": kind, "tilts_deg": list(SIDE_TILTS), "seeds": len(kind_seeds),
            "rmse_over_std": float(torch.cat(rmse).mean() / torch.cat(std).mean()),
            "rmse_over_std_given": float(torch.cat(rmse_given).mean() / torch.cat(std).mean()),
            "light_error_deg": float(np.mean(errors)), "right_side": sided,
            "estimates": len(SIDE_TILTS) * len(kind_seeds),
        })
    return rows


def light_sides_table(rows: list[dict[str, Any]]) -> str:
    """The light-unknown rows of :func:`light_sides` as a Markdown table, with their means."""
    lines = ["| scene | RMSE / truth std | light given | light error deg | on the light's side |",
             "| --- | ---: | ---: | ---: | ---: |"]
    for r in rows:
        lines.append(f"| {r['scene']} | {r['rmse_over_std']:.3f} | "
                     f"{r['rmse_over_std_given']:.3f} | {r['light_error_deg']:.1f} | "
                     f"{r['right_side']} of {r['estimates']} |")
    lines.append(
        f"| mean | {np.mean([r['rmse_over_std'] for r in rows]):.3f} | "
        f"{np.mean([r['rmse_over_std_given'] for r in rows]):.3f} | "
        f"{np.mean([r['light_error_deg'] for r in rows]):.1f} | "
        f"{sum(r['right_side'] for r in rows)} of {sum(r['estimates'] for r in rows)} |"
    )
    return "\n".join(lines)


def held_out_summary(rows: list[dict]) -> dict[str, dict[str, dict[str, float]]]:
    """stage -> light condition -> mean and worst ``rmse_over_std`` over the held-out families
    and the analytic scenes (and the mean light error where the stage estimates the light)."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["stage"], r["light"]), []).append(r)
    out: dict[str, dict[str, dict[str, float]]] = {}
    for (stage, light), rs in groups.items():
        ratios = [r["rmse_over_std"] for r in rs]
        d: dict = {"mean": float(np.mean(ratios)), "worst": float(np.max(ratios)),
                   "worst_scene": rs[int(np.argmax(ratios))]["scene"]}
        errs = [r["light_error_deg"] for r in rs if r["light_error_deg"] is not None]
        if errs:
            d["light_error_deg_mean"] = float(np.mean(errs))
        out.setdefault(stage, {})[light] = d
    return out


def ratio_table(rows: list[dict], fps: dict[str, float], speed_res: int) -> str:
    """RMSE over the truth's std per scene (columns) and stage (rows) under each light."""
    scenes = list(dict.fromkeys(r["scene"] for r in rows))
    stages = list(dict.fromkeys(r["stage"] for r in rows))
    lines = []
    for condition in CONDITIONS:
        lines += [
            f"{condition}: RMSE / truth std",
            "",
            "| stage | " + " | ".join(scenes) + f" | mean | worst | frames/s {speed_res}^2 |",
            "| --- |" + " ---: |" * (len(scenes) + 3),
        ]
        for st in stages:
            by = {r["scene"]: r for r in rows if r["stage"] == st and r["light"] == condition}
            ratios = [by[sc]["rmse_over_std"] for sc in scenes]
            cells = " | ".join(f"{v:.3f}" for v in ratios)
            lines.append(
                f"| {st} | {cells} | {np.mean(ratios):.3f} | {np.max(ratios):.3f} | "
                f"{fps[st]:.0f} |"
            )
        lines.append("")
    return "\n".join(lines)


def markdown_table(rows: list[dict], fps: dict[str, float], speed_res: int) -> str:
    """The bench rows as a Markdown table: one line per scene and stage, all conditions."""
    stages = list(dict.fromkeys(r["stage"] for r in rows))
    lines = [
        "| scene | stage | paper RMSE mm | paper corr | paper image_corr | paper float corr | "
        f"oblique RMSE mm | oblique corr | truth std mm | frames/s {speed_res}^2 |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for kind in dict.fromkeys(r["scene"] for r in rows):
        for st in stages:
            by = {r["light"]: r for r in rows if r["scene"] == kind and r["stage"] == st}
            p, pf, o = by["paper"], by["paper_float"], by["oblique"]
            lines.append(
                f"| {kind} | {st} | {p['height_rmse_mm']:.2f} | {p['height_corr']:.3f} | "
                f"{p['image_corr']:.3f} | {pf['height_corr']:.3f} | "
                f"{o['height_rmse_mm']:.2f} | {o['height_corr']:.3f} | {p['truth_std_mm']:.2f} | "
                f"{fps[st]:.0f} |"
            )
    return "\n".join(lines)
