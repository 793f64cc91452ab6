"""Figure-6 grids of the template: axes, table, trends, plot."""

from __future__ import annotations

import numpy as np
import pytest

from gaptrack.errors import ConfigError
from gaptrack.template import PRESETS, TemplateBody, max_gap
from gaptrack.template.model import G
from gaptrack.template.sweep import (
    FIGURE6_FR,
    case_summary,
    froude_grid,
    plot_sweep,
    sweep_figure,
)


@pytest.fixture(scope="module")
def animal():
    return froude_grid("animal")


@pytest.fixture(scope="module")
def robots():
    return froude_grid("robot"), froude_grid("tailed-robot")


def test_default_axes_and_values(animal):
    assert animal.d.shape == (FIGURE6_FR.size, 51, 51)
    assert animal.fr[0] == pytest.approx(0.1) and animal.fr[-1] == pytest.approx(5.0)
    np.testing.assert_allclose(np.degrees(animal.beta0[[0, -1]]), [-10, 40])
    np.testing.assert_allclose(np.degrees(animal.omega0[[0, -1]]), [-400, 100])
    np.testing.assert_allclose(animal.v0, animal.fr * np.sqrt(G * 0.005))
    i, j, k = 28, 30, 40  # Fr 2.9, beta0 20 deg, omega0 0
    expect = max_gap("animal", animal.v0[i], animal.beta0[j], animal.omega0[k])
    assert animal.d[i, j, k] == expect
    assert np.isfinite(animal.d).all()


def test_to_frame(animal):
    df = animal.to_frame()
    assert list(df.columns) == ["fr", "v0_m_s", "beta0_deg", "omega0_deg_s", "d_m", "d_bl"]
    assert len(df) == animal.d.size
    np.testing.assert_array_equal(df["d_m"].to_numpy().reshape(animal.d.shape), animal.d)
    np.testing.assert_allclose(df["d_bl"], df["d_m"] / 0.05)
    row = df.iloc[28 * 51 * 51 + 30 * 51 + 40]
    assert row["fr"] == pytest.approx(2.9) and row["beta0_deg"] == pytest.approx(20)
    assert row["omega0_deg_s"] == pytest.approx(0, abs=1e-12)
    assert row["v0_m_s"] == pytest.approx(2.9 * np.sqrt(G * 0.005))
    assert df.attrs == {"body": "animal", "theta0_deg": 0.0, "fall": "paper"}


def _assert_monotonic(d):
    """Non-decreasing along every axis, strictly increasing wherever d > 0."""
    for axis in range(3):
        step = np.diff(d, axis=axis)
        lower = np.delete(d, -1, axis=axis)
        assert (step >= 0).all()
        assert (step[lower > 0] > 0).all()


def test_animal_monotonic_over_whole_grid(animal):
    _assert_monotonic(animal.d)
    # the only flat region: head below the surface from the start, beta0 < -asin(0.1)
    zero = animal.d == 0
    assert np.array_equal(zero.any(axis=(0, 2)), animal.beta0 < -np.arcsin(0.1))


def test_robots_monotonic_up_to_moderate_pitch_rate(robots):
    for res in robots:
        moderate = res.omega0 <= np.radians(70) + 1e-9
        _assert_monotonic(res.d[:, :, moderate])


def test_tailed_robot_breaks_monotonicity_when_slow_and_pitching_up(robots):
    """Slow and nose-up: the body rears up, support loss stalls, the head lands late."""
    tailed = robots[1]
    j = np.argmin(abs(tailed.beta0 - np.radians(1)))
    k = np.argmin(abs(tailed.omega0 - np.radians(150)))
    d = tailed.d_bl[:, j, k]  # Fr 0.1, 0.2, ... at beta0 = 1 deg, omega0 = 150 deg/s
    assert d[2] > 1.5 > d[3] + 0.5  # Fr 0.3 beyond 1.5 BL, Fr 0.4 below 1 BL
    assert d[4] < d[3]  # and down once more to Fr 0.5
    assert (np.diff(d[4:]) > 0).all()  # from there on faster is further again


def test_tailed_robot_reaches_further(robots):
    robot, tailed = robots
    moderate = (robot.d > 0) & (robot.omega0 <= np.radians(70) + 1e-9)[None, None, :]
    assert (tailed.d[moderate] > robot.d[moderate]).all()


