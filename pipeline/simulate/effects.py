"""The optional effects, each a small pure function; the renderer calls one only when named."""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.simulate.effect_specs import BloomFx, JpegFx, LampFx, LightSpreadFx, NoiseFx

FULL_SCALE = 65535.0


def cast_shadows(height: np.ndarray, direction: np.ndarray, max_distance: float,
                 position: np.ndarray | None = None) -> np.ndarray:
    """Visibility ``(H, W)`` float32 of a light over a height field (1 lit, 0 shadowed).

    A pixel is in shadow when, marching from it towards the light in steps of one pixel, the
    height field rises above the ray: ``h(p + t d) > h(p) + t s``, with ``d`` the horizontal
    direction and ``s`` the slope of the ray. A directional light has one ``d`` and ``s``; a near
    light (``position``) has them per pixel, from the pixel towards the light's position. Heights
    are sampled bilinearly; outside the image nothing occludes.

    Parameters
    ----------
    height : (H, W) float32
        Height above the plane, pixels.
    direction : (3,) float
        Unit vector towards the light (x right, y up, z up); used when ``position`` is None.
    max_distance : float
        Longest shadow searched, pixels.
    position : (3,) float, optional
        Near light position (pixels, origin at the image centre, Y up).
    """
    h = height.astype(np.float32)
    rows_n, cols_n = h.shape
    visible = np.ones(h.shape, np.float32)
    span = float(h.max() - h.min())
    occluded = np.zeros(h.shape, bool)
    if position is None:
        lu, lv, lw = (float(c) for c in direction)
        rho = np.hypot(lu, lv)
        if rho < 1e-6:
            return visible
        d_col, d_row = lu / rho, -lv / rho
        slope = lw / rho
        steps = int(min(max_distance, np.ceil(span / max(slope, 1e-6))))
        for t in range(1, steps + 1):
            m = np.float32([[1, 0, t * d_col], [0, 1, t * d_row]])
            ahead = cv2.warpAffine(h, m, (cols_n, rows_n), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                   borderMode=cv2.BORDER_CONSTANT, borderValue=-1e9)
            occluded |= ahead > h + t * slope + 1e-3
    else:
        rows, cols = np.mgrid[0:rows_n, 0:cols_n].astype(np.float32)
        px, py, pz = (np.float32(c) for c in position)
        vx, vy = px - (cols - (cols_n - 1) / 2), py - ((rows_n - 1) / 2 - rows)
        rho = np.maximum(np.hypot(vx, vy), 1e-6)
        d_col, d_row = vx / rho, -vy / rho
        slope = (pz - h) / rho
        if float(slope.min()) <= 0:
            slope = np.maximum(slope, 1e-6)  # a light at or below a point: nothing above it
        steps = int(min(max_distance, np.ceil(span / float(slope.min()))))
        for t in range(1, steps + 1):
            ahead = cv2.remap(h, cols + t * d_col, rows + t * d_row, cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=-1e9)
            occluded |= (ahead > h + t * slope + 1e-3) & (t < rho)
    visible[occluded] = 0.0
    return visible


