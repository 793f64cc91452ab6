"""Reconstructing every trial of a session config, one after another.

The calibration comes from ``--calibration`` or is made from the config's
``[calibration]`` table (``object`` and an ``images`` pattern with ``{camera}``) and
written to ``OUT/calibration.parquet``. Each trial's tables go to ``OUT/<trial>/``. A
failing trial is reported and the others still run.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from gaptrack.calibration.calibrate import calibrate_images, read_calibration, write_calibration
from gaptrack.calibration.objects import load_object
from gaptrack.config import PipelineConfig
from gaptrack.errors import ConfigError, GaptrackError
from gaptrack.geometry.camera import Camera
from gaptrack.io.atomic import check_writable
from gaptrack.io.tables import BODY, DETECTIONS, KINEMATICS, POSES, TRIAL, write_table
from gaptrack.reconstruct.run import TrialResult, reconstruct_trial


@dataclass(frozen=True)
class TrialStatus:
    """How one trial went: ``ok`` or ``error`` with the reason and any warnings."""

    trial: str
    status: str
    message: str


def session_calibration(config: PipelineConfig, out: Path, *, force: bool) -> list[Camera]:
    """Calibrate from the config's ``[calibration]`` images; written to OUT."""
    spec = config.calibration
    if "object" not in spec or "images" not in spec:
        raise ConfigError("calibration.object and calibration.images are needed to calibrate",
                          path=config.path, hint="or pass --calibration calibration.parquet")
    base = config.path.parent
    images = {c: base / str(spec["images"]).format(camera=c) for c in config.cameras}
    cals = calibrate_images(load_object(base / str(spec["object"])), images)
    write_calibration(cals, out / "calibration.parquet", force=force)
    return [c.camera for c in cals]


def write_trial(result: TrialResult, folder: Path, *, force: bool) -> None:
    """Write a trial's detections, poses and body tables atomically."""
    write_table(result.detections, folder / "detections.parquet", DETECTIONS, force=force)
    write_table(result.poses, folder / "poses.parquet", POSES, force=force)
    write_table(result.body, folder / "body.parquet", BODY, force=force)
    if result.kinematics is not None:
        write_table(result.kinematics, folder / "kinematics.parquet", KINEMATICS, force=force)
    if result.trial is not None:
        write_table(result.trial, folder / "trial.parquet", TRIAL, force=force)


def reconstruct_session(config: PipelineConfig, out: Path, *,
                        calibration: Path | None = None, force: bool = False,
                        jobs: int | None = None,
                        progress: Callable[[str, int, int], None] | None = None,
                        recording: bool = True) -> list[TrialStatus]:
    """Reconstruct every ``[[trial]]`` of ``config`` into ``out/<trial>/`` (with a rerun
    ``recording.rrd`` each unless ``recording`` is False)."""
    if not config.trials:
        raise ConfigError("the config lists no [[trial]]", path=config.path,
                          hint="give the videos of one trial instead")
    names = ["detections.parquet", "poses.parquet", "body.parquet"] + (
        ["recording.rrd"] if recording else [])
    for trial in config.trials:
        for name in names:
            check_writable(out / trial.name / name, force=force)
    cameras = (read_calibration(calibration) if calibration is not None
               else session_calibration(config, out, force=force))
    statuses, rows = [], []
    for trial in config.trials:
        videos = [trial.folder / f"{c}.mp4" for c in config.cameras]
        missing = [v for v in videos if not v.exists()]
        try:
            if missing:
                raise ConfigError(f"missing video(s): {', '.join(str(m) for m in missing)}")
            gap = trial.gap_length_m if trial.gap_length_m == trial.gap_length_m else None
            result = reconstruct_trial(
                [v for v in videos if v.exists()], cameras, config, jobs=jobs,
                progress=None if progress is None else (
                    lambda d, t, name=trial.name: progress(name, d, t)),
                gap_length_m=gap, trial_name=trial.name, individual=trial.individual)
            write_trial(result, out / trial.name, force=force)
            if recording:
                from gaptrack.viz import write_recording

                write_recording(out / trial.name / "recording.rrd", cameras=cameras,
                                config=config, videos={c: v for c, v in
                                                       zip(config.cameras, videos, strict=True)
                                                       if v.exists()},
                                result=result, trial_name=trial.name, gap_length_m=gap)
            if result.trial is not None:
                rows.append(result.trial)
                row = result.trial.iloc[0]
                summary = (f"{row.outcome}, head bridged: {row.head_bridged}"
                           if row.status == "ok" else f"rejected: {row.reason}")
            else:
                summary = "no gap length: kinematics and outcome skipped"
            statuses.append(TrialStatus(trial.name, "ok", "; ".join([summary,
                                                                      *result.warnings])))
        except GaptrackError as err:
            statuses.append(TrialStatus(trial.name, "error", str(err)))
    if rows:
        write_table(pd.concat(rows, ignore_index=True), out / "trials.parquet", TRIAL,
                    force=True)
    return statuses
