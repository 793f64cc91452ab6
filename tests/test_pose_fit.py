"""The batched pose fit (``fit_poses``) against scipy's least squares, frame by frame."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from gaptrack.geometry import Camera, euler_to_matrix, matrix_to_euler
from gaptrack.reconstruct.pose import Sighting, estimate_pose, fit_poses
from gaptrack.synth.presets import ROBOT
from gaptrack.tags.codebook import TAG_CORNERS

CAMERAS = ROBOT.cameras()  # with lens distortion
MODEL = 0.02 * TAG_CORNERS
TWO_TAGS = np.vstack([MODEL, MODEL @ euler_to_matrix(0.0, 0.4, 0.0).T + [0.03, 0.0, 0.0]])


def _skewed(camera: Camera, skew: float) -> Camera:
    K = camera.K.copy()
    K[0, 1] = skew
    return Camera(camera.name, K, camera.dist, camera.R, camera.t, camera.width,
                  camera.height)


def _observe(R, p, rng, sigma_px=0.3, model=MODEL, cameras=CAMERAS):
    """Noisy pixels (C, P, 2) of the model at pose ``R``, ``p`` in every camera."""
    world = p + model @ R.T
    return np.stack([c.project(world) + rng.normal(0, sigma_px, (len(model), 2))
                     for c in cameras])


def _scipy_fit(uv, R0, p0, model=MODEL, cameras=CAMERAS, sigma_floor=0.1):
    """The reference: one frame's fit by scipy.optimize.least_squares (central-difference
    Jacobian, every tolerance at its floor). Returns R, p, the RMS residual, the
    covariance (6, 6) in the tangent at the optimum (rotation vector on the right, then
    translation) and the yaw/pitch/roll standard deviations propagated from it."""
    seen = np.isfinite(uv).all(axis=-1)

    def residuals(x, R_ref, p_ref):
        R = R_ref @ Rotation.from_rotvec(x[:3]).as_matrix()
        world = p_ref + x[3:] + model @ R.T
        return np.concatenate([(c.project(world) - uv[k])[seen[k]].ravel()
                               for k, c in enumerate(cameras)])

    fit = least_squares(residuals, np.zeros(6), args=(R0, p0), method="trf", jac="3-point",
                        ftol=1e-15, xtol=1e-15, gtol=1e-15)
    R = R0 @ Rotation.from_rotvec(fit.x[:3]).as_matrix()
    p = p0 + fit.x[3:]
    h = 1e-7
    J = np.stack([(residuals(h * e, R, p) - residuals(-h * e, R, p)) / (2 * h)
                  for e in np.eye(6)], axis=1)
    res = residuals(np.zeros(6), R, p)
    cov = max(res @ res / (res.size - 6), sigma_floor**2) * np.linalg.inv(J.T @ J)
    euler = [np.array(matrix_to_euler(R @ Rotation.from_rotvec(s * h * e).as_matrix()))
             for e in np.eye(3) for s in (1, -1)]
    E = np.stack([(euler[2 * k] - euler[2 * k + 1]) / (2 * h) for k in range(3)], axis=1)
    sd_angles = np.sqrt(np.diag(E @ cov[:3, :3] @ E.T))
    return R, p, np.sqrt(np.mean(res**2)), cov, sd_angles


def _assert_at_scipy_optimum(batch, i, uv, R0, p0, model=MODEL, cameras=CAMERAS):
    """Frame ``i`` of a batch is within 1e-5 standard deviations (the stopping tolerance,
    as a Mahalanobis distance) of scipy's optimum, with its residual and uncertainty."""
    R, p, rms, cov, sd_angles = _scipy_fit(uv, R0, p0, model, cameras)
    d = np.r_[Rotation.from_matrix(R.T @ batch.R[i]).as_rotvec(), batch.p[i] - p]
    assert np.sqrt(d @ np.linalg.solve(cov, d)) <= 1e-5
    assert batch.reproj_rms_px[i] == pytest.approx(rms, rel=1e-9)
    np.testing.assert_allclose(batch.sd_position_m[i], np.sqrt(np.diag(cov)[3:]), rtol=1e-5)
    np.testing.assert_allclose(batch.sd_angles_rad[i], sd_angles, rtol=1e-5)


@settings(max_examples=25, deadline=None)
@given(st.floats(-np.pi, np.pi), st.floats(-0.6, 0.6), st.floats(-0.6, 0.6),
       st.integers(0, 2**31 - 1))
