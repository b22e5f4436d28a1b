"""IIIF export: Image API 3.0 level-0 static tiles for every layer, a Presentation 3 manifest, the
eRTI metadata the viewer reads, and the viewer itself.

Folder written by :func:`export_iiif`::

    index.html, viewer.js, viewer.css     the WebGL eRTI viewer (copied from workers/viewer/)
    manifest.json                         Presentation 3: one canvas, painting annotation = Choice
    erti.json                             eRTI metadata (lights, basis, scale/bias of every plane,
                                          default kd ks ka alpha, gloss model, layer table)
    iiif/<layer>/info.json                Image API 3.0, profile level0
    iiif/<layer>/{x},{y},{w},{h}/{ws},{hs}/0/default.{jpg|png}      tiles of each scale factor
    iiif/<layer>/full/{w},{h}/0/default.{jpg|png}                   levels that fit in one tile
    iiif/<layer>/full/max/0/default.{jpg|png}                       when level 0 fits in one tile

Layers: ``colour`` (rgb / max, JPEG), ``normals`` ((n + 1) / 2 as RGB), ``g2``, ``g3`` (G / max G),
``mean`` (MV / max MV), ``classes`` (a palette), ``coeff_j`` (planes 3j..3j+2 of the coefficients,
8-bit scale/bias per plane, :func:`pipeline.quantize.quantize8`). Sizes follow IIIF: a region of
``w x h`` full-resolution pixels at scale factor ``s`` is ``ceil(w / s) x ceil(h / s)``.

The layers' 8-bit encodings (one scale and bias per layer, from a first pass over the whole image)
and the pixels without data are :mod:`pipeline.io.export_layers`'s. The images
are written by :mod:`pipeline.io.export_tiles` in units: regions of tiles read from a stitched
mosaic's own pyramid levels, and a tail (the level of ``full/max`` and above, or all of a result
without a pyramid: level 0 one strip of rows at a time, further levels from the result's own levels
or 2 x 2 area averages of the previous 8-bit level; class labels: the top-left label of each block).
The store export (:mod:`workers.store.export`) runs the same units, and this module's
:func:`write_metadata`, as tasks on a stored mosaic.
"""

from __future__ import annotations

import functools
import json
import logging
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from pipeline.errors import FormatError, ParameterError
from pipeline.io.atomic import atomic_dir
from pipeline.io.export_common import full_range, ptm_term_index, term_exponents
from pipeline.io.export_layers import LAYERS, NODATA_FLAGS, LayerEncoder, nodata_of, plan_layers
from pipeline.io.export_manifest import manifest as make_manifest
from pipeline.io.export_manifest import mean_light_renderer, publication_of
from pipeline.io.export_ptm import write_ptm
from pipeline.io.export_relight import write_relight
from pipeline.io.export_relight_tiles import LAYOUT, relight_tiles_wanted, write_rti_tiled
from pipeline.io.export_tiles import (
    IMAGE_CONTEXT,
    MAX_FULL,
    folder_writer,
    scale_factors,
    tile_regions,
    write_layer,
)
from pipeline.io.result import source_capture_meta
from pipeline.rbf import model_of

__all__ = [
    "DEFAULTS",
    "DEFAULT_BASE_URL",
    "relit_encoder",
    "write_metadata",
    "write_rti",
    "base_url_of",
    "export_iiif",
    "validate_iiif",
    "viewer_assets",
]

logger = logging.getLogger(__name__)

PRESENTATION_CONTEXT = "http://iiif.io/api/presentation/3/context.json"
ERTI_FORMAT = "tessera-erti/1"
ERTI_PROFILE = "urn:tessera:erti:1"  # described in docs/EXPORT.md

DEFAULT_BASE_URL = "http://127.0.0.1:8137/"
"""Where an export is served when no ``base_url`` is given (IIIF ids must be absolute URLs):
``make demo`` serves its export there (``tessera view``)."""

