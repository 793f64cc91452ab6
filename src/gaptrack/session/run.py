"""Reconstructing every trial of a session config: cached, resumable, in parallel.

The calibration comes from ``--calibration`` or is made from the config's
``[calibration]`` table (``object`` and an ``images`` pattern with ``{camera}``) into
``OUT/calibration.parquet``, cached by the digests of the images and the object file
(``OUT/manifest.json``). A camera the grid cannot calibrate is left out (and reported)
unless ``[calibration.points.<camera>]`` gives it digitised points (DLTdv layout), which
calibrate it into the same table. Each trial's stages (:mod:`gaptrack.session.stages`) write to
``OUT/<trial>/``; a failing trial is reported and the others still run. The run appends
to ``OUT/run.log`` and replaces the summaries ``OUT/session.parquet`` (one row per trial)
and ``OUT/trials.parquet`` (the trial tables of the accepted and rejected trials).
"""

from __future__ import annotations

import logging
import time
import tomllib
import traceback
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from datetime import datetime
from pathlib import Path
from typing import Any

import pandas as pd

from gaptrack import __version__
from gaptrack.calibration.calibrate import (
    CameraCalibration,
    calibrate_each,
    calibrate_points,
    read_mirrored,
    write_calibration,
)
from gaptrack.calibration.formats import read_calibration_points
from gaptrack.calibration.objects import load_object, object_file
from gaptrack.config import PipelineConfig
from gaptrack.errors import ConfigError, GaptrackError, GeometryError, InputError
from gaptrack.io.atomic import check_writable, folder_lock, remove_partials
from gaptrack.io.tables import CALIBRATION as CALIBRATION_TABLE
from gaptrack.io.tables import SESSION, TRIAL, read_table, write_table
from gaptrack.session.cache import (
    PENDING,
    Manifest,
    check_outputs,
    file_digest,
    media_digest,
    stage_key,
)
from gaptrack.session.executor import Progress, plan_workers, run_tasks
from gaptrack.session.stages import TrialReport, TrialTask, has_gap, run_trial, trial_outputs
from gaptrack.workers import DETECTION_MODULES, TRIAL_MODULES, start_workers

RUN_LOG = "run.log"
CALIBRATION = "calibration.parquet"
LEFT_OUT_SEPARATOR = " :: "
"""Between a left-out camera's name and its reason in the manifest's calibration warnings."""
_log = logging.getLogger("gaptrack.session")
_PANDAS_DTYPES = {"int64": "int64", "float64": "float64", "string": "string", "bool": "bool"}


class _IsoFormatter(logging.Formatter):
    """Log lines stamped with the local ISO 8601 time (milliseconds, UTC offset)."""

    def formatTime(self, record: logging.LogRecord, datefmt: str | None = None) -> str:
        return datetime.fromtimestamp(record.created).astimezone().isoformat(
            timespec="milliseconds")


@contextmanager
def _run_log(path: Path) -> Iterator[logging.Logger]:
    """Append this run's events to ``path`` for the duration of the block."""
    try:
        handler = logging.FileHandler(path, mode="a", encoding="utf-8")
    except OSError as err:
        raise InputError(f"cannot write the run log: {err.strerror}", path=path) from err
    handler.setFormatter(_IsoFormatter("%(asctime)s %(levelname)s %(message)s"))
    level = _log.level
    _log.addHandler(handler)
    _log.setLevel(logging.INFO)
    try:
        yield _log
    finally:
        _log.removeHandler(handler)
        _log.setLevel(level)
        handler.close()


