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

A layer stored as a multiscale pyramid (stitched mosaics) is exported from its own levels where they
exist; further levels are made by 2 x 2 area averaging of the previous 8-bit level.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.errors import FormatError, ParameterError
from pipeline.io.export_common import atomic_dir, encode_image, full_range, ptm_term_index
from pipeline.quantize import quantize8

__all__ = [
    "LAYERS",
    "DEFAULTS",
    "CLASS_PALETTE",
    "scale_factors",
    "level_size",
    "tile_regions",
    "layer_images",
    "write_iiif_layer",
    "export_iiif",
    "validate_iiif",
    "viewer_assets",
]

logger = logging.getLogger(__name__)

IMAGE_CONTEXT = "http://iiif.io/api/image/3/context.json"
PRESENTATION_CONTEXT = "http://iiif.io/api/presentation/3/context.json"
ERTI_FORMAT = "tessera-erti/1"
ERTI_PROFILE = "https://github.com/tessera-erti/tessera/blob/main/docs/erti.md"

LAYERS = ("colour", "normals", "g2", "g3", "mean", "classes", "coefficients")
"""Layers exported by default (``coefficients`` becomes ``coeff_0``, ``coeff_1``...)."""

DEFAULTS = {"kd": 1.25, "ks": 0.65, "ka": 0.0, "alpha": 75.0, "gloss": "g2", "model": "phong", "layer": "erti",
            "lu": 0.0, "lv": 0.0}
"""Viewer defaults: the mosaic's MSE minima of the thesis (kd 1.25, ks 0.65, alpha 75, G2; §5.3)."""

CLASS_PALETTE = np.array(
    [[40, 40, 40], [230, 190, 40], [40, 110, 220], [200, 60, 50], [70, 170, 90], [170, 90, 190],
     [240, 240, 240], [250, 140, 30], [60, 200, 200], [140, 100, 60]], dtype=np.uint8)
"""Colours of material classes 0, 1, 2, ... (repeating)."""


@dataclass
class LayerImage:
    """One exported layer at full resolution, as 8-bit, with what decodes it."""

    name: str
    image: np.ndarray  # (row, col) or (row, col, 3) uint8
    fmt: str
    kind: str
    meta: dict[str, Any] = field(default_factory=dict)
    levels: list[np.ndarray] = field(default_factory=list)  # optional precomputed lower levels
    nearest: bool = False  # downsample by picking, not averaging (class labels)


def scale_factors(width: int, height: int, tile: int) -> list[int]:
    """Powers of two from 1 until the whole image fits in one tile.

    Parameters
    ----------
    width, height : int
        Full-resolution size in pixels.
    tile : int
        Tile size.

    Returns
    -------
    list of int
    """
    if tile < 16:
        raise ParameterError(f"tile_size: {tile} is too small; use 256 or 512")
    out = [1]
    while math.ceil(width / out[-1]) > tile or math.ceil(height / out[-1]) > tile:
        out.append(out[-1] * 2)
    return out


def level_size(width: int, height: int, s: int) -> tuple[int, int]:
    """IIIF size of the full image at scale factor ``s``: ``(ceil(w / s), ceil(h / s))``."""
    return math.ceil(width / s), math.ceil(height / s)


def tile_regions(width: int, height: int, tile: int, s: int) -> Iterable[tuple[int, int, int, int, int, int]]:
    """Tiles of one scale factor: ``(x, y, w, h, ws, hs)`` in full-resolution / level pixels."""
    step = tile * s
    for y in range(0, height, step):
        for x in range(0, width, step):
            w, h = min(step, width - x), min(step, height - y)
            yield x, y, w, h, math.ceil(w / s), math.ceil(h / s)


def _plain(values) -> list[float]:
    return [float(v) for v in np.asarray(values).reshape(-1)]


def _unit8(values: np.ndarray, hi: float) -> tuple[np.ndarray, dict[str, Any]]:
    """Quantise non-negative values with range [0, hi] to 8 bit; texel / 255 * hi decodes."""
    q = quantize8(values, lo=0.0, hi=hi if hi > 0 else 1.0)
    return q.values, {"scale": _plain(q.scale), "bias": _plain(q.bias), "max": float(hi)}


