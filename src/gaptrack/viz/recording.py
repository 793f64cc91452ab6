"""Rerun recordings (``.rrd``) of a reconstructed trial or of a whole session.

Everything 3-D is drawn in the **track frame** (z up, x across the gap, origin on the near
edge; docs/conventions.md): the cameras, calibrated in the calibration frame, are moved
into it with the config's ``[track]`` placement (``X_cal = R X_track + origin``). Per-frame
data go in with :func:`rerun.send_columns`, one call per entity, on two timelines:
``frame`` (trial frame, a sequence) and ``time`` (seconds, a duration). Every per-frame
drawing has one row per trial frame, empty where there is nothing to draw, so nothing
stale stays on screen (the body transform and the plotted series have rows only where
they have a value).

Image overlays are in rerun's pixel coordinates, where the *corner* of the top-left pixel
is (0, 0); gaptrack puts pixel *centres* at integers, so overlays (and the pinhole's
principal point) are shifted by half a pixel. The pinhole has no lens distortion: 2-D
overlays are projected with the full lens model, so they match the video exactly, while
the 3-D frustum is the undistorted pinhole.

Entity paths are listed in docs/viewer.md.
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Mapping, Sequence
from fractions import Fraction
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import pandas as pd
import rerun as rr
import rerun.blueprint as rrb
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from gaptrack.body.model import segment_rotation
from gaptrack.config import PipelineConfig
from gaptrack.errors import ConfigError, InputError
from gaptrack.geometry.camera import Camera
from gaptrack.geometry.rotations import euler_to_matrix
from gaptrack.io.atomic import atomic_path
from gaptrack.io.media import FRAME_STORES, MediaInfo, VideoWriter, iter_frames, probe
from gaptrack.io.tables import SEGMENTS, read_table
from gaptrack.kinematics.series import continuous_attitude

APPLICATION_ID = "gaptrack"
HALF_PIXEL = 0.5  # gaptrack pixel centres (integers) -> rerun pixel centres (+0.5)

OUTCOME_COLOURS = {"traversed": (40, 170, 80), "fell": (215, 50, 40)}
OTHER_OUTCOME_COLOUR = (150, 150, 150)
SURFACE_COLOUR = (190, 170, 140)
FLOOR_COLOUR = (120, 105, 90)
BODY_TAG_COLOUR = (60, 220, 60)
OTHER_TAG_COLOUR = (255, 170, 0)
REPROJECTION_COLOUR = (255, 0, 255)
COM_COLOUR = (30, 120, 255)
HEAD_COLOUR = (255, 60, 60)
TEMPLATE_COLOUR = (255, 200, 0)
SEGMENT_COLOUR = (40, 200, 200)

# entity under plots/ -> (label, colour, column of the kinematics table)
SERIES = {
    "speed": ("speed (m/s)", (30, 120, 255), "speed_m_s"),
    "pitch": ("pitch (deg)", (230, 120, 20), "pitch_deg"),
    "pitch_rate": ("pitch rate (deg/s)", (170, 60, 200), "pitch_rate_deg_s"),
    "head_height": ("head height (m)", (215, 50, 40), "head_z_m"),
}


class TrialTables(Protocol):
    """What :func:`write_recording` reads from a trial (a ``TrialResult`` has it)."""

    detections: pd.DataFrame
    poses: pd.DataFrame
    body: pd.DataFrame


# --------------------------------------------------------------------------- geometry


def camera_in_track(camera: Camera, config: PipelineConfig
                    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Camera-to-track rotation and camera centre in the track frame.

    Returns
    -------
    R_track_from_cam : ndarray, shape (3, 3)
    centre : ndarray, shape (3,)
    """
    R_cam_from_track = camera.R @ config.track.R
    return R_cam_from_track.T, config.track.to_track(camera.centre)


def track_boxes(config: PipelineConfig, gap_length_m: float | None, *,
                near_length_m: float, far_length_m: float) -> rr.Boxes3D:
    """The track's near and far surfaces and the gap floor, as solid boxes.

    ``gap_length_m`` is ``inf`` for a cliff (no far side) and ``None`` when unknown (only
    the near side is drawn). The surfaces are blocks reaching down to the gap floor (or
    thin slabs when the config gives no gap depth).
    """
    width = config.track.width_m
    depth = config.track.gap_depth_m
    slab = depth if math.isfinite(depth) else 0.01
    mins = [(-near_length_m, -width / 2, -slab)]
    sizes = [(near_length_m, width, slab)]
    labels = ["near side"]
    colours = [SURFACE_COLOUR]
    if gap_length_m is not None and math.isfinite(depth):
        floor_length = gap_length_m if math.isfinite(gap_length_m) else far_length_m
        mins.append((0.0, -width / 2, -depth - 0.005))
        sizes.append((floor_length, width, 0.005))
        labels.append("gap floor" if math.isfinite(gap_length_m) else "cliff floor")
        colours.append(FLOOR_COLOUR)
    if gap_length_m is not None and math.isfinite(gap_length_m):
        mins.append((gap_length_m, -width / 2, -slab))
        sizes.append((far_length_m, width, slab))
        labels.append("far side")
        colours.append(SURFACE_COLOUR)
    return rr.Boxes3D(mins=mins, sizes=sizes, labels=labels, colors=colours,
                      fill_mode=rr.components.FillMode.Solid, show_labels=False)


