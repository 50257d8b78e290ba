"""Interior flow guidance: the potential flow against Airy theory, its sampling, the deadbeat rise
rate, and a tiny guided run whose surface the flow alone carries onto the targets."""

import math

import pytest
import torch

from tests.test_pipeline import EXTENT, PIXELS, standing_wave, tiny_config
from torchfluid.config import SPHConfig
from torchfluid.guidance.flow import (
    FLOW_LEVELS,
    FlowField,
    deadbeat_flow,
    flow_acceleration,
    potential_flow,
    relaxation_closure,
)
from torchfluid.pipeline import Reconstructor
from torchfluid.sph.dfsph import DFSPHSolver
from torchfluid.sph.solver import WCSPHSolver

N = 64
LENGTH = 1.0
CELL = (LENGTH / N, LENGTH / N)
X = (torch.arange(N, dtype=torch.float64) + 0.5) * (LENGTH / N)


@pytest.mark.parametrize("depth", [0.05, 0.2, 1.0])  # shallow, intermediate, deep (k d = 0.3-6)
def test_single_mode_matches_airy_theory(depth):
    """w = cos(k x): w(zeta) = cos(k x) sinh(k zeta)/sinh(k d), u(zeta) = -sin(k x) cosh/sinh
    (continuity: du/dx = -dw/dz, the fluid moves towards where the surface rises)."""
    k = 2 * math.pi / LENGTH
    rise = torch.cos(k * X).expand(1, 1, N, N)
    heights = [depth, 0.5 * depth, 0.0]
    v = potential_flow(rise, CELL, depth, walls=False, heights=heights)[0]  # (L, 3, N, N)
    for level, zeta in enumerate(heights):
        w_ref = torch.cos(k * X) * math.sinh(k * zeta) / math.sinh(k * depth)
        u_ref = -torch.sin(k * X) * math.cosh(k * zeta) / math.sinh(k * depth)
        assert torch.allclose(v[level, 2, 0], w_ref, atol=1e-9)
        assert torch.allclose(v[level, 0, 0], u_ref, atol=1e-9)
        assert v[level, 1].abs().max() < 1e-9  # a wave along x moves nothing along y


def test_flow_is_divergence_free_and_still_at_the_floor():
    """du/dx + dv/dy + dw/dz = 0 inside (central differences), w = 0 on the floor."""
    xx, yy = torch.meshgrid(X, X, indexing="xy")
    rise = (torch.cos(2 * math.pi * xx) * torch.sin(4 * math.pi * yy)
            + 0.5 * torch.cos(6 * math.pi * xx))[None, None]
    depth, dz = 0.3, 1e-4
    v = potential_flow(rise, CELL, depth, walls=False, heights=[0.15 + dz, 0.15, 0.15 - dz, 0.0])[0]
    dw_dz = (v[0, 2] - v[2, 2]) / (2 * dz)
    du_dx = torch.gradient(v[1, 0], spacing=CELL[0], dim=1)[0]
    dv_dy = torch.gradient(v[1, 1], spacing=CELL[1], dim=0)[0]
    inner = (slice(2, -2), slice(2, -2))
    divergence = (du_dx + dv_dy + dw_dz)[inner]
    assert divergence.abs().max() < 0.01 * dw_dz[inner].abs().max()
    assert v[3, 2].abs().max() < 1e-9


def test_walls_stop_the_flow_through_them():
    """In a tank (mirrored field) the sloshing mode's horizontal velocity vanishes at the walls
    and matches the cosine mode inside: u = sin(pi x / L) coth(pi d / L) at the surface."""
    depth = 0.2
    rise = torch.cos(math.pi * X / LENGTH).expand(1, 1, N, N)  # left half rises
    u = potential_flow(rise, CELL, depth, walls=True, heights=[depth])[0, 0, 0, 0]
    k = math.pi / LENGTH
    reference = -torch.sin(k * X) / math.tanh(k * depth)  # fluid moves left, towards the rise
    assert torch.allclose(u, reference, atol=1e-6)
    assert abs(u[0].item()) < 0.05 * abs(u).max().item()
    assert abs(u[-1].item()) < 0.05 * abs(u).max().item()


def test_deep_water_does_not_overflow():
    rise = torch.cos(2 * math.pi * X).expand(1, 1, N, N)
    v = potential_flow(rise, CELL, 1e3, walls=False, heights=[1e3, 1e3 - 0.5, 0.0])
    assert torch.isfinite(v).all()
    assert v[0, 0, 2].abs().max().item() == pytest.approx(1.0, abs=2e-3)  # surface: w itself
    assert v[0, 1, 2].abs().max().item() == pytest.approx(math.exp(-math.pi), rel=1e-2)


