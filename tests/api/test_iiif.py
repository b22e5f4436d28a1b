"""The IIIF Image API kernels of the service: request parsing and reading from the right pyramid level."""

from __future__ import annotations

import numpy as np
import pytest

from api.iiif import IIIFError, LayerRenderer, finish, info_json, layer_views, parse_region, parse_size


@pytest.mark.parametrize("region, expected", [
    ("full", (0, 0, 300, 200)),
    ("square", (50, 0, 200, 200)),
    ("10,20,30,40", (10, 20, 30, 40)),
    ("250,150,100,100", (250, 150, 50, 50)),  # cropped at the image's edge (spec 4.1)
    ("pct:50,50,50,50", (150, 100, 150, 100)),
])
def test_regions(region, expected):
    assert parse_region(region, 300, 200) == expected


@pytest.mark.parametrize("region, message", [
    ("300,0,10,10", "outside"), ("0,0,0,10", "positive"), ("1.5,0,10,10", "integers"), ("left", "use full"),
])
def test_bad_regions(region, message):
    with pytest.raises(IIIFError, match=message):
        parse_region(region, 300, 200)


@pytest.mark.parametrize("size, expected", [
    ("max", (300, 200)), ("150,", (150, 100)), (",50", (75, 50)), ("pct:50", (150, 100)),
    ("!100,100", (100, 67)), ("60,60", (60, 60)), ("^600,", (600, 400)),
    ("^max", (4096, 2731)),  # ^max scales up to maxWidth / maxHeight (spec 4.2)
])
def test_sizes(size, expected):
    assert parse_size(size, 300, 200) == expected


@pytest.mark.parametrize("size, message", [("600,", r"prefix \^"), ("0,", "at least"), ("big", "use max"),
                                           ("!100,", "needs both")])
def test_bad_sizes(size, message):
    with pytest.raises(IIIFError, match=message):
        parse_size(size, 300, 200)


class FakeResult:
    """Duck-typed pipeline.io.result.Result with an OME-Zarr-like pyramid; records the levels read."""

    def __init__(self, levels: dict[str, list[np.ndarray]]):
        self._levels = levels
        self.reads: list[tuple[str, int]] = []
        self.layers = list(levels)

    def levels(self, name):
        return len(self._levels[name])

    def array(self, name, level=0):
        result = self

        class Level:
            shape = self._levels[name][level].shape

            def __getitem__(self, key):
                result.reads.append((name, level))
                return result._levels[name][level][key]

        return Level()


def pyramid(base: np.ndarray, n: int) -> list[np.ndarray]:
    out = [base]
    for _ in range(n - 1):
        b = out[-1]
        out.append(b.reshape(b.shape[:-2] + (b.shape[-2] // 2, 2, b.shape[-1] // 2, 2)).mean(axis=(-3, -1)))
    return out


def test_reads_the_coarsest_level_with_enough_resolution():
    rows, cols = np.mgrid[0:256, 0:512].astype(np.float32)
    mean = pyramid(cols / 511.0, 3)  # 512 x 256, 256 x 128, 128 x 64
    res = FakeResult({"mean": mean})
    (view,) = layer_views(res)
    assert view.id == "mean" and view.kind == "scalar"
    r = LayerRenderer(res, view)
    res.reads.clear()
    full = r.render(0, 0, 512, 256, 128, 64)  # a quarter of the resolution: level 2, as it is
    assert res.reads == [("mean", 2)] and full.shape == (64, 128)
    hi = mean[2].max()
    # one mapping for the whole layer (range from the coarsest level); atol 1 = one 8-bit rounding step
    np.testing.assert_allclose(full, np.rint(255 * mean[2] / hi), atol=1)
    res.reads.clear()
    tile = r.render(256, 128, 256, 128, 128, 64)  # half resolution of the bottom-right quarter: level 1
    assert res.reads == [("mean", 1)]
    np.testing.assert_allclose(tile, np.rint(255 * mean[1][64:128, 128:256] / hi), atol=1)
    res.reads.clear()
    r.render(100, 50, 64, 64, 64, 64)  # full resolution: level 0
    assert res.reads == [("mean", 0)]


def test_layers_map_to_8_bit_like_the_export():
    n = np.zeros((3, 8, 8), np.float32)
    n[2] = 1.0
    coef = np.stack([np.full((8, 8), v, np.float32) for v in (-1.0, 0.0, 2.0, 5.0)])
    coef[:, 0, 0] = [1.0, 1.0, 1.0, 1.0]
    res = FakeResult({"normals": [n], "classes": [np.arange(64, dtype=np.uint8).reshape(8, 8) % 3],
                      "coefficients": [coef]})
    views = {v.id: v for v in layer_views(res)}
    assert set(views) == {"normals", "classes", "coeff_0", "coeff_1"}
    out = LayerRenderer(res, views["normals"]).render(0, 0, 8, 8, 8, 8)
    assert out.shape == (8, 8, 3) and (out[..., 0] == 128).all() and (out[..., 2] == 255).all()
    classes = LayerRenderer(res, views["classes"]).render(0, 0, 8, 8, 4, 4)  # nearest: palette colours only
    from pipeline.io.export_layers import CLASS_PALETTE

    assert {tuple(c) for c in classes.reshape(-1, 3)} <= {tuple(c) for c in CLASS_PALETTE[:3]}
    c1 = LayerRenderer(res, views["coeff_1"]).render(0, 0, 8, 8, 8, 8)  # plane 3 only, padded to RGB
    assert c1.shape == (8, 8, 3) and (c1[1:, 1:, 0] == 255).all() and (c1[0, 0, 0] == 0) and (c1[..., 1:] == 0).all()


def test_rotation_quality_and_info():
    img = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    assert finish(img, "90", "default").shape == (3, 2, 3)
    np.testing.assert_array_equal(finish(img, "!0", "color"), img[:, ::-1])
    assert finish(img, "0", "gray").shape == (2, 3)
    with pytest.raises(IIIFError, match="quality"):
        finish(img, "0", "bitonal")
    info = info_json("http://x/iiif/mean", 1000, 600, "png")
    assert info["tiles"][0]["scaleFactors"] == [1, 2, 4]  # until the image fits one 256 tile
    assert info["sizes"][0] == {"width": 250, "height": 150} and info["profile"] == "level1"
