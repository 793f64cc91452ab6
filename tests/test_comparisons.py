"""The section 2.6 comparisons (ANOVA, Tukey, t-test) and the per-trial override CSV."""

from __future__ import annotations

from itertools import combinations
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.stats import f_oneway, ttest_ind
from statsmodels.formula.api import ols
from statsmodels.stats.anova import AnovaRM, anova_lm
from statsmodels.stats.multicomp import pairwise_tukeyhsd
from test_stats import _write_session
from typer.testing import CliRunner

from gaptrack.cli import app
from gaptrack.config import load_config
from gaptrack.errors import InputError
from gaptrack.stats import traversal_by_gap
from gaptrack.stats.comparisons import (
    ANOVA,
    CONDITION_METRICS,
    RM_ANOVA,
    T_TEST,
    condition_comparisons,
    condition_pair,
    condition_summary,
    group_summaries,
    one_way_anova,
    paper_comparisons,
    rm_anova,
    section_35,
    t_test,
)
from gaptrack.stats.overrides import apply_overrides, read_overrides
from gaptrack.stats.report import summarize

B = 0.05
TOL = 1e-9
ROOT = Path(__file__).resolve().parents[1]


def _animals(seed: int = 0, individuals: str = "ABCDEFG", per_cell: int = 6) -> pd.DataFrame:
    """Trials of several individuals over four gaps; traversers run faster (known effect)."""
    rng = np.random.default_rng(seed)
    rows = []
    for ind in individuals:
        bias = rng.normal(0, 0.05)
        for gap in (0.2 * B, 0.6 * B, 1.0 * B, np.inf):
            for k in range(per_cell):
                traversed = bool(rng.uniform() < (0.9 if gap < 0.5 * B else 0.4))
                rows.append({
                    "trial": f"{ind}-{gap:g}-{k}", "individual": ind, "status": "ok",
                    "reason": "", "gap_length_m": gap,
                    "outcome": "traversed" if traversed else "fell", "traversed": traversed,
                    "head_bridged": traversed, "template_traversed": traversed,
                    "v0_m_s": 0.6 + bias + 0.15 * traversed + rng.normal(0, 0.08),
                    "beta0_deg": rng.normal(12, 4), "omega0_deg_s": rng.normal(-60, 70)})
    return pd.DataFrame(rows)


def _direct_rm(trials: pd.DataFrame, metric: str, factor: str) -> tuple[pd.Series, pd.DataFrame]:
    """AnovaRM on the individuals' cell means, complete individuals only (the test's oracle)."""
    cells = trials.pivot_table(index="individual", columns=factor, values=metric,
                               aggfunc="mean").dropna()
    long = cells.stack().rename(metric).reset_index()
    return AnovaRM(long, metric, "individual", within=[factor]).fit().anova_table.loc[factor], \
        long


def _check_tukey(result, values, labels) -> None:
    res = pairwise_tukeyhsd(np.asarray(values, float), np.asarray(labels).astype(str))
    assert len(result.posthoc) == len(list(combinations(res.groupsunique, 2)))
    np.testing.assert_allclose(result.posthoc.p_adj, res.pvalues, rtol=0, atol=TOL)
    np.testing.assert_allclose(result.posthoc.meandiff, res.meandiffs, rtol=0, atol=TOL)


def test_repeated_measures_anova_agrees_with_anovarm():
    trials = _animals()
    at = trials[trials.gap_length_m == 1.0 * B]
    result = rm_anova(at, "v0_m_s", "outcome", "traversed vs fell")
    row, long = _direct_rm(at, "v0_m_s", "outcome")
    assert result.ran and result.test == RM_ANOVA
    assert result.statistic == pytest.approx(row["F Value"], rel=0, abs=TOL)
    assert result.df == pytest.approx((row["Num DF"], row["Den DF"]), rel=0, abs=TOL)
    assert result.p == pytest.approx(row["Pr > F"], rel=0, abs=TOL)
    assert result.df[1] == long.individual.nunique() - 1
    assert result.p < 0.05  # the built-in speed effect
    _check_tukey(result, long.v0_m_s, long.outcome)
    # across four gaps: F(3, 3 (N - 1))
    across = trials.assign(gap=trials.gap_length_m.astype(str))
    result = rm_anova(across, "beta0_deg", "gap", "across gaps")
    row, _ = _direct_rm(across, "beta0_deg", "gap")
    assert (result.statistic, result.p) == pytest.approx((row["F Value"], row["Pr > F"]),
                                                         rel=0, abs=TOL)
    assert result.df == (3.0, 18.0)


