"""Light calibration from black spheres (pipeline/lights/) on the simulator's scenes.

Each test renders only the effect it isolates (noise where the accuracy thresholds are checked,
saturation for the clipped highlight, near lights for triangulation).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from numpy.testing import assert_allclose

from pipeline import lights as L
from pipeline.errors import CalibrationError, ParameterError
from pipeline.simulate import load_scene, render

from . import calib_scenes


@pytest.fixture(scope="module")
def dome():
    """The dome-sphere preset (48 LEDs, sphere r = 70 px at (90, 128)) with sensor noise."""
    return calib_scenes.dome_sphere()


@pytest.fixture(scope="module")
def freehand():
    """Free hand, 40 near lights at 1250 px (+-10%), two spheres r = 40 px, with noise."""
    return calib_scenes.freehand()


def test_sphere_given_dome_accuracy(dome):
    sim, med = dome
    res = L.sphere_directions(sim.images, L.Sphere(90.0, 128.0, 70.0), median=med)
    err = L.angular_error(res.directions, sim.true_lights)
    print(f"sphere given: median {np.median(err):.3f} deg, max {err.max():.3f} deg")
    # the thresholds: median <= 0.5 deg, max <= 2 deg
    assert np.median(err) <= 0.5
    assert err.max() <= 2.0
    assert res.found.all()
    assert np.all((res.confidence > 0) & (res.confidence <= 1))


def test_sphere_found_dome_accuracy(dome):
    sim, med = dome
    (sphere,) = L.find_spheres(sim.images, median=med)
    # the rim fit: 0.3 px keeps the direction error of a centre/radius error under ~0.5 deg at r=70
    assert_allclose([sphere.cx, sphere.cy, sphere.r], [90.0, 128.0, 70.0], atol=0.3)
    res = L.sphere_directions(sim.images, sphere, median=med)
    err = L.angular_error(res.directions, sim.true_lights)
    print(f"sphere found: median {np.median(err):.3f} deg, max {err.max():.3f} deg")
    assert np.median(err) <= 1.0  # the threshold with the sphere found automatically


def test_find_two_spheres_sorted(freehand):
    sim, med = freehand
    spheres = L.find_spheres(sim.images, median=med, count=2)
    # 0.2 px: sub-pixel rim refinement on a textured surround (measured ~0.05 px)
    assert_allclose([[s.cx, s.cy, s.r] for s in spheres], [[60, 60, 40], [323, 195, 40]], atol=0.2)


def test_no_sphere_refused():
    sim = render(load_scene("mosaic", {"size": [96, 96]}))
    with pytest.raises(CalibrationError, match=r"no sphere found: .* --sphere CX CY R, or .* --sphere-free"):
        L.find_spheres(sim.images)


def test_fewer_spheres_than_asked_refused(dome):
    sim, med = dome
    with pytest.raises(CalibrationError, match=r"no sphere found for 1 of the 2 spheres"):
        L.find_spheres(sim.images, median=med, count=2)


def test_unlit_image_named_or_skipped(dome):
    sim, med = dome
    images = sim.images.copy()
    images[5] = med.astype(images.dtype)  # no highlight anywhere: as if the flash did not fire
    names = [f"img{i:02d}.tif" for i in range(len(images))]
    sphere = L.Sphere(90.0, 128.0, 70.0)
    with pytest.raises(CalibrationError, match=r"no highlight found on the sphere at \(90, 128\) in img05\.tif.*--skip-unlit"):
        L.sphere_directions(images, sphere, median=med, names=names)
    res = L.sphere_directions(images, sphere, median=med, names=names, skip_unlit=True)
    assert not res.found[5] and res.found.sum() == len(images) - 1
    assert res.confidence[5] == 0
    assert any("img05.tif" in w for w in res.warnings)
    err = L.angular_error(res.directions[res.found], sim.true_lights[res.found])
    assert np.median(err) <= 0.5


def test_saturated_sphere_refused(dome):
    sim, _ = dome
    img = sim.images[0].copy()
    yy, xx = np.mgrid[: img.shape[0], : img.shape[1]]
    img[(xx - 90) ** 2 + (yy - 128) ** 2 <= 60**2] = 65535
    with pytest.raises(CalibrationError, match=r"img\.tif: the sphere at \(90, 128\) is saturated over 100% .*lower the exposure"):
        L.find_highlight(img, L.Sphere(90.0, 128.0, 70.0), name="img.tif")


def test_clipped_highlight_localisers():
    """Overexposed set: every highlight is clipped. The normal-space centroid ("mirror", the default
    for clipped highlights) gives the light to a tenth of a degree; the image centroid of the plateau
    is pulled towards the sphere's centre by the foreshortening (measured 0.23 deg median)."""
    sim = render(load_scene("dome-sphere", {"effects": {"saturation": {"overexpose": 4.0}}}))
    med = np.median(sim.images, axis=0)
    errs = {}
    for method in ("auto", "mirror", "falloff", "plateau"):
        res = L.sphere_directions(sim.images, L.Sphere(90.0, 128.0, 70.0), median=med, method=method)
        assert all(h.saturated for h in res.highlights)
        errs[method] = L.angular_error(res.directions, sim.true_lights)
        print(f"{method}: median {np.median(errs[method]):.3f} max {errs[method].max():.3f} deg")
    assert_allclose(errs["auto"], errs["mirror"])
    assert np.median(errs["mirror"]) <= 0.1 and errs["mirror"].max() <= 0.2
    assert np.median(errs["falloff"]) <= 0.1
    assert np.median(errs["plateau"]) > 2 * np.median(errs["mirror"])


