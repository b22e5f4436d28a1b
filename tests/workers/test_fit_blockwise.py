"""The chunked fit equals the in-memory fit (issue 5), on a LocalCluster of 2 worker processes.

Tolerance: 1e-6 absolute on float32 layers whose values are O(1). The per-pixel arithmetic is the
same in a block as in the whole image, but BLAS may order a matrix product's sums differently for
different matrix sizes (last-bit float64 differences, then rounded to float32: ~1e-7).
Integer layers (flags, classes) must be equal.
"""

from __future__ import annotations

import json

import dask.array as da
import numpy as np
import pytest

from pipeline import blockwise
from pipeline.errors import FitError, ParameterError
from pipeline.fit import FitOptions, fit_stack
from pipeline.io.result import open_result
from workers.fit.run import run_fit

try:
    from tests.workers import chunk_data as cd
except ImportError:  # tests/workers is not a package: pytest put its folder on sys.path
    import chunk_data as cd

ATOL = 1e-6
CONTRACT_ATTRS = ("tessera_version", "lights", "light_positions", "basis", "terms", "solver", "luminance_scale",
                  "bit_depth", "encoding", "params", "thresholds", "gloss_classes", "flag_bits", "condition",
                  "source", "width", "height")


@pytest.fixture(scope="module")
def cluster():
    with cd.local_cluster(2) as c:
        yield c


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return cd.write_set(tmp_path_factory.mktemp("fit") / "cap", 61, 47, 12)


def _compare(layers: dict, ref: dict):
    assert sorted(layers) == sorted(ref)
    for name, value in ref.items():
        got = np.asarray(layers[name])
        assert got.shape == value.shape and got.dtype == value.dtype, name
        assert np.all(np.isfinite(got)), name
        if np.issubdtype(value.dtype, np.integer):
            np.testing.assert_array_equal(got, value, err_msg=name)
        else:
            np.testing.assert_allclose(got, value, rtol=0, atol=ATOL, err_msg=name)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_blockwise_equals_in_memory_on_uneven_chunks(cluster, dtype):
    from distributed import Client

    l = cd.lights(12)
    stack = cd.images(53, 41, l, dtype=dtype, seed=3)
    ref, info = fit_stack(stack, l, return_info=True)
    # uneven chunks, all smaller than the image, none a multiple of another: seams everywhere
    dstack = da.from_array(stack, chunks=(12, (20, 13, 20), (9, 17, 15), 3))
    with Client(cluster) as client:
        scale = float(client.compute(blockwise.block_max_luminance(dstack).max()).result())
        assert scale == info["scale"]
        layers = blockwise.fit_blocks(dstack, l, scale=scale, options=info["options"])
        assert layers["g2"].chunks == ((20, 13, 20), (9, 17, 15))
        computed = dict(zip(layers, client.gather(client.compute(list(layers.values())))))
    _compare(computed, ref)


def test_run_fit_equals_in_memory(cluster, capture, tmp_path):
    cap, imgs, l = capture
    out = run_fit(cap, tmp_path / "r.zarr", scheduler=cluster.scheduler_address, chunk=16)
    res = open_result(out)
    ref, info = fit_stack(imgs, res.lights, return_info=True)  # the lights as read from the .lp
    _compare({name: res.read(name) for name in res.layers}, ref)
    assert res.array("g2").chunks == (16, 16)  # block = chunk: 61 x 47 gives uneven edge blocks
    for key in CONTRACT_ATTRS:
        assert key in res.attrs, key
    assert res.attrs["luminance_scale"] == info["scale"]
    assert tuple(res.attrs["thresholds"]) == info["thresholds"]
    assert res.attrs["terms"] == info["terms"] and res.attrs["flag_bits"] == info["flag_bits"]
    assert res.array("normals").attrs["method"] == "photometric-stereo"
    assert res.attrs["condition"]["effective_rank"] == 6
    assert res.attrs["profile"]["blocks_fitted"] == 4 * 3
    assert not (tmp_path / "r.zarr.partial").exists()


