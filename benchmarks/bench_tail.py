"""Tailed-robot benchmark (issue 20): the tail's angle and timing, and the body pose beside
the untailed robot's, on studio sessions reconstructed against the truth.

Run from the repository root (renders, then reconstructs; about 15 minutes on 2 cores)::

    python benchmarks/bench_tail.py [--frames 220] [--supersample 2] [--jobs 2] [--out DIR]

Renders the same trials (a 1 body-length gap at the paper's 1.9 m/s) three ways: the
tailed robot with its tail actuated, with its tail at rest, and the plain robot; each
session is calibrated from its own rendered Lego grid and reconstructed by the session
API. Prints a Markdown report: the tail angle's error against the truth (every frame
with a fitted tail), the actuation onset, peak speed and body pitch around the swing
against the truth, and the CoM and pitch errors of the tailed sessions beside the plain
robot's (rendered in the tailed robot's views) on the frames that both track.
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time
from dataclasses import replace
from datetime import date
from pathlib import Path

import numpy as np
import pandas as pd

from gaptrack.config import load_config
from gaptrack.io.tables import (
    BODY,
    SEGMENTS,
    TRIAL,
    TRUTH_BODY,
    TRUTH_SEGMENTS,
    TRUTH_TRIAL,
    read_table,
)
from gaptrack.session import reconstruct_session
from gaptrack.synth.presets import PRESETS
from gaptrack.synth.studio import RenderSettings, simulate_session
from gaptrack.synth.trial import TrialSpec

COM = ["com_x_m", "com_y_m", "com_z_m"]


def _specs(frames: int, tail: bool | None, n: int) -> list[tuple[str, TrialSpec]]:
    """``n`` trials of a 1 BL gap at 1.9 m/s (phases differ); ``tail`` None: no tail."""
    out = []
    for k in range(n):
        extra = {} if tail is None else {"tail_actuated": tail}
        spec = TrialSpec(0.25, 1.9, np.radians(-2.0), n_frames=frames, encounter_fraction=0.5,
                         phase=1.3 * k, **extra)
        out.append((f"t{k}", spec))
    return out


def _session(name: str, preset, tail: bool | None, args, root: Path) -> dict:
    studio, out = root / name / "studio", root / name / "out"
    t0 = time.perf_counter()
    simulate_session(preset, _specs(args.frames, tail, args.trials), studio, force=True,
                     jobs=args.jobs, settings=RenderSettings(supersample=args.supersample))
    t_render = time.perf_counter() - t0
    t0 = time.perf_counter()
    reports = reconstruct_session(load_config(studio / "session.toml"), out, force=True,
                                  jobs=args.jobs, recording=False)
    t_reconstruct = time.perf_counter() - t0
    trials = {}
    for r in reports:
        truth = studio / "trials" / r.trial / "truth"
        got = out / r.trial
        entry = {"status": r.status, "reason": r.reason,
                 "body": read_table(got / "body.parquet", BODY).set_index("frame"),
                 "truth_body": read_table(truth / "body.parquet", TRUTH_BODY).set_index("frame"),
                 "trial": read_table(got / "trial.parquet", TRIAL).iloc[0],
                 "truth_trial": read_table(truth / "trial.parquet", TRUTH_TRIAL).iloc[0]}
        if tail is not None:
            entry["segments"] = read_table(got / "segments.parquet", SEGMENTS).set_index("frame")
            entry["truth_segments"] = read_table(truth / "segments.parquet",
                                                 TRUTH_SEGMENTS).set_index("frame")
        trials[r.trial] = entry
    return {"trials": trials, "render_s": t_render, "reconstruct_s": t_reconstruct}


def _body_errors(entry: dict, frames: pd.Index) -> tuple[np.ndarray, np.ndarray]:
    got, truth = entry["body"].reindex(frames), entry["truth_body"].reindex(frames)
    com = 1e3 * np.linalg.norm((got[COM] - truth[COM]).to_numpy(), axis=1)
    return com, np.abs(got.pitch_deg - truth.pitch_deg).to_numpy()


def _tracked(entry: dict) -> pd.Index:
    body = entry["body"]
    return body.index[np.isfinite(body[COM].to_numpy()).all(axis=1)]


def report(sessions: dict, args) -> str:
    lines = [f"## Tailed robot (issue 20), {date.today()}", "",
             f"Machine: {platform.processor() or platform.machine()}, "
             f"{platform.python_version()}; {args.trials} trial(s) per session of "
             f"{args.frames} frames (1 BL gap, 1.9 m/s), supersample {args.supersample}.", ""]
    lines += ["| session | render (s) | reconstruct (s) | trials ok / rejected |",
              "|---|---|---|---|"]
    for name, s in sessions.items():
        status = [e["status"] for e in s["trials"].values()]
        lines.append(f"| {name} | {s['render_s']:.0f} | {s['reconstruct_s']:.0f} | "
                     f"{status.count('ok')} / {status.count('rejected')} |")
    lines += ["", "**Tail angle** (every frame with a fitted tail, against the truth):", "",
              "| session | frames fitted | max error (deg) | RMS error (deg) |",
              "|---|---|---|---|"]
    for name in ("tail on", "tail off"):
        errors, fitted, total = [], 0, 0
        for e in sessions[name]["trials"].values():
            seg, truth = e["segments"], e["truth_segments"].reindex(e["segments"].index)
            err = (seg.angle_deg - truth.angle_deg).to_numpy()
            fitted += int(np.isfinite(err).sum())
            total += len(err)
            errors.append(err[np.isfinite(err)])
        err = np.concatenate(errors)
        lines.append(f"| {name} | {fitted} of {total} | {np.abs(err).max():.3f} | "
                     f"{np.sqrt(np.mean(err**2)):.3f} |")
    lines += ["", "**Tail timing** (tail on):", "",
              "| trial | onset error (ms) | peak speed (deg/s), truth | pitch before / after "
              "actuation (deg), truth at those instants | outcome (truth) |",
              "|---|---|---|---|---|"]
    for trial, e in sessions["tail on"]["trials"].items():
        row, truth = e["trial"], e["truth_trial"]
        onset = 1e3 * (row.tail_actuation_s + row.t_encounter_s
                       - truth.tail_actuation_s - truth.t_encounter_s)
        tb = e["truth_body"]
        t_on = truth.tail_actuation_s + truth.t_encounter_s
        before = np.interp(t_on, tb.time_s, tb.pitch_deg)
        lines.append(f"| {trial} | {onset:+.2f} | {row.tail_peak_speed_deg_s:.1f}, "
                     f"{truth.tail_peak_speed_deg_s:.0f} | {row.pitch_before_actuation_deg:.2f}"
                     f" / {row.pitch_after_actuation_deg:.2f}, {before:.2f} at the onset | "
                     f"{row.outcome} ({truth.outcome}) |")
    lines += ["", "**Body pose** beside the plain robot (same trials; frames both track):", "",
              "| session | frames | CoM error max / mean (mm) | pitch error max / mean (deg) |"
              " on all its tracked frames: CoM max / mean (mm) |", "|---|---|---|---|---|"]
    plain = sessions["plain robot"]["trials"]
    for name, s in sessions.items():
        both_com, both_pitch, all_com = [], [], []
        for trial, e in s["trials"].items():
            frames = _tracked(e).intersection(_tracked(plain[trial]))
            com, pitch = _body_errors(e, frames)
            both_com.append(com)
            both_pitch.append(pitch)
            all_com.append(_body_errors(e, _tracked(e))[0])
        com, pitch, every = (np.concatenate(x) for x in (both_com, both_pitch, all_com))
        lines.append(f"| {name} | {com.size} | {com.max():.3f} / {com.mean():.3f} | "
                     f"{pitch.max():.3f} / {pitch.mean():.3f} | "
                     f"{every.max():.3f} / {every.mean():.3f} ({every.size} frames) |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=220)
    parser.add_argument("--trials", type=int, default=2)
    parser.add_argument("--supersample", type=int, default=2)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    root = args.out or Path(tempfile.mkdtemp(prefix="bench-tail-"))
    sessions = {}
    tailed = PRESETS["tailed-robot"]
    # the plain robot in the tailed robot's wider views, so that the tags' pixel sizes match
    plain = replace(PRESETS["robot"], view_scale_m=tailed.view_scale_m,
                    camera_distance_m=tailed.camera_distance_m)
    for name, preset, tail in (("tail on", tailed, True), ("tail off", tailed, False),
                               ("plain robot", plain, None)):
        sessions[name] = _session(name.replace(" ", "-"), preset, tail, args, root)
    print(report(sessions, args))


if __name__ == "__main__":
    main()
