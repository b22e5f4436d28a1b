"""What a light calibration found, and how it is written: the ``.lp``, ``lights.json`` and ``capture.json``.

Each file is written to a temporary sibling and renamed at the end (:func:`pipeline.io.atomic.write_text_atomic`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline import lights as L
from pipeline.io.atomic import write_text_atomic
from pipeline.io.capture import CAPTURE_JSON, CaptureMeta
from pipeline.io.lp import write_lp
from workers.lights.source import ImageSource


@dataclass
class Camera:
    """The camera model of the set: focal length in pixels (None: orthographic) and its source."""

    focal_length: float | None
    source: str | None


@dataclass
class FoundSpheres:
    """The spheres to measure, where they came from, and the search's evidence (when searched)."""

    spheres: list[L.Sphere]
    source: str
    candidates: list[L.SphereEvidence] = field(default_factory=list)
    why: str = ""


@dataclass
class LightsResult:
    """What :func:`run_lights` found and wrote."""

    lp: Path
    report: Path
    capture_json: Path | None
    names: list[str]
    directions: np.ndarray  # (N, 3)
    confidence: np.ndarray  # (N,)
    uncertainty: np.ndarray  # (N,) degrees
    kept: np.ndarray  # (N,) bool
    spheres: list[L.Sphere]
    positions: np.ndarray | None  # (N, 3) or None
    residual: np.ndarray | None
    per_sphere: list[L.SphereLights]
    search: FoundSpheres | None = None
    warnings: list[str] = field(default_factory=list)
    meta: CaptureMeta | None = None  # the capture.json written: the capture's, with spheres and positions


def write_outputs(res: LightsResult, src: ImageSource, cam: Camera) -> CaptureMeta:
    """The ``.lp``, the report beside it and the merged ``capture.json`` (returned)."""
    out = res.lp
    out.parent.mkdir(parents=True, exist_ok=True)
    others = [p.name for p in out.parent.glob("*.lp") if p.name != out.name]
    if others:
        res.warnings.append(f"{out.parent} also holds {', '.join(others)}: a capture set needs exactly one .lp; "
                            "remove the others before fitting")
    kept = res.kept
    write_lp(out, [n for n, k in zip(src.names, kept) if k], res.directions[kept])
    write_text_atomic(res.report, json.dumps(report(res, src, cam), indent=2))
    base = src.meta
    if res.capture_json.exists() and res.capture_json.resolve() != (src.root / CAPTURE_JSON).resolve():
        try:
            base = CaptureMeta.model_validate_json(res.capture_json.read_text(encoding="utf-8"))
        except Exception:
            base = src.meta
    update = {"spheres": [{"cx": s.cx, "cy": s.cy, "r": s.r} for s in res.spheres]}
    if cam.focal_length and cam.source == "option":  # the fit uses it for cos^4 vignetting: only when asked
        update["focal_length_px"] = cam.focal_length
    if res.positions is not None:
        update["light_positions"] = [tuple(map(float, p)) for p in res.positions[kept]]
    if base.light_gains is not None and not kept.all():
        update["light_gains"] = [g for g, k in zip(base.light_gains, kept) if k]
    new_meta = CaptureMeta.model_validate({**base.model_dump(), **update})
    write_text_atomic(res.capture_json, new_meta.model_dump_json(indent=2, exclude_defaults=True))
    return new_meta


def report(res: LightsResult, src: ImageSource, cam: Camera) -> dict:
    """The ``lights.json`` document."""
    kept = res.kept
    search = res.search
    doc = {
        "capture": str(src.root),
        "sphere_source": search.source,
        "sphere_search": {"why": search.why, "candidates": [e.to_dict() for e in search.candidates]},
        "model": "perspective" if cam.focal_length else "orthographic",
        "focal_length_px": cam.focal_length,
        "focal_length_source": cam.source,
        "uncertainty_coverage": L.COVERAGE,
        "spheres": [{**s.to_dict(), "rim_rms": s.rim_rms, "rim_points": s.rim_points,
                     "ellipse": list(s.ellipse) if s.ellipse else None} for s in res.spheres],
        "images": [],
        "light_positions": res.positions[kept].tolist() if res.positions is not None else None,
        "triangulation_residual_px": res.residual[kept].tolist() if res.residual is not None else None,
        "warnings": res.warnings,
    }
    for i, n in enumerate(src.names):
        hls = []
        for m in res.per_sphere:
            hl = m.highlights[i]
            hls.append(None if hl is None else {
                "x": hl.x, "y": hl.y, "method": hl.method, "estimates": hl.estimates, "sigma_px": hl.sigma_px,
                "disagreement_px": hl.disagreement_px, "area_px": hl.area, "confidence": hl.confidence,
                "snr": hl.snr, "saturated": hl.saturated, "direction": m.directions[i].tolist(),
                "uncertainty_deg": float(m.uncertainty[i])})
        doc["images"].append({"name": n, "kept": bool(kept[i]), "direction": res.directions[i].tolist(),
                              "uncertainty_deg": float(res.uncertainty[i]), "confidence": float(res.confidence[i]),
                              "highlights": hls})
    return doc
