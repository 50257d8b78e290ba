"""WCSPH solver: steps in 2D and 3D, adaptive dt, external forces, periodicity, the guard."""

from __future__ import annotations

import math
import warnings

import pytest
import torch

from torchfluid.config import SPHConfig
from torchfluid.errors import SimulationDiverged, UserError
from torchfluid.sph.neighbors import NeighborList
from torchfluid.sph.solver import (
    StepCache,
    StepStats,
    WCSPHSolver,
    columns,
    guard_figures,
    tait_pressure,
)
from torchfluid.sph.state import FluidState

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def small_tank(dim=2, dtype=torch.float32, device="cpu", **cfg):
    lo = (0.0,) * dim
    hi = (0.2,) * (dim - 1) + (0.2,)
    config = SPHConfig(**{"periodic": False, **cfg})
    solver = WCSPHSolver(lo, hi, 0.02, config, dtype=dtype, device=device)
    block = (0.1,) * (dim - 1) + (0.1,)
    return solver, solver.initial_state(solver.lattice(lo, block))


@pytest.mark.parametrize("dim", [2, 3])
def test_steps_in_2d_and_3d(dim):
    solver, state = small_tank(dim)
    assert solver.mass == pytest.approx(1000.0 * 0.02**dim)
    assert state.densities is not None and state.densities.shape == (state.n,)
    cache = None
    for _ in range(5):
        state, cache, stats = solver.step(state, cache)
    assert isinstance(stats, StepStats) and stats.step == 5 and stats.rollbacks == 0
    assert stats.dt <= stats.dt_bound <= solver.config.dt_max
    assert stats.mean_neighbors > (8 if dim == 2 else 20)
    assert state.time == pytest.approx(sum([stats.dt]) + state.time - stats.dt)
    assert state.positions.dtype == torch.float32
    assert bool(torch.isfinite(state.positions).all())
    # gravity pulls down (-y in 2D, -z in 3D)
    assert float(state.velocities[:, -1].mean()) < 0
    assert float(state.velocities[:, :-1].abs().max()) < float(state.velocities[:, -1].abs().max())


def test_advance_lands_on_the_duration_with_bounded_steps():
    solver, state = small_tank(2)
    state, _, history = solver.advance(state, 0.0123, dt_max=0.001)
    assert state.time == pytest.approx(0.0123, abs=1e-12)
    assert all(s.dt <= 0.001 + 1e-15 for s in history)
    assert state.step == len(history)
    stable = solver.stable_dt(0.0, 9.81)
    assert stable == pytest.approx(
        min(0.4 * 0.02 / solver.sound_speed, 0.25 * math.sqrt(0.02 / 9.81))
    )


def test_sound_speed_and_stiffness_from_config():
    s1 = WCSPHSolver((0.0, 0.0), (1.0, 0.5), 0.05)
    assert s1.sound_speed == pytest.approx(10 * math.sqrt(2 * 9.81 * 0.5))
    s2 = WCSPHSolver((0.0, 0.0), (1.0, 0.5), 0.05, SPHConfig(v_max=2.0, periodic=False))
    assert s2.sound_speed == pytest.approx(20.0)
    s3 = WCSPHSolver((0.0, 0.0), (1.0, 0.5), 0.05, SPHConfig(sound_speed=30.0, periodic=False))
    assert s3.stiffness == pytest.approx(1000.0 * 900.0 / 7.0)
    p = tait_pressure(torch.tensor([1000.0, 1010.0]), 1000.0, s3.stiffness, 7.0)
    assert float(p[0]) == 0.0 and float(p[1]) == pytest.approx(
        s3.stiffness * (1.01**7 - 1), rel=1e-5
    )
    with pytest.raises(ValueError, match="sound_speed"):
        WCSPHSolver((0.0, 0.0), (1.0, 0.5), 0.05, SPHConfig(gravity=0.0, periodic=False))


def test_sound_speed_is_ten_times_the_larger_of_the_flow_speed_and_sqrt_g_h():
    """Monaghan's criterion: a slow flow takes 10 sqrt(g H) (1 % compression under the column's
    weight), a fast one ten times its speed; a given v_max or sound speed overrides both."""
    walled = SPHConfig(periodic=False)
    slow = WCSPHSolver((0.0, 0.0), (1.0, 0.5), 0.05, walled, flow_speed=0.2)
    assert slow.sound_speed == pytest.approx(10 * math.sqrt(9.81 * 0.5))
    fast = WCSPHSolver((0.0, 0.0), (1.0, 0.5), 0.05, walled, flow_speed=4.0)
    assert fast.sound_speed == pytest.approx(40.0)
    given = SPHConfig(v_max=2.0, periodic=False)
    assert WCSPHSolver((0.0, 0.0), (1.0, 0.5), 0.05, given, flow_speed=4.0).sound_speed == 20.0


