"""Reflectance bases: the functions of the light direction a per-pixel fit is made of.

A basis maps light directions ``(lu, lv, lw)`` to the rows of the design matrix ``A``. Adding a
basis is one function plus one :func:`register_basis` call::

    def _my_terms(lu, lv, lw):
        return [lu, lv, lw * lw]

    register_basis(Basis("mine", ("lu", "lv", "lw^2"), _my_terms, constant=None))

The bases shipped:

``ptm``
    Polynomial texture map (eq. 2.34, 4.1): ``lu^2, lv^2, lu lv, lu, lv, 1`` (K = 6).
``drew``
    Drew et al.: ``u, v, w, u^2, u v, 1`` (K = 6), with ``(u, v, w) = (lu, lv, lw)``.
``hsh2``, ``hsh3``
    Hemispherical harmonics of order 2 (bands l = 0, 1: K = 4) and 3 (l = 0..2: K = 9), as
    Gautron et al. [1]_ define them on the upper hemisphere (``cos(theta) = lw``,
    ``phi = atan2(lv, lu)``).
``rbf``
    Learnt from the capture (``learned=True``): Gaussian RBF interpolation of the light samples,
    PCA over the pixels to K = 9 RGB planes (:mod:`pipeline.rbf`). It has no closed form: it is
    evaluated with the result's ``basis_model``, never by :func:`design_matrix`.

References
----------
.. [1] P. Gautron, J. Krivanek, S. Pattanaik, K. Bouatouch, "A novel hemispherical basis for
   accurate and efficient rendering", Eurographics Symposium on Rendering, 2004.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.errors import FitError, ParameterError

__all__ = [
    "BASES",
    "Basis",
    "design_matrix",
    "get_basis",
    "register_basis",
]


@dataclass(frozen=True)
class Basis:
    """One reflectance basis.

    Attributes
    ----------
    name : str
        The name options use (``FitOptions.basis``).
    terms : tuple of str
        Term names in column order (stored in the result's attrs).
    function : callable
        ``function(lu, lv, lw) -> list`` of K arrays (or scalars) broadcastable to ``lu.shape``.
    constant : int or None
        Index of the constant column (1 everywhere), or None. Centring the columns (a
        conditioning remedy in :mod:`pipeline.solvers`) needs it.
    learned : bool
        The functions are learnt from each capture (``function`` is None); the fit needs the
        capture's model and renders with it (:mod:`pipeline.rbf`).
    """

    name: str
    terms: tuple[str, ...]
    function: Callable[[np.ndarray, np.ndarray, np.ndarray], Sequence[np.ndarray | float]] | None
    constant: int | None = None
    learned: bool = False

    @property
    def size(self) -> int:
        """Number of terms K (the columns of A)."""
        return len(self.terms)


def _ptm(lu, lv, lw):
    one = np.ones_like(lu)
    return [lu * lu, lv * lv, lu * lv, lu, lv, one]


def _drew(lu, lv, lw):
    one = np.ones_like(lu)
    return [lu, lv, lw, lu * lu, lu * lv, one]


def _hsh_parts(lu, lv, lw):
    cos_t = np.clip(lw, 0.0, 1.0)
    phi = np.arctan2(lv, lu)
    # cos(theta) - cos^2(theta) = cos(theta) (1 - cos(theta)) >= 0 on the hemisphere
    s = np.sqrt(np.maximum(cos_t - cos_t * cos_t, 0.0))
    return cos_t, phi, s


def _hsh2(lu, lv, lw):
    cos_t, phi, s = _hsh_parts(lu, lv, lw)
    return [
        np.full_like(lu, 1.0 / np.sqrt(2.0 * np.pi)),
        np.sqrt(6.0 / np.pi) * s * np.sin(phi),
        np.sqrt(3.0 / (2.0 * np.pi)) * (2.0 * cos_t - 1.0),
        np.sqrt(6.0 / np.pi) * s * np.cos(phi),
    ]


def _hsh3(lu, lv, lw):
    cos_t, phi, s = _hsh_parts(lu, lv, lw)
    c2 = cos_t - cos_t * cos_t
    return _hsh2(lu, lv, lw) + [
        np.sqrt(30.0 / np.pi) * np.sin(2.0 * phi) * c2,
        np.sqrt(30.0 / np.pi) * np.sin(phi) * (2.0 * cos_t - 1.0) * s,
        np.sqrt(5.0 / (2.0 * np.pi)) * (6.0 * cos_t * cos_t - 6.0 * cos_t + 1.0),
        np.sqrt(30.0 / np.pi) * np.cos(phi) * (2.0 * cos_t - 1.0) * s,
        np.sqrt(30.0 / np.pi) * np.cos(2.0 * phi) * c2,
    ]


BASES: dict[str, Basis] = {}


def register_basis(basis: Basis) -> Basis:
    """Make ``basis`` selectable by its name (``FitOptions.basis``); returns it."""
    BASES[basis.name] = basis
    return basis


register_basis(Basis("ptm", ("lu^2", "lv^2", "lu*lv", "lu", "lv", "1"), _ptm, constant=5))
register_basis(Basis("drew", ("lu", "lv", "lw", "lu^2", "lu*lv", "1"), _drew, constant=5))
register_basis(Basis("hsh2", ("H00", "H1-1", "H10", "H11"), _hsh2, constant=0))
register_basis(
    Basis(
        "hsh3",
        ("H00", "H1-1", "H10", "H11", "H2-2", "H2-1", "H20", "H21", "H22"),
        _hsh3,
        constant=0,
    )
)


register_basis(Basis("rbf", tuple(f"pc{k}" for k in range(1, 10)), None, constant=None, learned=True))


def get_basis(name: str) -> Basis:
    """The registered basis called ``name``; raises :class:`ParameterError` naming the choices."""
    try:
        return BASES[name]
    except KeyError:
        raise ParameterError(
            f"basis={name!r} is not a known basis; use one of {', '.join(sorted(BASES))}"
        ) from None


def design_matrix(lights: np.ndarray, basis: str | Basis = "ptm", *, dtype=np.float64) -> np.ndarray:
    """The matrix A of a basis evaluated at the lights.

    Parameters
    ----------
    lights : (N, 3) or (N, ..., 3) array_like
        Unit light directions ``(lu, lv, lw)``; extra middle axes (for example ``(N, row, col, 3)``
        for near lights) are kept.
    basis : str or Basis
        Basis name (``ptm``, ``drew``, ``hsh2``, ``hsh3``) or a :class:`Basis`.
    dtype : numpy dtype
        Float dtype of the result.

    Returns
    -------
    A : (N, K) or (N, ..., K) ndarray
        One row per light, one column per term, in the basis' term order.
    """
    b = basis if isinstance(basis, Basis) else get_basis(basis)
    if b.learned:
        raise FitError(f"basis {b.name!r} is learnt from each capture and has no design matrix; "
                       "evaluate it with the result's basis_model (pipeline.rbf)")
    lights = np.asarray(lights, dtype=np.float64)
    if lights.ndim < 2 or lights.shape[-1] != 3:
        raise FitError(f"lights must have shape (N, 3) or (N, row, col, 3); got {lights.shape}")
    lu, lv, lw = lights[..., 0], lights[..., 1], lights[..., 2]
    cols = [np.broadcast_to(np.asarray(c, dtype=np.float64), lu.shape) for c in b.function(lu, lv, lw)]
    if len(cols) != b.size:
        raise FitError(f"basis {b.name!r} returned {len(cols)} columns but names {b.size} terms")
    return np.stack(cols, axis=-1).astype(dtype, copy=False)
