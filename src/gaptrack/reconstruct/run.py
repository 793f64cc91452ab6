"""Reconstructing one trial: detections in every camera -> tag poses -> body poses.

Frame synchronisation: frame ``f`` of camera ``c``'s video shows trial frame
``f - offset[c]`` (``session.frame_offsets`` of the config). Where the config gives no
offsets and every camera's recording reports its trigger frame (MRAW, CINE), the offsets
come from the triggers (:func:`align_to_triggers`). A trial frame that a camera
did not record (before its first frame, after its last, or dropped) simply has no
detections from it; poses are computed from the cameras that did see the tag, and a
frame nobody saw stays a row of NaN (``n_cameras = 0``): nothing is interpolated.

Poses are computed in the calibration frame and expressed in the track frame of the
config (``[track]``). The body pose is fitted to the corners of all its tags at once
(tags placed in the body frame, origin at the CoM), leaving out a tag that disagrees with
the others (:func:`gaptrack.reconstruct.pose.fit_poses_robust`); the head is the body
model's head point. The tags of the body's hinged segments (a tail) never enter the body
fit: once the body poses are final, each segment's angles are fitted to its tags' corners
with the body pose held (:mod:`gaptrack.reconstruct.segments`, the ``segments`` table);
the ``poses`` table holds the body's own tags only.

A single-camera pose whose mirror image fits its corners about as well is decided by the
neighbouring frames once all frames are fitted (:func:`resolve_mirrors`): the image whose
rotation is clearly nearer the poses of the nearest unambiguous frames is kept, and where
they cannot tell, the frame gets no pose rather than a guess.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pandas as pd
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from gaptrack.body.model import RigidBody
from gaptrack.config import PipelineConfig, TrackPlacement
from gaptrack.errors import ConfigError, InputError
from gaptrack.geometry.camera import Camera
from gaptrack.geometry.rotations import matrix_to_euler
from gaptrack.io.media import MediaInfo, probe, probe_all
from gaptrack.io.tables import BODY, POSES
from gaptrack.reconstruct.pose import PoseBatch, TagPose, fit_poses, fit_poses_robust
from gaptrack.reconstruct.segments import (
    empty_segments_table,
    fit_segment,
    segment_warnings,
    segments_table,
)
from gaptrack.tags.codebook import TAG_CORNERS
from gaptrack.tags.run import DetectOptions, camera_name, detect_files

Progress = Callable[[str, int, int], None]
RULES = "poses-3"
"""Version of the pose fitting's rules (robust multi-tag fit, mirror images, hinged
segments), part of the session cache key of the poses, body and segments tables."""

MIRROR_WINDOW_S = 0.05
"""Unambiguous frames at most this far (25 frames at 500 frames/s) from a single-camera
frame with two mirror-image poses may decide between them (:func:`resolve_mirrors`). To
mislead the decision the body must turn by two thirds of the angle between the images in
that time, past a reference on one side or unevenly between references on both."""
_MIRROR_RATIO = 0.5
"""One image is clearly nearer the reference rotation when its angle to it is at most
this fraction of the other's."""


@dataclass(frozen=True)
class TrialResult:
    """Tables of one reconstructed trial, what could not be computed, the frame
    offsets used (the config's, or those of the cameras' trigger frames) and the
    individual whose body was fitted (``""``: the config has no ``[individuals]``)."""

    detections: pd.DataFrame
    poses: pd.DataFrame
    body: pd.DataFrame
    warnings: list[str] = field(default_factory=list)
    kinematics: pd.DataFrame | None = None
    trial: pd.DataFrame | None = None
    frame_offsets: dict[str, int] = field(default_factory=dict)
    individual: str = ""
    segments: pd.DataFrame | None = None
    """The ``segments`` table (hinged segments' angles; empty for a body without any)."""


