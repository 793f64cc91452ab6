"""The paper's figures from a session's tables (matplotlib, Agg backend; PNG and PDF)."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pandas as pd

from gaptrack.io.atomic import write_atomic


def _figure(width: float = 5.0, height: float = 3.6):
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), layout="constrained")


def _save(fig, stem: Path) -> list[Path]:
    out = []
    for suffix in (".png", ".pdf"):
        path = stem.with_suffix(suffix)
        write_atomic(path, lambda p: fig.savefig(p, dpi=150))
        out.append(path)
    return out


def probability_figure(by_gap: pd.DataFrame, stem: Path) -> list[Path]:
    """Traversal probability vs gap length: observed (Wilson 95 %) and template-predicted."""
    return _save(probability_plot(by_gap), stem)


def probability_plot(by_gap: pd.DataFrame):
    """The figure of :func:`probability_figure` (observed: an error-bar container)."""
    fig = _figure()
    ax = fig.add_subplot()
    x = by_gap.gap_length_bl.to_numpy()
    p = by_gap.p_traversed.to_numpy()
    err = np.vstack([p - by_gap.ci95_wilson_low, by_gap.ci95_wilson_high - p])
    ax.errorbar(x, p, yerr=np.clip(err, 0, None), fmt="o-", color="k", capsize=3,
                label="observed (95 % Wilson)")
    ax.plot(x, by_gap.p_template, "o--", color="C3", mfc="white", label="template")
    ax.set(xlabel="gap length (body lengths)", ylabel="traversal probability",
           ylim=(-0.05, 1.05))
    ax.legend(frameon=False)
    return fig


def reach_figure(trials: pd.DataFrame, body_length_m: float, stem: Path) -> list[Path]:
    """Measured vs template-predicted maximal traversable gap (cliff trials)."""
    cliff = trials[(trials.status == "ok") & ~np.isfinite(trials.gap_length_m)]
    fig = _figure(4.2, 4.0)
    ax = fig.add_subplot()
    ax.plot(cliff.template_d_bl, cliff.max_reach_bl, "o", color="k")
    top = np.nanmax([cliff.template_d_bl.max(), cliff.max_reach_bl.max(), 0.5]) * 1.1 \
        if len(cliff) else 1.0
    ax.plot([0, top], [0, top], "-", color="0.5", lw=1)
    ax.set(xlabel="template-predicted d (body lengths)", ylabel="measured d (body lengths)",
           xlim=(0, top), ylim=(0, top), aspect="equal",
           title=f"cliff trials (n = {len(cliff)})")
    return _save(fig, stem)


def profile_figure(trials: pd.DataFrame, kinematics: dict[str, pd.DataFrame],
                   body_length_m: float, stem: Path) -> list[Path]:
    """Head height and body pitch vs head forward position, mean +- s.d. by outcome."""
    grid = np.linspace(-0.5, 1.2, 69) * body_length_m
    fig = _figure(5.0, 5.0)
    axes = fig.subplots(2, 1, sharex=True)
    for outcome, colour, style in (("traversed", "C3", "-"), ("fell", "C0", "--")):
        names = trials[(trials.status == "ok") & (trials.outcome == outcome)].trial
        for ax, column, scale in ((axes[0], "head_z_m", 100.0), (axes[1], "pitch_deg", 1.0)):
            curves = []
            for name in names:
                kin = kinematics.get(str(name))
                if kin is None:
                    continue
                ok = np.isfinite(kin.head_x_m) & np.isfinite(kin[column])
                hx = kin.head_x_m[ok].to_numpy()
                if len(hx) < 2:
                    continue
                order = np.argsort(hx)
                values = kin[column][ok].to_numpy()[order]
                curves.append(np.interp(grid, hx[order], values, left=np.nan, right=np.nan))
            if not curves:
                continue
            stack = np.array(curves) * scale
            with warnings.catch_warnings():  # grid points no trial reached stay NaN
                warnings.simplefilter("ignore", RuntimeWarning)
                mean, sd = np.nanmean(stack, axis=0), np.nanstd(stack, axis=0)
            ax.plot(grid / body_length_m, mean, style, color=colour,
                    label=f"{outcome} (n = {len(curves)})")
            ax.fill_between(grid / body_length_m, mean - sd, mean + sd, color=colour,
                            alpha=0.2, lw=0)
    axes[0].set(ylabel="head height (cm)")
    axes[1].set(ylabel="body pitch (deg)", xlabel="head forward position (body lengths)")
    axes[0].axhline(0, color="0.5", lw=0.8)
    axes[0].legend(frameon=False)
    return _save(fig, stem)
