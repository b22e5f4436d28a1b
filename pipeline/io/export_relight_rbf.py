"""A learnt basis (``rbf``) in relight's mixed-RGB layouts, rendered as OpenLIME renders them.

relight stores a learnt basis as a PCA over the pixels (``colorspace: mrgb``): a mean function and
``nplanes`` RGB functions of the light, tabulated at light samples and written as bytes in
``info.json`` (``basis``), plus ``nplanes`` coefficient planes per pixel (``plane_k.jpg``, three a
file). OpenLIME (``ShaderRTI``, v1.2.6) renders

.. math:: \\mathrm{rgb}(l) = b_0(l) + \\sum_p b_p(l)\\,(t_p - \\mathrm{bias}_p)\\,\\mathrm{scale}_p,
          \\qquad b_p(l) = \\sum_i w_i(l)\\, B_{p,i}

with ``B`` the tabulated functions and ``w_i(l)`` weights that depend on the layout:

* ``type: "bilinear"`` (``BLN.lightWeights``): the samples sit on a ``resolution`` x ``resolution``
  grid of the octahedral map of the hemisphere, rotated by 45 degrees, ``x = (lu + lv) / s``,
  ``y = (lv - lu) / s`` with ``s = |lu| + |lv| + |lw|``, each mapped to ``[0, resolution - 1]``;
  ``w`` are the bilinear weights of the four samples around the light. This is what tessera writes:
  the render is the basis tabulated finely enough that bilinear interpolation holds it.
* ``type: "rbf"`` (``RBF.lightWeights`` through ``AdaptiveRBF(samples, 8, 24)``): Gaussians
  ``exp(-eps d^2)`` over *every* sample, ``d`` the chord distance, normalised, with
  ``eps = 8 / dbar`` and ``dbar`` the mean of the distances weighted by ``exp(-2 d)``. The
  ``sigma`` of ``info.json`` is not read. The spread is wide (about 0.3 in ``lu, lv`` for samples
  over the hemisphere), so a table written for a narrow Gaussian renders blurred, and a table
  cannot be solved for it stably; :func:`adaptive_rbf_weights` is that rule, for reading relight's
  own rbf exports.

tessera's rendering ``I_c(l) = gain rgb_c [b_0c(l) + sum_k c_k b_kc(l)]`` is linear in the
per-pixel vector ``z = (rgb_c, rgb_c c_k)``; on the samples ``F = A z``. The best ``nplanes``-plane
PCA of ``F`` over the pixels follows from the small covariance of ``z`` (:func:`relight_rbf_planes`).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import FormatError, ParameterError
from pipeline.io.atomic import atomic_dir
from pipeline.io.export_common import decode_image, encode_image, full_range, read_layers
from pipeline.quantize import quantize8
from pipeline.rbf import model_of

logger = logging.getLogger(__name__)

__all__ = ["RBF_PLANES", "BLN_RESOLUTION", "RBF_QUALITY", "bln_nodes", "bln_weights", "adaptive_rbf_weights",
           "relight_rbf_planes", "write_relight_rbf", "render_relight_rbf", "read_rbf_basis", "openlime_display"]

#: Coefficient planes of an rbf export (four JPEGs), the side of the bilinear light grid (0.065 in
#: ``lu + lv``) and the planes' JPEG quality: with them OpenLIME's render of icon-handheld stays within
#: about 1.2 codes of tessera's (BENCHMARKS.md, export), where relight's 9 planes lose up to 3 codes
#: to the PCA between capture lights and quality 95 adds up to 1 code.
RBF_PLANES = 12
BLN_RESOLUTION = 32
RBF_QUALITY = 98


def bln_nodes(resolution: int = BLN_RESOLUTION) -> np.ndarray:
    """The light samples of the bilinear layout, (resolution^2, 3) unit vectors, sample ``x + y R``.

    Grid point ``(x, y)`` is ``X = 2 x / (R - 1) - 1``, ``Y = 2 y / (R - 1) - 1`` on the rotated
    octahedral map; its direction is ``lu = (X - Y) / 2``, ``lv = (X + Y) / 2``,
    ``lw = 1 - max(|X|, |Y|)``, normalised (the border of the square is the horizon)."""
    g = 2.0 * np.arange(resolution) / (resolution - 1) - 1.0
    X, Y = (a.ravel() for a in np.meshgrid(g, g))  # index x + y R: x varies fastest
    d = np.stack([(X - Y) / 2.0, (X + Y) / 2.0, 1.0 - np.maximum(np.abs(X), np.abs(Y))], axis=1)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def bln_weights(light, resolution: int = BLN_RESOLUTION) -> np.ndarray:
    """OpenLIME's ``BLN.lightWeights`` interpolation weights of ``light`` over :func:`bln_nodes`, (R^2,)."""
    lu, lv, lw = (float(c) for c in np.asarray(light, dtype=np.float64)[:3])
    s = abs(lu) + abs(lv) + abs(lw)
    x = ((lu + lv) / s + 1.0) / 2.0 * (resolution - 1.0)
    y = ((lv - lu) / s + 1.0) / 2.0 * (resolution - 1.0)
    sx = min(resolution - 2, max(0, int(np.floor(x))))
    sy = min(resolution - 2, max(0, int(np.floor(y))))
    dx, dy = x - sx, y - sy
    w = np.zeros(resolution * resolution)
    for ox, oy, wt in ((0, 0, (1 - dx) * (1 - dy)), (1, 0, dx * (1 - dy)), (0, 1, (1 - dx) * dy), (1, 1, dx * dy)):
        w[(sx + ox) + (sy + oy) * resolution] += wt
    return w


