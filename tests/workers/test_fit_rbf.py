"""The learnt ``rbf`` basis through the chunked fit: the model in the result, blocks projected on it,
relighting from the result, near lights fitted and relit with it."""

from __future__ import annotations

import json

import numpy as np
import pytest
from numpy.testing import assert_allclose

from pipeline.fit import FitOptions, fit_block, learn_model
from pipeline.io.result import open_result
from pipeline.rbf import RBFModel
from pipeline.render import RenderParams
from workers.fit.run import run_fit
from workers.capture.ingest import SAMPLE_PIXELS, TileStack, sample_step
from workers.fit.relight import relight_result

try:
    from tests.workers import chunk_data as cd
except ImportError:  # tests/workers is not a package: pytest put its folder on sys.path
    import chunk_data as cd


@pytest.fixture(scope="module")
def cluster():
    with cd.local_cluster(2) as c:
        yield c


def test_run_fit_rbf_equals_the_kernel_on_its_model(cluster, tmp_path):
    cap, imgs, lights = cd.write_set(tmp_path / "cap", 37, 29, 14)
    out = run_fit(cap, tmp_path / "r.zarr", options=FitOptions(basis="rbf"), scheduler=cluster.scheduler_address,
                  chunk=16)
    res = open_result(out)
    attrs = res.attrs
    assert attrs["basis"] == "rbf" and attrs["basis_fallback"] is None
    model = RBFModel.from_dict(attrs["basis_model"])
    coef = np.asarray(res.array("coefficients"))
    assert coef.shape == (9, 37, 29) and np.all(np.isfinite(coef))
    ref = fit_block(imgs, lights, scale=attrs["luminance_scale"],
                    options=FitOptions(basis="rbf", thresholds=tuple(attrs["thresholds"])), model=model)
    assert_allclose(coef, ref["coefficients"], atol=1e-5)
    assert_allclose(np.asarray(res.array("rgb")), ref["rgb"], atol=1e-6)
    # relit under a capture light, the result is close to that photo
    img = relight_result(res, lights[3], RenderParams(mode="ptm", basis="rbf"))
    err = np.abs(img.astype(np.float64) - imgs[3]).mean() / 65535
    assert err < 0.02, err


@pytest.mark.parametrize("source", ["ingest", "workers"])
def test_the_model_is_learnt_from_the_strided_sample(cluster, tmp_path, monkeypatch, source):
    # 150 x 160 pixels: every 2nd row and column (75 x 80 <= SAMPLE_PIXELS), taken as the images are
    # decoded into the scratch stack, or (a stack without them) read by the workers through the
    # tiles' strided keys; once the whole image came back and a random subsample of it was learnt
    cap, imgs, lights = cd.write_set(tmp_path / "cap", 150, 160, 12)
    if source == "workers":
        monkeypatch.setattr(TileStack, "sample", lambda self, n: None)  # called in this process
    out = run_fit(cap, tmp_path / "r.zarr", options=FitOptions(basis="rbf"), scheduler=cluster.scheduler_address,
                  chunk=64)
    attrs = open_result(out).attrs
    assert sample_step(150, 160) == 2
    ref = learn_model(imgs[:, ::2, ::2], lights, scale=attrs["luminance_scale"], options=FitOptions(basis="rbf"),
                      max_pixels=SAMPLE_PIXELS)
    got = RBFModel.from_dict(attrs["basis_model"])
    assert got.info["pixels"] == 75 * 80
    assert_allclose(got.components, ref.components, atol=1e-12)
    assert (got.sigma, got.reg) == (ref.sigma, ref.reg)
    assert attrs["profile"]["basis_sample"] >= 0 and attrs["profile"]["basis_learn"] > 0


def test_near_lights_are_fitted_and_relit_with_the_learnt_basis(cluster, tmp_path):
    cap, imgs, lights = cd.write_set(tmp_path / "near", 20, 24, 12)
    meta = json.loads((cap / "capture.json").read_text()) if (cap / "capture.json").exists() else {}
    meta["light_positions"] = (lights * 3000.0).tolist()
    (cap / "capture.json").write_text(json.dumps(meta))
    out = run_fit(cap, tmp_path / "n.zarr", options=FitOptions(basis="rbf"), scheduler=cluster.scheduler_address)
    res = open_result(out)
    attrs = res.attrs
    assert attrs["basis"] == "rbf" and attrs["basis_fallback"] is None
    model = RBFModel.from_dict(attrs["basis_model"])
    assert model.info["campaign"]  # learnt on nodes, each sampled pixel with its own directions
    assert np.all(np.isfinite(np.asarray(res.array("coefficients"))))
    # relit at a capture lamp's position (each pixel its own direction), close to that photo
    img = relight_result(res, None, RenderParams(mode="ptm", basis="rbf"), position=lights[3] * 3000.0)
    err = np.abs(img.astype(np.float64) - imgs[3]).mean() / 65535
    assert err < 0.02, err


def test_the_strided_sample_is_read_block_by_block_at_every_step():
    # the sample a basis is learnt from: every step-th pixel whatever the blocks (the scratch stack's
    # reader takes a slice's start and stop only, so a strided slice of it read every pixel)
    import dask
    import dask.array as da

    from workers.fit.basis import _every

    x = np.arange(2 * 37 * 29).reshape(2, 37, 29, 1)
    d = da.from_array(x, chunks=(2, 10, 7, 1))
    for step in (1, 2, 3, 5):
        with dask.config.set(scheduler="sync"):
            np.testing.assert_array_equal(_every(d, step).compute(), x[:, ::step, ::step])
