"""The rbf basis exported in relight's own rbf layout (type rbf, colorspace mrgb), rendered as OpenLIME does."""

import json

import numpy as np
import pytest

from pipeline.errors import ParameterError
from pipeline.fit import FitOptions, fit_stack
from pipeline.io.export_relight import render_relight_rbf, write_relight, write_relight_rbf
from pipeline.io.result import open_result, write_result
from pipeline.render import RenderParams
from workers.relight import relight_result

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
    assert (info["type"], info["colorspace"], info["nplanes"]) == ("rbf", "mrgb", 9)
    n_nodes = len(info["lights"]) // 3
    assert len(info["basis"]) == (9 + 1) * n_nodes * 3 and all(0 <= b <= 255 for b in info["basis"])
    mat = info["materials"][0]
    assert len(mat["range"]) == len(mat["scale"]) == len(mat["bias"]) == 9
    assert info["sigma"] > 0 and sorted(p.name for p in out.glob("plane_*")) == ["plane_0.png", "plane_1.png",
                                                                                 "plane_2.png"]
    # with 3 (K + 1) = 30 planes the mrgb layout holds tessera's rendering exactly: what is left is
    # the 8-bit planes and basis (measured 0.0011 of full range); with 9 planes it is relight's own
    # compression of these colourful random tesserae (measured 0.011)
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
