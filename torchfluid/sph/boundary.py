"""Solid walls as boundary particles with volume-weighted contributions (Akinci et al. 2012).

A box tank ``[lo, hi]`` gets ``layers`` lattice layers of boundary particles outside each wall
(floor, side walls on non-periodic axes, and a lid when closed). Each boundary particle ``b`` gets
the volume ``V_b = 1 / sum_k W(x_b - x_k)`` over its boundary neighbors ``k`` (Akinci et al. 2012,
Eq. 4) and acts on fluid particle ``i`` as a fluid particle of mass ``psi_b = rho_0 V_b``: in the
density sum (``rho_i += psi_b W_ib``), in the pressure force and, optionally, as a no-slip wall in
the viscous force.

Example:
    >>> import torch
    >>> b = box_boundary_particles((0.0, 0.0), (1.0, 0.5), spacing=0.1, layers=2)
    >>> b.shape
    torch.Size([48, 2])
    >>> bool((b[:, 1] < 0.5).all())  # open top: walls reach the top of the tank, no lid
    True
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from torchfluid.sph.kernels import cubic_spline
from torchfluid.sph.neighbors import Box, minimum_image, neighbor_pairs

__all__ = ["boundary_volumes", "box_boundary_particles", "tank_interior"]


def _side_samples(lo: float, hi: float, spacing: float) -> Tensor:
    """Centres (float64) of ``round((hi - lo) / spacing)`` even steps tiling ``[lo, hi]``, as the
    fluid's lattice tiles a side (:meth:`~torchfluid.guidance.fluid.FluidBlock.lattice`): steps of
    ``spacing`` itself where it divides the side, else stretched or squeezed to fit."""
    n = max(1, round((hi - lo) / spacing))
    step = spacing if abs(n * spacing - (hi - lo)) <= 1e-6 * spacing else (hi - lo) / n
    return lo + (torch.arange(n, dtype=torch.float64) + 0.5) * step


def tank_interior(lo: Sequence[float], hi: Sequence[float], spacing: float) -> Tensor:
    """(N, d) float64 rest lattice of the tank's interior, sampled along each axis as the walls
    of :func:`box_boundary_particles` are (:func:`_side_samples`): the virtual fluid of
    :func:`boundary_volumes`. Where ``spacing`` divides every side it is
    :func:`~torchfluid.sph.state.lattice_block`'s.

    >>> tank_interior((0.0, 0.0), (0.28, 0.1), 0.1).shape  # 3 steps across 0.28 m, 1 up
    torch.Size([3, 2])
    """
    axes = [_side_samples(float(a), float(b), spacing) for a, b in zip(lo, hi, strict=True)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, len(lo))


def _axis_coordinates(
    lo: float, hi: float, spacing: float, layers: int, lower: bool, upper: bool, periodic: bool
) -> tuple[Tensor, Tensor]:
    """Coordinates along one axis (float64) and whether each lies in a wall layer.

    Along a wall the samples tile the whole side evenly (:func:`_side_samples`), as the fluid's
    columns do, so that no stretch of floor or wall next to the fluid is left without samples
    where ``spacing`` does not divide the side; across it the layers are ``spacing`` apart."""
    if periodic:
        n = max(1, round((hi - lo) / spacing))
        step = (hi - lo) / n
        coords = lo + (torch.arange(n, dtype=torch.float64) + 0.5) * step
        return coords, torch.zeros(n, dtype=torch.bool)
    inside = _side_samples(lo, hi, spacing)
    n = inside.shape[0]
    parts = [inside]
    walls = [torch.zeros(n, dtype=torch.bool)]
    layer = torch.arange(layers, dtype=torch.float64)
    if lower:
        parts.insert(0, (lo - (layer + 0.5) * spacing).flip(0))
        walls.insert(0, torch.ones(layers, dtype=torch.bool))
    if upper:
        parts.append(hi + (layer + 0.5) * spacing)
        walls.append(torch.ones(layers, dtype=torch.bool))
    return torch.cat(parts), torch.cat(walls)


def box_boundary_particles(
    lo: Sequence[float],
    hi: Sequence[float],
    spacing: float,
    layers: int,
    *,
    periodic: Sequence[bool] | None = None,
    closed_top: bool = False,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """Boundary particles of a box tank whose inner faces are ``lo`` and ``hi``.

    Wall particles sit on the lattice ``face -/+ (k + 1/2) * spacing``, ``k < layers``, so the first
    wall layer is as far from the face as the first fluid layer of :func:`lattice_block`. The last
    axis is vertical: its lower face is the floor, its upper face a lid only when ``closed_top``.
    Periodic axes get no walls (their lattice tiles the period exactly).

    Args:
        lo, hi: inner corners of the tank (2 or 3 numbers).
        spacing: particle spacing (same as the fluid's).
        layers: wall thickness in particle layers; use ``ceil(h / spacing)`` for full support.
        periodic: per-axis flags (default: none periodic).
        closed_top: add a lid at ``hi`` of the vertical axis.
        device, dtype: of the result.

    Returns:
        (Nb, d) boundary positions.

    Example:
        >>> box_boundary_particles((0, 0, 0), (0.4, 0.4, 0.4), 0.1, 1).shape[0]  # floor + 4 walls
        116
    """
    dim = len(lo)
    if len(hi) != dim or dim not in (2, 3):
        raise ValueError(f"lo and hi must both have length 2 or 3, got {len(lo)} and {len(hi)}")
    if layers < 1:
        raise ValueError(f"layers must be >= 1, got {layers}")
    if spacing <= 0:
        raise ValueError(f"spacing must be > 0, got {spacing}")
    flags = [False] * dim if periodic is None else [bool(p) for p in periodic]
    if flags[-1]:
        raise ValueError("the vertical (last) axis cannot be periodic")
    coords, walls = [], []
    for k in range(dim):
        vertical = k == dim - 1
        c, w = _axis_coordinates(
            float(lo[k]),
            float(hi[k]),
            spacing,
            layers,
            lower=not flags[k],
            upper=not flags[k] and (not vertical or closed_top),
            periodic=flags[k],
        )
        coords.append(c)
        walls.append(w)
    grid = torch.stack(torch.meshgrid(*coords, indexing="ij"), dim=-1).reshape(-1, dim)
    in_wall = torch.stack(torch.meshgrid(*walls, indexing="ij"), dim=-1).reshape(-1, dim).any(-1)
    return grid[in_wall].to(device=device, dtype=dtype)


def boundary_volumes(
    boundary_positions: Tensor,
    h: float,
    box: Box | None = None,
    virtual_fluid: Tensor | None = None,
) -> Tensor:
    """Akinci volumes ``V_b = 1 / sum_k W(x_b - x_k)`` (the sum includes ``b`` itself).

    Akinci's sum runs over boundary particles only, which suits a single-layer wall (its volumes
    grow to make up for the missing layers). For a wall several layers thick on the fluid's
    lattice that over-weights the inner layer (by about 20 % in 2D at ``h = 2 spacing``) and fluid
    next to the wall is over-dense. Pass ``virtual_fluid`` (a rest lattice of the tank's interior)
    to include it in the sum: the volumes are then the inverse number density of the combined
    sampling, which is ``spacing^d`` along flat walls and still adapts at corners, edges and
    irregular samplings.

    Example:
        >>> b = box_boundary_particles((0.0, 0.0), (1.0, 1.0), 0.1, 2)
        >>> v = boundary_volumes(b, h=0.2)
        >>> bool(((v > 0.0099) & (v < 0.03)).all())  # about spacing^2 inside, larger at edges
        True
    """
    if boundary_positions.ndim != 2 or boundary_positions.shape[1] not in (2, 3):
        raise ValueError(
            f"boundary_positions must have shape (Nb, 2) or (Nb, 3), got "
            f"{tuple(boundary_positions.shape)}"
        )
    dim = boundary_positions.shape[1]
    sources = boundary_positions
    if virtual_fluid is not None:
        sources = torch.cat([boundary_positions, virtual_fluid.to(boundary_positions.dtype)])
    i, j = neighbor_pairs(boundary_positions, sources, h, box=box, include_self=True)
    r = torch.linalg.vector_norm(minimum_image(boundary_positions[i] - sources[j], box), dim=-1)
    total = torch.zeros(boundary_positions.shape[0], device=r.device, dtype=r.dtype)
    total.index_add_(0, i, cubic_spline(r, h, dim))
    return 1.0 / total