def session_calibration(config: PipelineConfig, out: Path, *, force: bool
                        ) -> tuple[Path, dict[str, str]]:
    """Calibrate from the config's ``[calibration]`` images into ``out/calibration.parquet``.

    Skipped when the images and the object file are unchanged since the last run (unless
    ``force``). A camera the object cannot calibrate (too few of its tags seen, e.g. a
    side camera that sees every tower top edge-on) is left out of the table.

    Returns
    -------
    path : the calibration's path.
    left_out : camera -> why it was not calibrated (one line), also on a cached run.

    Raises
    ------
    GeometryError
        If fewer than two cameras (one for a one-camera config) could be calibrated.
    """
    spec = config.calibration
    if "object" not in spec or "images" not in spec:
        raise ConfigError("calibration.object and calibration.images are needed to calibrate",
                          path=config.path, hint="or pass --calibration calibration.parquet")
    base = config.path.parent
    points = _digitised(config)
    images = {c: base / str(spec["images"]).format(camera=c) for c in config.cameras
              if c not in points}
    obj = object_file(base / str(spec["object"]))
    key = stage_key("calibration", {c: media_digest(p) for c, p in images.items()},
                    file_digest(obj), CALIBRATION_TABLE.names,  # a new column: recalibrate
                    {c: (file_digest(o), file_digest(i), size)
                     for c, (o, i, size) in points.items()})
    manifest = Manifest.read(out)
    if not force and manifest.up_to_date("calibration", key):
        _log.info("calibration: cached (%s)", out / CALIBRATION)
        left_out = dict(w.split(LEFT_OUT_SEPARATOR, 1)
                        for w in manifest.warnings("calibration"))
        return out / CALIBRATION, left_out
    start = time.perf_counter()
    manifest.record("calibration", PENDING, [CALIBRATION])
    cals, failed = calibrate_each(load_object(obj), images) if images else ([], {})
    left_out = {name: err.message.removeprefix(f"camera {name}: ")
                for name, err in failed.items()}
    cals += [_points_calibration(camera, *files) for camera, files in points.items()]
    order = {c: k for k, c in enumerate(config.cameras)}
    cals.sort(key=lambda c: order[c.camera.name])
    if len(cals) < min(2, len(config.cameras)):
        raise GeometryError(
            f"{len(cals)} of {len(config.cameras)} cameras calibrated, 2 are needed for 3-D: "
            + "; ".join(f"{n}: {why}" for n, why in left_out.items()),
            hint="check that every camera's image shows the calibration object (side "
            "cameras: tags on tower sides, docs/calibration.md), or pass --calibration")
    write_calibration(cals, out / CALIBRATION, force=True)
    manifest.record("calibration", key, [CALIBRATION],
                    [f"{n}{LEFT_OUT_SEPARATOR}{why}" for n, why in left_out.items()])
    _log.info("calibration: run, %d cameras, %.2f s", len(cals), time.perf_counter() - start)
    return out / CALIBRATION, left_out


def _digitised(config: PipelineConfig) -> dict[str, tuple[Path, Path, tuple[int, int]]]:
    """The ``[calibration.points.<camera>]`` tables: cameras calibrated from digitised
    points (``object``: x,y,z in the grid's frame; ``image``: DLTdv's ``cam1_X,cam1_Y``;
    ``image_size``: [width, height]) instead of the grid's image."""
    table = config.calibration.get("points", {})
    if not isinstance(table, Mapping):
        raise ConfigError("calibration.points must be a table of cameras", path=config.path)
    out = {}
    for camera, entry in table.items():
        where = f"calibration.points.{camera}"
        if camera not in config.cameras:
            raise ConfigError(f"{where}: {camera!r} is not one of the session's cameras "
                              f"({', '.join(config.cameras)})", path=config.path)
        size = entry.get("image_size") if isinstance(entry, Mapping) else None
        if (not isinstance(entry, Mapping) or not all(
                isinstance(entry.get(k), str) for k in ("object", "image"))
                or not isinstance(size, list) or len(size) != 2
                or not all(isinstance(v, int) and v > 0 for v in size)):
            raise ConfigError(f"{where} needs object and image (CSV files) and image_size "
                              "([width, height] in pixels)", path=config.path,
                              hint='e.g. object = "calibration/lateral_xyz.csv", image = '
                              '"calibration/lateral_uv.csv", image_size = [1280, 1024]')
        base = config.path.parent
        out[camera] = (base / entry["object"], base / entry["image"], (size[0], size[1]))
    return out


