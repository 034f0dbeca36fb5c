"""Diagnostic plots (seacolour.plots) on the shared simulated survey."""

from __future__ import annotations

import dataclasses
import shutil

import cv2
import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from seacolour import plots
from seacolour.model import load_model
from seacolour.pipeline import run_survey
from seacolour.plots import (
    PLOT_FILES,
    default_pixels,
    default_stems,
    fit_curves,
    make_plots,
    plot_before_after,
    plot_histograms,
    plot_parameter_maps,
    plot_pixel_fits,
    sample_pixels,
)
from seacolour.survey import SurveyError, discover_survey, read_image, read_range, write_image

W, H = 160, 120


@pytest.fixture(scope="module")
def run(sim_survey, tmp_path_factory):
    """The survey corrected in all three modes (attenuation model), no evaluation."""
    out = tmp_path_factory.mktemp("plots_run") / "run"
    result = run_survey(sim_survey.survey, out, mode="attenuation", compare=True,
                        evaluate=False)
    return result, load_model(result.model)


@pytest.fixture(scope="module")
def image_sets(sim_survey, run):
    result, _ = run
    return {"raw": sim_survey.survey / "images", "pixel": result.compared["pixel"],
            "attenuation": result.images}


def _check_png(path, min_side=200):
    assert path.suffix == ".png" and path.is_file()
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert image is not None, f"{path} is not a readable PNG"
    assert min(image.shape[:2]) >= min_side
    assert image.astype(np.float64).var() > 0, f"{path} is blank"
    return image


def _no_temporaries(folder):
    assert not [p.name for p in folder.iterdir() if p.name.startswith(".")]


@pytest.mark.slow
def test_make_plots_writes_all_and_refuses_to_overwrite(sim_survey, run, image_sets,
                                                        tmp_path):
    result, _ = run
    # A copy of the (read-only, shared) survey: the plots go to its SURVEY/seacolour/plots.
    survey = tmp_path / "survey"
    for sub in ("images", "ranges"):
        shutil.copytree(sim_survey.survey / sub, survey / sub)
    sets = {**image_sets, "raw": survey / "images"}
    calls = []
    written = make_plots(survey, result.model, sets, None, pixels=[(80, 60)],
                         stems=["img_0003", "img_0020"],
                         progress=lambda d, t: calls.append((d, t)))
    out = survey / "seacolour" / "plots"
    expected = {name: out / file for name, file in PLOT_FILES.items()}
    # A model with per-image exposures (exposure="auto", the default) also plots them.
    assert load_model(result.model).exposure is not None
    expected["exposure"] = out / "exposure.png"
    assert written == expected
    for path in written.values():
        _check_png(path)
    _no_temporaries(out)
    n = 24 + len(PLOT_FILES) - 1
    assert calls == [(k, n) for k in range(1, n + 1)]
    before = {p: p.read_bytes() for p in written.values()}
    with pytest.raises(ValueError, match=r"pixel_fits\.png exists; pass overwrite=True"):
        make_plots(survey, result.model, sets)
    assert {p: p.read_bytes() for p in written.values()} == before
    for name in PLOT_FILES:  # each plot function refuses on its own, too
        with pytest.raises(ValueError, match="exists; pass overwrite=True"):
            if name == "pixel_fits":
                plot_pixel_fits(survey, result.model, written[name])
            elif name == "parameter_maps":
                plot_parameter_maps(result.model, written[name])
            elif name == "before_after":
                plot_before_after(sets, ["img_0000"], written[name])
            else:
                plot_histograms(sets, ["img_0000"], written[name])
    assert {p: p.read_bytes() for p in written.values()} == before
    plot_histograms(sets, ["img_0000"], written["histograms"], overwrite=True)
    assert written["histograms"].read_bytes() != before[written["histograms"]]
    _check_png(written["histograms"])
    _no_temporaries(out)


def test_defaults():
    assert default_pixels(W, H) == [(80, 60), (20, 15), (139, 15), (139, 104)]
    assert default_pixels(1, 1) == [(0, 0)]


def test_default_stems(sim_survey):
    assert default_stems(sim_survey.survey) == ["img_0000", "img_0012", "img_0023"]


