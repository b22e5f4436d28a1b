"""A minimal DNG writer: an RGGB Bayer mosaic with the tags LibRaw needs, through tifffile.

No camera raw files ship with the project; tests and benchmarks make their raw sets with it from
linear images (identity colour matrix: camera RGB = XYZ, D65 illuminant, white level 16383).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import tifffile

WHITE_LEVEL = 16383


def write_dng(path: str | Path, rgb, *, as_shot_neutral=(1.0, 1.0, 1.0)) -> Path:
    """Write ``rgb`` (``(H, W, 3)`` levels in 0..16383, even H and W; or one (R, G, B) level for a
    flat 32 x 48 image) as an RGGB mosaic DNG with the as-shot white ``as_shot_neutral``."""
    rgb = np.asarray(rgb)
    if rgb.ndim == 1:
        rgb = np.broadcast_to(rgb, (32, 48, 3))
    h, w = rgb.shape[:2]
    if h % 2 or w % 2:
        raise ValueError(f"a Bayer mosaic needs an even height and width, got {h}x{w}")
    cfa = np.empty((h, w), np.uint16)
    cfa[0::2, 0::2], cfa[0::2, 1::2] = rgb[0::2, 0::2, 0], rgb[0::2, 1::2, 1]
    cfa[1::2, 0::2], cfa[1::2, 1::2] = rgb[1::2, 0::2, 1], rgb[1::2, 1::2, 2]
    n = [v for a in as_shot_neutral for v in (int(a * 1000), 1000)]
    tags = [
        (50706, "B", 4, (1, 4, 0, 0), True),  # DNGVersion
        (50708, "s", 0, "tessera test camera", True),  # UniqueCameraModel
        (33421, "H", 2, (2, 2), True),  # CFARepeatPatternDim
        (33422, "B", 4, (0, 1, 1, 2), True),  # CFAPattern RGGB
        (50717, "I", 1, (WHITE_LEVEL,), True),  # WhiteLevel
        (50714, "I", 1, (0,), True),  # BlackLevel
        (50721, "2i", 9, (1, 1, 0, 1, 0, 1, 0, 1, 1, 1, 0, 1, 0, 1, 0, 1, 1, 1), True),  # ColorMatrix1
        (50778, "H", 1, (21,), True),  # CalibrationIlluminant1: D65
        (50728, "2I", 3, tuple(n), True),  # AsShotNeutral
    ]
    tifffile.imwrite(path, cfa, photometric=32803, extratags=tags, subfiletype=0, metadata=None)
    return Path(path)
