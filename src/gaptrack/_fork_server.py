"""Imported by gaptrack's fork server only (see :mod:`gaptrack.workers`): ties its life to
the process that started it.

Workers forked from the server hold the pipe by which the server learns that its
starter has ended, so the server would wait for them while they wait for it. On Linux
the server therefore asks the kernel to SIGKILL it when its parent dies, which in turn
kills the workers: each asks the same of the server, and checks that its parent is
``SERVER_PID``, started by the pool's process ``STARTER_PID``. Importing this module
anywhere else would do the same to that process, so nothing else imports it.
"""

import os

from gaptrack.workers import die_with_parent

SERVER_PID = os.getpid()
"""This fork server's process id (the parent of its workers)."""
STARTER_PID = os.getppid()
"""The process that started it (the one running the pools)."""

die_with_parent()
if os.getppid() != STARTER_PID:  # the starter died before the request took effect
    os._exit(1)
