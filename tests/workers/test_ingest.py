"""Ingest: a capture set into zarr v3 (light, y, x, channel), compressed, resumable (issue 5)."""

from __future__ import annotations

import logging
import os

import numpy as np
import pytest
import zarr

from pipeline.errors import CaptureError, FormatError, ParameterError
from workers.capture.ingest import ingest, is_ingested, open_ingested

try:
    from tests.workers import chunk_data as cd
except ImportError:  # tests/workers is not a package: pytest put its folder on sys.path
    import chunk_data as cd


@pytest.fixture(scope="module")
def scheduler():
    with cd.local_cluster(2) as c:
        yield c.scheduler_address


@pytest.mark.parametrize("codec", ["lz4", "zstd", "none"])
@pytest.mark.parametrize("shard", [False, True])
def test_ingest_round_trip(tmp_path, codec, shard, scheduler):
    cap, imgs, lights = cd.write_set(tmp_path / "cap", 45, 38, 8)
    out = ingest(cap, tmp_path / "st.zarr", chunk=16, codec=codec, shard=shard, scheduler=scheduler)
    info = open_ingested(out)
    arr = info.array
    assert arr.shape == imgs.shape and arr.dtype == np.uint16
    assert arr.metadata.dimension_names == ("light", "y", "x", "channel")
    assert arr.chunks == (1, 16, 16, 3)  # one image per chunk: each image written by one task
    assert (arr.shards is not None) == shard
    if shard:
        assert arr.shards == (1, 48, 48, 3)  # one shard (file) per image
    assert [type(c).__name__ for c in arr.compressors] == ([] if codec == "none" else ["BloscCodec"])
    np.testing.assert_array_equal(arr[...], imgs)  # lossless: exact
    np.testing.assert_allclose(info.lights, lights, atol=1e-6)  # the .lp stores 6 decimals
    assert info.max_m == imgs.astype(np.float64).mean(axis=-1).max()  # exact for 16-bit input
    assert is_ingested(out) and not (tmp_path / "st.zarr.partial").exists()


def test_interrupted_ingest_resumes_from_verified_images(tmp_path, caplog, scheduler):
    cap, imgs, _ = cd.write_set(tmp_path / "cap", 70, 33, 8)
    out = tmp_path / "st.zarr"
    ingest(cap, out, chunk=16, stop_after_images=3, scheduler=scheduler)  # 8 images; stop after 3
    partial = tmp_path / "st.zarr.partial"
    assert not out.exists() and partial.exists()
    record = zarr.open_group(str(partial), mode="r").attrs["tessera_ingest"]
    done = sorted(record["images"], key=int)
    assert len(done) == 3 and record["complete"] is False
    # damage one recorded image on disk: its record must not be trusted
    victim = sorted(p for p in (partial / "stack" / "c" / done[0]).rglob("*") if p.is_file())[0]
    victim.write_bytes(b"\0" * 10)
    with caplog.at_level(logging.INFO, logger="workers.capture.ingest"):
        ingest(cap, out, chunk=16, scheduler=scheduler)
    text = caplog.text
    assert f"image {done[0]} of" in text and "writing it again" in text
    assert "2 of 8 images already written and verified" in text
    np.testing.assert_array_equal(open_ingested(out).array[...], imgs)


def test_changed_input_restarts_the_ingest(tmp_path, caplog, scheduler):
    cap, imgs, _ = cd.write_set(tmp_path / "cap", 40, 20, 8)
    out = tmp_path / "st.zarr"
    ingest(cap, out, chunk=16, stop_after_images=1, scheduler=scheduler)
    img = sorted(cap.glob("*.tif"))[0]
    st = img.stat()
    os.utime(img, ns=(st.st_atime_ns, st.st_mtime_ns + 10_000_000))  # the source changed since
    with caplog.at_level(logging.WARNING, logger="workers.capture.ingest"):
        ingest(cap, out, chunk=16, scheduler=scheduler)
    assert "made from other inputs or options; starting again" in caplog.text
    np.testing.assert_array_equal(open_ingested(out).array[...], imgs)


