"""Eq. 7 across particle sets: material-point matching against analytic displacement fields."""

import math

import pytest
import torch

from torchfluid.metrics import depth_rmse, material_depth_rmse
from torchfluid.sph.state import lattice_block

BOX = ((0.0, 0.0, -0.18), (0.6, 0.6, 0.0))


def lattice(spacing):
    return lattice_block(*BOX, spacing, dtype=torch.float64)


def displaced(x0, amplitude):
    """x0 moved up by ``amplitude * sin(2 pi x / 0.6) * (depth fraction)``: a smooth slosh."""
    depth = (x0[:, 2] - BOX[0][2]) / 0.18
    dz = amplitude * torch.sin(2 * math.pi * x0[:, 0] / 0.6) * depth
    return x0 + torch.stack([torch.zeros_like(dz), torch.zeros_like(dz), dz], dim=1)


def test_same_set_at_rest_and_a_uniform_rise():
    x0 = lattice(0.05)
    assert float(material_depth_rmse(x0, x0, x0, x0, h=0.1)) == 0.0
    risen = x0 + torch.tensor([0.0, 0.0, 0.004], dtype=x0.dtype)
    assert float(material_depth_rmse(x0, x0, risen, x0, h=0.1)) == pytest.approx(0.004)


def test_another_resolution_following_the_same_motion_matches():
    truth0, recon0 = lattice(0.03), lattice(0.05)
    truth, recon = displaced(truth0, 0.02), displaced(recon0, 0.02)
    err = float(material_depth_rmse(truth, truth0, recon, recon0, h=0.1))
    static = float(depth_rmse(truth, truth0))  # the truth against itself at rest
    assert err < 0.05 * static


def test_another_resolution_with_a_different_amplitude_measures_the_difference():
    truth0, recon0 = lattice(0.03), lattice(0.05)
    truth, recon = displaced(truth0, 0.02), displaced(recon0, 0.01)
    err = float(material_depth_rmse(truth, truth0, recon, recon0, h=0.1))
    # The reconstruction carries half the displacement: Eq. 7 is the RMS of the other half,
    # which index matching on the truth's own set gives exactly.
    expected = float(depth_rmse(truth, displaced(truth0, 0.01)))
    assert err == pytest.approx(expected, rel=0.05)


def test_a_truth_particle_far_from_the_reconstruction_is_an_error():
    x0 = lattice(0.05)
    far = torch.tensor([[5.0, 5.0, 5.0]], dtype=x0.dtype)
    with pytest.raises(ValueError, match="no reconstructed particle within h"):
        material_depth_rmse(far, far, x0, x0, h=0.1)
    with pytest.raises(ValueError, match="must be"):
        material_depth_rmse(x0[:, :2], x0[:, :2], x0, x0, h=0.1)
