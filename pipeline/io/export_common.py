"""What the exporters share: the PTM term order of each format, reading a result's layers and 8-bit
image encoding (the output folder is written by :mod:`pipeline.io.atomic`).

The PTM basis is written in three orders:

============  ==========================================  =========================================
format        order                                       source
============  ==========================================  =========================================
thesis / HP   ``lu^2, lv^2, lu lv, lu, lv, 1``            eq. 2.34; HP PTM 1.2 (``a0 .. a5``)
relight       ``1, lu, lv, lu^2, lu lv, lv^2``            OpenLIME ``PTM.lightWeights``
tessera       the result's ``terms`` attribute            ``pipeline.fit`` (any order, by name)
============  ==========================================  =========================================

:func:`ptm_term_index` maps a result's term names onto the monomials so every writer can reorder.
"""

from __future__ import annotations

import io
import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from pipeline.errors import FormatError, ParameterError
from pipeline.luminance import linear_to_srgb

__all__ = [
    "MONOMIALS",
    "HP_ORDER",
    "RELIGHT_ORDER",
    "ptm_term_index",
    "ptm_weights",
    "term_exponents",
    "read_layers",
    "full_range",
    "finite",
    "encode_image",
    "decode_image",
    "read_folder_json",
    "display_planes",
    "display_lrgb",
    "refit_lights",
]

logger = logging.getLogger(__name__)

MONOMIALS = ("uu", "vv", "uv", "u", "v", "1")
"""Canonical names of the six PTM monomials (``uu`` = lu^2, ``uv`` = lu lv, ``1`` = constant)."""

HP_ORDER = ("uu", "vv", "uv", "u", "v", "1")
"""The thesis's and HP's order ``a0 .. a5`` (eq. 2.34)."""

RELIGHT_ORDER = ("1", "u", "v", "uu", "uv", "vv")
"""relight / OpenLIME's order of the six planes of a ``ptm`` basis."""


def _monomial(name: str) -> str | None:
    s = str(name).lower().replace(" ", "").replace("*", "").replace("_", "")
    s = s.replace("^2", "2").replace("**2", "2")
    s = s.replace("lu", "u").replace("lv", "v").replace("x", "u").replace("y", "v")
    s = {"u2": "uu", "v2": "vv", "vu": "uv", "const": "1", "c": "1", "one": "1", "": "1"}.get(s, s)
    return s if s in MONOMIALS else None


def ptm_term_index(terms: Sequence[str] | None, basis: str | None, order: Sequence[str] = HP_ORDER) -> np.ndarray:
    """Indices into a result's coefficient planes giving the PTM monomials in ``order``.

    Parameters
    ----------
    terms : sequence of str or None
        The result's ``terms`` attribute (names of the coefficient planes, in plane order). Names are
        matched loosely (``lu^2``, ``lu2``, ``u*u`` ... all mean lu squared; ``1`` or ``const``).
    basis : str or None
        The result's ``basis``; must be a PTM (``ptm``, ``ptm6``...).
    order : sequence of str, optional
        Wanted monomial order, from :data:`MONOMIALS` (default the thesis's / HP's).

    Returns
    -------
    (6,) ndarray of int
        ``coefficients[index]`` are the planes in ``order``.
    """
    if basis is not None and not str(basis).lower().startswith("ptm"):
        raise ParameterError(
            f"basis: this format stores a 6-term PTM, the result was fitted with basis {basis!r}; "
            "refit with the PTM basis (tessera fit --basis ptm) or export --format iiif"
        )
    if terms is None or len(terms) == 0:
        logger.debug("no term names; assuming the thesis's order %s", HP_ORDER)
        names = list(HP_ORDER)
    else:
        names = [_monomial(t) for t in terms]
        if len(terms) != 6 or None in names or len(set(names)) != 6:
            raise FormatError(
                f"terms: cannot read {list(terms)} as the six PTM monomials lu^2, lv^2, lu lv, lu, lv, 1; "
                "the result's coefficients attribute 'terms' is malformed"
            )
    return np.array([names.index(m) for m in order], dtype=np.intp)


