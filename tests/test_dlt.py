"""DLT calibration: linear fit, decomposition, refinement, triangulation."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gaptrack.calibration.dlt import (
    camera_from_dlt,
    decompose_dlt,
    dlt_from_camera,
    dlt_project,
    fit_dlt,
    refine,
    rmse_px,
    triangulate_dlt,
)
from gaptrack.calibration.formats import (
    coefs_to_gaptrack,
    read_calibration_points,
    read_profiles,
    to_gaptrack_pixels,
)
from gaptrack.errors import GeometryError
from gaptrack.geometry import Camera

W, H = 2560, 1600


def _camera(rng: np.random.Generator, *, distance: tuple[float, float] = (0.24, 0.28),
            focal: tuple[float, float] = (1300, 1500), k1_max: float = 0.15) -> Camera:
    d = rng.uniform(*distance)
    az, el = rng.uniform(0, 2 * np.pi), rng.uniform(0.2, 0.9)
    position = d * np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
    dist = (rng.uniform(-k1_max, k1_max), rng.uniform(-k1_max, k1_max) / 3, 0.0, 0.0, 0.0)
    pp = (W / 2 + rng.normal(0, 10), H / 2 + rng.normal(0, 10))
    return Camera.look_at("c", position, rng.normal(0, 0.01, 3), width=W, height=H,
                          focal_px=rng.uniform(*focal), dist=dist, principal_point=pp)


def _visible_points(rng: np.random.Generator, cam: Camera, n: int = 100) -> np.ndarray:
    """``n`` points of a 20 cm box that project inside the image (20 px margin)."""
    cand = rng.uniform(-0.1, 0.1, (8 * n, 3))
    uv = cam.project(cand)
    inside = (np.isfinite(uv).all(axis=1) & (uv > 20).all(axis=1)
              & (uv[:, 0] < W - 20) & (uv[:, 1] < H - 20))
    assert inside.sum() >= n
    return cand[inside][:n]


# ---------------------------------------------------------------- linear DLT


def test_fit_exact_data_recovers_coefficients_and_camera():
    rng = np.random.default_rng(1)
    cam = _camera(rng, k1_max=0.0)
    xyz = _visible_points(rng, cam, 30)
    fit = fit_dlt(xyz, cam.project(xyz))
    np.testing.assert_allclose(fit.coefs, dlt_from_camera(cam), rtol=1e-7)
    assert fit.rmse_px < 1e-8
    assert fit.n_points == 30 and fit.n_dropped == 0
    assert 1 <= fit.condition_number < 1e4
    est = fit.camera(name="c", width=W, height=H)
    np.testing.assert_allclose(est.centre, cam.centre, atol=1e-9)
    np.testing.assert_allclose(est.K, cam.K, atol=1e-6)


def test_fit_drops_nan_rows_and_reports_them():
    rng = np.random.default_rng(2)
    cam = _camera(rng, k1_max=0.0)
    xyz = _visible_points(rng, cam, 20)
    uv = cam.project(xyz)
    xyz[3] = np.nan
    uv[[5, 7]] = np.nan
    fit = fit_dlt(xyz, uv)
    assert fit.n_points == 17 and fit.n_dropped == 3
    assert np.isnan(fit.residuals_px[[3, 5, 7]]).all()
    assert np.isfinite(fit.residuals_px[fit.used]).all()


def test_rmse_is_root_mean_square_over_both_coordinates():
    # DLTdv/easyWand: sqrt(sum(du^2 + dv^2) / (2 N)), not the RMS point distance
    res = np.array([[3.0, 4.0], [0.0, 0.0], [np.nan, np.nan]])
    assert rmse_px(res) == pytest.approx(np.sqrt(25 / 4))


@pytest.mark.parametrize(
    ("xyz", "message"),
    [
        (np.random.default_rng(0).uniform(size=(5, 3)), "at least 6"),
        (np.c_[np.random.default_rng(0).uniform(size=(20, 2)), np.zeros(20)], "coplanar"),
        (np.outer(np.linspace(0, 1, 20), [1.0, 2.0, 3.0]), "collinear"),
    ],
)
def test_degenerate_object_points_raise(xyz, message):
    uv = np.random.default_rng(1).uniform(0, 100, (len(xyz), 2))
    with pytest.raises(GeometryError, match=message):
        fit_dlt(xyz, uv)


def test_too_few_finite_rows_counts_the_dropped_ones():
    xyz = np.random.default_rng(0).uniform(size=(10, 3))
    uv = np.random.default_rng(1).uniform(size=(10, 2))
    uv[:5] = np.nan
    with pytest.raises(GeometryError, match=r"got 5 \(5 of 10 rows dropped"):
        fit_dlt(xyz, uv)


def test_mismatched_rows_raise():
    with pytest.raises(GeometryError, match="rows"):
        fit_dlt(np.zeros((8, 3)), np.zeros((7, 2)))


def test_mirrored_image_frame_is_refused_on_decomposition():
    rng = np.random.default_rng(3)
    cam = _camera(rng, k1_max=0.0)
    xyz = _visible_points(rng, cam, 20)
    uv = cam.project(xyz)
    flipped = np.c_[uv[:, 0], H - uv[:, 1]]  # lower-left origin
    fit = fit_dlt(xyz, flipped)
    assert fit.rmse_px < 1e-6
    with pytest.raises(GeometryError, match="mirrored"):
        fit.camera(name="c", width=W, height=H)


# ------------------------------------------------------------- decomposition


@st.composite
def cameras(draw) -> Camera:
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    position = rng.normal(0, 1, 3)
    position *= draw(st.floats(0.3, 20.0)) / np.linalg.norm(position)
    up = rng.normal(0, 1, 3)
    cam = Camera.look_at("c", position, rng.normal(0, 0.1, 3), width=W, height=H,
                         focal_px=draw(st.floats(200.0, 20000.0)), up=up,
                         principal_point=(rng.uniform(0, W), rng.uniform(0, H)))
    K = cam.K.copy()
    K[1, 1] *= draw(st.floats(0.8, 1.25))
    K[0, 1] = draw(st.floats(-0.02, 0.02)) * K[0, 0]
    return Camera("c", K, cam.dist, cam.R, cam.t, W, H)


@settings(max_examples=60, deadline=None)
@given(cameras())
def test_camera_dlt_camera_round_trip(cam):
    coefs = dlt_from_camera(cam)
    K, R, t = decompose_dlt(coefs)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert (np.diag(K) > 0).all() and K[2, 2] == 1.0
    assert K[1, 0] == K[2, 0] == K[2, 1] == 0.0
    np.testing.assert_allclose(K, cam.K, rtol=1e-8, atol=1e-8 * cam.K[0, 0])
    np.testing.assert_allclose(R, cam.R, atol=1e-8)
    scale = max(1.0, np.linalg.norm(cam.t))
    np.testing.assert_allclose(t, cam.t, atol=1e-8 * scale)
    back = camera_from_dlt(coefs, name="c", width=W, height=H)
    np.testing.assert_allclose(dlt_from_camera(back), coefs, rtol=1e-7,
                               atol=1e-9 * np.abs(coefs).max())


@settings(max_examples=30, deadline=None)
@given(cameras())
def test_dlt_projection_equals_camera_projection(cam):
    rng = np.random.default_rng(0)
    xyz = cam.centre + rng.uniform(0.5, 5, (10, 1)) * cam.R[2] + rng.normal(0, 0.1, (10, 3))
    np.testing.assert_allclose(dlt_project(dlt_from_camera(cam), xyz), cam.project(xyz),
                               rtol=1e-9, atol=1e-6)


def test_origin_in_focal_plane_cannot_be_a_dlt():
    cam = Camera.look_at("c", (1.0, 0.0, 0.0), (1.0, 1.0, 0.0), width=W, height=H,
                         focal_px=1000)
    with pytest.raises(GeometryError, match="focal plane"):
        dlt_from_camera(cam)


# ----------------------------------------------------------------- refinement


@pytest.mark.parametrize("seed", range(8))
def test_refine_recovers_camera_and_flags_exactly_the_outliers(seed):
    rng = np.random.default_rng(seed)
    cam = _camera(rng)
    xyz = _visible_points(rng, cam)
    uv = cam.project(xyz) + rng.normal(0, 0.5, (100, 2))
    bad = rng.choice(100, 3, replace=False)
    angle = rng.uniform(0, 2 * np.pi, 3)
    uv[bad] += np.c_[np.cos(angle), np.sin(angle)] * rng.uniform(5, 20, (3, 1))
    fit = fit_dlt(xyz, uv)
    out = refine(fit, xyz, uv, width=W, height=H, estimate_distortion=True, robust=True)
    assert sorted(out.outliers) == sorted(bad)
    assert np.linalg.norm(out.camera.centre - cam.centre) < 1e-3
    assert abs(out.camera.K[0, 0] / cam.K[0, 0] - 1) < 2e-3
    assert abs(out.camera.K[1, 1] / cam.K[1, 1] - 1) < 2e-3
    assert out.n_points == 97
    assert out.rmse_px == pytest.approx(0.5, rel=0.2)
    assert out.condition_number == fit.condition_number
    assert np.linalg.norm(out.residuals_px[bad], axis=1).min() > 4


@pytest.mark.parametrize("seed", range(4))
def test_refine_plain_least_squares_flags_a_single_misclick_by_leave_one_out(seed):
    rng = np.random.default_rng(100 + seed)
    cam = _camera(rng)
    xyz = _visible_points(rng, cam)
    uv = cam.project(xyz) + rng.normal(0, 0.5, (100, 2))
    fit = fit_dlt(xyz, uv)
    clean = refine(fit, xyz, uv, width=W, height=H, estimate_distortion=True, robust=False)
    assert clean.outliers.size == 0 and clean.n_points == 100
    # a misclick on one of the outermost points can be absorbed by the free distortion
    # polynomial (k3, p1, p2 are barely constrained there); take one mid-image
    k = int(np.argmin(np.linalg.norm(uv - cam.K[:2, 2], axis=1)))
    uv[k] += (4.0, -3.0)
    dirty = refine(fit_dlt(xyz, uv), xyz, uv, width=W, height=H,
                   estimate_distortion=True, robust=False)
    assert dirty.outliers.tolist() == [k]
    assert dirty.n_points == 100


def test_refine_with_fixed_distortion_keeps_it():
    rng = np.random.default_rng(7)
    cam = _camera(rng)
    xyz = _visible_points(rng, cam)
    uv = cam.project(xyz)
    out = refine(fit_dlt(xyz, uv), xyz, uv, width=W, height=H, estimate_distortion=False,
                 robust=False, dist=cam.dist, skew=True)
    np.testing.assert_array_equal(out.camera.dist, cam.dist)
    assert out.rmse_px < 1e-6
    np.testing.assert_allclose(out.camera.centre, cam.centre, atol=1e-8)


def test_refine_needs_enough_points():
    rng = np.random.default_rng(8)
    cam = _camera(rng)
    xyz = _visible_points(rng, cam, 9)
    uv = cam.project(xyz)
    fit = fit_dlt(xyz, uv)
    refine(fit, xyz, uv, width=W, height=H, estimate_distortion=False, robust=False)
    with pytest.raises(GeometryError, match="15 camera parameters needs more than 7"):
        refine(fit, xyz[:7], uv[:7], width=W, height=H, estimate_distortion=True,
               robust=False)


# -------------------------------------------------------------- triangulation


def _dltdv_reconstruct(coefs: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """DLTdv's dlt_reconstruct, written out per point: coefs (11, C), uv (N, C, 2)."""
    out = np.full((uv.shape[0], 3), np.nan)
    for i in range(uv.shape[0]):
        cams = [c for c in range(uv.shape[1]) if np.isfinite(uv[i, c]).all()]
        if len(cams) < 2:
            continue
        m1, m2 = [], []
        for c in cams:
            L, (u, v) = coefs[:, c], uv[i, c]
            m1 += [[u * L[8] - L[0], u * L[9] - L[1], u * L[10] - L[2]],
                   [v * L[8] - L[4], v * L[9] - L[5], v * L[10] - L[6]]]
            m2 += [L[3] - u, L[7] - v]
        out[i] = np.linalg.lstsq(np.array(m1), np.array(m2), rcond=None)[0]
    return out


