"""Light sets: dome presets, free-hand clusters, near-light positions and written-light errors.

Directions are unit vectors ``(lu, lv, lw)`` from the surface towards the light (x right, y up, z
towards the camera). Near-light positions use the project convention: pixel units, origin at the
image centre, ``Z`` the height above the surface plane.
"""

from __future__ import annotations

import numpy as np

from pipeline.simulate.effect_specs import LightErrorFx, NearLightsFx
from pipeline.simulate.scene import LightsSpec

# rings of each dome: (number of lights, elevation in degrees)
DOME_RINGS: dict[str, list[tuple[int, float]]] = {
    "broncolor-48": [(16, 15.0), (16, 40.0), (12, 62.0), (4, 82.0)],
    "poly-58": [(22, 12.0), (18, 32.0), (12, 52.0), (6, 72.0)],
    "flash-18": [(9, 25.0), (6, 50.0), (3, 75.0)],
}


def _from_angles(azimuth: np.ndarray, elevation: np.ndarray) -> np.ndarray:
    ce = np.cos(elevation)
    return np.stack([ce * np.cos(azimuth), ce * np.sin(azimuth), np.sin(elevation)], axis=-1)


def dome_lights(name: str) -> np.ndarray:
    """Directions ``(N, 3)`` of a dome preset: rings of equally spaced lights, rings staggered."""
    if name not in DOME_RINGS:
        raise ValueError(f"unknown dome {name!r}; known: {', '.join(DOME_RINGS)}")
    az, el = [], []
    for k, (n, elev) in enumerate(DOME_RINGS[name]):
        az.append(2 * np.pi * (np.arange(n) + 0.5 * (k % 2)) / n)
        el.append(np.full(n, np.deg2rad(elev)))
    return _from_angles(np.concatenate(az), np.concatenate(el))


def free_hand_lights(spec: LightsSpec, rng: np.random.Generator) -> np.ndarray:
    """An irregular one-sided cluster ``(count, 3)``, as a person holding the light on a rod makes.

    Azimuths fill a sector of half-width ``spread_deg`` around ``azimuth_deg`` (random if unset) in
    a few sweeps with jitter; elevations are drawn in ``elevation_deg``.
    """
    centre = np.deg2rad(spec.azimuth_deg if spec.azimuth_deg is not None else rng.uniform(0, 360))
    half = np.deg2rad(spec.spread_deg)
    n = spec.count
    sweep = np.linspace(-half, half, n) * rng.permutation(np.r_[np.ones(n - n // 2), -np.ones(n // 2)])
    az = centre + np.clip(sweep + rng.normal(0, 0.15 * half, n), -half, half)
    lo, hi = np.deg2rad(spec.elevation_deg)
    el = rng.uniform(lo, hi, n)
    return _from_angles(az, el)


def make_lights(spec: LightsSpec, rng: np.random.Generator) -> tuple[np.ndarray, str]:
    """The true directions ``(N, 3)`` float64 and the ``source`` string for ``capture.json``."""
    if spec.kind == "dome":
        return dome_lights(spec.dome), f"dome:{spec.dome}"
    if spec.kind == "free-hand":
        return free_hand_lights(spec, rng), "free-hand"
    d = np.asarray(spec.directions, float)
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    if np.any(norm < 1e-9) or np.any(d[:, 2] <= 0):
        raise ValueError("lights.directions must be non-zero vectors with lw > 0")
    return d / norm, "list"


def near_positions(directions: np.ndarray, fx: NearLightsFx, rng: np.random.Generator) -> np.ndarray:
    """Positions ``(N, 3)`` (pixels, origin at the image centre) at ``distance`` along each direction."""
    dist = fx.distance * (1.0 + fx.jitter * rng.uniform(-1, 1, len(directions)))
    return directions * dist[:, None]


def perturb_directions(directions: np.ndarray, fx: LightErrorFx, rng: np.random.Generator) -> np.ndarray:
    """Directions with a random angular error: a Gaussian tangent offset, ``std_deg`` per axis.

    The angle between a true and a written direction then follows a Rayleigh law with scale
    ``std_deg`` (mean ``std_deg * sqrt(pi / 2)``). Written lights stay above the horizon.
    """
    noise = rng.normal(0, np.deg2rad(fx.std_deg), directions.shape)
    noise -= np.sum(noise * directions, axis=1, keepdims=True) * directions
    d = directions + noise
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[:, 2] = np.maximum(d[:, 2], 0.02)
    return d / np.linalg.norm(d, axis=1, keepdims=True)