def layer_images(layers: dict[str, np.ndarray], attrs: dict[str, Any], *, names: Sequence[str] = LAYERS,
                 colour_format: str = "jpg") -> list[LayerImage]:
    """Turn a result's float layers into the 8-bit images the export writes.

    Parameters
    ----------
    layers : dict of str to ndarray
        Channel-first result layers (``coefficients`` (K, Y, X), ``rgb`` (3, Y, X), ``normals``
        (3, Y, X), ``g2``, ``g3``, ``mean`` (Y, X) float, ``classes`` (Y, X) uint8); any may be absent.
    attrs : dict
        Result attributes (for the basis and terms).
    names : sequence of str, optional
        Layers to make, from :data:`LAYERS`.
    colour_format : {'jpg', 'png'}, optional

    Returns
    -------
    list of LayerImage
    """
    out: list[LayerImage] = []
    unknown = set(names) - set(LAYERS)
    if unknown:
        raise ParameterError(f"layers: unknown {sorted(unknown)}; choose from {', '.join(LAYERS)}")
    for name in names:
        if name == "colour" and "rgb" in layers:
            rgb = np.clip(layers["rgb"], 0, None)
            values, meta = _unit8(rgb, float(rgb.max()))
            out.append(LayerImage("colour", np.moveaxis(values, 0, -1), colour_format, "colour", meta))
        elif name == "normals" and "normals" in layers:
            n = np.clip(layers["normals"], -1, 1)
            image = np.clip(np.rint((n + 1) * 127.5), 0, 255).astype(np.uint8)
            out.append(LayerImage("normals", np.moveaxis(image, 0, -1), "png", "normals",
                                  {"decode": "n = 2 * texel / 255 - 1 (x right, y up, z to the camera)"}))
        elif name in ("g2", "g3", "mean") and name in layers:
            v = np.clip(layers[name], 0, None)
            values, meta = _unit8(v, float(v.max()))
            out.append(LayerImage(name, values[0], "png", "gloss" if name != "mean" else "mean", meta))
        elif name == "classes" and "classes" in layers:
            c = np.asarray(layers["classes"]).astype(np.intp)
            image = CLASS_PALETTE[c % len(CLASS_PALETTE)]
            n_classes = int(c.max()) + 1 if c.size else 0
            out.append(LayerImage("classes", image, "png", "classes",
                                  {"palette": CLASS_PALETTE[: max(n_classes, 1)].tolist(),
                                   "thresholds": attrs.get("thresholds")}, nearest=True))
        elif name == "coefficients" and "coefficients" in layers:
            coef = layers["coefficients"]
            q = quantize8(coef)
            k = coef.shape[0]
            for j in range(0, k, 3):
                planes = np.zeros((3,) + coef.shape[1:], np.uint8)
                planes[: min(3, k - j)] = q.values[j : j + 3]
                out.append(LayerImage(f"coeff_{j // 3}", np.moveaxis(planes, 0, -1), "png", "coefficients",
                                      {"planes": list(range(j, min(j + 3, k))),
                                       "scale": _plain(q.scale[j : j + 3]), "bias": _plain(q.bias[j : j + 3])}))
    return out


def _downsample(image: np.ndarray, size: tuple[int, int], nearest: bool) -> np.ndarray:
    w, h = size
    if image.shape[1] == w and image.shape[0] == h:
        return image
    if nearest:
        rows = np.minimum((np.arange(h) + 0.5) * image.shape[0] / h, image.shape[0] - 1).astype(np.intp)
        cols = np.minimum((np.arange(w) + 0.5) * image.shape[1] / w, image.shape[1] - 1).astype(np.intp)
        return image[rows][:, cols]
    if image.shape[1] % 2 or image.shape[0] % 2:
        # pad odd sizes by edge replication so every output pixel averages a full 2x2 block
        pad = ((0, image.shape[0] % 2), (0, image.shape[1] % 2)) + ((0, 0),) * (image.ndim - 2)
        image = np.pad(image, pad, mode="edge")
    return cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)


