"""Surfaces: per-pixel height, normal, albedo, specular lobe and material id.

Every generator returns a :class:`SurfaceMaps` of shape ``(H, W)``. Normals are unit vectors in the
project's frame (x right, y up, z towards the camera) and agree with the height map (both made from
one geometry), so cast shadows and shading tell the same story.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from pipeline.simulate.scene import (
    ChartSurface,
    CoinsSurface,
    DiscsSurface,
    FlatSurface,
    LeafSurface,
    MaterialSpec,
    MosaicSurface,
    SphereSpec,
    WhitePatchSpec,
)


@dataclass
class SurfaceMaps:
    """Per-pixel description of a surface.

    Attributes
    ----------
    height : (H, W) float32
        Height above the plane z = 0, pixels.
    normals : (H, W, 3) float32
        Unit normals (x right, y up, z towards the camera).
    albedo : (H, W, 3) float32
        Lambertian albedo per channel.
    ks : (H, W, 3) float32
        Specular strength per channel (coloured for metals).
    exponent : (H, W) float32
        Blinn-Phong exponent.
    material : (H, W) uint8
        Material id (see :data:`pipeline.simulate.materials.MATERIAL_IDS`).
    """

    height: np.ndarray
    normals: np.ndarray
    albedo: np.ndarray
    ks: np.ndarray
    exponent: np.ndarray
    material: np.ndarray
    overlays: list["SphereOverlay"] = field(default_factory=list)

    @property
    def shape(self) -> tuple[int, int]:
        return self.height.shape

    def copy(self) -> "SurfaceMaps":
        return SurfaceMaps(*(a.copy() for a in (self.height, self.normals, self.albedo, self.ks,
                                                 self.exponent, self.material)), overlays=list(self.overlays))


@dataclass
class SphereOverlay:
    """A sphere's pixels, shaded from 4 x 4 sub-samples each (the pixel integrates the highlight).

    Attributes
    ----------
    rows, cols : (M,) int
        Pixels the sphere covers at least partly.
    hit : (M, S) bool
        Sub-samples that see the sphere.
    normals, points : (M, S, 3) float32
        Sphere normal and 3-D point (pixel units, origin at the image centre) of each sub-sample.
    albedo, ks, exponent : float
        The sphere's material.
    bg_normals, bg_albedo, bg_ks : (M, 3) float32; bg_exponent, bg_height : (M,) float32
        The surface behind the sphere at the pixel centres (seen through the uncovered sub-samples).
    """

    rows: np.ndarray
    cols: np.ndarray
    hit: np.ndarray
    normals: np.ndarray
    points: np.ndarray
    albedo: float
    ks: float
    exponent: float
    bg_normals: np.ndarray
    bg_albedo: np.ndarray
    bg_ks: np.ndarray
    bg_exponent: np.ndarray
    bg_height: np.ndarray
    full: np.ndarray | None = None  # (M,) bool: the pixel is wholly on the sphere
    centre_normals: np.ndarray | None = None  # (M, 3) normal at the pixel centre (where full)
    centre_points: np.ndarray | None = None  # (M, 3)
    spread: np.ndarray | None = None  # (M,) bound of the normal's angle change within the pixel, rad


def _empty(shape: tuple[int, int]) -> SurfaceMaps:
    h, w = shape
    normals = np.zeros((h, w, 3), np.float32)
    normals[..., 2] = 1.0
    return SurfaceMaps(
        height=np.zeros((h, w), np.float32), normals=normals,
        albedo=np.zeros((h, w, 3), np.float32), ks=np.zeros((h, w, 3), np.float32),
        exponent=np.ones((h, w), np.float32), material=np.zeros((h, w), np.uint8),
    )


def _paint(maps: SurfaceMaps, mask: np.ndarray, name: str, mats: dict[str, MaterialSpec],
           ids: dict[str, int], albedo=None) -> None:
    """Give the pixels of ``mask`` the material ``name`` (its albedo, or ``albedo`` if given)."""
    if name not in mats:
        raise ValueError(f"unknown material {name!r}; known: {', '.join(sorted(mats))}")
    spec = mats[name]
    maps.albedo[mask] = spec.albedo if albedo is None else albedo
    maps.ks[mask] = spec.ks
    maps.exponent[mask] = spec.exponent
    maps.material[mask] = ids[name]


def _need(mats: dict, names, where: str) -> None:
    for name in names:
        if name not in mats:
            raise ValueError(f"unknown material {name!r} in {where}; known: {', '.join(sorted(mats))} "
                             "(or define it in [materials])")


def _object_albedo(spec: MaterialSpec, rng: np.random.Generator) -> np.ndarray:
    base = np.asarray(spec.albedo if not spec.palette else spec.palette[rng.integers(len(spec.palette))])
    if spec.jitter:
        base = base * (1.0 + spec.jitter * rng.standard_normal())
    return np.clip(base, 0.0, 1.0)


def _normals_from_height(height: np.ndarray) -> np.ndarray:
    """Unit normals of a height field (rows go down, y up): ``normalize(-dh/dx, -dh/dy, 1)``."""
    d_row, d_col = np.gradient(height.astype(np.float32))
    n = np.stack([-d_col, d_row, np.ones_like(height, dtype=np.float32)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return n.astype(np.float32)


def _grid(shape):
    rows, cols = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float32)
    return rows, cols


def mosaic(spec: MosaicSurface, shape, rng, mats, ids) -> SurfaceMaps:
    """Tesserae: a jittered grid of seeds, Voronoi cells, grout where two cells meet."""
    h, w = shape
    s = spec.tessera_size
    ny, nx = int(np.ceil(h / s)) + 2, int(np.ceil(w / s)) + 2
    gy, gx = np.mgrid[-1 : ny - 1, -1 : nx - 1].astype(np.float64)
    seeds = np.stack([(gy + 0.5) * s, (gx + 0.5) * s], axis=-1).reshape(-1, 2)
    seeds += rng.uniform(-0.35 * s, 0.35 * s, size=seeds.shape)
    rows, cols = _grid(shape)
    pix = np.stack([rows.ravel(), cols.ravel()], axis=-1)
    dist, idx = cKDTree(seeds).query(pix, k=2)
    cell = idx[:, 0].reshape(shape)
    grout = ((dist[:, 1] - dist[:, 0]) < spec.grout).reshape(shape)

    names = [n for n, f in spec.mix.items() if f > 0]
    if not names:
        raise ValueError("surface.mix needs at least one material with a positive fraction")
    _need(mats, names, "surface.mix")
    frac = np.asarray([spec.mix[n] for n in names], float)
    n_cells = len(seeds)
    kind = rng.choice(len(names), size=n_cells, p=frac / frac.sum())
    slope_std = np.tan(np.deg2rad(spec.tilt_deg))
    slopes = rng.normal(0.0, slope_std, size=(n_cells, 2))  # dh/dx, dh/dy (y up)
    albedo = np.stack([_object_albedo(mats[names[k]], rng) for k in kind]).astype(np.float32)

    maps = _empty(shape)
    gxs, gys = slopes[cell, 0].astype(np.float32), slopes[cell, 1].astype(np.float32)
    dx = cols - seeds[cell, 1].astype(np.float32)
    dy = -(rows - seeds[cell, 0].astype(np.float32))
    maps.height = np.where(grout, 0.0, spec.relief + gxs * dx + gys * dy).astype(np.float32)
    n = np.stack([-gxs, -gys, np.ones_like(gxs)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    maps.normals = np.where(grout[..., None], np.float32([0, 0, 1]), n).astype(np.float32)
    for k, name in enumerate(names):
        mask = (kind[cell] == k) & ~grout
        _paint(maps, mask, name, mats, ids, albedo=albedo[cell[mask]])
    _paint(maps, grout, "grout", mats, ids)
    return maps


def discs(spec: DiscsSurface, shape, rng, mats, ids) -> SurfaceMaps:
    """Round tesserae: discs thrown at random (largest first), kept where they clear the others by
    ``gap``; each a flat tilted plane of one material, near-black ones among them; grout between."""
    h, w = shape
    names = [n for n, f in spec.mix.items() if f > 0]
    if not names:
        raise ValueError("surface.mix needs at least one material with a positive fraction")
    _need(mats, names + [spec.dark_material], "surface.mix/dark_material")
    frac = np.asarray([spec.mix[n] for n in names], float)
    placed: list[tuple[float, float, float, str]] = []
    centres = np.empty((0, 2))
    radii = np.empty(0)
    mean_r = 0.5 * sum(spec.radius)
    tries = int(4 * h * w / (np.pi * mean_r**2)) + 50
    for _ in range(tries):
        dark = rng.random() < spec.dark_fraction
        r = rng.uniform(*(spec.dark_radius if dark else spec.radius))
        c = rng.uniform([-r, -r], [h + r, w + r])
        if len(radii) and np.any(np.hypot(*(centres - c).T) < radii + r + spec.gap):
            continue
        centres = np.vstack([centres, c])
        radii = np.append(radii, r)
        placed.append((c[0], c[1], r, spec.dark_material if dark else names[rng.choice(len(names), p=frac / frac.sum())]))
    maps = _empty(shape)
    _paint(maps, np.ones(shape, bool), "grout", mats, ids)
    rows, cols = _grid(shape)
    slope_std = np.tan(np.deg2rad(spec.tilt_deg))
    for cy, cx, r, name in placed:
        r0, r1 = max(int(cy - r - 1), 0), min(int(cy + r + 2), h)
        c0, c1 = max(int(cx - r - 1), 0), min(int(cx + r + 2), w)
        if r1 <= r0 or c1 <= c0:
            continue
        win = (slice(r0, r1), slice(c0, c1))
        inside = (rows[win] - cy) ** 2 + (cols[win] - cx) ** 2 <= r * r
        gx, gy = rng.normal(0.0, slope_std, 2)
        n = np.float32([-gx, -gy, 1.0]) / np.float32(np.sqrt(gx * gx + gy * gy + 1.0))
        maps.height[win][inside] = spec.relief + gx * (cols[win][inside] - cx) - gy * (rows[win][inside] - cy)
        maps.normals[win][inside] = n
        mask = np.zeros(shape, bool)
        mask[win] = inside
        _paint(maps, mask, name, mats, ids, albedo=_object_albedo(mats[name], rng))
    maps.height = np.maximum(maps.height, 0.0).astype(np.float32)
    return maps


def leaf(spec: LeafSurface, shape, rng, mats, ids) -> SurfaceMaps:
    """An elliptical leaf with a midrib and side veins, bulging over a paper background."""
    h, w = shape
    _need(mats, [spec.background], "surface.background")
    rows, cols = _grid(shape)
    angle = np.deg2rad(rng.uniform(15, 35))
    x = cols - (w - 1) / 2
    y = (h - 1) / 2 - rows
    u = x * np.cos(angle) + y * np.sin(angle)  # along the midrib
    v = -x * np.sin(angle) + y * np.cos(angle)
    a, b = 0.45 * min(h, w) / np.cos(angle) * 0.95, 0.22 * min(h, w)
    rho2 = (u / a) ** 2 + (v / b) ** 2
    inside = rho2 < 1.0
    height = np.where(inside, spec.bulge * (1.0 - rho2), 0.0)
    vein = np.exp(-((v / 1.2) ** 2)) * (np.abs(u) < a)
    t = np.tan(np.deg2rad(50))
    for k in range(spec.veins):
        u0 = -0.7 * a + 1.3 * a * k / max(spec.veins - 1, 1)
        for sgn in (1.0, -1.0):
            d = np.abs(sgn * v - (u - u0) / t) / np.sqrt(1 + 1 / t**2)  # distance to the vein line
            vein = np.maximum(vein, 0.6 * np.exp(-((d / 0.9) ** 2)) * (u > u0))
    vein *= inside
    height = (height + spec.vein_height * vein).astype(np.float32)
    maps = _empty(shape)
    maps.height = height
    maps.normals = _normals_from_height(height)
    _paint(maps, ~inside, spec.background, mats, ids)
    _paint(maps, inside, "leaf", mats, ids, albedo=_object_albedo(mats["leaf"], rng))
    _paint(maps, inside & (vein > 0.5), "vein", mats, ids)
    return maps


def coins(spec: CoinsSurface, shape, rng, mats, ids) -> SurfaceMaps:
    """Raised discs with a rim, a ring and a bust in relief, on paper; each coin one metal."""
    h, w = shape
    rows, cols = _grid(shape)
    lo, hi = spec.radius
    _need(mats, list(spec.metals) + [spec.background], "surface.metals/background")
    placed: list[tuple[float, float, float]] = []
    for _ in range(200 * spec.count):
        if len(placed) == spec.count:
            break
        r = rng.uniform(lo, hi) * min(h, w)
        cy, cx = rng.uniform(r + 2, h - r - 3), rng.uniform(r + 2, w - r - 3)
        if all(np.hypot(cx - px, cy - py) > r + pr + 3 for px, py, pr in placed):
            placed.append((cx, cy, r))
    maps = _empty(shape)
    _paint(maps, np.ones(shape, bool), spec.background, mats, ids)
    height = np.zeros(shape, np.float32)
    for k, (cx, cy, r) in enumerate(placed):
        d = np.hypot(cols - cx, rows - cy) / r
        disc = d < 1.0
        bx, by = cx + rng.uniform(-0.15, 0.15) * r, cy + rng.uniform(-0.15, 0.15) * r
        bust = np.exp(-(((cols - bx) ** 2 + (rows - by) ** 2) / (0.3 * r) ** 2))
        face = (np.where(d > 0.88, 1.0, 0.0) + 0.5 * np.exp(-((d - 0.75) / 0.03) ** 2) + 0.8 * bust)
        height = np.where(disc, spec.thickness + spec.relief * face, height).astype(np.float32)
        metal = spec.metals[k % len(spec.metals)]
        _paint(maps, disc, metal, mats, ids)
    maps.height = height
    maps.normals = _normals_from_height(height)
    return maps


def chart(spec: ChartSurface, shape, rng, mats, ids) -> SurfaceMaps:
    """A flat chart: ``rows x cols`` matte patches (the chart palette, in order) on a black card."""
    h, w = shape
    rows, cols = _grid(shape)
    maps = _empty(shape)
    _paint(maps, np.ones(shape, bool), "card", mats, ids)
    ph, pw = h / spec.rows, w / spec.cols
    fy, fx = (rows + 0.5) / ph, (cols + 0.5) / pw
    iy, ix = np.floor(fy).astype(int), np.floor(fx).astype(int)
    gap = spec.border / 2
    inside = (fy - iy > gap) & (fy - iy < 1 - gap) & (fx - ix > gap) & (fx - ix < 1 - gap)
    palette = mats["chart"].palette or [mats["chart"].albedo]
    k = (iy * spec.cols + ix) % len(palette)
    _paint(maps, inside, "chart", mats, ids, albedo=np.asarray(palette, np.float32)[k[inside]])
    return maps


def flat(spec: FlatSurface, shape, rng, mats, ids) -> SurfaceMaps:
    """One flat material everywhere."""
    maps = _empty(shape)
    _paint(maps, np.ones(shape, bool), spec.material, mats, ids)
    return maps


GENERATORS = {"mosaic": mosaic, "discs": discs, "leaf": leaf, "coins": coins, "chart": chart, "flat": flat}


def make_surface(spec, shape, rng, mats, ids) -> SurfaceMaps:
    """Build the maps of ``spec`` (one of the ``*Surface`` models) at ``shape = (H, W)``."""
    return GENERATORS[spec.kind](spec, tuple(shape), rng, mats, ids)


def _ray_sphere(x, y, centre, r, focal):
    """Rays from the camera ``(0, 0, f)`` through the plane points ``(x, y, 0)``: the nearest hit on
    the sphere. Returns ``(hit mask, points (..., 3))``."""
    d = np.stack([x, y, np.full_like(x, -focal)], axis=-1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    oc = np.array([0.0, 0.0, focal]) - centre
    b = d @ oc
    disc = b * b - (oc @ oc - r * r)
    hit = disc > 0
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    return hit, np.array([0.0, 0.0, focal]) + t[..., None] * d


def add_sphere(maps: SurfaceMaps, sphere: SphereSpec, ids: dict[str, int], *,
               focal_length: float | None = None) -> None:
    """Place a black glossy sphere (centre in the plane z = 0) over the surface, in place.

    Orthographic (``focal_length`` None): the normal at image point ``(x, y)`` inside the disc is
    ``((x-cx)/r, (cy-y)/r, sqrt(1-...))``. Perspective: each ray from the camera at ``(0, 0, f)``
    is intersected with the sphere (an off-centre sphere images as an ellipse). Every pixel the
    sphere touches is described by 4 x 4 sub-samples (a :class:`SphereOverlay` the renderer shades
    and averages, so the sharp highlight and the rim are integrated over the pixel). The maps get
    the sphere's normal, material and height (its upper surface, so near lights and shadows see it)
    where the pixel is fully covered; on the rim, albedo and ks are scaled by ``1 - coverage``.
    """
    h, w = maps.shape
    r = sphere.r
    reach = r + 2
    if focal_length is not None:
        off = np.hypot(sphere.cx - (w - 1) / 2, sphere.cy - (h - 1) / 2)
        reach = r * focal_length / (focal_length - r) + off * r / (focal_length - r) + 3
    r0, r1 = max(int(np.floor(sphere.cy - reach)), 0), min(int(np.ceil(sphere.cy + reach + 1)), h)
    c0, c1 = max(int(np.floor(sphere.cx - reach)), 0), min(int(np.ceil(sphere.cx + reach + 1)), w)
    rows, cols = np.mgrid[r0:r1, c0:c1].astype(np.float64)
    sub = (np.arange(4) + 0.5) / 4 - 0.5
    oy, ox = (a.ravel() for a in np.meshgrid(sub, sub, indexing="ij"))  # (S,) sub-sample offsets
    # image-plane coordinates (x right, y up, origin at the image centre) of pixel centres and sub-samples
    x, y = cols - (w - 1) / 2, (h - 1) / 2 - rows
    xs, ys = x[..., None] + ox, y[..., None] - oy
    centre = np.array([sphere.cx - (w - 1) / 2, (h - 1) / 2 - sphere.cy, 0.0])

    def trace(px, py):
        if focal_length is None:
            dx, dy = px - centre[0], py - centre[1]
            nz2 = 1.0 - (dx * dx + dy * dy) / (r * r)
            hit = nz2 > 0
            pts = np.stack([px, py, r * np.sqrt(np.clip(nz2, 0, 1))], axis=-1)
            return hit, pts
        return _ray_sphere(px, py, centre, r, focal_length)

    hit_s, pts_s = trace(xs, ys)
    cover = hit_s.mean(axis=-1)
    _, pts_c = trace(x, y)
    full = cover >= 1.0
    touched = cover > 0
    win = (slice(r0, r1), slice(c0, c1))
    ti = np.nonzero(touched)
    normals_s = (pts_s - centre) / r
    normals_s /= np.maximum(np.linalg.norm(normals_s, axis=-1, keepdims=True), 1e-12)
    normal_c = (pts_c - centre) / r
    normal_c /= np.maximum(np.linalg.norm(normal_c, axis=-1, keepdims=True), 1e-12)
    # the normal turns by ~1 / (r n_z) radians per pixel; half a diagonal, with a margin
    spread = 1.0 / (r * np.maximum(normal_c[..., 2], 0.05))
    maps.overlays.append(SphereOverlay(
        rows=ti[0] + r0, cols=ti[1] + c0, hit=hit_s[ti], normals=normals_s[ti].astype(np.float32),
        points=pts_s[ti].astype(np.float32), albedo=sphere.albedo, ks=sphere.ks, exponent=sphere.exponent,
        bg_normals=maps.normals[win][ti].copy(), bg_albedo=maps.albedo[win][ti].copy(),
        bg_ks=maps.ks[win][ti].copy(), bg_exponent=maps.exponent[win][ti].copy(),
        bg_height=maps.height[win][ti].copy(), full=full[ti],
        centre_normals=normal_c[ti].astype(np.float32), centre_points=pts_c[ti].astype(np.float32),
        spread=spread[ti].astype(np.float32),
    ))
    maps.normals[win][full] = normal_c[full]
    maps.albedo[win][full] = sphere.albedo
    maps.ks[win][full] = sphere.ks
    maps.exponent[win][full] = sphere.exponent
    rim = touched & ~full
    maps.albedo[win][rim] *= (1.0 - cover[rim])[:, None]
    maps.ks[win][rim] *= (1.0 - cover[rim])[:, None]
    maps.material[win][cover >= 0.5] = ids["sphere"]
    height = maps.height[win]
    height[full] = np.maximum(height[full], pts_c[..., 2][full])


def add_white_patch(maps: SurfaceMaps, patch: WhitePatchSpec, ids: dict[str, int]) -> None:
    """A flat matte white patch over ``region = [x, y, w, h]``, in place."""
    x, y, pw, ph = patch.region
    win = (slice(y, y + ph), slice(x, x + pw))
    maps.normals[win] = (0.0, 0.0, 1.0)
    maps.height[win] = float(maps.height[win].mean())
    maps.albedo[win] = patch.albedo
    maps.ks[win] = 0.0
    maps.exponent[win] = 1.0
    maps.material[win] = ids["white"]
