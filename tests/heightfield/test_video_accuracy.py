"""Reading frames of unknown camera and light: no spurious plane, the plane where it is real, the
light estimated from the frames, and the photometric residual that needs no ground truth."""

from __future__ import annotations

import dataclasses
import math

import kornia
import pytest
import torch

from torchfluid.config import load_config
from torchfluid.errors import ConfigError
from torchfluid.grid import pixel_grid, remove_plane, surface_gradients
from torchfluid.heightfield import build_stage
from torchfluid.heightfield.light_estimate import estimate_light, estimate_tilt
from torchfluid.heightfield.pentland import pentland_sfs
from torchfluid.heightfield.photometric import FLAT_RESIDUAL, photometric_fit
from torchfluid.imaging import ImageModel, Light, encode_tone, lambert_cosine

PIXEL = 1 / 64


def periodic_waves(frames: int = 2, n: int = 64, seed: int = 0) -> torch.Tensor:
    """Heights (m) of waves that tile the patch (zero mean slope), of all headings."""
    g = torch.Generator().manual_seed(seed)
    x, y = pixel_grid(n, n, PIXEL, dtype=torch.float64)
    z = torch.zeros(frames, 1, n, n, dtype=torch.float64)
    for _ in range(12):
        kx, ky = (int(v) for v in torch.randint(-5, 6, (2,), generator=g))
        if kx == ky == 0:
            continue
        a = 0.0015 * float(torch.rand(1, generator=g))
        for t in range(frames):
            phase = float(torch.rand(1, generator=g)) * 2 * math.pi
            z[t, 0] += a * torch.cos(2 * math.pi * (kx * x + ky * y) + phase)
    return (z - z.mean(dim=(-2, -1), keepdim=True)).float()


def frames_of(z: torch.Tensor, light: Light, albedo=0.7, ambient=0.05, gamma="linear"):
    cosine = lambert_cosine(*surface_gradients(z, PIXEL), light)
    return encode_tone((albedo * cosine + ambient).clamp(0, 1), gamma)


def plane_slope(z: torch.Tensor) -> torch.Tensor:
    """(T, 2) the least-squares plane's slopes (rise over run) of (T, 1, H, W) heights (m)."""
    plane = z - remove_plane(z)
    zx, zy = surface_gradients(plane, PIXEL)
    return torch.stack([zx.mean(dim=(1, 2, 3)), zy.mean(dim=(1, 2, 3))], dim=1)


def plane_error(heights: torch.Tensor, truth: torch.Tensor) -> float:
    """The largest difference of the two fields' planes, as a slope."""
    return float((plane_slope(heights) - plane_slope(truth)).norm(dim=1).max())


def broadband_waves(frames: int = 3, n: int = 64, seed: int = 0) -> torch.Tensor:
    noise = torch.randn(frames, 1, n, n, generator=torch.Generator().manual_seed(seed))
    return 0.01 * kornia.filters.gaussian_blur2d(noise, (15, 15), (3.0, 3.0))


def test_no_plane_where_the_reflectance_is_relative():
    """``mean`` reads the albedo from the frame's mean, which assumes a level mean: the heights
    carry no plane (reading one from the waves' own darkening was the bug)."""
    light = Light(30.0, 40.0)
    truth = remove_plane(2 * periodic_waves())  # no plane of its own over the window
    frames = frames_of(truth, light)
    model = ImageModel(light, PIXEL, ambient=0.05, brightness="mean")
    reflectance = model.reflectance(frames)
    with_plane = pentland_sfs(reflectance, light, plane=True) * PIXEL
    spurious = plane_error(with_plane, truth)  # the plane the old code read from the darkening
    assert spurious > 4e-3
    cfg = load_config(None, ["video.path=clip.mp4", f"video.pixel_size={PIXEL}",
                             "light.tilt_deg=30", "light.slant_deg=40",
                             "video.camera.ambient=0.05"])
    for stage in ("pentland", "lambert_fit"):
        cfg_stage = dataclasses.replace(
            cfg, heightfield=dataclasses.replace(cfg.heightfield, stage=stage, fit_iterations=20)
        )
        heights = build_stage(cfg_stage)(frames)
        assert plane_error(heights, truth) < min(spurious / 2, 3e-3), stage


