"""Every Parquet table of gaptrack, defined once: columns, dtypes, units.

``docs/formats.md`` is generated from these definitions (``python -m gaptrack.io.tables``)
and a test keeps the two in step. Readers validate what they read and report every
problem at once, naming the file and the columns.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from gaptrack import __version__
from gaptrack.errors import InputError, SchemaError
from gaptrack.io.atomic import atomic_path

_DTYPES = {"int64": pa.int64(), "float64": pa.float64(), "string": pa.string(), "bool": pa.bool_()}


@dataclass(frozen=True)
class Column:
    """One column: name, dtype (int64, float64, string, bool), unit and meaning."""

    name: str
    dtype: str
    unit: str
    description: str


@dataclass(frozen=True)
class TableSchema:
    """A named table: its columns in order and what one row is. ``implied`` gives the
    columns added in later versions with the value every older table implies (a file
    written before them is read with that value)."""

    name: str
    row: str
    columns: tuple[Column, ...]
    implied: tuple[tuple[str, object], ...] = ()

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.columns]

    def arrow_schema(self) -> pa.Schema:
        fields = [pa.field(c.name, _DTYPES[c.dtype]) for c in self.columns]
        return pa.schema(fields, metadata={"gaptrack.table": self.name,
                                           "gaptrack.version": __version__})

    def problems(self, names: Sequence[str], types: dict[str, pa.DataType]) -> list[str]:
        """Every mismatch between a table's columns/types and this schema."""
        found = []
        for col in self.columns:
            if col.name not in names:
                if col.name in dict(self.implied):
                    continue
                found.append(f"missing column {col.name!r} ({col.dtype}, {col.unit})")
                continue
            have = types[col.name]
            want = _DTYPES[col.dtype]
            compatible = have == want or (
                col.dtype == "float64" and pa.types.is_integer(have)
            ) or (col.dtype == "string" and pa.types.is_large_string(have))
            if not compatible:
                found.append(f"column {col.name!r} has type {have}, expected {col.dtype}")
        return found


def _cols(spec: str) -> tuple[Column, ...]:
    """Parse ``name dtype unit | description`` lines (one per column)."""
    out = []
    for line in spec.strip().splitlines():
        if not line.strip():
            continue
        head, _, desc = line.partition("|")
        name, dtype, unit = head.split()
        out.append(Column(name, dtype, unit, desc.strip()))
    return tuple(out)


def _corner_cols(prefix: str = "") -> str:
    lines = [f"{prefix}u{i} float64 px | corner {i} column (origin top-left, pixel centres "
             f"at integers)\n{prefix}v{i} float64 px | corner {i} row" for i in range(4)]
    return "\n".join(lines)


_CAMERA_COLS = """
camera string - | camera name
width int64 px | image width
height int64 px | image height
fx float64 px | focal length along u
fy float64 px | focal length along v
cx float64 px | principal point u
cy float64 px | principal point v
skew float64 px | K[0, 1]
k1 float64 - | radial distortion (OpenCV/Bouguet model)
k2 float64 - | radial distortion
p1 float64 - | tangential distortion
p2 float64 - | tangential distortion
k3 float64 - | radial distortion
""" + "\n".join(
    f"r{i}{j} float64 - | world-to-camera rotation R[{i - 1}, {j - 1}]"
    for i in (1, 2, 3)
    for j in (1, 2, 3)
) + """
tx float64 m | world-to-camera translation t[0]
ty float64 m | world-to-camera translation t[1]
tz float64 m | world-to-camera translation t[2]
"""

CAMERAS = TableSchema("cameras", "camera", _cols(_CAMERA_COLS))

