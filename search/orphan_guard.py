"""Pool processes die with the process that started them (Linux), even when it is SIGKILLed.

A SIGKILLed ``jaxsusp search`` used to leave its forkserver and a worker behind (about 470 MB,
seen alive 15 minutes later): nothing told them their parent was gone.  :func:`die_with_parent`
asks the kernel (``prctl(PR_SET_PDEATHSIG, SIGKILL)``) to kill the calling process when its
parent exits.  The forkserver imports this module (:data:`search.executors.PRELOAD`), so the
call below runs in it; each worker calls it again as the pool's initializer (the setting is
not inherited across fork).  Elsewhere than Linux it does nothing.
"""

from __future__ import annotations

import os
import signal
import sys

PR_SET_PDEATHSIG = 1
#: Set by :class:`search.executors.SolvePool` only while it starts its pool, so that the
#: forkserver (and nothing else that imports this module) makes the call at import.
GUARD_VARIABLE = "JAXSUSP_FORKSERVER_GUARD"


def die_with_parent() -> None:
    """Have the kernel SIGKILL this process when its parent exits (no-op off Linux)."""
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        parent = os.getppid()
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        if os.getppid() != parent:  # the parent died before the request: follow it now
            os._exit(1)
    except (OSError, AttributeError):  # no prctl: the pool is closed normally anyway
        pass


if os.environ.get(GUARD_VARIABLE) == "1":
    die_with_parent()
