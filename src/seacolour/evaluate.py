"""Cross-view consistency metrics: how alike overlapping images see the same surface.

Bryson et al. (Sec. IV) judge a correction by back-projecting every image onto the surface
model and measuring the variance of the intensities that different images record for the same
surface patch: depth-dependent attenuation makes a patch seen from several ranges look
different in each image (high variance); a good correction makes them agree. This module turns
that into numbers:

* surface points are sampled on the mesh (:func:`sample_surface_points`), or, without a mesh,
  back-projected from random pixels of known range (:func:`backproject_points`);
* images are streamed one at a time (:func:`accumulate_view`): each projects all points, keeps
  the ones inside its frame whose distance agrees with its own range map (so occluded points
  are rejected), samples itself bilinearly there and adds the samples to per-point, per-channel
  running sums (:class:`PointStats`). Memory depends on the number of points, never on the
  number of images, and the sums of separate runs simply add up;
* :func:`inconsistency_index` reduces the sums to one scale-free number per channel: the mean
  within-point variance over the total variance of the same samples;
* with ground truth, :func:`albedo_r2` scores how much of the true albedo an image set explains
  up to a per-channel affine map, and :func:`colour_cast` how far the channel means are apart.

The per-point sums are kept public so that the same sampling can drive per-surface-region
variance maps (the paper's Fig. 9): aggregate ``PointStats`` by the face index that
:func:`sample_surface_points` returns.

:func:`evaluate_survey` is the file-reading orchestration on top.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from seacolour.errors import SeacolourError
from seacolour.progress import Progress
from seacolour.sfm.mesh import check_mesh
from seacolour.sfm.model import View
from seacolour.survey.contract import files_by_stem
from seacolour.survey.io import (
    IMAGE_SUFFIXES,
    RANGE_SUFFIXES,
    ImageOptions,
    SurveyError,
    read_image,
    read_range,
)

CHANNELS = ("R", "G", "B")
_DISTORTION_FREE = ("SIMPLE_PINHOLE", "PINHOLE")
NO_SPREAD = 1e-10
"""Variance of all samples below which an image set counts as constant (not scorable)."""
log = logging.getLogger(__name__)
RANGE_TOLERANCE = 0.02
"""Relative range agreement for a point to count as seen: ``|map - distance| <= 2% distance``."""

__all__ = [
    "CHANNELS",
    "RANGE_TOLERANCE",
    "AlbedoSums",
    "ChannelSums",
    "PointStats",
    "accumulate_view",
    "albedo_r2",
    "backproject_points",
    "colour_cast",
    "evaluate_survey",
    "inconsistency_index",
    "sample_bilinear",
    "sample_surface_points",
    "visible_points",
]


# --------------------------------------------------------------------------------------------
# Surface points
# --------------------------------------------------------------------------------------------

def _generator(rng: np.random.Generator | int | None) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is None or isinstance(rng, (int, np.integer)):
        return np.random.default_rng(rng)
    raise SeacolourError(f"rng must be a numpy Generator, an int seed or None, got {rng!r}")


def _check_count(name: str, n: int) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise SeacolourError(f"{name} must be a positive integer, got {n!r}")
    return int(n)


def sample_surface_points(vertices: np.ndarray, faces: np.ndarray, n: int,
                          rng: np.random.Generator | int | None = None
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Draw points uniformly over the area of a triangle mesh.

    Parameters
    ----------
    vertices : numpy.ndarray
        ``(V, 3)`` vertex positions.
    faces : numpy.ndarray
        ``(F, 3)`` vertex indices.
    n : int
        Number of points.
    rng : numpy.random.Generator or int or None
        Random generator or seed.

    Returns
    -------
    points : numpy.ndarray
        ``(n, 3)`` float64 positions.
    face : numpy.ndarray
        ``(n,)`` int64 index of the face each point lies on (for per-face statistics).

    Raises
    ------
    ValueError
        For malformed arrays, ``n < 1`` or a mesh of zero area.
    """
    vertices, faces = check_mesh(vertices, faces)
    n = _check_count("n", n)
    rng = _generator(rng)
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    areas = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    total = areas.sum()
    if not total > 0:
        raise SeacolourError("faces: the mesh has zero surface area")
    face = rng.choice(len(faces), size=n, p=areas / total).astype(np.int64)
    # Uniform barycentric coordinates: the square root makes the density flat over the triangle
    # instead of piling up at vertex a.
    s = np.sqrt(rng.random(n))
    r = rng.random(n)
    wa, wb, wc = 1.0 - s, s * (1.0 - r), s * r
    points = wa[:, None] * a[face] + wb[:, None] * b[face] + wc[:, None] * c[face]
    return points, face


