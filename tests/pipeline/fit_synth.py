"""Small synthetic inputs shared by the FIT kernel tests (lights, Lambertian stacks, coefficients)."""

from __future__ import annotations

import numpy as np


def dome_lights(n: int = 48, *, min_elev: float = 15.0, max_elev: float = 75.0, seed: int = 0) -> np.ndarray:
    """``n`` unit light directions spread over a dome (rings of elevations, jittered azimuths)."""
    rng = np.random.default_rng(seed)
    rings = 4
    per = int(np.ceil(n / rings))
    out = []
    for r in range(rings):
        el = np.radians(min_elev + (max_elev - min_elev) * r / (rings - 1))
        az = np.linspace(0, 2 * np.pi, per, endpoint=False) + rng.uniform(0, 2 * np.pi / per) + r * 0.3
        out.append(np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.full(per, np.sin(el))], 1))
    return np.concatenate(out)[:n]


def random_normals(shape, *, tilt: float = 0.35, seed: int = 1) -> np.ndarray:
    """Unit normals (row, col, 3) tilted at most about ``tilt`` from the zenith."""
    rng = np.random.default_rng(seed)
    n = rng.normal(size=tuple(shape) + (3,)) * tilt
    n[..., 2] = 1.0
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def lambertian_stack(normals, albedo, lights, *, peak: float = 60000.0, dtype=np.uint16) -> np.ndarray:
    """(light, row, col, 3) images of a Lambertian surface (attached shadows clamp to 0)."""
    shade = np.einsum("nk,rck->nrc", lights, normals).clip(0)
    img = shade[..., None] * albedo[None] * peak
    if np.issubdtype(dtype, np.integer):
        return np.round(img).astype(dtype)
    return img.astype(dtype)
