"""``gaptrack summarize`` and ``gaptrack export``: a session's statistics, figures, tables."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from gaptrack.errors import ConfigError
from gaptrack.io.atomic import check_writable, write_atomic
from gaptrack.stats import figures
from gaptrack.stats.comparisons import (
    TUKEY,
    Comparison,
    condition_label,
    condition_pair,
    condition_summary,
    decided_trials,
    gap_label,
    paper_comparisons,
    results_table,
    section_35,
)
from gaptrack.stats.overrides import apply_overrides, read_overrides
from gaptrack.stats.summary import (
    accepted_conditions,
    gap_in_body_lengths,
    load_session,
    logistic_regression,
    traversal_by_gap,
    trial_body_lengths,
)

EXPORT_FORMATS = ("csv", "parquet", "xlsx")


def _comparison_lines(results: list[Comparison], notes: list[str]) -> list[str]:
    """The report's section on the ANOVAs, post hoc tests and t-tests."""
    lines = ["## Comparisons (paper section 2.6)", "",
             "Repeated-measures ANOVA (statsmodels AnovaRM, individual as subject) on "
             "individual means per condition with several individuals, one-way ANOVA "
             "(scipy f_oneway) on the trials with one; Tukey's HSD (statsmodels "
             "pairwise_tukeyhsd) on the same values where P < 0.05; Student's t-test "
             "(scipy ttest_ind, equal variances) for two groups. Groups: mean +- s.d. of "
             "individual means (one individual: of its trials), N individuals, n trials. "
             "An individual without trials in every condition is left out of that "
             "repeated-measures ANOVA (named in its line). Across gap lengths includes "
             "the cliff; traversed vs fell is per finite gap.", ""]
    for r in results:
        lines.append(f"- {r.text()}")
        if len(r.posthoc):
            lines += ["", f"  {TUKEY} post hoc (on the values of the {r.test}):", "",
                      *("  " + row for row in r.posthoc.round(4).to_markdown(
                          index=False).splitlines()), ""]
    return lines + [f"- {note}" for note in notes] + [""]


def _condition_lines(trials: pd.DataFrame, results: list[Comparison],
                     by_condition: pd.DataFrame, tail: pd.DataFrame) -> list[str]:
    """The report's section on the conditions (e.g. tail on vs off, paper section 3.5)."""
    levels = accepted_conditions(trials)
    lines = ["## Conditions (paper section 3.5)", ""]
    if not levels:
        return [*lines, "(no trial names a condition: nothing compared)", ""]
    pair = condition_pair(trials)
    lines += [f"Conditions of the accepted trials: {', '.join(levels)}.", ""]
    if pair is not None:
        lines += [f"Compared: {pair[0]} vs {pair[1]} (Student's t-test on the trials for "
                  "each metric above; the paper's tailed-robot comparisons below).", "",
                  "### As the paper compares the tailed robot", ""]
        lines += [f"- {r.text()} (paper: {paper})" for r, paper in section_35(results, pair)]
        lines.append("")
    lines += ["### Traversal probability by gap and condition (95 % Wilson interval)", "",
              by_condition.round(3).to_markdown(index=False) if len(by_condition)
              else "(no finite gaps)", "", "### Tail kinematics by condition "
              "(mean +- s.d. of individual means; one individual: of its trials)", "",
              tail.round(3).to_markdown(index=False) if len(tail)
              else "(no trial has tail kinematics)", ""]
    return lines


def _template_bodies(trials: pd.DataFrame, config) -> dict:
    """Each individual's template body: its ``[individuals.<name>]`` one, else ``[body]``."""
    return {name: config.individuals.get(name, config.body).template
            for name in map(str, trials.individual.unique())}


