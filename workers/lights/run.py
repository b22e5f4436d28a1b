"""Light calibration of a capture folder: spheres -> directions (and near-light positions) -> files.

:func:`run_lights` is what ``tessera lights`` (and the service) call. It reads each image twice:
once area-averaged to about a megapixel for the sphere search, once for crops around the spheres
in which the highlights are found (``workers.lights.source``), so memory stays bounded for 36 MP
sets. The maths is in :mod:`pipeline.lights`.

Outputs, each written to a temporary sibling and renamed at the end:

- the ``.lp`` (``--out``): one direction per image (the mean over spheres weighted by the inverse
  squared uncertainty; for near lights, the direction from the image centre);
- ``<out stem>.json`` beside it: the sphere search (candidates, evidence, why the spheres won),
  spheres, per-image highlights (every localiser's estimate), directions and uncertainties,
  positions;
- ``capture.json`` beside the ``.lp`` (merged with the capture's own) with the spheres and, when
  near lights were found, ``light_positions``.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np

from pipeline import lights as L
from pipeline.errors import CalibrationError, CaptureError, ParameterError, Problem
from pipeline.io.capture import CAPTURE_JSON, CaptureSet
from pipeline.io.lp import read_lp, write_lp
from pipeline.lens import CameraModel
from pipeline.luminance import srgb_to_linear
from pipeline.io.atomic import write_text_atomic
from workers.lights.report import Camera, FoundSpheres, LightsResult, write_outputs
from workers.lights.source import (
    ImageSource,
    clip_level,
    detection_stack,
    exif_focal_length,
    open_images,
    sphere_boxes,
    sphere_crops,
)

log = logging.getLogger(__name__)

NEAR_RATIO = 40.0
"""Two spheres give near lights when the median light distance is below this many times the
spheres' baseline; farther lights are treated as distant (one direction per image)."""

JPEG_CLIP = 0.95
"""In JPEG captures a pixel at this fraction of the clip level (linear) or above counts as clipped
(250 of 255 in sRGB is 0.956 linear)."""

HINT_TOLERANCE = 0.05
"""A given sphere is refined at its rim when the refined circle stays within this fraction of its
radius (and 2 px) of the hint; else it is used as given, with a warning."""


def run_lights(
    capture: str | Path | CaptureSet,
    out: str | Path,
    *,
    spheres: list[tuple[float, float, float]] | None = None,
    count: int | None = None,
    skip_unlit: bool = False,
    focal_length: float | None = None,
    sphere_distance: float | None = None,
    sphere_height: float = 0.0,
    camera: CameraModel | None = None,
    method: str = "auto",
    max_uncertainty: float | None = None,
    progress: Callable[[float, str], None] | None = None,
) -> LightsResult:
    """Calibrate the lights of a capture folder from its black spheres and write the results.

    Parameters
    ----------
    capture : path or CaptureSet
        The capture folder (a ``.lp`` is not needed; when present its lights help the search), or
        the folder already opened (``open_capture(..., require_lights=False)``).
    out : path
        The ``.lp`` to write.
    spheres : list of (cx, cy, r), optional
        Sphere hints from the user (pixels), refined at the rim; else those of ``capture.json``;
        else searched for.
    count : int, optional
        How many spheres to look for (every sphere found when None).
    skip_unlit : bool
        Leave out images with no highlight instead of refusing.
    focal_length : float, optional
        Camera focal length in pixels (perspective sphere model); else ``capture.json``'s, the
        photo's EXIF or the lens file's.
    sphere_distance : float, optional
        Known light distance from the sphere (pixels) for near lights with one sphere.
    sphere_height : float
        Height of the spheres' centres above the surface plane (pixels); 0 = centre in the plane.
    camera : CameraModel, optional
        Undistort every image first.
    method : str
        The highlight localiser (:data:`pipeline.lights.LOCALISERS`).
    max_uncertainty : float, optional
        Leave out of the ``.lp`` the images whose direction is less sure than this (degrees).
    """
    out = _checked_out(out, method, max_uncertainty)
    src = ImageSource(capture, camera) if isinstance(capture, CaptureSet) else open_images(capture, camera=camera)
    cam = camera_model(src, focal_length, camera)
    found = locate_spheres(src, spheres, count=count, height=sphere_height, progress=progress)
    warnings: list[str] = []
    per_sphere = _measure_spheres(src, found, cam, method=method, skip_unlit=skip_unlit, warnings=warnings,
                                  progress=progress)
    sphere_distance = sphere_distance if sphere_distance is not None else src.meta.sphere_distance
    result = combine_spheres(per_sphere, src.shape, sphere_distance, warnings)
    directions, uncertainty, positions, residual, kept = result
    if max_uncertainty is not None:
        kept = _leave_out_unsure(src.names, kept, uncertainty, max_uncertainty, warnings)
    if not kept.any():
        raise CalibrationError(f"{src.root}: no image is left to calibrate; check the spheres and --max-uncertainty")
    confidence = np.min(np.stack([m.confidence for m in per_sphere]), axis=0)
    res = LightsResult(out, out.with_suffix(".json"), out.parent / CAPTURE_JSON, src.names, directions, confidence,
                       uncertainty, kept, [m.sphere for m in per_sphere], positions, residual, per_sphere, found,
                       warnings)
    res.meta = write_outputs(res, src, cam)
    if progress:
        progress(1.0, "lights written")
    return res


