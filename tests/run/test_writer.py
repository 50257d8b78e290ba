"""The background writer: order, bounded queue, errors raised in the loop's thread; a run that
writes the same files with it as without it, whose checkpoints hold their own frames' rows while
the writer lags, and that fails in one line when finishing a frame fails."""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import pytest

import torchfluid.run.loop as loop
import torchfluid.run.outputs as outputs
from torchfluid.cli import main
from torchfluid.config import load_config
from torchfluid.errors import UserError
from torchfluid.io.ply import read_ply
from torchfluid.pipeline import Reconstructor
from torchfluid.run import checkpoints, load_checkpoint, reconstruct
from torchfluid.run.writer import BackgroundWriter


def test_jobs_run_in_order_off_the_callers_thread():
    seen = []
    with BackgroundWriter() as writer:
        for k in range(20):
            writer.submit(lambda k=k: seen.append((k, threading.current_thread().name)))
        writer.flush()
        assert [k for k, _ in seen] == list(range(20))
    assert {name for _, name in seen} == {"torchfluid-writer"}


def test_a_full_queue_holds_the_caller_back():
    gate, queued = threading.Event(), threading.Event()
    writer = BackgroundWriter(depth=1)
    writer.submit(gate.wait)  # running: holds the thread
    writer.submit(lambda: None)  # waiting: fills the queue

    def third():
        writer.submit(lambda: None)
        queued.set()

    caller = threading.Thread(target=third)
    caller.start()
    assert not queued.wait(0.3)  # blocked while the queue is full
    gate.set()
    assert queued.wait(5)
    caller.join()
    writer.close()


def test_an_error_reaches_the_caller_and_stops_later_jobs():
    done = []
    writer = BackgroundWriter()
    writer.submit(lambda: (_ for _ in ()).throw(OSError("No space left on device")))
    writer.submit(done.append, 1)  # after a failure nothing more is written
    with pytest.raises(OSError, match="No space left"):
        writer.flush()
    assert done == []
    writer.close()


def test_after_an_error_every_later_job_is_skipped():
    done = []
    writer = BackgroundWriter()
    writer.submit(lambda: (_ for _ in ()).throw(OSError("No space left on device")))
    with pytest.raises(OSError):
        writer.flush()
    writer.submit(done.append, 1)  # the error was raised; the run is still broken
    writer.flush()
    writer.close()
    assert done == []


def test_close_with_discard_skips_what_waits():
    gate, done = threading.Event(), []
    writer = BackgroundWriter()
    writer.submit(gate.wait)  # running
    writer.submit(done.append, 1)  # waiting
    threading.Timer(0.2, gate.set).start()
    writer.close(discard=True)  # returns once the running job is done
    assert done == []


def test_disabled_runs_in_place():
    seen = []
    writer = BackgroundWriter(enabled=False)
    writer.submit(lambda: seen.append(threading.current_thread().name))
    assert seen == [threading.current_thread().name]
    writer.close()


@pytest.mark.slow
def test_a_run_writes_the_same_with_and_without_it(tiny_config, tmp_path):
    runs = {}
    for background in (True, False):
        cfg = load_config(tiny_config, [
            f"output.background={str(background).lower()}", "output.image_every=2",
            "output.render_video=true", "output.meshes=true", "output.checkpoint_every=1",
            "output.keep_checkpoints=10",
        ])
        runs[background] = reconstruct(cfg, tmp_path / str(background), progress=False)
    rows = {}
    for background, run in runs.items():
        metrics = json.loads((run / "metrics.json").read_text())
        assert metrics["status"] == "complete"
        rows[background] = [{k: v for k, v in r.items() if k != "seconds"}
                            for r in metrics["frames"]]
        assert (run / "render.mp4").stat().st_size > 0
    assert rows[True] == rows[False]
    for name in ("frame_00000.ply", "frame_00002.ply"):
        a = read_ply(runs[True] / "particles" / name)
        b = read_ply(runs[False] / "particles" / name)
        assert a.keys() == b.keys() and all((a[k] == b[k]).all() for k in a)
        # the meshes of the writer's child process are those of the loop's splashsurf
        mesh = (runs[True] / "meshes" / name).read_bytes()
        assert mesh == (runs[False] / "meshes" / name).read_bytes()
    for background, run in runs.items():  # every checkpoint holds the rows of its own frames
        for path in checkpoints(run):
            payload = load_checkpoint(path)
            assert len(payload["rows"]) == payload["frames_done"], (background, path.name)


@pytest.mark.slow
def test_checkpoints_hold_their_frames_rows_while_the_writer_lags(tiny_config, tmp_path,
                                                                  monkeypatch):
    write = outputs.FrameOutputs.write

    def slow_write(self, *args, **kwargs):
        time.sleep(0.2)  # the loop simulates frames ahead of the writer
        write(self, *args, **kwargs)

    monkeypatch.setattr(outputs.FrameOutputs, "write", slow_write)
    cfg = load_config(tiny_config, ["output.background=true", "output.checkpoint_every=1",
                                    "output.keep_checkpoints=10"])
    run = reconstruct(cfg, tmp_path / "run", progress=False)
    payloads = [load_checkpoint(path) for path in checkpoints(run)]
    assert [p["frames_done"] for p in payloads] == [1, 2, 3]  # one after every frame
    for payload in payloads:
        assert [r["frame"] for r in payload["rows"]] == list(range(payload["frames_done"]))


@pytest.mark.slow
def test_an_error_finishing_a_frame_fails_the_run_in_one_line(tiny_config, tmp_path,
                                                              monkeypatch, capsys):
    frame_metrics = loop.frame_metrics

    def fail_on_frame_2(rec, result, *args):
        if result.frame == 2:
            raise UserError("cannot score frame 2")
        return frame_metrics(rec, result, *args)

    monkeypatch.setattr(loop, "frame_metrics", fail_on_frame_2)
    run = tmp_path / "run"
    assert main(["-q", "reconstruct", str(tiny_config), "--out", str(run)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.strip().splitlines()[-1].endswith("cannot score frame 2")
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["status"] == "failed" and "cannot score frame 2" in metrics["error"]
    assert [r["frame"] for r in metrics["frames"]] == [0, 1]


@pytest.mark.slow
def test_a_second_ctrl_c_aborts_without_finishing_what_the_writer_holds(tiny_config, tmp_path,
                                                                        monkeypatch):
    write = outputs.FrameOutputs.write

    def slow_write(self, *args, **kwargs):
        time.sleep(1.0)  # the writer is still at frame 0 when the loop has simulated frame 2
        write(self, *args, **kwargs)

    reconstruct_frame = Reconstructor.reconstruct_frame

    def ctrl_c_twice_on_frame_2(rec, *args):
        state, result = reconstruct_frame(rec, *args)
        if result.frame == 2:
            os.kill(os.getpid(), signal.SIGINT)  # stop after this frame
            os.kill(os.getpid(), signal.SIGINT)  # no: abort at once
        return state, result

    monkeypatch.setattr(outputs.FrameOutputs, "write", slow_write)
    monkeypatch.setattr(Reconstructor, "reconstruct_frame", ctrl_c_twice_on_frame_2)
    run = tmp_path / "run"
    assert main(["-q", "reconstruct", str(tiny_config), "--out", str(run), "--set",
                 "output.background=true", "output.checkpoint_every=1"]) == 130
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["status"] == "aborted"
    assert len(metrics["frames"]) == 1  # the writer's job running then; frame 1 waited
    for path in checkpoints(run):
        payload = load_checkpoint(path)
        assert len(payload["rows"]) == payload["frames_done"]
