"""Analytic wave fields named after the paper's DynTex scenes.

All waves are deep-water gravity waves: a component of wavenumber ``k`` has angular frequency
``omega = sqrt(g k)`` (phase speed ``sqrt(g / k)``, group speed half of it). Where marked, each
component carries its second-order Stokes harmonic ``k a^2 / 2 cos(2 theta)`` (sharper crests,
flatter troughs). Parameters: ``scene.amplitude`` (metres, amplitude of the dominant component),
``scene.wavelength`` (metres), ``scene.seed`` (directions and phases); 0 picks the defaults below.

========  ==========================================================  =========  ==========
kind      field                                                       amplitude  wavelength
========  ==========================================================  =========  ==========
gentle    3 long, low trains, directions within ~40 deg               10 mm      0.4 m
slight    8 short trains, directions spread +-60 deg, Stokes          2 mm       0.12 m
fountain  radial ripples (2 wavelengths) from a source near centre    4 mm       0.1 m
surge     one steep wave group (0.8 m) crossing the patch, Stokes     40 mm      0.8 m
========  ==========================================================  =========  ==========
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from torchfluid.config import Config
from torchfluid.imaging import Light
from torchfluid.scenes.base import AnalyticScene, register_scene

GRAVITY = 9.81


def deep_water_omega(k: float) -> float:
    """Angular frequency of a deep-water gravity wave of wavenumber ``k`` (rad/m): sqrt(g k)."""
    return math.sqrt(GRAVITY * k)


@dataclass(frozen=True)
class WaveTrains:
    """Sum of plane travelling waves ``a cos(kx x + ky y - omega t + phase)``.

    Each of the sequences has one entry per component; ``omega`` obeys ``omega^2 = g |k|``.
    """

    kx: tuple[float, ...]
    ky: tuple[float, ...]
    amplitude: tuple[float, ...]
    phase: tuple[float, ...]
    stokes: bool = False

    @classmethod
    def from_waves(
        cls,
        wavelengths,
        directions,
        amplitudes,
        phases,
        stokes: bool = False,
    ) -> WaveTrains:
        k = [2 * math.pi / float(lam) for lam in wavelengths]
        return cls(
            kx=tuple(ki * math.cos(d) for ki, d in zip(k, directions, strict=True)),
            ky=tuple(ki * math.sin(d) for ki, d in zip(k, directions, strict=True)),
            amplitude=tuple(float(a) for a in amplitudes),
            phase=tuple(float(p) for p in phases),
            stokes=stokes,
        )

    def __call__(self, x: torch.Tensor, y: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        # broadcast_tensors, not broadcast_shapes: the latter imports sympy (about 1 s)
        eta = torch.zeros_like(torch.broadcast_tensors(x, y, t)[0])
        for kx, ky, a, ph in zip(self.kx, self.ky, self.amplitude, self.phase, strict=True):
            k = math.hypot(kx, ky)
            theta = kx * x + ky * y - deep_water_omega(k) * t + ph
            eta = eta + a * torch.cos(theta)
            if self.stokes:
                eta = eta + 0.5 * k * a * a * torch.cos(2 * theta)
        return eta


@dataclass(frozen=True)
class RadialRipples:
    """Ripples travelling out from a source at ``(x0, y0)``.

    ``eta = sum_c a_c sin(k_c r - omega_c t + phase_c) * env(r)`` with
    ``env(r) = sqrt(r0 / (r + r0)) * (1 - exp(-(r/r0)^2))``: cylindrical
    spreading far out, smooth (zero slope) at the source.
    """

    x0: float
    y0: float
    r0: float
    wavenumber: tuple[float, ...]
    amplitude: tuple[float, ...]
    phase: tuple[float, ...]

    def __call__(self, x: torch.Tensor, y: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        r = torch.sqrt((x - self.x0) ** 2 + (y - self.y0) ** 2)
        envelope = torch.sqrt(self.r0 / (r + self.r0)) * (1.0 - torch.exp(-((r / self.r0) ** 2)))
        eta = torch.zeros_like(torch.broadcast_tensors(r, t)[0])
        for k, a, ph in zip(self.wavenumber, self.amplitude, self.phase, strict=True):
            eta = eta + a * torch.sin(k * r - deep_water_omega(k) * t + ph)
        return eta * envelope


@dataclass(frozen=True)
class WaveGroup:
    """A Gaussian wave group: carrier at the phase speed, envelope at the group speed.

    With ``s`` the distance along the direction of travel from the patch centre,
    ``eta = a env cos(k s - omega (t - t_mid)) + [Stokes] k a^2 / 2 env^2 cos(2 .)``,
    ``env = exp(-((s - c_g (t - t_mid)) / width)^2)``, ``c_g = omega / (2 k)``: the group is
    centred on the patch at ``t_mid``.
    """

    cx: float
    cy: float
    direction: float
    wavenumber: float
    amplitude: float
    width: float
    t_mid: float
    stokes: bool = True

    def __call__(self, x: torch.Tensor, y: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        k = self.wavenumber
        omega = deep_water_omega(k)
        s = (x - self.cx) * math.cos(self.direction) + (y - self.cy) * math.sin(self.direction)
        tau = t - self.t_mid
        env = torch.exp(-(((s - 0.5 * omega / k * tau) / self.width) ** 2))
        theta = k * s - omega * tau
        eta = self.amplitude * env * torch.cos(theta)
        if self.stokes:
            eta = eta + 0.5 * k * self.amplitude**2 * env**2 * torch.cos(2 * theta)
        return eta


def _scene_args(cfg: Config) -> dict:
    s = cfg.scene
    return dict(
        name=s.kind,
        extent=s.extent,
        resolution=s.resolution,
        frames=s.frames,
        fps=s.fps,
        light=Light.from_config(cfg.light),
        shading=s.shading,
        seed=s.seed,
        faults=s.faults,
    )


def _params(
    cfg: Config, amplitude: float, wavelength: float
) -> tuple[float, float, np.random.Generator]:
    s = cfg.scene
    return (
        s.amplitude or amplitude,
        s.wavelength or wavelength,
        np.random.default_rng(s.seed),
    )


@register_scene("gentle_waves")
def gentle_waves(cfg: Config) -> AnalyticScene:
    """A few long, low travelling waves (deep-water dispersion)."""
    a, lam, rng = _params(cfg, 0.010, 0.4)
    heading = rng.uniform(0, 2 * math.pi)
    spread = np.radians([0.0, rng.uniform(20, 35), -rng.uniform(20, 40)])
    field = WaveTrains.from_waves(
        wavelengths=lam * np.array([1.0, 0.7, 1.35]),
        directions=heading + spread,
        amplitudes=a * np.array([1.0, 0.5, 0.4]),
        phases=rng.uniform(0, 2 * math.pi, 3),
        stokes=True,
    )
    return AnalyticScene(field, **_scene_args(cfg))


@register_scene("slight_waves")
def slight_waves(cfg: Config) -> AnalyticScene:
    """Shorter, choppier waves: eight trains over a broad spread of directions."""
    a, lam, rng = _params(cfg, 0.002, 0.12)
    n = 8
    heading = rng.uniform(0, 2 * math.pi)
    wavelengths = lam * rng.uniform(0.6, 1.4, n)
    field = WaveTrains.from_waves(
        wavelengths=wavelengths,
        directions=heading + np.radians(rng.uniform(-60, 60, n)),
        amplitudes=a * (wavelengths / lam) * rng.uniform(0.5, 1.0, n),
        phases=rng.uniform(0, 2 * math.pi, n),
        stokes=True,
    )
    return AnalyticScene(field, **_scene_args(cfg))


@register_scene("fountain")
def fountain(cfg: Config) -> AnalyticScene:
    """Radial ripples from a source near the patch centre."""
    a, lam, rng = _params(cfg, 0.004, 0.1)
    e = cfg.scene.extent
    k = 2 * math.pi / lam
    field = RadialRipples(
        x0=e * (0.5 + rng.uniform(-0.05, 0.05)),
        y0=e * (0.5 + rng.uniform(-0.05, 0.05)),
        r0=0.5 * lam,
        wavenumber=(k, k / 0.6),
        amplitude=(a, 0.4 * a),
        phase=tuple(rng.uniform(0, 2 * math.pi, 2)),
    )
    return AnalyticScene(field, **_scene_args(cfg))


@register_scene("surge")
def surge(cfg: Config) -> AnalyticScene:
    """One large, steep wave group crossing the patch, centred on it mid-clip."""
    a, lam, rng = _params(cfg, 0.040, 0.8)
    e = cfg.scene.extent
    field = WaveGroup(
        cx=0.5 * e,
        cy=0.5 * e,
        direction=rng.uniform(0, 2 * math.pi),
        wavenumber=2 * math.pi / lam,
        amplitude=a,
        width=0.3 * lam,
        t_mid=0.5 * (cfg.scene.frames - 1) / cfg.scene.fps,
        stokes=True,
    )
    return AnalyticScene(field, **_scene_args(cfg))
