"""The export `make demo` makes, opened as scholars open it: OpenSeadragon and Mirador (from npm, set
up by deploy/setup-browser.sh) in headless Chromium, the IIIF validators, and the stitched mosaic's
calibration spheres (no-data where no tile covers them, the neighbour's colour where one does).

Screenshots go to $TESSERA_TEST_ARTIFACTS as clients-*.png.
"""

from __future__ import annotations

import contextlib
import io
import json
import time

import numpy as np
import pytest
from PIL import Image

from pipeline.io.export_iiif import DEFAULT_BASE_URL, validate_iiif
from pipeline.io.result import open_result

pytestmark = pytest.mark.browser

CHOICE = ("relit", "colour", "normals", "g2", "g3", "mean", "classes")
"""The manifest's images, the first shown first (the coefficient planes are image services, not images)."""
#: the demo's layers: its campaign's default basis (rbf) has 9 coefficient planes, 3 images of 3
LAYERS = CHOICE + ("coeff_0", "coeff_1", "coeff_2")
MIRADOR_PAGE = "mirador.html"  # Mirador configured as docs/EXPORT.md says (crossOriginPolicy 'Anonymous')


def _wait(page, script: str, timeout: float = 60.0) -> None:
    page.wait_for_function(script, timeout=timeout * 1000, polling=50)


def _shot(page, artifacts_dir, name: str) -> np.ndarray:
    png = page.screenshot()
    (artifacts_dir / f"clients-{name}.png").write_bytes(png)
    return _pixels(png)


def _settled_shot(page, artifacts_dir, name: str, log, *, unlike: np.ndarray | None = None,
                  pause: float = 0.4, timeout: float = 60.0) -> np.ndarray:
    """The page once it has settled: two screenshots ``pause`` apart the same, and no image asked of
    the server between them (Mirador does not expose its viewer to wait on its tiles). With ``unlike``
    (an earlier shot), only once the page has first changed from it."""
    deadline = time.monotonic() + timeout
    last, seen = page.screenshot(), len(log)
    while unlike is not None and np.array_equal(_pixels(last), unlike) and time.monotonic() < deadline:
        time.sleep(pause / 4)
        last, seen = page.screenshot(), len(log)
    while time.monotonic() < deadline:
        time.sleep(pause)
        png = page.screenshot()
        if png == last and len(log) == seen:
            break
        last, seen = png, len(log)
    (artifacts_dir / f"clients-{name}.png").write_bytes(last)
    return _pixels(last)


def _pixels(png: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.float64)


def _errors(log, since: int = 0) -> list[tuple[int, str]]:
    return [(code, path) for code, path in log[since:] if code >= 400]


@contextlib.contextmanager
def _client(browser, width: int, height: int):
    """A page of ``width x height`` and the list its script errors go to; closed afterwards."""
    page = browser.new_page(viewport={"width": width, "height": height}, device_scale_factor=1)
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    try:
        yield page, errors
    finally:
        page.close()


def test_demo_export_validates_with_absolute_ids(demo):
    assert validate_iiif(demo["iiif"]) == []
    manifest = json.loads((demo["iiif"] / "manifest.json").read_text())
    assert manifest["id"] == f"{DEFAULT_BASE_URL}manifest.json"


def test_iiif_prezi3_loads_the_manifest(demo):
    from iiif_prezi3 import Manifest

    data = json.loads((demo["iiif"] / "manifest.json").read_text())
    manifest = Manifest(**data)  # pydantic models of Presentation 3: raises on any invalid field
    choice = manifest.items[0].items[0].items[0].body
    ids = [str(item.model_dump(exclude_none=True)["id"]) for item in choice.items]
    assert [i.removeprefix(f"{DEFAULT_BASE_URL}iiif/").split("/")[0] for i in ids] == list(CHOICE)
    assert str(manifest.id) == f"{DEFAULT_BASE_URL}manifest.json"
    # what the export used to write: relative ids, which Presentation 3 (and so iiif-prezi3) refuses
    with pytest.raises(ValueError, match="(?i)url"):
        Manifest(**{**data, "id": "manifest.json"})


