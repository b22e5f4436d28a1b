"""fit_block / fit_stack: layers, blocks = whole image, masks and fallbacks with reasons, options."""

import json

import numpy as np
import pytest
from pydantic import ValidationError
from numpy.testing import assert_allclose, assert_array_equal

from pipeline.bases import design_matrix
from pipeline.errors import FitError, ParameterError
from pipeline.fit import FLAG_BITS, FitOptions, condition_info, fit_block, fit_stack, flag_names, mean_value
from pipeline.luminance import global_scale

from .fit_synth import dome_lights, lambertian_stack, random_normals

SHAPE = (40, 36)


@pytest.fixture(scope="module")
def lamb():
    lights = dome_lights(48, min_elev=12)
    normals = random_normals(SHAPE, tilt=0.4)
    rng = np.random.default_rng(2)
    albedo = rng.uniform(0.1, 0.9, SHAPE + (3,))
    return lambertian_stack(normals, albedo, lights), lights, normals


def _ptm_stack(coef, lights, rgb=(1.2, 1.0, 0.8), peak=50000.0):
    """(N, P, 1, 3) float stack whose luminance is exactly the PTM with ``coef`` (P, 6)."""
    L = coef @ design_matrix(lights, "ptm").T  # (P, N)
    rgb = np.asarray(rgb) / np.mean(rgb)
    return (L.T[:, :, None, None] * rgb * peak), L


def test_layers_shapes_dtypes_and_finite(lamb):
    stack, lights, _ = lamb
    out = fit_block(stack, lights, scale=global_scale(stack), options=FitOptions(encoding="linear"))
    assert set(out) == {"coefficients", "rgb", "g2", "g3", "mean", "variance", "normals", "flags"}
    assert out["coefficients"].shape == (6,) + SHAPE and out["coefficients"].dtype == np.float32
    assert out["rgb"].shape == (3,) + SHAPE and out["normals"].shape == (3,) + SHAPE
    for k in ("g2", "g3", "mean", "variance"):
        assert out[k].shape == SHAPE and out[k].dtype == np.float32
    assert out["flags"].dtype == np.uint16
    for k, v in out.items():
        assert np.isfinite(v).all(), k
    assert_allclose(np.linalg.norm(out["normals"], axis=0), 1.0, atol=1e-6)
    assert_allclose(out["rgb"].mean(axis=0), 1.0, atol=1e-5)  # mean_c rgb = 1 (eq. 2.33)
    assert out["mean"].max() <= 1.0 and out["g2"].min() >= 0


@pytest.mark.parametrize("solver", ["qr", "necf", "svd", "lts"])
def test_blocks_reproduce_the_whole_image(lamb, solver):
    stack, lights, _ = lamb
    opts = FitOptions(solver=solver, encoding="linear", shadow_floor=0.02, lts_starts=10, dtype="float64")
    whole, info = fit_stack(stack, lights, options=opts, return_info=True)
    resolved = info["options"]
    assert resolved.thresholds == info["thresholds"] and len(info["thresholds"]) == 2
    # uneven blocks; every layer within 1e-6 of the whole-image fit in float64 (the contract for
    # CHUNK; float32 rounds shared factorisations apart by its own rounding)
    for rs in (slice(0, 13), slice(13, 40)):
        for cs in (slice(0, 7), slice(7, 29), slice(29, 36)):
            blk = fit_block(stack[:, rs, cs], lights, scale=info["scale"], options=resolved)
            for k, v in blk.items():
                assert_allclose(v, whole[k][..., rs, cs], atol=1e-6, rtol=0, err_msg=k)
    assert_array_equal(mean_value(stack, scale=info["scale"], options=resolved), whole["mean"])


def test_float32_close_to_float64(lamb):
    stack, lights, _ = lamb
    s = global_scale(stack)
    a = fit_block(stack, lights, scale=s, options=FitOptions(encoding="linear", dtype="float64"))
    b = fit_block(stack, lights, scale=s, options=FitOptions(encoding="linear", dtype="float32"))
    # coefficients of order 1, cond ~ 2 after conditioning: float32 rounding ~1e-6; 1e-4 as the issue
    assert_allclose(b["coefficients"], a["coefficients"], atol=1e-4)
    assert_allclose(b["normals"], a["normals"], atol=1e-4)


