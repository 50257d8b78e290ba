"""Experiment configuration: nested dataclasses, YAML with ``extends:``, ``--set`` overrides.

Every field carries its default and a one-line doc (``param(default, doc, ...)``) and, where it
has one, its accepted range. The defaults are the recommended settings (``load_config(None)`` is
the Quickstart's experiment on the default scene); ``configs/paper.yaml`` holds the paper's own.
Loading a YAML file merges it over the dataclass defaults; an unknown key is an error naming the
key and the valid keys at that level; a value of the wrong type or out of range is an error
naming the field, the value and what is accepted. A loaded config is frozen (change it with
``dataclasses.replace`` or ``--set``); list values are tuples.

>>> cfg = load_config(None, overrides=["sph.cfl=0.3"])
>>> cfg.sph.cfl
0.3
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from torchfluid.errors import ConfigError, UnknownConfigKey

AUTO = "auto"
#: What an RGB colour accepts: three values in [0, 1].
_RGB: dict[str, Any] = {"length": 3, "ge": 0.0, "le": 1.0}


def param(
    default: Any,
    doc: str,
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    length: int | None = None,
    nonempty: bool = False,
    odd: bool = False,
    ordered: bool = False,
    choices: tuple[str, ...] | None = None,
) -> Any:
    """A dataclass field with a doc string and what it accepts, checked on load.

    Args:
        default: the default value.
        doc: one line on what the value is.
        ge, gt, le, lt: a numeric range (for a list: of each item).
        length: the number of items of a list value.
        nonempty: a list value must hold at least one item.
        odd: an integer must be odd.
        ordered: a list's items must rise (``[min, max]``).
        choices: the values a string (or each item of a list of strings) may take.
    """
    meta = {
        "doc": doc, "ge": ge, "gt": gt, "le": le, "lt": lt, "length": length,
        "nonempty": nonempty, "odd": odd, "ordered": ordered, "choices": choices,
    }
    return field(default=default, metadata=meta)


def section(cls: type, doc: str) -> Any:
    """A nested config section (a dataclass field built with its own defaults)."""
    return field(default_factory=cls, metadata={"doc": doc})


# --------------------------------------------------------------------------- sections


@dataclass(frozen=True)
class LightConfig:
    """The light that illuminates the scene; shape from shading assumes the same light. Either
    angle may be ``auto``: estimated from the input's first frames
    (torchfluid.heightfield.light_estimate; ``light: auto`` sets both)."""

    tilt_deg: float | Literal["auto"] = param(
        45.0, "Tilt tau: azimuth of the light in the image plane, degrees, or auto."
    )
    slant_deg: float | Literal["auto"] = param(
        45.0,
        "Slant sigma: angle between the light and the view axis, degrees (the paper: 0.81, "
        "configs/paper.yaml; an oblique light gives SFS a linear signal to invert), or auto "
        "(needs the camera's albedo: video.camera.albedo, unless the estimator is learned).",
        ge=0.0, lt=90.0,
    )
    estimator: Literal["classical", "learned"] = param(
        "classical",
        "What estimates the auto angles: classical (the frames' spectrum, the heights' skewness "
        "and, for the slant, the mean brightness with the albedo given) or learned (the learned "
        "stage's network, heightfield.checkpoint: no camera needed).",
    )


@dataclass(frozen=True)
class ShadingConfig:
    """How the synthetic camera sees the height field (Lambertian, after the SFS model)."""

    albedo: float = param(0.8, "Surface albedo: brightness of a surface facing the light.", gt=0.0)
    ambient: float = param(0.1, "Ambient term added to every pixel.", ge=0.0)
    specular: float = param(0.0, "Weight of a Blinn-Phong specular highlight (0 = none).", ge=0.0)
    shininess: float = param(50.0, "Blinn-Phong exponent of the specular highlight.", gt=0.0)
    noise_std: float = param(0.0, "Std of additive Gaussian sensor noise (image units).", ge=0.0)
    quantize: bool = param(True, "Quantize the image to 8 bits, as a video file would.")


@dataclass(frozen=True)
class FaultConfig:
    """Broken frames injected into a synthetic video, to test how the pipeline degrades."""

    black_frames: tuple[int, ...] = param(
        (), "Frames rendered all black (lens cap, dropout).", ge=0
    )
    saturated_frames: tuple[int, ...] = param(
        (), "Frames rendered all white (over-exposure).", ge=0
    )
    dropped_frames: tuple[int, ...] = param(
        (), "Frames replaced by the previous one (a dropped frame).", ge=0
    )


@dataclass(frozen=True)
class TankConfig:
    """The SPH ground-truth tank (scene kind ``sph_tank``): a settled box of fluid the size of the
    patch, shaken sideways for a while and then left to slosh freely."""

    shake_accel: float = param(3.0, "Lateral (x) acceleration of the shake, m/s^2.", ge=0.0)
    shake_time: float = param(0.25, "Duration of the shake from frame 0, s.", ge=0.0)
    spacing: float = param(
        0.0,
        "Particle spacing of the ground-truth tank, m (0: fluid.spacing). A reconstruction at "
        "the same spacing starts from its particles (Eq. 7 by index); at another, from its own.",
        ge=0.0,
    )
    depth: float = param(0.0, "Water depth of the tank, m (0: fluid.depth).", ge=0.0)
    viscosity: float = param(
        -1.0,
        "Monaghan alpha of the ground-truth tank's fluid (-1: sph.viscosity, the model's own).",
        ge=-1.0,
    )
    sound_speed: float = param(
        0.0,
        "Speed of sound of the ground-truth tank's fluid, m/s (0: sph.sound_speed, else "
        "10 sph.v_max, else a free fluid's 10 sqrt(2 g depth), the fall speed's).",
        ge=0.0,
    )


@dataclass(frozen=True)
class SceneConfig:
    """A synthetic scene with ground truth (used when no --video is given)."""

    kind: str = param(
        "gentle_waves",
        "Scene: gentle_waves | slight_waves | fountain | surge (analytic) | sph_tank (simulated).",
    )
    extent: float = param(1.0, "Side of the square water patch seen by the camera, metres.", gt=0.0)
    resolution: int = param(128, "Pixels per side of the rendered video.", ge=8, le=4096)
    frames: int = param(25, "Number of video frames.", ge=1)
    fps: float = param(25.0, "Video frame rate, frames per second.", gt=0.0)
    amplitude: float = param(
        0.0, "Wave amplitude in metres; 0 picks the scene's own default.", ge=0.0
    )
    wavelength: float = param(
        0.0, "Dominant wavelength in metres; 0 picks the scene's own default.", ge=0.0
    )
    seed: int = param(0, "Seed of the scene's random phases and directions, and of its noise.",
                      ge=0, le=2**32 - 1)
    write_frames: bool = param(
        True, "synth also writes lossless PNG frames (frames/); video.mp4 is lossy mp4v."
    )
    shading: ShadingConfig = section(ShadingConfig, "Camera and surface model of the video.")
    tank: TankConfig = section(TankConfig, "The sph_tank scene's excitation.")
    faults: FaultConfig = section(FaultConfig, "Broken frames injected into the video.")


@dataclass(frozen=True)
class CameraConfig:
    """The camera of a video input: how the water's reflectance ``R = n . l`` became the stored
    pixel values, ``I = encode(exposure (albedo R + ambient))`` (torchfluid.imaging). What is
    not known can be estimated from the frames (``auto``); metrics.json reports what was used."""

    gamma: float | Literal["linear", "srgb"] = param(
        "linear",
        "Tone curve of the stored frames: linear | srgb | the exponent g of a power law "
        "(I_lin = I^g).",
        gt=0.0,
    )
    exposure: float = param(1.0, "Multiplier of the linear brightness.", gt=0.0)
    albedo: float | Literal["auto"] = param(
        "auto",
        "Brightness of a surface facing the light, linear units; auto: each frame's own, from its "
        "mean brightness (a level surface reflects cos(slant)); the frames' mean slope (a "
        "plane) can then not be seen.",
        gt=0.0,
    )
    ambient: float = param(
        0.0, "Brightness added to every pixel (sky light), linear units.", ge=0.0
    )


@dataclass(frozen=True)
class VideoConfig:
    """How to read a video file or image folder (``--video PATH`` sets ``path``)."""

    path: str | None = param(None, "Video file (mp4/avi) or folder of images; None = synthetic.")
    resize: tuple[int, ...] | None = param(
        None, "Resize frames to [height, width] pixels.", length=2, ge=1
    )
    crop: tuple[int, ...] | None = param(
        None, "Crop [top, left, height, width] before resizing.", length=4, ge=0
    )
    start: int = param(0, "First frame to read.", ge=0)
    stop: int | None = param(None, "Frame to stop before (None = to the end).", ge=0)
    step: int = param(1, "Read every step-th frame.", ge=1)
    pixel_size: float = param(
        0.0078125, "Size of one (resized) pixel on the water surface, metres.", gt=0.0
    )
    fps: float | None = param(
        None, "Frame rate; None = read it from the file (images: 25).", gt=0.0
    )
    chunk_size: int = param(
        16,
        "Frames read and processed at once (memory bound); the first chunk also sizes the fluid "
        "(fluid.spacing/depth: auto) and its speed of sound (the surface's speed, from two "
        "frames on).",
        ge=1,
    )
    truth: str | None = param(
        None,
        "Ground truth of the video: an .npz with 'heights' (T, 1, H, W) in metres relative to "
        "the mean water level, one per frame of the file (video.start/stop/step pick from it "
        "too), at the frame size handed out; the run is then scored as a synthetic scene is.",
    )
    camera: CameraConfig = section(CameraConfig, "The video's camera (its tone curve, albedo...).")


@dataclass(frozen=True)
class HeightFieldConfig:
    """The stage that turns frames into height fields."""

    stage: str = param(
        "pentland",
        "Registered stage: pentland | tsai_shah (the paper's) | lambert_fit | learned "
        "(heightfield.STAGES).",
    )
    iterations: int = param(5, "Jacobi iterations of the Tsai-Shah update per frame.", ge=1)
    wn: float = param(1e-8, "Tsai-Shah process-noise term Wn of the Kalman-like gain.", gt=0.0)
    height_scale: float = param(
        1.0, "Multiplier from the stage's height units (pixel units) to pixel_size metres.", gt=0.0
    )
    brightness: str = param(
        "auto",
        "Image -> reflectance: shading ((I - ambient) / albedo, with the camera known: "
        "scene.shading for a scene, video.camera for a video) | mean (the albedo read from each "
        "frame's mean) | raw (I) | auto (shading for a scene and for a video whose "
        "video.camera.albedo is given, mean for a video otherwise).",
    )
    regularization: float | Literal["auto"] = param(
        "auto",
        "Pentland (and the starts of lambert_fit and learned's plane): Tikhonov weight relative "
        "to the light's largest transfer, per pixel^2: auto (0.002 up to 128 px, scaled with the "
        "frame's longer side^-2 beyond: waves 1.1 frame lengths long halved at any larger "
        "size) or a number.",
        gt=0.0,
    )
    fit_iterations: int = param(200, "lambert_fit: L-BFGS iterations per frame.", ge=1)
    fit_smoothness: float = param(1e-3, "lambert_fit: weight of the slope penalty.", ge=0.0)
    fit_start: str = param(
        "pentland",
        "lambert_fit starts from: pentland (the linear inverse) | learned (the learned stage's "
        "heights, heightfield.checkpoint).",
    )
    checkpoint: str | None = param(
        None,
        "Checkpoint file of the 'learned' stage; None = the network shipped in the package "
        "(torchfluid/heightfield/weights/sfs_unet.pt).",
    )
    light_input: str = param(
        "given",
        "The learned stage's light: given (the light section) | estimate (its own estimate from "
        "the frames, for a video whose light is unknown).",
    )


@dataclass(frozen=True)
class TwoScaleConfig:
    """Gaussian split of the height field into low (guides SPH) and high (surface detail)."""

    kernel_size: int = param(9, "Gaussian kernel size in pixels (odd).", ge=3, odd=True)
    sigma: float = param(2.0, "Gaussian standard deviation in pixels.", gt=0.0)


@dataclass(frozen=True)
class FluidConfig:
    """The SPH fluid block under the video patch."""

    spacing: float | Literal["auto"] = param(
        "auto",
        "Particle spacing in metres, or 'auto': the finest wavelength of the first frames' "
        "low-frequency field over points_per_wavelength (torchfluid.guidance.sizing).",
        gt=0.0,
    )
    depth: float | Literal["auto"] = param(
        "auto",
        "Fluid depth below the rest level in metres, or 'auto': half the longest wavelength "
        "(deep-water motion has decayed below).",
        gt=0.0,
    )
    rest_level: float = param(0.0, "Height of the still surface (z), metres.")
    points_per_wavelength: float = param(
        6.5, "spacing: auto puts this many particles on the finest wavelength.", ge=2.0
    )
    spacing_bounds: tuple[float, ...] = param(
        (0.005, 0.1), "[min, max] of spacing: auto, metres.", length=2, gt=0.0, ordered=True
    )
    depth_bounds: tuple[float, ...] = param(
        (0.04, 1.0), "[min, max] of depth: auto, metres.", length=2, gt=0.0, ordered=True
    )


@dataclass(frozen=True)
class SPHConfig:
    """The SPH solver (WCSPH, Becker & Teschner 2007, or DFSPH, Bender & Koschier 2017)."""

    solver: Literal["wcsph", "dfsph"] = param(
        "wcsph",
        "SPH method: wcsph (weakly compressible, Tait equation of state) | dfsph (divergence-free"
        " SPH, Bender & Koschier 2017: pressure solvers, steps bounded by the flow speed).",
    )
    rest_density: float = param(1000.0, "Rest density rho_0, kg/m^3.", gt=0.0)
    smoothing_ratio: float = param(
        2.0,
        "Kernel support radius h as a multiple of the particle spacing (2 = ~30 neighbors in 3D).",
        ge=1.0,
        le=4.0,
    )
    gamma: float = param(7.0, "Exponent of the Tait equation of state.", gt=0.0)
    sound_speed: float | None = param(
        None, "Speed of sound in m/s; None = 10 * v_max (sph.v_max's None: the rule there).",
        gt=0.0,
    )
    v_max: float | None = param(
        None,
        "Expected maximum speed in m/s for the stiffness; None = for a guided fluid the larger of "
        "the input surface's largest speed and sqrt(g depth) (1 % compression under its weight), "
        "else the fall speed sqrt(2 g depth).",
        gt=0.0,
    )
    viscosity: float = param(0.05, "Monaghan artificial viscosity alpha (fluid-fluid).", ge=0.0)
    boundary_viscosity: float = param(
        0.0, "Monaghan alpha against boundary particles: wall friction (0 = free slip).", ge=0.0
    )
    boundary_pressure: Literal["adami", "mirror", "akinci"] = param(
        "adami",
        "Pressure of boundary particles: adami = fluid pressure around it extrapolated "
        "hydrostatically (Adami 2012; dfsph: the first wall layer's own pressure, solved with the"
        " fluid's); mirror = p_i (not energy-conserving; wcsph only); akinci = Akinci 2012's "
        "single p_i/rho_i^2 term (conservative, but fluid crowds the walls; wcsph only).",
    )
    boundary_layers: int = param(
        0, "Wall thickness in particle layers; 0 = ceil(smoothing_ratio) (full support).", ge=0
    )
    clamp_negative_pressure: bool = param(
        True, "Clamp Tait pressure at 0 (no tension at the free surface)."
    )
    gravity: float = param(9.81, "Gravity, m/s^2, acting along -z (or -y in 2D).", ge=0.0,
                           le=1000.0)
    cfl: float = param(
        0.4, "CFL factor lambda in dt <= lambda h' / (c + v_max), h' = h/2 the smoothing length.",
        gt=0.0, le=1.0,
    )
    force_cfl: float = param(
        0.25, "Force condition factor in dt <= force_cfl sqrt(h' / a_max), h' = h/2.",
        gt=0.0, le=1.0,
    )
    dt_min: float = param(
        1e-5, "Smallest adaptive time step, s; hitting it is reported.", gt=0.0
    )
    dt_max: float = param(0.01, "Largest time step, s.", gt=0.0)
    skin: float | Literal["auto"] = param(
        "auto",
        "Verlet skin as a fraction of h, or auto: sized at every rebuild from the fastest "
        "particle's step length (docs/sph.md 'Verlet skin').",
        ge=0.0, le=1.0,
    )
    periodic: bool = param(
        True, "Periodic lateral boundaries (open water) instead of walls (a tank: false)."
    )
    max_speed: float = param(
        50.0, "Divergence guard: a speed above this fails the step, m/s.", gt=0
    )
    max_density_error: float = param(
        0.2, "Divergence guard: a compression rho/rho_0 - 1 above this fails the step.", gt=0.0
    )
    max_failures: int = param(8, "Guard failures (rollback + halve dt) before giving up.", ge=0)
    compile: bool | Literal["auto"] = param(
        "auto",
        "Run the pair passes and the neighbor search through torch.compile (falls back): auto "
        "(where the run is long enough to repay compiling; docs/BENCHMARKS.md 'Compilation'), "
        "true or false.",
    )
    dfsph_cfl: float = param(
        0.2,
        "DFSPH: CFL factor in dt <= dfsph_cfl h' / v_max (no speed of sound; 0.2 = SPlisHSPlasH's"
        " 0.5 * 0.4 * diameter at h' = spacing).",
        gt=0.0, le=1.0,
    )
    dfsph_dt_max: float = param(
        0.005, "DFSPH: largest time step, s (also below dt_max; SPlisHSPlasH's 5 ms).", gt=0.0
    )
    dfsph_density_error: float = param(
        1e-4,
        "DFSPH density solver: iterates until the mean predicted compression rho*/rho_0 - 1 is at "
        "most this (1e-4 = 0.01 %, SPlisHSPlasH's).",
        gt=0.0,
    )
    dfsph_divergence_error: float = param(
        1e-3,
        "DFSPH divergence-free solver: iterates until the mean compression rate times dt is at "
        "most this (1e-3 = 0.1 % per step, SPlisHSPlasH's).",
        gt=0.0,
    )
    dfsph_max_iterations: int = param(
        100, "DFSPH: most conjugate-gradient iterations of each solver per step.", ge=1
    )


@dataclass(frozen=True)
class GuidanceConfig:
    """Target particles and the guidance forces (Eq. 2-4) and the frame schedule (Sec. 4)."""

    w_a: float = param(0.5, "Position traction weight in units of 1/h (paper: 0.5/h).", ge=0.0)
    w_m: float = param(0.5, "Velocity guidance weight in units of 1/h (paper: 0.015/h).", ge=0)
    target_velocity: Literal["vertical", "potential"] = param(
        "potential",
        "V_g of the targets: vertical (the paper: dz/dt only) | potential (plus the horizontal "
        "surface velocity linear wave theory pairs with dz/dt, over the fluid's depth).",
    )
    w_flow: float = param(
        80.0,
        "Interior flow guidance rate, 1/s: every particle relaxes towards the linear potential "
        "flow that brings the fluid's surface onto the frame's targets in one frame interval "
        "(torchfluid.guidance.flow; 0: off, the paper). 80/s reaches 96 % of the flow within a "
        "frame at 25 fps (40/s: 80 %).",
        ge=0.0,
    )
    flow_closure: float | Literal["auto"] = param(
        1.0,
        "Share of the interior flow's displacement the particles are taken to cover within a "
        "frame: the rise rate asked is gap / (flow_closure T). 1: gap / T; auto: the share a "
        "particle at rest covers while relaxing at w_flow over the frame's steps (0.706 at 80/s "
        "and 11 steps a frame: torchfluid.guidance.flow.relaxation_closure; an estimate, which "
        "leaves out the velocity the fluid starts the frame with and any step the guard "
        "halves), which helps coarse fluids on open water and costs walled tanks and fine "
        "fluids (docs/BENCHMARKS.md, \"The flow's closure\").",
        gt=0.0, le=1.0,
    )
    dt: float | Literal["auto"] = param(
        "auto",
        "Time step of the guided phase, s (paper: 0.001), or auto: the fewest steps per frame "
        "with an acoustic Courant number c dt / h' of at most 1.1 (docs/sph.md, the guided step).",
        gt=0.0,
    )
    settle_time: float = param(
        0.25, "Simulated seconds of unguided settling (five settle_damping_time).", ge=0.0
    )
    settle_dt: float = param(
        0.01,
        "Largest settling step, s (paper: 0.01). WCSPH settles in equal steps of at most this "
        "and of c dt / h' <= 1.1 (torchfluid.pipeline.settle_step); DFSPH in adaptive ones.",
        gt=0,
    )
    settle_damping_time: float = param(
        0.05, "Time constant tau of the drag -v/tau applied while settling, s.", gt=0.0
    )
    initial_shape: Literal["frame", "flat"] = param(
        "frame",
        "The fluid's surface when the clock starts: frame (the settled fluid moved onto frame 0's "
        "targets along the linear potential flow, so a video that opens on moving water does "
        "not start with a lag; torchfluid.pipeline.Reconstructor.shape_start) | flat (the paper: a "
        "settled, flat fluid, as a tank at rest).",
    )
    preroll_time: float = param(
        0.0,
        "Seconds of guided steps towards frame 0's targets (held, V_g = 0, settling drag) "
        "before the clock starts, so the fluid settles into frame 0's shape (0: none).",
        ge=0.0,
    )
    interpolate: bool = param(False, "Interpolate targets linearly between frames.")


@dataclass(frozen=True)
class RenderConfig:
    """Screen-space fluid rendering (van der Laan et al. 2009) with the Eq. 6 surface detail."""

    radius_scale: float = param(
        1.0, "Sphere radius as a multiple of the particle spacing (radius = scale * spacing).", gt=0
    )
    smoothing: Literal["narrow", "bilateral", "curvature", "none"] = param(
        "narrow",
        "Depth smoothing: narrow (the narrow-range filter of Truong & Yuksel 2018: smooths the"
        " particle lattice away, keeps the waves) | bilateral (kornia) | curvature (flow) | none.",
    )
    narrow_sigma: float = param(
        0.6, "Narrow-range filter: Gaussian sigma in world units, in sphere radii.", gt=0.0
    )
    narrow_threshold: float = param(
        3.0, "Narrow-range filter: depth range around a pixel's depth, in sphere radii.", gt=0.0
    )
    narrow_clamp: float = param(
        1.0,
        "Narrow-range filter: a sample behind the range counts this many radii behind the pixel.",
        ge=0.0,
    )
    narrow_passes: int = param(1, "Narrow-range filter: passes (each one along x, then y).", ge=1)
    narrow_max_px: int = param(
        32, "Narrow-range filter: the largest reach of the filter, pixels (3 sigma).", ge=1
    )
    bilateral_kernel: int = param(9, "Bilateral filter window in pixels (odd).", ge=3, odd=True)
    bilateral_sigma_space: float = param(3.0, "Bilateral spatial sigma, pixels.", gt=0.0)
    bilateral_sigma_depth: float = param(
        1.0, "Bilateral range sigma on depth, in sphere radii.", gt=0.0
    )
    bilateral_passes: int = param(1, "Number of bilateral filter passes.", ge=1)
    curvature_iterations: int = param(40, "Curvature-flow iterations.", ge=1)
    curvature_step: float = param(
        0.2, "Curvature-flow step in pixel^2 units (stable up to 0.25).", gt=0.0, le=0.25
    )
    edge_jump: float = param(
        2.0, "Depth step between neighbouring pixels, in radii, that separates two surfaces.", gt=0
    )
    shading: Literal["opaque", "water", "textured"] = param(
        "opaque",
        "Shading of render_fluid: opaque (Lambert + Blinn-Phong) | water (Fresnel + Beer) |"
        " textured (video); a run's perspective view takes view_shading.",
    )
    ambient: float = param(0.1, "Ambient term of opaque and textured shading.", ge=0.0)
    diffuse: float = param(0.8, "Lambert weight (albedo) of opaque and textured shading.", ge=0.0)
    specular: float = param(0.25, "Blinn-Phong highlight weight (0 = none).", ge=0.0)
    shininess: float = param(60.0, "Blinn-Phong exponent.", gt=0.0)
    opaque_color: tuple[float, ...] = param(
        (0.75, 0.85, 1.0), "RGB base colour of opaque shading.", **_RGB
    )
    water_color: tuple[float, ...] = param(
        (0.05, 0.3, 0.55), "RGB colour of deep water (Beer limit).", **_RGB
    )
    floor_color: tuple[float, ...] = param(
        (0.85, 0.85, 0.8), "RGB colour seen through thin water.", **_RGB
    )
    sky_color: tuple[float, ...] = param(
        (0.75, 0.88, 1.0), "RGB colour reflected by the surface.", **_RGB
    )
    absorption: tuple[float, ...] = param(
        (12.0, 5.0, 2.5), "RGB Beer-Lambert absorption, 1/m.", length=3, ge=0.0
    )
    fresnel_f0: float = param(0.02, "Schlick reflectance at normal incidence (water 0.02).", ge=0)
    background: tuple[float, ...] = param(
        (0.0, 0.0, 0.0), "RGB colour where no fluid is seen.", **_RGB
    )
    detail: bool = param(True, "Add the high-frequency height field as surface detail (Eq. 6).")
    detail_scale: float = param(1.0, "Multiplier of the high-frequency heights.", ge=0.0)
    detail_falloff: float = param(
        1.0, "Eq. 6 fall-off length with depth below the surface, in sphere radii.", gt=0.0
    )
    max_footprint_px: int = param(
        64,
        "Largest sphere footprint radius splatted, pixels (larger ones are clipped).",
        ge=1,
        le=256,
    )
    chunk_fragments: int = param(
        1_048_576, "Sphere-pixel fragments processed at once (bounds memory).", ge=1024
    )
    view_azimuth_deg: float = param(-60.0, "Perspective view: azimuth from +x towards +y, deg.")
    view_elevation_deg: float = param(
        35.0, "Perspective view: elevation above the water plane, deg.", gt=0.0, le=90.0
    )
    view_distance: float = param(
        1.6, "Perspective view: eye distance from the patch centre, in patch diagonals.", gt=0.0
    )
    fov_deg: float = param(40.0, "Perspective view: vertical field of view, deg.", gt=0, lt=180)
    view_shading: Literal["opaque", "water", "textured"] = param(
        "textured",
        "Perspective view: its shading; textured = the video frame on the surface, lit by the"
        " scene's light (the paper's Fig. 3).",
    )
    view_exaggeration: float = param(
        4.0,
        "Perspective view: heights about the still level shown this many times (1 = true scale).",
        gt=0.0,
    )


@dataclass(frozen=True)
class OutputConfig:
    """What ``torchfluid reconstruct`` writes into the run directory besides ``metrics.json``."""

    render_video: bool = param(
        True,
        "Render the top view every frame: render.mp4 (input | reconstruction | error) and the"
        " per-frame metrics psnr_*/ssim_* (else only on image frames).",
    )
    image_every: int = param(
        10,
        "Log the frames/* images every k frames (frame 0, k, 2k ... and the last frame);"
        " 0 = never.",
        ge=0,
    )
    points_every: int = param(
        10,
        "Log the particles/* point clouds every k frames (and the last frame); 0 = never.",
        ge=0,
    )
    checkpoint_every: int = param(
        10,
        "Write a checkpoint every k frames (also at the end and on Ctrl-C); 0 = only then.",
        ge=0,
    )
    keep_checkpoints: int = param(2, "Newest checkpoints kept in checkpoints/.", ge=1)
    particles: bool = param(True, "Write particles/frame_NNNNN.ply (positions, velocities).")
    meshes: bool = param(
        True,
        "Write meshes/frame_NNNNN.ply, the fluid's surface mesh (splashsurf; settings in mesh.*),"
        " and score it: metrics/mesh_surface_rmse.",
    )
    background: bool = param(
        True,
        "Finish each frame on a second thread while the next one is simulated: its mesh, "
        "metrics row, views, files, events, metrics.json and checkpoint, in order "
        "(docs/BENCHMARKS.md 'Speed of the main job'). false does it all in the frame loop.",
    )
    video_max_width: int = param(
        3840,
        "Widest frame of render.mp4, pixels (input | render | error is 3x the input's width;"
        " wider frames are shrunk).",
        ge=64,
    )


@dataclass(frozen=True)
class MeshConfig:
    """The fluid's surface mesh per frame (``output.meshes``), reconstructed by splashsurf."""

    iso_level: float | Literal["auto"] = param(
        "auto",
        "Colour-field value of the surface, or 'auto': the value that puts a flat lattice's mesh"
        " at the top of its volume, z_top + spacing / 2 (0.58 for the default kernel).",
        gt=0.0,
        lt=1.0,
    )
    cube_size: float = param(
        0.5, "Marching-cubes cube edge, in particle spacings.", gt=0.0, le=2.0
    )


