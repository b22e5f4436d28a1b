"""The stitch's registration and harmonisation tasks, as they run on the dask workers: each reads
only the windows of the tiles it needs straight from the store (through
:mod:`workers.campaign.stitch_store`, which counts the bytes) and returns small dicts or matches,
never arrays.

* :func:`threshold_task`: the acceptance threshold of one size of overlap (random strips of a few
  tiles, :func:`stitching.align.threshold_for`);
* :func:`pair_task`: one candidate pair registered on the windows of the two tiles around their
  expected overlap (the whole tiles only when the pair has no hint, or its hint fails and feature
  matching is tried);
* :func:`gain_task`: one placed pair's luminance ratio over its overlap (:func:`stitching.harmonise.pair_ratio`);
* :func:`pair_batch_task`, :func:`gain_batch_task`: a few of those pairs in one task (the pairs of
  neighbouring tiles: their windows decoded once by the process, fewer tasks for the scheduler).

The chunk tasks (blend, pyramid) are in :mod:`workers.campaign.stitch_tasks`.
"""

from __future__ import annotations

import time
from collections import OrderedDict

import numpy as np

from pipeline.rbf import model_of
from stitching.align import AlignParams, Features, Thresholds, footprint_overlap, register_candidate, threshold_for
from stitching.harmonise import overlap_points, pair_ratio, tile_directions
from stitching.registration import registration_layer
from workers.campaign.stitch_store import on_worker, read_windows

__all__ = ["threshold_task", "pair_task", "gain_task", "pair_batch_task", "gain_batch_task"]

# ---------------------------------------------------------------------------------- registration

class _StoreLayers:
    """Registration layers of whole tiles read from the store on demand (a few kept: bounded memory)."""

    def __init__(self, tiles: list[dict], options, sigma: float, cache: int = 3):
        self.tiles, self.options, self.sigma, self.size = tiles, options, sigma, cache
        self.cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self.read = 0

    def __len__(self) -> int:
        return len(self.tiles)

    def window(self, k: int, box=None) -> np.ndarray:
        """Tile ``k``'s registration layer over ``box`` (r0, r1, c0, c1; default the whole tile)."""
        return self.windows([(k, box)])[0]

    def windows(self, wanted) -> list[np.ndarray]:
        """The registration layers of tiles ``k`` over their ``box`` for each ``(k, box)``, read at once."""
        boxes = [(self.tiles[k], box or (0, self.tiles[k]["shape"][0], 0, self.tiles[k]["shape"][1]))
                 for k, box in wanted]
        images, read = read_windows([(t["url"], t["token"], t["reg"], (Ellipsis, slice(r0, r1), slice(c0, c1)))
                                     for t, (r0, r1, c0, c1) in boxes], self.options)
        self.read += read
        return [registration_layer(image, sigma=self.sigma, exclude=[(cx - c0, cy - r0, r) for cx, cy, r in t["exclude"]])
                for image, (t, (r0, _, c0, _)) in zip(images, boxes)]

    def __getitem__(self, k: int) -> np.ndarray:
        k = int(k)
        if k not in self.cache:
            self.cache[k] = self.window(k)
            while len(self.cache) > self.size:
                self.cache.popitem(last=False)
        self.cache.move_to_end(k)
        return self.cache[k]


def threshold_task(tiles: list[dict], options, key, params: dict, sigma: float) -> dict:
    """The null threshold of overlaps of ``key`` (rows, cols) px from a few of ``tiles``."""
    on_worker()
    t0 = time.perf_counter()
    layers = _StoreLayers(tiles, options, sigma)
    threshold, scores = threshold_for(layers, tuple(key), AlignParams(**params))
    return {"key": tuple(key), "threshold": threshold, "scores": scores, "seconds": time.perf_counter() - t0,
            "read": layers.read, "written": 0}


