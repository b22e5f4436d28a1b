"""`tessera bench peer`'s sets and target lines (the timings themselves are the benchmark's, not a test's)."""

from __future__ import annotations

import numpy as np

from pipeline.io.capture import open_capture
from workers.bench.peer import make_sets, summarise, targets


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


def test_targets_say_met_or_not():
    rows = [{"set": "JPEG q95 2048x2048", "mpx": 4.2, "speedup": 1.1, "speedup_cpu": 0.9, "s_per_mpx_image": 0.8,
             "fit_peak_gb": 1.0, "fit_over_floor_twin": 1.03},
            {"set": "JPEG q95 6000x4000", "mpx": 24.0, "speedup": 3.2, "speedup_cpu": 3.0, "s_per_mpx_image": 1.0,
             "fit_peak_gb": 1.6}]
    lines = targets(rows)
    assert "JPEG q95 2048x2048 (wall; CPU-s 0.90x): **1.10x** (not met; target >= 2x)" in lines[0]
    assert "(met; target >= 3x)" in lines[1]
    assert "time per pixel" in lines[2] and "**1.25x** (not met; target <= 1.2x)" in lines[2]
    assert "peak memory" in lines[3] and "**1.60x** (not met; target <= 1.5x)" in lines[3]
    assert "**1.03x** (met; target <= 1.5x)" in lines[4]


def test_summary_ratios_are_medians_of_the_rounds_ratios():
    # three rounds on a shared machine: relight-cli 10, 30, 12 s against tessera 5, 10, 8 s. The
    # speed-up is the median of the rounds' ratios (2.0, 3.0, 1.5 -> 2.0), not the ratio of the
    # medians (12 / 8 = 1.5) nor their mean (2.17); a round with no profile value is left out
    def run(wall, cpu, **profile):
        return {"wall": wall, "cpu": cpu, "peak": 1e9, "profile": profile}

    spec = {"name": "JPEG q95 64x32", "h": 32, "w": 64}
    runs = {"fit": [run(5.0, 9.0, fit=1.0), run(10.0, 12.0, fit=3.0), run(8.0, 10.0)],
            "relight": [run(10.0, 18.0), run(30.0, 36.0), run(12.0, 40.0)],
            "floor": [{"decode_s": 1.0}, {"decode_s": 2.0}, {"decode_s": 3.0}], "twin": []}
    out = summarise(spec, runs)
    assert out["fit_s"] == 8.0 and out["relight_s"] == 12.0 and out["floor_s"] == 2.0
    assert out["speedup"] == 2.0
    assert out["speedup_cpu"] == 3.0  # 2.0, 3.0, 4.0
    assert out["profile"]["fit"] == 2.0 and out["profile"]["setup"] is None  # never measured: "-", not NaN
    assert out["twin_s"] is None and "fit_over_floor_twin" not in out
