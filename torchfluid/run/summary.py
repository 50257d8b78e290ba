"""What a run reports: the figures of every frame, the run's summary and its warnings.

Each frame's row (``metrics.json`` ``frames``) holds what the frame gave (:func:`frame_metrics`,
:func:`image_metrics`); the summary (:func:`summarize`) holds the contract fields of DESIGN.md
(``depth_rmse_mean``, ``surface_rmse_mean``, ``seconds_per_frame``, ``particles``, ``device``), the
figures behind them and the warnings. A figure the input cannot give is None (null in JSON).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from torch import Tensor

from torchfluid.config import Config
from torchfluid.imaging import Light
from torchfluid.mesh import SurfaceMesh
from torchfluid.metrics import MaterialMatch, depth_rmse, rmse
from torchfluid.pipeline import (
    FrameResult,
    HeightFields,
    InputPlan,
    Reconstructor,
    photometric_warnings,
    quality_counts,
)
from torchfluid.render.views import TopView

#: The per-frame figures logged as ``metrics/<name>``.
METRIC_KEYS = (
    "surface_to_target_rmse", "surface_rmse", "mesh_surface_rmse", "heightfield_rmse",
    "depth_rmse", "depth_rmse_static", "target_alpha_mean", "target_coverage_mean",
    "psnr_low", "psnr_detail", "ssim_low", "ssim_detail", "lattice_power_db",
    "overbright_fraction", "signal_to_noise", "photometric_residual", "photometric_psnr",
    "photometric_ssim", "photometric_residual_fluid", "photometric_psnr_fluid",
    "photometric_ssim_fluid", "albedo", "gap_closed", "gap_rmse",
    "light_tilt_est_deg", "light_slant_est_deg", "light_error_deg",
)
#: A frame's light-estimate figures (None when the stage does not estimate the light).
LIGHT_KEYS = ("light_tilt_est_deg", "light_slant_est_deg", "light_error_deg")
#: The per-frame figures logged as ``sim/<name>``.
SIM_KEYS = ("dt", "max_speed", "density_error", "mean_neighbors", "rollbacks", "neighbor_rebuilds")
IMAGE_KEYS = ("psnr_low", "psnr_detail", "ssim_low", "ssim_detail", "lattice_power_db")
#: The summary's figures logged every frame as ``summary/<name>`` (the means so far): the metric
#: columns of TensorBoard's HPARAMS tab, which shows the last value of each.
SUMMARY_KEYS = (
    "surface_rmse_mean", "mesh_surface_rmse_mean", "depth_rmse_mean", "psnr_detail_mean",
    "ssim_detail_mean", "lattice_power_db_mean", "photometric_residual_mean",
    "seconds_per_frame",
)


def heights_metrics(fields: HeightFields, k: int) -> dict[str, Any]:
    """The figures of chunk row ``k``'s height field that need no ground truth: its frame
    quality, its photometric fit and the frame's albedo where it was read from the frame."""
    fit = fields.photometric.at(k)
    return {
        "frame_problem": fields.quality.problems[k],
        "overbright_fraction": fields.quality.overbright_fraction(k),
        "signal_to_noise": fields.quality.snr(k),
        "photometric_residual": fit["residual"], "photometric_psnr": fit["psnr"],
        "photometric_ssim": fit["ssim"],
        "albedo": None if fields.albedo is None else float(fields.albedo[k]),
    }


