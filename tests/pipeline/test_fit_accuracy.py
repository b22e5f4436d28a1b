"""Accuracy of the fit on simulated scenes and on the real icon-handheld capture.

Held-out relighting: fit 40 of the 48 dome lights, relight at the 8 others as the plain PTM
(``scale * f_matte(l) * rgb``, clipped to the input's range) and compare with the images.
"Plain" is per-pixel least squares PTM on all samples (``numpy.linalg.lstsq``), G2 as the mean
squared residual over all samples, colour from the brightest image: the thesis's method without
our masks, conditioning or gloss-aware colour.
"""

import numpy as np
import pytest
from scipy.stats import rankdata

from pipeline.bases import design_matrix
from pipeline.fit import FitOptions, fit_stack
from pipeline.luminance import srgb_to_linear
from pipeline.simulate import list_presets, load_scene, render

SIZE = [96, 96]
STONE, GLASS, GOLD = 1, 2, 3  # material ids of the mosaic preset (truth.json)


def _holdout(n, k=8):
    hold = np.zeros(n, bool)
    hold[np.linspace(0, n - 1, k).round().astype(int)] = True
    return hold


def _plain_ls(images, lights):
    S = images.astype(np.float64)
    L = S.mean(-1)
    scale = L.max()
    L /= scale
    A = design_matrix(lights, "ptm")
    coef = np.linalg.lstsq(A, L.reshape(len(L), -1), rcond=None)[0].reshape((6,) + L.shape[1:])
    imax = np.argmax(L, 0)
    a = np.take_along_axis(S, imax[None, ..., None], 0)[0]
    rgb = (a / np.maximum(a.mean(-1, keepdims=True), 1e-12)).transpose(2, 0, 1)
    g2 = ((np.einsum("nk,krc->nrc", A, coef) - L) ** 2).mean(0)
    return coef, rgb, scale, g2


def _psnr(images, lights, coef, rgb, scale, mask=None):
    full = float(np.iinfo(images.dtype).max)
    Lp = np.einsum("nk,krc->nrc", design_matrix(lights, "ptm"), coef)
    pred = np.clip(scale * Lp[:, None] * rgb[None], 0, full)
    obs = images.transpose(0, 3, 1, 2).astype(np.float64)
    err = (pred - obs) ** 2
    mse = err[:, :, mask].mean() if mask is not None else err.mean()
    return 10 * np.log10(full**2 / mse)


def _auc(score, pos, neg):
    """ROC AUC = P(score of a positive > score of a negative) (Mann-Whitney U)."""
    s = np.concatenate([score[pos], score[neg]])
    r = rankdata(s)
    n1, n0 = pos.sum(), neg.sum()
    return (r[:n1].sum() - n1 * (n1 + 1) / 2) / (n1 * n0)


def _angle(n, truth):
    return np.degrees(np.arccos(np.clip((n * truth).sum(0), -1, 1)))


@pytest.fixture(scope="module")
def mosaic():
    sim = render(load_scene("mosaic", {"size": SIZE}))
    hold = _holdout(len(sim.lights))
    return sim, hold


@pytest.fixture(scope="module")
def fits(mosaic):
    sim, hold = mosaic
    fi = ~hold
    out = {"plain": _plain_ls(sim.images[fi], sim.lights[fi])}
    for name, opts in (
        ("qr", FitOptions(encoding="linear")),
        ("lts", FitOptions(encoding="linear", solver="lts")),
    ):
        out[name] = fit_stack(sim.images[fi], sim.lights[fi], options=opts, return_info=True)
    return out


def test_default_fit_is_least_squares_and_relights_held_out_lights(mosaic, fits):
    """Nothing is masked on this scene, so the default fit (qr, centred and scaled columns) must
    be the least-squares PTM itself: its coefficients equal ``numpy.linalg.lstsq``'s to float32
    storage; and the fit relights the 8 held-out lights of the matte tesserae to 34 dB (34.49
    measured: the PTM's misfit of a Lambertian surface)."""
    sim, hold = mosaic
    lay, info = fits["qr"]
    plain = fits["plain"]
    np.testing.assert_allclose(lay["coefficients"], plain[0], atol=1e-6)
    assert info["scale"] == plain[2]
    matte = sim.truth["materials"] == STONE
    psnr = _psnr(sim.images[hold], sim.lights[hold], lay["coefficients"], lay["rgb"], info["scale"], matte)
    print(f"mosaic held-out matte PSNR: {psnr:.3f} dB")
    assert psnr > 34.0


