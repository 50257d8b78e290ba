"""The Reconstructor: the frame schedule, a tiny guided run whose surface follows moving targets,
the target offset, and bad configs."""

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from torchfluid.cli import main
from torchfluid.config import load_config
from torchfluid.errors import ConfigError
from torchfluid.guidance.fluid import block_from_config, settle
from torchfluid.guidance.schedule import FrameSchedule, steps_within
from torchfluid.heightfield.quality import frame_problem, noise_sigma
from torchfluid.pipeline import (
    PAIR_SKIN,
    HeightFieldPass,
    Reconstructor,
    acoustic_step,
    settle_step,
)
from torchfluid.run import reconstruct
from torchfluid.run.summary import frame_metrics
from torchfluid.runtime import read_json
from torchfluid.sph.solver import WCSPHSolver

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"
GENTLE = CONFIG_DIR / "gentle_waves.yaml"
EXTENT = 0.2
PIXELS = 16


def tiny_config(*overrides):
    return load_config(
        None,
        [
            "sph.periodic=true",
            "fluid.spacing=0.025",
            "fluid.depth=0.1",
            "guidance.settle_time=0.15",
            *overrides,
        ],
    )


def standing_wave(amplitude, t, period):
    """low(x, y, t) = A cos(2 pi x / L) sin(2 pi t / period) on the 16 x 16 pixel grid."""
    x = (torch.arange(PIXELS) + 0.5) * (EXTENT / PIXELS)
    row = amplitude * torch.cos(2 * math.pi * x / EXTENT) * math.sin(2 * math.pi * t / period)
    return row.expand(PIXELS, PIXELS)[None].clone()


@pytest.mark.parametrize("fps, dt, steps", [(25.0, 0.001, 40), (30.0, 0.001, 33), (25.0, 0.04, 1)])
def test_schedule_steps_per_frame(fps, dt, steps):
    s = FrameSchedule.from_rates(fps, dt)
    assert s.steps_per_frame == steps
    assert s.dt * s.steps_per_frame == pytest.approx(1 / fps)


def test_schedule_rejects_a_step_longer_than_a_frame():
    with pytest.raises(ConfigError, match="longer than the frame interval"):
        FrameSchedule.from_rates(25.0, 0.05)


def test_interpolation_weights_reach_the_next_frame():
    s = FrameSchedule.from_rates(25.0, 0.01, interpolate=True)
    weights = [s.target_weight((k + 1) * s.dt) for k in range(4)]
    assert weights == pytest.approx([0.25, 0.5, 0.75, 1.0])
    assert FrameSchedule.from_rates(25.0, 0.01).target_weight(0.01) == 1.0


@pytest.mark.slow
def test_a_frame_covers_its_interval_even_when_the_guard_halves_steps(settled):
    """A guided dt of 5 ms (above the stability bound: docs/stability_map.png): the guard
    halves some steps, and those frames take more steps, so the fluid's clock still advances by
    exactly one frame interval per frame. (At 8 ms the block diverges on some CPUs.)"""
    _, start_state = settled
    rec = Reconstructor(tiny_config("guidance.dt=0.005"), (PIXELS, PIXELS), EXTENT / PIXELS,
                        25.0, torch.device("cpu"))
    offset, level = start_state.target_offset, start_state.still_level
    state = rec.solver.initial_state(start_state.fluid.positions)
    rollbacks, previous = 0, None
    for frame in range(10):
        low = standing_wave(0.012, (frame + 1) / 25.0, 0.4)
        start = state.time
        targets = rec.targets(low, previous, offset, level)
        result = rec.advance_frame(state, frame, targets, offset)
        state, previous = result.state, low
        rollbacks += sum(s.rollbacks for s in result.steps)
        assert state.time - start == pytest.approx(0.04, abs=1e-9)
        assert len(result.steps) >= rec.schedule.steps_per_frame == 8
    assert rollbacks > 0


@pytest.fixture(scope="module")
def settled():
    cfg = tiny_config()
    rec = Reconstructor(cfg, (PIXELS, PIXELS), EXTENT / PIXELS, 25.0, torch.device("cpu"))
    return rec, rec.start()


