"""The tiled relight/ of a stored mosaic over the limit of whole planes (issue 29, deliver 4; the limit
lowered here to keep the mosaic small): made by tasks from the stored pyramid, the local export's byte
for byte, level 0 the image layout's texels, resumable unit by unit, linked by the manifest and erti.json
with its OpenLIME layout, and no rti.ptm (logged). OpenLIME opens it: tests/viewer/test_openlime_tiled.py."""

from __future__ import annotations

import json
import uuid
from pathlib import Path
from xml.etree import ElementTree

import fsspec
import numpy as np
import pytest

from pipeline.io import export_relight_tiles
from pipeline.io.export_common import decode_image
from pipeline.io.export_iiif import export_iiif, nodata_of, plan_layers
from pipeline.io.export_relight import read_relight, write_relight
from pipeline.io.export_relight_tiles import (
    level_planes,
    relight_inputs,
    relight_plan,
    relight_ranges,
    relight_units,
)
from pipeline.io.export_tiles import layer_units, level_size, scale_factors
from pipeline.io.result import open_result
from storage.store import fetch_tree
from tests.workers.mosaics import SRGB, pushed, stitched_mosaic
from tests.workers.mosaics import store_export as _store_export

TILE, MAX_FULL = 64, 128  # the 454 x 645 mosaic: relight region units at levels 0, 1 and 2, the tail above


@pytest.fixture(scope="module")
def mosaic(tmp_path_factory):
    """(local path, memory:// root) of the stitched mosaic, labelled an 8-bit sRGB fit."""
    out = stitched_mosaic(tmp_path_factory.mktemp("tiles"), tmp_path_factory.mktemp("mosaic") / "mosaic.zarr",
                          extra_attrs=SRGB)
    return out, pushed(out, f"/relight-{uuid.uuid4().hex[:8]}")


@pytest.fixture
def over_the_limit(monkeypatch):
    monkeypatch.setattr(export_relight_tiles, "RTI_MAX_PIXELS", 1000)


def store_export(root: str) -> dict:
    return _store_export(root, tile=TILE, max_full=MAX_FULL)


