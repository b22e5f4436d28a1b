"""`tessera bench scale` helpers: the table goes into its own section only; the reference is honest."""

from __future__ import annotations

import numpy as np
import pytest

from workers.bench import scale, scale_reference
from workers.bench.common import median, write_section


def test_write_section_replaces_only_the_scale_section(tmp_path):
    md = tmp_path / "BENCHMARKS.md"
    md.write_text("# b\n\n## scale (issue 5)\n\nold\n\n## accuracy (issue 6)\n\nkeep me\n")
    write_section("scale", "new table\n", md)
    text = md.read_text()
    assert "new table" in text and "old" not in text
    assert text.startswith("# b\n\n## scale (issue 5)\n")
    assert text.endswith("## accuracy (issue 6)\n\nkeep me\n")
    write_section("stitch", "appended", md)  # a missing section is appended
    assert md.read_text().endswith("## stitch\n\nappended\n\n")


def test_reference_and_reference_kernel_agree(tmp_path):
    import time

    cap = scale_reference.make_set(tmp_path / "set", 32, 12)
    t0 = time.perf_counter()
    ref = scale_reference.reference(cap)
    wall = time.perf_counter() - t0
    import tifffile

    from pipeline.io.lp import read_lp

    lp = read_lp(cap / "lights.lp")
    stack = np.stack([tifffile.imread(cap / n) for n in lp.names])
    s = float(stack.mean(axis=-1).max())
    layers = scale_reference.reference_kernel(stack, lp.lights, scale=s)
    # float32 sums over 1024 pixels of values ~1e-3: relative 1e-4 covers the summation order
    np.testing.assert_allclose(layers["g2"].sum(), ref["g2_sum"], rtol=1e-4)
    assert set(layers) == {"coefficients", "g2", "mean", "flags"}
    # the steps' timings partition the reference's total, which lies within the call's wall time
    steps = ("read", "luminance", "pinv_product", "g2")
    assert sum(ref[k] for k in steps) == pytest.approx(ref["total"], abs=1e-9)
    assert 0 < ref["total"] <= wall and ref["read"] > 0


def test_table_reports_the_median_of_paired_ratios():
    refs = [{"wall": 4.0}, {"wall": 3.0}, {"wall": 5.0}]
    fits = [{"wall": 5.0}, {"wall": 6.0}, {"wall": 6.0}]
    # pairs' ratios 1.25, 2.0, 1.2: their median 1.25; not the ratio of the medians (6 / 4 = 1.5)
    # nor their mean (1.48)
    assert scale.paired_ratio(fits, refs) == 1.25
    row = {"size": 2048, "bytes": 1.2e9, "disk_MBps": 1000.0, "tiff_read_s": 0.3, "ref_s": 4.0, "ref_peak": 2e9,
           "fit_s": 6.0, "fit_peak": 1e9, "ingest_s": 7.0, "ingest_peak": 1e9,
           "fit_ref_ratio": scale.paired_ratio(fits, refs),
           "pairs": [[r["wall"], f["wall"]] for r, f in zip(refs, fits)]}
    md = scale.render_markdown({"2048": row}, [], {"cores": 2, "mem_GBps": 20.0, "mem_total": 25e9}, "cmd")
    assert "| 1.25 |" in md and "**1.25x**" in md  # not fit_s / ref_s = 1.50
    assert "4.00 / 5.00, 3.00 / 6.00, 5.00 / 6.00" in md


def test_median_skips_missing_values_and_has_none_of_nothing():
    # a benchmark's row may lack a value (a profile key absent, a peer not installed): the median is
    # of the values measured, and of none at all None (the table's "-"), never NaN
    assert median([3.0, None, 1.0, 2.0]) == 2.0
    assert median([4.0, 1.0]) == 2.5
    assert median([None, None]) is None and median([]) is None
