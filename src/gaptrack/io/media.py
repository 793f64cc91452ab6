"""Frames in and out: images through OpenCV, videos through PyAV (FFmpeg), with clear
errors.

Images are read exactly as stored (grey or colour, uint8 or uint16). Video frames are
handed over as their stored luma plane: no colour conversion, which would cost as much
as the decoding itself. That plane keeps the video's grey range (16-235 for the usual
"limited range" H.264 footage); the tag detector adapts to the contrast it sees. Videos
are streamed frame by frame, never held in memory whole.

Frame indices of a video come from its presentation timestamps: a high-speed camera that
drops frames leaves jumps in the timestamps, and the frames after a jump keep their true
index (``round((pts - first_pts) / frame_period)``) rather than shifting down. The
timestamps are read from the container's packets (PyAV, nothing decoded); a container
without usable timestamps is indexed frame by frame.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import lru_cache, wraps
from pathlib import Path
from typing import TypeVar

import av
import cv2
import numpy as np
from numpy.typing import NDArray

from gaptrack.errors import ConfigError, InputError
from gaptrack.io.atomic import atomic_path

T = TypeVar("T")

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm", ".ppm", ".webp"}


@dataclass(frozen=True)
class MediaInfo:
    """What a media file holds: frame count (1 for an image), rate and size.

    ``n_frames`` counts frame indices from the first stored frame to the last, dropped
    ones included; ``dropped`` lists the indices with no stored frame (a video whose
    timestamps jump) and ``fps`` is the stream's rate from its timestamps. ``keyframes``
    are the indices a decoder can start from (:func:`keyframe_segments`); empty when the
    video has no usable timestamps. ``codec`` and ``container`` are FFmpeg's names of the
    video codec and the file format (``""`` for an image).
    """

    path: Path
    n_frames: int
    fps: float
    width: int
    height: int
    is_video: bool
    dropped: tuple[int, ...] = ()
    keyframes: tuple[int, ...] = ()
    codec: str = ""
    container: str = ""

    @property
    def n_dropped(self) -> int:
        return len(self.dropped)

    def dropped_summary(self, most: int = 10) -> str:
        """``"N dropped frames (timestamps jump at frames a, b, ...)"``, or ``""``."""
        if not self.dropped:
            return ""
        gaps = [f for k, f in enumerate(self.dropped) if k == 0 or self.dropped[k - 1] != f - 1]
        shown = ", ".join(map(str, gaps[:most])) + (", ..." if len(gaps) > most else "")
        plural = "s" if self.n_dropped > 1 else ""
        return f"{self.n_dropped} dropped frame{plural} (timestamps jump at frames {shown})"


@dataclass(frozen=True)
class _Clock:
    """A video's frame timing from its packets' presentation timestamps."""

    fps: float
    first_pts: int
    """Presentation timestamp of frame 0 (stream time base)."""
    indices: NDArray[np.int64]
    """Frame index of every stored frame, in presentation order."""
    keyframes: NDArray[np.int64]
    """Frame indices of the keyframes."""
    keyframe_pts: NDArray[np.int64]
    """Their presentation timestamps, where a seek lands exactly."""


def _per_file_version(fn: Callable[[Path], T]) -> Callable[[Path], T]:
    """Remember ``fn(path)`` per file version (path, size, modification time).

    A trial's stages and every segment of a video ask about the same files again and again.
    """
    remembered = lru_cache(maxsize=256)(lambda path, size, mtime_ns: fn(path))

    @wraps(fn)
    def call(path: Path) -> T:
        try:
            stat = path.stat()
        except OSError:
            return fn(path)  # missing: not remembered, fn says so
        return remembered(path, stat.st_size, stat.st_mtime_ns)

    return call


@_per_file_version
def _clock(path: Path) -> _Clock | None:
    """Frame timing from the container's timestamps; None when they are unusable."""
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            time_base = float(stream.time_base)
            declared = float(stream.guessed_rate or 0)
            packets = np.array([(p.pts, p.is_keyframe) for p in container.demux(stream)
                                if p.pts is not None and not p.is_discard], np.int64)
    except (av.FFmpegError, IndexError, TypeError):  # no video stream, no time base
        return None
    if len(packets) == 0:
        return None
    packets = packets[np.argsort(packets[:, 0], kind="stable")]
    pts = packets[:, 0]
    steps = np.diff(pts)
    if len(steps) == 0 or steps.min() <= 0:
        return None
    fps = 1.0 / (float(steps[steps < 1.5 * np.median(steps)].mean()) * time_base)
    if abs(declared / fps - 1) < 0.01:
        fps = declared  # the exact rate, where the timestamps agree with it
    indices = np.rint((pts - pts[0]) * time_base * fps).astype(np.int64)
    if np.diff(indices).min() <= 0:
        return None
    key = packets[:, 1] == 1
    return _Clock(fps, int(pts[0]), indices, indices[key], pts[key])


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
    """Frame count, rate and size of an image or video, checking that it can be read.

    Results are remembered per file version (path, size, modification time).
    """
    return _probe(Path(path))


