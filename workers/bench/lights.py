"""``tessera bench lights``: light calibration accuracy on the simulator, into BENCHMARKS.md.

For several scene seeds:

- **mosaic sets** (issue 21): 512^2 mosaics of round tesserae (a fifth near-black, r 12-30 px),
  the 48-LED dome, saturated highlights with bloom and sensor noise, a sphere of r = 72 px at
  (400, 110) (the issue's set), r = 40 and r = 100 px anywhere in the frame; written as 16-bit
  TIFF and as 8-bit sRGB JPEG (quality 95) and calibrated by ``run_lights`` (the command's path)
  without a hint and with the integer hint ``--sphere CX CY R``; angular error, and the share of
  images whose error is within the reported uncertainty;
- **localisers** on the same kind of set (r = 40, sphere given exactly, so only the highlight's
  position counts): mirror, falloff and plateau on clipped highlights, with bloom, with an
  elongated finite lamp, with JPEG blocking, and unclipped;
- free hand with two spheres, lights at 1250 px (2.5 m at 2 mm/px) +-10%: the triangulated
  positions' error as a fraction of the distance; held-out relighting PSNR;
- the sphere-free estimate: on the dome with two anchor lights, on free hand with the falloff cue.

Every number is the median over seeds of a per-seed median or maximum (the mosaic sets: pooled
over seeds, median and maximum of all images).
"""

from __future__ import annotations

import json
import statistics
import tempfile
from pathlib import Path

import numpy as np
import typer

from pipeline.fit import FitOptions, fit_block
from pipeline.luminance import global_scale
from pipeline.quality import psnr
from pipeline.render import RenderParams, relight
from workers.bench.common import machine_line, markdown_table, write_section

SPHERE_ID = 12
MOSAIC = {"kind": "discs", "radius": [4, 9], "dark_fraction": 0.2, "dark_radius": [12, 30]}
FORMATS = {"16-bit TIFF": {}, "JPEG": {"format": "jpeg", "bit_depth": 8, "encoding": "srgb"}}
VARIANTS = {
    "clipped": {},
    "clipped + bloom": {"bloom": {}},
    "clipped + lamp 2x6 deg": {"lamp": {"radius_deg": 1.0, "elongation": 3.0, "samples": 9}},
    "clipped + JPEG q85": {"jpeg": {"quality": 85}},
    "unclipped": None,
}


def _sphere_at(seed: int, r: float) -> tuple[float, float]:
    if r == 72.0:
        return 400.0, 110.0
    rng = np.random.default_rng([seed, int(r)])
    return tuple(float(v) for v in rng.uniform(r, 511 - r, 2))


def mosaic_scene(seed: int, r: float, *, fmt: dict, effects: dict | None = None, size: int = 512, lights=None):
    """A mosaic of round tesserae with one black sphere, saturated highlights with bloom, noise."""
    from pipeline.simulate.scene import scene_from_dict  # lazy: pipeline.simulate.scene, loaded when mosaic_scene() runs, not at every command's start

    cx, cy = _sphere_at(seed, r) if size == 512 else (size / 2, size / 2)
    fx = {"noise": {}, "saturation": {"overexpose": 3.0}, "bloom": {}} if effects is None else effects
    return scene_from_dict({"seed": seed, "size": [size, size], "surface": MOSAIC,
                            "lights": lights or {"kind": "dome", "dome": "broncolor-48"}, "effects": fx,
                            "spheres": [{"cx": cx, "cy": cy, "r": r}], **fmt})


