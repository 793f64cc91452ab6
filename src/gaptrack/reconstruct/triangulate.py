"""Linear multi-camera triangulation with lens distortion handled exactly.

Image points are first undistorted to normalised coordinates with each camera's own
model, then every camera that sees a point adds two rows to a homogeneous linear system
``A X = 0`` (the DLT triangulation), solved by SVD. Rows are scaled by the focal length
so that residuals are in pixels.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gaptrack.errors import GeometryError
from gaptrack.geometry.camera import Camera


def triangulate(cameras: Sequence[Camera], uv: ArrayLike) -> NDArray[np.float64]:
    """3-D points from their pixels in several cameras.

    Parameters
    ----------
    cameras : sequence of Camera, length C
    uv : array_like, shape (C, N, 2)
        Pixel coordinates; NaN where a camera does not see a point.

    Returns
    -------
    ndarray, shape (N, 3)
        World points; NaN where fewer than two cameras see a point.
    """
    uv = np.asarray(uv, dtype=float)
    if uv.ndim != 3 or uv.shape[0] != len(cameras) or uv.shape[2] != 2:
        raise GeometryError(f"uv must have shape ({len(cameras)}, N, 2), got {uv.shape}")
    n_cams, n_points = uv.shape[:2]
    rows = np.zeros((n_points, 2 * n_cams, 4))
    for c, cam in enumerate(cameras):
        seen = np.all(np.isfinite(uv[c]), axis=1)
        xy = np.full((n_points, 2), np.nan)
        if seen.any():
            xy[seen] = cam.pixels_to_rays(uv[c, seen])
        P = np.hstack([cam.R, cam.t[:, None]]) * cam.K[0, 0]
        r_u = xy[:, :1] * P[2] - P[0]
        r_v = xy[:, 1:] * P[2] - P[1]
        rows[:, 2 * c] = np.where(seen[:, None], r_u, 0.0)
        rows[:, 2 * c + 1] = np.where(seen[:, None], r_v, 0.0)
    n_seen = np.all(np.isfinite(uv), axis=2).sum(axis=0)
    _, _, vt = np.linalg.svd(rows)
    X = vt[:, -1]
    with np.errstate(divide="ignore", invalid="ignore"):
        points = X[:, :3] / X[:, 3:]
    points[n_seen < 2] = np.nan
    return points
