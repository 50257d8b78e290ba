"""The light of the scene, shared by the renderer and shape from shading.

Conventions (used everywhere in torchfluid):

* The camera is orthographic and looks straight down on the water; ``z`` is height, up towards
  the camera. Image column ``j`` runs along ``x``, image row ``i`` along ``y`` (see
  :mod:`torchfluid.scenes.grid`).
* The light is a direction at infinity given by tilt ``tau`` (azimuth in the image plane, measured
  from ``+x`` towards ``+y``) and slant ``sigma`` (angle from the view axis ``+z``). The unit vector
  towards the light is ``l = (cos tau sin sigma, sin tau sin sigma, cos sigma)``.
* Tsai and Shah (1994) work with depth ``Z = -z`` (away from the camera) in pixel units, with
  ``p = dZ/dx``, ``q = dZ/dy``, and the Lambertian reflectance map

      R(p, q) = (1 + p Ps + q Qs) / (sqrt(1 + p^2 + q^2) sqrt(1 + Ps^2 + Qs^2)),
      Ps = cos tau tan sigma,   Qs = sin tau tan sigma,

  which equals ``n . l`` for the upward normal ``n = (-dz/dx, -dz/dy, 1) / |.|`` of the height
  field ``z``. The renderer in :mod:`torchfluid.render.lambert` computes exactly this ``R``.

The paper's light, tilt 45 deg and slant 0.81 deg, gives ``Ps = Qs = 0.0100``: the value the
original Tsai-Shah code substitutes for an overhead light (``Ps = Qs = 0``, where its update
never moves away from ``Z = 0``). :meth:`Light.gradient_space` applies the same fallback.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: Ps = Qs used by the original Tsai-Shah code when the light is exactly overhead.
OVERHEAD_FALLBACK = 0.01
#: Below this sin(slant) (about 2.9 deg) the light counts as overhead: the image's linear term in
#: the slopes, which the Lambertian stages invert, is then smaller than its quadratic term for
#: slopes above 0.1 (docs/BENCHMARKS.md, "Failure cases").
NEAR_OVERHEAD_SIN = 0.05


@dataclass(frozen=True)
class Light:
    """A directional light given by tilt and slant in degrees.

    Args:
        tilt_deg: azimuth tau in the image plane, from +x towards +y, degrees.
        slant_deg: angle sigma between the light and the view axis, degrees, in [0, 90).

    >>> Light(45.0, 0.81).gradient_space()
    (0.0099..., 0.0099...)
    """

    tilt_deg: float = 45.0
    slant_deg: float = 0.81

    def __post_init__(self) -> None:
        if not 0.0 <= self.slant_deg < 90.0:
            raise ValueError(f"slant_deg must be in [0, 90), got {self.slant_deg}")

    @classmethod
    def from_config(cls, cfg) -> Light:
        """From a :class:`~torchfluid.config.LightConfig`."""
        return cls(float(cfg.tilt_deg), float(cfg.slant_deg))

    @property
    def tilt(self) -> float:
        """Tilt tau in radians."""
        return math.radians(self.tilt_deg)

    @property
    def slant(self) -> float:
        """Slant sigma in radians."""
        return math.radians(self.slant_deg)

    def direction(self) -> tuple[float, float, float]:
        """Unit vector towards the light, ``(lx, ly, lz)`` in (x, y, z-up)."""
        s = math.sin(self.slant)
        return (math.cos(self.tilt) * s, math.sin(self.tilt) * s, math.cos(self.slant))

    def gradient_space(self, overhead_fallback: bool = True) -> tuple[float, float]:
        """Tsai-Shah's ``(Ps, Qs) = (cos tau tan sigma, sin tau tan sigma)``.

        Args:
            overhead_fallback: for an exactly overhead light (slant 0) return
                ``(0.01, 0.01)`` as the original code does; otherwise ``(0, 0)``.
        """
        if self.slant_deg == 0.0 and overhead_fallback:
            return (OVERHEAD_FALLBACK, OVERHEAD_FALLBACK)
        t = math.tan(self.slant)
        return (math.cos(self.tilt) * t, math.sin(self.tilt) * t)