def test_unbalanced_individuals_are_left_out_and_named():
    trials = _animals(seed=1)
    at = trials[trials.gap_length_m == 1.0 * B].copy()
    at.loc[at.individual == "C", "outcome"] = "fell"  # C never traversed here
    at.loc[at.individual == "F", "outcome"] = "traversed"
    result = rm_anova(at, "omega0_deg_s", "outcome", "traversed vs fell")
    row, long = _direct_rm(at, "omega0_deg_s", "outcome")
    assert sorted(set("ABCDEFG") - set(long.individual)) == ["C", "F"]
    assert result.ran and result.df == (1.0, 4.0)
    assert result.p == pytest.approx(row["Pr > F"], rel=0, abs=TOL)
    assert "left out for a missing condition: C, F" in result.note
    assert "C, F" in result.text()
    # groups still summarise every individual: mean +- s.d. of individual means
    (fell, trav) = group_summaries(at, "omega0_deg_s", "outcome")
    per = at[at.outcome == "fell"].groupby("individual").omega0_deg_s.mean()
    assert (fell.mean, fell.sd) == pytest.approx((per.mean(), per.std(ddof=1)), abs=TOL)
    assert fell.n_individuals == 6 and trav.n_individuals == 6
    # one individual with both outcomes: not run, and why
    only = at[at.individual.isin(["A", "C"])]
    result = rm_anova(only, "v0_m_s", "outcome", "traversed vs fell")
    assert not result.ran and "needs 2 individuals" in result.note
    assert "not run" in result.text()


def test_one_way_anova_for_one_robot_agrees_with_scipy_and_anova_lm():
    trials = _animals(seed=2, individuals="R", per_cell=10)
    trials = trials[np.isfinite(trials.gap_length_m)].assign(
        gap=lambda t: t.gap_length_m.map(lambda g: f"L{g:g}"))
    result = one_way_anova(trials, "v0_m_s", "outcome", "traversed vs fell")
    direct = f_oneway(*[g.v0_m_s for _, g in trials.groupby("outcome")])
    lm = anova_lm(ols("v0_m_s ~ C(outcome)", data=trials).fit()).loc["C(outcome)"]
    assert result.ran and result.test == ANOVA
    assert result.statistic == pytest.approx(direct.statistic, rel=0, abs=TOL)
    assert result.p == pytest.approx(direct.pvalue, rel=0, abs=TOL)
    assert result.statistic == pytest.approx(lm["F"], rel=1e-9)
    assert result.df == (1.0, len(trials) - 2.0) == (lm["df"], len(trials) - 2.0)
    assert result.p < 0.05
    _check_tukey(result, trials.v0_m_s, trials.outcome)
    result = one_way_anova(trials, "omega0_deg_s", "gap", "across gaps")
    direct = f_oneway(*[g.omega0_deg_s for _, g in trials.groupby("gap")])
    assert (result.statistic, result.p) == pytest.approx((direct.statistic, direct.pvalue),
                                                         rel=0, abs=TOL)
    assert result.df == (2.0, len(trials) - 3.0)
    assert (result.p < 0.05) == (len(result.posthoc) > 0)
    robot = group_summaries(trials, "v0_m_s", "outcome")[0]
    assert robot.sd == pytest.approx(trials[trials.outcome == "fell"].v0_m_s.std(ddof=1))
    small = one_way_anova(trials.iloc[:2].assign(outcome=["fell", "traversed"]), "v0_m_s",
                          "outcome", "x")
    assert not small.ran and "more trials than conditions" in small.note