def _window_around(shape_a, shape_b, t_ab, margin: int) -> tuple[int, int, int, int]:
    """The box (r0, r1, c0, c1) of tile a holding tile b's footprint (``t_ab``: b -> a) and ``margin``."""
    h, w = shape_b
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], float).T
    xy = (np.asarray(t_ab, float) @ corners)[:2]
    c0 = max(0, int(np.floor(xy[0].min())) - margin)
    c1 = min(shape_a[1], int(np.ceil(xy[0].max())) + 1 + margin)
    r0 = max(0, int(np.floor(xy[1].min())) - margin)
    r1 = min(shape_a[0], int(np.ceil(xy[1].max())) + 1 + margin)
    return r0, r1, c0, c1


def _shift(box) -> np.ndarray:
    return np.array([[1.0, 0, -box[2]], [0, 1.0, -box[0]], [0, 0, 1.0]])


def pair_task(tiles: dict, options, i: int, j: int, seed_t, known: dict, params: dict, sigma: float):
    """Register tile ``j`` onto tile ``i`` (``tiles``: index -> tile spec); returns
    ``(PairMatch or None, info)``. ``known``: the thresholds already measured, by size."""
    on_worker()
    t0 = time.perf_counter()
    p = AlignParams(**params)
    order = sorted(tiles)
    layers = _StoreLayers([tiles[k] for k in order], options, sigma, cache=2)
    index = {k: n for n, k in enumerate(order)}
    shapes = {k: tuple(tiles[k]["shape"]) for k in tiles}

    class _ByIndex:  # the pair's whole layers, by tile index (read only if feature matching is tried)
        def __getitem__(self, k):
            return layers[index[k]]

    whole = _ByIndex()
    thresholds = Thresholds(None, p, known=known, compute=lambda key: threshold_for(
        _StoreLayers([tiles[k] for k in order], options, sigma), key, p))
    windows = None
    if seed_t is not None:
        seed_t = np.asarray(seed_t, float)
        size = footprint_overlap(shapes[i], shapes[j], seed_t)
        # the high-pass (4 sigma each side) and the search reach this far outside the overlap
        margin = int(np.ceil(4 * sigma + p.search(size))) + 8
        box_i = _window_around(shapes[i], shapes[j], seed_t, margin)
        box_j = _window_around(shapes[j], shapes[i], np.linalg.inv(seed_t), margin)
        windows = (*layers.windows([(index[i], box_i), (index[j], box_j)]), _shift(box_i), _shift(box_j))
    match = register_candidate(whole, shapes, i, j, seed_t, thresholds, Features(whole, 2), p, windows=windows)
    return match, {"seconds": time.perf_counter() - t0, "read": layers.read, "written": 0}


def _sample_box(shape, pts: np.ndarray) -> tuple:
    """The selection of a (C, Y, X) or (Y, X) array of tile ``shape`` (rows, cols) that holds the
    points ``pts`` (2, n) = (x, y) and their bilinear neighbours."""
    xs, ys = pts
    h, w = shape
    x0, x1 = max(0, int(np.floor(xs.min()))), min(w, int(np.ceil(xs.max())) + 2)
    y0, y1 = max(0, int(np.floor(ys.min()))), min(h, int(np.ceil(ys.max())) + 2)
    return (Ellipsis, slice(y0, y1), slice(x0, x1))


