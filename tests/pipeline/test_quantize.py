"""Scale/bias quantisation (thesis §4.2 at 16 bit; relight/OpenLIME convention at 8 bit)."""

from __future__ import annotations

import json
import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from pipeline.errors import ParameterError
from pipeline.quantize import dequantize8, dequantize16, plane_range, quantize8, quantize16


def _planes(rng, k=6, shape=(37, 29)):
    # planes with very different ranges and offsets, as PTM coefficients have
    base = rng.normal(size=(k, *shape))
    return base * np.logspace(-3, 1, k)[:, None, None] + np.linspace(-2, 5, k)[:, None, None]


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_quantize16_round_trip_within_half_lsb(dtype):
    rng = np.random.default_rng(0)
    p = _planes(rng).astype(dtype)
    q = quantize16(p)
    assert q.values.dtype == np.uint16 and q.values.shape == p.shape
    # the thesis's encoding p_q = (p_raw - b) * s with b = min and s = 65535 / range
    lo, hi = plane_range(p)
    assert_allclose(q.bias, lo)
    assert_allclose(q.scale, 65535.0 / (hi - lo))
    assert q.values.min(axis=(1, 2)).tolist() == [0] * 6
    assert q.values.max(axis=(1, 2)).tolist() == [65535] * 6
    back = dequantize16(q.values, q.scale, q.bias, dtype=np.float64)
    lsb = 1.0 / q.scale[:, None, None]
    # rounding to nearest gives at most half an LSB; a float32 input adds its own representation
    # error (relative 6e-8 of values up to ~15), far below an LSB, so 0.5 LSB + 1e-6 is the bound
    assert np.all(np.abs(back - p) <= 0.5 * lsb + 1e-6)


def test_quantize_blocks_with_global_range_match_whole():
    rng = np.random.default_rng(1)
    p = _planes(rng, shape=(40, 33))
    lo, hi = plane_range(p)
    whole = quantize16(p)
    top = quantize16(p[:, :17], lo=lo, hi=hi)
    bottom = quantize16(p[:, 17:], lo=lo, hi=hi)
    assert_array_equal(np.concatenate([top.values, bottom.values], axis=1), whole.values)
    assert_allclose(top.scale, whole.scale)
    w8 = quantize8(p)
    b8 = quantize8(p[:, 5:], lo=lo, hi=hi)
    assert_array_equal(b8.values, w8.values[:, 5:])


def test_quantize_constant_plane_decodes_exactly():
    p = np.full((2, 8, 8), 0.25)
    p[1] = -3.0
    q = quantize16(p)
    assert_array_equal(q.values, 0)
    assert_allclose(dequantize16(q.values, q.scale, q.bias, dtype=np.float64), p)
    q8 = quantize8(p)
    assert_allclose(dequantize8(q8.values, q8.scale, q8.bias, dtype=np.float64), p)


@pytest.mark.parametrize("shared", [False, True])
def test_quantize8_round_trip_within_half_lsb(shared):
    rng = np.random.default_rng(2)
    p = _planes(rng)
    q = quantize8(p, shared_scale=shared)
    assert q.values.dtype == np.uint8
    if shared:
        assert np.all(q.scale == q.scale[0])
    back = dequantize8(q.values, q.scale, q.bias, dtype=np.float64)
    lsb = q.scale[:, None, None] / 255.0
    assert np.all(np.abs(back - p) <= 0.5 * lsb + 1e-12)


def test_quantize8_agrees_with_relight_fixture_convention(shared_data):
    # relight writes coef = (texel/255 - bias) * scale. Decode the real planes with its numbers,
    # re-encode with the range those numbers imply (lo = -bias*scale, hi = lo + scale): the texels
    # must come back exactly, which holds only if our (scale, bias) meaning is relight's.
    import cv2

    FIXTURE = shared_data / "relight-ptm-fixture"
    info = json.loads((FIXTURE / "info.json").read_text())
    mat = info["materials"][0]
    scale = np.asarray(mat["scale"][:3])
    bias = np.asarray(mat["bias"][:3])
    img = cv2.imread(str(FIXTURE / "plane_0.jpg"), cv2.IMREAD_COLOR)[:64, :64, ::-1]
    texels = np.moveaxis(img, -1, 0)
    coef = dequantize8(texels, scale, bias, dtype=np.float64)
    lo = -bias * scale
    q = quantize8(coef, lo=lo, hi=lo + scale)
    assert_array_equal(q.values, texels)
    assert_allclose(q.scale, scale)
    assert_allclose(q.bias, bias, atol=1e-12)


def test_quantize_rejects_nan_and_bad_shapes():
    p = np.zeros((3, 4, 4))
    p[1, 2, 2] = np.nan
    with pytest.raises(ParameterError, match="NaN or Inf"):
        quantize16(p)
    with pytest.raises(ParameterError, match=r"\(K, row, col\)"):
        quantize8(np.zeros(5))
    with pytest.raises(ParameterError, match="one per plane"):
        dequantize16(np.zeros((2, 3, 3), np.uint16), [1.0], [0.0])
    with pytest.raises(ParameterError, match="hi must be >= lo"):
        quantize16(np.zeros((1, 2, 2)), lo=1.0, hi=0.0)
