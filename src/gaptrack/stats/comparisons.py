"""The paper's comparisons of metrics between conditions (section 2.6), through statsmodels
and scipy.

* Several individuals (animals): **repeated-measures ANOVA** with the individual as subject
  (``statsmodels.stats.anova.AnovaRM``). AnovaRM needs every subject in every condition
  once, so the trials are first averaged per individual and condition (the paper's "means
  of individual means"); an individual missing a condition (e.g. one that always traversed
  a gap, so has no failed trial there) is left out of that test, and the result says so.
* One individual (the robot): **one-way ANOVA** on the trials (``scipy.stats.f_oneway``).
* Where the ANOVA is significant (P < 0.05): **Tukey's HSD** post hoc
  (``statsmodels.stats.multicomp.pairwise_tukeyhsd``) on the same table the ANOVA saw
  (after a repeated-measures ANOVA: the individual means, compared as independent
  groups; statsmodels has no within-subject Tukey).
* Two conditions (the trial table's ``condition``, e.g. tail on vs off, when the accepted
  trials carry exactly two non-empty ones): **Student's t-test** (``scipy.stats.ttest_ind``
  with equal variances) on the trials, and for the tailed robot's comparisons of section
  3.5 (omega0 and the maximal pitch over the near edge) also the ANOVA above over the two
  conditions.

Group summaries are means +- s.d. of individual means (with one individual: of its trials).
A test that cannot be run (too few individuals, trials or conditions) is returned with
``ran = False`` and the reason, never dropped.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

ALPHA = 0.05
"""Significance level at which the ANOVA is followed by Tukey's HSD."""
METRICS = {"v0_m_s": "approach speed v0 (m/s)", "beta0_deg": "initial pitch beta0 (deg)",
           "omega0_deg_s": "initial pitch rate omega0 (deg/s)"}
"""The metrics the paper compares between outcomes and gaps (section 3.4), report names."""
CONDITION_METRICS = {**METRICS,
                     "max_pitch_near_edge_deg": "maximal pitch over the near edge (deg)"}
"""The metrics compared between the two conditions (section 3.5)."""
SECTION_35 = (("omega0_deg_s", "ANOVA", "P = 0.011, ANOVA"),
              ("beta0_deg", "t-test", "P = 0.8, Student's t-test"),
              ("max_pitch_near_edge_deg", "ANOVA", "P = 0.045, ANOVA"))
"""The tailed robot's comparisons in section 3.5: metric, test, the paper's result."""
TAIL_COLUMNS = {"tail_actuation_s": "tail actuation onset - encounter (s)",
                "tail_peak_speed_deg_s": "tail peak angular speed (deg/s)",
                "pitch_before_actuation_deg": "pitch before actuation (deg)",
                "pitch_after_actuation_deg": "pitch after actuation (deg)"}
"""Tail kinematics summarised per condition where measured."""
RM_ANOVA = "repeated-measures ANOVA (individual as subject)"
ANOVA = "one-way ANOVA"
T_TEST = "Student's t-test"
TUKEY = "Tukey's HSD"


@dataclass(frozen=True)
class GroupSummary:
    """One condition of a comparison: mean +- s.d. of individual means."""

    level: str
    mean: float
    sd: float
    n_individuals: int
    n_trials: int


