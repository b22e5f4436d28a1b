"""The near-light kernel (pipeline.fastnear) gives fit_block's numpy path's layers and flags.

With per-pixel lights fit_block sends the pixels the kernel takes (every sample valid, both
systems well-conditioned) through it and the rest through the numpy path;
``pipeline.pixelfit.FUSED = False`` forces the numpy path everywhere. Both must agree on every
layer and flag bit.

Tolerances: float64 1e-9 absolute: the kernel solves the same least-squares problems (normal
equations of the centred, unit-column system, Cholesky in float64) as the numpy path (batched QR of
the same system), so the two differ by ~1e-13 for conditioned PTM systems of 16-40 lights, and the
layers are then stored float32 (a step of 1.2e-7 at 1): any real disagreement is far above 1e-9.
float32 (the default working precision): the numpy path's own float32 rounding, 4e-5 absolute as
in test_fastfit.py.
"""

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

import pipeline.pixelfit as F
from pipeline import fastnear, fastproject, rbf
from pipeline.fit import FitOptions, fit_block
from pipeline.lights import near_light_field

from .test_fastfit import check, kernel_and_numpy  # check: every layer within atol, finite, and the flags equal

pytestmark = pytest.mark.skipif(not fastnear.available(), reason="numba is not installed")

FULL = 65535.0


def near_scene(n=16, size=(40, 36), *, seed=0, spread=700.0, height=900.0, offset=(0, 0)):
    """A glossy, noisy Lambertian surface under ``n`` lamps at ~``height`` px over a 1024^2 image,
    seen in a block at ``offset``: (falloff-corrected float32 stack (N, R, C, 3), directions)."""
    rng = np.random.default_rng(seed)
    pos = np.column_stack([rng.uniform(-spread, spread, n), rng.uniform(-spread, spread, n),
                           rng.uniform(0.7, 1.2, n) * height])
    R, C = size
    field = near_light_field(pos, (1024, 1024), slice(offset[0], offset[0] + R), slice(offset[1], offset[1] + C))
    dirs = field.directions.astype(np.float64)
    nrm = np.dstack([rng.normal(0, 0.3, (R, C)), rng.normal(0, 0.3, (R, C)), np.ones((R, C))])
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    albedo = rng.uniform(0.1, 0.9, (R, C, 3))
    shade = np.einsum("nrck,rck->nrc", dirs, nrm)
    spec = np.clip(shade, 0, None) ** 30 * 0.4
    img = (np.clip(shade, 0, None)[..., None] * albedo + spec[..., None]) * 40000 + rng.normal(0, 40, (n, R, C, 3))
    return np.clip(img, 0, FULL).astype(np.float32), dirs


def opts(**changes) -> FitOptions:
    return FitOptions(**{"dtype": "float64", "full_range": FULL, **changes})


def both(stack, lights, options, monkeypatch, *, scale=FULL):
    """(kernel path, numpy path, fraction of the pixels the kernel took)."""
    return kernel_and_numpy(stack, lights, options, monkeypatch, kernel=fastnear, name="fit_near_pixels", scale=scale)


@pytest.mark.parametrize("solver", ["qr", "necf", "svd"])
def test_kernel_equals_numpy(solver, monkeypatch):
    stack, lights = near_scene()
    got, ref, taken = both(stack, lights, opts(solver=solver), monkeypatch)
    assert taken > 0.9, f"the kernel took only {taken:.0%} of the pixels"
    check(got, ref, 1e-9, solver)


def test_float32_is_within_float32_rounding(monkeypatch):
    stack, lights = near_scene(seed=4)
    got, ref, taken = both(stack, lights, opts(dtype="float32"), monkeypatch)
    assert taken > 0.9
    check(got, ref, 4e-5, "float32")


