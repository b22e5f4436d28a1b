"""IIIF export: Image API 3.0 level-0 tiles per layer, Presentation 3 manifest with a Choice, erti.json."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import zarr
from numpy.testing import assert_allclose

from pipeline.errors import FormatError, ParameterError
from pipeline.io.export_common import decode_image
from pipeline.io.export_iiif import DEFAULT_BASE_URL, export_iiif, validate_iiif
from pipeline.io.export_tiles import scale_factors, tile_regions
from pipeline.io.result import open_result
from tests.pipeline.io.export_helpers import simulated_result

TILE = 64  # small tiles so the 97 x 131 result has three scale factors and ragged edge tiles


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    path, materials = simulated_result(tmp_path_factory.mktemp("sim") / "mosaic.zarr")
    return open_result(path)


@pytest.fixture(scope="module")
def exported(result, tmp_path_factory):
    return export_iiif(result, tmp_path_factory.mktemp("iiif") / "out", tile_size=TILE)


def _mosaic(folder, layer, info, s):
    """Reassemble one scale factor of a layer from its tiles."""
    w, h = math.ceil(info["width"] / s), math.ceil(info["height"] / s)
    ext = (info.get("preferredFormats") or ["jpg"])[0]
    out = None
    for x, y, rw, rh, ws, hs in tile_regions(info["width"], info["height"], TILE, s):
        tile = decode_image(folder / "iiif" / layer / f"{x},{y},{rw},{rh}" / f"{ws},{hs}" / "0" / f"default.{ext}")
        assert tile.shape[:2] == (hs, ws)  # IIIF sizes: ceil(region / s), odd sizes rounded up
        if out is None:
            out = np.zeros((h, w) + tile.shape[2:], np.uint8)
        out[y // s : y // s + hs, x // s : x // s + ws] = tile
    return out


def test_export_of_a_simulated_result_validates(exported):
    assert validate_iiif(exported) == []
    erti = json.loads((exported / "erti.json").read_text())
    for layer in ("colour", "normals", "g2", "g3", "mean", "classes", "coeff_0", "coeff_1"):
        info = json.loads((exported / "iiif" / layer / "info.json").read_text())
        assert info["@context"] == "http://iiif.io/api/image/3/context.json"
        assert info["type"] == "ImageService3" and info["profile"] == "level0"
        assert (info["width"], info["height"]) == (131, 97)
        assert info["tiles"] == [{"width": TILE, "height": TILE, "scaleFactors": [1, 2, 4]}]
        # one tile covers the level at s = 4 (33 x 25): listed in sizes, served at full/w,h
        assert {"width": 33, "height": 25} in info["sizes"]
        ext = erti["layers"][layer]["format"]
        assert (exported / "iiif" / layer / "full" / "33,25" / "0" / f"default.{ext}").is_file()


def test_validator_finds_a_missing_tile(exported, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(exported, copy)
    victim = copy / "iiif" / "g2" / "128,64,3,33" / "3,33" / "0" / "default.png"
    assert victim.is_file()  # the ragged corner tile at s = 1 (131 = 2 * 64 + 3, 97 = 64 + 33)
    victim.unlink()
    problems = validate_iiif(copy)
    assert len(problems) == 1 and "128,64,3,33" in problems[0]


def test_every_layer_is_level0_jpg_with_png_as_extra_format_where_values_matter(exported):
    for layer in ("colour", "normals", "g2", "g3", "mean", "classes", "coeff_0", "coeff_1"):
        folder = exported / "iiif" / layer
        info = json.loads((folder / "info.json").read_text())
        assert info["id"] == f"{DEFAULT_BASE_URL}iiif/{layer}"
        full = decode_image(folder / "full" / "max" / "0" / "default.jpg")
        assert full.shape[:2] == (97, 131) and "maxWidth" not in info  # level 0 is small enough
        if layer == "colour":
            assert "extraFormats" not in info  # a picture: jpg only
        else:
            assert info["extraFormats"] == ["png"] and info["preferredFormats"] == ["png", "jpg"]
            assert (folder / "full" / "max" / "0" / "default.png").is_file()
        assert (folder / "64,64,64,33" / "64,33" / "0" / "default.jpg").is_file()


def test_a_layer_larger_than_max_full_says_its_max_size(result, tmp_path):
    out = export_iiif(result, tmp_path / "m", tile_size=TILE, layers=("colour", "normals"), max_full=70, viewer=False)
    assert validate_iiif(out) == []
    for layer in ("colour", "normals"):
        info = json.loads((out / "iiif" / layer / "info.json").read_text())
        assert (info["maxWidth"], info["maxHeight"]) == (66, 49)  # level s = 2: ceil(131 / 2), ceil(97 / 2)
        assert decode_image(out / "iiif" / layer / "full" / "max" / "0" / "default.jpg").shape[:2] == (49, 66)
        assert {"width": 66, "height": 49} in info["sizes"]


def test_base_url_must_be_absolute(result, tmp_path):
    with pytest.raises(ParameterError, match="--base-url 'iiif/': IIIF ids must be absolute"):
        export_iiif(result, tmp_path / "rel", base_url="iiif/")
    assert not (tmp_path / "rel").exists()
    out = export_iiif(result, tmp_path / "abs", base_url="https://example.org/a", layers=("mean",), viewer=False)
    m = json.loads((out / "manifest.json").read_text())
    assert m["id"] == "https://example.org/a/manifest.json"
    assert json.loads((out / "iiif" / "mean" / "info.json").read_text())["id"] == "https://example.org/a/iiif/mean"


def test_validator_finds_relative_ids_and_a_missing_level0_jpg(exported, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(exported, copy)
    (copy / "iiif" / "normals" / "full" / "max" / "0" / "default.jpg").unlink()
    info_path = copy / "iiif" / "g3" / "info.json"
    info = json.loads(info_path.read_text())
    info_path.write_text(json.dumps({**info, "id": "iiif/g3"}))
    problems = validate_iiif(copy)
    assert any("normals" in p and "full/max/0/default.jpg" in p for p in problems), problems
    assert any("'iiif/g3' is not an absolute URL" in p for p in problems), problems


def test_no_data_pixels_are_transparent_in_png_and_filled_in_jpg(tmp_path):
    from pipeline.io.result import write_result

    rows, cols = np.mgrid[0:40, 0:60]
    disc = (cols - 40) ** 2 + (rows - 20) ** 2 <= 8 ** 2
    rgb = np.stack([np.full((40, 60), 1.2), np.full((40, 60), 1.0), np.full((40, 60), 0.8)]).astype(np.float32)
    rgb[:, disc] = 0.0  # what the blend leaves where no tile has data
    flags = np.where(disc, 1 << 11, 0).astype(np.uint16)
    path = write_result(tmp_path / "r.zarr", {"rgb": rgb, "flags": flags, "mean": np.full((40, 60), 0.5, np.float32)},
                        {"flag_bits": {"outside_mosaic": 10, "calibration_sphere": 11}, "lights": [[0, 0, 1]] * 8})
    out = export_iiif(open_result(path), tmp_path / "out", tile_size=32, layers=("colour", "mean"), viewer=False)
    assert validate_iiif(out) == []
    from PIL import Image

    info = json.loads((out / "iiif" / "colour" / "info.json").read_text())
    assert info["preferredFormats"][0] == "png"  # the colour has holes: png (alpha) first
    with Image.open(out / "iiif" / "colour" / "full" / "max" / "0" / "default.png") as im:
        rgba = np.asarray(im)
    assert rgba.shape == (40, 60, 4)
    assert (rgba[..., 3][disc] == 0).all() and (rgba[..., 3][~disc] == 255).all()
    jpg = decode_image(out / "iiif" / "colour" / "full" / "max" / "0" / "default.jpg").astype(float)
    # filled in from the surroundings: the colour around the hole, not black
    assert np.abs(jpg[disc].mean(axis=0) - jpg[~disc].mean(axis=0)).max() < 6
    erti = json.loads((out / "erti.json").read_text())
    assert erti["layers"]["colour"]["format"] == "png"


def test_manifest_is_presentation3_with_the_layers_as_a_choice(exported):
    m = json.loads((exported / "manifest.json").read_text())
    assert m["@context"] == "http://iiif.io/api/presentation/3/context.json" and m["type"] == "Manifest"
    canvas = m["items"][0]
    assert canvas["type"] == "Canvas" and (canvas["width"], canvas["height"]) == (131, 97)
    anno = canvas["items"][0]["items"][0]
    assert anno["motivation"] == "painting" and anno["target"] == canvas["id"]
    body = anno["body"]
    assert body["type"] == "Choice"
    names = [item["service"][0]["id"].removeprefix(f"{DEFAULT_BASE_URL}iiif/") for item in body["items"]]
    # the object relit first (Mirador opens on it); the coefficient planes are not images to look at
    assert names == ["relit", "colour", "normals", "g2", "g3", "mean", "classes"]
    assert m["thumbnail"][0]["id"].startswith(f"{DEFAULT_BASE_URL}iiif/relit/")
    formats = {e.get("format") for e in m["rendering"]}
    assert {"text/html", "application/json", "application/x-ptm"} <= formats
    assert (exported / "relight" / "info.json").is_file() and (exported / "rti.ptm").is_file()
    for item in body["items"]:
        assert item["service"][0]["type"] == "ImageService3"
        # ids are absolute (Presentation 3), under the default base the folder is served at
        assert item["id"].startswith(DEFAULT_BASE_URL) and item["format"] == "image/jpeg"
        assert (exported / item["id"].removeprefix(DEFAULT_BASE_URL)).is_file()
    see = m["seeAlso"][0]
    assert see["id"] == f"{DEFAULT_BASE_URL}erti.json" and see["format"] == "application/json"
    assert (exported / "index.html").is_file() and (exported / "viewer.js").is_file()


def test_erti_metadata_has_what_the_viewer_needs(exported, result):
    erti = json.loads((exported / "erti.json").read_text())
    assert erti["lights"] == result.attrs["lights"]
    assert erti["basis"] == "ptm" and erti["terms"] == result.attrs["terms"]
    assert erti["ptm_order"] == [0, 1, 2, 3, 4, 5]  # FIT's terms are already the thesis's order
    assert len(erti["planes"]) == 6 and all({"scale", "bias", "layer", "channel"} <= set(p) for p in erti["planes"])
    d = erti["defaults"]
    assert (d["kd"], d["ks"], d["ka"], d["alpha"], d["gloss"], d["model"]) == (1.25, 0.65, 0.0, 75.0, "g2", "phong")
    assert erti["scale_factors"] == [1, 2, 4]


def test_erti_names_each_plane_s_monomial(exported, tmp_path):
    erti = json.loads((exported / "erti.json").read_text())
    # lu^2, lv^2, lu lv, lu, lv, 1 as powers of (lu, lv, lw): what the viewer's shader weights by
    assert erti["monomials"] == [[2, 0, 0], [0, 2, 0], [1, 1, 0], [1, 0, 0], [0, 1, 0], [0, 0, 0]]
    assert erti["relightable"] is True
    # a harmonic basis is exported (its layers can be looked at) but the viewer does not relight it
    from pipeline.io.result import write_result

    rng = np.random.default_rng(0)
    layers = {"coefficients": rng.normal(size=(4, 20, 30)).astype(np.float32),
              "rgb": np.ones((3, 20, 30), np.float32)}
    path = write_result(tmp_path / "h.zarr", layers, {"basis": "hsh2", "terms": ["H00", "H1-1", "H10", "H11"],
                                                    "lights": [[0, 0, 1]] * 8})
    out = export_iiif(open_result(path), tmp_path / "h", tile_size=16)
    erti = json.loads((out / "erti.json").read_text())
    assert erti["relightable"] is False and erti["ptm_order"] is None and erti["monomials"] == [None] * 4
    assert validate_iiif(out) == []


def test_coefficient_tiles_dequantise_within_half_a_step(exported, result):
    erti = json.loads((exported / "erti.json").read_text())
    coef = result.read("coefficients")
    for p in erti["planes"]:
        info = json.loads((exported / "iiif" / p["layer"] / "info.json").read_text())
        texel = _mosaic(exported, p["layer"], info, 1)[..., p["channel"]].astype(np.float64)
        value = (texel / 255 - p["bias"]) * p["scale"]
        step = p["scale"] / 255
        # rounding (not truncation) to 8 bit: every value within half a step (+ float32 slack)
        assert np.max(np.abs(value - coef[p["index"]])) <= 0.5 * step * (1 + 1e-4)


def test_lower_levels_are_area_averages(exported, result):
    info = json.loads((exported / "iiif" / "mean" / "info.json").read_text())
    full = _mosaic(exported, "mean", info, 1).astype(np.float64)
    half = _mosaic(exported, "mean", info, 2).astype(np.float64)
    # 2 x 2 means of level 0 (odd edge replicated): within 1 code of rounding twice
    padded = np.pad(full, ((0, full.shape[0] % 2), (0, full.shape[1] % 2)), mode="edge")
    expect = padded.reshape(half.shape[0], 2, half.shape[1], 2).mean(axis=(1, 3))
    assert np.max(np.abs(half - expect)) <= 1.0


def test_a_multiscale_layer_exports_its_own_levels(tmp_path, result):
    # a stitched result stores pyramids: make `mean` a 2-level group whose level 1 is recognisable
    import shutil

    path = tmp_path / "multi.zarr"
    shutil.copytree(result.path, path)
    group = zarr.open_group(str(path), mode="r+")
    mean = np.asarray(group["mean"][...])
    del group["mean"]
    pyr = group.create_group("mean")
    pyr.create_array("0", data=mean)
    level1 = np.full((49, 66), float(mean.max()) / 2, np.float32)  # a constant no averaging would give
    pyr.create_array("1", data=level1)
    res = open_result(path)
    assert res.levels("mean") == 2
    out = export_iiif(res, tmp_path / "out", tile_size=TILE, layers=("mean", "coefficients"), viewer=False)
    info = json.loads((out / "iiif" / "mean" / "info.json").read_text())
    half = _mosaic(out, "mean", info, 2)
    assert_allclose(half, 128, atol=1)  # half the maximum: texel 127.5 rounded
    assert validate_iiif(out) == []


def test_strip_wise_export_equals_whole_image_export(result, tmp_path):
    # 16-pixel tiles: strips of 32 rows (4 strips of the 97 rows, the last one odd) against one strip
    a = export_iiif(result, tmp_path / "a", tile_size=16, strip=32, viewer=False, layers=("colour", "classes", "coefficients"))
    b = export_iiif(result, tmp_path / "b", tile_size=16, strip=4096, viewer=False, layers=("colour", "classes", "coefficients"))
    files_a = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert files_a == files_b and len(files_a) > 300
    assert all((a / f).read_bytes() == (b / f).read_bytes() for f in files_a)


def test_scale_factors_stop_when_one_tile_covers_the_image():
    assert scale_factors(131, 97, 64) == [1, 2, 4]
    assert scale_factors(64, 64, 64) == [1]
    assert scale_factors(65, 10, 64) == [1, 2]
    with pytest.raises(ParameterError, match="tile_size: 8 is too small"):
        scale_factors(100, 100, 8)


def test_existing_output_is_refused_and_nothing_half_written(exported, result, tmp_path):
    with pytest.raises(ParameterError, match="exists; choose a new output path or pass overwrite=True"):
        export_iiif(result, exported)
    with pytest.raises(ParameterError, match="layers: unknown"):
        export_iiif(result, tmp_path / "bad", layers=("colour", "sparkle"))
    assert not (tmp_path / "bad").exists()
    assert not any(p.name.startswith(".bad") for p in tmp_path.iterdir())


def test_result_without_coefficients_is_refused(tmp_path):
    from pipeline.io.result import write_result

    path = write_result(tmp_path / "r.zarr", {"mean": np.zeros((8, 8), np.float32)}, {"lights": []})
    with pytest.raises(FormatError, match="no coefficients layer"):
        export_iiif(open_result(path), tmp_path / "out")


def test_cli_export_iiif(run_cli, result, tmp_path):
    code, out, err = run_cli("export", result.path, "--format", "iiif", "--out", tmp_path / "cli", "--tile-size", "64")
    assert code == 0, err
    assert validate_iiif(tmp_path / "cli") == []
    code, out, err = run_cli("export", tmp_path / "missing.zarr", "--format", "iiif", "--out", tmp_path / "x")
    assert code == 2 and "missing.zarr: no such result" in err and "Traceback" not in err


def test_a_single_capture_keeps_its_sphere_unless_masked(tmp_path):
    from PIL import Image

    from pipeline.io.result import write_result

    capture = tmp_path / "capture"
    capture.mkdir()
    (capture / "capture.json").write_text(json.dumps({"spheres": [{"cx": 40.0, "cy": 20.0, "r": 6.0}]}))
    rgb = np.ones((3, 40, 60), np.float32)
    path = write_result(tmp_path / "r.zarr", {"rgb": rgb, "mean": np.full((40, 60), 0.5, np.float32)},
                        {"lights": [[0, 0, 1]] * 8, "source": str(capture)})
    kept = export_iiif(open_result(path), tmp_path / "kept", tile_size=32, layers=("colour",), viewer=False)
    info = json.loads((kept / "iiif" / "colour" / "info.json").read_text())
    assert "extraFormats" not in info  # nothing is no-data: the sphere stays, jpg only
    masked = export_iiif(open_result(path), tmp_path / "masked", tile_size=32, layers=("colour",), viewer=False,
                         mask_spheres=True)
    assert validate_iiif(masked) == []
    with Image.open(masked / "iiif" / "colour" / "full" / "max" / "0" / "default.png") as im:
        alpha = np.asarray(im)[..., 3]
    rows, cols = np.mgrid[0:40, 0:60]
    r = 6.0 * 1.2 + 3.0  # the sphere with the margin the stitching uses
    inside = (cols - 40) ** 2 + (rows - 20) ** 2 <= (r - 1) ** 2
    outside = (cols - 40) ** 2 + (rows - 20) ** 2 > (r + 1) ** 2
    assert (alpha[inside] == 0).all() and (alpha[outside] == 255).all()
