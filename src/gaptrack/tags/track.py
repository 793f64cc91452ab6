"""Video tag tracking: full-frame detection, then only near the tags already found.

:func:`track` runs :func:`gaptrack.tags.detect.detect` on the first frame, every
``redetect_every`` frames (unless every ID of the code list is already tracked), and on
any frame where a tracked tag is not found again. On the other frames each tag's quad
is predicted from its last refined corners moved by its last frame-to-frame
displacement (constant velocity), and refined and decoded directly from there: no
thresholding or contour search. While tags are tracked, ``batch_frames`` frames are
done at once: each tag's quad in the ``j``-th of them is predicted ``j`` steps ahead, and
all are refined and decoded in one vectorised pass (the per-call cost of the numpy steps,
not the pixels, dominates a frame's work); the first frame of a batch in which a tag is
not found again goes on as below, and after a batch that did no frame, ``batch_frames``
frames from its first go one at a time. A tag whose predicted quad does not
converge or does not decode to a tag (occlusion, a sudden jump) is searched for in a
square window around its predicted centre, of half-side ``window_scale`` times the
tag's last side plus the distance it moved last frame; overlapping windows are merged.
After ``empty_every`` consecutive frames without a tag, only every ``empty_every``-th frame
is searched; when a search finds a tag, it is tracked backwards through the frames
skipped before it (results lag the input by up to ``empty_every - 1`` frames): much of a
trial video shows no animal. Those sparse frames are searched only around what changed
since the pixels were last searched (blocks of 8 x 8 px of which an eighth differ by
more than the noise allows, grown by the larger of an eighth of the frame and 1.5 times
the largest side of the tags lost so far), with the levels of the last full-frame
search, and not at all in a still scene; the whole frame is searched when the grown
blocks cover over half of it, and at least every ``redetect_every`` frames. So a tag the
change test misses is found within ``redetect_every + empty_every`` frames: one
uncovered only in part and larger than the growth, or one that stays still after
``empty_every`` searches in a row failed to read it (noise, blur).

The window search is the full-frame detector's candidate search applied to each crop,
with the noise level and threshold offset of the last full-frame search; the candidates
of all windows are verified, refined and decoded together, in one batch (the
refinement of a quad depends only on its own starting polygon). Window origins are
multiples of the search's downscaling factor, so a tag well inside a window yields the
same binary image, candidate polygon and therefore the same corners as a full-frame
search of that frame. A predicted quad converges to the same edge fit from a different
start (one step or several ahead), so its corners agree with full-frame detection to
within the refinement's convergence: a median of 0.02 px, up to about 0.15 px on
strongly foreshortened tags, where the fit converges slowly (on the benchmark's lateral
camera; both are then as close to the true corners, 0.06 px on average).

Following and window searches leave out the full-frame detector's whole-tag fit (for
tags whose edges fail, :mod:`gaptrack.tags.tagfit`); the full-frame searches keep it.
In a tracked video the frames where a followed tag fails are mostly frames where
something crosses it, which no fit mends: on the realistic studio animal trial the fit
made tracking three times slower for 71 rather than 69 detections in 90 frames.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Iterator

import cv2
import numpy as np
from numpy.typing import NDArray

from gaptrack.errors import ConfigError
from gaptrack.tags.codebook import Codebook
from gaptrack.tags.detect import (
    Detection,
    _check_options,
    _decode,
    _detect_grey,
    _Levels,
    _refine,
    _search,
    _search_scale,
    _side_lengths,
    _verify,
    to_grey,
)

__all__ = ["track"]

_MARGIN_PX = 12  # beyond the adaptive-threshold neighbourhood, window border effects
_BLOCK_PX = 8  # side of the blocks compared with the reference in an empty stretch, px
_CHANGED_FRACTION = 1 / 8  # of a block's pixels, for the block to have changed
_REMAP_ROWS = 32767  # cv2.remap reads images of fewer rows
_END = object()  # the end of the frames (any item, even None, is a frame)


def track(
    frames: Iterable[NDArray],
    *,
    codebook: Codebook | str = "master",
    redetect_every: int = 25,
    empty_every: int = 5,
    window_scale: float = 1.5,
    batch_frames: int = 4,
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
        tag is lost), so tags entering the view are picked up within ``N`` frames. While
        every ID of the code list is being tracked it is skipped: the only tags it could
        add are second copies of tracked IDs.
    empty_every : int
        Once ``K`` consecutive frames searched showed no tag (before the animal
        enters the view, after it left), only every ``K``-th frame is searched until a tag
        is found. The tags it finds are then followed backwards through the skipped
        frames, as forwards (a full-frame search where one is lost), until a frame shows
        no tag; at the end of the sequence its last frame is searched and followed back
        the same way. So every frame's result is still the full-frame detector's, except
        for a tag seen in an empty stretch only for fewer than ``K`` frames before a
        frame without it (a tag flickering in and out, e.g. behind a leg, never starts an
        empty stretch), or one that the change test misses until the next whole-frame
        search: the sparse frames are searched only where they changed (module notes).
        The results lag the input by up to ``K - 1`` frames (held in memory).
    window_scale : float
        Half-side of a search window in units of the tag's last side (plus its last
        frame-to-frame displacement and a fixed margin).
    batch_frames : int
        Tracked tags are refined and decoded in this many frames at once (1: frame by
        frame); the results lag the input by up to ``batch_frames - 1`` frames more.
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
    if int(empty_every) != empty_every or empty_every < 1:
        raise ConfigError(f"empty_every must be a positive integer, got {empty_every}")
    if not window_scale > 0:
        raise ConfigError(f"window_scale must be positive, got {window_scale}")
    if int(batch_frames) != batch_frames or batch_frames < 1:
        raise ConfigError(f"batch_frames must be a positive integer, got {batch_frames}")
    book = _check_options(codebook, threshold, min_side_px, max_errors)
    options = (book, threshold, float(min_side_px), max_errors, refine)
    return _track(iter(frames), int(redetect_every), int(empty_every), float(window_scale),
                  int(batch_frames), options)


def _track(
    frames: Iterator[NDArray], every: int, empty_every: int, window_scale: float,
    batch: int, options: tuple
) -> Iterator[list[Detection]]:
    align = max(_search_scale(options[2]), 1)
    n_ids = len(options[0].ids)
    last: dict[int, Detection] = {}  # tracked tags: their detection in the last frame
    steps: dict[int, NDArray[np.float64]] = {}  # their last frame-to-frame displacement
    levels: _Levels | None = None
    since = 0
    skipped: list[NDArray] = []  # frames of an empty stretch not searched yet
    empty_run = 0  # consecutive frames searched that showed no tag
    queued: deque[NDArray] = deque()  # frames read, not processed yet
    solo = 0  # frames to do one at a time, after a batch that did none
    reference: NDArray[np.uint8] | None = None  # pixels of the last search that found none
    largest, margin = 0.0, 0.0  # largest side of the tags lost so far; reach of a change, px
    while queued or (frame := next(frames, _END)) is not _END:
        if not queued:
            queued.append(frame)
        n = batch if len(last) == n_ids else min(batch, every - since)  # not past a search
        if levels is not None and last and n > 1 and not solo:
            while len(queued) < n and (frame := next(frames, _END)) is not _END:
                queued.append(frame)
            todo = list(queued)[:n]
            done = _follow_batch(todo, last, steps, window_scale, options, levels)
            for found in done:
                queued.popleft()
                since += 1
                steps, last = _advance(found, last)
                yield found
            if len(done) == len(todo):
                continue
            solo = 0 if done else batch  # e.g. a tag found only by its window search
        solo = max(solo - 1, 0)
        frame = queued.popleft()  # one at a time, from the first frame a batch did not do
        if not last and empty_run >= empty_every and len(skipped) < empty_every - 1:
            skipped.append(frame)
            since += 1
            continue
        found: list[Detection] | None = None
        if levels is not None and last and (since < every or len(last) == n_ids):
            found = _follow(frame, last, steps, window_scale, align, options, levels)
        elif reference is not None and empty_run >= empty_every and since < every:
            found = _search_changes(frame, reference, levels, margin, align, options)
        if found is None:
            if last:  # the tags are lost: a later search looks this far around a change
                largest = max(largest, float(_side_lengths(
                    np.stack([d.corners for d in last.values()])).max()))
            grey = to_grey(frame)
            found, levels = _detect_grey(grey, *options)
            since = 0
            reference = None if found else grey.copy()
            margin = max(min(grey.shape) / 8, 1.5 * largest)
        # a tag appeared: the skipped frames may show it already
        yield from _back_fill(skipped, found, levels, window_scale, align, options)
        skipped.clear()
        empty_run = 0 if found else empty_run + 1
        since += 1
        steps, now = _advance(found, last)
        last = now or {}  # an ID seen twice: which copy is which is unknown, search full frames
        yield found
    if skipped:  # the sequence ended in an empty stretch: search its last frame
        found, levels = _detect_grey(to_grey(skipped[-1]), *options)
        yield from _back_fill(skipped[:-1], found, levels, window_scale, align, options)
        yield found


def _back_fill(
    skipped: list[NDArray], found: list[Detection], levels: _Levels, window_scale: float,
    align: int, options: tuple
) -> list[list[Detection]]:
    """Results of an empty stretch's skipped frames (oldest first), before tags ``found``.

    ``found`` are the tags of the frame after them. They are followed backwards in time,
    frame by frame, as forwards (a full-frame search where a tag is lost); once a frame
    shows no tag, the frames before it show none either (a tag seen only there, for fewer
    than ``empty_every`` frames, is the documented miss). With an ID seen twice every
    frame is searched in full.
    """
    steps, ahead = _advance(found, {})
    out: list[list[Detection]] = []
    for frame in reversed(skipped):
        if ahead is None:  # an ID seen twice: search the older frames in full
            out.append(_detect_grey(to_grey(frame), *options)[0])
            continue
        res = _follow(frame, ahead, steps, window_scale, align, options, levels) if ahead else []
        if res is None:
            res, levels = _detect_grey(to_grey(frame), *options)
        out.append(res)
        steps, ahead = _advance(res, ahead)
    return out[::-1]


def _advance(
    found: list[Detection], last: dict[int, Detection]
) -> tuple[dict[int, NDArray[np.float64]], dict[int, Detection] | None]:
    """Tracking state after a frame: displacements since ``last`` and tags by ID.

    A tag not in ``last`` has zero displacement; the tags are None when an ID was seen
    twice (which copy is which is unknown).
    """
    steps = {d.tag_id: d.centre - last[d.tag_id].centre if d.tag_id in last
             else np.zeros(2) for d in found}
    by_id = {d.tag_id: d for d in found}
    return steps, by_id if len(by_id) == len(found) else None


def _croppable(frame: object) -> bool:
    """Whether parts of ``frame`` can be converted alone (uint16 depth is a whole-frame
    property; anything else that is not an image is left to :func:`to_grey` to refuse)."""
    return isinstance(frame, np.ndarray) and frame.ndim >= 2 and frame.dtype != np.uint16


def _follow_batch(
    frames: list[NDArray],
    last: dict[int, Detection],
    steps: dict[int, NDArray[np.float64]],
    window_scale: float,
    options: tuple,
    levels: _Levels,
) -> list[list[Detection]]:
    """Tracked tags in consecutive frames at once; the leading frames where all were found.

    The tags' quads in frame ``j`` (1-based) are predicted ``j`` steps ahead. One crop
    holding every prediction's window is cut from each frame and the crops are stacked
    into one image, so all quads are refined and decoded together. Where a crop
    extends past the frame, it is padded with the frame's edge pixels, as sampling the
    frame itself would be. The batch ends before a frame of another shape, and where the
    stack would grow too tall for OpenCV's sampling. Nothing is done (``[]``) for a frame
    kind :func:`_follow` converts whole, or without sub-pixel refinement.
    """
    book, _, min_side_px, max_errors, refine = options
    if not refine or not all(map(_croppable, frames)):
        return []
    h, w = frames[0].shape[:2]
    frames = frames[:next((k for k, f in enumerate(frames) if f.shape != frames[0].shape),
                          len(frames))]  # a crop's rows must not change within the stack
    ids = list(last)
    steps_ahead = np.arange(1, len(frames) + 1, dtype=np.float64)[:, None, None, None]
    base = np.stack([last[t].corners for t in ids])
    step = np.stack([steps[t] for t in ids])
    predicted = base + steps_ahead * step[:, None, :]  # (frames, tags, 4, 2)
    reach = (window_scale * _side_lengths(base).max(1) + len(frames) * np.abs(step).max(1)
             + _MARGIN_PX)
    centres = predicted.mean(2)
    u0, v0 = np.floor((centres - reach[:, None]).min((0, 1))).astype(int)
    u1, v1 = np.ceil((centres + reach[:, None]).max((0, 1))).astype(int)
    if max(u0, 0) >= min(u1, w) or max(v0, 0) >= min(v1, h):
        return []
    # beyond the frame edge, the crop holds what sampling the frame would: its edge pixels
    pad = (max(-v0, 0), max(v1 - h, 0), max(-u0, 0), max(u1 - w, 0))
    crops = [to_grey(f[max(v0, 0):v1, max(u0, 0):u1]) for f in frames]
    if any(pad):
        crops = [cv2.copyMakeBorder(c, *pad, cv2.BORDER_REPLICATE) for c in crops]
    rows = v1 - v0
    keep = max(1, min(len(frames), (_REMAP_ROWS - 1) // rows))
    stack = np.concatenate(crops[:keep])
    predicted = predicted[:keep]
    origin = np.array([u0, v0], dtype=np.float64)
    below = np.arange(keep)[:, None] * np.array([0.0, rows])  # crop j's offset
    quads = (predicted - origin + below[:, None, None, :]).reshape(-1, 4, 2)
    quads, ok = _refine(stack, quads, np.ones(len(quads), dtype=bool), max_ring_passes=8)
    quads = quads[ok & (_side_lengths(quads).min(1) >= min_side_px)]
    per_frame: list[list[Detection]] = [[] for _ in range(keep)]
    decoded = (_decode(stack, quads, book, max_errors, levels.sigma, whole_fit=False)
               if len(quads) else [])
    for d in decoded:
        j = int(d.centre[1] // rows)
        if not 0 <= j < keep:
            continue  # drifted out of the stack: its frame misses the tag
        per_frame[j].append(Detection(d.tag_id, d.corners + origin - below[j], d.hamming,
                                      d.quality))
    done = []
    for found in per_frame:
        if sorted(d.tag_id for d in found) != sorted(ids):
            break
        done.append(sorted(found, key=lambda d: d.tag_id))
    return done


def _follow(
    frame: NDArray,
    last: dict[int, Detection],
    steps: dict[int, NDArray[np.float64]],
    window_scale: float,
    align: int,
    options: tuple,
    levels: _Levels,
) -> list[Detection] | None:
    """Tracked tags in ``frame``: from predicted quads, else windows; None if one is lost."""
    if not _croppable(frame):
        return None
    h, w = frame.shape[:2]
    book, _, min_side_px, max_errors, refine = options
    ids = list(last)
    predicted = np.stack([last[t].corners + steps[t] for t in ids])
    sides = _side_lengths(predicted).max(1)
    moved = np.array([np.abs(steps[t]).max() for t in ids])
    half = window_scale * sides + moved + _MARGIN_PX
    centres = predicted.mean(1)
    boxes = np.concatenate([centres - half[:, None], centres + half[:, None]], axis=1)
    # one grey crop holding every window
    bu0 = max(0, int(np.floor(boxes[:, 0].min() / align)) * align)
    bv0 = max(0, int(np.floor(boxes[:, 1].min() / align)) * align)
    bu1, bv1 = min(w, int(np.ceil(boxes[:, 2].max()))), min(h, int(np.ceil(boxes[:, 3].max())))
    if bu1 <= bu0 or bv1 <= bv0:
        return None
    grey = to_grey(frame[bv0:bv1, bu0:bu1])
    offset = np.array([bu0, bv0], dtype=np.float64)
    found: list[Detection] = []
    if refine:
        quads, ok = _refine(grey, predicted - offset, np.ones(len(ids), dtype=bool),
                             max_ring_passes=8)
        quads = quads[ok & (_side_lengths(quads).min(1) >= min_side_px)]
        if len(quads):
            found = _decode(grey, quads, book, max_errors, levels.sigma, whole_fit=False)
    lost = [k for k, t in enumerate(ids) if t not in {d.tag_id for d in found}]
    if lost:
        windows = []
        for x0, y0, x1, y1 in _merge(boxes[lost]):
            u0 = max(bu0, int(np.floor(x0 / align)) * align)
            v0 = max(bv0, int(np.floor(y0 / align)) * align)
            u1, v1 = min(bu1, int(np.ceil(x1))), min(bv1, int(np.ceil(y1)))
            if u1 <= u0 or v1 <= v0:
                return None
            windows.append((u0 - bu0, v0 - bv0, u1 - bu0, v1 - bv0))
        known = {d.tag_id for d in found}
        found += [d for d in _search_windows(grey, windows, options, levels)
                  if d.tag_id not in known]
        if not set(ids) <= {d.tag_id for d in found}:
            return None
    return sorted((Detection(d.tag_id, d.corners + offset, d.hamming, d.quality)
                   for d in found), key=lambda d: d.tag_id)


def _search_windows(grey: NDArray[np.uint8], windows: list[tuple[int, int, int, int]],
                    options: tuple, levels: _Levels) -> list[Detection]:
    """Tags from the candidate search of each window ``(u0, v0, u1, v1)`` of ``grey``,
    with the levels of the last full-frame search; all candidates verified together."""
    book, threshold, min_side_px, max_errors, refine = options
    found = [_search(grey[v0:v1, u0:u1], threshold, min_side_px, levels)[:2]
             for u0, v0, u1, v1 in windows]
    quads = np.concatenate([q + np.array([u0, v0], dtype=np.float64)
                            for (q, _), (u0, v0, _, _) in zip(found, windows, strict=True)])
    white = np.concatenate([w for _, w in found])
    return _verify(grey, quads, white, book, min_side_px, max_errors, refine, levels.sigma,
                   whole_fit=False)


def _search_changes(frame: NDArray, reference: NDArray[np.uint8], levels: _Levels,
                    margin: float, align: int, options: tuple) -> list[Detection] | None:
    """Tags of an empty-stretch frame, searched only where it changed since ``reference``.

    ``reference`` holds, for every pixel, its value when it was last searched without
    finding a tag; it is brought up to date where this frame is searched and shows none.
    None when the frame must be searched whole (over half of it changed, or a frame kind
    converted as a whole).
    """
    if not _croppable(frame) or frame.shape[:2] != reference.shape:
        return None
    grey = to_grey(frame)
    windows = _changed_windows(grey, reference, levels.sigma, margin, align)
    if windows is None:
        return None
    found = _search_windows(grey, windows, options, levels) if windows else []
    if not found:
        for u0, v0, u1, v1 in windows:
            reference[v0:v1, u0:u1] = grey[v0:v1, u0:u1]
    return found


def _changed_windows(grey: NDArray[np.uint8], reference: NDArray[np.uint8], sigma: float,
                     margin: float, align: int) -> list[tuple[int, int, int, int]] | None:
    """Windows ``(u0, v0, u1, v1)`` around every block of ``grey`` that changed since
    ``reference``, grown by ``margin`` px and merged; None if they cover over half of it.

    A pixel changed when it differs by more than ``max(5, 3 sqrt(2) sigma)`` grey levels
    (noise of a difference of two frames), a block of ``_BLOCK_PX`` squared pixels when at
    least ``_CHANGED_FRACTION`` of its pixels did.
    """
    h, w = grey.shape
    level = max(5.0, 3.0 * np.sqrt(2.0) * sigma)
    _, changed = cv2.threshold(cv2.absdiff(grey, reference), level, 255, cv2.THRESH_BINARY)
    bw, bh = max(w // _BLOCK_PX, 1), max(h // _BLOCK_PX, 1)
    blocks = cv2.resize(changed, (bw, bh), interpolation=cv2.INTER_AREA)
    blocks = (blocks > 255 * _CHANGED_FRACTION).astype(np.uint8)
    if not blocks.any():
        return []
    _, _, stats, _ = cv2.connectedComponentsWithStats(blocks, connectivity=8)
    x, y, dx, dy = stats[1:, :4].T.astype(np.float64)
    sx, sy = w / bw, h / bh
    boxes = np.stack([x * sx - margin, y * sy - margin, (x + dx) * sx + margin,
                      (y + dy) * sy + margin], axis=1)
    windows = []
    for x0, y0, x1, y1 in _merge(boxes):
        u0, v0 = (max(0, int(np.floor(c / align)) * align) for c in (x0, y0))
        windows.append((u0, v0, min(w, int(np.ceil(x1))), min(h, int(np.ceil(y1)))))
    if sum((u1 - u0) * (v1 - v0) for u0, v0, u1, v1 in windows) > 0.5 * w * h:
        return None
    return windows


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
