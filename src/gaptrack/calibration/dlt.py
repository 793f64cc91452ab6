"""Direct linear transformation (DLT) calibration from digitised points.

The 11-coefficient DLT of DLTdv/easyWand (Hedrick 2008) maps a world point ``(x, y, z)``
to pixels by

    u = (L1 x + L2 y + L3 z + L4) / (L9 x + L10 y + L11 z + 1)
    v = (L5 x + L6 y + L7 z + L8) / (L9 x + L10 y + L11 z + 1)

i.e. the 3x4 projection matrix ``[[L1..L4], [L5..L8], [L9, L10, L11, 1]]``. Coefficients
are only meaningful together with the pixel convention of the points they were fitted
to: gaptrack's (docs/conventions.md) here; :mod:`gaptrack.calibration.formats` converts
those of DLTdv, easyWand and Argus files.

Mirrored (left-handed) object frames: the coefficients of DLTdv, easyWand and Argus may
map a left-handed object frame (e.g. a wand frame) to the image; such a camera has no
``K [R | t]`` with a proper rotation. :data:`MIRROR` (``y`` negated) takes such a frame to
gaptrack's right-handed working frame, :func:`reflect_coefs` re-expresses coefficients
for it, and :func:`is_mirrored` tells the two apart from points seen in front of the camera.

RMSE follows DLTdv/easyWand (``dlt_computeCoefficients.m``, ``mdlt_computeCoefficients.m``):
the root mean square over both coordinates of every used point,
``sqrt(sum(du**2 + dv**2) / (2 N))``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from gaptrack.errors import GeometryError
from gaptrack.geometry.camera import Camera

MIN_POINTS = 6
"""Fewest finite point pairs a DLT fit accepts (11 unknowns, 2 equations per point)."""

PLANARITY_TOL = 1e-3
"""Object points whose smallest/largest centred singular value ratio is below this are
coplanar (or collinear) for the DLT."""

MAX_CONDITION = 1e12
"""Condition numbers of the normalised system above this mean a degenerate configuration."""
_REJECTION_ROUNDS = 5

MIRROR = np.diag([1.0, -1.0, 1.0])
"""The reflection between a mirrored (left-handed) object frame and gaptrack's right-handed
working frame: ``y`` negated, ``x`` and ``z`` (usually up) kept. Its own inverse."""


def _as_array(points: ArrayLike, dim: int, what: str) -> NDArray[np.float64]:
    arr = np.asarray(points, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise GeometryError(f"{what} must have shape (N, {dim}), got {arr.shape}")
    return arr


def rmse_px(residuals: ArrayLike) -> float:
    """DLTdv/easyWand RMSE of residuals (N, 2): ``sqrt(sum of squares / (2 N))``, NaN rows
    ignored."""
    res = np.asarray(residuals, dtype=float)
    res = res[np.isfinite(res).all(axis=1)]
    if res.size == 0:
        return float("nan")
    return float(np.sqrt(np.mean(res**2)))


def dlt_matrix(coefs: ArrayLike) -> NDArray[np.float64]:
    """The 3x4 projection matrix of 11 DLT coefficients."""
    c = np.asarray(coefs, dtype=float)
    if c.shape != (11,):
        raise GeometryError(f"DLT coefficients must have shape (11,), got {c.shape}")
    return np.append(c, 1.0).reshape(3, 4)


def dlt_project(coefs: ArrayLike, points: ArrayLike) -> NDArray[np.float64]:
    """Project world points (..., 3) with 11 DLT coefficients to pixels (..., 2)."""
    P = dlt_matrix(coefs)
    pts = np.asarray(points, dtype=float)
    if pts.shape[-1] != 3:
        raise GeometryError(f"points must have shape (..., 3), got {pts.shape}")
    h = pts @ P[:, :3].T + P[:, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        return h[..., :2] / h[..., 2:]


def reflect_coefs(coefs: ArrayLike) -> NDArray[np.float64]:
    """The coefficients (11,) or (11, C) of the same cameras for the object frame reflected
    by :data:`MIRROR`: ``L2``, ``L6`` and ``L10`` (those of ``y``) negated. Its own inverse."""
    c = np.array(coefs, dtype=float)
    if c.shape[:1] != (11,) or c.ndim > 2:
        raise GeometryError(f"DLT coefficients must have shape (11,) or (11, C), got {c.shape}")
    c[[1, 5, 9]] *= -1.0
    return c


def is_mirrored(coefs: ArrayLike, points: ArrayLike) -> bool:
    """Whether 11 DLT coefficients (gaptrack pixels) see a mirrored object frame.

    With ``P = lambda K [R | t]`` the sign of ``det(P[:, :3])`` is that of
    ``lambda det(R)``, and the homogeneous ``w = P[2] @ (X, 1)`` of a point in front of
    the camera has the sign of ``lambda``: the frame is mirrored (``det(R) = -1``, no
    proper rotation) when the two signs differ. A lower-left pixel origin mirrors the
    image and flips the answer the same way, so the pixels must be gaptrack's.

    Parameters
    ----------
    coefs : (11,) array
    points : (M, 3) array
        Object points that lie in front of the camera (the median sign decides).
    """
    P = dlt_matrix(coefs)
    w = np.c_[_as_array(points, 3, "points"), np.ones(len(points))] @ P[2]
    return bool(np.sign(np.linalg.det(P[:, :3])) * np.median(np.sign(w)) < 0)


def _point_pairs(object_points: ArrayLike, image_points: ArrayLike
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Checked (N, 3) and (N, 2) arrays and the mask of rows finite in both."""
    xyz = _as_array(object_points, 3, "object_points")
    uv = _as_array(image_points, 2, "image_points")
    if len(xyz) != len(uv):
        raise GeometryError(f"object_points has {len(xyz)} rows but image_points has "
                            f"{len(uv)}")
    return xyz, uv, np.isfinite(xyz).all(axis=1) & np.isfinite(uv).all(axis=1)


