"""Thin dask wrappers over the fit kernels: the per-pixel fit mapped over spatial blocks.

Each wrapper validates its input before the graph is built and calls
:func:`dask.array.map_blocks` with explicit ``dtype``, ``chunks`` and ``meta``; no graph is built by
hand. A block of the stack is ``(light, row, col, channel)`` with the whole light and channel axes
(rechunked if they are not), so every block holds all a pixel's samples and the blockwise result is
the in-memory kernel's result (:func:`pipeline.fit.fit_stack`) for the same pixels.

The fit's layers come back *packed*: one ``(P, row, col)`` array holding every layer's planes in
the order of a :class:`Layout`, so one task per block computes all of them once;
:func:`unpack` splits it (lazily) into the channel-first layers of the result.
"""

from __future__ import annotations

import functools
import inspect
from dataclasses import dataclass

import dask.array as da
import numpy as np

from pipeline.cuts import classify, histogram
from pipeline.errors import ParameterError
from pipeline.fit import fit_block, layer_entries, mean_value
from pipeline.luminance import mean_channel

__all__ = ["Layout", "layout_of", "probe_layout", "fit_blocks_packed", "block_fit", "fit_packed", "fit_blocks", "unpack",
           "block_max_luminance", "mean_value_histogram", "classify_blocks", "mean_histogram",
           "correct_falloff", "HIST_BINS"]

HIST_BINS = 256
"""Bins of the MV histogram over [0, 1] (as ``pipeline.cuts.DEFAULT_BINS``; L is in [0, 1])."""


@dataclass(frozen=True)
class Layout:
    """Where each layer sits in a packed ``(P, row, col)`` block.

    ``entries`` is a tuple of ``(name, planes, dtype)``; ``planes`` is 0 for a 2-D ``(row, col)``
    layer and the leading dimension otherwise.
    """

    entries: tuple[tuple[str, int, str], ...]

    @property
    def n_planes(self) -> int:
        return sum(max(p, 1) for _, p, _ in self.entries)

    @property
    def dtype(self) -> np.dtype:
        return np.result_type(np.float32, *[np.dtype(d) for _, _, d in self.entries])

    def slices(self) -> dict[str, slice]:
        out, start = {}, 0
        for name, planes, _ in self.entries:
            out[name] = slice(start, start + max(planes, 1))
            start += max(planes, 1)
        return out

    def names(self) -> list[str]:
        return [name for name, _, _ in self.entries]


def layout_of(layers: dict[str, np.ndarray]) -> Layout:
    """The layout of a kernel's output for one block (2-D arrays are 2-D layers)."""
    entries = []
    for name, arr in layers.items():
        arr = np.asarray(arr)
        entries.append((name, 0 if arr.ndim == 2 else int(arr.shape[0]), arr.dtype.name))
    return Layout(tuple(entries))


def _kernel_kwargs(fn, *, falloff, scale, options) -> dict:
    kw = {"scale": scale, "options": options}
    if falloff is not None and "falloff" in inspect.signature(fn).parameters:
        kw["falloff"] = falloff
    return kw


def _fit_one(block, lights, *, scale, options, near, rows, cols, image_shape, kernel=None, model=None):
    fit = fit_block if kernel is None else kernel
    falloff = None
    if near is not None:
        from pipeline.lights import near_light_field  # lazy: pipeline.lights, loaded when _fit_one() runs

        field = near_light_field(near["positions"], image_shape, rows, cols,
                                 vignetting_focal=near.get("vignetting_focal"))
        lights = field.directions
        falloff = field.falloff
    kw = _kernel_kwargs(fit, falloff=falloff, scale=scale, options=options)
    if model is not None:
        kw["model"] = model
    if falloff is not None and "falloff" not in kw:
        # the kernel has no falloff argument: correct the samples here (observed / relative irradiance)
        block, kw["options"] = correct_falloff(block, falloff, options)
    return fit(block, lights, **kw)


def correct_falloff(block: np.ndarray, falloff: np.ndarray, options):
    """Divide a block by the near lights' relative irradiance; keep the saturation level of the input.

    Parameters
    ----------
    block : (light, row, col, channel) array
    falloff : (light, row, col) array
        From :func:`pipeline.lights.near_light_field`.
    options : pipeline.fit.FitOptions

    Returns
    -------
    corrected : (light, row, col, channel) float32 array
    options : FitOptions with ``full_range`` set to the input dtype's maximum (so a float block is
        not taken for values in [0, 1]).
    """
    if options is not None and getattr(options, "full_range", 0) is None and np.issubdtype(block.dtype, np.integer):
        options = options.replace(full_range=float(np.iinfo(block.dtype).max))
    return block.astype(np.float32) / falloff[..., None].astype(np.float32), options


