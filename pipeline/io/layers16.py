"""The thesis's 16-bit layers (§4.2, §4.3): coefficient, colour and gloss planes as 16-bit TIFFs.

A folder written by :func:`write_layers16` holds

==========================  =====================================================================
``coefficients_0-2.tif``    (Y, X, 3) uint16: p0, p1, p2 in R, G, B (fig. 4.2a)
``coefficients_3-5.tif``    (Y, X, 3) uint16: p3, p4, p5 (fig. 4.2b); a basis with K > 6 terms gets
                            more files in threes, the last padded with zero planes
``rgb.tif``                 (Y, X, 3) uint16: the light-independent colour (fig. 4.2c)
``g2.tif``, ``g3.tif``      (Y, X) uint16: the gloss coefficients (figs. 4.7, 4.8)
``layers16.json``           the scale and bias of every plane (6 + 6 for the PTM coefficients, the
                            thesis's 12 numbers, plus those of RGB, G2 and G3), basis, terms,
                            luminance scale, size
==========================  =====================================================================

Each plane is stored as ``q = (p_raw - b) * s`` (:func:`pipeline.quantize.quantize16`), so reading
back gives every value within half a 16-bit step of the float32 layer.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import tifffile

from pipeline.errors import FormatError, ParameterError
from pipeline.io.atomic import atomic_dir
from pipeline.io.export_common import read_folder_json
from pipeline.quantize import dequantize16, quantize16

__all__ = ["LAYERS16_FORMAT", "write_layers16", "read_layers16"]

LAYERS16_FORMAT = "tessera-layers16/1"
_META = "layers16.json"
_OPTIONAL = ("rgb", "g2", "g3")


def _coefficient_files(k: int) -> list[tuple[str, int, int]]:
    return [(f"coefficients_{i}-{i + 2}.tif", i, min(i + 3, k)) for i in range(0, k, 3)]


def _plain(values) -> list[float]:
    return [float(v) for v in np.asarray(values).reshape(-1)]


def _layers_of(result) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read the needed layers and attrs from a :class:`pipeline.io.result.Result` or its path."""
    if isinstance(result, (str, Path)):
        from pipeline.io.result import open_result  # lazy: pipeline.io.result, loaded when _layers_of() runs

        result = open_result(result)
    layers = {}
    for name in ("coefficients",) + _OPTIONAL:
        if name in result.layers:
            layers[name] = np.asarray(result.read(name))
    if "coefficients" not in layers:
        raise FormatError(f"{result.path}: the result has no 'coefficients' layer; nothing to write as 16-bit layers")
    attrs = dict(result.attrs)
    coef_attrs = dict(result.array("coefficients").attrs)
    attrs.setdefault("terms", coef_attrs.get("terms"))
    attrs.setdefault("basis", coef_attrs.get("basis"))
    return layers, attrs


def write_layers16(result, out_dir: str | Path, *, overwrite: bool = False) -> Path:
    """Write a result's coefficient, RGB and gloss layers as 16-bit TIFFs plus their scale/bias JSON.

    Parameters
    ----------
    result : pipeline.io.result.Result or path
        The result (as opened by :func:`pipeline.io.result.open_result`) or its folder.
    out_dir : path
        Folder to create. It is written as a temporary sibling and renamed at the end, so nothing
        half-written is left behind.
    overwrite : bool, optional
        Replace ``out_dir`` if it exists.

    Returns
    -------
    Path
        ``out_dir``.
    """
    layers, attrs = _layers_of(result)
    return write_layers16_arrays(layers, out_dir, attrs=attrs, overwrite=overwrite)


