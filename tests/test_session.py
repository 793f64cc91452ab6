"""Session runs (issue 8): stage caching, overwrite rule, resume after a kill, parallel
trials (local processes and Dask) and bad trials reported without stopping the others."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

import gaptrack.session.stages as stages
from gaptrack.config import load_config
from gaptrack.errors import ConfigError, OutputError, OutputExistsError
from gaptrack.session import Manifest, file_digest, reconstruct_session, stage_key
from gaptrack.session.executor import plan_workers, run_tasks
from gaptrack.synth.hazards import Hazards
from gaptrack.synth.presets import ANIMAL
from gaptrack.synth.studio import RenderSettings, simulate_session
from gaptrack.synth.trial import TrialSpec

TRIALS = ("t0", "t1", "t2")
N_FRAMES = 16
ALL = ("detect", "poses", "kinematics")
TABLES = ("detections", "poses", "body", "kinematics", "trial")


@pytest.fixture(scope="session")
def studio(tmp_path_factory) -> Path:
    """A tiny three-trial animal session (two gaps and a cliff, 16 frames each)."""
    out = tmp_path_factory.mktemp("session") / "studio"
    specs = [(name, TrialSpec(gap, 0.6, np.radians(12), n_frames=N_FRAMES, encounter_fraction=0.5))
             for name, gap in zip(TRIALS, (0.04, 0.03, np.inf), strict=True)]
    # the clean studio: these tests are about running sessions; one sample per pixel of
    # the realistic animal fits above 1 px RMS and is rejected
    simulate_session(ANIMAL, specs, out, jobs=2,
                     settings=RenderSettings(supersample=1, max_shutter_samples=1,
                                             hazards=Hazards.none()))
    return out


@pytest.fixture(scope="session")
def reference(studio, tmp_path_factory) -> tuple[Path, list]:
    """The session reconstructed once, in this process (calibrated from its images)."""
    out = tmp_path_factory.mktemp("reference") / "out"
    reports = reconstruct_session(load_config(studio / "session.toml"), out, jobs=1,
                                  recording=False)
    return out, reports


@pytest.fixture
def copy(reference, tmp_path) -> Path:
    """A private copy of the reference output folder."""
    return Path(shutil.copytree(reference[0], tmp_path / "out"))


def _mtimes(out: Path) -> dict[str, int]:
    return {str(p.relative_to(out)): p.stat().st_mtime_ns for p in out.rglob("*.parquet")
            if p.name not in ("session.parquet", "trials.parquet")}


def _config_with(studio: Path, name: str, extra: str) -> Path:
    path = studio / name
    path.write_text((studio / "session.toml").read_text() + "\n" + textwrap.dedent(extra))
    return path


def _assert_same_tables(out: Path, expected: Path) -> None:
    for trial in TRIALS:
        for name in TABLES:
            pd.testing.assert_frame_equal(pd.read_parquet(out / trial / f"{name}.parquet"),
                                          pd.read_parquet(expected / trial / f"{name}.parquet"))
    pd.testing.assert_frame_equal(pd.read_parquet(out / "trials.parquet"),
                                  pd.read_parquet(expected / "trials.parquet"))
    cols = ["trial", "status", "reason", "outcome", "n_frames", "warnings"]
    pd.testing.assert_frame_equal(pd.read_parquet(out / "session.parquet")[cols],
                                  pd.read_parquet(expected / "session.parquet")[cols])


def test_first_run_reports_and_summaries(reference):
    out, reports = reference
    assert [r.trial for r in reports] == list(TRIALS)
    assert all(r.stages_run == ALL and r.stages_cached == () for r in reports)
    assert {r.status for r in reports} <= {"ok", "rejected"}
    assert all(r.n_frames == N_FRAMES for r in reports)
    table = pd.read_parquet(out / "session.parquet")
    assert list(table.trial) == list(TRIALS)
    assert list(table.stages_run) == ["detect,poses,kinematics"] * 3
    assert len(pd.read_parquet(out / "trials.parquet")) == 3
    manifest = Manifest.read(out / "t0")
    assert set(manifest.stages) == set(ALL)
    assert manifest.stages["detect"]["outputs"] == ["detections.parquet"]
    log = (out / "run.log").read_text()
    assert "run start: gaptrack" in log and "calibration: run" in log and "run end" in log


def test_rerun_skips_everything(studio, copy, monkeypatch):
    def no_detection(*args, **kwargs):
        raise RuntimeError("detection ran again")

    monkeypatch.setattr(stages, "detect_trial", no_detection)
    before = _mtimes(copy)
    reports = reconstruct_session(load_config(studio / "session.toml"), copy, jobs=1,
                                  recording=False)
    assert all(r.stages_cached == ALL and r.stages_run == () for r in reports)
    assert _mtimes(copy) == before
    assert "calibration: cached" in (copy / "run.log").read_text()
    assert set(pd.read_parquet(copy / "session.parquet").stages_cached) == {
        "detect,poses,kinematics"}


def test_classify_change_reruns_only_kinematics(studio, copy):
    before = _mtimes(copy)
    config = load_config(_config_with(studio, "classify.toml", """
        [classify]
        floor_tolerance_m = 0.003
        """))
    reports = reconstruct_session(config, copy, jobs=1, recording=False)
    assert all(r.stages_run == ("kinematics",) and r.stages_cached == ("detect", "poses")
               for r in reports)
    after = _mtimes(copy)
    for trial in TRIALS:
        for name in ("detections", "poses", "body"):
            key = f"{trial}/{name}.parquet"
            assert after[key] == before[key]
        assert after[f"{trial}/trial.parquet"] != before[f"{trial}/trial.parquet"]


def test_recording_stage_follows_kinematics(studio, copy, monkeypatch):
    calls = []

    def fake_recording(path, **kwargs):
        calls.append(kwargs["trial_name"])
        Path(path).write_bytes(b"rrd")

    monkeypatch.setattr("gaptrack.viz.write_recording", fake_recording)
    config = load_config(studio / "session.toml")
    reports = reconstruct_session(config, copy, jobs=1, recording=True)
    assert calls == list(TRIALS)
    assert all(r.stages_run == ("recording",) and r.stages_cached == ALL for r in reports)
    reconstruct_session(config, copy, jobs=1, recording=True)
    assert len(calls) == 3
    changed = load_config(_config_with(studio, "classify2.toml", """
        [classify]
        min_speed_m_s = 0.04
        """))
    reports = reconstruct_session(changed, copy, jobs=1, recording=True)
    assert all(r.stages_run == ("kinematics", "recording") for r in reports)


def test_force_reruns_all(studio, copy):
    reports = reconstruct_session(load_config(studio / "session.toml"), copy, jobs=1,
                                  force=True, recording=False)
    assert all(r.stages_run == ALL and r.stages_cached == () for r in reports)
    assert (copy / "run.log").read_text().count("calibration: run") == 2


def test_stray_outputs_are_refused_before_any_work(studio, copy, tmp_path):
    config = load_config(studio / "session.toml")
    fresh = tmp_path / "fresh"
    (fresh / "t2").mkdir(parents=True)
    (fresh / "t2" / "poses.parquet").write_bytes(b"someone else's")
    with pytest.raises(OutputExistsError, match=r"poses\.parquet") as err:
        reconstruct_session(config, fresh, jobs=1, recording=False)
    assert "--force" in err.value.hint
    assert sorted(p.name for p in fresh.rglob("*")) == ["poses.parquet", "t2"]
    (copy / "t1" / "recording.rrd").write_bytes(b"not ours")
    with pytest.raises(OutputExistsError, match=r"recording\.rrd"):
        reconstruct_session(config, copy, jobs=1, recording=True)
    other = tmp_path / "other"
    other.mkdir()
    (other / "calibration.parquet").write_bytes(b"x")
    with pytest.raises(OutputExistsError, match=r"calibration\.parquet"):
        reconstruct_session(config, other, jobs=1, recording=False)


def test_resume_after_simulated_kill(studio, copy):
    # t1: a stage entry and its outputs gone; t2: killed inside the poses stage (claimed,
    # outputs maybe written, manifest not updated) with its temporary file left behind
    manifest = Manifest.read(copy / "t1")
    for name in manifest.stages.pop("kinematics")["outputs"]:
        (copy / "t1" / name).unlink()
    manifest.record("poses", manifest.stages["poses"]["key"], ["poses.parquet",
                                                              "body.parquet", "segments.parquet"])
    manifest = Manifest.read(copy / "t2")
    manifest.record("poses", "", ["poses.parquet", "body.parquet", "segments.parquet"])
    junk = [copy / "t2" / ".x.part.parquet", copy / "t2" / ".body.k3j2.parquet.part.parquet",
            copy / ".calibration.abc.parquet.part.parquet"]
    for path in junk:
        path.write_bytes(b"half written")
    reports = {r.trial: r for r in reconstruct_session(load_config(studio / "session.toml"),
                                                       copy, jobs=1, recording=False)}
    assert reports["t0"].stages_run == ()
    assert reports["t1"].stages_run == ("kinematics",)
    assert reports["t2"].stages_run == ("poses",)
    assert reports["t2"].stages_cached == ("detect", "kinematics")
    assert not any(p.exists() for p in junk)
    assert "removed 3 temporary file(s)" in (copy / "run.log").read_text()
    # an entry deleted by hand while its file stays: the file is no longer gaptrack's
    manifest = Manifest.read(copy / "t0")
    del manifest.stages["kinematics"]
    manifest.record("detect", manifest.stages["detect"]["key"], ["detections.parquet"])
    with pytest.raises(OutputExistsError, match=r"kinematics\.parquet"):
        reconstruct_session(load_config(studio / "session.toml"), copy, jobs=1,
                            recording=False)


def test_resume_after_sigkill(studio, tmp_path):
    out = tmp_path / "killed"
    script = textwrap.dedent(f"""
        import time
        import gaptrack.session.stages as stages
        from gaptrack.config import load_config
        from gaptrack.session import reconstruct_session
        detect = stages.detect_trial
        def slow(*args, **kwargs):
            time.sleep(1.0)
            return detect(*args, **kwargs)
        stages.detect_trial = slow
        reconstruct_session(load_config({str(studio / "session.toml")!r}), {str(out)!r},
                            jobs=1, recording=False)
        """)
    proc = subprocess.Popen([sys.executable, "-c", script])
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            manifest = Manifest.read(out / "t0")
            if manifest.stages.get("kinematics", {}).get("key"):
                break
            time.sleep(0.02)
        assert proc.poll() is None, "the run ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    finished = [t for t in TRIALS if Manifest.read(out / t).stages.get(
        "kinematics", {}).get("key")]
    assert "t0" in finished and len(finished) < 3
    reports = reconstruct_session(load_config(studio / "session.toml"), out, jobs=1,
                                  recording=False)
    for r in reports:
        assert r.status != "error"
        if r.trial in finished:
            assert r.stages_cached == ALL and r.stages_run == ()
    for path in out.rglob("*"):
        assert ".part" not in path.name
        if path.suffix == ".parquet":
            pq.read_table(path)


def test_sigkill_of_a_parallel_run_stops_its_workers(studio, reference, tmp_path):
    """After a kill -9 of a ``jobs=2`` run, nothing writes into the output folder any more
    (workers die with their parent), and the re-run completes the session."""
    out = tmp_path / "killed2"
    script = textwrap.dedent(f"""
        from pathlib import Path
        from gaptrack.config import load_config
        from gaptrack.session import reconstruct_session
        if __name__ == "__main__":
            reconstruct_session(load_config({str(studio / "session.toml")!r}), Path({str(out)!r}),
                                calibration=Path({str(reference[0] / "calibration.parquet")!r}),
                                jobs=2, recording=False)
        """)
    path = tmp_path / "run.py"
    path.write_text(script)
    proc = subprocess.Popen([sys.executable, str(path)])
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None and not any(
                Manifest.read(out / t).stages.get("detect", {}).get("key") for t in TRIALS):
            time.sleep(0.02)
        assert proc.poll() is None, "the run ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    def state():
        return {p: p.stat().st_mtime_ns for p in out.rglob("*")}
    before = state()
    time.sleep(4.0)  # a trial of this session takes about a second
    assert state() == before
    reports = reconstruct_session(load_config(studio / "session.toml"), out, jobs=1,
                                  calibration=reference[0] / "calibration.parquet",
                                  recording=False)
    assert all(r.status != "error" for r in reports)
    _assert_same_tables(out, reference[0])


def test_parallel_trials_match_serial(studio, reference, tmp_path):
    out = tmp_path / "parallel"
    seen = []
    reports = reconstruct_session(load_config(studio / "session.toml"), out, jobs=2,
                                  recording=False, progress=lambda *a: seen.append(a))
    assert [r.trial for r in reports] == list(TRIALS)
    _assert_same_tables(out, reference[0])
    assert seen[-1][:2] == (3, 3) and seen[-1][2] >= 3 * 3 * N_FRAMES  # frames from the workers


def test_bad_trials_are_reported_and_the_rest_run(studio, reference, tmp_path):
    good = studio / "trials" / "t0"
    missing = tmp_path / "missing-camera"
    missing.mkdir()
    for cam in ("dorsal1", "dorsal2"):
        shutil.copy(good / f"{cam}.mp4", missing)
    (tmp_path / "empty").mkdir()
    truncated = Path(shutil.copytree(good, tmp_path / "truncated"))
    size = (truncated / "lateral.mp4").stat().st_size
    os.truncate(truncated / "lateral.mp4", size // 2)
    extra = Path(shutil.copytree(good, tmp_path / "extra"))
    shutil.copy(good / "lateral.mp4", extra / "topcam.mp4")
    entries = "".join(f'[[trial]]\nname = "{n}"\nfolder = "{tmp_path / n}"\n'
                      f"gap_length_m = {0.8 if n == 'extra' else 0.04}\n\n"  # 0.8: in BL?
                      for n in ("missing-camera", "empty", "truncated", "nowhere", "extra"))
    text = (studio / "session.toml").read_text().split("[[trial]]")[0]
    config_path = tmp_path / "bad.toml"
    config_path.write_text(text + entries)
    out = tmp_path / "out"
    reports = {r.trial: r for r in reconstruct_session(
        load_config(config_path), out, calibration=reference[0] / "calibration.parquet",
        jobs=1, recording=False)}
    # the good trial ran to the end: its 16 frames are too few for an outcome
    assert (reports["extra"].status, reports["extra"].reason) == (
        "rejected", "recording starts too close to the gap (8 frames before the encounter)")
    assert any("topcam.mp4" in w for w in reports["extra"].warnings)
    assert any("16 body lengths" in w and "metres" in w for w in reports["extra"].warnings)
    assert reports["missing-camera"].status == "error"
    assert "lateral" in reports["missing-camera"].reason
    assert str(missing) in reports["missing-camera"].reason
    assert reports["empty"].reason == f"no videos in {tmp_path / 'empty'}"
    assert "lateral.mp4" in reports["truncated"].reason
    assert "not a readable video" in reports["truncated"].reason
    assert "no such trial folder" in reports["nowhere"].reason
    table = pd.read_parquet(out / "session.parquet").set_index("trial")
    log = (out / "run.log").read_text()
    for name, report in reports.items():
        assert table.loc[name, "status"] == report.status
        assert table.loc[name, "reason"] == report.reason
        if report.status == "error":
            assert f"trial {name}: error" in log and report.reason in log
    assert list(pd.read_parquet(out / "trials.parquet").trial) == ["extra"]


def test_internal_errors_stay_in_their_trial(studio, reference, tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise ZeroDivisionError("boom")

    monkeypatch.setattr(stages, "trial_kinematics", broken)
    out = Path(shutil.copytree(reference[0], tmp_path / "out"))
    config = load_config(_config_with(studio, "classify3.toml", """
        [classify]
        turn_back_bl = 0.3
        """))
    reports = reconstruct_session(config, out, jobs=1, recording=False)
    assert all(r.status == "error" and r.reason == "internal error: ZeroDivisionError: boom"
               for r in reports)
    assert all(r.stages_cached == ("detect", "poses") for r in reports)
    log = (out / "run.log").read_text()
    assert "Traceback" in log and 'raise ZeroDivisionError("boom")' in log
    assert "Traceback" not in pd.read_parquet(out / "session.parquet").to_string()


def test_dask_cluster_from_the_cli_matches_local_run(studio, reference, tmp_path):
    """``gaptrack reconstruct --scheduler ADDRESS`` on a LocalCluster of two worker
    processes gives the tables of the local run."""
    distributed = pytest.importorskip("distributed")
    from typer.testing import CliRunner

    from gaptrack.cli import app

    out = tmp_path / "dask"
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        result = CliRunner().invoke(app, [
            "reconstruct", "--config", str(studio / "session.toml"), "-o", str(out),
            "--calibration", str(reference[0] / "calibration.parquet"),
            "--scheduler", cluster.scheduler_address, "--jobs", "2", "--no-recording"])
    assert result.exit_code == 0, result.output
    assert (pd.read_parquet(out / "session.parquet").stages_run == ",".join(ALL)).all()
    _assert_same_tables(out, reference[0])


def test_dask_missing_is_a_config_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)
    with pytest.raises(ConfigError) as err:
        list(run_tasks(len, [[1]], jobs=1, scheduler="tcp://localhost:8786"))
    assert "gaptrack[cluster]" in err.value.hint


def test_executor_basics():
    assert plan_workers(4, 10) == (4, 1)
    assert plan_workers(8, 3) == (3, 2)
    assert plan_workers(8, 3, scheduler="slurm") == (3, 1)
    assert plan_workers(None, 1)[0] == 1
    with pytest.raises(ConfigError):
        plan_workers(0, 3)
    assert list(run_tasks(_square, [1, 2, 3], jobs=1)) == [1, 4, 9]
    errors = list(run_tasks(_square, ["x"], jobs=1, on_error=lambda t, e: type(e).__name__))
    assert errors == ["TypeError"]


def _square(x, tick=None):
    return x * x


def test_digests_keys_and_tolerant_manifests(tmp_path):
    path = tmp_path / "a.bin"
    path.write_bytes(b"x" * (3 << 20))
    first = file_digest(path)
    assert first == file_digest(tmp_path / "." / "a.bin") and len(first) == 32
    path.write_bytes(b"y" * ((3 << 20) + 1))
    assert file_digest(path) != first
    assert stage_key("a", {"x": 1, "y": [np.inf]}) == stage_key("a", {"y": [np.inf], "x": 1})
    assert stage_key("a", np.array([1.0])) != stage_key("a", np.array([1.5]))
    for text in ("{not json", '{"stages": []}', '{"stages": {"detect": 3}}', "[]"):
        (tmp_path / "manifest.json").write_text(text)
        assert Manifest.read(tmp_path).stages == {}
    manifest = Manifest.read(tmp_path)
    manifest.record("detect", "k", ["a.bin"])
    assert Manifest.read(tmp_path).up_to_date("detect", "k")
    assert not Manifest.read(tmp_path).up_to_date("detect", "other")
    path.unlink()
    assert not Manifest.read(tmp_path).up_to_date("detect", "k")


def test_jobqueue_cluster_takes_the_config_table():
    """``--scheduler slurm`` builds a SLURMCluster from ``[cluster]`` (its job script shows
    the options; nothing is submitted, as no SLURM is needed to write the script)."""
    pytest.importorskip("dask_jobqueue")
    from gaptrack.session.executor import _jobqueue_cluster

    with _jobqueue_cluster("slurm", {"queue": "gaps", "cores": 1, "memory": "2GB",
                                     "walltime": "01:30:00"}) as cluster:
        script = cluster.job_script()
    assert "#SBATCH -p gaps" in script and "#SBATCH -t 01:30:00" in script
    with pytest.raises(ConfigError, match="cannot start the pbs cluster"):
        _jobqueue_cluster("pbs", {"cores": 1, "memory": "2GB", "no_such_option": 3})


def _slurm_partition() -> str | None:
    """The default partition of a SLURM cluster that answers ``sinfo``, else None."""
    try:
        listing = subprocess.run(["sinfo", "-h", "-o", "%P"], capture_output=True, text=True,
                                 timeout=5, check=True).stdout.split()
    except (OSError, subprocess.SubprocessError):
        return None
    marked = [name[:-1] for name in listing if name.endswith("*")]
    return (marked or listing or [None])[0]


def test_slurm_cluster_matches_local_run(request, tmp_path):
    """On a real SLURM cluster (run where ``sinfo`` answers; the base temporary folder must
    be on a file system the nodes share, e.g. ``pytest --basetemp=/shared/tmp``), the
    session runs as SLURM jobs through dask-jobqueue and gives the local run's tables.
    On a busy cluster it waits for its two jobs to start."""
    pytest.importorskip("dask_jobqueue")
    partition = _slurm_partition()
    if partition is None:
        pytest.skip("no SLURM cluster answers `sinfo` here")
    studio, reference = request.getfixturevalue("studio"), request.getfixturevalue("reference")
    logs = tmp_path / "slurm-logs"
    config = _config_with(studio, "session-slurm.toml", f"""
        [cluster]
        queue = "{partition}"
        cores = 1
        memory = "1GB"
        walltime = "00:10:00"
        python = "{sys.executable}"
        log_directory = "{logs}"
        """)
    out = tmp_path / "slurm"
    reports = reconstruct_session(load_config(config), out, recording=False, scheduler="slurm",
                                  jobs=2, calibration=reference[0] / "calibration.parquet")
    assert [r.status for r in reports] == [r.status for r in reference[1]]
    _assert_same_tables(out, reference[0])
    assert list(logs.glob("*.err")), "no SLURM job ran a worker"


def test_a_second_run_on_the_same_folder_fails_at_once(studio, copy):
    """While one run holds the output folder, another gets one clear OutputError and
    touches nothing (it would otherwise delete the first run's temporary files); the lock
    goes with the process that held it."""
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time\nfrom gaptrack.io.atomic import folder_lock\n"
         f"with folder_lock({str(copy)!r}):\n    print('held', flush=True)\n    time.sleep(60)"],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        partial = copy / "t0" / ".body.parquet.part-x"
        partial.write_bytes(b"a live writer's file")
        before = _mtimes(copy)
        with pytest.raises(OutputError, match=rf"another gaptrack run .*process {holder.pid}"):
            reconstruct_session(load_config(studio / "session.toml"), copy, jobs=1,
                                recording=False)
        assert partial.exists() and _mtimes(copy) == before
    finally:
        holder.kill()
        holder.wait()
    partial.unlink()
    reports = reconstruct_session(load_config(studio / "session.toml"), copy, jobs=1,
                                  recording=False)
    assert all(r.stages_cached == ALL for r in reports)


def test_a_file_system_without_locks_runs_unlocked_and_says_so(studio, copy, monkeypatch):
    import errno
    import fcntl

    def no_locks(*args):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(fcntl, "flock", no_locks)
    reports = reconstruct_session(load_config(studio / "session.toml"), copy, jobs=1,
                                  recording=False)
    assert all(r.stages_cached == ALL for r in reports)
    assert "cannot be locked here" in (copy / "run.log").read_text()
