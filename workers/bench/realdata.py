"""``tessera bench realdata``: what relighting accuracy costs, on a real capture and on simulated mosaics.

Every row of the table comes from the same run:

- **icon-handheld** (``shared/data/icon-handheld``, a real hand-held capture of a gilded icon, 72
  JPEGs): images 0, 6 and 12 are each left out of the fit in turn and relit under their own light
  (plain RTI rendering, as ``tessera relight --render ptm``); PSNR and SSIM against the photo, in
  its sRGB values, mean of the three.
- **mosaic-glossy**: the simulated mosaic (stone, glass and gold tesserae, sensor noise) under the
  48-LED dome, relit under 8 held-out lights; PSNR over all pixels and per material.
- **mosaic-matte**: the same mosaic with stone tesserae only (the default must not lose there).

Rows: every basis and solver option of tessera (PTM with and without the glossy-colour rule
``--gamma``, the solvers, Drew, HSH2/3, ``rbf``), ``rbf`` with more planes (what closing the gap
to NeuralRTI would cost), and relight-cli's PTM, HSH and RBF when the peer is present (fitted with
``-E i``, relit with ``-L ... -D``; its PNG holds linear values: sRGB-encoded before comparing).

Columns: held-out PSNR (dB) and SSIM, fit time per megapixel (in-memory kernels, one process;
the peer's wall time of its build, reading included), storage (planes x bits of what the rendering
reads) and render cost per pixel (ns, median of repeats; the peer's is its whole ``-D`` call).
"""

from __future__ import annotations

import logging
import os
import shutil
import statistics
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import typer

from pipeline.bases import get_basis
from pipeline.fit import FitOptions, fit_block, fit_stack, learn_model
from pipeline.io.capture import open_capture
from pipeline.io.images import read_image
from pipeline.luminance import global_scale
from pipeline.quality import psnr
from pipeline.render import RenderParams, relight
from workers.bench.accuracy import light_sets
from workers.bench.common import machine_line, markdown_table, write_section

log = logging.getLogger(__name__)

DATA = Path(__file__).resolve().parents[3] / "shared" / "data" / "icon-handheld"
PEER = Path(__file__).resolve().parents[3] / "shared" / "peers" / "relight-cli" / "relight-cli"
HELD = (0, 6, 12)
NEURALRTI_DB = 30.9
"""NeuralRTI's mean over images 0, 6, 12 of icon-handheld (issue 16; not run here: it needs a
training of 7-9 minutes per held-out image on this machine)."""


@dataclass(frozen=True)
class Row:
    """One tessera configuration of the table."""

    label: str
    options: dict
    planes: int | None = None  # rbf planes other than the basis's 9 (bench-only)
    real: bool = True  # run on icon-handheld too (lts, ~500x the time of qr, only on the small mosaics)


ROWS = (
    Row("ptm, qr, glossy-colour rule on (--gamma 0.7)", {"basis": "ptm", "gamma": 0.7}),
    Row("ptm, qr, rule off (--gamma 1)", {"basis": "ptm", "gamma": 1.0}),
    Row("ptm, necf", {"basis": "ptm", "solver": "necf"}),
    Row("ptm, svd", {"basis": "ptm", "solver": "svd"}),
    Row("ptm, lts", {"basis": "ptm", "solver": "lts"}, real=False),
    Row("drew", {"basis": "drew"}),
    Row("hsh2", {"basis": "hsh2"}),
    Row("hsh3", {"basis": "hsh3"}),
    Row("rbf (9 planes)", {"basis": "rbf"}),
    Row("rbf, 18 planes", {"basis": "rbf"}, planes=18),
)
PEER_ROWS = (("relight-cli ptm 18", ["-b", "ptm", "-p", "18"], 18),
             ("relight-cli hsh 27", ["-b", "hsh", "-p", "27"], 27),
             ("relight-cli rbf 9", ["-b", "rbf", "-p", "9"], 9))


@dataclass
class Measure:
    psnr: list[float] = field(default_factory=list)
    ssim: list[float] = field(default_factory=list)
    fit_s_per_mp: list[float] = field(default_factory=list)
    render_ns: list[float] = field(default_factory=list)
    parts: dict[str, list[float]] = field(default_factory=dict)
    storage: str = ""
    note: str = ""


def _psnr(a: np.ndarray, b: np.ndarray, peak: float, mask=None) -> float:
    """PSNR (dB) of a rendering ``a`` against the photo ``b`` (over ``mask`` if given)."""
    d = (a.astype(np.float64) - b.astype(np.float64)) ** 2
    return psnr(float(d[mask].mean() if mask is not None else d.mean()), peak)


