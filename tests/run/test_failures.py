"""What a user sees when something they control is wrong: one line on stderr, exit code 2, no
traceback, and nothing left on disk; a locked run directory; SIGTERM; a full disk; the memory plan;
a truncated checkpoint.

Every run is tiny (16 x 16 px, a few frames, coarse fluid) and on the CPU.
"""

from __future__ import annotations

import errno
import fractions
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import threading
import time
import wave
from pathlib import Path

import av
import cv2
import numpy as np
import pytest

import torchfluid.pipeline as pipeline
import torchfluid.runtime as runtime
from torchfluid.cli import main
from torchfluid.config import load_config
from torchfluid.errors import UserError
from torchfluid.io.video import read_frames
from torchfluid.logging import RunLogger
from torchfluid.memory import MemoryPlanError
from torchfluid.run import checkpoints, load_checkpoint, reconstruct

CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"
GENTLE = CONFIG_DIR / "gentle_waves.yaml"
TINY = ["scene.resolution=16", "scene.frames=3", "fluid.spacing=0.125", "fluid.depth=0.25",
        "guidance.settle_time=0.05", "output.image_every=0", "output.points_every=0"]


# --------------------------------------------------------------------------- bad inputs


def _video(path: Path, frames: int = 3, size: tuple[int, int] = (16, 16)) -> Path:
    out = av.open(str(path), "w")
    stream = out.add_stream("mpeg4", rate=25)
    stream.height, stream.width = size
    stream.pix_fmt = "yuv420p"
    rng = np.random.default_rng(0)
    for _ in range(frames):
        image = (rng.random((*size, 3)) * 255).astype(np.uint8)
        for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
            out.mux(packet)
    for packet in stream.encode(None):
        out.mux(packet)
    out.close()
    return path


def _resizing_video(path: Path) -> Path:
    """An MJPEG video whose frames 3-5 are 24 x 20 after three 16 x 16 frames (two encoders'
    packets in one stream; OpenCV would rescale them silently)."""
    out = av.open(str(path), "w")
    stream = out.add_stream("mjpeg", rate=25)
    stream.width, stream.height, stream.pix_fmt = 16, 16, "yuvj420p"
    for k in range(3):
        image = np.full((16, 16, 3), 40 * (k + 1), np.uint8)
        for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
            out.mux(packet)
    other = av.CodecContext.create("mjpeg", "w")
    other.width, other.height, other.pix_fmt = 24, 20, "yuvj420p"
    other.time_base = fractions.Fraction(1, 25)
    for k in range(3, 6):
        frame = av.VideoFrame.from_ndarray(np.full((20, 24, 3), 30 * k, np.uint8), format="rgb24")
        frame.pts = k
        for packet in other.encode(frame):
            packet.stream, packet.pts, packet.dts = stream, k, k
            out.mux(packet)
    out.close()
    return path


def _images(folder: Path, sizes: list[tuple[int, int]]) -> Path:
    folder.mkdir()
    rng = np.random.default_rng(1)
    for k, (h, w) in enumerate(sizes):
        cv2.imwrite(str(folder / f"f{k}.png"), (rng.random((h, w)) * 255).astype(np.uint8))
    return folder