@dataclass(frozen=True)
class Comparison:
    """One test of one metric between the conditions of one factor.

    ``df`` is (numerator, denominator) for an F test and (df, nan) for a t-test.
    ``posthoc`` holds Tukey's HSD table when it was run (else it is empty).
    """

    comparison: str
    metric: str
    test: str
    ran: bool
    statistic: float = float("nan")
    df: tuple[float, float] = (float("nan"), float("nan"))
    p: float = float("nan")
    n: int = 0
    groups: tuple[GroupSummary, ...] = ()
    note: str = ""
    posthoc: pd.DataFrame = field(default_factory=pd.DataFrame, compare=False)

    def text(self) -> str:
        """The result as the paper writes it, e.g. ``F(1, 6) = 4.21, P = 0.086``."""
        name = CONDITION_METRICS.get(self.metric, self.metric)
        if not self.ran:
            return f"{self.comparison}, {name}: {self.test} not run ({self.note})"
        if self.test == T_TEST:
            stat = f"t({self.df[0]:g}) = {self.statistic:.2f}"
        else:
            stat = f"F({self.df[0]:g}, {self.df[1]:g}) = {self.statistic:.2f}"
        groups = "; ".join(f"{g.level}: {g.mean:.3g} +- {g.sd:.2g} (N = {g.n_individuals}, "
                           f"n = {g.n_trials})" for g in self.groups)
        note = f"; {self.note}" if self.note else ""
        return (f"{self.comparison}, {name}: {self.test}: {stat}, P {_p(self.p)} "
                f"[{groups}]{note}")


def _p(p: float) -> str:
    return "< 0.0001" if p < 1e-4 else f"= {p:.2g}"


def group_summaries(trials: pd.DataFrame, metric: str, factor: str) -> tuple[GroupSummary, ...]:
    """Mean +- s.d. (ddof 1) of individual means of ``metric`` per level of ``factor``."""
    out = []
    for level, group in trials.groupby(factor, sort=True):
        per = group.groupby("individual")[metric].mean()
        values = per if len(per) > 1 else group[metric]
        out.append(GroupSummary(str(level), float(values.mean()),
                                float(values.std(ddof=1)) if len(values) > 1 else float("nan"),
                                len(per), len(group)))
    return tuple(out)


def cell_means(trials: pd.DataFrame, metric: str, factor: str) -> tuple[pd.DataFrame, list[str]]:
    """Individual means per level of ``factor``, only individuals with every level.

    Returns the balanced table (columns ``individual``, ``factor``, ``metric``) and the
    individuals left out for a missing level.
    """
    cells = trials.groupby(["individual", factor], as_index=False)[metric].mean()
    levels = trials[factor].nunique()
    count = cells.groupby("individual")[factor].nunique()
    missing = sorted(map(str, count.index[count < levels]))
    return cells[~cells.individual.isin(missing)].reset_index(drop=True), missing


def _tukey(values: pd.Series, labels: pd.Series) -> pd.DataFrame:
    from itertools import combinations

    from statsmodels.stats.multicomp import pairwise_tukeyhsd

    res = pairwise_tukeyhsd(values.to_numpy(float), labels.astype(str).to_numpy(), alpha=ALPHA)
    pairs = list(combinations(map(str, res.groupsunique), 2))
    return pd.DataFrame({"group1": [a for a, _ in pairs], "group2": [b for _, b in pairs],
                         "meandiff": res.meandiffs, "p_adj": res.pvalues,
                         "lower": res.confint[:, 0], "upper": res.confint[:, 1],
                         "reject": res.reject})


def rm_anova(trials: pd.DataFrame, metric: str, factor: str, comparison: str) -> Comparison:
    """Repeated-measures ANOVA of ``metric`` over ``factor``, individual as subject."""
    from statsmodels.stats.anova import AnovaRM

    data = trials.dropna(subset=[metric])
    groups = group_summaries(data, metric, factor)
    cells, missing = cell_means(data, metric, factor)
    left = f"left out for a missing condition: {', '.join(missing)}" if missing else ""
    n_sub, n_lev = cells.individual.nunique(), cells[factor].nunique()
    if n_lev < 2 or n_sub < 2:
        why = (f"{n_sub} individual(s) with every one of {data[factor].nunique()} "
               "condition(s); needs 2 individuals in 2 conditions")
        return Comparison(comparison, metric, RM_ANOVA, False, groups=groups,
                          n=len(data), note="; ".join(filter(None, [why, left])))
    row = AnovaRM(cells, depvar=metric, subject="individual", within=[factor]).fit() \
        .anova_table.loc[factor]
    p = float(row["Pr > F"])
    posthoc = _tukey(cells[metric], cells[factor]) if p < ALPHA else pd.DataFrame()
    return Comparison(comparison, metric, RM_ANOVA, True, float(row["F Value"]),
                      (float(row["Num DF"]), float(row["Den DF"])), p, len(data), groups,
                      "; ".join(filter(None, [f"N = {n_sub} individuals", left])), posthoc)


