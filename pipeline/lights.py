"""Light calibration from the images: black glossy spheres, highlights, directions, near lights.

The field's standard (thesis §3.6.3): a black glossy sphere in the frame. Its image is a dark disc
in the median of the capture set (each highlight is in one image only, so the median removes it);
the highlight of light ``i`` on the sphere gives the sphere normal there, and the light direction is
the mirror of the viewer about that normal,

.. math::

    \\mathbf{n} = \\left(\\frac{h_x - c_x}{r}, -\\frac{h_y - c_y}{r},
                 \\sqrt{1 - n_x^2 - n_y^2}\\right), \\qquad
    \\mathbf{l} = 2 (\\mathbf{n} \\cdot \\mathbf{V}) \\mathbf{n} - \\mathbf{V},

with x right, y up (image rows go down), z towards the camera and ``V = (0, 0, 1)`` (orthographic
camera). Where the focal length is known the perspective model is used instead: the sphere is
placed in 3-D from its apparent size, the highlight ray is intersected with it and ``V`` is the
direction back along that ray.

Near lights (free-hand work, the light 2-3 m from a 3.5 m wall): with two or more spheres the
reflected rays of one light meet at its position (least-squares intersection, :func:`triangulate`);
with one sphere and a known distance the position is on the reflected ray at that distance
(:func:`position_from_distance`). :func:`near_light_field` then gives the per-pixel direction and
the inverse-square falloff (and cos^4 vignetting) for any block of the image.

Without a sphere, :func:`estimate_directions` recovers directions from a matte region by
uncalibrated photometric stereo, with the ambiguity fixed by stated assumptions.

Everything here is a pure kernel: arrays in, arrays out. Positions follow the contract of
``docs/ARCHITECTURE.md``: surface plane z = 0, pixel units, origin at the image centre,
``X = col - (W - 1) / 2``, ``Y = (H - 1) / 2 - row``, ``Z`` the height above the surface.

References
----------
.. [1] Malzbender, Gelb, Wolters, "Polynomial texture maps", SIGGRAPH 2001.
.. [2] Hayakawa, "Photometric stereo under a light source with arbitrary motion",
       JOSA A 11(11), 1994.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy import ndimage, optimize

from pipeline.errors import CalibrationError, ParameterError

VIEWER = np.array([0.0, 0.0, 1.0])
"""The viewer direction of the orthographic model."""

HIGHLIGHT_SEARCH = 0.85
"""Highlights are searched inside this fraction of the sphere radius. A light at the horizon puts
its highlight at ``sin(45 deg) = 0.707`` of the radius (orthographic), so 0.85 keeps every light
above the horizon and stays clear of the rim, where the fitted edge and the Fresnel brightening of
a glossy sphere would pull a centroid."""

MIN_HIGHLIGHT_SNR = 8.0
"""A highlight must stand this many robust noise sigmas above the sphere's own background."""

SATURATED_EVERYWHERE = 0.5
"""A sphere whose search disc is saturated over more than this fraction cannot give a highlight."""


# --------------------------------------------------------------------------------------------------
# results


