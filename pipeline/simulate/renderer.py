"""Render a capture set from a scene: linear radiance, then the sensor, then 16-bit encoding.

Per light ``i``, pixel ``p`` and channel ``c`` (orthographic camera, viewer ``V = (0, 0, 1)``):

.. math::

    E_{ipc} = g_{ic} f_{ip} v_{ip} \\left[ \\rho_{pc} \\max(0, n_p \\cdot l_{ip})
              + k_{s,pc} [n_p \\cdot l_{ip} > 0] \\max(0, n_p \\cdot h_{ip})^{\\alpha_p} \\right]
              + k_a \\rho_{pc}

with ``h = normalize(l + V)`` (Blinn-Phong), ``g`` the per-light gains (``light_spread``), ``f`` the
inverse-square falloff (``near_lights``, 1 at the image centre), ``v`` the cast-shadow visibility
(``shadows``) and ``k_a`` the ambient level (``ambient``); each factor is 1 (or 0) and not computed
unless its effect is named. Then vignetting, misregistration and lens distortion resample the
radiance image; the sensor scales to DN (``exposure``), adds noise, clips, and encodes to uint16.
Lights are rendered one at a time through optics and sensor, so only the finished images are held.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from pipeline.errors import ParameterError
from pipeline.simulate import effects as fxm
from pipeline.simulate.lights import make_lights, near_positions, perturb_directions
from pipeline.simulate.materials import scene_materials
from pipeline.simulate.scene import Scene
from pipeline.simulate.shading import iter_shade
from pipeline.simulate.surfaces import SurfaceMaps, add_sphere, add_white_patch, make_surface

HEADROOM = 0.95
"""The auto exposure maps the largest possible radiance to this fraction of 65535."""


@dataclass
class Simulation:
    """One simulated capture set.

    Attributes
    ----------
    images : (N, H, W, C) uint16 (uint8 when the scene's ``bit_depth`` is 8)
    lights : (N, 3) float64
        Directions as written to the ``.lp`` (with ``light_error`` if named).
    true_lights : (N, 3) float64
        Directions used to render (from the image centre for near lights).
    truth : dict of str -> ndarray
        ``normals`` (3, H, W), ``albedo`` (3, H, W), ``gloss`` (H, W) (mean ks), ``specular``
        (3, H, W), ``exponent`` (H, W), ``height`` (H, W), ``materials`` (H, W) uint8, ``lights``
        (N, 3); with effects: ``light_positions`` (N, 3), ``light_gains`` (N, 3), ``shifts`` (N, 2)
        (col, row), ``vignetting`` (H, W), ``saturated`` (N,) fraction of clipped samples.
    info : dict
        JSON-able scalars for ``truth.json`` (materials, spheres, white region, exposure...).
    meta : dict
        The ``capture.json`` fields.
    names : list of str
        Image file names.
    """

    images: np.ndarray | None
    lights: np.ndarray
    true_lights: np.ndarray
    truth: dict[str, np.ndarray]
    info: dict
    meta: dict
    names: list[str] = field(default_factory=list)
    producer: object = None  # lazy simulations: a function returning a fresh image generator

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.truth["height"].shape)

    def iter_images(self):
        """The images one at a time, ``(H, W, C)`` each (rendered now if the simulation is lazy;
        ``truth["saturated"]`` is complete once the iteration ends)."""
        if self.images is not None:
            yield from self.images
        else:
            yield from self.producer()


def rng_for(seed: int, *keys: str | int) -> np.random.Generator:
    """An independent random stream per purpose, so naming one effect changes nothing else."""
    words = [seed] + [zlib.crc32(str(k).encode()) for k in keys]
    return np.random.default_rng(words)


def build_maps(scene: Scene, shape=None, rng=None) -> tuple[SurfaceMaps, dict]:
    """The surface of ``scene`` with its spheres and white patch; also the material table."""
    mats, ids = scene_materials(scene)
    shape = tuple(scene.size) if shape is None else tuple(shape)
    rng = rng_for(scene.seed, "surface") if rng is None else rng
    try:
        maps = make_surface(scene.surface, shape, rng, mats, ids)
    except ValueError as exc:
        raise ParameterError(f"scene {scene.name!r}: surface: {exc}") from None
    focal = scene.camera.focal_length_px if scene.camera is not None else None
    for sphere in scene.spheres if scene.campaign is None else []:
        add_sphere(maps, sphere, ids, focal_length=focal)
    if scene.white_patch is not None and scene.campaign is None:
        add_white_patch(maps, scene.white_patch, ids)
    return maps, {"materials": {str(i): n for n, i in ids.items()}, "ids": ids, "specs": mats}


def falloff_bound(positions: np.ndarray, shape: tuple[int, int], top: float) -> float:
    """Largest inverse-square gain ``|P|^2 / |P - X|^2`` over the image rectangle (heights <= top)."""
    h, w = shape
    hx, hy = (w - 1) / 2, (h - 1) / 2
    dx = positions[:, 0] - np.clip(positions[:, 0], -hx, hx)
    dy = positions[:, 1] - np.clip(positions[:, 1], -hy, hy)
    dz = np.maximum(positions[:, 2] - top, 1.0)
    return float(np.max(np.sum(positions**2, axis=1) / (dx**2 + dy**2 + dz**2)))


def radiance_bound(maps: SurfaceMaps, scene: Scene, gains=None, positions=None) -> float:
    """An upper bound of the linear radiance any pixel can reach in this scene."""
    peak = float(np.max(maps.albedo.max(axis=-1) + maps.ks.max(axis=-1)))
    if gains is not None:
        peak *= float(gains.max())
    if positions is not None:
        peak *= falloff_bound(positions, maps.shape, float(maps.height.max()))
    if scene.effects.ambient is not None:
        peak += scene.effects.ambient.level * float(maps.albedo.max())
    return max(peak, 1e-6)


def expose(radiance: np.ndarray, scene: Scene, exposure: float, rng_noise=None, *,
           index: int | None = None) -> tuple[np.ndarray, float | None]:
    """Sensor for one image ``(H, W, 3)``: DN = radiance * exposure, noise, clipping, encoding.

    Works in place on ``radiance``. Returns the image (uint16, or uint8 for ``bit_depth = 8``) and,
    when saturation is named, the fraction of clipped samples.
    """
    fx = scene.effects
    dn = radiance
    dn *= np.float32(exposure)
    if fx.noise is not None:
        fxm.add_noise(dn, fx.noise, rng_noise)
    level = fxm.FULL_SCALE * (fx.saturation.level if fx.saturation is not None else 1.0)
    if fx.bloom is not None:
        fxm.bloom(dn, level, fx.bloom)
    saturated = None
    if fx.saturation is not None:
        saturated = float(np.mean(dn > level))
    elif scene.exposure != "auto":
        over = float(np.mean(dn > level))
        if over > 0:
            which = "" if index is None else f" of image {index + 1}"
            raise ParameterError(
                f"scene {scene.name!r}: exposure = {scene.exposure} overflows 16 bit in {over:.2%} of "
                f"the samples{which}; lower 'exposure' or name [effects.saturation]")
    if not np.isfinite(dn).all():  # a bug, never an input problem: refuse to write garbage
        raise RuntimeError(f"scene {scene.name!r}: non-finite radiance rendered; please report this scene")
    np.clip(dn, 0.0, level, out=dn)
    if scene.encoding == "srgb":
        dn = fxm.srgb_encode(dn / fxm.FULL_SCALE) * np.float32(fxm.FULL_SCALE)
    if scene.channels == 1:
        dn = dn.mean(axis=-1, keepdims=True)
    if scene.bit_depth == 8:
        dn *= np.float32(255.0 / fxm.FULL_SCALE)
        np.rint(dn, out=dn)
        if fx.jpeg is not None:
            return fxm.jpeg_roundtrip(dn.astype(np.uint8), fx.jpeg), saturated
        return dn.astype(np.uint8), saturated
    np.rint(dn, out=dn)
    return dn.astype(np.uint16), saturated


def auto_exposure(bound: float, scene: Scene) -> float:
    """DN per unit radiance: the bound maps to ``HEADROOM`` of full scale (times ``overexpose``)."""
    if scene.exposure != "auto":
        return float(scene.exposure)
    e = HEADROOM * fxm.FULL_SCALE / bound
    if scene.effects.saturation is not None:
        e *= scene.effects.saturation.overexpose
    return e


def render_capture(scene: Scene, maps: SurfaceMaps, directions: np.ndarray, source: str, *,
                   key: tuple = (), exposure: float | None = None, gain: float = 1.0,
                   spheres: list[dict] | None = None, white_region=None, material_info=None,
                   lazy: bool = False) -> Simulation:
    """Render one capture set of ``maps`` under ``directions``; ``key`` separates random streams.

    ``lazy``: render nothing yet; :meth:`Simulation.iter_images` renders one image at a time.
    """
    fx = scene.effects
    n = len(directions)
    truth: dict[str, np.ndarray] = {}
    info: dict = {"effects": fx.named(), "encoding": scene.encoding, "source": source}
    meta: dict = {"source": source, "encoding": scene.encoding}
    if scene.camera is not None:
        meta["focal_length_px"] = scene.camera.focal_length_px
        info["focal_length_px"] = scene.camera.focal_length_px
    written, positions, gains = _light_effects(scene, maps, directions, key, spheres, truth, meta)
    if exposure is None:
        exposure = auto_exposure(radiance_bound(maps, scene, gains, positions), scene)
    exposure *= gain
    optics = _optics(scene, maps.shape, n, key, truth, info)
    produce = partial(_produce, scene, maps, directions, exposure, key, gains, positions, optics, truth)
    images = None
    if not lazy:
        h, w = maps.shape
        images = np.empty((n, h, w, scene.channels), np.uint8 if scene.bit_depth == 8 else np.uint16)
        for i, image in enumerate(produce()):
            images[i] = image
    info["exposure"] = float(exposure)
    info["gain"] = float(gain)
    truth.update(true_maps(maps), lights=np.asarray(directions, np.float64))
    if material_info is not None:
        info["materials"] = material_info
    if spheres:
        info["spheres"] = spheres
        meta["spheres"] = [{"cx": s["cx"], "cy": s["cy"], "r": s["r"]} for s in spheres]
    if white_region is not None:
        info["white_region"] = list(white_region)
        meta["white_region"] = list(white_region)
    if fx.light_error is not None:
        cosang = np.clip(np.sum(written * directions, axis=1), -1, 1)
        info["light_error_deg"] = np.rad2deg(np.arccos(cosang)).round(6).tolist()
    ext = {"tiff": "tif", "png": "png", "jpeg": "jpg"}[scene.format]
    names = [f"image{i + 1:03d}.{ext}" for i in range(n)]
    meta["notes"] = f"simulated by tessera from scene {scene.name!r}; effects: {', '.join(fx.named()) or 'none'}"
    return Simulation(images=images, lights=np.asarray(written, np.float64),
                      true_lights=np.asarray(directions, np.float64), truth=truth, info=info,
                      meta=meta, names=names, producer=None if images is not None else produce)


def _light_effects(scene: Scene, maps: SurfaceMaps, directions, key, spheres, truth: dict, meta: dict):
    """The lights' effects: near positions, the written (perturbed) directions, the gains.

    Returns (written directions, positions or None, gains or None); their truth goes in ``truth``,
    what a capture's ``capture.json`` would hold in ``meta``.
    """
    fx = scene.effects
    seed = scene.seed
    positions = gains = None
    if fx.near_lights is not None:
        positions = near_positions(directions, fx.near_lights, rng_for(seed, "near", *key))
        truth["light_positions"] = positions.astype(np.float64)
        if fx.near_lights.write_positions:
            meta["light_positions"] = positions.round(4).tolist()
        if fx.near_lights.write_distance:
            # the mean distance of the lights from the (first) sphere's centre, else the image centre
            h0, w0 = maps.shape
            origin = np.zeros(3)
            if spheres:
                origin = np.array([spheres[0]["cx"] - (w0 - 1) / 2, (h0 - 1) / 2 - spheres[0]["cy"], 0.0])
            meta["sphere_distance"] = float(np.linalg.norm(positions - origin, axis=1).mean())
    written = directions
    if fx.light_error is not None:
        written = perturb_directions(directions, fx.light_error, rng_for(seed, "light_error", *key))
    if fx.light_spread is not None:
        gains = fxm.light_gains(len(directions), fx.light_spread, rng_for(seed, "spread", *key))
        truth["light_gains"] = gains
        if fx.light_spread.write_gains:  # capture.json holds corrections: multiply the images by them
            meta["light_gains"] = (1.0 / gains).round(6).tolist()
    return written, positions, gains


def _optics(scene: Scene, shape: tuple[int, int], n: int, key, truth: dict, info: dict):
    """The optics' maps (vignetting, per-image shifts, distortion; each None when not simulated)."""
    fx = scene.effects
    h, w = shape
    vig = dmaps = shifts = None
    if fx.vignetting is not None:
        vig = fxm.vignetting_map(shape, fx.vignetting.strength)
        truth["vignetting"] = vig
    if fx.misregistration is not None:
        shifts = rng_for(scene.seed, "misregistration", *key).normal(0.0, fx.misregistration.std, (n, 2))
        truth["shifts"] = shifts
    if fx.distortion is not None:
        dmaps = fxm.distortion_maps(shape, fx.distortion.k1, fx.distortion.k2)
        cx, cy = (w - 1) / 2, (h - 1) / 2
        f = float(np.hypot(cx, cy))
        # the same model in OpenCV's terms (pipeline.lens.CameraModel): fx = fy = the half diagonal
        info["distortion"] = {"k1": fx.distortion.k1, "k2": fx.distortion.k2, "centre": [cx, cy],
                              "norm_radius": f,
                              "camera_matrix": [[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]],
                              "dist_coeffs": [fx.distortion.k1, fx.distortion.k2, 0.0, 0.0, 0.0]}
    return vig, shifts, dmaps


def _produce(scene: Scene, maps: SurfaceMaps, directions, exposure: float, key, gains, positions, optics,
             truth: dict):
    """The images, one light at a time: optics, then the sensor; only the finished image leaves."""
    vig, shifts, dmaps = optics
    n = len(directions)
    saturated = np.zeros(n)
    rng_noise = rng_for(scene.seed, "noise", *key)
    for i, rad in enumerate(iter_shade(maps, directions, scene, gains=gains, positions=positions)):
        if vig is not None:
            rad *= vig[:, :, None]
        if shifts is not None:
            rad = fxm.shift(rad, *shifts[i])
        if dmaps is not None:
            rad = fxm.remap(rad, dmaps)
        image, sat = expose(rad, scene, exposure, rng_noise, index=i)
        if sat is not None:
            saturated[i] = sat
        if i == n - 1 and scene.effects.saturation is not None:
            truth["saturated"] = saturated  # before the last yield: a consumer may stop there
        yield image


def true_maps(maps: SurfaceMaps, win: tuple[slice, slice] = (slice(None), slice(None)), *,
              copy: bool = True) -> dict[str, np.ndarray]:
    """The surface's true maps in the window ``win`` (row, col slices), channel-first where per channel.

    ``copy=False``: views of ``maps`` where the dtype allows (channel-first views are not
    contiguous), for a large scene whose maps are not changed afterwards."""
    def planes(a):
        view = np.moveaxis(a[win], -1, 0)
        return np.ascontiguousarray(view, np.float32) if copy else view.astype(np.float32, copy=False)

    return {
        "normals": planes(maps.normals),
        "albedo": planes(maps.albedo),
        "specular": planes(maps.ks),
        "gloss": maps.ks[win].mean(axis=-1).astype(np.float32),
        "exponent": maps.exponent[win].astype(np.float32, copy=copy),
        "height": maps.height[win].astype(np.float32, copy=copy),
        "materials": maps.material[win].astype(np.uint8, copy=copy),
    }


def _sphere_info(scene: Scene) -> list[dict]:
    return [{"cx": s.cx, "cy": s.cy, "r": s.r, "cz": 0.0} for s in scene.spheres]


def render_scene(scene: Scene, *, lazy: bool = False) -> Simulation:
    """Render the one capture set of a scene without a ``[campaign]`` table
    (:func:`pipeline.simulate.render` renders either kind).

    ``lazy=True`` builds the surface, lights and truth but renders no image yet: ``images`` is
    None and :meth:`Simulation.iter_images` (which :func:`write_simulation` uses) renders them one
    at a time, so a capture set larger than memory can be written.
    """
    maps, mat = build_maps(scene)
    try:
        directions, source = make_lights(scene.lights, rng_for(scene.seed, "lights"))
    except ValueError as exc:
        raise ParameterError(f"scene {scene.name!r}: lights: {exc}") from None
    white = scene.white_patch.region if scene.white_patch is not None else None
    sim = render_capture(scene, maps, directions, source, spheres=_sphere_info(scene),
                         white_region=white, material_info=mat["materials"], lazy=lazy)
    sim.info["scene"] = scene.name
    sim.info["size"] = list(scene.size)
    return sim
