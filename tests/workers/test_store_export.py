"""The export of a stitched mosaic in a store, by tasks (issue 29, deliver 4): its images are the
local export's byte for byte (region units below the full/max level, every layer of a region in one
task reading each source window once; the tail above), a re-run skips the units whose images are
all there at their sizes and makes again a unit that lost or cut short an image, and the zip holds
the whole export."""

from __future__ import annotations

import io
import json
import uuid
import zipfile
from pathlib import Path

import dask
import fsspec
import pytest

from pipeline.io.export_iiif import export_iiif, validate_iiif
from pipeline.io.export_tiles import layer_units
from pipeline.io.result import open_result, open_store_result
from storage.store import fetch_tree, push_tree
from tests.workers.mosaics import stitched_mosaic

TILE, MAX_FULL = 64, 128  # small: the 2 x 3 mosaic has region units at levels 0, 1 and 2


@pytest.fixture(scope="module")
def mosaic(tmp_path_factory):
    """A stitched 2 x 3 mosaic (pyramid of 128^2 chunks), local and pushed into a memory:// store."""
    out = stitched_mosaic(tmp_path_factory.mktemp("tiles"), tmp_path_factory.mktemp("mosaic") / "mosaic.zarr")
    root = f"/export-{uuid.uuid4().hex[:8]}"
    push_tree(fsspec.filesystem("memory"), out, f"{root}/result", last=("zarr.json",))
    return out, root


def _store_export(root: str, **kw) -> dict:
    from workers.store.export import export_in_store

    store = {"url": f"memory://{root}", "options": {}}
    with dask.config.set(scheduler="threads"):
        return export_in_store(f"memory://{root}/result", f"memory://{root}/export", store, title="m",
                               tile_size=TILE, max_full=MAX_FULL, zip_url=f"memory://{root}/export.zip", **kw)


@pytest.fixture
def rti_left_out(monkeypatch):
    """The store export's one task making ``relight/`` and ``rti.ptm`` whole (no units, made again on every
    run) writes nothing and links them as before: for the tests of the units and of the bench's and a
    client's runs, which do not look at those files (test_the_store_export_is_the_local_export_byte_for_byte
    does). The linear mosaic's display refit makes that task most of an export's time."""
    import workers.store.export

    monkeypatch.setattr(workers.store.export, "write_rti",
                        lambda result, folder, hook=None: ("relight/info.json", "rti.ptm"))