def _ssim(a: np.ndarray, b: np.ndarray, peak: float) -> float:
    from skimage.metrics import structural_similarity  # lazy: skimage.metrics, loaded when _ssim() runs, not at every command's start

    return float(structural_similarity(a.astype(np.float64), b.astype(np.float64), channel_axis=-1,
                                       data_range=peak))


def fit_and_render(stack, lights, held_lights, row: Row):
    """Fit ``stack`` with a row's options; return (renderings (M, H, W, 3) float in the input's units,
    fit seconds, render seconds per pixel, storage)."""
    from pipeline import rbf  # lazy: pipeline.rbf, loaded when fit_and_render() runs, not at every command's start

    opts = FitOptions(**row.options)
    t0 = time.perf_counter()
    model = None
    if row.planes is not None:  # bench-only: a learnt basis with another number of planes
        scale = global_scale(stack)
        model = learn_model(stack, lights, scale=scale, options=opts, planes=row.planes)
        layers = fit_block(stack, lights, scale=scale, options=opts, model=model)
    else:
        layers, info = fit_stack(stack, lights, options=opts, return_info=True)
        scale = info["scale"]
        if info.get("basis_model"):
            model = rbf.RBFModel.from_dict(info["basis_model"])
    fit_s = time.perf_counter() - t0
    params = RenderParams(mode="ptm", basis=opts.basis)
    outs, times = [], []
    for light in held_lights:
        t1 = time.perf_counter()
        out = relight(layers, light, params, model=model)
        times.append(time.perf_counter() - t1)
        outs.append(np.moveaxis(out.astype(np.float64) * scale, 0, -1))
    for _ in range(2):  # two more renders for the median
        t1 = time.perf_counter()
        relight(layers, held_lights[0], params, model=model)
        times.append(time.perf_counter() - t1)
    H, W = stack.shape[1:3]
    K = model.planes if model is not None else get_basis(opts.basis).size
    storage = f"{K} x 16" + (f" + table {(len(lights) + 3) * (K + 1) * 3} floats" if model is not None
                             else " + rgb 3 x 16")
    flags_bad = not all(np.all(np.isfinite(v)) for v in layers.values())
    if flags_bad:
        raise RuntimeError(f"{row.label}: a layer holds NaN or Inf")
    return np.stack(outs), fit_s, statistics.median(times) / (H * W), storage


# -------------------------------------------------------------------------------------------------
# icon-handheld


def _icon_rows(data: Path, held, rows, peer: Path | None) -> dict[str, Measure]:
    cs = open_capture(data)
    stack = cs.load()
    lights = cs.lights
    H, W = stack.shape[1:3]
    mp = H * W / 1e6
    out: dict[str, Measure] = {}
    for row in (r for r in rows if r.real):
        m = out.setdefault(row.label, Measure())
        for h in held:
            keep = np.setdiff1d(np.arange(len(lights)), [h])
            ren, fit_s, ns, m.storage = fit_and_render(stack[keep], lights[keep], lights[h][None], row)
            img = np.clip(np.rint(ren[0]), 0, 255)
            m.psnr.append(_psnr(img, stack[h], 255.0))
            m.ssim.append(_ssim(img, stack[h], 255.0))
            m.fit_s_per_mp.append(fit_s / mp)
            m.render_ns.append(ns * 1e9)
        log.info("icon %s: %.2f dB", row.label, float(np.mean(m.psnr)))
    if peer is not None:
        out.update(_peer_rows(data, cs, stack, held, peer))
    return out


def _srgb_encode(v: np.ndarray) -> np.ndarray:
    return np.where(v <= 0.0031308, 12.92 * v, 1.055 * np.power(np.maximum(v, 0.0031308), 1 / 2.4) - 0.055)


