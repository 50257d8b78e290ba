"""Frames in and out: video files and image folders as (T, 1, H, W) float32 grayscale in [0, 1].

Reading is streamed: :class:`VideoSource` decodes one frame at a time and hands out chunks of
``size`` frames (:meth:`VideoSource.chunks`), so a long high-resolution video is never held whole.
Each frame goes through, in order: frame range (``start``/``stop``/``step``), grayscale (luma),
crop ``[top, left, height, width]``, resize ``[height, width]``.

Accepted inputs: video files (:data:`VIDEO_EXTENSIONS`, decoded by FFmpeg through PyAV, which
reports every frame's coded size: a video whose frames change size is refused, not rescaled), a
folder of images (:data:`IMAGE_EXTENSIONS`, read by OpenCV in natural name order: ``f2.png``
before ``f10.png``), or a single image (one frame). 8-bit and 16-bit images are scaled to [0, 1];
colour becomes luma (OpenCV's BGR to grey).

Every problem with the input (missing path, not a video, corrupt bytes, zero frames, a folder with
no images, frames or images of mixed sizes, a crop outside the frame) raises one
:class:`~torchfluid.errors.VideoError` naming the path and what is wrong.

Writing: :func:`write_video` encodes ``.mp4`` files as H.264 (yuv420p, the stream every browser,
notebook and code host plays; FFmpeg's ``libx264`` through PyAV, quality ``crf`` 18, the index at
the file's start for streaming) and ``.avi`` files as MJPG (OpenCV), to a temporary name renamed
into place when complete. Where FFmpeg has no H.264 encoder, ``.mp4`` falls back to OpenCV's MPEG-4
Part 2 (``mp4v``, which browsers do not play), with a warning.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Iterable, Iterator
from fractions import Fraction
from pathlib import Path
from typing import Any

# FFmpeg prints its own diagnostics (e.g. "moov atom not found") to stderr; our errors say it all.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")

import av  # noqa: E402
import cv2  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from torchfluid.errors import VideoError  # noqa: E402
from torchfluid.runtime import atomic_path  # noqa: E402

# OpenCV's image decoders print their own diagnostics too ("IHDR chunk shall be first"),
# whichever module imported cv2 first; our errors say it all.
cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)

log = logging.getLogger(__name__)

VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg", ".wmv")
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm")
#: Codec used by :func:`write_video` per file suffix (``h264``: the first of
#: :data:`H264_ENCODERS` that opens; OpenCV's ``mp4v`` where none does).
WRITE_CODECS = {".mp4": "h264", ".avi": "MJPG"}
#: FFmpeg's H.264 encoders, in the order :func:`write_video` tries them.
H264_ENCODERS = ("libx264", "libopenh264", "h264")
#: libx264's constant rate factor for written videos (0 lossless, 23 FFmpeg's default; 18 is
#: about visually lossless).
H264_CRF = 18
#: Frame rate assumed for image folders and videos that do not state one.
DEFAULT_FPS = 25.0

_ACCEPTED = (
    f"a video file ({', '.join(VIDEO_EXTENSIONS)}), a folder of images "
    f"({', '.join(IMAGE_EXTENSIONS)}) or one image"
)


def natural_key(name: str) -> list[Any]:
    """Sort key putting ``f2`` before ``f10``."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def _ordinal(n: int) -> str:
    suffix = "th" if 10 <= n % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(n % 10, "th")
    return f"{n}{suffix}"


def _reason(exc: Exception) -> str:
    """What FFmpeg said, without the path it names again."""
    reason = getattr(exc, "strerror", None) or str(exc).strip().splitlines()[0]
    return str(reason).lower()


