"""The tiled relight layout of a result without a pyramid (a single fit): the tail unit alone, level 0
strip by strip, every coarser level from the 8-bit level below (the stitched mosaic's levels from its own
pyramid: tests/workers/test_store_export_relight.py)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from pipeline.io.export_common import decode_image
from pipeline.io.export_relight import write_relight
from pipeline.io.export_relight_tiles import (
    level_planes,
    relight_inputs,
    relight_plan,
    relight_ranges,
    relight_units,
    write_relight_tiles,
)
from pipeline.io.export_tiles import level_size, scale_factors
from pipeline.io.result import open_result

TILE = 16  # the 97 x 131 result: five levels, level 0 in four strips of 32 rows


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    from tests.pipeline.io.export_helpers import simulated_result

    path, _ = simulated_result(tmp_path_factory.mktemp("rt") / "r.zarr")
    res = open_result(path)
    res.attrs.update(width=res.width, height=res.height)
    return res


def _level(folder, k: int, d: int) -> np.ndarray:
    names = sorted((folder / f"plane_{k}_files" / str(d)).iterdir())
    nx = 1 + max(int(p.stem.split("_")[0]) for p in names)
    ny = 1 + max(int(p.stem.split("_")[1]) for p in names)
    assert len(names) == nx * ny
    return np.concatenate([np.concatenate([decode_image(folder / f"plane_{k}_files" / str(d) / f"{x}_{y}.jpg")
                                           for x in range(nx)], axis=1) for y in range(ny)], axis=0)


def test_a_result_without_a_pyramid_is_one_tail_unit(result):
    inputs = relight_inputs(result)
    plan = relight_plan(result, inputs, relight_ranges(result, inputs, 0, result.height), tile=TILE)
    assert relight_units(result, plan) == [("tail", 0)] and plan.levels == 5


def test_level_0_is_the_image_layout_s_and_each_level_the_average_of_the_one_below(result, tmp_path):
    out = write_relight_tiles(result, tmp_path / "tiles", tile=TILE, strip=32)
    whole = write_relight(result, tmp_path / "whole")
    info, whole_info = json.loads((out / "info.json").read_text()), json.loads((whole / "info.json").read_text())
    # the strips' ranges merged: the whole plane's (a linear fit's per-pixel refit is a product of matrices
    # whose last bits depend on the block's width: a texel in ten thousand may round the other way)
    for key in ("scale", "bias"):
        assert info["materials"][0][key] == pytest.approx(whole_info["materials"][0][key], rel=1e-9, abs=1e-12)
    assert info["tessera"]["conversion_rms_codes"] == pytest.approx(whole_info["tessera"]["conversion_rms_codes"],
                                                                    abs=2e-3)
    n = len(scale_factors(result.width, result.height, TILE))
    inputs = relight_inputs(result)
    plan = relight_plan(result, inputs, relight_ranges(result, inputs, 0, result.height), tile=TILE)
    below = level_planes(result, plan, 0, 0, result.height, 0, result.width)  # level 0 in 8 bit, before JPEG
    for k in range(6):
        assert (_level(out, k, n - 1) != decode_image(whole / f"plane_{k}.jpg")).mean() < 1e-3, k
    for d in range(n - 2, -1, -1):
        lw, lh = level_size(result.width, result.height, 2 ** (n - 1 - d))
        padded = np.pad(below, ((0, below.shape[0] % 2), (0, below.shape[1] % 2), (0, 0)), mode="edge")
        below = np.concatenate([cv2.resize(padded[..., c : c + 3], (lw, lh), interpolation=cv2.INTER_AREA)
                                for c in range(0, 18, 3)], axis=-1)  # 2 x 2 averages of the level below
        got = np.concatenate([_level(out, k, d) for k in range(6)], axis=-1)
        assert got.shape == (lh, lw, 18), d
        err = np.abs(got.astype(int) - below)
        # its JPEG q95 alone: on this small sharp mosaic the planes' JPEG error measured median 1-2, mean
        # 2.0-2.4 codes at levels 0 and 1; a level shifted, swapped or left black is tens of codes off
        assert np.median(err) <= 2 and err.mean() < 3, (d, np.median(err), err.mean())
