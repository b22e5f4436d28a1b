"""The WebGL eRTI viewer in headless Chromium: it draws, relights (eq. 4.8), reacts to every control.

Screenshots go to $TESSERA_TEST_ARTIFACTS (default test-artifacts/) as viewer-*.png.
"""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from pipeline.io.export_common import decode_image
from pipeline.io.export_tiles import tile_regions
from pipeline.render import RenderParams, relight
from tests.pipeline.io.export_helpers import GOLD, STONE
from tests.viewer.conftest import SIZE, TILE, erti_meta

pytestmark = pytest.mark.browser

H, W = SIZE
# lights within 14 degrees of the camera axis: a tessera tilted by up to 6 degrees (the preset) mirrors
# one of them towards the camera, while a matte stone's cosine changes by 3 % at most
WIDE = [(0.6 * np.cos(a), 0.6 * np.sin(a)) for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)]
NEAR_AXIS = [(r * np.cos(a + r * 9), r * np.sin(a + r * 9)) for r in (0.1, 0.2)
             for a in np.linspace(0, 2 * np.pi, 6, endpoint=False)]


def _save(artifacts_dir, name, image):
    Image.fromarray(np.asarray(image, np.uint8)).save(artifacts_dir / f"viewer-{name}.png")


def _level0(folder, layer, meta):
    """A layer at full resolution, reassembled from its level-0 tiles (what the browser receives)."""
    fmt = meta["layers"][layer]["format"]
    out = None
    for x, y, w, h, ws, hs in tile_regions(W, H, TILE, 1):
        tile = decode_image(folder / "iiif" / layer / f"{x},{y},{w},{h}" / f"{ws},{hs}" / "0" / f"default.{fmt}")
        if out is None:
            out = np.zeros((H, W) + tile.shape[2:], np.uint8)
        out[y : y + h, x : x + w] = tile
    return out


def test_canvas_shows_the_relit_mosaic(open_page, artifacts_dir):
    v = open_page()
    shot = v.canvas()
    _save(artifacts_dir, "overhead", shot)
    img = v.in_image(shot)
    assert img.std() > 15  # tesserae, grout and gold: far from a flat colour
    background = np.all(np.abs(img - 18) < 3, axis=-1)  # the clear colour 0.07 * 255
    assert background.mean() < 0.01 and img.mean() > 20
    assert not v.errors


def test_moving_the_light_lights_up_gold_much_more_than_stone(open_page, exported, artifacts_dir):
    _, materials, _ = exported
    gold, stone = materials == GOLD, materials == STONE
    # the glossy end of the art historians' ranges for mosaics (table 5.2: kd 0.8-1.5, ks 0.65-0.9)
    v = open_page("panel=0&kd=0.8&ks=0.9", viewport=(2 * W, 2 * H))

    def sweep(layer):
        v.set(layer=layer)
        frames, shots = [], []
        for lu, lv in NEAR_AXIS:
            v.set(lu=float(lu), lv=float(lv))
            shots.append(v.canvas())
            frames.append(v.in_image(shots[-1]).mean(axis=-1))
        frames = np.stack(frames)
        return frames.max(axis=0) - frames.min(axis=0), shots  # how much each pixel changes

    change, shots = sweep("erti")
    gap = np.full((shots[0].shape[0], 8, 3), 255, np.uint8)
    _save(artifacts_dir, "light-moves", np.concatenate([shots[0], gap, shots[4], gap, shots[9]], axis=1))
    ptm_change, _ = sweep("ptm")
    ratio = change[gold].mean() / change[stone].mean()
    ptm_ratio = ptm_change[gold].mean() / ptm_change[stone].mean()
    # measured: gold changes by 30 gray levels, stone by 9 (ratio 3.2; 2.8 with pipeline.render and
    # more lights); in the plain PTM rendering both change alike (ratio 1.1): the gloss term makes it
    assert ratio > 2.2, (change[gold].mean(), change[stone].mean())
    assert change[gold].mean() > 15  # gray levels: visible, not just measurable
    assert ptm_ratio < 1.6 and ratio > 1.6 * ptm_ratio, (ratio, ptm_ratio)


