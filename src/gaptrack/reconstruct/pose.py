"""6-DoF poses of tags and of rigid bodies carrying tags, from calibrated cameras.

A rigid object is a set of model points in its own frame (a tag: its four outer corners
``s * TAG_CORNERS``, docs/conventions.md; a body: the corners of all its tags placed in
the body frame). With two or more cameras the seen points are triangulated and the model
is fitted to them (Kabsch) for a first pose; with one camera the first pose comes from
OpenCV's square-planar PnP (IPPE) on one tag. The pose is then refined by minimising the
reprojection error of all points in all cameras jointly, through each camera's full lens
model (OpenCV's analytic projection Jacobian).

The refinement is Levenberg-Marquardt on the rotation manifold (each step rotates the
current pose, ``R <- R @ exp(dr)``), run for many frames at once (:func:`fit_poses`):
every frame is its own 6-parameter problem with its own damping and stopping, but the
projections and 6x6 solves of all frames are single vectorised calls. Through
``scipy.optimize.least_squares``, the reference the tests compare against, a trial's
thousands of tiny fits are one call each, bound by per-call overhead (and, there,
finite-difference Jacobians): 11 times slower. Fitting all frames as one block-sparse
scipy problem would share the damping and the stopping between frames, so one hard
frame would slow and perturb the others; it was tried, and was slower and 50 um off.

Uncertainty is the Gauss-Newton covariance ``sigma^2 (J^T J)^-1`` at the optimum, with
``sigma`` the larger of the fitted residual scale and the expected corner noise
``corner_sigma_px`` (with few residuals the fitted scale alone is unreliable). It is
reported as standard deviations of position (m) and of yaw, pitch and roll (rad).

A square seen by one camera has two poses that reproject it almost equally well when it
is nearly face-on: mirror images of each other about the line of sight (IPPE's two
solutions). Both are refined; the better is the pose, and where the other fits about as
well and is a different pose it is returned too (``PoseBatch.mirror``), for the caller
to choose with more context (:class:`gaptrack.reconstruct.run.PoseSolver` uses the
neighbouring frames) rather than a coin flip of the noise.

An object made of several groups of points (a body's tags) is fitted by
:func:`fit_poses_robust`, which leaves out a group that disagrees with the others (a
misread tag, or one detected in a wrong place) instead of letting it pull the pose.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from gaptrack.errors import GeometryError
from gaptrack.geometry.camera import Camera
from gaptrack.geometry.rotations import matrix_to_euler
from gaptrack.reconstruct.triangulate import triangulate
from gaptrack.tags.codebook import TAG_CORNERS

_MAX_STEPS = 100
_FTOL = 1e-12
"""A frame has converged when a full Gauss-Newton step would lower its cost by less than
this fraction: its pose is then within about 1e-5 standard deviations of the optimum
(``sqrt(_FTOL * dof)``), and the fraction stays well above rounding (about 1e-14)."""
_RESIDUAL_FLOOR_PX = 1e-7
"""A frame has converged, too, when its RMS residual is below this (noise-free points,
where the relative test above would wait for rounding)."""
_DAMPING_START, _DAMPING_MAX = 1e-3, 1e12
_TINY = 1e-12
"""Relative floor of the normal matrix's diagonal, so a degenerate frame (e.g. collinear
points) still gets a finite step; also the floor of the damping."""
_SINGULAR = 1e-12
"""Eigenvalue ratio below which a normal matrix counts as singular (see ``_inverse``)."""
_MIRROR_NOISE_PX = 0.3
"""Smallest corner noise assumed when telling a single-camera pose from its mirror image:
the corner noise of real footage is not known in advance, and taking it too small would
let the noise decide between the two."""
_MIRROR_CHI2 = 16.0
"""The mirror image fits about as well as the pose when its cost (sum of squared
residuals) is higher by less than this many squared noise scales (4 standard deviations of
the noise: the data do not tell the two apart)."""
_SAME_POSE = 0.1
"""Two poses closer than this many standard deviations (Mahalanobis distance, 6-DoF
covariance of the first) are the same: IPPE's second solution refined onto the first, or
a mirror image that is the pose itself (a square exactly face-on). Not more: near
face-on the Gauss-Newton covariance understates how loosely the tilt is held, so a
mirror image a standard deviation away can still be the right pose."""
DISAGREE_RMS_PX = 1.0
"""A fit over several groups of points (a body's tags) with an RMS residual above this,
ten times the corner noise floor and 20 times the residual of a clean studio fit, has a
group that may disagree with the others (:func:`fit_poses_robust`)."""
_BLAME_RATIO, _BLAME_FLOOR_PX = 3.0, 0.3
"""A group is to blame for a disagreement when the fit without it is within
``DISAGREE_RMS_PX`` and every fit without another group has an RMS at least
``_BLAME_RATIO`` times that and ``_BLAME_FLOOR_PX`` (above the corner noise): the others
are then inconsistent among themselves, not just noisier."""


@dataclass(frozen=True)
class TagPose:
    """A refined pose, ``X_world = R @ X_model + p``.

    Attributes
    ----------
    R : ndarray, shape (3, 3)
    p : ndarray, shape (3,)
        Origin of the model frame (a tag's centre) in the world (m).
    n_cameras : int
        Cameras that contributed points.
    reproj_rms_px : float
        RMS reprojection error over all point coordinates (px).
    sd_position_m : ndarray, shape (3,)
        Standard deviation of x, y, z.
    sd_angles_rad : ndarray, shape (3,)
        Standard deviation of yaw, pitch, roll.
    single_camera : bool
        True when the pose rests on one camera (PnP), which is far less certain in depth.
    mirror : TagPose or None
        A single-camera pose's mirror image when it reprojects the points about as well
        (the points cannot tell the two apart; the pose is then only the better of two
        that fit equally, and which is right needs other information); None otherwise.
    """

    R: NDArray[np.float64]
    p: NDArray[np.float64]
    n_cameras: int
    reproj_rms_px: float
    sd_position_m: NDArray[np.float64]
    sd_angles_rad: NDArray[np.float64]
    single_camera: bool
    mirror: TagPose | None = None

    @property
    def euler(self) -> tuple[float, float, float]:
        """(yaw, pitch, roll) in radians."""
        yaw, pitch, roll = matrix_to_euler(self.R)
        return float(yaw), float(pitch), float(roll)


@dataclass(frozen=True)
class PoseBatch:
    """Poses of one rigid object in N frames (:func:`fit_poses`); NaN where none.

    Attributes
    ----------
    R : ndarray, shape (N, 3, 3)
    p : ndarray, shape (N, 3)
    n_cameras : ndarray, shape (N,)
        Cameras that see any of the frame's points (counted where there is no pose too).
    reproj_rms_px : ndarray, shape (N,)
    sd_position_m, sd_angles_rad : ndarray, shape (N, 3)
    problems : tuple of str, length N
        Why a frame has no pose (``""`` where it has one).
    mirror : PoseBatch or None
        The poses' mirror images (see :class:`TagPose`) where they fit about as well
        (``ambiguous``); no pose elsewhere. None in a mirror batch itself.
    """

    R: NDArray[np.float64]
    p: NDArray[np.float64]
    n_cameras: NDArray[np.int64]
    reproj_rms_px: NDArray[np.float64]
    sd_position_m: NDArray[np.float64]
    sd_angles_rad: NDArray[np.float64]
    problems: tuple[str, ...]
    mirror: PoseBatch | None = None

    @property
    def ambiguous(self) -> NDArray[np.bool_]:
        """Frames (N,) whose pose has a mirror image that fits about as well."""
        if self.mirror is None:
            return np.zeros(len(self.problems), dtype=bool)
        return np.array([not problem for problem in self.mirror.problems], dtype=bool)

    def pose(self, i: int) -> TagPose | None:
        """Frame ``i``'s pose, or None where it has none."""
        if self.problems[i]:
            return None
        n_cameras = int(self.n_cameras[i])
        mirror = None if self.mirror is None else self.mirror.pose(i)
        return TagPose(self.R[i], self.p[i], n_cameras, float(self.reproj_rms_px[i]),
                       self.sd_position_m[i], self.sd_angles_rad[i], n_cameras == 1, mirror)

    def take(self, rows: NDArray[np.intp]) -> PoseBatch:
        """The frames ``rows`` of this batch, as a batch."""
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        values.update({name: values[name][rows] for name in _ARRAYS})
        values["problems"] = tuple(self.problems[i] for i in rows)
        values["mirror"] = None if self.mirror is None else self.mirror.take(rows)
        return PoseBatch(**values)

    def put(self, rows: NDArray[np.intp], other: PoseBatch) -> PoseBatch:
        """This batch with its frames ``rows`` replaced by the frames of ``other``."""
        values = {name: getattr(self, name).copy() for name in _ARRAYS}
        for name in _ARRAYS:
            values[name][rows] = getattr(other, name)
        problems = list(self.problems)
        for i, problem in zip(rows, other.problems, strict=True):
            problems[i] = problem
        mirror = None if self.mirror is None else self.mirror.put(rows, other.mirror)
        return PoseBatch(**values, problems=tuple(problems), mirror=mirror)


_ARRAYS = ("R", "p", "n_cameras", "reproj_rms_px", "sd_position_m", "sd_angles_rad")
"""The per-frame array fields of a PoseBatch."""


@dataclass(frozen=True)
class Sighting:
    """Model points of one rigid object seen by one camera.

    Attributes
    ----------
    camera : str
    model : ndarray, shape (K, 3)
        Points in the object's frame.
    uv : ndarray, shape (K, 2)
        Their observed pixels.
    """

    camera: str
    model: NDArray[np.float64]
    uv: NDArray[np.float64]


def _kabsch(model: NDArray, points: NDArray, weights: NDArray | None = None
            ) -> tuple[NDArray, NDArray]:
    """Rotation(s) and translation(s) that best map ``model`` (P, 3) onto ``points``.

    ``points`` has shape (..., P, 3); ``weights`` (..., P), default all 1, where 0 drops a
    point (it may then be NaN). Returns R (..., 3, 3) and t (..., 3).
    """
    w = np.ones(points.shape[:-1]) if weights is None else np.asarray(weights, float)
    w = w / w.sum(axis=-1, keepdims=True)
    points = np.where(w[..., None] > 0, points, 0.0)
    mc = w @ model
    pc = np.einsum("...p,...pj->...j", w, points)
    H = np.einsum("...p,...pi,...pj->...ij", w, model - mc[..., None, :],
                  points - pc[..., None, :])
    U, _, Vt = np.linalg.svd(H)
    V, Ut = np.swapaxes(Vt, -1, -2), np.swapaxes(U, -1, -2)
    flip = np.where(np.linalg.det(V @ Ut) < 0, -1.0, 1.0)
    V = V.copy()
    V[..., :, 2] *= flip[..., None]
    R = V @ Ut
    return R, pc - np.einsum("...ij,...j->...i", R, mc)


def _pnp_square(camera: Camera, model: NDArray, uv: NDArray) -> tuple[NDArray, NDArray]:
    """Poses (K, 3, 3), (K, 3) of a square (its 4 model corners, any placement) from one
    camera: IPPE's solutions, K = 1 or 2, the better-reprojecting first."""
    centre = model.mean(0)
    frame, _ = _kabsch(TAG_CORNERS, (model - centre) / np.linalg.norm(model[1] - model[0]))
    local = (model - centre) @ frame  # the square in its own frame, z = 0
    found, rvecs, tvecs, _ = cv2.solvePnPGeneric(local, uv, camera.K, camera.dist,
                                                 flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if not found:
        raise GeometryError("PnP failed for a single-camera pose")
    R_sq = camera.R.T @ np.stack([cv2.Rodrigues(r)[0] for r in rvecs])
    p_sq = (np.stack([t.ravel() for t in tvecs]) - camera.t) @ camera.R
    R = R_sq @ frame.T
    return R, p_sq - R @ centre


def fit_poses(cameras: Sequence[Camera], model: ArrayLike, uv: ArrayLike, *,
              squares: Sequence[Sequence[int]] | None = None,
              initial: tuple[ArrayLike, ArrayLike] | None = None,
              corner_sigma_px: float = 0.1) -> PoseBatch:
    """Poses of one rigid object in N frames, each fitted on its own, all at once.

    Parameters
    ----------
    cameras : sequence of Camera, length C
    model : array_like, shape (P, 3)
        The object's points in its own frame.
    uv : array_like, shape (C, N, P, 2)
        Observed pixels of every point in every camera and frame; NaN where unseen.
    squares : sequence of index quadruples, optional
        Model points forming a square, corners in ``TAG_CORNERS`` order: a frame that no
        two cameras see in at least 3 points starts from PnP on the first square one
        camera sees whole. Default: consecutive groups of 4 points (tag corners).
    initial : (R, p), shapes (N, 3, 3) and (N, 3), optional
        Starting poses (e.g. a body's, from its one tag's fitted pose); frames with NaN
        there start from triangulation or PnP.
    corner_sigma_px : float
        Expected corner noise, the floor of the uncertainty scale.

    Returns
    -------
    PoseBatch
        A frame gets no pose (and a reason) if no camera sees it, it has too few points
        for a first pose, PnP fails, or a seen point is behind a camera at the first pose.
        A frame started from PnP is refined from both of IPPE's solutions; the better is
        its pose, and the other is its ``mirror`` where it fits about as well (cost
        higher by less than ``_MIRROR_CHI2`` squared noise scales, the noise taken as at
        least ``_MIRROR_NOISE_PX``) and is not the same pose (``_SAME_POSE``). Where
        IPPE's other solution refines onto the pose (one valley of the cost, which may
        lie on the wrong side), the mirror image is the pose reflected about the line of
        sight to the square, unrefined.
    """
    model = np.asarray(model, dtype=float)
    uv = np.asarray(uv, dtype=float)
    n_points = len(model)
    if model.ndim != 2 or model.shape[1] != 3 or uv.shape[:1] != (len(cameras),) or (
            uv.ndim != 4 or uv.shape[2:] != (n_points, 2)):
        raise GeometryError(f"model must be (P, 3) and uv (C, N, P, 2) with C = "
                            f"{len(cameras)} cameras; got {model.shape} and {uv.shape}")
    n = uv.shape[1]
    squares = ([list(range(k, k + 4)) for k in range(0, n_points - 3, 4)] if squares is None
               else [list(q) for q in squares])
    if any(len(q) != 4 or min(q) < 0 or max(q) >= n_points for q in squares):
        raise GeometryError(f"squares must be quadruples of model point indices below "
                            f"{n_points}")
    seen = np.isfinite(uv).all(axis=-1)  # (C, N, P)
    R, p = np.full((n, 3, 3), np.nan), np.full((n, 3), np.nan)
    if initial is not None:
        R0, p0 = (np.asarray(a, dtype=float) for a in initial)
        if R0.shape != R.shape or p0.shape != p.shape:
            raise GeometryError(f"initial poses must be (R, p) of shapes ({n}, 3, 3) and "
                                f"({n}, 3); got {R0.shape} and {p0.shape}")
        R[:], p[:] = R0, p0
    R2, p2 = np.full_like(R, np.nan), np.full_like(p, np.nan)  # IPPE's second solution
    view = np.full((n, 2), -1)  # camera and square of a PnP start
    visible = seen.any(axis=(0, 2))
    problems = ["" if v else "a pose needs points seen by at least one camera"
                for v in visible]
    started = np.isfinite(R).all(axis=(1, 2)) & np.isfinite(p).all(axis=1)
    _first_poses(cameras, model, uv, seen, squares, visible & ~started, R, p, R2, p2, view,
                 problems)
    ok = np.flatnonzero([not problem for problem in problems])
    stats = np.full((n, 7), np.nan)  # rms, sd of x, y, z, sd of yaw, pitch, roll
    mirror_stats = np.full((n, 7), np.nan)
    mirror = np.zeros(n, dtype=bool)
    if ok.size:
        # every frame from its first pose, and the PnP frames from IPPE's other solution too
        two = ok[np.isfinite(R2[ok, 0, 0])]
        starts = np.concatenate([ok, two])
        R_fit, p_fit, res, jac = _refine(cameras, model, uv[:, starts], seen[:, starts],
                                         np.concatenate([R[ok], R2[two]]),
                                         np.concatenate([p[ok], p2[two]]))
        cost = _cost(res)
        best, other = np.arange(ok.size), ok.size + np.arange(two.size)
        at = np.searchsorted(ok, two)
        swap = cost[other] < cost[at]
        best[at[swap]], other[swap] = other[swap], at[swap]
        R[ok], p[ok] = R_fit[best], p_fit[best]
        behind = ~np.isfinite(cost[best])
        for i in ok[behind]:
            problems[i] = "a seen point is behind a camera at the first pose"
        n_res = 2 * seen.sum(axis=(0, 2))  # residuals
        fine = ok[~behind]
        stats[fine], cov = _uncertainty(R[fine], jac[best[~behind]], cost[best[~behind]],
                                        n_res[fine], corner_sigma_px)
        # a PnP frame's mirror image: IPPE's other solution (refined) or the reflection
        pnp = fine[view[fine, 0] >= 0]
        has = np.isin(pnp, two)
        o = other[np.searchsorted(two, pnp[has])]
        alt = (R_fit[o], p_fit[o], res[o], jac[o])
        close, R_m, p_m, res_m, jac_m = _mirror_images(
            cameras, model, uv[:, pnp], seen[:, pnp], np.array(squares)[view[pnp, 1]],
            view[pnp, 0], R[pnp], p[pnp], cov[np.searchsorted(fine, pnp)],
            cost[best[np.searchsorted(ok, pnp)]], has, alt, corner_sigma_px)
        frames = pnp[close]
        mirror[frames] = True
        R2[frames], p2[frames] = R_m, p_m
        mirror_stats[frames], _ = _uncertainty(R_m, jac_m, _cost(res_m), n_res[frames],
                                               corner_sigma_px)
    failed = np.array([bool(problem) for problem in problems], dtype=bool)
    R[failed], p[failed] = np.nan, np.nan
    R2[~mirror], p2[~mirror] = np.nan, np.nan  # IPPE's second solutions: mirrors only
    n_cameras = seen.any(axis=2).sum(axis=0)
    mirrors = PoseBatch(R2, p2, n_cameras, mirror_stats[:, 0], mirror_stats[:, 1:4],
                        mirror_stats[:, 4:], tuple("" if m else "no mirror image fits as well"
                                                   for m in mirror))
    return PoseBatch(R, p, n_cameras, stats[:, 0], stats[:, 1:4], stats[:, 4:],
                     tuple(problems), mirrors)


def _mirror_images(cameras: Sequence[Camera], model: NDArray, uv: NDArray, seen: NDArray,
                   quads: NDArray, camera: NDArray, R: NDArray, p: NDArray, cov: NDArray,
                   cost: NDArray, has: NDArray, alt: tuple[NDArray, ...],
                   corner_sigma_px: float) -> tuple[NDArray, ...]:
    """The mirror images of K single-camera poses, where they fit about as well.

    ``uv`` (C, K, P, 2), ``seen``, ``R``, ``p``, ``cov`` (their covariances) and ``cost``
    are the frames' data and fitted poses; ``quads`` (K, 4) the square that PnP started
    from and ``camera`` (K,) its camera; ``alt`` the R, p, residuals and Jacobian of IPPE's
    other solution, refined, of the frames ``has`` (K,). That is the mirror image where it
    is another minimum of the cost; where it refined onto the pose (one valley, which may
    lie on the wrong side) or there was none, the mirror image is the pose reflected about
    the line of sight to the square. Returns which frames have a mirror image (K,) and
    its R, p, residuals and Jacobian there.
    """
    R_m, p_m = R.copy(), p.copy()
    res_m = np.zeros((len(R), *alt[2].shape[1:]))
    jac_m = np.zeros((len(R), *alt[3].shape[1:]))
    R_m[has], p_m[has], res_m[has], jac_m[has] = alt
    reflect = ~has
    reflect[has] = ~((_distance2(R[has], p[has], R_m[has], p_m[has], cov[has])
                      > _SAME_POSE**2) & np.isfinite(_cost(alt[2])))
    centres = np.stack([cam.centre for cam in cameras])[camera[reflect]]
    R_m[reflect], p_m[reflect] = _reflect(R[reflect], p[reflect], model[quads[reflect]],
                                          centres)
    res_m[reflect], jac_m[reflect] = _residuals(cameras, model, uv[:, reflect],
                                                seen[:, reflect], R_m[reflect], p_m[reflect])
    n_res = 2 * seen.sum(axis=(0, 2))
    scale2 = np.maximum(cost / np.maximum(n_res - 6, 1),
                        max(corner_sigma_px, _MIRROR_NOISE_PX) ** 2)
    close = ((_cost(res_m) - cost <= _MIRROR_CHI2 * scale2)
             & (_distance2(R, p, R_m, p_m, cov) > _SAME_POSE**2))
    return close, R_m[close], p_m[close], res_m[close], jac_m[close]


def _cost(res: NDArray) -> NDArray:
    """Sums of squared residuals (N,) of residuals (N, ...); ``inf`` where NaN (a seen
    point behind a camera)."""
    cost = np.sum(res.reshape(len(res), int(np.prod(res.shape[1:]))) ** 2, axis=1)
    return np.where(np.isfinite(cost), cost, np.inf)


def _distance2(R1: NDArray, p1: NDArray, R2: NDArray, p2: NDArray, cov: NDArray) -> NDArray:
    """Squared Mahalanobis distances (N,) of poses 2 from poses 1 under the covariances
    (N, 6, 6) of poses 1 in their tangent; 0 where a covariance is singular (``inf``)."""
    step = np.column_stack([Rotation.from_matrix(np.swapaxes(R1, 1, 2) @ R2).as_rotvec(),
                            p2 - p1])
    regular = np.isfinite(cov).all(axis=(1, 2))
    out = np.zeros(len(step))
    out[regular] = np.einsum("ni,ni->n", step[regular], np.linalg.solve(
        cov[regular], step[regular][..., None])[..., 0])
    return out


def _reflect(R: NDArray, p: NDArray, quads: NDArray, centres: NDArray
             ) -> tuple[NDArray, NDArray]:
    """Poses (N) whose square ``quads`` (N, 4, 3, model frame) is turned to its mirror
    image about the line of sight from the camera centre ``centres`` (N, 3): the square's
    normal reflected about that line, its centre kept (the other pose of a square that a
    camera sees nearly face-on)."""
    middle = quads.mean(axis=1)
    normal = np.cross(quads[:, 2] - quads[:, 0], quads[:, 3] - quads[:, 1])
    normal = np.einsum("nij,nj->ni", R, normal / np.linalg.norm(normal, axis=1,
                                                                keepdims=True))
    at = np.einsum("nij,nj->ni", R, middle) + p
    sight = at - centres
    sight /= np.linalg.norm(sight, axis=1, keepdims=True)
    image = 2 * np.einsum("ni,ni->n", normal, sight)[:, None] * sight - normal
    axis = np.cross(normal, image)
    sine = np.linalg.norm(axis, axis=1)
    angle = np.arctan2(sine, np.einsum("ni,ni->n", normal, image))
    turn = Rotation.from_rotvec(axis * (angle / np.maximum(sine, _TINY))[:, None]).as_matrix()
    R_image = turn @ R
    return R_image, at - np.einsum("nij,nj->ni", R_image, middle)


@dataclass(frozen=True)
class RobustFit:
    """Poses of an object of several point groups (:func:`fit_poses_robust`).

    Attributes
    ----------
    poses : PoseBatch
        The poses, N frames; a frame with a dropped group is fitted to the others only.
    dropped : ndarray of bool, shape (N, G)
        The groups left out of each frame's fit because they disagreed with the others.
    unresolved : ndarray of bool, shape (N,)
        Frames whose groups disagree (RMS above ``DISAGREE_RMS_PX``) but no single group
        could be blamed: they keep the fit of all groups, and its high RMS.
    """

    poses: PoseBatch
    dropped: NDArray[np.bool_]
    unresolved: NDArray[np.bool_]


def fit_poses_robust(cameras: Sequence[Camera], model: ArrayLike, uv: ArrayLike, *,
                     groups: Sequence[Sequence[int]],
                     initial: tuple[ArrayLike, ArrayLike] | None = None,
                     corner_sigma_px: float = 0.1) -> RobustFit:
    """:func:`fit_poses` of an object of several groups of points (a body's tags), leaving
    out a group that disagrees with the others.

    A frame whose fit over two or more seen groups has an RMS residual above
    ``DISAGREE_RMS_PX`` is fitted again without each of its groups in turn (from a fresh
    first pose of the remaining points; a fit whose uncertainty is infinite counts as
    failed). When the best of these fits is within that limit and every other is clearly
    worse (``_BLAME_RATIO``, ``_BLAME_FLOOR_PX``), the group it leaves out is to blame:
    that group is dropped and that fit is the frame's pose. Otherwise (two tags that each
    fit well alone but not together, or several bad tags) the frame keeps its fit
    (``unresolved``). Frames within the limit are :func:`fit_poses`'s unchanged, so a
    clean fit is the same bit for bit.

    Parameters
    ----------
    cameras, model, uv, initial, corner_sigma_px
        As for :func:`fit_poses` (default squares: consecutive groups of 4 points).
    groups : sequence of index sequences, length G
        Model points of each group.
    """
    model = np.asarray(model, dtype=float)
    uv = np.asarray(uv, dtype=float)
    poses = fit_poses(cameras, model, uv, initial=initial, corner_sigma_px=corner_sigma_px)
    members = np.zeros((len(groups), len(model)), dtype=bool)
    for g, points in enumerate(groups):
        members[g, list(points)] = True
    n = uv.shape[1]
    dropped = np.zeros((n, len(groups)), dtype=bool)
    seen = np.isfinite(uv).all(axis=-1).any(axis=0)  # (N, P)
    seen_groups = (seen.astype(int) @ members.T.astype(int)) > 0  # (N, G)
    todo = np.flatnonzero((poses.reproj_rms_px > DISAGREE_RMS_PX)
                          & (seen_groups.sum(axis=1) >= 2))
    if not todo.size:
        return RobustFit(poses, dropped, np.zeros(n, dtype=bool))
    row, group = np.nonzero(seen_groups[todo])  # every (frame, group) to leave out
    without = uv[:, todo[row]].copy()
    without[:, members[group]] = np.nan
    fits = fit_poses(cameras, model, without, corner_sigma_px=corner_sigma_px)
    determined = (np.array([not problem for problem in fits.problems], dtype=bool)
                  & np.isfinite(fits.sd_angles_rad).all(axis=1)
                  & np.isfinite(fits.sd_position_m).all(axis=1))
    rms = np.full((todo.size, len(groups)), np.inf)
    rms[row[determined], group[determined]] = fits.reproj_rms_px[determined]
    order = np.argsort(rms, axis=1)
    best, second = np.take_along_axis(rms, order[:, :2], axis=1).T
    blamed = (best <= DISAGREE_RMS_PX) & (second >= np.maximum(_BLAME_RATIO * best,
                                                               _BLAME_FLOOR_PX))
    culprit = order[blamed, 0]
    fit_of = np.full((todo.size, len(groups)), -1)
    fit_of[row, group] = np.arange(row.size)
    frames = todo[blamed]
    poses = poses.put(frames, fits.take(fit_of[blamed, culprit]))
    dropped[frames, culprit] = True
    unresolved = np.zeros(n, dtype=bool)
    unresolved[todo[~blamed]] = True
    return RobustFit(poses, dropped, unresolved)


def _uncertainty(R: NDArray, jac: NDArray, cost: NDArray, n_residuals: NDArray,
                 corner_sigma_px: float) -> tuple[NDArray, NDArray]:
    """RMS residual, sd of position and sd of yaw, pitch, roll, (N, 7), of fitted frames,
    and their covariances (N, 6, 6) in the tangent at the optimum (``inf``: singular)."""
    dof = n_residuals - 6
    sigma2 = np.maximum(np.where(dof > 0, cost / np.maximum(dof, 1), 0.0), corner_sigma_px**2)
    cov = sigma2[:, None, None] * _inverse(_normal(jac))
    sd_p = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2)[:, 3:], 0, None))
    singular = ~np.isfinite(cov).all(axis=(1, 2))
    sd_a = np.where(singular[:, None], np.inf,
                    _euler_sd(R, np.where(singular[:, None, None], 0.0, cov[:, :3, :3])))
    return np.column_stack([np.sqrt(cost / n_residuals), sd_p, sd_a]), cov


