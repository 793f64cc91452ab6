"""The per-segment detection loop that worker processes run, apart from the table code.

A worker imports only this module's light dependencies (numpy, OpenCV, PyAV), not
pandas: starting a worker (or the fork server, :mod:`gaptrack.workers`) then takes a
third of the time. :mod:`gaptrack.tags.run`
spreads segments over workers and builds the ``detections`` table.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from gaptrack.errors import ConfigError
from gaptrack.io.media import is_image, iter_frames
from gaptrack.tags.codebook import Codebook
from gaptrack.tags.detect import detect, to_grey
from gaptrack.tags.track import track

__all__ = ["DetectOptions", "detect_segment"]

_REPORT_EVERY = 10


@dataclass(frozen=True)
class DetectOptions:
    """Detector settings shared by every frame of a run (see :func:`detect`)."""

    list_name: str = "master"
    ids: tuple[int, ...] | None = None
    threshold: float | None = None
    min_side_px: float = 10.0
    tracking: bool = True
    """Videos: search near known tags between full-frame detections (``track``)."""
    segment_frames: int = 200
    """Videos are processed in keyframe-aligned segments of at least this many frames."""

    def __post_init__(self) -> None:
        if int(self.segment_frames) != self.segment_frames or self.segment_frames < 1:
            raise ConfigError(f"segment_frames must be a positive integer "
                              f"(got {self.segment_frames})")

    def codebook(self) -> Codebook:
        if self.ids is not None:
            return Codebook(self.ids, name="--ids")
        return Codebook.named(self.list_name)


def detect_segment(path: str, options: DetectOptions, segment: tuple[int, int | None],
                   tick: Callable[[int], None] | None = None) -> dict[str, np.ndarray]:
    """Detect the frames ``[start, stop)`` of one file (``stop`` None: to its end).

    Returns column arrays (no pandas in the loop). Frames keep the indices
    :func:`iter_frames` gives them (a video's timestamps), so detections after dropped
    frames land on their true frame numbers. ``tick(frames)`` reports progress along the
    way.
    """
    book = options.codebook()
    frames, ids, corners, hamming, quality = [], [], [], [], []
    done = 0
    kwargs = {"codebook": book, "threshold": options.threshold,
              "min_side_px": options.min_side_px}
    if options.tracking and not is_image(path):
        indices: deque[int] = deque()  # of the frames handed to track, not yet returned
        # 10- to 16-bit frames go to 8 bits whole, as detect would convert them, so
        # that the tracker can search crops of them
        frames_in = (indices.append(i) or (to_grey(f) if f.dtype == np.uint16 else f)
                     for i, f in iter_frames(path, *segment))
        per_frame = ((indices.popleft(), found) for found in track(frames_in, **kwargs))
    else:
        per_frame = ((index, detect(frame, **kwargs))
                     for index, frame in iter_frames(path, *segment))
    for index, found in per_frame:
        for det in found:
            frames.append(index)
            ids.append(det.tag_id)
            corners.append(det.corners)
            hamming.append(det.hamming)
            quality.append(det.quality)
        done += 1
        if tick is not None and done % _REPORT_EVERY == 0:
            tick(_REPORT_EVERY)
    if tick is not None and done % _REPORT_EVERY:
        tick(done % _REPORT_EVERY)
    return {"frame": np.asarray(frames, dtype=np.int64), "tag_id": np.asarray(ids, dtype=np.int64),
            "corners": np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2),
            "hamming": np.asarray(hamming, dtype=np.int64),
            "quality": np.asarray(quality, dtype=np.float64), "n_frames": np.array(done)}