def test_external_acceleration_is_applied_every_step_with_densities():
    solver, state = small_tank(2)
    calls = []

    def float_up(s: FluidState, rho: torch.Tensor) -> torch.Tensor:
        calls.append((s.n, tuple(rho.shape), float(rho.mean())))
        out = torch.zeros_like(s.positions)
        out[:, -1] = solver.config.gravity  # cancels gravity: nothing moves
        return out

    start = state
    state, _, history = solver.advance(state, 0.005, external_acceleration=float_up)
    assert len(calls) == len(history)
    assert calls[0][1] == (state.n,) and 900.0 < calls[0][2] < 1001.0
    falling, _, _ = solver.advance(start, 0.005)
    # the hook adds +g to every step: g t = 0.049 m/s more upward velocity than without it
    gain = float(state.velocities[:, -1].mean() - falling.velocities[:, -1].mean())
    assert 0.03 < gain < 0.07
    with pytest.raises(ValueError, match=r"must return shape \(\d+, 2\)"):
        solver.step(state, external_acceleration=lambda s, rho: torch.zeros(3))


def test_divergence_guard_rolls_back_and_halves_dt():
    solver, state = small_tank(2, max_speed=0.03)
    new, _, stats = solver.step(state, dt=0.004)  # v >= g dt = 0.039 m/s > 0.03: one halving
    assert stats.rollbacks == 1 and stats.dt == pytest.approx(0.002)
    assert "max speed" in stats.failure
    assert new.time == pytest.approx(0.002) and float(new.velocities.norm(dim=1).max()) <= 0.03


def test_divergence_guard_gives_a_clear_error_after_max_failures():
    solver, state = small_tank(2, max_failures=3)
    state, cache, _ = solver.advance(state, 0.01)
    with pytest.raises(SimulationDiverged) as err:
        solver.step(state, cache, dt=10.0)
    msg = str(err.value)
    assert f"step {state.step + 1}" in msg and "t = 0.01 s" in msg
    assert "rolled back 3 times" in msg and "sph.max_failures = 3" in msg
    assert any(word in msg for word in ("max speed", "crossed a wall", "density error", "NaN"))
    assert isinstance(err.value, UserError)  # the CLI prints one line, exit code 2


def test_nan_is_caught_by_the_guard():
    solver, state = small_tank(2, max_failures=1)
    bad = FluidState(state.positions, state.velocities * float("nan"))
    with pytest.raises(SimulationDiverged, match="NaN"):
        solver.step(bad, dt=1e-4)


def test_guard_figures_are_the_extremes_and_flag_non_finite_states():
    x = torch.tensor([[0.5, 0.5], [1.5, 0.5], [-0.2, 2.0]])
    v = torch.tensor([[3.0, 4.0], [0.0, 1.0], [0.0, 0.0]])
    figures = guard_figures(columns(x), columns(v)).tolist()
    assert figures == pytest.approx([-0.2, 0.5, 1.5, 2.0, 25.0])
    for bad_x, bad_v in [(x.index_fill(0, torch.tensor([1]), math.inf), v),
                         (x, v.index_fill(0, torch.tensor([2]), math.nan))]:
        assert not bool(torch.isfinite(guard_figures(columns(bad_x), columns(bad_v))).all())


def test_a_particle_beyond_a_wall_is_caught_by_the_guard():
    solver, state = small_tank(2, max_failures=0)
    x = state.positions.clone()
    x[0, 0] = -0.05  # 2.5 spacings beyond the left wall
    with pytest.raises(SimulationDiverged, match="1 particles crossed a wall"):
        solver.step(FluidState(x, state.velocities), dt=1e-5)


def test_escaped_counts_particles_beyond_the_walls_not_above_an_open_top():
    solver, state = small_tank(2)
    x = torch.tensor([[0.1, 0.1], [-0.05, 0.1], [0.1, 5.0], [0.1, -0.05], [0.1, 0.1]])
    assert int(solver.escaped(x)) == 2  # left wall and floor, by more than a spacing; not the top
    assert int(solver.escaped(x, tolerance=0.1)) == 0


def test_dt_min_hit_is_reported():
    solver, state = small_tank(2, dt_min=0.002, max_speed=1e3, max_density_error=10.0)
    _, _, stats = solver.step(state)
    assert stats.dt_min_hit and stats.dt == pytest.approx(0.002)
    _, _, normal = small_tank(2)[0].step(small_tank(2)[1])
    assert not normal.dt_min_hit


