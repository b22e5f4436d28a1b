"""A stitched pyramid exported as a large mosaic's is (issue 29's 100-megapixel run), opened at every
level in tessera's viewer and in OpenSeadragon.

A 100-megapixel mosaic's export reads its levels below ``full/max`` (the largest of at most 4096 px
a side) region by region from the mosaic's own stored pyramid levels, and only the levels from
``full/max`` up from one level in memory. This test makes that case in miniature, in seconds: four
synthetic fitted tiles stitched with chunks of 64 px (a mosaic of ~450 px stored in 4 levels),
exported with 64-px IIIF tiles and ``full/max`` at most 64 px, so that levels 0, 1 and 2 are
exported from the stored levels, level 3 and ``full`` from the tail, as in the large run. The colour
tiles are PNG, so that what the viewer draws at each level can be compared with them code for code.

Screenshots go to $TESSERA_TEST_ARTIFACTS as large-*.png.
"""

from __future__ import annotations

import io
import json
import re
import time

import numpy as np
import pytest
from PIL import Image

pytestmark = pytest.mark.browser

TILE = 64  # IIIF tile, stitch chunk and full/max side, 8 x smaller than the large run's
#: layers opened (the synthetic tiles' luminance is in 16-bit units of a PTM of one light: relit, black)
LAYERS = ("colour", "normals", "mean")
#: an IIIF image request's layer, region (x,y,w,h or full) and size (ws,hs)
REQUEST = re.compile(r"/iiif/(\w+)/(full|\d+,\d+,(\d+),\d+)/(\d+),(\d+)/0/default\.\w+$")


@pytest.fixture(scope="module")
def pyramid(tmp_path_factory):
    """(export folder, stitched result, the export's scale factors) of a 2 x 2 stitched campaign."""
    from pipeline.io.export_iiif import export_iiif
    from pipeline.io.result import open_result
    from pipeline.options import StitchOptions
    from workers.bench.stitch import make_campaign
    from workers.campaign.stitch import stitch_results

    root = tmp_path_factory.mktemp("large")
    camp = make_campaign(root / "tiles", 2, 2)
    mosaic = stitch_results(camp["paths"], root / "mosaic.zarr", hints=[np.array(h) for h in camp["hints"]],
                            options=StitchOptions(chunk=TILE))
    res = open_result(mosaic)
    out = export_iiif(res, root / "export", tile_size=TILE, max_full=TILE, rti=False, colour_format="png")
    factors = json.loads((out / "iiif" / "colour" / "info.json").read_text())["tiles"][0]["scaleFactors"]
    return out, res, factors


@pytest.fixture(scope="module")
def served(pyramid):
    from workers.viewer.server import static_server

    with static_server(pyramid[0]) as (url, log):
        yield url, log


def _levels_requested(log, start: int, layer: str, width: int) -> set[int]:
    """Scale factors of the layer's images fetched since ``start``: the region's width over the
    image's, as a power of two (an edge tile's ceil rounding, ``full`` for the mosaic's width)."""
    out = set()
    for _code, path in log[start:]:
        m = REQUEST.search(path)
        if m and m.group(1) == layer:
            w, ws = (width if m.group(2) == "full" else int(m.group(3))), int(m.group(4))
            out.add(2 ** int(round(np.log2(w / ws))))
    return out


def _shot(page, artifacts_dir, name: str) -> np.ndarray:
    png = page.screenshot()
    (artifacts_dir / f"large-{name}.png").write_bytes(png)
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.float64)


def test_the_export_reads_levels_below_full_max_from_the_stored_pyramid(pyramid):
    from pipeline.io.export_iiif import plan_layers
    from pipeline.io.export_tiles import layer_units

    out, res, factors = pyramid
    height, width = res.array("mean").shape
    assert res.levels("mean") == len(factors) == 4 and max(width, height) > 6 * TILE
    for enc in plan_layers(res, ("colour", "normals")):
        units = layer_units(res, enc, tile=TILE, max_full=TILE)
        assert sorted({u[1] for u in units if u[0] == "region"}) == [0, 1, 2] and units[-1] == ("tail", 3)
    info = json.loads((out / "iiif" / "colour" / "info.json").read_text())
    assert info["maxWidth"] <= TILE and info["maxHeight"] <= TILE  # full/max is level 3