def _to_gray_unit(image: np.ndarray, where: str) -> np.ndarray:
    """An OpenCV image (H, W[, C]) of any depth -> (H, W) float32 in [0, 1]."""
    if image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    elif image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    elif image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    elif image.ndim != 2:
        raise VideoError(f"{where}: unsupported image layout {image.shape}")
    if image.dtype == np.uint8:
        return image.astype(np.float32) / 255.0
    if image.dtype == np.uint16:
        return image.astype(np.float32) / 65535.0
    if np.issubdtype(image.dtype, np.floating):
        return np.clip(image.astype(np.float32), 0.0, 1.0)
    raise VideoError(f"{where}: unsupported pixel type {image.dtype}")


class VideoSource:
    """A video file, image folder or image, read as a stream of grayscale frames.

    Args:
        path: the video file, image folder or image.
        resize: ``[height, width]`` of the output frames (after cropping), or None.
        crop: ``[top, left, height, width]`` in source pixels, or None.
        start: first frame to read.
        stop: frame to stop before, or None for the end.
        step: read every ``step``-th frame.
        fps: frame rate of the file; None reads it from the file (images and files without one:
            :data:`DEFAULT_FPS`).

    Attributes:
        path: the input path.
        kind: ``"video"``, ``"images"`` or ``"image"``.
        file_fps: frame rate of the file.
        fps: rate of the frames handed out (``file_fps / step``).
        frame_count: number of frames handed out, or None where the file does not say.
        source_size: (H, W) of the stored frames.
        frame_size: (H, W) of the frames handed out.

    Raises:
        VideoError: the input cannot be read as frames (see the module doc).

    >>> src = VideoSource("clip.mp4", resize=[64, 64])  # doctest: +SKIP
    >>> for chunk in src.chunks(16):  # doctest: +SKIP
    ...     chunk.shape  # (<=16, 1, 64, 64) float32 in [0, 1]
    """

    def __init__(
        self,
        path: str | Path,
        *,
        resize: list[int] | tuple[int, int] | None = None,
        crop: list[int] | tuple[int, int, int, int] | None = None,
        start: int = 0,
        stop: int | None = None,
        step: int = 1,
        fps: float | None = None,
    ) -> None:
        self.path = Path(path)
        if start < 0 or step < 1 or (stop is not None and stop < 0):
            raise VideoError(
                f"{self.path}: bad frame range start={start} stop={stop} step={step} "
                "(need start >= 0, stop >= 0 or None, step >= 1)"
            )
        self.start, self.stop, self.step = int(start), stop, int(step)
        self.crop = None if crop is None else tuple(int(v) for v in crop)
        self.resize = None if resize is None else tuple(int(v) for v in resize)
        if self.resize is not None and (len(self.resize) != 2 or min(self.resize) < 1):
            raise VideoError(f"{self.path}: resize must be [height, width] >= 1, got {resize}")
        if self.crop is not None and (
            len(self.crop) != 4 or min(self.crop[2:]) < 1 or min(self.crop[:2]) < 0
        ):
            raise VideoError(
                f"{self.path}: crop must be [top, left, height, width] (top, left >= 0; "
                f"height, width >= 1), got {crop}"
            )
        self._images: list[Path] = []
        self._open(fps)

    @classmethod
    def from_config(cls, cfg, path: str | Path | None = None) -> VideoSource:
        """From a :class:`~torchfluid.config.VideoConfig` (``path`` overrides ``cfg.path``)."""
        path = path if path is not None else cfg.path
        if path is None:
            raise VideoError("no video path given (set video.path or pass --video)")
        return cls(
            path,
            resize=cfg.resize,
            crop=cfg.crop,
            start=cfg.start,
            stop=cfg.stop,
            step=cfg.step,
            fps=cfg.fps,
        )

    # ------------------------------------------------------------------ opening

    def _open(self, fps: float | None) -> None:
        p = self.path
        if not p.exists():
            raise VideoError(f"video path not found: {p}")
        if not p.is_dir() and not p.is_file():
            raise VideoError(f"{p} is neither a file nor a folder (a pipe, socket or device); "
                             "give a video file, a folder of images or one image")
        total: int | None
        if p.is_dir():
            self.kind = "images"
            # hidden files (macOS's ._NAME resource forks among them) are no frames
            self._images = sorted(
                (f for f in p.iterdir() if f.is_file() and not f.name.startswith(".")
                 and f.suffix.lower() in IMAGE_EXTENSIONS),
                key=lambda f: natural_key(f.name),
            )
            if not self._images:
                raise VideoError(
                    f"image folder {p} holds no images; accepted: {', '.join(IMAGE_EXTENSIONS)}"
                )
            first = self._read_image(self._images[0])
            self._check_image_sizes(first.shape)
            total = len(self._images)
            file_fps = DEFAULT_FPS
        elif p.suffix.lower() in IMAGE_EXTENSIONS:
            self.kind = "image"
            self._images = [p]
            first = self._read_image(p)
            total = 1
            file_fps = DEFAULT_FPS
        elif p.suffix.lower() in VIDEO_EXTENSIONS:
            self.kind = "video"
            with self._container() as container:
                stream = container.streams.video[0]
                count = int(stream.frames or 0)
                rate = stream.average_rate or stream.guessed_rate
                file_fps = float(rate) if rate else DEFAULT_FPS
                frame = next(self._decode(container), None)
            if frame is None:
                raise VideoError(f"video {p} has zero frames")
            self._check_keyframe_sizes((frame.height, frame.width))
            first = _to_gray_unit(frame.to_ndarray(format="bgr24"), str(p))
            total = count if count > 0 else None
            if not np.isfinite(file_fps) or file_fps <= 0:
                file_fps = DEFAULT_FPS
        else:
            raise VideoError(f"{p} is not a video: expected {_ACCEPTED}")
        self.file_fps = float(fps) if fps is not None else file_fps
        self.fps = self.file_fps / self.step
        self.source_size = (int(first.shape[0]), int(first.shape[1]))
        self._check_crop()
        self.frame_size = self._out_size()
        self.frame_count: int | None = None
        if total is not None:
            end = total if self.stop is None else min(self.stop, total)
            self.frame_count = len(range(self.start, end, self.step))
            if self.frame_count == 0:
                raise VideoError(
                    f"{p}: no frames selected (it has {total}; start={self.start}, "
                    f"stop={self.stop}, step={self.step})"
                )

    def _container(self) -> av.container.InputContainer:
        """The opened video file (PyAV), with a video stream."""
        try:
            container = av.open(str(self.path))
        except (av.FFmpegError, UnicodeDecodeError) as exc:
            raise VideoError(
                f"video {self.path} cannot be opened: the file is corrupt, empty or truncated, or "
                f"not a video FFmpeg can read ({_reason(exc)})"
            ) from None
        if not container.streams.video:
            container.close()
            raise VideoError(
                f"video {self.path} cannot be used: FFmpeg reads it as a file with no video stream "
                "(audio, subtitles or data only); give a video file or a folder of images"
            )
        return container

    def _decode(self, container: av.container.InputContainer) -> Iterator[av.VideoFrame]:
        """Every frame of the video stream, decoded; a decoding error is a VideoError."""
        stream = container.streams.video[0]
        index = 0
        try:
            for frame in container.decode(stream):
                yield frame
                index += 1
        except av.FFmpegError as exc:
            raise VideoError(
                f"video {self.path}: frame {index} cannot be decoded, the file is corrupt or "
                f"truncated ({_reason(exc)})"
            ) from None

    def _check_keyframe_sizes(self, size: tuple[int, int]) -> None:
        """Decode the key frames alone (a frame size can only change at one) and refuse a video
        whose frames change size, before any frame is used."""
        with self._container() as container:
            stream = container.streams.video[0]
            stream.codec_context.skip_frame = "NONKEY"
            for index, frame in enumerate(self._decode(container)):
                if (frame.height, frame.width) != size:
                    raise VideoError(
                        f"video {self.path}: a key frame (the {_ordinal(index + 1)}) is "
                        f"{frame.height}x{frame.width} (HxW) but the first frame is "
                        f"{size[0]}x{size[1]}; all frames must have the same size (re-encode it "
                        "at one size)"
                    )

    def _check_image_sizes(self, size: tuple[int, int]) -> None:
        """Read every image's size from its header (Pillow), and refuse a folder of mixed sizes
        before any image is used."""
        from PIL import Image

        for f in self._images[1:]:
            try:
                with Image.open(f) as image:
                    w, h = image.size
            except OSError:
                continue  # not readable by Pillow: OpenCV says what is wrong when it reads it
            if (h, w) != tuple(size):
                raise VideoError(
                    f"image folder {self.path}: {f.name} is {h}x{w} (HxW) but "
                    f"{self._images[0].name} is {size[0]}x{size[1]}; all images must have the "
                    "same size"
                )

    def _read_image(self, f: Path) -> np.ndarray:
        image = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise VideoError(f"image {f} cannot be decoded: the file is corrupt or not an image")
        return _to_gray_unit(image, str(f))

    def _check_crop(self) -> None:
        if self.crop is None:
            return
        top, left, h, w = self.crop
        H, W = self.source_size
        if top + h > H or left + w > W:
            raise VideoError(
                f"{self.path}: crop [top={top}, left={left}, height={h}, width={w}] falls outside "
                f"its {H}x{W} (HxW) frames"
            )

    def _out_size(self) -> tuple[int, int]:
        if self.resize is not None:
            return (self.resize[0], self.resize[1])
        if self.crop is not None:
            return (self.crop[2], self.crop[3])
        return self.source_size

    # ------------------------------------------------------------------ reading

    def _transform(self, gray: np.ndarray) -> np.ndarray:
        if self.crop is not None:
            top, left, h, w = self.crop
            gray = gray[top : top + h, left : left + w]
        if self.resize is not None:
            h, w = self.resize
            shrink = h * w < gray.shape[0] * gray.shape[1]
            gray = cv2.resize(
                gray, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
            )
        return np.ascontiguousarray(gray, dtype=np.float32)

    def _raw_frames(self) -> Iterator[np.ndarray]:
        """Selected frames as (H, W) float32, before crop and resize."""
        if self.kind in ("images", "image"):
            end = len(self._images) if self.stop is None else min(self.stop, len(self._images))
            for index in range(self.start, end, self.step):
                f = self._images[index]
                gray = self._read_image(f)
                if gray.shape != self.source_size:
                    raise VideoError(
                        f"image folder {self.path}: {f.name} is {gray.shape[0]}x{gray.shape[1]} "
                        f"(HxW) but {self._images[0].name} is "
                        f"{self.source_size[0]}x{self.source_size[1]}; all images must have the "
                        "same size"
                    )
                yield gray
            return
        with self._container() as container:
            for index, frame in enumerate(self._decode(container)):
                if self.stop is not None and index >= self.stop:
                    break
                if (frame.height, frame.width) != self.source_size:
                    raise VideoError(
                        f"video {self.path}: frame {index} is {frame.height}x{frame.width} (HxW) "
                        f"but earlier frames are {self.source_size[0]}x{self.source_size[1]}; "
                        "all frames must have the same size (re-encode it at one size)"
                    )
                if index >= self.start and (index - self.start) % self.step == 0:
                    yield _to_gray_unit(frame.to_ndarray(format="bgr24"), str(self.path))

    def frames(self) -> Iterator[np.ndarray]:
        """The selected frames one by one, (H, W) float32 in [0, 1] after crop and resize."""
        n = 0
        for gray in self._raw_frames():
            n += 1
            yield self._transform(gray)
        if n == 0:
            raise VideoError(
                f"{self.path}: no frames could be read (start={self.start}, stop={self.stop}, "
                f"step={self.step})"
            )

    def chunks(
        self, size: int = 16, device: torch.device | str | None = None
    ) -> Iterator[torch.Tensor]:
        """The frames as (n, 1, H, W) float32 tensors of ``n <= size`` frames, in order.

        Each call starts again from the first selected frame.
        """
        if size < 1:
            raise ValueError(f"chunk size must be >= 1, got {size}")
        h, w = self.frame_size
        buf = np.empty((size, 1, h, w), np.float32)
        n = 0
        for frame in self.frames():
            buf[n, 0] = frame
            n += 1
            if n == size:
                yield torch.from_numpy(buf.copy()).to(device)
                n = 0
        if n:
            yield torch.from_numpy(buf[:n].copy()).to(device)

    def __repr__(self) -> str:
        return (
            f"VideoSource({str(self.path)!r}, kind={self.kind}, frames={self.frame_count}, "
            f"size={self.frame_size}, fps={self.fps:g})"
        )


