"""Continuous attitude and angle means of the per-frame series (issue 17)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from gaptrack.geometry import euler_to_matrix, matrix_to_euler
from gaptrack.kinematics import kinematics
from gaptrack.kinematics.series import raw_series

FPS = 500.0


def _body(yaw_deg, pitch_deg, roll_deg, com_x=None, com_y=None) -> pd.DataFrame:
    """A body table with the given angles; the CoM moves along +x unless given."""
    n = len(pitch_deg)
    t = np.arange(n) / FPS
    com_x = 0.5 * t if com_x is None else com_x
    com_y = 0 * t if com_y is None else com_y
    return pd.DataFrame({"frame": np.arange(n), "time_s": t, "com_x_m": com_x,
                         "com_y_m": com_y, "com_z_m": -t, "head_x_m": com_x + 0.02,
                         "head_y_m": com_y, "head_z_m": -t, "yaw_deg": yaw_deg,
                         "pitch_deg": pitch_deg, "roll_deg": roll_deg})


def _as_reconstructed(yaw_deg, pitch_deg, roll_deg):
    """The principal Euler angles (degrees) that reconstruction writes for a rotation."""
    R = euler_to_matrix(*np.radians([yaw_deg, pitch_deg, roll_deg]))
    return np.degrees(matrix_to_euler(R))


def _wrap_deg(x):
    return (np.asarray(x) + 180.0) % 360.0 - 180.0


@settings(max_examples=50, deadline=None)
@given(st.floats(-np.pi, np.pi), st.floats(-np.pi / 2, np.pi / 2), st.floats(-np.pi, np.pi))
def test_the_two_euler_triples_of_a_rotation(yaw, pitch, roll):
    R = euler_to_matrix(yaw, pitch, roll)
    np.testing.assert_allclose(euler_to_matrix(yaw + np.pi, np.pi - pitch, roll + np.pi), R,
                               atol=1e-12)


@pytest.mark.parametrize("n, lost", [(100, None), (151, None), (100, list(range(56, 62)))],
                         ids=["sweep", "through-gimbal-lock", "lost-at-vertical"])
def test_pitch_sweep_through_minus_90(n, lost):
    """Constant pitch rate from 0 to -150 deg, small yaw and roll (151 frames put one
    frame exactly at -90 deg, where matrix_to_euler reports roll 0)."""
    pitch = np.linspace(0.0, -150.0, n)
    yaw, roll = np.linspace(5.0, 8.0, n), np.linspace(3.0, 1.0, n)
    body = _body(*_as_reconstructed(yaw, pitch, roll))
    if lost is not None:
        body.loc[lost, ["yaw_deg", "pitch_deg", "roll_deg"]] = np.nan
    assert body.pitch_deg.min() >= -90.0  # what reconstruction writes: folded pitch
    rate = -150.0 / (n - 1) * FPS
    ok = body.pitch_deg.notna().to_numpy()
    free = ok & (np.abs(pitch + 90.0) > 1e-6)  # yaw and roll are defined off gimbal lock

    raw = raw_series(body, FPS)
    np.testing.assert_allclose(np.degrees(raw["pitch"][ok]), pitch[ok], atol=1e-9)
    np.testing.assert_allclose(np.degrees(raw["omega"][ok]), rate, rtol=1e-9)
    np.testing.assert_allclose(np.degrees(raw["yaw"][free]), yaw[free], atol=1e-9)
    np.testing.assert_allclose(np.degrees(raw["roll"][free]), roll[free], atol=1e-9)
    for key in ("yaw", "roll"):  # at -90 deg only yaw - roll is defined: a small step
        assert np.nanmax(np.abs(np.diff(np.degrees(raw[key][ok])))) < 3.0

    kin = kinematics(body, FPS)
    k = kin.pitch_deg.notna().to_numpy()
    assert k.sum() >= n - 3 - (0 if lost is None else 9)
    np.testing.assert_allclose(kin.pitch_deg[k], np.interp(np.arange(n) - 0.5,
                                                           np.arange(n), pitch)[k], atol=1e-9)
    np.testing.assert_allclose(kin.pitch_rate_deg_s[k], rate, rtol=1e-9)
    assert kin.pitch_deg.min() < -145.0
    for column in ("yaw_deg", "roll_deg"):
        assert np.nanmax(np.abs(np.diff(kin[column]))) < 1.0
        assert kin[column].between(0.0, 9.0).sum() == k.sum()


def _running_backwards(n: int = 60):
    """Running along -x: yaw oscillates 3 deg about 180, the CoM zigzags across y = 0."""
    t = np.arange(n) / FPS
    yaw = 180.0 + 3.0 * np.sin(2 * np.pi * 20.0 * t)
    com_y = 0.0005 * np.sin(2 * np.pi * 10.0 * t)
    return _body(_wrap_deg(yaw), 5 + 0 * t, 0 * t, com_x=-0.5 * t, com_y=com_y), yaw


def _expected_mean(values, ok):
    """4-frame means over k-2 .. k+1 of a continuous series, NaN where a frame is lost."""
    values = np.where(ok, values, np.nan)
    out = np.full(len(values), np.nan)
    out[2:len(values) - 1] = np.lib.stride_tricks.sliding_window_view(values, 4).mean(axis=1)
    return out


@pytest.mark.parametrize("lost", [None, [20, 21, 22], [35]], ids=["tracked", "gap", "one-lost"])
def test_angle_means_across_plus_minus_180(lost):
    body, yaw = _running_backwards()
    ok = np.ones(len(body), bool)
    if lost is not None:
        body.loc[lost, ["com_x_m", "com_y_m", "com_z_m", "head_x_m", "head_y_m", "head_z_m",
                        "yaw_deg", "pitch_deg", "roll_deg"]] = np.nan
        ok[lost] = False
    assert body.yaw_deg.abs().min() < 178.0 and (body.yaw_deg < 0).any()  # it wraps

    raw = raw_series(body, FPS)
    np.testing.assert_allclose(_wrap_deg(np.degrees(raw["yaw"][ok]) - yaw[ok]), 0, atol=1e-9)
    assert np.max(np.abs(np.diff(np.degrees(raw["yaw"][ok])))) < 3.0
    # the heading of the per-frame velocity, continuous about 180 deg
    heading = np.degrees(np.arctan2(raw["vy"], raw["vx"])) % 360.0
    assert heading[ok].min() < 178.0 and heading[ok].max() > 182.0

    kin = kinematics(body, FPS)
    mean_ok = np.isfinite(_expected_mean(yaw, ok))
    assert mean_ok.sum() >= len(body) - 3 - (0 if lost is None else 4 + len(lost) - 1)
    for column, truth in (("yaw_deg", yaw), ("heading_deg", heading)):
        got = kin[column].to_numpy()
        np.testing.assert_array_equal(np.isfinite(got), mean_ok)
        assert ((got[mean_ok] > -180.0) & (got[mean_ok] <= 180.0)).all()
        assert (np.abs(got[mean_ok]) > 175.0).all()
        err = _wrap_deg(got - _expected_mean(truth, ok))[mean_ok]
        np.testing.assert_allclose(err, 0.0, atol=1e-3)


@settings(max_examples=40, deadline=None)
@given(st.floats(-np.pi, np.pi), st.floats(-1.5, 1.5), st.floats(-np.pi, np.pi),
       st.floats(-0.08, 0.08), st.integers(0, 2**32 - 1), st.integers(20, 80))
def test_chosen_triple_is_the_rotation_and_continuous(yaw0, pitch0, roll0, drift, seed, n):
    """A random rotation path with small steps (pitch drifting through +-90 deg), given as
    the principal angles reconstruction writes, with some frames lost."""
    rng = np.random.default_rng(seed)
    steps = rng.uniform(-0.05, 0.05, (3, n)) + np.array([[0.0], [drift], [0.0]])
    steps[:, 0] = 0.0
    truth = np.array([[yaw0], [pitch0], [roll0]]) + np.cumsum(steps, axis=1)
    assume(np.all(np.abs(np.cos(truth[1])) > 1e-6))  # off gimbal lock
    R = euler_to_matrix(*truth)
    given_deg = np.degrees(matrix_to_euler(R))
    ok = rng.random(n) > 0.1
    ok[0] = True
    given_deg[:, ~ok] = np.nan
    body = _body(*given_deg)

    raw = raw_series(body, FPS)
    chosen = np.array([raw["yaw"], raw["pitch"], raw["roll"]])
    assert np.isnan(chosen[:, ~ok]).all()
    np.testing.assert_allclose(euler_to_matrix(*chosen[:, ok]), R[ok], atol=1e-9)
    # the chosen angles step between tracked frames as the true ones do (pitch flips
    # sign on the other branch), so never by 180 deg
    np.testing.assert_allclose(np.abs(np.diff(chosen[:, ok], axis=1)),
                               np.abs(np.diff(truth[:, ok], axis=1)), atol=1e-9)
