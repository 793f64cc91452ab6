"""Manual per-trial decisions for ``gaptrack summarize --overrides`` (issue 20, point 3).

A CSV with the header ``trial,outcome,rejected,reason``, one row per overridden trial:

* ``outcome``: ``traversed``, ``fell`` or ``undecided`` (the values of
  :mod:`gaptrack.kinematics.classify`), or empty to keep the classified one;
* ``rejected``: ``yes`` / ``no`` (also ``true``/``false``, ``1``/``0``), or empty to keep
  the trial's status;
* ``reason``: why (required; it is listed in the report and in the trial's ``override``
  column).

Each row changes at least one of outcome and rejection. A rejected trial gets the reason
``override: <reason>``; an accepted one has its rejection reason cleared. An undecided
outcome cannot be accepted. Every problem names the file, line and column.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import pandas as pd

from gaptrack.errors import InputError
from gaptrack.kinematics.classify import UNDECIDED

COLUMNS = ("trial", "outcome", "rejected", "reason")
OUTCOMES = ("traversed", "fell", UNDECIDED)
_YES, _NO = ("yes", "true", "1"), ("no", "false", "0")


@dataclass(frozen=True)
class Override:
    """One manual decision on one trial (``None``: keep the classified value)."""

    trial: str
    outcome: str | None
    rejected: bool | None
    reason: str
    line: int

    def text(self) -> str:
        """The override as the report lists it."""
        what = [f"outcome {self.outcome}"] if self.outcome else []
        if self.rejected is not None:
            what.append("rejected" if self.rejected else "accepted")
        return f"{self.trial}: {', '.join(what)} ({self.reason})"


def _problem(path: Path, line: int, column: str, problem: str, hint: str | None = None
             ) -> InputError:
    return InputError(f"column {column}: {problem}", path=path, line=line, hint=hint)


def read_overrides(path: str | Path) -> list[Override]:
    """Read and validate an override CSV (see the module docstring).

    Raises
    ------
    InputError
        The file is missing or unreadable, its header is not ``trial,outcome,rejected,reason``
        (in any order), or a row has an unknown outcome, a bad ``rejected`` value, no
        reason, no change, or repeats a trial (``file:line: column ...``).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"cannot read the override file ({err})", path=path) from err
    reader = csv.DictReader(text.splitlines())
    header = [name.strip() for name in reader.fieldnames or []]
    if sorted(header) != sorted(COLUMNS):
        raise InputError(f"override header is {','.join(header) or '(empty)'}", path=path,
                         line=1, hint=f"the header row must be {','.join(COLUMNS)}")
    reader.fieldnames = header
    out: list[Override] = []
    seen: dict[str, int] = {}
    for row in reader:
        line = reader.line_num
        bad = partial(_problem, path, line)
        if None in row:
            raise bad("reason", f"{len(COLUMNS) + len(row[None])} fields where "
                      f"{len(COLUMNS)} are expected")
        short = [c for c in COLUMNS if row[c] is None]
        if short:
            raise bad(short[0], "missing field")
        trial, outcome, rejected, reason = (row[c].strip() for c in COLUMNS)
        if not trial:
            raise bad("trial", "no trial name")
        if trial in seen:
            raise bad("trial", f"trial {trial!r} is overridden on line {seen[trial]} already")
        if outcome and outcome not in OUTCOMES:
            raise bad("outcome", f"unknown outcome {outcome!r}",
                      hint=f"use {', '.join(OUTCOMES)} or leave it empty")
        if rejected.lower() not in ("", *_YES, *_NO):
            raise bad("rejected", f"{rejected!r} is not yes or no",
                      hint="use yes or no (or leave it empty to keep the status)")
        flag = None if not rejected else rejected.lower() in _YES
        if not reason:
            raise bad("reason", "no reason given", hint="say why the trial is overridden")
        if not outcome and flag is None:
            raise bad("outcome", "the row changes nothing (outcome and rejected are empty)")
        if outcome == UNDECIDED and flag is False:
            raise bad("rejected", "an undecided outcome cannot be accepted")
        seen[trial] = line
        out.append(Override(trial, outcome or None, flag, reason, line))
    return out


def apply_overrides(trials: pd.DataFrame, overrides: list[Override], path: str | Path
                    ) -> pd.DataFrame:
    """The trial table with the overrides applied and an ``override`` column (the reason).

    ``traversed`` follows the outcome; ``grip_failure`` is a bridged head that fell.
    An undecided outcome rejects the trial, as the classification does.

    Raises
    ------
    InputError
        An override names a trial not in the table (``file:line``).
    """
    table = trials.copy()
    table["override"] = ""
    index = pd.Index(table.trial.astype(str))
    for o in overrides:
        if o.trial not in index:
            raise InputError(f"column trial: no trial {o.trial!r} in the outputs", path=path,
                             line=o.line, hint="check the trial names in trials.csv")
        k = table.index[index.get_loc(o.trial)]
        if o.outcome is not None:
            table.loc[k, "outcome"] = o.outcome
            table.loc[k, "traversed"] = o.outcome == "traversed"
            table.loc[k, "grip_failure"] = bool(table.loc[k, "head_bridged"]) and \
                o.outcome == "fell"
        rejected = True if o.outcome == UNDECIDED else o.rejected
        if rejected is not None:
            table.loc[k, "status"] = "rejected" if rejected else "ok"
            table.loc[k, "reason"] = f"override: {o.reason}" if rejected else ""
        table.loc[k, "override"] = o.reason
    return table
