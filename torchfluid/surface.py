"""The free surface of a particle fluid as a height field.

The surface over a column ``(x, y)`` is the topmost height where the SPH coverage
``c(p) = sum_j V_j W(|p - r_j|, h)`` (the Shepard sum, 1 inside the fluid, 0 outside) crosses one
half. For a lattice of spacing ``s`` whose top layer lies at ``z_top`` this is ``z_top + s/2``:
the top of the volume the particles stand for, so a block filled up to the rest level has its
surface at the rest level. Ground truth and reconstruction are measured with the same function.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchfluid.sph.kernels import cubic_spline
from torchfluid.sph.neighbors import Box, minimum_image, neighbor_pairs

#: The coverage that marks the surface.
SURFACE_LEVEL = 0.5


def surface_height(
    positions: Tensor,
    volumes: Tensor,
    xy: Tensor,
    h: float,
    z_range: tuple[float, float],
    dz: float,
    box: Box | None = None,
    level: float = SURFACE_LEVEL,
) -> Tensor:
    """Height of the fluid surface over each column ``xy``.

    Args:
        positions: (N, 3) particle positions.
        volumes: (N,) particle volumes m / rho (or the rest volume spacing^3).
        xy: (M, 2) columns, metres.
        h: kernel support radius.
        z_range: (z_lo, z_hi) searched; z_lo must lie inside the fluid, z_hi above it.
        dz: vertical sampling step (the crossing is interpolated linearly between samples).
        box: the domain, whose x and y axes may wrap (not z: the surface is searched along it).
        level: the coverage that marks the surface (another level gives that iso-surface).

    Returns:
        (M,) surface heights; ``z_lo`` where a column holds no fluid above ``z_lo``.

    Raises:
        ValueError: inputs of the wrong shape, an empty window or step, a box that wraps z, or
            positions that are not finite.

    >>> s = 0.02
    >>> g = (torch.arange(10.0) + 0.5) * s
    >>> X, Y, Z = torch.meshgrid(g, g, g - 0.2, indexing="ij")
    >>> block = torch.stack([X, Y, Z], -1).reshape(-1, 3)  # top layer at z = -0.01
    >>> z = surface_height(block, torch.full((1000,), s**3), torch.tensor([[0.1, 0.1]]), 2 * s,
    ...                    (-0.1, 0.05), s / 4)
    >>> abs(float(z) - 0.0) < 1e-3
    True
    """
    if positions.ndim != 2 or positions.shape[1] != 3:
        raise ValueError(f"positions must be (N, 3), got {tuple(positions.shape)}")
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"xy must be (M, 2), got {tuple(xy.shape)}")
    z_lo, z_hi = z_range
    if not z_hi > z_lo or dz <= 0:
        raise ValueError(f"need z_hi > z_lo and dz > 0, got z_range={z_range}, dz={dz}")
    if box is not None and box.periodic[2]:
        raise ValueError("the surface is searched along an open z axis: box must not wrap z")
    if not bool(torch.isfinite(positions).all()):
        raise ValueError("positions contain NaN or inf")
    dtype = positions.dtype
    zs = torch.arange(z_lo, z_hi + 0.5 * dz, dz, device=positions.device, dtype=dtype)
    m, k = xy.shape[0], zs.shape[0]
    # Column by column: the particles within h of a column's axis (a 2D search), each evaluated
    # on the band of samples within h of its height. That is the coverage a 3D search around
    # every sample sums, at a cost that does not grow with the depth of the window.
    band = math.floor(2 * h / dz) + 2
    # the window's samples, then a band's overhang above them (summed into, then cut off)
    samples_z = torch.cat([zs, zs[-1] + dz * torch.arange(1, band + 1, device=zs.device)])
    coverage = torch.zeros(m, k + band, device=positions.device, dtype=dtype)
    reach = (positions[:, 2] > z_lo - h) & (positions[:, 2] < float(zs[-1]) + h)
    fluid, volumes = positions[reach], volumes[reach].to(dtype)
    flat = None if box is None else Box(box.lo[:2], box.hi[:2], box.periodic[:2])
    i, j = neighbor_pairs(xy.to(dtype), fluid[:, :2].contiguous(), h, box=flat)
    if i.numel() > 0:
        z = fluid[j, 2]
        first = torch.ceil((z - h - z_lo) / dz).long().clamp_(min=0)  # <= k - 1 within reach
        samples = first[:, None] + torch.arange(band, device=z.device)
        r2 = minimum_image(xy[i].to(dtype) - fluid[j, :2], flat).square().sum(1)
        dist = (r2[:, None] + (samples_z[samples] - z[:, None]).square()).sqrt()
        coverage.view(-1).index_add_(
            0, (i[:, None] * (k + band) + samples).view(-1),
            (volumes[j, None] * cubic_spline(dist, h, 3)).view(-1),
        )
    coverage = coverage[:, :k]

    above = coverage >= level
    index = torch.arange(k, device=positions.device)
    top = torch.where(above, index, -1).amax(dim=1)  # last sample inside the fluid, -1 if none
    has = top >= 0
    top = top.clamp(min=0)
    nxt = (top + 1).clamp(max=k - 1)
    c0 = coverage.gather(1, top[:, None])[:, 0]
    c1 = torch.where(nxt > top, coverage.gather(1, nxt[:, None])[:, 0], torch.zeros_like(c0))
    frac = ((c0 - level) / (c0 - c1).clamp_min(1e-12)).clamp(0.0, 1.0)
    z = zs[top] + frac * dz
    return torch.where(has, z, torch.full_like(z, z_lo))
