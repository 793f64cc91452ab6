"""The conventions of docs/conventions.md, checked end to end."""

from __future__ import annotations

import numpy as np

from gaptrack.geometry import Camera, rotation_about
from gaptrack.synth.render import Quad, Renderer, tag_quad
from gaptrack.tags.codebook import TAG_CORNERS, tag_image
from gaptrack.tags.detect import detect


def _down_camera(width=64, height=48, focal=100.0):
    """Looks down -z from z = 1; image right = +x, image up = +y."""
    return Camera.look_at("c", [0.0, 0.0, 1.0], [0.0, 0.0, 0.0], width=width, height=height,
                          focal_px=focal, up=(0.0, 1.0, 0.0))


def test_pixel_centres_are_integers_and_origin_is_top_left():
    """A quad whose image spans u, v in [-0.5, 9.5] fills exactly pixels 0..9."""
    cam = _down_camera()
    corners_px = np.array([[-0.5, -0.5], [9.5, -0.5], [9.5, 9.5], [-0.5, 9.5]])
    rays = cam.pixels_to_rays(corners_px)
    world = np.column_stack([rays, np.ones(4)]) @ cam.R  # camera frame -> world, z_cam = 1
    world = world + cam.centre
    origin, u_end, _, v_end = world
    quad = Quad(origin, u_end - origin, v_end - origin, np.ones((1, 1)), 1.0)
    image = Renderer(cam, [quad], supersample=4).static_image
    np.testing.assert_allclose(image[:10, :10], 1.0, atol=1e-6)
    np.testing.assert_allclose(image[10, :], 0.0, atol=1e-6)
    np.testing.assert_allclose(image[:, 10], 0.0, atol=1e-6)


def test_tag_frame_corner_order_and_front():
    """A (nearly) upright tag seen from above: corner 0 top-left, front toward +u (tag +x).

    Turned by 3 degrees: edges exactly along the pixel rows are where a regular
    supersampling grid quantises coverage (docs/studio.md).
    """
    cam = _down_camera(width=400, height=400, focal=2000.0)
    R = rotation_about("z", np.radians(3.0))
    quad = tag_quad(2615, 0.05, R, [0.0, 0.0, 0.0])
    image = (255 * Renderer(cam, [quad], supersample=3, ambient_background=0.8)
             .static_image).astype(np.uint8)
    (det,) = detect(image)
    expected = cam.project(0.05 * TAG_CORNERS @ R.T)
    np.testing.assert_allclose(det.corners, expected, atol=0.05)
    assert det.corners[0, 0] < det.corners[1, 0] and det.corners[0, 1] < det.corners[3, 1]
    np.testing.assert_allclose(det.front_direction, [np.cos(0.0524), -np.sin(0.0524)],
                               atol=1e-3)


def test_front_edge_carries_the_reversed_check_column():
    from gaptrack.tags.codebook import encode

    cells = tag_image(2615)
    np.testing.assert_array_equal(cells[2:7, 6], encode(2615)[4])