def test_g2_separates_glossy_from_matte_tesserae(mosaic, fits):
    """G2 (the matte fit's misfit) ranks the glass and gold tesserae above the stone ones (ROC AUC:
    qr 1.0, lts 0.957 measured), which their MV alone does not (AUC 0.003: glossy tesserae are the
    darker ones). Not a comparison with plain least squares: qr is that here, G2 included."""
    sim, _ = mosaic
    mat = sim.truth["materials"]
    glossy, matte = (mat == GLASS) | (mat == GOLD), mat == STONE
    aucs = {name: _auc(fits[name][0]["g2"], glossy, matte) for name in ("qr", "lts")}
    mv = _auc(fits["qr"][0]["mean"], glossy, matte)
    print("G2 ROC AUC glossy vs matte tesserae: " + ", ".join(f"{k} {v:.4f}" for k, v in aucs.items())
          + f"; MV {mv:.4f}")
    assert aucs["qr"] > 0.99
    assert aucs["lts"] > 0.9
    assert abs(mv - 0.5) < max(abs(a - 0.5) for a in aucs.values())  # G2 says more than the brightness


def test_ps_normals_of_matte_tesserae_under_one_degree(mosaic, fits):
    sim, _ = mosaic
    mat = sim.truth["materials"]
    truth = sim.truth["normals"]
    err = {k: _angle(fits[k][0]["normals"], truth) for k in ("qr", "lts")}
    glossy = (mat == GLASS) | (mat == GOLD)
    print(
        "PS normal median error (deg): matte qr {:.3g}; glossy qr {:.3g}, lts {:.3g}".format(
            np.median(err["qr"][mat == STONE]), np.median(err["qr"][glossy]), np.median(err["lts"][glossy])
        )
    )
    assert np.median(err["qr"][mat == STONE]) < 1.0
    # gloss is an outlier for the Lambertian model: the robust fit's normals are better there
    assert np.median(err["lts"][glossy]) < np.median(err["qr"][glossy])


def test_glossy_colour_closer_to_the_albedo_with_the_gamma_rule(mosaic):
    sim, _ = mosaic
    mat = sim.truth["materials"]
    alb = sim.truth["albedo"]
    chroma = alb / alb.mean(0, keepdims=True)
    glass = mat == GLASS
    err = {}
    for g in (0.7, 1.0):  # gamma = 1 is the brightest image: the highlight's white
        lay = fit_stack(sim.images, sim.lights, options=FitOptions(encoding="linear", gamma=g))
        err[g] = np.median(np.abs(lay["rgb"] - chroma)[:, glass])
    print(f"glass colour median |rgb - albedo chroma|: gamma 0.7 {err[0.7]:.4f}, brightest image {err[1.0]:.4f}")
    assert err[0.7] < err[1.0]


def test_lts_cost_against_qr(mosaic, fits):
    """LTS minimises the sum of the h smallest squared residuals (h = (N + K + 1) / 2, its default
    coverage); the least-squares solution is one candidate, so LTS's trimmed cost is at most qr's
    at every pixel, and far below it where gloss makes outliers (the median pixel: < 0.5x)."""
    sim, hold = mosaic
    fi = ~hold
    A = design_matrix(sim.lights[fi], "ptm")
    n, k = A.shape
    h = (n + k + 1) // 2
    costs = {}
    for name in ("qr", "lts"):
        lay, info = fits[name]
        lum = sim.images[fi].astype(np.float64).mean(-1) / info["scale"]
        r2 = (np.einsum("nk,krc->nrc", A, lay["coefficients"].astype(np.float64)) - lum) ** 2
        costs[name] = np.sort(r2, axis=0)[:h].sum(axis=0)
    lay, info = fits["lts"]
    assert info["options"].solver == "lts"
    assert not (lay["flags"] & (1 << 5)).any()  # C-steps converged everywhere
    ratio = costs["lts"] / np.maximum(costs["qr"], 1e-30)
    print(f"LTS / qr trimmed cost: median {np.median(ratio):.3g}, largest {ratio.max():.3g}")
    assert np.all(costs["lts"] <= costs["qr"] * (1 + 1e-4) + 1e-12)
    assert np.median(ratio) < 0.5