def test_fit_from_ingested_store_is_the_same(cluster, capture, tmp_path):
    from workers.capture.ingest import ingest

    cap, _, _ = capture
    a = open_result(run_fit(cap, tmp_path / "a.zarr", scheduler=cluster.scheduler_address, chunk=16))
    store = ingest(cap, tmp_path / "st.zarr", chunk=16)
    b = open_result(run_fit(store, tmp_path / "b.zarr", scheduler=cluster.scheduler_address, chunk=16))
    assert b.attrs["profile"]["scale"] < a.attrs["profile"]["scale"] + 1  # scale read from the record
    for name in a.layers:
        np.testing.assert_array_equal(b.read(name), a.read(name), err_msg=name)


def test_gloss_classes_take_the_cuts_before_the_fit(cluster, capture, tmp_path):
    # with gloss_classes the colour depends on the class: thresholds must be known before the fit
    cap, imgs, _ = capture
    opts = FitOptions(gloss_classes=(2,), n_classes=3, solver="svd")
    res = open_result(run_fit(cap, tmp_path / "r.zarr", options=opts, scheduler=cluster.scheduler_address,
                              chunk=20))
    ref, info = fit_stack(imgs, res.lights, options=opts, return_info=True)
    assert tuple(res.attrs["thresholds"]) == info["thresholds"]
    assert res.attrs["gloss_classes"] == [2]
    _compare({name: res.read(name) for name in res.layers}, ref)


def test_near_lights_use_per_pixel_directions_and_falloff(cluster, tmp_path):
    from pipeline.lights import near_light_field

    h, w, n = 36, 30, 10
    l = cd.lights(n)
    imgs = cd.images(h, w, l, seed=5)
    positions = l * 400.0  # 400 px away: directions vary by a few degrees over the image
    from pipeline.io.capture import write_capture

    cap = write_capture(tmp_path / "cap", list(imgs), l, meta={"light_positions": positions.tolist()})
    res = open_result(run_fit(cap, tmp_path / "r.zarr", scheduler=cluster.scheduler_address, chunk=16))
    field = near_light_field(positions, (h, w))
    corrected = imgs.astype(np.float32) / field.falloff[..., None]
    ref, info = fit_stack(corrected, field.directions, options=FitOptions(full_range=65535.0), return_info=True)
    assert res.attrs["luminance_scale"] == pytest.approx(info["scale"], rel=1e-12)
    assert res.attrs["light_positions"] == positions.tolist()
    _compare({name: res.read(name) for name in res.layers}, ref)


def test_cli_fit_prints_the_condition_report(cluster, capture, tmp_path, run_cli):
    cap, _, _ = capture
    code, out, err = run_cli("fit", cap, "--out", tmp_path / "r.zarr", "--scheduler", cluster.scheduler_address,
                             "--chunk", "24", "--solver", "svd", "--thresholds", "0.3,0.6")
    assert code == 0, err
    assert "condition number" in out and "effective rank 6 of 6" in out
    assert "MV thresholds 0.300, 0.600" in out
    res = open_result(tmp_path / "r.zarr")
    assert res.attrs["solver"] == "svd" and res.attrs["thresholds"] == [0.3, 0.6]
    assert set(np.unique(res.read("classes"))) <= {0, 1, 2}
    # one threshold without --classes: two classes (the thesis's leaf and ceiling cuts are one value)
    code, out, err = run_cli("fit", cap, "--out", tmp_path / "one.zarr", "--scheduler", cluster.scheduler_address,
                             "--chunk", "24", "--thresholds", "0.45")
    assert code == 0, err
    assert open_result(tmp_path / "one.zarr").attrs["params"]["n_classes"] == 2
    code, _, err = run_cli("fit", cap, "--out", tmp_path / "q.zarr", "--scheduler", cluster.scheduler_address,
                           "--solver", "magic")
    assert code == 2 and "--solver 'magic': not a known solver; use one of necf, qr, svd, lts" in err
    assert not (tmp_path / "q.zarr").exists()


