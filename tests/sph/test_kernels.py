"""Cubic spline kernel: normalization, compact support, symmetry, gradient."""

from __future__ import annotations

import math

import pytest
import torch

from torchfluid.sph.kernels import (
    cubic_spline,
    cubic_spline_and_grad_factor,
    cubic_spline_grad,
    cubic_spline_grad_factor,
    cubic_spline_grad_vector,
    kernel_constant,
)
from torchfluid.sph.state import lattice_block


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("h", [0.5, 1.0, 2.0])
def test_normalization_integrates_to_one(dim, h):
    r = torch.linspace(0.0, h, 20001, dtype=torch.float64)
    w = cubic_spline(r, h, dim)
    shell = 2 * math.pi * r if dim == 2 else 4 * math.pi * r**2
    assert float(torch.trapezoid(w * shell, r)) == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("dim", [2, 3])
def test_lattice_sum_is_one_at_smoothing_ratio_two(dim):
    spacing = 0.1
    x = lattice_block((0.0,) * dim, (1.0,) * dim, spacing, dtype=torch.float64)
    centre = x[torch.argmin(((x - 0.55) ** 2).sum(1))]
    r = torch.linalg.vector_norm(x - centre, dim=1)
    total = float(cubic_spline(r, 2 * spacing, dim).sum() * spacing**dim)
    assert total == pytest.approx(1.0, abs=2e-3)


@pytest.mark.parametrize("dim", [2, 3])
def test_compact_support_and_positivity(dim):
    r = torch.tensor([0.999, 1.0, 1.5, 10.0], dtype=torch.float64)
    w = cubic_spline(r, 1.0, dim)
    assert w[0] > 0 and bool((w[1:] == 0).all())
    assert bool((cubic_spline_grad(r, 1.0, dim)[1:] == 0).all())
    assert bool((cubic_spline_grad_factor(r, 1.0, dim)[1:] == 0).all())
    q = torch.linspace(0, 1, 101, dtype=torch.float64)
    assert bool((cubic_spline(q, 1.0, dim) >= 0).all())


@pytest.mark.parametrize("dim", [2, 3])
def test_continuity_at_half_support(dim):
    eps = 1e-9
    lo = torch.tensor(0.5 - eps, dtype=torch.float64)
    hi = torch.tensor(0.5 + eps, dtype=torch.float64)
    assert float(cubic_spline(lo, 1.0, dim)) == pytest.approx(float(cubic_spline(hi, 1.0, dim)))
    assert float(cubic_spline_grad(lo, 1.0, dim)) == pytest.approx(
        float(cubic_spline_grad(hi, 1.0, dim)), rel=1e-6
    )


@pytest.mark.parametrize("dim", [2, 3])
def test_gradient_matches_finite_differences(dim):
    r = torch.linspace(0.01, 0.99, 200, dtype=torch.float64)
    eps = 1e-6
    fd = (cubic_spline(r + eps, 1.0, dim) - cubic_spline(r - eps, 1.0, dim)) / (2 * eps)
    torch.testing.assert_close(cubic_spline_grad(r, 1.0, dim), fd, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(cubic_spline_grad_factor(r, 1.0, dim) * r, fd, rtol=1e-5, atol=1e-6)


def test_grad_factor_finite_at_zero():
    f0 = cubic_spline_grad_factor(torch.tensor(0.0, dtype=torch.float64), 2.0, 3)
    assert float(f0) == pytest.approx(-12 * kernel_constant(2.0, 3) / 4.0)


@pytest.mark.parametrize("dim", [2, 3])
def test_vector_gradient_is_antisymmetric_and_radial(dim):
    torch.manual_seed(0)
    dx = (torch.rand(50, dim, dtype=torch.float64) - 0.5) * 1.5
    g = cubic_spline_grad_vector(dx, 1.0, dim)
    torch.testing.assert_close(cubic_spline_grad_vector(-dx, 1.0, dim), -g)
    r = torch.linalg.vector_norm(dx, dim=1)
    # radial: parallel to dx, magnitude |dW/dr|
    torch.testing.assert_close(
        torch.linalg.vector_norm(g, dim=1), cubic_spline_grad(r, 1.0, dim).abs()
    )
    cross = g[:, 0] * dx[:, 1] - g[:, 1] * dx[:, 0]
    torch.testing.assert_close(cross, torch.zeros_like(cross))
    # symmetry of W itself
    torch.testing.assert_close(cubic_spline(r, 1.0, dim), cubic_spline(r.flip(0), 1.0, dim).flip(0))


def test_bad_arguments():
    with pytest.raises(ValueError, match="dim must be 2 or 3"):
        cubic_spline(torch.tensor(0.1), 1.0, 4)
    with pytest.raises(ValueError, match="h must be > 0"):
        cubic_spline(torch.tensor(0.1), 0.0, 3)
    with pytest.raises(ValueError, match=r"\(5, 2\)"):
        cubic_spline_grad_vector(torch.zeros(5, 2), 1.0, 3)


def test_dtype_and_device_kept():
    r = torch.rand(4, dtype=torch.float32)
    assert cubic_spline(r, 1.0, 3).dtype == torch.float32
    assert cubic_spline_grad_factor(r.double(), 1.0, 2).dtype == torch.float64


@pytest.mark.parametrize("dim", [2, 3])
def test_branch_free_forms_equal_the_piecewise_spline(dim):
    """W, dW/dr and F against the textbook pieces either side of q = 1/2, in float64."""
    h = 0.04
    r = torch.linspace(0.0, 1.2 * h, 2001, dtype=torch.float64)
    q = r / h
    k = kernel_constant(h, dim)
    inner = q <= 0.5
    w_ref = k * torch.where(inner, 6 * q**3 - 6 * q**2 + 1, 2 * (1 - q).clamp(min=0) ** 3)
    dw_ref = (k / h) * torch.where(inner, 18 * q**2 - 12 * q, -6 * (1 - q).clamp(min=0) ** 2)
    f_ref = (k / h**2) * torch.where(inner, 18 * q - 12, -6 * (1 - q).clamp(min=0) ** 2 / q)
    w, f = cubic_spline_and_grad_factor(r, h, dim)
    scale = k / h**2
    torch.testing.assert_close(w, w_ref, rtol=0, atol=1e-12 * k)
    torch.testing.assert_close(cubic_spline(r, h, dim), w_ref, rtol=0, atol=1e-12 * k)
    torch.testing.assert_close(cubic_spline_grad(r, h, dim), dw_ref, rtol=0, atol=1e-12 * k / h)
    torch.testing.assert_close(f, f_ref, rtol=0, atol=1e-12 * scale)
    torch.testing.assert_close(cubic_spline_grad_factor(r, h, dim), f, rtol=0, atol=0)
