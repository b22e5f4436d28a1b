"""`tessera bench peer`'s pairs of commands, floor and report: the rows, the targets (issues 15 and
28), the markdown.

The floor of a fit, measured in the same run as the fits: every image decoded once (on two
processes, :func:`workers.bench.peer._decode_all`) plus the basis's minimum arithmetic
(:func:`arithmetic_floor`): each sample converted to float32 once and the basis's matrix products
over every pixel, ``(K, N) x (N, P)`` for a basis fitted to the luminance, and for a learnt basis
the PTM's (its eRTI layers) plus the projection ``(K, N C) x (N C, P)``, in bands of pixels on
every core (BLAS). No fit can do less; what tessera does beyond it is the masks, the gloss, the
normals, the colour, the writes and the command's start.
"""

from __future__ import annotations

import time

import numpy as np

from pipeline.bases import get_basis
from workers.bench.common import median

__all__ = ["PAIRS", "SECTION", "arithmetic_floor", "default_basis", "fit_basis", "summarise", "targets",
           "render_markdown"]

SECTION = "peer"
N_LIGHTS = 48

#: tessera's fits and relight-cli's same basis: name -> (``tessera fit`` options, relight-cli's ``-b``, ``-p``).
#: ``default`` is ``tessera fit`` as users run it (:data:`workers.cli.fit.DEFAULT_BASIS`, ``rbf``).
PAIRS = {
    "default": ((), ("rbf", "9")),
    "ptm": (("--basis", "ptm"), ("ptm", "18")),
    "hsh3": (("--basis", "hsh3"), ("hsh", "27")),
}


def default_basis() -> str:
    from workers.cli.fit import DEFAULT_BASIS  # lazy: the command line's fit module, for its default only

    return DEFAULT_BASIS


def fit_basis(name: str) -> str:
    """The basis ``tessera fit`` fits for the pair ``name``."""
    return default_basis() if name == "default" else name


#: Pixels per band of the arithmetic floor (a (N C, band) float32 band of 48 x 3 lights: 38 MB).
FLOOR_BAND = 65536

PROFILE_KEYS = ("outside", "setup", "cluster_wait", "ingest", "task_decode", "task_stack_write", "scale",
                "basis_sample", "basis_learn", "fit", "task_read", "task_fit", "task_write", "classes", "total")


def products(basis: str, n_lights: int, channels: int) -> list[tuple[int, int]]:
    """The ``(K, D)`` matrices a fit in ``basis`` multiplies each pixel's ``D`` samples by."""
    b = get_basis(basis)
    if b.learned:
        return [(get_basis("ptm").size, n_lights), (b.size, n_lights * channels)]
    return [(b.size, n_lights)]


def arithmetic_floor(basis: str, n_lights: int, channels: int, pixels: int, band: int = FLOOR_BAND) -> float:
    """Seconds of ``basis``'s minimum arithmetic over ``pixels`` pixels (module docstring)."""
    rng = np.random.default_rng(0)
    total = 0.0
    for k, d in products(basis, n_lights, channels):
        E = rng.random((k, d), dtype=np.float32)
        raw = rng.integers(0, 256, (d, band), dtype=np.uint8)
        X = np.zeros((d, band), np.float32)
        out = np.empty((k, band), np.float32)
        np.dot(E, X, out=out)  # BLAS's threads are up before the clock starts
        t0 = time.perf_counter()
        for _ in range(0, pixels, band):
            np.copyto(X, raw, casting="unsafe")
            np.dot(E, X, out=out)
        total += time.perf_counter() - t0
    return total