@dataclass(frozen=True)
class Sphere:
    """A sphere's image: centre ``(cx, cy) = (col, row)`` and radius ``r`` in pixels.

    ``ellipse`` is ``(cx, cy, a, b, angle_deg)`` of the ellipse fitted to the same rim points
    (perspective makes an off-axis sphere an ellipse): half-axes ``a`` along the direction at
    ``angle_deg`` from the image x axis (towards +row) and ``b`` across it, as ``cv2.fitEllipse``; ``rim_rms`` the RMS distance
    in pixels of the sub-pixel rim points from the circle, ``rim_points`` the number used.
    ``height`` is the height of the sphere's centre above the surface plane in pixels (used by the
    near-light triangulation); 0 puts the centre in the plane (as the simulator does); a sphere
    resting on the surface has ``height = r``.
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

    def to_dict(self) -> dict:
        return {"cx": float(self.cx), "cy": float(self.cy), "r": float(self.r), "height": float(self.height)}


@dataclass(frozen=True)
class Highlight:
    """A highlight on a sphere: sub-pixel position ``(x, y) = (col, row)`` and how it was found.

    ``confidence`` in [0, 1] is the product of three terms, each in [0, 1]:
    the contrast term ``min(1, snr / (4 * MIN_HIGHLIGHT_SNR))``, the uniqueness term
    ``1 - second / first`` (energies of the two brightest blobs: a second reflection of comparable
    strength makes the choice doubtful) and the saturation term (1 when unsaturated, 0.8 when the
    peak is clipped and the position comes from the clipped plateau, lower as the plateau grows).
    """

    x: float
    y: float
    confidence: float
    snr: float
    saturated: bool
    second_ratio: float
    method: str


@dataclass
class SphereLights:
    """Directions measured on one sphere: ``(light, 3)`` unit vectors and per-light data."""

    sphere: Sphere
    directions: np.ndarray  # (N, 3) float64
    normals: np.ndarray  # (N, 3) sphere normals at the highlights
    highlights: list[Highlight | None]
    confidence: np.ndarray  # (N,) float64, 0 where no highlight
    found: np.ndarray  # (N,) bool
    warnings: list[str] = field(default_factory=list)


# --------------------------------------------------------------------------------------------------
# helpers


def _grey(image: np.ndarray) -> np.ndarray:
    """(H, W) or (H, W, C) -> (H, W) float64 channel mean."""
    image = np.asarray(image)
    if image.ndim == 3:
        return image.astype(np.float64).mean(axis=2)
    if image.ndim == 2:
        return image.astype(np.float64)
    raise ParameterError(f"image: expected an array (row, col) or (row, col, channel), got shape {image.shape}")


def _saturation_level(image: np.ndarray, saturation: float | None) -> float | None:
    if saturation is not None:
        return float(saturation)
    if np.issubdtype(np.asarray(image).dtype, np.integer):
        return float(np.iinfo(np.asarray(image).dtype).max)
    return None


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _fit_circle_algebraic(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """Kasa fit: x^2 + y^2 + D x + E y + F = 0 in least squares."""
    a = np.column_stack([x, y, np.ones_like(x)])
    b = -(x**2 + y**2)
    (d, e, f), *_ = np.linalg.lstsq(a, b, rcond=None)
    cx, cy = -d / 2, -e / 2
    r = np.sqrt(max(cx**2 + cy**2 - f, 1e-12))
    return float(cx), float(cy), float(r)


def _fit_circle_geometric(x, y, start) -> tuple[float, float, float]:
    def resid(p):
        return np.hypot(x - p[0], y - p[1]) - p[2]

    sol = optimize.least_squares(resid, np.asarray(start, float), loss="soft_l1", f_scale=0.5)
    return float(sol.x[0]), float(sol.x[1]), float(abs(sol.x[2]))


# --------------------------------------------------------------------------------------------------
# spheres


def find_spheres(
    median: np.ndarray,
    *,
    count: int | None = None,
    min_radius: float = 8.0,
    max_radius: float | None = None,
    min_roundness: float = 0.85,
    rim_image: np.ndarray | None = None,
) -> list[Sphere]:
    """Find black spheres as dark round discs in the median image of a capture set.

    Parameters
    ----------
    median : (row, col) or (row, col, channel) array
        The per-pixel median over the lights (highlights are removed by the median).
    count : int, optional
        How many spheres to return (the roundest, largest first); all round dark discs when None.
    min_radius, max_radius : float
        Radius range in pixels; ``max_radius`` defaults to a third of the shorter image side.
    min_roundness : float
        Intersection over union of a candidate with the disc of its own area and centroid.
    rim_image : array, optional
        The image the rims are refined in (default ``median``). A high percentile over the lights
        (the 90th) shows a textured surround lit from more sides, with a sharper rim: on the
        simulator it halves the centre error.

    Returns
    -------
    list of Sphere
        Sorted by column then row, each refined to sub-pixel at its rim (:func:`refine_sphere`).

    Raises
    ------
    CalibrationError
        When no dark round disc of the allowed size is found (or fewer than ``count``).
    """
    g = _grey(median)
    h, w = g.shape
    if max_radius is None:
        max_radius = min(h, w) / 3.0
    if min_radius <= 0 or max_radius <= min_radius:
        raise ParameterError(f"min_radius={min_radius}, max_radius={max_radius}: need 0 < min_radius < max_radius")
    lo, hi = np.percentile(g, [0.5, 99.5])
    if hi <= lo:
        raise CalibrationError("no sphere found: the median image is flat; give the sphere with --sphere CX CY R")
    g8 = np.clip((g - lo) / (hi - lo) * 255.0, 0, 255).astype(np.uint8)
    otsu, _ = cv2.threshold(g8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    med = float(np.median(g8))
    candidates: list[tuple[float, float, float, float]] = []  # (score, cx, cy, r)
    seen: list[tuple[float, float, float]] = []
    # a black sphere is darker than most of the surface: a few thresholds, each component judged
    # by its roundness, so a dark region touching the sphere at one threshold is cut at another
    for thr in sorted({min(otsu, 0.5 * med), 0.35 * med, 0.2 * med}):
        dark = g8 <= thr
        dark = ndimage.binary_opening(dark, structure=np.ones((3, 3)), iterations=1)
        labels, n = ndimage.label(dark)
        if n == 0:
            continue
        objects = ndimage.find_objects(labels)
        for lab, sl in enumerate(objects, start=1):
            comp = labels[sl] == lab
            comp = ndimage.binary_fill_holes(comp)
            area = float(comp.sum())
            r_eq = np.sqrt(area / np.pi)
            if r_eq < min_radius or r_eq > max_radius:
                continue
            rr, cc = np.nonzero(comp)
            cy0, cx0 = rr.mean() + sl[0].start, cc.mean() + sl[1].start
            # roundness: IoU with the disc of equal area at the centroid
            y0, y1 = int(max(0, np.floor(cy0 - r_eq - 2))), int(min(h, np.ceil(cy0 + r_eq + 3)))
            x0, x1 = int(max(0, np.floor(cx0 - r_eq - 2))), int(min(w, np.ceil(cx0 + r_eq + 3)))
            yy, xx = np.mgrid[y0:y1, x0:x1]
            disc = (yy - cy0) ** 2 + (xx - cx0) ** 2 <= r_eq**2
            full = np.zeros((h, w), bool)
            full[sl] = comp
            mine = full[y0:y1, x0:x1]
            inter = float((disc & mine).sum())
            union = float((disc | mine).sum()) + (area - float(mine.sum()))
            iou = inter / union if union else 0.0
            if iou < min_roundness:
                continue
            if any(np.hypot(cx0 - sx, cy0 - sy) < 0.5 * sr for sx, sy, sr in seen):
                continue
            seen.append((cx0, cy0, r_eq))
            candidates.append((iou * r_eq, cx0, cy0, r_eq))
    if not candidates:
        raise CalibrationError(
            "no sphere found: no dark round disc of radius "
            f"{min_radius:g}-{max_radius:g} px in the median image; give it with --sphere CX CY R"
        )
    candidates.sort(reverse=True)
    if count is not None:
        if len(candidates) < count:
            raise CalibrationError(
                f"no sphere found for {count - len(candidates)} of the {count} spheres asked for "
                f"(found {len(candidates)}); give them with --sphere CX CY R"
            )
        candidates = candidates[:count]
    rim = median if rim_image is None else rim_image
    spheres = [refine_sphere(rim, cx, cy, r) for _, cx, cy, r in candidates]
    return sorted(spheres, key=lambda s: (s.cx, s.cy))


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
    g = ndimage.gaussian_filter(_grey(median), 0.7)
    h, w = g.shape
    angles = np.linspace(0.0, 2 * np.pi, n_rays, endpoint=False)
    ellipse = None
    rms = 0.0
    npts = 0
    for _ in range(iterations):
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
        x, y = px[ok], py[ok]
        if len(x) < 12:
            raise CalibrationError(
                f"no sphere found at ({cx:.1f}, {cy:.1f}) r={r:.1f}: fewer than 12 rim points with "
                "contrast; check --sphere CX CY R"
            )
        c0 = _fit_circle_algebraic(x, y)
        res = np.hypot(x - c0[0], y - c0[1]) - c0[2]
        mad = 1.4826 * np.median(np.abs(res - np.median(res))) + 1e-6
        keep = np.abs(res - np.median(res)) <= 3 * mad
        x, y = x[keep], y[keep]
        cx, cy, r = _fit_circle_geometric(x, y, c0)
        res = np.hypot(x - cx, y - cy) - r
        rms = float(np.sqrt(np.mean(res**2)))
        npts = int(len(x))
        if len(x) >= 5:
            (ex, ey), (ea, eb), ang = cv2.fitEllipse(np.column_stack([x, y]).astype(np.float32))
            ellipse = (float(ex), float(ey), float(ea / 2), float(eb / 2), float(ang))
    return Sphere(float(cx), float(cy), float(r), ellipse=ellipse, rim_rms=rms, rim_points=npts)


# --------------------------------------------------------------------------------------------------
# highlights


def find_highlight(
    image: np.ndarray,
    sphere: Sphere,
    *,
    background: np.ndarray | None = None,
    saturation: float | None = None,
    search: float = HIGHLIGHT_SEARCH,
    min_snr: float = MIN_HIGHLIGHT_SNR,
    name: str = "image",
    offset: tuple[float, float] = (0.0, 0.0),
) -> Highlight | None:
    """Find the highlight of one image on one sphere, to sub-pixel.

    The sphere's own shading (its weak diffuse term) is removed by subtracting ``background``
    (the median image over the lights, when given) and the median of what remains inside the
    search disc. The bright blobs above half the peak are labelled; the blob with the largest
    energy is the highlight (a second reflection is weaker), its position the maximum of a
    quadratic fitted to the log intensity around the peak (the mirror point is the lobe's maximum,
    which a centroid of the foreshortened blob would miss near the rim); a clipped peak uses the
    centroid of the clipped plateau, and a failed quadratic fit the intensity-weighted centroid.

    Parameters
    ----------
    image : (row, col) or (row, col, channel) array
        One image of the set, in its own units.
    sphere : Sphere
    background : (row, col) or (row, col, channel) array, optional
        The median image; subtracted before the search.
    saturation : float, optional
        The clipping level; the dtype's maximum for integer images, none for floats.
    search : float
        Fraction of the radius searched.
    min_snr : float
        The peak must be this many robust sigmas above the sphere's background.
    name : str
        The image's name, for messages.
    offset : (x, y)
        Added to the sphere's position in messages (when the image is a crop).

    Returns
    -------
    Highlight or None
        None when no highlight stands out (the caller names the image and refuses or skips it).

    Raises
    ------
    CalibrationError
        When the sphere is saturated over more than half of its search disc.
    """
    sat = _saturation_level(image, saturation)
    g_full = _grey(image)
    h, w = g_full.shape
    rs = search * sphere.r
    y0, y1 = max(0, int(np.floor(sphere.cy - rs)) - 1), min(h, int(np.ceil(sphere.cy + rs)) + 2)
    x0, x1 = max(0, int(np.floor(sphere.cx - rs)) - 1), min(w, int(np.ceil(sphere.cx + rs)) + 2)
    if y1 - y0 < 3 or x1 - x0 < 3:
        raise ParameterError(f"sphere ({sphere.cx:.1f}, {sphere.cy:.1f}) r={sphere.r:.1f} is outside the {w}x{h} image")
    g = g_full[y0:y1, x0:x1]
    yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float64)
    disc = (xx - sphere.cx) ** 2 + (yy - sphere.cy) ** 2 <= rs**2
    if sat is not None:
        clipped_px = np.asarray(image)[y0:y1, x0:x1]
        clipped = (clipped_px >= sat).any(axis=2) if clipped_px.ndim == 3 else clipped_px >= sat
        frac = float(clipped[disc].mean())
        if frac > SATURATED_EVERYWHERE:
            raise CalibrationError(
                f"{name}: the sphere at ({sphere.cx + offset[0]:.0f}, {sphere.cy + offset[1]:.0f}) is saturated over {100 * frac:.0f}% "
                "of its disc; lower the exposure or the light's power and capture again"
            )
    else:
        clipped = np.zeros_like(disc)
    d = g.copy()
    if background is not None:
        d = d - _grey(background)[y0:y1, x0:x1]
    d = d - np.median(d[disc])
    vals = d[disc]
    noise = 1.4826 * np.median(np.abs(vals - np.median(vals)))
    peak = float(vals.max())
    scale = max(float(np.abs(g[disc]).max()), 1e-12)
    noise = max(noise, 1e-6 * scale)
    snr = peak / noise
    if snr < min_snr or peak <= 0:
        return None
    level = 0.5 * peak
    above = (d > level) & disc
    labels, n = ndimage.label(above, structure=np.ones((3, 3)))
    energies = ndimage.sum(d - level, labels, index=np.arange(1, n + 1))
    order = np.argsort(energies)[::-1]
    best = int(order[0]) + 1
    second = float(energies[order[1]] / energies[order[0]]) if n > 1 else 0.0
    blob = labels == best
    weights = np.where(blob, d - level, 0.0)
    clipped_blob = clipped & blob
    sat_term = 1.0
    method = "quadratic"
    hx = hy = None
    if clipped_blob.any():
        method = "plateau"
        hy = float(yy[clipped_blob].mean())
        hx = float(xx[clipped_blob].mean())
        sat_term = 0.8 * min(1.0, 4.0 / max(float(clipped_blob.sum()), 4.0)) ** 0.25
    else:
        fit = _quadratic_peak(d, blob, xx, yy)
        if fit is not None:
            hx, hy = fit
        else:
            method = "centroid"
    if hx is None:
        tot = weights.sum()
        hx = float((weights * xx).sum() / tot)
        hy = float((weights * yy).sum() / tot)
    conf = min(1.0, snr / (4 * MIN_HIGHLIGHT_SNR)) * (1.0 - second) * sat_term
    return Highlight(hx, hy, float(conf), float(snr), bool(clipped_blob.any()), float(second), method)


def _quadratic_peak(d: np.ndarray, blob: np.ndarray, xx: np.ndarray, yy: np.ndarray) -> tuple[float, float] | None:
    """Maximum of a quadratic fitted to log(d) in a window around the blob's peak (absolute x, y)."""
    idx = np.argmax(np.where(blob, d, -np.inf))
    iy, ix = np.unravel_index(idx, d.shape)
    top = float(d[iy, ix])
    half = int(np.clip(np.ceil(np.sqrt(float(blob.sum()) / np.pi)), 1, 6))
    fy, fx = float(iy), float(ix)
    for _ in range(2):
        cyi, cxi = int(round(fy)), int(round(fx))
        ys = slice(max(0, cyi - half), min(d.shape[0], cyi + half + 1))
        xs = slice(max(0, cxi - half), min(d.shape[1], cxi + half + 1))
        win = d[ys, xs]
        pos = win > 0.1 * top
        if pos.sum() < 6:
            return None
        ly, lx = np.mgrid[ys, xs]
        x = (lx[pos] - cxi).astype(np.float64)
        y = (ly[pos] - cyi).astype(np.float64)
        z = np.log(win[pos])
        wts = win[pos] / top
        a = np.column_stack([x * x, y * y, x * y, x, y, np.ones_like(x)]) * wts[:, None]
        c, *_ = np.linalg.lstsq(a, z * wts, rcond=None)
        hxx, hyy, hxy = 2 * c[0], 2 * c[1], c[2]
        det = hxx * hyy - hxy * hxy
        if not (hxx < 0 and det > 0):
            return None
        ox = (-c[3] * hyy + c[4] * hxy) / det
        oy = (-c[4] * hxx + c[3] * hxy) / det
        if abs(ox) > half or abs(oy) > half:
            return None
        fx, fy = cxi + float(ox), cyi + float(oy)
    return fx + float(xx[0, 0]), fy + float(yy[0, 0])