def probe_layout(n_lights: int, channels: int, lights: np.ndarray, *, scale: float, options,
                 dtype=np.uint16, near: dict | None = None, image_shape=None, kernel=None) -> Layout:
    """The layers the kernel returns: :func:`pipeline.fit.layer_entries` for FIT's kernel, else
    learnt by running it on a 2 x 2 block of mid-level values."""
    if kernel is None:
        return Layout(layer_entries(options))
    block = np.full((n_lights, 2, 2, channels), max(1.0, scale / 2), dtype=dtype)
    shape = image_shape or (2, 2)
    out = _fit_one(block, lights, scale=scale, options=options, near=near,
                   rows=slice(0, 2), cols=slice(0, 2), image_shape=shape, kernel=kernel)
    return layout_of(out)


def _packed_block(block, lights, *, scale, options, layout: Layout, near, image_shape, kernel=None,
                  model=None, block_info=None):
    """Fit one block of the ``(light, channel, row, col)`` view of the stack; ``(1, P, row, col)``."""
    block = block.transpose(0, 2, 3, 1)  # back to (light, row, col, channel): a view of the samples
    loc = block_info[0]["array-location"] if block_info else [(0, block.shape[0]), (0, block.shape[3]),
                                                              (0, block.shape[1]), (0, block.shape[2])]
    return fit_packed(block, slice(*loc[2]), slice(*loc[3]), lights, scale=scale, options=options, layout=layout,
                      near=near, image_shape=image_shape, kernel=kernel, model=model)[None]


def fit_packed(block, rows: slice, cols: slice, lights, *, scale, options, layout: Layout, near, image_shape,
               kernel=None, model=None) -> np.ndarray:
    """Fit one ``(light, row, col, channel)`` block at ``rows, cols`` of the image; its layers packed
    ``(P, row, col)`` in the order of ``layout``. :func:`block_fit` gives it with its arguments bound."""
    layers = _fit_one(block, lights, scale=scale, options=options, near=near, rows=rows, cols=cols,
                      image_shape=image_shape, kernel=kernel, model=model)
    out = np.empty((layout.n_planes,) + block.shape[1:3], dtype=layout.dtype)
    for name, sl in layout.slices().items():
        out[sl] = np.asarray(layers[name]).reshape((-1,) + block.shape[1:3])
    return out


def _check_stack(stack: da.Array, lights: np.ndarray) -> da.Array:
    if not isinstance(stack, da.Array) or stack.ndim != 4:
        raise ParameterError(f"stack: expected a 4-D dask array (light, row, col, channel), got "
                             f"{type(stack).__name__} with shape {getattr(stack, 'shape', None)}")
    if stack.shape[3] not in (1, 3):
        raise ParameterError(f"stack: the channel axis has {stack.shape[3]} entries; expected 1 or 3")
    if lights.shape != (stack.shape[0], 3):
        raise ParameterError(f"lights: expected shape ({stack.shape[0]}, 3) for {stack.shape[0]} images, "
                             f"got {lights.shape}")
    return _whole_axes(stack)  # every block needs all of a pixel's samples


def fit_blocks_packed(
    stack: da.Array,
    lights: np.ndarray,
    *,
    scale: float,
    options,
    near: dict | None = None,
    layout: Layout | None = None,
    kernel=None,
    model=None,
) -> tuple[da.Array, Layout]:
    """The fit of every spatial block, packed: ``(P, row, col)``.

    Parameters
    ----------
    stack : dask.array.Array, shape (light, row, col, channel)
        Any dtype; chunked over rows and columns (the light and channel axes are made whole).
    lights : ndarray, shape (light, 3)
        Unit light directions (used unless ``near`` is given).
    scale : float
        The global luminance scale (largest mean-channel value of the set, after gains).
    options : pipeline.fit.FitOptions
        Passed to :func:`pipeline.fit.fit_block` unchanged.
    near : dict, optional
        Near lights: ``{"positions": (light, 3), "vignetting_focal": float or None}``; each block
        gets its per-pixel directions and falloff from :func:`pipeline.lights.near_light_field`.
    layout : Layout, optional
        The kernel's output layout (probed with a tiny block when not given).
    kernel : callable, optional
        A function with :func:`pipeline.fit.fit_block`'s signature to map instead (benchmarks).
    model : pipeline.rbf.RBFModel, optional
        The capture's learnt basis (:func:`pipeline.fit.learn_model`), for a learnt ``options.basis``.

    Returns
    -------
    packed : dask.array.Array, shape (P, row, col)
        Chunked like the stack's spatial axes.
    layout : Layout
    """
    stack, kw = _prepared(stack, lights, scale=scale, options=options, near=near, layout=layout, kernel=kernel,
                          model=model)
    layout, lights = kw["layout"], kw.pop("lights")
    # mapped over the (light, channel, row, col) view: the output's (1, P) axes then stand for the
    # stack's whole light and channel axes, which map_blocks would otherwise drop by concatenating
    # each block's one chunk along them (a copy of every block)
    packed = da.map_blocks(
        _packed_block, stack.transpose(0, 3, 1, 2), lights, **kw, dtype=layout.dtype,
        chunks=((1,), (layout.n_planes,)) + stack.chunks[1:3],
        meta=np.empty((0, 0, 0, 0), dtype=layout.dtype),
        token="fit-block",
    )[0]
    return packed, layout


