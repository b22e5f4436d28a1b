"""Pairwise registration of the tiles of a campaign.

Registration runs on a layer that does not depend on the light: the mean value (MV) of the
luminance or the albedo luminance of a fitted tile, high-passed so that the slow fall-off of a
near light and the exposure of the tile do not matter (:func:`registration_layer`).

Two estimators, as in ASHLAR [1]_ for the translation and as in panorama stitching for the rest:

* :func:`register_pair` with a ``hint``: the moving tile is resampled into the reference tile's frame
  by the approximate transform (integer translation, exact for rotations by multiples of 90
  degrees), and the remaining shift is measured by phase correlation with sub-pixel upsampling
  [2]_ (two passes, the second on the corrected overlap).
* :func:`register_pair` without a hint: SIFT key points, Lowe's ratio test, and a similarity
  transform (rotation, uniform scale, translation) by RANSAC (:mod:`stitching.features`), then
  refined as above.

A match is accepted when the normalised cross-correlation (NCC) of the overlap, after alignment,
exceeds a threshold measured on pairs of random *non-overlapping* strips registered in the same way
(:func:`null_threshold`): what phase correlation scores when there is nothing to find.

Transforms are 3 x 3 matrices acting on homogeneous pixel coordinates ``(x, y, 1) = (col, row, 1)``.
A pairwise transform ``T_ij`` maps pixel coordinates of tile ``j`` into pixel coordinates of tile ``i``.

References
----------
.. [1] Muhlich J. L. et al., "Stitching and registering highly multiplexed whole-slide images of
       tissues and tumors using ASHLAR", Bioinformatics 38 (2022).
.. [2] Guizar-Sicairos M., Thurman S. T., Fienup J. R., "Efficient subpixel image registration
       algorithms", Optics Letters 33 (2008).
.. [3] Evangelidis G. D., Psarakis E. Z., "Parametric image alignment using enhanced correlation
       coefficient maximization", IEEE TPAMI 30 (2008).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from skimage.registration import phase_cross_correlation

from pipeline.errors import ParameterError

from .features import sift_features, sift_transform

__all__ = [
    "PairMatch",
    "registration_layer",
    "similarity",
    "transform_angle",
    "register_pair",
    "overlap_score",
    "null_threshold",
]


@dataclass
class PairMatch:
    """The result of registering tile ``j`` onto tile ``i``.

    Attributes
    ----------
    i, j : int
        Tile indices (reference, moving).
    transform : (3, 3) ndarray
        Maps pixel coordinates ``(col, row, 1)`` of tile ``j`` into those of tile ``i``.
    score : float
        NCC of the overlap after alignment, in [-1, 1].
    overlap : int
        Number of overlapping pixels the score was computed on.
    method : str
        ``"phase"`` (seeded phase correlation) or ``"sift"`` (features, then phase correlation).
    accepted : bool
        Set by the caller once the score is compared with the threshold.
    reason : str
        Why a match was refused (empty when accepted).
    """

    i: int
    j: int
    transform: np.ndarray
    score: float
    overlap: int
    method: str
    accepted: bool = False
    reason: str = ""
    inliers: int = 0
    extra: dict = field(default_factory=dict)


def _as_float(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype == np.float32 or image.dtype == np.float64:
        return image
    return image.astype(np.float32 if image.dtype.itemsize <= 2 else np.float64)


def registration_layer(image: np.ndarray, *, sigma: float = 8.0, smooth: float = 0.7,
                       exclude=()) -> np.ndarray:
    """High-passed, standardised, light-independent layer for registration.

    Parameters
    ----------
    image : (row, col) or (C, row, col) array
        The mean value (MV) layer, an albedo or luminance layer; channel-first colour is averaged.
    sigma : float
        Gaussian sigma (pixels) of the low-pass that is subtracted: removes exposure and near-light
        fall-off, which vary slowly. Must be > 0.
    smooth : float
        Gaussian sigma (pixels) of a light smoothing against pixel noise (0 to skip).
    exclude : sequence of (cx, cy, r)
        Discs (pixels: col, row, radius) that are not the surface (calibration spheres): filled with
        the median before the high-pass and set to exactly 0 after it. A pixel exactly 0 counts as
        "no data" in :func:`overlap_score`.

    Returns
    -------
    (row, col) float32 array
        Zero mean, unit standard deviation (all zeros if the input is constant). Non-finite input
        pixels become 0.
    """
    if sigma <= 0:
        raise ParameterError(f"registration sigma must be > 0 pixels, got {sigma!r}")
    image = _as_float(image)
    if image.ndim == 3:
        image = image.mean(axis=0)
    if image.ndim != 2:
        raise ParameterError(f"registration layer must be (row, col) or (C, row, col), got shape {image.shape}")
    image = np.where(np.isfinite(image), image, 0.0).astype(np.float32)
    masked = np.zeros(image.shape, bool)
    if len(exclude):
        yy, xx = np.mgrid[:image.shape[0], :image.shape[1]]
        for cx, cy, r in exclude:
            masked |= (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r
        if masked.all():
            return np.zeros(image.shape, np.float32)
        image = np.where(masked, np.median(image[~masked]), image)
    high = image - _gaussian(image, sigma)
    if smooth > 0:
        high = _gaussian(high, smooth)
    high = high - high[~masked].mean()
    std = float(high[~masked].std())
    if std > 0:
        high /= std
    high[masked] = 0.0
    return high.astype(np.float32)


def _gaussian(image: np.ndarray, sigma: float) -> np.ndarray:
    """``image`` (float32) low-passed by a Gaussian of ``sigma`` pixels: scipy.ndimage's
    ``gaussian_filter`` (kernel radius ``4 sigma``, mode ``reflect``) by OpenCV's separable filter,
    equal to it within float32 rounding."""
    radius = int(4.0 * float(sigma) + 0.5)
    kernel = cv2.getGaussianKernel(2 * radius + 1, float(sigma))
    return cv2.sepFilter2D(np.ascontiguousarray(image, np.float32), -1, kernel, kernel, borderType=cv2.BORDER_REFLECT)


def similarity(*, angle: float = 0.0, scale: float = 1.0, tx: float = 0.0, ty: float = 0.0) -> np.ndarray:
    """A similarity transform of pixel coordinates ``(col, row)``.

    ``angle`` is in degrees, counter-clockwise **as seen on screen** (the y-up frame of the lights),
    which in ``(col, row)`` coordinates (row down) is the matrix
    ``scale * [[cos a, sin a], [-sin a, cos a]]``.

    Returns
    -------
    (3, 3) float64 array
    """
    a = np.deg2rad(angle)
    c, s = np.cos(a) * scale, np.sin(a) * scale
    return np.array([[c, s, tx], [-s, c, ty], [0.0, 0.0, 1.0]])


def transform_angle(transform: np.ndarray) -> float:
    """Rotation (degrees, counter-clockwise on screen) of a similarity transform (see :func:`similarity`)."""
    t = np.asarray(transform, dtype=float)
    return float(np.rad2deg(np.arctan2(t[0, 1] - t[1, 0], t[0, 0] + t[1, 1])))


def _warp_into(moving: np.ndarray, transform: np.ndarray, shape: tuple[int, int], origin: tuple[int, int]):
    """Resample ``moving`` onto the window of the reference grid starting at ``origin`` = (row, col).

    ``transform`` maps moving coordinates to reference coordinates. Returns (values, valid mask).
    """
    oy, ox = origin
    shift = np.array([[1.0, 0, -ox], [0, 1.0, -oy], [0, 0, 1.0]])
    m = (shift @ transform)[:2]
    size = (int(shape[1]), int(shape[0]))
    flags = cv2.INTER_LINEAR
    exact = np.allclose(m[:, :2], np.round(m[:, :2])) and np.allclose(m[:, 2], np.round(m[:, 2]))
    if exact:
        flags = cv2.INTER_NEAREST
    values = cv2.warpAffine(moving.astype(np.float32), m, size, flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    ones = np.ones(moving.shape, np.uint8)
    valid = cv2.warpAffine(ones, m, size, flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    if not exact:  # keep only pixels whose bilinear support is fully inside the tile
        valid = cv2.erode(valid, np.ones((3, 3), np.uint8))
    return values, valid.astype(bool)


def _overlap_box(ref_shape, mov_shape, transform):
    """Bounding box (r0, r1, c0, c1) on the reference grid of the moving tile's footprint."""
    h, w = mov_shape
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], float).T
    xy = (transform @ corners)[:2]
    c0 = max(0, int(np.floor(xy[0].min())))
    c1 = min(ref_shape[1], int(np.ceil(xy[0].max())) + 1)
    r0 = max(0, int(np.floor(xy[1].min())))
    r1 = min(ref_shape[0], int(np.ceil(xy[1].max())) + 1)
    return r0, r1, c0, c1