def body_rotations(body: pd.DataFrame) -> NDArray[np.float64]:
    """Body-to-track rotations (n, 3, 3) from the body table's Euler angles (NaN kept)."""
    return euler_to_matrix(np.radians(body.yaw_deg.to_numpy(float)),
                           np.radians(body.pitch_deg.to_numpy(float)),
                           np.radians(body.roll_deg.to_numpy(float)))


def body_extent(config: PipelineConfig) -> NDArray[np.float64]:
    """Half-sizes and centre of the box drawn for the body, in the body frame.

    The shape cloud's bounding box when the body has one, else its ellipsoid's.

    Returns
    -------
    ndarray, shape (2, 3)
        Half-sizes, then the box centre.
    """
    shape = config.body.shape
    if shape is not None:
        lo, hi = shape.min(axis=0), shape.max(axis=0)
        return np.stack([(hi - lo) / 2, (hi + lo) / 2])
    return np.stack([config.body.ellipsoid_m, np.zeros(3)])


def _strips_closed(corners: NDArray) -> NDArray:
    """Corner quads (n, 4, 2) as closed strips (n, 5, 2)."""
    return np.concatenate([corners, corners[:, :1]], axis=1)


def _lengths(frames: NDArray, n_frames: int) -> NDArray[np.int64]:
    """Instances per trial frame 0..n_frames-1 (``frames`` sorted, in range)."""
    return np.bincount(frames.astype(np.int64), minlength=n_frames)[:n_frames]


# --------------------------------------------------------------------------- video


def _video_bytes(path: Path, fps: float, workdir: Path) -> bytes:
    """The MP4's bytes when it holds H.264, else an H.264 re-encoding of it."""
    import av

    info = probe(path)  # known from the trial's input checks
    if info.codec == "h264" and "mp4" in info.container:
        return path.read_bytes()
    if info.container in FRAME_STORES:
        return _encoded_frames(path, info, fps, workdir / f"{path.stem}.mp4")
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            out_path = workdir / f"{path.stem}.mp4"
            with av.open(str(out_path), mode="w", format="mp4") as out:
                rate = Fraction(fps).limit_denominator(1000)
                encoder = out.add_stream("libx264", rate=rate)
                encoder.width, encoder.height = stream.width, stream.height
                encoder.pix_fmt = "yuv420p"
                encoder.options = {"crf": "18", "preset": "fast"}
                for k, frame in enumerate(container.decode(stream)):
                    frame = frame.reformat(format="yuv420p")
                    frame.pts, frame.time_base = k, 1 / rate  # frame k at k / fps
                    out.mux(encoder.encode(frame))
                out.mux(encoder.encode())
    except (av.FFmpegError, IndexError) as err:
        raise InputError(f"cannot read the video for the recording ({err})", path=path) from err
    return out_path.read_bytes()


def _encoded_frames(path: Path, info: MediaInfo, fps: float, out_path: Path) -> bytes:
    """An H.264 video of a frame folder or recording: frame k at k / fps, a dropped
    frame black, 10- to 16-bit values shown on 8 bits (scaled from the first frame's
    bit depth, as the detector scales them)."""
    black = np.zeros((info.height, info.width), np.uint8)
    shift = None
    with VideoWriter(out_path, fps, (info.width, info.height), crf=18) as writer:
        written = 0
        for index, frame in iter_frames(path):
            if frame.dtype != np.uint8:
                if shift is None:
                    peak = int(frame.max())
                    shift = next(b for b in (8, 10, 12, 14, 16) if peak < (1 << b)) - 8
                frame = np.minimum(frame >> shift, 255).astype(np.uint8)
            for gap in range(written, index):
                writer.write(black, gap)
            writer.write(frame, index)
            written = index + 1
    return out_path.read_bytes()


# --------------------------------------------------------------------------- logging


def _time_index(frames: NDArray, fps: float) -> list[rr.TimeColumn]:
    frames = np.asarray(frames, dtype=np.int64)
    return [rr.TimeColumn("frame", sequence=frames),
            rr.TimeColumn("time", duration=frames / fps)]


