"""Studio study (issue 20): the paper's design at small scale, reconstructed and summarised.

Run from the repository root::

    python benchmarks/bench_study.py [--quick] [--trials-per-cell 1] [--out DIR]

Builds the study of :mod:`gaptrack.synth.study` (animal: 7 individuals x 6 gaps; robot: 5
speeds x 5 gaps; ``--trials-per-cell`` each; ``--quick``: 2 animals x 2 gaps and the robot
over 2 gaps), renders every part as a studio session (each preset's default hazards:
realistic for the animal), reconstructs it with the session API (``--jobs`` workers, as
``gaptrack reconstruct``), runs ``summarize`` on each part's output, and checks the result
against the studio's truth: trials accepted or rejected, each animal identified from its
tags alone, CoM error, outcome agreement. Writes the worked example to ``--report``
(default docs/study.md) and prints the row for docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import tempfile
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pandas as pd

from gaptrack.config import load_config
from gaptrack.io.tables import TRUTH_BODY, TRUTH_TRIAL, read_table
from gaptrack.session import reconstruct_session
from gaptrack.stats.report import summarize
from gaptrack.synth.studio import RenderSettings
from gaptrack.synth.study import PARTS, StudyPart, study_design

COM = ["com_x_m", "com_y_m", "com_z_m"]
SHOWN = ["comparison", "metric", "test", "ran", "statistic", "p", "n_trials", "note"]
"""The columns of comparisons.csv the worked example shows."""


@dataclass
class PartResult:
    """What one part's run measured (times in s, errors in mm)."""

    part: StudyPart
    folder: Path
    table: pd.DataFrame
    com_error_mm: np.ndarray  # (F, 2): error, cameras seeing the body
    times: dict[str, float]
    summary: dict
    comparisons: pd.DataFrame


def com_errors_mm(studio: Path, result: Path, trial: str) -> np.ndarray:
    """Per reconstructed frame, the CoM's distance from the truth (mm) and the cameras
    that saw the body, shape (F, 2)."""
    body = result / trial / "body.parquet"
    if not body.exists():
        return np.empty((0, 2))
    got = pd.read_parquet(body).set_index("frame")
    truth = read_table(studio / "trials" / trial / "truth" / "body.parquet", TRUTH_BODY)
    truth = truth.set_index("frame")[COM].reindex(got.index)
    err = 1e3 * np.linalg.norm((got[COM] - truth).to_numpy(), axis=1)
    both = np.column_stack([err, got.n_cameras.to_numpy(float)])
    return both[np.isfinite(err)]


def read_comparisons(path: Path) -> pd.DataFrame:
    """``summarize``'s comparisons.csv; with no comparison at all (no accepted trial with
    an outcome) the file is empty, read as a table without rows."""
    try:
        return pd.read_csv(path)
    except pd.errors.EmptyDataError:
        return pd.DataFrame(columns=SHOWN)


def run_part(part: StudyPart, base: Path, jobs: int) -> PartResult:
    """Render, reconstruct and summarise one part; compare it with the truth."""
    studio, result, report = base / part.name, base / part.name / "result", \
        base / part.name / "summary"
    t0 = time.perf_counter()
    part.simulate(studio, settings=RenderSettings(supersample=2), jobs=jobs, force=True)
    t_render = time.perf_counter() - t0
    config = load_config(studio / "session.toml")
    t0 = time.perf_counter()
    reports = reconstruct_session(config, result, force=True, jobs=jobs, recording=False)
    t_reconstruct = time.perf_counter() - t0
    t0 = time.perf_counter()
    summary = summarize([result], report, body_length_m=part.body_length_m, force=True,
                        config=config)
    t_summarize = time.perf_counter() - t0
    trials = pd.read_parquet(result / "trials.parquet").set_index("trial")
    rows, errors = [], []
    for (name, spec), rep in zip(part.trials, reports, strict=True):
        truth = read_table(studio / "trials" / name / "truth" / "trial.parquet",
                           TRUTH_TRIAL).iloc[0]
        got = trials.loc[name] if name in trials.index else None
        err = com_errors_mm(studio, result, name)
        errors.append(err)
        rows.append({"trial": name, "gap_bl": part.gaps_bl[name], "n_frames": spec.n_frames,
                     "status": rep.status, "reason": rep.reason,
                     "individual": part.individual_of.get(name, ""),
                     "identified": "" if got is None else got.individual,
                     "truth_outcome": truth.outcome,
                     "outcome": "" if got is None else got.outcome,
                     "com_err_max_mm": err[:, 0].max() if err.size else np.nan})
    return PartResult(part, studio, pd.DataFrame(rows),
                      np.concatenate(errors) if errors else np.empty((0, 2)),
                      {"render_s": t_render, "reconstruct_s": t_reconstruct,
                       "summarize_s": t_summarize}, summary,
                      read_comparisons(report / "comparisons.csv"))


