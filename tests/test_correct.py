"""Tests of the image corrections (seacolour.correct)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from seacolour.correct import (
    SPREAD_RATIO,
    CorrectionParams,
    correct_image,
    correction_params,
    fill_ranges,
)
from seacolour.fit import fit_attenuation
from seacolour.rangemap import depth_edges
from seacolour.stats import SurveyStats, accumulate

EDGES = np.linspace(1.5, 3.5, 33)
B_TRUE = np.array([1.0, 0.7, 0.5])
C_TRUE = np.array([0.02, 0.03, 0.04])


def make_survey(n_images=800, h=8, w=12, cv=0.2, seed=20, vignetting=0.8):
    """Images following Eq. 7 (vignetted gain, grey random albedo, 1.5-3.5 m seabed)."""
    rng = np.random.default_rng(seed)
    vv, uu = np.mgrid[0:h, 0:w]
    r2 = ((vv - h / 2) / h) ** 2 + ((uu - w / 2) / w) ** 2
    a = (0.9 * (1.0 - vignetting * r2))[..., None] * np.array([1.0, 0.8, 0.6])
    half = cv * np.sqrt(3.0)
    images, ranges = [], []
    for _ in range(n_images):
        d = rng.uniform(1.7, 3.3) + rng.normal(0.0, 0.15, (h, w))
        d = np.clip(d, 1.5, 3.5).astype(np.float32)
        albedo = rng.uniform(1.0 - half, 1.0 + half, (h, w, 1))
        images.append((a * albedo * np.exp(-B_TRUE * d[..., None]) + C_TRUE).astype(np.float32))
        ranges.append(d)
    return images, ranges


def gather(images, ranges, grid=1):
    h, w, _ = images[0].shape
    stats = SurveyStats.empty(h, w, EDGES, grid=grid)
    for image, r in zip(images, ranges, strict=True):
        accumulate(stats, image, r)
    return stats


@pytest.fixture(scope="module")
def survey():
    images, ranges = make_survey()
    return images, ranges, gather(images, ranges)


def corrected_stack(images, ranges, params):
    return np.stack([correct_image(i, r, params) for i, r in zip(images, ranges, strict=True)])


def test_greyworld_mode_hits_target_over_the_survey(survey):
    images, ranges, stats = survey
    params = correction_params(stats, "greyworld", target_mean=0.5, target_std=0.16)
    out = corrected_stack(images, ranges, params).astype(np.float64)
    flat = out.reshape(-1, 3)
    # Eq. 9 and 12, up to the few samples clipped at 0 (the survey-wide spread of raw
    # intensities is wide: vignetting and range).
    assert ((flat == 0) | (flat == 1)).mean() < 0.01
    assert_allclose(flat.mean(axis=0), 0.5, atol=1e-3)
    assert_allclose(flat.std(axis=0), 0.16, rtol=1e-2)
    gain = 0.16 / params.global_std
    unclipped = gain * np.stack(images).reshape(-1, 3) + (0.5 - gain * params.global_mean)
    assert_allclose(unclipped.mean(axis=0), 0.5, atol=1e-5)
    assert_allclose(unclipped.std(axis=0), 0.16, rtol=1e-4)


def test_pixel_mode_hits_target_at_every_pixel(survey):
    images, ranges, stats = survey
    params = correction_params(stats, "pixel", target_mean=0.45, target_std=0.1)
    out = corrected_stack(images, ranges, params).astype(np.float64)
    assert_allclose(out.mean(axis=0), 0.45, atol=1e-5)  # Eq. 15-17
    assert_allclose(out.std(axis=0), 0.1, rtol=1e-4)


def _range_correlation(out, ranges):
    d = np.stack(ranges).astype(np.float64)[..., None]
    dc = d - d.mean(axis=0)
    oc = out - out.mean(axis=0)
    return (dc * oc).mean(axis=0) / (dc.std(axis=0) * oc.std(axis=0))


@pytest.mark.parametrize("grid", [1, 3])
def test_attenuation_mode_removes_range_dependence(survey, grid):
    images, ranges, stats = survey
    # b and c are the image's (Eq. 7), so a pixel's own samples no longer fix its curve's
    # mean exactly: its corrected mean carries their sampling noise, 0.16 / sqrt(800) =
    # 0.006; allow 3.5 sigma at the worst pixel.
    tol = 0.02
    if grid != 1:
        # Cells pool pixels of different gain, and the edge pixels hold their cell's value:
        # judge the grid on a gain that varies ~0.1% per pixel, as real vignetting does
        # (the tiny test images of the other cases vary ~10% per pixel).
        images, ranges = make_survey(n_images=400, h=24, w=36, seed=22, vignetting=0.05)
        stats = gather(images, ranges, grid=grid)
        # A pixel is no longer fitted to its own samples, so its corrected mean carries
        # their sampling noise, 0.16 / sqrt(400) = 0.008: allow 5 sigma at the worst pixel.
        tol = 0.04
    params = correction_params(stats, "attenuation", target_mean=0.5, target_std=0.16)
    assert params.fit.fitted.all()
    out = corrected_stack(images, ranges, params).astype(np.float64)
    # Eq. 18-22: at each pixel the corrected samples have the target mean and spread ...
    error = out.mean(axis=0) - 0.5
    assert np.abs(error).max() < tol and abs(error.mean()) < 0.005
    # The kernel bounds the modelled spread below at SPREAD_RATIO times the pixel's own
    # (against speckle), which bites on the far, dark samples of the strongly attenuated
    # channel and lowers their contrast (rms down to 0.88 of the target at the worst pixel).
    # Judge Eq. 22's spread on the unbounded transform, and check the kernel is exactly it
    # where the bound does not bite.
    x = np.stack(images).astype(np.float64)
    d = np.clip(np.stack(ranges), EDGES[0], EDGES[-1])[..., None]
    g = params.a_star * np.exp(-params.b * d)
    modelled = g * params.sigma_r
    free = modelled >= SPREAD_RATIO * params.pixel_std
    unbounded = np.clip(0.5 + 0.16 * (x - g - params.c) / modelled, 0, 1)
    assert free.mean() > 0.5
    assert_allclose(out[free], unbounded[free], atol=1e-5)
    assert (np.abs(out - 0.5) <= np.abs(unbounded - 0.5) + 1e-5).all()
    rms = np.sqrt(((unbounded - 0.5) ** 2).mean(axis=0))
    assert np.abs(rms / 0.16 - 1).max() < (0.05 if grid == 1 else 0.1)
    assert abs(rms.mean() / 0.16 - 1) < 0.02
    # ... and no longer depend on range, unlike the per-pixel (Eq. 15) correction.
    corr = np.abs(_range_correlation(out, ranges))
    se = 1 / np.sqrt(len(images))  # standard error of a correlation of independent samples
    assert corr.max() < 5 * se and corr.mean() < 1.5 * se
    pixel = corrected_stack(images, ranges, correction_params(stats, "pixel"))
    assert np.abs(_range_correlation(pixel.astype(np.float64), ranges)).min() > 0.5


def test_unknown_range_is_filled_from_the_neighbours(survey):
    images, ranges, stats = survey
    # one target for both: the fallback is Eq. 15 with the mode's own target
    att = correction_params(stats, "attenuation", target_mean=0.5, target_std=0.16)
    pix = correction_params(stats, "pixel", target_mean=0.5, target_std=0.16)
    image = images[0]
    smooth = np.full((8, 12), 2.4, np.float32) + np.linspace(0, 0.2, 12, dtype=np.float32)
    partial = smooth.copy()
    partial[:3, :4] = np.nan
    filled = fill_ranges(partial)
    assert np.isfinite(filled).all()
    np.testing.assert_array_equal(filled[3:], smooth[3:])
    # The hole takes the range of its surroundings (in a corner, a blend of the ranges
    # around it), and the attenuation correction there.
    assert np.abs(filled[:3, :4] - smooth[:3, :4]).max() < 0.1
    out = correct_image(image, partial, att)
    assert_array_equal(out, correct_image(image, filled, att))
    # Closer to the correction with the true ranges than Eq. 15 there (which ignores range).
    truth = correct_image(image, smooth, att)[:3, :4]
    err_fill = np.abs(out[:3, :4] - truth).mean()
    err_pixel = np.abs(correct_image(image, None, pix)[:3, :4] - truth).mean()
    assert err_fill < 0.5 * err_pixel, (err_fill, err_pixel)
    # No range map, or no known range in it: Eq. 15 everywhere.
    ref = correct_image(image, None, pix)
    assert_array_equal(correct_image(image, None, att), ref)
    assert_array_equal(correct_image(image, np.full((8, 12), np.nan, np.float32), att), ref)
    assert fill_ranges(np.zeros((3, 3))) is None


def test_depth_edges_take_the_range_of_their_surroundings():
    # A far seabed (3 m) behind a near boulder (2 m) whose silhouette in the range map is
    # smeared over a pixel column at 2.5 m: the edge band is refilled from both sides, so
    # no pixel keeps a range no surface has.
    r = np.full((20, 30), 3.0, np.float32)
    r[:, :14] = 2.0
    r[:, 14] = 2.5
    out = fill_ranges(r)
    band = depth_edges(r)
    assert band[:, 12:17].all() and not band[:, :10].any() and not band[:, 20:].any()
    np.testing.assert_array_equal(out[~band], r[~band])
    assert (out[band] >= 2.0).all() and (out[band] <= 3.0).all()
    # Smooth across the band: no step larger than the jump spread over its width.
    assert np.abs(np.diff(out, axis=1)).max() < 0.5


def test_fallback_cells_use_pixel_grey_world(survey):
    images, ranges, stats = survey
    att = correction_params(stats, "attenuation", target_mean=0.5, target_std=0.16)
    reason = att.fit.reason.copy()
    reason[2:4, 5:7, 1] = 1
    params = dataclasses.replace(att, fit=dataclasses.replace(att.fit, reason=reason))
    assert (params.reason[2:4, 5:7, 1] == 1).all()
    out = correct_image(images[1], ranges[1], params)
    ref = correct_image(images[1], None, correction_params(stats, "pixel", target_mean=0.5,
                                                           target_std=0.16))
    assert_array_equal(out[2:4, 5:7, 1], ref[2:4, 5:7, 1])
    assert_array_equal(out[..., 0], correct_image(images[1], ranges[1], att)[..., 0])


def test_ranges_outside_the_bins_are_held_at_the_edges(survey):
    images, _, stats = survey
    params = correction_params(stats, "attenuation")
    image = images[2]
    far = correct_image(image, np.full((8, 12), 100.0, np.float32), params)
    edge = correct_image(image, np.full((8, 12), EDGES[-1], np.float32), params)
    assert_array_equal(far, edge)
    near = correct_image(image, np.full((8, 12), 0.01, np.float32), params)
    assert_array_equal(near, correct_image(image, np.full((8, 12), 1.5, np.float32), params))


def test_output_is_clipped_and_finite(survey):
    images, ranges, stats = survey
    image = images[0].copy()
    image[0, 0] = [np.nan, np.inf, -np.inf]
    image[0, 1] = [50.0, -50.0, 0.0]
    r = ranges[0].copy()
    r[1, 1] = np.inf
    r[1, 2] = -3.0
    for mode in ("greyworld", "pixel", "attenuation"):
        out = correct_image(image, r, correction_params(stats, mode))
        assert out.dtype == np.float32 and out.shape == image.shape
        assert np.isfinite(out).all() and out.min() >= 0.0 and out.max() <= 1.0
        assert_array_equal(out[0, 0], [0.0, 1.0, 0.0])
        assert_array_equal(out[0, 1, :2], [1.0, 0.0])


def test_constant_pixel_gets_a_finite_gain():
    stats = SurveyStats.empty(2, 3, EDGES)
    rng = np.random.default_rng(21)
    for _ in range(40):
        image = rng.uniform(0, 1, (2, 3, 3)).astype(np.float32)
        image[0, 0] = 0.25  # a dead pixel
        accumulate(stats, image, rng.uniform(1.5, 3.5, (2, 3)).astype(np.float32))
    params = correction_params(stats, "attenuation", target_mean=0.5, target_std=0.16)
    image = np.full((2, 3, 3), 0.25, np.float32)
    out = correct_image(image, None, params)
    assert_allclose(out[0, 0], 0.5)
    assert np.isfinite(correct_image(image, np.full((2, 3), 2.0, np.float32), params)).all()


def test_target_override(survey):
    images, ranges, stats = survey
    params = correction_params(stats, "pixel")
    a = correct_image(images[0], None, params, target_mean=0.3, target_std=0.05)
    b = correct_image(images[0], None, correction_params(stats, "pixel", target_mean=0.3,
                                                         target_std=0.05))
    assert_allclose(a, b, atol=1e-6)
    with pytest.raises(ValueError, match="target_std"):
        correct_image(images[0], None, params, target_std=-1.0)


def test_params_carry_what_they_need(survey):
    _, _, stats = survey
    params = correction_params(stats, "attenuation", survey={"name": "reef"})
    assert params.grid == 1 and params.edges is not None
    for name in ("a_star", "b", "c", "sigma_r"):
        arr = getattr(params, name)
        assert arr.shape == (8, 12, 3) and arr.dtype == np.float32 and np.isfinite(arr).all()
    assert params.reason.shape == (8, 12, 3) and params.reason.dtype == np.uint8
    assert params.diagnostics["fitted"] == 8 * 12 * 3
    assert params.samples["images"] == 800 and params.samples["pixel_samples"]["min"] == 800
    assert params.survey == {"name": "reef"}
    pixel = correction_params(stats, "pixel")
    assert pixel.fit is None and pixel.a_star is None and pixel.diagnostics == {}


def test_validation(survey):
    images, ranges, stats = survey
    params = correction_params(stats, "pixel")
    with pytest.raises(ValueError, match="image is 8x12 .* for 12x8 images"):
        correct_image(np.zeros((12, 8, 3), np.float32), None, params)
    with pytest.raises(ValueError, match=r"image must have shape \(H, W, 3\)"):
        correct_image(np.zeros((8, 12), np.float32), None, params)
    with pytest.raises(ValueError, match="image must be float32.*uint16"):
        correct_image(np.zeros((8, 12, 3), np.uint16), None, params)
    with pytest.raises(ValueError, match=r"ranges must have shape \(8, 12\)"):
        correct_image(images[0], np.zeros((8, 11), np.float32), params)
    with pytest.raises(ValueError, match="params must be a CorrectionParams"):
        correct_image(images[0], None, {"mode": "pixel"})
    with pytest.raises(ValueError, match="mode must be one of"):
        correction_params(stats, "fancy")
    with pytest.raises(ValueError, match="needs a fit"):
        dataclasses.replace(params, mode="attenuation")
    with pytest.raises(ValueError, match="fit or fit_options"):
        correction_params(stats, fit=fit_attenuation(stats), fit_options={"min_count": 3})
    small = gather([i[:4] for i in images[:50]], [r[:4] for r in ranges[:50]])
    with pytest.raises(ValueError, match="fit is for 12x4 images"):
        CorrectionParams(mode="attenuation", target_mean=0.5, target_std=0.16, height=8,
                         width=12, global_mean=params.global_mean,
                         global_std=params.global_std, pixel_mean=params.pixel_mean,
                         pixel_std=params.pixel_std, fit=fit_attenuation(small))
    with pytest.raises(ValueError, match="pixel_mean must be an array of shape"):
        dataclasses.replace(params, pixel_mean=params.pixel_mean[:2])


def test_a_hole_in_the_range_map_leaves_no_step():
    # A flat-albedo image of a tilted seabed with a 20 px hole in its range map: the
    # correction runs on across the hole (inpainted ranges) instead of switching to Eq. 15
    # there, which leaves a step at the hole's border.
    h, w = 48, 64
    images, ranges = make_survey(n_images=300, h=h, w=w, seed=23, vignetting=0.05)
    stats = gather(images, ranges, grid=4)
    params = correction_params(stats, "attenuation", target_mean=0.5, target_std=0.16)
    vv, uu = np.mgrid[0:h, 0:w]
    d = (2.2 + 0.01 * uu + 0.005 * vv).astype(np.float32)
    a = (0.9 * (1.0 - 0.05 * (((vv - h / 2) / h) ** 2 + ((uu - w / 2) / w) ** 2)))[..., None]
    image = (a * np.array([1.0, 0.8, 0.6]) * np.exp(-B_TRUE * d[..., None])
             + C_TRUE).astype(np.float32)
    holed = d.copy()
    holed[14:34, 22:42] = np.nan
    whole = correct_image(image, d, params).astype(np.float64)
    filled = correct_image(image, holed, params).astype(np.float64)
    # Step across the hole's left and right borders, against the image's own variation.
    rows = slice(14, 34)

    def step(out):
        return max(np.abs(out[rows, 22] - out[rows, 21]).max(),
                   np.abs(out[rows, 42] - out[rows, 41]).max())

    base = np.abs(np.diff(whole, axis=1)).max()
    assert step(filled) < base + 0.005
    assert np.abs(filled - whole).max() < 0.03
    # Eq. 15 inside the hole (what a pixel of unknown range got before) steps far more.
    pix = correct_image(image, None, params.with_mode("pixel"), target_mean=0.5,
                        target_std=0.16).astype(np.float64)
    old = whole.copy()
    old[14:34, 22:42] = pix[14:34, 22:42]
    assert step(old) > 5 * step(filled) and step(old) > 0.02


def test_a_misplaced_silhouette_leaves_no_halo(monkeypatch):
    # A boulder top at 2.2 m on a seabed at 3.2 m; the range map's silhouette (an imperfect
    # mesh) sits 2 px off the image's, so two columns of seabed get the boulder's range.
    import seacolour.modes as modes_module  # where mode attenuation fills the ranges

    h, w = 48, 64
    images, ranges = make_survey(n_images=300, h=h, w=w, seed=24, vignetting=0.05)
    params = correction_params(gather(images, ranges, grid=4), "attenuation",
                               target_mean=0.5, target_std=0.16)
    vv, uu = np.mgrid[0:h, 0:w]
    true = np.where(uu < 30, 2.2, 3.2).astype(np.float32)
    a = (0.9 * (1.0 - 0.05 * (((vv - h / 2) / h) ** 2 + ((uu - w / 2) / w) ** 2)))[..., None]
    image = (a * np.array([1.0, 0.8, 0.6]) * np.exp(-B_TRUE * true[..., None])
             + C_TRUE).astype(np.float32)
    misplaced = np.where(uu < 32, 2.2, 3.2).astype(np.float32)
    ideal = correct_image(image, true, params).astype(np.float64)
    masked = correct_image(image, misplaced, params).astype(np.float64)
    monkeypatch.setattr(modes_module, "fill_ranges", lambda r: r)  # ranges as they are
    unmasked = correct_image(image, misplaced, params).astype(np.float64)
    band = slice(26, 36)
    err_masked = np.abs(masked[:, band] - ideal[:, band]).mean()
    err_unmasked = np.abs(unmasked[:, band] - ideal[:, band]).mean()
    # The halo is the clipped band: seabed corrected at the boulder's range saturates.
    # Refilled from their surroundings, the edge pixels take ranges between the two
    # surfaces', so none is clipped (measured 0 against 6.7% of the band) and the error
    # there is no larger. (No range fill recovers the true silhouette: the error stays.)
    def clipped(out):
        return float(((out[:, band] <= 0) | (out[:, band] >= 1)).mean())

    assert clipped(unmasked) > 0.05 and clipped(masked) == 0.0
    assert err_masked <= err_unmasked, (err_masked, err_unmasked)
