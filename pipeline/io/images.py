"""Reading and writing the images of a capture set, one at a time.

Supported: 8- and 16-bit TIFF, PNG and JPEG, greyscale or RGB (an alpha channel is dropped), and
camera raw (NEF, CR2, ARW, DNG, ...) through rawpy, developed to linear 16-bit RGB with one white
balance for the whole set and no auto-brightness. Every image comes back as ``(row, col, channel)``
with 1 or 3 channels in its native dtype (``uint8`` or ``uint16``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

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


@dataclass(frozen=True)
class RawSettings:
    """How raw files are developed: linear 16-bit, one white balance for the whole set."""

    white_balance: tuple[float, float, float, float] | None = None  # None: the camera's, from the first image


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


def _is_16bit_colour_png(path: Path) -> bool:
    with open(path, "rb") as fh:
        head = fh.read(26)
    # IHDR: bytes 24 (bit depth) and 25 (colour type: 2 RGB, 6 RGBA)
    return len(head) == 26 and head[:8] == b"\x89PNG\r\n\x1a\n" and head[24] == 16 and head[25] in (2, 6)


def camera_white_balance(path: str | Path) -> tuple[float, float, float, float]:
    """The camera's as-shot white balance of a raw file (used once for a whole set)."""
    import rawpy

    with rawpy.imread(str(path)) as raw:
        wb = tuple(float(v) for v in raw.camera_whitebalance)
    if not any(wb):
        wb = (1.0, 1.0, 1.0, 1.0)
    return wb  # type: ignore[return-value]


def read_image(path: str | Path, *, raw: RawSettings | None = None) -> np.ndarray:
    """Decode one image to ``(row, col, channel)`` in its native dtype.

    Raises
    ------
    ImageReadError
        When the file is not an image, is truncated or has an unsupported layout.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    try:
        if suffix in TIFF_SUFFIXES:
            import tifffile

            arr = tifffile.imread(path, key=0)
            if arr.ndim == 3 and arr.shape[0] in (3, 4) and arr.shape[2] not in (1, 3, 4):
                arr = np.moveaxis(arr, 0, -1)  # planar configuration
        elif suffix in RAW_SUFFIXES:
            import rawpy

            settings = raw or RawSettings()
            with rawpy.imread(str(path)) as r:
                wb = list(settings.white_balance) if settings.white_balance else list(r.camera_whitebalance)
                arr = r.postprocess(
                    gamma=(1, 1), no_auto_bright=True, output_bps=16, use_camera_wb=False,
                    use_auto_wb=False, user_wb=wb, output_color=rawpy.ColorSpace.sRGB,
                )
        elif suffix == ".png" and _is_16bit_colour_png(path):  # PIL reduces these to 8 bits
            import cv2
            from PIL import Image

            with Image.open(path) as im:
                im.load()  # integrity check (truncation) with a clear error
            arr = cv2.imdecode(np.fromfile(path, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
            if arr is None:
                raise ImageReadError("cannot decode the image (corrupt PNG)")
            arr = arr[:, :, [2, 1, 0, 3][: arr.shape[2]]]
        else:
            from PIL import Image

            with Image.open(path) as im:
                im.load()
                if im.mode in ("I;16", "I;16B", "I;16L"):
                    arr = np.asarray(im, dtype=np.uint16)
                elif im.mode in ("L", "RGB"):
                    arr = np.asarray(im)
                elif im.mode in ("LA", "RGBA", "P", "CMYK", "YCbCr"):
                    arr = np.asarray(im.convert("RGB" if im.mode != "LA" else "L"))
                elif im.mode == "I":
                    arr = np.asarray(im).astype(np.uint16)
                else:
                    raise ImageReadError(f"unsupported image mode {im.mode!r}")
    except ImageReadError:
        raise
    except Exception as exc:  # every decoder has its own exception types
        msg = str(exc).strip() or type(exc).__name__
        if "truncat" in msg.lower():
            msg = "the file is truncated"
        raise ImageReadError(f"cannot decode the image ({msg})") from exc
    return _check_dtype(_as_hwc(np.ascontiguousarray(arr)))


def probe_image(path: str | Path, *, raw: RawSettings | None = None, decode: bool = True) -> ImageInfo:
    """Shape, channels and dtype of an image.

    With ``decode=True`` (what validation uses) the image is fully decoded once, so truncated or
    corrupt files are found before any work starts; the pixels are dropped at once. With
    ``decode=False`` only the header is read (TIFF: and the strip/tile offsets checked against the
    file size).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if not decode and suffix in TIFF_SUFFIXES:
        import tifffile

        try:
            with tifffile.TiffFile(path) as tf:
                page = tf.pages[0]
                size = os.path.getsize(path)
                ends = [o + n for o, n in zip(page.dataoffsets, page.databytecounts)]
                if ends and max(ends) > size:
                    raise ImageReadError("cannot decode the image (the file is truncated)")
                shape = page.shape
                dtype = page.dtype
        except ImageReadError:
            raise
        except Exception as exc:
            raise ImageReadError(f"cannot decode the image ({exc})") from exc
        if len(shape) == 2:
            h, w, c = shape[0], shape[1], 1
        elif page.planarconfig == 1:  # contiguous
            h, w, c = shape[0], shape[1], min(shape[2], 3)
        else:
            h, w, c = shape[1], shape[2], min(shape[0], 3)
        return ImageInfo(int(h), int(w), int(c), np.dtype(dtype))
    arr = read_image(path, raw=raw)
    return ImageInfo(arr.shape[0], arr.shape[1], arr.shape[2], arr.dtype)