def write_iiif_layer(layer: LayerImage, root: Path, *, tile: int, base_url: str, quality: int = 90) -> dict[str, Any]:
    """Write one layer's tiles and ``info.json`` under ``root / layer.name``.

    Parameters
    ----------
    layer : LayerImage
    root : Path
        The ``iiif`` folder.
    tile : int
        Tile size (square).
    base_url : str
        Prefix of the ``id`` (``''`` for ids relative to the export folder).
    quality : int, optional
        JPEG quality.

    Returns
    -------
    dict
        The ``info.json`` content.
    """
    height, width = layer.image.shape[:2]
    factors = scale_factors(width, height, tile)
    folder = root / layer.name
    ext = layer.fmt
    image = layer.image
    sizes = []
    for i, s in enumerate(factors):
        lw, lh = level_size(width, height, s)
        if i > 0:
            src = layer.levels[i] if i < len(layer.levels) and layer.levels[i] is not None else image
            image = _downsample(src, (lw, lh), layer.nearest)
            if image.shape[:2] != (lh, lw):  # a stored level of another rounding
                image = cv2.resize(image, (lw, lh), interpolation=cv2.INTER_AREA)
        for x, y, w, h, ws, hs in tile_regions(width, height, tile, s):
            px, py = x // s, y // s
            crop = image[py : py + hs, px : px + ws]
            path = folder / f"{x},{y},{w},{h}" / f"{ws},{hs}" / "0" / f"default.{ext}"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(encode_image(crop, ext, quality=quality))
        if lw <= tile and lh <= tile:
            data = encode_image(image, ext, quality=quality)
            names = [f"{lw},{lh}"] + (["max"] if s == 1 else [])
            for size_name in names:
                path = folder / "full" / size_name / "0" / f"default.{ext}"
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_bytes(data)
            sizes.append({"width": lw, "height": lh})
    info: dict[str, Any] = {
        "@context": IMAGE_CONTEXT,
        "id": f"{base_url}iiif/{layer.name}",
        "type": "ImageService3",
        "protocol": "http://iiif.io/api/image",
        "profile": "level0",
        "width": int(width),
        "height": int(height),
        "sizes": sorted(sizes, key=lambda d: d["width"]),
        "tiles": [{"width": tile, "height": tile, "scaleFactors": factors}],
    }
    if ext != "jpg":
        info["preferredFormats"] = [ext]
        info["extraFormats"] = [ext]
    (folder / "info.json").write_text(json.dumps(info, indent=1))
    return info


def viewer_assets() -> Path:
    """Folder of the viewer's static files (package data of :mod:`workers.viewer`)."""
    path = Path(__file__).resolve().parents[2] / "workers" / "viewer"
    if not (path / "index.html").is_file():
        raise FormatError(f"{path}: the viewer's files are missing; reinstall tessera")
    return path


