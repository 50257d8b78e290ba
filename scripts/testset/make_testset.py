#!/usr/bin/env python
"""Make the independently rendered test set: videos of random directional seas, rendered by
Mitsuba 3, each with its ground-truth heights.

Neither the wave fields nor the images come from torchfluid: the seas are sums of deep-water
components drawn from JONSWAP-like spectra with cos^2s directional spreading, to second order
(the bound waves of every pair of components, which sharpen the crests: :func:`surface`), defined
here; each frame is a triangle mesh of the surface (two vertices per pixel side) rendered by
Mitsuba's ``scalar_rgb`` variant on the CPU: an orthographic camera looking down, a diffuse
surface and a directional sun, 16 samples per pixel (the sun sampled alone: only the pixel
footprint is sampled); then the light of a uniform sky (``ambient``: what an unoccluded diffuse
surface reflects of it, added exactly rather than sampled), the camera's tone curve and 8-bit
quantization.

Run it with a Python that has Mitsuba (the toolkit does not depend on it)::

    python -m venv mitsuba-env && mitsuba-env/bin/pip install mitsuba numpy opencv-python-headless
    mitsuba-env/bin/python scripts/testset/make_testset.py OUT [--frames 20] [--only NAME ...]
        [--second-order interactions|components] [--components 480]

OUT/<video>/frames/00000.png ... are the frames, OUT/<video>/ground_truth.npz the heights
(T, 1, H, W) metres at the pixel centres (pixel (i, j) at x = (j + 1/2) p, y = (i + 1/2) p), and
OUT/manifest.json lists every video with the --set options that describe it to torchfluid (light,
pixel size, frame rate, camera). ``scripts/testset/score.py OUT`` runs torchfluid on them.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

G = 9.81
EXTENT = 1.0  # m, the patch
PIXELS = 128
FPS = 25.0
SUPERSAMPLE = 2  # mesh vertices per pixel side
#: Components per sea (--components): enough for the spectrum to look continuous to the light's
#: axis scan; the set as first made had 48.
COMPONENTS = 480


@dataclass(frozen=True)
class Sea:
    """One wave system: peak wavelength (m), mean direction (deg), spreading exponent s of
    cos^2s((theta - theta0) / 2), rms height (m), and the band of wavelengths around the peak."""

    peak_wavelength: float
    direction_deg: float
    spreading: float
    rms_height: float
    band: tuple[float, float] = (0.5, 2.5)  # k / k_peak


@dataclass(frozen=True)
class Camera:
    """The camera: albedo and ambient of the linear image (I = albedo n.l + ambient), the
    exposure already in them, and the tone curve of the stored frames."""

    albedo: float
    ambient: float
    gamma: str  # "linear" or "srgb"


@dataclass(frozen=True)
class Video:
    name: str
    seas: tuple[Sea, ...]
    tilt_deg: float
    slant_deg: float
    camera: Camera
    seed: int


def components(sea: Sea, rng: np.random.Generator, count: int = COMPONENTS):
    """(kx, ky, amplitude, phase, omega) arrays of a random-phase realization of ``sea``."""
    kp = 2 * math.pi / sea.peak_wavelength
    k = kp * rng.uniform(*sea.band, count)
    # JONSWAP-like height spectrum in wavenumber: k^-3 exp(-5/4 (kp/k)^2) with peak enhancement
    gamma = 3.3
    sigma = np.where(k < kp, 0.07, 0.09)
    peak = gamma ** np.exp(-((np.sqrt(k / kp) - 1) ** 2) / (2 * sigma**2))
    energy = k**-3.0 * np.exp(-1.25 * (kp / k) ** 2) * peak
    # directions drawn from cos^2s((theta - theta0) / 2) by rejection
    theta0 = math.radians(sea.direction_deg)
    theta = np.empty(count)
    filled = 0
    while filled < count:
        t = rng.uniform(-math.pi, math.pi, 4 * count)
        keep = t[rng.uniform(0, 1, t.size) < np.cos(t / 2) ** (2 * sea.spreading)]
        take = keep[: count - filled]
        theta[filled : filled + take.size] = take + theta0
        filled += take.size
    amplitude = np.sqrt(energy)
    amplitude *= sea.rms_height / math.sqrt(0.5 * (amplitude**2).sum())
    return (k * np.cos(theta), k * np.sin(theta), amplitude, rng.uniform(0, 2 * math.pi, count),
            np.sqrt(G * k))


def video_components(video: Video, count: int = COMPONENTS) -> np.ndarray:
    """(5, n) kx, ky, amplitude, phase, omega of all the video's seas, ``count`` components each,
    drawn from the video's seed (the same every call)."""
    rng = np.random.default_rng(video.seed)
    return np.concatenate([np.stack(components(sea, rng, count)) for sea in video.seas], axis=1)


