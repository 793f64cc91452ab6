"""gaptrack's worker-process pool, shared by detection (files) and sessions (trials).

Workers are spawned (not forked: rerun and Dask start threads). A worker must not outlive
the process that started it: after a ``kill -9`` of a run, orphaned workers would go on
writing into the output folder while the user re-runs. On Linux each worker asks the
kernel to SIGKILL it when its parent dies (``PR_SET_PDEATHSIG``); elsewhere a worker still
ends at its next task, when the pool's pipe to the dead parent breaks. Workers use one
OpenCV thread and one video-decoding thread: the pool already uses the cores. Progress
goes back through one queue, created with the pool (:func:`report`).
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any

_PR_SET_PDEATHSIG = 1
_POLL_S = 0.2
_queue: Any = None  # this worker's progress queue (set by _setup_worker)


def _setup_worker(queue: Any, parent_pid: int) -> None:
    """Tie this worker's life to ``parent_pid``; one OpenCV and one decoding thread."""
    global _queue
    _queue = queue
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent_pid:  # the parent died before the request took effect
        os._exit(1)
    import cv2

    from gaptrack.io.media import set_decode_threads

    cv2.setNumThreads(1)
    set_decode_threads(1)


def report(message: Any) -> None:
    """Send a progress message to the process running the pool (no-op outside a worker)."""
    if _queue is not None:
        _queue.put(message)


def run_in_pool(fn: Callable[..., Any], calls: Sequence[tuple], workers: int,
                on_message: Callable[[Any], None] | None = None
                ) -> Iterator[tuple[int, Any]]:
    """Run ``fn(*args)`` for every ``args`` of ``calls`` in ``workers`` processes.

    Yields ``(index into calls, result)`` as calls complete; a call that raised (or whose
    worker died) yields its exception as the result. Messages the calls :func:`report`
    are passed to ``on_message`` in this process while the pool runs.
    """
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_setup_worker,
                             initargs=(queue, os.getpid())) as pool:
        futures = {pool.submit(fn, *args): k for k, args in enumerate(calls)}
        pending = set(futures)
        while pending:
            finished, pending = wait(pending, timeout=_POLL_S, return_when=FIRST_COMPLETED)
            while not queue.empty():
                message = queue.get()
                if on_message is not None:
                    on_message(message)
            for fut in finished:
                err = fut.exception()
                yield futures[fut], fut.result() if err is None else err
