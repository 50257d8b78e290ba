"""Divergence-free SPH (Bender & Koschier 2015, 2017): ``sph.solver: dfsph``.

Two pressure solvers per step keep the fluid incompressible instead of a stiff equation of state,
so the step is bounded by the flow speed (``dt <= sph.dfsph_cfl h' / v_max``, at most
``sph.dfsph_dt_max``) rather than by the speed of sound (``cfl h' / (c + v_max)``). One step:

1. the non-pressure accelerations (gravity, the artificial viscosity of
   :class:`~torchfluid.sph.solver.WCSPHSolver`, the external hook, i.e. the guidance forces)
   predict ``v* = v + dt a``;
2. the **density solver** finds pressures ``kappa >= 0`` (``kappa_i = p_i rho_0 / rho_i^2``,
   m^2/s^2) whose accelerations take the predicted density ``rho_i / rho_0 + dt sum_j V_j (v_i -
   v_j) . grad W_ij`` down to the rest density wherever it is above it, until the mean predicted
   compression is at most ``sph.dfsph_density_error``;
3. the positions drift with the corrected velocity; the list and densities are updated there
   (the divergence guard's density pass);
4. the **divergence-free solver** does the same at the new positions for the compression rate
   ``sum_j V_j (v_i - v_j) . grad W_ij`` (particles with fewer than 7 neighbours in 2D, 20 in 3D,
   are left out: their truncated sums misread the rate), until its mean times ``dt`` is at most
   ``sph.dfsph_divergence_error``.

The pressures act as the constraint forces of the densities: ``a = -J^T kappa`` (per unit fluid
volume), ``J`` the gradient of the densities with respect to the fluid positions, so a fluid
pair pushes with ``-V_j (kappa_i + kappa_j) grad W_ij`` and a wall particle with the particle's
own pressure, ``-V_b kappa_i grad W_ib`` (Akinci et al. 2012). These forces do no work against
the constraint (a column at rest stays at rest), and the system ``J J^T kappa = compression``
is symmetric positive semi-definite: it is solved by conjugate gradients preconditioned with the
DFSPH factor ``alpha_i = 1 / (|sum_j V_j grad W_ij|^2 + sum_f |V_f grad W_if|^2)`` (the inverse
of its diagonal), on the set of compressed or pressurised particles, which is updated until no
pressure is negative (a linear complementarity problem: the fluid resists compression only).

The wall particles of the first layer carry pressures of their own (``sph.boundary_pressure
= "adami"``, the default and the only choice here), solved with the fluid's: each constrains
the fluid around it to be no denser than the rest lattice (``1 + sum_f V_f (W_bf - W_bf at
rest) <= 1``) and pushes with ``-V_f kappa_b grad W_ib``. A fluid-wall pair then pushes with
both pressures like a fluid pair, and the hydrostatic pressure holds down to the floor (Adami et
al.'s aim, here solved instead of extrapolated). With the particle's own pressure alone against
a wall (Akinci's term, SPlisHSPlasH's walls) the fluid crowds the walls: the layer next to the
floor carries +66 % in the 2D column, and the 3D column does not settle.

``V_j = m_j / rho_0`` is the rest volume of a fluid particle and the Akinci volume ``psi_b /
rho_0`` of a wall particle. Both solvers start from :data:`WARM_START` of the previous step's
pressures (kept in the :class:`~torchfluid.sph.solver.StepCache`; ``cache=None`` starts from
zero). A step shorter than its bounds allow (landing on a requested time, a halving, a fixed dt)
corrects the density error present at its start in proportion to its length, so the
velocity the correction costs does not grow as the step shrinks. The pressure of a state is
``p_i = (kappa_i + kappa_v,i) rho_i^2 / rho_0``, the two solvers' pressures of its step
(:meth:`DFSPHSolver.state_pressures`).

The guard, the rollback and the step API are WCSPH's: ``state, cache, stats =
solver.step(state, cache, dt, external_acceleration)``.

Example:
    >>> from torchfluid.config import SPHConfig
    >>> cfg = SPHConfig(periodic=False, solver="dfsph")
    >>> solver = DFSPHSolver((0.0, 0.0), (0.2, 0.2), spacing=0.02, config=cfg)
    >>> state = solver.initial_state(solver.lattice((0.0, 0.0), (0.1, 0.1)))
    >>> state, cache, stats = solver.advance(state, duration=0.05)
    >>> len(stats) < 15, stats[-1].density_error < 0.01  # steps of several ms, incompressible
    (True, True)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
from torch import Tensor

from torchfluid.sph._compile import maybe_compile
from torchfluid.sph.boundary import tank_interior
from torchfluid.sph.kernels import cubic_spline, cubic_spline_grad_factor
from torchfluid.sph.neighbors import minimum_image, neighbor_pairs, wrap_positions
from torchfluid.sph.solver import (
    ExternalAcceleration,
    StepCache,
    StepStats,
    WCSPHSolver,
    acceleration_pass,
    columns,
    gather_fields,
    pair_displacements,
)
from torchfluid.sph.state import FluidState

__all__ = ["DFSPHSolver", "PressureTables", "density_rate", "pressure_acceleration"]

#: Fewest neighbours (itself excluded) of a particle the divergence-free solver corrects, by
#: dimension (SPlisHSPlasH's): with fewer, the truncated sums misread the compression rate.
MIN_NEIGHBORS = {2: 7, 3: 20}
#: Share of the previous step's pressures a solver starts from. All of it: the conjugate
#: gradients correct a start in both directions (Bender & Koschier's half start suits their
#: Jacobi sweeps, which only raise pressures), and a column at rest then needs a few iterations
#: per step instead of rebuilding half its hydrostatic pressure.
WARM_START = 1.0
#: Active-set passes of a solve (each a conjugate-gradient solve on the active unknowns).
MAX_ACTIVE_SET_PASSES = 4
#: A CG solve stops once its mean residual is this fraction of the solver's tolerance.
CG_TOLERANCE = 0.5
#: An unknown whose diagonal ``1 / alpha`` is below this times ``1 / spacing^2`` has no
#: neighbour within reach (a pair at the rim of the kernel) and is left out.
MIN_DIAGONAL = 1e-6
#: A wall particle carries a pressure only when its diagonal is at least this times
#: ``1 / spacing^2`` (the first wall layer, about 0.13 in 2D and 0.08 in 3D at h = 2 spacings):
#: one that fluid reaches only with the rim of the kernel could hold the fluid back only with
#: an unbounded pressure.
MIN_WALL_DIAGONAL = 0.05


@dataclass(frozen=True, eq=False)
class PressureTables:
    """What both DFSPH solvers read at one set of positions.

    The unknowns are the pressures of the N fluid particles followed, when walls carry their own
    pressure (``sph.boundary_pressure = "adami"``), by those of the Nb wall particles.

    Attributes:
        gradients: (N, M, d) ``V_j grad W_ij`` of every entry of the neighbour matrix (0 for
            padding and the particle itself).
        row_sums: (N, d) ``sum_j V_j grad W_ij`` over every source (fluid and walls): what the
            particle's own velocity enters its compression rate through, and its own pressure
            its acceleration.
        alpha: (N [+ Nb],) the DFSPH factor (m^2): the inverse of the diagonal of the system,
            0 for an unknown without fluid neighbours.
        full: (N [+ Nb],) the unknowns the divergence-free solver may use: fluid particles with
            enough neighbours, wall particles with fluid neighbours.
        wall_rows: (P,) the fluid particle of every fluid-wall pair (empty without wall
            pressures).
        wall_index: (P,) the wall particle of every pair.
        wall_gradients: (P, d) ``V_f grad W_fb`` of every pair (``V_f`` the fluid particle's
            volume: the gradient of the wall particle's density constraint).
        wall_densities: (Nb,) ``1 + sum_f V_f (W_bf - W_bf at rest)`` of every wall particle:
            its fluid part of ``rho_b / rho_0`` against that at rest (the walls' own part is
            constant), so that the wall constraint reads like a fluid particle's.
    """

    gradients: Tensor
    row_sums: Tensor
    alpha: Tensor
    full: Tensor
    wall_rows: Tensor
    wall_index: Tensor
    wall_gradients: Tensor
    wall_densities: Tensor


def pressure_tables(
    geometry: list[Tensor],
    masses: Tensor,
    nbrs: Tensor,
    counts: Tensor,
    n_fluid: int,
    inv_rest_density: float,
    min_neighbors: int,
    min_diagonal: float,
    dim: int,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The fluid part of :class:`PressureTables` (``gradients, row_sums, alpha, full``) from the
    pair geometry ``[dx_0, .., dx_{d-1}, F]`` (each (N, M), ``F = (dW/dr) / r``), the source mass
    of every entry and the number of sources within h (the particle itself included).

    ``alpha_i = 1 / (|sum_j V_j grad W_ij|^2 + sum_f |V_f grad W_if|^2)``: the diagonal of
    ``J J^T`` with ``J`` the gradient of the densities with respect to the fluid positions.
    """
    volume_factor = masses * inv_rest_density * geometry[dim]
    grads = torch.stack([volume_factor * geometry[k] for k in range(dim)], dim=-1)
    fluid = nbrs < n_fluid
    row_sums = grads.sum(1)
    squares = torch.where(fluid, (grads * grads).sum(-1), 0.0).sum(1)
    diagonal = (row_sums * row_sums).sum(1) + squares
    alpha = torch.where(diagonal > min_diagonal, 1.0 / torch.clamp(diagonal, min=min_diagonal), 0.0)
    return grads, row_sums, alpha, counts - 1 >= min_neighbors


def density_rate(
    v: Tensor, v_sources: Tensor, nbrs: Tensor, grads: Tensor, row_sums: Tensor
) -> Tensor:
    """``sum_j V_j (v_i - v_j) . grad W_ij`` (N,): the rate of ``rho_i / rho_0`` (1/s).

    ``v_sources`` (S, d) is the velocity of every source (walls and the ghost row: 0).
    """
    n, m = nbrs.shape
    vj = v_sources.index_select(0, nbrs.reshape(-1)).view(n, m, -1)
    return (v * row_sums).sum(1) - (vj * grads).sum((1, 2))


def pressure_acceleration(
    kappa: Tensor, kappa_sources: Tensor, nbrs: Tensor, grads: Tensor, row_sums: Tensor
) -> Tensor:
    """``-sum_j V_j (kappa_i + kappa_j) grad W_ij`` (N, d) over the fluid sources, plus the
    particle's own pressure against the walls, ``-kappa_i sum_b V_b grad W_ib``.

    ``kappa_sources`` (S,) holds ``kappa`` of the fluid sources and 0 for walls and the ghost.
    """
    n, m = nbrs.shape
    kj = kappa_sources.index_select(0, nbrs.reshape(-1)).view(n, m, 1)
    return -(kappa[:, None] * row_sums + (kj * grads).sum(1))


class DFSPHSolver(WCSPHSolver):
    """DFSPH in a box tank (walls + floor, open top by default), 2D or 3D; see the module doc.

    Takes :class:`~torchfluid.sph.solver.WCSPHSolver`'s arguments and has its step API; the
    speed of sound ``c`` only scales the artificial viscosity (the same viscous fluid as WCSPH's)
    and plays no part in the step bound.

    Example:
        >>> from torchfluid.config import SPHConfig
        >>> s = DFSPHSolver((0, 0, 0), (0.2, 0.2, 0.2), 0.02, SPHConfig(solver="dfsph"))
        >>> round(s.stable_dt(1.0, 0.0), 6)  # dfsph_cfl h' / v_max: 0.2 * 0.02 / 1
        0.004
    """

    divergence_advice = (
        "Reduce sph.dt_max or sph.dfsph_cfl, lower sph.dfsph_density_error, or weaken the "
        "external forces."
    )

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        cfg = self.config
        self.density_tolerance = float(cfg.dfsph_density_error)
        self.divergence_tolerance = float(cfg.dfsph_divergence_error)
        self.max_iterations = int(cfg.dfsph_max_iterations)
        if cfg.boundary_pressure != "adami":
            raise ValueError(
                f"sph.boundary_pressure = {cfg.boundary_pressure} does not suit sph.solver = "
                "dfsph: mirror's wall force is not the gradient of the density constraint, and "
                "with akinci's the fluid crowds the walls (the 3D column of the hydrostatic "
                "check did not settle: 1.7 m/s, pressure +65 %); use adami"
            )
        #: wall particles carry their own pressure, solved with the fluid's
        self.wall_pressure = self.n_boundary > 0
        self._min_diagonal = MIN_DIAGONAL / self.spacing**2
        self._min_wall_diagonal = MIN_WALL_DIAGONAL / self.spacing**2
        self._n_wall_unknowns = self.n_boundary if self.wall_pressure else 0
        self._wall_rest = self._wall_rest_density()
        self.min_neighbors = MIN_NEIGHBORS[self.dim]
        self._wall_zeros = torch.zeros(self.n_boundary + 1, device=self.device, dtype=self.dtype)
        self._wall_zero_rows = torch.zeros(
            (self.n_boundary + 1, self.dim), device=self.device, dtype=self.dtype
        )

    # ----------------------------------------------------------------- public

    def stable_dt(self, max_speed: float, max_acceleration: float) -> float:
        """``min(dfsph_cfl h' / v_max, force_cfl sqrt(h' / a_max))``: no speed of sound (the
        solvers keep the fluid incompressible); ``inf`` for a fluid at rest without forces."""
        cfg = self.config
        length = self.smoothing_length
        bound = cfg.dfsph_cfl * length / max_speed if max_speed > 0 else math.inf
        if max_acceleration > 0:
            bound = min(bound, cfg.force_cfl * math.sqrt(length / max_acceleration))
        return bound

    def state_pressures(self, state: FluidState, cache: StepCache | None = None) -> Tensor:
        """Pressure (N,) in Pa of the state a step returned with ``cache``: ``(kappa_i +
        kappa_v,i) rho_i^2 / rho_0``, the pressures that step's two solvers applied (0 without
        a step's cache: DFSPH's pressure is not a function of the density)."""
        rho = state.densities if state.densities is not None else self.densities(state)
        if cache is None or cache.stiffness is None or cache.positions is not state.positions:
            return torch.zeros_like(rho)
        kappa, impulse, dt = cache.stiffness
        n = state.n
        return (kappa[:n] + impulse[:n] / dt) * rho * rho / self.rest_density

    def tables(self, cache: StepCache) -> PressureTables:
        """The :class:`PressureTables` at the positions of ``cache`` (what :meth:`step` returned
        or any cache of this solver)."""
        return self._with_tables(cache)[1]

    def compression_rate(self, velocities: Tensor, cache: StepCache) -> Tensor:
        """``J v`` (N [+ Nb],): the rate of ``rho / rho_0`` (1/s) of every unknown (fluid
        particles, then wall particles when they carry pressure) under ``velocities`` at the
        positions of ``cache``."""
        return self._rate(velocities, cache, self.tables(cache))

    def pressure_accelerations(self, kappa: Tensor, cache: StepCache) -> Tensor:
        """``-J^T kappa`` (N, d): the accelerations of pressures ``kappa`` (m^2/s^2, one per
        unknown) at the positions of ``cache``."""
        return self._pressure_accel(kappa, cache, self.tables(cache))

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
        """One guarded DFSPH step (see :meth:`WCSPHSolver.step` for the arguments and returns).

        The divergence guard checks the state after the density solver and the drift; a failure
        rolls back, halves dt and solves again. The divergence-free solver then corrects the
        velocities at the new positions. ``stats`` counts both solvers' iterations.
        """
        self._check_state(state)
        self._check_cache(cache)
        cfg = self.config
        warm = None
        if cache is not None and cache.stiffness is not None:
            # per particle, whatever the positions
            if cache.stiffness[0].shape[0] == state.n + self._n_wall_unknowns:
                warm = cache.stiffness
        rho, cache = self._state_densities(
            state, cache, dt, min(cfg.dt_max if dt_max is None else float(dt_max),
                                  cfg.dfsph_dt_max)
        )
        cache, tables = self._with_tables(cache)
        kappa_warm = None if warm is None else WARM_START * warm[0]
        accel = self._nonpressure(state, rho, external_acceleration, cache)
        vmax0, amax0 = self._max_speed_and_acceleration(state.velocities, accel, cache)
        bound = self.stable_dt(vmax0, amax0) if math.isfinite(vmax0 + amax0) else 0.0
        dt0, dt_min_hit = self._step_size(dt, dt_max, bound, cap=cfg.dfsph_dt_max)
        dt = dt0
        # the step the bounds allow: a shorter one (landing on a requested time, a halving, a
        # fixed dt) corrects the density error present at its start in proportion, so that the
        # velocity of the correction does not grow as the step shrinks
        full_step = max(min(cfg.dt_max, cfg.dfsph_dt_max, bound), cfg.dt_min)
        last_failure = ""
        rollbacks = 0
        builds = cache.neighbors.builds
        start = cache
        while True:
            v_star = state.velocities + dt * accel
            v_star, kappa, it_density = self._density_solve(
                v_star, rho, start, tables, dt, kappa_warm, min(1.0, dt / full_step)
            )
            new_x = wrap_positions(state.positions + dt * v_star, self.box)
            failure, speed, err, count, checked = self._check_step(new_x, v_star, start, dt)
            if checked is not None:
                cache = checked
            if not failure:
                break
            last_failure = failure
            rollbacks += 1
            if rollbacks > cfg.max_failures:
                raise self._diverged(state, failure, rollbacks, dt0, dt)
            dt *= 0.5  # a retry starts again from the step's input and its list
        rebuilt = cache.neighbors.builds != builds
        it_divergence = 0
        new_v = v_star
        if cache.positions is new_x and new_x.shape[0] > 0:
            densities = cache.densities
            cache, new_tables = self._with_tables(cache)
            warm_v = None if warm is None else WARM_START * warm[1] / dt
            new_v, kappa_v, it_divergence = self._divergence_solve(
                v_star, cache, new_tables, dt, warm_v
            )
            cache = replace(
                cache,
                stiffness=(kappa, kappa_v * dt, dt),
                velocities=None,
                velocity_columns=None,
                max_speed=None,
            )
            speed = math.sqrt(float((new_v * new_v).sum(1).amax()))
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
            pressure_iterations=it_density,
            divergence_iterations=it_divergence,
        )
        return new_state, cache, stats

    # ----------------------------------------------------------------- internals

    def _wall_rest_density(self) -> Tensor:
        """``sum_f V_f W_bf`` (Nb,) of every wall particle over the tank's interior filled with
        fluid on the rest lattice: the fluid part of its density at rest, which the density
        constraint of a wall particle keeps the fluid below (its own walls do not move, so
        only the fluid's part is constrained)."""
        nb = self.n_boundary
        if not self.wall_pressure:
            return torch.zeros(nb, device=self.device, dtype=self.dtype)
        x = self.boundary_positions.double().cpu()
        interior = tank_interior(self.lo, self.hi, self.spacing)
        i, j = neighbor_pairs(x, interior, self.h, box=self.box)
        dx = minimum_image(x[i] - interior[j], self.box)
        w = cubic_spline(torch.linalg.vector_norm(dx, dim=-1), self.h, self.dim)
        out = torch.zeros(nb, dtype=torch.float64).index_add_(0, i, w * self.spacing**self.dim)
        return out.to(device=self.device, dtype=self.dtype)

    def _with_tables(self, cache: StepCache) -> tuple[StepCache, PressureTables]:
        """``cache`` with the DFSPH tables at its positions (computed once per positions)."""
        if isinstance(cache.pressure_tables, PressureTables):
            return cache, cache.pressure_tables
        geometry = list(cache.geometry)
        if not geometry:  # large lists keep no geometry: compute it here
            geometry = self._pair_geometry(cache)
        n = cache.neighbors.n_query
        fn = maybe_compile(pressure_tables, self.compile)
        grads, row_sums, alpha, full = fn(
            geometry,
            cache.masses,
            cache.matrix,
            cache.counts,
            n,
            1.0 / self.rest_density,
            self.min_neighbors,
            self._min_diagonal,
            self.dim,
        )
        nbrs = cache.matrix
        if self.wall_pressure:
            rows, cols = torch.nonzero((nbrs >= n) & (nbrs < n + self.n_boundary), as_tuple=True)
            index = nbrs[rows, cols] - n
            v_f = self.mass / self.rest_density
            pair_grads = grads[rows, cols] * (v_f / self.boundary_masses.index_select(0, index))[
                :, None
            ] * self.rest_density
            dx = torch.stack([g[rows, cols] for g in geometry[: self.dim]], dim=1)
            w = cubic_spline(torch.linalg.vector_norm(dx, dim=1), self.h, self.dim)
            nb = self.n_boundary
            zeros = torch.zeros(nb, device=self.device, dtype=self.dtype)
            wall_density = 1.0 + zeros.index_add(0, index, v_f * w) - self._wall_rest
            wall_diagonal = zeros.index_add(0, index, (pair_grads * pair_grads).sum(1))
            reached = wall_diagonal > self._min_wall_diagonal
            wall_alpha = torch.where(
                reached, 1.0 / torch.clamp(wall_diagonal, min=self._min_diagonal), 0.0
            )
            alpha = torch.cat([alpha, wall_alpha])
            full = torch.cat([full, reached])
        else:
            rows = index = torch.zeros(0, dtype=torch.long, device=self.device)
            pair_grads = torch.zeros((0, self.dim), device=self.device, dtype=self.dtype)
            wall_density = torch.zeros(0, device=self.device, dtype=self.dtype)
        tables = PressureTables(
            grads, row_sums, alpha, full, rows, index, pair_grads, wall_density
        )
        return replace(cache, pressure_tables=tables), tables

    def _pair_geometry(self, cache: StepCache) -> list[Tensor]:
        """``[dx_0, .., dx_{d-1}, F]`` (each (N, M)) of every entry of ``cache.matrix``."""
        g = gather_fields(cache.source_positions, cache.matrix, self.compile)
        dx, r2 = pair_displacements(cache.position_columns, g, self._period, self._inv_period,
                                    self._use_period, self.dim)
        return [*dx, cubic_spline_grad_factor(torch.sqrt(r2), self.h, self.dim)]

    def _nonpressure(
        self,
        state: FluidState,
        rho: Tensor,
        external: ExternalAcceleration | None,
        cache: StepCache,
    ) -> Tensor:
        """Artificial viscosity (WCSPH's), gravity and the external acceleration of ``state``."""
        v, cfg = state.velocities, self.config
        zeros = torch.zeros_like(rho)
        v_t = cache.velocity_columns if cache.velocities is v else columns(v)
        fn = maybe_compile(acceleration_pass, self.compile)
        accel = fn(
            v_t,
            rho,
            zeros,
            self._source_table(v, v_t, [rho, zeros], "v_rho", [self._wall_zeros]),
            cache.matrix,
            cache.masses,
            cache.alphas,
            list(cache.geometry),
            state.n,
            self.h,
            self.dim,
            self.sound_speed,
            cfg.viscosity,
            cfg.boundary_viscosity,
            0.0,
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
        return accel

    def _rate(self, v: Tensor, cache: StepCache, tables: PressureTables) -> Tensor:
        """Compression rates (1/s) of every unknown (fluid, then walls) under velocities ``v``:
        ``J v`` with ``J`` the gradient of the densities."""
        fn = maybe_compile(density_rate, self.compile)
        sources = torch.cat([v, self._wall_zero_rows])
        rate = fn(v, sources, cache.matrix, tables.gradients, tables.row_sums)
        if not self.wall_pressure:
            return rate
        per_pair = (v.index_select(0, tables.wall_rows) * tables.wall_gradients).sum(1)
        walls = torch.zeros(self.n_boundary, device=v.device, dtype=v.dtype)
        return torch.cat([rate, walls.index_add(0, tables.wall_index, per_pair)])

    def _pressure_accel(self, kappa: Tensor, cache: StepCache, tables: PressureTables) -> Tensor:
        """Accelerations (N, d) of the pressures ``kappa`` of every unknown: ``-J^T kappa`` in
        units of the fluid volume (fluid pairs ``-V_f (kappa_i + kappa_j) grad W_ij``; a wall
        particle pushes with its own pressure, ``-V_f kappa_b grad W_ib``)."""
        n = cache.neighbors.n_query
        fn = maybe_compile(pressure_acceleration, self.compile)
        k_f = kappa[:n]
        sources = torch.cat([k_f, self._wall_zeros])
        accel = fn(k_f, sources, cache.matrix, tables.gradients, tables.row_sums)
        if not self.wall_pressure:
            return accel
        push = kappa[n:].index_select(0, tables.wall_index)[:, None] * tables.wall_gradients
        return accel.index_add(0, tables.wall_rows, push, alpha=-1.0)

    def _solve(
        self,
        v: Tensor,
        source: Tensor,
        scale: float,
        kappa: Tensor,
        cache: StepCache,
        tables: PressureTables,
        dt: float,
        tolerance: float,
        allowed: Tensor,
    ) -> tuple[Tensor, Tensor, int]:
        """Pressures ``kappa >= 0`` (one per unknown) with no compression left: the residual
        ``r = source - A kappa`` is at most 0 everywhere and 0 where ``kappa > 0`` (a linear
        complementarity problem: the fluid resists compression only).

        ``A kappa = -scale * rate(dt a(kappa))`` is the compression that the pressures remove
        (density solver: of ``rho / rho_0``, ``scale = dt``; divergence solver: its rate,
        ``scale = 1``). It is ``J J^T`` (``J`` the gradient of the densities), symmetric and
        positive semi-definite. Each pass solves ``r = 0`` on an active set (the compressed or
        pressurised unknowns among ``allowed``) by conjugate gradients preconditioned with the
        DFSPH factor, starting from ``kappa``; then drops the unknowns it left with a negative
        pressure and takes in those still compressed, until the mean compression is at most
        ``tolerance``.

        Returns the velocities ``v + dt a(kappa)``, ``kappa`` and the number of CG iterations.
        """
        n = source.shape[0]
        allowed = allowed & (tables.alpha > 0)

        def apply(k: Tensor) -> Tensor:
            return -scale * self._rate(dt * self._pressure_accel(k, cache, tables), cache, tables)

        iterations = 0
        kappa = torch.where(allowed, kappa, 0.0)
        residual = source - apply(kappa)
        for _ in range(MAX_ACTIVE_SET_PASSES):
            active = allowed & ((kappa > 0) | (residual > 0))
            r = torch.where(active, residual, 0.0)
            z = r * tables.alpha
            d = z
            rz = float((r * z).sum())
            while float(r.abs().sum()) > CG_TOLERANCE * tolerance * n:
                if iterations >= self.max_iterations or not rz > 0:
                    break
                ad = torch.where(active, apply(d), 0.0)
                dad = float((d * ad).sum())
                if not dad > 0:  # the active set spans a null direction: nothing to gain
                    break
                step = rz / dad
                kappa = kappa + step * d
                r = r - step * ad
                z = r * tables.alpha
                rz_new = float((r * z).sum())
                d = z + (rz_new / rz) * d
                rz = rz_new
                iterations += 1
            kappa = torch.clamp(kappa, min=0.0)
            residual = source - apply(kappa)
            compression = torch.where(allowed, torch.clamp(residual, min=0.0), 0.0)
            if float(compression.sum()) <= tolerance * n or iterations >= self.max_iterations:
                break
        return v + dt * self._pressure_accel(kappa, cache, tables), kappa, iterations

    def _density_solve(
        self,
        v_star: Tensor,
        rho: Tensor,
        cache: StepCache,
        tables: PressureTables,
        dt: float,
        warm: Tensor | None,
        share: float,
    ) -> tuple[Tensor, Tensor, int]:
        """The density solver on the predicted velocities at ``cache``'s positions; it removes
        ``share`` of the present density error (all of it in a full step)."""
        density = torch.cat([rho * (1.0 / self.rest_density), tables.wall_densities])
        source = share * (density - 1.0) + dt * self._rate(v_star, cache, tables)
        kappa = torch.zeros_like(source) if warm is None else warm
        everyone = torch.ones_like(source, dtype=torch.bool)
        return self._solve(
            v_star, source, dt, kappa, cache, tables, dt, self.density_tolerance, everyone
        )

    def _divergence_solve(
        self,
        v: Tensor,
        cache: StepCache,
        tables: PressureTables,
        dt: float,
        warm: Tensor | None,
    ) -> tuple[Tensor, Tensor, int]:
        """The divergence-free solver on velocities ``v`` at ``cache``'s positions."""
        source = self._rate(v, cache, tables)
        kappa = torch.zeros_like(source) if warm is None else warm
        return self._solve(
            v, source, 1.0, kappa, cache, tables, dt, self.divergence_tolerance / dt, tables.full
        )
