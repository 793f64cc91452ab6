"""Frames in and out: one media interface over images, videos and high-speed recordings.

A camera's frames may come as

* one image (OpenCV): one frame, index 0;
* a video (PyAV, FFmpeg): MP4, AVI, MOV, ...;
* a folder of numbered image files (:mod:`gaptrack.io.sequence`);
* a Photron ``.mraw`` with its ``.cihx``/``.cih`` header (:mod:`gaptrack.io.mraw`);
* a Phantom ``.cine`` file (:mod:`gaptrack.io.cine`).

:func:`probe` and :func:`iter_frames` dispatch on the path (a folder, then the suffix),
so every command that takes a video takes the others. Frames are handed over as stored:
uint8, or uint16 holding the stored values of 10-, 12- or 16-bit data (a 12-bit frame
holds 0..4095, not scaled to 16 bits); :attr:`MediaInfo.bit_depth` says which.

Images are read exactly as stored (grey or colour, uint8 or uint16). Video frames are
handed over as their stored luma plane: no colour conversion, which would cost as much
as the decoding itself. That plane keeps the video's grey range (16-235 for the usual
"limited range" H.264 footage); the tag detector adapts to the contrast it sees. Videos
are streamed frame by frame, never held in memory whole.

Frame indices of a video come from its presentation timestamps: a high-speed camera that
drops frames leaves jumps in the timestamps, and the frames after a jump keep their true
index (``round((pts - first_pts) / frame_period)``) rather than shifting down. The
timestamps are read from the container's packets (PyAV, nothing decoded); a container
without usable timestamps is indexed frame by frame. In an image sequence a missing frame
number is a dropped frame in the same way. MRAW and CINE files report the camera's
trigger as :attr:`MediaInfo.trigger_frame`, which aligns the cameras of a trial
(:func:`gaptrack.reconstruct.run.align_to_triggers`).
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
import numpy as np
from numpy.typing import NDArray

from gaptrack.errors import ConfigError, InputError
from gaptrack.io import cine, mraw, sequence
from gaptrack.io.atomic import atomic_path
from gaptrack.io.images import IMAGE_SUFFIXES, is_image, read_image, to_grey

T = TypeVar("T")

FRAME_STORES = frozenset({"sequence", "mraw", "cine"})
""":attr:`MediaInfo.container` of media read here frame by frame, not by FFmpeg."""

__all__ = ["FRAME_STORES", "IMAGE_SUFFIXES", "MediaInfo", "VideoWriter", "is_image",
           "iter_frames", "keyframe_segments", "media_files", "probe", "probe_all",
           "read_image", "set_decode_threads", "to_grey"]


@dataclass(frozen=True)
class MediaInfo:
    """What a camera's media holds: frame count (1 for an image), rate and size.

    ``n_frames`` counts frame indices from the first stored frame to the last, dropped
    ones included; ``dropped`` lists the indices with no stored frame (a video whose
    timestamps jump, a sequence whose numbers do) and ``fps`` is the stream's rate from
    its timestamps or the recording's header (NaN for an image or a sequence: the
    config's rate applies). ``keyframes`` are the indices a reader can start from
    (:func:`keyframe_segments`): a video's keyframes, every stored frame of a sequence,
    MRAW or CINE file; empty when a video has no usable timestamps. ``is_video``: more
    than a single image. ``codec`` and ``container`` are FFmpeg's names of the video codec
    and the file format, else the format's: ``sequence`` (codec: the image suffix),
    ``mraw``, ``cine`` (codec ``raw``, ``p10`` or ``p12``); ``""`` for an image.
    ``bit_depth`` is the bits the stored values use (8, 10, 12, 16; frames are uint16
    above 8), ``trigger_frame`` the frame index of the camera's trigger where the file
    records one (MRAW, CINE; it may lie outside ``0..n_frames - 1``).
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
    bit_depth: int = 8
    trigger_frame: int | None = None

    @property
    def n_dropped(self) -> int:
        return len(self.dropped)

    def dropped_summary(self, most: int = 10) -> str:
        """``"N dropped frames (timestamps jump at frames a, b, ...)"``, or ``""``
        (``frame numbers jump`` for an image sequence)."""
        if not self.dropped:
            return ""
        gaps = [f for k, f in enumerate(self.dropped) if k == 0 or self.dropped[k - 1] != f - 1]
        shown = ", ".join(map(str, gaps[:most])) + (", ..." if len(gaps) > most else "")
        plural = "s" if self.n_dropped > 1 else ""
        what = "frame numbers" if self.container == "sequence" else "timestamps"
        return f"{self.n_dropped} dropped frame{plural} ({what} jump at frames {shown})"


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
    """Remember ``fn(path)`` per file version (path, size, modification time; of an MRAW
    recording, of its frame file and header both).

    A trial's stages and every segment of a video ask about the same files again and again.
    """
    remembered = lru_cache(maxsize=256)(lambda path, version: fn(path))

    @wraps(fn)
    def call(path: Path) -> T:
        parts = [path]
        if mraw.is_mraw(path):
            parts += [path.with_suffix(s) for s in sorted(mraw.SUFFIXES)
                      if s != path.suffix.lower()]
        version = []
        for part in parts:
            try:
                stat = part.stat()
            except OSError:
                if part is path:
                    return fn(path)  # missing: not remembered, fn says so
                stat = None
            version.append(None if stat is None else (stat.st_size, stat.st_mtime_ns))
        return remembered(path, tuple(version))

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