def summarise(spec: dict, runs: dict) -> list[dict]:
    """One row per basis fitted on the set ``spec``: medians over the rounds, medians of the rounds'
    ratios."""
    mpx = spec["h"] * spec["w"] / 1e6
    floor = runs.get("floor", [])
    twin = [r["wall"] for r in runs.get("twin", [])]
    rows = []
    for key, fits in runs.items():
        if not key.startswith("fit:"):
            continue
        name = key.split(":", 1)[1]
        basis = fit_basis(name)
        relight = runs.get(f"relight:{name}", [])
        fit = [r["wall"] for r in fits]
        floors = [f["decode_s"] + f["arith_s"][basis] for f in floor if basis in f.get("arith_s", {})]
        fit_s = median(fit)
        row = {"set": spec["name"], "pair": name, "basis": basis, "mpx": mpx, "fit_s": fit_s,
               "relight_s": median([r["wall"] for r in relight]), "fit_cpu": median([r["cpu"] for r in fits]),
               "relight_cpu": median([r["cpu"] for r in relight]),
               "fit_peak_gb": max(r["peak"] for r in fits) / 1e9,
               "relight_peak_gb": max(r["peak"] for r in relight) / 1e9 if relight else None,
               "decode_s": median([f["decode_s"] for f in floor]), "floor_s": median(floors),
               "fit_over_floor": median([a / b for a, b in zip(fit, floors)]) if floors else None,
               "s_per_mpx_image": fit_s / (mpx * N_LIGHTS), "rounds": len(fit)}
        if relight:
            row["speedup"] = median([a["wall"] / b for a, b in zip(relight, fit)])
            row["speedup_cpu"] = median([a["cpu"] / b["cpu"] for a, b in zip(relight, fits)])
            row["pairs"] = [f"{a['wall']:.1f} / {b:.1f}" for a, b in zip(relight, fit)]
        if name == "default" and twin:
            row["twin_s"] = median(twin)
            row["fit_over_floor_twin"] = median([f / (d["decode_s"] + t) for f, d, t in zip(fit, floor, twin)])
        prof = [dict(r["profile"], outside=r["wall"] - r["profile"]["total"]) if "total" in r["profile"]
                else r["profile"] for r in fits]
        row["profile"] = {k: median([p.get(k) for p in prof]) for k in PROFILE_KEYS}
        rows.append(row)
    return rows


def _fmt(v, spec=".3g") -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    return format(v, spec) if isinstance(v, float) else str(v)


def targets(rows: list[dict]) -> list[str]:
    """Issues 28's (and 15's) targets, each stated as met or not from this run's rows."""
    jpeg = [r for r in rows if r["set"].startswith("JPEG")]
    default = sorted((r for r in jpeg if r["pair"] == "default"), key=lambda r: r["mpx"])
    out = []

    def line(text: str, value, goal: float, above: bool, unit: str = "x") -> None:
        if value is None or not np.isfinite(value):
            out.append(f"- {text}: not measured in this run.")
            return
        met = value >= goal if above else value <= goal
        out.append(f"- {text}: **{value:.2f}{unit}** ({'met' if met else 'not met'}; target "
                   f"{'>=' if above else '<='} {goal:g}{unit}).")

    for r in default:
        line(f"relight-cli rbf -p 9 / default `tessera fit` ({r['basis']}), {r['set']} (wall; CPU-s "
             f"{_fmt(r.get('speedup_cpu'), '.2f')}x)", r.get("speedup"), 2.0 if r["mpx"] < 8 else 3.0, True)
    for r in sorted((r for r in jpeg if r["pair"] == "ptm" and r["mpx"] >= 8), key=lambda r: r["mpx"]):
        line(f"relight-cli ptm -p 18 / `tessera fit --basis ptm`, {r['set']} (wall; CPU-s "
             f"{_fmt(r.get('speedup_cpu'), '.2f')}x)", r.get("speedup"), 5.0, True)
    if len(default) > 1:
        small, big = default[0], default[-1]
        line(f"peak memory of the default fit's process tree, {big['set']} / {small['set']}",
             big["fit_peak_gb"] / small["fit_peak_gb"], 1.5, False)
        line(f"peak memory of the default fit's process tree, {big['set']}", big["fit_peak_gb"], 2.0, False, " GB")
        line(f"time per pixel of the default fit, {big['set']} / {small['set']}",
             big["s_per_mpx_image"] / small["s_per_mpx_image"], 1.2, False)
    for r in default:
        if r.get("fit_over_floor_twin") is not None:
            line(f"default JPEG fit / (decode-only + TIFF fit of the same pixels), {r['set']}",
                 r["fit_over_floor_twin"], 1.5, False)
    return out


