"""The relight export of the default (rbf) result opened in OpenLIME (v1.2.6, the build in
shared/peers/openlime: not on the npm registry this machine reaches) in headless Chromium, against
`tessera relight --render ptm` of the same result: the real icon-handheld capture, a crop holding
gilding, paint and the halo's edge, at three lights (the most overhead capture light, a low capture
light and one between capture lights).

Screenshots go to $TESSERA_TEST_ARTIFACTS as openlime-*.png (OpenLIME left, tessera right).
"""

from __future__ import annotations

import io
import shutil

import numpy as np
import pytest
from PIL import Image

from tests.conftest import SHARED

pytestmark = pytest.mark.browser

OPENLIME = SHARED / "peers" / "openlime"


@pytest.fixture(scope="module")
def icon_rbf(shared_data, tmp_path_factory):
    """(result, site folder): the crop fitted with the default basis, its relight export next to
    OpenLIME's page and bundle (copied from the peers folder)."""
    from pipeline.io.export_relight import write_relight
    from tests.pipeline.io.export_helpers import icon_result

    if not (OPENLIME / "js" / "openlime.min.js").is_file():
        pytest.fail(f"{OPENLIME} has no js/openlime.min.js: OpenLIME's build is expected there "
                    "(shared/peers/README.md); set TESSERA_SHARED to the folder holding peers/")
    root = tmp_path_factory.mktemp("openlime")
    res, _, _ = icon_result(shared_data, root / "icon.zarr")
    site = root / "site"
    site.mkdir()
    for part in ("js", "css"):
        shutil.copytree(OPENLIME / part, site / part)
    shutil.copy(OPENLIME / "example.html", site)
    write_relight(res, site / "export")  # what `tessera export --format relight` writes
    return res, site


def _stable_canvas(page) -> np.ndarray:
    """The canvas once two screenshots 250 ms apart agree (tiles loaded, light applied)."""
    prev = None
    for _ in range(80):
        page.wait_for_timeout(250)
        # a loaded machine's software WebGL takes seconds a shot: Playwright's default 30 s is too short
        shot = np.asarray(Image.open(io.BytesIO(page.locator("canvas").screenshot(timeout=120000))).convert("RGB"))
        if prev is not None and shot.max() > 0 and np.array_equal(shot, prev):
            return shot.astype(np.float64)
        prev = shot
    raise AssertionError("OpenLIME's canvas did not settle in 20 s")


def openlime_shots(browser, site, query: str, size: tuple[int, int], lights: dict) -> tuple[dict, list]:
    """OpenLIME's canvas, (row, col, 3) float, at each light of ``lights`` (name: direction, normalised
    here) on the page ``query`` of ``site`` served on 127.0.0.1, the viewport ``size`` (rows, cols);
    with the server's request log. A page error or a request answered 4xx fails."""
    from workers.viewer.server import static_server

    h, w = size
    errors: list[str] = []
    shots = {}
    with static_server(site) as (url, log):
        page = browser.new_page(viewport={"width": w, "height": h}, device_scale_factor=1)
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        try:
            page.goto(f"{url}{query}&w={w}&h={h}")
            page.wait_for_function("() => window.layerReady", timeout=60000)
            for name, light in lights.items():
                light = light / np.linalg.norm(light)
                page.evaluate("([x, y]) => { window.layer.setLight([x, y], 0); window.lime.redraw(); }",
                              [float(light[0]), float(light[1])])
                shots[name] = _stable_canvas(page)
        finally:
            page.close()
    assert not errors, errors
    assert not [p for code, p in log if code >= 400 and not p.endswith("favicon.ico")], log
    return shots, list(log)


def test_openlime_renders_the_rbf_export_like_tessera_relight(browser, icon_rbf, artifacts_dir):
    from pipeline.io.export_relight_rbf import openlime_display, render_relight_rbf
    from pipeline.render import RenderParams
    from workers.fit.relight import relight_result

    res, site = icon_rbf
    lights = np.asarray(res.lights)
    by_height = np.argsort(lights[:, 2])
    overhead = lights[by_height[-1]]
    lights_used = {
        "overhead": overhead,                                            # 11 degrees from the axis
        "oblique": lights[int(np.argmin(np.abs(lights[:, 2] - 0.5)))],   # 60 degrees
        "between": overhead + lights[by_height[-2]],                     # halfway between two capture lights
        "grazing": lights[by_height[0]],                                 # 84 degrees: a dark image
    }
    shots, _ = openlime_shots(browser, site, "example.html?info=export/info.json", (res.height, res.width),
                              lights_used)
    rows = {}
    for name, light in lights_used.items():
        light, shot = light / np.linalg.norm(light), shots[name]
        ours = relight_result(res, light, RenderParams(mode="ptm", basis=res.attrs["basis"])).astype(np.float64)
        model = openlime_display(np.moveaxis(render_relight_rbf(site / "export", light), 0, -1))
        Image.fromarray(np.concatenate([shot, ours], axis=1).astype(np.uint8)).save(artifacts_dir / f"openlime-{name}.png")
        rows[name] = (np.abs(shot - ours).mean(), np.corrcoef(shot.ravel(), ours.ravel())[0, 1],
                      shot.mean() / ours.mean(), np.abs(shot - model).mean())
    print("OpenLIME vs tessera relight (mean abs codes, correlation, mean ratio; vs tessera's model of OpenLIME):",
          "; ".join(f"{n} {e:.2f} {c:.4f} {r:.3f}; {m:.2f}" for n, (e, c, r, m) in rows.items()))
    for name, (err, corr, ratio, model_err) in rows.items():
        # what OpenLIME draws is what tessera's model of it computes (its bilinear light weights,
        # its 8-bit linear framebuffer); measured 0.00-0.02 codes
        assert model_err < 0.1, (name, rows)
        if name == "grazing":
            continue  # OpenLIME's own 8-bit linear framebuffer: 2.7 codes in the darks, which the model has
        assert err <= 2.0, (name, rows)
        assert corr >= 0.995, (name, rows)
        assert abs(ratio - 1) < 0.02, (name, rows)
