"""Campaigns: one large scene cut into overlapping tiles, each its own capture set and lights.

Tile ``(r, c)`` covers the big scene from ``offset = (c * step_x, r * step_y)`` with
``step = round(tile * (1 - overlap))``. A tile may be rotated in-plane by ``rotation`` degrees
(counter-clockwise as displayed): its image is the big scene around the tile centre rotated by that
angle. ``affine`` (2 x 3) maps a tile pixel ``(col, row, 1)`` to the big scene's ``(col, row)``.
Every tile gets its own light set (from the scene's ``[lights]``, its own random stream), its own
near-light positions if named, an optional exposure gain, and a calibration sphere.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import partial

import cv2
import numpy as np

from pipeline.errors import ParameterError
from pipeline.simulate.lights import make_lights, near_positions
from pipeline.simulate import effects as fxm
from pipeline.simulate.renderer import (
    Simulation,
    auto_exposure,
    build_maps,
    radiance_bound,
    render_capture,
    rng_for,
    true_maps,
)
from pipeline.simulate.scene import Scene, SphereSpec
from pipeline.simulate.surfaces import SurfaceMaps, add_sphere


class Tile:
    """One tile of a campaign: its capture set and where it truly is in the big scene.

    The capture set is rendered on first access of :attr:`simulation` (and kept); the writer
    renders, writes and releases one tile at a time, so a large campaign never holds every tile's
    images in memory at once.
    """

    def __init__(self, name, offset, rotation, gain, affine, grid, factory, size, spheres):
        self.name: str = name
        self.offset: tuple[float, float] = offset  # (x, y) of the unrotated tile origin, pixels
        self.rotation: float = rotation  # degrees, counter-clockwise as displayed
        self.gain: float = gain  # exposure gain of this tile
        self.affine: np.ndarray = affine  # (2, 3): tile (col, row, 1) -> big scene (col, row)
        self.grid: tuple[int, int] = grid  # (row, col) in the tile grid
        self.size: tuple[int, int] = size  # (height, width)
        self.spheres: list[dict] = spheres  # the tile's calibration sphere(s), tile pixels
        self._factory = factory
        self._sim: Simulation | None = None

    @property
    def simulation(self) -> Simulation:
        if self._sim is None:
            self._sim = self._factory()
        return self._sim

    @property
    def rendered(self) -> bool:
        return self._sim is not None

    def release(self) -> None:
        """Drop the rendered images (they are rendered again, identically, on the next access)."""
        self._sim = None

    @property
    def images(self) -> np.ndarray:
        return self.simulation.images

    def __repr__(self) -> str:
        return f"Tile({self.name!r}, offset={self.offset}, rotation={self.rotation}, gain={self.gain:.3f})"


@dataclass
class Campaign:
    """A rendered campaign: ``tiles``, the big scene's ``truth`` (maps) and ``info``."""

    name: str
    tiles: list[Tile]
    truth: dict[str, np.ndarray]
    info: dict
    capture_type: str
    hints: list[dict] = field(default_factory=list)

    def campaign_json(self) -> dict:
        """The ``campaign.json`` of ARCHITECTURE.md (positions and rotations are hints)."""
        return {"name": self.name, "capture_type": self.capture_type, "tiles": self.hints,
                "iiif": {"rights": "http://creativecommons.org/licenses/by/4.0/",
                         "required_statement": {"label": "Attribution",
                                                "value": "Simulated campaign rendered by tessera"},
                         "provider": {"label": "tessera (simulation)"}}}

    def tiles_json(self) -> list[dict]:
        """The truth of every tile for ``truth/tiles.json``."""
        return [
            {"name": t.name, "path": t.name, "grid": list(t.grid), "offset": list(t.offset),
             "rotation": t.rotation, "gain": t.gain, "affine": t.affine.tolist(),
             "size": list(t.size), "spheres": t.spheres}
            for t in self.tiles
        ]


def tile_name(r: int, c: int, rows: int, cols: int) -> str:
    return f"t{r}{c}" if rows <= 10 and cols <= 10 else f"t{r:02d}_{c:02d}"


def _affine(theta_deg: float, tile_shape, centre_xy) -> np.ndarray:
    th, tw = tile_shape
    t = math.radians(theta_deg)
    c, s = math.cos(t), math.sin(t)
    if abs(theta_deg % 90) < 1e-9:
        c, s = round(c), round(s)
    ct, rt = (tw - 1) / 2, (th - 1) / 2
    xc, yc = centre_xy
    return np.array([[c, -s, xc - c * ct + s * rt], [s, c, yc - s * ct - c * rt]], np.float64)