def _log_cameras(rec: rr.RecordingStream, cameras: Sequence[Camera],
                 config: PipelineConfig) -> None:
    """Each camera's pose and pinhole; its frustum reaches 30 % of the way to the track origin."""
    for cam in cameras:
        R, centre = camera_in_track(cam, config)
        plane_m = 0.3 * float(np.linalg.norm(centre))
        entity = f"world/cameras/{cam.name}"
        K = cam.K.copy()
        K[:2, 2] += HALF_PIXEL
        rec.log(entity, rr.Transform3D(translation=centre, mat3x3=R), static=True)
        rec.log(entity, rr.Pinhole(image_from_camera=K, resolution=[cam.width, cam.height],
                                   image_plane_distance=plane_m), static=True)


def _log_video(rec: rr.RecordingStream, camera: str, path: Path, config: PipelineConfig,
               n_frames: int, workdir: Path, entity: str | None = None) -> None:
    """A camera's video at ``entity`` (default: under the camera's pinhole), by trial frame."""
    entity = entity or f"world/cameras/{camera}/video"
    asset = rr.AssetVideo(contents=_video_bytes(Path(path), config.fps, workdir),
                          media_type="video/mp4")
    rec.log(entity, asset, static=True)
    stamps = np.asarray(asset.read_frame_timestamps_nanos(), dtype=np.int64)
    offset = config.offset(camera)
    trial_frames = np.arange(len(stamps)) - offset
    keep = (trial_frames >= 0) & (trial_frames < n_frames)
    rec.send_columns(entity, indexes=_time_index(trial_frames[keep], config.fps),
                     columns=rr.VideoFrameReference.columns_nanos(stamps[keep]))


def _log_detections(rec: rr.RecordingStream, camera: str, detections: pd.DataFrame,
                    config: PipelineConfig, frames: NDArray) -> None:
    det = detections[detections.camera == camera]
    trial_frame = det.frame.to_numpy(np.int64) - config.offset(camera)
    keep = (trial_frame >= 0) & (trial_frame < len(frames))
    det, trial_frame = det[keep], trial_frame[keep]
    order = np.argsort(trial_frame, kind="stable")
    det, trial_frame = det.iloc[order], trial_frame[order]
    corners = det[[f"{a}{i}" for i in range(4) for a in "uv"]].to_numpy(float)
    strips = _strips_closed(corners.reshape(-1, 4, 2) + HALF_PIXEL)
    ids = det.tag_id.to_numpy(np.int64)
    colours = np.where(np.isin(ids, list(_tag_sizes(config)))[:, None],
                       np.array(BODY_TAG_COLOUR), np.array(OTHER_TAG_COLOUR)).astype(np.uint8)
    columns = rr.LineStrips2D.columns(strips=strips, labels=[str(i) for i in ids],
                                      colors=colours, radii=[-1.5] * len(ids))
    rec.send_columns(f"world/cameras/{camera}/detections", indexes=_time_index(frames, config.fps),
                     columns=columns.partition(_lengths(trial_frame, len(frames))))


def _log_reprojection(rec: rr.RecordingStream, cam: Camera, config: PipelineConfig,
                      frames: NDArray, R: NDArray, com: NDArray, head: NDArray,
                      valid: NDArray) -> None:
    """The body pose's tag outlines and its CoM-head axis, projected through the lens."""
    tags = np.stack([t.corners() for t in config.body.tags])            # (T, 4, 3)
    tags_track = np.einsum("fij,tkj->ftki", R[valid], tags) + com[valid, None, None]
    axis_track = np.stack([com[valid], head[valid]], axis=1)          # (F, 2, 3)
    track = config.track

    def project(points: NDArray) -> NDArray:
        return cam.project(points @ track.R.T + track.origin) + HALF_PIXEL

    outlines = _strips_closed(project(tags_track).reshape(-1, 4, 2)).reshape(
        -1, len(tags), 5, 2)                                            # (F, T, 5, 2)
    axes = project(axis_track)[:, None]                                 # (F, 1, 2, 2)
    # one entity per strip length: an array of equal strips is rerun's fast path
    for entity, strips in (("reprojection", outlines), ("reprojection/axis", axes)):
        finite = np.isfinite(strips).all(axis=(2, 3))                 # (F, strips per frame)
        counts = np.zeros(len(frames), dtype=np.int64)
        counts[valid] = finite.sum(axis=1)
        kept = strips[finite]
        columns = rr.LineStrips2D.columns(strips=kept, colors=[REPROJECTION_COLOUR] * len(kept),
                                          radii=[-1.0] * len(kept))
        rec.send_columns(f"world/cameras/{cam.name}/{entity}",
                         indexes=_time_index(frames, config.fps),
                         columns=columns.partition(counts))


def _log_points(rec: rr.RecordingStream, entity: str, frames: NDArray, xyz: NDArray,
                valid: NDArray, colour: tuple[int, int, int], radius: float, fps: float,
                label: str) -> None:
    n = int(valid.sum())
    columns = rr.Points3D.columns(positions=xyz[valid], colors=[colour] * n, radii=[radius] * n,
                                  labels=[label] * n)
    rec.send_columns(entity, indexes=_time_index(frames, fps),
                     columns=columns.partition(valid.astype(np.int64)))


