"""DLTdv / easyWand / Argus file formats and pixel conventions."""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from gaptrack.calibration.dlt import dlt_from_camera, dlt_project, fit_dlt
from gaptrack.calibration.formats import (
    CameraProfile,
    coefs_from_gaptrack,
    coefs_to_gaptrack,
    from_gaptrack_pixels,
    read_calibration_points,
    read_dlt_coefs,
    read_image_points,
    read_object_points,
    read_profiles,
    to_gaptrack_pixels,
    write_dlt_coefs,
    write_image_points,
    write_object_points,
    write_profiles,
)
from gaptrack.errors import GeometryError, InputError
from gaptrack.geometry import Camera

W, H = 2560, 1600


def _camera(name: str = "c", dist=(0.0, 0.0, 0.0, 0.0, 0.0)) -> Camera:
    return Camera.look_at(name, (0.8, -1.2, 0.6), (0.0, 0.0, 0.1), width=W, height=H,
                          focal_px=1700, dist=dist, principal_point=(1290.0, 770.0))


@contextmanager
def _raises(path: Path, match: str) -> Iterator[None]:
    """Expect an InputError that names ``path``."""
    with pytest.raises(InputError, match=match) as info:
        yield
    assert info.value.path == path
    assert path.name in str(info.value)


# ----------------------------------------------------------- pixel conventions


@pytest.mark.parametrize(
    ("convention", "top_left", "bottom_right"),
    [
        ("dltdv", (1.0, H), (W, 1.0)),
        ("dltdv8", (1.0, 1.0), (W, H)),
        ("argus", (0.0, H), (W - 1.0, 1.0)),
    ],
)
def test_pixel_conventions_of_the_corner_pixel_centres(convention, top_left, bottom_right):
    ours = np.array([[0.0, 0.0], [W - 1.0, H - 1.0]])
    ext = from_gaptrack_pixels(ours, H, convention)
    np.testing.assert_array_equal(ext, [top_left, bottom_right])
    np.testing.assert_array_equal(to_gaptrack_pixels(ext, H, convention), ours)


def test_pixel_conversion_keeps_shape_and_nan():
    uv = np.full((3, 4, 2), 7.0)
    uv[1, 2] = np.nan
    out = to_gaptrack_pixels(uv, H)
    assert out.shape == uv.shape
    assert np.isnan(out[1, 2]).all() and np.isfinite(out[0]).all()


def test_unknown_convention():
    with pytest.raises(InputError, match="unknown pixel convention"):
        to_gaptrack_pixels([1.0, 2.0], H, "matlab")  # type: ignore[arg-type]


@pytest.mark.parametrize("convention", ["dltdv", "dltdv8", "argus"])
def test_coefficient_conversion_matches_pixel_conversion(convention):
    cams = [_camera("a"), Camera.look_at("b", (-1.0, -1.0, 0.5), (0, 0, 0), width=W,
                                         height=1000, focal_px=900)]
    heights = [H, 1000]
    ours = np.stack([dlt_from_camera(c) for c in cams], axis=1)
    ext = coefs_from_gaptrack(ours, heights, convention)
    xyz = np.random.default_rng(0).uniform(-0.2, 0.2, (20, 3))
    for k, height in enumerate(heights):
        np.testing.assert_allclose(
            dlt_project(ext[:, k], xyz),
            from_gaptrack_pixels(dlt_project(ours[:, k], xyz), height, convention),
            atol=1e-9)
    np.testing.assert_allclose(coefs_to_gaptrack(ext, heights, convention), ours,
                               rtol=1e-12, atol=1e-12)
    assert coefs_to_gaptrack(ext[:, 0], H, convention).shape == (11,)


# ------------------------------------------------------------------ profiles


def test_profile_undistortion_matches_opencv_in_gaptrack_pixels():
    prof = CameraProfile(1, 1700.0, W, H, 1292.0, 885.0, 1.0, -0.17, 0.14, 0.002, -0.001, 0.01)
    K, dist = prof.intrinsics("dltdv")
    np.testing.assert_allclose(K, [[1700, 0, 1291], [0, 1700, H - 885], [0, 0, 1]])
    np.testing.assert_allclose(dist, [-0.17, 0.14, -0.002, -0.001, 0.01])  # p1 mirrored
    cam = Camera("c", K, dist, np.eye(3), np.zeros(3), W, H)
    ours = np.random.default_rng(1).uniform((300, 200), (2200, 1400), (50, 2))
    rays = cam.pixels_to_rays(ours)
    expected = rays @ K[:2, :2].T + K[:2, 2]
    converged = prof.undistort(from_gaptrack_pixels(ours, H), iterations=60)
    np.testing.assert_allclose(to_gaptrack_pixels(converged, H), expected, atol=1e-6)
    # DLTdv's three iterations are close but not converged at this distortion
    three = to_gaptrack_pixels(prof.undistort(from_gaptrack_pixels(ours, H)), H)
    assert 1e-4 < np.abs(three - expected).max() < 5.0


