"""Synthetic mosaics for the stitching tests: a known big texture cut into tiles by known transforms."""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

from stitching.registration import similarity


def texture(shape=(400, 400), *, seed=0, sigma=2.0) -> np.ndarray:
    """A smooth random texture (float32, zero mean, unit std), like tesserae at a few pixels each."""
    rng = np.random.default_rng(seed)
    img = ndimage.gaussian_filter(rng.standard_normal(shape), sigma)
    return ((img - img.mean()) / img.std()).astype(np.float32)


def cut(big: np.ndarray, transform: np.ndarray, shape) -> np.ndarray:
    """Tile of ``shape`` whose pixel p shows ``big`` at mosaic pixel ``transform @ p`` (cubic)."""
    planes = big if big.ndim == 3 else big[None]
    out = [cv2.warpAffine(np.ascontiguousarray(p), np.asarray(transform, float)[:2], (shape[1], shape[0]),
                          flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REFLECT)
           for p in planes]
    out = np.stack(out).astype(np.float32)
    return out if big.ndim == 3 else out[0]


def grid_transforms(rows, cols, *, tile=(128, 128), step=(100, 100), jitter=0.0, angles=None, seed=1,
                    origin=(20.0, 20.0)):
    """True tile -> mosaic transforms for a grid of tiles, with sub-pixel jitter and optional rotations.

    A rotated tile keeps its centre where the unrotated tile's centre would be.
    """
    rng = np.random.default_rng(seed)
    out = []
    h, w = tile
    for r in range(rows):
        for c in range(cols):
            k = r * cols + c
            angle = 0.0 if angles is None else float(angles[k])
            cx = origin[0] + c * step[1] + (w - 1) / 2 + rng.uniform(-jitter, jitter)
            cy = origin[1] + r * step[0] + (h - 1) / 2 + rng.uniform(-jitter, jitter)
            rot = similarity(angle=angle)
            centre = rot[:2, :2] @ np.array([(w - 1) / 2, (h - 1) / 2])
            rot[:2, 2] = np.array([cx, cy]) - centre
            out.append(rot)
    return out


def position_error(found: dict, truth: list, shape) -> tuple[float, float]:
    """Largest corner displacement (px) and rotation difference (deg) of found vs true transforms,
    after expressing both relative to the first placed tile."""
    from stitching.registration import transform_angle

    keys = sorted(found)
    k0 = keys[0]
    h, w = shape
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], float).T
    align = truth[k0] @ np.linalg.inv(found[k0])
    worst_px, worst_deg = 0.0, 0.0
    for k in keys:
        f = align @ found[k]
        d = np.hypot(*((f @ corners)[:2] - (truth[k] @ corners)[:2])).max()
        a = abs((transform_angle(f) - transform_angle(truth[k]) + 180) % 360 - 180)
        worst_px, worst_deg = max(worst_px, d), max(worst_deg, a)
    return float(worst_px), float(worst_deg)