def _mosaic_set(seed: int, r: float, fmt: dict, work: Path) -> dict:
    """Render, write, calibrate without and with an integer hint: errors and coverage."""
    from pipeline import lights as L  # lazy: pipeline.lights, loaded when _mosaic_set() runs, not at every command's start
    from pipeline.simulate import render, write_simulation  # lazy: pipeline.simulate, loaded when _mosaic_set() runs, not at every command's start
    from workers.lights.run import run_lights  # lazy: as pipeline.lights

    sim = render(mosaic_scene(seed, r, fmt=fmt))
    cap = work / f"cap-{seed}-{int(r)}"
    write_simulation(sim, cap, overwrite=True)
    meta = json.loads((cap / "capture.json").read_text())
    meta.pop("spheres", None)
    (cap / "capture.json").write_text(json.dumps(meta))
    cx, cy = _sphere_at(seed, r)
    out = {}
    for label, hint in (("found", None), ("hint", [(round(cx), round(cy), round(r))])):
        res = run_lights(cap, work / f"out-{seed}-{int(r)}-{label}" / "lights.lp", spheres=hint)
        err = L.angular_error(res.directions, sim.true_lights)
        out[label] = (err, res.uncertainty)
    return out


def _localisers(seed: int) -> dict:
    """Per variant and method: the angular errors with the sphere given exactly (r = 40)."""
    from pipeline import lights as L  # lazy: pipeline.lights, loaded when _localisers() runs, not at every command's start
    from pipeline.simulate import render  # lazy: pipeline.simulate, loaded when _localisers() runs, not at every command's start
    from pipeline.simulate.scene import deep_merge  # lazy: as pipeline.simulate

    out = {}
    for name, extra in VARIANTS.items():
        fx = {"noise": {}} if extra is None else deep_merge({"noise": {}, "saturation": {"overexpose": 3.0}}, extra)
        fmt = {"bit_depth": 8} if "jpeg" in fx else {}
        sim = render(mosaic_scene(seed, 40.0, fmt=fmt, effects=fx, size=128,
                                  lights={"kind": "dome", "dome": "flash-18"}))
        med = np.median(sim.images, axis=0)
        for method in ("mirror", "falloff", "plateau"):
            res = L.sphere_directions(sim.images, L.Sphere(64.0, 64.0, 40.0), median=med, method=method)
            out[(name, method)] = L.angular_error(res.directions, sim.true_lights)
    return out


def _dome(seed: int) -> dict:
    from pipeline import lights as L  # lazy: pipeline.lights, loaded when _dome() runs, not at every command's start
    from pipeline.simulate import load_scene, render  # lazy: pipeline.simulate, loaded when _dome() runs, not at every command's start

    sim = render(load_scene("dome-sphere", {"seed": seed, "effects": {"noise": {}}}))
    true = sim.true_lights
    est = L.estimate_directions(sim.images, mask=sim.truth["materials"] != SPHERE_ID,
                                anchors={0: true[0], 20: true[20]})
    e = L.angular_error(est.directions, true)
    return {"free": (float(np.median(e)), float(e.max()))}


def _freehand(seed: int) -> dict:
    from pipeline import lights as L  # lazy: pipeline.lights, loaded when _freehand() runs, not at every command's start
    from pipeline.simulate import load_scene, render  # lazy: pipeline.simulate, loaded when _freehand() runs, not at every command's start

    sim = render(load_scene("freehand-two-spheres", {"seed": seed, "effects": {"noise": {}}}))
    images = sim.images
    n, h, w, _ = images.shape
    med = np.median(images, axis=0)
    true = sim.truth["light_positions"]
    dist = np.linalg.norm(true, axis=1)
    out = {}
    given = [L.Sphere(60.0, 60.0, 40.0), L.Sphere(323.0, 195.0, 40.0)]
    p90 = np.percentile(images, 90, axis=0)
    for label, spheres in (("given", given), ("found", L.find_spheres(images, median=med, count=2, rim_image=p90))):
        pos, _ = L.near_lights([L.sphere_directions(images, s, median=med) for s in spheres], (h, w))
        rel = np.linalg.norm(pos - true, axis=1) / dist
        out[label] = (float(np.median(rel)), float(rel.max()))
        if label == "given":
            positions = pos
    est = L.estimate_directions(images, mask=sim.truth["materials"] != SPHERE_ID)
    e = L.angular_error(est.directions, L.unit(true))
    out["free"] = (float(np.median(e)), float(e.max()))

    # held-out relighting, matte pixels, every 3rd pixel (as tests/pipeline/test_lights_nearfit.py)
    held = np.arange(n) % 5 == 2
    observed, ra, rb = near_light_heldout(images, positions, held, step=3)
    yy, xx = np.mgrid[:h:3, :w:3]
    matte = sim.truth["materials"][::3, ::3] <= 1
    for s in given:
        matte &= (xx - s.cx) ** 2 + (yy - s.cy) ** 2 > (1.2 * s.r) ** 2
    for label, r in (("psnr_single", ra), ("psnr_near", rb)):
        out[label] = psnr(float(np.mean((observed - r)[:, :, matte] ** 2)), peak=65535.0)
    return out


