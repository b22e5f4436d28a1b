"""``tessera bench lights``: light calibration accuracy on the simulator, into BENCHMARKS.md.

For several scene seeds (each a new mosaic, new noise and, for free hand, new lights):

- the 48-LED dome with a sphere of radius 70 px (preset ``dome-sphere`` + sensor noise): angular
  error of the directions with the sphere given and found automatically;
- free hand with two spheres, lights at 1250 px (2.5 m at 2 mm/px) +-10% (``freehand-two-spheres``
  + noise): the triangulated positions' error as a fraction of the distance; held-out relighting
  PSNR (matte pixels) with the near-light correction and with one direction per image;
- the sphere-free estimate (uncalibrated photometric stereo): on the dome with two anchor lights,
  and on free hand with the falloff cue (no input).

Every number is the median over seeds of a per-seed median or maximum.
"""

from __future__ import annotations

import statistics

import numpy as np
import typer

from workers.bench.common import machine_line, markdown_table, write_section

SPHERE_ID = 12


def _dome(seed: int) -> dict:
    from pipeline import lights as L
    from pipeline.simulate import load_scene, render

    sim = render(load_scene("dome-sphere", {"seed": seed, "effects": {"noise": {}}}))
    med = np.median(sim.images, axis=0)
    true = sim.true_lights
    out = {}
    given = L.sphere_directions(sim.images, L.Sphere(90.0, 128.0, 70.0), median=med)
    e = L.angular_error(given.directions, true)
    out["given"] = (float(np.median(e)), float(e.max()))
    (found,) = L.find_spheres(sim.images, median=med, rim_image=np.percentile(sim.images, 90, axis=0))
    out["centre_err"] = float(np.hypot(found.cx - 90.0, found.cy - 128.0))
    out["radius_err"] = float(abs(found.r - 70.0))
    e = L.angular_error(L.sphere_directions(sim.images, found, median=med).directions, true)
    out["found"] = (float(np.median(e)), float(e.max()))
    mask = sim.truth["materials"] != SPHERE_ID
    est = L.estimate_directions(sim.images, mask=mask, anchors={0: true[0], 20: true[20]})
    e = L.angular_error(est.directions, true)
    out["free"] = (float(np.median(e)), float(e.max()))
    return out


def _freehand(seed: int) -> dict:
    from pipeline import lights as L
    from pipeline.quality import psnr
    from pipeline.simulate import load_scene, render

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
    from pipeline import lights as L
    from pipeline.fit import FitOptions, fit_block
    from pipeline.luminance import global_scale
    from pipeline.render import RenderParams, relight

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
        """Light calibration accuracy on the simulator (spheres, near lights, sphere-free)."""
        dome = [_dome(100 + s) for s in range(seeds)]
        free = [_freehand(200 + s) for s in range(seeds)]

        def med(rows, key, i=None):
            vals = [r[key] if i is None else r[key][i] for r in rows]
            return statistics.median(vals)

        rows = [
            ["dome 48 LEDs, sphere r=70 px given", "direction error (deg)", med(dome, "given", 0), med(dome, "given", 1),
             "median <= 0.5, max <= 2"],
            ["dome 48 LEDs, sphere found", "direction error (deg)", med(dome, "found", 0), med(dome, "found", 1),
             "median <= 1"],
            ["free hand 2 spheres r=40 px given, lights at 1250 px", "position error (% of distance)",
             100 * med(free, "given", 0), 100 * med(free, "given", 1), "<= 2"],
            ["free hand 2 spheres found", "position error (% of distance)",
             100 * med(free, "found", 0), 100 * med(free, "found", 1), "<= 2"],
            ["sphere-free, dome, 2 anchor lights", "direction error (deg)", med(dome, "free", 0), med(dome, "free", 1),
             "starting estimate"],
            ["sphere-free, free hand, falloff cue", "direction error (deg)", med(free, "free", 0), med(free, "free", 1),
             "starting estimate"],
        ]
        table = markdown_table(["case", "measure", "median", "max", "target"], rows)
        extra = (
            f"Sphere found on the dome: centre off by {med(dome, 'centre_err'):.3f} px, radius by "
            f"{med(dome, 'radius_err'):.3f} px (median over seeds).\n\n"
            f"Held-out relighting (free hand, 8 of 40 lights held out, matte pixels, PTM): "
            f"{med(free, 'psnr_near'):.2f} dB with the near-light correction (per-pixel directions + "
            f"inverse-square falloff) against {med(free, 'psnr_single'):.2f} dB with one direction per image.\n\n"
            "The sphere-free estimate assumes equal light intensities, a Lambertian region and a mean normal "
            "facing the camera; far lights (a dome) need two anchor directions for the azimuth, near lights "
            "give it through their falloff. On free hand a near light's direction changes by up to ~9 deg "
            "across the tile, which no rank-3 model holds (the factorisation uses the central quarter of the "
            "image, where it changes least), and the lights' distances vary by +-10% (intensities by +-20%) "
            "against the equal-intensity assumption: with equal distances the error is about the same, so "
            "the first is the larger part."
        )
        body = (f"Command: `tessera bench lights --seeds {seeds}` ({machine_line()}); medians over {seeds} "
                f"scene seeds of per-seed medians and maxima; images with sensor noise.\n\n{table}\n\n{extra}")
        typer.echo(body)
        if write:
            path = write_section("lights (issue 4)", body)
            typer.echo(f"wrote {path}")