# --------------------------------------------------------------------------------------------------
# directions


def highlight_normal(
    hx: float,
    hy: float,
    sphere: Sphere,
    *,
    focal_length: float | None = None,
    image_shape: tuple[int, int] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Sphere normal and viewer direction at a highlight.

    Orthographic (``focal_length`` None): ``n = ((hx - cx) / r, (cy - hy) / r, sqrt(1 - ...))`` and
    ``V = (0, 0, 1)``. Perspective: the principal point is the image centre; the rays to the
    sphere's outline (its fitted ellipse, else its circle) form a cone whose axis points at the
    sphere's centre and whose half-angle ``theta`` gives its distance, ``1 / sin(theta)`` radii;
    the highlight ray is intersected with that unit sphere and ``V`` points back along the ray.

    Returns
    -------
    n, v : (3,) float64 arrays
    """
    if focal_length is None:
        nx = (hx - sphere.cx) / sphere.r
        ny = (sphere.cy - hy) / sphere.r
        rho2 = nx * nx + ny * ny
        if rho2 > 1.0:
            s = 1.0 / np.sqrt(rho2)
            nx, ny, rho2 = nx * s, ny * s, 1.0
        return np.array([nx, ny, np.sqrt(1.0 - rho2)]), VIEWER.copy()
    if focal_length <= 0:
        raise ParameterError(f"focal_length={focal_length}: must be positive (pixels)")
    if image_shape is None:
        raise ParameterError("image_shape is needed with focal_length (the principal point is the image centre)")
    h, w = image_shape
    px, py = (w - 1) / 2.0, (h - 1) / 2.0
    f = float(focal_length)

    def ray(x, y):
        return _unit(np.array([x - px, py - y, -f], dtype=np.float64))

    # the silhouette is a cone around the ray to the sphere's centre: every rim ray q makes the
    # same angle theta with its axis a, so q . (a / cos theta) = 1 is linear in a / cos theta
    rim = np.array([ray(x, y) for x, y in rim_points(sphere, 64)])
    b_vec, *_ = np.linalg.lstsq(rim, np.ones(len(rim)), rcond=None)
    cos_t = 1.0 / np.linalg.norm(b_vec)
    axis = b_vec * cos_t
    theta = float(np.arccos(np.clip(cos_t, -1.0, 1.0)))
    if not (np.isfinite(theta) and 1e-6 < theta < np.pi / 2):
        raise CalibrationError(
            f"sphere ({sphere.cx:.1f}, {sphere.cy:.1f}) r={sphere.r:.1f}: its outline is not a cone from the "
            f"camera with focal length {f:g} px; check --focal-length and the sphere")
    centre = axis / np.sin(theta)
    dh = ray(hx, hy)
    b = float(dh @ centre)
    disc = b * b - (centre @ centre - 1.0)
    t = b - np.sqrt(max(disc, 0.0))
    n = _unit(t * dh - centre)
    return n, -dh


def rim_points(sphere: Sphere, n: int = 64) -> np.ndarray:
    """``(n, 2)`` points ``(x, y)`` on the sphere's outline: its ellipse when fitted, else its circle."""
    t = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    if sphere.ellipse is None:
        return np.column_stack([sphere.cx + sphere.r * np.cos(t), sphere.cy + sphere.r * np.sin(t)])
    ex, ey, a, b, ang = sphere.ellipse
    ca, sa = np.cos(np.radians(ang)), np.sin(np.radians(ang))
    u, v = a * np.cos(t), b * np.sin(t)
    return np.column_stack([ex + u * ca - v * sa, ey + u * sa + v * ca])


def reflect(n: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Mirror ``v`` about ``n``: ``l = 2 (n . v) n - v`` (works on (..., 3) arrays)."""
    n = np.asarray(n, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    return _unit(2.0 * np.sum(n * v, axis=-1, keepdims=True) * n - v)


def sphere_directions(
    images,
    sphere: Sphere,
    *,
    median: np.ndarray | None = None,
    names: list[str] | None = None,
    saturation: float | None = None,
    focal_length: float | None = None,
    skip_unlit: bool = False,
    offset: tuple[float, float] = (0.0, 0.0),
) -> SphereLights:
    """Light directions of every image from the highlights on one sphere.

    Parameters
    ----------
    images : sequence of (row, col[, channel]) arrays, or a (light, row, col[, channel]) array
        The images (a crop around the sphere is enough if ``sphere`` is in its coordinates).
    sphere : Sphere
    median : array, optional
        The median image, subtracted before the highlight search.
    names : list of str, optional
        Image names for messages.
    saturation : float, optional
        Clipping level (dtype maximum for integer images).
    focal_length : float, optional
        Focal length in pixels: perspective model; orthographic when None.
    skip_unlit : bool
        Leave out images with no highlight (``found`` False, direction (0, 0, 1)) instead of raising.
    offset : (x, y)
        Added to the sphere's position in messages (when the images are crops).

    Returns
    -------
    SphereLights

    Raises
    ------
    CalibrationError
        Naming the images without a highlight (unless ``skip_unlit``) or a saturated sphere.
    """
    n_img = len(images)
    names = names or [f"image {i}" for i in range(n_img)]
    dirs = np.zeros((n_img, 3))
    normals = np.zeros((n_img, 3))
    conf = np.zeros(n_img)
    found = np.zeros(n_img, bool)
    hls: list[Highlight | None] = []
    missing = []
    shape = None
    warns = []
    for i in range(n_img):
        img = images[i]
        shape = np.asarray(img).shape[:2]
        hl = find_highlight(img, sphere, background=median, saturation=saturation, name=names[i], offset=offset)
        hls.append(hl)
        if hl is None:
            missing.append(names[i])
            dirs[i] = VIEWER
            normals[i] = VIEWER
            continue
        n, v = highlight_normal(hl.x, hl.y, sphere, focal_length=focal_length, image_shape=shape)
        l = reflect(n, v)
        if l[2] < 0:
            warns.append(f"{names[i]}: the highlight gives a light {np.degrees(np.arcsin(-l[2])):.1f} deg below the horizon; clamped to it")
            l[2] = 0.0
            l = _unit(l)
        dirs[i], normals[i], conf[i], found[i] = l, n, hl.confidence, True
    if missing and not skip_unlit:
        shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
        raise CalibrationError(
            f"no highlight found on the sphere at ({sphere.cx + offset[0]:.0f}, {sphere.cy + offset[1]:.0f}) in {shown}; "
            "check that the light was on, or pass --skip-unlit to leave them out"
        )
    if missing:
        warns.append(f"left out (no highlight): {', '.join(missing)}")
    return SphereLights(sphere, dirs, normals, hls, conf, found, warns)


def angular_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in degrees between unit vectors ``a`` and ``b`` ((..., 3) arrays)."""
    a, b = _unit(np.asarray(a, float)), _unit(np.asarray(b, float))
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))