def _path_strips(xyz: NDArray) -> list[NDArray]:
    """A trajectory as line strips, broken where it is NaN."""
    finite = np.isfinite(xyz).all(axis=1)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], finite.astype(np.int8), [0]])))
    return [xyz[a:b] for a, b in zip(edges[::2], edges[1::2], strict=True) if b - a >= 2]


def _log_body(rec: rr.RecordingStream, config: PipelineConfig, frames: NDArray, R: NDArray,
              com: NDArray, head: NDArray, valid: NDArray) -> None:
    fps = config.fps
    b = config.body.template.length_m
    index = _time_index(frames[valid], fps)
    rec.send_columns("world/body", indexes=index,
                     columns=rr.Transform3D.columns(translation=com[valid], mat3x3=R[valid]))
    # shape and axes are per frame (empty without a pose), so a lost body disappears
    counts = valid.astype(np.int64)
    n = int(counts.sum())
    half, centre = body_extent(config)
    shape = rr.Boxes3D.columns(half_sizes=[half] * n, centers=[centre] * n,
                               colors=[(90, 160, 230)] * n)
    rec.send_columns("world/body/shape", indexes=_time_index(frames, fps),
                     columns=shape.partition(counts))
    axes = rr.Arrows3D.columns(vectors=np.tile(0.6 * b * np.eye(3), (n, 1)),
                               colors=np.tile(np.array([[255, 0, 0], [0, 200, 0], [0, 80, 255]],
                                                       dtype=np.uint8), (n, 1)))
    rec.send_columns("world/body/axes", indexes=_time_index(frames, fps),
                     columns=axes.partition(3 * counts))
    _log_points(rec, "world/com", frames, com, valid, COM_COLOUR, 0.03 * b, fps, "CoM")
    _log_points(rec, "world/head", frames, head, valid, HEAD_COLOUR, 0.03 * b, fps, "head")
    for name, xyz, colour in (("com", com, COM_COLOUR), ("head", head, HEAD_COLOUR)):
        strips = _path_strips(xyz)
        if strips:
            rec.log(f"world/paths/{name}", rr.LineStrips3D(strips, colors=[colour] * len(strips),
                                                           radii=[0.004 * b] * len(strips)),
                    static=True)


def _tag_sizes(config: PipelineConfig) -> dict[int, float]:
    """Edge length (m) of every tag the body carries, on the body or on its segments."""
    tags = [*config.body.tags, *(t for segment in getattr(config.body, "segments", ())
                                 for t in segment.tags)]
    return {int(t.tag_id): float(t.size_m) for t in tags}


def _log_tags(rec: rr.RecordingStream, poses: pd.DataFrame, config: PipelineConfig,
              frames: NDArray) -> None:
    """Every tag's own pose (from the poses table) as a thin square."""
    ok = (poses.n_cameras > 0) & np.isfinite(poses[["x_m", "y_m", "z_m"]]).all(axis=1)
    ok &= (poses.frame >= 0) & (poses.frame < len(frames))
    tags = poses[ok].sort_values("frame", kind="stable")
    sizes = _tag_sizes(config)
    unknown = sorted(set(tags.tag_id.astype(int)) - set(sizes))
    if unknown:
        raise ConfigError(f"the poses table has tag(s) {unknown} that the body "
                          f"{config.body.name!r} does not carry",
                          hint="record with the config the trial was reconstructed with")
    size = np.array([sizes[int(i)] for i in tags.tag_id])
    R = euler_to_matrix(np.radians(tags.yaw_deg.to_numpy(float)),
                        np.radians(tags.pitch_deg.to_numpy(float)),
                        np.radians(tags.roll_deg.to_numpy(float)))
    quats = Rotation.from_matrix(R).as_quat() if len(tags) else np.zeros((0, 4))
    half = np.stack([size / 2, size / 2, size / 50], axis=1)
    columns = rr.Boxes3D.columns(half_sizes=half, centers=tags[["x_m", "y_m", "z_m"]].to_numpy(),
                                 quaternions=quats, colors=[BODY_TAG_COLOUR] * len(tags),
                                 labels=[str(i) for i in tags.tag_id])
    rec.send_columns("world/tags", indexes=_time_index(frames, config.fps),
                     columns=columns.partition(_lengths(tags.frame.to_numpy(), len(frames))))


def segment_length(segment: Any, body_length_m: float) -> float:
    """Length (m) drawn for a hinged segment: the distance from its hinge to its furthest
    tag centre, or a quarter of the body length for a segment without tags."""
    centres = [np.asarray(t.centre, dtype=float) for t in getattr(segment, "tags", ())]
    return max((float(np.linalg.norm(c)) for c in centres), default=0.25 * body_length_m)


