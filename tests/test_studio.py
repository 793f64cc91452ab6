"""The synthetic studio's ground truth is exact and self-consistent."""

from __future__ import annotations

import tomllib

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from gaptrack.calibration import load_object
from gaptrack.errors import ConfigError, OutputExistsError
from gaptrack.geometry import Camera
from gaptrack.io.cameras import read_cameras
from gaptrack.io.media import probe
from gaptrack.io.tables import TRUTH_BODY, TRUTH_CORNERS, TRUTH_TAGS, TRUTH_TRIAL, read_table
from gaptrack.synth.hazards import Hazards
from gaptrack.synth.presets import ANIMAL, ROBOT
from gaptrack.synth.render import Renderer, finish
from gaptrack.synth.scenes import Placement, accuracy_object, tag_board_quads
from gaptrack.synth.studio import RenderSettings, simulate_session
from gaptrack.synth.trial import TrialSpec, simulate_motion
from gaptrack.tags.codebook import TAG_CORNERS
from gaptrack.tags.detect import detect
from gaptrack.template import max_gap

N_FRAMES = 10


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    out = tmp_path_factory.mktemp("studio") / "animal"
    spec = TrialSpec(0.04, 0.6, np.radians(12), n_frames=N_FRAMES, encounter_fraction=0.5)
    cliff = TrialSpec(np.inf, 0.6, 0.0, n_frames=N_FRAMES, encounter_fraction=0.5)
    # the clean studio: these tests check the truth's geometry, which hazards never move
    # (tests/test_hazards.py), and that every corner is seen
    settings = RenderSettings(supersample=2, max_shutter_samples=2, hazards=Hazards.none())
    simulate_session(ANIMAL, [("t1", spec), ("cliff", cliff)], out, settings=settings,
                     jobs=2)
    return out


def test_session_layout_and_config(session):
    config = tomllib.loads((session / "session.toml").read_text())
    assert config["session"]["cameras"] == ["dorsal1", "dorsal2", "lateral"]
    assert config["trial"][0]["folder"] == "trials/t1"
    assert config["trial"][1]["gap_length_m"] == float("inf")
    assert probe(session / "trials" / "cliff" / "lateral.mp4").n_frames == N_FRAMES
    assert load_object(session / config["calibration"]["object"]).name == "lego-grid-animal"
    for cam in config["session"]["cameras"]:
        info = probe(session / "trials" / "t1" / f"{cam}.mp4")
        assert (info.n_frames, info.width, info.height) == (N_FRAMES, 1280, 1024)
        assert info.fps == pytest.approx(500.0)
        assert probe(session / "calibration" / f"{cam}.png").width == 1280
    with pytest.raises(OutputExistsError):
        simulate_session(ANIMAL, [], session)


def test_reprojected_truth_matches_stored_corners(session):
    """Re-projecting the stored 3-D truth with the stored cameras gives the stored pixels."""
    cams = {c.name: c for c in read_cameras(session / "truth" / "cameras.parquet")}
    truth = session / "trials" / "t1" / "truth"
    tags = read_table(truth / "tags.parquet", TRUTH_TAGS)
    corners = read_table(truth / "corners.parquet", TRUTH_CORNERS)
    R = Rotation.from_quat(tags[["qx", "qy", "qz", "qw"]].to_numpy()).as_matrix()
    centre = tags[["x_m", "y_m", "z_m"]].to_numpy()
    s = tags["size_m"].to_numpy()[:, None, None]
    local = TAG_CORNERS * s
    world = centre[:, None, :] + np.einsum("nij,nkj->nki", R, local)
    for row in corners.itertuples(index=False):
        uv = cams[row.camera].project(world[row.frame])
        stored = np.array([[getattr(row, f"u{i}"), getattr(row, f"v{i}")] for i in range(4)])
        np.testing.assert_allclose(uv, stored, atol=1e-6, rtol=0)
    assert corners.groupby("camera").visible.all().all()


def test_body_truth_is_consistent(session):
    truth = session / "trials" / "t1" / "truth"
    body = read_table(truth / "body.parquet", TRUTH_BODY)
    trial = read_table(truth / "trial.parquet", TRUTH_TRIAL).iloc[0]
    from gaptrack.geometry import euler_to_matrix

    R = euler_to_matrix(*np.radians(body[["yaw_deg", "pitch_deg", "roll_deg"]].to_numpy().T))
    head = body[["com_x_m", "com_y_m", "com_z_m"]].to_numpy() + R[:, :, 0] * 0.025
    np.testing.assert_allclose(head, body[["head_x_m", "head_y_m", "head_z_m"]], atol=1e-12)
    Rq = Rotation.from_quat(body[["qx", "qy", "qz", "qw"]].to_numpy()).as_matrix()
    np.testing.assert_allclose(Rq, R, atol=1e-12)
    # the head reaches the near edge at t_encounter
    t = body["time_s"].to_numpy()
    x_at = np.interp(trial.t_encounter_s, t, body["head_x_m"])
    assert abs(x_at) < 1e-3
    assert trial.outcome == "undecided"  # its few frames end before any outcome shows