@pytest.mark.slow
def test_periodic_lateral_axes_wrap_and_keep_layers_uniform():
    cfg = SPHConfig(periodic=True)
    solver = WCSPHSolver((0.0, 0.0, 0.0), (0.16, 0.16, 0.2), 0.02, cfg, dtype=torch.float64)
    x = solver.lattice((0.0, 0.0, 0.0), (0.16, 0.16, 0.1))
    state = solver.initial_state(x)
    rho = state.densities
    layer = torch.round(x[:, 2] / 0.02 - 0.5).long()
    for k in range(5):  # no lateral edges: every particle of a layer is equivalent
        assert float(rho[layer == k].std()) < 1e-9 * float(rho[layer == k].mean()) + 1e-9
    v = torch.zeros_like(x)
    v[:, 0] = 0.5
    state = solver.initial_state(x, v)
    state, _, _ = solver.advance(state, 0.05)
    assert float(state.positions[:, 0].min()) >= 0.0 and float(state.positions[:, 0].max()) < 0.16
    assert float(state.velocities[:, 0].mean()) == pytest.approx(0.5, rel=0.05)  # no side walls
    assert solver.n_boundary == 8 * 8 * 2  # the floor only


def test_mismatched_state_is_rejected():
    solver, state = small_tank(2)
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        solver.step(FluidState.at_rest(torch.zeros(4, 3)))
    with pytest.raises(ValueError, match="float32"):
        solver.step(FluidState.at_rest(torch.zeros(4, 2, dtype=torch.float64)))
    with pytest.raises(ValueError, match="dt must be"):
        solver.step(state, dt=-1.0)


@pytest.mark.slow
def test_particles_do_not_leave_a_closed_tank():
    solver = WCSPHSolver((0.0, 0.0), (0.2, 0.2), 0.01, SPHConfig(periodic=False), closed_top=True)
    x = solver.lattice((0.0, 0.0), (0.2, 0.1))
    v = torch.zeros_like(x)
    v[:, 0] = 1.0  # slam into the right wall
    state = solver.initial_state(x, v)
    state, _, _ = solver.advance(state, 0.05)
    assert int(solver.escaped(state.positions, tolerance=0.0)) == 0


