"""gaptrack's worker-process pool, shared by detection (files) and sessions (trials).

Workers are not forked from the calling process: rerun and Dask start threads there. On
Linux they are forked from a *fork server*, a fresh process started once per run
(:func:`start_workers`) that imports the workers' modules (numpy, OpenCV, PyAV: 0.4 s of
CPU) once, while the caller goes on; a worker is then a fork of it and starts in
milliseconds instead of importing everything again. Elsewhere workers are spawned
(macOS: forking after numpy and OpenCV are loaded is unsafe there; Windows cannot fork).
As with spawning, each worker runs the main script's top-level code (Python's
``multiprocessing``), so scripts import heavy libraries under
``if __name__ == "__main__":``. A process forked otherwise from one that started a fork
server (``os.fork``, multiprocessing's "fork") spawns its workers.

A worker must not outlive the process that started the pool: after a ``kill -9`` of a
run, orphaned workers would go on writing into the output folder while the user re-runs.
On Linux the fork server and each worker ask the kernel to SIGKILL them when their
parent dies (``PR_SET_PDEATHSIG``; :mod:`gaptrack._fork_server`), so the kill reaches
the workers through the server; should another library have started the fork server
first, without that request, each worker instead watches the pool's process and exits
within ``_POLL_S`` of its end. Elsewhere a worker still ends at its next task, when the
pool's pipe to the dead process breaks. Workers use one OpenCV thread and one
video-decoding thread: the pool already uses the cores. Progress goes back through one
queue, created with the pool (:func:`report`).
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, ThreadPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from queue import Empty
from typing import Any

_PR_SET_PDEATHSIG = 1
_POLL_S = 0.2
_DRAIN_TIMEOUT_S = 30.0  # how long a finished call's last messages may take to arrive
_CALL_DONE = "gaptrack.workers:call-done"  # the end mark of a call's messages
_LINUX = sys.platform.startswith("linux")
_use_fork_server = _LINUX  # see _after_fork
DETECTION_MODULES = ("gaptrack.workers", "gaptrack.tags.scan")
"""What a detection worker imports (no pandas: see :mod:`gaptrack.tags.scan`)."""
TRIAL_MODULES = (*DETECTION_MODULES, "gaptrack.session.stages")
"""What a worker running whole trials imports."""
_queue: Any = None  # this worker's progress queue (set by _setup_worker)
_starter: ThreadPoolExecutor | None = None  # the thread that starts the fork server
_starter_lock = threading.Lock()


def _context() -> Any:
    """The multiprocessing context of gaptrack's pools: fork server on Linux, else spawn."""
    import multiprocessing as mp

    return mp.get_context("forkserver" if _use_fork_server else "spawn")


def _after_fork() -> None:
    """In a process forked from this one: no starter thread came along, and
    multiprocessing's fork server of the parent is not this process's child, so it
    cannot serve it; such a process spawns its workers. A worker of gaptrack's own fork
    server starts a fork server of its own when it runs a pool (nested pools)."""
    global _starter, _starter_lock, _use_fork_server
    _starter, _starter_lock = None, threading.Lock()
    guard = sys.modules.get("gaptrack._fork_server")
    if guard is None or os.getppid() != guard.SERVER_PID:
        _use_fork_server = False


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork)


def start_workers(modules: Iterable[str] = DETECTION_MODULES) -> None:
    """Start the fork server that workers are forked from, unless it is running.

    It imports ``modules`` in the background while the caller goes on, so a pool started
    later begins work at once: call this as early as a run knows that it will use a
    pool. Only the call that starts the server sets ``modules`` (a worker imports
    anything else itself). The server is started from one long-lived thread of this
    process, as the kernel's parent-death signal follows the thread that forked, and it
    keeps the environment variables and module versions of its start. Does nothing where
    workers are spawned.
    """
    global _starter
    if not _use_fork_server:
        return
    preload = ["gaptrack._fork_server", *modules]
    with _starter_lock:
        if _starter is None:
            _starter = ThreadPoolExecutor(1, thread_name_prefix="gaptrack-fork-server")
    _starter.submit(_ensure_server, preload).result()