def test_triangulate_synthetic_and_nan_handling():
    rng = np.random.default_rng(9)
    cams = [_camera(rng, k1_max=0.0) for _ in range(3)]
    xyz = rng.uniform(-0.05, 0.05, (40, 3))
    uv = [c.project(xyz) for c in cams]
    uv[0][:10] = np.nan
    uv[1][5:15] = np.nan
    coefs = [dlt_from_camera(c) for c in cams]
    got = triangulate_dlt(coefs, uv)
    seen = sum(np.isfinite(p[:, 0]).astype(int) for p in uv)
    assert np.isnan(got[seen < 2]).all()
    np.testing.assert_allclose(got[seen >= 2], xyz[seen >= 2], atol=1e-10)
    with pytest.raises(GeometryError, match=">= 2 cameras"):
        triangulate_dlt(coefs[:1], uv[:1])


# ------------------------------------------------------------ real easyWand data


def _undistort_reference(uv: np.ndarray, f: float, c: np.ndarray, k: np.ndarray) -> np.ndarray:
    """easyWand's undistort(): 3 fixed-point iterations, written independently here."""
    xn = (uv - c) / f
    x = xn.copy()
    for _ in range(3):
        r2 = (x**2).sum(axis=1, keepdims=True)
        radial = 1 + k[0] * r2 + k[1] * r2**2 + k[4] * r2**3
        tang = np.c_[2 * k[2] * x[:, 0] * x[:, 1] + k[3] * (r2[:, 0] + 2 * x[:, 0] ** 2),
                     k[2] * (r2[:, 0] + 2 * x[:, 1] ** 2) + 2 * k[3] * x[:, 0] * x[:, 1]]
        x = (xn - tang) / radial
    return x * f + c


