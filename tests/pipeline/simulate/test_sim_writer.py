"""Writing simulations: capture set + truth, and `tessera simulate` on the command line."""

from __future__ import annotations

import json

import numpy as np
import pytest
import tifffile

from pipeline.errors import FormatError, ParameterError
from pipeline.io.capture import open_capture
from pipeline.simulate import load_scene, render, write_simulation


def test_cli_mosaic_writes_uint16_capture_set(tmp_path, run_cli):
    out = tmp_path / "X"
    code, stdout, stderr = run_cli("simulate", "--scene", "mosaic", "--out", out, "--set", "size=[64,64]")
    assert code == 0, stderr
    assert "48 images" in stdout
    tifs = sorted(out.glob("*.tif"))
    assert len(tifs) >= 24
    assert all(tifffile.imread(p).dtype == np.uint16 for p in tifs[:3])
    lp = (out / "lights.lp").read_text().splitlines()
    assert int(lp[0]) == len(tifs) and len(lp) == len(tifs) + 1
    name, *vec = lp[1].split()
    assert (out / name).is_file() and abs(np.linalg.norm(np.array(vec, float)) - 1) < 1e-6
    meta = json.loads((out / "capture.json").read_text())
    assert meta["source"] == "dome:broncolor-48" and meta["encoding"] == "linear"
    cs = open_capture(out)  # the project's reader accepts it
    assert len(cs) == len(tifs) and cs.shape == (64, 64) and cs.bit_depth == 16
    for f in ("normals", "albedo", "gloss", "materials", "lights"):
        assert (out / "truth" / f"{f}.npy").is_file()
    assert np.load(out / "truth" / "normals.npy").shape == (3, 64, 64)
    truth = json.loads((out / "truth" / "truth.json").read_text())
    assert "gold" in truth["materials"].values()


def test_written_images_equal_rendered(tmp_path):
    sim = render(load_scene("leaf", {"size": [40, 48]}))
    out = write_simulation(sim, tmp_path / "leaf")
    cs = open_capture(out)
    assert np.array_equal(cs.load(), sim.images)
    assert np.allclose(cs.lights, sim.lights, atol=1e-9)


def test_existing_output_refused_and_nothing_left(tmp_path, run_cli):
    out = tmp_path / "X"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    code, _, stderr = run_cli("simulate", "--scene", "mosaic", "--out", out, "--set", "size=[32,32]")
    assert code == 2
    assert f"{out}: exists" in stderr and "--overwrite" in stderr and "Traceback" not in stderr
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    assert [p.name for p in tmp_path.iterdir()] == ["X"]  # no temporary sibling left behind


def test_bad_scene_is_one_line_error(tmp_path, run_cli):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "b"\n[surface]\nkind = "mosaic"\ntessera_sise = 5\n')
    out = tmp_path / "out"
    code, _, stderr = run_cli("simulate", "--scene", bad, "--out", out)
    assert code == 2
    assert stderr.strip().count("\n") == 0
    assert f"{bad}: surface.tessera_sise: unknown key" in stderr
    assert not out.exists()
    code, _, stderr = run_cli("simulate", "--scene", "no-such-preset", "--out", out)
    assert code == 2 and "unknown scene 'no-such-preset'" in stderr and "mosaic" in stderr


def test_write_failure_leaves_nothing(tmp_path, monkeypatch):
    import pipeline.simulate.writer as writer

    def boom(folder, truth, info):
        raise OSError("disk full")

    monkeypatch.setattr(writer, "_write_truth", boom)
    with pytest.raises(OSError, match="disk full"):
        write_simulation(render(load_scene("mosaic", {"size": [16, 16]})), tmp_path / "s")
    assert list(tmp_path.iterdir()) == []


