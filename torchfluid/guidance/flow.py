"""Interior flow guidance (``guidance.w_flow``), an extension beyond the paper.

Eq. 2-4 act only on the particles within ``h`` of a target, about two layers under the surface;
the rest of the fluid follows through pressure, a frame or more late. Yet the flow under a moving
surface is known: for irrotational (linear, Airy) flow over a flat floor at depth ``d``, a surface
mode of wavevector k rising at ``w(k)`` moves the fluid at height ``zeta`` above the floor at

    w(k, zeta) = w(k) sinh(|k| zeta) / sinh(|k| d)
    u(k, zeta) = i k/|k| w(k) cosh(|k| zeta) / sinh(|k| d)

(the k = 0 mode, a uniform rise, stretches the column: ``w zeta / d``). It holds for any forcing
that is a gradient (gravity, a shaken tank's inertia), since it follows from the kinematics alone.
Mirrored at the patch edges for a walled tank (no flow through a wall), periodic for open water.

The rise rate asked of the surface is the one that brings the fluid's own surface onto the
frame's targets in one frame interval, measured once per frame at the target columns:
``w = (target - surface) / T`` ("deadbeat"). Every particle then relaxes towards the flow at the
rate ``w_flow`` (1/s), integrated implicitly like Eq. 4. A particle that starts the frame at rest
covers only :func:`relaxation_closure` of the flow's displacement; ``guidance.flow_closure: auto``
asks for the rate over that share instead. The observed ``dz/dt`` instead of the
deadbeat rate does worse: the relaxation then damps the corrections Eq. 2 makes
(docs/BENCHMARKS.md, "Interior flow guidance").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from torchfluid.grid import sample_levels

#: Depth levels (surface to floor) the flow is computed on; particles interpolate linearly.
FLOW_LEVELS = 9


def potential_flow(
    rise_rate: Tensor, cell: tuple[float, float], depth: float, walls: bool,
    heights: Sequence[float],
) -> Tensor:
    """Velocity of the linear potential flow under a surface rising at ``rise_rate``.

    Args:
        rise_rate: (B, 1, H, W) rate of rise of the surface, m/s, on a grid of cell centres.
        cell: (cell_x, cell_y) grid spacing, metres.
        depth: still-water depth d, metres.
        walls: closed tank (mirrored at the edges) rather than periodic open water.
        heights: heights zeta above the floor to evaluate at (``depth`` is the surface).

    Returns:
        (B, L, 3, H, W) velocity (u_x, u_y, w) at each of the L heights, m/s.

    >>> import math
    >>> x = (torch.arange(64) + 0.5) / 64
    >>> w = torch.cos(2 * math.pi * x).expand(1, 1, 64, 64)  # k = 2 pi, unit rise rate
    >>> v = potential_flow(w, (1 / 64, 1 / 64), 0.5, walls=False, heights=[0.5, 0.25])
    >>> float(v[0, 1, 2].max()) / (math.sinh(math.pi / 2) / math.sinh(math.pi))  # half depth
    0.9987...
    """
    if rise_rate.ndim != 4 or rise_rate.shape[1] != 1:
        raise ValueError(f"rise_rate must be (B, 1, H, W), got {tuple(rise_rate.shape)}")
    if depth <= 0:
        raise ValueError(f"depth must be > 0, got {depth}")
    h, w = rise_rate.shape[-2:]
    field = rise_rate.to(torch.float64)
    if walls:  # even extension: cosine modes, zero normal velocity at the walls
        field = torch.cat([field, field.flip(-1)], dim=-1)
        field = torch.cat([field, field.flip(-2)], dim=-2)
    ny, nx = field.shape[-2:]
    kx = 2 * torch.pi * torch.fft.fftfreq(nx, d=cell[0], dtype=torch.float64, device=field.device)
    ky = 2 * torch.pi * torch.fft.fftfreq(ny, d=cell[1], dtype=torch.float64, device=field.device)
    kyy, kxx = torch.meshgrid(ky, kx, indexing="ij")
    k = torch.sqrt(kxx**2 + kyy**2)
    kc = k.clamp_min(1e-12)
    spectrum = torch.fft.fft2(field)  # (B, 1, ny, nx)
    # sinh(k z)/sinh(k d) and cosh(k z)/sinh(k d) without overflow in deep water
    denom = -torch.expm1(-2 * kc * depth)
    levels = []
    for zeta in heights:
        z = min(max(float(zeta), 0.0), depth)
        decay = torch.exp(kc * (z - depth))
        s_ratio = torch.where(k > 0, decay * -torch.expm1(-2 * kc * z) / denom, z / depth)
        c_ratio = torch.where(k > 0, decay * (1 + torch.exp(-2 * kc * z)) / denom, 0.0)
        horizontal = 1j * c_ratio / kc * spectrum
        u = torch.fft.ifft2(kxx * horizontal).real
        v = torch.fft.ifft2(kyy * horizontal).real
        wz = torch.fft.ifft2(s_ratio * spectrum).real
        levels.append(torch.cat([u, v, wz], dim=1)[..., :h, :w])  # (B, 3, h, w)
    return torch.stack(levels, dim=1).to(rise_rate.dtype)


@dataclass(frozen=True)
class FlowField:
    """The interior flow of one frame, on depth levels over the target columns.

    Attributes:
        levels: (L, 3, H, W) velocity at L heights, from the surface (0) to the floor (L - 1).
        cell: (cell_x, cell_y) column spacing, metres (column (i, j) centred at
            ((j + 1/2) cell_x, (i + 1/2) cell_y)).
        floor: z of the floor.
        depth: still-water depth, metres.
        periodic: open water that wraps across the patch edges (False: a walled tank).
    """

    levels: Tensor
    cell: tuple[float, float]
    floor: float
    depth: float
    periodic: bool = False

    def sample(self, positions: Tensor) -> Tensor:
        """(N, 3) flow velocity at (N, 3) positions: bilinear across, linear between levels.

        Above the still surface the surface level holds, below the floor the floor level.
        Across, beyond the outermost column centres, periodic open water interpolates with the
        columns on the far side of the seam (positions are wrapped into the patch); in a walled
        tank the border columns hold.
        """
        n_levels = self.levels.shape[0]
        levels = self.levels.to(positions.dtype)
        x, y = positions[:, 0], positions[:, 1]
        if self.periodic:  # one wrapped column on every side, the patch shifted by one cell
            levels = F.pad(levels, (1, 1, 1, 1), mode="circular")
            x, y = x + self.cell[0], y + self.cell[1]
        depth_below = (self.floor + self.depth - positions[:, 2]).clamp(0.0, self.depth)
        return sample_levels(levels, x, y, depth_below * ((n_levels - 1) / self.depth), self.cell)


def deadbeat_flow(
    target_heights: Tensor, surface: Tensor, shape: tuple[int, int], cell: tuple[float, float],
    floor: float, depth: float, frame_interval: float, walls: bool,
) -> FlowField:
    """The flow that brings ``surface`` onto ``target_heights`` in one frame interval.

    Args:
        target_heights: (M,) absolute z the surface should reach, one per target column.
        surface: (M,) the fluid's surface now, same columns.
        shape: (ny, nx) of the column grid (M = ny * nx, x fastest).
        cell: (cell_x, cell_y) column spacing, metres.
        floor: z of the floor.
        depth: still-water depth, metres.
        frame_interval: T, seconds.
        walls: closed tank rather than periodic open water.

    >>> f = deadbeat_flow(torch.full((4,), 0.01), torch.zeros(4), (2, 2), (0.5, 0.5), -0.2, 0.2,
    ...                   0.04, walls=True)
    >>> f.sample(torch.tensor([[0.5, 0.5, 0.0]])).tolist()  # a uniform rise of 0.25 m/s
    [[0.0, 0.0, 0.25]]
    """
    if target_heights.shape != surface.shape or target_heights.numel() != shape[0] * shape[1]:
        raise ValueError(
            f"target heights {tuple(target_heights.shape)} and surface {tuple(surface.shape)} "
            f"must both hold the {shape[0]} x {shape[1]} columns"
        )
    rise = ((target_heights - surface) / frame_interval).view(1, 1, *shape)
    heights = [depth * (1 - k / (FLOW_LEVELS - 1)) for k in range(FLOW_LEVELS)]
    levels = potential_flow(rise, cell, depth, walls, heights)[0]
    return FlowField(levels, cell, floor, depth, periodic=not walls)


def relaxation_closure(rate: float, dt: float, steps: int) -> float:
    """The share of a flow's displacement over ``steps`` steps of ``dt`` that a particle starting
    at rest covers while its velocity relaxes towards the flow at ``rate`` (1/s), integrated as
    :func:`flow_acceleration` with ``implicit_dt = dt`` and symplectic Euler.

    After step n the particle moves at ``1 - r^n`` of the flow, ``r = 1 / (1 + rate dt)``; its
    displacement sums those. The continuous limit is ``1 - (1 - exp(-rate T)) / (rate T)``.

    >>> round(relaxation_closure(80.0, 0.04 / 11, 11), 3)  # the Quickstart: 80/s, 11 steps
    0.706
    >>> relaxation_closure(0.0, 0.01, 4)
    0.0
    """
    if rate <= 0 or steps <= 0:
        return 0.0
    r = 1.0 / (1.0 + rate * dt)
    return 1.0 - r * (1.0 - r**steps) / ((1.0 - r) * steps)


def flow_acceleration(
    velocities: Tensor, flow: Tensor, rate: float, implicit_dt: float = 0.0
) -> Tensor:
    """Relaxation of (N, 3) ``velocities`` towards ``flow`` at ``rate`` (1/s), m/s^2.

    Backward Euler over ``implicit_dt`` (as for Eq. 4): stable at any rate.

    >>> flow_acceleration(torch.zeros(1, 3), torch.ones(1, 3), 10.0).tolist()
    [[10.0, 10.0, 10.0]]
    """
    return rate * (flow - velocities) / (1.0 + rate * implicit_dt)