def probe_all(paths: Iterable[str | Path]) -> list[MediaInfo]:
    """:func:`probe` of several files at once, in threads (FFmpeg decodes without
    Python's lock); the error of the first unreadable file, in the order given."""
    paths = list(paths)
    if len(paths) < 2:
        return [probe(p) for p in paths]
    with ThreadPoolExecutor(min(len(paths), os.cpu_count() or 1)) as pool:
        return list(pool.map(probe, paths))


@_per_file_version
def _probe(path: Path) -> MediaInfo:
    if is_image(path):
        image = read_image(path)
        return MediaInfo(path, 1, float("nan"), image.shape[1], image.shape[0], False)
    with _open_video(path) as container:
        stream = container.streams.video[0]
        width, height = stream.codec_context.width, stream.codec_context.height
        names = {"codec": stream.codec_context.name, "container": container.format.name}
        fps = float(stream.guessed_rate or stream.average_rate or 0)
        n = stream.frames or (round(float(stream.duration * stream.time_base) * fps)
                              if stream.duration and fps else 0)
        try:
            first = next(container.decode(stream), None)
        except av.FFmpegError:
            first = None
        if first is None:
            raise InputError("video holds no readable frame (empty, truncated or corrupt)",
                             path=path)
    clock = _clock(path)
    if clock is None:  # no usable timestamps: frames are counted, one packet each
        with _open_video(path) as container:
            n = sum(1 for packet in container.demux(container.streams.video[0])
                    if packet.size)
        return MediaInfo(path, n, fps, width, height, True, **names)
    n = int(clock.indices[-1]) + 1
    dropped = np.setdiff1d(np.arange(n), clock.indices)
    return MediaInfo(path, n, clock.fps, width, height, True, tuple(dropped.tolist()),
                     tuple(clock.keyframes.tolist()), **names)


def keyframe_segments(info: MediaInfo, min_frames: int) -> list[tuple[int, int | None]]:
    """Split a video's frames into ranges ``[start, stop)`` that start at keyframes.

    Each range holds at least ``min_frames`` frame indices (unless the whole video holds
    fewer), so the ranges can be decoded and processed independently, in parallel, at
    the cost of one seek each. The split depends only on the file, never on how many
    workers run. An image, or a video without keyframe timestamps, is one range,
    ``(0, None)``: the whole file.
    """
    if int(min_frames) != min_frames or min_frames < 1:
        raise ConfigError(f"segments need at least one frame (got {min_frames})")
    if not info.keyframes:
        return [(0, None)]
    starts = [0]
    for k in info.keyframes:
        if k - starts[-1] >= min_frames and info.n_frames - k >= min_frames:
            starts.append(k)
    return list(zip(starts, [*starts[1:], info.n_frames], strict=True))


_decode_threads = 0  # FFmpeg decoding threads per video; 0: FFmpeg's choice (all cores)


def set_decode_threads(threads: int) -> int:
    """Set how many threads decode each video (0: FFmpeg's choice); returns the old value.

    Worker processes decode with one thread: when files are decoded in parallel, frame
    threading costs about a third more CPU time for the same throughput. A single video
    decoded alone gains from several threads on noisy high-speed footage.
    """
    global _decode_threads
    previous, _decode_threads = _decode_threads, max(0, int(threads))
    return previous


def _open_video(path: Path) -> av.container.InputContainer:
    if not path.is_file():
        raise InputError("no such file", path=path)
    unreadable = InputError("not a readable video (unknown format, corrupt or truncated)",
                            path=path, hint="use a video FFmpeg reads (MP4, AVI, MOV, ...) "
                            "or image files")
    try:
        container = av.open(str(path))
    except av.FFmpegError as err:
        raise unreadable from err
    if not container.streams.video:
        container.close()
        raise unreadable
    stream = container.streams.video[0]
    stream.thread_type = "NONE" if _decode_threads == 1 else "AUTO"
    stream.thread_count = _decode_threads
    return container


def _luma(frame: av.VideoFrame) -> NDArray:
    """The stored grey levels of a decoded frame: its Y plane, without a copy.

    Grey and 8-bit YUV frames (every H.264/H.265/MJPEG camera file) hand over the luma
    plane as stored, with no colour conversion; any other pixel format is converted to
    8-bit grey by FFmpeg.
    """
    name = frame.format.name
    if name in _LUMA_FORMATS:
        plane = frame.planes[0]
        rows = np.frombuffer(plane, np.uint8).reshape(frame.height, plane.line_size)
        return rows[:, :frame.width]
    if name.startswith("gray16"):
        return frame.to_ndarray(format="gray16le")
    return frame.to_ndarray(format="gray")


# 8-bit formats whose first plane is the picture's luma (or grey) at full size
_LUMA_FORMATS = frozenset({"gray", "yuv420p", "yuvj420p", "yuv422p", "yuvj422p", "yuv444p",
                           "yuvj444p", "yuv440p", "yuvj440p", "yuv411p", "nv12", "nv21",
                           "nv16", "nv24"})