def frame_metrics(
    rec: Reconstructor,
    result: FrameResult,
    target_offset: float,
    still_level: float,
    truth: Tensor | None,
    low: Tensor,
    gt_particles: Tensor | None,
    static_positions: Tensor,
    material: MaterialMatch | None = None,
    mesh: SurfaceMesh | None = None,
) -> dict[str, Any]:
    """The figures of one frame (None where the input gives no ground truth), its heights
    reckoned from the settled fluid's ``still_level`` (as the ground truth's are from its mean).

    Eq. 7 matches particles by index when the reconstruction has the ground truth's particle
    set, and by material point (``material``) otherwise (``depth_matching``: index | material).
    The height field of a held frame was discarded, so it is not scored. The surface ``mesh``
    (``output.meshes``) is scored as the fluid's surface is, at the target columns: its top
    against the ground truth (``mesh_surface_rmse``, over the columns it covers).
    """
    surface = result.surface - still_level
    target_z = rec.target_surface(result.targets, target_offset) - still_level
    last = result.steps[-1]
    row: dict[str, Any] = {
        "frame": result.frame,
        "time": result.state.time,
        "surface_to_target_rmse": float(rmse(surface, target_z)),
        "target_alpha_mean": float(result.forces.alpha.mean()) if result.forces else None,
        "target_coverage_mean": float(result.forces.coverage.mean()) if result.forces else None,
        "dt": min(s.dt for s in result.steps),
        "max_speed": last.max_speed,
        "density_error": max(s.density_error for s in result.steps),
        "mean_neighbors": last.mean_neighbors,
        "rollbacks": sum(s.rollbacks for s in result.steps),
        "neighbor_rebuilds": sum(bool(s.rebuilt) for s in result.steps),
        "gap_closed": result.gap_closed,
        "gap_rmse": result.gap_rmse,
        "surface_rmse": None,
        "mesh_surface_rmse": None,
        "heightfield_rmse": None,
        "truth_std": None,
        "depth_rmse": None,
        "depth_rmse_static": None,
        "depth_matching": None,
        "photometric_residual_fluid": None,
        "photometric_psnr_fluid": None,
        "photometric_ssim_fluid": None,
    }
    if result.photometric is not None:
        fit = result.photometric
        row["photometric_residual_fluid"] = fit["residual"]
        row["photometric_psnr_fluid"] = fit["psnr"]
        row["photometric_ssim_fluid"] = fit["ssim"]
    if truth is not None:
        gt = rec.at_columns(truth)
        row["surface_rmse"] = float(rmse(surface, gt))
        if result.problem is None:
            row["heightfield_rmse"] = float(rmse(rec.at_columns(low), gt))
        row["truth_std"] = float(gt.double().std(unbiased=False))
        if mesh is not None:
            top = rec.mesh_surface(mesh) - still_level
            covered = ~top.isnan()
            if bool(covered.any()):
                row["mesh_surface_rmse"] = float(rmse(top[covered], gt[covered].to(top)))
    if gt_particles is not None:
        positions = result.state.positions
        gt = gt_particles.to(positions)
        if gt.shape == positions.shape:
            row["depth_rmse"] = float(depth_rmse(gt, positions))
            row["depth_rmse_static"] = float(depth_rmse(gt, static_positions))
            row["depth_matching"] = "index"
        elif material is not None:
            row["depth_rmse"] = float(material.depth_rmse(gt, positions))
            # At rest the reconstruction has not moved: the truth against where it started.
            row["depth_rmse_static"] = float(depth_rmse(gt, material.truth_initial))
            row["depth_matching"] = "material"
    return row


def given_light(cfg: Config) -> Light | None:
    """The config's light where its angles are given, None where one is ``auto``."""
    if "auto" in (cfg.light.tilt_deg, cfg.light.slant_deg):
        return None
    return Light.from_config(cfg.light)


def light_metrics(
    estimate: Tensor | None, k: int, light: Light | None, ground_truth: bool
) -> dict[str, float | None]:
    """The stage's light estimate for chunk row ``k`` (tilt and slant, degrees) and, when the input
    has ground truth and the light is given (``light``; None for an ``auto`` one), its angle to
    that light; all None when the stage gives no estimate.

    >>> import torch
    >>> est = torch.tensor([[0.0, 0.0, 1.0]])
    >>> light_metrics(est, 0, Light(45.0, 10.0), True)["light_error_deg"]
    10.0
    """
    if estimate is None:
        return dict.fromkeys(LIGHT_KEYS)
    found = Light.from_direction(estimate[k].detach().double().cpu().tolist())
    return {
        "light_tilt_est_deg": found.tilt_deg,
        "light_slant_est_deg": found.slant_deg,
        "light_error_deg": (round(found.angle_to(light), 6)
                            if ground_truth and light is not None else None),
    }


