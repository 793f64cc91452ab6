"""Triangulation and 6-DoF tag poses against exact studio geometry."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gaptrack.errors import GeometryError
from gaptrack.geometry import Camera, euler_to_matrix, matrix_to_euler
from gaptrack.reconstruct import estimate_tag_pose, triangulate
from gaptrack.synth.presets import ANIMAL
from gaptrack.tags.codebook import TAG_CORNERS

CAMERAS = {c.name: c for c in ANIMAL.cameras()}
SIZE = ANIMAL.body.tag_size_m


def _tag(yaw=0.2, pitch=0.3, roll=-0.1, p=(0.01, -0.005, 0.012)):
    R = euler_to_matrix(yaw, pitch, roll)
    p = np.asarray(p, dtype=float)
    return R, p, p + SIZE * TAG_CORNERS @ R.T


def test_triangulation_is_exact_and_marks_unseen_points():
    cams = list(CAMERAS.values())
    pts = np.random.default_rng(0).uniform(-0.03, 0.03, (20, 3))
    uv = np.stack([c.project(pts) for c in cams])
    np.testing.assert_allclose(triangulate(cams, uv), pts, atol=1e-9)
    uv[1:, 0] = np.nan  # point 0 seen by one camera only
    uv[0, 1] = np.nan  # point 1 still seen by two
    out = triangulate(cams, uv)
    assert np.isnan(out[0]).all()
    np.testing.assert_allclose(out[1:], pts[1:], atol=1e-9)
    with pytest.raises(GeometryError):
        triangulate(cams, uv[:2])


def test_noise_free_pose_is_exact():
    R, p, world = _tag()
    obs = {n: c.project(world) for n, c in CAMERAS.items()}
    pose = estimate_tag_pose(CAMERAS, obs, SIZE)
    np.testing.assert_allclose(pose.R, R, atol=1e-8)
    np.testing.assert_allclose(pose.p, p, atol=1e-10)
    assert pose.n_cameras == 3 and not pose.single_camera
    assert pose.reproj_rms_px < 1e-6


def test_uncertainty_matches_the_scatter_of_errors():
    """The covariance-based s.d. agrees with the empirical error s.d. within 25 %."""
    rng = np.random.default_rng(1)
    R, p, world = _tag()
    errors, reported = [], []
    for _ in range(150):
        obs = {n: CAMERAS[n].project(world) + rng.normal(0, 0.2, (4, 2))
               for n in ("dorsal1", "dorsal2")}
        pose = estimate_tag_pose(CAMERAS, obs, SIZE, corner_sigma_px=0.05)
        angles = np.array(pose.euler) - np.array(matrix_to_euler(R))
        errors.append(np.r_[pose.p - p, angles])
        reported.append(np.r_[pose.sd_position_m, pose.sd_angles_rad])
    ratio = np.std(errors, axis=0) / np.mean(reported, axis=0)
    assert np.all((ratio > 0.75) & (ratio < 1.25)), ratio


def test_single_camera_falls_back_to_pnp_and_says_so():
    rng = np.random.default_rng(2)
    _, p, world = _tag()
    obs = {"dorsal1": CAMERAS["dorsal1"].project(world) + rng.normal(0, 0.05, (4, 2))}
    pose = estimate_tag_pose(CAMERAS, obs, SIZE)
    assert pose.single_camera and pose.n_cameras == 1
    assert np.linalg.norm(pose.p - p) < 5 * np.linalg.norm(pose.sd_position_m)
    # depth along the viewing ray is the least certain direction
    assert pose.sd_position_m[2] > pose.sd_position_m[:2].max()


def test_bad_inputs():
    _, _, world = _tag()
    with pytest.raises(GeometryError, match="no calibration"):
        estimate_tag_pose(CAMERAS, {"nope": CAMERAS["dorsal1"].project(world)}, SIZE)
    with pytest.raises(GeometryError):
        estimate_tag_pose(CAMERAS, {}, SIZE)


@settings(max_examples=25, deadline=None)
@given(st.floats(-3, 3), st.floats(-1.2, 1.2), st.floats(-3, 3),
       st.tuples(*[st.floats(-1, 1)] * 3))
def test_pose_survives_a_change_of_world_frame(yaw, pitch, roll, shift):
    """Moving the cameras and the tag by the same rigid motion moves the pose with them."""
    M = euler_to_matrix(yaw, pitch, roll)
    d = np.asarray(shift)
    R, p, world = _tag()
    moved = {}
    for n, c in CAMERAS.items():
        # X_cam = R_c X + t_c = R_c M^T (X' - d) + t_c for X' = M X + d
        moved[n] = Camera(n, c.K, c.dist, c.R @ M.T, c.t - c.R @ M.T @ d, c.width, c.height)
    obs = {n: c.project(world) for n, c in CAMERAS.items()}
    pose = estimate_tag_pose(moved, obs, SIZE)
    np.testing.assert_allclose(pose.R, M @ R, atol=1e-7)
    np.testing.assert_allclose(pose.p, M @ p + d, atol=1e-8)


def test_body_pose_fuses_several_tags():
    """The tailed robot's two tags: one body pose from both, and from either alone."""
    from gaptrack.config import load_config
    from gaptrack.reconstruct import Sighting, estimate_pose
    from gaptrack.synth.presets import ROBOT

    cams = {c.name: c for c in ROBOT.cameras()}
    body = load_config("pipelines/tailed-robot.toml").body
    assert len(body.tags) == 2
    np.testing.assert_allclose(body.head, [0.125, 0.0, 0.0])  # anterior-most shell point
    R = euler_to_matrix(0.1, -0.2, 0.05)
    p = np.array([0.05, 0.01, 0.03])
    rng = np.random.default_rng(4)

    def sightings(tags):
        return [Sighting(n, t.corners(), c.project(p + t.corners() @ R.T)
                         + rng.normal(0, 0.1, (4, 2)))
                for t in tags for n, c in cams.items() if n != "lateral"]

    both = estimate_pose(cams, sightings(body.tags))
    front = estimate_pose(cams, sightings(body.tags[1:]))
    assert np.linalg.norm(both.p - p) < 1e-3 and np.linalg.norm(front.p - p) < 1e-3
    # two tags constrain the body better than one
    assert np.all(both.sd_angles_rad <= front.sd_angles_rad)