def test_student_t_test_agrees_with_ttest_ind():
    trials = _animals(seed=3, individuals="R", per_cell=10)
    trials["condition"] = np.where(np.arange(len(trials)) % 2, "on", "off")
    trials.loc[trials.condition == "on", "omega0_deg_s"] += 60
    result = t_test(trials, "omega0_deg_s", "condition", "tail on vs off")
    direct = ttest_ind(trials[trials.condition == "off"].omega0_deg_s,
                       trials[trials.condition == "on"].omega0_deg_s, equal_var=True)
    assert result.ran and result.test == T_TEST
    assert (result.statistic, result.p) == pytest.approx((direct.statistic, direct.pvalue),
                                                         rel=0, abs=TOL)
    assert result.df[0] == len(trials) - 2
    assert result.text().startswith("tail on vs off, initial pitch rate omega0 (deg/s): "
                                    f"Student's t-test: t({len(trials) - 2}) = ")
    results, notes = paper_comparisons(trials)
    assert [r.test for r in results if r.comparison == "off vs on"] == [T_TEST] * 4 + [
        ANOVA] * 2
    assert not any(T_TEST in n for n in notes)


def test_paper_comparisons_cover_each_gap_and_name_the_tests():
    trials = _animals(seed=4)
    trials.loc[0, "status"] = "rejected"
    results, notes = paper_comparisons(trials)
    per_gap = [r for r in results if r.comparison.startswith("traversed vs fell")]
    assert len(per_gap) == 3 * 3  # three finite gaps, three metrics
    assert {r.metric for r in per_gap} == {"v0_m_s", "beta0_deg", "omega0_deg_s"}
    across = [r for r in results if r.comparison == "across gap lengths"]
    assert len(across) == 3 and all(r.df[0] == 3 for r in across)
    assert all(r.test == RM_ANOVA for r in results)
    assert any(n.startswith(f"{T_TEST} (condition, e.g. tail on vs off): not run, the "
                            "accepted trials carry 0 non-empty condition(s)") for n in notes)
    first = per_gap[0]
    if first.ran:
        assert first.text().split(": ")[1] == RM_ANOVA
        assert f"F({first.df[0]:g}, {first.df[1]:g}) = " in first.text()
    assert sum(r.n for r in across if r.metric == "v0_m_s") == len(trials) - 1


def _session(tmp_path: Path, trials: pd.DataFrame) -> Path:
    full = trials.drop(columns=["outcome"])
    _write_session(tmp_path / "out", full)
    return tmp_path / "out"


def _csv(tmp_path: Path, text: str, name: str = "overrides.csv") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_summarize_applies_and_lists_overrides(tmp_path):
    trials = _animals(seed=5, individuals="ABC", per_cell=3)
    out = _session(tmp_path, trials)
    fell = trials[~trials.traversed].trial.iloc[0]
    good = trials.trial.iloc[1]
    csv = _csv(tmp_path, "trial,outcome,rejected,reason\n"
                         f"{fell},traversed,,re-scored by hand: landed on the far side\n"
                         f"{good},,yes,collided with the wall (video 3)\n")
    result = summarize([out], tmp_path / "report", body_length_m=B, overrides=csv)
    assert result["overrides"] == 2 and result["accepted"] == len(trials) - 1
    back = pd.read_csv(tmp_path / "report" / "trials.csv").set_index("trial")
    assert back.loc[fell, "outcome"] == "traversed" and back.loc[fell, "traversed"]
    assert back.loc[good, "status"] == "rejected"
    assert back.loc[good, "reason"] == "override: collided with the wall (video 3)"
    assert back.loc[fell, "override"].startswith("re-scored")
    text = (tmp_path / "report" / "summary.md").read_text()
    section = text.split("## Manual overrides")[1].split("## Rejected")[0]
    assert f"- {fell}: outcome traversed (re-scored by hand" in section
    assert f"- {good}: rejected (collided with the wall (video 3))" in section
    assert "## Comparisons (paper section 2.6)" in text
    assert "repeated-measures ANOVA (individual as subject)" in text
    assert "Student's t-test (condition, e.g. tail on vs off): not run" in text
    table = pd.read_csv(tmp_path / "report" / "comparisons.csv")
    assert set(table.test) == {RM_ANOVA}
    ran = table[table.ran]
    assert len(ran) and all(f"F({r.df_num:g}, {r.df_den:g}) = {r.statistic:.2f}" in text
                            for r in ran.itertuples())
    # the statistics saw the overridden table
    expected, _ = paper_comparisons(apply_overrides(
        trials.assign(grip_failure=False), read_overrides(csv), csv))
    np.testing.assert_allclose(ran.p, [r.p for r in expected if r.ran], rtol=0, atol=TOL)


