"""The per-pixel eRTI fit of one block: luminance, matte basis fit, colour, gloss, statistics, normals.

:func:`fit_block` works on any block of pixels with all lights (the light axis whole); the only
whole-image inputs are the luminance ``scale`` (:func:`pipeline.luminance.global_scale`) and, for
the colour of glossy classes, the MV thresholds in the options. :func:`fit_stack` is the in-memory
path over a whole image, and the recipe a blockwise engine reproduces:

1. ``scale = global_scale(stack)`` (the maximum over blocks of the blocks' maxima);
2. ``mean = mean_value(block, scale=scale, options=options)`` per block, histogram with
   :func:`pipeline.cuts.histogram` (fixed edges), summed; ``thresholds =
   auto_thresholds((counts, edges), n_classes)`` unless the options give them;
3. ``options = options.replace(thresholds=thresholds)``; ``fit_block`` per block;
4. ``classes = classify(layers['mean'], thresholds)``.

Samples and fallbacks (each pixel's reasons are bits of ``flags``, names in :data:`FLAG_BITS`; the
arithmetic is :mod:`pipeline.pixelfit`'s):

- a sample is *shadowed* if ``L < shadow_floor``, *saturated* if any channel is at or above
  ``saturation_ceiling * full_range`` (``full_range`` the dtype's maximum for integer input, 1.0
  for float input, unless given); NaN/Inf samples are *missing*. The matte fit uses the valid
  samples (none of these); where every sample of every pixel of the block is valid the fit is one
  matrix product.
- a pixel with fewer than ``min_valid`` (default K) valid samples is fitted on all its finite
  samples (``few_valid``).
- G2/G3 count the non-shadowed finite samples (saturated highlights included: they are the
  gloss), normalised by their number (the mean).
- MV and variance count every finite sample.
- photometric stereo uses the valid samples with ``L > 0`` (a black sample is in shadow).
"""

from __future__ import annotations

import numpy as np

from pipeline import cuts, pixelfit
from pipeline.bases import design_matrix, get_basis
from pipeline.errors import FitError, ParameterError
from pipeline.gloss import mean_variance
from pipeline.luminance import global_scale
from pipeline.options import FitOptions  # the fit's options; also importable from here
from pipeline.pixelfit import FLAG_BITS, channel_stats, dtype_full_range, fit_checked_block
from pipeline.solvers import condition_report

__all__ = [
    "FLAG_BITS",
    "LAYERS",
    "FitOptions",
    "condition_info",
    "fit_block",
    "fit_stack",
    "flag_names",
    "learn_model",
    "lights_needed",
    "node_sample",
    "mean_value",
]

#: Layers fit_block returns, with their channel-first shapes.
LAYERS = ("coefficients", "rgb", "g2", "g3", "mean", "variance", "normals", "flags")


def flag_names(flags: int) -> list[str]:
    """The reason names set in one ``flags`` value."""
    return [name for name, bit in FLAG_BITS.items() if int(flags) >> bit & 1]


# ------------------------------------------------------------------------------------------------


def _check_inputs(stack, lights):
    stack = np.asarray(stack)
    if stack.ndim != 4 or stack.shape[-1] not in (1, 3):
        raise FitError(f"stack must have shape (light, row, col, channel) with 1 or 3 channels; got {stack.shape}")
    if not (np.issubdtype(stack.dtype, np.integer) or np.issubdtype(stack.dtype, np.floating)):
        raise FitError(f"stack dtype {stack.dtype} is not numeric")
    N, R, C, _ = stack.shape
    lights = np.asarray(lights)
    if lights.shape not in ((N, 3), (N, R, C, 3)):
        raise FitError(
            f"lights of shape {lights.shape} do not match the stack {stack.shape}: "
            f"give ({N}, 3) directions or ({N}, {R}, {C}, 3) per-pixel directions"
        )
    unit, finite, shortest = _unit_lights(lights)
    if not finite:
        raise FitError("lights contain NaN or Inf; check the .lp file")
    if shortest < 1e-9:
        raise FitError("a light direction has zero length; check the .lp file")
    return stack, unit


def _unit_lights(lights: np.ndarray):
    """``(lights / |lights|`` in float64, whether all are finite, the shortest length)``: per-pixel
    lights in one pass (:func:`pipeline.fastnear.unit_lights`, the same bits)."""
    if lights.ndim == 4:
        from pipeline import fastnear  # lazy: per-pixel lights only

        if fastnear.available():
            return fastnear.unit_lights(lights)
    lights = np.asarray(lights, dtype=np.float64)
    if not np.all(np.isfinite(lights)):
        return lights, False, 0.0
    norm = np.linalg.norm(lights, axis=-1)
    return lights / norm[..., None], True, float(norm.min())


