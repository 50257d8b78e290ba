"""The Reconstructor: frames -> HeightFieldStage -> two_scale -> targets -> guided SPH.

Each stage is swappable through the config (``heightfield.stage``, ``two_scale.*``,
``guidance.*``, ``sph.*``); intermediate results are small frozen dataclasses
(:class:`HeightFields`, :class:`~torchfluid.guidance.TargetParticles`, :class:`FrameResult`,
:class:`ReconstructionState`). The Reconstructor computes every frame; the run package
(:mod:`torchfluid.run`) drives it over an input and writes what it returns.

* :meth:`Reconstructor.for_input` builds it for an input from the input's first chunk: the fluid
  sizing (``fluid.spacing/depth: auto``) reads that chunk's height fields, which the run reuses.
* :meth:`Reconstructor.start` settles the fluid (or takes the truth's settled particles) and
  returns the first :class:`ReconstructionState`.
* :meth:`Reconstructor.reconstruct_frame` takes one frame from there: it decides whether the
  frame can guide the fluid (:mod:`~torchfluid.heightfield.quality`), moves the fluid into frame
  0's shape (and pre-rolls) before frame 0, and runs the guided steps.

Time line. The fluid settles unguided first (``guidance.settle_time``). Video frame ``k`` then
gets ``Psi`` guided steps towards its targets; the state after them is the reconstruction of
frame ``k``. The guided clock starts one frame interval before frame 0, so frame ``k``'s state is
at ``k / fps`` on the video's clock.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from torchfluid.config import Config
from torchfluid.errors import ConfigError
from torchfluid.grid import sample_grid
from torchfluid.guidance.flow import (
    FlowField,
    deadbeat_flow,
    flow_acceleration,
    relaxation_closure,
)
from torchfluid.guidance.fluid import (
    FluidBlock,
    block_from_config,
    check_spacing,
    coarsest_spacing,
    make_solver,
    settle,
)
from torchfluid.guidance.forces import GuidanceForces, GuidanceWeights, guidance_acceleration
from torchfluid.guidance.schedule import FrameSchedule, steps_within
from torchfluid.guidance.sizing import choose_size, surface_speed
from torchfluid.guidance.targets import (
    TargetParticles,
    make_targets,
    target_grid,
    target_grid_shape,
)
from torchfluid.heightfield.learned import estimate_light_learned
from torchfluid.heightfield.light_estimate import LightEstimate, estimate_light
from torchfluid.heightfield.photometric import PhotometricFit, flat_warning, photometric_fit
from torchfluid.heightfield.quality import (
    FrameQuality,
    assess_frames,
    first_noisy_note,
    first_overbright_note,
    is_noisy,
    is_overbright,
    noisy_warning,
    overbright_warning,
)
from torchfluid.heightfield.stage import build_stage, stage_warnings
from torchfluid.heightfield.two_scale import TwoScale
from torchfluid.imaging import ImageModel, Light
from torchfluid.io.source import SourceInfo
from torchfluid.memory import FLUID_ADVICE, MemoryBudget, fluid_bytes
from torchfluid.mesh import MeshProcess, MeshSettings, SurfaceMesh, reconstruct_mesh, top_surface
from torchfluid.render.views import PatchView
from torchfluid.runtime import CompileChoice, choose_compile
from torchfluid.sph import compile_available, compile_cache_warm
from torchfluid.sph.neighbors import NeighborList, minimum_image, neighbor_pairs, wrap_positions
from torchfluid.sph.solver import StepStats, WCSPHSolver, sound_speed, sound_speed_source
from torchfluid.sph.state import FluidState

#: Passes of :meth:`Reconstructor.shape_start`. On a test-set sea (windsea_t250, pentland,
#: ``scripts/testset/score.py --only windsea_t250_s45_linear --spacing-bounds 0.04 0.1``) the
#: first 10 frames' surface went from 0.477 of the truth's std (flat start) to 0.430 / 0.422 /
#: 0.420 after 1 / 2 / 3 passes; each pass is one surface measurement.
SHAPE_PASSES = 3

#: Verlet skin of the fluid-target pair list, in units of h. Every step's guidance forces run over
#: the list's pairs, (1 + skin)^3 of those within h: at 0.15 a Quickstart frame took 1.13x less
#: time than at 0.3 and a sph_tank frame 1.08x, with the same surfaces (docs/BENCHMARKS.md).
PAIR_SKIN = 0.15


@dataclass(frozen=True)
class HeightFields:
    """Height fields of a chunk of frames, (T, 1, H, W) metres relative to the still level, the
    quality of each frame, how well the heights explain the frames, and the wall time the pass
    took per frame.

    Attributes:
        albedo: (T,) each frame's albedo where it was read from the frame (``mean``), or None.
        light: (T, 3) the stage's estimate of the light, unit vectors towards it, or None (a
            stage that does not estimate it).
    """

    heights: Tensor
    low: Tensor
    high: Tensor
    quality: FrameQuality
    photometric: PhotometricFit
    seconds_per_frame: float = 0.0
    albedo: Tensor | None = None
    light: Tensor | None = None


class HeightFieldPass:
    """The first half of the pipeline for a chunk of frames: the height-field stage, the two-scale
    split, the frame quality and the heights' photometric fit.

    Args:
        cfg: the experiment config (``heightfield``, ``two_scale``, the input's camera).
        device: where it runs.
    """

    def __init__(self, cfg: Config, device: torch.device) -> None:
        self.device = device
        self.stage = build_stage(cfg, device)
        self.split = TwoScale.from_config(cfg.two_scale)
        #: the image model the stage assumes (the config's, for a stage without one)
        self.model: ImageModel = getattr(self.stage, "model", None) or ImageModel.from_config(cfg)
        #: what makes the stage unreliable before any frame is seen (a near-overhead light)
        self.warnings = tuple(stage_warnings(cfg))

    @torch.no_grad()
    def __call__(self, frames: Tensor, previous: Tensor | None = None) -> HeightFields:
        """The fields of (T, 1, H, W) ``frames``; ``previous`` is the (1, H, W) frame before them
        (a repeat of it is a dropped frame), or None."""
        start = time.perf_counter()
        frames = frames.to(self.device)
        heights = self.stage(frames)
        parts = self.split(heights)
        quality = assess_frames(frames, heights, previous, self.stage.overbright_fraction(frames),
                                self.model.unlit(frames))
        fit = photometric_fit(frames, heights, self.model)
        albedo = self.model.frame_albedo(frames) if self.model.brightness == "mean" else None
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        seconds = (time.perf_counter() - start) / max(1, frames.shape[0])
        light = getattr(self.stage, "light_estimate", None)
        return HeightFields(heights, parts.low, parts.high, quality, fit, seconds, albedo, light)

    def camera(self) -> dict[str, Any]:
        """The camera the stage assumes, as metrics.json reports it: each value given, or
        ``estimated`` (the albedo in ``mean`` mode, whose per-frame values are in the rows)."""
        m = self.model
        return {
            "brightness": m.brightness, "gamma": m.gamma, "exposure": m.exposure,
            "albedo": "estimated per frame" if m.brightness == "mean" else m.albedo,
            "ambient": m.ambient,
        }


@dataclass(frozen=True)
class InputPlan:
    """What :meth:`Reconstructor.for_input` decided for an input.

    Attributes:
        sizing: how the fluid was sized, in words (``fixed sizes`` when both are given).
        warnings: what makes the input unreliable before any frame is reconstructed.
        first: the height fields of the input's first chunk (reused for its frames).
        camera: the camera the stage assumes (:meth:`HeightFieldPass.camera`).
        light: the light used, given or estimated (:meth:`LightEstimate.describe`).
        compiled: whether the SPH steps go through ``torch.compile``, and why.
    """

    sizing: str
    warnings: tuple[str, ...]
    first: HeightFields
    camera: dict[str, Any]
    light: dict[str, Any]
    compiled: CompileChoice


@dataclass(frozen=True)
class ReconstructionState:
    """Everything the next frame depends on: what a checkpoint saves and a resume restores.

    Attributes:
        fluid: the fluid after the last frame done (after settling when none is).
        static_positions: (N, 3) the settled fluid (the ``depth_rmse_static`` baseline and the
            material points of Eq. 7 when the ground truth has another particle set).
        target_offset: depth of the targets below the height field, measured on the settled
            fluid (:meth:`Reconstructor.covered_depth`).
        still_level: z of the settled fluid's mean surface, the level its heights are reckoned
            from (:meth:`Reconstructor.still_level`): a weakly compressible fluid settles below
            the block's nominal ``fluid.rest_level`` by its compression under its own weight.
        frames_done: frames reconstructed so far (the next frame's index).
        low_previous: (1, H, W) low field of the last frame done (for V_g), or None after a held
            frame.
        frame_previous: (1, H, W) the last input frame (to spot a repeated, dropped frame).
        targets_previous: the targets of the last frame done (held on a bad frame, interpolated
            from), or None.
        fluid_surface: (M,) the surface of ``fluid`` over the target columns as the last frame
            measured it, or None (then measured again). A function of ``fluid``, so a checkpoint
            does not save it: it saves the next frame one surface measurement.
        neighbors: the fluid+boundary neighbour list the last frame's last step handed on,
            valid at ``fluid``'s positions, or None (the next frame builds one). The next frame's
            first step starts from it (:meth:`Reconstructor.advance_frame`) and a checkpoint
            saves it, so a resumed run starts each frame from what the uninterrupted one does.
    """

    fluid: FluidState
    static_positions: Tensor
    target_offset: float
    still_level: float
    frames_done: int = 0
    low_previous: Tensor | None = None
    frame_previous: Tensor | None = None
    targets_previous: TargetParticles | None = None
    fluid_surface: Tensor | None = None
    neighbors: NeighborList | None = None

    def to_payload(self) -> dict[str, Any]:
        """The state as tensors on the CPU and plain types (``torch.save``, weights-only load)."""
        s, t = self.fluid, self.targets_previous
        return {
            "fluid": {
                "positions": _cpu(s.positions), "velocities": _cpu(s.velocities),
                "densities": _cpu(s.densities), "time": float(s.time), "step": int(s.step),
            },
            "static_positions": _cpu(self.static_positions),
            "target_offset": float(self.target_offset),
            "still_level": float(self.still_level),
            "frames_done": int(self.frames_done),
            "low_previous": _cpu(self.low_previous),
            "frame_previous": _cpu(self.frame_previous),
            "targets_previous": None if t is None else {
                "positions": _cpu(t.positions), "velocities": _cpu(t.velocities),
            },
            "neighbors": None if self.neighbors is None else self.neighbors.to_payload(),
        }

    @classmethod
    def from_payload(cls, payload: dict[str, Any], device: torch.device) -> ReconstructionState:
        """The state :meth:`to_payload` saved, its tensors moved to ``device``."""

        def on(x: Tensor | None) -> Tensor | None:
            return None if x is None else x.to(device)

        s, t = payload["fluid"], payload["targets_previous"]
        fluid = FluidState(
            on(s["positions"]), on(s["velocities"]), time=s["time"], step=s["step"],
            densities=on(s["densities"]),
        )
        targets = None if t is None else TargetParticles(on(t["positions"]), on(t["velocities"]))
        return cls(
            fluid=fluid, static_positions=on(payload["static_positions"]),
            target_offset=float(payload["target_offset"]),
            still_level=float(payload["still_level"]), frames_done=int(payload["frames_done"]),
            low_previous=on(payload["low_previous"]), frame_previous=on(payload["frame_previous"]),
            targets_previous=targets,
            neighbors=None if payload["neighbors"] is None
            else NeighborList.from_payload(payload["neighbors"], device),
        )


def _cpu(x: Tensor | None) -> Tensor | None:
    return None if x is None else x.detach().cpu()


@dataclass(frozen=True)
class FrameResult:
    """The reconstruction of one video frame.

    Attributes:
        frame: video frame index.
        state: fluid state at the frame's time.
        targets: the targets that guided it.
        surface: (M,) fluid surface height at the target columns, metres (absolute z).
        forces: the guidance forces at the last guided step (alpha, coverage).
        steps: statistics of the Psi guided steps.
        problem: why the frame could not guide the fluid (its previous targets were held), or
            None.
        trusted: whether its heights were trusted (the interior flow guided the fluid).
        overbright_fraction: its share of over-bright pixels (clipped, or brighter than the
            camera allows), or None (not measured).
        signal_to_noise: its brightness std over sensor noise, or None (not measured).
        notes: what to tell the user about this frame (a held frame, the first over-bright or
            noisy one).
        photometric: how well the fluid's surface (with the high-frequency detail) explains the
            frame (:func:`~torchfluid.heightfield.photometric.photometric_fit`: ``residual``,
            ``psnr``, ``ssim``), or None.
        neighbors: the neighbour list the last step handed on (valid at ``state``), for the
            next frame to start from.
        gap_closed: the share of the frame's gap its surface closed (:func:`gap_closed`; None
            for no gap).
        gap_rmse: that gap's RMS, metres (its mean removed).
    """

    frame: int
    state: FluidState
    targets: TargetParticles
    surface: Tensor
    forces: GuidanceForces | None
    steps: list[StepStats]
    problem: str | None = None
    trusted: bool = True
    overbright_fraction: float | None = None
    signal_to_noise: float | None = None
    notes: tuple[str, ...] = ()
    photometric: dict[str, float] | None = None
    neighbors: NeighborList | None = None
    gap_closed: float | None = None
    gap_rmse: float | None = None


def gap_closed(start: Tensor, want: Tensor, end: Tensor) -> tuple[float | None, float]:
    """The share of the gap ``want - start`` that the surface's move ``end - start`` closed (its
    projection on the gap, both with their means removed: 1 closes it, below 1 lags it, above 1
    overshoots; None for no gap), and the gap's RMS; all (M,) heights at the same columns.

    Example:
        >>> start, want = torch.zeros(4), torch.tensor([0.01, -0.01, 0.01, -0.01])
        >>> share, gap = gap_closed(start, want, 0.5 * want)
        >>> round(share, 6), round(gap, 6)
        (0.5, 0.01)
    """
    gap = (want - start).double()
    move = (end - start).double()
    gap, move = gap - gap.mean(), move - move.mean()
    power = float((gap * gap).sum())
    share = float((move * gap).sum()) / power if power > 0 else None
    return share, math.sqrt(power / max(gap.numel(), 1))


class TargetPairs:
    """Fluid-target pairs within ``h + skin``, reused while nothing moved more than skin / 2.

    The kernel vanishes beyond ``h``, so the extra pairs contribute exactly zero: the forces are
    the same as with a fresh search at every step, at the cost of one search every few steps.

    Args:
        h: kernel support radius.
        skin: extra search distance, metres.
        box: the domain (periodic wrap).
    """

    def __init__(self, h: float, skin: float, box) -> None:
        self.h, self.skin, self.box = h, skin, box
        self._fluid: Tensor | None = None
        self._targets: Tensor | None = None
        self._pairs: tuple[Tensor, Tensor] | None = None
        self.builds = 0

    def __call__(self, fluid: Tensor, targets: Tensor) -> tuple[Tensor, Tensor]:
        if self._pairs is None or self._moved(fluid, targets) > 0.5 * self.skin:
            self._pairs = neighbor_pairs(fluid, targets, self.h + self.skin, box=self.box)
            self._fluid, self._targets = fluid, targets
            self.builds += 1
        return self._pairs

    def _moved(self, fluid: Tensor, targets: Tensor) -> float:
        if fluid.shape != self._fluid.shape or targets.shape != self._targets.shape:
            return math.inf
        df = minimum_image(fluid - self._fluid, self.box).norm(dim=1).max()
        dt = (targets - self._targets).norm(dim=1).max()
        return float(df + dt)


def guidance_hook(
    targets: TargetParticles, weights: GuidanceWeights, solver: WCSPHSolver, pairs: TargetPairs,
    record: list, flow: FlowField | None = None,
):
    """The solver's external acceleration for one set of targets (Eq. 2-4), plus the relaxation
    towards the interior ``flow`` at ``weights.w_flow`` when one is given.

    The last :class:`GuidanceForces` replaces the content of ``record`` (alpha/coverage metrics).
    """

    def external(state: FluidState, densities: Tensor) -> Tensor:
        forces = guidance_acceleration(
            state.positions, state.velocities, densities, solver.mass, targets,
            pairs(state.positions, targets.positions), weights, box=solver.box,
        )
        record[:] = [forces]
        if flow is None:
            return forces.acceleration
        return forces.acceleration + flow_acceleration(
            state.velocities, flow.sample(state.positions), weights.w_flow, weights.implicit_dt
        )

    return external


def resolve_light(cfg: Config, frames: Tensor) -> tuple[Config, LightEstimate]:
    """``cfg`` with its ``auto`` light angles estimated from ``frames`` (the input's first chunk:
    :func:`~torchfluid.heightfield.light_estimate.estimate_light`, or with ``light.estimator:
    learned`` :func:`~torchfluid.heightfield.learned.estimate_light_learned`), and the light
    used.

    Raises:
        ConfigError: ``light.slant_deg: auto`` without the camera's albedo (classical).
        UserError: ``light.estimator: learned`` with a checkpoint that cannot estimate the light.
    """
    tilt, slant = cfg.light.tilt_deg, cfg.light.slant_deg
    if tilt != "auto" and slant != "auto":
        light = Light.from_config(cfg.light)
        return cfg, LightEstimate(light, False, False, 0.0, 0.0, "given", estimator="given")
    known = replace(cfg, light=replace(cfg.light, tilt_deg=0.0 if tilt == "auto" else tilt,
                                       slant_deg=45.0 if slant == "auto" else slant))
    given_tilt = None if tilt == "auto" else float(tilt)
    given_slant = None if slant == "auto" else float(slant)
    model = ImageModel.from_config(known)
    # with the albedo given the mean brightness fixes the slant far better than the network does,
    # and an absolute reflectance read at a wrong slant is a wrong plane: the network is asked
    # for the tilt, and for the slant only without the albedo
    if cfg.light.estimator == "learned" and (given_tilt is None or not model.absolute):
        learned = replace(known, heightfield=replace(known.heightfield, stage="learned",
                                                     light_input="estimate"))
        stage = build_stage(learned, frames.device)
        estimate = estimate_light_learned(frames, stage, given_tilt, given_slant)
        if model.absolute and given_slant is None:
            from_mean = estimate_light(frames, model, estimate.light.tilt_deg, None)
            estimate = replace(from_mean, tilt_estimated=estimate.tilt_estimated,
                               tilt_uncertainty_deg=estimate.tilt_uncertainty_deg,
                               tilt_side=estimate.tilt_side,
                               estimator="learned (the slant from the mean brightness)")
    else:
        try:
            estimate = estimate_light(frames, model, given_tilt, given_slant)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
    resolved = replace(cfg, light=replace(cfg.light, tilt_deg=estimate.light.tilt_deg,
                                          slant_deg=estimate.light.slant_deg))
    return resolved, estimate


def light_warnings(estimate: LightEstimate, tolerance_deg: float = 5.0) -> list[str]:
    """What is uncertain about an estimated light."""
    warnings = []
    if estimate.tilt_estimated:
        warnings.append(
            f"light.tilt_deg estimated as {estimate.light.tilt_deg:.1f} deg: a Lambertian image "
            "is the same under this tilt and the opposite one with the heights inverted, and the "
            f"side was chosen by {estimate.tilt_side}; give light.tilt_deg if you know the side"
        )
        if estimate.tilt_uncertainty_deg > tolerance_deg:
            warnings.append(
                f"light.tilt_deg is poorly determined by these frames (+-"
                f"{estimate.tilt_uncertainty_deg:.0f} deg): waves from a narrow range of "
                "directions show the light only along themselves; give light.tilt_deg"
            )
    if estimate.slant_estimated and estimate.slant_uncertainty_deg > tolerance_deg:
        warnings.append(
            f"light.slant_deg estimated as {estimate.light.slant_deg:.1f} deg varies by +-"
            f"{estimate.slant_uncertainty_deg:.0f} deg between frames"
        )
    if estimate.estimator.startswith("learned") and (estimate.tilt_estimated
                                                     or estimate.slant_estimated):
        warnings.append(
            "the light was estimated by the learned stage's network (light.estimator: learned): "
            "its uncertainty is the spread between frames only, not the network's own error "
            "(docs/learned.md has it measured); give the angles you know"
        )
    return warnings


#: ``guidance.dt: auto`` and the settle: the largest acoustic Courant number ``c dt / h'`` of a
#: step. The guided stability maps (docs/BENCHMARKS.md "Stability maps") hold every cell up to
#: 64x the paper's weights stable at 1.1 at the fall speed's sound, and every one up to 16x at 1.6
#: at a guided fluid's softer sound; none is usable from 2.2 (3.2 at the softer sound) on. The dam
#: break's edge is 1.6-3.2.
GUIDED_COURANT = 1.1


def acoustic_step(cfg: Config, block: FluidBlock) -> float:
    """The longest step of ``block`` with ``c dt / h'`` at most :data:`GUIDED_COURANT`, s."""
    h_prime = 0.5 * cfg.sph.smoothing_ratio * block.spacing
    return GUIDED_COURANT * h_prime / sound_speed(cfg.sph, block.depth, block.flow_speed)