DEFAULTS = {"kd": 1.25, "ks": 0.65, "ka": 0.0, "alpha": 75.0, "gloss": "g2", "model": "phong", "layer": "ptm",
            "lu": 0.0, "lv": 0.0}
"""Viewer defaults: the plain relighting (``layer`` ``ptm``, as ``tessera relight`` renders by default);
for the eRTI layer the mosaic's MSE minima of the thesis (kd 1.25, ks 0.65, alpha 75, G2; §5.3)."""

def viewer_assets() -> Path:
    """Folder of the viewer's static files (package data of :mod:`workers.viewer`)."""
    path = Path(__file__).resolve().parents[2] / "workers" / "viewer"
    if not (path / "index.html").is_file():
        raise FormatError(f"{path}: the viewer's files are missing; reinstall tessera")
    return path


def _erti(images: list[LayerEncoder], infos: dict[str, dict], attrs: dict[str, Any], coef_attrs: dict[str, Any],
          tile: int, pixel_size_mm: float | None = None) -> dict[str, Any]:
    width, height = int(attrs["width"]), int(attrs["height"])
    terms = coef_attrs.get("terms", attrs.get("terms"))
    basis = coef_attrs.get("basis", attrs.get("basis"))
    planes = []
    for li in images:
        if li.kind == "coefficients":
            for c, (p, s, b) in enumerate(zip(li.meta["planes"], li.meta["scale"], li.meta["bias"])):
                planes.append({"index": p, "term": terms[p] if terms and p < len(terms) else None,
                               "layer": li.name, "channel": c, "scale": s, "bias": b})
    ptm_order = None
    try:
        ptm_order = [int(i) for i in ptm_term_index(terms, basis)]
    except (ParameterError, FormatError):
        pass
    monomials = [term_exponents(t) for t in terms] if terms else None
    learned = _learned_basis(attrs)
    relightable = bool(learned) or (bool(monomials) and len(monomials) <= 6 and all(m is not None for m in monomials))
    if not relightable:
        logger.warning("the viewer relights bases of at most 6 monomial terms; %r (%s) shows its layers only",
                       basis, terms)
    gloss_default = "g2" if any(li.name == "g2" for li in images) else ("g3" if any(li.name == "g3" for li in images) else "none")
    return {
        "format": ERTI_FORMAT,
        "width": width,
        "height": height,
        "tile_size": tile,
        "scale_factors": scale_factors(width, height, tile),
        "basis": basis,
        "terms": terms,
        "ptm_order": ptm_order,
        "ptm_order_doc": "coefficient plane indices of lu^2, lv^2, lu lv, lu, lv, 1 (thesis eq. 2.34)",
        "monomials": [list(m) if m is not None else None for m in monomials] if monomials else None,
        "monomials_doc": "per coefficient plane the powers (a, b, c) of lu^a lv^b lw^c (null: not a monomial)",
        "relightable": relightable,
        "lights": attrs.get("lights"),
        "luminance_scale": attrs.get("luminance_scale"),
        "bit_depth": attrs.get("bit_depth"),
        "full_range": full_range(attrs),
        "encoding": attrs.get("encoding", "srgb"),
        "dequantise": "value = (texel / 255 - bias) * scale",
        "planes": planes,
        "layers": {li.name: {"path": f"iiif/{li.name}", "format": li.fmt, "kind": li.kind,
                             "channels": 1 if li.kind in ("gloss", "mean") else 3, **li.meta} for li in images},
        "rendering": {
            "equation": "thesis eq. 4.8: {ka La + f_matte [kd (N.S) + G ks Fs(S, V)]} RGB (as pipeline.render)",
            "ambient": 1.0,
            "gloss_normalisation": "G / max G over the image (the layer's texel / 255)",
            "viewer": [0, 0, 1],
        },
        "defaults": {**DEFAULTS, "gloss": gloss_default},
        "ranges": {"kd": [0, 3], "ks": [0, 3], "ka": [0, 1], "alpha": [1, 200]},
        "thresholds": attrs.get("thresholds"),
        "gloss_classes": attrs.get("gloss_classes"),
        "flag_bits": attrs.get("flag_bits"),
        "nodata": {"flags": list(NODATA_FLAGS), "alpha": 0,
                   "doc": "pixels without data have alpha 0 in the PNG images (JPEG: filled in)"},
        "pixel_size_mm": pixel_size_mm,
        "source": attrs.get("source"),
        **learned,
    }


