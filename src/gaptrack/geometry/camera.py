"""Pinhole camera with Bouguet/OpenCV lens distortion.

Conventions (docs/conventions.md): image origin at the top-left corner of the image,
``u`` to the right, ``v`` down, pixel *centres* at integer coordinates (the centre of the
top-left pixel is (0, 0)); this is OpenCV's convention. ``R``, ``t`` map world to camera
coordinates, ``X_cam = R @ X_world + t``; the camera looks along its +z axis, x right,
y down in the image. Distortion coefficients are ``(k1, k2, p1, p2, k3)`` applied to
normalised coordinates exactly as ``cv2.projectPoints`` does.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from gaptrack.errors import GeometryError


def _as_points(points: ArrayLike, dim: int) -> NDArray[np.float64]:
    arr = np.asarray(points, dtype=float)
    if arr.shape[-1] != dim:
        raise GeometryError(f"expected points of shape (..., {dim}), got {arr.shape}")
    return arr


def distort_normalized(xy: ArrayLike, dist: ArrayLike) -> NDArray[np.float64]:
    """Apply (k1, k2, p1, p2, k3) distortion to normalised image coordinates, shape (..., 2)."""
    xy = _as_points(xy, 2)
    k1, k2, p1, p2, k3 = np.asarray(dist, dtype=float)
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return np.stack([xd, yd], axis=-1)


_ZERO3 = np.zeros(3)


@dataclass(frozen=True, eq=False)
class Camera:
    """A calibrated camera.

    Attributes
    ----------
    name : str
    K : ndarray, shape (3, 3)
        Intrinsic matrix (pixels).
    dist : ndarray, shape (5,)
        Distortion ``(k1, k2, p1, p2, k3)``.
    R : ndarray, shape (3, 3)
        World-to-camera rotation.
    t : ndarray, shape (3,)
        World-to-camera translation (metres).
    width, height : int
        Image size in pixels.
    """

    name: str
    K: NDArray[np.float64]
    dist: NDArray[np.float64]
    R: NDArray[np.float64]
    t: NDArray[np.float64]
    width: int
    height: int
    _k_inv: NDArray[np.float64] = field(init=False, repr=False)
    _k_no_skew: NDArray[np.float64] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        for name, shape in (("K", (3, 3)), ("dist", (5,)), ("R", (3, 3)), ("t", (3,))):
            value = np.asarray(getattr(self, name), dtype=float)
            if value.shape != shape:
                raise GeometryError(f"camera {self.name!r}: {name} must have shape {shape}")
            object.__setattr__(self, name, value)
        if not np.allclose(self.R @ self.R.T, np.eye(3), atol=1e-9):
            raise GeometryError(f"camera {self.name!r}: R is not a rotation matrix")
        object.__setattr__(self, "_k_inv", np.linalg.inv(self.K))
        k_no_skew = self.K.copy()
        k_no_skew[0, 1] = 0.0
        object.__setattr__(self, "_k_no_skew", k_no_skew)

    @classmethod
    def look_at(
        cls,
        name: str,
        position: ArrayLike,
        target: ArrayLike,
        *,
        width: int,
        height: int,
        focal_px: float,
        up: ArrayLike = (0.0, 0.0, 1.0),
        dist: ArrayLike = (0.0, 0.0, 0.0, 0.0, 0.0),
        principal_point: ArrayLike | None = None,
    ) -> Camera:
        """Camera at ``position`` looking at ``target``, image "up" toward world ``up``."""
        position = np.asarray(position, dtype=float)
        forward = np.asarray(target, dtype=float) - position
        forward /= np.linalg.norm(forward)
        up = np.asarray(up, dtype=float)
        right = np.cross(forward, up)
        if np.linalg.norm(right) < 1e-9:
            raise GeometryError(f"camera {name!r}: 'up' is parallel to the viewing direction")
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        R = np.stack([right, down, forward])
        if principal_point is None:
            principal_point = ((width - 1) / 2.0, (height - 1) / 2.0)
        cx, cy = principal_point
        K = np.array([[focal_px, 0.0, cx], [0.0, focal_px, cy], [0.0, 0.0, 1.0]])
        return cls(name, K, np.asarray(dist, float), R, -R @ position, width, height)

    @property
    def centre(self) -> NDArray[np.float64]:
        """Camera centre in world coordinates, shape (3,)."""
        return -self.R.T @ self.t

    @property
    def projection_matrix(self) -> NDArray[np.float64]:
        """3x4 matrix ``K [R | t]`` (ignores distortion)."""
        return self.K @ np.hstack([self.R, self.t[:, None]])

    def to_camera(self, points_world: ArrayLike) -> NDArray[np.float64]:
        """World points (..., 3) to camera coordinates (..., 3)."""
        return _as_points(points_world, 3) @ self.R.T + self.t

    def project(self, points_world: ArrayLike) -> NDArray[np.float64]:
        """Project world points (..., 3) to distorted pixel coordinates (..., 2).

        Points behind the camera give NaN. The lens model is OpenCV's (``projectPoints``,
        called on camera-frame points so no rotation round trip enters), plus the skew
        ``K[0, 1]``, which OpenCV ignores.
        """
        xc = self.to_camera(points_world)
        return self._pixels(xc)[0].reshape(*xc.shape[:-1], 2)

    def project_with_jacobian(self, points_world: ArrayLike
                              ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Pixels of world points (..., 3), as :meth:`project`, and their derivatives.

        Returns
        -------
        uv : ndarray, shape (..., 2)
            NaN for points behind the camera.
        duv_dX : ndarray, shape (..., 2, 3)
            Derivative of ``(u, v)`` with respect to the world point, exact for the full
            lens model (OpenCV's analytic Jacobian).
        """
        xc = self.to_camera(points_world)
        uv, duv_dxc = self._pixels(xc)
        shape = xc.shape[:-1]
        return uv.reshape(*shape, 2), (duv_dxc @ self.R).reshape(*shape, 2, 3)

    def _pixels(self, xc: NDArray[np.float64]
                ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Pixels (M, 2) of camera-frame points (..., 3), NaN behind the camera, and their
        derivatives by the camera-frame point (M, 2, 3)."""
        flat = np.ascontiguousarray(xc.reshape(-1, 1, 3))
        uv, jac = cv2.projectPoints(flat, _ZERO3, _ZERO3, self._k_no_skew, self.dist)
        uv = uv.reshape(-1, 2)
        # rows alternate u, v of each point; columns 3:6 are d/d tvec = d/d X_camera
        duv_dxc = jac[:, 3:6].reshape(-1, 2, 3)
        if self.K[0, 1] != 0.0:
            shear = self.K[0, 1] / self.K[1, 1]
            uv[:, 0] += shear * (uv[:, 1] - self.K[1, 2])
            duv_dxc[:, 0] += shear * duv_dxc[:, 1]
        uv[flat[:, 0, 2] <= 0] = np.nan
        return uv, duv_dxc

    def normalized_to_pixels(self, xy: ArrayLike) -> NDArray[np.float64]:
        """Distorted normalised coordinates (..., 2) to pixels (..., 2)."""
        xy = _as_points(xy, 2)
        K = self.K
        u = K[0, 0] * xy[..., 0] + K[0, 1] * xy[..., 1] + K[0, 2]
        v = K[1, 1] * xy[..., 1] + K[1, 2]
        return np.stack([u, v], axis=-1)

    def pixels_to_rays(self, uv: ArrayLike) -> NDArray[np.float64]:
        """Undistorted normalised coordinates (..., 2) of pixels (..., 2).

        Inverts the distortion iteratively (OpenCV) to better than 1e-10 in normalised
        coordinates, i.e. ~1e-7 px for typical focal lengths.
        """
        uv = _as_points(uv, 2)
        flat = np.ascontiguousarray(uv.reshape(-1, 1, 2), dtype=np.float64)
        if not np.any(self.dist):
            homog = np.concatenate([flat[:, 0], np.ones((flat.shape[0], 1))], axis=1)
            out = (homog @ self._k_inv.T)[:, :2]
        else:
            criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
            out = cv2.undistortPoints(flat, self.K, self.dist, R=None, P=None,
                                      criteria=criteria)[:, 0]
        return out.reshape(uv.shape)