def _min_lights(options: FitOptions, n: int):
    K = get_basis(_erti_basis(options)).size
    if n < K:
        raise FitError(
            f"{n} lights but basis {options.basis!r} has {K} terms: at least {K} lights are needed "
            f"(30 or more make the fit stable)"
        )
    return K


def lights_needed(options: FitOptions) -> int:
    """The fewest lights a fit with ``options`` accepts (the terms of the basis that is solved per
    pixel: the PTM's for a learnt basis)."""
    return get_basis(_erti_basis(options)).size


def _erti_basis(options: FitOptions) -> str:
    """The basis of the fit that makes the eRTI layers: the options' basis, or ``ptm`` for a
    learnt basis (whose coefficients are projected on the capture's model afterwards)."""
    return "ptm" if get_basis(options.basis).learned else options.basis


def mean_value(stack: np.ndarray, *, scale: float, options: FitOptions | None = None) -> np.ndarray:
    """MV of a block (eq. 4.6), exactly as :func:`fit_block`'s ``mean`` layer.

    Parameters
    ----------
    stack : (light, row, col, channel) array_like
    scale : float
    options : FitOptions

    Returns
    -------
    mean : (row, col) float32 ndarray
    """
    opts = options or FitOptions()
    dt = opts.float_dtype
    s = np.asarray(stack)
    if s.ndim != 4:
        raise FitError(f"stack must have shape (light, row, col, channel); got {s.shape}")
    N, R, C, ch = s.shape
    m, _, fin = channel_stats(s.reshape(N, R * C, ch), dt)
    L = np.ascontiguousarray((m / dt(scale)).T)
    mv, _ = mean_variance(L, np.ascontiguousarray(fin.T))
    return np.nan_to_num(mv).reshape(R, C).astype(np.float32)


def layer_entries(options: FitOptions | None = None) -> tuple[tuple[str, int, str], ...]:
    """The layers :func:`fit_block` returns, in order: ``(name, planes, dtype)`` with ``planes`` 0
    for a ``(row, col)`` layer (the entries of :class:`pipeline.blockwise.Layout`)."""
    K = get_basis((options or FitOptions()).basis).size
    planes = {"coefficients": K, "rgb": 3, "normals": 3}
    return tuple((name, planes.get(name, 0), "uint16" if name == "flags" else "float32") for name in LAYERS)


def fit_block(stack, lights, *, scale: float, options: FitOptions | None = None, model=None) -> dict[str, np.ndarray]:
    """Fit every pixel of a block.

    Parameters
    ----------
    stack : (light, row, col, channel) array_like
        Any numeric dtype; channel 1 or 3; all lights of the block.
    lights : (light, 3) or (light, row, col, 3) array_like
        Unit light directions, shared or per pixel (near lights).
    scale : float
        Global luminance scale (:func:`pipeline.luminance.global_scale` of the whole capture).
    options : FitOptions
    model : pipeline.rbf.RBFModel, optional
        The capture's learnt basis; needed (and only used) when ``options.basis`` is learnt.

    Returns
    -------
    dict of float32 / uint16 ndarrays, channel-first
        ``coefficients`` (K, row, col), ``rgb`` (3, row, col), ``g2``, ``g3``, ``mean``,
        ``variance`` (row, col), ``normals`` (3, row, col) unit vectors, ``flags`` (row, col)
        uint16 (bits :data:`FLAG_BITS`). No NaN or Inf.
    """
    opts = options or FitOptions()
    if not (np.isfinite(scale) and scale > 0):
        raise ParameterError(f"scale={scale!r} must be a finite number > 0 (see global_scale)")
    stack, lights = _check_inputs(stack, lights)
    if get_basis(opts.basis).learned:
        return _fit_block_learned(stack, lights, scale=scale, opts=opts, model=model)
    _min_lights(opts, stack.shape[0])  # enough lights for the basis
    return fit_checked_block(stack, lights, scale=scale, opts=opts)


