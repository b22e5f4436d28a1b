r"""Near lights (free-hand work, the light 2-3 m from a 3.5 m wall): positions, per-pixel fields.

With two or more spheres the reflected rays of one light meet at its position (least-squares
intersection, :func:`triangulate`); with one sphere and a known distance the position is on the
reflected ray at that distance (:func:`position_from_distance`). :func:`near_light_field` then
gives the per-pixel direction and the inverse-square falloff (and cos^4 vignetting) for any block.

Positions follow ``docs/ARCHITECTURE.md``: surface plane z = 0, pixel units, origin at the image
centre, ``X = col - (W - 1) / 2``, ``Y = (H - 1) / 2 - row``, ``Z`` the height above the surface.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.errors import CalibrationError, ParameterError
from pipeline.lights.directions import SphereLights
from pipeline.lights.geometry import unit
from pipeline.lights.spheres import Sphere


def sphere_centre_3d(sphere: Sphere, shape: tuple[int, int]) -> np.ndarray:
    """The sphere's centre in the surface frame (pixel units, origin at the image centre)."""
    h, w = shape
    return np.array([sphere.cx - (w - 1) / 2.0, (h - 1) / 2.0 - sphere.cy, sphere.centre_height])


def triangulate(
    origins: np.ndarray,
    directions: np.ndarray,
    *,
    weights: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares intersection of rays, for every light.

    .. math::

        \\hat{P} = \\arg\\min_P \\sum_s w_s \\lVert (I - d_s d_s^T)(P - o_s) \\rVert^2
        = \\Big(\\sum_s w_s (I - d_s d_s^T)\\Big)^{-1} \\sum_s w_s (I - d_s d_s^T) o_s

    Parameters
    ----------
    origins : (sphere, light, 3) array
        Where each reflected ray leaves its sphere (the highlight point).
    directions : (sphere, light, 3) array
        Unit ray directions (the light directions measured on each sphere).
    weights : (sphere, light) array, optional
        Per-ray weights (:meth:`SphereLights.weights`, inverse squared uncertainties); 0 leaves a ray out.

    Returns
    -------
    positions : (light, 3) float64
    residual : (light,) float64
        RMS distance of the position from the rays, pixels.

    Raises
    ------
    CalibrationError
        When a light has fewer than two usable rays, or its rays are (nearly) parallel.
    """
    o = np.asarray(origins, float)
    d = unit(np.asarray(directions, float))
    if o.shape != d.shape or o.ndim != 3 or o.shape[-1] != 3:
        raise ParameterError(f"origins {o.shape} and directions {d.shape}: both must be (sphere, light, 3)")
    s, n, _ = o.shape
    wts = np.ones((s, n)) if weights is None else np.asarray(weights, float)
    eye = np.eye(3)
    proj = eye[None, None] - d[..., :, None] * d[..., None, :]  # (s, n, 3, 3)
    a = np.einsum("sn,snij->nij", wts, proj)
    b = np.einsum("sn,snij,snj->ni", wts, proj, o)
    positions = np.zeros((n, 3))
    for i in range(n):
        usable = int((wts[:, i] > 0).sum())
        cond = np.linalg.cond(a[i]) if usable >= 2 else np.inf
        if usable < 2 or not np.isfinite(cond) or cond > 1e8:
            raise CalibrationError(
                f"light {i}: cannot triangulate its position ({usable} usable sphere rays"
                + (", nearly parallel" if usable >= 2 else "")
                + "); use two spheres further apart, or one sphere with sphere_distance"
            )
        positions[i] = np.linalg.solve(a[i], b[i])
    diff = positions[None] - o
    perp = diff - np.sum(diff * d, axis=-1, keepdims=True) * d
    dist2 = np.sum(perp**2, axis=-1)
    residual = np.sqrt(np.sum(wts * dist2, axis=0) / np.maximum(wts.sum(axis=0), 1e-12))
    return positions, residual


def highlight_points(sphere: Sphere, normals: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(light, 3) points on the sphere where each light's ray leaves it (surface frame, pixels)."""
    return sphere_centre_3d(sphere, shape)[None] + sphere.r * unit(np.asarray(normals, float))


def near_lights(measured: list[SphereLights], shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Positions of every light from two or more spheres (:func:`triangulate` of their rays).

    Parameters
    ----------
    measured : list of SphereLights
        One per sphere, same lights in the same order.
    shape : (H, W)
        The image size, for the surface frame.

    Returns
    -------
    positions : (light, 3), residual : (light,)
    """
    if len(measured) < 2:
        raise CalibrationError("near lights need two or more spheres, or one sphere and sphere_distance")
    o = np.stack([highlight_points(m.sphere, m.normals, shape) for m in measured])
    d = np.stack([m.directions for m in measured])
    wts = np.stack([m.weights() for m in measured])
    return triangulate(o, d, weights=wts)


def position_from_distance(
    measured: SphereLights, distance: float | np.ndarray, shape: tuple[int, int]
) -> np.ndarray:
    """Light positions from one sphere and the known distance (pixels) of each light from it.

    Returns
    -------
    (light, 3) float64: the highlight point plus ``distance`` along the measured direction.
    """
    dist = np.broadcast_to(np.asarray(distance, float), (len(measured.directions),))
    if np.any(dist <= 0) or not np.all(np.isfinite(dist)):
        raise ParameterError(f"sphere_distance={distance}: must be a positive number of pixels")
    return highlight_points(measured.sphere, measured.normals, shape) + dist[:, None] * measured.directions


@dataclass
class NearLightField:
    """Per-pixel light data for one block.

    ``directions`` (light, row, col, 3) float32 unit vectors from each pixel towards the light;
    ``falloff`` (light, row, col) float32, the irradiance relative to the image centre's
    (inverse square, times cos^4 vignetting where asked): divide the observed values by it to
    correct the falloff.
    """

    directions: np.ndarray
    falloff: np.ndarray


def near_light_field(
    positions: np.ndarray,
    shape: tuple[int, int],
    rows: slice = slice(None),
    cols: slice = slice(None),
    *,
    vignetting_focal: float | None = None,
    dtype=np.float32,
) -> NearLightField:
    """Per-pixel directions and falloff of near lights, for the whole image or one block.

    .. math::

        \\mathbf{l}(u, v) = \\frac{P - (X, Y, 0)}{\\lVert P - (X, Y, 0) \\rVert}, \\qquad
        f(u, v) = \\frac{\\lVert P - (0, 0, 0) \\rVert^2}{\\lVert P - (X, Y, 0) \\rVert^2}
                  \\left[\\cos^4 \\phi(u, v)\\right]

    ``X = col - (W - 1) / 2``, ``Y = (H - 1) / 2 - row``; ``phi`` is the angle of the pixel's ray
    from the optical axis, ``tan(phi) = sqrt(X^2 + Y^2) / vignetting_focal``.

    Parameters
    ----------
    positions : (light, 3) array
        Light positions in the surface frame (pixels).
    shape : (H, W)
        The whole image's size (the frame's origin is its centre).
    rows, cols : slice
        The block (step 1), in the whole image's pixel indices.
    vignetting_focal : float, optional
        Focal length in pixels: include cos^4 vignetting in ``falloff``.
    dtype : numpy dtype
        Of the outputs (float32 by default).

    Returns
    -------
    NearLightField
        ``directions`` (light, rows, cols, 3), ``falloff`` (light, rows, cols).
    """
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ParameterError(f"positions: expected (light, 3), got shape {p.shape}")
    if np.any(p[:, 2] <= 0):
        bad = int(np.nonzero(p[:, 2] <= 0)[0][0])
        raise ParameterError(f"positions[{bad}] = {p[bad].tolist()}: a light must be above the surface (Z > 0)")
    h, w = shape
    r0, r1, rstep = rows.indices(h)
    c0, c1, cstep = cols.indices(w)
    if rstep != 1 or cstep != 1:
        raise ParameterError("rows and cols must be contiguous slices (step 1)")
    x = np.arange(c0, c1, dtype=np.float64) - (w - 1) / 2.0
    y = (h - 1) / 2.0 - np.arange(r0, r1, dtype=np.float64)
    if vignetting_focal is not None and vignetting_focal <= 0:
        raise ParameterError(f"vignetting_focal={vignetting_focal}: must be positive (pixels)")
    vig = vignetting(shape, vignetting_focal, rows, cols) if vignetting_focal is not None else None
    from pipeline import fastnear  # lazy: numba, loaded when a field is first made

    if fastnear.available() and np.dtype(dtype) == np.float32:  # the same arithmetic, in one pass
        return NearLightField(*fastnear.light_field(p, x, y, vig))
    vec = np.empty((len(p), len(y), len(x), 3))
    vec[..., 0] = p[:, None, None, 0] - x[None, None, :]
    vec[..., 1] = p[:, None, None, 1] - y[None, :, None]
    vec[..., 2] = p[:, None, None, 2]
    d2 = np.sum(vec * vec, axis=-1)
    dirs = vec / np.sqrt(d2)[..., None]
    ref = np.sum(p * p, axis=1)
    fall = ref[:, None, None] / d2
    if vig is not None:
        fall = fall * vig[None]
    return NearLightField(dirs.astype(dtype), fall.astype(dtype))


def vignetting(shape: tuple[int, int], focal_length: float, rows: slice = slice(None), cols: slice = slice(None)) -> np.ndarray:
    """cos^4 natural vignetting, (rows, cols) float64, 1 at the image centre."""
    h, w = shape
    r0, r1, _ = rows.indices(h)
    c0, c1, _ = cols.indices(w)
    x = np.arange(c0, c1, dtype=np.float64) - (w - 1) / 2.0
    y = (h - 1) / 2.0 - np.arange(r0, r1, dtype=np.float64)
    rho2 = x[None, :] ** 2 + y[:, None] ** 2
    f2 = float(focal_length) ** 2
    return (f2 / (f2 + rho2)) ** 2

