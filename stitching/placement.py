"""Global placement of the tiles from the accepted pairwise matches.

Each tile ``k`` gets a similarity transform ``S_k`` from its pixel coordinates ``(col, row)`` into
the mosaic frame, ``S_k(p) = [[a_k, b_k], [-b_k, a_k]] p + t_k`` (see
:func:`stitching.registration.similarity`). A pairwise match ``T_ij`` (tile ``j`` -> tile ``i``) says
``S_j(p) = S_i(T_ij p)`` for every point ``p`` of tile ``j``; sampling ``p`` at the corners of the
overlap makes the equations linear in the unknowns ``(a, b, tx, ty)`` of all tiles:

.. math::

    \\min_{S} \\sum_{(i,j)} \\sum_{p \\in P_{ij}} \\lVert S_j(p) - S_i(T_{ij} p) \\rVert^2,
    \\qquad S_{root} \\text{ fixed}.

The solve is repeated after dropping the pair with the largest residual while it is above
``max_residual`` pixels and other pairs still connect its tiles. Tiles not connected to the root through
accepted pairs (the components of the match graph, a spanning forest) are *unplaced*: reported,
never guessed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, minimum_spanning_tree
from scipy.sparse.linalg import spsolve

from .registration import PairMatch, transform_angle
from pipeline.errors import ParameterError, StitchError

__all__ = ["Placement", "place_tiles"]


@dataclass
class Placement:
    """Result of the global solve.

    Attributes
    ----------
    transforms : dict[int, (3, 3) ndarray]
        Tile pixel coordinates -> mosaic pixel coordinates, for placed tiles only.
    placed, unplaced : list[int]
        Tile indices. Unplaced tiles have no accepted path to the root.
    used, dropped : list[PairMatch]
        Pairs in the final solve, and pairs dropped for their residual.
    residuals : dict[(int, int), float]
        RMS residual (pixels) of each used pair.
    tree : list[(int, int)]
        Edges of the maximum-score spanning tree of the accepted pairs (for the layout plot).
    """

    transforms: dict[int, np.ndarray]
    placed: list[int]
    unplaced: list[int]
    used: list[PairMatch] = field(default_factory=list)
    dropped: list[PairMatch] = field(default_factory=list)
    residuals: dict = field(default_factory=dict)
    tree: list = field(default_factory=list)
    root: int = 0

    def angle(self, k: int) -> float:
        """Rotation of tile ``k`` in the mosaic frame, degrees counter-clockwise on screen."""
        return transform_angle(self.transforms[k])


def _sample_points(shape_j, transform_ij, shape_i) -> np.ndarray:
    """Points of tile j (n, 2) on the overlap with tile i: a 3 x 3 grid over its bounding box."""
    h, w = shape_j
    hi, wi = shape_i
    # overlap box in j's frame: j pixels whose image under T_ij falls inside tile i
    inv = np.linalg.inv(transform_ij)
    corners_i = np.array([[0, 0, 1], [wi - 1, 0, 1], [0, hi - 1, 1], [wi - 1, hi - 1, 1]], float).T
    xy = (inv @ corners_i)[:2]
    x0, x1 = max(0.0, xy[0].min()), min(w - 1.0, xy[0].max())
    y0, y1 = max(0.0, xy[1].min()), min(h - 1.0, xy[1].max())
    if x1 <= x0 or y1 <= y0:
        x0, x1, y0, y1 = 0.0, w - 1.0, 0.0, h - 1.0
    gx, gy = np.meshgrid(np.linspace(x0, x1, 3), np.linspace(y0, y1, 3))
    return np.column_stack([gx.ravel(), gy.ravel()])


def _rows(p: np.ndarray):
    """Coefficient rows of ``S(p)`` in the unknowns (a, b, tx, ty): x' row and y' row, each (n, 4)."""
    x, y = p[:, 0], p[:, 1]
    one, zero = np.ones_like(x), np.zeros_like(x)
    return np.column_stack([x, y, one, zero]), np.column_stack([y, -x, zero, one])


def _solve(n_tiles, pairs, shapes, root, root_transform, tiles):
    """Sparse least squares: 18 equations per pair, 4 unknowns per tile, the root's eliminated.

    Memory and time grow with the number of pairs (the normal matrix is banded by the graph), not
    with pairs x tiles as a dense solve would.
    """
    free = [k for k in tiles if k != root]
    index = {k: n for n, k in enumerate(free)}
    r = root_transform
    fixed = np.array([r[0, 0], r[0, 1], r[0, 2], r[1, 2]])
    rows, cols, vals, rhs = [], [], [], []
    n_rows = 0
    mean_overlap = float(np.mean([max(m.overlap, 1) for m in pairs])) if pairs else 1.0
    for m in pairs:
        weight = np.sqrt(max(m.overlap, 1) / mean_overlap)  # small overlaps measure less well
        p = _sample_points(shapes[m.j], m.transform, shapes[m.i])
        q = (m.transform @ np.column_stack([p, np.ones(len(p))]).T).T[:, :2]
        jx, jy = _rows(p)
        ix, iy = _rows(q)
        for rj, ri in ((jx, ix), (jy, iy)):
            b_part = np.zeros(len(p))
            for tile, coef in ((m.j, weight * rj), (m.i, -weight * ri)):
                if tile == root:
                    b_part -= coef @ fixed  # known: move to the right-hand side
                    continue
                rr, cc = np.nonzero(np.ones_like(coef, dtype=bool))
                rows.append(n_rows + rr)
                cols.append(4 * index[tile] + cc)
                vals.append(coef[rr, cc])
            rhs.append(b_part)
            n_rows += len(p)
    transforms = {root: np.array([[fixed[0], fixed[1], fixed[2]], [-fixed[1], fixed[0], fixed[3]], [0, 0, 1.0]])}
    if free:
        a_mat = coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                           shape=(n_rows, 4 * len(free))).tocsr()
        b_vec = np.concatenate(rhs)
        normal = (a_mat.T @ a_mat).tocsc()
        sol = np.atleast_1d(spsolve(normal, a_mat.T @ b_vec))
    for k in free:
        a, b, tx, ty = sol[4 * index[k]:4 * index[k] + 4]
        transforms[k] = np.array([[a, b, tx], [-b, a, ty], [0.0, 0.0, 1.0]])
    per_pair = {}
    for m in pairs:
        p = _sample_points(shapes[m.j], m.transform, shapes[m.i])
        ph = np.column_stack([p, np.ones(len(p))]).T
        d = (transforms[m.j] @ ph)[:2] - (transforms[m.i] @ m.transform @ ph)[:2]
        per_pair[(m.i, m.j)] = float(np.sqrt(np.mean(np.sum(d ** 2, axis=0))))
    return transforms, per_pair


def place_tiles(n_tiles: int, matches: list[PairMatch], shapes, *, root: int | None = None,
                root_transform: np.ndarray | None = None, max_residual: float = 1.0,
                rigid: bool | None = None) -> Placement:
    """Solve the tile transforms from the accepted pairwise matches.

    Parameters
    ----------
    n_tiles : int
        Number of tiles (indices ``0 .. n_tiles - 1``).
    matches : list of PairMatch
        Pairwise matches; only those with ``accepted`` set are used.
    shapes : sequence of (rows, cols)
        Tile shapes.
    root : int, optional
        The tile that fixes the mosaic frame; by default the tile with the most accepted links in the
        largest connected component.
    root_transform : (3, 3) array, optional
        Transform of the root (default identity; the caller may pass its approximate position).
    max_residual : float
        A pair whose RMS residual (pixels) exceeds this is dropped, worst first, one at a time, and
        the solve repeated; a pair that is the only link between two parts is kept.
    rigid : bool or None
        Project every solved transform to a rotation (scale 1): tiles of one camera at one distance.
        None: rigid unless an accepted match has a scale differing from 1 by more than 0.5 %
        (tiles taken from different distances).

    Returns
    -------
    Placement
    """
    if n_tiles < 1:
        raise ParameterError(f"n_tiles must be >= 1, got {n_tiles!r}")
    if max_residual <= 0:
        raise ParameterError(f"max_residual must be > 0 pixels, got {max_residual!r}")
    accepted = [m for m in matches if m.accepted]
    dropped: list[PairMatch] = []
    while True:
        placed, tree = _component(n_tiles, accepted, root)
        use_root = root if root is not None else _best_root(placed, accepted)
        if use_root not in placed:
            raise StitchError(f"root tile {use_root} has no accepted match; choose another root")
        pairs = [m for m in accepted if m.i in placed and m.j in placed]
        rt = np.eye(3) if root_transform is None else np.asarray(root_transform, float)
        transforms, residuals = _solve(n_tiles, pairs, shapes, use_root, rt, sorted(placed))
        if not residuals:
            break
        # drop the worst pair while it is above the limit, unless it is the only link (a bridge)
        order = sorted(residuals, key=residuals.get, reverse=True)
        worst = next((key for key in order if residuals[key] > max_residual
                      and not _is_bridge(n_tiles, pairs, key, placed)), None)
        if worst is not None:
            bad = next(m for m in pairs if (m.i, m.j) == worst)
            bad.accepted = False
            bad.reason = f"residual {residuals[worst]:.2f} px in the global solve (limit {max_residual} px)"
            dropped.append(bad)
            accepted = [m for m in accepted if m is not bad]
            continue
        break
    if rigid is None:
        scales = [np.sqrt(abs(np.linalg.det(m.transform[:2, :2]))) for m in pairs]
        rigid = not any(abs(sc - 1.0) > 5e-3 for sc in scales)
    if rigid:
        for k, t in transforms.items():
            s = np.hypot(t[0, 0], t[0, 1])
            if s > 0:
                t[:2, :2] /= s
    unplaced = [k for k in range(n_tiles) if k not in placed]
    return Placement(transforms=transforms, placed=sorted(placed), unplaced=unplaced, used=pairs,
                     dropped=dropped, residuals=residuals, tree=tree, root=use_root)


def _best_root(placed, accepted) -> int:
    degree = {k: 0 for k in placed}
    for m in accepted:
        if m.i in degree:
            degree[m.i] += 1
        if m.j in degree:
            degree[m.j] += 1
    return min(placed, key=lambda k: (-degree[k], k))


def _component(n_tiles, accepted, root):
    """The placed set (component of the root, or the largest) and its maximum-score spanning tree."""
    if not accepted:
        keep = {root if root is not None else 0}
        return keep, []
    rows = [m.i for m in accepted]
    cols = [m.j for m in accepted]
    # spanning tree on cost 1 - score (+ tiny to keep zero-cost edges present)
    cost = [1.0 - m.score + 1e-6 for m in accepted]
    graph = coo_matrix((cost, (rows, cols)), shape=(n_tiles, n_tiles)).tocsr()
    graph = graph.maximum(graph.T)
    n_comp, labels = connected_components(graph, directed=False)
    if root is not None:
        label = labels[root]
    else:
        sizes = np.bincount(labels)
        label = int(np.argmax(sizes))
    placed = {int(k) for k in np.flatnonzero(labels == label)}
    mst = minimum_spanning_tree(graph).tocoo()
    tree = [(int(a), int(b)) for a, b in zip(mst.row, mst.col) if int(a) in placed]
    return placed, tree


def _is_bridge(n_tiles, pairs, key, placed) -> bool:
    """Would removing the pair ``key`` disconnect the placed tiles?"""
    rest = [m for m in pairs if (m.i, m.j) != key]
    if not rest:
        return True
    graph = coo_matrix((np.ones(len(rest)), ([m.i for m in rest], [m.j for m in rest])),
                       shape=(n_tiles, n_tiles))
    _, labels = connected_components(graph, directed=False)
    return len({int(labels[k]) for k in placed}) > 1