@dataclass(frozen=True)
class Config:
    """A whole experiment: input, height-field stage, fluid, solver, guidance."""

    name: str = param("default", "Experiment name; the run dir is runs/<name>/<timestamp>/.")
    seed: int = param(0, "Seed set once at the start of a run (torch, numpy, random).",
                      ge=0, le=2**63 - 1)
    device: str = param("auto", "auto | cpu | cuda (auto = CUDA when available).")
    threads: int | Literal["auto"] = param(
        "auto",
        "CPU threads: auto (one below 16k particles, more for larger fluids when cores are "
        "free; docs/BENCHMARKS.md 'Threads') or a count (--threads N).",
        ge=1, le=1024,
    )
    scene: SceneConfig = section(SceneConfig, "Synthetic scene with ground truth.")
    light: LightConfig = section(LightConfig, "Light of the scene, assumed by SFS.")
    video: VideoConfig = section(VideoConfig, "Video input (replaces the scene).")
    heightfield: HeightFieldConfig = section(HeightFieldConfig, "Height-field stage.")
    two_scale: TwoScaleConfig = section(TwoScaleConfig, "Two-scale decomposition.")
    fluid: FluidConfig = section(FluidConfig, "The fluid block.")
    sph: SPHConfig = section(SPHConfig, "SPH solver.")
    guidance: GuidanceConfig = section(GuidanceConfig, "Guidance forces and schedule.")
    render: RenderConfig = section(RenderConfig, "Screen-space fluid rendering.")
    output: OutputConfig = section(OutputConfig, "Run outputs: video, images, checkpoints.")
    mesh: MeshConfig = section(MeshConfig, "The fluid's surface mesh per frame.")


