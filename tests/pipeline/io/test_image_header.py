"""``image_header``: size, channels and dtype from the header alone, with no pixel decoded."""

from __future__ import annotations

import resource

import numpy as np
import pytest
import tifffile

from pipeline.io.images import ImageReadError, image_header, write_image
from tests.api.helpers import bomb_tiff


@pytest.mark.parametrize("fmt", ["tif", "png", "jpg"])
@pytest.mark.parametrize("channels", [1, 3])
def test_header_matches_the_decoded_image(tmp_path, fmt, channels):
    for dtype in (np.uint8, np.uint16) if fmt != "jpg" else (np.uint8,):
        image = np.zeros((21, 34, channels)[: 3 if channels == 3 else 2], dtype)
        path = write_image(tmp_path / f"a-{np.dtype(dtype).itemsize}.{fmt}", image)
        info = image_header(path)
        assert (info.height, info.width, info.channels, info.dtype) == (21, 34, channels, np.dtype(dtype))


def test_planar_tiff(tmp_path):
    path = tmp_path / "planar.tif"
    tifffile.imwrite(path, np.zeros((3, 9, 11), np.uint16), photometric="rgb", planarconfig="separate")
    info = image_header(path)
    assert (info.height, info.width, info.channels) == (9, 11, 3)


def test_a_bomb_header_is_read_without_decoding(tmp_path):
    path = bomb_tiff(tmp_path / "bomb.tif")
    assert path.stat().st_size < 100_000
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    info = image_header(path)
    grown_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before
    assert (info.height, info.width, info.dtype) == (30000, 30000, np.dtype(np.uint16))
    assert grown_kib < 50_000  # decoding would take 1.8 GB


def test_not_an_image(tmp_path):
    path = tmp_path / "x.png"
    path.write_bytes(b"not a png at all")
    with pytest.raises(ImageReadError, match="cannot read the image header"):
        image_header(path)
