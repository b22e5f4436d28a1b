"""MSE_eRTI (eq. 5.2) and the helpers of the thesis's parameter search (§5.3)."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from pipeline.errors import ParameterError
from pipeline.quality import MSEAccumulator, curve_minimum, mse, mse_erti, psnr
from pipeline.render import RenderParams, relight


def test_mse_erti_is_eq_5_2():
    rng = np.random.default_rng(0)
    o = rng.uniform(size=(4, 5, 6, 3))
    r = rng.uniform(size=(4, 5, 6, 3))
    total = 0.0
    for i in range(4):
        for c in range(3):
            for u in range(5):
                for v in range(6):
                    total += (o[i, u, v, c] - r[i, u, v, c]) ** 2
    assert mse_erti(o, r) == pytest.approx(total / (3 * 30 * 4), rel=1e-12)
    assert mse(o[1], r[1]) == pytest.approx(np.mean((o[1] - r[1]) ** 2), rel=1e-12)


def test_accumulator_over_images_and_blocks_equals_whole():
    rng = np.random.default_rng(1)
    o = rng.uniform(size=(5, 13, 9, 3))
    r1 = o + rng.normal(0, 0.1, size=o.shape)
    r2 = o + rng.normal(0, 0.3, size=o.shape)
    acc = MSEAccumulator(2)
    for i in range(5):
        for rows in (slice(0, 4), slice(4, 13)):  # uneven row blocks
            acc.add(0, o[i, rows], r1[i, rows])
            acc.add(1, o[i, rows], r2[i, rows])
    assert_allclose(acc.values(), [mse_erti(o, r1), mse_erti(o, r2)], rtol=1e-12)
    with pytest.raises(ParameterError, match="has no samples"):
        MSEAccumulator(3).values()


def test_psnr_and_minimum():
    assert psnr(1e-4) == pytest.approx(40.0)
    assert psnr(0.01, peak=255.0) == pytest.approx(10 * np.log10(255.0 ** 2 / 0.01))
    # identical images: the finite cap, whatever the peak, and never above it for a tiny MSE
    assert psnr(0.0) == psnr(0.0, peak=65535.0) == psnr(1e-200) == 999.0
    with pytest.raises(ParameterError, match="finite number"):
        psnr(float("nan"))
    m = curve_minimum([0, 1, 2, 3], [4.0, 1.0, 2.0, 3.0])
    assert (m.x, m.y, m.index, m.interior) == (1.0, 1.0, 1, True)
    assert not curve_minimum([0, 1, 2], [3.0, 2.0, 1.0]).interior
    with pytest.raises(ParameterError, match="same shape"):
        mse_erti(np.zeros((1, 2, 2, 3)), np.zeros((1, 2, 3, 3)))
    with pytest.raises(ParameterError, match=r"\(light, row, col, channel\)"):
        mse_erti(np.zeros((2, 2, 3)), np.zeros((2, 2, 3)))
    with pytest.raises(ParameterError, match="NaN or Inf"):
        mse(np.array([np.nan]), np.array([0.0]))


def test_sweep_recovers_the_parameters_the_photos_were_rendered_with():
    # photos rendered with known kd, ks: MSE_eRTI over a kd grid (ks fixed at the truth) has its
    # minimum, zero, at the true kd, inside the range; then over ks at that kd, at the true ks
    rng = np.random.default_rng(2)
    h, w = 12, 14
    coef = np.zeros((6, h, w))
    coef[5] = rng.uniform(0.3, 0.6, size=(h, w))
    coef[3:5] = rng.normal(0, 0.1, size=(2, h, w))
    normals = np.concatenate([rng.normal(0, 0.2, size=(2, h, w)), np.ones((1, h, w))])
    normals /= np.linalg.norm(normals, axis=0)
    layers = {"coefficients": coef, "rgb": np.ones((3, h, w)), "normals": normals,
              "g2": rng.uniform(0, 1, size=(h, w))}
    lights = np.array([[np.cos(t) * 0.5, np.sin(t) * 0.5, np.sqrt(0.75)] for t in np.linspace(0, 6, 12)])
    truth = RenderParams(kd=1.25, ks=0.65, alpha=30.0)
    photos = np.stack([np.moveaxis(relight(layers, s, truth), 0, -1) for s in lights])
    kds = np.round(np.arange(0.0, 2.01, 0.05), 10)
    curve = []
    for kd in kds:
        p = RenderParams(kd=float(kd), ks=0.65, alpha=30.0)
        curve.append(mse_erti(photos, np.stack([np.moveaxis(relight(layers, s, p), 0, -1) for s in lights])))
    m = curve_minimum(kds, curve)
    assert m.interior and m.x == pytest.approx(1.25) and m.y < 1e-12  # float32 renderings: ~1e-15
    kss = np.round(np.arange(0.0, 1.51, 0.05), 10)
    curve = [mse_erti(photos, np.stack([np.moveaxis(relight(layers, s, RenderParams(kd=m.x, ks=float(ks), alpha=30.0)), 0, -1)
                                        for s in lights])) for ks in kss]
    assert curve_minimum(kss, curve).x == pytest.approx(0.65)
