"""Harmonisation: bring every tile's layers to the mosaic's frame and luminance scale.

Two things differ from tile to tile:

* **Exposure and luminance scale.** Each tile's luminance is ``L = m / scale_k`` with its own
  ``scale_k``, and its exposure differs. Rendering in input units is ``scale_k * L``; a per-tile
  gain ``g_k`` (estimated from the overlaps, :func:`estimate_gains`) makes ``g_k scale_k L_k`` agree
  across tiles. With one output scale ``S = max_k g_k scale_k`` the layers of tile ``k`` are
  multiplied by ``f_k = g_k scale_k / S``: coefficients and MV by ``f``, variance and G2 by
  ``f^2``, G3 by ``f^3``; colour (``rgb``, mean 1), normals, classes and flags are unchanged.
* **In-plane rotation.** A tile rotated by ``theta`` (counter-clockwise on screen) in the mosaic
  also rotates its light coordinates: ``l_mosaic = R(theta) l_tile`` with
  ``R = [[cos, -sin], [sin, cos]]`` acting on ``(lu, lv)`` (y up). The reflectance function must
  not change, ``f'(l) = f(R^T l)``, so the coefficients mix (:func:`rotation_matrix_for_basis`): for
  the PTM the quadratic form ``Q' = R Q R^T`` mixes ``lu^2``, ``lv^2`` and ``lu lv``. Normals
  rotate as vectors.

* **Where the gains are measured.** A tile's PTM is only pinned down near the lights it sampled;
  elsewhere (the zenith of a free-hand set whose lights stop at 70 degrees, the far side of a
  one-sided cluster) it extrapolates, differently in every tile. Glossy pixels' PTMs differ from
  tile to tile even at sampled lights (each tile saw the highlights from its own lights). So the
  ratio of two tiles is measured at the lights both sampled (:func:`shared_lights`), on the pixels
  both fits call matte (:func:`matte_pixels`), as the median over those lights of the per-light
  median over the overlap (:func:`overlap_ratio`).

Everything here is a pure kernel: arrays in, arrays out.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from pipeline.bases import design_matrix, get_basis
from pipeline.errors import ParameterError, StitchError

__all__ = [
    "light_rotation",
    "rotation_matrix_for_basis",
    "rotate_coefficients",
    "rotate_normals",
    "layer_factor",
    "harmonise_layer",
    "relight_luminance",
    "estimate_gains",
    "shared_lights",
    "matte_pixels",
    "overlap_ratio",
    "GAIN_LIGHTS",
    "outside_discs",
    "overlap_points",
    "tile_directions",
    "pair_ratio",
]

#: power of the tile factor ``f_k`` each layer scales with (None: unchanged)
GAIN_POWER = {"coefficients": 1, "mean": 1, "variance": 2, "g2": 2, "g3": 3}
#: the same for a learnt basis, whose rendering is ``rgb`` times its functions
LEARNT_GAIN_POWER = {"rgb": 1, "mean": 1, "variance": 2, "g2": 2, "g3": 3}
#: in-plane rotation (degrees) of a tile that a learnt basis's coefficients take as they are
LEARNT_ROTATION = 1.0
#: layers whose values depend on the in-plane light frame
DIRECTIONAL = ("coefficients", "normals")


def light_rotation(angle: float) -> np.ndarray:
    """(3, 3) rotation of light vectors ``(lu, lv, lw)`` about the viewer axis by ``angle`` degrees."""
    a = np.deg2rad(angle)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _hemisphere(n: int = 24) -> np.ndarray:
    """Sample directions on the upper hemisphere, (n*n*2, 3)."""
    theta = np.linspace(0.0, np.deg2rad(85.0), n)
    phi = np.linspace(0.0, 2 * np.pi, 2 * n, endpoint=False)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    return np.column_stack([(np.sin(t) * np.cos(p)).ravel(), (np.sin(t) * np.sin(p)).ravel(), np.cos(t).ravel()])


@lru_cache(maxsize=64)
def _basis_rotation(basis: str, angle_key: float) -> tuple[np.ndarray, float]:
    lights = _hemisphere()
    f = design_matrix(lights, basis)
    g = design_matrix(lights @ light_rotation(angle_key), basis)  # rows: basis at R^T l
    m, *_ = np.linalg.lstsq(f, g, rcond=None)
    err = float(np.abs(f @ m - g).max() / max(np.abs(g).max(), 1e-12))
    return m, err


def rotation_matrix_for_basis(basis: str, angle: float, *, tolerance: float = 1e-6) -> np.ndarray:
    """Matrix ``M`` (K, K) with ``c_mosaic = M @ c_tile`` for a tile rotated by ``angle`` degrees.

    ``M`` solves ``A(l) M = A(R^T l)`` in least squares over a dense set of hemisphere directions,
    ``A`` the basis' design matrix: exact for bases closed under rotations about the viewer (PTM,
    HSH). A basis that is not (Drew's has ``u^2`` but no ``v^2``) cannot be rotated faithfully:
    :class:`StitchError` unless the angle is 0.

    Raises
    ------
    StitchError
        If the basis is not closed under the rotation (relative error above ``tolerance``).
    """
    get_basis(basis)  # validates the name
    key = round(float(angle) % 360.0, 9)
    if key in (0.0, 360.0):
        k = get_basis(basis).size
        return np.eye(k)
    m, err = _basis_rotation(basis, key)
    if err > tolerance:
        raise StitchError(
            f"basis {basis!r} cannot be rotated by {angle:.3f} degrees (relative error {err:.2g}); "
            "fit rotated tiles with the ptm or hsh bases")
    return m


def rotate_coefficients(coefficients: np.ndarray, angle: float, basis: str = "ptm") -> np.ndarray:
    """Coefficients of a tile in the mosaic frame.

    Parameters
    ----------
    coefficients : (K, row, col) array
        Basis coefficients in the tile's light frame.
    angle : float
        Rotation of the tile in the mosaic (degrees, counter-clockwise on screen).

    Returns
    -------
    (K, row, col) float32 array such that ``sum_k c'_k b_k(R l) = sum_k c_k b_k(l)``.
    """
    c = np.asarray(coefficients, dtype=np.float32)
    k, m32 = _rotation32(basis, float(angle))
    if c.shape[0] != k:
        raise ParameterError(f"coefficients have {c.shape[0]} planes but basis {basis!r} has {k} terms")
    if m32 is None:
        return c
    return np.tensordot(m32, c, axes=1).astype(np.float32)


@lru_cache(maxsize=1024)
def _rotation32(basis: str, angle: float) -> tuple[int, np.ndarray | None]:
    """The basis' size and its rotation matrix in float32 (None when it is the identity)."""
    m = rotation_matrix_for_basis(basis, angle)
    return m.shape[0], None if np.allclose(m, np.eye(m.shape[0])) else m.astype(np.float32)


def rotate_normals(normals: np.ndarray, angle: float) -> np.ndarray:
    """Rotate (3, row, col) normals (x right, y up, z) about z by ``angle`` degrees."""
    n = np.asarray(normals, dtype=np.float32)
    if angle % 360.0 == 0:
        return n
    r = light_rotation(angle).astype(np.float32)
    return np.tensordot(r, n, axes=1).astype(np.float32)


def layer_factor(name: str, factor: float, basis: str = "ptm") -> float:
    """The multiplier of layer ``name`` for a tile luminance factor ``f`` (1 if the layer does not
    scale); a learnt basis's ``rgb`` scales, its coefficients do not."""
    power = (LEARNT_GAIN_POWER if get_basis(basis).learned else GAIN_POWER).get(name)
    return 1.0 if power is None else float(factor) ** power


def harmonise_layer(name: str, values: np.ndarray, *, factor: float = 1.0, angle: float = 0.0,
                    basis: str = "ptm") -> np.ndarray:
    """One layer window of a tile, in the mosaic's frame and scale.

    Parameters
    ----------
    name : str
        Result layer name (``coefficients``, ``rgb``, ``g2``, ``mean``, ``normals``...).
    values : (C, row, col) or (row, col) array
    factor : float
        Tile luminance factor ``f_k = g_k scale_k / S``.
    angle : float
        Tile rotation in the mosaic, degrees counter-clockwise on screen.
    basis : str
        A learnt basis (``rbf``) renders ``rgb (mean + sum_k c_k E_k)``: its ``rgb`` layer takes
        the factor, not its coefficients; its functions are in the mosaic's light frame, so a tile
        turned by more than :data:`LEARNT_ROTATION` degrees is refused.
    """
    out = values
    learnt = get_basis(basis).learned
    if learnt:
        turned = abs((float(angle) + 180.0) % 360.0 - 180.0)
        if turned > LEARNT_ROTATION and name in DIRECTIONAL:
            raise StitchError(f"a tile is turned by {angle:.2f} degrees in the mosaic; the learnt basis {basis!r} "
                              "is one for the campaign in the mosaic's light frame: fit rotated tiles with ptm or hsh3")
    elif name == "coefficients":
        out = rotate_coefficients(out, angle, basis)
    if name == "normals":
        out = rotate_normals(out, angle)
    mult = layer_factor(name, factor, basis)
    if mult != 1.0:
        out = (np.asarray(out, dtype=np.float32) * np.float32(mult)).astype(np.float32)
    return out


def relight_luminance(coefficients: np.ndarray, lights: np.ndarray, basis: str = "ptm", *, model=None,
                      rgb: np.ndarray | None = None) -> np.ndarray:
    """Luminance ``sum_k c_k b_k(l)`` of (K, ...) coefficients at (N, 3) lights: (N, ...) array.

    A learnt basis needs its ``model`` and the pixels' ``rgb`` (C, ...): the mean over channels of
    ``rgb_c (mean_c(l) + sum_k c_k E_kc(l))``."""
    lights = np.asarray(lights, float).reshape(-1, 3)
    coef = np.asarray(coefficients, np.float64)
    if get_basis(basis).learned:
        if model is None or rgb is None:
            raise ParameterError(f"basis {basis!r} is learnt: relighting needs its model and the rgb layer")
        b = model.basis_at(lights)  # (N, K+1, C)
        col = np.asarray(rgb, np.float64)
        f = b[:, 0, :, None] + np.einsum("nkc,kp->ncp", b[:, 1:], coef.reshape(coef.shape[0], -1))
        f = f.reshape((len(lights), b.shape[-1]) + coef.shape[1:])
        if col.shape[0] != f.shape[1]:
            col = col.mean(axis=0, keepdims=True)
        return np.mean(f * col[None], axis=1)
    a = design_matrix(lights, basis)
    return np.tensordot(a, coef, axes=1)


def estimate_gains(n_tiles: int, ratios: list[tuple[int, int, float, float]], *, root: int) -> np.ndarray:
    """Per-tile gains from the overlaps, by least squares on the log ratios.

    Parameters
    ----------
    n_tiles : int
    ratios : list of (i, j, r, weight)
        ``r`` = median over the overlap of ``value_i / value_j`` (values in input units, that is
        ``scale * L``); weight, for example the number of overlap pixels.
    root : int
        The tile whose gain is 1.

    Returns
    -------
    (n_tiles,) float64 array
        ``g`` with ``g_i value_i = g_j value_j`` in least squares; tiles without ratios get 1.

    .. math::  \\min_g \\sum w_{ij} (\\log g_i - \\log g_j + \\log r_{ij})^2, \\quad g_{root} = 1
    """
    rows, rhs, w = [], [], []
    for i, j, r, weight in ratios:
        if not (np.isfinite(r) and r > 0):
            continue
        row = np.zeros(n_tiles)
        row[i], row[j] = 1.0, -1.0
        rows.append(row)
        rhs.append(-np.log(r))
        w.append(np.sqrt(max(weight, 1e-12)))
    row = np.zeros(n_tiles)
    row[root] = 1.0
    rows.append(row * 1e3)
    rhs.append(0.0)
    w.append(1.0)
    a_mat = np.array(rows) * np.array(w)[:, None]
    b_vec = np.array(rhs) * np.array(w)
    sol, *_ = np.linalg.lstsq(a_mat, b_vec, rcond=None)
    connected = np.zeros(n_tiles, bool)
    connected[root] = True
    for i, j, r, _ in ratios:
        if np.isfinite(r) and r > 0:
            connected[i] = connected[j] = True
    sol[~connected] = 0.0
    return np.exp(sol)


def shared_lights(lights_i: np.ndarray, lights_j: np.ndarray, *, max_angle: float = 10.0) -> np.ndarray:
    """Directions both tiles sampled: the lights of each tile that lie within ``max_angle`` degrees of
    a light of the other (both (N, 3) in the same, mosaic, frame); (M, 3), M may be 0."""
    li = np.asarray(lights_i, float).reshape(-1, 3)
    lj = np.asarray(lights_j, float).reshape(-1, 3)
    if not len(li) or not len(lj):
        return np.zeros((0, 3))
    li = li / np.linalg.norm(li, axis=1, keepdims=True)
    lj = lj / np.linalg.norm(lj, axis=1, keepdims=True)
    near = li @ lj.T >= np.cos(np.deg2rad(max_angle))
    return np.vstack([li[near.any(axis=1)], lj[near.any(axis=0)]])


def matte_pixels(gloss: np.ndarray, mean: np.ndarray, *, factor: float = 2.0) -> np.ndarray:
    """Pixels whose relative gloss ``sqrt(G2) / MV`` is at most ``factor`` times its lower quartile.

    A matte pixel's G2 is the PTM's own misfit of a cosine (a few % of MV), a glossy one's is the
    highlight the PTM cannot follow (tens of %); the lower quartile of the overlap sets the matte
    level, so a campaign with no gloss at all keeps most of its pixels.
    """
    rel = np.sqrt(np.clip(np.asarray(gloss, float), 0, None)) / np.maximum(np.asarray(mean, float), 1e-12)
    finite = np.isfinite(rel)
    if not finite.any():
        return np.zeros(rel.shape, bool)
    return finite & (rel <= factor * np.percentile(rel[finite], 25))


def overlap_ratio(values_i: np.ndarray, values_j: np.ndarray, *, floor: float = 0.02) -> tuple[float, int]:
    """Median over lights of the median over pixels of ``values_i / values_j``.

    Parameters
    ----------
    values_i, values_j : (lights, pixels) arrays
        Both tiles' relit luminance at the same overlap points (input units).
    floor : float
        Pixels darker than ``floor`` x the 99th percentile of either tile at a light are left out there.

    Returns
    -------
    (ratio, pixels): NaN and 0 when fewer than 16 pixels are usable at every light.
    """
    vi = np.atleast_2d(np.asarray(values_i, float))
    vj = np.atleast_2d(np.asarray(values_j, float))
    medians, count = [], 0
    fins = np.isfinite(vi) & np.isfinite(vj)
    whole = fins.all(axis=1)  # the lights with every pixel finite: their percentiles at once
    tops = np.maximum(np.percentile(vi[whole], 99, axis=1), np.percentile(vj[whole], 99, axis=1)) \
        if whole.any() else np.zeros(0)
    top = dict(zip(np.flatnonzero(whole), tops))
    for n, (a, b, fin) in enumerate(zip(vi, vj, fins)):
        if fin.sum() < 16:
            continue
        high = top[n] if n in top else max(float(np.percentile(a[fin], 99)), float(np.percentile(b[fin], 99)))
        low = floor * max(float(high), 1e-12)
        ok = fin & (a > low) & (b > low)
        if ok.sum() < 16:
            continue
        medians.append(float(np.median(a[ok] / b[ok])))
        count = max(count, int(ok.sum()))
    if not medians:
        return float("nan"), 0
    return float(np.median(medians)), count


#: lights at which the overlaps are compared for the gains when the tiles share too few sampled
#: lights (zenith and four at 45 degrees)
GAIN_LIGHTS = np.array([[0, 0, 1.0], [0.7071, 0, 0.7071], [-0.7071, 0, 0.7071], [0, 0.7071, 0.7071],
                        [0, -0.7071, 0.7071]])


def outside_discs(xs: np.ndarray, ys: np.ndarray, discs) -> np.ndarray:
    """True where the point (xs, ys) lies outside every disc (cx, cy, r)."""
    keep = np.ones(np.shape(xs), bool)
    for cx, cy, r in discs:
        keep &= (xs - cx) ** 2 + (ys - cy) ** 2 > r * r
    return keep


#: the most overlap points a pair's ratio is measured on (its medians are robust: a sample does)
MAX_OVERLAP_POINTS = 16384


def overlap_points(shape_i, shape_j, transform_ij: np.ndarray, *, step: int = 2, exclude_i=(),
                   exclude_j=(), max_points: int = MAX_OVERLAP_POINTS) -> tuple[np.ndarray, np.ndarray] | None:
    """Points of tile i (every ``step`` pixels) that tile j also covers, outside both tiles' excluded
    discs: ``(pts_i, pts_j)``, each (2, n) as (x, y) in its own tile; None if fewer than 16. Past
    ``max_points`` the grid is made coarser (a whole multiple of ``step``) until it holds no more."""
    while True:
        pts = _grid_overlap(shape_i, shape_j, transform_ij, step, exclude_i, exclude_j)
        n = pts[0].shape[1]
        if n <= max_points:
            break
        step *= max(2, int(np.ceil(np.sqrt(n / max_points))))
    if n < 16:
        return None
    return pts


def _grid_overlap(shape_i, shape_j, transform_ij, step: int, exclude_i, exclude_j) -> tuple[np.ndarray, np.ndarray]:
    """The points of tile i's grid of ``step`` inside tile j and outside both tiles' discs (see overlap_points)."""
    hi, wi = shape_i
    hj, wj = shape_j
    # the grid over tile j's bounding box in tile i only: the points outside it are outside tile j
    corners = np.asarray(transform_ij, float) @ np.array([[0, wj - 1, 0, wj - 1], [0, 0, hj - 1, hj - 1], [1, 1, 1, 1.0]])
    (x0, y0), (x1, y1) = np.floor(corners[:2].min(axis=1)) - 1, np.ceil(corners[:2].max(axis=1)) + 1
    r0, c0 = (max(0, int(v) - 1) // step for v in (y0, x0))
    gy, gx = np.mgrid[1 + r0 * step:min(hi - 1, int(y1) + 1):step, 1 + c0 * step:min(wi - 1, int(x1) + 1):step]
    pts = np.stack([gx.ravel(), gy.ravel(), np.ones(gx.size)]).astype(float)
    pj = np.linalg.inv(transform_ij) @ pts
    inside = (pj[0] >= 1) & (pj[0] <= wj - 2) & (pj[1] >= 1) & (pj[1] <= hj - 2)
    inside &= outside_discs(pts[0], pts[1], exclude_i) & outside_discs(pj[0], pj[1], exclude_j)
    return pts[:2, inside], pj[:2, inside]


def tile_directions(lights, positions=None, angle: float = 0.0) -> np.ndarray:
    """The unit directions (N, 3) a tile sampled, seen from its centre (from the near-light
    ``positions`` when given, else ``lights``), turned into the mosaic frame by the tile's ``angle``;
    (0, 3) if none."""
    given = positions if positions is not None and len(positions) else lights
    dirs = np.asarray(given if given is not None else [], float).reshape(-1, 3)
    norm = np.linalg.norm(dirs, axis=1)
    dirs = dirs[norm > 0] / norm[norm > 0, None]
    return dirs @ light_rotation(angle).T


def pair_ratio(samples_i: dict, samples_j: dict, *, lights_i: np.ndarray, lights_j: np.ndarray, angle_i: float,
               angle_j: float, basis: str, scale_i: float, scale_j: float, model=None) -> tuple[float, int, int]:
    """Ratio (value_i / value_j, input units) of two tiles over their overlap, the pixels and lights used.

    Parameters
    ----------
    samples_i, samples_j : dict of ndarray
        Each tile's layers sampled at the same overlap points: ``coefficients`` (K, n) when both
        tiles have them, else ``mean`` (n,); ``g2`` and ``mean`` (n,) when present.
    lights_i, lights_j : (N, 3) directions each tile sampled, in the mosaic frame (:func:`tile_directions`).
    model : the tiles' learnt basis (:class:`pipeline.rbf.RBFModel`) when ``basis`` is learnt; the
        samples then carry ``rgb`` (C, n) too.

    The relit luminance at the lights both tiles sampled (:func:`shared_lights`; :data:`GAIN_LIGHTS`
    if fewer than 3), on the pixels both fits call matte (:func:`matte_pixels`); the MV layer for
    results without coefficients.
    """
    n_lights = 0
    if "coefficients" in samples_i and "coefficients" in samples_j:
        lights = shared_lights(lights_i, lights_j)
        if len(lights) < 3:
            lights = GAIN_LIGHTS
        n_lights = len(lights)
        if get_basis(basis).learned:  # in the mosaic's frame already (harmonise_layer)
            vi = scale_i * relight_luminance(samples_i["coefficients"], lights, basis, model=model,
                                             rgb=samples_i.get("rgb"))
            vj = scale_j * relight_luminance(samples_j["coefficients"], lights, basis, model=model,
                                             rgb=samples_j.get("rgb"))
        else:
            ci = rotate_coefficients(samples_i["coefficients"][:, None, :], angle_i, basis)[:, 0]
            cj = rotate_coefficients(samples_j["coefficients"][:, None, :], angle_j, basis)[:, 0]
            vi = scale_i * relight_luminance(ci, lights, basis)
            vj = scale_j * relight_luminance(cj, lights, basis)
    else:
        vi = scale_i * np.atleast_2d(samples_i["mean"])
        vj = scale_j * np.atleast_2d(samples_j["mean"])
    if all(name in s for s in (samples_i, samples_j) for name in ("g2", "mean")):
        matte = (matte_pixels(samples_i["g2"], samples_i["mean"]) & matte_pixels(samples_j["g2"], samples_j["mean"]))
        if matte.sum() >= 16:
            vi, vj = vi[:, matte], vj[:, matte]
    ratio, count = overlap_ratio(vi, vj)
    return ratio, count, n_lights
