"""Stage registry, brightness handling, the Pentland and render-fit stages, accuracy metric."""

import dataclasses

import pytest
import torch

from torchfluid.config import load_config
from torchfluid.errors import ConfigError
from torchfluid.grid import surface_gradients
from torchfluid.heightfield import (
    CLASSICAL_STAGES,
    STAGES,
    HeightFieldStage,
    Pentland,
    build_stage,
    register_stage,
    stage_warnings,
)
from torchfluid.heightfield.lambert_fit import render_misfit
from torchfluid.imaging import ImageModel, Light, lambert_cosine
from torchfluid.metrics import fit_heights
from torchfluid.scenes import build_scene


def scene_chunk(kind, slant, res=32, frames=2):
    cfg = load_config(
        None,
        [
            f"scene.kind={kind}",
            f"scene.resolution={res}",
            f"scene.frames={frames}",
            f"light.slant_deg={slant}",
        ],
    )
    scene = build_scene(cfg)
    truth = scene.heights()
    return cfg, scene.render(truth), truth


def test_registry_and_config_choices():
    assert {"tsai_shah", "pentland", "lambert_fit", "learned"} <= set(STAGES)
    assert "learned" not in CLASSICAL_STAGES
    with pytest.raises(ConfigError, match="heightfield.stage = 'nope' is not a registered stage"):
        build_stage(load_config(None, ["heightfield.stage=nope"]))

    class Zero(HeightFieldStage):
        def estimate(self, frames):
            return torch.zeros_like(frames)

    @register_stage("zero_test", classical=False)
    def build(cfg):
        return Zero(pixel_size=0.01)

    try:
        cfg = load_config(None, ["heightfield.stage=zero_test"])
        assert build_stage(cfg)(torch.rand(1, 1, 4, 4)).abs().max() == 0
    finally:
        STAGES.pop("zero_test")


def test_stages_are_built_with_the_configs_image_model():
    auto_scene = load_config(None)
    auto_video = load_config(None, ["video.path=x.mp4"])
    assert build_stage(auto_scene).model.brightness == "shading"
    assert build_stage(auto_video).model.brightness == "mean"
    for name in ("tsai_shah", "pentland", "lambert_fit"):
        cfg = load_config(None, [f"heightfield.stage={name}", "heightfield.height_scale=2"])
        stage = build_stage(cfg)
        assert stage.model == ImageModel.from_config(cfg) and stage.height_scale == 2.0
        assert stage.pixel_size == stage.model.pixel_size
    with pytest.raises(TypeError, match="model must be an ImageModel, got Light"):
        Pentland(Light(45.0, 30.0))
    with pytest.raises(ConfigError, match="heightfield.brightness = 'dark' is not accepted"):
        load_config(None, ["heightfield.brightness=dark"])


@pytest.mark.parametrize("kind", ["gentle_waves", "slight_waves"])
@pytest.mark.slow
def test_pentland_and_lambert_fit_recover_waves_at_oblique_light(kind):
    cfg, frames, truth = scene_chunk(kind, 45.0, res=64)
    results = {}
    for name in ("pentland", "lambert_fit", "tsai_shah"):
        cfg = dataclasses.replace(cfg, heightfield=dataclasses.replace(cfg.heightfield, stage=name))
        with torch.no_grad():
            results[name] = fit_heights(build_stage(cfg)(frames), truth).corr.mean().item()
    assert results["pentland"] > 0.85
    assert results["lambert_fit"] > results["pentland"] - 0.01
    assert results["tsai_shah"] < results["pentland"]


def test_pentlands_auto_weight_reads_a_patch_alike_at_every_pixel_count():
    """The same 1 m patch of gentle_waves at 128 and 256 px: the auto weight damps its waves
    alike (the heights' scale within 2 %), where the 128 px weight of 0.002 fixed reads the
    256 px frames at 0.73 of the 128 px scale (and a 512 px patch at 0.38)."""
    gains = {}
    for res in (128, 256):
        cfg, frames, truth = scene_chunk("gentle_waves", 45.0, res=res, frames=1)
        for weight in ("auto", 0.002):
            stage = build_stage(dataclasses.replace(
                cfg, heightfield=dataclasses.replace(cfg.heightfield, stage="pentland",
                                                     regularization=weight)))
            z = stage(frames)
            gains[res, weight] = float((z * truth).sum() / (truth * truth).sum())
    assert gains[128, "auto"] == gains[128, 0.002]
    assert gains[256, "auto"] == pytest.approx(gains[128, "auto"], rel=0.02)
    assert 0.75 < gains[256, "auto"] < 1.0
    assert gains[256, 0.002] < 0.8 * gains[256, "auto"]