def term_exponents(term: str) -> tuple[int, int, int] | None:
    """Powers ``(a, b, c)`` of a monomial basis term ``lu^a lv^b lw^c`` from its name, or None.

    Names as :mod:`pipeline.bases` writes them: ``1``, ``lu``, ``lv``, ``lw``, ``lu^2``, ``lu*lv``...
    A term that is not such a product (an HSH harmonic ``H1-1``) gives None.
    """
    name = str(term).replace(" ", "")
    if name in ("1", "const"):
        return (0, 0, 0)
    powers = [0, 0, 0]
    for factor in name.split("*"):
        base, _, exp = factor.partition("^")
        if base not in ("lu", "lv", "lw") or (exp and not exp.isdigit()):
            return None
        powers[("lu", "lv", "lw").index(base)] += int(exp or 1)
    return tuple(powers)


def ptm_weights(lights, order: Sequence[str] = HP_ORDER) -> np.ndarray:
    """The PTM monomials at light directions.

    Parameters
    ----------
    lights : (N, 2) or (N, 3) array_like
        Light directions ``(lu, lv[, lw])``; only ``lu`` and ``lv`` are used.
    order : sequence of str, optional

    Returns
    -------
    (N, 6) ndarray of float64
    """
    lights = np.atleast_2d(np.asarray(lights, dtype=np.float64))
    u, v = lights[:, 0], lights[:, 1]
    table = {"uu": u * u, "vv": v * v, "uv": u * v, "u": u, "v": v, "1": np.ones_like(u)}
    return np.stack([table[m] for m in order], axis=1)


def full_range(attrs: Mapping[str, Any]) -> float:
    """Largest code value of the capture's images (255 for 8 bit, 65535 for 16 bit)."""
    bits = int(attrs.get("bit_depth") or 8)
    return float(2**bits - 1)


def read_layers(result, names: Sequence[str], *, level: int = 0, required: Sequence[str] = ()) -> dict[str, np.ndarray]:
    """Read layers of a result as numpy arrays (float32, or uint8 for ``classes``).

    Parameters
    ----------
    result : pipeline.io.result.Result
    names : sequence of str
        Layers wanted; those absent from the result are skipped.
    level : int, optional
        Pyramid level (multiscale layers only; level 0 is full resolution).
    required : sequence of str, optional
        Layers without which the export cannot be made (a missing one raises FormatError).

    Returns
    -------
    dict of str to ndarray
        Channel-first arrays; any NaN or Inf is replaced by 0 with a warning in the log (results
        should never hold them).
    """
    present = set(result.layers)
    missing = [n for n in required if n not in present]
    if missing:
        raise FormatError(
            f"{result.path}: the result has no {', '.join(missing)} layer (it has {', '.join(sorted(present))}); "
            "refit it with `tessera fit`"
        )
    out = {}
    for name in names:
        if name not in present:
            continue
        arr = np.asarray(result.read(name, level))
        if arr.dtype.kind == "f":
            arr = arr.astype(np.float32, copy=False)
            bad = ~np.isfinite(arr)
            if bad.any():
                logger.warning("%s: layer %s has %d non-finite values; exported as 0", result.path, name, int(bad.sum()))
                arr = np.where(bad, 0, arr).astype(np.float32)
        out[name] = arr
    return out


def ptm_inputs(result, order: Sequence[str] = HP_ORDER) -> tuple[np.ndarray, np.ndarray, float]:
    """What a PTM file format needs of a result: the six coefficient planes in ``order``, the colour
    ``rgb`` (3, Y, X), and ``gain = luminance_scale / full_range`` (to the input's units)."""
    attrs = result.attrs
    layers = read_layers(result, ("coefficients", "rgb"), required=("coefficients", "rgb"))
    coef_attrs = dict(result.array("coefficients").attrs)
    index = ptm_term_index(coef_attrs.get("terms", attrs.get("terms")), coef_attrs.get("basis", attrs.get("basis")), order)
    gain = float(attrs.get("luminance_scale") or full_range(attrs)) / full_range(attrs)
    return layers["coefficients"][index], layers["rgb"], gain


def read_folder_json(folder: str | Path, name: str, *, written_by: str) -> tuple[Path, dict[str, Any]]:
    """``(path, parsed content)`` of the JSON file ``name`` that describes an exported folder; a
    missing file or invalid JSON is a :class:`~pipeline.errors.FormatError` naming it and what
    writes such a folder (``written_by``)."""
    path = Path(folder) / name
    if not path.is_file():
        raise FormatError(f"{folder}: no {name}; give a folder written by {written_by}")
    try:
        return path, json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        line = getattr(exc, "lineno", 1)
        raise FormatError(f"{path}:{line}: not valid JSON ({getattr(exc, 'msg', exc)}); write the folder again "
                          f"with {written_by}") from None


