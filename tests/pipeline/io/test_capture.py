"""Capture sets: every bad input is refused before work, each problem naming its file and line."""

from __future__ import annotations

import json
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import tifffile
from numpy.testing import assert_allclose

from pipeline.errors import CaptureError
from pipeline.io.capture import CaptureMeta, open_capture, write_capture
from pipeline.io.images import read_image
from pipeline.io.lp import read_lp, write_lp

RNG = np.random.default_rng(7)


def _lights(n: int) -> np.ndarray:
    az = np.linspace(0, 2 * np.pi, n, endpoint=False)
    el = np.radians(np.linspace(25, 70, n))
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)


def make_set(tmp_path: Path, *, n: int = 8, shape=(24, 32, 3), dtype=np.uint16, fmt="tiff", name="cap", meta=None) -> Path:
    hi = np.iinfo(dtype).max
    images = [RNG.integers(0, hi, size=shape, dtype=dtype) for _ in range(n)]
    return write_capture(tmp_path / name, images, _lights(n), fmt=fmt, meta=meta)


def lp_of(folder: Path) -> Path:
    return next(folder.glob("*.lp"))


def problems_of(folder: Path) -> list[str]:
    with pytest.raises(CaptureError) as info:
        open_capture(folder)
    return [str(p) for p in info.value.problems]


@pytest.mark.parametrize("dtype,fmt", [(np.uint16, "tiff"), (np.uint8, "tiff"), (np.uint8, "png"),
                                       (np.uint16, "png"), (np.uint8, "jpeg")])
@pytest.mark.parametrize("channels", [1, 3])
def test_round_trip(tmp_path, dtype, fmt, channels):
    folder = make_set(tmp_path, dtype=dtype, fmt=fmt, shape=(24, 32, channels))
    cs = open_capture(folder)
    assert (len(cs), cs.shape, cs.channels, cs.dtype) == (8, (24, 32), channels, np.dtype(dtype))
    assert cs.bit_depth == np.dtype(dtype).itemsize * 8
    assert_allclose(np.linalg.norm(cs.lights, axis=1), 1.0, atol=1e-12)
    img = cs.read(3)
    assert img.shape == (24, 32, channels) and img.dtype == dtype
    if fmt != "jpeg":  # lossless formats give the pixels back exactly
        ref = read_image(cs.files[3])
        assert np.array_equal(img, ref)
    assert cs.load().shape == (8, 24, 32, channels)


def test_missing_image_names_lp_line(tmp_path):
    folder = make_set(tmp_path)
    (folder / "image003.tif").unlink()
    msgs = problems_of(folder)
    assert len(msgs) == 1
    assert msgs[0].startswith(f"{lp_of(folder)}:4:") and "'image003.tif' is listed but missing" in msgs[0]


