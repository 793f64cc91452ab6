"""Opening a recording in rerun's viewer (the binary shipped with rerun-sdk)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from gaptrack.errors import InputError

DEFAULT_WEB_PORT = 9090


def viewer_command(path: str | Path, *, web: bool = False, port: int = DEFAULT_WEB_PORT,
                   bind: str = "127.0.0.1") -> list[str]:
    """The command line that opens ``path``: native window, or web viewer on ``port``."""
    command = [sys.executable, "-m", "rerun", str(path)]
    if web:
        command += ["--web-viewer", "--web-viewer-port", str(port), "--bind", bind]
    return command


def view(path: str | Path, *, web: bool = False, port: int = DEFAULT_WEB_PORT,
         bind: str = "127.0.0.1") -> int:
    """Open a ``.rrd`` in rerun's viewer and wait until it closes.

    With ``web=True`` the viewer is served at ``http://{bind}:{port}`` (open it in a
    browser; stop with Ctrl-C). Returns the viewer's exit code.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("no such recording", path=path,
                         hint="write one with gaptrack reconstruct (OUT/recording.rrd)")
    try:
        return subprocess.run(viewer_command(path, web=web, port=port, bind=bind),
                              check=False).returncode
    except KeyboardInterrupt:
        return 0