def _manifest(images: list[LayerImage], infos: dict[str, dict], attrs: dict[str, Any], base_url: str,
              title: str) -> dict[str, Any]:
    width, height = int(attrs["width"]), int(attrs["height"])
    canvas = f"{base_url}canvas/1"
    choice = []
    display = [li for li in images if li.kind != "coefficients"] + [li for li in images if li.kind == "coefficients"]
    for li in display:
        info = infos[li.name]
        small = info["sizes"][-1] if info["sizes"] else {"width": width, "height": height}
        fmt = "image/jpeg" if li.fmt == "jpg" else "image/png"
        choice.append({
            "id": f"{base_url}iiif/{li.name}/full/{small['width']},{small['height']}/0/default.{li.fmt}",
            "type": "Image",
            "format": fmt,
            "width": small["width"],
            "height": small["height"],
            "label": {"en": [li.name]},
            "service": [{"id": info["id"], "type": "ImageService3", "profile": "level0"}],
        })
    erti = {"id": f"{base_url}erti.json", "type": "Dataset", "format": "application/json",
            "profile": ERTI_PROFILE, "label": {"en": ["eRTI metadata: lights, basis, scale and bias, rendering defaults"]}}
    return {
        "@context": PRESENTATION_CONTEXT,
        "id": f"{base_url}manifest.json",
        "type": "Manifest",
        "label": {"en": [title]},
        "summary": {"en": ["Enhanced RTI (PTM + gloss) layers; open index.html for the relightable viewer."]},
        "metadata": [
            {"label": {"en": ["basis"]}, "value": {"en": [str(attrs.get("basis"))]}},
            {"label": {"en": ["lights"]}, "value": {"en": [str(len(attrs.get("lights") or []))]}},
            {"label": {"en": ["encoding"]}, "value": {"en": [str(attrs.get("encoding"))]}},
        ],
        "seeAlso": [erti],
        "service": [{"id": f"{base_url}erti.json", "type": "Service", "profile": ERTI_PROFILE,
                     "label": {"en": ["eRTI relighting metadata"]}}],
        "rendering": [{"id": f"{base_url}index.html", "type": "Text", "format": "text/html",
                       "label": {"en": ["eRTI viewer (WebGL)"]}}],
        "items": [{
            "id": canvas,
            "type": "Canvas",
            "width": width,
            "height": height,
            "items": [{
                "id": f"{canvas}/page/1",
                "type": "AnnotationPage",
                "items": [{
                    "id": f"{canvas}/page/1/annotation/1",
                    "type": "Annotation",
                    "motivation": "painting",
                    "body": {"type": "Choice", "items": choice},
                    "target": canvas,
                }],
            }],
        }],
    }


def _erti(images: list[LayerImage], infos: dict[str, dict], attrs: dict[str, Any], coef_attrs: dict[str, Any],
          tile: int) -> dict[str, Any]:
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
    except (ParameterError, FormatError) as exc:
        logger.warning("the viewer relights PTM results only: %s", exc)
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
        "lights": attrs.get("lights"),
        "luminance_scale": attrs.get("luminance_scale"),
        "bit_depth": attrs.get("bit_depth"),
        "full_range": full_range(attrs),
        "encoding": attrs.get("encoding", "srgb"),
        "dequantise": "value = (texel / 255 - bias) * scale",
        "planes": planes,
        "layers": {li.name: {"path": f"iiif/{li.name}", "format": li.fmt, "kind": li.kind,
                             "channels": 1 if li.image.ndim == 2 else 3, **li.meta} for li in images},
        "rendering": {
            "equation": "thesis eq. 4.8: {ka La + f_matte [kd (N.S) + G ks Fs(S, V)]} RGB (as pipeline.render)",
            "ambient": 1.0,
            "gloss_normalisation": "G / max G over the image (the layer's texel / 255)",
            "viewer": [0, 0, 1],
        },
        "defaults": {**DEFAULTS, "gloss": gloss_default},
        "ranges": {"kd": [0, 3], "ks": [0, 3], "ka": [0, 1], "alpha": [1, 200]},
        "thresholds": attrs.get("thresholds"),
        "flag_bits": attrs.get("flag_bits"),
        "source": attrs.get("source"),
    }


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
    overwrite: bool = False,
) -> Path:
    """Export a result as IIIF level-0 tiles, a Presentation 3 manifest, ``erti.json`` and the viewer.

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
        URL the folder will be served at (ids become absolute). Default: ids relative to the folder.
    viewer : bool, optional
        Copy the WebGL viewer (``index.html``...) into the folder.
    quality : int, optional
        JPEG quality of the colour tiles.
    title : str, optional
        Manifest label (default: the result's folder name).
    colour_format : {'jpg', 'png'}, optional
        Format of the colour tiles (the other layers are always PNG: they are data).
    overwrite : bool, optional

    Returns
    -------
    Path
    """
    base = "" if not base_url else (base_url if base_url.endswith("/") else base_url + "/")
    attrs = dict(result.attrs)
    wanted = {"colour": "rgb"}
    sources = [wanted.get(n, n) for n in layers]
    levels0 = {}
    n_levels = {}
    for src in sources:
        if src in result.layers:
            levels0[src] = np.asarray(result.read(src, 0))
            n_levels[src] = result.levels(src)
    if "coefficients" not in levels0 and "coefficients" in layers:
        raise FormatError(f"{result.path}: the result has no coefficients layer; refit it with `tessera fit`")
    for name, arr in levels0.items():
        if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            logger.warning("%s: layer %s has non-finite values; exported as 0", result.path, name)
            levels0[name] = np.nan_to_num(arr, nan=0.0, posinf=0.0, neginf=0.0)
    images = layer_images(levels0, attrs, names=layers, colour_format=colour_format)
    if not images:
        raise FormatError(f"{result.path}: none of the layers {list(layers)} is in the result ({result.layers})")
    _attach_stored_levels(images, result, levels0, n_levels)
    coef_attrs = dict(result.array("coefficients").attrs) if "coefficients" in result.layers else {}
    if "width" not in attrs or "height" not in attrs:
        attrs["height"], attrs["width"] = images[0].image.shape[:2]
    with atomic_dir(out, overwrite=overwrite) as tmp:
        infos = {li.name: write_iiif_layer(li, tmp / "iiif", tile=tile_size, base_url=base, quality=quality)
                 for li in images}
        manifest = _manifest(images, infos, attrs, base, title or Path(str(result.path)).name)
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1))
        (tmp / "erti.json").write_text(json.dumps(_erti(images, infos, attrs, coef_attrs, tile_size), indent=1))
        if viewer:
            for asset in viewer_assets().iterdir():
                if asset.suffix in (".html", ".js", ".css"):
                    shutil.copy2(asset, tmp / asset.name)
    return Path(out)


