"""The paper's figures from a session's tables (matplotlib, Agg backend; PNG and PDF)."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from gaptrack.io.atomic import write_atomic
from gaptrack.stats.comparisons import decided_trials

if TYPE_CHECKING:
    from gaptrack.template import TemplateBody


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


def reach_figure(trials: pd.DataFrame, stem: Path) -> list[Path]:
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
                   body_lengths_m: pd.Series, stem: Path) -> list[Path]:
    """Head height and body pitch vs head forward position, mean +- s.d. by outcome.

    ``body_lengths_m`` holds each trial's body length (m), indexed like ``trials``; the
    head position is in that trial's body lengths.
    """
    grid = np.linspace(-0.5, 1.2, 69)
    length_of = dict(zip(trials.trial.astype(str), body_lengths_m, strict=True))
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
                hx = kin.head_x_m[ok].to_numpy() / length_of[str(name)]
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
            ax.plot(grid, mean, style, color=colour, label=f"{outcome} (n = {len(curves)})")
            ax.fill_between(grid, mean - sd, mean + sd, color=colour,
                            alpha=0.2, lw=0)
    axes[0].set(ylabel="head height (cm)")
    axes[1].set(ylabel="body pitch (deg)", xlabel="head forward position (body lengths)")
    axes[0].axhline(0, color="0.5", lw=0.8)
    axes[0].legend(frameon=False)
    return _save(fig, stem)


TRAVERSED, FAILED = "C3", "C0"
"""The paper's colours: red for successful traversal, blue for failure."""


def _mean_sd(group: pd.DataFrame, column: str) -> tuple[float, float]:
    """Mean +- s.d. (ddof 1) of individual means of ``column`` (one individual: of trials)."""
    per = group.groupby("individual")[column].mean()
    values = per if len(per) > 1 else group[column]
    return float(values.mean()), float(values.std(ddof=1)) if len(values) > 1 else float("nan")


def _marker(condition: str, pair: tuple[str, str] | None, colour: str) -> dict:
    """Filled circles for the first condition (or without conditions), open for the second."""
    open_ = pair is not None and condition == pair[1]
    return {"fmt": "o", "color": colour, "mec": colour, "mfc": "white" if open_ else colour,
            "capsize": 3}


def largest_gap_with_both_outcomes(trials: pd.DataFrame,
                                   pair: tuple[str, str] | None = None) -> float:
    """The largest finite ``gap_length_m`` with traversed and failed trials (NaN: none).

    With ``pair``, the largest gap where each of the two conditions has both outcomes
    (the paper's 1 body length for the tailed robot); if there is none, the largest gap
    with both outcomes over all trials.
    """
    ok = decided_trials(trials)
    ok = ok[np.isfinite(ok.gap_length_m)]
    pooled = ok.groupby("gap_length_m").outcome.nunique()
    candidates = pooled[pooled == 2].index
    if pair is not None:
        both = ok[ok.condition.isin(pair)].groupby(["gap_length_m", "condition"]) \
            .outcome.nunique().unstack()
        every = both.index[(both.reindex(columns=list(pair)) == 2).all(axis=1)]
        candidates = every if len(every) else candidates
    return float(max(candidates)) if len(candidates) else float("nan")


def template_circles(trials: pd.DataFrame, gap_length_m: float,
                     pair: tuple[str, str] | None) -> pd.DataFrame:
    """Figure 6's circles: Fr, beta0, omega0 per outcome (and condition) at one gap.

    One row per outcome x condition (the conditions of ``pair`` only, when given) with the
    mean +- s.d. of individual means of ``froude``, ``beta0_deg``, ``omega0_deg_s``.
    """
    at = decided_trials(trials)
    at = at[at.gap_length_m == gap_length_m]
    if pair is not None:
        at = at[at.condition.isin(pair)]
    rows = []
    for (outcome, condition), group in at.groupby(["outcome", "condition"], sort=True):
        row = {"outcome": outcome, "condition": condition, "gap_length_m": gap_length_m,
               "n_individuals": group.individual.nunique(), "n_trials": len(group)}
        for column in ("froude", "beta0_deg", "omega0_deg_s"):
            row[f"{column}_mean"], row[f"{column}_sd"] = _mean_sd(group.dropna(
                subset=[column]), column)
        rows.append(row)
    return pd.DataFrame(rows)