def test_each_frame_reaches_the_scipy_optimum(yaw, pitch, roll, seed):
    """Four frames fitted together (all cameras, two cameras, a camera missing corners)
    each reach the optimum scipy's least squares finds for that frame alone, run to full
    precision, with the same residual and the same uncertainty."""
    rng = np.random.default_rng(seed)
    poses = [(euler_to_matrix(yaw + k, pitch, roll),
              np.array([0.3, 0.0, 0.03]) + rng.uniform(-0.05, 0.05, 3)) for k in range(4)]
    uv = np.stack([_observe(R, p, rng) for R, p in poses], axis=1)  # (C, N, P, 2)
    uv[2, 1] = np.nan  # frame 1: two cameras
    uv[0, 2, :2] = np.nan  # frame 2: two corners lost in one camera
    batch = fit_poses(CAMERAS, MODEL, uv)
    assert batch.problems == ("",) * 4
    for i, (R_true, p_true) in enumerate(poses):
        _assert_at_scipy_optimum(batch, i, uv[:, i], R_true, p_true)
    assert batch.n_cameras.tolist() == [3, 2, 3, 3]


@pytest.mark.parametrize("case", ["one camera", "skewed cameras", "two tags", "given start"])
def test_hard_cases_reach_the_scipy_optimum(case):
    """A single camera (PnP start), cameras with skew, a body of two tags seen in part,
    and a given starting pose far from the optimum all reach scipy's optimum."""
    rng = np.random.default_rng(7)
    cameras, model = CAMERAS, MODEL
    if case == "skewed cameras":
        cameras = [_skewed(c, skew) for c, skew in zip(CAMERAS, (4.0, -3.0, 2.5), strict=True)]
    if case == "two tags":
        model = TWO_TAGS
    poses = [(euler_to_matrix(0.4 * k, 0.3, -0.2), np.array([0.3 + 0.02 * k, 0.01, 0.03]))
             for k in range(3)]
    uv = np.stack([_observe(R, p, rng, model=model, cameras=cameras) for R, p in poses], axis=1)
    initial = None
    if case == "one camera":
        uv[1:] = np.nan
    if case == "two tags":
        uv[0, :, 4:] = np.nan  # the second tag hidden from the first camera
    if case == "given start":
        initial = (np.stack([R @ Rotation.from_rotvec([0.3, -0.2, 0.1]).as_matrix()
                             for R, _ in poses]), np.stack([p + 0.01 for _, p in poses]))
    batch = fit_poses(cameras, model, uv, initial=initial)
    assert batch.problems == ("",) * 3
    for i, (R_true, p_true) in enumerate(poses):
        # one camera sees a square in two poses that fit almost equally (IPPE's two
        # solutions); scipy then starts from the one the fit kept, not from the truth
        start = (batch.R[i], batch.p[i]) if case == "one camera" else (R_true, p_true)
        _assert_at_scipy_optimum(batch, i, uv[:, i], *start, model, cameras)
    assert bool(batch.pose(0).single_camera) == (case == "one camera")


def test_noise_free_frames_use_the_corner_noise_floor():
    """Exact corners: the pose is exact and the uncertainty scale is ``corner_sigma_px``
    (the fitted residual scale, zero, is unreliable with few residuals)."""
    R, p = euler_to_matrix(0.2, 0.1, 0.0), np.array([0.3, 0.0, 0.03])
    uv = _observe(R, p, np.random.default_rng(0), sigma_px=0.0)[:, None]
    fine, coarse = (fit_poses(CAMERAS, MODEL, uv, corner_sigma_px=s) for s in (0.1, 0.3))
    np.testing.assert_allclose(fine.p[0], p, atol=1e-12)
    assert fine.reproj_rms_px[0] < 1e-8
    np.testing.assert_allclose(coarse.sd_position_m, 3 * fine.sd_position_m, rtol=1e-9)
    np.testing.assert_allclose(coarse.sd_angles_rad, 3 * fine.sd_angles_rad, rtol=1e-9)