def segment_lines(segment: Any, table: pd.DataFrame, frames: NDArray, R: NDArray, com: NDArray,
                  body_length_m: float) -> NDArray[np.float64]:
    """Hinge and tip of a segment in the track frame per trial frame, (n, 2, 3), NaN where
    the body or the segment was not posed. ``table`` holds the segment's rows of a
    ``segments`` table; its zero pose points along the body's -x from the hinge."""
    def column(name: str, default: float) -> NDArray:
        if name not in table:
            return np.full(len(frames), default)
        values = pd.Series(table[name].to_numpy(float), index=table["frame"].to_numpy(np.int64))
        return values[~values.index.duplicated()].reindex(frames).to_numpy(float)

    angle = column("angle_deg", np.nan)
    sagittal = getattr(segment, "rotation", "sagittal") == "sagittal"
    lateral = np.zeros(len(frames)) if sagittal else np.nan_to_num(column("lateral_deg", 0.0))
    twist = np.zeros(len(frames)) if sagittal else np.nan_to_num(column("twist_deg", 0.0))
    hinge = np.asarray(segment.hinge, dtype=float)
    tip = hinge + segment_rotation(*np.radians([lateral, angle, twist])) @ np.array(
        [-segment_length(segment, body_length_m), 0.0, 0.0])            # (n, 3), body frame
    ends = np.stack([np.broadcast_to(hinge, tip.shape), tip], axis=1)    # (n, 2, 3)
    return np.einsum("fij,fkj->fki", R, ends) + com[:, None, :]


def _log_segments(rec: rr.RecordingStream, config: PipelineConfig, frames: NDArray,
                  R: NDArray, com: NDArray, segments: pd.DataFrame) -> None:
    """Each hinged segment of the body as a line from its hinge, and its angle plotted."""
    b = config.body.template.length_m
    for segment in getattr(config.body, "segments", ()):
        table = segments[segments["segment"] == segment.name]
        if table.empty:
            continue
        part = rr.escape_entity_path_part(segment.name)
        lines = segment_lines(segment, table, frames, R, com, b)
        shown = np.isfinite(lines).all(axis=(1, 2))
        n = int(shown.sum())
        columns = rr.LineStrips3D.columns(strips=lines[shown], colors=[SEGMENT_COLOUR] * n,
                                          radii=[0.01 * b] * n, labels=[segment.name] * n)
        rec.send_columns(f"world/segments/{part}", indexes=_time_index(frames, config.fps),
                         columns=columns.partition(shown.astype(np.int64)))
        entity = f"plots/segments/{part}"
        rec.log(entity, rr.SeriesLines(colors=[SEGMENT_COLOUR], widths=[1.5],
                                       names=[f"{segment.name} angle (deg)"]), static=True)
        angle = table["angle_deg"].to_numpy(float)
        keep = np.isfinite(angle)
        rec.send_columns(entity, indexes=_time_index(table["frame"].to_numpy(np.int64)[keep],
                                                     config.fps),
                         columns=rr.Scalars.columns(scalars=angle[keep]))


def segment_names(config: PipelineConfig, segments: pd.DataFrame | None) -> list[str]:
    """Names of the body's segments that have rows in ``segments`` (in config order)."""
    if segments is None or segments.empty:
        return []
    present = set(segments["segment"])
    return [s.name for s in getattr(config.body, "segments", ()) if s.name in present]


def finite_difference_kinematics(body: pd.DataFrame) -> pd.DataFrame:
    """Simple kinematics by central differences of the body table (no smoothing).

    ``speed_m_s`` is the horizontal CoM speed, ``pitch_rate_deg_s`` the derivative of
    ``pitch_deg``, ``head_z_m`` the head height (the columns of the kinematics table).
    """
    t = body.time_s.to_numpy(float)
    out = pd.DataFrame({"frame": body.frame.to_numpy(np.int64), "time_s": t})
    # pitch continuous through +-90 deg (gaptrack.kinematics.series), as in the kinematics
    pitch_deg = np.degrees(continuous_attitude(*np.radians(
        body[["yaw_deg", "pitch_deg", "roll_deg"]].to_numpy(float).T))[1])
    if len(body) < 2:
        out["speed_m_s"] = np.nan
        out["pitch_rate_deg_s"] = np.nan
    else:
        com = body[["com_x_m", "com_y_m"]].to_numpy(float)
        out["speed_m_s"] = np.linalg.norm(np.gradient(com, t, axis=0), axis=1)
        out["pitch_rate_deg_s"] = np.gradient(pitch_deg, t)
    out["pitch_deg"] = pitch_deg
    out["head_z_m"] = body.head_z_m.to_numpy(float)
    return out


