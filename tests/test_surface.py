"""The fluid surface measurement against a brute-force evaluation of its definition."""

from __future__ import annotations

import pytest
import torch

from torchfluid.sph.kernels import cubic_spline
from torchfluid.sph.neighbors import Box
from torchfluid.surface import SURFACE_LEVEL, surface_height


def brute_force_surface(positions, volumes, xy, h, z_range, dz, box=None, level=SURFACE_LEVEL):
    """The definition evaluated at every (sample, particle) pair: the topmost sample whose
    coverage reaches ``level``, interpolated linearly to the next sample."""
    z_lo, z_hi = z_range
    zs = torch.arange(z_lo, z_hi + 0.5 * dz, dz, dtype=positions.dtype)
    probes = torch.cat(
        [xy.repeat_interleave(len(zs), 0), zs.repeat(len(xy))[:, None]], dim=1
    )
    d = probes[:, None, :] - positions[None, :, :]
    if box is not None:
        for axis in range(3):
            if box.periodic[axis]:
                length = box.hi[axis] - box.lo[axis]
                d[..., axis] -= length * torch.round(d[..., axis] / length)
    coverage = (volumes * cubic_spline(d.norm(dim=-1), h, 3)).sum(1).view(len(xy), len(zs))
    heights = []
    for row in coverage:
        inside = torch.nonzero(row >= level)
        if len(inside) == 0:
            heights.append(z_lo)
            continue
        top = int(inside[-1])
        after = float(row[top + 1]) if top + 1 < len(zs) else 0.0
        frac = min(max((float(row[top]) - level) / max(float(row[top]) - after, 1e-12), 0.0), 1.0)
        heights.append(float(zs[top]) + frac * dz)
    return torch.tensor(heights, dtype=positions.dtype)


@pytest.mark.parametrize("periodic", [True, False])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_surface_matches_the_brute_force_definition(periodic, dtype):
    """A wavy block with a splash particle above it, columns at the periodic seam and one
    beyond the fluid, a window whose top is not a whole number of steps above its floor: the
    column-wise search gives the definition's heights."""
    s, h = 0.02, 0.04
    g = torch.Generator().manual_seed(3)
    axis = (torch.arange(10, dtype=torch.float64) + 0.5) * s
    x, y, z = torch.meshgrid(axis, axis, axis - 0.2, indexing="ij")
    block = torch.stack([x, y, z], -1).reshape(-1, 3)
    block[:, 2] += 0.01 * torch.sin(2 * torch.pi * block[:, 0] / 0.2)
    block += 0.003 * torch.randn(block.shape, generator=g, dtype=torch.float64)
    splash = torch.tensor([[0.1, 0.1, 0.03]], dtype=torch.float64)
    positions = torch.cat([block, splash])
    volumes = torch.full((len(positions),), s**3, dtype=torch.float64)
    if periodic:
        box = Box.make((0.0, 0.0, -0.3), (0.2, 0.2, 0.1), (True, True, False))
        xy = torch.rand(40, 2, generator=g, dtype=torch.float64) * 0.2
        xy[:4] = torch.tensor([[0.001, 0.1], [0.199, 0.1], [0.1, 0.001], [0.0, 0.199]])
    else:
        box = None
        xy = torch.rand(40, 2, generator=g, dtype=torch.float64) * 0.3  # some beyond the block
    xy[-1] = torch.tensor([0.1, 0.1])  # under the splash
    args = (positions.to(dtype), volumes.to(dtype), xy.to(dtype), h, (-0.15, 0.0777), s / 4)
    expected = brute_force_surface(*args, box=box)
    measured = surface_height(*args, box=box)
    assert measured.dtype == dtype
    tolerance = 1e-12 if dtype == torch.float64 else 1e-6
    assert torch.allclose(measured, expected, rtol=0, atol=tolerance)
    assert measured.std() > 0.002  # the test sees the waves, not a flat block
    if not periodic:
        assert (measured == -0.15).any()  # a column beyond the fluid reads the window's floor


def test_surface_rejects_what_it_cannot_measure():
    positions = torch.tensor([[0.1, 0.1, -0.05]])
    volumes = torch.full((1,), 1e-5)
    xy = torch.tensor([[0.1, 0.1]])
    wraps_z = Box.make((0.0, 0.0, -0.3), (0.2, 0.2, 0.1), True)
    with pytest.raises(ValueError, match="must not wrap z"):
        surface_height(positions, volumes, xy, 0.04, (-0.15, 0.08), 0.005, box=wraps_z)
    with pytest.raises(ValueError, match="NaN or inf"):
        surface_height(positions * torch.nan, volumes, xy, 0.04, (-0.15, 0.08), 0.005)