def _truncated(path: Path, tmp: Path) -> Path:
    data = _video(tmp / "whole.mp4", frames=10).read_bytes()
    path.write_bytes(data[: len(data) // 2])
    (tmp / "whole.mp4").unlink()
    return path


#: case -> (make the input in a folder -> extra CLI arguments, what the one line says[, the
#: commands it applies to: both by default])
BAD_INPUTS = {
    "missing video": (lambda d: ["--video", str(d / "none.mp4")], "video path not found"),
    "a pipe as video": (
        lambda d: ["--video", str(_fifo(d / "pipe.mp4"))], "is neither a file nor a folder"),
    "empty --video": (lambda d: ["--video", ""], "--video is empty; give a path"),
    "truth holding NaN": (
        lambda d: ["--video", str(_video(d / "v.mp4")), "--set",
                   f"video.truth={_truth(d / 't.npz', nan=True)}"],
        "1 heights of the selected frames are NaN or inf"),
    "truth not an npz": (
        lambda d: ["--video", str(_video(d / "v.mp4")), "--set",
                   f"video.truth={_write(d / 't.npz', b'not a truth')}"],
        "is not an .npz of numbers holding 'heights' (T, 1, H, W)"),
    "truth a broken zip": (
        lambda d: ["--video", str(_video(d / "v.mp4")), "--set",
                   "video.truth=" + str(_write(d / "t.npz", b"PK\x03\x04broken"))],
        "is not an .npz of numbers holding 'heights' (T, 1, H, W) (BadZipFile)"),
    "truth of complex heights": (
        lambda d: ["--video", str(_video(d / "v.mp4")), "--set",
                   f"video.truth={_truth(d / 't.npz', dtype=np.complex64)}"],
        "is not an .npz of numbers holding 'heights' (T, 1, H, W) (ValueError)"),
    "truth shorter than an image folder": (
        lambda d: ["--video", str(_images(d / "imgs", [(16, 16)] * 3)), "--set",
                   f"video.truth={_truth(d / 't.npz', frames=2)}"],
        "holds the heights of 2 selected frames, but the video hands out 3"),
    "truth missing": (
        lambda d: ["--video", str(_video(d / "v.mp4")), "--set", f"video.truth={d / 'no.npz'}"],
        "video.truth not found"),
    "a huge albedo": (
        lambda d: ["--video", str(_video(d / "v.mp4")), "--set", "video.camera.albedo=1e308"],
        "is out of range: at most 1e+12 in size"),
    "gravity of a star": (lambda d: ["--set", "sph.gravity=1e5"], "must be <= 1000.0"),
    "empty --out": (lambda d: ["--out", ""], "--out is empty; give a path"),
    "empty video file": (
        lambda d: ["--video", str(_touch(d / "empty.mp4"))], "cannot be opened"),
    "random bytes": (
        # seeded: some random bytes probe as a stream-less file (the case below)
        lambda d: ["--video", str(_write(d / "noise.mp4", random.Random(0).randbytes(4096)))],
        "cannot be opened"),
    "audio only": (
        lambda d: ["--video", str(_wav(d / "sound.mp4"))], "no video stream"),
    "text as video": (
        lambda d: ["--video", str(_write(d / "notes.mp4", b"not a video\n" * 50))],
        "cannot be opened"),
    "truncated video": (
        lambda d: ["--video", str(_truncated(d / "cut.mp4", d))], "cannot be opened"),
    "not a video suffix": (
        lambda d: ["--video", str(_write(d / "clip.txt", b"x"))], "is not a video"),
    "empty folder": (lambda d: ["--video", str(_mkdir(d / "none"))], "holds no images"),
    "folder of mixed sizes": (
        lambda d: ["--video", str(_images(d / "mixed", [(16, 16), (16, 16), (20, 16)]))],
        "all images must have the same size"),
    "frames change size": (
        lambda d: ["--video", str(_resizing_video(d / "resized.avi")),
                   "--set", "video.chunk_size=2"],
        "all frames must have the same size"),
    "frames of 1x1 pixels": (
        lambda d: ["--video", str(_images(d / "dots", [(1, 1)] * 3))], "are too small"),
    "fluid.spacing NaN": (lambda d: ["--set", "fluid.spacing=.nan"], "not a finite number"),
    "fluid.spacing nan as text": (
        lambda d: ["--set", "fluid.spacing=nan"], "'nan' is not a finite number"),
    "albedo 0": (lambda d: ["--set", "scene.shading.albedo=0"], "must be > 0.0"),
    "a fault past the last frame": (
        lambda d: ["--set", "scene.faults.black_frames=[99]"], "names frames past the scene's 3"),
    "a frame rate of a frame a minute": (
        lambda d: ["--set", "scene.fps=0.0167"], "more than 10,000: give the video's real frame "
        "rate", ("reconstruct",)),
    "dt_min above dt_max": (
        lambda d: ["--set", "sph.dt_min=1", "sph.dt_max=0.1"], "is above sph.dt_max = 0.1 s",
        ("reconstruct",)),
    "spacing too coarse for the patch": (
        lambda d: ["--set", "fluid.spacing=0.5"], "is too coarse for the 1 x 1 m open-water patch",
        ("reconstruct",)),
    "light.tilt_deg NaN": (lambda d: ["--set", "light.tilt_deg=.nan"], "not a finite number"),
    "even kernel": (lambda d: ["--set", "two_scale.kernel_size=4"], "must be odd"),
    "colour of two values": (
        lambda d: ["--set", "render.opaque_color=[1,2]"], "must have 3 values"),
    "reversed spacing bounds": (
        lambda d: ["--set", "fluid.spacing_bounds=[0.1,0.005]"], "rising order"),
    "unknown key": (lambda d: ["--set", "fluid.spaceing=0.1"], "unknown config key"),
    "unknown stage": (lambda d: ["--set", "heightfield.stage=magic"], "not a registered stage"),
    "YAML syntax error": (
        lambda d: [str(_write(d / "bad.yaml", b"scene:\n  kind: [gentle\n"))],
        "at line 3, column 1"),
    "out under a file": (
        lambda d: ["--out", str(_touch(d / "a_file") / "run")], "Not a directory"),
    "out under /proc": (lambda d: ["--out", "/proc/torchfluid_run"], "cannot create"),
    "24 million particles": (
        lambda d: ["--set", "fluid.spacing=0.002"], "the plan needs about", ("reconstruct",)),
    "4000 x 4000 frames": (
        lambda d: ["--max-memory", "8G", "--set", "scene.resolution=4000", "scene.frames=16"],
        "the plan needs about"),
}


def _touch(path: Path) -> Path:
    path.touch()
    return path


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def _wav(path: Path) -> Path:
    """A tenth of a second of silent 8 kHz audio: a file FFmpeg opens, with no video stream."""
    with wave.open(str(path), "wb") as out:
        out.setnchannels(1)
        out.setsampwidth(2)
        out.setframerate(8000)
        out.writeframes(b"\0\0" * 800)
    return path


def _mkdir(path: Path) -> Path:
    path.mkdir()
    return path


def _truth(path: Path, frames: int = 3, size: int = 16, nan: bool = False,
           dtype: type = np.float32) -> Path:
    heights = np.zeros((frames, 1, size, size), dtype)
    if nan:
        heights[1, 0, 3, 3] = np.nan
    np.savez(path, heights=heights)
    return path


def _fifo(path: Path) -> Path:
    os.mkfifo(path)
    return path


def _files(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


CASES = [
    (case, command) for case, spec in BAD_INPUTS.items()
    for command in (spec[2] if len(spec) > 2 else ("reconstruct", "heights"))
]


@pytest.mark.parametrize(("case", "command"), CASES)
def test_a_bad_input_is_one_line_exit_2_and_leaves_nothing(case, command, tmp_path, capsys):
    make, message = BAD_INPUTS[case][:2]
    extra = make(tmp_path)
    config = [a for a in extra if a.endswith(".yaml")] or [str(GENTLE)]
    args = [a for a in extra if not a.endswith(".yaml")]
    if "--out" not in args:
        args += ["--out", str(tmp_path / "run")]
    before = _files(tmp_path)
    code = main([command, config[0], "--device", "cpu", "--set", *TINY[:2], *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, err
    assert len(err) == 1 and message in err[0] and err[0].startswith("torchfluid: error: "), err
    assert "Traceback" not in err[0]
    assert _files(tmp_path) == before  # nothing was written


def test_a_divergence_is_one_line_exit_2(tmp_path, monkeypatch, capsys):
    def diverge(*args, **kwargs):
        from torchfluid.errors import SimulationDiverged

        raise SimulationDiverged("SPH diverged at step 7: reduce sph.dt_max")

    monkeypatch.setattr(pipeline.Reconstructor, "advance_frame", diverge)
    code = main(["-q", "reconstruct", str(GENTLE), "--out", str(tmp_path / "run"), "--set",
                 *TINY])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and err == ["torchfluid: error: SPH diverged at step 7: reduce sph.dt_max"]


def test_a_failed_run_leaves_a_folder_that_existed_as_it_was(tmp_path, capsys, monkeypatch):
    """What the run wrote goes; what was there, and what someone else added meanwhile, stays;
    a folder with a config.yaml of its own is refused."""
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("kept")
    for_input = pipeline.Reconstructor.for_input

    def meanwhile(*args, **kwargs):
        (out / "added_by_someone.txt").write_text("also kept")
        return for_input(*args, **kwargs)

    monkeypatch.setattr(pipeline.Reconstructor, "for_input", meanwhile)
    code = main(["reconstruct", str(GENTLE), "--out", str(out), "--set", *TINY[:2],
                 "fluid.spacing=0.5"])
    assert code == 2 and "too coarse" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["added_by_someone.txt", "notes.txt"]
    (out / "config.yaml").write_text("mine: 1\n")
    assert main(["reconstruct", str(GENTLE), "--out", str(out), "--set", *TINY[:2]]) == 2
    assert "holds a config.yaml but no run" in capsys.readouterr().err


def test_synth_does_not_write_into_a_run_directory(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.json").write_text("{}")
    assert main(["synth", str(GENTLE), "--out", str(run), "--set", *TINY[:2]]) == 2
    assert "holds a run (metrics.json, checkpoints/)" in capsys.readouterr().err
    assert sorted(p.name for p in run.iterdir()) == ["metrics.json"]


@pytest.mark.slow
def test_a_failure_after_the_first_frame_leaves_metrics_that_say_why(tmp_path, monkeypatch):
    """The guard gives up in frame 2: the run directory stays, and its metrics.json says failed
    and why; the two frames before are there, and render.mp4 of them."""
    advance = pipeline.Reconstructor.advance_frame

    def diverge_in_frame_2(self, fluid, frame, *args, **kwargs):
        if frame == 2:
            from torchfluid.errors import SimulationDiverged

            raise SimulationDiverged("SPH diverged at step 99: a test")
        return advance(self, fluid, frame, *args, **kwargs)

    monkeypatch.setattr(pipeline.Reconstructor, "advance_frame", diverge_in_frame_2)
    cfg = load_config(GENTLE, TINY)
    with pytest.raises(UserError, match="diverged"):
        reconstruct(cfg, tmp_path / "run", progress=False)
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["status"] == "failed" and "SPH diverged at step 99" in metrics["error"]
    assert len(metrics["frames"]) == 2
    assert not (tmp_path / "run" / ".lock").exists()
    assert read_frames(tmp_path / "run" / "render.mp4").shape[0] == 2


@pytest.mark.slow
def test_a_failure_in_frame_0_leaves_nothing(tmp_path, monkeypatch):
    def diverge(*args, **kwargs):
        from torchfluid.errors import SimulationDiverged

        raise SimulationDiverged("SPH diverged at step 1: a test")

    monkeypatch.setattr(pipeline.Reconstructor, "advance_frame", diverge)
    with pytest.raises(UserError):
        reconstruct(load_config(GENTLE, TINY), tmp_path / "runs" / "run", progress=False)
    assert list(tmp_path.iterdir()) == []  # runs/ too: the run created it


# --------------------------------------------------------------------------- the memory plan


def test_the_memory_plan_refuses_a_fluid_over_the_limit_before_allocating_it(tmp_path,
                                                                            monkeypatch):
    def no_solver(*args, **kwargs):
        raise AssertionError("the fluid was allocated")

    monkeypatch.setattr(pipeline, "make_solver", no_solver)
    cfg = load_config(GENTLE, [*TINY, "fluid.spacing=0.01"])  # 100 x 100 x 25 particles
    with pytest.raises(MemoryPlanError, match=r"250,000 particles.*fluid.spacing"):
        reconstruct(cfg, tmp_path / "run", progress=False, max_memory=2**30)
    assert not (tmp_path / "run").exists()


def test_the_memory_plan_refuses_frames_over_the_limit_before_reading_them(tmp_path,
                                                                          monkeypatch):
    from torchfluid.io.source import Source

    def no_frames(*args, **kwargs):
        raise AssertionError("the frames were read")

    monkeypatch.setattr(Source, "chunks", no_frames)
    cfg = load_config(GENTLE, [*TINY, "scene.resolution=2048"])
    with pytest.raises(MemoryPlanError, match=r"needs about .* GiB.*scene.resolution"):
        reconstruct(cfg, tmp_path / "run", progress=False, max_memory=2**30)


def test_max_memory_on_the_command_line(tmp_path, capsys):
    code = main(["reconstruct", str(GENTLE), "--out", str(tmp_path / "run"), "--max-memory",
                 "1k", "--set", *TINY])
    assert code == 2 and "more than the 0.0 GiB of --max-memory" in capsys.readouterr().err
    assert main(["reconstruct", str(GENTLE), "--max-memory", "lots"]) == 2
    assert "is not a size" in capsys.readouterr().err


# --------------------------------------------------------------------------- two runs, signals


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "torchfluid.cli", *args]


ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float = 120) -> None:
    start = time.monotonic()
    while not path.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - start < timeout, f"{path} did not appear"
        time.sleep(0.05)


@pytest.mark.slow
def test_two_runs_into_one_directory(tmp_path, capsys):
    """The second run stops at once, naming the process that holds the directory; the first
    completes. A lock left by a process that is gone is taken over."""
    run = tmp_path / "run"
    first = subprocess.Popen(
        _cli("reconstruct", str(GENTLE), "--out", str(run), "--set", *TINY, "scene.frames=8"),
        env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )
    _wait_for(run / ".lock", first)
    code = main(["reconstruct", str(GENTLE), "--out", str(run), "--set", *TINY])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert f"in use by another run (process {first.pid})" in err[0]
    assert main(["heights", str(GENTLE), "--out", str(run), "--set", *TINY]) == 2
    assert f"process {first.pid}" in capsys.readouterr().err
    out, _ = first.communicate(timeout=300)
    assert first.returncode == 0 and out.decode().strip() == str(run)
    assert json.loads((run / "metrics.json").read_text())["status"] == "complete"
    assert not (run / ".lock").exists()
    # a stale lock file (its process is gone, so nothing holds the lock) does not stop a run
    stale = tmp_path / "stale"
    stale.mkdir()
    (stale / ".lock").write_text("999999\n")
    assert main(["reconstruct", str(GENTLE), "--out", str(stale), "--set", *TINY]) == 0


def test_a_video_run_refused_after_its_input_is_read_is_one_line(tmp_path, capsys):
    """The log's note of the video's patch waits for the run's own checks: an --out that holds a
    run still gives one line, for a video as for a scene."""
    synth = tmp_path / "synth"
    assert main(["synth", str(GENTLE), "--out", str(synth), "--set", *TINY[:2]]) == 0
    video = ["--video", str(synth / "frames"), "--set", *TINY, "video.pixel_size=0.0625"]
    run = tmp_path / "run"
    assert main(["reconstruct", str(GENTLE), "--out", str(run), *video]) == 0
    assert "16 x 16 px at 0.0625 m a pixel" in capsys.readouterr().err
    for command in ("reconstruct", "heights"):
        assert main([command, str(GENTLE), "--out", str(run), *video]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "holds a run" in err[0], err


@pytest.mark.slow
def test_sigterm_stops_after_the_frame_like_ctrl_c(tmp_path):
    run = tmp_path / "run"
    frames = 16  # the loop may be a few frames ahead of the writer (its queue's depth)
    proc = subprocess.Popen(
        _cli("reconstruct", str(GENTLE), "--out", str(run), "--set", *TINY,
             f"scene.frames={frames}"),
        env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )
    _wait_for(run / "particles" / "frame_00000.ply", proc)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, err.decode()
    assert "continue with --resume" in err.decode().strip().splitlines()[-1]
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["status"] == "interrupted" and 1 <= len(metrics["frames"]) < frames
    assert (run / "render.mp4").exists()
    done = load_checkpoint(checkpoints(run)[-1])["frames_done"]
    assert done == len(metrics["frames"])
    assert main(["reconstruct", str(GENTLE), "--set", *TINY, f"scene.frames={frames}",
                 "--resume", str(run)]) == 0
    assert json.loads((run / "metrics.json").read_text())["status"] == "complete"


@pytest.mark.slow
def test_sigterm_before_the_first_frame_leaves_nothing(tmp_path):
    """SIGTERM while the fluid settles (a long settle): one line, 143, no run directory."""
    run = tmp_path / "run"
    proc = subprocess.Popen(
        _cli("reconstruct", str(GENTLE), "--out", str(run), "--set", *TINY,
             "guidance.settle_time=60"),
        env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    _wait_for(run / "config.yaml", proc)
    time.sleep(1.0)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert err.strip().splitlines()[-1] == "torchfluid: terminated" and "Traceback" not in err
    assert not run.exists()


# --------------------------------------------------------------------------- a full disk


def _tmpfs_available() -> bool:
    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(
        ["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt"],
        capture_output=True, timeout=30,
    )
    return probe.returncode == 0


def _on_tmpfs(disk: Path, size: str, run_args: list[str], then: str) -> subprocess.CompletedProcess:
    """``torchfluid --quiet reconstruct RUN_ARGS`` on a tmpfs of ``size`` mounted at ``disk`` in
    a mount namespace of its own, then the shell command ``then``."""
    disk.mkdir()
    command = " ".join([f"mount -t tmpfs -o size={size} tmpfs {disk} &&",
                        *_cli("--quiet", "reconstruct", *run_args), f"; echo EXIT=$?; {then}"])
    return subprocess.run(["unshare", "-rm", "sh", "-c", command], env=ENV,
                          capture_output=True, text=True, timeout=300)


@pytest.mark.slow
def test_a_full_disk_is_one_line_and_leaves_only_whole_files(tmp_path):
    """A run on a 160 kB tmpfs (its own mount namespace): the disk fills during the run; the
    command says so in one line and exits 2, and every file left is whole (no temporary ones)."""
    if not _tmpfs_available():
        pytest.skip("no mount namespace here; test_a_full_disk_without_tmpfs covers this")
    disk = tmp_path / "disk"
    run = disk / "run"
    proc = _on_tmpfs(disk, "1400k", [
        str(GENTLE), "--out", str(run), "--set", *TINY, "scene.frames=40",
        "output.checkpoint_every=1", "output.keep_checkpoints=40",
    ], f"find {disk} -type f | sort; cat {run}/metrics.json")
    err = proc.stderr.strip().splitlines()
    assert "EXIT=2" in proc.stdout, proc.stdout + proc.stderr
    assert len(err) == 1 and err[0].endswith("No space left on device"), err
    assert err[0].startswith(f"torchfluid: error: {run}/"), err  # names the file
    listed = proc.stdout.split("EXIT=2", 1)[1].strip().splitlines()
    names = [Path(line).name for line in listed if line.startswith(str(disk))]
    assert "metrics.json" in names and not [n for n in names if n.startswith(".")], names
    metrics = json.loads("\n".join(line for line in listed if not line.startswith(str(disk))))
    assert metrics["status"] == "failed" and "No space left on device" in metrics["error"]


@pytest.mark.slow
def test_a_disk_too_full_for_the_reserve_is_one_line_and_leaves_no_lock(tmp_path):
    """48 kB: less than the run's 1 MiB reserve, so the event file fails first (on
    TensorBoard's writer thread, which prints no traceback); the line names it."""
    if not _tmpfs_available():
        pytest.skip("no mount namespace here")
    disk = tmp_path / "disk"
    run = disk / "run"
    proc = _on_tmpfs(disk, "48k", [str(GENTLE), "--out", str(run), "--set", *TINY],
                     f"ls -a {run}")
    err = proc.stderr.strip().splitlines()
    assert "EXIT=2" in proc.stdout and ".lock" not in proc.stdout, proc.stdout + proc.stderr
    assert err == [f"torchfluid: error: {run}/events.out.tfevents.*: No space left on device"], err


def test_the_event_writer_thread_keeps_a_failed_write_quiet_and_the_logger_names_the_file(
        tmp_path, capsys):
    logger = RunLogger(tmp_path)

    def no_space(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    logger._writer.add_scalar = no_space  # noqa: SLF001 - the writer a full disk would fail
    with pytest.raises(OSError, match="No space left") as caught:
        logger.scalars("metrics", {"x": 1.0}, 0)
    assert caught.value.filename == str(tmp_path / "events.out.tfevents.*")

    class _AsyncWriterThread(threading.Thread):  # TensorBoard's name for its writer thread
        def run(self):
            raise OSError(errno.ENOSPC, "No space left on device")

    thread = _AsyncWriterThread()
    thread.start()
    thread.join()
    assert capsys.readouterr().err == ""
    logger.close()


@pytest.mark.slow
def test_a_full_disk_without_tmpfs(tmp_path, monkeypatch, capsys):
    """The same through a write that fails with ENOSPC at frame 2's metrics.json."""
    write_json = runtime.write_json
    calls = []

    def full(path, data):
        if Path(path).name == "metrics.json" and len(data.get("frames", [])) == 2:
            calls.append(path)
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        write_json(path, data)

    monkeypatch.setattr("torchfluid.run.loop.write_json", full)
    code = main(["-q", "reconstruct", str(GENTLE), "--out", str(tmp_path / "run"), "--set", *TINY])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and calls
    assert err == [f"torchfluid: error: {calls[0]}: No space left on device"]
    assert not [p for p in (tmp_path / "run").iterdir() if p.name.startswith(".metrics")]


def test_the_cpu_allocator_failing_is_out_of_memory_in_one_line(monkeypatch, capsys):
    def allocate(*args, **kwargs):
        raise RuntimeError("[enforce fail at alloc_cpu.cpp:127] err == 0. DefaultCPUAllocator: "
                           "can't allocate memory: you tried to allocate 80000000000 bytes.")

    monkeypatch.setattr("torchfluid.scenes.write_scene", allocate)
    assert main(["synth", str(GENTLE), "--out", "unused"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("torchfluid: error: out of memory ([enforce fail")


def test_a_file_written_onto_a_folder_or_a_device_is_refused_and_the_device_stays(tmp_path):
    fifo = _fifo(tmp_path / "out.json")
    for target, what in ((tmp_path, "a folder"), (fifo, "not a regular file")):
        with pytest.raises(UserError, match=f"{target} is {what}"):
            runtime.write_json(target, {"a": 1})
    assert fifo.is_fifo() and sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]


def test_a_resume_of_a_file_says_it_is_a_file(tmp_path, capsys):
    path = _write(tmp_path / "run", b"x")
    assert main(["reconstruct", str(GENTLE), "--resume", str(path)]) == 2
    assert "it is a file, not a run directory" in capsys.readouterr().err


def test_a_run_name_that_leaves_runs_is_refused(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for name in (str(tmp_path / "elsewhere"), "../up"):
        assert main(["reconstruct", str(GENTLE), "--set", *TINY[:2], f"name={name}"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "must be a relative name under runs/" in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_a_bad_json_target_is_refused_before_the_benchmark_runs(tmp_path, capsys, monkeypatch):
    from torchfluid import checks

    checks.load_all()
    ran = []
    monkeypatch.setitem(checks.BENCHMARKS, "sfs", lambda quick, device: ran.append(1) or {})
    blocker = _write(tmp_path / "file", b"x")
    for target in (tmp_path, blocker / "out.json"):
        assert main(["bench", "sfs", "--quick", "--json", str(target)]) == 2
        assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert ran == []
    assert main(["bench", "sfs", "--quick", "--json", str(tmp_path / "ok.json")]) == 0
    assert ran == [1] and (tmp_path / "ok.json").is_file()


# --------------------------------------------------------------------------- resume


def test_a_checkpoint_of_garbage_is_named_damaged_without_torchs_advice(tmp_path):
    path = _write(tmp_path / "checkpoint_00001.pt", b"garbage\n")
    with pytest.raises(UserError) as info:
        load_checkpoint(path)
    assert str(info.value) == (f"cannot read checkpoint {path}: the file is damaged or not a "
                               "torch.save file (UnpicklingError)")


@pytest.mark.slow
def test_resume_skips_a_truncated_checkpoint_and_says_which_one_it_used(tmp_path, caplog):
    cfg = load_config(GENTLE, [*TINY, "scene.frames=4", "output.checkpoint_every=1",
                               "output.keep_checkpoints=3"])
    straight = reconstruct(cfg, tmp_path / "straight", progress=False)
    run = reconstruct(cfg, tmp_path / "run", progress=False, stop_after=3)
    newest = checkpoints(run)[-1]
    assert newest.name == "checkpoint_00003.pt"
    newest.write_bytes(b"")  # truncated to nothing by a full disk
    reconstruct(cfg, run, progress=False, resume=True)
    assert "cannot read checkpoint" in caplog.text and "checkpoint_00003.pt" in caplog.text
    assert "resuming from checkpoint_00002.pt" in caplog.text
    rows = [{k: v for k, v in r.items() if k != "seconds"}
            for r in json.loads((run / "metrics.json").read_text())["frames"]]
    expected = [{k: v for k, v in r.items() if k != "seconds"}
                for r in json.loads((straight / "metrics.json").read_text())["frames"]]
    assert rows == expected


# --------------------------------------------------------------------------- streams


@pytest.mark.slow
def test_stdout_carries_only_the_run_directory(tmp_path):
    proc = subprocess.run(
        _cli("reconstruct", str(GENTLE), "--out", str(tmp_path / "run"), "--set", *TINY),
        env=ENV, capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines() == [str(tmp_path / "run")]
    assert "fluid sizing" not in proc.stderr  # fixed sizes: nothing to say about them
    quiet = subprocess.run(
        _cli("--quiet", "heights", str(GENTLE), "--out", str(tmp_path / "h"), "--set", *TINY,
             "light.slant_deg=0.81"),
        env=ENV, capture_output=True, text=True, timeout=300,
    )
    assert quiet.returncode == 0 and quiet.stdout.splitlines() == [str(tmp_path / "h")]
    # --quiet keeps the warnings (the paper's light) and drops notes and progress bars
    assert quiet.stderr.startswith("torchfluid: warning: light.slant_deg = 0.81")
    assert "frame/s" not in quiet.stderr and "heights:" not in quiet.stderr


def test_global_options_go_before_or_after_the_command(capsys):
    assert main([]) == 0 and "usage: torchfluid" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0 and capsys.readouterr().out.startswith("torchfluid ")
    for argv in (["--debug", "config", "nope.yaml"], ["config", "nope.yaml", "--debug"]):
        with pytest.raises(UserError, match="config file not found"):
            main(argv)


def test_a_truth_measured_from_another_level_is_warned_about(tmp_path, caplog):
    """Heights measured from the floor (0.5 m on waves of millimetres) would score hundreds of
    times the truth's std; the run goes on, and says how the truth is read."""
    truth = np.random.default_rng(0).normal(0.5, 0.003, (3, 1, 16, 16)).astype(np.float32)
    np.savez(tmp_path / "t.npz", heights=truth)
    args = ["heights", str(GENTLE), "--video", str(_video(tmp_path / "v.mp4")), "--out",
            str(tmp_path / "h"), "--set", *TINY, "video.pixel_size=0.03125",
            f"video.truth={tmp_path / 't.npz'}"]
    with caplog.at_level("WARNING"):
        assert main(args) == 0
    warned = [r.getMessage() for r in caplog.records if "video.truth" in r.getMessage()]
    assert len(warned) == 1 and "average 0.5 m" in warned[0]
    np.savez(tmp_path / "t.npz", heights=truth - truth.mean())
    caplog.clear()
    with caplog.at_level("WARNING"):
        assert main([*args[:5], str(tmp_path / "h2"), *args[6:]]) == 0
    assert not [r for r in caplog.records if "video.truth" in r.getMessage()]
