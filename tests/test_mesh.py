"""Surface meshes (splashsurf): closed where the fluid is, placed where the surface measure puts
the surface, written as PLY files that trimesh reads back, and scored against a known surface."""

import math

import numpy as np
import pytest
import torch
import trimesh

from torchfluid.config import load_config
from torchfluid.guidance.fluid import FluidBlock
from torchfluid.io.ply import write_mesh_ply
from torchfluid.mesh import (
    MeshProcess,
    MeshSettings,
    SurfaceMesh,
    flat_iso_level,
    reconstruct_mesh,
    top_surface,
)
from torchfluid.metrics import rmse
from torchfluid.pipeline import Reconstructor

S = 0.05  # particle spacing, m


def lattice(nx: int, ny: int, layers: int, spacing: float = S) -> torch.Tensor:
    """A block of ``nx * ny * layers`` particles, its top layer half a spacing below z = 0."""
    gx = (torch.arange(nx, dtype=torch.float64) + 0.5) * spacing
    gy = (torch.arange(ny, dtype=torch.float64) + 0.5) * spacing
    gz = -(torch.arange(layers, dtype=torch.float64) + 0.5) * spacing
    return torch.stack(torch.meshgrid(gx, gy, gz, indexing="ij"), -1).reshape(-1, 3)


def test_a_closed_block_gives_a_closed_mesh_that_trimesh_reads(tmp_path):
    block = lattice(8, 6, 4)
    mesh = reconstruct_mesh(block, MeshSettings.for_fluid(S, 2 * S))
    assert mesh.closed and mesh.boundary_edges == 0
    path = write_mesh_ply(tmp_path / "block.ply", mesh.vertices, mesh.faces)
    read = trimesh.load(path, process=False)
    assert isinstance(read, trimesh.Trimesh)
    assert read.vertices.shape == mesh.vertices.shape and read.faces.shape == mesh.faces.shape
    np.testing.assert_array_equal(read.faces, mesh.faces)
    assert read.is_watertight and read.is_winding_consistent
    # outward faces: the volume is positive and about that of the block the particles stand for
    # (its edges and corners rounded by the kernel)
    assert 0.85 < read.volume / (8 * 6 * 4 * S**3) < 1.1


def test_the_mesh_is_the_same_every_time():
    """A resumed run writes the meshes an uninterrupted one does: bit for bit."""
    gen = torch.Generator().manual_seed(0)
    fluid = lattice(12, 12, 4) + 0.1 * S * torch.rand(576, 3, generator=gen, dtype=torch.float64)
    settings = MeshSettings.for_fluid(S, 2 * S)
    first = reconstruct_mesh(fluid, settings, (12 * S, 12 * S))
    for _ in range(3):
        again = reconstruct_mesh(fluid, settings, (12 * S, 12 * S))
        assert np.array_equal(again.vertices, first.vertices)
        assert np.array_equal(again.faces, first.faces)


def test_a_mesh_process_makes_the_same_meshes_and_reports_what_failed():
    """The run's child process (torchfluid/splashsurf.py) meshes bit for bit as this one,
    hands an error back as one line, and goes on meshing after it."""
    gen = torch.Generator().manual_seed(1)
    fluid = lattice(10, 10, 4) + 0.1 * S * torch.rand(400, 3, generator=gen, dtype=torch.float64)
    settings = MeshSettings.for_fluid(S, 2 * S)
    here = reconstruct_mesh(fluid, settings, (10 * S, 10 * S))
    with MeshProcess() as process:
        there = reconstruct_mesh(fluid, settings, (10 * S, 10 * S), process)
        assert np.array_equal(there.vertices, here.vertices)
        assert np.array_equal(there.faces, here.faces)
        with pytest.raises(RuntimeError, match="splashsurf failed: TypeError"):
            process.mesh(fluid.numpy(), {"no_such_argument": 1.0})
        closed = reconstruct_mesh(lattice(4, 4, 3), settings, process=process)
        assert closed.closed


