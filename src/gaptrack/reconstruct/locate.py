"""Where the track lies in the calibration frame, measured instead of typed in.

Two routes give the ``[track]`` placement (docs/calibration.md#locating-the-track):

* **Markers** (:func:`locate_from_markers`): BEEtags stuck flat on the track surfaces at
  known places (``[[track.markers]]``, :class:`gaptrack.config.TrackMarker`), seen by two
  or more calibrated cameras. Each marker's pose is measured from all cameras that see it
  (:func:`gaptrack.reconstruct.pose.estimate_tag_pose`) and its corners are placed in the
  calibration frame. The near surface's markers define the track frame: the rigid motion
  (rotation and translation, no scale; Kabsch) that best maps their corners in the track
  frame onto the measured ones. Its translation is the track origin, the direction of its
  ``+x`` about calibration ``z`` the yaw, its ``z`` axis the surface normal (tilt). The far
  surface's markers are the check: their height above the near surface's plane, and where
  they lie along the track (the gap length).
* **Points** (:func:`locate_from_points`): digitised 3-D points of the gap's edge corners
  (``near_left``, ``near_right`` and optionally ``far_left``, ``far_right``). The origin is
  the midpoint of the near edge, the track's ``y`` runs along the near edge toward its
  left end, its ``z`` is the normal of the plane through the points.

The pipeline's track frame has a yaw but no tilt (:class:`gaptrack.config.TrackPlacement`):
the tilt is measured and reported, and a warning says when it exceeds ``tilt_tolerance``;
so does one when the far surface is not level with the near one.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from gaptrack.config import PipelineConfig, TrackMarker
from gaptrack.errors import GeometryError, InputError
from gaptrack.geometry.camera import Camera
from gaptrack.geometry.rotations import rotation_about
from gaptrack.reconstruct.pose import _kabsch, estimate_tag_pose
from gaptrack.tags.codebook import TAG_CORNERS

LEVEL_TOLERANCE_M = 1e-3
"""Height of the far surface above (or below) the near one beyond which a warning says
the two are not level."""
TILT_TOLERANCE = math.radians(0.5)
"""Tilt of the track surface from calibration ``z`` beyond which a warning says that the
pipeline's track frame (yaw only) leaves it out."""
EDGE_POINTS = ("near_left", "near_right", "far_left", "far_right")
"""Names of the points of an edge-points CSV; left and right as seen looking along +x."""


