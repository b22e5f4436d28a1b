"""The report of ``tessera quality`` (:func:`workers.quality.run.run_quality`): curves, minima, where the
gloss curves beat the references, and the CSV / PNG / JSON files it writes.
"""

from __future__ import annotations

import csv
import json
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np

from pipeline.quality import CurveMinimum, curve_minimum, psnr

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the non-interactive backend is chosen)

__all__ = ["Curve", "QualityReport", "comparison", "write_outputs"]


@dataclass(frozen=True)
class Curve:
    """One MSE curve: ``mse[k]`` at ``x[k]`` of the swept parameter ``x_name``."""

    name: str
    x_name: str
    x: np.ndarray
    mse: np.ndarray

    @property
    def minimum(self) -> CurveMinimum:
        return curve_minimum(self.x, self.mse)


@dataclass
class QualityReport:
    """What :func:`run_quality` found: the curves of each stage and the minima, as the thesis reports."""

    sweep: str
    curves: dict[str, list[Curve]] = field(default_factory=dict)  # stage name -> curves
    summary: dict[str, Any] = field(default_factory=dict)

    def lines(self) -> list[str]:
        """Human-readable lines: the minima of every curve and the comparisons."""
        out = []
        for stage, curves in self.curves.items():
            for c in curves:
                m = c.minimum
                where = "interior" if m.interior else "at the end of the range"
                out.append(f"{stage}: {c.name}: minimum MSE {m.y:.6g} (PSNR {psnr(m.y):.2f} dB) "
                           f"at {c.x_name} = {m.x:g} ({where})")
        for key, value in self.summary.items():
            if key.startswith("note"):
                out.append(str(value))
        return out


def _ranges(x: np.ndarray, mask: np.ndarray) -> list[list[float]]:
    out, start = [], None
    for k, m in enumerate(mask):
        if m and start is None:
            start = k
        if (not m or k == len(mask) - 1) and start is not None:
            end = k if m else k - 1
            out.append([float(x[start]), float(x[end])])
            start = None
    return out


def _fmt_ranges(ranges) -> str:
    return ", ".join(f"[{a:g}, {b:g}]" for a, b in ranges) if ranges else "no part of the grid"


def comparison(kds, ptm, ks0, g2, g3, ks_ref) -> dict[str, Any]:
    """Where the gloss curves beat the references. Two references: the plain PTM rendering
    ``f_matte RGB`` (constant in kd), and eq. 4.8 without gloss (ks = 0), which is what the thesis's
    figs. 5.4/5.5 plot as "RTI/PTM" against kd (it "does not have a gloss component")."""
    vs_ptm = _ranges(kds, g2 < ptm)
    vs_ks0 = _ranges(kds, g2 < ks0)
    g2_below_g3 = g2 < g3
    note = (f"eRTI G2 (ks = {ks_ref:g}) below plain PTM for kd in {_fmt_ranges(vs_ptm)}; "
            f"below eq. 4.8 without gloss (the thesis's RTI/PTM curve) for kd in {_fmt_ranges(vs_ks0)}; "
            f"G2 below G3 at {int(g2_below_g3.sum())} of {len(kds)} kd values")
    return {"ks_ref": ks_ref, "kd_ranges_g2_below_ptm": vs_ptm, "kd_ranges_g2_below_ks0": vs_ks0,
            "n_kd": int(len(kds)), "n_kd_g2_below_g3": int(g2_below_g3.sum()),
            "n_kd_g2_below_ks0": int((g2 < ks0).sum()), "note_comparison": note}


def write_outputs(report: QualityReport, out_dir: Path) -> None:
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        for stage, curves in report.curves.items():
            x_name = curves[0].x_name
            with open(tmp / f"quality_{stage}.csv", "w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow([x_name] + [c.name for c in curves])
                for k in range(len(curves[0].x)):
                    w.writerow([f"{curves[0].x[k]:g}"] + [f"{c.mse[k]:.9g}" for c in curves])
            fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
            for c in curves:
                constant = bool(np.all(c.mse == c.mse[0]))
                ax.plot(c.x, c.mse, "--" if constant else "-", label=c.name)
                if not constant:  # mark the minimum of each curve that depends on the swept parameter
                    m = c.minimum
                    ax.plot([m.x], [m.y], "o", color=ax.lines[-1].get_color())
            ax.set_xlabel(x_name)
            ax.set_ylabel("MSE_eRTI (full range = 1)")
            ax.set_title(f"MSE_eRTI against {x_name} ({stage} stage)")
            ax.legend(fontsize=8)
            fig.tight_layout()
            fig.savefig(tmp / f"quality_{stage}.png")
            plt.close(fig)
        summary = dict(report.summary)
        summary["sweep"] = report.sweep
        summary["minima"] = {f"{stage}/{c.name}": {"x": c.minimum.x, "mse": c.minimum.y, "interior": c.minimum.interior}
                             for stage, curves in report.curves.items() for c in curves}
        (tmp / "quality.json").write_text(json.dumps(summary, indent=1, default=float))
        # every file complete before any is moved; each move is a rename within one filesystem
        out_dir.mkdir(parents=True, exist_ok=True)
        for p in sorted(tmp.iterdir()):
            p.replace(out_dir / p.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