def _peer_rows(data: Path, cs, stack, held, peer: Path) -> dict[str, Measure]:
    H, W = stack.shape[1:3]
    mp = H * W / 1e6
    out: dict[str, Measure] = {}
    with tempfile.TemporaryDirectory(prefix="tessera-bench-realdata-") as tmp:
        tmp = Path(tmp)
        for label, args, planes in PEER_ROWS:
            m = out.setdefault(label, Measure(storage=f"{planes} x 8"))
            for h in held:
                od = tmp / f"{label.replace(' ', '_')}_{h}"
                t0 = time.perf_counter()
                subprocess.run([str(peer), *args, "-E", str(h), str(data), str(od)], check=True,
                               capture_output=True, timeout=600)
                m.fit_s_per_mp.append((time.perf_counter() - t0) / mp)
                lu, lv, lw = cs.lights[h]
                png = tmp / f"relit_{h}.png"
                t0 = time.perf_counter()
                subprocess.run([str(peer), "-L", f"{lu}:{lv}:{lw}", "-D", str(png), str(od)], check=True,
                               capture_output=True, timeout=600)
                m.render_ns.append((time.perf_counter() - t0) / (H * W) * 1e9)
                lin = read_image(png).astype(np.float64)[..., :3] / 255.0
                img = np.clip(np.rint(_srgb_encode(lin) * 255.0), 0, 255)
                if img.shape[:2] != (H, W):
                    raise RuntimeError(f"relight-cli rendered {img.shape[:2]}, the photo is {(H, W)}")
                m.psnr.append(_psnr(img, stack[h], 255.0))
                m.ssim.append(_ssim(img, stack[h], 255.0))
                shutil.rmtree(od, ignore_errors=True)
            m.note = "render: the whole -D call (reading its planes included)"
    return out


# -------------------------------------------------------------------------------------------------
# simulated mosaics


def _mosaic(size: int, mix: dict | None, seed: int):
    from pipeline.simulate import load_scene, render  # lazy: pipeline.simulate, loaded when _mosaic() runs, not at every command's start
    from pipeline.simulate.lights import dome_lights  # lazy: as above

    _, held = light_sets(seed)
    dirs = np.concatenate([dome_lights("broncolor-48"), held])
    params = {"size": [size, size], "seed": seed, "lights": {"kind": "list", "directions": dirs.tolist()},
              "effects": {"noise": {}}}
    if mix is not None:
        params["surface"] = {"kind": "mosaic", "mix": mix}
    return render(load_scene("mosaic", params)), len(dirs) - len(held)


def _mosaic_rows(size: int, mix, rows, seed: int) -> dict[str, Measure]:
    sim, n_fit = _mosaic(size, mix, seed)
    stack, held_imgs = sim.images[:n_fit], sim.images[n_fit:]
    lights, held = sim.lights[:n_fit], sim.lights[n_fit:]
    names = {int(k): v for k, v in sim.info.get("materials", {}).items()}
    mats = sim.truth["materials"]
    full = 65535.0
    mp = size * size / 1e6
    out: dict[str, Measure] = {}
    for row in rows:
        m = out.setdefault(row.label, Measure())
        ren, fit_s, ns, m.storage = fit_and_render(stack, lights, held, row)
        ren = np.clip(np.rint(ren), 0, full)
        m.psnr.append(_psnr(ren, held_imgs, full))
        m.ssim.append(float(np.mean([_ssim(ren[i], held_imgs[i], full) for i in range(len(held))])))
        for mid, name in names.items():
            sel = np.broadcast_to((mats == mid)[None, :, :, None], ren.shape)
            if name != "grout" and sel.any():
                m.parts.setdefault(name, []).append(_psnr(ren, held_imgs, full, sel))
        m.fit_s_per_mp.append(fit_s / mp)
        m.render_ns.append(ns * 1e9)
    return out


# -------------------------------------------------------------------------------------------------
# the table


def run(*, data: Path = DATA, held=HELD, size: int = 128, seed: int = 0, peer: Path | None = PEER,
        rows=ROWS, matte: bool = True) -> dict[str, dict[str, Measure]]:
    """Every dataset's rows: ``{dataset: {label: Measure}}``."""
    if peer is not None and not (Path(peer).is_file() and os.access(peer, os.X_OK)):
        log.warning("relight-cli not found at %s: its rows are skipped", peer)
        peer = None
    results = {}
    if data is not None:
        results["icon-handheld"] = _icon_rows(Path(data), held, rows, peer)
    results["mosaic-glossy"] = _mosaic_rows(size, None, rows, seed)
    if matte:
        results["mosaic-matte"] = _mosaic_rows(size, {"stone": 1.0, "glass": 0.0, "gold": 0.0}, rows, seed)
    return results


