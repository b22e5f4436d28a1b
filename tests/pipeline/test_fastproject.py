"""The fused projection on the learnt basis (pipeline.fastproject) gives rbf.project's coefficients,
colours and fallbacks, on every kind of pixel: all samples valid (one matrix product), some
shadowed (a weighted solve, from the full Gram matrix less the invalid lights, or from the valid
ones when they are fewer), too few valid (every sample, flagged).

Tolerance: both paths hold the samples in float32 and sum in different orders; coefficients of
order 1-10 then differ by float32 rounding (~1e-6), far below what a wrong mask, colour or solve
gives (order 0.1-1).
"""

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

import pipeline.pixelfit as F
from pipeline import fastproject, rbf
from pipeline.fit import FitOptions, fit_block, learn_model
from pipeline.luminance import global_scale

from .fit_synth import dome_lights, random_normals

pytestmark = pytest.mark.skipif(not fastproject.available(), reason="numba is not installed")


def shadowed_stack(n=40, size=30, *, channels=3, dtype=np.uint16, seed=0):
    """Lambertian facets with a coloured highlight and cast-shadow-like dark bands: pixels with
    no, a few, most and nearly all samples below a shadow floor of 0.05."""
    rng = np.random.default_rng(seed)
    lights = dome_lights(n, min_elev=30, max_elev=80, seed=seed)
    normals = random_normals((size, size), tilt=0.2, seed=seed + 1)
    albedo = rng.uniform(0.2, 0.9, (size, size, channels))
    nl = np.einsum("nk,rck->nrc", lights, normals)
    spec = np.clip(2 * nl * normals[None, ..., 2] - lights[:, None, None, 2], 0, None) ** 20
    img = (0.1 + np.clip(nl, 0, None)[..., None]) * albedo + 0.3 * spec[..., None]
    dark = rng.uniform(0, 1, (n, size, size)) < np.linspace(-0.5, 1, size)[None, :, None]  # more further down
    img[dark] *= 0.02
    img[:, :2] = 0.001  # two rows black under almost every light: fewer than 3 valid samples
    top = np.iinfo(dtype).max
    return np.round(np.clip(img, 0, 1) * 0.9 * top).astype(dtype), lights


