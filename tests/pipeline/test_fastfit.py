"""The fused kernel (pipeline.fastfit) gives fit_block's numpy path's layers and flags.

fit_block sends the pixels it can take (shared lights, every sample valid) through the fused
kernel (which leaves to the numpy path the normals of pixels with a sample the first photometric-
stereo fit puts in attached shadow) and the rest through the numpy path; ``pipeline.pixelfit.FUSED = False``
forces the numpy path everywhere. Both must agree on every layer and flag bit.

Tolerances: float64 1e-9 absolute. The two paths evaluate the same products (the same factorised
pseudo-inverse) in a different summation order; with 48 lights and conditioned design matrices
(condition < 1e3) the differences are ~1e-13, and layers are then stored as float32 (a float32
step at 1 is 1.2e-7), so any real disagreement is far above 1e-9. float32 (the fit's default
working precision; these tests ask for float64 to see the paths' agreement beyond rounding): both
paths sum in float32, in different orders, so they differ by float32 rounding:
4e-5 absolute (float32 eps 1.2e-7 x 48 terms x condition ~10 on values of order 1), ~300 times
below the differences between solvers tested in test_fit.py.
"""

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

import pipeline.pixelfit as F
from pipeline import fastfit
from pipeline.fit import FitOptions, fit_block
from pipeline.luminance import global_scale
from pipeline.simulate import load_scene, render

from .fit_synth import dome_lights, lambertian_stack, random_normals


def f64(**changes) -> FitOptions:
    """Options in float64, where the two paths agree to 1e-9."""
    return FitOptions(**{"dtype": "float64", **changes})

pytestmark = pytest.mark.skipif(not fastfit.available(), reason="numba is not installed")


@pytest.fixture(scope="module")
def mosaic():
    """Gold, glass and stone tesserae with gloss and noise: about 3/4 of the glossy pixels take
    their colour by the gamma rule inside the fused kernel."""
    sim = render(load_scene("mosaic", {"size": [48, 40], "effects": {"noise": {}}}))
    return sim.images, sim.lights


@pytest.fixture(scope="module")
def saturated():
    """The same with clipped highlights: the saturated pixels go to the numpy path."""
    sim = render(load_scene("mosaic", {"size": [48, 40], "effects": {"noise": {}, "saturation": {}}}))
    return sim.images, sim.lights


@pytest.fixture(scope="module")
def lamb():
    lights = dome_lights(40, min_elev=12)
    normals = random_normals((30, 34), tilt=0.5)
    albedo = np.random.default_rng(3).uniform(0.05, 0.9, (30, 34, 3))
    stack = lambertian_stack(normals, albedo, lights)
    return stack, lights


def kernel_and_numpy(stack, lights, options, monkeypatch, *, kernel, name: str, scale):
    """(kernel path, numpy path, fraction of the pixels the kernel took): ``fit_block`` with the
    fused kernels on, spying on ``kernel.name`` for the pixels it leaves (``todo``), then off."""
    left = []
    real = getattr(kernel, name)

    def spy(*a, **k):
        out = real(*a, **k)
        left.append(np.asarray(out["todo"]).copy())
        return out

    monkeypatch.setattr(kernel, name, spy)
    got = fit_block(stack, lights, scale=scale, options=options)
    monkeypatch.setattr(F, "FUSED", False)
    ref = fit_block(stack, lights, scale=scale, options=options)
    monkeypatch.undo()
    return got, ref, (1 - np.concatenate(left).mean() if left else 0.0)


def both(stack, lights, options, monkeypatch, *, scale=None):
    """(fused, numpy, fraction of pixels the fused kernel took)."""
    scale = global_scale(stack) if scale is None else scale
    return kernel_and_numpy(stack, lights, options, monkeypatch, kernel=fastfit, name="fused_fit", scale=scale)


def check(got, ref, atol, label):
    assert set(got) == set(ref)
    for k in ref:
        if k == "flags":
            assert_array_equal(got[k], ref[k], err_msg=f"{label}: flags")
        else:
            assert np.all(np.isfinite(got[k])), f"{label}: {k} not finite"
            assert_allclose(got[k], ref[k], atol=atol, rtol=0, err_msg=f"{label}: {k}")