def _figures(report: Path, trials: pd.DataFrame, kinematics: dict, by_gap: pd.DataFrame,
             by_condition: pd.DataFrame, results: list[Comparison], body_length_m: float,
             lengths: pd.Series, config) -> tuple[list[Path], list[str]]:
    """Write every figure the data support; returns the files and one line per figure."""
    made, lines = [], []
    pair = condition_pair(trials)
    ok = decided_trials(trials)
    finite = ok[np.isfinite(ok.gap_length_m)]
    if len(by_gap):
        made += figures.probability_figure(by_gap, report / "traversal_probability")
        lines.append("- traversal_probability: traversal probability by gap (figure 5)")
    else:
        lines.append("- traversal_probability: skipped, no accepted trial with a finite gap")
    made += figures.reach_figure(trials, report / "maximal_gap")
    made += figures.profile_figure(trials, kinematics, lengths, report / "profiles")
    lines += ["- maximal_gap: measured vs template d of the cliff trials (figure 5)",
              "- profiles: head height and pitch vs head position by outcome (figure 5)"]
    usable = ok.dropna(subset=["froude", "beta0_deg", "omega0_deg_s"])
    if config is None:
        lines.append("- figure6_template: skipped, no config given (the template needs "
                     "the bodies)")
    elif not len(usable):
        lines.append("- figure6_template: skipped, no accepted trial with Fr, beta0 and "
                     "omega0")
    else:
        files, circles = figures.template_figure(usable, _template_bodies(usable, config),
                                                 pair, report / "figure6_template")
        made += files
        gaps = sorted(set(circles.gap_length_m))
        at = usable[usable.gap_length_m.isin(gaps)]
        where = ", ".join(f"{gap_label(g)} ({bl:.2f} BL)" for g, bl in zip(
            gaps, gap_in_body_lengths(at, body_length_m).groupby(at.gap_length_m).mean(),
            strict=True))
        lines.append("- figure6_template: template d over (Fr, omega0) and (Fr, beta0); "
                     + (f"circles at {where}, the largest gap with both outcomes"
                        + (" in both conditions (else pooled)" if pair else "")
                        if len(circles) else "no circles: no finite gap has both outcomes"))
    if pair is None:
        lines.append(f"- figure9_conditions: skipped, the accepted trials carry "
                     f"{len(accepted_conditions(trials))} non-empty condition(s), needs two")
    elif not len(by_condition):
        lines.append("- figure9_conditions: skipped, no finite gap in the two conditions")
    else:
        files, maxima = figures.condition_probability_figure(
            by_condition[by_condition.condition.isin(pair)], pair,
            report / "figure9_conditions")
        made += files
        lines.append(f"- figure9_conditions: traversal probability by gap, "
                     f"{condition_label(pair)}; (b) the largest gap with observed "
                     "P >= 0.5: " + ", ".join(f"{m.condition} {m.max_gap_bl:.2f} BL"
                                              for m in maxima.itertuples()))
    if not len(finite):
        lines.append("- figureS2_outcomes: skipped, no accepted trial with a finite gap")
    else:
        p_values = {(gap, r.metric): r.p for gap in finite.gap_length_m.unique()
                    for r in results if r.ran
                    and r.comparison == f"traversed vs fell at {gap_label(gap)}"}
        files, _ = figures.outcome_figure(finite, p_values, body_length_m,
                                          report / "figureS2_outcomes")
        made += files
        lines.append("- figureS2_outcomes: v0 and omega0 of traversed vs failed trials per "
                     "gap; * where the section 2.6 test gives P < 0.05")
    return made, lines


