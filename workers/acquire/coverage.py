"""Hemisphere coverage of a light set: what is missing, whether the fit will be well posed.

Azimuth is measured in the image plane from +x (right) towards +y (up), elevation above the
surface. The set is **one-sided** when the largest empty azimuth sector is wider than
``max_gap_deg``, and **too sparse for the basis** when it has fewer lights than the basis has terms
or when the condition number of the fit's design matrix, after the centring and column scaling the
solver applies (``pipeline.fit.condition_info``: ``condition_conditioned``), exceeds
``max_condition``. Measured on simulator light sets with the PTM basis: 1.4 for the 48-LED dome,
2.6 for 36 free-hand lights all around, 7.0 for 36 lights within a half plane, 11.7 for 36 lights
within +-65 deg of one azimuth, 67 for 8 of them.

The picture: a polar plot of the hemisphere (zenith at the centre, horizon at the rim), a dot per
light, and the cells (azimuth sector x elevation band) without a light shaded.
"""

from __future__ import annotations

import textwrap
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.bases import get_basis
from pipeline.io.atomic import atomic_file
from pipeline.fit import FitOptions, condition_info

SECTORS = 8
BANDS = ((10.0, 35.0), (35.0, 60.0), (60.0, 90.0))
# Angles within this of a limit count as at it: far below any light placement's accuracy, and far
# above the rounding of the azimuths' arithmetic (which differs between CPUs at the last bits).
ANGLE_TOL_DEG = 1e-6
COMPASS = ("right", "up-right", "up", "up-left", "left", "down-left", "down", "down-right")


@dataclass
class Coverage:
    """Coverage facts of ``n`` lights (angles in degrees)."""

    n: int
    azimuth: np.ndarray
    elevation: np.ndarray
    largest_gap: float
    gap_from: float
    condition: float
    rank: int
    terms: int
    counts: np.ndarray  # (bands, sectors) lights per cell
    one_sided: bool
    sparse: bool
    enough: bool
    warnings: list[str] = field(default_factory=list)

    @property
    def missing(self) -> list[tuple[int, int]]:
        """(band, sector) cells without a light."""
        return [tuple(map(int, c)) for c in np.argwhere(self.counts == 0)]

    def summary(self) -> str:
        state = "enough" if self.enough else ("; ".join(w.split(":")[0] for w in self.warnings) or "more lights")
        return (f"{self.n} lights, largest azimuth gap {self.largest_gap:.0f} deg, condition {self.condition:.3g}, "
                f"{len(self.missing)} of {self.counts.size} cells empty: {state}")