@pytest.mark.slow
def test_settled_block_is_at_rest_at_the_rest_level(settled):
    rec, start = settled
    state = start.fluid
    assert state.velocities.norm(dim=1).max().item() < 0.02
    surface = rec.surface(state)
    # The settled surface sits at the rest level to a few percent of a spacing (compression).
    assert surface.mean().item() == pytest.approx(0.0, abs=0.1 * rec.block.spacing)
    # Eq. 3's coverage reaches 1 about a quarter of h below the surface.
    assert 0.1 * rec.block.h < start.target_offset < 0.6 * rec.block.h


@pytest.mark.parametrize("flow_speed", [None, 0.1])
def test_the_still_level_is_the_rest_level_less_the_hydrostatic_compression(flow_speed):
    """A block 0.4 m deep settles under its own weight: with the Tait fluid's sound speed c its
    density rises by g z / c^2 at depth z, so its surface drops by g H^2 / (2 c^2): 1.0 mm at
    the fall speed's c = 10 sqrt(2 g H), 2.0 mm (H / 200) at a slow guided flow's
    c = 10 sqrt(g H). The measured still level is that drop below the nominal rest level, to the
    surface measurement's rounding on the lattice (the fall speed's drop measures 1.16 mm)."""
    cfg = load_config(None, ["sph.periodic=true", "fluid.spacing=0.05", "fluid.depth=0.4",
                             "guidance.settle_time=0.5"])
    block = replace(block_from_config(cfg, 0.4, 0.4, PAIR_SKIN), flow_speed=flow_speed)
    rec = Reconstructor(cfg, (16, 16), 0.4 / 16, 25.0, torch.device("cpu"), block=block)
    start = rec.start()
    depth, c, g = rec.block.depth, rec.solver.sound_speed, rec.cfg.sph.gravity
    assert c == pytest.approx(10 * math.sqrt((2 if flow_speed is None else 1) * g * depth))
    drop = rec.block.rest_level - start.still_level
    assert drop == pytest.approx(g * depth**2 / (2 * c**2), rel=0.25)
    assert start.still_level == pytest.approx(rec.surface(start.fluid).mean().item())


def test_a_stiffer_truths_particles_start_as_they_are_at_this_fluids_still_level():
    """A truth settled at twice this fluid's speed of sound is compressed a quarter as much: the
    run starts from its particles as they are (matched by index), but reckons heights from the
    level this fluid settles to, g H^2 / 2 (1/c^2 - 1/c_truth^2) below theirs (1.5 mm here)."""
    cfg = load_config(None, ["sph.periodic=true", "fluid.spacing=0.05", "fluid.depth=0.4",
                             "guidance.settle_time=0.5"])
    rec = Reconstructor(cfg, (16, 16), 0.4 / 16, 25.0, torch.device("cpu"))
    c, g, depth = rec.solver.sound_speed, cfg.sph.gravity, rec.block.depth
    stiff = replace(cfg, sph=replace(cfg.sph, sound_speed=2 * c))
    truth = Reconstructor(stiff, (16, 16), 0.4 / 16, 25.0, torch.device("cpu")).start()
    start = rec.start(truth.fluid.positions)
    assert torch.equal(start.fluid.positions, truth.fluid.positions)
    drop = truth.still_level - start.still_level
    assert drop == pytest.approx(g * depth**2 / 2 * (1 / c**2 - 1 / (2 * c) ** 2), rel=0.25)
    assert start.still_level == pytest.approx(rec.start().still_level, abs=1e-4)