def near_light_heldout(images: np.ndarray, positions: np.ndarray, held: np.ndarray, *, step: int = 3):
    """Relight held-out lights from a PTM fitted two ways, on every ``step``-th pixel.

    One direction per image (from the image centre to the light) against per-pixel directions with
    the inverse-square falloff divided out before the fit and put back after relighting. Same
    images, fit and held-out lights: only the light model differs.

    Parameters
    ----------
    images : (light, row, col, channel) ndarray
    positions : (light, 3) ndarray
        Light positions (pixels, ARCHITECTURE convention).
    held : (light,) bool ndarray
        The lights left out of the fit.

    Returns
    -------
    observed, single, near : (held, channel, row, col) ndarrays
        The held-out photos and the two renderings, in the photos' units.
    """
    from pipeline import lights as L  # lazy: pipeline.lights, loaded when near_light_heldout() runs, not at every command's start

    _, h, w, _ = images.shape
    train = ~held
    sub = (slice(None), slice(None, None, step), slice(None, None, step))
    imgs = images[sub]
    opts, params = FitOptions(basis="ptm", solver="qr", encoding="linear"), RenderParams(mode="ptm")
    idx = np.nonzero(held)[0]
    dirs = L.unit(positions)
    sa = global_scale(imgs[train])
    la = fit_block(imgs[train], dirs[train], scale=sa, options=opts)
    single = np.stack([relight(la, dirs[i], params) * sa for i in idx])
    field = L.near_light_field(positions, (h, w))
    fd, ff = field.directions[sub], field.falloff[sub]
    corr = imgs.astype(np.float32) / ff[..., None]
    sb = global_scale(corr[train])
    lb = fit_block(corr[train], fd[train], scale=sb, options=opts)
    near = np.stack([relight(lb, fd[i], params) * sb * ff[i][None] for i in idx])
    return np.moveaxis(imgs[held], -1, 1).astype(np.float64), single, near


def register(bench_app: typer.Typer) -> None:
    """Add ``lights`` to the bench group."""

    @bench_app.command("lights")
    def lights(
        seeds: int = typer.Option(3, "--seeds", min=1, help="Scene seeds to run (medians over them)."),
        write: bool = typer.Option(True, "--write/--no-write", help="Write the ## lights section of BENCHMARKS.md."),
    ) -> None:
        """Light calibration accuracy on the simulator (spheres, localisers, near lights, sphere-free)."""
        body = bench_body(seeds)
        typer.echo(body)
        if write:
            path = write_section("lights", body)  # the heading line "## lights (...)" is kept
            typer.echo(f"wrote {path}")


def _mosaic_table(seeds: int) -> str:
    rows = []
    with tempfile.TemporaryDirectory(prefix="tessera-bench-lights-") as tmp:
        for fmt_name, fmt in FORMATS.items():
            for r in (40.0, 72.0, 100.0):
                pooled = {"found": ([], []), "hint": ([], [])}
                for seed in range(seeds):
                    for label, (err, unc) in _mosaic_set(300 + seed, r, fmt, Path(tmp)).items():
                        pooled[label][0].append(err)
                        pooled[label][1].append(unc)
                for label in ("found", "hint"):
                    err, unc = np.concatenate(pooled[label][0]), np.concatenate(pooled[label][1])
                    where = "(400, 110)" if r == 72.0 else "anywhere"
                    rows.append([fmt_name, f"r={r:.0f} at {where}", "no hint" if label == "found" else "hint CX CY R",
                                 float(np.median(err)), float(err.max()), f"{100 * np.mean(err <= unc):.0f}%",
                                 float(np.median(unc))])
    return markdown_table(["format", "sphere", "sphere given", "median error (deg)", "max error (deg)",
                           "error within uncertainty", "median uncertainty (deg)"], rows)


