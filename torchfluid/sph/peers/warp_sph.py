"""NVIDIA Warp's SPH example on the CPU, run on ``bench peers``'s scene (in the peers' venv).

``python warp_sph.py SCENE_JSON``: Warp's own example (``warp.examples.core.example_sph``,
Mueller et al. 2003: poly6 density, spiky pressure, viscosity Laplacian, a hash grid rebuilt
every step, clamped walls, no boundary particles) with the example's kernels and step, and the
scene's numbers in place of its demo's: the fluid block at the scene's lattice, support radius,
mass, gravity, time step, stiffness and viscosity. Warp's axes are x, y up, z; the scene's z is
Warp's y. Speaks :mod:`worker`'s protocol.
"""

from __future__ import annotations

import json
import math
import sys


def main(scene: dict) -> None:
    import numpy as np
    import warp as wp
    from warp.examples.core import example_sph
    from worker import serve

    wp.config.quiet = True
    wp.init()
    device = "cpu"
    nx, ny, nz = scene["shape"]
    d = scene["spacing"]
    # the scene's lattice (x, y, z up) as Warp's (x, y up, z)
    grid = np.stack(np.meshgrid(*[(np.arange(n) + 0.5) * d for n in (nx, nz, ny)],
                                indexing="ij"), -1).reshape(-1, 3)

    with wp.ScopedDevice(device):
        ex = example_sph.Example(stage_path=None)
        h = scene["support_radius"]
        ex.smoothing_length = h
        tank = scene["tank_hi"]
        ex.width, ex.height, ex.length = tank[0], tank[2], tank[1]
        ex.base_density = scene["rest_density"]
        # the example's pressure p = k (rho - rho_0) pushes along +grad p (its demo runs far
        # below its rest density, where every p < 0): k = -c^2 is the scene's stiffness
        ex.isotropic_exp = -scene["sound_speed"] ** 2
        ex.particle_mass = scene["rest_density"] * d**3
        ex.dt = scene["dt"]
        ex.dynamic_visc = scene["rest_density"] * scene["kinematic_viscosity"]
        ex.gravity = -scene["gravity"]
        ex.n = grid.shape[0]
        # the example's normalisations, for the new mass and support radius
        ex.density_normalization = 315.0 * ex.particle_mass / (64.0 * np.pi * h**9)
        ex.pressure_normalization = -45.0 * ex.particle_mass / (np.pi * h**6)
        ex.viscous_normalization = 45.0 * ex.dynamic_visc * ex.particle_mass / (np.pi * h**6)
        ex.x = wp.array(grid.astype(np.float32), dtype=wp.vec3)
        ex.v = wp.zeros(ex.n, dtype=wp.vec3)
        ex.rho = wp.zeros(ex.n, dtype=float)
        ex.a = wp.zeros(ex.n, dtype=wp.vec3)
        cells = [max(1, math.ceil(v / h)) for v in (ex.width, ex.height, ex.length)]
        ex.grid = wp.HashGrid(*cells)

        def step(n: int) -> None:
            ex.sim_step_to_frame_ratio = n  # example.step() takes this many steps
            ex.step()
            wp.synchronize()

        if scene["warmup_steps"]:
            step(scene["warmup_steps"])
        def max_speed() -> float:
            return float(np.linalg.norm(ex.v.numpy(), axis=1).max())

        serve(step, max_speed, {"particles": ex.n, "boundary_particles": 0, "threads": 1,
                     "version": wp.config.version})


if __name__ == "__main__":
    main(json.loads(sys.argv[1]))