def test_second_reflection_ignored(dome):
    sim, med = dome
    i = 20
    img = sim.images[i].astype(np.float64)
    hl = L.find_highlight(sim.images[i], L.Sphere(90.0, 128.0, 70.0), background=med)
    # a weaker second reflection elsewhere on the sphere: 75% of the peak, narrower (less energy)
    yy, xx = np.mgrid[: img.shape[0], : img.shape[1]]
    bx, by = 90.0 - (hl.x - 90.0) * 0.8, 128.0 - (hl.y - 128.0) * 0.8 + 10
    peak = img[int(round(hl.y)), int(round(hl.x))] - med[int(round(hl.y)), int(round(hl.x))].mean()
    img2 = img + 0.75 * peak * np.exp(-((xx - bx) ** 2 + (yy - by) ** 2) / (2 * 0.8**2))[..., None]
    hl2 = L.find_highlight(np.clip(img2, 0, 65535).astype(np.uint16), L.Sphere(90.0, 128.0, 70.0), background=med)
    assert np.hypot(hl2.x - hl.x, hl2.y - hl.y) < 0.05  # unchanged: the stronger blob is chosen
    assert hl2.second_ratio > 0.05 and hl2.confidence < hl.confidence


def test_reflect_matches_thesis_formula():
    n = L.unit(np.array([0.3, -0.2, 0.9]))
    l = L.reflect(n, L.VIEWER)
    assert_allclose(l, 2 * n[2] * n - np.array([0, 0, 1.0]), atol=1e-12)
    # and the highlight position of a light maps back to it (orthographic, y up, rows down)
    sphere = L.Sphere(100.0, 80.0, 50.0)
    hx, hy = sphere.cx + 50.0 * n[0], sphere.cy - 50.0 * n[1]
    n2, v = L.highlight_normal(hx, hy, sphere)
    assert_allclose(L.reflect(n2, v), l, atol=1e-12)


def _perspective_highlight(light, centre, f, shape):
    """Pixel of the mirror point of a distant light on a unit sphere at ``centre`` (camera frame)."""
    h, w = shape
    n = L.unit(light + L.unit(-centre))
    for _ in range(200):
        p = centre + n
        n = L.unit(light + L.unit(-p))
    p = centre + n
    return (w - 1) / 2 + f * p[0] / -p[2], (h - 1) / 2 - f * p[1] / -p[2]


