"""PNG plots people look at to choose parameters (matplotlib, Agg backend, atomic writes)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.io.atomic import atomic_file

__all__ = ["write_histogram_png"]


def write_histogram_png(
    path: str | Path,
    counts: np.ndarray,
    edges: np.ndarray,
    thresholds=(),
    *,
    title: str = "Mean value (MV) histogram",
    xlabel: str = "MV (luminance, 0..1)",
) -> Path:
    """Write the MV histogram with the thresholds marked (thesis figs 4.9-4.15).

    Parameters
    ----------
    path : path of the PNG (written to a temporary sibling, then renamed).
    counts : (bins,) array_like
    edges : (bins + 1,) array_like
    thresholds : sequence of float
        Drawn as vertical lines, labelled with their values.

    Returns
    -------
    Path of the PNG.
    """
    import matplotlib  # lazy: matplotlib, loaded when write_histogram_png() runs

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure  # lazy: matplotlib.figure, loaded when write_histogram_png() runs

    path = Path(path)
    counts = np.asarray(counts)
    edges = np.asarray(edges, dtype=np.float64)
    fig = Figure(figsize=(7, 3.5), dpi=100)
    ax = fig.add_subplot(1, 1, 1)
    ax.stairs(counts, edges, fill=True, color="0.45")
    for i, t in enumerate(thresholds):
        ax.axvline(t, color="tab:red", lw=1.2)
        ax.text(t, 0.97, f" {t:.3f}", color="tab:red", va="top", ha="left",
                transform=ax.get_xaxis_transform(), fontsize=8)
    ax.set_xlim(edges[0], edges[-1])
    ax.set_xlabel(xlabel)
    ax.set_ylabel("pixels")
    ax.set_title(title)
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp, format="png")
    return path
