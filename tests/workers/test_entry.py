"""The ``tessera`` console script's module (:mod:`workers.entry`): how its process ends."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

#: the script, run in a process that notes the interpreter's teardown (an object freed only then)
SCRIPT = """
import builtins, os, sys

class Probe:
    def __del__(self, write=os.write):
        write(2, b"torn down\\n")

builtins.teardown_probe = Probe()
import workers.entry
sys.argv = ["tessera", *sys.argv[1:]]
workers.entry.run()
"""


def _script(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", SCRIPT, *args], cwd=cwd, capture_output=True, text=True,
                          timeout=120, env={**os.environ, "PYTHONPATH": str(REPO)})


def test_a_returned_command_ends_with_its_code_and_output_without_the_teardown(tmp_path):
    done = _script("--help", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "Usage: tessera" in done.stdout and done.stdout.rstrip().endswith("─╯")  # all of it, flushed
    assert "torn down" not in done.stderr

    refused = _script("check", "nosuch", cwd=tmp_path)
    assert refused.returncode == 2
    assert refused.stderr.startswith("tessera: error: nosuch: ") and refused.stderr.count("\n") == 1, refused.stderr


def test_a_command_that_raises_exits_as_python_does(tmp_path):
    # --debug re-raises: the traceback is shown and the interpreter tears down as usual
    raised = _script("--debug", "check", "nosuch", cwd=tmp_path)
    assert raised.returncode == 1
    assert "Traceback" in raised.stderr and "torn down" in raised.stderr
