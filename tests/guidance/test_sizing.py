"""Auto sizing: the spacing resolves the finest wavelength, the depth follows the longest."""

import math

import pytest
import torch

from torchfluid.config import FluidConfig, SPHConfig, load_config
from torchfluid.errors import ConfigError
from torchfluid.guidance.fluid import FluidBlock, block_from_config, coarsest_spacing, make_solver
from torchfluid.guidance.sizing import choose_size, surface_speed, wavelength_range
from torchfluid.sph.state import lattice_block

PIXEL = 1 / 128


def waves(*wavelengths, n=128):
    x = (torch.arange(n, dtype=torch.float64) + 0.5) * PIXEL
    X, Y = torch.meshgrid(x, x, indexing="xy")
    z = sum(0.01 * torch.sin(2 * math.pi * (X + 0.3 * Y) / lam + k) for k, lam in
            enumerate(wavelengths))
    return z[None, None].float()


@pytest.mark.parametrize("wavelength", [0.1, 0.2, 0.4])
def test_single_wave_gives_its_wavelength(wavelength):
    r = wavelength_range(waves(wavelength), PIXEL)
    along = wavelength / math.hypot(1, 0.3)  # the wave runs obliquely: its true wavelength
    assert r.finest == pytest.approx(along, rel=0.12)
    assert r.longest == pytest.approx(along, rel=0.12)


def test_two_waves_bracket_the_spectrum():
    r = wavelength_range(waves(0.08, 0.5), PIXEL)
    assert r.finest < 0.15 and r.longest > 0.3


def test_spacing_and_depth_follow_the_wavelengths_within_bounds():
    cfg = FluidConfig(spacing="auto", depth="auto", points_per_wavelength=8)
    fine = choose_size(cfg, waves(0.1), PIXEL)
    coarse = choose_size(cfg, waves(0.4), PIXEL)
    assert coarse.spacing == pytest.approx(4 * fine.spacing, rel=0.15)
    assert coarse.depth == pytest.approx(4 * fine.depth, rel=0.15)
    assert fine.spacing == pytest.approx(fine.wavelengths.finest / 8)
    assert "finest wavelength" in fine.reason and "longest wavelength" in fine.reason
    bounded = FluidConfig(spacing="auto", depth="auto", spacing_bounds=[0.02, 0.03],
                          depth_bounds=[0.1, 0.12])
    c = choose_size(bounded, waves(0.1), PIXEL)
    assert (c.spacing, c.depth) == (0.02, 0.1)
    assert "clamped" in c.reason


def test_fixed_sizes_pass_through():
    c = choose_size(FluidConfig(spacing=0.03, depth=0.15), waves(0.1), PIXEL)
    assert (c.spacing, c.depth, c.reason) == (0.03, 0.15, "fixed sizes")


def test_flat_field_falls_back_to_the_patch():
    r = wavelength_range(torch.zeros(1, 1, 32, 32), PIXEL)
    assert r.finest == r.longest == pytest.approx(32 * PIXEL)


def travelling(wavelength, speed_mps, frames=4, fps=25.0, amplitude=0.01):
    """(T, 1, H, W) a wave of ``wavelength`` moving at phase speed ``speed_mps``."""
    x = (torch.arange(128, dtype=torch.float64) + 0.5) * PIXEL
    X, _ = torch.meshgrid(x, x, indexing="xy")
    k = 2 * math.pi / wavelength
    return torch.stack([
        amplitude * torch.sin(k * (X - speed_mps * t / fps))[None] for t in range(frames)
    ]).float()


def test_the_surface_speed_does_not_change_the_size():
    """Only the wavelengths size the fluid: the interior flow guidance closes the lag a fast
    surface would open (docs/BENCHMARKS.md, "Is auto sizing at the knee?")."""
    cfg = FluidConfig(spacing="auto", depth="auto")
    slow = choose_size(cfg, travelling(0.4, 0.05), PIXEL)
    fast = choose_size(cfg, travelling(0.4, 1.0), PIXEL)
    assert fast.spacing == pytest.approx(slow.spacing, rel=1e-3)
    assert slow.spacing == pytest.approx(slow.wavelengths.finest / cfg.points_per_wavelength)


