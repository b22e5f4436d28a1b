"""Align a set of tiles: candidate pairs, threshold, pairwise registration, global placement.

:func:`align_tiles` reads like the algorithm (as ASHLAR's ``reg.py``):

1. candidate pairs: tiles whose approximate footprints overlap (from the hints), or every pair
   (feature matching) where a tile has no hint;
2. the acceptance threshold from random non-overlapping strips (:func:`~.registration.null_threshold`);
3. register every candidate pair (:func:`~.registration.register_pair`) and accept it when its score
   beats the threshold and its overlap is large enough;
4. the global least-squares placement on the graph of accepted pairs, dropping pairs with large
   residuals; tiles left without an accepted path to the root are reported unplaced
   (:func:`~.placement.place_tiles`).

The layers are only read through ``layers[k]``, so a lazy loader may keep just a few in memory.
"""

from __future__ import annotations

import itertools
import logging
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from pipeline.errors import ParameterError

from .placement import Placement, place_tiles
from .registration import PairMatch, null_threshold, register_pair, sift_features, similarity

logger = logging.getLogger(__name__)

__all__ = ["Alignment", "align_tiles", "footprint_overlap", "tile_hint"]


@dataclass
class Alignment:
    """Everything the alignment found, for the stitch and its report."""

    placement: Placement
    matches: list[PairMatch]
    threshold: float
    null_scores: np.ndarray
    candidates: list[tuple[int, int]] = field(default_factory=list)
    thresholds: dict[str, float] = field(default_factory=dict)


def tile_hint(position: Sequence[float] | None, rotation: float | None, shape: tuple[int, int]) -> np.ndarray | None:
    """Approximate tile -> mosaic transform from ``campaign.json``'s hints (None without a position).

    As the simulator writes them: ``position`` = (x, y) of the *unrotated* tile's origin in the mosaic,
    ``rotation`` = degrees by which the tile's image shows the surface turned counter-clockwise (as
    displayed) about the tile's centre. The tile's axes are then turned clockwise in the mosaic, so
    the transform is ``similarity(angle=-rotation)`` about the centre.
    """
    if position is None:
        return None
    h, w = int(shape[0]), int(shape[1])
    t = similarity(angle=-float(rotation or 0.0))
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    t[:2, 2] = np.array([float(position[0]), float(position[1])]) + centre - t[:2, :2] @ centre
    return t


def footprint_overlap(shape_i, shape_j, transform_ij) -> tuple[int, int]:
    """Rows and cols of the bounding box of tile j's footprint inside tile i (0, 0 if none)."""
    h, w = shape_j
    corners = np.array([[0, 0, 1], [w, 0, 1], [0, h, 1], [w, h, 1]], float).T
    xy = (np.asarray(transform_ij, float) @ corners)[:2]
    cols = min(shape_i[1], xy[0].max()) - max(0, xy[0].min())
    rows = min(shape_i[0], xy[1].max()) - max(0, xy[1].min())
    if rows <= 0 or cols <= 0:
        return 0, 0
    return int(np.floor(rows)), int(np.floor(cols))