@pytest.mark.slow
def test_heights_are_reckoned_from_the_still_level(settled):
    """Flat water asks for the settled fluid's own level and scores zero there, though the
    fluid lies below the nominal rest level (targets reckoned from that level pulled the
    whole surface against the fluid's volume, and the surface was scored that much low)."""
    rec, start = settled
    offset, level = start.target_offset, start.still_level
    flat = torch.zeros(1, PIXELS, PIXELS)
    targets = rec.targets(flat, None, offset, level)
    assert rec.target_surface(targets, offset).mean().item() == pytest.approx(level, abs=1e-7)
    result = rec.advance_frame(start.fluid, 0, targets, offset)
    row = frame_metrics(rec, result, offset, level, flat, flat, None, start.static_positions)
    drop = rec.block.rest_level - level
    assert drop > 2e-4  # 0.36 mm
    assert row["surface_rmse"] < 0.5 * drop
    assert row["surface_to_target_rmse"] < 0.5 * drop


@pytest.mark.slow
def test_the_settle_in_acoustic_steps_matches_the_adaptive_one(settled):
    """The settle's fixed steps (c dt / h' = 1.1) against the solver's adaptive steps at
    sph.cfl = 0.4 from the same lattice: the same rest state, in under half the steps."""
    rec, start = settled
    step = settle_step(rec.cfg, rec.block)
    g = rec.cfg.guidance
    lattice = rec.solver.initial_state(rec.block.lattice())
    adaptive = settle(rec.solver, lattice, g)
    fixed = settle(rec.solver, lattice, g, dt=step)
    assert torch.equal(fixed.positions, start.fluid.positions)  # what a run starts from
    assert fixed.time == pytest.approx(adaptive.time) == g.settle_time
    assert fixed.step == steps_within(g.settle_time, step) < 0.5 * adaptive.step
    assert fixed.velocities.norm(dim=1).max().item() < 0.02
    spacing = rec.block.spacing
    gap = rec.surface(fixed) - rec.surface(adaptive)
    assert gap.abs().max().item() < 0.002 * spacing  # measured 1e-4
    assert (fixed.positions - adaptive.positions).norm(dim=1).max().item() < 0.005 * spacing


class HalvingSolver(WCSPHSolver):
    """A solver whose first step is halved, as its guard halves a step that fails."""

    def __init__(self) -> None:
        super().__init__((0.0, 0.0), (0.1, 0.1), spacing=0.02)
        self.asked = []

    def step(self, state, cache=None, dt=None, external_acceleration=None, **kwargs):
        self.asked.append(dt)
        taken = dt / 2 if len(self.asked) == 1 else dt
        return super().step(state, cache, taken, external_acceleration, **kwargs)


def test_the_settle_makes_up_a_step_the_guard_halved():
    solver = HalvingSolver()
    state = solver.initial_state(solver.lattice((0.0, 0.0), (0.1, 0.04)))
    settled = settle(solver, state, tiny_config().guidance, seconds=0.01, dt=0.0025)
    assert settled.time == pytest.approx(0.01)
    assert solver.asked == pytest.approx([0.0025] * 4 + [0.00125])  # four planned, one more


@pytest.mark.slow
def test_each_frame_takes_psi_steps(settled):
    rec, start = settled
    state, offset, level = start.fluid, start.target_offset, start.still_level
    targets = rec.targets(torch.zeros(1, PIXELS, PIXELS), None, offset, level)
    result = rec.advance_frame(state, 0, targets, offset)
    psi = rec.schedule.steps_per_frame
    assert psi == steps_within(0.04, acoustic_step(rec.cfg, rec.block))  # guidance.dt: auto
    assert len(result.steps) == psi
    assert result.state.time == pytest.approx(state.time + 0.04)
    assert result.state.step == state.step + psi


@pytest.mark.slow
def test_surface_follows_a_moving_standing_wave(settled):
    """Targets rise and fall as a standing wave; the fluid surface must follow them."""
    rec, start = settled
    state, offset, level = start.fluid, start.target_offset, start.still_level
    amplitude, period = 0.012, 0.4  # about half a spacing, 10 frames per period
    previous = None
    errors, signal = [], []
    for frame in range(10):
        low = standing_wave(amplitude, (frame + 1) / 25.0, period)
        targets = rec.targets(low, previous, offset, level)
        result = rec.advance_frame(state, frame, targets, offset)
        state, previous = result.state, low
        goal = rec.target_surface(targets, offset)
        errors.append((result.surface - goal).pow(2).mean().sqrt().item())
        signal.append((goal - goal.mean()).pow(2).mean().sqrt().item())
    # Over the last half period the surface tracks the wave to better than half its rms...
    assert max(errors[5:]) < 0.5 * max(signal)
    # ...and stays stable (no guard rollback, speeds of the order of the wave's).
    assert sum(s.rollbacks for s in result.steps) == 0
    assert state.velocities.norm(dim=1).max().item() < 1.0