def _perspective_silhouette(centre, f, shape):
    """The sphere's image as a circle fitted to its projected silhouette."""
    h, w = shape
    d = np.linalg.norm(centre)
    axis = centre / d
    a = np.cross(axis, [1.0, 0, 0]); a /= np.linalg.norm(a)
    b = np.cross(axis, a)
    ang = np.arcsin(1.0 / d)
    pts = []
    for t in np.linspace(0, 2 * np.pi, 360, endpoint=False):
        ray = np.cos(ang) * axis + np.sin(ang) * (np.cos(t) * a + np.sin(t) * b)
        pts.append(((w - 1) / 2 + f * ray[0] / -ray[2], (h - 1) / 2 - f * ray[1] / -ray[2]))
    pts = np.array(pts)
    (ex, ey), (ea, eb), ang = cv2.fitEllipse(pts.astype(np.float32))
    return L.fit_circle_algebraic(pts[:, 0], pts[:, 1]), (ex, ey, ea / 2, eb / 2, ang)


def test_perspective_model_inverts_projection():
    shape, f = (2000, 3000), 2500.0
    centre = np.array([9.0, -5.0, -30.0])  # off-axis, 30 radii away: a wide-angle view
    (cx, cy, r), ellipse = _perspective_silhouette(centre, f, shape)
    sphere = L.Sphere(cx, cy, r, ellipse=ellipse)
    lights = L.unit(np.array([[0.5, 0.3, 0.8], [-0.6, 0.1, 0.5], [0.0, -0.7, 0.7], [0.1, 0.1, 1.0]]))
    persp, ortho = [], []
    for l in lights:
        hx, hy = _perspective_highlight(l, centre, f, shape)
        n, v = L.highlight_normal(hx, hy, sphere, focal_length=f, image_shape=shape)
        persp.append(L.reflect(n, v))
        n, v = L.highlight_normal(hx, hy, sphere)
        ortho.append(L.reflect(n, v))
    e_p, e_o = L.angular_error(np.array(persp), lights), L.angular_error(np.array(ortho), lights)
    print(f"perspective {e_p.max():.3f} deg, orthographic {e_o.max():.3f} deg")
    # the ellipse from cv2 (float32 points) is exact to ~1e-3 px: 0.05 deg is its rounding
    assert e_p.max() < 0.05
    assert e_o.max() > 5 * e_p.max()  # the orthographic model is clearly wrong off-axis


def test_triangulate_exact_and_parallel_refused():
    p = np.array([[100.0, -50.0, 1200.0], [-300.0, 200.0, 900.0]])
    o = np.array([[[10.0, 0, 0]] * 2, [[-200.0, 50, 0]] * 2, [[0, 300.0, 10]] * 2])
    d = L.unit(p[None] - o)
    pos, res = L.triangulate(o, d)
    assert_allclose(pos, p, atol=1e-6)
    assert np.all(res < 1e-6)
    with pytest.raises(CalibrationError, match=r"light 0: cannot triangulate .*nearly parallel"):
        L.triangulate(o[:2], np.repeat(d[:1], 2, axis=0))


def test_near_lights_within_2_percent(freehand):
    sim, med = freehand
    h, w = sim.images.shape[1:3]
    true = sim.truth["light_positions"]
    dist = np.linalg.norm(true, axis=1)
    p90 = np.percentile(sim.images, 90, axis=0)
    for label, spheres in (("given", [L.Sphere(60.0, 60.0, 40.0), L.Sphere(323.0, 195.0, 40.0)]),
                           ("found", L.find_spheres(sim.images, median=med, count=2, rim_image=p90))):
        measured = [L.sphere_directions(sim.images, s, median=med) for s in spheres]
        pos, resid = L.near_lights(measured, (h, w))
        rel = np.linalg.norm(pos - true, axis=1) / dist
        print(f"near lights, spheres {label}: position error median {100 * np.median(rel):.2f}% "
              f"max {100 * rel.max():.2f}% of the distance")
        assert rel.max() <= 0.02  # the threshold
        assert np.all(np.isfinite(resid))


