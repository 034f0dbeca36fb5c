"""Fitting the correction parameters to survey statistics (Sec. III-C to III-E).

* :func:`grey_world` - one gain and offset per channel for the whole survey (Eq. 13-14).
* :func:`pixel_grey_world` - one gain and offset per pixel location and channel (Eq. 16-17).
* :func:`fit_attenuation` - the attenuation model of Eq. 21, ``mu_x(d) = a* exp(-b d) +
  c``, and the reflectance spread of Eq. 22: b and c per channel for the whole image as in
  Eq. 7, a* and sigma_R per pixel location (or grid cell), poorly sampled cells shrunk
  toward their neighbours; or all per cell (``share="cell"``).
* :func:`upsample_fit` - parameter maps fitted on a coarse grid back to full resolution, by
  blending the cells' curves; :func:`upsample_params` is the bilinear interpolation under
  it.

Units of the reflectance
------------------------
Eq. 7 and 21 only determine the product ``a* = a mu_R`` of the gain ``a`` and the mean
reflectance ``mu_R``. We fix the scale of reflectance by ``mu_R = 1``: then ``a = a*`` and
the reflectance spread ``sigma_R`` reported here is the paper's ``sigma_R / mu_R`` (the
coefficient of variation of reflectance), and Eq. 22 reads

    sigma_x(d) = a exp(-b d) sigma_R = a* exp(-b d) sigma_R,

which is all the correction of Eq. 18-20 needs.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numba import njit, prange

from seacolour.checks import check_choice, check_positive_int, check_target
from seacolour.errors import SeacolourError
from seacolour.rangemap import inpaint_ranges
from seacolour.stats import SurveyStats, global_moments, pixel_moments

Mapper = Callable[[Callable, Sequence], Sequence]

__all__ = [
    "PAPER_TARGET_MEAN",
    "PAPER_TARGET_STD",
    "REASONS",
    "STD_FLOOR",
    "AttenuationFit",
    "fit_attenuation",
    "grey_world",
    "pixel_grey_world",
    "upsample_fit",
    "upsample_params",
]

#: Fit outcome per cell and channel, as stored in :attr:`AttenuationFit.reason`.
#: 0 = fitted; anything else means the cell falls back to the per-pixel grey world.
REASONS: dict[int, str] = {
    0: "fitted",
    1: "few_samples",   # fewer than min_count range samples in the cell
    2: "narrow_range",  # fewer than min_bins occupied bins or range spread < min_spread
    3: "bound",         # b or c ended on its bound and the fit explains little (R^2)
    4: "degenerate",    # non-finite, a* <= 0 (no decay with range), unusable sigma_R
}
FITTED, FEW_SAMPLES, NARROW_RANGE, BOUND, DEGENERATE = range(5)

#: The paper's target of every channel (Bryson et al., RSS 2012; linear intensities): the
#: defaults of the grey-world functions here; the stages default to the survey's own
#: (:func:`natural_target`).
PAPER_TARGET_MEAN = 0.5
PAPER_TARGET_STD = 0.16

#: Smallest standard deviation of the original intensities used in a gain sigma_y / sigma_x
#: (a pixel that never changes would otherwise get an infinite gain).
STD_FLOOR = 1e-4

# Bounds that keep every parameter finite in float32.
_A_MIN, _A_MAX = 1e-6, 1e30
_SR_MIN, _SR_MAX = 1e-6, 1e6


def natural_target(global_mean: np.ndarray, global_std: np.ndarray) -> tuple[float, float]:
    """A target that keeps the survey's own brightness and contrast (the default).

    The paper maps every channel to mean 0.5 and std 0.16 (linear). On a real survey that
    lifts dark, low-contrast water to a bright haze: an affine map with a large offset.
    This target is the survey's mean level over the channels, ``mu_y = mean_c(mu_c)``, with
    its mean relative contrast, ``sigma_y = mu_y * mean_c(sigma_c / mu_c)``: grey world then
    balances the colour while each channel's map ``m I + n`` stays close to a pure gain
    (``n = 0`` for a channel whose contrast is the mean one), so the corrected images keep
    the exposure and contrast they were taken with. (Modes that remove the lighting keep the
    contrast of what is left instead: :meth:`seacolour.correct.CorrectionParams.mode_target`.)

    Examples
    --------
    >>> mean, std = natural_target(np.array([0.1, 0.2, 0.3]), np.array([0.05, 0.1, 0.15]))
    >>> round(mean, 6), round(std, 6)
    (0.2, 0.1)
    """
    mu = np.asarray(global_mean, dtype=np.float64)
    sigma = np.asarray(global_std, dtype=np.float64)
    mean = float(np.mean(mu))
    if not (np.isfinite(mean) and mean > 0):
        # a black survey has no level of its own: the paper's target
        return PAPER_TARGET_MEAN, PAPER_TARGET_STD
    ratio = float(np.mean(sigma / np.maximum(mu, STD_FLOOR)))
    return mean, min(max(mean * ratio, STD_FLOOR), 0.5)


def grey_world(stats: SurveyStats, target_mean: float = PAPER_TARGET_MEAN,
               target_std: float = PAPER_TARGET_STD) -> tuple[np.ndarray, np.ndarray]:
    """Survey-wide grey-world gain and offset per channel (Eq. 13-14).

    ``m = sigma_y / sigma_x`` and ``n = mu_y - m mu_x`` with ``mu_x``, ``sigma_x`` over all
    pixels of all images, so that ``I_y = m I_x + n`` (Eq. 8) has mean ``target_mean`` and
    standard deviation ``target_std`` in every channel.

    Parameters
    ----------
    stats : SurveyStats
        Accumulated statistics.
    target_mean, target_std : float, optional
        Desired mean ``mu_y`` and standard deviation ``sigma_y`` (the paper uses 0.5, 0.16).

    Returns
    -------
    m, n : numpy.ndarray
        ``(3,)`` float64 gain and offset.

    Examples
    --------
    A survey of mean 0.3 and standard deviation 0.1 in every channel, mapped to the paper's
    target (``m = 0.16 / 0.1``, ``n = 0.5 - m * 0.3``):

    >>> from seacolour.stats import SurveyStats, accumulate
    >>> stats = SurveyStats.empty(2, 3, np.linspace(1.0, 3.0, 5))
    >>> for level in (0.2, 0.4):
    ...     accumulate(stats, np.full((2, 3, 3), level, np.float32), None)
    >>> m, n = grey_world(stats, target_mean=0.5, target_std=0.16)
    >>> m.round(6).tolist(), n.round(6).tolist()
    ([1.6, 1.6, 1.6], [0.02, 0.02, 0.02])
    """
    mu_y, sigma_y = check_target(target_mean, target_std)
    mean, std = global_moments(stats)
    m = sigma_y / np.maximum(std, STD_FLOOR)
    return m, mu_y - m * mean


def pixel_grey_world(stats: SurveyStats, target_mean: float = PAPER_TARGET_MEAN,
                     target_std: float = PAPER_TARGET_STD, min_count: int = 2
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel grey-world gain and offset (Eq. 16-17), the correction of Eq. 15.

    Pixels seen fewer than ``min_count`` times use the survey-wide moments of their
    channel (see :func:`seacolour.stats.pixel_moments`).

    Returns
    -------
    m, n : numpy.ndarray
        ``(H, W, 3)`` float64 gain and offset.

    Examples
    --------
    The darker (vignetted) left pixel gets the larger gain, so both reach the target:

    >>> from seacolour.stats import SurveyStats, accumulate
    >>> stats = SurveyStats.empty(1, 2, np.linspace(1.0, 3.0, 5))
    >>> for gain in (1.0, 2.0):
    ...     accumulate(stats, gain * np.array([[[0.1] * 3, [0.3] * 3]], np.float32), None)
    >>> m, n = pixel_grey_world(stats, target_mean=0.5, target_std=0.16)
    >>> m.shape, m[0, :, 0].round(6).tolist(), n[0, :, 0].round(6).tolist()
    ((1, 2, 3), [3.2, 1.066667], [0.02, 0.02])
    """
    mu_y, sigma_y = check_target(target_mean, target_std)
    mean, std = pixel_moments(stats, min_count=min_count)
    m = sigma_y / np.maximum(std, STD_FLOOR)
    return m, mu_y - m * mean