def open_video(path: str | Path, **kwargs: Any) -> VideoSource:
    """:class:`VideoSource` of ``path`` (keyword arguments as there)."""
    return VideoSource(path, **kwargs)


def read_frames(path: str | Path, **kwargs: Any) -> torch.Tensor:
    """All selected frames of a (small) input at once, (T, 1, H, W) float32 in [0, 1].

    >>> frames = read_frames("clip.mp4", stop=10)  # doctest: +SKIP
    """
    return torch.cat(list(VideoSource(path, **kwargs).chunks(64)))


def _to_bgr_uint8(chunk: Any) -> np.ndarray:
    """(T, C, H, W), C in {1, 3} (RGB), float in [0, 1] or uint8 -> (T, H, W, 3) BGR uint8."""
    if isinstance(chunk, torch.Tensor):
        chunk = chunk.detach().cpu().numpy()
    arr = np.asarray(chunk)
    if arr.ndim == 3:
        arr = arr[:, None]
    if arr.ndim != 4 or arr.shape[1] not in (1, 3):
        raise ValueError(f"frames must have shape (T, 1 or 3, H, W), got {arr.shape}")
    if arr.dtype != np.uint8:
        if not np.issubdtype(arr.dtype, np.floating):
            raise TypeError(f"frames must be float in [0, 1] or uint8, got {arr.dtype}")
        arr = np.round(np.clip(arr, 0.0, 1.0) * 255.0).astype(np.uint8)
    arr = np.transpose(arr, (0, 2, 3, 1))
    if arr.shape[-1] == 1:
        return np.ascontiguousarray(np.repeat(arr, 3, axis=-1))
    return np.ascontiguousarray(arr[..., ::-1])