def _first_poses(cameras: Sequence[Camera], model: NDArray, uv: NDArray, seen: NDArray,
                 squares: list[list[int]], todo: NDArray, R: NDArray, p: NDArray,
                 R2: NDArray, p2: NDArray, view: NDArray, problems: list[str]) -> None:
    """Fill in place ``R``, ``p`` (or ``problems``) of the frames ``todo`` (N,): Kabsch on
    triangulated points, else PnP on the first square one camera sees whole, whose second
    solution, if any, goes into ``R2``, ``p2``, and the camera and square into ``view``."""
    todo = np.flatnonzero(todo)
    if len(cameras) >= 2 and todo.size:
        points = triangulate(cameras, uv[:, todo].reshape(len(cameras), -1, 2))
        points = points.reshape(todo.size, len(model), 3)
        fine = np.isfinite(points).all(axis=-1)
        enough = fine.sum(axis=1) >= 3
        if enough.any():
            R[todo[enough]], p[todo[enough]] = _kabsch(model, points[enough], fine[enough])
        todo = todo[~enough]
    for i in todo:
        whole = [(c, q) for q in squares for c in range(len(cameras)) if seen[c, i, q].all()]
        if not whole:
            problems[i] = ("too few points for a first pose: need a whole tag in one "
                           "camera or three points seen by two cameras")
            continue
        c, q = whole[0]
        try:
            Rs, ps = _pnp_square(cameras[c], model[q], uv[c, i, q])
        except GeometryError as err:
            problems[i] = err.message
            continue
        R[i], p[i], view[i] = Rs[0], ps[0], (c, squares.index(q))
        if len(Rs) > 1:
            R2[i], p2[i] = Rs[1], ps[1]


