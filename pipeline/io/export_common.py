"""What the exporters share: the PTM term order of each format, reading a result's layers, writing
an output folder atomically, and 8-bit image encoding.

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
import logging
import os
import shutil
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import FormatError, OutputExists, ParameterError

__all__ = [
    "MONOMIALS",
    "HP_ORDER",
    "RELIGHT_ORDER",
    "ptm_term_index",
    "ptm_weights",
    "term_exponents",
    "read_layers",
    "full_range",
    "atomic_dir",
    "atomic_file",
    "encode_image",
    "decode_image",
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


def _check_out(out: str | Path, overwrite: bool, protect: Sequence[str | Path] = ()) -> Path:
    """``out`` made absolute with ``..`` resolved (its parent is then really beside it), checked.

    An existing ``out`` needs ``overwrite``; even then a folder that is or holds the current working
    directory or one of ``protect`` (the inputs) is refused, since replacing it would delete them.
    """
    given = out
    out = Path(os.path.abspath(out))
    if not out.exists() and not out.is_symlink():
        return out
    if not overwrite:
        raise OutputExists(given)
    target = os.path.realpath(out)
    held = [(os.getcwd(), "the current folder")] + [(p, f"the input {p}") for p in protect]
    for path, what in held:
        path = os.path.realpath(path)
        if path == target or path.startswith(target.rstrip(os.sep) + os.sep):
            raise OutputExists(given, holds=what)
    return out


@contextmanager
def atomic_dir(out: str | Path, *, overwrite: bool = False, protect: Sequence[str | Path] = ()) -> Iterator[Path]:
    """Yield a temporary sibling folder that becomes ``out`` only when the block succeeds.

    ``out`` is normalised first (``keep/x/..`` is ``keep``), so the temporary folder is never made
    inside the folder it replaces; see :func:`_check_out` for what ``overwrite`` may not replace.
    """
    out = _check_out(out, overwrite, protect)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        yield tmp
        if out.exists():
            shutil.rmtree(out) if out.is_dir() else out.unlink()
        tmp.rename(out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@contextmanager
def atomic_file(out: str | Path, *, overwrite: bool = False, protect: Sequence[str | Path] = ()) -> Iterator[Path]:
    """Yield a temporary sibling file path that is renamed to ``out`` when the block succeeds."""
    out = _check_out(out, overwrite, protect)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{out.name}.", dir=out.parent)
    tmp = Path(name)
    try:
        import os

        os.close(fd)
        yield tmp
        tmp.replace(out)
    finally:
        if tmp.exists():
            tmp.unlink()


def encode_image(image: np.ndarray, fmt: str, *, quality: int = 95) -> bytes:
    """Encode an 8-bit (row, col) or (row, col, 3) image as PNG or JPEG bytes.

    JPEG is written at ``quality`` without chroma subsampling (coefficient planes are data, not
    pictures: 4:2:0 would mix neighbouring planes' resolution away).
    """
    from PIL import Image

    image = np.ascontiguousarray(image)
    if image.dtype != np.uint8:
        raise ParameterError(f"image: expected uint8, got {image.dtype}")
    pil = Image.fromarray(image)
    buf = io.BytesIO()
    if fmt in ("jpg", "jpeg"):
        pil.save(buf, format="JPEG", quality=int(quality), subsampling=0, optimize=False)
    elif fmt == "png":
        pil.save(buf, format="PNG", compress_level=3)
    else:
        raise ParameterError(f"format: {fmt!r} is not an image format; use 'jpg' or 'png'")
    return buf.getvalue()


def decode_image(path: str | Path) -> np.ndarray:
    """Read an 8-bit PNG or JPEG as (row, col) or (row, col, 3) uint8."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            if im.mode not in ("L", "RGB"):
                im = im.convert("RGB")
            return np.asarray(im)
    except FileNotFoundError:
        raise FormatError(f"{path}: missing; the export folder is incomplete, export again") from None
    except OSError as exc:
        raise FormatError(f"{path}: not a readable image ({exc}); export again") from exc