@pytest.mark.parametrize(
    "changes",
    [
        {"thresholds": (0.2, 0.4), "gloss_classes": (2,)},  # colour rule by class
        {"gloss_classes": (1,)},  # no thresholds: class 0, not glossy
        {"gamma": 0.5, "gloss_detect": 0.0},  # the gamma rule everywhere
        {"encoding": "linear"},
        {"normals": "ptm"},
        {"shadow_floor": 0.05, "saturation_ceiling": 0.6},  # shadowed and saturated samples: numpy
    ],
    ids=lambda c: ",".join(c),
)
def test_kernel_equals_numpy_for_options(changes, monkeypatch):
    stack, lights = near_scene(seed=1)
    got, ref, taken = both(stack, lights, opts(**changes), monkeypatch)
    assert taken > 0.2
    check(got, ref, 1e-9, str(changes))


def test_the_gamma_rule_and_the_refit_run_in_the_kernel(monkeypatch):
    """Guard of the tests above: pixels taken by the kernel with the gamma-rule colour, and with a
    normal refitted without the lights its first fit put in attached shadow."""
    stack, lights = near_scene(seed=2)
    o = opts()
    out = fastnear.fit_near_pixels(stack.reshape(16, -1, 3), lights.reshape(16, -1, 3), scale=FULL, opts=o, full=FULL)
    taken = ~out["todo"]
    brightest = fastnear.fit_near_pixels(stack.reshape(16, -1, 3), lights.reshape(16, -1, 3), scale=FULL,
                                         opts=opts(gloss_detect=1e9), full=FULL)
    assert (taken & (np.abs(out["rgb"] - brightest["rgb"]).max(axis=0) > 1e-3)).mean() > 0.1
    # steep normals: attached shadow under the low lamps (ambient light keeps every sample > 0)
    steep, lts = near_scene(seed=3, spread=1500.0, height=500.0)
    lit = steep + 3000.0
    got, ref, frac = both(lit, lts, opts(), monkeypatch)
    b_all = np.stack([fastnear.fit_near_pixels(lit.reshape(16, -1, 3), lts.reshape(16, -1, 3), scale=FULL, opts=o,
                                               full=FULL)["normals"]])
    nrm = b_all[0].reshape(3, *lit.shape[1:3])
    shaded = (np.einsum("nrck,krc->nrc", lts, nrm) <= 0).any(axis=0)
    assert frac > 0.9 and shaded.mean() > 0.05, (frac, shaded.mean())
    check(got, ref, 1e-9, "attached shadow")


def test_invalid_samples_and_ill_conditioned_pixels_go_to_numpy(monkeypatch):
    """Saturated, black and NaN samples, and pixels whose lights lie on one cone to 1e-7 (a PTM
    system the numpy path's QR finds rank-deficient), are left to the numpy path: same layers and
    flags."""
    stack, lights = near_scene(seed=5)
    stack[3, :4] = FULL  # saturated
    stack[:, 4:6, :5] = 0.0  # black
    stack[7, 8, 8, 1] = np.nan
    got, ref, taken = both(stack, lights, opts(), monkeypatch)
    assert 0.8 < taken < 1 - 4 * 36 / stack[0].size + 1e-9
    check(got, ref, 1e-9, "invalid samples")
    az = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    rad = 0.6 * (1 + 1e-7 * np.random.default_rng(0).normal(size=16))  # lu^2 + lv^2 constant to 1e-7
    ring = np.stack([rad * np.cos(az), rad * np.sin(az), np.sqrt(1 - rad**2)], axis=1)
    flat = np.broadcast_to(ring[:, None, None], (16,) + stack.shape[1:3] + (3,))
    got, ref, taken = both(np.abs(np.nan_to_num(stack)) + 100.0, flat, opts(), monkeypatch)
    assert taken == 0.0
    assert np.all(ref["flags"] >> F.FLAG_BITS["rank_deficient"] & 1)
    check(got, ref, 1e-9, "rank deficient")


def test_integer_samples_and_grey(monkeypatch):
    stack, lights = near_scene(seed=6)
    u16 = np.round(stack).astype(np.uint16)
    check(*both(u16, lights, FitOptions(dtype="float64"), monkeypatch)[:2], 1e-9, "uint16")
    check(*both(stack[..., :1], lights, opts(), monkeypatch)[:2], 1e-9, "grey")


