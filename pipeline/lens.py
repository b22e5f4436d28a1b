"""Optional lens undistortion from OpenCV camera parameters (thesis §3.6.4), before anything else.

The model is OpenCV's (Brown-Conrady): a camera matrix ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``
and distortion coefficients ``(k1, k2, p1, p2[, k3[, k4, k5, k6]])``. Undistortion keeps ``K``
(same size, same focal length), so pixel positions of undistorted images keep their meaning.

A camera file is JSON, either in OpenCV's names::

    {"camera_matrix": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "dist_coeffs": [k1, k2, p1, p2, k3]}

or flat: ``{"fx": ..., "fy": ..., "cx": ..., "cy": ..., "k1": ..., "k2": ..., "p1": ..., "p2": ..., "k3": ...}``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.errors import ParameterError

_FLAT = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")


@dataclass(frozen=True)
class CameraModel:
    """OpenCV intrinsics: ``camera_matrix`` (3, 3) and ``dist_coeffs`` (4, 5 or 8,) float64."""

    camera_matrix: np.ndarray
    dist_coeffs: np.ndarray

    @property
    def focal_length(self) -> float:
        """Mean of fx and fy, pixels."""
        return float(0.5 * (self.camera_matrix[0, 0] + self.camera_matrix[1, 1]))

    @classmethod
    def from_dict(cls, data: dict, *, source: str = "camera parameters") -> "CameraModel":
        """Build from either JSON layout (see the module docstring); errors name ``source``."""
        if not isinstance(data, dict):
            raise ParameterError(f"{source}: expected a JSON object with camera_matrix and dist_coeffs")
        try:
            if "camera_matrix" in data:
                k = np.asarray(data["camera_matrix"], dtype=np.float64)
                dist = np.asarray(data.get("dist_coeffs", []), dtype=np.float64).ravel()
            else:
                missing = [key for key in ("fx", "fy", "cx", "cy") if key not in data]
                if missing:
                    raise ParameterError(
                        f"{source}: missing {', '.join(missing)}; give camera_matrix and dist_coeffs "
                        "or fx, fy, cx, cy, k1, k2, p1, p2, k3")
                k = np.array([[data["fx"], 0, data["cx"]], [0, data["fy"], data["cy"]], [0, 0, 1]], dtype=np.float64)
                n = 8 if any(key in data for key in _FLAT[5:]) else 5
                dist = np.array([float(data.get(key, 0.0)) for key in _FLAT[:n]])
        except (TypeError, ValueError) as exc:
            if isinstance(exc, ParameterError):
                raise
            raise ParameterError(f"{source}: camera parameters must be numbers ({exc})") from exc
        return cls.build(k, dist, source=source)

    @classmethod
    def build(cls, camera_matrix, dist_coeffs, *, source: str = "camera parameters") -> "CameraModel":
        k = np.asarray(camera_matrix, dtype=np.float64)
        dist = np.asarray(dist_coeffs, dtype=np.float64).ravel()
        if k.shape != (3, 3):
            raise ParameterError(f"{source}: camera_matrix must be 3x3, got shape {k.shape}")
        if dist.size not in (4, 5, 8):
            raise ParameterError(f"{source}: dist_coeffs must have 4, 5 or 8 numbers, got {dist.size}")
        if not (np.all(np.isfinite(k)) and np.all(np.isfinite(dist))):
            raise ParameterError(f"{source}: camera parameters must be finite numbers")
        if k[0, 0] <= 0 or k[1, 1] <= 0:
            raise ParameterError(f"{source}: focal lengths fx={k[0, 0]}, fy={k[1, 1]} must be positive (pixels)")
        return cls(k, dist)


def undistort_maps(camera: CameraModel, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Remap tables ``(map_x, map_y)``, each (row, col) float32, for images of ``shape = (H, W)``."""
    h, w = shape
    return cv2.initUndistortRectifyMap(
        camera.camera_matrix, camera.dist_coeffs, None, camera.camera_matrix, (int(w), int(h)), cv2.CV_32FC1)


def undistort(image: np.ndarray, camera: CameraModel | None = None, *, maps=None) -> np.ndarray:
    """Undistort one image (row, col[, channel]); same shape and dtype (bilinear, edges replicated).

    Pass ``maps`` from :func:`undistort_maps` to reuse the tables over a whole set.
    """
    image = np.asarray(image)
    if maps is None:
        if camera is None:
            raise ParameterError("undistort: give camera or maps")
        maps = undistort_maps(camera, image.shape[:2])
    out = cv2.remap(image, maps[0], maps[1], interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    if image.ndim == 3 and out.ndim == 2:
        out = out[:, :, None]
    return out


def undistort_points(points: np.ndarray, camera: CameraModel) -> np.ndarray:
    """Undistort pixel positions ``(N, 2)`` of ``(x, y) = (col, row)``; returns ``(N, 2)`` float64."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 1, 2)
    out = cv2.undistortPoints(pts, camera.camera_matrix, camera.dist_coeffs, P=camera.camera_matrix)
    return out.reshape(-1, 2)
