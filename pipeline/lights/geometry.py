"""Vectors and images shared by the light-calibration kernels: units, the mirror law, angles.

Frame (``docs/ARCHITECTURE.md``): x right, y up (image rows go down), z towards the camera, viewer
``V = (0, 0, 1)`` for the orthographic model.
"""

from __future__ import annotations

import numpy as np

from pipeline.errors import ParameterError

VIEWER = np.array([0.0, 0.0, 1.0])
"""The viewer direction of the orthographic model."""


def unit(v: np.ndarray) -> np.ndarray:
    """``v / |v|`` over the last axis (zero vectors stay zero)."""
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def grey(image: np.ndarray) -> np.ndarray:
    """(row, col) or (row, col, channel) -> (row, col) float64 channel mean."""
    image = np.asarray(image)
    if image.ndim == 3:
        return image.astype(np.float64).mean(axis=2)
    if image.ndim == 2:
        return image.astype(np.float64)
    raise ParameterError(f"image: expected an array (row, col) or (row, col, channel), got shape {image.shape}")


def saturation_level(image: np.ndarray, saturation: float | None) -> float | None:
    """The clipping level: ``saturation`` when given, else the dtype's maximum (none for floats)."""
    if saturation is not None:
        return float(saturation)
    if np.issubdtype(np.asarray(image).dtype, np.integer):
        return float(np.iinfo(np.asarray(image).dtype).max)
    return None


def reflect(n: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Mirror ``v`` about ``n``: ``l = 2 (n . v) n - v`` (works on (..., 3) arrays)."""
    n = np.asarray(n, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    return unit(2.0 * np.sum(n * v, axis=-1, keepdims=True) * n - v)


def clamp_to_horizon(light: np.ndarray) -> tuple[np.ndarray, float]:
    """A light direction raised to the horizon (``lw >= 0``) and how far below it was, in degrees."""
    below = float(np.degrees(np.arcsin(np.clip(-light[2], 0.0, 1.0))))
    if light[2] >= 0:
        return light, 0.0
    raised = np.array([light[0], light[1], 0.0])
    if not np.any(raised):
        raised = np.array([1.0, 0.0, 0.0])
    return unit(raised), below


def angular_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in degrees between unit vectors ``a`` and ``b`` ((..., 3) arrays)."""
    a, b = unit(np.asarray(a, float)), unit(np.asarray(b, float))
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))
