"""Tests of the streaming survey statistics (seacolour.stats)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose, assert_array_equal

from seacolour.stats import (
    SurveyStats,
    accumulate,
    global_moments,
    merge,
    pixel_moments,
    range_bin_edges,
)

EDGES = np.linspace(1.0, 4.0, 7)


def random_image(rng: np.random.Generator, h: int, w: int, nan_frac: float = 0.05):
    image = rng.uniform(0.0, 1.0, (h, w, 3)).astype(np.float32)
    image[rng.random((h, w, 3)) < nan_frac] = np.nan
    ranges = rng.uniform(0.5, 4.5, (h, w)).astype(np.float32)  # some outside EDGES
    ranges[rng.random((h, w)) < nan_frac] = np.nan
    return image, ranges


def reference(images, ranges_list, edges, grid):
    """The statistics computed the slow, obvious way in numpy."""
    h, w, _ = images[0].shape
    hc, wc = -(-h // grid), -(-w // grid)
    nb = len(edges) - 1
    imgs = np.stack(images).astype(np.float64)
    finite = np.isfinite(imgs)
    vals = np.where(finite, imgs, 0.0)
    ref = {
        "global_count": finite.sum(axis=(0, 1, 2)),
        "global_sum": vals.sum(axis=(0, 1, 2)),
        "global_sumsq": (vals**2).sum(axis=(0, 1, 2)),
        "pixel_count": finite.sum(axis=0),
        "pixel_sum": vals.sum(axis=0),
        "pixel_sumsq": (vals**2).sum(axis=0),
    }
    moments = np.zeros((hc, wc, nb, 9))
    out = 0
    for img, r in zip(images, ranges_list, strict=True):
        if r is None:
            continue
        for v in range(h):
            for u in range(w):
                px = img[v, u].astype(np.float64)
                d = float(r[v, u])
                if not (np.isfinite(px).all() and np.isfinite(d)):
                    continue
                if d < edges[0] or d > edges[-1]:
                    out += 1
                    continue
                k = min(int(np.searchsorted(edges, d, side="right")) - 1, nb - 1)
                rec = moments[v // grid, u // grid, k]
                rec[0] += 1
                rec[1] += d
                rec[2] += d * d
                rec[3:6] += px
                rec[6:9] += px * px
    ref["bin_moments"] = moments
    return ref, out


def gather(images, ranges_list, edges=EDGES, grid=1):
    h, w, _ = images[0].shape
    stats = SurveyStats.empty(h, w, edges, grid=grid)
    for img, r in zip(images, ranges_list, strict=True):
        accumulate(stats, img, r)
    return stats


@pytest.mark.parametrize("grid", [1, 2, 3])
def test_accumulate_matches_numpy_reference(grid):
    rng = np.random.default_rng(1)
    images, ranges_list = [], []
    for i in range(6):
        img, r = random_image(rng, 7, 9)
        images.append(img)
        ranges_list.append(None if i == 2 else r)
    images[0][0, 0] = [np.inf, 0.5, -np.inf]  # non-finite values are skipped
    stats = gather(images, ranges_list, grid=grid)
    ref, out = reference(images, ranges_list, EDGES, grid)
    assert stats.cell_shape == (-(-7 // grid), -(-9 // grid))
    for name, expected in ref.items():
        got = getattr(stats, name)
        if name.endswith("count"):
            assert_array_equal(got, expected, err_msg=name)
        else:
            assert_allclose(got, expected, rtol=1e-12, atol=1e-12, err_msg=name)
    assert stats.n_images == 6
    assert stats.n_with_range == 5
    assert stats.n_out_of_range == out > 0
    assert np.isfinite(stats.pixel_sum).all() and np.isfinite(stats.bin_moments).all()


def test_unknown_range_counts_for_pixels_but_not_bins():
    image = np.full((4, 5, 3), 0.25, dtype=np.float32)
    ranges = np.full((4, 5), np.nan, dtype=np.float32)
    ranges[0, 0] = 2.0
    stats = gather([image, image], [ranges, None])
    assert_array_equal(stats.pixel_count, 2)
    assert stats.bin_count.sum() == 1
    assert stats.bin_count[0, 0].tolist() == [0, 0, 1, 0, 0, 0]
    assert_allclose(stats.bin_sum[0, 0, 2], [0.25] * 3)
    assert stats.n_with_range == 1


def test_edges_at_bounds_and_views():
    image = np.full((1, 3, 3), 0.5, dtype=np.float32)
    ranges = np.array([[1.0, 4.0, 2.5]], dtype=np.float32)
    stats = gather([image], [ranges])
    counts = stats.bin_count[0]
    assert counts[0, 0] == 1 and counts[1, -1] == 1 and counts[2, 3] == 1
    assert stats.bin_sum_d[0, 1, -1] == 4.0 and stats.bin_sum_d2[0, 2, 3] == 6.25
    assert stats.bin_sumsq.shape == (1, 3, 6, 3)


def test_uneven_edges_use_the_edges_exactly():
    edges = np.array([1.0, 1.1, 2.0, 3.5, 3.6])
    image = np.full((1, 6, 3), 0.5, dtype=np.float32)
    ranges = np.array([[1.05, 1.1, 1.99, 2.0, 3.55, 3.6]], dtype=np.float32)
    stats = gather([image], [ranges], edges=edges)
    expected = np.searchsorted(edges, ranges[0].astype(np.float64), side="right") - 1
    expected = np.minimum(expected, 3)
    assert_array_equal(stats.bin_count[0].argmax(axis=1), expected)


def test_float64_inputs_accepted():
    rng = np.random.default_rng(2)
    img, r = random_image(rng, 5, 4)
    a = gather([img], [r])
    b = gather([img.astype(np.float64)], [r.astype(np.float64)])
    assert_array_equal(a.bin_moments, b.bin_moments)


def test_merge_equals_single_pass():
    rng = np.random.default_rng(3)
    data = [random_image(rng, 6, 8) for _ in range(7)]
    images = [d[0] for d in data]
    ranges_list = [d[1] for d in data]
    whole = gather(images, ranges_list, grid=2)
    left = gather(images[:3], ranges_list[:3], grid=2)
    right = gather(images[3:], ranges_list[3:], grid=2)
    for merged in (merge(left, right), merge(right, left)):
        assert merged.n_images == 7 and merged.n_out_of_range == whole.n_out_of_range
        for name in ("global_count", "pixel_count"):
            assert_array_equal(getattr(merged, name), getattr(whole, name))
        assert_array_equal(merged.bin_count, whole.bin_count)
        for name in ("global_sum", "global_sumsq", "pixel_sum", "pixel_sumsq", "bin_moments"):
            assert_allclose(getattr(merged, name), getattr(whole, name), rtol=1e-12)
    # In order, the sums are even bit-for-bit the same.
    assert_array_equal(merge(left, right).bin_moments, whole.bin_moments)
    # The inputs are not modified.
    assert left.n_images == 3 and right.n_images == 4


def test_merge_refuses_incompatible():
    a = SurveyStats.empty(4, 5, EDGES)
    with pytest.raises(ValueError, match="5x4 images with 4x5"):
        merge(a, SurveyStats.empty(5, 4, EDGES))
    with pytest.raises(ValueError, match="grid"):
        merge(a, SurveyStats.empty(4, 5, EDGES, grid=2))
    with pytest.raises(ValueError, match="edges"):
        merge(a, SurveyStats.empty(4, 5, EDGES + 0.1))
    with pytest.raises(ValueError, match="b must be a SurveyStats"):
        merge(a, "stats")


# Small images with specials in both the intensities and the ranges.
_values = st.sampled_from([0.0, 0.1, 0.5, 0.999, 1.0, np.nan, np.inf])
_ranges = st.sampled_from([np.nan, 0.5, 1.0, 1.7, 2.5, 3.99, 4.0, 9.0])


@st.composite
def surveys(draw):
    h = draw(st.integers(1, 4))
    w = draw(st.integers(1, 4))
    n = draw(st.integers(2, 6))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    images, ranges_list = [], []
    for _ in range(n):
        img = rng.uniform(0, 1, (h, w, 3)).astype(np.float32)
        mask = rng.random((h, w, 3)) < 0.3
        img[mask] = draw(_values)
        r = rng.uniform(0.8, 4.2, (h, w)).astype(np.float32)
        r[rng.random((h, w)) < 0.3] = draw(_ranges)
        images.append(img)
        ranges_list.append(None if draw(st.booleans()) and n > 2 else r)
    split = draw(st.integers(1, n - 1))
    grid = draw(st.integers(1, 3))
    return images, ranges_list, split, grid


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(surveys())
def test_merge_property(survey):
    images, ranges_list, split, grid = survey
    whole = gather(images, ranges_list, grid=grid)
    merged = merge(gather(images[:split], ranges_list[:split], grid=grid),
                   gather(images[split:], ranges_list[split:], grid=grid))
    assert (merged.n_images, merged.n_with_range, merged.n_out_of_range) == (
        whole.n_images, whole.n_with_range, whole.n_out_of_range)
    assert_array_equal(merged.global_count, whole.global_count)
    assert_array_equal(merged.pixel_count, whole.pixel_count)
    assert_array_equal(merged.bin_count, whole.bin_count)
    for name in ("global_sum", "global_sumsq", "pixel_sum", "pixel_sumsq", "bin_moments"):
        got, want = getattr(merged, name), getattr(whole, name)
        assert np.isfinite(got).all()
        assert_allclose(got, want, rtol=1e-12, atol=0)


def test_moments():
    rng = np.random.default_rng(4)
    images = [rng.uniform(0, 1, (3, 4, 3)).astype(np.float32) for _ in range(5)]
    images[0][1, 1, 0] = np.nan
    stats = gather(images, [None] * 5)
    stack = np.stack(images).astype(np.float64)
    mean, std = global_moments(stats)
    flat = stack.reshape(-1, 3)
    assert_allclose(mean, np.nanmean(flat, axis=0), rtol=1e-12)
    assert_allclose(std, np.nanstd(flat, axis=0), rtol=1e-9)
    pm, ps = pixel_moments(stats)
    assert_allclose(pm, np.nanmean(stack, axis=0), rtol=1e-12)
    assert_allclose(ps, np.nanstd(stack, axis=0), rtol=1e-6, atol=1e-12)


def test_pixel_moments_fall_back_to_global_where_unseen():
    images = [np.full((2, 2, 3), 0.2, dtype=np.float32), np.full((2, 2, 3), 0.6, np.float32)]
    images[0][0, 0] = np.nan
    images[1][0, 0] = np.nan
    stats = gather(images, [None, None])
    mean, std = pixel_moments(stats)
    g_mean, g_std = global_moments(stats)
    assert_allclose(mean[0, 0], g_mean)
    assert_allclose(std[0, 0], g_std)
    assert_allclose(mean[1, 1], 0.4, rtol=1e-6)
    with pytest.raises(ValueError, match="no samples"):
        global_moments(SurveyStats.empty(2, 2, EDGES))


def test_range_bin_edges():
    rng = np.random.default_rng(5)
    maps = [rng.uniform(1.5, 3.5, (20, 20)).astype(np.float32) for _ in range(4)]
    maps[0][0, 0] = 500.0  # a wild range must not stretch the bins
    maps[1][:5] = np.nan
    maps[2][0, :3] = [0.0, -1.0, np.inf]
    edges = range_bin_edges(maps, bins=8)
    assert edges.shape == (9,)
    assert_allclose(np.diff(edges), np.diff(edges)[0])
    assert 1.5 <= edges[0] < 1.6 and 3.4 < edges[-1] <= 3.5
    constant = range_bin_edges([np.full((3, 3), 2.0)], bins=4)
    assert constant[0] < 2.0 < constant[-1] and len(constant) == 5
    with pytest.raises(ValueError, match="no known"):
        range_bin_edges([np.full((2, 2), np.nan)])
    with pytest.raises(ValueError, match="bins"):
        range_bin_edges(maps, bins=0)
    with pytest.raises(ValueError, match="percentiles"):
        range_bin_edges(maps, percentiles=(50, 10))
    with pytest.raises(ValueError, match=r"range_maps\[0\]"):
        range_bin_edges([np.array(["a"])])


def test_validation_at_the_door():
    stats = SurveyStats.empty(4, 5, EDGES)
    good = np.zeros((4, 5, 3), np.float32)
    with pytest.raises(ValueError, match=r"image must have shape \(4, 5, 3\)"):
        accumulate(stats, np.zeros((5, 4, 3), np.float32), None)
    with pytest.raises(ValueError, match="image must be float32.*uint8"):
        accumulate(stats, np.zeros((4, 5, 3), np.uint8), None)
    with pytest.raises(ValueError, match="image must be a numpy array"):
        accumulate(stats, [[0.0]], None)
    with pytest.raises(ValueError, match=r"ranges must have shape \(4, 5\)"):
        accumulate(stats, good, np.zeros((4, 5, 1), np.float32))
    with pytest.raises(ValueError, match="ranges must be float32.*int64"):
        accumulate(stats, good, np.zeros((4, 5), np.int64))
    with pytest.raises(ValueError, match="stats must be a SurveyStats"):
        accumulate("stats", good, None)
    assert stats.n_images == 0
    with pytest.raises(ValueError, match="height"):
        SurveyStats.empty(0, 5, EDGES)
    with pytest.raises(ValueError, match="grid"):
        SurveyStats.empty(4, 5, EDGES, grid=0)
    with pytest.raises(ValueError, match="strictly increasing"):
        SurveyStats.empty(4, 5, [1.0, 1.0, 2.0])
    with pytest.raises(ValueError, match="finite"):
        SurveyStats.empty(4, 5, [1.0, np.inf])
    with pytest.raises(ValueError, match="at least 2"):
        SurveyStats.empty(4, 5, [1.0])
    with pytest.raises(ValueError, match="pixel_sum must be a float64 array"):
        SurveyStats(height=4, width=5, grid=1, edges=EDGES, pixel_sum=np.zeros((4, 5)))


def test_memory_estimate():
    stats = SurveyStats.empty(10, 13, EDGES, grid=4)
    assert stats.nbytes == SurveyStats.estimate_nbytes(10, 13, 6, grid=4)
    assert stats.bin_moments.shape == (3, 4, 6, 9)


def test_edges_must_be_distances():
    with pytest.raises(ValueError, match="edges must be >= 0"):
        SurveyStats.empty(2, 2, [-1.0, 1.0, 2.0])


def test_merge_in_place_adds_into_the_first():
    rng = np.random.default_rng(9)
    images = [rng.uniform(0, 1, (4, 5, 3)).astype(np.float32) for _ in range(4)]
    ranges = [rng.uniform(1, 3, (4, 5)).astype(np.float32) for _ in range(4)]
    a, b = gather(images[:2], ranges[:2]), gather(images[2:], ranges[2:])
    expected = merge(a, b)
    merged = merge(a, b, inplace=True)
    assert merged is a and a.n_images == 4
    for name in ("global_sum", "pixel_count", "pixel_sumsq", "bin_moments"):
        np.testing.assert_array_equal(getattr(merged, name), getattr(expected, name))
