"""SPH smoothing kernels: the cubic spline with compact support radius ``h``.

Convention: ``h`` is the **support radius** (``W(r) = 0`` for ``r >= h``), as in SPlisHSPlasH and
Becker & Teschner 2007 (their smoothing length is ``h / 2``). With ``q = r / h``::

    W(q) = k * (6 q^3 - 6 q^2 + 1)      0   <= q <= 1/2
    W(q) = k * 2 (1 - q)^3              1/2 <  q <= 1
    W(q) = 0                            q > 1

with ``k = 8 / (pi h^3)`` in 3D and ``k = 40 / (7 pi h^2)`` in 2D, so that the kernel integrates to
one over the plane or space. On a lattice of spacing ``h / 2`` (``smoothing_ratio = 2``) the
discrete sum ``sum_j W(x_i - x_j) * spacing^d`` is 1 to within 0.1 % in 2D and 3D.

Gradients come in two forms:

* :func:`cubic_spline_grad` returns the radial derivative ``dW/dr`` (a scalar per distance,
  ``<= 0``);
* :func:`cubic_spline_grad_factor` returns ``F(r) = (dW/dr) / r``, finite at ``r = 0``, so that the
  vector gradient with respect to ``x_i`` is ``grad_i W(x_i - x_j) = F(r) * (x_i - x_j)``
  (:func:`cubic_spline_grad_vector`). The solver uses this form: no division by ``r``.

Example:
    >>> import torch
    >>> r = torch.tensor([0.0, 0.5, 1.0])
    >>> cubic_spline(r, h=1.0, dim=3) * 3.14159265 / 8
    tensor([1.0000, 0.2500, 0.0000])
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


def kernel_constant(h: float, dim: int) -> float:
    """The normalization ``k`` of the cubic spline with support radius ``h`` in ``dim`` dims.

    Example:
        >>> round(kernel_constant(1.0, 3), 6)
        2.546479
    """
    if h <= 0:
        raise ValueError(f"support radius h must be > 0, got {h}")
    if dim == 3:
        return 8.0 / (math.pi * h**3)
    if dim == 2:
        return 40.0 / (7.0 * math.pi * h**2)
    raise ValueError(f"dim must be 2 or 3, got {dim}")


def cubic_spline(r: Tensor, h: float, dim: int) -> Tensor:
    """Kernel value ``W(r)`` for distances ``r >= 0`` (any shape; same dtype/device out).

    Example:
        >>> float(cubic_spline(torch.tensor(2.0), h=2.0, dim=2))
        0.0
    """
    k = kernel_constant(h, dim)
    _, a, b = _spline_parts(r, h)
    # products, not pow: pow costs several multiplications on CPU
    return (2.0 * k) * torch.sub(a * a * a, b * b * b, alpha=4.0)


def cubic_spline_grad(r: Tensor, h: float, dim: int) -> Tensor:
    """Radial derivative ``dW/dr`` (``<= 0``; zero at ``r = 0`` and for ``r >= h``).

    Example:
        >>> abs(float(cubic_spline_grad(torch.tensor(0.0), h=1.0, dim=3)))
        0.0
    """
    k = kernel_constant(h, dim)
    _, a, b = _spline_parts(r, h)
    return (-6.0 * k / h) * torch.sub(a * a, b * b, alpha=4.0)


def cubic_spline_grad_factor(r: Tensor, h: float, dim: int) -> Tensor:
    """``F(r) = (dW/dr) / r``, finite everywhere (``-12 k / h^2`` at ``r = 0``, 0 for ``r >= h``).

    ``grad_i W(x_i - x_j) = F(r_ij) * (x_i - x_j)``.

    Example:
        >>> r = torch.tensor([0.3, 0.8])
        >>> torch.allclose(cubic_spline_grad_factor(r, 1.0, 3) * r, cubic_spline_grad(r, 1.0, 3))
        True
    """
    return cubic_spline_and_grad_factor(r, h, dim)[1]


def cubic_spline_and_grad_factor(r: Tensor, h: float, dim: int) -> tuple[Tensor, Tensor]:
    """``W(r)`` and ``F(r) = (dW/dr) / r`` together, from one set of shared terms (the SPH
    density pass needs both).

    Both are written without branches in ``a = max(1 - q, 0)`` and ``b = max(1/2 - q, 0)``:
    ``W = 2 k (a^3 - 4 b^3)`` and ``F = -(6 k / h^2) (a^2 / max(q, 1/2) + 2 q b)``, which equal
    the two pieces on either side of ``q = 1/2`` (``b = 0`` beyond it) and are finite at
    ``r = 0``. A select costs several times an arithmetic pass on CPU.

    Example:
        >>> r = torch.tensor([0.0, 0.25, 0.75])
        >>> w, f = cubic_spline_and_grad_factor(r, 1.0, 3)
        >>> k = kernel_constant(1.0, 3)
        >>> [round(v, 4) for v in (w / k).tolist()], [round(v, 4) for v in (f / k).tolist()]
        ([1.0, 0.7188, 0.0312], [-12.0, -7.5, -0.5])
    """
    k = kernel_constant(h, dim)
    q, a, b = _spline_parts(r, h)
    a2 = a * a
    w = (2.0 * k) * torch.sub(a2 * a, b * b * b, alpha=4.0)
    f = (-6.0 * k / (h * h)) * torch.addcmul(a2 / torch.clamp(q, min=0.5), q, b, value=2.0)
    return w, f


def _spline_parts(r: Tensor, h: float) -> tuple[Tensor, Tensor, Tensor]:
    """``q = r / h``, ``a = max(1 - q, 0)`` and ``b = max(1/2 - q, 0)``."""
    q = r * (1.0 / h)
    return q, torch.clamp(1.0 - q, min=0.0), torch.clamp(0.5 - q, min=0.0)


def cubic_spline_grad_vector(dx: Tensor, h: float, dim: int) -> Tensor:
    """Vector gradient ``grad_i W(x_i - x_j)`` from displacements ``dx = x_i - x_j`` (..., d).

    Example:
        >>> g = cubic_spline_grad_vector(torch.tensor([[0.5, 0.0, 0.0]]), 1.0, 3)
        >>> bool(g[0, 0] < 0)  # points from j towards i, with a negative sign: W falls with r
        True
    """
    if dx.shape[-1] != dim:
        raise ValueError(f"dx must have last dimension {dim}, got shape {tuple(dx.shape)}")
    r = torch.linalg.vector_norm(dx, dim=-1)
    return cubic_spline_grad_factor(r, h, dim).unsqueeze(-1) * dx
