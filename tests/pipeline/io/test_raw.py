"""Camera raw through rawpy: linear 16-bit, one white balance for the whole set, no auto-brightness;
OpenCV's demosaics against LibRaw's development.

No camera raw files ship with the project, so the tests write minimal DNGs (a Bayer mosaic with the
DNG tags LibRaw needs) with tifffile (:func:`pipeline.io.dng.write_dng`), in several CFA layouts.
"""

from __future__ import annotations

import colour_demosaicing
import cv2
import numpy as np
import pytest
import rawpy

from pipeline.io.capture import open_capture
from pipeline.demosaic import demosaic
from pipeline.io.dng import LAYOUTS, SRGB_CAMERA, WHITE_LEVEL, mosaic, write_dng
from pipeline.io.images import read_image
from pipeline.io.lp import write_lp
from pipeline.io.raw import DEMOSAICS, RawSettings, bayer_layout, develop_raw


def _scene(h: int = 96, w: int = 128, seed: int = 0) -> np.ndarray:
    """A smooth colour image (a cubic upsampling of random colours) in DNG levels."""
    base = np.random.default_rng(seed).random((h // 16, w // 16, 3))
    rgb = cv2.resize(base, (w, h), interpolation=cv2.INTER_CUBIC)
    return np.clip(rgb * 9000 + 800, 0, WHITE_LEVEL).astype(np.uint16)


@pytest.mark.parametrize("demosaic", DEMOSAICS)
def test_raw_set_is_linear_16bit_with_one_white_balance(tmp_path, demosaic):
    folder = tmp_path / "raw"
    folder.mkdir()
    # levels near the D65 white (identity colour matrix: camera RGB = XYZ), so sRGB is positive;
    # image 2 has twice the light of image 1; image 3 the same light as 1 but another as-shot white
    write_dng(folder / "a.dng", (950, 1000, 1090))
    write_dng(folder / "b.dng", (1900, 2000, 2180))
    write_dng(folder / "c.dng", (950, 1000, 1090), as_shot_neutral=(0.5, 1, 0.8))
    write_lp(folder / "lights.lp", ["a.dng", "b.dng", "c.dng"],
             np.array([[0, 0, 1.0], [0.5, 0, np.sqrt(0.75)], [0, 0.5, np.sqrt(0.75)]]))
    cs = open_capture(folder, demosaic=demosaic)
    assert cs.is_raw and cs.encoding == "linear" and cs.development["demosaic"] == demosaic
    assert cs.dtype == np.uint16 and cs.channels == 3 and cs.shape == (32, 48)
    a, b, c = (cs.read(i)[4:-4, 4:-4].reshape(-1, 3).mean(0) for i in range(3))
    assert np.all(a > 1000) and np.all(b < 65535)  # not clipped: the test measures linearity
    # linear, no auto-brightness: twice the raw signal is twice the output (0.5% for rounding
    # and demosaicing at the flat field's edges)
    np.testing.assert_allclose(b / a, 2.0, rtol=5e-3)
    # one white balance for the set: c's own as-shot white is ignored, so c develops like a
    np.testing.assert_allclose(c, a, rtol=1e-3)


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("matrix", ["identity", "srgb"])
def test_opencv_bilinear_is_libraws_own_linear_development(tmp_path, layout, matrix):
    """Black level, white balance, 16-bit scale, CFA layout and colour matrix read from the file and
    applied as LibRaw applies them: OpenCV's bilinear demosaic gives LibRaw's LINEAR demosaic's
    image to a few levels of 65535 (LibRaw rounds its matrix product down)."""
    rgb = _scene()
    path = write_dng(tmp_path / f"{layout}.dng", rgb, layout=layout, black_level=256, as_shot_neutral=(0.6, 1, 0.8),
                     color_matrix=SRGB_CAMERA if matrix == "srgb" else None)
    with rawpy.imread(str(path)) as raw:
        assert bayer_layout(raw) == layout
        wb = tuple(raw.camera_whitebalance)
        ref = raw.postprocess(gamma=(1, 1), no_auto_bright=True, output_bps=16, use_camera_wb=False,
                              use_auto_wb=False, user_wb=list(wb), output_color=rawpy.ColorSpace.sRGB,
                              adjust_maximum_thr=0.0, demosaic_algorithm=rawpy.DemosaicAlgorithm.LINEAR)
    with rawpy.imread(str(path)) as raw:
        got = develop_raw(raw, RawSettings(white_balance=wb, demosaic="bilinear"), dng=True)
    assert got.dtype == np.uint16 and got.shape == ref.shape
    inner = (slice(2, -2), slice(2, -2))  # the borders: each library extends the mosaic its own way
    diff = got[inner].astype(np.int64) - ref[inner]
    assert ref[inner].mean() > 10000
    assert np.abs(diff).max() <= 8
    assert np.abs(diff.reshape(-1, 3).mean(0)).max() <= 2


@pytest.mark.parametrize("layout", ["RGGB", "BGGR"])
@pytest.mark.parametrize("demosaic", DEMOSAICS)
def test_each_demosaic_recovers_the_image_in_each_layout(tmp_path, layout, demosaic):
    """With camera RGB = linear sRGB and a neutral white, the developed image is the mosaicked one
    (times 65535 / 16383): the colours in their channels, the detail within each method's error."""
    rgb = _scene(seed=1)
    path = write_dng(tmp_path / "x.dng", rgb, layout=layout, color_matrix=SRGB_CAMERA)
    got = read_image(path, raw=RawSettings(white_balance=(1.0, 1.0, 1.0, 1.0), demosaic=demosaic))
    truth = rgb.astype(np.float64) * 65535 / WHITE_LEVEL
    inner = (slice(4, -4), slice(4, -4))
    np.testing.assert_allclose(got[inner].reshape(-1, 3).mean(0), truth[inner].reshape(-1, 3).mean(0), rtol=0.01)
    err = got[inner].astype(np.float64) - truth[inner]
    psnr = 10 * np.log10(65535.0 ** 2 / np.mean(err ** 2))
    assert psnr > 40, psnr  # R and B swapped (the other layout's code) gives about 20 dB


@pytest.mark.parametrize("layout", ["RGGB", "BGGR"])
def test_menon_is_colour_demosaicings_menon2007(layout):
    """The numba kernel (in bands of rows on threads) gives colour-demosaicing's Menon 2007
    (scipy, float64, no refining step) inside the edges, where each mirrors the mosaic its own way."""
    rgb = _scene(160, 128, seed=2).astype(np.float64) * 4
    rgb[60:90, 40:100] *= 1.7  # edges for the decision to take
    cfa = mosaic(rgb, layout).astype(np.uint16)
    with np.errstate(all="ignore"):
        ref = colour_demosaicing.demosaicing_CFA_Bayer_Menon2007(cfa.astype(np.float64), layout, refining_step=False)
    got = demosaic(cfa, layout, "menon")
    inner = (slice(4, -4), slice(4, -4))
    assert np.abs(got[inner] - np.clip(np.rint(ref[inner]), 0, 65535)).max() <= 1


def test_a_turned_camera_develops_turned_as_libraw_turns_it(tmp_path):
    rgb = _scene(64, 96)
    path = write_dng(tmp_path / "turned.dng", rgb, color_matrix=SRGB_CAMERA, orientation=6)
    ahd = read_image(path, raw=RawSettings(demosaic="ahd"))
    fast = read_image(path, raw=RawSettings(demosaic="bilinear"))
    assert ahd.shape == fast.shape == (96, 64, 3)
    err = fast[4:-4, 4:-4].astype(np.float64) - ahd[4:-4, 4:-4]
    assert 10 * np.log10(65535.0 ** 2 / np.mean(err ** 2)) > 40


def test_a_file_that_is_no_bayer_mosaic_is_developed_by_libraw(tmp_path):
    """A linear DNG (three samples per pixel, no CFA) has no layout to demosaic: LibRaw develops it
    whatever the demosaic asked."""
    rgb = _scene(32, 48)
    path = write_dng(tmp_path / "linear.dng", rgb, layout=None, color_matrix=SRGB_CAMERA)
    with rawpy.imread(str(path)) as raw:
        assert bayer_layout(raw) is None
    fast, ahd = (read_image(path, raw=RawSettings(white_balance=(1.0, 1.0, 1.0, 1.0), demosaic=d)) for d in ("menon", "ahd"))
    np.testing.assert_array_equal(fast, ahd)
    np.testing.assert_allclose(fast.astype(np.float64), rgb.astype(np.float64) * 65535 / WHITE_LEVEL, atol=8)