def test_two_blocks_give_two_closed_pieces():
    apart = torch.cat([lattice(4, 4, 3), lattice(4, 4, 3) + torch.tensor([1.0, 0.0, 0.0])])
    mesh = reconstruct_mesh(apart, MeshSettings.for_fluid(S, 2 * S))
    pieces = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).split(only_watertight=True)
    assert mesh.closed and len(pieces) == 2


@pytest.mark.parametrize("support", [1.5, 2.0, pytest.param(3.0, marks=pytest.mark.slow)])
def test_auto_iso_level_puts_a_flat_lattice_at_its_top(support):
    """The mesh top of a periodic lattice is within 2 % of a spacing of z_top + s/2 = 0, as the
    surface measure (torchfluid.surface) puts it, for any kernel radius."""
    n = 10
    settings = MeshSettings.for_fluid(S, support * S)
    assert settings.iso_level == flat_iso_level(support, 0.5)
    mesh = reconstruct_mesh(lattice(n, n, 6), settings, (n * S, n * S))
    top = top_surface(mesh, (0.5 * S, 0.5 * S), (S, S), (n, n))
    assert not top.isnan().any()
    assert float(top.abs().max()) < 0.02 * S


def test_open_water_mesh_is_cut_at_the_patch_sides_only():
    n = 8
    mesh = reconstruct_mesh(lattice(n, n, 4), MeshSettings.for_fluid(S, 2 * S), (n * S, n * S))
    assert not mesh.closed
    assert mesh.vertices[:, :2].min() >= 0.0 and mesh.vertices[:, :2].max() <= n * S + 1e-6
    edges = np.sort(mesh.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    rim = mesh.vertices[unique[counts == 1].reshape(-1)]
    on_side = (np.abs(rim[:, :2]) < 1e-6) | (np.abs(rim[:, :2] - n * S) < 1e-6)
    assert on_side.any(axis=1).all()  # every open edge lies on a side of the patch


def test_top_surface_of_a_known_mesh():
    # two faces over the unit square: z = x + 2 y
    square = SurfaceMesh(
        np.array([[0, 0, 0], [1, 0, 1], [1, 1, 3], [0, 1, 2]], np.float32),
        np.array([[0, 1, 2], [0, 2, 3]]),
    )
    z = top_surface(square, (0.25, 0.25), (0.5, 0.5), (2, 3)).view(2, 3).numpy()
    expected = [[0.75, 1.25, math.nan], [1.75, 2.25, math.nan]]  # x = 1.25: outside the square
    np.testing.assert_allclose(z, expected, rtol=0, atol=1e-6)


def test_mesh_surface_is_scored_against_the_truth():
    """A fluid whose top follows a known wave: the mesh's top at the target columns matches the
    wave (the truth) to a small part of its amplitude, and is an amplitude / sqrt(2) off a flat
    "truth"."""
    cfg = load_config(None, ["fluid.spacing=0.05", "fluid.depth=0.3", "scene.resolution=20"])
    block = FluidBlock.fit(1.0, 1.0, S, 0.3, 0.0, 2.0, True)
    rec = Reconstructor(cfg, (20, 20), 0.05, 25.0, torch.device("cpu"), block=block)
    amplitude = 0.2 * S
    x = block.lattice(dtype=torch.float64)

    def wave(xy: torch.Tensor) -> torch.Tensor:  # one wavelength across the periodic patch
        return amplitude * torch.sin(2 * math.pi * xy[:, 0]) * torch.cos(2 * math.pi * xy[:, 1])

    x[:, 2] += wave(x[:, :2])  # every column lifted: the surface is z_top + s/2 + wave = wave
    state = rec.solver.initial_state(x.float())
    top = rec.mesh_surface(rec.surface_mesh(state)) - block.rest_level
    truth = wave(rec.columns.double())
    assert not top.isnan().any()
    assert float(rmse(top, truth)) < 0.1 * amplitude
    flat = float(rmse(top, torch.zeros_like(truth)))
    assert abs(flat - amplitude / 2) < 0.1 * amplitude  # rms of sin * cos: 1/2
