"""The learnt basis of a capture or of a whole campaign, from samples of pixels read by the workers.

- :func:`capture_basis`: a single capture's basis (``tessera fit``): learnt on its own lights
  (:func:`pipeline.rbf.learn_rbf`), or on nodes for near lights (:func:`pipeline.rbf_nodes.learn_nodes`,
  each sampled pixel with its own directions).
- :func:`campaign_basis`: one basis for every tile of a campaign (``tessera run``), learnt on
  nodes from a sample drawn across all the tiles; each tile is then projected onto it by its fit
  (:func:`workers.fit.run.run_fit` with ``model``). The campaign keeps it in ``<out>.tiles/basis.json``
  (:func:`save_basis`, :func:`load_basis`): a tile added later is projected onto the stored basis.

A tile's sample is a strided view of its images (about :data:`MODEL_PIXELS` pixels), read from
the fit's scratch stack (:func:`workers.fit.input.decoded_once`: the tile's fit reuses it, so every
image is still decoded once), with the near lights' falloff corrected as the fit corrects it.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from pipeline.errors import FormatError
from pipeline.io.atomic import write_text_atomic
from pipeline.fit import learn_model, node_sample
from pipeline.rbf import RBFModel
from workers.capture.ingest import SAMPLE_PIXELS, sample_step

__all__ = ["MODEL_PIXELS", "campaign_basis", "capture_basis", "load_basis", "save_basis", "tile_sample"]

#: Pixels a learnt basis is learnt from (per capture; a campaign's tiles share them).
MODEL_PIXELS = SAMPLE_PIXELS


def _strided_near(inp, step: int):
    """Directions (N, R', C', 3) and falloff (N, R', C') of the near lights at every ``step``-th pixel."""
    from pipeline.lights import near_light_field  # lazy: near lights only

    n, h, w, _ = inp.stack.shape
    dirs, fall = [], []
    for r in range(0, h, step):
        f = near_light_field(inp.near["positions"], (h, w), slice(r, r + 1),
                             vignetting_focal=inp.near.get("vignetting_focal"))
        dirs.append(f.directions[:, :, ::step])
        fall.append(f.falloff[:, :, ::step])
    return np.concatenate(dirs, axis=1), np.concatenate(fall, axis=1)


def _every(stack, step: int):
    """Every ``step``-th row and column of a (N, H, W, ch) dask array, block by block (whole blocks
    read, then strided: a stack whose reader takes a slice's start and stop only is read right)."""
    import dask.array as da  # lazy: dask.array, loaded when _every() runs

    def picked(chunks):
        starts = np.cumsum((0,) + chunks[:-1])
        return tuple(len(range((-int(s)) % step, n, step)) for s, n in zip(starts, chunks))

    def pick(block, block_info=None):
        (r0, _), (c0, _) = block_info[0]["array-location"][1:3]
        return block[:, (-r0) % step::step, (-c0) % step::step]

    chunks = (stack.chunks[0], picked(stack.chunks[1]), picked(stack.chunks[2]), stack.chunks[3])
    return da.map_blocks(pick, stack, chunks=chunks, dtype=stack.dtype)


def _strided(client, inp, pixels: int):
    """Every ``step``-th pixel of the input ((N, R', C', ch) array), the step, and the lights of
    those pixels ((N, 3), or (N, R', C', 3) for near lights, with the sample falloff-corrected)."""
    from pipeline.blockwise import correct_falloff  # lazy: pipeline.blockwise, loaded when _strided() runs

    n, h, w, c = inp.stack.shape
    step = sample_step(h, w, pixels)
    sample = inp.sample() if inp.sample is not None and pixels == SAMPLE_PIXELS else None  # taken when decoded
    if sample is None or sample.shape != (n, len(range(0, h, step)), len(range(0, w, step)), c):
        sample = client.compute(_every(inp.stack, step)).result()
    if inp.near is None:
        return sample, step, inp.lights, None
    dirs, fall = _strided_near(inp, step)
    corrected, _ = correct_falloff(sample, fall, None)
    return corrected, step, dirs, float(np.iinfo(sample.dtype).max) if sample.dtype.kind in "ui" else None


def tile_sample(client, inp, scale: float, options, *, pixels: int = MODEL_PIXELS, seed: int = 0):
    """A capture's sample for a basis learnt on nodes (:class:`pipeline.rbf_nodes.NodeSample`)."""
    sample, step, lights, full = _strided(client, inp, pixels)
    opts = options.replace(full_range=full) if full is not None and options.full_range is None else options
    return node_sample(sample, lights, scale=scale, options=opts, max_pixels=pixels, seed=seed, step=step)


def capture_basis(client, inp, scale: float, options, *, pixels: int = MODEL_PIXELS,
                  profile: dict | None = None) -> RBFModel:
    """One capture's learnt basis (distant lights: on its lights; near lights: on nodes); the
    seconds of its sample and of its learning go to ``profile`` (``basis_sample``, ``basis_learn``)."""
    t0 = time.perf_counter()
    sample, step, lights, full = _strided(client, inp, pixels)
    t1 = time.perf_counter()
    opts = options.replace(full_range=full) if full is not None and options.full_range is None else options
    model = learn_model(sample, lights, scale=scale, options=opts, max_pixels=pixels, step=step)
    if profile is not None:
        profile.update({"basis_sample": t1 - t0, "basis_learn": time.perf_counter() - t1})
    return model


def campaign_basis(samples, *, planes: int, seed: int = 0) -> RBFModel:
    """One basis on nodes for all the tiles' samples (:func:`tile_sample`, one per tile)."""
    from pipeline.rbf_nodes import learn_nodes  # lazy: learnt bases only

    return learn_nodes(list(samples), planes=planes, seed=seed)


def save_basis(path: str | Path, model: RBFModel) -> Path:
    """Write a basis as JSON (atomically)."""
    return write_text_atomic(path, json.dumps(model.to_dict()))


def load_basis(path: str | Path) -> RBFModel:
    """A basis written by :func:`save_basis`."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FormatError(f"{path}: not a stored basis ({exc}); remove it to learn the basis again") from None
    return RBFModel.from_dict(data)
