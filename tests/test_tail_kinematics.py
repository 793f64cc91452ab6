"""Tail actuation onset, peak speed and body pitch around the swing, on synthetic series
with exact truth (constant-acceleration and minimum-jerk swings, noise, missing frames)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from gaptrack.errors import InputError
from gaptrack.kinematics.tail import angle_noise_sd, local_slope, tail_kinematics

FPS = 500.0
N = 300
T = np.arange(N) / FPS
REST, STOP, PEAK, RAMP = 100.0, 55.0, 315.0, 0.030  # deg, deg, deg/s, s


def ramp_swing(t0: float, sign: int = -1) -> np.ndarray:
    """The robot's servo: from rest, constant acceleration for RAMP, then PEAK, abrupt stop."""
    u = np.maximum(T - t0, 0.0)
    moved = np.where(u < RAMP, 0.5 * PEAK / RAMP * u ** 2, 0.5 * PEAK * RAMP + PEAK * (u - RAMP))
    return REST + sign * np.minimum(moved, abs(STOP - REST))


def stop_time(t0: float) -> float:
    return t0 + RAMP + (abs(STOP - REST) - 0.5 * PEAK * RAMP) / PEAK


def minimum_jerk_swing(t0: float) -> np.ndarray:
    """A smooth swing of the same amplitude and peak speed (minimum jerk)."""
    amplitude = abs(STOP - REST)
    duration = 1.875 * amplitude / PEAK
    tau = np.clip((T - t0) / duration, 0.0, 1.0)
    return REST - amplitude * (10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5)


def segments(angle: np.ndarray, name: str = "tail") -> pd.DataFrame:
    return pd.DataFrame({"frame": np.arange(len(angle)), "time_s": T[:len(angle)],
                         "segment": name, "angle_deg": angle})


def body(pitch_deg: np.ndarray | None = None) -> pd.DataFrame:
    zero = np.zeros(N)
    return pd.DataFrame({"frame": np.arange(N), "time_s": T, "com_x_m": 0.5 * T - 0.1,
                         "com_y_m": zero, "com_z_m": zero + 0.02, "head_x_m": 0.5 * T,
                         "head_y_m": zero, "head_z_m": zero + 0.02, "yaw_deg": zero,
                         "pitch_deg": zero if pitch_deg is None else pitch_deg,
                         "roll_deg": zero})


def onset_errors(make, sd: float, n: int, seed: int, missing: int = 0) -> np.ndarray:
    """Onset error (s) over ``n`` swings at random sub-frame onsets, noise ``sd`` deg."""
    rng = np.random.default_rng(seed)
    errors = []
    for _ in range(n):
        t0 = 0.2 + rng.uniform(0.0, 1.0) / FPS
        angle = make(t0) + rng.normal(0.0, sd, N)
        if missing:  # frames lost around the departure
            k = int(t0 * FPS)
            angle[k - 1:k - 1 + missing] = np.nan
        errors.append(tail_kinematics(segments(angle), body(), FPS, 0.3).onset_s - t0)
    return np.array(errors)


def test_exact_ramp_gives_exact_onset_peak_and_pitch():
    t0 = 0.2013
    pitch = np.interp(T, [t0, stop_time(t0)], [-4.0, 8.0])  # pitches up over the swing
    tail = tail_kinematics(segments(ramp_swing(t0)), body(pitch), FPS, t_encounter_s=0.34)
    assert tail.onset_s == pytest.approx(t0, abs=1e-6)
    assert tail.actuation_s == pytest.approx(t0 - 0.34, abs=1e-6)
    assert tail.direction == -1
    assert tail.peak_speed_deg_s == pytest.approx(PEAK, rel=1e-9)  # the plateau, not less
    assert tail.stop_s == pytest.approx(stop_time(t0), abs=0.5 / FPS)
    assert tail.pitch_before_deg == pytest.approx(-4.0, abs=1e-12)
    assert tail.pitch_after_deg == pytest.approx(8.0, abs=1e-12)


@pytest.mark.parametrize(("sd", "rms_ms", "worst_ms"), [(0.1, 0.7, 2.0), (0.3, 2.0, 6.0),
                                                         (0.5, 3.5, 12.0)])
def test_onset_accuracy_under_noise(sd, rms_ms, worst_ms):
    """Cramer-Rao bound of this model's onset (rest level, onset, acceleration, ramp
    duration free) over the fitted frames: 0.5, 1.5, 2.5 ms at 0.1, 0.3, 0.5 deg."""
    errors = onset_errors(ramp_swing, sd, 30, seed=int(sd * 10))
    assert np.isfinite(errors).all()
    assert np.sqrt(np.mean(errors ** 2)) * 1e3 < rms_ms
    assert np.abs(errors).max() * 1e3 < worst_ms
    assert abs(errors.mean()) * 1e3 < rms_ms / 2


