"""Shared fixtures: where the real data is, where artifacts go, a CLI runner."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("TESSERA_SHARED", REPO.parent / "shared"))
DATA = SHARED / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not DATA.exists():
        pytest.fail(f"the shared data folder {DATA} is missing; set TESSERA_SHARED to the folder holding data/")
    return DATA


@pytest.fixture(scope="session")
def artifacts_dir() -> Path:
    out = Path(os.environ.get("TESSERA_TEST_ARTIFACTS", REPO / "test-artifacts"))
    out.mkdir(parents=True, exist_ok=True)
    return out


@pytest.fixture
def run_cli(capsys):
    """Run the ``tessera`` command line in-process; returns (exit code, stdout, stderr)."""
    from workers.cli import main

    def run(*args: str) -> tuple[int, str, str]:
        code = main([str(a) for a in args])
        captured = capsys.readouterr()
        return code, captured.out, captured.err

    return run