@pytest.mark.parametrize("direction, offset", [((1.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
                                               ((1.0, 0.5, 0.2), (0.005, -0.003, 0.002))])
def test_a_degenerate_frame_has_infinite_uncertainty(direction, offset):
    """Collinear model points seen by one camera leave the pose undetermined (along a
    model axis, where the normal matrix is exactly singular, or oblique, where it is
    singular but for rounding): the fit still ends, and every standard deviation is
    infinite, neither NaN nor a finite number."""
    line = np.asarray(offset) + np.outer([0.0, 0.01, 0.02, 0.03], direction)
    R, p = np.eye(3), np.array([0.3, 0.0, 0.03])
    uv = _observe(R, p, np.random.default_rng(1), sigma_px=0.0, model=line)[:1, None]
    batch = fit_poses(CAMERAS[:1], line, uv, initial=(R[None], p[None]))
    assert batch.problems == ("",)
    assert np.isinf(batch.sd_angles_rad).all() and np.isinf(batch.sd_position_m).all()


def test_frames_do_not_influence_each_other():
    """A frame's fit is the same alone as among others, hard ones included: one seen by a
    single camera (PnP start), one seen by none, one starting from a given pose."""
    rng = np.random.default_rng(3)
    poses = [(euler_to_matrix(0.3 * k, 0.2, -0.1), np.array([0.3 + 0.02 * k, 0.0, 0.03]))
             for k in range(5)]
    uv = np.stack([_observe(R, p, rng) for R, p in poses], axis=1)
    uv[1:, 1] = np.nan  # frame 1: one camera
    uv[:, 3] = np.nan  # frame 3: unseen
    start_R, start_p = np.full((5, 3, 3), np.nan), np.full((5, 3), np.nan)
    start_R[4] = poses[4][0] @ Rotation.from_rotvec([0.05, -0.03, 0.02]).as_matrix()
    start_p[4] = poses[4][1] + 0.004
    batch = fit_poses(CAMERAS, MODEL, uv, initial=(start_R, start_p))
    assert batch.problems[3] == "a pose needs points seen by at least one camera"
    assert np.isnan(batch.p[3]).all() and batch.pose(3) is None
    assert batch.pose(1).single_camera and batch.n_cameras[1] == 1
    for i in (0, 1, 2, 4):
        alone = fit_poses(CAMERAS, MODEL, uv[:, i:i + 1],
                          initial=(start_R[i:i + 1], start_p[i:i + 1]))
        np.testing.assert_allclose(batch.R[i], alone.R[0], atol=1e-12)
        np.testing.assert_allclose(batch.p[i], alone.p[0], atol=1e-14)
        np.testing.assert_allclose(batch.sd_angles_rad[i], alone.sd_angles_rad[0], rtol=1e-9)
        np.testing.assert_allclose(batch.p[i], poses[i][1], atol=3e-3 if i != 1 else 0.03)


def test_frames_without_a_first_pose_say_why():
    """Too few points for any first pose, and a first pose with the object behind a
    camera, give no pose and a reason instead of an exception."""
    rng = np.random.default_rng(4)
    R, p = euler_to_matrix(0.1, 0.1, 0.0), np.array([0.3, 0.0, 0.03])
    uv = np.stack([_observe(R, p, rng)] * 2, axis=1)
    uv[1:, 0] = np.nan
    uv[0, 0, 3] = np.nan  # frame 0: three corners in one camera only
    behind = CAMERAS[0].centre - 0.3 * CAMERAS[0].R[2]
    start_R, start_p = np.stack([np.full((3, 3), np.nan), R]), np.stack([p * np.nan, behind])
    batch = fit_poses(CAMERAS, MODEL, uv, initial=(start_R, start_p))
    assert batch.problems[0].startswith("too few points for a first pose")
    assert batch.problems[1] == "a seen point is behind a camera at the first pose"
    assert np.isnan(batch.p).all() and np.isnan(batch.sd_angles_rad).all()


def test_estimate_pose_refuses_a_point_seen_twice_by_one_camera():
    """Two sightings of one model point by one camera are ambiguous: an error, not a
    silently doubled residual."""
    from gaptrack.errors import GeometryError

    rng = np.random.default_rng(5)
    uv = _observe(np.eye(3), np.array([0.3, 0.0, 0.03]), rng)
    cams = {c.name: c for c in CAMERAS}
    twice = [Sighting("dorsal1", MODEL, uv[0]), Sighting("dorsal1", MODEL[:2], uv[0, :2])]
    with pytest.raises(GeometryError, match="sees a model point twice"):
        estimate_pose(cams, twice)


def test_shape_errors_name_the_expected_shapes():
    """Wrong shapes of the observations, the starting poses or the squares are
    GeometryErrors that say what was expected."""
    from gaptrack.errors import GeometryError

    uv = np.zeros((3, 2, 4, 2))
    with pytest.raises(GeometryError, match=r"uv \(C, N, P, 2\)"):
        fit_poses(CAMERAS, MODEL, uv[:2])
    with pytest.raises(GeometryError, match=r"\(2, 3, 3\) and \(2, 3\)"):
        fit_poses(CAMERAS, MODEL, uv, initial=(np.eye(3), np.zeros(3)))
    with pytest.raises(GeometryError, match="quadruples"):
        fit_poses(CAMERAS, MODEL, uv, squares=[[0, 1, 2, 4]])
