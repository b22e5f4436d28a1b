"""workers.fastexit: a finished command ends with its exit code, its output and its cleanups, and
without the interpreter's teardown; the local workers' server ends the same way."""

from __future__ import annotations

import multiprocessing
import os
import subprocess
import sys
import textwrap

import pytest

from workers import fastexit

# a module-level object whose __del__ runs only in the interpreter's teardown, an atexit callback,
# a non-daemon thread still working, and 1 MB of buffered output without a newline
SCRIPT = textwrap.dedent("""
    import atexit, sys, threading, time
    from pathlib import Path
    out = Path(sys.argv[1])

    class Teardown:
        def __del__(self):
            sys.stderr.write("teardown ran\\n")

    KEEP = Teardown()
    atexit.register(lambda: (out / "atexit").write_text("ran"))

    def late():
        time.sleep(0.3)
        (out / "thread").write_text("ran")

    threading.Thread(target=late).start()
    sys.stdout.write("x" * (1 << 20))
    if sys.argv[2] == "leave":
        from workers.fastexit import leave
        leave(3)
    sys.exit(3)
""")


@pytest.mark.parametrize("how", ["leave", "exit"])
def test_leave_keeps_code_output_threads_and_atexit(tmp_path, how):
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path), how], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 3
    assert proc.stdout == "x" * (1 << 20)  # flushed, nothing lost
    assert (tmp_path / "atexit").read_text() == "ran"
    assert (tmp_path / "thread").read_text() == "ran"  # joined before the process ended
    # the control (sys.exit) shows the teardown runs otherwise: leave() skips just that
    assert ("teardown ran" in proc.stderr) == (how == "exit")


def _probe(queue) -> None:
    from workers import fastexit as fe

    queue.put((fe._ARMED_PID, os.getppid(), fe.forkserver_armed()))


@pytest.mark.skipif("forkserver" not in multiprocessing.get_all_start_methods(), reason="no forkserver here")
def test_armed_in_the_forkserver_only():
    """The forkserver that preloads the module leaves when it ends; no other process is changed."""
    code = textwrap.dedent("""
        import multiprocessing as mp, sys
        sys.path.insert(0, sys.argv[1])
        from test_fastexit import _probe
        if __name__ == "__main__":
            ctx = mp.get_context("forkserver")
            ctx.set_forkserver_preload(["workers.fastexit"])
            q = ctx.Queue()
            p = ctx.Process(target=_probe, args=(q,))
            p.start()
            print(*q.get())
            p.join()
            import workers.fastexit as fe
            print(fe.forkserver_armed())
    """)
    proc = subprocess.run([sys.executable, "-c", code, os.path.dirname(__file__)], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    first, second = proc.stdout.splitlines()
    armed_pid, parent, armed = first.split()
    assert armed_pid == parent  # armed in the server the child was forked from
    assert armed == "True"
    assert second == "False"  # the process that started the server is not armed
    assert not fastexit.forkserver_armed()  # nor is this one, which imported the module