def _fit_block_learned(stack, lights, *, scale, opts: FitOptions, model) -> dict[str, np.ndarray]:
    """:func:`fit_block` for a learnt basis: G2/G3, MV, normals and flags from the PTM fit, the colour
    and the coefficients projected on ``model`` (on the finite, non-shadowed samples, clipped
    highlights kept: see :func:`pipeline.rbf.sample_mask`), at the block's own lights (a basis
    learnt on nodes, per-pixel lights: :func:`pipeline.rbf_nodes.project_stack_at`); pixels fitted on
    every finite sample are flagged ``basis_fallback``."""
    from pipeline import rbf, rbf_nodes  # lazy: pipeline.rbf, loaded when _fit_block_learned() runs, not at every command's start

    if model is None:
        raise FitError(f"basis {opts.basis!r} is learnt from the whole capture: give fit_block its model "
                       "(pipeline.fit.learn_model on a sample of the pixels), or use fit_stack")
    erti = opts.replace(basis="ptm")
    _min_lights(erti, stack.shape[0])
    layers = fit_checked_block(stack, lights, scale=scale, opts=erti)  # the inputs are checked already
    N, R, C, ch = stack.shape
    full = dtype_full_range(stack.dtype, opts)
    mask = dict(scale=scale, sat_level=opts.saturation_ceiling * full, shadow_floor=opts.shadow_floor,
                min_valid=opts.min_valid, fused=pixelfit.FUSED)
    if lights.ndim == 2 and rbf_nodes.same_lights(model, lights):  # learnt on this capture's own lights
        coef, colour, fallback = rbf.project_stack(stack, model, **mask)
    else:  # a campaign's basis on its nodes, or near lights: projected at this tile's own directions
        coef, colour, fallback = rbf_nodes.project_stack_at(stack, model, lights, **mask)
    layers["coefficients"] = coef.reshape(-1, R, C).astype(np.float32)
    # the colour the basis was normalised by (the mean colour over the lights) is the rgb layer:
    # the rendering multiplies by it
    layers["rgb"] = np.broadcast_to(colour.reshape(-1, R, C), (3, R, C)).astype(np.float32)
    flags = layers["flags"]
    flags[fallback.reshape(R, C)] |= np.uint16(1 << FLAG_BITS["basis_fallback"])
    return layers


def node_sample(stack, lights, *, scale: float, options: FitOptions, max_pixels: int = 20000, seed: int = 0,
                step: int = 1):
    """A capture's (or a tile's) sampled pixels for a basis learnt on nodes
    (:class:`pipeline.rbf_nodes.NodeSample`).

    Parameters
    ----------
    stack : (light, row, col, channel) array_like
        The pixels to learn from (a strided view of the image: every ``step`` pixels).
    lights : (light, 3) or (light, row, col, 3) array_like
        Shared or per-pixel (near lights) directions of those pixels.
    scale : float
    options : FitOptions
    max_pixels, seed : the random subsample of the pixels (distant lights)
    step : int
        The stride of the sample in the image (near lights: cells of about
        :data:`pipeline.rbf_nodes.CELL` image pixels share one set of directions).
    """
    from pipeline import rbf, rbf_nodes  # lazy: as above

    stack, lights = _check_inputs(stack, lights)
    N, R, C, ch = stack.shape
    raw = stack.reshape(N, R * C, ch)
    groups = None
    if lights.ndim == 4:
        groups = rbf_nodes.sample_groups(lights, step)
    elif R * C > max_pixels:
        raw = raw[:, np.random.default_rng(seed).choice(R * C, max_pixels, replace=False)]
    raw = np.ascontiguousarray(raw.transpose(1, 0, 2))
    full = dtype_full_range(stack.dtype, options)
    y, _, finite = rbf.sample_mask(raw, scale=scale, sat_level=options.saturation_ceiling * full,
                                   shadow_floor=options.shadow_floor)
    # the PCA takes shadowed and saturated samples as they are: leaving out the pixels that have
    # any would leave out the gilding, whose highlights clip
    return rbf_nodes.NodeSample(y, finite, lights, groups)


def learn_model(stack, lights, *, scale: float, options: FitOptions, max_pixels: int = 20000, seed: int = 0,
                planes: int | None = None, step: int = 1):
    """The learnt basis of ``options.basis`` from a sample of a block's (or an image's) pixels.

    Parameters
    ----------
    stack : (light, row, col, channel) array_like
        The pixels to learn from (all of them, or a sample: a strided view of the image).
    lights : (light, 3) or (light, row, col, 3) array_like
        Distant lights: the basis is learnt on them (:func:`pipeline.rbf.learn_rbf`). Per-pixel
        (near) lights: on nodes (:func:`pipeline.rbf_nodes.learn_nodes`).
    scale : float
    options : FitOptions
    planes : int, optional
        Coefficient planes (default: the basis's terms; another number only for benchmarks, with
        :func:`fit_block` in memory: the result layout has the basis's terms).
    step : int
        The stride of the sample in the image (near lights).

    Returns
    -------
    pipeline.rbf.RBFModel
    """
    from pipeline import rbf, rbf_nodes  # lazy: as above

    sample = node_sample(stack, lights, scale=scale, options=options, max_pixels=max_pixels, seed=seed, step=step)
    K = planes or get_basis(options.basis).size
    if sample.groups is not None:
        return rbf_nodes.learn_nodes([sample], planes=K, seed=seed)
    return rbf.learn_rbf(sample.y, sample.valid, sample.lights, planes=K, seed=seed)