CALIBRATION = TableSchema("calibration", "calibrated camera", _cols(_CAMERA_COLS + "\n".join(
    f"L{k} float64 - | DLT coefficient L{k} (gaptrack pixels: top-left origin; object frame)"
    for k in range(1, 12)) + """
centre_x_m float64 m | camera centre x (calibration frame)
centre_y_m float64 m | camera centre y
centre_z_m float64 m | camera centre z
n_points int64 - | points in the final fit
n_outliers int64 - | points flagged as misclicked or misdetected and left out
rmse_px float64 px | RMS reprojection error over both coordinates (DLTdv/easyWand definition)
condition_number float64 - | condition number of the normalised linear DLT system
source string - | images (tagged object) or points (digitised)
mirrored bool - | left-handed object frame: the camera model (r11..tz) maps its reflection y -> -y
"""), implied=(("mirrored", False),))  # gaptrack refused mirrored frames before the column

DETECTIONS = TableSchema("detections", "tag detected in one frame of one camera", _cols(
    """
source string - | image or video file the frame came from
camera string - | camera name
frame int64 - | frame index in the source (0-based)
tag_id int64 - | BEEtag ID
""" + _corner_cols() + """
uc float64 px | tag centre column (intersection of the diagonals)
vc float64 px | tag centre row
hamming int64 bits | bit errors corrected when decoding
quality float64 - | detection quality score in [0, 1]
"""))

_BODY_POSE_COLS = """
com_x_m float64 m | centre of mass x (track frame)
com_y_m float64 m | centre of mass y
com_z_m float64 m | centre of mass z
head_x_m float64 m | head (anterior end) x
head_y_m float64 m | head y
head_z_m float64 m | head z
yaw_deg float64 deg | body yaw alpha
pitch_deg float64 deg | body pitch beta (nose up positive)
roll_deg float64 deg | body roll gamma
"""

_SD_COLS = """
sd_x_mm float64 mm | standard deviation of x (covariance of the pose fit)
sd_y_mm float64 mm | standard deviation of y
sd_z_mm float64 mm | standard deviation of z
sd_yaw_deg float64 deg | standard deviation of yaw
sd_pitch_deg float64 deg | standard deviation of pitch
sd_roll_deg float64 deg | standard deviation of roll
single_camera bool - | the pose rests on one camera (PnP): depth is weakly determined
"""

POSES = TableSchema("poses", "tag in one trial frame (NaN where no camera saw it)", _cols("""
frame int64 - | trial frame (0-based, after per-camera frame offsets)
time_s float64 s | frame / fps
tag_id int64 - | BEEtag ID
x_m float64 m | tag centre x (track frame)
y_m float64 m | tag centre y
z_m float64 m | tag centre z
yaw_deg float64 deg | tag yaw alpha (z-y'-x'' Euler angles, docs/conventions.md)
pitch_deg float64 deg | tag pitch beta (nose up positive)
roll_deg float64 deg | tag roll gamma
n_cameras int64 - | cameras whose corners were used (0: not seen)
reproj_rms_px float64 px | RMS reprojection error of the corners
""" + _SD_COLS))

BODY = TableSchema("body", "trial frame of the body (NaN where no tag was seen)", _cols("""
frame int64 - | trial frame
time_s float64 s | frame / fps
""" + _BODY_POSE_COLS + """n_tags int64 - | body tags seen in this frame
n_tags_dropped int64 - | seen tags left out of the fit: their corners disagreed with the other tags
n_cameras int64 - | cameras that saw the body tags fitted (0: no pose)
reproj_rms_px float64 px | RMS reprojection error of the body-tag corners fitted
""" + _SD_COLS.replace("of x (", "of the CoM x (")))

KINEMATICS = TableSchema("kinematics", "trial frame, 4-frame averaged (docs/kinematics.md)",
                         _cols("""
frame int64 - | trial frame
time_s float64 s | frame / fps
speed_m_s float64 m/s | horizontal CoM speed v
vertical_speed_m_s float64 m/s | vertical CoM speed
pitch_deg float64 deg | body pitch beta (nose up positive)
pitch_rate_deg_s float64 deg/s | pitch angular velocity omega
yaw_deg float64 deg | body yaw alpha
roll_deg float64 deg | body roll gamma
heading_deg float64 deg | direction of the horizontal CoM velocity
com_x_m float64 m | CoM forward position x
com_z_m float64 m | CoM height
head_x_m float64 m | head forward position x
head_z_m float64 m | head height
"""))