def test_profile_without_distortion_is_identity_and_keeps_nan():
    prof = CameraProfile(1, 1000.0, 640, 480, 320.0, 240.0)
    uv = np.array([[10.0, 20.0], [np.nan, np.nan]])
    np.testing.assert_array_equal(prof.undistort(uv), uv)


def test_profile_from_camera_round_trip():
    cam = _camera(dist=(-0.1, 0.05, 0.001, 0.002, 0.0))
    prof = CameraProfile.from_camera(cam, 3)
    assert (prof.camera, prof.width, prof.height, prof.ar) == (3, W, H, 1.0)
    K, dist = prof.intrinsics()
    np.testing.assert_allclose(K, cam.K, atol=1e-12)
    np.testing.assert_allclose(dist, cam.dist, atol=1e-15)
    skewed = Camera("s", cam.K * [[1, 0, 1], [1, 1.01, 1], [1, 1, 1]], cam.dist, cam.R,
                    cam.t, W, H)
    with pytest.raises(GeometryError, match="one focal length"):
        CameraProfile.from_camera(skewed, 1)


def test_profiles_read_write(tmp_path):
    path = tmp_path / "p_profile.txt"
    profs = [CameraProfile(1, 1711.0, W, H, 1292.0, 885.0, 1.0, -0.1687, 0.1398, 0, 0, 0),
             CameraProfile(2, 1740.5, W, H, 1310.0, 775.0, 0.0, -0.1288, 0.1084, 1e-3, 0, 0)]
    write_profiles(path, profs)
    assert read_profiles(path, n_cameras=2) == profs
    path.write_text("1 1000 640 480 320 240 1\n2 1000 640 480 320 240 0\n")
    assert read_profiles(path)[1] == CameraProfile(2, 1000.0, 640, 480, 320.0, 240.0, 0.0)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", "empty"),
        ("1 1000 640 480 320 240 1 0\n", "8 columns"),
        ("1 1000 640 480 320 240 1 0 0 0 0 0\n1 1000 640 480 320 240 1 0 0\n", "line 2"),
        ("2 1000 640 480 320 240 1 0 0 0 0 0\n", r"camera numbers are \[2\]"),
        ("1 1000 640 480 320 240 1 0 0 0 0 zero\n", "'zero' is not a number"),
        ("1 1000 640 480 320 nan 1 0 0 0 0 0\n", "NaN"),
        ("1 -5 640 480 320 240 1 0 0 0 0 0\n", "focal length"),
        ("1 900 640.5 480 320 240 1 0 0 0 0 0\n", "image size"),
    ],
)
def test_malformed_profiles(tmp_path, text, match):
    path = tmp_path / "bad_profile.txt"
    path.write_text(text)
    with _raises(path, match):
        read_profiles(path)


def test_profile_camera_count_must_match(tmp_path):
    path = tmp_path / "p.txt"
    path.write_text("1 1000 640 480 320 240 1 0 0 0 0 0\n")
    with _raises(path, "1 camera"):
        read_profiles(path, n_cameras=4)
    with _raises(tmp_path / "missing.txt", "no such file"):
        read_profiles(tmp_path / "missing.txt")


# -------------------------------------------------------------- coefficients


def test_dlt_coefs_round_trip_gives_identical_projections(tmp_path):
    rng = np.random.default_rng(2)
    xyz = rng.uniform(-0.2, 0.2, (30, 3))
    cams = [_camera("a"), Camera.look_at("b", (-1.0, 1.0, 0.7), (0, 0, 0), width=W,
                                         height=H, focal_px=1500)]
    coefs = np.stack([fit_dlt(xyz, c.project(xyz)).coefs for c in cams], axis=1)
    path = tmp_path / "run_dltCoefs.csv"
    write_dlt_coefs(path, coefs)
    lines = path.read_text().splitlines()
    assert len(lines) == 11 and all(line.count(",") == 1 for line in lines)
    back = read_dlt_coefs(path)
    np.testing.assert_array_equal(back, coefs)
    for k in range(2):
        np.testing.assert_array_equal(dlt_project(back[:, k], xyz), dlt_project(coefs[:, k], xyz))
    write_dlt_coefs(path, coefs[:, 0])
    assert read_dlt_coefs(path).shape == (11, 1)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", "empty"),
        ("cam1,cam2\n" + "1,2\n" * 11, "no header"),
        ("1,2\n" * 10, "expected 11 rows"),
        ("1,2\n" * 10 + "1\n", "line 11 has 1 fields, expected 2"),
        ("1,2\n" * 10 + "1,NaN\n", "NaN"),
        ("1,2\n" * 10 + "1,x\n", "line 11, column 2: 'x'"),
    ],
)
def test_malformed_dlt_coefs(tmp_path, text, match):
    path = tmp_path / "bad_dltCoefs.csv"
    path.write_text(text)
    with _raises(path, match):
        read_dlt_coefs(path)


