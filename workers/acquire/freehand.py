"""A free-hand session: photographs arrive in a folder while a person moves the light by hand.

For each new complete image (:class:`~workers.acquire.folder.FolderWatcher`):

1. the calibration sphere: found once (``pipeline.lights.find_spheres`` on the first image, or on
   the per-pixel minimum of the first few, which removes their highlights), then tracked: each
   image refines the circle from the last one (``refine_sphere``), so a nudged tripod follows;
2. the light direction from the highlight on it (``pipeline.lights.sphere_directions``, the same
   code as ``tessera lights``);
3. the exposure checks (:func:`workers.acquire.checks.check_image`);
4. the image goes into the set, the ``.lp`` and ``capture.json`` are rewritten, and the coverage
   (:mod:`workers.acquire.coverage`) is shown and drawn to a PNG.

The session stops when the coverage is enough, after ``max_images``, when no image has come for
``idle_s`` seconds, or on Ctrl-C; the set is valid at every step and a later run resumes it.
The directions are those of far lights (one sphere, orthographic camera): for a light 2-3 m away
they are the directions at the sphere.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from pipeline.errors import CalibrationError
from pipeline.io.images import ImageReadError, read_image
from pipeline.lights import Sphere, find_spheres, refine_sphere, sphere_directions
from workers.acquire.capture_set import SessionSet
from workers.acquire.checks import CheckOptions, check_image
from workers.acquire.coverage import Coverage, coverage, write_coverage_png
from workers.acquire.folder import FolderWatcher

log = logging.getLogger(__name__)

FIND_FROM = 3
"""The sphere is searched in the minimum of up to this many first images."""


def _crop(image: np.ndarray, sphere, margin: float = 1.5):
    """The part of ``image`` around ``sphere`` (``margin`` radii) and its origin ``(x0, y0)``."""
    h, w = image.shape[:2]
    x0, y0 = max(0, int(sphere.cx - margin * sphere.r)), max(0, int(sphere.cy - margin * sphere.r))
    x1, y1 = min(w, int(np.ceil(sphere.cx + margin * sphere.r)) + 1), min(h, int(np.ceil(sphere.cy + margin * sphere.r)) + 1)
    return image[y0:y1, x0:x1], (x0, y0)


def _moved(sphere, dx: float, dy: float):
    ellipse = sphere.ellipse
    if ellipse is not None:
        ellipse = (ellipse[0] + dx, ellipse[1] + dy, *ellipse[2:])
    return replace(sphere, cx=sphere.cx + dx, cy=sphere.cy + dy, ellipse=ellipse)


class SphereTracker:
    """The calibration sphere: found once, then followed image by image."""

    def __init__(self, sphere=None, *, max_shift: float = 0.2):
        self.sphere = sphere
        self.max_shift = max_shift
        self._low: np.ndarray | None = None
        self._tries = 0

    def update(self, image: np.ndarray):
        """The sphere in ``image`` (None while it is still being looked for)."""
        if self.sphere is None:
            grey = image.mean(axis=-1) if image.ndim == 3 else image
            self._low = grey if self._low is None else np.minimum(self._low, grey)
            self._tries += 1
            try:
                self.sphere = find_spheres(self._low, count=1)[0]
            except CalibrationError:
                if self._tries >= FIND_FROM:
                    raise CalibrationError(f"no sphere found in the first {self._tries} images: put the black sphere "
                                           "in the frame, or give it with --sphere CX,CY,R") from None
                return None
            return self.sphere
        s = self.sphere
        crop, (x0, y0) = _crop(image, s)  # the neighbourhood only: a 36 MP frame is not filtered whole
        try:
            moved = _moved(refine_sphere(crop, s.cx - x0, s.cy - y0, s.r), x0, y0)
        except CalibrationError:
            return s
        if np.hypot(moved.cx - s.cx, moved.cy - s.cy) < self.max_shift * s.r and abs(moved.r - s.r) < 0.1 * s.r:
            self.sphere = moved
        return self.sphere


def light_direction(image: np.ndarray, sphere, name: str = "image"):
    """The direction ``(3,)`` of the light of one image from its highlight on ``sphere`` (None if none)."""
    sat = float(np.iinfo(image.dtype).max) if np.issubdtype(image.dtype, np.integer) else None
    crop, (x0, y0) = _crop(image, sphere)
    found = sphere_directions([crop], _moved(sphere, -x0, -y0), names=[name], saturation=sat, skip_unlit=True,
                              offset=(x0, y0))
    if not found.found[0]:
        return None
    return found.directions[0]


@dataclass
class WatchReport:
    """What a free-hand session did."""

    out: Path
    kept: int
    skipped: list[str]
    coverage: Coverage
    stopped: str
    warnings: list[str] = field(default_factory=list)


def _meta(sphere, encoding: str | None) -> dict:
    meta: dict = {"source": "free-hand", "notes": "acquired by tessera acquire watch"}
    if sphere is not None:
        meta["spheres"] = [{"cx": float(sphere.cx), "cy": float(sphere.cy), "r": float(sphere.r)}]
    if encoding:
        meta["encoding"] = encoding
    return meta


def run_watch(folder: str | Path, out: str | Path, *, basis: str = "ptm", min_lights: int = 30,
              max_gap_deg: float = 120.0, max_condition: float = 10.0, sphere=None, max_images: int | None = None,
              idle_s: float = 300.0, poll_s: float = 0.2, settle_s: float = 0.3, png: Path | None = None,
              checks: CheckOptions | None = None, encoding: str | None = None, existing: bool = False,
              on_update: Callable[[Coverage, str], None] | None = None, stop_when_enough: bool = True,
              png_every_s: float = 1.0) -> WatchReport:
    """Watch ``folder`` and build the free-hand set ``out`` (see the module docstring).

    Parameters
    ----------
    folder : path
        Where the camera's software saves the photographs.
    out : path
        The set folder (an existing free-hand session there is resumed).
    basis, min_lights, max_gap_deg, max_condition
        The coverage rules (:func:`workers.acquire.coverage.coverage`).
    sphere : pipeline.lights.Sphere, optional
        The sphere's circle, instead of finding it.
    max_images, idle_s
        Stop after this many new images, or after this long without one.
    png : path, optional
        The coverage picture, rewritten after an image at most every ``png_every_s`` seconds (drawing
        it takes ~0.2 s) and when the session ends.
    existing : bool
        Take the images already in the folder too (a session started after the first photographs).
    on_update : callable(coverage, message), optional
        Called after each image (the live terminal view).
    """
    opts = checks or CheckOptions()
    cset = SessionSet(out, kind="free-hand", key="free-hand")
    if sphere is None and cset.state.get("sphere"):
        sphere = Sphere(**{k: cset.state["sphere"][k] for k in ("cx", "cy", "r")})
    tracker = SphereTracker(sphere)
    taken = {s["source"] for s in cset.shots}
    watcher = FolderWatcher(folder, settle_s=settle_s, ignore_existing=not existing)
    skipped: list[str] = []
    warnings: list[str] = []
    rules = {"basis": basis, "min_lights": min_lights, "max_gap_deg": max_gap_deg, "max_condition": max_condition}
    cov = _coverage_of(cset, rules)
    picture = _CoveragePicture(png, png_every_s, f"{cset.out.name}: light coverage")
    picture.draw(cov, force=True)
    stopped = "idle"
    last = time.monotonic()
    new = 0
    pending: list[Path] = []  # images seen before the sphere was found
    try:
        while True:
            reason = _stop_reason(cov, new, stop_when_enough, max_images)
            if reason:
                stopped = reason
                break
            paths = [p for p in watcher.poll() if str(p) not in taken]
            if not paths:
                if time.monotonic() - last > idle_s:
                    break
                time.sleep(poll_s)
                continue
            last = time.monotonic()
            for path in paths:
                new += 1
                message = _take_file(cset, tracker, path, opts, pending, skipped, warnings, encoding)
                if message is None:
                    continue
                taken.add(str(path))
                cov = _coverage_of(cset, rules)
                picture.draw(cov)
                if on_update is not None:
                    on_update(cov, message)
                if _stop_reason(cov, new, stop_when_enough, max_images):
                    break  # the rest of this batch is not taken
    except KeyboardInterrupt:
        stopped = "interrupted"
    cset.state["complete"] = cov.enough
    if cset.shots:
        cset.write(_meta(tracker.sphere, encoding))
    picture.draw(cov, force=True)
    return WatchReport(out=cset.out, kept=len(cset.kept()), skipped=skipped, coverage=cov, stopped=stopped,
                       warnings=warnings)


def _coverage_of(cset: SessionSet, rules: dict) -> Coverage:
    """The coverage of the set's kept lights under the session's rules."""
    lights = np.array([s["direction"] for s in cset.kept()]).reshape(-1, 3)
    return coverage(lights, **rules)


def _stop_reason(cov: Coverage, new: int, stop_when_enough: bool, max_images: int | None) -> str | None:
    """Why the session stops now (``'enough'``, ``'max-images'``), or None."""
    if stop_when_enough and cov.enough:
        return "enough"
    if max_images is not None and new >= max_images:
        return "max-images"
    return None


@dataclass
class _CoveragePicture:
    """The coverage picture at ``png`` (None: none), redrawn at most every ``every_s`` seconds unless forced."""

    png: Path | None
    every_s: float
    title: str
    drawn: float = 0.0

    def draw(self, cov: Coverage, force: bool = False) -> None:
        if self.png is not None and (force or time.monotonic() - self.drawn >= self.every_s):
            write_coverage_png(self.png, cov, title=self.title)
            self.drawn = time.monotonic()


def _take_file(cset: SessionSet, tracker: SphereTracker, path: Path, opts: CheckOptions, pending: list,
               skipped: list[str], warnings: list[str], encoding: str | None) -> str | None:
    """Read and take one new file, then write the set; None when it does not decode (skipped)."""
    try:
        image = read_image(path)
    except ImageReadError as exc:
        skipped.append(path.name)
        warnings.append(f"{path.name}: skipped: {exc}")
        return None
    message = _take(cset, tracker, path, image, opts, pending, skipped, warnings)
    if tracker.sphere is not None:
        cset.state["sphere"] = tracker.sphere.to_dict()
    cset.write(_meta(tracker.sphere, encoding))
    return message

def _take(cset: SessionSet, tracker: SphereTracker, path: Path, image: np.ndarray, opts: CheckOptions,
          pending: list, skipped: list[str], warnings: list[str]) -> str:
    """One new image: sphere, direction, checks, into the set. Returns the line for the live view."""
    found = check_image(image, options=opts)
    if tracker.update(image) is None:
        pending.append((path, image, found))
        return f"{path.name}: looking for the sphere"
    lines = []
    for p, img, chk in pending + [(path, image, found)]:
        lines.append(_add(cset, tracker.sphere, p, img, chk, skipped, warnings))
    pending.clear()
    return "; ".join(lines)


def _add(cset, sphere, path: Path, image, found, skipped, warnings) -> str:
    name = path.name
    if not found.lit:
        skipped.append(name)
        warnings.append(f"{name}: skipped: {found.problems[0]}")
        cset.shots.append({"source": str(path), "file": None, "status": "skipped", "checks": found.to_dict()})
        return f"{name}: skipped (dark)"
    direction = light_direction(image, sphere, name)
    if direction is None:
        skipped.append(name)
        warnings.append(f"{name}: skipped: no highlight on the sphere")
        cset.shots.append({"source": str(path), "file": None, "status": "skipped", "checks": found.to_dict()})
        return f"{name}: skipped (no highlight on the sphere)"
    if any(s.get("file") == name for s in cset.shots):
        name = f"{path.stem}-{len(cset.shots) + 1}{path.suffix}"
    cset.add_image(name, source=path)
    for p in found.problems:
        warnings.append(f"{name}: {p}")
    cset.shots.append({"source": str(path), "file": name, "status": "flagged" if found.problems else "ok",
                       "direction": [float(v) for v in direction], "checks": found.to_dict()})
    az = np.degrees(np.arctan2(direction[1], direction[0])) % 360
    el = np.degrees(np.arcsin(np.clip(direction[2], -1, 1)))
    return f"{name}: light at azimuth {az:.0f} deg, elevation {el:.0f} deg" + (
        f" ({'; '.join(p.split(':')[0] for p in found.problems)})" if found.problems else "")
