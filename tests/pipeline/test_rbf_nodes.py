"""The campaign's learnt basis on nodes: one capture reduces to its own basis, tiles with different
lights share one basis and relight a light none of them saw, near lights are projected cell by cell."""

import numpy as np
from numpy.testing import assert_allclose

from pipeline import rbf, rbf_nodes
from pipeline.fit import FitOptions, fit_block, fit_stack, learn_model, node_sample
from pipeline.luminance import global_scale
from pipeline.render import RenderParams, relight

try:
    from tests.pipeline.test_rbf import glossy_stack, split_lights
except ImportError:
    from test_rbf import glossy_stack, split_lights

OPTS = FitOptions(basis="rbf", gamma=1.0)


def _sample(stack, lights):
    return node_sample(stack, lights, scale=global_scale(stack), options=OPTS)


def test_one_capture_on_its_own_lights_is_the_capture_basis():
    lights, _ = split_lights(40)
    stack, _ = glossy_stack(lights, size=18)
    single = learn_model(stack, lights, scale=global_scale(stack), options=OPTS)
    nodes = rbf_nodes.learn_nodes([_sample(stack, lights)], planes=9, nodes=lights)
    assert nodes.info["observed"] == 1.0
    # the same subspace and mean on the same nodes (components up to sign)
    assert_allclose(nodes.mean, single.mean, atol=1e-9)
    cos = np.abs(np.einsum("kic,kic->k", nodes.components, single.components))
    assert np.all(cos[:6] > 1 - 1e-6), cos
    a = fit_block(stack, lights, scale=global_scale(stack), options=OPTS, model=single)
    b = fit_block(stack, lights, scale=global_scale(stack), options=OPTS, model=nodes)
    ra = relight(a, lights[5], RenderParams(mode="ptm", basis="rbf"), model=single)
    rb = relight(b, lights[5], RenderParams(mode="ptm", basis="rbf"), model=nodes)
    assert_allclose(rb, ra, atol=1e-4 * ra.max())


def test_tiles_with_different_lights_share_one_basis_that_relights_a_light_none_saw():
    lights, held = split_lights(64)
    stack, glossy = glossy_stack(lights, size=24)
    fit = np.flatnonzero(~held)
    rng = np.random.default_rng(0)
    tiles = [np.sort(rng.choice(fit, int(0.85 * fit.size), replace=False)) for _ in range(2)]
    assert not np.array_equal(tiles[0], tiles[1])
    halves = [np.s_[:, :, :14], np.s_[:, :, 10:]]  # overlapping column ranges
    samples = [_sample(stack[t][h], lights[t]) for t, h in zip(tiles, halves)]
    model = rbf_nodes.learn_nodes(samples, planes=9)
    assert model.info["campaign"] and model.info["observed"] < 1.0
    # nodes: the union of the tiles' lights (the held-out ones are not among them)
    assert model.info["nodes"] == len(np.union1d(*tiles))
    for t, h in zip(tiles, halves):
        sub = stack[t][h]
        layers = fit_block(sub, lights[t], scale=global_scale(sub), options=OPTS, model=model)
        assert all(np.all(np.isfinite(v)) for v in layers.values())
        ptm, pinfo = fit_stack(sub, lights[t], options=OPTS.replace(basis="ptm"), return_info=True)
        err = {}
        for name, lay, mdl, scale in (("rbf", layers, model, global_scale(sub)), ("ptm", ptm, None, pinfo["scale"])):
            se = [((relight(lay, lights[i], RenderParams(mode="ptm", basis=name), model=mdl) * scale)
                   - np.moveaxis(stack[i][h[1:]], -1, 0).astype(np.float64)) ** 2 for i in np.flatnonzero(held)]
            err[name] = np.sqrt(np.mean(se, axis=(0, 1))[glossy[h[1:]]].mean())
        assert err["rbf"] < 0.7 * err["ptm"], err


def test_near_lights_are_projected_cell_by_cell_with_their_own_directions():
    lights, _ = split_lights(36)
    stack, _ = glossy_stack(lights, size=40)
    scale = global_scale(stack)
    model = rbf_nodes.learn_nodes([_sample(stack, lights)], planes=9)
    # the same directions given per pixel: the cells' projections are the shared one
    per_pixel = np.broadcast_to(lights[:, None, None, :], (36, 40, 40, 3))
    a = fit_block(stack, lights, scale=scale, options=OPTS, model=model)
    b = fit_block(stack, per_pixel, scale=scale, options=OPTS, model=model)
    assert_allclose(b["coefficients"], a["coefficients"], atol=1e-5)
    # a basis learnt from per-pixel directions is one on nodes, and finite
    learnt = learn_model(stack, per_pixel, scale=scale, options=OPTS)
    assert learnt.info["campaign"] and np.all(np.isfinite(learnt.components))



def test_hard_tiles_on_a_campaign_basis_stay_finite_and_are_flagged_where_they_fall_back():
    from pipeline.fit import FLAG_BITS

    lights, _ = split_lights(40)
    stack, _ = glossy_stack(lights, size=12)
    model = rbf_nodes.learn_nodes([_sample(stack, lights)], planes=9)
    bit = 1 << FLAG_BITS["basis_fallback"]
    # a one-sided free-hand cluster of 7 lights, two near the zenith, far from most nodes
    cluster = np.array([[0.6, 0.1, 0.79], [0.55, 0.2, 0.81], [0.62, -0.05, 0.78], [0.5, 0.05, 0.86],
                        [0.45, 0.15, 0.88], [0.02, 0.01, 0.9997], [0.04, -0.02, 0.999]])
    cluster /= np.linalg.norm(cluster, axis=1, keepdims=True)
    sub, _ = glossy_stack(cluster, size=12)
    sub[:, :3] = 65535  # saturated in every image
    sub[:2, 6:] = 0  # black in most images: too few valid samples there
    sub[2:, 6:, :6] = 0
    opts = OPTS.replace(shadow_floor=0.01)  # black samples are shadowed, not fitted
    layers = fit_block(sub, cluster, scale=global_scale(sub), options=opts, model=model)
    assert all(np.all(np.isfinite(v)) for v in layers.values())
    flagged = (layers["flags"] & bit) > 0
    assert flagged[6:, :6].all() and not flagged[3:6].any()
    out = relight(layers, lights[0], RenderParams(mode="ptm", basis="rbf"), model=model)
    assert np.all(np.isfinite(out))
