"""The one exception hierarchy of gaptrack.

Every error a user can cause derives from :class:`GaptrackError`. The CLI prints
``message`` and ``hint`` on one line each and exits non-zero; library callers catch
the specific subclass they care about.
"""

from __future__ import annotations

from pathlib import Path


class GaptrackError(Exception):
    """Base class: a problem the user can fix, with an optional hint on how."""

    exit_code = 1

    def __init__(self, message: str, *, hint: str | None = None, path: str | Path | None = None):
        self.message = message
        self.hint = hint
        self.path = None if path is None else Path(path)
        super().__init__(f"{path}: {message}" if path is not None else message)


class InputError(GaptrackError):
    """An input file is missing, unreadable, corrupt or of the wrong kind."""


class SchemaError(InputError):
    """A table does not match its documented schema (missing column, wrong dtype)."""


class ConfigError(GaptrackError):
    """A configuration file or option is malformed or inconsistent."""


class GeometryError(GaptrackError):
    """A geometric problem is degenerate (too few points, coplanar points, ...)."""


class OutputExistsError(GaptrackError):
    """An output would overwrite existing results and ``force`` was not given."""
