"""``torchfluid batch``: the videos it finds, the names of their runs, a failed video, resume
(a fake reconstruct: the real runs, local and through Ray, are in tests/test_ray.py)."""

import csv
import json
from pathlib import Path

import pytest

from torchfluid import batch
from torchfluid.cli import main
from torchfluid.errors import UserError, VideoError

GENTLE = Path(__file__).resolve().parent.parent / "configs" / "gentle_waves.yaml"


def _read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _touch(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"x")
    return path


def test_videos_are_paths_and_patterns_in_name_order(tmp_path):
    for name in ("c10.mp4", "c2.mp4", "c1.mp4", "notes.txt"):
        _touch(tmp_path / name)
    (tmp_path / "frames").mkdir()
    found = batch.expand_videos([str(tmp_path / "c*.mp4"), str(tmp_path / "frames"),
                                 str(tmp_path / "c2.mp4")])
    assert [p.name for p in found] == ["c1.mp4", "c2.mp4", "c10.mp4", "frames"]  # c2 once
    assert all(p.is_absolute() for p in found)
    assert batch.run_names([tmp_path / "a" / "x.mp4", tmp_path / "b" / "x.avi"]) == ["x", "x-2"]


@pytest.mark.parametrize(
    "spec, message",
    [("none/*.mp4", "matches no file or folder"), ("none.mp4", "no such video file")],
)
def test_missing_videos_are_user_errors(tmp_path, spec, message):
    with pytest.raises(UserError, match=message):
        batch.expand_videos([str(tmp_path / spec)])


def test_an_empty_video_path_is_not_the_current_folder(tmp_path):
    with pytest.raises(UserError, match="--videos is empty; give a path"):
        batch.expand_videos([str(tmp_path), ""])


def fake_reconstruct(cfg, out, progress=True, *, resume=False):
    """A run that fails on videos named bad*, else writes a complete metrics.json."""
    video = Path(cfg.video.path)
    if video.name.startswith("bad"):
        raise VideoError(f"{video}: cannot be opened as a video\nmore")
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.yaml").write_text("")
    summary = {"seconds_per_frame": 0.5, "frames": 3, "particles": 100,
               "surface_to_target_rmse_mean": 0.001 * len(video.name), "gap_closed_mean": 0.8,
               "warnings": ["w1", "w2"]}
    (out / "metrics.json").write_text(json.dumps({"status": "complete", "summary": summary}))
    return out


def test_batch_records_a_failed_video_and_resumes(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("torchfluid.run.reconstruct", fake_reconstruct)
    monkeypatch.setattr("torchfluid.run.check_resume_config", lambda cfg, run_dir: None)
    clips = [_touch(tmp_path / "in" / n) for n in ("a.mp4", "bad.mp4", "bb.mp4")]
    out = tmp_path / "out"
    argv = ["batch", str(GENTLE), "--videos", str(tmp_path / "in" / "*.mp4"), "--out", str(out)]
    assert main(argv) == 0
    assert capsys.readouterr().out.strip() == str(out / "batch.csv")
    rows = _read_csv(out / "batch.csv")
    assert [(r["run"], r["status"]) for r in rows] == [("a", "ok"), ("bad", "failed"),
                                                       ("bb", "ok")]
    assert rows[1]["message"] == f"{clips[1]}: cannot be opened as a video"
    assert rows[0]["video"] == str(clips[0]) and rows[0]["warnings"] == "w1; w2"
    assert float(rows[2]["surface_to_target_rmse_mean"]) == pytest.approx(0.006)
    assert float(rows[2]["gap_closed_mean"]) == pytest.approx(0.8)
    data = json.loads((out / "batch.json").read_text())
    assert data["videos"] == [str(c) for c in clips] and len(data["runs"]) == 3

    assert main(argv) == 2  # would overwrite the runs: refused
    assert "continue with --resume" in capsys.readouterr().err
    walls = {r["run"]: r["wall_seconds"] for r in rows}
    assert main([*argv, "--resume"]) == 0  # complete runs read back with their wall time
    again = _read_csv(out / "batch.csv")
    assert {r["run"]: r["wall_seconds"] for r in again if r["status"] == "ok"} == {
        k: v for k, v in walls.items() if k != "bad"}


def test_every_run_failing_is_a_user_error(tmp_path, monkeypatch):
    monkeypatch.setattr("torchfluid.run.reconstruct", fake_reconstruct)
    bad = _touch(tmp_path / "bad.mp4")
    with pytest.raises(UserError, match="every batch run failed; the first: .*cannot be opened"):
        batch.run_batch(GENTLE, [str(bad)], tmp_path / "out", progress=False)
    assert json.loads((tmp_path / "out" / "batch.json").read_text())["runs"][0]["status"] == \
        "failed"