def _localiser_table(seeds: int) -> str:
    per_seed = [_localisers(400 + s) for s in range(seeds)]
    rows = []
    for name in VARIANTS:
        row = [name]
        for method in ("mirror", "falloff", "plateau"):
            err = np.concatenate([p[(name, method)] for p in per_seed])
            row.append(f"{np.median(err):.3f} / {err.max():.3f}")
        rows.append(row)
    return markdown_table(["highlights", "mirror (median / max deg)", "falloff", "plateau"], rows)


def bench_body(seeds: int) -> str:
    """The section's markdown."""
    mosaic = _mosaic_table(seeds)
    localisers = _localiser_table(seeds)
    dome = [_dome(100 + s) for s in range(seeds)]
    free = [_freehand(200 + s) for s in range(seeds)]

    def med(rows, key, i=None):
        return statistics.median([r[key] if i is None else r[key][i] for r in rows])

    rows = [
        ["free hand 2 spheres r=40 px given, lights at 1250 px", "position error (% of distance)",
         100 * med(free, "given", 0), 100 * med(free, "given", 1), "<= 2"],
        ["free hand 2 spheres found", "position error (% of distance)",
         100 * med(free, "found", 0), 100 * med(free, "found", 1), "<= 2"],
        ["sphere-free, dome, 2 anchor lights", "direction error (deg)", med(dome, "free", 0), med(dome, "free", 1),
         "starting estimate"],
        ["sphere-free, free hand, falloff cue", "direction error (deg)", med(free, "free", 0), med(free, "free", 1),
         "starting estimate"],
    ]
    body = (
        f"Command: `tessera bench lights --seeds {seeds}` ({machine_line()}).\n\n"
        f"**Mosaic sets** (48-LED dome, 512^2 round tesserae with near-black ones r 12-30 px, highlights "
        f"clipped (exposure x3) with bloom, sensor noise; {seeds} seeds per row, errors pooled over their "
        "images; through `run_lights`, as `tessera lights`; target median <= 0.5, max <= 1.5 deg; the "
        "uncertainty is the 90% radius):\n\n"
        f"{mosaic}\n\n"
        f"**Highlight localisers** (r = 40 px given exactly, 18 lights, noise; {seeds} seeds pooled):\n\n"
        f"{localisers}\n\n"
        "Where each is best: the falloff fit is the most accurate wherever the lobe's unclipped falloff is "
        "intact (clipped, with bloom, with the 2x6 deg lamp) but it is not robust: JPEG ringing bends the falloff "
        "it fits (its worst case is the largest of the three there). The mirror centroid (normal space) has the "
        "smallest worst case under every effect and is the default for clipped highlights for that reason. The "
        "plateau's image centroid is the least accurate wherever the highlight is clipped (the foreshortening "
        "pulls it towards the sphere's centre). Unclipped, the falloff fit is best and the default.\n\n"
        f"{markdown_table(['case', 'measure', 'median', 'max', 'target'], rows)}\n\n"
        f"Held-out relighting (free hand, 8 of 40 lights held out, matte pixels, PTM): "
        f"{med(free, 'psnr_near'):.2f} dB with the near-light correction (per-pixel directions + "
        f"inverse-square falloff) against {med(free, 'psnr_single'):.2f} dB with one direction per image.\n\n"
        "The sphere-free estimate assumes equal light intensities, a Lambertian region and a mean normal facing "
        "the camera; far lights (a dome) need two anchor directions for the azimuth, near lights give it through "
        "their falloff (a near light's direction changes by up to ~9 deg across the tile, which no rank-3 model "
        "holds)."
    )
    return body
