"""Each image of a capture is decoded exactly once during `tessera fit` (issue 15), whatever its
format, with several blocks per image; the fit from the decoded stack equals the in-memory fit.

The decodes are counted on the library calls that turn a file into pixels (libjpeg-turbo and
libpng through imagecodecs, tifffile's page and file reads, a raw file's development through
``develop_raw``, with OpenCV's demosaic or LibRaw's, PIL's and OpenCV's decoders) in a cluster whose two workers are threads of this
process, so the counters see the workers' reads. Per file, the one reader's ``read_image`` must
be called once, and the decoder calls must add up to one per file.
"""

from __future__ import annotations

import collections
import logging
import threading

import imagecodecs
import numpy as np
import pytest
import tifffile
from PIL import ImageFile

import pipeline.io.capture as capture_mod
import pipeline.io.images as images_mod
from pipeline.fit import FitOptions, fit_stack
from pipeline.io.capture import open_capture
from pipeline.io.dng import write_dng
from pipeline.io.lp import write_lp
from pipeline.io.result import open_result

try:
    from tests.workers import chunk_data as cd
except ImportError:  # tests/workers is not a package: pytest put its folder on sys.path
    import chunk_data as cd

H, W, N, CHUNK = 40, 36, 8, 16  # 3 x 3 blocks of each image
ATOL = 1e-5
"""Block-wise against in-memory: the fit's working precision is float32, and the two differ only by
which pixels share the numpy path's factorisations, i.e. by float32 rounding (4e-6 seen on masked
16-bit pixels; 1e-6 holds in float64)."""


@pytest.fixture(scope="module")
def threads_cluster():
    from distributed import LocalCluster

    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=":0",
                           silence_logs=logging.ERROR)
    try:
        yield cluster
    finally:
        cluster.close()


def _write_set(folder, fmt: str):
    l = cd.lights(N)
    dtype = np.uint16 if fmt in ("png16", "tiff-zlib", "tiff-tiles", "dng", "dng-ahd") else np.uint8
    imgs = cd.images(H, W, l, dtype=dtype, seed=11)
    folder.mkdir()
    ext = {"jpeg": "jpg", "png8": "png", "png16": "png", "tiff-zlib": "tif", "tiff-tiles": "tif", "dng": "dng",
           "dng-ahd": "dng"}[fmt]
    names = [f"img{i:02d}.{ext}" for i in range(N)]
    for name, img in zip(names, imgs):
        if fmt == "tiff-tiles":
            tifffile.imwrite(folder / name, img, photometric="rgb", tile=(16, 16), compression="zlib")
        elif fmt.startswith("dng"):
            write_dng(folder / name, (img // 4).astype(np.uint16))  # the DNG's white level is 16383
        else:
            images_mod.write_image(folder / name, img)
    write_lp(folder / "lights.lp", names, l)
    return folder


class Counter:
    """Calls per file of ``read_image`` and the total of the decoders' calls (thread-safe)."""

    def __init__(self, monkeypatch):
        self.per_file = collections.Counter()
        self.decoder_calls = collections.Counter()
        self._lock = threading.Lock()
        original = images_mod.read_image

        def read_image(path, *args, **kwargs):
            with self._lock:
                self.per_file[str(path)] += 1
            return original(path, *args, **kwargs)

        monkeypatch.setattr(images_mod, "read_image", read_image)
        monkeypatch.setattr(capture_mod, "read_image", read_image)
        for owner, name in [(imagecodecs, "jpeg8_decode"), (imagecodecs, "png_decode"), (images_mod, "develop_raw"),
                            (tifffile.TiffFile, "asarray"), (tifffile.TiffPage, "asarray"),
                            (tifffile.TiffPage, "aszarr"), (ImageFile.ImageFile, "load")]:
            monkeypatch.setattr(owner, name, self._counted(getattr(owner, name), name))
        import cv2

        monkeypatch.setattr(cv2, "imdecode", self._counted(cv2.imdecode, "cv2.imdecode"))

    def _counted(self, fn, name):
        def wrapper(*args, **kwargs):
            with self._lock:
                self.decoder_calls[name] += 1
            return fn(*args, **kwargs)

        return wrapper


@pytest.mark.parametrize("fmt", ["jpeg", "png8", "png16", "tiff-zlib", "tiff-tiles", "dng", "dng-ahd"])
def test_tessera_fit_decodes_each_image_once(threads_cluster, tmp_path, monkeypatch, run_cli, fmt):
    cap = _write_set(tmp_path / "cap", fmt)
    demosaic = "ahd" if fmt == "dng-ahd" else FitOptions().demosaic  # raw: OpenCV's demosaic, or LibRaw's
    counter = Counter(monkeypatch)
    # --basis ptm: compared below with fit_stack's default (the command's default is rbf)
    code, out, err = run_cli("fit", cap, "--out", tmp_path / "r.zarr", "--scheduler",
                             threads_cluster.scheduler_address, "--chunk", str(CHUNK), "--basis", "ptm",
                             "--demosaic", demosaic)
    assert code == 0, err
    per_file, decoders = dict(counter.per_file), dict(counter.decoder_calls)
    monkeypatch.undo()  # the reference below decodes again
    files = sorted(str(p) for p in cap.iterdir() if p.suffix != ".lp")
    assert per_file == {f: 1 for f in files}, per_file
    # TiffFile.asarray reads through TiffPage.asarray: one decode of a TIFF counts both
    per_decode = 2 if fmt.startswith("tiff") else 1
    assert sum(decoders.values()) == per_decode * N, decoders

    res = open_result(tmp_path / "r.zarr")
    assert res.attrs["profile"]["blocks_fitted"] == 9
    assert not (tmp_path / "r.zarr.stack").exists() and not (tmp_path / "r.zarr.partial").exists()
    cs = open_capture(cap, demosaic=demosaic)
    ref, info = fit_stack(cs.load(), res.lights, options=FitOptions(encoding=cs.encoding, demosaic=demosaic),
                          return_info=True)
    assert res.attrs["luminance_scale"] == info["scale"]  # from the ingest's one read
    for name, value in ref.items():
        got = res.read(name)
        assert np.all(np.isfinite(got)), name
        if np.issubdtype(value.dtype, np.integer):
            np.testing.assert_array_equal(got, value, err_msg=name)
        else:
            np.testing.assert_allclose(got, value, rtol=0, atol=ATOL, err_msg=name)


def test_uncompressed_tiffs_are_mapped_not_decoded(threads_cluster, tmp_path, monkeypatch):
    from workers.fit.run import run_fit

    cap, imgs, l = cd.write_set(tmp_path / "cap", H, W, N, compressed=False)
    counter = Counter(monkeypatch)
    res = open_result(run_fit(cap, tmp_path / "r.zarr", scheduler=threads_cluster.scheduler_address, chunk=CHUNK))
    assert not counter.per_file and not counter.decoder_calls  # rows mapped from the files
    assert "ingest" not in res.attrs["profile"]