def _log_series(rec: rr.RecordingStream, body: pd.DataFrame, kinematics: pd.DataFrame | None,
                fps: float) -> None:
    """One plot per series, from ``kinematics`` where it has the column, else from ``body``."""
    fallback = finite_difference_kinematics(body)
    for name, (label, colour, column) in SERIES.items():
        table = kinematics if kinematics is not None and column in kinematics else fallback
        frames = (table.frame.to_numpy(np.int64) if "frame" in table
                  else np.rint(table.time_s.to_numpy(float) * fps).astype(np.int64))
        values = table[column].to_numpy(float)
        keep = np.isfinite(values)
        entity = f"plots/{name}"
        rec.log(entity, rr.SeriesLines(colors=[colour], names=[label], widths=[1.5]), static=True)
        rec.send_columns(entity, indexes=_time_index(frames[keep], fps),
                         columns=rr.Scalars.columns(scalars=values[keep]))


def _info_markdown(trial_name: str, trial_info: Mapping[str, Any] | None,
                   warnings: Sequence[str]) -> str:
    lines = [f"**{trial_name}**", ""]
    if trial_info:
        lines += ["| | |", "|---|---|"]
        for key, value in trial_info.items():
            shown = f"{value:.4g}" if isinstance(value, float) else str(value)
            lines.append(f"| {key} | {shown} |")
    else:
        lines.append("No trial outcome or initial conditions given.")
    if warnings:
        lines += ["", "## Warnings", ""] + [f"* {w}" for w in warnings]
    return "\n".join(lines) + "\n"


def trial_blueprint(camera_names: Sequence[str], *,
                    eye: tuple[ArrayLike, ArrayLike] | None = None,
                    uncalibrated: Sequence[str] = (),
                    segments: Sequence[str] = ()) -> rrb.Blueprint:
    """The default layout: 3-D track and plots on the left, one image per camera right.

    ``eye`` is the 3-D view's initial ``(position, look_target)`` in the track frame;
    ``uncalibrated`` cameras' videos (``videos/<camera>``) follow the calibrated ones;
    each of ``segments`` (hinged body segments) gets a plot of its angle.
    """
    hidden = [f"- /world/cameras/{c}/video" for c in camera_names]
    controls = None if eye is None else rrb.EyeControls3D(
        kind=rrb.Eye3DKind.Orbital, position=eye[0], look_target=eye[1], eye_up=(0, 0, 1))
    plots = [rrb.TimeSeriesView(origin=f"plots/{name}", name=label)
             for name, (label, _, _) in SERIES.items()]
    plots += [rrb.TimeSeriesView(origin=f"plots/segments/{rr.escape_entity_path_part(name)}",
                                 name=f"{name} angle (deg)") for name in segments]
    cameras = [rrb.Spatial2DView(origin=f"world/cameras/{c}", name=c) for c in camera_names]
    cameras += [rrb.Spatial2DView(origin=f"videos/{c}", name=f"{c} (not calibrated)")
                for c in uncalibrated]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(origin="world", contents=["+ /world/**", *hidden],
                                  name="track (3-D)", eye_controls=controls),
                rrb.Grid(*plots, grid_columns=2),
                row_shares=[3, 2]),
            rrb.Vertical(*cameras, rrb.TextDocumentView(origin="trial", name="trial"),
                         row_shares=[2] * len(cameras) + [1]),
            column_shares=[3, 2]),
        rrb.TimePanel(timeline="frame", state="collapsed"),
        collapse_panels=True)


