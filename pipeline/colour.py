"""Colour and exposure calibration (thesis §3.6.1, §3.6.2): white balance, per-light gains, exposure.

Gains here are **corrections**: the image values are multiplied by them (``capture.json``'s
``light_gains``, as the ingest applies them). A light twice as bright as the reference gets 0.5.

- White balance from a white reference patch (eq. 3.3): ``diag(1/Rw, 1/Gw, 1/Bw)``, scaled so the
  patch's mean over channels is unchanged (:func:`white_balance`).
- Per-light intensity and colour gains from a capture of a flat matte white target, one image per
  light of the dome (:func:`dome_gains`). A Lambertian target under light ``i`` shows
  ``m_ic = E_i s_ic a_c lw_i`` (emitted power, light colour, target albedo, the cosine of the
  incidence on a flat target): dividing by ``lw_i`` leaves the light's own output, and the gain is
  the median light's output over light ``i``'s, per channel. The result is a
  :class:`DomeCalibration`, stored as JSON and reused for every set of that dome.
- Exposure check (:func:`exposure_outliers`): each image's brightness against a smooth model of
  brightness over the light direction; images off by more than a third of a stop (and by more than
  3.5 robust sigmas) are flagged with the correction that brings them back.

Pure kernels: arrays in, arrays out; the JSON file is read and written by the workers.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.errors import CalibrationError, FormatError, ParameterError

DOME_FORMAT = "tessera-dome-calibration/1"

MIN_LW = 0.05
"""Lights this close to the horizon (lw below it) cannot be calibrated on a flat target."""


def region_slices(region, shape: tuple[int, int], *, name: str = "region") -> tuple[slice, slice]:
    """``(x, y, w, h)`` in pixels -> (row slice, col slice), checked against ``shape = (H, W)``."""
    try:
        x, y, w, h = (int(v) for v in region)
    except (TypeError, ValueError):
        raise ParameterError(f"{name}={region!r}: give four integers x y w h in pixels") from None
    H, W = shape
    if w <= 0 or h <= 0 or x < 0 or y < 0 or x + w > W or y + h > H:
        raise ParameterError(f"{name}={[x, y, w, h]} is not inside the {W}x{H} image; give x y w h in pixels")
    return slice(y, y + h), slice(x, x + w)


def patch_mean(image: np.ndarray, region, *, saturation: float | None = None, name: str = "region") -> np.ndarray:
    """Per-channel mean of ``image`` (row, col, channel) over ``region``; (channel,) float64.

    Raises
    ------
    CalibrationError
        When more than 1% of the patch is clipped at ``saturation`` (the dtype maximum for integers).
    """
    image = np.asarray(image)
    if image.ndim == 2:
        image = image[:, :, None]
    rs, cs = region_slices(region, image.shape[:2], name=name)
    patch = image[rs, cs]
    if saturation is None and np.issubdtype(patch.dtype, np.integer):
        saturation = float(np.iinfo(patch.dtype).max)
    if saturation is not None:
        frac = float((patch >= saturation).any(axis=-1).mean())
        if frac > 0.01:
            raise CalibrationError(f"{name}: {100 * frac:.0f}% of the white patch is saturated; lower the exposure")
    return patch.reshape(-1, patch.shape[-1]).astype(np.float64).mean(axis=0)


def white_balance(white: np.ndarray) -> np.ndarray:
    """Per-channel gains from the white patch's mean colour (eq. 3.3).

    .. math:: g_c = \\frac{\\bar w}{w_c}, \\qquad \\bar w = \\tfrac{1}{C} \\sum_c w_c

    Parameters
    ----------
    white : (channel,) array
        The white patch's mean value per channel.

    Returns
    -------
    (channel,) float64, mean-preserving: ``mean_c(g_c w_c) = mean_c(w_c)``.
    """
    w = np.asarray(white, dtype=np.float64).ravel()
    if not np.all(np.isfinite(w)) or np.any(w <= 0):
        raise CalibrationError(f"white patch values {w.round(4).tolist()} are not all positive; "
                               "check the white_region (it must be on the white reference)")
    return w.mean() / w


def apply_gains(image: np.ndarray, gains: np.ndarray) -> np.ndarray:
    """``image * gains`` per channel as float32 (row, col, channel) (gains (channel,))."""
    img = np.asarray(image, dtype=np.float32)
    g = np.asarray(gains, dtype=np.float32).ravel()
    if img.ndim == 2:
        img = img[:, :, None]
    if g.size not in (1, img.shape[-1]):
        raise ParameterError(f"gains has {g.size} values for {img.shape[-1]} channels")
    return img * g


@dataclass
class DomeCalibration:
    """Per-light gains of one dome, from a flat white target capture.

    ``gains`` (light, channel): multiply image ``i`` by ``gains[i]`` (intensity and colour of that
    light relative to the dome's median light); ``white_balance`` (channel,): the dome's overall
    white balance from the same target. ``lights`` (light, 3) the directions used; ``names`` the
    image names of the target capture, for matching.
    """

    dome: str
    names: list[str]
    lights: np.ndarray
    gains: np.ndarray
    white_balance: np.ndarray
    output: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (light, channel) raw outputs
    source: str = ""
    region: tuple[int, int, int, int] | None = None

    def combined(self) -> np.ndarray:
        """(light, channel) gains including the white balance: what ``capture.json`` needs."""
        return self.gains * self.white_balance[None, :]

    def to_dict(self) -> dict:
        return {
            "format": DOME_FORMAT,
            "dome": self.dome,
            "source": self.source,
            "region": list(self.region) if self.region is not None else None,
            "names": list(self.names),
            "lights": np.asarray(self.lights).round(9).tolist(),
            "gains": np.asarray(self.gains).round(9).tolist(),
            "white_balance": np.asarray(self.white_balance).round(9).tolist(),
            "output": np.asarray(self.output).round(6).tolist(),
        }

    @classmethod
    def from_dict(cls, data: dict, *, source: str = "dome calibration") -> "DomeCalibration":
        if not isinstance(data, dict) or data.get("format") != DOME_FORMAT:
            raise FormatError(f"{source}: not a tessera dome calibration (expected format {DOME_FORMAT!r}); "
                              "make one with `tessera calibrate dome`")
        try:
            gains = np.asarray(data["gains"], dtype=np.float64)
            wb = np.asarray(data["white_balance"], dtype=np.float64)
            lights = np.asarray(data["lights"], dtype=np.float64)
            names = [str(n) for n in data["names"]]
        except (KeyError, TypeError, ValueError) as exc:
            raise FormatError(f"{source}: field {exc} missing or malformed; make it again with `tessera calibrate dome`") from None
        if gains.ndim != 2 or len(gains) != len(names) or lights.shape != (len(names), 3) or wb.shape != (gains.shape[1],):
            raise FormatError(f"{source}: gains {gains.shape}, lights {lights.shape}, white_balance {wb.shape} and "
                              f"{len(names)} names do not agree")
        if not (np.all(np.isfinite(gains)) and np.all(gains > 0) and np.all(np.isfinite(wb)) and np.all(wb > 0)):
            raise FormatError(f"{source}: gains must be positive finite numbers")
        region = data.get("region")
        return cls(str(data.get("dome", "")), names, lights, gains, wb,
                   np.asarray(data.get("output", []), dtype=np.float64), str(data.get("source", "")),
                   tuple(region) if region else None)


def dome_gains(
    white_means: np.ndarray,
    lights: np.ndarray,
    *,
    dome: str = "",
    names: list[str] | None = None,
    source: str = "",
    region=None,
) -> DomeCalibration:
    """Per-light gains from a flat matte white target lit by each light of a dome.

    .. math::

        e_{ic} = \\frac{m_{ic}}{l_{w,i}}, \\qquad g_{ic} = \\frac{\\operatorname{median}_j e_{jc}}{e_{ic}},
        \\qquad \\mathrm{wb}_c = \\frac{\\overline{\\operatorname{median}_j e_{j\\cdot}}}{\\operatorname{median}_j e_{jc}}

    Parameters
    ----------
    white_means : (light, channel) array
        Mean value of the target (over its region) in each image.
    lights : (light, 3) array
        Unit light directions of the dome.

    Returns
    -------
    DomeCalibration

    Raises
    ------
    CalibrationError
        For a light too close to the horizon (``lw < MIN_LW``) or a dark image.
    """
    m = np.asarray(white_means, dtype=np.float64)
    if m.ndim == 1:
        m = m[:, None]
    lights = np.asarray(lights, dtype=np.float64)
    if lights.shape != (len(m), 3):
        raise ParameterError(f"lights {lights.shape} for {len(m)} white images: need one (lu, lv, lw) per image")
    names = list(names) if names is not None else [f"image {i}" for i in range(len(m))]
    low = np.nonzero(lights[:, 2] < MIN_LW)[0]
    if len(low):
        raise CalibrationError(f"{names[low[0]]}: light at lw={lights[low[0], 2]:.3f}, too close to the horizon to "
                               f"calibrate on a flat target (need lw >= {MIN_LW})")
    dark = np.nonzero(~np.all(m > 0, axis=1))[0]
    if len(dark):
        raise CalibrationError(f"{names[dark[0]]}: the white target is black in this image; was the light on?")
    e = m / lights[:, 2:3]
    ref = np.median(e, axis=0)
    gains = ref[None, :] / e
    wb = white_balance(ref)
    return DomeCalibration(dome, names, lights, gains, wb, e, source,
                           tuple(int(v) for v in region) if region is not None else None)


@dataclass
class ExposureCheck:
    """Per-image exposure against the rest of the set.

    ``stops`` (light,) the image's brightness minus the model's, in stops (log2);
    ``outliers`` (light,) bool; ``correction`` (light,) the gain that brings each image back
    (1 where not flagged); ``sigma`` the robust spread of ``stops``, in stops.
    """

    stops: np.ndarray
    outliers: np.ndarray
    correction: np.ndarray
    sigma: float
    model: str


def exposure_outliers(
    brightness: np.ndarray,
    lights: np.ndarray,
    *,
    threshold_stops: float = 1.0 / 3.0,
    k_sigma: float = 3.5,
) -> ExposureCheck:
    """Flag images whose exposure differs from the rest of the set.

    The brightness of an image varies with its light's direction; a smooth model of it,
    ``b = c . (lu, lv, lw, lu^2, lv^2, lu lv)`` (the Lambertian mean shading plus quadratic terms;
    ``b = c lw`` with fewer than 12 images), is fitted in relative terms with Tukey's biweight
    (robust to the outliers it looks for), and an image is flagged when its residual
    ``log2(b / model)`` is above ``threshold_stops`` and above ``k_sigma`` robust sigmas.

    Parameters
    ----------
    brightness : (light,) array
        A robust brightness of each image (e.g. its median luminance), positive.
    lights : (light, 3) array

    Returns
    -------
    ExposureCheck
    """
    b = np.asarray(brightness, dtype=np.float64).ravel()
    lights = np.asarray(lights, dtype=np.float64)
    if lights.shape != (len(b), 3):
        raise ParameterError(f"lights {lights.shape} for {len(b)} brightness values")
    if np.any(~np.isfinite(b)) or np.any(b <= 0):
        bad = int(np.nonzero(~(np.isfinite(b) & (b > 0)))[0][0])
        raise CalibrationError(f"image {bad} is black (brightness {b[bad]}); was the light on?")
    u, v, lw = lights[:, 0], lights[:, 1], lights[:, 2]
    if len(b) >= 12:
        # Lambertian mean shading (lu, lv, lw) plus the quadratic terms of a PTM for the rest
        a = np.column_stack([u, v, lw, u * u, v * v, u * v])
        model = "lambertian+quadratic"
    else:
        a = lw[:, None]
        model = "lambertian"
    w = np.ones_like(b)
    for _ in range(30):
        sw = w / b  # relative errors: residuals in stops
        coef, *_ = np.linalg.lstsq(a * sw[:, None], b * sw, rcond=None)
        fit = a @ coef
        r = np.log2(b / np.maximum(fit, 1e-12 * b.max()))
        s = 1.4826 * np.median(np.abs(r - np.median(r))) + 1e-9
        t = r / (4.685 * s)
        w_new = np.where(np.abs(t) < 1, (1 - t * t) ** 2, 0.0)
        if np.allclose(w_new, w, atol=1e-6):
            break
        w = w_new
    sigma = float(1.4826 * np.median(np.abs(r)))
    out = (np.abs(r) > threshold_stops) & (np.abs(r) > k_sigma * max(sigma, 1e-6))
    corr = np.where(out, 2.0 ** (-r), 1.0)
    return ExposureCheck(r, out, corr, sigma, model)
