"""`tessera bench scale` helpers: the table goes into its own section only; the reference is honest."""

from __future__ import annotations

import numpy as np

from workers.bench import scale


def test_write_section_replaces_only_the_scale_section(tmp_path):
    from workers.bench.common import write_section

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
    cap = scale.make_set(tmp_path / "set", 32, 12)
    ref = scale.reference(cap)
    import tifffile

    from pipeline.io.lp import read_lp

    lp = read_lp(cap / "lights.lp")
    stack = np.stack([tifffile.imread(cap / n) for n in lp.names])
    s = float(stack.mean(axis=-1).max())
    layers = scale.reference_kernel(stack, lp.lights, scale=s)
    # float32 sums over 1024 pixels of values ~1e-3: relative 1e-4 covers the summation order
    np.testing.assert_allclose(layers["g2"].sum(), ref["g2_sum"], rtol=1e-4)
    assert set(layers) == {"coefficients", "g2", "mean", "flags"}
    assert all(ref[k] >= 0 for k in ("read", "luminance", "pinv_product", "g2"))