def _sample(window: np.ndarray, selection: tuple, pts: np.ndarray) -> np.ndarray:
    """Bilinear samples (float64) at points ``pts`` (2, n) = (x, y) of the tile's window read at
    ``selection`` (:func:`_sample_box`): (C, n) or (n,). Every plane at once, with the arithmetic of
    ``scipy.ndimage.map_coordinates(order=1, mode="nearest")`` (its weights and the order of its
    sums), so the samples are equal to its, bit for bit."""
    xs, ys = pts[0] - selection[2].start, pts[1] - selection[1].start
    win = np.asarray(window)
    planes = win.reshape((-1,) + win.shape[-2:])
    h, w = planes.shape[-2:]
    x0, y0 = np.floor(xs), np.floor(ys)
    wx0, wy0 = 1.0 - (xs - x0), 1.0 - (ys - y0)
    wx1, wy1 = 1.0 - wx0, 1.0 - wy0
    x0, y0 = x0.astype(np.intp), y0.astype(np.intp)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)

    def at(yy, xx):
        return planes[:, yy, xx].astype(np.float64)

    out = at(y0, x0) * wy0 * wx0 + at(y0, x1) * wy0 * wx1 + at(y1, x0) * wy1 * wx0 + at(y1, x1) * wy1 * wx1
    return out if win.ndim == 3 else out[0]


def gain_task(tile_i: dict, tile_j: dict, options, transform_ij, angle_i: float, angle_j: float, basis: str) -> dict:
    """The luminance ratio of tiles i and j over their overlap (the pair's ``transform_ij``: j -> i)."""
    on_worker()
    t0 = time.perf_counter()
    pts = overlap_points(tuple(tile_i["shape"]), tuple(tile_j["shape"]), np.asarray(transform_ij, float),
                         exclude_i=tile_i["exclude"], exclude_j=tile_j["exclude"])
    ratio, count, n_lights, read = float("nan"), 0, 0, 0
    if pts is not None:
        pairs = (tile_i, tile_j)
        model = model_of({"basis": basis, "basis_model": tile_i.get("model")})
        names = ("coefficients", "rgb", "g2", "mean") if model is not None else ("coefficients", "g2", "mean")
        wanted = [(t, n, pt, _sample_box(t["shape"], pt)) for t, pt in zip(pairs, pts) for n in names if n in t["layers"]]
        windows, read = read_windows([(t["url"], t["token"], n, box) for t, n, _, box in wanted], options)
        samples = [{n: _sample(w, box, pt) for (t, n, pt, box), w in zip(wanted, windows) if t is tile} for tile in pairs]
        ratio, count, n_lights = pair_ratio(
            samples[0], samples[1], lights_i=tile_directions(tile_i["lights"], tile_i["positions"], angle_i),
            lights_j=tile_directions(tile_j["lights"], tile_j["positions"], angle_j), angle_i=angle_i,
            angle_j=angle_j, basis=basis, scale_i=tile_i["scale"], scale_j=tile_j["scale"], model=model)
    return {"ratio": ratio, "pixels": count, "lights": n_lights, "seconds": time.perf_counter() - t0,
            "read": read, "written": 0}


def _summed(infos) -> dict:
    return {k: sum(i[k] for i in infos) for k in ("seconds", "read", "written")}


def pair_batch_task(tiles: dict, options, pairs: list, params: dict, sigma: float, *found) -> tuple[list, dict]:
    """Register each ``(i, j, seed_t)`` of ``pairs`` (:func:`pair_task`; ``tiles``: index -> spec of
    the tiles they name), one task for a few pairs sharing tiles; ``found``: the :func:`threshold_task`
    results of the sizes of overlap they need. Returns ``([PairMatch or None], info)``."""
    known = {tuple(r["key"]): (r["threshold"], r["scores"]) for r in found}
    done = [pair_task({i: tiles[i], j: tiles[j]}, options, i, j, seed_t, known, params, sigma)
            for i, j, seed_t in pairs]
    return [m for m, _ in done], _summed([info for _, info in done])


def gain_batch_task(tiles: dict, options, pairs: list, basis: str) -> tuple[list, dict]:
    """The ratio of each ``(i, j, transform_ij, angle_i, angle_j)`` of ``pairs`` (:func:`gain_task`),
    one task for a few pairs sharing tiles. Returns ``([gain_task's dict], info)``."""
    done = [gain_task(tiles[i], tiles[j], options, t, a_i, a_j, basis) for i, j, t, a_i, a_j in pairs]
    return done, _summed(done)
