"""Which surface points a view sees: the range test, and culling it for many points.

A point is seen by a view when it projects into the frame and the view's range map agrees
with its distance (:func:`visible_points`; the range test rejects occluded points).
:class:`ViewCuller` answers the same question for many points and views, skipping per view
the spatial tiles that cannot pass it; :func:`visible_samples` streams a set of views through
a culler.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence

import numpy as np

from seacolour.errors import SeacolourError
from seacolour.progress import Progress
from seacolour.sfm.model import View

_DISTORTION_FREE = ("SIMPLE_PINHOLE", "PINHOLE")
RANGE_TOLERANCE = 0.02
"""Relative range agreement for a point to count as seen: ``|map - distance| <= 2% distance``."""

ImageLoader = Callable[[View], "tuple[np.ndarray, np.ndarray] | None"]
"""``loader(view)`` returns ``(image (H, W, 3), ranges (H, W))`` or ``None`` to skip it."""

_TILE_POINTS = 512  # mean points per culling tile

__all__ = ["RANGE_TOLERANCE", "ImageLoader", "ViewCuller", "visible_points", "visible_samples"]


def visible_points(points: np.ndarray, view: View, ranges: np.ndarray,
                   tolerance: float = RANGE_TOLERANCE) -> tuple[np.ndarray, np.ndarray]:
    """The points a view sees, and where.

    A point is seen when it projects inside the frame and the view's range map at the nearest
    pixel agrees with the point's distance to the camera within ``tolerance`` (relative); an
    unknown range (NaN) counts as not seen. The range test is what rejects occluded points: a
    point behind another surface is farther away than the range the pixel records. With lens
    distortion, points that project into the frame only because the distortion model folds
    back beyond its valid radius are rejected too.

    Parameters
    ----------
    points : numpy.ndarray
        ``(N, 3)`` world positions.
    view : View
    ranges : numpy.ndarray
        ``(H, W)`` range map of the view (Euclidean metres, NaN = unknown).
    tolerance : float
        Relative range agreement (default 2%).

    Returns
    -------
    index : numpy.ndarray
        ``(K,)`` int64 indices of the points seen, ascending.
    uv : numpy.ndarray
        ``(K, 2)`` their pixel coordinates (COLMAP convention).

    Examples
    --------
    >>> import numpy as np
    >>> from seacolour.sfm.model import Camera, View
    >>> camera = Camera("PINHOLE", 4, 4, (4.0, 4.0, 2.0, 2.0))
    >>> view = View("a.png", camera, np.eye(3), np.zeros(3))  # at the origin, looking along +z
    >>> points = np.array([[0.0, 0, 2], [0, 0, 3]])  # the second is behind the first
    >>> index, uv = visible_points(points, view, np.full((4, 4), 2.0))
    >>> index, uv
    (array([0]), array([[2., 2.]]))
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise SeacolourError(f"points must have shape (N, 3), got {points.shape}")
    ranges = np.asarray(ranges)
    height, width = view.camera.height, view.camera.width
    if ranges.shape != (height, width):
        raise SeacolourError(f"ranges must have the camera's shape {(height, width)}, "
                             f"got {ranges.shape}")
    if not tolerance > 0:
        raise SeacolourError(f"tolerance must be positive, got {tolerance!r}")
    uv, distance = view.project(points)
    with np.errstate(invalid="ignore"):
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    index = np.flatnonzero(inside)
    uv = uv[index]
    # Pixel [i, j] covers u in [j, j + 1), v in [i, i + 1): flooring gives the nearest centre.
    cols = np.minimum(uv[:, 0].astype(np.int64), width - 1)
    rows = np.minimum(uv[:, 1].astype(np.int64), height - 1)
    recorded = ranges[rows, cols].astype(np.float64)
    d = distance[index]
    with np.errstate(invalid="ignore"):
        agree = np.abs(recorded - d) <= tolerance * d  # NaN compares False: unknown = unseen
    index, uv = index[agree], uv[agree]
    if view.camera.model not in _DISTORTION_FREE and len(index):
        # Radial distortion polynomials fold back beyond their valid radius, so a point far
        # outside the field of view can land inside the frame. Undistorting its pixel then
        # gives another ray than the point's own: keep only points whose ray round-trips to
        # within half a pixel (the first parameter of every COLMAP model is a focal length).
        cam = view.to_camera(points[index])
        back = view.camera.cam_from_img(uv)
        slack = 0.5 / float(view.camera.params[0])
        ok = (np.abs(back - cam[:, :2] / cam[:, 2:3]) <= slack).all(axis=1)
        index, uv = index[ok], uv[ok]
    return index, uv


