"""A small simulated campaign for the cluster tests (issue 19): 1 x 2 tiles of 64 x 64, 12 lights,
no spheres (so no light calibration), fitted in blocks of 32 so that one tile is several tasks."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

SCENE = {"campaign": {"tiles": [1, 2], "tile_size": [64, 64], "overlap": 0.3, "sphere_radius": 0,
                      "position_error": 1.0},
         "lights": {"count": 12},
         "surface": {"mix": {"stone": 1.0, "glass": 0.0, "gold": 0.0}}}
OPTIONS = {"fit_chunk": 32, "calibrate_lights": False, "stitch": {"chunk": 64}}


def write_campaign(folder: Path, scene: dict | None = None) -> Path:
    from pipeline.simulate import load_scene, render, write_simulation

    return write_simulation(render(load_scene("mosaic", json.loads(json.dumps(scene or SCENE)))), folder)


def layers(result) -> dict[str, np.ndarray]:
    """Every full-resolution layer of a result (a path or an opened result), as arrays."""
    from pipeline.io.result import open_result

    res = open_result(result) if isinstance(result, (str, Path)) else result
    return {name: np.asarray(res.array(name)[...]) for name in res.layers}


def assert_same_mosaic(a, b) -> None:
    la, lb = layers(a), layers(b)
    assert sorted(la) == sorted(lb)
    for name in la:
        assert la[name].shape == lb[name].shape, name
        assert np.array_equal(la[name], lb[name]), f"layer {name} differs"