@pytest.mark.parametrize("tilt_slope", [0.0, 0.03])
def test_the_plane_is_read_where_the_reflectance_is_absolute(tilt_slope):
    """With the camera known, the frames' mean slope is seen: none when there is none, a real
    one when the surface is tilted."""
    light = Light(0.0, 45.0)
    x, _ = pixel_grid(64, 64, PIXEL)
    truth = periodic_waves() + tilt_slope * (x - x.mean())
    frames = frames_of(truth, light)
    model = ImageModel(light, PIXEL, albedo=0.7, ambient=0.05, brightness="shading")
    heights = pentland_sfs(model.reflectance(frames), light, plane=True) * PIXEL
    assert plane_error(heights, truth) < 0.003
    assert float(plane_slope(heights)[:, 0].mean()) == pytest.approx(tilt_slope, abs=0.003)


def test_the_tilt_is_the_lights_axis_for_waves_of_all_headings():
    light = Light(120.0, 35.0)
    frames = frames_of(broadband_waves(), light)
    scan = estimate_tilt(frames)
    assert abs((scan.axis_deg - 120.0 + 90) % 180 - 90) < 4
    assert 0 < scan.uncertainty_deg < 30


def test_a_swell_leaves_the_tilt_uncertain():
    """One wave direction shows the light only along itself: the scan says so."""
    x, y = pixel_grid(64, 64, PIXEL)
    swell = 0.003 * torch.cos(2 * math.pi * 4 * x)[None, None].expand(2, 1, 64, 64)
    scan = estimate_tilt(frames_of(swell, Light(50.0, 35.0)))
    assert scan.uncertainty_deg > 20


def test_the_slant_comes_from_the_mean_brightness_with_the_albedo_given():
    light = Light(60.0, 32.0)
    frames = frames_of(periodic_waves(), light)
    model = ImageModel(Light(0.0, 45.0), PIXEL, albedo=0.7, ambient=0.05, brightness="shading")
    estimate = estimate_light(frames, model, tilt=60.0, slant=None)
    assert estimate.light.slant_deg == pytest.approx(32.0, abs=0.3)
    assert estimate.slant_estimated and not estimate.tilt_estimated
    relative = ImageModel(Light(0.0, 45.0), PIXEL, brightness="mean")
    with pytest.raises(ValueError, match="needs the camera's albedo"):
        estimate_light(frames, relative, tilt=60.0, slant=None)


def test_the_learned_estimator_leaves_the_slant_to_the_mean_with_the_albedo_given():
    """``light.estimator: learned`` with the tilt given and the albedo known: the network has
    nothing better to offer, the classical slant is taken; nothing auto: nothing estimated."""
    from torchfluid.pipeline import resolve_light

    frames = frames_of(periodic_waves(), Light(60.0, 32.0)).float()
    video = ["video.path=clip.mp4", f"video.pixel_size={PIXEL}", "video.camera.albedo=0.7",
             "video.camera.ambient=0.05", "light.estimator=learned"]
    _, found = resolve_light(load_config(None, [*video, "light.tilt_deg=60",
                                                "light.slant_deg=auto"]), frames)
    assert found.estimator == "classical" and found.light.slant_deg == pytest.approx(32.0, abs=0.3)
    _, given = resolve_light(load_config(None, video), frames)
    assert given.estimator == "given" and not (given.tilt_estimated or given.slant_estimated)


