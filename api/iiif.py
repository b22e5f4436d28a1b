"""IIIF Image API 3.0 (level 1 + rotation by 90s, png/jpg, gray) served straight from a result's layers.

Each result layer becomes one or more IIIF images, named as in the static export
(:mod:`pipeline.io.export_iiif`): ``colour`` (rgb / max), ``normals`` ((n + 1) / 2), ``g2``, ``g3``,
``mean`` (value / max), ``classes`` (palette), ``coeff_j`` (coefficient planes 3j..3j+2, 8-bit with
per-plane range). A request reads only the region it needs, from the coarsest pyramid level that
still has the resolution asked for (OME-Zarr levels of a stitched mosaic), so a tile of a gigapixel
ceiling costs a few chunks. Ranges (max, per-plane min / max) come from the coarsest level, once per
layer, so every tile of a layer uses the same mapping.
"""

from __future__ import annotations

import json
import math
import re
import threading
from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.io.export_iiif import DEFAULT_BASE_URL
from pipeline.io.export_layers import CLASS_PALETTE

IMAGE_CONTEXT = "http://iiif.io/api/image/3/context.json"
TILE = 256
MAX_SIDE = 4096  # largest output side served (maxWidth / maxHeight in info.json)


class IIIFError(ValueError):
    """A IIIF request that cannot be served; ``status`` is the HTTP code (400 or 404)."""

    def __init__(self, message: str, status: int = 400):
        super().__init__(message)
        self.status = status


@dataclass(frozen=True)
class LayerView:
    """One IIIF image made from a result layer."""

    id: str
    array: str
    channels: tuple[int, ...]  # which channels of a channel-first array (empty for 2-D)
    kind: str  # colour | normals | scalar | classes | coefficients
    fmt: str  # preferred format


def layer_views(result) -> list[LayerView]:
    """The IIIF images a result offers."""
    views: list[LayerView] = []
    names = result.layers
    if "rgb" in names:
        views.append(LayerView("colour", "rgb", (0, 1, 2), "colour", "jpg"))
    if "normals" in names:
        views.append(LayerView("normals", "normals", (0, 1, 2), "normals", "png"))
    for name in ("g2", "g3", "mean"):
        if name in names:
            views.append(LayerView(name, name, (), "scalar", "png"))
    if "classes" in names:
        views.append(LayerView("classes", "classes", (), "classes", "png"))
    if "coefficients" in names:
        k = result.array("coefficients").shape[0]
        for j in range(0, k, 3):
            views.append(LayerView(f"coeff_{j // 3}", "coefficients", tuple(range(j, min(j + 3, k))),
                                   "coefficients", "png"))
    return views


def scale_factors(width: int, height: int, tile: int = TILE) -> list[int]:
    out = [1]
    while math.ceil(width / out[-1]) > tile or math.ceil(height / out[-1]) > tile:
        out.append(out[-1] * 2)
    return out


def info_json(base: str, width: int, height: int, fmt: str) -> dict:
    factors = scale_factors(width, height)
    sizes = [{"width": math.ceil(width / s), "height": math.ceil(height / s)} for s in reversed(factors)
             if math.ceil(width / s) <= MAX_SIDE and math.ceil(height / s) <= MAX_SIDE]
    return {
        "@context": IMAGE_CONTEXT,
        "id": base,
        "type": "ImageService3",
        "protocol": "http://iiif.io/api/image",
        "profile": "level1",
        "width": width,
        "height": height,
        "maxWidth": MAX_SIDE,
        "maxHeight": MAX_SIDE,
        "tiles": [{"width": TILE, "height": TILE, "scaleFactors": factors}],
        "sizes": sizes,
        "preferredFormats": [fmt],
        "extraFormats": ["png" if fmt == "jpg" else "jpg"],
        "extraQualities": ["color", "gray"],
        "extraFeatures": ["rotationBy90s", "regionByPct", "sizeByPct", "sizeByConfinedWh", "sizeByWh"],
    }


_NUM = r"\d{1,9}(?:\.\d{1,9})?"  # bounded: a 400-digit number is a malformed request, not a huge one


def parse_region(region: str, width: int, height: int) -> tuple[int, int, int, int]:
    """IIIF region -> ``(x, y, w, h)`` in full-resolution pixels, cropped to the image."""
    if region == "full":
        return 0, 0, width, height
    if region == "square":
        side = min(width, height)
        return (width - side) // 2, (height - side) // 2, side, side
    m = re.fullmatch(rf"(pct:)?({_NUM}),({_NUM}),({_NUM}),({_NUM})", region)
    if not m:
        raise IIIFError(f"region {region!r}: use full, square, x,y,w,h or pct:x,y,w,h")
    vals = [float(v) for v in m.groups()[1:]]
    if m.group(1):
        x, y, w, h = (vals[0] * width / 100, vals[1] * height / 100, vals[2] * width / 100, vals[3] * height / 100)
    else:
        if any(v != int(v) for v in vals):
            raise IIIFError(f"region {region!r}: pixel regions are integers")
        x, y, w, h = vals
    x, y = int(round(x)), int(round(y))
    w, h = int(round(w)), int(round(h))
    if w <= 0 or h <= 0:
        raise IIIFError(f"region {region!r}: width and height must be positive")
    if x >= width or y >= height:
        raise IIIFError(f"region {region!r} lies outside the {width}x{height} image")
    return x, y, min(w, width - x), min(h, height - y)


