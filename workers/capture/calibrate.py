"""Colour and exposure calibration of capture folders (what ``tessera calibrate`` calls).

- :func:`run_dome`: a flat white target captured under every light of a dome -> a dome calibration
  JSON (per-light, per-channel gains and the dome's white balance), made once per dome.
- :func:`apply_dome`: write a dome calibration's gains into a capture set's ``capture.json``
  (``light_gains``), for every set of that dome.
- :func:`run_white`: white balance from the set's white reference patch (eq. 3.3).
- :func:`run_exposure`: flag the images whose exposure differs from the rest.

Every ``--write`` multiplies the set's existing ``light_gains`` (measured after them, so running a
step twice changes nothing the second time) and rewrites ``capture.json`` atomically.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline import colour as C
from pipeline.errors import CalibrationError, FormatError, ParameterError
from pipeline.io.capture import CAPTURE_JSON, CaptureMeta, CaptureSet, open_capture
from pipeline.lights import angular_error
from pipeline.io.atomic import write_text_atomic

log = logging.getLogger(__name__)

BRIGHTNESS_PIXELS = 250_000
"""Per-image brightness is the median over about this many pixels (a regular subsample)."""


def _gains(cs: CaptureSet) -> np.ndarray:
    """(light, channel) gains of the set's capture.json (ones when absent)."""
    n, c = len(cs), cs.channels
    if not cs.meta.light_gains:
        return np.ones((n, c))
    g = np.asarray([v if isinstance(v, (tuple, list)) else (v,) * 3 for v in cs.meta.light_gains], float)
    return g[:, :c] if c <= 3 else np.repeat(g[:, :1], c, axis=1)


def _write_meta(cs: CaptureSet, update: dict) -> Path:
    meta = CaptureMeta.model_validate({**cs.meta.model_dump(), **update})
    path = cs.root / CAPTURE_JSON
    write_text_atomic(path, meta.model_dump_json(indent=2, exclude_defaults=True))
    return path


def _as_rgb_list(g: np.ndarray) -> list:
    g = np.asarray(g, float)
    if g.shape[1] == 1:
        return [float(v) for v in g[:, 0].round(6)]
    return [tuple(float(x) for x in row) for row in g[:, :3].round(6)]


