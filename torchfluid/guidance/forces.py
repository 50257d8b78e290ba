"""The guidance forces of the paper: position traction (Eq. 2, alpha of Eq. 3) and velocity
guidance (Eq. 4), as accelerations on the fluid particles.

Kernel normalization. The paper gives ``w_a = 0.5/h`` and ``w_m = 0.015/h`` without units. Here the
target kernel is the density kernel weighted by the particle volume, ``W_t(d) = V0 W(d, h)`` with
``V0 = spacing^3`` (dimensionless: summed over a target sheet at the fluid spacing it is of order
one), and the forces are accelerations: ``w_a`` (h in metres) is read as m/s^2 and ``w_m`` as 1/s.
At h = 0.04 m the paper's weights give a traction of at most 12.5 m/s^2 per unit of kernel weight,
the order of gravity, which is what lets a target lift the surface against it; they are stable at
the paper's dt = 0.001 s. docs/BENCHMARKS.md shows the sensitivity to both weights.

Eq. 3 uses the density kernel as the paper says ("as the same as the density approximation"):
``alpha_g = 1 - min(1, sum_i m_i / rho_i W(d_gi, h))``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from torchfluid.guidance.targets import TargetParticles
from torchfluid.sph.kernels import cubic_spline
from torchfluid.sph.neighbors import Box, minimum_image, sum_over_pairs


@dataclass(frozen=True)
class GuidanceWeights:
    """Weights of Eq. 2 and 4 in SI units (see the module doc for the normalization).

    Attributes:
        w_a: position traction, m/s^2 (the paper's 0.5/h with h in metres).
        w_m: velocity guidance, 1/s (the paper's 0.015/h).
        h: kernel support radius, metres.
        implicit_dt: step over which Eq. 4 (and the interior flow) are taken implicitly; 0 for
            Eq. 4 as written.
        w_flow: interior flow guidance rate, 1/s (:mod:`torchfluid.guidance.flow`; 0: off).
    """

    w_a: float
    w_m: float
    h: float
    implicit_dt: float = 0.0
    w_flow: float = 0.0

    @classmethod
    def from_paper_units(
        cls, w_a: float, w_m: float, h: float, implicit_dt: float = 0.0, w_flow: float = 0.0
    ) -> GuidanceWeights:
        """``w_a`` and ``w_m`` given in units of 1/h, as in the paper (0.5 and 0.015); ``w_flow``
        in 1/s."""
        return cls(w_a=w_a / h, w_m=w_m / h, h=h, implicit_dt=implicit_dt, w_flow=w_flow)


@dataclass(frozen=True)
class GuidanceForces:
    """Result of :func:`guidance_acceleration`.

    Attributes:
        acceleration: (N, 3) Eq. 2 + Eq. 4 per fluid particle, m/s^2.
        alpha: (M,) Eq. 3 scale factor per target (1 = uncovered, 0 = fully covered).
        coverage: (M,) sum_i m_i/rho_i W(d_gi, h) per target.
    """

    acceleration: Tensor
    alpha: Tensor
    coverage: Tensor


def guidance_acceleration(
    fluid_positions: Tensor,
    fluid_velocities: Tensor,
    fluid_densities: Tensor,
    fluid_mass: float,
    targets: TargetParticles,
    pairs: tuple[Tensor, Tensor],
    weights: GuidanceWeights,
    box: Box | None = None,
) -> GuidanceForces:
    """Eq. 2-4 for every fluid particle from the fluid-target pairs within the support radius.

    The forces are force densities (the SPH convention of the paper's Eq. 1, after Mueller et al.
    2003) with the density kernel W (1/m^3); the acceleration is ``f / rho_i``.

    Args:
        fluid_positions: (N, 3) r_i.
        fluid_velocities: (N, 3) v_i.
        fluid_densities: (N,) rho_i.
        fluid_mass: m_i (one mass for all particles), kg.
        targets: this frame's targets (M of them).
        pairs: (i_fluid, g_target) index tensors of the pairs closer than ``weights.h``.
        weights: the guidance weights.
        box: the domain; on its periodic axes ``R_g - r_i`` is the minimum image.

    Returns:
        The accelerations, alpha and coverage.

    >>> import torch
    >>> from torchfluid.guidance.targets import TargetParticles
    >>> t = TargetParticles(torch.tensor([[0.0, 0.0, 0.01]]), torch.zeros(1, 3))
    >>> w = GuidanceWeights(w_a=10.0, w_m=0.0, h=0.04)
    >>> pairs = (torch.tensor([0]), torch.tensor([0]))
    >>> out = guidance_acceleration(torch.zeros(1, 3), torch.zeros(1, 3), torch.full((1,), 1e3),
    ...                             1e-3, t, pairs, w)
    >>> bool(out.acceleration[0, 2] > 0)  # pulled up towards the target above it
    True
    """
    if fluid_positions.ndim != 2 or fluid_positions.shape[1] != 3:
        raise ValueError(f"fluid positions must be (N, 3), got {tuple(fluid_positions.shape)}")
    if fluid_densities.shape != fluid_positions.shape[:1]:
        raise ValueError(
            f"fluid densities must be ({fluid_positions.shape[0]},), "
            f"got {tuple(fluid_densities.shape)}"
        )
    i, g = pairs
    n = fluid_positions.shape[0]
    delta = minimum_image(
        targets.positions.index_select(0, g) - fluid_positions.index_select(0, i), box
    )
    dist = torch.linalg.vector_norm(delta, dim=1)
    kernel = cubic_spline(dist, weights.h, 3)
    inv_rho = 1.0 / fluid_densities

    # Eq. 3: coverage of each target by the fluid, sum_i m_i / rho_i W(d_gi, h).
    coverage = torch.zeros(targets.positions.shape[0], dtype=kernel.dtype, device=kernel.device)
    coverage = coverage.scatter_add(0, g, fluid_mass * inv_rho.index_select(0, i) * kernel)
    alpha = 1.0 - coverage.clamp(max=1.0)

    # Per pair, what each particle sums: Eq. 2's traction along the unit direction (undefined
    # where a particle sits exactly on its target), and Eq. 4's rate sum_g w_m W and pull
    # sum_g w_m W V_g, summed over the pairs as seven columns at once.
    traction = (weights.w_a * alpha.index_select(0, g) * kernel / dist.clamp_min(1e-12))
    rate_pair = weights.w_m * kernel
    columns = torch.cat([
        traction[:, None] * delta, rate_pair[:, None],
        rate_pair[:, None] * targets.velocities.index_select(0, g),
    ], dim=1)
    sums = sum_over_pairs(columns, i, n)
    traction, rate, pull = sums[:, :3], sums[:, 3], sums[:, 4:]

    # Eq. 4 is a linear relaxation v -> V_bar at the rate c_i = w_m sum_g W / rho_i, with V_bar
    # the kernel-weighted mean target velocity. Taken implicitly over the step (backward Euler:
    # c (V_bar - v) / (1 + c dt)) it is stable at any rate; implicit_dt = 0 gives Eq. 4 as is.
    guidance = pull - rate[:, None] * fluid_velocities
    rate = rate * inv_rho
    if weights.implicit_dt > 0:
        guidance = guidance / (1.0 + weights.implicit_dt * rate)[:, None]
    acceleration = (traction + guidance) * inv_rho[:, None]
    return GuidanceForces(acceleration, alpha, coverage)
