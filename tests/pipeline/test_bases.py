"""Bases: term values, shapes, HSH orthonormality on the hemisphere, registry errors."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from pipeline.bases import BASES, Basis, design_matrix, get_basis, register_basis
from pipeline.errors import FitError, ParameterError


def test_ptm_terms_in_order():
    l = np.array([[0.3, -0.2, np.sqrt(1 - 0.13)]])
    A = design_matrix(l, "ptm")
    assert_allclose(A[0], [0.09, 0.04, -0.06, 0.3, -0.2, 1.0], rtol=1e-15)
    assert get_basis("ptm").terms == ("lu^2", "lv^2", "lu*lv", "lu", "lv", "1")


def test_drew_terms_in_order():
    w = np.sqrt(1 - 0.13)
    A = design_matrix(np.array([[0.3, -0.2, w]]), "drew")
    assert_allclose(A[0], [0.3, -0.2, w, 0.09, -0.06, 1.0], rtol=1e-15)


@pytest.mark.parametrize("name,k", [("ptm", 6), ("drew", 6), ("hsh2", 4), ("hsh3", 9)])
def test_shapes_shared_and_per_pixel(name, k):
    rng = np.random.default_rng(0)
    l = rng.normal(size=(10, 5, 7, 3))
    l[..., 2] = np.abs(l[..., 2]) + 0.5
    l /= np.linalg.norm(l, axis=-1, keepdims=True)
    assert design_matrix(l, name).shape == (10, 5, 7, k)
    assert design_matrix(l[:, 0, 0], name, dtype=np.float32).dtype == np.float32
    assert get_basis(name).size == k
    c = get_basis(name).constant
    assert_allclose(design_matrix(l, name)[..., c], design_matrix(l, name)[0, 0, 0, c])


@pytest.mark.parametrize("name,k", [("hsh2", 4), ("hsh3", 9)])
def test_hsh_orthonormal_on_hemisphere(name, k):
    # midpoint quadrature on (theta, phi) over the upper hemisphere; 400 x 800 cells give the
    # integrals to ~1e-5 (error O(h^2) of smooth integrands; sqrt terms vanish at the pole)
    nt, npf = 400, 800
    t = (np.arange(nt) + 0.5) * (np.pi / 2) / nt
    p = (np.arange(npf) + 0.5) * 2 * np.pi / npf
    T, Ph = np.meshgrid(t, p, indexing="ij")
    l = np.stack([np.sin(T) * np.cos(Ph), np.sin(T) * np.sin(Ph), np.cos(T)], -1).reshape(-1, 3)
    A = design_matrix(l, name)
    w = (np.sin(T) * (np.pi / 2 / nt) * (2 * np.pi / npf)).ravel()
    gram = (A * w[:, None]).T @ A
    assert_allclose(gram, np.eye(k), atol=2e-4)


def test_unknown_basis_names_the_choices():
    with pytest.raises(ParameterError, match=r"basis='nope'.*drew, hsh2, hsh3, ptm"):
        get_basis("nope")


def test_bad_lights_shape():
    with pytest.raises(FitError, match=r"lights must have shape \(N, 3\)"):
        design_matrix(np.zeros((4, 2)), "ptm")


def test_a_new_basis_is_one_function():
    b = register_basis(Basis("test-linear", ("lu", "lv", "lw"), lambda u, v, w: [u, v, w]))
    try:
        l = np.array([[0.0, 0.6, 0.8]])
        assert_allclose(design_matrix(l, "test-linear"), l)
    finally:
        BASES.pop(b.name)
