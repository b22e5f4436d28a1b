"""`tessera bench peer`'s sets and target lines (the timings themselves are the benchmark's, not a test's)."""

from __future__ import annotations

import numpy as np

from pipeline.io.capture import open_capture
from workers.bench.peer import make_sets
from workers.bench.peer_report import arithmetic_floor, products, summarise, targets


def test_the_sets_are_what_the_benchmark_says(tmp_path):
    sets = make_sets(tmp_path, [(24, 32), (40, 70)], 32)
    kinds = [(s["kind"], s["w"], s["h"]) for s in sets]
    assert kinds == [("jpeg", 32, 24), ("jpeg", 70, 40), ("tiff16", 32, 32), ("raw", 32, 32)]
    small, big, t16, raw = (open_capture(s["path"], decode=False) for s in sets)
    assert len(big) == 48 and big.shape == (40, 70) and big.dtype == np.uint8 and big.files[0].suffix == ".jpg"
    # the larger JPEG set is the first one mirror-tiled: its top-left corner shows the same image
    assert np.abs(big.read(5)[:24, :32].astype(int) - small.read(5).astype(int)).mean() < 3
    twin = open_capture(sets[0]["twin"], decode=False)
    assert twin.row_mapped and np.array_equal(twin.read(7), small.read(7))  # the JPEG's pixels, uncompressed
    assert t16.dtype == np.uint16 and not t16.row_mapped and raw.is_raw and raw.shape == (32, 32)


def _row(set_, pair, mpx, **kw):
    return {"set": set_, "pair": pair, "basis": "rbf" if pair == "default" else pair, "mpx": mpx, **kw}


def test_targets_say_met_or_not():
    rows = [_row("JPEG q95 2048x2048", "default", 4.2, speedup=1.1, speedup_cpu=0.9, s_per_mpx_image=0.8,
                 fit_peak_gb=1.0, fit_over_floor_twin=1.03),
            _row("JPEG q95 2048x2048", "ptm", 4.2, speedup=3.0),  # no target below 8 Mpx
            _row("JPEG q95 6000x4000", "ptm", 24.0, speedup=4.5, speedup_cpu=4.0),
            _row("JPEG q95 6000x4000", "default", 24.0, speedup=3.2, speedup_cpu=3.0, s_per_mpx_image=1.0,
                 fit_peak_gb=2.1)]
    lines = targets(rows)
    assert len(lines) == 7, lines
    assert "default `tessera fit` (rbf), JPEG q95 2048x2048 (wall; CPU-s 0.90x): **1.10x** (not met; target >= 2x)" \
        in lines[0]
    assert "6000x4000" in lines[1] and "(met; target >= 3x)" in lines[1]
    assert "--basis ptm`, JPEG q95 6000x4000" in lines[2] and "**4.50x** (not met; target >= 5x)" in lines[2]
    assert "peak memory" in lines[3] and "**2.10x** (not met; target <= 1.5x)" in lines[3]
    assert "**2.10 GB** (not met; target <= 2 GB)" in lines[4]
    assert "time per pixel" in lines[5] and "**1.25x** (not met; target <= 1.2x)" in lines[5]
    assert "**1.03x** (met; target <= 1.5x)" in lines[6]


def test_summary_ratios_are_medians_of_the_rounds_ratios():
    # three rounds on a shared machine: relight-cli 10, 30, 12 s against tessera 5, 10, 8 s. The
    # speed-up is the median of the rounds' ratios (2.0, 3.0, 1.5 -> 2.0), not the ratio of the
    # medians (12 / 8 = 1.5) nor their mean (2.17); a round with no profile value is left out
    def run(wall, cpu, **profile):
        return {"wall": wall, "cpu": cpu, "peak": 1e9, "profile": profile}

    spec = {"name": "JPEG q95 64x32", "h": 32, "w": 64}
    floor = [{"decode_s": d, "arith_s": {"rbf": 0.5, "ptm": 0.1}} for d in (1.0, 2.0, 3.0)]
    runs = {"fit:default": [run(5.0, 9.0, fit=1.0, total=4.0), run(10.0, 12.0, fit=3.0, total=9.0), run(8.0, 10.0)],
            "relight:default": [run(10.0, 18.0), run(30.0, 36.0), run(12.0, 40.0)],
            "fit:ptm": [run(2.0, 3.0)] * 3, "floor": floor, "twin": []}
    default, ptm = summarise(spec, runs)
    assert default["fit_s"] == 8.0 and default["relight_s"] == 12.0 and default["floor_s"] == 2.5
    assert default["speedup"] == 2.0
    assert default["speedup_cpu"] == 3.0  # 2.0, 3.0, 4.0
    assert default["fit_over_floor"] == 5.0 / 1.5  # the median of 5 / 1.5, 10 / 2.5, 8 / 3.5
    assert default["profile"]["fit"] == 2.0 and default["profile"]["setup"] is None  # never measured: "-", not NaN
    assert default["profile"]["outside"] == 1.0  # wall less run_fit's total, where measured
    assert "twin_s" not in default and "fit_over_floor_twin" not in default
    assert ptm["pair"] == "ptm" and ptm["floor_s"] == 2.1 and ptm["relight_s"] is None and "speedup" not in ptm


def test_the_floor_counts_each_basis_s_products():
    assert products("ptm", 48, 3) == [(6, 48)]
    assert products("hsh3", 48, 3) == [(9, 48)]
    assert products("rbf", 48, 3) == [(6, 48), (9, 144)]  # its eRTI layers' PTM and its projection
    assert 0 < arithmetic_floor("ptm", 48, 3, 1000, band=512) < arithmetic_floor("rbf", 48, 3, 200000, band=4096)


def test_a_peer_that_cannot_start_is_named_and_skipped(tmp_path):
    """A fresh machine has relight-cli's binary but not its Qt libraries: the benchmark says why and
    skips its columns instead of failing at the first call."""
    from workers.bench.peer import peer_missing

    assert peer_missing(tmp_path / "nowhere") == "is absent"
    broken = tmp_path / "relight-cli"
    broken.write_text("#!/bin/sh\necho 'relight-cli: error while loading shared libraries: libQt6Gui.so.6' >&2\n"
                      "exit 127\n")
    broken.chmod(0o755)
    assert "libQt6Gui.so.6" in peer_missing(broken)
    working = tmp_path / "ok"
    working.write_text("#!/bin/sh\necho usage\n")
    working.chmod(0o755)
    assert peer_missing(working) is None