def _attach_stored_levels(images: list[LayerImage], result, levels0: dict, n_levels: dict) -> None:
    """Use a multiscale layer's own lower levels (encoded like level 0) instead of downsampling."""
    source_of = {"colour": "rgb"}
    for li in images:
        src = "coefficients" if li.kind == "coefficients" else source_of.get(li.name, li.name)
        n = n_levels.get(src, 1)
        if n <= 1:
            continue
        li.levels = [None]
        for level in range(1, n):
            arr = np.asarray(result.read(src, level))
            arr = np.nan_to_num(arr, nan=0.0, posinf=0.0, neginf=0.0) if arr.dtype.kind == "f" else arr
            li.levels.append(_encode_like(li, arr))


def _encode_like(li: LayerImage, arr: np.ndarray) -> np.ndarray:
    if li.kind == "coefficients":
        planes = np.zeros((3,) + arr.shape[1:], np.uint8)
        for c, (p, s, b) in enumerate(zip(li.meta["planes"], li.meta["scale"], li.meta["bias"])):
            planes[c] = np.clip(np.rint(255 * (arr[p] / s + b)), 0, 255)
        return np.moveaxis(planes, 0, -1)
    if li.kind == "normals":
        return np.moveaxis(np.clip(np.rint((np.clip(arr, -1, 1) + 1) * 127.5), 0, 255).astype(np.uint8), 0, -1)
    if li.kind == "classes":
        return CLASS_PALETTE[arr.astype(np.intp) % len(CLASS_PALETTE)]
    s, b = li.meta["scale"][0], li.meta["bias"][0]
    v = np.clip(np.rint(255 * (np.clip(arr, 0, None) / s + b)), 0, 255).astype(np.uint8)
    return np.moveaxis(v, 0, -1) if v.ndim == 3 else v


def validate_iiif(folder: str | Path) -> list[str]:
    """Check an exported folder against what IIIF clients need; returns the problems found (none: []).

    Every layer of the manifest's Choice must have an ``info.json`` with the Image API 3 keys, and a
    tile for every scale factor and region; every listed size a ``full/w,h`` image.
    """
    folder = Path(folder)
    problems: list[str] = []
    try:
        manifest = json.loads((folder / "manifest.json").read_text())
    except (OSError, json.JSONDecodeError) as exc:
        return [f"{folder / 'manifest.json'}: {exc}"]
    if manifest.get("type") != "Manifest" or manifest.get("@context") != PRESENTATION_CONTEXT:
        problems.append("manifest.json: not a Presentation 3 Manifest")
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
        ext = (info.get("preferredFormats") or ["jpg"])[0]
        w, h = info["width"], info["height"]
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
