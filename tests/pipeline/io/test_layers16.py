"""16-bit layers (thesis §4.2): write, reopen, compare within one 16-bit step."""

from __future__ import annotations

import json

import numpy as np
import pytest
import tifffile
from numpy.testing import assert_array_equal

from pipeline.errors import FormatError, ParameterError
from pipeline.io.layers16 import read_layers16, write_layers16, write_layers16_arrays
from pipeline.io.result import open_result, write_result

TERMS = ["lu2", "lv2", "lulv", "lu", "lv", "1"]


def _layers(rng, k=6, h=24, w=31):
    coef = (rng.normal(size=(k, h, w)) * np.linspace(0.05, 0.6, k)[:, None, None]).astype(np.float32)
    rgb = rng.uniform(0.4, 1.6, size=(3, h, w)).astype(np.float32)
    rgb /= rgb.mean(axis=0, keepdims=True)
    g2 = (rng.gamma(0.5, 1e-3, size=(h, w))).astype(np.float32)
    g3 = (g2 ** 1.5).astype(np.float32)
    return {"coefficients": coef, "rgb": rgb, "g2": g2, "g3": g3,
            "mean": coef[5].copy(), "normals": np.stack([np.zeros((h, w)), np.zeros((h, w)), np.ones((h, w))]).astype(np.float32)}


def _check_within_lsb(back, meta, layers):
    for name in ("coefficients", "rgb", "g2", "g3"):
        scale = np.asarray(meta[name]["scale"])
        lsb = (1.0 / scale).reshape((-1, 1, 1) if back[name].ndim == 3 else (1, 1))
        err = np.abs(back[name].astype(np.float64) - layers[name].astype(np.float64))
        # rounding gives <= 0.5 LSB; decoding to float32 adds at most one float32 ulp of the
        # value (<= 2e-7 relative), so one LSB is a safe bound and 0.5 LSB + ulp is the exact one
        ulp = np.spacing(np.abs(layers[name]).astype(np.float32)).astype(np.float64) * 2
        assert np.all(err <= 0.5 * lsb + ulp), name
        assert np.all(err <= lsb), name


def test_write_layers16_from_result_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    layers = _layers(rng)
    res_path = write_result(tmp_path / "r.zarr", layers,
                            {"basis": "ptm", "terms": TERMS, "luminance_scale": 61234.0, "bit_depth": 16,
                             "encoding": "linear"})
    out = write_layers16(open_result(res_path), tmp_path / "l16")
    names = sorted(p.name for p in out.iterdir())
    assert names == ["coefficients_0-2.tif", "coefficients_3-5.tif", "g2.tif", "g3.tif", "layers16.json", "rgb.tif"]
    meta = json.loads((out / "layers16.json").read_text())
    # the thesis's 12 numbers for the six coefficient planes
    assert len(meta["coefficients"]["scale"]) == 6 and len(meta["coefficients"]["bias"]) == 6
    assert meta["terms"] == TERMS and meta["luminance_scale"] == 61234.0
    # p0, p1, p2 are the R, G, B channels of the first 16-bit TIFF (fig. 4.2a)
    img = tifffile.imread(out / "coefficients_0-2.tif")
    assert img.shape == (24, 31, 3) and img.dtype == np.uint16
    assert img[..., 0].min() == 0 and img[..., 0].max() == 65535
    expected_p1 = np.rint((layers["coefficients"][1].astype(np.float64) - meta["coefficients"]["bias"][1])
                          * meta["coefficients"]["scale"][1])
    assert_array_equal(img[..., 1], expected_p1.astype(np.uint16))
    assert tifffile.imread(out / "g2.tif").shape == (24, 31)
    back, meta2 = read_layers16(out)
    assert sorted(back) == ["coefficients", "g2", "g3", "rgb"]
    assert back["coefficients"].dtype == np.float32
    _check_within_lsb(back, meta2, layers)
    # no temporary sibling left behind
    assert sorted(p.name for p in tmp_path.iterdir()) == ["l16", "r.zarr"]


def test_layers16_basis_with_nine_terms_pads_last_file(tmp_path):
    rng = np.random.default_rng(4)
    layers = _layers(rng, k=9)
    layers["coefficients"] = layers["coefficients"][:8]  # 8 terms: files of 3, 3, 2 (+1 zero plane)
    out = write_layers16_arrays({k: layers[k] for k in ("coefficients", "g2")}, tmp_path / "l16")
    assert (out / "coefficients_6-8.tif").is_file()
    assert_array_equal(tifffile.imread(out / "coefficients_6-8.tif")[..., 2], 0)
    back, _ = read_layers16(out)
    assert back["coefficients"].shape == (8, 24, 31) and "rgb" not in back


def test_layers16_bad_input_leaves_nothing(tmp_path):
    rng = np.random.default_rng(5)
    layers = _layers(rng)
    layers["g2"] = layers["g2"][:10]
    with pytest.raises(ParameterError, match=r"g2: expected shape \(24, 31\)"):
        write_layers16_arrays(layers, tmp_path / "l16")
    assert list(tmp_path.iterdir()) == []
    bad = _layers(rng)
    bad["g3"][3, 4] = np.inf
    with pytest.raises(ParameterError, match="NaN or Inf"):
        write_layers16_arrays(bad, tmp_path / "l16")
    assert list(tmp_path.iterdir()) == []


def test_layers16_refuses_existing_and_reports_broken_folders(tmp_path):
    rng = np.random.default_rng(6)
    out = write_layers16_arrays(_layers(rng), tmp_path / "l16")
    with pytest.raises(ParameterError, match="exists"):
        write_layers16_arrays(_layers(rng), out)
    (out / "g3.tif").unlink()
    with pytest.raises(FormatError, match=r"g3\.tif: missing"):
        read_layers16(out)
    with pytest.raises(FormatError, match="no layers16.json"):
        read_layers16(tmp_path)
