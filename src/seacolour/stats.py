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

Outliers (beyond the paper): marine snow, fish and specular glints are not seabed, yet a
mean and variance over images count them like any other sample, and a few bright specks in
every frame lift the per-pixel and per-bin means by several percent and their spread far
more. The robust statistics are two mergeable passes:

1. :class:`OutlierPrior`: histograms of the log intensities per coarse image region and
   channel (over all ranges, and per range bin), gathered from a subsample of the images
   (:func:`accumulate_prior`, :func:`merge_priors`: counts add exactly);
2. :func:`outlier_bounds` turns them into acceptance bounds per region (and per region
   and range bin, from a smooth curve of log intensity in range): the median plus ``k``
   robust standard deviations of the log intensity (the interquartile range / 1.349,
   robust to a quarter of the samples being outliers; bright outliers only by default).
   A :class:`SurveyStats` made with those bounds (``SurveyStats.empty(..., outliers=...)``)
   counts a pixel only when its three channels lie inside its region's bounds, and a
   range sample in its bin only when they lie inside the bin's too: the same sums as
   before, of the accepted samples, so every consumer reads them unchanged and they still
   merge (statistics merge only with the same bounds).

A pixel beyond the bounds is rejected outright (weight 0), not clipped: a snow particle or
a fish carries no information about the seabed behind it, and clipping would still add
``k`` standard deviations of bias per outlier. The log domain makes the bounds
multiplicative, as the reflectance and the illumination are. See :data:`OUTLIER_K`.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from seacolour.checks import check_positive_int
from seacolour.errors import SeacolourError

__all__ = [
    "OUTLIER_K",
    "OutlierBounds",
    "OutlierPrior",
    "SurveyStats",
    "accumulate",
    "accumulate_prior",
    "global_moments",
    "merge",
    "merge_priors",
    "outlier_bounds",
    "pixel_moments",
    "range_bin_edges",
]

