"""Weakly compressible SPH (Becker & Teschner 2007) with particle walls and a divergence guard.

Per step, for fluid particles ``i`` and sources ``j`` (fluid particles and boundary particles):

* density by summation ``rho_i = sum_j m_j W_ij``; boundary particles contribute with their
  volume-weighted mass ``psi_b = rho_0 V_b`` (Akinci et al. 2012, :mod:`~torchfluid.sph.boundary`);
* Tait equation of state ``p = B ((rho / rho_0)^gamma - 1)``, ``B = rho_0 c^2 / gamma``, clamped at
  0 at the free surface; the speed of sound ``c`` is configured or ``10 v_max``;
* symmetric pressure acceleration ``-sum_j m_j (p_i / rho_i^2 + p_j / rho_j^2) grad W_ij``; a
  boundary particle ``b`` carries the pressure of the fluid around it, extrapolated
  hydrostatically (Adami et al. 2012, ``sph.boundary_pressure = "adami"``), so that a pair with a
  wall is symmetric like a fluid pair and the hydrostatic state is consistent at walls;
* Monaghan artificial viscosity ``Pi_ij = -alpha c h' mu_ij / rho_ij`` for approaching pairs, with
  ``h' = h / 2`` the smoothing length, ``mu_ij = v_ij . x_ij / (r^2 + 0.01 h'^2)``; walls use their
  own ``alpha`` (``sph.boundary_viscosity``, 0 = free slip);
* gravity along the last axis, plus an optional external acceleration hook;
* symplectic Euler (kick, then drift with the new velocity), periodic wrap on lateral axes;
* adaptive ``dt = min(dt_max, cfl h' / (c + v_max), force_cfl sqrt(h' / a_max))`` with the
  smoothing length ``h' = h / 2`` (Becker & Teschner's ``h``), never below
  ``dt_min`` (hitting it is reported in :class:`StepStats`);
* a divergence guard: non-finite values, a speed above ``max_speed``, a particle more than one
  spacing beyond a wall, or a density error above ``max_density_error`` fail the step; the
  solver rolls back to the step's input state, halves dt and retries; after ``max_failures``
  halvings it raises :class:`SimulationDiverged` naming the step, the time and the measure.

Pair sums use a dense Verlet neighbor list (:class:`~torchfluid.sph.neighbors.NeighborList`) over
fluid and boundary particles together; ``sph.compile`` runs the two pair passes through
``torch.compile`` (same numbers, fused kernels). The solver holds constants only: the list and
what a step derived from it at its new positions pass to the next step explicitly, in a
:class:`StepCache` (``state, cache, stats = solver.step(state, cache)``, after jax-md's
``state, nbrs = step(state, nbrs)``).

Example:
    >>> import torch
    >>> from torchfluid.config import SPHConfig
    >>> solver = WCSPHSolver((0.0, 0.0), (0.2, 0.2), spacing=0.02, config=SPHConfig(periodic=False))
    >>> state = solver.initial_state(lattice_block((0.0, 0.0), (0.1, 0.1), 0.02))
    >>> state, cache, stats = solver.advance(state, duration=0.01)
    >>> round(state.time, 6), stats[-1].rollbacks, cache.positions is state.positions
    (0.01, 0, True)
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import torch
from torch import Tensor

from torchfluid.config import SPHConfig
from torchfluid.errors import ConfigError, SimulationDiverged
from torchfluid.sph._compile import maybe_compile
from torchfluid.sph.boundary import boundary_volumes, box_boundary_particles, tank_interior
from torchfluid.sph.kernels import cubic_spline, cubic_spline_and_grad_factor
from torchfluid.sph.neighbors import (
    Box,
    NeighborList,
    _sum_squares,
    build_neighbor_list,
    sum_over_pairs,
    update_neighbor_list,
    wrap_positions,
)
from torchfluid.sph.state import FluidState, lattice_block

__all__ = [
    "ExternalAcceleration",
    "StepCache",
    "StepStats",
    "WCSPHSolver",
    "lattice_block",
    "tait_pressure",
]

# Up to this many neighbor-matrix entries (N x M) the density pass keeps the pair geometry for
# the force pass. Beyond it, storing and reloading 4 floats per entry cost more than the gather of
# the source positions it saves (a 256k block, 15 M entries, ran 10 % slower with it).
_KEEP_GEOMETRY_ENTRIES = 1 << 23
#: ``sph.skin: auto``: a rebuild of the Verlet list costs about this many steps on it (1.7 at
#: 1.6k particles eager, 1-3 at 64k eager and compiled: docs/BENCHMARKS.md "SPH engine").
SKIN_REBUILD_STEPS = 2.0
#: ``sph.skin: auto``: the skin stays within these fractions of h.
SKIN_RANGE = (0.05, 0.3)
#: ``sph.skin: auto``: the skin (fraction of h) of a list built without a step length to size it.
SKIN_WITHOUT_SPEED = 0.2

ExternalAcceleration = Callable[[FluidState, Tensor], Tensor]
"""``f(state, densities) -> (N, d)`` acceleration in m/s^2 added to the internal forces."""


@dataclass(frozen=True)
class StepStats:
    """What one solver step did (plain Python numbers, for logging).

    Attributes:
        step: index of the state this step produced.
        time: simulated time after the step, s.
        dt: the step actually taken (after any halving), s.
        dt_bound: the stability bound ``min(CFL, force)`` at the step's start, s.
        dt_min_hit: the bound was below ``dt_min`` and ``dt_min`` was used instead.
        max_speed: largest particle speed after the step, m/s.
        density_error: largest compression ``max(rho / rho_0 - 1)`` after the step.
        mean_neighbors: mean number of particles (fluid + boundary, itself included) within h.
        rollbacks: guard failures in this step (each one halved dt).
        rebuilt: whether the neighbor list was rebuilt.
        failure: the last guard failure of this step, or "" when none.
        pressure_iterations: sweeps of a pressure solver in this step (0: WCSPH has none).
        divergence_iterations: sweeps of a divergence-free solver in this step (0: none).
    """

    step: int
    time: float
    dt: float
    dt_bound: float
    dt_min_hit: bool
    max_speed: float
    density_error: float
    mean_neighbors: float
    rollbacks: int
    rebuilt: bool
    failure: str = ""
    pressure_iterations: int = 0
    divergence_iterations: int = 0


@dataclass(frozen=True, eq=False)
class StepCache:
    """What one :meth:`WCSPHSolver.step` hands the next: the Verlet list and what the step
    derived from it at its new positions (a frozen value, like :class:`FluidState`).

    Passing the cache a step returned to the next step (``state, cache, stats =
    solver.step(state, cache)``) keeps the list while no particle has moved more than half the
    skin, and reuses the densities, pair geometry and tables that the divergence guard computed
    at the new positions instead of computing them again. ``cache=None`` starts from the state
    alone: a new list and every table computed afresh. Both follow the same physics but not the
    same bits: a list built at other positions holds the same pairs within h in another order
    and padding, which changes the rounding of the sums. A stretch of steps that must be
    reproducible from its start (a resumed run starts from a checkpoint, which holds no cache)
    therefore starts with ``cache=None``, or from :meth:`WCSPHSolver.cache_for_list` of the state
    and a list that the checkpoint holds too.

    A cache belongs to the tensors it was computed from, compared by identity (``is``), not by
    value: ``positions`` for the list and the fields derived at the positions, ``velocities``
    for the velocity fields. The solver never writes into a tensor, so a state it returned holds
    those very tensors; a state with other tensors (edited positions, a loaded checkpoint) gets
    them recomputed, with the list updated from ``neighbors``. Tensors of a state must not be
    modified in place while a cache of them is in use.

    Attributes:
        positions: (N, d) the positions the fields from ``neighbors`` to ``boundary_pairs`` were
            computed at.
        neighbors: the fluid + boundary Verlet list, valid at ``positions``; the next step
            updates it (:func:`~torchfluid.sph.neighbors.update_neighbor_list`).
        matrix: (N, M) ``neighbors.neighbors`` cut to its widest row, contiguous: the layout the
            pair passes read.
        masses: (N, M) the source mass of every entry of ``matrix`` (0 for padding).
        alphas: (N, M) the artificial-viscosity alpha of every entry of ``matrix``:
            ``sph.viscosity`` for fluid sources, ``sph.boundary_viscosity`` for the others; None
            for compiled passes (they take it from the index).
        position_columns: (d, N) ``positions`` by axis (:func:`columns`).
        source_positions: the positions of the pair passes' sources (fluid, boundary, then the
            ghost that padding entries point to) in the layout the passes gather
            (:func:`gather_fields`): (d, N + Nb + 1) by axis for eager passes,
            (N + Nb + 1, d) by source for compiled ones.
        densities: (N,) summation densities at ``positions``, kg/m^3.
        counts: (N,) number of sources (fluid and boundary, itself included) within h.
        geometry: the pair geometry ``(dx_0, .., dx_{d-1}, F[, r^2])`` of every entry of
            ``matrix`` (:func:`density_pass`; ``r^2`` for eager passes only), or ``()`` for
            lists too large to keep it.
        boundary_pairs: (fluid row, boundary index) of every fluid-boundary entry of
            ``neighbors``, or None until a force pass needs them.
        velocities: (N, d) the velocities that the next two fields belong to, or None.
        velocity_columns: (d, N) ``velocities`` by axis, or None.
        max_speed: the largest speed of ``velocities`` as the guard measured it (m/s), or None.
        pressure_tables: what a pressure solver derived at ``positions`` (DFSPH's
            :class:`~torchfluid.sph.dfsph.PressureTables`), or None.
        stiffness: per-unknown values a pressure solver carries to the next step (DFSPH's
            warm start ``(kappa, kappa_v dt, dt)``: the density solver's pressures, the
            divergence solver's impulses and the step), or None.
    """

    positions: Tensor
    neighbors: NeighborList
    matrix: Tensor
    masses: Tensor
    alphas: Tensor | None
    position_columns: Tensor
    source_positions: Tensor
    densities: Tensor
    counts: Tensor
    geometry: tuple[Tensor, ...] = ()
    boundary_pairs: tuple[Tensor, Tensor] | None = None
    velocities: Tensor | None = None
    velocity_columns: Tensor | None = None
    max_speed: float | None = None
    pressure_tables: object | None = None
    stiffness: tuple[Tensor, Tensor, float] | None = None


def columns(t: Tensor) -> Tensor:
    """``t`` (N, d) as a contiguous (d, N) tensor: the layout of the compiled passes.

    Stacking the columns is about 3x faster than ``t.t().contiguous()`` on CPU.
    """
    return torch.stack(t.unbind(1))


def guard_figures(x_t: Tensor, v_t: Tensor) -> Tensor:
    """What the divergence guard reads of a candidate state (positions and velocities as (d, N)
    :func:`columns`), in one tensor of 2 d + 1: the smallest and the largest coordinate per
    axis, then the largest squared speed. NaN or inf anywhere makes some figure non-finite."""
    return torch.cat([x_t.amin(1), x_t.amax(1), _sum_squares(v_t, 0).amax()[None]])


def count_outside(x: Tensor, lower: Tensor, upper: Tensor) -> Tensor:
    """Number (0-d) of coordinates of ``x`` (N, d) below ``lower`` or above ``upper`` (d,)."""
    pairs = zip(x.unbind(1), lower, upper, strict=True)
    return sum((c < lo).sum() + (c > hi).sum() for c, lo, hi in pairs)


def tait_pressure(
    densities: Tensor, rest_density: float, stiffness: float, gamma: float, clamp: bool = True
) -> Tensor:
    """Tait equation of state ``p = B ((rho / rho_0)^gamma - 1)``, optionally clamped at 0.

    Example:
        >>> tait_pressure(torch.tensor([990.0, 1000.0, 1010.0]), 1000.0, 1e5, 7.0).round()
        tensor([   0.,    0., 7214.])
    """
    p = stiffness * (torch.pow(densities * (1.0 / rest_density), gamma) - 1.0)
    return torch.clamp(p, min=0.0) if clamp else p


# --------------------------------------------------------------------------- pair passes


def sound_speed(cfg: SPHConfig, fluid_height: float, flow_speed: float | None = None) -> float:
    """The speed of sound of a fluid ``fluid_height`` deep, m/s: ``sph.sound_speed``, else ten
    times ``sph.v_max``, else ten times the larger of the flow's speed and ``sqrt(g H)``.

    Ten times both keeps the density within 1 % of rest under the flow's dynamic pressure and
    under the column's own weight (Monaghan's criterion: ``c^2 >= max(V^2, g H) / 0.01``).
    ``flow_speed`` is the largest speed the flow is expected to reach; None means the fall speed
    ``sqrt(2 g H)`` of a dam break, the fastest a fluid of that depth gets under gravity alone.

    Example:
        >>> round(sound_speed(SPHConfig(), 0.2), 2)  # the fall speed
        19.81
        >>> round(sound_speed(SPHConfig(), 0.2, flow_speed=0.2), 2)  # a slow guided flow
        14.01
    """
    return _sound_speed_rule(cfg, fluid_height, flow_speed)[0]


def sound_speed_source(cfg: SPHConfig, fluid_height: float, flow_speed: float | None = None) -> str:
    """What :func:`sound_speed` takes for these arguments, in words (for a run's log).

    Example:
        >>> sound_speed_source(SPHConfig(), 0.2, flow_speed=0.26)
        "10 sqrt(g H) of the fluid 0.2 m deep; the input's surface moves at up to 0.26 m/s"
    """
    return _sound_speed_rule(cfg, fluid_height, flow_speed)[1]


def _sound_speed_rule(
    cfg: SPHConfig, fluid_height: float, flow_speed: float | None
) -> tuple[float, str]:
    """:func:`sound_speed` and :func:`sound_speed_source` together: the rule in one place."""
    if cfg.sound_speed is not None:
        return float(cfg.sound_speed), "sph.sound_speed"
    floor = math.sqrt(cfg.gravity * fluid_height)
    if cfg.v_max is not None:
        v_max, source = cfg.v_max, f"10 sph.v_max = 10 x {cfg.v_max:g} m/s"
    elif flow_speed is None:
        v_max = math.sqrt(2.0 * cfg.gravity * fluid_height)
        source = f"10 sqrt(2 g H), the fall speed of the fluid {fluid_height:.3g} m deep"
    elif flow_speed > floor:
        v_max = float(flow_speed)
        source = (f"10 times the input surface's largest speed, {flow_speed:.2g} m/s, above "
                  f"sqrt(g H) = {floor:.2g} m/s")
    else:
        v_max = floor
        source = (f"10 sqrt(g H) of the fluid {fluid_height:.3g} m deep; the input's surface "
                  f"moves at up to {flow_speed:.2g} m/s")
    if not v_max > 0:
        raise ValueError(
            "cannot derive the speed of sound: gravity or fluid height is 0; "
            "set sph.sound_speed or sph.v_max"
        )
    return 10.0 * v_max, source


def gather_fields(table: Tensor, nbrs: Tensor, by_source: bool = False) -> list[Tensor]:
    """The K fields of a per-source table at the neighbor matrix (N, M): K tensors (N, M),
    gathered in one call.

    The table is (K, S), one row per field, and the fields come out contiguous, which the
    operations that read them run faster on (eager passes). With ``by_source`` it is (S, K),
    one row per source, and the fields are strided views: a fused kernel loads all K fields of a
    source from one cache line (compiled passes; docs/BENCHMARKS.md, "The pair passes'
    gathers").
    """
    flat = nbrs.reshape(-1)
    if by_source:
        return list(table.index_select(0, flat).view(*nbrs.shape, table.shape[1]).unbind(-1))
    return list(table.index_select(1, flat).view(table.shape[0], *nbrs.shape).unbind(0))


def pair_displacements(
    x_t: Tensor, g: list[Tensor], period: Tensor, inv_period: Tensor, use_period: bool, dim: int
) -> tuple[list[Tensor], Tensor]:
    """Per-axis displacements ``x_i - x_j`` (each (N, M)) and their squared norm, from the
    query positions ``x_t`` (d, N) and the sources' positions at the entries ``g``
    (:func:`gather_fields`); minimum image on the periodic axes with ``use_period``."""
    parts = []
    for k in range(dim):
        dk = x_t[k].unsqueeze(1) - g[k]
        if use_period:
            dk = dk - period[k] * torch.round(dk * inv_period[k])
        parts.append(dk)
    return parts, _dot(parts, parts)


def _dot(a: list[Tensor], b: list[Tensor]) -> Tensor:
    """``sum_k a_k b_k`` of per-axis tensors, one fused multiply-add per axis after the first."""
    out = a[0] * b[0]
    for ak, bk in zip(a[1:], b[1:], strict=True):
        out = torch.addcmul(out, ak, bk)
    return out


def density_pass(
    x_t: Tensor,
    src_x: Tensor,
    nbrs: Tensor,
    masses: Tensor,
    period: Tensor,
    inv_period: Tensor,
    use_period: bool,
    h: float,
    dim: int,
    keep_geometry: bool = True,
    keep_distance: bool = True,
    by_source: bool = False,
) -> tuple[Tensor, Tensor, list[Tensor]]:
    """Summation density (N,), the number of sources within ``h`` (N,) and the pair geometry.

    Args:
        x_t: (d, N) query positions, one row per axis.
        src_x: (d, S) source positions by axis, or (S, d) with ``by_source``
            (:func:`gather_fields`); the last source is a ghost that padding entries of
            ``nbrs`` point to.
        nbrs: (N, M) source indices.
        masses: (N, M) mass of the source of every entry (0 for padding); the masses are static,
            so the solver gathers them once per neighbor list (:meth:`WCSPHSolver._entries`).

    Returns:
        ``(rho, count, geometry)``; ``geometry`` is ``[dx_0, .., dx_{d-1}, F, r^2]``, each
        (N, M): the displacements ``x_i - x_j``, the gradient factor ``F = (dW/dr) / r`` and the
        squared distance of every entry. :func:`acceleration_pass` reuses it at the same
        positions instead of gathering the source positions again. With
        ``keep_geometry=False`` it is ``[]`` (large lists: there, storing and reloading it costs
        more than the gather it saves); with ``keep_distance=False`` it ends at ``F`` (compiled
        passes recompute ``r^2`` from the displacements they load anyway for less than storing
        it costs).
    """
    g = gather_fields(src_x, nbrs, by_source)
    dx, r2 = pair_displacements(x_t, g, period, inv_period, use_period, dim)
    w, grad_factor = cubic_spline_and_grad_factor(torch.sqrt(r2), h, dim)
    mw = masses * w
    geometry = [*dx, grad_factor, *([r2] if keep_distance else [])] if keep_geometry else []
    return mw.sum(1), torch.count_nonzero(mw, dim=1), geometry


def acceleration_pass(
    v_t: Tensor,
    rho: Tensor,
    p_over_rho2: Tensor,
    src_table: Tensor,
    nbrs: Tensor,
    masses: Tensor,
    alphas: Tensor | None,
    geometry: list[Tensor],
    n_fluid: int,
    h: float,
    dim: int,
    sound_speed: float,
    alpha_fluid: float,
    alpha_boundary: float,
    mirror_boundary: float,
    x_t: Tensor,
    src_x: Tensor,
    period: Tensor,
    inv_period: Tensor,
    use_period: bool,
    by_source: bool = False,
) -> Tensor:
    """Pressure + artificial-viscosity acceleration (N, d) from a dense list.

    ``src_table`` holds velocities (d), density and ``p / rho^2`` of every source, (d + 2, S)
    by field or (S, d + 2) with ``by_source``, as ``src_x`` (:func:`gather_fields`); ``masses`` and
    ``alphas`` (N, M) the source mass (0 for the ghost source of padding entries) and the
    viscosity alpha of every entry (per list: :class:`StepCache`). ``alphas=None`` takes
    ``alpha_boundary`` for sources ``j >= n_fluid`` and ``alpha_fluid`` for the others from the
    index (compiled passes: cheaper than loading a matrix).
    ``geometry`` is the pair geometry of :func:`density_pass` at the same positions, or ``[]``:
    then it is computed here from ``x_t`` (d, N) and the source positions ``src_x``.
    Sources ``j >= n_fluid`` are boundary particles (and the ghost); with pressure mirroring
    (``mirror_boundary = 1``) the pressure term of a pair with one is
    ``2 p_i / rho_i^2 + p_j / rho_j^2``, else every pair's is ``p_i / rho_i^2 + p_j / rho_j^2``.

    The viscosity ``-alpha c h' mu / rho_bar`` of an approaching pair is written as
    ``-2 alpha c h' min(v_ij . x_ij, 0) / ((r^2 + 0.01 h'^2) (rho_i + rho_j))``, without a
    select, and enters the pressure term in one fused multiply-divide.
    """
    g = gather_fields(src_table, nbrs, by_source)
    if not geometry:
        gx = gather_fields(src_x, nbrs, by_source)
        dx, r2 = pair_displacements(x_t, gx, period, inv_period, use_period, dim)
        geometry = [*dx, cubic_spline_and_grad_factor(torch.sqrt(r2), h, dim)[1], r2]
    dx, grad_factor = geometry[:dim], geometry[dim]
    r2 = geometry[dim + 1] if len(geometry) > dim + 1 else _dot(dx, dx)
    if alphas is None:
        alphas = torch.where(nbrs >= n_fluid, alpha_boundary, alpha_fluid)
    dv = [v_t[k].unsqueeze(1) - g[k] for k in range(dim)]
    approach = torch.clamp(_dot(dv, dx), max=0.0)
    rho_j, p_j = g[dim], g[dim + 1]
    p_i = p_over_rho2.unsqueeze(1)
    if mirror_boundary:
        p_i = p_i * (1.0 + torch.where(nbrs >= n_fluid, mirror_boundary, 0.0))
    h_s = 0.5 * h
    rho_sum = rho.unsqueeze(1) + rho_j
    pressure_visc = torch.addcdiv(
        p_i + p_j, alphas * approach, (r2 + 0.01 * h_s * h_s) * rho_sum,
        value=-2.0 * sound_speed * h_s,
    )
    coef = (masses * grad_factor) * pressure_visc
    return -torch.stack([(coef * dx[k]).sum(1) for k in range(dim)], dim=1)


def boundary_pressure_pass(
    x: Tensor,
    rho: Tensor,
    pressure: Tensor,
    boundary_x: Tensor,
    fluid_index: Tensor,
    boundary_index: Tensor,
    n_boundary: int,
    period: Tensor,
    inv_period: Tensor,
    use_period: bool,
    h: float,
    dim: int,
    gravity: float,
) -> Tensor:
    """Adami et al. 2012 (Eq. 27) wall pressures (Nb,) from fluid-boundary pairs.

    ``p_b = (sum_f p_f W_bf + g sum_f rho_f (z_f - z_b) W_bf) / sum_f W_bf``, clamped at 0; 0 for
    boundary particles without fluid within ``h``.
    """
    dx = x.index_select(0, fluid_index) - boundary_x.index_select(0, boundary_index)
    if use_period:
        dx = dx - period * torch.round(dx * inv_period)
    w = cubic_spline(torch.sqrt((dx * dx).sum(-1)), h, dim)
    vals = torch.stack(
        [
            w,
            pressure.index_select(0, fluid_index) * w,
            rho.index_select(0, fluid_index) * dx[:, -1] * w,
        ],
        dim=1,
    )
    sums = sum_over_pairs(vals, boundary_index, n_boundary)
    weight = sums[:, 0]
    p_b = (sums[:, 1] + gravity * sums[:, 2]) / torch.clamp(weight, min=1e-30)
    return torch.where(weight > 0, torch.clamp(p_b, min=0.0), torch.zeros_like(p_b))


# --------------------------------------------------------------------------- solver


class WCSPHSolver:
    """WCSPH in a box tank ``[lo, hi]`` (walls + floor, open top by default), 2D or 3D.

    The last axis is vertical. With ``config.periodic`` the lateral axes wrap (open water: only
    the floor is a wall). The solver holds constants and the boundary particles only; states are
    immutable :class:`FluidState` values, and the Verlet list and what a step derived from it
    pass from step to step in an immutable :class:`StepCache`.

    Args:
        lo, hi: inner corners of the tank (2 or 3 numbers); fluid must stay inside.
        spacing: particle spacing in metres; particle mass is ``rho_0 * spacing^d``.
        config: solver settings (:class:`~torchfluid.config.SPHConfig`); None: its defaults in a
            walled tank (``periodic=False``).
        device, dtype: of all tensors (states must match).
        fluid_height: depth H of the fluid for the speed of sound when neither
            ``config.sound_speed`` nor ``config.v_max`` is set (:func:`sound_speed`); default
            ``hi[-1] - lo[-1]``.
        flow_speed: the largest speed the flow is expected to reach, m/s, for the speed of
            sound; None = the fall speed ``sqrt(2 g H)``.
        closed_top: add a lid at ``hi[-1]``.

    Example:
        >>> solver = WCSPHSolver((0, 0, 0), (0.2, 0.2, 0.2), spacing=0.02)
        >>> round(solver.h, 6), round(solver.sound_speed, 2)
        (0.04, 19.81)
    """
    #: What the error of a diverged step advises.
    divergence_advice = (
        "Reduce sph.dt_max or sph.cfl, raise sph.sound_speed, or weaken the external forces."
    )

    def __init__(
        self,
        lo: Sequence[float],
        hi: Sequence[float],
        spacing: float,
        config: SPHConfig | None = None,
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
        fluid_height: float | None = None,
        flow_speed: float | None = None,
        closed_top: bool = False,
    ) -> None:
        cfg = config if config is not None else SPHConfig(periodic=False)
        dim = len(lo)
        if len(hi) != dim or dim not in (2, 3):
            raise ValueError(f"lo and hi must both have length 2 or 3, got {len(lo)} and {len(hi)}")
        if not spacing > 0:
            raise ValueError(f"spacing must be > 0, got {spacing}")
        if any(not float(b) > float(a) for a, b in zip(lo, hi, strict=True)):
            raise ValueError(f"hi must be > lo on every axis, got lo={tuple(lo)} hi={tuple(hi)}")
        self.config = cfg
        self.dim = dim
        self.lo = tuple(float(v) for v in lo)
        self.hi = tuple(float(v) for v in hi)
        self.spacing = float(spacing)
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.dtype = dtype
        self.h = cfg.smoothing_ratio * self.spacing
        self.smoothing_length = 0.5 * self.h
        self.rest_density = cfg.rest_density
        self.mass = cfg.rest_density * self.spacing**dim
        self.gamma = cfg.gamma
        ceilings = {"sph.dt_max": cfg.dt_max}
        if cfg.solver == "dfsph":
            ceilings["sph.dfsph_dt_max"] = cfg.dfsph_dt_max
        for key, ceiling in ceilings.items():
            if cfg.dt_min > ceiling:
                raise ConfigError(f"sph.dt_min = {cfg.dt_min:g} s is above {key} = "
                                  f"{ceiling:g} s; the adaptive step lies between them")
        height = fluid_height if fluid_height is not None else self.hi[-1] - self.lo[-1]
        self.sound_speed = sound_speed(cfg, height, flow_speed)
        self.stiffness = cfg.rest_density * self.sound_speed**2 / cfg.gamma
        periodic = tuple([cfg.periodic] * (dim - 1) + [False])
        self.box = Box(self.lo, self.hi, periodic)
        self.auto_skin = cfg.skin == "auto"
        #: the skin of a list built without a step length (absolute); see :meth:`skin_for`
        self.skin = (SKIN_WITHOUT_SPEED if self.auto_skin else float(cfg.skin)) * self.h
        # ``auto`` is a run's decision (the pipeline's); a solver built on its own runs eagerly.
        self.compile = cfg.compile is True
        self.closed_top = bool(closed_top)
        layers = cfg.boundary_layers or math.ceil(cfg.smoothing_ratio - 1e-9)
        self.boundary_positions = box_boundary_particles(
            self.lo,
            self.hi,
            self.spacing,
            layers,
            periodic=periodic,
            closed_top=closed_top,
            device=self.device,
            dtype=dtype,
        )
        interior = tank_interior(self.lo, self.hi, self.spacing)
        volumes = boundary_volumes(
            self.boundary_positions.double().cpu(), self.h, self.box, virtual_fluid=interior
        )
        self.boundary_masses = (cfg.rest_density * volumes).to(dtype)
        gravity = [0.0] * dim
        gravity[-1] = -cfg.gravity
        self.gravity = torch.tensor(gravity, device=self.device, dtype=dtype)
        period, inv_period = self.box.period_tensors(self.device, dtype)
        self._period, self._inv_period = period, inv_period
        self._use_period = self.box.any_periodic
        self._mirror_boundary = 1.0 if cfg.boundary_pressure == "mirror" else 0.0
        # the boundary part (plus the ghost row) of the pair passes' per-source tables
        self._sources = self._static_sources()
        # the guard's wall limits as floats (it compares per-axis extremes against them)
        self._guard_limits = tuple(b.tolist() for b in self._wall_bounds(self.spacing))

    # ----------------------------------------------------------------- public helpers

    @property
    def n_boundary(self) -> int:
        return self.boundary_positions.shape[0]

    def lattice(self, lo: Sequence[float], hi: Sequence[float], **kwargs: object) -> Tensor:
        """:func:`lattice_block` with this solver's spacing, device and dtype."""
        return lattice_block(lo, hi, self.spacing, device=self.device, dtype=self.dtype, **kwargs)

    def initial_state(
        self, positions: Tensor, velocities: Tensor | None = None, time: float = 0.0
    ) -> FluidState:
        """A state (velocities default to 0) with its densities computed with a new list."""
        self._check_positions(positions)
        v = torch.zeros_like(positions) if velocities is None else velocities
        state = FluidState(positions, v, time=time)
        return state.replace(densities=self._cache_at(state.positions, None).densities)

    def densities(self, state: FluidState, *, cache: StepCache | None = None) -> Tensor:
        """Summation densities (N,) of ``state`` (fluid + boundary contributions).

        With the ``cache`` of the step that returned ``state`` they are the step's own (the ones
        the next step uses); without one they are computed with a new list.
        """
        self._check_state(state)
        self._check_cache(cache)
        return self._cache_at(state.positions, cache).densities

    def pressures(self, densities: Tensor) -> Tensor:
        """Tait pressures (N,) in Pa for ``densities`` (clamped at 0 if configured)."""
        return tait_pressure(
            densities,
            self.rest_density,
            self.stiffness,
            self.gamma,
            self.config.clamp_negative_pressure,
        )

    def state_pressures(self, state: FluidState, cache: StepCache | None = None) -> Tensor:
        """Pressure (N,) in Pa of ``state``: the equation of state at its densities (``cache``
        is for solvers whose pressure is not a function of the density alone)."""
        rho = state.densities if state.densities is not None else self.densities(state)
        return self.pressures(rho)

    def skin_for(self, step_length: float | None) -> float:
        """The skin (absolute) of a list built where the fastest particle moves ``step_length``
        per step (None: not known, :attr:`skin`).

        A wider skin makes every step's pair passes longer (the list's entries grow as
        ``(1 + s/h)^d``) and its rebuilds rarer (one per ``s / (2 step_length)`` steps). With a
        rebuild costing :data:`SKIN_REBUILD_STEPS` steps, the sum is least near
        ``s/h = sqrt(2 R u / d)``, ``u = step_length / h``; ``sph.skin: auto`` takes that within
        :data:`SKIN_RANGE`, a fixed ``sph.skin`` is returned as it is.

        Example:
            >>> solver = WCSPHSolver((0.0, 0.0, 0.0), (0.2, 0.2, 0.2), spacing=0.02)
            >>> round(solver.skin_for(0.0) / solver.h, 3)  # at rest: the narrowest skin
            0.05
            >>> round(solver.skin_for(0.002) / solver.h, 3)  # 5 % of h per step
            0.258
        """
        if not self.auto_skin or step_length is None:
            return self.skin
        u = max(0.0, float(step_length)) / self.h
        fraction = math.sqrt(2.0 * SKIN_REBUILD_STEPS * u / self.dim)
        return min(max(fraction, SKIN_RANGE[0]), SKIN_RANGE[1]) * self.h

    def build_neighbors(self, positions: Tensor, skin: float | None = None) -> NeighborList:
        """A fresh fluid+boundary Verlet list for ``positions`` (radius h, skin ``skin`` or the
        solver's :attr:`skin`)."""
        return build_neighbor_list(
            positions,
            self.h,
            skin=self.skin if skin is None else skin,
            static_sources=self.boundary_positions,
            box=self.box,
            compile=self.compile,
        )

    def neighbor_list(
        self, positions: Tensor, cache: StepCache | None = None, step_length: float | None = None
    ) -> NeighborList:
        """The fluid+boundary Verlet list at ``positions``.

        That is the ``cache``'s list itself when the cache is for these positions, else the
        cache's list updated (rebuilt once a particle has moved more than half the skin), and a
        new list without a cache. A list built here takes :meth:`skin_for` ``step_length`` (the
        fastest particle's step, when the caller knows it). Nothing is stored: a step passes the
        list on in its cache.
        """
        self._check_cache(cache)
        if cache is not None and cache.positions is positions:
            return cache.neighbors
        return self._list_at(positions, None if cache is None else cache.neighbors, step_length)

    def _list_at(
        self, positions: Tensor, nl: NeighborList | None, step_length: float | None
    ) -> NeighborList:
        """``nl`` updated to ``positions`` (rebuilt past half its skin), or a new list where
        there is none or it is of another particle count."""
        skin = self.skin_for(step_length)
        if nl is None or nl.n_query != positions.shape[0]:
            nl = self.build_neighbors(positions, skin)
        else:
            nl = update_neighbor_list(nl, positions, compile=self.compile, skin=skin)
        if nl.overflowed:  # pragma: no cover - the solver's lists grow instead
            raise RuntimeError("neighbor list overflowed")
        return nl

    def cache_for_list(self, state: FluidState, neighbors: NeighborList) -> StepCache:
        """A cache at ``state`` from ``neighbors`` alone, the list a step handed on (updated to
        the state's positions first): every table is computed afresh from it, so a stretch of
        steps that starts from ``(state, neighbors)`` is reproducible from those two, as one
        started with ``cache=None`` is from the state, for one density pass instead of a
        neighbour search as well (a checkpoint holds the list: :mod:`torchfluid.pipeline`).

        Raises:
            ValueError: ``neighbors`` is not one of this solver's lists (another radius or
                boundary; a list of another particle count is rebuilt).
        """
        self._check_state(state)
        return self._cache_at(state.positions, None, neighbors=self._own_list(neighbors))

    def _own_list(self, nl: NeighborList) -> NeighborList:
        """``nl`` with this solver's boundary tensor as its static sources (a loaded list holds
        a copy), after checking that it is one of this solver's lists."""
        mine, theirs = self.boundary_positions, nl.static_sources
        if theirs is mine and nl.radius == self.h:  # the list a step of this solver handed on
            return nl
        same = (nl.radius == self.h and (mine is None) == (theirs is None)
                and (mine is None or torch.equal(mine, theirs.to(mine))))
        if not same:
            raise ValueError(
                f"a neighbour list of radius {nl.radius:g} and other boundary sources does not "
                f"belong to this solver (h {self.h:g})"
            )
        return replace(nl, static_sources=mine)

    def stable_dt(self, max_speed: float, max_acceleration: float) -> float:
        """The step bound ``min(cfl h' / (c + v_max), force_cfl sqrt(h' / a_max))``.

        ``h' = h / 2`` is the smoothing length (Becker & Teschner's and Monaghan's ``h``; the
        cubic spline's support is ``2 h'``), so ``cfl = 0.4`` gives an acoustic Courant number
        ``c dt / h' = 0.4``.
        """
        cfg = self.config
        length = self.smoothing_length
        bound = cfg.cfl * length / (self.sound_speed + max_speed)
        if max_acceleration > 0:
            bound = min(bound, cfg.force_cfl * math.sqrt(length / max_acceleration))
        return bound

    def acceleration(
        self,
        state: FluidState,
        external_acceleration: ExternalAcceleration | None = None,
        *,
        cache: StepCache | None = None,
    ) -> Tensor:
        """Total acceleration (N, d) of ``state``: pressure, viscosity, gravity, external.

        With the ``cache`` of the step that returned ``state`` it is the next step's (bitwise);
        without one it is computed with a new list.
        """
        self._check_state(state)
        self._check_cache(cache)
        rho, at_state = self._state_densities(state, cache, None, self.config.dt_max)
        return self._acceleration(state, rho, external_acceleration, at_state)[0]

    # ----------------------------------------------------------------- stepping

    def step(
        self,
        state: FluidState,
        cache: StepCache | None = None,
        dt: float | None = None,
        external_acceleration: ExternalAcceleration | None = None,
        *,
        dt_max: float | None = None,
    ) -> tuple[FluidState, StepCache, StepStats]:
        """One guarded symplectic-Euler step.

        Args:
            state: the current state (a solver output, or any state of matching shape/device).
            cache: what the step that returned ``state`` handed on (:class:`StepCache`), or None
                to start from ``state`` alone (a new neighbor list, every table recomputed).
            dt: fixed step in seconds; None = adaptive ``min(dt_max, stability bound)``, never
                below ``config.dt_min``. The guard may halve either.
            external_acceleration: ``f(state, densities) -> (N, d)`` m/s^2, evaluated once per step
                at ``state`` with its current densities (e.g. guidance forces).
            dt_max: upper bound of the adaptive step (default ``config.dt_max``).

        Returns:
            ``(new_state, new_cache, stats)``; ``new_state.densities`` holds the densities at its
            positions, and ``new_cache`` is what the next step takes with ``new_state``.

        Raises:
            SimulationDiverged: the guard failed ``config.max_failures + 1`` times in a row.

        Example:
            >>> solver = WCSPHSolver((0.0, 0.0), (0.1, 0.1), spacing=0.01)
            >>> state = solver.initial_state(solver.lattice((0.0, 0.0), (0.1, 0.05)))
            >>> s1, cache, _ = solver.step(state, None, 1e-4)
            >>> s2, cache2, stats = solver.step(s1, cache, 1e-4)
            >>> cache2.neighbors is cache.neighbors, cache2.neighbors.builds, stats.rebuilt
            (True, 1, False)
            >>> cache2.positions is s2.positions  # what the next step takes it with
            True
            >>> torch.equal(solver.densities(s2, cache=cache2), s2.densities)
            True
        """
        self._check_state(state)
        self._check_cache(cache)
        cfg = self.config
        rho, cache = self._state_densities(
            state, cache, dt, cfg.dt_max if dt_max is None else float(dt_max)
        )
        accel, cache = self._acceleration(state, rho, external_acceleration, cache)
        vmax0, amax0 = self._max_speed_and_acceleration(state.velocities, accel, cache)
        bound = self.stable_dt(vmax0, amax0) if math.isfinite(vmax0 + amax0) else 0.0
        dt0, dt_min_hit = self._step_size(dt, dt_max, bound)
        dt = dt0
        last_failure = ""
        rollbacks = 0
        builds = cache.neighbors.builds
        while True:
            new_v = state.velocities + dt * accel
            new_x = wrap_positions(state.positions + dt * new_v, self.box)
            failure, speed, err, count, checked = self._check_step(new_x, new_v, cache, dt)
            if checked is not None:  # a rejected try's list is where the next try's update starts
                cache = checked
            if not failure:
                break
            last_failure = failure
            rollbacks += 1
            if rollbacks > cfg.max_failures:
                raise self._diverged(state, failure, rollbacks, dt0, dt)
            dt *= 0.5
        rebuilt = cache.neighbors.builds != builds
        if cache.positions is new_x:
            densities = cache.densities
        else:  # no particles: the guard had nothing to measure
            densities = torch.zeros(0, device=new_x.device, dtype=new_x.dtype)
        new_state = FluidState(
            new_x, new_v, time=state.time + dt, step=state.step + 1, densities=densities
        )
        stats = StepStats(
            step=new_state.step,
            time=new_state.time,
            dt=dt,
            dt_bound=bound,
            dt_min_hit=dt_min_hit,
            max_speed=speed,
            density_error=err,
            mean_neighbors=count,
            rollbacks=rollbacks,
            rebuilt=rebuilt,
            failure=last_failure,
        )
        return new_state, cache, stats

    def _step_size(
        self, dt: float | None, dt_max: float | None, bound: float, cap: float | None = None
    ) -> tuple[float, bool]:
        """The step a try starts from, and whether ``config.dt_min`` was hit: ``dt`` (checked)
        when given, else ``min(dt_max, cap, bound)`` but at least ``dt_min``."""
        cfg = self.config
        if dt is not None:
            if not (dt > 0 and math.isfinite(dt)):
                raise ValueError(f"dt must be a finite number > 0, got {dt}")
            return float(dt), False
        limit = cfg.dt_max if dt_max is None else float(dt_max)
        if not limit > 0:
            raise ValueError(f"dt_max must be > 0, got {dt_max}")
        if cap is not None:
            limit = min(limit, cap)
        if bound < cfg.dt_min:
            return min(cfg.dt_min, limit), True
        return min(limit, bound), False

    def _diverged(
        self, state: FluidState, failure: str, rollbacks: int, dt0: float, dt: float
    ) -> SimulationDiverged:
        """The error of a step whose guard failed ``config.max_failures + 1`` times in a row."""
        return SimulationDiverged(
            f"SPH diverged at step {state.step + 1} (t = {state.time:.6g} s): {failure}; "
            f"rolled back {rollbacks - 1} times, halving dt from {dt0:.3g} s to "
            f"{dt:.3g} s (sph.max_failures = {self.config.max_failures}). "
            + self.divergence_advice
        )

    def advance(
        self,
        state: FluidState,
        duration: float,
        dt_max: float | None = None,
        external_acceleration: ExternalAcceleration | None = None,
        *,
        dt: float | None = None,
        callback: Callable[[FluidState, StepStats], None] | None = None,
        cache: StepCache | None = None,
    ) -> tuple[FluidState, StepCache | None, list[StepStats]]:
        """Adaptive steps (each at most ``dt_max``) until ``duration`` seconds have passed, or
        fixed steps of ``dt`` (the adaptive bound does not shorten them; a step the guard halves
        is made up by the steps after it).

        The last step is shortened to land on ``state.time + duration``. ``callback(state, stats)``
        runs after every step (logging). A large ``dt_max`` (0.01 s) lets the stability bound
        choose every step, as the validations do. Each step hands its cache to the next;
        ``cache`` is the one to start from (None: from ``state`` alone, as :meth:`step`).

        Returns:
            ``(state, cache, history)``: the last state, the cache to continue from (the given
            ``cache`` when no step was taken) and the stats of every step.

        Example:
            >>> solver = WCSPHSolver((0.0, 0.0), (0.1, 0.1), spacing=0.01)
            >>> s = solver.initial_state(solver.lattice((0.0, 0.0), (0.1, 0.05)))
            >>> s, cache, stats = solver.advance(s, 0.005, dt_max=0.001)
            >>> round(s.time, 9), all(st.dt <= 0.001 for st in stats)
            (0.005, True)
            >>> s, cache, more = solver.advance(s, 0.005, dt_max=0.001, cache=cache)
            >>> round(s.time, 9), more[0].step == stats[-1].step + 1  # one run, continued
            (0.01, True)
        """
        if not (duration >= 0 and math.isfinite(duration)):
            raise ValueError(f"duration must be a finite number >= 0, got {duration}")
        if dt is not None and not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be a finite number > 0, got {dt}")
        cap = self.config.dt_max if dt_max is None else float(dt_max)
        t_end = state.time + duration
        history: list[StepStats] = []
        eps = 1e-9 * max(1.0, abs(t_end))
        while state.time < t_end - eps:
            remaining = t_end - state.time
            if dt is None:
                state, cache, stats = self.step(
                    state, cache, None, external_acceleration, dt_max=min(cap, remaining)
                )
            else:
                state, cache, stats = self.step(
                    state, cache, min(dt, remaining), external_acceleration
                )
            if abs(t_end - state.time) <= eps:
                state = state.replace(time=t_end, densities=state.densities)
            history.append(stats)
            if callback is not None:
                callback(state, stats)
        return state, cache, history

    # ----------------------------------------------------------------- internals

    def _check_positions(self, positions: Tensor) -> None:
        if (
            not isinstance(positions, Tensor)
            or positions.ndim != 2
            or positions.shape[1] != self.dim
        ):
            shape = tuple(positions.shape) if isinstance(positions, Tensor) else positions
            raise ValueError(f"positions must have shape (N, {self.dim}), got {shape}")
        if positions.dtype != self.dtype or positions.device.type != self.device.type:
            raise ValueError(
                f"positions are {positions.dtype} on {positions.device}; the solver expects "
                f"{self.dtype} on {self.device}"
            )

    def _check_state(self, state: FluidState) -> None:
        if not isinstance(state, FluidState):
            raise TypeError(f"state must be a FluidState, got {type(state).__name__}")
        self._check_positions(state.positions)

    def _check_cache(self, cache: StepCache | None) -> None:
        if cache is None:
            return
        if not isinstance(cache, StepCache):
            raise TypeError(
                f"cache must be a StepCache (what step returned) or None, got "
                f"{type(cache).__name__}; the step size is the third argument: "
                "step(state, cache, dt)"
            )
        if cache.neighbors.static_sources is not self.boundary_positions:
            raise ValueError("cache comes from another solver (its list has other boundaries)")

    def _static_sources(self) -> dict[str, Tensor]:
        """Boundary part (plus the ghost row) of the per-source tables."""
        dev, dt = self.device, self.dtype
        nb, d = self.n_boundary, self.dim
        ghost_x = torch.zeros((d, 1), device=dev, dtype=dt)
        x_t = torch.cat([self.boundary_positions.t(), ghost_x], dim=1)
        mass = torch.cat([self.boundary_masses, torch.zeros(1, device=dev, dtype=dt)])
        ones = torch.ones(nb + 1, device=dev, dtype=dt)
        v_rho = torch.cat([torch.zeros_like(x_t), self.rest_density * ones[None]])
        if self.compile:  # the layout the passes gather (gather_fields)
            x_t, v_rho = x_t.t(), v_rho.t()
        return {"x": x_t.contiguous(), "v_rho": v_rho.contiguous(), "mass": mass}

    def _source_table(
        self, x: Tensor, x_t: Tensor, fluid: list[Tensor], static: str, boundary: list[Tensor]
    ) -> Tensor:
        """A pair pass's per-source table in the layout the passes gather
        (:func:`gather_fields`): a per-axis quantity of the fluid (``x`` (N, d), or its columns
        ``x_t``) and its fields ``fluid`` (each (N,)), then the boundary's and the ghost's
        static rows ``_sources[static]`` and their fields ``boundary`` (each (Nb + 1,))."""
        if self.compile:  # one row per source
            parts = ([x, *(f[:, None] for f in fluid)],
                     [self._sources[static], *(f[:, None] for f in boundary)])
            fields_axis, sources_axis = 1, 0
        else:  # one row per field
            parts = ([x_t, *(f[None] for f in fluid)],
                     [self._sources[static], *(f[None] for f in boundary)])
            fields_axis, sources_axis = 0, 1
        fluid_part, static_part = (p[0] if len(p) == 1 else torch.cat(p, fields_axis)
                                   for p in parts)
        return torch.cat([fluid_part, static_part], sources_axis)

    def _entries(self, nl: NeighborList) -> tuple[Tensor, Tensor, Tensor | None]:
        """``nl``'s neighbor matrix cut to its widest row, contiguous (N, M), the source mass of
        every entry (N, M) (0 for padding) and, for the eager passes, the viscosity alpha of
        every entry (N, M) (None when compiled: the fused pass reads it off the index for less
        than loading a matrix costs).

        A contiguous matrix lets the compiled passes run their gathers, pointwise outputs and row
        sums in one loop nest.
        """
        n, nb = nl.n_query, self.n_boundary + 1
        full = functools.partial(torch.full, device=self.device, dtype=self.dtype)
        cfg = self.config
        columns = [torch.cat([full((n,), self.mass), self._sources["mass"]])]
        if not self.compile:
            columns.append(
                torch.cat([full((n,), cfg.viscosity), full((nb,), cfg.boundary_viscosity)])
            )
        nbrs = nl.neighbors[:, : max(1, nl.max_count)].contiguous()
        entries = [e.contiguous() for e in gather_fields(torch.stack(columns, dim=1), nbrs,
                                                         by_source=True)]
        return nbrs, entries[0], entries[1] if len(entries) > 1 else None

    def _cache_at(
        self,
        x: Tensor,
        base: StepCache | None,
        x_t: Tensor | None = None,
        velocity: tuple[Tensor, Tensor, float] | None = None,
        step_length: float | None = None,
        neighbors: NeighborList | None = None,
    ) -> StepCache:
        """The cache at positions ``x``: ``base`` itself when it is for ``x``, else the list of
        ``base`` (or ``neighbors``, without ``base``) updated to ``x`` (a new one without either)
        and the density pass there.

        ``x_t`` is :func:`columns` of ``x`` when the caller has it; ``velocity`` is
        ``(velocities, their columns, their largest speed)`` to record, else those of ``base``
        carry over (they belong to their velocities, not to the positions). ``step_length``
        sizes the skin of a list built here (:meth:`neighbor_list`).
        """
        if base is not None and base.positions is x:
            if velocity is None:
                return base
            v, v_t, speed = velocity
            return replace(base, velocities=v, velocity_columns=v_t, max_speed=speed)
        if base is None and neighbors is not None:
            nl = self._list_at(x, neighbors, step_length)
        else:
            nl = self.neighbor_list(x, base, step_length)
        if base is not None and base.neighbors is nl:
            nbrs, masses, alphas = base.matrix, base.masses, base.alphas
            pairs = base.boundary_pairs
        else:
            (nbrs, masses, alphas), pairs = self._entries(nl), None
        x_t = columns(x) if x_t is None else x_t
        x_all = self._source_table(x, x_t, [], "x", [])
        keep = nbrs.numel() <= _KEEP_GEOMETRY_ENTRIES
        fn = maybe_compile(density_pass, self.compile)
        rho, count, geometry = fn(
            x_t,
            x_all,
            nbrs,
            masses,
            self._period,
            self._inv_period,
            self._use_period,
            self.h,
            self.dim,
            keep,
            not self.compile,
            self.compile,
        )
        if velocity is None and base is not None:
            velocity = (base.velocities, base.velocity_columns, base.max_speed)
        v, v_t, speed = velocity if velocity is not None else (None, None, None)
        return StepCache(
            positions=x,
            neighbors=nl,
            matrix=nbrs,
            masses=masses,
            alphas=alphas,
            position_columns=x_t,
            source_positions=x_all,
            densities=rho,
            counts=count,
            geometry=tuple(geometry),
            boundary_pairs=pairs,
            velocities=v,
            velocity_columns=v_t,
            max_speed=speed,
        )

    def _state_densities(
        self, state: FluidState, cache: StepCache | None, dt: float | None, dt_max: float
    ) -> tuple[Tensor, StepCache]:
        """The densities a step of ``dt`` (None: adaptive, at most ``dt_max``) uses at ``state``
        and the cache at its positions.

        A state's own densities are used when ``cache`` is for its positions (they were computed
        there, with that list), else the cache's.
        """
        step_length = None
        if self.auto_skin and (cache is None or cache.positions is not state.positions):
            known = cache is not None and cache.velocities is state.velocities
            speed = cache.max_speed if known else None
            if speed is None:
                speed = math.sqrt(float(_sum_squares(state.velocities, 1).amax())) if state.n else 0
            # an adaptive step is at most the acoustic bound (the force bound is not known yet)
            step = dt if dt is not None else min(dt_max, self.stable_dt(speed, 0.0))
            step_length = speed * step
        at_state = self._cache_at(state.positions, cache, step_length=step_length)
        if at_state is cache and state.densities is not None:
            return state.densities, at_state
        return at_state.densities, at_state

    def _acceleration(
        self,
        state: FluidState,
        rho: Tensor,
        external: ExternalAcceleration | None,
        cache: StepCache,
    ) -> tuple[Tensor, StepCache]:
        """Total acceleration of ``state`` and ``cache`` (which is for its positions), with the
        boundary pairs added when they were computed."""
        x, v = state.positions, state.velocities
        n = state.n
        cfg = self.config
        p_over_rho2 = self.pressures(rho) / (rho * rho)
        p_b, cache = self._boundary_p_over_rho2(x, rho, cache)
        v_t = cache.velocity_columns if cache.velocities is v else columns(v)
        fn = maybe_compile(acceleration_pass, self.compile)
        accel = fn(
            v_t,
            rho,
            p_over_rho2,
            self._source_table(v, v_t, [rho, p_over_rho2], "v_rho", [p_b]),
            cache.matrix,
            cache.masses,
            cache.alphas,
            list(cache.geometry),
            n,
            self.h,
            self.dim,
            self.sound_speed,
            cfg.viscosity,
            cfg.boundary_viscosity,
            self._mirror_boundary,
            cache.position_columns,
            cache.source_positions,
            self._period,
            self._inv_period,
            self._use_period,
            self.compile,
        )
        accel = accel + self.gravity
        if external is not None:
            ext_state = state if state.densities is rho else state.replace(densities=rho)
            ext = external(ext_state, rho)
            if not isinstance(ext, Tensor) or ext.shape != accel.shape:
                shape = tuple(ext.shape) if isinstance(ext, Tensor) else type(ext).__name__
                raise ValueError(
                    f"external_acceleration must return shape {tuple(accel.shape)}, got {shape}"
                )
            accel = accel + ext.to(accel.dtype)
        return accel, cache

    def escaped(self, positions: Tensor, tolerance: float | None = None) -> Tensor:
        """Number (0-d tensor) of particles beyond a wall face by more than ``tolerance``.

        Walls are the floor and the side walls of non-periodic axes (and the lid if closed);
        ``tolerance`` defaults to one particle spacing (the divergence guard's threshold). Use
        ``tolerance=0`` to count every wall crossing. A particle beyond two faces counts twice.
        """
        tol = self.spacing if tolerance is None else float(tolerance)
        return count_outside(positions, *self._wall_bounds(tol))

    def _wall_bounds(self, tolerance: float) -> tuple[Tensor, Tensor]:
        """Per-axis (d,) lower and upper limits of the particle centres: the wall faces moved out
        by ``tolerance``, infinite where there is no wall (periodic axes, an open top)."""
        lower, upper = [], []
        for k in range(self.dim):
            walled = not self.box.periodic[k]
            lower.append(self.lo[k] - tolerance if walled else -math.inf)
            top_open = k == self.dim - 1 and not self.closed_top
            upper.append(self.hi[k] + tolerance if walled and not top_open else math.inf)
        as_tensor = functools.partial(torch.tensor, device=self.device, dtype=self.dtype)
        return as_tensor(lower), as_tensor(upper)

    def wall_penetration(self, positions: Tensor) -> Tensor:
        """Largest distance (0-d tensor, >= 0) a particle centre lies beyond a wall face."""
        out = torch.zeros((), dtype=positions.dtype, device=positions.device)
        if positions.shape[0] == 0:
            return out
        for k in range(self.dim):
            if self.box.periodic[k]:
                continue
            out = torch.maximum(out, (self.lo[k] - positions[:, k]).max())
            if k < self.dim - 1 or self.closed_top:
                out = torch.maximum(out, (positions[:, k] - self.hi[k]).max())
        return out

    def boundary_pressures(
        self, positions: Tensor, densities: Tensor, *, cache: StepCache | None = None
    ) -> Tensor:
        """Pressure (Nb,) of every boundary particle (Adami et al. 2012, Eq. 27).

        ``p_b = (sum_f p_f W_bf + g sum_f rho_f (z_f - z_b) W_bf) / sum_f W_bf`` over fluid
        particles ``f`` within ``h``, clamped at 0; 0 where no fluid is near. The pairs come
        from the ``cache``'s list (:meth:`neighbor_list`), or from a new one without a cache.
        """
        self._check_positions(positions)
        nl = self.neighbor_list(positions, cache)
        pairs = None
        if cache is not None and cache.neighbors is nl:
            pairs = cache.boundary_pairs
        if pairs is None:
            pairs = self._boundary_pairs(nl)
        return self._boundary_pressure_field(positions, densities, pairs)

    def _boundary_pairs(self, nl: NeighborList) -> tuple[Tensor, Tensor]:
        """(fluid row, boundary index) of every fluid-boundary entry of ``nl``."""
        n = nl.n_query
        nbrs = nl.neighbors[:, : max(1, nl.max_count)]
        mask = (nbrs >= n) & (nbrs < nl.n_source)
        rows, cols = torch.nonzero(mask, as_tuple=True)
        return rows, nbrs[rows, cols] - n

    def _boundary_pressure_field(
        self, x: Tensor, rho: Tensor, pairs: tuple[Tensor, Tensor]
    ) -> Tensor:
        fi, b = pairs
        fn = maybe_compile(boundary_pressure_pass, self.compile)
        return fn(
            x,
            rho,
            self.pressures(rho),
            self.boundary_positions,
            fi,
            b,
            self.n_boundary,
            self._period,
            self._inv_period,
            self._use_period,
            self.h,
            self.dim,
            self.config.gravity,
        )

    def _boundary_p_over_rho2(
        self, x: Tensor, rho: Tensor, cache: StepCache
    ) -> tuple[Tensor, StepCache]:
        """Boundary part of the sources' ``p / rho^2`` (plus the ghost row), and ``cache`` with
        its boundary pairs."""
        nb = self.n_boundary
        if self.config.boundary_pressure != "adami" or nb == 0:
            return torch.zeros(nb + 1, device=x.device, dtype=x.dtype), cache
        if cache.boundary_pairs is None:
            cache = replace(cache, boundary_pairs=self._boundary_pairs(cache.neighbors))
        assert cache.boundary_pairs is not None
        p_b = self._boundary_pressure_field(x, rho, cache.boundary_pairs)
        rho_b = self.rest_density * torch.pow(p_b / self.stiffness + 1.0, 1.0 / self.gamma)
        ghost = torch.zeros(1, device=x.device, dtype=x.dtype)
        return torch.cat([p_b / (rho_b * rho_b), ghost]), cache

    def _max_speed_and_acceleration(
        self, v: Tensor, accel: Tensor, cache: StepCache
    ) -> tuple[float, float]:
        """Largest speed and acceleration of a state, for the step bound. The speed of a state the
        guard has just passed is in its cache (one pass and one device sync fewer per step)."""
        if v.shape[0] == 0:
            return 0.0, 0.0
        amax2 = _sum_squares(accel, 1).amax()
        if cache.velocities is v and cache.max_speed is not None:
            return cache.max_speed, math.sqrt(float(amax2))
        vmax2, amax2 = torch.stack([_sum_squares(v, 1).amax(), amax2]).tolist()
        return math.sqrt(vmax2), math.sqrt(amax2)

    def _check_step(
        self, x: Tensor, v: Tensor, base: StepCache, dt: float
    ) -> tuple[str, float, float, float, StepCache | None]:
        """Guard of a candidate state of a step of ``dt``: "" when it passes, else what failed;
        its figures; and the cache at the candidate when the guard got as far as its density
        pass (else None)."""
        cfg = self.config
        if x.shape[0] == 0:
            return "", 0.0, 0.0, 0.0, None
        x_t = columns(x)  # the density pass below reads the same columns
        v_t = columns(v)  # and the next step's force pass these
        figures = guard_figures(x_t, v_t).tolist()
        d = self.dim
        lowest, highest, vmax = figures[:d], figures[d : 2 * d], math.sqrt(max(figures[-1], 0.0))
        if not all(math.isfinite(f) for f in figures):
            nan = math.nan
            return "non-finite positions or velocities (NaN/inf)", nan, nan, nan, None
        if vmax > cfg.max_speed:
            return (
                f"max speed {vmax:.4g} m/s exceeds sph.max_speed = {cfg.max_speed:g} m/s",
                vmax,
                math.nan,
                math.nan,
                None,
            )
        lower, upper = self._guard_limits
        beyond = [a < lo or b > hi for a, b, lo, hi in zip(lowest, highest, lower, upper,
                                                            strict=True)]
        if any(beyond):
            return (
                f"{int(self.escaped(x))} particles crossed a wall (more than one spacing beyond "
                "its face)",
                vmax,
                math.nan,
                math.nan,
                None,
            )
        cache = self._cache_at(x, base, x_t=x_t, velocity=(v, v_t, vmax), step_length=vmax * dt)
        rho, count = cache.densities, cache.counts
        err_t = (rho.max() / self.rest_density - 1.0).clamp(min=0.0)
        err, mean_count = torch.stack([err_t, count.to(rho.dtype).mean()]).tolist()
        if not math.isfinite(err) or err > cfg.max_density_error:
            return (
                f"density error {err:.4g} exceeds sph.max_density_error = "
                f"{cfg.max_density_error:g}",
                vmax,
                err,
                mean_count,
                cache,
            )
        return "", vmax, err, mean_count, cache
