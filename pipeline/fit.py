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

Samples and fallbacks (each pixel's reasons are bits of ``flags``, names in :data:`FLAG_BITS`):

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

import functools

import numpy as np

from pipeline import cuts
from pipeline.bases import design_matrix, get_basis
from pipeline.errors import FitError, ParameterError
from pipeline.gloss import gloss, mean_variance
from pipeline.luminance import global_scale, pixel_colour, srgb_to_linear
from pipeline.normals import ps_normals, ptm_normals
from pipeline.options import FitOptions  # the fit's options; also importable from here
from pipeline.solvers import Conditioning, condition_report, predict, pseudo_inverse, solve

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

#: Reason bits of the ``flags`` layer (bit index).
FLAG_BITS = {
    "few_valid": 0,  # fewer than min_valid valid samples: fitted on all finite samples
    "black": 1,  # black in every image: coefficients 0, rgb (1, 1, 1)
    "saturated": 2,  # saturated in every image
    "rank_deficient": 3,  # system rank deficient / too ill-conditioned: truncated-SVD solution
    "regularised": 4,  # Tikhonov lambda > 0 applied
    "lts_not_converged": 5,  # lts C-steps hit lts_max_iter
    "normal_fallback": 6,  # normal not from the method (see pipeline.normals)
    "colour_fallback": 7,  # colour source sample was black: rgb (1, 1, 1)
    "missing_samples": 8,  # some input samples were NaN/Inf (ignored)
    "nonfinite_output": 9,  # a layer value was not finite and was replaced by 0 (should not happen)
    "basis_fallback": 10,  # learnt basis: too few valid samples, coefficients fitted on every finite sample
}

#: Layers fit_block returns, with their channel-first shapes.
LAYERS = ("coefficients", "rgb", "g2", "g3", "mean", "variance", "normals", "flags")

#: Pixels per band: fit_block fits larger blocks band by band (rows), so that its (pixel, light)
#: temporaries stay a few MB (cache-sized, below malloc's mmap threshold) instead of ~100 MB each
#: for a 512 x 512 block, which were page-faulted in afresh for every block. Measured on a
#: 512^2 x 48 block (float64, 2-core machine): 0.99 s whole, 0.67 s in bands of 16384 pixels.
#: With per-pixel lights a band's (band, N, K) float64 design matrix is ~38 MB for N = 48, K = 6.
_BAND_PIXELS = 16384


def flag_names(flags: int) -> list[str]:
    """The reason names set in one ``flags`` value."""
    return [name for name, bit in FLAG_BITS.items() if int(flags) >> bit & 1]


# ------------------------------------------------------------------------------------------------


def _full_range(dtype, options: FitOptions) -> float:
    if options.full_range is not None:
        return float(options.full_range)
    if np.issubdtype(dtype, np.integer):
        return float(np.iinfo(dtype).max)
    return 1.0


def _check_inputs(stack, lights):
    stack = np.asarray(stack)
    if stack.ndim != 4 or stack.shape[-1] not in (1, 3):
        raise FitError(f"stack must have shape (light, row, col, channel) with 1 or 3 channels; got {stack.shape}")
    if not (np.issubdtype(stack.dtype, np.integer) or np.issubdtype(stack.dtype, np.floating)):
        raise FitError(f"stack dtype {stack.dtype} is not numeric")
    N, R, C, _ = stack.shape
    lights = np.asarray(lights, dtype=np.float64)
    if lights.shape == (N, 3):
        pass
    elif lights.shape == (N, R, C, 3):
        pass
    else:
        raise FitError(
            f"lights of shape {lights.shape} do not match the stack {stack.shape}: "
            f"give ({N}, 3) directions or ({N}, {R}, {C}, 3) per-pixel directions"
        )
    if not np.all(np.isfinite(lights)):
        raise FitError("lights contain NaN or Inf; check the .lp file")
    norm = np.linalg.norm(lights, axis=-1)
    if np.any(norm < 1e-9):
        raise FitError("a light direction has zero length; check the .lp file")
    lights = lights / norm[..., None]
    return stack, lights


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


def _channel_stats(raw: np.ndarray, dt):
    """Mean channel, max channel and finiteness of (N, P, C) samples, without a float copy of
    the whole stack; NaN/Inf samples get m = 0 and are reported in ``finite``."""
    ch = raw.shape[-1]
    if np.issubdtype(raw.dtype, np.integer):
        finite = np.ones(raw.shape[:2], dtype=bool)
        if ch == 1:
            c0 = raw[..., 0]
            return c0.astype(dt), c0, finite
        m = raw[..., 0].astype(dt)
        mx = raw[..., 0].copy()
        for c in range(1, ch):
            m += raw[..., c]
            np.maximum(mx, raw[..., c], out=mx)
        m /= dt(ch)
        return m, mx, finite
    finite = np.all(np.isfinite(raw), axis=-1)
    clean = raw if finite.all() else np.where(finite[..., None], raw, 0)
    m = clean[..., 0].astype(dt)
    mx = clean[..., 0].copy()
    for c in range(1, ch):
        m += clean[..., c]
        np.maximum(mx, clean[..., c], out=mx)
    m /= dt(ch)
    return m, mx, finite


@functools.lru_cache(maxsize=8)
def _srgb_lut(n: int, full: float, dt) -> np.ndarray:
    """``srgb_to_linear(i / full)`` for every integer ``i < n`` (read-only)."""
    lut = srgb_to_linear(np.arange(n, dtype=np.float64) / full).astype(dt)
    lut.flags.writeable = False
    return lut


def _linear_mean(raw: np.ndarray, full: float, dt) -> np.ndarray:
    """Mean over the last (channel) axis of the sRGB-decoded values / full; a lookup table for
    8/16-bit integers."""
    if raw.dtype.kind == "u" and raw.dtype.itemsize <= 2:
        lin = _srgb_lut(int(np.iinfo(raw.dtype).max) + 1, float(full), dt)[raw]  # contiguous gather
        out = lin[..., 0].copy()
        for c in range(1, raw.shape[-1]):
            out += lin[..., c]
        out /= dt(raw.shape[-1])
        return out
    v = np.where(np.isfinite(raw), raw, 0).astype(dt) / dt(full)
    return srgb_to_linear(v).mean(axis=-1)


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
    m, _, fin = _channel_stats(s.reshape(N, R * C, ch), dt)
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
    return _fit_checked(stack, lights, scale=scale, opts=opts)


def _fit_checked(stack: np.ndarray, lights: np.ndarray, *, scale: float, opts: FitOptions) -> dict[str, np.ndarray]:
    """:func:`fit_block` on checked inputs (unit ``lights``, a known basis, enough lights)."""
    N, R, C, ch = stack.shape
    P = R * C
    if P > _BAND_PIXELS and R > 1 and not _fused_takes(stack.dtype, lights, opts, N):
        # the numpy path fits bands of rows to bound its temporaries (every pixel's result is
        # independent of the others, so this changes nothing but the rounding of shared
        # factorisations); the fused kernel has none and takes the block whole
        step = max(1, _BAND_PIXELS // C)
        parts = [
            _fit_checked(stack[:, r : r + step], lights if lights.ndim == 2 else lights[:, r : r + step],
                         scale=scale, opts=opts)
            for r in range(0, R, step)
        ]
        return {k: np.concatenate([q[k] for q in parts], axis=-2) for k in parts[0]}
    if lights.ndim == 4:
        lights = np.ascontiguousarray(lights.reshape(N, P, 3).transpose(1, 0, 2))
    layers, flags = _fit_pixels(stack.reshape(N, P, ch), lights, scale=scale, opts=opts,
                                full=_full_range(stack.dtype, opts))
    out = {}
    for k, v in layers.items():
        out[k] = v.reshape((-1, R, C) if v.ndim == 2 else (R, C))
    bad = np.zeros((R, C), dtype=bool)
    for k, v in out.items():
        v = v.astype(np.float32, copy=False)
        if not np.isfinite(v.sum(dtype=np.float64)):  # a NaN or Inf makes the float64 sum non-finite
            nf = ~np.isfinite(v)
            bad |= nf if v.ndim == 2 else np.any(nf, axis=0)
            v = np.where(nf, 0.0, v).astype(np.float32)
        out[k] = v
    flags = flags.reshape(R, C)
    if np.any(bad):
        flags[bad] |= np.uint16(1 << FLAG_BITS["nonfinite_output"])
        n = out["normals"]
        n[:, bad] = np.array([0, 0, 1], np.float32)[:, None]
    out["flags"] = flags
    return out


def _fit_block_learned(stack, lights, *, scale, opts: FitOptions, model) -> dict[str, np.ndarray]:
    """:func:`fit_block` for a learnt basis: G2/G3, MV, normals and flags from the PTM fit, the colour
    and the coefficients projected on ``model`` (on the finite, non-shadowed samples, clipped
    highlights kept: see :func:`pipeline.rbf.sample_mask`), at the block's own lights (a basis
    learnt on nodes, per-pixel lights: :func:`pipeline.rbf_nodes.project_block`); pixels fitted on
    every finite sample are flagged ``basis_fallback``."""
    from pipeline import rbf, rbf_nodes  # lazy: pipeline.rbf, loaded when _fit_block_learned() runs, not at every command's start

    if model is None:
        raise FitError(f"basis {opts.basis!r} is learnt from the whole capture: give fit_block its model "
                       "(pipeline.fit.learn_model on a sample of the pixels), or use fit_stack")
    layers = fit_block(stack, lights, scale=scale, options=opts.replace(basis="ptm"))
    N, R, C, ch = stack.shape
    full = _full_range(stack.dtype, opts)
    if lights.ndim == 2 and rbf_nodes.same_lights(model, lights):  # learnt on this capture's own lights
        coef, colour, fallback = rbf.project_stack(stack, model, scale=scale, sat_level=opts.saturation_ceiling * full,
                                                   shadow_floor=opts.shadow_floor, min_valid=opts.min_valid, fused=FUSED)
    else:  # a campaign's basis on its nodes, or near lights: projected at this tile's own directions
        raw = np.ascontiguousarray(stack.reshape(N, R * C, ch).transpose(1, 0, 2))
        y, valid, finite = rbf.sample_mask(raw, scale=scale, sat_level=opts.saturation_ceiling * full,
                                           shadow_floor=opts.shadow_floor)
        coef, colour, fallback = rbf_nodes.project_block(y, valid, finite, model, lights, (R, C),
                                                         min_valid=opts.min_valid)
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
    full = _full_range(stack.dtype, options)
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


#: Whether fit_block may use the fused kernel (:mod:`pipeline.fastfit`); tests switch it off
#: to compare with the numpy path.
FUSED = True


def _pixel_major(samples: np.ndarray, idx: np.ndarray | None = None) -> np.ndarray:
    """(N, P, ch) samples (of pixels ``idx``) as a contiguous (P, N, ch) array: every (P, N) array
    of the numpy path is then contiguous along the lights, without transposes."""
    sub = samples if idx is None else samples[:, idx]
    return np.ascontiguousarray(sub.transpose(1, 0, 2))


@functools.lru_cache(maxsize=16)
def _shared_inverses(lights_bytes: bytes, n: int, basis: str, solver: str, cond: Conditioning, dtype: str, ps: bool):
    """The design matrix, its pseudo-inverse (and its report) and the lights' pseudo-inverse of
    shared lights, read-only: made once per set of lights, not once per band of every block."""

    dt = np.dtype(dtype).type
    lights = np.frombuffer(lights_bytes, dtype=np.float64).reshape(n, 3)
    b = get_basis(basis)
    A = design_matrix(lights, b, dtype=dt)
    X, sinfo = pseudo_inverse(A, solver=solver, conditioning=cond, constant=b.constant, dtype=dt)
    Xps = (pseudo_inverse(lights.astype(dt), solver=solver, conditioning=cond, constant=None, dtype=dt)[0]
           if ps else np.zeros((3, n), dt))
    for a in (A, X, Xps):
        a.flags.writeable = False
    return A, X, sinfo, Xps


def _fit_pixels(samples, lights, *, scale, opts: FitOptions, full: float):
    """Every layer of ``samples`` (N, P, ch); ``lights`` (N, 3) or (P, N, 3).

    The fused kernel takes the pixels it can (see :mod:`pipeline.fastfit`), the numpy path the
    rest. Returns (layers: dict of (K, P) / (P,) arrays, flags (P,) uint16).
    """
    N, P, ch = samples.shape
    raw = samples
    if P == 0 or not _fused_takes(raw.dtype, lights, opts, N):
        return _fit_pixels_numpy(_pixel_major(raw), lights, scale=scale, opts=opts, full=full)
    from pipeline import fastfit  # lazy: pipeline.fastfit, loaded when _fit_pixels() runs

    dt = opts.float_dtype
    cond = opts.conditioning
    ps = opts.normals == "ps"
    A, X, sinfo, Xps = _shared_inverses(lights.tobytes(), N, opts.basis, opts.solver, cond, np.dtype(dt).name, ps)
    lut = _srgb_lut(int(np.iinfo(raw.dtype).max) + 1, float(full), dt) if ps and opts.encoding == "srgb" else None
    if opts.thresholds is not None:
        glossy_all = opts.gloss_classes is None
    else:
        glossy_all = opts.gloss_classes is None or 0 in opts.gloss_classes
    fast = fastfit.fused_fit(
        raw, scale=scale, sat_level=opts.saturation_ceiling * full, shadow_floor=opts.shadow_floor, X=X, A=A,
        lut=lut, Xps=Xps, lights=lights, do_ps=ps, gamma=opts.gamma, gloss_detect=opts.gloss_detect,
        glossy_all=glossy_all, thresholds=opts.thresholds, gloss_classes=opts.gloss_classes,
        n_classes=opts.n_classes, ps_refit=cond.tikhonov == 0,  # plain least squares: no ridge
    )
    todo = fast.pop("todo")
    ps_todo = fast.pop("ps_todo")
    fast.pop("refitted")
    nfb = fast.pop("normal_fallback")
    layers = {k: v.astype(dt, copy=False) for k, v in fast.items()}
    if not ps:
        nrm, nfb = ptm_normals(np.ascontiguousarray(layers["coefficients"].T))
        layers["normals"] = np.ascontiguousarray(nrm.T)
    else:  # every sample valid, some in attached shadow: the numpy path's normals
        for idx in _bands(np.flatnonzero(ps_todo)):
            sub = _pixel_major(raw, idx)
            L = _channel_stats(sub, dt)[0] / dt(scale)
            nrm, nfb[idx] = _ps_fit(sub, L, lights, None, opts=opts, full=full, dt=dt)
            layers["normals"][:, idx] = nrm.T
    flags = np.zeros(P, dtype=np.uint16)
    if sinfo["rank_deficient"]:
        flags |= np.uint16(1 << FLAG_BITS["rank_deficient"])
    if sinfo["lambda"] > 0:
        flags |= np.uint16(1 << FLAG_BITS["regularised"])
    flags[nfb] |= np.uint16(1 << FLAG_BITS["normal_fallback"])
    for idx in _bands(np.flatnonzero(todo)):
        rest, rest_flags = _fit_pixels_numpy(_pixel_major(raw, idx), lights, scale=scale, opts=opts, full=full)
        for k, v in rest.items():
            layers[k][..., idx] = v
        flags[idx] = rest_flags
    return layers, flags


def _fused_takes(dtype: np.dtype, lights: np.ndarray, opts: FitOptions, n_lights: int) -> bool:
    """Whether the fused kernel fits samples of ``dtype`` with these lights and options (shared
    directions, a solver with a shared pseudo-inverse, 8/16-bit integers, enough lights)."""
    K = get_basis(opts.basis).size
    min_valid = K if opts.min_valid is None else int(opts.min_valid)
    if not (FUSED and lights.ndim == 2 and opts.solver != "lts" and dtype.kind == "u" and dtype.itemsize <= 2
            and n_lights >= max(min_valid, K)):
        return False
    from pipeline import fastfit  # lazy: pipeline.fastfit, loaded when _fused_takes() runs

    return fastfit.available()


def _bands(idx: np.ndarray) -> list[np.ndarray]:
    """``idx`` in runs of at most :data:`_BAND_PIXELS`: the numpy path's temporaries stay bounded."""
    return [idx[i : i + _BAND_PIXELS] for i in range(0, idx.size, _BAND_PIXELS)]


def _ps_fit(raw, L, lights, valid, *, opts: FitOptions, full: float, dt):
    """Photometric-stereo normals and fallbacks of pixel-major samples ``raw`` (P, N, ch) with
    luminances ``L`` (P, N): fitted to the mean of the sRGB-decoded channels for sRGB input, to
    ``L`` for linear input; ``valid`` (P, N) or None (every sample)."""
    lin = _linear_mean(raw, full, dt) if opts.encoding == "srgb" else L
    nrm, _, nfb = ps_normals(lin, lights.astype(dt), valid=valid, solver=opts.solver, conditioning=opts.conditioning,
                             lts=opts.lts, dtype=dt)
    return nrm, nfb


def _fit_pixels_numpy(raw, lights, *, scale, opts: FitOptions, full: float):
    """The numpy path of :func:`_fit_pixels`: masks, solvers and fallbacks for every pixel."""
    P, N, ch = raw.shape
    K = get_basis(opts.basis).size
    basis = get_basis(opts.basis)
    dt = opts.float_dtype
    cond = opts.conditioning
    L, mx, fin = _channel_stats(raw, dt)  # (P, N) each
    L /= dt(scale)
    sat = mx >= opts.saturation_ceiling * full
    del mx
    sat &= fin
    shadow = (L < dt(opts.shadow_floor)) & fin
    valid = fin & ~sat & ~shadow
    nvalid = valid.sum(axis=1)
    min_valid = K if opts.min_valid is None else int(opts.min_valid)
    few = nvalid < max(min_valid, K)
    wfit = np.where(few[:, None], fin, valid)
    few_finite = wfit.sum(axis=1) < K  # not even K finite samples: all samples, zeros in
    wfit[few_finite] = True

    flags = np.zeros(P, dtype=np.uint16)

    def setbit(mask, name):
        flags[mask] |= np.uint16(1 << FLAG_BITS[name])

    setbit(few, "few_valid")
    setbit(~np.any(fin & (L > 0), axis=1), "black")
    setbit(np.all(sat | ~fin, axis=1) & np.any(sat, axis=1), "saturated")
    setbit(~np.all(fin, axis=1), "missing_samples")

    # design matrix: shared (N, K) or per pixel (P, N, K)
    if lights.ndim == 2:
        A = design_matrix(lights, basis, dtype=dt)
    else:
        A = design_matrix(lights.transpose(1, 0, 2), basis, dtype=dt).transpose(1, 0, 2)
    Lpp = lights

    res = solve(A, L, weights=wfit, solver=opts.solver, conditioning=cond, constant=basis.constant,
                dtype=dt, lts=opts.lts)
    coef = res.coef
    setbit(res.rank_deficient, "rank_deficient")
    setbit(res.regularised, "regularised")
    setbit(res.not_converged, "lts_not_converged")

    resid = predict(A, coef)
    resid -= L
    gw = fin & ~shadow
    gw = np.where(few[:, None], fin, gw)
    g2, g3 = gloss(resid, gw)
    mean, var = mean_variance(L, fin)

    # colour: pixels of a glossy class (by class when thresholds are known) where gloss is
    # detected use the gamma rule. Detected: the brightest finite sample (saturated ones too:
    # a clipped highlight is still a highlight) lies more than gloss_detect * L above the matte
    # fit. The colour itself comes from unsaturated samples only.
    if opts.thresholds is not None:
        cls = cuts.classify(mean, opts.thresholds)
        glossy = np.ones(P, dtype=bool) if opts.gloss_classes is None else np.isin(cls, opts.gloss_classes)
    else:
        glossy = np.full(P, opts.gloss_classes is None or 0 in opts.gloss_classes)
    csrc = fin & ~sat
    imax = np.argmax(np.where(fin, L, -np.inf), axis=1)
    rows = np.arange(P)
    glossy &= -resid[rows, imax] > dt(opts.gloss_detect) * L[rows, imax]
    rgb, cfb = pixel_colour(raw, L, valid=csrc, glossy=glossy, gamma=opts.gamma, dtype=dt)
    setbit(cfb, "colour_fallback")

    # normals
    if opts.normals == "ps":
        # a black sample (L = 0) is in attached or cast shadow: no Lambertian information
        nrm, nfb = _ps_fit(raw, L, Lpp, valid & (L > 0), opts=opts, full=full, dt=dt)
    else:
        nrm, nfb = ptm_normals(coef)
    setbit(nfb, "normal_fallback")

    layers = {
        "coefficients": np.ascontiguousarray(coef.T),
        "rgb": rgb,
        "g2": g2,
        "g3": g3,
        "mean": mean,
        "variance": var,
        "normals": np.ascontiguousarray(nrm.T),
    }
    return layers, flags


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