def _learned_basis(attrs: dict[str, Any]) -> dict[str, Any]:
    """``{"rbf": ...}`` for a result with a learnt basis (what the viewer evaluates per light), else {}."""
    model = model_of(attrs)
    if model is None:
        return {}
    return {"rbf": {
        "lights": [float(x) for x in model.lights.reshape(-1)], "sigma": float(model.sigma),
        "planes": model.planes, "channels": model.channels,
        "table": [float(x) for x in model.table.reshape(-1)],
        "doc": "basis(S) = [exp(-|S - l_i|^2 / (2 sigma^2)) for each light i, 1, lu, lv] @ table "
               "(N + 3, K + 1, C) -> (K + 1, C); f_matte(S) [R, G, B]_c = colour_c (basis_0c + sum_k coef_k basis_(k+1)c)",
    }}


def export_iiif(
    result,
    out: str | Path,
    *,
    tile_size: int = 256,
    layers: Sequence[str] = LAYERS,
    base_url: str | None = None,
    viewer: bool = True,
    quality: int = 90,
    title: str | None = None,
    colour_format: str = "jpg",
    strip: int = 512,
    mask_spheres: bool = False,
    max_full: int = MAX_FULL,
    rti: bool = True,
    overwrite: bool = False,
    erti_hook: Callable[[dict], dict] | None = None,
    relight_hook: Callable[[dict], dict] | None = None,
) -> Path:
    """Export a result as IIIF level-0 tiles, a Presentation 3 manifest, ``erti.json``, the viewer and
    the relightable files the manifest links (``relight/`` for OpenLIME, ``rti.ptm`` for RTIViewer).

    Parameters
    ----------
    result : pipeline.io.result.Result
    out : path
        Folder to create (written to a temporary sibling and renamed at the end).
    tile_size : int, optional
        Square tile size in pixels.
    layers : sequence of str, optional
        Layers to export, from :data:`LAYERS`; those the result lacks are skipped.
    base_url : str, optional
        URL the folder will be served at: every IIIF id is absolute, under it (Image 3 and
        Presentation 3 require absolute ids). Default :data:`DEFAULT_BASE_URL`, where
        ``tessera view`` (and ``make demo``) serve it.
    viewer : bool, optional
        Copy the WebGL viewer (``index.html``...) into the folder.
    quality : int, optional
        JPEG quality of the colour tiles.
    title : str, optional
        Manifest label (default: the result's folder name).
    colour_format : {'jpg', 'png'}, optional
        The viewer's format of the colour tiles (the other layers are PNG: they are data). Every
        layer is also JPEG (IIIF level 0); the PNG ones are its ``extraFormats``.
    strip : int, optional
        Rows of level 0 read and tiled at a time (rounded to an even number of tile rows); memory
        is bounded by one strip of each layer plus a quarter of level 0 in 8 bit.
    mask_spheres : bool, optional
        Treat a single capture's calibration spheres (its ``capture.json``) as no data. A stitched
        mosaic has its uncovered spheres as no data already (flag ``calibration_sphere``); no-data
        pixels are transparent in the PNG images and filled in on the JPEG ones.
    max_full : int, optional
        Largest side of the ``full/max`` image (:data:`MAX_FULL`).
    rti : bool, optional
        Also write ``relight/`` (:func:`pipeline.io.export_relight.write_relight`) and ``rti.ptm``
        (:func:`pipeline.io.export_ptm.write_ptm`), linked from the manifest's ``rendering``.
    overwrite : bool, optional
    erti_hook, relight_hook : callable, optional
        ``hook(doc)`` is the ``erti.json``, the ``relight/info.json`` written (the service's: :mod:`workers.job`).

    Returns
    -------
    Path
    """
    base = base_url_of(base_url)
    _check_exportable(result, layers)
    nodata = nodata_of(result, mask_spheres=mask_spheres)
    encoders = plan_layers(result, layers, colour_format=colour_format, strip=strip, transparent=nodata is not None)
    if not encoders:
        raise FormatError(f"{result.path}: none of the layers {list(layers)} is in the result ({result.layers})")
    relit = relit_encoder(result)
    with atomic_dir(out, overwrite=overwrite, protect=[p for p in [getattr(result, "path", None)] if p]) as tmp:
        infos = _write_layers(result, ([relit] if relit else []) + encoders, tmp, out, tile=tile_size, base_url=base,
                              quality=quality, strip=strip, nodata=nodata, max_full=max_full)
        relight_path, ptm_path, layout = (_write_relightable(result, tmp, tile_size, max_full, relight_hook)
                                          if rti and relit else (None, None, "image"))
        write_metadata(folder_writer(tmp), result, encoders, infos, base=base, title=title, relit=relit is not None,
                       relight=relight_path, ptm=ptm_path, tile_size=tile_size, viewer=viewer, erti_hook=erti_hook,
                       relight_layout=layout)
    return Path(out)


