"""relight / OpenLIME export: agrees with the real relight output and dequantises back within one step."""

from __future__ import annotations

import json

import numpy as np
import pytest
from numpy.testing import assert_allclose
from PIL import Image

from pipeline.errors import FormatError, ParameterError
from pipeline.io.export_common import RELIGHT_ORDER, display_planes, ptm_term_index
from pipeline.io.export_relight import INFO_KEYS, read_relight, relight_planes, render_relight, write_relight
from pipeline.io.result import open_result
from pipeline.luminance import linear_to_srgb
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
    """The display-referred planes of the (linear) result, before quantisation."""
    index = ptm_term_index(result.attrs["terms"], "ptm", RELIGHT_ORDER)
    gain = result.attrs["luminance_scale"] / 65535.0
    planes, _info = display_planes(result.read("coefficients")[index], result.read("rgb"), result.lights,
                                   gain=gain, encoding=result.attrs["encoding"], order=RELIGHT_ORDER)
    return planes.reshape(18, *planes.shape[2:])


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


@pytest.mark.parametrize("fmt", ["jpg", "png"])
def test_linear_fit_renders_with_relight_s_formula_like_tessera_s_srgb_render(result, tmp_path, fmt):
    # relight, OpenLIME and RTIViewer show sum_k base_k(l) coef_k as a display value: no conversion
    assert result.attrs["encoding"] == "linear"
    ptm = read_relight(write_relight(result, tmp_path / "rl", fmt=fmt))
    info = ptm.info
    assert info["encoding"] == "srgb" and info["tessera"]["planes_encoding"] == "srgb"
    assert info["tessera"]["fit_encoding"] == "linear" and info["tessera"]["conversion_rms_codes"] < 3
    layers = {"coefficients": result.read("coefficients"), "rgb": result.read("rgb")}
    gain = result.attrs["luminance_scale"] / 65535.0
    # a capture light (elevation 62 deg), overhead, and lights between the capture's
    lights = [tuple(result.lights[35]), (0.0, 0.0, 1.0), (0.5, -0.3, 0.81), (-0.2, 0.35, 0.915)]
    for light in lights:
        shown = 255 * np.clip(render_relight(ptm, light), 0, 1)  # the canvas clamps what the shader writes
        linear = np.clip(gain * relight(layers, light, RenderParams(mode="ptm")), 0, 1)
        ref = 255 * linear_to_srgb(linear)  # tessera's own sRGB render (its viewer's)
        # measured 0.4-1.5 codes mean (png), 1.2-1.8 (jpg q95), overhead the worst: the refit plus 8-bit planes
        assert np.abs(shown - ref).mean() < 3.0, (light, np.abs(shown - ref).mean())
        assert np.abs(255 * linear - ref).mean() > 20  # linear planes shown as display values: far off


def test_an_srgb_fit_is_exported_as_its_ptm_times_its_colour(result):
    index = ptm_term_index(result.attrs["terms"], "ptm", RELIGHT_ORDER)
    coef, rgb = result.read("coefficients")[index], result.read("rgb")
    planes, info = display_planes(coef, rgb, result.lights, gain=0.5, encoding="srgb", order=RELIGHT_ORDER)
    assert info["conversion"] == "none"
    assert_allclose(planes, 0.5 * coef[:, None].astype(np.float64) * np.clip(rgb, 0, None)[None], rtol=1e-12)
    assert_allclose(relight_planes(coef, rgb, gain=0.5), planes.reshape(18, *coef.shape[1:]), rtol=1e-12)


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