def _valid_rect(valid: np.ndarray):
    """Largest axis-aligned box of rows/cols that are fully valid (good for 90-degree multiples)."""
    rows = np.flatnonzero(valid.all(axis=1))
    cols = np.flatnonzero(valid.all(axis=0))
    if rows.size == 0 or cols.size == 0:
        rows = np.flatnonzero(valid.any(axis=1))
        cols = np.flatnonzero(valid.any(axis=0))
        if rows.size == 0 or cols.size == 0:
            return None
    return rows[0], rows[-1] + 1, cols[0], cols[-1] + 1


def overlap_score(reference: np.ndarray, moving: np.ndarray, transform: np.ndarray) -> tuple[float, int]:
    """NCC of the overlap of two registration layers under ``transform`` (moving -> reference).

    Returns
    -------
    score : float
        Normalised cross-correlation in [-1, 1] (0 when the overlap is empty or flat).
    n : int
        Number of overlapping pixels.
    """
    r0, r1, c0, c1 = _overlap_box(reference.shape, moving.shape, transform)
    if r1 - r0 < 2 or c1 - c0 < 2:
        return 0.0, 0
    warped, valid = _warp_into(moving, transform, (r1 - r0, c1 - c0), (r0, c0))
    ref = reference[r0:r1, c0:c1]
    valid &= (ref != 0) & (warped != 0)  # exactly 0: masked (see registration_layer)
    a = ref[valid].astype(np.float64)
    b = warped[valid].astype(np.float64)
    n = int(a.size)
    if n < 16:
        return 0.0, n
    a = a - a.mean()
    b = b - b.mean()
    den = np.sqrt((a * a).sum() * (b * b).sum())
    if den <= 0:
        return 0.0, n
    return float((a * b).sum() / den), n


