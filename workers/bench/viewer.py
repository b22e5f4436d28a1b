"""``tessera bench viewer``: redraw time of the WebGL viewer after a light move, at 1920 x 1080, in
headless Chromium (software WebGL), written into the ``## viewer`` section of BENCHMARKS.md.

Also home of what the viewer's tests and this benchmark share: a small synthetic mosaic result (gold
tesserae in a halo among matte stones, PTM fitted per pixel with least squares, gloss from the fit's
residuals, eq. 4.4 and 4.5), a static file server on 127.0.0.1 and the Chromium launcher.
"""

from __future__ import annotations

import contextlib
import logging
import os
import statistics
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import typer

from pipeline.fit import FitOptions, fit_stack
from workers.bench.common import write_section

logger = logging.getLogger(__name__)

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--disable-quic", "--no-first-run",
    # software WebGL 2 through ANGLE on SwiftShader (Chromium refuses SwiftShader WebGL without it)
    "--enable-unsafe-swiftshader", "--use-gl=angle", "--use-angle=swiftshader",
]
PTM_TERMS = ["lu^2", "lv^2", "lu*lv", "lu", "lv", "1"]
#: How long the benchmark waits for the viewer to load its tiles (a loaded 2-core machine is slow).
LOAD_TIMEOUT_MS = 300000


def hemisphere_lights(n: int, *, min_elevation: float = 15.0, max_elevation: float = 80.0) -> np.ndarray:
    """``n`` light directions on a spiral over the hemisphere, (N, 3) unit vectors."""
    i = np.arange(n)
    el = np.deg2rad(min_elevation + (max_elevation - min_elevation) * (i + 0.5) / n)
    az = i * np.pi * (3 - np.sqrt(5))
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)


def synthetic_mosaic(height: int = 96, width: int = 128, *, n_lights: int = 30, tessera: int = 12,
                     seed: int = 0) -> tuple[dict[str, np.ndarray], dict[str, Any], dict[str, np.ndarray]]:
    """A mosaic's eRTI layers, from a known scene: gold tesserae in a central halo, matte stones around.

    Each tessera is a flat facet, gold tilted by up to 12 degrees, stones by up to 5. Luminance per light: Lambertian
    ``albedo (N . l)`` for every material plus a Phong lobe (exponent 40) on gold. The PTM is fitted to
    it by least squares; G2 and G3 are the fit's mean squared and cubed residuals (eq. 4.4, 4.5).

    Returns
    -------
    layers : dict
        Result layers (channel-first) as :func:`pipeline.io.result.write_result` takes them.
    attrs : dict
        Result attributes (PTM basis, lights, 8-bit sRGB capture).
    truth : dict
        ``material`` (Y, X) uint8: 0 grout, 1 matte stone, 2 gold.
    """
    rng = np.random.default_rng(seed)
    rows, cols = np.mgrid[0:height, 0:width]
    ti, tj = rows // tessera, cols // tessera
    n_ti, n_tj = ti.max() + 1, tj.max() + 1
    grout = ((rows % tessera) < 2) | ((cols % tessera) < 2)
    cy, cx = (n_ti - 1) / 2, (n_tj - 1) / 2
    rad = np.hypot(np.arange(n_ti)[:, None] - cy, np.arange(n_tj)[None, :] - cx)
    gold_tile = rad <= max(1.0, 0.3 * min(n_ti, n_tj))
    material = np.where(grout, 0, np.where(gold_tile[ti, tj], 2, 1)).astype(np.uint8)
    # a facet normal per tessera
    # gold is set at angles on purpose (it glitters); stones lie flatter
    tilt = np.deg2rad(rng.uniform(0, 1, (n_ti, n_tj)) * np.where(gold_tile, 12.0, 5.0))
    azim = rng.uniform(0, 2 * np.pi, (n_ti, n_tj))
    nt = np.stack([np.sin(tilt) * np.cos(azim), np.sin(tilt) * np.sin(azim), np.cos(tilt)])
    normals = np.where(grout[None], np.array([0.0, 0.0, 1.0])[:, None, None], nt[:, ti, tj])
    stone_colours = rng.uniform(0.25, 0.9, (n_ti, n_tj, 3))
    colour = np.where(material[..., None] == 2, np.array([1.0, 0.78, 0.32]), stone_colours[ti, tj])
    colour = np.where(material[..., None] == 0, np.array([0.45, 0.42, 0.40]), colour)
    albedo = np.where(material == 0, 0.35, np.where(material == 2, 0.55, 0.75))
    spec = np.where(material == 2, 1.6, 0.0)

    lights = hemisphere_lights(n_lights)
    nl = np.einsum("lc,cyx->lyx", lights, normals)
    refl = 2 * nl[:, None] * normals[None] - lights[:, :, None, None]
    rv = np.clip(refl[:, 2], 0, None)
    lum = albedo * np.clip(nl, 0, None) + spec * rv**40 * (nl > 0)
    lum /= lum.max()

    a = np.stack([lights[:, 0] ** 2, lights[:, 1] ** 2, lights[:, 0] * lights[:, 1],
                  lights[:, 0], lights[:, 1], np.ones(n_lights)], axis=1)
    flat = lum.reshape(n_lights, -1)
    coef = np.linalg.pinv(a) @ flat
    resid = a @ coef - flat
    mean = flat.mean(axis=0)
    layers = {
        "coefficients": coef.reshape(6, height, width).astype(np.float32),
        "rgb": np.moveaxis(colour / colour.mean(axis=-1, keepdims=True), -1, 0).astype(np.float32),
        "g2": (resid**2).mean(axis=0).reshape(height, width).astype(np.float32),
        "g3": (np.abs(resid) ** 3).mean(axis=0).reshape(height, width).astype(np.float32),
        "mean": mean.reshape(height, width).astype(np.float32),
        "variance": flat.var(axis=0).reshape(height, width).astype(np.float32),
        "normals": normals.astype(np.float32),
        "flags": np.zeros((height, width), np.uint16),
    }
    thresholds = [float(np.quantile(mean, 0.15))]
    layers["classes"] = np.digitize(layers["mean"], thresholds).astype(np.uint8)
    attrs = {
        "lights": lights.tolist(), "light_positions": None, "basis": "ptm", "terms": PTM_TERMS,
        "solver": "svd", "luminance_scale": 250.0, "bit_depth": 8, "encoding": "srgb",
        "params": {"synthetic": True, "seed": seed}, "thresholds": thresholds, "gloss_classes": [1],
        "flag_bits": {}, "condition": {}, "source": "synthetic-mosaic", "normals_method": "photometric-stereo",
    }
    return layers, attrs, {"material": material}