def test_truncated_tiff_and_jpeg_and_not_an_image(tmp_path):
    folder = make_set(tmp_path, fmt="tiff")
    data = (folder / "image002.tif").read_bytes()
    (folder / "image002.tif").write_bytes(data[: len(data) // 2])
    (folder / "image005.tif").write_text("this is not an image")
    msgs = problems_of(folder)
    assert any(m.startswith(str(folder / "image002.tif")) and "cannot decode" in m for m in msgs), msgs
    assert any(m.startswith(str(folder / "image005.tif")) and "cannot decode" in m for m in msgs), msgs

    jfolder = make_set(tmp_path, fmt="jpeg", dtype=np.uint8, name="jcap")
    data = (jfolder / "image001.jpg").read_bytes()
    (jfolder / "image001.jpg").write_bytes(data[: len(data) // 3])
    msgs = problems_of(jfolder)
    assert len(msgs) == 1 and msgs[0].startswith(str(jfolder / "image001.jpg")) and "truncated" in msgs[0]


@pytest.mark.parametrize("what,replacement,expected", [
    ("size", np.zeros((20, 32, 3), np.uint16), "size 32x20 differs from the rest of the set (32x24)"),
    ("channels", np.zeros((24, 32), np.uint16), "channel count 1 differs from the rest of the set (3)"),
    ("depth", np.zeros((24, 32, 3), np.uint8), "bit depth 8-bit differs from the rest of the set (16-bit)"),
])
def test_inconsistent_images(tmp_path, what, replacement, expected):
    folder = make_set(tmp_path)
    tifffile.imwrite(folder / "image006.tif", replacement)
    msgs = problems_of(folder)
    assert msgs == [f"{folder / 'image006.tif'}: {expected}; every image must match"]


def _edit_lp(folder: Path, line_no: int, new: str | None) -> Path:
    lp = lp_of(folder)
    lines = lp.read_text().splitlines()
    if new is None:
        del lines[line_no - 1]
    else:
        lines[line_no - 1] = new
    lp.write_text("\n".join(lines) + "\n")
    return lp


def test_count_disagrees_with_rows(tmp_path):
    folder = make_set(tmp_path)
    lp = _edit_lp(folder, 1, "9")
    assert problems_of(folder) == [f"{lp}:1: the count line says 9 images but 8 rows follow"]


def test_light_not_finite(tmp_path):
    folder = make_set(tmp_path)
    lp = _edit_lp(folder, 3, "image002.tif nan 0.1 0.9")
    msgs = problems_of(folder)
    assert any(m.startswith(f"{lp}:3:") and "not finite" in m for m in msgs), msgs


def test_light_below_horizon_refused_tiny_negative_clamped(tmp_path):
    folder = make_set(tmp_path)
    lp = _edit_lp(folder, 2, "image001.tif 0.6 0.8 -0.2")
    msgs = problems_of(folder)
    assert any(m.startswith(f"{lp}:2:") and "below the horizon" in m for m in msgs), msgs

    folder2 = make_set(tmp_path, name="cap2")
    lp2 = _edit_lp(folder2, 2, "image001.tif 0.6 0.8 -0.01")
    cs = open_capture(folder2)
    assert cs.lights[0, 2] == 0.0 and abs(np.linalg.norm(cs.lights[0]) - 1) < 1e-12
    assert any(w.startswith(f"{lp2}:2:") and "clamped" in w for w in cs.warnings)


def test_length_off_is_normalised_with_warning(tmp_path):
    folder = make_set(tmp_path)
    lp = _edit_lp(folder, 4, "image003.tif 0.3 0.4 1.2")
    cs = open_capture(folder)
    assert_allclose(cs.lights[2], np.array([0.3, 0.4, 1.2]) / np.linalg.norm([0.3, 0.4, 1.2]), atol=1e-12)
    assert any(w.startswith(f"{lp}:4:") and "normalised" in w for w in cs.warnings)
    # a length off by less than the tolerance (1e-3) is taken silently
    folder2 = make_set(tmp_path, name="cap2")
    _edit_lp(folder2, 4, "image003.tif 0 0 1.0005")
    assert open_capture(folder2).warnings == []


def test_every_problem_reported_at_once(tmp_path):
    folder = make_set(tmp_path)
    (folder / "image008.tif").unlink()
    _edit_lp(folder, 2, "image001.tif inf 0 1")
    _edit_lp(folder, 3, "image002.tif 0.1 0.1 -0.5")
    assert len(problems_of(folder)) == 3


def test_light_file_presence(tmp_path):
    folder = make_set(tmp_path)
    lp_of(folder).unlink()
    assert problems_of(folder) == [f"{folder}: no .lp light file in the capture folder; add one "
                                   "(or estimate the lights with `tessera lights`)"]
    folder2 = make_set(tmp_path, name="cap2")
    (folder2 / "other.lp").write_text(lp_of(folder2).read_text())
    (msg,) = problems_of(folder2)
    assert "more than one .lp light file (lights.lp, other.lp)" in msg


def test_capture_json_problems(tmp_path):
    folder = make_set(tmp_path)
    (folder / "capture.json").write_text('{\n  "source": "free-hand",\n  "spheres": [\n}\n')
    (msg,) = problems_of(folder)
    assert msg.startswith(f"{folder / 'capture.json'}:4:") and "not valid JSON" in msg

    (folder / "capture.json").write_text(json.dumps({"light_gains": [1.0] * 5, "colour": 3}))
    msgs = problems_of(folder)
    assert any("field 'colour'" in m for m in msgs), msgs
    (folder / "capture.json").write_text(json.dumps({"light_gains": [1.0] * 5}))
    assert problems_of(folder) == [f"{folder / 'capture.json'}: field 'light_gains' has 5 entries for 8 lights; "
                                   "give one per light"]


def test_capture_json_read(tmp_path):
    meta = CaptureMeta(source="free-hand", spheres=[{"cx": 10, "cy": 12, "r": 5}],
                       light_positions=[(0, 0, 100)] * 8, notes="rod at 2.5 m")
    cs = open_capture(make_set(tmp_path, meta=meta))
    assert cs.meta.source == "free-hand" and cs.meta.spheres[0].r == 5 and len(cs.meta.light_positions) == 8


def test_lp_paths_from_another_machine_resolve_beside_the_lp(tmp_path):
    folder = make_set(tmp_path)
    lf = read_lp(lp_of(folder))
    write_lp(lp_of(folder), [f"C:\\Users\\rti\\jpeg-exports\\{n}" for n in lf.names], lf.lights)
    cs = open_capture(folder)
    assert cs.files[0] == folder / "image001.tif"


def _peak_reading(folder: Path) -> int:
    tracemalloc.start()
    cs = open_capture(folder)
    for _ in cs.iter_images():
        pass
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak


def test_reading_is_lazy(tmp_path):
    """Opening (with full decode checks) and iterating hold about one image, whatever the set's size."""
    one_image = 256 * 256 * 3 * 2
    small = _peak_reading(make_set(tmp_path, n=6, shape=(256, 256, 3), name="small"))
    large = _peak_reading(make_set(tmp_path, n=30, shape=(256, 256, 3), name="large"))
    # 30 images are 11.8 MB: an eager reader would peak 5x higher on the large set. Decoder buffers
    # take a few images' worth, the same for both sets; allow one image of slack between them.
    assert large < small + one_image, (small, large)
    assert large < 8 * one_image, large


def test_real_icon_capture_reads(shared_data):
    cs = open_capture(shared_data / "icon-handheld")
    assert len(cs) == 72 and cs.shape == (395, 402) and cs.channels == 3 and cs.bit_depth == 8
    assert cs.encoding == "srgb"
    assert np.all(cs.lights[:, 2] >= 0)


def test_cli_check_refuses_with_one_line_per_problem(tmp_path, run_cli):
    folder = make_set(tmp_path)
    (folder / "image002.tif").unlink()
    _edit_lp(folder, 1, "7")
    code, out, err = run_cli("check", folder)
    assert code != 0 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 2, err
    assert all(line.startswith("tessera: error: ") for line in lines)
    assert "Traceback" not in err


def test_cli_check_summary(tmp_path, run_cli):
    code, out, err = run_cli("check", make_set(tmp_path))
    assert code == 0 and "8 images 32x24, 3 channel(s), 16-bit" in out
