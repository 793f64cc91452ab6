"""Detection over image and video files, in parallel across files and video segments.

The library call :func:`gaptrack.tags.detect.detect` stays single-threaded; this module
spreads the work over worker processes and gathers one ``detections`` table. A unit of
work is a file, or a segment of a long video: videos are split at keyframes into
segments of at least ``DetectOptions.segment_frames`` frames
(:func:`gaptrack.io.media.keyframe_segments`), each tracked from its own first frame, so
three cameras' videos share two cores evenly. The split depends only on the files, so
the table is the same for any number of workers. The hot loop (:mod:`gaptrack.tags.scan`)
keeps plain arrays; the table is built once at the end.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from gaptrack.errors import ConfigError, InputError
from gaptrack.io.media import keyframe_segments, probe, set_decode_threads
from gaptrack.io.tables import DETECTIONS
from gaptrack.tags.scan import DetectOptions, detect_segment
from gaptrack.workers import report, run_in_pool

__all__ = ["DetectOptions", "camera_name", "detect_files", "read_id_file"]

Progress = Callable[[int, int], None]
"""``progress(frames_done, frames_total)`` across all inputs."""
OnPart = Callable[[str, tuple[int, int | None], pd.DataFrame], None]
"""``on_part(camera, (start, stop), detections)`` of one file or segment."""


def read_id_file(path: str | Path) -> tuple[int, ...]:
    """IDs in use from a text file: integers separated by whitespace or commas, ``#`` comments."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise InputError(f"cannot read ID list: {err.strerror}", path=path) from err
    ids = []
    for lineno, line in enumerate(text.splitlines(), 1):
        for token in line.split("#", 1)[0].replace(",", " ").split():
            if not token.isdigit():
                raise ConfigError(f"line {lineno}: {token!r} is not a tag ID", path=path)
            ids.append(int(token))
    if not ids:
        raise ConfigError("the ID list is empty", path=path)
    return tuple(ids)


def camera_name(path: str | Path) -> str:
    """Camera of a media file: its file name without the extension (``dorsal1.mp4``,
    ``dorsal1.mraw``), or a frame folder's name (``dorsal1/``)."""
    path = Path(path)
    return path.name if path.is_dir() else path.stem


def _joined(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Column arrays of a file's segments, in order."""
    return {k: (np.concatenate([p[k] for p in parts]) if k != "n_frames"
                else np.array(sum(int(p[k]) for p in parts))) for k in parts[0]}


def _to_frame(path: str, cols: dict[str, np.ndarray]) -> pd.DataFrame:
    c = cols["corners"]
    data = {"source": path, "camera": camera_name(path), "frame": cols["frame"],
            "tag_id": cols["tag_id"]}
    for i in range(4):
        data[f"u{i}"], data[f"v{i}"] = c[:, i, 0], c[:, i, 1]
    centre = _diagonal_centres(c)
    data["uc"], data["vc"] = centre[:, 0], centre[:, 1]
    data["hamming"], data["quality"] = cols["hamming"], cols["quality"]
    return pd.DataFrame(data, columns=DETECTIONS.names)


def _diagonal_centres(corners: np.ndarray) -> np.ndarray:
    """Intersections of the diagonals of quads (N, 4, 2)."""
    if len(corners) == 0:
        return np.zeros((0, 2))
    p, r = corners[:, 0], corners[:, 2] - corners[:, 0]
    q, s = corners[:, 1], corners[:, 3] - corners[:, 1]
    cross = r[:, 0] * s[:, 1] - r[:, 1] * s[:, 0]
    t = ((q - p)[:, 0] * s[:, 1] - (q - p)[:, 1] * s[:, 0]) / cross
    return p + t[:, None] * r


def detect_files(paths: Sequence[str | Path], options: DetectOptions | None = None, *,
                 jobs: int | None = None, progress: Progress | None = None,
                 on_part: OnPart | None = None) -> pd.DataFrame:
    """Detect tags in every frame of every file; one ``detections`` table.

    Parameters
    ----------
    paths : sequence of path
        Images (one frame each), videos, frame folders or recordings (MRAW, CINE); the
        camera name is the file's stem or the folder's name.
    options : DetectOptions
    jobs : int, optional
        Cores to use (default: all): one worker process per file or video segment up to
        that many; with one worker the files run in this process, and a video's decoder
        then uses several threads unless ``jobs`` is 1.
    progress : callable, optional
        Called as frames complete.
    on_part : callable, optional
        Called in this process as each file or segment is done, with its camera, its
        frames ``(start, stop)`` (stop None: to the end) and its detections. Segments are
        started in order of their first frame across files, so every camera's early
        frames tend to be complete first; they are handed over as they complete.

    Raises
    ------
    InputError
        Naming the first unreadable file; files are probed before any work starts.
    """
    options = options or DetectOptions()
    options.codebook()  # fail early on a bad list
    paths = [str(p) for p in paths]
    if not paths:
        raise InputError("no input files given")
    infos = [probe(p) for p in paths]
    total = sum(info.n_frames - info.n_dropped for info in infos)
    units = sorted(((k, segment) for k, info in enumerate(infos)
                    for segment in keyframe_segments(info, options.segment_frames)),
                   key=lambda unit: (unit[1][0], unit[0]))  # by start, across files
    cores = jobs or os.cpu_count() or 1
    jobs = max(1, min(cores, len(units)))
    parts: list[dict | None] = [None] * len(units)
    done = 0

    def unit_done(k: int, cols: dict[str, np.ndarray]) -> None:
        parts[k] = cols
        if on_part:
            file, segment = units[k]
            on_part(camera_name(paths[file]), segment, _to_frame(paths[file], cols))

    if jobs == 1:
        # in this process, one unit at a time: its decoder may use the cores given
        previous = set_decode_threads(0 if cores > 1 else 1)
        try:
            for k, (file, segment) in enumerate(units):
                unit_done(k, detect_segment(paths[file], options, segment))
                done += int(parts[k]["n_frames"])
                if progress:
                    progress(done, total)
        finally:
            set_decode_threads(previous)
    else:
        def frames_done(frames: int) -> None:
            nonlocal done
            done += frames
            if progress:
                progress(min(done, total), total)

        calls = [(paths[file], options, segment, report) for file, segment in units]
        for k, cols in run_in_pool(detect_segment, calls, jobs, frames_done):
            if isinstance(cols, BaseException):
                raise cols  # a worker's error, e.g. an unreadable file
            unit_done(k, cols)
    frames = [_to_frame(path, _joined([c for (f, _), c in zip(units, parts, strict=True)
                                       if f == file])) for file, path in enumerate(paths)]
    return pd.concat(frames, ignore_index=True)
