"""The paper's figure 6: maximal traversable gap over Froude number, pitch and pitch rate.

Speeds are Froude numbers ``Fr = v0 / sqrt(g z_hip)`` (paper section 2.5), so the animal
and the robot share one axis. Default axes, per preset body (figure 6 is not reproduced
numerically in the text, so the ranges are chosen to span what it reports):

==============  ===========  ================  ==================  ===============
body            Fr           beta0 (deg)       omega0 (deg/s)      typical beta0
==============  ===========  ================  ==================  ===============
animal          0.1 ... 5.0  -10 ... 40, 1°    -400 ... 100, 10°   12 deg
robot, tailed   0.1 ... 5.0  -10 ... 20, 1°    -200 ... 200, 10°   1 deg
==============  ===========  ================  ==================  ===============

The Fr axis (steps of 0.1; Fr = 0 means standing still and is left out) covers the
measured approach speeds, animal 37-100 cm/s (Fr 1.7-4.5) and robot 39-210 cm/s
(Fr 0.8-4.2), and the walk-run transition of the cockroach at Fr 1.5. The pitch and
pitch-rate axes contain the measured ranges (animal 3-24 deg and -401-34 deg/s; robot
-5-9 deg and -143-103 deg/s, the tailed robot reaching 57 +- 57 deg/s) with a margin.
The figure's slices are taken at the mean initial pitch (animal 12 +- 4 deg, robot
1 +- 3 deg) and, as the paper gives no mean pitch rate, at omega0 = 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike, NDArray

from gaptrack.errors import ConfigError
from gaptrack.io.atomic import write_atomic
from gaptrack.template.model import PRESETS, TemplateBody, _body, max_gap, simulate
from gaptrack.template.model import G as _G

if TYPE_CHECKING:
    from matplotlib.figure import Figure

_ANIMAL_AXES = (np.linspace(-10, 40, 51), np.linspace(-400, 100, 51), 12.0)
_ROBOT_AXES = (np.linspace(-10, 20, 31), np.linspace(-200, 200, 41), 1.0)
# per preset: beta0 axis (deg), omega0 axis (deg/s), typical beta0 (deg)
FIGURE6_AXES: dict[str, tuple[NDArray[np.float64], NDArray[np.float64], float]] = {
    "animal": _ANIMAL_AXES, "robot": _ROBOT_AXES, "tailed-robot": _ROBOT_AXES,
}
FIGURE6_FR = np.round(np.linspace(0.1, 5.0, 50), 10)
PLOT_SUFFIXES = (".png", ".pdf")


@dataclass(frozen=True)
class SweepResult:
    """Maximal traversable gap on a (Fr, beta0, omega0) grid.

    Attributes
    ----------
    body : TemplateBody
    fr : ndarray, shape (n_fr,)
        Froude numbers ``v0 / sqrt(g z_hip)``.
    beta0 : ndarray, shape (n_beta,)
        Initial pitch (rad).
    omega0 : ndarray, shape (n_omega,)
        Initial pitch rate (rad/s).
    d : ndarray, shape (n_fr, n_beta, n_omega)
        Maximal traversable gap length (m).
    theta0 : float
        Angle of incidence (rad), the same for the whole grid.
    fall : str
        Free-fall mode of :func:`gaptrack.template.max_gap`.
    name : str
        Preset name of the body, or ``"custom"``.
    """

    body: TemplateBody
    fr: NDArray[np.float64]
    beta0: NDArray[np.float64]
    omega0: NDArray[np.float64]
    d: NDArray[np.float64]
    theta0: float = 0.0
    fall: str = "paper"
    name: str = "custom"

    @property
    def v0(self) -> NDArray[np.float64]:
        """Approach speeds of the Fr axis (m/s), shape (n_fr,)."""
        return self.fr * np.sqrt(_G * self.body.hip_height_m)

    @property
    def d_bl(self) -> NDArray[np.float64]:
        """``d`` in body lengths, shape (n_fr, n_beta, n_omega)."""
        return self.d / self.body.length_m

    def to_frame(self) -> pd.DataFrame:
        """Long table, one row per grid point (Fr slowest, omega0 fastest).

        Columns fr, v0_m_s, beta0_deg, omega0_deg_s, d_m, d_bl; ``attrs`` holds the body
        name, theta0_deg and the fall mode.
        """
        fr, beta, omega = np.meshgrid(self.fr, self.beta0, self.omega0, indexing="ij")
        df = pd.DataFrame({
            "fr": fr.ravel(),
            "v0_m_s": (fr * np.sqrt(_G * self.body.hip_height_m)).ravel(),
            "beta0_deg": np.degrees(beta).ravel(),
            "omega0_deg_s": np.degrees(omega).ravel(),
            "d_m": self.d.ravel(),
            "d_bl": self.d_bl.ravel(),
        })
        df.attrs = {"body": self.name, "theta0_deg": float(np.degrees(self.theta0)),
                    "fall": self.fall}
        return df


def _preset_name(body: TemplateBody) -> str:
    return next((k for k, v in PRESETS.items() if v == body), "custom")


def _axis(values: ArrayLike, name: str) -> NDArray[np.float64]:
    arr = np.asarray(values, dtype=float)
    if arr.ndim != 1 or arr.size == 0 or not np.isfinite(arr).all():
        raise ConfigError(f"template sweep: {name} must be a non-empty 1-D array of numbers")
    return arr


def froude_grid(
    body: TemplateBody | str,
    fr: ArrayLike | None = None,
    beta0: ArrayLike | None = None,
    omega0: ArrayLike | None = None,
    theta0: float = 0.0,
    *,
    fall: str = "paper",
    t_max: float = 2.0,
    jobs: int = 1,
) -> SweepResult:
    """Maximal traversable gap over the outer product of Fr, beta0 and omega0 (figure 6).

    Parameters
    ----------
    body : TemplateBody or preset name
    fr : array_like, shape (n_fr,), optional
        Froude numbers (> 0); default :data:`FIGURE6_FR`.
    beta0 : array_like, shape (n_beta,), optional
        Initial pitch (rad); default the body's figure-6 axis (module docstring).
    omega0 : array_like, shape (n_omega,), optional
        Initial pitch rate (rad/s); default the body's figure-6 axis.
    theta0 : float
        Angle of incidence (rad).
    fall, t_max, jobs
        As for :func:`gaptrack.template.max_gap` (``inf`` where the head is still above the
        surface at ``t_max``).
    """
    body = _body(body)
    name = _preset_name(body)
    if (beta0 is None or omega0 is None) and name not in FIGURE6_AXES:
        raise ConfigError("template sweep: no default axes for a custom body",
                          hint="give beta0 and omega0 explicitly")
    default_beta, default_omega, _ = FIGURE6_AXES.get(name, (None, None, None))
    fr = _axis(FIGURE6_FR if fr is None else fr, "fr")
    beta0 = _axis(np.radians(default_beta) if beta0 is None else beta0, "beta0")
    omega0 = _axis(np.radians(default_omega) if omega0 is None else omega0, "omega0")
    if not (fr > 0).all():
        raise ConfigError("template sweep: Froude numbers must be positive")
    theta0 = float(theta0)
    v0 = fr * np.sqrt(_G * body.hip_height_m)
    d = max_gap(body, v0[:, None, None], beta0[None, :, None], omega0[None, None, :], theta0,
                fall=fall, t_max=t_max, jobs=jobs)
    return SweepResult(body, fr, beta0, omega0, d, theta0, fall, name)


def case_summary(
    body: TemplateBody | str,
    v0: float,
    beta0: float,
    omega0: float = 0.0,
    theta0: float = 0.0,
    *,
    fall: str = "paper",
) -> dict[str, float | str]:
    """One initial condition as a JSON-ready dict (units in the keys; angles in rad in).

    Keys: body, fall, v0_m_s, fr, beta0_deg, omega0_deg_s, theta0_deg, t_fall_s, d_m, d_bl.
    """
    tb = _body(body)
    res = simulate(tb, float(v0), float(beta0), float(omega0), float(theta0), fall=fall)
    return {
        "body": body if isinstance(body, str) else _preset_name(tb),
        "fall": fall,
        "v0_m_s": float(v0),
        "fr": float(v0 / np.sqrt(_G * tb.hip_height_m)),
        "beta0_deg": float(np.degrees(beta0)),
        "omega0_deg_s": float(np.degrees(omega0)),
        "theta0_deg": float(np.degrees(theta0)),
        "t_fall_s": float(res.t_fall[0]),
        "d_m": float(res.d[0]),
        "d_bl": float(res.d[0] / tb.length_m),
    }


def _nearest(axis: NDArray[np.float64], value: float) -> int:
    return int(np.argmin(np.abs(axis - value)))


def sweep_figure(
    result: SweepResult, *, beta0: float | None = None, omega0: float = 0.0
) -> Figure:
    """Figure-6-like panels of ``d`` in body lengths, without touching pyplot.

    Left: d over Fr and beta0 at the grid omega0 nearest ``omega0`` (rad/s). Right: d over
    Fr and omega0 at the grid beta0 nearest ``beta0`` (rad; default the body's typical
    pitch, or the middle of the axis for a custom body). One colour scale, a white contour
    at 1 body length (the paper's finite gap), approach speed on the top axis; cells with
    ``d = inf`` (head still above the surface at ``t_max``) are masked (grey).
    """
    from matplotlib import colormaps  # here: matplotlib costs every import 0.3 s
    from matplotlib.figure import Figure

    cmap = colormaps["viridis"].with_extremes(bad="0.8")
    if beta0 is None:
        typical = FIGURE6_AXES.get(result.name)
        beta0 = np.radians(typical[2]) if typical else float(np.median(result.beta0))
    k_omega, k_beta = _nearest(result.omega0, omega0), _nearest(result.beta0, beta0)
    d_bl = np.ma.masked_invalid(result.d_bl)
    slices = (d_bl[:, :, k_omega].T, d_bl[:, k_beta, :].T)
    shown = np.ma.concatenate([c.ravel() for c in slices]).compressed()
    vmin, vmax = (float(shown.min()), float(shown.max())) if shown.size else (0.0, 1.0)
    scale = np.sqrt(_G * result.body.hip_height_m)
    fig = Figure(figsize=(10, 4.2), layout="constrained")
    axes = fig.subplots(1, 2)
    panels = [
        (slices[0], np.degrees(result.beta0), "initial pitch β0 (deg)",
         f"ω0 = {np.degrees(result.omega0[k_omega]):.0f} deg/s"),
        (slices[1], np.degrees(result.omega0), "initial pitch rate ω0 (deg/s)",
         f"β0 = {np.degrees(result.beta0[k_beta]):.0f} deg"),
    ]
    for ax, (c, y, ylabel, title) in zip(axes, panels, strict=True):
        mesh = ax.pcolormesh(result.fr, y, c, shading="nearest", cmap=cmap, vmin=vmin,
                             vmax=vmax)
        if min(c.shape) > 1 and c.min() < 1 < c.max():
            ax.contour(result.fr, y, c, levels=[1.0], colors="white", linewidths=1.2)
        ax.set_xlabel("Froude number Fr = v0 / √(g z_hip)")
        ax.set_ylabel(ylabel)
        ax.set_title(f"{result.name}: {title}, θ0 = {np.degrees(result.theta0):.0f} deg")
        top = ax.secondary_xaxis("top", functions=(lambda f: f * scale, lambda v: v / scale))
        top.set_xlabel("approach speed v0 (m/s)")
    fig.colorbar(mesh, ax=axes, label="maximal traversable gap d (body lengths)")
    return fig


def plot_sweep(
    result: SweepResult,
    path: str | Path,
    *,
    beta0: float | None = None,
    omega0: float = 0.0,
    force: bool = True,
) -> Path:
    """Write :func:`sweep_figure` to ``path`` (``.png`` or ``.pdf``) atomically."""
    path = Path(path)
    if path.suffix.lower() not in PLOT_SUFFIXES:
        raise ConfigError(f"template sweep: cannot plot to {path.name!r}",
                          hint=f"use one of {', '.join(PLOT_SUFFIXES)}")
    fig = sweep_figure(result, beta0=beta0, omega0=omega0)
    return write_atomic(path, lambda tmp: fig.savefig(tmp, dpi=150), force=force)
