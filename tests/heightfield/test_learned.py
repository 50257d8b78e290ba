"""The learned stage: checkpoints (save, load weights-only, what they were trained on), bad input
(one line, exit 2), the U-Net's exact symmetries and Wiener start, the light estimate, the shipped
checkpoint (the default) and the render fit started from it."""

import math

import numpy as np
import pytest
import torch

from torchfluid.cli import main
from torchfluid.config import load_config
from torchfluid.errors import UserError
from torchfluid.heightfield import (
    DEFAULT_CHECKPOINT,
    LearnedStage,
    SFSUNet,
    TinyHeightNet,
    build_stage,
    light_angle_deg,
    load_learned_checkpoint,
    read_learned_checkpoint,
    save_learned_checkpoint,
)
from torchfluid.heightfield.learned import (
    CHECKPOINT_FORMAT,
    crest_side,
    estimate_light_learned,
    temporal_windows,
)
from torchfluid.heightfield.light_estimate import frame_skewness
from torchfluid.heightfield.sfs_net import LightEstimate, apply_flips, wiener_heights
from torchfluid.imaging import ImageModel, Light
from torchfluid.metrics import fit_heights
from torchfluid.render.lambert import render_lambert
from torchfluid.scenes import build_scene
from torchfluid.scenes.families import sample_field
from torchfluid.train.data import Camera, render

LIGHT = torch.tensor([[0.5, 0.5, math.sqrt(0.5)]])


def test_round_trip_through_the_config(tmp_path):
    torch.manual_seed(0)
    net = TinyHeightNet(channels=4, layers=3)
    path = save_learned_checkpoint(
        tmp_path / "net.pt", net, "tiny_conv", {"channels": 4, "layers": 3},
        trained_on={"steps": 3, "families": ["swell"]},
    )
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == CHECKPOINT_FORMAT
    assert raw["arch"] == "tiny_conv" and raw["arch_kwargs"] == {"channels": 4, "layers": 3}
    assert read_learned_checkpoint(path).trained_on == {"steps": 3, "families": ["swell"]}
    cfg = load_config(
        None, ["heightfield.stage=learned", f"heightfield.checkpoint={path}", "scene.resolution=16"]
    )
    stage = build_stage(cfg)
    assert isinstance(stage, LearnedStage) and stage.trained_on["steps"] == 3
    frames = torch.rand(2, 1, 16, 16)
    with torch.no_grad():
        z = net(frames) / 16
        expected = z - z.mean(dim=(2, 3), keepdim=True)
        torch.testing.assert_close(stage(frames), expected)
    assert stage.light_estimate is None  # this network does not estimate the light


def _bad_checkpoints(tmp_path):
    """name -> (file, the one line it must give)."""
    out = {}
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    out["corrupt"] = (junk, "junk.pt is not a loadable checkpoint")
    save_learned_checkpoint(tmp_path / "n.pt", TinyHeightNet(4, 3), "tiny_conv",
                            {"channels": 4, "layers": 3})
    good = torch.load(tmp_path / "n.pt", weights_only=True)
    torch.save({**good, "format": "torchfluid.train/1"}, tmp_path / "fmt.pt")
    out["format"] = (tmp_path / "fmt.pt",
                     "has checkpoint format 'torchfluid.train/1', not 'torchfluid.learned/1'")
    torch.save({**good, "arch": "resnet9000"}, tmp_path / "arch.pt")
    out["arch"] = (tmp_path / "arch.pt", "unknown architecture 'resnet9000'; registered: sfs_unet,"
                   " tiny_conv")
    torch.save({**good, "arch": ["tiny_conv"]}, tmp_path / "arch_list.pt")
    out["arch list"] = (tmp_path / "arch_list.pt", "arch_list.pt: unknown architecture")
    state = dict(good["state_dict"])
    state["net.0.weight"] = torch.zeros(4, 1, 5, 5)
    torch.save({**good, "state_dict": state}, tmp_path / "shape.pt")
    out["shapes"] = (tmp_path / "shape.pt", "weights do not fit architecture 'tiny_conv'")
    torch.save({**good, "arch_kwargs": {"channels": 8, "layers": 3}}, tmp_path / "kw.pt")
    out["kwargs"] = (tmp_path / "kw.pt", "weights do not fit architecture 'tiny_conv'")
    torch.save({"weights": {}}, tmp_path / "keys.pt")
    out["keys"] = (tmp_path / "keys.pt", "expected a dict with keys arch, arch_kwargs")
    out["missing"] = (tmp_path / "none.pt", "learned-stage checkpoint not found")
    state = {k: torch.full_like(v, float("nan")) for k, v in good["state_dict"].items()}
    torch.save({**good, "state_dict": state}, tmp_path / "nan.pt")
    out["non-finite"] = (tmp_path / "nan.pt", "hold NaN or inf (first: net.0.weight): the "
                         "training that wrote it diverged")
    return out