def _reference_dlt_rmse(xyz: np.ndarray, uv: np.ndarray) -> float:
    """Unnormalised 11-unknown lstsq (dlt_computeCoefficients), RMSE over 2N values."""
    ok = np.isfinite(xyz).all(axis=1) & np.isfinite(uv).all(axis=1)
    X, p = xyz[ok], uv[ok]
    A = np.zeros((2 * len(X), 11))
    A[0::2, 0:3], A[0::2, 3], A[0::2, 8:] = X, 1, -X * p[:, :1]
    A[1::2, 4:7], A[1::2, 7], A[1::2, 8:] = X, 1, -X * p[:, 1:]
    L = np.linalg.lstsq(A, p.ravel(), rcond=None)[0]
    w = X @ L[8:] + 1
    proj = np.c_[(X @ L[:3] + L[3]) / w, (X @ L[4:7] + L[7]) / w]
    return float(np.sqrt(((proj - p) ** 2).sum() / (2 * len(X))))


@pytest.fixture
def wand(real_data):
    folder = real_data / "easywand-windtunnel"
    if not folder.is_dir():
        pytest.skip(f"{folder} not found")
    xyz, uv = read_calibration_points(folder / "object_points.csv",
                                      folder / "image_points.csv")
    profiles = read_profiles(folder / "camera_profiles.txt", n_cameras=uv.shape[1])
    reported = json.loads((folder / "reported.json").read_text())
    return xyz, uv, profiles, reported