def test_summarize_cli_takes_overrides(tmp_path):
    trials = _animals(seed=6, individuals="R", per_cell=4)
    out = _session(tmp_path, trials)
    csv = _csv(tmp_path, f"trial,outcome,rejected,reason\n{trials.trial.iloc[0]},fell,,"
                         "fell off the side\n")
    cli = CliRunner().invoke(app, ["summarize", str(out), "-o", str(tmp_path / "r"),
                                   "--config", str(ROOT / "pipelines" / "robot.toml"),
                                   "--overrides", str(csv)])
    assert cli.exit_code == 0, cli.output
    assert "(1 overridden)" in cli.output
    text = (tmp_path / "r" / "summary.md").read_text()
    assert "one-way ANOVA: F(1, " in text and "fell off the side" in text
    bad = _csv(tmp_path, "trial,outcome,rejected,reason\nnope,fell,,x\n", "bad.csv")
    cli = CliRunner().invoke(app, ["summarize", str(out), "-o", str(tmp_path / "r2"),
                                   "--config", str(ROOT / "pipelines" / "robot.toml"),
                                   "--overrides", str(bad)])
    assert cli.exit_code == 1 and f"{bad}:2" in cli.output and "nope" in cli.output
    assert not (tmp_path / "r2" / "summary.md").exists()


@pytest.mark.parametrize(("text", "line", "words"), [
    ("trial,outcome,reason\nt0,fell,x\n", 1, "header"),
    ("trial,outcome,rejected,reason\nt0,flew,,x\n", 2, "column outcome: unknown outcome"),
    ("trial,outcome,rejected,reason\nt0,fell,,x\nt1,,maybe,y\n", 3, "column rejected"),
    ("trial,outcome,rejected,reason\nt0,fell,,\n", 2, "column reason: no reason"),
    ("trial,outcome,rejected,reason\nt0,,,why\n", 2, "changes nothing"),
    ("trial,outcome,rejected,reason\nt0,fell,,a\nt0,traversed,,b\n", 3, "on line 2"),
    ("trial,outcome,rejected,reason\n,fell,,a\n", 2, "column trial: no trial name"),
    ("trial,outcome,rejected,reason\nt0,fell,,a,extra\n", 2, "5 fields"),
    ("trial,outcome,rejected,reason\nt0,fell\n", 2, "column rejected: missing field"),
    ("trial,outcome,rejected,reason\nt0,undecided,no,a\n", 2, "cannot be accepted"),
])
def test_bad_override_files_are_rejected(tmp_path, text, line, words):
    path = _csv(tmp_path, text)
    with pytest.raises(InputError, match=words) as err:
        read_overrides(path)
    assert err.value.path == path and err.value.line == line
    assert str(err.value).startswith(f"{path}:{line}: ")


def test_override_outcomes_and_unknown_trials(tmp_path):
    trials = _animals(seed=7, individuals="A", per_cell=1).assign(grip_failure=False)
    path = _csv(tmp_path, "rejected,trial,reason,outcome\n"
                          f"no,{trials.trial.iloc[0]},judged by eye,fell\n"
                          f",{trials.trial.iloc[1]},tag lost,undecided\n")
    trials.loc[0, ["status", "reason", "head_bridged"]] = ["rejected", "stopped", True]
    done = apply_overrides(trials, read_overrides(path), path)
    assert done.loc[0, ["status", "reason", "outcome"]].tolist() == ["ok", "", "fell"]
    assert done.loc[0, "grip_failure"] and not done.loc[0, "traversed"]
    assert done.loc[1, "status"] == "rejected" and done.loc[1, "reason"] == "override: tag lost"
    assert (done.override != "").sum() == 2
    other = _csv(tmp_path, "trial,outcome,rejected,reason\nzz,fell,,x\n", "other.csv")
    with pytest.raises(InputError, match="no trial 'zz'") as err:
        apply_overrides(trials, read_overrides(other), other)
    assert err.value.line == 2
    with pytest.raises(InputError, match="cannot read"):
        read_overrides(tmp_path / "missing.csv")