def _write_layers(result, encoders: Sequence[LayerEncoder], folder: Path, out, **options) -> dict[str, dict]:
    """Every layer of ``encoders`` under ``folder/iiif`` (:func:`write_layer` with ``options``), logged
    as written for ``out``; their ``info.json`` by name."""
    infos = {}
    for enc in encoders:
        infos[enc.name] = write_layer(result, enc, folder / "iiif", **options)
        logger.info("%s: layer %s written", out, enc.name)
    return infos


def _write_relightable(result, folder: Path, tile: int, max_full: int,
                       relight_hook: Callable[[dict], dict] | None) -> tuple[str | None, str | None, str]:
    """``relight/`` (its ``info.json`` through ``relight_hook``) and ``rti.ptm`` in ``folder``
    (:func:`write_rti`); where whole planes would not fit one process, ``relight/`` as tile pyramids
    and no ``rti.ptm``. Returns their links and relight's layout (``image`` or
    :data:`pipeline.io.export_relight_tiles.LAYOUT`)."""
    if relight_tiles_wanted(result):
        return write_rti_tiled(result, folder, tile=tile, max_full=max_full, relight_hook=relight_hook), None, LAYOUT
    return (*write_rti(result, folder, relight_hook), "image")


def _check_exportable(result, layers: Sequence[str]) -> None:
    """Refuse a result without the coefficients the layers ask for; give one without a recorded
    size its ``width`` and ``height`` (from its first layer)."""
    if "coefficients" in layers and "coefficients" not in result.layers:
        raise FormatError(f"{result.path}: the result has no coefficients layer; refit it with `tessera fit`")
    if "width" not in result.attrs or "height" not in result.attrs:
        height, width = result.array(next(iter(result.layers))).shape[-2:]
        result.attrs.update(height=height, width=width)


