"""The numerically hard cases of a per-pixel fit, as small synthetic stacks (issue 6).

Each case is a :class:`HardCase`: a ``(light, row, col, channel)`` uint16 stack, its lights, and
what the fit is expected to do with it. The pixels are Lambertian (random albedo and a normal
tilted by up to 25 degrees) plus, on a third of them, a Blinn-Phong gloss lobe, so both matte and
glossy residuals occur. The hard-case tests (``tests/pipeline/test_hard_cases.py``) and
``tessera bench accuracy`` (the conditioning table) use the same cases.

The float64 reference of a case (:func:`reference_fit`) is computed with numpy's own ``lstsq`` on
each pixel's valid samples, independently of :mod:`pipeline.solvers`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from pipeline.bases import design_matrix

FULL = 65535.0


@dataclass
class HardCase:
    name: str
    stack: np.ndarray  # (light, row, col, 3) uint16
    lights: np.ndarray  # (light, 3)
    description: str
    options: dict = field(default_factory=dict)  # FitOptions overrides the case needs
    expect_flag: str | None = None  # a reason every pixel (or the marked pixels) must carry
    marked: np.ndarray | None = None  # (row, col) bool: the pixels the case is about


def _dirs(az_deg, el_deg) -> np.ndarray:
    az, el = np.radians(np.asarray(az_deg, float)), np.radians(np.asarray(el_deg, float))
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)


def spread_lights(n: int, rng, el=(20, 75)) -> np.ndarray:
    """Lights spread over the hemisphere (golden-angle azimuths, elevations in ``el``)."""
    i = np.arange(n)
    return _dirs(np.degrees(i * 2.399963) % 360, el[0] + (el[1] - el[0]) * (i + 0.5) / n)


def render_pixels(lights: np.ndarray, rows: int = 10, cols: int = 10, *, seed: int = 0, exposure: float = 0.9,
                  gloss: bool = True) -> np.ndarray:
    """Lambertian + (a third of the pixels) Blinn-Phong pixels under ``lights``, as uint16."""
    rng = np.random.default_rng(seed)
    P = rows * cols
    tilt = np.radians(rng.uniform(0, 25, P))
    az = rng.uniform(0, 2 * np.pi, P)
    n = np.stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)], axis=1)
    albedo = rng.uniform(0.3, 0.8, (P, 3))
    ks = np.where(rng.uniform(size=P) < 1 / 3, 0.6, 0.0) if gloss else np.zeros(P)
    ndl = np.clip(n @ lights.T, 0, None)  # (P, N)
    h = lights + np.array([0, 0, 1.0])
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    spec = ks[:, None] * np.clip(n @ h.T, 0, None) ** 60
    radiance = albedo[:, None, :] * ndl[..., None] + spec[..., None]  # (P, N, 3)
    img = np.clip(radiance * exposure * FULL / max(radiance.max(), 1e-9), 0, FULL)
    return np.round(img).astype(np.uint16).transpose(1, 0, 2).reshape(len(lights), rows, cols, 3)


def _zenith_lights(n, rng):
    return _dirs(rng.uniform(0, 360, n), rng.uniform(80, 89.5, n))


def build_cases(seed: int = 0) -> dict[str, HardCase]:
    """Every hard case of issue 6, small enough for a unit test (10 x 10 pixels)."""
    rng = np.random.default_rng(seed)
    cases: dict[str, HardCase] = {}

    def add(case: HardCase):
        cases[case.name] = case

    one_side = _dirs(rng.uniform(-30, 30, 40), rng.uniform(15, 60, 40))
    add(HardCase("one-sided", render_pixels(one_side, seed=1), one_side,
                 "40 free-hand lights clustered within 30 degrees of one azimuth"))
    zen = _zenith_lights(30, rng)
    add(HardCase("near-zenith", render_pixels(zen, seed=2), zen,
                 "30 lights all within 10 degrees of the zenith: the quadratic terms nearly vanish"))
    seven = spread_lights(7, rng, el=(25, 70))
    add(HardCase("minimum-plus-one", render_pixels(seven, seed=3), seven,
                 "7 lights for the 6-term PTM: the minimum plus one"))
    base = spread_lights(20, rng)
    dup = np.concatenate([base, base])
    add(HardCase("duplicated", render_pixels(dup, seed=4), dup, "20 lights, each twice"))
    cone = _dirs(np.linspace(0, 360, 30, endpoint=False), 45 + rng.uniform(-1e-6, 1e-6, 30))
    add(HardCase("coplanar", render_pixels(cone, seed=5), cone,
                 "30 lights on one 45-degree cone (their tips coplanar): lu^2 + lv^2 is constant, "
                 "PTM rank 5", expect_flag="rank_deficient"))
    dome = spread_lights(40, rng)
    masked = render_pixels(dome, seed=6, exposure=2.2)  # about half the samples clip
    add(HardCase("half-masked", masked, dome,
                 "40 lights, over-exposed so that about half the samples are saturated and masked"))
    black = render_pixels(dome, seed=7)
    mark = np.zeros(black.shape[1:3], bool)
    mark[2:5, 2:5] = True
    black[:, mark] = 0
    add(HardCase("black", black, dome, "a 3x3 patch black in every image",
                 expect_flag="black", marked=mark))
    sat = render_pixels(dome, seed=8)
    sat[:, mark] = 65535
    add(HardCase("saturated", sat, dome, "a 3x3 patch saturated in every image",
                 expect_flag="saturated", marked=mark))
    flat = render_pixels(dome, seed=9)
    flat[:, mark] = 30000  # the same value under every light: p0 = p1 = p2 = 0
    add(HardCase("flat", flat, dome, "a 3x3 patch equal under every light (PTM-normal denominator 0)",
                 options={"normals": "ptm"}, expect_flag="normal_fallback", marked=mark))
    ext = render_pixels(dome, seed=10, exposure=1.0)
    ext[:, 0, :] = 0
    ext[:, 1, :] = 65535
    ext[::2, 2, :] = 65534
    add(HardCase("16-bit-extremes", ext, dome, "rows of 0, 65535 and alternating 65534 / rendered values"))
    # float32 cancellation: a bright surface with a tiny gloss residual, L ~ 0.9 +- 1e-4
    L = 0.9 + 1e-4 * np.sin(np.arange(40))[:, None, None] * np.ones((40, 10, 10))
    canc = np.round(np.repeat(L[..., None], 3, axis=-1) * FULL).astype(np.uint16)
    add(HardCase("g2-cancellation", canc, dome, "L ~ 0.9 with residuals of 1e-4: G2 ~ 1e-8"))
    return cases


def valid_mask(stack: np.ndarray, saturation_ceiling: float = 0.995, shadow_floor: float = 0.0,
               scale: float | None = None) -> np.ndarray:
    """(pixel, light) samples a fit may use: finite, not saturated, not shadowed."""
    N, R, C, _ = stack.shape
    raw = stack.reshape(N, R * C, -1).astype(np.float64)
    m = raw.mean(axis=-1)
    scale = scale or m.max()
    sat = raw.max(axis=-1) >= saturation_ceiling * FULL
    return (~sat & (m / scale >= shadow_floor)).T


def reference_fit(stack: np.ndarray, lights: np.ndarray, basis: str = "ptm") -> dict[str, np.ndarray]:
    """The float64 reference: ``numpy.linalg.lstsq`` per pixel on its valid samples.

    Returns ``coef`` (P, K), ``fitted`` (P, N) = A coef, ``g2`` (P,), ``valid`` (P, N), ``scale``.
    Pixels with fewer valid samples than terms use all samples (as the fit's documented fallback).
    """
    N, R, C, _ = stack.shape
    A = design_matrix(lights, basis, dtype=np.float64)
    K = A.shape[1]
    m = stack.reshape(N, R * C, -1).astype(np.float64).mean(axis=-1)
    scale = m.max()
    L = (m / scale).T
    valid = valid_mask(stack, scale=scale)
    coef = np.zeros((R * C, K))
    g2 = np.zeros(R * C)
    for p in range(R * C):
        v = valid[p] if valid[p].sum() >= K else np.ones(N, bool)
        coef[p] = np.linalg.lstsq(A[v], L[p, v], rcond=None)[0]
        r = A @ coef[p] - L[p]
        g2[p] = np.mean(r * r)  # over every sample (as the fit: saturated highlights are the gloss)
    return {"coef": coef, "fitted": coef @ A.T, "g2": g2, "valid": valid, "scale": scale, "L": L}


def naive_g2_running_sums(L: np.ndarray, fitted: np.ndarray, dtype=np.float32) -> np.ndarray:
    """G2 the way a streaming implementation might: ``(sum L^2 - 2 sum L f + sum f^2) / N``."""
    L = L.astype(dtype)
    f = fitted.astype(dtype)
    n = dtype(L.shape[1])
    return ((L * L).sum(axis=1) - dtype(2) * (L * f).sum(axis=1) + (f * f).sum(axis=1)) / n


CaseBuilder = Callable[[int], dict[str, HardCase]]
