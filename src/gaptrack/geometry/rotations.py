"""Rotation conventions, written down once (docs/conventions.md).

Body and tag frames: x forward (toward the tag's front arrow), y left, z up (out of the
printed face). A pose rotation ``R`` maps body coordinates to world coordinates.

Euler angles are intrinsic z-y'-x'': yaw ``alpha`` about z, then pitch ``beta`` about the
new y axis with **positive pitch = nose up**, then roll ``gamma`` about the new x axis::

    R = Rz(alpha) @ Ry(-beta) @ Rx(gamma)

Written out with ``Ry(-beta)`` (so that the body x axis maps to
``(cos a cos b, sin a cos b, sin b)``, i.e. the nose rises for beta > 0)::

        [ ca*cb  -sa*cg - ca*sb*sg   sa*sg - ca*sb*cg ]
    R = [ sa*cb   ca*cg - sa*sb*sg  -ca*sg - sa*sb*cg ]
        [ sb      cb*sg              cb*cg            ]

Positive roll ``gamma`` rotates the left side (+y) up. All angles are radians.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

_AXES = {"x": 0, "y": 1, "z": 2}


def rotation_about(axis: str, angle: ArrayLike) -> NDArray[np.float64]:
    """Right-handed rotation matrices about a coordinate axis.

    Parameters
    ----------
    axis : {"x", "y", "z"}
    angle : array_like, shape (...)
        Angle in radians.

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    a = np.asarray(angle, dtype=float)
    c, s = np.cos(a), np.sin(a)
    i = _AXES[axis]
    j, k = (i + 1) % 3, (i + 2) % 3
    out = np.zeros((*a.shape, 3, 3))
    out[..., i, i] = 1.0
    out[..., j, j] = c
    out[..., k, k] = c
    out[..., j, k] = -s
    out[..., k, j] = s
    return out


def euler_to_matrix(yaw: ArrayLike, pitch: ArrayLike, roll: ArrayLike) -> NDArray[np.float64]:
    """Body-to-world rotation from yaw, pitch (nose-up positive) and roll, in radians.

    Returns
    -------
    ndarray, shape (..., 3, 3)
        ``Rz(yaw) @ Ry(-pitch) @ Rx(roll)``, broadcast over the inputs.
    """
    return (
        rotation_about("z", yaw) @ rotation_about("y", -np.asarray(pitch, float))
    ) @ rotation_about("x", roll)


def matrix_to_euler(R: ArrayLike) -> tuple[NDArray, NDArray, NDArray]:
    """Inverse of :func:`euler_to_matrix`: (yaw, pitch, roll) in radians.

    Pitch lies in [-pi/2, pi/2]; yaw and roll in (-pi, pi]. At pitch = +-90 degrees
    (gimbal lock) yaw and roll are not separable and roll is reported as 0.

    Parameters
    ----------
    R : array_like, shape (..., 3, 3)
    """
    R = np.asarray(R, dtype=float)
    cos_pitch = np.hypot(R[..., 0, 0], R[..., 1, 0])
    pitch = np.arctan2(R[..., 2, 0], cos_pitch)
    locked = cos_pitch < 1e-9
    yaw = np.where(
        locked, np.arctan2(-R[..., 0, 1], R[..., 1, 1]), np.arctan2(R[..., 1, 0], R[..., 0, 0])
    )
    roll = np.where(locked, 0.0, np.arctan2(R[..., 2, 1], R[..., 2, 2]))
    return yaw, pitch, roll
