"""Auto sizing: the spacing resolves the finest wavelength, the depth follows the longest."""

import math

import pytest
import torch

from torchfluid.config import FluidConfig
from torchfluid.guidance.sizing import (
    MAX_LAG_REFINEMENT,
    TRACKING_SPEED,
    choose_size,
    surface_speed,
    wavelength_range,
)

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


def test_surface_speed_is_the_rms_rate_of_change():
    c = 0.2  # phase speed, m/s: dz/dt = -A k c cos(...), RMS A k c / sqrt(2)
    z = travelling(0.4, c, frames=2)
    expected = 0.01 * (2 * math.pi / 0.4) * c / math.sqrt(2)
    # A frame difference of a sine is itself a sine, shrunk by sinc(k c / fps / 2).
    shrink = math.sin(math.pi * c / 25.0 / 0.4) / (math.pi * c / 25.0 / 0.4)
    assert surface_speed(z, 25.0) == pytest.approx(expected * shrink, rel=0.02)
    assert surface_speed(z[:1], 25.0) == 0.0


def test_lag_cap_makes_a_fast_surface_finer():
    cfg = FluidConfig(spacing="auto", depth="auto")
    slow = choose_size(cfg, travelling(0.4, 0.05), PIXEL, fps=25.0)
    fast = choose_size(cfg, travelling(0.4, 1.0), PIXEL, fps=25.0)
    assert slow.spacing == pytest.approx(slow.wavelengths.finest / cfg.points_per_wavelength)
    cap = cfg.lag_pixels * PIXEL * TRACKING_SPEED / fast.surface_speed
    assert fast.spacing == pytest.approx(cap) and fast.spacing < slow.spacing
    assert "lag cap" in fast.reason
    off = choose_size(FluidConfig(spacing="auto", depth="auto", lag_pixels=0),
                      travelling(0.4, 1.0), PIXEL, fps=25.0)
    assert off.spacing == pytest.approx(slow.spacing, rel=1e-3)


def test_lag_cap_refines_at_most_by_its_bound():
    """A noisy field looks fast: the cap stops at MAX_LAG_REFINEMENT x finer."""
    cfg = FluidConfig(spacing="auto", depth="auto")
    frantic = choose_size(cfg, travelling(0.4, 5.0), PIXEL, fps=25.0)  # half a wave a frame
    rule = frantic.wavelengths.finest / cfg.points_per_wavelength
    assert frantic.spacing == pytest.approx(rule / MAX_LAG_REFINEMENT)


def test_invalid_frames_do_not_size_the_fluid():
    """A black or saturated frame between good ones is a jump, not a fast surface."""
    cfg = FluidConfig(spacing="auto", depth="auto")
    z = travelling(0.4, 0.05, frames=5)
    broken = z.clone()
    broken[2] = 0.5  # a garbage height field, 50 cm up
    valid = torch.tensor([True, True, False, True, True])
    clean = choose_size(cfg, z, PIXEL, fps=25.0)
    skipped = choose_size(cfg, broken, PIXEL, fps=25.0, valid=valid)
    assert skipped.spacing == pytest.approx(clean.spacing, rel=0.02)
    assert skipped.surface_speed == pytest.approx(clean.surface_speed, rel=0.02)
    assert choose_size(cfg, broken, PIXEL, fps=25.0).surface_speed > 10 * clean.surface_speed
