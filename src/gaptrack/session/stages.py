"""One trial of a session as cached stages: detect -> poses -> kinematics -> recording.

=========== =========================================== ====================================
stage       key (besides the gaptrack version)          outputs
=========== =========================================== ====================================
detect      camera media digests, detector options      ``detections.parquet``
poses       detect key, calibration digest, body,       ``poses.parquet``, ``body.parquet``,
            individuals, the trial's individual,        ``segments.parquet``
            track placement, frame offsets, fps
kinematics  poses key, gap length, ``[classify]``,      ``kinematics.parquet``,
            body, track width and gap depth, trial      ``trial.parquet``
            name and individual
recording   kinematics key (or poses key)               ``recording.rrd``
=========== =========================================== ====================================

A stage whose key and outputs match the trial's manifest is skipped (its tables are read
back when a later stage needs them); ``force`` recomputes all. Files a stage writes are
claimed in the manifest before it starts (:mod:`gaptrack.session.cache`), so they may be
replaced later; any other existing file of those names is refused without ``force``.
Kinematics run only for a trial with a gap length.

With ``[individuals]`` in the config a trial runs with its individual's body: the one its
``individual`` names, else the one whose tags its detections show (identified after the
detect stage; tags of none or of several individuals fail the trial with that reason).
"""

from __future__ import annotations

import contextlib
import importlib
import threading
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from gaptrack.calibration.calibrate import read_calibration
from gaptrack.config import PipelineConfig, TrialEntry
from gaptrack.errors import ConfigError, GaptrackError, InputError
from gaptrack.geometry.camera import Camera
from gaptrack.io.tables import (
    BODY,
    DETECTIONS,
    KINEMATICS,
    POSES,
    SEGMENTS,
    TRIAL,
    TableSchema,
    read_table,
    write_table,
)
from gaptrack.kinematics.classify import RULES as CLASSIFY_RULES
from gaptrack.kinematics.classify import gap_length_warning
from gaptrack.reconstruct.run import RULES as POSE_RULES
from gaptrack.reconstruct.run import (
    PoseSolver,
    TrialResult,
    check_inputs,
    detect_trial,
    detection_options,
    estimate_poses,
    identify_individual,
    trial_kinematics,
)
from gaptrack.session.cache import (
    PENDING,
    Manifest,
    check_outputs,
    file_digest,
    media_digest,
    stage_key,
)

VIDEO_SUFFIXES = frozenset({".mp4", ".m4v", ".avi", ".mov", ".mkv", ".webm", ".wmv", ".mpg",
                            ".mpeg", ".mts", ".m2ts", ".flv"})
"""File endings taken as a trial folder's camera videos."""
RECORDING_SUFFIXES = frozenset({".mraw", ".cine"})
"""File endings taken as a trial folder's camera recordings (an MRAW file's ``.cihx`` or
``.cih`` header lies beside it and is not a camera of its own)."""

STAGE_OUTPUTS: dict[str, tuple[str, ...]] = {
    "detect": ("detections.parquet",),
    "poses": ("poses.parquet", "body.parquet", "segments.parquet"),
    "kinematics": ("kinematics.parquet", "trial.parquet"),
    "recording": ("recording.rrd",),
}
_SCHEMAS: dict[str, TableSchema] = {"detections": DETECTIONS, "poses": POSES, "body": BODY,
                                    "segments": SEGMENTS, "kinematics": KINEMATICS,
                                    "trial": TRIAL}

Tick = Callable[[int], None]
"""``tick(frames)``: that many more frames were processed."""


@dataclass(frozen=True)
class TrialTask:
    """Everything a worker needs to run one trial (picklable).

    Attributes
    ----------
    config : the session's pipeline config (cameras, track, body, ``[classify]``).
    trial : the ``[[trial]]`` entry (name, folder, gap length, individual).
    calibration : ``calibration.parquet`` of the session.
    out : the trial's output folder (``OUT/<trial>``).
    force : recompute every stage and overwrite any existing file.
    recording : also write ``recording.rrd``.
    jobs : worker processes for detection within the trial.
    left_out : ``(camera, reason)`` of the config's cameras the calibration left out; such
        cameras (and any other camera missing from the calibration) are left out of the
        detections and the 3-D, with a warning, and their videos go into the recording.
    """

    config: PipelineConfig
    trial: TrialEntry
    calibration: Path
    out: Path
    force: bool = False
    recording: bool = True
    jobs: int = 1
    left_out: tuple[tuple[str, str], ...] = ()