def _axis_around(values: np.ndarray, low: float, high: float, margin: float,
                 n: int) -> np.ndarray:
    """``n`` points spanning [low, high] and the finite ``values`` with a margin."""
    finite = values[np.isfinite(values)]
    lo = min(low, finite.min() - margin) if finite.size else low
    hi = max(high, finite.max() + margin) if finite.size else high
    return np.linspace(lo, hi, n)


def _mean_body(bodies: list[TemplateBody]) -> TemplateBody:
    """The individuals' mean template body (one surface per session, as the paper draws
    one per species; inertia: the mean of the given ones, or the rods' default)."""
    from gaptrack.template import TemplateBody

    inertia = [b.inertia_kg_m2 for b in bodies if b.inertia_kg_m2 is not None]
    return TemplateBody(float(np.mean([b.length_m for b in bodies])),
                        float(np.mean([b.mass_kg for b in bodies])),
                        float(np.mean([b.hip_height_m for b in bodies])),
                        float(np.mean(inertia)) if len(inertia) == len(bodies) else None)


def template_plot(trials: pd.DataFrame, bodies: dict[str, TemplateBody],
                  pair: tuple[str, str] | None = None, *, fall: str = "paper"):
    """Figure 6: the template's maximal traversable gap over Fr and omega0, Fr and beta0.

    ``bodies`` maps each individual to its :class:`gaptrack.template.TemplateBody`; the
    surfaces are those of the individuals' mean body (:func:`_mean_body`): d (body lengths) over
    (Fr, omega0) at the mean of individual means of beta0, and over (Fr, beta0) at that of
    omega0, with a white contour at the gap of the circles. Circles: mean +- s.d. of
    individual means of the traversed (red) and failed (blue) trials of the largest finite
    gap with both outcomes; with ``pair``, filled for its first condition, open for the
    second. Returns the figure and the plotted data (one row per circle, columns of
    :func:`template_circles` plus ``body``, ``panel``, ``x``, ``x_sd``, ``y``, ``y_sd``).
    """
    from matplotlib import colormaps

    from gaptrack.template import max_gap
    from gaptrack.template.model import G

    ok = decided_trials(trials).dropna(subset=["froude", "beta0_deg", "omega0_deg_s"])
    names = sorted(set(ok.individual.astype(str)))
    groups = {_mean_body([bodies[n] for n in names]): names}
    fig = _figure(10.0, 4.2 * len(groups))
    axes = fig.subplots(len(groups), 2, squeeze=False)
    cmap = colormaps["viridis"].with_extremes(bad="0.8")
    plotted = []
    for row_axes, (body, names) in zip(axes, groups.items(), strict=True):
        mine = ok[ok.individual.isin(names)]
        beta_mean, _ = _mean_sd(mine, "beta0_deg")
        omega_mean, _ = _mean_sd(mine, "omega0_deg_s")
        fr = _axis_around(mine.froude.to_numpy(float), 0.1, 5.0, 0.5, 50)
        fr = fr[fr > 0]
        omega = _axis_around(mine.omega0_deg_s.to_numpy(float), -200.0, 200.0, 50.0, 41)
        beta = _axis_around(mine.beta0_deg.to_numpy(float), -10.0, 30.0, 5.0, 41)
        v0 = fr * np.sqrt(G * body.hip_height_m)
        d_omega = max_gap(body, v0[:, None], np.radians(beta_mean),
                          np.radians(omega)[None, :], fall=fall) / body.length_m
        d_beta = max_gap(body, v0[:, None], np.radians(beta)[None, :],
                         np.radians(omega_mean), fall=fall) / body.length_m
        gap = largest_gap_with_both_outcomes(mine, pair)
        circles = template_circles(mine, gap, pair) if np.isfinite(gap) else pd.DataFrame()
        gap_bl = gap / body.length_m
        label = ", ".join(names)
        panels = (("Fr-omega0", d_omega, omega, "omega0_deg_s",
                   "initial pitch rate ω0 (° s⁻¹)", f"at mean β0 = {beta_mean:.1f}°"),
                  ("Fr-beta0", d_beta, beta, "beta0_deg", "initial pitch β0 (°)",
                   f"at mean ω0 = {omega_mean:.0f}° s⁻¹"))
        shown = np.concatenate([d_omega[np.isfinite(d_omega)], d_beta[np.isfinite(d_beta)]])
        vmax = float(shown.max()) if shown.size else 1.0
        for ax, (panel, d, y_axis, column, ylabel, title) in zip(row_axes, panels,
                                                                  strict=True):
            grid = np.ma.masked_invalid(d.T)
            mesh = ax.pcolormesh(fr, y_axis, grid, shading="nearest", cmap=cmap, vmin=0,
                                 vmax=vmax)
            if np.isfinite(gap_bl) and grid.min() < gap_bl < grid.max():
                ax.contour(fr, y_axis, grid, levels=[gap_bl], colors="white",
                           linewidths=1.2)
            for c in circles.to_dict("records"):
                colour = TRAVERSED if c["outcome"] == "traversed" else FAILED
                x, x_sd = c["froude_mean"], c["froude_sd"]
                y, y_sd = c[f"{column}_mean"], c[f"{column}_sd"]
                ax.errorbar([x], [y], xerr=[np.nan_to_num(x_sd)], yerr=[np.nan_to_num(y_sd)],
                            mew=1.5, ms=7, label=f"{c['outcome']} {c['condition']}".strip(),
                            **_marker(c["condition"], pair, colour))
                plotted.append({**c, "body": label, "panel": panel, "x": x, "x_sd": x_sd,
                                "y": y, "y_sd": y_sd})
            ax.set(xlabel="Froude number Fr = v0 (g z_hip)^-1/2", ylabel=ylabel,
                   title=f"{label}: {title}")
        row_axes[0].legend(frameon=False, fontsize=7, loc="upper left")
        fig.colorbar(mesh, ax=row_axes, label="maximal traversable gap d (body lengths)")
    return fig, pd.DataFrame(plotted, columns=[
        "body", "panel", "outcome", "condition", "gap_length_m", "x", "x_sd", "y", "y_sd",
        "n_individuals", "n_trials"])