def _expected(folder, meta, res, params, model, gloss_classes=None):
    """eq. 4.8 by pipeline.render on the layers as the browser gets them (dequantised tiles), 0..255."""
    coef = np.zeros((6, H, W))
    for p in meta["planes"]:
        t = _level0(folder, p["layer"], meta)[..., p["channel"]] / 255.0
        coef[p["index"]] = (t - p["bias"]) * p["scale"]
    layers = {
        "coefficients": coef,
        "rgb": np.moveaxis(_level0(folder, "colour", meta) / 255.0 * meta["layers"]["colour"]["max"], -1, 0),
        "normals": np.moveaxis(_level0(folder, "normals", meta) / 255.0 * 2 - 1, -1, 0),
        "g2": _level0(folder, "g2", meta) / 255.0,  # G / max G
        "classes": res.read("classes"),
    }
    light = (params["lu"], params["lv"], np.sqrt(1 - params["lu"] ** 2 - params["lv"] ** 2))
    rp = RenderParams(kd=params["kd"], ks=params["ks"], ka=params["ka"], alpha=params["alpha"], gloss="g2",
                      specular=model, gloss_scale=1.0, gloss_classes=gloss_classes)
    value = np.clip(res.attrs["luminance_scale"] / 65535.0 * relight(layers, light, rp), 0, 1)
    srgb = np.where(value <= 0.0031308, 12.92 * value, 1.055 * value ** (1 / 2.4) - 0.055)  # linear result
    return np.moveaxis(255 * srgb, 0, -1)


PARAMS = dict(lu=0.25, lv=0.15, kd=1.2, ks=0.8, ka=0.05, alpha=60.0)


def test_viewer_computes_eq_4_8_like_pipeline_render(open_page, exported, artifacts_dir):
    folder, _, res = exported
    meta = erti_meta(exported)
    for model in ("phong", "blinn"):
        v = open_page(f"panel=0&layer=erti&x={W / 2}&y={H / 2}&z=1&model={model}&gloss=g2", viewport=(W, H))
        v.set(**PARAMS)
        shot = v.canvas().astype(np.float64)
        diff = np.abs(shot - _expected(folder, meta, res, PARAMS, model))
        # float32 shader vs float64 numpy, then 8-bit output rounding: 1 code; a few pixels on the
        # steep alpha = 60 lobe may differ by more
        assert np.percentile(diff, 99) <= 1.5, (model, np.percentile(diff, [50, 99, 100]))
        assert diff.mean() < 0.6
    _save(artifacts_dir, "eq48-blinn", shot)


def test_gloss_only_on_the_glossy_classes(browser, exported, tmp_path):
    import shutil

    import zarr

    from pipeline.io.export_iiif import export_iiif
    from pipeline.io.result import open_result
    from workers.bench.viewer import static_server
    from tests.viewer.conftest import ViewerPage

    _, materials, res = exported
    classes = res.read("classes")
    glossy = int(np.bincount(classes[materials == GOLD]).argmax())  # the class the gold falls in
    path = tmp_path / "r.zarr"
    shutil.copytree(res.path, path)
    zarr.open_group(str(path), mode="r+").attrs["gloss_classes"] = [glossy]
    res2 = open_result(path)
    folder = export_iiif(res2, tmp_path / "out", tile_size=TILE, colour_format="png")
    meta = erti_meta((folder,))
    assert meta["gloss_classes"] == [glossy]
    with static_server(folder) as url:
        page = browser.new_page(viewport={"width": W, "height": H}, device_scale_factor=1)
        try:
            v = ViewerPage(page, f"{url}index.html?panel=0&layer=erti&x={W / 2}&y={H / 2}&z=1", SIZE)
            v.set(**PARAMS)
            shot = v.canvas().astype(np.float64)
        finally:
            page.close()
    expected = _expected(folder, meta, res2, PARAMS, "phong", gloss_classes=(glossy,))
    diff = np.abs(shot - expected)
    assert np.percentile(diff, 99) <= 1.5 and diff.mean() < 0.6  # as in the test above
    # and it is not the same picture as gloss everywhere: the other classes lost their highlights
    everywhere = _expected(folder, meta, res2, PARAMS, "phong")
    other = classes != glossy
    assert np.abs(everywhere - expected)[other].max() > 10