def _h264_stream(container: Any, fps: float, width: int, height: int) -> Any | None:
    """An H.264 yuv420p stream of ``container``, opened with the first encoder of
    :data:`H264_ENCODERS` that FFmpeg has and can open; None where none can."""
    rate = Fraction(fps).limit_denominator(1001)
    for name in H264_ENCODERS:
        try:
            stream = container.add_stream(name, rate=rate)
        except (av.error.FFmpegError, ValueError):  # not in this FFmpeg build
            continue
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        if stream.codec_context.name == "libx264":
            stream.options = {"crf": str(H264_CRF), "preset": "medium"}
        try:
            stream.codec_context.open()
        except av.error.FFmpegError:  # listed but unusable here (e.g. a GPU encoder)
            continue
        return stream
    return None


def _encode_h264(tmp: Path, frames: Iterable[Any], fps: float, name: str) -> int | None:
    """Encode ``frames`` as H.264 into ``tmp``; the frame count, or None where no H.264 encoder
    opens (nothing is written then)."""
    written = 0
    container = av.open(str(tmp), "w", format="mp4", options={"movflags": "+faststart"})
    stream = None
    try:
        size = None
        for chunk in frames:
            rgb = _to_bgr_uint8(chunk)[..., ::-1]
            if stream is None:
                size = _check_even(rgb.shape[1:3], name, "h264")
                stream = _h264_stream(container, fps, size[1], size[0])
                if stream is None:
                    return None
            if rgb.shape[1:3] != size:
                raise ValueError(
                    f"all frames must have the same size; got {rgb.shape[1:3]} after {size}"
                )
            for image in rgb:
                frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
                container.mux(stream.encode(frame.reformat(format="yuv420p")))
                written += 1
        if stream is not None:
            container.mux(stream.encode(None))
    finally:
        container.close()
    return written


