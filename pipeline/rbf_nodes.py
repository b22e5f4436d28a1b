"""The ``rbf`` basis of a campaign: one basis for tiles with different lights (and near lights).

A single capture's ``rbf`` basis (:mod:`pipeline.rbf`) is learnt on its own list of lights: its
functions are known at those lights and interpolated between them. Tiles of a campaign each have
their own lights (free-hand sessions never repeat them), and with near lights every pixel sees
every lamp from its own direction. Here the basis is learnt on a **fixed set of nodes** instead:

1. **Nodes** (:func:`campaign_nodes`): the union of every tile's light directions, thinned by
   farthest-point sampling so that no two nodes are closer than :data:`MERGE_DEG` (at most
   :data:`MAX_NODES`). The nodes sit where the campaign has data; a fixed grid over the hemisphere
   would put nodes where no tile has a light, whose values are extrapolations.
2. **Resampling** (:func:`resample_matrix`): each sampled pixel's function ``y`` (known at its own
   ``N`` lights) is carried to the ``M`` nodes by one linear map ``R`` (M, N): at a node within
   :data:`SNAP_DEG` of one of its lights the sample itself, elsewhere the tile's own RBF
   interpolation (``sigma`` and ``reg`` chosen by leave-one-light-out cross-validation on the
   tile, as :func:`pipeline.rbf.learn_rbf` does). With near lights the map is made per cell of
   :data:`CELL` x :data:`CELL` pixels from the directions at the cell's centre (they turn by a
   fraction of a degree across a cell for a lamp a few tile widths away).
3. **PCA** of the resampled functions, divided by the pixel's colour, over a sample drawn from
   every tile (:func:`learn_nodes`): mean and ``K`` components on the nodes, an ordinary
   :class:`pipeline.rbf.RBFModel` whose ``lights`` are the nodes. Rendering, the relight/IIIF
   exports and the viewer evaluate it exactly as a single capture's model.
4. **Projection** of a tile (:func:`node_view`): the model's functions at the tile's lights (the
   node values where a light snaps to a node, the interpolation elsewhere) are a (K, N C) matrix
   ``E_t``; its SVD ``E_t^T = U S V^T`` gives an orthonormal basis ``U`` that
   :func:`pipeline.rbf.project` fits the samples on (one matrix product for unmasked pixels), and
   the coefficients are ``T q`` with ``T = V S / (S^2 + lambda)`` (a ridge on the directions the
   tile's lights barely see).

For one capture whose lights are the nodes, steps 2 to 4 reduce to the single-capture basis: the
samples are the node values and ``E_t`` is the model's components.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.errors import FitError, ParameterError
from pipeline.rbf import (LOO_PIXELS, PCA_PIXELS, REGS, SIGMA_FACTORS, RBFModel, features, interpolator,
                          loo_error, median_spacing,
                          pixel_colour, principal_components, project, project_stack)

__all__ = ["CELL", "MAX_NODES", "MERGE_DEG", "SNAP_DEG", "NodeSample", "campaign_nodes", "cells", "learn_nodes",
           "node_view", "project_nodes", "project_stack_at", "resample_matrix"]

#: Most nodes of a campaign basis (the rendering's cost per pixel grows with them).
MAX_NODES = 256
#: Nodes closer than this (degrees) are one node.
MERGE_DEG = 2.0
#: A tile's light within this angle (degrees) of a node gives that node its sample as it is.
SNAP_DEG = 1.0
#: Side (pixels) of the cells a near-light block is projected in, each with its centre's directions.
CELL = 32
#: A node within this angle (degrees) of one of a pixel's lights is observed by it (else its value
#: is filled in by the PCA with missing values).
OBSERVED_DEG = 3.0
#: Rounds of the PCA with missing values.
ITERATIONS = 0
#: Ridge of a tile's projection on the basis, relative to its largest singular value squared.
VIEW_RIDGE = 1e-4


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def campaign_nodes(light_sets: Iterable[np.ndarray], *, max_nodes: int = MAX_NODES,
                   merge_deg: float = MERGE_DEG) -> np.ndarray:
    """The nodes (M, 3) of a campaign basis from every tile's directions (each (N_t, 3)).

    Farthest-point sampling of the union, from the direction nearest the zenith, stopping when
    the farthest remaining direction is within ``merge_deg`` of a node or at ``max_nodes``.
    Deterministic for the same sets in the same order."""
    sets = [_unit(s).reshape(-1, 3) for s in light_sets]
    union = np.concatenate(sets) if sets else np.zeros((0, 3))
    if len(union) == 0:
        raise FitError("no light directions to place the basis's nodes at")
    if int(max_nodes) < 1:
        raise ParameterError(f"max_nodes={max_nodes!r}: give at least 1")
    chosen = [int(np.argmax(union[:, 2]))]
    dist = np.arccos(np.clip(union @ union[chosen[0]], -1.0, 1.0))
    limit = np.deg2rad(merge_deg)
    while len(chosen) < max_nodes:
        far = int(np.argmax(dist))
        if dist[far] <= limit:
            break
        chosen.append(far)
        dist = np.minimum(dist, np.arccos(np.clip(union @ union[far], -1.0, 1.0)))
    return union[chosen]


def resample_matrix(lights: np.ndarray, nodes: np.ndarray, sigma: float, reg: float, *,
                    snap_deg: float = SNAP_DEG) -> np.ndarray:
    """The (M, N) map from a function's samples at ``lights`` (N, 3) to its values at ``nodes``:
    the sample itself at a node within ``snap_deg`` of a light, the RBF interpolation elsewhere."""
    lights, nodes = _unit(lights), _unit(nodes)
    R = features(nodes, lights, sigma) @ interpolator(lights, sigma, reg)
    cos = nodes @ lights.T
    near = np.argmax(cos, axis=1)
    snapped = cos[np.arange(len(nodes)), near] >= np.cos(np.deg2rad(snap_deg))
    R[snapped] = 0.0
    R[np.flatnonzero(snapped), near[snapped]] = 1.0
    return R


def cells(shape: tuple[int, int], cell: int = CELL) -> list[tuple[slice, slice]]:
    """The (rows, cols) slices of ``cell`` x ``cell`` cells covering an image or block ``shape``."""
    R, C = shape
    return [(slice(r, min(r + cell, R)), slice(c, min(c + cell, C)))
            for r in range(0, R, cell) for c in range(0, C, cell)]


@dataclass(frozen=True)
class NodeSample:
    """A tile's sampled pixels for :func:`learn_nodes`.

    Attributes
    ----------
    y : (P, N, C) array
        Samples in units of the tile's luminance scale (:func:`pipeline.rbf.sample_mask`).
    valid : (P, N) bool array
        Samples the PCA may use (finite).
    lights : (N, 3) or (P, N, 3) array
        Unit directions, shared or per pixel (near lights).
    groups : sequence of (index array, (N, 3) lights), optional
        Pixels that share one set of directions (a near-light tile's cells); default: the pixels
        of ``lights`` (N, 3) as one group.
    """

    y: np.ndarray
    valid: np.ndarray
    lights: np.ndarray
    groups: Sequence[tuple[np.ndarray, np.ndarray]] | None = None

    def light_groups(self) -> list[tuple[np.ndarray, np.ndarray]]:
        if self.groups is not None:
            return list(self.groups)
        lights = np.asarray(self.lights)
        if lights.ndim != 2:
            raise FitError("per-pixel lights need their groups (pixels sharing one set of directions)")
        return [(np.arange(len(self.y)), lights)]

    def centre_lights(self) -> np.ndarray:
        """The directions of the tile's first group (its representative lights)."""
        return self.light_groups()[0][1]


def _tile_functions(sample: NodeSample, rng, pixels: int):
    """A tile's sampled functions (at most ``pixels``) divided by their colour (P, N, C), and their
    light groups restricted to those pixels."""
    y = np.where(np.isfinite(sample.y), sample.y, 0.0).astype(np.float64)
    valid = np.asarray(sample.valid, dtype=bool)
    full = np.all(valid, axis=1)
    keep = np.flatnonzero(full) if full.sum() >= 16 else np.arange(len(y))
    if keep.size > pixels:
        keep = np.sort(rng.choice(keep, pixels, replace=False))
    where = np.full(len(y), -1)
    where[keep] = np.arange(keep.size)
    y = y[keep] / pixel_colour(y[keep], valid[keep] | ~full[keep, None])[:, None, :]
    groups = [(where[idx][where[idx] >= 0], _unit(lights)) for idx, lights in sample.light_groups()]
    return y, [(idx, lights) for idx, lights in groups if idx.size]


def _campaign_kernel(tiles, spacing: float, rng, regs) -> tuple[float, float]:
    """The ``(sigma, reg)`` with the least leave-one-light-out error summed over the tiles (each on
    its first light group), candidates :data:`pipeline.rbf.SIGMA_FACTORS` times ``spacing``."""
    cand = [(float(np.clip(f * spacing, 0.02, 2.0)), float(rg)) for f in SIGMA_FACTORS for rg in regs]
    total = np.zeros(len(cand))
    for y, groups in tiles:
        idx, lights = groups[0]
        sub = idx if idx.size <= LOO_PIXELS else rng.choice(idx, LOO_PIXELS, replace=False)
        Y = y[sub].transpose(0, 2, 1).reshape(-1, len(lights))
        total += [loo_error(Y, lights, sg, rg) for sg, rg in cand]
    return cand[int(np.argmin(total))]


def _resampled(tiles, nodes: np.ndarray, sigma: float, reg: float):
    """Every tile's functions at the nodes (P, M, C) and which nodes each pixel observed (P, M)
    (within :data:`OBSERVED_DEG` of one of its lights)."""
    out, seen = [], []
    for y, groups in tiles:
        for idx, lights in groups:
            out.append(np.einsum("mn,pnc->pmc", resample_matrix(lights, nodes, sigma, reg), y[idx]))
            near = np.max(nodes @ lights.T, axis=1) >= np.cos(np.deg2rad(OBSERVED_DEG))
            seen.append(np.broadcast_to(near, (idx.size, len(nodes))))
    return np.concatenate(out), np.concatenate(seen)


def _completed_pca(Y: np.ndarray, seen: np.ndarray, K: int, iterations: int):
    """Mean, components and explained variance of the functions ``Y`` (P, M, C) whose values at
    the nodes a pixel did not observe (``~seen``, (P, M)) are filled in by the components
    themselves (PCA with missing values, by alternating: fit each pixel on its observed nodes,
    fill the rest from the fit, learn again). The first fill is the tiles' RBF interpolation."""
    P, M, C = Y.shape
    X = Y.reshape(P, M * C).copy()
    obs = np.repeat(seen, C, axis=1)  # (P, M C)
    patterns, inverse = np.unique(obs, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    mu, comps, explained = principal_components(X, K)
    for _ in range(iterations if not obs.all() else 0):
        for g, pattern in enumerate(patterns):
            if pattern.all() or not pattern.any():
                continue
            rows = np.flatnonzero(inverse == g)
            A = comps[:, pattern]  # (K, D_obs)
            G = A @ A.T + 1e-6 * np.eye(K)
            c = np.linalg.solve(G, A @ (X[np.ix_(rows, np.flatnonzero(pattern))] - mu[pattern]).T)  # (K, rows)
            X[np.ix_(rows, np.flatnonzero(~pattern))] = (mu[~pattern][:, None] + comps[:, ~pattern].T @ c).T
        mu, comps, explained = principal_components(X, K)
    return mu, comps, explained, X.reshape(P, M, C)


def learn_nodes(samples: Sequence[NodeSample], *, planes: int, nodes: np.ndarray | None = None, seed: int = 0,
                regs=REGS, iterations: int | None = None) -> RBFModel:
    """Learn one ``rbf`` basis on nodes from the sampled pixels of every tile.

    Parameters
    ----------
    samples : sequence of NodeSample
        One per tile (each tile gets an equal share of the :data:`pipeline.rbf.PCA_PIXELS`).
    planes : int
        K.
    nodes : (M, 3) array, optional
        Default :func:`campaign_nodes` of the tiles' representative lights.
    seed : int
    iterations : int, optional
        Rounds of the PCA with missing values (:func:`_completed_pca`); default :data:`ITERATIONS`.

    Returns
    -------
    RBFModel
        ``lights`` are the nodes; ``info`` adds ``nodes`` (M), ``tiles``, ``observed`` (fraction
        of node values observed) and ``campaign`` (True).
    """
    if not samples:
        raise FitError("no tile samples to learn the basis from")
    K = int(planes)
    if K < 1:
        raise ParameterError(f"planes={planes!r}: give at least 1 coefficient plane (relight uses 9)")
    if nodes is None:
        nodes = campaign_nodes(s.centre_lights() for s in samples)
    nodes = _unit(nodes)
    rng = np.random.default_rng(seed)
    share = max(1, PCA_PIXELS // len(samples))
    tiles = [_tile_functions(s, rng, share) for s in samples]
    # one kernel for the tiles' resampling and the interpolation between nodes, cross-validated
    # on the samples of every tile (not on filled-in values)
    sigma, reg = _campaign_kernel(tiles, median_spacing(nodes), rng, regs)
    Y, seen = _resampled(tiles, nodes, sigma, reg)
    mu, comps, explained, Y = _completed_pca(Y, seen, K, ITERATIONS if iterations is None else int(iterations))
    P, M, C = Y.shape
    err = loo_error(Y.transpose(0, 2, 1).reshape(-1, M)[:LOO_PIXELS], nodes, sigma, reg)
    info = {"pixels": int(P), "pca_fallback": False, "loo_rmse": float(np.sqrt(err)), "explained": explained,
            "light_spacing": median_spacing(nodes), "campaign": True, "nodes": int(M), "tiles": len(samples),
            "observed": float(seen.mean())}
    return RBFModel(nodes, sigma, reg, mu.reshape(M, C), comps.reshape(K, M, C), info)


def _functions_at(model: RBFModel, lights: np.ndarray) -> np.ndarray:
    """The model's K + 1 functions at ``lights`` (N, 3): (N, K + 1, C), the node values themselves
    at lights within :data:`SNAP_DEG` of a node."""
    lights = _unit(lights)
    f = model.basis_at(lights)
    cos = lights @ _unit(model.lights).T
    near = np.argmax(cos, axis=1)
    snapped = cos[np.arange(len(lights)), near] >= np.cos(np.deg2rad(SNAP_DEG))
    if snapped.any():
        funcs = np.concatenate([model.mean[None], model.components], axis=0)  # (K+1, M, C)
        f[snapped] = np.moveaxis(funcs[:, near[snapped]], 1, 0)
    return f


def node_view(model: RBFModel, lights: np.ndarray) -> tuple[RBFModel, np.ndarray]:
    """The model seen from one set of lights (N, 3): a model on those lights with orthonormal
    components (what :func:`pipeline.rbf.project` fits on) and the (K, K) map ``T`` from its
    coefficients to the model's."""
    lights = _unit(lights)
    f = _functions_at(model, lights)  # (N, K+1, C)
    N, _, C = f.shape
    K = model.planes
    E = np.moveaxis(f[:, 1:], 1, 0).reshape(K, N * C)
    U, S, Vt = np.linalg.svd(E.T, full_matrices=False)  # E^T = U S Vt
    lam = VIEW_RIDGE * float(S[0]) ** 2 if S.size and S[0] > 0 else 1.0
    T = Vt.T * (S / (S * S + lam))[None, :]
    view = RBFModel(lights, model.sigma, model.reg, f[:, 0], U.T.reshape(K, N, C), {})
    return view, T


def project_nodes(y, valid, finite, model: RBFModel, lights, *, min_valid: int | None = None):
    """:func:`pipeline.rbf.project` of samples at ``lights`` (N, 3) on a basis learnt on nodes:
    ``(coefficients (K, P), colour (C, P), fallback (P,))``."""
    view, T = node_view(model, lights)
    q, colour, fallback = project(y, valid, finite, view, min_valid=min_valid)
    return T @ q, colour, fallback


def same_lights(model: RBFModel, lights: np.ndarray) -> bool:
    """Whether ``model`` was learnt on exactly these lights (a single capture's basis)."""
    return model.lights.shape == lights.shape and bool(np.allclose(model.lights, _unit(lights), atol=1e-9))


def project_stack_at(stack, model: RBFModel, lights, *, scale: float, sat_level: float, shadow_floor: float,
                     min_valid: int | None = None, fused: bool = True):
    """The coefficients of a block's samples as stored (N, R, C, ch) on ``model``, through
    :func:`pipeline.rbf.project_stack` (the fused kernel for 8/16-bit samples) on the model seen
    from the block's lights (:func:`node_view`), then mapped back by ``T``.

    ``lights`` (N, 3): one view for the block. ``lights`` (N, R, C, 3) (near lights): one view per
    cell (:data:`CELL`) from the directions at its centre, the cell's samples projected together.
    Returns what :func:`pipeline.rbf.project` returns, over the block's row-major pixels."""
    stack = np.asarray(stack)
    lights = np.asarray(lights, dtype=np.float64)
    N, R, W, ch = stack.shape
    kw = dict(scale=scale, sat_level=sat_level, shadow_floor=shadow_floor, min_valid=min_valid, fused=fused)
    if lights.ndim == 2:
        view, T = node_view(model, lights)
        q, colour, fallback = project_stack(stack, view, **kw)
        return T @ q, colour, fallback
    coef = np.empty((model.planes, R, W))
    colour = np.empty((ch, R, W))
    fallback = np.empty((R, W), dtype=bool)
    for rows, cols in cells((R, W)):
        centre = lights[:, (rows.start + rows.stop - 1) // 2, (cols.start + cols.stop - 1) // 2]
        view, T = node_view(model, centre)
        q, col, fb = project_stack(stack[:, rows, cols], view, **kw)
        r, c = rows.stop - rows.start, cols.stop - cols.start
        coef[:, rows, cols] = (T @ q).reshape(-1, r, c)
        colour[:, rows, cols] = col.reshape(ch, r, c)
        fallback[rows, cols] = fb.reshape(r, c)
    return coef.reshape(model.planes, -1), colour.reshape(ch, -1), fallback.reshape(-1)


def sample_groups(lights: np.ndarray, step: int = 1, *, max_groups: int = 1024) -> list[tuple[np.ndarray, np.ndarray]]:
    """The pixels of a strided sample (every ``step`` pixels of the image) with per-pixel lights
    (N, R, C, 3), grouped in cells of about :data:`CELL` image pixels (fewer, larger cells when
    there would be more than ``max_groups``): ``[(pixel indices into the R C sample, (N, 3)
    directions at the cell's centre)]``."""
    _, R, W, _ = lights.shape
    side = max(1, int(round(CELL / max(int(step), 1))))
    while -(-R // side) * -(-W // side) > max_groups:
        side *= 2
    index = np.arange(R * W).reshape(R, W)
    return [(index[rows, cols].ravel(), lights[:, (rows.start + rows.stop - 1) // 2, (cols.start + cols.stop - 1) // 2])
            for rows, cols in cells((R, W), side)]