def table(results: dict[str, dict[str, Measure]], held=HELD) -> str:
    header = ["data", "method", "held-out PSNR (dB)", "per image / material (dB)", "SSIM", "fit (s/MP)",
              "storage (planes x bits)", "render (ns/px)"]
    body = []
    for dataset, rows in results.items():
        for label, m in rows.items():
            if dataset == "icon-handheld":
                parts = " / ".join(f"{v:.1f}" for v in m.psnr)
            else:
                parts = ", ".join(f"{k} {np.mean(v):.1f}" for k, v in sorted(m.parts.items()))
            body.append([dataset, label, f"{np.mean(m.psnr):.2f}", parts, f"{np.mean(m.ssim):.3f}",
                         f"{statistics.median(m.fit_s_per_mp):.1f}", m.storage,
                         f"{statistics.median(m.render_ns):.0f}"])
    return markdown_table(header, body)


def summary(results: dict[str, dict[str, Measure]]) -> str:
    """The lines the defaults are chosen from (distance to NeuralRTI, matte loss, gold and glass gains)."""
    lines = []
    icon = results.get("icon-handheld", {})
    mean = {k: float(np.mean(v.psnr)) for k, v in icon.items()}
    rbf9 = "rbf (9 planes)"
    if rbf9 in mean:
        peers = {k: v for k, v in mean.items() if k.startswith("relight-cli")}
        best = max(peers.items(), key=lambda kv: kv[1]) if peers else None
        lines.append(f"- icon-handheld: rbf {mean[rbf9]:.2f} dB"
                     + (f"; relight-cli's best ({best[0]}) {best[1]:.2f} dB in this run" if best else
                        "; relight-cli not present")
                     + f"; NeuralRTI (issue 16, not run) {NEURALRTI_DB} dB: distance {NEURALRTI_DB - mean[rbf9]:+.2f} dB.")
        for lab in ("rbf, 18 planes", "rbf, 27 planes"):
            if lab in mean:
                fit = statistics.median(icon[lab].fit_s_per_mp) / statistics.median(icon[rbf9].fit_s_per_mp)
                lines.append(f"  - {lab}: {mean[lab]:.2f} dB ({mean[lab] - mean[rbf9]:+.2f} dB) at {fit:.2f}x the "
                             f"fit time per MP of 9 planes ({statistics.median(icon[lab].fit_s_per_mp):.1f} s/MP)")
        g_on, g_off = "ptm, qr, glossy-colour rule on (--gamma 0.7)", "ptm, qr, rule off (--gamma 1)"
        if g_on in mean and g_off in mean:
            lines.append(f"- glossy-colour rule on icon-handheld: {mean[g_on] - mean[g_off]:+.2f} dB (PTM, on vs off)")
    for dataset in ("mosaic-glossy", "mosaic-matte"):
        rows = results.get(dataset, {})
        ptm = rows.get("ptm, qr, rule off (--gamma 1)")
        new = rows.get(rbf9)
        if ptm and new:
            d = float(np.mean(new.psnr) - np.mean(ptm.psnr))
            parts = ", ".join(f"{k} {np.mean(new.parts[k]) - np.mean(ptm.parts[k]):+.2f}" for k in sorted(new.parts)
                              if k in ptm.parts)
            lines.append(f"- {dataset}: rbf vs plain PTM {d:+.2f} dB (per material: {parts})")
    return "\n".join(lines)


def register(bench_app: typer.Typer) -> None:
    @bench_app.command("realdata")
    def realdata(
        data: Path = typer.Option(DATA, help="The real capture (icon-handheld)."),
        size: int = typer.Option(128, min=32, help="Side of the simulated mosaics (pixels)."),
        seed: int = typer.Option(0, help="Seed of the simulated mosaics."),
        peer: Path = typer.Option(PEER, help="relight-cli executable (rows skipped when missing)."),
        write: bool = typer.Option(True, "--write/--no-write", help="Write the table into BENCHMARKS.md."),
    ) -> None:
        """Leave-one-out relighting accuracy, fit time, storage and render cost of every basis, on real data."""
        t0 = time.perf_counter()
        results = run(data=data, size=size, seed=seed, peer=peer)
        text = (f"Command: `tessera bench realdata --size {size} --seed {seed}` ({machine_line()}, load average "
                f"{os.getloadavg()[0]:.1f} at the end; {time.perf_counter() - t0:.0f} s). icon-handheld: images "
                f"{', '.join(map(str, HELD))} left out in turn, plain RTI rendering under their light, PSNR/SSIM "
                "in the photo's sRGB values (mean of the three). Mosaics: 48-LED dome, 8 held-out lights, "
                f"{size} x {size}, sensor noise. Every row from this one run.\n\n"
                + table(results) + "\n\n" + summary(results))
        typer.echo(text)
        if write:
            write_section("realdata", text)