@dataclass(frozen=True)
class TrackLocation:
    """The track measured in the calibration frame.

    Attributes
    ----------
    method : str
        ``"markers"`` or ``"points"``.
    origin : ndarray, shape (3,)
        Track origin (near edge, centreline, surface height) in the calibration frame (m).
    yaw : float
        Direction of track ``+x`` about calibration ``z`` (rad).
    normal : ndarray, shape (3,)
        The track surface's normal (its ``z`` axis) in the calibration frame.
    plane_rms_m : float
        RMS distance of the points that define the surface from its fitted plane (markers:
        the near markers' corners; points: the edge points); NaN with two points.
    height_difference_m : float
        Height of the far surface above the near one (NaN: not measured).
    gap_length_m : float
        The gap length the far markers or points show (NaN: not measured).
    residuals : DataFrame
        Markers: one row per marker listed (``tag_id, surface, n_cameras, used, dx_mm,
        dy_mm, dz_mm, rms_mm``: the measured centre minus the listed one in the track frame,
        and the corners' RMS distance from the fit; NaN where not measured). Points: one
        row per point (``name, dz_mm``: distance from the plane).
    warnings : tuple of str
    """

    method: str
    origin: NDArray[np.float64]
    yaw: float
    normal: NDArray[np.float64]
    plane_rms_m: float
    height_difference_m: float
    gap_length_m: float
    residuals: pd.DataFrame = field(repr=False)
    warnings: tuple[str, ...] = ()

    @property
    def tilt(self) -> float:
        """Angle between the surface normal and calibration ``z`` (rad)."""
        return math.acos(float(np.clip(self.normal[2], -1.0, 1.0)))

    @property
    def slopes(self) -> tuple[float, float]:
        """Rise of the surface along track ``+x`` and along track ``+y`` (rad)."""
        x = np.array([math.cos(self.yaw), math.sin(self.yaw), 0.0])
        y = np.array([-x[1], x[0], 0.0])
        n = self.normal
        return (math.atan2(-float(n @ x), float(n[2])), math.atan2(-float(n @ y), float(n[2])))

    def reflected(self) -> TrackLocation:
        """This location, measured in a mirrored calibration's working frame, in the
        user's frame (``y`` negated; :meth:`gaptrack.config.TrackPlacement.reflected`)."""
        flip = np.array([1.0, -1.0, 1.0])
        return replace(self, origin=self.origin * flip, yaw=-self.yaw, normal=self.normal * flip)

    def summary(self) -> dict:
        """The location as plain numbers, with degrees and millimetres named."""
        slope_x, slope_y = self.slopes
        return {"method": self.method, "origin_m": [float(v) for v in self.origin],
                "yaw_deg": math.degrees(self.yaw), "tilt_deg": math.degrees(self.tilt),
                "slope_x_deg": math.degrees(slope_x), "slope_y_deg": math.degrees(slope_y),
                "plane_rms_mm": 1e3 * self.plane_rms_m,
                "height_difference_mm": 1e3 * self.height_difference_m,
                "gap_length_m": self.gap_length_m, "warnings": list(self.warnings)}

    def to_toml(self, source: str) -> str:
        """A file whose ``[track]`` table a session config reads with ``[track] located``.

        ``source`` says what was measured (one line, written as a comment). The
        ``[locate]`` table records the fit; the config reads only ``[track]``.
        """
        s = self.summary()
        origin = ", ".join(f"{v:.6f}" for v in self.origin)
        lines = [f"# Written by `gaptrack track locate` from {source}.",
                 "# Use it in a session config: [track] located = \"<this file>\".",
                 "[track]", f"origin_m = [{origin}]", f"yaw_deg = {s['yaw_deg']:.6f}", "",
                 "[locate]", f'method = "{self.method}"', f"tilt_deg = {s['tilt_deg']:.6f}",
                 f"slope_x_deg = {s['slope_x_deg']:.6f}", f"slope_y_deg = {s['slope_y_deg']:.6f}"]
        for key in ("plane_rms_mm", "height_difference_mm", "gap_length_m"):
            if math.isfinite(s[key]):
                lines.append(f"{key} = {s[key]:.6f}")
        return "\n".join(lines) + "\n"


def _checks(normal: NDArray, height: float, *, level_tolerance_m: float,
            tilt_tolerance: float) -> list[str]:
    warnings = []
    tilt = math.acos(float(np.clip(normal[2], -1.0, 1.0)))
    if tilt > tilt_tolerance:
        warnings.append(f"the track surface is tilted by {math.degrees(tilt):.2f} deg from "
                        "calibration z; the track frame has a yaw only, so pitch and roll are "
                        "measured from calibration z (level the track, or the calibration)")
    if abs(height) > level_tolerance_m:
        side = "above" if height > 0 else "below"
        warnings.append(f"the far surface lies {1e3 * abs(height):.2f} mm {side} the near "
                        f"one (more than {1e3 * level_tolerance_m:.2f} mm): the surfaces are "
                        "not level with each other")
    return warnings


def marker_model(marker: TrackMarker, gap_length_m: float = 0.0) -> NDArray[np.float64]:
    """A marker's four corners in the track frame (m), shape (4, 3); a far marker's beside
    a gap of ``gap_length_m``."""
    x = marker.offset[0] + (gap_length_m if marker.surface == "far" else 0.0)
    centre = np.array([x, marker.offset[1], 0.0])
    return centre + (marker.side_m * TAG_CORNERS) @ rotation_about("z", marker.yaw).T


def measure_markers(cameras: Mapping[str, Camera],
                    corners: Mapping[int, Mapping[str, NDArray]],
                    markers: Sequence[TrackMarker]) -> dict[int, tuple[NDArray, int]]:
    """Each marker's corners in the calibration frame from two or more cameras.

    Parameters
    ----------
    cameras : mapping of name to Camera
    corners : mapping of tag ID to {camera name: detected corners (4, 2)}
    markers : the markers listed

    Returns
    -------
    dict
        Tag ID -> (corners (4, 3), cameras used) for every marker seen by two or more
        cameras (one camera's pose is too loose in depth to locate a track by).
    """
    measured = {}
    for marker in markers:
        seen = {c: uv for c, uv in corners.get(marker.tag_id, {}).items() if c in cameras}
        if len(seen) < 2:
            continue
        pose = estimate_tag_pose(cameras, seen, marker.side_m)
        measured[marker.tag_id] = (pose.p + (marker.side_m * TAG_CORNERS) @ pose.R.T,
                                   pose.n_cameras)
    return measured