def _checked_out(out: str | Path, method: str, max_uncertainty: float | None) -> Path:
    """The ``.lp`` to write, once the options that name no file are checked."""
    out = Path(out)
    if out.suffix.lower() != ".lp":
        raise ParameterError(f"--out {out}: the light file must end in .lp")
    if method not in L.LOCALISERS:
        raise ParameterError(f"--method {method}: choose one of {', '.join(L.LOCALISERS)}")
    if max_uncertainty is not None and not max_uncertainty > 0:
        raise ParameterError(f"--max-uncertainty {max_uncertainty}: must be a positive number of degrees")
    return out


def _measure_spheres(src: ImageSource, found, cam, *, method: str, skip_unlit: bool, warnings: list[str],
                     progress) -> list:
    """Every sphere's highlights, one measurement per sphere; their warnings added to ``warnings``."""
    boxes = sphere_boxes(found.spheres, src.shape)
    crops = sphere_crops(src, boxes, progress=progress)
    per_sphere = []
    for sphere, box, crop in zip(found.spheres, boxes, crops):
        measured = measure_sphere(src, sphere, box, crop, refine=found.source != "capture.json", cam=cam,
                                  method=method, skip_unlit=skip_unlit, warnings=warnings)
        per_sphere.append(measured)
        warnings.extend(measured.warnings)
    return per_sphere


def _leave_out_unsure(names: list[str], kept: np.ndarray, uncertainty: np.ndarray, limit: float,
                      warnings: list[str]) -> np.ndarray:
    """``kept`` without the images whose direction is less sure than ``limit`` degrees (named in a warning)."""
    unsure = kept & (uncertainty > limit)
    if unsure.any():
        warnings.append(f"left out (uncertainty over {limit:g} deg): "
                        + ", ".join(n for n, u in zip(names, unsure) if u))
    return kept & ~unsure


def camera_model(src: ImageSource, focal_length: float | None, camera: CameraModel | None) -> Camera:
    """The focal length: the option's, else capture.json's, else the EXIF's, else the lens file's."""
    if focal_length is not None:
        return Camera(focal_length, "option")
    if src.meta.focal_length_px is not None:
        return Camera(src.meta.focal_length_px, "capture.json")
    if src.files[0].suffix.lower() in (".jpg", ".jpeg", ".tif", ".tiff"):
        exif = exif_focal_length(src.files[0], src.shape)
        if exif:
            return Camera(exif, "exif")
    if camera is not None:
        return Camera(camera.focal_length, "lens")
    return Camera(None, None)