def test_iiif_validator_level0_on_every_layer(demo, demo_server):
    from urllib.parse import urlsplit

    from iiif_validator.validator import ImageAPI, TestSuite, ValidationInfo

    url, _log = demo_server
    names = [n for n, t in TestSuite(ValidationInfo()).list_tests("3.0").items() if t["level"] == 0]
    # id_squares needs the validator's own test image (coloured squares); every other level-0 test runs
    tests = sorted(set(names) - {"id_squares"})
    assert {"info_json", "id_basic", "format_jpg"} <= set(tests)
    failed = []
    for layer in LAYERS:
        for name in tests:
            api = ImageAPI(layer, urlsplit(url).netloc, "iiif", "http", "", "3.0", debug=False)
            TestSuite(ValidationInfo()).run_test(name, api)
            if api.exception is not None and not getattr(api.exception, "warning", False):
                failed.append((layer, name, str(api.exception.message), api.urls))
    assert not failed, failed


def test_openseadragon_opens_a_layer_at_several_zooms_with_no_404(browser, demo_server, client_pages, artifacts_dir):
    url, log = demo_server
    start = len(log)
    with _client(browser, 900, 700) as (page, errors):
        for layer in ("colour", "normals"):
            page.goto(f"{client_pages}pages/osd.html?info={url}iiif/{layer}/info.json")
            _wait(page, "() => window.osdError || window.osdLoaded()")
            assert page.evaluate("() => window.osdError || null") is None
            for zoom in (1.0, 2.0, 4.0, 8.0):
                page.evaluate(f"() => window.osd.viewport.zoomTo({zoom}, null, true)")
                time.sleep(0.1)
                _wait(page, "() => window.osdLoaded()")
                shot = _shot(page, artifacts_dir, f"osd-{layer}-zoom{zoom:g}")
                assert shot.std() > 10, (layer, zoom)  # the mosaic, not a blank page
    requests = [p for _c, p in log[start:]]
    assert not _errors(log, start) and not errors, (_errors(log, start), errors)
    # both scale factors of the 401 x 400 mosaic's 256-pixel tiles were fetched (level 0 and level 1)
    assert any("/256,0,145,256/145,256/" in p for p in requests), requests
    assert any("/0,0,401,400/201,200/" in p or "/full/201,200/" in p for p in requests), requests
    assert any(p.endswith(".png") for p in requests if "/normals/" in p)  # preferredFormats honoured


def _sphere_discs_in_mosaic(demo):
    """(mosaic (cx, cy, r), tile index) of every tile's calibration sphere, with the blend's margin."""
    from workers.campaign.stitch import tile_spheres

    res = open_result(demo["result"])
    tiles = res.attrs["stitch"]["tiles"]
    out = []
    for k, t in enumerate(tiles):
        tile = open_result(demo["result"].parent / f"{demo['result'].name}.tiles" / f"{t['name']}.zarr")
        for cx, cy, r in tile_spheres(tile):
            x, y, _ = np.array(t["transform"]) @ [cx, cy, 1.0]
            out.append(((x, y, r), k))
    return res, out


def test_mirador_shows_the_canvas_and_switches_relit_to_normals(browser, demo, demo_server, client_pages,
                                                                artifacts_dir):
    url, log = demo_server
    start = len(log)
    with _client(browser, 1100, 800) as (page, errors):
        console: list[str] = []
        page.on("console", lambda m: console.append(m.text))
        page.goto(f"{client_pages}pages/mirador.html?manifest={url}manifest.json")
        page.get_by_text("normals", exact=True).wait_for(timeout=60000)  # the layers panel lists the Choice
        _wait(page, "() => document.querySelector('.openseadragon-canvas canvas') !== null")
        before = _settled_shot(page, artifacts_dir, "mirador-relit", log)
        page.get_by_role("button", name="Show layer", exact=True).nth(1).click()  # hidden: colour, normals, ...
        page.get_by_role("button", name="Hide layer", exact=True).first.click()  # the one shown: relit
        after = _settled_shot(page, artifacts_dir, "mirador-normals", log, unlike=before)
        state = page.evaluate("() => window.mv.store.getState().layers")
    layers = next(iter(next(iter(state.values())).values()))
    visible = {k.split("/iiif/")[1].split("/")[0]: v.get("visibility") for k, v in layers.items()}
    assert visible == {"normals": True, "relit": False}, visible
    assert not _errors(log, start) and not errors, (_errors(log, start), errors)
    # OpenSeadragon's WebGL drawer could read every tile (CORS): no fallback to the canvas drawer
    assert not [m for m in console if "tainted" in m.lower()], console
    # the canvas area (right of the side panel): the relit object first, then the normals' blue (z up: b >> r, g)
    view = (slice(100, 700), slice(450, 1050))
    b0, b1 = before[view], after[view]
    assert b1[..., 2].mean() - b1[..., 0].mean() > 40 > b0[..., 2].mean() - b0[..., 0].mean()
    # no black disc: no-data is filled in on the relit image, transparent on the data layers
    assert (before[view].max(axis=-1) < 40).mean() < 0.002 and (after[view].max(axis=-1) < 40).mean() < 0.002


