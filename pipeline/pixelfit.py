"""The per-pixel arithmetic of :func:`pipeline.fit.fit_block`: a block's samples in, its layers and
``flags`` out.

A block is fitted as ``(light, pixel, channel)`` samples: in bands of rows where the numpy path
would make large temporaries, each band's pixels through the fused kernel
(:mod:`pipeline.fastfit`) where it takes them and through the numpy path otherwise (its masks,
solvers and fallbacks are the rules :mod:`pipeline.fit` states). The inputs are checked by
:mod:`pipeline.fit`; nothing here raises on a user's input.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np

from pipeline import cuts
from pipeline.bases import design_matrix, get_basis
from pipeline.gloss import gloss, mean_variance
from pipeline.luminance import pixel_colour, srgb_to_linear
from pipeline.normals import ps_normals, ptm_normals
from pipeline.options import FitOptions
from pipeline.solvers import Conditioning, predict, pseudo_inverse, solve

__all__ = ["FLAG_BITS", "FUSED", "channel_stats", "dtype_full_range", "fit_checked_block"]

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

#: Whether fit_block may use the fused kernels (:mod:`pipeline.fastfit`, and the learnt basis's
#: :mod:`pipeline.fastproject`); tests switch it off to compare with the numpy path.
FUSED = True

#: Pixels per band: the numpy path fits larger blocks band by band (rows), so that its
#: (pixel, light) temporaries stay a few MB (cache-sized, below malloc's mmap threshold) instead of
#: ~100 MB each for a 512 x 512 block, page-faulted in afresh for every block. With per-pixel
#: lights a band's (band, N, K) float64 design matrix is ~38 MB for N = 48, K = 6.
_BAND_PIXELS = 16384


def _bit(name: str) -> np.uint16:
    return np.uint16(1 << FLAG_BITS[name])


def dtype_full_range(dtype, options: FitOptions) -> float:
    """The samples' full range: the options' ``full_range``, else the integer dtype's maximum, else 1."""
    if options.full_range is not None:
        return float(options.full_range)
    if np.issubdtype(dtype, np.integer):
        return float(np.iinfo(dtype).max)
    return 1.0


def channel_stats(raw: np.ndarray, dt):
    """Mean channel, max channel and finiteness of (N, P, C) samples, without a float copy of
    the whole stack; NaN/Inf samples get m = 0 and are reported in ``finite``."""
    ch = raw.shape[-1]
    if np.issubdtype(raw.dtype, np.integer):
        finite = np.ones(raw.shape[:2], dtype=bool)
        if ch == 1:
            c0 = raw[..., 0]
            return c0.astype(dt), c0, finite
        clean = raw
    else:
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


