"""Video I/O: round trips through H.264/MJPG and image folders, streaming, and each bad input."""

import logging

import av
import cv2
import numpy as np
import pytest
import torch

import torchfluid.io.video as video
from torchfluid.cli import main
from torchfluid.errors import VideoError
from torchfluid.io.video import VideoSource, natural_key, read_frames, write_video


def ramp_frames(t=6, h=24, w=32):
    """Frames whose brightness grows with time: (T, 1, H, W) float in [0, 1]."""
    base = torch.linspace(0.1, 0.9, t).view(t, 1, 1, 1)
    return base.expand(t, 1, h, w).clone()


@pytest.mark.parametrize("name", ["clip.mp4", "clip.avi"])
def test_write_then_read_round_trip(tmp_path, name):
    frames = ramp_frames()
    path = tmp_path / name
    assert write_video(path, [frames[:4], frames[4:]], fps=10) == 6
    src = VideoSource(path)
    assert (src.frame_count, src.frame_size, src.fps) == (6, (24, 32), 10.0)
    got = read_frames(path)
    assert got.shape == (6, 1, 24, 32) and got.dtype == torch.float32
    assert torch.allclose(got.mean(dim=(1, 2, 3)), frames.mean(dim=(1, 2, 3)), atol=0.03)
    assert not list(tmp_path.glob(".*")), "the temporary file must be renamed away"


def _codec(path) -> tuple[str, str, tuple[int, int], int]:
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        frames = sum(1 for _ in container.decode(stream))
        ctx = stream.codec_context
        return ctx.name, ctx.pix_fmt, (ctx.height, ctx.width), frames


def test_mp4_is_h264_yuv420p(tmp_path):
    """What browsers play: H.264 in yuv420p, every frame decodable."""
    rgb = torch.rand(7, 3, 24, 40)
    assert write_video(tmp_path / "v.mp4", rgb, fps=30) == 7
    assert _codec(tmp_path / "v.mp4") == ("h264", "yuv420p", (24, 40), 7)
    got = read_frames(tmp_path / "v.mp4")
    gray = (0.299 * rgb[:, 0] + 0.587 * rgb[:, 1] + 0.114 * rgb[:, 2])[:, None]
    assert (got - gray).abs().mean() < 0.05  # crf 18 on noise: close, not exact
    with pytest.raises(VideoError, match="codec h264 needs an even frame height and width"):
        write_video(tmp_path / "odd.mp4", np.zeros((2, 1, 8, 9)), fps=5)


@pytest.mark.parametrize("encoders", [("no_such_encoder",), ("h264_nvenc",)])
def test_mp4_without_an_h264_encoder_falls_back_to_mp4v(tmp_path, monkeypatch, caplog, encoders):
    """An FFmpeg without an H.264 encoder (or with one that cannot open here, as a GPU encoder on
    a machine without the GPU) still gets its video, in OpenCV's mp4v, and a warning."""
    monkeypatch.setattr(video, "H264_ENCODERS", encoders)
    with caplog.at_level(logging.WARNING, logger="torchfluid.io.video"):
        assert write_video(tmp_path / "v.mp4", ramp_frames(), fps=10) == 6
    assert _codec(tmp_path / "v.mp4")[0] == "mpeg4"
    assert "no H.264 encoder opens" in caplog.text and "browsers do not play" in caplog.text
    assert not list(tmp_path.glob(".*")), "the temporary file must be renamed away"


def test_write_accepts_rgb_uint8_and_rejects_bad_shapes(tmp_path):
    rgb = np.zeros((2, 3, 16, 16), np.uint8)
    rgb[:, 0] = 200  # red
    write_video(tmp_path / "rgb.avi", rgb, fps=5)
    gray = read_frames(tmp_path / "rgb.avi")
    assert abs(gray.mean().item() - 0.299 * 200 / 255) < 0.03
    with pytest.raises(ValueError, match=r"\(T, 1 or 3, H, W\)"):
        write_video(tmp_path / "bad.mp4", np.zeros((2, 2, 8, 8)), fps=5)
    with pytest.raises(VideoError, match=r"\.mp4"):
        write_video(tmp_path / "bad.mkv", np.zeros((2, 1, 8, 8)), fps=5)
    with pytest.raises(VideoError, match="needs an even frame height and width, got 9x8"):
        write_video(tmp_path / "odd.avi", np.zeros((2, 1, 9, 8)), fps=5)