def _residuals(cameras: Sequence[Camera], model: NDArray, uv: NDArray, seen: NDArray,
               R: NDArray, p: NDArray) -> tuple[NDArray, NDArray]:
    """Residuals (N, C, P, 2) and their Jacobian (N, C, P, 2, 6) in the pose's tangent
    (rotation vector applied on the right, then translation); zero where unseen."""
    world = np.einsum("nij,pj->npi", R, model) + p[:, None]
    skew = np.zeros((len(model), 3, 3))
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -model[:, 2], model[:, 1], -model[:, 0]
    skew -= np.swapaxes(skew, 1, 2)
    lever = -np.einsum("nij,pjk->npik", R, skew)  # d world / d rotation vector
    n = len(R)
    res = np.empty((n, len(cameras), len(model), 2))
    jac = np.empty((n, len(cameras), len(model), 2, 6))
    for c, cam in enumerate(cameras):
        proj, d = cam.project_with_jacobian(world)
        res[:, c] = proj - np.nan_to_num(uv[c])
        jac[:, c, ..., :3] = d @ lever
        jac[:, c, ..., 3:] = d
    unseen = ~np.swapaxes(seen, 0, 1)
    res[unseen], jac[unseen] = 0.0, 0.0
    return res, jac


def _normal(jac: NDArray) -> NDArray:
    """``J^T J`` (N, 6, 6) of Jacobians (N, ..., 6)."""
    flat = _rows(jac)
    return np.einsum("nki,nkj->nij", flat, flat)


