"""A minimal DNG writer: a Bayer mosaic with the tags LibRaw needs, through tifffile.

No camera raw files ship with the project; tests and benchmarks make their raw sets with it from
linear images. By default the colour matrix is the identity (camera RGB = XYZ, D65 illuminant), the
black level 0 and the white level 16383.
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import numpy as np
import tifffile

from pipeline.bayer import LAYOUTS
from pipeline.io.raw import XYZ_FROM_SRGB

WHITE_LEVEL = 16383

#: ColorMatrix1 (XYZ to camera) that makes camera RGB linear sRGB: the inverse of sRGB's D65 matrix
SRGB_CAMERA = np.linalg.inv(XYZ_FROM_SRGB)


def mosaic(rgb: np.ndarray, layout: str = "RGGB") -> np.ndarray:
    """The ``(row, col)`` Bayer samples of ``(row, col, 3)`` ``rgb`` in ``layout`` (its first 2 x 2
    block row by row, :data:`pipeline.demosaic.LAYOUTS`): each site keeps its colour's channel."""
    if layout not in LAYOUTS:
        raise ValueError(f"layout {layout!r} is not one of {', '.join(LAYOUTS)}")
    index = {"R": 0, "G": 1, "B": 2}
    cfa = np.empty(rgb.shape[:2], rgb.dtype)
    for k, colour in enumerate(layout):
        dr, dc = divmod(k, 2)
        cfa[dr::2, dc::2] = rgb[dr::2, dc::2, index[colour]]
    return cfa


def _rationals(values) -> tuple[int, ...]:
    out = []
    for v in values:
        f = Fraction(float(v)).limit_denominator(1_000_000)
        out += [f.numerator, f.denominator]
    return tuple(out)


def write_dng(path: str | Path, rgb, *, as_shot_neutral=(1.0, 1.0, 1.0), layout: str | None = "RGGB",
              black_level: int = 0, color_matrix=None, orientation: int = 1) -> Path:
    """Write ``rgb`` (``(H, W, 3)`` levels in 0..16383, even H and W; or one (R, G, B) level for a
    flat 32 x 48 image) as a ``layout`` Bayer mosaic DNG with the as-shot white ``as_shot_neutral``;
    ``layout`` None: the three channels as they are (a linear DNG, PhotometricInterpretation LinearRaw).

    ``black_level`` is added to every sample (clipped at the white level); ``color_matrix`` is
    ColorMatrix1 (XYZ to camera, 3 x 3; default the identity, :data:`SRGB_CAMERA` makes camera RGB
    linear sRGB); ``orientation`` the TIFF Orientation (1 as stored, 6 turned a quarter clockwise)."""
    rgb = np.asarray(rgb)
    if rgb.ndim == 1:
        rgb = np.broadcast_to(rgb, (32, 48, 3))
    h, w = rgb.shape[:2]
    if h % 2 or w % 2:
        raise ValueError(f"a Bayer mosaic needs an even height and width, got {h}x{w}")
    samples = rgb if layout is None else mosaic(rgb, layout)
    samples = np.minimum(samples.astype(np.uint32) + black_level, WHITE_LEVEL).astype(np.uint16)
    matrix = np.eye(3) if color_matrix is None else np.asarray(color_matrix, dtype=np.float64)
    n = [v for a in as_shot_neutral for v in (int(a * 1000), 1000)]
    tags = [
        (50706, "B", 4, (1, 4, 0, 0), True),  # DNGVersion
        (50708, "s", 0, "tessera test camera", True),  # UniqueCameraModel
        (274, "H", 1, (int(orientation),), True),  # Orientation
        (50717, "I", 1, (WHITE_LEVEL,), True),  # WhiteLevel
        (50714, "I", 1, (int(black_level),), True),  # BlackLevel
        (50721, "2i", 9, _rationals(matrix.ravel()), True),  # ColorMatrix1
        (50778, "H", 1, (21,), True),  # CalibrationIlluminant1: D65
        (50728, "2I", 3, tuple(n), True),  # AsShotNeutral
    ]
    if layout is not None:
        tags += [(33421, "H", 2, (2, 2), True),  # CFARepeatPatternDim
                 (33422, "B", 4, tuple("RGB".index(c) for c in layout), True)]  # CFAPattern
    tifffile.imwrite(path, samples, photometric=32803 if layout is not None else 34892, extratags=tags, subfiletype=0,
                     metadata=None)
    return Path(path)
