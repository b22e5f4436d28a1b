"""What a IIIF client opens first: the Presentation 3 manifest of an export and its first image.

* The first image (``relit``) looks like the object: the result's plain relighting averaged over the
  capture's lights, i.e. the mean of the captures as the fit reproduces them, in sRGB (display
  values with no rescaling, so it is as bright as the mean photo). Uncovered areas are filled in from
  their surroundings (it is JPEG only), never a white or black disc. It is also the thumbnail.
* The other Choice images are the data layers a person can read (colour, normals, gloss, mean value,
  classes); the coefficient planes are not offered as images (a generic viewer shows them as false
  colour), they are reached through ``erti.json`` and the relight / PTM files.
* ``rights``, ``requiredStatement`` and ``provider`` come from the campaign's (or the capture's)
  ``iiif`` metadata (:func:`publication_of`; docs/EXPORT.md).
* ``rendering`` links the relightable data by format and profile: the relight / OpenLIME folder's
  ``info.json`` (:data:`RELIGHT_PROFILE`), RTIViewer's ``.ptm`` (:data:`PTM_FORMAT`, :data:`PTM_PROFILE`)
  and the WebGL viewer; ``service`` is the eRTI metadata (``urn:tessera:erti:1``, docs/EXPORT.md).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from pipeline.io.export_common import finite, full_range
from pipeline.io.result import source_capture_meta
from pipeline.luminance import linear_to_srgb

__all__ = ["RELIGHT_PROFILE", "PTM_FORMAT", "PTM_PROFILE", "RELIT_LIGHTS", "publication_of", "publication_fields", "mean_light_renderer",
           "manifest"]

RELIGHT_PROFILE = "https://github.com/cnr-isti-vclab/relight"
"""Profile of the relight / OpenLIME ``info.json`` (its home: the format is relight's)."""
RELIGHT_FILES = {"image": "info.json + plane_k.jpg", "deepzoom": "info.json + plane_k.dzi, tiles in plane_k_files/"}
"""What ``relight/`` holds in each of its OpenLIME layouts."""
PTM_FORMAT = "application/x-ptm"
PTM_PROFILE = "http://www.hpl.hp.com/research/ptm/downloads/PtmFormat12.pdf"
"""The HP PTM 1.2 file format (``PTM_FORMAT_LRGB``), what RTIViewer opens."""
RELIT_LIGHTS = 128
"""Capture lights the first image averages at most (evenly spaced in the capture's order)."""


def publication_of(result) -> dict[str, Any]:
    """The ``iiif`` metadata (``rights``, ``required_statement``, ``provider``) of a result: its
    ``publication`` attr (a campaign's, kept by the stitch), else its source capture's
    ``capture.json`` ``iiif`` object; {} when none is set."""
    attrs = result.attrs
    meta = attrs.get("publication")
    if not isinstance(meta, dict):
        meta = source_capture_meta(result).get("iiif")
    return dict(meta) if isinstance(meta, dict) else {}


def mean_light_renderer(result, model) -> Callable[..., np.ndarray]:
    """``render(r0, r1, level=0, c0=0, c1=None)`` -> (3, rows, cols) sRGB display values (0..1): the
    plain relighting of rows ``r0..r1`` (columns ``c0..c1``) of a stored level, averaged over (at most
    :data:`RELIT_LIGHTS` of) the capture's lights."""
    from pipeline.render import RenderParams, relight  # lazy: pipeline.render loads the bases

    attrs = result.attrs
    lights = np.asarray(result.lights, dtype=np.float64).reshape(-1, 3)
    lights = lights[np.unique(np.linspace(0, len(lights) - 1, min(len(lights), RELIT_LIGHTS)).round().astype(int))]
    params = RenderParams(mode="ptm", basis=str(attrs.get("basis") or "ptm"))
    gain = float(attrs.get("luminance_scale") or full_range(attrs)) / full_range(attrs)
    linear = attrs.get("encoding") == "linear"

    def render(r0: int, r1: int, level: int = 0, c0: int = 0, c1: int | None = None) -> np.ndarray:
        # in float64 once (the renderer's own precision), not once per light
        layers = {n: finite(np.asarray(result.array(n, level)[..., r0:r1, c0:c1], dtype=np.float32)).astype(np.float64)
                  for n in ("coefficients", "rgb")}
        total = relight(layers, lights[0], params, model=model).astype(np.float64)
        for s in lights[1:]:
            total += relight(layers, s, params, model=model)
        value = np.clip(gain * total / len(lights), 0.0, 1.0)
        return linear_to_srgb(value) if linear else value

    return render


def _choice_item(name: str, info: dict[str, Any], width: int, height: int, label: str) -> dict[str, Any]:
    small = info["sizes"][-1] if info["sizes"] else {"width": width, "height": height}
    return {
        "id": f"{info['id']}/full/{small['width']},{small['height']}/0/default.jpg",
        "type": "Image", "format": "image/jpeg", "width": small["width"], "height": small["height"],
        "label": {"en": [label]},
        "service": [{"id": info["id"], "type": "ImageService3", "profile": "level0"}],
    }


def publication_fields(meta: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if meta.get("rights"):
        out["rights"] = str(meta["rights"])
    statement = meta.get("required_statement")
    if isinstance(statement, dict) and statement.get("value"):
        out["requiredStatement"] = {"label": {"en": [str(statement.get("label") or "Attribution")]},
                                    "value": {"en": [str(statement["value"])]}}
    provider = meta.get("provider")
    if isinstance(provider, dict) and provider.get("label"):
        homepage = provider.get("homepage")
        agent: dict[str, Any] = {"id": str(provider.get("id") or homepage or "https://example.org/provider"),
                                 "type": "Agent", "label": {"en": [str(provider["label"])]}}
        if homepage:
            agent["homepage"] = [{"id": str(homepage), "type": "Text", "format": "text/html",
                                  "label": {"en": [str(provider["label"])]}}]
        out["provider"] = [agent]
    return out


def manifest(layers: list[tuple[str, str]], infos: dict[str, dict], attrs: dict[str, Any], base_url: str,
             title: str, *, publication: dict[str, Any], relight: str | None, ptm: str | None,
             erti_profile: str, context: str, relight_layout: str = "image") -> dict[str, Any]:
    """The Presentation 3 manifest.

    Parameters
    ----------
    layers : list of (name, label)
        The Choice's images, the first shown first (``relit``) and used as the thumbnail.
    infos : dict
        Each layer's ``info.json``.
    relight, ptm : str or None
        Paths (under ``base_url``) of the relight ``info.json`` and the ``.ptm``, when written.
    relight_layout : {'image', 'deepzoom'}
        The OpenLIME layout of ``relight/``: whole planes (``plane_k.jpg``) or tile pyramids
        (``plane_k.dzi``, :mod:`pipeline.io.export_relight_tiles`).
    """
    width, height = int(attrs["width"]), int(attrs["height"])
    canvas = f"{base_url}canvas/1"
    choice = [_choice_item(name, infos[name], width, height, label) for name, label in layers]
    rendering = [{"id": f"{base_url}index.html", "type": "Text", "format": "text/html",
                  "label": {"en": ["eRTI viewer (WebGL): relight, eq. 4.8, layers"]}}]
    if relight:
        rendering.append({"id": f"{base_url}{relight}", "type": "Dataset", "format": "application/json",
                          "profile": RELIGHT_PROFILE,
                          "label": {"en": [f"Relightable RTI for OpenLIME / relight ({RELIGHT_FILES[relight_layout]}; "
                                           f"OpenLIME layout '{relight_layout}')"]}})
    if ptm:
        rendering.append({"id": f"{base_url}{ptm}", "type": "Dataset", "format": PTM_FORMAT, "profile": PTM_PROFILE,
                          "label": {"en": ["Relightable RTI as a PTM 1.2 LRGB file (RTIViewer)"]}})
    erti = {"id": f"{base_url}erti.json", "type": "Dataset", "format": "application/json", "profile": erti_profile,
            "label": {"en": ["eRTI metadata: lights, basis, scale and bias, rendering defaults"]}}
    first = choice[0]
    return {
        "@context": context,
        "id": f"{base_url}manifest.json",
        "type": "Manifest",
        "label": {"en": [title]},
        "summary": {"en": ["Relightable RTI of the object. The first image is the object relit as the mean of its "
                           "captures; the relightable data are linked under rendering (OpenLIME info.json, PTM) "
                           "and the eRTI service; open index.html for the relightable viewer."]},
        "metadata": [
            {"label": {"en": ["basis"]}, "value": {"en": [str(attrs.get("basis"))]}},
            {"label": {"en": ["lights"]}, "value": {"en": [str(len(attrs.get("lights") or []))]}},
            {"label": {"en": ["encoding"]}, "value": {"en": [str(attrs.get("encoding"))]}},
            {"label": {"en": ["no data"]}, "value": {"en": [
                "areas without data (uncovered calibration spheres, outside the mosaic): filled in from their "
                "surroundings in the relit image and in JPEG tiles; transparent in the PNG tiles of the layers"]}},
        ],
        **publication_fields(publication),
        "thumbnail": [{k: first[k] for k in ("id", "type", "format", "width", "height", "service")}],
        "seeAlso": [erti],
        "service": [{"id": f"{base_url}erti.json", "type": "Service", "profile": erti_profile,
                     "label": {"en": ["eRTI relighting metadata (docs/EXPORT.md)"]}}],
        "rendering": rendering,
        "items": [{
            "id": canvas, "type": "Canvas", "width": width, "height": height,
            "thumbnail": [{k: first[k] for k in ("id", "type", "format", "width", "height")}],
            "items": [{
                "id": f"{canvas}/page/1", "type": "AnnotationPage",
                "items": [{"id": f"{canvas}/page/1/annotation/1", "type": "Annotation", "motivation": "painting",
                           "body": {"type": "Choice", "items": choice}, "target": canvas}],
            }],
        }],
    }
