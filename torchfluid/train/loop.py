"""``torchfluid train``: train the learned height-field stage; the model for users' own scripts.

Run directory (``runs/<name>/<timestamp>/`` or ``--out``), written by rank 0 only:

* ``config.yaml`` -- the resolved training config (what ``--resume`` must match);
* ``metrics.json`` -- ``status`` (``in_progress``, ``stopped``, ``interrupted``, ``failed``,
  ``complete``), ``summary`` (the last validation, steps, samples, seconds, processes),
  ``validation`` (every validation) and ``curve`` (the training losses every
  ``output.log_every`` steps);
* ``checkpoints/step_NNNNNN.pt`` -- weights, optimizer, history after ``NNNNNN`` steps (the newest
  ``output.keep_checkpoints``), every ``output.checkpoint_every`` steps, on Ctrl-C and at the end;
* ``learned.pt`` -- the network as a learned-stage checkpoint (``heightfield.checkpoint``), with
  ``trained_on``: the config, the steps and samples, the families trained on and held out, the
  last validation, the time and the machine; rewritten with every checkpoint;
* TensorBoard events: ``loss/*`` (total, shape, scale, light), ``optim/lr``, ``optim/grad_norm``,
  ``speed/samples_per_s``, ``val/rmse_rel/<set>`` (heights under the given light, RMSE after the
  scale-offset fit over the truth's std), ``val/rmse_rel_estimated/<set>`` (under the light
  head's estimate, its side by ``crest_side``), ``val/light_error_deg/<set>``, ``val/summary/*``,
  ``baseline/pentland/<set>`` (the classical stage on the same draws, knowing the camera) and the
  image strips
  ``frames/val/<set>_<i>`` (input | truth | prediction | error, labelled).

Every batch is a function of the seed, the rank and the step (:mod:`torchfluid.train.data`) and
the learning rate of the step alone, so a resumed run (``--resume RUN_DIR``) ends with the same
weights as an uninterrupted one: bit for bit on the CPU.

Distributed data-parallel: under ``torchrun --nproc_per_node=N -m torchfluid train CONFIG`` each
process (rank) draws its own batches (its rank is part of its data seed), gradients are averaged
(gloo on the CPU, nccl on CUDA), and rank 0 alone validates, logs and checkpoints.
"""

from __future__ import annotations

import logging
import math
import os
import platform
import signal
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from torchfluid.config import dump_yaml, to_dict
from torchfluid.errors import UserError, error_line
from torchfluid.heightfield.learned import (
    ARCHITECTURES,
    crest_side,
    light_angle_deg,
    save_learned_checkpoint,
)
from torchfluid.heightfield.pentland import pentland_sfs
from torchfluid.heightfield.sfs_net import LightEstimate, SFSUNet, light_vector
from torchfluid.imaging import ImageModel, Light
from torchfluid.logging import RunLogger
from torchfluid.metrics import fit_heights
from torchfluid.run.loop import RunInterrupted, StopRequest
from torchfluid.run.rundir import RunDirectory
from torchfluid.runtime import resolve_device, seed_everything, write_json, write_torch
from torchfluid.train.config import TrainConfig, arch_kwargs
from torchfluid.train.data import Batch, TrainingData, validation_sets

log = logging.getLogger(__name__)

#: Version of the training checkpoint layout (checked on resume).
TRAIN_CHECKPOINT_FORMAT = "torchfluid.train/1"
#: Softening of the shape's norm in the shape loss (the shape is of order one per pixel).
SHAPE_EPS = 1e-3
#: Floor of the shape loss ``sqrt(2 (1 - corr) + floor^2)``: a finite slope at a perfect fit.
SHAPE_FLOOR = 1e-2
#: Below this slant the tilt means little: its losses are weighted by sin^2 / (sin^2 + this^2).
TILT_WEIGHT_SIN = math.sin(math.radians(3.0))


# --------------------------------------------------------------------------- processes


@dataclass(frozen=True)
class Processes:
    """This process's place in a (distributed) run."""

    rank: int = 0
    world: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world > 1