def test_fit_heights_scale_offset_and_sign():
    truth = torch.randn(2, 1, 8, 8)
    f = fit_heights(3 * truth - 2, truth)
    assert f.rmse.max() < 1e-5 and (f.corr > 0.9999).all() and f.scale[0] == pytest.approx(1 / 3)
    flipped = fit_heights(-truth, truth)
    assert (flipped.scale == 0).all() and (flipped.corr < -0.999).all()
    torch.testing.assert_close(flipped.rmse, flipped.truth_std)
    with pytest.raises(ValueError, match="same"):
        fit_heights(truth, truth[:1])


@pytest.mark.parametrize(("fit_start", "periodic"), [
    ("pentland", True),
    ("learned", True),
    ("learned", False),  # walls: the learned start gets the mean slope's plane
])
def test_the_render_fits_heights_of_a_frame_do_not_depend_on_its_chunk(fit_start, periodic):
    """Bit for bit: the fit does not converge in the directions the image cannot see, so a
    rounding of its start that depends on the batch (a convolution's) would move its heights by
    about 1 % of their std."""
    cfg, frames, _ = scene_chunk("gentle_waves", 45.0, frames=3)
    cfg = dataclasses.replace(
        cfg, sph=dataclasses.replace(cfg.sph, periodic=periodic),
        heightfield=dataclasses.replace(cfg.heightfield, stage="lambert_fit", fit_start=fit_start),
    )
    stage = build_stage(cfg)
    together = stage(frames)
    alone = torch.cat([stage(frames[k : k + 1]) for k in range(3)])
    assert torch.equal(together, alone)


def test_the_learned_stage_frame_by_frame_gives_its_batched_heights_without_a_graph():
    cfg, frames, _ = scene_chunk("gentle_waves", 45.0, frames=3)
    stage = build_stage(dataclasses.replace(
        cfg, heightfield=dataclasses.replace(cfg.heightfield, stage="learned")))
    batched = stage(frames)
    stage.frame_by_frame = True
    each = stage(frames)
    assert not batched.requires_grad and not each.requires_grad
    torch.testing.assert_close(each, batched, rtol=0, atol=1e-5 * float(batched.std()))
    assert torch.equal(each[1:], torch.cat([stage(frames[k : k + 1]) for k in (1, 2)]))


@pytest.mark.parametrize("shape", [(2, 2), (2, 7), (6, 5)])
def test_the_render_fits_closed_form_gradient_is_autograds(shape):
    torch.manual_seed(0)
    z = torch.randn(2, 1, *shape, dtype=torch.float64, requires_grad=True)
    target = torch.rand_like(z)
    light = Light(200.0, 35.0)
    loss, grad = render_misfit(z.detach(), target, light, smoothness=0.3)
    dx, dy = surface_gradients(z, 1.0)
    expected = ((lambert_cosine(dx, dy, light) - target) ** 2).sum() + 0.3 * (dx**2 + dy**2).sum()
    torch.testing.assert_close(loss, expected.detach(), rtol=1e-12, atol=0)
    torch.testing.assert_close(grad, torch.autograd.grad(expected, z)[0], rtol=1e-12, atol=1e-12)


@pytest.mark.cuda
@pytest.mark.parametrize("name", ["pentland", "lambert_fit"])
def test_stages_on_cuda(name):
    cfg, frames, truth = scene_chunk("gentle_waves", 45.0)
    cfg = dataclasses.replace(cfg, heightfield=dataclasses.replace(cfg.heightfield, stage=name))
    cpu = build_stage(cfg)(frames)
    gpu = build_stage(cfg, "cuda")(frames.cuda())
    assert gpu.device.type == "cuda"
    assert fit_heights(gpu.cpu(), cpu).corr.min() > 0.99


@pytest.mark.parametrize("stage", ["tsai_shah", "pentland", "lambert_fit"])
def test_a_near_overhead_light_is_warned_about_for_every_lambertian_stage(stage):
    overhead = load_config(None, [f"heightfield.stage={stage}", "light.slant_deg=2.5"])
    (warning,) = stage_warnings(overhead)
    assert "light.slant_deg = 2.5" in warning and stage in warning and "overhead" in warning
    assert stage_warnings(load_config(None, [f"heightfield.stage={stage}",
                                             "light.slant_deg=3.0"])) == []


def test_shading_reflectance_is_clipped_at_one_and_the_excess_reported():
    from torchfluid.heightfield.stage import ShadingStage

    class Flat(ShadingStage):
        def estimate(self, frames):
            return torch.zeros_like(frames)

    frames = torch.full((2, 1, 4, 4), 0.5)
    frames[0, 0, 0, :2] = 0.95  # (0.95 - 0.1) / 0.8 > 1: brighter than Lambertian
    model = ImageModel(Light(0.0, 45.0), 0.01, albedo=0.8, ambient=0.1, brightness="shading")
    stage = Flat(model)
    assert float(stage.model.reflectance(frames).max()) == 1.0
    assert stage.overbright_fraction(frames).tolist() == [2 / 16, 0.0]
    mean_mode = Flat(ImageModel(Light(0.0, 45.0), 0.01, brightness="mean"))
    assert mean_mode.overbright_fraction(frames).tolist() == [0.0, 0.0]  # nothing clipped