def test_bad_checkpoints_are_user_errors(tmp_path):
    for _name, (path, message) in _bad_checkpoints(tmp_path).items():
        with pytest.raises(UserError, match=message.replace("(", r"\(").replace(")", r"\)")):
            load_learned_checkpoint(path)
    with pytest.raises(ValueError, match="plain types"):
        save_learned_checkpoint(
            tmp_path / "x.pt", TinyHeightNet(), "tiny_conv", {"channels": torch.tensor(4)}
        )


@pytest.mark.slow
def test_bad_checkpoints_end_in_one_line_and_exit_2(tmp_path, capsys):
    for name, (path, message) in _bad_checkpoints(tmp_path).items():
        code = main(["heights", "configs/gentle_waves.yaml", "--out", str(tmp_path / name),
                     "--set", "scene.resolution=16", "scene.frames=2", "heightfield.stage=learned",
                     f"heightfield.checkpoint={path}"])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2, name
        assert len(err) == 1 and err[0].startswith("torchfluid: error: ") and message in err[0]
        assert not (tmp_path / name).exists()


def test_a_network_of_the_wrong_output_shape_is_a_user_error():
    class Half(torch.nn.Module):
        def forward(self, frames):
            return frames[..., ::2]

    stage = LearnedStage(Half(), 0.01)
    with pytest.raises(UserError, match=r"returned \(1, 1, 8, 4\) for frames \(1, 1, 8, 8\)"):
        stage(torch.rand(1, 1, 8, 8))
    with pytest.raises(ValueError, match="frames must have shape"):
        stage(torch.rand(1, 2, 8, 8))


def test_the_untrained_unet_is_the_wiener_inverse_at_any_size():
    torch.manual_seed(0)
    net = SFSUNet(widths=(4, 8, 8)).eval()
    for h, w in ((20, 36), (33, 17)):
        frames = torch.rand(1, 1, h, w) * 0.5 + 0.2
        x = frames / frames.mean() - 1
        with torch.no_grad():
            z = net.heights(frames, LIGHT)
        torch.testing.assert_close(z, wiener_heights(x, LIGHT, net.prior_eps, net.prior_pad))


def test_the_unet_keeps_the_renderers_mirror_symmetries():
    """Mirroring the frame in x (y) and the light's x (y) component mirrors the heights: the
    network sees every tilt as one in [0, 90] deg."""
    torch.manual_seed(1)
    net = SFSUNet(widths=(4, 8)).eval()
    for p in net.parameters():
        torch.nn.init.normal_(p, std=0.05)
    frames = torch.rand(1, 1, 24, 24)
    with torch.no_grad():
        z = net.heights(frames, LIGHT)
        for fx, fy in ((True, False), (False, True), (True, True)):
            sign = torch.tensor([-1.0 if fx else 1.0, -1.0 if fy else 1.0, 1.0])
            flip = torch.tensor([fx]), torch.tensor([fy])
            mirrored = net.heights(apply_flips(frames, *flip), LIGHT * sign)
            torch.testing.assert_close(mirrored, apply_flips(z, *flip))


def test_the_image_of_a_light_and_of_its_opposite():
    """z under (lx, ly, lz) renders as -z under (-lx, -ly, lz): why the sign of the tilt needs
    the waves' shape (crests sharper than troughs)."""
    z = 0.003 * torch.randn(1, 1, 16, 16)
    a = ImageModel(Light(30.0, 40.0), 0.01, albedo=0.8, ambient=0.1, specular=0.3)
    b = ImageModel(Light(210.0, 40.0), 0.01, albedo=0.8, ambient=0.1, specular=0.3)
    torch.testing.assert_close(render_lambert(z, a), render_lambert(-z, b))