def test_shadowed_and_saturated_samples_are_masked():
    lights = dome_lights(48)
    rng = np.random.default_rng(0)
    coef = np.array([[-0.3, -0.25, 0.05, 0.1, -0.05, 0.8]]) + 0.02 * rng.normal(size=(6, 6))
    stack, L = _ptm_stack(coef, lights)
    stack = stack.copy()
    stack[[0, 5, 9], 0] = 0.0  # three shadowed samples of pixel 0
    stack[[1, 2], 1] = 1e9  # two saturated samples of pixel 1 (float input: full range given)
    opts = FitOptions(shadow_floor=0.01, full_range=60000.0, saturation_ceiling=0.99)
    out = fit_block(stack, lights, scale=50000.0, options=opts)
    # exact data elsewhere: the masked fit recovers the PTM to rounding (1e-6 in float32 output)
    assert_allclose(out["coefficients"][:, :, 0].T, coef, atol=1e-6)
    assert not out["flags"].any()
    plain = fit_block(stack, lights, scale=50000.0, options=opts.replace(shadow_floor=0.0, saturation_ceiling=1.0,
                                                                         full_range=1e12))
    assert np.abs(plain["coefficients"][:, :2, 0].T - coef[:2]).max() > 1e-2  # unmasked: pulled off


def test_fallbacks_are_flagged_with_reasons():
    lights = dome_lights(20)
    N = 20
    stack = np.full((N, 1, 5, 3), 20000, np.uint16)
    stack[:, 0, 0] = 0  # black everywhere
    stack[:, 0, 1] = 65535  # saturated everywhere
    stack[3:, 0, 2] = 0  # only 3 lit samples: fewer than K = 6 valid
    out = fit_block(stack, lights, scale=20000.0, options=FitOptions(shadow_floor=0.01))
    f = out["flags"][0]
    assert {"black", "few_valid", "normal_fallback"} <= set(flag_names(f[0]))
    assert {"saturated", "few_valid"} <= set(flag_names(f[1]))
    assert "few_valid" in flag_names(f[2])
    assert f[3] == 0 and f[4] == 0
    assert_allclose(out["coefficients"][:, 0, 0], 0.0)
    assert_allclose(out["rgb"][:, 0, 0], 1.0)
    for k, v in out.items():
        assert np.isfinite(v).all(), k
    assert_allclose(out["normals"][:, 0, 0], [0, 0, 1])


def test_nan_samples_ignored_and_flagged():
    lights = dome_lights(30)
    coef = np.array([[-0.3, -0.25, 0.05, 0.1, -0.05, 0.8]] * 2)
    stack, _ = _ptm_stack(coef, lights)
    stack = stack.copy()
    stack[4, 0, 0, 1] = np.nan
    stack[7, 0, 0, 0] = np.inf
    out = fit_block(stack, lights, scale=50000.0, options=FitOptions(full_range=1e9))
    assert out["flags"][0, 0] & (1 << FLAG_BITS["missing_samples"])
    assert out["flags"][1, 0] == 0
    assert_allclose(out["coefficients"][:, :, 0].T, coef, atol=1e-6)  # the other samples suffice


def test_near_lights_per_pixel(lamb):
    _, _, normals = lamb
    H, W = SHAPE
    pos = np.concatenate([dome_lights(40)[:, :2] * 400, np.full((40, 1), 300.0)], 1)
    X = np.arange(W) - (W - 1) / 2
    Y = (H - 1) / 2 - np.arange(H)
    P = np.stack(np.broadcast_arrays(X[None, :], Y[:, None], np.zeros((H, W))), -1)
    d = pos[:, None, None, :] - P[None]
    l = d / np.linalg.norm(d, axis=-1, keepdims=True)  # (N, H, W, 3)
    shade = np.einsum("nrck,rck->nrc", l, normals).clip(0)
    stack = (shade[..., None] * np.full(3, 0.5) * 60000).astype(np.float64)
    out = fit_block(stack, l, scale=stack.mean(-1).max(), options=FitOptions(encoding="linear", full_range=1e9))
    ang = np.degrees(np.arccos(np.clip(np.einsum("krc,rck->rc", out["normals"], normals), -1, 1)))
    # exact data: rounding only; with float32 layers arccos resolves ~sqrt(2 eps32) = 3.5e-4 rad
    # = 0.02 deg, so 0.05 deg
    assert ang.max() < 0.05


