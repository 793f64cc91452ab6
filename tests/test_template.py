"""The gap-traversal template (paper section 3.3)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gaptrack.errors import ConfigError
from gaptrack.template import PRESETS, TemplateBody, max_gap, simulate
from gaptrack.template import model as template_model
from gaptrack.template.model import G


def reference_max_gap(body: TemplateBody, v0, beta0, omega0, theta0, *, dt=1e-3, t_max=2.0,
                      fall="paper") -> float:
    """One condition, plain Python floats, straight from the module docstring."""
    b, z_hip = body.length_m, body.hip_height_m
    gain = body.mass_kg * G * b / (2.0 * body.inertia)
    v = v0 / math.cos(theta0)
    beta, omega = beta0, omega0
    head = z_hip + b * math.sin(beta)
    if head <= 0:
        return 0.0
    falling, com_z, com_vz = False, 0.0, 0.0
    for step in range(math.ceil(t_max / dt)):
        t = step * dt
        if not falling:
            reach = (v * t / b) * math.cos(beta) / math.cos(theta0)
            if reach >= 1.0:
                falling = True
                com_z = z_hip + 0.5 * b * math.sin(beta)
                com_vz = 0.0 if fall == "paper" else 0.5 * b * math.cos(beta) * omega
        if falling:
            beta += omega * dt
            com_z += com_vz * dt
            com_vz -= G * dt
            new_head = com_z + 0.5 * b * math.sin(beta)
        else:
            alpha = -max(reach, 0.0) * gain * math.cos(beta)
            beta, omega = beta + omega * dt, omega + alpha * dt
            new_head = z_hip + b * math.sin(beta)
        if new_head <= 0:
            return v0 * (t + head / (head - new_head) * dt)
        head = new_head
    return math.inf


def _random_conditions(body: str, n: int, seed: int):
    rng = np.random.default_rng(seed)
    fr = rng.uniform(0.2, 5.0, n)
    v0 = fr * np.sqrt(G * PRESETS[body].hip_height_m)
    beta0 = np.radians(rng.uniform(-10, 40, n))
    omega0 = np.radians(rng.uniform(-400, 150, n))
    theta0 = np.radians(rng.uniform(0, 45, n))
    return v0, beta0, omega0, theta0


@pytest.mark.parametrize("fall", ["paper", "keep-velocity"])
@pytest.mark.parametrize("body", ["animal", "robot", "tailed-robot"])
def test_matches_scalar_reference(body, fall):
    v0, beta0, omega0, theta0 = _random_conditions(body, 70, seed=len(body) + len(fall))
    d = max_gap(body, v0, beta0, omega0, theta0, fall=fall)
    conditions = zip(v0, beta0, omega0, theta0, strict=True)
    ref = [reference_max_gap(PRESETS[body], *c, fall=fall) for c in conditions]
    assert np.isfinite(d).all()
    assert (d > 0).sum() > 50
    np.testing.assert_allclose(d, ref, rtol=0, atol=1e-12)


def test_matches_reference_across_chunks_and_compaction(monkeypatch):
    """Small chunks: conditions change phase, land and get compacted at many steps."""
    monkeypatch.setattr(template_model, "CHUNK", 37)
    v0, beta0, omega0, theta0 = _random_conditions("animal", 200, seed=7)
    d = max_gap("animal", v0, beta0, omega0, theta0)
    conditions = zip(v0, beta0, omega0, theta0, strict=True)
    ref = [reference_max_gap(PRESETS["animal"], *c) for c in conditions]
    np.testing.assert_allclose(d, ref, rtol=0, atol=1e-12)


def test_jobs_give_identical_results(monkeypatch):
    monkeypatch.setattr(template_model, "CHUNK", 1000)
    v0, beta0, omega0, theta0 = _random_conditions("robot", 5500, seed=3)
    one = max_gap("robot", v0, beta0, omega0, theta0, jobs=1)
    for jobs in (2, 3):
        np.testing.assert_array_equal(max_gap("robot", v0, beta0, omega0, theta0, jobs=jobs), one)


def test_t_max_gives_inf():
    assert max_gap("robot", 1.0, np.radians(5), 0.0, t_max=0.01) == np.inf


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


def test_trajectory_phases():
    """CoM on the hinged rod in phase 1, free fall (omega constant) in phase 2."""
    body = PRESETS["animal"]
    res = simulate(body, 0.9, np.radians(15), 0.0)
    ok = np.isfinite(res.head_z[0])
    beta, omega, com_z = res.beta[0, ok], res.omega[0, ok], res.com_z[0, ok]
    pitch = body.hip_height_m + 0.5 * body.length_m * np.sin(beta)
    on_edge = np.isclose(com_z, pitch, rtol=0, atol=1e-15)
    n1 = np.argmin(on_edge)  # first step in free fall
    assert 0 < n1 < ok.sum() - 2 and on_edge[:n1].all()
    assert np.all(np.diff(omega[1:n1]) < 0)  # xi = 0 at t = 0
    np.testing.assert_array_equal(omega[n1:], omega[n1])
    np.testing.assert_allclose(np.diff(com_z[n1:], 2), -G * 1e-6, rtol=1e-9)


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
    for jobs in (0, 1.5, True):
        with pytest.raises(ConfigError):
            max_gap("animal", 1.0, 0.0, jobs=jobs)
    with pytest.raises(ConfigError):
        max_gap("animal", 1.0, 0.0, t_max=0.0)


def test_head_path_runs_from_the_edge_to_the_surface():
    from gaptrack.template.model import head_path

    b, z_hip = PRESETS["animal"].length_m, PRESETS["animal"].hip_height_m
    path = head_path("animal", 0.65, np.radians(20), 0.0)
    assert path[0, 0] == 0.0
    assert path[0, 1] == pytest.approx(z_hip + b * np.sin(np.radians(20)))
    assert 0 < path[-1, 1] < 0.002  # the last step above the surface
    assert path[-1, 0] == pytest.approx(float(max_gap("animal", 0.65, np.radians(20))),
                                        abs=0.65e-3)
    assert np.all(np.diff(path[:, 0]) > 0)
