"""Traversal probability per gap length and its logistic regression (paper section 2.6).

The paper averages per individual first and then across individuals ("we first
calculated the mean for each individual for each gap, and then averaged over individual
means"); with a single individual (the robot) this is the pooled mean. The 95 % interval
is Wilson's score interval on the pooled trials of the gap (named in the table); with
several individuals the interval of the mean of individual means is not a binomial one,
so the table also gives the across-individual s.d.

Multiple logistic regression of success on approach speed, initial pitch, initial pitch
rate, gap length and (with several individuals) the individual as a factor uses
statsmodels' ``Logit``; complete separation (common with few trials) is reported rather
than hidden.

Body lengths are each trial's individual's: the trial table's ``gap_length_bl``. Individuals
differ (the animals measure 4.6 +- 0.2 cm), so one physical gap is a slightly different
number of body lengths for each; gaps are therefore grouped by the physical
``gap_length_m`` and reported with the mean +- s.d. of their ``gap_length_bl``. Older
tables without ``gap_length_bl`` (NaN) fall back to one session body length.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.stats import norm

from gaptrack.errors import InputError
from gaptrack.io.tables import KINEMATICS, TRIAL, read_table


def load_session(outputs: Sequence[str | Path]) -> tuple[pd.DataFrame, dict[str, pd.DataFrame]]:
    """Trial rows and per-trial kinematics from reconstruction outputs.

    Each output is a trial folder (``trial.parquet``) or a session folder (its trial
    sub-folders). Returns the concatenated ``trial`` table and ``{trial: kinematics}``.
    """
    trials, kinematics = [], {}
    for out in map(Path, outputs):
        files = [out / "trial.parquet"] if (out / "trial.parquet").exists() else sorted(
            out.glob("*/trial.parquet"))
        if not files:
            raise InputError("no trial.parquet here or in its sub-folders", path=out,
                             hint="give folders written by `gaptrack reconstruct` with gap "
                                  "lengths")
        for f in files:
            row = read_table(f, TRIAL)
            trials.append(row)
            kin = f.parent / "kinematics.parquet"
            if kin.exists():
                kinematics[str(row.trial.iloc[0])] = read_table(kin, KINEMATICS)
    table = pd.concat(trials, ignore_index=True)
    if table.trial.duplicated().any():
        dup = table.trial[table.trial.duplicated()].iloc[0]
        raise InputError(f"trial {dup!r} appears twice in the outputs")
    return table, kinematics


def wilson_interval(successes: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion."""
    if n == 0:
        return float("nan"), float("nan")
    z = norm.ppf(0.5 + level / 2)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return float(centre - half), float(centre + half)


def gap_in_body_lengths(trials: pd.DataFrame, body_length_m: float) -> pd.Series:
    """Each trial's gap in its individual's body lengths, shape (n_trials,).

    The table's ``gap_length_bl``; where it is NaN (tables written before it existed)
    ``gap_length_m / body_length_m``.
    """
    bl = trials.get("gap_length_bl", pd.Series(np.nan, index=trials.index)).astype(float)
    return bl.fillna(trials.gap_length_m / body_length_m)


def trial_body_lengths(trials: pd.DataFrame, body_length_m: float) -> tuple[pd.Series, int]:
    """Each trial's body length (m), shape (n_trials,), and how many fell back.

    ``gap_length_m / gap_length_bl`` of the trial (finite gaps); a cliff trial takes its
    individual's (median over its finite gaps), else ``max_reach_m / max_reach_bl``. A
    trial of an older table (``gap_length_bl`` NaN) takes ``body_length_m`` and is counted.
    """
    nan = pd.Series(np.nan, index=trials.index)
    bl = trials.get("gap_length_bl", nan).astype(float)
    direct = (trials.gap_length_m / bl).where(np.isfinite(trials.gap_length_m) & (bl > 0))
    per_individual = trials.individual.map(direct.groupby(trials.individual).median())
    reach_bl = trials.get("max_reach_bl", nan).astype(float)
    reach = (trials.get("max_reach_m", nan) / reach_bl).where(reach_bl > 0)
    length = direct.fillna(per_individual).fillna(reach).where(bl.notna())
    return length.fillna(body_length_m).astype(float), int(length.isna().sum())


