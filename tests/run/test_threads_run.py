"""A run reports its thread choice in metrics.json and a resumed run keeps it; so does the
height-field stage."""

from __future__ import annotations

import json

import pytest

import torchfluid.run.loop as loop
from torchfluid.config import load_config
from torchfluid.run import checkpoints, load_checkpoint, reconstruct, run_heights


@pytest.mark.slow
def test_metrics_report_the_choice_and_a_resume_keeps_it(tiny_config, tmp_path, monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    cfg = load_config(tiny_config)
    run = reconstruct(cfg, tmp_path / "run", progress=False, stop_after=1)
    first = json.loads((run / "metrics.json").read_text())["summary"]["threads"]
    assert first["source"] == "auto" and first["threads"] == 1 and first["particles"] == 128
    assert load_checkpoint(checkpoints(run)[-1])["threads"] == first
    # the machine looks different at the resume: the run keeps the count it started with
    monkeypatch.setattr(loop, "choose_threads", lambda *a, **k: pytest.fail("chose again"))
    reconstruct(cfg, run, progress=False, resume=True)
    resumed = json.loads((run / "metrics.json").read_text())["summary"]["threads"]
    assert resumed["source"] == "checkpoint" and resumed["threads"] == 1


@pytest.mark.slow
def test_a_threads_setting_is_reported(tiny_config, tmp_path):
    cfg = load_config(tiny_config, ["threads=2", "scene.frames=1"])
    run = reconstruct(cfg, tmp_path / "run", progress=False)
    threads = json.loads((run / "metrics.json").read_text())["summary"]["threads"]
    assert threads["source"] == "setting" and threads["threads"] == 2


@pytest.mark.slow
def test_the_heights_stage_reports_one_thread_or_the_setting(tmp_path, monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    sets = ["scene.resolution=16", "scene.frames=1", "heightfield.stage=pentland"]
    run = run_heights(load_config(None, sets), tmp_path / "auto", progress=False)
    threads = json.loads((run / "metrics.json").read_text())["summary"]["threads"]
    assert (threads["threads"], threads["source"]) == (1, "auto")
    run = run_heights(load_config(None, [*sets, "threads=2"]), tmp_path / "two", progress=False)
    threads = json.loads((run / "metrics.json").read_text())["summary"]["threads"]
    assert (threads["threads"], threads["source"]) == (2, "setting")