def _tailed_robot(seed: int = 8, individuals: str = "R", per_cell: int = 10) -> pd.DataFrame:
    """Trials of two conditions; tail on raises omega0 and the pitch over the near edge."""
    rng = np.random.default_rng(seed)
    rows = []
    for ind in individuals:
        for condition in ("tail off", "tail on"):
            on = condition == "tail on"
            for gap in (0.8, 1.0, np.inf):
                for k in range(per_cell):
                    traversed = bool(k < per_cell * (0.3 + 0.4 * on) or gap < 0.9)
                    rows.append({
                        "trial": f"{ind}-{condition}-{gap:g}-{k}", "individual": ind,
                        "status": "ok", "reason": "", "condition": condition,
                        "gap_length_m": gap * 0.25, "traversed": traversed,
                        "outcome": "traversed" if traversed else "fell",
                        "head_bridged": traversed, "template_traversed": traversed,
                        "v0_m_s": rng.normal(1.9, 0.16), "beta0_deg": rng.normal(1, 3),
                        "omega0_deg_s": rng.normal(57, 57) if on else rng.normal(-11, 74),
                        "max_pitch_near_edge_deg": rng.normal(8 if on else 5, 6),
                        "tail_actuation_s": rng.normal(-0.14, 0.014) if on else np.nan,
                        "tail_peak_speed_deg_s": rng.normal(315, 40) if on else np.nan,
                        "pitch_before_actuation_deg": rng.normal(-4, 8) if on else np.nan,
                        "pitch_after_actuation_deg": rng.normal(8, 6) if on else np.nan})
    return pd.DataFrame(rows)


def test_condition_t_tests_and_section_35_agree_with_scipy():
    trials = _tailed_robot()
    trials.loc[trials.index[:3], "condition"] = ""  # no condition: left out of the tests
    trials.loc[trials.index[3], "status"] = "rejected"
    used = trials[(trials.status == "ok") & (trials.condition != "")]
    assert condition_pair(trials) == ("tail off", "tail on")
    results, note = condition_comparisons(trials)
    assert note == ""
    by = {(r.metric, r.test): r for r in results}
    assert {m for m, t in by if t == T_TEST} == set(CONDITION_METRICS)
    assert {m for m, t in by if t == ANOVA} == {"omega0_deg_s", "max_pitch_near_edge_deg"}
    off, on = (used[used.condition == c] for c in ("tail off", "tail on"))
    for metric in CONDITION_METRICS:
        direct = ttest_ind(off[metric], on[metric], equal_var=True)
        r = by[(metric, T_TEST)]
        assert r.comparison == "tail off vs tail on" and r.n == len(used)
        assert (r.statistic, r.p) == pytest.approx((direct.statistic, direct.pvalue),
                                                   rel=0, abs=TOL)
        assert r.df[0] == len(used) - 2
    for metric in ("omega0_deg_s", "max_pitch_near_edge_deg"):
        direct = f_oneway(off[metric], on[metric])
        r = by[(metric, ANOVA)]
        assert (r.statistic, r.p) == pytest.approx((direct.statistic, direct.pvalue),
                                                   rel=0, abs=TOL)
    assert by[("omega0_deg_s", ANOVA)].p < 0.05  # the built-in tail effect
    named = section_35(results, ("tail off", "tail on"))
    assert [(r.metric, r.test, paper) for r, paper in named] == [
        ("omega0_deg_s", ANOVA, "P = 0.011, ANOVA"),
        ("beta0_deg", T_TEST, "P = 0.8, Student's t-test"),
        ("max_pitch_near_edge_deg", ANOVA, "P = 0.045, ANOVA")]
    # tail kinematics per condition: only where measured
    tail = condition_summary(trials).set_index(["column", "condition"])
    assert set(tail.index.get_level_values("condition")) == {"tail on"}
    before = on.pitch_before_actuation_deg
    row = tail.loc[("pitch_before_actuation_deg", "tail on")]
    assert (row["mean"], row["sd"], row["n_trials"]) == pytest.approx(
        (before.mean(), before.std(ddof=1), len(before)), abs=TOL)
    # three conditions, or one: not run, and why
    three = trials.assign(condition=np.where(trials.index % 3 == 0, "x", trials.condition))
    results, note = condition_comparisons(three)
    assert results == [] and "carry 3 non-empty condition(s) (tail off, tail on, x)" in note


