"""A small stitched mosaic for the store export's tests: ``tessera bench stitch``'s synthetic 2 x 3
fitted tiles (25 % overlap, one tile turned), stitched in this process into a pyramid of 128^2 chunks."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import dask
import numpy as np

from pipeline.options import StitchOptions
from workers.bench.stitch import make_campaign
from workers.campaign.stitch import open_tiles
from workers.campaign.stitch_job import stitch_tiles


def stitched_mosaic(tiles: Path, out: Path, *, extra_attrs: Mapping[str, Any] | None = None) -> Path:
    """The stitched mosaic at ``out`` (its tiles written under ``tiles``); ``extra_attrs`` set on its root."""
    made = make_campaign(tiles, 2, 3)
    opened, names, specs = open_tiles(made["paths"], None, mask_spheres=False)
    with dask.config.set(scheduler="threads"):
        stitch_tiles(specs, str(out), hints=[np.array(h) for h in made["hints"]], opts=StitchOptions(chunk=128),
                     names=names, base_attrs=opened[0].attrs, extra_attrs=extra_attrs)
    return out
