"""`tessera demo` on a tiny campaign: simulate, run, export; a folder that is not a demo's is kept."""

import pytest

from pipeline.errors import ParameterError
from pipeline.io.result import open_result
from workers.cli.demo import MARKER, run_demo

pytestmark = pytest.mark.slow

TINY = {"campaign": {"tiles": [1, 2], "tile_size": [96, 96], "sphere_radius": 8.0}, "lights": {"count": 16}}


def test_demo_end_to_end(tmp_path):
    out = tmp_path / "demo"
    paths = run_demo(out, overrides=TINY, fit_chunk=48)
    res = open_result(paths["result"])
    assert res.attrs["stitch"]["unplaced"] == []
    assert res.width > 96 and paths["layout"].exists()
    if "viewer" in paths:  # the IIIF exporter and viewer (EXPORT)
        assert paths["viewer"].exists()
    assert (out / MARKER).exists()


def test_demo_refuses_a_folder_it_did_not_write(tmp_path):
    (tmp_path / "precious.txt").write_text("keep me")
    with pytest.raises(ParameterError, match="is not an earlier demo's folder"):
        run_demo(tmp_path, overrides=TINY)
    assert (tmp_path / "precious.txt").read_text() == "keep me"