def image_header(path: str | Path) -> ImageInfo:
    """Size, channels and dtype from an image's header alone: no pixel is decoded.

    For limits checked before any decode (a small compressed file may claim a huge image): TIFF
    through tifffile's page tags, PNG and JPEG through PIL's lazy open (its own pixel limit off:
    the caller compares), raw through rawpy's opened file (its sizes; nothing unpacked). A raw
    file's developed dtype is ``uint16``.

    Raises
    ------
    ImageReadError
        When the file has no readable header of its format.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    try:
        if suffix in TIFF_SUFFIXES:
            import tifffile

            with tifffile.TiffFile(path) as tf:
                page = tf.pages[0]
                shape, dtype, planar = page.shape, np.dtype(page.dtype), page.planarconfig
            if len(shape) == 2:
                h, w, c = shape[0], shape[1], 1
            elif planar == 1:  # contiguous samples
                h, w, c = shape[-3], shape[-2], min(shape[-1], 3)
            else:
                h, w, c = shape[-2], shape[-1], min(shape[-3], 3)
            return ImageInfo(int(h), int(w), int(c), dtype)
        if suffix in RAW_SUFFIXES:
            import rawpy

            with rawpy.imread(str(path)) as raw:
                sizes = raw.sizes
            return ImageInfo(int(sizes.height), int(sizes.width), 3, np.dtype(np.uint16))
        from PIL import Image

        previous = Image.MAX_IMAGE_PIXELS
        Image.MAX_IMAGE_PIXELS = None  # only the header is read; the caller applies its own limit
        try:
            with Image.open(path) as im:
                w, h = im.size
                mode = im.mode
        finally:
            Image.MAX_IMAGE_PIXELS = previous
        channels = 1 if mode in ("L", "LA", "I", "I;16", "I;16B", "I;16L", "1") else 3
        dtype = np.uint16 if mode.startswith("I") or (suffix == ".png" and _is_16bit_colour_png(path)) else np.uint8
        return ImageInfo(int(h), int(w), channels, np.dtype(dtype))
    except Exception as exc:  # every decoder has its own exception types
        msg = str(exc).strip() or type(exc).__name__
        raise ImageReadError(f"cannot read the image header ({msg})") from exc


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
            import tifffile

            tifffile.imwrite(tmp, image, photometric="rgb" if image.ndim == 3 else "minisblack", compression="zlib")
        elif suffix in PIL_SUFFIXES:
            from PIL import Image

            if suffix != ".png" and image.dtype != np.uint8:
                raise ValueError(f"{path}: JPEG holds 8-bit images only; write a .tif or .png for {image.dtype}")
            if image.dtype == np.uint16 and image.ndim == 3:
                import cv2  # PIL cannot write 16-bit RGB PNG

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