def test_drew_basis_is_relit_like_pipeline_render(browser, tmp_path):
    """Drew et al.'s basis (lu, lv, lw, lu^2, lu lv, 1): the shader weights planes by their monomials."""
    from pipeline.io.export_iiif import export_iiif
    from pipeline.io.result import open_result
    from tests.pipeline.io.export_helpers import simulated_result
    from tests.viewer.conftest import ViewerPage
    from workers.bench.viewer import static_server

    h, w = 48, 64
    path, _ = simulated_result(tmp_path / "d.zarr", size=(h, w), basis="drew")
    res = open_result(path)
    folder = export_iiif(res, tmp_path / "out", tile_size=64, colour_format="png")
    meta = erti_meta((folder,))
    assert meta["monomials"] == [[1, 0, 0], [0, 1, 0], [0, 0, 1], [2, 0, 0], [1, 1, 0], [0, 0, 0]]
    light = (-0.45, 0.3)
    with static_server(folder) as url:
        page = browser.new_page(viewport={"width": w, "height": h}, device_scale_factor=1)
        try:
            v = ViewerPage(page, f"{url}index.html?panel=0&layer=ptm&x={w / 2}&y={h / 2}&z=1", (h, w))
            v.set(lu=light[0], lv=light[1])
            shot = v.canvas().astype(np.float64)
        finally:
            page.close()
    image = lambda name: decode_image(folder / "iiif" / name / f"0,0,{w},{h}" / f"{w},{h}" / "0" / "default.png")
    coef = np.zeros((6, h, w))
    for p in meta["planes"]:
        coef[p["index"]] = (image(p["layer"])[..., p["channel"]] / 255.0 - p["bias"]) * p["scale"]
    rgb = np.moveaxis(image("colour") / 255.0 * meta["layers"]["colour"]["max"], -1, 0)
    lw = np.sqrt(1 - light[0] ** 2 - light[1] ** 2)
    out = relight({"coefficients": coef, "rgb": rgb}, (*light, lw), RenderParams(mode="ptm", basis="drew"))
    value = np.clip(res.attrs["luminance_scale"] / 65535.0 * out, 0, 1)
    expected = np.moveaxis(255 * np.where(value <= 0.0031308, 12.92 * value, 1.055 * value ** (1 / 2.4) - 0.055), 0, -1)
    diff = np.abs(shot - expected)
    assert np.percentile(diff, 99) <= 1.5 and diff.mean() < 0.6  # as for the PTM above


def test_sliders_change_the_image(open_page, exported):
    _, materials, _ = exported
    v = open_page("panel=1&layer=erti", viewport=(1000, 600))  # the panel covers the right-hand 240 pixels
    page = v.page
    gold, stone = materials == GOLD, materials == STONE
    x_max = (1000 - 240 - 10)  # compare only pixels left of the panel
    cols = np.array([v.page.evaluate(f"() => window.tessera.imageToCanvas({c + 0.5}, 0)[0]") for c in (0, W - 1)])
    visible = np.zeros(SIZE, bool)
    visible[:, : int(W * min(1.0, (x_max - cols[0]) / (cols[1] - cols[0])))] = True
    v.set(lu=0.1, lv=0.05)

    def grab():
        return v.in_image(v.canvas()).mean(axis=-1)

    base = grab()
    page.fill("#ks", "2")
    v.wait()
    assert v.state()["ks"] == 2
    after = grab()
    d = np.abs(after - base)
    # ks scales only the specular term: gold brightens, matte stone (G ~ 0) stays
    assert d[gold & visible].mean() > 3 * d[stone & visible].mean() and d[gold & visible].mean() > 3
    for sel, value in (("#kd", "0.5"), ("#ka", "0.3"), ("#alpha", "10")):
        before = grab()
        page.fill(sel, value)
        v.wait()
        assert v.state()[sel[1:]] == float(value)
        assert np.abs(grab() - before)[visible].mean() > 1, sel
    for sel, value in (("#model", "blinn"), ("#gloss", "g3"), ("#gloss", "none")):
        before = grab()
        page.select_option(sel, value)
        v.wait()
        assert v.state()[sel[1:]] == value
        assert np.abs(grab() - before)[gold & visible].mean() > 0.5, (sel, value)
    page.wait_for_function("() => location.search.includes('gloss=none') && location.search.includes('ks=2')")


def test_url_parameters_restore_a_view(open_page):
    q = "panel=0&lu=0.5&lv=-0.25&kd=1.1&ks=0.8&ka=0.1&alpha=90&gloss=g3&model=blinn&layer=erti&x=80&y=60&z=2.5"
    v = open_page(q)
    s = v.state()
    assert (s["lu"], s["lv"], s["kd"], s["ks"], s["ka"], s["alpha"]) == (0.5, -0.25, 1.1, 0.8, 0.1, 90)
    assert (s["gloss"], s["model"], s["layer"], s["x"], s["y"], s["z"]) == ("g3", "blinn", "erti", 80, 60, 2.5)
    assert v.page.eval_on_selector("#model", "e => e.value") == "blinn"
    shot = v.canvas()
    # the same view reached by hand draws the same pixels
    w = open_page()
    w.set(lu=0.5, lv=-0.25, kd=1.1, ks=0.8, ka=0.1, alpha=90, gloss="g3", model="blinn", layer="erti", x=80, y=60,
          z=2.5)
    assert np.array_equal(w.canvas(), shot)


