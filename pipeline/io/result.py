"""Fit results: a zarr v3 group of channel-first layers plus the attributes needed to use them.

Layout (see ``docs/ARCHITECTURE.md``):

======================  ===========  =========  ==================================================
layer                   shape        dtype      meaning
======================  ===========  =========  ==================================================
``coefficients``        (K, Y, X)    float32    basis coefficients (attrs ``basis``, ``terms``)
``rgb``                 (3, Y, X)    float32    light-independent colour, mean over channels 1
``g2``, ``g3``          (Y, X)       float32    gloss coefficients (eq. 4.4, 4.5)
``mean``, ``variance``  (Y, X)       float32    MV and variance of L over lights (eq. 4.6, 4.7)
``classes``             (Y, X)       uint8      material class from the MV cuts
``normals``             (3, Y, X)    float32    unit normals (attr ``method``)
``flags``               (Y, X)       uint16     bit field; bit names in the group attr ``flag_bits``
======================  ===========  =========  ==================================================

A layer is either a plain array or an OME-Zarr multiscale group (levels ``0``, ``1``, ... as in a
stitched mosaic); :class:`Result` hides the difference.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import BloscCodec
from zarr.storage import FsspecStore

from pipeline import __version__
from pipeline.errors import FormatError
from pipeline.io.atomic import atomic_dir

RESULT_FORMAT = "tessera-result/1"

LAYERS: dict[str, tuple[int | None, str]] = {
    # name: (leading channel count (None: the basis's K; 0: a 2-D layer), dtype)
    "coefficients": (None, "float32"),
    "rgb": (3, "float32"),
    "g2": (0, "float32"),
    "g3": (0, "float32"),
    "mean": (0, "float32"),
    "variance": (0, "float32"),
    "classes": (0, "uint8"),
    "normals": (3, "float32"),
    "flags": (0, "uint16"),
}
"""Every layer a result may hold, with its leading dimension and dtype."""

DEFAULT_CHUNK = 512


def layer_shape(name: str, height: int, width: int, n_coefficients: int) -> tuple[int, ...]:
    lead, _ = LAYERS[name]
    if lead is None:
        return (n_coefficients, height, width)
    return (lead, height, width) if lead else (height, width)


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value


#: Codec of the result layers: blosc lz4 with byte shuffle writes a fit block's 17.6 MB of layers
#: in 0.061 s and stores 11.95 MB; zarr's default (zstd, no shuffle) 0.131 s and 13.98 MB (one
#: 512^2 block of a 2048^2 bench fit, median of 5, same process). The write is a fifth of a fit
#: task's time.
RESULT_CODEC = BloscCodec(cname="lz4", clevel=5, shuffle="shuffle")


def create_result(
    path: str | Path,
    *,
    height: int,
    width: int,
    n_coefficients: int,
    attrs: Mapping[str, Any],
    chunk: int = DEFAULT_CHUNK,
    layers: tuple[str, ...] = tuple(LAYERS),
    overwrite: bool = False,
) -> zarr.Group:
    """Create an empty result group whose arrays are then filled by (aligned) region writes.

    Spatial chunks are ``chunk x chunk`` with the channel axis whole, so a writer whose blocks are
    multiples of ``chunk`` never shares a chunk with another writer.
    """
    group = zarr.open_group(str(path), mode="w" if overwrite else "w-", zarr_format=3)
    for name in layers:
        shape = layer_shape(name, height, width, n_coefficients)
        chunks = shape[:-2] + (min(chunk, height), min(chunk, width))
        arr = group.create_array(name, shape=shape, chunks=chunks, dtype=LAYERS[name][1], fill_value=0,
                                 compressors=RESULT_CODEC,
                                 dimension_names=(("c",) if len(shape) == 3 else ()) + ("y", "x"))
        if name == "coefficients":
            arr.attrs.update({"basis": attrs.get("basis"), "terms": _jsonable(attrs.get("terms"))})
        if name == "normals" and "normals_method" in attrs:
            arr.attrs["method"] = attrs["normals_method"]
    finish_attrs(group, attrs, height=height, width=width)
    return group


def finish_attrs(group: zarr.Group, attrs: Mapping[str, Any], *, height: int, width: int) -> None:
    """Write the group attributes (once, at the end of a write: one rewrite of the group's
    metadata, not one per key as ``group.attrs.update`` makes)."""
    full = {"format": RESULT_FORMAT, "tessera_version": __version__, "height": int(height), "width": int(width)}
    full.update(_jsonable(dict(attrs)))
    group.update_attributes(full)


def write_result(
    path: str | Path,
    layers: Mapping[str, np.ndarray],
    attrs: Mapping[str, Any],
    *,
    chunk: int = DEFAULT_CHUNK,
    overwrite: bool = False,
) -> Path:
    """Write in-memory layers as a result group, atomically (temporary sibling, then rename)."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; choose a new output path or remove it")
    unknown = set(layers) - set(LAYERS)
    if unknown:
        raise ValueError(f"unknown result layers {sorted(unknown)}; known: {sorted(LAYERS)}")
    ref = layers.get("mean", next(iter(layers.values())))
    height, width = ref.shape[-2:]
    k = layers["coefficients"].shape[0] if "coefficients" in layers else 0
    with atomic_dir(path) as tmp:
        group = create_result(tmp, height=height, width=width, n_coefficients=k, attrs=attrs,
                              chunk=chunk, layers=tuple(layers), overwrite=True)
        for name, value in layers.items():
            expected = layer_shape(name, height, width, k)
            if tuple(value.shape) != expected:
                raise ValueError(f"layer {name!r} has shape {value.shape}, expected {expected}")
            group[name][...] = np.asarray(value, dtype=LAYERS[name][1])
    return path