def frame_schedule(cfg: Config, fps: float, block: FluidBlock) -> FrameSchedule:
    """The guided steps per frame of ``block`` in a video at ``fps``: ``guidance.dt``, or for
    ``auto`` the fewest steps of at most :func:`acoustic_step`.

    Example:
        >>> from torchfluid.config import load_config
        >>> cfg = load_config(None, ["guidance.dt=auto"])
        >>> block = FluidBlock.fit(1.0, 1.0, 0.05, 0.2, 0.0, 2.0, True)
        >>> frame_schedule(cfg, 25.0, block).steps_per_frame  # c = 19.8 m/s, h' = 0.05 m
        15
        >>> guided = replace(block, flow_speed=0.26)  # c = 10 sqrt(g H) = 14.0 m/s
        >>> frame_schedule(cfg, 25.0, guided).steps_per_frame
        11
    """
    g = cfg.guidance
    if g.dt != "auto":
        return FrameSchedule.from_rates(fps, g.dt, g.interpolate)
    return FrameSchedule.within(fps, acoustic_step(cfg, block), g.interpolate)


def flow_closure(cfg: Config, schedule: FrameSchedule, w_flow: float) -> float:
    """``guidance.flow_closure``, or for ``auto`` the share of a flow's displacement that
    particles at rest cover while relaxing towards it at ``w_flow`` over a frame's steps
    (:func:`~torchfluid.guidance.flow.relaxation_closure`; 1 with the flow off).

    Example:
        >>> from torchfluid.config import load_config
        >>> cfg = load_config(None, ["guidance.flow_closure=auto"])
        >>> round(flow_closure(cfg, FrameSchedule.from_rates(25.0, 0.04 / 15), 80.0), 3)
        0.705
    """
    closure = cfg.guidance.flow_closure
    if closure != "auto":
        return float(closure)
    if w_flow <= 0:
        return 1.0
    return relaxation_closure(w_flow, schedule.dt, schedule.steps_per_frame)