def test_run_fit_refuses_bad_input(cluster, capture, tmp_path):
    cap, imgs, l = capture
    (tmp_path / "taken.zarr").mkdir()
    with pytest.raises(ParameterError, match="taken.zarr: exists; choose a new output path or pass overwrite=True"):
        run_fit(cap, tmp_path / "taken.zarr", scheduler=cluster.scheduler_address)
    with pytest.raises(ParameterError, match="--chunk 0: must be a positive number"):
        run_fit(cap, tmp_path / "c.zarr", scheduler=cluster.scheduler_address, chunk=0)
    from pipeline.io.capture import write_capture

    few = write_capture(tmp_path / "few", list(imgs[:5]), l[:5])
    with pytest.raises(FitError, match="5 images but basis 'ptm' has 6 terms"):
        run_fit(few, tmp_path / "f.zarr", scheduler=cluster.scheduler_address)
    black = write_capture(tmp_path / "black", list(np.zeros_like(imgs[:8])), l[:8])
    with pytest.raises(FitError, match="every image is black"):
        run_fit(black, tmp_path / "b.zarr", scheduler=cluster.scheduler_address)
    assert not (tmp_path / "b.zarr").exists()
    with pytest.raises(ParameterError, match="lights: expected shape"):
        blockwise.fit_blocks(da.zeros((8, 4, 4, 3), chunks=2), l, scale=1.0, options=FitOptions())
    json.dumps(FitOptions().to_dict())  # options are what the partial's identity is made of


def test_real_handheld_capture_blockwise_equals_in_memory(cluster, shared_data):
    # the real icon capture (72 sRGB JPEGs): the region reader and the blockwise fit on a crop,
    # against fit_stack of the same crop with the whole set's scale
    from distributed import Client

    from pipeline.io.capture import open_capture
    cs = open_capture(shared_data / "icon-handheld", decode=False)
    whole = da.from_array(cs.stack(), chunks=(len(cs), 60, 50, 3), asarray=False)
    crop = whole[:, 180:240, 200:270]  # blocks of 60 x (50, 20) pixels: an uneven seam
    loaded = cs.load()
    scale = float(loaded.astype(np.float64).mean(axis=-1).max())
    opts = FitOptions(thresholds=(0.3, 0.6))
    with Client(cluster) as client:
        assert float(client.compute(blockwise.block_max_luminance(crop).max()).result()) == \
            float(loaded[:, 180:240, 200:270].astype(np.float64).mean(axis=-1).max())
        layers = blockwise.fit_blocks(crop, cs.lights, scale=scale, options=opts)
        computed = dict(zip(layers, client.gather(client.compute(list(layers.values())))))
    from pipeline.cuts import classify
    from pipeline.fit import fit_block

    ref = fit_block(loaded[:, 180:240, 200:270], cs.lights, scale=scale, options=opts)
    ref["classes"] = classify(ref["mean"], opts.thresholds)
    _compare(computed, ref)


class _StartingClient:
    """A client future that is "still starting" for the first ``checks`` calls of ``done()``."""

    def __init__(self, client, checks: int):
        self.client, self.left = client, checks

    def done(self) -> bool:
        self.left -= 1
        return self.left < 0

    def result(self):
        return self.client


def test_scale_pass_split_between_this_process_and_the_workers_is_exact(cluster, tmp_path):
    """While the cluster starts this process reads images itself; the workers take the rest.
    Whatever the split, the scale is the maximum over every image (the brightest image placed on
    each side of the split, so that an image lost or read twice at the boundary shows)."""
    from distributed import Client

    from workers.fit.input import luminance_scale, open_input
    from workers.runtime.progress import Phases

    cap, imgs, _ = cd.write_set(tmp_path / "cap", 61, 47, 12, compressed=False)
    inp = open_input(cap, chunk=16)
    assert inp.row_mapped
    per_image = imgs.astype(np.float64).mean(-1).reshape(len(imgs), -1).max(axis=1)
    brightest = int(np.argmax(per_image))
    assert per_image[brightest] > np.delete(per_image, brightest).max()  # the test needs a unique one
    seen = []
    phases = Phases(lambda f, s: seen.append(s), {"scale": 1})
    with Client(cluster) as client:
        for local in sorted({0, brightest, brightest + 1, len(imgs)}):
            seen.clear()
            assert luminance_scale(_StartingClient(client, local), inp, phases) == per_image.max(), local
            assert len([s for s in seen if "image " in s]) == len(imgs)  # every image counted once


