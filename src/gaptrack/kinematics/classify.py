"""Trial outcome (paper section 2.5) and rejection, plus the template's prediction.

Geometry (track frame): near edge at ``x = 0``, far edge at ``x = L`` (none for a cliff),
surfaces at ``z = 0``, gap floor at ``z = -D``.

* **head bridged**: the head reaches the far edge (``head_x >= L``) before it falls below
  surface level (``head_z < 0`` after the encounter).
* **traversed**: the CoM reaches the far side (``com_x >= L``) and the body never touched
  the gap floor.
* **fell**: any point of the body's shape (its point cloud or box; else CoM and head)
  touches the gap floor (``z <= -D + floor_tolerance_m``), or the trial ends with the CoM
  over the gap below the surface, or the CoM never reaches the far side.
* **grip failure**: head bridged, yet fell.
* **maximal reach** ``max_reach_m``: how far beyond the near edge the head got before it
  fell below surface level (the maximal traversable gap length ``d`` on a cliff); NaN when
  it bridged.

Rejections (``status = "rejected"`` with the reason), before the encounter unless said:
hit the side wall (a body point within ``wall_margin_m`` of a side wall), turned back
(the CoM moved back more than ``turn_back_bl`` body lengths from its furthest point),
stopped (mean speed below ``min_speed_m_s`` over the 20 frames before the encounter, or
no encounter), left the view or lost the tag (a run of more than ``max_missing_frames``
untracked frames from 10 frames before the encounter until the outcome is decided).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import pandas as pd

from gaptrack.body.model import RigidBody
from gaptrack.geometry.rotations import euler_to_matrix
from gaptrack.io.tables import TRIAL
from gaptrack.kinematics.series import initial_conditions, raw_series
from gaptrack.template.model import max_gap


@dataclass(frozen=True)
class ClassifyOptions:
    """Thresholds of the classification (config table ``[classify]``)."""

    floor_tolerance_m: float = 0.002
    wall_margin_m: float = 0.0
    turn_back_bl: float = 0.25
    min_speed_m_s: float = 0.05
    max_missing_frames: int = 10

    @classmethod
    def from_table(cls, table: dict | None) -> ClassifyOptions:
        from gaptrack.errors import ConfigError

        table = table or {}
        unknown = set(table) - set(asdict(cls()))
        if unknown:
            raise ConfigError(f"unknown classify option(s): {', '.join(sorted(unknown))}")
        return cls(**table)


def _longest_nan_run(mask: np.ndarray) -> int:
    best = run = 0
    for missing in mask:
        run = run + 1 if missing else 0
        best = max(best, run)
    return best


def _body_points(body: pd.DataFrame, model: RigidBody) -> np.ndarray:
    """World positions (frames, points, 3) of the body's shape points."""
    R = euler_to_matrix(*np.radians(body[["yaw_deg", "pitch_deg", "roll_deg"]]
                                    .to_numpy(dtype=float).T))
    com = body[["com_x_m", "com_y_m", "com_z_m"]].to_numpy(dtype=float)
    return com[:, None, :] + np.einsum("fij,pj->fpi", R, model.lowest_points())


