"""Single-frame BEEtag detection with sub-pixel corners and no threshold tuning.

Algorithm
---------
1. **Grey conversion.** uint8 grey is used as is; BGR(A) colour is converted with
   OpenCV's luma weights; uint16 is scaled to 8 bits from its bit depth (the smallest of
   8, 10, 12, 14 or 16 bits that holds the frame's maximum), so 10/12-bit camera data is
   not crushed into the bottom of the range.
2. **Candidates.** The image is compared with its local mean (box filter, i.e. O(1) per
   pixel): a pixel is dark if it lies at least ``C`` below the mean of its
   neighbourhood, bright if at least ``C`` above it. ``C`` is not tuned by hand: it is
   ``max(4.5, 3.5 sigma, 3 sigma_local)`` where ``sigma`` is the frame's pixel noise,
   estimated robustly from the median absolute difference of horizontally adjacent
   pixels, and ``sigma_local`` the robust spread (MAD) of pixel minus neighbourhood mean,
   which also holds the background texture at the neighbourhood's scale. A tag's rings
   lie about half the tag's contrast from the mean, speckle of noise and texture only
   just: so pixels are kept only within two pixels of one at least ``2 C`` from the
   mean, which removes most of the contours a textured frame would otherwise trace.
   Large tags, whose rings are wider than the neighbourhood, keep closed bands along the
   rings' edges, so one block size serves all sizes. When ``min_side_px`` allows it
   (tags of at least 24 px), the search runs on a 2x or 4x area-downscaled image;
   everything after runs at full resolution. Outer boundaries (``RETR_CCOMP``, so that
   components inside holes of others count) are approximated by polygons, and convex
   quadrilaterals of plausible size and shape become candidates:

   * of dark components: the black ring's outline, where the tag has a white margin or
     a brighter surround;
   * of bright components: the white square inside the black ring (cells 1 to 8 of the
     9-cell grid), mapped to the outer square through its homography. Every tag has
     it, also one cut at its black border and glued on a dark body (the paper's case,
     and BEEtag's own examples), whose ring merges with the body and has no outline.

   A cheap ring test on the rough quad (the centres of most ring cells on the right side
   of the tag's own threshold, and code cells of both colours, as every code has) drops
   most of the others before refinement. A tag darker
   than its surroundings (in shade on bright ground) has a white margin that is itself
   dark against the local mean, so its outline is the margin's, one cell too large on
   each side: an outline failing the ring test is tried again cut back from 11 to 9
   cells. Outlines are refined first; a white square only where no outline of the same
   tag converged.
3. **Sub-pixel corners.** A first pass finds the outer edge along image normals of the
   candidate's sides (centroid of the positive, dark-to-bright outward, derivative).
   Then, through the current homography and in tag coordinates, intensity profiles are
   sampled (bilinear, one ``cv2.remap`` for all candidates) across the black ring's two
   edges and the white ring's inner edge at 16 points of each side, away from the
   corners (shrunk outlines and white squares start here). Blur erodes an edge's
   derivative lobe on the side of a neighbouring edge one cell away, so the midpoint of
   a one-cell stripe's two edges is unbiased, not each edge. Where the surround is
   brighter than the ring, that is the black ring's centre line, and the outer edge is
   put half a cell outside it. Where the outer edge has less than half the inner edge's
   contrast (a dark surround), the outer edge is put 1.5 cells outside the white ring's
   centre line where the code cell inside is black, and one cell outside the black
   ring's inner edge (then an edge with no neighbour) where it is white. A weighted
   total-least-squares line with outlier rejection is fitted per side (refitted without
   the outliers, if any) and neighbouring lines are intersected. Such passes repeat,
   each quad on its own, until no corner moves by more than 0.025 px (two to four ring
   passes; each step is about a quarter of the previous one, so the remaining change is
   below 0.01 px), and quads that do not converge (locked onto other structure) are
   dropped. Using whole edges rather than the corner neighbourhood keeps corners
   accurate under blur, where ``cv2.cornerSubPix`` is pulled toward the tag.
4. **Verification and bits.** A homography maps the refined corners to the 9x9 cell grid;
   3x3 points in the central half of each cell are sampled bilinearly and averaged. The
   tag's own threshold is the midpoint of the mean black-ring and mean white-ring cell
   intensities; every black-ring cell must be below it and every white-ring cell above
   it, except at most one cell (a ring corner hidden by an overhanging object or by the
   ground the tag dips below), and the ring contrast must clearly exceed the noise.
   The 5x5 code is decoded with :meth:`Codebook.decode_many` (rotation-aware), correcting
   at most ``codebook.max_correctable`` bit errors, and only in cells whose mean lies
   close to the threshold (a confidently read bit is never flipped), and never on a ring
   with a wrong cell, so a wrong ID needs several confident misreads plus a (nearly) perfect
   ring. A read is also refused when flipping up to three of its unsure cells (within half a
   contrast of the threshold; more than six unsure cells refuse it outright) gives an exact
   codeword of another ID or orientation: the master list ignores rotations, so one misread
   bit can otherwise turn a small, tilted tag into another valid one. Blur mixes small
   cells with their neighbours (a lone code cell reads paler than the wide black ring),
   so a quad whose ring is right but whose bits fail these rules is read once more from
   cell values with the blur taken out: the 11 x 11 cell means (the tag and one cell
   around it) are fitted by least squares as a separable Gaussian blur of
   piecewise-constant cells (ring cells black or white, the others free), at the blur
   sigma of 0.5-2 px that fits best; the same rules then apply to the solved values.
   Where the edges themselves fail (H.264 at a low bitrate smears and rings them, so a
   candidate's edge refinement does not converge, or converges a fraction of a cell off
   and its ring reads right but its bits do not), the tag is fitted as a whole
   (:mod:`gaptrack.tags.tagfit`: a blurred piecewise-constant tag through its
   homography, corners and blur by Levenberg-Marquardt over every pixel of the tag) and
   read again by the same rules. It costs milliseconds per tag, so it runs only there.
   Corners are then rotated so that corner 0 is the canonical top-left
   (``docs/conventions.md``).
5. **De-duplication.** Detections whose centres lie within half a side of a better one
   are dropped.

``quality`` is ``clip(0.5 + 0.5 m, 0, 1)`` where ``m`` is the smallest signed margin, over
all 81 cells, of the cell mean from the tag threshold toward its expected colour, in units
of half the ring contrast: 1 for a crisp tag, 0.5 when some cell sits on the threshold,
below 0.5 only when a bit was corrected or one ring cell is wrong.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from itertools import combinations
from math import prod

import cv2
import numpy as np
from numpy.typing import NDArray

from gaptrack.errors import ConfigError, InputError
from gaptrack.tags.codebook import TAG_CELLS, Codebook
from gaptrack.tags.tagfit import fit_tag

__all__ = ["Detection", "detect", "to_grey"]

_BLOCK = 13  # adaptive-threshold neighbourhood at the search scale, px
_MIN_C = 4.5  # smallest adaptive-threshold offset, grey levels
_NEAR_STRONG = np.ones((5, 5), np.uint8)  # reach of a strong pixel in the contrast masks
_SUB = (-0.25, 0.0, 0.25)  # sample offsets inside a cell, cells
_EDGE_T = np.linspace(0.12, 0.88, 16)  # sample positions along a side (fraction)
_PROFILE_U = np.linspace(-1.0, 1.0, 17)  # samples along each edge-normal profile
_CONVERGED = 0.025  # corner step below which refinement stops, px (the next is ~4x less)
_NEXT = np.array([1, 2, 3, 0])  # corner k+1 (side k joins corners k and k+1)
_PREV = np.array([3, 0, 1, 2])  # corner k-1
_CORNERS = np.arange(4)  # corner k


@dataclass(frozen=True)
class Detection:
    """One decoded tag.

    Attributes
    ----------
    tag_id : int
        Decoded BEEtag ID.
    corners : ndarray, shape (4, 2)
        Outer corners of the black square, px (``u``, ``v``), in the order of
        ``docs/conventions.md``: 0 top-left (rear-left) of the canonical image,
        1 front-left, 2 front-right, 3 rear-right.
    hamming : int
        Bit errors corrected.
    quality : float
        0..1, from the worst cell's margin to the tag threshold (see module notes).
    """

    tag_id: int
    corners: NDArray[np.float64]
    hamming: int
    quality: float

    @cached_property
    def centre(self) -> NDArray[np.float64]:
        """Intersection of the diagonals, shape (2,)."""
        return _diagonal_intersection(self.corners[None])[0]

    @property
    def front_direction(self) -> NDArray[np.float64]:
        """Unit vector from the centre toward the midpoint of the front edge, shape (2,)."""
        d = 0.5 * (self.corners[1] + self.corners[2]) - self.centre
        return d / np.linalg.norm(d)


def _diagonal_intersection(quads: NDArray[np.float64]) -> NDArray[np.float64]:
    """Intersection of the diagonals 0-2 and 1-3 of quads (N, 4, 2), shape (N, 2)."""
    p, r = quads[:, 0], quads[:, 2] - quads[:, 0]
    q, s = quads[:, 1], quads[:, 3] - quads[:, 1]
    cross = r[:, 0] * s[:, 1] - r[:, 1] * s[:, 0]
    qp = q - p
    t = (qp[:, 0] * s[:, 1] - qp[:, 1] * s[:, 0]) / cross
    return p + t[:, None] * r


def to_grey(image: NDArray) -> NDArray[np.uint8]:
    """Convert a frame to 2-D uint8 grey.

    Parameters
    ----------
    image : ndarray
        (H, W) or (H, W, 1) grey, or (H, W, 3) BGR / (H, W, 4) BGRA colour; uint8 or
        uint16 (scaled from its bit depth, see module notes).

    Raises
    ------
    InputError
        For any other array kind, shape or dtype, or an empty image.
    """
    if not isinstance(image, np.ndarray):
        raise InputError(f"expected a numpy image array, got {type(image).__name__}")
    if image.size == 0:
        raise InputError(f"image is empty (shape {image.shape})")
    if image.dtype not in (np.uint8, np.uint16):
        raise InputError(
            f"unsupported image dtype {image.dtype}",
            hint="pass uint8 or uint16 pixels (convert float images explicitly)",
        )
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (3, 4)):
        raise InputError(
            f"unsupported image shape {image.shape}",
            hint="pass a (H, W) grey or (H, W, 3) BGR image",
        )
    if image.dtype == np.uint16:
        peak = int(image.max())
        bits = next(b for b in (8, 10, 12, 14, 16) if peak < (1 << b))
        image = cv2.convertScaleAbs(image, alpha=255.0 / ((1 << bits) - 1))
    if image.ndim == 3:
        code = cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        image = cv2.cvtColor(image, code)
    return np.ascontiguousarray(image)


def _histogram(values: NDArray[np.uint8]) -> NDArray[np.float64]:
    """Counts of each grey level 0..255 in a uint8 array, shape (256,)."""
    return cv2.calcHist([np.ascontiguousarray(values)], [0], None, [256], [0, 256]).ravel(
    ).astype(np.float64)


def _noise_sigma(grey: NDArray[np.uint8]) -> float:
    """Robust pixel-noise estimate from adjacent-pixel differences, grey levels."""
    rows = grey[:: max(1, grey.shape[0] // 128)]
    if rows.shape[1] < 2:
        return 0.0
    cdf = np.cumsum(_histogram(cv2.absdiff(rows[:, 1:], rows[:, :-1])))
    mad = float(np.searchsorted(cdf, 0.5 * cdf[-1]))
    return 1.4826 * mad / np.sqrt(2.0)


def _local_sigma(small: NDArray[np.uint8], mean: NDArray[np.uint8]) -> float:
    """Robust spread of pixel minus neighbourhood mean (noise plus texture), grey levels."""
    step = max(1, small.shape[0] // 64)
    cdf = np.cumsum(_histogram(cv2.absdiff(small[::step], mean[::step])))
    half = 0.5 * cdf[-1]
    k = int(np.searchsorted(cdf, half))
    below = cdf[k - 1] if k else 0
    # interpolate within the integer bin [k - 0.5, k + 0.5] (|dev| is integer-valued)
    mad = max(k - 0.5, 0.0) + (half - below) / max(cdf[k] - below, 1) * (1.0 if k else 0.5)
    return 1.4826 * mad


_COARSE = 4  # the coarsest search scale, for tags of 48 px and more


def _search_scale(min_side_px: float) -> int:
    """Downscaling factor (1, 2 or 4) of the candidate search for tags >= min_side_px."""
    scale = 1
    while scale < 4 and min_side_px / (2 * scale) >= 12.0:
        scale *= 2
    return scale


def _search_image(grey: NDArray[np.uint8], scale: int) -> NDArray[np.uint8]:
    """Area-downscaled copy of ``grey`` (or itself) for the candidate search."""
    if scale == 1:
        return grey
    h, w = grey.shape
    return cv2.resize(grey, (w // scale, h // scale), interpolation=cv2.INTER_AREA)


def _binarise(
    small: NDArray[np.uint8], threshold: float | None, c_offset: float | None, sigma: float = 0.0
) -> tuple[NDArray[np.uint8], NDArray[np.uint8], float]:
    """Dark- and bright-pixel masks (0/1) of the search image and the adaptive offset used.

    A pixel is dark if it lies at least ``C`` below its neighbourhood mean, bright if at
    least ``C`` above it (with a manual global ``threshold``: below it, or not).
    ``c_offset`` None estimates ``C`` from the image and the pixel noise ``sigma``:
    ``max(4.5, 3.5 sigma, 3 sigma_local)``. Pixels with fewer than two 8-neighbours of
    their kind are cleared: they cannot belong to a closed ring, and they dominate the
    contour count on texture.
    """
    if threshold is not None:
        _, dark = cv2.threshold(small, threshold * 255.0, 1, cv2.THRESH_BINARY_INV)
        return _clear_specks(dark), _clear_specks(1 - dark), 0.0
    mean = cv2.blur(small, (_BLOCK, _BLOCK), borderType=cv2.BORDER_REPLICATE)
    if c_offset is None:
        c_offset = max(_MIN_C, 3.5 * sigma, 3.0 * _local_sigma(small, mean))
    return (_contrast_mask(cv2.subtract(mean, small), c_offset),
            _contrast_mask(cv2.subtract(small, mean), c_offset), c_offset)


def _contrast_mask(excess: NDArray[np.uint8], c_offset: float) -> NDArray[np.uint8]:
    """Pixels (0/1) at least ``C`` beyond their neighbourhood mean (``excess`` is how far),
    kept only within two pixels of one at least ``2 C`` beyond it.

    A tag's rings lie far beyond the mean (half the tag's contrast); speckle of noise and
    texture only just, and it is most of the contours a frame would otherwise trace.
    """
    # at least ceil(C) from the (rounded) mean, as cv2.adaptiveThreshold
    _, mask = cv2.threshold(excess, np.ceil(c_offset) - 1, 1, cv2.THRESH_BINARY)
    _, strong = cv2.threshold(excess, np.ceil(2.0 * c_offset) - 1, 1, cv2.THRESH_BINARY)
    return cv2.bitwise_and(mask, cv2.dilate(strong, _NEAR_STRONG))


def _clear_specks(mask: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """``mask`` (0/1) without pixels that have fewer than two set 8-neighbours."""
    count = cv2.boxFilter(mask, -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
    return cv2.bitwise_and(mask, cv2.compare(count, 3, cv2.CMP_GE))


def _candidates(
    dark: NDArray[np.uint8], bright: NDArray[np.uint8], scale: int, min_side_px: float
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Candidate outer squares, shape (N, 4, 2), px at full resolution, clockwise; and
    whether each comes from a white square (N,).

    Outer boundaries of dark components give the black ring's outline. Outer boundaries
    of bright components give the white square inside the ring (cells 1 to 8 of the
    9-cell grid), whose outer corners follow through the square's homography: a tag cut
    at its black border on a dark body has no outline of its own, only its white square.
    """
    inner = (TAG_CELLS - 2) / TAG_CELLS  # white square side / outer side
    dark_q = _outer_quads(dark, min_side_px / scale)
    white_q = _outer_quads(bright, inner * min_side_px / scale)
    q = np.concatenate([dark_q, white_q])
    white = np.arange(len(q)) >= len(dark_q)
    if len(q) == 0:
        return q, white
    # contour points are centres of the outermost pixels: the edge lies ~half a pixel
    # further out; then pixel centres of the search scale to full resolution
    centre = q.mean(1, keepdims=True)
    radial = q - centre
    q = centre + radial * (1 + 0.7 / np.maximum(np.linalg.norm(radial, axis=2, keepdims=True), 1))
    q = scale * (q + 0.5) - 0.5
    if white.any():
        q[white] = _remap_cells(q[white], 1.0, TAG_CELLS - 1.0, 0.0, float(TAG_CELLS))
    return q, white