@pytest.mark.slow
def test_preroll_starts_the_fluid_in_frame_0s_shape(settled):
    """guidance.preroll_time: held frame-0 targets pull the settled fluid into their shape,
    and the clock is left where it was."""
    settled_rec, start = settled
    rec = Reconstructor(tiny_config("guidance.preroll_time=0.2"), (PIXELS, PIXELS),
                        EXTENT / PIXELS, 25.0, torch.device("cpu"))
    offset, level = start.target_offset, start.still_level
    state = rec.solver.initial_state(start.fluid.positions).replace(time=-0.04, step=0)
    targets = rec.targets(standing_wave(0.012, 0.1, 0.4), None, offset, level)  # its crest
    goal = rec.target_surface(targets, offset)
    before = (rec.surface(state) - goal).pow(2).mean().sqrt().item()
    rolled = rec.preroll(state, targets)
    after = (rec.surface(rolled) - goal).pow(2).mean().sqrt().item()
    assert after < 0.5 * before
    assert (rolled.time, rolled.step) == (state.time, state.step)
    assert rolled.velocities.norm(dim=1).max().item() < 0.1  # held still: V_g = 0 and the drag
    assert settled_rec.preroll(state, targets) is state  # preroll_time 0 (the paper): no-op


@pytest.mark.slow
def test_initial_shape_moves_the_fluid_onto_frame_0_without_compressing_it(settled):
    """guidance.initial_shape: frame carries the settled fluid along the potential flow onto
    frame 0's targets: the surface reaches them, no particle is compressed, and the velocities
    and the clock are left as they were; flat (the paper) leaves the fluid."""
    rec, start = settled
    offset, level = start.target_offset, start.still_level
    state = start.fluid
    targets = rec.targets(standing_wave(0.012, 0.1, 0.4), None, offset, level)  # its crest
    goal = rec.target_surface(targets, offset)
    before = (rec.surface(state) - goal).pow(2).mean().sqrt().item()
    shaped = rec.shape_start(state, targets, offset)
    after = (rec.surface(shaped) - goal).pow(2).mean().sqrt().item()
    assert after < 0.1 * before  # 8.3 mm -> 0.45 mm
    rho0 = rec.solver.rest_density
    densities = [rec.solver.initial_state(s.positions).densities / rho0 for s in (state, shaped)]
    # No particle is pressed beyond the settled fluid's densest (the pressure would kick it):
    # a wave this steep (k A = 0.38 on four layers) reaches 1.0105 against 1.0052.
    assert densities[1].max().item() < densities[0].max().item() + 0.01
    assert torch.equal(shaped.velocities, state.velocities)
    assert (shaped.time, shaped.step) == (state.time, state.step)
    flat = Reconstructor(tiny_config("guidance.initial_shape=flat"), (PIXELS, PIXELS),
                         EXTENT / PIXELS, 25.0, torch.device("cpu"))
    assert flat.shape_start(state, targets, offset) is state


@pytest.mark.slow
def test_initial_shape_keeps_a_walled_fluid_inside_its_tank():
    """A wave of two spacings, too short for the fluid: the flow's mirror at the walls does not
    hold for it, and the shaped particles must still stay in the tank and above its floor."""
    rec = Reconstructor(tiny_config("sph.periodic=false"), (PIXELS, PIXELS), EXTENT / PIXELS,
                        25.0, torch.device("cpu"))
    start = rec.start()
    x = (torch.arange(PIXELS) + 0.5) * (EXTENT / PIXELS)
    low = (0.006 * torch.cos(2 * math.pi * x / 0.05)).expand(PIXELS, PIXELS)[None].clone()
    targets = rec.targets(low, None, start.target_offset, start.still_level)
    shaped = rec.shape_start(start.fluid, targets, start.target_offset)
    assert not torch.equal(shaped.positions, start.fluid.positions)
    assert rec.solver.wall_penetration(shaped.positions).item() == 0.0
    settled = start.fluid.positions
    assert shaped.positions[:, :2].min().item() >= settled[:, :2].min().item()
    assert shaped.positions[:, :2].max().item() <= settled[:, :2].max().item()
    assert shaped.positions[:, 2].min().item() >= settled[:, 2].min().item()