# Values that must be one of a fixed set (checked on load). Names of registered things (stages,
# scene kinds) are checked by their registries when the thing is built.
CHOICES: dict[str, tuple[str, ...]] = {
    "device": ("auto", "cpu", "cuda"),
    "heightfield.brightness": ("auto", "shading", "mean", "raw"),
    "heightfield.fit_start": ("pentland", "learned"),
    "heightfield.light_input": ("given", "estimate"),
}


# --------------------------------------------------------------------------- loading


def load_config(
    path: str | Path | None, overrides: list[str] | tuple[str, ...] = (), root: type = Config
) -> Any:
    """Load a YAML config (with ``extends:``) over the defaults and apply ``key=value`` overrides.

    Args:
        path: YAML file, or None for the defaults alone.
        overrides: ``"a.b=c"`` strings; values are parsed as YAML (``0.5``, ``true``, ``[64, 64]``).
        root: the config's dataclass (:class:`Config`, the experiment's; another tree of frozen
            dataclasses built the same way, e.g. :class:`torchfluid.train.config.TrainConfig`).
            A root with a ``name`` field takes the file's stem when the file sets none.

    Raises:
        ConfigError: unreadable file, unknown key, wrong type, value out of range.
    """
    raw = _read_yaml_chain(Path(path)) if path is not None else {}
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set expects key=value, got {item!r}")
        try:
            value = parse_yaml(text) if text.strip() else None
        except (yaml.YAMLError, ValueError) as exc:
            raise ConfigError(f"--set {item!r}: the value is not valid YAML") from exc
        _set_dotted(raw, key.strip(), value)
    names = {f.name for f in dataclasses.fields(root)}
    if path is not None and "name" not in raw and "name" in names:
        raw["name"] = Path(path).stem
    return _build(root, raw, prefix="")


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader with YAML 1.2's floats: ``1e-3`` is a number, not a string."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9][0-9_]*)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


