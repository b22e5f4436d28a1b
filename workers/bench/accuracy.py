"""``tessera bench accuracy``: what accuracy costs in time (issue 6).

For solver (necf, qr, svd, lts) x basis (ptm, drew, hsh2, hsh3) x precision (float32, float64) x
light set (48-LED dome, 40 free-hand, 12 sparse) on the simulated mosaic (with sensor noise, the
one effect named: real captures have it), the table gives the fit time per megapixel (median of
repeats, in-memory kernels, one process), the held-out relighting PSNR (8 lights not used in the
fit, plain PTM rendering against the rendered photo), the normal angular error (median, matte and
glossy tesserae apart), the ROC AUC of G2 against the true gloss, and MSE_eRTI (eq. 5.2) on the
held-out lights with the thesis's parameters (kd 1.25, ks 0.65, alpha 75, G2, Phong). The Pareto
front (time against held-out error) is marked per light set, and a PNG plots time against error.

A second table measures the conditioning remedies on the hard cases of
:mod:`workers.bench.hardcases`: the float32 fit's error against the float64 reference with no
remedy, with centring + column scaling (the default), with Tikhonov (lambda 'auto') and with SVD
rank truncation.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import typer

from pipeline.bases import design_matrix
from pipeline.fit import FitOptions, fit_stack
from pipeline.quality import mse_erti, psnr
from pipeline.render import RenderParams, relight
from workers.bench import raw as raw_bench
from workers.bench.common import held_out_lights, machine_line, markdown_table, median_time, write_section

log = logging.getLogger(__name__)

SOLVERS = ("necf", "qr", "svd", "lts")
BASES = ("ptm", "drew", "hsh2", "hsh3")
DTYPES = ("float32", "float64")
THESIS_PARAMS = {"kd": 1.25, "ks": 0.65, "alpha": 75.0, "gloss": "g2", "specular": "phong"}


@dataclass
class LightSet:
    name: str
    lights: np.ndarray


def light_sets(seed: int = 0) -> tuple[list[LightSet], np.ndarray]:
    """The three light sets of the table and the 8 held-out lights."""
    from pipeline.simulate.lights import dome_lights, free_hand_lights  # lazy: pipeline.simulate.lights, loaded when light_sets() runs, not at every command's start
    from pipeline.simulate.scene import LightsSpec  # lazy: as above

    from workers.bench.hardcases import spread_lights  # lazy: workers.bench.hardcases, loaded when light_sets() runs, not at every command's start

    rng = np.random.default_rng(seed)
    free = free_hand_lights(LightsSpec(kind="free-hand", count=40, azimuth_deg=20.0, spread_deg=70.0), rng)
    sets = [LightSet("dome-48", dome_lights("broncolor-48")), LightSet("free-hand-40", free),
            LightSet("sparse-12", spread_lights(12, rng, el=(25, 70)))]
    return sets, held_out_lights()


def roc_auc(scores: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve (Mann-Whitney U), ties counted half."""
    from scipy.stats import rankdata  # lazy: scipy.stats, loaded when roc_auc() runs, not at every command's start

    pos, neg = int(positive.sum()), int((~positive).sum())
    if pos == 0 or neg == 0:
        return float("nan")
    ranks = rankdata(scores)
    return float((ranks[positive].sum() - pos * (pos + 1) / 2) / (pos * neg))


def angular_error_deg(n: np.ndarray, truth: np.ndarray) -> np.ndarray:
    dot = np.sum(n * truth, axis=0) / (np.linalg.norm(n, axis=0) * np.linalg.norm(truth, axis=0) + 1e-12)
    return np.degrees(np.arccos(np.clip(dot, -1, 1)))


def render_set(lset: LightSet, held: np.ndarray, size: int, seed: int):
    from pipeline.simulate import load_scene, render  # lazy: pipeline.simulate, loaded when render_set() runs, not at every command's start

    dirs = np.concatenate([lset.lights, held])
    scene = load_scene("mosaic", {"size": [size, size], "seed": seed,
                                  "lights": {"kind": "list", "directions": dirs.tolist()},
                                  "effects": {"noise": {}}})
    return render(scene)


