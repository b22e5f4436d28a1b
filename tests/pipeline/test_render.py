"""Rendering kernels (eq. 4.8 with Phong eq. 2.31 / Blinn eq. 2.32; plain PTM eq. 2.33)."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from pipeline.errors import ParameterError
from pipeline.render import RenderParams, relight, shading_terms

H, W = 20, 27


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _layers(rng, h=H, w=W):
    coef = np.empty((6, h, w))
    coef[:3] = rng.normal(0.0, 0.1, size=(3, h, w))
    coef[3:5] = rng.normal(0.0, 0.3, size=(2, h, w))
    coef[5] = rng.uniform(0.3, 0.7, size=(h, w))
    rgb = rng.uniform(0.5, 1.5, size=(3, h, w))
    rgb /= rgb.mean(axis=0, keepdims=True)
    tilt = rng.normal(0.0, 0.3, size=(2, h, w))
    normals = np.concatenate([tilt, np.ones((1, h, w))])
    normals /= np.linalg.norm(normals, axis=0, keepdims=True)
    g2 = rng.uniform(0.0, 0.02, size=(h, w))
    g3 = rng.uniform(0.0, 0.003, size=(h, w))
    classes = rng.integers(0, 3, size=(h, w)).astype(np.uint8)
    return {k: v.astype(np.float32) if v.dtype.kind == "f" else v for k, v in
            dict(coefficients=coef, rgb=rgb, normals=normals, g2=g2, g3=g3, classes=classes).items()}


def _ptm_by_hand(coef, s):
    lu, lv = s[0], s[1]
    p = coef.astype(np.float64)
    return p[0] * lu * lu + p[1] * lv * lv + p[2] * lu * lv + p[3] * lu + p[4] * lv + p[5]


def test_ptm_mode_is_polynomial_times_colour():
    rng = np.random.default_rng(0)
    layers = _layers(rng)
    s = _unit([0.3, -0.2, 0.8])
    out = relight(layers, s, RenderParams(mode="ptm"))
    assert out.shape == (3, H, W) and out.dtype == np.float32
    expected = np.maximum(_ptm_by_hand(layers["coefficients"], s), 0) * layers["rgb"]
    # float32 output of float64 arithmetic: relative 1e-6 plus a small absolute floor
    assert_allclose(out, expected, rtol=1e-6, atol=1e-7)


def test_erti_diffuse_term_is_matte_times_kd_cosine():
    rng = np.random.default_rng(1)
    layers = _layers(rng)
    s = _unit([-0.4, 0.1, 0.7])
    out = relight(layers, s, RenderParams(kd=1.3, ks=0.0, ka=0.1, ambient=0.5))
    n = layers["normals"].astype(np.float64)
    cos = np.maximum(np.einsum("krc,k->rc", n, s), 0)
    f = np.maximum(_ptm_by_hand(layers["coefficients"], s), 0)
    expected = (0.1 * 0.5 + f * 1.3 * cos) * layers["rgb"]
    assert_allclose(out, expected, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("specular", ["phong", "blinn"])
def test_specular_peaks_at_the_mirror_direction(specular):
    # one pixel with a tilted normal: over a fine grid of lights, Fs is largest where the light is
    # the mirror of the viewer about N (Phong) / where the half vector is N (Blinn: the same light)
    normal = _unit([0.25, -0.15, 1.0])
    mirror = 2 * normal[2] * normal - np.array([0, 0, 1.0])
    uu, vv = np.meshgrid(np.linspace(-0.7, 0.7, 141), np.linspace(-0.7, 0.7, 141))
    grid = np.stack([uu, vv, np.sqrt(1 - uu * uu - vv * vv)], axis=-1)  # one light per "pixel"
    layers = {"coefficients": np.zeros((6, *uu.shape)), "normals": np.broadcast_to(normal[:, None, None], (3, *uu.shape))}
    layers["coefficients"][5] = 1.0
    fs = shading_terms(layers, grid, alpha=50.0, specular=specular).specular
    r, c = np.unravel_index(np.argmax(fs), fs.shape)
    best, best_fs = grid[r, c], fs[r, c]
    one = {k: v[:, :1, :1] for k, v in layers.items()}
    # the grid step is 0.01 in (lu, lv), so the argmax is within one step of the mirror
    assert np.all(np.abs(best[:2] - mirror[:2]) <= 0.01 + 1e-9)
    assert best_fs > 0.99
    exact = shading_terms(one, mirror, alpha=50.0, specular=specular).specular[0, 0]
    assert exact == pytest.approx(1.0, abs=1e-12)


def test_phong_on_flat_normal_is_lw_to_alpha():
    # N = V = (0, 0, 1): the reflected light is (-lu, -lv, lw), so Fs = lw^alpha (eq. 2.31)
    layers = {"coefficients": np.zeros((6, 2, 2), np.float32), "rgb": np.ones((3, 2, 2), np.float32),
              "normals": np.stack([np.zeros((2, 2)), np.zeros((2, 2)), np.ones((2, 2))]),
              "g2": np.full((2, 2), 0.5)}
    layers["coefficients"][5] = 0.8
    s = _unit([0.2, 0.1, 0.9])
    out = relight(layers, s, RenderParams(kd=0.0, ks=1.0, alpha=20.0, gloss_scale=0.5))
    assert_allclose(out, 0.8 * s[2] ** 20.0, rtol=1e-6)


def test_gloss_scale_and_classes():
    rng = np.random.default_rng(2)
    layers = _layers(rng)
    s = _unit([0.1, 0.2, 0.9])
    base = relight(layers, s, RenderParams(ks=0.0))
    full = relight(layers, s, RenderParams(ks=0.8, gloss_scale=0.02))
    half = relight(layers, s, RenderParams(ks=0.8, gloss_scale=0.04))
    # the specular part is linear in G / gloss_scale: doubling the scale halves it
    assert_allclose(half - base, 0.5 * (full - base), rtol=1e-4, atol=1e-7)
    masked = relight(layers, s, RenderParams(ks=0.8, gloss_scale=0.02, gloss_classes=(2,)))
    out_class = np.broadcast_to(layers["classes"] != 2, masked.shape)
    assert_allclose(masked[out_class], base[out_class], rtol=1e-6, atol=1e-7)
    assert_allclose(masked[~out_class], full[~out_class], rtol=1e-6, atol=1e-7)
    g3 = relight(layers, s, RenderParams(ks=0.8, gloss="g3", gloss_scale=0.003))
    assert not np.allclose(g3, full)
    none = relight(layers, s, RenderParams(ks=0.8, gloss="none"))
    assert_allclose(none, base)


def test_blocks_and_per_pixel_lights_agree_with_whole():
    rng = np.random.default_rng(3)
    layers = _layers(rng)
    s = _unit([0.35, 0.3, 0.8])
    params = RenderParams(kd=1.2, ks=0.7, gloss_scale=0.02, specular="blinn")
    whole = relight(layers, s, params)
    # uneven blocks: any block gives the same pixels
    for r0, r1, c0, c1 in [(0, 7, 0, 11), (7, 20, 11, 27), (3, 4, 0, 27)]:
        block = {k: v[..., r0:r1, c0:c1] for k, v in layers.items()}
        assert_allclose(relight(block, s, params), whole[:, r0:r1, c0:c1], rtol=1e-6)
    per_pixel = np.broadcast_to(s, (H, W, 3))
    assert_allclose(relight(layers, per_pixel, params), whole, rtol=1e-6)
    # a per-pixel light field: each pixel as if lit by its own distant light
    field = _unit(np.stack(np.broadcast_arrays(np.linspace(-0.3, 0.3, W)[None, :], np.full((H, 1), 0.2),
                                               np.full((H, W), 0.9)), axis=-1))
    out = relight(layers, field, params)
    for r, c in [(0, 0), (5, 26), (19, 13)]:
        one = {k: v[..., r:r + 1, c:c + 1] for k, v in layers.items()}
        assert_allclose(out[:, r, c], relight(one, field[r, c], params)[:, 0, 0], rtol=1e-6)


def test_output_is_finite_and_non_negative_for_extreme_input():
    rng = np.random.default_rng(4)
    layers = _layers(rng)
    layers["coefficients"][5, :5] = -2.0  # PTM below zero
    layers["normals"][:, 3] = 0.0        # zero normal (unfitted pixel)
    for s in ([0.99, 0.0, 0.01], [0.0, 0.0, 1.0], [-0.7, -0.7, 0.1]):
        for spec in ("phong", "blinn"):
            out = relight(layers, s, RenderParams(ks=0.9, alpha=100, specular=spec, gloss_scale=1e-6))
            assert np.all(np.isfinite(out)) and out.min() >= 0.0
    assert_allclose(relight(layers, [0.2, 0.1, 0.9], RenderParams(mode="ptm"))[:, :5], 0.0)


def test_bad_parameters_are_named():
    rng = np.random.default_rng(5)
    layers = _layers(rng)
    with pytest.raises(ParameterError, match="mode='pbr' is not valid; use one of ptm, erti"):
        RenderParams(mode="pbr")
    with pytest.raises(ParameterError, match="kd=-1.0 must be a finite number >= 0"):
        RenderParams(kd=-1.0)
    with pytest.raises(ParameterError, match="alpha=0 must be a finite number > 0"):
        RenderParams(alpha=0)
    with pytest.raises(ParameterError, match="specular='cook' is not valid; use one of phong, blinn"):
        RenderParams(specular="cook")
    with pytest.raises(ParameterError, match="zero length"):
        relight(layers, [0, 0, 0])
    with pytest.raises(ParameterError, match="6 planes but basis 'hsh3' has 9 terms"):
        relight(layers, [0, 0, 1], RenderParams(basis="hsh3"))
    no_normals = {k: v for k, v in layers.items() if k != "normals"}
    with pytest.raises(ParameterError, match="needs the 'normals' layer"):
        relight(no_normals, [0, 0, 1])
    assert relight(no_normals, [0, 0, 1], RenderParams(mode="ptm")).shape == (3, H, W)
    with pytest.raises(ParameterError, match="does not match the block"):
        relight(layers, np.zeros((4, 4, 3)) + [0, 0, 1])


@pytest.mark.parametrize("basis, k", [("hsh3", 9), ("drew", 6), ("hsh2", 4)])
def test_other_bases_render_their_own_terms(basis, k):
    # the matte term is the basis evaluated at the light, dotted with the coefficients, term by
    # term in the basis' order (pipeline.bases); a per-pixel light field gives the same per pixel
    from pipeline.bases import design_matrix

    rng = np.random.default_rng(6)
    coef = rng.normal(0.2, 0.1, size=(k, 5, 7))
    layers = {"coefficients": coef, "rgb": np.ones((3, 5, 7))}
    s = _unit([0.2, -0.3, 0.9])
    row = design_matrix(s[None], basis)[0]
    expected = np.maximum(np.tensordot(row, coef, axes=(0, 0)), 0)
    out = relight(layers, s, RenderParams(mode="ptm", basis=basis))
    assert_allclose(out[1], expected, rtol=1e-6, atol=1e-7)
    field = np.broadcast_to(s, (5, 7, 3))
    assert_allclose(relight(layers, field, RenderParams(mode="ptm", basis=basis)), out, rtol=1e-6)
