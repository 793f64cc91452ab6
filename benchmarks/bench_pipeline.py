"""Session-at-scale benchmark (issue 8): end-to-end vs decode, --jobs scaling, memory,
fault injection with a kill -9 and resume.

Run from the repository root (renders first; 20 to 60 minutes on 2 cores)::

    python benchmarks/bench_pipeline.py [--trials 20] [--frames 500] [--repeats 3] [--out DIR]

1. **End to end vs decode.** A studio robot trial (3 cameras, 1920x1080, ``--frames``
   frames) is reconstructed by ``reconstruct_session`` (detection, poses, kinematics,
   outcome, recording; the calibration is made once beforehand, as a session does), in a
   new process (the end-to-end figure) and warm in this one, and,
   alternately in the same run, its videos are only decoded, with the same number of
   worker processes: whole videos (FFmpeg's threads), and keyframe segments as detection
   cuts them (one thread each); the ratio is against the fastest. Medians of the repeats.
   Two floor rows run the same reconstruction with workers that only decode and return
   stored detections: the time the run takes apart from detection.
2. **Scaling.** A ``--trials``-trial animal session (3 cameras, 1280x1024) reconstructed
   with ``jobs=1`` and ``jobs=2``, fresh output folders, alternately: by the ``gaptrack``
   command in a new process each time, and by the library in this process.
3. **Memory.** Peak resident memory of a process reconstructing one robot trial of
   ``N`` and of ``4 N`` frames.
4. **Faults and resume.** A copy of the scaling session with a truncated video, a missing
   camera, a corrupt video and a malformed gap length; a run is killed with SIGKILL once
   half the trials are done, then re-run; every Parquet file is read back.

Prints a Markdown report (paste it into docs/benchmarks.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from datetime import date
from pathlib import Path
from typing import Any

import numpy as np

# gaptrack is imported inside the functions: gaptrack's worker processes re-import
# this script's top-level imports (Python's multiprocessing), and a run of the `gaptrack`
# command does not make its workers import the session, synthesis and table code.

FAST_MIN_SIDE_PX = 24.0  # the e2e trial's tags show 39 px or more


def _render(preset_name: str, names_frames: list[tuple[str, int]], out: Path, jobs: int
            ) -> Path:
    from gaptrack.synth.presets import ANIMAL, ROBOT
    from gaptrack.synth.studio import RenderSettings, simulate_session
    from gaptrack.synth.trial import TrialSpec

    if (out / "session.toml").exists():
        return out
    preset = {"animal": ANIMAL, "robot": ROBOT}[preset_name]
    rng = np.random.default_rng(len(names_frames))
    specs = [(name, TrialSpec(0.8 * preset.body.length_m,
                              preset.speed_m_s * rng.uniform(0.7, 1.2),
                              np.radians(rng.uniform(0, 10)), n_frames=frames,
                              encounter_fraction=0.3, phase=rng.uniform(0, 2 * np.pi)))
             for name, frames in names_frames]
    return simulate_session(preset, specs, out, settings=RenderSettings(supersample=2),
                            force=True, jobs=jobs)


def _decode(path: Path) -> int:
    """Decode with gaptrack's reader (the stored luma plane, FFmpeg's threads)."""
    from gaptrack.io.media import iter_frames

    return sum(1 for _ in iter_frames(path))


def _decode_segment(unit: tuple[str, tuple[int, int | None]]) -> int:
    """Decode one keyframe segment of a video with gaptrack's reader, on one thread (as a
    detection worker does)."""
    from gaptrack.io.media import iter_frames, set_decode_threads

    previous = set_decode_threads(1)
    try:
        path, segment = unit
        return sum(1 for _ in iter_frames(path, *segment))
    finally:
        set_decode_threads(previous)


def _segments(videos: list[Path]) -> list[tuple[str, tuple[int, int | None]]]:
    """The videos' keyframe segments, as detection cuts them, in order of their start."""
    from gaptrack.io.media import keyframe_segments, probe
    from gaptrack.tags.scan import DetectOptions

    units = [(str(v), s) for v in videos
             for s in keyframe_segments(probe(v), DetectOptions().segment_frames)]
    return sorted(units, key=lambda unit: unit[1][0])