@pytest.mark.slow
def test_a_walled_patch_that_is_not_square_stays_in_its_tank():
    """16 x 27 px: the spacing divides the short side only and the long one takes 12 stretched
    columns; the fluid settles and follows a few frames of a wave inside its tank (with a hole in
    the floor by the far wall it diverged in the settle: particles crossed a wall)."""
    width = 27
    rec = Reconstructor(tiny_config("sph.periodic=false", "fluid.spacing=0.0286"),
                        (PIXELS, width), EXTENT / PIXELS, 25.0, torch.device("cpu"))
    assert rec.block.lattice_spacings()[0] != rec.block.spacing  # stretched along x
    start = rec.start()
    state, offset, level = start.fluid, start.target_offset, start.still_level
    x = (torch.arange(width) + 0.5) * (EXTENT / PIXELS)
    previous = None
    for frame in range(3):
        row = 0.012 * torch.cos(math.pi * x / (width * EXTENT / PIXELS))
        low = (row * math.sin(2 * math.pi * (frame + 1) / 10)).expand(PIXELS, width)[None].clone()
        result = rec.advance_frame(state, frame, rec.targets(low, previous, offset, level), offset)
        state, previous = result.state, low
        assert sum(s.rollbacks for s in result.steps) == 0
        assert rec.solver.wall_penetration(state.positions).item() == 0.0


@pytest.mark.slow
def test_unguided_fluid_does_not_follow(settled):
    """The same run with both weights 0: the surface stays flat (the test above is not free)."""
    _, start = settled
    cfg = tiny_config("guidance.w_a=0.0", "guidance.w_m=0.0", "guidance.w_flow=0.0")
    rec = Reconstructor(cfg, (PIXELS, PIXELS), EXTENT / PIXELS, 25.0, torch.device("cpu"))
    state = rec.solver.initial_state(start.fluid.positions)
    low = standing_wave(0.012, 0.1, 0.4)
    result = rec.advance_frame(state, 0, rec.targets(low, None, 0.0, 0.0), 0.0)
    goal = result.targets.positions[:, 2]
    assert (result.surface - result.surface.mean()).abs().max().item() < 0.002
    assert (goal - goal.mean()).abs().max().item() > 0.009
    assert abs(result.gap_closed) < 0.1  # and the ground-truth-free figure says so


@pytest.mark.slow
def test_gap_closed_is_the_surfaces_move_projected_on_the_frames_gap(settled):
    """A guided frame's ``gap_closed`` against the projection computed here in NumPy, from the
    surface before and after and the targets; from rest, one guided frame closes a part of it."""
    rec, start = settled
    offset, level = start.target_offset, start.still_level
    targets = rec.targets(standing_wave(0.012, 0.1, 0.4), None, offset, level)
    before = rec.surface(start.fluid).double().numpy()
    result = rec.advance_frame(start.fluid, 0, targets, offset)
    gap = rec.target_surface(targets, offset).double().numpy() - before
    move = result.surface.double().numpy() - before
    gap, move = gap - gap.mean(), move - move.mean()
    assert result.gap_closed == pytest.approx(float(move @ gap / (gap @ gap)), rel=1e-6)
    assert result.gap_rmse == pytest.approx(float(np.sqrt((gap**2).mean())), rel=1e-6)
    assert 0.3 < result.gap_closed < 1.0


