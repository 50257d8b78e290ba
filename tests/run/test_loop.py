"""``torchfluid reconstruct``: run directory, TensorBoard tags, render.mp4, checkpoints, resume,
SIGINT and SIGKILL.

Every run is tiny (16 x 16 px, 4 frames, 128 particles, 0.05 s of settling) and on the CPU.
"""

import json
import os
import signal
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import av
import cv2
import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.backend.event_processing.plugin_event_accumulator import (
    EventAccumulator as PluginEventAccumulator,
)
from tensorboard.plugins.hparams import plugin_data_pb2

import torchfluid.run.outputs as outputs
from torchfluid.cli import main
from torchfluid.config import load_config
from torchfluid.io.ply import read_ply
from torchfluid.pipeline import ReconstructionState, Reconstructor
from torchfluid.render.views import CAPTION_HEIGHT, PANEL_SIZE
from torchfluid.run import checkpoints, load_checkpoint, reconstruct
from torchfluid.runtime import write_torch

#: Every test here runs a reconstruction (or uses a fixture that does).
pytestmark = pytest.mark.slow

FRAMES = 4
TINY = f"""\
name: tiny
device: cpu
light: {{slant_deg: 0.81}}
scene: {{resolution: 16, frames: {FRAMES}}}
video: {{chunk_size: 3}}
fluid: {{spacing: 0.125, depth: 0.2}}
guidance: {{settle_time: 0.05}}
output: {{image_every: 2, points_every: 2, checkpoint_every: 2}}
"""


