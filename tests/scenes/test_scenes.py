"""Analytic scenes: shapes, zero mean, point sampling, dispersion, registry, synth output."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from torchfluid.config import load_config
from torchfluid.errors import ConfigError
from torchfluid.grid import pixel_centers, pixel_grid, sample_grid, surface_gradients
from torchfluid.imaging import ImageModel, Light, lambert_cosine
from torchfluid.io.video import read_frames
from torchfluid.render.lambert import LambertRenderer
from torchfluid.scenes import (
    LAZY_SCENES,
    SCENES,
    AnalyticScene,
    build_scene,
    register_scene,
    write_scene,
)
from torchfluid.scenes.analytic import GRAVITY, WaveTrains

CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"

KINDS = ["gentle_waves", "slight_waves", "fountain", "surge"]


def tiny(kind, *extra):
    return load_config(
        None, [f"scene.kind={kind}", "scene.resolution=16", "scene.frames=4", *extra]
    )


@pytest.mark.parametrize("kind", KINDS)
def test_heights_shape_zero_mean_and_point_sampling(kind):
    scene = build_scene(tiny(kind))
    h = scene.heights()
    assert h.shape == (4, 1, 16, 16) and h.dtype == torch.float32
    assert h.abs().max() > 1e-4, "the scene must have waves"
    assert h.mean(dim=(1, 2, 3)).abs().max() < 1e-7
    # height_at at the pixel centres equals the grid, at every frame time
    x, y = scene.pixel_centers(dtype=torch.float64)
    Y, X = torch.meshgrid(y, x, indexing="ij")
    for k, t in enumerate(scene.times()):
        torch.testing.assert_close(scene.height_at(X, Y, float(t)).float(), h[k, 0])
    # and a tensor of per-point times works too
    t = scene.times()[[0, 3]].view(2, 1, 1).expand(2, 16, 16)
    both = scene.height_at(X.expand(2, 16, 16), Y.expand(2, 16, 16), t)
    torch.testing.assert_close(both.float(), h[[0, 3], 0])


def test_same_seed_same_scene_other_seed_other_scene():
    a = build_scene(tiny("slight_waves")).heights()
    b = build_scene(tiny("slight_waves")).heights()
    c = build_scene(tiny("slight_waves", "scene.seed=1")).heights()
    assert torch.equal(a, b) and not torch.allclose(a, c)


def test_deep_water_dispersion():
    lam = 0.25
    k = 2 * math.pi / lam
    wave = WaveTrains.from_waves([lam], [0.3], [0.01], [0.0])
    period = 2 * math.pi / math.sqrt(GRAVITY * k)
    x = torch.linspace(0, 1, 50, dtype=torch.float64)
    y = torch.zeros_like(x)
    t0, t1 = torch.tensor(0.1, dtype=torch.float64), torch.tensor(0.1 + period, dtype=torch.float64)
    torch.testing.assert_close(wave(x, y, t0), wave(x, y, t1))
    # the crest moves at the phase speed sqrt(g / k) along its direction
    c = math.sqrt(GRAVITY / k)
    dt = 0.01
    shift = torch.tensor(c * dt, dtype=torch.float64)
    torch.testing.assert_close(
        wave(x + shift * math.cos(0.3), y + shift * math.sin(0.3), t0 + dt), wave(x, y, t0)
    )


def test_pixel_grid_convention_and_sampling():
    x, y = pixel_centers(2, 4, 0.25)
    assert x.tolist() == [0.125, 0.375, 0.625, 0.875] and y.tolist() == [0.125, 0.375]
    X, Y = pixel_grid(2, 4, 0.25)
    assert torch.equal(X[1], x) and torch.equal(Y[:, 3], y)
    field = torch.arange(8.0).view(1, 1, 2, 4)  # value = 4 * row + column
    got = sample_grid(
        field, torch.tensor([0.125, 0.5, 0.875]), torch.tensor([0.125, 0.25, 0.375]), 0.25
    )
    torch.testing.assert_close(got, torch.tensor([[0.0, 3.5, 7.0]]))


def test_a_scene_renders_with_its_image_model_and_reads_back_its_shading():
    scene = build_scene(tiny("gentle_waves", "scene.shading.quantize=false"))
    model = scene.image_model
    assert model == ImageModel.from_shading(scene.light, scene.shading, scene.pixel_size)
    truth = scene.heights(dtype=torch.float64)
    frames = scene.render(truth)
    assert torch.equal(frames, LambertRenderer(model)(truth))
    cosine = lambert_cosine(*surface_gradients(truth, scene.pixel_size), scene.light)
    torch.testing.assert_close(model.reflectance(frames), cosine)


def test_register_scene_and_missing_lazy_kind(monkeypatch):
    @register_scene("flat_test")
    def flat(cfg):
        s = cfg.scene
        return AnalyticScene(
            lambda x, y, t: 0 * x * t,
            name="flat_test",
            extent=s.extent,
            resolution=s.resolution,
            frames=s.frames,
            fps=s.fps,
            light=Light.from_config(cfg.light),
            shading=s.shading,
        )

    try:
        assert build_scene(tiny("flat_test")).heights().abs().max() == 0
    finally:
        SCENES.pop("flat_test")
    with pytest.raises(ConfigError, match="scene.kind = 'flat_test' is not a registered scene"):
        build_scene(tiny("flat_test"))
    # a lazily imported kind whose module is not there is a clear user error
    monkeypatch.setitem(LAZY_SCENES, "lazy_test", "torchfluid.scenes.no_such_module")
    with pytest.raises(ConfigError, match="scene.kind = 'lazy_test' is not a registered scene"):
        build_scene(tiny("lazy_test"))


def test_write_scene_outputs(tmp_path):
    cfg = tiny("fountain", "scene.frames=3", "light.slant_deg=30")
    write_scene(cfg, tmp_path)
    gt = np.load(tmp_path / "ground_truth.npz")
    assert gt["heights"].shape == (3, 1, 16, 16)
    assert float(gt["pixel_size"]) == 1 / 16 and float(gt["fps"]) == 25.0
    assert float(gt["light_slant_deg"]) == 30.0 and str(gt["kind"]) == "fountain"
    np.testing.assert_allclose(gt["x"], (np.arange(16) + 0.5) / 16)
    video = read_frames(tmp_path / "video.mp4")
    pngs = read_frames(tmp_path / "frames")
    assert video.shape == pngs.shape == (3, 1, 16, 16)
    scene = build_scene(cfg)
    torch.testing.assert_close(pngs, scene.render(scene.heights()), atol=1 / 255 + 1e-6, rtol=0)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "config.yaml",
        "frames",
        "ground_truth.npz",
        "video.mp4",
    ]


@pytest.mark.slow
def test_sph_tank_twin_is_exact_without_jitter_and_drifts_with_it():
    from torchfluid.config import load_config
    from torchfluid.scenes.sph_tank import SphTankScene

    cfg = load_config(CONFIG_DIR / "sph_tank.yaml", [
        "scene.frames=3", "scene.resolution=16", "scene.tank.spacing=0.06",
        "guidance.settle_time=0.05",
    ])
    scene = SphTankScene(cfg)
    assert max(scene.twin_depth_rmse(0.0)) < 1e-6  # deterministic, up to summation order
    jittered = scene.twin_depth_rmse(1e-3)
    assert jittered[0] == pytest.approx(1e-3, rel=0.1)  # the jitter itself, Gaussian per axis
    assert all(e > 0 for e in jittered)


@pytest.mark.parametrize("spacing, matching", [(0.06, "index"), (0.09, "material")])
@pytest.mark.slow
def test_sph_tank_reconstruction_at_any_spacing(tmp_path, spacing, matching):
    """At the tank's spacing Eq. 7 matches particles by index; at another, by material point."""
    from torchfluid.run import reconstruct
    from torchfluid.runtime import read_json

    cfg = load_config(CONFIG_DIR / "sph_tank.yaml", [
        "scene.frames=3", "scene.resolution=16", "scene.tank.spacing=0.06",
        f"fluid.spacing={spacing}", "guidance.settle_time=0.05", "output.render_video=false",
        "output.image_every=0",
    ])
    metrics = read_json(reconstruct(cfg, tmp_path / "run", progress=False) / "metrics.json")
    rows = metrics["frames"]
    assert [r["depth_matching"] for r in rows] == [matching] * 3
    assert metrics["summary"]["depth_matching"] == matching
    assert rows[0]["depth_rmse_static"] == pytest.approx(0.0, abs=1e-6)  # frame 0: truth at rest
    assert all(0 <= r["depth_rmse"] < 0.05 for r in rows)