def iter_frames(path: str | Path, start: int = 0,
                stop: int | None = None) -> Iterator[tuple[int, NDArray]]:
    """Yield ``(frame_index, grey_frame)`` for an image (one frame) or a video.

    A video's indices follow its timestamps, so they skip dropped frames (see the module
    docstring). Frames are the stored luma (uint8, or uint16 for 16-bit grey); colour
    images are converted to one channel. Only frames with ``start <= index < stop`` are
    yielded; decoding starts at the keyframe before ``start``.

    Raises
    ------
    InputError
        For a missing or unreadable file, or a video that cannot be decoded to its end.
    """
    path = Path(path)
    if is_image(path):
        if start <= 0 and (stop is None or stop > 0):
            yield 0, to_grey(read_image(path), path)
        return
    clock = _clock(path)
    seek_pts = None
    if start > 0 and clock is not None and (clock.keyframes <= start).any():
        seek_pts = int(clock.keyframe_pts[clock.keyframes <= start][-1])
    try:
        yield from _decoded(path, clock, start, stop, seek_pts)
    except _SeekMissed:  # the demuxer seeks by bytes (e.g. MPEG-TS): decode from the start
        yield from _decoded(path, clock, start, stop, None)


class _SeekMissed(Exception):
    """A seek landed after the frame asked for (before any frame was handed over)."""


def _decoded(path: Path, clock: _Clock | None, start: int, stop: int | None,
             seek_pts: int | None) -> Iterator[tuple[int, NDArray]]:
    """Frames ``start <= index < stop``, from the keyframe at ``seek_pts`` (None: the start).

    Raises _SeekMissed, before handing over any frame, when the seek cannot be trusted.
    """
    with _open_video(path) as container:
        stream = container.streams.video[0]
        per_pts = float(stream.time_base) * clock.fps if clock else 0.0
        index = start - 1 if seek_pts is not None else -1
        first = True
        try:
            if seek_pts is not None:
                container.seek(seek_pts, stream=stream)
            for frame in container.decode(stream):
                if clock is None or frame.pts is None:
                    if first and seek_pts is not None:
                        raise _SeekMissed  # no timestamp: where the seek landed is unknown
                    index += 1
                else:
                    index = round((frame.pts - clock.first_pts) * per_pts)
                if first and seek_pts is not None and index > start:
                    raise _SeekMissed
                first = False
                if stop is not None and index >= stop:
                    break
                if index >= start:
                    yield index, _luma(frame)
        except av.FFmpegError as err:
            where = f"after frame {index}" if index >= 0 else "at its first frame"
            raise InputError(f"video cannot be decoded {where} ({err})", path=path) from err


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
    ``write(frame, index)`` stamps a frame with its index at ``fps``; skipping indices
    leaves timestamp jumps, as a camera that dropped frames does. ``keyframe_every``
    sets the largest distance between keyframes (default: the encoder's, 250 frames).
    """

    def __init__(self, path: str | Path, fps: float, size: tuple[int, int], *,
                 crf: int = 18, force: bool = True, keyframe_every: int | None = None):
        self.path = Path(path)
        self.fps, self.size, self.crf, self.force = fps, size, crf, force
        self.keyframe_every = keyframe_every
        self._ctx = None
        self._container = None
        self._stream = None
        self._next = 0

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
            if self.keyframe_every:
                stream.codec_context.gop_size = self.keyframe_every
            stream.codec_context.time_base = 1 / rate
            self._stream = stream
        except (av.FFmpegError, ValueError) as err:
            self._ctx.__exit__(type(err), err, None)
            raise InputError(f"cannot open an H.264 video writer ({err})", path=self.path) from err
        return self

    def write(self, frame: NDArray[np.uint8], index: int | None = None) -> None:
        """Append ``frame``, as frame ``index`` (default: the one after the last)."""
        import av

        if frame.dtype != np.uint8 or frame.shape != (self.size[1], self.size[0]):
            raise InputError(f"frame must be uint8 of shape {(self.size[1], self.size[0])}",
                             path=self.path)
        index = self._next if index is None else index
        if index < self._next:
            raise InputError(f"frame index {index} does not follow the last one "
                             f"({self._next - 1})", path=self.path)
        picture = av.VideoFrame.from_ndarray(frame, format="gray")
        picture.pts, picture.time_base = index, self._stream.codec_context.time_base
        self._next = index + 1
        for packet in self._stream.encode(picture):
            self._container.mux(packet)

    def __exit__(self, exc_type, exc, tb) -> bool:
        try:
            if exc_type is None:
                for packet in self._stream.encode():
                    self._container.mux(packet)
            self._container.close()
        except OSError as err:  # e.g. the disk filled up: the temporary file goes too
            if exc_type is None:
                exc_type, exc, tb = type(err), err, err.__traceback__
        return bool(self._ctx.__exit__(exc_type, exc, tb))
