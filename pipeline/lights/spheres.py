"""Black spheres in the images: dark round discs in the median over the lights, rims to sub-pixel.

A black glossy sphere images as a dark disc in the per-pixel median over the lights (each
highlight is in one image only, so the median removes it). :func:`dark_discs` lists every dark
round disc (a sphere partly out of the frame is judged on its part inside), :func:`refine_sphere`
fits the rim to sub-pixel (circle and ellipse). Which disc is a sphere is decided by its highlights
(:mod:`pipeline.lights.detect`), not here.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np
from scipy import ndimage, optimize

from pipeline.errors import CalibrationError, ParameterError
from pipeline.lights.geometry import grey


@dataclass(frozen=True)
class Sphere:
    """A sphere's image: centre ``(cx, cy) = (col, row)`` and radius ``r`` in pixels.

    ``ellipse`` is ``(cx, cy, a, b, angle_deg)`` of the ellipse fitted to the same rim points
    (perspective makes an off-axis sphere an ellipse): half-axes ``a`` along the direction at
    ``angle_deg`` from the image x axis (towards +row) and ``b`` across it, as ``cv2.fitEllipse``;
    ``rim_rms`` the RMS distance in pixels of the sub-pixel rim points from the circle,
    ``rim_points`` the number used. ``height`` is the height of the sphere's centre above the
    surface plane in pixels (used by the near-light triangulation); 0 puts the centre in the plane
    (as the simulator does); a sphere resting on the surface has ``height = r``.
    """

    cx: float
    cy: float
    r: float
    ellipse: tuple[float, float, float, float, float] | None = None
    rim_rms: float = 0.0
    rim_points: int = 0
    height: float = 0.0

    @property
    def centre_height(self) -> float:
        return float(self.height)

    def shifted(self, dx: float, dy: float) -> "Sphere":
        """The same sphere with its centre (and ellipse) moved by ``(dx, dy)`` pixels."""
        ellipse = None
        if self.ellipse is not None:
            ex, ey, a, b, ang = self.ellipse
            ellipse = (ex + dx, ey + dy, a, b, ang)
        return replace(self, cx=self.cx + dx, cy=self.cy + dy, ellipse=ellipse)

    def scaled(self, step: int, *, height: float = 0.0) -> "Sphere":
        """The sphere in the image an area-averaged copy (``step`` x ``step`` pixels per pixel) came
        from: a pixel's centre ``j`` there is ``j step + (step - 1) / 2`` here."""
        off = (step - 1) / 2.0
        return Sphere(self.cx * step + off, self.cy * step + off, self.r * step, height=height)

    def to_dict(self) -> dict:
        return {"cx": float(self.cx), "cy": float(self.cy), "r": float(self.r), "height": float(self.height)}


@dataclass(frozen=True)
class Disc:
    """A dark round disc in the median image: a sphere candidate.

    ``roundness`` is the share of the disc that is dark, ``surround`` the share of a ring just
    outside it that is not (a touching near-black tessera takes part of it), both counted inside
    the frame; ``inside`` the fraction of the disc's area inside the frame; ``contrast`` how much
    darker the disc is than the ring around it (0..1).
    """

    cx: float
    cy: float
    r: float
    roundness: float
    surround: float
    inside: float
    contrast: float

    def to_dict(self) -> dict:
        return {k: round(float(v), 4) for k, v in self.__dict__.items()}


