"""``tessera lights`` end to end on simulated capture folders (no .lp needed)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import tifffile

from pipeline.io.capture import CaptureMeta
from pipeline.io.lp import read_lp
from pipeline.lights import angular_error
from pipeline.simulate import load_scene, render, write_simulation
from tests.pipeline import calib_scenes


@pytest.fixture(scope="module")
def dome_sim():
    return calib_scenes.dome_sphere()[0]


def _photos_only(sim, folder, *, keep_spheres=False):
    """A capture folder as a user brings it: photos, maybe a capture.json, no .lp."""
    write_simulation(sim, folder)
    (folder / "lights.lp").unlink()
    meta = json.loads((folder / "capture.json").read_text())
    if not keep_spheres:
        meta.pop("spheres", None)
    meta.pop("light_positions", None)
    (folder / "capture.json").write_text(json.dumps(meta))
    return folder


def test_lights_finds_sphere_and_writes_lp(tmp_path, run_cli, dome_sim):
    cap = _photos_only(dome_sim, tmp_path / "cap")
    out = tmp_path / "out" / "lights.lp"
    code, stdout, stderr = run_cli("lights", cap, "--out", out)
    assert code == 0, stderr
    assert "48 of 48 lights" in stdout
    lp = read_lp(out)
    assert lp.names == dome_sim.names
    err = angular_error(lp.lights, dome_sim.true_lights)
    assert np.median(err) <= 1.0  # sphere found automatically: the threshold
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["sphere_source"] == "found" and report["model"] == "orthographic"
    assert len(report["images"]) == 48
    assert all(0 < im["confidence"] <= 1 for im in report["images"])
    assert all(0 < im["uncertainty_deg"] < 5 for im in report["images"])
    assert report["sphere_search"]["candidates"][0]["lit"] == 48
    meta = CaptureMeta.model_validate_json((out.parent / "capture.json").read_text())
    assert len(meta.spheres) == 1
    np.testing.assert_allclose([meta.spheres[0].cx, meta.spheres[0].cy, meta.spheres[0].r], [90, 128, 70], atol=0.3)
    assert meta.source == "dome:broncolor-48"  # the capture's own fields are kept


def test_sphere_option_forms():
    from pathlib import Path

    from workers.cli.lights import _split_args

    # click gives the first number to --sphere and the other two to the positionals, in order
    assert _split_args(["cap", "128", "70", "30", "20"], ["90", "10"]) == (Path("cap"), [(90, 128, 70), (10, 30, 20)])
    assert _split_args(["cap"], ["90 128 70", "1,2,3"]) == (Path("cap"), [(90, 128, 70), (1, 2, 3)])


def test_lights_sphere_option(tmp_path, run_cli, dome_sim):
    cap = _photos_only(dome_sim, tmp_path / "cap")
    out = tmp_path / "lights.lp"
    code, stdout, stderr = run_cli("lights", cap, "--out", out, "--sphere", "90", "128", "70")
    assert code == 0, stderr
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["sphere_source"] == "given"
    # a hint is refined at the rim (within 0.3 px of the truth), not used as given
    np.testing.assert_allclose([report["spheres"][0][k] for k in ("cx", "cy", "r")], [90, 128, 70], atol=0.3)
    assert report["spheres"][0]["rim_points"] > 0
    err = angular_error(read_lp(out).lights, dome_sim.true_lights)
    assert np.median(err) <= 0.5 and err.max() <= 2.0  # sphere given: the thresholds


def test_bad_sphere_option_refused(tmp_path, run_cli, dome_sim):
    cap = _photos_only(dome_sim, tmp_path / "cap")
    code, _, stderr = run_cli("lights", cap, "--out", tmp_path / "l.lp", "--sphere", "90", "abc")
    assert code == 2
    assert "--sphere 90: give three numbers 'CX CY R' in pixels" in stderr
    assert not (tmp_path / "l.lp").exists()


def test_no_sphere_refused_naming_the_folder(tmp_path, run_cli):
    sim = render(load_scene("mosaic", {"size": [96, 96]}))
    cap = _photos_only(sim, tmp_path / "plain")
    out = tmp_path / "out" / "lights.lp"
    code, stdout, stderr = run_cli("lights", cap, "--out", out)
    assert code == 2
    assert f"tessera: error: {cap}: no sphere found" in stderr and "--sphere CX CY R" in stderr
    assert "Traceback" not in stderr
    assert not out.exists() and not (out.parent / "capture.json").exists()


def test_unlit_image_refused_or_skipped(tmp_path, run_cli, dome_sim):
    cap = _photos_only(dome_sim, tmp_path / "cap", keep_spheres=True)
    med = np.median(dome_sim.images, axis=0).astype(np.uint16)
    name = dome_sim.names[7]
    tifffile.imwrite(cap / name, med)  # the flash did not fire: no highlight anywhere
    out = tmp_path / "lights.lp"
    code, _, stderr = run_cli("lights", cap, "--out", out)
    assert code == 2
    assert f"no highlight found on the sphere at (90, 128) in {name}" in stderr and "--skip-unlit" in stderr
    assert not out.exists()
    code, _, stderr = run_cli("lights", cap, "--out", out, "--skip-unlit")
    assert code == 0, stderr
    assert f"left out (no highlight): {name}" in stderr
    lp = read_lp(out)
    assert len(lp.names) == 47 and name not in lp.names


def test_near_lights_positions_written(tmp_path, run_cli):
    sim = calib_scenes.freehand()[0]
    cap = _photos_only(sim, tmp_path / "cap", keep_spheres=True)
    out = cap / "lights.lp"  # into the capture folder: it becomes a complete capture set
    code, stdout, stderr = run_cli("lights", cap, "--out", out)
    assert code == 0, stderr
    assert "near lights: median distance" in stdout
    from pipeline.io.capture import open_capture

    meta = open_capture(cap).meta
    assert meta.source == "free-hand" and meta.focal_length_px is None
    pos = np.asarray(meta.light_positions)
    true = sim.truth["light_positions"]
    rel = np.linalg.norm(pos - true, axis=1) / np.linalg.norm(true, axis=1)
    assert rel.max() <= 0.02  # the threshold
    # the .lp holds the direction from the image centre to each light
    np.testing.assert_allclose(read_lp(out).lights, pos / np.linalg.norm(pos, axis=1, keepdims=True), atol=1e-9)


def test_sphere_free_with_anchors(tmp_path, run_cli, dome_sim):
    cap = _photos_only(dome_sim, tmp_path / "cap")
    known = tmp_path / "known.lp"
    t = dome_sim.true_lights
    known.write_text(f"2\n{dome_sim.names[0]} {t[0][0]} {t[0][1]} {t[0][2]}\n"
                     f"{dome_sim.names[20]} {t[20][0]} {t[20][1]} {t[20][2]}\n")
    out = tmp_path / "free.lp"
    code, stdout, stderr = run_cli("lights", cap, "--out", out, "--sphere-free", "--anchors", known,
                                   "--region", "170", "0", "150", "256")  # the mosaic right of the sphere
    assert code == 0, stderr
    assert "azimuth from anchors" in stdout and "same intensity" in stdout
    err = angular_error(read_lp(out).lights, t)
    assert np.median(err) <= 1.0  # measured ~0.2 deg; 1 deg leaves room for the smaller region


def test_sphere_free_far_lights_without_anchors_refused(tmp_path, run_cli, dome_sim):
    cap = _photos_only(dome_sim, tmp_path / "cap")
    code, _, stderr = run_cli("lights", cap, "--out", tmp_path / "free.lp", "--sphere-free", "--region", "170", "0", "150", "256")
    assert code == 2
    assert f"{cap}: cannot fix the azimuths" in stderr and "far lights" in stderr
    assert not (tmp_path / "free.lp").exists()


def test_real_icon_without_sphere_refused(tmp_path, run_cli, shared_data):
    """The real hand-held icon capture has no sphere in frame: refused, naming the folder."""
    cap = shared_data / "icon-handheld"
    out = tmp_path / "icon.lp"
    code, _, stderr = run_cli("lights", cap, "--out", out)
    assert code == 2
    assert f"{cap}: no sphere found" in stderr
    assert not out.exists()


def test_exif_focal_length(tmp_path):
    from PIL import Image

    from workers.lights.run import exif_focal_length

    exif = Image.Exif()
    exif[41989] = 50  # FocalLengthIn35mmFilm: 50 mm on a 36 mm frame
    Image.fromarray(np.zeros((30, 60, 3), np.uint8)).save(tmp_path / "a.jpg", exif=exif)
    assert exif_focal_length(tmp_path / "a.jpg", (30, 60)) == pytest.approx(50 * 60 / 36)
    Image.fromarray(np.zeros((30, 60, 3), np.uint8)).save(tmp_path / "b.jpg")
    assert exif_focal_length(tmp_path / "b.jpg", (30, 60)) is None


def test_bad_lens_file_refused(tmp_path, run_cli, dome_sim):
    cap = _photos_only(dome_sim, tmp_path / "cap")
    lens = tmp_path / "cam.json"
    lens.write_text(json.dumps({"fx": 100.0}))
    code, _, stderr = run_cli("lights", cap, "--out", tmp_path / "l.lp", "--lens", lens)
    assert code == 2
    assert f"--lens {lens}: missing fy, cx, cy" in stderr


def test_saturated_sphere_refused_naming_the_image(tmp_path, run_cli, dome_sim):
    cap = _photos_only(dome_sim, tmp_path / "cap", keep_spheres=True)
    name = dome_sim.names[12]
    img = tifffile.imread(cap / name)
    yy, xx = np.mgrid[: img.shape[0], : img.shape[1]]
    img[(xx - 90) ** 2 + (yy - 128) ** 2 <= 65**2] = 65535  # the sphere blown out in this image
    tifffile.imwrite(cap / name, img)
    out = tmp_path / "lights.lp"
    code, _, stderr = run_cli("lights", cap, "--out", out)
    assert code == 2
    assert f"{name}: the sphere at (90, 128) is saturated over 100% of its disc; lower the exposure" in stderr
    assert not out.exists()


def _perspective_capture(folder, lights, *, f=500.0, shape=(320, 400), centre=(120.0, -60.0, -500.0), radius=60.0):
    """A black glossy sphere seen by a pinhole camera (the simulator is orthographic).

    Ray-traced at 3 x 3 samples per pixel: camera at the origin looking down -z, principal point
    at the image centre; the sphere Lambertian 0.02 plus a Blinn lobe exponent 3000, over a grey
    matte plane. Only what the perspective test needs.
    """
    from pipeline.io.capture import write_capture

    h, w = shape
    ss = 3
    off = (np.arange(ss) + 0.5) / ss - 0.5
    cols = (np.arange(w)[:, None] + off[None, :]).ravel()
    rows = (np.arange(h)[:, None] + off[None, :]).ravel()
    xx, yy = np.meshgrid(cols - (w - 1) / 2, (h - 1) / 2 - rows)
    d = np.stack([xx, yy, -np.full_like(xx, f)], axis=-1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    c = np.asarray(centre)
    b = d @ c
    disc = b * b - (c @ c - radius**2)
    hit = disc > 0
    t = b - np.sqrt(np.where(hit, disc, 0))
    n = (t[..., None] * d - c) / radius
    v = -d
    images = []
    for l in lights:
        hv = l + v
        hv /= np.linalg.norm(hv, axis=-1, keepdims=True)
        ndh = np.clip(np.sum(n * hv, axis=-1), 0, 1)
        sphere = 0.02 * np.clip(n @ l, 0, None) + 1.0 * ndh**3000
        value = np.where(hit, sphere, 0.5 * l[2])
        value = value.reshape(h, ss, w, ss).mean(axis=(1, 3))
        images.append(np.repeat((np.clip(value, 0, 1) * 60000).astype(np.uint16)[..., None], 3, axis=2))
    write_capture(folder, images, lights)
    (folder / "lights.lp").unlink()
    return folder


def test_perspective_with_focal_length(tmp_path, run_cli):
    rng = np.random.default_rng(3)
    az, el = rng.uniform(0, 2 * np.pi, 12), np.radians(rng.uniform(25, 80, 12))
    lights = np.column_stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    cap = _perspective_capture(tmp_path / "cap", lights)
    errs = {}
    for label, extra in (("perspective", ["--focal-length", "500"]), ("orthographic", [])):
        out = tmp_path / label / "lights.lp"
        code, _, stderr = run_cli("lights", cap, "--out", out, *extra)
        assert code == 0, stderr
        errs[label] = angular_error(read_lp(out).lights, lights)
    for label, e in errs.items():  # after the runs: run_cli takes what is printed before it returns
        print(f"{label}: median {np.median(e):.2f} deg, max {e.max():.2f} deg")
    # the sphere found automatically, its outline an ellipse (15 deg off-axis): 1 deg median as
    # the found-sphere threshold; the orthographic model is clearly worse on the same images
    assert np.median(errs["perspective"]) <= 1.0
    assert np.median(errs["orthographic"]) > 2 * np.median(errs["perspective"])
    report = json.loads((tmp_path / "perspective" / "lights.json").read_text())
    assert report["model"] == "perspective" and report["focal_length_source"] == "option"


def test_large_images_detect_on_a_decimated_median(tmp_path, run_cli, dome_sim, monkeypatch):
    """Big images: the sphere is found on a subsampled median, refined at full resolution."""
    import workers.lights.source

    monkeypatch.setattr(workers.lights.source, "DETECT_PIXELS", 10_000)  # 256 x 320 -> every 3rd pixel
    cap = _photos_only(dome_sim, tmp_path / "cap")
    out = tmp_path / "lights.lp"
    code, _, stderr = run_cli("lights", cap, "--out", out)
    assert code == 0, stderr
    sphere = json.loads(out.with_suffix(".json").read_text())["spheres"][0]
    np.testing.assert_allclose([sphere["cx"], sphere["cy"], sphere["r"]], [90, 128, 70], atol=0.3)
    assert np.median(angular_error(read_lp(out).lights, dome_sim.true_lights)) <= 1.0


def _discs_capture(folder, spheres, *, seed=3, **extra):
    """Round tesserae with near-black ones, 18 lights, clipped highlights; photos without a .lp."""
    sim = render(calib_scenes.discs_scene(seed, spheres=spheres, **extra))
    return sim, _photos_only(sim, folder)


def test_verbose_shows_the_candidates_and_why(tmp_path, run_cli):
    sim, cap = _discs_capture(tmp_path / "cap", None)
    out = tmp_path / "lights.lp"
    code, stdout, stderr = run_cli("lights", cap, "--out", out, "--verbose")
    assert code == 0, stderr
    lines = stdout.splitlines()
    assert lines[0].startswith("sphere search: sphere (") and "a compact highlight in 18 of 18 images" in lines[0]
    candidates = [ln for ln in lines if ln.startswith("  candidate (")]
    assert len(candidates) >= 3 and "evidence 1.00" in candidates[0]
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["sphere_search"]["why"] == lines[0].removeprefix("sphere search: ")
    assert len(report["sphere_search"]["candidates"]) == len(candidates)
    err = angular_error(read_lp(out).lights, sim.true_lights)
    assert np.median(err) <= 0.5 and err.max() <= 1.5


def test_jpeg_capture_calibrated_in_linear_values(tmp_path, run_cli):
    sim, cap = _discs_capture(tmp_path / "cap", None, format="jpeg", bit_depth=8, encoding="srgb")
    out = tmp_path / "lights.lp"
    code, stdout, stderr = run_cli("lights", cap, "--out", out)
    assert code == 0, stderr
    err = angular_error(read_lp(out).lights, sim.true_lights)
    report = json.loads(out.with_suffix(".json").read_text())
    unc = np.array([im["uncertainty_deg"] for im in report["images"]])
    assert np.median(err) <= 0.5 and err.max() <= 1.5
    assert np.mean(err <= unc) >= 0.9


def test_no_sphere_among_tesserae_one_line(tmp_path, run_cli):
    _, cap = _discs_capture(tmp_path / "cap", [])
    code, _, stderr = run_cli("lights", cap, "--out", tmp_path / "l.lp")
    assert code == 2
    (line,) = stderr.strip().splitlines()
    assert line.startswith(f"tessera: error: {cap}: no sphere found: none of the ")
    assert line.endswith("give it with --sphere CX CY R, or estimate the lights without a sphere with --sphere-free")
    assert not (tmp_path / "l.lp").exists()


def test_several_equally_likely_spheres_one_line(tmp_path, run_cli):
    _, cap = _discs_capture(tmp_path / "cap", [{"cx": 40.0, "cy": 40.0, "r": 30.0}, {"cx": 118.0, "cy": 118.0, "r": 30.0}])
    code, _, stderr = run_cli("lights", cap, "--out", tmp_path / "l.lp", "--count", "1")
    assert code == 2
    (line,) = stderr.strip().splitlines()
    assert line == (f"tessera: error: {cap}: several equally likely spheres for --count 1: (40, 40) r=30, "
                    "(118, 118) r=30 carry highlights alike; give the one(s) to use with --sphere CX CY R")


def test_max_uncertainty_leaves_the_unsure_out(tmp_path, run_cli, dome_sim):
    cap = _photos_only(dome_sim, tmp_path / "cap")
    out = tmp_path / "all" / "lights.lp"
    assert run_cli("lights", cap, "--out", out)[0] == 0
    unc = np.array([im["uncertainty_deg"] for im in json.loads(out.with_suffix(".json").read_text())["images"]])
    limit = float(np.median(unc))
    out2 = tmp_path / "some" / "lights.lp"
    code, _, stderr = run_cli("lights", cap, "--out", out2, "--max-uncertainty", str(limit))
    assert code == 0, stderr
    kept = read_lp(out2).names
    assert kept == [n for n, u in zip(dome_sim.names, unc) if u <= limit] and 0 < len(kept) < len(unc)
    assert "left out (uncertainty over" in stderr


def test_jpeg_artefacts_on_a_dark_tessera_are_no_highlights(tmp_path):
    """The bench's JPEG set (seed 302, sphere r = 40 at (409, 294), 512^2): a near-black tessera
    r = 24 px at (438, 343) carried 'highlights' in 26 of 48 images (compression artefacts), loosely
    consistent with the known lights, and was taken for a second sphere."""
    from pipeline.lights import search_spheres
    from workers.bench.lights import FORMATS, mosaic_scene
    from workers.lights.source import clip_level, detection_stack, open_images

    sim = render(mosaic_scene(302, 40.0, fmt=FORMATS["JPEG"]))
    write_simulation(sim, tmp_path / "cap")
    src = open_images(tmp_path / "cap")
    stack, _ = detection_stack(src)
    found = search_spheres(stack, known_lights=src.lights, saturation=clip_level(stack[..., None]))
    assert [(round(s.cx), round(s.cy), round(s.r)) for s in found.spheres] == [(409, 294, 40)]
    tessera = [e for e in found.candidates if abs(e.disc.cx - 438) < 3 and abs(e.disc.cy - 343) < 3]
    assert tessera and tessera[0].score < 0.2


def test_a_16_bit_tiff_capture_without_encoding_is_srgb_in_every_path(tmp_path, monkeypatch, dome_sim):
    """One rule: a 16-bit TIFF that does not say its encoding is sRGB (as documented), for the fit's
    reader, the ingest and the sphere-free light estimate alike (all read CaptureSet.encoding)."""
    import workers.lights.run as wl
    from pipeline.io.capture import open_capture
    from pipeline.luminance import linear_to_srgb
    from workers.capture.ingest import identity_of
    from workers.fit.input import open_input
    from workers.lights.source import open_images

    cap = _photos_only(dome_sim, tmp_path / "cap")
    meta = json.loads((cap / "capture.json").read_text())
    meta.pop("encoding", None)
    (cap / "capture.json").write_text(json.dumps(meta))
    for name in dome_sim.names:
        img = tifffile.imread(cap / name)
        lin = img.astype(np.float64) / np.iinfo(img.dtype).max  # the simulation is linear: encode it as sRGB
        tifffile.imwrite(cap / name, np.round(linear_to_srgb(lin) * 65535).astype(np.uint16))
    assert open_capture(cap, decode=False, require_lights=False).encoding == "srgb"
    assert open_images(cap).encoding == "srgb"
    t = dome_sim.true_lights
    lp = cap / "lights.lp"
    lp.write_text(f"{len(t)}\n" + "".join(f"{n} {x} {y} {z}\n" for n, (x, y, z) in zip(dome_sim.names, t)))
    assert open_input(cap).encoding == "srgb"
    assert identity_of(open_capture(cap), cap, {})["encoding"] == "srgb"  # what an ingest records
    lp.unlink()
    decoded = []
    real = wl.srgb_to_linear
    monkeypatch.setattr(wl, "srgb_to_linear", lambda x: decoded.append(np.shape(x)) or real(x))
    known = tmp_path / "known.lp"
    t = dome_sim.true_lights
    known.write_text(f"2\n{dome_sim.names[0]} {t[0][0]} {t[0][1]} {t[0][2]}\n"
                     f"{dome_sim.names[20]} {t[20][0]} {t[20][1]} {t[20][2]}\n")
    out, _ = wl.run_sphere_free(cap, tmp_path / "free.lp", anchors_lp=known, region=(170, 0, 150, 256))
    assert decoded and len(decoded[0]) == 4  # the stack was decoded from sRGB to linear
    assert np.median(angular_error(read_lp(out).lights, t)) <= 1.0