@pytest.mark.slow
def test_light_auto_in_a_run_reports_the_estimate(tmp_path):
    """A video of the fountain (torchfluid synth, lossless frames) read with its camera given
    and its light unknown: the slant comes back, and metrics.json says what was estimated. With
    the camera unknown too, only the learned estimator can read the slant."""
    from torchfluid.run import run_heights
    from torchfluid.runtime import read_json
    from torchfluid.scenes import write_scene

    scene = load_config(None, ["scene.resolution=64", "scene.frames=3", "scene.kind=fountain",
                               "light.tilt_deg=20", "light.slant_deg=35"])
    write_scene(scene, tmp_path / "clip", progress=False)
    with pytest.raises(ConfigError, match="a synthetic scene is rendered under the light"):
        run_heights(load_config(None, ["light=auto"]), tmp_path / "never", progress=False)
    with pytest.raises(ConfigError, match="the light is 'auto' here"):
        build_stage(load_config(None, ["light=auto", "video.path=clip.mp4"]))
    cfg_overrides = [f"video.path={tmp_path / 'clip' / 'frames'}", "light=auto",
                     f"video.pixel_size={1 / 64}", "video.camera.albedo=0.8",
                     "video.camera.ambient=0.1"]
    cfg = load_config(None, cfg_overrides)
    run = run_heights(cfg, tmp_path / "run", progress=False)
    light = read_json(run / "metrics.json")["summary"]["light"]
    assert light["tilt"] == light["slant"] == "estimated" and light["estimator"] == "classical"
    assert light["slant_deg"] == pytest.approx(35.0, abs=1.0)
    # the camera unknown: the classical slant needs the albedo, the network does not
    unknown = [f"video.path={tmp_path / 'clip' / 'frames'}", "light=auto",
               f"video.pixel_size={1 / 64}"]
    with pytest.raises(ConfigError, match="needs the camera's albedo"):
        run_heights(load_config(None, unknown), tmp_path / "never", progress=False)
    learned = load_config(None, [*unknown, "light.estimator=learned"])
    run = run_heights(learned, tmp_path / "learned", progress=False)
    light = read_json(run / "metrics.json")["summary"]["light"]
    assert light["tilt"] == light["slant"] == "estimated" and light["estimator"] == "learned"
    found = torch.tensor(Light(light["tilt_deg"], light["slant_deg"]).direction())
    truth = torch.tensor(Light(20.0, 35.0).direction())
    assert math.degrees(math.acos(float(found @ truth))) < 20  # measured: 14 deg
    # the camera given: the network's tilt, the slant from the mean brightness
    both = load_config(None, [*cfg_overrides, "light.estimator=learned"])
    run = run_heights(both, tmp_path / "both", progress=False)
    light = read_json(run / "metrics.json")["summary"]["light"]
    assert light["estimator"] == "learned (the slant from the mean brightness)"
    assert light["slant_deg"] == pytest.approx(35.0, abs=1.0)


def test_the_photometric_residual_ranks_the_stages_like_their_error():
    """On frames of gentle waves the residual orders the stages as the true error does, and
    Tsai-Shah's heights explain them no better than a flat surface."""
    from torchfluid.metrics import fit_heights
    from torchfluid.scenes import build_scene

    cfg = load_config(None, ["scene.resolution=64", "scene.frames=2"])
    scene = build_scene(cfg)
    truth = scene.heights()
    frames = scene.render(truth)
    residual, error = {}, {}
    for stage in ("lambert_fit", "pentland", "tsai_shah"):
        c = dataclasses.replace(cfg, heightfield=dataclasses.replace(cfg.heightfield, stage=stage))
        built = build_stage(c)
        with torch.no_grad():
            heights = built(frames)
        residual[stage] = float(photometric_fit(frames, heights, built.model).residual.mean())
        error[stage] = float((fit_heights(heights, truth).rmse / truth.std()).mean())
    assert sorted(residual, key=residual.get) == sorted(error, key=error.get)
    assert residual["tsai_shah"] >= FLAT_RESIDUAL > residual["pentland"]
    flat = photometric_fit(frames, torch.zeros_like(frames), built.model)
    assert float(flat.residual.mean()) == pytest.approx(1.0, abs=1e-6)


def test_srgb_frames_read_back_like_linear_ones_with_the_tone_curve_given():
    light = Light(45.0, 40.0)
    truth = periodic_waves()
    blur = kornia.filters.gaussian_blur2d  # noqa: F841  (the fields are smooth already)
    heights = {}
    for gamma in ("linear", "srgb"):
        model = ImageModel(light, PIXEL, ambient=0.05, gamma=gamma, brightness="mean")
        frames = frames_of(truth, light, gamma=gamma)
        heights[gamma] = pentland_sfs(model.reflectance(frames), light, plane=False)
    assert torch.allclose(heights["srgb"], heights["linear"], atol=1e-3)
    wrong = ImageModel(light, PIXEL, ambient=0.05, gamma="linear", brightness="mean")
    misread = pentland_sfs(wrong.reflectance(frames_of(truth, light, gamma="srgb")), light,
                           plane=False)
    assert (misread - heights["linear"]).abs().max() > 10 * 1e-3