@pytest.mark.parametrize("compressed", [True, False])
def test_capture_stack_reads_regions(tmp_path, compressed):
    from pipeline.io.capture import open_capture

    cap, imgs, _ = cd.write_set(tmp_path / "cap", 50, 41, 7, compressed=compressed)
    cs = open_capture(cap)
    assert cs.row_mapped == (not compressed)
    stack = cs.stack()
    np.testing.assert_array_equal(stack[:, 13:29, 5:40], imgs[:, 13:29, 5:40])
    np.testing.assert_array_equal(stack[2:5, :, 40:], imgs[2:5, :, 40:])
    np.testing.assert_array_equal(stack[:, 1::3, ::4], imgs[:, 1::3, ::4])  # a strided sample (rbf's)
    np.testing.assert_array_equal(stack[:, 49:50:7], imgs[:, 49:50:7])
    np.testing.assert_array_equal(cs.read_rows(3, slice(0, 50), slice(0, 41)), imgs[3])


def test_ingest_8bit(tmp_path, scheduler):
    cap, imgs, _ = cd.write_set(tmp_path / "cap", 30, 30, 7, dtype=np.uint8)
    info = open_ingested(ingest(cap, tmp_path / "st.zarr", chunk=512, scheduler=scheduler))
    assert info.array.dtype == np.uint8 and info.array.chunks == (1, 30, 30, 3)
    np.testing.assert_array_equal(info.array[...], imgs)


def test_ingest_refuses_bad_options(tmp_path):
    cap, _, _ = cd.write_set(tmp_path / "cap", 20, 20, 7)
    with pytest.raises(ParameterError, match="--chunk 0: must be a positive"):
        ingest(cap, tmp_path / "a.zarr", chunk=0)
    with pytest.raises(ParameterError, match="--codec 'gzip': choose one of lz4, zstd, none"):
        ingest(cap, tmp_path / "a.zarr", codec="gzip")
    (tmp_path / "b.zarr").mkdir()
    with pytest.raises(ParameterError, match="b.zarr exists; choose another --out or pass --overwrite"):
        ingest(cap, tmp_path / "b.zarr")
    with pytest.raises(CaptureError, match="no such capture folder"):
        ingest(tmp_path / "missing", tmp_path / "c.zarr")
    with pytest.raises(FormatError, match="not an ingested capture"):
        open_ingested(cap)