def align_to_triggers(config: PipelineConfig, infos: Mapping[str, MediaInfo]
                      ) -> tuple[PipelineConfig, list[str]]:
    """The config with frame offsets that align the cameras' trigger frames.

    When every camera (``infos``: camera -> its media) reports a trigger frame ``t[c]``
    and the config sets no ``session.frame_offsets``, camera ``c`` gets the offset
    ``t[c] - max(t)``: the trigger falls on the same trial frame in every camera, and
    trial frame 0 is the first frame of the camera that recorded most before it (no
    frame is cut off). An explicit ``session.frame_offsets`` is kept, with a warning
    where it disagrees with the triggers; cameras of which only some report a trigger
    are left unaligned, with a warning.

    Returns
    -------
    config : the config to use for the trial.
    warnings : what could not be aligned.
    """
    triggers = {c: info.trigger_frame for c, info in infos.items()
                if info.trigger_frame is not None}
    if not triggers or len(infos) < 2:
        return config, []
    if len(triggers) < len(infos):
        missing = sorted(set(infos) - set(triggers))
        return config, [f"camera(s) {', '.join(missing)} record no trigger frame: the cameras "
                        "are not aligned by their triggers (set session.frame_offsets)"]
    last = max(triggers.values())
    derived = {c: t - last for c, t in triggers.items()}
    if not config.frame_offsets:
        return replace(config, frame_offsets=derived), []
    ref = next(iter(derived))  # offsets that differ by a constant align alike
    if any(config.offset(c) - config.offset(ref) != d - derived[ref]
           for c, d in derived.items()):
        return config, ["session.frame_offsets overrides the cameras' trigger frames, which "
                        "would give offsets " + ", ".join(f"{c} {d}" for c, d in derived.items())]
    return config, []


def check_inputs(videos: Sequence[Path], cameras: Sequence[Camera], config: PipelineConfig
                 ) -> tuple[dict[str, Path], list[str], PipelineConfig]:
    """Match videos to calibrated cameras; fail on what cannot work, warn on the rest.

    Returns the videos by camera, the warnings and the config to use: with frame
    offsets from the cameras' trigger frames where it sets none (:func:`align_to_triggers`).
    """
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
    infos = dict(zip(by_camera, probe_all(by_camera.values()), strict=True))
    config, warnings = align_to_triggers(config, infos)
    lengths = {}
    for (name, path), info in zip(by_camera.items(), infos.values(), strict=True):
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
    return by_camera, warnings, config


def _pose_row(frame: int, fps: float, pose: TagPose | None, config: PipelineConfig,
              extra: dict) -> dict:
    """A ``poses`` or ``body`` row (track frame) of a pose, with ``extra`` columns; the
    pose's mirror image, if it has one, as a whole row under ``"_mirror"``."""
    row = {"frame": frame, "time_s": frame / fps, **extra}
    if pose is None:
        return row
    if pose.mirror is not None:
        row["_mirror"] = _pose_row(frame, fps, pose.mirror, config, extra)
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
    """Detector options of a config: code list (or the IDs of its bodies, every
    individual's) and smallest tag side."""
    ids = tuple(config.tag_ids) if config.codebook is None else None
    return DetectOptions(config.codebook or "master", ids, min_side_px=config.min_tag_side_px)


def identify_individual(detections: pd.DataFrame, individuals: Mapping[str, RigidBody]
                        ) -> str:
    """The individual whose tags a trial's detections show.

    Parameters
    ----------
    detections : the trial's ``detections`` table.
    individuals : individual name -> body (tag IDs distinct between individuals).

    Returns
    -------
    The name of the one individual of which any tag was detected.

    Raises
    ------
    InputError
        If no individual's tag was detected, or tags of several were: the trial needs its
        individual named (the message counts the detections of each).
    """
    counts = detections.tag_id.value_counts()
    seen = {name: int(counts.reindex(body.all_tag_ids, fill_value=0).sum())
            for name, body in individuals.items()}
    seen = {name: n for name, n in seen.items() if n}
    if len(seen) == 1:
        return next(iter(seen))
    hint = "name the trial's individual ([[trial]] individual or the trials table)"
    if not seen:
        raise InputError("the trial's individual is unknown: no tag of any individual was "
                         "detected (" + "; ".join(f"{name}: tags {body.all_tag_ids}" for name, body
                                                  in individuals.items()) + ")", hint=hint)
    raise InputError("the trial's individual is ambiguous: tags of several individuals were "
                     "detected (" + "; ".join(
                         f"{name}: {n} detections of tags {individuals[name].all_tag_ids}"
                         for name, n in seen.items()) + ")", hint=hint)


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
                   ) -> tuple[pd.DataFrame, pd.DataFrame, list[str], pd.DataFrame]:
    """Tag and body poses in every trial frame from a trial's detections.

    Returns
    -------
    poses, body : the ``poses`` and ``body`` tables (track frame).
    warnings : what could not be computed (duplicate IDs, degenerate frames, unseen body).
    segments : the ``segments`` table (empty for a body without hinged segments).
    """
    solver = PoseSolver(by_camera, cameras, config)
    solver.add(detections)
    poses, body, warnings = solver.finish()
    return poses, body, warnings, solver.segments