def _phase_refine(reference, moving, transform, *, upsample: int, passes: int = 2,
                  search: float | None = None) -> np.ndarray:
    """Refine the translation of ``transform`` by phase correlation on the overlap (the shift
    limited to ``search`` pixels per pass when given)."""
    current = np.array(transform, dtype=float)
    for _ in range(passes):
        rounded = current.copy()
        rounded[:2, 2] = np.round(current[:2, 2])
        rounded[:2, :2] = np.where(np.isclose(rounded[:2, :2], np.round(rounded[:2, :2]), atol=1e-9),
                                   np.round(rounded[:2, :2]), rounded[:2, :2])
        box = _overlap_box(reference.shape, moving.shape, rounded)
        r0, r1, c0, c1 = box
        if r1 - r0 < 8 or c1 - c0 < 8:
            return current
        warped, valid = _warp_into(moving, rounded, (r1 - r0, c1 - c0), (r0, c0))
        rect = _valid_rect(valid)
        if rect is None:
            return current
        a0, a1, b0, b1 = rect
        if a1 - a0 < 8 or b1 - b0 < 8:
            return current
        ref = reference[r0:r1, c0:c1][a0:a1, b0:b1]
        mov = np.where(valid, warped, 0.0)[a0:a1, b0:b1]
        win = np.outer(np.hanning(ref.shape[0]), np.hanning(ref.shape[1])).astype(np.float32)
        ref = (ref - ref.mean()) * win
        mov = (mov - mov.mean()) * win
        if search is None:
            shift, _, _ = phase_cross_correlation(ref, mov, upsample_factor=upsample, normalization=None)
            dy, dx = float(shift[0]), float(shift[1])
        else:
            dy, dx = _peak_within(ref, mov, search)
        current = np.array([[1.0, 0, dx], [0, 1.0, dy], [0, 0, 1.0]]) @ rounded
    return current


def _peak_within(ref: np.ndarray, mov: np.ndarray, search: float) -> tuple[float, float]:
    """Shift (dy, dx) with ``ref(x) ~ mov(x - shift)``: the cross-correlation peak within ``search``
    pixels of zero, refined to sub-pixel by a parabola through the peak and its neighbours."""
    h, w = ref.shape
    corr = np.fft.irfft2(np.fft.rfft2(ref) * np.conj(np.fft.rfft2(mov)), s=(h, w))
    dy = np.fft.fftfreq(h) * h
    dx = np.fft.fftfreq(w) * w
    allowed = (np.abs(dy)[:, None] <= search) & (np.abs(dx)[None, :] <= search)
    masked = np.where(allowed, corr, -np.inf)
    iy, ix = np.unravel_index(int(np.argmax(masked)), corr.shape)

    def parabola(m1, c0, p1):
        den = m1 - 2 * c0 + p1
        return 0.0 if den >= 0 else float(np.clip(0.5 * (m1 - p1) / den, -0.5, 0.5))

    sy = parabola(corr[(iy - 1) % h, ix], corr[iy, ix], corr[(iy + 1) % h, ix])
    sx = parabola(corr[iy, (ix - 1) % w], corr[iy, ix], corr[iy, (ix + 1) % w])
    return float(dy[iy] + sy), float(dx[ix] + sx)