@pytest.mark.slow
def test_compiled_passes_match_eager():
    pytest.importorskip("torch._inductor")
    eager, state = small_tank(2, dtype=torch.float64)
    compiled, _ = small_tank(2, dtype=torch.float64, compile=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a missing compiler only warns and falls back
        rho = compiled.densities(state)
    torch.testing.assert_close(rho, eager.densities(state), rtol=1e-12, atol=1e-9)


@pytest.mark.cuda
@needs_cuda
def test_cuda_step_matches_cpu():
    cpu, state = small_tank(3, dtype=torch.float64)
    gpu, gstate = small_tank(3, dtype=torch.float64, device="cuda")
    s1, _, _ = cpu.step(state, dt=1e-4)
    s2, _, _ = gpu.step(gstate, dt=1e-4)
    assert s2.positions.is_cuda
    torch.testing.assert_close(s1.positions, s2.positions.cpu(), rtol=1e-9, atol=1e-12)


def test_compile_failure_falls_back_to_eager(monkeypatch):
    from torchfluid.sph import _compile

    def broken_compile(fn, **kwargs):
        def run(*args, **kw):
            raise RuntimeError("no C++ compiler")

        return run

    def double(x):
        return 2 * x

    monkeypatch.setattr(torch, "compile", broken_compile)
    monkeypatch.setattr(_compile, "_DISABLED", False)
    fn = _compile.maybe_compile(double, enabled=True)
    with pytest.warns(RuntimeWarning, match="running it eagerly"):
        assert float(fn(torch.tensor(2.0))) == 4.0
    assert float(fn(torch.tensor(3.0))) == 6.0  # stays eager, no second warning
    assert _compile.maybe_compile(double, enabled=False) is double


@pytest.mark.parametrize("dim", [2, 3])
def test_reused_pair_geometry_gives_the_same_step_as_recomputing_it(dim, monkeypatch):
    """The force pass reuses the density pass's displacements and gradients at small sizes and
    recomputes them at large ones: both give bitwise the same state."""
    from torchfluid.sph import solver as solver_module

    results = []
    for keep in (1 << 23, 0):
        monkeypatch.setattr(solver_module, "_KEEP_GEOMETRY_ENTRIES", keep)
        solver, state = small_tank(dim)
        noise = torch.randn(state.positions.shape, generator=torch.Generator().manual_seed(1))
        state = state.replace(velocities=0.2 * noise)
        cache = None
        for _ in range(5):
            state, cache, _ = solver.step(state, cache, 1e-4)
        results.append(state)
    assert torch.equal(results[0].positions, results[1].positions)
    assert torch.equal(results[0].velocities, results[1].velocities)


def test_the_cache_a_step_returns_carries_the_list_and_the_new_densities():
    solver, state = small_tank(2)
    s1, cache, stats = solver.step(state, None, 1e-4)
    assert isinstance(cache, StepCache) and stats.rebuilt is False
    assert cache.positions is s1.positions and cache.velocities is s1.velocities
    assert cache.densities is s1.densities and cache.neighbors.builds == 1
    s2, cache2, stats2 = solver.step(s1, cache, 1e-4)
    assert cache2.neighbors is cache.neighbors and not stats2.rebuilt  # moved < skin / 2
    # cache=None starts afresh: a new list, built at the state's positions
    _, fresh, _ = solver.step(s1, None, 1e-4)
    assert fresh.neighbors is not cache.neighbors
    assert torch.equal(fresh.neighbors.reference_positions, s1.positions)
    # the helpers give, with the cache, what the next step computes
    assert torch.equal(solver.densities(s2, cache=cache2), s2.densities)
    torch.testing.assert_close(solver.densities(s2), s2.densities, rtol=1e-6, atol=1e-3)


def test_reusing_the_cache_follows_the_fresh_path_to_rounding():
    solver, state = small_tank(3)
    cached, fresh, cache = state, state, None
    for _ in range(10):
        cached, cache, _ = solver.step(cached, cache, 2e-4)
        fresh, _, _ = solver.step(fresh, None, 2e-4)
    torch.testing.assert_close(cached.positions, fresh.positions, rtol=0, atol=1e-6)
    torch.testing.assert_close(cached.densities, fresh.densities, rtol=1e-5, atol=0)


def test_a_cache_is_for_its_very_tensors_not_for_equal_values():
    """A state with other tensors (a copy, as from a checkpoint) does not trust the cache's
    densities, but updates its list: the same list here, so the same step bit for bit."""
    solver, state = small_tank(2)
    s1, cache, _ = solver.step(state, None, 1e-4)
    copy = FluidState(s1.positions.clone(), s1.velocities.clone(), s1.time, s1.step,
                      densities=torch.zeros_like(s1.densities))  # wrong, and not trusted
    a, cache_a, _ = solver.step(s1, cache, 1e-4)
    b, cache_b, _ = solver.step(copy, cache, 1e-4)
    assert torch.equal(a.positions, b.positions) and torch.equal(a.densities, b.densities)
    assert cache_b.neighbors is cache_a.neighbors


def test_steps_from_a_saved_list_are_the_steps_from_the_list_it_saved():
    """What a resumed reconstruction relies on: a state and the list a step handed on, saved
    (to_payload) and loaded into other tensors, start the same steps, bit for bit, as the
    originals do."""
    solver, state = small_tank(3)
    cache = None
    for _ in range(3):
        state, cache, _ = solver.step(state, cache, 2e-4)
    nl = cache.neighbors
    loaded = NeighborList.from_payload(nl.to_payload(), "cpu")
    copy = FluidState(state.positions.clone(), state.velocities.clone(), state.time, state.step,
                      densities=state.densities.clone())
    runs = []
    for s, lst in ((state, nl), (copy, loaded)):
        c = solver.cache_for_list(s, lst)
        for _ in range(3):
            s, c, _ = solver.step(s, c, 2e-4)
        runs.append(s)
    assert torch.equal(runs[0].positions, runs[1].positions)
    assert torch.equal(runs[0].velocities, runs[1].velocities)
    other, other_state = small_tank(3, smoothing_ratio=2.5)
    with pytest.raises(ValueError, match="does not belong to this solver"):
        other.cache_for_list(other_state, loaded)


def test_the_solver_stores_nothing_between_calls():
    solver, state = small_tank(2)
    before = {k: id(v) for k, v in vars(solver).items()}
    state, cache, _ = solver.advance(state, 0.002)
    solver.densities(state, cache=cache)
    solver.acceleration(state)
    solver.boundary_pressures(state.positions, state.densities)
    solver.neighbor_list(state.positions, cache)
    assert {k: id(v) for k, v in vars(solver).items()} == before


def test_a_wrong_cache_is_rejected():
    solver, state = small_tank(2)
    with pytest.raises(TypeError, match=r"step\(state, cache, dt\)"):
        solver.step(state, 1e-4)  # dt passed where the cache goes
    _, other_cache, _ = small_tank(2)[0].step(state)
    with pytest.raises(ValueError, match="another solver"):
        solver.step(state, other_cache)