class PoseSolver:
    """Tag and body poses of a trial's frames, fitted as the detections come in.

    :meth:`add_segment` takes one camera's detections of a range of its frames; the trial
    frames that every camera has then done are fitted at once (each frame's poses depend
    on that frame's detections only). :meth:`finish` fits the rest and returns the same
    tables and warnings as :func:`estimate_poses` of all the detections; it also sets
    :attr:`segments`, the ``segments`` table.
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
        self.segments: pd.DataFrame = empty_segments_table()  # set by finish

    def add(self, detections: pd.DataFrame) -> None:
        """Take detections in (any frames; none may come twice). Those of a camera without
        a video and calibration here are left out, with one warning from :meth:`finish`."""
        known = detections.camera.isin(list(self.calibrated))
        self.unknown_cameras.update(detections.camera[~known].unique().tolist())
        det = detections[known & detections.tag_id.isin(self.config.body.all_tag_ids)]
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
        body = self.config.body
        frames = [self.solved[f] for f in range(self.n_frames)]
        for _, _, frame_warnings in frames:
            warnings += frame_warnings
        window = max(1, round(MIRROR_WINDOW_S * self.config.fps))
        series = {f"tag {tag.tag_id}": [rows[t] for rows, _, _ in frames]
                  for t, tag in enumerate(body.tags)}
        series["body"] = [body_row for _, body_row, _ in frames]
        for name, rows in series.items():
            series[name], resolved, dropped = resolve_mirrors(rows, window)
            if dropped.size:
                warnings.append(
                    f"{name}: {dropped.size} single-camera frame(s) left without a pose: two "
                    f"mirror-image poses fit equally well and no unambiguous frame within "
                    f"{window} frames tells them apart (frames {_frame_list(dropped)}; "
                    f"{resolved.size} other such frame(s) decided by their neighbours)")
        body_rows = series.pop("body")
        warnings += _outlier_warnings(body_rows)
        if not any(r.get("_p") is not None for r in body_rows):
            warnings.append(f"the body's tag(s) {body.tag_ids} were never seen")
        warnings += self._fit_segments(body_rows)
        tag_rows = [rows[f] for f in range(self.n_frames) for rows in series.values()]
        return _poses_frame(tag_rows), _body_frame(body_rows, body), warnings

    def _fit_segments(self, body_rows: list[dict]) -> list[str]:
        """Fit the body's segments in every frame, from the final body poses (mirror images
        decided), into :attr:`segments`; the warnings of the fits. A free hinge's first
        values come from its tags' own poses (both mirror images where one camera cannot
        tell them apart: the segment fit takes the one that fits best)."""
        config, body = self.config, self.config.body
        names = list(self.calibrated)
        cameras = [self.calibrated[c] for c in names]
        track = config.track
        R_body, p_body = _calibration_poses(body_rows, track)
        fits = []
        for segment in body.segments:
            uv = np.full((len(names), self.n_frames, 4 * len(segment.tags), 2), np.nan)
            for f in range(self.n_frames):
                for t, tag in enumerate(segment.tags):
                    for cam, corners in self.seen.get(f, {}).get(tag.tag_id, {}).items():
                        if corners is not None:  # None: the ID twice in the frame
                            uv[names.index(cam), f, 4 * t:4 * t + 4] = corners
            tag_R = None
            if segment.rotation == "free":
                tag_R = np.stack([_rotations_and_mirrors(fit_poses(
                    cameras, tag.size_m * TAG_CORNERS, uv[:, :, 4 * t:4 * t + 4]))
                    for t, tag in enumerate(segment.tags)], axis=1)
            fits.append(fit_segment(cameras, segment, R_body, p_body, uv, tag_R=tag_R))
        self.segments = segments_table(body, fits, np.arange(self.n_frames), config.fps)
        return segment_warnings(body, fits)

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
        n_clear = np.zeros(n, dtype=int)  # tags posed without a mirror image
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
            n_clear += posed & ~fits.ambiguous
        # several tags posed (a joint fit), or one with a mirror image (the body fit's own
        # PnP then finds the body's mirror image, with the body's uncertainty)
        fresh = (n_posed != 1) | (n_clear == 0)
        start_R[fresh], start_p[fresh] = np.nan, np.nan
        model = np.vstack([tag.corners() for tag in body.tags])
        fit = fit_poses_robust(cameras, model, uv, initial=(start_R, start_p),
                               groups=[range(4 * t, 4 * t + 4) for t in range(len(body.tags))])
        bodies = fit.poses
        solved = {}
        for i, f in enumerate(frames):
            bpose = bodies.pose(i)
            if seen_tags[i].any() and bpose is None:
                warnings[i].append(f"frame {f}, body: {bodies.problems[i]}")
            body_row = _pose_row(f, config.fps, bpose, config, {
                "n_tags": int(seen_tags[i].sum()), "n_tags_dropped": int(fit.dropped[i].sum()),
                "n_cameras": 0 if bpose is None else bpose.n_cameras})
            body_row["_dropped"] = [tag.tag_id for tag, d in zip(body.tags, fit.dropped[i],
                                                                 strict=True) if d]
            if fit.unresolved[i]:
                body_row["_unresolved"] = True
            solved[f] = tag_rows[i], body_row, warnings[i]
        return solved


def resolve_mirrors(rows: list[dict], window: int) -> tuple[list[dict], NDArray[np.intp],
                                                            NDArray[np.intp]]:
    """Decide between the two mirror-image poses of ambiguous single-camera frames.

    Parameters
    ----------
    rows : list of dict
        One object's pose rows (:func:`_pose_row`), one per trial frame in order; an
        ambiguous frame's row holds its mirror image's row under ``"_mirror"``.
    window : int
        How many frames away a reference may be.

    Returns
    -------
    rows : the rows, each ambiguous one replaced by the row of the image chosen, or by a
        row without a pose (``n_cameras`` 0); none holds ``"_mirror"`` any more.
    resolved, dropped : the ambiguous frames decided, and those left without a pose.

    The references are the frames with an unambiguous pose (from two or more cameras, or
    from one camera that tells the images apart). The reference rotation of a frame is
    interpolated (slerp) between the nearest references before and after it within
    ``window`` frames, or is the one such reference on one side. An image is chosen when
    its rotation angle to the reference is at most ``_MIRROR_RATIO`` of the other's (so
    the image chosen is never the one on the far side of the reference). A frame with no
    reference within reach, or whose reference cannot tell (a square nearly exactly
    face-on, or a fit far from both), gets no pose: a wrong pitch sign would look like a
    plausible measurement. The chosen image keeps its own standard deviations: with the
    side known they match the scatter of its errors. References are never resolved
    frames, so the outcome does not depend on the order frames are visited.
    """
    ambiguous = np.array([i for i, r in enumerate(rows) if "_mirror" in r], dtype=np.intp)
    reference = np.array([i for i, r in enumerate(rows)
                          if r.get("_R") is not None and "_mirror" not in r], dtype=np.intp)
    choice = np.zeros(ambiguous.size, dtype=int)  # 0: no pose, 1: the pose, 2: its image
    if ambiguous.size and reference.size:
        k = np.searchsorted(reference, ambiguous)
        before = reference[np.maximum(k - 1, 0)]
        after = reference[np.minimum(k, reference.size - 1)]
        has_before = (k > 0) & (ambiguous - before <= window)
        has_after = (k < reference.size) & (after - ambiguous <= window)
        near = np.flatnonzero(has_before | has_after)
        # the reference rotation: slerp between the references on both sides, else the one
        first = np.where(has_before, before, after)
        second = np.where(has_before & has_after, after, first)[near]
        first = first[near]
        fraction = (ambiguous[near] - first) / np.maximum(second - first, 1)
        R1, R2 = _rotations(rows, first), _rotations(rows, second)
        turn = Rotation.from_matrix(np.swapaxes(R1, 1, 2) @ R2).as_rotvec()
        R_ref = R1 @ Rotation.from_rotvec(fraction[:, None] * turn).as_matrix()
        to_pose = _angle(R_ref, _rotations(rows, ambiguous[near]))
        to_image = _angle(R_ref, _rotations([r.get("_mirror", r) for r in rows],
                                            ambiguous[near]))
        choice[near] = np.select([to_pose <= _MIRROR_RATIO * to_image,
                                  to_image <= _MIRROR_RATIO * to_pose], [1, 2], 0)
    out = list(rows)
    for i, chosen in zip(ambiguous, choice, strict=True):
        row = rows[i]
        if chosen == 0:
            out[i] = {k: v for k, v in row.items() if k in _NO_POSE_KEYS} | {"n_cameras": 0}
        elif chosen == 2:
            out[i] = row["_mirror"] | {k: v for k, v in row.items() if k in _BOOKKEEPING}
        else:
            out[i] = {k: v for k, v in row.items() if k != "_mirror"}
    return out, ambiguous[choice > 0], ambiguous[choice == 0]
_NO_POSE_KEYS = frozenset({"frame", "time_s", "tag_id", "n_tags", "n_tags_dropped",
                           "_dropped", "_unresolved"})
"""Row entries that do not come from the pose (kept when a frame loses its pose)."""
_BOOKKEEPING = frozenset({"_dropped", "_unresolved"})
"""Row entries of the frame's fit, not of one pose (kept when the mirror image is taken)."""


