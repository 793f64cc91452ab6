"""gaptrack's worker pool: results, errors, progress messages, and the fork server's life."""

import os
import threading

import pytest

from gaptrack.workers import report, run_in_pool


def _square(x: int) -> tuple[int, int]:
    report(("tick", x))
    if x < 0:
        raise ValueError(f"negative: {x}")
    return x * x, os.getpid()


def _run(calls, workers=2):
    messages = []
    results = dict(run_in_pool(_square, calls, workers, messages.append))
    return results, messages


def test_pool_returns_results_errors_and_messages():
    results, messages = _run([(k,) for k in (1, 2, -3, 4)])
    assert {k: r[0] for k, r in results.items() if not isinstance(r, BaseException)} == {
        0: 1, 1: 4, 3: 16}
    assert isinstance(results[2], ValueError) and "negative: -3" in str(results[2])
    assert sorted(m[1] for m in messages) == [-3, 1, 2, 4]
    assert all(r[1] != os.getpid() for r in results.values() if isinstance(r, tuple))


@pytest.mark.skipif(not hasattr(os, "fork"), reason="workers are spawned here")
def test_pool_works_after_the_thread_that_started_the_fork_server_ended():
    # the server dies with the thread that started it; the next pool starts a new one
    first: dict = {}
    thread = threading.Thread(target=lambda: first.update(_run([(2,), (3,)])[0]))
    thread.start()
    thread.join()
    assert {k: r[0] for k, r in first.items()} == {0: 4, 1: 9}
    results, _ = _run([(5,), (6,)])
    assert {k: r[0] for k, r in results.items()} == {0: 25, 1: 36}
