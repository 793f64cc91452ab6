"""The studio's tailed robot (issue 20): tail angle profile, actuation pitch, truth tables,
the session config's segment table, and renders of the tail tags and of the tail as an
occluder."""

from __future__ import annotations

import tomllib
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gaptrack.body.model import load_body
from gaptrack.geometry.rotations import euler_to_matrix
from gaptrack.io.tables import (
    TRUTH_BODY,
    TRUTH_CORNERS,
    TRUTH_SEGMENTS,
    TRUTH_TAGS,
    TRUTH_TRIAL,
    read_table,
)
from gaptrack.synth.presets import ROBOT, TAILED_ROBOT
from gaptrack.synth.render import Renderer, finish
from gaptrack.synth.scenes import body_quads, tag_poses, track_quads
from gaptrack.synth.studio import (
    RenderSettings,
    TrialRender,
    _session_toml,
    _visible,
    body_toml,
    grid_placement,
    project_tag,
    render_trial,
)
from gaptrack.synth.trial import TrialSpec, simulate_motion
from gaptrack.tags.codebook import Codebook
from gaptrack.tags.detect import detect

DEG = np.pi / 180
GAP = 0.8 * 0.25
# the contract's tail tags: id -> (position in the segment frame, rotation_deg)
CONTRACT_TAGS = {404: ((-0.06, 0.0, 0.006), (0.0, 0.0, 0.0)),
                 418: ((-0.06, 0.0, -0.006), (0.0, 0.0, 180.0)),
                 424: ((-0.12, 0.0, 0.0), (0.0, 90.0, 0.0))}
HINGE = np.array([-0.065, 0.0, 0.035])
BOOK = Codebook([2615, 1039, 404, 418, 424])


def _ry(a: float) -> np.ndarray:
    """The contract's right-handed rotation about +y."""
    return np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])


def _spec(**kw) -> TrialSpec:
    return TrialSpec(GAP, TAILED_ROBOT.speed_m_s, -4 * DEG, **kw)


def test_angle_profile_follows_its_formulas():
    motion = simulate_motion(_spec(), TAILED_ROBOT)
    tail = motion.tail
    onset = motion.t_encounter - 0.140
    assert tail.onset_s == pytest.approx(onset, abs=1e-12)
    rest, stop, peak, accel = 100 * DEG, 55 * DEG, 315 * DEG, 0.030
    alpha = peak / accel
    t_stop = onset + accel + (rest - stop - 0.5 * peak * accel) / peak
    before = onset - np.array([0.05, 1e-6])
    np.testing.assert_array_equal(tail.angle(before), rest)
    np.testing.assert_array_equal(tail.rate(before), 0.0)
    tau = np.linspace(0.0, accel, 7, endpoint=False)  # constant angular acceleration
    np.testing.assert_allclose(tail.angle(onset + tau), rest - 0.5 * alpha * tau**2, atol=1e-12)
    np.testing.assert_allclose(tail.rate(onset + tau), -alpha * tau, atol=1e-9)
    tau = np.linspace(accel, t_stop - onset, 6, endpoint=False)[1:]  # peak speed held
    np.testing.assert_allclose(tail.angle(onset + tau),
                               rest - 0.5 * peak * accel - peak * (tau - accel), atol=1e-12)
    np.testing.assert_allclose(tail.rate(onset + tau), -peak, rtol=1e-12)
    # it stops abruptly at 55 degrees and stays there
    after = t_stop + np.array([1e-9, 1e-3, 0.2])
    np.testing.assert_allclose(tail.angle(after), stop, atol=1e-12)
    np.testing.assert_array_equal(tail.rate(after), 0.0)
    assert tail.angle(t_stop - 1e-6) == pytest.approx(stop + peak * 1e-6, abs=1e-9)
    # the rate is the exact derivative of the angle (away from the kinks)
    t = onset + np.array([0.005, 0.02, 0.06, 0.12])
    h = 1e-7
    np.testing.assert_allclose((tail.angle(t + h) - tail.angle(t - h)) / (2 * h), tail.rate(t),
                               rtol=1e-5)


def test_trial_overrides_and_rest():
    fast = simulate_motion(_spec(tail_lead_s=0.126, tail_peak_speed=200 * DEG), TAILED_ROBOT)
    assert fast.tail.onset_s == pytest.approx(fast.t_encounter - 0.126, abs=1e-12)
    assert fast.tail.rate(fast.tail.onset_s + 0.05) == pytest.approx(-200 * DEG)
    rest = simulate_motion(_spec(tail_actuated=False), TAILED_ROBOT)
    assert not rest.tail.actuated
    np.testing.assert_array_equal(rest.tail.angle(rest.t), 100 * DEG)
    np.testing.assert_array_equal(rest.tail.rate(rest.t), 0.0)
    assert simulate_motion(_spec(), ROBOT).tail is None
    with pytest.raises(Exception, match="peak speed"):
        simulate_motion(_spec(tail_peak_speed=4000 * DEG), TAILED_ROBOT)


