"""``sph_tank``: an SPH-simulated ground truth (the paper's Fig. 2 and Table 1).

A box of fluid the size of the patch (``scene.extent`` square, ``scene.tank.depth`` deep,
particles at ``scene.tank.spacing``; each 0 takes ``fluid.*``) settles in a walled tank; from
frame 0 it is shaken sideways (``scene.tank.shake_accel`` along x for ``scene.tank.shake_time``
seconds) and then sloshes freely. Its surface over every pixel
(:meth:`~torchfluid.guidance.fluid.FluidBlock.surface`, the measurement every reconstruction's
surface gets too) is the ground truth height field, rendered to video
by the Lambertian camera like any scene; the particle states of every frame are kept for Eq. 7.

A reconstruction with the tank's particle set (same spacing and depth) starts from the same
settled particles (:attr:`SphTankScene.initial_positions`), matched by index as in the paper. One
at another spacing (``fluid.spacing: auto``, a spacing sweep) starts from its own settled
lattice, and Eq. 7 matches by material point (:func:`torchfluid.metrics.material_depth_rmse`).

The simulation runs once, on first use, on the CPU in float32.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch
from torch import Tensor

from torchfluid.config import Config
from torchfluid.errors import ConfigError
from torchfluid.grid import pixel_grid, sample_grid
from torchfluid.guidance.fluid import block_from_config, make_solver, settle_with_cache
from torchfluid.imaging import Light
from torchfluid.scenes.base import Scene, register_scene
from torchfluid.sph.solver import StepCache
from torchfluid.sph.state import FluidState

#: The Verlet skin (fraction of h) of the tank's own simulation.
TRUTH_SKIN = 0.2


class SphTankScene(Scene):
    """A shaken, sloshing SPH tank seen from above (see the module doc)."""

    def __init__(self, cfg: Config) -> None:
        s = cfg.scene
        if cfg.sph.periodic:
            raise ConfigError("scene.kind sph_tank is a walled tank: set sph.periodic: false")
        spacing = s.tank.spacing or cfg.fluid.spacing
        depth = s.tank.depth or cfg.fluid.depth
        if spacing == "auto" or depth == "auto":
            raise ConfigError(
                "scene.kind sph_tank needs the tank's particle spacing and water depth in metres: "
                "set scene.tank.spacing and scene.tank.depth (or fluid.spacing and fluid.depth)"
            )
        super().__init__(
            name="sph_tank", extent=s.extent, resolution=s.resolution, frames=s.frames,
            fps=s.fps, light=Light.from_config(cfg.light), shading=s.shading,
            seed=s.seed, faults=s.faults,
        )
        alpha = cfg.sph.viscosity if s.tank.viscosity < 0 else s.tank.viscosity
        sound = s.tank.sound_speed or cfg.sph.sound_speed
        # The tank's own fluid: particle set, depth, viscosity and speed of sound (each defaults
        # to the model's settings; with neither sph.sound_speed nor sph.v_max its c is a free
        # fluid's, from the fall speed: 10 sqrt(2 g H), stiffer than a guided model's
        # 10 sqrt(g H), so the truth is the nearer to incompressible water). Its Verlet skin is
        # fixed: a skin changes only the order of the sums, but this tank is chaotic, and the
        # ground truth should not move with the model's list settings.
        self.cfg = replace(
            cfg, sph=replace(cfg.sph, periodic=False, viscosity=alpha, sound_speed=sound,
                             skin=TRUTH_SKIN),
            fluid=replace(cfg.fluid, spacing=float(spacing), depth=float(depth)),
        )
        self.block = block_from_config(self.cfg, s.extent, s.extent)
        self._positions: Tensor | None = None  # (T, N, 3)
        self._heights: Tensor | None = None  # (T, 1, H, W)
        self._initial: Tensor | None = None
        self._still = 0.0  # z of the settled fluid's mean surface, which the heights start from

    # ------------------------------------------------------------------ simulation

    def _shake(self, state: FluidState, densities: Tensor) -> Tensor:
        """The sideways push: ``shake_accel`` along x until ``shake_time``."""
        tank = self.cfg.scene.tank
        a = torch.zeros_like(state.velocities)
        if state.time < tank.shake_time:
            a[:, 0] = tank.shake_accel
        return a

    def _simulate(self) -> None:
        if self._positions is not None:
            return
        cfg, b = self.cfg, self.block
        solver = make_solver(b, cfg, torch.device("cpu"))
        settled, cache = settle_with_cache(solver, solver.initial_state(b.lattice()), cfg.guidance)
        self._initial = settled.positions.clone()
        # At rest, exactly the state a reconstruction starts from (positions only); the run
        # carries on with the settling's neighbor list.
        self._record(solver, solver.initial_state(self._initial), self._shake, cache=cache)

    def _record(
        self, solver, state: FluidState, push, *, cache: StepCache | None = None
    ) -> None:
        """Simulate ``self.frames`` frames from ``state`` under the external acceleration
        ``push`` (or None), keeping each frame's particles and its surface over the pixels. The
        frames are one run: each frame's steps start from the cache the last one handed on (the
        first from ``cache``)."""
        b = self.block
        X, Y = pixel_grid(*self.shape, self.pixel_size, dtype=torch.float32)
        pixels = torch.stack([X.reshape(-1), Y.reshape(-1)], dim=1)
        positions, heights = [], []
        # heights above the settled fluid's mean level, as a reconstruction reckons its own
        still = b.surface(state.positions, pixels).mean()
        self._still = float(still)
        for k in range(self.frames):
            if k > 0:
                state, cache, _ = solver.advance(
                    state, 1.0 / self.fps, external_acceleration=push, cache=cache
                )
            positions.append(state.positions.clone())
            z = b.surface(state.positions, pixels)
            heights.append((z - still).view(1, *self.shape))
        self._positions = torch.stack(positions)
        self._heights = torch.stack(heights)

    def twin_depth_rmse(self, perturbation: float, seed: int = 0) -> list[float]:
        """Eq. 7 per frame between the ground truth and its own rerun from the initial set
        jittered by ``perturbation`` metres (Gaussian, per coordinate).

        Index-matched particle trajectories of SPH are chaotic: this is the floor under which no
        reconstruction can be expected to match the ground truth, however good its video.
        """
        self._simulate()
        solver = make_solver(self.block, self.cfg, torch.device("cpu"))
        noise = torch.randn(self._initial.shape, generator=torch.Generator().manual_seed(seed))
        state = solver.initial_state(self._initial + perturbation * noise)
        errors, cache = [], None
        for k in range(self.frames):
            if k > 0:
                state, cache, _ = solver.advance(
                    state, 1.0 / self.fps, external_acceleration=self._shake, cache=cache
                )
            dz = state.positions[:, 2] - self._positions[k, :, 2]
            errors.append(float(dz.pow(2).mean().sqrt()))
        return errors

    # ------------------------------------------------------------------ Scene

    @property
    def initial_positions(self) -> Tensor:
        """(N, 3) the settled particle set the ground truth starts from (and a reconstruction
        with the same particle set)."""
        self._simulate()
        return self._initial

    def particle_positions(self, frame: int) -> Tensor:
        """(N, 3) ground-truth particle positions at video frame ``frame``."""
        self._simulate()
        return self._positions[frame]

    def heights(self, start=0, stop=None, device=None, dtype=torch.float32) -> Tensor:
        self._simulate()
        stop = self.frames if stop is None else min(stop, self.frames)
        return self._heights[start:stop].to(device=device, dtype=dtype)

    def height_at(self, x: Tensor, y: Tensor, t: float | Tensor) -> Tensor:
        """Surface height at (x, y) at the frame nearest to time ``t`` (bilinear in space)."""
        self._simulate()
        frame = int(round(float(t) * self.fps))
        frame = min(max(frame, 0), self.frames - 1)
        field = self._heights[frame : frame + 1].to(x.device)
        return sample_grid(field, x.reshape(-1), y.reshape(-1), self.pixel_size)[0].view(x.shape)

    def ground_truth_extras(self) -> dict[str, np.ndarray]:
        self._simulate()
        return {
            "particles": self._positions.numpy(),
            "initial_positions": self._initial.numpy(),
            "spacing": np.float64(self.block.spacing),
            "rest_level": np.float64(self.block.rest_level),
            "still_level": np.float64(self._still),
        }


@register_scene("sph_tank")
def build_sph_tank(cfg: Config) -> SphTankScene:
    return SphTankScene(cfg)
