"""Figures 6, 9 and S2 of ``gaptrack summarize``, and per-individual body lengths."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from test_stats import _write_session

from gaptrack.config import load_config
from gaptrack.stats.comparisons import condition_pair, paper_comparisons
from gaptrack.stats.figures import (
    FAILED,
    TRAVERSED,
    _mean_body,
    condition_probability_plot,
    largest_gap_with_both_outcomes,
    outcome_plot,
    template_figure,
    template_plot,
)
from gaptrack.stats.report import summarize
from gaptrack.stats.summary import traversal_by_gap, trial_body_lengths
from gaptrack.template import PRESETS, TemplateBody, max_gap

ROOT = Path(__file__).resolve().parents[1]
ROBOT_B = 0.25
Z_HIP = 0.025
TOL = 1e-9
# tailed robot (paper 2.4.3, 3.5): gaps in body lengths and P(traverse) per condition
TAILED = {"tail off": {0.6: 0.9, 0.8: 0.5, 1.0: 0.2, np.inf: 0.0},
          "tail on": {0.8: 0.9, 1.0: 0.7, 1.2: 0.5, 1.4: 0.0, np.inf: 0.0}}


def _tailed(seed: int = 0, per_cell: int = 10) -> pd.DataFrame:
    """Trials of one tailed robot; the tail raises omega0 and the pitch over the edge."""
    rng = np.random.default_rng(seed)
    rows = []
    for condition, gaps in TAILED.items():
        on = condition == "tail on"
        for gap_bl, p in gaps.items():
            for k in range(per_cell):
                traversed = bool(k < round(p * per_cell))
                v0 = rng.normal(1.9, 0.16) + 0.1 * traversed
                rows.append({
                    "trial": f"{condition}-{gap_bl:g}-{k}", "individual": "R", "status": "ok",
                    "reason": "", "condition": condition, "gap_length_m": gap_bl * ROBOT_B,
                    "gap_length_bl": gap_bl, "traversed": traversed, "head_bridged": traversed,
                    "template_traversed": traversed, "v0_m_s": v0,
                    "froude": v0 / np.sqrt(9.81 * Z_HIP), "beta0_deg": rng.normal(1, 3),
                    "omega0_deg_s": rng.normal(57, 57) if on else rng.normal(-11, 74),
                    "max_pitch_near_edge_deg": rng.normal(8, 6) if on else rng.normal(5, 6),
                    "tail_actuation_s": rng.normal(-0.14, 0.014) if on else np.nan,
                    "tail_peak_speed_deg_s": rng.normal(315, 40) if on else np.nan,
                    "pitch_before_actuation_deg": rng.normal(-4, 8) if on else np.nan,
                    "pitch_after_actuation_deg": rng.normal(8, 6) if on else np.nan,
                    "max_reach_m": np.nan, "max_reach_bl": np.nan})
    trials = pd.DataFrame(rows)
    return trials.assign(outcome=np.where(trials.traversed, "traversed", "fell"))


def _animals(seed: int = 0) -> pd.DataFrame:
    """Three animals of different lengths over the same physical gaps (2.3 cm, 4.6 cm)."""
    rng = np.random.default_rng(seed)
    lengths = {"A": 0.044, "B": 0.046, "C": 0.048}
    rows = []
    for ind, b in lengths.items():
        for gap in (0.023, 0.046, np.inf):
            for k in range(6):
                traversed = bool(k < (5 if gap < 0.03 else 3))
                v0 = rng.normal(0.6, 0.08) + 0.15 * traversed
                rows.append({
                    "trial": f"{ind}-{gap:g}-{k}", "individual": ind, "status": "ok",
                    "reason": "", "condition": "", "gap_length_m": gap,
                    "gap_length_bl": gap / b, "traversed": traversed,
                    "head_bridged": traversed, "template_traversed": traversed,
                    "v0_m_s": v0, "froude": v0 / np.sqrt(9.81 * 0.005),
                    "beta0_deg": rng.normal(12, 4),
                    "omega0_deg_s": rng.normal(-60, 70) + 80 * traversed,
                    "max_reach_m": 0.03 if np.isinf(gap) else np.nan,
                    "max_reach_bl": 0.03 / b if np.isinf(gap) else np.nan})
    trials = pd.DataFrame(rows)
    return trials.assign(outcome=np.where(trials.traversed, "traversed", "fell"))


def _mean_sd(values: pd.DataFrame, column: str) -> tuple[float, float]:
    """Mean +- s.d. of individual means; one individual: of its trials (the oracle)."""
    per = values.groupby("individual")[column].mean()
    x = per if len(per) > 1 else values[column]
    return x.mean(), x.std(ddof=1)


def _valid_files(stem: Path) -> None:
    png, pdf = stem.with_suffix(".png").read_bytes(), stem.with_suffix(".pdf").read_bytes()
    assert png.startswith(b"\x89PNG\r\n\x1a\n") and len(png) > 5000
    assert pdf.startswith(b"%PDF-") and pdf.rstrip().endswith(b"%%EOF")


def test_body_lengths_are_each_individuals():
    trials = _animals()
    by_gap = traversal_by_gap(trials, 0.05)  # the session length is not used
    first = trials[trials.gap_length_m == 0.023]
    assert by_gap.gap_length_bl.iloc[0] == pytest.approx(first.gap_length_bl.mean(), abs=TOL)
    assert by_gap.gap_length_bl_sd.iloc[0] == pytest.approx(first.gap_length_bl.std(ddof=1),
                                                            abs=TOL)
    assert by_gap.gap_length_bl_sd.iloc[0] > 0.01  # 0.023 m is 0.48 to 0.52 BL
    lengths, fallback = trial_body_lengths(trials, 0.05)
    expected = trials.individual.map({"A": 0.044, "B": 0.046, "C": 0.048})
    np.testing.assert_allclose(lengths, expected, rtol=1e-12)  # cliffs: the individual's
    assert fallback == 0
    old = trials.assign(gap_length_bl=np.nan)  # a table written before gap_length_bl
    lengths, fallback = trial_body_lengths(old, 0.05)
    assert fallback == len(old) and (lengths == 0.05).all()
    assert traversal_by_gap(old, 0.05).gap_length_bl.tolist() == pytest.approx([0.46, 0.92])


def test_template_figure_circles_are_the_means_at_the_largest_two_outcome_gap(tmp_path):
    trials = _tailed()
    body = PRESETS["tailed-robot"]
    pair = condition_pair(trials)
    assert pair == ("tail off", "tail on")
    assert largest_gap_with_both_outcomes(trials) == pytest.approx(1.2 * ROBOT_B)  # tail on
    gap = largest_gap_with_both_outcomes(trials, pair)
    assert gap == pytest.approx(1.0 * ROBOT_B)  # both outcomes in both conditions: 1 BL
    never = trials[~((trials.condition == "tail off") & trials.traversed)]  # off always fell
    assert largest_gap_with_both_outcomes(never, pair) == pytest.approx(1.2 * ROBOT_B)
    fig, data = template_plot(trials, {"R": body}, pair)
    at = trials[trials.gap_length_m == gap]
    assert len(data) == 2 * 2 * 2  # two outcomes, two conditions, two panels
    for row in data.itertuples():
        group = at[(at.outcome == row.outcome) & (at.condition == row.condition)]
        column = "omega0_deg_s" if row.panel == "Fr-omega0" else "beta0_deg"
        assert (row.x, row.x_sd) == pytest.approx(_mean_sd(group, "froude"), abs=TOL)
        assert (row.y, row.y_sd) == pytest.approx(_mean_sd(group, column), abs=TOL)
        assert row.n_trials == len(group)
    # the plotted circles are the data: red traversed, blue failed, open for tail on
    ax = fig.axes[0]
    circles = [c.lines[0] for c in ax.containers]
    first = data[data.panel == "Fr-omega0"]
    np.testing.assert_allclose([c.get_xdata()[0] for c in circles], first.x, atol=TOL)
    np.testing.assert_allclose([c.get_ydata()[0] for c in circles], first.y, atol=TOL)
    assert [c.get_color() for c in circles] == [
        FAILED if o == "fell" else TRAVERSED for o in first.outcome]
    assert [c.get_mfc() == "white" for c in circles] == list(first.condition == "tail on")
    # the surface is the template's d in body lengths at the session's mean beta0
    fr = np.linspace(0.1, max(5.0, trials.froude.max() + 0.5), 50)
    omega = np.linspace(min(-200.0, trials.omega0_deg_s.min() - 50),
                        max(200.0, trials.omega0_deg_s.max() + 50), 41)
    expected = max_gap(body, fr[:, None] * np.sqrt(9.81 * body.hip_height_m),
                       np.radians(trials.beta0_deg.mean()), np.radians(omega)[None, :])
    shown = np.ma.filled(ax.collections[0].get_array().astype(float), np.nan)
    expected_bl = np.where(np.isfinite(expected), expected / body.length_m, np.nan).T
    np.testing.assert_allclose(shown.reshape(expected_bl.shape), expected_bl, rtol=1e-12)
    assert np.isfinite(expected_bl).mean() > 0.5
    files, _ = template_figure(trials, {"R": body}, pair, tmp_path / "figure6")
    _valid_files(tmp_path / "figure6")
    assert len(files) == 2


def test_condition_figure_plots_probabilities_and_largest_traversable_gap():
    trials = _tailed(seed=1)
    pair = condition_pair(trials)
    by_condition = traversal_by_gap(trials, ROBOT_B, by="condition")
    fig, maxima = condition_probability_plot(by_condition, pair)
    ax = fig.axes[0]
    for container, condition in zip(ax.containers, pair, strict=True):
        rows = by_condition[by_condition.condition == condition]
        line = container.lines[0]
        np.testing.assert_allclose(line.get_xdata(), rows.gap_length_bl, atol=TOL)
        np.testing.assert_allclose(line.get_ydata(), rows.p_traversed, atol=TOL)
        expected = [p for g, p in TAILED[condition].items() if np.isfinite(g)]
        np.testing.assert_allclose(line.get_ydata(), expected, atol=TOL)
        assert (line.get_mfc() == "white") == (condition == "tail on")
    assert maxima.set_index("condition").max_gap_bl.to_dict() == pytest.approx(
        {"tail off": 0.8, "tail on": 1.2})


def test_outcome_figure_means_and_asterisks():
    trials = _animals(seed=2)
    results, _ = paper_comparisons(trials)
    p = {(g, r.metric): r.p for g in (0.023, 0.046) for r in results
         if r.ran and r.comparison == f"traversed vs fell at L = {g:g} m"}
    fig, data = outcome_plot(trials, p, 0.05)
    assert len(data) == 2 * 2 * 2  # two gaps, two outcomes, two metrics
    for row in data.itertuples():
        group = trials[(trials.gap_length_m == row.gap_length_m)
                       & (trials.outcome == row.outcome)]
        scale = 100.0 if row.metric == "v0_m_s" else 1.0
        mean, sd = _mean_sd(group, row.metric)
        assert (row.mean, row.sd) == pytest.approx((mean * scale, sd * scale), abs=TOL)
        assert row.gap_length_bl == pytest.approx(group.gap_length_bl.mean(), abs=TOL)
        assert row.star == (p[(row.gap_length_m, row.metric)] < 0.05)
    assert data.star.any()  # the built-in speed effect
    stars = sum(t.get_text() == "*" for ax in fig.axes for t in ax.texts)
    assert stars == data.drop_duplicates(["gap_length_m", "metric"]).star.sum()
    traversed = [c.lines[0] for c in fig.axes[0].containers
                 if c.lines[0].get_color() == TRAVERSED]
    assert all(line.get_mfc() == TRAVERSED for line in traversed)


def test_summarize_draws_the_figures_or_says_why_not(tmp_path):
    trials = _tailed(seed=3, per_cell=6)
    _write_session(tmp_path / "out", trials.drop(columns=["outcome"]))
    config = load_config(ROOT / "pipelines" / "tailed-robot.toml")
    summarize([tmp_path / "out"], tmp_path / "report", body_length_m=ROBOT_B, config=config)
    report = tmp_path / "report"
    for stem in ("figure6_template", "figure9_conditions", "figureS2_outcomes"):
        _valid_files(report / stem)
    text = (report / "summary.md").read_text()
    assert "- figure6_template: template d over (Fr, omega0) and (Fr, beta0); circles at " \
           "L = 0.25 m (1.00 BL), the largest gap with both outcomes in both conditions" in text
    assert "tail off 0.80 BL, tail on 1.20 BL" in text  # figure 9 (b)
    # without config and without conditions: skipped, each with its line
    plain = _animals(seed=4)
    _write_session(tmp_path / "animals", plain.drop(columns=["outcome"]))
    summarize([tmp_path / "animals"], tmp_path / "r2", body_length_m=0.05)
    text = (tmp_path / "r2" / "summary.md").read_text()
    assert "- figure6_template: skipped, no config given" in text
    assert "- figure9_conditions: skipped, the accepted trials carry 0 non-empty " \
           "condition(s)" in text
    assert not (tmp_path / "r2" / "figure9_conditions.png").exists()
    _valid_files(tmp_path / "r2" / "figureS2_outcomes")


def test_template_figure_draws_one_surface_for_the_individuals_mean_body():
    trials = _animals()
    bodies = {name: TemplateBody(length, 0.0025, 0.005)
              for name, length in (("A", 0.044), ("B", 0.046), ("C", 0.048))}
    fig, data = template_plot(trials, bodies)
    assert data.body.nunique() <= 1 and len(fig.axes) == 3  # two panels and a colour bar
    mean = _mean_body(list(bodies.values()))
    assert mean.length_m == pytest.approx(0.046) and mean.inertia_kg_m2 is None