def _rotations_and_mirrors(batch: PoseBatch) -> NDArray:
    """Rotations (N, 2, 3, 3) of a :class:`PoseBatch`: each frame's pose, then its mirror
    image (NaN where none)."""
    mirror = np.full_like(batch.R, np.nan) if batch.mirror is None else batch.mirror.R
    return np.stack([batch.R, mirror], axis=1)


def _calibration_poses(rows: list[dict], track: TrackPlacement) -> tuple[NDArray, NDArray]:
    """Rotations (F, 3, 3) and origins (F, 3) of pose rows (track frame) in the
    calibration frame; NaN where a row has no pose."""
    R = np.full((len(rows), 3, 3), np.nan)
    p = np.full((len(rows), 3), np.nan)
    posed = [i for i, r in enumerate(rows) if r.get("_R") is not None]
    if posed:
        R[posed] = track.R @ np.array([rows[i]["_R"] for i in posed])
        p[posed] = np.array([rows[i]["_p"] for i in posed]) @ track.R.T + track.origin
    return R, p


def _rotations(rows: list[dict], frames: NDArray[np.intp]) -> NDArray:
    """The rotations (K, 3, 3) of the rows ``frames``."""
    return np.array([rows[i]["_R"] for i in frames]).reshape(-1, 3, 3)


