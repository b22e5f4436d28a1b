import numpy as np
import pytest

from pipeline.errors import ParameterError
from stitching.align import align_tiles, footprint_overlap
from stitching.placement import place_tiles
from stitching.registration import PairMatch, registration_layer, similarity

from .synth import cut, grid_transforms, position_error, texture

TILE = (128, 128)
BIG = texture((400, 400), seed=5)


def _tiles(transforms):
    return [registration_layer(cut(BIG, t, TILE)) for t in transforms]


def _nominal(rows, cols, step=(100, 100), origin=(20.0, 20.0)):
    return grid_transforms(rows, cols, tile=TILE, step=step, jitter=0.0, origin=origin)


def test_grid_positions_recovered_within_half_pixel():
    truth = grid_transforms(3, 3, tile=TILE, step=(100, 100), jitter=3.0, seed=2)
    layers = _tiles(truth)
    hints = _nominal(3, 3)  # the campaign's approximate positions: up to 3 px off each way
    al = align_tiles(layers, hints=hints)
    assert al.placement.unplaced == []
    assert len([m for m in al.matches if m.accepted]) >= 12  # 12 neighbour pairs in a 3 x 3 grid
    px, deg = position_error(al.placement.transforms, truth, TILE)
    assert px < 0.5 and deg < 0.1, (px, deg)


def test_without_hints_feature_matching_places_a_rotated_tile():
    angles = [0.0, 0.0, 90.0, 0.0]
    truth = grid_transforms(2, 2, tile=TILE, step=(100, 100), jitter=2.0, angles=angles, seed=4)
    al = align_tiles(_tiles(truth), hints=None)
    assert al.placement.unplaced == []
    px, deg = position_error(al.placement.transforms, truth, TILE)
    # targets of the issue: 0.5 px (translation, here the worst tile corner) and 0.1 degree
    assert px < 0.5 and deg < 0.1, (px, deg)
    assert abs(al.placement.angle(2) - al.placement.angle(0) - 90.0) < 0.1


def test_tile_without_real_overlap_is_refused_and_reported_unplaced():
    truth = grid_transforms(1, 3, tile=TILE, step=(100, 100), jitter=1.0, seed=6)
    impostor = similarity(tx=250.0, ty=260.0)  # shows a part of the surface no other tile sees
    layers = _tiles(truth[:2] + [impostor])
    hints = _nominal(1, 3)  # ...but its hint claims it continues the row
    al = align_tiles(layers, hints=hints)
    assert al.placement.unplaced == [2]
    refused = [m for m in al.matches if 2 in (m.i, m.j)]
    assert refused and not any(m.accepted for m in refused)
    assert all("threshold" in m.reason for m in refused)
    assert sorted(al.placement.transforms) == [0, 1]


def test_outlier_pair_dropped_by_residual():
    truth = grid_transforms(2, 2, tile=TILE, step=(100, 100))
    shapes = [TILE] * 4
    matches = []
    for i, j in [(0, 1), (0, 2), (1, 3), (2, 3), (0, 3)]:
        t = np.linalg.inv(truth[i]) @ truth[j]
        matches.append(PairMatch(i, j, t, score=0.9, overlap=1000, method="phase", accepted=True))
    matches[-1].transform = matches[-1].transform @ similarity(tx=9.0, ty=-7.0)  # a wrong match
    pl = place_tiles(4, matches, shapes, max_residual=1.0)
    assert [(m.i, m.j) for m in pl.dropped] == [(0, 3)]
    px, _ = position_error(pl.transforms, truth, TILE)
    assert px < 1e-6  # exact pairwise input once the wrong one is dropped


def test_footprint_overlap_and_parameter_errors():
    assert footprint_overlap((100, 100), (100, 100), similarity(tx=80, ty=10)) == (90, 20)
    assert footprint_overlap((100, 100), (100, 100), similarity(tx=180, ty=10)) == (0, 0)
    with pytest.raises(ParameterError, match="2 hints for 3 tiles"):
        align_tiles([BIG[:50, :50]] * 3, hints=[None, None])
    with pytest.raises(ParameterError, match="max_residual must be > 0"):
        place_tiles(2, [], [TILE] * 2, max_residual=0)
