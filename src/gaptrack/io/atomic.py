"""Atomic output: write to a temporary file beside the target, then rename.

A crash never leaves a half-written file, and existing results are only replaced when
the caller says ``force=True``. A full disk or an unwritable folder is one
:class:`~gaptrack.errors.OutputError` naming the file or folder; the temporary file is
removed and the target left as it was.
"""

from __future__ import annotations

import errno
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from gaptrack.errors import DiskFullError, OutputError, OutputExistsError

PARTIAL_GLOB = ".*.part*"
"""Temporary files of :func:`atomic_path` (``.<stem>.<random><suffix>.part<suffix>``):
never outputs, left behind only by a killed writer."""

_UMASK = os.umask(0)
os.umask(_UMASK)


def check_writable(path: str | Path, *, force: bool) -> Path:
    """Refuse to overwrite ``path`` without ``force``; create its folder, check it is writable.

    Raises
    ------
    OutputExistsError
        ``path`` exists and ``force`` is False.
    OutputError
        The folder cannot be created or written to.
    """
    path = Path(path)
    if path.exists() and not force:
        raise OutputExistsError(
            "output exists", path=path, hint="pass --force to overwrite it, or choose another path"
        )
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise _write_error(err, path.parent, "cannot create the output folder") from err
    if not os.access(path.parent, os.W_OK | os.X_OK):
        raise OutputError("the output folder is not writable", path=path.parent,
                          hint="choose another output folder or make this one writable")
    return path


def _write_error(err: OSError, path: Path, what: str) -> OutputError:
    """One-line error for an OSError while writing ``path`` (disk full told apart)."""
    if err.errno == errno.ENOSPC or os.strerror(errno.ENOSPC) in str(err):
        return DiskFullError(f"disk full while writing {path}",
                             hint="free some space or choose another output folder")
    return OutputError(f"{what}: {err.strerror or err}", path=path)


@contextmanager
def atomic_path(path: str | Path, *, force: bool = True) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; rename it onto ``path`` on success.

    The temporary file keeps the target's suffix so that writers choosing a format by
    extension (matplotlib, OpenCV) still work. An OSError raised inside the block (by the
    writer) becomes an :class:`~gaptrack.errors.OutputError` (``DiskFullError`` for
    ``ENOSPC``).
    """
    path = check_writable(path, force=force)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.",
                                   suffix=f"{path.suffix}.part{path.suffix}", dir=path.parent)
    except OSError as err:
        raise _write_error(err, path, "cannot write") from err
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.chmod(tmp_path, 0o666 & ~_UMASK)
        os.replace(tmp_path, path)
    except OSError as err:
        tmp_path.unlink(missing_ok=True)
        raise _write_error(err, path, "cannot write") from err
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


def write_atomic(path: str | Path, writer: Callable[[Path], None], *, force: bool = True) -> Path:
    """Call ``writer(tmp_path)`` and move the result onto ``path`` atomically."""
    with atomic_path(path, force=force) as tmp:
        writer(tmp)
    return Path(path)


@contextmanager
def atomic_folder(path: str | Path, *, force: bool = True) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; put it in the place of ``path`` on success.

    For outputs that are folders of files (an image sequence): an interrupted writer
    leaves the old folder, or none, never a mix of old and new files. An existing folder
    is replaced only with ``force``. OSErrors become :class:`~gaptrack.errors.OutputError`.
    """
    path = check_writable(path, force=force)
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent))
    except OSError as err:
        raise _write_error(err, path, "cannot write") from err
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_UMASK)
        if path.is_dir():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old",
                                        dir=path.parent))
            os.replace(path, old / path.name)
            os.replace(tmp, path)
            shutil.rmtree(old)
        else:
            os.replace(tmp, path)
    except OSError as err:
        shutil.rmtree(tmp, ignore_errors=True)
        raise _write_error(err, path, "cannot write") from err
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


@contextmanager
def folder_lock(folder: str | Path) -> Iterator[bool]:
    """Hold ``folder`` for one run: a second run on it fails at once with an OutputError.

    An advisory lock (``flock``) on ``folder/.gaptrack.lock``. The file exists only while a
    run holds it, and the kernel releases the lock when the process ends however it ends,
    so a killed run never leaves the folder locked (its file stays, unlocked). Yields
    whether the folder is locked: False without ``fcntl`` (Windows) or on a file system
    without locks (some network mounts), where the caller should say so.
    """
    try:
        import fcntl
    except ImportError:  # Windows: no advisory locks on plain files
        yield False
        return
    folder = Path(folder)
    path = folder / ".gaptrack.lock"
    while True:
        try:
            handle = path.open("a+")
        except OSError as err:
            raise _write_error(err, path, "cannot create the run lock") from err
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            owner = handle.read().strip() or "unknown"
            handle.close()
            raise OutputError("another gaptrack run is writing to this folder "
                              f"(process {owner})", path=folder,
                              hint="wait for it to finish, or give another output folder") from None
        except OSError:  # e.g. ENOLCK on a network mount: go on, unlocked
            handle.close()
            yield False
            return
        try:  # the holder before us may have removed the file after we opened it
            if os.stat(path).st_ino == os.fstat(handle.fileno()).st_ino:
                break
        except FileNotFoundError:
            pass
        handle.close()
    with handle:
        handle.seek(0)
        handle.truncate()
        handle.write(str(os.getpid()))
        handle.flush()
        try:
            yield True
        finally:
            path.unlink(missing_ok=True)  # while still locked: no one else holds this file


def remove_partials(folder: str | Path) -> list[Path]:
    """Delete the temporary files an interrupted (killed) writer left in ``folder``.

    Only safe when no other process is writing into ``folder`` (hold
    :func:`folder_lock`). Returns the files removed.
    """
    found = sorted(p for p in Path(folder).glob(PARTIAL_GLOB) if p.is_file())
    for path in found:
        path.unlink(missing_ok=True)
    return found
