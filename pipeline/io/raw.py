"""Camera raw to linear 16-bit RGB: one white balance for the whole set, no auto-brightness.

Two developments, chosen by :attr:`RawSettings.demosaic`:

- ``ahd``: LibRaw's own ``postprocess`` (AHD demosaic) through rawpy;
- ``bilinear``, ``ea``, ``vng``, ``menon``: rawpy only reads the file (the visible Bayer samples,
  black and white levels, the CFA layout, the colour matrix); the arithmetic is LibRaw's (black
  subtracted per CFA colour, white balance and scale to 16 bits with the smallest multiplier at 1,
  camera RGB to linear sRGB by its matrix, clipped to 0..65535) and the demosaic is
  :func:`pipeline.demosaic.demosaic` (OpenCV's three, or Menon's directional one in OpenCV's
  filters).

Both give the same ``(row, col, 3)`` uint16 image, turned as the camera says (``sizes.flip``). A
file that is not a 2 x 2 Bayer mosaic of three colours (X-Trans, four-colour sensors, linear DNGs)
is developed by LibRaw whatever the setting.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import rawpy

from pipeline.bayer import LAYOUTS, METHODS

#: The demosaics of :attr:`RawSettings.demosaic`: :data:`pipeline.bayer.METHODS`, and ``ahd``,
#: LibRaw's postprocess
DEMOSAICS = (*METHODS, "ahd")
DEFAULT_DEMOSAIC = "menon"

#: sRGB (D65) primaries to XYZ, as LibRaw's xyz_rgb
XYZ_FROM_SRGB = np.array([[0.412453, 0.357580, 0.180423],
                     [0.212671, 0.715160, 0.072169],
                     [0.019334, 0.119193, 0.950227]])


@dataclass(frozen=True)
class RawSettings:
    """How raw files are developed: linear 16-bit, one white balance for the whole set."""

    white_balance: tuple[float, float, float, float] | None = None  # None: the file's own as-shot one
    demosaic: str = DEFAULT_DEMOSAIC


def camera_white_balance(path: str | Path) -> tuple[float, float, float, float]:
    """The camera's as-shot white balance of a raw file (used once for a whole set)."""
    with rawpy.imread(str(path)) as raw:
        wb = tuple(float(v) for v in raw.camera_whitebalance)
    if not any(wb):
        wb = (1.0, 1.0, 1.0, 1.0)
    return wb  # type: ignore[return-value]


def develop_raw(raw, settings: RawSettings, *, dng: bool = False) -> np.ndarray:
    """The one development of an opened raw file (``rawpy.RawPy``) to ``(row, col, 3)`` uint16
    linear sRGB primaries, with the set's white balance (the file's own when ``settings`` has none).
    ``dng``: the file is a DNG, whose own colour matrix LibRaw uses (:func:`camera_to_srgb`)."""
    if settings.demosaic not in DEMOSAICS:
        raise ValueError(f"demosaic {settings.demosaic!r} is not one of {', '.join(DEMOSAICS)}")
    wb = list(settings.white_balance) if settings.white_balance else list(raw.camera_whitebalance)
    layout = bayer_layout(raw)
    if settings.demosaic == "ahd" or layout is None:
        # adjust_maximum_thr 0: the white level is the file's, not each image's brightest sample
        return raw.postprocess(gamma=(1, 1), no_auto_bright=True, output_bps=16, use_camera_wb=False,
                               use_auto_wb=False, user_wb=wb, output_color=rawpy.ColorSpace.sRGB,
                               adjust_maximum_thr=0.0)
    from pipeline.demosaic import demosaic  # lazy: numba's kernels, loaded when a raw file is developed

    mosaic = _scaled_mosaic(raw, wb)
    rgb = demosaic(mosaic, layout, settings.demosaic)
    rgb = cv2.transform(rgb, camera_to_srgb(raw, dng=dng))  # saturating: clipped to 0..65535 as LibRaw's CLIP
    return _turned(rgb, raw.sizes.flip)


def bayer_layout(raw) -> str | None:
    """The file's CFA layout as its first 2 x 2 block reads (``RGGB``, ``BGGR``, ``GRBG``,
    ``GBRG``), or None when it is no three-colour 2 x 2 Bayer mosaic."""
    if raw.raw_type != rawpy.RawType.Flat or raw.num_colors != 3:
        return None
    pattern = np.asarray(raw.raw_pattern)
    if pattern.shape != (2, 2):
        return None
    desc = raw.color_desc.decode("ascii")
    layout = "".join(desc[int(c)] for c in _cfa_colours(raw).ravel())
    return layout if layout in LAYOUTS else None


def _cfa_colours(raw) -> np.ndarray:
    """The colour indices (into ``color_desc``) of the visible area's first 2 x 2 block."""
    top, left = raw.sizes.top_margin, raw.sizes.left_margin
    return np.array([[raw.raw_color(top + i, left + j) for j in (0, 1)] for i in (0, 1)])


def _scaled_mosaic(raw, wb: list[float]) -> np.ndarray:
    """The visible Bayer samples less their colour's black, times LibRaw's scale: the white
    balance with the smallest multiplier at 1, times 65535 / (white - black); truncated, clipped,
    uint16 (one lookup table per site of the 2 x 2 block)."""
    wb = [float(v) for v in wb]
    if len(wb) < 4 or wb[3] == 0:
        wb = wb[:3] + [wb[1]]  # the second green as the first
    black = np.asarray(raw.black_level_per_channel, dtype=np.float64)
    white = float(raw.white_level)
    low = min(v for v in wb if v > 0)
    colours = _cfa_colours(raw)
    levels = np.arange(65536, dtype=np.float64)
    luts = np.empty((2, 2, 65536), np.uint16)
    for dr in (0, 1):
        for dc in (0, 1):
            c = int(colours[dr, dc])
            scale = wb[c] / low * 65535.0 / max(white - black[c], 1.0)
            luts[dr, dc] = np.clip(np.trunc((levels - black[c]) * scale), 0, 65535)
    from pipeline.demosaic import bayer_lookup  # lazy: as in develop_raw

    visible = raw.raw_image_visible
    out = np.empty(visible.shape, np.uint16)
    bayer_lookup(visible, luts, out)
    return out


def camera_to_srgb(raw, *, dng: bool) -> np.ndarray:
    """The 3 x 3 matrix from the file's white-balanced camera RGB to linear sRGB, chosen as LibRaw
    chooses it without the camera's white balance: a DNG's own (``color_matrix``), else the pseudo-inverse of the camera's XYZ matrix
    (``rgb_xyz_matrix``) on sRGB with its rows summing to one, else none (the identity)."""
    embedded = np.asarray(raw.color_matrix, dtype=np.float64)[:, :3]
    if dng and embedded[0, 0] > 0.125:
        return embedded.astype(np.float32)
    cam_xyz = np.asarray(raw.rgb_xyz_matrix, dtype=np.float64)[:3]
    if not cam_xyz.any():
        return np.eye(3, dtype=np.float32)
    cam_rgb = cam_xyz @ XYZ_FROM_SRGB
    cam_rgb /= cam_rgb.sum(axis=1, keepdims=True)
    return np.linalg.pinv(cam_rgb).astype(np.float32)


def _turned(rgb: np.ndarray, flip: int) -> np.ndarray:
    """The image as LibRaw turns it for ``sizes.flip``: 3 half a turn, 5 a quarter turn
    anticlockwise, 6 a quarter turn clockwise."""
    k = {0: 0, 3: 2, 5: 1, 6: -1}.get(int(flip), 0)
    return np.ascontiguousarray(np.rot90(rgb, k)) if k else rgb
