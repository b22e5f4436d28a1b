"""The scale benchmark's synthetic capture set and its plain in-memory numpy reference.

``python -m workers.bench.scale_reference reference DIR`` runs :func:`reference` in its own process (and
``machinery DIR OUT CHUNK`` the chunked fit with the reference's arithmetic), so that each is
measured as a whole command.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import tifffile

from pipeline.bases import design_matrix
from pipeline.io.lp import read_lp, write_lp
from pipeline.luminance import mean_channel
from pipeline.io.atomic import atomic_dir


def make_set(path: Path, size: int, n_lights: int = 48, seed: int = 5) -> Path:
    """Write ``n_lights`` uncompressed 16-bit RGB TIFFs of ``size x size`` and a ``.lp``."""
    done = path / "lights.lp"
    if done.exists() and len(list(path.glob("*.tif"))) == n_lights:
        return path
    with atomic_dir(path) as tmp:
        rng = np.random.default_rng(seed)
        # lights: a hemisphere of elevations 15..75 degrees
        az = np.linspace(0, 2 * np.pi, n_lights, endpoint=False)
        el = np.deg2rad(np.linspace(15, 75, n_lights))
        lights = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
        yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / np.float32(size)
        hgt = 0.04 * (np.sin(17 * xx) * np.cos(13 * yy) + np.sin(40 * xx * yy))
        gy, gx = np.gradient(hgt * size / 8)
        normals = np.stack([-gx, gy, np.ones_like(gx)], axis=-1).astype(np.float32)
        normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
        albedo = (0.5 + 0.3 * np.stack([np.sin(9 * xx), np.cos(7 * yy), np.sin(5 * (xx + yy))], -1)).astype(np.float32)
        names = []
        for i, light in enumerate(lights):
            shade = np.clip(normals @ light.astype(np.float32), 0, None)
            img = albedo * shade[..., None] * np.float32(50000)
            img += rng.normal(0, 200, size=img.shape).astype(np.float32)
            name = f"img{i:03d}.tif"
            tifffile.imwrite(tmp / name, np.clip(img, 0, 65535).astype(np.uint16), photometric="rgb")
            names.append(name)
        write_lp(tmp / "lights.lp", names, lights)
    return path



def tiff_read_time(files: list[Path]) -> float:
    """Seconds to decode every TIFF into memory one after the other (warm page cache)."""
    t0 = time.perf_counter()
    for f in files:
        tifffile.imread(f)
    return time.perf_counter() - t0




def reference(capture: Path) -> dict:
    """Read all images, luminance, one pseudo-inverse product (PTM), G2; all in memory.

    Returns the timings of its steps and a checksum of G2 (so the work cannot be skipped).
    """
    t0 = time.perf_counter()
    lp = read_lp(capture / "lights.lp")
    files = [capture / n for n in lp.names]
    with tifffile.TiffFile(files[0]) as tf:
        shape, dtype = tf.pages[0].shape, tf.pages[0].dtype
    n = len(files)
    stack = np.empty((n,) + tuple(shape), dtype=dtype)
    for i, f in enumerate(files):
        tifffile.imread(f, out=stack[i])  # decoded straight into the stack (no per-image array to copy)
    t_read = time.perf_counter()
    m = mean_channel(stack, dtype=np.float32).reshape(n, -1)  # (N, P), channel planes summed
    del stack
    m /= m.max()
    a = design_matrix(lp.lights, "ptm")
    pinv = np.linalg.pinv(a).astype(np.float32)
    t_lum = time.perf_counter()
    coef = pinv @ m  # (6, P)
    t_fit = time.perf_counter()
    resid = a.astype(np.float32) @ coef
    resid -= m
    resid *= resid
    g2 = resid.mean(axis=0)
    t_g2 = time.perf_counter()
    return {"read": t_read - t0, "luminance": t_lum - t_read, "pinv_product": t_fit - t_lum, "g2": t_g2 - t_fit,
            "total": t_g2 - t0, "g2_sum": float(g2.sum())}


def reference_kernel(stack, lights, *, scale, options=None):
    """The reference's arithmetic as a block kernel (luminance, one pseudo-inverse product, G2),
    for measuring the chunked machinery with the same work as the reference."""
    n, r, c, _ = stack.shape
    m = mean_channel(stack, dtype=np.float32).reshape(n, r * c)
    m /= np.float32(scale)
    a = design_matrix(lights, "ptm")
    coef = np.linalg.pinv(a).astype(np.float32) @ m
    resid = a.astype(np.float32) @ coef
    resid -= m
    resid *= resid
    return {"coefficients": coef.reshape(6, r, c), "g2": resid.mean(axis=0).reshape(r, c),
            "mean": m.mean(axis=0).reshape(r, c), "flags": np.zeros((r, c), np.uint16)}


def machinery(capture: Path, out: Path, chunk: int) -> dict:
    """``run_fit`` (local cluster, scale pass, blockwise map, aligned writes, classes) with
    :func:`reference_kernel`: the chunked path doing the reference's work."""
    from workers.fit.run import run_fit  # lazy: workers.fit.run, loaded when machinery() runs

    shutil.rmtree(out, ignore_errors=True)
    run_fit(capture, out, chunk=chunk, kernel=reference_kernel, overwrite=True)
    return {"ok": True}


if __name__ == "__main__":  # measured in their own processes: python -m workers.bench.scale_reference reference DIR
    if len(sys.argv) == 3 and sys.argv[1] == "reference":
        print(json.dumps(reference(Path(sys.argv[2]))))
    elif len(sys.argv) == 5 and sys.argv[1] == "machinery":
        print(json.dumps(machinery(Path(sys.argv[2]), Path(sys.argv[3]), int(sys.argv[4]))))
    else:
        sys.exit("usage: python -m workers.bench.scale_reference reference CAPTURE_DIR | machinery CAPTURE_DIR OUT CHUNK")