def test_demo_mosaic_spheres_are_filled_by_neighbours_or_flagged_and_transparent(demo):
    from functools import partial

    from stitching.blend import TileSource, blend_block
    from stitching.harmonise import harmonise_layer

    res, discs = _sphere_discs_in_mosaic(demo)
    tiles = res.attrs["stitch"]["tiles"]
    bit = 1 << res.attrs["flag_bits"]["calibration_sphere"]
    flags = np.asarray(res.read("flags"))
    rgb = np.asarray(res.read("rgb"))
    erti = json.loads((demo["iiif"] / "erti.json").read_text())
    top = erti["layers"]["colour"]["max"]
    with Image.open(demo["iiif"] / "iiif" / "colour" / "full" / "max" / "0" / "default.png") as im:
        exported = np.asarray(im)
    assert exported.shape == rgb.shape[1:] + (4,)
    rows, cols = np.mgrid[0 : rgb.shape[1], 0 : rgb.shape[2]]
    opened = [open_result(demo["result"].parent / f"{demo['result'].name}.tiles" / f"{t['name']}.zarr") for t in tiles]
    box = (0, rgb.shape[1], 0, rgb.shape[2])
    code = lambda v: np.clip(v / top * 255, 0, 255)  # noqa: E731 - the export's 8-bit colour
    # each tile's colour as the stitch harmonises it (a learnt basis's rgb takes the tile's gain)
    alone = [blend_block([TileSource(o.array("rgb"), np.array(t["transform"]),
                                     partial(harmonise_layer, "rgb", factor=t["factor"], basis=res.attrs["basis"]))], box)
             for o, t in zip(opened, tiles)]
    covered_diffs, own_diffs, n_flagged = [], [], 0
    for (x, y, r), k in discs:
        disc = (cols - x) ** 2 + (rows - y) ** 2 <= r * r
        seen = np.zeros(disc.shape, bool)
        for j, (value, weight) in enumerate(alone):
            cover = disc & (weight > 0)
            if j == k or cover.sum() < 50:
                continue
            seen |= cover
            # the mosaic there against that tile on its own (resampled into the mosaic)
            covered_diffs.append(np.abs(code(rgb[:, cover]) - code(value[:, cover])).mean())
        if seen.any():
            own_diffs.append(np.abs(code(alone[k][0][:, seen]) - code(rgb[:, seen])).mean())
        uncovered = disc & ~seen & (sum(w for _v, w in alone) - alone[k][1] == 0)
        if uncovered.any():
            n_flagged += int(uncovered.sum())
            assert (flags[uncovered] & bit).all()
            assert (exported[..., 3][uncovered] == 0).all()  # transparent in the export
    # measured: 0.0-2.3 codes mean per covering tile (where several cover, the blend averages them:
    # their registration and gains differ a little); the sphere's own pixels there are 10-17 codes off
    # With the demo's default learnt basis the rgb layer is each tile's mean colour over its own
    # lights, which differs a little between tiles that saw different lights: measured 1.0-5.2 codes.
    bound = 6.0 if res.attrs["basis"] == "rbf" else 3.0
    assert covered_diffs and max(covered_diffs) < bound, covered_diffs
    assert min(own_diffs) > 6, own_diffs
    assert n_flagged > np.pi * 18 ** 2  # at least the bottom-right tile's whole sphere: nobody else sees it
    # and nothing outside the spheres and the mosaic's edge is flagged or transparent
    nodata = (exported[..., 3] == 0)
    assert ((flags & bit) != 0).sum() == nodata.sum() - ((flags & (1 << res.attrs["flag_bits"]["outside_mosaic"])) != 0).sum()


