"""The radiance model of :mod:`pipeline.simulate.renderer`'s docstring, one light at a time.

Blinn-Phong direct light on the surface maps (and on the spheres' sub-sampled overlays), times the
per-light gains, the inverse-square falloff and the cast-shadow visibility, plus the ambient level;
each factor computed only when its effect is named.
"""

from __future__ import annotations

import numpy as np

from pipeline.simulate import effects as fxm
from pipeline.simulate.scene import Scene
from pipeline.simulate.surfaces import SurfaceMaps


def _dot(a, b):
    """Dot product over the last axis of (..., 3) arrays (or a (3,) vector), component-wise (fast)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _blinn(n, light, view, albedo, ks, exponent):
    """Direct radiance factor ``albedo max(0, n.l) + ks [n.l > 0] max(0, n.h)^exponent``.

    ``n`` (..., 3); ``light``, ``view`` (..., 3) or (3,). The power is evaluated only where it can
    matter: ``(n.h)^e < exp(-30)`` wherever ``n.h < 1 - 30 / e``.
    """
    ndl = _dot(n, light)
    ndv = n[..., 2] if view is _V else _dot(n, view)
    if light.ndim == 1 and view.ndim == 1:
        ldv = float(light @ view)
    else:
        ldv = _dot(np.broadcast_to(light, n.shape) if light.ndim == 1 else light,
                   np.broadcast_to(view, n.shape) if view.ndim == 1 else view)
    ndh = (ndl + ndv) / np.sqrt(np.maximum(2.0 + 2.0 * ldv, 1e-12))
    exponent = np.broadcast_to(np.asarray(exponent, np.float32), ndh.shape)
    sel = (ndl > 0) & (ndh > 1.0 - 30.0 / exponent)
    spec = np.zeros(ndh.shape, np.float32)
    spec[sel] = np.power(np.minimum(ndh[sel], 1.0), exponent[sel])
    diff = np.maximum(ndl, 0.0)
    if np.ndim(albedo) and np.shape(albedo)[-1] == 3:
        return albedo * diff[..., None] + ks * spec[..., None]
    return albedo * diff + ks * spec


_V = np.array([0.0, 0.0, 1.0], np.float32)


def _light_view(points, light, position, focal):
    """Unit light and viewer vectors at ``points`` (..., 3) (or (3,) when constant), and the falloff."""
    if position is None:
        lvec, fall = np.asarray(light, np.float32), None
    else:
        p = np.asarray(position, np.float32)
        v = p - points
        d2 = _dot(v, v)
        lvec, fall = v / np.sqrt(d2)[..., None], (p @ p) / d2
    if focal is None:
        view = _V
    else:
        view = np.array([0.0, 0.0, focal], np.float32) - points
        view = view / np.sqrt(_dot(view, view))[..., None]
    return lvec, view, fall


def _overlay_direct(ov, light, position, focal, shape) -> np.ndarray:
    """Direct radiance ``(M, 3)`` of a sphere's pixels: the mean over sub-samples of the sphere where
    a sub-sample sees it, and of the background (at the pixel centre) where it does not.

    Sub-samples are shaded only where they matter: on the rim, and where the highlight can reach
    the pixel (its centre's half-vector within the lobe's width plus the normal's spread over the
    pixel); elsewhere the sphere is shaded at the pixel centre.
    """
    h, w = shape
    out_sphere = np.zeros(len(ov.rows), np.float32)
    lc, vc, fc = _light_view(ov.centre_points, light, position, focal)
    ndl_c = _dot(ov.centre_normals, lc)
    ndv_c = _dot(ov.centre_normals, vc) if vc.ndim > 1 else ov.centre_normals[:, 2]
    ldv_c = _dot(np.broadcast_to(lc, vc.shape) if lc.ndim == 1 else lc, vc) if (lc.ndim > 1 or vc.ndim > 1) \
        else float(lc @ vc)
    ndh_c = np.clip((ndl_c + ndv_c) / np.sqrt(np.maximum(2.0 + 2.0 * ldv_c, 1e-12)), -1.0, 1.0)
    lobe = np.arccos(max(1.0 - 30.0 / ov.exponent, -1.0))
    need = ~ov.full | (np.arccos(ndh_c) - ov.spread < lobe)
    easy = ~need
    if easy.any():
        out_sphere[easy] = ov.albedo * np.maximum(ndl_c[easy], 0.0) * (1.0 if fc is None else fc[easy])
    if need.any():
        pts = ov.points[need]
        lvec, view, fall = _light_view(pts, light, position, focal)
        sphere = _blinn(ov.normals[need], lvec, view, ov.albedo, ov.ks, ov.exponent)
        if fall is not None:
            sphere = sphere * fall
        out_sphere[need] = np.where(ov.hit[need], sphere, 0.0).mean(axis=-1)
    cover = ov.hit.mean(axis=-1)
    bg_pts = np.stack([ov.cols - (w - 1) / 2, (h - 1) / 2 - ov.rows, ov.bg_height], axis=-1).astype(np.float32)
    lb, vb, fb = _light_view(bg_pts, light, position, focal)
    bg = _blinn(ov.bg_normals, lb, vb, ov.bg_albedo, ov.bg_ks, ov.bg_exponent)
    if fb is not None:
        bg = bg * fb[:, None]
    return (out_sphere[:, None] + (1.0 - cover)[:, None] * bg).astype(np.float32)


def shade(maps: SurfaceMaps, directions: np.ndarray, scene: Scene, *, gains=None,
          positions=None) -> np.ndarray:
    """Linear radiance ``(N, H, W, 3)`` float32 (before optics and sensor); see :func:`iter_shade`."""
    h, w = maps.shape
    out = np.empty((len(directions), h, w, 3), np.float32)
    for i, rad in enumerate(iter_shade(maps, directions, scene, gains=gains, positions=positions)):
        out[i] = rad
    return out


def iter_shade(maps: SurfaceMaps, directions: np.ndarray, scene: Scene, *, gains=None, positions=None):
    """Yield the linear radiance ``(H, W, 3)`` float32 of each light in turn (before optics and sensor).

    ``n . h = (n . l + n . V) / sqrt(2 + 2 l . V)`` with ``h = normalize(l + V)``; for the
    orthographic camera ``V = (0, 0, 1)``, with ``[camera]`` V is per pixel. The specular power is
    evaluated only on pixels whose ``ks`` is non-zero.
    """
    fx = scene.effects
    h, w = maps.shape
    nx, ny, nz = (np.ascontiguousarray(maps.normals[..., k]) for k in range(3))
    glossy = np.flatnonzero(maps.ks.max(axis=-1) > 0)
    exponent = maps.exponent.ravel()[glossy]
    if positions is not None or scene.camera is not None:
        rows, cols = np.mgrid[0:h, 0:w].astype(np.float32)
        px, py, pz = cols - (w - 1) / 2, (h - 1) / 2 - rows, maps.height.astype(np.float32)
    view = None
    focal = scene.camera.focal_length_px if scene.camera is not None else None
    if scene.camera is not None:
        f = np.float32(scene.camera.focal_length_px)
        vx, vy, vz = -px, -py, f - pz
        inv = 1.0 / np.sqrt(vx * vx + vy * vy + vz * vz)
        view = [(c * inv).ravel()[glossy] for c in (vx, vy, vz)]
        ndv = (nx.ravel()[glossy] * view[0] + ny.ravel()[glossy] * view[1] + nz.ravel()[glossy] * view[2])
    else:
        ndv = nz.ravel()[glossy]
    ambient = fx.ambient.level * maps.albedo if fx.ambient is not None else None
    for i, l_centre in enumerate(directions):
        # a finite lamp is the mean of point lights over its patch (effects.lamp)
        samples = [l_centre] if fx.lamp is None else fxm.lamp_samples(l_centre, fx.lamp)
        rad_sum = None
        for l in samples:
            position = None
            if positions is not None:  # a near lamp's patch at the lamp's distance
                position = positions[i] if fx.lamp is None else np.linalg.norm(positions[i]) * np.asarray(l)
            if positions is None:
                lx, ly, lz = (np.float32(c) for c in l)
                scale = None
            else:
                p = np.asarray(position, np.float32)
                vx, vy, vz = p[0] - px, p[1] - py, p[2] - pz
                d2 = vx * vx + vy * vy + vz * vz
                inv = 1.0 / np.sqrt(d2)
                lx, ly, lz = vx * inv, vy * inv, vz * inv
                scale = np.float32(p @ p) / d2
            ndl = nx * lx + ny * ly + nz * lz
            diff = np.maximum(ndl, 0.0)
            spec = np.zeros(h * w, np.float32)
            if glossy.size:
                lg = [c if np.ndim(c) == 0 else c.ravel()[glossy] for c in (lx, ly, lz)]
                ldv = lg[2] if view is None else lg[0] * view[0] + lg[1] * view[1] + lg[2] * view[2]
                ndl_g = ndl.ravel()[glossy]
                ndh = np.clip((ndl_g + ndv) / np.sqrt(np.maximum(2.0 + 2.0 * ldv, 1e-12)), 0.0, 1.0)
                spec[glossy] = np.where(ndl_g > 0, np.power(ndh, exponent), 0.0)
            spec = spec.reshape(h, w)
            if fx.shadows is not None:
                vis = fxm.cast_shadows(maps.height, l, fx.shadows.max_distance, position)
                diff = diff * vis
                spec = spec * vis
            if scale is not None:
                diff = diff * scale
                spec = spec * scale
            rad = maps.albedo * diff[..., None]
            if glossy.size:
                rad += maps.ks * spec[..., None]
            for ov in maps.overlays:
                direct = _overlay_direct(ov, l, position, focal, (h, w))
                if fx.shadows is not None:
                    direct *= vis[ov.rows, ov.cols][:, None]
                rad[ov.rows, ov.cols] = direct
            rad_sum = rad if rad_sum is None else rad_sum + rad
        rad = rad_sum if fx.lamp is None else rad_sum / np.float32(len(samples))
        if gains is not None:
            rad *= gains[i].astype(np.float32)
        if ambient is not None:
            rad += ambient
        yield rad
