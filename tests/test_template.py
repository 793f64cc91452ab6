"""The gap-traversal template (paper section 3.3)."""

from __future__ import annotations

import numpy as np
import pytest

from gaptrack.errors import ConfigError
from gaptrack.template import PRESETS, max_gap, simulate


def test_figure_4b_case():
    """Animal, omega0 = 0, beta0 = 20 deg: bridges 1 BL at 65 cm/s, not at 30 cm/s."""
    b = PRESETS["animal"].length_m
    d_fast, d_slow = max_gap("animal", [0.65, 0.30], np.radians(20), 0.0)
    assert d_fast > b > d_slow


def test_monotonic_in_initial_conditions():
    v0 = np.linspace(0.3, 1.2, 6)
    beta0 = np.radians(np.linspace(-5, 25, 6))
    omega0 = np.radians(np.linspace(-300, 50, 6))
    d = max_gap("animal", v0[:, None, None], beta0[None, :, None], omega0[None, None, :])
    assert (np.diff(d, axis=0) > 0).all()
    assert (np.diff(d, axis=1) > 0).all()
    assert (np.diff(d, axis=2) > 0).all()


def test_tailed_robot_reaches_further():
    args = (1.9, np.radians(8), 0.0)
    assert max_gap("tailed-robot", *args) > max_gap("robot", *args)


def test_dt_convergence():
    ds = [float(max_gap("animal", 0.65, np.radians(20), 0.0, dt=dt)) for dt in (4e-3, 1e-3, 2.5e-4)]
    ref = float(max_gap("animal", 0.65, np.radians(20), 0.0, dt=1e-5))
    errors = [abs(d - ref) for d in ds]
    assert errors[0] > errors[1] > errors[2]
    assert errors[1] / ref < 0.02  # the paper's 1 ms step is within 2 % of converged


def test_trajectory_consistent_with_d():
    res = simulate("animal", 0.65, np.radians(20), 0.0)
    last = np.flatnonzero(np.isfinite(res.head_z[0]))[-1]
    assert res.head_z[0, last] > 0
    assert res.d[0] == pytest.approx(0.65 * res.t_fall[0])
    assert res.t[last] <= res.t_fall[0] <= res.t[last] + 1e-3


def test_keep_velocity_variant_falls_sooner():
    """Fast enough to reach free fall: the CoM already moving down lands the head sooner."""
    paper = max_gap("robot", 3.0, 0.0, 0.0, fall="paper")
    keep = max_gap("robot", 3.0, 0.0, 0.0, fall="keep-velocity")
    assert keep < paper
    # slow: the head reaches the surface before the posterior leaves the edge
    assert max_gap("robot", 1.0, 0.0, 0.0, fall="paper") == max_gap(
        "robot", 1.0, 0.0, 0.0, fall="keep-velocity")


def test_head_starting_below_surface_gives_zero():
    assert max_gap("animal", 0.5, np.radians(-30), 0.0) == 0.0


def test_bad_inputs():
    with pytest.raises(ConfigError):
        max_gap("animal", -1.0, 0.0)
    with pytest.raises(ConfigError):
        max_gap("nope", 1.0, 0.0)
    with pytest.raises(ConfigError):
        max_gap("animal", 1.0, 0.0, theta0=np.radians(95))
    with pytest.raises(ConfigError):
        max_gap("animal", 1.0, 0.0, fall="sideways")
