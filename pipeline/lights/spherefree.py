r"""Light directions without a sphere: uncalibrated photometric stereo on a matte region.

A starting estimate, with the ambiguity fixed by stated assumptions (:data:`ASSUMPTIONS`).

References
----------
.. [1] Hayakawa, "Photometric stereo under a light source with arbitrary motion",
       JOSA A 11(11), 1994.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.errors import CalibrationError, ParameterError
from pipeline.lights.geometry import saturation_level, unit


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
    sat = saturation_level(st, saturation)
    if st.ndim == 3:
        st = st[..., None]
    if st.ndim != 4 or st.shape[0] < 4:
        raise ParameterError(f"stack: expected (light, row, col[, channel]) with >= 4 lights, got shape {np.shape(stack)}")
    h, w = st.shape[1:3]
    use = np.ones((h, w), bool) if mask is None else np.asarray(mask, bool)
    if use.shape != (h, w):
        raise ParameterError(f"mask: shape {use.shape} differs from the images' {(h, w)}")
    rows, cols, m = _lit_samples(st, use, sat, max_pixels, seed)
    keep = _rank3_pixels(m, np.ones(m.shape[1], bool))
    xs = cols - (w - 1) / 2.0
    ys = (h - 1) / 2.0 - rows
    grad, span = _falloff_gradient(m, keep, xs, ys, h, w)
    near = span >= MIN_FALLOFF_SPAN
    if near:
        # near lights change direction across the image, which no rank-3 model holds: factorise
        # the central half of the image (a quarter of its area), where they change least
        central = keep & (np.abs(xs) <= w / 4) & (np.abs(ys) <= h / 4)
        if central.sum() >= 500:
            keep = _rank3_pixels(m, central)
    l2, intensity = _factorise(m[:, keep])
    dirs, method, fit = _fix_azimuths(l2, anchors, near, span, grad)
    return SphereFreeEstimate(unit(dirs), intensity, method, fit, int(keep.sum()), ASSUMPTIONS)


def _lit_samples(st, use, sat, max_pixels, seed):
    """Rows, columns and grey values (light, pixel) of up to ``max_pixels`` seeded pixels of ``use``
    lit by every light (no attached or cast shadow) and unclipped."""
    rows, cols = np.nonzero(use)
    rng = np.random.default_rng(seed)
    if len(rows) > 3 * max_pixels:  # candidates: only these are read
        pick = np.sort(rng.choice(len(rows), 3 * max_pixels, replace=False))
        rows, cols = rows[pick], cols[pick]
    values = st[:, rows, cols]  # (light, pixel, channel)
    grey = values.astype(np.float64).mean(axis=2)
    top = float(np.percentile(grey, 99.9)) if grey.size else 0.0
    lit = np.all(grey > 0.02 * top, axis=0)
    if sat is not None:
        lit &= ~np.any(values >= sat, axis=(0, 2))
    rows, cols, grey = rows[lit], cols[lit], grey[:, lit]
    if len(rows) < 50:
        raise CalibrationError(f"only {len(rows)} pixels are lit by every light and unclipped; "
                               "give a larger matte region (mask) or calibrate with a sphere")
    if len(rows) > max_pixels:
        pick = rng.choice(len(rows), max_pixels, replace=False)
        rows, cols, grey = rows[pick], cols[pick], grey[:, pick]
    return rows, cols, grey


def _falloff_gradient(m, keep, xs, ys, h, w):
    """The near-light cue: per light, the gradient of its log brightness less the mean over lights
    (complex, x + iy), and the median change it makes across the image.

    Each image brightens towards its light's foot (grad log I ~ 3 P_xy / |P|^2, inverse square and
    incidence); the mean over lights goes out with the albedo.
    """
    logm = np.log(np.maximum(m[:, keep], 1e-12))
    ratio = logm - logm.mean(axis=0)
    g_design = np.column_stack([np.ones(int(keep.sum())), xs[keep], ys[keep]])
    g, *_ = np.linalg.lstsq(g_design, ratio.T, rcond=None)  # (3, light)
    grad = g[1] + 1j * g[2]
    return grad, float(np.median(np.abs(grad)) * np.hypot(h, w) / 2)


def _factorise(m):
    """Unit directions (light, 3) up to a rotation about the view axis, and the intensities, from
    the rank-3 factorisation of ``m`` (light, pixel): equal intensities fix ``A A^T``, the mean
    normal facing the camera fixes the tilt."""
    ev_g, u = np.linalg.eigh(m @ m.T)
    lh = u[:, ::-1][:, :3] * np.sqrt(np.sqrt(np.maximum(ev_g[::-1][:3], 0.0)))
    bh = np.linalg.pinv(lh) @ m
    # equal intensities: l_i^T Q l_i = 1, Q = A A^T
    x, y, z = lh[:, 0], lh[:, 1], lh[:, 2]
    design = np.column_stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z])
    q6, *_ = np.linalg.lstsq(design, np.ones(len(lh)), rcond=None)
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
    return l2 / intensity[:, None], intensity


def _fix_azimuths(l2, anchors, near, span, grad):
    """The rotation about the view axis and the mirror, by the anchors or by the falloff cue.

    Returns the directions (light, 3), the method (``'anchors'`` or ``'falloff'``) and the cue's
    agreement in [0, 1].
    """
    if anchors:
        idx = np.array(sorted(anchors))
        if len(idx) < 2:
            raise ParameterError("anchors: give the known directions of at least two images (one fixes the "
                                 "azimuth, the second the mirror)")
        target = unit(np.array([anchors[i] for i in idx], float))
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
    dirs = unit(l2 @ (rz @ np.diag([mirror, 1.0, 1.0])).T)
    dirs[:, 2] = np.maximum(dirs[:, 2], 0.0)
    return dirs, method, fit
