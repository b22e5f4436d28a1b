"""Every export is readable as the umask says (a web server running as another user must read it),
and an rbf result's `.ptm` is a true PTM whose rendering is within the loss the export reports."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest

from pipeline.io.result import open_result

try:
    from tests.pipeline.io.export_helpers import simulated_result
    from tests.pipeline.io.test_export_relight_rbf import _result as rbf_result
except ImportError:
    from export_helpers import simulated_result
    from test_export_relight_rbf import _result as rbf_result


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    root = tmp_path_factory.mktemp("modes")
    ptm = open_result(simulated_result(root / "ptm.zarr", size=(40, 48))[0])
    rbf = rbf_result(root / "rbf.zarr")[0]
    return {"ptm": ptm, "rbf": rbf}


def _export(kind: str, res, out):
    from pipeline.io.export_iiif import export_iiif
    from pipeline.io.export_ptm import write_ptm
    from pipeline.io.export_relight import write_relight
    from pipeline.io.layers16 import write_layers16

    return {"iiif": lambda: export_iiif(res, out, tile_size=32),
            "relight": lambda: write_relight(res, out),
            "ptm": lambda: write_ptm(res, out.with_suffix(".ptm")),
            "tiff16": lambda: write_layers16(res, out)}[kind]()


@pytest.mark.parametrize("kind", ["iiif", "relight", "ptm", "tiff16"])
@pytest.mark.parametrize("mask", [0o022, 0o027])
def test_export_files_follow_the_umask(results, tmp_path, kind, mask):
    old = os.umask(mask)
    try:
        path = _export(kind, results["rbf" if kind == "relight" else "ptm"], tmp_path / f"out-{kind}")
    finally:
        os.umask(old)
    paths = [path] + (list(path.rglob("*")) if path.is_dir() else [])
    modes = {p: stat.S_IMODE(p.stat().st_mode) for p in paths if not p.is_symlink()}
    want_dir, want_file = 0o777 & ~mask, 0o666 & ~mask
    wrong = {str(p.relative_to(tmp_path)): oct(m) for p, m in modes.items()
             if m != (want_dir if p.is_dir() else want_file) and not (p.is_file() and m == want_dir)}
    assert not wrong, (oct(want_dir), oct(want_file), list(wrong.items())[:5])
    assert any(p.is_file() for p in modes)


def test_an_rbf_result_writes_a_true_ptm_within_its_reported_loss(results, tmp_path):
    from pipeline.io.export_ptm import ptm_arrays, read_ptm, render_ptm, write_ptm_arrays
    from pipeline.render import RenderParams
    from workers.fit.relight import relight_result

    res = results["rbf"]
    coef, rgb, gain, info = ptm_arrays(res)
    assert {"loss_rms_codes", "loss_mean_codes", "loss_max_codes"} <= set(info)
    assert all(np.isfinite(info[k]) for k in ("loss_rms_codes", "loss_mean_codes", "loss_max_codes"))
    ptm = read_ptm(write_ptm_arrays(coef, rgb, tmp_path / "rbf.ptm", gain=gain))
    diffs = []
    for light in res.lights:
        ours = relight_result(res, light, RenderParams(mode="ptm", basis="rbf")).astype(np.float64)
        ours = ours * (255.0 / 65535.0) if ours.max() > 255 or res.attrs.get("bit_depth") == 16 else ours
        diffs.append(np.abs(np.moveaxis(render_ptm(ptm, light), 0, -1) - ours))
    d = np.stack(diffs)
    # what RTIViewer shows of the file against tessera's own rbf rendering at the capture's lights: the
    # reported loss (less the rounding of tessera's 16-bit output to 8-bit codes)
    assert d.mean() == pytest.approx(info["loss_mean_codes"], abs=0.3), (d.mean(), info)
    assert np.sqrt((d * d).mean()) == pytest.approx(info["loss_rms_codes"], abs=0.3), info
    assert 0 < info["loss_mean_codes"] < 20