@dataclass(frozen=True)
class TrialReport:
    """How one trial went.

    Attributes
    ----------
    trial : trial name.
    status : ``ok``, ``rejected`` (by the trial classification) or ``error``.
    reason : why it was rejected or failed (one line; ``""`` if ok).
    outcome : ``traversed`` or ``fell`` for an accepted trial with a gap, else ``""``.
    stages_run, stages_cached : stages computed in this run and stages found up to date.
    seconds : wall time of the trial.
    n_frames : trial frames reconstructed (0 if the poses were not reached).
    warnings : what the trial could not do fully.
    traceback : for an internal error, the traceback (it goes to the run log only).
    """

    trial: str
    status: str
    reason: str
    outcome: str
    stages_run: tuple[str, ...]
    stages_cached: tuple[str, ...]
    seconds: float
    n_frames: int
    warnings: tuple[str, ...]
    traceback: str = ""


def has_gap(trial: TrialEntry) -> bool:
    """The trial has a gap length (finite or a cliff), so kinematics are computed."""
    return trial.gap_length_m == trial.gap_length_m


def trial_outputs(trial: TrialEntry, *, recording: bool) -> list[str]:
    """The files the stages of ``trial`` write into its output folder."""
    stages = ["detect", "poses"] + ["kinematics"] * has_gap(trial) + ["recording"] * recording
    return [name for stage in stages for name in STAGE_OUTPUTS[stage]]


def find_videos(folder: Path, cameras: Sequence[str]) -> tuple[dict[str, Path], list[str]]:
    """The media of every camera in a trial folder: ``<camera>.<video suffix>``, a folder
    ``<camera>/`` of numbered frames, ``<camera>.mraw`` (with its ``.cihx``) or
    ``<camera>.cine``.

    Returns
    -------
    videos : camera -> video file, frame folder or recording.
    warnings : videos and recordings in the folder that belong to no configured camera
        (other sub-folders, such as ``truth/``, are not looked at).

    Raises
    ------
    InputError
        If the folder is missing, holds no camera media, or a camera has none or several.
    """
    if not folder.is_dir():
        raise InputError("no such trial folder", path=folder)
    try:
        entries = sorted(p for p in folder.iterdir() if not p.name.startswith("."))
    except OSError as err:
        raise InputError(f"cannot list the trial folder: {err.strerror}", path=folder) from err
    found: dict[str, list[Path]] = {}
    for path in entries:
        if path.is_dir():
            if path.name in cameras:
                found.setdefault(path.name, []).append(path)
        elif path.suffix.lower() in VIDEO_SUFFIXES | RECORDING_SUFFIXES:
            found.setdefault(path.stem, []).append(path)
    if not found:
        raise InputError(f"no videos in {folder}",
                         hint="put one video, frame folder or recording per camera there, "
                         "named after the camera")
    several = {c: found[c] for c in cameras if len(found.get(c, [])) > 1}
    if several:
        raise InputError("several videos of camera(s) " + "; ".join(
            f"{c}: {', '.join(p.name for p in paths)}" for c, paths in several.items()),
            path=folder, hint="keep one video, frame folder or recording per camera in the "
            "trial folder")
    missing = [c for c in cameras if c not in found]
    if missing:
        raise InputError(f"no video of camera(s) {', '.join(missing)} in {folder}",
                         hint="name each video after its camera, e.g. dorsal1.mp4, a frame "
                         "folder dorsal1/, dorsal1.mraw or dorsal1.cine")
    extra = sorted(set(found) - set(cameras))
    warnings = [f"{folder}: video(s) of no configured camera ignored: "
                + ", ".join(p.name for c in extra for p in found[c])] if extra else []
    return {c: found[c][0] for c in cameras}, warnings


def write_trial(result: TrialResult, folder: Path, *, force: bool) -> None:
    """Write a trial's detections, poses and body (and segments, kinematics, trial)
    atomically."""
    write_table(result.detections, folder / "detections.parquet", DETECTIONS, force=force)
    write_table(result.poses, folder / "poses.parquet", POSES, force=force)
    write_table(result.body, folder / "body.parquet", BODY, force=force)
    if result.segments is not None:
        write_table(result.segments, folder / "segments.parquet", SEGMENTS, force=force)
    if result.kinematics is not None:
        write_table(result.kinematics, folder / "kinematics.parquet", KINEMATICS, force=force)
    if result.trial is not None:
        write_table(result.trial, folder / "trial.parquet", TRIAL, force=force)