def condition_info(lights, *, options: FitOptions | None = None, flags: np.ndarray | None = None) -> dict:
    """The per-block condition report for the result's attrs.

    Parameters
    ----------
    lights : (light, 3) or (light, row, col, 3) array_like
        For per-pixel lights, the worst of the block's centre and corner pixels is reported.
    options : FitOptions
    flags : (row, col) uint16 ndarray, optional
        The block's flags layer.

    Returns
    -------
    dict
        ``condition`` (of A), ``condition_conditioned`` (after centring and scaling),
        ``effective_rank``, ``terms`` (K), ``flagged_fraction`` and ``flagged`` (fraction per reason).
    """
    opts = options or FitOptions()
    basis = get_basis(_erti_basis(opts))
    lights = np.asarray(lights, dtype=np.float64)
    if lights.ndim == 2:
        samples = [lights]
    else:
        _, R, C, _ = lights.shape
        samples = [lights[:, r, c] for r, c in ((R // 2, C // 2), (0, 0), (0, C - 1), (R - 1, 0), (R - 1, C - 1))]
    reps = [
        condition_report(design_matrix(s, basis), conditioning=opts.conditioning, constant=basis.constant)
        for s in samples
    ]
    worst = max(reps, key=lambda r: r["condition_conditioned"])
    info = {
        "condition": worst["condition"],
        "condition_conditioned": worst["condition_conditioned"],
        "effective_rank": worst["rank"],
        "terms": basis.size,
    }
    if flags is not None:
        f = np.asarray(flags)
        info["flagged_fraction"] = float(np.count_nonzero(f)) / max(f.size, 1)
        info["flagged"] = {
            name: float(np.count_nonzero(f >> bit & 1)) / max(f.size, 1) for name, bit in FLAG_BITS.items()
        }
    return info


def fit_stack(stack, lights, *, options: FitOptions | None = None, return_info: bool = False):
    """Fit a whole image in memory: global scale, MV thresholds, :func:`fit_block`, classes.

    Parameters
    ----------
    stack : (light, row, col, channel) array_like
    lights : (light, 3) or (light, row, col, 3) array_like
    options : FitOptions
        ``thresholds=None`` means automatic thresholds from the MV histogram.

    return_info : bool
        Also return the facts a result's attrs need.

    Returns
    -------
    layers : dict of ndarray
        The layers of :func:`fit_block` plus ``classes`` (row, col) uint8.
    info : dict, only with ``return_info``
        ``scale`` (float), ``thresholds`` (tuple), ``options`` (the resolved :class:`FitOptions`),
        ``condition`` (:func:`condition_info`), ``terms``, ``normals_method``, ``flag_bits``.
    """
    opts = options or FitOptions()
    stack, lights = _check_inputs(stack, lights)
    _min_lights(opts, stack.shape[0])
    scale = global_scale(stack)
    if opts.thresholds is None:
        mv = mean_value(stack, scale=scale, options=opts)
        thresholds = cuts.auto_thresholds(cuts.histogram(mv), opts.n_classes, method=opts.threshold_method)
        opts = opts.replace(thresholds=thresholds)
    model = None
    if get_basis(opts.basis).learned:
        model = learn_model(stack, lights, scale=scale, options=opts)
    layers = fit_block(stack, lights, scale=scale, options=opts, model=model)
    layers["classes"] = cuts.classify(layers["mean"], opts.thresholds)
    if not return_info:
        return layers
    info = {
        "scale": scale,
        "thresholds": tuple(opts.thresholds),
        "options": opts,
        "condition": condition_info(lights, options=opts, flags=layers["flags"]),
        "terms": list(get_basis(opts.basis).terms),
        "normals_method": opts.normals_method,
        "flag_bits": dict(FLAG_BITS),
        "basis_model": model.to_dict() if model is not None else None,
    }
    return layers, info