def default_eye(config: PipelineConfig, gap_length_m: float | None, height_m: float
                ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A 3-D viewpoint on the right of the approach, framing the gap up to ``height_m``.

    Returns ``(position, look_target)`` in the track frame.
    """
    gap = gap_length_m if gap_length_m is not None and math.isfinite(gap_length_m) else 0.0
    reach = max(height_m, 4 * config.body.template.length_m)
    target = np.array([gap / 2, 0.0, 0.35 * height_m])
    return target + reach * np.array([-0.45, -1.1, 0.25]), target


def _save(path: Path, blueprint: rrb.Blueprint, name: str,
          log: Any) -> Path:
    """Run ``log(rec, workdir)`` into a stream saved atomically at ``path``."""
    with atomic_path(path) as tmp:
        rec = rr.RecordingStream(APPLICATION_ID)
        try:
            rec.save(tmp, default_blueprint=blueprint)
            rec.send_recording_name(name)
            with tempfile.TemporaryDirectory(dir=path.parent, prefix=".rrd-work.") as work:
                log(rec, Path(work))
            rec.flush()
        finally:
            rec.disconnect()
    return path


def _template_path(result: TrialTables, config: PipelineConfig) -> NDArray | None:
    """The template's head path for the trial's measured initial conditions, if any."""
    trial = getattr(result, "trial", None)
    if trial is None or trial.empty or trial.status.iloc[0] != "ok":
        return None
    row = trial.iloc[0]
    values = [row.v0_m_s, row.beta0_deg, row.omega0_deg_s, row.theta0_deg]
    if not np.all(np.isfinite(values)) or row.v0_m_s <= 0:
        return None
    from gaptrack.template.model import head_path

    return head_path(config.body.template, row.v0_m_s, *np.radians(values[1:]))


def write_recording(path: str | Path, *, cameras: Sequence[Camera], config: PipelineConfig,
                    videos: Mapping[str, str | Path], result: TrialTables, trial_name: str,
                    gap_length_m: float | None = None,
                    kinematics: pd.DataFrame | None = None,
                    trial_info: Mapping[str, Any] | None = None,
                    template_head_path: NDArray | None = None,
                    segments: pd.DataFrame | None = None) -> Path:
    """Write a trial's rerun recording (``.rrd``) atomically.

    Parameters
    ----------
    path : path of the ``.rrd`` to write (replaced if it exists).
    cameras : calibrated cameras, in the calibration frame.
    config : the pipeline config (track placement, body, fps, frame offsets).
    videos : camera name -> MP4 (H.264 is stored as is; anything else is re-encoded).
        A video of a camera not among ``cameras`` (left out of the calibration) is shown
        on its own, at ``videos/<camera>``, without a pose or reprojections.
    result : the trial's ``detections``, ``poses`` and ``body`` tables.
    trial_name : shown as the recording's name.
    gap_length_m : gap length (``inf`` for a cliff; ``None``: unknown, near side only).
    kinematics : per-frame table (``kinematics.parquet``: ``frame`` or ``time_s`` and any of
        ``speed_m_s``, ``pitch_deg``, ``pitch_rate_deg_s``, ``head_z_m``); default
        ``result.kinematics`` if it has one. Missing series are finite differences of the
        body table (:func:`finite_difference_kinematics`).
    trial_info : outcome and initial conditions, shown as a table; default the first row
        of ``result.trial`` if it has one.
    template_head_path : (N, 2) template-predicted head path, columns x and z (m, track
        frame), drawn at the measured head's median y; default: the template's path
        (:func:`gaptrack.template.model.head_path`) for the initial conditions of an
        accepted ``result.trial``.
    segments : ``segments`` table of the body's hinged segments (``config.body.segments``,
        e.g. the tail), drawn as a line from the hinge at the fitted angle
        (``world/segments/<name>``) with the angle plotted (``plots/segments/<name>``);
        default ``result.segments`` if it has rows, else the ``segments.parquet`` beside
        ``path`` (the trial folder) if there is one.

    Returns
    -------
    Path of the written recording.
    """
    path = Path(path)
    body = result.body.sort_values("frame", kind="stable").reset_index(drop=True)
    frames = body.frame.to_numpy(np.int64)
    if len(frames) and not np.array_equal(frames, np.arange(len(frames))):
        raise InputError("the body table must hold one row per trial frame 0, 1, 2, ...")
    uncalibrated = sorted(set(videos) - {c.name for c in cameras})
    if template_head_path is None:
        template_head_path = _template_path(result, config)
    if template_head_path is not None:
        template_head_path = np.asarray(template_head_path, dtype=float)
        if template_head_path.ndim != 2 or template_head_path.shape[1] != 2:
            raise InputError("template_head_path must have shape (N, 2): x and z in metres")
    com = body[["com_x_m", "com_y_m", "com_z_m"]].to_numpy(float)
    head = body[["head_x_m", "head_y_m", "head_z_m"]].to_numpy(float)
    R = body_rotations(body)
    valid = np.isfinite(com).all(axis=1) & np.isfinite(R).all(axis=(1, 2))
    b = config.body.template.length_m
    xs = np.concatenate([com[valid, 0], head[valid, 0], [0.0]])
    gap = gap_length_m if gap_length_m is not None and math.isfinite(gap_length_m) else 0.0
    near = max(2 * b, b - xs.min())
    far = max(2 * b, xs.max() + b - gap)
    warnings = list(getattr(result, "warnings", []))
    if kinematics is None:
        kinematics = getattr(result, "kinematics", None)
    if trial_info is None and getattr(result, "trial", None) is not None and len(result.trial):
        trial_info = result.trial.iloc[0].to_dict()
    if segments is None:
        segments = getattr(result, "segments", None)
        if segments is not None and segments.empty:  # no rows: the file may have them
            segments = None
    if segments is None and (path.parent / "segments.parquet").exists():
        segments = read_table(path.parent / "segments.parquet", SEGMENTS)
    shown_segments = segment_names(config, segments)

    def log(rec: rr.RecordingStream, work: Path) -> None:
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log("world/track", track_boxes(config, gap_length_m, near_length_m=near,
                                           far_length_m=far), static=True)
        _log_cameras(rec, cameras, config)
        for cam in cameras:
            if cam.name in videos:
                _log_video(rec, cam.name, Path(videos[cam.name]), config, len(frames), work)
            _log_detections(rec, cam.name, result.detections, config, frames)
            _log_reprojection(rec, cam, config, frames, R, com, head, valid)
        for name in uncalibrated:
            _log_video(rec, name, Path(videos[name]), config, len(frames), work,
                       entity=f"videos/{name}")
        _log_body(rec, config, frames, R, com, head, valid)
        _log_tags(rec, result.poses, config, frames)
        if shown_segments:
            _log_segments(rec, config, frames, R, com, segments)
        if template_head_path is not None and len(template_head_path) >= 2:
            y = float(np.nanmedian(head[:, 1])) if valid.any() else 0.0
            xyz = np.column_stack([template_head_path[:, 0],
                                   np.full(len(template_head_path), y),
                                   template_head_path[:, 1]])
            rec.log("world/paths/template_head",
                    rr.LineStrips3D(_path_strips(xyz), colors=[TEMPLATE_COLOUR],
                                    radii=[0.004 * b], labels=["template head path"]),
                    static=True)
        _log_series(rec, body, kinematics, config.fps)
        rec.log("trial/info", rr.TextDocument(_info_markdown(trial_name, trial_info, warnings),
                                              media_type=rr.MediaType.MARKDOWN), static=True)

    top = max([camera_in_track(c, config)[1][2] for c in cameras] + [0.0])
    blueprint = trial_blueprint([c.name for c in cameras],
                                eye=default_eye(config, gap_length_m, top),
                                uncalibrated=uncalibrated, segments=shown_segments)
    return _save(path, blueprint, trial_name, log)


def outcome_colour(outcome: str) -> tuple[int, int, int]:
    """Colour of a trial's outcome (traversed green, fell red, anything else grey)."""
    return OUTCOME_COLOURS.get(outcome, OTHER_OUTCOME_COLOUR)


