"""SPlisHSPlasH's WCSPH on ``bench peers``'s scene, through ``pysplishsplash`` (in the peers' venv).

``python splishsplash_sph.py SCENE_JSON``: writes a SPlisHSPlasH scene file for the scene
(:func:`scene_file`: 3D, particle radius = spacing / 2, so SPlisHSPlasH's support radius of four
radii is the scene's two spacings; WCSPH with the scene's Tait stiffness and exponent 7; Akinci
2012 boundary particles sampled on the tank's walls; standard viscosity of the scene's kinematic
value; the scene's time step, fixed) and steps it with the simulator's own loop. SPlisHSPlasH's
axes are x, y up, z; the scene's z is its y. Speaks :mod:`worker`'s protocol.
"""

from __future__ import annotations

import json
import math
import os
import sys
import tempfile

#: SPlisHSPlasH's ids: the WCSPH method, Akinci 2012 boundary particles, no CFL step control,
#: the standard viscosity.
WCSPH, AKINCI2012, CFL_NONE, STANDARD_VISCOSITY = 0, 0, 0, 1


def scene_file(scene: dict, box_mesh: str) -> dict:
    """The SPlisHSPlasH scene (its JSON format) of ``scene``; ``box_mesh`` is the unit cube's
    mesh file (SPlisHSPlasH's own ``UnitBox.obj``), which, inverted, makes the tank.

    SPlisHSPlasH's boundary particles lie on the walls, torchfluid's half a spacing and more
    outside them; so here the tank is one spacing larger along each axis and the fluid starts
    one spacing in, which puts the fluid's nearest boundary particles one spacing away in both
    codes. (Its block sampler, mode 0, puts ``round(L / d) - 1`` particles along a side of
    length L, the first a spacing in from the corner: a block one spacing larger than the
    fluid gives the scene's count.)

    Example:
        >>> s = {"shape": [2, 3, 4], "spacing": 0.01, "support_radius": 0.02,
        ...      "tank_hi": [0.06, 0.03, 0.08], "dt": 1e-4, "sound_speed": 10.0,
        ...      "rest_density": 1000.0, "gravity": 9.81, "kinematic_viscosity": 1e-4}
        >>> f = scene_file(s, "UnitBox.obj")
        >>> f["Configuration"]["particleRadius"], f["FluidBlocks"][0]["end"]
        (0.005, [0.03, 0.05, 0.04])
        >>> [round(v, 9) for v in f["RigidBodies"][0]["scale"]]
        [0.07, 0.09, 0.04]
    """
    d = scene["spacing"]
    nx, ny, nz = scene["shape"]
    tx, ty, tz = (v + d for v in scene["tank_hi"])
    gamma = 7.0
    return {
        "Configuration": {
            "particleRadius": d / 2,
            "simulationMethod": WCSPH,
            "gravitation": [0.0, -scene["gravity"], 0.0],
            "timeStepSize": scene["dt"],
            "cflMethod": CFL_NONE,
            "boundaryHandlingMethod": AKINCI2012,
            "WCSPH": {
                "stiffness": scene["rest_density"] * scene["sound_speed"] ** 2 / gamma,
                "exponent": gamma,
            },
        },
        "Materials": [{
            "id": "Fluid",
            "density0": scene["rest_density"],
            "viscosityMethod": STANDARD_VISCOSITY,
            "viscosity": scene["kinematic_viscosity"],
        }],
        "RigidBodies": [{
            "geometryFile": box_mesh,
            "translation": [tx / 2, tz / 2, ty / 2],
            "scale": [tx, tz, ty],
            "isDynamic": False,
            "isWall": True,
            "mapInvert": True,
            "mapThickness": 0.0,
            "mapResolution": [20, 20, 20],
        }],
        "FluidBlocks": [{
            "denseMode": 0,
            "start": [0.0, 0.0, 0.0],
            "end": [round((n + 1) * d, 9) for n in (nx, nz, ny)],
        }],
    }


def main(scene: dict) -> None:
    import pysplishsplash as sph
    from worker import serve

    box_mesh = os.path.join(os.path.dirname(sys.executable), "data", "models", "UnitBox.obj")
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "scene.json")
        with open(path, "w") as f:
            json.dump(scene_file(scene, box_mesh), f)
        base = sph.Exec.SimulatorBase()
        base.init(useGui=False, sceneFile=path, outputDir=tmp, initialPause=False,
                  useCache=False)
        base.initSimulation()
        # runSimulation() finishes the set-up (boundary volumes, neighbourhood search) before
        # its loop, which stops once the time passes stopAt: one step; then this loop steps.
        base.setValueFloat(base.STOP_AT, 1e-12)
        base.runSimulation()
        base.setValueFloat(base.STOP_AT, -1.0)
        sim = sph.Simulation.getCurrent()

        def step(n: int) -> None:
            for _ in range(n):
                base.timeStepNoGUI()

        fluid = sim.getFluidModel(0)

        def max_speed() -> float:
            return max(math.hypot(*fluid.getVelocity(i))
                       for i in range(fluid.numActiveParticles()))

        step(max(0, scene["warmup_steps"] - 1))
        boundary = sum(sim.getBoundaryModel(i).numberOfParticles()
                       for i in range(sim.numberOfBoundaryModels()))
        serve(step, max_speed, {"particles": fluid.numActiveParticles(),
                     "boundary_particles": boundary,
                     "threads": int(os.environ.get("OMP_NUM_THREADS", os.cpu_count() or 1))})


if __name__ == "__main__":
    main(json.loads(sys.argv[1]))
