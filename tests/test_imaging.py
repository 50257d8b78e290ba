"""The image model: the config's camera, reflectance in each brightness mode, checks."""

import math

import pytest
import torch

from torchfluid.config import ShadingConfig, load_config
from torchfluid.errors import ConfigError
from torchfluid.grid import surface_gradients
from torchfluid.imaging import (
    OVERBRIGHT_REFLECTANCE,
    ImageModel,
    Light,
    brightness_mode,
    decode_tone,
    encode_tone,
    input_pixel_size,
    lambert_cosine,
)


def test_from_config_is_the_camera_the_stages_assume():
    cfg = load_config(
        None,
        ["scene.resolution=64", "scene.extent=0.5", "scene.shading.albedo=0.7",
         "scene.shading.ambient=0.05", "scene.shading.specular=0.3", "light.tilt_deg=10",
         "light.slant_deg=40"],
    )
    model = ImageModel.from_config(cfg)
    assert model == ImageModel(
        Light(10.0, 40.0), 0.5 / 64, albedo=0.7, ambient=0.05, brightness="shading"
    )
    assert model.specular == 0.0 and not model.quantize and model.gamma == 1.0
    video = load_config(None, ["video.path=a.mp4", "video.pixel_size=0.002"])
    assert ImageModel.from_config(video).brightness == brightness_mode(video) == "mean"
    assert ImageModel.from_config(video).pixel_size == input_pixel_size(video) == 0.002
    for mode in ("shading", "mean", "raw"):
        cfg = load_config(None, [f"heightfield.brightness={mode}", "video.path=a.mp4",
                                 "video.camera.albedo=0.6"])
        assert ImageModel.from_config(cfg).brightness == mode


def test_a_videos_camera_comes_from_video_camera():
    cfg = load_config(None, ["video.path=a.mp4", "video.camera.albedo=0.6",
                             "video.camera.ambient=0.05", "video.camera.gamma=srgb",
                             "video.camera.exposure=1.5", "scene.shading.ambient=0.3"])
    model = ImageModel.from_config(cfg)
    assert model.brightness == "shading" and model.absolute
    assert (model.albedo, model.ambient, model.gamma, model.exposure) == (0.6, 0.05, "srgb", 1.5)
    auto = ImageModel.from_config(load_config(None, ["video.path=a.mp4"]))
    assert auto.brightness == "mean" and not auto.absolute and auto.ambient == 0.0
    with pytest.raises(ConfigError, match="set video.camera.albedo"):
        ImageModel.from_config(load_config(None, ["video.path=a.mp4",
                                                  "heightfield.brightness=shading"]))


def test_mean_brightness_subtracts_the_ambient_and_reads_the_albedo_per_frame():
    """I = albedo R + ambient with an unknown albedo: ``mean`` recovers R up to the frame's mean
    slope, whatever the albedo."""
    light = Light(30.0, 40.0)
    truth = 0.0003 * torch.randn(2, 1, 32, 32, generator=torch.Generator().manual_seed(0))
    truth = truth - truth.mean(dim=(-2, -1), keepdim=True)
    cosine = lambert_cosine(*surface_gradients(truth, 0.01), light)
    frames = torch.cat([0.5 * cosine[:1], 0.8 * cosine[1:]]) + 0.05
    model = ImageModel(light, 0.01, ambient=0.05, brightness="mean")
    albedo = model.frame_albedo(frames)
    assert albedo.tolist() == pytest.approx([0.5, 0.8], rel=2e-3)  # mean R ~ cos(slant)
    r = model.reflectance(frames)
    assert torch.allclose(r - r.mean(dim=(-2, -1), keepdim=True),
                          cosine - cosine.mean(dim=(-2, -1), keepdim=True), atol=2e-3)


def test_from_shading_is_the_scene_camera():
    shading = ShadingConfig(albedo=0.6, ambient=0.2, specular=0.1, shininess=20.0,
                            noise_std=0.01, quantize=False)
    model = ImageModel.from_shading(Light(0.0, 30.0), shading, 0.01)
    assert (model.albedo, model.ambient, model.specular, model.shininess) == (0.6, 0.2, 0.1, 20.0)
    assert (model.noise_std, model.quantize, model.brightness) == (0.01, False, "shading")