def _normaliser(points: NDArray[np.float64]) -> NDArray[np.float64]:
    """Hartley similarity (D+1, D+1): centroid to the origin, mean distance sqrt(D)."""
    dim = points.shape[1]
    centroid = points.mean(axis=0)
    mean_dist = np.linalg.norm(points - centroid, axis=1).mean()
    if mean_dist == 0:
        raise GeometryError("all points coincide")
    s = np.sqrt(dim) / mean_dist
    T = np.eye(dim + 1)
    T[:dim, :dim] *= s
    T[:dim, dim] = -s * centroid
    return T


def _check_spread(xyz: NDArray[np.float64]) -> None:
    sv = np.linalg.svd(xyz - xyz.mean(axis=0), compute_uv=False)
    if sv[0] == 0 or sv[1] / sv[0] < PLANARITY_TOL:
        raise GeometryError("object points are collinear (or coincide); the DLT needs "
                            "points spread in 3-D")
    if sv[2] / sv[0] < PLANARITY_TOL:
        raise GeometryError(f"object points are coplanar (thickness/extent {sv[2] / sv[0]:.1e}"
                            f" < {PLANARITY_TOL:g}); the 11-coefficient DLT needs points "
                            "off one plane")


@dataclass(frozen=True, eq=False)
class DltFit:
    """An 11-coefficient DLT fitted to point pairs.

    Attributes
    ----------
    coefs : ndarray, shape (11,)
        ``L1 .. L11`` in the pixel convention of the fitted image points.
    object_points : ndarray, shape (N, 3)
        The input object points, all rows (NaN rows included).
    image_points : ndarray, shape (N, 2)
        The input image points, all rows.
    used : ndarray of bool, shape (N,)
        Rows with finite object and image points (the ones fitted).
    residuals_px : ndarray, shape (N, 2)
        Reprojected minus observed pixels; NaN for unused rows.
    rmse_px : float
        DLTdv/easyWand RMSE over the used rows, see :func:`rmse_px`.
    condition_number : float
        Ratio of the largest to the 11th singular value of the Hartley-normalised
        design matrix (2N, 12); large values mean a poorly determined calibration.
    """

    coefs: NDArray[np.float64]
    object_points: NDArray[np.float64]
    image_points: NDArray[np.float64]
    used: NDArray[np.bool_]
    residuals_px: NDArray[np.float64]
    rmse_px: float
    condition_number: float

    @property
    def n_points(self) -> int:
        """Number of point pairs fitted."""
        return int(self.used.sum())

    @property
    def n_dropped(self) -> int:
        """Number of rows dropped for NaN (or infinite) values."""
        return int(self.used.size - self.used.sum())

    def project(self, points: ArrayLike) -> NDArray[np.float64]:
        """Project world points (..., 3) to pixels (..., 2)."""
        return dlt_project(self.coefs, points)

    def camera(self, *, name: str, width: int, height: int) -> Camera:
        """The pinhole camera of the fit (no distortion), see :func:`camera_from_dlt`."""
        return camera_from_dlt(self.coefs, name=name, width=width, height=height,
                               points=self.object_points[self.used])


