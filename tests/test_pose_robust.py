"""Poses that must not be plausible wrong numbers (issue 17): a body tag whose corners
disagree with the other tags, and a single-camera tag's mirror-image pose."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import gaptrack.reconstruct.run as run
from gaptrack.config import load_config
from gaptrack.geometry import Camera, euler_to_matrix, matrix_to_euler
from gaptrack.reconstruct.pose import fit_poses, fit_poses_robust
from gaptrack.synth.presets import ROBOT
from gaptrack.tags.placement import TagPlacement

PIPELINES = Path(__file__).resolve().parents[1] / "pipelines"
ROBOT_CAMERAS = ROBOT.cameras()
TAILED = load_config(PIPELINES / "tailed-robot.toml")
ANIMAL = load_config(PIPELINES / "animal.toml")
THIRD_TAG = TagPlacement(77, 0.04, euler_to_matrix(0.0, 0.0, 0.3),
                         np.array([0.0, -0.06, 0.02]))
THREE_TAGS = dataclasses.replace(TAILED, body=dataclasses.replace(
    TAILED.body, tags=(*TAILED.body.tags, THIRD_TAG)))
# a camera straight above the track and one from the side: a body pitched by 5 degrees
# shows its tag nearly face-on to the first
TOP = Camera.look_at("dorsal1", [0.0, 0.0, 0.5], [0.0, 0.0, 0.0], width=1280, height=1024,
                     focal_px=5000.0, up=(1.0, 0.0, 0.0))
SIDE = Camera.look_at("dorsal2", [0.35, -0.3, 0.35], [0.0, 0.0, 0.0], width=1280,
                      height=1024, focal_px=5000.0)


def _corners(cameras, config, R, p, rng, sigma_px):
    """Noisy pixels (C, N, 4 T, 2) of the body's T tags at body poses R (N, 3, 3), p (N, 3)."""
    model = np.vstack([tag.corners() for tag in config.body.tags])
    world = p[:, None] + np.einsum("nij,pj->npi", R, model)
    return np.stack([c.project(world) for c in cameras]) + rng.normal(
        0, sigma_px, (len(cameras), *world.shape[:2], 2))


def _detections(cameras, config, uv, keep=None) -> pd.DataFrame:
    """The detections table of pixels (C, N, 4 T, 2); ``keep(c, frame)`` says whether
    camera ``c`` saw the frame (default: every camera every frame)."""
    rows = []
    for c, cam in enumerate(cameras):
        for f in range(uv.shape[1]):
            if keep is not None and not keep(c, f):
                continue
            for t, tag in enumerate(config.body.tags):
                q = uv[c, f, 4 * t:4 * t + 4]
                rows.append({"camera": cam.name, "frame": f, "tag_id": tag.tag_id,
                             **{f"{a}{i}": q[i, k] for i in range(4)
                                for k, a in enumerate("uv")}})
    return pd.DataFrame(rows)


def _estimate(monkeypatch, cameras, config, detections, n_frames):
    monkeypatch.setattr(run, "probe", lambda path: type("Info", (), {"n_frames": n_frames}))
    by_camera = {c.name: Path(f"{c.name}.mp4") for c in cameras}
    return run.estimate_poses(detections, by_camera, list(cameras), config)


def _rotations(table: pd.DataFrame) -> np.ndarray:
    return euler_to_matrix(*np.radians(table[["yaw_deg", "pitch_deg", "roll_deg"]]
                                       .to_numpy(float).T))


def _angle_deg(A, B) -> np.ndarray:
    return np.degrees(np.linalg.norm(
        Rotation.from_matrix(np.swapaxes(A, -1, -2) @ B).as_rotvec(), axis=-1))


def _random_poses(rng, n):
    R = np.stack([euler_to_matrix(rng.uniform(-0.4, 0.4), rng.uniform(-0.3, 0.3),
                                  rng.uniform(-0.2, 0.2)) for _ in range(n)])
    return R, np.column_stack([rng.uniform(-0.02, 0.05, n), rng.uniform(-0.02, 0.02, n),
                               np.full(n, 0.03)])


@pytest.mark.parametrize("config, bad", [(TAILED, 1), (THREE_TAGS, 2), (THREE_TAGS, 0)],
                         ids=["two tags", "three tags, third bad", "three tags, first bad"])