def _processes(device_name: str) -> Processes:
    """Rank, world size and device from torchrun's environment (one process without it); joins
    the process group (gloo on the CPU, nccl on CUDA)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    device = resolve_device(device_name)
    if world <= 1:
        return Processes(0, 1, device)
    import torch.distributed as dist

    if device.type == "cuda":
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return Processes(rank, world, device)


def _any(flag: bool, procs: Processes) -> bool:
    """Whether ``flag`` holds on any process (every process gets the same answer)."""
    if not procs.distributed:
        return flag
    import torch.distributed as dist

    t = torch.tensor([1.0 if flag else 0.0], device=procs.device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item() > 0)


# --------------------------------------------------------------------------- model and losses


class TrainStep(nn.Module):
    """The network's training forward (what DDP wraps): the light head's estimate and the heights
    under the true light, or under the estimate's axis and slant with the true sign."""

    def __init__(self, net: SFSUNet) -> None:
        super().__init__()
        self.net = net

    def forward(
        self, frames: torch.Tensor, light: torch.Tensor, use_estimate: bool
    ) -> tuple[torch.Tensor, torch.Tensor, LightEstimate | None]:
        est = self.net.estimate_light(frames) if self.net.light_head is not None else None
        light_in = light
        if use_estimate and est is not None:
            light_in = signed_estimate(est, light).detach()
        shape, log_scale = self.net.shape_and_scale(frames, light_in)
        return shape, log_scale, est


def signed_estimate(est: LightEstimate, truth: torch.Tensor) -> torch.Tensor:
    """(B, 3) the estimate's axis and slant, its sign taken from the true light ``truth``."""
    axis = 0.5 * torch.atan2(est.axis[:, 1], est.axis[:, 0])
    true_tilt = torch.atan2(truth[:, 1], truth[:, 0])
    flip = torch.cos(true_tilt - axis) < 0
    return light_vector(axis + math.pi * flip.to(axis.dtype), est.slant)