def probe(path: str | Path) -> MediaInfo:
    """Frame count, rate and size of an image, video, frame folder or recording, checking
    that it can be read.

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
def _header(path: Path) -> sequence.ImageSequence | mraw.MrawHeader | cine.CineHeader | None:
    """The scanned frame folder or recording header of ``path``; None for an image or a
    video (FFmpeg's)."""
    if path.is_dir():
        return sequence.scan(path)
    if mraw.is_mraw(path):
        return mraw.read_header(path)
    if cine.is_cine(path):
        return cine.read_header(path)
    return None


def media_files(path: str | Path) -> list[Path]:
    """The files a camera's media consists of: the file itself, a folder's frames, or an
    MRAW file and its header (for content digests)."""
    path = Path(path)
    header = _header(path)
    if isinstance(header, sequence.ImageSequence):
        return list(header.files)
    if isinstance(header, mraw.MrawHeader):
        return [header.path, header.header]
    return [path]


@_per_file_version
def _probe(path: Path) -> MediaInfo:
    header = _header(path)
    if isinstance(header, sequence.ImageSequence):
        first = sequence.first_frame(header)
        return MediaInfo(path, header.n_frames, float("nan"), first.shape[1], first.shape[0],
                         True, tuple(header.dropped.tolist()), tuple(header.indices.tolist()),
                         header.files[0].suffix.lower().lstrip("."), "sequence",
                         8 * first.dtype.itemsize)
    if isinstance(header, mraw.MrawHeader | cine.CineHeader):
        kind = "mraw" if isinstance(header, mraw.MrawHeader) else "cine"
        codec = f"p{header.bits}" if header.bits in (10, 12) else "raw"
        return MediaInfo(path, header.n_frames, header.fps, header.width, header.height, True,
                         (), tuple(range(header.n_frames)), codec, kind, header.bit_depth,
                         header.trigger_frame)
    if is_image(path):
        image = read_image(path)
        return MediaInfo(path, 1, float("nan"), image.shape[1], image.shape[0], False,
                         bit_depth=8 * image.dtype.itemsize)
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
        bits = 8 * _luma(first).dtype.itemsize
    clock = _clock(path)
    if clock is None:  # no usable timestamps: frames are counted, one packet each
        with _open_video(path) as container:
            n = sum(1 for packet in container.demux(container.streams.video[0])
                    if packet.size)
        return MediaInfo(path, n, fps, width, height, True, bit_depth=bits, **names)
    n = int(clock.indices[-1]) + 1
    dropped = np.setdiff1d(np.arange(n), clock.indices)
    return MediaInfo(path, n, clock.fps, width, height, True, tuple(dropped.tolist()),
                     tuple(clock.keyframes.tolist()), bit_depth=bits, **names)


def keyframe_segments(info: MediaInfo, min_frames: int) -> list[tuple[int, int | None]]:
    """Split a video's frames into ranges ``[start, stop)`` that start at keyframes.

    Each range holds at least ``min_frames`` frame indices (unless the whole video holds
    fewer), so the ranges can be decoded and processed independently, in parallel, at
    the cost of one seek each. The split depends only on the file, never on how many
    workers run. An image, or a video without keyframe timestamps, is one range,
    ``(0, None)``: the whole file. Every frame of a sequence or recording is a keyframe.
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
    """Yield ``(frame_index, grey_frame)`` for an image (one frame), a video, a frame
    folder or a recording.

    A video's indices follow its timestamps and a sequence's its frame numbers, so they
    skip dropped frames (see the module docstring). Frames are the stored luma or grey
    values (uint8, or uint16 for 10- to 16-bit data); colour images are converted to one
    channel. Only frames with ``start <= index < stop`` are yielded; decoding starts at
    the keyframe before ``start`` (a sequence or recording reads from ``start`` itself).

    Raises
    ------
    InputError
        For a missing or unreadable file, or a video that cannot be decoded to its end.
    """
    path = Path(path)
    header = _header(path)
    if isinstance(header, sequence.ImageSequence):
        yield from sequence.frames(header, start, stop)
        return
    if isinstance(header, mraw.MrawHeader):
        yield from mraw.frames(header, start, stop)
        return
    if isinstance(header, cine.CineHeader):
        yield from cine.frames(header, start, stop)
        return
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
