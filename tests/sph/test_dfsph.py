"""DFSPH (sph.solver: dfsph): the constraint system, a column at rest, steps bounded by the flow,
warm starts, the guard and the guidance hook, measured against what the method promises."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from torchfluid.config import Config, FluidConfig, SPHConfig
from torchfluid.errors import SimulationDiverged
from torchfluid.guidance.fluid import block_from_config
from torchfluid.guidance.fluid import make_solver as guided_solver
from torchfluid.sph import validate
from torchfluid.sph.dfsph import DFSPHSolver
from torchfluid.sph.solver import WCSPHSolver
from torchfluid.sph.solvers import SOLVERS, make_solver

CFG = SPHConfig(periodic=False, solver="dfsph")
CPU = torch.device("cpu")


def _column(cfg: SPHConfig = CFG, width: float = 0.1, depth: float = 0.1, **kwargs):
    solver = DFSPHSolver((0.0, 0.0), (width, depth + 0.1), 0.01, cfg, fluid_height=depth, **kwargs)
    return solver, solver.initial_state(solver.lattice((0.0, 0.0), (width, depth)))


def _system(solver: DFSPHSolver, state) -> tuple[torch.Tensor, torch.Tensor]:
    """The matrix of the density solver (``A kappa``, one column per unknown) and the factor."""
    _, cache, _ = solver.step(state, None, 1e-6)
    tables = solver.tables(cache)
    m = tables.alpha.shape[0]
    columns = []
    for j in range(m):
        e = torch.zeros(m, dtype=state.dtype)
        e[j] = 1.0
        columns.append(-solver.compression_rate(solver.pressure_accelerations(e, cache), cache))
    return torch.stack(columns, dim=1), tables.alpha


def test_registered_and_built_from_the_config():
    assert SOLVERS["dfsph"] is DFSPHSolver
    assert isinstance(make_solver((0.0, 0.0), (0.1, 0.2), 0.01, CFG), DFSPHSolver)
    wcsph = make_solver((0.0, 0.0), (0.1, 0.2), 0.01, replace(CFG, solver="wcsph"))
    assert type(wcsph) is WCSPHSolver
    for walls in ("mirror", "akinci"):
        with pytest.raises(ValueError, match=walls):
            DFSPHSolver((0.0, 0.0), (0.1, 0.2), 0.01, replace(CFG, boundary_pressure=walls))


def test_the_system_is_symmetric_and_alpha_is_its_inverse_diagonal():
    # a small tank in float64: fluid and first-layer wall unknowns
    solver, state = _column(CFG, 0.04, 0.04, dtype=torch.float64)
    a, alpha = _system(solver, state)
    n = state.n
    assert a.shape[0] == n + solver.n_boundary
    assert torch.allclose(a, a.T, rtol=0, atol=1e-9 * float(a.abs().max()))  # J J^T
    used = alpha > 0
    assert int(used[:n].sum()) == n and int(used[n:].sum()) > 0
    diagonal = torch.diagonal(a)[used] * alpha[used]
    assert torch.allclose(diagonal, torch.ones_like(diagonal), atol=1e-9)
    assert float(torch.linalg.eigvalsh(a).min()) > -1e-9 * float(a.abs().max())  # semi-definite


@pytest.mark.slow
def test_a_resting_column_stays_at_rest_undamped():
    # the hydrostatic check's 2D column, 10 x 20 particles: settle 0.3 s under a drag, then 1 s
    # without it. In float64: in float32 the solves' rounding keeps the fastest particle at
    # 0.013 m/s (AVX2) to 0.039 m/s (AVX-512), by the CPU.
    solver, state = _column(depth=0.2, dtype=torch.float64)
    drag = lambda s, r: -s.velocities / 0.02  # noqa: E731
    state, cache, settle = solver.advance(state, 0.3, external_acceleration=drag)
    state, cache, free = solver.advance(state, 1.0, cache=cache)
    # steps of dfsph_dt_max (5 ms), 20 x WCSPH's acoustic bound for the same column
    assert min(s.dt for s in free[:-1]) == pytest.approx(CFG.dfsph_dt_max)
    wcsph = WCSPHSolver((0.0, 0.0), (0.1, 0.3), 0.01, replace(CFG, solver="wcsph"),
                        fluid_height=0.2)
    assert CFG.dfsph_dt_max > 15 * wcsph.stable_dt(0.0, 9.81)
    # no energy injected: the largest speed over the last 0.1 s is below 0.02 m/s
    assert max(s.max_speed for s in free[-20:]) < 0.02
    assert max(s.density_error for s in free) < 0.01  # largest compression of any particle
    assert all(s.rollbacks == 0 for s in settle + free)
    assert sum(s.pressure_iterations for s in free) / len(free) < 30


def test_the_divergence_solver_leaves_no_compression_rate():
    solver, state = _column()
    state, cache, stats = solver.advance(state, 0.05)
    rate = solver.compression_rate(state.velocities, cache)[: state.n]
    full = solver.tables(cache).full[: state.n]
    mean = float(torch.where(full, rate.clamp(min=0.0), 0.0).mean())
    assert mean * stats[-1].dt <= CFG.dfsph_divergence_error


def test_warm_start_is_carried_in_the_cache():
    solver, state = _column()
    s1, c1, _ = solver.step(state, None, 0.004)
    s2, c2, _ = solver.step(s1, c1, 0.004)
    assert c2.stiffness is not None and c2.stiffness[0].shape == (state.n + solver.n_boundary,)
    _, _, warm = solver.step(s2, c2, 0.004)
    _, _, cold = solver.step(s2, None, 0.004)
    # the previous step's pressures hold the column: fewer iterations than from zero
    assert warm.pressure_iterations < cold.pressure_iterations
    assert solver.state_pressures(s2, None).abs().max() == 0  # no step's cache, no pressure
    assert float(solver.state_pressures(s2, c2).max()) > 0


def test_a_short_step_does_not_turn_the_density_error_into_speed():
    # a compressed lattice (spacing 0.95 of the solver's): a full step corrects it, a 1e-5 s step
    # (landing on a requested time) corrects its share only
    solver, _ = _column()
    x = solver.lattice((0.0, 0.0), (0.1, 0.1)) * 0.95
    state = solver.initial_state(x)
    _, _, full = solver.step(state, None)
    _, _, short = solver.step(state, None, dt_max=1e-5)
    assert short.dt == pytest.approx(1e-5)
    assert short.max_speed < 2.0 * full.max_speed


def test_the_external_hook_is_checked_and_enters_the_prediction():
    solver, state = _column()
    with pytest.raises(ValueError, match="must return shape"):
        solver.step(state, None, 0.004, lambda s, r: torch.zeros(3))
    push = solver.step(state, None, 0.004, lambda s, r: torch.full_like(s.velocities, 5.0))[0]
    # pushed along +x against the wall, which takes most of it: the fluid is incompressible
    assert 0.0 < float(push.velocities[:, 0].mean()) < 5.0 * 0.004


def test_the_guard_raises_after_max_failures():
    solver, state = _column(replace(CFG, max_failures=1))
    with pytest.raises(SimulationDiverged, match="diverged at step 1"):
        solver.step(state, None, 0.004, lambda s, r: torch.full_like(s.velocities, 1e5))


@pytest.mark.slow
def test_hydrostatic_quick_pressure_is_rho_g_d():
    out = validate.hydrostatic_check("dfsph", True, CPU)
    assert out["finite"] and out["wall_crossings"] == 0
    assert out["density_max_deviation"] < 0.001  # incompressible: 10 x below WCSPH's
    deep = [r for r in out["pressure_layers"] if r["depth_m"] >= 0.1]
    # deep layers: rho g d within 4 % (measured 3.6 %; the 2 % criterion holds at the default
    # 3D size, where DFSPH measures 1.7 %: docs/BENCHMARKS.md, "DFSPH against WCSPH")
    assert deep and max(abs(r["rel_error"]) for r in deep) < 0.04
    assert out["steps"] < 100  # 0.4 s in steps of 5 ms (WCSPH: about 2,000)


@pytest.mark.slow
def test_dam_break_quick_against_splishsplash_dfsph():
    out = validate.dam_break_check("dfsph", True, CPU)
    assert out["finite"] and out["wall_crossings"] == 0 and out["rollbacks"] == 0
    checked = [abs(p["rel_error"]) for p in out["peer_points"] if p["checked"]]
    assert len(checked) == 51
    # a / 16 against the peer's a / 40 (measured: max 5.5 % with a fixed 0.2 h skin, 7.2 % with
    # sph.skin: auto, which reorders the sums; the criterion, 3 %, is at a / 40)
    assert max(checked) < 0.09
    assert out["steps"] < 400


def test_the_guided_stage_builds_dfsph_from_the_config_and_its_forces_act():
    cfg = Config(sph=replace(SPHConfig(), solver="dfsph"),
                 fluid=replace(FluidConfig(), spacing=0.02, depth=0.1))
    block = block_from_config(cfg, 0.2, 0.2)
    solver = guided_solver(block, cfg, CPU)
    assert isinstance(solver, DFSPHSolver) and solver.box.periodic[0]
    state, cache, _ = solver.advance(solver.initial_state(block.lattice()), 0.1)
    top = float(state.positions[:, -1].max())
    # a traction that lifts the particles near x = 0 (guidance forces enter the prediction)
    lift = lambda s, r: torch.where(  # noqa: E731
        (s.positions[:, :1] < 0.05), torch.tensor([0.0, 0.0, 20.0]), torch.zeros(3)
    )
    state, cache, stats = solver.advance(state, 0.05, dt_max=0.001, external_acceleration=lift,
                                         cache=cache)
    lifted = state.positions[:, 0] < 0.05
    assert float(state.positions[lifted, -1].max()) > top + 0.005
    assert max(s.density_error for s in stats) < 0.01 and all(s.dt <= 0.001 for s in stats)
