"""Per-point sums of the samples overlapping images record, and the inconsistency index.

Bryson et al. (Sec. IV) judge a correction by how alike different images see the same surface
point. :class:`PointStats` keeps, per point and channel, the running sums of the samples the
images record there (so separate runs, or the points of one mesh face, combine by addition);
:func:`inconsistency_index` reduces them to one scale-free number per channel: the mean
within-point variance over the total variance of the same samples.

The points may be mesh samples (:mod:`seacolour.evaluate`) or SfM tracks
(:mod:`seacolour.correspondence`): both build on this module, which depends on neither.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from seacolour.checks import check_positive_int
from seacolour.errors import SeacolourError

__all__ = ["CHANNELS", "NO_SPREAD", "PointStats", "channel_dict", "inconsistency_index"]

CHANNELS = ("R", "G", "B")
NO_SPREAD = 1e-10
"""Variance of all samples below which an image set counts as constant (not scorable)."""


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
        check_positive_int("channels", channels)
        return cls(np.zeros(n_points, np.int64), np.zeros((n_points, channels)),
                   np.zeros((n_points, channels)))

    @classmethod
    def of_rows(cls, index: np.ndarray, samples: np.ndarray, n_points: int) -> PointStats:
        """The statistics of samples given a row each, a point seen many times in any order
        (where :meth:`add` takes one image's points, each once).

        Parameters
        ----------
        index : numpy.ndarray
            ``(K,)`` point of each row, in ``0 .. n_points - 1``.
        samples : numpy.ndarray
            ``(K, C)`` values.
        n_points : int

        Examples
        --------
        >>> stats = PointStats.of_rows(np.array([0, 1, 0]), np.array([[1.0], [5.0], [3.0]]), 2)
        >>> stats.count.tolist(), stats.mean().ravel().tolist()
        ([2, 1], [2.0, 5.0])
        """
        if isinstance(n_points, bool) or not isinstance(n_points, (int, np.integer)) \
                or n_points < 0:
            raise SeacolourError(f"n_points must be a non-negative integer, got {n_points!r}")
        index = np.asarray(index, dtype=np.int64)
        samples = np.asarray(samples, dtype=np.float64)
        if index.ndim != 1:
            raise SeacolourError(f"index must be 1-D, got shape {index.shape}")
        if samples.ndim != 2 or len(samples) != len(index) or samples.shape[1] < 1:
            raise SeacolourError(f"samples must have shape ({len(index)}, C) with C >= 1, "
                                 f"got {samples.shape}")
        if len(index) and (index.min() < 0 or index.max() >= n_points):
            raise SeacolourError(f"index must lie in 0 .. {n_points - 1}")

        def sums(values: np.ndarray) -> np.ndarray:
            return np.stack([np.bincount(index, values[:, c], minlength=n_points)
                             for c in range(values.shape[1])], axis=1).reshape(n_points, -1)

        return cls(np.bincount(index, minlength=n_points), sums(samples),
                   sums(samples * samples))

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


def channel_dict(values: np.ndarray) -> dict[str, float]:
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
        return channel_dict(np.full(3, np.nan)), 0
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
    return channel_dict(within / total), kept
