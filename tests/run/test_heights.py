"""``torchfluid heights``: run dir, npz, metrics and TensorBoard; video input; ``bench sfs``."""

import json
from pathlib import Path

import numpy as np
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from torchfluid.cli import main
from torchfluid.config import load_config
from torchfluid.heightfield.bench import bench_sfs
from torchfluid.io.video import write_video
from torchfluid.render.views import CAPTION_HEIGHT
from torchfluid.run import run_heights
from torchfluid.scenes import build_scene

GENTLE = Path(__file__).resolve().parents[2] / "configs" / "gentle_waves.yaml"


def test_synthetic_run_writes_everything(tmp_path):
    cfg = load_config(
        None,
        [
            "scene.resolution=16",
            "scene.frames=5",
            "video.chunk_size=2",
            "heightfield.stage=pentland",
            "light.slant_deg=45",
        ],
    )
    run = run_heights(cfg, tmp_path / "run", progress=False)
    data = np.load(run / "heights.npz")
    for key in ("heights", "low", "high", "ground_truth"):
        assert data[key].shape == (5, 1, 16, 16)
    np.testing.assert_allclose(data["low"] + data["high"], data["heights"], atol=1e-9)
    assert float(data["pixel_size"]) == 1 / 16 and float(data["fps"]) == 25.0
    metrics = json.loads((run / "metrics.json").read_text())
    assert len(metrics["frames"]) == 5 and metrics["summary"]["height_corr_mean"] > 0.5
    assert metrics["summary"]["warnings"] == [] and metrics["summary"]["overbright_frames"] == 0
    assert all(r["overbright_fraction"] == 0.0 for r in metrics["frames"])
    assert load_config(run / "config.yaml").heightfield.stage == "pentland"
    events = EventAccumulator(str(run), size_guidance={"images": 0}).Reload()
    assert len(events.Images("frames/input_height_low_high")) == 5
    assert len(events.Scalars("metrics/height_rmse")) == 5
    assert len(events.Scalars("metrics/height_corr")) == 5
    image = events.Images("frames/input_height_low_high")[0]
    # captioned panels, enlarged from 16 to 256 px, 4 px gaps
    assert (image.height, image.width) == (CAPTION_HEIGHT + 256, 4 * 256 + 3 * 4)
    assert [e.step for e in events.Scalars("summary/height_rmse_mean")] == list(range(5))
    assert not [t for t in events.Tags()["scalars"] if t.startswith("hparam")]


def test_a_video_clipped_by_its_sensor_is_warned_about_without_a_camera(tmp_path):
    """An exposure that clips (the frames x1.4, a tenth of the pixels at 255): with the albedo
    read from the frames nothing shows how bright a surface may be, but the sensor's ceiling
    does. Without clipping: no warning."""
    cfg = load_config(None, ["scene.resolution=16", "scene.frames=3", "light.slant_deg=45"])
    scene = build_scene(cfg)
    frames = scene.render(scene.heights())
    counts = {}
    for name, gain in (("clipped", 1.4), ("plain", 1.0)):
        write_video(tmp_path / f"{name}.avi", (gain * frames).clamp(max=1.0), fps=scene.fps)
        run = tmp_path / f"run_{name}"
        assert main(["-q", "heights", str(GENTLE), "--video", str(tmp_path / f"{name}.avi"),
                     "--out", str(run), "--set", "video.pixel_size=0.0625"]) == 0
        summary = json.loads((run / "metrics.json").read_text())["summary"]
        counts[name] = (summary["overbright_frames"], summary["warnings"])
    assert counts["clipped"][0] == 3 and "clipped by the sensor" in counts["clipped"][1][0]
    assert counts["plain"] == (0, [])


def test_video_input_run_has_no_ground_truth(tmp_path):
    cfg = load_config(None, ["scene.resolution=16", "scene.frames=3"])
    scene = build_scene(cfg)
    write_video(tmp_path / "in.avi", scene.render(scene.heights()), fps=scene.fps)
    cfg_file = tmp_path / "case.yaml"
    cfg_file.write_text("video: {pixel_size: 0.0625}\n")
    assert (
        main(
            [
                "heights",
                str(cfg_file),
                "--video",
                str(tmp_path / "in.avi"),
                "--out",
                str(tmp_path / "run"),
                "--device",
                "cpu",
            ]
        )
        == 0
    )
    data = np.load(tmp_path / "run" / "heights.npz")
    assert data["heights"].shape == (3, 1, 16, 16) and "ground_truth" not in data
    summary = json.loads((tmp_path / "run" / "metrics.json").read_text())["summary"]
    assert summary["height_rmse_mean"] is None and summary["input"].endswith("in.avi")


@pytest.mark.slow
def test_bench_sfs_quick():
    import torch

    result = bench_sfs(True, torch.device("cpu"))
    stages = {r["stage"] for r in result["rows"]}
    assert {"tsai_shah", "pentland", "lambert_fit", "learned", "learned@estimate",
            "lambert_fit@learned"} <= stages
    kinds = {r["scene"] for r in result["rows"]}
    assert kinds == {"gentle_waves", "slight_waves", "fountain", "surge", "crossing_swells",
                     "standing_waves", "broadband"}
    assert len(result["rows"]) == 7 * 3 * len(stages)
    assert all(v > 0 for v in result["frames_per_second"].values())
    assert result["table"].startswith("| scene | stage |")
    for r in result["rows"]:
        assert (r["light_error_deg"] is not None) == (r["stage"] == "learned@estimate"), r
    summary = result["summary"]["learned"]["oblique"]
    assert 0 < summary["mean"] <= summary["worst"] <= 1.0
    assert result["ratio_table"].startswith("paper: RMSE / truth std")
    sides = result["light_sides"]
    assert {r["scene"] for r in sides} == kinds and len(sides) == 7
    assert all(0 <= r["right_side"] <= r["estimates"] for r in sides)
    assert all(r["estimates"] == 4 and 0 < r["rmse_over_std_given"] for r in sides)
    assert result["light_sides_table"].splitlines()[-1].startswith("| mean |")


@pytest.mark.cuda
def test_run_on_cuda(tmp_path):
    cfg = load_config(None, ["scene.resolution=16", "scene.frames=2", "device=cuda"])
    run = run_heights(cfg, tmp_path / "run")
    assert json.loads((run / "metrics.json").read_text())["summary"]["device"].startswith("cuda")