def finite(block: np.ndarray) -> np.ndarray:
    """``block`` with NaN and +-Inf as 0 (``block`` itself when every value is finite, or not floating)."""
    if block.dtype.kind != "f" or np.isfinite(block).all():
        return block
    return np.nan_to_num(block, nan=0.0, posinf=0.0, neginf=0.0)


def encode_image(image: np.ndarray, fmt: str, *, quality: int = 95) -> bytes:
    """Encode an 8-bit (row, col) or (row, col, 3) image as PNG or JPEG bytes.

    JPEG is written at ``quality`` without chroma subsampling (coefficient planes are data, not
    pictures: 4:2:0 would mix neighbouring planes' resolution away), by libjpeg-turbo through
    ``imagecodecs`` (the bytes Pillow writes with the same settings, without its image copy).
    """
    image = np.ascontiguousarray(image)
    if image.dtype != np.uint8:
        raise ParameterError(f"image: expected uint8, got {image.dtype}")
    if fmt in ("jpg", "jpeg"):
        import imagecodecs  # lazy: imagecodecs, loaded when a JPEG is written, not at every command's start

        if image.ndim == 3 and image.shape[2] != 3:
            raise ParameterError(f"image: JPEG takes grey or RGB, got {image.shape[2]} channels")
        return bytes(imagecodecs.jpeg8_encode(image, level=int(quality), subsampling="444" if image.ndim == 3 else None,
                                              optimize=False))
    pil = Image.fromarray(image)
    buf = io.BytesIO()
    if fmt == "png":
        pil.save(buf, format="PNG", compress_level=3)
    else:
        raise ParameterError(f"format: {fmt!r} is not an image format; use 'jpg' or 'png'")
    return buf.getvalue()


def decode_image(path: str | Path) -> np.ndarray:
    """Read an 8-bit PNG or JPEG as (row, col) or (row, col, 3) uint8."""
    try:
        with Image.open(path) as im:
            if im.mode == "LA":  # a grey layer with no-data pixels (alpha 0)
                im = im.convert("L")
            elif im.mode not in ("L", "RGB"):
                im = im.convert("RGB")
            return np.asarray(im)
    except FileNotFoundError:
        raise FormatError(f"{path}: missing; the export folder is incomplete, export again") from None
    except OSError as exc:
        raise FormatError(f"{path}: not a readable image ({exc}); export again") from exc


# ------------------------------------------------------------------ display-referred PTM planes
# relight, OpenLIME and RTIViewer show a PTM's rendering as display values, with no colour conversion.
# A fit made on linear values (16-bit raw captures) is turned into planes of sRGB-encoded values by
# refitting the PTM, per channel and by least squares, to the sRGB-encoded renderings at a uniform grid
# of lights over the disc of light directions where relighting is looked at (|(lu, lv)| <= REFIT_RADIUS,
# elevation >= 37 degrees, and no wider than the capture's lights); the residual there is the
# conversion's error, reported in 8-bit codes. A quadratic in encoded values cannot follow the sRGB
# curve down to grazing light (on the simulated mosaic, rms over the grid: 3.9 codes out to 0.97, 2.0
# to 0.9, 0.95 to 0.8; 6.1 over the capture's own lights, most at 15 degrees): lower lights extrapolate.

#: budget of float64 values per strip of rows in the refit (lights x 3 x rows x cols)
_REFIT_VALUES = 4_000_000
#: the refit's lights: a REFIT_GRID x REFIT_GRID grid over the disc |(lu, lv)| <= REFIT_RADIUS
REFIT_RADIUS = 0.8
REFIT_GRID = 15


def refit_lights(lights) -> np.ndarray:
    """The light directions (M, 3) a display refit samples: a uniform grid over the disc of radius
    ``min(REFIT_RADIUS, the capture's widest |(lu, lv)|)``."""
    lights = np.atleast_2d(np.asarray(lights, dtype=np.float64))
    radius = min(REFIT_RADIUS, float(np.hypot(lights[:, 0], lights[:, 1]).max()))
    g = np.linspace(-radius, radius, REFIT_GRID)
    u, v = (a.reshape(-1) for a in np.meshgrid(g, g))
    inside = np.hypot(u, v) <= radius + 1e-12
    u, v = u[inside], v[inside]
    return np.stack([u, v, np.sqrt(np.clip(1 - u * u - v * v, 0, 1))], axis=1)


