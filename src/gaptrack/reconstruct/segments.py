"""Angles of hinged body segments (a tail) per frame, fitted after the body's pose.

A segment (``[[body.segments]]``, :class:`gaptrack.body.model.Segment`) turns about its
hinge relative to the body by ``R_rel = Rz(lateral) @ Ry(angle) @ Rx(twist)``; a corner
``q`` of one of its tags (segment frame) lies at ``p + R_b @ (hinge + R_rel @ q)`` in the
world, with the body's pose ``(R_b, p)`` fitted to the body's own tags only and held fixed
here. The angles (``angle`` for a sagittal hinge, ``(lateral, angle, twist)`` for a free
one) minimise the reprojection error of all the segment's tag corners in all cameras, by
Levenberg-Marquardt run for all frames at once (each frame its own 1- or 3-parameter
problem, as :mod:`gaptrack.reconstruct.pose` does for poses), with the projection's exact
Jacobian.

First values: a sagittal hinge tries every 10 deg and starts from the best (so no single
tag's mirror image or a bad guess can hold it in a wrong valley); a free hinge starts from
the best of the rotations that the seen tags' own poses imply, else from the nearest frame
already fitted. The angle's standard deviation comes from the Gauss-Newton covariance
``sigma^2 (J^T J)^-1`` (body pose held), with ``sigma`` the larger of the residual scale and
the expected corner noise. A frame whose fit over two or more seen tags has an RMS residual
above ``DISAGREE_RMS_PX`` is refitted without each tag in turn, and a tag is left out when
the fit without it is good and every other is clearly worse, as for the body's tags
(:func:`gaptrack.reconstruct.pose.fit_poses_robust`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from gaptrack.body.model import RigidBody, Segment, segment_rotation
from gaptrack.geometry.camera import Camera
from gaptrack.io.tables import SEGMENTS
from gaptrack.kinematics.series import gradient, moving_mean
from gaptrack.reconstruct.pose import (
    _BLAME_FLOOR_PX,
    _BLAME_RATIO,
    _DAMPING_MAX,
    _DAMPING_START,
    _FTOL,
    _RESIDUAL_FLOOR_PX,
    _TINY,
    DISAGREE_RMS_PX,
    _inverse,
)

_GRID = np.radians(np.arange(-180.0, 180.0, 10.0))
"""First angles a sagittal hinge tries; the cost is smooth on a much wider scale."""
_MAX_STEPS = 100
_GENERATORS = {axis: np.array(m, dtype=float) for axis, m in {
    "x": [[0, 0, 0], [0, 0, -1], [0, 1, 0]],
    "y": [[0, 0, 1], [0, 0, 0], [-1, 0, 0]],
    "z": [[0, -1, 0], [1, 0, 0], [0, 0, 0]]}.items()}
"""``dR/da = G @ R`` of a right-handed rotation ``R`` about each axis."""


@dataclass(frozen=True)
class SegmentFit:
    """A segment's fitted angles in N frames (NaN where none).

    Attributes
    ----------
    angles_rad : ndarray, shape (N, 3)
        lateral, angle, twist (0 for the fixed ones of a sagittal hinge).
    sd_angle_rad : ndarray, shape (N,)
        Standard deviation of ``angle`` (body pose held).
    n_tags : ndarray, shape (N,)
        Segment tags seen (any corner in any camera).
    n_cameras : ndarray, shape (N,)
        Cameras that saw the corners fitted (0: no fit).
    reproj_rms_px : ndarray, shape (N,)
    dropped : ndarray, shape (N, T)
        Tags left out because their corners disagree with the others.
    unresolved : ndarray, shape (N,)
        Frames whose tags disagree with no single tag to blame (kept as fitted).
    """

    angles_rad: NDArray[np.float64]
    sd_angle_rad: NDArray[np.float64]
    n_tags: NDArray[np.int64]
    n_cameras: NDArray[np.int64]
    reproj_rms_px: NDArray[np.float64]
    dropped: NDArray[np.bool_]
    unresolved: NDArray[np.bool_]


def fit_segment(cameras: Sequence[Camera], segment: Segment, R_body: NDArray,
                p_body: NDArray, uv: NDArray, *, tag_R: NDArray | None = None,
                corner_sigma_px: float = 0.1) -> SegmentFit:
    """Angles of one segment in N frames, the body's pose held.

    Parameters
    ----------
    cameras : sequence of Camera, length C
    segment : the segment, T tags.
    R_body, p_body : ndarray, shapes (N, 3, 3) and (N, 3)
        The body's pose in each frame (world = the cameras' frame); NaN: no body pose.
    uv : ndarray, shape (C, N, 4 T, 2)
        Detected corners of the segment's tags (``segment.corners()`` order); NaN unseen.
    tag_R : ndarray, shape (N, T, 3, 3) or (N, T, M, 3, 3), optional
        The tags' own fitted world rotations (NaN: none), or M candidates of each (a pose
        and its mirror image): first values of a free hinge, the best-fitting is taken.
    corner_sigma_px : float
        Expected corner noise, the floor of the uncertainty scale.
    """
    n_tags = len(segment.tags)
    seen_tag = np.isfinite(uv[..., 0]).reshape(len(cameras), len(R_body), n_tags, 4).any(
        axis=(0, 3))
    fit = _fit(cameras, segment, R_body, p_body, uv, tag_R, corner_sigma_px)
    dropped = np.zeros((len(R_body), n_tags), dtype=bool)
    todo = np.flatnonzero((fit.reproj_rms_px > DISAGREE_RMS_PX) & (seen_tag.sum(axis=1) >= 2))
    unresolved = np.zeros(len(R_body), dtype=bool)
    if todo.size:
        row, tag = np.nonzero(seen_tag[todo])  # every (frame, tag) to leave out
        without = uv[:, todo[row]].copy()
        for t in range(n_tags):
            without[:, tag == t, 4 * t:4 * t + 4] = np.nan
        sub_R = None if tag_R is None else tag_R[todo[row]]
        fits = _fit(cameras, segment, R_body[todo[row]], p_body[todo[row]], without, sub_R,
                    corner_sigma_px)
        rms = np.full((todo.size, n_tags), np.inf)
        ok = np.isfinite(fits.reproj_rms_px) & np.isfinite(fits.sd_angle_rad)
        rms[row[ok], tag[ok]] = fits.reproj_rms_px[ok]
        order = np.argsort(rms, axis=1)
        best, second = np.take_along_axis(rms, order[:, :2], axis=1).T
        blamed = (best <= DISAGREE_RMS_PX) & (second >= np.maximum(_BLAME_RATIO * best,
                                                                   _BLAME_FLOOR_PX))
        fit_of = np.full((todo.size, n_tags), -1)
        fit_of[row, tag] = np.arange(row.size)
        take = fit_of[blamed, order[blamed, 0]]
        frames = todo[blamed]
        for name in ("angles_rad", "sd_angle_rad", "n_cameras", "reproj_rms_px"):
            getattr(fit, name)[frames] = getattr(fits, name)[take]
        dropped[frames, order[blamed, 0]] = True
        unresolved[todo[~blamed]] = True
    return SegmentFit(fit.angles_rad, fit.sd_angle_rad, seen_tag.sum(axis=1),
                      fit.n_cameras, fit.reproj_rms_px, dropped, unresolved)


def segments_table(body: RigidBody, fits: Sequence[SegmentFit], frames: NDArray,
                   fps: float) -> pd.DataFrame:
    """The ``segments`` table: one row per frame and segment (``body.segments`` order).

    ``fits`` holds each segment's fit of the trial frames ``frames`` (N,), consecutive.
    Angles are unwrapped over the fitted frames (continuous through +-180 deg);
    ``angular_velocity_deg_s`` is the central difference of ``angle_deg`` then the 4-frame
    moving mean, as the kinematics' rates (docs/kinematics.md): NaN next to a gap. Without
    segments the table is empty, with the schema's columns.
    """
    frames = np.asarray(frames, dtype=np.int64)
    parts = []
    for segment, fit in zip(body.segments, fits, strict=True):
        angles = np.full_like(fit.angles_rad, np.nan)
        posed = np.isfinite(fit.angles_rad).all(axis=1)
        angles[posed] = np.unwrap(fit.angles_rad[posed], axis=0)
        angle_deg = np.degrees(angles[:, 1])
        parts.append(pd.DataFrame({
            "frame": frames, "time_s": frames / fps, "segment": segment.name,
            "angle_deg": angle_deg, "lateral_deg": np.degrees(angles[:, 0]),
            "twist_deg": np.degrees(angles[:, 2]),
            "angular_velocity_deg_s": moving_mean(gradient(angle_deg, 1.0 / fps)),
            "n_tags": fit.n_tags, "n_cameras": fit.n_cameras,
            "reproj_rms_px": fit.reproj_rms_px, "sd_angle_deg": np.degrees(fit.sd_angle_rad)}))
    table = pd.concat(parts, ignore_index=True) if parts else empty_segments_table()
    return table[SEGMENTS.names].astype({"frame": "int64", "n_tags": "int64",
                                         "n_cameras": "int64"})


def empty_segments_table() -> pd.DataFrame:
    """A ``segments`` table without rows (a body without segments)."""
    return pd.DataFrame({c.name: pd.Series(dtype=c.dtype) for c in SEGMENTS.columns})


def segment_warnings(body: RigidBody, fits: Sequence[SegmentFit]) -> list[str]:
    """One line per segment on the frames with a tag left out of its fit, one on those
    whose tags disagree with no tag to blame."""
    out = []
    for segment, fit in zip(body.segments, fits, strict=True):
        frames = fit.dropped.any(axis=1)
        if frames.any():
            counts = ", ".join(f"tag {tag.tag_id}: {int(n)}" for tag, n in zip(
                segment.tags, fit.dropped.sum(axis=0), strict=True) if n)
            out.append(f"segment {segment.name}: {int(frames.sum())} frame(s) with a tag whose "
                       f"corners disagree with the others, left out of the segment's fit "
                       f"({counts})")
        if fit.unresolved.any():
            worst = np.nanmax(fit.reproj_rms_px[fit.unresolved])
            out.append(f"segment {segment.name}: {int(fit.unresolved.sum())} frame(s) whose "
                       f"tags disagree with no single tag to blame, kept with their "
                       f"reprojection error (up to {worst:.1f} px)")
    return out


@dataclass(frozen=True)
class _Fit:
    angles_rad: NDArray[np.float64]
    sd_angle_rad: NDArray[np.float64]
    n_cameras: NDArray[np.int64]
    reproj_rms_px: NDArray[np.float64]


def _fit(cameras: Sequence[Camera], segment: Segment, R_body: NDArray, p_body: NDArray,
         uv: NDArray, tag_R: NDArray | None, corner_sigma_px: float) -> _Fit:
    """:func:`fit_segment` without leaving out disagreeing tags."""
    n = len(R_body)
    model = segment.corners()
    free = segment.rotation == "free"
    seen = np.isfinite(uv).all(axis=-1)  # (C, N, K)
    posed = np.isfinite(R_body).all(axis=(1, 2)) & np.isfinite(p_body).all(axis=1)
    todo = np.flatnonzero(posed & seen.any(axis=(0, 2)))
    out = _Fit(np.full((n, 3), np.nan), np.full(n, np.nan), np.zeros(n, dtype=np.int64),
               np.full(n, np.nan))
    if not todo.size:
        return out
    problem = _Problem(cameras, segment.hinge, model, free, R_body[todo], p_body[todo],
                       uv[:, todo], seen[:, todo])
    start = _first_angles(problem, None if tag_R is None else tag_R[todo], segment)
    theta, res, jac = _refine(problem, start)
    n_res = 2 * seen[:, todo].sum(axis=(0, 2))
    cost = np.sum(res.reshape(len(todo), -1) ** 2, axis=1)
    fine = np.isfinite(cost) & np.isfinite(theta).all(axis=1)
    dof = n_res - theta.shape[1]
    sigma2 = np.maximum(np.where(dof > 0, cost / np.maximum(dof, 1), 0.0), corner_sigma_px**2)
    normal = np.einsum("nki,nkj->nij", _rows(jac), _rows(jac))
    cov = sigma2[:, None, None] * _inverse(np.where(fine[:, None, None], normal, 0.0))
    angle = 1 if free else 0
    done = todo[fine]
    out.angles_rad[done] = _principal(theta[fine], free)
    out.sd_angle_rad[done] = np.sqrt(np.clip(cov[fine, angle, angle], 0, None))
    out.n_cameras[done] = seen[:, done].any(axis=2).sum(axis=0)
    out.reproj_rms_px[done] = np.sqrt(cost[fine] / n_res[fine])
    return out


class _Problem:
    """Residuals and Jacobians of the corners of a segment's tags in N frames."""

    def __init__(self, cameras: Sequence[Camera], hinge: NDArray, model: NDArray,
                 free: bool, R_body: NDArray, p_body: NDArray, uv: NDArray, seen: NDArray):
        self.cameras, self.hinge, self.model, self.free = cameras, hinge, model, free
        self.R_body, self.p_body, self.uv, self.seen = R_body, p_body, uv, seen

    def residuals(self, theta: NDArray, rows: NDArray) -> tuple[NDArray, NDArray]:
        """Residuals (n, C, K, 2) and Jacobian (n, C, K, 2, D) of the frames ``rows`` at
        angles ``theta`` (n, D); zero where unseen, NaN for a seen point behind a camera."""
        lateral, angle, twist = _full(theta, self.free).T
        Rz, Ry, Rx = (_rotation(a, axis) for a, axis in ((lateral, "z"), (angle, "y"),
                                                           (twist, "x")))
        R_rel = Rz @ Ry @ Rx
        derivatives = [Rz @ _GENERATORS["y"] @ Ry @ Rx]
        if self.free:
            derivatives = [_GENERATORS["z"] @ R_rel, derivatives[0], R_rel @ _GENERATORS["x"]]
        R_b = self.R_body[rows]
        world = self.p_body[rows, None] + np.einsum(
            "nij,npj->npi", R_b, self.hinge + np.einsum("nij,pj->npi", R_rel, self.model))
        dworld = np.stack([np.einsum("nij,njk,pk->npi", R_b, d, self.model)
                           for d in derivatives], axis=-1)  # (n, K, 3, D)
        n, C = len(rows), len(self.cameras)
        res = np.empty((n, C, len(self.model), 2))
        jac = np.empty((n, C, len(self.model), 2, theta.shape[1]))
        for c, cam in enumerate(self.cameras):
            proj, d = cam.project_with_jacobian(world)
            res[:, c] = proj - np.nan_to_num(self.uv[c, rows])
            jac[:, c] = d @ dworld
        unseen = ~np.swapaxes(self.seen[:, rows], 0, 1)
        res[unseen], jac[unseen] = 0.0, 0.0
        return res, jac

    def cost(self, theta: NDArray, rows: NDArray) -> NDArray:
        res, _ = self.residuals(theta, rows)
        return np.sum(res.reshape(len(rows), -1) ** 2, axis=1)


