"""Whole-tag model fit: corners from every pixel of a tag, with its blur.

The edge refinement of :mod:`gaptrack.tags.detect` locates each side from intensity
profiles across the rings' edges. Under strong blur or block compression (H.264 at a
low bitrate) those edges smear and ring, and the profiles' centroids settle a few
tenths of a pixel off, or not at all. Here the tag is fitted as a whole instead: the
image over the tag and one cell around it is modelled as a Gaussian blur of a
piecewise-constant 11 x 11 grid of cells seen through the tag's homography,

    I(x) = sum_ij c_ij * Fv_i(v(x)) * Fu_j(u(x)),

where ``(u, v)`` are the cell coordinates of pixel ``x`` (``[0, 9]`` over the tag),
``F_k`` is the share of cell ``k`` along one axis of a Gaussian of ``sigma / cell size``
cells (the outermost cells extend to infinity), and ``c_ij`` are the cell levels: one
black level for the black ring, one white level for the white ring, and a free level
for every code and surround cell. The levels enter linearly; the eight corner
coordinates and the blur sigma (px) are found by Levenberg-Marquardt on the joint
problem, the levels re-solved by least squares at every trial step.

The fit is the maximum-likelihood corner estimate under Gaussian noise when the model
holds, and it uses the code cells' edges too, so it needs no edge to have a clean
neighbourhood. It costs milliseconds per tag, against microseconds for the edge
refinement, so the detector uses it only where the edges fail.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.special import ndtr
from threadpoolctl import threadpool_limits

from gaptrack.tags.codebook import TAG_CELLS

__all__ = ["TagFit", "fit_tag"]

_AROUND = 1  # cells modelled around the tag (the outermost extend to infinity)
_N = TAG_CELLS + 2 * _AROUND  # cells along each axis, from -_AROUND
_INNER_EDGES = np.arange(1, _N, dtype=np.float64) - _AROUND  # cell boundaries
_SQUARE = np.array([[0, 0], [TAG_CELLS, 0], [TAG_CELLS, TAG_CELLS], [0, TAG_CELLS]],
                   np.float32)
_BLACK = np.pad(np.pad(np.zeros((TAG_CELLS - 2, TAG_CELLS - 2), bool), 1, constant_values=True),
                _AROUND)
_WHITE = np.pad(np.pad(np.zeros((TAG_CELLS - 4, TAG_CELLS - 4), bool), 1, constant_values=True),
                _AROUND + 1)
_FREE = ~(_BLACK | _WHITE)
# every cell's level from the unknowns: black, white, then one per free cell
_LEVELS = np.concatenate([_BLACK.ravel()[:, None], _WHITE.ravel()[:, None],
                          np.eye(_N * _N)[:, _FREE.ravel()]], axis=1)
_N_LEVELS = _LEVELS.shape[1]
_REACH = 0.6  # pixels used: within this many cells outside the tag, cells
_MAX_PIXELS = 4000  # a larger tag is sampled on a coarser pixel lattice
_STEP = 0.02  # finite-difference step of the corners, px
_SIGMA_PX = (0.3, 3.0)  # blur sigmas the fit may take, px
_CONVERGED = 0.002  # largest corner step at which the fit stops, px


@dataclass(frozen=True)
class TagFit:
    """The fitted tag.

    Attributes
    ----------
    corners : ndarray
        (4, 2) outer corners, px, in the order of the starting quad.
    blur_px : float
        Gaussian blur sigma, px.
    black, white : float
        Fitted levels of the black and the white ring, grey levels.
    residual : float
        RMS of the model's residuals over the pixels used, grey levels.
    converged : bool
        Whether the last step moved no corner by more than 0.002 px.
    """

    corners: NDArray[np.float64]
    blur_px: float
    black: float
    white: float
    residual: float
    converged: bool


def _cells(quad: NDArray[np.float64], x: NDArray[np.float64], y: NDArray[np.float64]
           ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Cell coordinates (u, v) of pixels (x, y) for the tag with outer corners ``quad``."""
    inv = cv2.getPerspectiveTransform(quad.astype(np.float32), _SQUARE).astype(np.float64)
    den = inv[2, 0] * x + inv[2, 1] * y + inv[2, 2]
    return ((inv[0, 0] * x + inv[0, 1] * y + inv[0, 2]) / den,
            (inv[1, 0] * x + inv[1, 1] * y + inv[1, 2]) / den)