def test_temporal_windows_and_a_multi_frame_network():
    frames = torch.rand(4, 1, 16, 16)
    windows = temporal_windows(frames, 3)
    assert windows.shape == (4, 3, 16, 16)
    assert torch.equal(windows[0, 0], frames[0, 0]) and torch.equal(windows[2, 2], frames[3, 0])
    net = SFSUNet(widths=(4, 8), frames=3).eval()
    stage = LearnedStage(net, 0.01, light=Light(45.0, 45.0))
    with torch.no_grad():
        assert stage(frames).shape == (4, 1, 16, 16)
    with pytest.raises(ValueError, match="takes 3 frames at once, got 1"):
        net.heights(frames, LIGHT.expand(4, 3))


def test_light_estimate_given_and_estimated():
    net = SFSUNet(widths=(4, 8), light_width=4).eval()
    frames = torch.rand(3, 1, 16, 16)
    given = LearnedStage(net, 0.01, light=Light(45.0, 45.0))
    estimated = LearnedStage(net, 0.01, light_input="estimate")
    with torch.no_grad():
        given(frames)
        z = estimated(frames)
    assert given.light_estimate is None  # the light is given, not estimated
    # one estimate for the chunk (a video's light does not change), the one the heights used
    assert estimated.light_estimate.shape == (3, 3)
    assert torch.equal(estimated.light_estimate[0], estimated.light_estimate[-1])
    with torch.no_grad():
        z_by_hand = net.heights(frames, estimated.light_estimate) * 0.01
    torch.testing.assert_close(z, z_by_hand - z_by_hand.mean(dim=(2, 3), keepdim=True))
    tilt, slant = estimated.light_estimate_deg()[0]
    assert 0 <= tilt < 360 and 0 <= slant <= 90
    with pytest.raises(ValueError, match="needs the light"):
        LearnedStage(net, 0.01, light=None)
    no_head = LearnedStage(SFSUNet(widths=(4,), light_width=0), 0.01, light_input="estimate")
    with pytest.raises(UserError, match="needs a network with a light head"):
        no_head(frames)
    with pytest.raises(UserError, match="light.estimator = 'learned' needs a network with a"):
        estimate_light_learned(frames, no_head, None, None)
    found = estimate_light_learned(frames, estimated, None, 35.0)
    assert found.tilt_estimated and not found.slant_estimated and found.estimator == "learned"
    assert found.light.slant_deg == 35.0 and found.slant_uncertainty_deg == 0.0


class FlatNet(torch.nn.Module):
    """A light-taking network that reads frames relative to their mean, as ``sfs_unet``: it sees no
    plane, and returns flat heights."""

    takes_light = True
    relative_brightness = True

    def heights(self, frames, light):
        return torch.zeros_like(frames)


class FlatEstimatingNet(FlatNet):
    """:class:`FlatNet` with a light head that finds ``light`` exactly."""

    light_head = True

    def __init__(self, light):
        super().__init__()
        self.found = light

    def estimate_light(self, frames):
        b, tau = frames.shape[0], self.found.tilt
        axis = torch.tensor([[math.cos(2 * tau), math.sin(2 * tau)]]).expand(b, 2)
        return LightEstimate(axis, torch.full((b,), self.found.slant), torch.ones(b))


