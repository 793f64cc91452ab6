"""6-DoF poses of tags and of rigid bodies carrying tags, from calibrated cameras.

A rigid object is a set of model points in its own frame (a tag: its four outer corners
``s * TAG_CORNERS``, docs/conventions.md; a body: the corners of all its tags placed in
the body frame). With two or more cameras the seen points are triangulated and the model
is fitted to them (Kabsch) for a first pose; with one camera the first pose comes from
OpenCV's square-planar PnP (IPPE) on one tag. The pose is then refined by minimising the
reprojection error of all points in all cameras jointly, through each camera's full lens
model, with ``scipy.optimize.least_squares``.

Uncertainty is the Gauss-Newton covariance ``sigma^2 (J^T J)^-1`` at the optimum, with
``sigma`` the larger of the fitted residual scale and the expected corner noise
``corner_sigma_px`` (with few residuals the fitted scale alone is unreliable). It is
reported as standard deviations of position (m) and of yaw, pitch and roll (rad).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from gaptrack.errors import GeometryError
from gaptrack.geometry.camera import Camera
from gaptrack.geometry.rotations import matrix_to_euler
from gaptrack.reconstruct.triangulate import triangulate
from gaptrack.tags.codebook import TAG_CORNERS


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
    """

    R: NDArray[np.float64]
    p: NDArray[np.float64]
    n_cameras: int
    reproj_rms_px: float
    sd_position_m: NDArray[np.float64]
    sd_angles_rad: NDArray[np.float64]
    single_camera: bool

    @property
    def euler(self) -> tuple[float, float, float]:
        """(yaw, pitch, roll) in radians."""
        yaw, pitch, roll = matrix_to_euler(self.R)
        return float(yaw), float(pitch), float(roll)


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


def _kabsch(model: NDArray, points: NDArray) -> tuple[NDArray, NDArray]:
    """Rotation and translation that best map ``model`` (N, 3) onto ``points`` (N, 3)."""
    mc, pc = model.mean(0), points.mean(0)
    H = (model - mc).T @ (points - pc)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, pc - R @ mc