class Result:
    """A fit (or stitched) result opened for reading. Layers are channel-first zarr arrays."""

    def __init__(self, path: Path, group: zarr.Group):
        self.path = path
        self.group = group
        self.attrs: dict[str, Any] = dict(group.attrs)

    @property
    def layers(self) -> list[str]:
        return [name for name in LAYERS if name in self.group]

    @property
    def height(self) -> int:
        return int(self.attrs["height"])

    @property
    def width(self) -> int:
        return int(self.attrs["width"])

    @property
    def lights(self) -> np.ndarray:
        return np.asarray(self.attrs.get("lights", []), dtype=np.float64).reshape(-1, 3)

    def _node(self, name: str):
        if name not in self.group:
            raise FormatError(f"{self.path}: the result has no layer {name!r} (it has {', '.join(self.layers)})")
        return self.group[name]

    def levels(self, name: str) -> int:
        node = self._node(name)
        if isinstance(node, zarr.Array):
            return 1
        return len(node.attrs.get("ome", {}).get("multiscales", [{}])[0].get("datasets", [])) or sum(
            1 for k in node.array_keys() if k.isdigit())

    def array(self, name: str, level: int = 0) -> zarr.Array:
        node = self._node(name)
        if isinstance(node, zarr.Array):
            if level != 0:
                raise FormatError(f"{self.path}: layer {name!r} has one level; asked for level {level}")
            return node
        key = str(level)
        if key not in node:
            raise FormatError(f"{self.path}: layer {name!r} has no level {level}")
        return node[key]

    def read(self, name: str, level: int = 0) -> np.ndarray:
        return self.array(name, level)[...]

    def __repr__(self) -> str:
        return f"Result({self.path}, {self.width}x{self.height}, layers={self.layers})"


def open_result(path: str | Path) -> Result:
    """Open a tessera result group; raises :class:`FormatError` naming the path if it is not one."""
    path = Path(path)
    if not path.exists():
        raise FormatError(f"{path}: no such result; run `tessera fit` or `tessera run` first")
    try:
        group = zarr.open_group(str(path), mode="r")
    except Exception as exc:
        raise FormatError(f"{path}: not a zarr group ({exc}); give the folder `tessera fit` wrote") from exc
    if group.attrs.get("format") != RESULT_FORMAT:
        raise FormatError(f"{path}: not a tessera result (missing format attribute {RESULT_FORMAT!r})")
    return Result(path, group)


def open_store_result(url: str, options: dict | None = None):
    """A result (``pipeline.io.result.Result``) read straight from a store through ``zarr.storage.FsspecStore``."""
    try:
        store = FsspecStore.from_url(url, storage_options=dict(options or {}) or None, read_only=True)
        group = zarr.open_group(store, mode="r")
    except Exception as exc:
        raise FormatError(f"{url}: not a zarr group in the store ({exc})") from exc
    if group.attrs.get("format") != RESULT_FORMAT:
        raise FormatError(f"{url}: not a tessera result (missing format attribute {RESULT_FORMAT!r})")
    return Result(url, group)


def source_capture_meta(result) -> dict[str, Any]:
    """The ``capture.json`` of a result's source capture as a dict ({} when the source is not one
    capture folder or has none)."""
    source = result.attrs.get("source")
    if not isinstance(source, str):
        return {}
    try:
        meta = json.loads((Path(source) / "capture.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return meta if isinstance(meta, dict) else {}