TRIAL = TableSchema("trial", "trial (a session table concatenates them)", _cols("""
trial string - | trial name
individual string - | animal or robot that ran the trial (statistics average per individual)
status string - | ok or rejected
reason string - | why a trial was rejected
gap_length_m float64 m | gap length L (inf for a cliff)
encounter_frame int64 - | first frame with the head at the near edge (-1: none)
t_encounter_s float64 s | interpolated time the head reached the near edge
speed_m_s float64 m/s | horizontal CoM speed v over the 4 frames before the encounter
v0_m_s float64 m/s | approach speed v cos(theta0)
beta0_deg float64 deg | initial pitch
omega0_deg_s float64 deg/s | initial pitch rate (head at the edge until the CoM passes it)
alpha0_deg float64 deg | initial yaw
theta0_deg float64 deg | angle of incidence |alpha0|
gamma0_deg float64 deg | initial roll
froude float64 - | Froude number v0 / sqrt(g z_hip)
heading_minus_yaw_deg float64 deg | velocity heading minus body yaw before the encounter
up_to_forward float64 - | upward-to-forward CoM speed ratio before the encounter
head_bridged bool - | head reached the far edge before falling below the surface (measured frames)
traversed bool - | outcome is traversed
grip_failure bool - | head bridged but the body fell
outcome string - | traversed, fell or undecided (the footage does not show it: rejected)
decision_frame int64 - | first measured frame showing the outcome (-1: undecided)
n_single_camera_ic int64 - | single-camera frames in the initial-condition window
n_high_rms_ic int64 - | frames left out for reprojection RMS in the initial-condition window
n_untracked_ic int64 - | untracked or left-out frames in the initial-condition window
n_single_camera_outcome int64 - | single-camera frames from the encounter to the decision
n_high_rms_outcome int64 - | frames left out for RMS from the encounter to the decision
n_untracked_outcome int64 - | untracked or left-out frames from the encounter to the decision
max_reach_m float64 m | head reach past the near edge before it fell below the surface
max_reach_bl float64 BL | max_reach_m in body lengths
template_d_m float64 m | template's maximal traversable gap length for the same start
template_d_bl float64 BL | template_d_m in body lengths
template_traversed bool - | the template predicts traversal (d > L)
condition string - | experimental condition of the trial (trials table; e.g. tail on / tail off)
gap_length_bl float64 BL | gap_length_m in the body lengths of the trial's individual
tail_actuation_s float64 s | tail actuation onset minus t_encounter_s (NaN: no tail or none)
tail_peak_speed_deg_s float64 deg/s | peak tail angular speed relative to the body
pitch_before_actuation_deg float64 deg | body pitch just before the tail actuation
pitch_after_actuation_deg float64 deg | body pitch just after the tail's swing ends
max_pitch_near_edge_deg float64 deg | maximal body pitch from the encounter until the CoM passes
"""), implied=(("condition", ""), ("gap_length_bl", float("nan")),
               ("tail_actuation_s", float("nan")),
               ("tail_peak_speed_deg_s", float("nan")),
               ("pitch_before_actuation_deg", float("nan")),
               ("pitch_after_actuation_deg", float("nan")),
               ("max_pitch_near_edge_deg", float("nan"))))