def fit_dlt(object_points: ArrayLike, image_points: ArrayLike) -> DltFit:
    """Fit the 11 DLT coefficients by Hartley-normalised linear least squares.

    Rows with a NaN (or infinite) value in either array are dropped.

    Parameters
    ----------
    object_points : (N, 3) array
        World coordinates; the finite ones must not be coplanar.
    image_points : (N, 2) array
        Pixel coordinates, same rows.

    Returns
    -------
    DltFit

    Raises
    ------
    GeometryError
        Mismatched shapes, fewer than 6 finite pairs, coplanar or collinear object
        points, or a degenerate (rank-deficient) system.
    """
    xyz_all, uv_all, used = _point_pairs(object_points, image_points)
    n = int(used.sum())
    if n < MIN_POINTS:
        raise GeometryError(f"a DLT needs at least {MIN_POINTS} finite point pairs, got {n} "
                            f"({len(used) - n} of {len(used)} rows dropped for NaN)")
    xyz, uv = xyz_all[used], uv_all[used]
    _check_spread(xyz)
    T3, T2 = _normaliser(xyz), _normaliser(uv)
    X = np.c_[xyz, np.ones(n)] @ T3.T
    x = (np.c_[uv, np.ones(n)] @ T2.T)[:, :2]
    A = np.zeros((2 * n, 12))
    A[0::2, 0:4] = X
    A[0::2, 8:12] = -x[:, :1] * X
    A[1::2, 4:8] = X
    A[1::2, 8:12] = -x[:, 1:] * X
    _, sv, vt = np.linalg.svd(A, full_matrices=False)
    cond = float(sv[0] / sv[10]) if sv[10] > 0 else float("inf")
    if cond > MAX_CONDITION:
        raise GeometryError(f"degenerate DLT system (condition number {cond:.1e})")
    P = np.linalg.solve(T2, vt[-1].reshape(3, 4)) @ T3
    if abs(P[2, 3]) < 1e-12 * np.abs(P).max():
        raise GeometryError("the world origin lies in the camera's focal plane; the "
                            "11-coefficient DLT form (L12 = 1) cannot represent this camera",
                            hint="translate the object points")
    coefs = (P / P[2, 3]).ravel()[:11]
    residuals = np.full_like(uv_all, np.nan)
    residuals[used] = dlt_project(coefs, xyz) - uv
    return DltFit(coefs, xyz_all, uv_all, used, residuals, rmse_px(residuals), cond)