def _outer_quads(mask: NDArray[np.uint8], min_side: float) -> NDArray[np.float64]:
    """Convex quadrilaterals (N, 4, 2), clockwise, approximating outer boundaries of
    components of ``mask`` (any nesting) with sides of at least about ``min_side``."""
    contours, hierarchy = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return np.empty((0, 4, 2))
    lengths = np.fromiter(map(len, contours), dtype=np.int64, count=len(contours))
    quads = [
        approx
        for i in np.flatnonzero((hierarchy[0, :, 3] < 0) & (lengths >= 2.6 * min_side))
        if (approx := _quad(contours[i])) is not None
    ]
    if not quads:
        return np.empty((0, 4, 2))
    q = np.asarray(quads, dtype=np.float64)
    sides = _side_lengths(q)
    return _clockwise(q[(sides.min(1) >= 0.8 * min_side) & (sides.min(1) >= 0.25 * sides.max(1))])


def _quad(contour: NDArray[np.int32]) -> NDArray[np.int32] | None:
    """Convex 4-vertex polygon approximating a contour, or None."""
    approx = cv2.approxPolyDP(contour, 0.04 * len(contour) + 0.5, True)
    if len(approx) != 4 or not cv2.isContourConvex(approx):
        return None
    return approx[:, 0, :]