def settle_step(cfg: Config, block: FluidBlock) -> float | None:
    """The fixed step of the settle: at most ``guidance.settle_dt`` and :func:`acoustic_step`
    (the lattice released under the settle's drag is as stable there as a guided fluid, and
    settles to the same state as at ``sph.cfl``'s adaptive steps); None for DFSPH, whose
    adaptive step is bounded by the flow, not by the speed of sound.

    Example:
        >>> from torchfluid.config import load_config
        >>> block = FluidBlock.fit(1.0, 1.0, 0.05, 0.2, 0.0, 2.0, True)
        >>> round(settle_step(load_config(None), block), 5)  # 91 steps for the 0.25 s settle
        0.00278
    """
    if cfg.sph.solver == "dfsph":
        return None
    return min(cfg.guidance.settle_dt, acoustic_step(cfg, block))


def settle_steps(cfg: Config, block: FluidBlock) -> int:
    """The steps the settle of ``block`` takes (for DFSPH: at its largest step,
    ``guidance.settle_dt``), 0 without a settle; a step the guard halves adds one."""
    g = cfg.guidance
    if g.settle_time <= 0:
        return 0
    step = settle_step(cfg, block)
    return steps_within(g.settle_time, g.settle_dt if step is None else step)


def run_compile_choice(cfg: Config, info: SourceInfo, block: FluidBlock) -> CompileChoice:
    """:func:`~torchfluid.runtime.choose_compile` for a run of ``block`` over the input's frames
    (the settle's steps and the guided steps, at most their ``dt``)."""
    particles = block.particle_count()
    steps = None
    if info.frames is not None:
        schedule = frame_schedule(cfg, info.fps, block)
        steps = settle_steps(cfg, block) + info.frames * schedule.steps_per_frame
    return choose_compile(
        cfg.sph.compile, None if steps is None else steps * particles, compile_cache_warm(),
        compile_available(),
    )


