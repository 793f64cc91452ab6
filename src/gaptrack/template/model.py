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

Each phase holds its conditions in contiguous buffers updated in place, in chunks of
:data:`CHUNK` conditions, optionally spread over worker processes (``jobs``); every
condition sees the same floating-point operations whatever the chunking, so results do not
depend on ``jobs``. During phase 1 the reported CoM height is ``z_hip + (b / 2) sin(beta)``.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from itertools import pairwise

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


def _check_run(dt: float, t_max: float, fall: str, jobs: int) -> None:
    if not t_max > 0:
        raise ConfigError("template: t_max must be positive")
    if fall not in FALL_MODES:
        raise ConfigError(f"template: unknown fall mode {fall!r}", hint=f"use {FALL_MODES}")
    if not 0 < dt <= 0.01:
        raise ConfigError("template: dt must lie in (0, 0.01] s")
    if isinstance(jobs, bool) or not isinstance(jobs, int | np.integer) or jobs < 1:
        raise ConfigError(f"template: jobs must be a positive integer, got {jobs!r}")


# Conditions integrated together: large enough for numpy's per-call overhead (and the
# few slow conditions of each chunk) not to matter; the fastest of 2^11 ... 2^20 on the
# 2-core development machine, and a unit of work for the worker processes.
CHUNK = 65536
# A phase's arrays are compacted once this fraction of their rows has left the phase.
_COMPACT = 0.25


Array = NDArray[np.float64]


class _Phase:
    """Contiguous state of the conditions in one phase; rows that left it are parked.

    A parked row keeps being integrated (cheaper than masking every step) in a state that
    can neither finish nor change phase, and is dropped at the next compaction.
    """

    def __init__(self, names: tuple[str, ...], capacity: int):
        self.cols = {k: np.empty(capacity) for k in names}
        self.idx = np.empty(capacity, dtype=np.intp)
        self.n = 0
        self.parked = 0

    def view(self, name: str) -> Array:
        return self.cols[name][: self.n]

    def append(self, idx: NDArray[np.intp], **cols: Array | float) -> None:
        m, k = self.n, self.n + idx.size
        self.idx[m:k] = idx
        for name, values in cols.items():
            self.cols[name][m:k] = values
        self.n = k

    def park(self, rows: NDArray[np.intp], **cols: float) -> None:
        self.idx[rows] = -1
        for name, value in cols.items():
            self.cols[name][rows] = value
        self.parked += rows.size

    def live(self) -> int:
        return self.n - self.parked

    def compact(self) -> None:
        """Move the live rows to the front, keeping their order."""
        if self.parked <= _COMPACT * self.n:
            return
        keep = np.flatnonzero(self.idx[: self.n] >= 0)
        for arr in (self.idx, *self.cols.values()):
            arr[: keep.size] = arr[keep]
        self.n, self.parked = keep.size, 0


def _fall_times(body: TemplateBody, v0: Array, beta0: Array, omega0: Array, theta0: Array,
                dt: float, n_steps: int, fall: str,
                record: Callable[[Array], None] | None = None) -> Array:
    """Head-landing times (s, NaN if beyond ``n_steps``) of flat initial conditions.

    The explicit Euler scheme of the module docstring, with the conditions of each phase
    held in contiguous buffers and updated in place. ``record``, if given, is called at the
    start of every step with the (4, N) snapshot head_z, beta, omega, com_z (NaN for
    conditions already landed).
    """
    b, z_hip = body.length_m, body.hip_height_m
    half_b = 0.5 * b
    gain = body.mass_kg * G * b / (2.0 * body.inertia)
    g_dt = G * dt
    n = v0.size
    v = v0 / np.cos(theta0)
    head0 = z_hip + b * np.sin(beta0)
    t_fall = np.where(head0 <= 0, 0.0, np.nan)
    start = np.flatnonzero(head0 > 0)
    m = start.size
    # phase 1, losing support; phase 2, free fall (``om_dt`` = omega dt, constant there)
    p1 = _Phase(("v", "cos_theta", "beta", "omega", "head"), m)
    p1.append(start, v=v[start], cos_theta=np.cos(theta0[start]), beta=beta0[start],
              omega=omega0[start], head=head0[start])
    p2 = _Phase(("beta", "omega", "om_dt", "z", "vz", "head"), m)
    cos_b, reach, tmp, new_head = (np.empty(m) for _ in range(4))
    for step in range(n_steps):
        if record is not None:
            record(_snapshot(p1, p2, n, z_hip, half_b))
        if p1.live() + p2.live() == 0:
            break
        t = step * dt
        n1 = p1.n
        beta, omega = p1.view("beta"), p1.view("omega")
        c, r = np.cos(beta, out=cos_b[:n1]), reach[:n1]
        np.multiply(p1.view("v"), t, out=r)
        r /= b
        r *= c
        r /= p1.view("cos_theta")
        rows = np.flatnonzero(r >= 1.0)
        if rows.size:
            # the posterior passes the edge: free fall from this step on
            vz = 0.0 if fall == "paper" else half_b * c[rows] * omega[rows]
            p2.append(p1.idx[rows], beta=beta[rows], omega=omega[rows],
                      om_dt=omega[rows] * dt, z=z_hip + half_b * np.sin(beta[rows]), vz=vz,
                      head=p1.view("head")[rows])
            p1.park(rows, v=0.0, beta=np.pi / 2, omega=0.0)
            r[rows] = 0.0
        # phase 1: omega += -xi (m g b / 2 I) cos(beta) dt, beta += omega dt (old omega)
        np.maximum(r, 0.0, out=r)
        r *= gain
        r *= c
        r *= dt
        om_dt = np.multiply(omega, dt, out=tmp[:n1])
        omega -= r
        beta += om_dt
        h = np.sin(beta, out=new_head[:n1])
        h *= b
        h += z_hip
        _land(p1, h, t, dt, t_fall, v=0.0, beta=np.pi / 2, omega=0.0)
        # phase 2: beta += omega dt, z += vz dt, vz -= g dt
        if p2.n:
            n2 = p2.n
            p2.view("beta")[:] += p2.view("om_dt")
            z_step = np.multiply(p2.view("vz"), dt, out=tmp[:n2])
            p2.view("z")[:] += z_step
            p2.view("vz")[:] -= g_dt
            h = np.sin(p2.view("beta"), out=new_head[:n2])
            h *= half_b
            h += p2.view("z")
            _land(p2, h, t, dt, t_fall, z=np.inf, vz=0.0)
        p1.compact()
        p2.compact()
    return t_fall


