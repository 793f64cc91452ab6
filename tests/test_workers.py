"""gaptrack's worker pool: results, errors, progress messages, and its processes' lives."""

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from gaptrack.workers import report, run_in_pool

LINUX = sys.platform.startswith("linux")


def _square(x: int) -> tuple[int, int]:
    report(("tick", x))
    if x < 0:
        raise ValueError(f"negative: {x}")
    return x * x, os.getpid()


def test_pool_returns_results_errors_and_messages():
    messages = []
    results = dict(run_in_pool(_square, [(k,) for k in (1, 2, -3, 4)], 2, messages.append))
    assert {k: r[0] for k, r in results.items() if not isinstance(r, BaseException)} == {
        0: 1, 1: 4, 3: 16}
    assert isinstance(results[2], ValueError) and "negative: -3" in str(results[2])
    assert sorted(m[1] for m in messages) == [-3, 1, 2, 4]
    assert all(r[1] != os.getpid() for r in results.values() if isinstance(r, tuple))


def _chatty(x: int, n: int) -> int:
    for k in range(n):
        report((x, k, "x" * 200))  # the queue's feeder thread lags behind the result
    return x


def test_every_message_of_a_call_arrives_before_its_result():
    # a call's last messages may still be in its worker's feeder thread when its result
    # comes back; they must not be lost (nor arrive after the result is yielded)
    received: dict[int, int] = {}

    def count(message):
        received[message[0]] = received.get(message[0], 0) + 1

    n = 50
    checked = []

    def run():  # in a thread: before the fix the pool could hang at its shutdown
        for k, result in run_in_pool(_chatty, [(x, n) for x in range(6)], 2, count):
            checked.append(result == k and received.get(k) == n)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(timeout=120)
    assert not thread.is_alive(), "the pool hung"
    assert checked == [True] * 6


def _script(tmp_path: Path, body: str) -> Path:
    path = tmp_path / "run.py"
    path.write_text(textwrap.dedent("""
        import os, sys, threading, time
        from pathlib import Path
        from gaptrack.workers import run_in_pool, start_workers

        def slow(x, folder):
            Path(folder, f"{os.getpid()}.pid").write_text("")
            time.sleep(x)
            return x

        if __name__ == "__main__":
        """) + textwrap.indent(textwrap.dedent(body), "    "))
    return path


def test_a_pool_survives_the_end_of_the_thread_that_started_the_fork_server(tmp_path):
    # the kernel's parent-death signal follows the thread that forked: a server started
    # by a short-lived thread would die with it, breaking the pools of the main thread
    script = _script(tmp_path, """
        def start_and_end():
            start_workers()
            time.sleep(1.5)  # the server has imported its modules: then the thread ends

        thread = threading.Thread(target=start_and_end)
        thread.start()
        thread.join()
        results = dict(run_in_pool(slow, [(0.5, sys.argv[1]), (0.5, sys.argv[1])], 2))
        print(sorted(results.values()))
        """)
    out = subprocess.run([sys.executable, str(script), str(tmp_path)], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[0.5, 0.5]"


@pytest.mark.skipif(not LINUX, reason="workers are forked from a fork server on Linux only")
def test_workers_of_a_fork_server_started_by_another_library_end_with_the_run(tmp_path):
    # another library started the fork server, without gaptrack's parent-death request
    script = _script(tmp_path, """
        import multiprocessing as mp
        from multiprocessing import forkserver
        mp.get_context("forkserver").set_forkserver_preload([])
        forkserver.ensure_running()
        list(run_in_pool(slow, [(60, sys.argv[1]), (60, sys.argv[1])], 2))
        """)
    proc = subprocess.Popen([sys.executable, str(script), str(tmp_path)])
    try:
        deadline = time.monotonic() + 60
        while len(list(tmp_path.glob("*.pid"))) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        pids = [int(p.stem) for p in tmp_path.glob("*.pid")]
        assert len(pids) == 2, "the workers did not start"
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    deadline = time.monotonic() + 5
    while any(map(_running, pids)) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(map(_running, pids)), "orphaned workers"


def _running(pid: int) -> bool:
    """Whether process ``pid`` runs (exists and is no zombie waiting to be reaped)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not hasattr(os, "fork"), reason="no os.fork here")
def test_a_process_forked_after_a_run_runs_pools_too(tmp_path):
    # the fork server of the parent cannot serve a forked child, and the child has no
    # starter thread: it must spawn its workers, not hang or fail
    script = _script(tmp_path, """
        start_workers()
        pid = os.fork()
        if pid == 0:
            results = dict(run_in_pool(slow, [(0.1, sys.argv[1]), (0.2, sys.argv[1])], 2))
            print(sorted(results.values()), flush=True)
            os._exit(0)
        os.waitpid(pid, 0)
        """)
    out = subprocess.run([sys.executable, str(script), str(tmp_path)], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[0.1, 0.2]"