def one_way_anova(trials: pd.DataFrame, metric: str, factor: str, comparison: str
                  ) -> Comparison:
    """One-way ANOVA of ``metric`` over ``factor`` on the trials (one individual)."""
    from scipy.stats import f_oneway

    data = trials.dropna(subset=[metric])
    groups = group_summaries(data, metric, factor)
    samples = [g[metric].to_numpy(float) for _, g in data.groupby(factor, sort=True)]
    k, n = len(samples), len(data)
    if k < 2 or n <= k:
        return Comparison(comparison, metric, ANOVA, False, groups=groups, n=n,
                          note=f"{n} trial(s) in {k} condition(s); needs 2 conditions and "
                               "more trials than conditions")
    res = f_oneway(*samples)
    p = float(res.pvalue)
    posthoc = _tukey(data[metric], data[factor]) if p < ALPHA else pd.DataFrame()
    return Comparison(comparison, metric, ANOVA, True, float(res.statistic),
                      (float(k - 1), float(n - k)), p, n, groups, "", posthoc)


def anova(trials: pd.DataFrame, metric: str, factor: str, comparison: str) -> Comparison:
    """Repeated-measures ANOVA with several individuals, one-way ANOVA with one."""
    if trials.individual.nunique() > 1:
        return rm_anova(trials, metric, factor, comparison)
    return one_way_anova(trials, metric, factor, comparison)


def t_test(trials: pd.DataFrame, metric: str, group: str, comparison: str) -> Comparison:
    """Student's t-test (equal variances) of ``metric`` between the two values of ``group``."""
    from scipy.stats import ttest_ind

    data = trials.dropna(subset=[metric, group])
    groups = group_summaries(data, metric, group)
    samples = [g[metric].to_numpy(float) for _, g in data.groupby(group, sort=True)]
    if len(samples) != 2 or len(data) < 3:
        return Comparison(comparison, metric, T_TEST, False, groups=groups, n=len(data),
                          note=f"{len(samples)} group(s) of {[len(s) for s in samples]} "
                               "trials; needs two groups and 3 trials")
    res = ttest_ind(*samples, equal_var=True)
    return Comparison(comparison, metric, T_TEST, True, float(res.statistic),
                      (float(len(data) - 2), float("nan")), float(res.pvalue), len(data),
                      groups)


def gap_label(gap_length_m: float) -> str:
    """A gap length as a condition name (``L = 0.03 m``, ``cliff``)."""
    return "cliff" if np.isinf(gap_length_m) else f"L = {gap_length_m:g} m"


def paper_comparisons(trials: pd.DataFrame) -> tuple[list[Comparison], list[str]]:
    """The section 2.6 / 3 comparisons on the accepted trials with an outcome.

    Per finite gap, traversed vs fell; across gaps; and between two conditions
    (:func:`condition_comparisons`). Returns the results and notes on what was not
    compared and why.
    """
    ok = decided_trials(trials).assign(gap=lambda t: t.gap_length_m.map(gap_label))
    results, notes = [], []
    for gap, at in ok[np.isfinite(ok.gap_length_m)].groupby("gap_length_m", sort=True):
        for metric in METRICS:
            results.append(anova(at, metric, "outcome",
                                 f"traversed vs fell at {gap_label(gap)}"))
    if ok.gap.nunique() > 1:
        results += [anova(ok, metric, "gap", "across gap lengths") for metric in METRICS]
    else:
        notes.append(f"across gap lengths: not compared ({ok.gap.nunique()} gap length)")
    by_condition, note = condition_comparisons(trials)
    return results + by_condition, notes + ([note] if note else [])