def test_render_scale_parameter(open_page):
    v = open_page("panel=0&res=0.5", viewport=(400, 300))
    size = v.page.evaluate("() => [window.tessera.canvas.width, window.tessera.canvas.height]")
    assert size == [200, 150]  # half the device resolution, stretched by CSS
    img = v.in_image(v.canvas())
    assert img.std() > 15 and "res=0.5" in v.page.evaluate("() => window.tessera.query()")


def test_layer_switch_shows_each_stored_layer(open_page, exported, artifacts_dir):
    folder, _, _ = exported
    meta = erti_meta(exported)
    v = open_page(f"panel=0&x={W / 2}&y={H / 2}&z=1", viewport=(W, H))
    shots = []
    for layer, source in (("colour", "colour"), ("normals", "normals"), ("gloss", "g2"), ("classes", "classes"),
                          ("mean", "mean")):
        v.set(layer=layer)  # the select itself is exercised in test_layer_select_and_drag_and_circular_control
        shot = v.canvas().astype(np.float64)
        tile = _level0(folder, source, meta).astype(np.float64)
        tile = tile[..., None].repeat(3, -1) if tile.ndim == 2 else tile
        # a stored layer is shown texel for texel (zoom 1): equal up to the colour-managed 1-code rounding
        assert np.abs(shot - tile).max() <= 1, layer
        shots.append(shot)
    _save(artifacts_dir, "layers", np.concatenate(shots, axis=1))


def test_layer_select_and_drag_and_circular_control(open_page):
    v = open_page("panel=1", viewport=(900, 600))
    page = v.page
    page.select_option("#layer", "normals")
    assert v.state()["layer"] == "normals"
    page.select_option("#layer", "erti")
    box = page.locator("#view").bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    r = min(box["width"], box["height"]) / 2
    page.mouse.move(cx + 0.5 * r, cy)
    page.mouse.down()
    s = v.state()
    assert s["lu"] == pytest.approx(0.5, abs=0.01) and s["lv"] == pytest.approx(0.0, abs=0.01), s
    page.mouse.move(cx + 0.5 * r, cy - 0.4 * r, steps=4)  # drag up: light from the top (y up)
    page.mouse.up()
    s = v.state()
    assert s["lv"] == pytest.approx(0.4, abs=0.01)
    # shift-drag pans, the wheel zooms, the light stays
    x0, z0 = s["x"], s["z"]
    page.keyboard.down("Shift")
    page.mouse.move(cx, cy)
    page.mouse.down()
    page.mouse.move(cx + 100, cy, steps=3)
    page.mouse.up()
    page.keyboard.up("Shift")
    page.mouse.wheel(0, -300)
    v.wait()
    s = v.state()
    assert s["x"] < x0 and s["z"] > z0 and s["lv"] == pytest.approx(0.4, abs=0.01)
    # the circular control: a click at its top edge puts the light near the horizon, up
    pad = page.locator("#lightpad").bounding_box()
    page.mouse.click(pad["x"] + pad["width"] / 2, pad["y"] + 6)
    s = v.state()
    assert s["lu"] == pytest.approx(0.0, abs=0.03) and s["lv"] > 0.95


def test_device_tilt_moves_the_light(open_page):
    v = open_page("panel=1", viewport=(900, 600))
    v.page.context.grant_permissions(["accelerometer", "gyroscope", "magnetometer"])
    v.page.check("#tilt")
    v.page.wait_for_function("() => window.tessera.tiltActive === true")  # after the permission prompt
    # fire the events and read the state in one synchronous script, so a real (sensor-less) event
    # Chromium may deliver in between cannot interleave
    s = v.page.evaluate("""() => {
      const fire = (beta, gamma) => window.dispatchEvent(new DeviceOrientationEvent('deviceorientation', {beta, gamma}));
      fire(40, 0); fire(40, 30);  // rest pose, then 30 degrees to the right
      return {...window.tessera.state}; }""")
    assert s["lu"] == pytest.approx(0.5, abs=0.01) and s["lv"] == pytest.approx(0.0, abs=0.01), s