def write_synthetic_result(path: str | Path, **kwargs) -> tuple[Path, dict[str, np.ndarray]]:
    """Write :func:`synthetic_mosaic` as a result group; returns the path and the truth."""
    from pipeline.io.result import write_result  # lazy: pipeline.io.result, loaded when write_synthetic_result() runs, not at every command's start

    layers, attrs, truth = synthetic_mosaic(**kwargs)
    return write_result(path, layers, attrs, overwrite=True), truth


def write_rbf_result(path: str | Path, *, height: int, width: int, seed: int = 1) -> Path:
    """An rbf result of ``height x width``: a simulated 128 x 128 mosaic fitted with the rbf basis,
    its layers tiled to the size (a redraw costs the same per pixel whatever the values)."""
    from pipeline.simulate import load_scene, render  # lazy: pipeline.simulate, loaded when write_rbf_result() runs, not at every command's start

    from pipeline.io.result import write_result  # lazy: pipeline.io.result, loaded when write_rbf_result() runs, not at every command's start

    sim = render(load_scene("mosaic", {"size": [128, 128], "seed": seed}))
    layers, info = fit_stack(sim.images, sim.lights, options=FitOptions(encoding=sim.meta["encoding"], basis="rbf"),
                             return_info=True)
    reps = (-(-height // 128), -(-width // 128))
    big = {k: np.tile(v, (1,) * (v.ndim - 2) + reps)[..., :height, :width] for k, v in layers.items()}
    attrs = {"lights": np.asarray(sim.lights).tolist(), "light_positions": None, "basis": "rbf",
             "terms": list(info["terms"]), "solver": "qr", "luminance_scale": float(info["scale"]), "bit_depth": 16,
             "encoding": sim.meta["encoding"], "params": {"synthetic": True}, "thresholds": list(info["thresholds"]),
             "gloss_classes": None, "flag_bits": dict(info["flag_bits"]), "condition": {},
             "source": "simulated mosaic, tiled", "normals_method": info["normals_method"],
             "basis_model": info["basis_model"]}
    return write_result(path, big, attrs, overwrite=True)


@contextlib.contextmanager
def static_server(folder: str | Path) -> Iterator[str]:
    """Serve ``folder`` on 127.0.0.1 at a free port in a thread; yields the base URL."""
    from workers.viewer.server import static_server as serve  # lazy: workers.viewer.server, loaded when static_server() runs, not at every command's start

    with serve(folder) as (url, _log):
        yield url


@contextlib.contextmanager
def chromium(width: int, height: int) -> Iterator[Any]:
    """A headless Chromium page of ``width x height`` CSS pixels (device pixel ratio 1)."""
    from playwright.sync_api import sync_playwright  # lazy: playwright.sync_api, loaded when chromium() runs, not at every command's start

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": width, "height": height}, device_scale_factor=1)
            yield page
        finally:
            browser.close()


def open_viewer(page, url: str, *, timeout_ms: int = 60000) -> None:
    """Load the viewer and wait until every visible tile is drawn (raises with the page's error)."""
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(url)
    page.wait_for_function("() => (window.tessera && window.tessera.loaded) || window.tesseraError",
                           timeout=timeout_ms)
    err = page.evaluate("() => window.tesseraError || null")
    if err or errors:
        raise RuntimeError(f"the viewer failed to start: {err or errors}")
    page.evaluate(f"() => window.tessera.ready({timeout_ms})")


def measure_redraws(page, moves: int = 30) -> dict[str, float]:
    """Median redraw time (ms) after a light move, for the eRTI mode and the plain colour layer."""
    script = """([moves, layer]) => {
      const v = window.tessera; v.set({layer}); v.redrawTimed();
      const out = [];
      for (let i = 0; i < moves; i++) {
        const a = 2 * Math.PI * i / moves;
        v.state.lu = 0.6 * Math.cos(a); v.state.lv = 0.6 * Math.sin(a);
        out.push(v.redrawTimed());
      }
      return out;
    }"""
    page.evaluate("() => window.tessera.ready(60000)")
    erti = page.evaluate(script, [moves, "erti"])
    # progressive redraw: the same moves while dragging (DRAG_SCALE of the resolution), then the one
    # full-resolution redraw on release
    page.evaluate("() => { window.tessera.setDragging(true); return window.tessera.ready(60000); }")
    drag = page.evaluate(script, [moves, "erti"])
    release = page.evaluate("""() => { const v = window.tessera; v.setDragging(false); v.redrawTimed();
      const out = []; for (let i = 0; i < 5; i++) { v.setDragging(true); v.redrawTimed(); v.setDragging(false);
      out.push(v.redrawTimed()); } return out; }""")
    page.evaluate("() => { window.tessera.set({layer: 'colour'}); return window.tessera.ready(60000); }")
    colour = page.evaluate(script, [moves, "colour"])
    return {"erti_ms": statistics.median(erti), "colour_ms": statistics.median(colour),
            "erti_p90_ms": float(np.percentile(erti, 90)), "drag_ms": statistics.median(drag),
            "release_ms": statistics.median(release), "n": moves}


def run_bench(*, width: int = 1920, height: int = 1080, moves: int = 30, repeats: int = 3) -> dict[str, Any]:
    """Export a 2048 x 1152 synthetic mosaic and time redraws at ``width x height``; returns the numbers."""
    from pipeline.io.export_iiif import export_iiif  # lazy: pipeline.io.export_iiif, loaded when run_bench() runs, not at every command's start
    from pipeline.io.result import open_result  # lazy: pipeline.io.result, loaded when run_bench() runs, not at every command's start

    with tempfile.TemporaryDirectory(prefix="tessera-bench-viewer-") as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        path, _ = write_synthetic_result(tmp / "mosaic.zarr", height=1152, width=2048, n_lights=24, tessera=16)
        t1 = time.perf_counter()
        export_iiif(open_result(path), tmp / "export")
        t2 = time.perf_counter()
        runs = []
        with static_server(tmp / "export") as url, chromium(width, height) as page:
            open_viewer(page, url + "index.html", timeout_ms=LOAD_TIMEOUT_MS)
            renderer = page.evaluate("""() => { const gl = window.tessera.gl;
              const e = gl.getExtension('WEBGL_debug_renderer_info');
              return e ? gl.getParameter(e.UNMASKED_RENDERER_WEBGL) : gl.getParameter(gl.RENDERER); }""")
            canvas = page.evaluate("() => [window.tessera.canvas.width, window.tessera.canvas.height]")
            for _ in range(repeats):
                runs.append(measure_redraws(page, moves))
            # the same page rendering at half the resolution (?res=0.5: 960 x 540 pixels, CSS-stretched)
            open_viewer(page, url + "index.html?res=0.5", timeout_ms=LOAD_TIMEOUT_MS)
            half = [measure_redraws(page, moves) for _ in range(repeats)]
        # the learnt rbf basis (9 coefficient planes, 3 textures) at the same size, in the same run
        rbf_path = write_rbf_result(tmp / "rbf.zarr", height=1152, width=2048)
        export_iiif(open_result(rbf_path), tmp / "export-rbf")
        rbf_runs, ptm_again = [], []
        with static_server(tmp / "export") as url, static_server(tmp / "export-rbf") as rbf_url, \
                chromium(width, height) as page:
            for _ in range(repeats):  # alternating, so the machine's load falls on both alike
                open_viewer(page, rbf_url + "index.html", timeout_ms=LOAD_TIMEOUT_MS)
                rbf_runs.append(measure_redraws(page, moves))
                open_viewer(page, url + "index.html", timeout_ms=LOAD_TIMEOUT_MS)
                ptm_again.append(measure_redraws(page, moves))

    load = os.getloadavg()[0]
    erti = statistics.median(r["erti_ms"] for r in runs)
    colour = statistics.median(r["colour_ms"] for r in runs)
    half_ms = statistics.median(r["erti_ms"] for r in half)
    drag_ms = statistics.median(r["drag_ms"] for r in runs)
    release_ms = statistics.median(r["release_ms"] for r in runs)
    rbf_ms = statistics.median(r["erti_ms"] for r in rbf_runs)
    ptm_ms = statistics.median(r["erti_ms"] for r in ptm_again)
    return {"erti_ms": erti, "colour_ms": colour, "half_ms": half_ms, "ratio": erti / colour if colour > 0 else float("nan"),
            "drag_ms": drag_ms, "release_ms": release_ms,
            "rbf_ms": rbf_ms, "ptm_alt_ms": ptm_ms, "rbf_ratio": rbf_ms / ptm_ms if ptm_ms > 0 else float("nan"),
            "p90_ms": statistics.median(r["erti_p90_ms"] for r in runs), "canvas": canvas, "renderer": renderer,
            "moves": moves, "repeats": repeats, "synth_s": t1 - t0, "export_s": t2 - t1, "load": load}


def register(bench_app) -> None:
    """Add this benchmark to the bench group."""

    @bench_app.command("viewer")
    def viewer(
        moves: int = typer.Option(30, min=1, help="Light moves per run (median taken)."),
        repeats: int = typer.Option(3, min=1, help="Runs (median of the run medians)."),
        write: bool = typer.Option(True, help="Write the table into BENCHMARKS.md."),
        benchmarks: Path = typer.Option(Path("BENCHMARKS.md"), help="File to update."),
    ) -> None:
        """Redraw time after a light move at 1920 x 1080 in headless Chromium (software WebGL)."""
        r = run_bench(moves=moves, repeats=repeats)
        budget = 1000 / 30
        text = f"""Command: `tessera bench viewer --moves {moves} --repeats {repeats}`
(median over {repeats} runs of the median of {moves} light moves; each redraw = draw + wait for the GPU via
`readPixels`; canvas {r['canvas'][0]} x {r['canvas'][1]}, renderer `{r['renderer']}`, a 2048 x 1152 synthetic
mosaic exported with 256-pixel tiles, level 0 on screen (40 tiles); shared 2-core machine, no GPU, load
average {r['load']:.1f} at the end of the run.)

| mode | redraw (ms, median) | vs. 1/30 s budget ({budget:.1f} ms) |
|---|---|---|
| eRTI eq. 4.8 (PTM + colour + normals + G2 + Phong, 5 textures) | {r['erti_ms']:.1f} | {r['erti_ms'] / budget:.2f} x |
| reference: the colour layer shown as is (1 texture), same run | {r['colour_ms']:.1f} | {r['colour_ms'] / budget:.2f} x |
| eRTI with `?res=0.5` (960 x 540 pixels stretched to the window), same run | {r['half_ms']:.1f} | {r['half_ms'] / budget:.2f} x |
| progressive: eRTI while the light is dragged (half resolution, coarser level), same run | {r['drag_ms']:.1f} | {r['drag_ms'] / budget:.2f} x |
| progressive: the full-resolution redraw on release, same run | {r['release_ms']:.1f} | {r['release_ms'] / budget:.2f} x |
| eRTI, learnt rbf basis (9 planes, 3 coefficient textures + colour, normals, G2), alternating with the next row | {r['rbf_ms']:.1f} | {r['rbf_ms'] / budget:.2f} x |
| eRTI, PTM (as the first row), alternating with the rbf row | {r['ptm_alt_ms']:.1f} | {r['ptm_alt_ms'] / budget:.2f} x |

Ratio eRTI / reference: {r['ratio']:.2f}; eRTI 90th percentile {r['p90_ms']:.1f} ms; dragging / full
{r['drag_ms'] / r['erti_ms']:.2f}. Redraw of the rbf basis / PTM, alternating in one browser: {r['rbf_ratio']:.2f}. This is CPU
rendering (SwiftShader): no GPU was available to measure."""
        typer.echo(text)
        if write:
            write_section("viewer", text, benchmarks)
