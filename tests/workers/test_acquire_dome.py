"""Dome sessions through pyusb on simulated devices (workers.acquire.simusb): the dome controller
and the PTP camera are reached through our own ``usb.backend.IBackend``; the camera's photographs
are rendered by the simulator under the LED the dome lit."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.errors import DeviceError
from pipeline.io.capture import open_capture
from workers.acquire.dome import load_dome, write_dome
from workers.acquire.ptp import PtpCamera
from workers.acquire.session import run_dome_session
from workers.acquire.simusb import SimBackend

SCENE = {"size": [40, 56], "lights": {"dome": "flash-18"}}  # 18 LEDs, small frames
N = 18


def backend(**faults) -> SimBackend:
    return SimBackend.dome_and_camera("mosaic", SCENE, **faults)


def dome_file(tmp_path, be, **fields):
    gains = [round(1.0 + 0.01 * i, 4) for i in range(N)]
    return load_dome(write_dome(tmp_path / "flash.toml", "flash-18", be.bench.directions, settle_ms=0,
                                gains=gains, **fields))


def session(dome, be, out, **kw):
    return run_dome_session(dome, out, driver=dome.driver(be), camera=PtpCamera(backend=be), encoding="linear", **kw)


def one_line(message: str) -> None:
    assert "\n" not in message.strip() and "Traceback" not in message


def test_full_session_is_a_capture_set_that_check_accepts_and_fit_fits(tmp_path, run_cli):
    be = backend()
    dome = dome_file(tmp_path, be)
    report = session(dome, be, tmp_path / "set")
    assert (report.kept, report.flagged, report.retakes) == (N, [], 0)
    # a dark frame first, then every LED once, in order
    assert be.bench.fired == [None] + list(range(N))
    cs = open_capture(tmp_path / "set")
    assert cs.names == [f"led{i + 1:03d}.tif" for i in range(N)]
    np.testing.assert_allclose(cs.lights, dome.directions, atol=1e-12)
    assert cs.meta.source == "dome:flash-18"
    assert cs.meta.light_gains == dome.config.gains
    state = json.loads((tmp_path / "set" / "acquisition.json").read_text())
    assert state["complete"] and all(s["status"] == "ok" for s in state["shots"])
    # each photograph is the simulator's image of its LED
    from pipeline.simulate.renderer import render_capture

    sim = render_capture(be.bench.scene, be.bench.maps, be.bench.directions[3:4], be.bench.source,
                         exposure=be.bench.exposure)
    np.testing.assert_array_equal(cs.read(3), sim.images[0])

    code, out, err = run_cli("check", tmp_path / "set")
    assert code == 0, err
    assert f"{N} images 56x40" in out and "source dome:flash-18" in out
    code, out, err = run_cli("fit", tmp_path / "set", "--out", tmp_path / "r.zarr")
    assert code == 0, err
    from pipeline.io.result import open_result

    res = open_result(tmp_path / "r.zarr")
    np.testing.assert_allclose(np.array(res.attrs["lights"]), dome.directions, atol=1e-9)
    normals = np.asarray(res.array("normals"))
    assert np.isfinite(normals).all()


def test_unplug_mid_session_then_resume(tmp_path):
    be = backend(unplug_after=7)
    dome = dome_file(tmp_path, be)
    with pytest.raises(DeviceError, match=r"unplugged during the session: plug it back in and run the same "
                                          r"command again to resume \(7 of 18 photographs are kept in ") as err:
        session(dome, be, tmp_path / "set")
    one_line(str(err.value))
    assert err.value.kind == "unplugged"
    part = open_capture(tmp_path / "set")  # what was taken is a valid capture set
    assert len(part) == 7
    assert not json.loads((tmp_path / "set" / "acquisition.json").read_text())["complete"]
    with pytest.raises(DeviceError, match="no USB device 1209:7e57 found: plug it in"):
        session(dome, be, tmp_path / "set")  # still unplugged: refused at once, nothing lost
    assert len(open_capture(tmp_path / "set")) == 7

    be.replug()
    before = len(be.bench.fired)
    report = session(dome, be, tmp_path / "set")
    assert report.resumed_from == 7 and report.kept == N
    assert be.bench.fired[before:] == [None] + list(range(7, N))  # only the LEDs not yet taken
    cs = open_capture(tmp_path / "set")
    np.testing.assert_allclose(cs.lights, dome.directions, atol=1e-12)


def test_resume_through_the_command_line(tmp_path, run_cli, monkeypatch):
    monkeypatch.chdir(tmp_path)
    sim = ["--simulate", "mosaic", "--set", "size=[40,56]", "--set", "lights.dome=flash-18", "--dome", "d.toml"]
    code, out, err = run_cli("acquire", "dome", *sim, "--out", "set", "--simulate-fault", "unplug:5")
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tessera: error: dome 'flash-18'") and "unplugged" in lines[0]
    assert len(open_capture(tmp_path / "set")) == 5
    code, out, err = run_cli("acquire", "dome", *sim, "--out", "set")
    assert code == 0, err
    assert "wrote 18 of 18 photographs" in out and "resumed after 5" in out
    assert len(open_capture(tmp_path / "set")) == N


def test_stuck_led_is_retaken_then_flagged(tmp_path):
    be = backend(stuck={4})
    dome = dome_file(tmp_path, be)
    report = session(dome, be, tmp_path / "set", retakes=2)
    assert report.flagged == [5] and report.retakes == 2 and report.kept == N - 1
    assert be.bench.fired.count(None) == 1 + 3  # the dark frame, then LED 5 three times
    assert any(w.startswith("LED 5: dark: ") and "the light did not fire" in w for w in report.warnings)
    cs = open_capture(tmp_path / "set")
    assert "led005.tif" not in cs.names and len(cs) == N - 1
    np.testing.assert_allclose(cs.lights, np.delete(dome.directions, 4, axis=0), atol=1e-12)
    assert len(cs.meta.light_gains) == N - 1 and 1.04 not in cs.meta.light_gains
    assert "LED 5 flagged (left out): dark" in cs.meta.notes
    shot = json.loads((tmp_path / "set" / "acquisition.json").read_text())["shots"][4]
    assert (shot["led"], shot["status"], shot["attempts"], shot["file"]) == (5, "flagged", 3, None)


def test_permission_denied_names_the_udev_rule(tmp_path, run_cli, monkeypatch):
    from pathlib import Path

    be = backend(permission=True)
    dome = dome_file(tmp_path, be)
    with pytest.raises(DeviceError, match=r"permission denied: install the udev rule "
                                          r"deploy/udev/70-tessera-acquire.rules") as err:
        session(dome, be, tmp_path / "set")
    one_line(str(err.value))
    assert err.value.kind == "permission"
    assert not (tmp_path / "set").exists()  # refused before the first photograph: nothing written
    rule = Path(__file__).resolve().parents[2] / "deploy" / "udev" / "70-tessera-acquire.rules"
    assert 'ATTR{idVendor}=="1209", ATTR{idProduct}=="7e57"' in rule.read_text()

    monkeypatch.chdir(tmp_path)
    code, out, err = run_cli("acquire", "dome", "--simulate", "mosaic", "--set", "size=[40,56]", "--dome", "d.toml",
                             "--out", "set2", "--simulate-fault", "permission")
    assert code == 2 and len(err.strip().splitlines()) == 1 and "permission denied" in err
    assert not (tmp_path / "set2").exists()


def test_timeout_is_one_line_and_resumable(tmp_path):
    be = backend()
    dome = dome_file(tmp_path, be)
    driver = dome.driver(be)
    driver.timeout_ms = 40
    driver.open()
    be.hang = True  # the firmware stops answering
    with pytest.raises(DeviceError, match=r"no answer within 40 ms \(timeout\): check its cable and power, then "
                                          r"run the same command again to resume") as err:
        driver.led_on(0)
    one_line(str(err.value))
    assert err.value.kind == "timeout"
    driver.close()
    be.hang = False
    assert session(dome, be, tmp_path / "set").kept == N


def test_no_device_and_a_wrong_dome_file(tmp_path):
    be = backend()
    dome = dome_file(tmp_path, be)
    with pytest.raises(DeviceError, match=r"dome 'flash-18': no USB device 1209:7e57 found: plug it in"):
        session(dome, SimBackend([]), tmp_path / "set")
    other = load_dome(write_dome(tmp_path / "other.toml", "other", be.bench.directions[:12]))
    from pipeline.errors import ParameterError

    with pytest.raises(ParameterError, match=r"other.toml: calibration other.lp has 12 LEDs, the controller drives 18"):
        session(other, be, tmp_path / "set")
    assert not (tmp_path / "set").exists()


def test_ptp_capture_downloads_and_deletes(tmp_path):
    import io

    import tifffile

    be = backend()
    dome = dome_file(tmp_path, be).driver(be)
    with dome, PtpCamera(backend=be) as cam:
        dome.led_on(2, brightness=0.5)
        assert dome.status().lit == 2
        shot = cam.capture()
        dome.all_off()
        assert dome.status().state == "idle"
    image = tifffile.imread(io.BytesIO(shot.data))
    assert shot.filename.endswith(".TIF") and image.shape == (40, 56, 3)
    assert be.devices[1].objects == {}  # DeleteObject after the download
    full = be.bench
    full.light(2, 1.0)
    brighter = full.photograph()
    np.testing.assert_allclose(image.mean(), 0.5 * brighter.mean(), rtol=0.01)


def test_resume_takes_a_mended_led_again_and_refuses_a_changed_camera(tmp_path):
    be = backend(stuck={4})
    dome = dome_file(tmp_path, be)
    assert session(dome, be, tmp_path / "set", retakes=0).flagged == [5]
    be.devices[0].stuck.clear()  # the loose LED is mended
    report = session(dome, be, tmp_path / "set")
    assert report.kept == N and report.flagged == [] and report.resumed_from == N - 1
    cs = open_capture(tmp_path / "set")
    assert cs.names[4] == "led005.tif" and len(cs) == N
    np.testing.assert_allclose(cs.lights, dome.directions, atol=1e-12)

    be2 = backend(unplug_after=3)
    with pytest.raises(DeviceError):
        session(dome, be2, tmp_path / "set2")
    be2.replug()
    photograph = be2.bench.photograph
    be2.bench.photograph = lambda: photograph()[:, :40]  # someone changed the camera's image size
    with pytest.raises(DeviceError, match=r"camera: the photograph of LED 4 is 40x40, the set's are 56x40: put the "
                                          r"camera back to the session's settings and run the same command again"):
        session(dome, be2, tmp_path / "set2")
    assert len(open_capture(tmp_path / "set2")) == 3


def test_timeout_through_the_command_line(tmp_path, run_cli, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, out, err = run_cli("acquire", "dome", "--simulate", "mosaic", "--set", "size=[40,56]", "--dome", "d.toml",
                             "--out", "set", "--simulate-fault", "timeout")
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tessera: error: dome 'broncolor-48'")
    assert "no answer within 1000 ms (timeout)" in lines[0] and "run the same command again to resume" in lines[0]
    assert not (tmp_path / "set").exists()


def test_camera_without_object_added_times_out(tmp_path):
    be = backend()
    cam = be.devices[1]
    original = cam.bulk_out

    def no_event(data):
        original(data)
        cam.events.clear()  # the camera never reports the new object (autofocus failed)

    cam.bulk_out = no_event
    with PtpCamera(backend=be, capture_timeout_s=0.3) as camera:
        with pytest.raises(DeviceError, match=r"camera: no ObjectAdded event within 0.3 s of InitiateCapture "
                                              r"\(timeout\)") as err:
            camera.capture()
    assert err.value.kind == "timeout"