def test_deep_zoom_fetches_the_level_it_needs(open_page):
    requested: list[str] = []
    v = open_page("panel=0", viewport=(112, 80))  # fits at zoom 0.5: scale factor 2
    v.page.on("request", lambda r: requested.append(r.url))
    tiles = v.page.evaluate("() => [...window.tessera.cache.keys()]")
    assert tiles and all(k.split("/")[1] in ("1", "2") for k in tiles)  # levels 1 (s = 2) and the top
    v.set(z=4.0, x=30.0, y=30.0)  # deep zoom on the top-left corner: level 0, one tile
    level0 = [u for u in requested if "/0,0,64,64/64,64/" in u]
    assert level0 and not any("/128,128," in u for u in requested)  # only what is on screen
    # panning at deep zoom keeps GPU memory bounded: least recently drawn textures are dropped
    v.page.evaluate("() => { window.tessera.options.maxTextures = 12; }")
    for x, y in ((30, 30), (190, 30), (190, 130), (30, 130), (110, 80)):
        v.set(x=float(x), y=float(y))  # ready() = every visible tile loaded and drawn
    cached = v.page.evaluate("() => window.tessera.cache.size")
    loaded = len({u for u in requested if "/default." in u})
    # at most the cap, plus what one view draws (<= 4 tiles x 5 layers) and the top level (5 layers)
    assert cached <= 12 + 20 + 5 and loaded > cached


def test_real_icon_capture_gilding_lights_up(browser, shared_data, tmp_path, artifacts_dir):
    """The real hand-held icon (72 JPEGs), fitted at half resolution, exported and relit: the gilding
    changes more than the paint when the light circles at 37 degrees from the axis."""
    from pipeline.fit import FitOptions, fit_stack
    from pipeline.io.capture import open_capture
    from pipeline.io.export_iiif import export_iiif
    from pipeline.io.result import open_result, write_result
    from tests.viewer.conftest import ViewerPage
    from workers.bench.viewer import static_server

    cs = open_capture(shared_data / "icon-handheld")
    stack = cs.load()[:, ::2, ::2]  # 198 x 201: the test stays fast
    layers, info = fit_stack(stack, cs.lights, options=FitOptions(encoding=cs.encoding), return_info=True)
    attrs = {"lights": cs.lights.tolist(), "basis": "ptm", "terms": list(info["terms"]),
             "luminance_scale": float(info["scale"]), "bit_depth": cs.bit_depth, "encoding": cs.encoding,
             "thresholds": [float(t) for t in info["thresholds"]], "flag_bits": dict(info["flag_bits"])}
    res = open_result(write_result(tmp_path / "icon.zarr", layers, attrs))
    folder = export_iiif(res, tmp_path / "out", tile_size=128)
    h, w = stack.shape[1:3]
    g2 = res.read("g2")
    shiny, matte = g2 >= np.quantile(g2, 0.9), g2 <= np.quantile(g2, 0.5)
    with static_server(folder) as url:
        page = browser.new_page(viewport={"width": 2 * w, "height": 2 * h}, device_scale_factor=1)
        try:
            v = ViewerPage(page, f"{url}index.html?panel=0", (h, w))
            changes = {}
            for layer in ("erti", "ptm"):
                v.set(layer=layer)
                frames, shots = [], []
                for lu, lv in WIDE:
                    v.set(lu=float(lu), lv=float(lv))
                    shots.append(v.canvas())
                    frames.append(v.in_image(shots[-1]).mean(axis=-1))
                changes[layer] = np.ptp(np.stack(frames), axis=0)
                if layer == "erti":
                    gap = np.full((shots[0].shape[0], 8, 3), 255, np.uint8)
                    _save(artifacts_dir, "icon", np.concatenate([shots[0], gap, shots[2], gap, shots[5]], axis=1))
        finally:
            page.close()
    ratio = {k: c[shiny].mean() / c[matte].mean() for k, c in changes.items()}
    # measured: the glossiest tenth (G2, mostly the gilded halo) changes by 107 gray levels over the
    # circle, the matte half by 64 (ratio 1.66); the plain PTM already shows part of it (1.41) and the
    # gloss term adds the rest. Real gilding is far less of a mirror than the simulated gold.
    assert ratio["erti"] > 1.4
    assert ratio["erti"] > ratio["ptm"] + 0.1


