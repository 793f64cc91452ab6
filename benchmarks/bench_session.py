"""Studio session benchmark (issue 6): >= 40 gap trials reconstructed against the truth.

Run from the repository root (renders, then reconstructs; about half an hour on 2 cores)::

    python benchmarks/bench_session.py [--animal 30] [--robot 10] [--jobs 2] [--out DIR]

Renders an animal and a robot studio session (gaps 0.2-1.0 body lengths and cliffs, a range
of speeds and initial pitch), reconstructs every trial with gaptrack's own calibration
from the rendered Lego grid, and prints a Markdown report: outcome and head-bridging
agreement with the truth, errors of v0, beta0 and omega0 (the paper's definitions applied
to both the reconstruction and the exact truth) and of the cliff reach d.
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time
from datetime import date
from pathlib import Path

import numpy as np
import pandas as pd

from gaptrack.config import load_config
from gaptrack.io.tables import TRUTH_BODY, TRUTH_TRIAL, read_table
from gaptrack.kinematics import classify_trial
from gaptrack.session import reconstruct_session
from gaptrack.synth.presets import ANIMAL, ROBOT
from gaptrack.synth.studio import RenderSettings, simulate_session
from gaptrack.synth.trial import TrialSpec

GAPS_BL = [0.2, 0.4, 0.6, 0.8, 1.0, np.inf]


def _specs(preset, n: int, frames: int, seed: int) -> list[tuple[str, TrialSpec]]:
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        gap = GAPS_BL[k % len(GAPS_BL)]
        speed = preset.speed_m_s * rng.uniform(0.55, 1.35)
        pitch = rng.uniform(0, 20) if preset is ANIMAL else rng.uniform(-3, 8)
        spec = TrialSpec(gap * preset.body.length_m, speed, np.radians(pitch),
                         heading=np.radians(rng.uniform(-10, 10)), n_frames=frames,
                         encounter_fraction=0.3, phase=rng.uniform(0, 2 * np.pi),
                         lateral_offset_m=rng.uniform(-0.02, 0.02))
        out.append((f"{preset.name}-{k:02d}", spec))
    return out


def run(preset, n: int, frames: int, out: Path, jobs: int,
        reconstruct_jobs: int) -> tuple[pd.DataFrame, dict]:
    t0 = time.perf_counter()
    simulate_session(preset, _specs(preset, n, frames, seed=len(preset.name)), out,
                     settings=RenderSettings(supersample=2), force=True, jobs=jobs)
    t_render = time.perf_counter() - t0
    cfg = load_config(out / "session.toml")
    t0 = time.perf_counter()
    statuses = reconstruct_session(cfg, out / "result", force=True, jobs=reconstruct_jobs,
                                   recording=False)
    t_reconstruct = time.perf_counter() - t0
    rows = []
    for trial, status in zip(cfg.trials, statuses, strict=True):
        truth_body = read_table(trial.folder / "truth" / "body.parquet", TRUTH_BODY)
        studio = read_table(trial.folder / "truth" / "trial.parquet", TRUTH_TRIAL).iloc[0]
        true = classify_trial(truth_body, trial=trial.name, fps=cfg.fps, model=cfg.body,
                              gap_length_m=trial.gap_length_m,
                              gap_depth_m=cfg.track.gap_depth_m,
                              track_width_m=cfg.track.width_m).iloc[0]
        got = pd.read_parquet(out / "result" / trial.name / "trial.parquet").iloc[0] \
            if status.status != "error" else None
        rows.append({"trial": trial.name, "gap_bl": trial.gap_length_m / preset.body.length_m,
                     "status": status.status if got is None else got.status,
                     "outcome_ok": got is not None and got.outcome == studio.outcome,
                     "bridged_ok": got is not None and got.head_bridged == studio.head_bridged,
                     "v0_err_pct": np.nan if got is None else 100 * (got.v0_m_s / true.v0_m_s - 1),
                     "beta0_err_deg": np.nan if got is None else got.beta0_deg - true.beta0_deg,
                     "omega0_err_deg_s": np.nan if got is None else
                     got.omega0_deg_s - true.omega0_deg_s,
                     "d_err_pct": 100 * (got.max_reach_m / studio.max_reach_m - 1)
                     if got is not None and not np.isfinite(trial.gap_length_m) else np.nan,
                     "outcome": studio.outcome})
    return pd.DataFrame(rows), {"render_s": t_render, "reconstruct_s": t_reconstruct}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--animal", type=int, default=30)
    parser.add_argument("--robot", type=int, default=10)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--reconstruct-jobs", type=int, default=None,
                        help="worker processes for detection (default: --jobs)")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    base = args.out or Path(tempfile.mkdtemp(prefix="gaptrack-session-"))
    tables, timings = [], {}
    for preset, n, frames in ((ANIMAL, args.animal, 140), (ROBOT, args.robot, 200)):
        if n:
            table, t = run(preset, n, frames, base / preset.name, args.jobs,
                           args.reconstruct_jobs or args.jobs)
            tables.append(table)
            timings[preset.name] = t
    table = pd.concat(tables, ignore_index=True)
    ok = table[table.status == "ok"]
    print(f"## Studio session ({date.today()}, {platform.machine()}, "
          f"Python {platform.python_version()}, {args.jobs} jobs)\n")
    print(f"{len(table)} trials ({(table.outcome == 'traversed').sum()} traversed in truth), "
          f"{len(ok)} accepted; outcome correct {ok.outcome_ok.mean():.1%}, head bridging "
          f"correct {ok.bridged_ok.mean():.1%}.\n")
    print("| error (accepted trials) | max abs | RMS |\n|---|---|---|")
    for col in ("v0_err_pct", "beta0_err_deg", "omega0_err_deg_s", "d_err_pct"):
        v = ok[col].dropna()
        print(f"| {col} | {v.abs().max():.3f} | {np.sqrt(np.mean(v ** 2)):.3f} |")
    print("\n| session | render s | reconstruct s |\n|---|---|---|")
    for name, t in timings.items():
        print(f"| {name} | {t['render_s']:.0f} | {t['reconstruct_s']:.0f} |")
    rejected = table[table.status != "ok"]
    if len(rejected):
        print("\nRejected or failed:", ", ".join(rejected.trial))
    print(f"\nOutputs in {base}")


if __name__ == "__main__":
    main()
