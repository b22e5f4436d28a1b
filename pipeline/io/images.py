"""Reading and writing the images of a capture set, one at a time.

Supported: 8- and 16-bit TIFF, PNG and JPEG, greyscale or RGB (an alpha channel is dropped), and
camera raw (NEF, CR2, ARW, DNG, ...) read by rawpy and developed to linear 16-bit RGB with one white
balance for the whole set and no auto-brightness (:mod:`pipeline.io.raw`: OpenCV's demosaic or LibRaw's). Every image comes back as ``(row, col, channel)``
with 1 or 3 channels in its native dtype (``uint8`` or ``uint16``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import imagecodecs
import numpy as np
import rawpy
import tifffile
from PIL import Image

from pipeline.io.raw import RawSettings, develop_raw

RAW_SUFFIXES = frozenset({".nef", ".cr2", ".cr3", ".arw", ".dng", ".orf", ".rw2", ".raf", ".pef", ".srw"})
TIFF_SUFFIXES = frozenset({".tif", ".tiff"})
PIL_SUFFIXES = frozenset({".png", ".jpg", ".jpeg"})
IMAGE_SUFFIXES = RAW_SUFFIXES | TIFF_SUFFIXES | PIL_SUFFIXES


class ImageReadError(Exception):
    """An image could not be decoded; the message says why (used to build a Problem)."""


@dataclass(frozen=True)
class ImageInfo:
    """What is known of an image without keeping its pixels."""

    height: int
    width: int
    channels: int
    dtype: np.dtype

    @property
    def bit_depth(self) -> int:
        return int(np.dtype(self.dtype).itemsize * 8)


def _as_hwc(arr: np.ndarray) -> np.ndarray:
    if arr.ndim == 2:
        return arr[:, :, None]
    if arr.ndim == 3 and arr.shape[2] in (1, 3):
        return arr
    if arr.ndim == 3 and arr.shape[2] == 4:  # drop alpha
        return arr[:, :, :3]
    if arr.ndim == 3 and arr.shape[2] == 2:  # grey + alpha
        return arr[:, :, :1]
    raise ImageReadError(f"unsupported image layout {arr.shape}; expected grey or RGB")


def _check_dtype(arr: np.ndarray) -> np.ndarray:
    if arr.dtype not in (np.uint8, np.uint16):
        raise ImageReadError(f"unsupported sample type {arr.dtype}; expected 8- or 16-bit unsigned integers")
    return arr


def read_image(path: str | Path, *, raw: RawSettings | None = None) -> np.ndarray:
    """Decode one image to ``(row, col, channel)`` in its native dtype: the one decode of a file.

    JPEG and PNG are decoded by libjpeg-turbo and libpng through imagecodecs (PIL for the layouts
    they do not take: palette PNGs, CMYK JPEGs), TIFF by tifffile, camera raw by LibRaw through
    rawpy and developed once (:func:`pipeline.io.raw.develop_raw`: OpenCV's demosaic, or LibRaw's
    ``postprocess`` for ``ahd``).

    Raises
    ------
    ImageReadError
        When the file is not an image, is truncated or has an unsupported layout.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    try:
        if suffix in TIFF_SUFFIXES:
            arr = tifffile.imread(path, key=0)
            if arr.ndim == 3 and arr.shape[0] in (3, 4) and arr.shape[2] not in (1, 3, 4):
                arr = np.moveaxis(arr, 0, -1)  # planar configuration
        elif suffix in RAW_SUFFIXES:
            with rawpy.imread(str(path)) as r:
                arr = develop_raw(r, raw or RawSettings(), dng=suffix == ".dng")
        elif suffix == ".png":
            data = _read_checked(path, _png_complete)
            arr = imagecodecs.png_decode(data) if _png_header(data)[3] != 3 else _pil_decode(path)
        elif suffix in (".jpg", ".jpeg"):
            data = _read_checked(path, _jpeg_complete)
            try:
                arr = imagecodecs.jpeg8_decode(data)
            except imagecodecs.Jpeg8Error:  # CMYK, 12-bit, ...: PIL says what it cannot take
                arr = _pil_decode(path)
        else:
            arr = _pil_decode(path)
    except ImageReadError:
        raise
    except Exception as exc:  # every decoder has its own exception types
        msg = str(exc).strip() or type(exc).__name__
        if "truncat" in msg.lower() or "too small" in msg.lower():
            msg = "the file is truncated"
        raise ImageReadError(f"cannot decode the image ({msg})") from exc
    return _check_dtype(_as_hwc(np.ascontiguousarray(arr)))