class _TrialRun:
    """The state of one trial's run: manifest, tables at hand, stages done, warnings."""

    def __init__(self, task: TrialTask, tick: Tick | None):
        self.task = task
        self.config = task.config  # with the trial's frame offsets once its inputs are known
        self.tick = tick
        self.manifest = Manifest.read(task.out)
        self.tables: dict[str, pd.DataFrame] = {}
        self.run: list[str] = []
        self.cached: list[str] = []
        self.warnings: list[str] = []
        self.frames_reported = 0
        self.import_when_detecting: str | None = None  # see _detect
        self.poses_so_far: PoseSolver | None = None  # see _detect
        self.individual = task.trial.individual  # or the one its tags show (see execute)

    def table(self, name: str) -> pd.DataFrame:
        """A table of this trial: computed in this run, else read from its file."""
        if name not in self.tables:
            self.tables[name] = read_table(self.task.out / f"{name}.parquet", _SCHEMAS[name])
        return self.tables[name]

    def write(self, name: str, df: pd.DataFrame) -> None:
        write_table(df, self.task.out / f"{name}.parquet", _SCHEMAS[name], force=True)
        self.tables[name] = df

    def stage(self, name: str, key: str, compute: Callable[[], list[str]]) -> None:
        """Run ``compute`` (writes the stage's outputs, returns warnings) unless cached."""
        if not self.task.force and self.manifest.up_to_date(name, key):
            self.cached.append(name)
            self.warnings += self.manifest.warnings(name)
            return
        self.manifest.record(name, PENDING, STAGE_OUTPUTS[name])
        warnings = compute()
        self.manifest.record(name, key, STAGE_OUTPUTS[name], warnings)
        self.run.append(name)
        self.warnings += warnings

    def progress(self, done: int, _total: int) -> None:
        if self.import_when_detecting:  # frames are done: the workers are under way
            threading.Thread(target=_import_early, args=(self.import_when_detecting,)).start()
            self.import_when_detecting = None
        if self.tick is not None and done > self.frames_reported:
            self.tick(done - self.frames_reported)
            self.frames_reported = done

    def execute(self) -> None:
        task, config, trial = self.task, self.config, self.task.trial
        if trial.problem:
            raise ConfigError(trial.problem)
        check_outputs(task.out, trial_outputs(trial, recording=task.recording),
                      force=task.force)
        videos, warnings = find_videos(trial.folder, config.cameras)
        cameras = read_calibration(task.calibration)
        calibrated = {c.name for c in cameras}
        why = dict(task.left_out)
        uncalibrated = {c: v for c, v in videos.items() if c not in calibrated}
        if len(uncalibrated) == len(videos):
            raise InputError(f"none of the cameras {', '.join(videos)} is in the calibration "
                             f"(calibrated: {', '.join(sorted(calibrated))})",
                             path=task.calibration,
                             hint="use the calibration made for these cameras")
        warnings += [f"camera {c} left out of the 3-D (not calibrated: "
                     f"{why.get(c, 'not in the calibration')}); its video is in the recording"
                     for c in uncalibrated]
        by_camera, input_warnings, config = check_inputs(
            [v for c, v in videos.items() if c in calibrated], cameras, config)
        self.config = config
        self.warnings += warnings + input_warnings
        task.out.mkdir(parents=True, exist_ok=True)
        # with [individuals], the trial's body: the one it names, else (after detection)
        # the one whose tags were detected
        inferred = bool(config.individuals) and not trial.individual
        if config.individuals and trial.individual:
            self.config = config.for_individual(trial.individual)

        detect_key = stage_key("detect", {c: media_digest(v) for c, v in by_camera.items()},
                               detection_options(config))
        key = stage_key("poses", POSE_RULES, detect_key, file_digest(task.calibration),
                        self.config.body, config.individuals, trial.individual,
                        {"origin_m": config.track.origin, "yaw": config.track.yaw},
                        config.frame_offsets, config.fps)
        fit_poses = not inferred and (task.force or not self.manifest.up_to_date("poses", key))
        self.stage("detect", detect_key, lambda: self._detect(by_camera, cameras, fit_poses))
        if inferred:
            self.individual = identify_individual(self.table("detections"),
                                                  config.individuals)
            self.config = config.for_individual(self.individual)
        self.stage("poses", key, lambda: self._poses(by_camera, cameras))
        if has_gap(trial):
            key = stage_key("kinematics", CLASSIFY_RULES, key, trial.gap_length_m,
                            config.classify,
                            self.config.body, config.track.width_m, config.track.gap_depth_m,
                            trial.name, self.individual, trial.condition)
            self.stage("kinematics", key, self._kinematics)
        else:
            self.warnings.append("no gap length: kinematics and outcome skipped")
        if task.recording:
            self.stage("recording", stage_key("recording", key, {
                c: media_digest(v) for c, v in uncalibrated.items()}),
                lambda: self._recording({**by_camera, **uncalibrated}, cameras))

    def _detect(self, by_camera: Mapping[str, Path], cameras: Sequence[Camera],
                fit_poses: bool) -> list[str]:
        if self.task.recording and self.task.jobs > 1:
            # detection workers (if the trial has several videos or segments) fill the
            # cores while this process waits: import the recording's libraries (rerun,
            # 0.4 s) then rather than after the poses; not before the workers are
            # started, which the import would delay
            self.import_when_detecting = "gaptrack.viz"
        # the poses of the frames every camera has done are fitted while detection goes on
        if fit_poses:
            self.poses_so_far = PoseSolver(by_camera, cameras, self.config)
        self.write("detections", detect_trial(by_camera, self.config, jobs=self.task.jobs,
                                              progress=self.progress,
                                              poses=self.poses_so_far))
        return []

    def _poses(self, by_camera: Mapping[str, Path], cameras: Sequence[Camera]) -> list[str]:
        solver, self.poses_so_far = self.poses_so_far, None
        if solver is not None:  # fed by this run's detection
            poses, body, warnings = solver.finish()
            segments = solver.segments
        else:
            poses, body, warnings, segments = estimate_poses(
                self.table("detections"), by_camera, cameras, self.config)
        self.write("poses", poses)
        self.write("body", body)
        self.write("segments", segments)
        return warnings

    def _kinematics(self) -> list[str]:
        trial = self.task.trial
        kin, table = trial_kinematics(self.table("body"), self.config,
                                      gap_length_m=trial.gap_length_m, trial_name=trial.name,
                                      individual=self.individual,
                                      segments=self.table("segments"))
        self.write("kinematics", kin)
        self.write("trial", table.assign(condition=trial.condition))
        warning = gap_length_warning(trial.gap_length_m, self.config.body.template.length_m)
        return [warning] if warning else []

    def _recording(self, videos: Mapping[str, Path], cameras: Sequence[Camera]) -> list[str]:
        from gaptrack.viz import write_recording

        trial = self.task.trial
        gap = has_gap(trial)
        result = TrialResult(self.table("detections"), self.table("poses"), self.table("body"),
                             kinematics=self.table("kinematics") if gap else None,
                             trial=self.table("trial") if gap else None,
                             segments=self.table("segments"))
        write_recording(self.task.out / "recording.rrd", cameras=cameras,
                        config=self.config, videos=videos, result=result,
                        trial_name=trial.name, gap_length_m=trial.gap_length_m if gap else None)
        return []

    def report(self, start: float, *, error: str = "", trace: str = "") -> TrialReport:
        status, reason, outcome, n_frames = "error", error, "", 0
        if not error:
            status = "ok"
            n_frames = len(self.table("body"))
            if has_gap(self.task.trial):
                row = self.table("trial").iloc[0]
                if row.status == "ok":
                    outcome = str(row.outcome)
                else:
                    status, reason = "rejected", str(row.reason)
        return TrialReport(self.task.trial.name, status, reason, outcome, tuple(self.run),
                           tuple(self.cached), time.perf_counter() - start, n_frames,
                           tuple(self.warnings), trace)


def _import_early(module: str) -> None:
    """Import ``module`` ahead of its use; an error is left to that use to raise."""
    with contextlib.suppress(Exception):
        importlib.import_module(module)


def run_trial(task: TrialTask, tick: Tick | None = None) -> TrialReport:
    """Run the stages of one trial that are not up to date (see the module docstring).

    Never raises for a problem of the trial: a :class:`GaptrackError` becomes status
    ``error`` with its one-line message, any other exception ``internal error: ...`` with
    the traceback in :attr:`TrialReport.traceback`.
    """
    start = time.perf_counter()
    run = _TrialRun(task, tick)
    try:
        run.execute()
        return run.report(start)
    except GaptrackError as err:
        return run.report(start, error=_one_line(str(err)))
    except Exception as err:
        return run.report(start, error=_one_line(f"internal error: {type(err).__name__}: {err}"),
                          trace=traceback.format_exc())


def _one_line(text: str) -> str:
    return " ".join(text.split())