def test_ptm_normals_option_and_method_name(lamb):
    stack, lights, _ = lamb
    o = FitOptions(normals="ptm", encoding="linear")
    out = fit_block(stack, lights, scale=global_scale(stack), options=o)
    assert o.normals_method == "ptm-maximum" and FitOptions().normals_method == "photometric-stereo"
    assert np.isfinite(out["normals"]).all()
    with pytest.raises(ValidationError, match=r"'ptm' \(the PTM maximum\) needs basis ptm, not 'hsh3'"):
        FitOptions(normals="ptm", basis="hsh3")


@pytest.mark.parametrize("basis", ["drew", "hsh2", "hsh3"])
def test_other_bases_fit(lamb, basis):
    stack, lights, _ = lamb
    out = fit_block(stack[:, :8, :8], lights, scale=global_scale(stack), options=FitOptions(basis=basis))
    assert out["coefficients"].shape[0] == {"drew": 6, "hsh2": 4, "hsh3": 9}[basis]
    assert all(np.isfinite(v).all() for v in out.values())


def test_too_few_lights_and_bad_shapes_refused():
    lights = dome_lights(5)
    with pytest.raises(FitError, match=r"5 lights but basis 'ptm' has 6 terms: at least 6 lights are needed"):
        fit_block(np.ones((5, 2, 2, 3)), lights, scale=1.0)
    with pytest.raises(FitError, match=r"lights of shape \(5, 3\) do not match the stack \(6, 2, 2, 3\)"):
        fit_block(np.ones((6, 2, 2, 3)), lights, scale=1.0)
    with pytest.raises(FitError, match=r"stack must have shape \(light, row, col, channel\)"):
        fit_block(np.ones((6, 2, 2)), dome_lights(6), scale=1.0)
    with pytest.raises(ParameterError, match=r"scale=nan must be a finite number > 0"):
        fit_block(np.ones((6, 2, 2, 3)), dome_lights(6), scale=float("nan"))


def test_options_round_trip_and_errors():
    o = FitOptions(solver="lts", dtype="float32", thresholds=(0.15, 0.44), gloss_classes=[0, 2], tikhonov="auto")
    d = json.loads(json.dumps(o.to_dict()))
    assert FitOptions.from_dict(d) == o

    def refused(match, **values):  # the message names the field (the CLI and the API name it their way)
        with pytest.raises(ValidationError, match=match) as info:
            FitOptions.from_dict(values)
        return [e["loc"] for e in info.value.errors()]

    assert refused(r"Extra inputs are not permitted", colour=1) == [("colour",)]
    assert refused(r"not a known solver; use one of necf, qr, svd, lts", solver="ls") == [("solver",)]
    assert refused(r"greater than 0", gamma=0) == [("gamma",)]
    assert refused(r"'float32' or 'float64'", dtype="float16") == [("dtype",)]
    assert refused(r"not a known basis; use one of drew, hsh2", basis="foo") == [("basis",)]
    assert refused(r"greater than or equal to 1", n_classes=0) == [("n_classes",)]
    # thresholds are MV cuts inside (0, 1), increasing, one fewer than the classes
    assert refused(r"2 is outside \(0, 1\)", n_classes=3, thresholds=(0.3, 2)) == [("thresholds",)]
    assert refused(r"0 is outside \(0, 1\)", thresholds=(0, 0.5)) == [("thresholds",)]
    assert refused(r"must be strictly increasing", thresholds=(0.44, 0.15)) == [("thresholds",)]
    assert refused(r"disagree with n_classes 3: 1 threshold\(s\) make 2 classes; give n_classes 2 or 2 thresholds",
                   n_classes=3, thresholds=(0.3,)) == [("thresholds",)]
    assert refused(r"needs basis ptm", normals="ptm", basis="hsh3") == [("normals",)]
    assert FitOptions(n_classes=2, thresholds=(0.3,)).thresholds == (0.3,)


def test_condition_info_reports_condition_rank_and_flags(lamb):
    stack, lights, _ = lamb
    out = fit_block(stack, lights, scale=global_scale(stack))
    info = condition_info(lights, options=FitOptions(), flags=out["flags"])
    assert info["effective_rank"] == 6 and info["terms"] == 6
    assert info["condition"] > info["condition_conditioned"] >= 1
    assert 0 <= info["flagged_fraction"] <= 1 and set(info["flagged"]) == set(FLAG_BITS)
    dup = np.repeat(dome_lights(4), 3, axis=0)
    bad = condition_info(dup)
    assert bad["effective_rank"] < 6


