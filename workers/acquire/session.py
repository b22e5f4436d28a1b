"""A dome session: every LED in turn, one photograph each, checked, written into the set as it goes.

The run reads like the operator's routine:

1. open the dome controller and the camera; the controller's LED count must match the dome file;
2. a dark frame with every LED off (the level a lit photograph must clear);
3. for each LED not yet in the set: switch it on alone, let it settle, release the shutter, switch
   it off, download; check the photograph (lit, exposure, saturation); a dark one is retaken
   (``retakes`` times), then flagged and left out of the ``.lp``;
4. after each photograph the set is a valid capture set of the images so far (``capture_set``).

Any device error stops the session with its one-line message; the set keeps what was taken and the
same command resumes it.
"""

from __future__ import annotations

import logging
import os
import statistics
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from pipeline.errors import DeviceError, ParameterError
from pipeline.io.images import ImageReadError, read_image
from workers.acquire.capture_set import SessionSet
from workers.acquire.checks import CheckOptions, check_image, mean_level
from workers.acquire.dome import Dome, DomeDriver, wait_settled
from workers.acquire.usbio import RESUME

log = logging.getLogger(__name__)


@dataclass
class DomeReport:
    """What a session did: the set, how many LEDs were kept, flagged, retaken, and whether it resumed."""

    out: Path
    leds: int
    kept: int
    flagged: list[int]
    retakes: int
    resumed_from: int
    warnings: list[str]


def decode(shot):
    """Decode a camera shot (bytes) through the project's image reader (a temporary file)."""
    suffix = Path(shot.filename).suffix.lower() or ".jpg"
    fd, name = tempfile.mkstemp(prefix="tessera-shot-", suffix=suffix)
    tmp = Path(name)
    with os.fdopen(fd, "wb") as fh:
        fh.write(shot.data)
    try:
        return read_image(tmp), suffix
    except ImageReadError as exc:
        raise DeviceError(f"camera: {shot.filename}: the downloaded photograph does not decode ({exc})",
                          "protocol") from None
    finally:
        tmp.unlink(missing_ok=True)


def _meta(dome: Dome, kept: list[dict], encoding: str | None, notes: list[str]) -> dict:
    meta: dict = {"source": f"dome:{dome.name}",
                  "notes": "; ".join([f"acquired by tessera acquire dome with {dome.path.name}"] + notes)}
    gains = dome.gains_for([s["led"] - 1 for s in kept])
    if gains is not None and kept:
        meta["light_gains"] = gains
    if encoding:
        meta["encoding"] = encoding
    return meta


