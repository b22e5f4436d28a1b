"""Child processes that end with the process that started them.

A benchmark or a test fixture that starts a server (moto's S3, ``tessera serve``, a loopback dask
scheduler and its workers) stops it in a ``finally``. A parent killed by SIGTERM or SIGKILL runs no
``finally``, and such a child, often in a session of its own, would run on. On Linux,
:func:`end_with_parent` as a child's ``preexec_fn`` asks the kernel to send it SIGTERM when the
thread that started it ends (``prctl(PR_SET_PDEATHSIG)``); elsewhere it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import signal
import sys

__all__ = ["end_with_parent"]

_PR_SET_PDEATHSIG = 1

_libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True) if sys.platform == "linux" else None


def end_with_parent() -> None:
    """``preexec_fn`` of a child process: SIGTERM to it when its parent thread ends (Linux only).

    The parent is the *thread* that made the child: start such children from a thread that lives
    as long as they should."""
    if _libc is not None:
        _libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
