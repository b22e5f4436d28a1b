"""What the command line's start costs, measured: the imports kept lazy (``# lazy:`` in the
sources) are what keep it short. A command's help must print within :data:`START_LIMIT_S` of a bare
interpreter's start, each the median of several runs in this test (so a loaded machine slows both)."""

from __future__ import annotations

import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest

TESSERA = Path(sys.executable).with_name("tessera")
#: the most ``tessera --help`` (or ``tessera fit --help``) may take over ``python -c pass``, in seconds
START_LIMIT_S = 3.0
RUNS = 5


def _median_wall(cmd: list[str]) -> float:
    walls = []
    for _ in range(RUNS):
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=120)
        walls.append(time.perf_counter() - t0)
    return statistics.median(walls)


@pytest.mark.parametrize("args", [["--help"], ["fit", "--help"]], ids=["tessera", "fit"])
def test_help_starts_within_the_stated_time_of_a_bare_interpreter(args):
    if not TESSERA.is_file():
        pytest.fail(f"{TESSERA} is missing: install the project (make install)")
    bare = _median_wall([sys.executable, "-c", "pass"])
    cli = _median_wall([str(TESSERA), *args])
    assert cli - bare < START_LIMIT_S, f"tessera {' '.join(args)}: {cli:.2f} s against {bare:.2f} s for python -c pass"
