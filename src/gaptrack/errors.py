"""The one exception hierarchy of gaptrack.

Every error a user can cause derives from :class:`GaptrackError`. The CLI prints
``message`` and ``hint`` on one line each and exits non-zero; library callers catch
the specific subclass they care about. An error about a place in a file reads
``path:line: message``.
"""

from __future__ import annotations

from pathlib import Path


class GaptrackError(Exception):
    """Base class: a problem the user can fix, with an optional hint on how."""

    exit_code = 1

    def __init__(self, message: str, *, hint: str | None = None, path: str | Path | None = None,
                 line: int | None = None):
        self.message = message
        self.hint = hint
        self.path = None if path is None else Path(path)
        self.line = line
        if path is None:
            where = None if line is None else f"line {line}"
        else:
            where = str(path) if line is None else f"{path}:{line}"
        super().__init__(message if where is None else f"{where}: {message}")


class InputError(GaptrackError):
    """An input file is missing, unreadable, corrupt or of the wrong kind."""


class SchemaError(InputError):
    """A table does not match its documented schema (missing column, wrong dtype)."""


class ConfigError(GaptrackError):
    """A configuration file or option is malformed or inconsistent.

    ``key`` names the offending key as a path (``session.fps``, ``trial[3].gap_length_m``,
    ``body.tags[0].id``) so that a loader holding the file's text can add its line.
    """

    def __init__(self, message: str, *, hint: str | None = None, path: str | Path | None = None,
                 line: int | None = None, key: str | None = None):
        super().__init__(message, hint=hint, path=path, line=line)
        self.key = key


class OutputError(GaptrackError):
    """An output cannot be written: its folder is not writable, or writing failed."""


class DiskFullError(OutputError):
    """The disk filled up while an output was written (nothing was left half-written)."""


class GeometryError(GaptrackError):
    """A geometric problem is degenerate (too few points, coplanar points, ...)."""


class OutputExistsError(GaptrackError):
    """An output would overwrite existing results and ``force`` was not given."""
