"""6-DoF pose of a square tag from one or more calibrated cameras.

The tag is a known square of side ``s`` (docs/conventions.md: corners in the tag frame at
``s * TAG_CORNERS``). With two or more cameras the corners are triangulated and the tag
model is fitted to them (Kabsch) for a first pose; with one camera the first pose comes
from OpenCV's square-planar PnP (IPPE). The pose is then refined by minimising the
reprojection error of all corners in all cameras jointly, through each camera's full
lens model, with ``scipy.optimize.least_squares``.

Uncertainty is the Gauss-Newton covariance ``sigma^2 (J^T J)^-1`` at the optimum, with
``sigma`` the larger of the fitted residual scale and the expected corner noise
``corner_sigma_px`` (with few residuals the fitted scale alone is unreliable). It is
reported as standard deviations of position (m) and of yaw, pitch and roll (rad).
"""

from __future__ import annotations

from collections.abc import Mapping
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
    """A refined tag pose, ``X_world = R @ X_tag + p``.

    Attributes
    ----------
    R : ndarray, shape (3, 3)
    p : ndarray, shape (3,)
        Tag centre (m).
    n_cameras : int
        Cameras that contributed corners.
    reproj_rms_px : float
        RMS reprojection error over all corner coordinates (px).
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


def _kabsch(model: NDArray, points: NDArray) -> tuple[NDArray, NDArray]:
    """Rotation and translation that best map ``model`` (N, 3) onto ``points`` (N, 3)."""
    mc, pc = model.mean(0), points.mean(0)
    H = (model - mc).T @ (points - pc)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, pc - R @ mc


def _pnp(camera: Camera, model: NDArray, uv: NDArray) -> tuple[NDArray, NDArray]:
    ok, rvec, tvec = cv2.solvePnP(model, uv, camera.K, camera.dist,
                                  flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if not ok:
        raise GeometryError("PnP failed for a single-camera tag pose")
    R_cam = cv2.Rodrigues(rvec)[0]
    # tag -> camera, then camera -> world
    R = camera.R.T @ R_cam
    return R, camera.R.T @ (tvec.ravel() - camera.t)


def estimate_tag_pose(
    cameras: Mapping[str, Camera],
    corners: Mapping[str, ArrayLike],
    size_m: float,
    *,
    corner_sigma_px: float = 0.1,
) -> TagPose:
    """Pose of one tag from its corners seen in one or more cameras.

    Parameters
    ----------
    cameras : mapping of name to Camera
    corners : mapping of camera name to array_like, shape (4, 2)
        Detected outer corners (px), docs/conventions.md order; at least one camera.
    size_m : float
        Side of the tag's outer black square.
    corner_sigma_px : float
        Expected corner noise, the floor of the uncertainty scale.

    Returns
    -------
    TagPose
    """
    names = [n for n in corners if n in cameras]
    missing = [n for n in corners if n not in cameras]
    if missing:
        raise GeometryError(f"no calibration for camera(s) {', '.join(missing)}")
    if not names:
        raise GeometryError("a tag pose needs corners from at least one camera")
    if not size_m > 0:
        raise GeometryError("tag size must be positive")
    model = size_m * TAG_CORNERS
    cams = [cameras[n] for n in names]
    uv = np.stack([np.asarray(corners[n], dtype=float).reshape(4, 2) for n in names])
    if len(cams) >= 2:
        R0, p0 = _kabsch(model, triangulate(cams, uv))
    else:
        R0, p0 = _pnp(cams[0], model, uv[0])

    def residuals(x: NDArray) -> NDArray:
        R = R0 @ Rotation.from_rotvec(x[:3]).as_matrix()
        world = (model @ R.T) + (p0 + x[3:])
        return np.concatenate([(cam.project(world) - obs).ravel()
                               for cam, obs in zip(cams, uv, strict=True)])

    fit = least_squares(residuals, np.zeros(6), method="lm", x_scale=np.r_[[0.01] * 3,
                                                                          [size_m] * 3])
    R = R0 @ Rotation.from_rotvec(fit.x[:3]).as_matrix()
    p = p0 + fit.x[3:]
    res = fit.fun
    dof = res.size - 6
    sigma2 = max(float(res @ res) / dof if dof > 0 else 0.0, corner_sigma_px**2)
    try:
        cov = sigma2 * np.linalg.inv(fit.jac.T @ fit.jac)
    except np.linalg.LinAlgError:
        cov = np.full((6, 6), np.inf)
    sd_angles = _euler_sd(R, cov[:3, :3])
    return TagPose(R, p, len(cams), float(np.sqrt(np.mean(res**2))),
                   np.sqrt(np.clip(np.diag(cov)[3:], 0, None)), sd_angles, len(cams) == 1)


def _euler_sd(R: NDArray, cov_rotvec: NDArray, eps: float = 1e-6) -> NDArray:
    """Propagate a local rotation-vector covariance to yaw/pitch/roll standard deviations."""
    base = np.array(matrix_to_euler(R))
    J = np.empty((3, 3))
    for k in range(3):
        delta = np.zeros(3)
        delta[k] = eps
        moved = np.array(matrix_to_euler(R @ Rotation.from_rotvec(delta).as_matrix()))
        J[:, k] = (np.angle(np.exp(1j * (moved - base)))) / eps
    return np.sqrt(np.clip(np.diag(J @ cov_rotvec @ J.T), 0, None))
