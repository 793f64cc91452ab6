"""Kinematics, initial conditions and classification against exact studio truth."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest

from gaptrack.body.model import load_body
from gaptrack.kinematics import ClassifyOptions, classify_trial, initial_conditions, kinematics
from gaptrack.synth.presets import ANIMAL, ROBOT
from gaptrack.synth.studio import truth_body_frame
from gaptrack.synth.trial import TrialSpec, simulate_motion

FPS = 500.0


def _model(preset):
    b = preset.body
    return load_body({"length_m": b.length_m, "mass_kg": b.template.mass_kg,
                      "hip_height_m": b.template.hip_height_m,
                      "inertia_kg_m2": b.template.inertia_kg_m2,
                      "head_m": list(b.head_offset),
                      "box_m": [b.length_m, b.width_m, b.thickness_m],
                      "tags": [{"id": b.tag_id, "size_m": b.tag_size_m,
                                "position_m": list(b.tag_offset_m)}]})


def _truth(preset, spec):
    motion = simulate_motion(spec, preset)
    return motion, truth_body_frame(motion, np.arange(spec.n_frames) / FPS)


def _classify(preset, body, gap, **kw):
    return classify_trial(body, trial="t", fps=FPS, model=_model(preset), gap_length_m=gap,
                          gap_depth_m=preset.gap_depth_m, track_width_m=preset.track_width_m,
                          **kw).iloc[0]


def test_series_definitions_on_exact_motion():
    n = 40
    t = np.arange(n) / FPS
    body = pd.DataFrame({"frame": np.arange(n), "time_s": t, "com_x_m": 0.5 * t - 0.1,
                         "com_y_m": 0.2 * t, "com_z_m": 0.005 + 0 * t,
                         "head_x_m": 0.5 * t - 0.075, "head_y_m": 0 * t, "head_z_m": 0 * t + 0.01,
                         "yaw_deg": 0 * t, "pitch_deg": 10 + 100 * t, "roll_deg": 0 * t})
    body.loc[20, ["com_x_m", "head_x_m", "pitch_deg"]] = np.nan  # one lost frame
    kin = kinematics(body, FPS)
    ok = kin.speed_m_s.notna()
    np.testing.assert_allclose(kin.speed_m_s[ok], np.hypot(0.5, 0.2), rtol=1e-9)
    np.testing.assert_allclose(kin.pitch_rate_deg_s[ok], 100.0, rtol=1e-9)
    # the 4-frame window of frame k covers k-2 .. k+1: centred at k - 0.5
    np.testing.assert_allclose(kin.pitch_deg[5], 10 + 100 * (5 - 0.5) / FPS, rtol=1e-12)
    # every window touching the lost frame is NaN: frames 19..22 (and the ends)
    assert kin.pitch_deg[18:23].isna().sum() == 4 and np.isfinite(kin.pitch_deg[17])
    assert kin.speed_m_s.iloc[:2].isna().all() and kin.speed_m_s.iloc[-1:].isna().all()


@pytest.mark.parametrize("preset", [ANIMAL, ROBOT], ids=lambda p: p.name)
def test_initial_conditions_of_a_steady_run(preset):
    spec = TrialSpec(0.8 * preset.body.length_m, preset.speed_m_s, np.radians(7),
                     heading=np.radians(12), n_frames=300, bounce_fraction=0.0,
                     pitch_amplitude=0.0, roll_amplitude=0.0, yaw_amplitude=0.0)
    motion, body = _truth(preset, spec)
    ic = initial_conditions(body, FPS, preset.body.template.hip_height_m)
    assert ic.t_encounter_s == pytest.approx(motion.t_encounter, abs=1e-4)
    assert ic.v0 == pytest.approx(preset.speed_m_s * np.cos(np.radians(12)), rel=2e-3)
    assert np.degrees(ic.theta0) == pytest.approx(12.0, abs=0.01)
    assert np.degrees(ic.beta0) == pytest.approx(7.0, abs=0.01)
    assert abs(np.degrees(ic.heading_minus_yaw)) < 0.01
    # omega0 averages from the head at the edge until the CoM passes it: the body has
    # already started to pitch down under gravity
    assert ic.omega0 < 0 and ic.n_omega_frames > 3
    assert ic.froude == pytest.approx(ic.v0 / np.sqrt(9.81 * preset.body.template.hip_height_m))


@pytest.mark.parametrize("preset", [ANIMAL, ROBOT], ids=lambda p: p.name)
def test_outcomes_and_reach(preset):
    b = preset.body.length_m
    spec = TrialSpec(np.inf, preset.speed_m_s, np.radians(5), n_frames=400)
    motion, body = _truth(preset, spec)
    cliff = _classify(preset, body, np.inf)
    assert cliff.status == "ok" and cliff.outcome == "fell" and not cliff.head_bridged
    assert cliff.max_reach_m == pytest.approx(motion.max_reach_m, rel=0.005)
    d = cliff.max_reach_m
    for gap, bridged in ((0.8 * d, True), (1.25 * d, False), (0.2 * b, True)):
        motion, body = _truth(preset, dataclasses.replace(spec, gap_length_m=gap))
        row = _classify(preset, body, gap)
        assert (row.head_bridged, row.traversed) == (motion.head_bridged, motion.traversed)
        assert row.head_bridged == bridged
        assert row.outcome == ("traversed" if bridged else "fell")
        assert row.template_d_m > 0 and row.template_traversed == (row.template_d_m > gap)


def test_rejections():
    spec = TrialSpec(0.04, 0.6, np.radians(10), n_frames=250)
    _, body = _truth(ANIMAL, spec)
    assert _classify(ANIMAL, body, 0.04).status == "ok"
    wall = body.copy()
    wall[["com_y_m", "head_y_m"]] += 0.14
    assert _classify(ANIMAL, wall, 0.04).reason == "hit the side wall"
    lost = body.copy()
    k_e = int(np.argmax(body.head_x_m.to_numpy() >= 0))
    lost.loc[k_e + 2: k_e + 20, ["com_x_m", "com_y_m", "com_z_m", "head_x_m", "head_y_m",
                                 "head_z_m", "yaw_deg", "pitch_deg", "roll_deg"]] = np.nan
    assert _classify(ANIMAL, lost, 0.04).reason == "left the cameras' view or lost the tag"
    back = body.copy()
    back.loc[: k_e - 30, ["com_x_m", "head_x_m"]] += 0.015  # it backed off 14 mm
    assert _classify(ANIMAL, back, 0.04).reason == "turned back"
    short = body.iloc[: k_e - 5]
    assert _classify(ANIMAL, short, 0.04).reason in ("stopped before the gap",
                                                      "left the cameras' view or lost the tag")
    slow = _classify(ANIMAL, body, 0.04, options=ClassifyOptions(min_speed_m_s=1.0))
    assert slow.reason == "stopped before the gap"


def test_grip_failure_is_a_bridged_head_and_a_fall():
    """Head reaches the far edge, then the body slides down into the gap."""
    spec = TrialSpec(0.8 * ANIMAL.body.length_m * 0.8, 0.6, np.radians(10), n_frames=250)
    motion, body = _truth(ANIMAL, spec)
    assert motion.head_bridged
    reach = int(np.argmax(body.head_x_m.to_numpy() >= spec.gap_length_m))
    slip = body.copy()
    later = slip.index >= reach + 5
    drop = np.linspace(0.0, ANIMAL.gap_depth_m + 0.01, later.sum())
    slip.loc[later, ["com_x_m", "head_x_m"]] = slip.loc[reach + 5, ["com_x_m", "head_x_m"]
                                                       ].to_numpy() - 0.004
    slip.loc[later, "com_z_m"] = slip.loc[reach + 5, "com_z_m"] - drop
    slip.loc[later, "head_z_m"] = slip.loc[reach + 5, "head_z_m"] - drop
    row = _classify(ANIMAL, slip, spec.gap_length_m)
    assert row.head_bridged and not row.traversed
    assert row.grip_failure and row.outcome == "fell"


def _tail_segments(n: int, t0: float, sd: float, seed: int) -> pd.DataFrame:
    """A servo swing from 100 to 55 deg at ``t0`` (30 ms at constant acceleration up to
    315 deg/s, then an abrupt stop), with angle noise ``sd`` deg."""
    t = np.arange(n) / FPS
    u = np.maximum(t - t0, 0.0)
    moved = np.where(u < 0.03, 0.5 * 315.0 / 0.03 * u ** 2, 0.5 * 315.0 * 0.03 + 315.0 * (u - 0.03))
    angle = 100.0 - np.minimum(moved, 45.0) + np.random.default_rng(seed).normal(0.0, sd, n)
    return pd.DataFrame({"frame": np.arange(n), "time_s": t, "segment": "tail",
                         "angle_deg": angle})


def test_tail_columns_and_max_pitch_near_the_edge():
    spec = TrialSpec(0.8 * ROBOT.body.length_m, ROBOT.speed_m_s, np.radians(3), n_frames=300,
                     encounter_fraction=0.6)
    motion, body = _truth(ROBOT, spec)
    t0 = motion.t_encounter - 0.1403  # between frames
    row = _classify(ROBOT, body, spec.gap_length_m,
                    segments=_tail_segments(len(body), t0, 0.1, seed=4))
    assert row.status == "ok"
    assert row.tail_actuation_s + row.t_encounter_s == pytest.approx(t0, abs=2e-3)
    assert row.tail_peak_speed_deg_s == pytest.approx(315.0, rel=0.05)
    # 4-frame means (frames k-2 .. k+1) by pandas, independently of gaptrack's series
    pitch4 = body.pitch_deg.rolling(4).mean().shift(-1).to_numpy()
    k0 = int(np.floor(t0 * FPS))  # last frame before the onset: frames k0-3 .. k0
    exact = _classify(ROBOT, body, spec.gap_length_m,
                      segments=_tail_segments(len(body), t0, 0.0, seed=4))
    assert exact.tail_actuation_s + exact.t_encounter_s == pytest.approx(t0, abs=1e-6)
    assert exact.tail_actuation_s == pytest.approx(-0.1403, abs=1e-4)  # t_encounter_s's error
    assert exact.pitch_before_actuation_deg == pytest.approx(pitch4[k0 - 1], abs=1e-9)
    stop = t0 + 0.03 + (45.0 - 0.5 * 315.0 * 0.03) / 315.0
    k1 = int(np.ceil(stop * FPS))  # first frame after the stop: frames k1 .. k1+3
    assert exact.pitch_after_actuation_deg == pytest.approx(pitch4[k1 + 2], abs=1e-9)
    assert exact.pitch_after_actuation_deg != pytest.approx(pitch4[k1 + 1], abs=1e-3)
    k_e = row.encounter_frame
    k_c = int(np.argmax(body.com_x_m.to_numpy() >= 0))
    assert row.max_pitch_near_edge_deg == pytest.approx(np.max(pitch4[k_e:k_c]), abs=1e-9)
    # a frame with a high reprojection RMS is left out, as a body pose would be
    misread = _tail_segments(len(body), t0, 0.0, seed=4).assign(reproj_rms_px=0.2)
    k = int(t0 * FPS) + 4
    misread.loc[k - 6:k, ["angle_deg", "reproj_rms_px"]] = [80.0, 3.0]
    kept = _classify(ROBOT, body, spec.gap_length_m, segments=misread)
    assert kept.tail_actuation_s + kept.t_encounter_s == pytest.approx(t0, abs=1e-4)
    # without a segments table: no tail columns, the pitch still
    plain = _classify(ROBOT, body, spec.gap_length_m)
    assert np.isnan([plain.tail_actuation_s, plain.tail_peak_speed_deg_s,
                     plain.pitch_before_actuation_deg, plain.pitch_after_actuation_deg]).all()
    assert plain.max_pitch_near_edge_deg == row.max_pitch_near_edge_deg
    # a rejected trial keeps its measurements, like its initial conditions (its status
    # keeps it out of the statistics)
    wall = body.copy()
    wall[["com_y_m", "head_y_m"]] += 0.5
    noisy = _tail_segments(len(body), t0, 0.1, seed=4)
    rejected = _classify(ROBOT, wall, spec.gap_length_m, segments=noisy)
    accepted = _classify(ROBOT, body, spec.gap_length_m, segments=noisy)
    assert rejected.status == "rejected" and accepted.status == "ok"
    for column in ("tail_actuation_s", "tail_peak_speed_deg_s", "pitch_before_actuation_deg",
                   "pitch_after_actuation_deg", "max_pitch_near_edge_deg"):
        assert np.isfinite(rejected[column]) and rejected[column] == accepted[column], column
