"""The display refit's fused kernels (pipeline.fastdisplay) against the numpy path of
pipeline.io.export_common, which stays its definition: the same planes, colours and conversion
figures, on renderings that cross the sRGB curve's knee, clip at white and are black."""

from __future__ import annotations

import numpy as np
import pytest

import pipeline.io.export_common as ec
from pipeline import fastdisplay
from pipeline.luminance import linear_to_srgb

pytestmark = pytest.mark.skipif(not fastdisplay.available(), reason="numba is not installed")


def _fit(h: int = 23, w: int = 31):
    """A linear fit's PTM and colour whose renderings span black, the knee and over-white."""
    rng = np.random.default_rng(4)
    coef = np.zeros((6, h, w), np.float32)
    coef[5] = rng.uniform(0.0005, 1.3, (h, w))  # from below the knee (0.0031308) to clipped
    coef[:5] = rng.normal(0, 0.08, (5, h, w))
    rgb = rng.uniform(0.5, 1.5, (3, h, w)).astype(np.float32)
    rgb[:, :2, :2] = 0  # black: the colour's least squares has nothing to fit
    rgb[0, 5, 5] = -0.2  # a negative channel counts as 0
    th = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    lights = np.stack([np.cos(th) * 0.7, np.sin(th) * 0.7, np.full(24, np.sqrt(1 - 0.49))], axis=1)
    return coef, rgb, lights


def _numpy_path(monkeypatch, fn, *args, **kwargs):
    with monkeypatch.context() as m:
        m.setattr(fastdisplay, "available", lambda: False)  # as where numba is missing
        return fn(*args, **kwargs)


@pytest.mark.parametrize("gain", [1.0, 0.37])
def test_the_fused_planes_are_the_numpy_refit(monkeypatch, gain):
    coef, rgb, lights = _fit()
    fused, info = ec.display_planes(coef, rgb, lights, gain=gain, encoding="linear")
    ref, ref_info = _numpy_path(monkeypatch, ec.display_planes, coef, rgb, lights, gain=gain, encoding="linear")
    np.testing.assert_allclose(fused, ref, rtol=0, atol=1e-6)
    assert info == ref_info
    assert np.isfinite(fused).all()


def test_the_fused_lrgb_is_the_numpy_refit(monkeypatch):
    coef, rgb, lights = _fit()
    lum, colour, gain, info = ec.display_lrgb(coef, rgb, lights, gain=0.8, encoding="linear")
    r_lum, r_colour, r_gain, r_info = _numpy_path(monkeypatch, ec.display_lrgb, coef, rgb, lights, gain=0.8,
                                                  encoding="linear")
    np.testing.assert_allclose(lum, r_lum, rtol=0, atol=1e-6)
    np.testing.assert_allclose(colour, r_colour, rtol=0, atol=1e-6)
    assert (gain, info) == (r_gain, r_info)
    assert (colour[:, :2, :2] == 0).all()


def test_the_curve_s_table_is_within_1e_6_of_the_curve():
    lut = fastdisplay.srgb_table()
    x = np.concatenate([np.linspace(0, 1, 200_001), np.linspace(0.0030, 0.0032, 20_001), [0.0031308, 0.00313, 0.0031316, -1.0, 2.0, np.nan]])
    got = np.array([fastdisplay._encode(v, lut) for v in x])
    want = np.nan_to_num(linear_to_srgb(x), nan=0.0)
    assert np.abs(got - want).max() < 1e-6