def _inverse(A: NDArray) -> NDArray:
    """Inverses of normal matrices (N, 6, 6); ``inf`` for a singular one: scaled to a unit
    diagonal (so the units of rotation and translation do not matter), its smallest
    eigenvalue is below ``_SINGULAR`` of its largest (a pose the points do not fix)."""
    diagonal = np.sqrt(np.clip(np.diagonal(A, axis1=1, axis2=2), 0, None))
    positive = (diagonal > 0).all(axis=1)
    scale = np.where(positive[:, None], diagonal, 1.0)
    eigen = np.linalg.eigvalsh(A / (scale[:, :, None] * scale[:, None, :]))  # ascending
    regular = positive & (eigen[:, 0] > _SINGULAR * eigen[:, -1])
    out = np.full_like(A, np.inf)
    out[regular] = np.linalg.inv(A[regular])
    return out


def _refine(cameras: Sequence[Camera], model: NDArray, uv: NDArray, seen: NDArray,
            R: NDArray, p: NDArray) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """Levenberg-Marquardt from ``R``, ``p`` (N frames at once); returns the optimum's
    R, p, residuals and Jacobian (cost NaN where a seen point is behind a camera)."""
    R, p = R.copy(), p.copy()
    res, jac = _residuals(cameras, model, uv, seen, R, p)
    cost = np.sum(res.reshape(len(res), -1) ** 2, axis=1)
    A, g = _normal(jac), _gradient(jac, res)
    floor = 2 * seen.sum(axis=(0, 2)) * _RESIDUAL_FLOOR_PX**2
    damping = np.full(len(R), _DAMPING_START)
    active = np.isfinite(cost) & ~_converged(A, g, cost, floor)
    for _ in range(_MAX_STEPS):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        diagonal = _diagonal(A[idx])
        damped = A[idx] + (damping[idx, None] * diagonal)[:, :, None] * np.eye(6)
        step = -np.linalg.solve(damped, g[idx, :, None])[..., 0]
        R_try = R[idx] @ Rotation.from_rotvec(step[:, :3]).as_matrix()
        p_try = p[idx] + step[:, 3:]
        res_try, jac_try = _residuals(cameras, model, uv[:, idx], seen[:, idx], R_try, p_try)
        cost_try = np.sum(res_try.reshape(idx.size, -1) ** 2, axis=1)
        better = cost_try < cost[idx]  # False for NaN: a point went behind a camera
        take, worse = idx[better], idx[~better]
        R[take], p[take], cost[take] = R_try[better], p_try[better], cost_try[better]
        res[take], jac[take] = res_try[better], jac_try[better]
        A[take], g[take] = _normal(jac[take]), _gradient(jac[take], res[take])
        damping[take] = np.maximum(damping[take] / 10, _TINY)
        damping[worse] *= 10
        active[take] = ~_converged(A[take], g[take], cost[take], floor[take])
        active[worse[damping[worse] > _DAMPING_MAX]] = False  # no step lowers the cost
    return R, p, res, jac