def _rotation(angle: NDArray, axis: str) -> NDArray:
    zero = np.zeros_like(angle)
    return segment_rotation(*(angle if a == axis else zero for a in "zyx"))


def _full(theta: NDArray, free: bool) -> NDArray:
    """(lateral, angle, twist) (n, 3) of fitted parameters (n, D)."""
    if free:
        return theta
    zero = np.zeros(len(theta))
    return np.column_stack([zero, theta[:, 0], zero])


def _principal(theta: NDArray, free: bool) -> NDArray:
    """(lateral, angle, twist) (n, 3) wrapped to (-pi, pi]; of a free hinge's two triples
    of one rotation, ``(l, a, t)`` and ``(l + pi, pi - a, t + pi)``, the one with the
    smaller lateral and twist (a segment turns mostly about its hinge axis)."""
    full = _full(theta, free)
    if free:
        other = full + np.array([np.pi, 0.0, np.pi])
        other[:, 1] = np.pi - full[:, 1]
        flip = (np.sum(_wrap(other[:, [0, 2]]) ** 2, axis=1)
                < np.sum(_wrap(full[:, [0, 2]]) ** 2, axis=1))
        full = np.where(flip[:, None], other, full)
    return _wrap(full)


def _wrap(a: NDArray) -> NDArray:
    out = a - 2 * np.pi * np.round(a / (2 * np.pi))
    return np.where(out <= -np.pi, out + 2 * np.pi, out)