def part_lines(r: PartResult) -> list[str]:
    """The worked example's section on one part."""
    t, n = r.table, len(r.table)
    ok = t[t.status == "ok"]
    frames = int(t.n_frames.sum())
    lines = [f"## {r.part.name}", "",
             f"{n} trials ({frames} frames, {t.n_frames.min()}-{t.n_frames.max()} per trial), "
             f"truth: {(t.truth_outcome == 'traversed').sum()} traversed, "
             f"{(t.truth_outcome == 'fell').sum()} fell.", "",
             f"- reconstructed: {len(ok)} ok, {(t.status == 'rejected').sum()} rejected, "
             f"{(t.status == 'error').sum()} errors",
             f"- outcome agrees with the truth: {(ok.outcome == ok.truth_outcome).sum()} of "
             f"{len(ok)} accepted trials"]
    if r.part.individuals:
        right = t[t.identified == t.individual]
        whole = sum(bool((g.identified == g.individual).all())
                    for _, g in t.groupby("individual"))
        lines.append(f"- individual identified from its tags alone (the config names "
                     f"none): {len(right)} of {n} trials; {whole} of "
                     f"{len(r.part.individuals)} individuals in every trial")
    if r.com_error_mm.size:
        err, cameras = r.com_error_mm.T
        lines.append(f"- CoM error vs truth over {err.size} reconstructed frames: max "
                     f"{err.max():.2f} mm, mean {err.mean():.2f} mm; on the "
                     f"{(cameras >= 2).sum()} frames seen by 2 or more cameras max "
                     f"{err[cameras >= 2].max():.2f} mm, mean {err[cameras >= 2].mean():.2f} "
                     f"mm (a single view fixes depth poorly)")
    per = r.times["render_s"] / n, r.times["reconstruct_s"] / n
    lines += [f"- wall time: render {r.times['render_s']:.0f} s ({per[0]:.1f} s/trial), "
              f"reconstruct {r.times['reconstruct_s']:.0f} s ({per[1]:.1f} s/trial), "
              f"summarize {r.times['summarize_s']:.0f} s", ""]
    rejected = t[t.status != "ok"]
    if len(rejected):
        lines += ["Rejected or failed:", "",
                  *(f"- {x.trial}: {x.reason}" for x in rejected.itertuples()), ""]
    shown = r.comparisons[SHOWN]
    lines += [f"### `summarize` report ({r.folder.name}/summary/summary.md)", "",
              *("##" + line if line.startswith("#") else line for line in
                (r.folder / "summary" / "summary.md").read_text().splitlines()), "",
              "### comparisons.csv", "",
              shown.round(4).to_markdown(index=False) if len(shown) else "(empty: no test)",
              "",
              "### Files written by `summarize`", "",
              *(f"- `{Path(f).relative_to(r.folder)}`" for f in r.summary["files"]), ""]
    return lines