def _clockwise(q: NDArray[np.float64]) -> NDArray[np.float64]:
    """Quads (N, 4, 2) reordered clockwise on screen (v down: positive shoelace sum)."""
    nxt = q[:, _NEXT]
    area = np.sum(q[:, :, 0] * nxt[:, :, 1] - nxt[:, :, 0] * q[:, :, 1], axis=1)
    q[area < 0] = q[area < 0, ::-1]
    return q


def _remap_cells(
    quads: NDArray[np.float64], lo: float, hi: float, new_lo: float, new_hi: float
) -> NDArray[np.float64]:
    """Quads (N, 4, 2) spanning cells [lo, hi]^2 of a tag, re-cut to span [new_lo, new_hi]^2."""
    src = np.array([[lo, lo], [hi, lo], [hi, hi], [lo, hi]], np.float32)
    dst = np.array([[new_lo, new_lo], [new_hi, new_lo], [new_hi, new_hi], [new_lo, new_hi]])
    hom = np.stack([cv2.getPerspectiveTransform(src, qd.astype(np.float32)) for qd in quads])
    return _apply(hom, np.broadcast_to(dst, quads.shape))


def _sample(grey: NDArray[np.uint8], pts: NDArray[np.float64]) -> NDArray[np.float32]:
    """Bilinear samples of ``grey`` at points (..., 2), shape (...)."""
    flat = pts.reshape(-1, 2).astype(np.float32)
    n = flat.shape[0]
    width = 1024
    rows = -(-n // width)
    mapx = np.full(rows * width, -10.0, dtype=np.float32)
    mapy = np.full(rows * width, -10.0, dtype=np.float32)
    mapx[:n], mapy[:n] = flat[:, 0], flat[:, 1]
    out = cv2.remap(
        grey,
        mapx.reshape(rows, width),
        mapy.reshape(rows, width),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return out.ravel()[:n].astype(np.float32).reshape(pts.shape[:-1])


def _refine(
    grey: NDArray[np.uint8],
    quads: NDArray[np.float64],
    ring_first: NDArray[np.bool_] | None = None,
    max_ring_passes: int = 4,
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Sub-pixel outer corners of quads (N, 4, 2); refined quads and a validity mask.

    Pass 0 locates the outer edge alone, in a window of +-1 cell around the contour
    polygon. Later passes sample through the current homography, in tag coordinates,
    and locate both edges of the black ring (outer: dark to bright outward; inner: bright
    to dark). Blur erodes each edge's derivative lobe on the ring side, pushing the two
    estimates apart by the same amount, so their midpoint, the ring centre line, is
    unbiased; the outer edge is placed half a cell outside it. A quad stops once a ring
    pass moves no corner by more than ``_CONVERGED`` px (at least two ring passes); each
    quad's result depends only on its own starting polygon, never on the other quads.
    Quads flagged in ``ring_first`` (shrunk outlines, whose outer edge search would lock
    onto the margin's outer edge) start with a ring pass.
    """
    q = quads.copy()
    ring_first = np.zeros(len(q), dtype=bool) if ring_first is None else ring_first
    ok = np.ones(len(q), dtype=bool)
    move = np.zeros(len(q))
    active = np.arange(len(q))
    for it in range(max_ring_passes + 1):
        qa = q[active]
        p, w = _edge_points(grey, qa, ring_first[active] | (it > 0))
        w = w * (w > 0.3 * _median16(w))
        normal, dist = _fit_lines(p, w)
        # drop outliers (occlusion, clutter) and refit if any
        resid = np.abs(p[..., 0] * normal[..., :1] + p[..., 1] * normal[..., 1:] - dist[..., None])
        outlier = (resid > np.maximum(3.0 * 1.4826 * _median16(resid), 0.3)) & (w > 0)
        if outlier.any():
            w = np.where(outlier, 0.0, w)
            normal, dist = _fit_lines(p, w)
        new = _intersect(normal, dist)
        cell = _side_lengths(qa).min(1) / TAG_CELLS
        good = np.isfinite(new).all((1, 2)) & (w > 0).sum(2).min(1).astype(bool)
        d = new - qa
        step = np.where(good, np.hypot(d[..., 0], d[..., 1]).max(1), np.inf)
        good &= step < 1.5 * cell + 1.0
        ok[active] &= good
        q[active] = np.where(good[:, None, None], new, qa)
        move[active] = step
        # converged: a ring pass, after at least one other ring pass, moved little
        done = (step < _CONVERGED) & (it + ring_first[active] >= 2)
        active = active[good & ~done]
        if active.size == 0:
            break
    # a true tag converges; a quad locked onto other structure keeps drifting
    ok &= move < np.maximum(0.15, 0.02 * _side_lengths(q).min(1) / TAG_CELLS)
    return q, ok


def _median16(x: NDArray[np.float64]) -> NDArray[np.float64]:
    """Median over the last axis of length ``_EDGE_T.size`` (even), keeping the axis."""
    k = _EDGE_T.size // 2
    part = np.partition(x, (k - 1, k), axis=-1)
    return 0.5 * (part[..., k - 1 : k] + part[..., k : k + 1])


def _edge_points(
    grey: NDArray[np.uint8], q: NDArray[np.float64], ring: NDArray[np.bool_]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Edge points and weights of quads (N, 4, 2): ring passes where ``ring``, else outer."""
    if ring.all():
        return _ring_edge_points(grey, q)
    if not ring.any():
        return _outer_edge_points(grey, q)
    p, w = np.empty((len(q), 4, _EDGE_T.size, 2)), np.empty((len(q), 4, _EDGE_T.size))
    p[ring], w[ring] = _ring_edge_points(grey, q[ring])
    p[~ring], w[~ring] = _outer_edge_points(grey, q[~ring])
    return p, w


def _side_lengths(quads: NDArray[np.float64]) -> NDArray[np.float64]:
    """Side lengths (N, 4) of quads (N, 4, 2); side k joins corners k and k+1."""
    d = quads[:, _NEXT] - quads
    return np.hypot(d[..., 0], d[..., 1])


def _outer_edge_points(
    grey: NDArray[np.uint8], q: NDArray[np.float64], u: NDArray[np.float64] = _PROFILE_U
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Outer-edge points (N, 4, K, 2) and weights (N, 4, K), searched along image normals."""
    a, b = q, q[:, _NEXT]
    length = np.linalg.norm(b - a, axis=2, keepdims=True)  # (N, 4, 1)
    d = (b - a) / np.maximum(length, 1e-9)
    n = np.stack([d[..., 1], -d[..., 0]], axis=-1)  # outward for clockwise quads
    offs = (length / TAG_CELLS) * u  # (N, 4, M)
    base = a[:, :, None, :] + _EDGE_T[None, None, :, None] * (b - a)[:, :, None, :]
    pts = base[:, :, :, None, :] + offs[:, :, None, :, None] * n[:, :, None, None, :]
    rise = np.clip(np.diff(_sample(grey, pts), axis=-1), 0.0, None)  # (N, 4, K, M-1)
    mid = 0.5 * (offs[..., 1:] + offs[..., :-1])[:, :, None, :]
    edge = (rise * mid).sum(-1) / np.maximum(rise.sum(-1), 1e-6)
    return base + edge[..., None] * n[:, :, None, :], rise.max(-1)


# side k of the cell square [0, 9]^2: start, direction along the side, outward normal
_SIDE_START = np.array([[0.0, 0.0], [9.0, 0.0], [9.0, 9.0], [0.0, 9.0]])
_SIDE_DIR = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
_SIDE_OUT = np.array([[0.0, -1.0], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
# sample positions along the sides, cells, shape (4, K, 2)
_ALONG = _SIDE_START[:, None, :] + TAG_CELLS * _EDGE_T[None, :, None] * _SIDE_DIR[:, None, :]


# ring-pass samples in cell coordinates: point = base + half * spread, where half is the
# quad's profile half-width (cells); axes (side 4, along K, edge 3, M). The edges lie 0, 1
# and 2 cells inside the outer side: the black ring's outer and inner edges, and the
# white ring's inner edge (against the code cells)
_EDGE_DEPTH = np.array([0.0, -1.0, -2.0])
_RING_BASE = np.broadcast_to(
    _ALONG[:, :, None, None, :] + _EDGE_DEPTH[None, None, :, None, None]
    * _SIDE_OUT[:, None, None, None, :],
    (4, _EDGE_T.size, _EDGE_DEPTH.size, _PROFILE_U.size, 2)).copy()
_RING_SPREAD = np.broadcast_to(
    _PROFILE_U[None, None, None, :, None] * _SIDE_OUT[:, None, None, None, :],
    _RING_BASE.shape).copy()
_PROFILE_MID = 0.5 * (_PROFILE_U[1:] + _PROFILE_U[:-1])
_RISING = np.array([1.0, -1.0, 1.0])[:, None]  # each edge's sign of change outward
# an outer edge counts where the surround lies this fraction of the ring's contrast above
# the black ring (a white margin, or ground brighter than the ring)
_LIT = 0.5
# centres of the cells beside each sample point, shape (4, K, 4, 2): outside the tag, in
# the black ring, the white ring and the outer code cells
_CELL_ROWS = (_ALONG[:, :, None, :] + np.array([0.5, -0.5, -1.5, -2.5])[None, None, :, None]
              * _SIDE_OUT[:, None, None, :])
# inner edges are used only half a cell or more from the white square's corners, where
# the perpendicular edge of the next side does not reach into their profiles
_AWAY_FROM_CORNERS = np.abs(TAG_CELLS * _EDGE_T - TAG_CELLS / 2) <= TAG_CELLS / 2 - 1.5


def _ring_edge_points(
    grey: NDArray[np.uint8], q: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Outer-edge points (N, 4, K, 2) and weights (N, 4, K) from the edges of the rings.

    Each edge position is the centroid of its profile's derivative lobe, in units of
    the half-width ``half`` around its nominal depth. Blur erodes a lobe on the side of a
    neighbouring edge one cell away, so only the midpoint of the two edges of a one-cell
    stripe is unbiased:

    * where the surround is brighter than the ring, the black ring's centre line, half a
      cell inside the outer edge: ``0.5 * half * (r_0 + r_1)`` from the current side;
    * where the outer edge has less than half the inner edge's contrast (a tag cut at its
      border on a dark body) and the code cell inside is black, the centre line of the
      white ring, 1.5 cells inside: ``0.5 * half * (r_1 + r_2)``;
    * there, where the code cell is white, the black ring's inner edge, which then has
      no neighbouring edge on either side: ``half * r_1``.

    Points next to a code cell that is neither clearly black nor white, or within
    half a cell of the white square's corners, get no weight there. A dark surround is
    trusted only on three sides or more, as on a body; elsewhere the black ring's centre
    line is used throughout.
    """
    hom = _homographies(q)
    cell_px = _side_lengths(q).mean(1) / TAG_CELLS  # (N,)
    half = np.minimum(0.5, 3.0 / cell_px)  # window half-width, cells
    cells = _RING_BASE + half[:, None, None, None, None, None] * _RING_SPREAD
    prof = _sample(grey, _apply(hom, cells))  # (N, 4, K, E, M)
    lobe = np.clip(np.diff(prof, axis=-1) * _RISING, 0.0, None)  # (N, 4, K, E, M-1)
    rel = (lobe @ _PROFILE_MID) / np.maximum(lobe.sum(-1), 1e-6)  # (N, 4, K, E)
    peak = lobe.max(-1)  # (N, 4, K, E)
    # cell centres beside each point: surround, black ring, white ring, code, whose
    # levels hold even while the quad is still off by part of a cell
    surround, ring, white, code = np.moveaxis(_sample(grey, _apply(hom, _CELL_ROWS[None])), -1, 0)
    black = _median16(ring)
    contrast = np.maximum(_median16(white) - black, 1e-6)  # (N, 4, 1)
    lit = surround - black >= _LIT * contrast  # (N, 4, K)
    code = (code - black) / contrast
    code_black, code_white = code < 0.25, code > 0.75
    # a dark surround is trusted only around (nearly) the whole tag, as on a body; on a
    # tag with a bright surround, a dark side is a cover or a misplaced profile, and the
    # two black-ring edges count there as elsewhere (their weight is the weaker lobe)
    on_body = ((~lit).mean(-1) > 0.5).sum(-1) >= 3  # (N,)
    lit = lit | ~on_body[:, None, None]
    shift = np.where(lit, 0.5 * (rel[..., 0] + rel[..., 1]),
                     np.where(code_black, 0.5 * (rel[..., 1] + rel[..., 2]), rel[..., 1]))
    weight = np.where(lit, np.minimum(peak[..., 0], peak[..., 1]),
                      np.where(code_black, np.minimum(peak[..., 1], peak[..., 2]),
                               np.where(code_white, peak[..., 1], 0.0)) * _AWAY_FROM_CORNERS)
    shift *= half[:, None, None]
    edge = _ALONG[None] + shift[..., None] * _SIDE_OUT[None, :, None, :]  # (N, 4, K, 2)
    return _apply(hom, edge), weight


def _apply(hom: NDArray[np.float64], pts: NDArray[np.float64]) -> NDArray[np.float64]:
    """Apply homographies (N, 3, 3) to points (N or 1, ..., 2) in cell coordinates.

    Many points per quad go through ``cv2.perspectiveTransform`` one quad at a time
    (about 3x faster than numpy broadcasting); a few points per quad stay in numpy, where
    the per-quad call overhead would dominate.
    """
    shape = (len(hom), *pts.shape[1:])
    per_quad = prod(pts.shape[1:-1])
    if per_quad >= 256:
        flat = np.broadcast_to(pts, shape).reshape(len(hom), per_quad, 1, 2)
        return np.stack([cv2.perspectiveTransform(p, h) for p, h in zip(flat, hom, strict=True)]
                        ).reshape(shape)
    h = hom.reshape(len(hom), 9, *([1] * (pts.ndim - 2)))
    x, y = pts[..., 0], pts[..., 1]
    den = h[:, 6] * x + h[:, 7] * y + h[:, 8]
    out = np.empty(shape)
    out[..., 0] = (h[:, 0] * x + h[:, 1] * y + h[:, 2]) / den
    out[..., 1] = (h[:, 3] * x + h[:, 4] * y + h[:, 5]) / den
    return out


def _fit_lines(
    p: NDArray[np.float64], w: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Weighted TLS lines through points (N, 4, K, 2): unit normals (N, 4, 2), offsets (N, 4)."""
    ws = np.maximum(w.sum(-1, keepdims=True), 1e-12)
    c = (p * w[..., None]).sum(2) / ws
    r = p - c[:, :, None, :]
    sxx = (w * r[..., 0] ** 2).sum(-1)
    syy = (w * r[..., 1] ** 2).sum(-1)
    sxy = (w * r[..., 0] * r[..., 1]).sum(-1)
    theta = 0.5 * np.arctan2(2 * sxy, sxx - syy)  # direction of the line
    normal = np.stack([-np.sin(theta), np.cos(theta)], axis=-1)
    return normal, (normal * c).sum(-1)


def _intersect(normal: NDArray[np.float64], dist: NDArray[np.float64]) -> NDArray[np.float64]:
    """Corner k = intersection of side k-1 and side k lines, shape (N, 4, 2)."""
    n1, d1 = normal[:, _PREV], dist[:, _PREV]
    det = n1[..., 0] * normal[..., 1] - n1[..., 1] * normal[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = (d1 * normal[..., 1] - dist * n1[..., 1]) / det
        y = (n1[..., 0] * dist - normal[..., 0] * d1) / det
    return np.stack([x, y], axis=-1)


def _homographies(quads: NDArray[np.float64]) -> NDArray[np.float64]:
    """Homographies (N, 3, 3) from cell coordinates [0, 9]^2 to the image quads (N, 4, 2)."""
    src = np.array([[0, 0], [TAG_CELLS, 0], [TAG_CELLS, TAG_CELLS], [0, TAG_CELLS]], np.float32)
    return np.stack([cv2.getPerspectiveTransform(src, qd.astype(np.float32)) for qd in quads])


_RING_BLACK = np.zeros((TAG_CELLS, TAG_CELLS), dtype=bool)
_RING_BLACK[[0, -1], :] = _RING_BLACK[:, [0, -1]] = True
_RING_WHITE = np.zeros_like(_RING_BLACK)
_RING_WHITE[1:-1, 1:-1] = True
_RING_WHITE[2:-2, 2:-2] = False


def _cell_grid(sub: tuple[float, ...], first: float = 0.0, count: int = TAG_CELLS
               ) -> NDArray[np.float64]:
    """Sample points at offsets ``sub`` x ``sub`` around each centre of ``count`` x
    ``count`` cells from cell ``first`` on, shape (1, count k, count k, 2)."""
    g = (first + np.arange(count)[:, None] + 0.5 + np.array(sub)[None, :]).ravel()
    gx, gy = np.meshgrid(g, g)
    return np.stack([gx, gy], axis=-1)[None]


_CELL_GRID = _cell_grid(_SUB)  # 3 x 3 points in the central half of each cell
_CENTRE_GRID = _cell_grid((0.0,))  # cell centres only (the cheap ring test)


def _cell_means(
    grey: NDArray[np.uint8], quads: NDArray[np.float64], grid: NDArray[np.float64] = _CELL_GRID,
    cells: int = TAG_CELLS,
) -> NDArray[np.float64]:
    """Mean of the samples of each cell's points in ``grid`` (:func:`_cell_grid` of
    ``cells`` x ``cells`` cells), shape (N, cells, cells)."""
    k = grid.shape[1] // cells
    vals = _sample(grey, _apply(_homographies(quads), grid)).astype(np.float64)
    return vals.reshape(-1, cells, k, cells, k).mean(axis=(2, 4))


def _plausible(grey: NDArray[np.uint8], quads: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Cheap ring test on unrefined quads (N, 4, 2): most ring cells (centre samples) on
    the right side of the midpoint of the ring means, and a code that is neither all
    white nor all black (every code of the master list has 4 to 21 white cells of 25)."""
    cells = _cell_means(grey, quads, _CENTRE_GRID)
    black, white = cells[:, _RING_BLACK], cells[:, _RING_WHITE]
    thr = 0.5 * (black.mean(1) + white.mean(1))[:, None]
    code_white = (cells[:, 2:-2, 2:-2].reshape(len(quads), -1) > thr).sum(1)
    mixed = (code_white > 0) & (code_white < (TAG_CELLS - 4) ** 2)
    return ((black < thr).mean(1) >= 0.75) & ((white > thr).mean(1) >= 0.75) & mixed


def detect(
    image: NDArray,
    *,
    codebook: Codebook | str = "master",
    threshold: float | None = None,
    min_side_px: float = 10.0,
    max_errors: int | None = None,
    refine: bool = True,
) -> list[Detection]:
    """Detect and decode the BEEtags in one frame.

    Parameters
    ----------
    image : ndarray
        (H, W) grey or (H, W, 3) BGR frame, uint8 or uint16.
    codebook : Codebook or str
        IDs in use, or the name of a standard list.
    threshold : float, optional
        Manual global binarisation threshold for the candidate search, as a fraction
        0..1 of full scale (the MATLAB BEEtag convention). Default: automatic adaptive
        thresholding. Bits are always read with each tag's own threshold.
    min_side_px : float
        Smallest tag side to look for, px; larger values let the search run downscaled.
    max_errors : int, optional
        Bit errors to correct, capped at ``codebook.max_correctable`` (the default).
    refine : bool
        Sub-pixel edge-fit corners (default); if False, contour-polygon corners.

    Returns
    -------
    list of Detection
        One per tag, sorted by ID.
    """
    codebook = _check_options(codebook, threshold, min_side_px, max_errors)
    grey = to_grey(image)
    return _detect_grey(grey, codebook, threshold, float(min_side_px), max_errors, refine)[0]


def _check_options(
    codebook: Codebook | str, threshold: float | None, min_side_px: float, max_errors: int | None
) -> Codebook:
    """Validate the options of :func:`detect`; the codebook object."""
    if isinstance(codebook, str):
        codebook = Codebook.named(codebook)
    if threshold is not None and not 0.0 < threshold < 1.0:
        raise ConfigError(f"threshold must lie strictly between 0 and 1, got {threshold}")
    if not min_side_px > 0:
        raise ConfigError(f"min_side_px must be positive, got {min_side_px}")
    if max_errors is not None and max_errors < 0:
        raise ConfigError(f"max_errors must be >= 0, got {max_errors}")
    return codebook


@dataclass(frozen=True)
class _Levels:
    """Frame-wide levels of one search, reused for windows of later frames.

    Attributes
    ----------
    sigma : float
        Pixel noise, grey levels (:func:`_noise_sigma`).
    c_offset : float
        Adaptive-threshold offset of the candidate search, grey levels.
    """

    sigma: float
    c_offset: float


def _detect_grey(
    grey: NDArray[np.uint8],
    codebook: Codebook,
    threshold: float | None,
    min_side_px: float,
    max_errors: int | None,
    refine: bool,
    levels: _Levels | None = None,
) -> tuple[list[Detection], _Levels]:
    """Detections in a grey frame; levels estimated here unless given."""
    quads, white, levels = _search(grey, threshold, min_side_px, levels)
    return _verify(grey, quads, white, codebook, min_side_px, max_errors, refine,
                   levels.sigma), levels


def _search(
    grey: NDArray[np.uint8], threshold: float | None, min_side_px: float, levels: _Levels | None
) -> tuple[NDArray[np.float64], NDArray[np.bool_], _Levels]:
    """Candidate quads (N, 4, 2) of a grey frame or window, whether each comes from a
    white square (N,), and the levels used."""
    scale = _search_scale(min_side_px)
    if min(grey.shape) < max(8, 2 * scale):
        return np.empty((0, 4, 2)), np.empty(0, dtype=bool), levels or _Levels(0.0, _MIN_C)
    sigma = _noise_sigma(grey) if levels is None else levels.sigma
    dark, bright, c_offset = _binarise(
        _search_image(grey, scale), threshold, None if levels is None else levels.c_offset, sigma
    )
    quads, white = _candidates(dark, bright, scale, min_side_px)
    if scale < _COARSE and min(grey.shape) >= 16 * _COARSE:
        # large tags again at the coarsest scale: at full resolution their rings are far
        # wider than the neighbourhood, and the bands along the rings' edges may break
        dark, bright, _ = _binarise(_search_image(grey, _COARSE), threshold, c_offset, sigma)
        coarse, coarse_white = _candidates(dark, bright, _COARSE, 12.0 * _COARSE)
        # a candidate of the same kind found at full resolution is the better one
        new = np.where(coarse_white, _far_from(coarse, quads[white]),
                       _far_from(coarse, quads[~white]))
        quads = np.concatenate([quads, coarse[new]])
        white = np.concatenate([white, coarse_white[new]])
    return quads, white, _Levels(sigma, c_offset)


def _verify(
    grey: NDArray[np.uint8],
    quads: NDArray[np.float64],
    white: NDArray[np.bool_],
    codebook: Codebook,
    min_side_px: float,
    max_errors: int | None,
    refine: bool,
    sigma: float,
    whole_fit: bool = True,
) -> list[Detection]:
    """Ring test, refinement and decoding of candidate quads (N, 4, 2) of ``grey``;
    ``white`` (N,) marks those found as a white square (see :func:`_candidates`);
    ``whole_fit``: fit the tags whose edges fail as a whole (:func:`_fitted`)."""
    if len(quads) == 0:
        return []
    plausible = _plausible(grey, quads)
    retry = ~plausible & ~white
    shrunk = np.empty((0, 4, 2))
    if retry.any():
        # a tag darker than its surroundings (shade): the white margin joins the dark
        # component and the outline is one cell too large on each side
        shrunk = _remap_cells(quads[retry], 0.0, TAG_CELLS + 2.0, 1.0, TAG_CELLS + 1.0)
        shrunk = shrunk[_plausible(grey, shrunk)]
    outlines = np.concatenate([quads[plausible & ~white], shrunk])
    squares = quads[plausible & white]
    # shrunk outlines and white squares start with a ring pass: an outer-edge search
    # would lock onto the margin's outer edge, or find no edge on a dark body
    ring_first = np.arange(len(outlines)) >= len(outlines) - len(shrunk)
    unrefined = np.empty((0, 4, 2))
    if refine and len(outlines):
        refined, ok = _refine(grey, outlines, ring_first)
        outlines, unrefined = refined[ok], outlines[~ok]
    # a tag with a white margin shows its outline, its white square and its margin's
    # outer edge (taken for a larger square): the squares count only where no outline is
    squares = squares[~_over(squares, outlines)]
    if refine and len(squares):
        refined, ok = _refine(grey, squares, np.ones(len(squares), dtype=bool))
        squares, unrefined = refined[ok], np.concatenate([unrefined, squares[~ok]])
    quads = np.concatenate([outlines, squares])
    if len(unrefined) and whole_fit:
        # edges smeared (block compression, strong blur): fit the whole tag instead
        quads = np.concatenate([quads, _fitted(grey, unrefined[~_over(unrefined, quads)])])
    quads = quads[_side_lengths(quads).min(1) >= min_side_px]
    if len(quads) == 0:
        return []
    return _decode(grey, quads, codebook, max_errors, sigma, whole_fit)


def _fitted(grey: NDArray[np.uint8], quads: NDArray[np.float64]) -> NDArray[np.float64]:
    """Corners of the quads (N, 4, 2) by the whole-tag model fit, one per tag, where the
    fit converges within a cell of its start (:func:`gaptrack.tags.tagfit.fit_tag`)."""
    out: list[NDArray[np.float64]] = []
    for quad in quads:
        if out and _over(quad[None], np.stack(out))[0]:
            continue
        fit = fit_tag(grey, quad)
        cell = _side_lengths(quad[None]).min() / TAG_CELLS
        if fit is not None and fit.converged and np.abs(fit.corners - quad).max() < cell:
            out.append(fit.corners)
    return np.stack(out) if out else np.empty((0, 4, 2))


def _over(quads: NDArray[np.float64], others: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Whether each quad (N, 4, 2) is centred within half a side of one of ``others``
    (M, 4, 2), whatever its size: on the same tag."""
    if len(others) == 0 or len(quads) == 0:
        return np.zeros(len(quads), dtype=bool)
    gap = np.linalg.norm(quads.mean(1)[:, None] - others.mean(1)[None], axis=2)
    return (gap < 0.5 * _side_lengths(others).mean(1)[None]).any(1)


def _far_from(quads: NDArray[np.float64], others: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Whether each quad (N, 4, 2) differs from every other (M, 4, 2): its centre lies
    more than a quarter side away, or its size differs by more than a quarter."""
    if len(others) == 0 or len(quads) == 0:
        return np.ones(len(quads), dtype=bool)
    side, other_side = _side_lengths(quads).mean(1), _side_lengths(others).mean(1)
    gap = np.linalg.norm(quads.mean(1)[:, None] - others.mean(1)[None], axis=2)
    same = (gap <= 0.25 * side[:, None]) & (np.abs(other_side[None] / side[:, None] - 1) <= 0.25)
    return ~same.any(1)


_UNSURE = 0.5
"""Cells whose mean lies within this many half-contrasts of the threshold are unsure."""
_MAX_UNSURE = 6


def _ambiguous(codebook: Codebook, bits: NDArray[np.bool_], margin: NDArray[np.float64],
               decoded) -> bool:
    """Whether the read is not safe: too many unsure cells, or flipping up to three of them
    gives an exact codeword of another ID or rotation (with the master list, whose codes
    ignore rotations, one misread bit can otherwise turn a tag into another valid one)."""
    unsure = np.flatnonzero(np.abs(margin.ravel()) < _UNSURE)
    if unsure.size == 0:
        return False
    if unsure.size > _MAX_UNSURE:
        return True
    weights = 1 << np.arange(24, -1, -1)
    code = int((bits.ravel().astype(np.int64) * weights).sum())
    for r in range(1, min(3, unsure.size) + 1):
        for combo in combinations(unsure.tolist(), r):
            flipped = code
            for cell in combo:
                flipped ^= int(weights[cell])
            hit = codebook.exact(flipped)
            if hit is not None and hit != (decoded.tag_id, decoded.rotation):
                return True
    return False


def _decode(
    grey: NDArray[np.uint8],
    quads: NDArray[np.float64],
    codebook: Codebook,
    max_errors: int | None,
    sigma: float,
    whole_fit: bool = True,
) -> list[Detection]:
    """Verify rings, read and decode bits of quads (N, 4, 2); de-duplicated detections.

    A quad whose ring is right but whose bits cannot be read safely is read once more
    from cell values with the blur taken out (:func:`_deblurred_margins`); one still
    unread is fitted as a whole tag (:func:`_fitted`) and read again, since compression
    can leave its edges a fraction of a cell off.
    """
    reads, unread = _read_quads(grey, quads, codebook, max_errors, sigma)
    if unread.size and reads:  # not another quad over a tag already read
        unread = unread[~_over(quads[unread], np.stack([det.corners for det in reads]))]
    fitted = (_fitted(grey, quads[unread]) if unread.size and whole_fit
              else np.empty((0, 4, 2)))
    if len(fitted):
        reads += _read_quads(grey, fitted, codebook, max_errors, sigma)[0]
    kept: list[Detection] = []
    for det in sorted(reads, key=lambda d: (d.quality, -d.hamming), reverse=True):
        side = _side_lengths(det.corners[None]).mean()
        if all(np.hypot(*(det.centre - o.centre)) > 0.5 * side for o in kept):
            kept.append(det)
    return sorted(kept, key=lambda d: d.tag_id)


def _read_quads(
    grey: NDArray[np.uint8],
    quads: NDArray[np.float64],
    codebook: Codebook,
    max_errors: int | None,
    sigma: float,
) -> tuple[list[Detection], NDArray[np.int64]]:
    """Safe reads of quads (N, 4, 2), plain or deblurred; and the indices of the quads
    with a valid ring that neither read."""
    cells = _cell_means(grey, quads)
    black = cells[:, _RING_BLACK].mean(1)
    white = cells[:, _RING_WHITE].mean(1)
    thr = 0.5 * (black + white)
    half = 0.5 * (white - black)
    with np.errstate(divide="ignore", invalid="ignore"):
        margin = (cells - thr[:, None, None]) / half[:, None, None]  # >0 white, <0 black
    ring_wrong = (margin[:, _RING_BLACK] >= 0).sum(1) + (margin[:, _RING_WHITE] <= 0).sum(1)
    valid = (white - black > max(10.0, 6.0 * sigma)) & (ring_wrong <= 1)
    idx = np.flatnonzero(valid)
    reads = _reads(codebook, quads[idx], margin[idx], ring_wrong[idx], max_errors)
    unread = idx[np.setdiff1d(np.arange(len(idx)), [j for j, _ in reads])]
    # blur mixes cells only when they are small: larger ones are sampled well inside
    blurred = unread[_side_lengths(quads[unread]).min(1) < _DEBLUR_BELOW_PX]
    if blurred.size and reads:  # not another quad over a tag already read
        blurred = blurred[~_over(quads[blurred], np.stack([det.corners for _, det in reads]))]
    if blurred.size:
        deblurred = _deblurred_margins(grey, quads[blurred])
        more = _reads(codebook, quads[blurred], deblurred, ring_wrong[blurred], max_errors)
        reads += [(int(blurred[j]), det) for j, det in more]
    return [det for _, det in reads], np.setdiff1d(unread, [j for j, _ in reads])


def _reads(
    codebook: Codebook,
    quads: NDArray[np.float64],
    margin: NDArray[np.float64],
    ring_wrong: NDArray[np.int64],
    max_errors: int | None,
) -> list[tuple[int, Detection]]:
    """Safe reads of quads (N, 4, 2) with cell margins (N, 9, 9): (index, detection)."""
    if len(quads) == 0:
        return []
    code_margin = margin[:, 2:-2, 2:-2]
    decoded = codebook.decode_many(code_margin > 0, max_errors)
    idx = np.flatnonzero([dec.valid for dec in decoded])
    if idx.size == 0:
        return []
    code_margin, margin = code_margin[idx], margin[idx]
    decoded = [decoded[j] for j in idx]
    rotation = np.array([dec.rotation for dec in decoded])
    hamming = np.array([dec.hamming for dec in decoded])
    # each cell's margin toward the expected code, in the read orientation
    expected = codebook.read_codes([dec.tag_id for dec in decoded], rotation)
    signed = np.where(expected, code_margin, -code_margin).min((1, 2))
    ring_worst = np.minimum(-margin[:, _RING_BLACK].max(1), margin[:, _RING_WHITE].min(1))
    quality = np.clip(0.5 + 0.5 * np.minimum(signed, ring_worst), 0, 1)
    # never flip a confidently read bit, nor any bit of a defective ring
    use = (hamming == 0) | ((signed >= -0.5) & (ring_wrong[idx] == 0))
    unsure = (np.abs(code_margin) < _UNSURE).any((1, 2))
    corners = quads[idx][np.arange(len(idx))[:, None], (_CORNERS[None] - rotation[:, None]) % 4]
    out = []
    for j in range(len(idx)):
        if not use[j] or (unsure[j] and _ambiguous(codebook, code_margin[j] > 0,
                                                   code_margin[j], decoded[j])):
            continue  # flipping uncertain bits would read as another tag or orientation
        out.append((int(idx[j]), Detection(decoded[j].tag_id, corners[j], decoded[j].hamming,
                                           float(quality[j]))))
    return out


# the deblurred read: an 11 x 11 grid of cells (the tag and one cell around it), 3 x 3
# samples each; ring cells are known black or white, the others (code, surround) free
_N_WIDE = TAG_CELLS + 2
_WIDE_GRID = _cell_grid(_SUB, first=-1.0, count=_N_WIDE)
_WIDE_BLACK = np.pad(_RING_BLACK, 1)
_WIDE_WHITE = np.pad(_RING_WHITE, 1)
_WIDE_FREE = ~(_WIDE_BLACK | _WIDE_WHITE)
_WIDE_UNKNOWNS = np.concatenate(
    [_WIDE_BLACK.ravel()[:, None], _WIDE_WHITE.ravel()[:, None],
     np.eye(_N_WIDE * _N_WIDE)[:, _WIDE_FREE.ravel()]], axis=1)
_BLUR_PX = (0.5, 0.75, 1.0, 1.25, 1.5, 1.75, 2.0)  # blur sigmas tried, px
_DEBLUR_BELOW_PX = 60.0  # tags read with the blur taken out: shortest side below this, px


def _blur_matrix(sigma_cells: float) -> NDArray[np.float64]:
    """(11, 11) share of cell j in the mean of cell i's samples under a Gaussian blur of
    ``sigma_cells`` along one axis of the cell grid."""
    from scipy.special import ndtr

    centres = np.arange(_N_WIDE)[:, None] + 0.5 + np.array(_SUB)[None, :]  # (11, 3)
    edges = np.arange(_N_WIDE + 1)
    cdf = ndtr((edges[None, None, :] - centres[:, :, None]) / sigma_cells)
    return np.diff(cdf, axis=-1).mean(1)


def _deblurred_margins(grey: NDArray[np.uint8], quads: NDArray[np.float64]
                       ) -> NDArray[np.float64]:
    """Cell margins (N, 9, 9) of quads (N, 4, 2) with the blur taken out.

    Blur mixes each small cell with its neighbours, so a lone code cell reads paler than
    the wide black ring and the ring's threshold misreads it. The 11 x 11 cell means are
    modelled as a separable Gaussian blur (sigma from ``_BLUR_PX``, scaled to each axis's
    cell size) of piecewise-constant cells: black and white ring levels plus a free value
    per other cell, solved by least squares; the sigma that fits best is kept. Margins are
    then taken as in :func:`_decode`, from the solved values.
    """
    obs = _cell_means(grey, quads, _WIDE_GRID, _N_WIDE).reshape(len(quads), -1)
    sides = _side_lengths(quads)
    cell_u = 0.5 * (sides[:, 0] + sides[:, 2]) / TAG_CELLS
    cell_v = 0.5 * (sides[:, 1] + sides[:, 3]) / TAG_CELLS
    out = np.empty((len(quads), TAG_CELLS, TAG_CELLS))
    for n in range(len(quads)):
        best = (np.inf, np.empty(0))
        for blur in _BLUR_PX:
            design = np.kron(_blur_matrix(blur / cell_v[n]), _blur_matrix(blur / cell_u[n]))
            theta, misfit, *_ = np.linalg.lstsq(design @ _WIDE_UNKNOWNS, obs[n], rcond=None)
            if misfit.size and misfit[0] < best[0]:
                best = (float(misfit[0]), theta)
        theta = best[1]
        cells = np.empty(_N_WIDE * _N_WIDE)
        cells[_WIDE_BLACK.ravel()], cells[_WIDE_WHITE.ravel()] = theta[0], theta[1]
        cells[_WIDE_FREE.ravel()] = theta[2:]
        margin = (cells - 0.5 * (theta[0] + theta[1])) / (0.5 * (theta[1] - theta[0]))
        out[n] = margin.reshape(_N_WIDE, _N_WIDE)[1:-1, 1:-1]
    return out