@pytest.mark.parametrize("workers", [1, 3])
def test_sample_pixels_reads_the_values_at_the_pixels(sim_survey, workers):
    pixels = [(0, 0), (W - 1, H - 1), (80, 60), (17, 101)]
    calls = []
    samples = sample_pixels(sim_survey.survey, pixels, workers=workers,
                            progress=lambda d, t: calls.append((d, t)))
    items = discover_survey(sim_survey.survey).items
    assert samples.stems == [item.stem for item in items]
    assert samples.intensity.shape == (24, 4, 3) and samples.ranges.shape == (24, 4)
    assert calls == [(k, 24) for k in range(1, 25)]
    us = np.array([p[0] for p in pixels])
    vs = np.array([p[1] for p in pixels])
    assert_array_equal(samples.pixels, np.stack([us, vs], axis=1))
    for n, item in enumerate(items):
        assert_array_equal(samples.intensity[n], read_image(item.image)[vs, us])
        assert_array_equal(samples.ranges[n], read_range(item.range)[vs, us])
    assert np.isfinite(samples.ranges).any()


def test_sample_pixels_without_a_range_map(sim_survey, tmp_path):
    survey = tmp_path / "small"
    items = discover_survey(sim_survey.survey).items[:3]
    for item in items:
        for path, sub in ((item.image, "images"), (item.range, "ranges")):
            (survey / sub).mkdir(parents=True, exist_ok=True)
            shutil.copy(path, survey / sub / path.name)
    (survey / "ranges" / items[1].range.name).unlink()
    samples = sample_pixels(survey, [(3, 4)])
    assert np.isfinite(samples.ranges[[0, 2]]).all()
    assert np.isnan(samples.ranges[1]).all()
    assert_array_equal(samples.intensity[1, 0], read_image(items[1].image)[4, 3])


@pytest.mark.slow
def test_sample_pixels_stops_at_a_bad_image(sim_survey, run, tmp_path):
    survey = tmp_path / "small"
    (survey / "images").mkdir(parents=True)
    items = discover_survey(sim_survey.survey).items[:4]
    for item in items:
        shutil.copy(item.image, survey / "images" / item.image.name)
    bad = survey / "images" / items[2].image.name
    bad.write_bytes(bad.read_bytes()[:200])
    with pytest.raises(SurveyError, match=f"{bad.name}: corrupt or truncated PNG"):
        sample_pixels(survey, [(1, 1)], workers=2)
    bad.unlink()
    write_image(bad.with_suffix(".png"), np.zeros((8, 10, 3), np.float32))
    _, model = run
    with pytest.raises(SurveyError, match="image is 10x8 but expected 160x120"):
        plot_pixel_fits(survey, model, tmp_path / "p.png", workers=1)
    assert not (tmp_path / "p.png").exists()


@pytest.mark.slow
@pytest.mark.parametrize("pixels, match", [
    ([(W, 0)], r"pixels\[0\] = \(160, 0\) is outside the 160x120 image"),
    ([(5, 5), (0, H)], r"pixels\[1\] = \(0, 120\) is outside"),
    ([(-1, 3)], r"pixels\[0\] = \(-1, 3\) is outside"),
    ([(1.5, 2)], r"pixels\[0\] must be a pair of integers"),
    ([(1, 2, 3)], r"pixels\[0\] must be a pair of integers"),
    ([], "pixels must be a non-empty list"),
    ("centre", "pixels must be a non-empty list"),
])
def test_bad_pixels_are_refused_before_reading(sim_survey, run, tmp_path, pixels, match):
    result, model = run
    with pytest.raises(ValueError, match=match):
        plot_pixel_fits(sim_survey.survey, model, tmp_path / "p.png", pixels=pixels)
    with pytest.raises(ValueError, match=match):
        sample_pixels(sim_survey.survey, pixels)
    with pytest.raises(ValueError, match=match):
        make_plots(sim_survey.survey, model, None, tmp_path / "out", pixels=pixels)
    assert not (tmp_path / "p.png").exists() and not (tmp_path / "out").exists()


