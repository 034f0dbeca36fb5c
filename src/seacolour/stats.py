"""Sufficient statistics of a survey, gathered in one streaming pass (Sec. III-C to III-E).

Every correction in the paper is a function of a few moments of the survey's intensities:

* the grey-world transform (Eq. 8-14) needs the mean and variance of each channel over all
  pixels of all images;
* the per-pixel transform (Eq. 15-17) needs them per pixel location and channel;
* the attenuation transform (Eq. 18-22) needs, per pixel location and channel, the
  intensities as a function of range. Following the paper's remark that the scatter data
  can be binned in range, we keep per range bin the count, the sum and sum of squares of the
  intensities and the sum and sum of squares of the range: enough to fit Eq. 21 to the bin
  means (at the bins' mean range, with a second-order correction for the spread of range
  inside a bin) and to estimate the reflectance variance of Eq. 22.

:class:`SurveyStats` holds these sums in float64 (counts in int64), so its memory does not
depend on the number of images, and two of them gathered from disjoint image sets
:func:`merge` exactly into the statistics of the union (parallel or resumable passes).

The range bins may live on a coarser grid of ``grid x grid`` pixel cells (cell index =
pixel index // grid): each cell pools the samples of its pixels, which cuts memory and fit
time by ``grid**2`` and lifts the number of samples per fit; the fitted parameters are
interpolated back to full resolution (:func:`seacolour.fit.upsample_fit`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from numba import njit

__all__ = [
    "SurveyStats",
    "accumulate",
    "global_moments",
    "merge",
    "pixel_moments",
    "range_bin_edges",
]


def _cells(length: int, grid: int) -> int:
    return -(-length // grid)


@dataclass(eq=False)
class SurveyStats:
    """Sufficient statistics of a set of images and their range maps.

    Create an empty one with :meth:`SurveyStats.empty`, fill it with :func:`accumulate`
    and combine two with :func:`merge`.

    Attributes
    ----------
    height, width : int
        Image size in pixels.
    grid : int
        Stride S of the range-binned statistics: they are kept per cell of ``S x S`` pixels,
        ``cell_shape = (ceil(height / S), ceil(width / S))``.
    edges : numpy.ndarray
        ``(B + 1,)`` strictly increasing range-bin edges in metres. A sample at range ``d``
        falls in bin ``k`` when ``edges[k] <= d < edges[k + 1]`` (the last bin is closed);
        samples outside ``[edges[0], edges[-1]]`` are counted in ``n_out_of_range`` only.
    n_images : int
        Images accumulated.
    n_with_range : int
        Of those, images that came with a range map.
    n_out_of_range : int
        Pixels with a known range outside the bin edges (not binned).
    global_count, global_sum, global_sumsq : numpy.ndarray
        ``(3,)`` per channel over all pixels of all images (Eq. 13-14).
    pixel_count, pixel_sum, pixel_sumsq : numpy.ndarray
        ``(height, width, 3)`` per pixel location and channel (Eq. 16-17).
    bin_moments : numpy.ndarray
        ``(Hc, Wc, B, 9)`` float64 per cell and range bin, packed so that a sample updates
        one record (one or two cache lines; the pass is bound by memory traffic): number of
        samples, sum and sum of squares of their range, then per channel the sum and then
        per channel the sum of squares of the intensities (Eq. 21-22). Read it through the
        views ``bin_count``, ``bin_sum_d``, ``bin_sum_d2`` (``(Hc, Wc, B)``), ``bin_sum``
        and ``bin_sumsq`` (``(Hc, Wc, B, 3)``). A sample is a pixel's RGB triple with a
        known range and all three channels finite, so counts and ranges are shared by the
        channels; counts are whole numbers in float64 (exact up to 2**53).
    """

    height: int
    width: int
    grid: int
    edges: np.ndarray
    n_images: int = 0
    n_with_range: int = 0
    n_out_of_range: int = 0
    global_count: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]
    global_sum: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]
    global_sumsq: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]
    pixel_count: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]
    pixel_sum: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]
    pixel_sumsq: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]
    bin_moments: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        self.height = _check_positive_int("height", self.height)
        self.width = _check_positive_int("width", self.width)
        self.grid = _check_positive_int("grid", self.grid)
        self.edges = _check_edges(self.edges)
        for name in ("n_images", "n_with_range", "n_out_of_range"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
            setattr(self, name, int(value))
        hc, wc = self.cell_shape
        nb = self.bins
        shapes = {
            "global_count": ((3,), np.int64),
            "global_sum": ((3,), np.float64),
            "global_sumsq": ((3,), np.float64),
            "pixel_count": ((self.height, self.width, 3), np.int64),
            "pixel_sum": ((self.height, self.width, 3), np.float64),
            "pixel_sumsq": ((self.height, self.width, 3), np.float64),
            "bin_moments": ((hc, wc, nb, 9), np.float64),
        }
        for name, (shape, dtype) in shapes.items():
            value = getattr(self, name)
            if value is None:
                setattr(self, name, np.zeros(shape, dtype=dtype))
                continue
            if not isinstance(value, np.ndarray) or value.shape != shape or value.dtype != dtype:
                got = (f"{value.dtype} array of shape {value.shape}"
                       if isinstance(value, np.ndarray) else type(value).__name__)
                raise ValueError(f"{name} must be a {np.dtype(dtype)} array of shape {shape}, "
                                 f"got {got}")
            if not value.flags.c_contiguous:
                setattr(self, name, np.ascontiguousarray(value))

    @classmethod
    def empty(cls, height: int, width: int, edges: np.ndarray, grid: int = 1) -> SurveyStats:
        """Empty statistics for ``height x width`` images.

        Parameters
        ----------
        height, width : int
            Image size in pixels.
        edges : array_like
            ``(B + 1,)`` strictly increasing, finite range-bin edges in metres, ``B >= 1``
            (e.g. from :func:`range_bin_edges`).
        grid : int, optional
            Stride S of the range-binned statistics (1: per pixel, as in the paper).
        """
        return cls(height=height, width=width, grid=grid, edges=edges)

    @property
    def bins(self) -> int:
        """Number of range bins B."""
        return int(self.edges.size - 1)

    @property
    def cell_shape(self) -> tuple[int, int]:
        """``(Hc, Wc)``: the shape of the grid of range-binned cells."""
        return _cells(self.height, self.grid), _cells(self.width, self.grid)

    @property
    def bin_count(self) -> np.ndarray:
        """``(Hc, Wc, B)`` samples per cell and range bin (a view, float64 whole numbers)."""
        return self.bin_moments[..., 0]

    @property
    def bin_sum_d(self) -> np.ndarray:
        """``(Hc, Wc, B)`` sum of the samples' range (a view)."""
        return self.bin_moments[..., 1]

    @property
    def bin_sum_d2(self) -> np.ndarray:
        """``(Hc, Wc, B)`` sum of the samples' squared range (a view)."""
        return self.bin_moments[..., 2]

    @property
    def bin_sum(self) -> np.ndarray:
        """``(Hc, Wc, B, 3)`` sum of the intensities per channel (a view)."""
        return self.bin_moments[..., 3:6]

    @property
    def bin_sumsq(self) -> np.ndarray:
        """``(Hc, Wc, B, 3)`` sum of the squared intensities per channel (a view)."""
        return self.bin_moments[..., 6:9]

    @property
    def nbytes(self) -> int:
        """Memory held by the arrays, in bytes."""
        return int(sum(getattr(self, name).nbytes for name in _ARRAYS))

    @staticmethod
    def estimate_nbytes(height: int, width: int, bins: int, grid: int = 1) -> int:
        """Memory :meth:`empty` would allocate, in bytes (to choose ``grid`` before a pass)."""
        cells = _cells(height, grid) * _cells(width, grid)
        return int(8 * (9 + 9 * height * width + 9 * cells * bins))