def test_sph_tank_needs_its_spacing_when_the_fluid_is_auto():
    from torchfluid.scenes.sph_tank import SphTankScene

    cfg = load_config(CONFIG_DIR / "sph_tank.yaml", ["scene.tank.spacing=0"])
    with pytest.raises(ConfigError, match="scene.tank.spacing"):
        SphTankScene(cfg)


def test_sph_tank_fluid_can_differ_from_the_model():
    """scene.tank.*: the truth's own spacing and viscosity (model error studies)."""
    from torchfluid.scenes.sph_tank import SphTankScene

    cfg = load_config(CONFIG_DIR / "sph_tank.yaml", [
        "scene.tank.spacing=0.06", "scene.tank.viscosity=0.5", "fluid.spacing=0.04",
    ])
    scene = SphTankScene(cfg)
    assert scene.block.spacing == pytest.approx(0.06)
    assert scene.cfg.sph.viscosity == 0.5 and cfg.sph.viscosity == 0.2
    default = SphTankScene(load_config(CONFIG_DIR / "sph_tank.yaml", ["scene.tank.spacing=0.06"]))
    assert default.cfg.sph.viscosity == cfg.sph.viscosity  # -1: the model's own


def test_sph_tank_sound_speed_holds_the_truth_when_the_model_softens():
    """scene.tank.sound_speed fixes the truth's speed of sound while sph.v_max softens the
    model's; 0 leaves the truth at the model's (ten times sph.v_max)."""
    from torchfluid.guidance.fluid import make_solver
    from torchfluid.pipeline import Reconstructor
    from torchfluid.scenes.sph_tank import SphTankScene

    def speeds(*sets):
        sized = ["scene.resolution=32", "fluid.spacing=0.06", "fluid.depth=0.18"]
        cfg = load_config(CONFIG_DIR / "sph_tank.yaml", [*sized, *sets])
        scene = SphTankScene(cfg)
        rec = Reconstructor(cfg, (32, 32), cfg.scene.extent / 32, cfg.scene.fps,
                            torch.device("cpu"))
        truth = make_solver(scene.block, scene.cfg, torch.device("cpu"))
        return truth.sound_speed, rec.solver.sound_speed

    assert speeds("sph.v_max=1") == pytest.approx((10.0, 10.0))
    assert speeds("sph.v_max=1", "scene.tank.sound_speed=18") == pytest.approx((18.0, 10.0))