def surface(video: Video, x: np.ndarray, y: np.ndarray, t: float,
            second_order: str = "interactions", count: int = COMPONENTS) -> np.ndarray:
    """Heights (m) of the video's seas, ``count`` components each, at points (x, y) and time t,
    to second order; the mean over the pixel grid is removed by the caller.

    ``interactions``: every ordered pair of components (i, j) adds its bound waves,
    ``a_i a_j / 4 [(k_i + k_j) cos(psi_i + psi_j) - |k_i - k_j| cos(psi_i - psi_j)]``, the
    deep-water kernels of Longuet-Higgins & Stewart (1960) for collinear waves. They are exact for
    a unidirectional sea; for a spread sea they overstate the sum (crest) terms and misstate the
    difference terms. Together the two give a sea its crest asymmetry, a skewness of
    ``3 E[z1^2 z2] / sigma^3`` (``scripts/testset/skewness.py``: 0.15-0.26 for this set's seas).
    ``components``: each component's own Stokes term only, ``1/2 k a^2 cos(2 psi)``; with tens of
    components the skewness is then below 0.01, far below the sampling noise of one patch (the
    test set as first made).

    The pair sums take one pass over the components: with ``A = sum a e^(i psi)`` and
    ``B = sum a k e^(i psi)`` the sum terms are ``Re(A B) / 2``, and with
    ``|k_i - k_j| = k_i + k_j - 2 min(k_i, k_j)`` the difference terms are
    ``-Re(B conj(A)) / 2 + sum_m (k_m - k_m+1) |S_m|^2 / 2``, ``S_m`` the sum of
    ``a e^(i psi)`` over the m components of largest k.
    """
    parts = video_components(video, count)
    if second_order == "components":
        z = np.zeros_like(x)
        for kx, ky, a, phase, omega in parts.T:
            theta = kx * x + ky * y - omega * t + phase
            k = math.hypot(kx, ky)
            z += a * np.cos(theta) + 0.5 * k * a * a * np.cos(2 * theta)
        return z
    if second_order != "interactions":
        raise ValueError(f"second_order must be interactions or components, got {second_order!r}")
    kx, ky, a, phase, omega = parts
    k = np.hypot(kx, ky)
    order = np.argsort(-k, kind="stable")
    steps = k[order] - np.append(k[order][1:], 0.0)  # k_m - k_m+1 >= 0, largest k first
    A = np.zeros(x.size, complex)
    B = np.zeros(x.size, complex)
    nested = np.zeros(x.size)  # sum_m (k_m - k_m+1) |S_m|^2, with S_m = A after m components
    px, py = x.ravel(), y.ravel()
    for m, i in enumerate(order):
        wave = a[i] * np.exp(1j * (kx[i] * px + ky[i] * py + phase[i] - omega[i] * t))
        A += wave
        B += k[i] * wave
        nested += steps[m] * (A.real**2 + A.imag**2)
    z = A.real + 0.5 * (A * B).real - 0.5 * (B * A.conj()).real + 0.5 * nested
    return z.reshape(x.shape)


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    return np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * linear ** (1 / 2.4) - 0.055)


def write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    header = (
        f"ply\nformat binary_little_endian 1.0\nelement vertex {len(vertices)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    record = np.zeros(len(faces), dtype=[("n", "u1"), ("i", "<i4", 3)])
    record["n"], record["i"] = 3, faces
    with open(path, "wb") as f:
        f.write(header.encode())
        f.write(vertices.astype("<f4").tobytes())
        f.write(record.tobytes())


def grid_faces(n: int) -> np.ndarray:
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    return np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3),
                           np.stack([a, d, c], -1).reshape(-1, 3)])