def parse_size(size: str, w: int, h: int, *, most: tuple[int, int] = (MAX_SIDE, MAX_SIDE)) -> tuple[int, int]:
    """IIIF size -> output ``(width, height)`` for a region of ``w x h``.

    An upscaled output (``^``) is at most ``most`` (the service passes the larger of the layer's own
    size and its ``iiif_upscale_side``, so a 1-pixel region cannot ask for 4096 x 4096 pixels), and no
    side is ever above :data:`MAX_SIDE`.
    """
    up = size.startswith("^")
    s = size[1:] if up else size
    cap_w, cap_h = (min(most[0], MAX_SIDE), min(most[1], MAX_SIDE)) if up else (MAX_SIDE, MAX_SIDE)
    if s == "max":
        scale = min(1.0 if not up else math.inf, cap_w / w, cap_h / h)
        ow, oh = max(1, round(w * scale)), max(1, round(h * scale))
    elif m := re.fullmatch(rf"pct:({_NUM})", s):
        p = float(m.group(1)) / 100
        ow, oh = max(1, round(w * p)), max(1, round(h * p))
    elif m := re.fullmatch(r"(!)?(\d{0,9}),(\d{0,9})", s):
        bang, sw, sh = m.group(1), m.group(2), m.group(3)
        if bang:
            if not sw or not sh:
                raise IIIFError(f"size {size!r}: !w,h needs both")
            scale = min(int(sw) / w, int(sh) / h)
            ow, oh = max(1, round(w * scale)), max(1, round(h * scale))
        elif sw and sh:
            ow, oh = int(sw), int(sh)
        elif sw:
            ow = int(sw)
            oh = max(1, round(h * ow / w))
        elif sh:
            oh = int(sh)
            ow = max(1, round(w * oh / h))
        else:
            raise IIIFError(f"size {size!r}: give w, or ,h or w,h")
    else:
        raise IIIFError(f"size {size!r}: use max, w,, ,h, w,h, !w,h or pct:n (^ to allow upscaling)")
    if ow <= 0 or oh <= 0:
        raise IIIFError(f"size {size!r}: the output must be at least 1 x 1")
    if not up and (ow > w or oh > h):
        raise IIIFError(f"size {size!r} is larger than the region ({w}x{h}); prefix ^ to upscale")
    if ow > MAX_SIDE or oh > MAX_SIDE:
        raise IIIFError(f"size {size!r}: at most {MAX_SIDE} pixels a side")
    if up and (ow > max(cap_w, w) or oh > max(cap_h, h)):
        raise IIIFError(f"size {size!r}: upscaled images are at most {cap_w} x {cap_h} pixels (the image's own size or iiif_upscale_side)")
    return ow, oh