def parse_yaml(text: str) -> Any:
    """YAML text as Python values (safe types only; ``1e-3`` is a float, as in YAML 1.2).

    >>> parse_yaml("{a: 1e-3, b: [1.5E2, 2], c: 1.0}")
    {'a': 0.001, 'b': [150.0, 2], 'c': 1.0}

    Raises:
        yaml.YAMLError: text that is not YAML.
        ValueError: a value YAML cannot hold (an integer of more than 4,300 digits, lists or
            mappings nested too deeply to read).
    """
    try:
        return yaml.load(text, Loader=_Loader)  # noqa: S506 - a SafeLoader subclass
    except RecursionError:
        raise ValueError("lists or mappings nested too deeply") from None


def to_dict(cfg: Any) -> dict[str, Any]:
    """The config as plain types (for YAML, JSON and checkpoints)."""
    return dataclasses.asdict(cfg)


def dump_yaml(cfg: Any) -> str:
    """The fully resolved config as YAML text, loadable by :func:`load_config`."""
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


def describe(cls: type = Config, prefix: str = "") -> list[tuple[str, Any, str]]:
    """Every leaf field as ``(dotted key, default, doc)``, for help text and docs."""
    rows = []
    for f in dataclasses.fields(cls):
        key = f"{prefix}{f.name}"
        sub = _dataclass_type(cls, f.name)
        if sub is not None:
            rows.extend(describe(sub, key + "."))
        else:
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            rows.append((key, default, f.metadata.get("doc", "")))
    return rows