def write_images(folder, names, sizes):
    folder.mkdir()
    for k, (name, (h, w)) in enumerate(zip(names, sizes, strict=True)):
        cv2.imwrite(str(folder / name), np.full((h, w), 20 * k, np.uint8))


def test_image_folder_natural_order_range_crop_resize(tmp_path):
    names = [f"f{i}.png" for i in (10, 2, 1, 3)]
    write_images(tmp_path / "imgs", names, [(20, 30)] * 4)
    assert sorted(names, key=natural_key) == ["f1.png", "f2.png", "f3.png", "f10.png"]
    src = VideoSource(tmp_path / "imgs", start=1, step=2, crop=[2, 4, 10, 20], resize=[5, 10])
    assert (src.frame_count, src.frame_size, src.fps) == (2, (5, 10), 12.5)
    got = torch.cat(list(src.chunks(1)))
    # natural order: f1 (k=2), f2 (k=1), f3 (k=3), f10 (k=0); start=1, step=2 -> f2, f10
    assert got.shape == (2, 1, 5, 10)
    assert torch.allclose(got[:, 0, 0, 0], torch.tensor([20.0, 0.0]) / 255)


def test_chunks_stream_in_pieces(tmp_path):
    write_video(tmp_path / "v.avi", ramp_frames(t=7), fps=25)
    sizes = [c.shape[0] for c in VideoSource(tmp_path / "v.avi").chunks(3)]
    assert sizes == [3, 3, 1]


# ----------------------------------------------------------------------------- bad input


def test_missing_path(tmp_path):
    with pytest.raises(VideoError, match="not found: .*nope.mp4"):
        VideoSource(tmp_path / "nope.mp4")


def test_not_a_video(tmp_path):
    path = tmp_path / "notes.txt"
    path.write_text("hello")
    with pytest.raises(VideoError, match=r"notes.txt is not a video: expected .*\.mp4"):
        VideoSource(path)


def test_corrupt_bytes(tmp_path):
    path = tmp_path / "broken.mp4"
    path.write_bytes(b"\x00garbage" * 200)
    with pytest.raises(VideoError, match="broken.mp4 cannot be opened: the file is corrupt"):
        VideoSource(path)


def test_zero_frames(tmp_path):
    path = tmp_path / "empty.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25, (16, 16), True)
    writer.release()
    with pytest.raises(VideoError, match="empty.avi has zero frames"):
        VideoSource(path)


def test_frame_range_selecting_nothing(tmp_path):
    write_video(tmp_path / "v.avi", ramp_frames(t=3), fps=25)
    with pytest.raises(VideoError, match="no frames selected"):
        VideoSource(tmp_path / "v.avi", start=5)


def test_folder_without_images(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "readme.txt").write_text("x")
    with pytest.raises(VideoError, match="holds no images; accepted: .png"):
        VideoSource(tmp_path / "docs")


def test_images_of_mixed_sizes(tmp_path):
    write_images(tmp_path / "imgs", ["a.png", "b.png"], [(8, 8), (8, 12)])
    with pytest.raises(VideoError, match="b.png is 8x12 .* but a.png is 8x8; all images"):
        read_frames(tmp_path / "imgs")


def test_corrupt_image_in_folder(tmp_path):
    write_images(tmp_path / "imgs", ["a.png"], [(8, 8)])
    (tmp_path / "imgs" / "b.png").write_bytes(b"not a png")
    with pytest.raises(VideoError, match="b.png cannot be decoded"):
        read_frames(tmp_path / "imgs")


def test_an_image_broken_after_its_signature_adds_no_opencv_message(tmp_path, capfd):
    write_images(tmp_path / "imgs", ["a.png"], [(8, 8)])
    (tmp_path / "imgs" / "b.png").write_bytes(b"\x89PNG\r\n\x1a\nxx")
    with pytest.raises(VideoError, match="b.png cannot be decoded"):
        read_frames(tmp_path / "imgs")
    assert capfd.readouterr().err == ""


def test_crop_outside_frame(tmp_path):
    write_images(tmp_path / "imgs", ["a.png"], [(8, 8)])
    with pytest.raises(VideoError, match=r"falls outside its 8x8"):
        VideoSource(tmp_path / "imgs", crop=[4, 4, 8, 8])


def test_cli_bad_video_is_one_line_exit_2(tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("scene: {resolution: 16, frames: 2}\n")
    rc = main(
        [
            "heights",
            str(cfg),
            "--video",
            str(tmp_path / "missing.mp4"),
            "--out",
            str(tmp_path / "run"),
        ]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "video path not found" in err[0]