def test_the_plane_is_added_where_the_camera_shows_it():
    """A tilted surface (slope 0.08 along the light) under a known camera: the stage over a
    mean-relative network recovers the tilt, under the given light and under its own estimate;
    not without an absolute camera, and not on a frame with over-bright pixels."""
    light = Light(30.0, 45.0)
    camera = ImageModel(light, 0.01, albedo=0.8, ambient=0.1, brightness="shading")
    n = 32
    ramp = math.cos(light.tilt) * torch.arange(n)[None, :] + math.sin(light.tilt) * torch.arange(
        n
    )[:, None]
    tilted = (0.08 * ramp * camera.pixel_size).expand(2, 1, n, n).clone()
    frames = render_lambert(tilted, camera)
    stage = LearnedStage(FlatNet(), camera.pixel_size, light=light, model=camera)
    assert stage.adds_plane
    with torch.no_grad():
        z = stage(frames)
    truth = tilted - tilted.mean(dim=(2, 3), keepdim=True)
    assert float((z - truth).abs().max()) < 0.02 * float(truth.abs().max())
    relative = ImageModel(light, 0.01, brightness="mean")
    assert not LearnedStage(FlatNet(), 0.01, light=light, model=relative).adds_plane
    estimating = LearnedStage(FlatEstimatingNet(light), camera.pixel_size, light_input="estimate",
                              model=camera)
    with torch.no_grad():
        z = estimating(frames)
    assert float((z - truth).abs().max()) < 0.02 * float(truth.abs().max())
    assert not LearnedStage(TinyHeightNet(), 0.01, light=light, model=camera).adds_plane
    assert not LearnedStage(FlatNet(), 0.01, light=light, model=camera, mean_slope=False).adds_plane
    learned = ["heightfield.stage=learned"]
    assert build_stage(load_config(None, [*learned, "sph.periodic=false"])).adds_plane
    assert not build_stage(load_config(None, learned)).adds_plane  # periodic: no mean slope
    bright = frames.clone()
    bright[1, :, :8] = 1.0  # a quarter of frame 1 over-bright
    with torch.no_grad():
        z = stage(bright)
    assert float((z[0] - truth[0]).abs().max()) < 0.02 * float(truth.abs().max())
    assert float(z[1].abs().max()) == 0.0  # no plane on the over-bright frame


# --------------------------------------------------------------------------- the shipped network


def test_the_shipped_checkpoint_is_the_default_and_says_what_it_was_trained_on():
    assert DEFAULT_CHECKPOINT.is_file() and DEFAULT_CHECKPOINT.stat().st_size < 3e6
    stage = build_stage(load_config(None, ["heightfield.stage=learned"]))
    assert isinstance(stage, LearnedStage) and isinstance(stage.network, SFSUNet)
    t = stage.trained_on
    assert t["families"] == ["wind_sea", "swell", "mixed_sea", "wave_packets", "ripples"]
    assert t["held_out_families"] == ["crossing_swells", "standing_waves", "broadband"]
    assert t["steps"] == t["config"]["optim"]["steps"] and t["seconds"] < 3600


def _score(overrides, kind, seed=0, res=64, frames=3):
    cfg = load_config(None, [f"scene.kind={kind}", f"scene.resolution={res}",
                             f"scene.frames={frames}", f"scene.seed={seed}", *overrides])
    scene = build_scene(cfg)
    truth = scene.heights()
    rendered = scene.render(truth)
    stage = build_stage(cfg)
    with torch.no_grad():
        fit = fit_heights(stage(rendered), truth)
    return float(fit.rmse.mean() / fit.truth_std.mean()), stage


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["crossing_swells", "standing_waves", "broadband"])
def test_the_shipped_network_beats_pentland_on_the_held_out_families(kind):
    learned = [_score(["heightfield.stage=learned"], kind, seed)[0] for seed in range(3)]
    pentland = [_score(["heightfield.stage=pentland"], kind, seed)[0] for seed in range(3)]
    assert sum(learned) < sum(pentland)


@pytest.mark.slow
def test_the_light_estimate_and_the_render_fit_from_the_learned_heights():
    est, stage = _score(["heightfield.stage=learned", "heightfield.light_input=estimate",
                         "light.tilt_deg=30"], "fountain")
    error = light_angle_deg(stage.light_estimate, torch.tensor(Light(30.0, 45.0).direction()))
    axis_error = torch.minimum(error, 180 - error)  # the mirror ambiguity
    assert float(axis_error.mean()) < 30
    fit, _ = _score(["heightfield.stage=lambert_fit", "heightfield.fit_start=learned",
                     "heightfield.fit_iterations=20"], "gentle_waves")
    learned, _ = _score(["heightfield.stage=learned"], "gentle_waves")
    assert fit < learned


