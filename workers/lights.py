"""Light calibration of a capture folder: spheres -> directions (and near-light positions) -> files.

:func:`run_lights` is what ``tessera lights`` (and the service) call. It reads each image twice at
most, so memory stays bounded for 36 MP sets: once (decimated) for the median image in which the
spheres are found, once for crops around the spheres in which the highlights are found.

Outputs, each written to a temporary sibling and renamed at the end:

- the ``.lp`` (``--out``): one direction per image (the mean over spheres weighted by confidence;
  for near lights, the direction from the image centre);
- ``<out stem>.json`` beside it: spheres, per-image highlights and confidences, positions;
- ``capture.json`` beside the ``.lp`` (merged with the capture's own) with the spheres and, when
  near lights were found, ``light_positions``.
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline import lights as L
from pipeline.errors import CalibrationError, CaptureError, ParameterError, Problem
from pipeline.io.capture import CAPTURE_JSON, CaptureMeta, CaptureSet, open_capture
from pipeline.io.lp import write_lp
from pipeline.lens import CameraModel, undistort, undistort_maps

log = logging.getLogger(__name__)

DETECT_PIXELS = 1_000_000
"""The median image for sphere detection is decimated to about this many pixels."""

NEAR_RATIO = 40.0
"""Two spheres give near lights when the median light distance is below this many times the
spheres' baseline; farther lights are treated as distant (one direction per image)."""


@dataclass
class ImageSource:
    """The images of a capture folder, with or without a ``.lp``: the capture reader
    (:class:`pipeline.io.capture.CaptureSet`), undistorted when a camera model is given."""

    capture: CaptureSet
    camera: CameraModel | None = None
    _maps: tuple | None = None

    @property
    def root(self) -> Path:
        return self.capture.root

    @property
    def names(self) -> list[str]:
        return self.capture.names

    @property
    def files(self) -> list[Path]:
        return self.capture.files

    @property
    def meta(self) -> CaptureMeta:
        return self.capture.meta

    @property
    def shape(self) -> tuple[int, int]:
        return self.capture.shape

    @property
    def dtype(self) -> np.dtype:
        return self.capture.dtype

    def read(self, i: int) -> np.ndarray:
        img = self.capture.read(i)
        if self.camera is not None:
            if self._maps is None:
                self._maps = undistort_maps(self.camera, self.shape)
            img = undistort(img, maps=self._maps)
        return img

    def __len__(self) -> int:
        return len(self.capture)


def open_images(path: str | Path, *, camera: CameraModel | None = None) -> ImageSource:
    """The images of a folder: those of its ``.lp`` when it has one, else every image file (sorted)."""
    return ImageSource(open_capture(path, decode=False, require_lights=False), camera)


@dataclass
class LightsResult:
    """What :func:`run_lights` found and wrote."""

    lp: Path
    report: Path
    capture_json: Path | None
    names: list[str]
    directions: np.ndarray  # (N, 3)
    confidence: np.ndarray  # (N,)
    kept: np.ndarray  # (N,) bool
    spheres: list[L.Sphere]
    positions: np.ndarray | None  # (N, 3) or None
    residual: np.ndarray | None
    per_sphere: list[L.SphereLights]
    warnings: list[str] = field(default_factory=list)


def _atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def exif_focal_length(path: Path, shape: tuple[int, int]) -> float | None:
    """Focal length in pixels from a photo's EXIF, or None.

    ``FocalLengthIn35mmFilm`` (mm on a 36 mm wide frame) scaled to the image's long side, else
    ``FocalLength`` with ``FocalPlaneXResolution`` (pixels per unit of ``FocalPlaneResolutionUnit``).
    """
    try:
        from PIL import Image

        with Image.open(path) as im:
            exif = im.getexif()
            sub = exif.get_ifd(0x8769) if hasattr(exif, "get_ifd") else {}
    except Exception:
        return None
    tags = {**dict(exif), **dict(sub)}
    h, w = shape
    f35 = tags.get(41989)
    if f35:
        return float(f35) * max(h, w) / 36.0
    f_mm, xres, unit = tags.get(37386), tags.get(41486), tags.get(41488, 2)
    if f_mm and xres:
        per_mm = float(xres) / {2: 25.4, 3: 10.0, 4: 1.0}.get(int(unit), 25.4)
        if per_mm > 0:
            return float(f_mm) * per_mm
    return None


