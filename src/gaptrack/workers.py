"""Set-up shared by gaptrack's worker processes (detection and session pools).

A worker must not outlive the process that started it: after a ``kill -9`` of a run,
orphaned workers would go on writing into the output folder while the user re-runs.
On Linux each worker asks the kernel to SIGKILL it when its parent dies
(``PR_SET_PDEATHSIG``); elsewhere a worker still ends at its next task, when the pool's
pipe to the dead parent breaks. Workers use one OpenCV thread and one video-decoding
thread: the pool already uses the cores.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys

_PR_SET_PDEATHSIG = 1


def setup_worker(parent_pid: int) -> None:
    """Tie this worker's life to ``parent_pid``; one OpenCV and one decoding thread."""
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent_pid:  # the parent died before the request took effect
        os._exit(1)
    import cv2

    from gaptrack.io.media import set_decode_threads

    cv2.setNumThreads(1)
    set_decode_threads(1)