def test_every_exported_level_is_the_one_below_halved(pyramid):
    """The levels read from the stored pyramid (0, 1, 2) and those made by the tail (3) are one pyramid:
    each level's tiles are the 2 x 2 means of the level below's."""
    folder, res, factors = pyramid
    height, width = res.array("mean").shape
    meta = json.loads((folder / "erti.json").read_text())
    # no data (the mosaic's uncovered border): transparent in the colour PNGs; a grey layer's PNG has no
    # alpha and its JPEG-like fill there is made per level, so it is left out of every layer's check
    alpha = {s: _level_image(folder, "colour", "png", width, height, s)[..., 3] for s in factors}
    # (the mean layer's codes are not linear in its values, so its 2 x 2 mean is not a mean of codes)
    for layer in ("colour", "normals"):
        fmt = meta["layers"][layer]["format"]
        below = _level_image(folder, layer, fmt, width, height, 1).astype(np.float64)
        for k, s in enumerate(factors[1:]):
            level = _level_image(folder, layer, fmt, width, height, s).astype(np.float64)
            h, w = height // s, width // s  # the texels covering s x s pixels of the mosaic (not its edge's)
            blocks = below[: 2 * h, : 2 * w].reshape(h, 2, w, 2, 4)
            under = alpha[factors[k]][: 2 * h, : 2 * w].reshape(h, 2, w, 2).min(axis=(1, 3))
            full = (under == 255) & (alpha[s][:h, :w] == 255)  # the four below and the texel have data
            halved = blocks[..., :3].mean(axis=(1, 3))
            if layer == "normals":  # unit vectors: the mean of the four, made unit again
                n = halved / 127.5 - 1.0
                halved = (n / np.linalg.norm(n, axis=-1, keepdims=True) + 1.0) * 127.5
            diff = np.abs(halved - level[:h, :w, :3])[full]
            stats = (layer, s, full.mean(), np.percentile(diff, [50, 99, 100]))
            assert full.mean() > 0.8 and np.median(diff) <= 0.5, stats
            # colour: the 8-bit rounding. The normals' levels are made unit from the float level
            # below, not from its 8-bit codes, and part from these by a few codes where the tesserae's
            # edges tilt, more at each level up (measured: 99 % within 4.8 codes at s = 4, 7.8 at s = 8)
            if layer != "normals":
                assert np.percentile(diff, 99) <= 1, stats
            below = level


def test_openseadragon_opens_every_level_of_every_layer(browser, pyramid, served, client_pages, artifacts_dir):
    url, log = served
    _, res, factors = pyramid
    width = res.array("mean").shape[-1]
    for layer in LAYERS:
        start = len(log)
        page = browser.new_page(viewport={"width": 96, "height": 96}, device_scale_factor=1)
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        try:
            page.goto(f"{client_pages}pages/osd.html?info={url}iiif/{layer}/info.json")
            page.wait_for_function("() => window.osdError || window.osdLoaded()", timeout=60000, polling=50)
            assert page.evaluate("() => window.osdError || null") is None
            for zoom in (0.5, 1, 2, 4, 8):  # the image is 48 px wide at zoom 0.5 (level 3), 768 px at 8 (level 0)
                page.evaluate(f"() => window.osd.viewport.zoomTo({zoom}, null, true)")
                time.sleep(0.1)
                page.wait_for_function("() => window.osdLoaded()", timeout=60000, polling=50)
                shot = _shot(page, artifacts_dir, f"osd-{layer}-zoom{zoom}")
                drawn = np.any(shot < 250, axis=-1).mean()  # the page is white where no image is drawn
                assert drawn > (0.2 if zoom < 1 else 0.9), (layer, zoom, drawn)
        finally:
            page.close()
        bad = [(c, p) for c, p in log[start:] if c >= 400]
        assert not bad and not errors, (layer, bad, errors)
        fetched = _levels_requested(log, start, layer, width)
        assert fetched == set(factors), (layer, fetched)