def write_metadata(put, result, encoders: Sequence[LayerEncoder], infos: dict[str, dict], *, base: str,
                   title: str | None, relit: bool, relight: str | None, ptm: str | None, tile_size: int,
                   viewer: bool = True, erti_hook: Callable[[dict], dict] | None = None,
                   relight_layout: str = "image") -> None:
    """``manifest.json``, ``erti.json`` (through ``erti_hook`` when given) and the viewer's files,
    through ``put(rel, data)``: what an export holds besides its images, written once at its end.
    ``relight_layout`` is OpenLIME's layout of ``relight/`` (``image``, or ``deepzoom`` when tiled)."""
    attrs = dict(result.attrs)
    coef_attrs = dict(result.array("coefficients").attrs) if "coefficients" in result.layers else {}
    shown = ([("relit", RELIT_LABEL)] if relit else []) + [
        (e.name, LABELS.get(e.name, e.name)) for e in encoders if e.kind != "coefficients"]
    manifest = make_manifest(shown, infos, attrs, base, title or Path(str(result.path)).name,
                             publication=publication_of(result), relight=relight, ptm=ptm,
                             erti_profile=ERTI_PROFILE, context=PRESENTATION_CONTEXT, relight_layout=relight_layout)
    erti = _erti(list(encoders), infos, attrs, coef_attrs, tile_size, pixel_size_mm=_pixel_size_mm(result))
    erti["relight"] = {"info": relight, "layout": relight_layout} if relight else None
    if viewer:
        for asset in sorted(viewer_assets().iterdir()):
            if asset.suffix in (".html", ".js", ".css"):
                put(asset.name, asset.read_bytes())
    put("erti.json", json.dumps(erti_hook(erti) if erti_hook else erti, indent=1).encode())
    put("manifest.json", json.dumps(manifest, indent=1).encode())


RELIT_LABEL = "relit: the mean of the captures (sRGB; no data filled in)"
LABELS = {"colour": "colour (albedo, scaled to its maximum)", "normals": "normals", "g2": "gloss G2", "g3": "gloss G3",
          "mean": "mean value", "classes": "material classes"}
"""The Choice's labels (what Mirador's layers panel lists)."""


def relit_encoder(result) -> LayerEncoder | None:
    """The first image's layer (:func:`pipeline.io.export_manifest.mean_light_renderer`), JPEG only so
    that no-data areas are filled in; None when the result cannot be relit."""
    if not {"coefficients", "rgb"} <= set(result.layers) or not result.lights.size:
        return None
    return LayerEncoder("relit", "relit", "coefficients", "jpg", {"render": "mean of the capture's lights, sRGB"},
                        formats=("jpg",), render=mean_light_renderer(result, model_of(result.attrs)))


def write_rti(result, folder: Path,
              relight_hook: Callable[[dict], dict] | None = None) -> tuple[str | None, str | None]:
    """``relight/`` (its ``info.json`` through ``relight_hook``) and ``rti.ptm`` in ``folder``; a basis
    neither can hold is logged and skipped."""
    paths: list[str | None] = []
    relight = functools.partial(write_relight, info_hook=relight_hook)
    for name, write, link in (("relight", relight, "relight/info.json"), ("rti.ptm", write_ptm, "rti.ptm")):
        try:
            write(result, folder / name)
            paths.append(link)
        except (ParameterError, FormatError) as exc:
            logger.warning("%s: no %s in the export: %s", folder, name, exc)
            paths.append(None)
    return paths[0], paths[1]


def _pixel_size_mm(result) -> float | None:
    """Size of a pixel on the surface (mm), when known: a stitched result's ``stitch.pixel_size_mm``,
    else its capture's ``capture.json``; None otherwise (the viewer then shows no scale bar)."""
    stitch = result.attrs.get("stitch")
    value = stitch.get("pixel_size_mm") if isinstance(stitch, dict) else None
    if value is None:
        value = source_capture_meta(result).get("pixel_size_mm")
    return float(value) if isinstance(value, (int, float)) and value > 0 else None


def base_url_of(base_url: str | None) -> str:
    """The export's base URL, absolute and ending in ``/``."""
    base = DEFAULT_BASE_URL if base_url is None else str(base_url)
    parts = urlsplit(base)
    if parts.scheme not in ("http", "https") or not parts.netloc:
        raise ParameterError(f"--base-url {base_url!r}: IIIF ids must be absolute http(s) URLs; give the URL the "
                             f"folder will be served at, e.g. {DEFAULT_BASE_URL}")
    return base if base.endswith("/") else base + "/"