def _first_angles(problem: _Problem, tag_R: NDArray | None, segment: Segment) -> NDArray:
    """First angles (n, D) of the frames: the best of a 10 deg grid (sagittal) or of the
    seen tags' rotations (free), else those of the nearest frame that has some."""
    n = len(problem.R_body)
    rows = np.arange(n)
    if not problem.free:
        costs = np.stack([problem.cost(np.full((n, 1), a), rows) for a in _GRID], axis=1)
        costs = np.where(np.isfinite(costs), costs, np.inf)
        return _GRID[np.argmin(costs, axis=1)][:, None]
    candidates = [np.zeros((n, 3))]
    if tag_R is not None:
        tag_R = tag_R.reshape(n, len(segment.tags), -1, 3, 3)
        for t, tag in enumerate(segment.tags):
            for m in range(tag_R.shape[2]):
                R_rel = np.swapaxes(problem.R_body, 1, 2) @ tag_R[:, t, m] @ tag.R.T
                candidates.append(np.where(np.isfinite(R_rel).all(axis=(1, 2))[:, None],
                                           _decompose(R_rel), np.nan))
    costs = np.stack([problem.cost(np.nan_to_num(c), rows)
                      + np.where(np.isfinite(c).all(axis=1), 0.0, np.inf)
                      for c in candidates], axis=1)
    costs = np.where(np.isfinite(costs), costs, np.inf)
    best = np.argmin(costs, axis=1)
    start = np.stack(candidates, axis=1)[rows, best]
    has = np.isfinite(costs[rows, best]) & (best > 0)
    known = np.flatnonzero(has)
    if known.size and not has.all():  # from the nearest frame with a tag's rotation
        k = np.searchsorted(known, rows)
        before, after = known[np.maximum(k - 1, 0)], known[np.minimum(k, known.size - 1)]
        nearer = np.where(np.abs(after - rows) < np.abs(before - rows), after, before)
        start[~has] = start[nearer[~has]]
    return start