def median_image(src: ImageSource, *, step: int = 1, progress: Callable | None = None) -> np.ndarray:
    """Per-pixel median over the images of the channel mean, (row/step, col/step) float32."""
    h, w = src.shape
    stack = np.empty((len(src), len(range(0, h, step)), len(range(0, w, step))), np.float32)
    for i in range(len(src)):
        img = src.read(i)[::step, ::step]
        stack[i] = img.astype(np.float32).mean(axis=2)
        if progress:
            progress(0.5 * (i + 1) / len(src), "median image")
    return np.median(stack, axis=0)


def run_lights(
    capture: str | Path,
    out: str | Path,
    *,
    spheres: list[tuple[float, float, float]] | None = None,
    count: int | None = None,
    skip_unlit: bool = False,
    focal_length: float | None = None,
    sphere_distance: float | None = None,
    sphere_height: float = 0.0,
    camera: CameraModel | None = None,
    progress: Callable[[float, str], None] | None = None,
) -> LightsResult:
    """Calibrate the lights of a capture folder from its black spheres and write the results.

    Parameters
    ----------
    capture : path
        The capture folder (a ``.lp`` is not needed).
    out : path
        The ``.lp`` to write.
    spheres : list of (cx, cy, r), optional
        Spheres given by the user (pixels); else those of ``capture.json``; else found.
    count : int, optional
        How many spheres to look for when finding them (all round dark discs when None).
    skip_unlit : bool
        Leave out images with no highlight instead of refusing.
    focal_length : float, optional
        Camera focal length in pixels (perspective sphere model); else ``capture.json``'s.
    sphere_distance : float, optional
        Known light distance from the sphere (pixels) for near lights with one sphere.
    sphere_height : float
        Height of the spheres' centres above the surface plane (pixels); 0 = centre in the plane.
    camera : CameraModel, optional
        Undistort every image first.
    """
    out = Path(out)
    if out.suffix.lower() != ".lp":
        raise ParameterError(f"--out {out}: the light file must end in .lp")
    src = open_images(capture, camera=camera)
    h, w = src.shape
    warnings: list[str] = []
    meta = src.meta
    focal_source = "option" if focal_length is not None else None
    if focal_length is None and meta.focal_length_px is not None:
        focal_length, focal_source = meta.focal_length_px, "capture.json"
    if focal_length is None and src.files[0].suffix.lower() in (".jpg", ".jpeg", ".tif", ".tiff"):
        focal_length = exif_focal_length(src.files[0], src.shape)
        focal_source = "exif" if focal_length else None
    sphere_distance = sphere_distance if sphere_distance is not None else meta.sphere_distance
    if camera is not None and focal_length is None:
        focal_length, focal_source = camera.focal_length, "lens"

    # 1. the spheres: given, from capture.json, or found in the (decimated) median image
    if spheres:
        found = [L.Sphere(float(cx), float(cy), float(r), height=sphere_height) for cx, cy, r in spheres]
        source = "given"
    elif meta.spheres:
        found = [L.Sphere(s.cx, s.cy, s.r, height=sphere_height) for s in meta.spheres]
        source = "capture.json"
    else:
        step = max(1, int(np.ceil(np.sqrt(h * w / DETECT_PIXELS))))
        med = median_image(src, step=step, progress=progress)
        try:
            rough = L.find_spheres(med, count=count, min_radius=max(4.0, 8.0 / step))
        except CalibrationError as exc:
            raise CalibrationError(f"{src.root}: {exc}") from None
        found = [L.Sphere(s.cx * step, s.cy * step, s.r * step, height=sphere_height) for s in rough]
        source = "found"
    for s in found:
        if not (0 <= s.cx < w and 0 <= s.cy < h) or s.r <= 2:
            raise ParameterError(f"sphere ({s.cx:g}, {s.cy:g}, r={s.r:g}) is outside the {w}x{h} images; check --sphere CX CY R")

    # 2. crops around each sphere: one read of every image
    boxes = []
    for s in found:
        m = 1.4 * s.r + 4
        y0, y1 = max(0, int(s.cy - m)), min(h, int(np.ceil(s.cy + m)) + 1)
        x0, x1 = max(0, int(s.cx - m)), min(w, int(np.ceil(s.cx + m)) + 1)
        boxes.append((y0, y1, x0, x1))
    crops: list[np.ndarray] = []
    for i in range(len(src)):
        img = src.read(i)
        if not crops:
            crops = [np.empty((len(src), y1 - y0, x1 - x0, img.shape[2]), img.dtype) for y0, y1, x0, x1 in boxes]
        for k, (y0, y1, x0, x1) in enumerate(boxes):
            crops[k][i] = img[y0:y1, x0:x1]
        if progress:
            progress(0.5 + 0.4 * (i + 1) / len(src), "sphere crops")

    # 3. refine each sphere in its crop's median, then the highlights
    per_sphere: list[L.SphereLights] = []
    final_spheres: list[L.Sphere] = []
    for s, (y0, y1, x0, x1), crop in zip(found, boxes, crops):
        med = np.median(crop, axis=0).astype(np.float32)
        local = L.Sphere(s.cx - x0, s.cy - y0, s.r, height=s.height)
        if source == "found":  # the rim in the 90th percentile over lights (see find_spheres)
            refined = L.refine_sphere(np.percentile(crop, 90, axis=0).astype(np.float32), local.cx, local.cy, local.r)
            local = L.Sphere(refined.cx, refined.cy, refined.r, ellipse=refined.ellipse,
                             rim_rms=refined.rim_rms, rim_points=refined.rim_points, height=s.height)
        # the perspective model needs full-image coordinates: highlight_normal gets them back
        ellipse = None
        if local.ellipse is not None:  # into full-image coordinates, as the circle
            ex, ey, ea, eb, eang = local.ellipse
            ellipse = (ex + x0, ey + y0, ea, eb, eang)
        full = L.Sphere(local.cx + x0, local.cy + y0, local.r, ellipse=ellipse,
                        rim_rms=local.rim_rms, rim_points=local.rim_points, height=s.height)
        try:
            res = _directions_in_crop(crop, local, full, med, src.names, focal_length, (h, w), skip_unlit)
        except CalibrationError as exc:
            raise CalibrationError(f"{src.root}: {exc}") from None
        per_sphere.append(res)
        final_spheres.append(full)
        warnings.extend(res.warnings)

    kept = np.logical_and.reduce([m.found for m in per_sphere])
    conf = np.min(np.stack([m.confidence for m in per_sphere]), axis=0)

    # 4. near lights
    positions = residual = None
    if len(per_sphere) >= 2:
        pos, resid = L.near_lights(per_sphere, (h, w)) if kept.all() else _near_kept(per_sphere, (h, w), kept)
        cents = np.array([L.sphere_centre_3d(s, (h, w)) for s in final_spheres])
        baseline = max(np.linalg.norm(cents[:, None] - cents[None], axis=-1).max(), 1.0)
        dist = np.linalg.norm(pos[kept] - cents.mean(axis=0), axis=1)
        if np.median(dist) < NEAR_RATIO * baseline and np.all(pos[kept, 2] > 0):
            positions, residual = pos, resid
        else:
            warnings.append(f"the lights are far (median {np.median(dist):.0f} px, {np.median(dist) / baseline:.0f} "
                            "sphere baselines): treated as distant, one direction per image")
    elif sphere_distance is not None:
        positions = L.position_from_distance(per_sphere[0], sphere_distance, (h, w))
        residual = np.zeros(len(src))

    if positions is not None:
        directions = L._unit(positions.copy())  # from the image centre (0, 0, 0)
    else:
        wts = np.stack([np.where(m.found, np.maximum(m.confidence, 1e-3), 0) for m in per_sphere])
        directions = L._unit(np.einsum("sn,snk->nk", wts, np.stack([m.directions for m in per_sphere])))
    directions[~kept] = L.VIEWER
    if not np.all(np.isfinite(directions)) or (positions is not None and not np.all(np.isfinite(positions))):
        raise CalibrationError(f"{src.root}: the calibration gave non-finite directions; check the spheres "
                               "and --focal-length (nothing was written)")
    names = [n for n, k in zip(src.names, kept) if k]

    # 5. write: the .lp, the report, capture.json
    out.parent.mkdir(parents=True, exist_ok=True)
    others = [p.name for p in out.parent.glob("*.lp") if p.name != out.name]
    if others:
        warnings.append(f"{out.parent} also holds {', '.join(others)}: a capture set needs exactly one .lp; "
                        "remove the others before fitting")
    write_lp(out, names, directions[kept])
    report = out.with_suffix(".json")
    doc = {
        "capture": str(src.root),
        "sphere_source": source,
        "model": "perspective" if focal_length else "orthographic",
        "focal_length_px": focal_length,
        "focal_length_source": focal_source,
        "spheres": [{**s.to_dict(), "rim_rms": s.rim_rms, "rim_points": s.rim_points,
                     "ellipse": list(s.ellipse) if s.ellipse else None} for s in final_spheres],
        "images": [],
        "light_positions": positions[kept].tolist() if positions is not None else None,
        "triangulation_residual_px": residual[kept].tolist() if residual is not None else None,
        "warnings": warnings,
    }
    for i, n in enumerate(src.names):
        hls = []
        for m in per_sphere:
            hl = m.highlights[i]
            hls.append(None if hl is None else {"x": hl.x, "y": hl.y, "confidence": hl.confidence, "snr": hl.snr,
                                                "saturated": hl.saturated, "method": hl.method,
                                                "direction": m.directions[i].tolist()})
        doc["images"].append({"name": n, "kept": bool(kept[i]), "direction": directions[i].tolist(),
                              "confidence": float(conf[i]), "highlights": hls})
    _atomic_write_text(report, json.dumps(doc, indent=2))
    cj_path = out.parent / CAPTURE_JSON
    base = meta
    if cj_path.exists() and cj_path.resolve() != (src.root / CAPTURE_JSON).resolve():
        try:
            base = CaptureMeta.model_validate_json(cj_path.read_text(encoding="utf-8"))
        except Exception:
            base = meta
    update = {"spheres": [{"cx": s.cx, "cy": s.cy, "r": s.r} for s in final_spheres]}
    if focal_length and focal_source == "option":  # the fit uses it for cos^4 vignetting: only when asked
        update["focal_length_px"] = focal_length
    if positions is not None:
        update["light_positions"] = [tuple(map(float, p)) for p in positions[kept]]
    if base.light_gains is not None and not kept.all():
        update["light_gains"] = [g for g, k in zip(base.light_gains, kept) if k]
    new_meta = CaptureMeta.model_validate({**base.model_dump(), **update})
    _atomic_write_text(cj_path, new_meta.model_dump_json(indent=2, exclude_defaults=True))
    if progress:
        progress(1.0, "lights written")
    return LightsResult(out, report, cj_path, src.names, directions, conf, kept, final_spheres, positions, residual,
                        per_sphere, warnings)