def test_invalid_frames_do_not_size_the_fluid():
    """A black or saturated frame between good ones is no wave: it is left out of the spectrum."""
    cfg = FluidConfig(spacing="auto", depth="auto")
    z = travelling(0.1, 0.05, frames=5)
    broken = z.clone()
    broken[2] = 0.5 * torch.rand_like(broken[2])  # a garbage height field
    valid = torch.tensor([True, True, False, True, True])
    clean = choose_size(cfg, z, PIXEL)
    skipped = choose_size(cfg, broken, PIXEL, valid=valid)
    assert skipped.spacing == pytest.approx(clean.spacing, rel=0.02)
    assert choose_size(cfg, broken, PIXEL).spacing < 0.5 * clean.spacing


@pytest.mark.parametrize("asked, expected", [(0.048, 0.03), (0.03, 0.03), (0.029, 0.02)])
def test_a_walled_tank_rounds_towards_the_finer_tiling(asked, expected):
    """A 0.6 m tank 0.18 m deep tiles at 0.06, 0.03, 0.02 ... m: a request between two of them
    (what resolves the waves) takes the finer one, even when the coarser is nearer."""
    b = FluidBlock.fit(0.6, 0.6, asked, 0.18, 0.0, 2.0, False, keep_depth=True)
    assert b.spacing == pytest.approx(expected)
    assert b.depth == pytest.approx(0.18)


def test_a_small_open_water_patch_gets_a_spacing_its_searches_can_wrap():
    """A 0.25 m patch (32 px at 1/128 m) sized at the coarsest spacing bound: auto sizing takes
    the coarsest spacing whose h + skin fits three times across, and the solver builds; a spacing
    given that coarse is a ConfigError naming the largest accepted."""
    sph = SPHConfig()
    coarsest = coarsest_spacing(0.25, 0.25, sph)
    block = FluidBlock.fit(0.25, 0.25, 0.1, 0.2, 0.0, sph.smoothing_ratio, True,
                           max_spacing=coarsest)
    assert block.spacing <= coarsest < FluidBlock.fit(
        0.25, 0.25, 0.1, 0.2, 0.0, sph.smoothing_ratio, True).spacing
    make_solver(block, load_config(None), torch.device("cpu"))
    assert coarsest_spacing(0.25, 0.25, SPHConfig(periodic=False)) is None
    cfg = load_config(None, ["fluid.spacing=0.1", "fluid.depth=0.2"])
    with pytest.raises(ConfigError, match=f"use fluid.spacing <= {coarsest:.3g} m"):
        block_from_config(cfg, 0.25, 0.25)


@pytest.mark.parametrize("extent_x, extent_y", [(1.25, 0.75), (0.75, 1.25), (127 / 128, 93 / 128)])
def test_a_patch_that_is_not_square_is_tiled_whole_at_the_rest_density(extent_x, extent_y):
    """The spacing divides the shorter side only: the longer one still takes the target grid's
    round(extent / spacing) particles, evenly over the whole period (no gap at the seam), and
    each cell keeps the volume spacing^3, so the block holds the patch's water to its rest level
    (a 160 x 96 px video's fluid sank 2.5 mm with a column missing at the seam)."""
    b = FluidBlock.fit(extent_x, extent_y, 0.0343, 0.13, 0.0, 2.0, True)
    x = b.lattice(dtype=torch.float64)
    nx, ny, nz = b.counts()
    assert x.shape[0] == b.particle_count() == nx * ny * nz
    assert (nx, ny) == (round(extent_x / b.spacing), round(extent_y / b.spacing))
    for axis, extent, n in ((0, extent_x, nx), (1, extent_y, ny)):
        ticks = torch.unique(x[:, axis])
        assert len(ticks) == n
        assert float(ticks[0] + (extent - ticks[-1])) == pytest.approx(extent / n)  # the seam
    assert x.shape[0] * b.volume == pytest.approx(extent_x * extent_y * b.depth, rel=1e-12)
    assert float(x[:, 2].max()) == pytest.approx(-b.lattice_spacings()[2] / 2)


