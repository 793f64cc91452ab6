"""Motion of a simulated gap trial, with exact ground truth.

The body runs along its heading with a stride-frequency bounce, pitch and roll
oscillation (section 2.4), until its head reaches the near edge at ``t_encounter``. From
then on it follows the paper's template (section 3.3): the posterior end is a hinge at
the height it had at encounter, the head advances at the approach speed ``v0``, pitch
obeys ``d(omega)/dt = -xi (m g b / 2 I) cos(beta)`` until the support-loss factor ``xi``
reaches 1, then the CoM falls freely with constant pitch rate.

Outcomes follow from the geometry. If the head reaches the far edge above surface level
it has *bridged*: it rests on the far surface while pitch and posture relax back to
running (time constant ``recovery_s``) and the body runs on across; the trial is
*traversed* once the CoM passes the far edge. Otherwise the head falls below surface
level (``max_reach`` = how far beyond the near edge it got), the body keeps falling,
stops moving forward when its head meets the far wall, and comes to rest on the gap
floor: the trial *fell* (shown once the body touches the floor or is all below the
surface; on a cliff, once the head is). Frames that end before either outcome is shown
leave the truth's outcome *undecided*.

A body with a tail (:class:`gaptrack.synth.presets.TailSpec`) holds it at rest, or, when
the trial actuates it, swings it back from ``lead_s`` before the encounter
(:class:`TailProfile`); over the swing the approach pitch rises by the tail's pitch gain
along a C1 ramp, so the template starts with the larger pitch and pitch rate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gaptrack.errors import ConfigError
from gaptrack.geometry.rotations import euler_to_matrix
from gaptrack.synth.presets import BodySpec, StudioPreset, TailSpec
from gaptrack.template.model import FALL_MODES, G, pitch_acceleration, support_loss

PHASES = ("approach", "support-loss", "free-fall", "recovered", "landed")
_DT = 1e-4  # integration step of the studio's physics (s)


@dataclass(frozen=True)
class TrialSpec:
    """Per-trial choices of a simulated gap trial (SI units; angles in radians).

    Attributes
    ----------
    gap_length_m : float
        Gap length L; ``inf`` for a cliff.
    speed_m_s : float
        Speed along the heading during the approach.
    beta0 : float
        Mean body pitch during the approach (nose up positive).
    heading : float
        Velocity heading (and mean yaw) relative to +x.
    n_frames : int
        Frames to simulate.
    encounter_fraction : float
        Where in the trial the head reaches the near edge (0..1).
    bounce_fraction : float, optional
        Peak upward CoM speed as a fraction of forward speed (paper: animal 5 %,
        robot 20 %); defaults to the preset's.
    pitch_amplitude, roll_amplitude, yaw_amplitude : float
        Stride oscillation amplitudes (rad).
    lateral_offset_m : float
        y of the path at the near edge.
    phase : float
        Stride phase at t = 0 (rad).
    fall : {"paper", "keep-velocity"}
        Free-fall start of the template (see gaptrack.template).
    recovery_s : float
        Time constant of the posture recovery after bridging.
    tail_actuated : bool
        For a body with a tail: swing it before the gap (False: it rests all trial).
    tail_lead_s, tail_peak_speed : float, optional
        Actuation lead before the encounter (s) and peak swing speed (rad/s); default:
        the tail's (:class:`gaptrack.synth.presets.TailSpec`).
    """

    gap_length_m: float
    speed_m_s: float
    beta0: float = 0.0
    heading: float = 0.0
    n_frames: int = 250
    encounter_fraction: float = 0.4
    bounce_fraction: float | None = None
    pitch_amplitude: float = np.radians(2.0)
    roll_amplitude: float = np.radians(2.0)
    yaw_amplitude: float = np.radians(1.0)
    lateral_offset_m: float = 0.0
    phase: float = 0.0
    fall: str = "paper"
    recovery_s: float = 0.03
    tail_actuated: bool = True
    tail_lead_s: float | None = None
    tail_peak_speed: float | None = None

    def __post_init__(self) -> None:
        if not self.gap_length_m > 0:
            raise ConfigError("trial: gap_length_m must be positive (inf for a cliff)")
        if not self.speed_m_s > 0:
            raise ConfigError("trial: speed_m_s must be positive")
        if abs(self.heading) >= np.radians(60):
            raise ConfigError("trial: |heading| must be below 60 degrees")
        if self.n_frames < 8:
            raise ConfigError("trial: n_frames must be at least 8")
        if not 0.05 <= self.encounter_fraction <= 0.95:
            raise ConfigError("trial: encounter_fraction must lie in [0.05, 0.95]")
        if self.fall not in FALL_MODES:
            raise ConfigError(f"trial: fall must be one of {FALL_MODES}")
        if self.tail_lead_s is not None and not np.isfinite(self.tail_lead_s):
            raise ConfigError("trial: tail_lead_s must be finite")
        if self.tail_peak_speed is not None and not self.tail_peak_speed > 0:
            raise ConfigError("trial: tail_peak_speed must be positive")


@dataclass(frozen=True)
class TailProfile:
    """A tail's angle relative to the body over a trial (rad, rad/s, s).

    At rest before ``onset_s`` (always, if ``onset_s`` is NaN: not actuated); then the
    angle falls with constant acceleration ``peak_speed / accel_s`` for ``accel_s``,
    at ``peak_speed`` after that, and stays at ``stop`` from the end of the swing
    (``onset_s + swing_s``) on.
    """

    rest: float
    stop: float
    onset_s: float
    peak_speed: float
    accel_s: float

    @property
    def actuated(self) -> bool:
        return bool(np.isfinite(self.onset_s))

    @property
    def swing_s(self) -> float:
        """Duration of the swing from rest to stop (s)."""
        accel_angle = 0.5 * self.peak_speed * self.accel_s
        return self.accel_s + (self.rest - self.stop - accel_angle) / self.peak_speed

    def angle(self, times: ArrayLike) -> NDArray[np.float64]:
        """Tail angle (rad) at ``times`` (any shape)."""
        tau = np.asarray(times, dtype=float) - self.onset_s
        if not self.actuated:
            return np.full(tau.shape, self.rest)
        alpha = self.peak_speed / self.accel_s
        cruise = self.rest - 0.5 * alpha * self.accel_s ** 2 - self.peak_speed * (
            tau - self.accel_s)
        return np.select([tau < 0, tau < self.accel_s, tau < self.swing_s],
                         [self.rest, self.rest - 0.5 * alpha * tau ** 2, cruise], self.stop)

    def rate(self, times: ArrayLike) -> NDArray[np.float64]:
        """Exact time derivative of :meth:`angle` (rad/s) at ``times``."""
        tau = np.asarray(times, dtype=float) - self.onset_s
        if not self.actuated:
            return np.zeros(tau.shape)
        alpha = self.peak_speed / self.accel_s
        return np.select([tau < 0, tau < self.accel_s, tau < self.swing_s],
                         [0.0, -alpha * tau, -self.peak_speed], 0.0)

    def pitch_ramp(self, times: ArrayLike, gain: float) -> tuple[NDArray, NDArray]:
        """The approach pitch added over the swing and its derivative (rad, rad/s).

        ``gain * s(u)`` with ``u = (t - onset) / swing_s`` clipped to [0, 1] and the C1
        smoothstep ``s(u) = 3 u^2 - 2 u^3``; zero when not actuated.
        """
        t = np.asarray(times, dtype=float)
        if not self.actuated:
            return np.zeros(t.shape), np.zeros(t.shape)
        u = np.clip((t - self.onset_s) / self.swing_s, 0.0, 1.0)
        return gain * u ** 2 * (3 - 2 * u), gain * 6 * u * (1 - u) / self.swing_s


def tail_profile(tail: TailSpec, spec: TrialSpec, t_encounter: float) -> TailProfile:
    """The tail's profile in a trial: the tail's defaults with the trial's overrides.

    Raises
    ------
    ConfigError
        If the swing cannot reach its peak speed before the stop angle.
    """
    lead = tail.lead_s if spec.tail_lead_s is None else spec.tail_lead_s
    peak = tail.peak_speed if spec.tail_peak_speed is None else spec.tail_peak_speed
    if not 0.5 * peak * tail.accel_s < tail.rest - tail.stop:
        raise ConfigError("trial: the tail reaches its stop angle before its peak speed",
                          hint="lower tail_peak_speed, or widen the tail's swing")
    onset = t_encounter - lead if spec.tail_actuated else float("nan")
    return TailProfile(float(tail.rest), float(tail.stop), float(onset), float(peak),
                       float(tail.accel_s))


@dataclass(frozen=True)
class Motion:
    """Body motion sampled every ``_DT`` seconds, evaluated anywhere by interpolation.

    Attributes
    ----------
    t : ndarray, shape (T,)
    head : ndarray, shape (T, 3)
        Head (anterior end) position, track frame (m).
    yaw, pitch, roll : ndarray, shape (T,)
        Body Euler angles (rad), docs/conventions.md.
    phase : ndarray of int, shape (T,)
        Index into ``PHASES``.
    head_bridged, traversed, fell : bool
        Outcomes the simulated frames show (see the module docstring).
    tail : TailProfile or None
        The tail's angle and angular velocity at any time (None: the body has no tail).
    """

    t: NDArray[np.float64]
    head: NDArray[np.float64]
    yaw: NDArray[np.float64]
    pitch: NDArray[np.float64]
    roll: NDArray[np.float64]
    phase: NDArray[np.int64]
    body: BodySpec
    t_encounter: float
    v0: float
    beta_encounter: float
    omega_encounter: float
    yaw_encounter: float
    head_bridged: bool
    traversed: bool
    max_reach_m: float
    fell: bool
    tail: TailProfile | None = None

    @property
    def outcome(self) -> str:
        """What the simulated frames show: traversed, fell, or undecided (they end before
        the CoM crossed the far edge or the body fell: the trial is too short)."""
        return "traversed" if self.traversed else "fell" if self.fell else "undecided"

    def pose(self, times: NDArray[np.float64]) -> tuple[NDArray, NDArray]:
        """Body rotation (N, 3, 3) and CoM (N, 3) at arbitrary times (linear interpolation)."""
        times = np.atleast_1d(np.asarray(times, dtype=float))
        yaw = np.interp(times, self.t, self.yaw)
        pitch = np.interp(times, self.t, self.pitch)
        roll = np.interp(times, self.t, self.roll)
        head = np.stack([np.interp(times, self.t, self.head[:, k]) for k in range(3)], axis=-1)
        R = euler_to_matrix(yaw, pitch, roll)
        com = head - R @ self.body.head_offset
        return R, com

    def phase_at(self, times: NDArray[np.float64]) -> NDArray[np.int64]:
        idx = np.clip(np.searchsorted(self.t, times), 0, len(self.t) - 1)
        return self.phase[idx]


def box_corners(body: BodySpec) -> NDArray[np.float64]:
    """The 8 corners of the body box in the body frame, shape (8, 3)."""
    hx, hy, hz = body.length_m / 2, body.width_m / 2, body.thickness_m / 2
    return np.array([[sx * hx, sy * hy, sz * hz] for sx in (-1, 1) for sy in (-1, 1)
                     for sz in (-1, 1)])


def simulate_motion(spec: TrialSpec, preset: StudioPreset) -> Motion:
    """Integrate a trial's motion (see the module docstring)."""
    body = preset.body
    tb = body.template
    b, z_hip = tb.length_m, tb.hip_height_m
    fps = preset.fps
    duration = (spec.n_frames + 1) / fps
    t = np.arange(0.0, duration + _DT, _DT)
    t_enc = spec.encounter_fraction * spec.n_frames / fps
    f = preset.stride_hz
    w = 2 * np.pi * f
    bounce = preset.bounce_fraction if spec.bounce_fraction is None else spec.bounce_fraction
    amp_z = bounce * spec.speed_m_s / w  # peak vertical speed = bounce * speed
    gap = spec.gap_length_m
    depth = preset.gap_depth_m
    tail = None if body.tail is None else tail_profile(body.tail, spec, t_enc)

    def running(tt):
        """Approach posture: pitch, yaw, roll, posterior height and their time derivative."""
        ph = w * tt + spec.phase
        pitch = spec.beta0 + spec.pitch_amplitude * np.sin(ph + 0.7)
        omega = spec.pitch_amplitude * w * np.cos(ph + 0.7)
        if tail is not None and tail.actuated:
            ramp, ramp_rate = tail.pitch_ramp(tt, body.tail.pitch_gain)
            pitch, omega = pitch + ramp, omega + ramp_rate
        yaw = spec.heading + spec.yaw_amplitude * np.sin(0.5 * ph)
        roll = spec.roll_amplitude * np.sin(0.5 * ph + 0.3)
        hinge = z_hip + amp_z * np.sin(ph)
        return pitch, omega, yaw, roll, hinge

    # approach: posterior moves at constant velocity along the heading
    direction = np.array([np.cos(spec.heading), np.sin(spec.heading)])
    pitch_e, omega_e, yaw_e, roll_e, hinge_e = running(t_enc)
    reach_e = b * np.cos(pitch_e)
    head_e = np.array([0.0, spec.lateral_offset_m])
    posterior_e = head_e - reach_e * np.array([np.cos(yaw_e), np.sin(yaw_e)])
    v = spec.speed_m_s
    v0 = v * np.cos(spec.heading)

    n = t.size
    head = np.empty((n, 3))
    yaw, pitch, roll = np.empty(n), np.empty(n), np.empty(n)
    phase = np.zeros(n, dtype=np.int64)

    pre = t < t_enc
    p_pitch, _, p_yaw, p_roll, p_hinge = running(t[pre])
    posterior_xy = posterior_e[None, :] + (t[pre] - t_enc)[:, None] * v * direction[None, :]
    head[pre, 0] = posterior_xy[:, 0] + b * np.cos(p_pitch) * np.cos(p_yaw)
    head[pre, 1] = posterior_xy[:, 1] + b * np.cos(p_pitch) * np.sin(p_yaw)
    head[pre, 2] = p_hinge + b * np.sin(p_pitch)
    yaw[pre], pitch[pre], roll[pre] = p_yaw, p_pitch, p_roll

    # gap phase: the template, integrated with the studio's fine step
    beta, omega = float(pitch_e), float(omega_e)
    com_z = com_vz = 0.0
    falling = bridged = stuck = landed = fell = False
    bridge_state = None
    max_reach = np.nan
    hx, hy = 0.0, float(spec.lateral_offset_m)
    hz = float(hinge_e + b * np.sin(beta))
    corners = box_corners(body)
    target_head_z = z_hip + b * np.sin(spec.beta0)
    for i in np.flatnonzero(~pre):
        tau = t[i] - t_enc
        if bridged:
            tau_b, beta_b, hz_b = bridge_state
            relax = 1.0 - np.exp(-(tau - tau_b) / spec.recovery_s)
            beta = beta_b + (spec.beta0 - beta_b) * relax
            hz = hz_b + (target_head_z - hz_b) * relax
            hx, hy = hx + v0 * _DT, hy + v * np.sin(spec.heading) * _DT
            phase[i] = PHASES.index("recovered")
        elif landed:
            phase[i] = PHASES.index("landed")
        else:
            if not falling:
                xi = support_loss(v * tau / b, beta, yaw_e)
                if (v * tau / b) * np.cos(beta) / np.cos(yaw_e) >= 1.0:
                    falling = True
                    com_z = hinge_e + 0.5 * b * np.sin(beta)
                    com_vz = 0.0 if spec.fall == "paper" else 0.5 * b * np.cos(beta) * omega
                else:
                    new_omega = omega + pitch_acceleration(tb, xi, beta) * _DT
                    beta += omega * _DT
                    omega = new_omega
                    hz = hinge_e + b * np.sin(beta)
            if falling:
                beta += omega * _DT
                com_z += com_vz * _DT
                com_vz -= G * _DT
                hz = com_z + 0.5 * b * np.sin(beta)
            prev_hx = hx
            if not stuck:
                hx, hy = hx + v0 * _DT, hy + v * np.sin(spec.heading) * _DT
            if hz <= 0 and np.isnan(max_reach):
                max_reach = prev_hx if hx == prev_hx else hx
            if np.isfinite(gap) and hx >= gap:
                if hz > 0 and np.isnan(max_reach):
                    bridged = True
                    bridge_state = (tau, beta, hz)
                elif not stuck:
                    stuck, hx = True, gap - 1e-4
            R = euler_to_matrix(yaw_e, beta, roll_e)
            heights = hz + (corners - body.head_offset) @ R[2]
            if heights.min() <= -depth and not np.isnan(max_reach):
                landed = True
            # the footage shows the fall once the body touches the floor, or is all
            # below the surface (a cliff: once the head is)
            fell = fell or landed or (not np.isnan(max_reach) and (
                heights.max() < 0 or not np.isfinite(gap)))
            phase[i] = PHASES.index("free-fall" if falling else "support-loss")
        head[i] = hx, hy, hz
        yaw[i], pitch[i], roll[i] = yaw_e, beta, roll_e

    R_end, com_end = None, None
    traversed = False
    if bridged:
        R_all = euler_to_matrix(yaw, pitch, roll)
        com = head - R_all @ body.head_offset
        traversed = bool(np.any(com[:, 0] > gap))
        R_end, com_end = R_all, com
    del R_end, com_end
    return Motion(t, head, yaw, pitch, roll, phase, body, t_enc, float(v0), float(pitch_e),
                  float(omega_e), float(yaw_e), bridged, traversed,
                  float(max_reach) if not bridged else float("nan"), fell, tail)