def test_a_single_tag_body_pose_is_the_tag_pose_moved_by_its_placement():
    """Fitting the body to one tag's corners is the tag's own fit in another model frame:
    the moved tag pose is already the body's optimum (the pose solver starts there), so
    refining from it, or fitting the body from scratch, gives the same pose, residuals
    and uncertainty."""
    from gaptrack.config import load_config
    from gaptrack.reconstruct import Sighting, estimate_pose
    from gaptrack.synth.presets import ROBOT

    cams = {c.name: c for c in ROBOT.cameras()}
    tag = load_config("pipelines/tailed-robot.toml").body.tags[1]
    R, p = euler_to_matrix(0.3, -0.15, 0.1), np.array([0.05, 0.01, 0.03])
    rng = np.random.default_rng(5)
    uv = {n: c.project(p + tag.corners() @ R.T) + rng.normal(0, 0.1, (4, 2))
          for n, c in cams.items()}
    tag_pose = estimate_tag_pose(cams, uv, tag.size_m)
    moved_R = tag_pose.R @ tag.R.T
    moved_p = tag_pose.p - moved_R @ tag.centre
    sightings = [Sighting(n, tag.corners(), c) for n, c in uv.items()]
    refit = estimate_pose(cams, sightings, initial=(moved_R, moved_p))
    scratch = estimate_pose(cams, sightings)
    np.testing.assert_allclose(moved_p, p, atol=2e-3)
    for fit in (refit, scratch):
        np.testing.assert_allclose(fit.R, moved_R, atol=1e-9)
        np.testing.assert_allclose(fit.p, moved_p, atol=1e-10)
        assert fit.reproj_rms_px == pytest.approx(tag_pose.reproj_rms_px, rel=1e-9)
    np.testing.assert_allclose(scratch.sd_position_m, refit.sd_position_m, rtol=1e-6)
    np.testing.assert_allclose(scratch.sd_angles_rad, refit.sd_angles_rad, rtol=1e-6)


def test_two_tag_body_through_the_pose_solver(monkeypatch):
    """The pose solver on the tailed robot's two tags, frame by frame: both tags seen (one
    joint body fit), one tag seen (its pose moved by its placement), one tag in a single
    camera beside the other in two, none seen (a NaN row); detections of a camera with no
    video or calibration are left out with one warning."""
    import pandas as pd

    import gaptrack.reconstruct.run as run
    from gaptrack.config import load_config
    from gaptrack.reconstruct import Sighting, estimate_pose
    from gaptrack.synth.presets import ROBOT

    config = load_config("pipelines/tailed-robot.toml")
    body, track = config.body, config.track
    cams = {c.name: c for c in ROBOT.cameras()}
    monkeypatch.setattr(run, "probe", lambda path: type("Info", (), {"n_frames": 5}))
    rng = np.random.default_rng(8)
    R = euler_to_matrix(0.1, -0.2, 0.05)
    p = np.array([0.05, 0.01, 0.03])
    seen = {0: {0: list(cams), 1: list(cams)}, 1: {0: list(cams)}, 2: {1: list(cams)},
            3: {0: ["dorsal1", "dorsal2"], 1: ["lateral"]}, 4: {}}
    rows, sightings = [], {}
    for f, tags in seen.items():
        sightings[f] = []
        for t, names in tags.items():
            tag = body.tags[t]
            for name in [*names, "overhead"]:  # "overhead": no video, no calibration
                cam = cams.get(name, cams["dorsal1"])
                uv = cam.project(p + tag.corners() @ R.T) + rng.normal(0, 0.1, (4, 2))
                rows.append({"camera": name, "frame": f, "tag_id": tag.tag_id,
                             **{f"{a}{i}": uv[i, k] for i in range(4)
                                for k, a in enumerate("uv")}})
                if name in cams:
                    sightings[f].append(Sighting(name, tag.corners(), uv))
    by_camera = {name: Path(f"{name}.mp4") for name in cams}
    _, table, warnings, _ = run.estimate_poses(pd.DataFrame(rows), by_camera,
                                            list(cams.values()), config)
    assert table.n_tags.tolist() == [2, 1, 1, 2, 0]
    assert table.loc[4, "n_cameras"] == 0 and np.isnan(table.loc[4, "com_x_m"])
    assert warnings == ["detections of camera(s) overhead ignored: no video or calibration "
                        "of them in this trial"]
    for f in range(4):
        expected = estimate_pose(cams, sightings[f])
        com = table.loc[f, ["com_x_m", "com_y_m", "com_z_m"]].to_numpy(float)
        np.testing.assert_allclose(com, track.to_track(expected.p), atol=1e-10)
        yaw, pitch, roll = matrix_to_euler(track.rotation_to_track(expected.R))
        np.testing.assert_allclose(table.loc[f, ["yaw_deg", "pitch_deg", "roll_deg"]]
                                   .to_numpy(float), np.degrees([yaw, pitch, roll]),
                                   atol=1e-7)
        np.testing.assert_allclose(com, track.to_track(p), atol=2e-3)