def test_condition_anova_of_several_individuals_is_repeated_measures():
    trials = _tailed_robot(seed=9, individuals="ABCD", per_cell=3)
    results, _ = condition_comparisons(trials)
    r = next(r for r in results if r.metric == "omega0_deg_s" and r.test == RM_ANOVA)
    row, _ = _direct_rm(trials, "omega0_deg_s", "condition")
    assert (r.statistic, r.p) == pytest.approx((row["F Value"], row["Pr > F"]), rel=0,
                                               abs=TOL)
    assert r.df == (1.0, 3.0)
    assert [x.test for x, _ in section_35(results, ("tail off", "tail on"))] == [
        RM_ANOVA, T_TEST, RM_ANOVA]


def test_summarize_reports_the_conditions(tmp_path):
    trials = _tailed_robot(seed=10, per_cell=5)
    out = _session(tmp_path, trials)
    summarize([out], tmp_path / "report", body_length_m=0.25)
    text = (tmp_path / "report" / "summary.md").read_text()
    assert "Compared: tail off vs tail on" in text
    for metric in ("omega0_deg_s", "max_pitch_near_edge_deg"):
        r = next(r for r in condition_comparisons(trials)[0]
                 if r.metric == metric and r.test == ANOVA)
        assert f"- {r.text()} (paper: P = 0." in text
    for name in (RM_ANOVA.split(" (")[0], "ANOVA", "Tukey's HSD", "Student's t-test"):
        assert name in text
    by_condition = pd.read_csv(tmp_path / "report" / "by_gap_condition.csv")
    expected = traversal_by_gap(trials, 0.25, by="condition")
    np.testing.assert_allclose(by_condition.p_traversed, expected.p_traversed, atol=TOL)
    assert list(by_condition.condition) == list(expected.condition)
    tail = pd.read_csv(tmp_path / "report" / "tail_by_condition.csv")
    assert set(tail.condition) == {"tail on"} and len(tail) == 4


def test_config_reads_the_condition(tmp_path):
    (tmp_path / "trials" / "a").mkdir(parents=True)
    (tmp_path / "trials" / "b").mkdir()
    (tmp_path / "trials.csv").write_text("trial,gap_length_m,condition\na,0.2, tail on \nb,,\n")
    text = (ROOT / "pipelines" / "tailed-robot.toml").read_text()  # has no trials
    (tmp_path / "robot-shell.csv").write_bytes((ROOT / "pipelines" / "robot-shell.csv")
                                               .read_bytes())
    (tmp_path / "c.toml").write_text(text + '\n[[trial]]\nname = "t"\nfolder = "x"\n'
                                     'condition = "tail off"\n\n[[trial]]\nname = "u"\n'
                                     'folder = "y"\ncondition = 3\n\n[trials]\n'
                                     'pattern = "trials/*"\ntable = "trials.csv"\n')
    trials = {t.name: t for t in load_config(tmp_path / "c.toml").trials}
    assert trials["t"].condition == "tail off" and trials["a"].condition == "tail on"
    assert trials["b"].condition == "" and trials["b"].problem == ""
    assert trials["u"].condition == "" and "condition must be a name" in trials["u"].problem