@pytest.mark.parametrize("gap", [GAP, np.inf])
def test_not_actuated_motion_is_the_untailed_robots(gap):
    spec = replace(_spec(tail_actuated=False), gap_length_m=gap)
    tailed, plain = simulate_motion(spec, TAILED_ROBOT), simulate_motion(spec, ROBOT)
    for field in ("t", "head", "yaw", "pitch", "roll", "phase"):
        np.testing.assert_array_equal(getattr(tailed, field), getattr(plain, field))
    assert (tailed.outcome, tailed.beta_encounter) == (plain.outcome, plain.beta_encounter)


def test_actuation_ramps_the_approach_pitch():
    on = simulate_motion(_spec(), TAILED_ROBOT)
    off = simulate_motion(_spec(tail_actuated=False), TAILED_ROBOT)
    tail, gain = on.tail, 12 * DEG
    approach = on.t < on.t_encounter
    u = np.clip((on.t[approach] - tail.onset_s) / tail.swing_s, 0.0, 1.0)
    np.testing.assert_allclose(on.pitch[approach] - off.pitch[approach],
                               gain * (3 * u**2 - 2 * u**3), atol=1e-12)
    np.testing.assert_array_equal(on.pitch[on.t < tail.onset_s], off.pitch[on.t < tail.onset_s])
    u_enc = 0.140 / tail.swing_s
    assert on.beta_encounter - off.beta_encounter == pytest.approx(
        gain * (3 * u_enc**2 - 2 * u_enc**3), abs=1e-12)
    assert on.omega_encounter - off.omega_encounter == pytest.approx(
        gain * 6 * u_enc * (1 - u_enc) / tail.swing_s, rel=1e-9)
    assert on.beta_encounter - off.beta_encounter > 11 * DEG  # nearly the whole gain


def test_session_config_carries_the_contracts_segment_table():
    text = "\n".join(body_toml(TAILED_ROBOT))
    body = tomllib.loads(text)["body"]
    assert [(t["id"], t["size_m"], t["position_m"]) for t in body["tags"]] == [
        (2615, 0.05, [0.075, 0.0, 0.023]), (1039, 0.05, [-0.05, 0.045, 0.023])]
    (segment,) = body["segments"]
    assert {k: segment[k] for k in ("name", "hinge_m", "rotation")} == {
        "name": "tail", "hinge_m": [-0.065, 0.0, 0.035], "rotation": "sagittal"}
    assert {t["id"]: (tuple(t["position_m"]), tuple(t["rotation_deg"]))
            for t in segment["tags"]} == CONTRACT_TAGS
    assert all(t["size_m"] == 0.038 for t in segment["tags"])
    # the tip tag's printed normal points along the segment's -x
    tip = euler_to_matrix(*np.radians(CONTRACT_TAGS[424][1]))
    np.testing.assert_allclose(tip[:, 2], [-1.0, 0.0, 0.0], atol=1e-12)
    assert "segments" not in "\n".join(body_toml(ROBOT))
    # the body without its segments is what today's body parser reads
    rigid = load_body({k: v for k, v in body.items() if k != "segments"})
    assert rigid.tag_ids == [2615, 1039]
    from gaptrack.calibration.objects import OBJECT_DIR, load_object

    obj = load_object(OBJECT_DIR / f"{TAILED_ROBOT.grid}.toml")
    session = tomllib.loads(_session_toml(TAILED_ROBOT, [("t", _spec())], TAILED_ROBOT.cameras(),
                                          grid_placement(obj, TAILED_ROBOT), {}))
    assert session["body"]["segments"] == body["segments"]


SMALL = replace(TAILED_ROBOT, width=480, height=270)
"""The tailed robot's scene at a quarter of the resolution (same views): fast renders."""


@pytest.fixture(scope="module")
def small_trial(tmp_path_factory):
    out = tmp_path_factory.mktemp("tail") / "t"
    # a short lead puts the rest and the accelerating swing in 8 frames
    spec = TrialSpec(GAP, SMALL.speed_m_s, -4 * DEG, n_frames=8, tail_lead_s=0.004)
    settings = RenderSettings(supersample=1, max_shutter_samples=1, track_markers=False)
    motion = render_trial(SMALL, spec, out, "t", SMALL.cameras(), settings,
                          media="png-sequence")
    return out / "truth", motion