def classify_trial(body: pd.DataFrame, *, trial: str, fps: float, model: RigidBody,
                   gap_length_m: float, gap_depth_m: float, track_width_m: float,
                   options: ClassifyOptions | None = None,
                   individual: str = "") -> pd.DataFrame:
    """The one-row ``trial`` table of a reconstructed trial (see the module docstring)."""
    opts = options or ClassifyOptions()
    b = model.template.length_m
    row = {"trial": trial, "individual": individual or model.name, "status": "ok",
           "reason": "", "gap_length_m": gap_length_m}
    ic = initial_conditions(body, fps, model.template.hip_height_m)
    raw = raw_series(body, fps)
    missing = ~np.isfinite(raw["com_x"])
    if ic is None:
        seen = np.isfinite(raw["head_x"])
        reason = ("left the cameras' view or lost the tag" if not seen.any() or
                  np.nanmax(raw["head_x"]) > -0.05 * b else "stopped before the gap")
        return _finish(row | {"status": "rejected", "reason": reason})
    k_e = ic.encounter_frame
    row.update({"encounter_frame": k_e, "t_encounter_s": ic.t_encounter_s,
                "speed_m_s": ic.speed, "v0_m_s": ic.v0, "beta0_deg": np.degrees(ic.beta0),
                "omega0_deg_s": np.degrees(ic.omega0), "alpha0_deg": np.degrees(ic.alpha0),
                "theta0_deg": np.degrees(ic.theta0), "gamma0_deg": np.degrees(ic.gamma0),
                "froude": ic.froude,
                "heading_minus_yaw_deg": np.degrees(ic.heading_minus_yaw),
                "up_to_forward": ic.up_to_forward})
    points = _body_points(body, model)
    before = slice(0, k_e)
    lateral = np.nanmax(np.abs(points[before, :, 1]), initial=0.0)
    com_x = raw["com_x"]
    furthest = np.fmax.accumulate(np.nan_to_num(com_x[before], nan=-np.inf))
    went_back = np.nanmax(furthest - com_x[before], initial=0.0)
    recent = raw["speed"][max(k_e - 20, 0):k_e]
    # outcome
    head_x, head_z = raw["head_x"], raw["head_z"]
    after = np.arange(len(head_x)) >= k_e
    below = np.flatnonzero(after & (np.nan_to_num(head_z, nan=np.inf) < 0.0))
    k_fall = int(below[0]) if below.size else None
    finite_gap = np.isfinite(gap_length_m)
    reach = np.flatnonzero(after & (np.nan_to_num(head_x, nan=-np.inf) >= gap_length_m)) \
        if finite_gap else np.array([], dtype=int)
    k_reach = int(reach[0]) if reach.size else None
    bridged = k_reach is not None and (k_fall is None or k_reach < k_fall)
    floor_hit = np.nanmin(points[k_e:, :, 2], initial=np.inf) <= -gap_depth_m + \
        opts.floor_tolerance_m
    crossed = finite_gap and bool(np.any(np.nan_to_num(com_x, nan=-np.inf) >= gap_length_m))
    last = np.flatnonzero(~missing)[-1]
    in_gap_at_end = 0 < com_x[last] < (gap_length_m if finite_gap else np.inf) and \
        raw["com_z"][last] < 0
    traversed = crossed and not floor_hit and not in_gap_at_end
    max_reach = np.nan
    if not bridged and k_fall is not None:
        x0, x1, z0, z1 = head_x[k_fall - 1], head_x[k_fall], head_z[k_fall - 1], head_z[k_fall]
        max_reach = float(x0 + (x1 - x0) * z0 / (z0 - z1)) if np.isfinite(z0) else float(x1)
    decided = k_reach if bridged else (k_fall if k_fall is not None else len(head_x) - 1)
    window = missing[max(k_e - 10, 0): (decided or k_e) + 1]
    d = float(max_gap(model.template, ic.v0, ic.beta0, ic.omega0 if np.isfinite(ic.omega0)
                      else 0.0, ic.theta0)) if ic.v0 > 0 else float("nan")
    row.update({"head_bridged": bool(bridged), "traversed": bool(traversed),
                "grip_failure": bool(bridged and not traversed),
                "outcome": "traversed" if traversed else "fell",
                "max_reach_m": max_reach, "max_reach_bl": max_reach / b,
                "template_d_m": d, "template_d_bl": d / b,
                "template_traversed": bool(d > gap_length_m) if finite_gap else False})
    if lateral >= track_width_m / 2 - opts.wall_margin_m:
        row.update(status="rejected", reason="hit the side wall")
    elif went_back > opts.turn_back_bl * b:
        row.update(status="rejected", reason="turned back")
    elif recent.size == 0 or np.nanmean(recent) < opts.min_speed_m_s:
        row.update(status="rejected", reason="stopped before the gap")
    elif _longest_nan_run(window) > opts.max_missing_frames:
        row.update(status="rejected", reason="left the cameras' view or lost the tag")
    elif not finite_gap and k_fall is None:
        row.update(status="rejected", reason="the head never fell below the surface on the "
                                             "cliff (trial too short?)")
    return _finish(row)


def _finish(row: dict) -> pd.DataFrame:
    df = pd.DataFrame([row]).reindex(columns=TRIAL.names)
    for col in ("head_bridged", "traversed", "grip_failure", "template_traversed"):
        df[col] = df[col].map(lambda v: v is True)
    df["encounter_frame"] = df["encounter_frame"].fillna(-1).astype("int64")
    for col in ("trial", "individual", "status", "reason", "outcome"):
        df[col] = df[col].astype("string").fillna("")
    return df