@pytest.mark.parametrize(
    "override, message",
    [
        ("guidance.dt=0.1", "longer than the frame interval"),
        ("scene.kind=ocean", "scene.kind = 'ocean' is not a registered scene"),
        ("guidance.w_a=-1", "guidance.w_a = -1.0 is out of range"),
        ("fluid.spacing=-0.1", "fluid.spacing = -0.1 is out of range: it must be > 0.0"),
    ],
)
def test_bad_configs_exit_2_with_one_line(tmp_path, capsys, override, message):
    code = main(["reconstruct", str(GENTLE), "--out", str(tmp_path / "run"),
                 "--set", "scene.frames=1", "--set", "scene.resolution=16", "--set", override])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and message in err[0], err


def test_a_bad_scene_config_leaves_no_run_directory(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["reconstruct", str(CONFIG_DIR / "sph_tank.yaml"), "--out", str(out),
                 "--set", "scene.tank.spacing=0"])
    assert code == 2
    assert "scene.tank.spacing" in capsys.readouterr().err
    assert not out.exists()


def test_sph_tank_needs_walls(tmp_path, capsys):
    code = main(["synth", str(CONFIG_DIR / "sph_tank.yaml"), "--out", str(tmp_path), "--set",
                 "sph.periodic=true"])
    assert code == 2
    assert "set sph.periodic: false" in capsys.readouterr().err


def test_missing_video_exits_2(tmp_path, capsys):
    code = main(["reconstruct", str(GENTLE), "--video", str(tmp_path / "no.mp4"),
                 "--out", str(tmp_path / "run")])
    assert code == 2
    assert "no.mp4" in capsys.readouterr().err


@pytest.mark.parametrize(
    "frame, previous, problem",
    [
        (torch.zeros(1, 8, 8), None, "all black"),
        (torch.ones(1, 8, 8), None, "saturated"),
        (torch.full((1, 8, 8), 0.5), None, "no contrast"),
        (torch.full((1, 8, 8), float("nan")), None, "non-finite pixels"),
        (torch.linspace(0, 1, 64).view(1, 8, 8), torch.linspace(0, 1, 64).view(1, 8, 8),
         "repeated frame (dropped)"),
        (torch.linspace(0, 1, 64).view(1, 8, 8), None, None),
    ],
)
def test_frame_problems_are_named(frame, previous, problem):
    assert frame_problem(frame, previous, torch.zeros(1, 8, 8)) == problem


def test_a_video_darker_than_its_ambient_is_held_not_read_at_a_millionth_of_an_albedo():
    """With the albedo read from each frame (mean), a frame whose mean brightness is at or below
    video.camera.ambient has none: it was read anyway, at the 1e-6 floor of the albedo, into
    heights of hundreds of metres (and the SPH diverged); now it is a held frame."""
    cfg = load_config(GENTLE, ["video.path=clip.mp4", "video.camera.ambient=0.1"])
    x = torch.linspace(0, 1, 32)
    waves = 0.05 + 0.02 * torch.sin(6.0 * x)[None, :] * torch.cos(4.0 * x)[:, None]
    frames = torch.stack([waves, waves + 0.1])[:, None]  # mean 0.05 (< 0.1), then 0.15
    fields = HeightFieldPass(cfg, torch.device("cpu"))(frames)
    assert fields.quality.problems == (
        "no brighter than video.camera.ambient (no albedo to read)", None)
    assert load_config(GENTLE).video.path is None  # a scene: its camera is known, no such check
    scene = HeightFieldPass(load_config(GENTLE), torch.device("cpu"))(frames)
    assert scene.quality.problems == (None, None)


def test_bad_heights_are_a_problem_too():
    frame = torch.linspace(0, 1, 64).view(1, 8, 8)
    heights = torch.full((1, 8, 8), float("inf"))
    assert frame_problem(frame, None, heights) == "non-finite heights"


