"""``gaptrack summarize`` and ``gaptrack export``: a session's statistics, figures, tables."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from gaptrack.errors import ConfigError
from gaptrack.io.atomic import check_writable, write_atomic
from gaptrack.stats import figures
from gaptrack.stats.comparisons import TUKEY, Comparison, paper_comparisons, results_table
from gaptrack.stats.overrides import apply_overrides, read_overrides
from gaptrack.stats.summary import load_session, logistic_regression, traversal_by_gap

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


def summarize(outputs: Sequence[str | Path], report: str | Path, *, body_length_m: float,
              force: bool = False, config=None, overrides: str | Path | None = None) -> dict:
    """Write per-gap probabilities, the regression, the comparisons of section 2.6, all
    trial rows and the figures; with a ``config`` also a session recording (every head
    path coloured by outcome). ``overrides`` (a CSV, :mod:`gaptrack.stats.overrides`) is
    applied before any statistic and listed in the report."""
    report = Path(report)
    trials, kinematics = load_session(outputs)
    manual = [] if overrides is None else read_overrides(overrides)
    if overrides is not None:
        trials = apply_overrides(trials, manual, overrides)
    files = {name: report / name for name in ("by_gap.csv", "regression.csv",
                                              "comparisons.csv", "trials.csv", "summary.md")}
    for path in files.values():
        check_writable(path, force=force)
    by_gap = traversal_by_gap(trials, body_length_m)
    regression, note = logistic_regression(trials)
    results, notes = paper_comparisons(trials)
    write_atomic(files["by_gap.csv"], lambda p: by_gap.to_csv(p, index=False))
    write_atomic(files["regression.csv"], lambda p: regression.to_csv(p, index=False))
    write_atomic(files["comparisons.csv"],
                 lambda p: results_table(results).to_csv(p, index=False))
    write_atomic(files["trials.csv"], lambda p: trials.to_csv(p, index=False))
    made = [*files.values()]
    if len(by_gap):
        made += figures.probability_figure(by_gap, report / "traversal_probability")
    made += figures.reach_figure(trials, body_length_m, report / "maximal_gap")
    made += figures.profile_figure(trials, kinematics, body_length_m, report / "profiles")
    ok = trials[trials.status == "ok"]
    lines = [f"# Session summary ({len(trials)} trials, {len(ok)} accepted)", "",
             "## Manual overrides", "",
             *([f"- {o.text()}" for o in manual] or ["(none)" if overrides is None else
                                                     f"(none in {overrides})"]), "",
             "## Rejected", "", *(f"- {r.trial}: {r.reason}"
                                  for r in trials[trials.status != "ok"].itertuples()), "",
             "## Traversal probability by gap (95 % Wilson interval on pooled trials)", "",
             by_gap.round(3).to_markdown(index=False) if len(by_gap) else "(no finite gaps)",
             "", "## Logistic regression", "", note, "",
             regression.round(4).to_markdown(index=False) if len(regression) else "", "",
             *_comparison_lines(results, notes)]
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
