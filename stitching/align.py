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
from .features import sift_features
from .registration import PairMatch, null_threshold, register_pair, similarity

logger = logging.getLogger(__name__)

__all__ = ["AlignParams", "Alignment", "align_tiles", "candidate_pairs", "footprint_overlap", "judge_and_place",
           "register_candidate", "threshold_for", "tile_hint"]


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


@dataclass(frozen=True)
class AlignParams:
    """How :func:`align_tiles` judges and places pairs.

    Attributes
    ----------
    min_overlap : int
        Smallest overlap (pixels, in both directions) a pair must have to be joined.
    max_residual : float
        Pairs whose residual in the global solve exceeds this (pixels) are dropped.
    n_null, null_quantile, min_score
        The statistical threshold (:func:`~.registration.null_threshold`).
    max_shift : float or None
        How far (pixels) the true shift of a hinted pair may be from its hint. Default: 40 % of the
        smaller side of the expected overlap (at least 5): a mosaic's repetitive texture makes
        false correlation peaks further away.
    root : int or None
        Tile fixing the mosaic frame (its hint, or identity, is kept exactly).
    fallback : bool
        When a hinted pair whose expected overlap is at least 10 % of a tile scores below the
        threshold, also try feature matching (the hint may be too far off); the better of the two
        is kept and must still pass the threshold.
    feature_cache : int
        SIFT features kept for this many tiles at once.
    seed : int
        Of the random null strips.
    """

    min_overlap: int = 16
    max_residual: float = 1.0
    n_null: int = 40
    null_quantile: float = 0.99
    min_score: float = 0.2
    max_shift: float | None = None
    root: int | None = None
    fallback: bool = True
    feature_cache: int = 6
    seed: int = 0

    def search(self, size) -> float:
        """How far from its hint a pair with an expected overlap of ``size`` is searched (pixels)."""
        return float(self.max_shift) if self.max_shift is not None else max(5.0, 0.4 * min(size))


def align_tiles(layers: Sequence[np.ndarray], *, hints: Sequence[np.ndarray | None] | None = None,
                params: AlignParams | None = None, progress: Callable[[float, str], None] | None = None) -> Alignment:
    """Register the tiles and solve their placement.

    Parameters
    ----------
    layers : sequence of (row, col) float32 arrays
        Registration layers (:func:`~.registration.registration_layer`), indexable lazily.
    hints : sequence of (3, 3) arrays or None, optional
        Approximate tile -> mosaic transforms (position and rotation from the campaign); ``None``
        for a tile without one (its pairs are found by feature matching).
    params : AlignParams, optional
    progress : callable(fraction, step), optional

    Returns
    -------
    Alignment
    """
    p = params if params is not None else AlignParams()
    n = len(layers)
    if n < 1:
        raise ParameterError("no tiles to align")
    if p.min_overlap < 4:
        raise ParameterError(f"min_overlap must be >= 4 pixels, got {p.min_overlap!r}")
    hints = list(hints) if hints is not None else [None] * n
    if len(hints) != n:
        raise ParameterError(f"{len(hints)} hints for {n} tiles; give one per tile (None where unknown)")
    report = progress or (lambda f, s: None)
    shapes = [tuple(int(v) for v in layers[k].shape[-2:]) for k in range(n)]

    candidates = candidate_pairs(shapes, hints, p.min_overlap)
    logger.info("%d tiles, %d candidate pairs", n, len(candidates))
    thresholds = Thresholds(layers, p)
    report(0.05, "threshold")
    features = Features(layers, p.feature_cache)
    found = []
    for step, ((i, j), seed_t) in enumerate(candidates.items()):
        found.append(register_candidate(layers, shapes, i, j, seed_t, thresholds, features, p))
        report(0.05 + 0.9 * (step + 1) / max(1, len(candidates)), f"register {i}-{j}")
    alignment = judge_and_place(found, candidates, shapes, hints, thresholds, p)
    report(1.0, "placement")
    return alignment