def _gradient(jac: NDArray, res: NDArray) -> NDArray:
    """``J^T r`` (N, 6) of Jacobians (N, ..., 6) and residuals (N, ...)."""
    rows = _rows(jac)
    return np.einsum("nki,nk->ni", rows, res.reshape(rows.shape[:2]))


def _rows(jac: NDArray) -> NDArray:
    """Jacobians (N, ..., 6) as (N, rows, 6), also for N = 0."""
    return jac.reshape(len(jac), int(np.prod(jac.shape[1:-1])), 6)


def _diagonal(A: NDArray) -> NDArray:
    """Diagonals (N, 6) of normal matrices, floored at ``_TINY`` of their mean."""
    diagonal = np.diagonal(A, axis1=1, axis2=2)
    return np.maximum(diagonal, _TINY * diagonal.mean(axis=1, keepdims=True))


def _converged(A: NDArray, g: NDArray, cost: NDArray, floor: NDArray) -> NDArray:
    """Frames (N,) where a full Gauss-Newton step, which would lower the cost by
    ``g^T A^-1 g``, gains less than ``_FTOL`` of it, or the cost is at rounding level."""
    regular = A + (_TINY * _diagonal(A))[:, :, None] * np.eye(6)
    decrease = np.einsum("ni,ni->n", g, np.linalg.solve(regular, g[..., None])[..., 0])
    return (decrease <= _FTOL * cost) | (cost <= floor)


