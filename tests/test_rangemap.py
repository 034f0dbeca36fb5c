"""Depth edges and range inpainting (seacolour.rangemap)."""

import doctest

import numpy as np
import pytest

import seacolour.rangemap as rangemap
from seacolour.rangemap import depth_edges, inpaint_ranges, known_ranges


def _plane(height=96, width=128):
    y, x = np.mgrid[0:height, 0:width]
    return 2.0 + 0.004 * x + 0.002 * y


def test_doctests():
    result = doctest.testmod(rangemap, extraglobs={"np": np})
    assert result.attempted > 0 and result.failed == 0


def test_depth_edges_marks_a_step_and_not_a_slope():
    r = _plane()
    assert not depth_edges(r).any()  # 0.2% per pixel: a slope, not a discontinuity
    r[:, 60:] += 0.5  # a 20% step at column 60
    mask = depth_edges(r, width=2)
    cols = np.flatnonzero(mask.any(axis=0))
    assert cols.tolist() == [57, 58, 59, 60, 61, 62]
    assert mask[:, 57:63].all()


def test_depth_edges_is_scale_free_and_ignores_holes():
    r = _plane()
    r[20:40, 30:70] = 1.2  # a near object
    r[70:80, 90:100] = np.nan
    r[5, 5] = 0.0
    mask = depth_edges(r)
    np.testing.assert_array_equal(depth_edges(r * 0.013), mask)
    # A hole or a zero range is no discontinuity: nothing marked around either.
    assert not mask[65:85, 85:105].any()
    assert not mask[3:8, 3:8].any()
    assert mask[20, 30:70].all() and mask[19, 30:70].all()


def test_depth_edges_threshold():
    r = np.ones((4, 8))
    r[:, 4:] = 1.04
    assert not depth_edges(r).any()
    assert depth_edges(r, threshold=0.03).any()


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_inpaint_keeps_known_and_fills_a_hole_smoothly(dtype):
    truth = _plane(192, 256)
    r = truth.astype(dtype)
    r[60:110, 80:130] = np.nan  # a 50 px hole
    out = inpaint_ranges(r)
    assert out.dtype == dtype
    known = np.isfinite(r)
    np.testing.assert_array_equal(out[known], r[known])
    assert np.isfinite(out).all()
    # Inside the hole the fill stays between the ranges around it and close to the plane.
    hole = ~known
    assert np.abs(out[hole] - truth[hole]).max() < 0.02 * truth[hole].mean()
    # No step at the border: neighbours across it differ like neighbours elsewhere.
    step = np.abs(np.diff(out.astype(np.float64), axis=1))
    assert step.max() < 3 * np.abs(np.diff(truth, axis=1)).max() + 1e-3


def test_inpaint_treats_zero_negative_and_inf_as_unknown():
    r = np.full((8, 8), 3.0)
    r[2, 2], r[3, 3], r[4, 4] = 0.0, -1.0, np.inf
    out = inpaint_ranges(r)
    np.testing.assert_allclose(out, 3.0, rtol=1e-6)


def test_inpaint_unknown_mask_refills_edges():
    r = np.full((40, 40), 2.0)
    r[:, 20:] = 4.0
    r[:, 19:21] = 3.0  # a smeared silhouette
    edges = depth_edges(r, width=1)
    out = inpaint_ranges(r, unknown=edges)
    np.testing.assert_array_equal(out[~edges], r[~edges])
    assert (out[edges] >= 2.0).all() and (out[edges] <= 4.0).all()


def test_inpaint_all_unknown_and_single_known():
    r = np.full((16, 20), np.nan)
    np.testing.assert_array_equal(np.isnan(inpaint_ranges(r)), True)
    r[3, 7] = 5.0
    np.testing.assert_allclose(inpaint_ranges(r), 5.0, rtol=1e-6)
    assert known_ranges(inpaint_ranges(r)).all()


def test_bad_input_raises():
    with pytest.raises(ValueError, match="range_map"):
        depth_edges(np.ones(5))
    with pytest.raises(ValueError, match="threshold"):
        depth_edges(np.ones((3, 3)), threshold=0.0)
    with pytest.raises(ValueError, match="width"):
        depth_edges(np.ones((3, 3)), width=-1)
    with pytest.raises(ValueError, match="range_map"):
        inpaint_ranges(np.ones((0, 3)))
    with pytest.raises(ValueError, match="unknown"):
        inpaint_ranges(np.ones((3, 3)), unknown=np.ones((2, 2), bool))