def template_figure(trials: pd.DataFrame, bodies: dict[str, TemplateBody],
                    pair: tuple[str, str] | None, stem: Path) -> tuple[list[Path], pd.DataFrame]:
    """Write :func:`template_plot` (figure 6) as PNG and PDF; also returns its data."""
    fig, data = template_plot(trials, bodies, pair)
    return _save(fig, stem), data


def condition_probability_plot(by_condition: pd.DataFrame, pair: tuple[str, str]):
    """Figure 9: traversal probability per condition and its maximal traversable gap.

    (a) traversal probability vs gap length (mean body lengths) per condition, Wilson
    95 % intervals, filled circles for ``pair[0]``, open for ``pair[1]``; (b) per condition
    the largest finite gap (body lengths) with observed traversal probability >= 0.5.
    ``by_condition`` is :func:`gaptrack.stats.summary.traversal_by_gap` with
    ``by="condition"``. Returns the figure and (b)'s data (condition, max_gap_bl).
    """
    fig = _figure(8.0, 3.6)
    ax_p, ax_d = fig.subplots(1, 2, width_ratios=(2, 1))
    maxima = []
    for k, condition in enumerate(pair):
        rows = by_condition[by_condition.condition == condition].sort_values("gap_length_m")
        p = rows.p_traversed.to_numpy(float)
        err = np.vstack([p - rows.ci95_wilson_low, rows.ci95_wilson_high - p])
        ax_p.errorbar(rows.gap_length_bl.to_numpy(float), p, yerr=np.clip(err, 0, None), ls="-",
                      label=condition, **_marker(condition, pair, "k"))
        passed = rows[rows.p_traversed >= 0.5]
        maxima.append({"condition": condition, "max_gap_bl": float(
            passed.gap_length_bl.max()) if len(passed) else float("nan")})
        style = _marker(condition, pair, "k")
        ax_d.plot([k], [maxima[-1]["max_gap_bl"]], "o", ms=9, color=style["color"],
                  mec=style["mec"], mfc=style["mfc"])
    ax_p.set(xlabel="gap length (body lengths)", ylabel="traversal probability",
             ylim=(-0.05, 1.05), title="(a)")
    ax_p.legend(frameon=False)
    ax_d.set_ylim(bottom=0, top=max(1.0, float(by_condition.gap_length_bl.max())) * 1.1)
    ax_d.set(xticks=[0, 1], xticklabels=list(pair), xlim=(-0.5, 1.5),
             ylabel="largest gap with P(traverse) ≥ 0.5 (body lengths)", title="(b)")
    return fig, pd.DataFrame(maxima)


