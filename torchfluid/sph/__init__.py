"""SPH engine: kernels, cell-list neighbor search, particle state, WCSPH and DFSPH with boundaries.

The public names are re-exported here::

    from torchfluid.sph import WCSPHSolver, FluidState, lattice_block, neighbor_pairs, Box
"""

from torchfluid.sph._compile import compile_available, compile_cache_dir, compile_cache_warm
from torchfluid.sph.boundary import boundary_volumes, box_boundary_particles
from torchfluid.sph.dfsph import DFSPHSolver
from torchfluid.sph.kernels import (
    cubic_spline,
    cubic_spline_and_grad_factor,
    cubic_spline_grad,
    cubic_spline_grad_factor,
    cubic_spline_grad_vector,
    kernel_constant,
)
from torchfluid.sph.neighbors import (
    Box,
    NeighborList,
    NeighborListOverflow,
    brute_force_pairs,
    build_neighbor_list,
    minimum_image,
    neighbor_pairs,
    update_neighbor_list,
    wrap_positions,
)
from torchfluid.sph.solver import (
    ExternalAcceleration,
    StepCache,
    StepStats,
    WCSPHSolver,
    tait_pressure,
)
from torchfluid.sph.solvers import SOLVERS, make_solver
from torchfluid.sph.state import FluidState, lattice_block, lattice_counts

__all__ = [
    "Box",
    "DFSPHSolver",
    "ExternalAcceleration",
    "FluidState",
    "NeighborList",
    "NeighborListOverflow",
    "SOLVERS",
    "StepCache",
    "StepStats",
    "WCSPHSolver",
    "boundary_volumes",
    "box_boundary_particles",
    "brute_force_pairs",
    "build_neighbor_list",
    "compile_available",
    "compile_cache_dir",
    "compile_cache_warm",
    "cubic_spline",
    "cubic_spline_and_grad_factor",
    "cubic_spline_grad",
    "cubic_spline_grad_factor",
    "cubic_spline_grad_vector",
    "kernel_constant",
    "lattice_block",
    "lattice_counts",
    "make_solver",
    "minimum_image",
    "neighbor_pairs",
    "tait_pressure",
    "update_neighbor_list",
    "wrap_positions",
]