def _encoded_renderings(coef, rgb, w, gain: float) -> np.ndarray:
    """The sRGB-encoded renderings (M, 3, rows, cols) of a strip's PTM ``coef`` (6, rows, cols) times
    ``max(rgb, 0)`` (3, rows, cols) at the lights of ``w`` (M, 6)."""
    lum = np.tensordot(w, coef, axes=1)  # (M, rows, cols)
    return linear_to_srgb(gain * lum[:, None] * np.clip(rgb, 0.0, None)[None])


def _numpy_planes(coef, rgb, w, pinv, gain: float, out) -> tuple[float, float]:
    """:func:`pipeline.fastdisplay.refit_planes` in numpy (its definition): the per-channel PTM refit
    of a strip's renderings into ``out`` (6, 3, rows, cols); the squared residuals' sum and largest."""
    srgb = _encoded_renderings(coef, rgb, w, gain)
    out[...] = np.tensordot(pinv, srgb, axes=1)
    resid = np.tensordot(w, out, axes=1) - srgb
    return float((resid ** 2).sum()), float(np.abs(resid).max())


def _numpy_lrgb(coef, rgb, w, pinv, gain: float, lum, colour) -> tuple[float, float]:
    """:func:`pipeline.fastdisplay.refit_lrgb` in numpy (its definition): the PTM refit of the
    renderings' channel mean ``E`` into ``lum`` (6, rows, cols) and the least-squares colour
    ``sum E S_c / sum E^2`` (0 where E is 0) into ``colour`` (3, rows, cols)."""
    srgb = _encoded_renderings(coef, rgb, w, gain)
    e = srgb.mean(axis=1)  # (M, rows, cols)
    ee = (e * e).sum(axis=0)
    colour[...] = np.where(ee > 0, (srgb * e[:, None]).sum(axis=0) / np.where(ee > 0, ee, 1.0), 0.0)
    lum[...] = np.tensordot(pinv, e, axes=1)
    resid = np.tensordot(w, lum, axes=1)[:, None] * colour[None] - srgb
    return float((resid ** 2).sum()), float(np.abs(resid).max())


def _strip_refit(lrgb: bool, lights: int):
    """The refit of one strip of rows (``refit(coef, rgb, w, pinv, gain, *outs)``) and the float64
    values it holds a pixel (what sizes the strips): the fused kernel of :mod:`pipeline.fastdisplay`
    (the strip's PTM and colour), else (numba missing) numpy's (every rendering)."""
    from pipeline import fastdisplay  # lazy: numba (through pipeline.fastfit), loaded when a linear fit's planes are refitted, not by every exporter's import

    if not fastdisplay.available():
        return (_numpy_lrgb if lrgb else _numpy_planes), 3 * lights
    kernel, lut = (fastdisplay.refit_lrgb if lrgb else fastdisplay.refit_planes), fastdisplay.srgb_table()
    return (lambda coef, rgb, w, pinv, gain, *outs: kernel(coef, rgb, w, pinv, gain, lut, *outs)), 9


LRGB_CONVERSION = "; LRGB: their channel mean refitted as the luminance PTM, times a least-squares colour"


