"""The learnt basis's projection of a block of integer samples, fused (the fast path of
:func:`pipeline.rbf.project` after :func:`pipeline.rbf.sample_mask`).

A pixel's coefficients are ``c = E (y / rgb - mu)`` (``E`` the model's K orthonormal components
over (light, channel)) where every sample is valid: for a tile of :data:`TILE` pixels, one
(K, N C) x (N C, TILE) matrix product (:func:`pipeline.fastfit.matmul_into`). Only a pixel with a shadowed sample pays for its
own weighted least squares, ``(E diag(w) E^T + ridge) c = E diag(w) r``: its Gram matrix is the
full one less the outer products of its few invalid lights (or the sum over its valid ones when
those are fewer), solved by Cholesky in float64.

The kernel (:func:`_project_kernel`, per tile: each pixel's channel sums (int64 for integer samples: exact) and,
with a shadow floor, its shadow mask; each pixel's colour; the samples divided by it; the product;
the masked pixels' solves) reads the samples as stored, light-major ``(N, P ch)`` (a reshaped view
of the block), and never copies them: nothing larger than a tile's (N C, TILE) float32 values is
made besides the outputs. The rules (masks, the pixel's colour, the fallback to every finite
sample, the ridge) are :func:`pipeline.rbf.sample_mask`'s and :func:`pipeline.rbf.project`'s, in
the same precisions (float32 samples, float64 colour and weighted solves): the results agree to
rounding (tests/pipeline/test_fastproject.py compares both).
"""

from __future__ import annotations

import numpy as np

from pipeline.fastfit import available, cholesky_solve, jit, matmul_into, readonly

__all__ = ["available", "project_samples", "TILE"]

#: pixels projected together: a tile's (N C, TILE) float32 values (48 x 3 x 256 x 4 bytes = 147 kB)
#: stay in L2 and the product with the components is one call.
TILE = 256


@jit
def _solve_masked(Ew, outer, gfull, ridge, R, t, valid, G, b):
    """The weighted least-squares coefficients of pixel ``t`` of the tile (its ``valid`` lights),
    in float64: ``G c = b`` by Cholesky, into ``b``. Returns False when G is not positive definite
    (cannot happen with ``ridge > 0``; the caller then zeroes the pixel)."""
    K = G.shape[0]
    N = valid.shape[0]
    C = Ew.shape[2]
    nbad = 0
    for i in range(N):
        if not valid[i, t]:
            nbad += 1
    use_full = 2 * nbad <= N  # the full Gram matrix less the few invalid lights' outer products
    for k in range(K):
        b[k] = 0.0
        for m in range(K):
            G[k, m] = gfull[k, m] if use_full else 0.0
    for i in range(N):
        if valid[i, t]:
            for c in range(C):
                v = np.float64(R[i * C + c, t])
                for k in range(K):
                    b[k] += Ew[k, i, c] * v
            if not use_full:
                for k in range(K):
                    for m in range(K):
                        G[k, m] += outer[i, k, m]
        elif use_full:
            for k in range(K):
                for m in range(K):
                    G[k, m] -= outer[i, k, m]
    for k in range(K):
        G[k, k] += ridge
    return cholesky_solve(G, b, K, b, 0.0)  # G = L L^T in place, then L y = b, L^T c = y