class LayerRenderer:
    """Reads regions of one layer from the right pyramid level and maps them to 8 bit."""

    def __init__(self, result, view: LayerView):
        self.result = result
        self.view = view
        self.levels = [result.array(view.array, level=i) for i in range(result.levels(view.array))]
        self.width, self.height = int(self.levels[0].shape[-1]), int(self.levels[0].shape[-2])
        coarse = np.asarray(self._channels(self.levels[-1][...]), dtype=np.float64)
        coarse = np.nan_to_num(coarse, nan=0.0, posinf=0.0, neginf=0.0)
        if view.kind == "coefficients":
            self.lo = coarse.reshape(coarse.shape[0], -1).min(axis=1)
            self.hi = coarse.reshape(coarse.shape[0], -1).max(axis=1)
        else:
            self.lo = np.zeros(1)
            self.hi = np.array([max(float(np.clip(coarse, 0, None).max()), 1e-12)])

    def _channels(self, block: np.ndarray) -> np.ndarray:
        return block[list(self.view.channels)] if self.view.channels else block

    def render(self, x: int, y: int, w: int, h: int, ow: int, oh: int) -> np.ndarray:
        """The region ``(x, y, w, h)`` (full-resolution pixels) as ``(oh, ow)`` or ``(oh, ow, 3)`` uint8."""
        want = min(w / ow, h / oh)
        level = 0
        for i, arr in enumerate(self.levels):
            if self.width / arr.shape[-1] <= want + 1e-9:
                level = i
        arr = self.levels[level]
        fy, fx = self.height / arr.shape[-2], self.width / arr.shape[-1]
        r0, r1 = int(math.floor(y / fy)), min(int(math.ceil((y + h) / fy)), arr.shape[-2])
        c0, c1 = int(math.floor(x / fx)), min(int(math.ceil((x + w) / fx)), arr.shape[-1])
        block = np.asarray(arr[..., r0:max(r1, r0 + 1), c0:max(c1, c0 + 1)])
        block = self._channels(block)
        nearest = self.view.kind == "classes"
        if block.ndim == 3:
            block = np.moveaxis(block, 0, -1)
        block = np.nan_to_num(block.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0) if not nearest else block
        interp = cv2.INTER_NEAREST if nearest else (cv2.INTER_AREA if ow < block.shape[1] else cv2.INTER_LINEAR)
        if block.shape[1] == ow and block.shape[0] == oh:
            return self._to8(block)
        if ow * oh > block.shape[0] * block.shape[1]:  # upscaling: map the small block to 8 bit first, so the
            return cv2.resize(self._to8(block), (ow, oh), interpolation=interp)  # large image is 1 byte a value
        src = block if not nearest else block.astype(np.uint8)
        return self._to8(cv2.resize(src, (ow, oh), interpolation=interp))

    def _to8(self, v: np.ndarray) -> np.ndarray:
        kind = self.view.kind
        if kind == "classes":
            return CLASS_PALETTE[np.asarray(v).astype(np.intp) % len(CLASS_PALETTE)]
        if kind == "normals":
            return np.clip(np.rint((np.clip(v, -1, 1) + 1) * 127.5), 0, 255).astype(np.uint8)
        if kind == "coefficients":
            span = np.where(self.hi - self.lo > 0, self.hi - self.lo, 1.0)
            out = np.rint(255 * (v - self.lo[: v.shape[-1]]) / span[: v.shape[-1]])
            out = np.clip(out, 0, 255).astype(np.uint8)
            if out.shape[-1] < 3:  # pad a last partial triple
                out = np.concatenate([out, np.zeros(out.shape[:-1] + (3 - out.shape[-1],), np.uint8)], axis=-1)
            return out
        return np.clip(np.rint(255 * np.clip(v, 0, None) / self.hi[0]), 0, 255).astype(np.uint8)


def finish(image: np.ndarray, rotation: str, quality: str) -> np.ndarray:
    """Apply IIIF rotation (0, 90, 180, 270; ``!`` mirrors first) and quality to an 8-bit image."""
    m = re.fullmatch(r"(!)?(0|90|180|270)", rotation)
    if not m:
        raise IIIFError(f"rotation {rotation!r}: this server rotates by 0, 90, 180 or 270 degrees")
    if m.group(1):
        image = image[:, ::-1]
    image = np.rot90(image, k=-int(m.group(2)) // 90)
    if quality == "gray":
        if image.ndim == 3:
            image = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    elif quality not in ("default", "color"):
        raise IIIFError(f"quality {quality!r}: use default, color or gray")
    return np.ascontiguousarray(image)


def encode(image: np.ndarray, fmt: str) -> tuple[bytes, str]:
    if fmt not in ("jpg", "png"):
        raise IIIFError(f"format {fmt!r}: use jpg or png")
    bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image
    ok, buf = cv2.imencode(f".{fmt}", bgr, [cv2.IMWRITE_JPEG_QUALITY, 90] if fmt == "jpg" else [])
    if not ok:  # pragma: no cover - cv2 encodes any uint8 image
        raise IIIFError("could not encode the image", status=500)
    return buf.tobytes(), "image/jpeg" if fmt == "jpg" else "image/png"


class RendererCache:
    """A small LRU of open results and layer renderers (their ranges are computed once)."""

    def __init__(self, size: int = 64):
        self.size = size
        self._items: OrderedDict[tuple, object] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: tuple, make):
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
        value = make()
        with self._lock:
            self._items[key] = value
            while len(self._items) > self.size:
                self._items.popitem(last=False)
        return value


def rebase_export_json(raw: bytes, base: str) -> bytes:
    """A static export's JSON (``manifest.json``, ``iiif/<layer>/info.json``) with its ids moved from
    the export's default base (:data:`pipeline.io.export_iiif.DEFAULT_BASE_URL`, where the job wrote
    them) to ``base``, the URL the service serves the export at for this request. Other JSON passes."""
    base = base if base.endswith("/") else base + "/"
    try:
        doc = json.loads(raw)
    except ValueError:
        return raw

    def move(node):
        if isinstance(node, dict):
            return {k: (base + v[len(DEFAULT_BASE_URL):] if k == "id" and isinstance(v, str)
                        and v.startswith(DEFAULT_BASE_URL) else move(v)) for k, v in node.items()}
        if isinstance(node, list):
            return [move(v) for v in node]
        return node

    return json.dumps(move(doc), indent=1).encode()