def _refit(coefficients, rgb, lights, gain: float, order: Sequence[str], *outs) -> dict[str, Any]:
    """The display refit of a linear fit, strip by strip of rows, at :func:`refit_lights`: of
    :func:`display_planes` into ``outs`` = (planes,), or of :func:`display_lrgb` into (lum, colour)
    (:func:`_strip_refit`); its conversion info."""
    w = ptm_weights(refit_lights(lights), order)
    pinv = np.linalg.pinv(w)
    refit, per_pixel = _strip_refit(len(outs) == 2, len(w))
    height, width = coefficients.shape[1:]
    rows = max(1, _REFIT_VALUES // max(1, per_pixel * width))
    sq, worst = 0.0, 0.0
    for r0 in range(0, height, rows):
        sl = slice(r0, min(height, r0 + rows))
        s, m = refit(np.ascontiguousarray(coefficients[:, sl], np.float64),
                     np.ascontiguousarray(rgb[:, sl], np.float64), w, pinv, float(gain),
                     *(out[..., sl, :] for out in outs))
        sq, worst = sq + s, max(worst, m)
    return _conversion(sq, len(w) * 3 * height * width, worst, lights)


def _conversion(sq: float, count: int, worst: float, lights) -> dict[str, Any]:
    grid = refit_lights(lights)
    radius = float(np.hypot(grid[:, 0], grid[:, 1]).max())
    return {"planes_encoding": "srgb", "fit_encoding": "linear",
            "conversion": f"the linear fit's renderings at {len(grid)} lights on a grid over |(lu, lv)| <= "
                          f"{radius:.3g} (elevation >= {np.degrees(np.arccos(radius)):.0f} deg), sRGB-encoded "
                          "(IEC 61966-2-1, clipped to 0..1), refitted per channel by least squares; lower "
                          "lights extrapolate",
            "conversion_rms_codes": round(255.0 * float(np.sqrt(sq / max(count, 1))), 3),
            "conversion_max_codes": round(255.0 * worst, 3)}


def display_planes(coefficients, rgb, lights, *, gain: float, encoding: str | None,
                   order: Sequence[str] = HP_ORDER) -> tuple[np.ndarray, dict[str, Any]]:
    """RGB PTM planes whose rendering is a display (sRGB-encoded) value, whatever the fit's encoding.

    Parameters
    ----------
    coefficients : (6, row, col) array_like
        Luminance PTM in ``order``.
    rgb : (3, row, col) array_like
        Light-independent colour (mean 1 over channels).
    lights : (N, 3) array_like
        The capture's light directions (they bound the refit's grid, :func:`refit_lights`).
    gain : float
        ``luminance_scale / full_range``.
    encoding : {'srgb', 'linear'} or None
        The result's ``encoding``; None is taken as ``srgb``.
    order : sequence of str

    Returns
    -------
    planes : (6, 3, row, col) ndarray of float64
        Plane ``(k, c)``: basis function ``k`` of ``order``, channel ``c``; the rendering
        ``sum_k base_k(l) planes[k, c]`` is the display value (0..1).
    info : dict
        What the planes hold: ``planes_encoding`` and ``fit_encoding``; for a linear fit also the
        conversion and its error at the refit's lights (``conversion_rms_codes``,
        ``conversion_max_codes``, in 8-bit codes).
    """
    coefficients = np.asarray(coefficients)
    rgb = np.asarray(rgb)
    if encoding in (None, "srgb"):  # already display values: the PTM times the colour, exactly
        planes = gain * coefficients.astype(np.float64)[:, None] * np.clip(rgb.astype(np.float64), 0, None)[None]
        return planes, {"planes_encoding": "srgb", "fit_encoding": "srgb", "conversion": "none"}
    if encoding != "linear":
        raise ParameterError(f"encoding: {encoding!r} is not 'srgb' or 'linear'; the result's attrs are malformed")
    planes = np.zeros((6, 3) + coefficients.shape[1:], np.float64)
    return planes, _refit(coefficients, rgb, lights, gain, order, planes)


def display_lrgb(coefficients, rgb, lights, *, gain: float, encoding: str | None,
                 order: Sequence[str] = HP_ORDER) -> tuple[np.ndarray, np.ndarray, float, dict[str, Any]]:
    """A luminance PTM and a colour whose product renders display (sRGB-encoded) values (LRGB PTM).

    An LRGB file shows ``L(l) * RGB``: one luminance per pixel and light, one colour per pixel. For a
    linear fit the sRGB-encoded renderings ``S_c(l)`` are approached by ``E(l) k_c`` with
    ``E = mean_c S_c`` refitted as a PTM and ``k_c`` the least-squares colour over the lights.

    Returns
    -------
    coefficients : (6, row, col) ndarray, the luminance PTM in ``order``
    rgb : (3, row, col) ndarray, its colour
    gain : float, to use with them (1 after a conversion)
    info : dict, as :func:`display_planes`
    """
    if encoding in (None, "srgb"):
        return (np.asarray(coefficients, np.float64), np.asarray(rgb, np.float64), gain,
                {"planes_encoding": "srgb", "fit_encoding": "srgb", "conversion": "none"})
    if encoding != "linear":
        raise ParameterError(f"encoding: {encoding!r} is not 'srgb' or 'linear'; the result's attrs are malformed")
    coefficients = np.asarray(coefficients)
    lum = np.zeros(coefficients.shape, np.float64)
    colour = np.zeros((3,) + coefficients.shape[1:], np.float64)
    info = _refit(coefficients, rgb, lights, gain, order, lum, colour)
    info["conversion"] += LRGB_CONVERSION
    return lum, colour, 1.0, info