def vignetting_map(shape: tuple[int, int], strength: float) -> np.ndarray:
    """Radial gain ``(H, W)``: ``1 - strength (r / r_corner)^2``, 1 at the centre."""
    h, w = shape
    rows, cols = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = (cols - (w - 1) / 2) ** 2 + (rows - (h - 1) / 2) ** 2
    corner2 = ((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2
    return (1.0 - strength * r2 / corner2).astype(np.float32)


def distortion_maps(shape: tuple[int, int], k1: float, k2: float) -> tuple[np.ndarray, np.ndarray]:
    """Sampling maps for :func:`cv2.remap` that apply radial distortion.

    A scene point at undistorted position ``x_u`` (relative to the centre, normalised by the half
    diagonal) appears at ``x_d = x_u (1 + k1 r_u^2 + k2 r_u^4)``. For each output pixel ``x_d`` the
    map holds ``x_u``, found by fixed-point iteration.
    """
    h, w = shape
    rows, cols = np.mgrid[0:h, 0:w].astype(np.float64)
    cx, cy = (w - 1) / 2, (h - 1) / 2
    norm = np.hypot(cx, cy)
    xd, yd = (cols - cx) / norm, (rows - cy) / norm
    xu, yu = xd.copy(), yd.copy()
    for _ in range(20):
        r2 = xu * xu + yu * yu
        f = 1.0 + k1 * r2 + k2 * r2 * r2
        xu, yu = xd / f, yd / f
    return (xu * norm + cx).astype(np.float32), (yu * norm + cy).astype(np.float32)


def remap(image: np.ndarray, maps: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Resample ``(H, W, C)`` float32 at ``maps`` (bicubic, edges replicated)."""
    return cv2.remap(image, maps[0], maps[1], interpolation=cv2.INTER_CUBIC,
                     borderMode=cv2.BORDER_REPLICATE).reshape(image.shape)


def shift(image: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """Translate ``(H, W, C)`` float32 content by ``(dx, dy)`` = (col, row) pixels (bicubic)."""
    m = np.float32([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(image, m, (image.shape[1], image.shape[0]), flags=cv2.INTER_CUBIC,
                          borderMode=cv2.BORDER_REPLICATE).reshape(image.shape)


def light_gains(n: int, fx: LightSpreadFx, rng: np.random.Generator) -> np.ndarray:
    """Per-light, per-channel gains ``(N, 3)``: log-normal intensity times a colour tint."""
    intensity = np.exp(rng.normal(0.0, fx.intensity, n))
    tint = 1.0 + rng.normal(0.0, fx.colour, (n, 3))
    tint /= tint.mean(axis=1, keepdims=True)
    return (intensity[:, None] * np.clip(tint, 0.5, 1.5)).astype(np.float64)


def add_noise(dn: np.ndarray, fx: NoiseFx, rng: np.random.Generator) -> np.ndarray:
    """Shot noise (variance ``DN / gain``, ``gain = full_well / 65535`` e-/DN) plus read noise, in place."""
    gain = fx.full_well / FULL_SCALE
    sigma = np.sqrt(np.maximum(dn, 0.0) / gain + fx.read**2, dtype=np.float32)
    dn += sigma * rng.standard_normal(dn.shape, dtype=np.float32)
    return dn


def srgb_encode(x: np.ndarray) -> np.ndarray:
    """The sRGB transfer curve on linear values in [0, 1]."""
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)


def bloom(dn: np.ndarray, level: float, fx: BloomFx) -> np.ndarray:
    """Spill ``strength`` of the charge above ``level`` into a Gaussian of ``sigma`` px, in place.

    ``dn`` (H, W, C) float32 before clipping: what a saturated pixel cannot hold brightens its
    neighbours (the spill is symmetric about the plateau in the image, not on the sphere).
    """
    excess = np.maximum(dn - np.float32(level), 0.0)
    if excess.any():
        spill = cv2.GaussianBlur(excess, (0, 0), fx.sigma, borderType=cv2.BORDER_REFLECT).reshape(dn.shape)
        dn += np.float32(fx.strength) * spill
    return dn


def lamp_samples(direction: np.ndarray, fx: LampFx) -> np.ndarray:
    """``(samples, 3)`` unit directions spread evenly over a lamp's elliptical patch.

    The patch is centred on ``direction``; its long half-axis ``radius_deg * elongation`` runs along
    the azimuth (horizontal, tangent to a dome's ring), its short one ``radius_deg`` along the
    elevation. Points on a sunflower spiral (equal area) scaled to the ellipse; the mean direction
    is ``direction`` itself, as the patch is symmetric.
    """
    d = np.asarray(direction, np.float64)
    d = d / np.linalg.norm(d)
    along = np.cross([0.0, 0.0, 1.0], d)
    if np.linalg.norm(along) < 1e-9:
        along = np.array([1.0, 0.0, 0.0])
    along /= np.linalg.norm(along)
    up = np.cross(d, along)
    k = np.arange(fx.samples) + 0.5
    rho = np.sqrt(k / fx.samples)
    phi = k * np.pi * (3.0 - np.sqrt(5.0))
    a = np.tan(np.deg2rad(fx.radius_deg))
    u, v = a * fx.elongation * rho * np.cos(phi), a * rho * np.sin(phi)
    u, v = u - u.mean(), v - v.mean()
    pts = d[None] + u[:, None] * along[None] + v[:, None] * up[None]
    return pts / np.linalg.norm(pts, axis=1, keepdims=True)


def jpeg_roundtrip(image: np.ndarray, fx: JpegFx) -> np.ndarray:
    """Encode an (H, W, C) uint8 image as JPEG at ``quality`` and decode it back (blocking, ringing)."""
    bgr = image[..., ::-1] if image.shape[-1] == 3 else image[..., 0]
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(bgr), [cv2.IMWRITE_JPEG_QUALITY, int(fx.quality)])
    if not ok:  # a bug, never an input problem
        raise RuntimeError("JPEG encoding of a simulated image failed")
    out = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    return (out[..., ::-1] if image.shape[-1] == 3 else out[..., None]).reshape(image.shape)
