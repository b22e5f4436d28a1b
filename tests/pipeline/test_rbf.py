"""The learnt ``rbf`` basis: known answers, held-out gloss, blocks, model round trip, hard cases."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from pipeline import rbf
from pipeline.errors import FitError, ParameterError
from pipeline.fit import FLAG_BITS, FitOptions, fit_block, fit_stack, learn_model
from pipeline.luminance import global_scale
from pipeline.render import RenderParams, relight

try:
    from tests.pipeline.fit_synth import dome_lights, random_normals
except ImportError:
    from fit_synth import dome_lights, random_normals


def glossy_stack(lights, *, size=24, exponent=30.0, peak=50000.0, seed=0, gloss=True):
    """(light, row, col, 3) uint16 images of tesserae (flat facets of 6 x 6 pixels, each tilted its
    own way): Lambertian everywhere, a coloured Phong lobe on the left half.

    Returns the stack and the glossy mask (row, col)."""
    rng = np.random.default_rng(seed)
    tiles = -(-size // 6)
    facets = random_normals((tiles, tiles), tilt=0.25, seed=seed + 1)
    n = np.repeat(np.repeat(facets, 6, axis=0), 6, axis=1)[:size, :size]
    albedo = rng.uniform(0.3, 0.9, (size, size, 3))
    glossy = np.zeros((size, size), bool)
    glossy[:, : size // 2] = gloss
    nl = np.einsum("nk,rck->nrc", lights, n)
    r = 2 * nl[..., None] * n[None] - lights[:, None, None, :]
    spec = np.clip(r[..., 2], 0, None) ** exponent * (nl > 0)
    img = np.clip(nl, 0, None)[..., None] * albedo[None] * 0.6
    img = img + glossy[None, ..., None] * spec[..., None] * np.array([1.0, 0.8, 0.35]) * 0.6
    return np.round(np.clip(img, 0, 1) * peak).astype(np.uint16), glossy


def split_lights(n=64, every=8):
    lights = dome_lights(n, min_elev=20, max_elev=80)
    held = np.arange(n) % every == 3
    return lights, held


def test_linear_function_is_reproduced_anywhere():
    # a function linear in (lu, lv) lies in the tail: the interpolation is exact off the samples
    lights = dome_lights(30)
    f = 0.2 + 0.5 * lights[:, 0] - 0.3 * lights[:, 1]
    model = rbf.RBFModel(lights, 0.3, 1e-2, f[:, None], np.zeros((2, 30, 1)))
    q = np.array([[0.1, 0.2, np.sqrt(0.95)], [-0.5, 0.4, np.sqrt(0.59)]])
    assert_allclose(model.basis_at(q)[:, 0, 0], 0.2 + 0.5 * q[:, 0] - 0.3 * q[:, 1], atol=1e-9)


def test_pca_of_a_rank_two_capture_is_exact():
    lights = dome_lights(40)
    rng = np.random.default_rng(3)
    funcs = rng.uniform(0.1, 1.0, (2, 40, 1))  # grey: the colour normaliser is 1
    w = rng.uniform(0, 1, (500, 2))
    y = np.einsum("pk,kic->pic", w, funcs)
    model = rbf.learn_rbf(y, np.ones((500, 40), bool), lights, planes=4)
    coef, colour, fb = rbf.project(y, np.ones((500, 40), bool), np.ones((500, 40), bool), model)
    assert_allclose(colour, 1.0)
    back = model.mean + np.einsum("kp,kic->pic", coef, model.components)
    assert_allclose(back, y, atol=1e-9)
    assert not fb.any()
    assert model.info["explained"] > 1 - 1e-9


def held_out_errors(stack, lights, held, glossy):
    """RMS held-out error (fraction of full range) of ptm and rbf on glossy and matte pixels."""
    fit = ~held
    errs = {}
    for basis in ("ptm", "rbf"):
        layers, info = fit_stack(stack[fit], lights[fit], options=FitOptions(basis=basis, gamma=1.0), return_info=True)
        model = rbf.RBFModel.from_dict(info["basis_model"]) if info["basis_model"] else None
        se = []
        for i in np.flatnonzero(held):
            out = relight(layers, lights[i], RenderParams(mode="ptm", basis=basis), model=model) * info["scale"]
            se.append((np.moveaxis(out, 0, -1) - stack[i]) ** 2)
        se = np.mean(se, axis=(0, 3)) / 50000.0**2
        errs[basis] = (np.sqrt(se[glossy].mean()) if glossy.any() else 0.0, np.sqrt(se[~glossy].mean()))
    return errs


def test_rbf_follows_gloss_better_than_ptm_at_held_out_lights():
    lights, held = split_lights()
    stack, glossy = glossy_stack(lights)
    errs = held_out_errors(stack, lights, held, glossy)
    assert errs["rbf"][0] < 0.5 * errs["ptm"][0], errs  # the lobe is followed
    assert errs["rbf"][1] < 0.02, errs  # matte pixels stay accurate (the components go to the lobes)


def test_rbf_loses_nothing_on_a_matte_surface():
    lights, held = split_lights()
    stack, glossy = glossy_stack(lights, gloss=False)
    errs = held_out_errors(stack, lights, held, glossy)
    assert errs["rbf"][1] <= errs["ptm"][1] * 10 ** (0.3 / 20), errs  # at most 0.3 dB worse


def test_blocks_equal_the_whole_image():
    lights, _ = split_lights(40)
    stack, _ = glossy_stack(lights, size=20)
    scale = global_scale(stack)
    opts = FitOptions(basis="rbf")
    model = learn_model(stack, lights, scale=scale, options=opts)
    whole = fit_block(stack, lights, scale=scale, options=opts, model=model)
    parts = [fit_block(stack[:, r0:r1, c0:c1], lights, scale=scale, options=opts, model=model)
             for r0, r1 in ((0, 7), (7, 20)) for c0, c1 in ((0, 13), (13, 20))]
    top = np.concatenate([parts[0]["coefficients"], parts[1]["coefficients"]], axis=2)
    bottom = np.concatenate([parts[2]["coefficients"], parts[3]["coefficients"]], axis=2)
    assert_allclose(np.concatenate([top, bottom], axis=1), whole["coefficients"], atol=1e-5)
    assert whole["coefficients"].shape == (9, 20, 20)


def test_colour_is_the_mean_colour_and_the_rest_the_ptm_fit():
    lights, _ = split_lights(40)
    stack, _ = glossy_stack(lights, size=12)
    a = fit_stack(stack, lights, options=FitOptions(basis="rbf"))
    b = fit_stack(stack, lights, options=FitOptions(basis="ptm"))
    for name in ("g2", "g3", "mean", "normals", "classes", "flags"):
        assert_allclose(a[name], b[name], atol=1e-6, err_msg=name)
    sums = stack.astype(np.float64).sum(axis=0)  # (row, col, 3)
    assert_allclose(a["rgb"], np.moveaxis(sums / sums.mean(axis=-1, keepdims=True), -1, 0), rtol=1e-5)


def test_model_round_trip_and_refusals():
    lights, _ = split_lights(30)
    stack, _ = glossy_stack(lights, size=10)
    model = learn_model(stack, lights, scale=global_scale(stack), options=FitOptions(basis="rbf"))
    back = rbf.RBFModel.from_dict(model.to_dict())
    assert_allclose(back.table, model.table)
    bad = model.to_dict() | {"kind": "ptm"}
    with pytest.raises(ParameterError, match="basis_model: not an rbf model"):
        rbf.RBFModel.from_dict(bad)
    bad = model.to_dict() | {"sigma": 0.0}
    with pytest.raises(ParameterError, match="sigma <= 0"):
        rbf.RBFModel.from_dict(bad)
    with pytest.raises(FitError, match="learnt from the whole capture: give fit_block its model"):
        fit_block(stack, lights, scale=1000.0, options=FitOptions(basis="rbf"))
    with pytest.raises(ParameterError, match="relighting needs the result's basis_model"):
        relight({"coefficients": np.zeros((9, 2, 2)), "rgb": np.ones((3, 2, 2))}, (0, 0, 1),
                RenderParams(mode="ptm", basis="rbf"))


def _hard(kind):
    rng = np.random.default_rng(7)
    if kind == "near-zenith cluster":
        az = rng.uniform(0, 2 * np.pi, 20)
        el = np.radians(rng.uniform(82, 89.5, 20))
        lights = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
    elif kind == "free-hand cluster":
        az = np.radians(rng.uniform(20, 50, 30))
        el = np.radians(rng.uniform(30, 45, 30))
        lights = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
    elif kind == "too few lights":
        lights = dome_lights(7)
    else:
        lights = dome_lights(36)
    stack, _ = glossy_stack(lights, size=12, peak=65535.0 * (3.0 if kind == "saturation" else 1.0) / 3.0)
    if kind == "saturation":
        stack = np.clip(stack.astype(np.int64) * 3, 0, 65535).astype(np.uint16)
    return stack, lights


@pytest.mark.parametrize("kind", ["near-zenith cluster", "free-hand cluster", "too few lights", "saturation"])
def test_hard_cases_stay_finite_and_fit_their_photos(kind):
    stack, lights = _hard(kind)
    layers, info = fit_stack(stack, lights, options=FitOptions(basis="rbf"), return_info=True)
    model = rbf.RBFModel.from_dict(info["basis_model"])
    for name, v in layers.items():
        assert np.all(np.isfinite(v)), name
    # finite is not enough (zeros are finite): relit under its own lights the fit gives back the
    # photos' luminance (luminance ~0.3 .. 0.7; saturated samples are clipped), on every pixel,
    # none flagged
    assert not layers["flags"].any()
    observed = stack.astype(np.float64).mean(axis=-1) / info["scale"]
    relit = np.stack([relight(layers, light, RenderParams(mode="ptm", basis="rbf"), model=model).mean(axis=0)
                      for light in lights])
    assert np.median(np.abs(relit - observed)) < 0.03
    for light in ((0.0, 0.0, 1.0), (0.7, -0.2, 0.3), (-0.95, 0.0, 0.05)):  # in and far outside the cluster
        out = relight(layers, light, RenderParams(mode="erti", basis="rbf"), model=model)
        assert np.all(np.isfinite(out)) and out.min() >= 0


def test_missing_samples_fall_back_and_are_flagged():
    lights, _ = split_lights(30)
    stack, _ = glossy_stack(lights, size=8)
    f = stack.astype(np.float32) / 65535
    f[2:, 0, 0] = np.nan  # pixel (0, 0): only 2 finite samples
    f[::2, 1, 1] = np.nan  # pixel (1, 1): half its samples
    opts = FitOptions(basis="rbf")
    clean = stack.astype(np.float32) / 65535
    scale = global_scale(clean)
    model = learn_model(clean, lights, scale=scale, options=opts)
    layers = fit_block(f, lights, scale=scale, options=opts, model=model)
    ref = fit_block(clean, lights, scale=scale, options=opts, model=model)
    bit = 1 << FLAG_BITS["basis_fallback"]
    assert layers["flags"][0, 0] & bit
    assert not layers["flags"][1, 1] & bit and not layers["flags"][3, 3] & bit
    assert np.all(np.isfinite(layers["coefficients"]))
    out = relight(layers, lights[1], RenderParams(mode="ptm", basis="rbf"), model=model)
    assert np.all(np.isfinite(out))
    # the half-masked pixel is still fitted from its own samples; the others are untouched
    c, r = layers["coefficients"], ref["coefficients"]
    assert np.abs(c[:, 1, 1] - r[:, 1, 1]).max() < 0.05 * np.abs(r[:, 1, 1]).max() + 1e-3
    assert_allclose(c[:, 3, 3], r[:, 3, 3], atol=1e-6)
    layers_all, info = fit_stack(f, lights, options=opts, return_info=True)
    assert all(np.all(np.isfinite(v)) for v in layers_all.values())


