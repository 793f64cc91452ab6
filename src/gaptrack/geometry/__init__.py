"""Shared geometry: the camera model and rotation conventions (see docs/conventions.md)."""

from gaptrack.geometry.camera import Camera
from gaptrack.geometry.rotations import (
    euler_to_matrix,
    matrix_to_euler,
    rotation_about,
)

__all__ = ["Camera", "euler_to_matrix", "matrix_to_euler", "rotation_about"]
