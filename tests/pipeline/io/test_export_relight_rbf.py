"""The rbf basis exported in relight's bilinear mrgb layout, rendered as OpenLIME does (its browser
test is tests/viewer/test_openlime.py)."""

import json

import numpy as np
import pytest

from pipeline.errors import ParameterError
from pipeline.fit import FitOptions, fit_stack
from pipeline.io.export_relight import render_relight_rbf, write_relight, write_relight_rbf
from pipeline.io.export_relight_rbf import bln_nodes, bln_weights
from pipeline.io.result import open_result, write_result
from pipeline.render import RenderParams
from workers.fit.relight import relight_result

try:
    from tests.pipeline.test_rbf import glossy_stack, split_lights
except ImportError:
    from test_rbf import glossy_stack, split_lights


def _result(path, basis="rbf"):
    lights, _ = split_lights(40)
    stack, glossy = glossy_stack(lights, size=18)
    layers, info = fit_stack(stack, lights, options=FitOptions(basis=basis), return_info=True)
    attrs = {"lights": lights.tolist(), "light_positions": None, "basis": basis, "terms": info["terms"],
             "solver": "qr", "luminance_scale": float(info["scale"]), "bit_depth": 16, "encoding": "srgb",
             "params": {}, "thresholds": list(info["thresholds"]), "gloss_classes": None,
             "flag_bits": info["flag_bits"], "condition": {}, "source": "synthetic",
             "normals_method": info["normals_method"], "basis_model": info["basis_model"]}
    return open_result(write_result(path, layers, attrs, overwrite=True)), stack, lights, glossy


def test_rbf_export_has_relights_keys_and_renders_like_tessera(tmp_path):
    res, stack, lights, glossy = _result(tmp_path / "r.zarr")
    out = write_relight(res, tmp_path / "relight", fmt="png")
    info = json.loads((out / "info.json").read_text())
    assert (info["type"], info["colorspace"], info["nplanes"]) == ("bilinear", "mrgb", 12)
    n_nodes = info["resolution"] ** 2
    assert len(info["basis"]) == (12 + 1) * n_nodes * 3 and all(0 <= b <= 255 for b in info["basis"])
    mat = info["materials"][0]
    assert len(mat["range"]) == len(mat["scale"]) == len(mat["bias"]) == 12
    assert sorted(p.name for p in out.glob("plane_*")) == [f"plane_{k}.png" for k in range(4)]
    # with 3 (K + 1) = 30 planes the mrgb layout holds tessera's rendering exactly: what is left is
    # the 8-bit planes and basis and the bilinear light grid; with 12 planes it is the PCA's
    # compression of these colourful random tesserae
    full = write_relight_rbf(res, tmp_path / "relight30", fmt="png", nplanes=30)
    for i in (3, 17, 30):
        ours = relight_result(res, lights[i], RenderParams(mode="ptm", basis="rbf")).astype(np.float64) / 65535
        exact = np.moveaxis(render_relight_rbf(full, lights[i]), 0, -1)
        assert np.abs(exact - ours).mean() < 0.003, i
        lime = np.moveaxis(render_relight_rbf(out, lights[i]), 0, -1)
        assert np.abs(lime - ours).mean() < 0.02, i


def test_rbf_export_refuses_a_closed_form_basis(tmp_path):
    res, *_ = _result(tmp_path / "p.zarr", basis="ptm")
    with pytest.raises(ParameterError, match="is not learnt; use write_relight"):
        write_relight_rbf(res, tmp_path / "x")


def test_bilinear_weights_pick_the_grid_samples_around_the_light():
    nodes = bln_nodes(8)
    assert nodes.shape == (64, 3) and np.allclose(np.linalg.norm(nodes, axis=1), 1)
    for i in (0, 9, 27, 36, 63):  # at a sample, all the weight is on it
        w = bln_weights(nodes[i], 8)
        assert w[i] == pytest.approx(1.0) and w.sum() == pytest.approx(1.0)
    rng = np.random.default_rng(0)

    def octahedral(d):  # OpenLIME's rotated octahedral map of the hemisphere
        d = np.atleast_2d(d)
        s = np.abs(d).sum(axis=1)
        return np.stack([(d[:, 0] + d[:, 1]) / s, (d[:, 1] - d[:, 0]) / s], axis=1)

    for _ in range(20):  # elsewhere, four samples whose weighted mean is the light's map position
        lu, lv = rng.uniform(-0.6, 0.6, 2)
        light = np.array([lu, lv, np.sqrt(1 - lu * lu - lv * lv)])
        w = bln_weights(light, 8)
        assert np.count_nonzero(w) <= 4 and w.sum() == pytest.approx(1.0) and w.min() >= 0
        assert np.allclose(w @ octahedral(nodes), octahedral(light)[0])