def locate_from_markers(measured: Mapping[int, tuple[NDArray, int]],
                        markers: Sequence[TrackMarker], *, gap_length_m: float = math.nan,
                        level_tolerance_m: float = LEVEL_TOLERANCE_M,
                        tilt_tolerance: float = TILT_TOLERANCE) -> TrackLocation:
    """Fit the track frame to measured marker corners (:func:`measure_markers`).

    Parameters
    ----------
    measured : mapping of tag ID to (corners (4, 3) in the calibration frame, n_cameras)
    markers : the markers listed (``[[track.markers]]``)
    gap_length_m : float
        The gap length when the images were taken, if known: the far markers' ``x`` is
        then checked too (``dx_mm``); the measured gap length is reported either way.
    level_tolerance_m, tilt_tolerance : float
        Beyond these a warning says the surfaces are not level, or the track is tilted.

    Raises
    ------
    GeometryError
        Fewer than two near-surface markers were measured.
    """
    near = [m for m in markers if m.surface == "near" and m.tag_id in measured]
    if len(near) < 2:
        listed = sum(m.surface == "near" for m in markers)
        raise GeometryError(f"{len(near)} of the {listed} near-surface markers were seen by "
                            "two or more cameras; at least 2 are needed to locate the track",
                            hint="check the markers' tag IDs and that two cameras see them "
                            "(or give the edge points with --points)")
    model = np.concatenate([marker_model(m) for m in near])
    points = np.concatenate([measured[m.tag_id][0] for m in near])
    R, origin = _kabsch(model, points)
    far = [m for m in markers if m.surface == "far" and m.tag_id in measured]
    in_track = {tag: (c - origin) @ R for tag, (c, _) in measured.items()}
    gaps = [float(in_track[m.tag_id].mean(0)[0] - m.offset[0]) for m in far]
    measured_gap = float(np.mean(gaps)) if gaps else math.nan
    rows = []
    for m in markers:
        row = {"tag_id": m.tag_id, "surface": m.surface, "n_cameras": 0, "used": False,
               "dx_mm": math.nan, "dy_mm": math.nan, "dz_mm": math.nan, "rms_mm": math.nan}
        if m.tag_id in measured:
            expected = marker_model(m, gap_length_m if math.isfinite(gap_length_m) else 0.0)
            d = in_track[m.tag_id] - expected
            if m.surface == "far" and not math.isfinite(gap_length_m):
                d[:, 0] = math.nan  # the gap length is unknown: x is not checked
            checked = d[:, np.isfinite(d[0])]
            row.update(n_cameras=measured[m.tag_id][1], used=m.surface == "near",
                       **dict(zip(("dx_mm", "dy_mm", "dz_mm"), 1e3 * d.mean(0), strict=True)),
                       rms_mm=1e3 * float(np.sqrt(np.mean(np.sum(checked ** 2, axis=1)))))
        rows.append(row)
    plane_rms = float(np.sqrt(np.mean(np.concatenate([in_track[m.tag_id][:, 2]
                                                      for m in near]) ** 2)))
    height = (float(np.mean(np.concatenate([in_track[m.tag_id][:, 2] for m in far])))
              if far else math.nan)
    normal = R[:, 2]
    warnings = _checks(normal, height if far else 0.0, level_tolerance_m=level_tolerance_m,
                       tilt_tolerance=tilt_tolerance)
    unseen = [m.tag_id for m in markers if m.tag_id not in measured]
    if unseen:
        warnings.append("marker(s) not seen by two or more cameras: "
                        + ", ".join(map(str, unseen)))
    if not far:
        warnings.append("no far-surface marker was measured: the surfaces' levels are not "
                        "compared")
    return TrackLocation("markers", origin, math.atan2(R[1, 0], R[0, 0]), normal, plane_rms,
                         height, measured_gap, pd.DataFrame(rows), tuple(warnings))