# --------------------------------------------------------------------------------------------------
# near lights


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
        Per-ray weights (the highlight confidences); 0 leaves a ray out.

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
    d = _unit(np.asarray(directions, float))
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
    return sphere_centre_3d(sphere, shape)[None] + sphere.r * _unit(np.asarray(normals, float))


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
    wts = np.stack([np.where(m.found, np.maximum(m.confidence, 1e-3), 0.0) for m in measured])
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
    vec = np.empty((len(p), len(y), len(x), 3))
    vec[..., 0] = p[:, None, None, 0] - x[None, None, :]
    vec[..., 1] = p[:, None, None, 1] - y[None, :, None]
    vec[..., 2] = p[:, None, None, 2]
    d2 = np.sum(vec * vec, axis=-1)
    dirs = vec / np.sqrt(d2)[..., None]
    ref = np.sum(p * p, axis=1)
    fall = ref[:, None, None] / d2
    if vignetting_focal is not None:
        if vignetting_focal <= 0:
            raise ParameterError(f"vignetting_focal={vignetting_focal}: must be positive (pixels)")
        fall = fall * vignetting(shape, vignetting_focal, rows, cols)[None]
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


# --------------------------------------------------------------------------------------------------
# without a sphere: uncalibrated photometric stereo


ASSUMPTIONS = (
    "the region is Lambertian (rank 3) where it is used: shadowed, clipped and glossy pixels are dropped",
    "every light has the same intensity at the surface (fixes the 3x3 ambiguity up to a rotation)",
    "the region's mean normal faces the camera (fixes the rotation's tilt)",
    "near lights (seen as a falloff across the image) change direction little over the central "
    "quarter of the image, which alone is then factorised",
)