def test_sample_interpolates_between_levels_and_clamps_outside():
    """A uniform rise stretches the column linearly: w = rise * zeta / d at any depth."""
    field = deadbeat_flow(torch.full((16,), 0.02), torch.zeros(16), (4, 4), (0.25, 0.25),
                          floor=-0.4, depth=0.4, frame_interval=0.04, walls=True)
    assert isinstance(field, FlowField) and field.levels.shape == (FLOW_LEVELS, 3, 4, 4)
    z = torch.tensor([0.1, 0.0, -0.13, -0.4, -0.5])  # above, at, inside, at and below the floor
    positions = torch.stack([torch.full_like(z, 0.3), torch.full_like(z, 0.6), z], dim=1)
    v = field.sample(positions)
    rise = 0.02 / 0.04
    expected = rise * ((z + 0.4) / 0.4).clamp(0, 1)
    assert torch.allclose(v[:, 2], expected, atol=1e-6)
    assert v[:, :2].abs().max() < 1e-6


def test_sample_wraps_across_the_seam_of_open_water():
    """Periodic water is continuous across the patch edge: at the seam the flow is the mean of
    the two border columns (bilinear between their centres), the same at x = 0 and x = L. A
    walled tank holds its border column there instead."""
    gap = torch.tensor([0.0, 0.0, 0.0, 0.01])  # one column of four rises
    kwargs = dict(shape=(1, 4), cell=(0.25, 1.0), floor=-0.5, depth=0.5, frame_interval=0.04)
    open_water = deadbeat_flow(gap, torch.zeros(4), walls=False, **kwargs)
    tank = deadbeat_flow(gap, torch.zeros(4), walls=True, **kwargs)
    seam = torch.tensor([[0.0, 0.5, 0.0], [1.0, 0.5, 0.0], [0.125, 0.5, 0.0], [0.875, 0.5, 0.0]])
    w = open_water.sample(seam)[:, 2]
    first, last = w[2].item(), w[3].item()  # at the border column centres
    assert w[0].item() == pytest.approx(0.5 * (first + last), rel=1e-5)
    assert w[1].item() == pytest.approx(w[0].item(), rel=1e-5)
    assert last > 0.1 > abs(first)  # the rising column, and one the seam keeps apart
    w_tank = tank.sample(seam)[:, 2]
    assert w_tank[0].item() == pytest.approx(w_tank[2].item(), rel=1e-6)  # border column holds
    assert w_tank[1].item() == pytest.approx(w_tank[3].item(), rel=1e-6)


def test_deadbeat_rise_rate_closes_the_gap_in_one_interval():
    """Where the surface lies below its target the flow rises at gap / T, and sinks above it."""
    gap = torch.tensor([0.01, -0.01, 0.01, -0.01])  # a checkerboard over a 2 x 2 column grid
    field = deadbeat_flow(gap, torch.zeros(4), (2, 2), (0.5, 0.5), floor=-10.0, depth=10.0,
                          frame_interval=0.04, walls=False)
    surface = torch.tensor([[0.25, 0.25, 0.0], [0.75, 0.25, 0.0]], dtype=torch.float32)
    w = field.sample(surface)[:, 2]
    assert w.tolist() == pytest.approx([0.25, -0.25], rel=1e-5)


def test_deadbeat_flow_rejects_mismatched_columns():
    with pytest.raises(ValueError, match="2 x 3 columns"):
        deadbeat_flow(torch.zeros(5), torch.zeros(5), (2, 3), (0.1, 0.1), -1.0, 1.0, 0.04, False)


def test_implicit_relaxation_never_overshoots():
    """At rate x dt = 100 an explicit step would overshoot the flow 100-fold; backward Euler
    lands just short of it."""
    v, flow, rate, dt = torch.zeros(1, 3), torch.ones(1, 3), 1e4, 0.01
    v_next = v + dt * flow_acceleration(v, flow, rate, implicit_dt=dt)
    assert ((v_next > 0.98) & (v_next <= 1.0)).all()


@pytest.mark.parametrize("rate, steps", [(80.0, 15), (40.0, 15), (80.0, 40), (500.0, 3)])
def test_the_closure_is_the_stepped_relaxations_displacement(rate, steps):
    """A particle at rest, relaxed towards a unit flow by :func:`flow_acceleration` and moved by
    symplectic Euler over one 0.04 s frame, covers ``relaxation_closure`` of the flow's 0.04 m;
    at many small steps that is the continuous 1 - (1 - exp(-w T)) / (w T)."""
    interval = 0.04
    dt = interval / steps
    v, x = torch.zeros(1, 3, dtype=torch.float64), torch.zeros(1, 3, dtype=torch.float64)
    for _ in range(steps):
        v = v + dt * flow_acceleration(v, torch.ones_like(v), rate, implicit_dt=dt)
        x = x + dt * v
    assert relaxation_closure(rate, dt, steps) == pytest.approx(x[0, 2].item() / interval,
                                                                rel=1e-12)
    fine = relaxation_closure(rate, interval / 20000, 20000)
    assert fine == pytest.approx(1 - (1 - math.exp(-rate * interval)) / (rate * interval),
                                 rel=1e-3)