def condition_probability_figure(by_condition: pd.DataFrame, pair: tuple[str, str],
                                 stem: Path) -> tuple[list[Path], pd.DataFrame]:
    """Write :func:`condition_probability_plot` (figure 9); also returns its (b) data."""
    fig, maxima = condition_probability_plot(by_condition, pair)
    return _save(fig, stem), maxima


S2_METRICS = (("v0_m_s", 100.0, "approach speed v0 (cm s⁻¹)"),
              ("omega0_deg_s", 1.0, "initial pitch rate ω0 (° s⁻¹)"))
"""Figure S2's panels: metric, factor to the paper's unit, axis label."""


def outcome_plot(trials: pd.DataFrame, p_values: dict[tuple[float, str], float],
                 body_length_m: float):
    """Figure S2: v0 and omega0 of traversed vs failed trials per finite gap.

    Mean +- s.d. of individual means (red filled: traversed; blue open: failed) at the
    gap's mean body lengths (failed shifted right by 0.02 to be seen); an asterisk where
    ``p_values[(gap_length_m, metric)]`` (the section 2.6 test) is < 0.05. Returns the
    figure and the plotted data (gap_length_m, gap_length_bl, metric, outcome, mean, sd,
    n_trials, p, star), in the paper's units.
    """
    from gaptrack.stats.summary import gap_in_body_lengths

    ok = decided_trials(trials)
    ok = ok[np.isfinite(ok.gap_length_m)]
    ok = ok.assign(_bl=gap_in_body_lengths(ok, body_length_m))
    fig = _figure(5.0, 5.6)
    axes = fig.subplots(2, 1, sharex=True)
    rows = []
    for ax, (metric, scale, ylabel) in zip(axes, S2_METRICS, strict=True):
        for gap, at in ok.groupby("gap_length_m", sort=True):
            x = float(at._bl.mean())
            p = p_values.get((gap, metric), float("nan"))
            tops = []
            for outcome, colour, shift in (("traversed", TRAVERSED, 0.0),
                                           ("fell", FAILED, 0.02)):
                group = at[at.outcome == outcome].dropna(subset=[metric])
                if not len(group):
                    continue
                mean, sd = _mean_sd(group, metric)
                mean, sd = mean * scale, sd * scale
                ax.errorbar([x + shift], [mean], yerr=[np.nan_to_num(sd)], fmt="o",
                            color=colour, capsize=3,
                            mfc=colour if outcome == "traversed" else "white",
                            label=outcome if gap == ok.gap_length_m.min() else None)
                tops.append(mean + np.nan_to_num(sd))
                rows.append({"gap_length_m": gap, "gap_length_bl": x, "metric": metric,
                             "outcome": outcome, "mean": mean, "sd": sd,
                             "n_trials": len(group), "p": p, "star": bool(p < 0.05)})
            if p < 0.05 and tops:
                ax.text(x + 0.01, max(tops), "*", ha="center", va="bottom", fontsize=14)
        ax.set(ylabel=ylabel)
    axes[0].legend(frameon=False)
    axes[1].set(xlabel="gap length (body lengths)")
    return fig, pd.DataFrame(rows)


def outcome_figure(trials: pd.DataFrame, p_values: dict[tuple[float, str], float],
                   body_length_m: float, stem: Path) -> tuple[list[Path], pd.DataFrame]:
    """Write :func:`outcome_plot` (figure S2); also returns its data."""
    fig, data = outcome_plot(trials, p_values, body_length_m)
    return _save(fig, stem), data