def test_real_reported_coefficients_reproduce_reported_rmse(wand):
    """Pins the RMSE definition, the undistortion and the point set: easyWand's own
    coefficients on our undistorted points give its reported RMSE."""
    xyz, uv, profiles, reported = wand
    coefs = np.array(reported["dlt_coefficients_11xN"])
    for k, prof in enumerate(profiles):
        und = prof.undistort(uv[:, k])
        assert rmse_px(dlt_project(coefs[:, k], xyz) - und) == pytest.approx(
            reported["dlt_rmse_px"][k], abs=2e-4)


def test_real_dlt_matches_independent_fit_and_easywand(wand):
    xyz, uv, profiles, reported = wand
    for k, prof in enumerate(profiles):
        und = prof.undistort(uv[:, k])
        ref_und = _undistort_reference(uv[:, k], prof.f, np.array([prof.cx, prof.cy]),
                                       prof.distortion)
        np.testing.assert_allclose(und, ref_und, atol=1e-9)
        fit = fit_dlt(xyz, und)
        finite = np.isfinite(xyz).all(axis=1) & np.isfinite(uv[:, k]).all(axis=1)
        assert fit.n_points == finite.sum()
        reference = _reference_dlt_rmse(xyz, ref_und)
        assert fit.rmse_px <= reference + 0.005
        assert abs(reference - reported["dlt_rmse_px"][k]) <= 0.02
        # easyWand's MDLT is not the plain DLT: the normalised fit may beat it (camera 1
        # by 0.023 px) but is never worse by more than 0.02 px
        assert fit.rmse_px <= reported["dlt_rmse_px"][k] + 0.02
        assert abs(fit.rmse_px - reported["dlt_rmse_px"][k]) <= 0.025


