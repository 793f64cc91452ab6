"""Per-frame kinematics and the initial conditions at the gap (paper section 2.5).

Definitions (track frame, SI inside, degrees only in column names):

* Attitude: every rotation has two Euler triples, the principal ``(yaw, pitch, roll)``
  with pitch in [-90, 90] deg (what ``matrix_to_euler`` writes into the body table) and
  ``(yaw + 180, 180 - pitch, roll + 180)``. The first tracked frame keeps the principal
  triple; each later tracked frame takes the triple whose summed squared wrapped
  difference of the three angles to the previous tracked frame's chosen triple is smaller
  (the same branch on a tie), then each angle is unwrapped by 360 deg over the tracked
  frames. Pitch is so continuous through +-90 deg (a body pitching past vertical reaches e.g.
  -120 deg) and yaw and roll do not jump by 180 deg there. A frame with any angle missing
  is untracked (all three NaN); the next tracked frame continues from the last tracked one.
* Velocities are central differences of the per-frame CoM position (``np.gradient``:
  ``(x[k+1] - x[k-1]) / 2 dt``, one-sided at the ends and next to missing frames), pitch
  rate likewise from the continuous pitch. Speed ``v`` is the horizontal CoM speed
  ``hypot(vx, vy)``; the heading is ``atan2(vy, vx)``.
* "All metrics averaged over 4 frames": every series in ``kinematics.parquet`` is a
  4-frame moving mean of the raw per-frame values over frames ``k-2 .. k+1``, i.e. centred
  half a frame before frame ``k``; a window with a missing frame is NaN (gaps are never
  bridged by interpolation). Yaw, roll and heading are averaged as angles (the angle of
  the mean of ``exp(i angle)``) and reported in (-180, 180] deg; pitch is the arithmetic
  mean of the continuous pitch and is reported continuous (it may leave [-90, 90]).
* Gap encounter: the first frame ``k_e`` whose head position ``x`` has reached the near
  edge (``head_x >= 0``). Initial values average the raw values of the 4 frames immediately
  before it (``k_e-4 .. k_e-1``): pitch is the mean of the continuous pitch there, yaw the
  angle mean and roll the mean of the continuous roll wrapped to (-180, 180] deg, and the
  CoM velocity is the mean velocity over those frames, ``(com[k_e-1] - com[k_e-4]) / 3 dt``
  (so that no frame after the encounter enters it). The pitch rate ``omega0`` is the mean
  of the per-frame pitch rate from the head reaching the near edge until the CoM passes it
  (``k_e .. k_c - 1`` with ``k_c`` the first frame with ``com_x >= 0``).
* ``theta0 = |alpha0|`` (angle of incidence, yaw taken as heading as the paper does),
  ``v0 = v cos(theta0)``, Froude number ``Fr = v0 / sqrt(g z_hip)``; also the heading-minus-
  yaw difference and the upward-to-forward speed ratio ``vz / vx`` over the same 4 frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike, NDArray

from gaptrack.io.tables import KINEMATICS
from gaptrack.template.model import G

WINDOW = 4
"""Frames averaged for every metric (the paper's 4-frame average)."""


def gradient(values: NDArray, dt: float) -> NDArray:
    """Central differences (shape (n,) -> (n,)) that never reach across a missing (NaN)
    frame: one-sided beside one, NaN on it and on an isolated frame."""
    values = np.asarray(values, dtype=float)
    ok = np.isfinite(values)
    prev_ok = np.r_[False, ok[:-1]] & ok
    next_ok = np.r_[ok[1:], False] & ok
    lo = np.where(prev_ok, np.roll(values, 1), values)
    hi = np.where(next_ok, np.roll(values, -1), values)
    span = (prev_ok.astype(int) + next_ok.astype(int)) * dt
    with np.errstate(divide="ignore", invalid="ignore"):
        out = (hi - lo) / span
    out[~ok | (span == 0)] = np.nan
    return out


def _wrap(angles: ArrayLike) -> NDArray:
    """Angles (radians) wrapped to (-pi, pi]; values already there are returned exactly."""
    angles = np.asarray(angles, dtype=float)
    out = angles - 2 * np.pi * np.round(angles / (2 * np.pi))
    return np.where(out <= -np.pi, out + 2 * np.pi, out)


def continuous_attitude(yaw: NDArray, pitch: NDArray, roll: NDArray
                        ) -> tuple[NDArray, NDArray, NDArray]:
    """Euler angles (radians) continuous over the tracked frames (module docstring).

    Parameters
    ----------
    yaw, pitch, roll : ndarray, shape (n,)
        Per-frame angles, any branch; a frame with a NaN angle is untracked.

    Returns
    -------
    yaw, pitch, roll : ndarray, shape (n,)
        Per tracked frame the triple, out of ``(yaw, pitch, roll)`` and
        ``(yaw + pi, pi - pitch, roll + pi)``, continuous with the previous tracked frame,
        unwrapped by 2 pi; NaN on untracked frames. The first tracked frame keeps its
        triple, so a triple already continuous comes back unchanged, bit for bit.
    """
    angles = np.array([yaw, pitch, roll], dtype=float)
    tracked = np.isfinite(angles).all(axis=0)
    a, b, g = angles[:, tracked]
    # Switching branch between two frames costs the same from either branch of the
    # previous frame, so whether to switch depends only on the two given triples.
    same = _wrap(np.diff(a)) ** 2 + _wrap(np.diff(b)) ** 2 + _wrap(np.diff(g)) ** 2
    switch = (_wrap(np.diff(a) + np.pi) ** 2 + _wrap(np.pi - b[1:] - b[:-1]) ** 2
              + _wrap(np.diff(g) + np.pi) ** 2)
    other = np.zeros(len(a), dtype=bool)
    other[1:] = np.cumsum(switch < same) % 2 == 1
    chosen = (a + np.pi * other, np.where(other, np.pi - b, b), g + np.pi * other)
    out = np.full_like(angles, np.nan)
    for row, values in zip(out, chosen, strict=True):
        row[tracked] = np.unwrap(values)
    return out[0], out[1], out[2]


def moving_mean(values: NDArray, window: int = WINDOW) -> NDArray:
    """Mean over frames ``k - window/2 .. k + window/2 - 1`` (shape (n,) -> (n,)); NaN if
    any of them is missing (or out of range)."""
    values = np.asarray(values, dtype=float)
    out = np.full(len(values), np.nan)
    if len(values) >= window:
        half = window // 2
        means = np.lib.stride_tricks.sliding_window_view(values, window).mean(axis=1)
        out[half: half + len(means)] = means
    return out


def _angle_moving_mean(angles: NDArray, window: int = WINDOW) -> NDArray:
    """:func:`moving_mean` of angles (radians): the angle of the mean of ``exp(i angle)``,
    in (-pi, pi]."""
    return _wrap(np.arctan2(moving_mean(np.sin(angles), window),
                            moving_mean(np.cos(angles), window)))


def raw_series(body: pd.DataFrame, fps: float) -> dict[str, NDArray]:
    """Unsmoothed per-frame quantities from a ``body`` table (one row per frame).

    Yaw, pitch and roll (radians) are the continuous attitude of
    :func:`continuous_attitude`; the heading is in (-pi, pi].
    """
    dt = 1.0 / fps
    com = body[["com_x_m", "com_y_m", "com_z_m"]].to_numpy(dtype=float)
    vx, vy, vz = (gradient(com[:, k], dt) for k in range(3))
    yaw, pitch, roll = continuous_attitude(
        *np.radians(body[["yaw_deg", "pitch_deg", "roll_deg"]].to_numpy(dtype=float).T))
    return {"vx": vx, "vy": vy, "vz": vz, "speed": np.hypot(vx, vy),
            "heading": np.arctan2(vy, vx), "pitch": pitch, "omega": gradient(pitch, dt),
            "yaw": yaw, "roll": roll, "com_x": com[:, 0], "com_z": com[:, 2],
            "head_x": body["head_x_m"].to_numpy(dtype=float),
            "head_z": body["head_z_m"].to_numpy(dtype=float)}


def kinematics(body: pd.DataFrame, fps: float) -> pd.DataFrame:
    """The ``kinematics`` table: 4-frame averaged series per frame (module docstring)."""
    raw = raw_series(body, fps)
    angles = {"yaw_deg": "yaw", "roll_deg": "roll", "heading_deg": "heading"}
    cols = {name: np.degrees(_angle_moving_mean(raw[key])) for name, key in angles.items()}
    cols |= {
        "frame": body["frame"].to_numpy(), "time_s": body["time_s"].to_numpy(),
        "speed_m_s": moving_mean(raw["speed"]), "vertical_speed_m_s": moving_mean(raw["vz"]),
        "pitch_deg": moving_mean(np.degrees(raw["pitch"])),
        "pitch_rate_deg_s": moving_mean(np.degrees(raw["omega"])),
    }
    for name in ("com_x", "com_z", "head_x", "head_z"):
        cols[f"{name}_m"] = moving_mean(raw[name])
    return pd.DataFrame(cols)[KINEMATICS.names]


@dataclass(frozen=True)
class InitialConditions:
    """State at the gap encounter (SI units, radians); NaN where not measurable."""

    encounter_frame: int
    t_encounter_s: float
    speed: float
    v0: float
    beta0: float
    omega0: float
    alpha0: float
    theta0: float
    gamma0: float
    froude: float
    heading_minus_yaw: float
    up_to_forward: float
    n_omega_frames: int
    omega_stop: int
    """The frame after the last ``omega0`` frame (``k_e .. omega_stop - 1``)."""


def initial_conditions(body: pd.DataFrame, fps: float, hip_height_m: float
                       ) -> InitialConditions | None:
    """Initial conditions at the gap (module docstring), or None if the head never
    reaches the near edge with 4 tracked frames before it."""
    raw = raw_series(body, fps)
    head_x, com_x = raw["head_x"], raw["com_x"]
    reached = np.flatnonzero(np.nan_to_num(head_x, nan=-np.inf) >= 0.0)
    if reached.size == 0 or reached[0] < WINDOW:
        return None
    k_e = int(reached[0])
    window = slice(k_e - WINDOW, k_e)
    if not np.isfinite(head_x[window]).all():
        return None

    def mean(key: str) -> float:
        return float(np.mean(raw[key][window]))

    com = body[["com_x_m", "com_y_m", "com_z_m"]].to_numpy(dtype=float)
    vx, vy, vz = (com[k_e - 1] - com[k_e - WINDOW]) * fps / (WINDOW - 1)

    passed = np.flatnonzero(np.nan_to_num(com_x, nan=-np.inf) >= 0.0)
    k_c = int(passed[passed >= k_e][0]) if np.any(passed >= k_e) else len(com_x)
    omega_stop = max(k_c, k_e + 1)
    omega = raw["omega"][k_e:omega_stop]
    omega = omega[np.isfinite(omega)]
    alpha0 = float(np.angle(np.mean(np.exp(1j * raw["yaw"][window]))))
    theta0 = abs(alpha0)
    speed = float(np.hypot(vx, vy))
    v0 = speed * np.cos(theta0)
    heading = float(np.arctan2(vy, vx))
    t_prev, t_next = body["time_s"].iloc[k_e - 1], body["time_s"].iloc[k_e]
    x_prev, x_next = head_x[k_e - 1], head_x[k_e]
    t_enc = float(t_prev + (t_next - t_prev) * (-x_prev) / (x_next - x_prev)
                  if x_next != x_prev else t_next)
    return InitialConditions(
        k_e, t_enc, speed, float(v0), mean("pitch"),
        float(omega.mean()) if omega.size else float("nan"), alpha0, theta0,
        float(_wrap(mean("roll"))),
        float(v0 / np.sqrt(G * hip_height_m)),
        float(np.angle(np.exp(1j * (heading - alpha0)))),
        float(vz / vx), int(omega.size), omega_stop)
