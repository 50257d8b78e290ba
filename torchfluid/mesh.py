"""Surface meshes of a particle fluid, by splashsurf (through pysplashsurf).

splashsurf (F. Loeschner et al., a surface reconstruction library made for SPH particle data)
interpolates the colour field ``c(p) = sum_j m_j / rho_j W(|p - x_j|)`` of the particles (the
densities ``rho_j`` by SPH summation, the cubic spline kernel ``W``) on a grid of cubes and
extracts its iso-surface ``c = iso`` by marching cubes: a closed triangle mesh of the fluid.

Its parameters come from the fluid's particle spacing ``s`` and kernel support radius ``h``
(:meth:`MeshSettings.for_fluid`):

* particle radius ``r = (3 / (4 pi))^(1/3) s``: splashsurf gives a particle the mass of a sphere
  of radius ``r`` of fluid at rest, so the particles stand for the volume ``s^3`` each, as the
  lattice they start from;
* smoothing length ``h / 2`` (splashsurf's kernel reaches twice its smoothing length): the
  solver's kernel;
* iso value ``mesh.iso_level``, by default ``auto``: the value that puts the mesh of a flat
  lattice at ``z_top + s / 2``, the top of the volume the particles stand for, where
  :mod:`torchfluid.surface` puts the surface too (found by bisection on a small periodic
  lattice, once per kernel and cube size: :func:`flat_iso_level`; 0.58 for ``h = 2 s``, near
  splashsurf's default 0.6);
* cube size ``mesh.cube_size * s`` (half a spacing).

splashsurf runs single-threaded here: its parallel reconstruction is not deterministic (on a
Quickstart frame 4 of 15 repeats gave the same mesh), and a resumed run must write what an
uninterrupted one does.

Open water (periodic sides): the particles within ``h`` of a side are copied across it, as the
solver sees them, and the mesh is cut at the sides of the patch (vertices outside moved onto
them): it tiles the patch and is open at its four sides only. Fluid without periodic sides (a
tank, a drop) gives a closed mesh.

>>> s = 0.05
>>> g = (torch.arange(6.0) + 0.5) * s
>>> block = torch.stack(torch.meshgrid(g, g, g[:3], indexing="ij"), -1).reshape(-1, 3)
>>> mesh = reconstruct_mesh(block, MeshSettings.for_fluid(s, 2 * s))
>>> mesh.closed, len(mesh.faces) > 100
(True, True)
"""

from __future__ import annotations

import functools
import math
import pickle
import subprocess
import sys
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from torchfluid import splashsurf
from torchfluid.splashsurf import splashsurf_mesh

#: The lattice :func:`flat_iso_level` calibrates on: cells per side and layers (in kernel radii,
#: at least) of a periodic block.
_CALIBRATION_CELLS = 4


@dataclass(frozen=True)
class MeshSettings:
    """splashsurf's parameters, absolute (metres).

    Attributes:
        particle_radius: radius of the sphere of fluid one particle stands for.
        smoothing_length: half the kernel's support radius.
        iso_level: the colour-field value of the surface.
        cube_size: edge of the marching-cubes grid's cubes.
    """

    particle_radius: float
    smoothing_length: float
    iso_level: float
    cube_size: float

    @classmethod
    def for_fluid(
        cls, spacing: float, h: float, iso_level: float | str = "auto", cube_size: float = 0.5
    ) -> MeshSettings:
        """The settings for a fluid of particle ``spacing`` and kernel support ``h`` (metres),
        ``cube_size`` in spacings; ``iso_level`` ``auto`` is :func:`flat_iso_level`'s.

        >>> settings = MeshSettings.for_fluid(0.05, 0.1)
        >>> round(settings.particle_radius ** 3 * 4 / 3 * math.pi / 0.05 ** 3, 6)  # volume s^3
        1.0
        """
        radius = (3.0 / (4.0 * math.pi)) ** (1.0 / 3.0) * spacing
        if iso_level == "auto":
            iso_level = flat_iso_level(h / spacing, cube_size)
        return cls(radius, 0.5 * h, float(iso_level), cube_size * spacing)