def test_real_triangulation_agrees_with_dltdv_formula(wand):
    xyz, uv, profiles, _ = wand
    und = np.stack([p.undistort(uv[:, k]) for k, p in enumerate(profiles)], axis=1)
    coefs = np.stack([fit_dlt(xyz, und[:, k]).coefs for k in range(len(profiles))], axis=1)
    got = triangulate_dlt(list(coefs.T), list(und.transpose(1, 0, 2)))
    ref = _dltdv_reconstruct(coefs, und)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(ref))
    assert np.isfinite(got).all(axis=1).sum() > 300
    np.testing.assert_allclose(got, ref, atol=1e-9, rtol=0)
    both = np.isfinite(got).all(axis=1) & np.isfinite(xyz).all(axis=1)
    err = np.linalg.norm(got[both] - xyz[both], axis=1)
    assert np.median(err) < 2e-3  # easyWand's own 3-D points (bundle adjusted), ~1 m volume


def test_real_refine_without_profile_beats_easywand(wand):
    xyz, uv, profiles, reported = wand
    for k, prof in enumerate(profiles):
        pix = to_gaptrack_pixels(uv[:, k], prof.height, "dltdv")
        fit = fit_dlt(xyz, pix)
        out = refine(fit, xyz, pix, width=prof.width, height=prof.height,
                     estimate_distortion=True, robust=False)
        assert out.n_points == fit.n_points
        assert out.rmse_px <= reported["dlt_rmse_px"][k]
        # the lower-left origin: the principal point found without the profile lies
        # near the profile's after flipping v, far from it unflipped
        K, _ = prof.intrinsics("dltdv")
        cy = out.camera.K[1, 2]
        assert abs(cy - K[1, 2]) < 30 < abs(cy - prof.cy)


def test_real_easywand_coefficients_decompose_after_conversion(wand):
    xyz, uv, profiles, reported = wand
    coefs = np.array(reported["dlt_coefficients_11xN"])
    finite = np.isfinite(xyz).all(axis=1)
    for k, prof in enumerate(profiles):
        with pytest.raises(GeometryError, match="mirrored"):
            camera_from_dlt(coefs[:, k], name="c", width=W, height=H, points=xyz[finite])
        ours = coefs_to_gaptrack(coefs[:, k], prof.height, "dltdv")
        cam = camera_from_dlt(ours, name=f"cam{k + 1}", width=prof.width,
                              height=prof.height, points=xyz[finite])
        assert cam.K[0, 0] == pytest.approx(prof.f, rel=0.05)
        seen = finite & np.isfinite(uv[:, k]).all(axis=1)
        pix = to_gaptrack_pixels(prof.undistort(uv[seen, k]), prof.height, "dltdv")
        assert rmse_px(cam.project(xyz[seen]) - pix) == pytest.approx(
            reported["dlt_rmse_px"][k], abs=2e-4)