def evaluate(sim, n_fit: int, basis: str, solver: str, dtype: str, repeats: int) -> dict:
    stack, held_imgs = sim.images[:n_fit], sim.images[n_fit:]
    lights, held = sim.lights[:n_fit], sim.lights[n_fit:]
    opts = FitOptions(basis=basis, solver=solver, dtype=dtype)
    H, W = stack.shape[1:3]
    t, (layers, info) = median_time(lambda: fit_stack(stack, lights, options=opts, return_info=True),
                                    repeats if solver != "lts" else 1)
    scale = info["scale"]
    full = 65535.0
    ptm_p = RenderParams(mode="ptm", basis=basis)
    g2max = float(layers["g2"].max()) or 1.0
    erti_p = RenderParams(mode="erti", basis=basis, gloss_scale=g2max, **THESIS_PARAMS)
    se_ptm, obs_all, ren_all = 0.0, [], []
    for i in range(len(held)):
        obs = np.moveaxis(held_imgs[i].astype(np.float64), -1, 0) / full
        rp = relight(layers, held[i], ptm_p).astype(np.float64) * scale / full
        se_ptm += float(np.mean((np.clip(rp, 0, 1) - obs) ** 2))
        obs_all.append(obs)
        ren_all.append(np.clip(relight(layers, held[i], erti_p).astype(np.float64) * scale / full, 0, 1))
    mse_ptm = se_ptm / len(held)
    gloss = sim.truth["gloss"] > 0
    err = angular_error_deg(layers["normals"], sim.truth["normals"])
    mats = sim.truth["materials"]
    matte = ~gloss & (mats != _grout_id(sim))
    return {
        "time_per_mp": t / (H * W / 1e6),
        "psnr": psnr(mse_ptm, 1.0),
        "normal_matte": float(np.median(err[matte])),
        "normal_glossy": float(np.median(err[gloss])) if gloss.any() else float("nan"),
        "g2_auc": roc_auc(layers["g2"].ravel(), gloss.ravel()),
        "mse_erti": mse_erti(np.stack(obs_all), np.stack(ren_all)),
        "flagged": info["condition"].get("flagged_fraction", 0.0),
        "condition": info["condition"]["condition"],
    }


def _grout_id(sim) -> int:
    names = sim.info.get("materials", {})
    for k, v in names.items():
        if v == "grout":
            return int(k)
    return -1


def pareto(points: list[tuple[float, float]]) -> list[bool]:
    """Non-dominated points when minimising both coordinates."""
    out = []
    for i, (a, b) in enumerate(points):
        dominated = any((c <= a and d <= b) and (c < a or d < b) for j, (c, d) in enumerate(points) if j != i)
        out.append(not dominated)
    return out


def conditioning_table() -> tuple[list[list], str]:
    """Float32 error against the float64 reference on the hard cases, per remedy."""
    from workers.bench.hardcases import build_cases, reference_fit  # lazy: workers.bench.hardcases, loaded when conditioning_table() runs, not at every command's start

    remedies = {
        "none": dict(centre=False, scale_columns=False),
        "centre+scale (default)": dict(),
        "tikhonov auto": dict(tikhonov="auto"),
        "svd truncation": dict(solver="svd", rcond=1e-5),
    }
    rows, medians = [], {}
    for name, case in build_cases().items():
        ref = reference_fit(case.stack, case.lights)
        A = design_matrix(case.lights, "ptm")
        P = ref["coef"].shape[0]
        cond_a = float(np.linalg.cond(A))
        row = [name, cond_a]
        for label, kw in remedies.items():
            kw = {"solver": "qr", **kw}
            lay = fit_stack(case.stack, case.lights,
                            options=FitOptions(dtype="float32", thresholds=(0.3, 0.6), **case.options, **kw))
            coef = lay["coefficients"].reshape(6, P).T.astype(np.float64)
            err = float(np.abs(coef @ A.T - ref["fitted"]).max())
            flagged = float(np.count_nonzero(lay["flags"])) / P
            medians.setdefault(label, []).append(err)
            row.append(f"{err:.1e} ({flagged:.0%})")
        rows.append(row)
    best = min(medians, key=lambda k: float(np.median(medians[k])))
    return [["case", "cond(A)"] + list(remedies)] + rows, best


