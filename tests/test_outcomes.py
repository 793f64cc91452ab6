"""Honest outcomes: a trial's outcome only where the footage shows it (issue 17).

Studio truth decides which cases are decided: the CoM past the far edge on the far
surface (traversed); a body point on the gap floor, or the whole body below the surface
over the gap (fell). Everything else is undecided and must never be counted either way.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from gaptrack.body.model import load_body
from gaptrack.config import load_config
from gaptrack.errors import ConfigError
from gaptrack.kinematics import ClassifyOptions, classify_trial
from gaptrack.kinematics.classify import gap_length_warning
from gaptrack.synth.presets import ANIMAL, ROBOT
from gaptrack.synth.trial import TrialSpec, box_corners
from tests.test_kinematics import _model, _truth

FPS = 500.0
PIPELINES = Path(__file__).resolve().parents[1] / "pipelines"


def _classify(preset, body, gap, model=None, **kw):
    return classify_trial(body, trial="t", fps=FPS, model=model or _model(preset),
                          gap_length_m=gap, gap_depth_m=preset.gap_depth_m,
                          track_width_m=preset.track_width_m, **kw).iloc[0]


def _truth_decision(preset, motion, body: pd.DataFrame, gap: float) -> tuple[str, int]:
    """The truth's outcome and the first frame that shows it, from the studio's own box
    and its exact poses."""
    k_e = int(np.argmax(body.head_x_m.to_numpy() >= 0))
    frames = np.arange(len(body))
    if not np.isfinite(gap):
        return "fell", int(frames[(frames >= k_e) & (body.head_z_m.to_numpy() < 0)][0])
    if motion.traversed:
        return "traversed", int(frames[(frames >= k_e) & (body.com_x_m.to_numpy() >= gap)][0])
    q = body[["qw", "qx", "qy", "qz"]].to_numpy()
    w, x, y, z = q.T
    R_z = np.column_stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])
    corner_z = body.com_z_m.to_numpy()[:, None] + R_z @ box_corners(preset.body).T
    com_x = body.com_x_m.to_numpy()
    sunk = (corner_z.max(axis=1) < 0) & (com_x >= 0) & (com_x <= gap)
    # contact is defined with the classification's tolerance (reconstruction noise, a
    # shape that is only a box or an ellipsoid): a body that close to the floor touches
    floor = corner_z.min(axis=1) <= -preset.gap_depth_m + ClassifyOptions().floor_tolerance_m
    return "fell", int(frames[(frames >= k_e) & (sunk | floor)][0])


CASES = [  # (preset, gap in body lengths or inf, speed, the truth's outcome)
    (ANIMAL, 0.5, 0.6, "traversed"),
    (ANIMAL, 1.2, 0.6, "fell"),
    (ROBOT, 0.6, 1.3, "traversed"),  # the held-out case once reported as a grip failure
    (ROBOT, 1.0, 0.6, "fell"),
    (ANIMAL, np.inf, 0.6, "fell"),  # cliff: decided when the head falls below the surface
]


@pytest.mark.parametrize(("preset", "gap_bl", "speed", "outcome"), CASES,
                         ids=lambda v: getattr(v, "name", str(v)))
def test_trials_cut_before_the_outcome_are_undecided_and_after_it_decided(
        preset, gap_bl, speed, outcome):
    gap = gap_bl * preset.body.length_m
    spec = TrialSpec(gap, speed, np.radians(5), n_frames=500, encounter_fraction=0.3)
    motion, body = _truth(preset, spec)
    truth, k_dec = _truth_decision(preset, motion, body, gap)
    assert truth == outcome
    k_e = int(np.argmax(body.head_x_m.to_numpy() >= 0))
    for n in sorted({k_e + 3, (k_e + k_dec) // 2, k_dec - 1, k_dec}):
        row = _classify(preset, body.iloc[:n], gap)
        assert (row.outcome, row.status) == ("undecided", "rejected"), n
        assert row.reason == "recording ended before the outcome"
        assert not row.traversed and not row.grip_failure and row.decision_frame == -1
    for n in sorted({k_dec + 1, k_dec + 10, len(body)}):
        row = _classify(preset, body.iloc[:n], gap)
        assert (row.outcome, row.status, row.decision_frame) == (truth, "ok", k_dec), n
        assert row.head_bridged == motion.head_bridged


def test_a_tag_lost_for_good_before_the_outcome_leaves_it_undecided():
    gap = 0.5 * ANIMAL.body.length_m
    motion, body = _truth(ANIMAL, TrialSpec(gap, 0.6, np.radians(5), n_frames=400))
    _, k_dec = _truth_decision(ANIMAL, motion, body, gap)
    lost = body.copy()
    lost.loc[k_dec - 5:, ["com_x_m", "com_y_m", "com_z_m", "head_x_m", "head_y_m",
                          "head_z_m", "yaw_deg", "pitch_deg", "roll_deg"]] = np.nan
    row = _classify(ANIMAL, lost.iloc[: k_dec + 8], gap)  # lost for 13 frames, < 10 before
    assert row.outcome == "undecided" and row.status == "rejected"
    row = _classify(ANIMAL, lost.iloc[: k_dec + 2], gap)  # the tag is lost at the end
    assert (row.outcome, row.reason) == ("undecided", "the tag was lost before the outcome")


def _fall_and_climb_out(preset) -> tuple[pd.DataFrame, float]:
    """A studio fall into the gap; the body settles flat on the gap floor, lies there,
    climbs the far wall and runs on across."""
    gap = 1.2 * preset.body.length_m
    motion, body = _truth(preset, TrialSpec(gap, 0.6, np.radians(5), n_frames=300))
    assert not motion.traversed
    landed = int(np.argmax((body.phase == "landed").to_numpy()))
    rest = body.iloc[landed]
    half, thick = preset.body.length_m / 2, preset.body.thickness_m
    lying_z = -preset.gap_depth_m + thick / 2
    # (frames, com x, com z, pitch): settle flat, lie, climb the far wall, run on
    keys = np.array([[0, rest.com_x_m, rest.com_z_m, rest.pitch_deg],
                     [30, gap - half - 0.002, lying_z, 0.0],
                     [60, gap - half - 0.002, lying_z, 0.0],
                     [140, gap - 0.004, -0.01, 80.0],
                     [200, gap + 0.01, preset.body.template.hip_height_m, 0.0],
                     [260, gap + 1.5 * half, preset.body.template.hip_height_m, 0.0]])
    k = np.arange(1, int(keys[-1, 0]) + 1)
    after = pd.DataFrame({c: np.full(len(k), rest[c]) for c in body.columns})
    after["frame"] = landed + k
    after["time_s"] = after.frame / FPS
    for col, j in (("com_x_m", 1), ("com_z_m", 2), ("pitch_deg", 3)):
        after[col] = np.interp(k, keys[:, 0], keys[:, j])
    pitch = np.radians(after.pitch_deg)
    after["head_x_m"] = after.com_x_m + half * np.cos(pitch)
    after["head_z_m"] = after.com_z_m + half * np.sin(pitch)
    trial = pd.concat([body.iloc[: landed + 1], after], ignore_index=True)
    assert trial.com_x_m.iloc[-1] > gap and trial.com_z_m.iloc[-1] > 0
    return trial, gap


def test_the_shipped_animal_config_calls_a_fall_and_climb_out_fell():
    """The fall is decided before the climb (for this animal in this gap, by the whole
    body sinking below the surface; the shape's own test is the side-wall one below)."""
    config = load_config(PIPELINES / "animal.toml")
    trial, gap = _fall_and_climb_out(ANIMAL)
    row = classify_trial(trial, trial="t", fps=FPS, model=config.body, gap_length_m=gap,
                         gap_depth_m=config.track.gap_depth_m,
                         track_width_m=config.track.width_m).iloc[0]
    assert (row.status, row.outcome) == ("ok", "fell")
    assert row.decision_frame < int(np.argmax(trial.com_x_m.to_numpy() >= gap))


def test_every_shipped_body_has_a_shape_and_every_gap_a_depth(tmp_path):
    shutil.copytree(PIPELINES, tmp_path, dirs_exist_ok=True)
    (tmp_path / "trials" / "t01").mkdir(parents=True)  # for the session template
    (tmp_path / "trials.csv").write_text("trial,gap_length_m\nt01,0.03\n")
    for path in sorted(tmp_path.glob("*.toml")):
        config = load_config(path)
        low, high = config.body.extent(np.eye(3)[None], np.zeros((1, 3)))
        assert (high - low)[0, 2] > 0, path.name  # a body of some height: it can touch
        assert np.isfinite(config.track.gap_depth_m), path.name


def test_a_finite_gap_without_a_depth_is_an_error():
    _, body = _truth(ANIMAL, TrialSpec(0.03, 0.6, np.radians(5), n_frames=300))
    with pytest.raises(ConfigError, match="gap_depth_m"):
        classify_trial(body, trial="t", fps=FPS, model=_model(ANIMAL), gap_length_m=0.03,
                       gap_depth_m=float("nan"), track_width_m=0.3)


def test_a_body_pressed_against_a_side_wall_is_rejected():
    spec = TrialSpec(0.03, 0.6, np.radians(5), n_frames=300, yaw_amplitude=0.0,
                     roll_amplitude=0.0)
    _, body = _truth(ANIMAL, spec)
    assert _classify(ANIMAL, body, 0.03).status == "ok"
    pressed = body.copy()
    # its side 0.5 mm from the wall: the CoM and head alone are 11 mm from it
    shift = ANIMAL.track_width_m / 2 - ANIMAL.body.width_m / 2 - 0.0005
    pressed[["com_y_m", "head_y_m"]] += shift - body.com_y_m.abs().max()
    assert _classify(ANIMAL, pressed, 0.03).reason == "hit the side wall"


def _ellipsoid_model(preset):
    b = preset.body
    return load_body({"length_m": b.length_m, "mass_kg": b.template.mass_kg,
                      "hip_height_m": b.template.hip_height_m,
                      "head_m": list(b.head_offset), "width_m": b.width_m,
                      "height_m": b.thickness_m,
                      "tags": [{"id": b.tag_id, "size_m": b.tag_size_m,
                                "position_m": list(b.tag_offset_m)}]})


def test_the_ellipsoid_extent_is_its_exact_support():
    model = _ellipsoid_model(ANIMAL)
    rng = np.random.default_rng(3)
    from scipy.spatial.transform import Rotation

    R = Rotation.random(50, random_state=rng).as_matrix()
    com = rng.normal(size=(50, 3))
    low, high = model.extent(R, com)
    # densely sampled surface points never pass the support, and come within 1e-6 of it
    u = rng.normal(size=(200_000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    surface = u * model.ellipsoid_m
    for k in range(3):
        world = com[k] + surface @ R[k].T
        assert np.all(world >= low[k] - 1e-12) and np.all(world <= high[k] + 1e-12)
        np.testing.assert_allclose(world.min(axis=0), low[k], atol=2e-5 * 0.025)
        np.testing.assert_allclose(world.max(axis=0), high[k], atol=2e-5 * 0.025)


def _steady(preset=ANIMAL, gap=0.03):
    spec = TrialSpec(gap, 0.6, np.radians(8), n_frames=300, encounter_fraction=0.4)
    motion, body = _truth(preset, spec)
    body = body.assign(single_camera=False, reproj_rms_px=0.1)
    return motion, body, int(np.argmax(body.head_x_m.to_numpy() >= 0))


def test_single_camera_frames_are_counted_and_keep_the_initial_conditions_honest():
    _, body, k_e = _steady()
    row = _classify(ANIMAL, body, 0.03)
    assert row.status == "ok" and row.n_single_camera_ic == 0
    one_camera = body.copy()
    one_camera.loc[k_e - 3: k_e - 2, "single_camera"] = True
    row = _classify(ANIMAL, one_camera, 0.03)
    assert row.n_single_camera_ic == 2 and row.status == "rejected"
    assert row.reason == "initial conditions rest on single-camera poses (2 frames)"
    allowed = _classify(ANIMAL, one_camera, 0.03, options=ClassifyOptions(
        max_single_camera_frames=2))
    assert allowed.status == "ok" and allowed.n_single_camera_ic == 2


def test_an_outcome_seen_by_one_camera_only_is_not_decided():
    motion, body, _ = _steady(gap=0.06)  # falls
    assert not motion.traversed
    row = _classify(ANIMAL, body, 0.06)
    assert (row.status, row.outcome) == ("ok", "fell")
    k = row.decision_frame
    late = body.copy()
    late.loc[k:, "single_camera"] = True  # only one camera saw it from the decision on
    row = _classify(ANIMAL, late, 0.06)
    assert row.outcome == "undecided" and row.n_single_camera_outcome == len(body) - k


def test_a_hidden_head_between_encounter_and_outcome_leaves_it_undecided():
    # the head dips while its tag is hidden and reappears past the far edge
    gap = 0.8 * 0.8 * ANIMAL.body.length_m
    motion, body, _ = _steady(gap=gap)
    assert motion.head_bridged
    k_reach = int(np.argmax(body.head_x_m.to_numpy() >= gap))
    hidden = body.copy()
    cols = ["com_x_m", "com_y_m", "com_z_m", "head_x_m", "head_y_m", "head_z_m", "yaw_deg",
            "pitch_deg", "roll_deg"]
    # hidden from the CoM passing the near edge (after the initial-condition window) until
    # the head is past the far edge
    k_c = int(np.argmax(body.com_x_m.to_numpy() >= 0))
    hidden.loc[k_c + 1: k_reach + 2, cols] = np.nan
    n_hidden = k_reach + 2 - k_c
    assert 3 <= n_hidden <= 10  # fewer than the lost-tag limit
    row = _classify(ANIMAL, hidden, gap)
    assert row.status == "rejected" and row.n_untracked_ic == 0
    assert row.reason == (f"the head was not measured for {n_hidden} frames between the "
                          "encounter and the outcome")
    short = body.copy()
    short.loc[k_reach - 2: k_reach - 1, cols] = np.nan  # 2 frames (4 ms): within the limit
    assert _classify(ANIMAL, short, gap).status == "ok"


def test_high_rms_frames_are_left_out_and_counted():
    gap = 0.8 * 0.8 * ANIMAL.body.length_m
    motion, body, _ = _steady(gap=gap)
    assert motion.head_bridged
    k_c = int(np.argmax(body.com_x_m.to_numpy() >= 0))
    # a misread frame over the gap shows the head below the surface
    misread = body.copy()
    misread.loc[k_c + 1, ["reproj_rms_px", "head_z_m"]] = (29.0, -0.01)
    row = _classify(ANIMAL, misread, gap)
    assert row.n_high_rms_outcome == 1 and row.n_untracked_outcome == 1
    assert (row.status, row.outcome, row.head_bridged) == ("ok", "traversed", True)
    used = _classify(ANIMAL, misread, gap, options=ClassifyOptions(max_reproj_rms_px=1e9))
    assert not used.head_bridged  # what taking the frame at face value would report
    # misread frames in the initial-condition window: counted, and past the limit rejected
    k_e = int(np.argmax(body.head_x_m.to_numpy() >= 0))
    omega = body.copy()
    omega.loc[k_e + 1: k_e + 5: 2, "reproj_rms_px"] = 29.0
    row = _classify(ANIMAL, omega, gap)
    assert row.n_high_rms_ic == 3 and row.status == "rejected"
    assert row.reason == "initial conditions: 3 frames untracked or left out for their " \
                         "reprojection RMS"
    before = body.copy()
    before.loc[k_e - 2, "reproj_rms_px"] = 29.0
    row = _classify(ANIMAL, before, gap)
    assert row.status == "rejected" and "reprojection RMS" in row.reason


def test_a_trial_whose_frames_all_fit_badly_says_so():
    # e.g. a frame offset wrong by one frame: every multi-camera fit is off by pixels
    _, body, _ = _steady()
    row = _classify(ANIMAL, body.assign(reproj_rms_px=4.0), 0.03)
    assert row.status == "rejected" and row.reason.startswith(
        "most frames left out for reprojection RMS above 1 px")


def test_a_recording_that_starts_at_the_gap_is_rejected():
    _, body, k_e = _steady()
    assert _classify(ANIMAL, body.iloc[k_e - 25:].reset_index(drop=True), 0.03).status == "ok"
    row = _classify(ANIMAL, body.iloc[k_e - 8:].reset_index(drop=True), 0.03)
    assert row.reason == "recording starts too close to the gap (8 frames before the encounter)"


@pytest.mark.parametrize(("gap", "warns"), [(0.03, False), (0.8, True), (4.0, True),
                                            (0.001, True), (np.inf, False)])
def test_implausible_gap_lengths_warn(gap, warns):
    warning = gap_length_warning(gap, ANIMAL.body.length_m)
    assert bool(warning) == warns
    if warns:
        assert "metres" in warning


@pytest.mark.parametrize(("n_frames", "outcome"), [(150, "undecided"), (260, "traversed")])
def test_the_studio_truth_is_undecided_when_its_frames_end_before_the_outcome(n_frames,
                                                                             outcome):
    # the held-out robot trial: 150 frames end while the bridged body is still crossing
    spec = TrialSpec(0.6 * ROBOT.body.length_m, 1.3, np.radians(10), n_frames=n_frames)
    motion, body = _truth(ROBOT, spec)
    assert motion.head_bridged and motion.outcome == outcome
    row = _classify(ROBOT, body, spec.gap_length_m)
    assert row.outcome == outcome


def test_left_out_frames_are_missing_from_the_kinematics_too(tmp_path):
    from gaptrack.reconstruct.run import trial_kinematics

    shutil.copytree(PIPELINES, tmp_path, dirs_exist_ok=True)
    config = load_config(tmp_path / "animal.toml")
    _, body, k_e = _steady()
    body.loc[k_e + 30, "reproj_rms_px"] = 29.0
    kin, trial = trial_kinematics(body, config, gap_length_m=0.03)
    assert kin.pitch_deg.iloc[k_e + 29: k_e + 33].isna().all()  # windows k-2..k+1 holding it
    assert kin.pitch_deg.iloc[[k_e + 28, k_e + 33]].notna().all()
    assert trial.iloc[0].n_high_rms_outcome == 1