class Reconstructor:
    """Composes the stages for one input (frame size, pixel size, frame rate).

    Args:
        cfg: the experiment config.
        frame_shape: (H, W) of the input frames.
        pixel_size: metres per pixel.
        fps: frame rate of the input.
        device: where everything runs.
        block: the fluid block (default: from ``cfg.fluid`` under the whole patch; both sizes
            must then be given in metres).
        fields: the height-field pass (default: built from ``cfg``).
    """

    def __init__(
        self,
        cfg: Config,
        frame_shape: tuple[int, int],
        pixel_size: float,
        fps: float,
        device: torch.device,
        block: FluidBlock | None = None,
        fields: HeightFieldPass | None = None,
    ) -> None:
        self.cfg = cfg
        self.device = device
        self.frame_shape = (int(frame_shape[0]), int(frame_shape[1]))
        self.pixel_size = float(pixel_size)
        self.extent_x = frame_shape[1] * self.pixel_size
        self.extent_y = frame_shape[0] * self.pixel_size
        self.fields = fields or HeightFieldPass(cfg, device)
        self.block = block or block_from_config(cfg, self.extent_x, self.extent_y, PAIR_SKIN)
        b = self.block
        self.solver = make_solver(b, cfg, device)
        self.schedule = frame_schedule(cfg, fps, b)
        self.weights = GuidanceWeights.from_paper_units(
            cfg.guidance.w_a, cfg.guidance.w_m, b.h, self.schedule.dt, cfg.guidance.w_flow
        )
        #: the share of the interior flow's displacement a frame's steps cover
        #: (``guidance.flow_closure``)
        self.flow_closure = flow_closure(cfg, self.schedule, self.weights.w_flow)
        self.columns = target_grid(self.extent_x, self.extent_y, b.spacing, device=device)
        #: the (ny, nx) grid the columns form, x fastest
        self.column_shape = target_grid_shape(self.extent_x, self.extent_y, b.spacing)

    @classmethod
    def for_input(
        cls, cfg: Config, info: SourceInfo, first_frames: Tensor, device: torch.device,
        budget: MemoryBudget | None = None, compiled: CompileChoice | None = None,
    ) -> tuple[Reconstructor, InputPlan]:
        """The Reconstructor of an input, sized from its first chunk of frames.

        With ``fluid.spacing`` or ``fluid.depth`` at ``auto`` the block is sized from the
        low-frequency heights of the chunk's usable frames (:mod:`torchfluid.guidance.sizing`);
        a walled tank of given water depth keeps that depth exactly
        (:meth:`~torchfluid.guidance.fluid.FluidBlock.fit`). The chunk's height fields come back
        in the plan, so that no frame goes through the stage twice.

        Args:
            cfg: the experiment config.
            info: the input (:class:`~torchfluid.io.source.SourceInfo`).
            first_frames: (T, 1, H, W) the input's first chunk.
            device: where everything runs.
            budget: the memory the fluid may take (checked before it is allocated), or None.
            compiled: whether the SPH steps are compiled (a resumed run's recorded choice), or
                None to decide it here (:func:`run_compile_choice`).

        Raises:
            ConfigError: an unknown stage, or sizes the config cannot have.
            MemoryPlanError: the fluid would not fit in ``budget``.
        """
        cfg, light = resolve_light(cfg, first_frames)
        fields_pass = HeightFieldPass(cfg, device)
        first = fields_pass(first_frames)
        h, w = info.frame_size
        extent_x, extent_y = w * info.pixel_size, h * info.pixel_size
        usable = torch.tensor([p is None for p in first.quality.problems], device=first.low.device)
        if cfg.fluid.spacing != "auto" and cfg.fluid.depth != "auto":
            block = block_from_config(cfg, extent_x, extent_y, PAIR_SKIN)
            sizing = "fixed sizes"
        else:
            choice = choose_size(cfg.fluid, first.low, info.pixel_size, valid=usable)
            cap = (coarsest_spacing(extent_x, extent_y, cfg.sph, PAIR_SKIN)
                   if cfg.fluid.spacing == "auto" else None)
            block = FluidBlock.fit(
                extent_x, extent_y, choice.spacing, choice.depth,
                cfg.fluid.rest_level, cfg.sph.smoothing_ratio, cfg.sph.periodic,
                keep_depth=not cfg.sph.periodic and cfg.fluid.depth != "auto", max_spacing=cap,
            )
            check_spacing(block, cfg, PAIR_SKIN)  # a given spacing; an auto one is within
            capped = (f"; at most {cap:.4g} m, so that the searches wrap the patch"
                      if cap is not None and choice.spacing > cap else "")
            sizing = (
                f"{choice.reason}{capped} -> tiled: spacing {block.spacing:.4g} m, depth "
                f"{block.depth:.4g} m, {block.particle_count()} particles"
            )
        block = replace(block, flow_speed=surface_speed(first.low, info.fps, usable))
        if budget is not None:
            budget.check(
                fluid_bytes(block.particle_count(), cfg.sph.smoothing_ratio),
                f"{block.particle_count():,} particles at spacing {block.spacing:.4g} m; "
                + FLUID_ADVICE,
            )
        if compiled is None:
            compiled = run_compile_choice(cfg, info, block)
        cfg = replace(cfg, sph=replace(cfg.sph, compile=compiled.enabled))
        rec = cls(cfg, (h, w), info.pixel_size, info.fps, device, block=block, fields=fields_pass)
        warnings = (*fields_pass.warnings, *light_warnings(light))
        return rec, InputPlan(
            sizing, warnings, first, fields_pass.camera(), light.describe(), compiled
        )

    # ------------------------------------------------------------------ a run

    @torch.no_grad()
    def start(self, positions: Tensor | None = None) -> ReconstructionState:
        """The state before frame 0: the block's lattice settled unguided for
        ``guidance.settle_time``, or the already settled ``positions`` of a simulated ground
        truth as they are (so that particles match by index); the target offset and the still
        level are measured on the fluid settled.

        A truth's particles are settled at its own speed of sound, which may be stiffer than
        this fluid's (a free fluid's against a guided one's): this fluid then settles further
        during its first frames, so its levels are measured on a copy settled here."""

        def settled(state: FluidState) -> FluidState:
            return settle(self.solver, state, self.cfg.guidance,
                          dt=settle_step(self.cfg, self.block))

        if positions is None:
            fluid = at_rest = settled(self.solver.initial_state(self.block.lattice(self.device)))
        else:
            fluid = self.solver.initial_state(positions.to(self.device, self.solver.dtype))
            at_rest = settled(fluid)
        offset, level = self.covered_depth(at_rest), self.still_level(at_rest)
        fluid = fluid.replace(time=-self.schedule.frame_interval, step=0, densities=fluid.densities)
        return ReconstructionState(fluid, fluid.positions.clone(), offset, level)

    def height_fields(self, frames: Tensor, previous: Tensor | None = None) -> HeightFields:
        """The height fields of a chunk (:class:`HeightFieldPass`)."""
        return self.fields(frames, previous)

    @torch.no_grad()
    def reconstruct_frame(
        self, state: ReconstructionState, frame: Tensor, fields: HeightFields, k: int
    ) -> tuple[ReconstructionState, FrameResult]:
        """Reconstruct the next frame, ``state.frames_done``: row ``k`` of a chunk's ``frame``s
        and ``fields``.

        A frame that cannot guide the fluid (its quality's ``problem``) keeps the previous
        targets with zero velocity (the flat rest surface when there are none): the fluid coasts
        instead of chasing a height field that is not there. Before frame 0 the fluid is moved
        into its shape (:meth:`shape_start`, unless the frame's heights are not trusted) and
        pre-rolled (:meth:`preroll`). A frame whose heights are not trusted (held, over-bright or
        noisy) guides without the interior flow.

        Returns:
            The state after the frame, and what the frame gave.
        """
        index, quality = state.frames_done, fields.quality
        problem = quality.problems[k]
        if problem is None:
            targets = self.targets(
                fields.low[k], state.low_previous, state.target_offset, state.still_level
            )
        elif state.targets_previous is None:
            targets = self.targets(
                torch.zeros_like(fields.low[k]), None, state.target_offset, state.still_level
            )
        else:
            held = state.targets_previous
            targets = TargetParticles(held.positions, torch.zeros_like(held.velocities))
        trusted = quality.trusted(k)
        fluid = state.fluid
        if index == 0:
            if trusted:
                fluid = self.shape_start(fluid, targets, state.target_offset)
            fluid = self.preroll(fluid, targets)
        own = fluid is state.fluid  # not moved into its shape before frame 0
        result = self.advance_frame(
            fluid, index, targets, state.target_offset, state.targets_previous,
            trust_heights=trusted, surface=state.fluid_surface if own else None,
            neighbors=state.neighbors if own else None,
        )
        overbright, snr = quality.overbright_fraction(k), quality.snr(k)
        notes = []
        if problem is not None:
            notes.append(f"frame {index}: {problem}; previous targets held")
        fluid = self.pixel_heights(result.surface, state.still_level) + fields.high[k]
        fit = photometric_fit(frame[None], fluid[None], self.fields.model).at(0)
        result = replace(
            result, problem=problem, trusted=trusted, overbright_fraction=overbright,
            signal_to_noise=snr, notes=tuple(notes), photometric=fit,
        )
        after = replace(
            state, fluid=result.state, fluid_surface=result.surface, frames_done=index + 1,
            targets_previous=targets, neighbors=result.neighbors,
            # after a held frame the next one gets V_g = 0 rather than a rate across the gap
            low_previous=fields.low[k] if problem is None else None, frame_previous=frame,
        )
        return after, result

    # ------------------------------------------------------------------ the stages

    def covered_depth(self, fluid: FluidState) -> float:
        """Depth below the fluid surface at which Eq. 3's coverage reaches 1, metres.

        Eq. 3 stops the traction only once a target is covered (coverage 1), which happens about
        a quarter of the support radius below the surface (coverage 0.5): targets placed on the
        height field itself would keep pulling and lift the fluid by that depth. Targets are
        therefore placed this depth below the height field, measured on the settled fluid.
        """
        covered = self.block.surface(
            fluid.positions, self.columns, volumes=self.solver.mass / fluid.densities, level=1.0,
            step=0.125,
        )
        return float((self.surface(fluid) - covered).mean())

    def still_level(self, fluid: FluidState) -> float:
        """z of the mean surface of the settled ``fluid``: the level a height of zero means.

        The fluid can reach no other mean level, since its volume is conserved. It lies below
        the block's nominal top (``fluid.rest_level``) by the settling's compression, ``g H /
        (2 c^2)`` of the depth H (0.5 % at a slow guided flow's sound speed, ten times
        ``sqrt(g H)``: :func:`~torchfluid.sph.solver.sound_speed`),
        which is a sizeable share of gentle waves: targets reckoned from the nominal top would
        pull the whole surface up against the fluid's volume, and the surface would be scored
        that much low.
        """
        return float(self.surface(fluid).mean())

    def targets(
        self, low: Tensor, low_previous: Tensor | None, target_offset: float, still_level: float
    ) -> TargetParticles:
        """Targets of a frame from its (1, H, W) low field (and the previous frame's), heights
        above ``still_level``, placed ``target_offset`` below it."""
        prev = None if low_previous is None else low_previous[None]
        return make_targets(
            low[None], prev, self.columns, self.pixel_size,
            still_level - target_offset, self.schedule.frame_interval,
            potential_depth=(
                self.block.depth if self.cfg.guidance.target_velocity == "potential" else None
            ),
            walls=not self.cfg.sph.periodic,
        )

    @torch.no_grad()
    def shape_start(
        self, fluid: FluidState, targets: TargetParticles, target_offset: float
    ) -> FluidState:
        """The settled fluid moved onto frame 0's ``targets`` (``guidance.initial_shape:
        frame``), before the clock starts; ``fluid`` itself under ``flat`` (the paper).

        A flat start leaves frame 0's whole relief to the guidance, and the surface catches up
        over the first frames (on the Quickstart 0.74, 0.52 and 0.42 of the truth's std in frames
        0-2, against 0.38-0.41 after). The particles are instead carried along the linear
        potential flow that closes the gap (:func:`~torchfluid.guidance.flow.deadbeat_flow` over
        a unit interval: its velocity is the displacement). That flow is divergence-free apart
        from its mean rise, which stretches every column alike, so the density is kept to first
        order in the slopes. Each of :data:`SHAPE_PASSES` passes re-measures the surface and
        closes what linear theory left. The velocities are left as settled: frame 0 has no rate
        of its own. No particle leaves the settled fluid's footprint across a wall or goes below
        its lowest layer: the flow's mirror at a wall holds only for waves the fluid resolves.
        """
        if self.cfg.guidance.initial_shape == "flat":
            return fluid
        want = self.target_surface(targets, target_offset)
        positions = fluid.positions
        # the settled footprint along each walled axis, the lowest layer below; the top is free
        walled = ~torch.tensor(self.solver.box.periodic, device=positions.device)
        lower = torch.where(walled, positions.amin(dim=0), -math.inf)
        upper = torch.where(walled, positions.amax(dim=0), math.inf)
        upper[-1] = math.inf
        for _ in range(SHAPE_PASSES):
            displacement = self.gap_flow(want, self.block.surface(positions, self.columns), 1.0)
            moved = positions + displacement.sample(positions)
            positions = wrap_positions(moved, self.solver.box).clamp(lower, upper)
        return fluid.replace(positions=positions)

    @torch.no_grad()
    def preroll(self, fluid: FluidState, targets: TargetParticles) -> FluidState:
        """``guidance.preroll_time`` seconds of guided steps towards ``targets`` held still
        (V_g = 0) under the settling drag, then the clock set back to where it was.

        It pulls the fluid into frame 0's shape by Eq. 2-4 alone, at a rate set by w_a (which
        scales with 1/h: a coarse fluid takes longest), and lets it settle there. After
        :meth:`shape_start` it only settles the moved fluid.
        """
        g = self.cfg.guidance
        if g.preroll_time <= 0:
            return fluid
        held = TargetParticles(targets.positions, torch.zeros_like(targets.velocities))
        pairs = TargetPairs(self.weights.h, PAIR_SKIN * self.weights.h, self.solver.box)
        guide = guidance_hook(held, self.weights, self.solver, pairs, [])
        rolled = settle(self.solver, fluid, g, pull=guide, seconds=g.preroll_time,
                        dt=self.schedule.dt)
        return rolled.replace(time=fluid.time, step=fluid.step)

    def interior_flow(
        self, fluid: FluidState, targets: TargetParticles, target_offset: float,
        surface: Tensor | None = None,
    ) -> FlowField | None:
        """The flow that brings the fluid's surface (``surface``, :meth:`surface` of ``fluid``
        when None) onto ``targets`` in one frame interval
        (:func:`~torchfluid.guidance.flow.deadbeat_flow`), or None when ``guidance.w_flow`` is 0.

        The rate asked is the gap over :attr:`flow_closure` times the interval (1 by default;
        ``auto`` allows for the particles approaching the flow at ``w_flow`` rather than moving
        with it from the frame's start).
        """
        if self.weights.w_flow <= 0:
            return None
        return self.gap_flow(
            self.target_surface(targets, target_offset),
            self.surface(fluid) if surface is None else surface,
            self.flow_closure * self.schedule.frame_interval,
        )

    def gap_flow(self, want: Tensor, surface: Tensor, interval: float) -> FlowField:
        """The potential flow that brings ``surface`` onto ``want`` (both (M,) absolute z at the
        target columns) in ``interval`` seconds, over this fluid's floor and walls."""
        b = self.block
        ny, nx = self.column_shape
        return deadbeat_flow(
            want, surface, self.column_shape, (self.extent_x / nx, self.extent_y / ny), b.floor,
            b.depth, interval, walls=not self.cfg.sph.periodic,
        )

    @torch.no_grad()
    def advance_frame(
        self, fluid: FluidState, frame: int, targets: TargetParticles, target_offset: float,
        previous: TargetParticles | None = None, trust_heights: bool = True,
        surface: Tensor | None = None, neighbors: NeighborList | None = None,
    ) -> FrameResult:
        """Guided steps of ``guidance.dt`` towards ``targets`` until one frame interval has passed:
        Psi steps, or more when the divergence guard had to halve some (the fluid's clock never
        falls behind the video's).

        With ``guidance.interpolate`` the targets move linearly from ``previous`` to ``targets``
        over the interval; otherwise they jump once, at the frame's start (as in the paper).
        ``trust_heights=False`` (targets held for a bad frame, or heights flagged unreliable, as
        over-bright) leaves out the interior flow, which would carry the whole fluid onto them
        within the frame; Eq. 2-4 still act. ``surface`` is :meth:`surface` of ``fluid`` when
        the caller has it (the previous frame's result), else it is measured here.

        The frame's first step starts from ``fluid`` and ``neighbors`` (the list the previous
        frame's last step handed on, :attr:`ReconstructionState.neighbors`; None: a new list),
        every table computed afresh from the two
        (:meth:`~torchfluid.sph.solver.WCSPHSolver.cache_for_list`), and each later step from
        the cache its predecessor handed on. So a frame depends on ``(fluid, neighbors)`` only,
        which a checkpoint holds, and a resumed run computes bit for bit what the uninterrupted
        one does, for one density pass per frame.
        """
        record: list[GuidanceForces] = []
        steps: list[StepStats] = []
        pairs = TargetPairs(self.weights.h, PAIR_SKIN * self.weights.h, self.solver.box)
        surface = self.surface(fluid) if surface is None else surface
        flow = self.interior_flow(fluid, targets, target_offset, surface) if trust_heights else None
        hook = guidance_hook(targets, self.weights, self.solver, pairs, record, flow)
        interval = self.schedule.frame_interval
        state, start = fluid, fluid.time
        cache = None if neighbors is None else self.solver.cache_for_list(fluid, neighbors)
        while state.time - start < interval * (1 - 1e-6):
            dt = min(self.schedule.dt, start + interval - state.time)
            if self.schedule.interpolate and previous is not None:
                weight = self.schedule.target_weight(state.time + dt - start)
                hook = guidance_hook(
                    previous.lerp(targets, weight), self.weights, self.solver, pairs, record, flow
                )
            state, cache, stats = self.solver.step(state, cache, dt, hook)
            steps.append(stats)
        end = self.surface(state)
        closed, gap = gap_closed(surface, self.target_surface(targets, target_offset), end)
        return FrameResult(
            frame, state, targets, end, record[0] if record else None, steps,
            neighbors=None if cache is None else cache.neighbors, gap_closed=closed, gap_rmse=gap,
        )

    def target_surface(self, targets: TargetParticles, target_offset: float) -> Tensor:
        """(M,) the fluid surface height (absolute z) that ``targets`` ask for: the height field
        they were placed ``target_offset`` below."""
        return targets.positions[:, 2] + target_offset

    def surface(self, fluid: FluidState, columns: Tensor | None = None) -> Tensor:
        """Fluid surface height (absolute z) over ``columns`` (default: the target columns),
        measured as the ground truth's (:meth:`~torchfluid.guidance.fluid.FluidBlock.surface`)."""
        return self.block.surface(fluid.positions, self.columns if columns is None else columns)

    def patch_view(self, still_level: float) -> PatchView:
        """What every view of this input's frames needs (:mod:`torchfluid.render.views`), the
        heights reckoned from ``still_level``."""
        cfg = self.cfg
        return PatchView(
            self.pixel_size, (self.extent_x, self.extent_y), still_level,
            cfg.render.radius_scale * self.block.spacing, Light.from_config(cfg.light), cfg.render,
        )

    def pixel_heights(self, surface: Tensor, still_level: float) -> Tensor:
        """(1, H, W) a surface at the target columns (absolute z, (M,)) on the pixel grid,
        relative to ``still_level``: bicubic from the column grid (both cell-centred)."""
        ny, nx = self.column_shape
        grid = (surface - still_level).view(1, 1, ny, nx)
        return F.interpolate(grid, size=self.frame_shape, mode="bicubic", align_corners=False)[0]

    def at_columns(self, field: Tensor) -> Tensor:
        """(M,) a (1, H, W) field on the pixel grid sampled at the target columns."""
        return sample_grid(field[None], self.columns[:, 0], self.columns[:, 1], self.pixel_size)[0]

    # ------------------------------------------------------------------ the surface mesh

    def mesh_settings(self) -> MeshSettings:
        """splashsurf's parameters for this fluid (``mesh.*``; :mod:`torchfluid.mesh`)."""
        b, m = self.block, self.cfg.mesh
        return MeshSettings.for_fluid(b.spacing, b.h, m.iso_level, m.cube_size)

    def surface_mesh(self, fluid: FluidState, process: MeshProcess | None = None) -> SurfaceMesh:
        """The surface mesh of the fluid (open water: cut at the patch's sides, which it
        tiles), made in ``process`` when given (:class:`~torchfluid.mesh.MeshProcess`)."""
        periodic = (self.extent_x, self.extent_y) if self.cfg.sph.periodic else None
        return reconstruct_mesh(fluid.positions, self.mesh_settings(), periodic, process)

    def mesh_surface(self, mesh: SurfaceMesh) -> Tensor:
        """(M,) the height (absolute z) of the mesh's top over the target columns, NaN where no
        face lies above one."""
        ny, nx = self.column_shape
        dx, dy = self.extent_x / nx, self.extent_y / ny
        heights = top_surface(mesh, (0.5 * dx, 0.5 * dy), (dx, dy), (ny, nx))
        return heights.to(self.columns.device)

    # ------------------------------------------------------------------ reporting

    def sound_speed_source(self) -> str:
        """What the solver's speed of sound was taken from, in words
        (:func:`~torchfluid.sph.solver.sound_speed_source`)."""
        return sound_speed_source(self.cfg.sph, self.block.depth, self.block.flow_speed)

    def describe(self) -> dict[str, Any]:
        """The sizes and settings a run reports (plain types)."""
        b = self.block
        return {
            "particles": b.particle_count(), "spacing": b.spacing, "depth": b.depth, "h": b.h,
            "steps_per_frame": self.schedule.steps_per_frame, "dt": self.schedule.dt,
            "sound_speed": self.solver.sound_speed, "flow_speed": b.flow_speed,
            "flow_closure": self.flow_closure,
            "heightfield_stage": self.cfg.heightfield.stage, "device": str(self.device),
        }