def accepted_conditions(trials: pd.DataFrame) -> list[str]:
    """The sorted non-empty ``condition`` values of the accepted trials."""
    if "condition" not in trials:
        return []
    ok = trials[trials.status == "ok"].condition.fillna("").astype(str)
    return sorted(set(ok[ok != ""]))


def traversal_by_gap(trials: pd.DataFrame, body_length_m: float,
                     by: str | None = None) -> pd.DataFrame:
    """Observed and template-predicted traversal probability per finite gap length.

    One row per physical gap (``gap_length_m``), with the mean +- s.d. of the trials'
    ``gap_length_bl`` (:func:`gap_in_body_lengths`); with ``by`` (e.g. ``"condition"``)
    one row per gap and value of that column (first column).
    """
    ok = trials[(trials.status == "ok") & np.isfinite(trials.gap_length_m)]
    ok = ok.assign(_bl=gap_in_body_lengths(ok, body_length_m))
    keys = ["gap_length_m"] if by is None else [by, "gap_length_m"]
    rows = []
    for key, group in ok.groupby(keys, sort=True):
        gap = key[-1]
        per = group.groupby("individual").agg(obs=("traversed", "mean"),
                                              pred=("template_traversed", "mean"),
                                              bridged=("head_bridged", "mean"))
        lo, hi = wilson_interval(int(group.traversed.sum()), len(group))
        rows.append({**({} if by is None else {by: key[0]}),
                     "gap_length_m": gap, "gap_length_bl": group._bl.mean(),
                     "gap_length_bl_sd": group._bl.std(ddof=1) if len(group) > 1
                     else float("nan"),
                     "n_trials": len(group), "n_individuals": len(per),
                     "p_traversed": per.obs.mean(),
                     "p_traversed_sd_individuals": per.obs.std(ddof=1) if len(per) > 1
                     else float("nan"),
                     "ci95_wilson_low": lo, "ci95_wilson_high": hi,
                     "p_head_bridged": per.bridged.mean(),
                     "p_template": per.pred.mean(),
                     "v0_mean_m_s": group.v0_m_s.mean(), "v0_sd_m_s": group.v0_m_s.std(ddof=1)})
    return pd.DataFrame(rows)


def logistic_regression(trials: pd.DataFrame) -> tuple[pd.DataFrame, str]:
    """Coefficients and p-values of success ~ v0 + beta0 + omega0 + gap (+ individual).

    Returns the coefficient table (empty if not estimable) and a note on the fit.
    """
    import statsmodels.api as sm
    from statsmodels.tools.sm_exceptions import (
        ConvergenceWarning,
        PerfectSeparationError,
        PerfectSeparationWarning,
    )

    ok = trials[(trials.status == "ok") & np.isfinite(trials.gap_length_m)].dropna(
        subset=["v0_m_s", "beta0_deg", "omega0_deg_s"])
    X = ok[["v0_m_s", "beta0_deg", "omega0_deg_s", "gap_length_m"]].astype(float)
    if ok.individual.nunique() > 1:
        X = X.join(pd.get_dummies(ok.individual, prefix="individual", drop_first=True,
                                  dtype=float))
    X = sm.add_constant(X, has_constant="add")
    y = ok.traversed.astype(float)
    if len(ok) <= X.shape[1] or y.nunique() < 2:
        return pd.DataFrame(), (f"not estimable: {len(ok)} usable trials, "
                                f"{int(y.sum())} traversed")
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", PerfectSeparationWarning)
            warnings.simplefilter("ignore", ConvergenceWarning)  # reported in the note
            fit = sm.Logit(y, X).fit(disp=False, maxiter=200)
    except (PerfectSeparationError, PerfectSeparationWarning, np.linalg.LinAlgError) as err:
        return pd.DataFrame(), f"not estimable: {type(err).__name__} (outcomes separate " \
                               "perfectly on these predictors)"
    if np.all(np.abs(fit.predict() - y.to_numpy()) < 1e-4):
        return pd.DataFrame(), ("not estimable: the outcomes separate perfectly on these "
                                "predictors (maximum likelihood at infinity)")
    table = pd.DataFrame({"term": fit.params.index, "coef": fit.params.values,
                          "std_err": fit.bse.values, "z": fit.tvalues.values,
                          "p_value": fit.pvalues.values})
    return table, (f"statsmodels Logit on {len(ok)} trials, pseudo-R2 "
                   f"{fit.prsquared:.3f}, converged: {fit.mle_retvals['converged']}")
