"""``tessera calibrate``: dome gains from a white target, reused on another set; white; exposure."""

from __future__ import annotations

import json

import numpy as np
import tifffile

from pipeline.io.capture import open_capture
from pipeline.simulate import load_scene, render, write_simulation
from pipeline.simulate.scene import scene_from_dict

SPREAD = {"light_spread": {"intensity": 0.1, "colour": 0.05}}


def test_dome_calibration_reused_on_another_set(tmp_path, run_cli):
    # the same dome (same LEDs: same scene seed for the simulator's per-LED gains), two sessions
    white = render(scene_from_dict({"seed": 1, "size": [32, 32], "surface": {"kind": "flat", "material": "white"},
                                    "lights": {"kind": "dome", "dome": "broncolor-48"}, "effects": SPREAD}))
    mosaic = render(load_scene("mosaic", {"seed": 1, "size": [48, 48], "effects": SPREAD}))
    assert np.allclose(white.truth["light_gains"], mosaic.truth["light_gains"])
    write_simulation(white, tmp_path / "white")
    write_simulation(mosaic, tmp_path / "mosaic")
    dome = tmp_path / "domes" / "b48.json"
    code, out, err = run_cli("calibrate", "dome", tmp_path / "white", "--out", dome)
    assert code == 0, err
    assert "dome broncolor-48: 48 lights" in out
    assert json.loads(dome.read_text())["format"] == "tessera-dome-calibration/1"
    code, out, err = run_cli("calibrate", "apply", tmp_path / "mosaic", "--dome", dome)
    assert code == 0, err
    gains = np.asarray(open_capture(tmp_path / "mosaic").meta.light_gains)
    corrected = gains * mosaic.truth["light_gains"]
    # every LED equal after the gains (16-bit rounding of the white target: 2e-4)
    np.testing.assert_allclose(corrected / corrected.mean(axis=0), 1.0, atol=2e-4)


def test_apply_refuses_another_dome(tmp_path, run_cli):
    white = render(scene_from_dict({"size": [16, 16], "surface": {"kind": "flat", "material": "white"},
                                    "lights": {"kind": "dome", "dome": "flash-18"}}))
    write_simulation(white, tmp_path / "white")
    code, _, err = run_cli("calibrate", "dome", tmp_path / "white", "--out", tmp_path / "d.json")
    assert code == 0, err
    write_simulation(render(load_scene("mosaic", {"size": [16, 16]})), tmp_path / "set48")
    code, _, err = run_cli("calibrate", "apply", tmp_path / "set48", "--dome", tmp_path / "d.json")
    assert code == 2
    assert "48 images, but the dome calibration" in err and "has 18 lights; use the calibration of this set's dome" in err
    assert open_capture(tmp_path / "set48").meta.light_gains is None  # nothing written


def test_white_needs_a_region(tmp_path, run_cli):
    write_simulation(render(load_scene("mosaic", {"size": [16, 16]})), tmp_path / "cap")
    code, _, err = run_cli("calibrate", "white", tmp_path / "cap")
    assert code == 2
    assert "no white region; give --region X Y W H or set white_region in capture.json" in err


def test_white_from_capture_json_region(tmp_path, run_cli):
    sim = render(load_scene("dome-sphere", {"size": [64, 256], "spheres": []}))
    write_simulation(sim, tmp_path / "cap")
    assert open_capture(tmp_path / "cap").meta.white_region is not None
    code, out, err = run_cli("calibrate", "white", tmp_path / "cap", "--write")
    assert code == 0, err
    wb = np.array([float(v) for v in out.split("\n")[0].split()[2:]])
    np.testing.assert_allclose(wb, 1.0, atol=2e-3)  # a grey patch under white light: no cast
    assert len(open_capture(tmp_path / "cap").meta.light_gains) == len(sim.images)


def test_exposure_flags_and_corrects(tmp_path, run_cli):
    sim = render(load_scene("mosaic", {"size": [48, 48], "effects": {"noise": {}}}))
    cap = write_simulation(sim, tmp_path / "cap") or tmp_path / "cap"
    for i, factor in ((4, 1.5), (33, 0.6)):
        img = tifffile.imread(tmp_path / "cap" / sim.names[i]).astype(np.float64) * factor
        tifffile.imwrite(tmp_path / "cap" / sim.names[i], np.clip(img, 0, 65535).astype(np.uint16))
    code, out, err = run_cli("calibrate", "exposure", tmp_path / "cap")
    assert code == 0, err
    assert "2 flagged" in out and f"{sim.names[4]}: +0.5" in out and f"{sim.names[33]}: -0.7" in out
    code, out, err = run_cli("calibrate", "exposure", tmp_path / "cap", "--write")
    assert code == 0 and "wrote" in out
    code, out, err = run_cli("calibrate", "exposure", tmp_path / "cap")
    assert "0 flagged" in out  # measured after the gains written: the set is consistent now


def test_dome_store_reused_by_name(tmp_path, run_cli, monkeypatch):
    monkeypatch.setenv("TESSERA_DOMES_DIR", str(tmp_path / "store"))
    white = render(scene_from_dict({"seed": 3, "size": [16, 16], "surface": {"kind": "flat", "material": "white"},
                                    "lights": {"kind": "dome", "dome": "broncolor-48"}, "effects": SPREAD}))
    write_simulation(white, tmp_path / "white")
    code, out, err = run_cli("calibrate", "dome", tmp_path / "white")  # capture.json says dome:broncolor-48
    assert code == 0, err
    assert (tmp_path / "store" / "broncolor-48.json").exists()
    sets = [render(load_scene("mosaic", {"seed": 3, "size": [16, 16], "effects": SPREAD})) for _ in range(2)]
    for k, sim in enumerate(sets):  # every set of that dome, without naming the file
        write_simulation(sim, tmp_path / f"set{k}")
        code, out, err = run_cli("calibrate", "apply", tmp_path / f"set{k}")
        assert code == 0, err
        g = np.asarray(open_capture(tmp_path / f"set{k}").meta.light_gains) * sim.truth["light_gains"]
        np.testing.assert_allclose(g / g.mean(axis=0), 1.0, atol=5e-4)
    write_simulation(render(load_scene("mosaic", {"size": [16, 16], "lights": {"dome": "poly-58"}})), tmp_path / "poly")
    code, _, err = run_cli("calibrate", "apply", tmp_path / "poly")
    assert code == 2 and "no stored calibration of dome:poly-58" in err