def align_tiles(layers: Sequence[np.ndarray], *, hints: Sequence[np.ndarray | None] | None = None,
                min_overlap: int = 16, max_residual: float = 1.0, n_null: int = 40,
                null_quantile: float = 0.99, min_score: float = 0.2, root: int | None = None,
                max_shift: float | None = None,
                progress: Callable[[float, str], None] | None = None, seed: int = 0,
                fallback: bool = True, feature_cache: int = 6) -> Alignment:
    """Register the tiles and solve their placement.

    Parameters
    ----------
    layers : sequence of (row, col) float32 arrays
        Registration layers (:func:`~.registration.registration_layer`), indexable lazily.
    hints : sequence of (3, 3) arrays or None, optional
        Approximate tile -> mosaic transforms (position and rotation from the campaign); ``None``
        for a tile without one (its pairs are found by feature matching).
    min_overlap : int
        Smallest overlap (pixels, in both directions) a pair must have to be joined.
    max_residual : float
        Pairs whose residual in the global solve exceeds this (pixels) are dropped.
    n_null, null_quantile, min_score
        The statistical threshold (:func:`~.registration.null_threshold`).
    max_shift : float, optional
        How far (pixels) the true shift of a hinted pair may be from its hint. Default: 40 % of the
        smaller side of the expected overlap (at least 5): a mosaic's repetitive texture makes
        false correlation peaks further away.
    root : int, optional
        Tile fixing the mosaic frame (its hint, or identity, is kept exactly).
    fallback : bool
        When a hinted pair whose expected overlap is at least 10 % of a tile scores below the
        threshold, also try feature matching (the hint may be too far off); the better of the two
        is kept and must still pass the threshold.
    feature_cache : int
        SIFT features kept for this many tiles at once.

    Returns
    -------
    Alignment
    """
    n = len(layers)
    if n < 1:
        raise ParameterError("no tiles to align")
    if min_overlap < 4:
        raise ParameterError(f"min_overlap must be >= 4 pixels, got {min_overlap!r}")
    hints = list(hints) if hints is not None else [None] * n
    if len(hints) != n:
        raise ParameterError(f"{len(hints)} hints for {n} tiles; give one per tile (None where unknown)")
    report = progress or (lambda f, s: None)
    shapes = [tuple(int(v) for v in layers[k].shape[-2:]) for k in range(n)]

    # 1. candidate pairs
    candidates, seeds, sizes = [], {}, []
    for i, j in itertools.combinations(range(n), 2):
        if hints[i] is not None and hints[j] is not None:
            t_ij = np.linalg.inv(hints[i]) @ hints[j]
            rows, cols = footprint_overlap(shapes[i], shapes[j], t_ij)
            if rows >= min_overlap and cols >= min_overlap:
                candidates.append((i, j))
                seeds[(i, j)] = t_ij
                sizes.append((rows, cols))
        else:
            candidates.append((i, j))
            seeds[(i, j)] = None
    default_strip = (max(min_overlap, min(s[0] for s in shapes) // 4),
                     max(min_overlap, min(s[1] for s in shapes) // 4))
    logger.info("%d tiles, %d candidate pairs", n, len(candidates))

    # 2. thresholds from random non-overlapping strips, one per size of overlap (rounded to 8 px):
    #    smaller windows reach higher chance correlations
    def radius(size):
        return float(max_shift) if max_shift is not None else max(5.0, 0.4 * min(size))

    nulls: dict[tuple[int, int], tuple[float, np.ndarray]] = {}

    def threshold_for(size):
        key = tuple(int(max(8, 8 * round(v / 8))) for v in size)
        if key not in nulls:
            nulls[key] = null_threshold(layers, shape=key, n=n_null, quantile=null_quantile, minimum=min_score,
                                        search=radius(key), seed=seed)
            logger.info("acceptance threshold %.3f for %s overlaps (null median %.3f)", nulls[key][0], key,
                        float(np.median(nulls[key][1])) if nulls[key][1].size else float("nan"))
        return nulls[key][0]

    report(0.05, "threshold")

    # 3. pairwise registration
    features: OrderedDict[int, tuple] = OrderedDict()

    def feats(k):
        # SIFT features of a few tiles at a time (a tile's are megabytes: keep memory bounded)
        if k in features:
            features.move_to_end(k)
        else:
            features[k] = sift_features(layers[k])
            while len(features) > feature_cache:
                features.popitem(last=False)
        return features[k]

    matches: list[PairMatch] = []
    for step, (i, j) in enumerate(candidates):
        seed_t = seeds[(i, j)]
        ref, mov = layers[i], layers[j]
        size = footprint_overlap(shapes[i], shapes[j], seed_t) if seed_t is not None else None
        if seed_t is None:
            match = register_pair(ref, mov, features=(feats(i), feats(j)), i=i, j=j)
        else:
            match = register_pair(ref, mov, hint=seed_t, i=i, j=j, search=radius(size))
            big = size[0] * size[1] >= 0.1 * min(shapes[i][0] * shapes[i][1], shapes[j][0] * shapes[j][1])
            if match is not None and match.score <= threshold_for(size) and fallback and big:
                # the hint may be too far off for phase correlation: try features
                other = register_pair(ref, mov, features=(feats(i), feats(j)), i=i, j=j)
                if other is not None and other.score > match.score:
                    match = other
        report(0.05 + 0.9 * (step + 1) / max(1, len(candidates)), f"register {i}-{j}")
        if match is None:
            continue
        rows, cols = footprint_overlap(shapes[i], shapes[j], match.transform)
        threshold = threshold_for(size or ((rows, cols) if rows and cols else default_strip))
        match.extra["threshold"] = threshold
        if rows < min_overlap or cols < min_overlap:
            match.reason = f"overlap {rows} x {cols} px is below min_overlap={min_overlap}"
        elif match.score <= threshold:
            match.reason = f"score {match.score:.3f} <= threshold {threshold:.3f}"
        else:
            match.accepted = True
        if seed_t is None and not match.accepted and match.inliers == 0:
            continue
        matches.append(match)
        logger.debug("pair %d-%d %s score %.3f %s", i, j, match.method, match.score, match.reason or "accepted")

    # 4. global placement
    root_transform = None
    if root is not None and hints[root] is not None:
        root_transform = hints[root]
    placement = place_tiles(n, matches, shapes, root=root, root_transform=root_transform,
                            max_residual=max_residual)
    r = placement.root
    if root_transform is None and hints[r] is not None:
        # express the mosaic in the hints' frame: the root sits exactly at its hint
        placement.transforms = {k: hints[r] @ t for k, t in placement.transforms.items()}
    report(1.0, "placement")
    if placement.unplaced:
        logger.warning("unplaced tiles: %s", placement.unplaced)
    if not nulls:
        threshold_for(default_strip)
    all_null = np.concatenate([v[1] for v in nulls.values()])
    return Alignment(placement=placement, matches=matches, threshold=max(v[0] for v in nulls.values()),
                     null_scores=all_null, candidates=candidates,
                     thresholds={f"{k[0]}x{k[1]}": v[0] for k, v in nulls.items()})