def sample_tile(big: SurfaceMaps, affine: np.ndarray, theta_deg: float, tile_shape) -> SurfaceMaps:
    """The maps seen by a tile whose pixels map to ``big`` through ``affine`` (normals rotated)."""
    th, tw = tile_shape
    rows, cols = np.mgrid[0:th, 0:tw].astype(np.float64)
    mx = (affine[0, 0] * cols + affine[0, 1] * rows + affine[0, 2]).astype(np.float32)
    my = (affine[1, 0] * cols + affine[1, 1] * rows + affine[1, 2]).astype(np.float32)

    def lin(a):
        return cv2.remap(a, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).reshape(
            (th, tw) + a.shape[2:])

    t = math.radians(theta_deg)
    c, s = math.cos(t), math.sin(t)
    n = lin(big.normals)
    n = np.stack([n[..., 0] * c - n[..., 1] * s, n[..., 0] * s + n[..., 1] * c, n[..., 2]], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    material = cv2.remap(big.material, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
    return SurfaceMaps(height=lin(big.height), normals=n.astype(np.float32), albedo=lin(big.albedo),
                       ks=lin(big.ks), exponent=lin(big.exponent), material=material)


def _crop(big: SurfaceMaps, y: int, x: int, th: int, tw: int) -> SurfaceMaps:
    win = (slice(y, y + th), slice(x, x + tw))
    return SurfaceMaps(*(a[win].copy() for a in (big.height, big.normals, big.albedo, big.ks,
                                                  big.exponent, big.material)))


def _render_tile(scene, maps, directions, source, name, exposure, gain, spheres, materials, extra):
    """Render one tile's capture set; ``maps`` makes its maps (:func:`_tile_maps`)."""
    sim = render_capture(scene, maps(), directions, source, key=(name,), exposure=exposure, gain=gain,
                         spheres=spheres, material_info=materials)
    sim.info.update(extra)
    return sim


def render_campaign(scene: Scene) -> Campaign:
    """Render every tile of a campaign scene (see the module docstring)."""
    spec = scene.campaign
    rows, cols = spec.tiles
    th, tw = spec.tile_size
    step_y, step_x = round(th * (1 - spec.overlap)), round(tw * (1 - spec.overlap))
    big_h, big_w = step_y * (rows - 1) + th, step_x * (cols - 1) + tw
    names = {tile_name(r, c, rows, cols) for r in range(rows) for c in range(cols)}
    unknown = sorted(set(spec.rotations) - names)
    if unknown:
        raise ParameterError(f"scene {scene.name!r}: campaign.rotations names unknown tiles {unknown}; "
                             f"tiles are {sorted(names)}")
    rotated = any(abs(a % 360) > 1e-9 for a in spec.rotations.values())
    margin = int(math.ceil((math.hypot(th, tw) - min(th, tw)) / 2)) + 2 if rotated else 0
    big, mat = build_maps(scene, shape=(big_h + 2 * margin, big_w + 2 * margin))
    plans = [_plan_tile(scene, big, mat["ids"], r, c, (step_y, step_x), margin)
             for r in range(rows) for c in range(cols)]
    exposure = _campaign_exposure(scene, plans)
    tiles, hints = _tiles_and_hints(scene, plans, exposure, mat["materials"])
    win = (slice(margin, margin + big_h), slice(margin, margin + big_w))
    capture_type = "free-hand" if scene.lights.kind == "free-hand" else plans[0][-1]
    info = {"scene": scene.name, "size": [big_h, big_w], "tiles": [rows, cols], "tile_size": [th, tw],
            "step": [step_y, step_x], "overlap": spec.overlap, "exposure": exposure,
            "effects": scene.effects.named(), "encoding": scene.encoding, "materials": mat["materials"]}
    return Campaign(name=scene.name, tiles=tiles, truth=true_maps(big, win, copy=False), info=info,
                    capture_type=capture_type, hints=hints)


def _plan_tile(scene: Scene, big: SurfaceMaps, ids, r: int, c: int, step: tuple[int, int], margin: int):
    """What tile (r, c) is made of: (r, c, name, rotation, (x, y), affine, maps, spheres, lights, source).

    ``maps`` is a function making the tile's maps from ``big`` when called (its crop with its
    sphere), so that a campaign holds the big scene and one tile's maps at a time, not every tile's."""
    spec = scene.campaign
    rows, cols = spec.tiles
    th, tw = spec.tile_size
    name = tile_name(r, c, rows, cols)
    theta = float(spec.rotations.get(name, 0.0))
    x, y = c * step[1], r * step[0]
    centre = (x + (tw - 1) / 2, y + (th - 1) / 2)
    affine = _affine(theta, (th, tw), centre)
    sph = None
    spheres = []
    if spec.sphere_radius > 0:
        sr = spec.sphere_radius
        jit = rng_for(scene.seed, "sphere", name).uniform(-0.2, 0.2, 2) * sr
        sph = SphereSpec(cx=float(tw - 1 - 1.6 * sr + jit[0]), cy=float(th - 1 - 1.6 * sr + jit[1]), r=sr)
        if sph.cx < sr or sph.cy < sr:
            raise ParameterError(f"scene {scene.name!r}: campaign.sphere_radius {sr} is too large "
                                 f"for {tw}x{th} tiles")
        spheres = [{"cx": sph.cx, "cy": sph.cy, "r": sph.r, "cz": 0.0}]
    maps = partial(_tile_maps, scene, big, ids, (x, y), affine, theta, margin, sph)
    directions, source = make_lights(scene.lights, rng_for(scene.seed, "lights", name))
    return (r, c, name, theta, (x, y), affine, maps, spheres, directions, source)


def _tile_maps(scene: Scene, big: SurfaceMaps, ids, xy: tuple[int, int], affine: np.ndarray, theta: float,
               margin: int, sphere: SphereSpec | None) -> SurfaceMaps:
    """The maps one tile sees of ``big`` (cropped, or resampled when rotated), with its sphere."""
    th, tw = scene.campaign.tile_size
    x, y = xy
    if abs(theta % 360) < 1e-9:
        maps = _crop(big, y + margin, x + margin, th, tw)
    else:
        shifted = affine.copy()
        shifted[:, 2] += margin
        maps = sample_tile(big, shifted, theta, (th, tw))
    if sphere is not None:
        add_sphere(maps, sphere, ids, focal_length=scene.camera.focal_length_px if scene.camera else None)
    return maps


def _campaign_exposure(scene: Scene, plans: list) -> float:
    """One exposure for the whole campaign: the radiance bound over all tiles (their gains and
    positions as :func:`render_capture` draws them), less the room for the per-tile gains."""
    fx = scene.effects
    bounds = []
    for _r, _c, name, _theta, _xy, _affine_, maps, _spheres, directions, _source in plans:
        key = (name,)
        gains = positions = None
        if fx.light_spread is not None:
            gains = fxm.light_gains(len(directions), fx.light_spread, rng_for(scene.seed, "spread", *key))
        if fx.near_lights is not None:
            positions = near_positions(directions, fx.near_lights, rng_for(scene.seed, "near", *key))
        bounds.append(radiance_bound(maps(), scene, gains, positions))
    return auto_exposure(max(bounds), scene) / (1.0 + scene.campaign.exposure_spread)


def _tiles_and_hints(scene: Scene, plans: list, exposure: float, materials) -> tuple[list, list]:
    """The tiles (each rendered when asked, with its exposure gain) and the position hints."""
    spec = scene.campaign
    th, tw = spec.tile_size
    tiles, hints = [], []
    hint_rng = rng_for(scene.seed, "hints")
    for r, c, name, theta, (x, y), affine, maps, spheres, directions, source in plans:
        gain = 1.0
        if spec.exposure_spread > 0:
            gain = float(rng_for(scene.seed, "gain", name).uniform(1 - spec.exposure_spread,
                                                                   1 + spec.exposure_spread))
        factory = partial(_render_tile, scene, maps, directions, source, name, exposure, gain, spheres,
                          materials, dict(scene=scene.name, tile=name, offset=[x, y], rotation=theta,
                                          affine=affine.tolist(), size=[th, tw]))
        tiles.append(Tile(name=name, offset=(float(x), float(y)), rotation=theta, gain=gain,
                          affine=affine, grid=(r, c), factory=factory, size=(th, tw), spheres=spheres))
        pos = np.array([x, y], float)
        if spec.position_error > 0:
            pos = pos + hint_rng.normal(0, spec.position_error, 2)
        hint = {"name": name, "path": name, "position": pos.round(2).tolist()}
        if spec.write_rotation_hints:
            hint["rotation"] = theta
        hints.append(hint)
    return tiles, hints