def angles(lights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Azimuth in [0, 360) and elevation in [0, 90] (degrees) of unit vectors ``(N, 3)``."""
    lights = np.asarray(lights, float).reshape(-1, 3)
    az = np.degrees(np.arctan2(lights[:, 1], lights[:, 0])) % 360.0
    el = np.degrees(np.arcsin(np.clip(lights[:, 2], -1.0, 1.0)))
    return az, el


def _largest_gap(az: np.ndarray) -> tuple[float, float]:
    if len(az) == 0:
        return 360.0, 0.0
    a = np.sort(az)
    gaps = np.diff(np.r_[a, a[0] + 360.0])
    k = int(np.argmax(gaps))
    return float(gaps[k]), float(a[k])


def coverage(lights, *, basis: str = "ptm", min_lights: int = 30, max_gap_deg: float = 120.0,
             max_condition: float = 10.0) -> Coverage:
    """The coverage of a light set and the warnings an operator needs.

    Parameters
    ----------
    lights : (light, 3) array_like
        Unit vectors.
    basis : str
        The basis the set will be fitted with (its number of terms and its design matrix).
    min_lights : int
        Coverage is ``enough`` when there are this many lights and no warning (the thesis: 30+
        lights make the fit stable against errors in single light positions).
    max_gap_deg, max_condition : float
        Limits of the one-sided and the too-sparse warnings.
    """
    lights = np.asarray(lights, float).reshape(-1, 3)
    n = len(lights)
    az, el = angles(lights)
    gap, start = _largest_gap(az)
    opts = FitOptions(basis=basis)
    if n:
        info = condition_info(lights, options=opts)
        cond, rank, terms = float(info["condition_conditioned"]), int(info["effective_rank"]), int(info["terms"])
    else:
        cond, rank, terms = 1e300, 0, get_basis(basis).size
    counts = np.zeros((len(BANDS), SECTORS), int)
    for a, e in zip(az, el):
        band = next((b for b, (lo, hi) in enumerate(BANDS) if e < hi or b == len(BANDS) - 1), 0)
        counts[band, int(a // (360.0 / SECTORS)) % SECTORS] += 1
    warnings = []
    one_sided = n > 0 and gap > max_gap_deg + ANGLE_TOL_DEG
    if one_sided:
        warnings.append(f"one-sided: no light in the {gap:.0f} deg of azimuth from {start:.0f} to "
                        f"{(start + gap) % 360:.0f} deg (limit {max_gap_deg:g}): move the light round to that side")
    sparse = n < terms or rank < terms or cond > max_condition
    if n < terms:
        warnings.append(f"too sparse for {basis}: {n} lights for its {terms} terms: add at least {terms - n + 1}")
    elif sparse:
        warnings.append(f"too sparse for {basis}: the fit's condition number is {cond:.3g} (limit {max_condition:g}, "
                        f"rank {rank} of {terms}): add lights at the empty azimuths and elevations")
    enough = not warnings and n >= min_lights
    return Coverage(n=n, azimuth=az, elevation=el, largest_gap=gap, gap_from=start, condition=cond, rank=rank,
                    terms=terms, counts=counts, one_sided=one_sided, sparse=sparse, enough=enough, warnings=warnings)


def write_coverage_png(path: str | Path, cov: Coverage, *, title: str = "Light coverage", size: float = 5.0) -> Path:
    """The hemisphere as a polar plot: lights as dots, empty cells shaded (written atomically)."""
    import matplotlib  # lazy: matplotlib, loaded when write_coverage_png() runs

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure  # lazy: matplotlib.figure, loaded when write_coverage_png() runs

    path = Path(path)
    fig = Figure(figsize=(size, size + 1.2), dpi=100)
    ax = fig.add_axes((0.12, 0.28, 0.76, 0.6), projection="polar")
    ax.set_theta_zero_location("E")
    ax.set_theta_direction(1)
    width = 2 * np.pi / SECTORS
    for b, (lo, hi) in enumerate(BANDS):
        for s in range(SECTORS):
            if cov.counts[b, s] == 0:  # an empty cell: a shaded annular sector
                t = np.linspace(s * width, (s + 1) * width, 24)
                ax.fill(np.r_[t, t[::-1]], np.r_[np.full(24, 90.0 - hi), np.full(24, 90.0 - lo)],
                        color="#f4a6a6", alpha=0.6, linewidth=0)
    if cov.n:
        ax.scatter(np.radians(cov.azimuth), 90.0 - cov.elevation, s=28, c="#1f4e9c", zorder=3,
                   edgecolors="white", linewidths=0.5)
    ax.set_ylim(0, 90)
    ax.set_yticks([90 - hi for _, hi in BANDS] + [90 - BANDS[0][0]])
    ax.set_yticklabels([f"{hi:.0f}" for _, hi in BANDS] + [f"{BANDS[0][0]:.0f}"], fontsize=7)
    ax.set_rlabel_position(100)
    ax.set_xticks(np.radians(np.arange(0, 360, 45)))
    ax.set_xticklabels([f"{a}" for a in range(0, 360, 45)], fontsize=7)
    ax.set_title(title, fontsize=10, pad=12)
    colour = "#2e7d32" if cov.enough else ("#b71c1c" if cov.warnings else "#444444")
    text = [cov.summary()] + cov.warnings[:2] + ["azimuth in degrees from the image's +x towards +y; elevation rings "
                                                 "in degrees (zenith at the centre); shaded: no light"]
    lines = [ln for t in text for ln in textwrap.wrap(t, 78)]
    fig.text(0.04, 0.02, "\n".join(lines), ha="left", va="bottom", fontsize=7, color=colour, family="monospace")
    with atomic_file(path) as tmp:
        fig.savefig(tmp, format="png")
    return path


def coverage_table(cov: Coverage):
    """A rich renderable: the cells (elevation bands x azimuth sectors) with their counts, and the state."""
    from rich.console import Group  # lazy: rich.console, loaded when coverage_table() runs
    from rich.table import Table  # lazy: rich.table, loaded when coverage_table() runs
    from rich.text import Text  # lazy: rich.text, loaded when coverage_table() runs

    table = Table(title=f"hemisphere coverage: {cov.n} lights", title_justify="left", show_lines=False)
    table.add_column("elevation", justify="right")
    for s in range(SECTORS):
        lo = s * 360 // SECTORS
        table.add_column(f"{lo}-{lo + 360 // SECTORS}", justify="center")
    for b in reversed(range(len(BANDS))):
        lo, hi = BANDS[b]
        cells = [Text(str(c), style="bold green") if c else Text("--", style="bold red") for c in cov.counts[b]]
        table.add_row(f"{lo:.0f}-{hi:.0f}", *cells)
    style = "green" if cov.enough else ("red" if cov.warnings else "yellow")
    lines = [Text(f"largest azimuth gap {cov.largest_gap:.0f} deg; condition number {cov.condition:.3g} "
                  f"({cov.terms} terms)", style="dim")]
    lines += [Text("warning: " + w, style="bold red") for w in cov.warnings]
    lines.append(Text("coverage is enough: stop" if cov.enough else "keep going", style=style))
    return Group(table, *lines)