def _capture_presets() -> list[str]:
    """Every preset that renders one capture set (a campaign's tiles are fitted like any capture)."""
    return sorted(p for p in list_presets() if load_scene(p).campaign is None)


@pytest.mark.parametrize("preset", _capture_presets())
def test_no_nan_or_inf_in_any_layer(preset):
    sim = render(load_scene(preset))  # native size (spheres must fit), every 4th pixel fitted
    lay = fit_stack(sim.images[:, ::4, ::4], sim.lights, options=FitOptions(encoding=sim.meta.get("encoding") or "linear"))
    for k, v in lay.items():
        assert np.isfinite(v).all(), f"{preset}: {k}"
    assert np.allclose(np.linalg.norm(lay["normals"], axis=0), 1.0, atol=1e-5)


@pytest.mark.parametrize("effects", [{"noise": True}, {"saturation": True}, {"shadows": True}])
def test_no_nan_with_effects_and_masks(effects):
    sim = render(load_scene("mosaic", {"size": [48, 48], "effects": effects}))
    for solver in ("necf", "qr", "svd"):
        lay = fit_stack(sim.images, sim.lights, options=FitOptions(encoding="linear", solver=solver, shadow_floor=0.01))
        assert all(np.isfinite(v).all() for v in lay.values()), (effects, solver)


def test_icon_handheld_holdout_every_sixth_light(shared_data):
    from pipeline.io.capture import open_capture

    cs = open_capture(shared_data / "icon-handheld")
    images = cs.load()[:, 100:260, 120:280]  # a 160 x 160 crop keeps the test fast
    lights = cs.lights
    hold = np.arange(len(lights)) % 6 == 5
    fi = ~hold
    plain = _plain_ls(images[fi], lights[fi])
    p_plain = _psnr(images[hold], lights[hold], *plain[:3])
    lay, info = fit_stack(images[fi], lights[fi], options=FitOptions(encoding=cs.encoding), return_info=True)
    p_ours = _psnr(images[hold], lights[hold], lay["coefficients"], lay["rgb"], info["scale"])
    # the same fit on linear values (decoded from sRGB), relit and encoded back (SCIENCE.md:
    # "a PTM fitted to sRGB values relit held-out lights 0.6 to 4 dB better")
    lin = srgb_to_linear(images / 255.0)
    lay_l, info_l = fit_stack(lin[fi], lights[fi], options=FitOptions(encoding="linear", full_range=1.0),
                              return_info=True)
    Lp = np.einsum("nk,krc->nrc", design_matrix(lights[hold], "ptm"), lay_l["coefficients"])
    pred = 255.0 * _linear_to_srgb(info_l["scale"] * Lp[:, None] * lay_l["rgb"][None])
    obs = images[hold].transpose(0, 3, 1, 2).astype(np.float64)
    p_lin = 10 * np.log10(255.0**2 / np.mean((pred - obs) ** 2))
    print(f"icon-handheld held-out PSNR (12 of 72 lights, 160x160 crop): ours {p_ours:.2f} dB, "
          f"plain LS PTM {p_plain:.2f} dB, ours fitted in linear values {p_lin:.2f} dB")
    assert all(np.isfinite(v).all() for v in lay.values())
    assert p_ours >= p_plain - 1e-3
    assert p_ours > p_lin  # fitting the encoded values, as the thesis, relights the photos better


def _linear_to_srgb(x):
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)
