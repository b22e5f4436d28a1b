"""Capture sets on disk: a folder of images, one ``.lp`` light file and an optional ``capture.json``.

:func:`open_capture` checks everything before any work starts and reports every problem it finds
(each naming the file, and the line of the ``.lp``) in one :class:`~pipeline.errors.CaptureError`:

- no ``.lp`` or more than one; the ``.lp``'s own problems (see :mod:`pipeline.io.lp`);
- a listed image missing; an image that cannot be decoded (truncated, not an image);
- images of different sizes, channel counts or bit depths (named against the majority);
- a ``capture.json`` that is not valid JSON or whose fields are wrong, or whose per-light lists
  (gains, positions) do not have one entry per light.

Reading is lazy: :meth:`CaptureSet.read` decodes one image; :meth:`CaptureSet.load` is the only
call that holds the whole set in memory.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from pipeline.errors import CaptureError, Problem
from pipeline.io.campaign import Publication
from pipeline.io.atomic import atomic_dir
from pipeline.io.images import (
    IMAGE_SUFFIXES,
    RAW_SUFFIXES,
    TIFF_SUFFIXES,
    ImageInfo,
    ImageReadError,
    probe_image,
    read_image,
    write_image,
)
from pipeline.io.raw import DEFAULT_DEMOSAIC, RawSettings, camera_white_balance
from pipeline.io.lp import read_lp, resolve_image, write_lp
from pipeline.io.tiff import tiff_strip, with_rows

CAPTURE_JSON = "capture.json"


class Sphere(BaseModel):
    """A calibration sphere in the image: centre (cx, cy) = (col, row) and radius, in pixels."""

    model_config = ConfigDict(extra="forbid")
    cx: float
    cy: float
    r: float = Field(gt=0)


class CaptureMeta(BaseModel):
    """The optional ``capture.json`` beside the images (all fields optional)."""

    model_config = ConfigDict(extra="forbid")

    source: str = Field("unknown", description="'free-hand' or a dome name such as 'dome:broncolor-48'")
    encoding: Literal["srgb", "linear"] | None = Field(
        None, description="how pixel values encode light; default: linear for raw, sRGB otherwise"
    )
    spheres: list[Sphere] = Field(default_factory=list)
    white_region: tuple[int, int, int, int] | None = Field(None, description="x, y, w, h in pixels")
    light_gains: list[float | tuple[float, float, float]] | None = None
    light_positions: list[tuple[float, float, float]] | None = Field(
        None, description="near lights: X, Y, Z in pixels, origin at the image centre, Y up"
    )
    sphere_distance: float | None = Field(None, gt=0)
    focal_length_px: float | None = Field(None, gt=0)
    pixel_size_mm: float | None = Field(None, gt=0)
    exposure: dict | None = None
    notes: str = ""
    iiif: Publication | None = Field(None, description="rights, required_statement, provider for the IIIF manifest")

    @field_validator("white_region")
    @classmethod
    def _positive_region(cls, v):
        if v is not None and (v[2] <= 0 or v[3] <= 0):
            raise ValueError("width and height must be positive")
        return v


@dataclass
class CaptureSet:
    """A validated capture set: the one reader of a capture's images, for every stage.

    Each call of :meth:`read` is one decode of one file (:func:`pipeline.io.images.read_image`,
    with the set's one raw white balance); :meth:`read_rows` maps just some rows of uncompressed
    TIFFs (no decode), and is the only partial read. Picklable (paths, no open files): dask
    workers read their own images.

    Attributes
    ----------
    lights : ndarray, shape (light, 3), or None
        Unit light vectors (x right, y up, z towards the camera), parsed, clamped and normalised
        once by :func:`pipeline.io.lp.read_lp`; None for a folder opened without a ``.lp``
        (``open_capture(..., require_lights=False)``, for the light calibration).
    files : list of Path
        The image of each light, in ``.lp`` order (sorted by name without a ``.lp``).
    """

    root: Path
    lp_path: Path | None
    names: list[str]
    files: list[Path]
    lights: np.ndarray | None
    height: int
    width: int
    channels: int
    dtype: np.dtype
    meta: CaptureMeta
    warnings: list[str] = field(default_factory=list)
    raw: RawSettings | None = None

    def __str__(self) -> str:  # what a message names: the folder
        return str(self.root)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    @property
    def bit_depth(self) -> int:
        return int(np.dtype(self.dtype).itemsize * 8)

    @property
    def is_raw(self) -> bool:
        return self.raw is not None

    @property
    def development(self) -> dict | None:
        """How the set's raw files are developed (white balance, demosaic) as JSON values; None for
        other formats."""
        if self.raw is None:
            return None
        wb = self.raw.white_balance
        return {"white_balance": list(wb) if wb is not None else None, "demosaic": self.raw.demosaic}

    def with_demosaic(self, demosaic: str) -> "CaptureSet":
        """The same set with its raw files demosaiced by ``demosaic`` (:data:`pipeline.io.raw.DEMOSAICS`);
        itself when it has no raw files."""
        if self.raw is None or self.raw.demosaic == demosaic:
            return self
        return dataclasses.replace(self, raw=dataclasses.replace(self.raw, demosaic=demosaic))

    @property
    def encoding(self) -> str:
        if self.meta.encoding:
            return self.meta.encoding
        return "linear" if self.is_raw else "srgb"

    @property
    def nbytes(self) -> int:
        return len(self) * self.height * self.width * self.channels * np.dtype(self.dtype).itemsize

    def __len__(self) -> int:
        return len(self.files)

    def read(self, i: int) -> np.ndarray:
        """Image ``i`` as ``(row, col, channel)`` in the set's dtype: one decode of its file."""
        path = self.files[i]
        try:
            img = read_image(path, raw=self.raw)
        except ImageReadError as exc:
            raise CaptureError(Problem(path, f"{exc}; replace or re-export it")) from None
        except OSError as exc:
            raise CaptureError(Problem(path, f"cannot read the image ({exc.strerror or exc}); check the file")) from None
        if img.shape != (self.height, self.width, self.channels) or img.dtype != self.dtype:
            raise CaptureError(Problem(path, f"decodes to {img.shape[1]}x{img.shape[0]}x{img.shape[2]} {img.dtype}, "
                                             f"not the set's {self.width}x{self.height}x{self.channels} "
                                             f"{np.dtype(self.dtype)}; every image must match"))
        return img

    @functools.cached_property
    def row_mapped(self) -> bool:
        """Whether every image is an uncompressed, contiguous TIFF, so :meth:`read_rows` maps rows
        of the files instead of decoding (the fit then reads its blocks straight from them)."""
        return all(f.suffix.lower() in TIFF_SUFFIXES and tiff_strip(str(f)) is not None for f in self.files)

    def read_rows(self, i: int, rows: slice, cols: slice, out: np.ndarray | None = None) -> np.ndarray:
        """Rows ``rows`` (any positive step) and columns ``cols`` of image ``i`` as ``(row, col, channel)`` (into
        ``out`` when given). Mapped from the file when the set is :attr:`row_mapped`; otherwise
        the whole image is decoded and cropped (for small crops: a fit never reads so)."""
        path = str(self.files[i])
        r = range(*rows.indices(self.height))
        strip = tiff_strip(path) if self.row_mapped and r.step > 0 else None
        if strip is None:
            region = self.read(i)[rows, cols]
            if out is None:
                return region
            out[...] = region
            return out
        if out is None:
            out = np.empty((len(r), len(range(*cols.indices(self.width))), self.channels), dtype=self.dtype)
        try:
            span = range(r.start, r.start + (len(r) - 1) * r.step + 1) if len(r) else r  # rows read: every step-th
            with_rows(path, strip, span, lambda v: out.__setitem__(Ellipsis, v[:: r.step, cols, : self.channels]))
        except (OSError, ValueError) as exc:
            raise CaptureError(Problem(path, f"cannot read the image ({exc}); replace or re-export it")) from None
        return out

    def stack(self) -> "CaptureStack":
        """The set as a lazy ``(light, row, col, channel)`` array of :meth:`read_rows` regions,
        for :func:`dask.array.from_array` (``asarray=False``)."""
        return CaptureStack(self)

    def fingerprint(self) -> list:
        """``[name, size, mtime_ns]`` of every image: what a resumable stage checks its inputs by."""
        out = []
        for name, f in zip(self.names, self.files):
            st = os.stat(f)
            out.append([name, int(st.st_size), int(st.st_mtime_ns)])
        return out

    def iter_images(self) -> Iterator[np.ndarray]:
        for i in range(len(self)):
            yield self.read(i)

    def load(self) -> np.ndarray:
        """The whole set as ``(light, row, col, channel)``: only when it fits in memory."""
        out = np.empty((len(self), self.height, self.width, self.channels), dtype=self.dtype)
        for i in range(len(self)):
            out[i] = self.read(i)
        return out

    def subset(self, keep: Sequence[int]) -> "CaptureSet":
        """The same set restricted to the lights ``keep`` (e.g. to hold some out)."""
        keep = list(keep)
        positions = self.meta.light_positions
        gains = self.meta.light_gains
        meta = self.meta.model_copy(update={
            "light_positions": [positions[i] for i in keep] if positions else None,
            "light_gains": [gains[i] for i in keep] if gains else None,
        })
        return CaptureSet(
            root=self.root, lp_path=self.lp_path, names=[self.names[i] for i in keep],
            files=[self.files[i] for i in keep], lights=None if self.lights is None else self.lights[keep],
            height=self.height, width=self.width, channels=self.channels, dtype=self.dtype, meta=meta,
            warnings=list(self.warnings), raw=self.raw,
        )


class CaptureStack:
    """A capture set as a lazy ``(light, row, col, channel)`` array: slices over rows and
    columns are read image by image through :meth:`CaptureSet.read_rows`."""

    def __init__(self, capture: CaptureSet):
        self.capture = capture
        self.shape = (len(capture), capture.height, capture.width, capture.channels)
        self.dtype = np.dtype(capture.dtype)
        self.ndim = 4
        self._fingerprint = capture.fingerprint()

    def __len__(self) -> int:
        return self.shape[0]

    def __dask_tokenize__(self):
        return ("CaptureStack", [str(f) for f in self.capture.files], self.shape, self.dtype.str, self._fingerprint)

    def __getitem__(self, key) -> np.ndarray:
        key = key if isinstance(key, tuple) else (key,)
        key = key + (slice(None),) * (4 - len(key))
        lsel, rows, cols, chans = key
        if not isinstance(rows, slice) or not isinstance(cols, slice):
            raise TypeError(f"CaptureStack supports slices over rows and columns only, got {rows!r}, {cols!r}")
        lights = range(self.shape[0])[lsel] if isinstance(lsel, slice) else np.atleast_1d(lsel)
        h = len(range(*rows.indices(self.shape[1])))
        w = len(range(*cols.indices(self.shape[2])))
        out = np.empty((len(lights), h, w, self.shape[3]), dtype=self.dtype)
        for k, i in enumerate(lights):
            self.capture.read_rows(int(i), rows, cols, out=out[k])
        out = out[:, :, :, chans]
        return out[0] if isinstance(lsel, (int, np.integer)) else out


def _read_meta(path: Path, problems: list[Problem]) -> CaptureMeta:
    if not path.exists():
        return CaptureMeta()
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        problems.append(Problem(path, f"not valid JSON ({exc.msg}, column {exc.colno})", exc.lineno))
        return CaptureMeta()
    except UnicodeDecodeError as exc:
        problems.append(Problem(path, f"not UTF-8 text (byte {exc.start}); save it as UTF-8"))
        return CaptureMeta()
    except RecursionError:
        problems.append(Problem(path, "JSON nested too deeply; capture.json is a flat object of fields"))
        return CaptureMeta()
    if not isinstance(data, dict):
        problems.append(Problem(path, "must hold a JSON object"))
        return CaptureMeta()
    try:
        return CaptureMeta.model_validate(data)
    except ValidationError as exc:
        for err in exc.errors():
            loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
            problems.append(Problem(path, f"field {loc!r}: {err['msg']}"))
        return CaptureMeta()


def find_light_file(root: Path, problems: list[Problem]) -> Path | None:
    lps = sorted(p for p in root.glob("*.lp") if p.is_file())
    if not lps:
        problems.append(Problem(root, "no .lp light file in the capture folder; add one "
                                      "(or estimate the lights with `tessera lights`)"))
        return None
    if len(lps) > 1:
        problems.append(Problem(root, "more than one .lp light file (" + ", ".join(p.name for p in lps)
                                + "); keep exactly one"))
        return None
    return lps[0]


def open_capture(path: str | Path, *, lp: str | Path | None = None, decode: bool = True,
                 require_lights: bool = True, demosaic: str = DEFAULT_DEMOSAIC) -> CaptureSet:
    """Open and validate a capture set.

    Parameters
    ----------
    path : str or Path
        The capture folder.
    lp : str or Path, optional
        A light file to use instead of the folder's own ``.lp``.
    decode : bool
        Decode every image once to find corrupt files (default, what ``tessera check`` does).
        ``False`` reads only headers (and checks for truncation where that is cheap): what the
        fit, the ingest and the calibration use, so that their own read is each file's one decode.
    require_lights : bool
        ``False``: a folder without a ``.lp`` is every image file in it, sorted by name, with
        ``lights`` None (the light calibration's input); a folder with one ``.lp`` is read as usual.
    demosaic : str
        How raw files are demosaiced (:data:`pipeline.io.raw.DEMOSAICS`; ``FitOptions.demosaic``).

    Raises
    ------
    CaptureError
        With every problem found, each naming its file (and ``.lp`` line).
    """
    root = Path(path)
    problems: list[Problem] = []
    if not root.exists():
        raise CaptureError(Problem(root, "no such capture folder; check the path"))
    if not root.is_dir():
        raise CaptureError(Problem(root, "a capture set is a folder of images with one .lp file; this is a file"))
    lightfile, lp_path, names, files = _listed_images(root, lp, require_lights, problems)
    meta = _read_meta(root / CAPTURE_JSON, problems)
    if lightfile is not None:
        problems.extend(lightfile.problems)
    warnings = list(lightfile.warnings) if lightfile is not None else []
    infos, raw = _probe_images(files, names, lp_path, lightfile, decode, demosaic, problems)
    height, width, channels, dtype = _common_format(infos, files, problems)
    _check_meta(meta, len(names), (width, height) if infos else None, root / CAPTURE_JSON, problems)
    if problems:
        raise CaptureError(problems)
    return CaptureSet(
        root=root, lp_path=lp_path, names=list(names), files=files,
        lights=lightfile.lights if lightfile is not None else None,
        height=height, width=width, channels=channels, dtype=np.dtype(dtype), meta=meta,
        warnings=warnings, raw=raw,
    )


def _listed_images(root: Path, lp, require_lights: bool, problems: list[Problem]):
    """(light file or None, its path or None, image names, image paths) of the folder."""
    if lp is None and not require_lights and not any(p.is_file() for p in root.glob("*.lp")):
        files = sorted(p for p in root.iterdir()
                       if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file() and not p.name.startswith("."))
        if not files:
            problems.append(Problem(root, "no images in the folder (.tif, .png, .jpg or raw)"))
        return None, None, [p.name for p in files], files
    lp_path = Path(lp) if lp is not None else find_light_file(root, problems)
    if lp_path is None:
        _read_meta(root / CAPTURE_JSON, problems)
        raise CaptureError(problems)
    lightfile = read_lp(lp_path)
    return lightfile, lp_path, lightfile.names, [resolve_image(lp_path.parent, name) for name in lightfile.names]


def _probe_images(files, names, lp_path, lightfile, decode: bool, demosaic: str, problems: list[Problem]):
    """{row: ImageInfo} of the readable images (a file named by several rows is read once), and
    the raw settings (the first raw image's as-shot white balance) or None."""
    raw = None
    infos: dict[int, ImageInfo] = {}
    probed: dict[Path, ImageInfo | None] = {}
    for i, f in enumerate(files):
        if not f.exists():
            problems.append(Problem(lp_path, f"image {names[i]!r} is listed but missing "
                                             f"(looked for {f}); add it or remove the row", lightfile.lines[i]))
            continue
        if raw is None and f.suffix.lower() in RAW_SUFFIXES:
            try:  # one white balance for the whole set: the first raw image's as-shot one
                raw = RawSettings(white_balance=camera_white_balance(f), demosaic=demosaic)
            except Exception as exc:
                problems.append(Problem(f, f"cannot decode the raw image ({exc})"))
                continue
        if f in probed:
            if probed[f] is not None:
                infos[i] = probed[f]
            continue
        try:
            infos[i] = probed[f] = probe_image(f, raw=raw, decode=decode)
        except ImageReadError as exc:
            probed[f] = None
            problems.append(Problem(f, f"{exc}; replace or re-export it"))
    return infos, raw


#: (ImageInfo's key, its name in messages, how a value is shown) of what every image must share
_SHARED_FORMAT = (
    (lambda info: (info.width, info.height), "size", lambda v: f"{v[0]}x{v[1]}"),
    (lambda info: info.channels, "channel count", str),
    (lambda info: info.bit_depth, "bit depth", lambda v: f"{v}-bit"),
)


def _common_format(infos: dict[int, ImageInfo], files, problems: list[Problem]):
    """(height, width, channels, dtype) of the majority; each image that differs is a problem."""
    if not infos:
        return 0, 0, 0, np.dtype(np.uint8)
    for key, label, shown in _SHARED_FORMAT:
        majority, _ = Counter(key(info) for info in infos.values()).most_common(1)[0]
        for i, info in infos.items():
            if key(info) != majority:
                problems.append(Problem(files[i], f"{label} {shown(key(info))} differs from the rest of the set "
                                                  f"({shown(majority)}); every image must match"))
    height, width = Counter((v.height, v.width) for v in infos.values()).most_common(1)[0][0]
    channels = Counter(v.channels for v in infos.values()).most_common(1)[0][0]
    dtype = Counter(np.dtype(v.dtype) for v in infos.values()).most_common(1)[0][0]
    return height, width, channels, dtype


def _check_meta(meta: CaptureMeta, n: int, size: tuple[int, int] | None, cj: Path, problems: list[Problem]):
    """``capture.json``'s per-light fields against the ``n`` lights and the white region against
    the images' ``size`` (width, height; None: no readable image)."""
    for fld in ("light_gains", "light_positions"):
        values = getattr(meta, fld)
        if values is not None and len(values) != n:
            problems.append(Problem(cj, f"field {fld!r} has {len(values)} entries for {n} lights; give one per light"))
    if meta.white_region is not None and size is not None:
        width, height = size
        x, y, w, h = meta.white_region
        if x < 0 or y < 0 or x + w > width or y + h > height:
            problems.append(Problem(cj, f"field 'white_region' {list(meta.white_region)} lies outside the "
                                        f"{width}x{height} images"))
    if meta.light_gains is not None:
        flat = np.asarray([g if isinstance(g, (tuple, list)) else (g, g, g) for g in meta.light_gains], float)
        if flat.size and (not np.all(np.isfinite(flat)) or np.any(flat <= 0)):
            problems.append(Problem(cj, "field 'light_gains' must be positive finite numbers"))

def write_capture(
    path: str | Path,
    images: Iterable[np.ndarray],
    lights: np.ndarray,
    *,
    names: Sequence[str] | None = None,
    meta: CaptureMeta | dict | None = None,
    fmt: str = "tiff",
    lp_name: str = "lights.lp",
) -> Path:
    """Write a capture set: images (one at a time from an iterable), the ``.lp``, ``capture.json``.

    The folder is written under a temporary sibling and renamed at the end, so an interrupted
    write leaves nothing at ``path``.
    """
    path = Path(path)
    lights = np.asarray(lights, dtype=np.float64)
    ext = {"tiff": ".tif", "tif": ".tif", "png": ".png", "jpeg": ".jpg", "jpg": ".jpg"}.get(fmt)
    if ext is None:
        raise ValueError(f"fmt must be one of tiff, png, jpeg; got {fmt!r}")
    if names is None:
        names = [f"image{i + 1:03d}{ext}" for i in range(len(lights))]
    if len(names) != len(lights):
        raise ValueError(f"{len(names)} names for {len(lights)} lights")
    if path.exists():
        raise FileExistsError(f"{path} exists; choose a new output folder or remove it")
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_dir(path) as tmp:
        count = 0
        for name, image in zip(names, images):
            write_image(tmp / name, image)
            count += 1
        if count != len(names):
            raise ValueError(f"{count} images for {len(names)} lights")
        write_lp(tmp / lp_name, list(names), lights)
        if meta is not None:
            meta_obj = meta if isinstance(meta, CaptureMeta) else CaptureMeta.model_validate(meta)
            (tmp / CAPTURE_JSON).write_text(
                meta_obj.model_dump_json(indent=2, exclude_defaults=True), encoding="utf-8")
    return path