def commit() -> str:
    """The short commit of the repository (with ``+`` if the tree has changes)."""
    def git(*args: str) -> str:
        return subprocess.run(["git", *args], capture_output=True, text=True,
                              check=False).stdout.strip()
    return git("rev-parse", "--short", "HEAD") + ("+" if git("status", "--porcelain") else "")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="2 animals x 2 gaps and the robot over 2 gaps")
    parser.add_argument("--trials-per-cell", type=int, default=1)
    parser.add_argument("--parts", default="animal,robot",
                        help=f"comma-separated parts of {', '.join(PARTS)}")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--report", type=Path, default=Path("docs/study.md"))
    args = parser.parse_args()
    base = args.out or Path(tempfile.mkdtemp(prefix="gaptrack-study-"))
    started, load0, code = datetime.now(UTC), os.getloadavg(), commit()
    t0 = time.perf_counter()
    parts = study_design(args.parts.split(","), args.trials_per_cell, quick=args.quick)
    t_design = time.perf_counter() - t0
    results = [run_part(part, base, args.jobs) for part in parts]
    total = time.perf_counter() - t0
    load1 = os.getloadavg()
    n = sum(len(r.table) for r in results)
    command = ("python benchmarks/bench_study.py" + (" --quick" if args.quick else "")
               + (f" --trials-per-cell {args.trials_per_cell}"
                  if args.trials_per_cell != 1 else ""))
    machine = (f"{platform.machine()}, {os.cpu_count()} cores, Python "
               f"{platform.python_version()}; load average {load0[0]:.1f} at the start, "
               f"{load1[0]:.1f} at the end")
    lines = ["# The studio study: a worked example", "",
             "The paper's experimental design (sections 2.1-2.4, 2.6) at small scale, "
             "simulated by the studio, reconstructed by gaptrack and summarised by "
             "`gaptrack summarize`. Written by", "", f"    {command}", "",
             f"on {started:%Y-%m-%d %H:%M} UTC, commit {code}, {machine}; "
             f"{args.jobs} jobs.", "",
             "**Design** (`gaptrack.synth.study`): animal: 7 individuals (own tag ID from "
             "the master codebook, tag-to-CoM offset of a few mm, body length 4.6 +- 0.2 "
             "cm, drawn once with a fixed seed) over gaps of 0.2-1.0 nominal body lengths "
             "(b = 5 cm) and a cliff; approach speed and pitch drawn from the paper's "
             "reported distributions, incidence from its heading-minus-yaw spread (a "
             "stand-in); robot: 5 speeds x 5 gaps (0.2-1.0 body "
             "lengths); the tailed-robot part (tail on vs off at 4 gaps) is not in this "
             "run. Each trial has 30 frames before the encounter and ends 10 frames after "
             "its outcome shows. Each preset's default hazards (animal: realistic, robot: "
             "none), supersample 2. The session config names no trial's individual: the "
             "pipeline tells it from the tags seen.", "",
             "**Steps**: `StudyPart.simulate` (= `gaptrack simulate`), "
             "`reconstruct_session` (= `gaptrack reconstruct`, no recordings), "
             "`summarize` (= `gaptrack summarize`, without the session recording) on each "
             "part's output.", "",
             f"**Total**: {n} trials in {total / 60:.1f} min ({total / n:.1f} s/trial; "
             f"design {t_design:.0f} s). Outputs were in `{base}`.", ""]
    for r in results:
        lines += part_lines(r)
    args.report.write_text("\n".join(lines).rstrip() + "\n")
    print("\n".join(lines))
    ok = sum(int((r.table.status == "ok").sum()) for r in results)
    agree = sum(int(((r.table.status == "ok") & (r.table.outcome == r.table.truth_outcome))
                    .sum()) for r in results)
    errs = np.concatenate([r.com_error_mm for r in results])[:, 0]
    print("\nRow for docs/benchmarks.md:\n")
    print(f"| {started:%Y-%m-%d} | {code} | `{command}` | {n} | {ok} | {agree} | "
          f"{errs.max():.2f} / {errs.mean():.2f} | "
          + " / ".join(f"{r.times['render_s'] + r.times['reconstruct_s']:.0f}"
                       for r in results)
          + f" | {total / 60:.1f} min ({total / n:.0f} s/trial) | "
          f"{load0[0]:.1f}-{load1[0]:.1f} |")


if __name__ == "__main__":
    main()