_ARRAYS = ("global_count", "global_sum", "global_sumsq", "pixel_count", "pixel_sum",
           "pixel_sumsq", "bin_moments")


def _check_positive_int(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def _check_edges(edges: object) -> np.ndarray:
    try:
        arr = np.array(edges, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"edges must be an array of numbers, got {edges!r}") from None
    if arr.ndim != 1 or arr.size < 2:
        raise ValueError(f"edges must be a 1-D array of at least 2 values, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"edges must be finite, got {arr}")
    if not (np.diff(arr) > 0).all():
        raise ValueError(f"edges must be strictly increasing, got {arr}")
    if arr[0] < 0:
        raise ValueError(f"edges must be >= 0 (ranges are distances), got {arr}")
    return arr


def range_bin_edges(range_maps: Iterable[np.ndarray], bins: int = 32,
                    percentiles: tuple[float, float] = (0.5, 99.5)) -> np.ndarray:
    """Choose range-bin edges from a subsample of range maps.

    The edges span robust percentiles of the known ranges (so a few wild ranges do not
    stretch the bins over empty space) and are evenly spaced between them.

    Parameters
    ----------
    range_maps : iterable of numpy.ndarray
        Range maps in metres (NaN, inf and values <= 0 are unknown); a subsample of the
        survey is enough, and each may itself be subsampled (e.g. ``r[::8, ::8]``).
    bins : int, optional
        Number of bins B.
    percentiles : (float, float), optional
        Lower and upper percentiles (0-100) of the known ranges that the edges span.

    Returns
    -------
    numpy.ndarray
        ``(bins + 1,)`` float64 edges, ``np.linspace(lo, hi, bins + 1)``.

    Raises
    ------
    ValueError
        If ``bins`` or ``percentiles`` are invalid or no map has a known range.
    """
    bins = _check_positive_int("bins", bins)
    lo_pct, hi_pct = (float(p) for p in percentiles)
    if not 0.0 <= lo_pct < hi_pct <= 100.0:
        raise ValueError(f"percentiles must satisfy 0 <= lo < hi <= 100, got {percentiles!r}")
    known = []
    for i, r in enumerate(range_maps):
        raw = np.asarray(r)
        if raw.dtype.kind not in "iuf":
            raise ValueError(f"range_maps[{i}] must be numeric, got dtype {raw.dtype}")
        arr = raw.astype(np.float64).ravel()
        with np.errstate(invalid="ignore"):
            keep = np.isfinite(arr) & (arr > 0)
        known.append(arr[keep])
    values = np.concatenate(known) if known else np.empty(0)
    if values.size == 0:
        raise ValueError("range_maps hold no known (finite, positive) range")
    lo, hi = np.percentile(values, [lo_pct, hi_pct])
    if hi - lo < 1e-6 * max(abs(hi), 1.0):
        # A survey at one constant range: give the single value a little room, the fit
        # will then report narrow_range honestly.
        half = max(1e-3, 1e-2 * abs(lo))
        lo, hi = lo - half, hi + half
    return np.linspace(lo, hi, bins + 1)


@njit(cache=True, nogil=True)
def _accumulate_kernel(image, ranges, use_range, grid, edges, uniform, g_count, g_sum, g_sumsq,
                       p_count, p_sum, p_sumsq, bins):
    height, width, _ = image.shape
    nb = edges.size - 1
    lo = edges[0]
    hi = edges[nb]
    inv_width = nb / (hi - lo)
    gc = np.zeros(3, np.int64)
    gs = np.zeros(3, np.float64)
    gq = np.zeros(3, np.float64)
    out_of_range = 0
    for v in range(height):
        cv = v // grid
        for u in range(width):
            all_finite = True
            for ch in range(3):
                x = np.float64(image[v, u, ch])
                if math.isfinite(x):
                    xx = x * x
                    gc[ch] += 1
                    gs[ch] += x
                    gq[ch] += xx
                    p_count[v, u, ch] += 1
                    p_sum[v, u, ch] += x
                    p_sumsq[v, u, ch] += xx
                else:
                    all_finite = False
            if not (use_range and all_finite):
                continue
            d = np.float64(ranges[v, u])
            if not math.isfinite(d):
                continue
            if d < lo or d > hi:
                out_of_range += 1
                continue
            # Bin k with edges[k] <= d < edges[k + 1] (d == hi in the last bin): computed
            # for even edges, then nudged so it agrees with the edges exactly; a binary
            # search otherwise.
            if uniform:
                k = min(int((d - lo) * inv_width), nb - 1)
                while k > 0 and d < edges[k]:
                    k -= 1
                while k < nb - 1 and d >= edges[k + 1]:
                    k += 1
            else:
                k = 0
                k1 = nb
                while k1 - k > 1:
                    mid = (k + k1) // 2
                    if d >= edges[mid]:
                        k = mid
                    else:
                        k1 = mid
            cu = u // grid
            bins[cv, cu, k, 0] += 1.0
            bins[cv, cu, k, 1] += d
            bins[cv, cu, k, 2] += d * d
            for ch in range(3):
                x = np.float64(image[v, u, ch])
                bins[cv, cu, k, 3 + ch] += x
                bins[cv, cu, k, 6 + ch] += x * x
    # Per-image partial sums, then one add: keeps the global sums independent of how the
    # images are split between passes (what merge() relies on).
    for ch in range(3):
        g_count[ch] += gc[ch]
        g_sum[ch] += gs[ch]
        g_sumsq[ch] += gq[ch]
    return out_of_range


def _check_image(name: str, image: object, height: int, width: int) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise ValueError(f"{name} must be a numpy array, got {type(image).__name__}")
    if image.shape != (height, width, 3):
        raise ValueError(f"{name} must have shape ({height}, {width}, 3), got {image.shape}")
    if image.dtype not in (np.float32, np.float64):
        raise ValueError(f"{name} must be float32 (or float64), got dtype {image.dtype}")
    return np.ascontiguousarray(image)


def check_ranges(name: str, ranges: object, height: int, width: int) -> np.ndarray:
    """Validate a ``(height, width)`` float range map; return it C-contiguous."""
    if not isinstance(ranges, np.ndarray):
        raise ValueError(f"{name} must be a numpy array or None, got {type(ranges).__name__}")
    if ranges.shape != (height, width):
        raise ValueError(f"{name} must have shape ({height}, {width}), got {ranges.shape}")
    if ranges.dtype not in (np.float32, np.float64):
        raise ValueError(f"{name} must be float32 (or float64), got dtype {ranges.dtype}")
    return np.ascontiguousarray(ranges)


_NO_RANGES = np.full((1, 1), np.nan, dtype=np.float32)


def accumulate(stats: SurveyStats, image: np.ndarray, ranges: np.ndarray | None) -> None:
    """Add one image (and its range map) to ``stats``, in place.

    Parameters
    ----------
    stats : SurveyStats
        Statistics to update.
    image : numpy.ndarray
        ``(H, W, 3)`` float32 (or float64) linear intensities. Non-finite values are skipped
        channel by channel (they would poison the sums).
    ranges : numpy.ndarray or None
        ``(H, W)`` float32 (or float64) range in metres, NaN (or any non-finite value) where
        unknown; None for an image without a range map. Pixels of unknown range count
        toward the global and per-pixel statistics but not toward the range bins; so does a
        pixel with any non-finite channel (a range sample is the whole RGB triple).

    Raises
    ------
    ValueError
        If ``stats`` is not a SurveyStats or ``image``/``ranges`` do not match its size.
    """
    if not isinstance(stats, SurveyStats):
        raise ValueError(f"stats must be a SurveyStats, got {type(stats).__name__}")
    image = _check_image("image", image, stats.height, stats.width)
    if ranges is None:
        use_range, ranges = False, _NO_RANGES
    else:
        use_range, ranges = True, check_ranges("ranges", ranges, stats.height, stats.width)
    steps = np.diff(stats.edges)
    uniform = bool(np.ptp(steps) <= 1e-9 * steps.mean())
    out_of_range = _accumulate_kernel(
        image, ranges, use_range, stats.grid, stats.edges, uniform,
        stats.global_count, stats.global_sum, stats.global_sumsq,
        stats.pixel_count, stats.pixel_sum, stats.pixel_sumsq, stats.bin_moments)
    stats.n_images += 1
    stats.n_with_range += int(use_range)
    stats.n_out_of_range += int(out_of_range)


def merge(a: SurveyStats, b: SurveyStats, *, inplace: bool = False) -> SurveyStats:
    """Statistics of the union of two disjoint image sets.

    Counts add exactly; sums add, so the result equals a single pass over both sets up to
    the order of float summation (bit-for-bit when ``a``'s images came first).

    Parameters
    ----------
    a, b : SurveyStats
        Statistics with the same image size, grid and bin edges.
    inplace : bool
        Add ``b`` into ``a`` and return ``a`` (no new arrays: a reduction over many partial
        statistics then holds only the partials themselves). The sums are the same.

    Returns
    -------
    SurveyStats
        A new object, ``a`` and ``b`` left unchanged; or ``a`` itself with ``inplace``.

    Raises
    ------
    ValueError
        If the two are not compatible.
    """
    for name, s in (("a", a), ("b", b)):
        if not isinstance(s, SurveyStats):
            raise ValueError(f"{name} must be a SurveyStats, got {type(s).__name__}")
    if (a.height, a.width) != (b.height, b.width):
        raise ValueError(f"cannot merge statistics of {a.width}x{a.height} images with "
                         f"{b.width}x{b.height} images")
    if a.grid != b.grid:
        raise ValueError(f"cannot merge statistics on grid {a.grid} with grid {b.grid}")
    if not np.array_equal(a.edges, b.edges):
        raise ValueError(f"cannot merge statistics with different range-bin edges: "
                         f"{a.edges} vs {b.edges}")
    if inplace:
        for name in _ARRAYS:
            np.add(getattr(a, name), getattr(b, name), out=getattr(a, name))
        a.n_images += b.n_images
        a.n_with_range += b.n_with_range
        a.n_out_of_range += b.n_out_of_range
        return a
    arrays = {name: getattr(a, name) + getattr(b, name) for name in _ARRAYS}
    return SurveyStats(height=a.height, width=a.width, grid=a.grid, edges=a.edges.copy(),
                       n_images=a.n_images + b.n_images,
                       n_with_range=a.n_with_range + b.n_with_range,
                       n_out_of_range=a.n_out_of_range + b.n_out_of_range, **arrays)


def _mean_std(count: np.ndarray, total: np.ndarray, sumsq: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    n = np.maximum(count, 1).astype(np.float64)
    mean = total / n
    # Population variance from raw moments; clamp the tiny negatives rounding can give.
    var = np.maximum(sumsq / n - mean * mean, 0.0)
    return mean, np.sqrt(var)


def global_moments(stats: SurveyStats) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel mean and standard deviation over all pixels of all images (Eq. 13-14).

    Returns
    -------
    mean, std : numpy.ndarray
        ``(3,)`` float64 each.

    Raises
    ------
    ValueError
        If some channel has no finite sample (nothing accumulated).
    """
    if not isinstance(stats, SurveyStats):
        raise ValueError(f"stats must be a SurveyStats, got {type(stats).__name__}")
    if (stats.global_count == 0).any():
        raise ValueError(f"stats hold no samples (global_count {stats.global_count.tolist()}); "
                         "accumulate images first")
    return _mean_std(stats.global_count, stats.global_sum, stats.global_sumsq)


def pixel_moments(stats: SurveyStats, min_count: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel, per-channel mean and standard deviation over the images (Eq. 16-17).

    A pixel location seen fewer than ``min_count`` times (e.g. always NaN) gets the global
    moments of its channel instead, so the result is finite everywhere.

    Returns
    -------
    mean, std : numpy.ndarray
        ``(H, W, 3)`` float64 each.
    """
    min_count = _check_positive_int("min_count", min_count)
    g_mean, g_std = global_moments(stats)
    mean, std = _mean_std(stats.pixel_count, stats.pixel_sum, stats.pixel_sumsq)
    few = stats.pixel_count < min_count
    mean = np.where(few, g_mean, mean)
    std = np.where(few, g_std, std)
    return mean, std
