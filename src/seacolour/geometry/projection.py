"""Points projected into views: field-of-view coverage, range-map residuals, bounds."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from seacolour.sfm.model import View

__all__ = ["farthest_range", "mesh_coverage", "point_residual", "points_in_view"]


def mesh_coverage(views: Sequence[View], vertices: np.ndarray, max_vertices: int = 20000,
                  seed: int = 0) -> float:
    """Fraction of mesh vertices inside the field of view of at least one view.

    Occlusion is ignored; a random sample of at most ``max_vertices`` vertices is tested
    against at most 200 views spread evenly over ``views``.

    Examples
    --------
    >>> import numpy as np
    >>> from seacolour.sfm.model import Camera, View
    >>> camera = Camera("PINHOLE", 4, 4, (4.0, 4.0, 2.0, 2.0))
    >>> view = View("a.png", camera, np.eye(3), np.zeros(3))  # at the origin, looking along +z
    >>> mesh_coverage([view], np.array([[0.0, 0, 2], [5, 5, 2]]))  # the second is out of view
    0.5
    """
    views = list(views)
    if len(views) > 200:
        views = [views[i] for i in np.linspace(0, len(views) - 1, 200).round().astype(int)]
    vertices = np.asarray(vertices, dtype=np.float64)
    if len(vertices) > max_vertices:
        pick = np.random.default_rng(seed).choice(len(vertices), max_vertices, replace=False)
        vertices = vertices[pick]
    seen = np.zeros(len(vertices), bool)
    for view in views:
        uv, _ = view.project(vertices)
        cam = view.camera
        with np.errstate(invalid="ignore"):
            seen |= ((uv[:, 0] >= 0) & (uv[:, 0] <= cam.width) & (uv[:, 1] >= 0)
                     & (uv[:, 1] <= cam.height))
    return float(seen.mean()) if len(seen) else 0.0


def point_residual(view: View, ranges: np.ndarray, points: np.ndarray, scale: float = 1.0,
                   min_points: int = 5) -> float:
    """Median relative difference of a range map from the SfM points its view observes.

    Each point is projected into the view; the range map's pixel there is compared with the
    camera-to-point distance: ``|range - distance| / distance``. NaN when fewer than
    ``min_points`` points land on known pixels.

    Parameters
    ----------
    view : View
    ranges : numpy.ndarray
        ``(H, W)`` the view's range map (NaN unknown).
    points : numpy.ndarray
        ``(P, 3)`` the points, in the model's frame and units.
    scale : float
        Units of ``ranges`` per model unit.
    min_points : int

    Examples
    --------
    >>> import numpy as np
    >>> from seacolour.sfm.model import Camera, View
    >>> camera = Camera("PINHOLE", 4, 4, (4.0, 4.0, 2.0, 2.0))
    >>> view = View("a.png", camera, np.eye(3), np.zeros(3))  # at the origin, looking along +z
    >>> ranges = np.full((4, 4), 2.1)  # 5% too far
    >>> round(point_residual(view, ranges, np.array([[0.0, 0, 2]]), min_points=1), 6)
    0.05
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    uv, distance = view.project(points)
    h, w = ranges.shape
    with np.errstate(invalid="ignore"):
        ok = ((uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
              & (distance > 0))
    measured = ranges[uv[ok, 1].astype(np.int64), uv[ok, 0].astype(np.int64)] / scale
    distance = distance[ok]
    good = np.isfinite(measured)
    if good.sum() < min_points:
        return float("nan")
    return float(np.median(np.abs(measured[good] - distance[good]) / distance[good]))


def points_in_view(view: View, xyz: np.ndarray) -> np.ndarray:
    """The points that project inside a view's frame (its border included); no range test.

    Parameters
    ----------
    view : View
    xyz : numpy.ndarray
        ``(N, 3)`` world points.

    Returns
    -------
    numpy.ndarray
        ``(K, 3)`` the points of ``xyz`` in front of the camera and inside its frame, in
        order.

    Examples
    --------
    >>> import numpy as np
    >>> from seacolour.sfm.model import Camera, View
    >>> camera = Camera("PINHOLE", 4, 4, (4.0, 4.0, 2.0, 2.0))
    >>> view = View("a.png", camera, np.eye(3), np.zeros(3))  # at the origin, looking along +z
    >>> points_in_view(view, np.array([[0.0, 0, 2], [5, 5, 2], [0, 0, -2]]))
    array([[0., 0., 2.]])
    """
    uv, _ = view.project(xyz)
    cam = view.camera
    with np.errstate(invalid="ignore"):
        inside = ((uv[:, 0] >= 0) & (uv[:, 0] <= cam.width) & (uv[:, 1] >= 0)
                  & (uv[:, 1] <= cam.height))
    return xyz[inside]


def farthest_range(views: Sequence[View], geometry: np.ndarray) -> float:
    """An upper bound on any range: the farthest corner of the geometry's bounding box from a
    camera centre, in model units (0 without geometry or views).

    Parameters
    ----------
    views : sequence of View
    geometry : numpy.ndarray
        ``(N, 3)`` points (mesh vertices or SfM points); non-finite rows are ignored.

    Returns
    -------
    float

    Examples
    --------
    >>> import numpy as np
    >>> from seacolour.sfm.model import Camera, View
    >>> camera = Camera("PINHOLE", 4, 4, (4.0, 4.0, 2.0, 2.0))
    >>> view = View("a.png", camera, np.eye(3), np.zeros(3))  # at the origin, looking along +z
    >>> round(farthest_range([view], np.array([[0.0, 0, 2], [1, 0, 2]])), 6)  # sqrt(5)
    2.236068
    """
    geometry = np.asarray(geometry, dtype=np.float64).reshape(-1, 3)
    geometry = geometry[np.isfinite(geometry).all(axis=1)]
    if len(geometry) == 0 or len(views) == 0:
        return 0.0
    lo, hi = geometry.min(axis=0), geometry.max(axis=0)
    corners = np.array([[(lo, hi)[(k >> i) & 1][i] for i in range(3)] for k in range(8)])
    centres = np.array([v.centre for v in views])
    with np.errstate(all="ignore"):  # absurd coordinates: inf, refused by the caller
        return float(np.linalg.norm(centres[:, None] - corners[None], axis=2).max())