def test_real_handheld_capture_through_tessera_fit_gives_the_layers_as_before(cluster, shared_data, tmp_path, run_cli):
    """The real icon capture (72 sRGB JPEGs, dirs.lp) through `tessera fit` with 3 x 2 blocks: its
    JPEGs decoded once into the scratch stack, the blocks fitted from it. "As before" is the
    earlier path's answer: PIL's decode of every image (the pixels libjpeg-turbo through
    imagecodecs gives here, exactly) fitted in memory. Tolerance: 1e-6 absolute on the float
    layers (BLAS orders sums by matrix size), integer layers equal."""
    from PIL import Image

    from pipeline.io.capture import open_capture

    cap = shared_data / "icon-handheld"
    code, out, err = run_cli("fit", cap, "--out", tmp_path / "icon.zarr", "--scheduler", cluster.scheduler_address,
                             "--chunk", "200", "--basis", "ptm")  # 402 x 395: rows 200, 200, 2; columns 200, 195
    assert code == 0, err
    res = open_result(tmp_path / "icon.zarr")
    assert res.attrs["profile"]["blocks_fitted"] == 3 * 2 and res.attrs["profile"]["ingest"] > 0
    cs = open_capture(cap)
    before = np.stack([np.asarray(Image.open(f).convert("RGB")) for f in cs.files])
    np.testing.assert_array_equal(cs.load(), before)
    ref, info = fit_stack(before, cs.lights, return_info=True)
    assert res.attrs["luminance_scale"] == info["scale"]
    assert tuple(res.attrs["thresholds"]) == info["thresholds"]
    _compare({name: res.read(name) for name in res.layers}, ref)
    # the float32 default against float64: the fitted layers within float32 rounding; the colour is
    # a choice of one image per pixel (the brightest, or the one nearest gamma x max L), which near
    # ties may make otherwise: 537 of 158,790 pixels (0.34 %) here
    ref64 = fit_stack(before, cs.lights, options=FitOptions(dtype="float64"))
    for name in ("coefficients", "g2", "g3", "mean", "variance", "normals"):
        np.testing.assert_allclose(ref[name], ref64[name], rtol=0, atol=2e-6, err_msg=name)
    same_colour = np.all(np.abs(ref["rgb"] - ref64["rgb"]) < 1e-4, axis=0)
    assert same_colour.mean() > 0.99, same_colour.mean()


def test_a_block_reaches_the_kernel_without_a_copy(monkeypatch):
    # map_blocks drops an axis by concatenating the blocks along it, which copies even a single
    # chunk: the fit maps over the (light, channel, row, col) view instead, so a block's samples
    # go from the reader to the kernel as they are (on a 4096^2 x 48 JPEG fit the copies took
    # about 4 s of the tasks' time)
    import dask
    import dask.array.core as core

    rng = np.random.default_rng(3)
    stack = da.from_array(rng.integers(1, 255, (12, 64, 64, 3), dtype=np.uint8), chunks=(12, 32, 32, 3))
    lights = rng.normal(size=(12, 3))
    lights[:, 2] = np.abs(lights[:, 2]) + 1
    lights /= np.linalg.norm(lights, axis=1, keepdims=True)
    calls = []
    real = core.concatenate3
    monkeypatch.setattr(core, "concatenate3", lambda *a, **k: calls.append(1) or real(*a, **k))
    packed, _ = blockwise.fit_blocks_packed(stack, lights, scale=255.0, options=FitOptions())
    pieces = packed.to_delayed(optimize_graph=False).ravel()
    out = dask.compute(*pieces, scheduler="sync")
    assert len(out) == 4 and all(o.shape[1:] == (32, 32) for o in out)
    assert calls == []