@jit
def _project_kernel(raw, ch, inv_scale, shadow_floor, need, mu, E, Ew, outer, gfull, ridge, s_valid, s_all, coef, colour,
                    fallback):
    N = raw.shape[0]
    P = raw.shape[1] // ch
    K = E.shape[0]
    T = TILE
    R = np.zeros((N * ch, T), np.float32)
    valid = np.ones((N, T), np.bool_)
    nvalid = np.empty(T, np.int64)
    col = np.empty((ch, T), np.float32)
    ck = np.empty((K, T), np.float32)
    G = np.empty((K, K), np.float64)
    b = np.empty(K, np.float64)
    nch = np.float32(ch)
    masking = shadow_floor > 0
    for p0 in range(0, P, T):
        n = min(T, P - p0)
        nvalid[:] = N
        s_all[:, :] = 0
        # the channel sums and (with a shadow floor) the shadow mask, light by light (the channel
        # loop written out for RGB: the loop over the tile's pixels is then the innermost one)
        for i in range(N):
            row = raw[i, p0 * ch : (p0 + n) * ch]
            if ch == 3:
                for t in range(n):
                    s_all[0, t] += row[3 * t]
                    s_all[1, t] += row[3 * t + 1]
                    s_all[2, t] += row[3 * t + 2]
            else:
                for t in range(n):
                    for c in range(ch):
                        s_all[c, t] += row[t * ch + c]
        if masking:  # the samples in units of the scale (float32, as sample_mask) against the floor
            nvalid[:] = 0
            s_valid[:, :] = 0
            for i in range(N):
                row = raw[i, p0 * ch : (p0 + n) * ch]
                for t in range(n):
                    s = np.float32(0.0)
                    for c in range(ch):
                        s += np.float32(row[t * ch + c]) * inv_scale
                    ok = not (s / nch < shadow_floor)
                    valid[i, t] = ok
                    if ok:
                        nvalid[t] += 1
                        for c in range(ch):
                            s_valid[c, t] += row[t * ch + c]
        # each pixel's colour over the samples it is fitted on (every sample when too few are valid)
        for t in range(n):
            fb = nvalid[t] < need
            fallback[p0 + t] = fb
            m = 0.0
            for c in range(ch):
                m += float(s_all[c, t] if fb or not masking else s_valid[c, t])
            m /= ch
            for c in range(ch):
                v = float(s_all[c, t] if fb or not masking else s_valid[c, t]) / m if m > 0.0 else 1.0
                v = max(v, 0.02)
                colour[c, p0 + t] = v
                col[c, t] = np.float32(v)
            if fb:
                nvalid[t] = N  # fitted on every (finite) sample: the unmasked product
                for i in range(N):
                    valid[i, t] = True
        # the samples in units of the scale divided by the colour, less the mean function (float32,
        # as project)
        for i in range(N):
            row = raw[i, p0 * ch : (p0 + n) * ch]
            if ch == 3:
                j = 3 * i
                m0 = mu[j]
                m1 = mu[j + 1]
                m2 = mu[j + 2]
                for t in range(n):
                    R[j, t] = (np.float32(row[3 * t]) * inv_scale) / col[0, t] - m0
                    R[j + 1, t] = (np.float32(row[3 * t + 1]) * inv_scale) / col[1, t] - m1
                    R[j + 2, t] = (np.float32(row[3 * t + 2]) * inv_scale) / col[2, t] - m2
            else:
                for c in range(ch):
                    j = i * ch + c
                    m_j = mu[j]
                    for t in range(n):
                        R[j, t] = (np.float32(row[t * ch + c]) * inv_scale) / col[c, t] - m_j
        matmul_into(E, R, ck)  # (K, T): every pixel's unmasked coefficients
        for t in range(n):
            p = p0 + t
            if nvalid[t] == N:
                for k in range(K):
                    v = np.float64(ck[k, t])
                    coef[k, p] = v if np.isfinite(v) else 0.0
                continue
            ok = _solve_masked(Ew, outer, gfull, ridge, R, t, valid, G, b)
            for k in range(K):
                coef[k, p] = b[k] if ok and np.isfinite(b[k]) else 0.0
        for j in range(N * ch):  # the last tile's missing pixels stay zeros
            for t in range(n, T):
                R[j, t] = 0.0


def project_samples(raw: np.ndarray, model, *, scale: float, shadow_floor: float, min_valid: int | None = None,
                    ridge: float):
    """The coefficients, colour and fallbacks of a block of 8/16-bit samples on an ``rbf`` model.

    Parameters
    ----------
    raw : (N, P, C) uint8/uint16 (or finite float32) ndarray
        The block's samples, light-major as stored (a reshaped view of the (light, row, col,
        channel) block).
    model : pipeline.rbf.RBFModel
    scale, shadow_floor : float
        As :func:`pipeline.rbf.sample_mask` (saturated samples are kept, as there by default).
    min_valid : int, optional
        As :func:`pipeline.rbf.project`.
    ridge : float
        The masked projection's ridge (:data:`pipeline.rbf._MASKED_RIDGE`).

    Returns
    -------
    As :func:`pipeline.rbf.project`: coefficients (K, P) float64, colour (C, P) float64,
    fallback (P,) bool.
    """
    N, P, C = raw.shape
    K = model.planes
    need = max(3, -(-K // C)) if min_valid is None else int(min_valid)
    Ew = np.ascontiguousarray(model.components, dtype=np.float64)  # (K, N, C)
    outer = np.einsum("kic,lic->ikl", Ew, Ew)
    coef = np.zeros((K, P))
    colour = np.ones((C, P))
    fallback = np.zeros(P, dtype=np.bool_)
    # each channel's sums over a tile's valid samples and over all of them (for a pixel with too few
    # valid): exact in int64 for integer samples, float64 for float32 ones
    acc = np.int64 if raw.dtype.kind in "ui" else np.float64
    s_valid, s_all = np.empty((C, TILE), acc), np.empty((C, TILE), acc)
    if P:
        _project_kernel(
            readonly(raw.reshape(N, P * C), contiguous=False), C, np.float32(1.0 / scale), np.float32(shadow_floor),
            int(need), readonly(model.mean.reshape(-1), np.float32), readonly(Ew.reshape(K, N * C), np.float32),
            readonly(Ew), readonly(outer), readonly(outer.sum(axis=0)), float(ridge), s_valid, s_all, coef, colour,
            fallback)
    return coef, colour, fallback