def _decode_opencv(path: Path) -> int:
    """Decode with OpenCV's VideoCapture (BGR frames), as OpenCV-based tools do."""
    import cv2

    capture, n = cv2.VideoCapture(str(path)), 0
    while capture.read()[0]:
        n += 1
    capture.release()
    return n


def _decode_all(decode: Callable[[Any], int], items: list, jobs: int) -> float:
    """Seconds to ``decode`` every item (a video or a segment) with ``jobs`` processes."""
    t0 = time.perf_counter()
    if jobs <= 1:
        for item in items:
            decode(item)
    else:
        with ProcessPoolExecutor(min(jobs, len(items))) as pool:
            list(pool.map(decode, items))
    return time.perf_counter() - t0


def _reconstruct(config: Path, out: Path, calibration: Path | None, jobs: int,
                 recording: bool = True, min_side_px: float | None = None
                 ) -> tuple[float, list]:
    from gaptrack.config import load_config
    from gaptrack.session import reconstruct_session

    shutil.rmtree(out, ignore_errors=True)
    cfg = load_config(config)
    if min_side_px is not None:
        cfg = dataclasses.replace(cfg, min_tag_side_px=min_side_px)
    t0 = time.perf_counter()
    reports = reconstruct_session(cfg, out, calibration=calibration, jobs=jobs,
                                  recording=recording)
    elapsed = time.perf_counter() - t0
    bad = [r for r in reports if r.status == "error"]
    if bad:  # a failed run would be timed as a fast one
        raise SystemExit(f"run in {out} failed: {bad[0].trial}: {bad[0].reason}")
    return elapsed, reports


_FRESH = """
import contextlib, sys
sys.path.insert(0, sys.argv[1])  # before the fork server starts: its workers import from it
from pathlib import Path
from _lookup_detection import stand_in
from bench_pipeline import _reconstruct
bench, config, out, calibration, jobs, floor = sys.argv[1:]
with stand_in() if floor else contextlib.nullcontext():
    print(_reconstruct(Path(config), Path(out), Path(calibration), int(jobs))[0])
"""


def _fresh_reconstruct(config: Path, out: Path, calibration: Path, jobs: int,
                       floor: bool = False) -> float:
    """Seconds of ``reconstruct_session`` in a new Python process, from the call on (so with
    its cold start: the fork server, the first probes, rerun's import), as a user's first
    run; gaptrack's own import is not counted, nor is it in the decode rows. With
    ``floor``, the workers only decode and return the detections stored in
    ``$GAPTRACK_BENCH_DETECTIONS`` (:mod:`_lookup_detection`): the run's cost apart from
    detection."""
    done = subprocess.run([sys.executable, "-c", _FRESH, str(Path(__file__).resolve().parent),
                           str(config), str(out), str(calibration), str(jobs),
                           "floor" if floor else ""], capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"end-to-end run failed: {done.stderr.strip()[-300:]}")
    return float(done.stdout.split()[-1])