def judge_and_place(found: Sequence[PairMatch | None], candidates: dict, shapes, hints, thresholds,
                    p: AlignParams) -> Alignment:
    """Steps 4 and 5: judge each registered candidate (``found``, in the order of ``candidates``;
    None where nothing was found) and solve the placement on the accepted pairs."""
    default_strip = (max(p.min_overlap, min(s[0] for s in shapes) // 4),
                     max(p.min_overlap, min(s[1] for s in shapes) // 4))
    matches: list[PairMatch] = []
    for ((i, j), seed_t), match in zip(candidates.items(), found):
        if match is None:
            continue
        _judge(match, shapes, seed_t, thresholds, default_strip, p.min_overlap)
        if seed_t is None and not match.accepted and match.inliers == 0:
            continue
        matches.append(match)
        logger.debug("pair %d-%d %s score %.3f %s", i, j, match.method, match.score, match.reason or "accepted")
    placement = _place(len(shapes), matches, shapes, hints, p)
    if not thresholds.nulls:
        thresholds(default_strip)
    nulls = thresholds.nulls
    return Alignment(placement=placement, matches=matches, threshold=max(v[0] for v in nulls.values()),
                     null_scores=np.concatenate([v[1] for v in nulls.values()]), candidates=list(candidates),
                     thresholds={f"{k[0]}x{k[1]}": v[0] for k, v in nulls.items()})


def candidate_pairs(shapes, hints, min_overlap: int) -> dict[tuple[int, int], np.ndarray | None]:
    """Step 1: pairs to register, each with its expected transform j -> i (None: no hint, features).

    Tiles both hinted are a pair when their approximate footprints overlap by ``min_overlap``.
    """
    candidates = {}
    for i, j in itertools.combinations(range(len(shapes)), 2):
        if hints[i] is not None and hints[j] is not None:
            t_ij = np.linalg.inv(hints[i]) @ hints[j]
            rows, cols = footprint_overlap(shapes[i], shapes[j], t_ij)
            if rows >= min_overlap and cols >= min_overlap:
                candidates[(i, j)] = t_ij
        else:
            candidates[(i, j)] = None
    return candidates


class Thresholds:
    """Step 2: acceptance thresholds from random non-overlapping strips, one per size of overlap
    (rounded to 8 px; smaller windows reach higher chance correlations), made when first needed."""

    def __init__(self, layers, params: AlignParams, known: dict | None = None, compute: Callable | None = None):
        self.layers, self.params = layers, params
        self.nulls: dict[tuple[int, int], tuple[float, np.ndarray]] = dict(known or {})
        self.compute = compute or (lambda key: threshold_for(self.layers, key, self.params))

    @staticmethod
    def key(size) -> tuple[int, int]:
        return tuple(int(max(8, 8 * round(v / 8))) for v in size)

    def __call__(self, size) -> float:
        key = self.key(size)
        if key not in self.nulls:
            self.nulls[key] = self.compute(key)
            logger.info("acceptance threshold %.3f for %s overlaps (null median %.3f)", self.nulls[key][0], key,
                        float(np.median(self.nulls[key][1])) if self.nulls[key][1].size else float("nan"))
        return self.nulls[key][0]


def threshold_for(layers, key: tuple[int, int], p: AlignParams) -> tuple[float, np.ndarray]:
    """The null threshold (and scores) for overlaps of ``key`` (rows, cols) px."""
    return null_threshold(layers, shape=key, n=p.n_null, quantile=p.null_quantile, minimum=p.min_score,
                          search=p.search(key), seed=p.seed)


class Features:
    """SIFT features of a few tiles at a time (a tile's are megabytes: memory stays bounded)."""

    def __init__(self, layers, size: int):
        self.layers, self.size = layers, size
        self.cache: OrderedDict[int, tuple] = OrderedDict()

    def __getitem__(self, k: int):
        if k in self.cache:
            self.cache.move_to_end(k)
        else:
            self.cache[k] = sift_features(self.layers[k])
            while len(self.cache) > self.size:
                self.cache.popitem(last=False)
        return self.cache[k]


def register_candidate(layers, shapes, i, j, seed_t, thresholds, features, p: AlignParams,
                       windows=None) -> PairMatch | None:
    """Step 3: register one pair: phase correlation near its hint, else (or if that scores below the
    threshold on a large expected overlap) feature matching on the whole layers.

    ``windows``, for a hinted pair: ``(ref, mov, shift_i, shift_j)``, the two registration layers
    cut to the windows around their overlap and the (3, 3) translations of each tile's pixels into
    its window; the phase correlation then reads only those (default: the whole ``layers``).
    """
    if seed_t is None:
        return register_pair(layers[i], layers[j], features=(features[i], features[j]), i=i, j=j)
    size = footprint_overlap(shapes[i], shapes[j], seed_t)
    if windows is None:
        match = register_pair(layers[i], layers[j], hint=seed_t, i=i, j=j, search=p.search(size))
    else:
        ref, mov, shift_i, shift_j = windows
        match = register_pair(ref, mov, hint=shift_i @ seed_t @ np.linalg.inv(shift_j), i=i, j=j,
                              search=p.search(size))
        if match is not None:
            match.transform = np.linalg.inv(shift_i) @ match.transform @ shift_j
    big = size[0] * size[1] >= 0.1 * min(shapes[i][0] * shapes[i][1], shapes[j][0] * shapes[j][1])
    if match is not None and match.score <= thresholds(size) and p.fallback and big:
        other = register_pair(layers[i], layers[j], features=(features[i], features[j]), i=i, j=j)  # the hint may be too far off
        if other is not None and other.score > match.score:
            match = other
    return match


def _judge(match: PairMatch, shapes, seed_t, thresholds: Thresholds, default_strip, min_overlap: int) -> None:
    """Step 4: accept a pair whose overlap is large enough and whose score beats its threshold."""
    i, j = match.i, match.j
    rows, cols = footprint_overlap(shapes[i], shapes[j], match.transform)
    size = footprint_overlap(shapes[i], shapes[j], seed_t) if seed_t is not None else None
    threshold = thresholds(size or ((rows, cols) if rows and cols else default_strip))
    match.extra["threshold"] = threshold
    if rows < min_overlap or cols < min_overlap:
        match.reason = f"overlap {rows} x {cols} px is below min_overlap={min_overlap}"
    elif match.score <= threshold:
        match.reason = f"score {match.score:.3f} <= threshold {threshold:.3f}"
    else:
        match.accepted = True


def _place(n: int, matches, shapes, hints, p: AlignParams) -> Placement:
    """Step 5: the global placement on the graph of accepted pairs, in the hints' frame."""
    root_transform = hints[p.root] if p.root is not None and hints[p.root] is not None else None
    placement = place_tiles(n, matches, shapes, root=p.root, root_transform=root_transform,
                            max_residual=p.max_residual)
    r = placement.root
    if root_transform is None and hints[r] is not None:
        # express the mosaic in the hints' frame: the root sits exactly at its hint
        placement.transforms = {k: hints[r] @ t for k, t in placement.transforms.items()}
    if placement.unplaced:
        logger.warning("unplaced tiles: %s", placement.unplaced)
    return placement