def estimate_pose(cameras: Mapping[str, Camera], sightings: Sequence[Sighting], *,
                  corner_sigma_px: float = 0.1,
                  initial: tuple[NDArray, NDArray] | None = None) -> TagPose:
    """Pose of a rigid object from its model points seen in one or more cameras.

    Parameters
    ----------
    cameras : mapping of name to Camera
    sightings : sequence of Sighting
        At least one; points are matched by their model coordinates across cameras, so
        several cameras' sightings of one point must repeat its model coordinates exactly
        (they do when they come from one tag definition). A single camera needs a whole
        tag (the first 4 points of a sighting, in ``TAG_CORNERS`` order).
    corner_sigma_px : float
        Expected corner noise, the floor of the uncertainty scale.
    initial : (R, p), optional
        A starting pose (e.g. from a tag already fitted to the same corners); default:
        triangulation and a rigid fit, or PnP for one camera.

    Raises
    ------
    GeometryError
        For a camera without calibration, no sightings, a point seen twice by one
        camera, or no first pose (see :func:`fit_poses`).
    """
    missing = sorted({s.camera for s in sightings if s.camera not in cameras})
    if missing:
        raise GeometryError(f"no calibration for camera(s) {', '.join(missing)}")
    if not sightings:
        raise GeometryError("a pose needs points seen by at least one camera")
    names = sorted({s.camera for s in sightings})
    index: dict[bytes, int] = {}
    model: list[NDArray] = []
    for s in sightings:
        for m in np.asarray(s.model, dtype=float):
            if index.setdefault(m.tobytes(), len(model)) == len(model):
                model.append(m)
    uv = np.full((len(names), 1, len(model), 2), np.nan)
    squares = []
    for s in sightings:
        keys = [index[m.tobytes()] for m in np.asarray(s.model, dtype=float)]
        c = names.index(s.camera)
        if len(set(keys)) < len(keys) or np.isfinite(uv[c, 0, keys]).any():
            raise GeometryError(f"camera {s.camera} sees a model point twice")
        uv[c, 0, keys] = np.asarray(s.uv, dtype=float)
        if len(keys) >= 4:
            squares.append(keys[:4])
    start = None if initial is None else (np.asarray(initial[0], float)[None],
                                          np.asarray(initial[1], float)[None])
    batch = fit_poses([cameras[n] for n in names], np.array(model), uv, squares=squares,
                      initial=start, corner_sigma_px=corner_sigma_px)
    pose = batch.pose(0)
    if pose is None:
        raise GeometryError(batch.problems[0])
    return pose