def test_a_square_patch_keeps_its_cubic_lattice():
    b = FluidBlock.fit(1.0, 1.0, 0.03, 0.2, 0.0, 2.0, True)
    assert b.lattice_spacings() == (b.spacing,) * 3 and b.depth == 7 * b.spacing
    assert torch.equal(b.lattice(), lattice_block((0.0, 0.0, b.floor), (1.0, 1.0, 1e-9), b.spacing))


def test_the_tank_of_a_patch_that_is_not_square_has_no_hole_by_its_far_wall():
    """The floor and the walls are sampled along the fluid's own columns: the spacing divides
    the 0.2 m side, not the 0.3375 m one (11.8 spacings, 12 stretched columns), where whole
    spacings stopped 1.8 spacings short of the far wall and the fluid above that hole in the
    floor sank through it (a walled 160 x 96 px video diverged: particles crossed a wall)."""
    block = FluidBlock.fit(27 / 80, 0.2, 0.0286, 0.1, 0.0, 2.0, False)
    solver = make_solver(block, load_config(None, ["sph.periodic=false"]), torch.device("cpu"))
    b = solver.boundary_positions.double()
    s = block.spacing
    floor = b[(b[:, 2] < block.floor) & (b[:, 2] > block.floor - s)]  # its first layer
    ticks = torch.unique(floor[:, 0])
    inside = ticks[(ticks > 0) & (ticks < block.extent_x)]
    columns = torch.unique(block.lattice(dtype=torch.float64)[:, 0])
    assert inside.shape == columns.shape and torch.allclose(inside, columns)
    assert float(torch.diff(ticks).max()) <= s * (1 + 1e-5)  # no gap, up to the wall layers
    # the rest fluid that sizes the wall particles (their volumes) fills the tank to the far
    # wall too: the inner layers of the two end walls weigh the same (it was 18 % more)
    m = solver.boundary_masses.double()
    across = (b[:, 1] > 0) & (b[:, 1] < block.extent_y) & (b[:, 2] > block.floor)
    near = across & (b[:, 0] < 0) & (b[:, 0] > -s)
    far = across & (b[:, 0] > block.extent_x) & (b[:, 0] < block.extent_x + s)
    assert float(m[far].mean()) == pytest.approx(float(m[near].mean()), rel=1e-5)


def test_surface_speed_is_a_linear_wave_s_a_omega_over_its_usable_frames():
    """A deep-water wave (2 cm, 0.4 m: w = sqrt(g k)) at 25 fps: the largest rate of its heights
    is a w, 1 % less over a difference of 1/25 s (``2 a fps sin(w / (2 fps))``). A frame marked
    unusable (a black frame's zeros) is not differenced, a few bad pixels (a glint's spike, NaN)
    do not count, and one frame or none usable in a row has no rate."""
    a, wavelength, fps = 0.02, 0.4, 25.0
    omega = math.sqrt(9.81 * 2 * math.pi / wavelength)
    differenced = 2 * a * fps * math.sin(omega / (2 * fps))
    assert differenced == pytest.approx(a * omega, rel=0.011)
    x = (torch.arange(64, dtype=torch.float64) + 0.5) / 64
    t = torch.arange(12, dtype=torch.float64)[:, None] / fps
    h = (a * torch.sin(2 * math.pi * x / wavelength - omega * t))[:, None, None, :].expand(
        12, 1, 32, 64).clone()
    assert surface_speed(h, fps) == pytest.approx(differenced, rel=2e-3)
    spiky = h.clone()
    spiky[3, 0, 5, 7], spiky[8, 0, 20, 30], spiky[9, 0, 1, 1] = 2.0, -1.0, math.nan
    assert surface_speed(spiky, fps) == pytest.approx(differenced, rel=2e-3)
    h[5] = 0.0
    usable = torch.ones(12, dtype=torch.bool)
    usable[5] = False
    assert surface_speed(h, fps) > 1.5 * a * omega
    assert surface_speed(h, fps, usable) == pytest.approx(differenced, rel=2e-3)
    assert surface_speed(h[:1], fps) is None
    assert surface_speed(h, fps, torch.zeros(12, dtype=torch.bool)) is None
