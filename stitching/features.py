"""Feature matching for tiles registered without a hint: SIFT key points of the registration
layers, Lowe's ratio test, and a similarity transform (rotation, uniform scale, translation) by
RANSAC, refined by least squares on the inliers (closed form, Umeyama without reflection).

The transform maps pixel coordinates ``(col, row, 1)`` of the moving tile into the reference tile's,
as every transform of :mod:`stitching.registration`.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["sift_features", "sift_transform"]


def _to_uint8(layer: np.ndarray) -> np.ndarray:
    lo, hi = np.percentile(layer, [0.5, 99.5])
    if hi <= lo:
        return np.zeros(layer.shape, np.uint8)
    return np.clip((layer - lo) / (hi - lo) * 255.0, 0, 255).astype(np.uint8)


def sift_features(layer: np.ndarray, *, nfeatures: int = 4000):
    """SIFT key points and descriptors of a registration layer: (points (n, 2) float32, descriptors)."""
    sift = cv2.SIFT_create(nfeatures=nfeatures)
    kps, desc = sift.detectAndCompute(_to_uint8(layer), None)
    pts = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
    return pts, desc


def sift_transform(ref_feat, mov_feat, *, ratio: float = 0.75, reproj: float = 2.0, min_inliers: int = 8):
    """Similarity (moving -> reference) from SIFT matches by RANSAC; ``(None, n_inliers)`` if none."""
    pr, dr = ref_feat
    pm, dm = mov_feat
    if dr is None or dm is None or len(pr) < min_inliers or len(pm) < min_inliers:
        return None, 0
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    knn = matcher.knnMatch(dm, dr, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    if len(good) < min_inliers:
        return None, len(good)
    src = np.float32([pm[m.queryIdx] for m in good])
    dst = np.float32([pr[m.trainIdx] for m in good])
    model, inl = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC, ransacReprojThreshold=reproj,
                                             maxIters=4000, confidence=0.999, refineIters=20)
    if model is None or inl is None:
        return None, 0
    n_in = int(inl.sum())
    if n_in < min_inliers:
        return None, n_in
    # least-squares similarity on the inliers (closed form, Umeyama without reflection)
    mask = inl.ravel().astype(bool)
    model = _similarity_lsq(src[mask].astype(float), dst[mask].astype(float))
    return model, n_in


def _similarity_lsq(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Least-squares similarity mapping ``src`` (n, 2) onto ``dst`` (n, 2): x' = a x + b y + tx, y' = -b x + a y + ty."""
    x, y = src[:, 0], src[:, 1]
    n = len(x)
    a_mat = np.zeros((2 * n, 4))
    a_mat[0::2] = np.column_stack([x, y, np.ones(n), np.zeros(n)])
    a_mat[1::2] = np.column_stack([y, -x, np.zeros(n), np.ones(n)])
    rhs = dst.reshape(-1)
    (a, b, tx, ty), *_ = np.linalg.lstsq(a_mat, rhs, rcond=None)
    return np.array([[a, b, tx], [-b, a, ty], [0.0, 0.0, 1.0]])
