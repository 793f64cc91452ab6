"""The gap-traversal template of Gart et al. (section 3.3), vectorised.

A rigid body of length ``b``, mass ``m`` and pitch inertia ``I`` about its posterior end
travels forward along its long axis at ``v = v0 / cos(theta0)``; ``t = 0`` when the head
reaches the near edge. The posterior end is a hinge at hip height ``z_hip``.

Phase 1 (losing support), while the support-loss factor
``xi = (v t / b) cos(beta) / cos(theta0)`` is below 1 (clipped to [0, 1])::

    d(omega)/dt = -xi (m g b / 2 I) cos(beta)         (gravity pitches the nose down)
    head height  = z_hip + b sin(beta)

Phase 2 (free fall) once ``xi`` reaches 1, i.e. the posterior has passed the edge:
``omega`` stays constant and the CoM falls freely. The paper's eq. 6 drops the CoM from
rest (``"paper"``, the default); ``"keep-velocity"`` starts the fall with the CoM's
vertical velocity at the edge, ``(b / 2) cos(beta) omega``::

    head height = z_CoM + (b / 2) sin(beta),  z_CoM(0) = z_hip + (b / 2) sin(beta_edge)

Integration is explicit Euler with ``dt = 1 ms`` (the paper's eq. 5 has a typo: beta
advances by ``omega dt``). The maximal traversable gap length is ``d = v0 t_fall``, with
``t_fall`` the time the head reaches surface level (linearly interpolated inside the
last step). The paper writes eq. 3 without the minus sign; with beta positive nose-up
the torque of gravity is nose-down, as its figure 4(b) shows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gaptrack.errors import ConfigError

G = 9.81
FALL_MODES = ("paper", "keep-velocity")


@dataclass(frozen=True)
class TemplateBody:
    """Rigid-body parameters of the template (SI units).

    Attributes
    ----------
    length_m : float
        Body length ``b``.
    mass_kg : float
        Body mass ``m``.
    hip_height_m : float
        Hinge height ``z_hip``.
    inertia_kg_m2 : float, optional
        Pitch inertia about the posterior end; defaults to a rod, ``m b^2 / 3``.
    """

    length_m: float
    mass_kg: float
    hip_height_m: float
    inertia_kg_m2: float | None = None

    def __post_init__(self) -> None:
        for name in ("length_m", "mass_kg", "hip_height_m"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"template body: {name} must be positive")
        if self.inertia_kg_m2 is not None and not self.inertia_kg_m2 > 0:
            raise ConfigError("template body: inertia_kg_m2 must be positive")

    @property
    def inertia(self) -> float:
        """Pitch inertia about the posterior end (kg m^2)."""
        if self.inertia_kg_m2 is not None:
            return self.inertia_kg_m2
        return self.mass_kg * self.length_m**2 / 3.0


PRESETS: dict[str, TemplateBody] = {
    "animal": TemplateBody(0.05, 0.0025, 0.005),
    "robot": TemplateBody(0.25, 0.194, 0.025, 0.004),
    "tailed-robot": TemplateBody(0.25, 0.194, 0.025, 0.007),
}


@dataclass(frozen=True)
class TemplateResult:
    """Trajectories of :func:`simulate`, one row per initial condition.

    Attributes
    ----------
    t : ndarray, shape (T,)
        Time since the head reached the near edge (s).
    head_x, head_z, beta, omega, com_z : ndarray, shape (N, T)
        Head forward position and height (m), pitch (rad), pitch rate (rad/s), CoM
        height (m); NaN after the head has reached surface level.
    t_fall : ndarray, shape (N,)
        Time at which the head reaches surface level (s).
    d : ndarray, shape (N,)
        Maximal traversable gap length ``v0 t_fall`` (m).
    """

    t: NDArray[np.float64]
    head_x: NDArray[np.float64]
    head_z: NDArray[np.float64]
    beta: NDArray[np.float64]
    omega: NDArray[np.float64]
    com_z: NDArray[np.float64]
    t_fall: NDArray[np.float64]
    d: NDArray[np.float64]


def support_loss(v_t_over_b, beta, theta0):
    """Support-loss factor ``xi = (v t / b) cos(beta) / cos(theta0)``, clipped to [0, 1]."""
    return np.clip(v_t_over_b * np.cos(beta) / np.cos(theta0), 0.0, 1.0)


def pitch_acceleration(body: TemplateBody, xi, beta):
    """``d(omega)/dt = -xi (m g b / 2 I) cos(beta)`` (rad/s^2), nose-down for xi > 0."""
    gain = body.mass_kg * G * body.length_m / (2.0 * body.inertia)
    return -xi * gain * np.cos(beta)


def _initial(body: TemplateBody, v0, beta0, omega0, theta0):
    v0, beta0, omega0, theta0 = np.broadcast_arrays(
        *(np.asarray(x, dtype=float) for x in (v0, beta0, omega0, theta0))
    )
    if np.any(v0 <= 0):
        raise ConfigError("template: approach speed v0 must be positive")
    if np.any(np.abs(theta0) >= np.pi / 2):
        raise ConfigError("template: angle of incidence theta0 must lie within (-90, 90) deg")
    return v0.ravel(), beta0.ravel(), omega0.ravel(), theta0.ravel(), v0.shape


def _run(body, v0, beta0, omega0, theta0, dt, t_max, fall, record):
    """Integrate every initial condition; returns t_fall and (optionally) histories."""
    if fall not in FALL_MODES:
        raise ConfigError(f"template: unknown fall mode {fall!r}", hint=f"use {FALL_MODES}")
    if not 0 < dt <= 0.01:
        raise ConfigError("template: dt must lie in (0, 0.01] s")
    b, z_hip = body.length_m, body.hip_height_m
    v = v0 / np.cos(theta0)
    cos_theta = np.cos(theta0)
    n = v0.size
    beta, omega = beta0.copy(), omega0.copy()
    falling = np.zeros(n, dtype=bool)
    com_z = z_hip + 0.5 * b * np.sin(beta)
    com_vz = np.zeros(n)
    head_z = z_hip + b * np.sin(beta)
    t_fall = np.where(head_z <= 0, 0.0, np.nan)
    active = np.flatnonzero(head_z > 0)
    hist = [] if record else None
    n_steps = int(np.ceil(t_max / dt))
    for step in range(n_steps):
        if record:
            snap = np.full((4, n), np.nan)
            snap[:, active] = head_z[active], beta[active], omega[active], com_z[active]
            hist.append(snap)
        if active.size == 0:
            break
        t = step * dt
        a = active
        reach = (v[a] * t / b) * np.cos(beta[a]) / cos_theta[a]
        newly = (~falling[a]) & (reach >= 1.0)
        if newly.any():
            idx = a[newly]
            falling[idx] = True
            com_z[idx] = z_hip + 0.5 * b * np.sin(beta[idx])
            com_vz[idx] = 0.0 if fall == "paper" else 0.5 * b * np.cos(beta[idx]) * omega[idx]
        fall_a = falling[a]
        alpha = np.where(fall_a, 0.0, pitch_acceleration(body, np.clip(reach, 0.0, 1.0), beta[a]))
        # explicit Euler, every state advanced from the values at t
        new_beta = beta[a] + omega[a] * dt
        omega[a] = omega[a] + alpha * dt
        com_z[a] = np.where(fall_a, com_z[a] + com_vz[a] * dt, com_z[a])
        com_vz[a] = np.where(fall_a, com_vz[a] - G * dt, com_vz[a])
        beta[a] = new_beta
        new_head = np.where(
            fall_a, com_z[a] + 0.5 * b * np.sin(beta[a]), z_hip + b * np.sin(beta[a])
        )
        done = new_head <= 0
        if done.any():
            prev = head_z[a[done]]
            frac = prev / (prev - new_head[done])
            t_fall[a[done]] = t + frac * dt
        head_z[a] = new_head
        active = a[~done]
    return t_fall, hist


def max_gap(
    body: TemplateBody | str,
    v0: ArrayLike,
    beta0: ArrayLike,
    omega0: ArrayLike = 0.0,
    theta0: ArrayLike = 0.0,
    *,
    dt: float = 1e-3,
    t_max: float = 2.0,
    fall: str = "paper",
) -> NDArray[np.float64]:
    """Maximal traversable gap length ``d = v0 t_fall`` (m), broadcast over the inputs.

    Parameters
    ----------
    body : TemplateBody or preset name (``animal``, ``robot``, ``tailed-robot``)
    v0 : array_like
        Approach speed perpendicular to the gap (m/s), > 0.
    beta0, omega0, theta0 : array_like
        Initial pitch (rad, nose-up positive), pitch rate (rad/s), angle of incidence (rad).
    dt : float
        Euler step (s).
    t_max : float
        Integration limit (s); conditions whose head is still above the surface then
        give ``inf``.
    fall : {"paper", "keep-velocity"}
        Free-fall start: from rest (eq. 6) or with the CoM's vertical velocity at the edge.
    """
    body = _body(body)
    v0f, beta0f, omega0f, theta0f, shape = _initial(body, v0, beta0, omega0, theta0)
    t_fall, _ = _run(body, v0f, beta0f, omega0f, theta0f, dt, t_max, fall, record=False)
    return np.where(np.isnan(t_fall), np.inf, v0f * t_fall).reshape(shape)


def simulate(
    body: TemplateBody | str,
    v0: ArrayLike,
    beta0: ArrayLike,
    omega0: ArrayLike = 0.0,
    theta0: ArrayLike = 0.0,
    *,
    dt: float = 1e-3,
    t_max: float = 2.0,
    fall: str = "paper",
) -> TemplateResult:
    """Full trajectories of the template for flattened initial conditions (see :func:`max_gap`)."""
    body = _body(body)
    v0f, beta0f, omega0f, theta0f, _ = _initial(body, v0, beta0, omega0, theta0)
    t_fall, hist = _run(body, v0f, beta0f, omega0f, theta0f, dt, t_max, fall, record=True)
    stack = np.stack(hist, axis=-1)  # (4, N, T)
    t = np.arange(stack.shape[-1]) * dt
    head_x = v0f[:, None] * t[None, :]
    head_x = np.where(np.isnan(stack[0]), np.nan, head_x)
    d = np.where(np.isnan(t_fall), np.inf, v0f * t_fall)
    return TemplateResult(t, head_x, stack[0], stack[1], stack[2], stack[3], t_fall, d)


def _body(body: TemplateBody | str) -> TemplateBody:
    if isinstance(body, TemplateBody):
        return body
    try:
        return PRESETS[body]
    except KeyError:
        raise ConfigError(
            f"unknown template body {body!r}", hint=f"choose one of {', '.join(PRESETS)}"
        ) from None
