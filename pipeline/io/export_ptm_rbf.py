"""A true PTM of a learnt-basis (``rbf``) result, for RTIViewer's ``.ptm``: fitted from the result.

An LRGB PTM shows ``L(l) RGB``: one biquadratic luminance per pixel and one colour. The result's own
rendering (``tessera relight --render ptm``, display values) is sampled at the capture's lights, as
a PTM fit of the photos samples them; its channel mean ``E(l)`` is fitted as the PTM by least squares
and the colour ``k_c`` as the least-squares ratio of each channel to ``E``. What the PTM cannot hold
(a highlight narrower than a quadratic, a colour that changes with the light) is the loss, measured
on the quantised file's own rendering (RTIViewer's ``clip(L / 255 * RGB)``) against the rbf
rendering at the same lights, in 8-bit codes. On icon-handheld's gilding it is large (16 codes mean)
and of the size of a PTM fitted to the photos themselves: the biquadratic, not the conversion.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

from pipeline.io.export_common import HP_ORDER, full_range, ptm_weights, read_layers
from pipeline.io.ptm_codec import ptm_lrgb_planes, quantize_ptm
from pipeline.luminance import linear_to_srgb
from pipeline.rbf import model_of

__all__ = ["rbf_lrgb"]

#: float64 values per strip of rows (lights x 3 x rows x cols)
_STRIP_VALUES = 4_000_000
#: bins of the loss's histogram over 0..255 codes (its 99th percentile to 0.001 code)
_LOSS_BINS = 255_000


def _rbf_display(layers: dict[str, np.ndarray], basis: np.ndarray, sl: slice, encoding: str | None) -> np.ndarray:
    """The rbf rendering's display values (0..1) at the sampled lights for rows ``sl``: (M, 3, rows, cols)."""
    coef = layers["coefficients"][:, sl].astype(np.float64)
    rgb = np.clip(layers["rgb"][:, sl].astype(np.float64), 0.0, None)
    if basis.shape[2] == 1:
        basis = np.repeat(basis, 3, axis=2)
    # basis (M, K+1, C): b_0c + sum_k c_k b_kc, times the colour
    value = basis[:, 0, :, None, None] + np.einsum("mkc,krw->mcrw", basis[:, 1:], coef)
    value = np.maximum(value, 0.0) * rgb[None]
    return linear_to_srgb(value) if encoding == "linear" else np.clip(value, 0.0, 1.0)


def _strips(height: int, width: int, lights: int) -> Iterator[slice]:
    rows = max(1, _STRIP_VALUES // max(1, 3 * lights * width))
    for r0 in range(0, height, rows):
        yield slice(r0, min(height, r0 + rows))


class _Loss:
    """The loss's statistics over strips of differences (8-bit codes, 0..255), in memory of one strip:
    sums for the rms and the mean, the maximum, and a histogram of :data:`_LOSS_BINS` bins for the
    99th percentile (the upper edge of the bin where 99 % of the differences are reached)."""

    def __init__(self):
        self.n, self.sum, self.sq, self.max = 0, 0.0, 0.0, 0.0
        self.hist = np.zeros(_LOSS_BINS, np.int64)

    def add(self, d: np.ndarray) -> None:
        self.n += d.size
        self.sum += float(d.sum())
        self.sq += float(np.square(d).sum())
        self.max = max(self.max, float(d.max(initial=0.0)))
        self.hist += np.histogram(d, bins=_LOSS_BINS, range=(0.0, 255.0))[0]

    def info(self) -> dict[str, float]:
        n = max(self.n, 1)
        k = int(np.searchsorted(np.cumsum(self.hist), 0.99 * self.n))
        return {"loss_rms_codes": round(float(np.sqrt(self.sq / n)), 3), "loss_mean_codes": round(self.sum / n, 3),
                "loss_p99_codes": round(min((k + 1) * 255.0 / _LOSS_BINS, self.max), 3),
                "loss_max_codes": round(self.max, 3)}


def rbf_lrgb(result) -> tuple[np.ndarray, np.ndarray, float, dict[str, Any]]:
    """A luminance PTM (HP order) and colour fitted to an rbf result's rendering, and its loss.

    Returns
    -------
    coefficients : (6, row, col) ndarray, the luminance PTM in :data:`HP_ORDER` (display units)
    rgb : (3, row, col) ndarray, its colour
    gain : float, 1 (the PTM is in display values)
    info : dict
        ``fitted_from`` and the loss of the written file's rendering against the rbf rendering at
        the sampled lights: ``loss_rms_codes``, ``loss_mean_codes``, ``loss_p99_codes``,
        ``loss_max_codes`` (8-bit codes), ``loss_lights``, ``loss_radius``.
    """
    attrs = result.attrs
    model = model_of(attrs)
    layers = read_layers(result, ("coefficients", "rgb"), required=("coefficients", "rgb"))
    gain = float(attrs.get("luminance_scale") or full_range(attrs)) / full_range(attrs)
    lights = np.asarray(result.lights, dtype=np.float64).reshape(-1, 3)
    lights = lights / np.linalg.norm(lights, axis=1, keepdims=True)  # the capture's: the rbf is exact there
    basis = model.basis_at(lights) * gain
    w = ptm_weights(lights, HP_ORDER)
    pinv = np.linalg.pinv(w)
    _, height, width = layers["rgb"].shape
    lum = np.zeros((6, height, width))
    colour = np.zeros((3, height, width))
    encoding = attrs.get("encoding")
    for sl in _strips(height, width, len(lights)):
        target = _rbf_display(layers, basis, sl, encoding)
        e = target.mean(axis=1)  # (M, rows, cols)
        ee = (e * e).sum(axis=0)
        colour[:, sl] = np.where(ee > 0, (target * e[:, None]).sum(axis=0) / np.where(ee > 0, ee, 1.0), 0.0)
        lum[:, sl] = np.tensordot(pinv, e, axes=1)
    # the loss of what is written: the quantised file rendered as RTIViewer does
    a, rgb8 = ptm_lrgb_planes(lum, colour, gain=1.0)
    raw, scale, bias = quantize_ptm(a)
    decoded = (raw.astype(np.float64) - bias[:, None, None]) * scale[:, None, None]
    loss = _Loss()
    for sl in _strips(height, width, len(lights)):
        shown = np.clip(np.tensordot(w, decoded[:, sl], axes=1)[:, None] / 255.0 * rgb8[None, :, sl], 0, 255)
        loss.add(np.abs(shown - 255.0 * _rbf_display(layers, basis, sl, encoding)))
    radius = float(np.hypot(lights[:, 0], lights[:, 1]).max())
    info = {"fitted_from": f"the rbf rendering (display values) at the {len(lights)} capture lights; LRGB by least "
                           "squares (channel mean as the PTM, times a least-squares colour)",
            **loss.info(), "loss_lights": int(len(lights)), "loss_radius": round(radius, 4)}
    return lum, colour, 1.0, info