def test_reflectance_in_each_brightness_mode():
    light = Light(45.0, 30.0)
    img = torch.full((1, 1, 4, 4), 0.5)
    shading = ImageModel(light, 0.01, albedo=0.8, ambient=0.1, brightness="shading")
    torch.testing.assert_close(shading.reflectance(img), torch.full_like(img, 0.5))
    mean = ImageModel(light, 0.01, brightness="mean")
    torch.testing.assert_close(mean.reflectance(img), torch.full_like(img, 3**0.5 / 2))
    assert ImageModel(light, 0.01).reflectance(img) is img  # raw, linear: the frames themselves
    gamma = ImageModel(light, 0.01, gamma=2.0)
    torch.testing.assert_close(gamma.reflectance(img), torch.full_like(img, 0.25))
    gamma_mean = ImageModel(light, 0.01, gamma=2.0, brightness="mean")
    ramp = torch.linspace(0.1, 0.9, 16).view(1, 1, 4, 4)
    lin = ramp**2
    torch.testing.assert_close(
        gamma_mean.reflectance(ramp), lin * math.cos(light.slant) / lin.mean()
    )


def test_shading_reflectance_is_clipped_at_one_and_the_excess_reported():
    frames = torch.full((2, 1, 4, 4), 0.5)
    frames[0, 0, 0, :2] = 0.95  # (0.95 - 0.1) / 0.8 > 1: brighter than Lambertian
    model = ImageModel(Light(0.0, 45.0), 0.01, albedo=0.8, ambient=0.1, brightness="shading")
    assert float(model.reflectance(frames).max()) == 1.0
    assert model.overbright_fraction(frames).tolist() == [2 / 16, 0.0]
    frames[0, 0, 0, :2] = 0.1 + 0.8 * OVERBRIGHT_REFLECTANCE * 0.999  # within the margin
    assert model.overbright_fraction(frames).tolist() == [0.0, 0.0]
    mean_mode = ImageModel(Light(0.0, 45.0), 0.01, brightness="mean")
    assert mean_mode.overbright_fraction(frames).tolist() == [0.0, 0.0]
    frames[1, 0, 1, :4] = 1.0  # clipped by the sensor: counted in every mode
    assert mean_mode.overbright_fraction(frames).tolist() == [0.0, 4 / 16]
    assert model.overbright_fraction(frames).tolist() == [0.0, 4 / 16]


def test_checks_name_what_is_wrong():
    with pytest.raises(ValueError, match="brightness mode must be one of"):
        ImageModel(Light(), 0.01, brightness="auto")
    with pytest.raises(TypeError, match="light must be a Light, got tuple"):
        ImageModel((45.0, 30.0), 0.01)
    with pytest.raises(ValueError, match=r"gamma must be one of \('linear', 'srgb'\) or a number"):
        ImageModel(Light(), 0.01, gamma=0.0)
    with pytest.raises(ValueError, match="pixel_size, shininess and exposure must be > 0"):
        ImageModel(Light(), 0.01, exposure=0.0)
    with pytest.raises(ValueError, match="albedo, ambient, specular and noise_std must be >= 0"):
        ImageModel(Light(), 0.01, ambient=-0.1)
    with pytest.raises(ValueError, match="albedo must be > 0"):
        ImageModel(Light(), 0.01, albedo=0.0, brightness="shading").reflectance(
            torch.zeros(1, 1, 2, 2)
        )
    with pytest.raises(ValueError, match=r"\(T, 1, H, W\), got \(4, 4\)"):
        ImageModel(Light(), 0.01).reflectance(torch.zeros(4, 4))
    with pytest.raises(ValueError, match="slant_deg must be in"):
        Light(0.0, 90.0)


@pytest.mark.parametrize("gamma", ["srgb", 2.2, "linear"])
def test_the_tone_curve_round_trips(gamma):
    x = torch.linspace(0, 1, 101)
    assert torch.allclose(decode_tone(encode_tone(x, gamma), gamma), x, atol=1e-6)
    if gamma == "srgb":  # the standard's own numbers: linear 0.5 is stored as 0.7354
        assert float(encode_tone(torch.tensor(0.5), "srgb")) == pytest.approx(0.7354, abs=1e-4)