def _read_yaml_chain(path: Path, seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    path = path.resolve()
    if path in seen:
        raise ConfigError(f"config 'extends' loops back to {path}")
    if path.is_dir():
        raise ConfigError(f"config {path} is a folder; give a YAML file")
    if not path.exists():
        there = sorted(p.name for p in path.parent.glob("*.y*ml")) if path.parent.is_dir() else []
        hint = (f"; the YAML files there: {', '.join(there)}" if there
                else "; give the path of a YAML config file")
        raise ConfigError(f"config file not found: {path}{hint}")
    if not path.is_file():
        raise ConfigError(f"config {path} is not a regular file; give a YAML file")
    try:
        data = parse_yaml(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"config {path} is not valid YAML: {_yaml_problem(exc)}") from exc
    except ValueError as exc:
        raise ConfigError(f"config {path} holds a value YAML cannot read: {exc}") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read config {path}: {exc}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"config {path} must be a mapping of keys, got {type(data).__name__}")
    parent = data.pop("extends", None)
    if parent is None:
        return data
    if not isinstance(parent, str) or not parent.strip():
        raise ConfigError(f"config {path}: extends must name one YAML file, got {parent!r}")
    base = _read_yaml_chain(path.parent / parent, seen + (path,))
    return _merge(base, data)