MIN_FALLOFF_SPAN = 0.05
"""The falloff cue needs the brightness of an image to change by 5% (median over lights) between
the image centre and its corner, relative to the mean light: far lights (a dome) show none, and
the tilt of the tesserae alone gives 1.4% on the simulator's dome."""


@dataclass
class SphereFreeEstimate:
    """Directions estimated without a sphere (a starting estimate, see ``assumptions``).

    ``directions`` (light, 3) unit vectors; ``intensity`` (light,) the relative strength each
    light needed (1 where the equal-intensity assumption holds); ``azimuth_method`` how the
    rotation about the view axis and the mirror were fixed (``falloff`` or ``anchors``), with
    ``azimuth_fit`` its agreement in [0, 1]; ``pixels`` the number of pixels used.
    """

    directions: np.ndarray
    intensity: np.ndarray
    azimuth_method: str
    azimuth_fit: float
    pixels: int
    assumptions: tuple[str, ...]


def _rotation_to_z(m: np.ndarray) -> np.ndarray:
    """Rotation matrix taking the unit vector ``m`` to (0, 0, 1) (Rodrigues)."""
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(m, z)
    s, c = np.linalg.norm(v), float(m @ z)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = v / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * (kx @ kx)


def _rank3_pixels(m: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Of ``keep``, the pixels a rank-3 model explains (drops gloss, interreflection): 5 passes."""
    base = keep
    for _ in range(5):
        # the light-side factor from the (light x light) Gram matrix: as the SVD's, much cheaper
        ev_g, u = np.linalg.eigh(m[:, keep] @ m[:, keep].T)
        lh = u[:, ::-1][:, :3] * np.sqrt(np.sqrt(np.maximum(ev_g[::-1][:3], 0.0)))
        fit = lh @ (np.linalg.pinv(lh) @ m)
        res = np.linalg.norm(m - fit, axis=0) / np.maximum(np.linalg.norm(m, axis=0), 1e-12)
        keep = base & (res <= 1.5 * np.median(res[keep]))  # a pixel may come back in a later pass
    return keep


def estimate_directions(
    stack: np.ndarray,
    *,
    mask: np.ndarray | None = None,
    anchors: dict[int, np.ndarray] | None = None,
    max_pixels: int = 20000,
    saturation: float | None = None,
    seed: int = 0,
) -> SphereFreeEstimate:
    """Light directions from the images alone: uncalibrated photometric stereo on a matte region.

    The luminance of Lambertian pixels is ``M = L B`` (light x 3 times 3 x pixel, [2]_), so an SVD
    gives ``L`` up to an invertible 3x3 ``A``. The ambiguity is fixed by stated assumptions
    (:data:`ASSUMPTIONS`): equal light intensities give ``A A^T`` (``l_i^T A A^T l_i = 1``, linear
    in its six entries), hence ``A`` up to a rotation; the region's mean normal facing the camera
    fixes the rotation's tilt. The rotation about the view axis (and a mirror) is then fixed by

    - ``anchors``: known directions of two or more images (for example two LEDs of a dome's
      layout, or two images calibrated on a sphere), by orthogonal Procrustes; or
    - the near-light falloff (no input needed): each image is brighter towards the light's foot,
      so the gradient of its log brightness less the mean over lights points at the light's
      azimuth (relative to the mean light's). Near lights also change direction across the image,
      which no rank-3 model holds, so then only the central quarter of the image is factorised.

    Parameters
    ----------
    stack : (light, row, col) or (light, row, col, channel) array
        Linear values (decode sRGB first).
    mask : (row, col) bool array, optional
        The matte region to use (default: every pixel; glossy ones are dropped by their residual).
    anchors : dict of int to (3,) array, optional
        Known directions of some images.
    max_pixels : int
        Pixels sampled (seeded) for the factorisation.
    saturation : float, optional
        Clipping level (the dtype maximum for integer stacks).

    Returns
    -------
    SphereFreeEstimate

    Raises
    ------
    CalibrationError
        When too few usable pixels remain, the region is not Lambertian enough to fix the
        ambiguity, or (without anchors) no falloff gradient is seen.
    """
    st = np.asarray(stack)
    sat = _saturation_level(st, saturation)
    if st.ndim == 3:
        st = st[..., None]
    if st.ndim != 4 or st.shape[0] < 4:
        raise ParameterError(f"stack: expected (light, row, col[, channel]) with >= 4 lights, got shape {np.shape(stack)}")
    n, h, w = st.shape[:3]
    use = np.ones((h, w), bool) if mask is None else np.asarray(mask, bool)
    if use.shape != (h, w):
        raise ParameterError(f"mask: shape {use.shape} differs from the images' {(h, w)}")
    rows, cols = np.nonzero(use)
    rng = np.random.default_rng(seed)
    if len(rows) > 3 * max_pixels:  # candidates: only these are read
        pick = np.sort(rng.choice(len(rows), 3 * max_pixels, replace=False))
        rows, cols = rows[pick], cols[pick]
    values = st[:, rows, cols]  # (light, pixel, channel)
    grey = values.astype(np.float64).mean(axis=2)
    top = float(np.percentile(grey, 99.9)) if grey.size else 0.0
    lit = np.all(grey > 0.02 * top, axis=0)  # lit by every light (no attached or cast shadow)
    if sat is not None:
        lit &= ~np.any(values >= sat, axis=(0, 2))
    rows, cols, grey = rows[lit], cols[lit], grey[:, lit]
    if len(rows) < 50:
        raise CalibrationError(f"only {len(rows)} pixels are lit by every light and unclipped; "
                               "give a larger matte region (mask) or calibrate with a sphere")
    if len(rows) > max_pixels:
        pick = rng.choice(len(rows), max_pixels, replace=False)
        rows, cols, grey = rows[pick], cols[pick], grey[:, pick]
    m = grey  # (light, pixel)
    keep = _rank3_pixels(m, np.ones(m.shape[1], bool))
    # the near-light cue: each image brightens towards its light's foot (grad log I ~ 3 P_xy / |P|^2,
    # inverse square and incidence); the mean over lights goes out with the albedo
    xs = cols - (w - 1) / 2.0
    ys = (h - 1) / 2.0 - rows
    logm = np.log(np.maximum(m[:, keep], 1e-12))
    ratio = logm - logm.mean(axis=0)
    g_design = np.column_stack([np.ones(int(keep.sum())), xs[keep], ys[keep]])
    g, *_ = np.linalg.lstsq(g_design, ratio.T, rcond=None)  # (3, light)
    grad = g[1] + 1j * g[2]
    span = float(np.median(np.abs(grad)) * np.hypot(h, w) / 2)
    near = span >= MIN_FALLOFF_SPAN
    if near:
        # near lights change direction across the image, which no rank-3 model holds: factorise
        # the central half of the image (a quarter of its area), where they change least
        central = keep & (np.abs(xs) <= w / 4) & (np.abs(ys) <= h / 4)
        if central.sum() >= 500:
            keep = _rank3_pixels(m, central)
    ev_g, u = np.linalg.eigh(m[:, keep] @ m[:, keep].T)
    lh = u[:, ::-1][:, :3] * np.sqrt(np.sqrt(np.maximum(ev_g[::-1][:3], 0.0)))
    bh = np.linalg.pinv(lh) @ m[:, keep]
    # equal intensities: l_i^T Q l_i = 1, Q = A A^T
    x, y, z = lh[:, 0], lh[:, 1], lh[:, 2]
    design = np.column_stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z])
    q6, *_ = np.linalg.lstsq(design, np.ones(n), rcond=None)
    q = np.array([[q6[0], q6[3], q6[4]], [q6[3], q6[1], q6[5]], [q6[4], q6[5], q6[2]]])
    ev, evec = np.linalg.eigh(q)
    if ev.min() <= 1e-9 * max(ev.max(), 1e-300):
        raise CalibrationError("the images do not fit equal-intensity lights on a Lambertian region; "
                               "choose a matte region (mask), apply the dome gains first, or use a sphere")
    a = evec @ np.diag(np.sqrt(ev)) @ evec.T
    l1 = lh @ a
    b1 = np.linalg.solve(a, bh)
    nrm = b1 / np.maximum(np.linalg.norm(b1, axis=0), 1e-12)
    mean_n = nrm.mean(axis=1)
    r1 = _rotation_to_z(mean_n / np.linalg.norm(mean_n))
    l2 = l1 @ r1.T
    intensity = np.linalg.norm(l2, axis=1)
    l2 = l2 / intensity[:, None]

    if anchors:
        idx = np.array(sorted(anchors))
        if len(idx) < 2:
            raise ParameterError("anchors: give the known directions of at least two images (one fixes the "
                                 "azimuth, the second the mirror)")
        target = _unit(np.array([anchors[i] for i in idx], float))
        method = "anchors"
    else:
        if not near:
            raise CalibrationError(
                f"cannot fix the azimuths: the lights' falloff changes the brightness by {100 * span:.1f}% "
                f"across the image (need {100 * MIN_FALLOFF_SPAN:.0f}%: far lights); give the directions of "
                "two images as anchors, or use a sphere")
        method = "falloff"
    best = None
    for mirror in (1.0, -1.0):
        lxy = mirror * l2[:, 0] + 1j * l2[:, 1]
        if anchors:
            # rotation taking the estimate's azimuths to the anchors' (weighted by their tilt)
            tgt = target[:, 0] + 1j * target[:, 1]
            prod = (tgt * np.conj(lxy[idx])).sum()
            agree = float(np.sum((tgt * np.conj(lxy[idx]) * np.exp(-1j * np.angle(prod))).real)
                          / max(np.sum(np.abs(tgt) * np.abs(lxy[idx])), 1e-300))
        else:
            # a near light at P brightens the image towards its foot: grad log I ~ 3 P_xy / |P|^2
            # (inverse square and incidence); the mean over lights was taken out with the albedo
            cen = lxy - lxy.mean()
            prod = (grad * np.conj(cen)).sum()
            agree = float(np.abs(prod) / max(np.sqrt((np.abs(grad) ** 2).sum() * (np.abs(cen) ** 2).sum()), 1e-300))
        phi0 = float(np.angle(prod))
        if best is None or agree > best[0]:
            best = (agree, mirror, phi0)
    fit, mirror, phi0 = best
    if fit < 0.5:
        raise CalibrationError(f"cannot fix the azimuths: the {method} cue agrees to {fit:.2f} only; "
                               "give the directions of two images as anchors, or use a sphere")
    c, s_ = np.cos(phi0), np.sin(phi0)
    rz = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]])
    dirs = _unit(l2 @ (rz @ np.diag([mirror, 1.0, 1.0])).T)
    dirs[:, 2] = np.maximum(dirs[:, 2], 0.0)
    return SphereFreeEstimate(_unit(dirs), intensity, method, fit, int(keep.sum()), ASSUMPTIONS)