def decided_trials(trials: pd.DataFrame) -> pd.DataFrame:
    """The accepted trials with an outcome (traversed or fell), ``condition`` filled."""
    ok = trials[(trials.status == "ok") & trials.outcome.isin(["traversed", "fell"])]
    condition = ok.get("condition", pd.Series("", index=ok.index))
    return ok.assign(condition=condition.fillna("").astype(str).str.strip())


def condition_pair(trials: pd.DataFrame) -> tuple[str, str] | None:
    """The two non-empty conditions of the decided trials, sorted; None unless exactly two."""
    levels = sorted(set(decided_trials(trials).condition) - {""})
    return (levels[0], levels[1]) if len(levels) == 2 else None


def condition_label(pair: tuple[str, str]) -> str:
    """The comparison name of two conditions, e.g. ``tail off vs tail on``."""
    return f"{pair[0]} vs {pair[1]}"


def condition_comparisons(trials: pd.DataFrame) -> tuple[list[Comparison], str]:
    """Student's t-tests between the two conditions, and section 3.5's ANOVAs.

    A t-test for each of :data:`CONDITION_METRICS` and the ANOVA (repeated-measures with
    several individuals, one-way with one) of omega0 and of the maximal pitch over the
    near edge, on the decided trials of the two conditions (trials of no condition left
    out). Returns the results and, when not run, the reason (else "").
    """
    ok = decided_trials(trials)
    pair = condition_pair(trials)
    if pair is None:
        levels = sorted(set(ok.condition) - {""})
        return [], (f"{T_TEST} (condition, e.g. tail on vs off): not run, the accepted "
                    f"trials carry {len(levels)} non-empty condition(s)"
                    f"{' (' + ', '.join(levels) + ')' if levels else ''}; needs exactly two")
    data = ok[ok.condition.isin(pair)]
    data = data.assign(**{m: np.nan for m in CONDITION_METRICS if m not in data})
    label = condition_label(pair)
    results = [t_test(data, metric, "condition", label) for metric in CONDITION_METRICS]
    results += [anova(data, metric, "condition", label)
                for metric, test, _ in SECTION_35 if test == "ANOVA"]
    return results, ""


def section_35(results: list[Comparison], pair: tuple[str, str]
               ) -> list[tuple[Comparison, str]]:
    """The results of the section 3.5 comparisons of ``pair``, each with the paper's."""
    label = condition_label(pair)
    out = []
    for metric, test, paper in SECTION_35:
        wanted = (T_TEST,) if test == "t-test" else (RM_ANOVA, ANOVA)
        out += [(r, paper) for r in results
                if r.comparison == label and r.metric == metric and r.test in wanted]
    return out


def condition_summary(trials: pd.DataFrame) -> pd.DataFrame:
    """Tail kinematics (:data:`TAIL_COLUMNS`) per condition where measured (non-NaN).

    One row per column and condition: mean +- s.d. of individual means (one individual:
    of its trials), N individuals, n trials. Empty when no trial has tail kinematics.
    """
    ok = decided_trials(trials)
    rows = []
    for column, name in TAIL_COLUMNS.items():
        measured = ok.dropna(subset=[column]) if column in ok else ok.iloc[:0]
        rows += [{"quantity": name, "column": column, "condition": g.level or "(none)",
                  "mean": g.mean, "sd": g.sd, "n_individuals": g.n_individuals,
                  "n_trials": g.n_trials}
                 for g in group_summaries(measured, column, "condition")]
    return pd.DataFrame(rows, columns=["quantity", "column", "condition", "mean", "sd",
                                       "n_individuals", "n_trials"])


def results_table(results: list[Comparison]) -> pd.DataFrame:
    """One row per test (for ``comparisons.csv``)."""
    return pd.DataFrame([{"comparison": r.comparison, "metric": r.metric, "test": r.test,
                          "ran": r.ran, "statistic": r.statistic, "df_num": r.df[0],
                          "df_den": r.df[1], "p": r.p, "n_trials": r.n, "note": r.note,
                          "groups": "; ".join(f"{g.level}: {g.mean:.6g} +- {g.sd:.6g}"
                                              for g in r.groups)} for r in results])