def test_panel_starts_collapsed_on_a_phone_and_open_on_a_desktop(open_page, artifacts_dir):
    phone = open_page("", viewport=(390, 844))
    assert phone.page.evaluate("() => document.getElementById('panel').classList.contains('hidden')")
    box = phone.page.locator("#panel").bounding_box()
    assert box["width"] * box["height"] < 0.02 * 390 * 844  # only the toggle shows: the image is free
    _save(artifacts_dir, "phone", phone.canvas())
    phone.page.locator("#toggle").click()
    assert not phone.page.evaluate("() => document.getElementById('panel').classList.contains('hidden')")
    desktop = open_page("", viewport=(1280, 800))
    assert not desktop.page.evaluate("() => document.getElementById('panel').classList.contains('hidden')")


def test_classes_layer_shows_a_legend_of_its_classes(open_page, exported):
    meta = erti_meta(exported)
    palette, thresholds = meta["layers"]["classes"]["palette"], meta["layers"]["classes"]["thresholds"]
    v = open_page("panel=0&layer=classes")
    v.wait()
    legend = v.page.locator("#legend")
    assert legend.is_visible()
    entries = legend.locator(".entry").all_inner_texts()
    assert len(entries) == len(palette) and entries[0].startswith("class 0: MV <")
    assert f"{thresholds[0]:.2f}" in entries[0] and f"{thresholds[-1]:.2f}" in entries[-1]
    colours = legend.locator(".swatch").evaluate_all("(els) => els.map((e) => getComputedStyle(e).backgroundColor)")
    assert colours == [f"rgb({r}, {g}, {b})" for r, g, b in palette]
    v.set(layer="erti")
    assert not legend.is_visible()  # only with the classes layer


def test_scale_bar_when_the_pixel_size_is_known(open_page, exported):
    import json

    folder = exported[0]
    assert erti_meta(exported)["pixel_size_mm"] is None  # the simulated capture says none
    meta = {**erti_meta(exported), "pixel_size_mm": 0.1}
    (folder / "erti-mm.json").write_text(json.dumps(meta))
    v = open_page("panel=0&erti=erti-mm.json")
    v.wait()
    bar = v.page.locator("#scalebar")
    assert bar.is_visible()
    length_mm = float(bar.get_attribute("data-mm"))
    z, dpr = v.page.evaluate("() => [window.tessera.state.z, window.tessera.canvas.width / window.tessera.canvas.clientWidth]")
    width = bar.locator(".bar").evaluate("(e) => parseFloat(e.style.width)")
    assert width == pytest.approx(length_mm / 0.1 * z / dpr, abs=0.1) and 40 < width <= 130
    assert bar.locator(".label").inner_text() in (f"{length_mm:g} mm", f"{length_mm / 10:g} cm")
    plain = open_page("panel=0")
    plain.wait()
    assert not plain.page.locator("#scalebar").is_visible()  # no pixel size: no bar


def test_progressive_redraw_renders_at_half_resolution_while_dragging(open_page, artifacts_dir):
    v = open_page("panel=0", viewport=(2 * W, 2 * H))
    full = v.page.evaluate("() => [window.tessera.canvas.width, window.tessera.canvas.height]")
    centre = v.page.evaluate(f"() => window.tessera.imageToCanvas({W / 2}, {H / 2})")
    sharp = v.canvas()
    box = v.page.locator("#view").bounding_box()
    v.page.mouse.move(box["x"] + box["width"] * 0.6, box["y"] + box["height"] * 0.4)
    v.page.mouse.down()  # dragging the light on the image
    v.page.mouse.move(box["x"] + box["width"] * 0.62, box["y"] + box["height"] * 0.42)
    half = v.page.evaluate("() => [window.tessera.canvas.width, window.tessera.canvas.height, window.tessera.dragging]")
    assert half[:2] == [round(full[0] / 2), round(full[1] / 2)] and half[2] is True
    # the same view (image centre at the same place on screen), drawn at a quarter of the pixels
    assert v.page.evaluate(f"() => window.tessera.imageToCanvas({W / 2}, {H / 2})") == pytest.approx(centre, abs=1)
    dragged = v.canvas()
    v.page.mouse.up()
    assert v.page.evaluate("() => [window.tessera.canvas.width, window.tessera.canvas.height]") == full
    released = v.canvas()
    _save(artifacts_dir, "progressive", np.concatenate([dragged, released], axis=1))
    # the same picture while dragging (a quarter of the pixels, stretched), then full resolution again
    assert dragged.std() > 15 and np.abs(dragged.astype(float) - released).mean() < 12
    assert sharp.shape == released.shape