def run_dome_session(dome: Dome, out: str | Path, *, driver: DomeDriver, camera, checks: CheckOptions | None = None,
                     retakes: int = 1, encoding: str | None = None,
                     progress: Callable[[float, str], None] | None = None) -> DomeReport:
    """Fire each LED of ``dome`` in turn, photograph, check, and write the set ``out``.

    Parameters
    ----------
    dome : Dome
        From :func:`workers.acquire.dome.load_dome`.
    out : path
        The set folder; an existing session of the same dome is resumed.
    driver : DomeDriver
    camera : PtpCamera or FolderCamera
        Anything with ``open()``, ``capture() -> Shot``, ``close()``.
    checks : CheckOptions
    retakes : int
        How often a dark photograph is taken again before its LED is flagged.
    encoding : {'srgb', 'linear'}, optional
        Written to ``capture.json`` (how the camera's files encode light).
    progress : callable(fraction, step), optional
    """
    opts = checks or CheckOptions()
    if retakes < 0:
        raise ParameterError(f"--retakes {retakes}: must be 0 or more")
    cfg = dome.config
    cset = SessionSet(out, kind="dome", key=dome.name)
    # a resumed session takes the LEDs not yet taken, and again those left out as dark (the operator
    # may have mended them); flagged photographs that were kept stay
    done = {s["led"] for s in cset.shots if s.get("file")}
    cset.state["shots"] = [s for s in cset.shots if s.get("file")]
    resumed_from = len(done)
    retaken = 0
    warnings: list[str] = []
    with driver, camera:
        count = driver.led_count()
        if count != len(dome.directions):
            raise ParameterError(f"{dome.path}: calibration {cfg.calibration} has {len(dome.directions)} LEDs, "
                                 f"the controller drives {count}: use this dome's own dome file")
        cset.state.update(leds=count, dome_file=str(dome.path))
        try:
            driver.all_off()
            dark_image, _ = decode(camera.capture())
            dark = mean_level(dark_image)
            cset.state["dark"] = dark
            signals = [s["checks"]["signal"] for s in cset.kept()]
            for led in range(count):
                if led + 1 in done:
                    continue
                if progress:
                    progress(len(cset.shots) / count, f"LED {led + 1} of {count}")
                shot, image, suffix, found, attempts = _photograph(
                    led, driver=driver, camera=camera, dome=dome, dark=dark, signals=signals, opts=opts,
                    retakes=retakes)
                retaken += attempts - 1
                record = _record(cset, dome, led, shot, image, suffix, found, attempts)
                if found.lit:
                    signals.append(found.signal)
                for p in found.problems:
                    warnings.append(f"LED {led + 1}: {p}")
                    log.info("LED %d: %s", led + 1, p)
                cset.shots.append(record)
                cset.shots.sort(key=lambda r: r["led"])
                cset.write(_meta(dome, cset.kept(), encoding, _flag_notes(cset.shots)))
            cset.state["complete"] = True
            cset.write(_meta(dome, cset.kept(), encoding, _flag_notes(cset.shots)))
        except DeviceError as exc:
            cset.save()
            kept = len(cset.kept())
            raise DeviceError(f"{exc} ({kept} of {count} photographs are kept in {cset.out})", exc.kind) from None
        finally:
            try:
                driver.all_off()
            except (DeviceError, ParameterError):
                pass  # the controller is gone; its LEDs go off with it
    if progress:
        progress(1.0, "done")
    flagged = [s["led"] for s in cset.shots if s["status"] == "flagged"]
    return DomeReport(out=cset.out, leds=count, kept=len(cset.kept()), flagged=flagged, retakes=retaken,
                      resumed_from=resumed_from, warnings=warnings)


def _photograph(led: int, *, driver: DomeDriver, camera, dome: Dome, dark: float, signals: list[float],
                opts: CheckOptions, retakes: int):
    """LED ``led`` alone, photographed and checked; a dark photograph is taken again ``retakes`` times.

    Returns (shot, image, suffix, checks, attempts).
    """
    cfg = dome.config
    for attempt in range(1 + retakes):
        driver.led_on(led, brightness=cfg.brightness, duration_ms=cfg.duration_ms)
        wait_settled(cfg)
        shot = camera.capture()
        driver.all_off()
        image, suffix = decode(shot)
        reference = statistics.median(signals) if signals else None
        found = check_image(image, dark=dark, reference=reference, options=opts)
        if found.lit:
            break
        if attempt < retakes:
            log.info("LED %d: %s; taking it again", led + 1, found.problems[0])
    return shot, image, suffix, found, attempt + 1


def _record(cset: SessionSet, dome: Dome, led: int, shot, image, suffix: str, found, attempts: int) -> dict:
    """The session's record of LED ``led``; a lit photograph is added to the set (its size must be the set's)."""
    record = {"led": led + 1, "attempts": attempts, "checks": found.to_dict(),
              "direction": [float(v) for v in dome.directions[led]]}
    if not found.lit:
        record.update(file=None, status="flagged")
        return record
    shape = list(image.shape)
    if cset.state.setdefault("shape", shape) != shape:
        raise DeviceError(f"camera: the photograph of LED {led + 1} is {shape[1]}x{shape[0]}, the set's "
                          f"are {cset.state['shape'][1]}x{cset.state['shape'][0]}: put the camera "
                          f"back to the session's settings and {RESUME}", "protocol")
    name = f"led{led + 1:03d}{suffix}"
    cset.add_image(name, shot.data)
    record.update(file=name, status="flagged" if found.problems else "ok", camera_file=shot.filename)
    return record


def _flag_notes(shots: list[dict]) -> list[str]:
    out = []
    for s in shots:
        if s["status"] == "flagged":
            what = "left out" if not s.get("file") else "kept"
            out.append(f"LED {s['led']} flagged ({what}): " + " / ".join(p.split(":")[0] for p in s["checks"]["problems"]))
    return out
