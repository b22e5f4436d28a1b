"""Each effect: absent when the scene does not name it (and not computed), present when it does.

Scenes are small (<= 96 x 96, 2-18 lights) so the whole file runs in a few seconds. Where a test
compares with a closed form, the tolerance is the 16-bit rounding (0.5 DN) unless stated.
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy import ndimage

from pipeline.errors import FormatError, ParameterError
from pipeline.simulate import load_scene, render
from pipeline.simulate import effects as fxm
from pipeline.simulate import renderer
from pipeline.simulate.materials import MATERIAL_IDS
from pipeline.simulate.scene import scene_from_dict

E = 50000.0  # fixed exposure (DN per unit radiance) so present/absent compare directly


def flat(material="white", directions=None, size=(32, 40), **extra):
    data = {"name": "flat", "size": list(size), "exposure": E,
            "surface": {"kind": "flat", "material": material},
            "lights": {"kind": "list", "directions": directions or [[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]]}}
    data.update(extra)
    return scene_from_dict(data)


def mosaic(**extra):
    base = {"size": [64, 64], "lights": {"dome": "flash-18"}, "exposure": 30000.0}
    base.update(extra)
    return load_scene("mosaic", base)


# --- an effect not named is not computed -----------------------------------------------------

HOOKS = {
    "noise": (fxm, "add_noise"),
    "shadows": (fxm, "cast_shadows"),
    "light_spread": (fxm, "light_gains"),
    "vignetting": (fxm, "vignetting_map"),
    "distortion": (fxm, "distortion_maps"),
    "misregistration": (fxm, "shift"),
    "near_lights": (renderer, "near_positions"),
    "light_error": (renderer, "perturb_directions"),
}


@pytest.mark.parametrize("effect", sorted(HOOKS))
def test_effect_function_runs_only_when_named(effect, monkeypatch):
    module, fname = HOOKS[effect]

    def boom(*args, **kwargs):
        raise RuntimeError(f"{fname} called")

    monkeypatch.setattr(module, fname, boom)
    sim = render(mosaic(size=[24, 24]))  # nothing named: the hook is never reached
    assert sim.info["effects"] == []
    with pytest.raises(RuntimeError, match=f"{fname} called"):
        render(mosaic(size=[24, 24], effects={effect: True}))


# --- noise -----------------------------------------------------------------------------------

def test_noise_absent_flat_image_is_exact():
    sim = render(flat())
    assert np.ptp(sim.images[0]) == 0 and sim.images[0, 0, 0, 0] == round(E * 0.9)


def test_noise_present_has_shot_and_read_variance():
    sim = render(flat(size=(64, 64), effects={"noise": {"full_well": 20000.0, "read": 6.0}}))
    gain = 20000.0 / 65535
    for i, cos in enumerate([1.0, 0.8]):
        mean = E * 0.9 * cos
        expected = np.sqrt(mean / gain + 6.0**2)
        values = sim.images[i].astype(float)
        assert abs(values.mean() - mean) < 3 * expected / np.sqrt(values.size)  # unbiased: 3 sigma of the mean
        # 64*64*3 samples: the std estimate has a relative error of 1/sqrt(2 * 12288) = 0.6 %; allow 4 %
        assert values.std() == pytest.approx(expected, rel=0.04)


# --- saturation ------------------------------------------------------------------------------

def test_saturation_absent_fixed_overexposure_is_refused():
    with pytest.raises(ParameterError, match=r"exposure = 90000.0 overflows 16 bit .* name \[effects.saturation\]"):
        render(flat(exposure=90000.0))


def test_saturation_absent_auto_exposure_never_clips():
    sim = render(load_scene("coins", {"size": [64, 64]}))
    assert sim.images.max() < 65535 and "saturated" not in sim.truth


def test_saturation_present_clips_at_level():
    sim = render(flat(exposure=90000.0, effects={"saturation": {"level": 0.5}}))
    level = round(0.5 * 65535)
    assert sim.images.max() == level
    assert np.all(sim.images[0] == level)  # 90000 * 0.9 is far over the level
    assert_allclose(sim.truth["saturated"], [1.0, 1.0])  # 90000 * 0.9 * 0.8 = 64800 > 32768 too
    auto = render(load_scene("coins", {"size": [64, 64], "effects": {"saturation": {"overexpose": 3.0}}}))
    assert auto.truth["saturated"].max() > 0 and auto.images.max() == 65535


# --- cast shadows ----------------------------------------------------------------------------

def _coins_over():
    # one grazing light from +x (elevation 15 degrees) and one from straight above
    d = [[np.cos(np.radians(15)), 0.0, np.sin(np.radians(15))], [0.0, 0.0, 1.0]]
    return {"size": [80, 80], "exposure": 30000.0, "surface": {"count": 1},
            "lights": {"kind": "list", "directions": d}}


def _coins(**extra):
    return load_scene("coins", {**_coins_over(), **extra})


def test_shadows_absent_and_present():
    off = render(_coins())
    on = render(_coins(effects={"shadows": True}))
    paper = off.truth["materials"] == MATERIAL_IDS["paper"]
    darker = (on.images[0].astype(int) < off.images[0].astype(int) - 100).all(axis=-1)
    shadow = darker & paper
    assert shadow.sum() > 20  # the coin (3 px thick + relief) casts a shadow of ~ 3/tan(15 deg) = 11 px
    cols = np.nonzero(shadow)[1]
    coin_cols = np.nonzero(off.truth["materials"] != MATERIAL_IDS["paper"])[1]
    # the light is at +x: the shadow lies on the -x side of the coin, never on the lit side
    assert cols.max() < coin_cols.mean()
    assert np.array_equal(on.images[1], off.images[1])  # light overhead: no cast shadow
    lit = paper & ~shadow
    assert np.array_equal(on.images[0][lit], off.images[0][lit])


def test_near_light_shadows_point_away_from_the_light():
    # a lamp 40 px straight above the image centre: a directional light from there would cast no
    # shadow at all; a near one throws each coin's shadow outwards, away from the centre
    base = {**_coins_over(), "exposure": 5000.0, "lights": {"kind": "list", "directions": [[0.0, 0.0, 1.0]]}}
    off = render(load_scene("coins", {**base, "effects": {"near_lights": {"distance": 40.0}}}))
    on = render(load_scene("coins", {**base, "effects": {"near_lights": {"distance": 40.0}, "shadows": True}}))
    flat_on = render(load_scene("coins", {**base, "effects": {"shadows": True}}))
    assert np.array_equal(flat_on.images, render(load_scene("coins", base)).images)  # far overhead: none
    paper = off.truth["materials"] == MATERIAL_IDS["paper"]
    shadow = paper & (on.images[0].astype(int) < off.images[0].astype(int) - 100).all(axis=-1)
    assert shadow.sum() > 20
    coin = off.truth["materials"] != MATERIAL_IDS["paper"]
    rows, cols = np.nonzero(coin)
    c_coin = np.array([cols.mean(), rows.mean()]) - 39.5
    rs, cs = np.nonzero(shadow)
    c_shadow = np.array([cs.mean(), rs.mean()]) - 39.5
    assert np.linalg.norm(c_shadow) > np.linalg.norm(c_coin) + 2  # farther from the lamp's foot
    assert c_shadow @ c_coin > 0  # on the same side


# --- ambient ---------------------------------------------------------------------------------

def test_ambient_adds_level_times_albedo():
    off, on = render(mosaic()), render(mosaic(effects={"ambient": {"level": 0.04}}))
    expected = 0.04 * np.moveaxis(off.truth["albedo"], 0, -1) * 30000.0
    diff = on.images.astype(float) - off.images.astype(float)
    assert_allclose(diff, np.broadcast_to(expected, diff.shape), atol=1.0)  # two roundings of 0.5 DN


# --- per-light intensity and colour spread ---------------------------------------------------

def test_light_spread_absent_and_present():
    off = render(flat())
    assert "light_gains" not in off.truth and "light_gains" not in off.meta
    on = render(flat(effects={"light_spread": {"intensity": 0.1, "colour": 0.05, "write_gains": True}}))
    gains = on.truth["light_gains"]
    assert gains.shape == (2, 3) and not np.allclose(gains, 1.0, atol=1e-3)
    ratio = on.images[:, 5, 5, :].astype(float) / off.images[:, 5, 5, :].astype(float)
    assert_allclose(ratio, gains, atol=5e-5)  # 1 DN in 36000
    # capture.json's light_gains are the corrections (image * gain undoes the spread)
    assert_allclose(np.asarray(on.meta["light_gains"]) * gains, 1.0, atol=1e-5)


# --- near lights -----------------------------------------------------------------------------

def test_near_lights_absent_is_uniform_present_follows_inverse_square():
    off = render(flat(size=(48, 64)))
    assert np.ptp(off.images[1]) == 0
    on = render(flat(size=(48, 64), effects={"near_lights": {"distance": 100.0}}))
    pos = on.truth["light_positions"]
    assert_allclose(pos / np.linalg.norm(pos, axis=1, keepdims=True), on.true_lights, atol=1e-12)
    assert_allclose(np.linalg.norm(pos, axis=1), 100.0)
    assert_allclose(on.meta["light_positions"], pos, atol=1e-4)
    h, w = 48, 64
    for row, col in [(0, 0), (0, w - 1), (h - 1, 0), (h // 2, w // 3)]:
        x = np.array([col - (w - 1) / 2, (h - 1) / 2 - row, 0.0])
        for i in range(2):
            v = pos[i] - x
            d2 = v @ v
            expected = E * 0.9 * (v[2] / np.sqrt(d2)) * (pos[i] @ pos[i]) / d2
            assert on.images[i, row, col, 0] == pytest.approx(expected, abs=0.51)
    assert np.ptp(on.images[1]) > 1000  # strongly non-uniform at 100 px
    assert "sphere_distance" not in on.meta and "light_positions" not in off.meta
    d = render(flat(effects={"near_lights": {"distance": 500.0, "write_distance": True}}))
    assert d.meta["sphere_distance"] == pytest.approx(500.0)
    # with a sphere: the mean distance from the sphere's centre (13.5 px left of the image centre)
    sph = render(flat(spheres=[{"cx": 6.0, "cy": 15.5, "r": 5.0}],
                      effects={"near_lights": {"distance": 500.0, "write_distance": True}}))
    pos = sph.truth["light_positions"]
    expected = np.linalg.norm(pos - np.array([-13.5, 0.0, 0.0]), axis=1).mean()
    assert sph.meta["sphere_distance"] == pytest.approx(expected) and expected != pytest.approx(500.0)


# --- vignetting ------------------------------------------------------------------------------

def test_vignetting_absent_and_present():
    off = render(flat(size=(41, 61)))
    assert off.images[0, 0, 0, 0] == off.images[0, 20, 30, 0]
    on = render(flat(size=(41, 61), effects={"vignetting": {"strength": 0.3}}))
    centre, corner = on.images[0, 20, 30, 0], on.images[0, 0, 0, 0]
    assert centre == off.images[0, 20, 30, 0]
    assert corner == pytest.approx(0.7 * centre, abs=0.51)
    assert_allclose(on.truth["vignetting"][0, 0], 0.7, atol=1e-6)


# --- lens distortion -------------------------------------------------------------------------

def _dark_centroid(image):
    grey = image[..., 0].astype(float)
    w = np.clip(np.median(grey) - grey, 0, None)  # darkness below the white background
    rows, cols = np.mgrid[: image.shape[0], : image.shape[1]]
    return (w * cols).sum() / w.sum(), (w * rows).sum() / w.sum()


def test_distortion_moves_points_radially():
    sph = [{"cx": 69.0, "cy": 10.0, "r": 4.0}]
    kw = dict(size=(64, 80), directions=[[0.0, 0.0, 1.0]], spheres=sph)
    off = render(flat(**kw))
    cx, cy = _dark_centroid(off.images[0])
    assert (cx, cy) == pytest.approx((69.0, 10.0), abs=0.05)  # the symmetric black disc
    k1 = 0.3
    on = render(flat(**kw, effects={"distortion": {"k1": k1}}))
    c0 = np.array([39.5, 31.5])
    norm = np.hypot(*c0)
    u = (np.array([69.0, 10.0]) - c0) / norm
    expected = c0 + u * (1 + k1 * (u @ u)) * norm  # x_d = x_u (1 + k1 r^2)
    got = np.array(_dark_centroid(on.images[0]))
    assert np.linalg.norm(expected - np.array([69.0, 10.0])) > 4  # the effect is large ...
    assert_allclose(got, expected, atol=0.35)  # ... and where the model puts it (disc of r = 4 px)
    assert on.info["distortion"]["k1"] == k1 and "distortion" not in off.info
    # the truth states the model in OpenCV's terms: undistorting the seen point gives the true one
    import cv2

    d = on.info["distortion"]
    back = cv2.undistortPoints(got.reshape(1, 1, 2), np.array(d["camera_matrix"]), np.array(d["dist_coeffs"]),
                               P=np.array(d["camera_matrix"])).ravel()
    assert_allclose(back, [69.0, 10.0], atol=0.35)  # the centroid's own error, mapped back


# --- misregistration -------------------------------------------------------------------------

def test_misregistration_absent_and_present():
    scene = dict(size=[96, 96])
    off = render(mosaic(**scene))
    assert "shifts" not in off.truth
    on = render(mosaic(**scene, effects={"misregistration": {"std": 0.8}}))
    shifts = on.truth["shifts"]
    assert shifts.shape == (18, 2) and np.abs(shifts).max() > 0.3
    inner = (slice(8, -8), slice(8, -8))
    for i in range(len(shifts)):
        a, p = off.images[i].astype(float), on.images[i].astype(float)
        dx, dy = shifts[i]
        base = np.sqrt(((a - p)[inner] ** 2).mean())
        right = ndimage.shift(a, (dy, dx, 0), order=3, mode="nearest")
        wrong = ndimage.shift(a, (-dy, -dx, 0), order=3, mode="nearest")
        # shifting the unregistered image by the true shift (an independent cubic interpolator)
        # explains most of the difference; the opposite shift makes it worse. Measured: <= 0.21 and >= 1.37.
        assert np.sqrt(((right - p)[inner] ** 2).mean()) < 0.35 * base
        assert np.sqrt(((wrong - p)[inner] ** 2).mean()) > 1.1 * base


# --- error in the written light positions ----------------------------------------------------

def test_light_error_changes_the_lp_not_the_images():
    off = render(load_scene("mosaic", {"size": [32, 32]}))
    assert np.array_equal(off.lights, off.true_lights)
    on = render(load_scene("mosaic", {"size": [32, 32], "effects": {"light_error": {"std_deg": 2.0}}}))
    assert np.array_equal(on.images, off.images) and np.array_equal(on.true_lights, off.true_lights)
    assert_allclose(np.linalg.norm(on.lights, axis=1), 1.0, atol=1e-12)
    angle = np.degrees(np.arccos(np.clip(np.sum(on.lights * on.true_lights, axis=1), -1, 1)))
    # Rayleigh(2 deg): mean 2.51; 48 samples give a 7.5 % standard error; allow 25 %
    assert angle.mean() == pytest.approx(2.0 * np.sqrt(np.pi / 2), rel=0.25)
    assert_allclose(on.info["light_error_deg"], angle, atol=1e-5)


# --- black glossy sphere and white patch -----------------------------------------------------

def test_sphere_absent_and_present_obeys_mirror_law():
    off = render(load_scene("mosaic", {"size": [128, 128]}))
    assert not np.any(off.truth["materials"] == MATERIAL_IDS["sphere"]) and "spheres" not in off.meta
    sim = render(load_scene("mosaic", {"size": [128, 128], "spheres": [{"cx": 64.0, "cy": 60.0, "r": 40.0}]}))
    assert sim.meta["spheres"] == [{"cx": 64.0, "cy": 60.0, "r": 40.0}]
    assert sim.info["spheres"][0]["cz"] == 0.0
    rows, cols = np.mgrid[:128, :128]
    inside = (cols - 64.0) ** 2 + (rows - 60.0) ** 2 < 38.0**2
    assert (sim.truth["materials"][inside] == MATERIAL_IDS["sphere"]).all()
    errors = []
    for i, light in enumerate(sim.true_lights):
        v = np.where(inside, sim.images[i].mean(axis=-1), 0.0)
        w = np.where(v > 0.5 * v.max(), v, 0.0)
        hx, hy = (w * cols).sum() / w.sum(), (w * rows).sum() / w.sum()
        n = np.array([(hx - 64.0) / 40.0, (60.0 - hy) / 40.0, 0.0])
        n[2] = np.sqrt(1 - n[0] ** 2 - n[1] ** 2)
        est = 2 * n[2] * n - np.array([0, 0, 1.0])  # l = 2 (n . V) n - V
        errors.append(np.degrees(np.arccos(np.clip(est @ light, -1, 1))))
    # a highlight found to ~0.3 px on a 40 px sphere is ~1 degree (the dome-sphere preset gives 0.35)
    assert max(errors) < 1.5
    # the sphere is black: its diffuse level is ~1 % of the paper-white grout level
    assert np.median(sim.images[5][inside]) < 0.05 * np.median(sim.images[5][~inside])


def test_white_patch_absent_and_present():
    off = render(load_scene("mosaic", {"size": [64, 64]}))
    assert "white_region" not in off.meta and not np.any(off.truth["materials"] == MATERIAL_IDS["white"])
    on = render(load_scene("mosaic", {"size": [64, 64], "exposure": 30000.0,
                                      "white_patch": {"region": [10, 20, 16, 8]}}))
    assert on.meta["white_region"] == [10, 20, 16, 8]
    patch = on.images[:, 20:28, 10:26, :].astype(float)
    lw = on.true_lights[:, 2]
    assert_allclose(patch, np.broadcast_to((30000.0 * 0.9 * lw)[:, None, None, None], patch.shape), atol=0.51)
    assert (on.truth["materials"][20:28, 10:26] == MATERIAL_IDS["white"]).all()
    with pytest.raises(FormatError, match=r"white_patch.region \[60, 20, 16, 8\] is not inside the 64x64 image"):
        load_scene("mosaic", {"size": [64, 64], "white_patch": {"region": [60, 20, 16, 8]}})


# --- perspective camera ----------------------------------------------------------------------

def test_camera_absent_orthographic_present_ray_traced_sphere():
    sph = [{"cx": 150.0, "cy": 40.0, "r": 24.0}]
    base = {"size": [160, 200], "spheres": sph, "lights": {"dome": "flash-18"}}
    ortho = render(load_scene("mosaic", base))
    assert "focal_length_px" not in ortho.meta
    f = 300.0  # a short lens so the effect is large
    sim = render(load_scene("mosaic", {**base, "camera": {"focal_length_px": f}}))
    assert sim.meta["focal_length_px"] == f
    mask_o = ortho.truth["materials"] == MATERIAL_IDS["sphere"]
    mask_p = sim.truth["materials"] == MATERIAL_IDS["sphere"]
    # off-centre sphere: its image is an ellipse stretched radially by ~1 / cos(phi), phi the angle
    # of its centre off the axis; measured from the second moments of the sphere's pixels
    rows, cols = np.nonzero(mask_p)
    centre = np.array([(200 - 1) / 2, (160 - 1) / 2])
    radial = np.array([150.0, 40.0]) - centre
    phi = np.arctan(np.linalg.norm(radial) / f)
    radial /= np.linalg.norm(radial)
    pts = np.stack([cols, rows], axis=1) - np.array([cols.mean(), rows.mean()])
    along, across = np.std(pts @ radial), np.std(pts @ np.array([-radial[1], radial[0]]))
    assert along / across == pytest.approx(1 / np.cos(phi), abs=0.01)  # 1/cos(phi) = 1.022
    rows_o, cols_o = np.nonzero(mask_o)
    pts_o = np.stack([cols_o, rows_o], axis=1) - np.array([cols_o.mean(), rows_o.mean()])
    assert np.std(pts_o @ radial) / np.std(pts_o @ np.array([-radial[1], radial[0]])) == pytest.approx(1, abs=0.005)
    # mirror law with the per-pixel viewer: trace the ray of the highlight back to the sphere
    c3 = np.array([150.0 - centre[0], centre[1] - 40.0, 0.0])
    rr, cc = np.mgrid[:160, :200]
    errors = []
    inner = ndimage.binary_erosion(mask_p, iterations=2)  # off the rim, where the background shows
    for i, light in enumerate(sim.true_lights):
        v = np.where(inner, sim.images[i].mean(axis=-1), 0.0)
        wgt = np.where(v > 0.5 * v.max(), v, 0.0)
        hx, hy = (wgt * cc).sum() / wgt.sum(), (wgt * rr).sum() / wgt.sum()
        d = np.array([hx - centre[0], centre[1] - hy, -f])
        d /= np.linalg.norm(d)
        cam = np.array([0.0, 0.0, f])
        b = d @ (cam - c3)
        t = -b - np.sqrt(b * b - ((cam - c3) @ (cam - c3) - 24.0**2))
        n = (cam + t * d - c3) / 24.0
        est = 2 * (n @ -d) * n + d  # l = 2 (n . V) n - V with V = -d
        errors.append(np.degrees(np.arccos(np.clip(est @ light, -1, 1))))
    assert max(errors) < 2.0  # highlight centroid to ~0.3 px on a 24 px sphere
    with pytest.raises(FormatError, match=r"camera.focal_length_px = 50.0 must exceed 4 x the radius"):
        load_scene("mosaic", {**base, "camera": {"focal_length_px": 50.0}})