def _pil_decode(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        im.load()
        if im.mode in ("I;16", "I;16B", "I;16L"):
            return np.asarray(im, dtype=np.uint16)
        if im.mode in ("L", "RGB"):
            return np.asarray(im)
        if im.mode in ("LA", "RGBA", "P", "CMYK", "YCbCr"):
            return np.asarray(im.convert("RGB" if im.mode != "LA" else "L"))
        if im.mode == "I":
            return np.asarray(im).astype(np.uint16)
        raise ImageReadError(f"unsupported image mode {im.mode!r}")


def _read_checked(path: Path, complete) -> bytes:
    data = path.read_bytes()
    if not complete(data):
        raise ImageReadError("cannot decode the image (the file is truncated)")
    return data


def _jpeg_complete(data: bytes) -> bool:
    """A JPEG ends with its EOI marker (libjpeg-turbo pads a truncated file with grey instead of
    failing). Cameras may append data after it; entropy-coded data never holds ``FF D9``."""
    return data[:2] == b"\xff\xd8" and b"\xff\xd9" in data[-65536:]


def _png_complete(data: bytes) -> bool:
    return data[:8] != _PNG_SIGNATURE or b"IEND" in data[-64:]  # not a PNG: the decoder says so


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_header(head: bytes) -> tuple[int, int, int, int]:
    """(height, width, bit depth, colour type) from a PNG's IHDR; ValueError if not a PNG."""
    if len(head) < 26 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise ValueError("not a PNG file")
    width, height = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    return height, width, head[24], head[25]


_PNG_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 1, 6: 3}  # colour type -> channels kept (alpha dropped)


def probe_image(path: str | Path, *, raw: RawSettings | None = None, decode: bool = True) -> ImageInfo:
    """Shape, channels and dtype of an image.

    With ``decode=True`` (what ``tessera check`` uses) the image is fully decoded once, so corrupt
    files are found before any work starts; the pixels are dropped at once. With ``decode=False``
    only the header is read (:func:`image_header`), and the file checked for truncation where that
    is cheap (TIFF: the strip/tile offsets against the file size; JPEG: its end marker; PNG: its
    IEND chunk), so the fit's own read is the file's only decode.
    """
    path = Path(path)
    if decode:
        arr = read_image(path, raw=raw)
        return ImageInfo(arr.shape[0], arr.shape[1], arr.shape[2], arr.dtype)
    try:
        info = _header(path, path.suffix.lower())
        complete = _complete(path, path.suffix.lower())
    except Exception as exc:
        raise ImageReadError(f"cannot decode the image ({str(exc).strip() or type(exc).__name__})") from exc
    if not complete:
        raise ImageReadError("cannot decode the image (the file is truncated)")
    return info


def image_header(path: str | Path, *, file=None) -> ImageInfo:
    """Size, channels and dtype from an image's header alone: no pixel is decoded.

    For limits checked before any decode (a small compressed file may claim a huge image): TIFF
    through tifffile's page tags, PNG through its IHDR chunk, JPEG through PIL's lazy open (its own
    pixel limit off: the caller compares), raw through rawpy's opened file (its sizes; nothing
    unpacked). A raw file's developed dtype is ``uint16``.

    ``file``: an open, seekable binary file of the image (e.g. from object storage, where only the
    header's bytes are then fetched) read instead of ``path``, which then only names the format.

    Raises
    ------
    ImageReadError
        When the file has no readable header of its format.
    """
    path = Path(path)
    try:
        return _header(path if file is None else file, path.suffix.lower())
    except Exception as exc:  # every decoder has its own exception types
        raise ImageReadError(f"cannot read the image header ({str(exc).strip() or type(exc).__name__})") from exc