def decompose_dlt(
    coefs: ArrayLike, points: ArrayLike | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Split DLT coefficients into ``K`` (3, 3), ``R`` (3, 3) and ``t`` (3,).

    ``K`` is upper triangular with a positive diagonal and ``K[2, 2] = 1``, ``R`` a proper
    rotation, and ``P ~ K [R | t]`` (RQ decomposition), so the camera is
    ``X_cam = R X + t`` in gaptrack's convention when the coefficients are.

    Parameters
    ----------
    coefs : (11,) array
    points : (M, 3) array, optional
        World points seen by the camera; if given, they must lie in front of it, else
        the image frame is mirrored (e.g. a lower-left origin).

    Raises
    ------
    GeometryError
        A singular left 3x3 block (camera at infinity) or points behind a mirrored camera.
    """
    P = dlt_matrix(coefs)
    M = P[:, :3]
    det = np.linalg.det(M)
    if not np.isfinite(det) or abs(det) <= 1e-12 * np.linalg.norm(M) ** 3:
        raise GeometryError("the DLT's left 3x3 block is singular (no finite camera centre)")
    if det < 0:
        P = -P
    K, R = scipy.linalg.rq(P[:, :3])
    signs = np.sign(np.diag(K))
    K, R = K * signs, signs[:, None] * R
    t = scipy.linalg.solve_triangular(K, P[:, 3])
    K = K / K[2, 2]
    if points is not None:
        depth = _as_array(points, 3, "points") @ R[2] + t[2]
        if np.median(depth) < 0:
            raise GeometryError(
                "the points lie behind the camera: the image frame of these coefficients is "
                "mirrored relative to the world frame",
                hint="DLTdv/easyWand/Argus coefficients have a lower-left origin; convert "
                "them with gaptrack.calibration.formats.coefs_to_gaptrack (a left-handed "
                "object frame: reflect it with gaptrack.calibration.dlt.reflect_coefs)")
    return K, R, t


def camera_from_dlt(coefs: ArrayLike, *, name: str, width: int, height: int,
                    points: ArrayLike | None = None) -> Camera:
    """The distortion-free :class:`~gaptrack.geometry.Camera` of 11 DLT coefficients in
    gaptrack's pixel convention (see :func:`decompose_dlt`)."""
    K, R, t = decompose_dlt(coefs, points)
    return Camera(name, K, np.zeros(5), R, t, width, height)


def dlt_from_camera(camera: Camera) -> NDArray[np.float64]:
    """The 11 DLT coefficients of a camera's ``K [R | t]``, shape (11,).

    Distortion is not representable and is ignored (undistort image points first).
    """
    P = camera.projection_matrix
    if abs(P[2, 3]) < 1e-12 * np.abs(P).max():
        raise GeometryError(f"camera {camera.name!r}: the world origin lies in its focal "
                            "plane; the DLT form (L12 = 1) cannot represent it")
    return (P / P[2, 3]).ravel()[:11]


def triangulate_dlt(coefs: Sequence[ArrayLike], uv: Sequence[ArrayLike]) -> NDArray[np.float64]:
    """Least-squares 3-D points from several cameras, DLTdv's formula (``dlt_reconstruct``).

    Each camera seeing a point adds the two linear equations
    ``(u L9 - L1) x + (u L10 - L2) y + (u L11 - L3) z = L4 - u`` and the same with
    ``v`` and ``L5 .. L8``; the system is solved by linear least squares.

    Parameters
    ----------
    coefs : sequence of C arrays (11,)
        DLT coefficients per camera.
    uv : sequence of C arrays (N, 2)
        Pixels per camera, same convention as the coefficients; NaN where unseen.

    Returns
    -------
    xyz : (N, 3) array
        NaN where fewer than 2 cameras see the point.
    """
    if len(coefs) != len(uv) or len(coefs) < 2:
        raise GeometryError(f"need one (N, 2) array per camera and >= 2 cameras, got "
                            f"{len(coefs)} coefficient sets and {len(uv)} point arrays")
    Ps = [dlt_matrix(c) for c in coefs]
    uvs = [_as_array(p, 2, "uv") for p in uv]
    n = len(uvs[0])
    if any(len(p) != n for p in uvs):
        raise GeometryError("every camera's uv array must have the same number of rows")
    A = np.zeros((n, 2 * len(Ps), 3))
    b = np.zeros((n, 2 * len(Ps)))
    seen = np.zeros(n, dtype=int)
    for k, (P, p) in enumerate(zip(Ps, uvs, strict=True)):
        ok = np.isfinite(p).all(axis=1)
        seen += ok
        for j in range(2):
            row = 2 * k + j
            A[ok, row] = p[ok, j : j + 1] * P[2, :3] - P[j, :3]
            b[ok, row] = P[j, 3] - p[ok, j]
    xyz = np.full((n, 3), np.nan)
    good = seen >= 2
    if good.any():
        xyz[good] = np.einsum("nij,nj->ni", np.linalg.pinv(A[good]), b[good])
    return xyz


@dataclass(frozen=True, eq=False)
class Refinement:
    """A camera refined by nonlinear least squares on reprojection error.

    Attributes
    ----------
    camera : Camera
    residuals_px : ndarray, shape (N, 2)
        Projected minus observed pixels for every input row (NaN rows stay NaN).
    rmse_px : float
        DLTdv-style RMSE (:func:`rmse_px`) over the rows of the final fit.
    n_points : int
        Rows in the final fit (finite rows, minus outliers when ``robust``).
    outliers : ndarray of int
        Row indices flagged as misclicks (see :func:`refine`).
    condition_number : float
        Of the initial linear DLT (:attr:`DltFit.condition_number`).
    """

    camera: Camera
    residuals_px: NDArray[np.float64]
    rmse_px: float
    n_points: int
    outliers: NDArray[np.int64]
    condition_number: float


DISTORTION_TERMS = ("k1", "k2", "p1", "p2", "k3")


def _camera_from_params(x: NDArray[np.float64], skew: bool, dist: NDArray[np.float64],
                        free: NDArray[np.bool_], name: str, width: int, height: int) -> Camera:
    fx, fy, cx, cy = x[:4]
    i = 4
    s = 0.0
    if skew:
        s, i = x[4], 5
    R = Rotation.from_rotvec(x[i : i + 3]).as_matrix()
    t = x[i + 3 : i + 6]
    d = dist.copy()
    d[free] = x[i + 6 :]
    K = np.array([[fx, s, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return Camera(name, K, d, R, t, width, height)


def _flag(std: NDArray[np.float64], min_px: float, n_sigma: float) -> NDArray[np.bool_]:
    """Rows of standardised residuals (N, 2), NaN where unused, that are misclicks."""
    sigma = 1.4826 * np.nanmedian(np.abs(std))
    with np.errstate(invalid="ignore"):
        return np.linalg.norm(std, axis=1) > max(min_px, n_sigma * sigma)


def refine(
    fit: DltFit,
    object_points: ArrayLike,
    image_points: ArrayLike,
    *,
    width: int,
    height: int,
    estimate_distortion: bool,
    robust: bool,
    dist: ArrayLike = (0.0, 0.0, 0.0, 0.0, 0.0),
    skew: bool = False,
    loss: Literal["soft_l1", "huber"] = "soft_l1",
    loss_scale_px: float = 1.0,
    outlier_min_px: float = 1.0,
    outlier_sigmas: float = 5.0,
    distortion_terms: Sequence[str] = DISTORTION_TERMS,
    name: str = "camera",
) -> Refinement:
    """Refine a DLT into a :class:`Camera` (OpenCV model) by minimising reprojection error.

    Starts from the decomposition of ``fit`` and optimises fx, fy, cx, cy (and skew),
    the rotation vector, t and, if ``estimate_distortion``, (k1, k2, p1, p2, k3) with
    :func:`scipy.optimize.least_squares`, projecting through :meth:`Camera.project`.

    Misclicks are flagged by one rule: a row whose standardised residual is longer than
    ``max(outlier_min_px, outlier_sigmas * sigma)``, ``sigma = 1.4826 * MAD`` of all
    standardised coordinates. Rows in the fit are standardised by the hat matrix,
    ``(I - H_ii)^(-1/2) r_i``, which is the leave-one-out residual measured against its
    own spread, so an outlier cannot hide by pulling the fit; rows left out of the fit
    keep their raw prediction residual.

    Without ``robust`` every finite row stays in the fit and the flags are advisory.
    With ``robust`` the first fit uses ``loss`` (scale ``loss_scale_px``) and flags on its
    raw residuals; then plain least squares on the unflagged rows and re-flagging
    alternate until the flags settle (at most 5 rounds); flagged rows are left out.

    Parameters
    ----------
    fit : DltFit
        Linear DLT of the same points (gaptrack pixel convention).
    object_points : (N, 3) array
    image_points : (N, 2) array
        Observed (distorted) pixels; rows with NaN are ignored.
    width, height : int
        Image size of the returned camera.
    estimate_distortion : bool
        Fit (k1, k2, p1, p2, k3); otherwise keep ``dist`` fixed.
    robust : bool
    dist : (5,) array
        Distortion to keep (or start from) when fixed.
    skew : bool
        Also fit the skew ``K[0, 1]``.
    distortion_terms : sequence of str
        Which of ``k1, k2, p1, p2, k3`` to estimate with ``estimate_distortion`` (the
        others stay at ``dist``). Leave ``k3`` out when the points do not reach the image
        corners: it is then poorly constrained and extrapolates wildly.

    Returns
    -------
    Refinement

    Raises
    ------
    GeometryError
        Fewer finite rows than 6 or than the parameters need.
    """
    xyz_all, uv_all, finite = _point_pairs(object_points, image_points)
    unknown = set(distortion_terms) - set(DISTORTION_TERMS)
    if unknown:
        raise GeometryError(f"unknown distortion term(s) {', '.join(sorted(unknown))}; "
                            f"choose from {', '.join(DISTORTION_TERMS)}")
    free = np.array([estimate_distortion and k in distortion_terms for k in DISTORTION_TERMS])
    n_params = 4 + int(skew) + 6 + int(free.sum())
    n = int(finite.sum())
    if n < MIN_POINTS or 2 * n <= n_params:
        raise GeometryError(f"refining {n_params} camera parameters needs more than "
                            f"{max(MIN_POINTS - 1, n_params // 2)} finite point pairs, got {n}")
    start = fit.camera(name=name, width=width, height=height)
    dist0 = np.asarray(dist, dtype=float)
    if dist0.shape != (5,):
        raise GeometryError(f"dist must have shape (5,), got {dist0.shape}")
    K = start.K
    x0 = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]] + ([K[0, 1]] if skew else [])
    x0 += [*Rotation.from_matrix(start.R).as_rotvec(), *start.t]
    x0 += list(dist0[free])

    def project(x: NDArray[np.float64], rows: NDArray[np.bool_]) -> NDArray[np.float64]:
        cam = _camera_from_params(x, skew, dist0, free, name, width, height)
        return cam.project(xyz_all[rows]) - uv_all[rows]

    def solve(rows: NDArray[np.bool_], x_start: NDArray[np.float64], loss_name: str):
        def fun(x: NDArray[np.float64]) -> NDArray[np.float64]:
            r = project(x, rows).ravel()
            return np.where(np.isfinite(r), r, 1e6)

        return least_squares(fun, x_start, loss=loss_name, f_scale=loss_scale_px,
                             x_scale="jac", method="trf", xtol=1e-12, ftol=1e-12)

    def standardised(res, rows: NDArray[np.bool_]) -> NDArray[np.float64]:
        # fitted rows scaled by (I - H_ii)^(-1/2) (hat matrix of the plain-LS Jacobian),
        # so they share the variance of the raw residuals of rows left out of the fit
        r = res.fun.reshape(-1, 2)
        J = res.jac.reshape(len(r), 2, -1)
        cov = np.linalg.pinv(res.jac.T @ res.jac)
        w, v = np.linalg.eigh(np.eye(2) - np.einsum("nip,pq,njq->nij", J, cov, J))
        scale = np.einsum("nij,nj,nkj->nik", v, 1.0 / np.sqrt(np.clip(w, 1e-12, None)), v)
        out = np.full((len(finite), 2), np.nan)
        out[rows] = np.einsum("nij,nj->ni", scale, r)
        out[finite & ~rows] = project(res.x, finite & ~rows)
        return out

    res = solve(finite, np.asarray(x0, dtype=float), loss if robust else "linear")
    rows = finite
    if robust:
        raw = np.full((len(finite), 2), np.nan)
        raw[finite] = res.fun.reshape(-1, 2)
        bad = _flag(raw, outlier_min_px, outlier_sigmas)
        for _ in range(_REJECTION_ROUNDS):
            rows = finite & ~bad
            if rows.sum() < MIN_POINTS or 2 * rows.sum() <= n_params:
                raise GeometryError(f"too few inliers ({rows.sum()}) left after flagging "
                                    f"{bad.sum()} outliers")
            res = solve(rows, res.x, "linear")
            new_bad = _flag(standardised(res, rows), outlier_min_px, outlier_sigmas)
            if np.array_equal(new_bad, bad):
                break
            bad = new_bad
        bad = finite & ~rows
    else:
        bad = _flag(standardised(res, rows), outlier_min_px, outlier_sigmas)
    camera = _camera_from_params(res.x, skew, dist0, free, name, width, height)
    residuals = np.full_like(uv_all, np.nan)
    residuals[finite] = camera.project(xyz_all[finite]) - uv_all[finite]
    return Refinement(camera, residuals, rmse_px(residuals[rows]), int(rows.sum()),
                      np.flatnonzero(bad), fit.condition_number)