SEGMENTS = TableSchema("segments", "hinged body segment (e.g. the tail) in one trial frame (NaN "
                       "where it was not posed)", _cols("""
frame int64 - | trial frame
time_s float64 s | frame / fps
segment string - | segment name (``[[body.segments]]`` name, e.g. tail)
angle_deg float64 deg | rotation about the body's y axis from the zero pose (+: lifts a tail)
lateral_deg float64 deg | rotation about the body's z axis (free hinges; 0: sagittal)
twist_deg float64 deg | rotation about the segment's own x axis (free hinges; 0: sagittal)
angular_velocity_deg_s float64 deg/s | d(angle_deg)/dt, 4-frame averaged like docs/kinematics.md
n_tags int64 - | segment tags seen in this frame
n_cameras int64 - | cameras that saw the segment tags fitted (0: no pose)
reproj_rms_px float64 px | RMS reprojection error of the segment-tag corners fitted
sd_angle_deg float64 deg | standard deviation of angle_deg (covariance of the fit, body pose held)
"""))

SESSION = TableSchema("session", "trial of a session run (OUT/session.parquet)", _cols("""
trial string - | trial name
status string - | ok, rejected (by the trial classification) or error
reason string - | why the trial was rejected or failed (one line)
outcome string - | traversed or fell (accepted trials with a gap length)
stages_run string - | stages computed in this run, comma-separated (detect, poses, ...)
stages_cached string - | stages found up to date and skipped, comma-separated
seconds float64 s | wall time of the trial in this run
n_frames int64 - | trial frames reconstructed (0: the trial failed before its poses)
warnings string - | what the trial could not do fully, separated by "; "
"""))

TRUTH_TRIAL = TableSchema("truth_trial", "simulated trial (studio ground truth)", _cols("""
trial string - | trial name
preset string - | studio preset (animal, robot)
fps float64 Hz | frame rate
n_frames int64 - | frames per camera video
gap_length_m float64 m | gap length L (inf for a cliff)
gap_depth_m float64 m | gap depth D
body_length_m float64 m | body length b
hip_height_m float64 m | hinge height z_hip of the template
t_encounter_s float64 s | time the head reaches the near edge
speed_m_s float64 m/s | speed along the heading during the approach
v0_m_s float64 m/s | approach speed perpendicular to the gap at encounter
beta0_deg float64 deg | body pitch at encounter (nose up positive)
omega0_deg_s float64 deg/s | pitch rate at encounter
theta0_deg float64 deg | angle of incidence |yaw| at encounter
head_bridged bool - | the head reached the far edge above surface level
traversed bool - | the CoM reached the far side
outcome string - | traversed, fell, or undecided (the frames end before the outcome shows)
max_reach_m float64 m | how far past the near edge the head got above the surface (NaN: bridged)
tail_actuation_s float64 s | tail actuation onset minus t_encounter_s (NaN: no tail or not actuated)
tail_peak_speed_deg_s float64 deg/s | peak tail angular speed relative to the body
"""), implied=(("tail_actuation_s", float("nan")), ("tail_peak_speed_deg_s", float("nan"))))

TRUTH_SEGMENTS = TableSchema("truth_segments", "simulated body segment in one frame", _cols("""
frame int64 - | frame index
time_s float64 s | time of the frame (mid-exposure)
segment string - | segment name
angle_deg float64 deg | rotation about the body's y axis (as in the segments table)
angular_velocity_deg_s float64 deg/s | exact d(angle_deg)/dt
"""))

TRUTH_BODY = TableSchema("truth_body", "frame of the simulated body (track frame)", _cols("""
frame int64 - | frame index
time_s float64 s | time of the frame (mid-exposure)
""" + _BODY_POSE_COLS + """qw float64 - | body-to-world rotation quaternion (scalar first)
qx float64 - | quaternion x
qy float64 - | quaternion y
qz float64 - | quaternion z
phase string - | approach, support-loss, free-fall, recovered or landed
"""))

