"""The viewer's browser tests: a simulated mosaic, fitted and exported, served on 127.0.0.1 and opened
in headless Chromium (Debian's package, installed by deploy/setup-browser.sh) through Playwright."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest

from workers.bench.viewer import CHROMIUM, CHROMIUM_ARGS, open_viewer, static_server

SIZE = (160, 224)  # rows, cols: 4 x 3 tiles of 64 at level 0, three scale factors
TILE = 64


@pytest.fixture(scope="session")
def exported(tmp_path_factory):
    """(export folder, true materials, result) of a fitted simulated mosaic; colour tiles lossless."""
    from pipeline.io.export_iiif import export_iiif
    from pipeline.io.result import open_result
    from tests.pipeline.io.export_helpers import simulated_result

    root = tmp_path_factory.mktemp("viewer")
    path, materials = simulated_result(root / "mosaic.zarr", size=SIZE)
    res = open_result(path)
    out = export_iiif(res, root / "export", tile_size=TILE, colour_format="png")
    return out, materials, res


@pytest.fixture(scope="session")
def server(exported):
    with static_server(exported[0]) as url:
        yield url


@pytest.fixture(scope="session")
def browser():
    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} is missing: run `bash deploy/setup-browser.sh` (make test does) first")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        yield b
        b.close()


class ViewerPage:
    """A page with the viewer loaded, plus helpers to read what it shows in image coordinates."""

    def __init__(self, page, url: str, size: tuple[int, int]):
        self.page = page
        self.size = size
        self.errors: list[str] = []
        page.on("pageerror", lambda exc: self.errors.append(str(exc)))
        open_viewer(page, url)

    def state(self) -> dict:
        return self.page.evaluate("() => ({...window.tessera.state})")

    def set(self, **params) -> None:
        self.page.evaluate("(p) => { window.tessera.set(p); return window.tessera.ready(30000); }", params)

    def wait(self) -> None:
        self.page.evaluate("() => window.tessera.ready(30000)")

    def canvas(self) -> np.ndarray:
        """The canvas as (row, col, 3) uint8."""
        from PIL import Image

        self.wait()
        # the canvas alone: the overlays drawn over it (legend, scale bar) hidden for the shot
        png = self.page.locator("#view").screenshot(style="#legend, #scalebar { visibility: hidden !important; }")
        return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))

    def in_image(self, shot: np.ndarray) -> np.ndarray:
        """Sample a screenshot at the centre of every image pixel: (rows, cols, 3) float."""
        h, w = self.size
        x0, y0 = self.page.evaluate("() => window.tessera.imageToCanvas(0, 0)")
        x1, y1 = self.page.evaluate(f"() => window.tessera.imageToCanvas({w}, {h})")
        cols = np.clip((x0 + (np.arange(w) + 0.5) * (x1 - x0) / w).astype(int), 0, shot.shape[1] - 1)
        rows = np.clip((y0 + (np.arange(h) + 0.5) * (y1 - y0) / h).astype(int), 0, shot.shape[0] - 1)
        return shot[rows][:, cols].astype(np.float64)


@pytest.fixture
def open_page(browser, server):
    pages = []

    def _open(query: str = "panel=0", *, viewport=(3 * SIZE[1], 3 * SIZE[0])) -> ViewerPage:
        page = browser.new_page(viewport={"width": viewport[0], "height": viewport[1]}, device_scale_factor=1)
        pages.append(page)
        return ViewerPage(page, f"{server}index.html?{query}", SIZE)

    yield _open
    for p in pages:
        p.close()


def erti_meta(exported) -> dict:
    return json.loads((exported[0] / "erti.json").read_text())


CLIENTS = Path(__file__).resolve().parent / "clients"


@pytest.fixture(scope="session")
def demo(tmp_path_factory):
    """What `make demo` makes (`tessera demo` with no option): the paths of its campaign, result and export."""
    from workers.cli.demo import run_demo

    return run_demo(tmp_path_factory.mktemp("demo") / "demo-output")


@pytest.fixture(scope="session")
def demo_server(demo):
    """The demo's export served on a free port, as `tessera view` serves it: (url, log).

    Its ids name DEFAULT_BASE_URL (where `make demo` serves it); served elsewhere, they are rewritten
    to the port it is served at, so a `make demo` still serving 8137 does not get in the way."""
    from pipeline.io.export_iiif import DEFAULT_BASE_URL
    from workers.viewer.server import static_server

    with static_server(demo["iiif"]) as (url, log):
        assert url != DEFAULT_BASE_URL
        yield url, log


@pytest.fixture(scope="session")
def client_pages():
    """tests/viewer served on another origin: pages/osd.html, pages/mirador.html and clients/ (npm)."""
    from workers.viewer.server import static_server

    for bundle in ("openseadragon/build/openseadragon/openseadragon.min.js", "mirador/dist/mirador.min.js"):
        if not (CLIENTS / bundle).is_file():
            pytest.fail(f"{CLIENTS / bundle} is missing: run `bash deploy/setup-browser.sh` (make test does) first")
    with static_server(CLIENTS.parent) as (url, _log):
        yield url
