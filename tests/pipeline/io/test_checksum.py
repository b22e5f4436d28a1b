"""pipeline.io.checksum.crc32: zlib's CRC-32 of an array's C-order bytes, whatever the layout (the
markers of fits and ingests written before it was used must still verify)."""

from __future__ import annotations

import zlib

import numpy as np
import pytest

from pipeline.io.checksum import crc32


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32, np.float64])
def test_crc32_is_zlibs_for_every_layout(dtype):
    rng = np.random.default_rng(3)
    a = (rng.random((6, 67, 129)) * 200).astype(dtype)
    for view in (a, a[:, ::2, 1:], a.transpose(2, 0, 1), a[..., :0]):
        assert crc32(view) == zlib.crc32(np.ascontiguousarray(view).tobytes())
    b = a.copy()
    b.flat[1234] += 1  # one changed sample changes it
    assert crc32(b) != crc32(a)
