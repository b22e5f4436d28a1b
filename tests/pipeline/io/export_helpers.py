"""A small simulated mosaic, fitted: the result the export and viewer tests work on.

SIM renders the preset ``mosaic`` (stone, glass and gold tesserae under the 48-LED dome, linear 16-bit)
and FIT fits it in memory (``pipeline.fit.fit_stack``); the layers are written with the lead's
``write_result``. Material ids of the truth: 0 grout, 1 stone, 2 glass, 3 gold.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

GROUT, STONE, GLASS, GOLD = 0, 1, 2, 3


def simulated_result(path: Path, *, size=(97, 131), seed: int = 1, basis: str = "ptm") -> tuple[Path, np.ndarray]:
    """Simulate, fit and write a mosaic result; returns its path and the true material map (Y, X)."""
    from pipeline.fit import FitOptions, fit_stack
    from pipeline.io.result import write_result
    from pipeline.simulate import load_scene, render

    sim = render(load_scene("mosaic", {"size": list(size), "seed": seed}))
    encoding = sim.meta["encoding"]  # the preset renders linear radiance
    layers, info = fit_stack(sim.images, sim.lights, options=FitOptions(encoding=encoding, basis=basis),
                             return_info=True)
    attrs = {
        "lights": np.asarray(sim.lights).tolist(),
        "light_positions": None,
        "basis": basis,
        "terms": list(info["terms"]),
        "solver": info["options"].solver,
        "luminance_scale": float(info["scale"]),
        "bit_depth": 16,
        "encoding": encoding,
        "params": {"scene": "mosaic", "size": list(size)},
        "thresholds": [float(t) for t in info["thresholds"]],
        "gloss_classes": None,
        "flag_bits": dict(info["flag_bits"]),
        "condition": {},
        "source": "simulated mosaic",
        "normals_method": info["normals_method"],
    }
    return write_result(path, layers, attrs, overwrite=True), np.asarray(sim.truth["materials"])


#: A crop of icon-handheld holding gilding, the face's edge and the halo's rim (rows, cols): 128 x 160.
ICON_CROP = (slice(180, 308), slice(230, 390))


def icon_result(shared_data: Path, path: Path, *, crop=ICON_CROP, basis: str | None = None):
    """The real icon-handheld capture, cropped, fitted with ``basis`` (default: `tessera fit`'s) and
    written; returns (result, the cropped photos (N, row, col, 3), the capture's lights)."""
    from pipeline.fit import FitOptions, fit_stack
    from pipeline.io.capture import open_capture
    from pipeline.io.result import open_result, write_result
    from workers.cli.fit import DEFAULT_BASIS

    basis = basis or DEFAULT_BASIS
    cs = open_capture(shared_data / "icon-handheld")
    stack = cs.load()[(slice(None),) + tuple(crop)]
    layers, info = fit_stack(stack, cs.lights, options=FitOptions(encoding=cs.encoding, basis=basis),
                             return_info=True)
    attrs = {"lights": cs.lights.tolist(), "basis": basis, "terms": list(info["terms"]),
             "luminance_scale": float(info["scale"]), "bit_depth": cs.bit_depth, "encoding": cs.encoding,
             "thresholds": [float(t) for t in info["thresholds"]], "flag_bits": dict(info["flag_bits"]),
             "normals_method": info.get("normals_method"), "basis_model": info.get("basis_model"),
             "source": str(shared_data / "icon-handheld")}
    return open_result(write_result(path, layers, attrs)), stack, np.asarray(cs.lights)