def _files(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def exports(mosaic, tmp_path_factory):
    """(the local export's files, the store export's files, its timings, the log's messages, the store
    export fetched back into a folder), both over the lowered limit."""
    import logging

    out, root = mosaic
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(export_relight_tiles, "RTI_MAX_PIXELS", 1000)
        local = export_iiif(open_result(out), tmp_path_factory.mktemp("local") / "export", tile_size=TILE,
                            max_full=MAX_FULL, title="m")
        messages: list[str] = []
        handler = logging.Handler()
        handler.emit = lambda record: messages.append(record.getMessage())
        logging.getLogger("workers.store.export").addHandler(handler)
        try:
            timings = store_export(root)
        finally:
            logging.getLogger("workers.store.export").removeHandler(handler)
    back = tmp_path_factory.mktemp("back") / "export"
    fetch_tree(fsspec.filesystem("memory"), f"{root}/export", back)
    return _files(local), _files(back), timings, messages, back


def _plane_level(files: dict[str, bytes], k: int, d: int, tile: int = TILE) -> np.ndarray:
    """Plane image k's level d, its tiles decoded and put together."""
    import io

    from PIL import Image

    names = {tuple(int(v) for v in key.rsplit("/", 1)[1][:-4].split("_")): key
             for key in files if key.startswith(f"relight/plane_{k}_files/{d}/")}
    nx, ny = max(x for x, _ in names) + 1, max(y for _, y in names) + 1
    assert len(names) == nx * ny
    rows = [np.concatenate([np.asarray(Image.open(io.BytesIO(files[names[x, y]]))) for x in range(nx)], axis=1)
            for y in range(ny)]
    return np.concatenate(rows, axis=0)


def test_the_tiled_relight_is_made_by_tasks_and_is_the_local_export_s(mosaic, exports):
    local, stored, timings, messages, _ = exports
    tiles = sorted(k for k in stored if k.startswith("relight/") and k.endswith(".jpg"))
    assert tiles and tiles == sorted(k for k in local if k.startswith("relight/") and k.endswith(".jpg"))
    assert [k for k in tiles if stored[k] != local[k]] == []
    for k in range(6):
        assert stored[f"relight/plane_{k}.dzi"] == local[f"relight/plane_{k}.dzi"]
    info, info_local = json.loads(stored["relight/info.json"]), json.loads(local["relight/info.json"])
    assert info["tessera"].pop("source") != info_local["tessera"].pop("source")  # the store's URL, the folder
    assert info == info_local and info["tessera"]["layout"] == "deepzoom" and info["nplanes"] == 18
    assert "rti.ptm" not in stored and "rti.ptm" not in local
    assert any("relight/ is tiled (OpenLIME layout 'deepzoom')" in m and "no rti.ptm" in m for m in messages)
    # every level from the one tile of the whole image (d = 0) to the full resolution
    width, height = info["width"], info["height"]
    n = len(scale_factors(width, height, TILE))
    assert {k.split("/")[2] for k in tiles} == {str(d) for d in range(n)}
    for d in range(n):
        lw, lh = level_size(width, height, 2 ** (n - 1 - d))
        assert _plane_level(stored, 0, d).shape == (lh, lw, 3), d
    # the relight's region units are the layers' (a task each, every layer's and the relight's tiles of
    # the region in it), each tail a task of its own
    res = open_result(mosaic[0])
    inputs = relight_inputs(res)
    plan = relight_plan(res, inputs, relight_ranges(res, inputs, 0, res.height), tile=TILE)
    regions = [u for u in relight_units(res, plan, max_full=MAX_FULL) if u[0] == "region"]
    colour = plan_layers(res, ("colour",), transparent=True)[0]
    assert regions == [u for u in layer_units(res, colour, tile=TILE, max_full=MAX_FULL, nodata=nodata_of(res))
                       if u[0] == "region"] and {u[1] for u in regions} == {0, 1, 2}
    layers = {k.split("/")[1] for k in stored if k.startswith("iiif/")}
    assert timings["images"]["tasks"] == len(regions) + len(layers) + 1


def test_the_manifest_and_erti_json_point_openlime_at_the_tiled_layout(exports):
    _, stored, _, _, _ = exports
    manifest = json.loads(stored["manifest.json"])
    relight = [r for r in manifest["rendering"] if r["id"].endswith("relight/info.json")]
    assert len(relight) == 1 and "OpenLIME layout 'deepzoom'" in relight[0]["label"]["en"][0]
    assert not [r for r in manifest["rendering"] if r["id"].endswith("rti.ptm")]
    assert json.loads(stored["erti.json"])["relight"] == {"info": "relight/info.json", "layout": "deepzoom"}
    dzi = ElementTree.fromstring(stored["relight/plane_3.dzi"])
    size = dzi.find("{http://schemas.microsoft.com/deepzoom/2008}Size")
    info = json.loads(stored["relight/info.json"])
    assert (dzi.get("Format"), dzi.get("TileSize"), dzi.get("Overlap")) == ("jpg", str(TILE), "0")
    assert (int(size.get("Width")), int(size.get("Height"))) == (info["width"], info["height"])


def test_level_0_is_the_image_layout_s_texels(mosaic, exports, tmp_path):
    """The block pass's scale and bias are the whole plane's, and tiles cut on 8-pixel boundaries
    decode (JPEG 4:4:4, same quality) to the image layout's texels exactly."""
    out, _ = mosaic
    _, stored, _, _, _ = exports
    whole = read_relight(write_relight(open_result(out), tmp_path / "rl"))
    info = json.loads(stored["relight/info.json"])
    assert info["materials"] == whole.info["materials"]
    n = len(scale_factors(info["width"], info["height"], TILE))
    for k in range(6):
        assert np.array_equal(_plane_level(stored, k, n - 1), decode_image(tmp_path / "rl" / f"plane_{k}.jpg")), k


def test_a_coarser_level_is_made_from_the_stored_level(mosaic, exports):
    out, _ = mosaic
    _, stored, _, _, _ = exports
    res = open_result(out)
    info = json.loads(stored["relight/info.json"])
    n = len(scale_factors(info["width"], info["height"], TILE))
    inputs = relight_inputs(res)
    plan = relight_plan(res, inputs, relight_ranges(res, inputs, 0, res.height), tile=TILE)
    lw, lh = level_size(res.width, res.height, 4)
    assert res.array("coefficients", 2).shape[-2:] == (lh, lw)
    want = level_planes(res, plan, 2, 0, lh, 0, lw)
    got = np.concatenate([_plane_level(stored, k, n - 3) for k in range(6)], axis=-1)
    err = np.abs(got.astype(int) - want)
    assert np.median(err) <= 1 and np.percentile(err, 99) <= 8  # JPEG q95 of the stored level's planes


def test_a_rerun_makes_again_only_the_relight_units_cut_short(mosaic, exports):
    _, root = mosaic
    local, _, first, _, _ = exports
    fs = fsspec.filesystem("memory")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(export_relight_tiles, "RTI_MAX_PIXELS", 1000)
        again = store_export(root)
        assert again["images"]["skipped"] == again["images"]["units"]
        markers = sorted(fs.find(f"{root}/export.units/relight"))
        assert len(markers) > 3 and markers[-1].endswith("tail-3.json")
        level0 = sorted(k for k in local if k.startswith("relight/plane_2_files/") and k.split("/")[2] ==
                        str(max(int(k.split("/")[2]) for k in local if k.startswith("relight/plane_2_files/"))))
        lost, cut = level0[0], level0[-1]  # two tiles of level 0 in two region units
        fs.rm_file(f"{root}/export/{lost}")
        fs.pipe_file(f"{root}/export/{cut}", local[cut][:100])
        third = store_export(root)
    assert third["images"]["skipped"] == third["images"]["units"] - 2
    assert fs.cat_file(f"{root}/export/{lost}") == local[lost]
    assert fs.cat_file(f"{root}/export/{cut}") == local[cut]


def test_under_the_limit_relight_is_whole_planes_and_rti_ptm(mosaic):
    """The same mosaic under the limit: relight's image layout (plane_k.jpg) and rti.ptm, as before."""
    _, root = mosaic
    fs = fsspec.filesystem("memory")
    small = f"{root}-small"
    fs.copy(f"{root}/result", f"{small}/result", recursive=True)
    store_export(small)
    assert fs.exists(f"{small}/export/relight/plane_0.jpg") and fs.exists(f"{small}/export/rti.ptm")
    assert not fs.exists(f"{small}/export/relight/plane_0.dzi")
    assert json.loads(fs.cat_file(f"{small}/export/erti.json"))["relight"]["layout"] == "image"


def test_a_learnt_basis_over_the_limit_has_no_relight(over_the_limit, tmp_path, caplog):
    """A learnt (rbf) basis's relight layout is PCA planes of the whole image: over the limit the export
    has none, and says so in the log."""
    from pipeline.errors import ParameterError
    from pipeline.io.result import create_result

    attrs = {"basis": "ptm", "basis_model": {"kind": "rbf"}, "lights": [[0, 0, 1.0]], "width": 40, "height": 30}
    create_result(tmp_path / "r.zarr", height=30, width=40, n_coefficients=6, attrs=attrs, chunk=32,
                  layers=("coefficients", "rgb"))
    res = open_result(tmp_path / "r.zarr")
    with pytest.raises(ParameterError, match=r"learnt \(rbf\) basis.*tiled form is not made"):
        relight_inputs(res)
    assert export_relight_tiles.write_rti_tiled(res, tmp_path / "export") is None
    assert not (tmp_path / "export" / "relight").exists()
    assert any("no relight/ in the export" in r.getMessage() and "no rti.ptm" in m.getMessage()
               for r in caplog.records for m in caplog.records)


@pytest.mark.parametrize("tiled", [True, False], ids=["tiled", "whole planes"])
def test_the_services_relight_info_names_no_store(mosaic, monkeypatch, tiled):
    """The service's public export (``relight_hook=public_relight``): relight/info.json holds no store URL
    (tessera's ``source`` entry cut), the rest as the plain store export writes it."""
    from workers.job import public_relight

    out, root = mosaic
    if tiled:
        monkeypatch.setattr(export_relight_tiles, "RTI_MAX_PIXELS", 1000)
    _store_export(root, tile=TILE, max_full=MAX_FULL, relight_hook=public_relight)
    fs = fsspec.filesystem("memory")
    public = fs.cat_file(f"{root}/export/relight/info.json")
    assert b"memory://" not in public and "source" not in json.loads(public)["tessera"]
    _store_export(root, tile=TILE, max_full=MAX_FULL)  # the plain export, again into the same folder
    plain = json.loads(fs.cat_file(f"{root}/export/relight/info.json"))
    assert plain["tessera"].pop("source").startswith("memory://")
    assert json.loads(public) == plain and (plain["tessera"].get("layout") == "deepzoom") == tiled