@pytest.fixture(scope="module", autouse=True)
def _single_thread():
    """One thread in every run here, as in the killed run's subprocess: a sum over particles
    depends on how the threads split it, and resume is compared to 1e-6."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="module")
def config_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("config") / "tiny.yaml"
    path.write_text(TINY)
    return path


@pytest.fixture(scope="module")
def straight(config_file, tmp_path_factory) -> Path:
    """An uninterrupted run of all frames."""
    return reconstruct(load_config(config_file), tmp_path_factory.mktemp("straight") / "run",
                       progress=False)


def _metrics(run: Path) -> dict:
    return json.loads((run / "metrics.json").read_text())


def _rows(run: Path) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "seconds"} for r in _metrics(run)["frames"]]


def _final_state(run: Path) -> dict:
    return load_checkpoint(checkpoints(run)[-1])["reconstruction"]["fluid"]


def assert_same_result(run: Path, reference: Path) -> None:
    """Resumed equals uninterrupted: particles to 1e-6 and identical per-frame metrics."""
    a, b = _final_state(run), _final_state(reference)
    torch.testing.assert_close(a["positions"], b["positions"], atol=1e-6, rtol=0)
    torch.testing.assert_close(a["velocities"], b["velocities"], atol=1e-6, rtol=0)
    last = f"particles/frame_{FRAMES - 1:05d}.ply"
    ply, ply_reference = read_ply(run / last), read_ply(reference / last)
    np.testing.assert_allclose(ply["positions"], ply_reference["positions"], atol=1e-6, rtol=0)
    assert _rows(run) == _rows(reference)
    assert _metrics(run)["status"] == "complete"


def _events(run: Path) -> EventAccumulator:
    sizes = {"scalars": 0, "images": 0, "tensors": 0}
    return EventAccumulator(str(run), size_guidance=sizes).Reload()


def _steps(events: EventAccumulator, tag: str) -> list[int]:
    return [e.step for e in events.Scalars(tag)]


@pytest.mark.slow
def test_run_directory(straight):
    metrics = _metrics(straight)
    assert metrics["status"] == "complete" and len(metrics["frames"]) == FRAMES
    summary = metrics["summary"]
    for key in ("surface_rmse_mean", "psnr_low_mean", "psnr_detail_mean", "ssim_detail_mean"):
        assert summary[key] is not None
    assert summary["depth_rmse_mean"] is None  # analytic waves: no ground-truth particles
    assert summary["particles"] == 128 and summary["frames"] == FRAMES
    # TINY has the paper's near-overhead light: the run says its heights are unreliable. At
    # 16 px the waves are so coarsely sampled that the noise estimate reads them as noise too.
    assert len(summary["warnings"]) == 3 and "light.slant_deg = 0.81" in summary["warnings"][0]
    assert "sensor noise" in summary["warnings"][1] and summary["noisy_frames"] == FRAMES
    assert "no better than a flat surface" in summary["warnings"][2]
    assert summary["photometric_residual_mean"] > 0.9  # the ground-truth-free figure says so
    assert sorted(p.name for p in (straight / "particles").iterdir()) == [
        f"frame_{k:05d}.ply" for k in range(FRAMES)
    ]
    assert sorted(p.name for p in (straight / "meshes").iterdir()) == [
        f"frame_{k:05d}.ply" for k in range(FRAMES)
    ]
    assert all(r["mesh_surface_rmse"] is not None for r in metrics["frames"])
    with av.open(str(straight / "render.mp4")) as container:
        stream = container.streams.video[0]
        assert (stream.codec_context.name, stream.codec_context.pix_fmt) == ("h264", "yuv420p")
    video = cv2.VideoCapture(str(straight / "render.mp4"))
    shapes = []
    while True:
        ok, image = video.read()
        if not ok:
            break
        shapes.append(image.shape)
    video.release()
    assert shapes == [(16, 3 * 16 + 4, 3)] * FRAMES  # input | reconstruction | error
    assert not (straight / outputs.RENDER_FRAMES_DIR).exists()
    names = [p.name for p in checkpoints(straight)]
    assert names == ["checkpoint_00002.pt", "checkpoint_00004.pt"]  # keep_checkpoints = 2
    payload = torch.load(checkpoints(straight)[-1], weights_only=True)
    assert payload["complete"] and payload["frames_done"] == FRAMES
    assert payload["reconstruction"]["fluid"]["positions"].shape == (128, 3)
    assert payload["reconstruction"]["low_previous"].shape == (1, 16, 16)
    assert set(payload["rng"]) >= {"torch", "numpy", "python"}


def test_tensorboard_tags(straight):
    events = _events(straight)
    tags = events.Tags()
    per_frame = (
        "metrics/surface_rmse", "metrics/mesh_surface_rmse", "metrics/surface_to_target_rmse",
        "metrics/psnr_low", "metrics/psnr_detail", "metrics/ssim_low", "metrics/ssim_detail",
        "metrics/lattice_power_db", "sim/dt", "sim/max_speed", "sim/density_error",
        "sim/mean_neighbors", "sim/rollbacks", "time/heightfield", "time/guided_sph", "time/mesh",
        "time/render", "time/metrics", "time/io", "summary/surface_rmse_mean",
        "summary/mesh_surface_rmse_mean", "summary/seconds_per_frame",
    )
    for tag in per_frame:
        assert _steps(events, tag) == list(range(FRAMES)), tag
    assert _steps(events, "time/settle") == [0]
    # images at the first frame, every image_every (2) frames and the last frame
    for tag in ("frames/input_height_low_high_render_error", "frames/input_render_error",
                "frames/fig6", "frames/perspective"):
        assert [e.step for e in events.Images(tag)] == [0, 2, FRAMES - 1], tag
    # labelled panels: a caption row over panels enlarged 16x to 256 px, 4 px gaps
    caption, panel = CAPTION_HEIGHT, PANEL_SIZE
    fig6 = events.Images("frames/fig6")[0]
    assert (fig6.height, fig6.width) == (caption + panel, 3 * panel + 2 * 4)
    panels = events.Images("frames/input_height_low_high_render_error")[0]
    assert (panels.height, panels.width) == (caption + panel, 6 * panel + 5 * 4)
    for tag in ("particles/fluid_VERTEX", "particles/fluid_COLOR", "particles/targets_VERTEX"):
        assert tag in tags["tensors"], tag
        assert [e.step for e in events.Tensors(tag)] == [0, 2, FRAMES - 1]
    vertices = events.Tensors("particles/fluid_VERTEX")[0].tensor_proto.tensor_shape.dim
    assert [d.size for d in vertices] == [1, 128, 3]
    hparams = events.PluginTagToContent("hparams")
    start = plugin_data_pb2.HParamsPluginData.FromString(
        hparams["_hparams_/session_start_info"]
    ).session_start_info
    assert {"stage", "spacing", "w_a", "w_m", "w_flow", "dt", "smoothing"} <= set(start.hparams)
    experiment = plugin_data_pb2.HParamsPluginData.FromString(
        hparams["_hparams_/experiment"]
    ).experiment
    metric_tags = [m.name.tag for m in experiment.metric_infos]
    assert "summary/surface_rmse_mean" in metric_tags
    # the metric columns are the summary/* series: no one-point hparam/* charts in SCALARS
    assert set(metric_tags) <= set(tags["scalars"])
    groups = {t.split("/")[0] for t in tags["scalars"]}
    assert groups == {"metrics", "sim", "time", "summary"}


@pytest.mark.slow
def test_resume_equals_uninterrupted(config_file, straight, tmp_path):
    cfg = load_config(config_file)
    run = reconstruct(cfg, tmp_path / "run", progress=False, stop_after=2)
    assert _metrics(run)["status"] == "stopped" and len(_metrics(run)["frames"]) == 2
    assert load_checkpoint(checkpoints(run)[-1])["frames_done"] == 2
    reconstruct(cfg, run, progress=False, resume=True)  # resumes mid-chunk (chunks of 3)
    assert_same_result(run, straight)
    assert _steps(_events(run), "metrics/surface_rmse") == list(range(FRAMES))
    # a complete run is left as it is
    mtime = (run / "metrics.json").stat().st_mtime_ns
    reconstruct(cfg, run, progress=False, resume=True)
    assert (run / "metrics.json").stat().st_mtime_ns == mtime


def test_a_stopped_run_renders_what_the_uninterrupted_one_does(config_file, tmp_path):
    """Without render.mp4 only image frames are rendered from above: a run stopped after frame 1
    (not an image frame) must not render it as its last, or its resume's rows (psnr, ssim) would
    differ from an uninterrupted run's there."""
    cfg = load_config(config_file, ["output.render_video=false", "output.meshes=false"])
    whole = reconstruct(cfg, tmp_path / "whole", progress=False)
    run = reconstruct(cfg, tmp_path / "run", progress=False, stop_after=2)
    assert _rows(run)[1]["psnr_low"] is None  # frame 1: no top view
    reconstruct(cfg, run, progress=False, resume=True)
    assert _rows(run) == _rows(whole)


