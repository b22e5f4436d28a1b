"""Surface normals: from the PTM maximum (eq. 2.36-2.38) and by photometric stereo.

``ptm_normals``
    Where ``dL/dlu = dL/dlv = 0``::

        lu0 = (p2 p4 - 2 p1 p3) / (4 p0 p1 - p2^2)
        lv0 = (p2 p3 - 2 p0 p4) / (4 p0 p1 - p2^2)
        N = (lu0, lv0, sqrt(1 - lu0^2 - lv0^2))

    Guard: the stationary point must be a maximum (``p0 < 0`` and ``4 p0 p1 - p2^2 > 0``, the
    Hessian negative definite), the denominator must not vanish (``4 p0 p1 - p2^2 >
    1e-6 (p0^2 + p1^2 + p2^2)``), the quadratic terms must not be at rounding level
    (``|(p0, p1, p2)| > 1e-4 (|p3| + |p4| + |p5|)``) and ``lu0^2 + lv0^2 <= 1``. Elsewhere the fallback is the
    Lambertian reading of the linear terms, ``N ~ (p3, p4, p5)`` (for ``L = rho N . l`` the PTM's
    gradient at the zenith is ``rho (Nx, Ny)`` and its value there ``rho Nz``), and
    ``(0, 0, 1)`` if that is not in the upper hemisphere; those pixels are reported.

``ps_normals`` (the default ``normals`` layer)
    Lambertian photometric stereo: ``L_i = b . l_i``, ``b = rho N``, least squares over the valid
    (unshadowed, unsaturated) samples with any solver of :mod:`pipeline.solvers` (``lts`` makes it
    robust to highlights), then once more without the samples the first fit puts in attached
    shadow (``b . l_i <= 0``). ``N = b / |b|``; fallback ``(0, 0, 1)`` where ``|b|`` vanishes or
    ``N_z <= 0``.
"""

from __future__ import annotations

import numpy as np

from pipeline.solvers import Conditioning, LTSOptions, solve

__all__ = ["ps_normals", "ptm_normals", "renormalise"]


def ptm_normals(coef: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normals at the maximum of a PTM.

    Parameters
    ----------
    coef : (pixel, 6) ndarray
        PTM coefficients ``p0..p5`` (term order of the ``ptm`` basis).

    Returns
    -------
    normals : (pixel, 3) ndarray
        Unit vectors.
    fallback : (pixel,) bool ndarray
        The maximum was not usable (see the module docstring).
    """
    p0, p1, p2, p3, p4, p5 = (coef[:, i] for i in range(6))
    den = 4.0 * p0 * p1 - p2 * p2
    mag = p0 * p0 + p1 * p1 + p2 * p2
    # quadratic terms at noise level against the linear and constant ones mean a flat pixel:
    # the stationary point is then a ratio of rounding errors (hard case ``flat``)
    lin_mag = np.abs(p3) + np.abs(p4) + np.abs(p5)
    ok = (p0 < 0) & (den > 1e-6 * mag) & (mag > (1e-4 * lin_mag) ** 2) & (mag > 0)
    safe = np.where(ok, den, 1.0)
    lu0 = np.where(ok, (p2 * p4 - 2.0 * p1 * p3) / safe, 0.0)
    lv0 = np.where(ok, (p2 * p3 - 2.0 * p0 * p4) / safe, 0.0)
    r2 = lu0 * lu0 + lv0 * lv0
    ok &= r2 <= 1.0
    n = np.stack([lu0, lv0, np.sqrt(np.maximum(1.0 - r2, 0.0))], axis=1)
    lin = np.stack([p3, p4, p5], axis=1)
    ln = np.linalg.norm(lin, axis=1)
    lin_ok = (p5 > 0) & (ln > 0)
    lin = np.where(lin_ok[:, None], lin / np.where(lin_ok, ln, 1.0)[:, None], 0.0)
    up = np.zeros_like(n)
    up[:, 2] = 1.0
    fb = np.where(lin_ok[:, None], lin, up)
    n = np.where(ok[:, None], n, fb)
    return n.astype(coef.dtype, copy=False), ~ok


def ps_normals(
    values: np.ndarray,
    lights: np.ndarray,
    *,
    valid: np.ndarray | None = None,
    solver: str = "qr",
    conditioning: Conditioning | None = None,
    lts: LTSOptions | None = None,
    dtype=np.float64,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lambertian photometric-stereo normals.

    .. math:: \\hat b = \\arg\\min_b \\sum_{i \\in V} (b \\cdot l_i - L_i)^2,
              \\quad N = b / |b|, \\quad \\rho = |b|

    Parameters
    ----------
    values : (pixel, light) ndarray
        Linear luminance (any scale).
    lights : (light, 3) or (pixel, light, 3) ndarray
        Unit light directions (shared, or per pixel for near lights).
    valid : (pixel, light) bool ndarray, optional
        Samples to use (unshadowed, unsaturated). None: all.
    solver, conditioning, lts, dtype
        As :func:`pipeline.solvers.solve`. ``conditioning.centre`` has no effect (no constant).

    Returns
    -------
    normals : (pixel, 3) ndarray
    albedo : (pixel,) ndarray
        ``|b|`` in the units of ``values``.
    fallback : (pixel,) bool ndarray
    """
    P, N = values.shape
    if valid is None:
        valid = np.ones((P, N), dtype=bool)
    valid = np.asarray(valid, dtype=bool)
    few = valid.sum(axis=1) < 3
    w = np.where(few[:, None], True, valid)
    res = solve(lights, values, weights=w, solver=solver, conditioning=conditioning, constant=None,
                dtype=dtype, lts=lts)
    b = res.coef
    # drop the samples the first fit puts in attached shadow and fit again where that changes
    if lights.ndim == 2:
        shade = b @ lights.T.astype(b.dtype)
    else:
        shade = np.einsum("pnk,pk->pn", lights.astype(b.dtype), b)
    w2 = w & (shade > 0)
    redo = np.any(w2 != w, axis=1) & (w2.sum(axis=1) >= 3)
    if np.any(redo):
        Lr = lights if lights.ndim == 2 else lights[redo]
        r2 = solve(Lr, values[redo], weights=w2[redo], solver=solver, conditioning=conditioning,
                   constant=None, dtype=dtype, lts=lts)
        b[redo] = r2.coef
    rho = np.linalg.norm(b, axis=1)
    ok = np.isfinite(rho) & (rho > 0) & (b[:, 2] > 0)
    n = np.where(ok[:, None], b / np.where(ok, rho, 1.0)[:, None], 0.0)
    n[~ok, 2] = 1.0
    rho = np.where(ok, rho, 0.0)
    # fewer than 3 valid samples: fitted on all samples, kept, but reported
    return n, rho, ~ok | few


def renormalise(block: np.ndarray) -> np.ndarray:
    """Unit normals (3, row, col) float32 from a blend or mean of normals; (0, 0, 1) where the
    vectors cancel (length below 1e-6)."""
    norm = np.sqrt((block.astype(np.float64) ** 2).sum(axis=0))
    out = np.where(norm > 1e-6, block / np.where(norm > 1e-6, norm, 1.0), 0.0)
    out[2] = np.where(norm > 1e-6, out[2], 1.0)
    return out.astype(np.float32)