def _ensure_server(preload: list[str]) -> None:
    from multiprocessing import forkserver

    _context().set_forkserver_preload(preload)
    forkserver.ensure_running()


def die_with_parent() -> None:
    """Ask the kernel to SIGKILL this process when its parent (thread) ends (Linux only)."""
    if _LINUX:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)


def _alive(pid: int) -> bool:
    """Whether process ``pid`` runs (Linux: exists, not a zombie waiting to be reaped)."""
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().rpartition(")")[2].split()[0] not in ("Z", "X")
    except OSError:
        return False


def _watch(pool_pid: int) -> None:
    """Exit this worker soon after process ``pool_pid`` ends."""
    while _alive(pool_pid):
        time.sleep(_POLL_S)
    os._exit(1)


def _setup_worker(queue: Any, pool_pid: int) -> None:
    """Tie this worker's life to the process ``pool_pid`` that started the pool; one
    OpenCV and one decoding thread."""
    global _queue
    _queue = queue
    die_with_parent()
    guard = sys.modules.get("gaptrack._fork_server")
    parent = os.getppid()
    if parent == pool_pid or (guard is not None and parent == guard.SERVER_PID
                              and guard.STARTER_PID == pool_pid):
        pass  # the parent, which dies with the pool's process, was alive at the request
    elif _LINUX and _alive(pool_pid):  # e.g. a fork server gaptrack did not start
        threading.Thread(target=_watch, args=(pool_pid,), daemon=True).start()
    else:  # the parent died before the request took effect
        os._exit(1)
    import cv2

    from gaptrack.io.media import set_decode_threads

    cv2.setNumThreads(1)
    set_decode_threads(1)


def report(message: Any) -> None:
    """Send a progress message to the process running the pool (no-op outside a worker)."""
    if _queue is not None:
        _queue.put(message)


def _call_reporting(fn: Callable[..., Any], index: int, *args: Any) -> Any:
    """Run ``fn(*args)`` in a worker, then mark the end of call ``index``'s messages."""
    try:
        return fn(*args)
    finally:
        _queue.put((_CALL_DONE, index))


def run_in_pool(fn: Callable[..., Any], calls: Sequence[tuple], workers: int,
                on_message: Callable[[Any], None] | None = None
                ) -> Iterator[tuple[int, Any]]:
    """Run ``fn(*args)`` for every ``args`` of ``calls`` in ``workers`` processes.

    Yields ``(index into calls, result)`` as calls complete; a call that raised (or whose
    worker died) yields its exception as the result. Messages the calls :func:`report`
    are passed to ``on_message`` in this process while the pool runs, and every message
    of a call is passed before its result is yielded: a call's last message may still be
    in its worker's queue feeder when the result arrives, so the pool waits for the end
    mark each call puts after its messages (not for ``queue.empty()``, which can be true
    while messages are on their way).
    """
    start_workers()
    ctx = _context()
    queue = ctx.Queue()
    ended: set[int] = set()

    def dispatch(message: Any) -> None:
        if isinstance(message, tuple) and len(message) == 2 and message[0] == _CALL_DONE:
            ended.add(message[1])
        elif on_message is not None:
            on_message(message)

    def drain_until(index: int) -> None:
        deadline = time.monotonic() + _DRAIN_TIMEOUT_S
        while index not in ended:
            try:
                dispatch(queue.get(timeout=max(deadline - time.monotonic(), 0.0)))
            except Empty:
                return  # the worker died before its end mark was flushed

    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_setup_worker,
                             initargs=(queue, os.getpid())) as pool:
        futures = {pool.submit(_call_reporting, fn, k, *args): k
                   for k, args in enumerate(calls)}
        pending = set(futures)
        while pending:
            finished, pending = wait(pending, timeout=_POLL_S, return_when=FIRST_COMPLETED)
            while not queue.empty():
                dispatch(queue.get())
            for fut in finished:
                err = fut.exception()
                if not isinstance(err, BrokenProcessPool):
                    drain_until(futures[fut])
                yield futures[fut], fut.result() if err is None else err
