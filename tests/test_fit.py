"""Tests of the parameter fits (seacolour.fit): grey world, per pixel, attenuation model."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose, assert_array_equal
from scipy.optimize import least_squares

from seacolour.fit import (
    REASONS,
    AttenuationFit,
    fit_attenuation,
    grey_world,
    pixel_grey_world,
    upsample_fit,
    upsample_params,
)
from seacolour.stats import SurveyStats, accumulate, global_moments, pixel_moments

EDGES = np.linspace(1.5, 3.5, 33)


def eq7_survey(rng, n_images, a_true, b_true, c_true, cv, grid=1, edges=EDGES, keep=False):
    """Images following Eq. 7 exactly: I = a R exp(-b d) + c with a grey random albedo R.

    R has mean 1 (so a = a*) and coefficient of variation ``cv``; the seabed is a rough,
    tilted plane at 1.5-3.5 m.
    """
    h, w, _ = a_true.shape
    vv, uu = np.mgrid[0:h, 0:w]
    stats = SurveyStats.empty(h, w, edges, grid=grid)
    half = cv * np.sqrt(3.0)
    raw_d, raw_i = [], []
    for _ in range(n_images):
        d0 = rng.uniform(1.7, 3.3)
        ty, tx = rng.normal(0.0, 0.03, 2)
        d = d0 + ty * (vv - h / 2) + tx * (uu - w / 2) + rng.normal(0.0, 0.1, (h, w))
        d = np.clip(d, 1.5, 3.5).astype(np.float32)
        albedo = rng.uniform(1.0 - half, 1.0 + half, (h, w, 1))
        image = (a_true * albedo * np.exp(-b_true * d[..., None]) + c_true).astype(np.float32)
        accumulate(stats, image, d)
        if keep:
            raw_d.append(d)
            raw_i.append(image)
    if keep:
        return stats, np.array(raw_d, np.float64), np.array(raw_i, np.float64)
    return stats


def vignetted_gain(h, w, scale=(1.0, 0.8, 0.6)):
    vv, uu = np.mgrid[0:h, 0:w]
    r2 = ((vv - h / 2) / h) ** 2 + ((uu - w / 2) / w) ** 2
    return (0.9 * (1.0 - 0.8 * r2))[..., None] * np.array(scale)


def test_fit_recovers_eq7_parameters_per_pixel():
    rng = np.random.default_rng(10)
    h, w = 12, 16
    a_true = vignetted_gain(h, w)
    b_true = np.array([1.2, 0.9, 0.7])
    c_true = np.array([0.02, 0.03, 0.05])
    cv = 0.03
    stats = eq7_survey(rng, 3000, a_true, b_true, c_true, cv)
    fit = fit_attenuation(stats)
    assert fit.diagnostics["fitted"] == h * w * 3
    assert fit.fitted.all()
    assert np.abs(fit.a_star / a_true - 1).max() < 0.05
    assert np.abs(fit.b / b_true - 1).max() < 0.05
    # c is small; judge it against the signal scale a*.
    assert (np.abs(fit.c - c_true) / a_true).max() < 0.05
    # Reflectance spread (Eq. 22) in units of the mean reflectance: the albedo's CV.
    assert np.abs(fit.sigma_r / cv - 1).max() < 0.1
    assert (fit.r2 > 0.9).all()


def test_fit_agrees_with_scipy_least_squares_on_raw_samples():
    rng = np.random.default_rng(11)
    h, w = 2, 3
    a_true = rng.uniform(0.5, 0.9, (h, w, 3))
    b_true = np.array([1.1, 0.8, 0.6])
    c_true = np.array([0.02, 0.03, 0.04])
    stats, raw_d, raw_i = eq7_survey(rng, 2000, a_true, b_true, c_true, 0.1, keep=True)
    fit = fit_attenuation(stats, share="cell")
    assert fit.fitted.all()
    d_grid = np.linspace(1.5, 3.5, 41)
    for v in range(h):
        for u in range(w):
            for ch in range(3):
                d, i = raw_d[:, v, u], raw_i[:, v, u, ch]
                ref = least_squares(lambda p, d=d, i=i: p[0] * np.exp(-p[1] * d) + p[2] - i,
                                    x0=[1.0, 0.0, 0.0], bounds=([0, 0, -1], [np.inf, 5, 1]),
                                    xtol=1e-12, ftol=1e-12).x
                ours = np.array([fit.a_star[v, u, ch], fit.b[v, u, ch], fit.c[v, u, ch]])
                truth = np.array([a_true[v, u, ch], b_true[ch], c_true[ch]])
                curve_ref = ref[0] * np.exp(-ref[1] * d_grid) + ref[2]
                curve_ours = ours[0] * np.exp(-ours[1] * d_grid) + ours[2]
                # Binned and raw fits differ only by the model's variation inside a bin.
                assert np.abs(curve_ours - curve_ref).max() < 1e-3
                assert np.abs(ours[:2] / ref[:2] - 1).max() < 0.03
                assert abs(ours[2] - ref[2]) < 0.01
                # And both are near the truth (the albedo scatter limits them equally).
                for est in (ours, ref):
                    assert np.abs(est[:2] / truth[:2] - 1).max() < 0.1
                    assert abs(est[2] - truth[2]) < 0.05 * truth[0]


def test_fit_on_grid_cells():
    rng = np.random.default_rng(12)
    h, w, grid = 16, 24, 4
    a_true = np.broadcast_to(np.array([0.8, 0.7, 0.6]), (h, w, 3)).copy()
    b_true = np.array([1.0, 0.8, 0.6])
    c_true = np.array([0.02, 0.02, 0.03])
    stats = eq7_survey(rng, 300, a_true, b_true, c_true, 0.05, grid=grid)
    fit = fit_attenuation(stats)
    assert fit.a_star.shape == (4, 6, 3) and fit.samples.shape == (4, 6)
    assert fit.samples.sum() == stats.bin_count.sum()
    assert fit.fitted.all()
    assert np.abs(fit.b / b_true - 1).max() < 0.05
    assert np.abs(fit.a_star / a_true[:4, :6] - 1).max() < 0.05


def test_fallback_few_samples_gets_cell_grey_world():
    rng = np.random.default_rng(13)
    a_true = np.full((4, 6, 3), 0.7)
    stats = eq7_survey(rng, 5, a_true, np.array([1.0, 0.8, 0.6]), np.zeros(3), 0.2, grid=2)
    fit = fit_attenuation(stats, share="cell")
    assert (fit.reason == 1).all()
    assert fit.diagnostics == {"fitted": 0, "few_samples": 2 * 3 * 3, "narrow_range": 0,
                               "bound": 0, "degenerate": 0}
    assert not fit.fitted.any()
    # The constant curve of the cell's grey world: b = 0, c = 0, mu = a*, sigma = a* sigma_r.
    assert_array_equal(fit.b, 0)
    assert_array_equal(fit.c, 0)
    pixel_mean = stats.pixel_sum / stats.pixel_count
    cell_mean = pixel_mean.reshape(2, 2, 3, 2, 3).mean(axis=(1, 3))
    assert_allclose(fit.a_star, cell_mean, rtol=1e-5)
    assert (fit.sigma_r > 0).all() and np.isfinite(fit.sigma_r).all()


def test_fallback_narrow_range():
    image = np.full((3, 3, 3), 0.4, dtype=np.float32)
    rng = np.random.default_rng(14)
    stats = SurveyStats.empty(3, 3, EDGES)
    for _ in range(60):
        img = (image * rng.uniform(0.8, 1.2, (3, 3, 1))).astype(np.float32)
        ranges = np.full((3, 3), 2.0, dtype=np.float32)
        # One pixel sees 4 bins but only 0.21 m apart, one sees 3 bins far apart.
        ranges[0, 0] = rng.choice([2.0, 2.07, 2.14, 2.21])
        ranges[1, 1] = rng.choice([1.6, 2.5, 3.4])
        accumulate(stats, img, ranges)
    fit = fit_attenuation(stats, share="cell", min_spread=0.25)
    assert (fit.reason == 2).all()
    assert fit.diagnostics["narrow_range"] == 27
    # A looser spread requirement lets the 4-bin pixel through to the fit.
    loose = fit_attenuation(stats, share="cell", min_spread=0.1)
    assert (loose.reason[0, 0] != 2).all() and (loose.reason[1, 1] == 2).all()


def _binned_stats(values_per_bin, bins_used, n=40, width=1):
    """Stats of one pixel whose samples sit at the centres of ``bins_used``."""
    stats = SurveyStats.empty(1, width, EDGES)
    centres = 0.5 * (EDGES[:-1] + EDGES[1:])
    for k, value in zip(bins_used, values_per_bin, strict=True):
        image = np.full((1, width, 3), value, dtype=np.float32)
        ranges = np.full((1, width), centres[k], dtype=np.float32)
        for _ in range(n):
            accumulate(stats, image, ranges)
    return stats


def test_fallback_degenerate_when_intensity_grows_with_range():
    bins_used = list(range(0, 32, 4))
    centres = 0.5 * (EDGES[:-1] + EDGES[1:])
    stats = _binned_stats([0.1 + 0.1 * centres[k] for k in bins_used], bins_used)
    fit = fit_attenuation(stats, share="cell")
    assert (fit.reason == 4).all()
    assert fit.diagnostics["degenerate"] == 3
    assert np.isfinite(fit.a_star).all() and (fit.a_star > 0).all()


def test_fallback_bound_with_poor_fit():
    # A step at the nearest range: the slow exponentials allowed by b <= 0.5 cannot follow
    # it, so b ends on its upper bound with a poor R^2.
    bins_used = list(range(0, 32, 4))
    stats = _binned_stats([0.9] + [0.1] * 7, bins_used)
    fit = fit_attenuation(stats, share="cell", b_bounds=(0.0, 0.5))
    assert (fit.reason == 3).all(), fit.reason
    assert fit.diagnostics["bound"] == 3
    # With the default bounds the same data are fitted (steep b, good R^2).
    steep = fit_attenuation(stats, share="cell")
    assert (steep.reason == 0).all() and (steep.b > 2).all()


def test_fallback_flat_data_is_not_fitted():
    rng = np.random.default_rng(15)
    stats = SurveyStats.empty(2, 2, EDGES)
    for _ in range(400):
        image = rng.uniform(0.3, 0.5, (2, 2, 3)).astype(np.float32)
        accumulate(stats, image, rng.uniform(1.5, 3.5, (2, 2)).astype(np.float32))
    fit = fit_attenuation(stats)
    # Noise around a constant: either no decay (degenerate) or b on a bound with R^2 ~ 0;
    # the rare spurious interior fit must still be finite.
    assert np.isfinite(fit.a_star).all() and np.isfinite(fit.c).all()
    assert (fit.reason != 1).all() and (fit.reason != 2).all()


def test_reasons_table():
    assert REASONS == {0: "fitted", 1: "few_samples", 2: "narrow_range", 3: "bound",
                       4: "degenerate"}


@st.composite
def degenerate_surveys(draw):
    h = draw(st.integers(1, 4))
    w = draw(st.integers(1, 4))
    n = draw(st.integers(1, 40))
    grid = draw(st.integers(1, 3))
    seed = draw(st.integers(0, 2**32 - 1))
    kind = draw(st.sampled_from(["random", "constant", "eq7", "increasing", "binary"]))
    rng = np.random.default_rng(seed)
    range_kind = draw(st.sampled_from(["spread", "constant", "two", "nan", "outside"]))
    stats = SurveyStats.empty(h, w, np.linspace(1.0, 4.0, draw(st.integers(1, 12)) + 1),
                              grid=grid)
    for _ in range(n):
        if range_kind == "spread":
            d = rng.uniform(1.0, 4.0, (h, w))
        elif range_kind == "constant":
            d = np.full((h, w), 2.0)
        elif range_kind == "two":
            d = rng.choice([1.2, 3.8], (h, w))
        elif range_kind == "nan":
            d = np.where(rng.random((h, w)) < 0.7, np.nan, rng.uniform(1, 4, (h, w)))
        else:
            d = rng.uniform(0.0, 6.0, (h, w))
        if kind == "random":
            img = rng.uniform(0, 1, (h, w, 3))
        elif kind == "constant":
            img = np.full((h, w, 3), draw(st.sampled_from([0.0, 0.5, 1.0])))
        elif kind == "eq7":
            img = 0.8 * rng.uniform(0.5, 1.5, (h, w, 1)) * np.exp(-np.array([1.0, 0.5, 0.1])
                                                                  * d[..., None]) + 0.01
        elif kind == "increasing":
            img = np.repeat((0.1 * np.nan_to_num(d))[..., None], 3, axis=2)
        else:
            img = rng.choice([0.0, 1.0], (h, w, 3))
        img = img.astype(np.float32)
        img[rng.random((h, w, 3)) < 0.05] = np.nan
        accumulate(stats, img, d.astype(np.float32))
    b_hi = draw(st.sampled_from([0.5, 5.0, 20.0]))
    min_count = draw(st.integers(1, 10))
    min_bins = draw(st.integers(3, 5))
    return stats, b_hi, min_count, min_bins


@pytest.mark.slow
@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(degenerate_surveys())
def test_fit_is_finite_and_within_bounds_for_any_input(case):
    stats, b_hi, min_count, min_bins = case
    for share in ("image", "cell"):
        _check_any_fit(fit_attenuation(stats, share=share, b_bounds=(0.0, b_hi),
                                       min_count=min_count, min_bins=min_bins, min_spread=0.0),
                       stats, b_hi)


def _check_any_fit(fit, stats, b_hi):
    for name in ("a_star", "b", "c", "sigma_r", "r2"):
        values = getattr(fit, name)
        assert values.dtype == np.float32 and np.isfinite(values).all(), name
    assert (fit.a_star > 0).all() and (fit.sigma_r > 0).all()
    assert (fit.b >= 0).all() and (fit.b <= b_hi).all()
    assert (fit.c >= -1).all() and (fit.c <= 1).all()
    assert set(np.unique(fit.reason)) <= set(REASONS)
    hc, wc = stats.cell_shape
    assert sum(fit.diagnostics.values()) == hc * wc * 3
    fitted = fit.fitted
    assert (fit.r2[fitted] >= -1e-6).all() and (fit.r2[fitted] <= 1 + 1e-6).all()


def _survey_stats(n=20, h=5, w=6, seed=16):
    rng = np.random.default_rng(seed)
    stats = SurveyStats.empty(h, w, EDGES)
    for _ in range(n):
        image = (rng.uniform(0, 1, (h, w, 3)) * np.array([0.2, 0.5, 0.8])).astype(np.float32)
        accumulate(stats, image, None)
    return stats


def test_grey_world_maps_to_target():
    stats = _survey_stats()
    m, n = grey_world(stats, target_mean=0.4, target_std=0.1)
    mean, std = global_moments(stats)
    assert m.shape == n.shape == (3,)
    assert_allclose(m * mean + n, 0.4)  # Eq. 9
    assert_allclose(m * std, 0.1)  # Eq. 12
    m2, _ = grey_world(stats)
    assert_allclose(m2 * std, 0.16)


def test_pixel_grey_world_maps_to_target():
    stats = _survey_stats()
    m, n = pixel_grey_world(stats)
    mean, std = pixel_moments(stats)
    assert m.shape == n.shape == (5, 6, 3)
    assert_allclose(m * mean + n, 0.5)
    assert_allclose(m * std, 0.16)


def test_grey_world_guards_zero_spread_and_bad_targets():
    stats = SurveyStats.empty(2, 2, EDGES)
    for _ in range(3):
        accumulate(stats, np.full((2, 2, 3), 0.3, np.float32), None)
    m, n = pixel_grey_world(stats)
    assert np.isfinite(m).all() and np.isfinite(n).all()
    with pytest.raises(ValueError, match="target_std"):
        grey_world(stats, target_std=0.0)
    with pytest.raises(ValueError, match="target_mean"):
        grey_world(stats, target_mean=np.nan)
    with pytest.raises(ValueError, match="no samples"):
        grey_world(SurveyStats.empty(2, 2, EDGES))


def test_fit_options_validated():
    stats = _survey_stats()
    with pytest.raises(ValueError, match="b_bounds"):
        fit_attenuation(stats, b_bounds=(-1.0, 2.0))
    with pytest.raises(ValueError, match="b_bounds"):
        fit_attenuation(stats, b_bounds=(2.0, 1.0))
    with pytest.raises(ValueError, match="c_bounds"):
        fit_attenuation(stats, c_bounds=(0.0, np.inf))
    with pytest.raises(ValueError, match="min_bins"):
        fit_attenuation(stats, min_bins=2)
    with pytest.raises(ValueError, match="search_points"):
        fit_attenuation(stats, search_points=2)
    with pytest.raises(ValueError, match="min_spread"):
        fit_attenuation(stats, min_spread=-1.0)
    with pytest.raises(ValueError, match="stats must be a SurveyStats"):
        fit_attenuation(None)


def test_attenuation_fit_validates_its_arrays():
    stats = _survey_stats()
    fit = fit_attenuation(stats)
    assert (fit.reason == 1).all()  # no ranges at all
    bad = fit.a_star.copy()
    bad[0, 0, 0] = np.nan
    kwargs = {name: getattr(fit, name) for name in (
        "height", "width", "grid", "edges", "b", "c", "sigma_r", "r2", "reason", "samples")}
    with pytest.raises(ValueError, match="a_star has non-finite"):
        AttenuationFit(a_star=bad, **kwargs)
    with pytest.raises(ValueError, match="a_star must be a float32 array"):
        AttenuationFit(a_star=fit.a_star[:2], **kwargs)


# ------------------------------------------------------------------ upsample_params

def test_upsample_identity_on_grid_one():
    p = np.arange(12, dtype=np.float32).reshape(3, 4)
    out = upsample_params(p, 1, 3, 4)
    assert_array_equal(out, p)
    assert out is not p and out.dtype == np.float32


def test_upsample_reproduces_bilinear_function_between_centres():
    grid, h, w = 4, 16, 20
    hc, wc = 4, 5
    ky, kx = np.mgrid[0:hc, 0:wc]
    centre_y, centre_x = (ky + 0.5) * grid - 0.5, (kx + 0.5) * grid - 0.5
    params = np.stack([2.0 * centre_y + 3.0 * centre_x, -centre_y], axis=-1)
    out = upsample_params(params, grid, h, w)
    assert out.shape == (h, w, 2) and out.dtype == np.float64
    yy, xx = np.mgrid[0:h, 0:w]
    inside = ((yy >= centre_y.min()) & (yy <= centre_y.max())
              & (xx >= centre_x.min()) & (xx <= centre_x.max()))
    assert_allclose(out[..., 0][inside], (2.0 * yy + 3.0 * xx)[inside])
    assert_allclose(out[..., 1][inside], -yy[inside])
    # Edge-clamped outside the outer centres.
    assert_allclose(out[0, 0], params[0, 0])
    assert_allclose(out[-1, -1], params[-1, -1])
    # With an odd grid the cell centres are pixels, and get their cell's value exactly.
    odd = upsample_params(params, 3, 12, 15)
    assert_allclose(odd[4, 7], params[1, 2])


def test_upsample_partial_last_cell_and_2d():
    p = np.array([[0.0, 1.0], [2.0, 3.0]])
    out = upsample_params(p, 4, 7, 5)  # Hc = Wc = 2 with partial cells
    assert out.shape == (7, 5)
    assert out.min() >= 0.0 and out.max() <= 3.0


def test_upsample_with_valid_mask_ignores_invalid_cells():
    p = np.ones((3, 3, 1), dtype=np.float32)
    p[1, 1] = 1e6
    valid = np.ones((3, 3, 1), dtype=bool)
    valid[1, 1] = False
    out = upsample_params(p, 4, 12, 12, valid)
    assert_allclose(out, 1.0)
    none_valid = upsample_params(p, 4, 12, 12, np.zeros_like(valid))
    assert_allclose(none_valid, upsample_params(p, 4, 12, 12))


def test_upsample_validation():
    with pytest.raises(ValueError, match=r"params must have shape \(3, 3"):
        upsample_params(np.zeros((2, 3)), 4, 12, 12)
    with pytest.raises(ValueError, match="grid"):
        upsample_params(np.zeros((2, 3)), 0, 12, 12)
    with pytest.raises(ValueError, match="valid must be a bool array"):
        upsample_params(np.zeros((3, 3)), 4, 12, 12, np.ones((3, 3)))


def _two_cell_fit(a, b, c, sigma_r, reason=(0, 0)):
    """A 1x2-cell fit on grid 4 whose cells hold the given parameters (all channels)."""
    shape = (1, 2, 3)

    def fill(values):
        return np.repeat(np.asarray(values, np.float32)[None, :, None], 3, axis=2)

    return AttenuationFit(height=4, width=8, grid=4, edges=EDGES, a_star=fill(a), b=fill(b),
                          c=fill(c), sigma_r=fill(sigma_r), r2=np.ones(shape, np.float32),
                          reason=fill(reason).astype(np.uint8), samples=np.ones((1, 2), np.int64))


def test_upsample_fit_blends_curves_not_parameters():
    # Two cells with nearly the same curve over 1.5-3.5 m but very different parameters
    # (the a*-b-c trade-off): a blend must stay between the two curves.
    fit = _two_cell_fit(a=[0.531, 0.565], b=[0.305, 0.613], c=[-0.052, 0.071],
                        sigma_r=[0.25, 0.35])
    a, b, c, s = upsample_fit(fit)
    assert a.shape == (4, 8, 3) and a.dtype == np.float32
    d = np.linspace(1.5, 3.5, 9)

    def curve(a, b, c):
        return a * np.exp(-b * d) + c

    left, right = curve(0.531, 0.305, -0.052), curve(0.565, 0.613, 0.071)
    # Exact at the outer and middle range; between them within a small fraction of the
    # curves' difference (up to 0.013 here) where they cross.
    lo, hi = np.minimum(left, right) - 5e-4, np.maximum(left, right) + 5e-4
    for col in range(8):
        mid = curve(a[1, col, 0], b[1, col, 0], c[1, col, 0])
        assert ((mid >= lo) & (mid <= hi)).all(), col
    # Interpolating the parameters one by one would leave the envelope.
    naive = curve(0.548, 0.459, 0.0095)
    assert ((naive < lo) | (naive > hi)).any()
    # Pixels at (or beyond) a cell centre get that cell's curve and spread exactly.
    assert_allclose(curve(a[0, 0, 0], b[0, 0, 0], c[0, 0, 0]), left, atol=1e-5)
    sigma_mid = a[0, 7, 0] * np.exp(-b[0, 7, 0] * 2.5) * s[0, 7, 0]
    assert_allclose(sigma_mid, 0.565 * np.exp(-0.613 * 2.5) * 0.35, rtol=1e-5)


def test_upsample_fit_keeps_fallback_cells_own_parameters():
    fit = _two_cell_fit(a=[0.6, 0.4], b=[0.8, 0.0], c=[0.02, 0.0], sigma_r=[0.3, 0.5],
                        reason=(0, 1))
    a, b, c, s = upsample_fit(fit)
    assert_allclose(b[:, 4:], 0.0)
    assert_allclose(a[:, 4:], 0.4)
    # The fitted cell's pixels do not blend with the fallback cell.
    assert_allclose(b[:, :4], 0.8, rtol=1e-5)
    for arr in (a, b, c, s):
        assert np.isfinite(arr).all()
    one = _grid_one_copy(fit)
    assert_array_equal(upsample_fit(one)[0], one.a_star)


def _grid_one_copy(fit):
    return AttenuationFit(height=1, width=2, grid=1, edges=fit.edges, a_star=fit.a_star,
                          b=fit.b, c=fit.c, sigma_r=fit.sigma_r, r2=fit.r2, reason=fit.reason,
                          samples=fit.samples)


def _biased_stats(seed=21, n=80, h=8, w=8):
    """Eq. 7 scenes with red crusts on most of what is seen at 1.5-1.7 m and 3.3-3.5 m."""
    rng = np.random.default_rng(seed)
    stats = SurveyStats.empty(h, w, EDGES_WIDE, grid=4)
    for _ in range(n):
        d = rng.uniform(1.2, 3.8, (h, w)).astype(np.float32)
        refl = rng.uniform(0.5, 1.5, (h, w, 3))
        band = ((d > 1.5) & (d < 1.7)) | ((d > 3.3) & (d < 3.5))
        refl[band & (rng.random((h, w)) < 0.8)] *= np.array([2.5, 0.7, 0.7])
        image = 0.6 * refl * np.exp(-np.array([0.4, 0.15, 0.1]) * d[..., None]) + 0.02
        accumulate(stats, np.clip(image, 0, 1).astype(np.float32), d)
    return stats


EDGES_WIDE = np.linspace(1.2, 3.8, 27)


def test_robust_fit_resists_colour_at_a_biased_range():
    stats = _biased_stats()
    plain = fit_attenuation(stats, share="cell")
    robust = fit_attenuation(stats, share="cell", robust=True)
    assert robust.options["robust"] and not plain.options["robust"]
    red_plain = np.median(plain.b[plain.fitted[..., 0], 0])
    red_robust = np.median(robust.b[robust.fitted[..., 0], 0])
    # The crusts bend the red curve; the robust fit downweights their bins: b near 0.4.
    assert abs(red_robust - 0.4) < 0.1 < abs(red_plain - 0.4), (red_plain, red_robust)
    for name in ("a_star", "b", "c", "sigma_r", "r2"):
        assert np.isfinite(getattr(robust, name)).all()


def _contrast_by_range(sim, stats, fit) -> np.ndarray:
    """(3 channels, 3 range terciles near -> far): slope of the corrected intensity against
    the true albedo in each tercile, over the slope on all pixels."""
    from pathlib import Path

    from seacolour.correct import correct_image, correction_params
    from seacolour.survey.contract import discover_survey
    from seacolour.survey.io import read_image, read_range

    params = correction_params(stats, fit=fit, target_mean=0.5, target_std=0.16)
    ys, albedos, ranges = [], [], []
    for item in discover_survey(sim.survey).items:
        albedo = read_image(sim.truth / "albedo" / f"{Path(item.image).stem}.tif")
        d = read_range(item.range)
        seen = np.isfinite(d) & (albedo.sum(axis=-1) > 0)
        ys.append(correct_image(read_image(item.image), d, params)[seen])
        albedos.append(albedo[seen])
        ranges.append(d[seen])
    y, albedo, d = (np.concatenate(v) for v in (ys, albedos, ranges))
    terciles = np.quantile(d, [0, 1 / 3, 2 / 3, 1])
    out = np.empty((3, 3))
    for ch in range(3):
        overall = np.polyfit(albedo[:, ch], y[:, ch], 1)[0]
        for k, (lo, hi) in enumerate(zip(terciles[:-1], terciles[1:], strict=True)):
            part = (d >= lo) & (d <= hi)
            out[ch, k] = np.polyfit(albedo[part, ch], y[part, ch], 1)[0] / overall
    return out


@pytest.mark.slow
def test_non_negative_offset_keeps_corrected_contrast_from_drifting_with_range(sim_survey):
    # On the physical simulator the strobes' inverse-square fall-off is not an exponential;
    # with c free, the fit bends the curve with a negative c, and Eq. 22's sigma_x(d) =
    # (mu_x(d) - c) sigma_R then gives the far pixels too little contrast and the near ones
    # too much. Measured (24 images, 160x120): near-far drift R/G/B 0.06/0.05/0.00 with
    # c >= 0 (the default) against 0.36/0.21/0.07 with c in [-1, 1].
    from seacolour.pipeline import survey_stats
    from seacolour.survey.contract import discover_survey

    # Per cell, where b and c are free to bend each cell's curve (with b, c shared across
    # the image, measured: drift 0.22/0.16/0.06 with c >= 0, the curve being one for all).
    stats = survey_stats(discover_survey(sim_survey.survey).items).stats
    physical = fit_attenuation(stats, share="cell")
    assert physical.options["c_bounds"] == [0.0, 1.0] and physical.c.min() >= 0
    free = fit_attenuation(stats, share="cell", c_bounds=(-1.0, 1.0))
    assert free.c.min() < 0
    drift = {name: np.abs(s[:, 0] - s[:, 2]) for name, s in
             (("physical", _contrast_by_range(sim_survey, stats, physical)),
              ("free", _contrast_by_range(sim_survey, stats, free)))}
    assert drift["physical"].max() < 0.12
    assert drift["physical"].sum() < 0.4 * drift["free"].sum()


# ------------------------------------------------------------------ shared b, c (Eq. 7)

def test_shared_fit_recovers_eq7_better_than_cells_alone():
    # 40 images: each pixel has few samples to pin three parameters of its own, but b and
    # c are the image's (Eq. 7), and a* per pixel is then one linear parameter.
    rng = np.random.default_rng(30)
    h, w = 12, 16
    a_true = vignetted_gain(h, w)
    b_true = np.array([0.9, 0.5, 0.3])
    c_true = np.array([0.01, 0.02, 0.03])
    stats = eq7_survey(rng, 40, a_true, b_true, c_true, 0.15)
    shared = fit_attenuation(stats)
    cell = fit_attenuation(stats, share="cell")
    assert shared.options["share"] == "image" and shared.fitted.all()
    # One b and c per channel, within a few % of the truth (of the signal for c).
    for name in ("b", "c"):
        values = getattr(shared, name).reshape(-1, 3)
        assert_allclose(values, values[:1].repeat(len(values), axis=0))
    assert np.abs(shared.b[0, 0] / b_true - 1).max() < 0.06
    assert (np.abs(shared.c[0, 0] - c_true) / a_true.mean(axis=(0, 1))).max() < 0.03
    a_err = np.median(np.abs(shared.a_star / a_true - 1))
    assert a_err < 0.04
    # Per cell the same samples leave a* (traded off against b and c) several times worse.
    assert np.median(np.abs(cell.a_star / a_true - 1)) > 3 * a_err
    assert np.abs(np.median(shared.sigma_r, axis=(0, 1)) / 0.15 - 1).max() < 0.15


def test_shared_fit_shrinks_unsampled_cells_to_their_neighbours():
    rng = np.random.default_rng(31)
    h, w, grid = 24, 32, 4
    a_true = vignetted_gain(h, w)
    b_true = np.array([0.9, 0.5, 0.3])
    stats = eq7_survey(rng, 60, a_true, b_true, np.full(3, 0.01), 0.1, grid=grid)
    # Take every range sample out of one cell and most out of its neighbour.
    stats.bin_moments[2, 3] = 0.0
    stats.bin_moments[2, 4, 1:] = 0.0
    fit = fit_attenuation(stats)
    assert fit.fitted.all()  # no hard fallback anywhere
    cell_a = a_true.reshape(6, 4, 8, 4, 3).mean(axis=(1, 3))
    # The empty cell takes its neighbourhood's a* (at the lighting's peak, a little below
    # it), the thin one its own few samples pulled toward the neighbours: both close to the
    # smooth truth, no seam.
    for r, col in ((2, 3), (2, 4)):
        assert np.abs(fit.a_star[r, col] / cell_a[r, col] - 1).max() < 0.08
    assert np.abs(np.diff(fit.a_star[2, 2:6], axis=0)).max() < 0.05


def test_shared_fit_scales_with_the_unit_of_range():
    rng = np.random.default_rng(32)
    h, w = 6, 8
    a_true = vignetted_gain(h, w)
    stats = eq7_survey(rng, 150, a_true, np.array([0.9, 0.5, 0.3]), np.full(3, 0.02), 0.1)
    k = 7.3
    scaled = SurveyStats.empty(h, w, EDGES * k)
    scaled.bin_moments[:] = stats.bin_moments
    scaled.bin_moments[..., 1] *= k
    scaled.bin_moments[..., 2] *= k * k
    metres, units = fit_attenuation(stats), fit_attenuation(scaled)
    # The default b bound and spread requirement follow the unit.
    assert_allclose(units.options["b_bounds"][1], metres.options["b_bounds"][1] / k)
    assert_allclose(units.options["min_spread"], metres.options["min_spread"] * k)
    assert_allclose(units.b, metres.b / k, rtol=1e-4)
    for name in ("a_star", "c", "sigma_r"):
        assert_allclose(getattr(units, name), getattr(metres, name), rtol=1e-4, atol=1e-6)


def test_shared_fit_resists_a_few_percent_of_outlying_bins(monkeypatch):
    import seacolour.fit as fit_module

    rng = np.random.default_rng(33)
    h, w = 12, 16
    a_true = vignetted_gain(h, w)
    b_true = np.array([0.9, 0.5, 0.3])
    stats = eq7_survey(rng, 60, a_true, b_true, np.full(3, 0.01), 0.1)
    # Bright specks (marine snow, fish) in 3% of the bins, most of them at the nearest
    # ranges, lift those bin means by 0.3 in every channel.
    n = stats.bin_moments[..., 0]
    occupied = np.argwhere(n > 0)
    near = occupied[occupied[:, 2] < 16]
    hit = near[rng.choice(len(near), int(0.03 * len(occupied)), replace=False)]
    for v, u, k in hit:
        rec = stats.bin_moments[v, u, k]
        mean = rec[3:6] / rec[0]
        rec[6:9] += rec[0] * ((mean + 0.3) ** 2 - mean**2)
        rec[3:6] += 0.3 * rec[0]
    robust = fit_attenuation(stats)
    monkeypatch.setattr(fit_module, "_SHARED_ITERATIONS", 0)  # least squares, no Huber
    plain = fit_attenuation(stats)
    err_robust = np.abs(robust.b[0, 0] / b_true - 1)
    err_plain = np.abs(plain.b[0, 0] / b_true - 1)
    # Huber's loss bounds each bin's pull: measured 1/5/14% against 3/14/59% (R/G/B).
    assert err_robust.max() < 0.2 and err_plain.max() > 0.4, (err_robust, err_plain)
    assert (err_robust[1:] < 0.5 * err_plain[1:]).all(), (err_robust, err_plain)


def test_shared_fit_flat_data_falls_back():
    rng = np.random.default_rng(34)
    stats = SurveyStats.empty(3, 4, EDGES)
    for _ in range(400):
        image = rng.uniform(0.3, 0.5, (3, 4, 3)).astype(np.float32)
        accumulate(stats, image, rng.uniform(1.5, 3.5, (3, 4)).astype(np.float32))
    fit = fit_attenuation(stats)
    # No decay with range: b ends on 0 with no R^2, every cell keeps its grey world.
    assert (fit.reason == 3).all() and not fit.fitted.any()
    assert_array_equal(fit.b, 0)


@pytest.mark.slow
def test_shared_fit_on_a_fine_grid_searches_blocks_of_cells(monkeypatch):
    import seacolour.fit as fit_module

    rng = np.random.default_rng(35)
    h, w = 66, 72  # 4752 cells on grid 1: b and c are searched on 2 x 2 blocks
    a_true = vignetted_gain(h, w)
    b_true = np.array([0.9, 0.5, 0.3])
    stats = eq7_survey(rng, 30, a_true, b_true, np.full(3, 0.01), 0.1)
    blocks = fit_attenuation(stats)
    monkeypatch.setattr(fit_module, "_SEARCH_CELLS", 10**6)
    cells = fit_attenuation(stats)
    assert blocks.fitted.all() and cells.fitted.all()
    # Both near the truth (measured 0.01 / 0.00 / 0.03% off in b on blocks, 0.8 / 1.8 /
    # 3.2% on single pixels: with 30 samples each, profiling a* out biases b a little).
    for fit in (blocks, cells):
        assert np.abs(fit.b[0, 0] / b_true - 1).max() < 0.05
    assert_allclose(blocks.b, cells.b, rtol=0.05)
    assert np.median(np.abs(blocks.a_star / cells.a_star - 1)) < 0.01


def test_known_b_and_c_are_kept_and_only_a_star_is_fitted():
    """b and c measured elsewhere (SfM tracks) are taken as given, per channel; a NaN
    channel is fitted as before; a* then follows the truth with the true b and c."""
    rng = np.random.default_rng(33)
    h, w = 12, 16
    a_true = vignetted_gain(h, w)
    b_true, c_true = np.array([0.9, 0.5, 0.3]), np.array([0.01, 0.02, 0.03])
    stats = eq7_survey(rng, 40, a_true, b_true, c_true, 0.15)
    free = fit_attenuation(stats)
    known = fit_attenuation(stats, b_known=[b_true[0], np.nan, b_true[2]],
                            c_known=[c_true[0], np.nan, c_true[2]])
    assert known.fitted.all()
    assert_allclose(known.b[..., 0], b_true[0], rtol=1e-6)
    assert_allclose(known.c[..., 2], c_true[2], rtol=1e-6)
    assert_allclose(known.b[..., 1], free.b[..., 1])  # NaN: fitted as without
    assert np.median(np.abs(known.a_star[..., 0] / a_true[..., 0] - 1)) < 0.03
    assert known.options["b_known"] == [b_true[0], None, b_true[2]]
    # a wrong b, given, is used as given: the fit is then worse than its own
    wrong = fit_attenuation(stats, b_known=[0.3, np.nan, np.nan])
    assert_allclose(wrong.b[..., 0], 0.3, rtol=1e-6)
    assert np.median(np.abs(wrong.a_star[..., 0] / a_true[..., 0] - 1)) > 0.1


@pytest.mark.parametrize("kwargs, match", [
    ({"b_known": [0.1, 0.2]}, "b_known must be 3 numbers"),
    ({"c_known": [0.1, np.inf, 0.0]}, "c_known must be 3 numbers"),
    ({"b_known": "abc"}, "b_known must be 3 numbers"),
    ({"b_known": [0.1, 0.2, 0.3], "share": "cell"}, "b_known needs share='image'"),
])
def test_known_parameters_are_checked(kwargs, match):
    with pytest.raises(ValueError, match=match):
        fit_attenuation(_survey_stats(), **kwargs)
