"""MV cuts: automatic thresholds (Otsu, GMM) from a histogram, blockwise histograms, classify, PNG."""

import numpy as np
import pytest
from numpy.testing import assert_array_equal

from pipeline.cuts import auto_thresholds, check_thresholds, classify, histogram
from pipeline.errors import ParameterError
from pipeline.io.plots import write_histogram_png


@pytest.fixture(scope="module")
def trimodal():
    # three materials with MV peaks at 0.1, 0.3, 0.7 (spread 0.02, 0.03, 0.04), with labels
    rng = np.random.default_rng(0)
    v = np.concatenate([rng.normal(0.1, 0.02, 4000), rng.normal(0.3, 0.03, 3000), rng.normal(0.7, 0.04, 3000)])
    labels = np.repeat([0, 1, 2], [4000, 3000, 3000])
    return np.clip(v, 0, 1), labels


@pytest.mark.parametrize("method", ["otsu", "gmm"])
def test_auto_thresholds_separate_the_materials(trimodal, method):
    v, labels = trimodal
    t = auto_thresholds(v, 3, method=method)
    acc = np.mean(classify(v, t) == labels)
    print(f"{method} thresholds: {t}, {100 * acc:.2f}% of pixels in their material's class")
    assert len(t) == 2 and 0.1 < t[0] < 0.3 < t[1] < 0.7
    # the peaks overlap by well under 1% (> 3 sigma apart), so a good cut misclassifies < 1%
    assert acc > 0.99


def test_block_histograms_add_up_to_the_whole(trimodal):
    trimodal = trimodal[0]
    whole = histogram(trimodal)
    parts = [histogram(b) for b in np.array_split(trimodal, 7)]
    counts = sum(p[0] for p in parts)
    assert_array_equal(counts, whole[0])
    assert auto_thresholds((counts, parts[0][1]), 3) == auto_thresholds(whole, 3)


def test_classify_edges_and_user_thresholds():
    c = classify(np.array([0.0, 0.15, 0.2, 0.44, 0.9, np.nan]), [0.15, 0.44])
    assert_array_equal(c, [0, 1, 1, 2, 2, 0])
    assert c.dtype == np.uint8
    with pytest.raises(ParameterError, match=r"thresholds=\[0.44, 0.15\] must be strictly increasing"):
        check_thresholds([0.44, 0.15])


def test_degenerate_histogram_falls_back_to_quantiles():
    with pytest.warns(UserWarning, match=r"otsu thresholds need more than 3 occupied histogram bins \(found 2\)"):
        t = auto_thresholds(np.array([0.2] * 50 + [0.8] * 50), 3)
    assert len(t) == 2 and t[0] < t[1]
    assert auto_thresholds(np.array([0.3, 0.5]), 1) == ()


def test_bad_arguments():
    with pytest.raises(ParameterError, match=r"threshold method='kmeans': use one of otsu, gmm"):
        auto_thresholds(np.zeros(3), 2, method="kmeans")
    with pytest.raises(ParameterError, match=r"3 counts need 4 edges, got 3"):
        auto_thresholds((np.ones(3), np.arange(3.0)), 2)
    with pytest.raises(ParameterError, match="histogram is empty"):
        auto_thresholds((np.zeros(4), np.linspace(0, 1, 5)), 2)


def test_histogram_png_written_atomically(tmp_path, trimodal):
    counts, edges = histogram(trimodal[0])
    t = auto_thresholds((counts, edges), 3)
    out = write_histogram_png(tmp_path / "mv.png", counts, edges, t)
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mv.png"]
