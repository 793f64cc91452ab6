"""Trial outcome (paper section 2.5) and rejection, plus the template's prediction.

Geometry (track frame): near edge at ``x = 0``, far edge at ``x = L`` (none for a cliff),
surfaces at ``z = 0``, gap floor at ``z = -D``. The body's shape (its point cloud, box or
ellipsoid: :class:`gaptrack.body.RigidBody`) gives its lowest, highest and outermost
points in each frame.

Which frames count. A frame whose body pose has a reprojection RMS above
``max_reproj_rms_px`` is left out (as if untracked); a frame whose pose rests on one
camera (PnP) is *single-camera*. Only *measured* frames, tracked by two or more cameras
within the RMS limit, are evidence for an outcome. Both kinds are counted in the trial
table, in the initial-condition window (the 4 frames before the encounter and the
``omega0`` frames) and in the outcome window (from the encounter to the decision).

An outcome is decided by the first measured frame after the encounter that shows one:

* **traversed**: the CoM is past the far edge and supported by the far surface
  (``com_x >= L`` and ``com_z >= 0``);
* **fell**: a point of the body's shape touches the gap floor
  (``z <= -D + floor_tolerance_m``), or the whole body is below the surface over the gap
  (its highest point ``z < 0`` with ``0 <= com_x <= L``): no support is left. On a cliff
  the head falling below the surface (``head_z < 0``) decides it.

With neither, ``outcome = undecided``: the footage does not show the outcome (the
recording ended, or the tag was lost, before it). Such a trial is rejected, never
counted as a fall.

* **head bridged**: the head reaches the far edge (``head_x >= L``) before it falls below
  surface level (``head_z < 0``), judged on measured frames.
* **grip failure**: head bridged, yet fell.
* **maximal reach** ``max_reach_m``: how far beyond the near edge the head got before it
  fell below surface level (the maximal traversable gap length ``d`` on a cliff); NaN when
  it bridged or when it never fell.

Rejections (``status = "rejected"`` with the reason), checked in this order: recording
starts too close to the gap (fewer than ``min_approach_frames`` frames before the
encounter, too few to judge the approach), hit the side wall (before the encounter, a
body point within ``wall_margin_m`` of a side wall of the track), turned back (the CoM
moved back more than ``turn_back_bl`` body lengths from its furthest point), stopped
(mean speed below ``min_speed_m_s`` over the 20 frames before the encounter, or no
encounter), left the view or lost the tag (a run of more than ``max_missing_frames``
unmeasured frames from 10 frames before the encounter until the decision), initial
conditions on missing frames (more than ``max_missing_ic_frames`` untracked or left-out
frames in the initial-condition window), initial conditions on single-camera poses (more
than ``max_single_camera_frames`` of them there), head hidden (a run of more than
``max_hidden_frames`` frames between the encounter and the decision in which the head
was not measured: a dip below the surface could hide in it), and the outcome undecided.
Limits are in frames (at 500 frames/s, 2 frames are 4 ms): set them for other rates.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from gaptrack.body.model import RigidBody
from gaptrack.errors import ConfigError
from gaptrack.geometry.rotations import euler_to_matrix
from gaptrack.io.tables import TRIAL
from gaptrack.kinematics.series import WINDOW, initial_conditions, moving_mean, raw_series
from gaptrack.kinematics.tail import tail_kinematics
from gaptrack.template.model import max_gap

RULES = "classify-3"
"""Version of the rules below, part of the session cache key of the trial table."""
UNDECIDED = "undecided"
_PRE_ENCOUNTER = 10  # frames before the encounter in the lost-tag window
_LOW_BL, _HIGH_BL = 0.05, 5.0  # plausible gap lengths, in body lengths
_POSE_COLUMNS = ("com_x_m", "com_y_m", "com_z_m", "head_x_m", "head_y_m", "head_z_m",
                 "yaw_deg", "pitch_deg", "roll_deg")


@dataclass(frozen=True)
class ClassifyOptions:
    """Thresholds of the classification (config table ``[classify]``)."""

    floor_tolerance_m: float = 0.002
    wall_margin_m: float = 0.002
    turn_back_bl: float = 0.25
    min_speed_m_s: float = 0.05
    max_missing_frames: int = 10
    max_reproj_rms_px: float = 1.0
    max_single_camera_frames: int = 0
    max_hidden_frames: int = 2
    max_missing_ic_frames: int = 2
    min_approach_frames: int = 20

    @classmethod
    def from_table(cls, table: dict | None) -> ClassifyOptions:
        table = table or {}
        unknown = set(table) - set(asdict(cls()))
        if unknown:
            raise ConfigError(f"unknown classify option(s): {', '.join(sorted(unknown))}")
        return cls(**table)


def gap_length_warning(gap_length_m: float, body_length_m: float) -> str:
    """Warn of a gap length implausible for the body.

    Returns
    -------
    str
        The warning when ``gap_length_m`` is outside 0.05-5 body lengths (typed in body
        lengths or centimetres instead of metres?), else ``""``.
    """
    if not np.isfinite(gap_length_m):
        return ""
    bl = gap_length_m / body_length_m
    if _LOW_BL <= bl <= _HIGH_BL:
        return ""
    return (f"gap_length_m = {gap_length_m:g} is {bl:.3g} body lengths, outside "
            f"{_LOW_BL:g}-{_HIGH_BL:g}: gap lengths are in metres (not body lengths or cm)")


def _longest_run(mask: NDArray[np.bool_]) -> int:
    """Length of the longest run of True in ``mask``."""
    padded = np.r_[False, mask, False].astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    return int((edges[1::2] - edges[::2]).max(initial=0))


def _first(mask: NDArray[np.bool_], start: int) -> int | None:
    """First index >= ``start`` where ``mask`` holds, or None."""
    hits = np.flatnonzero(mask[start:])
    return int(start + hits[0]) if hits.size else None


def _column(body: pd.DataFrame, name: str, default: object) -> NDArray:
    """Column ``name`` of ``body`` with missing values as ``default`` (all ``default``
    when a hand-made table has no such column)."""
    if name not in body:
        return np.full(len(body), default)
    return body[name].fillna(default).to_numpy()


def leave_out_high_rms(body: pd.DataFrame, max_reproj_rms_px: float
                       ) -> tuple[pd.DataFrame, NDArray[np.bool_]]:
    """A copy of a ``body`` table with the poses of frames whose reprojection RMS is above
    ``max_reproj_rms_px`` set to NaN (as if untracked), and the mask of those frames."""
    high_rms = _column(body, "reproj_rms_px", 0.0).astype(float) > max_reproj_rms_px
    body = body.copy()
    body.loc[high_rms, list(_POSE_COLUMNS)] = np.nan
    return body, high_rms


def classify_trial(body: pd.DataFrame, *, trial: str, fps: float, model: RigidBody,
                   gap_length_m: float, gap_depth_m: float, track_width_m: float,
                   options: ClassifyOptions | None = None,
                   individual: str = "", segments: pd.DataFrame | None = None
                   ) -> pd.DataFrame:
    """The one-row ``trial`` table of a reconstructed trial (see the module docstring).

    ``body`` is a ``body`` table; its ``reproj_rms_px`` and ``single_camera`` columns,
    where present, tell which frames are measured. ``segments`` (a ``segments`` table)
    gives the trial its tail columns (:mod:`gaptrack.kinematics.tail`; NaN without
    a tail or its actuation), its frames above ``max_reproj_rms_px`` left out;
    ``max_pitch_near_edge_deg`` is filled for every accepted trial. Raises ConfigError
    for a finite gap without a positive finite ``gap_depth_m`` (the floor test needs it).
    """
    opts = options or ClassifyOptions()
    finite_gap = bool(np.isfinite(gap_length_m))
    if finite_gap and not (np.isfinite(gap_depth_m) and gap_depth_m > 0):
        raise ConfigError(f"a gap of length {gap_length_m:g} m needs its depth: set "
                          "track.gap_depth_m (m) for the floor-contact test")
    b = model.template.length_m
    row = {"trial": trial, "individual": individual or model.name, "status": "ok",
           "reason": "", "gap_length_m": gap_length_m, "gap_length_bl": gap_length_m / b,
           "outcome": UNDECIDED}
    body_in = body
    body, high_rms = leave_out_high_rms(body_in, opts.max_reproj_rms_px)
    raw = raw_series(body, fps)
    tracked = np.isfinite(raw["com_x"]) & np.isfinite(raw["pitch"])
    single = _column(body, "single_camera", False).astype(bool) & tracked
    measured = tracked & ~single
    ic = initial_conditions(body, fps, model.template.hip_height_m)
    if ic is None:
        seen = np.isfinite(raw["head_x"])
        reason = ("left the cameras' view or lost the tag" if not seen.any() or
                  np.nanmax(raw["head_x"]) > -0.05 * b else "stopped before the gap")
        k_e = _first(body_in["head_x_m"].to_numpy(float) >= 0.0, 0)
        posed = np.isfinite(body_in["com_x_m"].to_numpy(float))
        if high_rms.sum() > 0.5 * posed.sum():
            reason = (f"most frames left out for reprojection RMS above "
                      f"{opts.max_reproj_rms_px:g} px (frame offsets or calibration wrong?)")
        elif k_e is not None and high_rms[max(k_e - WINDOW, 0):k_e + 1].any():
            reason = (f"reprojection RMS above {opts.max_reproj_rms_px:g} px in the frames "
                      "before the encounter")
        return _finish(row | {"status": "rejected", "reason": reason})
    k_e = ic.encounter_frame
    row.update({"encounter_frame": k_e, "t_encounter_s": ic.t_encounter_s,
                "speed_m_s": ic.speed, "v0_m_s": ic.v0, "beta0_deg": np.degrees(ic.beta0),
                "omega0_deg_s": np.degrees(ic.omega0), "alpha0_deg": np.degrees(ic.alpha0),
                "theta0_deg": np.degrees(ic.theta0), "gamma0_deg": np.degrees(ic.gamma0),
                "froude": ic.froude,
                "heading_minus_yaw_deg": np.degrees(ic.heading_minus_yaw),
                "up_to_forward": ic.up_to_forward})
    R = euler_to_matrix(raw["yaw"], raw["pitch"], raw["roll"])
    com = np.column_stack([raw["com_x"], body["com_y_m"].to_numpy(float), raw["com_z"]])
    low, high = model.extent(R, com)
    n = len(com)
    after = np.arange(n) >= k_e
    com_x, com_z = raw["com_x"], raw["com_z"]
    head_x, head_z = raw["head_x"], raw["head_z"]
    # the head: bridged or fallen below the surface, on measured frames
    fell_head = measured & (head_z < 0.0)
    reached = measured & (head_x >= gap_length_m) if finite_gap else np.zeros(n, bool)
    k_fall, k_reach = _first(fell_head, k_e), _first(reached, k_e)
    bridged = k_reach is not None and (k_fall is None or k_reach < k_fall)
    # the body: traversed or fell, whichever a measured frame shows first
    over_gap = (com_x >= 0.0) & (com_x <= gap_length_m)
    on_floor = low[:, 2] <= -gap_depth_m + opts.floor_tolerance_m
    events = {"fell": measured & (on_floor | ((high[:, 2] < 0.0) & over_gap)),
              "traversed": measured & (com_x >= gap_length_m) & (com_z >= 0.0)}
    if not finite_gap:
        events = {"fell": events["fell"] | fell_head}
    firsts = {name: _first(mask, k_e) for name, mask in events.items()}
    firsts = {name: k for name, k in firsts.items() if k is not None}
    outcome, k_dec = min(firsts.items(), key=lambda item: item[1]) if firsts else (None, None)
    max_reach = np.nan
    if not bridged and k_fall is not None:
        x1 = head_x[k_fall]
        max_reach = float(x1)
        before_fall = np.flatnonzero(measured[k_e - 1:k_fall] & np.isfinite(head_z[k_e - 1:k_fall]))
        if before_fall.size:  # from the last measured frame above the surface
            k0 = k_e - 1 + int(before_fall[-1])
            x0, z0, z1 = head_x[k0], head_z[k0], head_z[k_fall]
            max_reach = float(x0 + (x1 - x0) * z0 / (z0 - z1))
    end = n - 1 if k_dec is None else k_dec
    head_decided = min(k for k in (k_fall, k_reach, end) if k is not None)
    ic_window = np.zeros(n, bool)
    ic_window[k_e - WINDOW:k_e] = True
    ic_window[k_e:ic.omega_stop] = True
    outcome_window = after & (np.arange(n) <= end)
    d = float(max_gap(model.template, ic.v0, ic.beta0, ic.omega0, ic.theta0)) if (
        ic.v0 > 0 and np.isfinite(ic.omega0)) else float("nan")
    decided = outcome is not None
    row.update({"head_bridged": bool(decided and bridged),
                "traversed": outcome == "traversed",
                "grip_failure": bool(bridged and outcome == "fell"),
                "outcome": outcome or UNDECIDED, "decision_frame": -1 if k_dec is None else k_dec,
                "max_reach_m": max_reach, "max_reach_bl": max_reach / b,
                "template_d_m": d, "template_d_bl": d / b,
                "template_traversed": bool(d > gap_length_m) if finite_gap else False,
                "n_single_camera_ic": int((single & ic_window).sum()),
                "n_high_rms_ic": int((high_rms & ic_window).sum()),
                "n_untracked_ic": int((~tracked & ic_window).sum()),
                "n_single_camera_outcome": int((single & outcome_window).sum()),
                "n_high_rms_outcome": int((high_rms & outcome_window).sum()),
                "n_untracked_outcome": int((~tracked & outcome_window).sum())})
    before = slice(0, k_e)
    lateral = np.nanmax(np.maximum(high[before, 1], -low[before, 1]), initial=0.0)
    furthest = np.fmax.accumulate(np.nan_to_num(com_x[before], nan=-np.inf))
    went_back = np.nanmax(furthest - com_x[before], initial=0.0)
    recent = raw["speed"][max(k_e - 20, 0):k_e]
    lost = _longest_run(~measured[max(k_e - _PRE_ENCOUNTER, 0):end + 1])
    hidden = _longest_run(~(measured & np.isfinite(head_x) & np.isfinite(head_z))
                          [k_e:head_decided + 1])
    n_missing_ic = row["n_untracked_ic"]
    if k_e < opts.min_approach_frames:
        reason = (f"recording starts too close to the gap ({k_e} frames before the "
                  "encounter)")
    elif lateral >= track_width_m / 2 - opts.wall_margin_m:
        reason = "hit the side wall"
    elif went_back > opts.turn_back_bl * b:
        reason = "turned back"
    elif recent.size == 0 or np.nanmean(recent) < opts.min_speed_m_s:
        reason = "stopped before the gap"
    elif lost > opts.max_missing_frames:
        reason = "left the cameras' view or lost the tag"
    elif n_missing_ic > opts.max_missing_ic_frames:
        reason = (f"initial conditions: {n_missing_ic} frames untracked or left out for "
                  "their reprojection RMS")
    elif row["n_single_camera_ic"] > opts.max_single_camera_frames:
        reason = (f"initial conditions rest on single-camera poses "
                  f"({row['n_single_camera_ic']} frames)")
    elif hidden > opts.max_hidden_frames:
        reason = (f"the head was not measured for {hidden} frames between the encounter "
                  "and the outcome")
    elif not decided:
        reason = ("recording ended before the outcome" if measured[-1] else
                  "the tag was lost before the outcome")
    else:
        reason = ""
    # measured like the initial conditions, kept in a rejected trial's row too
    near_edge = moving_mean(np.degrees(raw["pitch"]))[k_e:ic.omega_stop]
    if np.isfinite(near_edge).any():
        row["max_pitch_near_edge_deg"] = float(np.nanmax(near_edge))
    if segments is not None:
        if "reproj_rms_px" in segments:  # left out like the body's poses
            high = segments["reproj_rms_px"].to_numpy(float) > opts.max_reproj_rms_px
            segments = segments.assign(angle_deg=segments["angle_deg"].where(~high))
        tail = tail_kinematics(segments, body, fps, ic.t_encounter_s)
        row.update({"tail_actuation_s": tail.actuation_s,
                    "tail_peak_speed_deg_s": tail.peak_speed_deg_s,
                    "pitch_before_actuation_deg": tail.pitch_before_deg,
                    "pitch_after_actuation_deg": tail.pitch_after_deg})
    if reason:
        row.update(status="rejected", reason=reason)
    return _finish(row)


def _finish(row: dict) -> pd.DataFrame:
    df = pd.DataFrame([row]).reindex(columns=TRIAL.names)
    for col in ("head_bridged", "traversed", "grip_failure", "template_traversed"):
        df[col] = df[col].map(lambda v: v is True)
    for col in ("encounter_frame", "decision_frame"):
        df[col] = df[col].fillna(-1).astype("int64")
    for col in TRIAL.names:
        if col.startswith("n_"):
            df[col] = df[col].fillna(0).astype("int64")
    for col in ("trial", "individual", "status", "reason", "outcome", "condition"):
        df[col] = df[col].astype("string").fillna("")
    return df
