"""Hinged body segments (issue 20): their config, the per-frame angle fit with the body
pose held, and the segments table of a reconstructed trial.

Exact corners come from projecting known body and tail poses through the studio robot's
cameras; tags facing away from a camera (or seen at a grazing angle) are not seen by it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

import gaptrack.reconstruct.run as run
from gaptrack.body.model import segment_rotation
from gaptrack.config import load_config
from gaptrack.errors import ConfigError, OutputExistsError
from gaptrack.geometry import euler_to_matrix
from gaptrack.io.tables import SEGMENTS
from gaptrack.reconstruct.pose import fit_poses
from gaptrack.reconstruct.segments import fit_segment, segment_warnings, segments_table
from gaptrack.synth.presets import preset
from gaptrack.tags.codebook import TAG_CORNERS

PIPELINES = Path(__file__).resolve().parents[1] / "pipelines"
TAILED = load_config(PIPELINES / "tailed-robot.toml")
TAIL = TAILED.body.segments[0]
FREE_TAIL = dataclasses.replace(TAIL, rotation="free")
CAMERAS = preset("robot").cameras()
FACING = 0.2
"""A tag is seen by a camera when the cosine between its normal and the line of sight to the
camera exceeds this."""


def _body_poses(rng, n):
    """Body poses of an approach near the gap: (R (n, 3, 3), p (n, 3))."""
    R = euler_to_matrix(rng.uniform(-0.3, 0.3, n), rng.uniform(-0.25, 0.25, n),
                        rng.uniform(-0.15, 0.15, n))
    p = np.column_stack([rng.uniform(-0.3, 0.1, n), rng.uniform(-0.05, 0.05, n),
                         np.full(n, 0.04)])
    return R, p


def _tag_world(tags, hinge, R_b, p_b, angles):
    """World corners (n, 4 T, 3) and normals (n, T, 3) of tags on a hinge at ``angles``
    (n, 3: lateral, angle, twist); ``hinge`` None: tags on the body itself."""
    model = np.vstack([t.corners() for t in tags])
    normals = np.array([t.R[:, 2] for t in tags])
    R = R_b if hinge is None else R_b @ segment_rotation(*angles.T)
    local = (np.einsum("nij,pj->npi", R, model) if hinge is None else np.einsum(
        "nij,npj->npi", R_b, hinge + np.einsum("nij,pj->npi",
                                               segment_rotation(*angles.T), model)))
    return p_b[:, None] + local, np.einsum("nij,tj->nti", R, normals)


def _project(world, normals, rng, sigma_px=0.1):
    """Noisy pixels (C, n, 4 T, 2); NaN where a tag faces away from the camera."""
    n, n_tags = normals.shape[:2]
    centres = world.reshape(n, n_tags, 4, 3).mean(axis=2)
    out = []
    for cam in CAMERAS:
        uv = cam.project(world) + rng.normal(0, sigma_px, (*world.shape[:2], 2))
        sight = -cam.R.T @ cam.t - centres
        sight /= np.linalg.norm(sight, axis=-1, keepdims=True)
        facing = np.einsum("nti,nti->nt", normals, sight) > FACING
        uv[~np.repeat(facing, 4, axis=1)] = np.nan
        out.append(uv)
    return np.stack(out)


def _tail_pixels(segment, R_b, p_b, angles, rng, sigma_px=0.1):
    return _project(*_tag_world(segment.tags, segment.hinge, R_b, p_b, angles), rng,
                    sigma_px)


def _tag_rotations(segment, uv):
    """The tags' own fitted world rotations (n, T, 3, 3), as the pipeline hands them over."""
    return np.stack([fit_poses(CAMERAS, tag.size_m * TAG_CORNERS, uv[:, :, 4 * t:4 * t + 4]).R
                     for t, tag in enumerate(segment.tags)], axis=1)


def _sagittal(angle_deg):
    a = np.radians(np.asarray(angle_deg, dtype=float))
    return np.column_stack([np.zeros_like(a), a, np.zeros_like(a)])


def _wrapped_deg(a):
    return np.degrees(np.angle(np.exp(1j * a)))


# --- config ---------------------------------------------------------------------------