def write_layers16_arrays(
    layers: Mapping[str, np.ndarray],
    out_dir: str | Path,
    *,
    attrs: Mapping[str, Any] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write in-memory layers as 16-bit TIFFs (see :func:`write_layers16`).

    Parameters
    ----------
    layers : mapping
        ``coefficients`` (K, Y, X) required; ``rgb`` (3, Y, X), ``g2`` and ``g3`` (Y, X) optional.
        Every value must be finite.
    out_dir : path
    attrs : mapping, optional
        Result attributes; ``basis``, ``terms``, ``luminance_scale``, ``bit_depth`` and
        ``encoding`` are copied into the JSON when present.
    overwrite : bool, optional

    Returns
    -------
    Path
    """
    out_dir = Path(out_dir)
    attrs = dict(attrs or {})
    if out_dir.exists() and not overwrite:
        raise ParameterError(f"{out_dir}: exists; choose a new output folder or pass overwrite")
    if "coefficients" not in layers:
        raise ParameterError("layers: 'coefficients' is required for the 16-bit layers")
    coef = np.asarray(layers["coefficients"])
    if coef.ndim != 3:
        raise ParameterError(f"coefficients: expected (K, Y, X), got shape {coef.shape}")
    k, height, width = coef.shape
    meta: dict[str, Any] = {
        "format": LAYERS16_FORMAT,
        "width": int(width),
        "height": int(height),
        "basis": attrs.get("basis"),
        "terms": attrs.get("terms"),
        "luminance_scale": attrs.get("luminance_scale"),
        "bit_depth": attrs.get("bit_depth"),
        "encoding": attrs.get("encoding"),
        "convention": "p_raw = q / scale + bias (q = (p_raw - bias) * scale, thesis 4.2)",
        "files": {},
    }
    if attrs.get("basis_model"):  # a learnt basis: its functions of the light, needed to relight
        meta["basis_model"] = attrs["basis_model"]
    with atomic_dir(out_dir) as tmp:
        q = quantize16(coef)
        meta["coefficients"] = {"scale": _plain(q.scale), "bias": _plain(q.bias)}
        for fname, lo, hi in _coefficient_files(k):
            planes = np.zeros((3, height, width), np.uint16)
            planes[: hi - lo] = q.values[lo:hi]
            _write_tiff(tmp / fname, np.moveaxis(planes, 0, -1))
            meta["files"][fname] = {"layer": "coefficients", "planes": list(range(lo, hi))}
        for name in _OPTIONAL:
            if name not in layers:
                continue
            arr = np.asarray(layers[name])
            expected = (3, height, width) if name == "rgb" else (height, width)
            if arr.shape != expected:
                raise ParameterError(f"{name}: expected shape {expected}, got {arr.shape}")
            qn = quantize16(arr)
            image = np.moveaxis(qn.values, 0, -1) if name == "rgb" else qn.values[0]
            _write_tiff(tmp / f"{name}.tif", image)
            meta[name] = {"scale": _plain(qn.scale), "bias": _plain(qn.bias)}
            meta["files"][f"{name}.tif"] = {"layer": name, "planes": list(range(qn.values.shape[0]))}
        (tmp / _META).write_text(json.dumps(meta, indent=1))
    return out_dir


def _write_tiff(path: Path, image: np.ndarray) -> None:
    tifffile.imwrite(path, image, photometric="rgb" if image.ndim == 3 else "minisblack", compression="zlib")


def read_layers16(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read the folder ``path`` written by :func:`write_layers16` back to float32 layers.

    Returns
    -------
    layers : dict
        ``coefficients`` (K, Y, X) float32 and, when written, ``rgb`` (3, Y, X), ``g2``, ``g3`` (Y, X).
    meta : dict
        The content of ``layers16.json``.
    """
    path = Path(path)
    meta_path, meta = read_folder_json(path, _META, written_by="`tessera export --format tiff16`")
    if meta.get("format") != LAYERS16_FORMAT:
        raise FormatError(f"{meta_path}: format is {meta.get('format')!r}, expected {LAYERS16_FORMAT!r}")
    height, width = int(meta["height"]), int(meta["width"])
    by_layer: dict[str, dict[int, np.ndarray]] = {}
    for fname, info in meta["files"].items():
        fpath = path / fname
        if not fpath.is_file():
            raise FormatError(f"{fpath}: missing; the 16-bit layers folder is incomplete, write it again")
        image = tifffile.imread(fpath)
        if image.dtype != np.uint16 or image.shape[:2] != (height, width):
            raise FormatError(
                f"{fpath}: expected {height}x{width} uint16, got {image.shape} {image.dtype}; write it again"
            )
        planes = image[None] if image.ndim == 2 else np.moveaxis(image, -1, 0)
        for j, plane_index in enumerate(info["planes"]):
            by_layer.setdefault(info["layer"], {})[int(plane_index)] = planes[j]
    layers = {}
    for name, planes in by_layer.items():
        q = np.stack([planes[i] for i in sorted(planes)])
        values = dequantize16(q, meta[name]["scale"], meta[name]["bias"])
        layers[name] = values if name in ("coefficients", "rgb") else values[0]
    return layers, meta