def quality_notes(row: dict[str, Any], earlier: list[dict[str, Any]]) -> list[str]:
    """What to print once per run about frame quality: at its first over-bright and its first
    noisy frame.

    Args:
        row: the frame's metrics (``frame``, ``overbright_fraction``, ``signal_to_noise``,
            ``frame_problem``).
        earlier: the rows of the frames before it.
    """
    notes = []
    if _noisy(row) and not any(_noisy(r) for r in earlier):
        notes.append(first_noisy_note(row["frame"], row["signal_to_noise"]))
    if _overbright(row) and not any(_overbright(r) for r in earlier):
        notes.append(first_overbright_note(row["frame"], row["overbright_fraction"]))
    return notes


def photometric_warnings(rows: list[dict[str, Any]]) -> list[str]:
    """The warning when a run's heights explain its frames no better than a flat surface
    (:func:`~torchfluid.heightfield.photometric.flat_warning`), from the rows'
    ``photometric_residual``."""
    residuals = [r["photometric_residual"] for r in rows
                 if r.get("photometric_residual") is not None and not r.get("frame_problem")]
    warning = flat_warning(residuals, "the height fields")
    return [] if warning is None else [warning]


def quality_counts(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Held, over-bright and noisy frames among a run's metrics rows, and their warnings.

    A held frame (``frame_problem``) counts as held only: its heights were not used.
    """
    over = [r["overbright_fraction"] for r in rows if _overbright(r)]
    noisy = [r["signal_to_noise"] for r in rows if _noisy(r)]
    warnings = []
    if over:
        warnings.append(overbright_warning(over, len(rows)))
    if noisy:
        warnings.append(noisy_warning(noisy, len(rows)))
    return {
        "held_frames": sum(1 for r in rows if r.get("frame_problem")),
        "overbright_frames": len(over), "noisy_frames": len(noisy), "warnings": warnings,
    }


def _overbright(row: dict[str, Any]) -> bool:
    return is_overbright(row.get("overbright_fraction")) and not row.get("frame_problem")


def _noisy(row: dict[str, Any]) -> bool:
    return is_noisy(row.get("signal_to_noise")) and not row.get("frame_problem")
