"""A process started by ``palpate launch`` never outlives its supervisor.

The supervisor (:class:`teleop.nodes.launcher.Supervisor`) puts its process
id in the environment variable :data:`SUPERVISOR_ENV` of every process it
starts.  The command line calls :func:`follow_supervisor` first thing: it
asks the kernel to send this process SIGTERM when its parent dies
(``prctl(PR_SET_PDEATHSIG)``, Linux), however the parent dies — SIGKILL
included — and then checks that the parent is still the supervisor (it may
have died between the start and the ``prctl``).  SIGTERM stops every
palpate process cleanly: the slave's loop ends, its torques are zeroed and
its drives disabled.  The variable is removed from the environment, so the
process's own children (the slave's zone worker, which ends when the
slave's pipe closes) are not mistaken for supervised ones.
"""

from __future__ import annotations

import os
import signal
import sys

#: the environment variable holding the supervisor's process id
SUPERVISOR_ENV = "PALPATE_SUPERVISOR_PID"
_PR_SET_PDEATHSIG = 1


def follow_supervisor(environ=os.environ) -> str:
    """Arrange to receive SIGTERM when the supervisor dies (no-op outside ``palpate launch``); returns what was done.

    Returns "not supervised", "parent-death signal set", "parent-death
    signal unavailable" (not Linux) or "supervisor gone" (it died before the
    signal was set: the caller must end at once, as on SIGTERM).
    """
    pid_text = environ.pop(SUPERVISOR_ENV, None)
    if pid_text is None:
        return "not supervised"
    how = "parent-death signal unavailable"
    if sys.platform.startswith("linux"):
        import ctypes   # here: every command imports this module, few are supervised
        import ctypes.util

        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) == 0:
            how = "parent-death signal set"
    try:
        expected = int(pid_text)
    except ValueError:
        return how
    if os.getppid() != expected:   # the supervisor died before the prctl took effect
        return "supervisor gone"
    return how