@dataclass(frozen=True)
class SurfaceMesh:
    """A triangle mesh.

    Attributes:
        vertices: (V, 3) float32 positions, metres.
        faces: (F, 3) int64 vertex indices, counter-clockwise seen from outside.
    """

    vertices: np.ndarray
    faces: np.ndarray

    @property
    def boundary_edges(self) -> int:
        """Edges used by one face only (0: the mesh is closed)."""
        edges = np.sort(self.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        _, counts = np.unique(edges, axis=0, return_counts=True)
        return int((counts == 1).sum())

    @property
    def closed(self) -> bool:
        """Whether the mesh is watertight: every edge is shared by two faces."""
        edges = np.sort(self.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        _, counts = np.unique(edges, axis=0, return_counts=True)
        return bool(len(self.faces)) and bool((counts == 2).all())


def _periodic_images(points: np.ndarray, extent: tuple[float, float], reach: float) -> np.ndarray:
    """``points`` with their copies across the sides of ``[0, ex] x [0, ey]`` within ``reach``."""
    out = [points]
    for axis, length in enumerate(extent):
        base = np.concatenate(out)
        shift = np.zeros(3)
        shift[axis] = length
        near_lo = base[base[:, axis] < reach] + shift
        near_hi = base[base[:, axis] > length - reach] - shift
        out = [base, near_lo, near_hi]
    return np.concatenate(out)


def reconstruct_mesh(
    positions: Tensor, settings: MeshSettings, periodic_extent: tuple[float, float] | None = None,
    process: MeshProcess | None = None,
) -> SurfaceMesh:
    """The surface mesh of the particles at ``positions`` (N, 3).

    Args:
        positions: particle centres, metres.
        settings: splashsurf's parameters (:meth:`MeshSettings.for_fluid`).
        periodic_extent: ``(ex, ey)`` of a patch periodic in x and y (open water): the particles
            are continued across its sides and the mesh is cut at them; None: not periodic.
        process: the :class:`MeshProcess` to mesh in; None: in this process.

    Returns:
        The mesh (no faces where there are no particles).
    """
    points = positions.detach().to("cpu", torch.float64).numpy()
    if len(points) == 0:
        return SurfaceMesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64))
    r = settings.particle_radius
    # reconstruction_pipeline takes the smoothing length and the cube size in particle radii
    arguments: dict[str, Any] = dict(
        particle_radius=r, smoothing_length=settings.smoothing_length / r,
        cube_size=settings.cube_size / r, iso_surface_threshold=settings.iso_level,
        multi_threading=False,
    )
    if periodic_extent is not None:
        ex, ey = periodic_extent
        points = _periodic_images(points, (ex, ey), 2.0 * settings.smoothing_length)
        z_lo, z_hi = points[:, 2].min() - 1.0, points[:, 2].max() + 1.0
        arguments.update(mesh_aabb_min=[0.0, 0.0, z_lo], mesh_aabb_max=[ex, ey, z_hi],
                         mesh_aabb_clamp_vertices=True)
    mesh = splashsurf_mesh if process is None else process.mesh
    return SurfaceMesh(*mesh(points, arguments))