@dataclass(frozen=True, eq=False)
class AttenuationFit:
    """Attenuation-model parameters per grid cell and channel (Eq. 21-22).

    With b and c shared across the image (``options["share"] == "image"``, the default of
    :func:`fit_attenuation`), ``b`` and ``c`` hold the same value in every cell. Cells
    whose ``reason`` is not 0 (see :data:`REASONS`) are not fitted; their parameters
    hold the cell's grey-world curve (``b = 0``, ``c = 0``, ``a*`` the cell mean, ``a*
    sigma_R`` the cell standard deviation) so that every entry is finite, but the correction
    uses the per-pixel grey world there.

    Attributes
    ----------
    height, width, grid : int
        Image size and the grid stride S the cells live on (``(Hc, Wc) = ceil(size / S)``).
    edges : numpy.ndarray
        The range-bin edges of the statistics (metres).
    a_star, b, c, sigma_r : numpy.ndarray
        ``(Hc, Wc, 3)`` float32: ``mu_x(d) = a* exp(-b d) + c`` and ``sigma_x(d) = a* exp(-b d)
        sigma_r`` (reflectance in units of its mean, see the module docstring).
    r2 : numpy.ndarray
        ``(Hc, Wc, 3)`` float32 coefficient of determination of the fit to the bin means
        (count-weighted; 0 where not fitted).
    reason : numpy.ndarray
        ``(Hc, Wc, 3)`` uint8 fit outcome, keys of :data:`REASONS`.
    samples : numpy.ndarray
        ``(Hc, Wc)`` int64 range samples per cell.
    options : dict
        The fit options used.
    diagnostics : dict
        Reason name -> number of (cell, channel) fits with that outcome.
    """

    height: int
    width: int
    grid: int
    edges: np.ndarray
    a_star: np.ndarray
    b: np.ndarray
    c: np.ndarray
    sigma_r: np.ndarray
    r2: np.ndarray
    reason: np.ndarray
    samples: np.ndarray
    options: dict = field(default_factory=dict)
    diagnostics: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("height", "width", "grid"):
            check_positive_int(name, getattr(self, name))
        shape = (-(-self.height // self.grid), -(-self.width // self.grid), 3)
        for name, dtype, shp in (("a_star", np.float32, shape), ("b", np.float32, shape),
                                 ("c", np.float32, shape), ("sigma_r", np.float32, shape),
                                 ("r2", np.float32, shape), ("reason", np.uint8, shape),
                                 ("samples", np.int64, shape[:2])):
            value = getattr(self, name)
            if not isinstance(value, np.ndarray) or value.shape != shp or value.dtype != dtype:
                got = (f"{value.dtype} array of shape {value.shape}"
                       if isinstance(value, np.ndarray) else type(value).__name__)
                raise SeacolourError(f"{name} must be a {np.dtype(dtype)} array of shape {shp}, "
                                     f"got {got}")
            if value.dtype.kind == "f" and not np.isfinite(value).all():
                raise SeacolourError(f"{name} has non-finite values")
        if (self.a_star <= 0).any() or (self.sigma_r <= 0).any():
            raise SeacolourError("a_star and sigma_r must be > 0")
        if (self.b < 0).any():
            raise SeacolourError("b must be >= 0")
        if self.reason.max(initial=0) >= len(REASONS):
            raise SeacolourError(f"reason holds unknown codes (max {int(self.reason.max())})")
        edges = np.asarray(self.edges, dtype=np.float64)
        if edges.ndim != 1 or edges.size < 2 or not (np.diff(edges) > 0).all():
            raise SeacolourError(f"edges must be strictly increasing, got {self.edges!r}")
        object.__setattr__(self, "edges", edges)

    @property
    def fitted(self) -> np.ndarray:
        """``(Hc, Wc, 3)`` bool: where the attenuation model was fitted (reason 0)."""
        return self.reason == FITTED


# --------------------------------------------------------------------------------------
# The batched fit
# --------------------------------------------------------------------------------------

@njit(cache=True, nogil=True, error_model="numpy")
def _basis(b, d, v, nk, x):
    # Mean of exp(-b d) over a bin of mean range d and range variance v, to second order:
    # E[exp(-b d')] ~ exp(-b d) (1 + b^2 v / 2). Removes most of the binning bias.
    for k in range(nk):
        x[k] = math.exp(-b * d[k]) * (1.0 + 0.5 * b * b * v[k])


@njit(cache=True, nogil=True, error_model="numpy")
def _x_moments(x, w, nk, sw):
    """Weighted mean of the basis and its centred sum of squares (shared by channels)."""
    sx = 0.0
    for k in range(nk):
        sx += w[k] * x[k]
    xbar = sx / sw
    cxx = 0.0
    for k in range(nk):
        dx = x[k] - xbar
        cxx += w[k] * dx * dx
    return xbar, cxx


@njit(cache=True, nogil=True, error_model="numpy")
def _solve_linear(xbar, cxx, cxy, sw, ybar, cyy, c_lo, c_hi):
    """min sum_k w_k (y_k - a x_k - c)^2 s.t. a >= 0, c_lo <= c <= c_hi: (rss, a, c).

    From the centred moments ``cxx = sum w (x - xbar)^2``, ``cxy = sum w (x - xbar)(y -
    ybar)``, ``cyy = sum w (y - ybar)^2``: the unconstrained 2x2 solution, else the bound
    it violates (the KKT point of this two-variable problem).
    """
    # A constant basis (b = 0: exp(-b d) = 1 is spanned by the offset) or a slope of the
    # wrong sign (a* > 0 is a bound) leaves the constant model; the profile stays
    # continuous in b.
    if cxx > 1e-300 and cxy > 0.0:
        a = cxy / cxx
        c = ybar - a * xbar
        if c_lo <= c <= c_hi:
            return max(cyy - cxy * a, 0.0), a, c
        c = c_lo if c < c_lo else c_hi
        dy = ybar - c
        sxx = cxx + sw * xbar * xbar
        sxy = cxy + sw * xbar * dy
        if sxy > 0.0:
            a = sxy / sxx
            return max(cyy + sw * dy * dy - sxy * a, 0.0), a, c
    c = min(max(ybar, c_lo), c_hi)
    dy = ybar - c
    return cyy + sw * dy * dy, 0.0, c


@njit(cache=True, nogil=True, error_model="numpy")
def _profile(b, w, d, v, y, nk, sw, ybar, cyy, c_lo, c_hi, x):
    """Variable projection: for fixed b, the constrained LS (a*, c): (rss, a, c)."""
    if b > 0.0:
        _basis(b, d, v, nk, x)
    else:
        for k in range(nk):
            x[k] = 1.0
    xbar, cxx = _x_moments(x, w, nk, sw)
    cxy = 0.0
    for k in range(nk):
        # sum w (x - xbar) = 0, so ybar need not be subtracted.
        cxy += w[k] * (x[k] - xbar) * y[k]
    return _solve_linear(xbar, cxx, cxy, sw, ybar, cyy, c_lo, c_hi)


@njit(cache=True, nogil=True, error_model="numpy")
def _brent(lo, x0, hi, w, d, v, y, nk, sw, ybar, cyy, c_lo, c_hi, xbuf, fx0):
    """Brent's parabolic/golden minimisation of the profile on [lo, hi] from x0."""
    cgold = 0.3819660112501051
    a = lo
    bb = hi
    x = x0
    wpt = x0
    vpt = x0
    fx = fx0
    fw = fx0
    fv = fx0
    dstep = 0.0
    e = 0.0
    for _ in range(100):
        xm = 0.5 * (a + bb)
        tol1 = 1e-4 * abs(x) + 1e-5
        tol2 = 2.0 * tol1
        if abs(x - xm) <= tol2 - 0.5 * (bb - a):
            break
        golden = True
        if abs(e) > tol1:
            r = (x - wpt) * (fx - fv)
            q = (x - vpt) * (fx - fw)
            p = (x - vpt) * q - (x - wpt) * r
            q = 2.0 * (q - r)
            if q > 0.0:
                p = -p
            q = abs(q)
            etemp = e
            e = dstep
            if not (abs(p) >= abs(0.5 * q * etemp) or p <= q * (a - x) or p >= q * (bb - x)):
                dstep = p / q
                u = x + dstep
                if u - a < tol2 or bb - u < tol2:
                    dstep = tol1 if xm >= x else -tol1
                golden = False
        if golden:
            e = (a - x) if x >= xm else (bb - x)
            dstep = cgold * e
        if abs(dstep) >= tol1:
            u = x + dstep
        else:
            u = x + (tol1 if dstep >= 0 else -tol1)
        u = min(max(u, lo), hi)
        fu = _profile(u, w, d, v, y, nk, sw, ybar, cyy, c_lo, c_hi, xbuf)[0]
        if fu <= fx:
            if u >= x:
                a = x
            else:
                bb = x
            vpt = wpt
            fv = fw
            wpt = x
            fw = fx
            x = u
            fx = fu
        else:
            if u < x:
                a = u
            else:
                bb = u
            if fu <= fw or wpt == x:
                vpt = wpt
                fv = fw
                wpt = u
                fw = fu
            elif fu <= fv or vpt == x or vpt == wpt:
                vpt = u
                fv = fu
    return x


# error_model='numpy': a division by zero gives inf/nan, which the checks below catch,
# instead of raising inside the parallel loop.
def _fit_cells(moments, b_lo, b_hi, c_lo, c_hi, n_search, min_count, min_bins, min_spread,
                min_r2, out_a, out_b, out_c, out_sr, out_r2, out_reason):
    n_cells, nb, _ = moments.shape
    n_chunks = min(n_cells, 1024)
    chunk = (n_cells + n_chunks - 1) // n_chunks
    bound_tol = 1e-3 * (b_hi - b_lo)
    for ic in prange(n_chunks):
        w = np.empty(nb)
        d = np.empty(nb)
        v = np.empty(nb)
        y = np.empty((3, nb))
        s = np.empty((3, nb))
        x = np.empty(nb)
        xe = np.empty(nb)
        q = np.empty(nb)
        ybar = np.empty(3)
        cyy = np.empty(3)
        best_f = np.empty(3)
        best_j = np.empty(3, np.int64)
        for i in range(ic * chunk, min((ic + 1) * chunk, n_cells)):
            nk = 0
            total = 0.0
            for k in range(nb):
                rec = moments[i, k]
                fn = rec[0]
                if not (fn > 0.0):
                    continue
                dm = rec[1] / fn
                w[nk] = fn
                d[nk] = dm
                v[nk] = max(rec[2] / fn - dm * dm, 0.0)
                for ch in range(3):
                    ym = rec[3 + ch] / fn
                    y[ch, nk] = ym
                    s[ch, nk] = max(rec[6 + ch] / fn - ym * ym, 0.0)
                nk += 1
                total += fn
            if total < min_count:
                for ch in range(3):
                    out_reason[i, ch] = 1
                continue
            if nk < min_bins or d[nk - 1] - d[0] < min_spread:
                for ch in range(3):
                    out_reason[i, ch] = 2
                continue
            sw = total
            for ch in range(3):
                acc = 0.0
                for k in range(nk):
                    acc += w[k] * y[ch, k]
                ybar[ch] = acc / sw
                acc = 0.0
                for k in range(nk):
                    dy = y[ch, k] - ybar[ch]
                    acc += w[k] * dy * dy
                cyy[ch] = acc
                best_f[ch] = np.inf
                best_j[ch] = 0
            # Data-driven start: the profile on a coarse grid of b, the basis shared by the
            # three channels; then Brent's method in the bracket around the best grid point.
            # exp(-b_j d) on the even grid b_j = b_lo + j step by recurrence: two exps per
            # bin instead of n_search (exp dominates the cost of the fit).
            step = (b_hi - b_lo) / (n_search - 1)
            for k in range(nk):
                xe[k] = math.exp(-b_lo * d[k])
                q[k] = math.exp(-step * d[k])
            for j in range(n_search):
                bj = b_lo + step * j
                for k in range(nk):
                    x[k] = xe[k] * (1.0 + 0.5 * bj * bj * v[k])
                    xe[k] *= q[k]
                xbar, cxx = _x_moments(x, w, nk, sw)
                c0 = 0.0
                c1 = 0.0
                c2 = 0.0
                for k in range(nk):
                    wdx = w[k] * (x[k] - xbar)
                    c0 += wdx * y[0, k]
                    c1 += wdx * y[1, k]
                    c2 += wdx * y[2, k]
                for ch in range(3):
                    cxy = c0 if ch == 0 else (c1 if ch == 1 else c2)
                    f = _solve_linear(xbar, cxx, cxy, sw, ybar[ch], cyy[ch], c_lo, c_hi)[0]
                    if f < best_f[ch]:
                        best_f[ch] = f
                        best_j[ch] = j
            for ch in range(3):
                j = best_j[ch]
                x0 = b_lo + step * j
                lo = max(b_lo, x0 - step)
                hi = min(b_hi, x0 + step)
                bf = _brent(lo, x0, hi, w, d, v, y[ch], nk, sw, ybar[ch], cyy[ch], c_lo, c_hi,
                            x, best_f[ch])
                rss, a, c = _profile(bf, w, d, v, y[ch], nk, sw, ybar[ch], cyy[ch], c_lo, c_hi,
                                     x)
                r2 = 1.0 - rss / cyy[ch] if cyy[ch] > 0.0 else 0.0
                # sigma_R^2 (Eq. 22): mean square of the inverted reflectances about their
                # model mean 1, from the bin moments (see fit_attenuation's docstring).
                _basis(bf, d, v, nk, x)
                acc = 0.0 if a > _A_MIN else np.nan  # no decay: nothing to invert
                for k in range(nk if a > _A_MIN else 0):
                    g = a * x[k]
                    res = y[ch, k] - (g + c)
                    bv = bf * bf * v[k]
                    acc += w[k] * ((s[ch, k] + res * res) / (g * g) - bv) / (1.0 + bv)
                sr = math.sqrt(max(acc / sw, 0.0))
                reason = 0
                if not (math.isfinite(a) and math.isfinite(c) and math.isfinite(sr)
                        and math.isfinite(bf)):
                    reason = 4
                elif a <= _A_MIN or a > _A_MAX or sr < _SR_MIN or sr > _SR_MAX:
                    reason = 4
                elif r2 < min_r2 and (bf <= b_lo + bound_tol or bf >= b_hi - bound_tol
                                      or c <= c_lo or c >= c_hi):
                    reason = 3
                out_reason[i, ch] = reason
                out_a[i, ch] = a
                out_b[i, ch] = bf
                out_c[i, ch] = c
                out_sr[i, ch] = sr
                out_r2[i, ch] = r2


# One kernel, two compilations: the parallel one for a whole fit in this process, the
# serial one (GIL released) for bands of rows run by a scheduler's own threads or processes,
# since numba's default threading layer must not be entered from several threads at once.
# Each cell is fitted by the same operations in both, so the results are identical.
_fit_kernel = njit(cache=True, parallel=True, error_model="numpy")(_fit_cells)
_fit_kernel_serial = njit(cache=True, nogil=True, error_model="numpy")(_fit_cells)


def _fit_rows(job: tuple) -> tuple[np.ndarray, ...]:
    """Fit a band of cells: ``job = (moments (n, nb, 9), *kernel options)``."""
    moments, *options = job
    shape = (moments.shape[0], 3)
    out = [np.zeros(shape) for _ in range(5)] + [np.zeros(shape, np.uint8)]
    _fit_kernel_serial(moments, *options, *out)
    return tuple(out)


_ROBUST_ITERATIONS = 3


def _robust_fit(moments: np.ndarray, run) -> tuple[np.ndarray, ...]:
    """``fit_attenuation(robust=True)``: stratified, Huber-reweighted fits per channel.

    A bin's weight is its count times a factor; scaling all of a bin's moments by the factor
    changes its weight and nothing else (means and variances are ratios of its moments).
    """
    n = moments[..., 0]
    occupied = n > 0
    cap = _row_median(np.where(occupied, n, np.nan))
    stratified = np.where(occupied, np.minimum(n, np.nan_to_num(cap)) / np.maximum(n, 1), 0.0)

    def reweighted(factor: np.ndarray) -> np.ndarray:
        # Keep each cell's total count, so the min_count rule sees the real sample size.
        total = (n * factor).sum(axis=1, keepdims=True)
        scale = np.where(total > 0, n.sum(axis=1, keepdims=True) / np.maximum(total, 1e-300),
                         0.0)
        return moments * (factor * scale)[..., None]

    out = run(reweighted(stratified))
    with np.errstate(invalid="ignore", divide="ignore"):
        d = moments[..., 1] / n
        v = np.maximum(moments[..., 2] / n - d * d, 0.0)
    for _ in range(_ROBUST_ITERATIONS):
        per_channel = []
        for ch in range(3):
            a, b, c = (o[:, ch:ch + 1] for o in out[:3])
            with np.errstate(invalid="ignore", over="ignore"):
                mu = a * np.exp(-b * d) * (1 + 0.5 * b * b * v) + c
                res = np.abs(moments[..., 3 + ch] / n - mu)
                res = np.where(occupied, res, np.nan)
                scale = 1.4826 * _row_median(res)
                huber = np.where(res > _HUBER * scale, _HUBER * scale / res, 1.0)
            huber = np.where(occupied & np.isfinite(huber), huber, 0.0)
            fitted = (out[5][:, ch] == FITTED)[:, None]
            per_channel.append(run(reweighted(np.where(fitted, stratified * huber,
                                                        stratified))))
        out = tuple(np.stack([per_channel[ch][k][:, ch] for ch in range(3)], axis=1)
                    for k in range(6))
    return out


_HUBER = 1.345


def _row_median(values: np.ndarray) -> np.ndarray:
    """``(n, 1)`` median of each row's finite values (NaN for a row without any)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # rows of empty cells: all NaN
        return np.nanmedian(values, axis=1, keepdims=True)


def _cell_moments(stats: SurveyStats) -> tuple[np.ndarray, np.ndarray]:
    """Pooled mean and std of each grid cell's pixels over all images (any range)."""
    s = stats.grid
    hc, wc = stats.cell_shape
    pad = ((0, hc * s - stats.height), (0, wc * s - stats.width), (0, 0))

    def pool(a: np.ndarray) -> np.ndarray:
        return np.pad(a, pad).reshape(hc, s, wc, s, 3).sum(axis=(1, 3))

    n = pool(stats.pixel_count).astype(np.float64)
    g_mean, g_std = (global_moments(stats) if (stats.global_count > 0).all()
                     else (np.zeros(3), np.zeros(3)))
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = pool(stats.pixel_sum) / n
        std = np.sqrt(np.maximum(pool(stats.pixel_sumsq) / n - mean * mean, 0.0))
    mean = np.where(n > 1, mean, g_mean)
    std = np.where(n > 1, std, g_std)
    return mean, std


# --------------------------------------------------------------------------------------
# The shared fit: b(lambda), c(lambda) for the whole image, a* per cell (Eq. 7)
# --------------------------------------------------------------------------------------

#: How :func:`fit_attenuation` shares the parameters of Eq. 21 between grid cells.
SHARES = ("image", "cell")

#: Default upper bound on b as a multiple of 1 / (mean range): exp(-b d) at the mean range
#: then stays above e^-12.5 (5/m at 2.5 m). A ratio, so that ranges in any unit (SfM model
#: units) give the same fit.
B_RANGE_MAX = 12.5
#: Default least spread of range, as a share of the mean range, that makes b measurable.
MIN_SPREAD_SHARE = 0.1
#: Reach (Gaussian sigma, in cells) of the pooled local curve that poorly constrained
#: cells are shrunk toward.
_POOL_SIGMA = 1.0
_SHARED_ITERATIONS = 3
#: Most cells the shared b, c are searched on (finer grids are pooled into blocks).
_SEARCH_CELLS = 4096


def _mean_range(moments: np.ndarray, edges: np.ndarray) -> float:
    """Count-weighted mean range of all binned samples (the bins' middle without any)."""
    count = float(moments[..., 0].sum())
    if count > 0:
        mean = float(moments[..., 1].sum()) / count
        if math.isfinite(mean) and mean > 0:
            return mean
    return float(0.5 * (edges[0] + edges[-1]))


def _pooled(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Weighted local mean of a ``(Hc, Wc)`` map: the pooled value around each cell.

    A normalised Gaussian convolution (sigma :data:`_POOL_SIGMA` cells); cells with no
    weighted neighbour within reach take the smooth fill of the rest
    (:func:`seacolour.rangemap.inpaint_ranges`), or the overall weighted mean.
    """
    import cv2  # optional at import: only this fill needs OpenCV

    w = np.where(np.isfinite(values), weights, 0.0).astype(np.float64)
    total = w.sum()
    if not total > 0:
        return np.zeros_like(values, dtype=np.float64)
    v = np.where(w > 0, values, 0.0).astype(np.float64)
    blur = {"ksize": (0, 0), "sigmaX": _POOL_SIGMA, "borderType": cv2.BORDER_REFLECT}
    num = cv2.GaussianBlur(v * w, **blur)
    den = cv2.GaussianBlur(w, **blur)
    reach = den > 1e-9 * total / w.size
    pooled = np.where(reach, num / np.where(reach, den, 1.0), np.nan)
    if not reach.all():
        # inpaint_ranges fills non-positive values too: shift to keep them.
        shift = 1.0 - min(float(np.nanmin(pooled)), 0.0)
        pooled = inpaint_ranges(pooled + shift) - shift
        if not np.isfinite(pooled).all():
            pooled = np.full(values.shape, float((v * w).sum() / total))
    return pooled


@njit(cache=True, nogil=True, error_model="numpy")
def _shared_profile(b, cell, d, v, y, w, c_lo, c_hi, a):
    """For fixed b: least-squares shared c and per-cell a* >= 0 (into ``a``): (rss, c).

    With ``a_i = (sxy_i - c sx_i) / sxx_i`` the residual is quadratic in c, minimised by
    ``c = sum_i (sy_i - sx_i sxy_i / sxx_i) / sum_i (sw_i - sx_i^2 / sxx_i)``, clipped to
    its bounds; ``den = 0`` (exp(-b d) constant in every cell, b = 0) leaves c and a* one
    thing, and c takes its lower bound.
    """
    n_cells = a.shape[0]
    sw = np.zeros(n_cells)
    sy = np.zeros(n_cells)
    sx = np.zeros(n_cells)
    sxy = np.zeros(n_cells)
    sxx = np.zeros(n_cells)
    m = cell.shape[0]
    x = np.empty(m)
    for r in range(m):
        xr = math.exp(-b * d[r]) * (1.0 + 0.5 * b * b * v[r])
        x[r] = xr
        i = cell[r]
        wr = w[r]
        sw[i] += wr
        sy[i] += wr * y[r]
        sx[i] += wr * xr
        sxy[i] += wr * xr * y[r]
        sxx[i] += wr * xr * xr
    num = 0.0
    den = 0.0
    total = 0.0
    for i in range(n_cells):
        total += sw[i]
        if sxx[i] > 0.0:
            num += sy[i] - sx[i] * sxy[i] / sxx[i]
            den += sw[i] - sx[i] * sx[i] / sxx[i]
    c = num / den if den > 1e-12 * max(total, 1e-300) else c_lo
    c = min(max(c, c_lo), c_hi)
    for i in range(n_cells):
        a[i] = max((sxy[i] - c * sx[i]) / sxx[i], 0.0) if sxx[i] > 0.0 else 0.0
    rss = 0.0
    for r in range(m):
        res = y[r] - a[cell[r]] * x[r] - c
        rss += w[r] * res * res
    return rss, c


def _relative(res: np.ndarray, curve: np.ndarray) -> np.ndarray:
    """``|res| / curve``, infinite where the curve is 0 (a cell without signal)."""
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
        return np.where(curve > 0, np.abs(res) / np.where(curve > 0, curve, 1.0), np.inf)


def _huber(z: np.ndarray, scale: float) -> np.ndarray:
    """Huber weights of residuals ``z`` (>= 0, possibly infinite) at a robust ``scale``."""
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
        weight = np.where(z > _HUBER * scale, _HUBER * scale / z, 1.0)
    return np.where(np.isfinite(weight), weight, 0.0)


def _shared_channel(cell, d, v, y, w0, n_cells, b_lo, b_hi, c_lo, c_hi, n_search,
                    b_known=None):
    """Eq. 21 with b, c shared by all cells and a* per cell, for one channel.

    The occupied (cell, bin) records come flat: ``cell`` index, mean range ``d``, range
    variance ``v``, mean intensity ``y`` and base weight ``w0`` (the count). Variable
    projection: for fixed b, the least-squares ``c`` and per-cell ``a*`` are in closed form
    (below); the residual is minimised over b on a grid of ``n_search`` points, then by
    bounded Brent in the bracket around the best, iteratively reweighted with a Huber loss
    on the records' residuals relative to the curve (outlying bins: fish, glints, a patch
    of bright sediment in a few frames).

    With ``b_known`` (measured elsewhere: SfM tracks), b is that value and only ``c`` and
    ``a*`` are fitted, with the same reweighting.

    Returns ``(b, c, a, x, w)``: per-cell ``a`` (before any shrinkage), and per record the
    basis ``x`` at b and the final weight ``w``.
    """
    from scipy.optimize import minimize_scalar

    a_buf = np.empty(n_cells)

    def solve(b, w):
        rss, c = _shared_profile(b, cell, d, v, y, w, c_lo, c_hi, a_buf)
        return rss, c

    def state(b, w):
        _, c = solve(b, w)
        x = np.exp(-b * d) * (1.0 + 0.5 * b * b * v)
        a = a_buf.copy()
        return c, a, x, y - a[cell] * x - c

    w = w0
    lo, hi, points = b_lo, b_hi, n_search
    for it in range(_SHARED_ITERATIONS + 1):
        if b_known is not None:
            b = float(b_known)
        else:
            grid = np.linspace(lo, hi, points)
            f = [solve(bj, w)[0] for bj in grid]
            j = int(np.argmin(f))
            left, right = grid[max(j - 1, 0)], grid[min(j + 1, points - 1)]
            best = minimize_scalar(lambda bb, w=w: solve(bb, w)[0], bounds=(left, right),
                                   method="bounded",
                                   options={"xatol": 1e-6 * (b_hi - b_lo)})
            b = float(best.x) if best.fun <= f[j] else float(grid[j])
        c, a, x, res = state(b, w)
        if it == _SHARED_ITERATIONS:
            break
        # Huber weights on the relative residual: a bin mean's error is mostly the texture
        # of the few scene patches it saw, a share of the curve whatever the count (the
        # pixels of a cell and the frames that overlap see the same patches, so the count
        # overstates the independent samples); the scale is their robust spread.
        z = _relative(res, a[cell] * x)
        scale = 1.4826 * float(np.median(z)) if z.size else 0.0
        if not scale > 0:
            break
        w = w0 * _huber(z, scale)
        # Reweighting moves b a little: search near the last b only.
        step = (b_hi - b_lo) / (n_search - 1)
        lo, hi, points = max(b_lo, b - 4 * step), min(b_hi, b + 4 * step), 9
    return b, c, a, x, w


def _records(moments: np.ndarray, robust: bool) -> tuple[np.ndarray, ...]:
    """Occupied (cell, bin) records: cell index, count, mean range, range variance, the
    raw moments and the base weight (the count, range-stratified with ``robust``)."""
    counts = moments[..., 0]
    cell, k = np.nonzero(counts > 0)
    rec = moments[cell, k]
    n = rec[:, 0]
    d = rec[:, 1] / n
    v = np.maximum(rec[:, 2] / n - d * d, 0.0)
    w0 = n.copy()
    if robust:
        # Range-stratified: each bin's weight capped at its cell's median bin count.
        cap = np.nan_to_num(_row_median(np.where(counts > 0, counts, np.nan)))[:, 0]
        w0 = np.minimum(n, cap[cell])
    return cell, n, d, v, rec, w0


def _fit_shared(moments: np.ndarray, cell_shape: tuple[int, int], b_lo: float, b_hi: float,
                c_lo: float, c_hi: float, n_search: int, min_count: float, min_bins: int,
                min_spread: float, min_r2: float, robust: bool,
                b_known: np.ndarray | None = None, c_known: np.ndarray | None = None
                ) -> tuple[np.ndarray, ...]:
    """``fit_attenuation(share="image")``: shared b, c per channel; shrunk per-cell a*
    (``b_known``, ``c_known``: per channel, b and c where finite)."""
    n_cells, nb, _ = moments.shape
    hc, wc = cell_shape
    out = [np.zeros((n_cells, 3)) for _ in range(5)] + [np.zeros((n_cells, 3), np.uint8)]
    out_a, out_b, out_c, out_sr, out_r2, out_reason = out
    counts = moments[..., 0]
    cell, n, d, v, rec, w0 = _records(moments, robust)
    # Survey-wide identifiability of b: enough samples, occupied bins and spread of range.
    pooled_n = counts.sum(axis=0)
    used = pooled_n > 0
    pooled_d = moments[..., 1].sum(axis=0)[used] / pooled_n[used]
    if n.sum() < min_count:
        out_reason[:] = FEW_SAMPLES
        return tuple(out)
    if used.sum() < min_bins or pooled_d.max() - pooled_d.min() < min_spread:
        out_reason[:] = NARROW_RANGE
        return tuple(out)
    # Two numbers per channel need no more than a few thousand cells: on a finer grid, b
    # and c are searched on blocks of cells (their moments summed, exactly the statistics
    # of the larger cell), and only a* is solved per cell.
    block = max(1, math.ceil(math.sqrt(n_cells / _SEARCH_CELLS)))
    if block > 1:
        hb, wb = -(-hc // block), -(-wc // block)
        padded = np.zeros((hb * block, wb * block, nb, 9))
        padded[:hc, :wc] = moments.reshape(hc, wc, nb, 9)
        coarse = padded.reshape(hb, block, wb, block, nb, 9).sum(axis=(1, 3))
        search = _records(coarse.reshape(hb * wb, nb, 9), robust) + (hb * wb,)
    else:
        search = (cell, n, d, v, rec, w0, n_cells)

    def per_cell(values):
        return np.bincount(cell, weights=values, minlength=n_cells)

    a = np.empty(n_cells)
    for ch in range(3):
        y = rec[:, 3 + ch] / n
        s2 = np.maximum(rec[:, 6 + ch] / n - y * y, 0.0)
        s_cell, s_n, s_d, s_v, s_rec, s_w0, s_cells = search
        known = None if b_known is None or not np.isfinite(b_known[ch]) \
            else min(max(float(b_known[ch]), b_lo), b_hi)
        c_range = (c_lo, c_hi) if c_known is None or not np.isfinite(c_known[ch]) \
            else (min(max(float(c_known[ch]), c_lo), c_hi),) * 2
        b, c, a_s, x, w = _shared_channel(s_cell, s_d, s_v, s_rec[:, 3 + ch] / s_n, s_w0,
                                          s_cells, b_lo, b_hi, *c_range, n_search, known)
        if block > 1:
            # a* per cell at the shared b, c, with one Huber step on this grid's records.
            x = np.exp(-b * d) * (1.0 + 0.5 * b * b * v)
            _shared_profile(b, cell, d, v, y, w0, c, c, a)
            z = _relative(y - a[cell] * x - c, a[cell] * x)
            scale = 1.4826 * float(np.median(z))
            w = w0 * _huber(z, scale) if scale > 0 else w0
            _shared_profile(b, cell, d, v, y, w, c, c, a)
        else:
            a = a_s
        if not (math.isfinite(b) and math.isfinite(c) and np.isfinite(a).all()):
            out_reason[:, ch] = DEGENERATE
            continue
        sw = per_cell(w)
        has = sw > 0
        sw_safe = np.where(has, sw, 1.0)
        ybar = per_cell(w * y) / sw_safe
        cyy = per_cell(w * (y - ybar[cell]) ** 2)
        res = y - a[cell] * x - c
        rss = per_cell(w * res * res)
        # Only b on a bound makes the shared curve suspect (no decay at all, or a cap that
        # cuts it short); c on its bound is a physical value (no backscatter, c_lo = 0).
        # R^2 is against each cell's own constant: what the range explains.
        total_r2 = 1.0 - rss.sum() / cyy.sum() if cyy.sum() > 0 else 0.0
        tol = 1e-3 * (b_hi - b_lo)
        if known is None and (b <= b_lo + tol or b >= b_hi - tol) and total_r2 < min_r2:
            out_reason[:, ch] = BOUND
            continue
        # Shrink each cell's a* toward the pooled a* of its neighbourhood in proportion to
        # how well its own samples pin it: with precision sxx = sum w x^2 against a prior
        # worth min_count typical samples, a well-sampled cell keeps its own value and a
        # cell without samples takes the pooled one (no hard fallback, no seam).
        sxx = per_cell(w * x * x)
        typical = float(np.median(sxx[has] / sw[has])) if has.any() else 1.0
        prior = min_count * typical
        pool_a = _pooled(a.reshape(hc, wc), sxx.reshape(hc, wc)).ravel()
        a_s = (sxx * a + prior * pool_a) / (sxx + prior)
        # Eq. 22 per cell with the shrunk a*, then its sigma_R^2 shrunk likewise by count.
        g = a_s[cell] * x
        res = y - g - c
        bv = b * b * v
        with np.errstate(divide="ignore", invalid="ignore"):
            term = np.where(g > 0, ((s2 + res * res) / np.where(g > 0, g * g, 1.0) - bv)
                            / (1.0 + bv), 0.0)
        sr2 = np.where(has, per_cell(w * term) / sw_safe, np.nan)
        pool_sr2 = _pooled(sr2.reshape(hc, wc), sw.reshape(hc, wc)).ravel()
        sr2 = np.where(has, (sw * sr2 + min_count * pool_sr2) / (sw + min_count), pool_sr2)
        sr = np.sqrt(np.maximum(sr2, 0.0))
        rss_s = per_cell(w * res * res)
        out_a[:, ch] = a_s
        out_b[:, ch] = b
        out_c[:, ch] = c
        out_sr[:, ch] = sr
        out_r2[:, ch] = np.where(cyy > 0, np.clip(1.0 - rss_s / np.where(cyy > 0, cyy, 1.0),
                                                  0.0, 1.0), 0.0)
        bad = ~(np.isfinite(a_s) & np.isfinite(sr) & (a_s > _A_MIN) & (a_s < _A_MAX)
                & (sr >= _SR_MIN) & (sr <= _SR_MAX))
        out_reason[:, ch] = np.where(bad, DEGENERATE, FITTED)
    return tuple(out)


def fit_attenuation(stats: SurveyStats, *, share: str = "image",
                    b_bounds: tuple[float, float] | None = None,
                    c_bounds: tuple[float, float] = (0.0, 1.0), min_count: int = 30,
                    min_bins: int = 4, min_spread: float | None = None, min_r2: float = 0.5,
                    search_points: int = 16, robust: bool = False,
                    b_known: Sequence[float] | np.ndarray | None = None,
                    c_known: Sequence[float] | np.ndarray | None = None,
                    mapper: Mapper | None = None, row_chunk: int = 16) -> AttenuationFit:
    r"""Fit the attenuation model of Eq. 21-22: per channel, b and c shared, a* per cell.

    Eq. 7, the image formation behind Eq. 21, has one attenuation ``b(lambda)`` and one
    offset ``c(lambda)`` for the whole image; only the lighting ``a(u, v, lambda)`` varies
    across it. ``share="image"`` (the default) fits it so: b and c per channel from every
    cell at once, a* per cell (``share="cell"``: all three per cell, below).

    Shared fit: :math:`\min_{b, c, a^*_i} \sum_i \sum_k n_{ik} (\bar I_{ik} - a^*_i x_{ik}(b)
    - c)^2`. For fixed b the per-cell a* (>= 0) and the shared c (in ``c_bounds``) are in
    closed form (the residual is quadratic in c once each a* is profiled out); b is searched
    on ``2 * search_points`` values spanning ``b_bounds``, then by bounded Brent, with a
    Huber loss on the bins' residuals relative to the curve (iteratively
    reweighted: a few per cent of outlying bins - marine snow, fish, glints the statistics
    kept - move b little; see the tests for the figures). On grids of more than 4096 cells,
    b and c are searched on blocks of cells (their summed moments), then a* solved per cell.
    A cell's a* is then shrunk toward the pooled a* of its neighbourhood (a Gaussian of one
    cell, normalised by each cell's precision :math:`\sum_k n_k x_k^2`) with a prior worth
    ``min_count`` samples, and its :math:`\sigma_R^2` likewise by count: a well-sampled
    cell keeps its own values, a cell with few or no range samples takes its neighbours'
    (no hard fallback, no seam). Only the whole image can fall back, per channel: too few
    samples or too narrow a spread of range in the survey, b on a bound with ``R^2 <
    min_r2`` (R^2 against each cell's own constant: what range explains; ``bound``), or
    nothing finite (``degenerate``); ``c`` on its bound is kept (``c = 0``: no
    backscatter). Measured on the simulator's 200-image presets (340 x 256), against per
    cell: inconsistency 0.036 -> 0.007 (``eq7``; the Eq. 7 oracle scores 0.0017), 0.067 ->
    0.056 (``default``), 0.099 -> 0.070 (``biased``; ``benchmarks/bench_attenuation.py``).

    Per cell (``share="cell"``), the model :math:`\mu_x(d) = a^* e^{-b d} + c` (Eq. 21) is
    fitted by count-weighted least squares to the bin means :math:`\bar I_k` at the bins'
    mean ranges :math:`\bar d_k`: :math:`\min \sum_k n_k (\bar I_k - a^* x_k(b) - c)^2`,
    which is the least-squares fit to the raw scatter data of the paper up to the variation
    of the model inside a bin. :math:`x_k(b) = e^{-b \bar d_k}(1 + b^2 v_k / 2)` is the bin
    mean of :math:`e^{-b d}` to second order in the bin's range variance :math:`v_k`.

    Algorithm (variable projection, in place of the paper's Levenberg-Marquardt from
    ``[1, 0, 0]``): for fixed b the model is linear in ``(a*, c)``, solved in closed form
    (a 2x2 weighted linear fit, constrained to ``a* >= 0`` and ``c`` in ``c_bounds``: a
    nearly linear trend would otherwise drive b to 0 and a*, -c to infinity); the residual
    is then minimised over b alone - first on ``search_points`` values spanning
    ``b_bounds`` (a data-driven start that avoids LM's local minima), then by Brent's
    method in the bracket around the best one. All cells are fitted in one parallel numba
    kernel; grid-cell results go back to full resolution with :func:`upsample_fit`.

    Reflectance spread (Eq. 22): with the scale of reflectance fixed by :math:`\mu_R = 1`
    (module docstring), a sample at range d inverts to :math:`\rho = (I - c) / g(d)`,
    :math:`g(d) = a^* e^{-b d}`. Its mean square about the model mean 1 is, from the bin
    moments (bin variance :math:`s_k^2`, fitted bin mean :math:`\hat\mu_k = g_k + c`),

    .. math::

        \sigma_R^2 = \frac{1}{N} \sum_k n_k
            \frac{(s_k^2 + (\bar I_k - \hat\mu_k)^2) / g_k^2 - b^2 v_k}{1 + b^2 v_k}

    (the :math:`b^2 v_k` terms remove the spread that the variation of :math:`g` inside a
    bin adds). Using the mean square about 1 rather than about the sample mean makes the
    corrected samples' RMS deviation from the target mean exactly the target deviation;
    the two differ by the squared bias of the fit. The correction of Eq. 18-20 then uses
    :math:`\sigma_x(d) = a^* e^{-b d} \sigma_R`.

    Per-cell fallbacks (``share="cell"``; per channel, ``reason`` codes of
    :data:`REASONS`): fewer than
    ``min_count`` range samples (``few_samples``); fewer than ``min_bins`` occupied bins or
    mean ranges of the extreme bins closer than ``min_spread`` metres (``narrow_range``);
    b or c on a bound of ``b_bounds`` or ``c_bounds`` with ``R^2 < min_r2`` (``bound``:
    e.g. flat data, for which b = 0 is the constant model); non-finite values, ``a* <= 0``
    (intensity does not decay with range) or an unusable sigma_R (``degenerate``). R^2 is
    that of the count-weighted fit to the bin means against their weighted mean. A fit on
    a bound with a good R^2 is kept (e.g. a steep fall-off capped at b_max).

    Parameters
    ----------
    stats : SurveyStats
        Accumulated statistics with range bins.
    share : {"image", "cell"}, optional
        Which parameters the cells share: b and c (``"image"``, Eq. 7), or none
        (``"cell"``, each cell its own curve, with hard fallbacks to Eq. 15).
    b_bounds : (float, float), optional
        ``0 <= b_min < b_max``: the attenuation coefficients searched, in 1 / (the ranges'
        unit). Default ``(0, B_RANGE_MAX / mean range)``, scale-free (5/m for a survey at a
        mean range of 2.5 m), well above the effective attenuation (water plus the
        spreading of the vehicle's lights) of surveys at 1-5 m.
    c_bounds : (float, float), optional
        Plausible offsets ``c`` in intensity units (images in [0, 1]); a constraint. The
        default keeps ``c >= 0``: in Eq. 7 ``c`` is the light that does not depend on the
        reflectance (backscatter, ambient light), which cannot be negative in linear
        images. A negative ``c`` is the three-parameter curve bending to follow a fall-off
        that is not exactly exponential (the strobes' inverse-square spreading), and it
        corrupts Eq. 22: :math:`\sigma_x(d) = (\mu_x(d) - c) \sigma_R` then overstates the
        spread far away and understates it close up, so corrected contrast drifts with
        range (measured on the simulator: the contrast error halves with ``c >= 0``, see
        docs/correction.md). Pass e.g. ``(-1, 1)`` for images with a black level subtracted too
        far.
    min_count : int, optional
        Least range samples per cell.
    min_bins : int, optional
        Least occupied range bins per cell (the model has 3 parameters; 4 leave one degree
        of freedom to judge the fit by).
    min_spread : float, optional
        Least spread of range between the extreme occupied bins (of a cell with ``share=
        "cell"``, of the pooled survey with ``"image"``), in the ranges' unit. Default
        ``MIN_SPREAD_SHARE`` (0.1) times the mean range, scale-free.
    min_r2 : float, optional
        Least R^2 of a fit whose b or c ends on a bound.
    search_points : int, optional
        Values of b in the coarse search (>= 3).
    robust : bool, optional
        Beyond the paper, for scenes that are not grey at every range (coloured material
        concentrated at a biased range): range-stratified reweighting (each range bin's
        weight capped at the cell's median bin count, so the ranges seen most often do not
        dominate) and, per cell, a Huber loss on the bin means (bins far off the cell's
        curve, e.g. crusts at some ranges, are downweighted), by iteratively reweighted
        fits (the shared fit always has the Huber loss). Colour
        spread over a contiguous band of ranges still reads as attenuation: no per-pixel
        fit can tell them apart (mode ``multiview`` can).
    b_known : sequence of 3 float, optional
        ``share="image"``: the attenuation per channel, measured elsewhere (NaN: fitted
        here), e.g. on SfM tracks (:func:`seacolour.exposure.attenuation_from_tracks`),
        where each point's own reflectance cancels. Clipped to ``b_bounds``; only ``c`` and
        ``a*`` are then fitted.
    c_known : sequence of 3 float, optional
        Likewise the offset ``c`` per channel (NaN: fitted), clipped to ``c_bounds``.
    mapper : callable, optional
        ``mapper(func, jobs)`` returning ``[func(job) for job in jobs]`` in order, e.g. a
        :meth:`seacolour.scheduler.Scheduler.map`: with ``share="cell"`` the cells are then
        fitted in bands of ``row_chunk`` cell rows, one job each (the shared fit is one
        small serial problem and runs here). By default one parallel kernel fits them all
        here. Each cell's result is the same either way.
    row_chunk : int, optional
        Cell rows per job with a ``mapper``.

    Returns
    -------
    AttenuationFit
        Parameters at the grid resolution of ``stats``; finite everywhere.

    Examples
    --------
    Forty 8x8 images of a textured surface (reflectance 0.8-1.2) at 1-3 m, rendered with
    Eq. 7, ``I = R (0.6 exp(-0.5 d)) + 0.02``, and accumulated on 4x4-pixel cells: the fit
    finds the attenuation and the lighting again, in every cell and channel.

    >>> from seacolour.stats import SurveyStats, accumulate, range_bin_edges
    >>> rng = np.random.default_rng(0)
    >>> ranges = [rng.uniform(1.0, 3.0, (8, 8)) for _ in range(40)]
    >>> stats = SurveyStats.empty(8, 8, range_bin_edges(ranges, bins=8), grid=4)
    >>> for r in ranges:
    ...     reflectance = rng.uniform(0.8, 1.2, (8, 8, 3))
    ...     image = reflectance * 0.6 * np.exp(-0.5 * r)[..., None] + 0.02
    ...     accumulate(stats, image.astype(np.float32), r)
    >>> fit = fit_attenuation(stats)
    >>> fit.b.shape, int(fit.reason.max())  # 2x2 cells, 3 channels; reason 0: fitted
    ((2, 2, 3), 0)
    >>> bool(np.allclose(fit.b, 0.5, atol=0.1)), bool(np.allclose(fit.a_star, 0.6, atol=0.05))
    (True, True)
    """
    if not isinstance(stats, SurveyStats):
        raise SeacolourError(f"stats must be a SurveyStats, got {type(stats).__name__}")
    check_choice("share", share, SHARES)
    hc, wc = stats.cell_shape
    n_cells = hc * wc
    nb = stats.bins
    shape = (n_cells, 3)
    moments = stats.bin_moments.reshape(n_cells, nb, 9)
    # The defaults are ratios to the survey's mean range, so that ranges in any unit (SfM
    # model units) give the same fit, b scaled by the inverse of the unit.
    mean_range = _mean_range(moments, stats.edges)
    if b_bounds is None:
        b_bounds = (0.0, B_RANGE_MAX / mean_range)
    b_lo, b_hi = _check_bounds("b_bounds", b_bounds)
    if b_lo < 0:
        raise SeacolourError(f"b_bounds must be >= 0, got {b_bounds!r}")
    c_lo, c_hi = _check_bounds("c_bounds", c_bounds)
    for name, value in (("min_count", min_count), ("min_bins", min_bins),
                        ("search_points", search_points)):
        check_positive_int(name, value)
    if search_points < 3:
        raise SeacolourError(f"search_points must be >= 3, got {search_points!r}")
    if min_bins < 3:
        raise SeacolourError(f"min_bins must be >= 3 (the model has 3 parameters), got "
                             f"{min_bins!r}")
    if min_spread is None:
        min_spread = MIN_SPREAD_SHARE * mean_range
    for name, value in (("min_spread", min_spread), ("min_r2", min_r2)):
        if isinstance(value, bool) or not (isinstance(value, (int, float, np.integer,
                                                              np.floating))
                                           and math.isfinite(value)):
            raise SeacolourError(f"{name} must be a finite number, got {value!r}")
    if min_spread < 0:
        raise SeacolourError(f"min_spread must be >= 0, got {min_spread!r}")
    check_positive_int("row_chunk", row_chunk)
    b_known, c_known = (_check_known(name, value, share)
                        for name, value in (("b_known", b_known), ("c_known", c_known)))
    kernel_args = (b_lo, b_hi, c_lo, c_hi, int(search_points), float(min_count),
                   int(min_bins), float(min_spread), float(min_r2))
    moments = stats.bin_moments.reshape(n_cells, nb, 9)

    def run(moments: np.ndarray) -> tuple[np.ndarray, ...]:
        out = tuple(np.zeros(shape) for _ in range(5)) + (np.zeros(shape, np.uint8),)
        if mapper is None:
            _fit_kernel(moments, *kernel_args, *out)
            return out
        bands = [slice(r * wc, min(r + int(row_chunk), hc) * wc)
                 for r in range(0, hc, int(row_chunk))]
        parts = mapper(_fit_rows, [(moments[band], *kernel_args) for band in bands])
        for band, part in zip(bands, parts, strict=True):
            for whole, piece in zip(out, part, strict=True):
                whole[band] = piece
        return out

    if share == "image":
        # Searched on a finer grid than per cell: one search for the whole image is cheap,
        # and the residual, summed over many cells, has no noise-made local minima.
        out_a, out_b, out_c, out_sr, out_r2, out_reason = _fit_shared(
            moments, (hc, wc), b_lo, b_hi, c_lo, c_hi, 2 * int(search_points),
            float(min_count), int(min_bins), float(min_spread), float(min_r2), bool(robust),
            b_known, c_known)
    elif robust:
        out_a, out_b, out_c, out_sr, out_r2, out_reason = _robust_fit(moments, run)
    else:
        out_a, out_b, out_c, out_sr, out_r2, out_reason = run(moments)

    reason = out_reason.reshape(hc, wc, 3)
    fallback = reason != FITTED
    mean, std = _cell_moments(stats)
    # Fallback cells hold the constant curve of the cell's grey world, so every entry is
    # a usable, finite parameter even for code that ignores the reason map.
    fb_a = np.clip(np.nan_to_num(mean, nan=1.0), _A_MIN, _A_MAX)
    fb_sr = np.clip(np.nan_to_num(np.maximum(std, STD_FLOOR) / fb_a, nan=1.0), _SR_MIN, _SR_MAX)
    a_star = np.where(fallback, fb_a, out_a.reshape(hc, wc, 3))
    b = np.where(fallback, 0.0, np.clip(out_b.reshape(hc, wc, 3), b_lo, b_hi))
    c = np.where(fallback, 0.0, out_c.reshape(hc, wc, 3))
    sigma_r = np.where(fallback, fb_sr, out_sr.reshape(hc, wc, 3))
    r2 = np.where(fallback, 0.0, out_r2.reshape(hc, wc, 3))
    diagnostics = {name: int((reason == code).sum()) for code, name in REASONS.items()}
    options = {"share": share, "b_bounds": [b_lo, b_hi], "c_bounds": [c_lo, c_hi],
               "min_count": int(min_count),
               "min_bins": int(min_bins), "min_spread": float(min_spread),
               "min_r2": float(min_r2), "search_points": int(search_points),
               "robust": bool(robust)}
    for name, known in (("b_known", b_known), ("c_known", c_known)):
        if known is not None:
            options[name] = [None if not np.isfinite(v) else float(v) for v in known]
    return AttenuationFit(
        height=stats.height, width=stats.width, grid=stats.grid, edges=stats.edges.copy(),
        a_star=a_star.astype(np.float32), b=b.astype(np.float32), c=c.astype(np.float32),
        sigma_r=sigma_r.astype(np.float32), r2=r2.astype(np.float32), reason=reason.copy(),
        samples=stats.bin_count.sum(axis=2).astype(np.int64), options=options,
        diagnostics=diagnostics)


def _check_known(name: str, value: object, share: str) -> np.ndarray | None:
    """``b_known``/``c_known``: None, or 3 finite-or-NaN numbers, with ``share="image"``."""
    if value is None:
        return None
    try:
        known = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        known = np.full(0, np.nan)
    if known.shape != (3,) or np.isinf(known).any():
        raise SeacolourError(f"{name} must be 3 numbers (NaN: fit that channel's), got "
                             f"{value!r}")
    if share != "image":
        raise SeacolourError(f"{name} needs share='image', got share={share!r}")
    return known


def _check_bounds(name: str, bounds: object) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in bounds)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        raise SeacolourError(f"{name} must be a pair of numbers, got {bounds!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise SeacolourError(f"{name} must be finite with lo < hi, got {bounds!r}")
    return lo, hi


# --------------------------------------------------------------------------------------
# Coarse grid -> full resolution
# --------------------------------------------------------------------------------------

def _axis_weights(n: int, grid: int, cells: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    # Cell k's centre is at pixel (k + 0.5) grid - 0.5, so pixel i sits at cell coordinate
    # t = (i + 0.5) / grid - 0.5; clamping both neighbours to [0, cells - 1] extends the
    # edge cells' values outward.
    t = (np.arange(n, dtype=np.float64) + 0.5) / grid - 0.5
    k0 = np.floor(t)
    frac = t - k0
    k0 = k0.astype(np.int64)
    i0 = np.clip(k0, 0, cells - 1)
    i1 = np.clip(k0 + 1, 0, cells - 1)
    return i0, i1, frac


@njit(cache=True, nogil=True)
def _bilinear_kernel(p, valid, use_valid, y0, y1, fy, x0, x1, fx, out):
    height, width, nc = out.shape
    for i in range(height):
        a0 = y0[i]
        a1 = y1[i]
        wy1 = fy[i]
        wy0 = 1.0 - wy1
        for j in range(width):
            b0 = x0[j]
            b1 = x1[j]
            wx1 = fx[j]
            wx0 = 1.0 - wx1
            w00 = wy0 * wx0
            w01 = wy0 * wx1
            w10 = wy1 * wx0
            w11 = wy1 * wx1
            for ch in range(nc):
                p00 = np.float64(p[a0, b0, ch])
                p01 = np.float64(p[a0, b1, ch])
                p10 = np.float64(p[a1, b0, ch])
                p11 = np.float64(p[a1, b1, ch])
                plain = w00 * p00 + w01 * p01 + w10 * p10 + w11 * p11
                if use_valid:
                    # Renormalised weights of the valid neighbours only.
                    m00 = w00 if valid[a0, b0, ch] else 0.0
                    m01 = w01 if valid[a0, b1, ch] else 0.0
                    m10 = w10 if valid[a1, b0, ch] else 0.0
                    m11 = w11 if valid[a1, b1, ch] else 0.0
                    den = m00 + m01 + m10 + m11
                    if den > 1e-9:
                        plain = (m00 * p00 + m01 * p01 + m10 * p10 + m11 * p11) / den
                out[i, j, ch] = plain


def upsample_params(params: np.ndarray, grid: int, height: int, width: int,
                    valid: np.ndarray | None = None) -> np.ndarray:
    """Bilinear interpolation of a grid-cell map to full resolution.

    Parameters
    ----------
    params : numpy.ndarray
        ``(Hc, Wc)`` or ``(Hc, Wc, C)`` values at the cell centres, which sit at pixel
        index ``(k + 0.5) * grid - 0.5`` along each axis; beyond the outer centres the
        edge values are held (edge-clamped).
    grid : int
        Cell size S in pixels; ``Hc = ceil(height / S)`` and ``Wc = ceil(width / S)``.
    height, width : int
        Full-resolution size.
    valid : numpy.ndarray, optional
        Boolean mask of the shape of ``params``: interpolate from valid cells only
        (weights renormalised), so fitted cells never blend with fallback ones. Pixels with
        no valid neighbour get the plain interpolation.

    Returns
    -------
    numpy.ndarray
        ``(height, width)`` or ``(height, width, C)`` C-contiguous, float32 for float32
        input and float64 otherwise.
    """
    for name, value in (("grid", grid), ("height", height), ("width", width)):
        check_positive_int(name, value)
    params = np.asarray(params)
    hc, wc = -(-height // grid), -(-width // grid)
    if params.ndim not in (2, 3) or params.shape[:2] != (hc, wc):
        raise SeacolourError(f"params must have shape ({hc}, {wc}[, C]) for {width}x{height} "
                             f"images on grid {grid}, got {params.shape}")
    if params.dtype.kind not in "iuf":
        raise SeacolourError(f"params must be numeric, got dtype {params.dtype}")
    dtype = np.float32 if params.dtype == np.float32 else np.float64
    if valid is not None:
        valid = np.asarray(valid)
        if valid.shape != params.shape or valid.dtype != np.bool_:
            raise SeacolourError(f"valid must be a bool array of shape {params.shape}, got "
                                 f"{valid.dtype} array of shape {valid.shape}")
    if grid == 1:
        # Cell centres are the pixels themselves.
        return np.ascontiguousarray(params, dtype=dtype).copy()
    p3 = np.ascontiguousarray(params.reshape(hc, wc, -1), dtype=dtype)
    y0, y1, fy = _axis_weights(height, grid, hc)
    x0, x1, fx = _axis_weights(width, grid, wc)
    out = np.empty((height, width, p3.shape[2]), dtype=dtype)
    mask = (np.ascontiguousarray(valid.reshape(p3.shape)) if valid is not None
            else np.ones((1, 1, 1), dtype=np.bool_))
    _bilinear_kernel(p3, mask, valid is not None, y0, y1, fy, x0, x1, fx, out)
    return out.reshape((height, width) + params.shape[2:])


def upsample_fit(fit: AttenuationFit) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    r"""Full-resolution ``a*, b, c, sigma_R`` maps of a grid fit, blending curves.

    The three parameters of Eq. 21 trade off against each other (a larger b with a larger
    a* and c describes nearly the same curve over the surveyed ranges), so neighbouring
    cells can fit similar curves with quite different parameters, and interpolating the
    parameters one by one would not interpolate the curves. Instead each fitted cell's
    mean curve is sampled at the outer and middle range of the bins, :math:`d_0, d_1,
    d_2` (step :math:`h`), and its spread :math:`\sigma_x(d_1)` at the middle; these are
    interpolated bilinearly (:func:`upsample_params`, fitted cells only, log of the
    spread), and each pixel's parameters are those of the exponential through its three
    mean values:

    .. math::

        r = \frac{\mu_1 - \mu_2}{\mu_0 - \mu_1} = e^{-b h}, \quad
        a^* e^{-b d_0} = \frac{\mu_0 - \mu_1}{1 - r}, \quad
        c = \mu_0 - a^* e^{-b d_0}, \quad
        \sigma_R = \frac{\sigma_x(d_1)}{a^* e^{-b d_1}}.

    A blend of decreasing, convex curves is decreasing and convex, so this always has a
    solution with ``a* > 0`` and b between the neighbours' b. Pixels whose cell was not
    fitted (and any pixel where the inversion is not finite) get their own cell's
    parameters.

    Parameters
    ----------
    fit : AttenuationFit
        A fit on any grid (grid 1 returns copies of its maps).

    Returns
    -------
    a_star, b, c, sigma_r : numpy.ndarray
        ``(height, width, 3)`` float32 each, finite.
    """
    if not isinstance(fit, AttenuationFit):
        raise SeacolourError(f"fit must be an AttenuationFit, got {type(fit).__name__}")
    h, w, g = fit.height, fit.width, fit.grid
    maps = (fit.a_star, fit.b, fit.c, fit.sigma_r)
    if g == 1:
        return tuple(np.ascontiguousarray(m, dtype=np.float32).copy() for m in maps)
    lo, hi = float(fit.edges[0]), float(fit.edges[-1])
    step = 0.5 * (hi - lo)
    d_ref = np.array([lo, lo + step, hi])
    a, b, c, s = (m.astype(np.float64) for m in maps)
    mu = a[..., None] * np.exp(-b[..., None] * d_ref) + c[..., None]
    log_sigma = np.log(a * np.exp(-b * d_ref[1]) * s)
    samples = np.concatenate([mu, log_sigma[..., None]], axis=-1)  # (Hc, Wc, 3, 4)
    hc, wc = samples.shape[:2]
    valid = np.broadcast_to(fit.fitted[..., None], samples.shape)
    up = upsample_params(samples.reshape(hc, wc, 12), g, h, w,
                         np.ascontiguousarray(valid).reshape(hc, wc, 12)).reshape(h, w, 3, 4)
    out = tuple(np.empty((h, w, 3), np.float32) for _ in range(4))
    _invert_kernel(up, fit.a_star, fit.b, fit.c, fit.sigma_r, fit.reason, g, lo, step, *out)
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def _invert_kernel(up, a, b, c, s, reason, grid, lo, step, out_a, out_b, out_c, out_s):
    """Per pixel, the exponential through three interpolated means (see upsample_fit)."""
    height, width, _, _ = up.shape
    for i in range(height):
        ci = i // grid
        for j in range(width):
            cj = j // grid
            for ch in range(3):
                m0 = up[i, j, ch, 0]
                d01 = m0 - up[i, j, ch, 1]
                d12 = up[i, j, ch, 1] - up[i, j, ch, 2]
                ok = reason[ci, cj, ch] == 0 and d01 > 0.0 and d12 > 0.0 and d12 < d01
                if ok:
                    r = d12 / d01
                    bp = -math.log(r) / step
                    g0 = d01 / (1.0 - r)
                    ap = g0 * math.exp(bp * lo)
                    cp = m0 - g0
                    sp = math.exp(up[i, j, ch, 3]) / (g0 * r)  # r = exp(-b step)
                    ok = (math.isfinite(ap) and math.isfinite(bp) and math.isfinite(cp)
                          and math.isfinite(sp) and 0.0 < ap < 1e30 and 0.0 < sp < 1e30
                          and abs(cp) < 1e30)
                if ok:
                    out_a[i, j, ch] = ap
                    out_b[i, j, ch] = bp
                    out_c[i, j, ch] = cp
                    out_s[i, j, ch] = sp
                else:
                    # Not fitted, or nothing sensible to invert: the pixel's own cell.
                    out_a[i, j, ch] = a[ci, cj, ch]
                    out_b[i, j, ch] = b[ci, cj, ch]
                    out_c[i, j, ch] = c[ci, cj, ch]
                    out_s[i, j, ch] = s[ci, cj, ch]
