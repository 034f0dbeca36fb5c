"""Visibility and footprints of seacolour.geometry on a camera over a plane."""

from __future__ import annotations

import numpy as np
import pytest

from seacolour.errors import SeacolourError
from seacolour.geometry import (
    ViewCuller,
    clean_footprint,
    sample_bilinear,
    visible_points,
    visible_samples,
)
from seacolour.sfm.model import Camera, View

CAMERA = Camera("PINHOLE", 8, 6, (8.0, 8.0, 4.0, 3.0))


def _view(name: str, x: float) -> View:
    # Looking down +z from (x, 0, 0) at the plane z = 2.
    return View(name, CAMERA, np.eye(3), np.array([-x, 0.0, 0.0]))


def _plane_points(n: int = 400, seed: int = 0) -> np.ndarray:
    xy = np.random.default_rng(seed).uniform(-3, 3, (n, 2))
    return np.column_stack([xy, np.full(n, 2.0)])


def test_the_culler_sees_what_visible_points_sees():
    points = _plane_points()
    ranges = np.linalg.norm(CAMERA.pixel_rays() * (2.0 / CAMERA.pixel_rays()[..., 2:]), axis=2)
    culler = ViewCuller(points)
    for x in (-1.0, 0.0, 2.5):
        view = _view("v.png", x)
        expected = visible_points(points, view, ranges)
        got = culler.visible(view, ranges)
        assert len(expected[0]) > 10
        np.testing.assert_array_equal(got[0], expected[0])
        np.testing.assert_array_equal(got[1], expected[1])


def test_visible_samples_skips_views_the_loader_refuses_and_reports_each():
    points = _plane_points()
    ranges = np.full((6, 8), 2.0)
    views = [_view("a.png", 0.0), _view("b.png", 1.0), _view("c.png", 2.0)]
    done = []

    def loader(view):
        return None if view.name == "b.png" else (np.zeros((6, 8, 3)), ranges)

    seen = [v.name for v, *_ in visible_samples(views, loader, ViewCuller(points),
                                               lambda n, total: done.append((n, total)))]
    assert seen == ["a.png", "c.png"]
    assert done == [(1, 3), (2, 3), (3, 3)]


def test_visible_samples_refuses_an_image_of_the_wrong_size():
    loader = lambda view: (np.zeros((6, 7, 3)), np.full((6, 8), 2.0))  # noqa: E731
    with pytest.raises(SeacolourError, match="must have shape"):
        list(visible_samples([_view("a.png", 0.0)], loader, ViewCuller(_plane_points())))


def test_a_footprint_touching_an_edge_of_the_surface_is_not_clean():
    ranges = np.full((6, 8), 2.0)
    ranges[:, 5:] = 9.0  # a step: another surface behind
    uv = np.array([[2.0, 3.0], [5.0, 3.0], [5.6, 3.0]])
    assert clean_footprint(ranges, uv, np.full(3, 2.0), 0.02).tolist() == [True, False, False]
    # Within 3x the tolerance of the point's range (0.12 here), a neighbour still counts as
    # its surface (an oblique view of a steep face); beyond it, not.
    ranges[:, 5:] = 2.1
    assert clean_footprint(ranges, uv, np.full(3, 2.0), 0.02).tolist() == [True, True, True]
    ranges[:, 5:] = 2.13
    assert clean_footprint(ranges, uv, np.full(3, 2.0), 0.02).tolist() == [True, False, False]


def test_bilinear_samples_clamp_at_the_border():
    image = np.arange(12.0).reshape(3, 4)
    np.testing.assert_allclose(sample_bilinear(image, [[0.0, 0.0], [4.0, 3.0]]), [0.0, 11.0])
