"""Camera raw through rawpy: linear 16-bit, one white balance for the whole set, no auto-brightness.

No camera raw files ship with the project, so the tests write minimal DNGs (a Bayer mosaic with the
DNG tags LibRaw needs) with tifffile (:func:`pipeline.io.dng.write_dng`).
"""

from __future__ import annotations

import numpy as np

from pipeline.io.capture import open_capture
from pipeline.io.dng import write_dng
from pipeline.io.lp import write_lp


def test_raw_set_is_linear_16bit_with_one_white_balance(tmp_path):
    folder = tmp_path / "raw"
    folder.mkdir()
    # levels near the D65 white (identity colour matrix: camera RGB = XYZ), so sRGB is positive;
    # image 2 has twice the light of image 1; image 3 the same light as 1 but another as-shot white
    write_dng(folder / "a.dng", (950, 1000, 1090))
    write_dng(folder / "b.dng", (1900, 2000, 2180))
    write_dng(folder / "c.dng", (950, 1000, 1090), as_shot_neutral=(0.5, 1, 0.8))
    write_lp(folder / "lights.lp", ["a.dng", "b.dng", "c.dng"],
             np.array([[0, 0, 1.0], [0.5, 0, np.sqrt(0.75)], [0, 0.5, np.sqrt(0.75)]]))
    cs = open_capture(folder)
    assert cs.is_raw and cs.encoding == "linear"
    assert cs.dtype == np.uint16 and cs.channels == 3 and cs.shape == (32, 48)
    a, b, c = (cs.read(i)[4:-4, 4:-4].reshape(-1, 3).mean(0) for i in range(3))
    assert np.all(a > 1000) and np.all(b < 65535)  # not clipped: the test measures linearity
    # linear, no auto-brightness: twice the raw signal is twice the output (0.5% for rounding
    # and demosaicing at the flat field's edges)
    np.testing.assert_allclose(b / a, 2.0, rtol=5e-3)
    # one white balance for the set: c's own as-shot white is ignored, so c develops like a
    np.testing.assert_allclose(c, a, rtol=1e-3)
