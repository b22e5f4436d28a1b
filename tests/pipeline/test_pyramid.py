"""The pyramid's one 2 x 2 reduction (pipeline.pyramid): every method on odd and even sizes."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from pipeline.errors import ParameterError
from pipeline.pyramid import downsample_block


def _reference_mean(block: np.ndarray) -> np.ndarray:
    """The rule written out: edge-replicated to even sizes, each 2 x 2 block's mean rounded half up."""
    rows, cols = block.shape[-2:]
    pad = [(0, 0)] * (block.ndim - 2) + [(0, rows % 2), (0, cols % 2)]
    p = np.pad(block, pad, mode="edge").astype(np.int64)
    total = p[..., 0::2, 0::2] + p[..., 1::2, 0::2] + p[..., 0::2, 1::2] + p[..., 1::2, 1::2]
    return (total + 2) // 4


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int32])
@pytest.mark.parametrize("shape", [(7, 9), (8, 10), (1, 7, 9), (2, 8, 10), (3, 8, 11), (4, 9, 10), (7, 10, 12),
                                   (2, 3, 5, 7)])
def test_integer_mean_is_rounded_half_up_on_every_path(dtype, shape):
    """8/16-bit planes and 1, 3 or 4-channel images go through OpenCV, other shapes and dtypes
    through numpy: the same numbers, 0.5 rounded up (sums of 2 mod 4 are in every case)."""
    top = min(np.iinfo(dtype).max, 65535)
    block = np.random.default_rng(3).integers(0, top + 1, shape).astype(dtype)
    got = downsample_block(block)
    assert got.dtype == dtype and got.shape == shape[:-2] + ((shape[-2] + 1) // 2, (shape[-1] + 1) // 2)
    assert_array_equal(got, _reference_mean(block))


def test_a_channel_last_image_seen_channel_first_gives_its_channels_mean():
    """The export halves (row, col, channel) 8-bit images through a channel-first view."""
    image = np.random.default_rng(4).integers(0, 256, (9, 12, 4)).astype(np.uint8)
    got = downsample_block(np.moveaxis(image, -1, 0))
    assert_array_equal(got, _reference_mean(np.moveaxis(image, -1, 0)))


def test_float_mean_normals_or():
    """The float mean (the last pixel repeated at an odd edge), renormalised normals, bitwise OR."""
    x = np.arange(2 * 5 * 5, dtype=np.float32).reshape(2, 5, 5)
    out = downsample_block(x)
    assert out.shape == (2, 3, 3)
    assert_allclose(out[0, 0, 0], (0 + 1 + 5 + 6) / 4)
    assert_allclose(out[0, 2, 2], 24.0)  # odd edge: the last pixel repeated
    flags = np.array([[1, 2], [4, 0]], np.uint16)
    assert downsample_block(flags, "or")[0, 0] == 7
    n = np.zeros((3, 2, 2), np.float32)
    n[0, 0, 0] = n[2, 0, 1] = n[2, 1, 0] = n[2, 1, 1] = 1
    assert_allclose(np.linalg.norm(downsample_block(n, "normals")[:, 0, 0]), 1.0, atol=1e-6)
    with pytest.raises(ParameterError, match="downsampling method"):
        downsample_block(x, "median")