def test_options_the_kernel_does_not_take(monkeypatch):
    """A ridge, lts and other bases keep the numpy path (and its results)."""
    stack, lights = near_scene(size=(12, 10))
    for changes in ({"tikhonov": 1e-3}, {"solver": "lts"}, {"basis": "hsh3"}):
        o = opts(**changes)
        assert not fastnear.takes(o, 16)
        got, ref, taken = both(stack, lights, o, monkeypatch)
        assert taken == 0.0
        check(got, ref, 0.0, str(changes))


def test_projection_of_finite_float32_samples_is_fused(monkeypatch):
    """A near-light block after its falloff is float32: projected by the fused kernel when every
    sample is finite, as sample_mask and project would; with a NaN, by them."""
    stack, lights = near_scene(seed=7)
    directions = lights[:, 20, 18]
    model = rbf.learn_rbf(*rbf.sample_mask(np.ascontiguousarray(stack.reshape(16, -1, 3).transpose(1, 0, 2)),
                                           scale=FULL, sat_level=FULL, shadow_floor=0.0)[:2], directions, planes=9)
    kw = dict(scale=FULL, sat_level=0.995 * FULL, shadow_floor=0.02)
    calls = []
    real = fastproject.project_samples
    monkeypatch.setattr(fastproject, "project_samples", lambda *a, **k: calls.append(1) or real(*a, **k))
    fused = rbf.project_stack(stack, model, **kw)
    assert calls == [1]
    ref = rbf.project_stack(stack, model, fused=False, **kw)
    assert_allclose(fused[0], ref[0], atol=2e-5 * max(1.0, np.abs(ref[0]).max()))
    assert_allclose(fused[1], ref[1], rtol=1e-6)
    assert_array_equal(fused[2], ref[2])
    bad = stack.copy()
    bad[0, 0, 0, 0] = np.nan
    got = rbf.project_stack(bad, model, **kw)
    assert calls == [1] and np.all(np.isfinite(got[0]))


@pytest.mark.parametrize("focal", [None, 1500.0])
def test_light_field_is_numpys_bit_for_bit(focal, monkeypatch):
    """near_light_field's one-pass kernel gives the numpy arithmetic's float32 directions and
    falloff exactly (a block away from the origin, vignetting or not)."""
    rng = np.random.default_rng(8)
    pos = np.column_stack([rng.uniform(-2000, 2000, 12), rng.uniform(-2000, 2000, 12), rng.uniform(300, 2000, 12)])
    args = (pos, (1024, 1000), slice(100, 230), slice(7, 190))
    got = near_light_field(*args, vignetting_focal=focal)
    monkeypatch.setattr(fastnear, "available", lambda: False)
    ref = near_light_field(*args, vignetting_focal=focal)
    assert got.directions.dtype == ref.directions.dtype == np.float32
    assert_array_equal(got.directions, ref.directions)
    assert_array_equal(got.falloff, ref.falloff)


def test_unit_lights_are_numpys_bit_for_bit():
    rng = np.random.default_rng(9)
    d = rng.normal(size=(6, 20, 30, 3))
    for src in (d.astype(np.float32), d * 3.7, d.astype(np.float32)[:, ::2, 1::3]):
        x = src.astype(np.float64)
        got, finite, shortest = fastnear.unit_lights(src)
        assert finite and shortest == pytest.approx(np.linalg.norm(x, axis=-1).min(), rel=1e-15)
        assert_array_equal(got, x / np.linalg.norm(x, axis=-1)[..., None])
    bad = d.copy()
    bad[1, 2, 3, 1] = np.inf
    assert not fastnear.unit_lights(bad)[1]
    with pytest.raises(Exception, match="NaN or Inf"):
        fit_block(np.ones((6, 20, 30, 3), np.uint16), bad, scale=1.0)
    zero = d.copy()
    zero[0, 0, 0] = 0.0
    with pytest.raises(Exception, match="zero length"):
        fit_block(np.ones((6, 20, 30, 3), np.uint16), zero, scale=1.0)
