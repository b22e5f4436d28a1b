"""The export's 8-bit images and its first image's rendering: JPEG bytes as Pillow writes them, non-finite
values as 0, the mean-of-lights rendering as its definition."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from pipeline.errors import ParameterError
from pipeline.io.export_common import encode_image, finite, full_range
from pipeline.io.export_manifest import RELIT_LIGHTS, mean_light_renderer
from pipeline.io.result import open_result
from pipeline.luminance import linear_to_srgb
from pipeline.render import RenderParams, relight
from tests.pipeline.io.export_helpers import simulated_result


def _images():
    rng = np.random.default_rng(5)
    yy, xx = np.mgrid[0:256, 0:200]
    smooth = (127 + 100 * np.sin(xx / 17.0) * np.cos(yy / 23.0)).astype(np.uint8)
    noise = rng.integers(0, 256, (256, 200, 3), dtype=np.uint8)
    return [smooth, np.stack([smooth, smooth[::-1], 255 - smooth], axis=-1), noise, noise[:37, :5]]


@pytest.mark.parametrize("quality", [90, 75])
def test_jpeg_bytes_are_pillows(quality):
    for image in _images():
        buf = io.BytesIO()
        Image.fromarray(image).save(buf, format="JPEG", quality=quality, subsampling=0, optimize=False)
        assert encode_image(image, "jpg", quality=quality) == buf.getvalue(), image.shape


def test_jpeg_refuses_an_alpha_channel():
    with pytest.raises(ParameterError, match="4 channels"):
        encode_image(np.zeros((8, 8, 4), np.uint8), "jpg")


def test_finite_keeps_a_finite_block_and_zeroes_the_rest():
    block = np.arange(12, dtype=np.float32).reshape(3, 4)
    assert finite(block) is block
    bad = block.copy()
    bad[0, 1], bad[1, 2], bad[2, 3] = np.nan, np.inf, -np.inf
    out = finite(bad)
    assert out[0, 1] == 0 and out[1, 2] == 0 and out[2, 3] == 0
    assert np.isnan(bad[0, 1])  # the block read is not changed
    np.testing.assert_array_equal(np.delete(out.ravel(), [1, 6, 11]), np.delete(block.ravel(), [1, 6, 11]))
    labels = np.arange(6, dtype=np.uint8)
    assert finite(labels) is labels


def test_mean_light_rendering_is_the_mean_of_the_renderings(tmp_path):
    path, _ = simulated_result(tmp_path / "r.zarr", size=(40, 52))
    result = open_result(path)
    coef = np.asarray(result.array("coefficients")[:, 5:30, 7:41], np.float32)
    coef[0, 3, 4] = np.nan  # a pixel without a fit reads as 0
    layers = {"coefficients": np.nan_to_num(coef), "rgb": np.asarray(result.array("rgb")[:, 5:30, 7:41], np.float32)}
    params = RenderParams(mode="ptm", basis=result.attrs["basis"])
    lights = np.asarray(result.lights, np.float64)
    total = sum(relight(layers, s, params).astype(np.float64) for s in lights)
    gain = float(result.attrs["luminance_scale"]) / full_range(result.attrs)
    want = linear_to_srgb(np.clip(gain * total / len(lights), 0.0, 1.0))

    class Window:  # the result, with the NaN pixel in its coefficients
        attrs, lights = result.attrs, result.lights

        def array(self, name, level=0):
            return coef if name == "coefficients" else result.array(name, level)[:, 5:30, 7:41]

    got = mean_light_renderer(Window(), None)(0, 25, c0=0, c1=34)
    assert result.attrs["encoding"] == "linear" and len(lights) <= RELIT_LIGHTS  # every light, then sRGB
    np.testing.assert_array_equal(got, want)