def test_missing_frames_at_the_departure():
    errors = onset_errors(ramp_swing, 0.1, 10, seed=7, missing=3)
    assert np.isfinite(errors).all() and np.abs(errors).max() < 2e-3


def test_either_direction():
    t0 = 0.1507
    rng = np.random.default_rng(3)
    lifted = ramp_swing(t0, sign=+1) + rng.normal(0.0, 0.1, N)
    tail = tail_kinematics(segments(lifted), body(), FPS, 0.0)
    assert tail.direction == 1
    assert abs(tail.onset_s - t0) < 2e-3
    assert tail.peak_speed_deg_s == pytest.approx(PEAK, rel=0.05)


def test_minimum_jerk_swing_onset_is_late_by_its_invisible_start():
    """A minimum-jerk swing moves 0.02 deg in its first 10 ms: the onset fit, a start at
    constant acceleration, puts it 10-15 ms late (known limitation, docs/kinematics.md)."""
    errors = onset_errors(minimum_jerk_swing, 0.1, 10, seed=11)
    assert np.all((errors > 0.005) & (errors < 0.02))
    t0 = 0.2
    tail = tail_kinematics(segments(minimum_jerk_swing(t0)), body(), FPS, 0.0)
    assert tail.peak_speed_deg_s == pytest.approx(PEAK, rel=0.01)


def test_peak_speed_under_noise_reads_high_by_the_maximum_of_noisy_slopes():
    rng = np.random.default_rng(5)
    peaks = [tail_kinematics(segments(ramp_swing(0.2) + rng.normal(0.0, 0.3, N)), body(),
                             FPS, 0.0).peak_speed_deg_s for _ in range(10)]
    assert np.all(np.array(peaks) > PEAK - 5) and np.all(np.array(peaks) < PEAK + 45)


def test_no_actuation_and_no_tail_are_nan():
    rng = np.random.default_rng(2)
    still = tail_kinematics(segments(REST + rng.normal(0.0, 0.5, N)), body(), FPS, 0.0)
    assert still.direction == 0
    assert np.isnan([still.onset_s, still.actuation_s, still.peak_speed_deg_s,
                     still.pitch_before_deg, still.pitch_after_deg]).all()
    other = tail_kinematics(segments(ramp_swing(0.2), name="neck"), body(), FPS, 0.0)
    assert np.isnan(other.onset_s)
    with pytest.raises(InputError):
        tail_kinematics(segments(ramp_swing(0.2)).drop(columns="angle_deg"), body(), FPS, 0.0)


def test_helpers():
    rng = np.random.default_rng(9)
    noise = rng.normal(0.0, 0.4, 5000)
    assert angle_noise_sd(noise + 3.0 * np.arange(5000)) == pytest.approx(0.4, rel=0.05)
    values = 2.0 * T
    values[10] = np.nan
    slope = local_slope(T, values, 5)
    np.testing.assert_allclose(slope[2:-2], 2.0, rtol=1e-9)


def test_a_misread_frame_before_the_onset_is_left_out_of_the_fit():
    """An 8 deg outlier 3 frames before the onset shifts a plain fit by 3-4 ms."""
    rng = np.random.default_rng(0)
    errors = []
    for _ in range(10):
        t0 = 0.2 + rng.uniform(0.0, 1.0) / FPS
        angle = ramp_swing(t0) + rng.normal(0.0, 0.1, N)
        angle[int(t0 * FPS) - 3] += 8.0
        errors.append(tail_kinematics(segments(angle), body(), FPS, 0.0).onset_s - t0)
    assert np.abs(errors).max() < 1.5e-3


def test_sd_angle_weights_the_fit():
    """Every third frame ten times noisier (one tag seen): weighting by sd_angle_deg
    brings the onset error from about 1.6 ms RMS to about 0.4 ms."""
    rng = np.random.default_rng(1)
    sd = np.where(np.arange(N) % 3 == 0, 0.6, 0.05)
    weighted, plain = [], []
    for _ in range(10):
        t0 = 0.2 + rng.uniform(0.0, 1.0) / FPS
        table = segments(ramp_swing(t0) + rng.normal(0.0, 1.0, N) * sd).assign(sd_angle_deg=sd)
        weighted.append(tail_kinematics(table, body(), FPS, 0.0).onset_s - t0)
        plain.append(tail_kinematics(table.drop(columns="sd_angle_deg"), body(), FPS,
                                     0.0).onset_s - t0)
    assert np.sqrt(np.mean(np.square(weighted))) < 0.8e-3
    assert np.sqrt(np.mean(np.square(weighted))) < 0.5 * np.sqrt(np.mean(np.square(plain)))