def test_tessera_viewer_shows_no_data_as_a_checkerboard_not_a_black_disc(demo, demo_server, browser, artifacts_dir):
    from workers.bench.viewer import open_viewer

    url, log = demo_server
    res, discs = _sphere_discs_in_mosaic(demo)
    with _client(browser, 800, 800) as (page, errors):
        open_viewer(page, f"{url}index.html?panel=0")
        shot = _shot(page, artifacts_dir, "tessera-viewer-erti")
        # the bottom-right tile's sphere: no other tile covers it
        (x, y, r), _k = max(discs, key=lambda d: d[0][0] + d[0][1])
        cx, cy = page.evaluate(f"() => window.tessera.imageToCanvas({x}, {y})")
        z = page.evaluate("() => window.tessera.state.z")
    assert not errors
    inner = shot[int(cy - 0.5 * r * z) : int(cy + 0.5 * r * z), int(cx - 0.5 * r * z) : int(cx + 0.5 * r * z)]
    grey = inner.mean(axis=-1)
    assert inner.size and grey.min() > 180, grey.min()  # 0.75 and 0.90 grey cells: light, no black
    assert set(np.unique(np.rint(grey / 255 * 100))) <= {75.0, 90.0}, np.unique(grey)


def _line_strength(shot: np.ndarray, x: int, rows: slice, reach: int = 150) -> float:
    """The strongest line along ``rows`` in a column within ``reach`` of ``x``: the column's second
    difference across the row, averaged over the rows (grey levels). A seam along a tile edge is the
    same in every row and adds up; the mosaic's grout and tessera edges are slanted, cross a column in
    few rows, and average out."""
    grey = shot[rows].mean(axis=-1)
    d2 = (2 * grey[:, 1:-1] - grey[:, :-2] - grey[:, 2:]).mean(axis=0)  # index j: column j + 1
    return float(np.abs(d2[x - 1 - reach: x - 1 + reach]).max())


#: The strongest column a view may hold (:func:`_line_strength`, grey levels): the demo's texture
#: gives 0.2-0.7 at the tile edge's zoom, a line one grey level lighter than its neighbours 2.
LINE_STRENGTH = 1.5


def test_mirador_draws_no_line_at_a_tile_edge(browser, demo, demo_server, client_pages, artifacts_dir):
    url, log = demo_server
    start = len(log)
    tile = json.loads((demo["iiif"] / "iiif" / "relit" / "info.json").read_text())["tiles"][0]["width"]
    height = json.loads((demo["iiif"] / "manifest.json").read_text())["items"][0]["height"]
    with _client(browser, 1100, 800) as (page, errors):
        console: list[str] = []
        page.on("console", lambda m: console.append(m.text))
        page.goto(f"{client_pages}pages/{MIRADOR_PAGE}?manifest={url}manifest.json")
        _wait(page, "() => document.querySelector('.openseadragon-canvas canvas') !== null")
        opened = _settled_shot(page, artifacts_dir, "mirador-opened", log)
        # centre the view on the first vertical tile edge (x = tile), 60 image pixels across (13x)
        page.evaluate(f"() => window.mv.store.dispatch((Mirador.actions || Mirador).updateViewport('w1', "
                      f"{{x: {tile}, y: {height / 2}, zoom: {1 / 60}}}))")
        box = page.locator(".openseadragon-canvas").bounding_box()
        shot = _settled_shot(page, artifacts_dir, "mirador-tile-edge", log, unlike=opened)
    cx, cy = int(box["x"] + box["width"] / 2), int(box["y"] + box["height"] / 2)
    rows = slice(cy - 250, cy + 250)
    strength = _line_strength(shot, cx, rows)
    print(f"tile edge near x={cx}: the strongest column there is a line of {strength:.2f} grey levels")
    assert not errors and not [m for m in console if "tainted" in m.lower()], (errors, console)
    assert not _errors(log, start), _errors(log, start)  # every image Mirador asked for, at 13x, exists
    assert shot[rows, cx - 100: cx + 100].std() > 3  # the object, magnified, not an empty view
    assert strength < LINE_STRENGTH, strength
    seam = shot.copy()
    seam[:, cx] += 1.0  # a seam one grey level light at the tile edge is found in the same view
    assert _line_strength(seam, cx, rows) > LINE_STRENGTH