def _angle(A: NDArray, B: NDArray) -> NDArray:
    """Rotation angles (N,) between rotations A and B (N, 3, 3)."""
    return np.linalg.norm(Rotation.from_matrix(np.swapaxes(A, 1, 2) @ B).as_rotvec(), axis=1)


def _frame_list(frames: NDArray[np.intp], most: int = 10) -> str:
    """Frames as ranges, ``"3-9, 40"``, at most ``most`` ranges then ``", ..."``."""
    breaks = np.flatnonzero(np.diff(frames) != 1) + 1
    runs = [(int(r[0]), int(r[-1])) for r in np.split(frames, breaks)]
    text = ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in runs[:most])
    return text + (", ..." if len(runs) > most else "")


def _outlier_warnings(body_rows: list[dict]) -> list[str]:
    """One line on the frames with a tag left out of the body fit, one on the frames whose
    tags disagree with no tag to blame."""
    dropped = [r["_dropped"] for r in body_rows if r.get("_dropped")]
    out = []
    if dropped:
        ids = sorted({i for d in dropped for i in d})
        counts = ", ".join(f"tag {i}: {sum(i in d for d in dropped)}" for i in ids)
        out.append(f"body: {len(dropped)} frame(s) with a tag whose corners disagree with the "
                   f"other tags, left out of the body fit ({counts})")
    unresolved = [r for r in body_rows if r.get("_unresolved")]
    if unresolved:
        worst = max(r.get("reproj_rms_px", np.nan) for r in unresolved)
        frames = np.array([r["frame"] for r in unresolved], dtype=np.intp)
        out.append(f"body: {len(unresolved)} frame(s) whose tags disagree with no single tag "
                   f"to blame, kept with their reprojection error (up to {worst:.1f} px; "
                   f"frames {_frame_list(frames)})")
    return out