def test_a_tag_displaced_in_every_camera_is_left_out(monkeypatch, config, bad):
    """One tag's corners 20 px off in every camera (a misread or misplaced detection):
    the body pose is that of the other tags, within the normal accuracy of the truth, the
    column ``n_tags_dropped`` and one warning say so. Fitting all tags as they come is
    6 mm and several degrees off."""
    rng = np.random.default_rng(11)
    n = 12
    R, p = _random_poses(rng, n)
    uv = _corners(ROBOT_CAMERAS, config, R, p, rng, 0.2)
    uv[:, :, 4 * bad:4 * bad + 4] += [20.0, 0.0]
    _, body, warnings, _ = _estimate(monkeypatch, ROBOT_CAMERAS, config,
                                  _detections(ROBOT_CAMERAS, config, uv), n)
    assert body.n_tags.tolist() == [len(config.body.tags)] * n
    assert body.n_tags_dropped.tolist() == [1] * n
    bad_id = config.body.tags[bad].tag_id
    assert [w for w in warnings if "disagree" in w] == [
        f"body: {n} frame(s) with a tag whose corners disagree with the other tags, left "
        f"out of the body fit (tag {bad_id}: {n})"]
    com = body[["com_x_m", "com_y_m", "com_z_m"]].to_numpy(float)
    assert np.abs(com - p).max() < 1e-3
    assert _angle_deg(_rotations(body), R).max() < 0.5
    assert body.reproj_rms_px.max() < 0.5
    # the same as fitting the good tags alone
    good = uv.copy()
    good[:, :, 4 * bad:4 * bad + 4] = np.nan
    model = np.vstack([tag.corners() for tag in config.body.tags])
    alone = fit_poses(ROBOT_CAMERAS, model, good)
    np.testing.assert_allclose(com, alone.p, atol=1e-9)
    # what the fit of all tags would have given
    naive = fit_poses(ROBOT_CAMERAS, model, uv)
    assert np.linalg.norm(naive.p - p, axis=1).mean() > 3e-3


def test_a_tag_detected_in_another_place_is_left_out_of_three():
    """A self-consistent wrong tag (its corners those of a tag 3 cm and 25 degrees away,
    so its own fit is fine): the other two tags agree, and it is left out."""
    rng = np.random.default_rng(12)
    R, p = _random_poses(rng, 10)
    model = np.vstack([tag.corners() for tag in THREE_TAGS.body.tags])
    uv = _corners(ROBOT_CAMERAS, THREE_TAGS, R, p, rng, 0.2)
    moved_R = R @ euler_to_matrix(0.0, 0.0, np.radians(25.0))
    wrong = _corners(ROBOT_CAMERAS, THREE_TAGS, moved_R, p + np.array([0.03, 0.0, 0.0]), rng, 0.2)
    uv[:, :, 8:] = wrong[:, :, 8:]
    fit = fit_poses_robust(ROBOT_CAMERAS, model, uv,
                           groups=[range(0, 4), range(4, 8), range(8, 12)])
    assert fit.dropped.tolist() == [[False, False, True]] * 10
    assert not fit.unresolved.any()
    assert np.abs(fit.poses.p - p).max() < 1e-3
    assert _angle_deg(fit.poses.R, R).max() < 0.5


def test_two_disagreeing_tags_with_no_one_to_blame_keep_their_error(monkeypatch):
    """Two tags that each fit well on their own but not together: neither can be blamed,
    so the joint fit stays, with its high RMS for the kinematics to reject, and a
    warning; nothing is dropped."""
    rng = np.random.default_rng(13)
    n = 6
    R, p = _random_poses(rng, n)
    uv = _corners(ROBOT_CAMERAS, TAILED, R, p, rng, 0.2)
    wrong = _corners(ROBOT_CAMERAS, TAILED, R, p + np.array([0.02, 0.0, 0.0]), rng, 0.2)
    uv[:, :, 4:] = wrong[:, :, 4:]
    poses, body, warnings, _ = _estimate(monkeypatch, ROBOT_CAMERAS, TAILED,
                                      _detections(ROBOT_CAMERAS, TAILED, uv), n)
    assert (body.n_tags_dropped == 0).all()
    assert (body.reproj_rms_px > 5).all()
    assert (poses.reproj_rms_px < 0.5).all()  # each tag's own fit is fine
    assert [w for w in warnings if "disagree" in w] == [
        f"body: {n} frame(s) whose tags disagree with no single tag to blame, kept with "
        f"their reprojection error (up to {body.reproj_rms_px.max():.1f} px; frames 0-5)"]


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from([0.0, 0.1, 0.3]),
       st.sampled_from(["two tags", "three tags", "three tags, one hidden"]))