@pytest.mark.parametrize("solver", ["necf", "qr", "svd"])
@pytest.mark.parametrize("basis", ["ptm", "drew", "hsh2", "hsh3"])
def test_fused_equals_numpy_for_every_basis_and_solver(mosaic, basis, solver, monkeypatch):
    stack, lights = mosaic
    got, ref, taken = both(stack, lights, f64(basis=basis, solver=solver), monkeypatch)
    assert taken > 0.5, f"the fused kernel took only {taken:.0%} of the pixels"
    check(got, ref, 1e-9, f"{basis}/{solver}")


def test_the_gamma_rule_runs_in_the_fused_kernel(mosaic, monkeypatch):
    """Guard of the tests above: glossy pixels fused with the gamma-rule colour exist."""
    stack, lights = mosaic
    seen = []
    real = fastfit.fused_fit
    def spy(*a, **k):
        out = real(*a, **k)
        seen.append(out["todo"].copy())
        return out

    monkeypatch.setattr(fastfit, "fused_fit", spy)
    got = fit_block(stack, lights, scale=global_scale(stack))
    monkeypatch.undo()
    brightest = fit_block(stack, lights, scale=global_scale(stack), options=f64(gloss_detect=1e9))
    fused = ~np.concatenate(seen).reshape(stack.shape[1:3])
    by_gamma = np.abs(got["rgb"] - brightest["rgb"]).max(axis=0) > 1e-3
    assert (by_gamma & fused).mean() > 0.1


def test_saturated_pixels_go_to_the_numpy_path(saturated, monkeypatch):
    stack, lights = saturated
    sat = (stack >= 0.995 * 65535).any(axis=(0, 3))
    assert sat.mean() > 0.1
    got, ref, taken = both(stack, lights, f64(), monkeypatch)
    assert taken <= 1 - sat.mean() + 1e-9
    check(got, ref, 1e-9, "saturated")


@pytest.mark.parametrize(
    "changes",
    [
        {"thresholds": (0.3, 0.5), "gloss_classes": (2,)},  # colour rule by class
        {"thresholds": (0.3, 0.5)},  # classes known, every class glossy
        {"gloss_classes": (1,)},  # no thresholds: pixels are class 0, not glossy
        {"gamma": 0.5, "gloss_detect": 0.0},
        {"encoding": "linear"},
        {"normals": "ptm"},
        {"shadow_floor": 0.02, "saturation_ceiling": 0.9},
        {"tikhonov": 1e-3},  # regularised flag on every pixel
    ],
    ids=lambda c: ",".join(c),
)
def test_fused_equals_numpy_for_options(mosaic, changes, monkeypatch):
    stack, lights = mosaic
    got, ref, taken = both(stack, lights, f64(**changes), monkeypatch)
    assert taken > 0.3
    check(got, ref, 1e-9, str(changes))


def test_fused_float32_is_within_float32_rounding(mosaic, monkeypatch):
    stack, lights = mosaic
    got, ref, taken = both(stack, lights, FitOptions(dtype="float32"), monkeypatch)
    assert taken > 0.5
    for k in ref:
        if k != "flags":
            assert_allclose(got[k], ref[k], atol=4e-5, rtol=0, err_msg=k)


