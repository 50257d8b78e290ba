"""``torchfluid train``: the run directory, metrics, TensorBoard, learned.pt, resume (the same
weights as an uninterrupted run), config errors, and two processes under torchrun."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from torchfluid.cli import main
from torchfluid.config import load_config
from torchfluid.errors import ConfigError, UserError
from torchfluid.heightfield import LearnedStage, build_stage, read_learned_checkpoint
from torchfluid.train import load_train_config, train, train_checkpoints
from torchfluid.train.data import TrainingData
from torchfluid.train.loop import height_losses, lr_at

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "configs" / "train" / "tiny.yaml"
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}


def _weights(run: Path) -> dict[str, torch.Tensor]:
    return read_learned_checkpoint(run / "learned.pt").network.state_dict()


@pytest.mark.slow
def test_batches_are_a_function_of_seed_rank_and_step():
    data = TrainingData(load_train_config(TINY).data, 1, seed=0)
    a, b = data.batch(3, rank=0), data.batch(3, rank=0)
    assert torch.equal(a.frames, b.frames) and torch.equal(a.heights, b.heights)
    other = data.batch(3, rank=1)
    assert other.frames.shape != a.frames.shape or not torch.equal(other.frames, a.frames)
    assert a.frames.shape[:2] == (2, 1) and float(a.frames.min()) >= 0 <= float(a.frames.max())
    assert float(a.heights.mean(dim=(1, 2, 3)).abs().max()) < 1e-5
    torch.testing.assert_close(a.light.norm(dim=1), torch.ones(2))


def test_losses_and_schedule():
    t = torch.randn(3, 1, 8, 8)
    shape, scale = height_losses(-t, t)
    torch.testing.assert_close(shape, torch.full((3,), 2.0), atol=1e-4, rtol=0)  # the worst
    torch.testing.assert_close(scale, torch.zeros(3), atol=1e-6, rtol=0)
    cfg = load_train_config(TINY)
    assert lr_at(cfg.optim.steps, cfg) == pytest.approx(cfg.optim.lr * cfg.optim.min_lr)


def test_train_config_errors(tmp_path, capsys):
    with pytest.raises(ConfigError, match="unknown config key 'optim.stepz'"):
        load_train_config(TINY, ["optim.stepz=3"])
    with pytest.raises(ConfigError, match="held out of data.families; both hold broadband"):
        load_train_config(TINY, ["data.families=[wind_sea, broadband]"])
    with pytest.raises(ConfigError, match="'waves' is not accepted"):
        load_train_config(TINY, ["data.families=[waves]"])
    for key in ("seed", "validation.seed"):
        with pytest.raises(ConfigError, match=f"{key} = -1 is out of range: it must be >= 0"):
            load_train_config(TINY, [f"{key}=-1"])
    for setting, key in (("data.sizes=[100000]", r"data.sizes\[0\]"),
                         ("validation.size=5000", "validation.size")):
        with pytest.raises(ConfigError, match=f"{key} = .* is out of range: it must be <= 4096"):
            load_train_config(TINY, [setting])
    assert main(["train", str(TINY), "--set", "model.frames=2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "model.frames = 2 must be odd" in err[0]
    assert main(["config", str(TINY)]) == 2
    assert capsys.readouterr().err.strip() == (
        f"torchfluid: error: {TINY} is a training config: torchfluid train reads it")
    assert main(["train", str(ROOT / "configs" / "gentle_waves.yaml")]) == 2
    assert "is an experiment config: torchfluid reconstruct" in capsys.readouterr().err
    for empty in ("model.widths", "data.sizes", "data.families"):
        with pytest.raises(ConfigError, match=f"{empty} = \\[\\] must hold at least one value"):
            load_train_config(TINY, [f"{empty}=[]"])


def test_a_garbage_training_checkpoint_is_skipped_as_damaged(tmp_path, caplog):
    from torchfluid.train.loop import _load_latest

    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / "step_000003.pt").write_bytes(b"garbage\n")
    assert _load_latest(tmp_path) is None
    assert "(damaged or not a torch.save file: UnpicklingError); skipping it" in caplog.text
    assert "weights_only" not in caplog.text


def test_a_diverging_training_stops_with_one_line_and_keeps_finite_weights(tmp_path, capsys):
    """A learning rate that throws the weights to infinity: the run fails at the first step
    whose gradients are not finite, before the optimizer spoils the weights."""
    run = tmp_path / "run"
    assert main(["-q", "train", str(TINY), "--out", str(run), "--set", "optim.lr=1000"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "training diverged at step" in err[0], err
    assert "lower optim.lr (now 1000)" in err[0]
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["status"] == "failed" and "training diverged" in metrics["error"]


def test_resume_with_another_config_is_refused(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text(TINY.read_text())
    with pytest.raises(UserError, match="differs from its config.yaml at optim.steps"):
        train(load_train_config(TINY, ["optim.steps=7"]), run, resume=True, progress=False)


@pytest.mark.slow
def test_tiny_run_writes_everything(tmp_path):
    run = train(load_train_config(TINY), tmp_path / "run", progress=False)
    assert load_train_config(run / "config.yaml") == load_train_config(TINY)
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["status"] == "complete"
    s = metrics["summary"]
    assert s["steps"] == 6 and s["samples"] == 12 and s["processes"] == 1
    assert [v["step"] for v in metrics["validation"]] == [3, 6]
    assert len(metrics["curve"]) == 6
    sets = s["validation_sets"]
    assert set(sets) == {"family:crossing_swells", "family:standing_waves", "family:broadband",
                         "scene:gentle_waves"}
    for row in sets.values():
        assert 0 <= row["rmse_rel"] <= 1.0 and 0 <= row["light_error_deg"] <= 180
    assert set(metrics["validation"][-1]["pentland"]) == set(sets)
    assert [p.name for p in train_checkpoints(run)] == ["step_000003.pt", "step_000006.pt"]
    ckpt = read_learned_checkpoint(run / "learned.pt")
    assert ckpt.arch == "sfs_unet" and ckpt.trained_on["steps"] == 6
    assert ckpt.trained_on["held_out_families"] == ["crossing_swells", "standing_waves",
                                                    "broadband"]
    assert "wind_sea" in ckpt.trained_on["families"]
    cfg = load_config(None, ["heightfield.stage=learned", f"heightfield.checkpoint={run}/"
                             "learned.pt", "scene.resolution=16"])
    stage = build_stage(cfg)
    assert isinstance(stage, LearnedStage) and stage(torch.rand(2, 1, 16, 16)).shape == (2, 1,
                                                                                         16, 16)
    events = EventAccumulator(str(run), size_guidance={"images": 0, "scalars": 0}).Reload()
    tags = events.Tags()
    for tag in ("loss/total", "loss/shape", "loss/light", "optim/lr", "speed/samples_per_s",
                "val/rmse_rel/family:broadband", "val/rmse_rel_estimated/scene:gentle_waves",
                "val/light_error_deg/family:broadband", "val/summary/rmse_rel_mean",
                "baseline/pentland/family:broadband"):
        assert tag in tags["scalars"], tag
    assert len(events.Scalars("loss/total")) == 6
    assert "frames/val/family_broadband_0" in tags["images"]


@pytest.mark.slow
def test_resume_gives_the_same_weights_as_an_uninterrupted_run(tmp_path):
    cfg = load_train_config(TINY, ["validation.every=0", "output.images=0"])
    whole = train(cfg, tmp_path / "whole", progress=False)
    part = train(cfg, tmp_path / "part", progress=False, stop_after=4)
    assert json.loads((part / "metrics.json").read_text())["status"] == "stopped"
    assert train_checkpoints(part)[-1].name == "step_000004.pt"
    assert main(["train", str(TINY), "--set", "validation.every=0", "output.images=0",
                 "--resume", str(part), "--quiet"]) == 0
    metrics = json.loads((part / "metrics.json").read_text())
    assert metrics["status"] == "complete" and metrics["summary"]["steps"] == 6
    assert [c["step"] for c in metrics["curve"]] == list(range(1, 7))
    a, b = _weights(whole), _weights(part)
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


@pytest.mark.slow
def test_two_processes_under_torchrun(tmp_path):
    """torchrun -m torchfluid train: gloo on the CPU, each rank its own data, rank 0 writes."""
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           "-m", "torchfluid", "train", str(TINY), "--out", str(out), "--quiet",
           "--set", "validation.every=0", "output.images=0"]
    proc = subprocess.run(cmd, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=170)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == str(out)  # rank 0 alone prints
    s = json.loads((out / "metrics.json").read_text())["summary"]
    assert s["processes"] == 2 and s["samples"] == 6 * 2 * 2
    assert read_learned_checkpoint(out / "learned.pt").trained_on["processes"] == 2
    single = train(load_train_config(TINY, ["validation.every=0", "output.images=0"]),
                   tmp_path / "single", progress=False)
    a, b = _weights(out), _weights(single)
    assert any(not torch.equal(a[k], b[k]) for k in a)  # rank 1 drew other batches