def summarize(outputs: Sequence[str | Path], report: str | Path, *, body_length_m: float,
              force: bool = False, config=None, overrides: str | Path | None = None) -> dict:
    """Write per-gap probabilities (also per condition), the regression, the comparisons of
    sections 2.6 and 3.5, tail kinematics per condition, all trial rows and the figures
    (5, 6, 9, S2; each skipped with a line in the report when the data cannot support
    it); with a ``config`` also figure 6 (the template needs each individual's body) and a
    session recording (every head path coloured by outcome). ``body_length_m`` converts
    only the gaps of older trial tables without ``gap_length_bl``. ``overrides`` (a CSV,
    :mod:`gaptrack.stats.overrides`) is applied before any statistic and listed in the
    report."""
    report = Path(report)
    trials, kinematics = load_session(outputs)
    manual = [] if overrides is None else read_overrides(overrides)
    if overrides is not None:
        trials = apply_overrides(trials, manual, overrides)
    files = {name: report / name for name in (
        "by_gap.csv", "by_gap_condition.csv", "tail_by_condition.csv", "regression.csv",
        "comparisons.csv", "trials.csv", "summary.md")}
    for path in files.values():
        check_writable(path, force=force)
    by_gap = traversal_by_gap(trials, body_length_m)
    by_condition = traversal_by_gap(trials.assign(condition=trials.condition.fillna("")),
                                    body_length_m, by="condition")
    if len(by_condition):
        by_condition = by_condition[by_condition.condition != ""].reset_index(drop=True)
    lengths, n_fallback = trial_body_lengths(trials, body_length_m)
    regression, note = logistic_regression(trials)
    results, notes = paper_comparisons(trials)
    tail = condition_summary(trials)
    write_atomic(files["by_gap.csv"], lambda p: by_gap.to_csv(p, index=False))
    write_atomic(files["by_gap_condition.csv"], lambda p: by_condition.to_csv(p, index=False))
    write_atomic(files["tail_by_condition.csv"], lambda p: tail.to_csv(p, index=False))
    write_atomic(files["regression.csv"], lambda p: regression.to_csv(p, index=False))
    write_atomic(files["comparisons.csv"],
                 lambda p: results_table(results).to_csv(p, index=False))
    write_atomic(files["trials.csv"], lambda p: trials.to_csv(p, index=False))
    made = [*files.values()]
    drawn, figure_lines = _figures(report, trials, kinematics, by_gap, by_condition, results,
                                   body_length_m, lengths, config)
    made += drawn
    ok = trials[trials.status == "ok"]
    lengths_note = ("Gaps in each trial's individual's body lengths (trial table "
                    "gap_length_bl), grouped by the physical gap length gap_length_m and "
                    "given as mean +- s.d. of the trials' body lengths.")
    if n_fallback:
        lengths_note += (f" {n_fallback} trial(s) of older tables without gap_length_bl: "
                         f"converted with the session body length {body_length_m:g} m.")
    lines = [f"# Session summary ({len(trials)} trials, {len(ok)} accepted)", "",
             "## Manual overrides", "",
             *([f"- {o.text()}" for o in manual] or ["(none)" if overrides is None else
                                                     f"(none in {overrides})"]), "",
             "## Rejected", "", *(f"- {r.trial}: {r.reason}"
                                  for r in trials[trials.status != "ok"].itertuples()), "",
             "## Body lengths", "", lengths_note, "",
             "## Traversal probability by gap (95 % Wilson interval on pooled trials)", "",
             by_gap.round(3).to_markdown(index=False) if len(by_gap) else "(no finite gaps)",
             "", "## Logistic regression", "", note, "",
             regression.round(4).to_markdown(index=False) if len(regression) else "", "",
             *_comparison_lines(results, notes),
             *_condition_lines(trials, results, by_condition, tail),
             "## Figures (PNG and PDF)", "", *figure_lines, ""]
    write_atomic(files["summary.md"], lambda p: p.write_text("\n".join(lines) + "\n"))
    if config is not None:
        from gaptrack.io.tables import BODY, read_table
        from gaptrack.viz import write_session_recording

        paths = []
        for out in map(Path, outputs):
            paths += [out / "body.parquet"] if (out / "body.parquet").exists() else sorted(
                out.glob("*/body.parquet"))
        bodies = {p.parent.name: read_table(p, BODY) for p in paths}
        runs = [(r.trial, bodies[r.trial], r.outcome) for r in ok.itertuples()
                if r.trial in bodies]
        if runs:
            made.append(write_session_recording(report / "session.rrd", runs, config))
    return {"trials": len(trials), "accepted": len(ok), "files": [str(f) for f in made],
            "regression": note, "overrides": len(manual),
            "tests_run": sum(r.ran for r in results)}


def export(outputs: Sequence[str | Path], folder: str | Path, *, fmt: str = "csv",
           force: bool = False) -> list[Path]:
    """Trial rows and every trial's kinematics (with a ``trial`` column) for spreadsheets."""
    if fmt not in EXPORT_FORMATS:
        raise ConfigError(f"unknown export format {fmt!r}",
                          hint=f"choose one of {', '.join(EXPORT_FORMATS)}")
    folder = Path(folder)
    trials, kinematics = load_session(outputs)
    kin = pd.concat([k.assign(trial=name)[["trial", *k.columns]]
                     for name, k in kinematics.items()], ignore_index=True) \
        if kinematics else pd.DataFrame()
    trials = trials.replace({np.inf: np.nan}) if fmt == "xlsx" else trials
    out = []
    for name, table in (("trials", trials), ("kinematics", kin)):
        path = folder / f"{name}.{fmt}"
        check_writable(path, force=force)
        writer = {"csv": lambda p, t=table: t.to_csv(p, index=False),
                  "parquet": lambda p, t=table: t.to_parquet(p, index=False),
                  "xlsx": lambda p, t=table: t.to_excel(p, index=False)}[fmt]
        write_atomic(path, writer)
        out.append(path)
    return out