def test_position_from_one_sphere_and_distance(freehand):
    sim, med = freehand
    h, w = sim.images.shape[1:3]
    sphere = L.Sphere(60.0, 60.0, 40.0)
    m = L.sphere_directions(sim.images, sphere, median=med)
    true = sim.truth["light_positions"]
    o = L.highlight_points(sphere, m.normals, (h, w))
    pos = L.position_from_distance(m, np.linalg.norm(true - o, axis=1), (h, w))
    rel = np.linalg.norm(pos - true, axis=1) / np.linalg.norm(true, axis=1)
    assert rel.max() <= 0.02
    with pytest.raises(ParameterError, match=r"sphere_distance=-1.0: must be a positive number of pixels"):
        L.position_from_distance(m, -1.0, (h, w))


def test_near_light_field_blocks_match_whole():
    p = np.array([[300.0, -100.0, 1250.0], [-500.0, 400.0, 900.0]])
    shape = (37, 53)
    whole = L.near_light_field(p, shape, vignetting_focal=80.0)
    # uneven blocks cover the image: each equals the whole's slice
    for rows in (slice(0, 10), slice(10, 37)):
        for cols in (slice(0, 7), slice(7, 40), slice(40, 53)):
            blk = L.near_light_field(p, shape, rows, cols, vignetting_focal=80.0)
            assert_allclose(blk.directions, whole.directions[:, rows, cols], atol=1e-7)
            assert_allclose(blk.falloff, whole.falloff[:, rows, cols], rtol=1e-6)
    # at the image centre (pixel (18, 26)) the direction is normalize(P) and the falloff 1
    assert_allclose(whole.directions[:, 18, 26], L.unit(p), atol=1e-6)
    assert_allclose(whole.falloff[:, 18, 26], 1.0, rtol=1e-6)
    # a pixel towards light 0 (right of the centre) is nearer to it: brighter than the centre
    plain = L.near_light_field(p, shape)
    assert plain.falloff[0, 18, 52] > 1.0 > plain.falloff[0, 18, 0]
    assert_allclose(whole.falloff / plain.falloff, np.broadcast_to(L.vignetting(shape, 80.0), plain.falloff.shape), rtol=1e-5)
    assert np.all(np.isfinite(whole.directions)) and np.all(whole.falloff > 0)
    with pytest.raises(ParameterError, match=r"positions\[1\] .* must be above the surface"):
        L.near_light_field(np.array([[0, 0, 10.0], [0, 0, -5.0]]), shape)


def test_near_light_field_predicts_simulated_flat_white():
    """A flat white surface under near lights: image / centre = l_z * falloff, as the field says."""
    from pipeline.simulate.scene import scene_from_dict

    scene = scene_from_dict({"size": [48, 80], "surface": {"kind": "flat", "material": "white"},
                             "lights": {"kind": "free-hand", "count": 6, "elevation_deg": [30.0, 60.0]},
                             "exposure": 30000.0, "effects": {"near_lights": {"distance": 150.0}}})
    sim = render(scene)
    h, w = sim.images.shape[1:3]
    f = L.near_light_field(sim.truth["light_positions"], (h, w))
    lit = sim.images.astype(np.float64).mean(axis=3)
    predicted = f.directions[..., 2] * f.falloff
    rc = ((h - 1) // 2, (w - 1) // 2)
    ratio_obs = lit / lit[:, rc[0], rc[1]][:, None, None]
    ratio_pred = predicted / predicted[:, rc[0], rc[1]][:, None, None]
    # the image centre of an even-sized image is between pixels; the pixel (23, 39) is half a pixel
    # off it, which the ratio to that pixel absorbs; 16-bit rounding of ~30000 DN: 1e-4 relative
    assert_allclose(ratio_obs, ratio_pred, rtol=2e-3)
    assert ratio_pred.max() / ratio_pred.min() > 1.3  # the falloff is strong at 150 px: a real check