def _ecc_refine(reference, moving, transform, iterations: int = 100, motion: str = "euclidean"):
    """Refine a rigid transform by ECC maximisation [3]_ on the overlap (for free rotations).

    Returns the refined transform (moving -> reference), or ``transform`` unchanged when the
    overlap is too small or ECC does not converge.
    """
    # OpenCV's Euclidean ECC keeps cos(theta) > 0: first turn the moving tile (exactly) by the
    # multiple of 90 degrees nearest its rotation, so that the remaining angle is within 45 degrees
    k = int(round(transform_angle(transform) / 90.0)) % 4
    if k:
        turn = similarity(angle=-90.0 * k)  # turned-tile pixel -> moving pixel
        h, w = moving.shape
        th, tw = (h, w) if k == 2 else (w, h)
        corners = turn[:2, :2] @ np.array([[0, tw - 1, 0, tw - 1], [0, 0, th - 1, th - 1]], float)
        turn[:2, 2] = -np.round(corners.min(axis=1))
        turned = cv2.warpAffine(np.ascontiguousarray(moving, dtype=np.float32), turn[:2], (tw, th),
                                flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP)
        refined = _ecc_refine(reference, turned, transform @ turn, iterations, motion)
        return refined @ np.linalg.inv(turn)
    r0, r1, c0, c1 = _overlap_box(reference.shape, moving.shape, transform)
    if r1 - r0 < 16 or c1 - c0 < 16:
        return transform
    # ECC's warp maps template (reference window) coordinates to input (moving) coordinates
    shift = np.array([[1.0, 0, -c0], [0, 1.0, -r0], [0, 0, 1.0]])
    warp = np.linalg.inv(shift @ transform)[:2].astype(np.float32)
    template = np.ascontiguousarray(reference[r0:r1, c0:c1], dtype=np.float32)
    mask = np.ones(moving.shape, np.uint8)  # valid pixels of the input image
    try:
        _, warp = cv2.findTransformECC(template, np.ascontiguousarray(moving, dtype=np.float32), warp,
                                       cv2.MOTION_TRANSLATION if motion == "translation" else cv2.MOTION_EUCLIDEAN,
                                       (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, iterations, 1e-7),
                                       mask, 1)
    except cv2.error:
        return transform
    m = np.vstack([warp.astype(float), [0, 0, 1]])
    return np.linalg.inv(shift) @ np.linalg.inv(m)


def register_pair(reference: np.ndarray, moving: np.ndarray, *, hint: np.ndarray | None = None,
                  features=None, upsample: int = 50, snap_degrees: float = 0.05,
                  search: float | None = None, i: int = 0, j: int = 1) -> PairMatch | None:
    """Register ``moving`` (tile j) onto ``reference`` (tile i).

    Parameters
    ----------
    reference, moving : (row, col) float32 arrays
        Registration layers (:func:`registration_layer`).
    hint : (3, 3) array, optional
        Approximate transform moving -> reference (from the campaign's positions and rotations).
        Without it, SIFT + RANSAC gives the starting transform.
    features : tuple, optional
        ``(reference_features, moving_features)`` from :func:`sift_features`, to reuse them.
    upsample : int
        Sub-pixel factor of the phase correlation (1/upsample pixel resolution).
    search : float, optional
        Largest correction (pixels, each axis) of the starting transform's shift that phase
        correlation may find; None: anywhere in the overlap. A mosaic's repetitive texture gives
        false peaks far from the truth: with approximate positions, limit the search to their error.
    snap_degrees : float
        A rotation this close to a multiple of 90 degrees is made exact, and the shift refined by
        phase correlation; other rotations keep the ECC estimate.

    Returns
    -------
    PairMatch or None
        None when no starting transform could be found (no hint and too few feature matches).
        The match is not yet accepted: compare ``score`` with :func:`null_threshold`.
    """
    if upsample < 1:
        raise ParameterError(f"upsample must be >= 1, got {upsample!r}")
    inliers = 0
    if hint is not None:
        start = np.asarray(hint, dtype=float)
        method = "phase"
    else:
        rf, mf = features if features is not None else (sift_features(reference), sift_features(moving))
        start, inliers = sift_transform(rf, mf)
        if start is None:
            return None
        method = "sift"
    if method == "sift" and abs(np.sqrt(abs(np.linalg.det(start[:2, :2]))) - 1.0) < 2e-3:
        # free rotation at the same scale: refine rotation and shift together by ECC (Euclidean);
        # a scaled tile keeps the least-squares similarity of the RANSAC inliers
        refined = _ecc_refine(reference, moving, start)
        if np.all(np.isfinite(refined)):
            start = refined
    angle = transform_angle(start)
    scale = float(np.sqrt(abs(np.linalg.det(start[:2, :2]))))
    quarter = abs(angle / 90.0 - round(angle / 90.0)) * 90.0 < snap_degrees and abs(scale - 1.0) < 2e-3
    if quarter:
        # a rotation by a multiple of 90 degrees: make it exact, then refine the shift
        exact = similarity(angle=90.0 * (int(round(angle / 90.0)) % 4))
        exact[:2, 2] = start[:2, 2]
        start = exact
    if quarter or method == "phase":
        refined = _phase_refine(reference, moving, start, upsample=upsample, search=search)
        # phase correlation on a narrow, windowed overlap is good to a few tenths of a pixel;
        # ECC on the translation alone brings it to a few hundredths (kept if it stays close)
        polished = _ecc_refine(reference, moving, refined, motion="translation")
        if np.all(np.isfinite(polished)) and np.hypot(*(polished[:2, 2] - refined[:2, 2])) < 1.0:
            refined = polished
    else:
        refined = start
    score, n = overlap_score(reference, moving, refined)
    return PairMatch(i=i, j=j, transform=refined, score=score, overlap=n, method=method, inliers=inliers)