def backproject_points(views: Sequence[View],
                       range_maps_loader: Callable[[View], np.ndarray | None], n: int,
                       rng: np.random.Generator | int | None = None
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Surface points from random pixels of known range, when there is no mesh.

    Each range map is loaded once. The ``n`` points are shared evenly over the views; a view
    with no range map or too few known pixels passes its unused share on to the later views.
    A pixel ``[i, j]`` becomes ``centre + range * ray`` with the world ray through its centre
    ``(u, v) = (j + 0.5, i + 0.5)``.

    Parameters
    ----------
    views : sequence of View
        Registered views.
    range_maps_loader : callable
        ``range_maps_loader(view)`` returns that view's ``(H, W)`` range map (NaN = unknown),
        or ``None`` if it has none.
    n : int
        Number of points wanted.
    rng : numpy.random.Generator or int or None
        Random generator or seed.

    Returns
    -------
    points : numpy.ndarray
        ``(M, 3)`` float64 world positions, ``M <= n`` (less only if the maps hold fewer known
        pixels).
    view_index : numpy.ndarray
        ``(M,)`` int64 index into ``views`` of the view each point was taken from.

    Raises
    ------
    ValueError
        If ``n < 1``, a range map's shape does not match its camera, or no view has a pixel of
        known range.
    """
    n = _check_count("n", n)
    views = list(views)
    if not views:
        raise SeacolourError("views must not be empty")
    rng = _generator(rng)
    chunks: list[np.ndarray] = []
    sources: list[np.ndarray] = []
    remaining = n
    for index, view in enumerate(views):
        if remaining == 0:
            break
        quota = math.ceil(remaining / (len(views) - index))
        ranges = range_maps_loader(view)
        if ranges is None:
            continue
        ranges = np.asarray(ranges)
        cam = view.camera
        if ranges.shape != (cam.height, cam.width):
            raise SeacolourError(f"range map of {view.name} has shape {ranges.shape}, expected "
                                 f"{(cam.height, cam.width)} from its camera")
        flat = ranges.reshape(-1)
        with np.errstate(invalid="ignore"):
            known = np.flatnonzero(np.isfinite(flat) & (flat > 0))
        if len(known) == 0:
            continue
        pick = known[rng.choice(len(known), size=min(quota, len(known)), replace=False)]
        rows, cols = np.divmod(pick, cam.width)
        uv = np.column_stack([cols + 0.5, rows + 0.5])
        # Rays only for the chosen pixels: a full world_rays() grid would cost far more.
        rays = np.column_stack([cam.cam_from_img(uv), np.ones(len(uv))])
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        rays = rays @ view.rotation  # camera to world: R^T applied to row vectors
        chunks.append(view.centre + flat[pick].astype(np.float64)[:, None] * rays)
        sources.append(np.full(len(pick), index, dtype=np.int64))
        remaining -= len(pick)
    if not chunks:
        raise SeacolourError("range_maps_loader: no view has a pixel of known range")
    return np.concatenate(chunks), np.concatenate(sources)


# --------------------------------------------------------------------------------------------
# Streaming per-point statistics
# --------------------------------------------------------------------------------------------

@dataclass(eq=False)
class PointStats:
    """Running per-point, per-channel sums of the samples the images record at each point.

    Sums (not means) are kept so that statistics of separate runs, or of the points on one
    mesh face, combine by plain addition.

    Attributes
    ----------
    count : numpy.ndarray
        ``(N,)`` int64 number of images that saw each point (all channels are sampled
        together, so one count serves every channel).
    sum : numpy.ndarray
        ``(N, C)`` float64 sum of the samples.
    sumsq : numpy.ndarray
        ``(N, C)`` float64 sum of the squared samples.
    """

    count: np.ndarray
    sum: np.ndarray
    sumsq: np.ndarray

    def __post_init__(self) -> None:
        self.count = np.asarray(self.count, dtype=np.int64)
        self.sum = np.asarray(self.sum, dtype=np.float64)
        self.sumsq = np.asarray(self.sumsq, dtype=np.float64)
        if self.count.ndim != 1:
            raise SeacolourError(f"count must be a 1-D array, got shape {self.count.shape}")
        expected = (len(self.count), self.sum.shape[1] if self.sum.ndim == 2 else -1)
        if self.sum.shape != expected or self.sumsq.shape != expected:
            raise SeacolourError(f"sum and sumsq must both have shape (N, C) with N = "
                                 f"{len(self.count)}, got {self.sum.shape} and {self.sumsq.shape}")

    @classmethod
    def zeros(cls, n_points: int, channels: int = 3) -> PointStats:
        """Empty statistics for ``n_points`` points."""
        if isinstance(n_points, bool) or not isinstance(n_points, (int, np.integer)) \
                or n_points < 0:
            raise SeacolourError(f"n_points must be a non-negative integer, got {n_points!r}")
        _check_count("channels", channels)
        return cls(np.zeros(n_points, np.int64), np.zeros((n_points, channels)),
                   np.zeros((n_points, channels)))

    def __len__(self) -> int:
        return len(self.count)

    @property
    def channels(self) -> int:
        return self.sum.shape[1]

    def add(self, index: np.ndarray, samples: np.ndarray) -> None:
        """Add one sample per listed point (in place).

        Parameters
        ----------
        index : numpy.ndarray
            ``(K,)`` point indices, each at most once (one image sees a point once).
        samples : numpy.ndarray
            ``(K, C)`` values.
        """
        index = np.asarray(index, dtype=np.int64)
        samples = np.asarray(samples, dtype=np.float64)
        if samples.shape != (len(index), self.channels):
            raise SeacolourError(f"samples must have shape {(len(index), self.channels)}, "
                                 f"got {samples.shape}")
        # Plain fancy-index updates are only right for unique indices; that holds per image.
        self.count[index] += 1
        self.sum[index] += samples
        self.sumsq[index] += samples * samples

    def __add__(self, other: PointStats) -> PointStats:
        if not isinstance(other, PointStats):
            return NotImplemented
        if self.sum.shape != other.sum.shape:
            raise SeacolourError(f"cannot add PointStats of shapes {self.sum.shape} and "
                                 f"{other.sum.shape}")
        return PointStats(self.count + other.count, self.sum + other.sum,
                          self.sumsq + other.sumsq)

    def mean(self) -> np.ndarray:
        """``(N, C)`` mean sample per point (NaN where unseen)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.sum / self.count[:, None]

    def variance(self, ddof: int = 1) -> np.ndarray:
        """``(N, C)`` variance across views per point (NaN where ``count <= ddof``)."""
        n = self.count[:, None].astype(np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            ss = self.sumsq - self.sum * self.sum / n
            # Cancellation can leave a tiny negative residue for perfectly consistent points.
            var = np.maximum(ss, 0.0) / (n - ddof)
        return np.where(n > ddof, var, np.nan)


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


def bilinear_corners(uv: np.ndarray, height: int, width: int
                     ) -> tuple[np.ndarray, ...]:
    """The four pixels around each ``(u, v)`` and the weights between them.

    Returns ``x0, y0, x1, y1`` (int64 columns and rows, edge-clamped) and ``fx, fy`` (the
    fractional offsets from ``x0, y0``); pixel centres are at ``(j + 0.5, i + 0.5)``.
    """
    x = np.clip(uv[:, 0] - 0.5, 0.0, width - 1.0)
    y = np.clip(uv[:, 1] - 0.5, 0.0, height - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.int64), max(width - 2, 0))
    y0 = np.minimum(np.floor(y).astype(np.int64), max(height - 2, 0))
    x1 = np.minimum(x0 + 1, width - 1)
    y1 = np.minimum(y0 + 1, height - 1)
    return x0, y0, x1, y1, x - x0, y - y0


def sample_bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinearly interpolate an image at pixel coordinates.

    Parameters
    ----------
    image : numpy.ndarray
        ``(H, W, C)`` (or ``(H, W)``) array.
    uv : numpy.ndarray
        ``(K, 2)`` COLMAP pixel coordinates; the centre of pixel ``[i, j]`` is
        ``(j + 0.5, i + 0.5)``. Coordinates within half a pixel of the border take the edge
        pixels (clamped).

    Returns
    -------
    numpy.ndarray
        ``(K, C)`` (or ``(K,)``) float64 values.
    """
    image = np.asarray(image)
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    if image.ndim not in (2, 3):
        raise SeacolourError(f"image must have shape (H, W) or (H, W, C), got {image.shape}")
    x0, y0, x1, y1, fx, fy = bilinear_corners(uv, *image.shape[:2])
    if image.ndim == 3:
        fx = fx[:, None]
        fy = fy[:, None]
    top = image[y0, x0] * (1.0 - fx) + image[y0, x1] * fx
    bottom = image[y1, x0] * (1.0 - fx) + image[y1, x1] * fx
    return (top * (1.0 - fy) + bottom * fy).astype(np.float64)


def accumulate_view(stats: PointStats, points: np.ndarray, view: View, image: np.ndarray,
                    ranges: np.ndarray, tolerance: float = RANGE_TOLERANCE) -> int:
    """Add one image's samples at the points it sees to ``stats`` (in place).

    Parameters
    ----------
    stats : PointStats
        Running sums for ``points`` (updated).
    points : numpy.ndarray
        ``(N, 3)`` world positions.
    view : View
        The image's pose and camera.
    image : numpy.ndarray
        ``(H, W, C)`` evaluated image, the camera's size.
    ranges : numpy.ndarray
        ``(H, W)`` range map of the view (NaN = unknown).
    tolerance : float
        Relative range agreement for visibility (see :func:`visible_points`).

    Returns
    -------
    int
        Number of points the image saw.
    """
    image = np.asarray(image)
    if len(stats) != len(points):
        raise SeacolourError(f"stats holds {len(stats)} points but points has {len(points)}")
    expected = (view.camera.height, view.camera.width, stats.channels)
    if image.shape != expected:
        raise SeacolourError(f"image must have shape {expected}, got {image.shape}")
    index, uv = visible_points(points, view, ranges, tolerance)
    stats.add(index, sample_bilinear(image, uv))
    return len(index)


def _channel_dict(values: np.ndarray) -> dict[str, float]:
    out = {name: float(v) for name, v in zip(CHANNELS, values, strict=True)}
    out["mean"] = float(np.mean(values))
    return out


def inconsistency_index(point_stats: PointStats, min_views: int = 3
                        ) -> tuple[dict[str, float], int]:
    """Scale-free inconsistency of overlapping images: within-point over total variance.

    Per channel, over the points seen by at least ``min_views`` images::

        index = mean over points of var_views(point)  /  var(all samples of those points)

    where ``var_views`` is the unbiased (``ddof=1``) variance of one point's samples across
    the images that saw it. 0 means every image records the same value at each point; about 1
    means samples of one point agree no better than samples of different points (the images
    carry no consistent surface texture). A gain or offset applied to every image cancels.

    Parameters
    ----------
    point_stats : PointStats
        Accumulated sums with 3 channels (R, G, B).
    min_views : int
        Fewest images a point must be seen in to count (>= 2).

    Returns
    -------
    index : dict
        ``{"R", "G", "B", "mean"}``: per-channel indices and their mean.
    kept : int
        Number of points used.

    Raises
    ------
    ValueError
        If a channel's samples have no spread (variance below ``NO_SPREAD``): a constant
        image set would otherwise score a perfect 0.
    """
    if not isinstance(point_stats, PointStats):
        raise SeacolourError(f"point_stats must be a PointStats, got {type(point_stats).__name__}")
    if point_stats.channels != len(CHANNELS):
        raise SeacolourError(f"point_stats must have 3 channels (R, G, B), got "
                             f"{point_stats.channels}")
    if isinstance(min_views, bool) or not isinstance(min_views, (int, np.integer)) \
            or min_views < 2:
        raise SeacolourError(f"min_views must be an integer >= 2, got {min_views!r}")
    keep = point_stats.count >= min_views
    kept = int(keep.sum())
    if kept == 0:
        return _channel_dict(np.full(3, np.nan)), 0
    count = point_stats.count[keep].astype(np.float64)
    sums = point_stats.sum[keep]
    sumsq = point_stats.sumsq[keep]
    within = PointStats(point_stats.count[keep], sums, sumsq).variance(ddof=1).mean(axis=0)
    n = count.sum()
    total = np.maximum(sumsq.sum(axis=0) - sums.sum(axis=0) ** 2 / n, 0.0) / n
    # A set without spread is not consistent but destroyed (a constant or black image):
    # refuse to score it, where 0 would rank it best.
    flat = total <= NO_SPREAD
    if flat.any():
        names = ", ".join(c for c, f in zip(CHANNELS, flat, strict=True) if f)
        raise SeacolourError(f"the samples have no spread in channel {names} (a constant image "
                             "cannot be scored for consistency)")
    return _channel_dict(within / total), kept


# --------------------------------------------------------------------------------------------
# Ground-truth scores
# --------------------------------------------------------------------------------------------

@dataclass(eq=False)
class AlbedoSums:
    """Streaming sufficient statistics of a per-channel regression of images on true albedo.

    Attributes (all ``(C,)`` float64): ``n`` pixels used, ``sx``/``sxx`` sums of albedo and
    its square, ``sy``/``syy`` of the image and its square, ``sxy`` of their product.
    """

    n: np.ndarray
    sx: np.ndarray
    sy: np.ndarray
    sxx: np.ndarray
    syy: np.ndarray
    sxy: np.ndarray

    @classmethod
    def zeros(cls, channels: int = 3) -> AlbedoSums:
        _check_count("channels", channels)
        return cls(*(np.zeros(channels) for _ in range(6)))

    def add(self, image: np.ndarray, albedo: np.ndarray) -> int:
        """Add the pixels of one image and its true albedo (in place).

        Pixels whose albedo is not finite in every channel, or is 0 in every channel (rays
        that missed the scene), are left out. Returns the number of pixels used.
        """
        image = np.asarray(image)
        albedo = np.asarray(albedo)
        channels = len(self.n)
        if image.ndim != 3 or image.shape[2] != channels:
            raise SeacolourError(f"image must have shape (H, W, {channels}), got {image.shape}")
        if albedo.shape != image.shape:
            raise SeacolourError(f"albedo must have the image's shape {image.shape}, "
                                 f"got {albedo.shape}")
        x = albedo.reshape(-1, channels)
        y = image.reshape(-1, channels)
        # Channel by channel: reductions along a length-3 axis are slow on 1.4M pixels.
        with np.errstate(invalid="ignore", over="ignore"):
            valid = np.isfinite(sum(x[:, c] for c in range(channels)))  # NaN/inf anywhere
            valid &= sum(np.abs(x[:, c]) for c in range(channels)) > 0
            if not np.isfinite(y).all():
                valid &= np.isfinite(sum(y[:, c] for c in range(channels)))
        used = int(valid.sum())
        self.n += used
        if used < len(x):
            x = x[valid]
            y = y[valid]
        # One contiguous float64 vector per channel: BLAS dot products are several times faster
        # than reductions over the interleaved (N, 3) array.
        for c in range(channels):
            xc = x[:, c].astype(np.float64)
            yc = y[:, c].astype(np.float64)
            self.sx[c] += xc.sum()
            self.sy[c] += yc.sum()
            self.sxx[c] += xc @ xc
            self.syy[c] += yc @ yc
            self.sxy[c] += xc @ yc
        return used


def albedo_r2(sums: AlbedoSums) -> dict[str, float]:
    """R² of the affine least-squares fit of image values to the true albedo, per channel.

    For a simple affine fit R² is the squared correlation of image and albedo, so it does not
    matter which is regressed on which; 1 means the images are an exact per-channel
    gain-and-offset of the albedo.

    Parameters
    ----------
    sums : AlbedoSums
        Sums over all pixels of all images.

    Returns
    -------
    dict
        ``{"R", "G", "B", "mean"}``; a channel with no variance (or no pixels) scores 0.0.
    """
    if not isinstance(sums, AlbedoSums):
        raise SeacolourError(f"sums must be an AlbedoSums, got {type(sums).__name__}")
    if len(sums.n) != len(CHANNELS):
        raise SeacolourError(f"sums must have 3 channels (R, G, B), got {len(sums.n)}")
    n = np.maximum(sums.n, 1.0)
    cxx = sums.sxx - sums.sx ** 2 / n
    cyy = sums.syy - sums.sy ** 2 / n
    cxy = sums.sxy - sums.sx * sums.sy / n
    with np.errstate(invalid="ignore", divide="ignore"):
        # A relative floor: cancellation leaves ~1e-16 of the raw sums in a constant channel.
        ok = (cxx > 1e-12 * sums.sxx) & (cyy > 1e-12 * sums.syy) & (sums.n > 1)
        r2 = np.where(ok, cxy ** 2 / (cxx * cyy), 0.0)
    return _channel_dict(np.clip(r2, 0.0, 1.0))


@dataclass(eq=False)
class ChannelSums:
    """Streaming per-channel sums of image values: ``n`` pixels and ``total`` ``(C,)``."""

    n: int
    total: np.ndarray

    @classmethod
    def zeros(cls, channels: int = 3) -> ChannelSums:
        _check_count("channels", channels)
        return cls(0, np.zeros(channels))

    def add(self, image: np.ndarray) -> None:
        """Add every pixel of one ``(H, W, C)`` image (in place)."""
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != len(self.total):
            raise SeacolourError(f"image must have shape (H, W, {len(self.total)}), "
                                 f"got {image.shape}")
        flat = image.reshape(-1, image.shape[2])
        self.n += len(flat)
        self.total += [flat[:, c].sum(dtype=np.float64) for c in range(flat.shape[1])]


def colour_cast(sums: ChannelSums) -> float:
    """Spread of the channel means relative to their mean: ``(max - min) / mean``.

    0 for a grey-balanced image set; a black set (mean 0) also scores 0.
    """
    if not isinstance(sums, ChannelSums):
        raise SeacolourError(f"sums must be a ChannelSums, got {type(sums).__name__}")
    if sums.n == 0:
        raise SeacolourError("sums holds no pixels")
    means = sums.total / sums.n
    centre = means.mean()
    return float((means.max() - means.min()) / centre) if centre > 0 else 0.0


# --------------------------------------------------------------------------------------------
# File orchestration
# --------------------------------------------------------------------------------------------

def _read_albedo(path: Path, shape: tuple[int, int]) -> np.ndarray:
    from seacolour.survey.io import read_tiff

    albedo = read_tiff(path)  # header checked (declared size) before decoding
    if albedo.shape != (*shape, 3) or albedo.dtype.kind != "f":
        raise SurveyError(f"{path}: albedo must be float RGB of shape {(*shape, 3)}, got "
                          f"{albedo.dtype} {albedo.shape}")
    return albedo


def evaluate_survey(survey_root: str | os.PathLike, images_dir: str | os.PathLike,
                    truth_dir: str | os.PathLike | None = None, *, n_points: int = 20000,
                    seed: int = 0, options: ImageOptions | None = None,
                    progress: Progress | None = None, min_views: int = 3,
                    reference: str | os.PathLike | None = None,
                    reference_options: ImageOptions | None = None) -> dict:
    """Score an image set of a survey for cross-view consistency (and against truth).

    Parameters
    ----------
    survey_root : path-like
        The survey folder: poses from ``sfm/``, range maps from ``ranges/``, surface points
        from ``mesh.ply``/``mesh.obj`` if present, else back-projected from the range maps.
    images_dir : path-like
        The images to evaluate, ``<stem>.png|.tif|.tiff|.jpg|.jpeg`` per view of the model (a
        corrected-image folder, or the survey's own ``images/``); views without an image there
        are skipped.
    truth_dir : path-like, optional
        Ground truth holding ``albedo/<stem>.tif`` (float32 RGB) for every evaluated image;
        where it also holds the true poses and range maps (``sfm/`` and ``ranges/``) and
        mesh (``mesh.ply``), as the simulator writes them, the mesh index is measured with
        those instead of the survey's own (the tracks' observations are the same).
    n_points : int
        Surface points to sample.
    seed : int
        Seed of the point sampling (the result is deterministic for a given seed).
    options : ImageOptions, optional
        How to read the evaluated images.
    progress : callable, optional
        ``progress(done, total)`` per image pass (twice per image when back-projecting).
    min_views : int
        Fewest images a point must be seen in to count.
    reference : path-like, optional
        The raw images the evaluated set was corrected from (the survey's ``images/``):
        adds ``structure_kept``, the median over images of
        :func:`seacolour.correspondence.structure_kept`.
    reference_options : ImageOptions, optional
        How to read the reference images.

    Returns
    -------
    dict
        ``{"inconsistency_index": {"R", "G", "B", "mean"}`` (on the mesh), ``"albedo_r2":
        {"R", "G", "B", "mean"}`` (only with ``truth_dir``) ``, "colour_cast": float,
        "points": int (points kept), "images": int (images evaluated)``, and when the SfM
        model has tracks ``"correspondence_index"`` and ``"held_out_index"`` (the same
        index on the SfM tracks' observations, all and the held-out part, independent of
        the mesh; see :mod:`seacolour.correspondence`) with ``"tracks"``; with
        ``reference``, ``"structure_kept"``.

    Raises
    ------
    SurveyError
        No SfM model, a missing or empty ``images_dir`` (no image matching a view), a missing
        albedo file, an image or map whose size does not match its camera, or no point seen
        by ``min_views`` images.
    """
    # correspondence builds on this module's PointStats, hence imported here
    from seacolour.correspondence import TrackSamples, structure_kept, track_inconsistency
    from seacolour.sfm.mesh import read_mesh
    from seacolour.sfm.model import read_model
    from seacolour.survey.contract import discover_survey

    n_points = _check_count("n_points", n_points)
    survey = discover_survey(survey_root)
    if survey.sfm is None:
        raise SurveyError(f"{survey.root / 'sfm'}: no COLMAP model (images.txt or images.bin); "
                          "evaluation needs the camera poses")
    geometry = _true_geometry(truth_dir)
    views = read_model(geometry.get("sfm", survey.sfm))
    images_dir = Path(images_dir)
    if not images_dir.is_dir():
        raise SurveyError(f"{images_dir}: images folder does not exist")
    images = files_by_stem(images_dir, IMAGE_SUFFIXES)[0]
    if not images:
        raise SurveyError(f"{images_dir}: no images ({', '.join(IMAGE_SUFFIXES)})")
    views = [view for view in views if view.stem in images]
    if not views:
        raise SurveyError(f"{images_dir}: no image matches a view of the SfM model in "
                          f"{survey.sfm} (expected <stem>{'|'.join(IMAGE_SUFFIXES)})")
    ranges_dir = geometry.get("ranges", survey.root / "ranges")
    mesh_path = geometry.get("mesh", survey.mesh)
    range_files = files_by_stem(ranges_dir, RANGE_SUFFIXES)[0] if ranges_dir.is_dir() else {}
    albedo_files: dict[str, Path] = {}
    if truth_dir is not None:
        albedo_dir = Path(truth_dir) / "albedo"
        for view in views:  # check them all now rather than fail after a long pass
            path = albedo_dir / f"{view.stem}.tif"
            if not path.is_file():
                raise SurveyError(f"{path}: missing albedo file for image {view.stem}")
            albedo_files[view.stem] = path

    def load_ranges(view: View) -> np.ndarray | None:
        path = range_files.get(view.stem)
        if path is None:
            return None
        ranges = read_range(path)
        if ranges.shape != (view.camera.height, view.camera.width):
            raise SurveyError(f"{path}: range map is {ranges.shape[1]}x{ranges.shape[0]} but "
                              f"its camera is {view.camera.width}x{view.camera.height}")
        return ranges

    total_steps = len(views) * (1 if mesh_path is not None else 2)
    done = 0

    def step() -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(done, total_steps)

    rng = np.random.default_rng(seed)
    if mesh_path is not None:
        vertices, faces = read_mesh(mesh_path)
        try:
            points, _ = sample_surface_points(vertices, faces, n_points, rng)
        except ValueError as exc:  # e.g. a mesh of degenerate triangles only
            raise SurveyError(f"{mesh_path}: cannot sample surface points ({exc})") from None
    else:
        def load_and_step(view: View) -> np.ndarray | None:
            ranges = load_ranges(view)
            step()
            return ranges

        try:
            points, _ = backproject_points(views, load_and_step, n_points, rng)
        except SurveyError:
            raise
        except ValueError as exc:
            raise SurveyError(f"{ranges_dir}: cannot back-project surface points ({exc})"
                              ) from None

    stats = PointStats.zeros(len(points))
    channel_sums = ChannelSums.zeros()
    albedo_sums = AlbedoSums.zeros()
    tracks = _tracks_or_none(survey.sfm, seed)
    track_samples = None if tracks is None else TrackSamples.zeros(tracks.n_points)
    raw_files = None if reference is None else files_by_stem(Path(reference),
                                                             IMAGE_SUFFIXES)[0]
    kept_structure: list[float] = []
    flat: list[str] = []  # images without spatial variance: constant, e.g. all black
    for view in views:
        image = read_image(images[view.stem], options)
        shape = (view.camera.height, view.camera.width)
        if image.shape[:2] != shape:
            raise SurveyError(f"{images[view.stem]}: image is {image.shape[1]}x{image.shape[0]} "
                              f"but its camera is {shape[1]}x{shape[0]}")
        if _is_flat(image):
            flat.append(images[view.stem].name)
        ranges = load_ranges(view)
        if ranges is not None:  # without a range map nothing can be shown visible
            accumulate_view(stats, points, view, image, ranges)
        channel_sums.add(image)
        if track_samples is not None:
            track_samples.add(tracks, tracks.in_image(view.name), image)
        if raw_files is not None and view.stem in raw_files:
            raw = read_image(raw_files[view.stem], reference_options)
            if raw.shape == image.shape:
                kept_structure.append(structure_kept(raw, image))
        if truth_dir is not None:
            albedo_sums.add(image, _read_albedo(albedo_files[view.stem], shape))
        step()

    if views and len(flat) == len(views):
        # Constant images agree perfectly across views: they would score a perfect 0.
        raise SurveyError(f"{images_dir}: all {len(views)} images are constant (no spatial "
                          "variance); a constant image set cannot be scored for consistency")
    if flat:
        log.warning("%s: %d of %d images are constant (no spatial variance): %s", images_dir,
                    len(flat), len(views), ", ".join(flat[:5]) + (" ..." if len(flat) > 5
                                                                  else ""))
    try:
        index, kept = inconsistency_index(stats, min_views)
    except ValueError as exc:
        raise SurveyError(f"{images_dir}: {exc}") from None
    if kept < 1:
        raise SurveyError(f"{images_dir}: no surface point was seen by at least {min_views} of "
                          f"the {len(views)} images (check the poses, range maps and overlap)")
    result: dict = {"inconsistency_index": index}
    if truth_dir is not None:
        result["albedo_r2"] = albedo_r2(albedo_sums)
    result["colour_cast"] = colour_cast(channel_sums)
    result["points"] = kept
    result["images"] = len(views)
    if track_samples is not None:
        try:
            every, n_tracks = track_inconsistency(track_samples, min_views=2)
            held, _ = track_inconsistency(track_samples, min_views=2, mask=tracks.held_out)
        except ValueError as exc:
            raise SurveyError(f"{images_dir}: {exc}") from None
        if n_tracks:
            result["correspondence_index"] = every
            result["held_out_index"] = held
            result["tracks"] = n_tracks
    if kept_structure:
        result["structure_kept"] = float(np.median(kept_structure))
    return result


def _is_flat(image: np.ndarray) -> bool:
    """Whether an image has (near-)zero variance over its pixels in every channel."""
    pixels = np.asarray(image, dtype=np.float64).reshape(-1, image.shape[-1])
    return bool((pixels.var(axis=0) <= NO_SPREAD).all())


def _true_geometry(truth_dir: str | os.PathLike | None) -> dict[str, Path]:
    """The true poses (``sfm/``), range maps (``ranges/``) and mesh (``mesh.ply``) a truth
    folder holds (the simulator writes them where the survey's own are imperfect): the
    mesh index is then measured with the true geometry, so that an error of the survey's
    SfM does not count against (or for) a correction. Poses and range maps go together:
    ranges cast from other poses would put the points in the wrong pixels."""
    if truth_dir is None:
        return {}
    truth = Path(truth_dir)
    out: dict[str, Path] = {}
    has_model = any((truth / "sfm" / f"images.{ext}").is_file() for ext in ("txt", "bin"))
    if has_model and (truth / "ranges").is_dir():
        out["sfm"], out["ranges"] = truth / "sfm", truth / "ranges"
    if (truth / "mesh.ply").is_file():
        out["mesh"] = truth / "mesh.ply"
    return out


def _tracks_or_none(folder: Path, seed: int):
    from seacolour.correspondence import read_tracks

    try:
        return read_tracks(folder, seed=seed)
    except SurveyError:
        return None  # a model without tracks (points3D) is scored on the mesh only