def test_near_lights_bands_give_the_same_layers(lamb, monkeypatch):
    import pipeline.pixelfit as F

    _, _, normals = lamb
    H, W = SHAPE
    pos = np.concatenate([dome_lights(30)[:, :2] * 400, np.full((30, 1), 300.0)], 1)
    X = np.arange(W) - (W - 1) / 2
    Y = (H - 1) / 2 - np.arange(H)
    P = np.stack(np.broadcast_arrays(X[None, :], Y[:, None], np.zeros((H, W))), -1)
    d = pos[:, None, None, :] - P[None]
    l = d / np.linalg.norm(d, axis=-1, keepdims=True)
    stack = (np.einsum("nrck,rck->nrc", l, normals).clip(0)[..., None] * np.full(3, 0.5) * 60000).astype(np.uint16)
    for solver in ("qr", "lts"):
        o = FitOptions(encoding="linear", solver=solver, lts_starts=8)
        ref = fit_block(stack, l, scale=30000.0, options=o)
        monkeypatch.setattr(F, "_BAND_PIXELS", 100)  # bands of 2 rows
        got = fit_block(stack, l, scale=30000.0, options=o)
        monkeypatch.undo()
        for k in ref:
            assert_allclose(got[k], ref[k], atol=1e-6, rtol=0, err_msg=f"{solver} {k}")


def test_bands_of_rows_give_the_same_layers_as_one_band(lamb, monkeypatch):
    """fit_block fits large blocks in bands of rows (memory); shared lights, every solver, with
    saturated and shadowed samples so that masked and unmasked pixels share a band. 1e-6: the
    bands change only which pixels share a factorisation (rounding level in float64)."""
    import pipeline.pixelfit as F

    stack, lights, _ = lamb
    stack = stack.copy()
    stack[::5, ::3, ::4] = 65535  # saturated samples: masked fits in some pixels of each band
    # the fused kernel takes a block whole (its left-over pixels in bands): the numpy path too
    for fused, solver in [(f, s) for f in (True, False) for s in ("necf", "qr", "svd", "lts")]:
        o = FitOptions(solver=solver, lts_starts=8, shadow_floor=0.02, dtype="float64")
        monkeypatch.setattr(F, "FUSED", fused)
        monkeypatch.setattr(F, "_BAND_PIXELS", 10**9)  # one band
        ref = fit_block(stack, lights, scale=global_scale(stack), options=o)
        monkeypatch.setattr(F, "_BAND_PIXELS", 3 * stack.shape[2] - 1)  # bands of 2 rows
        got = fit_block(stack, lights, scale=global_scale(stack), options=o)
        monkeypatch.undo()
        for k in ref:
            assert_allclose(got[k], ref[k], atol=1e-6, rtol=0, err_msg=f"{solver} {k} (fused {fused})")


@pytest.mark.parametrize("basis", ["ptm", "drew", "hsh2", "hsh3"])
def test_layer_entries_are_what_fit_block_returns(lamb, basis):
    """The chunked fit sizes its packed blocks from layer_entries without running the kernel."""
    from pipeline.blockwise import layout_of
    from pipeline.fit import layer_entries

    stack, lights, _ = lamb
    out = fit_block(stack[:, :3, :3], lights, scale=global_scale(stack), options=FitOptions(basis=basis))
    assert layout_of(out).entries == layer_entries(FitOptions(basis=basis))


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_a_layer_that_overflows_is_zeroed_and_flagged_with_its_reason(dtype):
    # samples near float64's limit overflow G2 (and the float32 layers): the pixel's layers
    # become finite fallbacks and its flag says why; every other pixel is untouched
    lights = dome_lights(24)
    stack = np.random.default_rng(0).uniform(0.1, 0.9, (24, 4, 5, 3))
    clean = fit_block(stack, lights, scale=1.0, options=FitOptions(dtype=dtype))
    stack[:, 1, 2, :] *= 1e300
    stack[::2, 1, 2, :] *= -1
    out = fit_block(stack, lights, scale=1.0, options=FitOptions(dtype=dtype))
    assert all(np.isfinite(v).all() for v in out.values())
    assert out["flags"][1, 2] >> FLAG_BITS["nonfinite_output"] & 1
    assert_array_equal(out["normals"][:, 1, 2], [0, 0, 1])
    others = np.ones((4, 5), bool)
    others[1, 2] = False
    for k in clean:
        assert_array_equal(out[k][..., others], clean[k][..., others], err_msg=k)