def locate_spheres(src: ImageSource, hints, *, count, height, progress=None) -> FoundSpheres:
    """The spheres: the user's hints, else capture.json's, else searched by their highlights."""
    h, w = src.shape
    if hints:
        spheres = [L.Sphere(float(cx), float(cy), float(r), height=height) for cx, cy, r in hints]
        found = FoundSpheres(spheres, "given")
    elif src.meta.spheres:
        found = FoundSpheres([L.Sphere(s.cx, s.cy, s.r, height=height) for s in src.meta.spheres], "capture.json")
    else:
        stack, step = detection_stack(src, progress=progress)
        try:
            search = L.search_spheres(stack, count=count, min_radius=max(4.0, 8.0 / step),
                                      known_lights=src.lights,
                                      saturation=clip_level(stack[..., None]))
        except CalibrationError as exc:
            raise CalibrationError(f"{src.root}: {exc}") from None
        spheres = [s.scaled(step, height=height) for s in search.spheres]
        found = FoundSpheres(spheres, "found", search.candidates, search.why)
        for line in [search.why] + [e.reason() for e in search.candidates]:
            log.info("sphere search: %s", line)
    for s in found.spheres:
        if not (0 <= s.cx < w and 0 <= s.cy < h) or s.r <= 2:
            raise ParameterError(f"sphere ({s.cx:g}, {s.cy:g}, r={s.r:g}) is outside the {w}x{h} images; "
                                 "check --sphere CX CY R")
    return found


def measure_sphere(src: ImageSource, sphere: L.Sphere, box, crop: np.ndarray, *, refine: bool, cam: Camera,
                   method: str, skip_unlit: bool, warnings: list[str]) -> L.SphereLights:
    """Refine one sphere's rim in its crop (the maximum over the lights), then every direction."""
    y0, _, x0, _ = box
    local = L.Sphere(sphere.cx - x0, sphere.cy - y0, sphere.r, height=sphere.height)
    if refine:
        local = refine_hint(crop.max(axis=0), local, warnings, offset=(x0, y0))
    saturation = clip_level(crop)
    if saturation is not None and src.files[0].suffix.lower() in (".jpg", ".jpeg"):
        saturation *= JPEG_CLIP  # JPEG ringing leaves a clipped plateau's pixels a few levels under the top
    try:
        return L.sphere_directions(crop, local, median=np.median(crop, axis=0), names=src.names,
                                   saturation=saturation, focal_length=cam.focal_length,
                                   image_shape=src.shape, offset=(x0, y0), method=method, skip_unlit=skip_unlit)
    except CalibrationError as exc:
        raise CalibrationError(f"{src.root}: {exc}") from None


def refine_hint(rim_image: np.ndarray, hint: L.Sphere, warnings: list[str], *, offset=(0, 0)) -> L.Sphere:
    """The sphere refined at its rim when that stays near the hint, else the hint (with a warning).

    ``offset`` is where the crop ``rim_image`` (and the hint's frame) starts in the whole image."""
    tol = max(2.0, HINT_TOLERANCE * hint.r)
    try:
        fit = L.refine_sphere(rim_image, hint.cx, hint.cy, hint.r)
    except CalibrationError:
        fit = None
    if fit is None or np.hypot(fit.cx - hint.cx, fit.cy - hint.cy) > tol or abs(fit.r - hint.r) > tol:
        warnings.append(f"sphere ({hint.cx + offset[0]:g}, {hint.cy + offset[1]:g}) r={hint.r:g}: its rim does not "
                        "refine near the hint; used as given")
        return hint
    return L.Sphere(fit.cx, fit.cy, fit.r, ellipse=fit.ellipse, rim_rms=fit.rim_rms, rim_points=fit.rim_points,
                    height=hint.height)


def combine_spheres(per_sphere: list[L.SphereLights], shape, sphere_distance, warnings):
    """One direction per image: near-light positions when the spheres say so, else a weighted mean.

    Returns ``directions (N, 3), uncertainty (N,) deg, positions (N, 3) or None, residual, kept (N,)``.
    """
    kept = np.logical_and.reduce([m.found for m in per_sphere])
    wts = np.stack([m.weights() for m in per_sphere])
    uncertainty = np.where(kept, 1.0 / np.sqrt(np.maximum(wts.sum(axis=0), 1e-12)), 0.0)
    positions = residual = None
    if len(per_sphere) >= 2:
        pos, resid = np.zeros((len(kept), 3)), np.zeros(len(kept))
        pos[~kept] = (0.0, 0.0, 1.0)  # never written
        pos[kept], resid[kept] = L.near_lights([m.subset(kept) for m in per_sphere], shape)
        cents = np.array([L.sphere_centre_3d(m.sphere, shape) for m in per_sphere])
        baseline = max(np.linalg.norm(cents[:, None] - cents[None], axis=-1).max(), 1.0)
        dist = np.linalg.norm(pos[kept] - cents.mean(axis=0), axis=1)
        if np.median(dist) < NEAR_RATIO * baseline and np.all(pos[kept, 2] > 0):
            positions, residual = pos, resid
        else:
            warnings.append(f"the lights are far (median {np.median(dist):.0f} px, {np.median(dist) / baseline:.0f} "
                            "sphere baselines): treated as distant, one direction per image")
    elif sphere_distance is not None:
        positions = L.position_from_distance(per_sphere[0], sphere_distance, shape)
        residual = np.zeros(len(kept))
    if positions is not None:
        directions = L.unit(positions.copy())  # from the image centre (0, 0, 0)
    else:
        directions = L.unit(np.einsum("sn,snk->nk", wts, np.stack([m.directions for m in per_sphere])))
    directions[~kept] = L.VIEWER
    if not np.all(np.isfinite(directions)) or (positions is not None and not np.all(np.isfinite(positions))):
        raise CalibrationError("the calibration gave non-finite directions; check the spheres and --focal-length "
                               "(nothing was written)")
    return directions, uncertainty, positions, residual, kept


