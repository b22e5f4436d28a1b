"""HP PTM 1.2 files, ``PTM_FORMAT_LRGB`` (what CHI's RTIViewer opens), written from a result and read
back for round-trip tests.

File layout (Malzbender, Gelb, Wolters: "Polynomial Texture Map (.ptm) File Format", HP Labs 2001):

.. code-block:: text

    PTM_1.2\\n
    PTM_FORMAT_LRGB\\n
    <width>\\n
    <height>\\n
    <scale0> ... <scale5>\\n          six floats
    <bias0> ... <bias5>\\n            six integers
    <coefficients>                    width*height*6 bytes: a0..a5 per pixel
    <rgb>                             width*height*3 bytes: R, G, B per pixel

Both blocks run from the **bottom** scanline up, left to right. A coefficient decodes as
``a_i = (byte - bias_i) * scale_i``; the luminance ``L = a0 lu^2 + a1 lv^2 + a2 lu lv + a3 lu + a4 lv
+ a5`` is in byte units (255 = full) and the displayed colour is ``L / 255 * RGB``.

A tessera result holds the luminance PTM of ``L = m / luminance_scale`` and the colour ``rgb`` with
mean 1 (eq. 2.33), so a rendering in the capture's units (0..1 of its full range) is
``gain * L(l) * rgb`` with ``gain = luminance_scale / full_range``. The writer stores
``RGB = round(255 rgb / rgb_max)`` and ``a_k = 255 * gain * rgb_max * p_k``.

RTIViewer shows ``L / 255 * RGB`` as display values, so a fit on linear values (16-bit raw captures)
is first made display-referred (:func:`pipeline.io.export_common.display_lrgb`: the sRGB-encoded
renderings at the capture's lights refitted as a luminance PTM times a colour; its error in 8-bit
codes is logged). A fit on encoded values is written as it is.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import NamedTuple

import numpy as np

from pipeline.errors import FormatError
from pipeline.io.atomic import atomic_file
from pipeline.io.export_common import HP_ORDER, display_lrgb, ptm_inputs, ptm_weights
from pipeline.io.export_ptm_rbf import rbf_lrgb
from pipeline.io.ptm_codec import ptm_lrgb_planes, quantize_ptm
from pipeline.rbf import model_of

logger = logging.getLogger(__name__)

__all__ = ["PTMFile", "ptm_lrgb_planes", "quantize_ptm", "write_ptm", "write_ptm_arrays", "ptm_arrays", "read_ptm", "render_ptm"]

MAGIC = "PTM_1.2"
FORMAT_LRGB = "PTM_FORMAT_LRGB"


class PTMFile(NamedTuple):
    """A decoded LRGB PTM, top row first.

    Attributes
    ----------
    coefficients : (6, row, col) ndarray of float32
        ``a0 .. a5`` (HP order lu^2, lv^2, lu lv, lu, lv, 1), decoded, in byte units.
    raw : (6, row, col) ndarray of uint8
        The stored coefficient bytes.
    rgb : (3, row, col) ndarray of uint8
    scale : (6,) ndarray of float64
    bias : (6,) ndarray of int64
    """

    coefficients: np.ndarray
    raw: np.ndarray
    rgb: np.ndarray
    scale: np.ndarray
    bias: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return self.rgb.shape[1:]


def write_ptm_arrays(coefficients, rgb, out: str | Path, *, gain: float, overwrite: bool = False) -> Path:
    """Write an LRGB ``.ptm`` file from in-memory layers (see :func:`ptm_lrgb_planes`).

    Parameters
    ----------
    coefficients : (6, row, col) array_like
        HP order, luminance in [0, 1].
    rgb : (3, row, col) array_like
    out : path
        The ``.ptm`` file; written to a temporary sibling and renamed.
    gain : float
    overwrite : bool, optional

    Returns
    -------
    Path
    """
    a, rgb8 = ptm_lrgb_planes(coefficients, rgb, gain=gain)
    raw, scale, bias = quantize_ptm(a)
    height, width = rgb8.shape[1:]
    header = (
        f"{MAGIC}\n{FORMAT_LRGB}\n{width}\n{height}\n"
        + " ".join(f"{s:.9g}" for s in scale) + "\n"
        + " ".join(str(int(b)) for b in bias) + "\n"
    )
    # bottom scanline first, then pixel-interleaved bytes
    coef_block = np.ascontiguousarray(np.moveaxis(raw[:, ::-1, :], 0, -1))
    rgb_block = np.ascontiguousarray(np.moveaxis(rgb8[:, ::-1, :], 0, -1))
    with atomic_file(out, overwrite=overwrite) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(header.encode("ascii"))
            fh.write(coef_block.tobytes())
            fh.write(rgb_block.tobytes())
    return Path(out)


def ptm_arrays(result) -> tuple[np.ndarray, np.ndarray, float, dict]:
    """What :func:`write_ptm` writes of a result: (luminance PTM in HP order, colour, gain, info).

    A PTM result is written as it is (made display-referred for a linear fit); a learnt basis
    (``rbf``) is fitted as a PTM from its rendering, ``info`` holding the loss
    (:func:`pipeline.io.export_ptm_rbf.rbf_lrgb`)."""
    if model_of(result.attrs) is not None:
        return rbf_lrgb(result)
    coef, rgb, gain = ptm_inputs(result, HP_ORDER)
    return display_lrgb(coef, rgb, result.lights, gain=gain, encoding=result.attrs.get("encoding"), order=HP_ORDER)


def write_ptm(result, out: str | Path, *, overwrite: bool = False) -> Path:
    """Write a tessera result as an HP PTM 1.2 ``PTM_FORMAT_LRGB`` file.

    Parameters
    ----------
    result : pipeline.io.result.Result
        A result with ``coefficients`` and ``rgb`` layers: a PTM fit, or a learnt basis (fitted as
        a PTM from its rendering, :func:`ptm_arrays`; the loss is logged).
    out : path
        The ``.ptm`` file to write.
    overwrite : bool, optional

    Returns
    -------
    Path
    """
    coef, rgb, gain, info = ptm_arrays(result)
    if "loss_rms_codes" in info:
        logger.info("%s: PTM %s; loss against the rbf rendering %.2f codes rms, %.2f mean, %.1f at most", out,
                    info["fitted_from"], info["loss_rms_codes"], info["loss_mean_codes"], info["loss_max_codes"])
    elif info["fit_encoding"] != "srgb":
        logger.info("%s: %s; error at the capture's lights %.2f codes rms, %.1f at most", out, info["conversion"],
                    info["conversion_rms_codes"], info["conversion_max_codes"])
    return write_ptm_arrays(coef, rgb, out, gain=gain, overwrite=overwrite)


def _tokens(fh, n: int, path) -> list[str]:
    out: list[str] = []
    while len(out) < n:
        line = fh.readline()
        if not line:
            raise FormatError(f"{path}: the PTM header ends early; the file is truncated, write it again")
        out.extend(line.decode("ascii", "replace").split())
    if len(out) != n:
        raise FormatError(f"{path}: expected {n} numbers in the PTM header, found {len(out)}")
    return out


def read_ptm(path: str | Path) -> PTMFile:
    """Read an HP PTM 1.2 ``PTM_FORMAT_LRGB`` file.

    Parameters
    ----------
    path : path

    Returns
    -------
    PTMFile
        Planes channel-first, top row first.
    """
    path = Path(path)
    if not path.is_file():
        raise FormatError(f"{path}: no such PTM file")
    with open(path, "rb") as fh:
        magic = fh.readline().strip().decode("ascii", "replace")
        if magic != MAGIC:
            raise FormatError(f"{path}:1: expected {MAGIC!r}, found {magic[:20]!r}; not a PTM 1.2 file")
        fmt = fh.readline().strip().decode("ascii", "replace")
        if fmt != FORMAT_LRGB:
            raise FormatError(f"{path}:2: format {fmt!r} is not supported; only {FORMAT_LRGB} is read")
        try:
            width, height = (int(t) for t in _tokens(fh, 2, path))
            scale = np.array([float(t) for t in _tokens(fh, 6, path)])
            bias = np.array([int(t) for t in _tokens(fh, 6, path)], dtype=np.int64)
        except ValueError as exc:
            raise FormatError(f"{path}: malformed PTM header ({exc}); write the file again") from exc
        if width <= 0 or height <= 0:
            raise FormatError(f"{path}: image size {width} x {height} is not positive")
        data = fh.read()
    n = width * height
    if len(data) != 9 * n:
        raise FormatError(f"{path}: expected {9 * n} data bytes for {width} x {height}, found {len(data)}; truncated")
    buf = np.frombuffer(data, dtype=np.uint8)
    raw = np.moveaxis(buf[: 6 * n].reshape(height, width, 6), -1, 0)[:, ::-1, :]
    rgb = np.moveaxis(buf[6 * n :].reshape(height, width, 3), -1, 0)[:, ::-1, :]
    coef = ((raw.astype(np.float64) - bias[:, None, None]) * scale[:, None, None]).astype(np.float32)
    return PTMFile(coef, np.ascontiguousarray(raw), np.ascontiguousarray(rgb), scale, bias)


def render_ptm(ptm: PTMFile, light) -> np.ndarray:
    """Render an LRGB PTM for one light as RTIViewer does: ``clip(L / 255 * RGB)``.

    Parameters
    ----------
    ptm : PTMFile
    light : (2,) or (3,) array_like
        ``(lu, lv[, lw])``.

    Returns
    -------
    (3, row, col) ndarray of float32
        Values in 0..255.
    """
    w = ptm_weights(np.asarray(light, dtype=np.float64)[None, :2], HP_ORDER)[0]
    lum = np.tensordot(w, ptm.coefficients.astype(np.float64), axes=1)
    return np.clip(lum[None] / 255.0 * ptm.rgb, 0, 255).astype(np.float32)