def end_to_end(base: Path, frames: int, jobs: int, repeats: int = 3) -> str:
    from _lookup_detection import stand_in, store

    from gaptrack.config import load_config

    session = _render("robot", [("robot", frames)], base / "e2e", jobs)
    config = session / "session.toml"
    calib_s, _ = _reconstruct(config, base / "e2e-calib", None, jobs, recording=False)
    calibration = base / "e2e-calib" / "calibration.parquet"
    store(base / "e2e-calib" / "robot" / "detections.parquet", load_config(config).cameras,
          Path(os.environ["GAPTRACK_BENCH_DETECTIONS"]))
    videos = sorted((session / "trials" / "robot").glob("*.mp4"))
    segments = _segments(videos)
    runs: dict[str, list[float]] = {}
    for _ in range(repeats):  # interleaved, so drifts in machine load hit every row alike
        for name, decode, items, workers in (
                ("ours", _decode, videos, jobs), ("ours1", _decode, videos, 1),
                ("ours_seg", _decode_segment, segments, jobs),
                ("cv", _decode_opencv, videos, jobs), ("cv1", _decode_opencv, videos, 1)):
            runs.setdefault(name, []).append(_decode_all(decode, items, workers))
        runs.setdefault("fresh", []).append(
            _fresh_reconstruct(config, base / "e2e-out", calibration, jobs))
        runs.setdefault("full", []).append(
            _reconstruct(config, base / "e2e-out", calibration, jobs)[0])
        runs.setdefault("norec", []).append(
            _reconstruct(config, base / "e2e-out", calibration, jobs, False)[0])
        runs.setdefault("min24", []).append(
            _reconstruct(config, base / "e2e-out24", calibration, jobs,
                         min_side_px=FAST_MIN_SIDE_PX)[0])
        runs.setdefault("floor_fresh", []).append(
            _fresh_reconstruct(config, base / "e2e-floor", calibration, jobs, floor=True))
        with stand_in():
            runs.setdefault("floor", []).append(
                _reconstruct(config, base / "e2e-floor", calibration, jobs)[0])
    t = {k: float(np.median(v)) for k, v in runs.items()}
    ours, cv = min(t["ours"], t["ours1"], t["ours_seg"]), min(t["cv"], t["cv1"])
    rows = [(f"decode only, gaptrack's reader (luma), {jobs} workers", t["ours"]),
            ("decode only, gaptrack's reader (luma), one process", t["ours1"]),
            (f"decode only, gaptrack's reader (luma), keyframe segments, {jobs} workers of "
             "one thread", t["ours_seg"]),
            (f"decode only, OpenCV VideoCapture (BGR), {jobs} workers", t["cv"]),
            ("decode only, OpenCV VideoCapture (BGR), one process", t["cv1"]),
            ("**reconstruct, with recording, in a new process**", t["fresh"]),
            ("reconstruct, with recording, warm (again in this process)", t["full"]),
            ("reconstruct, --no-recording, warm", t["norec"]),
            (f"reconstruct, with recording, session.min_tag_side_px = {FAST_MIN_SIDE_PX:g}, "
             "warm", t["min24"]),
            ("floor: reconstruct, with recording, in a new process, workers only decode",
             t["floor_fresh"]),
            ("floor: reconstruct, with recording, warm, workers only decode", t["floor"])]
    sides = _tag_sides(base / "e2e-out" / "robot" / "detections.parquet")
    return "\n".join([
        f"Robot trial, 3 cameras x {frames} frames, 1920x1080, jobs={jobs}, "
        f"{repeats} interleaved repeats, medians; each ratio is against the fastest way of "
        "decoding with that reader:",
        "",
        "| | s | vs decode, gaptrack's reader | vs decode, OpenCV |",
        "|---|---|---|---|",
        *[f"| {name} | {sec:.2f} | {sec / ours:.2f}x | {sec / cv:.2f}x |" for name, sec in rows],
        "",
        "The bold row is the end-to-end figure: a first run in a new process. A warm run "
        "reuses the fork server, the probes and rerun, imported by the run before. In the "
        "floor rows the workers decode their segments and hand back the detections of an "
        "earlier run (benchmarks/_lookup_detection.py), so poses, kinematics and the "
        "recording do the same work: what the run costs apart from detection.",
        "",
        f"Tag sides in this trial: {sides.min():.0f} to {sides.max():.0f} px, so the "
        f"last row finds the same tags; the default searches down to 10 px.",
        "",
        f"(Calibration from the Lego-grid images, once per session: {calib_s:.1f} s.)"])


def _tag_sides(detections: Path) -> np.ndarray:
    import pyarrow.parquet as pq

    table = pq.read_table(detections).to_pandas()
    corners = table[[f"{a}{i}" for i in range(4) for a in "uv"]].to_numpy().reshape(-1, 4, 2)
    return np.linalg.norm(corners - np.roll(corners, -1, axis=1), axis=2)


def _spin(n: int) -> int:
    total = 0
    for i in range(n):
        total += i * i
    return total