def write_session_recording(path: str | Path,
                            trials: Sequence[tuple[str, pd.DataFrame, str]],
                            config: PipelineConfig) -> Path:
    """Write every trial's head path, coloured by outcome, into one ``.rrd``.

    Parameters
    ----------
    path : the ``.rrd`` to write (atomically; replaced if it exists).
    trials : ``(trial name, body table, outcome)`` per trial.
    config : the session config (track, body, fps, ``[[trial]]`` gap lengths).

    Returns
    -------
    Path of the written recording.
    """
    path = Path(path)
    b = config.body.template.length_m
    gaps = {t.name: t.gap_length_m for t in config.trials}
    lengths = {gaps[name] for name, _, _ in trials if name in gaps}
    gap = lengths.pop() if len(lengths) == 1 else None
    xs = np.concatenate([[0.0]] + [body.head_x_m.to_numpy(float) for _, body, _ in trials])
    xs = xs[np.isfinite(xs)]
    near = max(2 * b, b - xs.min())
    far = max(2 * b, xs.max() + b - (gap if gap is not None and math.isfinite(gap) else 0.0))

    def log(rec: rr.RecordingStream, work: Path) -> None:
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log("world/track", track_boxes(config, gap, near_length_m=near, far_length_m=far),
                static=True)
        rows = ["| trial | outcome | gap (m) |", "|---|---|---|"]
        for name, body, outcome in trials:
            part = rr.escape_entity_path_part(name)
            colour = outcome_colour(outcome)
            head = body[["head_x_m", "head_y_m", "head_z_m"]].to_numpy(float)
            strips = _path_strips(head)
            if strips:
                rec.log(f"world/trials/{part}",
                        rr.LineStrips3D(strips, colors=[colour] * len(strips),
                                        radii=[0.004 * b] * len(strips),
                                        labels=[f"{name} ({outcome})"] * len(strips)),
                        static=True)
            entity = f"plots/head_height/{part}"
            rec.log(entity, rr.SeriesLines(colors=[colour], names=[name]), static=True)
            frame_values = body.frame.to_numpy(np.int64)
            z = body.head_z_m.to_numpy(float)
            keep = np.isfinite(z)
            rec.send_columns(entity, indexes=_time_index(frame_values[keep], config.fps),
                             columns=rr.Scalars.columns(scalars=z[keep]))
            rows.append(f"| {name} | {outcome} | {gaps.get(name, float('nan')):.3g} |")
        rec.log("session/trials", rr.TextDocument("# Trials\n\n" + "\n".join(rows) + "\n",
                                                  media_type=rr.MediaType.MARKDOWN), static=True)

    eye = default_eye(config, gap, 0.0)
    blueprint = rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="head paths",
                              eye_controls=rrb.EyeControls3D(
                                  kind=rrb.Eye3DKind.Orbital, position=eye[0],
                                  look_target=eye[1], eye_up=(0, 0, 1))),
            rrb.Vertical(rrb.TimeSeriesView(origin="plots/head_height", name="head height (m)"),
                         rrb.TextDocumentView(origin="session", name="trials")),
            column_shares=[3, 2]),
        rrb.TimePanel(timeline="frame"),
        collapse_panels=True)
    return _save(path, blueprint, f"session {config.path.stem}", log)