def render_markdown(rows: list[dict], machine: dict, command: str, peer_note: str | None,
                    default_basis: str) -> str:
    lines = [f"## {SECTION}", "",
             f"Command: `{command}` (finished {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}).", "",
             f"Machine (same run): {machine['cores']} cores, load average {machine['load_start'][0]:.1f} at the "
             f"start and {machine['load_end'][0]:.1f} at the end (the machine is shared with other sessions). "
             f"{rows[0]['rounds'] if rows else 0} round(s); in each, for each basis in turn relight-cli then "
             f"tessera fit in the same basis (`default`: `tessera fit` with no `--basis`, i.e. {default_basis}), then "
             "the floor (decode once on two processes + the basis's matrix products), then the default fit of "
             "the same pixels as uncompressed TIFFs. Times are medians; a ratio is the median of the rounds' "
             "ratios. Peak memory: the resident set of the command's whole process tree (main process and "
             "workers, summed; max over rounds); CPU: the tree's user + system seconds (median).", ""]
    if peer_note:
        lines += [peer_note, ""]
    lines += ["Targets, from this run:", ""] + targets(rows) + [""]
    lines += ["| set | tessera fit | relight-cli | relight-cli s | tessera s | relight / tessera | same, CPU-s "
              "| floor s (decode + products) | tessera / floor | tessera CPU-s | relight CPU-s | tessera peak GB "
              "| relight peak GB | s per Mpx per image |", "|" + "---|" * 14]
    for r in rows:
        peer = {"default": "rbf -p 9", "ptm": "ptm -p 18", "hsh3": "hsh -p 27"}.get(r["pair"], "-")
        fit = f"default ({r['basis']})" if r["pair"] == "default" else f"--basis {r['basis']}"
        lines.append("| " + " | ".join([
            r["set"], fit, peer if r.get("relight_s") is not None else "-", _fmt(r["relight_s"]), _fmt(r["fit_s"]),
            _fmt(r.get("speedup"), ".2f") + ("x" if r.get("speedup") else ""),
            _fmt(r.get("speedup_cpu"), ".2f") + ("x" if r.get("speedup_cpu") else ""),
            _fmt(r["floor_s"]), _fmt(r["fit_over_floor"], ".2f"), _fmt(r["fit_cpu"], ".1f"),
            _fmt(r["relight_cpu"], ".1f"), _fmt(r["fit_peak_gb"], ".2f"), _fmt(r["relight_peak_gb"], ".2f"),
            _fmt(r["s_per_mpx_image"], ".4f")]) + " |")
    lines += ["", "Where the default fit's time goes, step by step (seconds, medians; `outside` is the command's "
                  "wall less `run_fit`'s own total: the interpreter, imports, the report and the exit; task sums "
                  "are seconds inside the tasks, summed over both workers):", "",
              "| set | wall | outside | setup | waiting for the cluster | decode into the scratch stack (wall) "
              "| tasks: decode | tasks: stack write | scale | basis: sample | basis: learn | fit pass (wall) "
              "| tasks: read | tasks: fit | tasks: write | classes |", "|" + "---|" * 16]
    for r in rows:
        if r["pair"] != "default":
            continue
        p = r["profile"]
        lines.append("| " + " | ".join([r["set"], _fmt(r["fit_s"], ".2f")] + [_fmt(p.get(k), ".2f") for k in (
            "outside", "setup", "cluster_wait", "ingest", "task_decode", "task_stack_write", "scale", "basis_sample",
            "basis_learn", "fit", "task_read", "task_fit", "task_write", "classes")]) + " |")
    twins = [r for r in rows if r.get("twin_s") is not None]
    if twins:
        lines += ["", "Default fit of the same pixels as uncompressed TIFFs (no decode): " + "; ".join(
            f"{r['set']}: {r['twin_s']:.2f} s, JPEG fit / (decode-only {r['decode_s']:.2f} s + TIFF fit) "
            f"{r['fit_over_floor_twin']:.2f}" for r in twins) + "."]
    if any(r.get("pairs") for r in rows):
        lines += ["", "relight / tessera per round (s / s): " + "; ".join(
            f"{r['set']} {r['pair']}: " + ", ".join(r["pairs"]) for r in rows if r.get("pairs"))]
    return "\n".join(lines) + "\n"