def test_attached_shadows_go_to_the_numpy_path(lamb, monkeypatch):
    """Steep normals put low lights in attached shadow: those pixels must be refitted without the
    shadowed samples (numpy path); the others are fused. Grey and 8-bit input too."""
    stack, lights = lamb
    got, ref, taken = both(stack, lights, f64(), monkeypatch)
    assert 0.05 < taken < 0.95, f"fused fraction {taken:.2f}: the scene should mix both paths"
    check(got, ref, 1e-9, "uint16 rgb")
    grey = stack[..., :1]
    check(*both(grey, lights, f64(), monkeypatch)[:2], 1e-9, "grey")
    u8 = (stack // 257).astype(np.uint8)
    check(*both(u8, lights, f64(), monkeypatch)[:2], 1e-9, "uint8")


@pytest.mark.parametrize("in_kernel", [True, False])
def test_attached_shadow_predictions_get_the_numpy_paths_normals(lamb, monkeypatch, in_kernel):
    """With ambient light no sample is black, but the first photometric-stereo fit over every
    sample still puts low lights in attached shadow on steep pixels: their normals are refitted
    without those samples, by the fused kernel (``refitted``: the normal equations of the lights
    left, well-conditioned here) or, when it may not (``ps_refit=False``), by the numpy path
    (``ps_todo``); either way the layers and flags are the numpy path's."""
    stack, lights = lamb
    lit = (stack.astype(np.int64) + 3000).clip(0, 65535).astype(np.uint16)  # ambient: every L > 0
    seen = []
    real = fastfit.fused_fit

    def spy(*a, **k):
        out = real(*a, **{**k, "ps_refit": in_kernel})
        seen.append((out["todo"].copy(), out["ps_todo"].copy(), out["refitted"].copy()))
        return out

    monkeypatch.setattr(fastfit, "fused_fit", spy)
    got = fit_block(lit, lights, scale=global_scale(lit), options=f64())
    monkeypatch.setattr(F, "FUSED", False)
    ref = fit_block(lit, lights, scale=global_scale(lit), options=f64())
    monkeypatch.undo()
    todo, ps_todo, refitted = (np.concatenate([v[i] for v in seen]) for i in range(3))
    by_kernel, by_numpy = (refitted, ps_todo) if in_kernel else (ps_todo, refitted)
    assert todo.mean() < 0.01 and 0.05 < by_kernel.mean() < 0.95 and not by_numpy.any(), \
        (todo.mean(), ps_todo.mean(), refitted.mean())
    check(got, ref, 1e-9, "refitted in the kernel" if in_kernel else "ps_todo")


def test_the_kernels_refit_is_least_squares_and_leaves_ill_conditioned_systems():
    """``_ps_refit``: the least-squares b over the lights the first b does not shade; the first b
    kept when fewer than 3 are left (as the numpy path); not taken (the numpy path's QR decides)
    when the lights left nearly lie in one plane through the origin."""
    rng = np.random.default_rng(3)
    az, el = rng.uniform(0, 2 * np.pi, 30), rng.uniform(0.1, 1.4, 30)
    lights = np.stack([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)], axis=1)
    values = np.clip(lights @ np.array([0.5, 0.2, 0.8]), 0, None)[:, None] * 0.7  # (light, 1 pixel)
    first = np.array([0.9, 0.0, 0.3])  # puts the lights with l_x < -l_z / 3 in attached shadow
    kept = lights @ first > 0
    assert 3 <= kept.sum() < 30
    taken, *b = fastfit._ps_refit(values, 0, lights, *first)
    assert taken
    np.testing.assert_allclose(b, np.linalg.lstsq(lights[kept], values[kept, 0], rcond=None)[0], atol=1e-12)
    # fewer than 3 lights left: the first fit stays
    few = np.array([-1.0, 0.0, 0.0])  # shades every light with l_x >= 0 ...
    lx = lights.copy()
    lx[:, 0] = np.where(np.arange(30) < 2, -0.5, np.abs(lx[:, 0]) + 0.01)  # ... all but two
    assert (lx @ few > 0).sum() == 2
    assert fastfit._ps_refit(values, 0, lx, *few) == (True, *few)
    # the lights left nearly in the x-z plane (l_y ~ 1e-4): not taken
    flat = lights.copy()
    flat[:, 1] *= 1e-4
    flat /= np.linalg.norm(flat, axis=1, keepdims=True)
    assert not fastfit._ps_refit(values, 0, flat, *first)[0]
    assert np.linalg.cond(flat[flat @ first > 0].T @ flat[flat @ first > 0]) > fastfit.REFIT_MAX_CONDITION


