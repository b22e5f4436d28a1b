"""Relighting a whole result (block by block) into an image in the input's units and bit depth."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from pipeline.errors import ParameterError
from pipeline.io.images import write_image
from pipeline.lights import near_light_field
from pipeline.rbf import model_of
from pipeline.render import RenderParams, light_vector, relight

logger = logging.getLogger(__name__)

__all__ = ["relight_result", "result_model", "write_relit"]

_LAYERS = ("coefficients", "rgb", "normals", "g2", "g3", "classes")


def relight_result(result, light=None, params: RenderParams | None = None, *, position=None,
                   block_rows: int = 512) -> np.ndarray:
    """Render the whole result under one light, in the input's units and dtype.

    Parameters
    ----------
    result : pipeline.io.result.Result
    light : (3,) array_like, optional
        Distant light direction ``(lu, lv, lw)``, normalised here; ``lw`` must be > 0.
    params : RenderParams
    position : (3,) array_like, optional
        Instead of ``light``: a near light's position ``(X, Y, Z)`` in pixels (origin at the image
        centre, y up, Z above the surface; docs/ARCHITECTURE.md). Each pixel gets its own direction
        and the inverse-square falloff relative to the image centre, as the fit of a near-light
        capture assumes (no vignetting term).
    block_rows : int
        Rows rendered at a time (memory bound: about 100 bytes per pixel of a block).

    Returns
    -------
    (row, col, 3) ndarray of uint8 or uint16 (the result's ``bit_depth``); (row, col, 1) for a
    grey input (result attr ``channels`` = 1).
    """
    params = RenderParams() if params is None else params
    if (light is None) == (position is None):
        raise ParameterError("give exactly one of --light LU LV LW (distant) or --position X Y Z (near light)")
    if light is not None:
        s = light_vector(light)
        if s.shape != (3,) or s[2] <= 0:
            raise ParameterError(f"--light {np.asarray(light).tolist()}: lw must be > 0 (a light above the surface)")
    else:
        pos = np.asarray(position, dtype=np.float64).reshape(-1)
        if pos.shape != (3,) or not np.all(np.isfinite(pos)) or pos[2] <= 0:
            raise ParameterError(f"--position {np.asarray(position).tolist()}: give finite X Y Z with Z > 0 (pixels above the surface)")
    missing = [n for n in ("coefficients", "rgb") if n not in result.layers]
    if missing:
        raise ParameterError(f"{result.path}: the result has no {' or '.join(map(repr, missing))} layer; "
                             "relighting needs it; fit it again with `tessera fit`")
    attrs = result.attrs
    bits = int(attrs.get("bit_depth") or 8)
    if bits not in (8, 16):
        raise ParameterError(f"{result.path}: bit_depth attr is {bits}; expected 8 or 16")
    dtype = np.uint8 if bits == 8 else np.uint16
    full = float(np.iinfo(dtype).max)
    scale = float(attrs.get("luminance_scale") or 0.0)
    if not np.isfinite(scale) or scale <= 0:
        raise ParameterError(f"{result.path}: luminance_scale attr is {scale!r}; the result is incomplete, fit again")
    if int(block_rows) < 1:
        raise ParameterError(f"block_rows={block_rows}: give a positive number of rows (e.g. 512)")
    names = [n for n in _LAYERS if n in result.layers]
    model = result_model(result)
    out = np.empty((result.height, result.width, 3), dtype=dtype)
    for r0 in range(0, result.height, block_rows):
        r1 = min(r0 + block_rows, result.height)
        layers = {n: np.asarray(result.array(n)[..., r0:r1, :]) for n in names}
        if light is not None:
            value = relight(layers, s, params, model=model).astype(np.float64) * scale
        else:
            fld = near_light_field(pos[np.newaxis], (result.height, result.width), slice(r0, r1), dtype=np.float64)
            value = relight(layers, fld.directions[0], params, model=model).astype(np.float64) * (scale * fld.falloff[0])
        out[r0:r1] = np.clip(np.rint(np.moveaxis(value, 0, -1)), 0.0, full).astype(dtype)
    if int(attrs.get("channels") or 3) == 1:
        out = np.rint(out.mean(axis=-1, keepdims=True)).astype(dtype)
    return out


def result_model(result):
    """The learnt basis of a result (a :class:`pipeline.rbf.RBFModel`), or None for a closed-form basis."""
    try:
        return model_of(result.attrs)
    except ParameterError as exc:
        raise ParameterError(f"{result.path}: {exc}") from None


def check_relit_out(out: str | Path, bit_depth: int, *, overwrite: bool = True) -> Path:
    """Refuse an output image path that :func:`write_relit` could not write (checked before rendering).

    With ``overwrite=False`` an existing ``out`` is refused too (``tessera relight`` without --overwrite).
    """
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in (".tif", ".tiff", ".png", ".jpg", ".jpeg"):
        raise ParameterError(f"--out {out}: unsupported image format {suffix!r}; use .tif, .png or .jpg")
    if suffix in (".jpg", ".jpeg") and bit_depth != 8:
        raise ParameterError(f"--out {out}: JPEG holds 8 bits but the input is 16-bit; write a .tif (or .png)")
    if not out.parent.is_dir():
        raise ParameterError(f"--out {out}: the folder {out.parent} does not exist; create it first")
    if out.is_dir():
        raise ParameterError(f"--out {out}: is a folder; give an image file name, e.g. {out / 'relit.tif'}")
    if not overwrite and (out.exists() or out.is_symlink()):
        raise ParameterError(f"--out {out}: exists; choose a new image name or pass --overwrite")
    return out


def write_relit(image: np.ndarray, out: str | Path) -> Path:
    """Write a relit image (TIFF, PNG; JPEG for 8-bit only), atomically."""
    out = check_relit_out(out, 8 if image.dtype == np.uint8 else 16)
    return write_image(out, image)
