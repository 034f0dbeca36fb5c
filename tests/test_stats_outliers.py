"""Tests of the robust (outlier-rejecting) survey statistics (seacolour.stats, pipeline)."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from seacolour.fit import fit_attenuation
from seacolour.stats import (
    OUTLIER_K,
    OutlierBounds,
    OutlierPrior,
    SurveyStats,
    accumulate,
    accumulate_prior,
    global_moments,
    merge,
    merge_priors,
    outlier_bounds,
    pixel_moments,
)

H, W = 40, 56
EDGES = np.linspace(1.0, 3.0, 9)
B_TRUE = np.array([0.9, 0.45, 0.3])
SPREAD = 0.25  # log-normal spread of reflectance


def base_map() -> np.ndarray:
    """A smooth per-pixel brightness (strobe pattern and vignetting), per channel: the
    seabed at a tenth to a quarter of full scale."""
    yy, xx = np.mgrid[0:H, 0:W]
    beam = 0.35 + 0.65 * np.exp(-((xx - W / 2) ** 2 + (yy - H / 2) ** 2) / (0.6 * W) ** 2)
    return beam[..., None] * np.array([0.15, 0.27, 0.24])


def survey(n: int, seed: int, specks: float = 0.03, ranged: bool = False):
    """``n`` clean images, the same with ``specks`` of the pixels replaced by bright
    particles, and range maps. Reflectance is log-normal with mean 1; with ``ranged`` the
    intensity falls off as exp(-b d) with range (Eq. 21 with c = 0)."""
    rng = np.random.default_rng(seed)
    base = base_map()
    clean, dirty, ranges = [], [], []
    for _ in range(n):
        rho = np.exp(rng.normal(0.0, SPREAD, (H, W, 1)) - SPREAD**2 / 2)
        d = rng.uniform(1.0, 3.0, (H, W))
        fall = np.exp(-B_TRUE * d[..., None]) / np.exp(-B_TRUE * 1.0) if ranged else 1.0
        image = (base * fall * rho).astype(np.float32)
        speck = image.copy()
        hit = rng.random((H, W)) < specks
        speck[hit] = rng.uniform(0.7, 1.0, (int(hit.sum()), 1)).astype(np.float32)
        clean.append(image)
        dirty.append(speck)
        ranges.append(d.astype(np.float32))
    return clean, dirty, ranges


def prior_of(images, ranges) -> OutlierPrior:
    prior = OutlierPrior.empty(H, W, EDGES)
    for image, r in zip(images, ranges, strict=True):
        accumulate_prior(prior, image, r)
    return prior


def gather(images, ranges, bounds=None, grid=4) -> SurveyStats:
    stats = SurveyStats.empty(H, W, EDGES, grid=grid, outliers=bounds)
    for image, r in zip(images, ranges, strict=True):
        accumulate(stats, image, r)
    return stats


@pytest.fixture(scope="module")
def specks():
    clean, dirty, ranges = survey(150, seed=1)
    bounds = outlier_bounds(prior_of(dirty[::3], ranges[::3]))  # a subsample suffices
    return clean, dirty, ranges, bounds


def test_robust_pixel_moments_ignore_bright_specks(specks):
    clean, dirty, ranges, bounds = specks
    truth_mean, truth_std = pixel_moments(gather(clean, ranges))
    plain_mean, plain_std = pixel_moments(gather(dirty, ranges))
    robust = gather(dirty, ranges, bounds)
    robust_mean, robust_std = pixel_moments(robust)
    plain_err = np.median(np.abs(plain_mean / truth_mean - 1))
    robust_err = np.median(np.abs(robust_mean / truth_mean - 1))
    assert robust_err < 0.01
    assert plain_err > 0.05
    # Spread: rejection at 3 sigma trims 0.3% of the clean samples (about -1.3% of std).
    assert np.median(np.abs(robust_std / truth_std - 1)) < 0.03
    assert np.median(plain_std / truth_std - 1) > 0.5
    # Grey world (Eq. 13-14) too.
    g_truth = global_moments(gather(clean, ranges))[0]
    assert_allclose(global_moments(robust)[0], g_truth, rtol=0.01)
    assert (np.abs(global_moments(gather(dirty, ranges))[0] / g_truth - 1) > 0.05).all()
    # About the specks and the clean tails beyond 3 sigma are gone, nothing more.
    total = len(dirty) * H * W
    assert 0.03 < robust.n_rejected / total < 0.045


def test_robust_bin_moments_ignore_bright_specks(specks):
    clean, dirty, ranges, bounds = specks
    truth, plain, robust = (gather(clean, ranges), gather(dirty, ranges),
                            gather(dirty, ranges, bounds))
    keep = truth.bin_count > 50

    def bin_means(s):
        return (s.bin_sum / np.maximum(s.bin_count, 1)[..., None])[keep]

    robust_err = np.median(np.abs(bin_means(robust) / bin_means(truth) - 1))
    plain_err = np.median(np.abs(bin_means(plain) / bin_means(truth) - 1))
    assert robust_err < 0.01 < 0.05 < plain_err


def test_constant_pixels_with_specks_keep_their_value():
    rng = np.random.default_rng(4)
    value = base_map().astype(np.float32)
    images, ranges = [], []
    for _ in range(60):
        image = value.copy()
        hit = rng.random((H, W)) < 0.03
        image[hit] = np.float32(0.95)
        images.append(image)
        ranges.append(rng.uniform(1.0, 3.0, (H, W)).astype(np.float32))
    bounds = outlier_bounds(prior_of(images, ranges))
    mean, std = pixel_moments(gather(images, ranges, bounds))
    assert_allclose(mean, value, rtol=1e-6)
    assert std.max() < 1e-6
    plain_mean = pixel_moments(gather(images, ranges))[0]
    assert np.median(plain_mean / value - 1) > 0.02


def test_attenuation_fit_on_robust_statistics_recovers_eq21():
    clean, dirty, ranges = survey(120, seed=2, ranged=True)
    bounds = outlier_bounds(prior_of(dirty[::2], ranges[::2]))

    def medians(stats):
        fit = fit_attenuation(stats)
        assert fit.fitted.all()
        return [np.median(p.reshape(-1, 3), axis=0) for p in (fit.b, fit.c, fit.sigma_r)]

    b, c, sigma_r = medians(gather(dirty, ranges, bounds))
    assert_allclose(b, B_TRUE, rtol=0.02)
    assert (c < 0.002).all()  # the images have no offset (Eq. 21 with c = 0)
    assert_allclose(sigma_r, SPREAD, rtol=0.05)  # Eq. 22: the reflectance spread
    # Specks, about as bright at every range, read as an offset c and a spread of
    # reflectance several times the truth.
    _, plain_c, plain_sigma_r = medians(gather(dirty, ranges))
    assert (plain_c > 0.01).all()
    assert (plain_sigma_r > 3 * SPREAD).all()


def test_clean_data_barely_changes():
    clean, _, ranges = survey(80, seed=3, ranged=True)
    bounds = outlier_bounds(prior_of(clean[::2], ranges[::2]))
    plain = gather(clean, ranges)
    robust = gather(clean, ranges, bounds)
    p_mean, p_std = pixel_moments(plain)
    r_mean, r_std = pixel_moments(robust)
    assert np.median(np.abs(r_mean / p_mean - 1)) < 0.005
    assert np.median(np.abs(r_std / p_std - 1)) < 0.03
    assert robust.n_rejected / (80 * H * W) < 0.01


def test_bins_seen_by_few_prior_images_do_not_reject_the_others():
    # Each image at its own altitude (a narrow band of ranges) over its own patch of
    # seabed (brightness varying by 30% between images): a region's range bin is then seen
    # by a few of the prior's images, whose level must not bound everyone else's.
    rng = np.random.default_rng(6)
    base = base_map()
    images, maps = [], []
    for _ in range(120):
        altitude = rng.uniform(1.2, 2.8)
        d = altitude + rng.uniform(-0.1, 0.1, (H, W))
        patch = np.exp(rng.normal(0.0, 0.3))
        rho = np.exp(rng.normal(0.0, SPREAD, (H, W, 1)))
        images.append((base * patch * rho * np.exp(-B_TRUE * (d[..., None] - 1.0)))
                      .astype(np.float32))
        maps.append(d.astype(np.float32))
    bounds = outlier_bounds(prior_of(images[::4], maps[::4]))
    stats = gather(images, maps, bounds)
    binned = stats.bin_count.sum() + stats.n_rejected_binned
    assert stats.n_rejected_binned / binned < 0.005, stats.n_rejected_binned / binned
    assert stats.n_rejected / (120 * H * W) < 0.005


def test_merge_of_halves_equals_one_shot(specks):
    _, dirty, ranges, _ = specks
    images, maps = dirty[:20], ranges[:20]
    whole_prior = prior_of(images, maps)
    left, right = prior_of(images[:7], maps[:7]), prior_of(images[7:], maps[7:])
    for merged in (merge_priors(left, right), merge_priors(right, left)):
        assert_array_equal(merged.hist_all, whole_prior.hist_all)
        assert_array_equal(merged.hist_bin, whole_prior.hist_bin)
        assert merged.n_images == 20
    assert left.n_images == 7  # not modified
    bounds = outlier_bounds(whole_prior)
    assert outlier_bounds(merge_priors(left, right)).token == bounds.token
    whole = gather(images, maps, bounds)
    halves = merge(gather(images[:7], maps[:7], bounds), gather(images[7:], maps[7:], bounds))
    for name in ("global_count", "pixel_count"):
        assert_array_equal(getattr(halves, name), getattr(whole, name), err_msg=name)
    assert_array_equal(halves.bin_count, whole.bin_count)
    for name in ("global_sum", "pixel_sum", "pixel_sumsq", "bin_moments"):
        # the same samples, summed in another order
        assert_allclose(getattr(halves, name), getattr(whole, name), rtol=1e-12, err_msg=name)
    assert (halves.n_rejected, halves.n_rejected_binned) == (whole.n_rejected,
                                                             whole.n_rejected_binned)
    assert halves.n_rejected > 0 and halves.outliers is bounds
    inplace = merge(gather(images[:7], maps[:7], bounds), gather(images[7:], maps[7:], bounds),
                    inplace=True)
    assert_allclose(inplace.bin_moments, whole.bin_moments, rtol=1e-12)
    assert inplace.n_rejected == whole.n_rejected


def test_merge_refuses_other_bounds(specks):
    _, dirty, ranges, bounds = specks
    other = outlier_bounds(prior_of(dirty[:10], ranges[:10]), k=2.5)
    robust = SurveyStats.empty(H, W, EDGES, outliers=bounds)
    with pytest.raises(ValueError, match="different outlier bounds"):
        merge(robust, SurveyStats.empty(H, W, EDGES))
    with pytest.raises(ValueError, match="different outlier bounds"):
        merge(robust, SurveyStats.empty(H, W, EDGES, outliers=other))
    with pytest.raises(ValueError, match="cannot merge outlier priors"):
        merge_priors(OutlierPrior.empty(H, W, EDGES), OutlierPrior.empty(H, W, EDGES + 0.1))


def test_too_few_samples_or_unresolved_quartiles_bound_nothing():
    image = np.full((H, W, 3), 0.2, np.float32)
    image[..., 0] = 1e-4  # below the histogram: the red channel is not bounded
    prior = OutlierPrior.empty(H, W, EDGES)
    accumulate_prior(prior, image, None)
    bounds = outlier_bounds(prior)
    # No range maps: no range-bin bounds (the bounds over all ranges still apply).
    assert np.isneginf(bounds.bin_lo).all() and np.isposinf(bounds.bin_hi).all()
    assert np.isinf(bounds.pixel_lo[..., 0]).all() and np.isinf(bounds.pixel_hi[..., 0]).all()
    assert (bounds.pixel_lo[..., 1] < 0.2).all() and (bounds.pixel_hi[..., 1] > 0.2).all()
    # One 2x2 image: every region has fewer samples than it needs.
    tiny = OutlierPrior.empty(2, 2, EDGES)
    accumulate_prior(tiny, np.full((2, 2, 3), 0.3, np.float32), None)
    tiny_bounds = outlier_bounds(tiny)
    assert np.isneginf(tiny_bounds.pixel_lo).all() and np.isposinf(tiny_bounds.pixel_hi).all()


def test_bounds_are_median_plus_minus_k_sigma_in_log():
    rng = np.random.default_rng(5)
    prior = OutlierPrior.empty(H, W, EDGES, regions=1)  # one region: the whole image
    for _ in range(20):
        image = np.exp(rng.normal(np.log(0.2), 0.3, (H, W, 3))).astype(np.float32)
        accumulate_prior(prior, image, None)
    bounds = outlier_bounds(prior, k_low=2.0)
    assert prior.region_shape == (1, 1)
    assert_allclose(np.log(bounds.pixel_hi[0, 0]), np.log(0.2) + OUTLIER_K * 0.3, atol=0.05)
    assert_allclose(np.log(bounds.pixel_lo[0, 0]), np.log(0.2) - 2.0 * 0.3, atol=0.05)
    # By default only bright outliers are bounded.
    assert np.isneginf(outlier_bounds(prior).pixel_lo).all()


def test_bad_input_raises_value_error():
    prior = OutlierPrior.empty(H, W, EDGES)
    with pytest.raises(ValueError, match="k must be a positive"):
        outlier_bounds(prior, k=0)
    with pytest.raises(ValueError, match="prior must be an OutlierPrior"):
        outlier_bounds("prior")
    with pytest.raises(ValueError, match="image must have shape"):
        accumulate_prior(prior, np.zeros((H, W + 1, 3), np.float32), None)
    with pytest.raises(ValueError, match="regions must be a positive integer"):
        OutlierPrior.empty(H, W, EDGES, regions=0)
    small = outlier_bounds(OutlierPrior.empty(H // 2, W, EDGES))
    with pytest.raises(ValueError, match="outliers must be bounds for"):
        SurveyStats.empty(H, W, EDGES, outliers=small)
    with pytest.raises(ValueError, match="outliers must be an OutlierBounds"):
        SurveyStats.empty(H, W, EDGES, outliers="bounds")
    with pytest.raises(ValueError, match="pixel_lo must be a float64 array"):
        OutlierBounds(height=H, width=W, edges=EDGES, region=H, k=3.0, k_low=None,
                      pixel_lo=np.zeros((2, 2, 3)), pixel_hi=np.zeros((1, 2, 3)),
                      bin_lo=np.zeros((1, 2, 8, 3)), bin_hi=np.zeros((1, 2, 8, 3)))


def test_survey_stats_robust_is_scheduler_independent(sim_survey):
    from seacolour.pipeline import survey_stats
    from seacolour.survey import discover_survey

    items = discover_survey(sim_survey.survey).items
    plain = survey_stats(items, workers=1).stats
    local = survey_stats(items, workers=2, reject_outliers=True).stats
    serial = survey_stats(items, scheduler="synchronous", reject_outliers=True).stats
    assert local.outliers is not None and local.outliers.token == serial.outliers.token
    assert_array_equal(local.bin_moments, serial.bin_moments)
    assert_array_equal(local.pixel_sum, serial.pixel_sum)
    # The simulator has no snow: the robust moments are the plain ones, up to the tails.
    assert local.n_rejected < 0.01 * local.n_images * local.height * local.width
    assert_allclose(global_moments(local)[0], global_moments(plain)[0], rtol=0.01)


def test_fit_survey_records_what_robust_statistics_left_out(sim_survey, tmp_path):
    from seacolour.model import load_model
    from seacolour.pipeline import fit_survey

    robust = load_model(fit_survey(sim_survey.survey, mode="attenuation", exposure="off",
                                   out=tmp_path / "robust.npz", reject_outliers=True))
    plain = load_model(fit_survey(sim_survey.survey, mode="attenuation", exposure="off",
                                  out=tmp_path / "plain.npz", reject_outliers=False))
    record = robust.survey["outliers"]
    assert record["rejected"] is True and record["k"] == OUTLIER_K
    assert 0 <= record["rejected_fraction"] < 0.01
    assert 0 <= record["rejected_binned_fraction"] < 0.01
    assert plain.survey["outliers"] == {"rejected": False}
    # No snow in the simulator: the same grey world, within the trimmed tails.
    assert_allclose(robust.global_mean, plain.global_mean, rtol=0.01)