@pytest.mark.slow
def test_broken_frames_are_held_and_the_run_stays_finite(tmp_path):
    """A black, a saturated and a dropped frame: warned, held, counted; nothing NaN."""
    cfg = load_config(GENTLE, [
        "scene.frames=6", "scene.resolution=32", "fluid.spacing=0.1", "fluid.depth=0.2",
        "guidance.settle_time=0.05", "output.render_video=false", "output.image_every=0",
        "output.points_every=0", "scene.faults.black_frames=[1]",
        "scene.faults.saturated_frames=[3]", "scene.faults.dropped_frames=[5]",
    ])
    metrics = read_json(reconstruct(cfg, tmp_path / "run", progress=False) / "metrics.json")
    problems = [r["frame_problem"] for r in metrics["frames"]]
    assert problems == [None, "all black", None, "saturated", None, "repeated frame (dropped)"]
    assert metrics["summary"]["held_frames"] == 3
    assert metrics["summary"]["overbright_frames"] == 0  # a saturated frame is held, not "bright"
    for row in metrics["frames"]:
        for key in ("surface_rmse", "surface_to_target_rmse", "max_speed"):
            assert math.isfinite(row[key]), (key, row)


@pytest.mark.slow
def test_specular_highlights_are_clipped_counted_and_warned(tmp_path, caplog):
    """Pixels brighter than any Lambertian surface: reported per frame and in the summary."""
    cfg = load_config(GENTLE, [
        "scene.frames=3", "scene.resolution=32", "fluid.spacing=0.1", "fluid.depth=0.2",
        "guidance.settle_time=0.05", "output.render_video=false", "output.image_every=0",
        "output.points_every=0", "scene.shading.specular=0.5", "scene.shading.shininess=20",
    ])
    metrics = read_json(reconstruct(cfg, tmp_path / "run", progress=False) / "metrics.json")
    shares = [r["overbright_fraction"] for r in metrics["frames"]]
    assert all(share > 0.05 for share in shares)  # about a quarter of the pixels
    summary = metrics["summary"]
    assert summary["overbright_frames"] == 3
    assert any("brighter than a Lambertian surface" in w for w in summary["warnings"])
    assert caplog.text.count("brighter than a Lambertian surface") == 1  # once
    for row in metrics["frames"]:
        assert math.isfinite(row["surface_rmse"])


@pytest.mark.slow
def test_a_lambertian_scene_has_no_overbright_pixels_and_no_warning(tmp_path):
    cfg = load_config(GENTLE, [
        "scene.frames=2", "scene.resolution=32", "fluid.spacing=0.1", "fluid.depth=0.2",
        "guidance.settle_time=0.05", "output.render_video=false", "output.image_every=0",
        "output.points_every=0",
    ])
    metrics = read_json(reconstruct(cfg, tmp_path / "run", progress=False) / "metrics.json")
    assert [r["overbright_fraction"] for r in metrics["frames"]] == [0.0, 0.0]
    assert metrics["summary"]["overbright_frames"] == 0 and metrics["summary"]["warnings"] == []
    assert metrics["summary"]["noisy_frames"] == 0
    assert all(r["signal_to_noise"] > 10 for r in metrics["frames"])


@pytest.mark.parametrize("sigma", [0.01, 0.03, 0.1])
def test_noise_sigma_recovers_the_injected_noise(sigma):
    """White noise on a smoothly shaded wave: the estimate is the injected std (the shading
    itself, curvature and all, reads as almost nothing)."""
    x = torch.linspace(0, 1, 128)
    shading = (0.5 + 0.1 * torch.sin(2 * math.pi * 3 * x)[None, :] * torch.cos(
        2 * math.pi * 2 * x)[:, None]).expand(2, 1, 128, 128)
    assert noise_sigma(shading).max() < 0.002
    g = torch.Generator().manual_seed(1)
    noisy = shading + sigma * torch.randn(shading.shape, generator=g)
    assert noise_sigma(noisy).tolist() == pytest.approx([sigma, sigma], rel=0.05)