def visible_samples(views: Sequence[View], image_loader: ImageLoader, culler: ViewCuller,
                    progress: Progress | None = None) -> Iterator[tuple]:
    """Stream the views: ``(view, image, ranges, index, uv)`` of the points each one sees.

    Views the loader returns None for are skipped; ``progress(done, len(views))`` is called
    after each view (after the caller has used what was yielded for it).

    Examples
    --------
    >>> import numpy as np
    >>> from seacolour.sfm.model import Camera, View
    >>> camera = Camera("PINHOLE", 4, 4, (4.0, 4.0, 2.0, 2.0))
    >>> view = View("a.png", camera, np.eye(3), np.zeros(3))  # at the origin, looking along +z
    >>> points = np.array([[0.0, 0, 2], [0, 0, 3]])
    >>> def loader(view):
    ...     return np.full((4, 4, 3), 0.5), np.full((4, 4), 2.0)
    >>> [(v.name, index.tolist()) for v, image, ranges, index, uv
    ...  in visible_samples([view], loader, ViewCuller(points))]
    [('a.png', [0])]
    """
    views = list(views)
    for done, view in enumerate(views, start=1):
        loaded = image_loader(view)
        if loaded is not None:
            image, ranges = loaded
            image = np.asarray(image)
            expected = (view.camera.height, view.camera.width, 3)
            if image.shape != expected:
                raise SeacolourError(f"image of {view.name} must have shape {expected}, "
                                     f"got {image.shape}")
            index, uv = culler.visible(view, ranges)
            yield view, image, ranges, index, uv
        if progress is not None:
            progress(done, len(views))