def test_a_plane_is_added_only_where_two_readings_of_it_agree():
    """``with_agreed_mean_slope``: waves with the right slope energy read the frame's true plane
    (pentland's linear heights read it too, so it is added); waves with three times the energy
    misread the darkening as a tilt of the other sign, and no plane is added."""
    from torchfluid.heightfield.pentland import with_agreed_mean_slope

    light = Light(0.0, 45.0)
    camera = ImageModel(light, 0.01, albedo=1.0, brightness="shading")
    n, slope = 64, 0.02
    x = torch.arange(n, dtype=torch.float64)
    waves = (1.0 * torch.sin(2 * math.pi * 4 * x / n))[None, :].expand(n, n)[None, None]
    frames = render_lambert((waves + slope * x[None, :]) * camera.pixel_size, camera)
    reflectance = camera.reflectance(frames)
    for guess, kept in ((waves, True), (3.0 * waves, False)):
        z = with_agreed_mean_slope(guess, reflectance, light)
        added = float((z - guess)[0, 0, 0, 1] - (z - guess)[0, 0, 0, 0])
        if kept:
            assert abs(added - slope) < 0.1 * slope
        else:
            assert added == 0.0


class MirrorNet(torch.nn.Module):
    """Heights ``z`` (sharp crests) under a light of positive x, ``-z`` under its mirror: what an
    exact inverse of a Lambertian image gives."""

    takes_light = True

    def heights(self, frames, light):
        x = torch.linspace(0, 4 * math.pi, frames.shape[-1])
        z = (torch.cos(x) + 0.3 * torch.cos(2 * x)).expand(frames.shape[0], 1, *frames.shape[-2:])
        return z * torch.sign(light[:, 0])[:, None, None, None]


def test_the_crest_side_is_the_one_of_positive_skewness():
    frames = torch.rand(3, 1, 8, 16)
    right = torch.tensor([[0.6, 0.0, 0.8]]).expand(3, 3)
    mirror = right * torch.tensor([-1.0, -1.0, 1.0])
    for start in (right, mirror):
        direction, z = crest_side(MirrorNet(), frames, start)
        torch.testing.assert_close(direction, right)
        assert float(frame_skewness(z).min()) > 0
    mixed = torch.stack([right[0], mirror[1], right[2]])
    per_sample, _ = crest_side(MirrorNet(), frames, mixed, pooled=False)
    torch.testing.assert_close(per_sample, right)


def _on_the_side_of(direction, light):
    """Whether the first of (B, 3) ``direction`` has its tilt within 90 deg of ``light``'s."""
    tilt = Light.from_direction(direction[0].tolist()).tilt_deg
    return abs((tilt - light.tilt_deg + 180) % 360 - 180) < 90


@pytest.mark.slow
def test_the_shipped_network_takes_the_crests_side_of_the_light():
    """Swells and wave packets (sharp second-order crests), drawn and rendered as the training
    data are, under lights from every side: the stage's estimate is on the light's side of its
    axis on nearly every draw, where the light head's own sign is near chance."""
    net = read_learned_checkpoint(DEFAULT_CHECKPOINT).network.eval()
    stage = LearnedStage(net, 0.01, light_input="estimate")
    rng = np.random.default_rng(7)
    sided = own = 0
    draws = 24
    for _ in range(draws):
        family = str(rng.choice(["swell", "wave_packets"]))
        pixel = float(np.exp(rng.uniform(np.log(0.002), np.log(0.02))))
        field = sample_field(family, rng, pixel, 96 * pixel)
        z = (field.grid(96, 96, pixel, torch.arange(4, dtype=torch.float64) / 25) / pixel).float()
        light = Light(float(rng.uniform(0, 360)), float(rng.uniform(25, 50)))
        frames = render(z - z.mean(dim=(-2, -1), keepdim=True), Camera(light, 0.8, 0.1))[:, None]
        with torch.no_grad():
            stage(frames)
            head = net.estimate_light(frames).pooled().direction()
        sided += _on_the_side_of(stage.light_estimate, light)
        own += _on_the_side_of(head, light)
    assert sided >= 20 and own <= sided - 5  # measured: 21 and 14 of 24
