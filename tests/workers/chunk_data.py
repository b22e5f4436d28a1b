"""Synthetic capture sets and a 2-process dask cluster for the chunked ingest / fit tests (CHUNK).

The images are a Lambertian relief with a coloured albedo and a little noise, written as 16-bit
(or 8-bit) RGB TIFFs: nothing the tests compare depends on what the surface looks like, only on
the chunked path giving the in-memory answer for the same pixels.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np


def lights(n: int = 12) -> np.ndarray:
    """``n`` unit light directions over a hemisphere (elevations 20..70 degrees)."""
    az = np.linspace(0, 2 * np.pi, n, endpoint=False)
    el = np.deg2rad(np.linspace(20, 70, n))
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)


def images(height: int, width: int, l: np.ndarray, *, dtype=np.uint16, seed: int = 0) -> np.ndarray:
    """``(light, row, col, 3)`` images of a smooth relief lit by ``l``."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width] / max(height, width)
    gx = 0.6 * np.cos(9 * xx) * np.sin(7 * yy)
    gy = 0.6 * np.sin(5 * xx + 3 * yy)
    nrm = np.stack([-gx, gy, np.ones_like(gx)], -1)
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    albedo = 0.45 + 0.35 * np.stack([np.sin(11 * xx), np.cos(6 * yy), np.sin(4 * (xx + yy))], -1)
    top = np.iinfo(dtype).max
    out = []
    for light in l:
        shade = np.clip(nrm @ light, 0, None)[..., None]
        img = albedo * (0.05 + shade) * 0.8 * top + rng.normal(0, top * 0.003, (height, width, 3))
        out.append(np.clip(img, 0, top).astype(dtype))
    return np.stack(out)


def write_set(path: Path, height: int = 61, width: int = 47, n: int = 12, *, dtype=np.uint16,
              compressed: bool = True, seed: int = 0) -> tuple[Path, np.ndarray, np.ndarray]:
    """A capture folder; returns (path, images (light, row, col, 3), lights (light, 3))."""
    l = lights(n)
    imgs = images(height, width, l, dtype=dtype, seed=seed)
    if compressed:
        from pipeline.io.capture import write_capture

        write_capture(path, list(imgs), l)
    else:
        import tifffile

        from pipeline.io.lp import write_lp

        path.mkdir(parents=True)
        names = [f"img{i:02d}.tif" for i in range(n)]
        for name, img in zip(names, imgs):
            tifffile.imwrite(path / name, img, photometric="rgb")
        write_lp(path / "lights.lp", names, l)
    return path, imgs, l


@contextlib.contextmanager
def local_cluster(n_workers: int = 2):
    """A LocalCluster of ``n_workers`` worker processes (one thread each); yields it."""
    import logging

    from distributed import LocalCluster

    cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=":0",
                           silence_logs=logging.ERROR, memory_limit="2GiB")
    try:
        yield cluster
    finally:
        cluster.close()
