"""`tessera relight` with no options on the real icon-handheld capture compares with the photo taken
under the same light (the plain relighting); `--render erti` is the enhanced rendering of eq. 4.8,
which is not meant to."""

from __future__ import annotations

import numpy as np
from PIL import Image

from tests.pipeline.io.export_helpers import icon_result


def test_relight_by_default_matches_the_photo_at_capture_lights(shared_data, tmp_path, run_cli):
    res, photos, lights = icon_result(shared_data, tmp_path / "icon.zarr")
    ratios, erti = [], []
    for i in (0, 6, 12, 40, int(np.argmax(lights[:, 2]))):
        out = tmp_path / f"relit{i}.png"
        code, stdout, err = run_cli("relight", res.path, "--light", *lights[i], "--out", out)
        assert code == 0, err
        assert ", ptm" in stdout  # it says which rendering it made
        relit = np.asarray(Image.open(out)).astype(np.float64)
        ratios.append(relit.mean() / photos[i].astype(np.float64).mean())
        code, _, err = run_cli("relight", res.path, "--light", *lights[i], "--out", tmp_path / f"e{i}.png",
                               "--render", "erti")
        assert code == 0, err
        erti.append(np.asarray(Image.open(tmp_path / f"e{i}.png")).astype(np.float64).mean()
                    / photos[i].astype(np.float64).mean())
    print("relit / photo mean brightness: default", np.round(ratios, 3), "erti", np.round(erti, 3))
    assert np.all(np.abs(np.asarray(ratios) - 1) < 0.03), ratios
    # eq. 4.8 multiplies f_matte by kd (N.S): darker than the photo away from the axis
    assert min(erti) < 0.9, erti


def test_relight_help_says_which_rendering_is_which(run_cli):
    code, stdout, _ = run_cli("relight", "--help")
    assert code == 0
    text = " ".join(stdout.replace("│", " ").split())  # the help's box drawn around the options
    assert "ptm (the default)" in text and "what a photo under that light shows" in text
    assert "erti: enhanced RTI (eq. 4.8" in text