def _prepared(stack: da.Array, lights, *, scale, options, near, layout, kernel, model) -> tuple[da.Array, dict]:
    """The stack with its whole light and channel axes, and the per-block fit's arguments, checked."""
    lights = np.asarray(lights, dtype=np.float64)
    stack = _check_stack(stack, lights)
    if not np.isfinite(scale) or scale <= 0:
        raise ParameterError(f"scale={scale}: the luminance scale must be a positive number")
    image_shape = tuple(int(s) for s in stack.shape[1:3])
    if near is not None:
        pos = np.asarray(near["positions"], dtype=np.float64)
        if pos.shape != (stack.shape[0], 3):
            raise ParameterError(f"light_positions: expected ({stack.shape[0]}, 3), got {pos.shape}")
        near = {"positions": pos, "vignetting_focal": near.get("vignetting_focal")}
    if layout is None:
        layout = probe_layout(stack.shape[0], stack.shape[3], lights, scale=scale, options=options,
                              dtype=stack.dtype, near=near, image_shape=image_shape, kernel=kernel)
    return stack, {"lights": lights, "scale": float(scale), "options": options, "layout": layout, "near": near,
                   "image_shape": image_shape, "kernel": kernel, "model": model}


def block_fit(stack: da.Array, lights: np.ndarray, *, scale: float, options, near: dict | None = None,
              layout: Layout | None = None, kernel=None, model=None):
    """The fit of one block as a function, for a task that reads its blocks itself (the arguments
    as :func:`fit_blocks_packed`'s): ``(fit, layout)``, ``fit(block, rows, cols)`` being
    :func:`fit_packed` of a ``(light, row, col, channel)`` block at ``rows, cols`` of the image."""
    _, kw = _prepared(stack, lights, scale=scale, options=options, near=near, layout=layout, kernel=kernel,
                      model=model)
    return functools.partial(fit_packed, **kw), kw["layout"]


def unpack(packed: da.Array | np.ndarray, layout: Layout) -> dict:
    """Split a packed ``(P, row, col)`` array into its layers (channel-first, their own dtypes)."""
    out = {}
    for (name, planes, dtype), sl in zip(layout.entries, layout.slices().values()):
        part = packed[sl]
        if planes == 0:
            part = part[0]
        out[name] = part.astype(dtype) if part.dtype != np.dtype(dtype) else part
    return out


def fit_blocks(stack: da.Array, lights: np.ndarray, *, scale: float, options, near: dict | None = None) -> dict:
    """The fit as lazy layers ``{name: dask array (K, row, col) or (row, col)}``.

    The blockwise counterpart of :func:`pipeline.fit.fit_stack` given its ``scale`` and, for the
    ``classes`` layer, ``options.thresholds``; compute the layers together
    (``dask.compute(*layers.values())``) so each block is fitted once.
    """
    packed, layout = fit_blocks_packed(stack, lights, scale=scale, options=options, near=near)
    layers = unpack(packed, layout)
    if getattr(options, "thresholds", None) is not None and "mean" in layers:
        layers["classes"] = classify_blocks(layers["mean"], options.thresholds)
    return layers


def _near_falloff(near, image_shape, loc):
    from pipeline.lights import near_light_field  # lazy: as above

    return near_light_field(near["positions"], image_shape, slice(*loc[1]), slice(*loc[2]),
                            vignetting_focal=near.get("vignetting_focal")).falloff


