"""Tail kinematics of a trial: actuation onset, peak speed, body pitch around the swing.

The tail is the hinged segment named ``"tail"`` of a ``segments`` table (``angle_deg``:
rotation about the body's +y axis, positive lifts a backward-pointing tail). Every time
is on the trial's time base (``time_s = frame / fps``). Definitions (docs/kinematics.md):

* Noise: the robust standard deviation of the raw angle from its second differences over
  consecutive tracked frames, ``1.4826 MAD / sqrt(6)`` (a steady swing adds nothing to
  them, an abrupt stop only one outlier).
* Swing: the rest level is the median raw angle over the first ``rest_s`` of tracked
  frames; the swing is detected at the first frame whose 7-frame moving median of the raw
  angle is more than ``max(min_swing_deg, noise_multiple * noise)`` from it. None: no
  actuation (every tail value NaN). Its sign gives the direction (either is handled).
* Speed: the slope of a straight line fitted by least squares to the raw angles within
  ``slope_window_s`` centred on each frame (tracked frames only), signed along the
  swing. A plateau of constant speed is read exactly (no smoothing across it), an
  abrupt stop reads half the speed at the stop. ``peak_speed`` is its maximum from the
  detected swing to the stop; the **stop** is where it falls below half the peak
  (interpolated): the instant of an abrupt stop.
* Onset: least-squares fit, to the raw angles from ``rest_s`` before the swing left its
  rest level (its moving median back within 3 noise s.d.) until it covered ``fit_reach``
  of the swing, of a rest level followed by a start from rest at constant angular
  acceleration up to a constant speed: ``a(t) = r + c q(t - t0)``, ``q(u) = u^2`` until
  the ramp ends at ``u = T``, ``T (2 u - T)`` after (``u = max(t - t0, 0)``). ``r, c`` are
  linear (``c`` must turn the angle the swing's way); ``t0, T`` are found on a grid (a
  tenth of a frame, one frame) and refined by Nelder-Mead. Frames are weighted by
  ``1 / sd_angle_deg^2`` when the table gives it; frames more than 5 robust s.d. off the
  fit (a misread tag) are left out of a second fit; missing frames are left out. An
  onset with fewer than ``min_rest_frames`` tracked frames before it was not observed:
  NaN.
* Body pitch (the kinematics' 4-frame mean, frames ``k-2 .. k+1``): *before* is the
  mean over the 4 frames ending with the last frame at or before the onset; *after* is
  the mean over the 4 frames starting with the first frame at or after the stop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from numpy.typing import NDArray
from scipy.optimize import minimize

from gaptrack.errors import InputError
from gaptrack.kinematics.series import WINDOW, moving_mean, raw_series

_MAD_TO_SD = 1.4826
_MEDIAN_FRAMES = 7
_GRID_STEPS_PER_FRAME = 10
_OUTLIER_SD = 5.0


@dataclass(frozen=True)
class TailOptions:
    """Thresholds and windows of the tail analysis (module docstring)."""

    segment: str = "tail"
    min_swing_deg: float = 5.0
    noise_multiple: float = 8.0
    rest_s: float = 0.06
    slope_window_s: float = 0.03
    fit_reach: float = 0.5
    min_rest_frames: int = 5


@dataclass(frozen=True)
class TailKinematics:
    """One trial's tail actuation (times in s on the trial's time base; NaN: none)."""

    onset_s: float
    stop_s: float
    direction: int
    """+1: the angle increases (tail lifted), -1: it decreases, 0: no actuation."""
    peak_speed_deg_s: float
    pitch_before_deg: float
    pitch_after_deg: float
    actuation_s: float
    """``onset_s`` minus the encounter time (negative before it)."""


NO_ACTUATION = TailKinematics(*(float("nan"),) * 2, 0, *(float("nan"),) * 4)


def angle_noise_sd(angle_deg: NDArray) -> float:
    """Robust standard deviation (deg) of per-frame noise on ``angle_deg`` (shape (n,)),
    from the second differences of three consecutive tracked frames; NaN if none."""
    a = np.asarray(angle_deg, dtype=float)
    second = a[2:] - 2 * a[1:-1] + a[:-2]
    second = second[np.isfinite(second)]
    if second.size == 0:
        return float("nan")
    return float(_MAD_TO_SD * np.median(np.abs(second - np.median(second))) / np.sqrt(6))


def _windows(values: NDArray, half: int) -> NDArray:
    """Windows of ``2 half + 1`` values centred on each entry, NaN-padded: (n, 2 half + 1)."""
    padded = np.concatenate([np.full(half, np.nan), values, np.full(half, np.nan)])
    return np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1)


def moving_median(values: NDArray, frames: int = _MEDIAN_FRAMES) -> NDArray:
    """Centred moving median over ``frames`` (odd) frames of ``values`` (shape (n,)), over
    the tracked ones; NaN where fewer than half of them are tracked."""
    win = _windows(np.asarray(values, dtype=float), frames // 2)
    enough = np.isfinite(win).sum(axis=1) > frames // 2
    out = np.full(len(win), np.nan)
    out[enough] = np.nanmedian(win[enough], axis=1)
    return out


def local_slope(t: NDArray, values: NDArray, frames: int) -> NDArray:
    """Least-squares slope of ``values`` over ``t`` within ``frames`` (odd) frames centred
    on each frame (shape (n,)), over the tracked ones; NaN where fewer than half are."""
    half = frames // 2
    vals = np.asarray(values, dtype=float)
    tw, vw = _windows(np.asarray(t, dtype=float), half), _windows(vals, half)
    ok = np.isfinite(tw) & np.isfinite(vw)
    n = ok.sum(axis=1)
    t_mean = np.where(ok, tw, 0.0).sum(axis=1) / np.maximum(n, 1)
    tc = np.where(ok, tw - t_mean[:, None], 0.0)
    vw = np.where(ok, vw, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        slope = (tc * vw).sum(axis=1) / (tc ** 2).sum(axis=1)
    slope[n <= half] = np.nan
    return slope


def _ramp(t0: NDArray, ramp_s: NDArray, t: NDArray) -> NDArray:
    """``q(t - t0)`` for every onset ``t0`` (G,) and ramp duration ``ramp_s`` (H,) at the
    times ``t`` (N,): ``u^2`` up to the ramp's end, ``ramp (2 u - ramp)`` after it, with
    ``u = max(t - t0, 0)`` (a start from rest at constant angular acceleration up to a
    constant speed). Returns (G, H, N)."""
    u = np.maximum(t - t0[:, None], 0.0)[:, None, :]
    ramp = ramp_s[None, :, None]
    return np.where(u < ramp, u ** 2, ramp * (2 * u - ramp))


def _ramp_fit(q: NDArray, a: NDArray, w: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """Weighted least squares of ``r + c q`` to ``a`` (N,) with weights ``w`` (N,) for
    every basis in ``q`` (..., N): ``r``, ``c`` and the weighted residual sum of squares."""
    sw = w.sum()
    q_mean, a_mean = (q @ w) / sw, (a @ w) / sw
    q_c, a_c = q - q_mean[..., None], a - a_mean
    with np.errstate(divide="ignore", invalid="ignore"):
        c = ((q_c * a_c) @ w) / ((q_c ** 2) @ w)
    sse = (a_c ** 2) @ w - c * ((q_c * a_c) @ w)
    return a_mean - c * q_mean, c, sse


def _onset_sse(t0: NDArray, ramp_s: NDArray, t: NDArray, a: NDArray, w: NDArray,
               direction: int) -> NDArray:
    """Weighted residual sum of squares of the best ``r + c q(t - t0)`` (:func:`_ramp`)
    for every onset ``t0`` (G,) and ramp duration ``ramp_s`` (H,); a ``c`` turning the
    angle against ``direction`` is infeasible (inf). Returns (G, H)."""
    _, c, sse = _ramp_fit(_ramp(t0, ramp_s, t), a, w)
    return np.where(np.isfinite(c) & (direction * c >= 0), sse, np.inf)


def _fit_once(t: NDArray, a: NDArray, w: NDArray, lo_s: float, hi_s: float, dt: float,
              direction: int) -> tuple[float, float]:
    """Onset and ramp duration (s) of the least-squares fit: a grid of a tenth of a frame
    in the onset and a frame in the ramp (up to the window's length: a pure quadratic
    start), refined by Nelder-Mead. NaN when no fit turns the angle the swing's way."""
    grid = np.arange(lo_s, hi_s, dt / _GRID_STEPS_PER_FRAME)
    ramps = np.arange(1, len(t) + 1) * dt
    sse = _onset_sse(grid, ramps, t, a, w, direction)
    g, h = np.unravel_index(int(np.argmin(sse)), sse.shape)
    if not np.isfinite(sse[g, h]):
        return float("nan"), float("nan")

    def cost(x: NDArray) -> float:
        if not (lo_s <= x[0] <= hi_s and x[1] > 0):
            return float("inf")
        return float(_onset_sse(x[:1], x[1:], t, a, w, direction)[0, 0])

    start = np.array([grid[g], ramps[h]])
    best = minimize(cost, start, method="Nelder-Mead",
                    options={"xatol": 1e-4 * dt, "fatol": 1e-12,
                             "initial_simplex": [start, start + np.array([dt / 20, 0.0]),
                                                 start + np.array([0.0, dt / 2])]})
    x = best.x if best.fun <= sse[g, h] else start
    return float(x[0]), float(x[1])


