"""The SPH solvers by name (``sph.solver``), and the one constructor every caller uses.

Example:
    >>> from torchfluid.config import SPHConfig
    >>> solver = make_solver((0.0, 0.0), (0.2, 0.2), 0.02, SPHConfig(periodic=False))
    >>> type(solver).__name__, sorted(SOLVERS)
    ('WCSPHSolver', ['dfsph', 'wcsph'])
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from torchfluid.config import SPHConfig
from torchfluid.sph.dfsph import DFSPHSolver
from torchfluid.sph.solver import WCSPHSolver

#: ``sph.solver`` -> solver class (each takes WCSPHSolver's arguments and has its step API).
SOLVERS: dict[str, type[WCSPHSolver]] = {"wcsph": WCSPHSolver, "dfsph": DFSPHSolver}


def make_solver(
    lo: Sequence[float], hi: Sequence[float], spacing: float, config: SPHConfig, **kwargs: Any
) -> WCSPHSolver:
    """The solver ``config.solver`` names, built with WCSPHSolver's arguments."""
    try:
        cls = SOLVERS[config.solver]
    except KeyError:
        raise ValueError(
            f"unknown sph.solver {config.solver!r}; choose one of: {', '.join(SOLVERS)}"
        ) from None
    return cls(lo, hi, spacing, config, **kwargs)