def _max_channel_sum(block: np.ndarray, compiled: bool = True) -> int:
    """The largest sum over the channels of an integer block, exactly. ``compiled=False``: numpy
    only (for a process that has not loaded numba: its import and first kernel load take ~0.8 s,
    the time of ~25 images of 2048^2 summed by numpy)."""
    if compiled:
        from pipeline import fastfit  # lazy: pipeline.fastfit, loaded when _max_channel_sum() runs

        if fastfit.available():
            return fastfit.max_channel_sum(block)
    # channel by channel: a reduction over a length-3 last axis is ~6x slower in numpy
    total = block[..., 0].astype(np.int32)
    for ch in range(1, block.shape[-1]):
        total += block[..., ch]
    return int(total.max())


def _block_max(block, *, near, image_shape, block_info=None, compiled: bool = True):
    if near is not None:  # corrected exactly as the fit corrects it
        block, _ = correct_falloff(block, _near_falloff(near, image_shape, block_info[0]["array-location"]), None)
    if block.size == 0:
        value = 0.0
    elif np.issubdtype(block.dtype, np.integer) and block.dtype.itemsize <= 2:
        # exact: the float64 mean of a few integers is their (exact) sum divided by the count
        value = float(_max_channel_sum(block, compiled)) / block.shape[-1]
    else:
        m = mean_channel(block)
        value = float(np.where(np.isfinite(m), m, 0.0).max())
    return np.full((1, 1, 1, 1), value, dtype=np.float64)


def block_max_luminance(stack: da.Array, *, near: dict | None = None) -> da.Array:
    """Per-block largest mean-channel value: ``(nby, nbx)`` float64.

    Its ``max()`` is :func:`pipeline.luminance.global_scale` of the whole stack (the first, cheap
    pass of a chunked fit). With ``near`` the samples are falloff-corrected first, as the fit is.
    """
    stack = _whole_axes(stack)
    return da.map_blocks(
        _block_max, stack, near=near, image_shape=tuple(stack.shape[1:3]),
        dtype=np.float64, chunks=_per_block(stack, 1), meta=np.empty((0, 0, 0, 0), dtype=np.float64),
        token="block-max",
    )[0, :, :, 0]


def _block_mv_hist(block, *, scale, options, near, image_shape, block_info=None):
    if near is not None:
        falloff = _near_falloff(near, image_shape, block_info[0]["array-location"])
        block, options = correct_falloff(block, falloff, options)
    counts, _ = histogram(mean_value(block, scale=scale, options=options))
    return counts[None, None, None, :]


def mean_value_histogram(stack: da.Array, *, scale: float, options, near: dict | None = None) -> da.Array:
    """Histogram of MV (:func:`pipeline.fit.mean_value`, :func:`pipeline.cuts.histogram` bins) over
    the whole stack, summed over blocks: ``(bins,)`` int64. Needed before the fit only when the
    colour depends on the class (``options.gloss_classes`` set and no thresholds given)."""
    stack = _whole_axes(stack)
    per_block = da.map_blocks(
        _block_mv_hist, stack, scale=float(scale), options=options, near=near,
        image_shape=tuple(stack.shape[1:3]), dtype=np.int64, chunks=_per_block(stack, HIST_BINS),
        meta=np.empty((0, 0, 0, 0), dtype=np.int64), token="mv-hist",
    )
    return per_block.sum(axis=(0, 1, 2))


def _per_block(stack: da.Array, values: int) -> tuple:
    """Output chunks of ``values`` numbers per spatial block of a whole-axes stack, every axis kept:
    map_blocks would drop the light and channel axes by concatenating each block's one chunk along
    them (a copy of every block)."""
    return ((1,), (1,) * len(stack.chunks[1]), (1,) * len(stack.chunks[2]), (values,))


def _whole_axes(stack: da.Array) -> da.Array:
    if len(stack.chunks[0]) != 1 or len(stack.chunks[3]) != 1:
        return stack.rechunk({0: -1, 3: -1})
    return stack


def classify_blocks(mean: da.Array, thresholds) -> da.Array:
    """Material classes from the MV cuts, blockwise: ``pipeline.cuts.classify`` per block, uint8."""
    thresholds = [float(t) for t in thresholds]
    return da.map_blocks(lambda m: np.asarray(classify(m, thresholds), dtype=np.uint8), mean,
                         dtype=np.uint8, meta=np.empty((0, 0), dtype=np.uint8), token="classify")


def mean_histogram(mean: np.ndarray, bins: int = HIST_BINS) -> np.ndarray:
    """Counts of MV over [0, 1] in ``bins`` equal bins (:func:`pipeline.cuts.histogram`: fixed edges,
    so block histograms add up)."""
    return histogram(mean, bins=bins, range=(0.0, 1.0))[0]