def _files(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def exports(mosaic, tmp_path_factory):
    """(local export's files, the store export's files, the store export's timings)."""
    out, root = mosaic
    local = export_iiif(open_result(out), tmp_path_factory.mktemp("local") / "export", tile_size=TILE,
                        max_full=MAX_FULL, title="m")
    timings = _store_export(root)
    back = tmp_path_factory.mktemp("back") / "export"
    fetch_tree(fsspec.filesystem("memory"), f"{root}/export", back)
    return _files(local), _files(back), timings, back


def test_the_mosaic_has_region_units_and_holes(mosaic):
    res = open_result(mosaic[0])
    from pipeline.io.export_layers import nodata_of, plan_layers

    nodata = nodata_of(res)
    assert nodata is not None  # outside-mosaic pixels: the regions read a margin for the fill
    enc = plan_layers(res, ("colour",), transparent=True)[0]
    units = layer_units(res, enc, tile=TILE, max_full=MAX_FULL, nodata=nodata)
    assert {u[1] for u in units if u[0] == "region"} == {0, 1, 2} and units[-1] == ("tail", 3)


def test_the_store_export_is_the_local_export_byte_for_byte(exports):
    local, stored, timings, back = exports
    assert validate_iiif(back) == []
    images = [k for k in local if k.startswith("iiif/")]
    assert len(images) > 300 and sorted(k for k in stored if k.startswith("iiif/")) == images
    differ = [k for k in images if local[k] != stored[k]]
    assert differ == []
    assert {"manifest.json", "erti.json", "index.html", "viewer.js"} <= set(stored)
    for name in ("manifest.json", "erti.json", "rti.ptm"):
        assert stored[name] == local[name], name
    relight = [k for k in local if k.startswith("relight/") and not k.endswith(".json")]
    assert relight and all(stored[k] == local[k] for k in relight)
    info = {k: v for k, v in json.loads(stored["relight/info.json"]).items() if k != "tessera"}
    assert info == {k: v for k, v in json.loads(local["relight/info.json"]).items() if k != "tessera"}
    # a task per region of a level, for every layer at once, and one per layer's tail (and the rti task)
    assert timings["images"]["units"] >= 60 and timings["images"]["tasks"] < timings["images"]["units"] / 3
    assert timings["images"]["skipped"] == 0
    assert timings["ranges"]["tasks"] >= 1 and timings["images"]["written"] > 0


def test_the_zip_holds_the_export(mosaic, exports):
    _, root = mosaic
    _, stored, _, _ = exports
    with zipfile.ZipFile(io.BytesIO(fsspec.filesystem("memory").cat_file(f"{root}/export.zip"))) as zf:
        names = sorted(n for n in zf.namelist())
        assert names == sorted(f"export/{k}" for k in stored)
        assert zf.read("export/erti.json") == stored["erti.json"]


def test_a_rerun_skips_the_units_done_and_makes_again_the_ones_cut_short(mosaic, exports, rti_left_out):
    _, root = mosaic
    local, _, first, _ = exports
    fs = fsspec.filesystem("memory")
    again = _store_export(root)
    assert again["images"]["skipped"] == again["images"]["units"]  # every layer's every unit
    def level0(k):  # a tile of scale factor 1: its region's width is its size's
        return k.split("/")[2].split(",")[2] == k.split("/")[3].split(",")[0]

    tiles = sorted((k for k in local if k.startswith("iiif/colour/") and "/full/" not in k and k.endswith(".png")
                    and level0(k)), key=lambda k: [int(v) for v in k.split("/")[2].split(",")[1::-1]])
    lost, cut = tiles[0], tiles[-1]  # the first and the last region of level 0
    fs.rm_file(f"{root}/export/{lost}")
    fs.pipe_file(f"{root}/export/{cut}", local[cut][:100])  # an image cut short
    third = _store_export(root)
    assert third["images"]["skipped"] == third["images"]["units"] - 2
    assert fs.cat_file(f"{root}/export/{lost}") == local[lost]
    assert fs.cat_file(f"{root}/export/{cut}") == local[cut]


def test_a_result_without_a_mosaic_s_attrs_is_one_clear_error(tmp_path):
    from pipeline.errors import FormatError
    from pipeline.io.result import create_result
    from workers.store.export import export_in_store

    create_result(tmp_path / "r.zarr", height=8, width=8, n_coefficients=6, attrs={}, chunk=8, layers=("mean",))
    root = f"/bad-{uuid.uuid4().hex[:8]}"
    push_tree(fsspec.filesystem("memory"), tmp_path / "r.zarr", f"{root}/result", last=("zarr.json",))
    res = open_store_result(f"memory://{root}/result")
    assert "coefficients" not in res.layers
    with pytest.raises(FormatError, match="no coefficients layer"):
        export_in_store(f"memory://{root}/result", f"memory://{root}/export", {"url": "memory://", "options": {}})


def test_the_bench_s_export_of_a_mosaic_in_a_shared_folder(mosaic, tmp_path, rti_left_out):
    """``tessera bench cluster-stitch``'s export step: the same export from a file:// store, timed by step."""
    from workers.bench.cluster_stitch import export_run

    out, _ = mosaic
    local = export_iiif(open_result(out), tmp_path / "local", viewer=False, rti=False)
    with dask.config.set(scheduler="threads"):
        run = export_run(out, tmp_path / "export")
    assert run["export"] > 0 and run["export-images:units"] >= 5 and run["export-images:written"] > 0
    assert run["export-ranges:read"] > 0  # the tasks' bytes read from the store are counted
    images = _files(local / "iiif")
    assert images == _files(tmp_path / "export" / "iiif")


def test_on_a_distributed_client_progress_hears_of_each_unit_and_can_stop_it(mosaic, exports, rti_left_out):
    from distributed import Client

    from workers.store.export import export_in_store

    out, _ = mosaic
    local, _, first, _ = exports
    fs = fsspec.filesystem("memory")
    root = f"/export-client-{uuid.uuid4().hex[:8]}"
    push_tree(fs, out, f"{root}/result", last=("zarr.json",))
    store = {"url": f"memory://{root}", "options": {}}
    heard: list[tuple[float, str]] = []

    def stop_at_half(f, step):
        heard.append((f, step))
        if step == "export: images" and f >= 0.5:
            raise KeyboardInterrupt("stopped")  # what a job's progress raises to stop it (JobStopped)

    # not the default client (as the service's job's): the export must not need one
    with Client(processes=False, n_workers=1, threads_per_worker=2, dashboard_address=None,
                set_as_default=False) as client:
        with pytest.raises(KeyboardInterrupt):
            export_in_store(f"memory://{root}/result", f"memory://{root}/export", store, tile_size=TILE,
                            max_full=MAX_FULL, progress=stop_at_half, client=client)
        assert not fs.exists(f"{root}/export/manifest.json")  # stopped before its end
        heard.clear()
        timings = export_in_store(f"memory://{root}/result", f"memory://{root}/export", store, tile_size=TILE,
                                  max_full=MAX_FULL, title="m", progress=lambda f, s: heard.append((f, s)),
                                  client=client)
    images = [f for f, s in heard if s == "export: images"]
    assert len(images) >= first["images"]["tasks"] and images == sorted(images) and images[-1] == pytest.approx(0.9)
    assert 0 < timings["images"]["skipped"] < timings["images"]["units"]  # the units done before the stop
    key = next(k for k in local if k.startswith("iiif/coeff_0/") and k.endswith(".png"))
    assert fs.cat_file(f"{root}/export/{key}") == local[key]

