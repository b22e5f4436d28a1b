"""Synthetic fitted tiles (PTM results) cut from a known mosaic, for the stitch tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.bases import get_basis
from pipeline.io.result import write_result
from stitching.harmonise import relight_luminance, rotate_coefficients, rotate_normals

from .synth import cut, texture

TERMS = list(get_basis("ptm").terms)


def truth_layers(shape=(330, 330), seed=11):
    """Mosaic truth: PTM coefficients (6, Y, X) of L(l) in input units, rgb, normals, a textured albedo."""
    albedo = 0.55 + 0.12 * texture(shape, seed=seed, sigma=3.0)
    tilt_u = 0.25 * texture(shape, seed=seed + 1, sigma=12.0)
    tilt_v = 0.25 * texture(shape, seed=seed + 2, sigma=12.0)
    coef = np.zeros((6,) + shape, np.float32)
    # L = albedo * (0.9 - 0.35 lu^2 - 0.15 lv^2 + 0.1 lu lv + tilt_u lu + tilt_v lv): unequal
    # quadratic terms, a cross term and linear terms, so a rotation of the light frame matters
    coef[0], coef[1], coef[2] = -0.35 * albedo, -0.15 * albedo, 0.1 * albedo
    coef[3], coef[4], coef[5] = tilt_u * albedo, tilt_v * albedo, 0.9 * albedo
    n = np.stack([tilt_u, tilt_v, np.ones(shape, np.float32)])
    n /= np.linalg.norm(n, axis=0, keepdims=True)
    rgb = np.stack([1.1 + 0 * albedo, 0.95 + 0.05 * texture(shape, seed=seed + 3, sigma=3.0), 0 * albedo])
    rgb[2] = 3.0 - rgb[0] - rgb[1]
    return {"coefficients": coef, "normals": n.astype(np.float32), "rgb": rgb.astype(np.float32)}


def tile_layers(truth, transform, shape, *, angle, exposure, scale):
    """The layers a fit of one tile would give: cut by ``transform`` (tile -> mosaic), light frame
    turned by ``angle`` (the tile's rotation in the mosaic), exposure, own luminance scale."""
    coef = cut(truth["coefficients"], transform, shape)
    coef = rotate_coefficients(coef, -angle, "ptm") * (exposure / scale)  # into the tile's light frame
    normals = rotate_normals(cut(truth["normals"], transform, shape), -angle)
    normals /= np.linalg.norm(normals, axis=0, keepdims=True)
    rgb = cut(truth["rgb"], transform, shape)
    mean = relight_luminance(coef, [[0, 0, 1.0]], "ptm")[0].astype(np.float32)
    layers = {"coefficients": coef.astype(np.float32), "rgb": rgb, "normals": normals.astype(np.float32),
              "mean": mean, "g2": np.full(shape, 1e-3, np.float32) * exposure / scale,
              "flags": np.zeros(shape, np.uint16), "classes": (mean > np.median(mean)).astype(np.uint8)}
    return layers


def write_tiles(tmp: Path, truth, transforms, shape, *, angles, exposures, scales):
    paths = []
    for k, (t, a, e, s) in enumerate(zip(transforms, angles, exposures, scales)):
        layers = tile_layers(truth, t, shape, angle=a, exposure=e, scale=s)
        attrs = {"basis": "ptm", "terms": TERMS, "luminance_scale": float(s), "flag_bits": {"shadow": 0, "saturated": 1},
                 "lights": [[0, 0, 1.0]], "encoding": "linear", "bit_depth": 16}
        paths.append(write_result(tmp / f"t{k}.zarr", layers, attrs, chunk=64))
    return paths