def read_edge_points(path: str | Path) -> dict[str, NDArray[np.float64]]:
    """The points of an edge-points CSV (``name,x,y,z``, metres; docs/formats.md).

    Raises
    ------
    InputError
        Unreadable file, missing columns, an unknown or repeated name, a non-number.
    """
    path = Path(path)
    points: dict[str, NDArray[np.float64]] = {}
    try:
        with path.open(newline="") as file:
            reader = csv.DictReader(file)
            header = [c.strip() for c in reader.fieldnames or []]
            reader.fieldnames = header
            if not {"name", "x", "y", "z"} <= set(header):
                raise InputError(f"the columns are {', '.join(header) or 'none'}", path=path,
                                 line=1, hint="the header row must be name,x,y,z (metres)")
            for row in reader:
                name = (row["name"] or "").strip()
                if name not in EDGE_POINTS or name in points:
                    what = "repeated" if name in points else "unknown"
                    raise InputError(f"{what} point name {name!r}", path=path,
                                     line=reader.line_num,
                                     hint=f"names: {', '.join(EDGE_POINTS)}, once each")
                try:
                    points[name] = np.array([float(row[k]) for k in "xyz"])
                except (TypeError, ValueError) as err:
                    raise InputError(f"point {name}: x, y, z must be numbers", path=path,
                                     line=reader.line_num) from err
    except FileNotFoundError as err:
        raise InputError("no such points file", path=path) from err
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise InputError(f"cannot read the points ({err})", path=path) from err
    return points


def locate_from_points(points: Mapping[str, NDArray], *,
                       level_tolerance_m: float = LEVEL_TOLERANCE_M,
                       tilt_tolerance: float = TILT_TOLERANCE) -> TrackLocation:
    """The track from digitised 3-D points of the gap's edge corners.

    Parameters
    ----------
    points : mapping of name to point (3,), calibration frame (m)
        ``near_left`` and ``near_right`` (the near edge's ends, left and right looking
        along +x), and optionally both ``far_left`` and ``far_right``.

    Notes
    -----
    With the far corners the surface normal is that of the plane through the four points
    and the gap length is the far edge's midpoint's distance along track ``+x``; the height
    difference is the far edge's midpoint's height (calibration ``z``) above the near
    edge's. Four corners cannot tell a step between the surfaces from a slope of the track:
    the plane takes both as tilt and the height difference says how large it is. Without
    them the surface is taken as level (normal along calibration ``z``).

    Raises
    ------
    GeometryError
        A required point is missing, the near edge has no length, or the far edge lies
        behind the near one (left and right swapped).
    """
    missing = [n for n in EDGE_POINTS[:2] if n not in points]
    far_given = [n for n in EDGE_POINTS[2:] if n in points]
    if missing or len(far_given) == 1:
        need = missing or [n for n in EDGE_POINTS[2:] if n not in points]
        raise GeometryError(f"the edge points lack {', '.join(need)}",
                            hint="give near_left and near_right, and far_left with far_right")
    names = [n for n in EDGE_POINTS if n in points]
    xyz = np.array([np.asarray(points[n], dtype=float) for n in names])
    origin = (xyz[0] + xyz[1]) / 2
    along = xyz[0] - xyz[1]  # toward the left end of the near edge: track +y
    if np.linalg.norm(along) < 1e-6:
        raise GeometryError("near_left and near_right are the same point")
    warnings = []
    if far_given:
        centred = xyz - xyz.mean(0)
        normal = np.linalg.svd(centred)[2][2]
        normal = normal if normal[2] >= 0 else -normal
        distances = centred @ normal
        plane_rms = float(np.sqrt(np.mean(distances ** 2)))
    else:
        normal, distances, plane_rms = np.array([0.0, 0.0, 1.0]), np.full(2, np.nan), math.nan
        warnings.append("no far edge points: the surface is taken as level (no tilt measured)")
    y = along - (along @ normal) * normal
    y /= np.linalg.norm(y)
    x = np.cross(y, normal)
    gap, height = math.nan, math.nan
    if far_given:
        far_mid = (xyz[2] + xyz[3]) / 2
        gap = float((far_mid - origin) @ x)
        if gap <= 0:
            raise GeometryError("the far edge lies behind the near edge",
                                hint="left and right are as seen looking from the near side "
                                "across the gap; swap them if they are the other way round")
        height = float(far_mid[2] - origin[2])
    warnings = _checks(normal, 0.0 if math.isnan(height) else height,
                       level_tolerance_m=level_tolerance_m,
                       tilt_tolerance=tilt_tolerance) + warnings
    residuals = pd.DataFrame({"name": names, "dz_mm": 1e3 * distances})
    return TrackLocation("points", origin, math.atan2(x[1], x[0]), normal, plane_rms, height,
                         gap, residuals, tuple(warnings))


