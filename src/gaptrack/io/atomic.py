"""Atomic output: write to a temporary file beside the target, then rename.

A crash never leaves a half-written file, and existing results are only replaced when
the caller says ``force=True``.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from gaptrack.errors import InputError, OutputExistsError

_UMASK = os.umask(0)
os.umask(_UMASK)


def check_writable(path: str | Path, *, force: bool) -> Path:
    """Refuse to overwrite ``path`` without ``force``; create its parent folder."""
    path = Path(path)
    if path.exists() and not force:
        raise OutputExistsError(
            "output exists", path=path, hint="pass --force to overwrite it, or choose another path"
        )
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(f"cannot create folder: {err.strerror}", path=path.parent) from err
    return path


@contextmanager
def atomic_path(path: str | Path, *, force: bool = True) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; rename it onto ``path`` on success.

    The temporary file keeps the target's suffix so that writers choosing a format by
    extension (matplotlib, OpenCV) still work.
    """
    path = check_writable(path, force=force)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f"{path.suffix}.part{path.suffix}",
                               dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.chmod(tmp_path, 0o666 & ~_UMASK)
        os.replace(tmp_path, path)
    except OSError as err:
        tmp_path.unlink(missing_ok=True)
        raise InputError(f"cannot write: {err.strerror or err}", path=path) from err
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


def write_atomic(path: str | Path, writer: Callable[[Path], None], *, force: bool = True) -> Path:
    """Call ``writer(tmp_path)`` and move the result onto ``path`` atomically."""
    with atomic_path(path, force=force) as tmp:
        writer(tmp)
    return Path(path)