def trial_kinematics(body_table: pd.DataFrame, config: PipelineConfig, *,
                     gap_length_m: float, trial_name: str = "trial",
                     individual: str = "", segments: pd.DataFrame | None = None
                     ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The ``kinematics`` and one-row ``trial`` tables of a body table (gaptrack.kinematics);
    with the trial's ``segments`` table, the trial's tail kinematics too."""
    from gaptrack.kinematics import ClassifyOptions, classify_trial, kinematics
    from gaptrack.kinematics.classify import leave_out_high_rms

    options = ClassifyOptions.from_table(dict(config.classify))
    kin = kinematics(leave_out_high_rms(body_table, options.max_reproj_rms_px)[0], config.fps)
    trial = classify_trial(body_table, trial=trial_name, fps=config.fps, model=config.body,
                           gap_length_m=gap_length_m, gap_depth_m=config.track.gap_depth_m,
                           track_width_m=config.track.width_m, options=options,
                           individual=individual, segments=segments)
    return kin, trial


def reconstruct_trial(videos: Sequence[str | Path], cameras: Sequence[Camera],
                      config: PipelineConfig, *, jobs: int | None = None,
                      progress: Callable[[int, int], None] | None = None,
                      gap_length_m: float | None = None, trial_name: str = "trial",
                      individual: str = "") -> TrialResult:
    """Detect, then estimate every tag's and the body's pose in every trial frame.

    With ``gap_length_m`` (``inf`` for a cliff) the kinematics and the trial's
    classification are computed too (:mod:`gaptrack.kinematics`). With ``[individuals]``
    in the config, the body is ``individual``'s, or (none named) that of the individual
    whose tags were detected (:func:`identify_individual`).
    """
    if gap_length_m is not None and np.isfinite(gap_length_m) and not (
            config.track.gap_depth_m > 0):  # before the long work, not after it
        raise ConfigError("track.gap_depth_m is missing: a gap length needs the gap's depth "
                          "for the floor-contact test", path=config.path, key="track.gap_depth_m")
    by_camera, warnings, config = check_inputs([Path(v) for v in videos], cameras, config)
    detections = detect_trial(by_camera, config, jobs=jobs, progress=progress)
    if config.individuals:
        individual = individual or identify_individual(detections, config.individuals)
        config = config.for_individual(individual)
    poses, body, pose_warnings, segments = estimate_poses(detections, by_camera, cameras,
                                                          config)
    kin = trial = None
    if gap_length_m is not None:
        kin, trial = trial_kinematics(body, config, gap_length_m=gap_length_m,
                                      trial_name=trial_name, individual=individual,
                                      segments=segments)
    return TrialResult(detections, poses, body, warnings + pose_warnings, kin, trial,
                       dict(config.frame_offsets), individual if config.individuals else "",
                       segments)


def _poses_frame(rows: list[dict]) -> pd.DataFrame:
    df = pd.DataFrame(rows).drop(columns=["_R", "_p"], errors="ignore")
    df = df.reindex(columns=POSES.names)
    df["single_camera"] = df["single_camera"].map(lambda v: v is True)
    return df.astype({"frame": "int64", "tag_id": "int64", "n_cameras": "int64"})


def _body_frame(rows: list[dict], body) -> pd.DataFrame:
    out = []
    for r in rows:
        row = {k: r.get(k, np.nan) for k in ("frame", "time_s", "yaw_deg", "pitch_deg",
                                             "roll_deg", "n_tags", "n_tags_dropped",
                                             "n_cameras", "reproj_rms_px", "sd_x_mm",
                                             "sd_y_mm", "sd_z_mm", "sd_yaw_deg",
                                             "sd_pitch_deg", "sd_roll_deg")}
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
    return df.astype({"frame": "int64", "n_tags": "int64", "n_tags_dropped": "int64",
                      "n_cameras": "int64"})