TRUTH_TAGS = TableSchema("truth_tags", "tag in one frame (world = track frame)", _cols("""
frame int64 - | frame index
tag_id int64 - | BEEtag ID
size_m float64 m | side of the outer black square
x_m float64 m | tag centre x
y_m float64 m | tag centre y
z_m float64 m | tag centre z
qw float64 - | tag-to-world rotation quaternion (scalar first)
qx float64 - | quaternion x
qy float64 - | quaternion y
qz float64 - | quaternion z
"""))

TRUTH_CORNERS = TableSchema("truth_corners", "tag projected into one camera in one frame", _cols(
    """
camera string - | camera name
frame int64 - | frame index
tag_id int64 - | BEEtag ID
""" + _corner_cols() + """
uc float64 px | projected tag centre column
vc float64 px | projected tag centre row
visible bool - | all corners inside the image, printed face toward the camera, not occluded
"""))

TABLES: dict[str, TableSchema] = {
    s.name: s
    for s in (CAMERAS, CALIBRATION, DETECTIONS, POSES, BODY, SEGMENTS, KINEMATICS, TRIAL,
              SESSION, TRUTH_TRIAL, TRUTH_BODY, TRUTH_SEGMENTS, TRUTH_TAGS, TRUTH_CORNERS)
}


def write_table(df: pd.DataFrame, path: str | Path, schema: TableSchema, *,
                force: bool = True) -> Path:
    """Validate ``df`` against ``schema`` and write it as Parquet, atomically.

    Extra columns are kept after the schema's columns. Raises SchemaError listing every
    problem if a column is missing or has the wrong type.
    """
    try:
        table = pa.Table.from_pandas(df, preserve_index=False)
    except (pa.ArrowInvalid, pa.ArrowTypeError) as err:
        raise SchemaError(f"cannot convert to table {schema.name!r}: {err}", path=path) from err
    _raise_problems(schema, table.schema, path)
    extra = [n for n in table.column_names if n not in schema.names]
    table = table.select(schema.names + extra)
    target = pa.schema(list(schema.arrow_schema()) + [table.schema.field(n) for n in extra],
                       metadata=schema.arrow_schema().metadata)
    table = table.cast(target)
    with atomic_path(path, force=force) as tmp:
        pq.write_table(table, tmp)
    return Path(path)


def read_table(path: str | Path, schema: TableSchema) -> pd.DataFrame:
    """Read a Parquet table and check it against ``schema`` (all problems at once)."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"no such {schema.name} table", path=path)
    try:
        table = pq.read_table(path)
    except (pa.ArrowInvalid, OSError) as err:
        raise InputError(f"not a readable Parquet file ({err})", path=path) from err
    _raise_problems(schema, table.schema, path)
    frame = table.to_pandas()
    for name, value in schema.implied:
        if name not in frame:
            frame[name] = value
    return frame


def _raise_problems(schema: TableSchema, arrow: pa.Schema, path) -> None:
    types = {f.name: f.type for f in arrow}
    problems = schema.problems(arrow.names, types)
    if problems:
        raise SchemaError(
            f"not a valid {schema.name} table: " + "; ".join(problems),
            path=path,
            hint="see docs/formats.md for the columns each table needs",
        )


def to_markdown() -> str:
    """The body of docs/formats.md: one section and column table per schema."""
    parts = []
    for schema in TABLES.values():
        parts.append(f"## `{schema.name}`\n\nOne row per {schema.row}.\n")
        parts.append("| column | dtype | unit | meaning |\n|---|---|---|---|")
        implied = dict(schema.implied)
        parts.extend(f"| `{c.name}` | {c.dtype} | {c.unit} | {c.description}"
                     + (f" (tables written before this column: read as {implied[c.name]})"
                        if c.name in implied else "") + " |"
                     for c in schema.columns)
        parts.append("")
    return "\n".join(parts)


def float_columns(df: pd.DataFrame, names: Sequence[str]) -> np.ndarray:
    """Columns as one float64 array of shape (rows, len(names))."""
    return df[list(names)].to_numpy(dtype=np.float64)


if __name__ == "__main__":
    print(to_markdown())
