import dask
import numpy as np
import pytest
import zarr
from numpy.testing import assert_allclose

from pipeline.errors import ParameterError
from stitching.blend import TileSource, blend_block, blend_layer, mosaic_extent
from pipeline.pyramid import downsample_block
from stitching.pyramid import multiscale_attrs, n_levels
from workers.campaign.pyramid import write_multiscale
from stitching.registration import similarity

from .synth import cut, texture

BIG = texture((260, 260), seed=9, sigma=3.0) + 4.0


def _sources(shape=(100, 120)):
    t = [similarity(tx=10.0, ty=12.0), similarity(tx=90.3, ty=20.6), similarity(angle=90.0, tx=40.0, ty=219.0)]
    return [TileSource(cut(BIG, m, shape)[None], m) for m in t], t


def test_blend_reproduces_the_surface_and_dask_matches_the_kernel():
    sources, _ = _sources()
    shape, shift = mosaic_extent(sources)
    for s in sources:
        s.transform = shift @ s.transform
    full, weight = blend_block(sources, (0, shape[0], 0, shape[1]))
    # uneven chunks (37 px) so block seams are exercised: the one-block kernel's values, up to float32
    # rounding (values ~5, ulp 5e-7; windows read at other offsets change the interpolation's sums)
    with dask.config.set(scheduler="threads"):
        lazy = blend_layer(sources, shape, chunk=37).compute()
    assert_allclose(lazy, full, atol=1e-5)
    # where covered away from the borders the blend is the surface (tiles are resamplings of it):
    # 2 % covers cubic resampling twice of a 3 px grain texture
    covered = weight > 3
    truth = cut(BIG, np.linalg.inv(shift), shape)
    rel = np.abs(full[0][covered] / truth[covered] - 1)
    assert np.percentile(rel, 99) < 0.02
    assert (full[0][weight == 0] == 0).all() and (weight == 0).any()


def test_feather_has_no_step_where_tiles_disagree_by_a_gain():
    flat = np.ones((1, 60, 80), np.float32)
    a = TileSource(flat, similarity())
    b = TileSource(flat * 1.2, similarity(tx=50.0))
    out, _ = blend_block([a, b], (0, 60, 0, 130))
    row = out[0, 30]
    # the 20 % difference is spread over the 30 px overlap: no jump larger than 1/30 of it (+ slack)
    assert np.abs(np.diff(row)).max() < 0.2 / 30 * 2
    assert row[5] == pytest.approx(1.0) and row[-5] == pytest.approx(1.2)


def test_excluded_disc_is_covered_by_the_other_tile():
    a = TileSource(np.zeros((1, 60, 80), np.float32), similarity(), exclude=[(70.0, 30.0, 6.0)])
    b = TileSource(np.ones((1, 60, 80), np.float32), similarity(tx=50.0))
    out, _ = blend_block([a, b], (0, 60, 0, 130))
    assert out[0, 30, 70] == pytest.approx(1.0, abs=1e-4)  # tile a's sphere: tile b shows there
    only_a = TileSource(np.full((1, 60, 80), 0.5, np.float32), similarity(), exclude=[(20.0, 30.0, 6.0)])
    out, w = blend_block([only_a], (0, 60, 0, 80), fill=-1.0)
    # nothing else covers it: no data (weight 0, the fill value), never the tile's own sphere pixels
    assert w[30, 20] == 0 and out[0, 30, 20] == -1.0
    assert w[30, 20 + 6 + 1] > 0 and out[0, 30, 20 + 6 + 1] == pytest.approx(0.5)  # just outside: the tile


def test_sphere_flagged_in_nearest_mode_only_where_its_own_tile_shows():
    # flags: tile a has spheres at (70, 30) (tile b covers it) and (20, 30) (nobody else does)
    discs = [(70.0, 30.0, 6.0), (20.0, 30.0, 6.0)]
    a = TileSource(np.full((60, 80), 1, np.uint16), similarity(), exclude=discs, exclude_value=8)
    b = TileSource(np.full((60, 80), 2, np.uint16), similarity(tx=50.0))
    out, _ = blend_block([a, b], (0, 60, 0, 130), mode="nearest", dtype=np.uint16, fill=4)
    assert out[30, 20] == 1 | 8  # a's own sphere, flagged
    assert out[30, 70] == 2  # b shows there: no flag
    assert out[30, 5] == 1 and out[30, 20 + 7] == 1  # outside the discs a keeps its value
    assert out[30, 40] == 1 and out[30, 120] == 2


def test_nearest_mode_keeps_integer_values():
    a = TileSource(np.full((40, 40), 3, np.uint8), similarity())
    b = TileSource(np.full((40, 40), 7, np.uint8), similarity(tx=30.0))
    out, _ = blend_block([a, b], (0, 40, 0, 70), mode="nearest", dtype=np.uint8, fill=255)
    assert set(np.unique(out)) <= {3, 7}
    assert out[20, 5] == 3 and out[20, 65] == 7
    with pytest.raises(ParameterError, match="mode must be 'feather' or 'nearest'"):
        blend_block([a], (0, 4, 0, 4), mode="multiband")


def test_multiscale_written_level_by_level_and_valid(tmp_path):
    import dask.array as da

    data = np.random.default_rng(0).random((3, 300, 170)).astype(np.float32)
    group = zarr.open_group(str(tmp_path / "m.zarr"), mode="w", zarr_format=3)
    node = write_multiscale(group, "rgb", da.from_array(data, chunks=(3, 100, 100)), chunk=64,
                            attrs={"note": "kept"})
    assert n_levels((300, 170), 64) == 4
    shapes = [node[str(k)].shape for k in range(4)]
    assert shapes == [(3, 300, 170), (3, 150, 85), (3, 75, 43), (3, 38, 22)]
    assert node["0"].chunks == (3, 64, 64)
    assert_allclose(node["0"][...], data)
    # each level is the 2 x 2 mean of the previous one as stored
    assert_allclose(node["2"][...], downsample_block(node["1"][...]), rtol=1e-6)
    ome = node.attrs["ome"]
    assert ome == multiscale_attrs("rgb", 3, 4) and node.attrs["note"] == "kept"
    assert ome["version"] == "0.5"
    assert [a["name"] for a in ome["multiscales"][0]["axes"]] == ["c", "y", "x"]
    assert ome["multiscales"][0]["datasets"][3]["coordinateTransformations"][0]["scale"] == [1.0, 8.0, 8.0]
    flat = write_multiscale(group, "mean", da.from_array(data[0], chunks=100), chunk=64, max_levels=2)
    assert [a["name"] for a in flat.attrs["ome"]["multiscales"][0]["axes"]] == ["y", "x"]
    assert len(flat.attrs["ome"]["multiscales"][0]["datasets"]) == 2


def test_multiscale_axes_in_millimetres_when_the_pixel_size_is_known():
    from stitching.pyramid import multiscale_attrs

    ome = multiscale_attrs("rgb", 3, 3, pixel_size_mm=0.05)["multiscales"][0]
    assert [ax.get("unit") for ax in ome["axes"]] == [None, "millimeter", "millimeter"]
    assert [d["coordinateTransformations"][0]["scale"] for d in ome["datasets"]] == [
        [1.0, 0.05, 0.05], [1.0, 0.1, 0.1], [1.0, 0.2, 0.2]]
    plain = multiscale_attrs("mean", 2, 2)["multiscales"][0]
    assert all("unit" not in ax for ax in plain["axes"])  # unknown: no unit ("pixel" is not one)
    assert plain["datasets"][1]["coordinateTransformations"][0]["scale"] == [2.0, 2.0]