def render_video(video: Video, out: Path, frames: int, second_order: str, count: int) -> None:
    import cv2
    import mitsuba as mi

    mi.set_variant("scalar_rgb")
    from mitsuba import ScalarTransform4f as T

    pixel = EXTENT / PIXELS
    centres = (np.arange(PIXELS) + 0.5) * pixel
    px, py = np.meshgrid(centres, centres, indexing="xy")  # row i along y, column j along x
    n = SUPERSAMPLE * PIXELS + 1
    vx, vy = np.meshgrid(np.linspace(0, EXTENT, n), np.linspace(0, EXTENT, n), indexing="xy")
    faces = grid_faces(n)
    tilt, slant = math.radians(video.tilt_deg), math.radians(video.slant_deg)
    light = np.array([math.cos(tilt) * math.sin(slant), math.sin(tilt) * math.sin(slant),
                      math.cos(slant)])
    # Diffuse radiance: reflectance/pi * irradiance * n.l + reflectance * sky; with reflectance 1,
    # a sun of irradiance pi * albedo and a sky of radiance ambient give I = albedo n.l + ambient.
    cam = video.camera
    (out / "frames").mkdir(parents=True, exist_ok=True)
    heights = []
    with tempfile.TemporaryDirectory() as tmp:
        mesh = Path(tmp) / "surface.ply"
        for k in range(frames):
            t = k / FPS
            truth = surface(video, px, py, t, second_order, count)
            offset = truth.mean()
            truth = truth - offset
            heights.append(truth.astype(np.float32))
            z = surface(video, vx, vy, t, second_order, count) - offset
            write_ply(mesh, np.stack([vx.ravel(), vy.ravel(), z.ravel()], 1), faces)
            scene = mi.load_dict({
                "type": "scene",
                "integrator": {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0},
                "sensor": {
                    "type": "orthographic",
                    "to_world": T().look_at(origin=[0.5, 0.5, 2.0], target=[0.5, 0.5, 0.0],
                                            up=[0, 1, 0]) @ T().scale([0.5, 0.5, 1.0]),
                    "film": {"type": "hdrfilm", "width": PIXELS, "height": PIXELS,
                             "rfilter": {"type": "box"}, "pixel_format": "rgb"},
                    "sampler": {"type": "independent", "sample_count": 16, "seed": k},
                },
                "water": {"type": "ply", "filename": str(mesh), "face_normals": True,
                          "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb",
                                                                       "value": 1.0}}},
                "sun": {"type": "directional", "direction": (-light).tolist(),
                        "irradiance": {"type": "rgb", "value": math.pi * cam.albedo}},
            })
            # Mitsuba's rows run down y; a uniform sky adds the same radiance to every pixel
            image = np.array(mi.render(scene)).mean(-1)[::-1] + cam.ambient
            stored = srgb_encode(np.clip(image, 0, 1)) if cam.gamma == "srgb" else image
            cv2.imwrite(str(out / "frames" / f"{k:05d}.png"),
                        np.round(np.clip(stored, 0, 1) * 255).astype(np.uint8))
    np.savez_compressed(
        out / "ground_truth.npz", heights=np.stack(heights)[:, None], pixel_size=pixel, fps=FPS,
        light_tilt_deg=video.tilt_deg, light_slant_deg=video.slant_deg, albedo=cam.albedo,
        ambient=cam.ambient, gamma=cam.gamma,
    )


def videos() -> list[Video]:
    """The test set: four seas under three lights and two cameras, and the worst case (a swell
    running at right angles to the light)."""
    sea = Sea(0.30, 30.0, 4.0, 0.004)
    swell = Sea(0.70, 0.0, 30.0, 0.006, band=(0.8, 1.25))
    chop = Sea(0.15, 200.0, 2.0, 0.002)
    seas = {
        "windsea": (sea,),
        "swell": (swell,),
        "mixed": (Sea(0.30, 60.0, 4.0, 0.003), Sea(0.70, -20.0, 30.0, 0.005, band=(0.8, 1.25))),
        "chop": (chop,),
    }
    lights = [(0.0, 35.0), (120.0, 25.0), (250.0, 45.0)]
    cameras = [Camera(0.8, 0.0, "linear"), Camera(0.7, 0.06, "srgb")]
    out = []
    for s, (name, field) in enumerate(seas.items()):
        for k, (tilt, slant) in enumerate(lights):
            cam = cameras[(s + k) % 2]
            out.append(Video(f"{name}_t{tilt:g}_s{slant:g}_{cam.gamma}", field, tilt, slant, cam,
                             seed=100 * s + k))
    out.append(Video("swell_across_light_t90_s35_linear", (Sea(0.70, 0.0, 30.0, 0.006,
                     band=(0.8, 1.25)),), 90.0, 35.0, cameras[0], seed=999))
    return out


def describe(video: Video) -> dict:
    cam = video.camera
    return {
        "name": video.name,
        "set": [
            f"light.tilt_deg={video.tilt_deg:g}", f"light.slant_deg={video.slant_deg:g}",
            f"video.pixel_size={EXTENT / PIXELS}", f"video.fps={FPS:g}",
        ],
        "camera_set": [
            f"video.camera.albedo={cam.albedo:g}", f"video.camera.ambient={cam.ambient:g}",
            f"video.camera.gamma={cam.gamma}",
        ],
        "seas": [asdict(s) for s in video.seas],
        "across_light": "across_light" in video.name,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--only", nargs="*", help="video names to make (default: all)")
    parser.add_argument("--second-order", choices=["interactions", "components"],
                        default="interactions",
                        help="bound waves of every pair of components (default), or of each "
                             "component alone (the test set as first made; see surface())")
    parser.add_argument("--components", type=int, default=COMPONENTS,
                        help=f"components per sea (default {COMPONENTS}; the first set: 48)")
    args = parser.parse_args()
    chosen = [v for v in videos() if not args.only or v.name in args.only]
    for video in chosen:
        render_video(video, args.out / video.name, args.frames, args.second_order,
                     args.components)
        print(video.name, flush=True)
    manifest = args.out / "manifest.json"
    # videos made by an earlier run (--only) keep what they were made with
    made = {"second_order": args.second_order, "components": args.components}
    earlier = {}
    if manifest.exists():
        earlier = {e["name"]: {key: e[key] for key in made if key in e}
                   for e in json.loads(manifest.read_text())}
    chosen_names = {v.name for v in chosen}
    entries = []
    for v in videos():
        how = made if v.name in chosen_names else {**made, **earlier.get(v.name, {})}
        entries.append({**describe(v), **how})
    manifest.write_text(json.dumps(entries, indent=2) + "\n")


if __name__ == "__main__":
    main()