@pytest.mark.parametrize("solver", [WCSPHSolver, DFSPHSolver])
def test_the_closure_is_what_the_solvers_step_covers(solver):
    """A lone particle (no neighbours, no gravity) guided by :func:`flow_acceleration` with
    ``implicit_dt`` the step, as :func:`~torchfluid.pipeline.guidance_hook` does, moves
    ``relaxation_closure`` of a unit flow's displacement in 15 steps of either solver."""
    rate, steps, interval = 80.0, 15, 0.04
    dt = interval / steps
    sph = solver((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), 0.05,
                 SPHConfig(periodic=True, gravity=0.0, v_max=1.0), dtype=torch.float64,
                 fluid_height=0.5)
    state = sph.initial_state(torch.tensor([[0.5, 0.5, 0.5]], dtype=torch.float64))
    flow = torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64)

    def hook(s, densities):
        return flow_acceleration(s.velocities, flow, rate, implicit_dt=dt)

    cache = None
    for _ in range(steps):
        state, cache, stats = sph.step(state, cache, dt, hook)
        assert stats.rollbacks == 0
    covered = (state.positions[0, 0].item() - 0.5) / interval
    assert covered == pytest.approx(relaxation_closure(rate, dt, steps), rel=1e-9)


@pytest.fixture(scope="module")
def settled_flow():
    cfg = tiny_config("guidance.w_a=0", "guidance.w_m=0", "guidance.w_flow=80",
                      "guidance.flow_closure=auto")
    rec = Reconstructor(cfg, (PIXELS, PIXELS), EXTENT / PIXELS, 25.0, torch.device("cpu"))
    return rec, rec.start()


@pytest.mark.slow
def test_the_flow_alone_carries_the_surface_onto_the_targets(settled_flow):
    """With Eq. 2 and 4 off, w_flow = 80/s (``flow_closure: auto``) brings the settled surface
    most of the way onto a standing wave's crest in one frame and keeps it there: it rings about
    the held crest by less than a quarter of the step."""
    rec, begin = settled_flow
    state, offset, level = begin.fluid, begin.target_offset, begin.still_level
    low = standing_wave(0.012, 0.1, 0.4)  # the crest, held
    goal = rec.target_surface(rec.targets(low, None, offset, level), offset)
    start = (rec.surface(state) - goal).pow(2).mean().sqrt().item()
    errors = []
    for frame in range(4):
        result = rec.advance_frame(state, frame, rec.targets(low, None, offset, level), offset)
        state = result.state
        errors.append((result.surface - goal).pow(2).mean().sqrt().item())
        assert sum(s.rollbacks for s in result.steps) == 0
    assert max(errors) < 0.25 * start


def closed_share(rec, begin, crest):
    """The share of the gap to a held crest that one frame from the settled fluid closed."""
    state, offset, level = begin.fluid, begin.target_offset, begin.still_level
    return rec.advance_frame(state, 0, rec.targets(crest, None, offset, level), offset).gap_closed


@pytest.mark.slow
def test_the_flow_closure_scales_what_a_frame_closes(settled_flow):
    """With Eq. 2 and 4 off, the surface a frame moves is linear in the rise rate asked: asked
    for gap / (closure T) instead of gap / T it closes 1 / closure times as much of the gap
    (1.42x at 80/s and 21 steps a frame), four fifths of it instead of a little over half."""
    rec, begin = settled_flow
    crest = standing_wave(0.012, 0.1, 0.4)
    plain = Reconstructor(tiny_config("guidance.w_a=0", "guidance.w_m=0", "guidance.w_flow=80",
                                      "guidance.flow_closure=1"),
                          (PIXELS, PIXELS), EXTENT / PIXELS, 25.0, torch.device("cpu"))
    closure = relaxation_closure(80.0, rec.schedule.dt, rec.schedule.steps_per_frame)
    assert rec.flow_closure == pytest.approx(closure) and plain.flow_closure == 1.0
    closed, closed_plain = closed_share(rec, begin, crest), closed_share(plain, begin, crest)
    assert closed / closed_plain == pytest.approx(1 / closure, rel=0.03)
    assert closed > 0.75 > 0.6 > closed_plain


@pytest.mark.slow
def test_untrusted_heights_get_no_flow(settled_flow):
    """trust_heights=False (held or over-bright frames) leaves the flow out: the surface stays
    flat."""
    rec, begin = settled_flow
    state, offset, level = begin.fluid, begin.target_offset, begin.still_level
    targets = rec.targets(standing_wave(0.012, 0.1, 0.4), None, offset, level)
    result = rec.advance_frame(state, 0, targets, offset, trust_heights=False)
    assert (result.surface - result.surface.mean()).abs().max().item() < 0.002


@pytest.mark.slow
def test_no_flow_when_the_rate_is_zero(settled_flow):
    rec, begin = settled_flow
    off = Reconstructor(tiny_config("guidance.w_flow=0"), (PIXELS, PIXELS), EXTENT / PIXELS,
                        25.0, torch.device("cpu"))
    targets = rec.targets(torch.zeros(1, PIXELS, PIXELS), None, begin.target_offset,
                          begin.still_level)
    assert off.interior_flow(begin.fluid, targets, begin.target_offset) is None