def plot(results: list[dict], path: Path) -> None:
    import matplotlib  # lazy: matplotlib, loaded when plot() runs, not at every command's start

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: matplotlib.pyplot, loaded when plot() runs, not at every command's start

    sets = sorted({r["set"] for r in results}, key=[r["set"] for r in results].index)
    fig, axes = plt.subplots(1, len(sets), figsize=(5 * len(sets), 4.2), sharey=False)
    colours = dict(zip(SOLVERS, ("tab:blue", "tab:orange", "tab:green", "tab:red")))
    markers = dict(zip(BASES, ("o", "s", "^", "D")))
    for ax, s in zip(np.atleast_1d(axes), sets):
        for r in (r for r in results if r["set"] == s):
            ax.scatter(r["time_per_mp"], r["psnr"], c=colours[r["solver"]], marker=markers[r["basis"]],
                       s=60 if r["pareto"] else 30, edgecolors="k" if r["pareto"] else "none",
                       alpha=1.0 if r["dtype"] == "float32" else 0.55)
        ax.set_xscale("log")
        ax.set_title(s)
        ax.set_xlabel("fit time per megapixel (s, log)")
        ax.set_ylabel("held-out relighting PSNR (dB)")
        ax.grid(alpha=0.3)
    handles = [plt.Line2D([], [], color=c, marker="o", ls="", label=k) for k, c in colours.items()]
    handles += [plt.Line2D([], [], color="grey", marker=m, ls="", label=k) for k, m in markers.items()]
    np.atleast_1d(axes)[0].legend(handles=handles, fontsize=8, loc="lower right")
    fig.suptitle("tessera: what accuracy costs (black edge: Pareto front; faded: float64)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(size: int = 128, repeats: int = 3, seed: int = 0, out: Path = Path("docs/bench")) -> tuple[list[dict], str]:
    sets, held = light_sets(seed)
    results = []
    for lset in sets:
        sim = render_set(lset, held, size, seed)
        for basis in BASES:
            for solver in SOLVERS:
                for dtype in DTYPES:
                    t0 = time.perf_counter()
                    r = evaluate(sim, len(lset.lights), basis, solver, dtype, repeats)
                    r.update(set=lset.name, basis=basis, solver=solver, dtype=dtype)
                    log.info("%s %s %s %s: %.1fs", lset.name, basis, solver, dtype, time.perf_counter() - t0)
                    results.append(r)
        mine = [r for r in results if r["set"] == lset.name]
        for r, p in zip(mine, pareto([(r["time_per_mp"], -r["psnr"]) for r in mine])):
            r["pareto"] = p
    out.mkdir(parents=True, exist_ok=True)  # only once the results exist: a refused run leaves nothing
    plot(results, out / "accuracy.png")
    (out / "accuracy.json").write_text(json.dumps(results, indent=1, default=float))

    header = ["light set", "basis", "solver", "dtype", "s / MP", "held-out PSNR dB", "normal err matte deg",
              "normal err glossy deg", "G2 AUC", "MSE_eRTI", "Pareto"]
    rows = [[r["set"], r["basis"], r["solver"], r["dtype"], r["time_per_mp"], r["psnr"], r["normal_matte"],
             r["normal_glossy"], r["g2_auc"], f"{r['mse_erti']:.3e}", "*" if r["pareto"] else ""] for r in results]
    # the thesis's comparison: lts against svd (time) and its MSE rank, ptm float64 on the dome
    lines = []
    for s in [ls.name for ls in sets]:
        sel = {r["solver"]: r for r in results if r["set"] == s and r["basis"] == "ptm" and r["dtype"] == "float64"}
        order = sorted(SOLVERS, key=lambda k: sel[k]["mse_erti"])
        lines.append(f"| {s} | {sel['lts']['time_per_mp'] / sel['svd']['time_per_mp']:.0f}x | "
                     f"{sel['lts']['time_per_mp'] / sel['qr']['time_per_mp']:.0f}x | "
                     f"{' < '.join(order)} | {sel['qr']['normal_glossy']:.2f} / {sel['lts']['normal_glossy']:.2f} |")
    cond_rows, best = conditioning_table()
    md = f"""Command: `tessera bench accuracy --size {size} --repeats {repeats}` ({machine_line()}; one process,
in-memory kernels; times are medians of {repeats} runs, lts of one). Scene: the simulated `mosaic` preset at
{size}x{size} with sensor noise, fitted on each light set and relit at 8 held-out lights. Plot:
`docs/bench/accuracy.png`; raw numbers: `docs/bench/accuracy.json`.

![accuracy](docs/bench/accuracy.png)

{markdown_table(header, rows)}

**Beside the thesis** (PTM, float64). The thesis measured its robust fit (ROOT's LTS) about 500x slower
than SVD and the worst in MSE_eRTI (§2.5.1, §5.3). Here:

| light set | lts / svd time | lts / qr time | MSE_eRTI order (best first) | glossy normal error qr / lts (deg) |
|---|---|---|---|---|
""" + "\n".join(lines) + f"""

**Conditioning remedies** on the hard cases (`workers/bench/hardcases.py`): largest error of the float32
fit's luminance at the sample lights against the float64 `lstsq` reference (L in [0, 1]), and the fraction
of pixels flagged. Lowest median error: **{best}**.

{markdown_table(cond_rows[0], cond_rows[1:])}
"""
    return results, md


def register(bench_app: typer.Typer) -> None:
    @bench_app.command("accuracy")
    def accuracy(
        size: int = typer.Option(None, min=16, help="Side of the simulated scene (pixels; default 128, with --raw "
                                 "512)."),
        repeats: int = typer.Option(3, min=1, help="Timing repeats (median); lts runs once. With --raw: rounds of "
                                    "the decode timing."),
        seed: int = typer.Option(0, help="Random seed of the scene and the free-hand lights."),
        out: Path = typer.Option(Path("docs/bench"), help="Folder for the plot and the raw numbers."),
        write: bool = typer.Option(True, "--write/--no-write", help="Write the tables into BENCHMARKS.md."),
        raw: bool = typer.Option(False, "--raw", help="Instead: each camera raw demosaic's decode time against its "
                                 "relit accuracy, on the dome scene through a Bayer mosaic (section raw)."),
        time_size: int = typer.Option(2048, min=16, help="--raw: side of the DNGs the decode is timed on."),
        time_images: int = typer.Option(8, min=1, help="--raw: DNGs the decode is timed on."),
        workdir: Path = typer.Option(Path("/tmp/tessera-bench-raw"), help="--raw: where the DNGs are written."),
    ) -> None:
        """Time against accuracy: solver x basis x precision x light set, or with --raw the raw demosaics."""
        if raw:
            _, md = raw_bench.run(size or 512, seed, repeats, time_size // 2 * 2, time_images, workdir, out)
            section = "raw"
        else:
            _, md = run(size=size or 128, repeats=repeats, seed=seed, out=out)
            section = "accuracy"
        if write:
            write_section(section, md)
        typer.echo(md)