class ViewCuller:
    """:func:`visible_points` for many points and views, with culling.

    The points are grouped once into spatial tiles (a regular voxel grid, about 512 points per
    tile); per view, only the tiles whose bounding sphere meets the camera's view cone and
    the span of ranges in its range map are handed to ``visible_points``. A survey image sees
    a small part of the surface, so this saves most of the projection work; the result is
    exactly that of ``visible_points`` on all points (culling is conservative).

    Parameters
    ----------
    points : numpy.ndarray
        ``(N, 3)`` world positions.
    tolerance : float
        Relative range agreement for visibility (default 2%).

    Examples
    --------
    >>> import numpy as np
    >>> from seacolour.sfm.model import Camera, View
    >>> camera = Camera("PINHOLE", 4, 4, (4.0, 4.0, 2.0, 2.0))
    >>> view = View("a.png", camera, np.eye(3), np.zeros(3))  # at the origin, looking along +z
    >>> points = np.array([[0.0, 0, 2], [0, 0, 3], [0, 0, -2]])  # seen, hidden, behind
    >>> culler = ViewCuller(points)
    >>> culler.visible(view, np.full((4, 4), 2.0))
    (array([0]), array([[2., 2.]]))
    """

    def __init__(self, points: np.ndarray, tolerance: float = RANGE_TOLERANCE) -> None:
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3 or not np.isfinite(points).all():
            raise SeacolourError(f"points must be a finite (N, 3) array, got shape {points.shape}")
        if not tolerance > 0:
            raise SeacolourError(f"tolerance must be positive, got {tolerance!r}")
        self.tolerance = float(tolerance)
        self.n_points = len(points)
        if not len(points):
            self._order = np.zeros(0, np.int64)
            self._points = points
            self._starts = np.zeros(1, np.int64)
            self._centres = np.zeros((0, 3))
            self._radii = np.zeros(0)
            return
        lo, hi = points.min(axis=0), points.max(axis=0)
        extent = np.maximum(hi - lo, 1e-12)
        tiles = max(1.0, len(points) / _TILE_POINTS)
        # Survey surfaces are 2.5D: size the cells on the two largest extents.
        big = np.sort(extent)[-2:]
        cell = max(math.sqrt(big[0] * big[1] / tiles), float(extent.max()) / 4096.0)
        ijk = np.minimum(((points - lo) / cell).astype(np.int64), 1 << 20)
        key = (ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2]
        order = np.argsort(key, kind="stable")
        key = key[order]
        starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
        self._order = order
        self._points = points[order]
        self._starts = np.r_[starts, len(points)].astype(np.int64)
        sizes = np.diff(self._starts)
        tile = np.repeat(np.arange(len(sizes)), sizes)
        centres = np.empty((len(sizes), 3))
        for k in range(3):
            centres[:, k] = np.bincount(tile, weights=self._points[:, k]) / sizes
        dist = np.linalg.norm(self._points - centres[tile], axis=1)
        radii = np.zeros(len(sizes))
        np.maximum.at(radii, tile, dist)
        self._centres = centres
        self._radii = radii * (1.0 + 1e-9) + 1e-12
        self._half_angle: dict = {}

    @property
    def n_tiles(self) -> int:
        return len(self._radii)

    def _cone(self, view: View) -> float:
        """Half-angle of a cone around the optical axis that holds every pixel's ray."""
        cam = view.camera
        cached = self._half_angle.get(cam)
        if cached is not None:
            return cached
        n = 16
        edge = np.linspace(0.0, 1.0, n + 1)
        border = np.concatenate([
            np.column_stack([edge * cam.width, np.zeros(n + 1)]),
            np.column_stack([edge * cam.width, np.full(n + 1, float(cam.height))]),
            np.column_stack([np.zeros(n + 1), edge * cam.height]),
            np.column_stack([np.full(n + 1, float(cam.width)), edge * cam.height])])
        try:
            xy = cam.cam_from_img(border)
            angle = float(np.max(np.arctan(np.hypot(xy[:, 0], xy[:, 1]))))
        except Exception:  # a camera model pycolmap cannot invert: do not cull by angle
            angle = math.pi
        # A degree of slack; wide or odd lenses (or NaN) switch the angle test off.
        angle = angle + math.radians(1.0) if np.isfinite(angle) else math.pi
        if angle >= math.radians(85.0):
            angle = math.pi
        self._half_angle[cam] = angle
        return angle

    def candidates(self, view: View, ranges: np.ndarray) -> np.ndarray:
        """Indices (into the tile-sorted points) that may be visible in ``view``."""
        if not self.n_tiles:
            return np.zeros(0, np.int64)
        with np.errstate(invalid="ignore"):
            known = ranges[np.isfinite(ranges) & (ranges > 0)]
        if not known.size:
            return np.zeros(0, np.int64)
        near = float(known.min()) * (1.0 - self.tolerance)
        far = float(known.max()) * (1.0 + self.tolerance)
        cam = view.to_camera(self._centres)
        dist = np.linalg.norm(cam, axis=1)
        r = self._radii
        keep = (dist + r >= near) & (dist - r <= far)
        alpha = self._cone(view)
        if alpha < math.pi:
            inside = dist <= r
            with np.errstate(invalid="ignore", divide="ignore"):
                theta = np.arccos(np.clip(cam[:, 2] / dist, -1.0, 1.0))
                spread = np.arcsin(np.clip(r / dist, 0.0, 1.0))
            keep &= inside | (theta - spread <= alpha)
        tiles = np.flatnonzero(keep)
        if not len(tiles):
            return np.zeros(0, np.int64)
        starts = self._starts[tiles]
        sizes = self._starts[tiles + 1] - starts
        # Concatenated aranges of the kept tiles, without a Python loop.
        offsets = np.repeat(starts - np.r_[0, np.cumsum(sizes)[:-1]], sizes)
        return np.arange(int(sizes.sum()), dtype=np.int64) + offsets

    def visible(self, view: View, ranges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The points ``view`` sees, as :func:`visible_points` gives them.

        Returns
        -------
        index : numpy.ndarray
            ``(K,)`` int64 indices into the points given to the constructor, ascending.
        uv : numpy.ndarray
            ``(K, 2)`` pixel coordinates.
        """
        ranges = np.asarray(ranges)
        shape = (view.camera.height, view.camera.width)
        if ranges.shape != shape:
            raise SeacolourError(f"ranges must have the camera's shape {shape}, got {ranges.shape}")
        cand = self.candidates(view, ranges)
        if not len(cand):
            return np.zeros(0, np.int64), np.zeros((0, 2))
        local, uv = visible_points(self._points[cand], view, ranges, self.tolerance)
        index = self._order[cand[local]]
        ascending = np.argsort(index, kind="stable")
        return index[ascending], uv[ascending]