def light_summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The light estimate over a run's frames: the mean direction's tilt and slant, and the mean
    error (None where there is none)."""
    found = [r for r in rows if r.get("light_tilt_est_deg") is not None]
    if not found:
        return {"light_estimate": None, "light_error_deg_mean": None}
    vec = np.zeros(3)
    for r in found:
        vec += np.asarray(Light(r["light_tilt_est_deg"] % 360.0,
                                r["light_slant_est_deg"]).direction())
    mean = Light.from_direction(vec)
    return {
        "light_estimate": {"tilt_deg": mean.tilt_deg, "slant_deg": mean.slant_deg},
        "light_error_deg_mean": _mean(rows, "light_error_deg"),
    }


def image_metrics(top: TopView | None) -> dict[str, float | None]:
    """PSNR / SSIM of the top view against the frame, without and with the detail, and the
    particle lattice it shows (:func:`torchfluid.metrics.lattice_power_db`); None without a
    top view."""
    if top is None:
        return dict.fromkeys(IMAGE_KEYS)
    comparison = top.comparison
    return {
        "psnr_low": comparison.psnr_low, "psnr_detail": comparison.psnr_detail,
        "ssim_low": comparison.ssim_low, "ssim_detail": comparison.ssim_detail,
        "lattice_power_db": top.lattice_power_db,
    }


def material_match(
    rec: Reconstructor, truth_initial: Tensor | None, static_positions: Tensor
) -> MaterialMatch | None:
    """Eq. 7 by material point when the ground truth has another particle set than the
    reconstruction (built once per run: it depends on the two initial sets only), else None."""
    if truth_initial is None or truth_initial.shape == static_positions.shape:
        return None
    return MaterialMatch.build(
        truth_initial.to(static_positions), static_positions, rec.block.h, rec.solver.box
    )


def _ratio(a: float | None, b: float | None) -> float | None:
    return a / b if a is not None and b else None


def _albedo_range(rows: list[dict[str, Any]]) -> dict[str, Any]:
    albedo = [r["albedo"] for r in rows if r.get("albedo") is not None]
    if not albedo:
        return {}
    return {"albedo_estimated": {"mean": float(np.mean(albedo)), "min": min(albedo),
                                 "max": max(albedo)}}


def _mean(rows: list[dict[str, Any]], key: str) -> float | None:
    values = [r[key] for r in rows if r.get(key) is not None]
    return float(np.mean(values)) if values else None


def _gap_weighted(rows: list[dict[str, Any]]) -> float | None:
    """The frames' ``gap_closed``, each weighted by its gap's power: a frame with next to no gap
    (frame 0 after the fluid's start in its shape) says next to nothing of how the fluid
    follows. Rows without both figures (an older run's, a frame with no gap) or with a
    non-finite one (which metrics.json holds as null, so a resumed run's rows agree) count for
    nothing.

    >>> round(_gap_weighted([{"gap_closed": 0.5, "gap_rmse": 0.002}, {"gap_closed": 1.0,
    ...                      "gap_rmse": 0.001}, {"gap_closed": None, "gap_rmse": 0.0}, {}]), 6)
    0.6
    >>> _gap_weighted([{"gap_closed": float("nan"), "gap_rmse": 0.001}]) is None
    True
    """
    kept = [(c, w * w) for r in rows
            if (c := r.get("gap_closed")) is not None and (w := r.get("gap_rmse")) is not None
            and math.isfinite(c) and math.isfinite(w) and w > 0]
    total = sum(w for _, w in kept)
    return sum(c * w for c, w in kept) / total if total > 0 else None


def summarize(
    rec: Reconstructor, plan: InputPlan, rows: list[dict[str, Any]], target_offset: float,
    still_level: float, settle_seconds: float, threads: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The run's summary from its frames' rows; ``threads`` is the run's thread choice
    (:class:`~torchfluid.runtime.ThreadChoice` as a dict)."""
    surface = _mean(rows, "surface_rmse")
    truth_std = _mean(rows, "truth_std")
    depth = _mean(rows, "depth_rmse")
    static = _mean(rows, "depth_rmse_static")
    seconds = float(sum(r["seconds"] for r in rows))
    quality = quality_counts(rows)
    return {
        "depth_rmse_mean": depth,
        "depth_rmse_rel_width": depth / rec.extent_x if depth is not None else None,
        "depth_rmse_static": static,
        "depth_rmse_gain": static / depth if depth and static is not None else None,
        "depth_matching": rows[-1].get("depth_matching") if rows else None,
        "surface_rmse_mean": surface,
        "surface_rmse_rel": surface / truth_std if surface is not None and truth_std else None,
        "mesh_surface_rmse_mean": _mean(rows, "mesh_surface_rmse"),
        "heightfield_rmse_mean": _mean(rows, "heightfield_rmse"),
        "heightfield_rmse_rel": _ratio(_mean(rows, "heightfield_rmse"), truth_std),
        "photometric_residual_mean": _mean(rows, "photometric_residual"),
        "photometric_residual_fluid_mean": _mean(rows, "photometric_residual_fluid"),
        "photometric_psnr_mean": _mean(rows, "photometric_psnr"),
        "photometric_psnr_fluid_mean": _mean(rows, "photometric_psnr_fluid"),
        "surface_to_target_rmse_mean": _mean(rows, "surface_to_target_rmse"),
        "gap_closed_mean": _gap_weighted(rows),
        "target_alpha_mean": _mean(rows, "target_alpha_mean"),
        "psnr_low_mean": _mean(rows, "psnr_low"),
        "psnr_detail_mean": _mean(rows, "psnr_detail"),
        "ssim_low_mean": _mean(rows, "ssim_low"),
        "ssim_detail_mean": _mean(rows, "ssim_detail"),
        "lattice_power_db_mean": _mean(rows, "lattice_power_db"),
        "seconds_per_frame": seconds / max(len(rows), 1),
        "settle_seconds": settle_seconds,
        **rec.describe(),
        "frames": len(rows),
        "target_offset": target_offset,
        "still_level": still_level,
        "rollbacks": int(sum(r["rollbacks"] for r in rows)),
        "held_frames": quality["held_frames"],
        "overbright_frames": quality["overbright_frames"],
        "noisy_frames": quality["noisy_frames"],
        "sizing": plan.sizing,
        "threads": threads,
        "compiled": plan.compiled.as_dict(),
        "camera": {**plan.camera, **_albedo_range(rows)},
        "light": plan.light,
        **light_summary(rows),
        "warnings": [*plan.warnings, *quality["warnings"], *photometric_warnings(rows)],
    }


def hparams(cfg: Config, rec: Reconstructor) -> dict[str, Any]:
    """The settings logged with the summary in TensorBoard's HPARAMS tab."""
    return {
        "stage": cfg.heightfield.stage,
        "spacing": rec.block.spacing,
        "depth": rec.block.depth,
        "w_a": cfg.guidance.w_a,
        "w_m": cfg.guidance.w_m,
        "w_flow": cfg.guidance.w_flow,
        "dt": rec.schedule.dt,
        "steps_per_frame": rec.schedule.steps_per_frame,
        "light_slant_deg": rec.cfg.light.slant_deg,
        "smoothing": cfg.render.smoothing,
        "device": str(rec.device),
    }


def error_text(row: dict[str, Any]) -> str:
    """The error shown on the progress bar: surface RMSE, or surface to target without truth."""
    err = row["surface_rmse"] if row["surface_rmse"] is not None else row["surface_to_target_rmse"]
    return f"{err:.4f}"

