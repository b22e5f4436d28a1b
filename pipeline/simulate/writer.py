"""Write a simulation to disk: a capture set (images, ``.lp``, ``capture.json``) plus ``truth/``.

Everything is written under a temporary sibling of ``out`` and renamed at the end, so an
interrupted write leaves nothing at ``out``.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from pipeline.errors import OutputExists, ParameterError
from pipeline.io.capture import write_capture

LP_NAME = "lights.lp"


def _write_capture_set(path: Path, sim) -> None:
    """The capture set itself, through the project's capture-set writer."""
    fmt = {".tif": "tiff", ".png": "png", ".jpg": "jpeg"}[Path(sim.names[0]).suffix]
    write_capture(path, sim.iter_images(), sim.lights, names=sim.names, meta=sim.meta, fmt=fmt,
                  lp_name=LP_NAME)


def _json_default(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot write {type(obj).__name__} to JSON")


def _write_truth(folder: Path, truth: dict, info: dict) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name, value in truth.items():
        np.save(folder / f"{name}.npy", np.asarray(value))
    (folder / "truth.json").write_text(json.dumps(info, indent=2, default=_json_default), encoding="utf-8")


def _prepare(out: Path, overwrite: bool) -> Path:
    out = Path(out)
    if out.exists():
        if not overwrite:
            raise OutputExists(out)
        if not out.is_dir():
            raise ParameterError(f"{out} exists and is not a folder; choose another output folder")
        if Path.cwd().resolve().is_relative_to(out.resolve()):
            raise OutputExists(out, holds="the current folder")
    out.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))


def _finish(tmp_item: Path, out: Path, tmp_root: Path) -> Path:
    if out.exists():
        shutil.rmtree(out)
    tmp_item.rename(out)
    shutil.rmtree(tmp_root, ignore_errors=True)
    return out


def write_simulation(sim, out: str | Path, *, overwrite: bool = False, progress=None) -> Path:
    """Write a :class:`Simulation` (one capture set) or a :class:`Campaign` (tiles) to ``out``.

    A simulation: ``out/`` holds ``image001.tif ...``, ``lights.lp``, ``capture.json`` and
    ``truth/`` (``normals.npy`` (3, H, W), ``albedo.npy`` (3, H, W), ``gloss.npy`` (H, W),
    ``materials.npy`` (H, W) uint8, ``lights.npy`` (N, 3), ... and ``truth.json``).
    A campaign: ``out/campaign.json``, one capture set per tile (``out/t00/`` ... each with its own
    ``truth/``), and ``out/truth/`` with the big scene's maps and ``tiles.json``.

    ``progress``, if given, is called as ``progress(fraction, step)`` after each tile.

    Returns
    -------
    Path
        ``out``.
    """
    out = Path(out)
    target = Path(os.path.abspath(out))  # 'x/..' or '.': the folder they name (its parent gets the temp)
    tmp_root = _prepare(target, overwrite)
    try:
        item = tmp_root / "result"
        if hasattr(sim, "tiles"):
            item.mkdir()
            for k, tile in enumerate(sim.tiles):
                was_rendered = tile.rendered
                _write_capture_set(item / tile.name, tile.simulation)
                _write_truth(item / tile.name / "truth", tile.simulation.truth, tile.simulation.info)
                if not was_rendered:
                    tile.release()  # one tile's images in memory at a time
                if progress is not None:
                    progress((k + 1) / len(sim.tiles), f"tile {tile.name}")
            (item / "campaign.json").write_text(json.dumps(sim.campaign_json(), indent=2), encoding="utf-8")
            _write_truth(item / "truth", sim.truth, sim.info)
            (item / "truth" / "tiles.json").write_text(
                json.dumps(sim.tiles_json(), indent=2, default=_json_default), encoding="utf-8")
        else:
            _write_capture_set(item, sim)
            _write_truth(item / "truth", sim.truth, sim.info)
        _finish(item, target, tmp_root)
        return out
    except BaseException:
        shutil.rmtree(tmp_root, ignore_errors=True)
        raise
