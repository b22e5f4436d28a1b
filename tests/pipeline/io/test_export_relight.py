"""relight / OpenLIME export: agrees with the real relight output and dequantises back within one step."""

from __future__ import annotations

import json

import numpy as np
import pytest
from numpy.testing import assert_allclose
from PIL import Image

from pipeline.errors import FormatError, ParameterError
from pipeline.io.export_common import RELIGHT_ORDER, ptm_term_index
from pipeline.io.export_relight import INFO_KEYS, read_relight, relight_planes, render_relight, write_relight
from pipeline.io.result import open_result
from pipeline.render import RenderParams, relight
from tests.pipeline.io.export_helpers import simulated_result


@pytest.fixture(scope="module")
def fixture_dir(shared_data):
    return shared_data / "relight-ptm-fixture"


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    path, _ = simulated_result(tmp_path_factory.mktemp("sim") / "mosaic.zarr")
    return open_result(path)


def _expected_planes(result):
    index = ptm_term_index(result.attrs["terms"], "ptm", RELIGHT_ORDER)
    gain = result.attrs["luminance_scale"] / 65535.0
    return relight_planes(result.read("coefficients")[index], result.read("rgb"), gain=gain)


def test_reads_the_real_relight_fixture(fixture_dir):
    ptm = read_relight(fixture_dir)
    assert ptm.coefficients.shape == (18, 512, 512)
    assert ptm.lights.shape == (116, 3)
    # decoding by hand from the files: plane 3k + c is channel c of plane_k.jpg
    info = json.loads((fixture_dir / "info.json").read_text())
    texel = np.asarray(Image.open(fixture_dir / "plane_4.jpg"))[100, 200, 1]
    k = 3 * 4 + 1
    m = info["materials"][0]
    assert_allclose(ptm.coefficients[k, 100, 200], (texel / 255 - m["bias"][k]) * m["scale"][k], rtol=1e-5)


def test_fixture_renders_in_range_under_its_own_lights(fixture_dir):
    # if the plane / channel / basis order were misread, renderings would leave 0..1 everywhere
    from pipeline.io.export_common import HP_ORDER, ptm_weights

    ptm = read_relight(fixture_dir)
    planes = ptm.coefficients.astype(np.float64).reshape(6, 3, 512, 512)
    for light in ptm.lights[ptm.lights[:, 2] > 0.5][::9]:  # grazing lights extrapolate the PTM
        rendered = render_relight(ptm, light)
        assert np.mean((rendered > -0.05) & (rendered < 1.05)) > 0.98, light
        # the same planes read in HP's order (lu^2 first) fall outside for most pixels (measured 8-40 %
        # inside): the check above does tell the orders apart
        wrong = np.tensordot(ptm_weights(light[None, :2], HP_ORDER)[0], planes, axes=1)
        assert np.mean((wrong > -0.05) & (wrong < 1.05)) < 0.6, light
    overhead = render_relight(ptm, (0.0, 0.0, 1.0))
    assert 0.2 < overhead.mean() < 0.9


def test_export_has_the_keys_and_layout_of_the_fixture(result, fixture_dir, tmp_path):
    out = write_relight(result, tmp_path / "rl")
    ours = json.loads((out / "info.json").read_text())
    theirs = json.loads((fixture_dir / "info.json").read_text())
    for key in INFO_KEYS:
        assert key in ours and key in theirs
        assert type(ours[key]) is type(theirs[key]), key
    assert set(INFO_KEYS) >= set(theirs) - {"sigma"}  # sigma is only used by relight's RBF basis
    assert (ours["type"], ours["colorspace"], ours["format"], ours["nplanes"]) == ("ptm", "rgb", "jpg", 18)
    assert len(ours["lights"]) == 3 * len(result.attrs["lights"])
    assert len(ours["materials"][0]["scale"]) == len(ours["materials"][0]["bias"]) == 18
    assert sorted(p.name for p in out.glob("plane_*")) == [f"plane_{k}.jpg" for k in range(6)]
    assert Image.open(out / "plane_0.jpg").size == (131, 97)


def test_png_export_dequantises_within_one_step(result, tmp_path):
    out = write_relight(result, tmp_path / "rl", fmt="png")
    ptm = read_relight(out)
    expected = _expected_planes(result)
    step = np.asarray(ptm.info["materials"][0]["scale"]) / 255
    err = (ptm.coefficients - expected) / step[:, None, None]
    # lossless PNG: only the 8-bit rounding, at most half a step (the Done-when asks for one step)
    assert np.max(np.abs(err)) <= 0.5 + 1e-3
    # rounding, not truncation: the error is centred (truncation would average -0.5 step)
    assert abs(float(err.mean())) < 0.05


def test_jpeg_export_stays_close(result, tmp_path):
    ptm = read_relight(write_relight(result, tmp_path / "rl", quality=95))
    step = np.asarray(ptm.info["materials"][0]["scale"]) / 255
    err = np.abs(ptm.coefficients - _expected_planes(result)) / step[:, None, None]
    # JPEG q95 4:4:4 on this small, sharp-edged mosaic measured median 1.4 and 99th percentile 10 steps;
    # the bounds leave room for encoder versions, and catch a wrong channel or plane (tens of steps)
    assert np.median(err) <= 2.5 and np.percentile(err, 99) <= 14


def test_export_renders_like_pipeline_render(result, tmp_path):
    ptm = read_relight(write_relight(result, tmp_path / "rl", fmt="png"))
    layers = {"coefficients": result.read("coefficients"), "rgb": result.read("rgb")}
    gain = result.attrs["luminance_scale"] / 65535.0
    for light in ((0.0, 0.0, 1.0), (0.5, -0.3, 0.81)):
        ours = render_relight(ptm, light)
        ref = gain * relight(layers, light, RenderParams(mode="ptm"))
        # OpenLIME does not clip negatives, pipeline.render does: compare where the PTM is positive;
        # tolerance: 6 terms x half a step of planes whose scale is ~ the value range -> < 0.01
        pos = ours > 0.01
        assert np.max(np.abs(ours - ref)[pos]) < 0.01


def test_reader_errors_name_the_file(tmp_path, fixture_dir):
    with pytest.raises(FormatError, match="no info.json"):
        read_relight(tmp_path)
    (tmp_path / "info.json").write_text('{"width": 4,')
    with pytest.raises(FormatError, match="info.json:1: not valid JSON"):
        read_relight(tmp_path)
    info = json.loads((fixture_dir / "info.json").read_text())
    info["type"] = "rbf"
    (tmp_path / "info.json").write_text(json.dumps(info))
    with pytest.raises(FormatError, match="type 'rbf' colorspace 'rgb' is not supported"):
        read_relight(tmp_path)
    info["type"] = "ptm"
    (tmp_path / "info.json").write_text(json.dumps(info))
    with pytest.raises(FormatError, match="plane_0.jpg: missing"):
        read_relight(tmp_path)


def test_non_ptm_basis_is_refused(result, tmp_path):
    with pytest.raises(ParameterError, match="basis: this format stores a 6-term PTM.*'hsh2'"):
        ptm_term_index(["H00", "H1-1", "H10", "H11"], "hsh2")
    with pytest.raises(ParameterError, match="format: 'gif' is not one relight reads"):
        write_relight(result, tmp_path / "x", fmt="gif")
    assert not (tmp_path / "x").exists()


def test_cli_export_relight(run_cli, result, tmp_path):
    code, out, err = run_cli("export", result.path, "--format", "relight", "--out", tmp_path / "rl")
    assert code == 0, err
    assert read_relight(tmp_path / "rl").coefficients.shape == (18, 97, 131)