@pytest.mark.parametrize("solver", ["wcsph", "dfsph"])
def test_a_resume_starts_from_the_saved_neighbour_list(solver, tmp_path, monkeypatch):
    """The list a frame hands on is in the checkpoint, and the resumed run starts from it: its
    fluid equals the uninterrupted run's to the bit, where a resume without it does not (a size
    at which the list's order shows in the sums)."""
    cfg = load_config(None, [
        "scene.resolution=32", "scene.frames=4", "fluid.spacing=0.0625", "fluid.depth=0.25",
        "guidance.settle_time=0.05", "video.chunk_size=3", "output.image_every=0",
        "output.points_every=0", "output.render_video=false", "output.meshes=false",
        "output.particles=false", f"sph.solver={solver}", "sph.periodic=false",
    ])
    whole = _final_state(reconstruct(cfg, tmp_path / "whole", progress=False))["positions"]

    def resumed(name: str) -> torch.Tensor:
        run = reconstruct(cfg, tmp_path / name, progress=False, stop_after=2)
        reconstruct(cfg, run, progress=False, resume=True)
        return _final_state(run)["positions"]

    assert torch.equal(resumed("run"), whole)
    load = ReconstructionState.from_payload
    monkeypatch.setattr(ReconstructionState, "from_payload", classmethod(
        lambda cls, payload, device: replace(load(payload, device), neighbors=None)))
    assert not torch.equal(resumed("without_list"), whole)