@pytest.mark.slow
def test_noisy_frames_are_counted_warned_and_guide_without_the_flow(tmp_path, caplog):
    """Sensor noise of 0.03 on gentle_waves (signal-to-noise about 2.7): every frame is counted,
    one warning is printed, and the run equals the same run with the interior flow off."""
    base = ["scene.frames=3", "scene.resolution=32", "fluid.spacing=0.1", "fluid.depth=0.2",
            "guidance.settle_time=0.05", "output.render_video=false", "output.image_every=0",
            "output.points_every=0", "scene.shading.noise_std=0.03"]
    noisy = read_json(reconstruct(load_config(GENTLE, base),
                                  tmp_path / "on", progress=False) / "metrics.json")
    assert caplog.text.count("times its sensor noise") == 1
    summary = noisy["summary"]
    assert summary["noisy_frames"] == 3
    assert any("sensor noise" in w for w in summary["warnings"])
    assert all(r["signal_to_noise"] < 4 for r in noisy["frames"])
    off = read_json(reconstruct(
        load_config(GENTLE, [*base, "guidance.w_flow=0"]), tmp_path / "off",
        progress=False) / "metrics.json")
    assert summary["surface_rmse_mean"] == off["summary"]["surface_rmse_mean"]


def test_auto_sizing_and_the_speed_of_sound_are_logged_in_the_summary(tmp_path):
    cfg = load_config(GENTLE, [
        "scene.frames=3", "scene.resolution=32", "guidance.settle_time=0.02",
        "fluid.spacing_bounds=[0.08, 0.2]", "output.render_video=false",
        "output.image_every=0", "output.points_every=0",
    ])
    assert cfg.fluid.spacing == "auto" and cfg.fluid.depth == "auto"
    summary = read_json(reconstruct(cfg, tmp_path / "run", progress=False) / "metrics.json")[
        "summary"]
    assert "finest wavelength" in summary["sizing"] and "longest wavelength" in summary["sizing"]
    assert 0.08 <= summary["spacing"] <= 0.2
    assert summary["depth"] >= 2 * summary["spacing"] - 1e-9
    # the guided fluid's speed of sound from the surface's speed, under sqrt(g H) here
    assert 0.0 < summary["flow_speed"] < math.sqrt(cfg.sph.gravity * summary["depth"])
    assert summary["sound_speed"] == pytest.approx(10 * math.sqrt(cfg.sph.gravity
                                                                  * summary["depth"]))


CONFIGS = sorted(p.name for p in CONFIG_DIR.glob("*.yaml"))
TINY_RUN = [
    "scene.frames=2", "scene.resolution=16", "guidance.settle_time=0.02",
    "fluid.spacing_bounds=[0.1, 0.2]", "output.render_video=false", "output.image_every=0",
    "output.points_every=0", "output.particles=false",
]
TINY_TANK = ["scene.tank.spacing=0.1", "scene.tank.shake_time=0.02"]


def _tiny_run(name: str, device: str, out: Path) -> dict:
    overrides = [*TINY_RUN, *(TINY_TANK if name == "sph_tank.yaml" else []), f"device={device}"]
    cfg = load_config(CONFIG_DIR / name, overrides)
    return read_json(reconstruct(cfg, out, progress=False) / "metrics.json")["summary"]


@pytest.mark.parametrize("name", CONFIGS)
@pytest.mark.slow
def test_every_config_runs_end_to_end(name, tmp_path):
    """Every case in configs/ reconstructs (tiny: 16 px, 2 frames) and gives finite errors."""
    assert len(CONFIGS) >= 6  # five scenes and the paper's setting
    summary = _tiny_run(name, "cpu", tmp_path / "run")
    assert math.isfinite(summary["surface_rmse_mean"]) and summary["particles"] > 0


@pytest.mark.cuda
@pytest.mark.parametrize("name", CONFIGS)
def test_every_config_runs_on_cuda(name, tmp_path):
    """The same on CUDA, and the same errors as on the CPU to float32 rounding (chaos aside,
    2 frames are too short for paths to part)."""
    gpu = _tiny_run(name, "cuda", tmp_path / "gpu")
    cpu = _tiny_run(name, "cpu", tmp_path / "cpu")
    assert gpu["particles"] == cpu["particles"]
    assert gpu["surface_rmse_mean"] == pytest.approx(cpu["surface_rmse_mean"], rel=0.05, abs=1e-4)