def null_threshold(layers, *, shape: tuple[int, int], n: int = 40, quantile: float = 0.99,
                   minimum: float = 0.2, search: float | None = None, max_tiles: int = 3,
                   seed: int = 0) -> tuple[float, np.ndarray]:
    """Acceptance threshold for a pairwise match, from random non-overlapping strips.

    Pairs of windows of ``shape`` are drawn at random, each pair from two disjoint places of one
    tile (so there is certainly nothing to register: two different tiles of a campaign may show the
    same place), registered like a real pair (phase correlation limited to ``search``, ECC polish),
    and scored by the NCC of the aligned overlap. The threshold is the ``quantile`` of those scores
    (at least ``minimum``), as ASHLAR does with the registration error of non-overlapping strips.

    Parameters
    ----------
    layers : sequence of (row, col) float32 arrays (``len`` and ``[k]``)
        Registration layers of the tiles.
    shape : (int, int)
        Window (rows, cols), typically the size of an expected overlap.
    search : float, optional
        The shift search radius used for real pairs.
    max_tiles : int
        Strips are drawn from this many tiles chosen at random.

    Returns
    -------
    threshold : float
    scores : (n,) float64 array
        The null scores, for the report.
    """
    if not 0 < quantile <= 1:
        raise ParameterError(f"quantile must be in (0, 1], got {quantile!r}")
    rng = np.random.default_rng(seed)
    # a few tiles suffice (and a lazy loader then keeps them all in its cache)
    chosen = rng.choice(len(layers), size=min(len(layers), max_tiles), replace=False)
    scores = []
    attempts = 0
    while len(scores) < n and attempts < 50 * n:
        attempts += 1
        a = layers[int(chosen[rng.integers(chosen.size)])]
        hh, ww = int(min(shape[0], a.shape[0])), int(min(shape[1], a.shape[1]))
        if hh > a.shape[0] // 2 and ww > a.shape[1] // 2:
            ww = a.shape[1] // 2  # two disjoint windows must fit (smaller is stricter)
        if hh < 8 or ww < 8:
            continue
        ya, xa = rng.integers(0, a.shape[0] - hh + 1), rng.integers(0, a.shape[1] - ww + 1)
        yb, xb = rng.integers(0, a.shape[0] - hh + 1), rng.integers(0, a.shape[1] - ww + 1)
        if abs(ya - yb) < hh and abs(xa - xb) < ww:
            continue  # the two windows must not overlap
        match = register_pair(a[ya:ya + hh, xa:xa + ww], a[yb:yb + hh, xb:xb + ww], hint=np.eye(3),
                              upsample=4, search=search)
        if match is None:
            continue
        # a shift that leaves little overlap is scored 0, as a real pair with no overlap is refused
        scores.append(match.score if match.overlap >= 0.25 * hh * ww else 0.0)
    scores = np.asarray(scores, float)
    if scores.size == 0:
        return float(minimum), scores
    return float(max(minimum, np.quantile(scores, quantile))), scores
