"""HP PTM 1.2 LRGB writer and reader: header, bottom-up scanlines, round trip, rendering."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_array_equal

from pipeline.errors import FormatError, ParameterError
from pipeline.io.export_common import HP_ORDER, display_lrgb, ptm_term_index
from pipeline.io.export_ptm import ptm_lrgb_planes, quantize_ptm, read_ptm, render_ptm, write_ptm, write_ptm_arrays
from pipeline.io.result import open_result
from pipeline.luminance import linear_to_srgb
from pipeline.render import RenderParams, relight
from tests.pipeline.io.export_helpers import simulated_result


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    path, _ = simulated_result(tmp_path_factory.mktemp("sim") / "mosaic.zarr")
    return open_result(path)


def _gain(result):
    return result.attrs["luminance_scale"] / 65535.0


def test_header_is_ptm_1_2_lrgb(result, tmp_path):
    path = write_ptm(result, tmp_path / "m.ptm")
    lines = path.read_bytes().split(b"\n", 6)
    assert lines[0] == b"PTM_1.2" and lines[1] == b"PTM_FORMAT_LRGB"
    assert (int(lines[2]), int(lines[3])) == (131, 97)
    scales = [float(t) for t in lines[4].split()]
    biases = [int(t) for t in lines[5].split()]
    assert len(scales) == 6 and len(biases) == 6 and all(s > 0 for s in scales)
    assert all(0 <= b <= 255 for b in biases)
    assert len(lines[6]) == 9 * 131 * 97  # 6 coefficient + 3 colour bytes per pixel, nothing else


def test_round_trip_through_the_reader(result, tmp_path):
    ptm = read_ptm(write_ptm(result, tmp_path / "m.ptm"))
    index = ptm_term_index(result.attrs["terms"], "ptm", HP_ORDER)
    coef, rgb, gain, _info = display_lrgb(result.read("coefficients")[index], result.read("rgb"), result.lights,
                                          gain=_gain(result), encoding=result.attrs["encoding"])
    a, rgb8 = ptm_lrgb_planes(coef, rgb, gain=gain)
    assert_array_equal(ptm.rgb, rgb8)
    # integer bias, float scale: every coefficient within half its scale (rounding) of the float value
    err = np.abs(ptm.coefficients - a) / ptm.scale[:, None, None]
    assert err.max() <= 0.5 + 1e-4


def test_scanlines_are_stored_bottom_up(tmp_path):
    coef = np.zeros((6, 3, 2))
    coef[5] = [[0.1, 0.1], [0.5, 0.5], [0.9, 0.9]]  # constant term grows down the image
    rgb = np.ones((3, 3, 2))
    path = write_ptm_arrays(coef, rgb, tmp_path / "t.ptm", gain=1.0)
    data = path.read_bytes()
    body = data[len(data) - 9 * 6 :]
    first_pixel_a5 = body[5]  # a5 of the first stored pixel: the bottom-left one (0.9)
    ptm = read_ptm(path)
    assert first_pixel_a5 == ptm.raw[5, 2, 0] and ptm.raw[5, 2, 0] > ptm.raw[5, 0, 0]
    np.testing.assert_allclose(ptm.coefficients[5, :, 0] / 255, [0.1, 0.5, 0.9], atol=0.5 * ptm.scale[5] / 255 + 1e-6)


def test_rendering_of_a_linear_fit_matches_tessera_s_srgb_render(result, tmp_path):
    # RTIViewer shows L / 255 * RGB as display values: the file of a linear fit must hold sRGB values
    assert result.attrs["encoding"] == "linear"
    ptm = read_ptm(write_ptm(result, tmp_path / "m.ptm"))
    layers = {"coefficients": result.read("coefficients"), "rgb": result.read("rgb")}
    for light in ((0.0, 0.0, 1.0), (-0.4, 0.3, 0.866), (0.25, 0.1, 0.963)):
        ours = render_ptm(ptm, light)  # 0..255 as RTIViewer shows it
        linear = np.clip(_gain(result) * relight(layers, light, RenderParams(mode="ptm")), 0, 1)
        ref = 255 * linear_to_srgb(linear)  # what tessera's viewer shows
        # one luminance times one colour per pixel for three sRGB-encoded channels, 8-bit bytes:
        # measured 0.6-1.4 codes mean here (overhead the worst)
        assert np.abs(ours - ref).mean() < 3.0, light
        assert np.abs(255 * linear - ref).mean() > 20  # the linear planes, shown as display values, were not


def test_an_srgb_fit_is_written_as_it_is(result, tmp_path):
    index = ptm_term_index(result.attrs["terms"], "ptm", HP_ORDER)
    coef, rgb = result.read("coefficients")[index], result.read("rgb")
    out = display_lrgb(coef, rgb, result.lights, gain=0.7, encoding="srgb")
    assert out[0] is not coef and np.array_equal(out[0], coef) and np.array_equal(out[1], rgb) and out[2] == 0.7
    with pytest.raises(ParameterError, match="encoding: 'log' is not 'srgb' or 'linear'"):
        display_lrgb(coef, rgb, result.lights, gain=0.7, encoding="log")


def test_quantisation_keeps_zero_and_handles_constant_planes():
    a = np.zeros((6, 2, 2))
    a[0] = -3.0  # all negative
    a[1] = 7.0  # all positive
    raw, scale, bias = quantize_ptm(a)
    decoded = (raw - bias[:, None, None]) * scale[:, None, None]
    assert np.all(np.abs(decoded - a) <= scale[:, None, None] / 2 + 1e-12)
    assert bias[0] == 255 and bias[1] == 0
    with pytest.raises(ParameterError, match="NaN or Inf"):
        quantize_ptm(np.full((6, 2, 2), np.nan))


def test_reader_refuses_bad_files(tmp_path, result):
    bad = tmp_path / "bad.ptm"
    bad.write_bytes(b"PTM_1.1\nPTM_FORMAT_LRGB\n")
    with pytest.raises(FormatError, match="bad.ptm:1: expected 'PTM_1.2'"):
        read_ptm(bad)
    bad.write_bytes(b"PTM_1.2\nPTM_FORMAT_RGB\n")
    with pytest.raises(FormatError, match="bad.ptm:2: format 'PTM_FORMAT_RGB' is not supported"):
        read_ptm(bad)
    good = write_ptm(result, tmp_path / "m.ptm")
    bad.write_bytes(good.read_bytes()[:-10])
    with pytest.raises(FormatError, match="truncated"):
        read_ptm(bad)


def test_existing_file_is_not_overwritten(result, tmp_path):
    path = write_ptm(result, tmp_path / "m.ptm")
    before = path.read_bytes()
    with pytest.raises(ParameterError, match="exists; choose a new output path"):
        write_ptm(result, path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["m.ptm"]  # no temporary sibling left behind


def test_cli_export_ptm(run_cli, result, tmp_path):
    code, out, err = run_cli("export", result.path, "--format", "ptm", "--out", tmp_path / "a.ptm")
    assert code == 0, err
    assert read_ptm(tmp_path / "a.ptm").shape == (97, 131)