def _points_calibration(camera: str, object_csv: Path, image_csv: Path,
                        size: tuple[int, int]) -> CameraCalibration:
    """One camera calibrated from digitised points (DLTdv layout), distortion estimated."""
    xyz, uv = read_calibration_points(object_csv, image_csv)
    if uv.shape[1] != 1:
        raise InputError(f"camera {camera}: the image points hold {uv.shape[1]} cameras; "
                         "give one (cam1_X, cam1_Y)", path=image_csv)
    (cal,) = calibrate_points(xyz, uv, names=[camera], image_sizes=[size],
                              estimate_distortion=True)
    if cal.mirrored:
        raise GeometryError(f"camera {camera}: the digitised points give a mirrored "
                            "(left-handed) frame, the grid's is right-handed", path=image_csv,
                            hint="give the points in DLTdv's pixels (lower-left origin) and "
                            "the object points in the grid's frame")
    return cal


def cluster_options(config: PipelineConfig) -> dict[str, Any]:
    """The optional ``[cluster]`` table of the config: ``dask_jobqueue`` cluster options."""
    try:
        data = tomllib.loads(config.path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as err:
        raise ConfigError(f"cannot read the [cluster] table: {err}", path=config.path) from err
    table = data.get("cluster", {})
    if not isinstance(table, dict):
        raise ConfigError("[cluster] must be a table of dask-jobqueue options",
                          path=config.path)
    return table


def _crashed(task: TrialTask, err: BaseException) -> TrialReport:
    """The report of a trial whose worker raised or died."""
    return TrialReport(task.trial.name, "error",
                       " ".join(f"internal error: {type(err).__name__}: {err}".split()), "",
                       (), (), 0.0, 0, (), "".join(traceback.format_exception(err)))


def _log_report(report: TrialReport) -> None:
    what = report.status + (f" ({report.outcome})" if report.outcome else "")
    line = (f"trial {report.trial}: {what}; run: {','.join(report.stages_run) or '-'}; "
            f"cached: {','.join(report.stages_cached) or '-'}; {report.seconds:.2f} s; "
            f"{report.n_frames} frames")
    if report.status == "error":
        _log.error("%s; error: %s", line, report.reason)
    elif report.reason:
        _log.info("%s; rejected: %s", line, report.reason)
    else:
        _log.info("%s", line)
    for warning in report.warnings:
        _log.warning("trial %s: %s", report.trial, warning)
    if report.traceback:
        _log.error("trial %s: traceback\n%s", report.trial, report.traceback.rstrip())


def session_table(reports: list[TrialReport]) -> pd.DataFrame:
    """The ``session`` table of a run's reports."""
    return pd.DataFrame([{
        "trial": r.trial, "status": r.status, "reason": r.reason, "outcome": r.outcome,
        "stages_run": ",".join(r.stages_run), "stages_cached": ",".join(r.stages_cached),
        "seconds": float(r.seconds), "n_frames": int(r.n_frames),
        "warnings": "; ".join(r.warnings)} for r in reports], columns=SESSION.names)


def _trials_table(config: PipelineConfig, out: Path,
                  reports: Mapping[str, TrialReport]) -> pd.DataFrame:
    rows = [read_table(out / t.name / "trial.parquet", TRIAL) for t in config.trials
            if has_gap(t) and reports[t.name].status != "error"]
    if rows:
        return pd.concat(rows, ignore_index=True)
    return pd.DataFrame({c.name: pd.Series(dtype=_PANDAS_DTYPES[c.dtype])
                         for c in TRIAL.columns})


def reconstruct_session(config: PipelineConfig, out: str | Path, *,
                        calibration: str | Path | None = None, force: bool = False,
                        jobs: int | None = None, scheduler: object = None,
                        progress: Progress | None = None,
                        recording: bool = True) -> list[TrialReport]:
    """Reconstruct every ``[[trial]]`` of ``config`` into ``out/<trial>/``.

    Parameters
    ----------
    config : session config with ``[[trial]]`` entries.
    out : output folder.
    calibration : ``calibration.parquet``; default: calibrate from ``[calibration]``.
    force : recompute every stage and overwrite files gaptrack did not write.
    jobs : parallel workers (default: every core); 1 runs in this process.
    scheduler : run the trials on Dask (see :func:`gaptrack.session.executor.run_tasks`);
        ``"slurm"``/``"pbs"`` clusters take their options from the config's ``[cluster]``.
    progress : ``progress(done, total, frames_done, frames_total, trial)``.
    recording : also write each trial's rerun ``recording.rrd``.

    Returns
    -------
    One report per trial, in the config's order.

    Raises
    ------
    OutputExistsError
        Without ``force``, if any trial folder holds an output file that no earlier run
        recorded in its manifest (checked for every trial before any work starts).
    """
    out = Path(out)
    if not config.trials:
        raise ConfigError("the config lists no trials ([[trial]] entries or a [trials] "
                          "pattern)", path=config.path,
                          hint="give the videos of one trial instead")
    names = [t.name for t in config.trials]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ConfigError(f"trial name(s) used more than once: {', '.join(twice)}",
                          path=config.path, hint="each trial writes to OUT/<name>/")
    workers, inner = plan_workers(jobs, len(names), scheduler)
    if scheduler is None and max(workers, inner) > 1:  # a pool of trials, or of detection
        start_workers(TRIAL_MODULES if workers > 1 else DETECTION_MODULES)
    options = cluster_options(config) if scheduler in ("slurm", "pbs") else None
    check_writable(out / RUN_LOG, force=True)
    # one run per output folder: the checks and the clean-up below rely on it
    with folder_lock(out) as locked:
        for trial in config.trials:
            check_outputs(out / trial.name, trial_outputs(trial, recording=recording),
                          force=force)
        if calibration is None:
            check_outputs(out, [CALIBRATION], force=force)
        removed = [p for folder in [out, *(out / n for n in names)]
                   for p in remove_partials(folder)]
        start = time.perf_counter()
        with _run_log(out / RUN_LOG):
            _log.info("run start: gaptrack %s, %d trials, jobs=%s, scheduler=%s, force=%s, "
                      "recording=%s", __version__, len(names), jobs, scheduler, force, recording)
            if not locked:
                _log.warning("%s cannot be locked here (no file locks on this file system): "
                             "make sure no other run writes to it", out)
            if removed:
                _log.info("removed %d temporary file(s) of an interrupted run: %s", len(removed),
                          ", ".join(str(p) for p in removed))
            try:
                if calibration is None:
                    cal, left_out = session_calibration(config, out, force=force)
                else:
                    cal, left_out = Path(calibration), {}
                for camera, why in left_out.items():
                    _log.warning("calibration: camera %s left out of the 3-D (its video "
                                 "stays in the recordings): %s", camera, why)
                working = config.for_calibration(read_mirrored(cal))  # track placement
            except GaptrackError as err:
                _log.error("calibration failed: %s", err)
                raise
            tasks = [TrialTask(working, t, cal, out / t.name, force, recording, inner,
                               tuple(left_out.items())) for t in config.trials]
            reports: dict[str, TrialReport] = {}
            try:
                for report in run_tasks(run_trial, tasks, jobs=jobs, scheduler=scheduler,
                                        progress=progress, label=lambda t: t.trial.name,
                                        on_error=_crashed, cluster_options=options):
                    reports[report.trial] = report
                    _log_report(report)
            except GaptrackError as err:
                _log.error("run failed: %s", err)
                raise
            ordered = [reports[n] for n in names]
            write_table(session_table(ordered), out / "session.parquet", SESSION, force=True)
            write_table(_trials_table(config, out, reports), out / "trials.parquet", TRIAL,
                        force=True)
            counts = {s: sum(r.status == s for r in ordered) for s in ("ok", "rejected", "error")}
            _log.info("run end: %d ok, %d rejected, %d error, %.2f s", counts["ok"],
                      counts["rejected"], counts["error"], time.perf_counter() - start)
    return ordered