def centre_region(shape: tuple[int, int], fraction: float = 0.5) -> tuple[int, int, int, int]:
    """The central ``fraction`` of the image as ``(x, y, w, h)``."""
    h, w = shape
    rw, rh = max(1, int(w * fraction)), max(1, int(h * fraction))
    return ((w - rw) // 2, (h - rh) // 2, rw, rh)


def patch_means(cs: CaptureSet, region) -> np.ndarray:
    """(light, channel) mean of every image over ``region``, after the set's gains."""
    g = _gains(cs)
    out = np.empty((len(cs), cs.channels))
    for i in range(len(cs)):
        out[i] = C.patch_mean(cs.read(i), region, name=f"{cs.files[i]}: region")
    return out * g


def domes_dir() -> Path:
    """Where dome calibrations are kept: ``$TESSERA_DOMES_DIR``, else ``~/.config/tessera/domes``."""
    env = os.environ.get("TESSERA_DOMES_DIR")
    return Path(env) if env else Path.home() / ".config" / "tessera" / "domes"


def dome_file(name: str) -> Path:
    """The stored calibration of the dome ``name`` (``dome:`` prefix allowed)."""
    name = name.removeprefix("dome:")
    if not name or any(c in name for c in "/\\") or name.startswith("."):
        raise ParameterError(f"dome name {name!r}: use a plain name such as broncolor-48")
    return domes_dir() / f"{name}.json"


def run_dome(capture: str | Path, out: str | Path | None = None, *, dome: str | None = None,
             region=None) -> tuple[C.DomeCalibration, Path]:
    """Measure a dome's per-light gains from a white target capture and write the JSON.

    Without ``out`` the calibration goes to the dome store (:func:`domes_dir`) as ``NAME.json``,
    where :func:`apply_dome` finds it for every set whose ``capture.json`` says ``dome:NAME``.
    """
    cs = open_capture(capture)
    if region is None:
        region = cs.meta.white_region or centre_region(cs.shape)
    name = dome or (cs.meta.source[5:] if cs.meta.source.startswith("dome:") else "")
    if not name:
        raise ParameterError(f"{cs.root}: name the dome with --dome (capture.json's source is {cs.meta.source!r})")
    out = Path(out) if out is not None else dome_file(name)
    means = np.empty((len(cs), cs.channels))
    for i in range(len(cs)):
        means[i] = C.patch_mean(cs.read(i), region, name=f"{cs.files[i]}: region")
    try:
        cal = C.dome_gains(means, cs.lights, dome=name, names=cs.names, source=str(cs.root), region=region)
    except CalibrationError as exc:
        raise CalibrationError(f"{cs.root}: {exc}") from None
    write_text_atomic(out, json.dumps(cal.to_dict(), indent=2))
    return cal, out


def load_dome(path: str | Path) -> C.DomeCalibration:
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise FormatError(f"{path}: cannot read the dome calibration ({exc.strerror}); check the path") from None
    except ValueError as exc:
        raise FormatError(f"{path}: not JSON ({exc}); make it with `tessera calibrate dome`") from None
    return C.DomeCalibration.from_dict(data, source=str(path))


@dataclass
class ApplyResult:
    capture_json: Path
    gains: np.ndarray
    max_light_error_deg: float


def apply_dome(capture: str | Path, calibration: str | Path | None = None, *,
               max_light_error_deg: float = 5.0) -> ApplyResult:
    """Write a dome calibration's gains (with its white balance) into the set's ``capture.json``.

    Without ``calibration`` the stored one of the set's dome (``capture.json`` source
    ``dome:NAME``) is used. The set must have as many lights as the dome; its lights are matched
    in order and must agree with the dome's within ``max_light_error_deg`` (else the set is not
    from that dome, or its lights are in another order).
    """
    cs = open_capture(capture)
    if calibration is None:
        if not cs.meta.source.startswith("dome:"):
            raise ParameterError(f"{cs.root}: capture.json does not name its dome (source {cs.meta.source!r}); "
                                 "give --dome FILE or set source to 'dome:NAME'")
        calibration = dome_file(cs.meta.source)
        if not calibration.exists():
            raise CalibrationError(f"{cs.root}: no stored calibration of {cs.meta.source} ({calibration}); "
                                   "make it with `tessera calibrate dome WHITE_CAPTURE`")
    cal = load_dome(calibration)
    if len(cs) != len(cal.names):
        raise CalibrationError(f"{cs.root}: {len(cs)} images, but the dome calibration {calibration} has "
                               f"{len(cal.names)} lights; use the calibration of this set's dome")
    err = angular_error(cs.lights, cal.lights)
    worst = float(err.max())
    if worst > max_light_error_deg:
        i = int(np.argmax(err))
        raise CalibrationError(f"{cs.files[i]}: its light differs by {worst:.1f} deg from light {i} of the dome "
                               f"calibration {calibration}; not the same dome, or the lights are in another order")
    gains = cal.combined()[:, : cs.channels]
    update = {"light_gains": _as_rgb_list(gains),
              "exposure": {**(cs.meta.exposure or {}), "dome_calibration": str(calibration),
                           "white_balance": cal.white_balance.round(6).tolist()}}
    if cs.meta.source in ("unknown", ""):
        update["source"] = f"dome:{cal.dome}"
    path = _write_meta(cs, update)
    return ApplyResult(path, gains, worst)


def run_white(capture: str | Path, *, region=None, write: bool = False) -> tuple[np.ndarray, Path | None]:
    """White balance (eq. 3.3) from the white patch: the median over images of its colour.

    Returns the (channel,) gains (relative to the set's current gains) and capture.json if written.
    """
    cs = open_capture(capture)
    if region is None:
        region = cs.meta.white_region
    if region is None:
        raise ParameterError(f"{cs.root}: no white region; give --region X Y W H or set white_region in capture.json")
    means = patch_means(cs, region)
    colour = means / means.mean(axis=1, keepdims=True)
    wb = C.white_balance(np.median(colour, axis=0))
    if not write:
        return wb, None
    g = _gains(cs) * wb[None, :]
    path = _write_meta(cs, {"light_gains": _as_rgb_list(g), "white_region": tuple(int(v) for v in region),
                            "exposure": {**(cs.meta.exposure or {}), "white_balance": wb.round(6).tolist()}})
    return wb, path


def image_brightness(cs: CaptureSet) -> np.ndarray:
    """(light,) median of the channel mean of every image (a regular subsample), after gains."""
    h, w = cs.shape
    step = max(1, int(np.sqrt(h * w / BRIGHTNESS_PIXELS)))
    g = _gains(cs)
    out = np.empty(len(cs))
    for i in range(len(cs)):
        img = cs.read(i)[::step, ::step].astype(np.float32) * g[i].astype(np.float32)
        out[i] = float(np.median(img.mean(axis=2)))
    return out


def run_exposure(capture: str | Path, *, threshold_stops: float = 1 / 3, write: bool = False):
    """Check the exposure of every image; with ``write``, fold the corrections into light_gains."""
    cs = open_capture(capture)
    b = image_brightness(cs)
    dark = np.nonzero(b <= 0)[0]
    if len(dark):
        raise CalibrationError(f"{cs.files[dark[0]]}: the image is black (median 0); was the light on?")
    check = C.exposure_outliers(b, cs.lights, threshold_stops=threshold_stops)
    path = None
    if write and check.outliers.any():
        g = _gains(cs) * check.correction[:, None]
        flagged = [cs.names[i] for i in np.nonzero(check.outliers)[0]]
        path = _write_meta(cs, {"light_gains": _as_rgb_list(g),
                                "exposure": {**(cs.meta.exposure or {}), "corrected": flagged}})
    return cs, check, path
