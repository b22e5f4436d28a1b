"""The highlight of one image on one sphere, located to a tenth of a pixel, clipped or not.

A light's highlight on a black glossy sphere is its specular lobe around the mirror point, the
point whose normal ``m`` halves the angle between the light and the viewer. Three localisers
estimate it (each measured in ``BENCHMARKS.md``, section *lights*):

``mirror``
    The centroid of the highlight **in normal space**: every pixel's sphere normal, weighted by its
    soft membership of the highlight (for a clipped highlight, how far it is between half the
    saturation and saturation; else its excess over half the peak) and by the sphere area it
    covers (``1 / n_z``). The clipped plateau of a lobe, a finite lamp's highlight and an elongated
    one are all regions symmetric about ``m`` on the sphere, though not in the image (the disc is
    foreshortened towards the rim), so this centroid is the mirror point where an image centroid is
    pulled towards the sphere's centre. The smallest worst case on clipped highlights under every
    effect measured (bloom, finite lamps, JPEG).
``falloff``
    A fit of the unclipped falloff around the highlight: a Blinn-Phong lobe ``(n . m)^e`` is
    ``log I = c_0 + e m . n``, linear in the normals, so a weighted least squares on the pixels that
    are above the noise but not clipped gives ``m = c / |c|``. The most accurate wherever that
    falloff is intact (unclipped, and clipped with bloom or a finite lamp), but JPEG ringing around
    a clipped plateau bends it.
``plateau``
    The centroid of the clipped pixels in the image (the field's usual method): no sub-pixel edge
    and the foreshortening bias; kept as the reference.

``auto`` (the default) takes ``mirror`` for a clipped highlight and ``falloff`` otherwise, falling
back to ``mirror`` when the fit is not a lobe. Each estimate carries its noise (propagated from the
robust noise of the residual image) and the distance between the two independent estimators,
which :func:`pipeline.lights.directions.direction_uncertainty` turns into degrees.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from pipeline.errors import CalibrationError, ParameterError
from pipeline.lights.geometry import grey, saturation_level
from pipeline.lights.spheres import Sphere

HIGHLIGHT_SEARCH = 0.85
"""Highlights are searched inside this fraction of the sphere radius. A light at the horizon puts
its highlight at ``sin(45 deg) = 0.707`` of the radius (orthographic), so 0.85 keeps every light
above the horizon and stays clear of the rim, where the fitted edge and the Fresnel brightening of
a glossy sphere would pull a centroid."""

MIN_HIGHLIGHT_SNR = 8.0
"""A highlight must stand this many robust noise sigmas above the sphere's own background."""

SATURATED_EVERYWHERE = 0.5
"""A sphere whose search disc is saturated over more than this fraction cannot give a highlight."""

LOCALISERS = ("auto", "mirror", "falloff", "plateau")


@dataclass(frozen=True)
class Highlight:
    """A highlight on a sphere: sub-pixel position ``(x, y) = (col, row)`` and how it was found.

    ``peak`` is the highlight's height above the sphere's own shading, in the image's units.
    ``confidence`` in [0, 1] is the product of the contrast term
    ``min(1, snr / (4 * MIN_HIGHLIGHT_SNR))``, the uniqueness term ``1 - second_ratio`` (energies
    of the two brightest blobs) and the saturation term (1 unclipped, at most 0.8 clipped).
    ``area`` is the blob's size in pixels (above half its peak), ``sigma_px`` the position's
    standard deviation from the image noise, ``disagreement_px`` the distance between the
    ``mirror`` and ``falloff`` estimates (0 when only one was possible), ``estimates`` every
    localiser's ``(x, y)``.
    """

    x: float
    y: float
    confidence: float
    snr: float
    saturated: bool
    second_ratio: float
    method: str
    area: float = 0.0
    sigma_px: float = 0.0
    disagreement_px: float = 0.0
    estimates: dict = field(default_factory=dict, compare=False)
    peak: float = 0.0

    def shifted(self, dx: float, dy: float) -> "Highlight":
        """The same highlight in a frame moved by ``(dx, dy)`` (a crop back to the whole image)."""
        moved = {k: (x + dx, y + dy) for k, (x, y) in self.estimates.items()}
        return Highlight(self.x + dx, self.y + dy, self.confidence, self.snr, self.saturated, self.second_ratio,
                         self.method, self.area, self.sigma_px, self.disagreement_px, moved, self.peak)


