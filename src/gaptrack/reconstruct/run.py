"""Reconstructing one trial: detections in every camera -> tag poses -> body poses.

Frame synchronisation: frame ``f`` of camera ``c``'s video shows trial frame
``f - offset[c]`` (``session.frame_offsets`` of the config). A trial frame that a camera
did not record (before its first frame, after its last, or dropped) simply has no
detections from it; poses are computed from the cameras that did see the tag, and a
frame nobody saw stays a row of NaN (``n_cameras = 0``): nothing is interpolated.

Poses are computed in the calibration frame and expressed in the track frame of the
config (``[track]``). The body pose is fitted to the corners of all its tags at once
(tags placed in the body frame, origin at the CoM); the head is the body model's head
point.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from gaptrack.config import PipelineConfig
from gaptrack.errors import InputError
from gaptrack.geometry.camera import Camera
from gaptrack.geometry.rotations import matrix_to_euler
from gaptrack.io.media import probe, probe_all
from gaptrack.io.tables import BODY, POSES
from gaptrack.reconstruct.pose import TagPose, fit_poses
from gaptrack.tags.codebook import TAG_CORNERS
from gaptrack.tags.run import DetectOptions, camera_name, detect_files

Progress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class TrialResult:
    """Tables of one reconstructed trial, and what could not be computed."""

    detections: pd.DataFrame
    poses: pd.DataFrame
    body: pd.DataFrame
    warnings: list[str] = field(default_factory=list)
    kinematics: pd.DataFrame | None = None
    trial: pd.DataFrame | None = None


def check_inputs(videos: Sequence[Path], cameras: Sequence[Camera],
                 config: PipelineConfig) -> tuple[dict[str, Path], list[str]]:
    """Match videos to calibrated cameras; fail on what cannot work, warn on the rest."""
    by_camera = {camera_name(v): Path(v) for v in videos}
    if len(by_camera) != len(videos):
        raise InputError("two videos have the same camera name (file stem)",
                         hint="name each video after its camera, e.g. dorsal1.mp4")
    calibrated = {c.name: c for c in cameras}
    unknown = sorted(set(by_camera) - set(calibrated))
    if unknown:
        raise InputError(f"no calibration for camera(s) {', '.join(unknown)} "
                         f"(calibrated: {', '.join(calibrated)})",
                         hint="name the videos after the calibrated cameras")
    warnings = []
    lengths = {}
    for (name, path), info in zip(by_camera.items(), probe_all(by_camera.values()),
                                  strict=True):
        if info.dropped:
            warnings.append(f"camera {name}: {info.dropped_summary()}")
        cam = calibrated[name]
        if (info.width, info.height) != (cam.width, cam.height):
            raise InputError(f"video is {info.width}x{info.height} but camera {name} was "
                             f"calibrated at {cam.width}x{cam.height}", path=path,
                             hint="use the calibration made for these cameras")
        if info.is_video and np.isfinite(info.fps) and abs(info.fps - config.fps) > 1e-3 * (
                config.fps):
            warnings.append(f"{path}: {info.fps:g} frames/s in the file, {config.fps:g} in "
                            "the config (the config's rate is used)")
        lengths[name] = info.n_frames - config.offset(name)
    if len(set(lengths.values())) > 1:
        warnings.append("videos cover different numbers of trial frames: " + ", ".join(
            f"{n} {k}" for n, k in lengths.items()) + "; missing frames stay NaN")
    if len(by_camera) < 2:
        warnings.append("one camera only: poses come from single-camera PnP (flagged)")
    return by_camera, warnings


def _pose_row(frame: int, fps: float, pose: TagPose | None, config: PipelineConfig,
              extra: dict) -> dict:
    row = {"frame": frame, "time_s": frame / fps, **extra}
    if pose is None:
        return row
    R = config.track.rotation_to_track(pose.R)
    p = config.track.to_track(pose.p)
    yaw, pitch, roll = matrix_to_euler(R)
    sd_p = pose.sd_position_m @ np.abs(config.track.R)  # yaw-only change of frame
    row.update({"x_m": p[0], "y_m": p[1], "z_m": p[2], "yaw_deg": np.degrees(yaw),
                "pitch_deg": np.degrees(pitch), "roll_deg": np.degrees(roll),
                "n_cameras": pose.n_cameras, "reproj_rms_px": pose.reproj_rms_px,
                "sd_x_mm": 1e3 * sd_p[0], "sd_y_mm": 1e3 * sd_p[1], "sd_z_mm": 1e3 * sd_p[2],
                "sd_yaw_deg": np.degrees(pose.sd_angles_rad[0]),
                "sd_pitch_deg": np.degrees(pose.sd_angles_rad[1]),
                "sd_roll_deg": np.degrees(pose.sd_angles_rad[2]),
                "single_camera": pose.single_camera, "_R": R, "_p": p})
    return row


def detection_options(config: PipelineConfig) -> DetectOptions:
    """Detector options of a config: code list (or the body's IDs) and smallest tag side."""
    ids = tuple(config.body.tag_ids) if config.codebook is None else None
    return DetectOptions(config.codebook or "master", ids, min_side_px=config.min_tag_side_px)


def detect_trial(by_camera: Mapping[str, Path], config: PipelineConfig, *,
                 jobs: int | None = None,
                 progress: Callable[[int, int], None] | None = None,
                 poses: PoseSolver | None = None) -> pd.DataFrame:
    """The ``detections`` table of a trial's videos (camera -> video, from check_inputs).

    With ``poses``, each video segment's detections are handed to it as they come in, so
    the poses of the frames every camera has done are fitted while detection goes on.
    """
    on_part = None if poses is None else poses.add_segment
    return detect_files(list(by_camera.values()), detection_options(config), jobs=jobs,
                        progress=progress, on_part=on_part)


def estimate_poses(detections: pd.DataFrame, by_camera: Mapping[str, Path],
                   cameras: Sequence[Camera], config: PipelineConfig
                   ) -> tuple[pd.DataFrame, pd.DataFrame, list[str]]:
    """Tag and body poses in every trial frame from a trial's detections.

    Returns
    -------
    poses, body : the ``poses`` and ``body`` tables (track frame).
    warnings : what could not be computed (duplicate IDs, degenerate frames, unseen body).
    """
    solver = PoseSolver(by_camera, cameras, config)
    solver.add(detections)
    return solver.finish()


class PoseSolver:
    """Tag and body poses of a trial's frames, fitted as the detections come in.

    :meth:`add_segment` takes one camera's detections of a range of its frames; the trial
    frames that every camera has then done are fitted at once (each frame's poses depend
    on that frame's detections only). :meth:`finish` fits the rest and returns the same
    tables and warnings as :func:`estimate_poses` of all the detections.
    """

    def __init__(self, by_camera: Mapping[str, Path], cameras: Sequence[Camera],
                 config: PipelineConfig):
        self.config = config
        self.calibrated = {c.name: c for c in cameras if c.name in by_camera}
        lengths = {c: probe(v).n_frames for c, v in by_camera.items()}
        self.n_frames = max([n - config.offset(c) for c, n in lengths.items()] + [0])
        # trial frames each camera has done; those outside its video count as done
        self.done_by = {c: np.ones(self.n_frames, dtype=bool) for c in by_camera}
        for c, n in lengths.items():
            first = -config.offset(c)
            self.done_by[c][max(first, 0):max(first + n, 0)] = False
        self.seen: dict[int, dict[int, dict[str, np.ndarray | None]]] = {}
        self.duplicates = 0
        self.solved: dict[int, tuple[list[dict], dict, list[str]]] = {}
        self.error: Exception | None = None  # of a fit during add_segment, raised by finish
        self.unknown_cameras: set[str] = set()

    def add(self, detections: pd.DataFrame) -> None:
        """Take detections in (any frames; none may come twice). Those of a camera without
        a video and calibration here are left out, with one warning from :meth:`finish`."""
        known = detections.camera.isin(list(self.calibrated))
        self.unknown_cameras.update(detections.camera[~known].unique().tolist())
        det = detections[known & detections.tag_id.isin(self.config.body.tag_ids)]
        corners = det[[f"{a}{i}" for i in range(4) for a in "uv"]].to_numpy().reshape(-1, 4, 2)
        trial_frame = det.frame.to_numpy() - np.array([self.config.offset(c)
                                                       for c in det.camera])
        for f, cam, tag, c in zip(trial_frame, det.camera, det.tag_id, corners, strict=True):
            self.solved.pop(int(f), None)  # fitted without these detections: fit again
            slot = self.seen.setdefault(int(f), {}).setdefault(int(tag), {})
            if cam in slot:
                self.duplicates += 1
                slot[cam] = None  # the same ID twice in one frame: ambiguous, use neither
            else:
                slot[cam] = c

    def add_segment(self, camera: str, frames: tuple[int, int | None],
                    detections: pd.DataFrame) -> None:
        """Take one camera's detections of its frames ``[start, stop)`` (stop None: to its
        end); fit the frames that every camera has now done. An error of a fit is kept for
        :meth:`finish` to raise, so that the detection under way goes on."""
        self.add(detections)
        offset = self.config.offset(camera)
        start, stop = frames
        stop = self.n_frames + offset if stop is None else stop
        lo, hi = max(start - offset, 0), max(stop - offset, 0)
        self.done_by[camera][lo:hi] = True
        # only frames of this range can have become ready (the others wait for finish)
        ready = np.logical_and.reduce([done[lo:hi] for done in self.done_by.values()])
        todo = [f for f in (lo + np.flatnonzero(ready)).tolist() if f not in self.solved]
        if todo and self.error is None:
            try:
                self.solved.update(self._solve(todo))
            except Exception as err:  # re-raised by finish
                self.error = err

    def finish(self) -> tuple[pd.DataFrame, pd.DataFrame, list[str]]:
        """Fit the frames not fitted yet; the ``poses`` and ``body`` tables and warnings."""
        if self.error is not None:
            raise self.error
        warnings = ([f"{self.duplicates} duplicate tag IDs within single frames were ignored"]
                    if self.duplicates else [])
        if self.unknown_cameras:
            warnings.append("detections of camera(s) " + ", ".join(sorted(self.unknown_cameras))
                            + " ignored: no video or calibration of them in this trial")
        self.solved.update(self._solve([f for f in range(self.n_frames)
                                        if f not in self.solved]))
        tag_rows, body_rows = [], []
        for f in range(self.n_frames):
            rows, body_row, frame_warnings = self.solved[f]
            tag_rows += rows
            body_rows.append(body_row)
            warnings += frame_warnings
        body = self.config.body
        if not any(r.get("_p") is not None for r in body_rows):
            warnings.append(f"the body's tag(s) {body.tag_ids} were never seen")
        return _poses_frame(tag_rows), _body_frame(body_rows, body), warnings

    def _solve(self, frames: list[int]) -> dict[int, tuple[list[dict], dict, list[str]]]:
        """Tag rows, the body row and the warnings of each trial frame of ``frames``; the
        poses of all these frames are fitted together (:func:`fit_poses`)."""
        if not frames:
            return {}
        config, body = self.config, self.config.body
        names = list(self.calibrated)
        cameras = [self.calibrated[c] for c in names]
        n = len(frames)
        warnings: list[list[str]] = [[] for _ in frames]
        tag_rows: list[list[dict]] = [[] for _ in frames]
        uv = np.full((len(names), n, 4 * len(body.tags), 2), np.nan)
        for i, f in enumerate(frames):
            for t, tag in enumerate(body.tags):
                for cam, corners in self.seen.get(f, {}).get(tag.tag_id, {}).items():
                    if corners is not None:  # None: the ID twice in the frame
                        uv[names.index(cam), i, 4 * t:4 * t + 4] = corners
        seen_tags = np.isfinite(uv[..., 0]).reshape(len(names), n, -1, 4).any(axis=(0, 3))
        start_R, start_p = np.full((n, 3, 3), np.nan), np.full((n, 3), np.nan)
        n_posed = np.zeros(n, dtype=int)
        for t, tag in enumerate(body.tags):
            fits = fit_poses(cameras, tag.size_m * TAG_CORNERS, uv[:, :, 4 * t:4 * t + 4])
            for i, f in enumerate(frames):
                pose = fits.pose(i)
                if seen_tags[i, t] and pose is None:
                    warnings[i].append(f"frame {f}, tag {tag.tag_id}: {fits.problems[i]}")
                tag_rows[i].append(_pose_row(f, config.fps, pose, config, {
                    "tag_id": tag.tag_id, "n_cameras": 0 if pose is None else pose.n_cameras}))
            # one tag seen: the body pose is that tag's pose moved by its placement, which
            # is already the body's optimum when only that tag's corners were seen
            posed = np.isfinite(fits.p).all(axis=1)
            R = fits.R[posed] @ tag.R.T
            start_R[posed], start_p[posed] = R, fits.p[posed] - R @ tag.centre
            n_posed += posed
        several = n_posed != 1
        start_R[several], start_p[several] = np.nan, np.nan
        model = np.vstack([tag.corners() for tag in body.tags])
        bodies = fit_poses(cameras, model, uv, initial=(start_R, start_p))
        solved = {}
        for i, f in enumerate(frames):
            bpose = bodies.pose(i)
            if seen_tags[i].any() and bpose is None:
                warnings[i].append(f"frame {f}, body: {bodies.problems[i]}")
            body_row = _pose_row(f, config.fps, bpose, config, {
                "n_tags": int(seen_tags[i].sum()),
                "n_cameras": 0 if bpose is None else bpose.n_cameras})
            solved[f] = tag_rows[i], body_row, warnings[i]
        return solved


def trial_kinematics(body_table: pd.DataFrame, config: PipelineConfig, *,
                     gap_length_m: float, trial_name: str = "trial",
                     individual: str = "") -> tuple[pd.DataFrame, pd.DataFrame]:
    """The ``kinematics`` and one-row ``trial`` tables of a body table (gaptrack.kinematics)."""
    from gaptrack.kinematics import ClassifyOptions, classify_trial, kinematics

    kin = kinematics(body_table, config.fps)
    trial = classify_trial(body_table, trial=trial_name, fps=config.fps, model=config.body,
                           gap_length_m=gap_length_m, gap_depth_m=config.track.gap_depth_m,
                           track_width_m=config.track.width_m,
                           options=ClassifyOptions.from_table(dict(config.classify)),
                           individual=individual)
    return kin, trial


def reconstruct_trial(videos: Sequence[str | Path], cameras: Sequence[Camera],
                      config: PipelineConfig, *, jobs: int | None = None,
                      progress: Callable[[int, int], None] | None = None,
                      gap_length_m: float | None = None, trial_name: str = "trial",
                      individual: str = "") -> TrialResult:
    """Detect, then estimate every tag's and the body's pose in every trial frame.

    With ``gap_length_m`` (``inf`` for a cliff) the kinematics and the trial's
    classification are computed too (:mod:`gaptrack.kinematics`).
    """
    by_camera, warnings = check_inputs([Path(v) for v in videos], cameras, config)
    detections = detect_trial(by_camera, config, jobs=jobs, progress=progress)
    poses, body, pose_warnings = estimate_poses(detections, by_camera, cameras, config)
    kin = trial = None
    if gap_length_m is not None:
        kin, trial = trial_kinematics(body, config, gap_length_m=gap_length_m,
                                      trial_name=trial_name, individual=individual)
    return TrialResult(detections, poses, body, warnings + pose_warnings, kin, trial)


def _poses_frame(rows: list[dict]) -> pd.DataFrame:
    df = pd.DataFrame(rows).drop(columns=["_R", "_p"], errors="ignore")
    df = df.reindex(columns=POSES.names)
    df["single_camera"] = df["single_camera"].map(lambda v: v is True)
    return df.astype({"frame": "int64", "tag_id": "int64", "n_cameras": "int64"})


def _body_frame(rows: list[dict], body) -> pd.DataFrame:
    out = []
    for r in rows:
        row = {k: r.get(k, np.nan) for k in ("frame", "time_s", "yaw_deg", "pitch_deg",
                                             "roll_deg", "n_tags", "n_cameras",
                                             "reproj_rms_px", "sd_x_mm", "sd_y_mm", "sd_z_mm",
                                             "sd_yaw_deg", "sd_pitch_deg", "sd_roll_deg")}
        row["single_camera"] = bool(r.get("single_camera", False))
        com = r.get("_p")
        if com is None:
            com, head = np.full(3, np.nan), np.full(3, np.nan)
        else:
            head = com + r["_R"] @ body.head
        row.update({"com_x_m": com[0], "com_y_m": com[1], "com_z_m": com[2],
                    "head_x_m": head[0], "head_y_m": head[1], "head_z_m": head[2]})
        out.append(row)
    df = pd.DataFrame(out)[BODY.names]
    return df.astype({"frame": "int64", "n_tags": "int64", "n_cameras": "int64"})