def _directions_in_crop(crop, local, full, med, names, focal_length, shape, skip_unlit) -> L.SphereLights:
    """Highlights in crop coordinates, directions with the full-image sphere (perspective needs it)."""
    res = L.sphere_directions(crop, local, median=med, names=names, skip_unlit=skip_unlit,
                              offset=(full.cx - local.cx, full.cy - local.cy))
    if focal_length:
        for i, hl in enumerate(res.highlights):
            if hl is None:
                continue
            ox, oy = full.cx - local.cx, full.cy - local.cy
            n, v = L.highlight_normal(hl.x + ox, hl.y + oy, full, focal_length=focal_length, image_shape=shape)
            res.normals[i], res.directions[i] = n, L.reflect(n, v)
    res.sphere = full
    return res


def _near_kept(per_sphere, shape, kept):
    """Triangulate only the kept lights; others get the image-centre zenith (never written)."""
    pos = np.zeros((len(kept), 3))
    resid = np.zeros(len(kept))
    sub = []
    for m in per_sphere:
        sub.append(L.SphereLights(m.sphere, m.directions[kept], m.normals[kept], [h for h, k in zip(m.highlights, kept) if k],
                                  m.confidence[kept], m.found[kept]))
    p, r = L.near_lights(sub, shape)
    pos[kept], resid[kept] = p, r
    pos[~kept] = (0.0, 0.0, 1.0)
    return pos, resid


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
    from pipeline.io.lp import read_lp
    from pipeline.luminance import srgb_to_linear

    out = Path(out)
    if out.suffix.lower() != ".lp":
        raise ParameterError(f"--out {out}: the light file must end in .lp")
    src = open_images(capture, camera=camera)
    h, w = src.shape
    first = src.read(0)
    step = max(1, int(np.ceil(np.sqrt(len(src) * first.nbytes * 4 / first.itemsize / SPHERE_FREE_BYTES))))
    stack = np.stack([src.read(i)[::step, ::step].astype(np.float32) for i in range(len(src))])
    encoding = src.meta.encoding or ("srgb" if src.dtype == np.uint8 else "linear")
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
    _atomic_write_text(out.with_suffix(".json"), json.dumps(doc, indent=2))
    return out, est
