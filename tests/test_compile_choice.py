"""The compile choice (``sph.compile``): its decisions (not timings), the persistent cache, and
how a run reports and keeps the choice."""

from __future__ import annotations

import dataclasses
import json

import pytest

import torchfluid.sph._compile as compiling
from torchfluid.config import load_config
from torchfluid.guidance.fluid import FluidBlock
from torchfluid.io.source import SourceInfo
from torchfluid.pipeline import run_compile_choice
from torchfluid.run import checkpoints, load_checkpoint, reconstruct
from torchfluid.runtime import (
    COMPILE_SAVING_PER_PARTICLE_STEP,
    COMPILE_SECONDS,
    choose_compile,
)

#: Particle-steps at which compiling exactly repays a warm and a cold cache.
BREAK_EVEN = {k: v / COMPILE_SAVING_PER_PARTICLE_STEP for k, v in COMPILE_SECONDS.items()}


@pytest.mark.parametrize(
    ("particle_steps", "warm", "enabled"),
    [
        (1_600 * 1_025, True, False),  # the Quickstart: 25 frames of 1,600 particles
        (1_600 * 1_025, False, False),
        (int(0.9 * BREAK_EVEN["warm"]), True, False),
        (int(1.1 * BREAK_EVEN["warm"]), True, True),  # long enough for a warm cache ...
        (int(1.1 * BREAK_EVEN["warm"]), False, False),  # ... but not to build the cache
        (int(1.1 * BREAK_EVEN["cold"]), False, True),
        (64_000 * 4_025, False, True),  # 100 frames of 64k particles: pays even cold
        (None, True, False),  # a video of unknown length
    ],
)
def test_auto_compiles_where_the_run_repays_it(particle_steps, warm, enabled):
    choice = choose_compile("auto", particle_steps, cache_warm=warm, available=True)
    assert (choice.enabled, choice.source) == (enabled, "auto")
    assert choice.cache == ("warm" if warm else "cold")
    assert choice.particle_steps == particle_steps and choice.reason


def test_a_setting_wins_and_unavailable_means_eager():
    long_run = 10 * int(BREAK_EVEN["cold"])
    assert choose_compile(False, long_run, True, True).enabled is False
    on = choose_compile(True, 1_000, False, True)
    assert (on.enabled, on.source) == (True, "setting")
    off = choose_compile("auto", long_run, True, available=False)
    assert off.enabled is False and "unavailable" in off.reason


def test_the_run_length_counts_settle_and_guided_steps():
    settle = ["guidance.settle_time=0.25", "guidance.settle_dt=0.01"]
    cfg = load_config(None, [*settle, "guidance.dt=0.001"])
    info = SourceInfo(input="scene", frames=25, fps=25.0, frame_size=(16, 16), pixel_size=0.01,
                      synthetic=True)
    block = FluidBlock.fit(0.5, 0.4, 0.05, 0.2, 0.0, 2.0, True)  # 10 x 8 x 4 particles
    # WCSPH settles in steps of c dt / h' = 1.1 (91 of 2.75 ms at c = 19.8 m/s, h' = 0.05 m)
    choice = run_compile_choice(cfg, info, block)
    assert choice.particle_steps == (91 + 25 * 40) * 320  # 25 frames x 40 guided steps
    # the default guided step (auto): 15 steps of 2.67 ms
    auto = run_compile_choice(load_config(None, settle), info, block)
    assert auto.particle_steps == (91 + 25 * 15) * 320
    # DFSPH settles adaptively: counted at its largest step, 0.25 s / 0.01 s
    dfsph = run_compile_choice(load_config(None, [*settle, "sph.solver=dfsph"]), info, block)
    assert dfsph.particle_steps == (25 + 25 * 15) * 320
    unsettled = run_compile_choice(load_config(None, ["guidance.settle_time=0"]), info, block)
    assert unsettled.particle_steps == 25 * 15 * 320
    unknown = run_compile_choice(cfg, dataclasses.replace(info, frames=None), block)
    assert unknown.particle_steps is None and not unknown.enabled


def test_the_cache_is_persistent_and_marked_warm(tmp_path, monkeypatch):
    monkeypatch.delenv("TORCHINDUCTOR_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert compiling.compile_cache_dir() == tmp_path / "torchfluid" / "inductor"
    assert not compiling.compile_cache_warm()
    compiling.compile_cache_dir().mkdir(parents=True)
    compiling._mark_warm()
    assert compiling.compile_cache_warm()
    marker = compiling.compile_cache_dir() / compiling._WARM_MARKER
    marker.write_text(json.dumps({"torch": "0.0.1"}))  # another torch's kernels
    assert not compiling.compile_cache_warm()
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "own"))
    assert compiling.compile_cache_dir() == tmp_path / "own"


@pytest.mark.slow
def test_metrics_report_the_choice_and_a_resume_keeps_it(tiny_config, tmp_path, monkeypatch):
    cfg = load_config(tiny_config, ["output.meshes=false"])
    run = reconstruct(cfg, tmp_path / "run", progress=False, stop_after=1)
    first = json.loads((run / "metrics.json").read_text())["summary"]["compiled"]
    assert (first["enabled"], first["source"]) == (False, "auto")  # a tiny run never pays
    assert load_checkpoint(checkpoints(run)[-1])["compiled"] == first
    # a resume keeps the start's choice, whatever the cache holds by then
    monkeypatch.setattr(
        "torchfluid.pipeline.choose_compile", lambda *a, **k: pytest.fail("chose again")
    )
    reconstruct(cfg, run, progress=False, resume=True)
    resumed = json.loads((run / "metrics.json").read_text())["summary"]["compiled"]
    assert (resumed["enabled"], resumed["source"]) == (False, "checkpoint")