def estimate_tag_pose(cameras: Mapping[str, Camera], corners: Mapping[str, ArrayLike],
                      size_m: float, *, corner_sigma_px: float = 0.1) -> TagPose:
    """Pose of one tag (centre and orientation) from its corners in one or more cameras.

    Parameters
    ----------
    cameras : mapping of name to Camera
    corners : mapping of camera name to array_like, shape (4, 2)
        Detected outer corners (px), docs/conventions.md order; at least one camera.
    size_m : float
        Side of the tag's outer black square.
    """
    if not size_m > 0:
        raise GeometryError("tag size must be positive")
    model = size_m * TAG_CORNERS
    sightings = [Sighting(n, model, np.asarray(c, dtype=float).reshape(4, 2))
                 for n, c in corners.items()]
    return estimate_pose(cameras, sightings, corner_sigma_px=corner_sigma_px)


_EULER_STEP = 1e-6  # rad, forward difference of the Euler angles
_EULER_STEPS = Rotation.from_rotvec(_EULER_STEP * np.eye(3)).as_matrix()  # (3, 3, 3)


def _euler_sd(R: NDArray, cov_rotvec: NDArray) -> NDArray:
    """Propagate rotation-vector covariances (..., 3, 3), in the tangent at ``R``
    (..., 3, 3), to yaw/pitch/roll standard deviations (..., 3)."""
    base = np.stack(matrix_to_euler(R), axis=-1)[..., :, None]  # (..., 3 angles, 1)
    moved = np.stack(matrix_to_euler(R[..., None, :, :] @ _EULER_STEPS), axis=-2)
    J = np.angle(np.exp(1j * (moved - base))) / _EULER_STEP  # (..., angle, step)
    return np.sqrt(np.clip(np.einsum("...ij,...jk,...ik->...i", J, cov_rotvec, J), 0, None))