def _check_even(size: tuple[int, int], name: str, codec: str) -> tuple[int, int]:
    if size[0] % 2 or size[1] % 2:
        raise VideoError(
            f"cannot write {name}: its codec {codec} needs an even frame height and width, got "
            f"{size[0]}x{size[1]} (HxW)"
        )
    return size


def _encode_opencv(tmp: Path, frames: Iterable[Any], fps: float, name: str, codec: str) -> int:
    """Encode ``frames`` with OpenCV's ``codec`` (a fourcc) into ``tmp``; the frame count."""
    written = 0
    writer = None
    size = None
    try:
        for chunk in frames:
            bgr = _to_bgr_uint8(chunk)
            if writer is None:
                size = _check_even(bgr.shape[1:3], name, codec)
                writer = cv2.VideoWriter(
                    str(tmp), cv2.VideoWriter_fourcc(*codec), float(fps), (size[1], size[0]), True
                )
                if not writer.isOpened():
                    raise VideoError(f"cannot write {name}: OpenCV failed to open codec {codec}")
            if bgr.shape[1:3] != size:
                raise ValueError(
                    f"all frames must have the same size; got {bgr.shape[1:3]} after {size}"
                )
            for frame in bgr:
                writer.write(frame)
                written += 1
    finally:
        if writer is not None:
            writer.release()
    return written


