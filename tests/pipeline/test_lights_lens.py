"""Lens undistortion (pipeline/lens.py) against the simulator's radial distortion."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import ParameterError
from pipeline.lens import CameraModel, undistort, undistort_points
from pipeline.simulate import load_scene, render


def _camera(shape, k1, k2):
    h, w = shape
    half_diag = float(np.hypot((w - 1) / 2, (h - 1) / 2))  # the simulator normalises r by it
    return CameraModel.from_dict({"fx": half_diag, "fy": half_diag, "cx": (w - 1) / 2, "cy": (h - 1) / 2,
                                  "k1": k1, "k2": k2, "p1": 0.0, "p2": 0.0, "k3": 0.0})


def test_undistort_recovers_the_undistorted_render():
    base = {"size": [128, 160], "surface": {"tessera_size": 24.0}, "lights": {"kind": "list",
            "directions": [[0.3, 0.2, 0.93]]}}
    plain = render(load_scene("mosaic", base)).images[0].astype(np.float64)
    bent = render(load_scene("mosaic", {**base, "effects": {"distortion": {"k1": 0.08, "k2": 0.02}}})).images[0]
    fixed = undistort(bent, _camera(plain.shape[:2], 0.08, 0.02))
    assert fixed.shape == bent.shape and fixed.dtype == bent.dtype
    fixed = fixed.astype(np.float64)
    inner = (slice(12, -12), slice(12, -12))  # the replicated border differs; compare inside
    before = np.sqrt(np.mean((bent.astype(np.float64) - plain)[inner] ** 2))
    after = np.sqrt(np.mean((fixed - plain)[inner] ** 2))
    print(f"rms vs undistorted render: distorted {before:.0f} DN, undistorted {after:.0f} DN")
    # two resamplings (the simulator's bicubic, ours bilinear) of sharp tessera edges remain;
    # the geometric error (up to ~3 px in the corners) is gone
    assert after < 0.35 * before


def test_undistort_points_inverts_the_model():
    cam = _camera((100, 200), 0.1, 0.0)
    f, cx, cy = cam.camera_matrix[0, 0], cam.camera_matrix[0, 2], cam.camera_matrix[1, 2]
    xu = np.array([[10.0, 5.0], [190.0, 95.0], [100.0, 50.0]])
    n = (xu - [cx, cy]) / f
    r2 = (n**2).sum(axis=1, keepdims=True)
    xd = n * (1 + 0.1 * r2) * f + [cx, cy]
    np.testing.assert_allclose(undistort_points(xd, cam), xu, atol=1e-3)  # iterative inverse: 1e-3 px


def test_camera_parameters_checked():
    with pytest.raises(ParameterError, match=r"camera.json: missing fy, cy; give camera_matrix and dist_coeffs"):
        CameraModel.from_dict({"fx": 1.0, "cx": 2.0}, source="camera.json")
    with pytest.raises(ParameterError, match=r"cam: dist_coeffs must have 4, 5 or 8 numbers, got 3"):
        CameraModel.from_dict({"camera_matrix": np.eye(3).tolist(), "dist_coeffs": [0, 0, 0]}, source="cam")
    with pytest.raises(ParameterError, match=r"cam: focal lengths fx=-1.0, fy=1.0 must be positive"):
        CameraModel.from_dict({"camera_matrix": [[-1, 0, 0], [0, 1, 0], [0, 0, 1]], "dist_coeffs": [0] * 5}, source="cam")
