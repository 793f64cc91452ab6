"""gaptrack's worker-process pool, shared by detection (files) and sessions (trials).

Workers are not forked from the calling process: rerun and Dask start threads there.
Where the platform has it, they are forked from a *fork server*, a fresh single-threaded
process started once per run (:func:`start_workers`) that imports the workers' modules
(numpy, OpenCV, PyAV: 0.4 s of CPU) once; a worker is then a fork of it and starts in
milliseconds instead of importing everything again. Elsewhere (Windows) workers are
spawned.

A worker must not outlive the process that started the pool: after a ``kill -9`` of a
run, orphaned workers would go on writing into the output folder while the user re-runs.
On Linux the fork server and each worker ask the kernel to SIGKILL them when their
parent dies (``PR_SET_PDEATHSIG``; :mod:`gaptrack._fork_server`), so the kill reaches
the workers through the server; elsewhere a worker still ends at its next task, when the
pool's pipe to the dead process breaks. Workers use one OpenCV thread and one video-decoding
thread: the pool already uses the cores. Progress goes back through one queue, created
with the pool (:func:`report`).
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any

_PR_SET_PDEATHSIG = 1
_POLL_S = 0.2
DETECTION_MODULES = ("gaptrack.workers", "gaptrack.tags.scan")
"""What a detection worker imports (no pandas: see :mod:`gaptrack.tags.scan`)."""
TRIAL_MODULES = (*DETECTION_MODULES, "gaptrack.session.stages")
"""What a worker running whole trials imports."""
_queue: Any = None  # this worker's progress queue (set by _setup_worker)


def _context() -> Any:
    """The multiprocessing context of gaptrack's pools: fork server, else spawn."""
    import multiprocessing as mp

    method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
    return mp.get_context(method)


def start_workers(modules: Iterable[str] = DETECTION_MODULES) -> None:
    """Start the fork server that workers are forked from, unless it is running.

    It imports ``modules`` in the background while the caller goes on, so a pool started
    later begins work at once: call this as early as a run knows that it will use a
    pool. Only the call that starts the server sets ``modules`` (a worker imports
    anything else itself); the server also runs the main script's top-level code once,
    as each spawned worker would. On Linux the server may end with the thread that
    started it (:mod:`gaptrack._fork_server`); a later pool then starts a new one.
    Does nothing where workers are spawned.
    """
    ctx = _context()
    if ctx.get_start_method() != "forkserver":
        return
    from multiprocessing import forkserver

    ctx.set_forkserver_preload(["__main__", "gaptrack._fork_server", *modules])
    forkserver.ensure_running()


def _alive(pid: int) -> bool:
    """Whether process ``pid`` exists and is ours."""
    try:
        os.kill(pid, 0)
    except (ProcessLookupError, PermissionError):  # gone, or the pid was reused
        return False
    return True


def _setup_worker(queue: Any, pool_pid: int) -> None:
    """Tie this worker's life to the process ``pool_pid`` that started the pool; one
    OpenCV and one decoding thread."""
    global _queue
    _queue = queue
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    # this worker's parent (the fork server, or pool_pid itself) ends only after pool_pid:
    # if pool_pid is alive now, the parent was alive when the request took effect
    if not _alive(pool_pid):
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
    start_workers()
    ctx = _context()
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