def test_sph_tank_truth_keeps_the_fall_speed_while_the_guided_model_softens():
    """The sloshing truth, a free fluid, takes 10 sqrt(2 g H); a run's guided model measures
    its input surface and takes 10 sqrt(g H) (the slosh moves far slower than sqrt(g H))."""
    from torchfluid.guidance.fluid import make_solver
    from torchfluid.io.source import open_source
    from torchfluid.pipeline import Reconstructor
    from torchfluid.scenes.sph_tank import SphTankScene

    cfg = load_config(CONFIG_DIR / "sph_tank.yaml", [
        "scene.resolution=16", "scene.frames=3", "scene.tank.spacing=0.1", "fluid.spacing=0.1",
        "scene.tank.shake_time=0.02"])
    scene = SphTankScene(cfg)
    depth, g = scene.block.depth, cfg.sph.gravity
    truth = make_solver(scene.block, scene.cfg, torch.device("cpu"))
    assert truth.sound_speed == pytest.approx(10 * math.sqrt(2 * g * depth))
    source = open_source(cfg)
    first = next(source.chunks(cfg.video.chunk_size, torch.device("cpu")))
    rec, _ = Reconstructor.for_input(cfg, source.info, first.frames, torch.device("cpu"))
    assert 0 < rec.block.flow_speed < math.sqrt(g * rec.block.depth)
    assert rec.solver.sound_speed == pytest.approx(10 * math.sqrt(g * rec.block.depth))
