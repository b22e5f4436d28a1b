"""Free-hand sessions: a folder watched while images arrive, the sphere found once and tracked,
light directions from its highlights, and the coverage warning (one-sided, too sparse)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from pipeline.io.capture import open_capture
from pipeline.lights import angular_error
from pipeline.simulate.lights import dome_lights
from workers.acquire.coverage import coverage, write_coverage_png
from workers.acquire.folder import FolderWatcher
from workers.acquire.freehand import run_watch

SIZE, SPHERE = 128, {"cx": 84.0, "cy": 84.0, "r": 36.0}


def lights_at(az_deg, el_deg) -> np.ndarray:
    az, el = np.radians(az_deg), np.radians(el_deg)
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)


def simulate(directions, seed=0):
    from pipeline.simulate import load_scene, render

    scene = load_scene("mosaic", {"size": [SIZE, SIZE], "seed": seed, "spheres": [SPHERE],
                                  "lights": {"kind": "list", "directions": np.asarray(directions).tolist()}})
    return render(scene)


@pytest.fixture(scope="module")
def one_sided():
    rng = np.random.default_rng(3)
    return simulate(lights_at(rng.uniform(-50, 50, 12), rng.uniform(25, 70, 12)), seed=1)


@pytest.fixture(scope="module")
def other_side():
    rng = np.random.default_rng(4)
    return simulate(lights_at(rng.uniform(60, 300, 24), rng.uniform(20, 75, 24)), seed=2)


def arrive(folder, sim, prefix: str, pause: float = 0.05):
    """A camera's software saving the images one at a time, each written in two halves."""
    import io

    import tifffile

    def run():
        for i, image in enumerate(sim.images):
            buf = io.BytesIO()
            tifffile.imwrite(buf, image, photometric="rgb")
            data = buf.getvalue()
            path = folder / f"{prefix}{i + 1:03d}.tif"
            with open(path, "wb") as fh:
                fh.write(data[: len(data) // 2])
                fh.flush()
                time.sleep(pause)
                fh.write(data[len(data) // 2:])
    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def test_watcher_takes_a_file_only_once_it_is_complete(tmp_path):
    import io

    import tifffile

    (tmp_path / "old.tif").write_bytes(b"there before")
    w = FolderWatcher(tmp_path, settle_s=0.05)
    buf = io.BytesIO()
    tifffile.imwrite(buf, np.full((16, 16, 3), 1000, np.uint16), photometric="rgb")
    data = buf.getvalue()
    (tmp_path / "img.tif").write_bytes(data[:200])  # the camera software is still writing
    (tmp_path / ".img2.tif.part").write_bytes(data)  # a partial download name
    assert w.poll() == []  # first seen
    time.sleep(0.1)
    assert w.poll() == []  # unchanged for longer than settle_s, but not a whole image yet: not taken
    with open(tmp_path / "img.tif", "ab") as fh:
        fh.write(data[200:])
    assert w.poll() == []  # it just changed: wait for it to settle
    time.sleep(0.1)
    assert w.poll() == [tmp_path / "img.tif"]
    (tmp_path / ".img2.tif.part").rename(tmp_path / "img2.tif")
    time.sleep(0.1)
    w.poll()
    time.sleep(0.1)
    assert w.poll() == [tmp_path / "img2.tif"]
    assert w.poll() == []  # each file once


def test_coverage_rules():
    dome = coverage(dome_lights("broncolor-48"))
    assert dome.warnings == [] and dome.enough and dome.condition < 2
    side = coverage(lights_at(np.linspace(-40, 40, 30), np.tile([30.0, 50.0, 70.0], 10)))
    assert side.one_sided and side.warnings[0].startswith("one-sided: no light in the 280 deg of azimuth from 40 to 320")
    assert not side.enough
    few = coverage(lights_at([0, 120, 240, 60, 180], [40, 40, 40, 60, 60]))
    assert not few.one_sided and few.sparse and "too sparse for ptm: 5 lights for its 6 terms" in few.warnings[0]
    # all round but on one elevation ring: the PTM's matrix is rank deficient (lu^2 + lv^2 is constant)
    ring = coverage(lights_at(np.arange(7.5, 360, 15), np.full(24, 45.0)))
    assert not ring.one_sided and ring.sparse and ring.rank == 5
    assert "too sparse for ptm: the fit's condition number" in ring.warnings[0]
    two = coverage(lights_at(np.arange(0, 360, 15), np.repeat([30.0, 60.0], 12)))  # two rings: well posed
    assert two.warnings == [] and two.rank == 6 and two.condition < 10
    assert ring.counts[1].tolist() == [3] * 8 and ring.missing == [(0, s) for s in range(8)] + [(2, s) for s in range(8)]


def test_the_one_sided_rule_at_its_limit_does_not_flip_with_rounding(monkeypatch):
    import workers.acquire.coverage as cov_mod

    # five lights 60 deg apart leave a gap of 120 deg, as computed (120 or one ulp either side)
    five = lights_at([0, 60, 120, 180, 240], [40, 40, 40, 60, 60])
    assert abs(coverage(five).largest_gap - 120.0) < 1e-9 and not coverage(five).one_sided
    real = cov_mod._largest_gap
    for gap in (np.nextafter(120.0, 0.0), 120.0, np.nextafter(120.0, 360.0)):
        monkeypatch.setattr(cov_mod, "_largest_gap", lambda az, g=gap: (float(g), real(az)[1]))
        assert not coverage(five).one_sided, gap
    monkeypatch.setattr(cov_mod, "_largest_gap", lambda az: (120.001, real(az)[1]))
    assert coverage(five).one_sided  # a thousandth of a degree over is over


def test_free_hand_session_warns_when_one_sided_and_clears_when_hemispherical(tmp_path, one_sided, other_side):
    cam = tmp_path / "camera"
    cam.mkdir()
    png = tmp_path / "coverage.png"
    seen = []
    writer = arrive(cam, one_sided, "a")
    # existing=True: the writer may be ahead of the watcher's start (the folder was empty before it)
    report = run_watch(cam, tmp_path / "set", png=png, max_images=12, idle_s=30, poll_s=0.05, settle_s=0.1,
                       encoding="linear", existing=True, on_update=lambda cov, msg: seen.append((cov.n, msg)))
    writer.join()
    assert report.kept == 12 and report.stopped == "max-images"
    assert report.coverage.one_sided and not report.coverage.enough
    assert any(w.startswith("one-sided:") for w in report.coverage.warnings)
    assert seen[-1][0] == 12
    cs = open_capture(tmp_path / "set")
    err = angular_error(cs.lights, one_sided.true_lights)
    assert err.max() < 1.0, err  # degrees
    assert cs.meta.source == "free-hand" and len(cs.meta.spheres) == 1
    assert abs(cs.meta.spheres[0].r - SPHERE["r"]) < 0.5
    from PIL import Image

    assert Image.open(png).format == "PNG" and Image.open(png).size[0] == 500

    # the person walks round with the light: the same session goes on until the coverage is enough
    writer = arrive(cam, other_side, "b")
    report = run_watch(cam, tmp_path / "set", png=png, min_lights=30, idle_s=30, poll_s=0.05, settle_s=0.1,
                       encoding="linear", existing=True)  # the first batch is in the set already: not taken twice
    writer.join()
    assert report.stopped == "enough" and report.coverage.enough
    assert report.coverage.warnings == [] and not report.coverage.one_sided and report.coverage.condition < 10
    assert 30 <= report.kept <= 36
    cs = open_capture(tmp_path / "set")
    truth = np.concatenate([one_sided.true_lights, other_side.true_lights])[: len(cs)]
    err = angular_error(cs.lights, truth)
    assert err.max() < 1.0, err


def test_watch_command_line(tmp_path, one_sided, run_cli):
    cam = tmp_path / "camera"
    cam.mkdir()
    from pipeline.io.images import write_image

    for i, image in enumerate(one_sided.images[:8]):
        write_image(cam / f"x{i:02d}.tif", image)
    code, out, err = run_cli("acquire", "watch", cam, "--out", tmp_path / "set", "--existing", "--max-images", "8",
                             "--idle", "5")
    assert code == 0, err
    assert "wrote 8 images" in out and "stopped: max-images" in out
    assert "warning: coverage: one-sided" in err
    assert (tmp_path / "set.coverage.png").is_file()
    assert len(open_capture(tmp_path / "set")) == 8


def test_coverage_png(tmp_path):
    cov = coverage(lights_at(np.linspace(-40, 40, 10), np.full(10, 40.0)))
    path = write_coverage_png(tmp_path / "c.png", cov)
    from PIL import Image

    img = np.asarray(Image.open(path).convert("RGB"))
    shaded = np.all(np.abs(img.astype(int) - [244, 166, 166]) < 40, axis=-1)  # the empty cells' colour
    assert shaded.mean() > 0.05
    assert not list(tmp_path.glob(".*"))  # no temporary left


def test_live_terminal_view_shows_empty_cells_and_the_warning():
    from rich.console import Console

    from workers.acquire.coverage import coverage_table

    console = Console(record=True, width=120, color_system=None)
    console.print(coverage_table(coverage(lights_at(np.linspace(-40, 40, 10), np.full(10, 40.0)))))
    text = console.export_text()
    assert "hemisphere coverage: 10 lights" in text and "warning: one-sided" in text and "keep going" in text
    row = next(ln for ln in text.splitlines() if "35-60" in ln)
    assert row.count("--") == 6 and row.count("5") >= 2  # two sectors with 5 lights each, six empty
    console = Console(record=True, width=120, color_system=None)
    console.print(coverage_table(coverage(dome_lights("broncolor-48"))))
    assert "coverage is enough: stop" in console.export_text()