def _header(path, suffix: str) -> ImageInfo:
    """``path``: a Path, or an open binary file."""
    if suffix in TIFF_SUFFIXES:
        with tifffile.TiffFile(path) as tf:
            page = tf.pages[0]
            shape, dtype, planar = page.shape, page.dtype, page.planarconfig
        if len(shape) == 2:
            h, w, c = shape[0], shape[1], 1
        elif planar == 1:  # contiguous samples
            h, w, c = shape[-3], shape[-2], _kept_channels(shape[-1])
        else:
            h, w, c = shape[-2], shape[-1], _kept_channels(shape[-3])
        return ImageInfo(int(h), int(w), int(c), np.dtype(dtype))
    if suffix in RAW_SUFFIXES:
        with rawpy.imread(str(path) if isinstance(path, Path) else path) as r:
            s = r.sizes
            h, w = (s.width, s.height) if s.flip in (5, 6) else (s.height, s.width)
        return ImageInfo(int(h), int(w), 3, np.dtype(np.uint16))
    if suffix == ".png":
        if isinstance(path, Path):
            with open(path, "rb") as fh:
                head = fh.read(26)
        else:
            head = path.read(26)
        h, w, depth, colour = _png_header(head)
        if colour not in _PNG_CHANNELS:
            raise ValueError(f"PNG colour type {colour}")
        return ImageInfo(h, w, _PNG_CHANNELS[colour], np.dtype(np.uint16 if depth == 16 and colour != 3 else np.uint8))
    previous = Image.MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = None  # only the header is read; the caller applies its own limit
    try:
        with Image.open(path) as im:
            w, h = im.size
            mode = im.mode
    finally:
        Image.MAX_IMAGE_PIXELS = previous
    if mode in ("I;16", "I;16B", "I;16L", "I"):
        return ImageInfo(h, w, 1, np.dtype(np.uint16))
    if mode not in ("1", "L", "LA", "RGB", "RGBA", "P", "CMYK", "YCbCr"):
        raise ValueError(f"unsupported image mode {mode!r}")
    return ImageInfo(h, w, 1 if mode in ("1", "L", "LA") else 3, np.dtype(np.uint8))


def _complete(path: Path, suffix: str) -> bool:
    """Whether the file holds all its image data, as far as its end shows without a decode."""
    size = os.path.getsize(path)
    if suffix in TIFF_SUFFIXES:
        with tifffile.TiffFile(path) as tf:
            page = tf.pages[0]
            ends = [o + n for o, n in zip(page.dataoffsets, page.databytecounts)]
        return not ends or max(ends) <= size
    if suffix in (".png", ".jpg", ".jpeg"):
        with open(path, "rb") as fh:
            head = fh.read(8)
            fh.seek(max(0, size - 65536))
            tail = fh.read()
        return _png_complete(head + tail) if suffix == ".png" else _jpeg_complete(head + tail)
    return True


def _kept_channels(samples: int) -> int:
    return {1: 1, 2: 1, 3: 3, 4: 3}.get(int(samples), int(samples))


def write_image(path: str | Path, image: np.ndarray, *, quality: int = 95) -> Path:
    """Write ``(row, col, channel)`` uint8/uint16 as TIFF (zlib), PNG or JPEG (8-bit only), atomically."""
    path = Path(path)
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    suffix = path.suffix.lower()
    tmp = path.with_name(f".{path.name}.tmp{suffix}")
    try:
        if suffix in TIFF_SUFFIXES:
            tifffile.imwrite(tmp, image, photometric="rgb" if image.ndim == 3 else "minisblack", compression="zlib")
        elif suffix in PIL_SUFFIXES:
            if suffix != ".png" and image.dtype != np.uint8:
                raise ValueError(f"{path}: JPEG holds 8-bit images only; write a .tif or .png for {image.dtype}")
            if image.dtype == np.uint16 and image.ndim == 3:  # PIL cannot write 16-bit RGB PNG
                if not cv2.imwrite(str(tmp), image[:, :, ::-1]):
                    raise OSError(f"cannot write {path}")
            else:
                Image.fromarray(image).save(tmp, quality=quality) if suffix != ".png" else Image.fromarray(image).save(tmp)
        else:
            raise ValueError(f"{path}: unsupported image format {suffix!r}; use .tif, .png or .jpg")
        tmp.replace(path)
    except BaseException:  # a failed or interrupted write leaves no temporary sibling
        tmp.unlink(missing_ok=True)
        raise
    return path
