"""The images a light calibration reads: a capture folder with or without a ``.lp``, in linear values.

:func:`open_images` opens the folder; :func:`detection_stack` reads every image once, area-averaged
to about a megapixel, for the sphere search; :func:`sphere_crops` reads every image once more for
crops around the spheres. Both hand linear values (8-bit sRGB decoded) and the clipping level.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from pipeline.io.capture import CaptureMeta, CaptureSet, open_capture
from pipeline.lens import CameraModel, undistort, undistort_maps
from pipeline.lights import Sphere
from pipeline.luminance import srgb_to_linear

DETECT_PIXELS = 1_000_000
"""The images for sphere detection are area-averaged to about this many pixels."""


@dataclass
class ImageSource:
    """The images of a capture folder, with or without a ``.lp``: the capture reader
    (:class:`pipeline.io.capture.CaptureSet`), undistorted when a camera model is given.
    ``lights`` are the ``.lp``'s directions (None without one)."""

    capture: CaptureSet
    camera: CameraModel | None = None
    maps: tuple | None = None  # undistortion maps, made at the first read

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

    @property
    def lights(self) -> np.ndarray | None:
        return None if self.capture.lights is None else np.asarray(self.capture.lights, float)

    def read(self, i: int) -> np.ndarray:
        img = self.capture.read(i)
        if self.camera is not None:
            if self.maps is None:
                self.maps = undistort_maps(self.camera, self.shape)
            img = undistort(img, maps=self.maps)
        return img

    @property
    def encoding(self) -> str:
        return self.capture.encoding

    def linear(self, img: np.ndarray) -> np.ndarray:
        """An image (or crop) in linear values of full scale 1, float32."""
        full = float(np.iinfo(self.dtype).max) if np.issubdtype(self.dtype, np.integer) else 1.0
        x = img.astype(np.float32) / np.float32(full)
        return srgb_to_linear(x).astype(np.float32) if self.encoding == "srgb" else x

    def __len__(self) -> int:
        return len(self.capture)


def open_images(path: str | Path, *, camera: CameraModel | None = None) -> ImageSource:
    """The images of a folder: those of its ``.lp`` when it has one, else every image file (sorted)."""
    return ImageSource(open_capture(path, decode=False, require_lights=False), camera)


def exif_focal_length(path: Path, shape: tuple[int, int]) -> float | None:
    """Focal length in pixels from a photo's EXIF, or None.

    ``FocalLengthIn35mmFilm`` (mm on a 36 mm wide frame) scaled to the image's long side, else
    ``FocalLength`` with ``FocalPlaneXResolution`` (pixels per unit of ``FocalPlaneResolutionUnit``).
    """
    try:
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


def detection_stack(src: ImageSource, *, progress: Callable | None = None) -> tuple[np.ndarray, int]:
    """Every image's channel mean, linear, area-averaged by ``step`` to about :data:`DETECT_PIXELS`.

    Returns the ``(light, row, col)`` float32 stack and ``step``. Area averaging (not every
    ``step``-th pixel) keeps a highlight smaller than ``step`` visible.
    """
    h, w = src.shape
    step = max(1, int(np.ceil(np.sqrt(h * w / DETECT_PIXELS))))
    size = (max(1, w // step), max(1, h // step))
    stack = np.empty((len(src), size[1], size[0]), np.float32)
    for i in range(len(src)):
        img = src.linear(src.read(i)).mean(axis=2)
        stack[i] = img if step == 1 else cv2.resize(img[: size[1] * step, : size[0] * step], size,
                                                    interpolation=cv2.INTER_AREA)
        if progress:
            progress(0.5 * (i + 1) / len(src), "sphere search")
    return stack, step


def sphere_boxes(spheres: list[Sphere], shape: tuple[int, int]) -> list[tuple[int, int, int, int]]:
    """``(y0, y1, x0, x1)`` of a crop around each sphere (1.4 r and 4 px beyond its centre)."""
    h, w = shape
    boxes = []
    for s in spheres:
        m = 1.4 * s.r + 4
        boxes.append((max(0, int(s.cy - m)), min(h, int(np.ceil(s.cy + m)) + 1),
                      max(0, int(s.cx - m)), min(w, int(np.ceil(s.cx + m)) + 1)))
    return boxes


def sphere_crops(src: ImageSource, boxes, *, progress: Callable | None = None) -> list[np.ndarray]:
    """One read of every image: the ``(light, row, col, channel)`` float32 linear crop of each box."""
    crops: list[np.ndarray] = []
    for i in range(len(src)):
        img = src.read(i)
        if not crops:
            crops = [np.empty((len(src), y1 - y0, x1 - x0, img.shape[2]), np.float32) for y0, y1, x0, x1 in boxes]
        for k, (y0, y1, x0, x1) in enumerate(boxes):
            crops[k][i] = src.linear(img[y0:y1, x0:x1])
        if progress:
            progress(0.5 + 0.4 * (i + 1) / len(src), "sphere crops")
    return crops


def clip_level(crop: np.ndarray) -> float | None:
    """The level the sensor clipped at in a ``(light, row, col, channel)`` crop: its maximum, when
    one image has a plateau of at least 3 pixels there (a lone peak is not clipped)."""
    top = float(crop.max())
    plateau = (crop >= top).any(axis=-1).reshape(len(crop), -1).sum(axis=1)
    return top if top > 0 and int(plateau.max()) >= 3 else None
