"""Running independent tasks (a session's trials) in parallel: local processes or Dask.

Locally, tasks run in :func:`gaptrack.workers.run_in_pool` (worker processes that die
with the run, the pool :func:`gaptrack.tags.run.detect_files` uses too);
``jobs=1`` runs them in this process. With a
``scheduler`` they run on a Dask cluster (``pip install "gaptrack[cluster]"``): the
address of a running scheduler, ``"slurm"`` or ``"pbs"`` for a ``dask_jobqueue``
cluster, or a ``distributed.Client``.

A task function is called as ``fn(task, tick)``; ``tick(frames)`` (or ``None``) reports
frames processed, for the progress display. Progress is always reported from the calling
process.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import ExitStack
from typing import Any, TypeVar

from gaptrack.errors import ConfigError
from gaptrack.workers import report, run_in_pool

T = TypeVar("T")
R = TypeVar("R")

Progress = Callable[[int, int, int, int | None, str], None]
"""``progress(done_tasks, total_tasks, frames_done, frames_total or None, label)``."""

CLUSTER_HINT = 'pip install "gaptrack[cluster]"'


def plan_workers(jobs: int | None, n_tasks: int, scheduler: object = None) -> tuple[int, int]:
    """Worker processes for ``n_tasks`` tasks and the jobs each task may use itself.

    ``jobs=None`` means every core. Locally there are ``min(jobs, n_tasks)`` workers and
    each task gets ``jobs // workers`` cores (at least one) so cores are not
    oversubscribed; on a Dask cluster each worker runs one task on one core.
    """
    jobs = _jobs(jobs)
    workers = max(1, min(jobs, n_tasks))
    return workers, 1 if scheduler is not None else max(1, jobs // workers)


def _jobs(jobs: int | None) -> int:
    if jobs is None:
        return os.cpu_count() or 1
    if jobs < 1:
        raise ConfigError(f"jobs must be at least 1 (got {jobs})")
    return jobs


class _Tick:
    """A picklable ``tick`` that reports ``(label, frames)`` from a worker."""

    def __init__(self, label: str):
        self.label = label

    def __call__(self, frames: int) -> None:
        report((self.label, frames))


class _Display:
    """Counts tasks and frames and calls the progress callback (calling process only)."""

    def __init__(self, progress: Progress | None, total: int):
        self.progress, self.total = progress, total
        self.done = self.frames = 0

    def frames_done(self, label: str, frames: int) -> None:
        self.frames += frames
        self.show(label)

    def task_done(self, label: str) -> None:
        self.done += 1
        self.show(label)

    def show(self, label: str) -> None:
        if self.progress is not None:
            self.progress(self.done, self.total, self.frames, None, label)


def run_tasks(fn: Callable[..., R], tasks: Sequence[T], *, jobs: int | None = None,
              scheduler: object = None, progress: Progress | None = None,
              label: Callable[[T], str] = str,
              on_error: Callable[[T, BaseException], R] | None = None,
              cluster_options: Mapping[str, Any] | None = None) -> Iterator[R]:
    """Yield ``fn(task, tick)`` for every task, as the tasks complete.

    Parameters
    ----------
    fn : a picklable module-level function ``fn(task, tick=None)``.
    tasks : picklable task descriptions.
    jobs : parallel workers (default: every core); 1 runs in this process.
    scheduler : Dask scheduler address, ``"slurm"``, ``"pbs"`` or a ``distributed.Client``.
    progress : see :data:`Progress`.
    label : names a task for the progress display.
    on_error : turns an exception that escaped ``fn`` (or a worker process that died)
        into a result; without it the exception propagates.
    cluster_options : keyword arguments of the ``dask_jobqueue`` cluster.

    Raises
    ------
    ConfigError
        For ``jobs < 1``, or a scheduler when Dask is not installed or cannot start.
    """
    display = _Display(progress, len(tasks))
    workers, _ = plan_workers(jobs, len(tasks), scheduler)
    display.show("")
    if scheduler is not None:
        results = _run_dask(fn, tasks, scheduler, _jobs(jobs), cluster_options or {})
    elif workers == 1:
        results = _run_here(fn, tasks, display, label)
    else:
        results = _run_pool(fn, tasks, workers, display, label)
    for task, outcome in results:
        if isinstance(outcome, BaseException):
            if on_error is None:
                raise outcome
            outcome = on_error(task, outcome)
        display.task_done(label(task))
        yield outcome


def _run_here(fn, tasks, display: _Display, label) -> Iterator[tuple[Any, Any]]:
    for task in tasks:
        name = label(task)
        try:
            result = fn(task, lambda frames, name=name: display.frames_done(name, frames))
        except Exception as err:
            result = err
        yield task, result


def _run_pool(fn, tasks, workers: int, display: _Display,
              label) -> Iterator[tuple[Any, Any]]:
    calls = [(t, _Tick(label(t))) for t in tasks]
    for k, result in run_in_pool(fn, calls, workers,
                                 lambda message: display.frames_done(*message)):
        yield tasks[k], result


def _run_dask(fn, tasks, scheduler: object, jobs: int,
              cluster_options: Mapping[str, Any]) -> Iterator[tuple[Any, Any]]:
    try:
        import distributed
    except ImportError as err:
        raise ConfigError("running on a Dask scheduler needs dask.distributed",
                          hint=CLUSTER_HINT) from err
    with ExitStack() as stack:
        if isinstance(scheduler, distributed.Client):
            client = scheduler
        elif scheduler in ("slurm", "pbs"):
            cluster = stack.enter_context(_jobqueue_cluster(str(scheduler), cluster_options))
            cluster.scale(jobs)
            client = stack.enter_context(distributed.Client(cluster))
        elif isinstance(scheduler, str):
            try:
                client = stack.enter_context(distributed.Client(scheduler))
            except (OSError, TimeoutError, ValueError) as err:
                raise ConfigError(f"cannot connect to the Dask scheduler {scheduler}: {err}",
                                  hint="start it with `dask scheduler`, or check the "
                                       "address") from err
        else:
            raise ConfigError(f"unknown scheduler {scheduler!r}",
                              hint="give a scheduler address (tcp://host:8786), slurm or pbs")
        futures = client.map(fn, list(tasks), pure=False)
        by_future = dict(zip(futures, tasks, strict=True))
        for fut in distributed.as_completed(futures):
            err = fut.exception()
            yield by_future[fut], fut.result() if err is None else err


def _jobqueue_cluster(kind: str, options: Mapping[str, Any]):
    try:
        import dask_jobqueue
    except ImportError as err:
        raise ConfigError(f"a {kind} cluster needs dask-jobqueue", hint=CLUSTER_HINT) from err
    cls = dask_jobqueue.SLURMCluster if kind == "slurm" else dask_jobqueue.PBSCluster
    try:
        return cls(**options)
    except (TypeError, ValueError, OSError) as err:
        raise ConfigError(f"cannot start the {kind} cluster from [cluster]: {err}",
                          hint="see the dask-jobqueue documentation for its options") from err
