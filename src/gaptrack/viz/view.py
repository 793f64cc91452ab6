"""Opening recordings in rerun's viewer (the binary shipped with rerun-sdk)."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

from gaptrack.errors import InputError

DEFAULT_WEB_PORT = 9090
RECORDING_NAME = "recording.rrd"


def find_recordings(path: str | Path) -> list[Path]:
    """The recordings behind a ``gaptrack view`` argument.

    A ``.rrd`` file itself; a trial's output folder (``OUT/recording.rrd``); or a session's
    output folder (every ``OUT/<trial>/recording.rrd``, and ``OUT/session.rrd`` if any).
    """
    path = Path(path)
    if path.is_file():
        return [path]
    if (path / RECORDING_NAME).is_file():
        return [path / RECORDING_NAME]
    found = sorted(path.glob(f"*/{RECORDING_NAME}")) + sorted(path.glob("session.rrd"))
    if not found:
        raise InputError("no recording here", path=path,
                         hint="gaptrack reconstruct writes OUT/recording.rrd "
                              "(unless --no-recording)")
    return found


def viewer_command(paths: str | Path | Sequence[str | Path], *, web: bool = False,
                   port: int = DEFAULT_WEB_PORT, bind: str = "127.0.0.1") -> list[str]:
    """The command line that opens ``paths``: native window, or web viewer on ``port``."""
    paths = [paths] if isinstance(paths, str | Path) else list(paths)
    command = [sys.executable, "-m", "rerun", *(str(p) for p in paths)]
    if web:
        command += ["--web-viewer", "--web-viewer-port", str(port), "--bind", bind]
    return command


def view(paths: str | Path | Sequence[str | Path], *, web: bool = False,
         port: int = DEFAULT_WEB_PORT, bind: str = "127.0.0.1") -> int:
    """Open one or more ``.rrd`` files in rerun's viewer and wait until it closes.

    With ``web=True`` the viewer is served at ``http://{bind}:{port}`` (open it in a
    browser; stop with Ctrl-C). Returns the viewer's exit code.
    """
    paths = [Path(paths)] if isinstance(paths, str | Path) else [Path(p) for p in paths]
    for p in paths:
        if not p.is_file():
            raise InputError("no such recording", path=p,
                             hint="gaptrack reconstruct writes OUT/recording.rrd")
    try:
        return subprocess.run(viewer_command(paths, web=web, port=port, bind=bind),
                              check=False).returncode
    except KeyboardInterrupt:
        return 0
