"""The tiled relight/ of a stored mosaic over the limit of whole planes (the limit lowered to keep it
small), made by the store export's tasks, opened in OpenLIME (v1.2.6, shared/peers/openlime) with its
``deepzoom`` layout in headless Chromium, and relit at two lights against `tessera relight --render ptm`
of the same mosaic, as tests/viewer/test_openlime.py compares the whole-plane export.

Screenshots go to $TESSERA_TEST_ARTIFACTS as openlime-tiled-*.png (OpenLIME left, tessera right).
"""

from __future__ import annotations

import json
import shutil
import uuid
from pathlib import Path

import fsspec
import numpy as np
import pytest
from PIL import Image

from tests.conftest import SHARED
from tests.viewer.test_openlime import openlime_shots

pytestmark = pytest.mark.browser

OPENLIME = SHARED / "peers" / "openlime"
PAGE = Path(__file__).resolve().parent / "pages" / "openlime.html"
TILE = 64


@pytest.fixture(scope="module")
def tiled_site(tmp_path_factory):
    """(mosaic, site folder): the store export's relight/ (tiled: the limit lowered) beside OpenLIME's
    bundle and a page opening an RTI layer in any layout."""
    from pipeline.io import export_relight_tiles
    from pipeline.io.result import open_result
    from storage.store import fetch_tree
    from tests.workers.mosaics import SRGB, pushed, stitched_mosaic, store_export

    if not (OPENLIME / "js" / "openlime.min.js").is_file():
        pytest.fail(f"{OPENLIME} has no js/openlime.min.js: OpenLIME's build is expected there "
                    "(shared/peers/README.md); set TESSERA_SHARED to the folder holding peers/")
    root = tmp_path_factory.mktemp("openlime-tiled")
    out = stitched_mosaic(root / "tiles", root / "mosaic.zarr", extra_attrs=SRGB)
    store = pushed(out, f"/openlime-{uuid.uuid4().hex[:8]}")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(export_relight_tiles, "RTI_MAX_PIXELS", 1000)
        store_export(store, tile=TILE, max_full=128)
    site = root / "site"
    fetch_tree(fsspec.filesystem("memory"), f"{store}/export/relight", site / "export" / "relight")
    for part in ("js", "css"):
        shutil.copytree(OPENLIME / part, site / part)
    shutil.copy(PAGE, site)
    return open_result(out), site


def test_openlime_relights_the_tiled_export_like_tessera_relight(browser, tiled_site, artifacts_dir):
    from pipeline.render import RenderParams
    from workers.fit.relight import relight_result

    res, site = tiled_site
    info = json.loads((site / "export" / "relight" / "info.json").read_text())
    assert info["tessera"]["layout"] == "deepzoom" and not (site / "export" / "relight" / "plane_0.jpg").exists()
    lights_used = {"overhead": np.array([0.1, 0.15, 1.0]), "oblique": np.array([-0.55, 0.35, 0.76])}
    shots, log = openlime_shots(browser, site, "openlime.html?info=export/relight/info.json&layout=deepzoom",
                                (res.height, res.width), lights_used)
    rows = {}
    for name, light in lights_used.items():
        light, shot = light / np.linalg.norm(light), shots[name]
        ours = relight_result(res, light, RenderParams(mode="ptm", basis="ptm")).astype(np.float64)
        Image.fromarray(np.concatenate([shot, ours], axis=1).astype(np.uint8)).save(
            artifacts_dir / f"openlime-tiled-{name}.png")
        inside = ours.max(axis=-1) > 8  # the mosaic (outside it: no data, black in both)
        rows[name] = (np.abs(shot - ours)[inside].mean(), np.corrcoef(shot[inside].ravel(), ours[inside].ravel())[0, 1],
                      shot[inside].mean() / ours[inside].mean())
    fetched = [p for code, p in log if "_files/" in p]
    n = max(int(p.split("_files/")[1].split("/")[0]) for p in fetched)
    assert any(p.endswith("plane_0.dzi") for _, p in log) and n == int(info["tessera"]["levels"]) - 1, fetched
    print("OpenLIME (tiled) vs tessera relight (mean abs codes, correlation, mean ratio):",
          "; ".join(f"{k} {e:.2f} {c:.4f} {r:.3f}" for k, (e, c, r) in rows.items()))
    for name, (err, corr, ratio) in rows.items():
        assert err <= 2.0, (name, rows)
        assert corr >= 0.995, (name, rows)
        assert abs(ratio - 1) < 0.02, (name, rows)
    assert np.abs(shots["overhead"] - shots["oblique"]).mean() > 5  # the light moved, the image changed
