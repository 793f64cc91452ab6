"""Tests of the synthetic studio's inverse-mapping renderer against exact ground truth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import gaptrack.synth.render as render_module
from gaptrack.errors import GeometryError, InputError
from gaptrack.geometry import Camera, euler_to_matrix
from gaptrack.geometry.camera import distort_normalized
from gaptrack.synth.render import (
    Quad,
    Renderer,
    _RayMap,
    box_quads,
    finish,
    tag_quad,
    undistort_normalized,
    vignetting_field,
)
from gaptrack.tags.codebook import tag_image

DIST = (0.1, 0.01, 0.001, -0.0005, 0.0)


def _camera(width: int = 160, height: int = 120, focal: float = 150.0, dist=DIST) -> Camera:
    return Camera.look_at(
        "test", [0.0, 0.0, 0.5], [0.0, 0.0, 0.0], width=width, height=height,
        focal_px=focal, up=(1.0, 0.0, 0.0), dist=dist,
    )


def _flat(albedo: float) -> np.ndarray:
    return np.full((1, 1), albedo)


def _reference(
    camera: Camera, quads: list[Quad], background: float
) -> tuple[np.ndarray, np.ndarray]:
    """Independent float64 ray caster at pixel centres: (image, ambiguous-pixel mask)."""
    v, u = np.mgrid[0 : camera.height, 0 : camera.width]
    xy = camera.pixels_to_rays(np.stack([u, v], axis=-1).reshape(-1, 2).astype(float))
    rays = np.c_[xy, np.ones(len(xy))] @ camera.R  # world directions, camera z = 1
    centre = camera.centre
    best = np.full(len(xy), np.inf)
    image = np.full(len(xy), background)
    ambiguous = np.zeros(len(xy), bool)
    tol = 1e-4
    for quad in quads:
        if not quad.two_sided and quad.front_normal @ (centre - quad.origin) <= 0:
            continue
        axes = [np.broadcast_to(axis, rays.shape) for axis in (quad.axis_u, quad.axis_v)]
        system = np.stack([*axes, -rays], axis=-1)
        rhs = np.broadcast_to(centre - quad.origin, rays.shape)[..., None]
        a, b, lam = np.linalg.solve(system, rhs)[..., 0].T
        rows, cols = quad.texture.shape
        near_line = np.minimum(np.abs(a * cols - np.rint(a * cols)) / cols,
                               np.abs(b * rows - np.rint(b * rows)) / rows) < tol
        on_quad = (a >= -tol) & (a <= 1 + tol) & (b >= -tol) & (b <= 1 + tol) & (lam > 0)
        ambiguous |= near_line & on_quad
        hit = (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1) & (lam > 0)
        ambiguous |= hit & (np.abs(lam - best) < 1e-6)
        win = hit & (lam < best)
        best[win] = lam[win]
        i = np.minimum((b[win] * rows).astype(int), rows - 1)
        j = np.minimum((a[win] * cols).astype(int), cols - 1)
        image[win] = quad.texture[i, j] * quad.shade
    shape = (camera.height, camera.width)
    return image.reshape(shape), ambiguous.reshape(shape)


def _scene() -> tuple[list[Quad], list[Quad]]:
    rng = np.random.default_rng(3)
    R_tilt = euler_to_matrix(0.3, 0.0, np.deg2rad(40.0))
    static = [
        Quad([-0.6, -0.6, -0.1], [0.0, 1.2, 0.0], [1.2, 0.0, 0.0], rng.uniform(0, 1, (7, 9)), 0.8),
        # Wall crossing the camera plane (z = 0.5): partly behind the camera.
        Quad([-0.3, 0.12, -0.1], [0.6, 0.0, 0.0], [0.0, 0.0, 1.2], rng.uniform(0, 1, (3, 4))),
        # Entirely behind the camera.
        Quad([-0.1, -0.1, 0.8], [0.2, 0.0, 0.0], [0.0, 0.2, 0.0], _flat(1.0)),
        # One-sided, seen from behind: invisible.
        Quad([-0.05, -0.2, 0.0], [0.0, 0.1, 0.0], [0.1, 0.0, 0.0], _flat(1.0), two_sided=False),
    ]
    dynamic = [
        tag_quad(11, 0.08, R_tilt, [0.02, -0.03, 0.05]),
        Quad([-0.12, -0.02, 0.02], [0.0, 0.1, 0.02], [0.08, 0.0, 0.0], rng.uniform(0, 1, (2, 3))),
    ]
    return static, dynamic


@pytest.fixture(scope="module")
def scene_renderer() -> tuple[Renderer, list[Quad], list[Quad]]:
    static, dynamic = _scene()
    return Renderer(_camera(), static, supersample=1, ambient_background=0.2), static, dynamic


def test_quad_validation() -> None:
    good = dict(origin=[0, 0, 0], axis_u=[1, 0, 0], axis_v=[0, 1, 0], texture=_flat(0.5))
    Quad(**good)
    with pytest.raises(GeometryError, match="2-D"):
        Quad(**{**good, "texture": np.zeros((2, 2, 2))})
    with pytest.raises(GeometryError, match="parallel"):
        Quad(**{**good, "axis_v": [2, 0, 0]})
    with pytest.raises(GeometryError, match="within"):
        Quad(**{**good, "texture": np.full((2, 2), 1.5)})
    with pytest.raises(GeometryError, match="3-vector"):
        Quad(**{**good, "origin": [0, 0]})
    with pytest.raises(GeometryError, match="shade"):
        Quad(**good, shade=-1.0)
    with pytest.raises(InputError):
        Renderer(_camera(), [], supersample=0)


def test_tag_quad_follows_conventions() -> None:
    s, m = 0.02, 2
    R = euler_to_matrix(0.4, -0.2, 0.3)
    p = np.array([0.1, -0.2, 0.05])
    quad = tag_quad(5, s, R, p, margin_cells=m)
    n = 9 + 2 * m
    np.testing.assert_array_equal(quad.texture, tag_image(5, margin_cells=m))
    np.testing.assert_allclose(quad.front_normal, R[:, 2], atol=1e-12)
    # Outer black-square corner 0 is at tag (-s/2, +s/2): texture (a, b) = (m/n, m/n).
    for (a, b), (tx, ty) in zip([(m, m), (n - m, m), (n - m, n - m), (m, n - m)],
                                [(-1, 1), (1, 1), (1, -1), (-1, -1)], strict=True):
        world = quad.origin + a / n * quad.axis_u + b / n * quad.axis_v
        np.testing.assert_allclose(world, p + R @ [tx * s / 2, ty * s / 2, 0.0], atol=1e-12)


def test_box_quads_cover_box_and_face_outward() -> None:
    R = euler_to_matrix(0.5, 0.2, -0.1)
    centre, size = np.array([0.1, 0.2, 0.3]), np.array([0.05, 0.03, 0.01])
    faces = box_quads(centre, size, R=R, light_dir=R[:, 2], ambient=0.25)
    assert len(faces) == 6
    box_corners = centre + (np.array(np.meshgrid(*[[-0.5, 0.5]] * 3)).reshape(3, -1).T * size) @ R.T
    for face in faces:
        outward = face.origin + (face.axis_u + face.axis_v) / 2 - centre
        assert face.front_normal @ outward > 0 and not face.two_sided
        for corner in face.corners:
            assert np.min(np.linalg.norm(box_corners - corner, axis=1)) < 1e-12
    shades = sorted(f.shade for f in faces)
    np.testing.assert_allclose(shades, [0.25] * 5 + [1.0])


def test_undistortion_matches_opencv() -> None:
    camera = _camera(dist=(0.1, -0.05, 0.002, -0.001, 0.01))
    rng = np.random.default_rng(0)
    uv = rng.uniform([-0.5, -0.5], [159.5, 119.5], (500, 2))
    xd = (uv - camera.K[:2, 2]) / camera.K[[0, 1], [0, 1]]
    x, y = undistort_normalized(xd[:, 0], xd[:, 1], camera.dist)
    np.testing.assert_allclose(np.c_[x, y], camera.pixels_to_rays(uv), atol=1e-11)
    with pytest.raises(GeometryError, match="not invertible"):
        undistort_normalized([2.0], [2.0], [-1.0, 0.0, 0.0, 0.0, 0.0])


def test_ray_interpolation_error_below_1e4_px() -> None:
    camera = Camera.look_at("c", [0, 0, 1], [0, 0, 0], width=1280, height=1024,
                            focal_px=1500.0, up=(1, 0, 0), dist=(0.1, 0.0, 0.0, 0.0, 0.0))
    rays = _RayMap(camera, 4)
    for r0, c0 in [(0, 0), (1008, 1264), (0, 1264), (500, 600)]:
        su, sv = rays.sample_positions(c0, c0 + 16), rays.sample_positions(r0, r0 + 16)
        uv = np.stack(np.broadcast_arrays(su[None, :], sv[:, None]), axis=-1)
        exact = camera.pixels_to_rays(uv)
        for dtype, bound in ((np.float64, 1e-4), (np.float32, 2e-4)):
            x, y = rays.rays(r0, r0 + 16, c0, c0 + 16, dtype)
            assert np.abs(np.stack([x, y], -1) - exact).max() * 1500.0 < bound


def test_render_matches_exact_ray_casting(scene_renderer) -> None:
    renderer, static, dynamic = scene_renderer
    camera = renderer.camera
    expected, ambiguous = _reference(camera, static, 0.2)
    assert ambiguous.mean() < 0.05
    np.testing.assert_allclose(renderer.static_image[~ambiguous], expected[~ambiguous], atol=1e-6)
    expected, ambiguous = _reference(camera, static + dynamic, 0.2)
    image = renderer.render([dynamic])
    np.testing.assert_allclose(image[~ambiguous], expected[~ambiguous], atol=1e-6)
    # The scene does exercise what it claims to.
    assert np.isclose(image, 1.0).mean() > 0.01  # tag white cells
    assert not np.any(np.isclose(image, 1.0) & np.isclose(expected, 0.2))


def test_dynamic_render_equals_static_render_of_same_scene(monkeypatch) -> None:
    static, dynamic = _scene()
    camera = _camera()
    whole = Renderer(camera, static + dynamic, supersample=3, ambient_background=0.2)
    monkeypatch.setattr(render_module, "_CACHE_BYTES", 1)  # exercise eviction too
    split = Renderer(camera, static, supersample=3, ambient_background=0.2)
    for _ in range(2):
        np.testing.assert_allclose(split.render([dynamic]), whole.static_image, atol=1e-6)
    assert len(split._cache) == 1
    np.testing.assert_array_equal(split.render([]), split.static_image)


def test_depth_order_and_static_occlusion() -> None:
    camera = _camera(dist=(0, 0, 0, 0, 0))
    far = Quad([-0.1, -0.1, 0.0], [0.0, 0.2, 0.0], [0.2, 0.0, 0.0], _flat(0.3))
    near = Quad([-0.05, -0.05, 0.1], [0.0, 0.1, 0.0], [0.1, 0.0, 0.0], _flat(0.9))
    centre = (59, 79)  # (row, col) near the principal point
    for order in ([far, near], [near, far]):
        image = Renderer(camera, order, supersample=2).static_image
        assert image[centre] == pytest.approx(0.9)
        assert image[centre[0], 79 + 25] == pytest.approx(0.3)  # beyond the near quad
    # A moving quad behind a static one is hidden; in front it shows.
    renderer = Renderer(camera, [near], supersample=2)
    hidden = Quad([-0.02, -0.02, 0.05], [0.0, 0.04, 0.0], [0.04, 0.0, 0.0], _flat(0.1))
    shown = Quad([-0.02, -0.02, 0.15], [0.0, 0.04, 0.0], [0.04, 0.0, 0.0], _flat(0.1))
    assert renderer.render([[hidden]])[centre] == pytest.approx(0.9)
    assert renderer.render([[shown]])[centre] == pytest.approx(0.1)


def test_projection_matches_render_geometry() -> None:
    """Every pixel's supersampled coverage equals the fraction of its sub-samples whose
    exact ray hits the quad (the quad edges are where Camera.project puts them)."""
    camera = _camera(dist=(0.15, 0.0, 0.0, 0.0, 0.0))
    R = euler_to_matrix(0.5, 0.3, 0.6)
    quad = tag_quad(3, 0.1, R, [0.03, 0.02, 0.0], margin_cells=0)
    quad = Quad(quad.origin, quad.axis_u, quad.axis_v, _flat(1.0))
    S = 4
    image = Renderer(camera, [quad], supersample=S).static_image
    rays = _RayMap(camera, S)
    su, sv = rays.sample_positions(0, camera.width), rays.sample_positions(0, camera.height)
    uv = np.stack(np.broadcast_arrays(su[None, :], sv[:, None]), axis=-1).reshape(-1, 2)
    # Sample inside the projected quad <=> inside the polygon of projected corners, tested
    # in undistorted coordinates where the edges are straight.
    xy = camera.pixels_to_rays(uv)
    corners_px = camera.project(quad.corners)
    corners_xy = camera.pixels_to_rays(corners_px)
    d1, d2 = corners_xy[1] - corners_xy[0], corners_xy[2] - corners_xy[1]
    orientation = np.sign(d1[0] * d2[1] - d1[1] * d2[0])
    inside = np.ones(len(xy), bool)
    margin = np.full(len(xy), np.inf)
    for k in range(4):
        p, q = corners_xy[k], corners_xy[(k + 1) % 4]
        e = (q[0] - p[0]) * (xy[:, 1] - p[1]) - (q[1] - p[1]) * (xy[:, 0] - p[0])
        e /= np.linalg.norm(q - p)
        inside &= e * orientation >= 0
        margin = np.minimum(margin, np.abs(e))
    coverage = inside.reshape(camera.height, S, camera.width, S).mean(axis=(1, 3))
    unsure = (margin * camera.K[0, 0] < 1e-3).reshape(camera.height, S, camera.width, S)
    unsure = unsure.any(axis=(1, 3))
    assert 0.01 < coverage.mean() < 0.6 and unsure.mean() < 0.01
    np.testing.assert_allclose(image[~unsure], coverage[~unsure], atol=1e-6)


def test_motion_blur_is_the_average_of_shutter_samples() -> None:
    camera = _camera()
    floor = Quad([-1, -1, 0], [0, 2, 0], [2, 0, 0], _flat(0.5))
    renderer = Renderer(camera, [floor], supersample=2)
    R = euler_to_matrix(0.2, 0.1, 0.3)
    poses = [tag_quad(4, 0.05, R, [0.01 * k, 0.005 * k, 0.02]) for k in range(3)]
    blurred = renderer.render([[q] for q in poses])
    single = [renderer.render([[q]]) for q in poses]
    np.testing.assert_allclose(blurred, np.mean(single, axis=0), atol=1e-6)
    assert np.abs(single[0] - single[2]).max() > 0.5  # the tag did move


def _edge_crossings(image, camera, a, b, inward, half=3):
    """Sub-pixel crossings of the projected straight edge a->b (middle 60 %), measured by
    the exact row (or column) integral of a box-filtered white-to-black step."""
    t = np.linspace(0.2, 0.8, 300)
    pts = camera.project(a + t[:, None] * (b - a))
    vertical = abs(pts[-1, 1] - pts[0, 1]) > abs(pts[-1, 0] - pts[0, 0])
    along, across = (1, 0) if vertical else (0, 1)
    mid = a + 0.5 * (b - a)
    black_high = (camera.project(mid + inward) - camera.project(mid))[across] > 0
    order = np.argsort(pts[:, along])
    out = []
    for k in range(int(np.ceil(pts[:, along].min())), int(np.floor(pts[:, along].max())) + 1):
        k0 = round(float(np.interp(k, pts[order, along], pts[order, across]))) - half
        idx = np.arange(k0, k0 + 2 * half + 1)
        white = (image[k, idx] if vertical else image[idx, k]).sum()
        e = k0 - 0.5 + white if black_high else idx[-1] + 0.5 - white
        out.append((e, k) if vertical else (k, e))
    return np.array(out)


def _fit_tag_corners(image, camera, corners, size):
    """Corners from straight lines fitted, in undistorted coordinates, to the edges."""
    lines = []
    for k in range(4):
        a, b = corners[k], corners[(k + 1) % 4]
        inward = corners.mean(axis=0) - (a + b) / 2
        inward *= 0.05 * size / np.linalg.norm(inward)
        xy = camera.pixels_to_rays(_edge_crossings(image, camera, a, b, inward))
        centre = xy.mean(axis=0)
        normal = np.linalg.svd(xy - centre)[2][1]
        lines.append(np.r_[normal, -normal @ centre])
    meet = np.array([np.cross(lines[k - 1], lines[k]) for k in range(4)])
    return camera.normalized_to_pixels(distort_normalized(meet[:, :2] / meet[:, 2:], camera.dist))


@pytest.fixture(scope="module")
def tag_render():
    camera = _camera(640, 480, 600.0, dist=(0.1, 0.0, 0.0, 0.0, 0.0))
    background = Quad([-1, -1, -0.05], [0, 2, 0], [2, 0, 0], _flat(0.5))
    renderer = Renderer(camera, [background], supersample=8)
    s = 0.07
    R = euler_to_matrix(0.4, 0.0, np.deg2rad(35.0))
    p = np.array([0.07, -0.12, 0.0])
    corners = p + np.array([[-1, 1, 0], [1, 1, 0], [1, -1, 0], [-1, -1, 0]]) * (s / 2) @ R.T
    return renderer.render([[tag_quad(7, s, R, p, margin_cells=1)]]), camera, corners, s


def test_tag_corners_within_005_px(tag_render) -> None:
    """Acceptance criterion: edges fitted to a noise-free render meet within 0.05 px of
    Camera.project of the true corners (tag ~60-90 px, 35 deg tilt, k1 = 0.1)."""
    image, camera, corners, s = tag_render
    truth = camera.project(corners)
    sides = np.linalg.norm(truth - np.roll(truth, 1, axis=0), axis=1)
    assert sides.min() > 50 and sides.max() < 100
    pinhole = camera.normalized_to_pixels(camera.pixels_to_rays(truth))
    assert np.linalg.norm(truth - pinhole, axis=1).min() > 0.5  # distortion matters
    error = np.linalg.norm(_fit_tag_corners(image, camera, corners, s) - truth, axis=1)
    assert error.max() < 0.05, error


def test_corner_subpix_sees_render_as_exact_image() -> None:
    """cv2.cornerSubPix has a bias of ~0.2 px on L-shaped corners even for an exact image;
    on a render it must agree with its result on the analytic box-filtered image.

    Axis-aligned edges are the worst case of a regular sample grid (edge position
    quantised to 1 / supersample px), hence supersample 16 here.
    """
    camera = _camera(200, 160, 500.0, dist=(0, 0, 0, 0, 0))
    x0, x1, y0, y1 = 40.3, 150.7, 30.6, 120.2  # black square in pixels
    to_plane = 0.5 / 500.0  # metres per pixel on z = 0 (camera at 0.5 m)
    cx, cy = camera.K[0, 2], camera.K[1, 2]

    def world(u, v):  # image right = world -y, image down = world -x for this camera
        return np.array([-(v - cy) * to_plane, -(u - cx) * to_plane, 0.0])

    white = Quad([-1, -1, -0.01], [0, 2, 0], [2, 0, 0], _flat(1.0))
    square = Quad(world(x0, y0), world(x1, y0) - world(x0, y0), world(x0, y1) - world(x0, y0),
                  _flat(0.0), two_sided=True)
    S = 16
    image = Renderer(camera, [white, square], supersample=S).static_image
    u, v = np.arange(camera.width), np.arange(camera.height)
    ox = np.clip(np.minimum(u + 0.5, x1) - np.maximum(u - 0.5, x0), 0, 1)
    oy = np.clip(np.minimum(v + 0.5, y1) - np.maximum(v - 0.5, y0), 0, 1)
    exact = (1.0 - oy[:, None] * ox[None, :]).astype(np.float32)
    assert np.abs(image - exact).max() <= 1 / S + 1e-6
    start = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], np.float32).reshape(-1, 1, 2) + 0.4
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 200, 1e-6)
    found = cv2.cornerSubPix(image, start.copy(), (4, 4), (-1, -1), criteria)
    reference = cv2.cornerSubPix(exact, start.copy(), (4, 4), (-1, -1), criteria)
    assert np.abs(found - reference).max() < 0.05


def test_occluded() -> None:
    camera = _camera()  # centre (0, 0, 0.5)
    wall = Quad([-0.05, -0.05, 0.2], [0.1, 0, 0], [0, 0.1, 0], _flat(0.5))
    renderer = Renderer(camera, [wall], supersample=1)
    points = np.array([[0.0, 0.0, 0.0], [0.2, 0.0, 0.0], [0.0, 0.0, 0.3], [0.01, 0.01, 0.2]])
    np.testing.assert_array_equal(renderer.occluded(points), [True, False, False, False])
    np.testing.assert_array_equal(renderer.occluded(points, ignore=[wall]), [False] * 4)
    blocker = Quad([0.15, -0.05, 0.1], [0.1, 0, 0], [0, 0.1, 0], _flat(0.5))
    np.testing.assert_array_equal(renderer.occluded(points, extra=[blocker]),
                                  [True, True, False, False])
    # One-sided and seen from behind: neither drawn nor occluding.
    back = Quad([-0.05, -0.05, 0.2], [0.1, 0, 0], [0, 0.1, 0], _flat(0.5), two_sided=False)
    assert back.front_normal[2] < 0
    assert not Renderer(camera, [back], supersample=1).occluded(points).any()
    with pytest.raises(GeometryError):
        renderer.occluded(np.zeros(3))


def test_finish() -> None:
    rng = np.random.default_rng(1)
    radiance = np.linspace(0, 1, 64 * 48, dtype=np.float32).reshape(48, 64)
    out = finish(radiance, rng=rng)
    assert out.dtype == np.uint8
    np.testing.assert_array_equal(out, np.rint(radiance.astype(float) * 255))
    field = vignetting_field(64, 48, 0.3)
    assert field[0, 0] == pytest.approx(0.7) and field[-1, -1] == pytest.approx(0.7)
    assert field.max() <= 1.0 and field[24, 32] > 0.999
    flat = np.full((48, 64), 0.5)
    light = np.linspace(0.9, 1.1, 64)
    vig = finish(flat, rng=rng, vignetting=0.3, gain=1.2, lighting_gradient=light)
    assert vig[0, 0] == round(0.5 * 1.2 * 0.9 * 0.7 * 255)
    noisy = finish(flat, rng=rng, noise_sigma=4.0).astype(float)
    assert abs(noisy.std() - 4.0) < 0.3 and abs(noisy.mean() - 127.5) < 0.5
    assert finish(flat, rng=rng, bit_depth=12).max() == round(0.5 * 4095)
    with pytest.raises(InputError):
        finish(flat, rng=rng, lighting_gradient=np.ones(5))
    with pytest.raises(InputError):
        finish(np.zeros(5), rng=rng)