#: Acceptance bound in robust standard deviations of the log intensity above its median.
#: For a log-normal spread of reflectance, 3 sigma keeps 99.87% of the clean samples (the
#: mean and spread of those accepted are then a few tenths of a percent and about 1% low),
#: while a snow particle or a glint near full scale in front of a seabed at a fifth of it
#: (a log ratio of 1.6) lies beyond 3 sigma for any reflectance spread under 0.53 in log.
OUTLIER_K = 3.0
#: Regions of the outlier prior along the image's longer side: the location of a pixel's
#: intensity varies with the strobes' beam and the vignetting, which are fixed fractions of
#: the field of view (1/24 of it changes the beam by a few %, against a reflectance spread
#: of tens of %), so the bounds need no finer grid and the prior stays small.
PRIOR_REGIONS = 24
# Histogram of ln(intensity): [ln 1e-3, ln 4] in 128 bins of 0.065 (6.7%). Below 1e-3 of
# full scale a linear image is sensor noise; the bins at either end also hold everything
# beyond them, and a bound that falls there is dropped (see outlier_bounds).
_LOG_LO = math.log(1e-3)
_LOG_HI = math.log(4.0)
_HIST_BINS = 128
_IQR_SIGMA = 1.349  # interquartile range of a unit normal
_MIN_PRIOR = 32  # least samples of a histogram for its own bounds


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
    outliers : OutlierBounds or None
        Acceptance bounds (robust statistics, :func:`outlier_bounds`): the sums are then
        of the accepted samples only. None: every finite sample counts (the paper).
    n_rejected : int
        Pixels left out of all the sums as outliers (beyond the region's bounds).
    n_rejected_binned : int
        Pixels counted per pixel but left out of their range bin (beyond the bin's
        bounds).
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
    outliers: OutlierBounds | None = field(default=None, repr=False)
    n_rejected: int = 0
    n_rejected_binned: int = 0

    def __post_init__(self) -> None:
        self.height = check_positive_int("height", self.height)
        self.width = check_positive_int("width", self.width)
        self.grid = check_positive_int("grid", self.grid)
        self.edges = _check_edges(self.edges)
        for name in ("n_images", "n_with_range", "n_out_of_range", "n_rejected",
                     "n_rejected_binned"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                raise SeacolourError(f"{name} must be a non-negative integer, got {value!r}")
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
                raise SeacolourError(f"{name} must be a {np.dtype(dtype)} array of shape {shape}, "
                                     f"got {got}")
            if not value.flags.c_contiguous:
                setattr(self, name, np.ascontiguousarray(value))
        if self.outliers is not None:
            if not isinstance(self.outliers, OutlierBounds):
                raise SeacolourError(f"outliers must be an OutlierBounds or None, got "
                                     f"{type(self.outliers).__name__}")
            if (self.outliers.height, self.outliers.width) != (self.height, self.width) \
                    or not np.array_equal(self.outliers.edges, self.edges):
                raise SeacolourError(
                    f"outliers must be bounds for {self.width}x{self.height} images with "
                    f"these range-bin edges, got bounds for {self.outliers.width}x"
                    f"{self.outliers.height} images with edges {self.outliers.edges}")

    @classmethod
    def empty(cls, height: int, width: int, edges: np.ndarray, grid: int = 1,
              outliers: OutlierBounds | None = None) -> SurveyStats:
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
        outliers : OutlierBounds, optional
            Count only the samples inside these bounds (robust statistics); made from the
            same image size and edges by :func:`outlier_bounds`.
        """
        return cls(height=height, width=width, grid=grid, edges=edges, outliers=outliers)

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


def _check_edges(edges: object) -> np.ndarray:
    try:
        arr = np.array(edges, dtype=np.float64)
    except (TypeError, ValueError):
        raise SeacolourError(f"edges must be an array of numbers, got {edges!r}") from None
    if arr.ndim != 1 or arr.size < 2:
        raise SeacolourError(f"edges must be a 1-D array of at least 2 values, got shape "
                             f"{arr.shape}")
    if not np.isfinite(arr).all():
        raise SeacolourError(f"edges must be finite, got {arr}")
    if not (np.diff(arr) > 0).all():
        raise SeacolourError(f"edges must be strictly increasing, got {arr}")
    if arr[0] < 0:
        raise SeacolourError(f"edges must be >= 0 (ranges are distances), got {arr}")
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

    Examples
    --------
    >>> r = np.array([[1.0, 2.0], [3.0, np.nan]])  # NaN: unknown
    >>> range_bin_edges([r], bins=4, percentiles=(0, 100)).tolist()
    [1.0, 1.5, 2.0, 2.5, 3.0]
    """
    bins = check_positive_int("bins", bins)
    lo_pct, hi_pct = (float(p) for p in percentiles)
    if not 0.0 <= lo_pct < hi_pct <= 100.0:
        raise SeacolourError(f"percentiles must satisfy 0 <= lo < hi <= 100, got {percentiles!r}")
    known = []
    for i, r in enumerate(range_maps):
        raw = np.asarray(r)
        if raw.dtype.kind not in "iuf":
            raise SeacolourError(f"range_maps[{i}] must be numeric, got dtype {raw.dtype}")
        arr = raw.astype(np.float64).ravel()
        with np.errstate(invalid="ignore"):
            keep = np.isfinite(arr) & (arr > 0)
        known.append(arr[keep])
    values = np.concatenate(known) if known else np.empty(0)
    if values.size == 0:
        raise SeacolourError("range_maps hold no known (finite, positive) range")
    lo, hi = np.percentile(values, [lo_pct, hi_pct])
    if hi - lo < 1e-6 * hi:
        # A survey at one constant range: give the single value a little room, the fit
        # will then report narrow_range honestly. Relative to the range, so that the edges
        # stay positive at any scale (a 1e-4 m survey, or ranges in model units).
        half = 1e-2 * lo
        lo, hi = lo - half, hi + half
    return np.linspace(lo, hi, bins + 1)


@njit(cache=True, nogil=True)
def _bin_index(d, edges, uniform, lo, inv_width, nb):
    # Bin k with edges[k] <= d < edges[k + 1] (d == hi in the last bin): computed for even
    # edges, then nudged so it agrees with the edges exactly; a binary search otherwise.
    if uniform:
        k = min(int((d - lo) * inv_width), nb - 1)
        while k > 0 and d < edges[k]:
            k -= 1
        while k < nb - 1 and d >= edges[k + 1]:
            k += 1
        return k
    k = 0
    k1 = nb
    while k1 - k > 1:
        mid = (k + k1) // 2
        if d >= edges[mid]:
            k = mid
        else:
            k1 = mid
    return k


@njit(cache=True, nogil=True)
def _accumulate_kernel(image, ranges, use_range, grid, edges, uniform, g_count, g_sum, g_sumsq,
                       p_count, p_sum, p_sumsq, bins, use_bounds, use_low, region, pix_lo,
                       pix_hi, bin_lo, bin_hi):
    height, width, _ = image.shape
    nb = edges.size - 1
    lo = edges[0]
    hi = edges[nb]
    inv_width = nb / (hi - lo)
    gc = np.zeros(3, np.int64)
    gs = np.zeros(3, np.float64)
    gq = np.zeros(3, np.float64)
    out_of_range = 0
    rejected = 0
    rejected_binned = 0
    for v in range(height):
        cv = v // grid
        rv = v // region
        for u in range(width):
            ru = u // region
            if use_bounds:
                # The whole pixel goes when any channel is beyond its bounds: a speck in
                # front of the seabed is not seabed in any channel.
                outlier = False
                for ch in range(3):
                    x = np.float64(image[v, u, ch])
                    if math.isfinite(x) and (x > pix_hi[rv, ru, ch]
                                             or (use_low and x < pix_lo[rv, ru, ch])):
                        outlier = True
                if outlier:
                    rejected += 1
                    continue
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
            k = _bin_index(d, edges, uniform, lo, inv_width, nb)
            if use_bounds:
                outlier = False
                for ch in range(3):
                    x = np.float64(image[v, u, ch])
                    if x > bin_hi[rv, ru, k, ch] or (use_low and x < bin_lo[rv, ru, k, ch]):
                        outlier = True
                if outlier:
                    rejected_binned += 1
                    continue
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
    return out_of_range, rejected, rejected_binned


def _check_image(name: str, image: object, height: int, width: int) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise SeacolourError(f"{name} must be a numpy array, got {type(image).__name__}")
    if image.shape != (height, width, 3):
        raise SeacolourError(f"{name} must have shape ({height}, {width}, 3), got {image.shape}")
    if image.dtype not in (np.float32, np.float64):
        raise SeacolourError(f"{name} must be float32 (or float64), got dtype {image.dtype}")
    return np.ascontiguousarray(image)


def check_ranges(name: str, ranges: object, height: int, width: int) -> np.ndarray:
    """Validate a ``(height, width)`` float range map; return it C-contiguous."""
    if not isinstance(ranges, np.ndarray):
        raise SeacolourError(f"{name} must be a numpy array or None, got {type(ranges).__name__}")
    if ranges.shape != (height, width):
        raise SeacolourError(f"{name} must have shape ({height}, {width}), got {ranges.shape}")
    if ranges.dtype not in (np.float32, np.float64):
        raise SeacolourError(f"{name} must be float32 (or float64), got dtype {ranges.dtype}")
    return np.ascontiguousarray(ranges)


_NO_RANGES = np.full((1, 1), np.nan, dtype=np.float32)
_NO_BOUNDS = np.zeros((1, 1, 3)), np.zeros((1, 1, 1, 3))


def _is_uniform(edges: np.ndarray) -> bool:
    steps = np.diff(edges)
    return bool(np.ptp(steps) <= 1e-9 * steps.mean())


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

    Notes
    -----
    With ``stats.outliers`` (robust statistics), a pixel with a finite channel beyond its
    region's bounds counts nowhere (``stats.n_rejected``), and a range sample with a
    channel beyond its region's bounds for that range bin counts per pixel but not in
    the bin (``stats.n_rejected_binned``).

    Raises
    ------
    ValueError
        If ``stats`` is not a SurveyStats or ``image``/``ranges`` do not match its size.
    """
    if not isinstance(stats, SurveyStats):
        raise SeacolourError(f"stats must be a SurveyStats, got {type(stats).__name__}")
    image = _check_image("image", image, stats.height, stats.width)
    if ranges is None:
        use_range, ranges = False, _NO_RANGES
    else:
        use_range, ranges = True, check_ranges("ranges", ranges, stats.height, stats.width)
    bounds = stats.outliers
    if bounds is None:
        region, (pix_lo, bin_lo) = 1, _NO_BOUNDS
        pix_hi, bin_hi = pix_lo, bin_lo
    else:
        region = bounds.region
        pix_lo, pix_hi, bin_lo, bin_hi = bounds.pixel_lo, bounds.pixel_hi, bounds.bin_lo, \
            bounds.bin_hi
    out_of_range, rejected, rejected_binned = _accumulate_kernel(
        image, ranges, use_range, stats.grid, stats.edges, _is_uniform(stats.edges),
        stats.global_count, stats.global_sum, stats.global_sumsq,
        stats.pixel_count, stats.pixel_sum, stats.pixel_sumsq, stats.bin_moments,
        bounds is not None, bounds is not None and bounds.k_low is not None, region, pix_lo,
        pix_hi, bin_lo, bin_hi)
    stats.n_images += 1
    stats.n_with_range += int(use_range)
    stats.n_out_of_range += int(out_of_range)
    stats.n_rejected += int(rejected)
    stats.n_rejected_binned += int(rejected_binned)


def merge(a: SurveyStats, b: SurveyStats, *, inplace: bool = False) -> SurveyStats:
    """Statistics of the union of two disjoint image sets.

    Counts add exactly; sums add, so the result equals a single pass over both sets up to
    the order of float summation (bit-for-bit when ``a``'s images came first).

    Parameters
    ----------
    a, b : SurveyStats
        Statistics with the same image size, grid, bin edges and outlier bounds.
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

    Examples
    --------
    Statistics of two halves of a survey merge into those of one pass over all of it:

    >>> edges = np.linspace(1.0, 3.0, 5)
    >>> rng = np.random.default_rng(0)
    >>> images = rng.uniform(0, 1, (4, 2, 3, 3)).astype(np.float32)
    >>> ranges = rng.uniform(1, 3, (4, 2, 3))
    >>> whole, first, second = (SurveyStats.empty(2, 3, edges) for _ in range(3))
    >>> for k in range(4):
    ...     accumulate(whole, images[k], ranges[k])
    ...     accumulate(first if k < 2 else second, images[k], ranges[k])
    >>> both = merge(first, second)
    >>> both.n_images, bool(np.array_equal(both.bin_count, whole.bin_count))
    (4, True)
    >>> bool(np.array_equal(both.pixel_sum, whole.pixel_sum))
    True
    """
    for name, s in (("a", a), ("b", b)):
        if not isinstance(s, SurveyStats):
            raise SeacolourError(f"{name} must be a SurveyStats, got {type(s).__name__}")
    if (a.height, a.width) != (b.height, b.width):
        raise SeacolourError(f"cannot merge statistics of {a.width}x{a.height} images with "
                             f"{b.width}x{b.height} images")
    if a.grid != b.grid:
        raise SeacolourError(f"cannot merge statistics on grid {a.grid} with grid {b.grid}")
    if not np.array_equal(a.edges, b.edges):
        raise SeacolourError(f"cannot merge statistics with different range-bin edges: "
                             f"{a.edges} vs {b.edges}")
    token_a = None if a.outliers is None else a.outliers.token
    token_b = None if b.outliers is None else b.outliers.token
    if token_a != token_b:
        # Sums of samples accepted by different rules are not the sums of one rule.
        raise SeacolourError(f"cannot merge statistics gathered with different outlier bounds "
                             f"({token_a or 'none'} vs {token_b or 'none'})")
    counters = ("n_images", "n_with_range", "n_out_of_range", "n_rejected", "n_rejected_binned")
    if inplace:
        for name in _ARRAYS:
            np.add(getattr(a, name), getattr(b, name), out=getattr(a, name))
        for name in counters:
            setattr(a, name, getattr(a, name) + getattr(b, name))
        return a
    arrays = {name: getattr(a, name) + getattr(b, name) for name in _ARRAYS}
    totals = {name: getattr(a, name) + getattr(b, name) for name in counters}
    return SurveyStats(height=a.height, width=a.width, grid=a.grid, edges=a.edges.copy(),
                       outliers=a.outliers, **totals, **arrays)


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

    Examples
    --------
    Two 2x3 images without range maps, one at 0.2 and one at 0.4 in every channel:

    >>> stats = SurveyStats.empty(2, 3, np.linspace(1.0, 3.0, 5))
    >>> for level in (0.2, 0.4):
    ...     accumulate(stats, np.full((2, 3, 3), level, np.float32), None)
    >>> mean, std = global_moments(stats)
    >>> mean.round(6).tolist(), std.round(6).tolist()
    ([0.3, 0.3, 0.3], [0.1, 0.1, 0.1])
    """
    if not isinstance(stats, SurveyStats):
        raise SeacolourError(f"stats must be a SurveyStats, got {type(stats).__name__}")
    if (stats.global_count == 0).any():
        raise SeacolourError(f"stats hold no samples (global_count {stats.global_count.tolist()}); "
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

    Examples
    --------
    Two 1x2 images, the second twice as bright; the left pixel (vignetted) is always the
    darker, and each pixel gets its own mean and spread over the images:

    >>> stats = SurveyStats.empty(1, 2, np.linspace(1.0, 3.0, 5))
    >>> for gain in (1.0, 2.0):
    ...     image = gain * np.array([[[0.1] * 3, [0.3] * 3]], np.float32)
    ...     accumulate(stats, image, None)
    >>> mean, std = pixel_moments(stats)
    >>> mean.shape, mean[0, :, 0].round(6).tolist(), std[0, :, 0].round(6).tolist()
    ((1, 2, 3), [0.15, 0.45], [0.05, 0.15])
    """
    min_count = check_positive_int("min_count", min_count)
    g_mean, g_std = global_moments(stats)
    mean, std = _mean_std(stats.pixel_count, stats.pixel_sum, stats.pixel_sumsq)
    few = stats.pixel_count < min_count
    mean = np.where(few, g_mean, mean)
    std = np.where(few, g_std, std)
    return mean, std


# --------------------------------------------------------------------------------------
# Robust statistics: the outlier prior (pass 1) and its acceptance bounds
# --------------------------------------------------------------------------------------

def _region_size(height: int, width: int, regions: int) -> int:
    return max(1, -(-max(height, width) // regions))


@dataclass(eq=False)
class OutlierPrior:
    """Histograms of log intensity per image region, the first pass of robust statistics.

    Create an empty one with :meth:`OutlierPrior.empty`, fill it with
    :func:`accumulate_prior` (a subsample of the survey is enough: the bounds need the
    quartiles of each histogram, not its tails), combine two with :func:`merge_priors`
    (counts add, so the union is exact in any order) and turn it into acceptance bounds
    with :func:`outlier_bounds`.

    Attributes
    ----------
    height, width : int
        Image size in pixels.
    edges : numpy.ndarray
        ``(B + 1,)`` range-bin edges, those of the :class:`SurveyStats` the bounds are for.
    region : int
        Region size R in pixels: pixel ``(v, u)`` is in region ``(v // R, u // R)``,
        ``region_shape = (ceil(height / R), ceil(width / R))``.
    stride : int
        Only every ``stride``-th pixel of every ``stride``-th row is counted: quartiles
        need hundreds of samples per region and bin, not millions, and large images then
        cost no more than small ones (the pass's time is the decoding).
    n_images : int
        Images accumulated.
    hist_all : numpy.ndarray
        ``(Ry, Rx, 3, 128)`` int64 counts of ``ln(intensity)`` per region and channel, every
        finite sample (with or without a range), in 128 bins over ``[ln 1e-3, ln 4]`` (the
        end bins also hold what lies beyond them).
    hist_bin : numpy.ndarray
        ``(Ry, Rx, B, 3, 128)`` the same per range bin, for the range samples (a pixel with
        a known range inside the edges and three finite channels).
    """

    height: int
    width: int
    edges: np.ndarray
    region: int
    stride: int = 1
    n_images: int = 0
    hist_all: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]
    hist_bin: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        self.height = check_positive_int("height", self.height)
        self.width = check_positive_int("width", self.width)
        self.region = check_positive_int("region", self.region)
        self.stride = check_positive_int("stride", self.stride)
        self.edges = _check_edges(self.edges)
        if isinstance(self.n_images, bool) or not isinstance(self.n_images, (int, np.integer)) \
                or self.n_images < 0:
            raise SeacolourError(f"n_images must be a non-negative integer, got {self.n_images!r}")
        self.n_images = int(self.n_images)
        ry, rx = self.region_shape
        shapes = {"hist_all": (ry, rx, 3, _HIST_BINS),
                  "hist_bin": (ry, rx, self.edges.size - 1, 3, _HIST_BINS)}
        for name, shape in shapes.items():
            value = getattr(self, name)
            if value is None:
                setattr(self, name, np.zeros(shape, dtype=np.int64))
            elif not isinstance(value, np.ndarray) or value.shape != shape \
                    or value.dtype != np.int64:
                raise SeacolourError(f"{name} must be an int64 array of shape {shape}")
            elif not value.flags.c_contiguous:
                setattr(self, name, np.ascontiguousarray(value))

    @classmethod
    def empty(cls, height: int, width: int, edges: np.ndarray,
              regions: int = PRIOR_REGIONS) -> OutlierPrior:
        """Empty prior for ``height x width`` images and range-bin ``edges``.

        Parameters
        ----------
        height, width : int
            Image size in pixels.
        edges : array_like
            ``(B + 1,)`` range-bin edges (those of the statistics the bounds are for).
        regions : int, optional
            Regions along the image's longer side (see :data:`PRIOR_REGIONS`).
        """
        regions = check_positive_int("regions", regions)
        region = _region_size(check_positive_int("height", height),
                              check_positive_int("width", width), regions)
        # About 8 x 8 samples per region and image.
        return cls(height=height, width=width, edges=edges, region=region,
                   stride=max(1, round(region / 8)))

    @property
    def region_shape(self) -> tuple[int, int]:
        """``(Ry, Rx)``: the shape of the grid of regions."""
        return _cells(self.height, self.region), _cells(self.width, self.region)


@njit(cache=True, nogil=True)
def _log_bin(x, scale):
    if not x > 0.0:
        return 0
    t = (math.log(x) - _LOG_LO) * scale
    if t < 0.0:
        return 0
    return min(int(t), _HIST_BINS - 1)


@njit(cache=True, nogil=True)
def _prior_kernel(image, ranges, use_range, edges, uniform, region, stride, hist_all,
                  hist_bin):
    height, width, _ = image.shape
    nb = edges.size - 1
    lo = edges[0]
    hi = edges[nb]
    inv_width = nb / (hi - lo)
    scale = _HIST_BINS / (_LOG_HI - _LOG_LO)
    h = np.zeros(3, np.int64)
    # Offset by half a stride: the samples sit inside the regions, not on their edges.
    for v in range(stride // 2, height, stride):
        rv = v // region
        for u in range(stride // 2, width, stride):
            ru = u // region
            all_finite = True
            for ch in range(3):
                x = np.float64(image[v, u, ch])
                if math.isfinite(x):
                    h[ch] = _log_bin(x, scale)
                    hist_all[rv, ru, ch, h[ch]] += 1
                else:
                    all_finite = False
            if not (use_range and all_finite):
                continue
            d = np.float64(ranges[v, u])
            if not math.isfinite(d) or d < lo or d > hi:
                continue
            k = _bin_index(d, edges, uniform, lo, inv_width, nb)
            for ch in range(3):
                hist_bin[rv, ru, k, ch, h[ch]] += 1


def accumulate_prior(prior: OutlierPrior, image: np.ndarray, ranges: np.ndarray | None
                     ) -> None:
    """Add one image (and its range map) to the outlier ``prior``, in place.

    Parameters
    ----------
    prior : OutlierPrior
        Prior to update.
    image : numpy.ndarray
        ``(H, W, 3)`` float32 (or float64) linear intensities; non-finite values skipped.
    ranges : numpy.ndarray or None
        ``(H, W)`` range map (NaN where unknown), or None; as for :func:`accumulate`.

    Raises
    ------
    ValueError
        If ``prior`` is not an OutlierPrior or the arrays do not match its size.
    """
    if not isinstance(prior, OutlierPrior):
        raise SeacolourError(f"prior must be an OutlierPrior, got {type(prior).__name__}")
    image = _check_image("image", image, prior.height, prior.width)
    if ranges is None:
        use_range, ranges = False, _NO_RANGES
    else:
        use_range, ranges = True, check_ranges("ranges", ranges, prior.height, prior.width)
    _prior_kernel(image, ranges, use_range, prior.edges, _is_uniform(prior.edges),
                  prior.region, prior.stride, prior.hist_all, prior.hist_bin)
    prior.n_images += 1


def merge_priors(a: OutlierPrior, b: OutlierPrior, *, inplace: bool = False) -> OutlierPrior:
    """The outlier prior of the union of two disjoint image sets (counts add exactly).

    Parameters
    ----------
    a, b : OutlierPrior
        Priors with the same image size, regions and range-bin edges.
    inplace : bool
        Add ``b`` into ``a`` and return ``a``.

    Raises
    ------
    ValueError
        If the two are not compatible.
    """
    for name, p in (("a", a), ("b", b)):
        if not isinstance(p, OutlierPrior):
            raise SeacolourError(f"{name} must be an OutlierPrior, got {type(p).__name__}")
    if (a.height, a.width, a.region, a.stride) != (b.height, b.width, b.region, b.stride) \
            or not np.array_equal(a.edges, b.edges):
        raise SeacolourError(f"cannot merge outlier priors of {a.width}x{a.height} images in "
                             f"regions of {a.region} px with {b.width}x{b.height} images in "
                             f"regions of {b.region} px, or with different range-bin edges")
    if inplace:
        a.hist_all += b.hist_all
        a.hist_bin += b.hist_bin
        a.n_images += b.n_images
        return a
    return OutlierPrior(height=a.height, width=a.width, edges=a.edges.copy(), region=a.region,
                        stride=a.stride, n_images=a.n_images + b.n_images,
                        hist_all=a.hist_all + b.hist_all, hist_bin=a.hist_bin + b.hist_bin)


@dataclass(eq=False)
class OutlierBounds:
    """Acceptance bounds of robust statistics, in linear intensity (see :func:`outlier_bounds`).

    Attributes
    ----------
    height, width : int
        Image size in pixels.
    edges : numpy.ndarray
        ``(B + 1,)`` range-bin edges.
    region : int
        Region size in pixels (as in :class:`OutlierPrior`).
    k, k_low : float, float or None
        Upper and lower half-widths of the bounds in robust standard deviations of the
        log intensity (None: no lower bound).
    pixel_lo, pixel_hi : numpy.ndarray
        ``(Ry, Rx, 3)`` float64 bounds for any sample of a region (per-pixel and global
        statistics); ``-inf`` / ``inf`` where a side is not bounded.
    bin_lo, bin_hi : numpy.ndarray
        ``(Ry, Rx, B, 3)`` float64 bounds for a range sample of a region in a range bin.
    token : str
        A digest of all the above: statistics merge only when theirs are equal.
    """

    height: int
    width: int
    edges: np.ndarray
    region: int
    k: float
    k_low: float | None
    pixel_lo: np.ndarray = field(repr=False)
    pixel_hi: np.ndarray = field(repr=False)
    bin_lo: np.ndarray = field(repr=False)
    bin_hi: np.ndarray = field(repr=False)
    token: str = field(init=False)

    def __post_init__(self) -> None:
        self.height = check_positive_int("height", self.height)
        self.width = check_positive_int("width", self.width)
        self.region = check_positive_int("region", self.region)
        self.edges = _check_edges(self.edges)
        ry, rx = _cells(self.height, self.region), _cells(self.width, self.region)
        shapes = {"pixel_lo": (ry, rx, 3), "pixel_hi": (ry, rx, 3),
                  "bin_lo": (ry, rx, self.edges.size - 1, 3),
                  "bin_hi": (ry, rx, self.edges.size - 1, 3)}
        digest = hashlib.sha1(f"{self.height} {self.width} {self.region} {self.k!r} "
                              f"{self.k_low!r}".encode())
        digest.update(self.edges.tobytes())
        for name, shape in shapes.items():
            value = np.ascontiguousarray(getattr(self, name), dtype=np.float64)
            if value.shape != shape or np.isnan(value).any():
                raise SeacolourError(f"{name} must be a float64 array of shape {shape} without "
                                     f"NaN, got shape {value.shape}")
            setattr(self, name, value)
            digest.update(value.tobytes())
        self.token = digest.hexdigest()[:16]


@njit(cache=True, nogil=True)
def _quartiles_kernel(hist, out):
    """Per histogram (row of ``hist``): total count, then position (in bins) and bin index
    of each quartile. A position interpolates linearly inside the bin that holds the
    quartile (its counts taken as spread evenly over the bin)."""
    n, nh = hist.shape
    for i in range(n):
        total = 0.0
        for j in range(nh):
            total += hist[i, j]
        out[i, 0] = total
        if total == 0.0:
            continue
        below = 0.0
        j = 0
        for q in range(3):
            target = 0.25 * (q + 1) * total
            while j < nh - 1 and below + hist[i, j] < target:
                below += hist[i, j]
                j += 1
            inside = max(np.float64(hist[i, j]), 1.0)
            frac = min(max((target - below) / inside, 0.0), 1.0)
            out[i, 1 + q] = j + frac
            out[i, 4 + q] = j


def _log_quartiles(hist: np.ndarray) -> tuple[np.ndarray, ...]:
    """Count, median and robust sigma of ln(intensity) of each histogram (last axis), and
    the histogram bins of the three quartiles."""
    width = (_LOG_HI - _LOG_LO) / _HIST_BINS
    flat = np.ascontiguousarray(hist.reshape(-1, _HIST_BINS))
    q = np.zeros((flat.shape[0], 7))
    _quartiles_kernel(flat, q)
    q = q.reshape(hist.shape[:-1] + (7,))
    median = _LOG_LO + q[..., 2] * width
    # The histogram resolves no spread below one of its bins (and the median only to
    # within one): a floor that keeps a nearly constant pixel's own samples.
    sigma = np.maximum((q[..., 3] - q[..., 1]) * width / _IQR_SIGMA, width)
    return q[..., 0], median, sigma, q[..., 4], q[..., 5], q[..., 6]


def _bounds_of(hist: np.ndarray, k: float, k_low: float | None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Linear ``lo, hi`` bounds of each histogram, and where it has enough samples."""
    count, median, sigma, i25, i50, i75 = _log_quartiles(hist)
    enough = count >= _MIN_PRIOR
    with np.errstate(over="ignore"):
        hi = np.exp(median + k * sigma)
        lo = (np.exp(median - k_low * sigma) if k_low is not None
              else np.full(median.shape, -np.inf))
    # A quartile in an end bin (which also holds everything beyond it) bounds nothing on
    # its side; a median there, nothing at all.
    top = _HIST_BINS - 1
    end = (i50 == 0) | (i50 == top)
    lo = np.where((i25 == 0) | end, -np.inf, lo)
    hi = np.where((i75 == top) | end, np.inf, hi)
    return lo, hi, enough


def _range_bounds(prior: OutlierPrior, k: float, k_low: float | None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """``(Ry, Rx, B, 3)`` bounds per range bin from a smooth curve of log intensity in range
    per region and channel (see :func:`outlier_bounds`); infinite where there is none."""
    count, median, sigma, i25, _, i75 = _log_quartiles(prior.hist_bin)  # (Ry, Rx, B, 3)
    usable = (count >= _MIN_PRIOR) & (i25 > 0) & (i75 < _HIST_BINS - 1)
    # per (region, channel) along the bins: (Ry, Rx, 3, B)
    w = np.moveaxis(np.where(usable, count, 0.0), 2, 3)
    med = np.moveaxis(median, 2, 3)
    sig = np.moveaxis(sigma, 2, 3)
    centres = 0.5 * (prior.edges[:-1] + prior.edges[1:])
    half = 0.5 * (centres[-1] - centres[0]) if centres.size > 1 else 1.0
    t = (centres - 0.5 * (centres[0] + centres[-1])) / half  # in [-1, 1]
    design = np.stack([np.ones_like(t), t, t * t], axis=1)  # (B, 3)
    total = w.sum(axis=-1)
    safe = np.where(total > 0, total, 1.0)
    normal = np.einsum("...b,bi,bj->...ij", w, design, design)
    # A whisper of ridge on slope and curvature: with one or two usable bins the curve is
    # then their level (or line) instead of undetermined.
    normal = normal + np.diag([0.0, 1e-6, 1e-6]) * safe[..., None, None]
    normal[total == 0] = np.eye(3)
    beta = np.linalg.solve(normal, np.einsum("...b,bi,...b->...i", w, design, med)[..., None])
    # Held constant beyond the outermost usable bins (no extrapolated parabola).
    t_lo = np.where(w > 0, t, np.inf).min(axis=-1, keepdims=True)
    t_hi = np.where(w > 0, t, -np.inf).max(axis=-1, keepdims=True)
    te = np.clip(t, np.minimum(t_lo, t_hi), np.maximum(t_lo, t_hi))
    curve = beta[..., 0, :] + beta[..., 1, :] * te + beta[..., 2, :] * te * te
    within = (w * sig).sum(axis=-1) / safe
    between = (w * (med - curve) ** 2).sum(axis=-1) / safe
    spread = np.sqrt(within**2 + between)[..., None]
    with np.errstate(over="ignore"):
        hi = np.exp(curve + k * spread)
        lo = np.exp(curve - k_low * spread) if k_low is not None else np.full(hi.shape, -np.inf)
    fitted = (total >= _MIN_PRIOR)[..., None]
    hi = np.where(fitted, hi, np.inf)
    lo = np.where(fitted, lo, -np.inf)
    return np.moveaxis(lo, 3, 2), np.moveaxis(hi, 3, 2)


def outlier_bounds(prior: OutlierPrior, k: float = OUTLIER_K, k_low: float | None = None
                   ) -> OutlierBounds:
    r"""Acceptance bounds for robust statistics from an outlier prior.

    Per region and channel (and per region, range bin and channel), with :math:`m` the
    median and :math:`s = \mathrm{IQR} / 1.349` the robust standard deviation of the log
    intensities of the prior, the accepted intensities are :math:`I \le e^{m + k s}`
    (and :math:`I \ge e^{m - k_{low} s}` with ``k_low``).

    Bright outliers only, by default: what the paper's statistics must not count is light
    added in front of the seabed (marine snow, glints, a fish lit by the strobes), which
    raises a sample without bound relative to a dark seabed, while an intruder darker than
    the seabed lowers a mean by at most its share of the samples. And the log intensity of
    real seabed has a long dark tail (shadows, crevices, a dim channel near the noise
    floor; on the default simulated survey 2% of the samples of a range bin lie below
    :math:`m - 3 s`, against 0.1% above :math:`m + 3 s`), which a lower bound would trim
    as if it were outliers. Quartiles are robust to a quarter of the samples being
    outliers.

    Over all ranges (the per-pixel and grey-world statistics, Eq. 13-17, and a first test
    of every sample) :math:`m` and :math:`s` are those of the region's histogram, whose
    spread includes the fall-off over the surveyed ranges. In a range bin the location is
    that of the seabed at that range, :math:`\ln(a^* e^{-b d} + c)` of Eq. 21, and the
    spread that of the reflectance (Eq. 22); but a region's bin is seen by few of the
    prior's images (a bin of one region in a few of 50 images), whose own seabed would
    then set the bounds for all the others (measured on the default simulated survey:
    8.5% of the clean samples of such bins were rejected). So per region and channel the
    bins' medians are fitted by a count-weighted quadratic in range (the log of Eq. 21 is
    smooth in d), held constant beyond the outermost usable bin, and the spread is the
    bins' mean within-bin spread combined with the scatter of their medians about the
    curve (which holds the variation between images): the bound of bin k is
    :math:`e^{\hat m(d_k) + k \hat s}`.

    Fallbacks: a histogram with fewer than 32 samples, or with a quartile in an end bin of
    the histogram (intensities below 1e-3 or above 4), does not enter the fit or bounds
    nothing; a region with no usable bin has no range-bin bounds (the bounds over all
    ranges still apply); a quartile in an end bin of the histogram over all ranges leaves
    that side unbounded.

    Parameters
    ----------
    prior : OutlierPrior
        Histograms of the survey (or of a subsample of it).
    k : float, optional
        Upper half-width in robust standard deviations, > 0 (see :data:`OUTLIER_K`).
    k_low : float, optional
        Lower half-width, > 0; default: no lower bound.

    Returns
    -------
    OutlierBounds

    Raises
    ------
    ValueError
        If ``prior`` is not an OutlierPrior or ``k`` is not a positive number.
    """
    if not isinstance(prior, OutlierPrior):
        raise SeacolourError(f"prior must be an OutlierPrior, got {type(prior).__name__}")
    if isinstance(k, bool) or not isinstance(k, (int, float, np.integer, np.floating)) \
            or not math.isfinite(k) or k <= 0:
        raise SeacolourError(f"k must be a positive finite number, got {k!r}")
    k = float(k)
    if k_low is not None:
        if isinstance(k_low, bool) or not isinstance(k_low, (int, float, np.integer,
                                                             np.floating)) \
                or not math.isfinite(k_low) or k_low <= 0:
            raise SeacolourError(f"k_low must be a positive finite number or None, got {k_low!r}")
        k_low = float(k_low)
    p_lo, p_hi, p_ok = _bounds_of(prior.hist_all, k, k_low)
    p_lo = np.where(p_ok, p_lo, -np.inf)
    p_hi = np.where(p_ok, p_hi, np.inf)
    b_lo, b_hi = _range_bounds(prior, k, k_low)
    return OutlierBounds(height=prior.height, width=prior.width, edges=prior.edges.copy(),
                         region=prior.region, k=k, k_low=k_low, pixel_lo=p_lo, pixel_hi=p_hi,
                         bin_lo=b_lo, bin_hi=b_hi)
