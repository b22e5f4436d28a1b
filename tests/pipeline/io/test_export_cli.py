"""`tessera export`: every format through the command line; bad requests refused with one line."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.io.export_iiif import validate_iiif
from pipeline.io.export_ptm import read_ptm
from pipeline.io.export_relight import read_relight
from pipeline.io.layers16 import read_layers16
from pipeline.io.result import open_result
from tests.pipeline.io.export_helpers import simulated_result


@pytest.fixture(scope="module")
def result_path(tmp_path_factory):
    path, _ = simulated_result(tmp_path_factory.mktemp("sim") / "mosaic.zarr", size=(40, 56))
    return path


def test_every_format(run_cli, result_path, tmp_path):
    res = open_result(result_path)
    for fmt, out in (("iiif", "i"), ("relight", "r"), ("ptm", "p.ptm"), ("tiff16", "t")):
        code, stdout, err = run_cli("export", result_path, "--format", fmt, "--out", tmp_path / out)
        assert code == 0, (fmt, err)
        assert str(tmp_path / out) in stdout
    assert validate_iiif(tmp_path / "i") == []
    assert read_relight(tmp_path / "r").coefficients.shape == (18, 40, 56)
    assert read_ptm(tmp_path / "p.ptm").shape == (40, 56)
    layers, meta = read_layers16(tmp_path / "t")
    # 16-bit: within half a 16-bit step of the range (RENDER's layers16)
    coef = res.read("coefficients")
    span = coef.max(axis=(1, 2)) - coef.min(axis=(1, 2))
    assert np.all(np.abs(layers["coefficients"] - coef) <= 0.5 * span[:, None, None] / 65535 + 1e-6)


def test_a_folder_for_ptm_gets_the_result_name(run_cli, result_path, tmp_path):
    code, stdout, err = run_cli("export", result_path, "--format", "ptm", "--out", tmp_path / "dir")
    assert code == 0, err
    assert (tmp_path / "dir" / "mosaic.ptm").is_file()


def test_bad_requests(run_cli, result_path, tmp_path):
    code, _, err = run_cli("export", result_path, "--format", "gif", "--out", tmp_path / "x")
    assert code != 0 and "gif" in err
    code, _, err = run_cli("export", result_path, "--format", "relight", "--out", tmp_path / "x", "--quality", "0")
    assert code == 2 and "--quality 0: input should be greater than or equal to 1" in err
    code, _, err = run_cli("export", result_path, "--format", "relight", "--out", tmp_path / "y",
                           "--image-format", "bmp")
    assert code == 2 and "--image-format 'bmp': input should be 'jpg' or 'png'" in err and "Traceback" not in err
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
    (tmp_path / "z").mkdir()
    code, _, err = run_cli("export", result_path, "--format", "iiif", "--out", tmp_path / "z")
    assert code == 2 and "exists; choose a new output path or pass --overwrite" in err
    code, _, err = run_cli("export", result_path, "--format", "iiif", "--out", tmp_path / "z", "--overwrite")
    assert code == 0, err
