"""Leave a finished process without the interpreter's teardown.

Once a command is done, what python does before the process ends is mostly freeing every object
of every imported module, and the static destructors of the libraries they loaded (LLVM's, for
numba). With the fit's libraries loaded that takes 0.4-0.5 s (measured: the time from the last
``atexit`` callback to the end of a process that imported what the local workers' server imports;
0.01 s for a bare interpreter). Nothing of it is needed: files are closed and written by then.

:func:`leave` does what matters of that teardown in the interpreter's own order (join the
non-daemon threads, run every ``atexit`` callback: temporary folders, logging, multiprocessing's
finalizers), flushes stdout and stderr, then ends the process with its exit code. The ``tessera``
console script calls it after :func:`workers.cli.main` returns; tests call ``main`` and keep their
interpreter.

The local workers' server (multiprocessing's forkserver, :mod:`workers.cluster`) imports this module
too: it then leaves the same way once the process that started it has ended. Until then, a caller
reading the command's stdout or stderr to their end (``tessera fit ... | tee log``, a subprocess's
``communicate()``) waited for that server's teardown as well, since it holds both.
"""

from __future__ import annotations

import atexit
import os
import sys
import threading

__all__ = ["leave", "flush_stdio", "forkserver_armed"]

#: pid of the forkserver process this module armed (None elsewhere); see :func:`_arm_in_forkserver`
_ARMED_PID: int | None = None


def leave(code: int = 0) -> None:
    """End this process with ``code`` after its threads, ``atexit`` callbacks and stdio: not
    after the teardown of its modules. Never returns."""
    shutdown = getattr(threading, "_shutdown", None)  # what Py_Finalize calls first
    if shutdown is not None and threading.current_thread() is threading.main_thread():
        shutdown()
    atexit._run_exitfuncs()
    flush_stdio()
    os._exit(code)


def flush_stdio() -> None:
    """Flush stdout and stderr, as the interpreter would at its end (a closed pipe is no error)."""
    for stream in (sys.stdout, sys.stderr):
        try:
            if stream is not None:
                stream.flush()
        except (OSError, ValueError):  # a closed pipe (`tessera ... | head`) or stream
            pass


def forkserver_armed() -> bool:
    """Whether this process is a forkserver that :func:`leave`s when it ends (or one of its
    children, which inherit the flag but exit by ``os._exit`` anyway)."""
    return _ARMED_PID is not None


def _arm_in_forkserver() -> None:
    """Registered as the forkserver's last ``atexit`` callback (run first): it runs the others,
    then leaves. The forkserver ends when the process that started it has closed its end of the
    server's pipe; its children end by ``os._exit`` and never run it."""
    global _ARMED_PID
    if not _imported_by_forkserver():
        return
    _ARMED_PID = os.getpid()

    def _leave_forkserver() -> None:
        if os.getpid() != _ARMED_PID:  # pragma: no cover - a child that somehow ran atexit
            return
        atexit.unregister(_leave_forkserver)
        atexit._run_exitfuncs()
        flush_stdio()
        os._exit(0)

    atexit.register(_leave_forkserver)


def _imported_by_forkserver() -> bool:
    """Is this import the preload of :func:`multiprocessing.forkserver.main` (and not of any other
    process that happens to import this module)?"""
    frame = sys._getframe(1)
    while frame is not None:
        if frame.f_code.co_name == "main" and frame.f_globals.get("__name__") == "multiprocessing.forkserver":
            return True
        frame = frame.f_back
    return False


_arm_in_forkserver()
