"""Seam measurements on a stitched result against the truth (shared by the stitch tests)."""

from __future__ import annotations

import numpy as np
from scipy import ndimage


def coverage(res) -> np.ndarray:
    """(n_tiles, Y, X) bool: which tiles cover each mosaic pixel (from the recovered transforms)."""
    gy, gx = np.mgrid[:res.height, :res.width].astype(float)
    masks = []
    for t in res.attrs["stitch"]["tiles"]:
        if not t["placed"]:
            masks.append(np.zeros(gx.shape, bool))
            continue
        inv = np.linalg.inv(np.array(t["transform"]))
        x = inv[0, 0] * gx + inv[0, 1] * gy + inv[0, 2]
        y = inv[1, 0] * gx + inv[1, 1] * gy + inv[1, 2]
        masks.append((x >= 0) & (x <= t["width"] - 1) & (y >= 0) & (y <= t["height"] - 1))
    return np.array(masks)


def seam_steps(res, ratio: np.ndarray, *, strip: int = 6, min_pixels: int = 50) -> np.ndarray:
    """Relative step of ``ratio`` (stitched / truth, (Y, X)) across the seam of each accepted pair.

    Strips ``strip`` px wide on either side of the pair's overlap band, each covered by one tile
    only, are compared (medians): a gain or scale error between the tiles shows as a step whether
    the blend is feathered or not. Pairs without such strips (diagonal neighbours) are skipped.
    """
    cov = coverage(res)
    alone = cov.sum(axis=0) == 1
    steps = []
    for p in res.attrs["stitch"]["pairs"]:
        if not p["accepted"]:
            continue
        i, j = p["i"], p["j"]
        near_j = ndimage.distance_transform_edt(~cov[j]) <= strip
        near_i = ndimage.distance_transform_edt(~cov[i]) <= strip
        a = alone & cov[i] & near_j
        b = alone & cov[j] & near_i
        if a.sum() < min_pixels or b.sum() < min_pixels:
            continue
        steps.append(abs(np.median(ratio[a]) - np.median(ratio[b])) / np.median(ratio[cov[i] | cov[j]]))
    return np.array(steps)


def mosaic_to_truth(res, truth_affines: list[np.ndarray]) -> np.ndarray:
    """(3, 3) map from mosaic pixels to the truth's pixels, through the first placed tile."""
    tiles = res.attrs["stitch"]["tiles"]
    k = next(n for n, t in enumerate(tiles) if t["placed"])
    return truth_affines[k] @ np.linalg.inv(np.array(tiles[k]["transform"]))
