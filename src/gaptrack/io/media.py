"""Frames in and out: images and videos through OpenCV, with clear errors.

Every reader yields grey or colour frames exactly as stored (uint8 or uint16); callers
convert. Videos are streamed frame by frame, never held in memory whole.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from gaptrack.errors import InputError
from gaptrack.io.atomic import atomic_path

# FFmpeg's own log lines (e.g. "moov atom not found") would duplicate our one-line errors
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm", ".ppm", ".webp"}


@dataclass(frozen=True)
class MediaInfo:
    """What a media file holds: frame count (1 for an image), rate and size."""

    path: Path
    n_frames: int
    fps: float
    width: int
    height: int
    is_video: bool


def is_image(path: str | Path) -> bool:
    return Path(path).suffix.lower() in IMAGE_SUFFIXES


def read_image(path: str | Path) -> NDArray:
    """Read one image unchanged (grey, colour, 8 or 16 bit); InputError if unreadable."""
    path = Path(path)
    if not path.is_file():
        raise InputError("no such file", path=path)
    data = np.fromfile(path, dtype=np.uint8)
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None:
        raise InputError("not a readable image", path=path,
                         hint="use PNG, TIFF, JPEG or another format OpenCV reads")
    return image


def probe(path: str | Path) -> MediaInfo:
    """Frame count, rate and size of an image or video, checking that it can be read."""
    path = Path(path)
    if is_image(path):
        image = read_image(path)
        return MediaInfo(path, 1, float("nan"), image.shape[1], image.shape[0], False)
    capture = _open_video(path)
    try:
        n = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        fps = float(capture.get(cv2.CAP_PROP_FPS))
        width = int(capture.get(cv2.CAP_PROP_FRAME_WIDTH))
        height = int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
    finally:
        capture.release()
    return MediaInfo(path, n, fps, width, height, True)


def _open_video(path: Path) -> cv2.VideoCapture:
    if not path.is_file():
        raise InputError("no such file", path=path)
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise InputError("not a readable video", path=path,
                         hint="use a format OpenCV reads (MP4, AVI, MOV, ...) or image files")
    ok, _ = capture.read()
    if not ok:
        capture.release()
        raise InputError("video holds no readable frame (empty, truncated or corrupt)", path=path)
    capture.set(cv2.CAP_PROP_POS_FRAMES, 0)
    return capture


def iter_frames(path: str | Path, *, grey: bool = True) -> Iterator[tuple[int, NDArray]]:
    """Yield ``(frame_index, frame)`` for an image (one frame) or a video.

    With ``grey=True`` colour frames are converted to one channel; 16-bit images are
    passed through unchanged.
    """
    path = Path(path)
    if is_image(path):
        image = read_image(path)
        yield 0, to_grey(image, path) if grey else image
        return
    capture = _open_video(path)
    try:
        index = 0
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            yield index, to_grey(frame, path) if grey else frame
            index += 1
    finally:
        capture.release()


def to_grey(image: NDArray, path: str | Path | None = None) -> NDArray:
    """One-channel view of a grey, BGR or BGRA frame (dtype kept)."""
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 1:
        return image[:, :, 0]
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    raise InputError(f"unsupported frame shape {image.shape}", path=path)


class VideoWriter:
    """Write grey uint8 frames to an H.264 video atomically (PyAV's libx264).

    H.264 because every player, OpenCV and rerun's viewer decode it, and it stores the
    studio's noisy frames at half the size of OpenCV's MPEG-4 Part 2 (OpenCV's wheels
    cannot encode H.264). ``crf`` sets the quality (lower is better; 18 is visually
    lossless). Use as a context manager: the file appears under its final name only
    after a clean close, so an interrupted render never leaves a truncated video.
    """

    def __init__(self, path: str | Path, fps: float, size: tuple[int, int], *,
                 crf: int = 18, force: bool = True):
        self.path = Path(path)
        self.fps, self.size, self.crf, self.force = fps, size, crf, force
        self._ctx = None
        self._container = None
        self._stream = None

    def __enter__(self) -> VideoWriter:
        from fractions import Fraction

        import av

        self._ctx = atomic_path(self.path, force=self.force)
        tmp = self._ctx.__enter__()
        try:
            self._container = av.open(str(tmp), mode="w", format="mp4")
            rate = Fraction(self.fps).limit_denominator(1000)
            stream = self._container.add_stream("libx264", rate=rate)
            stream.width, stream.height = self.size
            stream.pix_fmt = "yuv420p"
            stream.options = {"crf": str(self.crf), "preset": "fast"}
            self._stream = stream
        except (av.FFmpegError, ValueError) as err:
            self._ctx.__exit__(type(err), err, None)
            raise InputError(f"cannot open an H.264 video writer ({err})", path=self.path) from err
        return self

    def write(self, frame: NDArray[np.uint8]) -> None:
        import av

        if frame.dtype != np.uint8 or frame.shape != (self.size[1], self.size[0]):
            raise InputError(f"frame must be uint8 of shape {(self.size[1], self.size[0])}",
                             path=self.path)
        for packet in self._stream.encode(av.VideoFrame.from_ndarray(frame, format="gray")):
            self._container.mux(packet)

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            for packet in self._stream.encode():
                self._container.mux(packet)
        self._container.close()
        return bool(self._ctx.__exit__(exc_type, exc, tb))