def detect_markers(images: Mapping[str, NDArray], markers: Sequence[TrackMarker]
                   ) -> dict[int, dict[str, NDArray]]:
    """The listed markers' corners in each camera's image: tag ID -> {camera: (4, 2)}."""
    from gaptrack.tags.codebook import Codebook
    from gaptrack.tags.detect import detect

    book = Codebook([m.tag_id for m in markers], name="track markers")
    corners: dict[int, dict[str, NDArray]] = {}
    for name, image in images.items():
        for det in detect(image, codebook=book):
            corners.setdefault(det.tag_id, {})[name] = det.corners
    return corners


def session_cameras(config: PipelineConfig, calibration: Path | None
                    ) -> tuple[dict[str, Camera], bool]:
    """The session's cameras and whether their object frame is mirrored: from a
    calibration table, else calibrated from the config's ``[calibration]`` images."""
    from gaptrack.calibration.calibrate import (
        calibrate_images,
        read_calibration,
        read_mirrored,
    )
    from gaptrack.calibration.objects import load_object, object_file
    from gaptrack.errors import ConfigError

    if calibration is not None:
        cameras = read_calibration(calibration)
        return {c.name: c for c in cameras}, read_mirrored(calibration)
    spec = config.calibration
    if "object" not in spec or "images" not in spec:
        raise ConfigError("calibration.object and calibration.images are needed to calibrate",
                          path=config.path, hint="or pass --calibration calibration.parquet")
    base = config.path.parent
    images = {c: base / str(spec["images"]).format(camera=c) for c in config.cameras}
    cals = calibrate_images(load_object(object_file(base / str(spec["object"]))), images)
    return {c.camera.name: c.camera for c in cals}, any(c.mirrored for c in cals)


def locate_session(config: PipelineConfig, *, trial: str | None = None,
                   images: Sequence[Path] = (), calibration: Path | None = None,
                   level_tolerance_m: float = LEVEL_TOLERANCE_M,
                   tilt_tolerance: float = TILT_TOLERANCE) -> tuple[TrackLocation, str]:
    """Locate a session's track from its ``[[track.markers]]``.

    The markers are looked for in a trial's first frames (``trial``: the per-pixel median
    of each camera's first frames, as for calibration recordings; the moving body drops
    out) or in ``images`` (one per camera, named after the camera). Returns the location
    in the user's calibration frame and a one-line description of the source.

    Raises
    ------
    ConfigError
        The config lists no markers, or names no such trial.
    GeometryError
        Too few markers measured (:func:`locate_from_markers`).
    """
    from gaptrack.calibration.calibrate import calibration_image
    from gaptrack.errors import ConfigError
    from gaptrack.session.stages import find_videos

    if not config.track_markers:
        raise ConfigError("the config lists no [[track.markers]]", path=config.path,
                          hint="list the tags on the track surfaces, or give --points")
    if (trial is None) == (not images):
        raise ConfigError("give either a trial or images to find the markers in",
                          hint="--trial NAME (its first frames) or --images FILE ...")
    gap = math.nan
    if trial is not None:
        entry = next((t for t in config.trials if t.name == trial), None)
        if entry is None:
            raise ConfigError(f"the config has no trial {trial!r}", path=config.path,
                              hint="trials: " + ", ".join(t.name for t in config.trials))
        media, _ = find_videos(entry.folder, config.cameras)
        sources = media
        gap, source = entry.gap_length_m, f"the first frames of trial {trial}"
    else:
        sources = {Path(p).stem: Path(p) for p in images}
        source = "images " + ", ".join(str(p) for p in images)
    cameras, mirrored = session_cameras(config, calibration)
    unknown = sorted(set(sources) - set(cameras))
    if unknown:
        raise InputError(f"no calibration for camera(s) {', '.join(unknown)}",
                         hint="name each image after its camera, e.g. dorsal1.png")
    grey = {name: calibration_image(path) for name, path in sources.items()}
    corners = detect_markers(grey, config.track_markers)
    measured = measure_markers(cameras, corners, config.track_markers)
    location = locate_from_markers(measured, config.track_markers,
                                   gap_length_m=gap if math.isfinite(gap) else math.nan,
                                   level_tolerance_m=level_tolerance_m,
                                   tilt_tolerance=tilt_tolerance)
    return (location.reflected() if mirrored else location), source


__all__ = ["EDGE_POINTS", "LEVEL_TOLERANCE_M", "TILT_TOLERANCE", "TrackLocation",
           "detect_markers", "locate_from_markers", "locate_from_points", "locate_session",
           "marker_model", "measure_markers", "read_edge_points", "session_cameras"]