class MeshProcess:
    """splashsurf in a child process (:mod:`torchfluid.splashsurf` run as a script), for meshes
    made on a thread beside other Python work: pysplashsurf holds the interpreter lock while it
    runs, the child holds its own. The meshes are those of the same call in this process, bit
    for bit.

    The child starts at the first mesh and runs in a session of its own (a Ctrl-C meant for the
    run does not stop it before the run's last frames are meshed); it ends at :meth:`close` or
    when this process dies (its input closes). A child that ended is started again at the next
    mesh. Use one from one thread at a time.

    >>> s = 0.05
    >>> g = (torch.arange(6.0) + 0.5) * s
    >>> block = torch.stack(torch.meshgrid(g, g, g[:3], indexing="ij"), -1).reshape(-1, 3)
    >>> settings = MeshSettings.for_fluid(s, 2 * s)
    >>> with MeshProcess() as process:
    ...     mesh = reconstruct_mesh(block, settings, process=process)
    >>> np.array_equal(mesh.faces, reconstruct_mesh(block, settings).faces)
    True
    """

    def __init__(self) -> None:
        self._child: subprocess.Popen | None = None

    def mesh(self, points: np.ndarray, arguments: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """:func:`~torchfluid.splashsurf.splashsurf_mesh` of ``points`` in the child."""
        if self._child is None:
            # -P: the script's folder (this package, whose logging.py is no stdlib) stays off
            # the child's sys.path
            self._child = subprocess.Popen(
                [sys.executable, "-P", splashsurf.__file__], stdin=subprocess.PIPE,
                stdout=subprocess.PIPE, start_new_session=True,
            )
        child = self._child
        assert child.stdin is not None and child.stdout is not None
        try:
            pickle.dump((points, arguments), child.stdin, protocol=pickle.HIGHEST_PROTOCOL)
            child.stdin.flush()
            reply = pickle.load(child.stdout)
        except (OSError, EOFError, pickle.UnpicklingError) as exc:
            self.close()
            raise RuntimeError(
                f"the mesh process ({splashsurf.__file__}) ended with exit code "
                f"{child.returncode} before answering"
            ) from exc
        if reply[0] == "error":
            raise RuntimeError(f"splashsurf failed: {reply[1]}")
        return reply[1], reply[2]

    def close(self, timeout: float = 30.0) -> None:
        """End the child: its input closes, and after ``timeout`` seconds it is killed (further
        calls start a new one)."""
        child, self._child = self._child, None
        if child is not None:
            assert child.stdin is not None and child.stdout is not None
            try:
                child.stdin.close()
            except BrokenPipeError:
                pass
            try:
                child.wait(timeout)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()
            child.stdout.close()

    def __enter__(self) -> MeshProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@functools.lru_cache(maxsize=16)
def flat_iso_level(support: float, cube_size: float, tolerance: float = 1e-3) -> float:
    """The iso value at which the mesh of a flat lattice lies at ``z_top + s / 2``.

    A periodic block of unit spacing (:data:`_CALIBRATION_CELLS` cells a side, its depth at least
    twice the kernel's reach) is meshed at iso values bisected in ``[0.05, 0.95]`` until its top
    is within ``tolerance`` spacings of the block's top.

    Args:
        support: kernel support radius, in spacings (``sph.smoothing_ratio``).
        cube_size: marching-cubes cube, in spacings.
        tolerance: how close the top must come, in spacings.

    >>> round(flat_iso_level(2.0, 0.5), 2)  # the default kernel; splashsurf's default is 0.6
    0.58
    """
    n = _CALIBRATION_CELLS
    layers = max(4, math.ceil(2.0 * support) + 2)
    g = torch.arange(n, dtype=torch.float64) + 0.5
    z = -(torch.arange(layers, dtype=torch.float64) + 0.5)  # the top layer at -1/2: top at 0
    block = torch.stack(torch.meshgrid(g, g, z, indexing="ij"), -1).reshape(-1, 3)
    lo, hi = 0.05, 0.95
    for _ in range(30):
        iso = 0.5 * (lo + hi)
        settings = MeshSettings((3.0 / (4.0 * math.pi)) ** (1.0 / 3.0), 0.5 * support, iso,
                                cube_size)
        mesh = reconstruct_mesh(block, settings, (float(n), float(n)))
        top = float(np.nanmean(top_surface(mesh, (0.5, 0.5), (1.0, 1.0), (n, n)).numpy()))
        if abs(top) < tolerance:
            break
        lo, hi = (iso, hi) if top > 0 else (lo, iso)  # a higher iso value lowers the surface
    return iso


def top_surface(
    mesh: SurfaceMesh, origin: tuple[float, float], step: tuple[float, float],
    shape: tuple[int, int],
) -> Tensor:
    """The height of the mesh's topmost surface over the points of a regular grid.

    Each grid point ``(x0 + i dx, y0 + j dy)`` takes the highest ``z`` at which a vertical line
    through it meets a face of the mesh (linear inside the face).

    Args:
        mesh: the mesh.
        origin: ``(x0, y0)`` of point ``(0, 0)``, metres.
        step: ``(dx, dy)``, metres.
        shape: ``(ny, nx)`` points.

    Returns:
        (ny * nx,) float64 heights, x fastest; NaN where no face lies above a point.

    >>> tent = SurfaceMesh(np.array([[0, 0, 0], [2, 0, 0], [0, 2, 2]], np.float32),
    ...                    np.array([[0, 1, 2]]))
    >>> top_surface(tent, (0.5, 0.5), (1.0, 1.0), (2, 2)).tolist()  # z = y on the face
    [0.5, 0.5, 1.5, nan]
    """
    ny, nx = shape
    out = np.full(ny * nx, -np.inf)
    tri = mesh.vertices.astype(np.float64)[mesh.faces]  # (F, 3, 3)
    (x0, y0), (dx, dy) = origin, step
    u = (tri[..., 0] - x0) / dx  # grid coordinates of the corners
    v = (tri[..., 1] - y0) / dy
    i_lo = np.clip(np.ceil(u.min(1)), 0, nx).astype(np.int64)
    i_hi = np.clip(np.floor(u.max(1)), -1, nx - 1).astype(np.int64)
    j_lo = np.clip(np.ceil(v.min(1)), 0, ny).astype(np.int64)
    j_hi = np.clip(np.floor(v.max(1)), -1, ny - 1).astype(np.int64)
    keep = (i_hi >= i_lo) & (j_hi >= j_lo)
    # barycentric coordinates in the grid's units; faces seen edge-on (no area) are left out
    e1u, e1v = u[:, 1] - u[:, 0], v[:, 1] - v[:, 0]
    e2u, e2v = u[:, 2] - u[:, 0], v[:, 2] - v[:, 0]
    det = e1u * e2v - e2u * e1v
    keep &= np.abs(det) > 1e-12
    tri, u, v, i_lo, i_hi, j_lo, j_hi = (a[keep] for a in (tri, u, v, i_lo, i_hi, j_lo, j_hi))
    e1u, e1v, e2u, e2v, det = (a[keep] for a in (e1u, e1v, e2u, e2v, det))
    if len(tri):
        span_i, span_j = int((i_hi - i_lo).max()) + 1, int((j_hi - j_lo).max()) + 1
        for a in range(span_i):
            for b in range(span_j):
                i, j = i_lo + a, j_lo + b
                use = (i <= i_hi) & (j <= j_hi)
                pu, pv = i - u[:, 0], j - v[:, 0]
                l1 = (pu * e2v - e2u * pv) / det
                l2 = (e1u * pv - pu * e1v) / det
                use &= (l1 >= -1e-9) & (l2 >= -1e-9) & (l1 + l2 <= 1 + 1e-9)
                z = tri[:, 0, 2] + l1 * (tri[:, 1, 2] - tri[:, 0, 2]) + l2 * (
                    tri[:, 2, 2] - tri[:, 0, 2]
                )
                np.maximum.at(out, (j * nx + i)[use], z[use])
    out[np.isneginf(out)] = np.nan
    return torch.from_numpy(out)