def test_jobs_identical(monkeypatch):
    from gaptrack.template import model

    monkeypatch.setattr(model, "CHUNK", 500)
    fr, beta0, omega0 = np.linspace(0.5, 4, 12), np.radians([0, 10, 20]), np.radians([-90, 0])
    one = froude_grid("robot", fr, beta0, omega0, jobs=1)
    two = froude_grid("robot", fr, beta0, omega0, jobs=2)
    np.testing.assert_array_equal(one.d, two.d)


def test_custom_body_and_bad_axes():
    body = TemplateBody(0.1, 0.01, 0.01)
    with pytest.raises(ConfigError):
        froude_grid(body)
    res = froude_grid(body, [1.0, 2.0], np.radians([10.0]), [0.0], np.radians(10))
    assert res.name == "custom" and res.d.shape == (2, 1, 1)
    v0 = np.array([1.0, 2.0]) * np.sqrt(G * 0.01)
    np.testing.assert_array_equal(res.d[:, 0, 0], max_gap(body, v0, np.radians(10), 0.0,
                                                          np.radians(10)))
    for bad in ([0.0, 1.0], [[1.0]], [], [np.nan]):
        with pytest.raises(ConfigError):
            froude_grid("animal", bad)


def test_case_summary_figure_4b():
    fast = case_summary("animal", 0.65, np.radians(20))
    slow = case_summary("animal", 0.30, np.radians(20))
    assert fast["d_bl"] > 1 > slow["d_bl"]
    assert fast["fr"] == pytest.approx(0.65 / np.sqrt(G * 0.005))
    assert fast["d_m"] == pytest.approx(0.65 * fast["t_fall_s"])
    assert fast["d_m"] == max_gap("animal", 0.65, np.radians(20))
    assert fast["beta0_deg"] == pytest.approx(20) and fast["body"] == "animal"
    assert case_summary(PRESETS["robot"], 1.0, 0.0)["body"] == "robot"


def test_figure_shows_the_table(robots):
    tailed = robots[1]
    fig = sweep_figure(tailed)
    left, right = fig.axes[0], fig.axes[1]
    k0 = np.argmin(abs(tailed.omega0))
    j1 = np.argmin(abs(tailed.beta0 - np.radians(1)))
    shown_left = left.collections[0].get_array()
    shown_right = right.collections[0].get_array()
    np.testing.assert_array_equal(shown_left, tailed.d[:, :, k0].T / 0.25)
    # inf cells (head still above the surface after t_max) are masked, the rest equal
    expect = tailed.d[:, j1, :].T / 0.25
    assert np.array_equal(shown_right.mask, ~np.isfinite(expect)) and shown_right.mask.any()
    np.testing.assert_array_equal(shown_right.compressed(), expect[np.isfinite(expect)])
    assert "body lengths" in fig.axes[-1].get_ylabel()
    assert left.get_xlabel().startswith("Froude number") and "(deg)" in left.get_ylabel()
    assert "(deg/s)" in right.get_ylabel()
    assert "β0 = 1 deg" in right.get_title() and "ω0 = 0 deg/s" in left.get_title()


@pytest.mark.parametrize(("suffix", "magic"), [(".png", b"\x89PNG"), (".pdf", b"%PDF")])
def test_plot_written_atomically(tmp_path, suffix, magic):
    res = froude_grid("animal", [1.0, 2.0, 3.0], np.radians([5.0, 15.0]), np.radians([-50, 0]))
    out = plot_sweep(res, tmp_path / f"fig6{suffix}")
    assert out.read_bytes().startswith(magic)
    assert [p.name for p in tmp_path.iterdir()] == [f"fig6{suffix}"]


def test_plot_refuses_unknown_format_and_existing_file(tmp_path):
    from gaptrack.errors import OutputExistsError

    res = froude_grid("animal", [1.0, 2.0], np.radians([5.0, 15.0]), [0.0])
    with pytest.raises(ConfigError):
        plot_sweep(res, tmp_path / "fig6.jpg")
    plot_sweep(res, tmp_path / "fig6.png")
    with pytest.raises(OutputExistsError):
        plot_sweep(res, tmp_path / "fig6.png", force=False)
