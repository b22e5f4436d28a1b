"""A small stitched mosaic for the store export's tests: ``tessera bench stitch``'s synthetic 2 x 3
fitted tiles (25 % overlap, one tile turned), stitched in this process into a pyramid of 128^2 chunks."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import dask
import fsspec
import numpy as np

from pipeline.options import StitchOptions
from tests.workers.chunk_data import lights
from workers.bench.stitch import make_campaign
from workers.campaign.stitch import open_tiles
from workers.campaign.stitch_job import stitch_tiles

#: a mosaic's attrs as an 8-bit sRGB fit's under lights over the hemisphere: its relight planes are the
#: PTM times the colour, and it relights to display values
SRGB = {"encoding": "srgb", "bit_depth": 8, "luminance_scale": 255.0,
        "lights": np.vstack([lights(12), [[0.0, 0.0, 1.0]]]).tolist()}


def stitched_mosaic(tiles: Path, out: Path, *, extra_attrs: Mapping[str, Any] | None = None) -> Path:
    """The stitched mosaic at ``out`` (its tiles written under ``tiles``); ``extra_attrs`` set on its root."""
    made = make_campaign(tiles, 2, 3)
    opened, names, specs = open_tiles(made["paths"], None, mask_spheres=False)
    with dask.config.set(scheduler="threads"):
        stitch_tiles(specs, str(out), hints=[np.array(h) for h in made["hints"]], opts=StitchOptions(chunk=128),
                     names=names, base_attrs=opened[0].attrs, extra_attrs=extra_attrs)
    return out


def store_export(root: str, *, tile: int, max_full: int, **kw) -> dict:
    """The store export (by tasks, on the threaded scheduler) of ``memory://<root>/result`` to
    ``memory://<root>/export``; its timings."""
    from workers.store.export import export_in_store

    store = {"url": f"memory://{root}", "options": {}}
    with dask.config.set(scheduler="threads"):
        return export_in_store(f"memory://{root}/result", f"memory://{root}/export", store, title="m",
                               tile_size=tile, max_full=max_full, **kw)


def pushed(out: Path, root: str) -> str:
    """``out`` copied into the memory:// store under ``root``/result (its root attrs last); returns ``root``."""
    from storage.store import push_tree

    push_tree(fsspec.filesystem("memory"), out, f"{root}/result", last=("zarr.json",))
    return root
