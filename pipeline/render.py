"""Relighting a fit result: plain RTI (PTM) and enhanced RTI (thesis §4.6, eq. 4.8).

.. math::

    [R, G, B](u, v) = \\{ k_a L_a + f_{matte}(\\mathbf{S})\\,[\\,k_d (\\mathbf{N}\\cdot\\mathbf{S})
                      + G(u, v)\\, k_s F_s(\\mathbf{S}, \\mathbf{V})\\,] \\}\\,[R, G, B](u, v)

with ``f_matte`` the basis (PTM) luminance at the light ``S``, ``N`` the result's normal, ``V = (0, 0, 1)``
the viewer, and the specular function Phong (eq. 2.31) ``Fs = [(2 N (N.S) - S) . V]^alpha`` (zero where
the bracket is not positive) or Blinn (eq. 2.32) ``Fs = [N . (S + V) / |S + V|]^alpha``. The ``ptm``
mode is the plain RTI rendering ``f_matte(S) [R, G, B]`` (eq. 2.33).

Equation 4.8 is implemented as the thesis writes it, including the product ``f_matte kd (N.S)``:
``f_matte`` already holds the surface's cosine, so at ``kd = 1`` the eRTI diffuse term is darker than the
PTM; the thesis's best ``kd`` (1.05 to 1.25, §5.3) compensates for it.

Gloss is used normalised: ``G = g / gloss_scale``. The thesis displays and stores G with 0 at 0 and 1 at
the largest value of the image (§4.3, figs. 4.7, 4.8); pass that largest value (of the whole result, not
of a block) as ``gloss_scale`` so ``ks`` has the thesis's range (0.65 to 0.9). ``gloss_classes`` restricts
gloss to the material classes chosen (§4.4).

A learnt basis (``rbf``, :mod:`pipeline.rbf`) is evaluated with the result's model and gives an RGB
``f_matte(S) [R, G, B]`` directly (its coefficients hold the colour): the ``ptm`` mode is that
rendering and eq. 4.8 multiplies it by the same bracket.

Values are in units of the luminance scale: multiply by the result's ``luminance_scale`` for the
input's units. Negative values (a PTM extrapolated below zero) are set to 0: a photo has no negative light.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from pipeline.bases import design_matrix, get_basis
from pipeline.errors import ParameterError

__all__ = ["RenderParams", "ShadingTerms", "shading_terms", "compose", "relight", "light_vector", "luminance_line"]

MODES = ("ptm", "erti")
GLOSS = ("g2", "g3", "none")
SPECULAR = ("phong", "blinn")


@dataclass(frozen=True)
class RenderParams:
    """Parameters of a rendering (eq. 4.8).

    Attributes
    ----------
    mode : {"erti", "ptm"}
        ``erti``: eq. 4.8; ``ptm``: plain RTI ``f_matte * RGB`` (kd, ks, ka, alpha unused).
    kd, ks, ka : float
        Diffuse, specular and ambient coefficients (>= 0). Defaults: kd 1, ks 0.65 (the thesis's
        best on the mosaic, table 5.2 range 0.65-0.9), ka 0.
    ambient : float
        Ambient luminance ``L_a`` (units of the luminance scale), used as ``ka * ambient``.
    alpha : float
        Shininess exponent (> 0); the thesis's best is 75 (range 75-100).
    gloss : {"g2", "g3", "none"}
        Gloss layer used for ``G``; ``none`` renders no specular term.
    specular : {"phong", "blinn"}
        Specular function ``Fs``: Phong (eq. 2.31) or Blinn (eq. 2.32).
    gloss_scale : float
        ``G = gloss_layer / gloss_scale`` (> 0); use the layer's largest value over the whole result.
    gloss_classes : tuple of int or None
        Material classes that get gloss (None: every pixel); needs the ``classes`` layer.
    basis : str
        Basis of the coefficients (the result's ``basis`` attr), evaluated by :mod:`pipeline.bases`.
    """

    mode: str = "erti"
    kd: float = 1.0
    ks: float = 0.65
    ka: float = 0.0
    ambient: float = 1.0
    alpha: float = 75.0
    gloss: str = "g2"
    specular: str = "phong"
    gloss_scale: float = 1.0
    gloss_classes: tuple[int, ...] | None = None
    basis: str = "ptm"

    def __post_init__(self):
        for name, choices in (("mode", MODES), ("gloss", GLOSS), ("specular", SPECULAR)):
            value = getattr(self, name)
            if value not in choices:
                raise ParameterError(f"{name}={value!r} is not valid; use one of {', '.join(choices)}")
        for name in ("kd", "ks", "ka", "ambient"):
            value = float(getattr(self, name))
            if not np.isfinite(value) or value < 0:
                raise ParameterError(f"{name}={getattr(self, name)!r} must be a finite number >= 0")
        for name in ("alpha", "gloss_scale"):
            value = float(getattr(self, name))
            if not np.isfinite(value) or value <= 0:
                raise ParameterError(f"{name}={getattr(self, name)!r} must be a finite number > 0")
        if self.gloss_classes is not None:
            object.__setattr__(self, "gloss_classes", tuple(int(c) for c in self.gloss_classes))


class ShadingTerms(NamedTuple):
    """The light-dependent factors of eq. 4.8 for one light, per pixel.

    Attributes
    ----------
    matte : (row, col) or (channel, row, col) ndarray
        ``max(f_matte(S), 0)``, the basis luminance at the light; per channel (already coloured)
        for a learnt RGB basis.
    cosine : (row, col) ndarray
        ``max(N . S, 0)``.
    specular : (row, col) ndarray
        ``Fs(S, V)`` in [0, 1] (zero where the light is behind the surface).
    """

    matte: np.ndarray
    cosine: np.ndarray
    specular: np.ndarray


def light_vector(light, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Validate and normalise a light direction.

    Parameters
    ----------
    light : (3,) or (row, col, 3) array_like
        ``(lu, lv, lw)``, x right, y up, z towards the camera; normalised here.
    shape : (row, col), optional
        The block's shape a per-pixel light must have.

    Returns
    -------
    (3,) or (row, col, 3) ndarray of float64, unit length.
    """
    s = np.asarray(light, dtype=np.float64)
    if s.shape != (3,) and not (s.ndim == 3 and s.shape[-1] == 3):
        raise ParameterError(f"light: expected (lu, lv, lw) or a (row, col, 3) array, got shape {s.shape}")
    if s.ndim == 3 and shape is not None and s.shape[:2] != tuple(shape):
        raise ParameterError(f"light: per-pixel light of shape {s.shape[:2]} does not match the block {tuple(shape)}")
    if not np.all(np.isfinite(s)):
        raise ParameterError("light: contains NaN or Inf; give finite (lu, lv, lw)")
    norm = np.linalg.norm(s, axis=-1, keepdims=True)
    if np.any(norm < 1e-12):
        raise ParameterError("light: (lu, lv, lw) has zero length; give a direction towards the light")
    return s / norm


def _unit_normals(normals: np.ndarray) -> np.ndarray:
    n = np.asarray(normals, dtype=np.float64)
    norm = np.sqrt(np.sum(n * n, axis=0, keepdims=True))
    # a zero normal (an unfitted pixel) faces the camera: (0, 0, 1)
    safe = np.where(norm > 1e-12, norm, 1.0)
    n = n / safe
    n[2] = np.where(norm[0] > 1e-12, n[2], 1.0)
    return n


def shading_terms(
    layers: Mapping[str, np.ndarray],
    light,
    *,
    basis: str = "ptm",
    alpha: float = 75.0,
    specular: str = "phong",
    need_normals: bool = True,
    model=None,
    coloured: bool = True,
) -> ShadingTerms:
    """The per-pixel factors of eq. 4.8 for one light (the part shared by all kd, ks, ka).

    Parameters
    ----------
    layers : mapping
        ``coefficients`` (K, row, col); ``normals`` (3, row, col) unless ``need_normals`` is False.
    light : (3,) or (row, col, 3) array_like
        Light direction (normalised here); per pixel for near lights.
    basis : str
        Basis of the coefficients.
    alpha : float
        Shininess exponent.
    specular : {"phong", "blinn"}
    need_normals : bool
        False for the plain PTM rendering: ``cosine`` and ``specular`` are then zeros.
    model : pipeline.rbf.RBFModel, optional
        The result's learnt basis (its ``basis_model`` attr); needed when ``basis`` is learnt.
    coloured : bool
        For a learnt basis: ``matte`` multiplied by ``layers['rgb']`` (f_matte [R, G, B], the
        default), or not (per-channel f_matte, to be multiplied by the colour later, as for a
        closed-form basis).

    Returns
    -------
    ShadingTerms
        float64 arrays of shape (row, col).
    """
    coef = np.asarray(layers["coefficients"])
    if coef.ndim != 3:
        raise ParameterError(f"coefficients: expected (K, row, col), got shape {coef.shape}")
    rows, cols = coef.shape[1:]
    s = light_vector(light, (rows, cols))
    if get_basis(basis).learned:
        matte = _learned_matte(coef, s, basis, model, layers.get("rgb") if coloured else None)
        return _shading(layers, s, matte, rows, cols, alpha=alpha, specular=specular, need_normals=need_normals)
    a = design_matrix(s[np.newaxis], basis)[0]  # (K,) or (row, col, K)
    if a.shape[-1] != coef.shape[0]:
        raise ParameterError(
            f"coefficients: {coef.shape[0]} planes but basis {basis!r} has {a.shape[-1]} terms; "
            "give the result's basis"
        )
    if a.ndim == 1:
        matte = np.tensordot(a, coef.astype(np.float64, copy=False), axes=(0, 0))
    else:
        matte = np.einsum("rck,krc->rc", a, coef.astype(np.float64, copy=False))
    matte = np.maximum(matte, 0.0)
    return _shading(layers, s, matte, rows, cols, alpha=alpha, specular=specular, need_normals=need_normals)


def _learned_matte(coef, s, basis: str, model, rgb) -> np.ndarray:
    from pipeline.rbf import render_rbf  # lazy: pipeline.rbf, loaded when _learned_matte() runs, not at every command's start

    if model is None:
        raise ParameterError(f"basis {basis!r} is learnt from the capture: relighting needs the result's "
                             "basis_model attr (fit the capture again with this tessera)")
    if coef.shape[0] != model.planes:
        raise ParameterError(f"coefficients: {coef.shape[0]} planes but the {basis!r} model has {model.planes}")
    return render_rbf(coef, model, s, rgb)


def _shading(layers, s, matte, rows, cols, *, alpha, specular, need_normals) -> ShadingTerms:
    """The cosine and specular factors of eq. 4.8 next to ``matte``."""
    if not need_normals:
        zeros = np.zeros((rows, cols))
        return ShadingTerms(matte, zeros, zeros)
    if "normals" not in layers:
        raise ParameterError("layers: the eRTI rendering needs the 'normals' layer")
    n = _unit_normals(layers["normals"])
    if n.shape != (3, rows, cols):
        raise ParameterError(f"normals: expected shape {(3, rows, cols)}, got {n.shape}")
    sv = s[:, None, None] if s.ndim == 1 else np.moveaxis(s, -1, 0)  # (3, 1, 1) or (3, row, col)
    n_dot_s = np.sum(n * sv, axis=0)
    cosine = np.maximum(n_dot_s, 0.0)
    if specular == "phong":
        # (2 N (N.S) - S) . V with V = (0, 0, 1)
        base = 2.0 * n[2] * n_dot_s - sv[2]
    elif specular == "blinn":
        h = sv + np.array([0.0, 0.0, 1.0])[:, None, None]
        hn = np.sqrt(np.sum(h * h, axis=0))
        base = np.sum(n * h, axis=0) / np.where(hn > 1e-12, hn, 1.0)
        base = np.where(hn > 1e-12, base, 0.0)
    else:
        raise ParameterError(f"specular={specular!r} is not valid; use one of {', '.join(SPECULAR)}")
    base = np.where(n_dot_s > 0.0, np.clip(base, 0.0, 1.0), 0.0)
    spec = base ** float(alpha)
    return ShadingTerms(matte, cosine, spec)


def gloss_layer(layers: Mapping[str, np.ndarray], params: RenderParams) -> np.ndarray | None:
    """The normalised gloss ``G`` of eq. 4.8 for ``params`` ((row, col) float64), or None for no gloss."""
    if params.gloss == "none" or params.mode == "ptm":
        return None
    if params.gloss not in layers:
        raise ParameterError(f"layers: gloss={params.gloss!r} needs the {params.gloss!r} layer")
    g = np.maximum(np.asarray(layers[params.gloss], dtype=np.float64), 0.0) / params.gloss_scale
    if params.gloss_classes is not None:
        if "classes" not in layers:
            raise ParameterError("layers: gloss_classes needs the 'classes' layer")
        g = np.where(np.isin(layers["classes"], params.gloss_classes), g, 0.0)
    return g


def luminance_line(terms: ShadingTerms, params: RenderParams, gloss: np.ndarray | None = None, *,
                   vary: str | None = None) -> tuple[np.ndarray, np.ndarray | float]:
    """The luminance of eq. 4.8 (or ``f_matte`` for ``ptm``) as a line ``a + t b`` in one coefficient.

    Every term of eq. 4.8 is linear in ``kd`` and in ``ks``: with ``vary="kd"`` the luminance at
    ``kd = t`` (the other parameters from ``params``) is ``a + t b``, likewise for ``"ks"``; with
    ``vary=None`` it is ``a`` (``b = 0``). The one place eq. 4.8 is composed: :func:`compose`
    renders with it and the MSE_eRTI sweeps (:mod:`workers.quality.run`) evaluate whole curves from it.

    Parameters
    ----------
    terms : ShadingTerms
        From :func:`shading_terms` (with the alpha and specular function of ``params``).
    params : RenderParams
    gloss : (row, col) ndarray or None
        From :func:`gloss_layer`.
    vary : {None, 'kd', 'ks'}

    Returns
    -------
    (a, b) : (row, col) ndarrays (``b`` may be the scalar 0), >= 0, in units of the luminance scale.
    """
    if vary not in (None, "kd", "ks"):
        raise ParameterError(f"vary={vary!r}: only kd or ks (eq. 4.8 is linear in them)")
    if params.mode == "ptm":
        return terms.matte, 0.0
    diffuse = terms.matte * terms.cosine
    spec = terms.matte * gloss * terms.specular if gloss is not None else np.zeros_like(diffuse)
    ambient = params.ka * params.ambient
    if vary == "kd":
        return ambient + params.ks * spec, diffuse
    if vary == "ks":
        return ambient + params.kd * diffuse, spec
    return ambient + params.kd * diffuse + params.ks * spec, 0.0


def compose(
    terms: ShadingTerms,
    rgb: np.ndarray,
    params: RenderParams,
    gloss: np.ndarray | None = None,
) -> np.ndarray:
    """Combine shading terms, colour and gloss into the rendering (eq. 4.8, or ``f_matte RGB``).

    Parameters
    ----------
    terms : ShadingTerms
        From :func:`shading_terms` (with the alpha and specular function of ``params``).
    rgb : (3, row, col) array_like
    params : RenderParams
    gloss : (row, col) ndarray or None
        From :func:`gloss_layer`.

    Returns
    -------
    (3, row, col) ndarray of float64, >= 0, in units of the luminance scale.
    """
    rgb = np.asarray(rgb, dtype=np.float64)
    lum, _ = luminance_line(terms, params, gloss)
    if terms.matte.ndim == 3:  # a learnt RGB basis: f_matte [R, G, B] already; the ambient term takes the colour
        if params.mode == "ptm":
            return np.maximum(lum, 0.0)
        ambient = params.ka * params.ambient
        return np.maximum(lum - ambient + ambient * rgb, 0.0)
    return np.maximum(lum[np.newaxis] * rgb, 0.0)


def relight(layers: Mapping[str, np.ndarray], light, params: RenderParams | None = None, *,
            model=None) -> np.ndarray:
    """Render a block of a result under one light (eq. 4.8, or the plain PTM).

    Parameters
    ----------
    layers : mapping of str to ndarray
        Channel-first layers of one block (any block): ``coefficients`` (K, row, col), ``rgb``
        (3, row, col), and for ``erti`` also ``normals`` (3, row, col), the gloss layer (``g2`` or
        ``g3``, (row, col)) and, with ``gloss_classes``, ``classes`` (row, col).
    light : (3,) or (row, col, 3) array_like
        Light direction ``(lu, lv, lw)`` (normalised here); per pixel for near lights.
    params : RenderParams, optional
        Defaults to ``RenderParams()``.
    model : pipeline.rbf.RBFModel, optional
        The learnt basis of a result whose basis is learnt (``rbf``).

    Returns
    -------
    (3, row, col) ndarray of float32
        The rendering in units of the luminance scale (multiply by ``luminance_scale`` for the
        input's units), >= 0, finite.

    Examples
    --------
    >>> out = relight(layers, (0.3, 0.2, 0.93), RenderParams(mode="ptm"))  # doctest: +SKIP
    """
    params = RenderParams() if params is None else params
    for name in ("coefficients", "rgb"):
        if name not in layers:
            raise ParameterError(f"layers: relighting needs the {name!r} layer")
    rgb = np.asarray(layers["rgb"])
    coef_shape = np.shape(layers["coefficients"])
    if rgb.shape != (3, *coef_shape[1:]):
        raise ParameterError(f"rgb: expected shape {(3, *coef_shape[1:])}, got {rgb.shape}")
    erti = params.mode == "erti"
    terms = shading_terms(layers, light, basis=params.basis, alpha=params.alpha,
                          specular=params.specular, need_normals=erti, model=model)
    if terms.matte.ndim == 3 and terms.matte.shape[0] != 3:  # a grey capture's model: one channel
        terms = terms._replace(matte=np.broadcast_to(terms.matte, (3,) + terms.matte.shape[1:]))
    out = compose(terms, rgb, params, gloss_layer(layers, params))
    return out.astype(np.float32)