def fit_onset(t: NDArray, angle_deg: NDArray, lo_s: float, hi_s: float, dt: float,
              direction: int, sd_deg: NDArray | None = None) -> float:
    """Least-squares onset time (s) in ``[lo_s, hi_s]`` of a start from rest along
    ``direction`` in ``angle_deg`` over ``t`` (shape (N,), tracked frames only; module
    docstring). ``sd_deg`` (N,), the angles' standard deviations, weights the fit when
    every one is finite and positive. Frames more than 5 robust standard deviations off
    the first fit (a misread tag) are left out of a second one."""
    w = np.ones(len(t))
    if sd_deg is not None and np.all(np.isfinite(sd_deg) & (sd_deg > 0)):
        w = 1.0 / np.asarray(sd_deg, dtype=float) ** 2
    t0, ramp = _fit_once(t, angle_deg, w, lo_s, hi_s, dt, direction)
    if not np.isfinite(t0):
        return t0
    q = _ramp(np.array([t0]), np.array([ramp]), t)[0, 0]
    r, c, _ = _ramp_fit(q, angle_deg, w)
    z = (angle_deg - r - c * q) * np.sqrt(w)
    scale = _MAD_TO_SD * np.median(np.abs(z - np.median(z)))
    keep = np.abs(z) <= _OUTLIER_SD * scale
    if keep.all() or keep.sum() < len(t) // 2:
        return t0
    return _fit_once(t[keep], angle_deg[keep], w[keep], lo_s, hi_s, dt, direction)[0]