def fit_circle_algebraic(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """Kasa fit: ``x^2 + y^2 + D x + E y + F = 0`` in least squares; returns ``(cx, cy, r)``."""
    a = np.column_stack([x, y, np.ones_like(x)])
    b = -(x**2 + y**2)
    (d, e, f), *_ = np.linalg.lstsq(a, b, rcond=None)
    cx, cy = -d / 2, -e / 2
    r = np.sqrt(max(cx**2 + cy**2 - f, 1e-12))
    return float(cx), float(cy), float(r)


def fit_circle_geometric(x, y, start) -> tuple[float, float, float]:
    """Geometric circle fit (soft L1 on the distances), from ``start = (cx, cy, r)``."""

    def resid(p):
        return np.hypot(x - p[0], y - p[1]) - p[2]

    sol = optimize.least_squares(resid, np.asarray(start, float), loss="soft_l1", f_scale=0.5)
    return float(sol.x[0]), float(sol.x[1]), float(abs(sol.x[2]))


def dark_discs(
    median: np.ndarray,
    *,
    min_radius: float = 8.0,
    max_radius: float | None = None,
    min_roundness: float = 0.85,
    min_surround: float = 0.5,
    min_inside: float = 0.5,
) -> list[Disc]:
    """Every dark round disc of the median image, largest first.

    At a few thresholds below the median level (a black sphere is darker than most of the surface),
    each local maximum of the dark mask's distance transform is the centre of the largest disc
    that fits there, so a disc touching another dark region (a near-black tessera, a grout line)
    still has its own maximum. The circle is refitted to the mask's outline near it (less the part
    on the frame's edge), and kept when the mask fills the disc and clears the ring just outside
    it (``roundness`` and ``surround`` of :class:`Disc`).

    Parameters
    ----------
    median : (row, col) or (row, col, channel) array
        The per-pixel median over the lights.
    min_radius, max_radius : float
        Radius range in pixels; ``max_radius`` defaults to a third of the shorter image side.
    min_roundness : float
        Smallest share of the disc that is dark.
    min_surround : float
        Smallest share of the ring around the disc that is not dark.
    min_inside : float
        Smallest fraction of a disc's area inside the frame.

    Returns
    -------
    list of Disc
    """
    g = grey(median)
    h, w = g.shape
    if max_radius is None:
        max_radius = min(h, w) / 3.0
    if min_radius <= 0 or max_radius <= min_radius:
        raise ParameterError(f"min_radius={min_radius}, max_radius={max_radius}: need 0 < min_radius < max_radius")
    lo, hi = np.percentile(g, [0.5, 99.5])
    if hi <= lo:
        return []
    g8 = np.clip((g - lo) / (hi - lo) * 255.0, 0, 255).astype(np.uint8)
    otsu, _ = cv2.threshold(g8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    med = float(np.median(g8))
    found: list[Disc] = []
    for thr in sorted({min(otsu, 0.5 * med), 0.35 * med, 0.2 * med}):
        dark = ndimage.binary_opening(g8 <= thr, structure=np.ones((3, 3)), iterations=1)
        dt = ndimage.distance_transform_edt(np.pad(dark, 1, constant_values=False))[1:-1, 1:-1]
        # out of the frame counts as dark, so a disc cut by the frame keeps its centre's distance
        dt = np.maximum(dt, ndimage.distance_transform_edt(np.pad(dark, 1, constant_values=True))[1:-1, 1:-1])
        peaks = (dt == ndimage.maximum_filter(dt, size=max(3, int(min_radius)))) & (dt >= min_radius - 1)
        for py, px in sorted(zip(*np.nonzero(peaks)), key=lambda p: -dt[p]):
            r0 = float(dt[py, px])
            if r0 > max_radius + 1 or any(np.hypot(px - d.cx, py - d.cy) < 0.5 * max(d.r, r0) for d in found):
                continue
            disc = _disc_at(dark, g, float(px), float(py), r0)
            if disc is None or not (min_radius <= disc.r <= max_radius):
                continue
            if disc.roundness < min_roundness or disc.surround < min_surround or disc.inside < min_inside:
                continue
            if any(np.hypot(disc.cx - d.cx, disc.cy - d.cy) < 0.5 * max(d.r, disc.r) for d in found):
                continue
            found.append(disc)
    return sorted(found, key=lambda d: -d.r)


def _disc_at(dark: np.ndarray, g: np.ndarray, cx: float, cy: float, r: float) -> Disc | None:
    """The circle of the dark mask's outline near ``(cx, cy, r)``, with its roundness and contrast."""
    h, w = dark.shape
    m = int(np.ceil(1.6 * r)) + 3
    y0, y1, x0, x1 = max(0, int(cy) - m), min(h, int(cy) + m + 1), max(0, int(cx) - m), min(w, int(cx) + m + 1)
    win = dark[y0:y1, x0:x1]
    yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float64)
    edge = win & ~ndimage.binary_erosion(win, border_value=1)
    for _ in range(2):  # refit to the outline pixels within 2 px of the circle
        d = np.hypot(xx - cx, yy - cy)
        near = edge & (np.abs(d - r) <= 2.0) & (xx > 0) & (yy > 0) & (xx < w - 1) & (yy < h - 1)
        if near.sum() < 12:
            return None
        cx, cy, r = fit_circle_algebraic(xx[near], yy[near])
        r += 0.5  # the outline pixels lie half a pixel inside the region's boundary
    d = np.hypot(xx - cx, yy - cy)
    disc, ring = d <= r - 1.0, (d >= r + 1.5) & (d <= r + 1.5 + max(2.0, 0.15 * r))
    inside = float((d <= r).sum()) / (np.pi * r * r)
    if not disc.any() or not ring.any():
        return None
    roundness, surround = float(win[disc].mean()), 1.0 - float(win[ring].mean())
    core, around = g[y0:y1, x0:x1][d <= 0.8 * r], g[y0:y1, x0:x1][ring]
    outer, inner = float(np.median(around)), float(np.median(core))
    contrast = float(np.clip((outer - inner) / max(outer, 1e-12), 0.0, 1.0))
    return Disc(float(cx), float(cy), float(r), roundness, surround, min(inside, 1.0), contrast)


def refine_sphere(
    median: np.ndarray,
    cx: float,
    cy: float,
    r: float,
    *,
    n_rays: int = 360,
    iterations: int = 3,
) -> Sphere:
    """Refine a sphere's circle to sub-pixel at its rim.

    Along ``n_rays`` rays from the centre the grey profile is sampled every 0.1 px from 0.7 r to
    1.3 r (bilinear, after a Gaussian of sigma 0.7 px); the rim is the largest rise of the profile
    (dark sphere to lighter surround), refined with a parabola through the derivative. Rays whose
    rise is weak (a dark surround) and outliers (3 robust sigmas) are dropped, then a geometric
    circle fit (soft L1) and an ellipse fit are made; repeated ``iterations`` times.

    Parameters
    ----------
    median : (row, col) or (row, col, channel) array
    cx, cy, r : float
        Starting circle in pixels (column, row, radius).

    Returns
    -------
    Sphere
    """
    g = ndimage.gaussian_filter(grey(median), 0.7)
    angles = np.linspace(0.0, 2 * np.pi, n_rays, endpoint=False)
    ellipse = None
    rms = 0.0
    npts = 0
    for _ in range(iterations):
        x, y = _rim_points(g, cx, cy, r, angles)
        x, y, c0 = _agreeing_rim_points(x, y, cx, cy, r)
        cx, cy, r = fit_circle_geometric(x, y, c0)
        res = np.hypot(x - cx, y - cy) - r
        rms = float(np.sqrt(np.mean(res**2)))
        npts = int(len(x))
        if len(x) >= 5:
            (ex, ey), (ea, eb), ang = cv2.fitEllipse(np.column_stack([x, y]).astype(np.float32))
            ellipse = (float(ex), float(ey), float(ea / 2), float(eb / 2), float(ang))
    return Sphere(float(cx), float(cy), float(r), ellipse=ellipse, rim_rms=rms, rim_points=npts)


def _rim_points(g, cx, cy, r, angles):
    """The rim's sub-pixel points (x, y) along the rays at ``angles`` from (cx, cy), between 0.7 r
    and 1.3 r: the rays with a strong rise and a smooth surround."""
    h, w = g.shape
    n_rays = len(angles)
    t = np.arange(0.7 * r, 1.3 * r, 0.1)
    xs = cx + np.cos(angles)[:, None] * t[None, :]
    ys = cy + np.sin(angles)[:, None] * t[None, :]
    inside = (xs >= 0) & (xs <= w - 1) & (ys >= 0) & (ys <= h - 1)
    prof = ndimage.map_coordinates(g, [ys.ravel(), xs.ravel()], order=1, mode="nearest").reshape(xs.shape)
    d = np.gradient(prof, axis=1)
    d[~inside] = -np.inf
    k = np.argmax(d, axis=1)
    peak = d[np.arange(n_rays), k]
    ok = np.isfinite(peak) & (k > 0) & (k < len(t) - 1) & inside.all(axis=1)
    if ok.sum() < 12:
        raise CalibrationError(
            f"no sphere found at ({cx:.1f}, {cy:.1f}) r={r:.1f}: its rim is not visible "
            "(outside the image or no contrast); check --sphere CX CY R"
        )
    strong = peak > 0.3 * np.median(peak[ok])
    ok &= strong
    # half-level crossing between the levels 1.5 px either side of the steepest rise: for a
    # blended rim pixel it sits at coverage 0.5, and unlike the derivative's peak it is not
    # pulled by the gradient of a textured surround
    kk = np.clip(k, 15, len(t) - 16)
    rows_i = np.arange(n_rays)
    lo_lvl = prof[rows_i, kk - 15]
    hi_lvl = prof[rows_i, kk + 15]
    half = 0.5 * (lo_lvl + hi_lvl)
    seg = prof[rows_i[:, None], kk[:, None] + np.arange(-15, 16)[None, :]]
    above = seg >= half[:, None]
    first = np.argmax(above, axis=1)
    first = np.clip(first, 1, 30)
    p0 = seg[rows_i, first - 1]
    p1 = seg[rows_i, first]
    frac = np.where(p1 > p0, (half - p0) / np.where(p1 > p0, p1 - p0, 1.0), 0.5)
    rad = t[kk] + (first - 1 - 15 + np.clip(frac, 0, 1)) * 0.1
    ok &= (hi_lvl > lo_lvl) & above.any(axis=1)
    # a textured surround (a grout line crossing the rim) biases the crossing: keep the rays
    # whose surround is smoothest, 3 px beyond the rim, relative to the rim's step
    outside = prof[rows_i[:, None], np.clip(kk[:, None] + np.arange(15, 45)[None, :], 0, len(t) - 1)]
    rough = np.std(outside, axis=1) / np.maximum(hi_lvl - lo_lvl, 1e-12)
    if ok.sum() > 60:
        ok &= rough <= np.percentile(rough[ok], 60)
    px = cx + np.cos(angles) * rad
    py = cy + np.sin(angles) * rad
    return px[ok], py[ok]


def _agreeing_rim_points(x, y, cx, cy, r):
    """The rim points within 3 robust sigmas (at least 0.25 px) of a robust circle, and that circle.

    The circle is a soft-L1 fit: rays across a touching dark tessera find its far edge, and would
    bias a least-squares fit's residuals.
    """
    if len(x) < 12:
        raise CalibrationError(
            f"no sphere found at ({cx:.1f}, {cy:.1f}) r={r:.1f}: fewer than 12 rim points with "
            "contrast; check --sphere CX CY R"
        )
    c0 = fit_circle_geometric(x, y, fit_circle_algebraic(x, y))
    res = np.hypot(x - c0[0], y - c0[1]) - c0[2]
    mad = 1.4826 * np.median(np.abs(res - np.median(res))) + 1e-6
    keep = np.abs(res - np.median(res)) <= max(3 * mad, 0.25)
    if keep.sum() < 12:
        raise CalibrationError(
            f"no sphere found at ({cx:.1f}, {cy:.1f}) r={r:.1f}: fewer than 12 rim points agree on a "
            "circle; check --sphere CX CY R")
    return x[keep], y[keep], c0