def fit_checked_block(stack: np.ndarray, lights: np.ndarray, *, scale: float,
                      opts: FitOptions) -> dict[str, np.ndarray]:
    """:func:`pipeline.fit.fit_block` on checked inputs (unit ``lights``, a known basis, enough
    lights): the layers (row, col) / (planes, row, col) float32, ``flags`` (row, col) uint16."""
    N, R, C, ch = stack.shape
    P = R * C
    if lights.ndim == 4 and FUSED and P > 0:
        from pipeline import fastnear  # lazy: per-pixel (near) lights only

        if fastnear.takes(opts, N):
            layers, flags = _fit_near_block(fastnear, stack, lights, scale=scale, opts=opts,
                                            full=dtype_full_range(stack.dtype, opts))
            out = {k: v.reshape((-1, R, C) if v.ndim == 2 else (R, C)) for k, v in layers.items()}
            return _finite_layers(out, flags.reshape(R, C))
    if P > _BAND_PIXELS and R > 1 and not _fused_takes(stack.dtype, lights, opts, N):
        # the numpy path fits bands of rows to bound its temporaries (every pixel's result is
        # independent of the others, so this changes nothing but the rounding of shared
        # factorisations); the fused kernel has none and takes the block whole
        step = max(1, _BAND_PIXELS // C)
        parts = [
            fit_checked_block(stack[:, r : r + step], lights if lights.ndim == 2 else lights[:, r : r + step],
                              scale=scale, opts=opts)
            for r in range(0, R, step)
        ]
        return {k: np.concatenate([q[k] for q in parts], axis=-2) for k in parts[0]}
    if lights.ndim == 4:
        lights = np.ascontiguousarray(lights.reshape(N, P, 3).transpose(1, 0, 2))
    layers, flags = _fit_pixels(stack.reshape(N, P, ch), lights, scale=scale, opts=opts,
                                full=dtype_full_range(stack.dtype, opts))
    out = {k: v.reshape((-1, R, C) if v.ndim == 2 else (R, C)) for k, v in layers.items()}
    return _finite_layers(out, flags.reshape(R, C))


def _finite_layers(out: dict[str, np.ndarray], flags: np.ndarray) -> dict[str, np.ndarray]:
    """``out`` as float32 with every NaN/Inf replaced by 0 (the normal by +z) and flagged
    ``nonfinite_output``; ``flags`` joins it."""
    R, C = flags.shape
    bad = np.zeros((R, C), dtype=bool)
    for k, v in out.items():
        v = v.astype(np.float32, copy=False)
        if not np.isfinite(v.sum(dtype=np.float64)):  # a NaN or Inf makes the float64 sum non-finite
            nf = ~np.isfinite(v)
            bad |= nf if v.ndim == 2 else np.any(nf, axis=0)
            v = np.where(nf, 0.0, v).astype(np.float32)
        out[k] = v
    if np.any(bad):
        flags[bad] |= _bit("nonfinite_output")
        out["normals"][:, bad] = np.array([0, 0, 1], np.float32)[:, None]
    out["flags"] = flags
    return out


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
            L = channel_stats(sub, dt)[0] / dt(scale)
            nrm, nfb[idx] = _ps_fit(sub, L, lights, None, opts=opts, full=full, dt=dt)
            layers["normals"][:, idx] = nrm.T
    flags = np.zeros(P, dtype=np.uint16)
    if sinfo["rank_deficient"]:
        flags |= _bit("rank_deficient")
    if sinfo["lambda"] > 0:
        flags |= _bit("regularised")
    flags[nfb] |= _bit("normal_fallback")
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


class _Samples(NamedTuple):
    """The luminances and masks of pixel-major samples (each (P, N) but ``few``)."""

    L: np.ndarray  # luminance / scale (0 where not finite)
    fin: np.ndarray  # finite
    sat: np.ndarray  # finite and saturated
    shadow: np.ndarray  # finite and shadowed
    valid: np.ndarray  # finite, neither saturated nor shadowed
    few: np.ndarray  # (P,) fewer than min_valid (at least K) valid samples


def _samples(raw, *, scale, opts: FitOptions, full: float, K: int, dt) -> _Samples:
    L, mx, fin = channel_stats(raw, dt)
    L /= dt(scale)
    sat = mx >= opts.saturation_ceiling * full
    del mx
    sat &= fin
    shadow = (L < dt(opts.shadow_floor)) & fin
    valid = fin & ~sat & ~shadow
    min_valid = K if opts.min_valid is None else int(opts.min_valid)
    few = valid.sum(axis=1) < max(min_valid, K)
    return _Samples(L, fin, sat, shadow, valid, few)


def _set(flags: np.ndarray, mask, name: str) -> None:
    flags[mask] |= _bit(name)


def _sample_flags(s: _Samples) -> np.ndarray:
    """(P,) uint16: the reasons the samples alone give (few valid, black, saturated, missing)."""
    flags = np.zeros(s.fin.shape[0], dtype=np.uint16)
    _set(flags, s.few, "few_valid")
    _set(flags, ~np.any(s.fin & (s.L > 0), axis=1), "black")
    _set(flags, np.all(s.sat | ~s.fin, axis=1) & np.any(s.sat, axis=1), "saturated")
    _set(flags, ~np.all(s.fin, axis=1), "missing_samples")
    return flags


def _matte_fit(s: _Samples, lights, *, opts: FitOptions, K: int, dt):
    """The design matrix (shared (N, K) or per pixel (P, N, K)) and the solver's result on the
    valid samples (on every finite one where too few are valid; on all where fewer than K are
    finite, the others zero)."""
    wfit = np.where(s.few[:, None], s.fin, s.valid)
    wfit[wfit.sum(axis=1) < K] = True
    basis = get_basis(opts.basis)
    if lights.ndim == 2:
        A = design_matrix(lights, basis, dtype=dt)
    else:
        A = design_matrix(lights.transpose(1, 0, 2), basis, dtype=dt).transpose(1, 0, 2)
    res = solve(A, s.L, weights=wfit, solver=opts.solver, conditioning=opts.conditioning,
                constant=basis.constant, dtype=dt, lts=opts.lts)
    return A, res


def _glossy(s: _Samples, mean, resid, *, opts: FitOptions, dt) -> np.ndarray:
    """(P,) bool: the pixels whose colour follows the gamma rule: of a glossy class (by class
    when thresholds are known) where gloss is detected, i.e. where the brightest finite sample
    (saturated ones too: a clipped highlight is still a highlight) lies more than
    ``gloss_detect * L`` above the matte fit."""
    P = mean.shape[0]
    if opts.thresholds is not None:
        cls = cuts.classify(mean, opts.thresholds)
        glossy = np.ones(P, dtype=bool) if opts.gloss_classes is None else np.isin(cls, opts.gloss_classes)
    else:
        glossy = np.full(P, opts.gloss_classes is None or 0 in opts.gloss_classes)
    imax = np.argmax(np.where(s.fin, s.L, -np.inf), axis=1)
    rows = np.arange(P)
    glossy &= -resid[rows, imax] > dt(opts.gloss_detect) * s.L[rows, imax]
    return glossy


def _fit_pixels_numpy(raw, lights, *, scale, opts: FitOptions, full: float):
    """The numpy path of :func:`_fit_pixels`: masks, solvers and fallbacks for every pixel of
    pixel-major samples ``raw`` (P, N, ch)."""
    K = get_basis(opts.basis).size
    dt = opts.float_dtype
    s = _samples(raw, scale=scale, opts=opts, full=full, K=K, dt=dt)
    flags = _sample_flags(s)
    A, res = _matte_fit(s, lights, opts=opts, K=K, dt=dt)
    _set(flags, res.rank_deficient, "rank_deficient")
    _set(flags, res.regularised, "regularised")
    _set(flags, res.not_converged, "lts_not_converged")
    resid = predict(A, res.coef)
    resid -= s.L
    g2, g3 = gloss(resid, np.where(s.few[:, None], s.fin, s.fin & ~s.shadow))
    mean, var = mean_variance(s.L, s.fin)
    # the colour comes from the unsaturated samples only
    glossy = _glossy(s, mean, resid, opts=opts, dt=dt)
    rgb, cfb = pixel_colour(raw, s.L, valid=s.fin & ~s.sat, glossy=glossy, gamma=opts.gamma, dtype=dt)
    _set(flags, cfb, "colour_fallback")
    if opts.normals == "ps":
        # a black sample (L = 0) is in attached or cast shadow: no Lambertian information
        nrm, nfb = _ps_fit(raw, s.L, lights, s.valid & (s.L > 0), opts=opts, full=full, dt=dt)
    else:
        nrm, nfb = ptm_normals(res.coef)
    _set(flags, nfb, "normal_fallback")
    layers = {"coefficients": np.ascontiguousarray(res.coef.T), "rgb": rgb, "g2": g2, "g3": g3, "mean": mean,
              "variance": var, "normals": np.ascontiguousarray(nrm.T)}
    return layers, flags


def _fit_near_block(fastnear, stack: np.ndarray, lights: np.ndarray, *, scale: float, opts, full: float):
    """Every layer of a block with per-pixel lights: the kernel's pixels, the rest by the numpy
    path (``fastnear``: the module :mod:`pipeline.fastnear`).

    Parameters
    ----------
    stack : (light, row, col, channel) ndarray
    lights : (light, row, col, 3) ndarray of unit directions
    scale, opts, full : as :func:`fit_checked_block`

    Returns
    -------
    (layers: dict of (planes, P) / (P,) arrays in the working precision, flags (P,) uint16)
    """
    N, R, C, ch = stack.shape
    P = R * C
    raw = stack.reshape(N, P, ch)
    pl = lights.reshape(N, P, 3)
    dt = opts.float_dtype
    fast = fastnear.fit_near_pixels(raw, pl, scale=scale, opts=opts, full=full)
    todo, ps_todo, nfb = fast.pop("todo"), fast.pop("ps_todo"), fast.pop("normal_fallback")
    layers = {k: v.astype(dt) for k, v in fast.items()}
    if opts.normals != "ps":
        nrm, nfb = ptm_normals(np.ascontiguousarray(layers["coefficients"].T))
        layers["normals"] = np.ascontiguousarray(nrm.T)
    flags = np.zeros(P, dtype=np.uint16)
    flags[nfb] |= _bit("normal_fallback")

    def pixel_lights(idx):
        return np.ascontiguousarray(pl[:, idx].transpose(1, 0, 2))

    for idx in _bands(np.flatnonzero(ps_todo)):  # every layer here but the normal
        sub = _pixel_major(raw, idx)
        L = channel_stats(sub, dt)[0] / dt(scale)
        nrm, pfb = _ps_fit(sub, L, pixel_lights(idx), None, opts=opts, full=full, dt=dt)
        layers["normals"][:, idx] = nrm.T
        flags[idx[pfb]] |= _bit("normal_fallback")
    for idx in _bands(np.flatnonzero(todo)):
        rest, rest_flags = _fit_pixels_numpy(_pixel_major(raw, idx), pixel_lights(idx), scale=scale, opts=opts,
                                               full=full)
        for k, v in rest.items():
            layers[k][..., idx] = v
        flags[idx] = rest_flags
    return layers, flags