def adaptive_rbf_weights(light, nodes: np.ndarray) -> np.ndarray:
    """OpenLIME's ``AdaptiveRBF(samples, 8, 24).weights`` of ``light`` over ``nodes``, (M,)."""
    d = np.linalg.norm(np.asarray(nodes, dtype=np.float64) - np.asarray(light, dtype=np.float64)[:3], axis=1)
    soft = np.exp(-2.0 * d)
    eps = 8.0 / (np.sum(d * soft) / np.sum(soft))
    w = np.exp(-eps * d * d)
    return w / w.sum()


def _design(model, gain: float, nodes: np.ndarray, k: int) -> np.ndarray:
    """``A`` (3 M, 3 (K + 1)): the rendering on the nodes as a linear map of ``z`` (channel-major)."""
    B = model.basis_at(nodes) * gain  # (M, K+1, C)
    if B.shape[2] == 1:
        B = np.repeat(B, 3, axis=2)
    A = np.zeros((len(nodes), 3, 3 * (k + 1)))
    for c in range(3):
        A[:, c, c * (k + 1):(c + 1) * (k + 1)] = B[:, :, c]
    return A.reshape(len(nodes) * 3, -1)


def _z(coef: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    """Each pixel's ``z`` (P, 3 (K + 1)): ``z[c (K+1) + k] = rgb_c * (1, c_1..c_K)[k]``."""
    coef = np.asarray(coef, dtype=np.float64)
    k = coef.shape[0]
    ones = np.concatenate([np.ones((1, coef[0].size)), coef.reshape(k, -1)], axis=0)  # (K+1, P)
    return (np.asarray(rgb, dtype=np.float64).reshape(3, 1, -1) * ones[None]).reshape(3 * (k + 1), -1).T


def _strips(height: int, width: int, values: int) -> list[slice]:
    """Strips of rows holding about :data:`_STRIP_VALUES` float64 values of ``values`` per pixel."""
    rows = max(1, _STRIP_VALUES // max(1, values * width))
    return [slice(r0, min(height, r0 + rows)) for r0 in range(0, height, rows)]


#: float64 values of ``z`` per strip of rows (the memory of one strip's PCA terms)
_STRIP_VALUES = 4_000_000


class RbfPCA:
    """The best ``nplanes``-plane PCA of the rendering on ``nodes``, from strips of the layers.

    With ``A = Q R`` (``F = A z`` on the nodes), the components are ``Q V`` where ``V``
    diagonalises ``R cov(z) R^T``: the PCA of ``F`` over every pixel without forming ``F``. The
    mean and the covariance of ``z`` are summed strip by strip (``read(sl)`` gives the coefficients
    and the colour of rows ``sl``), so memory is one strip's whatever the image's size.
    """

    def __init__(self, read, height: int, width: int, k: int, model, *, gain: float, nplanes: int,
                 nodes: np.ndarray):
        self.read, self.strips = read, _strips(height, width, 3 * (k + 1))
        self.A = _design(model, gain, nodes, k)
        n = height * width
        self.zm = sum(_z(*read(sl)).sum(axis=0) for sl in self.strips) / n
        cov = np.zeros((self.A.shape[1],) * 2)
        for sl in self.strips:
            zc = _z(*read(sl)) - self.zm
            cov += zc.T @ zc
        Q, self.R = np.linalg.qr(self.A)
        ev, V = np.linalg.eigh(self.R @ cov @ self.R.T)
        self.V = V[:, np.argsort(ev)[::-1][:nplanes]]
        self.mean = (self.A @ self.zm).reshape(len(nodes), 3)
        self.components = (Q @ self.V).T.reshape(-1, len(nodes), 3)  # unit-norm RGB functions
        self._proj = self.R.T @ self.V

    def planes(self, sl: slice) -> np.ndarray:
        """The pixels' coefficients of rows ``sl``, (nplanes, rows, cols)."""
        coef, rgb = self.read(sl)
        return ((_z(coef, rgb) - self.zm) @ self._proj).T.reshape(-1, *np.shape(rgb)[1:])


def relight_rbf_planes(coefficients, rgb, model, *, gain: float, nplanes: int = RBF_PLANES, nodes: np.ndarray):
    """An rbf result as relight's mixed-RGB PCA (:class:`RbfPCA`): a mean and ``nplanes`` RGB
    functions on ``nodes``, and every pixel's coefficients.

    Parameters
    ----------
    coefficients : (K, row, col) array_like
    rgb : (3, row, col) array_like
    model : pipeline.rbf.RBFModel
        Anything with ``basis_at(lights) -> (M, K + 1, C)``.
    gain : float
        ``luminance_scale / full_range`` (display values 0..1).
    nplanes : int
    nodes : (M, 3) ndarray

    Returns
    -------
    mean : (M, 3) ndarray
        The mean function (display values).
    components : (nplanes, M, 3) ndarray
        Unit-norm RGB functions.
    planes : (nplanes, row, col) ndarray
        Each pixel's coefficients.
    """
    coef, rgb = np.asarray(coefficients), np.asarray(rgb)
    k, height, width = coef.shape
    pca = RbfPCA(lambda sl: (coef[:, sl], rgb[:, sl]), height, width, k, model, gain=gain, nplanes=nplanes,
                 nodes=nodes)
    planes = np.concatenate([pca.planes(sl) for sl in pca.strips], axis=1)
    return pca.mean, pca.components, planes


def _layer_strips(result):
    """``read(sl)``: the result's coefficients and colour of rows ``sl`` (float32, non-finite as 0)."""
    arrays = [result.array(name, 0) for name in ("coefficients", "rgb")]
    warned = []

    def read(sl: slice):
        out = []
        for name, arr in zip(("coefficients", "rgb"), arrays):
            a = np.asarray(arr[..., sl, :], dtype=np.float32)
            bad = ~np.isfinite(a)
            if bad.any():
                if name not in warned:
                    logger.warning("%s: layer %s has non-finite values; exported as 0", result.path, name)
                    warned.append(name)
                a = np.where(bad, 0, a).astype(np.float32)
            out.append(a)
        return tuple(out)

    return read


def _basis_bytes(mean: np.ndarray, comps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """relight's byte encoding of the tables: the mean as ``b / 255``, component ``p`` as
    ``(b - 127) / range_p``; returns (bytes (nplanes + 1, M, 3), range (nplanes,))."""
    peak = np.maximum(np.abs(comps).reshape(len(comps), -1).max(axis=1), 1e-12)
    rng = 127.0 / peak
    basis = np.concatenate([np.clip(np.rint(mean * 255.0), 0, 255)[None],
                            np.clip(np.rint(comps * rng[:, None, None] + 127.0), 0, 255)]).astype(np.uint8)
    return basis, rng


def write_relight_rbf(result, out: str | Path, *, fmt: str = "jpg", quality: int | None = None, overwrite: bool = False,
                      nplanes: int = RBF_PLANES, resolution: int = BLN_RESOLUTION,
                      info_hook: Callable[[dict], dict] | None = None) -> Path:
    """Export an rbf result in relight's ``bilinear`` / ``mrgb`` layout, which OpenLIME renders as tessera does.

    ``info.json`` carries relight's keys: ``type`` ``"bilinear"``, ``resolution``, ``nplanes``,
    ``basis`` (bytes, :func:`_basis_bytes`, sample ``x + y R`` of :func:`bln_nodes`), ``materials``
    ``[{range, scale, bias}]``; ``plane_k.<fmt>`` hold planes ``3k..3k+2`` (JPEG at ``quality``,
    default :data:`RBF_QUALITY`). ``info_hook(info)``, when given, is the ``info.json`` written.
    """
    quality = RBF_QUALITY if quality is None else int(quality)
    if fmt not in ("jpg", "png"):
        raise ParameterError(f"format: {fmt!r} is not one relight reads; use 'jpg' or 'png'")
    if int(resolution) < 2:
        raise ParameterError(f"resolution={resolution}: the bilinear light grid needs at least 2 samples a side")
    attrs = result.attrs
    model = model_of(attrs)
    if model is None:
        raise ParameterError(f"{result.path}: basis {attrs.get('basis')!r} is not learnt; use write_relight")
    read_layers(result, (), required=("coefficients", "rgb"))  # both there, else its FormatError
    gain = float(attrs.get("luminance_scale") or full_range(attrs)) / full_range(attrs)
    coefficients = result.array("coefficients", 0)
    n_coef, height, width = coefficients.shape[-3:]
    pca = RbfPCA(_layer_strips(result), height, width, n_coef, model, gain=gain, nplanes=nplanes,
                 nodes=bln_nodes(resolution))
    mean, comps = pca.mean, pca.components
    lo, hi = np.full(nplanes, np.inf), np.full(nplanes, -np.inf)
    for sl in pca.strips:  # the planes' ranges, then the planes quantised in them strip by strip
        planes = pca.planes(sl)
        lo, hi = np.minimum(lo, planes.min(axis=(1, 2))), np.maximum(hi, planes.max(axis=(1, 2)))
    pad = -nplanes % 3
    values = np.zeros((nplanes + pad, height, width), np.uint8)
    for sl in pca.strips:
        q = quantize8(pca.planes(sl), lo=lo, hi=hi)
        values[:nplanes, sl] = q.values
    basis, rng = _basis_bytes(mean, comps)
    info: dict[str, Any] = {
        "width": int(width), "height": int(height), "format": fmt, "type": "bilinear", "colorspace": "mrgb",
        "resolution": int(resolution), "nplanes": int(nplanes), "quality": int(quality), "colorprofile": "RGB",
        "basis": [int(b) for b in basis.reshape(-1)],
        "materials": [{"range": [float(r) for r in rng], "scale": [float(v) for v in q.scale],
                       "bias": [float(v) for v in q.bias]}],
        "lights": [round(float(x), 6) for x in np.asarray(result.lights, dtype=np.float64).reshape(-1)],
        "tessera": {"source": str(result.path), "encoding": attrs.get("encoding"), "basis": attrs.get("basis"),
                    "render": "ptm (f_matte RGB, `tessera relight --render ptm`)"},
    }
    with atomic_dir(out, overwrite=overwrite) as tmp:
        for k in range(values.shape[0] // 3):
            image = np.moveaxis(values[3 * k: 3 * k + 3], 0, -1)
            (tmp / f"plane_{k}.{fmt}").write_bytes(encode_image(image, fmt, quality=quality))
        (tmp / "info.json").write_text(json.dumps(info_hook(info) if info_hook else info))
    return Path(out)


def openlime_display(values) -> np.ndarray:
    """What OpenLIME's canvas shows for display values ``values`` (0..1), as 0..255 codes.

    Its RTI shader turns the rendering to linear (``pow(v, 2.2)``, the default ``isSrgbSimplified``),
    its viewer draws the layers into an 8-bit RGBA offscreen framebuffer, and the last pass encodes
    that back (``pow(v, 1 / 2.2)``): dark values are quantised in linear light (the codes below
    about 21 are 0 or 13), the rest round-trips."""
    v = np.clip(np.asarray(values, dtype=np.float64), 0.0, 1.0)
    return np.rint(255.0 * (np.rint(255.0 * v ** 2.2) / 255.0) ** (1 / 2.2))


def read_rbf_basis(info: dict[str, Any]) -> np.ndarray:
    """The decoded tables of an mrgb ``info.json``, (nplanes + 1, samples, 3), as OpenLIME's ``loadBasis``."""
    n = int(info["nplanes"])
    raw = np.asarray(info["basis"], dtype=np.float64)
    if raw.size % (3 * (n + 1)):
        raise FormatError(f"info.json: {raw.size} basis bytes are not (nplanes + 1) x samples x 3")
    raw = raw.reshape(n + 1, -1, 3)
    rng = np.asarray(info["materials"][0]["range"], dtype=np.float64)
    return np.concatenate([raw[:1] / 255.0, (raw[1:] - 127.0) / rng[:, None, None]])


def render_relight_rbf(folder: str | Path, light) -> np.ndarray:
    """Render a relight ``bilinear`` or ``rbf`` mrgb folder for one light as OpenLIME's ShaderRTI does
    (no clipping).

    Returns
    -------
    (3, row, col) ndarray of float64, display values (0..1).
    """
    folder = Path(folder)
    info = json.loads((folder / "info.json").read_text())
    kind = info.get("type")
    if kind not in ("bilinear", "rbf") or info.get("colorspace") != "mrgb":
        raise FormatError(f"{folder}/info.json: type {kind!r} colorspace {info.get('colorspace')!r}; "
                          "expected bilinear or rbf, mrgb")
    n = int(info["nplanes"])
    mat = info["materials"][0]
    basis = read_rbf_basis(info)
    s = np.asarray(light, dtype=np.float64)
    s = s / np.linalg.norm(s)
    if kind == "bilinear":
        w = bln_weights(s, int(info["resolution"]))
    else:
        w = adaptive_rbf_weights(s, np.asarray(info["lights"], dtype=np.float64).reshape(-1, 3))
    base = np.tensordot(w, basis, axes=(0, 1))  # (n+1, 3)
    H, W = int(info["height"]), int(info["width"])
    out = np.broadcast_to(base[0][:, None, None], (3, H, W)).copy()
    for k in range(-(-n // 3)):
        img = decode_image(folder / f"plane_{k}.{info['format']}").astype(np.float64) / 255.0
        for j in range(3):
            p = 3 * k + j
            if p < n:
                out += base[p + 1][:, None, None] * ((img[..., j] - mat["bias"][p]) * mat["scale"][p])[None]
    return out