def test_inputs_the_fused_kernel_does_not_take(lamb, monkeypatch):
    """Float input, lts and per-pixel lights never reach the kernel (and still fit)."""
    stack, lights = lamb
    calls = []
    monkeypatch.setattr(fastfit, "fused_fit", lambda *a, **k: calls.append(1))
    fit_block(stack.astype(np.float32) / 65535, lights, scale=1.0)
    fit_block(stack, lights, scale=60000.0, options=f64(solver="lts", lts_starts=4))
    per_pixel = np.broadcast_to(lights[:, None, None, :], stack.shape[:3] + (3,))
    fit_block(stack, per_pixel, scale=60000.0)
    assert calls == []


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, ">u2"])
@pytest.mark.parametrize("channels", [1, 3])
def test_max_channel_sum_is_exact(dtype, channels):
    """The scale pass's maximum: the exact integer sum (the 16-bit maximum 3 x 65535 overflows
    neither it nor the float64 mean it becomes)."""
    rng = np.random.default_rng(channels)
    a = rng.integers(0, 255 if dtype == np.uint8 else 65535, (3, 9, 11, channels)).astype(dtype)
    a[1, 4, 5] = np.iinfo(np.dtype(dtype)).max  # the largest possible sample, in one pixel
    assert fastfit.max_channel_sum(a) == int(a.astype(np.int64).sum(axis=-1).max())
    assert fastfit.max_channel_sum(a[:, 2:7, 3:9]) == int(a[:, 2:7, 3:9].astype(np.int64).sum(axis=-1).max())
    assert fastfit.max_channel_sum(a[:0]) == 0


def test_the_worker_preload_loads_every_kernel_version_a_fit_calls(tmp_path):
    """numba compiles a version per argument type (dtype, layout, read-only or not). Whatever a
    fit passes (16- and 8-bit samples, a small contiguous block or the strided bands of a large
    one, the cached read-only tables, the read-only memory maps of the scale pass) must be one of
    the versions ``workers.runtime.preload`` loads: else every worker loads or compiles another one in its
    first task (the read-only sRGB table once did exactly that, unnoticed)."""
    import tifffile

    import workers.runtime.preload  # noqa: F401  (loads the versions)
    from pipeline.io.tiff import tiff_strip, with_rows

    before = (len(fastfit._kernel.signatures), len(fastfit._max_channel_sum.signatures))
    lights = dome_lights(40, min_elev=12)
    rng = np.random.default_rng(0)
    big = rng.integers(1000, 60000, size=(40, 130, 130, 3), dtype=np.uint16)  # > one band: strided bands
    for stack in (big, big[:, :9, :9], (big // 257).astype(np.uint8), big[:, :9, :9, :1]):
        fit_block(stack, lights, scale=60000.0)
    path = str(tmp_path / "a.tif")
    tifffile.imwrite(path, big[0])
    with_rows(path, tiff_strip(path), range(0, 20), lambda v: fastfit.max_channel_sum(v))  # read-only map
    assert (len(fastfit._kernel.signatures), len(fastfit._max_channel_sum.signatures)) == before, \
        [str(s[0]) for s in fastfit._kernel.signatures]


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("shape", [(3, 48, 256), (9, 144, 256), (6, 7, 5)])
def test_matmul_into_is_the_matrix_product(dtype, shape):
    # the kernels' small products: every entry of out is written (out starts as garbage), for
    # strided and read-only operands as the kernels pass them
    k, m, t = shape
    rng = np.random.default_rng(1)
    a = fastfit.readonly(rng.normal(size=(k, m)).astype(dtype))
    b = rng.normal(size=(m, 2 * t)).astype(dtype)[:, ::2]
    out = np.full((k, t), np.nan, dtype)
    fastfit.matmul_into(a, b, out)
    tol = 1e-5 if dtype == np.float32 else 1e-12
    assert_allclose(out, a.astype(np.float64) @ b.astype(np.float64), rtol=tol, atol=tol * np.sqrt(m))