def find_highlight(
    image: np.ndarray,
    sphere: Sphere,
    *,
    background: np.ndarray | None = None,
    saturation: float | None = None,
    search: float = HIGHLIGHT_SEARCH,
    min_snr: float = MIN_HIGHLIGHT_SNR,
    method: str = "auto",
    name: str = "image",
    offset: tuple[float, float] = (0.0, 0.0),
) -> Highlight | None:
    """Find the highlight of one image on one sphere, to sub-pixel.

    The sphere's own shading is removed by subtracting ``background`` (the median image over the
    lights, when given) and the median of what remains inside the search disc. The bright blobs
    above half the peak are labelled; the most energetic one is the highlight (a second reflection
    is weaker); the localisers of the module docstring give its position.

    Parameters
    ----------
    image : (row, col) or (row, col, channel) array
        One image of the set, in its own units (linear values: decode sRGB first).
    sphere : Sphere
    background : (row, col) or (row, col, channel) array, optional
        The median image; subtracted before the search.
    saturation : float, optional
        The clipping level; the dtype's maximum for integer images, none for floats.
    search : float
        Fraction of the radius searched.
    min_snr : float
        The peak must be this many robust sigmas above the sphere's background.
    method : {"auto", "mirror", "falloff", "plateau"}
        The localiser (see the module docstring).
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
    if method not in LOCALISERS:
        raise ParameterError(f"method={method!r}: choose one of {', '.join(LOCALISERS)}")
    sat = saturation_level(image, saturation)
    win, xx, yy, disc = _search_window(sphere, search, np.shape(image)[:2])
    g = grey(image)[win]
    bg = grey(background)[win] if background is not None else np.zeros_like(g)
    clipped = _clipped(image, win, disc, sat, sphere, name, offset)
    d, level0, peak, noise = _residual(g, bg, disc)
    snr = peak / noise
    if snr < min_snr or peak <= 0:
        return None
    blob, second = _brightest_blob(d, disc, peak)
    clipped_blob = clipped & ndimage.binary_dilation(blob, iterations=1) & disc
    saturated = bool(clipped_blob.any())
    # the residual at saturation, per pixel (the background varies over the sphere)
    dsat = (sat - bg - level0) if saturated else None
    estimates, sigmas = _localise(d, blob, clipped, clipped_blob, dsat, peak, xx, yy, sphere, noise)
    chosen = _chosen_localiser(method, estimates, saturated)
    hx, hy = estimates[chosen]
    disagree = 0.0
    if "mirror" in estimates and "falloff" in estimates:
        (ax, ay), (bx, by) = estimates["mirror"], estimates["falloff"]
        disagree = float(np.hypot(ax - bx, ay - by))
    sat_term = 0.8 * min(1.0, 4.0 / max(float(clipped_blob.sum()), 4.0)) ** 0.25 if saturated else 1.0
    conf = min(1.0, snr / (4 * MIN_HIGHLIGHT_SNR)) * (1.0 - second) * sat_term
    return Highlight(float(hx), float(hy), float(conf), float(snr), saturated, float(second), chosen,
                     float(blob.sum()), float(sigmas[chosen]), disagree,
                     {k: (float(x), float(y)) for k, (x, y) in estimates.items()}, peak)


def _clipped(image, win, disc, sat, sphere: Sphere, name: str, offset):
    """The window's clipped pixels (any channel at ``sat``); refuses a sphere clipped nearly everywhere."""
    clipped = np.zeros(disc.shape, bool)
    if sat is None:
        return clipped
    px = np.asarray(image)[win]
    clipped = (px >= sat).any(axis=2) if px.ndim == 3 else px >= sat
    frac = float(clipped[disc].mean())
    if frac > SATURATED_EVERYWHERE:
        raise CalibrationError(
            f"{name}: the sphere at ({sphere.cx + offset[0]:.0f}, {sphere.cy + offset[1]:.0f}) is saturated "
            f"over {100 * frac:.0f}% of its disc; lower the exposure or the light's power and capture again")
    return clipped