def _shares(coord: NDArray[np.float64], sigma_cells: float
            ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """(P, _N) share of each cell along one axis at ``coord`` under the blur, and its
    derivatives with respect to ``coord`` and to ``sigma_cells``."""
    z = (_INNER_EDGES[None, :] - coord[:, None]) / sigma_cells  # (P, _N - 1)
    below = ndtr(z)  # the share of the blur kernel below each cell edge
    density = np.exp(-0.5 * z * z) / (np.sqrt(2.0 * np.pi) * sigma_cells)

    def per_cell(edge_values: NDArray[np.float64], last: float) -> NDArray[np.float64]:
        return np.concatenate([edge_values[:, :1], np.diff(edge_values, axis=1),
                               last - edge_values[:, -1:]], axis=1)

    return per_cell(below, 1.0), per_cell(-density, 0.0), per_cell(-density * z, 0.0)


def _cell_sizes(quad: NDArray[np.float64]) -> tuple[float, float]:
    """Mean cell size along u and along v, px."""
    side = np.hypot(*(np.roll(quad, -1, axis=0) - quad).T)  # side k joins corners k, k+1
    return 0.5 * (side[0] + side[2]) / TAG_CELLS, 0.5 * (side[1] + side[3]) / TAG_CELLS


def _design(quad: NDArray[np.float64], blur_px: float, x: NDArray[np.float64],
            y: NDArray[np.float64]) -> NDArray[np.float64]:
    """(P, unknown levels) model matrix: the image is ``design @ levels``."""
    u, v = _cells(quad, x, y)
    cell_u, cell_v = _cell_sizes(quad)
    along_u, along_v = _shares(u, blur_px / cell_u)[0], _shares(v, blur_px / cell_v)[0]
    return (along_v[:, :, None] * along_u[:, None, :]).reshape(len(x), -1) @ _LEVELS


def _jacobian(quad: NDArray[np.float64], blur_px: float, cell_levels: NDArray[np.float64],
              x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
    """(P, 9) derivatives of the model image with respect to the eight corner
    coordinates and the blur, at fixed (11, 11) cell levels. The corners move the
    pixels' cell coordinates (by finite differences, which are cheap there); the image's
    change with those coordinates and with the blur is analytic."""
    u, v = _cells(quad, x, y)
    cell_u, cell_v = _cell_sizes(quad)
    along_u, du_share, su_share = _shares(u, blur_px / cell_u)
    along_v, dv_share, sv_share = _shares(v, blur_px / cell_v)
    rows_v = along_v @ cell_levels
    d_model_du = (rows_v * du_share).sum(1)
    d_model_dv = ((dv_share @ cell_levels) * along_u).sum(1)
    jac = np.empty((len(x), 9))
    for k in range(8):
        nudged = quad.copy()
        nudged.flat[k] += _STEP
        u_k, v_k = _cells(nudged, x, y)
        jac[:, k] = (d_model_du * (u_k - u) + d_model_dv * (v_k - v)) / _STEP
    jac[:, 8] = ((rows_v * su_share).sum(1) / cell_u
                 + ((sv_share @ cell_levels) * along_u).sum(1) / cell_v)
    return jac


def _pixels(grey: NDArray, quad: NDArray[np.float64]
            ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Pixel centres (x, y) within ``_REACH`` cells of the tag and their values."""
    height, width = grey.shape
    lo = np.maximum(np.floor(quad.min(0)) - 0.2 * np.ptp(quad, axis=0), 0).astype(int)
    hi = np.minimum(np.ceil(quad.max(0)) + 0.2 * np.ptp(quad, axis=0),
                    [width - 1, height - 1]).astype(int)
    area = cv2.contourArea(quad.astype(np.float32)) * ((TAG_CELLS + 2 * _REACH) / TAG_CELLS) ** 2
    stride = max(1, int(np.ceil(np.sqrt(area / _MAX_PIXELS))))
    ys, xs = np.mgrid[lo[1]:hi[1] + 1:stride, lo[0]:hi[0] + 1:stride]
    x, y = xs.ravel().astype(np.float64), ys.ravel().astype(np.float64)
    u, v = _cells(quad, x, y)
    keep = ((u > -_REACH) & (u < TAG_CELLS + _REACH) & (v > -_REACH)
            & (v < TAG_CELLS + _REACH))
    return x[keep], y[keep], grey[ys.ravel()[keep], xs.ravel()[keep]].astype(np.float64)


def fit_tag(grey: NDArray, quad: NDArray[np.float64], *, blur_px: float = 1.0,
            max_iter: int = 10) -> TagFit | None:
    """Fit the tag whose outer corners are near ``quad`` (4, 2) in the grey image.

    Parameters
    ----------
    grey : ndarray
        (H, W) grey image, uint8 or float.
    quad : ndarray
        (4, 2) starting outer corners, px, clockwise in the image; within about a cell
        of the truth.
    blur_px : float
        Starting blur sigma, px.
    max_iter : int
        Most Levenberg-Marquardt steps.

    Returns
    -------
    TagFit or None
        None when too few pixels lie on the tag (at the image border), or when the
        model's white ring is not brighter than its black ring.
    """
    corners = np.asarray(quad, dtype=np.float64).copy()
    x, y, values = _pixels(grey, corners)
    if len(values) < 4 * _N_LEVELS:
        return None

    # the products here are small: numpy's BLAS threads only slow them down, by seconds
    # on a loaded machine
    with threadpool_limits(1, user_api="blas"):
        return _fit(corners, blur_px, max_iter, x, y, values)


def _fit(corners: NDArray[np.float64], blur_px: float, max_iter: int, x: NDArray[np.float64],
         y: NDArray[np.float64], values: NDArray[np.float64]) -> TagFit | None:
    """Levenberg-Marquardt of :func:`fit_tag` from ``corners`` on the pixels (x, y)."""

    def solve(c: NDArray[np.float64], blur: float
              ) -> tuple[float, NDArray[np.float64], NDArray[np.float64]]:
        design = _design(c, blur, x, y)
        gram = design.T @ design + 1e-9 * np.eye(_N_LEVELS)
        levels = np.linalg.solve(gram, design.T @ values)
        resid = values - design @ levels
        return float(resid @ resid), design, levels

    cost, design, levels = solve(corners, blur_px)
    damping, moved = 1e-3, np.inf
    for _ in range(max_iter):
        base = design @ levels
        jac = _jacobian(corners, blur_px, (_LEVELS @ levels).reshape(_N, _N), x, y)
        full = np.concatenate([design, jac], axis=1)
        normal = full.T @ full
        gradient = full.T @ (values - base)
        for _ in range(6):
            step = np.linalg.solve(normal + damping * np.diag(np.diag(normal) + 1e-9), gradient)
            trial = corners + step[_N_LEVELS:_N_LEVELS + 8].reshape(4, 2)
            trial_blur = float(np.clip(blur_px + step[-1], *_SIGMA_PX))
            trial_cost, trial_design, trial_levels = solve(trial, trial_blur)
            if trial_cost < cost:
                moved = float(np.abs(trial - corners).max())
                corners, blur_px = trial, trial_blur
                cost, design, levels = trial_cost, trial_design, trial_levels
                damping = max(damping / 3.0, 1e-7)
                break
            damping *= 5.0
        else:
            moved = 0.0  # no step lowers the cost: a minimum
        if moved < _CONVERGED:
            break
    if not levels[1] > levels[0]:
        return None
    return TagFit(corners, blur_px, float(levels[0]), float(levels[1]),
                  float(np.sqrt(cost / len(values))), moved < _CONVERGED)
