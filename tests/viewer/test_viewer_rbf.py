"""The viewer relights the learnt rbf basis from its IIIF coefficient tiles, like `tessera relight`."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.render import RenderParams
from tests.pipeline.io.export_helpers import GOLD, STONE
from tests.viewer.conftest import ViewerPage
from workers.bench.viewer import static_server

pytestmark = pytest.mark.browser

SIZE = (64, 96)


def rbf_result(path, size=SIZE, seed=1):
    """A simulated mosaic (stone, glass, gold tesserae) fitted with the rbf basis; (result, materials)."""
    from pipeline.fit import FitOptions, fit_stack
    from pipeline.io.result import open_result, write_result
    from pipeline.simulate import load_scene, render

    sim = render(load_scene("mosaic", {"size": list(size), "seed": seed}))
    encoding = sim.meta["encoding"]
    layers, info = fit_stack(sim.images, sim.lights, options=FitOptions(encoding=encoding, basis="rbf"),
                             return_info=True)
    attrs = {"lights": np.asarray(sim.lights).tolist(), "light_positions": None, "basis": "rbf",
             "terms": list(info["terms"]), "solver": "qr", "luminance_scale": float(info["scale"]), "bit_depth": 16,
             "encoding": encoding, "params": {}, "thresholds": [float(t) for t in info["thresholds"]],
             "gloss_classes": None, "flag_bits": dict(info["flag_bits"]), "condition": {}, "source": "simulated mosaic",
             "normals_method": info["normals_method"], "basis_model": info["basis_model"]}
    return open_result(write_result(path, layers, attrs, overwrite=True)), np.asarray(sim.truth["materials"])


@pytest.fixture(scope="module")
def rbf_export(tmp_path_factory):
    from pipeline.io.export_iiif import export_iiif

    root = tmp_path_factory.mktemp("viewer-rbf")
    res, materials = rbf_result(root / "rbf.zarr")
    folder = export_iiif(res, root / "export", tile_size=64, colour_format="png")
    return folder, res, materials


def _srgb8(value):
    value = np.clip(value, 0, 1)
    return 255 * np.where(value <= 0.0031308, 12.92 * value, 1.055 * value ** (1 / 2.4) - 0.055)


def test_viewer_relights_rbf_like_tessera_relight(browser, rbf_export, artifacts_dir):
    from PIL import Image

    from workers.fit.relight import relight_result

    folder, res, materials = rbf_export
    h, w = SIZE
    with static_server(folder) as url:
        page = browser.new_page(viewport={"width": w, "height": h}, device_scale_factor=1)
        try:
            v = ViewerPage(page, f"{url}index.html?panel=0&layer=ptm&x={w / 2}&y={h / 2}&z=1", (h, w))
            assert page.evaluate("() => window.tessera.relightable && !!window.tessera.rbf")
            diffs = []
            for lu, lv in ((0.3, -0.2), (-0.5, 0.35)):
                v.set(lu=lu, lv=lv)
                shot = v.canvas().astype(np.float64)
                light = (lu, lv, np.sqrt(1 - lu * lu - lv * lv))
                ours = relight_result(res, light, RenderParams(mode="ptm", basis="rbf")).astype(np.float64) / 65535
                assert shot.std() > 10  # a mosaic, not a blank canvas
                diff = np.abs(shot - _srgb8(ours))
                diffs.append(diff)
                Image.fromarray(np.concatenate([shot, _srgb8(ours)], axis=1).astype(np.uint8)).save(
                    artifacts_dir / f"viewer-rbf-{lu:+.1f}{lv:+.1f}.png")
        finally:
            page.close()
    diff = np.stack(diffs)
    # 8-bit coefficient tiles against the float32 result, then 8-bit output rounding
    assert np.percentile(diff, 99) <= 2.0, np.percentile(diff, [50, 99, 100])
    assert diff.mean() < 0.8


def test_gold_changes_more_than_stone_when_the_light_moves(browser, rbf_export):
    folder, res, materials = rbf_export
    h, w = SIZE
    gold, stone = materials == GOLD, materials == STONE
    with static_server(folder) as url:
        page = browser.new_page(viewport={"width": w, "height": h}, device_scale_factor=1)
        try:
            v = ViewerPage(page, f"{url}index.html?panel=0&layer=erti&kd=1.0&ks=0.65&x={w / 2}&y={h / 2}&z=1", (h, w))
            frames = []
            for r in (0.1, 0.2):
                for a in np.linspace(0, 2 * np.pi, 6, endpoint=False):
                    v.set(lu=float(r * np.cos(a + 9 * r)), lv=float(r * np.sin(a + 9 * r)))
                    frames.append(v.canvas().astype(np.float64).mean(axis=-1))
        finally:
            page.close()
    frames = np.stack(frames)
    change = frames.max(axis=0) - frames.min(axis=0)
    assert change[gold].mean() > 2.0 * change[stone].mean(), (change[gold].mean(), change[stone].mean())
    assert change[gold].mean() > 15