def _yaml_problem(exc: yaml.YAMLError) -> str:
    """What a YAML parser error says, with its line and column."""
    mark = getattr(exc, "problem_mark", None)
    problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
    if mark is None:
        return problem
    return f"{problem} at line {mark.line + 1}, column {mark.column + 1}"


def _merge(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in top.items():
        below = out.get(key)
        if isinstance(value, dict) and below == AUTO:
            below = {SECTION_AUTO: {}}  # "light: auto" extended by "light: {estimator: ...}"
        if isinstance(value, dict) and isinstance(below, dict):
            out[key] = _merge(below, value)
        elif value == AUTO and isinstance(below, dict):
            out[key] = _auto_over(below)
        else:
            out[key] = value
    return out


#: Key of an override dict that stands for "section: auto" beside the section's other keys, so
#: that ``light=auto light.estimator=learned`` (in either order) keeps both. Its value holds the
#: keys set before it, of which those that cannot be auto survive.
SECTION_AUTO = "<auto>"


def _auto_over(earlier: dict[str, Any]) -> dict[str, Any]:
    """``auto`` set over a section's keys (``earlier``, maybe itself an auto over older ones):
    the auto, keeping all of them for the keys that cannot be auto."""
    older = earlier.get(SECTION_AUTO) or {}
    return {SECTION_AUTO: {**older, **{k: v for k, v in earlier.items() if k != SECTION_AUTO}}}


def _set_dotted(raw: dict[str, Any], key: str, value: Any) -> None:
    parts = key.split(".")
    node = raw
    for part in parts[:-1]:
        child = node.get(part)
        if not isinstance(child, dict):
            child = {SECTION_AUTO: {}} if child == AUTO else {}
            node[part] = child
        node = child
    earlier = node.get(parts[-1])
    if value == AUTO and isinstance(earlier, dict):
        value = _auto_over(earlier)
    node[parts[-1]] = value


def _dataclass_type(cls: type, name: str) -> type | None:
    hint = typing.get_type_hints(cls)[name]
    return hint if dataclasses.is_dataclass(hint) else None


def _build(cls: type, raw: Any, prefix: str) -> Any:
    where = prefix.rstrip(".") or "the top level"
    if (raw == AUTO or (isinstance(raw, dict) and SECTION_AUTO in raw)) and prefix:
        # "section: auto": every field of the section that accepts auto
        auto = {f.name: AUTO for f in dataclasses.fields(cls) if _accepts_auto(cls, f.name)}
        if not auto:
            raise ConfigError(f"{where} = 'auto' is not accepted: no field of it can be auto")
        later = raw if isinstance(raw, dict) else {}
        earlier = later.get(SECTION_AUTO) or {}
        kept = {k: v for k, v in earlier.items()
                if k in {f.name for f in dataclasses.fields(cls)} and k not in auto}
        raw = {**kept, **auto, **{k: v for k, v in later.items() if k != SECTION_AUTO}}
    if not isinstance(raw, dict):
        raise ConfigError(f"{where} must be a mapping, got {raw!r}")
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = [k for k in raw if k not in names]
    if unknown:
        key = prefix + str(unknown[0])
        raise UnknownConfigKey(
            f"unknown config key {key!r}; valid keys at {where}: {', '.join(names)}", key
        )
    hints = typing.get_type_hints(cls)
    values = {}
    for f in dataclasses.fields(cls):
        if f.name not in raw:
            continue
        key = prefix + f.name
        if dataclasses.is_dataclass(hints[f.name]):
            values[f.name] = _build(hints[f.name], raw[f.name], key + ".")
        else:
            value = raw[f.name]
            if isinstance(value, dict) and SECTION_AUTO in value:  # "x=auto x.y=1" on a value
                value = {k: v for k, v in value.items() if k != SECTION_AUTO}
            values[f.name] = _check_value(key, value, hints[f.name], f.metadata)
    return cls(**values)


def _accepts_auto(cls: type, name: str) -> bool:
    hint = typing.get_type_hints(cls)[name]
    return any(
        typing.get_origin(option) is Literal and AUTO in typing.get_args(option)
        for option in (typing.get_args(hint) or (hint,))
    )


#: The largest magnitude a real-valued config number may have (float32 holds up to 3.4e38, and
#: the products of a few such numbers overflow it).
MAX_MAGNITUDE = 1e12

_BOUNDS = (
    ("ge", lambda v, b: v >= b, ">="),
    ("gt", lambda v, b: v > b, ">"),
    ("le", lambda v, b: v <= b, "<="),
    ("lt", lambda v, b: v < b, "<"),
)


def _check_number(key: str, value: Any, meta: typing.Mapping[str, Any]) -> None:
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        return
    if not math.isfinite(value):
        raise ConfigError(f"{key} = {value!r} is not a finite number")
    if isinstance(value, float) and abs(value) > MAX_MAGNITUDE:  # float32 products overflow
        raise ConfigError(f"{key} = {value!r} is out of range: at most {MAX_MAGNITUDE:g} in size")
    for bound, ok, word in _BOUNDS:
        b = meta.get(bound)
        if b is not None and not ok(value, b):
            raise ConfigError(f"{key} = {value!r} is out of range: it must be {word} {b}")
    if meta.get("odd") and isinstance(value, int) and value % 2 == 0:
        raise ConfigError(f"{key} = {value!r} must be odd")


def _check_value(key: str, value: Any, hint: Any, meta: typing.Mapping[str, Any]) -> Any:
    value = _coerce(key, value, hint)
    if isinstance(value, tuple):
        length = meta.get("length")
        if length is not None and len(value) != length:
            raise ConfigError(f"{key} = {list(value)!r} must have {length} values")
        if meta.get("nonempty") and not value:
            raise ConfigError(f"{key} = [] must hold at least one value")
        for i, item in enumerate(value):
            _check_number(f"{key}[{i}]", item, meta)
        if meta.get("ordered") and list(value) != sorted(value):
            raise ConfigError(f"{key} = {list(value)!r} must be in rising order ([min, max])")
    else:
        _check_number(key, value, meta)
    choices = meta.get("choices") or CHOICES.get(key)
    if choices is not None:
        for item in value if isinstance(value, tuple) else (value,):
            if item not in choices:
                raise ConfigError(
                    f"{key} = {item!r} is not accepted; choose one of: {', '.join(choices)}"
                )
    return value


_TYPE_NAMES = {int: "an integer", float: "a number", bool: "true or false", str: "a string",
               type(None): "null"}
_PLURAL_NAMES = {int: "integers", float: "numbers", bool: "true/false values", str: "strings"}


def _type_name(hint: Any) -> str:
    """What a type hint accepts, in words: ``int | Literal['auto']`` -> "an integer or 'auto'"."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(option) for option in typing.get_args(hint))
    if origin is Literal:
        return " or ".join(repr(v) for v in typing.get_args(hint))
    if origin is tuple:
        item = typing.get_args(hint)[0]
        return f"a list of {_PLURAL_NAMES.get(item, _type_name(item))}"
    if hint in _TYPE_NAMES:
        return _TYPE_NAMES[hint]
    return str(hint).replace("typing.", "").replace("<class '", "").replace("'>", "")


def _names_non_finite(value: Any) -> bool:
    """Whether ``value`` is text naming NaN or infinity (``nan``, ``-inf``: YAML's own spelling
    is ``.nan``)."""
    return isinstance(value, str) and value.strip().lower().lstrip("+-") in (
        "nan", "inf", "infinity")


def _coerce(key: str, value: Any, hint: Any) -> Any:
    """Check ``value`` against a field's type hint; ints are accepted for floats."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(hint)
        if value is None and type(None) in options:
            return None
        if float in options and _names_non_finite(value):
            raise ConfigError(f"{key} = {value!r} is not a finite number")
        for option in options:
            if option is type(None):
                continue
            try:
                return _coerce(key, value, option)
            except ConfigError:
                continue
        raise ConfigError(f"{key} = {value!r} has the wrong type; expected {_type_name(hint)}")
    if origin is Literal:
        if value not in typing.get_args(hint):
            raise ConfigError(f"{key} = {value!r} is not one of {typing.get_args(hint)}")
        return value
    if origin is tuple:
        item = typing.get_args(hint)[0]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(
                f"{key} = {value!r} has the wrong type; expected {_type_name(hint)}")
        return tuple(_coerce(f"{key}[{i}]", v, item) for i, v in enumerate(value))
    if hint is float:
        if _names_non_finite(value):
            raise ConfigError(f"{key} = {value!r} is not a finite number")
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key} = {value!r} has the wrong type; expected a number")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key} = {value!r} has the wrong type; expected an integer")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key} = {value!r} has the wrong type; expected true or false")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} = {value!r} has the wrong type; expected a string")
        return value
    raise ConfigError(f"{key}: unsupported field type {_type_name(hint)}")  # pragma: no cover