def validate_iiif(folder: str | Path) -> list[str]:
    """Check an exported folder against what IIIF clients need; returns the problems found (none: []).

    Every id must be an absolute URL; every layer of the manifest's Choice must have an ``info.json``
    with the Image API 3 keys, ``full/max/0/default.jpg`` (level 0), and in ``jpg`` and each of its
    ``extraFormats`` a tile for every scale factor and region and a ``full/w,h`` image of every size.
    """
    folder = Path(folder)
    problems: list[str] = []
    try:
        manifest = json.loads((folder / "manifest.json").read_text())
    except (OSError, json.JSONDecodeError) as exc:
        return [f"{folder / 'manifest.json'}: {exc}"]
    if manifest.get("type") != "Manifest" or manifest.get("@context") != PRESENTATION_CONTEXT:
        problems.append("manifest.json: not a Presentation 3 Manifest")
    problems += [f"manifest.json: id {i!r} is not an absolute URL" for i in _ids(manifest) if not _absolute(i)]
    try:
        body = manifest["items"][0]["items"][0]["items"][0]["body"]
    except (KeyError, IndexError):
        return problems + ["manifest.json: no canvas / annotation page / painting annotation"]
    if body.get("type") != "Choice" or not body.get("items"):
        problems.append("manifest.json: the painting annotation's body is not a Choice of layers")
    for item in body.get("items", []):
        service = item.get("service", [{}])[0].get("id", "")
        layer = service.rstrip("/").split("/")[-1]
        info_path = folder / "iiif" / layer / "info.json"
        try:
            info = json.loads(info_path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            problems.append(f"{info_path}: {exc}")
            continue
        for key, want in (("@context", IMAGE_CONTEXT), ("type", "ImageService3"), ("profile", "level0")):
            if info.get(key) != want:
                problems.append(f"{info_path}: {key} is {info.get(key)!r}, expected {want!r}")
        for key in ("id", "width", "height", "tiles", "sizes"):
            if key not in info:
                problems.append(f"{info_path}: missing {key!r}")
        if problems and problems[-1].startswith(str(info_path)):
            continue
        if not _absolute(info["id"]):
            problems.append(f"{info_path}: id {info['id']!r} is not an absolute URL")
        w, h = info["width"], info["height"]
        if not (folder / "iiif" / layer / "full" / "max" / "0" / "default.jpg").is_file():
            problems.append(f"{folder / 'iiif' / layer}: no full/max/0/default.jpg (Image API level 0)")
        for ext in ["jpg"] + [e for e in info.get("extraFormats", []) if e != "jpg"]:
            for t in info["tiles"]:
                for s in t["scaleFactors"]:
                    for x, y, rw, rh, ws, hs in tile_regions(w, h, t["width"], s):
                        p = folder / "iiif" / layer / f"{x},{y},{rw},{rh}" / f"{ws},{hs}" / "0" / f"default.{ext}"
                        if not p.is_file():
                            problems.append(f"{p}: missing tile")
            for size in info["sizes"]:
                p = folder / "iiif" / layer / "full" / f"{size['width']},{size['height']}" / "0" / f"default.{ext}"
                if not p.is_file():
                    problems.append(f"{p}: missing size image")
    return problems


def _ids(node) -> Iterable[str]:
    """Every ``id`` in a JSON document."""
    if isinstance(node, dict):
        if isinstance(node.get("id"), str):
            yield node["id"]
        for value in node.values():
            yield from _ids(value)
    elif isinstance(node, list):
        for value in node:
            yield from _ids(value)


def _absolute(url: str) -> bool:
    parts = urlsplit(url)
    return parts.scheme in ("http", "https") and bool(parts.netloc)