def test_ingest_names_a_truncated_image(tmp_path, scheduler):
    cap, _, _ = cd.write_set(tmp_path / "cap", 40, 40, 7)
    bad = sorted(cap.glob("*.tif"))[3]
    bad.write_bytes(bad.read_bytes()[: bad.stat().st_size // 2])
    with pytest.raises(CaptureError, match=bad.name):
        ingest(cap, tmp_path / "st.zarr", scheduler=scheduler)
    assert not (tmp_path / "st.zarr").exists()


def test_cli_ingest(tmp_path, run_cli):
    cap, imgs, _ = cd.write_set(tmp_path / "cap", 33, 20, 7)
    code, out, err = run_cli("ingest", cap, "--out", tmp_path / "st.zarr", "--chunk", "16", "--codec", "zstd")
    assert code == 0, err
    assert "wrote" in out
    np.testing.assert_array_equal(open_ingested(tmp_path / "st.zarr").array[...], imgs)
    code, out, err = run_cli("ingest", cap, "--out", tmp_path / "x.zarr", "--codec", "brotli")
    assert code == 2 and "--codec 'brotli': choose one of lz4, zstd, none" in err


@pytest.mark.parametrize("layout", ["rgb16", "big_endian", "rgba", "grey8", "strips", "zlib", "planar", "tiles"])
def test_tiff_rows_are_read_from_the_file_as_tifffile_decodes_them(tmp_path, layout):
    """The row maps of uncompressed TIFFs (the fit's reads) give tifffile's pixels, in every
    layout they take; the other layouts are left to the general path (no strip)."""
    import tifffile

    from pipeline.io.tiff import tiff_strip, with_rows

    rng = np.random.default_rng(5)
    shape, kw = {
        "rgb16": ((37, 29, 3), {}), "big_endian": ((37, 29, 3), {"byteorder": ">"}),
        "rgba": ((37, 29, 4), {"extrasamples": ["unassalpha"]}), "grey8": ((37, 29), {}),
        "strips": ((37, 29, 3), {"rowsperstrip": 4}), "zlib": ((37, 29, 3), {"compression": "zlib"}),
        "planar": ((3, 37, 29), {"planarconfig": "separate"}), "tiles": ((64, 48, 3), {"tile": (16, 16)}),
    }[layout]
    dtype = np.uint8 if layout == "grey8" else np.uint16
    img = rng.integers(0, np.iinfo(dtype).max, size=shape, dtype=dtype)
    path = str(tmp_path / f"{layout}.tif")
    tifffile.imwrite(path, img, photometric="minisblack" if img.ndim == 2 or layout == "planar" else "rgb", **kw)
    strip = tiff_strip(path)
    if layout in ("zlib", "planar", "tiles"):
        assert strip is None
        return
    decoded = tifffile.imread(path)
    decoded = decoded[..., None] if decoded.ndim == 2 else decoded
    for rows, cols in [(range(0, 37), slice(None)), (range(5, 6), slice(3, 20)), (range(30, 37), slice(28, 29)),
                       (range(7, 7), slice(None))]:
        got = with_rows(path, strip, rows, lambda v, cols=cols: np.array(v[:, cols, :3], dtype=dtype))
        np.testing.assert_array_equal(got, decoded[rows.start:rows.stop, cols, :3])


def test_image_max_mean_is_the_image_maximum(tmp_path):
    from pipeline.io.capture import open_capture
    from workers.fit.input import image_max_mean

    cap, imgs, _ = cd.write_set(tmp_path / "cap", 45, 31, 7, compressed=False)
    cs = open_capture(cap)
    for i in range(7):
        want = imgs[i].astype(np.float64).mean(-1).max()
        assert image_max_mean(cs, i, compiled=False) == pytest.approx(want, rel=1e-15)
        assert image_max_mean(cs, i) == pytest.approx(want, rel=1e-15)


class _Decoded:
    """A capture whose image ``i`` is all ``i``; each read noted (an event per image)."""

    def __init__(self, n: int):
        import threading

        self.started = [threading.Event() for _ in range(n)]

    def read(self, i: int) -> np.ndarray:
        self.started[i].set()
        return np.full((4, 5, 3), i, np.uint8)


def test_a_scratch_stack_image_is_written_while_the_next_is_decoded():
    """Into the fit's scratch stack, a task's image is written while the next one is decoded
    (the write of a direct-I/O stack waits for the device): each write below waits for the next
    image's decode to start, which a task writing before decoding on would never do."""
    from pipeline.luminance import max_mean_channel
    from workers.capture.tasks import ingest_images

    max_mean_channel(np.zeros((2, 2, 3), np.uint8))  # its compiled code loaded before the clock below runs
    capture, written = _Decoded(4), {}

    class Store:
        def write(self, i, img):
            if i + 1 < 4:
                assert capture.started[i + 1].wait(20), f"image {i + 1} was not decoded while image {i} was written"
            written[i] = img.copy()

    records = ingest_images(capture, [0, 1, 2, 3], Store())
    assert [r["i"] for r in records] == [0, 1, 2, 3]
    assert [r["max_m"] for r in records] == [0.0, 1.0, 2.0, 3.0]
    assert all({"crc32", "decode_s", "write_s"} <= set(r) for r in records)
    assert sorted(written) == [0, 1, 2, 3] and all((written[i] == i).all() for i in written)


def test_a_failed_scratch_stack_write_fails_its_task():
    from workers.capture.tasks import ingest_images

    class Store:
        def write(self, i, img):
            if i == 1:
                raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        ingest_images(_Decoded(3), [0, 1, 2], Store())


def test_a_failed_decode_fails_its_task_once_the_write_in_flight_has_ended():
    import time

    from workers.capture.tasks import ingest_images

    class Capture(_Decoded):
        def read(self, i):
            if i == 2:
                raise OSError("image 2 is damaged")
            return super().read(i)

    ended = []

    class Store:
        def write(self, i, img):
            time.sleep(0.3 if i == 1 else 0)  # still writing image 1 when image 2 fails
            ended.append(i)

    with pytest.raises(OSError, match="image 2 is damaged"):
        ingest_images(Capture(3), [0, 1, 2], Store())
    assert ended == [0, 1]


def test_scratch_stack_tasks_take_several_images_and_a_store_one():
    from workers.capture.tasks import SCRATCH_IMAGES_PER_TASK, task_images

    todo = [0, 2, 3, 5, 6, 7, 8, 9, 11]
    groups = task_images(todo, "tiles")
    assert [i for g in groups for i in g] == todo
    assert max(len(g) for g in groups) == SCRATCH_IMAGES_PER_TASK > 1
    assert task_images(todo, "zarr") == [[i] for i in todo]
