"""The batched pose fit (``fit_poses``) against scipy's least squares, frame by frame."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from gaptrack.geometry import euler_to_matrix
from gaptrack.reconstruct.pose import Sighting, estimate_pose, fit_poses
from gaptrack.synth.presets import ROBOT
from gaptrack.tags.codebook import TAG_CORNERS

CAMERAS = ROBOT.cameras()  # with lens distortion
MODEL = 0.02 * TAG_CORNERS


def _observe(R, p, rng, sigma_px=0.3, model=MODEL):
    """Noisy pixels (C, P, 2) of the model at pose ``R``, ``p`` in every camera."""
    world = p + model @ R.T
    return np.stack([c.project(world) + rng.normal(0, sigma_px, (len(model), 2))
                     for c in CAMERAS])


def _scipy_fit(uv, R0, p0, sigma_floor=0.1):
    """The reference: one frame's fit by scipy.optimize.least_squares (central-difference
    Jacobian, every tolerance at its floor), then its covariance from central differences
    in the tangent at the optimum."""
    seen = np.isfinite(uv).all(axis=-1)

    def residuals(x, R_ref, p_ref):
        R = R_ref @ Rotation.from_rotvec(x[:3]).as_matrix()
        world = p_ref + x[3:] + MODEL @ R.T
        return np.concatenate([(c.project(world) - uv[k])[seen[k]].ravel()
                               for k, c in enumerate(CAMERAS)])

    fit = least_squares(residuals, np.zeros(6), args=(R0, p0), method="trf", jac="3-point",
                        ftol=1e-15, xtol=1e-15, gtol=1e-15)
    R = R0 @ Rotation.from_rotvec(fit.x[:3]).as_matrix()
    p = p0 + fit.x[3:]
    h = 1e-7
    J = np.stack([(residuals(h * e, R, p) - residuals(-h * e, R, p)) / (2 * h)
                  for e in np.eye(6)], axis=1)
    res = residuals(np.zeros(6), R, p)
    sigma2 = max(res @ res / (res.size - 6), sigma_floor**2)
    cov = sigma2 * np.linalg.inv(J.T @ J)
    return R, p, np.sqrt(np.mean(res**2)), np.sqrt(np.diag(cov)[3:])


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
        R, p, rms, sd_p = _scipy_fit(uv[:, i], R_true, p_true)
        # within 1e-5 standard deviations of scipy's optimum (the stopping tolerance)
        turn = np.linalg.norm(Rotation.from_matrix(R.T @ batch.R[i]).as_rotvec())
        assert turn <= 1e-5 * batch.sd_angles_rad[i].min()
        assert np.linalg.norm(batch.p[i] - p) <= 1e-5 * sd_p.min()
        assert batch.reproj_rms_px[i] == pytest.approx(rms, rel=1e-9)
        np.testing.assert_allclose(batch.sd_position_m[i], sd_p, rtol=1e-5)
    assert batch.n_cameras.tolist() == [3, 2, 3, 3]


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
    from gaptrack.errors import GeometryError

    rng = np.random.default_rng(5)
    uv = _observe(np.eye(3), np.array([0.3, 0.0, 0.03]), rng)
    cams = {c.name: c for c in CAMERAS}
    twice = [Sighting("dorsal1", MODEL, uv[0]), Sighting("dorsal1", MODEL[:2], uv[0, :2])]
    with pytest.raises(GeometryError, match="sees a model point twice"):
        estimate_pose(cams, twice)


def test_shape_errors_name_the_expected_shapes():
    from gaptrack.errors import GeometryError

    with pytest.raises(GeometryError, match=r"uv \(C, N, P, 2\)"):
        fit_poses(CAMERAS, MODEL, np.zeros((2, 1, 4, 2)))
