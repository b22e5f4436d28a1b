"""``tessera bench api`` machinery on a short, small run (the real 20 x 60 s numbers are in BENCHMARKS.md)."""

from __future__ import annotations

import secrets

import pytest

from workers.bench.api import run_load, start_server, stop_server, to_markdown

pytestmark = pytest.mark.slow


def test_short_load_has_no_error_and_no_lost_upload(tmp_path):
    admin = secrets.token_urlsafe(8)
    proc, url = start_server(tmp_path, admin)
    try:
        report = run_load(url, admin, clients=3, seconds=2.0, file_bytes=4096, tus_bytes=16384, tus_chunk=8192)
    finally:
        stop_server(proc)
    assert report.errors == []
    assert report.lost == 0 and report.uploaded >= 3 * 5  # each round: 4 files + 1 tus upload per client
    assert len(report.latencies["PATCH /uploads (8 KiB)"]) >= 3 * 2
    text = to_markdown(report, "tessera bench api --clients 3 --seconds 2")
    assert "**0 errors**" in text and "0 lost" in text
    assert "| request | n | 429s | p50 | p90 | p99 | max |" in text