def _on_frames(table: pd.DataFrame, column: str, frames: NDArray) -> NDArray:
    """``table[column]`` on the trial frames ``frames`` (NaN where the table has no row)."""
    series = pd.Series(table[column].to_numpy(float), index=table["frame"].to_numpy(np.int64))
    return series.reindex(frames).to_numpy(float)


def tail_kinematics(segments: pd.DataFrame, body: pd.DataFrame, fps: float,
                    t_encounter_s: float, options: TailOptions | None = None
                    ) -> TailKinematics:
    """The tail actuation of one trial (module docstring).

    Parameters
    ----------
    segments : ``segments`` table (any segments; the one named ``options.segment`` is used).
    body : ``body`` table of the same trial (body pitch, on the same frames).
    fps : frame rate (Hz).
    t_encounter_s : time the head reached the near edge (s), for ``actuation_s``.

    Returns
    -------
    TailKinematics
        :data:`NO_ACTUATION` when the trial has no such segment or it did not swing.
    """
    opts = options or TailOptions()
    missing = {"frame", "segment", "angle_deg"} - set(segments.columns)
    if missing:
        raise InputError(f"segments table without column(s) {', '.join(sorted(missing))}")
    tail = segments[segments["segment"] == opts.segment]
    if tail.empty:
        return NO_ACTUATION
    dt = 1.0 / fps
    frames = np.arange(int(tail["frame"].min()), int(tail["frame"].max()) + 1)
    t = frames * dt
    angle = _on_frames(tail, "angle_deg", frames)
    tracked = np.flatnonzero(np.isfinite(angle))
    n_rest = max(round(opts.rest_s * fps), opts.min_rest_frames)
    if tracked.size < n_rest:
        return NO_ACTUATION
    rest = float(np.median(angle[tracked[:n_rest]]))
    noise = angle_noise_sd(angle)
    threshold = max(opts.min_swing_deg, opts.noise_multiple * np.nan_to_num(noise))
    median = moving_median(angle)
    departed = np.flatnonzero(np.abs(np.nan_to_num(median - rest)) > threshold)
    if departed.size == 0:
        return NO_ACTUATION
    k_det = int(departed[0])
    direction = int(np.sign(median[k_det] - rest))
    slope_frames = 2 * max(round(opts.slope_window_s * fps / 2), 1) + 1
    speed = direction * local_slope(t, angle, slope_frames)
    near_rest = np.flatnonzero(np.abs(median[:k_det] - rest) <= 3 * np.nan_to_num(noise))
    k_lo = max((int(near_rest[-1]) if near_rest.size else k_det) - n_rest, 0)
    after = np.nan_to_num(speed[k_det:], nan=-np.inf)
    running = np.maximum.accumulate(after)
    below = np.flatnonzero((after < 0.5 * running) & (running > 0))
    k_stop = k_det + int(below[0]) if below.size else len(speed)
    peak = float(np.nanmax(speed[k_lo:k_stop], initial=-np.inf))
    if not np.isfinite(peak) or peak <= 0:
        return NO_ACTUATION
    stop_s = float("nan")
    if below.size:
        g0, g1 = speed[k_stop - 1] - 0.5 * peak, speed[k_stop] - 0.5 * peak
        stop_s = float(t[k_stop - 1] + dt * g0 / (g0 - g1)) if g0 > g1 else float(t[k_stop])
    moved = direction * (median[k_lo:k_stop] - rest)
    reached = np.flatnonzero(moved >= opts.fit_reach * np.nanmax(moved))
    k_hi = k_lo + int(reached[0])
    fit = slice(k_lo, k_hi + 1)
    ok = np.isfinite(angle[fit])
    t_fit, a_fit = t[fit][ok], angle[fit][ok]
    if t_fit.size < opts.min_rest_frames + 3:
        return NO_ACTUATION
    sd = _on_frames(tail, "sd_angle_deg", frames)[fit][ok] if "sd_angle_deg" in tail else None
    lo_s, hi_s = t_fit[opts.min_rest_frames - 1], t_fit[-3]
    onset_s = (fit_onset(t_fit, a_fit, lo_s, hi_s, dt, direction, sd) if hi_s > lo_s
               else float("nan"))
    if not (np.isfinite(onset_s) and np.sum(t_fit < onset_s) >= opts.min_rest_frames):
        onset_s = float("nan")
    pitch = _body_pitch_deg(body, fps)
    before = pitch.get(int(np.floor(onset_s * fps + 1e-9)) - 1, np.nan) if np.isfinite(
        onset_s) else np.nan
    after_stop = pitch.get(int(np.ceil(stop_s * fps - 1e-9)) + WINDOW // 2, np.nan) if (
        np.isfinite(stop_s)) else np.nan
    return TailKinematics(onset_s, stop_s, direction, peak, float(before), float(after_stop),
                          onset_s - t_encounter_s)


def _body_pitch_deg(body: pd.DataFrame, fps: float) -> pd.Series:
    """The kinematics' 4-frame mean body pitch (deg), indexed by trial frame."""
    pitch = moving_mean(np.degrees(raw_series(body, fps)["pitch"]))
    return pd.Series(pitch, index=body["frame"].to_numpy(np.int64))