def machine_ceiling(repeats: int = 3) -> float:
    """Speed-up of two processes over one on fixed pure-Python work: what the machine's
    two cores give at best (shared hosts may map them onto one physical core)."""
    ratios = []
    with ProcessPoolExecutor(2) as pool:
        list(pool.map(_spin, [10, 10]))  # start the workers
        for _ in range(repeats):
            t0 = time.perf_counter()
            _spin(5_000_000)
            _spin(5_000_000)
            serial = time.perf_counter() - t0
            t0 = time.perf_counter()
            list(pool.map(_spin, [5_000_000] * 2))
            ratios.append(serial / (time.perf_counter() - t0))
    return float(np.median(ratios))


def _cli_reconstruct(config: Path, out: Path, calibration: Path, jobs: int) -> float:
    """Wall time of ``gaptrack reconstruct --config ... --jobs N`` in a new process."""
    command = Path(sys.executable).with_name("gaptrack")
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    done = subprocess.run([str(command), "reconstruct", "--config", str(config), "-o",
                           str(out), "--calibration", str(calibration), "--jobs", str(jobs)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"scaling run failed (jobs={jobs}): {done.stderr.strip()[-300:]}")
    return time.perf_counter() - t0


def scaling(session: Path, base: Path, repeats: int = 5) -> str:
    """``--jobs 1`` vs ``--jobs 2`` on the 20-trial session, two ways.

    The ``gaptrack`` command, each run a new process, as users run it: both pay their
    start-up (imports), and the two workers of ``--jobs 2`` import in parallel. And the
    library called in this process, warm after the first run: ``jobs=1`` then pays no
    imports at all while each worker of ``jobs=2`` still does (about 1.3 s each), a bias
    against ``jobs=2`` that grows as trials get faster.
    """
    config = session / "session.toml"
    calibration = base / "scale-calib" / "calibration.parquet"
    if not calibration.exists():
        _reconstruct(config, base / "scale-calib", None, 1, recording=False)
    cli: dict[int, list[float]] = {1: [], 2: []}
    lib: dict[int, list[float]] = {1: [], 2: []}
    ceilings = []
    for _ in range(repeats):  # interleaved, so load drifts hit every row alike
        ceilings.append(machine_ceiling())
        for jobs in (1, 2):
            cli[jobs].append(_cli_reconstruct(config, base / f"scale-cli-{jobs}", calibration,
                                              jobs))
            lib[jobs].append(_reconstruct(config, base / f"scale-{jobs}", calibration,
                                          jobs)[0])

    def row(name: str, times: dict[int, list[float]]) -> str:
        t1, t2 = (float(np.median(times[j])) for j in (1, 2))
        pairs = ", ".join(f"{a / b:.2f}x" for a, b in zip(times[1], times[2], strict=True))
        return f"| {name} | {t1:.1f} | {t2:.1f} | **{t1 / t2:.2f}x** | {pairs} |"

    from gaptrack.config import load_config

    n = len(load_config(config).trials)
    return "\n".join([
        f"{n}-trial animal session, {repeats} interleaved repeats, medians (s):", "",
        "| run | jobs=1 | jobs=2 | speed-up | each repeat |", "|---|---|---|---|---|",
        row("`gaptrack reconstruct --config ... --jobs N` (new process each)", cli),
        row("library call in this (warm) process", lib), "",
        f"Machine ceiling in the same run (pure-Python work, 2 processes vs 1): "
        f"{float(np.median(ceilings)):.2f}x (each repeat: "
        f"{', '.join(f'{c:.2f}x' for c in ceilings)})."])


# Peak resident memory of this process's own address space: Linux's VmHWM, which starts
# afresh at exec. getrusage's ru_maxrss does not (it is kept across exec), so a child
# started from this large benchmark process would report this process's peak instead.
_MEMORY_SCRIPT = """
import resource, sys
from pathlib import Path
from typing import Any
from gaptrack.config import load_config
from gaptrack.session import reconstruct_session
reconstruct_session(load_config(sys.argv[1]), Path(sys.argv[2]),
                    calibration=Path(sys.argv[3]), jobs=1)
try:
    status = Path("/proc/self/status").read_text()
    print(next(int(line.split()[1]) for line in status.splitlines()
               if line.startswith("VmHWM:")))
except OSError:
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


def memory(base: Path, frames: int, jobs: int) -> str:
    rows = []
    for n in (frames, 4 * frames):
        session = _render("robot", [("robot", n)], base / f"mem-{n}", jobs)
        config = session / "session.toml"
        calib = base / f"mem-{n}-calib"
        _reconstruct(config, calib, None, 1, recording=False)
        out = base / f"mem-{n}-out"
        shutil.rmtree(out, ignore_errors=True)
        run = subprocess.run([sys.executable, "-c", _MEMORY_SCRIPT, str(config), str(out),
                              str(calib / "calibration.parquet")],
                             capture_output=True, text=True, check=True)
        rows.append((n, int(run.stdout.split()[-1]) / 1024))
    (n1, m1), (n2, m2) = rows
    return (f"Peak resident memory of one process reconstructing a 3-camera 1920x1080 robot "
            f"trial (jobs=1, with recording): {n1} frames {m1:.0f} MiB, {n2} frames "
            f"{m2:.0f} MiB (**{m2 / m1:.2f}x** for {n2 // n1}x the frames).")


def _inject_faults(session: Path, faulty: Path) -> dict[str, str]:
    shutil.rmtree(faulty, ignore_errors=True)
    shutil.copytree(session, faulty)
    trials = sorted((faulty / "trials").iterdir())
    truncated, missing, corrupt, bad_gap = (t.name for t in trials[1:5])
    video = faulty / "trials" / truncated / "dorsal1.mp4"
    video.write_bytes(video.read_bytes()[: video.stat().st_size // 2])
    (faulty / "trials" / missing / "lateral.mp4").unlink()
    (faulty / "trials" / corrupt / "dorsal2.mp4").write_bytes(
        np.random.default_rng(0).bytes(200_000))
    text = (faulty / "session.toml").read_text()
    entry = f'name = "{bad_gap}"'
    head, tail = text.split(entry, 1)
    line_end = tail.index("gap_length_m")
    tail = tail[:line_end] + 'gap_length_m = "0.2 m" # malformed\n' + \
        tail[line_end:].split("\n", 1)[1]
    (faulty / "session.toml").write_text(head + entry + tail)
    return {truncated: "truncated video", missing: "missing camera", corrupt: "corrupt video",
            bad_gap: "malformed gap length"}


_KILLED_SCRIPT = """
import sys
from pathlib import Path
from typing import Any
from gaptrack.config import load_config
from gaptrack.session import reconstruct_session
reconstruct_session(load_config(sys.argv[1]), Path(sys.argv[2]),
                    calibration=Path(sys.argv[3]), jobs=int(sys.argv[4]))
"""


def _keyed_stages(manifest: Path) -> tuple[str, ...]:
    """Stages a trial's manifest records as complete (pending ones have an empty key)."""
    try:
        stages = json.loads(manifest.read_text())["stages"]
    except (OSError, ValueError, KeyError):
        return ()
    return tuple(name for name in ("detect", "poses", "kinematics", "recording")
                 if stages.get(name, {}).get("key"))


def faults(session: Path, base: Path, jobs: int) -> str:
    import pyarrow.parquet as pq

    from gaptrack.config import load_config
    from gaptrack.session import reconstruct_session

    faulty = base / "faulty"
    injected = _inject_faults(session, faulty)
    config = faulty / "session.toml"
    calibration = base / "scale-calib" / "calibration.parquet"
    out = base / "faulty-out"
    shutil.rmtree(out, ignore_errors=True)
    n = len(load_config(config).trials)
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_SCRIPT, str(config), str(out),
                             str(calibration), str(jobs)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    while proc.poll() is None and sum("recording" in _keyed_stages(m)
                                      for m in out.glob("*/manifest.json")) < n // 2 - 2:
        time.sleep(0.1)
    time.sleep(0.8)  # into the next trials (about 2 s each on 2 workers)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    keyed = {p.parent.name: _keyed_stages(p) for p in out.glob("*/manifest.json")}
    finished = {t for t, stages in keyed.items() if "recording" in stages}
    partial = {t: stages for t, stages in keyed.items() if t not in finished}
    t0 = time.perf_counter()
    reports = reconstruct_session(load_config(config), out, calibration=calibration,
                                  jobs=jobs)
    rerun_s = time.perf_counter() - t0
    unreadable = []
    for path in out.rglob("*.parquet"):
        try:
            pq.read_table(path)
        except Exception as err:  # any failure to read is what is counted
            unreadable.append(f"{path.name}: {err}")
    lines = [f"{n}-trial session with injected faults, jobs={jobs}; SIGKILL once "
             f"{len(keyed)} trials had started: {len(finished)} finished, "
             f"{len(partial)} part-way (" + ", ".join(
                 f"{t}: {'+'.join(st) or 'no stage'} done" for t, st in sorted(partial.items()))
             + f"); re-run {rerun_s:.1f} s.", "",
             "| trial | injected | status | cause reported | stages recomputed |",
             "|---|---|---|---|---|"]
    for r in reports:
        if r.trial in injected or r.status == "error":
            lines.append(f"| {r.trial} | {injected.get(r.trial, '-')} | {r.status} | "
                         f"{r.reason[:90]} | {', '.join(r.stages_run) or '-'} |")
    good = [r for r in reports if r.trial not in injected]
    n_ok = sum(r.status in ("ok", "rejected") for r in good)
    recomputed = sorted(r.trial for r in reports if r.trial in finished and r.stages_run)
    resumed = "; ".join(f"{r.trial} re-ran {'+'.join(r.stages_run)}" for r in reports
                        if r.trial in partial)
    lines += ["", f"Good trials finished: {n_ok} of {len(good)}. Trials finished before "
              f"the kill and recomputed after it: {len(recomputed)} "
              f"({', '.join(recomputed) or 'none'}); part-way trials: {resumed or 'none'}. "
              f"Parquet files unreadable: {len(unreadable)} "
              f"({'; '.join(unreadable) or 'none'})."]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--frames", type=int, default=500, help="end-to-end trial length")
    parser.add_argument("--session-frames", type=int, default=100,
                        help="frames per trial of the scaling session")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3, help="end-to-end repeats")
    parser.add_argument("--out", type=Path, default=None, help="keep renders here")
    parser.add_argument("--sections", default="e2e,scaling,memory,faults",
                        help="comma-separated subset of e2e, scaling, memory, faults")
    args = parser.parse_args()
    sections = set(args.sections.split(","))
    base = args.out or Path(tempfile.mkdtemp(prefix="gaptrack-bench-"))
    base.mkdir(parents=True, exist_ok=True)
    # the floor rows' detections; set before anything starts gaptrack's fork server,
    # which keeps the environment of its start
    os.environ["GAPTRACK_BENCH_DETECTIONS"] = str(base / "e2e-stored")
    print(f"## Sessions at scale ({date.today()}, {platform.machine()}, {os.cpu_count()} cores,"
          f" Python {platform.python_version()})\n")
    if "e2e" in sections:
        print("### End to end vs decode\n")
        print(end_to_end(base, args.frames, args.jobs, args.repeats))
    if sections & {"scaling", "faults"}:
        session = _render("animal", [(f"t{k:02d}", args.session_frames)
                                   for k in range(args.trials)], base / "scale", args.jobs)
    if "scaling" in sections:
        print("\n### --jobs scaling\n")
        print(scaling(session, base))
    if "memory" in sections:
        print("\n### Memory\n")
        print(memory(base, max(args.frames // 4, 50), args.jobs))
    if "faults" in sections:
        print("\n### Faults, kill -9 and resume\n")
        print(faults(session, base, args.jobs))
    print(f"\nRenders and outputs in {base}; peak memory of this process "
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB.")


if __name__ == "__main__":
    main()