def _residual(g, bg, disc):
    """The window less the background and the disc's median level; that level, the peak, the noise."""
    d = g - bg
    level0 = float(np.median(d[disc]))
    d = d - level0
    vals = d[disc]
    peak = float(vals.max())
    noise = max(1.4826 * float(np.median(np.abs(vals - np.median(vals)))), 1e-6 * max(float(np.abs(g[disc]).max()), 1e-12))
    return d, level0, peak, noise


def _localise(d, blob, clipped, clipped_blob, dsat, peak, xx, yy, sphere: Sphere, noise):
    """The position (x, y) and its sigma by each localiser that applies: {name: (x, y)}, {name: sigma}."""
    estimates, sigmas = {}, {}
    m = _mirror_centroid(d, blob, clipped_blob, dsat, peak, xx, yy, sphere, noise)
    if m is not None:
        estimates["mirror"], sigmas["mirror"] = m[:2], m[2]
    f = _falloff_fit(d, blob, clipped, xx, yy, sphere, noise, peak)
    if f is not None:
        estimates["falloff"], sigmas["falloff"] = f[:2], f[2]
    if clipped_blob.any():
        estimates["plateau"] = (float(xx[clipped_blob].mean()), float(yy[clipped_blob].mean()))
        sigmas["plateau"] = 0.5 / np.sqrt(float(clipped_blob.sum()))
    return estimates, sigmas


def _chosen_localiser(method: str, estimates: dict, saturated: bool) -> str:
    """``method``, or for ``auto`` the mirror centroid on a clipped highlight and the falloff fit
    otherwise; the mirror (or any estimate) where the chosen one gave none."""
    chosen = method
    if method == "auto":
        chosen = "mirror" if saturated or "falloff" not in estimates else "falloff"
    if chosen not in estimates:
        chosen = "mirror" if "mirror" in estimates else next(iter(estimates))
    return chosen


def _search_window(sphere: Sphere, search: float, shape: tuple[int, int]):
    """The window around the search disc: slices, absolute x and y grids, the disc mask."""
    h, w = shape
    rs = search * sphere.r
    y0, y1 = max(0, int(np.floor(sphere.cy - rs)) - 1), min(h, int(np.ceil(sphere.cy + rs)) + 2)
    x0, x1 = max(0, int(np.floor(sphere.cx - rs)) - 1), min(w, int(np.ceil(sphere.cx + rs)) + 2)
    if y1 - y0 < 3 or x1 - x0 < 3:
        raise ParameterError(f"sphere ({sphere.cx:.1f}, {sphere.cy:.1f}) r={sphere.r:.1f} is outside the {w}x{h} image")
    yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float64)
    disc = (xx - sphere.cx) ** 2 + (yy - sphere.cy) ** 2 <= rs**2
    return (slice(y0, y1), slice(x0, x1)), xx, yy, disc


def _brightest_blob(d: np.ndarray, disc: np.ndarray, peak: float) -> tuple[np.ndarray, float]:
    """The most energetic blob above half the peak, and the second's energy over the first's."""
    level = 0.5 * peak
    labels, n = ndimage.label((d > level) & disc, structure=np.ones((3, 3)))
    energies = ndimage.sum(d - level, labels, index=np.arange(1, n + 1))
    order = np.argsort(energies)[::-1]
    second = float(energies[order[1]] / energies[order[0]]) if n > 1 else 0.0
    return labels == int(order[0]) + 1, second


