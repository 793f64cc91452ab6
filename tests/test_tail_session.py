"""The tailed robot end to end (issue 20, point 1): a studio session rendered with the tail
swinging, calibrated from its own grid and reconstructed; the tail's angle and actuation
timing against the truth. (benchmarks/bench_tail.py measures whole trials and the body
beside the plain robot's.)"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from gaptrack.config import load_config
from gaptrack.io.tables import SEGMENTS, TRIAL, TRUTH_SEGMENTS, TRUTH_TRIAL, read_table
from gaptrack.session import reconstruct_session
from gaptrack.synth.hazards import Hazards
from gaptrack.synth.presets import PRESETS
from gaptrack.synth.studio import RenderSettings, simulate_session
from gaptrack.synth.trial import TrialSpec

# a short trial: the tail rests for 75 ms, then swings 40 ms before the encounter (the
# paper's lead is 140 ms; shorter here to keep the render small), at 315 deg/s from 30 ms on
SPEC = TrialSpec(0.25, 1.9, np.radians(-2.0), n_frames=72, encounter_fraction=0.8,
                 tail_lead_s=0.040)


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("tail")
    studio, out = root / "studio", root / "out"
    simulate_session(PRESETS["tailed-robot"], [("on", SPEC)], studio, jobs=2,
                     settings=RenderSettings(supersample=1, max_shutter_samples=1,
                                             hazards=Hazards.none()))
    reports = reconstruct_session(load_config(studio / "session.toml"), out, jobs=2,
                                  recording=False)
    assert [r.status for r in reports] != ["error"], reports
    return studio / "trials" / "on" / "truth", out / "on"


def test_tail_angle_within_a_degree_of_the_truth(session):
    truth_dir, out = session
    got = read_table(out / "segments.parquet", SEGMENTS).set_index("frame")
    truth = read_table(truth_dir / "segments.parquet", TRUTH_SEGMENTS).set_index("frame")
    assert (got.segment == "tail").all() and len(got) == SPEC.n_frames
    error = (got.angle_deg - truth.angle_deg.reindex(got.index)).abs()
    print(f"tail angle error: max {error.max():.3f} deg, mean {error.mean():.3f} deg, "
          f"{error.notna().sum()} of {len(error)} frames fitted")
    assert error.notna().mean() >= 0.8
    assert error.max() < 1.0
    # the swing is in the fitted angles: from rest (100 deg) down by 16 deg at the end
    assert got.angle_deg.iloc[:30].mean() == pytest.approx(100.0, abs=1.0)
    assert truth.angle_deg.iloc[-1] < 85.0
    assert got.angle_deg.iloc[-1] == pytest.approx(truth.angle_deg.iloc[-1], abs=1.0)


def test_tail_actuation_timed_within_2_ms(session):
    truth_dir, out = session
    row = read_table(out / "trial.parquet", TRIAL).iloc[0]
    truth = read_table(truth_dir / "trial.parquet", TRUTH_TRIAL).iloc[0]
    assert row.condition == "tail on"
    onset = row.tail_actuation_s + row.t_encounter_s
    true_onset = truth.tail_actuation_s + truth.t_encounter_s
    print(f"onset error {1e3 * (onset - true_onset):+.2f} ms; peak speed "
          f"{row.tail_peak_speed_deg_s:.1f} deg/s (truth {truth.tail_peak_speed_deg_s:.0f}); "
          f"encounter {1e3 * (row.t_encounter_s - truth.t_encounter_s):+.2f} ms off")
    assert abs(onset - true_onset) <= 0.002
    assert row.tail_peak_speed_deg_s == pytest.approx(truth.tail_peak_speed_deg_s, rel=0.05)
    assert np.isfinite(row.pitch_before_actuation_deg)


def test_tail_tags_stay_out_of_the_body_fit(session):
    _, out = session
    body = pd.read_parquet(out / "body.parquet")
    assert body.n_tags.max() <= 2  # the shell's and the servo-side tag only