def _decompose(R: NDArray) -> NDArray:
    """(lateral, angle, twist) (n, 3) of rotations ``Rz(l) Ry(a) Rx(t)`` (n, 3, 3)."""
    angle = np.arcsin(np.clip(-R[:, 2, 0], -1.0, 1.0))
    return np.column_stack([np.arctan2(R[:, 1, 0], R[:, 0, 0]), angle,
                            np.arctan2(R[:, 2, 1], R[:, 2, 2])])


def _refine(problem: _Problem, theta: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """Levenberg-Marquardt from ``theta`` (n, D), every frame on its own, all at once."""
    theta = theta.copy()
    n, D = theta.shape
    rows = np.arange(n)
    res, jac = problem.residuals(theta, rows)
    cost = np.sum(res.reshape(n, -1) ** 2, axis=1)
    A, g = _normal(jac), _gradient(jac, res)
    floor = 2 * problem.seen.sum(axis=(0, 2)) * _RESIDUAL_FLOOR_PX**2
    damping = np.full(n, _DAMPING_START)
    active = np.isfinite(cost) & ~_converged(A, g, cost, floor)
    eye = np.eye(D)
    for _ in range(_MAX_STEPS):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        diagonal = _diagonal(A[idx])
        step = -np.linalg.solve(A[idx] + (damping[idx, None] * diagonal)[:, :, None] * eye,
                                g[idx, :, None])[..., 0]
        res_try, jac_try = problem.residuals(theta[idx] + step, idx)
        cost_try = np.sum(res_try.reshape(idx.size, -1) ** 2, axis=1)
        better = cost_try < cost[idx]  # False for NaN: a point went behind a camera
        take, worse = idx[better], idx[~better]
        theta[take] += step[better]
        cost[take], res[take], jac[take] = cost_try[better], res_try[better], jac_try[better]
        A[take], g[take] = _normal(jac[take]), _gradient(jac[take], res[take])
        damping[take] = np.maximum(damping[take] / 10, _TINY)
        damping[worse] *= 10
        active[take] = ~_converged(A[take], g[take], cost[take], floor[take])
        active[worse[damping[worse] > _DAMPING_MAX]] = False  # no step lowers the cost
    theta[~np.isfinite(cost)] = np.nan
    return theta, res, jac


def _rows(jac: NDArray) -> NDArray:
    return jac.reshape(len(jac), -1, jac.shape[-1])


def _normal(jac: NDArray) -> NDArray:
    rows = _rows(jac)
    return np.einsum("nki,nkj->nij", rows, rows)


def _gradient(jac: NDArray, res: NDArray) -> NDArray:
    rows = _rows(jac)
    return np.einsum("nki,nk->ni", rows, res.reshape(rows.shape[:2]))


def _diagonal(A: NDArray) -> NDArray:
    diagonal = np.diagonal(A, axis1=1, axis2=2)
    return np.maximum(diagonal, _TINY * diagonal.mean(axis=1, keepdims=True))


def _converged(A: NDArray, g: NDArray, cost: NDArray, floor: NDArray) -> NDArray:
    """Frames where a full Gauss-Newton step would gain less than ``_FTOL`` of the cost,
    or the cost is at rounding level (as :mod:`gaptrack.reconstruct.pose`)."""
    regular = A + (_TINY * _diagonal(A))[:, :, None] * np.eye(A.shape[-1])
    decrease = np.einsum("ni,ni->n", g, np.linalg.solve(regular, g[..., None])[..., 0])
    return (decrease <= _FTOL * cost) | (cost <= floor)