def test_a_clean_multi_tag_fit_is_unchanged(seed, sigma_px, case):
    """Tags that agree (noise up to 0.3 px, some corners unseen, a tag hidden from every
    camera): the robust fit is the plain fit, bit for bit, and drops nothing."""
    rng = np.random.default_rng(seed)
    config = TAILED if case == "two tags" else THREE_TAGS
    R, p = _random_poses(rng, 8)
    model = np.vstack([tag.corners() for tag in config.body.tags])
    uv = _corners(ROBOT_CAMERAS, config, R, p, rng, sigma_px)
    uv[0, :3, :5] = np.nan  # some corners unseen by one camera
    if case == "three tags, one hidden":
        uv[:, 4:6, 8:] = np.nan
    groups = [range(4 * t, 4 * t + 4) for t in range(len(config.body.tags))]
    robust = fit_poses_robust(ROBOT_CAMERAS, model, uv, groups=groups)
    plain = fit_poses(ROBOT_CAMERAS, model, uv)
    assert not robust.dropped.any() and not robust.unresolved.any()
    for name in ("R", "p", "reproj_rms_px", "sd_position_m", "sd_angles_rad", "n_cameras"):
        assert np.array_equal(getattr(robust.poses, name), getattr(plain, name)), name
    assert robust.poses.problems == plain.problems


def _face_on_trial(seed, n=200, every=8):
    """The animal's tag pitched by 5 +- 1 degrees below a camera looking straight down,
    0.3 px corner noise; every ``every``-th frame also seen by a side camera. Returns
    detections, the true body rotations and whether each frame has the side camera."""
    rng = np.random.default_rng(seed)
    f = np.arange(n)
    pitch = np.radians(5.0 + np.sin(2 * np.pi * f / 100))
    R = np.stack([euler_to_matrix(0.3 + 0.002 * k, b, 0.0) for k, b in zip(f, pitch,
                                                                         strict=True)])
    p = np.column_stack([-0.02 + 1e-4 * f, np.zeros(n), np.full(n, 0.005)])
    uv = _corners([TOP, SIDE], ANIMAL, R, p, rng, 0.3)
    both = f % every == 0
    return _detections([TOP, SIDE], ANIMAL, uv, keep=lambda c, k: c == 0 or both[k]), R, both


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_face_on_tag_in_one_camera_never_flips_its_pitch(monkeypatch, seed):
    """Single-camera frames of a nearly face-on tag, two-camera frames every 8th frame:
    no kept pitch is the mirror image's (sign flipped); frames the neighbours cannot
    decide have no pose and are counted in a warning; the errors of the kept frames
    scatter as their reported s.d. says (the code before took the mirror image in 22 %
    of the single-camera frames, 4.5 degrees scatter against 1.2 reported)."""
    det, R_true, both = _face_on_trial(seed)
    poses, body, warnings, _ = _estimate(monkeypatch, [TOP, SIDE], ANIMAL, det, len(both))
    true_pitch = np.degrees(matrix_to_euler(R_true)[1])
    expected_warnings = []
    for name, table in (("tag 2615", poses), ("body", body)):
        kept = ~both & np.isfinite(table.pitch_deg.to_numpy())
        pitch = table.pitch_deg.to_numpy()[kept]
        assert (np.abs(pitch - true_pitch[kept]) < np.abs(pitch + true_pitch[kept])).all()
        assert kept.sum() >= 0.85 * (~both).sum()
        error = pitch - true_pitch[kept]
        assert 0.7 < np.std(error) / np.mean(table.sd_pitch_deg.to_numpy()[kept]) < 1.4
        dropped = ~both & ~kept
        assert (table.n_cameras.to_numpy()[dropped] == 0).all()
        if dropped.any():
            expected_warnings.append(f"{name}: {dropped.sum()} single-camera frame(s) left "
                                     "without a pose: two mirror-image poses fit")
    mirror_warnings = [w for w in warnings if "mirror-image" in w]
    assert len(mirror_warnings) == len(expected_warnings)
    for got, start in zip(mirror_warnings, expected_warnings, strict=True):
        assert got.startswith(start)