def height_losses(
    shape: torch.Tensor, truth: torch.Tensor, log_scale: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample shape loss and log-scale loss of the heights ``exp(log_scale) * shape``
    (``log_scale`` None: 0) against ``truth``.

    The shape loss is ``sqrt(2 (1 - corr))``, the distance between the two surfaces normalized
    to unit norm: blind to scale and offset as the metric's fit is, close to the metric
    (``sqrt(1 - corr^2)``) where the estimate is good, and still pulling a surface with the sign
    wrong. Its slope grows as the error shrinks, so good samples are refined rather than drowned
    by hopeless ones (a light straight overhead). The log-scale loss is
    ``(log std(heights) - log std(truth))^2``.

    >>> t = torch.randn(2, 1, 8, 8)
    >>> [round(float(v.max()), 4) for v in height_losses(3 * t + 1, t)]
    [0.01, 1.2069]
    """
    n = shape[0].numel()
    p = (shape - shape.mean(dim=(-2, -1), keepdim=True)).flatten(1)
    t = (truth - truth.mean(dim=(-2, -1), keepdim=True)).flatten(1)
    # the shape is of order one per pixel; a frame without contrast gives a shape of zero, whose
    # softened norm keeps its gradient bounded
    pn = torch.sqrt((p * p).sum(dim=1) + n * SHAPE_EPS**2)
    tn = t.norm(dim=1).clamp(min=1e-12)
    corr = ((p / pn[:, None]) * (t / tn[:, None])).sum(dim=1)
    log_std = torch.log(pn / n**0.5)
    if log_scale is not None:
        log_std = log_std + log_scale
    shape_loss = torch.sqrt(2.0 * (1.0 - corr).clamp(min=0.0) + SHAPE_FLOOR**2)
    return shape_loss, (log_std - torch.log(tn / n**0.5)) ** 2


def light_losses(est: LightEstimate, truth: torch.Tensor) -> torch.Tensor:
    """Per-sample loss of the light head: axis (doubled tilt) and sign weighted by how oblique
    the light is, plus the slant (radians, times 10)."""
    tilt = torch.atan2(truth[:, 1], truth[:, 0])
    slant = torch.acos(truth[:, 2].clamp(-1.0, 1.0))
    sin2 = torch.sin(slant) ** 2
    weight = sin2 / (sin2 + TILT_WEIGHT_SIN**2)
    target = torch.stack([torch.cos(2 * tilt), torch.sin(2 * tilt)], dim=1)
    axis = ((est.axis - target) ** 2).sum(dim=1)
    axis_tilt = 0.5 * torch.atan2(est.axis[:, 1], est.axis[:, 0]).detach()
    label = (torch.cos(tilt - axis_tilt) > 0).to(est.sign_logit.dtype)
    sign = F.binary_cross_entropy_with_logits(est.sign_logit, label, reduction="none")
    return weight * (axis + sign) + 10.0 * (est.slant - slant) ** 2


def lr_at(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up to ``optim.lr``, then a cosine decay to ``optim.min_lr * lr``.

    >>> from torchfluid.train.config import load_train_config
    >>> cfg = load_train_config(None, ["optim.steps=100", "optim.warmup=10"])
    >>> round(lr_at(0, cfg) / cfg.optim.lr, 3), round(lr_at(10, cfg) / cfg.optim.lr, 3)
    (0.1, 1.0)
    """
    o = cfg.optim
    if step < o.warmup:
        return o.lr * (step + 1) / o.warmup
    span = max(1, o.steps - o.warmup)
    t = min(1.0, (step - o.warmup) / span)
    return o.lr * (o.min_lr + (1 - o.min_lr) * 0.5 * (1 + math.cos(math.pi * t)))


# --------------------------------------------------------------------------- validation


def rmse_rel(z: torch.Tensor, truth: torch.Tensor) -> float:
    """The bench's measure: mean RMSE after the scale-offset fit over the truth's mean std."""
    fit = fit_heights(z, truth)
    return float(fit.rmse.mean() / fit.truth_std.mean().clamp(min=1e-12))


def pentland_baseline(batch: Batch) -> float:
    """``rmse_rel`` of the ``pentland`` stage knowing the light and the camera (albedo 0.8,
    ambient 0.1, as the validation renders), middle frames."""
    k = batch.frames.shape[1]
    out = []
    for i in range(batch.frames.shape[0]):
        light = Light.from_direction(batch.light[i].tolist())
        model = ImageModel(light, 1.0, albedo=0.8, ambient=0.1, brightness="shading")
        frame = batch.frames[i : i + 1, k // 2 : k // 2 + 1]
        out.append(pentland_sfs(model.reflectance(frame), light))
    return rmse_rel(torch.cat(out), batch.heights)


@torch.no_grad()
def validate(net: SFSUNet, sets: dict[str, Batch], device: torch.device) -> dict[str, Any]:
    """Per set: ``rmse_rel`` under the given light and under the light head's estimate (per
    frame, its side by :func:`~torchfluid.heightfield.learned.crest_side`), the light error
    (degrees, and the axis error modulo 180 deg); and their means and worst over the sets."""
    net.eval()
    per: dict[str, dict[str, float | None]] = {}
    for name, batch in sets.items():
        b = batch.to(device)
        z = net.heights(b.frames, b.light)
        row: dict[str, float | None] = {"rmse_rel": rmse_rel(z, b.heights),
                                        "rmse_rel_estimated": None, "light_error_deg": None,
                                        "light_axis_error_deg": None}
        if net.light_head is not None:
            direction, z_est = crest_side(net, b.frames, net.estimate_light(b.frames).direction(),
                                          pooled=False)
            row["rmse_rel_estimated"] = rmse_rel(z_est, b.heights)
            err = light_angle_deg(direction, b.light)
            flipped = direction * direction.new_tensor([-1.0, -1.0, 1.0])
            axis_err = torch.minimum(err, light_angle_deg(flipped, b.light))
            row["light_error_deg"] = float(err.mean())
            row["light_axis_error_deg"] = float(axis_err.mean())
        per[name] = row
    net.train()
    summary: dict[str, Any] = {}
    for key in ("rmse_rel", "rmse_rel_estimated", "light_error_deg", "light_axis_error_deg"):
        values = [r[key] for r in per.values() if r[key] is not None]
        if values:
            summary[f"{key}_mean"] = float(np.mean(values))
            summary[f"{key}_worst"] = float(np.max(values))
    return {"sets": per, **summary}


def strip_figure(frame: torch.Tensor, truth: torch.Tensor, pred: torch.Tensor, title: str):
    """A matplotlib figure: input | truth | prediction (scale-offset fitted) | error, labelled."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fit = fit_heights(pred[None], truth[None])
    p = pred - pred.mean()
    fitted = float(fit.scale[0]) * p + truth.mean()
    err = truth - fitted
    lim = float(truth.abs().max())
    fig = Figure(figsize=(10, 2.9))
    axes = fig.subplots(1, 4)
    panels = [
        (frame, "input frame", "gray", None),
        (truth, "truth (px)", "coolwarm", lim),
        (fitted, "prediction, fitted (px)", "coolwarm", lim),
        (err, f"error (rms {float(fit.rmse[0]) / max(float(fit.truth_std[0]), 1e-12):.2f} std)",
         "coolwarm", lim),
    ]
    for ax, (img, label, cmap, v) in zip(axes, panels, strict=True):
        kw = {"vmin": -v, "vmax": v} if v else {}
        ax.imshow(img[0].detach().cpu().numpy(), cmap=cmap, **kw)
        ax.set_title(label, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return fig


# --------------------------------------------------------------------------- checkpoints


def _checkpoint_dir(run_dir: Path) -> Path:
    return run_dir / "checkpoints"


def train_checkpoints(run_dir: str | Path) -> list[Path]:
    """The run's training checkpoints, oldest first."""
    folder = _checkpoint_dir(Path(run_dir))
    return sorted(folder.glob("step_*.pt")) if folder.is_dir() else []


def _save_checkpoint(run_dir: Path, payload: dict[str, Any], keep: int) -> Path:
    path = _checkpoint_dir(run_dir) / f"step_{payload['step']:06d}.pt"
    write_torch(path, {"format": TRAIN_CHECKPOINT_FORMAT, **payload})
    for old in train_checkpoints(run_dir)[:-keep]:
        old.unlink(missing_ok=True)
    return path


def _load_latest(run_dir: Path) -> dict[str, Any] | None:
    for path in reversed(train_checkpoints(run_dir)):
        try:
            payload = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001 (a truncated file: take the one before)
            reason = (error_line(exc) if isinstance(exc, OSError)
                      else f"damaged or not a torch.save file: {type(exc).__name__}")
            log.warning("cannot read %s (%s); skipping it", path, reason)
            continue
        if not isinstance(payload, dict) or payload.get("format") != TRAIN_CHECKPOINT_FORMAT:
            raise UserError(f"{path} is not a training checkpoint of {TRAIN_CHECKPOINT_FORMAT}")
        return payload
    return None


def _holds_run(run_dir: Path) -> bool:
    return bool(train_checkpoints(run_dir)) or (run_dir / "metrics.json").exists()


# --------------------------------------------------------------------------- the run


@dataclass
class _State:
    step: int = 0
    seconds: float = 0.0
    history: list | None = None
    curve: list | None = None


class _Trainer:
    """One process's training run (rank 0 also writes the run directory)."""

    def __init__(self, cfg: TrainConfig, procs: Processes, run_dir: Path | None) -> None:
        self.cfg = cfg
        self.procs = procs
        self.run_dir = run_dir
        self.net = ARCHITECTURES[cfg.model.arch](**arch_kwargs(cfg.model)).to(procs.device)
        self.step_module: nn.Module = TrainStep(self.net)
        if procs.distributed:
            from torch.nn.parallel import DistributedDataParallel

            ids = [procs.device.index] if procs.device.type == "cuda" else None
            self.step_module = DistributedDataParallel(self.step_module, device_ids=ids)
        self.opt = torch.optim.AdamW(self.net.parameters(), lr=cfg.optim.lr,
                                     weight_decay=cfg.optim.weight_decay)
        self.data = TrainingData(cfg.data, cfg.model.frames, cfg.seed)
        self.state = _State(history=[], curve=[])
        self.logger: RunLogger | None = None
        self.val_sets: dict[str, Batch] | None = None
        self.baseline: dict[str, float] = {}

    # -- state

    def restore(self, payload: dict[str, Any]) -> None:
        self.net.load_state_dict(payload["model"])
        self.opt.load_state_dict(payload["optimizer"])
        self.state = _State(int(payload["step"]), float(payload["seconds"]),
                            list(payload["history"]), list(payload["curve"]))

    def open_logger(self) -> None:
        """TensorBoard (rank 0): a session from the current step on, so that a resume drops the
        first run's events after its checkpoint."""
        if self.procs.main and self.run_dir is not None:
            self.logger = RunLogger(self.run_dir, purge_step=self.state.step)

    def payload(self) -> dict[str, Any]:
        return {
            "step": self.state.step, "seconds": self.state.seconds,
            "model": {k: v.detach().cpu() for k, v in self.net.state_dict().items()},
            "optimizer": self.opt.state_dict(), "history": self.state.history,
            "curve": self.state.curve, "config": to_dict(self.cfg),
            "world_size": self.procs.world,
        }

    # -- one step

    def train_step(self, step: int) -> dict[str, float]:
        cfg = self.cfg
        batch = self.data.batch(step, self.procs.rank).to(self.procs.device)
        use_est = bool(step >= cfg.optim.estimated_light_from * cfg.optim.steps
                       and np.random.default_rng([cfg.seed, 7, step]).uniform()
                       < cfg.optim.estimated_light_share)
        for group in self.opt.param_groups:
            group["lr"] = lr_at(step, cfg)
        out, log_scale, est = self.step_module(batch.frames, batch.light, use_est)
        shape, scale = height_losses(out, batch.heights, log_scale)
        loss = shape.mean() + cfg.optim.scale_weight * scale.mean()
        light = torch.zeros(())
        if est is not None:
            light = light_losses(est, batch.light).mean()
            loss = loss + cfg.optim.light_weight * light
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        clip = cfg.optim.grad_clip if cfg.optim.grad_clip > 0 else math.inf
        # the height network and the light head are clipped apart: neither's gradient starves
        # the other's
        head = self.net.light_head
        head_ids = {id(p) for p in head.parameters()} if head is not None else set()
        body = [p for p in self.net.parameters() if id(p) not in head_ids]
        norm = torch.nn.utils.clip_grad_norm_(body, clip)
        norms = [float(norm)]
        if head is not None:
            norms.append(float(torch.nn.utils.clip_grad_norm_(head.parameters(), clip)))
        # the gradients are averaged over the ranks: all stop at the same step, weights unspoilt
        if not all(math.isfinite(n) for n in norms):
            raise UserError(
                f"training diverged at step {step}: the loss is {float(loss.detach()):.3g} and "
                f"its gradients are not finite; lower optim.lr (now {cfg.optim.lr:g})"
            )
        self.opt.step()
        return {"total": float(loss.detach()), "shape": float(shape.detach().mean()),
                "scale": float(scale.detach().mean()),
                "light": float(light.detach()), "grad_norm": float(norm), "lr": lr_at(step, cfg)}

    # -- rank 0's outputs

    def validation(self) -> dict[str, Any]:
        cfg = self.cfg
        if self.val_sets is None:
            self.val_sets = validation_sets(cfg)
            self.baseline = {name: pentland_baseline(b) for name, b in self.val_sets.items()}
            if self.logger is not None:
                self.logger.scalars("baseline/pentland", self.baseline, 0)
        t0 = time.perf_counter()
        result = validate(self.net, self.val_sets, self.procs.device)
        result = {"step": self.state.step, **result,
                  "seconds": time.perf_counter() - t0,
                  "pentland": dict(self.baseline)}
        if self.logger is not None:
            step = self.state.step
            for key in ("rmse_rel", "rmse_rel_estimated", "light_error_deg",
                        "light_axis_error_deg"):
                self.logger.scalars(f"val/{key}",
                                    {n: r[key] for n, r in result["sets"].items()}, step)
            self.logger.scalars("val/summary", {k: v for k, v in result.items()
                                                if k.endswith(("_mean", "_worst"))}, step)
            self._images(step)
        return result

    @torch.no_grad()
    def _images(self, step: int) -> None:
        n = self.cfg.output.images
        if not n or self.val_sets is None:
            return
        self.net.eval()
        k = self.cfg.model.frames
        for name, batch in self.val_sets.items():
            b = batch.to(self.procs.device)
            z = self.net.heights(b.frames[:n], b.light[:n])
            for i in range(min(n, z.shape[0])):
                light = Light.from_direction(b.light[i].tolist())
                title = (f"{name} #{i}, step {step}, light tilt {light.tilt_deg:.0f} slant "
                         f"{light.slant_deg:.0f} deg (given)")
                fig = strip_figure(b.frames[i, k // 2 : k // 2 + 1], b.heights[i], z[i], title)
                self.logger.figure(f"val/{name.replace(':', '_')}_{i}", fig, step)
        self.net.train()

    def write(self, status: str, error: str | None = None) -> None:
        """metrics.json, the checkpoint and learned.pt (rank 0)."""
        if self.run_dir is None:
            return
        cfg = self.cfg
        last = self.state.history[-1] if self.state.history else None
        summary = self.summary(last)
        data: dict[str, Any] = {"status": status}
        if error is not None:
            data["error"] = error
        write_json(self.run_dir / "metrics.json", {
            **data, "summary": summary, "validation": self.state.history,
            "curve": self.state.curve,
        })
        if status == "failed":
            return
        _save_checkpoint(self.run_dir, self.payload(), cfg.output.keep_checkpoints)
        save_learned_checkpoint(self.run_dir / "learned.pt", self.net, cfg.model.arch,
                                arch_kwargs(cfg.model), self.trained_on(summary))

    def summary(self, last: dict[str, Any] | None) -> dict[str, Any]:
        cfg = self.cfg
        steps = self.state.step
        return {
            "steps": steps, "steps_total": cfg.optim.steps,
            "samples": steps * cfg.data.batch_size * self.procs.world,
            "processes": self.procs.world, "device": str(self.procs.device),
            "seconds": self.state.seconds,
            "samples_per_second": (steps * cfg.data.batch_size * self.procs.world
                                   / max(self.state.seconds, 1e-9)),
            "threads": torch.get_num_threads(),
            "parameters": sum(p.numel() for p in self.net.parameters()),
            "validation": None if last is None else {
                k: v for k, v in last.items() if k != "sets"
            },
            "validation_sets": None if last is None else last["sets"],
        }

    def trained_on(self, summary: dict[str, Any]) -> dict[str, Any]:
        cfg = self.cfg
        return {
            "config": to_dict(cfg),
            "families": list(cfg.data.families),
            "held_out_families": list(cfg.validation.families),
            "steps": summary["steps"], "samples": summary["samples"],
            "processes": summary["processes"], "seconds": summary["seconds"],
            "validation": summary["validation"],
            "validation_sets": summary["validation_sets"],
            "machine": f"{platform.processor() or platform.machine()}, "
                       f"{os.cpu_count()} cores, torch {torch.__version__}, "
                       f"{torch.get_num_threads()} threads, {self.procs.device}",
            "saved": datetime.now().isoformat(timespec="seconds"),
        }

    def log_step(self, step: int, losses: dict[str, float], rate: float) -> None:
        self.state.curve.append({"step": step, **losses})
        if self.logger is not None:
            self.logger.scalars("loss", {k: losses[k] for k in ("total", "shape", "scale",
                                                                 "light")}, step)
            self.logger.scalars("optim", {"lr": losses["lr"], "grad_norm": losses["grad_norm"]},
                                step)
            self.logger.scalars("speed", {"samples_per_s": rate}, step)

    def close(self) -> None:
        if self.logger is not None:
            self.logger.close()


def train(
    cfg: TrainConfig, out: str | Path | None = None, *, resume: bool = False,
    progress: bool = True, stop_after: int | None = None,
) -> Path | None:
    """Train the learned height-field stage of ``cfg``; returns the run directory (None on the
    ranks other than 0 of a distributed run).

    Args:
        cfg: the training config.
        out: the run directory (default ``runs/<name>/<timestamp>/``); with ``resume``, the run
            to continue (every rank reads its checkpoint).
        resume: continue ``out`` from its newest readable checkpoint (``cfg`` must equal its
            config.yaml); a complete run is left as it is.
        progress: show the tqdm progress bar (rank 0).
        stop_after: stop (resumable, ``status: stopped``) once this many steps are done.

    Raises:
        RunInterrupted: Ctrl-C or SIGTERM stopped the run after a whole step (checkpointed).
        UserError: a bad config or run directory.
    """
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    procs = _processes(cfg.device)
    seed_everything(cfg.seed)
    directory: RunDirectory | None = None
    if procs.main:
        directory = (RunDirectory.resume(cfg, out) if resume
                     else RunDirectory.create(cfg, out, _holds_run))
    run_dir = directory.path if directory is not None else (Path(out) if out else None)
    trainer: _Trainer | None = None
    status = "failed"
    try:
        trainer = _Trainer(cfg, procs, run_dir if procs.main else None)
        payload = _load_latest(Path(out)) if resume and out is not None else None
        if payload is not None:
            trainer.restore(payload)
            if trainer.state.step >= cfg.optim.steps:
                log.info("%s is complete (%d steps)", run_dir, trainer.state.step)
                return run_dir if procs.main else None
        trainer.open_logger()
        if payload is None and trainer.logger is not None:
            trainer.logger.text("config", f"```yaml\n{dump_yaml(cfg)}```")
        status, signum = _run(trainer, progress, stop_after)
    except BaseException as exc:
        if procs.main and trainer is not None and directory is not None:
            if trainer.state.step > 0:
                trainer.write("failed", error_line(exc))
            elif not resume:
                trainer.close()
                directory.discard()
        raise
    finally:
        if trainer is not None:
            trainer.close()
        if directory is not None:
            directory.close()
    if status == "interrupted":
        raise RunInterrupted(run_dir, trainer.state.step, signum, unit="steps")
    return run_dir if procs.main else None


def _run(trainer: _Trainer, progress: bool, stop_after: int | None) -> tuple[str, int]:
    """Train up to the last step; returns how the loop ended (the status) and the signal that
    stopped it (SIGINT when none did)."""
    cfg, procs, state = trainer.cfg, trainer.procs, trainer.state
    bar = tqdm(total=cfg.optim.steps, initial=state.step, unit="step", desc=cfg.name,
               disable=not (progress and procs.main))
    every = cfg.validation.every
    status = "complete"
    window: list[float] = []
    try:
        with StopRequest() as stop:
            while state.step < cfg.optim.steps:
                t0 = time.perf_counter()
                losses = trainer.train_step(state.step)
                dt = time.perf_counter() - t0
                state.seconds += dt
                state.step += 1
                window = [*window[-19:], dt]
                rate = cfg.data.batch_size * procs.world / (sum(window) / len(window))
                if procs.main and (state.step % cfg.output.log_every == 0 or state.step == 1):
                    trainer.log_step(state.step, losses, rate)
                bar.update(1)
                bar.set_postfix(loss=f"{losses['total']:.3f}", samples_s=f"{rate:.0f}")
                done = state.step >= cfg.optim.steps
                if procs.main and ((every and state.step % every == 0) or done):
                    state.history.append(trainer.validation())
                    bar.set_postfix(loss=f"{losses['total']:.3f}",
                                    val=f"{state.history[-1]['rmse_rel_mean']:.3f}")
                ck = cfg.output.checkpoint_every
                if procs.main and not done and ck and state.step % ck == 0:
                    trainer.write("in_progress")
                if _any(stop.requested, procs):
                    status = "interrupted"
                    break
                if stop_after is not None and state.step >= stop_after and not done:
                    status = "stopped"
                    break
            signum = stop.signum or signal.SIGINT
    finally:
        bar.close()  # before an error's line
    if procs.main:
        trainer.write(status)
    return status, signum
