"""A picture of the tile layout with the accepted links, to check a registration by eye."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .align import Alignment

__all__ = ["plot_layout"]


def plot_layout(alignment: Alignment, shapes: Sequence[tuple[int, int]], path: str | Path, *,
                names: Sequence[str] | None = None, hints: Sequence[np.ndarray | None] | None = None,
                title: str = "") -> Path:
    """Write a PNG of the placed tiles (outlines), accepted links (green, with scores), refused
    candidate pairs (red, dashed, where both tiles are placed) and the unplaced tiles (listed, and
    drawn dotted at their hints when they have one).

    Parameters
    ----------
    alignment : Alignment
    shapes : sequence of (rows, cols)
    path : path of the PNG to write
    names : tile names (default the indices)
    hints : the approximate transforms, to draw unplaced tiles where the campaign said they were

    Returns
    -------
    Path of the PNG.
    """
    import matplotlib  # lazy: matplotlib, loaded when plot_layout() runs

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure  # lazy: matplotlib.figure, loaded when plot_layout() runs

    names = list(names) if names is not None else [str(k) for k in range(len(shapes))]
    pl = alignment.placement
    fig = Figure(figsize=(8, 8), dpi=100)
    ax = fig.add_subplot(1, 1, 1)

    def outline(t, shape):
        h, w = shape
        c = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1], [0, 0, 1]], float).T - [[0.5], [0.5], [0]]
        xy = np.asarray(t, float) @ c
        return xy[0], xy[1]

    def centre(t, shape):
        h, w = shape
        return (np.asarray(t, float) @ [(w - 1) / 2, (h - 1) / 2, 1.0])[:2]

    for k, t in pl.transforms.items():
        x, y = outline(t, shapes[k])
        ax.plot(x, y, color="0.3", lw=1)
        cx, cy = centre(t, shapes[k])
        ax.text(cx, cy, names[k], ha="center", va="center", fontsize=8)
    for m in alignment.matches:
        if m.i in pl.transforms and m.j in pl.transforms:
            a, b = centre(pl.transforms[m.i], shapes[m.i]), centre(pl.transforms[m.j], shapes[m.j])
            if m.accepted:
                ax.plot([a[0], b[0]], [a[1], b[1]], color="tab:green", lw=1.5)
                ax.text((a[0] + b[0]) / 2, (a[1] + b[1]) / 2, f"{m.score:.2f}", color="tab:green", fontsize=6)
            else:
                ax.plot([a[0], b[0]], [a[1], b[1]], color="tab:red", lw=1, ls="--")
    for k in pl.unplaced:
        if hints is not None and hints[k] is not None:
            x, y = outline(hints[k], shapes[k])
            ax.plot(x, y, color="tab:red", lw=1, ls=":")
            cx, cy = centre(hints[k], shapes[k])
            ax.text(cx, cy, f"{names[k]}\n(unplaced)", ha="center", va="center", fontsize=8, color="tab:red")
    ax.set_aspect("equal")
    ax.invert_yaxis()
    ax.set_xlabel("mosaic column (px)")
    ax.set_ylabel("mosaic row (px)")
    unplaced = ", ".join(names[k] for k in pl.unplaced) or "none"
    ax.set_title((title + "\n" if title else "") +
                 f"{len(pl.placed)} placed, unplaced: {unplaced}; threshold {alignment.threshold:.2f}", fontsize=9)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path
