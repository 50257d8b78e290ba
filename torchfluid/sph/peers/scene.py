"""The scene every code of ``bench peers`` runs: torchfluid's 3D dam break, described in numbers.

:func:`peer_scene` reads the scene off :func:`torchfluid.sph.bench.dam_break_solver` (the one
``bench sph`` and ``bench threads`` time), so the peers get the same particle count, spacing,
support radius, tank and time step; the peer scripts read it as JSON.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from torchfluid.sph.bench import SPACING, dam_break_solver

#: Monaghan's alpha is a kinematic viscosity of about ``alpha h' c / (2 (d + 2))`` in d = 3
#: dimensions (Monaghan 2005, Eq. 4.14 with the cubic spline); the peers, whose viscosities are
#: physical, get that value.
MONAGHAN_TO_KINEMATIC = 1.0 / 10.0


@dataclass(frozen=True)
class PeerScene:
    """A 3D dam break in SI units, z up (each peer script maps it onto its own axes).

    Attributes:
        shape: fluid particles along x, y, z.
        particles: their product.
        spacing: particle spacing, m.
        support_radius: kernel support radius (torchfluid's h), m.
        block_hi: far corner of the fluid block, which starts at the origin, m.
        tank_hi: far corner of the tank, which starts at the origin, m.
        dt: the time step, s: torchfluid's first adaptive step of the scene (acoustic CFL 0.4),
            which the peers take fixed.
        sound_speed: m/s (torchfluid: 10 sqrt(2 g H)).
        rest_density: kg/m^3.
        gravity: m/s^2, along -z.
        kinematic_viscosity: m^2/s, the equivalent of torchfluid's artificial viscosity.
        warmup_steps: steps every code takes before it is timed (the column is collapsing).
    """

    shape: tuple[int, int, int]
    particles: int
    spacing: float
    support_radius: float
    block_hi: tuple[float, float, float]
    tank_hi: tuple[float, float, float]
    dt: float
    sound_speed: float
    rest_density: float
    gravity: float
    kinematic_viscosity: float
    warmup_steps: int

    def as_dict(self) -> dict:
        return asdict(self)


def peer_scene(shape: tuple[int, int, int], warmup_steps: int) -> PeerScene:
    """The dam break of ``shape`` fluid particles as :func:`dam_break_solver` builds it.

    Example:
        >>> s = peer_scene((4, 3, 2), warmup_steps=0)
        >>> s.particles, s.support_radius, s.tank_hi
        (24, 0.02, (0.12, 0.03, 0.04))
    """
    solver, state = dam_break_solver(shape, torch.device("cpu"), compile=False)
    cfg = solver.config
    dt = min(cfg.dt_max, solver.stable_dt(0.0, cfg.gravity))
    return PeerScene(
        shape=tuple(shape),
        particles=state.n,
        spacing=SPACING,
        support_radius=solver.h,
        block_hi=tuple(round(n * SPACING, 9) for n in shape),
        tank_hi=tuple(round(v, 9) for v in solver.hi),
        dt=dt,
        sound_speed=solver.sound_speed,
        rest_density=cfg.rest_density,
        gravity=cfg.gravity,
        kinematic_viscosity=MONAGHAN_TO_KINEMATIC * cfg.viscosity * solver.smoothing_length
        * solver.sound_speed,
        warmup_steps=warmup_steps,
    )