def _with_fallback(model):
    """The model with one cell's green channel not fitted: the paper's mode shares b and c
    across the image and shrinks thin cells, so the simulated survey has no fallback."""
    reason = model.fit.reason.copy()
    reason[reason.shape[0] // 2, reason.shape[1] // 3, 1] = 3
    return dataclasses.replace(model, fit=dataclasses.replace(model.fit, reason=reason))


def _pixel_with(model, fitted):
    """A pixel (u, v) and channel whose fit outcome is (not) 'fitted'."""
    hits = np.argwhere((model.reason == 0) if fitted else (model.reason != 0))
    assert len(hits), "the simulated survey should have both fitted and fallback pixels"
    v, u, ch = hits[len(hits) // 2]
    return int(u), int(v), int(ch)


@pytest.mark.slow
def test_fit_curves_follow_the_model(run):
    model = _with_fallback(run[1])
    lo, hi = model.edges[0], model.edges[-1]
    d = np.linspace(lo, hi, 7)
    u, v, ch = _pixel_with(model, fitted=True)
    mu, sigma = fit_curves(model, u, v, d)
    assert mu.shape == sigma.shape == (7, 3)
    a, b, c, s = (float(m[v, u, ch]) for m in (model.a_star, model.b, model.c, model.sigma_r))
    assert_allclose(mu[:, ch], a * np.exp(-b * d) + c, rtol=1e-12)
    assert_allclose(sigma[:, ch], a * np.exp(-b * d) * s, rtol=1e-12)
    # Outside the fitted ranges the correction holds the curve at the edge, and an unknown
    # range uses the per-pixel moments: the curves mirror correct_image.
    mu_out, sigma_out = fit_curves(model, u, v, [lo - 1.0, hi + 1.0, np.nan])
    assert_allclose(mu_out[:2, ch], mu[[0, -1], ch])
    assert_allclose(sigma_out[:2, ch], sigma[[0, -1], ch])
    assert mu_out[2, ch] == pytest.approx(model.pixel_mean[v, u, ch])
    # A fallback channel: the per-pixel grey world, constant in range.
    u, v, ch = _pixel_with(model, fitted=False)
    mu, sigma = fit_curves(model, u, v, d)
    assert_allclose(mu[:, ch], model.pixel_mean[v, u, ch])
    assert_allclose(sigma[:, ch], model.pixel_std[v, u, ch])
    mu1, sigma1 = fit_curves(model, u, v, 2.5)
    assert mu1.shape == sigma1.shape == (3,)


@pytest.mark.slow
def test_fit_curves_of_models_without_a_fit(run):
    _, model = run
    pixel = dataclasses.replace(model, mode="pixel", fit=None)
    mu, sigma = fit_curves(pixel, 10, 20, [2.0, 3.0])
    assert_allclose(mu, np.broadcast_to(model.pixel_mean[20, 10], (2, 3)))
    assert_allclose(sigma, np.broadcast_to(model.pixel_std[20, 10], (2, 3)))
    grey = dataclasses.replace(model, mode="greyworld", fit=None)
    mu, sigma = fit_curves(grey, 10, 20, [2.0])
    assert_allclose(mu[0], model.global_mean)
    assert_allclose(sigma[0], model.global_std)
    with pytest.raises(ValueError, match=r"u must be an integer in \[0, 160\)"):
        fit_curves(model, W, 0, [2.0])
    with pytest.raises(ValueError, match=r"v must be an integer in \[0, 120\)"):
        fit_curves(model, 0, -1, [2.0])


@pytest.mark.slow
def test_the_curves_drawn_are_the_models(sim_survey, run):
    model = _with_fallback(run[1])
    fitted = _pixel_with(model, fitted=True)
    fallback = _pixel_with(model, fitted=False)
    pixels = [fitted[:2], fallback[:2]]
    samples = sample_pixels(sim_survey.survey, pixels)
    fig = plots._figure(10, 6)
    plots._draw_pixel_fits(fig, samples, model)
    axes = np.array(fig.axes).reshape(2, 3)
    for row, (u, v, ch) in enumerate((fitted, fallback)):
        ax = axes[row, ch]
        mean_line, upper, lower = ax.get_lines()[:3]
        d = mean_line.get_xdata()
        mu, sigma = fit_curves(model, u, v, d)
        assert_allclose(mean_line.get_ydata(), mu[:, ch])
        assert_allclose(upper.get_ydata(), mu[:, ch] + 3 * sigma[:, ch])
        assert_allclose(lower.get_ydata(), mu[:, ch] - 3 * sigma[:, ch])
        title = ax.get_title()
        assert title.startswith(f"{'RGB'[ch]} at (u={u}, v={v})")
        if row == 0:
            assert title.endswith("fitted")
        else:
            reason = {1: "few_samples", 2: "narrow_range", 3: "bound", 4: "degenerate"}
            assert title.endswith(f"fallback: {reason[int(model.reason[v, u, ch])]}")
        # The scatter is the survey's values at that pixel (known ranges only).
        offsets = ax.collections[0].get_offsets()
        known = np.isfinite(samples.ranges[:, row])
        assert_allclose(offsets[:, 0], samples.ranges[known, row])
        assert_allclose(offsets[:, 1], samples.intensity[known, row, ch])


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["pixel", "greyworld"])
def test_parameter_maps_without_a_fit(run, tmp_path, mode):
    _, model = run
    params = dataclasses.replace(model, mode=mode, fit=None)
    if mode == "pixel":  # rendering is slow: one PNG suffices, the titles tell the rest
        _check_png(plot_parameter_maps(params, tmp_path / "maps.png"))
    fig = plots._figure(8, 5)
    plots._draw_parameter_maps(fig, params)
    assert f"mode '{mode}' has no attenuation fit" in fig.get_suptitle()
    assert len(fig.axes) == 6 + 2  # mean and std per channel, two colour bars


@pytest.mark.slow
def test_parameter_maps_name_the_fallback_reasons(run):
    _, model = run
    fig = plots._figure(8, 12)
    plots._draw_parameter_maps(fig, model)
    legends = [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None]
    assert len(legends) == 1
    labels = [t.get_text() for t in legends[0].get_texts()]
    assert labels[0] == f"0 fitted ({model.diagnostics['fitted']})"
    assert [label.split()[1] for label in labels] == [
        "fitted", "few_samples", "narrow_range", "bound", "degenerate"]
    labels = {ax.get_ylabel() for ax in fig.axes}
    assert {"b (1/m)", "a* (intensity at d = 0), log scale", "c (intensity)",
            "samples"} <= labels


@pytest.mark.slow
def test_before_after_and_histogram_arguments(image_sets, tmp_path):
    with pytest.raises(ValueError, match=r"image_sets\['raw'\]: no image 'nope'"):
        plot_before_after(image_sets, ["img_0000", "nope"], tmp_path / "b.png")
    with pytest.raises(ValueError, match="raw_scale must be 'auto', None or a positive"):
        plot_before_after(image_sets, ["img_0000"], tmp_path / "b.png", raw_scale=-1)
    with pytest.raises(ValueError, match="stems must be a non-empty list"):
        plot_histograms(image_sets, "img_0000", tmp_path / "h.png")
    with pytest.raises(ValueError, match="image_sets must be a non-empty dict"):
        plot_histograms({}, ["img_0000"], tmp_path / "h.png")
    with pytest.raises(ValueError, match=r"image_sets\['x'\]: .* is not a folder"):
        plot_histograms({"x": tmp_path / "missing"}, ["img_0000"], tmp_path / "h.png")
    with pytest.raises(ValueError, match="out must be a .png path"):
        plot_histograms(image_sets, ["img_0000"], tmp_path / "h.jpg")
    assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_raw_display_factor(image_sets):
    raw = [read_image(image_sets["raw"] / f"img_000{k}.png") for k in (0, 5)]
    top = np.percentile(np.concatenate([im.ravel() for im in raw]), 99.5)
    assert plots._raw_factor(raw, "auto") == pytest.approx(1.0 / top)
    assert plots._raw_factor(raw, None) == 1.0
    assert plots._raw_factor(raw, 4) == 4.0
