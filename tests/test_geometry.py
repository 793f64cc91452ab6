"""Camera model and rotation conventions (docs/conventions.md)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gaptrack.errors import GeometryError
from gaptrack.geometry import Camera, euler_to_matrix, matrix_to_euler

angles = st.floats(-3.1, 3.1)
pitches = st.floats(-1.55, 1.55)


@given(angles, pitches, angles)
def test_euler_round_trip(yaw, pitch, roll):
    R = euler_to_matrix(yaw, pitch, roll)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    back = matrix_to_euler(R)
    np.testing.assert_allclose(euler_to_matrix(*back), R, atol=1e-9)
    np.testing.assert_allclose(back, (yaw, pitch, roll), atol=1e-7)


def test_pitch_positive_is_nose_up_and_roll_positive_lifts_left():
    nose = euler_to_matrix(0.0, np.radians(30), 0.0) @ [1.0, 0.0, 0.0]
    assert nose[2] > 0 and nose[0] > 0
    left = euler_to_matrix(0.0, 0.0, np.radians(30)) @ [0.0, 1.0, 0.0]
    assert left[2] > 0
    heading = euler_to_matrix(np.radians(90), 0.0, 0.0) @ [1.0, 0.0, 0.0]
    np.testing.assert_allclose(heading, [0.0, 1.0, 0.0], atol=1e-12)


def test_documented_matrix_formula():
    a, b, g = 0.3, -0.4, 0.5
    ca, sa, cb, sb, cg, sg = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(g), np.sin(g)
    expected = np.array([
        [ca * cb, -sa * cg - ca * sb * sg, sa * sg - ca * sb * cg],
        [sa * cb, ca * cg - sa * sb * sg, -ca * sg - sa * sb * cg],
        [sb, cb * sg, cb * cg],
    ])
    np.testing.assert_allclose(euler_to_matrix(a, b, g), expected, atol=1e-15)


@settings(max_examples=30)
@given(angles, pitches, angles, angles, pitches, angles)
def test_pose_survives_world_frame_change(y1, p1, r1, y2, p2, r2):
    """Composing a pose with a world change and undoing it gives the pose back."""
    body = euler_to_matrix(y1, p1, r1)
    world = euler_to_matrix(y2, p2, r2)
    moved = world @ body
    np.testing.assert_allclose(world.T @ moved, body, atol=1e-12)


def _camera(dist=(0.12, -0.05, 0.001, -0.002, 0.01)):
    return Camera.look_at("c", [0.1, -0.3, 0.5], [0, 0, 0], width=1280, height=1024,
                          focal_px=2000.0, dist=dist)


def test_projection_matches_opencv():
    cam = _camera()
    pts = np.random.default_rng(1).uniform(-0.05, 0.05, (100, 3))
    ref, _ = cv2.projectPoints(pts, cv2.Rodrigues(cam.R)[0], cam.t, cam.K, cam.dist)
    np.testing.assert_allclose(cam.project(pts), ref[:, 0], atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-0.3, 0.3), min_size=5, max_size=5), st.floats(-5.0, 5.0),
       st.integers(0, 2**31 - 1))
def test_projection_is_the_documented_lens_model_with_skew(dist, skew, seed):
    """``Camera.project`` (OpenCV inside) equals the model written out in numpy
    (``distort_normalized``, then K with its skew), for any distortion and skew."""
    from gaptrack.geometry.camera import distort_normalized

    base = _camera(dist=dist)
    K = base.K.copy()
    K[0, 1] = skew
    cam = Camera("c", K, base.dist, base.R, base.t, base.width, base.height)
    pts = np.random.default_rng(seed).uniform(-0.05, 0.05, (20, 3))
    xc = cam.to_camera(pts)
    expected = cam.normalized_to_pixels(distort_normalized(xc[:, :2] / xc[:, 2:], cam.dist))
    np.testing.assert_allclose(cam.project(pts), expected, rtol=0, atol=1e-7)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-0.3, 0.3), min_size=5, max_size=5), st.floats(-5.0, 5.0),
       st.integers(0, 2**31 - 1))
def test_projection_jacobian_is_the_derivative_of_the_projection(dist, skew, seed):
    """``project_with_jacobian`` gives ``project``'s pixels and, for any distortion and
    skew, their derivatives by the world point (central differences agree)."""
    base = _camera(dist=dist)
    K = base.K.copy()
    K[0, 1] = skew
    cam = Camera("c", K, base.dist, base.R, base.t, base.width, base.height)
    pts = np.random.default_rng(seed).uniform(-0.05, 0.05, (2, 5, 3))
    uv, duv = cam.project_with_jacobian(pts)
    assert uv.shape == (2, 5, 2) and duv.shape == (2, 5, 2, 3)
    np.testing.assert_allclose(uv, cam.project(pts), rtol=0, atol=1e-9)
    h = 1e-6
    numeric = np.stack([(cam.project(pts + h * e) - cam.project(pts - h * e)) / (2 * h)
                        for e in np.eye(3)], axis=-1)
    np.testing.assert_allclose(duv, numeric, rtol=1e-5, atol=1e-3)


def test_pixel_centre_convention():
    """A point on the optical axis projects onto the principal point, (W-1)/2, (H-1)/2."""
    cam = _camera(dist=(0, 0, 0, 0, 0))
    axis_point = cam.centre + 0.5 * cam.R[2]
    np.testing.assert_allclose(cam.project(axis_point), [639.5, 511.5], atol=1e-9)


def test_rays_invert_projection_with_distortion():
    cam = _camera()
    pts = np.random.default_rng(2).uniform(-0.05, 0.05, (100, 3))
    xc = cam.to_camera(pts)
    rays = cam.pixels_to_rays(cam.project(pts))
    np.testing.assert_allclose(rays, xc[:, :2] / xc[:, 2:], atol=1e-10)


def test_camera_centre_and_behind():
    cam = _camera()
    np.testing.assert_allclose(cam.centre, [0.1, -0.3, 0.5], atol=1e-12)
    behind = cam.centre - 0.2 * cam.R[2]
    assert np.isnan(cam.project(behind)).all()
    assert np.isnan(cam.project_with_jacobian(behind)[0]).all()


def test_invalid_cameras():
    with pytest.raises(GeometryError):
        Camera("x", np.eye(3), np.zeros(5), np.eye(3) * 2, np.zeros(3), 10, 10)
    with pytest.raises(GeometryError):
        Camera("x", np.eye(2), np.zeros(5), np.eye(3), np.zeros(3), 10, 10)
    with pytest.raises(GeometryError):
        Camera.look_at("x", [0, 0, 1], [0, 0, 0], width=10, height=10, focal_px=10, up=(0, 0, 1))