@pytest.mark.parametrize("dtype,channels", [(np.uint16, 3), (np.uint8, 3), (np.uint16, 1)])
@pytest.mark.parametrize("shadow_floor", [0.0, 0.05])
def test_fused_projection_equals_numpy(dtype, channels, shadow_floor):
    stack, lights = shadowed_stack(channels=channels, dtype=dtype)
    scale = global_scale(stack)
    opts = FitOptions(basis="rbf", shadow_floor=shadow_floor)
    model = learn_model(stack, lights, scale=scale, options=opts)
    kw = dict(scale=scale, sat_level=0.995 * np.iinfo(dtype).max, shadow_floor=shadow_floor)
    fused = rbf.project_stack(stack, model, **kw)
    ref = rbf.project_stack(stack, model, fused=False, **kw)
    assert_allclose(fused[0], ref[0], atol=2e-5 * max(1.0, np.abs(ref[0]).max()))
    assert_allclose(fused[1], ref[1], rtol=1e-6)
    assert_array_equal(fused[2], ref[2])
    if shadow_floor > 0:  # every kind of pixel was there
        nvalid = (stack.astype(np.float32).mean(axis=-1) / scale >= shadow_floor).sum(axis=0).ravel()
        n = len(lights)
        assert ref[2].any() and not ref[2].all()
        assert np.any((nvalid > n // 2) & (nvalid < n)) and np.any((nvalid >= 3) & (nvalid <= n // 2))
        assert np.any(nvalid == n)


def test_strided_view_and_every_pixel_count():
    # a block's samples as a view of a larger stack, and pixel counts that are not whole tiles
    stack, lights = shadowed_stack(size=30)
    scale = global_scale(stack)
    model = learn_model(stack, lights, scale=scale, options=FitOptions(basis="rbf"))
    kw = dict(scale=scale, sat_level=65000.0, shadow_floor=0.05)
    ref = rbf.project_stack(np.ascontiguousarray(stack[:, 3:20]), model, fused=False, **kw)
    got = rbf.project_stack(stack[:, 3:20], model, **kw)  # 17 x 30 = 510 pixels: two tiles less two
    assert_allclose(got[0], ref[0], atol=1e-4)
    one = rbf.project_stack(stack[:, 5:6, 7:8], model, **kw)
    assert_allclose(one[0][:, 0], ref[0].reshape(-1, 17, 30)[:, 2, 7], atol=1e-4)


def test_fit_block_takes_the_fused_projection(monkeypatch):
    stack, lights = shadowed_stack()
    scale = global_scale(stack)
    opts = FitOptions(basis="rbf", shadow_floor=0.05)
    model = learn_model(stack, lights, scale=scale, options=opts)
    fast = fit_block(stack, lights, scale=scale, options=opts, model=model)
    monkeypatch.setattr(F, "FUSED", False)
    slow = fit_block(stack, lights, scale=scale, options=opts, model=model)
    assert_allclose(fast["coefficients"], slow["coefficients"], atol=1e-4)
    assert_allclose(fast["rgb"], slow["rgb"], rtol=1e-5)
    assert_array_equal(fast["flags"], slow["flags"])
    assert (fast["flags"] >> F.FLAG_BITS["basis_fallback"] & 1).any()


def _near_field(lights, size, distance=4.0):
    """Per-pixel directions (N, size, size, 3) of lamps ``distance`` block widths away along
    ``lights``: they turn by several degrees across the block."""
    lamp = lights * distance * size
    yy, xx = np.mgrid[:size, :size].astype(np.float64)
    pix = np.stack([xx - size / 2, yy - size / 2, np.zeros_like(xx)], axis=-1)
    d = lamp[:, None, None, :] - pix[None]
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


@pytest.mark.parametrize("near", [False, True])
def test_campaign_basis_at_a_tiles_own_lights_takes_the_fused_projection(near, monkeypatch):
    # a basis learnt on nodes (another tile's lights), projected at this tile's lights, shared or
    # per pixel: the fused kernel gives the numpy path's coefficients, colours and fallbacks
    from pipeline import rbf_nodes
    from pipeline.fit import node_sample

    stack, lights = shadowed_stack(n=40, size=40)
    scale = global_scale(stack)
    opts = FitOptions(basis="rbf", shadow_floor=0.05)
    model = rbf_nodes.learn_nodes([node_sample(stack[:32], lights[:32], scale=scale, options=opts)], planes=9)
    tile, at = stack[6:], (_near_field(lights[6:], 40) if near else lights[6:])
    assert not rbf_nodes.same_lights(model, lights[6:])
    kw = dict(scale=scale, sat_level=0.995 * 65535, shadow_floor=0.05)
    calls = []
    real = fastproject.project_samples
    monkeypatch.setattr(fastproject, "project_samples", lambda *a, **k: calls.append(1) or real(*a, **k))
    fused = rbf_nodes.project_stack_at(tile, model, at, **kw)
    assert calls
    n = len(calls)
    ref = rbf_nodes.project_stack_at(tile, model, at, fused=False, **kw)
    assert len(calls) == n
    assert_allclose(fused[0], ref[0], atol=2e-5 * max(1.0, np.abs(ref[0]).max()))
    assert_allclose(fused[1], ref[1], rtol=1e-6)
    assert_array_equal(fused[2], ref[2])
    assert ref[2].any() and not ref[2].all()
    layers = fit_block(tile, at, scale=scale, options=opts, model=model)
    assert_allclose(layers["coefficients"], fused[0].reshape(-1, 40, 40), atol=1e-5 * max(1.0, np.abs(ref[0]).max()))


@pytest.mark.parametrize("channels", [3, 1])
def test_black_and_one_channel_pixels_get_the_numpy_paths_colour(channels):
    # the colour from the pixel's integer channel sums: a pixel black in every image keeps (1, ...),
    # one lit in a single channel has the others at the floor 0.02, as the numpy path gives them
    stack, lights = shadowed_stack(channels=channels, dtype=np.uint8)
    stack[:, 5, 5] = 0
    stack[:, 6, 6] = 0
    stack[:, 6, 6, 0] = 200
    scale = global_scale(stack)
    model = learn_model(stack, lights, scale=scale, options=FitOptions(basis="rbf"))
    kw = dict(scale=scale, sat_level=255.0, shadow_floor=0.0)
    fused = rbf.project_stack(stack, model, **kw)
    ref = rbf.project_stack(stack, model, fused=False, **kw)
    assert_allclose(fused[1], ref[1], rtol=1e-6)
    assert_allclose(fused[0], ref[0], atol=2e-5 * max(1.0, np.abs(ref[0]).max()))
    colour = fused[1].reshape(channels, 30, 30)
    assert_array_equal(colour[:, 5, 5], 1.0)
    if channels == 3:
        assert_allclose(colour[:, 6, 6], [3.0, 0.02, 0.02], rtol=1e-12)