def test_overwrite_replaces(tmp_path):
    sim = render(load_scene("mosaic", {"size": [16, 16]}))
    write_simulation(sim, tmp_path / "s")
    with pytest.raises(ParameterError, match="exists; choose a new output path or pass overwrite=True"):
        write_simulation(sim, tmp_path / "s")
    write_simulation(sim, tmp_path / "s", overwrite=True)
    assert len(list((tmp_path / "s").glob("*.tif"))) == len(sim.images)


def test_set_parses_nested_and_strings(tmp_path, run_cli):
    out = tmp_path / "c"
    code, stdout, stderr = run_cli("simulate", "--scene", "mosaic", "--out", out, "--set", "size=[24,24]",
                                   "--set", "lights.dome=flash-18", "--set", "effects.noise=true")
    assert code == 0, stderr
    assert len(list(out.glob("*.tif"))) == 18
    assert "noise" in json.loads((out / "truth" / "truth.json").read_text())["effects"]


def test_json_scene_file(tmp_path):
    path = tmp_path / "s.json"
    path.write_text(json.dumps({"name": "j", "size": [20, 30], "surface": {"kind": "chart"}}))
    scene = load_scene(path)
    assert scene.size == (20, 30) and scene.surface.kind == "chart"
    path.write_text("{oops")
    with pytest.raises(FormatError, match=r"s\.json:1: not valid JSON"):
        load_scene(path)


def test_list_presets_and_missing_out(run_cli):
    code, stdout, _ = run_cli("simulate", "--list")
    assert code == 0 and {"mosaic", "ceiling", "dome-sphere"} <= set(stdout.split())
    code, _, stderr = run_cli("simulate", "--scene", "mosaic")
    assert code == 2 and "--out is missing" in stderr


@pytest.mark.parametrize("fmt, suffix", [("jpeg", ".jpg"), ("png", ".png")])
def test_eight_bit_srgb_sets(tmp_path, fmt, suffix):
    scene = load_scene("mosaic", {"size": [32, 32], "bit_depth": 8, "format": fmt, "encoding": "srgb"})
    sim = render(scene)
    ref = render(load_scene("mosaic", {"size": [32, 32], "encoding": "srgb"}))
    assert sim.images.dtype == np.uint8
    # the 8-bit values are the 16-bit ones scaled by 255 / 65535 (one rounding, 0.5 level + 0.5 of the 16-bit)
    assert np.abs(sim.images.astype(float) - ref.images.astype(float) * 255 / 65535).max() <= 0.51
    out = write_simulation(sim, tmp_path / fmt)
    cs = open_capture(out)
    assert cs.bit_depth == 8 and cs.files[0].suffix == suffix and cs.meta.encoding == "srgb"
    if fmt == "png":
        assert np.array_equal(cs.load(), sim.images)
    else:  # JPEG is lossy (quality 95, chroma subsampled): the luminance stays within a few levels
        grey = cs.load().astype(float).mean(axis=-1) - sim.images.astype(float).mean(axis=-1)
        assert np.abs(grey).mean() < 3


def test_jpeg_needs_eight_bits():
    with pytest.raises(FormatError, match="format = 'jpeg' holds 8-bit images only"):
        load_scene("mosaic", {"format": "jpeg"})


def test_lazy_simulation_writes_the_same_set(tmp_path, run_cli):
    scene = load_scene("coins", {"size": [40, 48], "effects": {"saturation": True, "noise": True}})
    eager = render(scene)
    lazy = render(scene, lazy=True)
    assert lazy.images is None and "saturated" not in lazy.truth  # nothing rendered yet
    out = write_simulation(lazy, tmp_path / "lazy")
    assert np.array_equal(open_capture(out).load(), eager.images)
    assert np.array_equal(np.load(out / "truth" / "saturated.npy"), eager.truth["saturated"])
    code, _, stderr = run_cli("simulate", "--scene", "coins", "--set", "size=[40,48]", "--stream",
                              "--out", tmp_path / "cli")
    assert code == 0, stderr
    assert np.array_equal(open_capture(tmp_path / "cli").load(), render(load_scene("coins", {"size": [40, 48]})).images)
