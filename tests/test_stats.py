"""Session statistics, figures and exports."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from gaptrack.cli import app
from gaptrack.io.tables import KINEMATICS, TRIAL, write_table
from gaptrack.stats import logistic_regression, traversal_by_gap, wilson_interval
from gaptrack.stats.report import export, summarize

B = 0.05


def test_wilson_interval_known_values():
    assert wilson_interval(0, 1) == pytest.approx((0.0, 0.7935), abs=1e-4)
    assert wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert wilson_interval(10, 10)[1] == pytest.approx(1.0)


def _trials(n: int = 300, seed: int = 0) -> pd.DataFrame:
    """Trials whose success follows a known logistic model (speed up, gap down)."""
    rng = np.random.default_rng(seed)
    gap = rng.choice([0.2, 0.6, 1.0], n) * B
    v0 = rng.uniform(0.3, 1.0, n)
    beta = rng.uniform(0, 25, n)
    omega = rng.uniform(-300, 0, n)
    logit = 2.0 + 6.0 * (v0 - 0.6) - 150.0 * (gap - 0.03) + 0.05 * beta
    ok = rng.uniform(size=n) < 1 / (1 + np.exp(-logit))
    return pd.DataFrame({
        "trial": [f"t{k}" for k in range(n)], "individual": rng.choice(["A", "B", "C"], n),
        "status": "ok", "reason": "", "gap_length_m": gap, "v0_m_s": v0, "beta0_deg": beta,
        "omega0_deg_s": omega, "traversed": ok, "head_bridged": ok,
        "template_traversed": logit > 0})


def test_probability_is_the_mean_of_individual_means():
    trials = _trials()
    table = traversal_by_gap(trials, B)
    first = trials[trials.gap_length_m == table.gap_length_m.iloc[0]]
    expected = first.groupby("individual").traversed.mean().mean()
    assert table.p_traversed.iloc[0] == pytest.approx(expected)
    assert (table.ci95_wilson_low <= table.p_traversed).all()
    # one success by A, three failures by B: 0.5 across individuals, 0.25 pooled
    small = pd.DataFrame({"trial": list("abcd"), "individual": list("ABBB"), "status": "ok",
                          "gap_length_m": 0.02, "traversed": [True, False, False, False],
                          "head_bridged": False, "template_traversed": True,
                          "v0_m_s": 0.5})
    row = traversal_by_gap(small, B).iloc[0]
    assert row.p_traversed == pytest.approx(0.5)
    assert (row.ci95_wilson_low, row.ci95_wilson_high) == pytest.approx(wilson_interval(1, 4))
    assert list(table.gap_length_bl) == pytest.approx([0.2, 0.6, 1.0])


def test_logistic_regression_recovers_the_signs():
    coef, note = logistic_regression(_trials(600))
    assert "Logit" in note
    terms = coef.set_index("term")
    assert terms.loc["v0_m_s", "coef"] > 0 and terms.loc["v0_m_s", "p_value"] < 0.01
    assert terms.loc["gap_length_m", "coef"] < 0 and terms.loc["gap_length_m", "p_value"] < 0.01
    assert any(t.startswith("individual_") for t in terms.index)


def test_probability_figure_plots_the_table():
    from gaptrack.stats.figures import probability_plot

    table = traversal_by_gap(_trials(), B)
    ax = probability_plot(table).axes[0]
    observed = ax.containers[0].lines[0]  # the error-bar container's data line
    (template,) = [line for line in ax.lines if line.get_label() == "template"]
    np.testing.assert_allclose(observed.get_ydata(), table.p_traversed)
    np.testing.assert_allclose(template.get_ydata(), table.p_template)
    np.testing.assert_allclose(observed.get_xdata(), table.gap_length_bl)


def test_separation_is_reported_not_hidden():
    trials = _trials(60)
    trials["traversed"] = trials.gap_length_m < 0.02
    coef, note = logistic_regression(trials)
    assert coef.empty and note.startswith("not estimable")


def _write_session(folder, trials: pd.DataFrame) -> None:
    full = trials.reindex(columns=TRIAL.names)
    for name in ("grip_failure",):
        full[name] = False
    full["outcome"] = np.where(full.traversed, "traversed", "fell")
    full["condition"] = full.condition.astype(object).fillna("")
    full["encounter_frame"] = 10
    full["decision_frame"] = 30
    for name in TRIAL.names:
        if name.startswith("n_"):
            full[name] = 0
    for row in full.itertuples(index=False):
        sub = folder / row.trial
        write_table(pd.DataFrame([row._asdict()]).astype({"trial": "string"}),
                    sub / "trial.parquet", TRIAL)
        x = np.linspace(-0.03, 0.06, 50)
        kin = pd.DataFrame({c: np.zeros(50) for c in KINEMATICS.names})
        kin["frame"] = np.arange(50)
        kin["head_x_m"] = x
        kin["head_z_m"] = np.where(row.traversed, 0.01, 0.01 - 0.2 * np.clip(x, 0, None))
        write_table(kin, sub / "kinematics.parquet", KINEMATICS)


def test_summarize_and_export(tmp_path):
    trials = _trials(24, seed=3)
    _write_session(tmp_path / "out", trials)
    result = summarize([tmp_path / "out"], tmp_path / "report", body_length_m=B)
    assert result["trials"] == 24
    by_gap = pd.read_csv(tmp_path / "report" / "by_gap.csv")
    np.testing.assert_allclose(by_gap.p_traversed, traversal_by_gap(trials, B).p_traversed)
    for stem in ("traversal_probability", "maximal_gap", "profiles"):
        assert (tmp_path / "report" / f"{stem}.png").stat().st_size > 1000
        assert (tmp_path / "report" / f"{stem}.pdf").exists()
    files = export([tmp_path / "out"], tmp_path / "x", fmt="xlsx")
    back = pd.read_excel(files[0])
    assert len(back) == 24 and "v0_m_s" in back.columns
    kin = pd.read_excel(files[1])
    assert kin.columns[0] == "trial" and len(kin) == 24 * 50
    cli = CliRunner().invoke(app, ["export", str(tmp_path / "out"), "-o", str(tmp_path / "x"),
                                   "--format", "csv"])
    assert cli.exit_code == 0 and (tmp_path / "x" / "trials.csv").exists()
    again = CliRunner().invoke(app, ["export", str(tmp_path / "out"), "-o",
                                     str(tmp_path / "x"), "--format", "csv"])
    assert again.exit_code == 1 and "--force" in again.output