def test_truth_tables_compose_body_pose_and_tail_angle(small_trial):
    truth, motion = small_trial
    body = read_table(truth / "body.parquet", TRUTH_BODY)
    segments = read_table(truth / "segments.parquet", TRUTH_SEGMENTS)
    tags = read_table(truth / "tags.parquet", TRUTH_TAGS)
    corners = read_table(truth / "corners.parquet", TRUTH_CORNERS)
    trial = read_table(truth / "trial.parquet", TRUTH_TRIAL).iloc[0]
    assert trial.tail_actuation_s == pytest.approx(-0.004)
    assert trial.tail_peak_speed_deg_s == pytest.approx(315.0)
    np.testing.assert_array_equal(segments.time_s, body.time_s)
    np.testing.assert_allclose(segments.angle_deg,
                               np.degrees(motion.tail.angle(body.time_s.to_numpy())))
    # rest, then the constant-acceleration start of the swing (onset 4 ms after encounter)
    tau = np.maximum(segments.time_s.to_numpy() - (trial.t_encounter_s - 0.004), 0.0)
    assert tau[0] == 0.0 and tau[-1] > 0.0
    np.testing.assert_allclose(segments.angular_velocity_deg_s, -315.0 / 0.030 * tau, atol=1e-9)
    np.testing.assert_allclose(segments.angle_deg, 100.0 - 0.5 * 315.0 / 0.030 * tau**2,
                               atol=1e-9)
    assert len(tags) == 5 * 8 and len(corners) == 5 * 8 * 3
    R_body = Rotation.from_quat(body[["qx", "qy", "qz", "qw"]].to_numpy()).as_matrix()
    com = body[["com_x_m", "com_y_m", "com_z_m"]].to_numpy()
    for tag_id, (position, rotation_deg) in CONTRACT_TAGS.items():
        rows = tags[tags.tag_id == tag_id].sort_values("frame")
        R_tag = Rotation.from_quat(rows[["qx", "qy", "qz", "qw"]].to_numpy()).as_matrix()
        centre = rows[["x_m", "y_m", "z_m"]].to_numpy()
        for k, a in enumerate(np.radians(segments.angle_deg)):
            R_rel = _ry(a)
            expect_R = R_body[k] @ R_rel @ euler_to_matrix(*np.radians(rotation_deg))
            np.testing.assert_allclose(R_tag[k], expect_R, atol=1e-9)
            np.testing.assert_allclose(centre[k], com[k] + R_body[k] @ (HINGE + R_rel @ position),
                                       atol=1e-12)


def _render(camera, quads, static):
    renderer = Renderer(camera, static, supersample=2)
    image = finish(renderer.render([quads]), rng=np.random.default_rng(0), noise_sigma=1.0,
                   gain=1.0)
    return renderer, image


@pytest.fixture(scope="module")
def rest_pose():
    """Frame 100 (the encounter) of a trial with the tail at rest: body pose, track quads."""
    trial = TrialRender(TAILED_ROBOT, _spec(tail_actuated=False), [], RenderSettings())
    return trial.R[100], trial.com[100], track_quads(TAILED_ROBOT, GAP)


def test_render_shows_the_tail_tags(rest_pose):
    """The swung-back tail (55 deg) shows its dorsal and tip tags to a dorsal camera."""
    R, com, static = rest_pose
    camera = TAILED_ROBOT.cameras()[0]
    quads = body_quads(TAILED_ROBOT, R, com, tail_angle=55 * DEG)
    renderer, image = _render(camera, quads, static)
    found = {d.tag_id: d for d in detect(image, codebook=BOOK)}
    poses = {tag.tag_id: (tag, R_t, c)
             for tag, R_t, c in tag_poses(TAILED_ROBOT.body, R, com, 55 * DEG)}
    for tag_id in (404, 424):
        tag, R_t, c = poses[tag_id]
        uv = project_tag(camera, R_t, c, tag.size_m)
        assert _visible(renderer, R_t, c, tag.size_m, uv, quads)
        assert tag_id in found
        assert np.abs(found[tag_id].corners - uv[:4]).max() < 1.0
    assert 418 not in found  # the ventral tag faces the floor


def test_raised_tail_hides_the_servo_side_tag_from_the_far_dorsal_camera(rest_pose):
    """dorsal2 (on the -y side) sees tag 1039 only without the raised tail in front of it."""
    R, com, static = rest_pose
    camera = TAILED_ROBOT.cameras()[1]
    with_tail = body_quads(TAILED_ROBOT, R, com, tail_angle=100 * DEG)
    untailed = replace(TAILED_ROBOT, body=replace(TAILED_ROBOT.body, tail=None))
    without = body_quads(untailed, R, com)
    renderer, image = _render(camera, with_tail, static)
    _, bare = _render(camera, without, static)
    tag = TAILED_ROBOT.body.extra_tags[0]
    centre = com + R @ np.asarray(tag.position_m)
    uv = project_tag(camera, R, centre, tag.size_m)
    assert not _visible(renderer, R, centre, tag.size_m, uv, with_tail)
    assert _visible(renderer, R, centre, tag.size_m, uv, without)
    assert 1039 in {d.tag_id for d in detect(bare, codebook=BOOK)}
    assert 1039 not in {d.tag_id for d in detect(image, codebook=BOOK)}
    # the tail covers part of the tag's image: pixels inside its outline changed
    (u0, v0), (u1, v1) = np.floor(uv[:4].min(0)).astype(int), np.ceil(uv[:4].max(0)).astype(int)
    changed = np.abs(image[v0:v1, u0:u1].astype(int) - bare[v0:v1, u0:u1].astype(int)) > 20
    assert changed.mean() > 0.05