def test_calibration_truth(session):
    corners = read_table(session / "truth" / "calibration_corners.parquet", TRUTH_CORNERS)
    visible = corners[corners.visible].groupby("camera").size()
    assert (visible >= 12).all()  # enough grid tags for a DLT in every camera


def _board_camera():
    return Camera.look_at("c", [0.05, -0.25, 0.45], [0.0, 0.0, 0.0], width=1280, height=1024,
                          focal_px=3000.0)


def test_detector_on_noise_free_studio_render():
    """The detector's sub-pixel corners on a noise-free render of the accuracy object.

    (The renderer's own exactness, 0.05 px with edge-line corner fits, is checked in
    test_render.py; this checks the detector against the studio's truth.)
    """
    obj = accuracy_object()
    cam = _board_camera()
    placement = Placement(np.eye(3), np.zeros(3))
    renderer = Renderer(cam, tag_board_quads(obj.tags, placement), supersample=8)
    image = finish(renderer.static_image, rng=np.random.default_rng(0), gain=1.0)
    found = {d.tag_id: d for d in detect(image, codebook="robust")}
    errors = []
    for tag in obj.tags:
        if np.dot(tag.R[:, 2], cam.centre - tag.centre) / np.linalg.norm(
                cam.centre - tag.centre) < np.cos(np.radians(62)):
            continue  # beyond the detector's 60-degree perspective range
        assert tag.tag_id in found, tag.tag_id
        errors.append(found[tag.tag_id].corners - cam.project(tag.corners()))
    errors = np.concatenate(errors)
    assert len(errors) >= 5 * 4
    assert np.sqrt(np.mean(np.sum(errors**2, axis=1))) < 0.05
    assert np.abs(errors).max() < 0.1


@pytest.mark.parametrize("preset", [ANIMAL, ROBOT], ids=lambda p: p.name)
def test_cliff_reach_matches_template(preset):
    """On a cliff the studio's head falls where the template says (same initial state)."""
    spec = TrialSpec(np.inf, preset.speed_m_s, np.radians(8), n_frames=300,
                     bounce_fraction=0.0, pitch_amplitude=0.0, roll_amplitude=0.0,
                     yaw_amplitude=0.0)
    motion = simulate_motion(spec, preset)
    assert not motion.head_bridged and not motion.traversed
    d = max_gap(preset.body.template, motion.v0, motion.beta_encounter, motion.omega_encounter,
                motion.yaw_encounter, dt=1e-4)
    assert motion.max_reach_m == pytest.approx(float(d), rel=0.01)


def test_outcomes_follow_the_template():
    """Gaps shorter than the template's reach are traversed, longer ones are not."""
    b = ANIMAL.body.length_m
    d = float(max_gap("animal", 0.6, np.radians(10), 0.0))
    for gap, bridged in ((0.8 * d, True), (1.2 * d, False)):
        spec = TrialSpec(gap, 0.6, np.radians(10), n_frames=300, bounce_fraction=0.0,
                         pitch_amplitude=0.0, roll_amplitude=0.0, yaw_amplitude=0.0)
        motion = simulate_motion(spec, ANIMAL)
        assert motion.head_bridged is bridged
        assert motion.traversed is bridged
        assert gap > 0.2 * b
    # the last one fell: its head dropped below the surface short of the far edge, near d
    assert motion.max_reach_m < 1.2 * d
    assert motion.max_reach_m == pytest.approx(d, rel=0.03)
    assert motion.head[-1, 2] < 0


def test_bad_trial_specs():
    with pytest.raises(ConfigError):
        TrialSpec(-1.0, 0.5)
    with pytest.raises(ConfigError):
        TrialSpec(0.04, 0.5, heading=np.radians(70))
    with pytest.raises(ConfigError):
        TrialSpec(0.04, 0.5, fall="upward")


def test_truth_tables_documented():
    from pathlib import Path

    from gaptrack.io.tables import to_markdown

    doc = (Path(__file__).resolve().parents[1] / "docs" / "formats.md").read_text()
    assert to_markdown() in doc, "docs/formats.md is stale: regenerate it from gaptrack.io.tables"


def test_truth_frames_are_pandas_readable(session):
    df = pd.read_parquet(session / "trials" / "t1" / "truth" / "body.parquet")
    assert len(df) == N_FRAMES