def _level_image(folder, layer: str, fmt: str, width: int, height: int, s: int) -> np.ndarray:
    """The layer at scale factor ``s``, put together from its IIIF tiles (what the browser gets):
    (rows, cols, 4) RGBA, alpha 255 where a tile has none."""
    from pipeline.io.export_common import decode_image
    from pipeline.io.export_tiles import level_size, tile_regions

    lw, lh = level_size(width, height, s)
    out = np.full((lh, lw, 4), 255, np.uint8)
    for x, y, w, h, ws, hs in tile_regions(width, height, TILE, s):
        tile = decode_image(folder / "iiif" / layer / f"{x},{y},{w},{h}" / f"{ws},{hs}" / "0" / f"default.{fmt}")
        tile = tile[..., None].repeat(3, -1) if tile.ndim == 2 else tile
        out[y // s : y // s + hs, x // s : x // s + ws, : tile.shape[-1]] = tile
    return out


def test_the_viewer_draws_every_level_texel_for_texel(browser, pyramid, served, artifacts_dir):
    from tests.viewer.conftest import ViewerPage

    folder, res, factors = pyramid
    url, log = served
    height, width = res.array("mean").shape
    meta = json.loads((folder / "erti.json").read_text())
    page = browser.new_page(viewport={"width": 96, "height": 96}, device_scale_factor=1)
    try:
        v = ViewerPage(page, f"{url}index.html?panel=0", (height, width))
        for level, s in enumerate(factors):
            start = len(log)
            for layer in ("colour", "normals", "mean"):
                # zoom 1 / s draws level `level`; a centre on a multiple of s puts the canvas's pixel
                # centres on the level's texel centres (the 96-px canvas's centre falls between pixels)
                v.set(layer=layer, z=1.0 / s, x=float(s * round(width / 2 / s)), y=float(s * round(height / 2 / s)))
                shot = v.canvas().astype(np.float64)
                Image.fromarray(shot.astype(np.uint8)).save(artifacts_dir / f"large-viewer-{layer}-level{level}.png")
                state = page.evaluate(f"""() => {{ const v = window.tessera, out = {{ready: 0, other: []}};
                    for (const [k, e] of v.cache) {{ if (k.split('/')[1] !== '{level}') continue;
                      if (e.state === 'ready') out.ready++; else out.other.push(k + ' ' + e.state); }}
                    return {{...out, level: v.levelFor(v.state.z)}}; }}""")
                assert state["level"] == level and state["ready"] > 0 and not state["other"], (layer, state)
                # every texel of the level's whole tiles on the canvas is shown as its tile holds it (up to
                # the 1-code rounding). An edge tile is left out: IIIF sizes it ceil(w / s), so its texels
                # are drawn w / ceil(w / s) image pixels apart, a fraction of a texel off the level's grid
                want = _level_image(folder, layer, meta["layers"][layer]["format"], width, height, s)
                x0, y0 = page.evaluate("() => window.tessera.imageToCanvas(0, 0)")
                x1, y1 = page.evaluate(f"() => window.tessera.imageToCanvas({width}, {height})")
                cols = x0 + (np.arange(want.shape[1]) + 0.5) * s * (x1 - x0) / width
                rows = y0 + (np.arange(want.shape[0]) + 0.5) * s * (y1 - y0) / height
                whole_x = (np.arange(want.shape[1]) // TILE + 1) * TILE * s <= width
                whole_y = (np.arange(want.shape[0]) // TILE + 1) * TILE * s <= height
                cin = (cols >= 1) & (cols < shot.shape[1] - 1) & whole_x
                rin = (rows >= 1) & (rows < shot.shape[0] - 1) & whole_y
                if whole_x.any() and whole_y.any():  # every level but the top one (a single edge tile)
                    seen = shot[rows[rin].astype(int)][:, cols[cin].astype(int)]
                    assert seen.shape[0] * seen.shape[1] >= 40 * 40, (layer, level, seen.shape)
                    diff = np.abs(seen - want[rin][:, cin, :3])
                    assert diff.max() <= 1, (layer, level, np.percentile(diff, [50, 99, 100]))
            assert not [(c, p) for c, p in log[start:] if c >= 400]
        assert not v.errors
    finally:
        page.close()