def write_video(
    path: str | Path,
    frames: Iterable[Any] | torch.Tensor | np.ndarray,
    fps: float = DEFAULT_FPS,
) -> int:
    """Encode frames to ``path`` (``.mp4``: H.264 yuv420p, ``.avi``: MJPG), atomically.

    Args:
        path: output file; its suffix picks the codec (:data:`WRITE_CODECS`).
        frames: one (T, C, H, W) tensor/array, or an iterable of them (chunks), C = 1 (gray) or
            3 (RGB), float in [0, 1] or uint8. All frames must have the same size, with even
            H and W (H.264 in yuv420p needs them; OpenCV's encoders silently crop odd sizes, so
            odd ones are refused).
        fps: frame rate.

    Returns:
        The number of frames written.

    >>> import tempfile, pathlib
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "out.mp4"
    >>> write_video(path, torch.rand(10, 1, 32, 32), fps=25)
    10
    >>> with av.open(str(path)) as f:
    ...     f.streams.video[0].codec_context.name, f.streams.video[0].codec_context.pix_fmt
    ('h264', 'yuv420p')
    """
    path = Path(path)
    codec = WRITE_CODECS.get(path.suffix.lower())
    if codec is None:
        raise VideoError(f"cannot write {path}: choose a .mp4 (H.264) or .avi (MJPG) file name")
    if fps <= 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    if isinstance(frames, (torch.Tensor, np.ndarray)):
        frames = [frames]
    frames = iter(frames)
    with atomic_path(path) as tmp:
        if codec == "h264":
            first = next(frames, None)
            if first is None:
                raise ValueError(f"no frames to write to {path}")
            written = _encode_h264(tmp, _chain(first, frames), fps, str(path))
            if written is None:
                log.warning(
                    "%s: no H.264 encoder opens in this FFmpeg (tried %s); writing MPEG-4 Part 2 "
                    "(mp4v) with OpenCV, which browsers do not play",
                    path, ", ".join(H264_ENCODERS),
                )
                written = _encode_opencv(tmp, _chain(first, frames), fps, str(path), "mp4v")
        else:
            written = _encode_opencv(tmp, frames, fps, str(path), codec)
        if written == 0:
            raise ValueError(f"no frames to write to {path}")
    return written


def _chain(first: Any, rest: Iterator[Any]) -> Iterator[Any]:
    yield first
    yield from rest
