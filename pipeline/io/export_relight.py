"""The relight / OpenLIME layout for a PTM: ``info.json`` plus ``plane_k.jpg`` images.

What relight's builder writes for ``type: ptm, colorspace: rgb`` (checked against the real output in
``shared/data/relight-ptm-fixture``) and what OpenLIME's ``ShaderRTI`` reads:

* ``info.json``: ``width``, ``height``, ``format`` (``jpg`` or ``png``), ``type`` ``"ptm"``,
  ``colorspace`` ``"rgb"``, ``lights`` (flat list ``x0, y0, z0, x1, ...``), ``nplanes`` (18),
  ``materials`` = ``[{"scale": [18 floats], "bias": [18 floats]}]``.
* ``plane_k.<format>`` for ``k = 0 .. 5``: plane ``3k + c`` in channel ``c`` (R, G, B); plane ``3k + c``
  is the coefficient of basis function ``k`` of colour channel ``c``, the basis being
  ``1, lu, lv, lu^2, lu lv, lv^2`` (OpenLIME ``PTM.lightWeights``).
* decoding: ``coef = (texel / 255 - bias) * scale``; the rendered colour (0..1) is
  ``sum_k base_k(l) coef_{3k+c}``.

relight, OpenLIME and RTIViewer show that rendering as a display value, with no colour conversion,
so the planes hold display-referred (sRGB-encoded) values whatever encoding the fit used:

* a fit on encoded values (8-bit captures, the default): tessera's luminance PTM times its colour is an
  RGB PTM exactly, ``coef_{3k+c} = gain * rgb_c * p_k`` with ``gain = luminance_scale / full_range``;
* a fit on linear values (16-bit raw captures): the renderings at the capture's lights are
  sRGB-encoded and refitted per channel (:func:`pipeline.io.export_common.display_planes`); the
  refit's error (8-bit codes) is stated in ``info.json``.

``info.json`` says what the planes hold: ``encoding`` ``"srgb"`` and, under ``tessera``,
``planes_encoding``, ``fit_encoding``, ``conversion`` and its ``conversion_rms_codes`` /
``conversion_max_codes``. Quantisation rounds (:func:`pipeline.quantize.quantize8`).

PNG planes (``fmt="png"``) are lossless but OpenLIME's image layout loads ``plane_k.jpg`` only:
they are for relight and for tessera's own reader, not for OpenLIME.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from pipeline.errors import FormatError, ParameterError
from pipeline.io.atomic import atomic_dir
from pipeline.io.export_common import (
    RELIGHT_ORDER,
    decode_image,
    display_planes,
    encode_image,
    ptm_inputs,
    ptm_weights,
    read_folder_json,
)
from pipeline.io.export_relight_rbf import render_relight_rbf, write_relight_rbf
from pipeline.quantize import dequantize8, quantize8

__all__ = ["RelightPTM", "relight_planes", "write_relight", "write_relight_arrays", "read_relight", "render_relight",
           "write_relight_rbf", "render_relight_rbf"]

INFO_KEYS = ("width", "height", "format", "type", "colorspace", "lights", "nplanes", "materials")
"""Keys every relight ``info.json`` for a PTM carries (the fixture's, less ``sigma`` which only the
RBF basis uses)."""


class RelightPTM(NamedTuple):
    """A relight PTM read back.

    Attributes
    ----------
    coefficients : (nplanes, row, col) ndarray of float32
        Plane ``3k + c``: basis function ``k`` (order ``1, lu, lv, lu^2, lu lv, lv^2``), channel ``c``.
    texels : (nplanes, row, col) ndarray of uint8
    info : dict
        The ``info.json``.
    """

    coefficients: np.ndarray
    texels: np.ndarray
    info: dict[str, Any]

    @property
    def lights(self) -> np.ndarray:
        return np.asarray(self.info.get("lights", []), dtype=np.float64).reshape(-1, 3)


def relight_planes(coefficients, rgb, *, gain: float) -> np.ndarray:
    """RGB PTM planes in relight's order from a luminance PTM and a colour.

    Parameters
    ----------
    coefficients : (6, row, col) array_like
        Luminance PTM in relight's order ``1, lu, lv, lu^2, lu lv, lv^2``.
    rgb : (3, row, col) array_like
        Light-independent colour (mean 1 over channels).
    gain : float
        ``luminance_scale / full_range``.

    Returns
    -------
    (18, row, col) ndarray of float64
        Plane ``3k + c`` = ``gain * rgb_c * p_k``.
    """
    coefficients = np.asarray(coefficients, dtype=np.float64)
    rgb = np.asarray(rgb, dtype=np.float64)
    if coefficients.ndim != 3 or coefficients.shape[0] != 6:
        raise ParameterError(f"coefficients: expected (6, row, col), got {coefficients.shape}")
    if rgb.shape != (3,) + coefficients.shape[1:]:
        raise ParameterError(f"rgb: expected {(3,) + coefficients.shape[1:]}, got {rgb.shape}")
    planes, _info = display_planes(coefficients, rgb, None, gain=gain, encoding="srgb", order=RELIGHT_ORDER)
    return planes.reshape(18, *coefficients.shape[1:])


def write_relight_arrays(
    planes,
    lights,
    out: str | Path,
    *,
    fmt: str = "jpg",
    quality: int = 95,
    overwrite: bool = False,
    extra: dict[str, Any] | None = None,
    info_hook: Callable[[dict], dict] | None = None,
) -> Path:
    """Write RGB PTM planes as a relight folder.

    Parameters
    ----------
    planes : (18, row, col) array_like
        As :func:`relight_planes` returns them.
    lights : (N, 3) array_like
        Light directions of the capture (stored as a flat list).
    out : path
        Folder to create (temporary sibling, renamed at the end).
    fmt : {'jpg', 'png'}, optional
        Image format of the planes; ``png`` is lossless (not for OpenLIME, whose image layout
        loads ``.jpg`` planes only), ``jpg`` (relight's default) is written at ``quality`` without
        chroma subsampling.
    quality : int, optional
    overwrite : bool, optional
    extra : dict, optional
        More keys for ``info.json`` (tessera keeps its provenance there).
    info_hook : callable, optional
        ``info_hook(info)`` is the ``info.json`` written (the service's export cuts tessera's ``source``).

    Returns
    -------
    Path
    """
    if fmt not in ("jpg", "png"):
        raise ParameterError(f"format: {fmt!r} is not one relight reads; use 'jpg' or 'png'")
    planes = np.asarray(planes)
    if planes.ndim != 3 or planes.shape[0] % 3:
        raise ParameterError(f"planes: expected (3 k, row, col), got {planes.shape}")
    q = quantize8(planes)
    height, width = planes.shape[1:]
    info: dict[str, Any] = {
        "width": int(width),
        "height": int(height),
        "format": fmt,
        "type": "ptm",
        "colorspace": "rgb",
        "lights": [float(x) for x in np.asarray(lights, dtype=np.float64).reshape(-1)],
        "nplanes": int(planes.shape[0]),
        "materials": [{"scale": [float(s) for s in q.scale], "bias": [float(b) for b in q.bias]}],
    }
    info.update(extra or {})
    info = info_hook(info) if info_hook else info
    with atomic_dir(out, overwrite=overwrite) as tmp:
        for k in range(planes.shape[0] // 3):
            image = np.moveaxis(q.values[3 * k : 3 * k + 3], 0, -1)
            (tmp / f"plane_{k}.{fmt}").write_bytes(encode_image(image, fmt, quality=quality))
        (tmp / "info.json").write_text(json.dumps(info, indent=1))
    return Path(out)


def write_relight(result, out: str | Path, *, fmt: str = "jpg", quality: int | None = None,
                  overwrite: bool = False, info_hook: Callable[[dict], dict] | None = None) -> Path:
    """Export a tessera PTM result in the relight / OpenLIME layout, planes display-referred (sRGB).

    Parameters
    ----------
    result : pipeline.io.result.Result
    out : path
    fmt : {'jpg', 'png'}, optional
        ``png`` is lossless but not read by OpenLIME's image layout (``plane_k.jpg`` only).
    quality : int, optional
        JPEG quality; default 95 for a PTM, ``RBF_QUALITY`` (98) for a learnt basis's planes.
    overwrite : bool, optional
    info_hook : callable, optional
        ``info_hook(info)`` is the ``info.json`` written.

    Returns
    -------
    Path
    """
    attrs = result.attrs
    if attrs.get("basis_model"):  # a learnt basis: relight's bilinear mrgb layout
        return write_relight_rbf(result, out, fmt=fmt, quality=quality, overwrite=overwrite, info_hook=info_hook)
    quality = 95 if quality is None else int(quality)
    coef, rgb, gain = ptm_inputs(result, RELIGHT_ORDER)
    planes, info = display_planes(coef, rgb, result.lights, gain=gain, encoding=attrs.get("encoding"),
                                  order=RELIGHT_ORDER)
    planes = planes.reshape(18, *coef.shape[1:])
    extra = {"encoding": "srgb",
             "tessera": {"source": str(result.path), "basis": attrs.get("basis"), **info}}
    return write_relight_arrays(planes, result.lights, out, fmt=fmt, quality=quality, overwrite=overwrite, extra=extra,
                                info_hook=info_hook)


def read_relight(path: str | Path) -> RelightPTM:
    """Read a relight PTM folder (``info.json`` + ``plane_k`` images), ours or relight's own.

    Parameters
    ----------
    path : path
        The folder.

    Returns
    -------
    RelightPTM
    """
    path = Path(path)
    info_path, info = read_folder_json(path, "info.json", written_by="relight or `tessera export --format relight`")
    missing = [k for k in INFO_KEYS if k not in info]
    if missing:
        raise FormatError(f"{info_path}: missing keys {missing}; not a relight info.json")
    if info["type"] != "ptm" or info["colorspace"] != "rgb":
        raise FormatError(
            f"{info_path}: type {info['type']!r} colorspace {info['colorspace']!r} is not supported; only ptm / rgb is read"
        )
    nplanes = int(info["nplanes"])
    material = info["materials"][0]
    scale, bias = np.asarray(material["scale"], float), np.asarray(material["bias"], float)
    if nplanes != 18 or scale.shape != (nplanes,) or bias.shape != (nplanes,):
        raise FormatError(f"{info_path}: a ptm/rgb needs 18 planes with 18 scales and biases, got {nplanes}, "
                          f"{scale.shape[0]}, {bias.shape[0]}")
    height, width = int(info["height"]), int(info["width"])
    texels = np.zeros((nplanes, height, width), np.uint8)
    for k in range(nplanes // 3):
        plane_path = path / f"plane_{k}.{info['format']}"
        image = decode_image(plane_path)
        if image.shape != (height, width, 3):
            raise FormatError(f"{plane_path}: expected {height}x{width} RGB, got {image.shape}; export again")
        texels[3 * k : 3 * k + 3] = np.moveaxis(image, -1, 0)
    return RelightPTM(dequantize8(texels, scale, bias), texels, info)


def render_relight(ptm: RelightPTM, light) -> np.ndarray:
    """Render a relight PTM for one light as OpenLIME does (no clipping).

    Parameters
    ----------
    ptm : RelightPTM
    light : (2,) or (3,) array_like

    Returns
    -------
    (3, row, col) ndarray of float32
        Display values, 0..1 for a well-exposed capture.
    """
    w = ptm_weights(np.asarray(light, dtype=np.float64)[None, :2], RELIGHT_ORDER)[0]
    c = ptm.coefficients.astype(np.float64).reshape(6, 3, *ptm.coefficients.shape[1:])
    return np.tensordot(w, c, axes=1).astype(np.float32)