def _land(phase: _Phase, new_head: Array, t: float, dt: float, t_fall: Array,
          **parked: float) -> None:
    """Store the head-landing time of rows whose head reached the surface; park them."""
    head = phase.view("head")
    rows = np.flatnonzero(new_head <= 0)
    if rows.size:
        prev = head[rows]
        t_fall[phase.idx[rows]] = t + prev / (prev - new_head[rows]) * dt
        phase.park(rows, **parked)
        new_head[rows] = np.inf
    head[:] = new_head


def _snapshot(p1: _Phase, p2: _Phase, n: int, z_hip: float, half_b: float) -> Array:
    snap = np.full((4, n), np.nan)
    for phase in (p1, p2):
        live = np.flatnonzero(phase.idx[: phase.n] >= 0)
        beta = phase.view("beta")[live]
        z = z_hip + half_b * np.sin(beta) if phase is p1 else phase.view("z")[live]
        snap[:, phase.idx[live]] = phase.view("head")[live], beta, phase.view("omega")[live], z
    return snap


def _fall_times_chunked(body: TemplateBody, v0: Array, beta0: Array, omega0: Array,
                        theta0: Array, dt: float, n_steps: int, fall: str, chunk: int) -> Array:
    """:func:`_fall_times` over consecutive chunks of ``chunk`` conditions."""
    out = np.empty(v0.size)
    for lo in range(0, v0.size, chunk):
        s = slice(lo, lo + chunk)
        out[s] = _fall_times(body, v0[s], beta0[s], omega0[s], theta0[s], dt, n_steps, fall)
    return out


def _fall_times_parallel(body: TemplateBody, v0: Array, beta0: Array, omega0: Array,
                         theta0: Array, dt: float, n_steps: int, fall: str, jobs: int) -> Array:
    """Split whole chunks across ``jobs`` worker processes; identical to ``jobs=1``."""
    chunk = CHUNK
    n_chunks = -(-v0.size // chunk)
    jobs = min(jobs, n_chunks)
    if jobs <= 1:
        return _fall_times_chunked(body, v0, beta0, omega0, theta0, dt, n_steps, fall, chunk)
    bounds = [chunk * (n_chunks * k // jobs) for k in range(jobs + 1)]
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        futures = [
            pool.submit(_fall_times_chunked, body, v0[lo:hi], beta0[lo:hi], omega0[lo:hi],
                        theta0[lo:hi], dt, n_steps, fall, chunk)
            for lo, hi in pairwise(bounds)
        ]
        return np.concatenate([f.result() for f in futures])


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
    jobs: int = 1,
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
    jobs : int
        Worker processes; inputs larger than one chunk (:data:`CHUNK` conditions) are split
        across them by whole chunks, so the result does not depend on ``jobs``.
    """
    body = _body(body)
    _check_run(dt, t_max, fall, jobs)
    v0f, beta0f, omega0f, theta0f, shape = _initial(body, v0, beta0, omega0, theta0)
    n_steps = int(np.ceil(t_max / dt))
    t_fall = _fall_times_parallel(body, v0f, beta0f, omega0f, theta0f, dt, n_steps, fall, jobs)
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
    _check_run(dt, t_max, fall, 1)
    v0f, beta0f, omega0f, theta0f, _ = _initial(body, v0, beta0, omega0, theta0)
    hist: list[NDArray[np.float64]] = []
    n_steps = int(np.ceil(t_max / dt))
    t_fall = _fall_times(body, v0f, beta0f, omega0f, theta0f, dt, n_steps, fall, hist.append)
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


def head_path(body: TemplateBody | str, v0: float, beta0: float, omega0: float = 0.0,
              theta0: float = 0.0, *, fall: str = "paper") -> NDArray[np.float64]:
    """The template's head path from the near edge until it reaches surface level.

    Returns
    -------
    ndarray, shape (N, 2)
        Head forward position ``x`` (m past the near edge) and height ``z`` (m), 1 ms apart.
    """
    res = simulate(body, v0, beta0, omega0, theta0, fall=fall)
    keep = np.isfinite(res.head_z[0])
    return np.column_stack([res.head_x[0, keep], res.head_z[0, keep]])