def test_write_dlt_coefs_checks_shape(tmp_path):
    with pytest.raises(GeometryError, match=r"\(11,\)"):
        write_dlt_coefs(tmp_path / "x.csv", np.zeros(12))


# ------------------------------------------------------------- point lists


def test_points_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    xyz = rng.uniform(size=(9, 3))
    xyz[2] = np.nan
    uv = rng.uniform(0, 1000, (9, 3, 2))
    uv[4, 1] = np.nan
    write_object_points(tmp_path / "o.csv", xyz)
    write_image_points(tmp_path / "i.csv", uv)
    assert (tmp_path / "i.csv").read_text().startswith(
        "cam1_X,cam1_Y,cam2_X,cam2_Y,cam3_X,cam3_Y\n")
    got_xyz, got_uv = read_calibration_points(tmp_path / "o.csv", tmp_path / "i.csv")
    np.testing.assert_array_equal(got_xyz, xyz)
    np.testing.assert_array_equal(got_uv, uv)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("x,y,z\n", "no data rows"),
        ("x,y\n1,2\n", "expected 'x,y,z'"),
        ("x,y,z\n1,2,3\n1,2\n", "line 3 has 2 fields"),
        ("x,y,z,w\n1,2,3\n", "header has 4 columns but rows have 3"),
        ("x,y,z\n1,2,3\n1,nan,3\n", "line 3: an object point is partly NaN"),
    ],
)
def test_malformed_object_points(tmp_path, text, match):
    path = tmp_path / "object_points.csv"
    path.write_text(text)
    with _raises(path, match):
        read_object_points(path)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("cam1_X,cam1_Y,cam3_X,cam3_Y\n1,2,3,4\n", "expected 'cam1_X,cam1_Y,cam2_X,cam2_Y'"),
        ("cam1_X,cam1_Y,cam2_X\n1,2,3\n", "expected"),
        ("u,v\n1,2\n", "expected 'cam1_X,cam1_Y'"),
        ("cam1_X,cam1_Y\n1,2\nnan,3\n", "line 3: an image point is partly NaN"),
    ],
)
def test_malformed_image_points(tmp_path, text, match):
    path = tmp_path / "image_points.csv"
    path.write_text(text)
    with _raises(path, match):
        read_image_points(path)


def test_image_points_camera_count_and_row_match(tmp_path):
    img = tmp_path / "image_points.csv"
    img.write_text("cam1_X,cam1_Y,cam2_X,cam2_Y\n1,2,3,4\n5,6,nan,nan\n")
    assert read_image_points(img, n_cameras=2).shape == (2, 2, 2)
    with _raises(img, "has 2 camera"):
        read_image_points(img, n_cameras=3)
    obj = tmp_path / "object_points.csv"
    obj.write_text("x,y,z\n0,0,0\n")
    with _raises(img, "2 image point rows but object_points.csv has 1"):
        read_calibration_points(obj, img)


def test_too_few_points_for_a_camera(tmp_path):
    rng = np.random.default_rng(4)
    uv = rng.uniform(0, 1000, (8, 2, 2))
    uv[3:, 1] = np.nan
    xyz = rng.uniform(size=(8, 3))
    write_object_points(tmp_path / "o.csv", xyz)
    write_image_points(tmp_path / "i.csv", uv)
    with _raises(tmp_path / "i.csv", "camera 2 sees 3 of the finite object points"):
        read_calibration_points(tmp_path / "o.csv", tmp_path / "i.csv")


# ---------------------------------------------------------------- real files


@pytest.fixture
def wand(real_data):
    folder = real_data / "easywand-windtunnel"
    if not folder.is_dir():
        pytest.skip(f"{folder} not found")
    return folder


def test_real_files_read(wand):
    xyz, uv = read_calibration_points(wand / "object_points.csv", wand / "image_points.csv")
    assert xyz.shape[1] == 3 and uv.shape[1:] == (4, 2) and len(xyz) == len(uv)
    assert 0 < np.isfinite(xyz).all(axis=1).sum() < len(xyz)
    profiles = read_profiles(wand / "camera_profiles.txt", n_cameras=4)
    assert [p.camera for p in profiles] == [1, 2, 3, 4]
    assert all((p.width, p.height) == (W, H) for p in profiles)


def test_real_coefficients_round_trip(wand, tmp_path):
    reported = json.loads((wand / "reported.json").read_text())
    coefs = np.array(reported["dlt_coefficients_11xN"])
    path = tmp_path / "wand_dltCoefs.csv"
    write_dlt_coefs(path, coefs)
    back = read_dlt_coefs(path)
    xyz = read_object_points(wand / "object_points.csv")
    for k in range(coefs.shape[1]):
        np.testing.assert_array_equal(dlt_project(back[:, k], xyz), dlt_project(coefs[:, k], xyz))