def test_ambiguous_frames_with_no_neighbour_to_decide_have_no_pose(monkeypatch):
    """The same tag seen by one camera only: nothing tells the two images apart, so no
    frame gets a pose (rather than a coin flip of the noise), and the warning says so."""
    det, R_true, _ = _face_on_trial(3, n=40, every=1)
    det = det[det.camera == "dorsal1"]
    poses, body, warnings, _ = _estimate(monkeypatch, [TOP, SIDE], ANIMAL, det, len(R_true))
    assert body.pitch_deg.isna().all() and poses.pitch_deg.isna().all()
    assert (body.n_tags == 1).all() and (body.n_cameras == 0).all()
    assert warnings[0] == (
        "tag 2615: 40 single-camera frame(s) left without a pose: two mirror-image poses "
        "fit equally well and no unambiguous frame within 25 frames tells them apart "
        "(frames 0-39; 0 other such frame(s) decided by their neighbours)")


def test_mirror_decisions_do_not_depend_on_how_frames_arrive(monkeypatch):
    """Frames fitted in chunks as detection segments arrive give the tables of one fit of
    all frames: an ambiguous frame fitted in one chunk (9-12, before the two-camera
    frame 16 is in) stays undecided until all frames are in, then takes the right
    image."""
    det, R_true, _ = _face_on_trial(4, n=60)
    n = len(R_true)
    expected = _estimate(monkeypatch, [TOP, SIDE], ANIMAL, det, n)
    solver = run.PoseSolver({c.name: Path(f"{c.name}.mp4") for c in (TOP, SIDE)},
                            [TOP, SIDE], ANIMAL)
    for camera, (start, stop) in [("dorsal1", (0, 13)), ("dorsal2", (0, 30)),
                                  ("dorsal1", (13, 41)), ("dorsal2", (30, None)),
                                  ("dorsal1", (41, None))]:
        part = det[(det.camera == camera) & (det.frame >= start)
                   & (det.frame < (n if stop is None else stop))]
        solver.add_segment(camera, (start, stop), part)
        if camera == "dorsal2" and start == 0:
            assert sorted(solver.solved) == list(range(13))
            assert all("_mirror" in solver.solved[f][1] for f in range(9, 13))
    got = solver.finish()
    pitch = got[1].pitch_deg.to_numpy()[9:13]
    true_pitch = np.degrees(matrix_to_euler(R_true[9:13])[1])
    assert (np.abs(pitch - true_pitch) < 3).all()
    pd.testing.assert_frame_equal(got[0], expected[0], rtol=1e-12, atol=1e-12)
    pd.testing.assert_frame_equal(got[1], expected[1], rtol=1e-12, atol=1e-12)
    assert got[2] == expected[2]


@pytest.mark.parametrize("tilt_deg, noise_px, ambiguous", [(5.0, 0.3, True),
                                                           (45.0, 0.05, False)])
def test_fit_poses_returns_the_mirror_image_of_an_ambiguous_single_camera_pose(
        tilt_deg, noise_px, ambiguous):
    """A nearly face-on tag in one camera: the pose comes with its mirror image, and the
    truth is near one of the two; a strongly tilted tag has no mirror image that fits."""
    rng = np.random.default_rng(5)
    n = 50
    R = np.stack([euler_to_matrix(rng.uniform(-3, 3), np.radians(tilt_deg), 0.0)
                  for _ in range(n)])
    p = np.column_stack([rng.uniform(-0.02, 0.02, (n, 2)), np.zeros(n)])
    uv = _corners([TOP], ANIMAL, R, p, rng, noise_px)
    batch = fit_poses([TOP], ANIMAL.body.tags[0].corners(), uv)
    assert batch.ambiguous.all() == ambiguous and batch.ambiguous.any() == ambiguous
    nearest = np.minimum(_angle_deg(batch.R, R),
                         _angle_deg(batch.mirror.R, R) if ambiguous else np.inf)
    assert nearest.max() < 8 * np.degrees(np.linalg.norm(batch.sd_angles_rad, axis=1)).max()
    pose = batch.pose(0)
    assert (pose.mirror is not None) == ambiguous and pose.single_camera
