"""Video tag tracking: full-frame detection, then windows around predicted positions.

:func:`track` runs :func:`gaptrack.tags.detect.detect` on the first frame, every
``redetect_every`` frames, and on any frame where a tracked tag is not found again. On
the other frames each tag is searched only in a square window around its predicted
centre (constant velocity from its last two centres), of half-side
``window_scale`` times the tag's last side plus the distance it moved last frame.
Windows that overlap are merged, so each tag is searched once.

The window search is the full-frame detector's candidate search applied to each crop,
with the noise level and threshold offset of the last full-frame search; the candidates
of all windows are then verified, refined and decoded together, in one batch (the
refinement of a quad depends only on its own starting polygon). Window origins are
multiples of the search's downscaling factor, so a tag well inside a window yields the
same binary image, candidate polygon and therefore the same corners as a full-frame
search of that frame.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import numpy as np
from numpy.typing import NDArray

from gaptrack.errors import ConfigError
from gaptrack.tags.codebook import Codebook
from gaptrack.tags.detect import (
    Detection,
    _check_options,
    _detect_grey,
    _Levels,
    _search,
    _search_scale,
    _verify,
    to_grey,
)

__all__ = ["track"]

_MARGIN_PX = 12  # beyond the adaptive-threshold neighbourhood, window border effects


def track(
    frames: Iterable[NDArray],
    *,
    codebook: Codebook | str = "master",
    redetect_every: int = 25,
    window_scale: float = 1.5,
    threshold: float | None = None,
    min_side_px: float = 10.0,
    max_errors: int | None = None,
    refine: bool = True,
) -> Iterator[list[Detection]]:
    """Detect tags in a sequence of frames, searching near known tags between full frames.

    Parameters
    ----------
    frames : iterable of ndarray
        Frames in order, each (H, W) grey or (H, W, 3) BGR, uint8 or uint16, as
        :func:`gaptrack.tags.detect.detect` accepts.
    codebook : Codebook or str
        IDs in use, or the name of a standard list.
    redetect_every : int
        A full-frame detection runs on frames ``0, N, 2N, ...`` (and whenever a tracked
        tag is lost), so tags entering the view are picked up within ``N`` frames.
    window_scale : float
        Half-side of a search window in units of the tag's last side (plus its last
        frame-to-frame displacement and a fixed margin).
    threshold, min_side_px, max_errors, refine
        As for :func:`gaptrack.tags.detect.detect`.

    Yields
    ------
    list of Detection
        One list per frame, in frame order, sorted by ID.

    Raises
    ------
    ConfigError
        For invalid options (before the first frame is read).
    InputError
        For a frame the detector cannot read.
    """
    if int(redetect_every) != redetect_every or redetect_every < 1:
        raise ConfigError(f"redetect_every must be a positive integer, got {redetect_every}")
    if not window_scale > 0:
        raise ConfigError(f"window_scale must be positive, got {window_scale}")
    book = _check_options(codebook, threshold, min_side_px, max_errors)
    options = (book, threshold, float(min_side_px), max_errors, refine)
    return _track(iter(frames), int(redetect_every), float(window_scale), options)


def _track(
    frames: Iterator[NDArray], every: int, window_scale: float, options: tuple
) -> Iterator[list[Detection]]:
    align = max(_search_scale(options[2]), 1)
    history: dict[int, list[NDArray[np.float64]]] = {}  # last two centres per tag
    sides: dict[int, float] = {}
    levels: _Levels | None = None
    since = 0
    for frame in frames:
        found: list[Detection] | None = None
        if levels is not None and since < every and history:
            found = _windows(frame, history, sides, window_scale, align, options, levels)
        if found is None:
            grey = to_grey(frame)
            found, levels = _detect_grey(grey, *options)
            since = 0
            history = {d.tag_id: history.get(d.tag_id, [])[-1:] for d in found}
        since += 1
        for d in found:
            history[d.tag_id] = [*history.get(d.tag_id, [])[-1:], d.centre]
            sides[d.tag_id] = float(
                np.linalg.norm(d.corners - np.roll(d.corners, -1, axis=0), axis=1).max()
            )
        history = {k: v for k, v in history.items() if any(d.tag_id == k for d in found)}
        yield found


def _windows(
    frame: NDArray,
    history: dict[int, list[NDArray[np.float64]]],
    sides: dict[int, float],
    window_scale: float,
    align: int,
    options: tuple,
    levels: _Levels,
) -> list[Detection] | None:
    """Detections in windows around predicted tag centres; None if a tag was lost."""
    if frame.ndim < 2 or frame.dtype == np.uint16:
        return None  # uint16 depth is a whole-frame property: convert the full frame
    h, w = frame.shape[:2]
    boxes = []
    for tag_id, centres in history.items():
        last = centres[-1]
        step = centres[-1] - centres[0] if len(centres) == 2 else np.zeros(2)
        centre = last + step
        half = window_scale * sides[tag_id] + float(np.abs(step).max()) + _MARGIN_PX
        boxes.append([centre[0] - half, centre[1] - half, centre[0] + half, centre[1] + half])
    windows = []
    for x0, y0, x1, y1 in _merge(np.asarray(boxes)):
        u0 = max(0, int(np.floor(x0 / align)) * align)
        v0 = max(0, int(np.floor(y0 / align)) * align)
        u1, v1 = min(w, int(np.ceil(x1))), min(h, int(np.ceil(y1)))
        if u1 <= u0 or v1 <= v0:
            return None
        windows.append((u0, v0, u1, v1))
    # one grey crop holding all windows; candidates of all windows verified together
    bu0, bv0 = min(b[0] for b in windows), min(b[1] for b in windows)
    bu1, bv1 = max(b[2] for b in windows), max(b[3] for b in windows)
    grey = to_grey(frame[bv0:bv1, bu0:bu1])
    book, threshold, min_side_px, max_errors, refine = options
    quads = [
        _search(grey[v0 - bv0 : v1 - bv0, u0 - bu0 : u1 - bu0], threshold, min_side_px, levels)[0]
        + np.array([u0 - bu0, v0 - bv0], dtype=np.float64)
        for u0, v0, u1, v1 in windows
    ]
    dets = _verify(grey, np.concatenate(quads), book, min_side_px, max_errors, refine,
                   levels.sigma)
    offset = np.array([bu0, bv0], dtype=np.float64)
    found = [Detection(d.tag_id, d.corners + offset, d.hamming, d.quality) for d in dets]
    if not set(history) <= {d.tag_id for d in found}:
        return None
    return found


def _merge(boxes: NDArray[np.float64]) -> NDArray[np.float64]:
    """Union boxes (N, 4) ``(x0, y0, x1, y1)`` until none overlap; shape (M, 4)."""
    merged = [b for b in boxes]
    changed = True
    while changed:
        changed = False
        for i in range(len(merged)):
            for j in range(i + 1, len(merged)):
                a, b = merged[i], merged[j]
                if a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]:
                    merged[i] = np.concatenate([np.minimum(a[:2], b[:2]), np.maximum(a[2:], b[2:])])
                    del merged[j]
                    changed = True
                    break
            if changed:
                break
    return np.asarray(merged)