def test_a_vre_finds_the_relightable_data_in_the_manifest_with_prezi3(demo, demo_server):
    """Reading only the manifest (iiif-prezi3's models) a VRE finds the relight info.json and the .ptm by
    their declared formats and profiles, opens both, and finds the eRTI service, the thumbnail and the
    campaign's rights, attribution and provider."""
    from urllib.request import urlopen

    from iiif_prezi3 import Manifest

    from pipeline.io.export_manifest import PTM_FORMAT, RELIGHT_PROFILE

    url, log = demo_server
    start = len(log)
    with urlopen(f"{url}manifest.json") as r:
        manifest = Manifest(**json.loads(r.read()))
    rendering = [e.model_dump(exclude_none=True) for e in manifest.rendering]
    relight = [e for e in rendering if e.get("format") == "application/json" and e.get("profile") == RELIGHT_PROFILE]
    ptm = [e for e in rendering if e.get("format") == PTM_FORMAT]
    assert len(relight) == 1 and len(ptm) == 1, rendering
    with urlopen(str(relight[0]["id"])) as r:
        info = json.loads(r.read())
    assert (info["type"], info["colorspace"]) in (("bilinear", "mrgb"), ("ptm", "rgb"))
    with urlopen(str(info_url := str(relight[0]["id"]).replace("info.json", "plane_0.jpg"))) as r:
        assert r.status == 200 and r.read(3) == b"\xff\xd8\xff", info_url
    with urlopen(str(ptm[0]["id"])) as r:
        assert r.headers["Content-Type"] == PTM_FORMAT and r.read(8) == b"PTM_1.2\n"
    services = [s.model_dump(exclude_none=True) for s in manifest.service]
    assert any(s.get("profile") == "urn:tessera:erti:1" for s in services)
    from tests.conftest import REPO

    assert "urn:tessera:erti:1" in (REPO / "docs" / "EXPORT.md").read_text()  # the profile is documented
    thumb = manifest.thumbnail[0].model_dump(exclude_none=True)
    with urlopen(str(thumb["id"])) as r:
        assert r.status == 200 and "/iiif/relit/" in str(thumb["id"])
    assert str(manifest.rights).startswith("http://creativecommons.org/licenses/")
    assert manifest.requiredStatement is not None and manifest.provider
    assert not _errors(log, start)


def test_the_first_image_is_as_bright_as_the_mean_capture(demo):
    """The manifest's first image (relit) against the mean of every tile's photos, in display codes."""
    from pipeline.io.capture import open_capture
    from pipeline.luminance import linear_to_srgb

    manifest = json.loads((demo["iiif"] / "manifest.json").read_text())
    first = manifest["items"][0]["items"][0]["items"][0]["body"]["items"][0]
    assert "/iiif/relit/" in first["id"] and manifest["thumbnail"][0]["id"].split("/full/")[0] in first["id"]
    with Image.open(demo["iiif"] / "iiif" / "relit" / "full" / "max" / "0" / "default.jpg") as im:
        relit = np.asarray(im.convert("RGB")).astype(np.float64)
    from pipeline.io.campaign import load_campaign

    root, campaign = load_campaign(demo["campaign"])
    means = []
    for tile in campaign.tiles:
        cs = open_capture(root / tile.path)
        stack = cs.load().astype(np.float64) / float(2 ** cs.bit_depth - 1)
        # the photos as a display shows them (sRGB), like the relit image
        means.append(255 * (linear_to_srgb(stack.mean(axis=0)) if cs.encoding == "linear" else stack.mean(axis=0)).mean())
    ratio = relit.mean() / np.mean(means)
    print(f"relit mean {relit.mean():.1f}, mean capture {np.mean(means):.1f}: ratio {ratio:.3f}")
    assert abs(ratio - 1) < 0.10, ratio