SPHERE_FREE_BYTES = 400_000_000
"""The sphere-free estimate reads a regular subsample of the images of at most about this size."""


def run_sphere_free(
    capture: str | Path,
    out: str | Path,
    *,
    anchors_lp: str | Path | None = None,
    region: tuple[int, int, int, int] | None = None,
    camera: CameraModel | None = None,
) -> tuple[Path, L.SphereFreeEstimate]:
    """Estimate directions without a sphere (:func:`pipeline.lights.estimate_directions`).

    ``anchors_lp`` is a ``.lp`` naming some images whose directions are known (two or more);
    ``region`` (x, y, w, h) a matte region. sRGB images are decoded to linear first.
    """
    out = Path(out)
    if out.suffix.lower() != ".lp":
        raise ParameterError(f"--out {out}: the light file must end in .lp")
    src = open_images(capture, camera=camera)
    h, w = src.shape
    first = src.read(0)
    step = max(1, int(np.ceil(np.sqrt(len(src) * first.nbytes * 4 / first.itemsize / SPHERE_FREE_BYTES))))
    stack = np.stack([src.read(i)[::step, ::step].astype(np.float32) for i in range(len(src))])
    encoding = src.encoding
    full = float(np.iinfo(src.dtype).max) if np.issubdtype(src.dtype, np.integer) else 1.0
    saturation = 0.995 * full
    if encoding == "srgb":
        stack = srgb_to_linear(stack / full).astype(np.float32)
        saturation = float(srgb_to_linear(np.array(0.995)))
    mask = None
    if region is not None:
        x, y, rw, rh = (int(v) for v in region)
        if rw <= 0 or rh <= 0 or x < 0 or y < 0 or x + rw > w or y + rh > h:
            raise ParameterError(f"--region {[x, y, rw, rh]} is not inside the {w}x{h} images")
        mask = np.zeros(stack.shape[1:3], bool)
        mask[-(-y // step):(y + rh) // step, -(-x // step):(x + rw) // step] = True
    anchors = None
    if anchors_lp is not None:
        known = read_lp(anchors_lp)
        known.raise_problems()
        index = {Path(n).name: i for i, n in enumerate(src.names)}
        anchors = {}
        for name, vec in zip(known.names, known.lights):
            if Path(name).name not in index:
                raise CaptureError(Problem(anchors_lp, f"image {name!r} is not in {src.root}; name images of this set"))
            anchors[index[Path(name).name]] = vec
    try:
        est = L.estimate_directions(stack, mask=mask, anchors=anchors, saturation=saturation)
    except CalibrationError as exc:
        raise CalibrationError(f"{src.root}: {exc}") from None
    out.parent.mkdir(parents=True, exist_ok=True)
    write_lp(out, src.names, est.directions)
    doc = {"capture": str(src.root), "method": "sphere-free (uncalibrated photometric stereo)",
           "azimuth": est.azimuth_method, "azimuth_fit": est.azimuth_fit, "pixels": est.pixels,
           "subsample": step, "assumptions": list(est.assumptions),
           "images": [{"name": n, "direction": d.tolist(), "intensity": float(s)}
                      for n, d, s in zip(src.names, est.directions, est.intensity)]}
    write_text_atomic(out.with_suffix(".json"), json.dumps(doc, indent=2))
    return out, est