def _pnp_square(camera: Camera, model: NDArray, uv: NDArray) -> tuple[NDArray, NDArray]:
    """Pose of a square (its 4 model corners, any placement) from one camera (IPPE)."""
    centre = model.mean(0)
    frame, _ = _kabsch(TAG_CORNERS, (model - centre) / np.linalg.norm(model[1] - model[0]))
    local = (model - centre) @ frame  # the square in its own frame, z = 0
    ok, rvec, tvec = cv2.solvePnP(local, uv, camera.K, camera.dist,
                                  flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if not ok:
        raise GeometryError("PnP failed for a single-camera pose")
    R_sq = camera.R.T @ cv2.Rodrigues(rvec)[0]
    p_sq = camera.R.T @ (tvec.ravel() - camera.t)
    R = R_sq @ frame.T
    return R, p_sq - R @ centre


def estimate_pose(cameras: Mapping[str, Camera], sightings: Sequence[Sighting], *,
                  corner_sigma_px: float = 0.1,
                  initial: tuple[NDArray, NDArray] | None = None,
                  refine: bool = True) -> TagPose:
    """Pose of a rigid object from its model points seen in one or more cameras.

    Parameters
    ----------
    cameras : mapping of name to Camera
    sightings : sequence of Sighting
        At least one; points are matched by their model coordinates across cameras for
        the first pose, so several cameras' sightings of one point must repeat its model
        coordinates exactly (they do when they come from one tag definition). A single
        camera needs a whole tag (4 corners in model order).
    corner_sigma_px : float
        Expected corner noise, the floor of the uncertainty scale.
    initial : (R, p), optional
        A starting pose (e.g. from a tag already fitted to the same corners); default:
        triangulation and a rigid fit, or PnP for one camera.
    refine : bool
        False when ``initial`` is already the optimum (the same points fitted in another
        model frame): only its residuals and uncertainty are computed.
    """
    missing = sorted({s.camera for s in sightings if s.camera not in cameras})
    if missing:
        raise GeometryError(f"no calibration for camera(s) {', '.join(missing)}")
    if not sightings:
        raise GeometryError("a pose needs points seen by at least one camera")
    names = sorted({s.camera for s in sightings})
    R0, p0 = _initial_pose(cameras, sightings, names) if initial is None else initial
    # one block of model points and observations per camera: one projection call each
    blocks = [(cameras[n],
               np.vstack([np.asarray(s.model, float) for s in sightings if s.camera == n]),
               np.vstack([np.asarray(s.uv, float) for s in sightings if s.camera == n]))
              for n in names]
    scale = max(float(np.ptp(np.vstack([b[1] for b in blocks]), axis=0).max()), 1e-6)

    def stacked(x: NDArray) -> NDArray:
        """Residuals (k, n) of k parameter vectors (k, 6) at once."""
        R = R0 @ Rotation.from_rotvec(x[:, :3]).as_matrix()  # (k, 3, 3)
        p = p0 + x[:, 3:]
        return np.concatenate([
            (cam.project(np.einsum("kij,pj->kpi", R, m) + p[:, None]) - obs).reshape(len(x), -1)
            for cam, m, obs in blocks], axis=1)

    step = np.sqrt(np.finfo(float).eps)  # scipy's forward-difference step at x = 0

    def jacobian(x: NDArray) -> NDArray:
        """Forward differences, all six columns in one vectorised evaluation."""
        res = stacked(x + np.vstack([np.zeros(6), step * np.eye(6)]))
        return ((res[1:] - res[0]) / step).T

    if refine:
        fit = least_squares(lambda x: stacked(x[None])[0], np.zeros(6), jac=jacobian,
                            method="lm", x_scale=np.r_[[0.01] * 3, [scale] * 3])
        x, res, jac = fit.x, fit.fun, fit.jac
    else:
        x = np.zeros(6)
        res, jac = stacked(x[None])[0], jacobian(x)
    R = R0 @ Rotation.from_rotvec(x[:3]).as_matrix()
    p = p0 + x[3:]
    dof = res.size - 6
    sigma2 = max(float(res @ res) / dof if dof > 0 else 0.0, corner_sigma_px**2)
    try:
        cov = sigma2 * np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        cov = np.full((6, 6), np.inf)
    return TagPose(R, p, len(names), float(np.sqrt(np.mean(res**2))),
                   np.sqrt(np.clip(np.diag(cov)[3:], 0, None)), _euler_sd(R, cov[:3, :3]),
                   len(names) == 1)


def _initial_pose(cameras, sightings, names) -> tuple[NDArray, NDArray]:
    if len(names) >= 2:
        keys = {}
        for s in sightings:
            for m in np.asarray(s.model, float):
                keys.setdefault(m.tobytes(), m)
        index = {k: i for i, k in enumerate(keys)}
        uv = np.full((len(names), len(keys), 2), np.nan)
        for s in sightings:
            c = names.index(s.camera)
            for m, obs in zip(np.asarray(s.model, float), np.asarray(s.uv, float),
                              strict=True):
                uv[c, index[m.tobytes()]] = obs
        points = triangulate([cameras[n] for n in names], uv)
        ok = np.isfinite(points).all(axis=1)
        if ok.sum() >= 3:
            return _kabsch(np.array(list(keys.values()))[ok], points[ok])
    whole = [s for s in sightings if len(s.model) >= 4]
    if not whole:
        raise GeometryError("too few points for a first pose: need a whole tag in one "
                            "camera or three points seen by two cameras")
    best = max(whole, key=lambda s: len(s.model))
    return _pnp_square(cameras[best.camera], np.asarray(best.model[:4], float),
                       np.asarray(best.uv[:4], float))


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
    """Propagate a local rotation-vector covariance to yaw/pitch/roll standard deviations."""
    base = np.array(matrix_to_euler(R))  # (3,)
    moved = np.array(matrix_to_euler(R @ _EULER_STEPS))  # (3 angles, 3 steps)
    J = np.angle(np.exp(1j * (moved - base[:, None]))) / _EULER_STEP
    return np.sqrt(np.clip(np.diag(J @ cov_rotvec @ J.T), 0, None))