BODY = """
[session]
fps = 500.0
cameras = ["dorsal1"]
[track]
[body]
length_m = 0.25
mass_kg = 0.2
hip_height_m = 0.025
width_m = 0.1
height_m = 0.05
head_m = [0.125, 0.0, 0.0]
[[body.tags]]
id = 1
size_m = 0.05
position_m = [0.0, 0.0, 0.02]
"""
SEGMENT = """
[[body.segments]]
name = "tail"
hinge_m = [-0.065, 0.0, 0.035]
rotation = "sagittal"
[[body.segments.tags]]
id = 2
size_m = 0.038
position_m = [-0.06, 0.0, 0.006]
"""


def _load(tmp_path, text):
    path = tmp_path / "p.toml"
    path.write_text(text)
    return load_config(path)


def test_the_tailed_robot_config():
    body = TAILED.body
    assert body.tag_ids == [1039, 2615]
    assert body.all_tag_ids == [1039, 2615, 404, 418, 424]
    assert TAILED.tag_ids == [404, 418, 424, 1039, 2615]
    assert TAIL.name == "tail" and TAIL.rotation == "sagittal"
    np.testing.assert_array_equal(TAIL.hinge, [-0.065, 0.0, 0.035])
    dorsal, ventral, tip = TAIL.tags
    np.testing.assert_allclose(dorsal.R[:, 2], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(ventral.R[:, 2], [0, 0, -1], atol=1e-15)
    np.testing.assert_allclose(tip.R[:, 2], [-1, 0, 0], atol=1e-15)  # faces backwards
    assert run.detection_options(dataclasses.replace(TAILED, codebook=None)).ids == tuple(
        TAILED.tag_ids)


def test_a_positive_angle_lifts_a_backward_segment():
    a = np.radians(30.0)
    np.testing.assert_allclose(segment_rotation(0.0, a, 0.0) @ [-1.0, 0.0, 0.0],
                               [-np.cos(a), 0.0, np.sin(a)], atol=1e-15)


@pytest.mark.parametrize(("change", "message", "key"), [
    (lambda s: s.replace('rotation = "sagittal"', 'rotation = "hinge"'),
     "rotation must be one of sagittal, free", "body.segments[0].rotation"),
    (lambda s: s.replace('name = "tail"\n', ""), r"missing key body.segments\[0\].name",
     "body.segments[0].name"),
    (lambda s: s.replace("hinge_m = [-0.065, 0.0, 0.035]\n", ""),
     r"missing key body.segments\[0\].hinge_m", "body.segments[0].hinge_m"),
    (lambda s: s.replace("hinge_m", "hinge"), r"unknown key body.segments\[0\].hinge \(",
     "body.segments[0].hinge"),
    (lambda s: s.replace("position_m = [-0.06", "place_m = [-0.06"),
     r"unknown key body.segments\[0\].tags\[0\].place_m", "body.segments[0].tags[0].place_m"),
    (lambda s: s.replace("id = 2\n", "id = 1\n"),
     r"body.segments\[0\].tags\[0\].id: tag 1 appears twice on the body \(also in body.tags",
     "body.segments[0].tags[0].id"),
    (lambda s: s + SEGMENT.replace("id = 2", "id = 3"),
     "segment 'tail' appears twice", "body.segments[1].name"),
    (lambda s: s + SEGMENT.replace('"tail"', '"tail2"'),
     r"tag 2 appears twice on the body \(also in body.segments\[0\].tags",
     "body.segments[1].tags[0].id"),
    (lambda s: s.split("[[body.segments.tags]]")[0],
     r"the segment needs at least one \[\[body.segments\[0\].tags\]\]",
     "body.segments[0].tags"),
])
def test_segment_config_errors(tmp_path, change, message, key):
    with pytest.raises(ConfigError, match=message) as info:
        _load(tmp_path, change(BODY + SEGMENT))
    assert info.value.key == key


def test_individuals_inherit_or_replace_segments_and_keep_tag_ids_distinct(tmp_path):
    text = BODY + SEGMENT + """
[individuals.A]
[[individuals.A.tags]]
id = 10
size_m = 0.05
position_m = [0.0, 0.0, 0.02]
[individuals.B]
[[individuals.B.tags]]
id = 20
size_m = 0.05
position_m = [0.0, 0.0, 0.02]
[[individuals.B.segments]]
name = "tail"
hinge_m = [-0.07, 0.0, 0.03]
[[individuals.B.segments.tags]]
id = 21
size_m = 0.038
position_m = [-0.06, 0.0, 0.006]
"""
    with pytest.raises(ConfigError, match="tag 2 is on individuals 'A' and 'B'"):
        # B inherits nothing here: both carry the default tail's tag 2 otherwise
        _load(tmp_path, text.replace("id = 21", "id = 2"))
    config = _load(tmp_path, text)
    a, b = config.individuals["A"], config.individuals["B"]
    assert a.all_tag_ids == [10, 2] and b.all_tag_ids == [20, 21]
    np.testing.assert_array_equal(b.segments[0].hinge, [-0.07, 0.0, 0.03])
    assert config.tag_ids == [2, 10, 20, 21]
    detections = pd.DataFrame({"tag_id": [21, 21, 21]})  # only B's tail was seen
    assert run.identify_individual(detections, config.individuals) == "B"


# --- the fit ---------------------------------------------------------------------------

def test_sagittal_angle_within_a_fifth_of_a_degree_over_the_whole_circle():
    """0.1 px corner noise, any body pose near the gap, any tail angle: every fitted angle
    is within 0.2 deg (measured: max 0.07, RMS 0.02 deg), and the reported sd matches the
    scatter."""
    rng = np.random.default_rng(0)
    n = 300
    R_b, p_b = _body_poses(rng, n)
    truth = _sagittal(rng.uniform(-180, 180, n))
    uv = _tail_pixels(TAIL, R_b, p_b, truth, rng)
    fit = fit_segment(CAMERAS, TAIL, R_b, p_b, uv)
    seen = fit.n_tags > 0
    assert seen.mean() > 0.9
    assert np.isfinite(fit.angles_rad[seen]).all() and (fit.n_cameras[seen] > 0).all()
    err = _wrapped_deg(fit.angles_rad[seen, 1] - truth[seen, 1])
    assert np.abs(err).max() < 0.2
    np.testing.assert_array_equal(fit.angles_rad[seen][:, [0, 2]], 0.0)
    z = err / np.degrees(fit.sd_angle_rad[seen])
    assert 0.7 < np.std(z) < 1.4
    assert np.abs(fit.reproj_rms_px[seen] - 0.1).max() < 0.06
    assert not fit.dropped.any() and not fit.unresolved.any()


def test_the_paper_tail_motion_is_recovered_with_its_speed():
    """The tail rests at +100 deg and swings back at 315 deg/s to +55 deg; the table's
    angle is within 0.2 deg and its angular velocity, the 4-frame mean of the central
    difference, within 5 deg/s of the true speed away from the two corners (measured 2.3)."""
    rng = np.random.default_rng(1)
    fps, n = 500.0, 120
    t = np.arange(n) / fps
    angle = np.clip(100.0 - 315.0 * np.clip(t - 0.04, 0, None), 55.0, None)
    R_b, p_b = _body_poses(rng, 1)
    R_b, p_b = np.repeat(R_b, n, axis=0), np.repeat(p_b, n, axis=0) + np.outer(t, [0.5, 0, 0])
    uv = _tail_pixels(TAIL, R_b, p_b, _sagittal(angle), rng)
    table = segments_table(TAILED.body, [fit_segment(CAMERAS, TAIL, R_b, p_b, uv)],
                           np.arange(n), fps)
    assert list(table.columns) == SEGMENTS.names and (table.segment == "tail").all()
    assert np.abs(table.angle_deg - angle).max() < 0.2
    speed = np.gradient(angle, 1 / fps)
    steady = (np.abs(speed - np.roll(speed, 3)) < 1e-9) & (np.abs(speed - np.roll(speed, -3))
                                                           < 1e-9)
    steady[:3] = steady[-3:] = False
    assert steady[speed < 0].sum() > 30 and steady[speed == 0].sum() > 30
    assert np.abs(table.angular_velocity_deg_s[steady] - speed[steady]).max() < 5.0
    # the same smoothing as the kinematics: a 4-frame mean of the central difference
    raw = np.gradient(table.angle_deg.to_numpy(), 1 / fps)
    expected = np.full(n, np.nan)
    expected[2:n - 1] = np.convolve(raw, np.ones(4) / 4, mode="valid")
    np.testing.assert_allclose(table.angular_velocity_deg_s, expected, rtol=1e-12, atol=1e-9)


def test_angles_are_unwrapped_through_180_degrees():
    rng = np.random.default_rng(2)
    n = 60
    angle = np.linspace(150.0, 215.0, n)  # past +180: the principal value jumps to -180
    R_b, p_b = _body_poses(rng, 1)
    R_b, p_b = np.repeat(R_b, n, axis=0), np.repeat(p_b, n, axis=0)
    uv = _tail_pixels(TAIL, R_b, p_b, _sagittal(angle), rng)
    table = segments_table(TAILED.body, [fit_segment(CAMERAS, TAIL, R_b, p_b, uv)],
                           np.arange(n), 500.0)
    assert np.abs(table.angle_deg - angle).max() < 0.2
    assert np.abs(np.diff(table.angle_deg)).max() < 2.0
    assert table.angular_velocity_deg_s.abs().max() < 1000


def test_a_free_hinge_recovers_all_three_angles():
    """Lateral and twist within +-20 deg, any angle: the fitted rotation is within 0.3 deg
    of the truth (measured: max 0.22, RMS 0.07 deg), the angle itself within 0.2 deg, and
    lateral and twist within 0.5 deg away from the angle +-90 deg, where Rz Ry Rx cannot
    tell lateral from twist (gimbal lock: only their sum or difference is defined)."""
    rng = np.random.default_rng(3)
    n = 300
    R_b, p_b = _body_poses(rng, n)
    truth = np.column_stack([rng.uniform(-0.35, 0.35, n), np.radians(rng.uniform(-180, 180, n)),
                             rng.uniform(-0.35, 0.35, n)])
    uv = _tail_pixels(FREE_TAIL, R_b, p_b, truth, rng)
    fit = fit_segment(CAMERAS, FREE_TAIL, R_b, p_b, uv, tag_R=_tag_rotations(FREE_TAIL, uv))
    ok = np.isfinite(fit.angles_rad).all(axis=1)
    assert ok.mean() > 0.9 and (ok == (fit.n_tags > 0)).all()
    turn = Rotation.from_matrix(np.swapaxes(segment_rotation(*truth[ok].T), 1, 2)
                                @ segment_rotation(*fit.angles_rad[ok].T)).as_rotvec()
    assert np.degrees(np.linalg.norm(turn, axis=1)).max() < 0.3
    err = _wrapped_deg(fit.angles_rad[ok] - truth[ok])
    assert np.abs(err[:, 1]).max() < 0.2
    away = np.abs(np.abs(np.degrees(truth[ok, 1])) - 90) > 20
    assert np.abs(err[away][:, [0, 2]]).max() < 0.5


def test_frames_without_the_body_pose_or_any_tail_tag_are_nan():
    rng = np.random.default_rng(4)
    n = 12
    R_b, p_b = _body_poses(rng, n)
    uv = _tail_pixels(TAIL, R_b, p_b, _sagittal(np.full(n, 80.0)), rng)
    R_b[2], p_b[3] = np.nan, np.nan  # no body pose
    uv[:, 5:7] = np.nan  # no tail tag
    fit = fit_segment(CAMERAS, TAIL, R_b, p_b, uv)
    gone = np.isin(np.arange(n), [2, 3, 5, 6])
    assert np.isnan(fit.angles_rad[gone]).all() and np.isnan(fit.sd_angle_rad[gone]).all()
    assert (fit.n_cameras[gone] == 0).all() and np.isnan(fit.reproj_rms_px[gone]).all()
    assert (fit.n_tags[[5, 6]] == 0).all() and (fit.n_tags[[2, 3]] > 0).all()
    assert np.abs(np.degrees(fit.angles_rad[~gone, 1]) - 80).max() < 0.2
    table = segments_table(TAILED.body, [fit], np.arange(n), 500.0)
    assert table.angular_velocity_deg_s[[1, 2, 3, 4, 5, 6, 7]].isna().all()


def test_one_tag_in_one_camera_is_enough():
    """Only the dorsal tag, in one camera at a time: still within 0.2 deg (the hinge
    and the body pose are known; measured max 0.07 deg)."""
    rng = np.random.default_rng(5)
    n = 90
    R_b, p_b = _body_poses(rng, n)
    truth = _sagittal(rng.uniform(30, 110, n))
    uv = _tail_pixels(TAIL, R_b, p_b, truth, rng)
    uv[:, :, 4:] = np.nan  # ventral and tip tags unseen
    for c in range(len(CAMERAS)):
        uv[c, np.arange(n) % 3 != c] = np.nan  # each frame in one camera
    fit = fit_segment(CAMERAS, TAIL, R_b, p_b, uv)
    seen = np.isfinite(uv[..., 0]).any(axis=(0, 2))
    assert seen.sum() > 60 and (fit.n_cameras[seen] == 1).all() and (fit.n_tags[seen] == 1).all()
    assert np.abs(np.degrees(fit.angles_rad[seen, 1] - truth[seen, 1])).max() < 0.2


def test_tail_tags_occluded_in_some_cameras():
    rng = np.random.default_rng(6)
    n = 120
    R_b, p_b = _body_poses(rng, n)
    truth = _sagittal(rng.uniform(40, 110, n))
    uv = _tail_pixels(TAIL, R_b, p_b, truth, rng)
    hidden = rng.random((len(CAMERAS), n, 3)) < 0.4  # (camera, frame, tag) hidden
    uv[np.repeat(hidden, 4, axis=2)] = np.nan
    fit = fit_segment(CAMERAS, TAIL, R_b, p_b, uv)
    seen = np.isfinite(uv[..., 0]).any(axis=(0, 2))
    assert np.abs(np.degrees(fit.angles_rad[seen, 1] - truth[seen, 1])).max() < 0.2
    np.testing.assert_array_equal(fit.n_cameras, np.isfinite(uv[..., 0]).any(axis=2).sum(0))


def test_a_tag_whose_corners_disagree_is_left_out():
    """The tip tag detected 15 px off in one camera (a misread) in some frames: it is left
    out, said so, and the angle stays within 0.2 deg."""
    rng = np.random.default_rng(7)
    n = 40
    R_b, p_b = _body_poses(rng, n)
    truth = _sagittal(np.full(n, 60.0))
    uv = _tail_pixels(TAIL, R_b, p_b, truth, rng)
    seen = np.isfinite(uv[..., 0]).reshape(len(CAMERAS), n, 3, 4).any(axis=3)
    both = seen[:, :, 2] & seen[:, :, :2].any(axis=(0, 2))  # tip and another tag seen
    c = int(np.argmax(both.sum(axis=1)))
    bad = np.flatnonzero(both[c])[::2]
    assert bad.size >= 5
    uv[c, bad, 8:12] += 15.0
    fit = fit_segment(CAMERAS, TAIL, R_b, p_b, uv)
    assert fit.dropped[bad, 2].all() and not np.delete(fit.dropped, bad, axis=0).any()
    assert np.abs(np.degrees(fit.angles_rad[:, 1]) - 60).max() < 0.2
    warnings = segment_warnings(TAILED.body, [fit])
    assert warnings == [f"segment tail: {bad.size} frame(s) with a tag whose corners disagree "
                        f"with the others, left out of the segment's fit (tag 424: "
                        f"{bad.size})"]


def test_tags_that_all_disagree_are_kept_and_said_so():
    """Both seen tags off (the dorsal by 12 px, the tip by -12 px, in every camera): no one
    tag to blame, so the frame keeps its fit, marked unresolved, with its high error."""
    rng = np.random.default_rng(10)
    n = 6
    R_b, p_b = _body_poses(rng, n)
    uv = _tail_pixels(TAIL, R_b, p_b, _sagittal(np.full(n, 60.0)), rng)
    uv[:, :, 0:4] += 12.0
    uv[:, :, 8:12] -= 12.0
    fit = fit_segment(CAMERAS, TAIL, R_b, p_b, uv)
    two = fit.n_tags >= 2
    assert two.sum() >= 3
    assert fit.unresolved[two].all() and not fit.dropped.any()
    assert (fit.reproj_rms_px[two] > 5).all()
    (warning,) = segment_warnings(TAILED.body, [fit])
    assert warning.startswith(f"segment tail: {two.sum()} frame(s) whose tags disagree with "
                              "no single tag to blame")


def test_a_body_without_segments_gives_an_empty_table():
    table = segments_table(dataclasses.replace(TAILED.body, segments=()), [], np.arange(5),
                           500.0)
    assert table.empty and list(table.columns) == SEGMENTS.names


# --- the trial's tables ---------------------------------------------------------------

def _detections(tags, uv) -> pd.DataFrame:
    rows = []
    for c, cam in enumerate(CAMERAS):
        for f in range(uv.shape[1]):
            for t, tag in enumerate(tags):
                q = uv[c, f, 4 * t:4 * t + 4]
                if np.isfinite(q).all():
                    rows.append({"camera": cam.name, "frame": f, "tag_id": tag.tag_id,
                                 **{f"{a}{i}": q[i, k] for i in range(4)
                                    for k, a in enumerate("uv")}})
    return pd.DataFrame(rows)


@pytest.mark.parametrize("segment", [TAIL, FREE_TAIL], ids=["sagittal", "free"])
def test_the_trial_tables_and_the_body_pose_unchanged_by_the_tail(monkeypatch, segment):
    """Detections of the body and tail tags: the body table is the same bit for bit as from
    the body tags alone (the tail never enters the body fit), so is the poses table (the
    body's tags only), and the segments table holds the tail's angles."""
    config = dataclasses.replace(TAILED, body=dataclasses.replace(TAILED.body,
                                                                  segments=(segment,)))
    rng = np.random.default_rng(8)
    n = 30
    R_b, p_b = _body_poses(rng, n)
    truth = _sagittal(np.linspace(100, 55, n))
    truth[:, 0] = np.radians(10.0) * (segment.rotation == "free")  # swung to the left
    body_uv = _project(*_tag_world(TAILED.body.tags, None, R_b, p_b, None), rng)
    tail_uv = _tail_pixels(segment, R_b, p_b, truth, rng)
    body_det = _detections(TAILED.body.tags, body_uv)
    both = pd.concat([body_det, _detections(segment.tags, tail_uv)], ignore_index=True)
    monkeypatch.setattr(run, "probe", lambda path: type("Info", (), {"n_frames": n}))
    by_camera = {c.name: Path(f"{c.name}.mp4") for c in CAMERAS}
    poses, body, warnings, segments = run.estimate_poses(both, by_camera, CAMERAS, config)
    alone = run.estimate_poses(body_det, by_camera, CAMERAS, config)
    pd.testing.assert_frame_equal(body, alone[1], check_exact=True)
    assert warnings == alone[2] == []
    pd.testing.assert_frame_equal(poses, alone[0], check_exact=True)
    assert list(segments.columns) == SEGMENTS.names and len(segments) == n
    assert np.abs(segments.angle_deg - np.degrees(truth[:, 1])).max() < 0.2
    fitted = np.radians(segments[["lateral_deg", "angle_deg", "twist_deg"]].to_numpy())
    turn = Rotation.from_matrix(np.swapaxes(segment_rotation(*truth.T), 1, 2)
                                @ segment_rotation(*fitted.T)).as_rotvec()
    assert np.degrees(np.linalg.norm(turn, axis=1)).max() < 0.3
    away = np.abs(segments.angle_deg - 90) > 20  # lateral and twist defined (no gimbal lock)
    assert away.sum() >= 10
    assert np.abs(segments.lateral_deg - np.degrees(truth[:, 0]))[away].max() < 0.5
    assert np.abs(segments.twist_deg)[away].max() < 0.5
    assert (segments.n_cameras > 0).all()
    unseen = run.estimate_poses(body_det, by_camera, CAMERAS, config)[3]
    assert len(unseen) == n and unseen.angle_deg.isna().all() and (unseen.n_cameras == 0).all()


def test_write_trial_writes_the_segments_table(tmp_path):
    from gaptrack.io.tables import BODY, DETECTIONS, POSES, read_table
    from gaptrack.session import write_trial

    rng = np.random.default_rng(9)
    n = 8
    R_b, p_b = _body_poses(rng, n)
    uv = _tail_pixels(TAIL, R_b, p_b, _sagittal(np.full(n, 70.0)), rng)
    segments = segments_table(TAILED.body, [fit_segment(CAMERAS, TAIL, R_b, p_b, uv)],
                              np.arange(n), 500.0)
    empty = [pd.DataFrame({c.name: pd.Series(dtype=c.dtype) for c in schema.columns})
             for schema in (DETECTIONS, POSES, BODY)]
    write_trial(run.TrialResult(*empty, segments=segments), tmp_path, force=False)
    pd.testing.assert_frame_equal(read_table(tmp_path / "segments.parquet", SEGMENTS),
                                  segments, check_dtype=False)
    with pytest.raises(OutputExistsError):
        write_trial(run.TrialResult(*empty, segments=segments), tmp_path, force=False)