#: Runs the CLI in a subprocess that SIGKILLs itself while writing frame 3, after the checkpoint
#: of frames 0-1 and after frame 2 was logged: a resume must recompute and re-log frame 2.
KILLED_RUN = """
import os, signal, sys
import torchfluid.run.outputs as outputs
from torchfluid.cli import main
write_ply = outputs.write_ply
def kill_on_frame_3(path, *args):
    if path.name == "frame_00003.ply":
        os.kill(os.getpid(), signal.SIGKILL)
    write_ply(path, *args)
outputs.write_ply = kill_on_frame_3
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.slow
def test_killed_run_resumes(config_file, straight, tmp_path):
    run = tmp_path / "run"
    command = [sys.executable, "-c", KILLED_RUN, "reconstruct", str(config_file), "--out", str(run)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(command, env=env, capture_output=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()
    metrics = _metrics(run)  # readable: rewritten atomically after every frame
    assert metrics["status"] == "in_progress" and len(metrics["frames"]) == 3
    assert load_checkpoint(checkpoints(run)[-1])["frames_done"] == 2
    assert _steps(_events(run), "metrics/surface_rmse") == [0, 1, 2]
    reconstruct(load_config(config_file), run, progress=False, resume=True)
    assert_same_result(run, straight)
    events = _events(run)  # frame 2, logged before the kill and recomputed, appears once
    assert _steps(events, "metrics/surface_rmse") == list(range(FRAMES))
    assert [e.step for e in events.Images("frames/fig6")] == [0, 2, FRAMES - 1]
    # TensorBoard's own loader purges the point clouds too (the legacy EventAccumulator above
    # purges scalars and images only).
    served = PluginEventAccumulator(str(run), size_guidance={"tensors": 0}).Reload()
    assert [e.step for e in served.Tensors("particles/fluid_VERTEX")] == [0, 2, FRAMES - 1]


@pytest.mark.slow
def test_sigint_finishes_the_frame_then_resume(config_file, straight, tmp_path, monkeypatch,
                                               capsys):
    run = tmp_path / "run"
    reconstruct_frame = Reconstructor.reconstruct_frame

    def interrupt_on_frame_1(rec, *args):
        state, result = reconstruct_frame(rec, *args)
        if result.frame == 1:
            os.kill(os.getpid(), signal.SIGINT)  # arrives mid-frame, before its files
        return state, result

    monkeypatch.setattr(Reconstructor, "reconstruct_frame", interrupt_on_frame_1)
    args = ["reconstruct", str(config_file), "--out", str(run)]
    assert main(args) == 130
    message = capsys.readouterr().err.strip().splitlines()[-1]
    assert "interrupted after 2 frames" in message and "--resume" in message
    metrics = _metrics(run)
    assert metrics["status"] == "interrupted" and len(metrics["frames"]) == 2
    assert load_checkpoint(checkpoints(run)[-1])["frames_done"] == 2
    assert cv2.VideoCapture(str(run / "render.mp4")).get(cv2.CAP_PROP_FRAME_COUNT) == 2
    monkeypatch.setattr(Reconstructor, "reconstruct_frame", reconstruct_frame)
    assert main(["reconstruct", str(config_file), "--resume", str(run)]) == 0
    assert_same_result(run, straight)


def test_resume_refuses_another_config(config_file, straight, capsys):
    code = main(["reconstruct", str(config_file), "--resume", str(straight), "--set",
                 "scene.frames=5"])
    assert code == 2
    err = capsys.readouterr().err
    assert "scene.frames (5, run: 4)" in err and len(err.strip().splitlines()) == 1


def test_resume_refuses_another_speed_of_sound(config_file, tmp_path, capsys):
    """A checkpoint records the speed of sound and the guided steps its run took; a resume that
    would take others (another torchfluid, another input) stops with one line and leaves the
    run as it was."""
    run = reconstruct(load_config(config_file), tmp_path / "run", progress=False, stop_after=2)
    path = checkpoints(run)[-1]
    payload = load_checkpoint(path)
    recorded = payload["schedule"]
    assert recorded["steps_per_frame"] == _metrics(run)["summary"]["steps_per_frame"]
    payload["schedule"] = {**recorded, "sound_speed": 1.5 * recorded["sound_speed"],
                           "steps_per_frame": recorded["steps_per_frame"] + 4}
    write_torch(path, payload)
    before = (run / "metrics.json").read_text()
    capsys.readouterr()  # the notes of the run above
    assert main(["reconstruct", str(config_file), "--resume", str(run)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "was started at a speed of sound of" in err[0]
    assert f"{recorded['steps_per_frame'] + 4} guided steps a frame" in err[0]
    assert (run / "metrics.json").read_text() == before


def test_new_run_refuses_a_run_directory(config_file, straight, capsys):
    assert main(["reconstruct", str(config_file), "--out", str(straight)]) == 2
    assert "--resume" in capsys.readouterr().err