def _normals(xx: np.ndarray, yy: np.ndarray, sphere: Sphere) -> tuple[np.ndarray, np.ndarray]:
    """Orthographic sphere normals (..., 3) at image points and the sphere area per pixel (1 / n_z)."""
    nx = (xx - sphere.cx) / sphere.r
    ny = (sphere.cy - yy) / sphere.r
    nz = np.sqrt(np.clip(1.0 - nx * nx - ny * ny, 1e-4, 1.0))
    return np.stack([nx, ny, nz], axis=-1), 1.0 / nz


def _to_image(m: np.ndarray, sphere: Sphere) -> tuple[float, float]:
    return float(sphere.cx + sphere.r * m[0]), float(sphere.cy - sphere.r * m[1])


def _mirror_centroid(d, blob, clipped_blob, dsat, peak, xx, yy, sphere, noise):
    """Normal-space centroid of the highlight's soft membership: ``(x, y, sigma_px)`` or None."""
    near = ndimage.binary_dilation(blob | clipped_blob, iterations=2)
    if clipped_blob.any():
        half = 0.5 * dsat
        member = np.clip((d - half) / np.maximum(half, 1e-12), 0.0, 1.0)
        slope = np.where((member > 0) & (member < 1), 1.0 / np.maximum(half, 1e-12), 0.0)
    else:
        member = np.clip(d - 0.5 * peak, 0.0, None) / max(0.5 * peak, 1e-12)
        slope = np.where(member > 0, 1.0 / max(0.5 * peak, 1e-12), 0.0)
    member = np.where(near, member, 0.0)
    n, area = _normals(xx, yy, sphere)
    a = member * area
    total = float(a.sum())
    if total <= 0:
        return None
    m = (a[..., None] * n).sum(axis=(0, 1))
    m = m / np.linalg.norm(m)
    x, y = _to_image(m, sphere)
    # noise: d(centroid)/d(d_i) = area_i slope_i (p_i - centroid) / total, pixels independent
    gain = np.where(near, slope * area, 0.0) / total
    var = float(((gain * (xx - x)) ** 2 + (gain * (yy - y)) ** 2).sum()) * noise**2
    return x, y, float(np.sqrt(var))


def _falloff_fit(d, blob, clipped, xx, yy, sphere, noise, peak):
    """Log-linear lobe fit in normal space on unclipped pixels: ``(x, y, sigma_px)`` or None."""
    ry = yy[blob].mean()
    rx = xx[blob].mean()
    reach = max(3.0, 3.0 * np.sqrt(float(blob.sum()) / np.pi))
    top = float(d[~clipped].max()) if (~clipped).any() else peak
    use = ((xx - rx) ** 2 + (yy - ry) ** 2 <= reach**2) & ~ndimage.binary_dilation(clipped, iterations=1)
    use &= d > max(4.0 * noise, 0.03 * top)
    if use.sum() < 8:
        return None
    n, _ = _normals(xx[use], yy[use], sphere)
    z = np.log(d[use])
    wts = d[use] / noise  # a log value's noise is noise / d
    a = np.column_stack([np.ones(len(z)), n]) * wts[:, None]
    coef, *_ = np.linalg.lstsq(a, z * wts, rcond=None)
    c = coef[1:]
    e = float(np.linalg.norm(c))
    if not np.isfinite(e) or e <= 0:
        return None
    m = c / e
    x, y = _to_image(m, sphere)
    if m[2] <= 0 or np.hypot(x - rx, y - ry) > reach:
        return None
    # position = centre + r (m_x, -m_y), m = c / |c|: propagate the covariance of c through it
    cov = np.linalg.pinv(a.T @ a)[1:, 1:]
    jac = sphere.r / e * (np.eye(3) - np.outer(m, m))[:2]
    var = np.einsum("ij,jk,ik->i", jac, cov, jac)
    return x, y, float(np.sqrt(max(float(var.sum()), 0.0)))
