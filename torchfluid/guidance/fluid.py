"""The fluid block under the video patch: its domain, particle lattice and kernel radius."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from torchfluid.config import Config, GuidanceConfig, SPHConfig
from torchfluid.errors import ConfigError
from torchfluid.guidance.schedule import steps_within
from torchfluid.sph.neighbors import Box, min_periodic_length
from torchfluid.sph.solver import SKIN_RANGE, ExternalAcceleration, StepCache, WCSPHSolver
from torchfluid.sph.solvers import make_solver as make_sph_solver
from torchfluid.sph.state import FluidState, lattice_block
from torchfluid.surface import SURFACE_LEVEL, surface_height

#: Height of the tank walls above the rest level, in fluid depths (room for the waves).
HEADROOM_DEPTHS = 1.0
#: The surface is searched from this share of the depth above the floor up to the wall tops: a
#: trough reaching lower is no wave the block can carry.
SURFACE_SEARCH_FLOOR = 0.25
#: Vertical step of the surface search, in particle spacings.
SURFACE_STEP = 0.25


@dataclass(frozen=True)
class FluidBlock:
    """A block of fluid particles filling ``[0, extent_x] x [0, extent_y]`` from the floor to the
    rest level.

    The spacing is adjusted so that a whole number of particles tiles each side and the depth
    (periodic sides must tile exactly); ``spacing`` and ``depth`` are the adjusted values. A
    side that ``spacing`` does not divide (the longer side of a patch that is not square) is
    tiled by ``round(extent / spacing)`` particles, the lattice's cells stretched along it and
    squeezed vertically to keep the volume ``spacing^3`` of each (:meth:`lattice_spacings`), so
    that the block is at the rest density and its surface at the rest level.

    Attributes:
        extent_x, extent_y: patch size, metres.
        spacing: particle spacing, metres.
        depth: fluid depth below the rest level, metres.
        rest_level: z of the still surface.
        smoothing_ratio: kernel support h / spacing.
        periodic: periodic lateral sides (open water) instead of tank walls.
        flow_speed: the largest speed the guided flow is expected to reach, m/s, for the speed
            of sound (:func:`~torchfluid.sph.solver.sound_speed`); None = the fall speed
            ``sqrt(2 g depth)``. :meth:`~torchfluid.pipeline.Reconstructor.for_input` measures
            it on the input (:func:`~torchfluid.guidance.sizing.surface_speed`).
    """

    extent_x: float
    extent_y: float
    spacing: float
    depth: float
    rest_level: float
    smoothing_ratio: float
    periodic: bool
    flow_speed: float | None = None

    @classmethod
    def fit(
        cls,
        extent_x: float,
        extent_y: float,
        spacing: float,
        depth: float,
        rest_level: float,
        smoothing_ratio: float,
        periodic: bool,
        keep_depth: bool = False,
        max_spacing: float | None = None,
    ) -> FluidBlock:
        """The block nearest to the requested spacing and depth that tiles the patch, no
        coarser than ``max_spacing`` (when given).

        With ``keep_depth`` the spacing is the coarsest one no coarser than the request (down
        to half of it) that tiles the depth as well, to 1 %: a tank of known water depth is
        modelled with its own volume of water (otherwise the depth is rounded to whole layers).
        The request is what resolves the waves (auto sizing), so it rounds towards finer; the
        nearest coarser one is taken only when nothing tiles within that factor 2.

        >>> round(FluidBlock.fit(1.0, 1.0, 0.03, 0.2, 0.0, 2.0, True).spacing, 6)  # 33 per side
        0.030303
        >>> b = FluidBlock.fit(0.6, 0.6, 0.048, 0.18, 0.0, 2.0, False, keep_depth=True)
        >>> round(b.spacing, 6), round(b.depth, 6)  # 20 per side, 6 layers (0.06 m is coarser)
        (0.03, 0.18)
        """
        if spacing <= 0 or depth <= 0:
            raise ConfigError(f"fluid spacing and depth must be > 0, got {spacing}, {depth}")
        side = min(extent_x, extent_y)
        n = max(2, round(side / spacing))
        if keep_depth:
            # the layers' step is the cubic step squeezed by a stretch along the longer side
            tiling = [
                k for k in range(max(2, n // 2), 2 * n + 1)
                if abs(_tiled_depth(extent_x, extent_y, side / k, depth) - depth) <= 0.01 * depth
            ]
            fine_enough = [k for k in tiling if side / k <= spacing * (1 + 1e-9)]
            if fine_enough:
                n = min(fine_enough)
            elif tiling:
                n = max(tiling)
        if max_spacing is not None:
            n = max(n, math.ceil(side / max_spacing))
        s = side / n
        tiled = _tiled_depth(extent_x, extent_y, s, depth)
        if tiled > 10 * max(extent_x, extent_y):
            raise ConfigError(
                f"fluid depth {tiled:.3g} m is more than 10 times the "
                f"{max(extent_x, extent_y):.3g} m patch (the frame's pixels times "
                "video.pixel_size): check video.pixel_size, or fluid.depth"
            )
        return cls(extent_x, extent_y, s, tiled, rest_level, smoothing_ratio, periodic)

    def counts(self) -> tuple[int, int, int]:
        """Particles along x, y and z: ``round(extent / spacing)`` per side (the target grid's
        cells, :func:`~torchfluid.guidance.targets.target_grid`) and the layers."""
        sz = _layer_spacing(self.extent_x, self.extent_y, self.spacing)
        return (max(1, round(self.extent_x / self.spacing)),
                max(1, round(self.extent_y / self.spacing)), max(1, round(self.depth / sz)))

    def lattice_spacings(self) -> tuple[float, float, float]:
        """The lattice's steps along x, y and z: each side's extent over its particle count, and
        the vertical step that keeps a cell's volume ``spacing^3`` (all three ``spacing`` where
        it divides both sides, a square patch among them)."""
        nx, ny, _ = self.counts()
        return (self.extent_x / nx, self.extent_y / ny,
                _layer_spacing(self.extent_x, self.extent_y, self.spacing))

    @property
    def h(self) -> float:
        """Kernel support radius, metres."""
        return self.smoothing_ratio * self.spacing

    @property
    def floor(self) -> float:
        return self.rest_level - self.depth

    @property
    def box(self) -> Box:
        """The SPH domain: floor to the wall tops, periodic on x and y for open water."""
        top = self.rest_level + HEADROOM_DEPTHS * self.depth
        return Box(
            lo=(0.0, 0.0, self.floor),
            hi=(self.extent_x, self.extent_y, top),
            periodic=(self.periodic, self.periodic, False),
        )

    @property
    def volume(self) -> float:
        """Rest volume of one particle, spacing^3."""
        return self.spacing**3

    def surface(
        self,
        positions: Tensor,
        columns: Tensor,
        *,
        volumes: Tensor | None = None,
        level: float = SURFACE_LEVEL,
        step: float = SURFACE_STEP,
    ) -> Tensor:
        """Height (absolute z) of the fluid surface over ``columns`` (M, 2).

        The one measurement of the fluid's surface: a simulated ground truth and every
        reconstruction are measured by it, in the same window (from
        :data:`SURFACE_SEARCH_FLOOR` of the depth above the floor to the wall tops) on samples at
        whole steps from the rest level. See :func:`torchfluid.surface.surface_height`.

        Args:
            positions: (N, 3) particle positions.
            columns: (M, 2) x, y of the columns, metres.
            volumes: (N,) particle volumes; default the rest volume ``spacing^3`` (``m / rho``
                is inflated at the surface, where the summation density lacks neighbours).
            level: the coverage that marks the surface (1: the depth where it is full).
            step: vertical sampling step, in particle spacings.

        >>> b = FluidBlock.fit(0.2, 0.2, 0.02, 0.1, 0.0, 2.0, True)
        >>> z = b.surface(b.lattice(), torch.tensor([[0.1, 0.1]]))
        >>> abs(float(z)) < 1e-3  # a block filled to the rest level
        True
        """
        dz = step * self.spacing
        lowest = self.floor + SURFACE_SEARCH_FLOOR * self.depth
        lowest = self.rest_level + math.floor((lowest - self.rest_level) / dz + 1e-6) * dz
        if volumes is None:
            volumes = torch.full_like(positions[:, 0], self.volume)
        return surface_height(
            positions, volumes, columns, self.h, (lowest, self.box.hi[2]), dz, box=self.box,
            level=level,
        )

    def particle_count(self) -> int:
        nx, ny, nz = self.counts()
        return nx * ny * nz

    def lattice(self, device=None, dtype=torch.float32) -> Tensor:
        """(N, 3) particle centres tiling the patch and the depth, x varying slowest and z
        fastest, the top layer half a (vertical) step below the rest level."""
        sx, sy, sz = self.lattice_spacings()
        if sx == sy == sz == self.spacing:
            return lattice_block(
                (0.0, 0.0, self.floor),
                (self.extent_x, self.extent_y, self.rest_level + 1e-9 * self.spacing),
                self.spacing,
                device=device,
                dtype=dtype,
            )
        axes = [lo + (torch.arange(n, dtype=torch.float64) + 0.5) * step
                for lo, n, step in zip((0.0, 0.0, self.floor), self.counts(), (sx, sy, sz),
                                       strict=True)]
        grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)
        return grid.to(device=device, dtype=dtype)


def _tiled_depth(extent_x: float, extent_y: float, spacing: float, depth: float) -> float:
    """The depth of whole layers (at least two) nearest ``depth`` under a patch tiled at
    ``spacing`` (the layers' step :func:`_layer_spacing`)."""
    sz = _layer_spacing(extent_x, extent_y, spacing)
    return max(2, round(depth / sz)) * sz


def _layer_spacing(extent_x: float, extent_y: float, spacing: float) -> float:
    """The vertical lattice step under a patch whose sides take ``round(extent / spacing)``
    particles: ``spacing`` squeezed by the cells' stretch along x and y (``spacing`` itself
    where both sides divide), so that a cell keeps the volume ``spacing^3``."""
    nx = max(1, round(extent_x / spacing))
    ny = max(1, round(extent_y / spacing))
    return spacing * (spacing / (extent_x / nx)) * (spacing / (extent_y / ny))


def settle(
    solver: WCSPHSolver,
    state: FluidState,
    cfg: GuidanceConfig,
    pull: ExternalAcceleration | None = None,
    seconds: float | None = None,
    dt_max: float | None = None,
    *,
    dt: float | None = None,
) -> FluidState:
    """Let the fluid reach equilibrium: ``cfg.settle_time`` seconds in adaptive steps of at most
    ``cfg.settle_dt`` (the stability bound still applies), or in fixed steps of at most ``dt``,
    under a drag ``-v / tau``.

    Settling only prepares the initial state: the drag removes the acoustic and sloshing
    oscillations of a lattice released under gravity, which artificial viscosity alone damps
    over many seconds. ``pull`` adds an external acceleration (the pre-roll's held targets), and
    ``seconds`` / ``dt_max`` replace the config's duration and step. ``dt`` takes equal steps of
    at most ``dt`` instead (``dt_max`` is then not used), as the guided phase does: the solver's
    adaptive bound does not shorten them, its guard halves a step that fails, and further steps
    make up the time. The steps start from ``state`` alone (no
    :class:`~torchfluid.sph.solver.StepCache`); :func:`settle_with_cache` also returns the cache
    to continue from.
    """
    return settle_with_cache(solver, state, cfg, pull, seconds, dt_max, dt=dt)[0]


def settle_with_cache(
    solver: WCSPHSolver,
    state: FluidState,
    cfg: GuidanceConfig,
    pull: ExternalAcceleration | None = None,
    seconds: float | None = None,
    dt_max: float | None = None,
    *,
    dt: float | None = None,
    cache: StepCache | None = None,
) -> tuple[FluidState, StepCache | None]:
    """:func:`settle`, starting from ``cache`` (None: from ``state`` alone) and returning the
    settled state with the cache its last step handed on (``cache`` itself when no step ran)."""
    seconds = cfg.settle_time if seconds is None else seconds
    if seconds <= 0:
        return state, cache
    rate = 1.0 / cfg.settle_damping_time

    def drag(s: FluidState, densities: Tensor) -> Tensor:
        a = s.velocities * (-rate)
        return a if pull is None else a + pull(s, densities)

    state, cache, _ = solver.advance(
        state, seconds, dt_max=cfg.settle_dt if dt_max is None else dt_max,
        external_acceleration=drag, dt=None if dt is None else seconds / steps_within(seconds, dt),
        cache=cache,
    )
    return state, cache


def coarsest_spacing(
    extent_x: float, extent_y: float, sph: SPHConfig, pair_skin: float = 0.0
) -> float | None:
    """The coarsest fluid spacing whose neighbour searches can wrap an open-water (periodic)
    patch: three grid cells of the widest search radius across its shorter side, h plus the
    larger of the fluid list's skin (``sph.skin``; auto: the top of its range) and
    ``pair_skin`` (another list's, fraction of h); None for a tank (no wrap).

    >>> round(coarsest_spacing(1.0, 1.0, SPHConfig()), 4)  # h = 2 spacings, skin up to 0.3 h
    0.1282
    """
    if not sph.periodic:
        return None
    skin = max(SKIN_RANGE[1] if sph.skin == "auto" else float(sph.skin), pair_skin)
    radius = sph.smoothing_ratio * (1.0 + skin)
    # a hair below the edge, which rounding would put on either side
    return min(extent_x, extent_y) / min_periodic_length(radius) * (1.0 - 1e-9)


def block_from_config(
    cfg: Config, extent_x: float, extent_y: float, pair_skin: float = 0.0
) -> FluidBlock:
    """The fluid block of ``cfg.fluid`` (spacing and depth in metres) under an
    ``extent_x x extent_y`` patch; ConfigError where the spacing is too coarse for it
    (:func:`check_spacing`)."""
    f = cfg.fluid
    if f.spacing == "auto" or f.depth == "auto":
        raise ConfigError(
            "fluid.spacing and fluid.depth must be metres here; 'auto' is sized from an input "
            "(torchfluid.pipeline.Reconstructor.for_input)"
        )
    block = FluidBlock.fit(
        extent_x, extent_y, float(f.spacing), float(f.depth), f.rest_level,
        cfg.sph.smoothing_ratio, cfg.sph.periodic,
    )
    check_spacing(block, cfg, pair_skin)
    return block


def check_spacing(block: FluidBlock, cfg: Config, pair_skin: float = 0.0) -> None:
    """ConfigError where the block is coarser than :func:`coarsest_spacing` (auto sizing
    stays within it)."""
    coarsest = coarsest_spacing(block.extent_x, block.extent_y, cfg.sph, pair_skin)
    if coarsest is not None and block.spacing > coarsest * (1.0 + 1e-12):
        raise ConfigError(
            f"fluid.spacing = {cfg.fluid.spacing:g} m is too coarse for the "
            f"{block.extent_x:.3g} x {block.extent_y:.3g} m open-water patch: its neighbour "
            f"searches must fit three times across it; use fluid.spacing <= {coarsest:.3g} m, "
            "or larger frames"
        )


def make_solver(block: FluidBlock, cfg: Config, device: torch.device) -> WCSPHSolver:
    """The solver ``cfg.sph.solver`` names for a fluid block (tank walls, or periodic sides for
    open water); the guidance forces enter its step as the external acceleration."""
    b = block
    return make_sph_solver(
        b.box.lo, b.box.hi, b.spacing, cfg.sph, device=device, fluid_height=b.depth,
        flow_speed=b.flow_speed,
    )
