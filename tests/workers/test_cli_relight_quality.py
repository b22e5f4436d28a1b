"""`tessera relight` and `tessera quality` on a capture rendered from known layers.

The photos are rendered from a hand-made result with known kd, ks and alpha (eq. 4.8), so the
commands have exact answers: relighting reproduces a photo within rounding, and the thesis's
search finds the parameters the photos were made with.
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import tifffile
from numpy.testing import assert_allclose

from pipeline.io.capture import write_capture
from pipeline.io.result import write_result
from pipeline.render import RenderParams, relight

H, W = 32, 40
SCALE = 60000.0
TRUE = dict(kd=1.25, ks=0.65, alpha=75.0)
TERMS = ["lu^2", "lv^2", "lu*lv", "lu", "lv", "1"]


def _scene(rng):
    yy, xx = np.mgrid[0:H, 0:W]
    normals = np.stack([0.25 * np.sin(xx / 5.0), 0.2 * np.cos(yy / 4.0), np.ones((H, W))])
    normals /= np.linalg.norm(normals, axis=0)
    # a Lambertian-looking PTM: L ~ albedo * (n . l) expanded to second order around the normal
    albedo = np.where(xx < W // 2, 0.55, 0.8) + rng.uniform(-0.05, 0.05, size=(H, W))
    coef = np.zeros((6, H, W))
    coef[0] = coef[1] = -0.3 * albedo * normals[2]
    coef[3], coef[4], coef[5] = albedo * normals[0], albedo * normals[1], albedo * normals[2]
    rgb = np.stack([np.full((H, W), 1.2), np.full((H, W), 1.0), np.full((H, W), 0.8)])
    glossy = (yy > H // 2) & (xx > W // 4)
    g2 = np.where(glossy, 0.01, 0.0005) * rng.uniform(0.8, 1.2, size=(H, W))
    g3 = np.where(glossy, 0.002, 0.0005) * rng.uniform(0.5, 1.5, size=(H, W))
    classes = glossy.astype(np.uint8)
    layers = {k: v.astype(np.float32) for k, v in dict(coefficients=coef, rgb=rgb, normals=normals, g2=g2, g3=g3,
                                                       mean=coef[5]).items()}
    layers["classes"] = classes
    return layers


def _lights():
    out = []
    for ring, elev in ((8, 60.0), (8, 35.0), (4, 80.0)):
        for k in range(ring):
            az = 2 * np.pi * k / ring + elev / 50.0
            e = np.radians(elev)
            out.append([np.cos(e) * np.cos(az), np.cos(e) * np.sin(az), np.sin(e)])
    # lights near the mirror direction of the glossy region's normals, so the gloss is seen
    out += [[0.05, 0.0, 0.9987], [-0.1, 0.05, 0.9937], [0.0, -0.12, 0.9928], [0.12, 0.1, 0.9877]]
    return np.asarray(out)


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    rng = np.random.default_rng(7)
    root = tmp_path_factory.mktemp("relight")
    layers = _scene(rng)
    lights = _lights()
    gmax = float(layers["g2"].max())
    truth = RenderParams(gloss_scale=gmax, gloss_classes=(1,), **TRUE)
    photos = [np.clip(np.rint(np.moveaxis(relight(layers, s, truth), 0, -1).astype(np.float64) * SCALE), 0, 65535)
              .astype(np.uint16) for s in lights]
    cap = write_capture(root / "cap", photos, lights, meta={"source": "dome:test", "encoding": "linear"})
    attrs = {"basis": "ptm", "terms": TERMS, "luminance_scale": SCALE, "bit_depth": 16, "encoding": "linear",
             "lights": lights.tolist(), "gloss_classes": [1], "solver": "none"}
    res = write_result(root / "res.zarr", layers, attrs)
    ptm_photo = np.clip(np.rint(np.moveaxis(relight(layers, lights[3], RenderParams(mode="ptm")), 0, -1)
                                .astype(np.float64) * SCALE), 0, 65535).astype(np.uint16)
    return dict(root=root, cap=cap, res=res, photos=photos, lights=lights, layers=layers, ptm3=ptm_photo)


def test_relight_reproduces_the_photo_at_its_light(case, run_cli):
    out = case["root"] / "relit.tif"
    lu, lv, lw = case["lights"][5]
    code, stdout, err = run_cli("relight", case["res"], "--light", lu, lv, lw, "--out", out, "--render", "erti",
                                "--kd", 1.25, "--ks", 0.65, "--alpha", 75)
    assert code == 0, err
    img = tifffile.imread(out)
    assert img.dtype == np.uint16 and img.shape == (H, W, 3)
    # the same equation on float32 layers: at most one 16-bit step from rounding at the boundary
    diff = np.abs(img.astype(np.int64) - case["photos"][5].astype(np.int64))
    assert diff.max() <= 1
    assert "16-bit" in stdout
    # the plain PTM rendering at another light, negative components given on the command line
    out2 = case["root"] / "ptm.tif"
    lu, lv, lw = case["lights"][3]
    assert lu < 0 or lv < 0
    code, _, err = run_cli("relight", case["res"], "--light", lu, lv, lw, "--out", out2, "--render", "ptm")
    assert code == 0, err
    assert np.abs(tifffile.imread(out2).astype(np.int64) - case["ptm3"].astype(np.int64)).max() <= 1


def test_relight_bad_requests_fail_with_one_line(case, run_cli):
    code, _, err = run_cli("relight", case["res"], "--light", 0.1, 0.2, 0.9, "--out", case["root"] / "x.jpg")
    assert code == 2 and "JPEG holds 8 bits but the input is 16-bit" in err
    assert not (case["root"] / "x.jpg").exists()
    code, _, err = run_cli("relight", case["res"], "--light", 0.1, 0.2, -0.5, "--out", case["root"] / "y.tif")
    assert code == 2 and "lw must be > 0" in err
    code, _, err = run_cli("relight", case["res"], "--light", 0, 0, 1, "--out", case["root"] / "y.tif", "--render", "pbr")
    assert code == 2 and "--render 'pbr' is not valid" in err
    code, _, err = run_cli("relight", case["root"] / "nothing", "--light", 0, 0, 1, "--out", case["root"] / "y.tif")
    assert code == 2 and "no such result" in err
    assert "Traceback" not in err and not (case["root"] / "y.tif").exists()


def _read_csv(path):
    with open(path) as fh:
        rows = list(csv.reader(fh))
    return rows[0], np.asarray(rows[1:], dtype=float)


def test_quality_sweep_kd_finds_the_true_kd(case, run_cli):
    out = case["root"] / "q_kd"
    code, stdout, err = run_cli("quality", case["cap"], case["res"], "--sweep", "kd", "--ks", 0.65, "--out", out)
    assert code == 0, err
    header, table = _read_csv(out / "quality_kd.csv")
    assert header == ["kd", "ptm", "erti ks=0", "erti g2 ks=0.65", "erti g3 ks=0.65"]
    kd, ptm, ks0, g2, g3 = table.T
    best = int(np.argmin(g2))
    # the photos are eq. 4.8 at kd = 1.25 rounded to 16 bit: the G2 curve is zero there up to
    # rounding ((1/65535)^2 / 12 ~ 2e-11 per sample; 1e-9 leaves room for float32 layers)
    assert kd[best] == pytest.approx(1.25) and g2[best] < 1e-9
    assert 0 < best < len(kd) - 1
    # G2 (the model the photos were made with) beats G3 and the plain PTM at the true kd
    assert g3[best] > g2[best] and ptm[best] > g2[best]
    assert np.all(ptm == ptm[0])
    assert (out / "quality_kd.png").stat().st_size > 1000
    summary = json.loads((out / "quality.json").read_text())
    assert summary["minima"]["kd/erti g2 ks=0.65"]["x"] == pytest.approx(1.25)
    assert "erti g2 ks=0.65: minimum MSE" in stdout and "at kd = 1.25 (interior)" in stdout


def test_quality_sweep_ks_follows_the_thesis_procedure(case, run_cli):
    out = case["root"] / "q_ks"
    code, stdout, err = run_cli("quality", case["cap"], case["res"], "--sweep", "ks", "--out", out)
    assert code == 0, err
    summary = json.loads((out / "quality.json").read_text())
    # gloss covers a minority of pixels and few lights hit its lobe, so the ks = 0 search already
    # lands on the true kd on the 0.05 grid; then ks at that kd is the true ks for G2
    assert summary["kd_min_ks0"] == pytest.approx(1.25)
    assert summary["ks_min_g2"] == pytest.approx(0.65)
    assert summary["mse_min_g2"] < summary["mse_min_g3"]
    header, table = _read_csv(out / "quality_ks.csv")
    assert header == ["ks", "erti g2 kd=1.25", "erti g3 kd=1.25"]
    assert (out / "quality_kd.csv").is_file() and (out / "quality_ks.png").is_file()


def test_quality_sweep_alpha_picks_the_true_alpha(case, run_cli):
    code, stdout, err = run_cli("quality", case["cap"], case["res"], "--sweep", "alpha", "--alphas", "50,75,100",
                                "--ks-grid", "0.4:0.9:0.05")
    assert code == 0, err
    assert "lowest MSE at alpha = 75 (ks = 0.65)" in stdout


def test_quality_refuses_mismatched_inputs(case, run_cli, tmp_path):
    small = write_capture(tmp_path / "small", [p[:16] for p in case["photos"]], case["lights"],
                          meta={"source": "dome:test", "encoding": "linear"})
    code, _, err = run_cli("quality", small, case["res"])
    assert code == 2 and "images are 40x16 but the result" in err
    code, _, err = run_cli("quality", case["cap"], case["res"], "--sweep", "gamma")
    assert code == 2 and "--sweep 'gamma': input should be 'kd', 'ks' or 'alpha'" in err
    code, _, err = run_cli("quality", case["cap"], case["res"], "--kd-grid", "0:2")
    assert code == 2 and "expected START:STOP:STEP" in err


def test_fast_mse_matches_the_rendering_kernel(case):
    # workers.quality.run accumulates eq. 4.8 in float32 with cached terms; it must agree with
    # pipeline.render.relight + pipeline.quality.mse_erti (float64) for every kind of parameter set
    from pipeline.io.capture import open_capture
    from pipeline.io.result import open_result
    from pipeline.quality import mse_erti
    from workers.quality.run import Reading, default_params, mse_for_params

    cap, res = open_capture(case["cap"]), open_result(case["res"])
    layers = {n: res.read(n) for n in res.layers}
    params = [default_params(res, mode="ptm", gloss="none"), default_params(res, kd=0.9, ks=0.0),
              default_params(res, kd=1.1, ks=0.5, gloss="g3", specular="blinn", alpha=40.0),
              default_params(res, kd=1.4, ks=0.9, ka=0.2, ambient=0.5)]
    fast = mse_for_params(cap, res, params, reading=Reading(block_rows=7, layer_budget=0))  # uneven row blocks
    photos = np.stack(case["photos"]).astype(np.float64) / 65535.0
    for value, p in zip(fast, params):
        rendered = np.stack([np.clip(np.moveaxis(relight(layers, s, p), 0, -1).astype(np.float64) * SCALE / 65535.0, 0, 1)
                             for s in case["lights"]])
        # float32 arithmetic on values <= 1: relative agreement 1e-4 of MSE values >= 1e-6
        assert value == pytest.approx(mse_erti(photos, rendered), rel=1e-4)


def test_near_lights_are_rendered_per_pixel_with_falloff(case, tmp_path):
    # photos lit by near lights (positions in capture.json): each pixel sees its own direction and
    # an inverse-square falloff. MSE at the true parameters is rounding only; rendering them as
    # distant lights instead (positions dropped) is clearly worse.
    from pipeline.io.capture import open_capture
    from pipeline.io.result import open_result
    from pipeline.lights import near_light_field
    from workers.quality.run import Reading, default_params, mse_for_params

    layers = case["layers"]
    dirs = case["lights"][:10]
    positions = dirs * 60.0  # 60 pixels away: strong per-pixel variation over a 40 x 32 image
    fld = near_light_field(positions, (H, W), dtype=np.float64)
    truth = RenderParams(gloss_scale=float(layers["g2"].max()), gloss_classes=(1,), **TRUE)
    photos = [np.clip(np.rint(np.moveaxis(relight(layers, fld.directions[i], truth).astype(np.float64)
                                          * fld.falloff[i][None], 0, -1) * SCALE * 0.5), 0, 65535).astype(np.uint16)
              for i in range(len(dirs))]
    meta = {"source": "free-hand", "encoding": "linear", "light_positions": positions.tolist()}
    near_cap = write_capture(tmp_path / "near", photos, fld.directions[:, H // 2, W // 2], meta=meta)
    far_cap = write_capture(tmp_path / "far", photos, fld.directions[:, H // 2, W // 2],
                            meta={"source": "free-hand", "encoding": "linear"})
    res = open_result(case["res"])
    # the photos were made at half the result's scale: render with kd and ks halved, ka = 0
    p = default_params(res, kd=TRUE["kd"] * 0.5, ks=TRUE["ks"] * 0.5, alpha=TRUE["alpha"])
    near = mse_for_params(open_capture(near_cap), res, [p], reading=Reading(block_rows=9, layer_budget=0))[0]
    far = mse_for_params(open_capture(far_cap), res, [p])[0]
    # 16-bit rounding alone gives ~2e-11; float32 rendering adds less than that
    assert near < 1e-9
    assert far > 1000 * near


def test_relight_of_a_real_fit_matches_held_out_photos(tmp_path, run_cli):
    # the whole chain on the simulator: a matte mosaic (stone only: no gloss, so the PTM is the
    # right model), 40 of 48 dome lights fitted by FIT's fit_stack, `tessera relight --render ptm`
    # at the 8 held-out lights compared with the photos taken there
    from pipeline.fit import FitOptions, fit_stack
    from pipeline.quality import psnr
    from pipeline.simulate import load_scene, render

    sim = render(load_scene("mosaic", {"size": [64, 64], "surface": {"mix": {"stone": 1.0}}}))
    images, lights = sim.images, sim.lights
    hold = np.arange(len(lights)) % 6 == 5
    layers, info = fit_stack(images[~hold], lights[~hold], options=FitOptions(encoding="linear"), return_info=True)
    attrs = {"basis": "ptm", "terms": info["terms"], "luminance_scale": info["scale"], "bit_depth": 16,
             "encoding": "linear", "lights": lights[~hold].tolist()}
    res = write_result(tmp_path / "res.zarr", layers, attrs)
    ours, mirrored = [], []
    for i in np.nonzero(hold)[0]:
        out = tmp_path / f"relit{i}.tif"
        code, _, err = run_cli("relight", res, "--light", *lights[i], "--out", out, "--render", "ptm")
        assert code == 0, err
        img = tifffile.imread(out)
        # units: the image is the kernel's rendering times the luminance scale, rounded
        kernel = np.moveaxis(relight(layers, lights[i], RenderParams(mode="ptm")), 0, -1) * info["scale"]
        assert np.abs(img - np.clip(np.rint(kernel.astype(np.float64)), 0, 65535)).max() <= 1
        photo = images[i].astype(np.float64) / 65535
        ours.append(psnr(np.mean((img / 65535 - photo) ** 2)))
        flip = lights[i] * [-1, -1, 1]  # a light-axis mistake would look like this
        wrong = np.clip(np.moveaxis(relight(layers, flip, RenderParams(mode="ptm")), 0, -1) * info["scale"], 0, 65535)
        mirrored.append(psnr(np.mean((wrong / 65535 - photo) ** 2)))
    print("held-out PSNR (dB):", np.round(ours, 2), "mirrored light:", np.round(mirrored, 2))
    # measured 22-35 dB (median 31.5; plain least squares gives the same, the PTM's own limit on
    # tilted tesserae); the bounds are a few dB below, the mirrored light is ~8 dB worse
    assert min(ours) > 20.0 and np.median(ours) > 28.0
    assert np.median(ours) > np.median(mirrored) + 4.0


def test_exact_curves_match_per_parameter_evaluation(case):
    # mse_for_families evaluates a whole kd or ks curve in one pass from the piecewise-quadratic
    # error of the clipped rendering; it must equal evaluating every parameter set, including
    # where the rendering saturates (kd up to 3 overexposes many pixels here)
    from pipeline.io.capture import open_capture
    from pipeline.io.result import open_result
    from workers.quality.run import Family, Reading, default_params, mse_for_families, mse_for_params

    cap, res = open_capture(case["cap"]), open_result(case["res"])
    layers = {n: res.read(n) for n in res.layers}
    over = relight(layers, case["lights"][0], default_params(res, kd=3.0, ks=0.65)) * SCALE / 65535
    assert np.mean(over > 1) > 0.1  # the clip matters on this curve
    kds = tuple(np.round(np.arange(0, 3.01, 0.25), 10))
    kss = tuple(np.round(np.arange(0, 2.01, 0.25), 10))
    fams = [Family(default_params(res, ks=0.65, gloss="g3", specular="blinn", alpha=40.0), "kd", kds),
            Family(default_params(res, kd=1.6, ka=0.1), "ks", kss),
            Family(default_params(res, mode="ptm", gloss="none"))]
    exact = mse_for_families(cap, res, fams, reading=Reading(block_rows=11, layer_budget=0))
    for fam, values in zip(fams, exact):
        direct = mse_for_params(cap, res, fam.params())
        # the per-set path works in float32: relative 1e-4 of MSE values >= 1e-6
        assert_allclose(values, direct, rtol=1e-4)


def test_gloss_classes_option_overrides_the_result(case, run_cli):
    # the result says gloss on class 1; --gloss-classes 0 moves it to class 0, so class 1 pixels
    # render as with ks = 0 and class 0 pixels get brighter where the highlight falls
    lu, lv, lw = case["lights"][-4]  # near the mirror direction: visible highlights
    common = ["--light", lu, lv, lw, "--render", "erti", "--kd", 1.25, "--alpha", 75]
    paths = {}
    for tag, extra in (("ks0", ["--ks", 0]), ("c0", ["--ks", 0.65, "--gloss-classes", "0"])):
        paths[tag] = case["root"] / f"gc_{tag}.tif"
        code, _, err = run_cli("relight", case["res"], *common, "--out", paths[tag], *extra)
        assert code == 0, err
    ks0, c0 = (tifffile.imread(paths[t]).astype(np.int64) for t in ("ks0", "c0"))
    cls = case["layers"]["classes"]
    assert np.array_equal(ks0[cls == 1], c0[cls == 1])
    assert (c0[cls == 0] - ks0[cls == 0]).max() > 100
    code, _, err = run_cli("relight", case["res"], *common, "--out", paths["c0"], "--gloss-classes", "a,b", "--overwrite")
    assert code == 2 and "--gloss-classes 'a,b': expected comma-separated class numbers" in err


def test_quality_on_a_subset_of_lights(case, run_cli):
    from pipeline.io.capture import open_capture
    from pipeline.io.result import open_result
    from workers.quality.run import Family, Reading, default_params, mse_for_families

    out = case["root"] / "q_sub"
    code, _, err = run_cli("quality", case["cap"], case["res"], "--sweep", "kd", "--ks", 0.65, "--lights", "1::6",
                           "--out", out)
    assert code == 0, err
    summary = json.loads((out / "quality.json").read_text())
    res = open_result(case["res"])
    expected = mse_for_families(open_capture(case["cap"]), res, [Family(default_params(res, mode="ptm", gloss="none"))],
                                reading=Reading(lights=list(range(len(case["lights"])))[1::6]))[0]
    assert summary["mse_ptm"] == pytest.approx(expected[0], rel=1e-12)
    code, _, err = run_cli("quality", case["cap"], case["res"], "--lights", "3,99")
    assert code == 2 and "--lights '3,99': gives [99] light(s) outside 0..23" in err


def test_relight_near_light_position(case, run_cli):
    from pipeline.lights import near_light_field

    pos = np.array([-15.0, 10.0, 50.0])
    out = case["root"] / "near.tif"
    code, _, err = run_cli("relight", case["res"], "--position", *pos, "--out", out, "--render", "erti", "--kd", 1.25, "--ks", 0.65,
                           "--block-rows", 7)
    assert code == 0, err
    fld = near_light_field(pos[None], (H, W), dtype=np.float64)
    truth = RenderParams(gloss_scale=float(case["layers"]["g2"].max()), gloss_classes=(1,), **TRUE)
    expected = np.moveaxis(relight(case["layers"], fld.directions[0], truth) * fld.falloff[0][None], 0, -1) * SCALE
    img = tifffile.imread(out)
    assert np.abs(img - np.clip(np.rint(expected.astype(np.float64)), 0, 65535)).max() <= 1
    # the falloff is real: the corner nearest the light is brighter than the one farthest away
    assert fld.falloff[0][0, 0] > 1.2 * fld.falloff[0][-1, -1]
    code, _, err = run_cli("relight", case["res"], "--position", *pos, "--light", 0, 0, 1, "--out", out, "--overwrite")
    assert code == 2 and "give exactly one of --light" in err
    code, _, err = run_cli("relight", case["res"], "--position", 0, 0, -5, "--out", out, "--overwrite")
    assert code == 2 and "Z > 0" in err


@pytest.mark.parametrize("suffix", [".png", ".jpg", ".tif"])
def test_relight_8bit_result_writes_8bit_images(case, run_cli, tmp_path, suffix):
    from pipeline.io.images import read_image

    attrs = {"basis": "ptm", "terms": TERMS, "luminance_scale": 230.0, "bit_depth": 8, "encoding": "srgb"}
    res = write_result(tmp_path / "r8.zarr", case["layers"], attrs)
    out = tmp_path / f"relit{suffix}"
    code, _, err = run_cli("relight", res, "--light", 0.2, -0.1, 0.97, "--out", out, "--render", "ptm")
    assert code == 0, err
    img = read_image(out)
    assert img.dtype == np.uint8 and img.shape == (H, W, 3)
    expected = np.clip(np.rint(np.moveaxis(relight(case["layers"], [0.2, -0.1, 0.97], RenderParams(mode="ptm")), 0, -1)
                               .astype(np.float64) * 230.0), 0, 255)
    # lossless formats within rounding; JPEG (quality 95) within its compression error
    tol = 1 if suffix != ".jpg" else 12
    assert np.abs(img.astype(np.int64) - expected).max() <= tol


def test_quality_and_relight_on_a_tessera_fit_result(tmp_path, run_cli):
    # the commands chained as a user runs them: simulate, fit (CHUNK's dask fit), quality, relight
    cap, res, q = tmp_path / "cap", tmp_path / "res.zarr", tmp_path / "q"
    code, _, err = run_cli("simulate", "--scene", "mosaic", "--set", "size=[48,48]", "--out", cap)
    assert code == 0, err
    code, _, err = run_cli("fit", cap, "--out", res)
    assert code == 0, err
    code, stdout, err = run_cli("quality", cap, res, "--sweep", "kd", "--out", q)
    assert code == 0, err
    header, table = _read_csv(q / "quality_kd.csv")
    assert header[:3] == ["kd", "ptm", "erti ks=0"] and np.all(np.isfinite(table)) and table.min() >= 0
    summary = json.loads((q / "quality.json").read_text())
    # the rendering is black at kd = 0 and overexposed at kd = 2.5 for any sensible fit, so the
    # ks = 0 curve has its minimum inside the range
    assert summary["kd_min_interior"] and 0.5 < summary["kd_min_ks0"] < 2.0
    assert "kd: erti ks=0: minimum MSE" in stdout
    code, _, err = run_cli("relight", res, "--light", 0.3, 0.3, 0.9, "--out", tmp_path / "r.tif")
    assert code == 0, err
    img = tifffile.imread(tmp_path / "r.tif")
    assert img.shape == (48, 48, 3) and img.dtype == np.uint16 and img.max() > 0
