"""Correspondence measures, exposure from tracks, and the auto mode's choice."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from seacolour.correspondence import (
    TrackSamples,
    read_tracks,
    sample_box,
    split_tracks,
    structure_kept,
    track_inconsistency,
)
from seacolour.exposure import (
    MAX_STROBE_POWER,
    STROBE_POWER,
    ExposureFit,
    exposure_from_values,
    fit_exposure,
)
from seacolour.selection import CandidateScore, choose_mode
from seacolour.survey.io import read_image


def test_split_is_fixed_disjoint_and_sized():
    a = split_tracks(1001, 0.5, seed=3)
    assert a.sum() == 500 or a.sum() == 501
    assert (split_tracks(1001, 0.5, seed=3) == a).all()
    assert not (split_tracks(1001, 0.5, seed=4) == a).all()
    with pytest.raises(ValueError, match="fraction"):
        split_tracks(10, 1.0)


def test_sample_box_is_the_box_mean_and_drops_the_rim():
    rng = np.random.default_rng(0)
    image = rng.uniform(size=(20, 30, 3))
    uv = np.array([[10.7, 5.2], [0.5, 0.5], [29.5, 19.5], [3.0, 3.0]])
    values, inside = sample_box(image, uv, radius=1)
    assert inside.tolist() == [True, False, False, True]
    np.testing.assert_allclose(values[0], image[4:7, 9:12].mean(axis=(0, 1)))
    np.testing.assert_allclose(values[3], image[2:5, 2:5].mean(axis=(0, 1)))
    assert np.isnan(values[1]).all()


def test_tracks_of_the_simulator_see_the_same_albedo(sim_survey):
    """On the true albedo the tracks agree far better than on the raw images."""
    survey, truth = sim_survey.survey, sim_survey.truth
    tracks = read_tracks(survey / "sfm", seed=0)
    assert tracks.n_points > 100
    assert (tracks.views_per_track() >= 2).all()
    assert 0.45 < tracks.held_out.mean() < 0.55
    import tifffile

    raw, albedo = TrackSamples.zeros(tracks.n_points), TrackSamples.zeros(tracks.n_points)
    for name in tracks.names:
        stem = name.rsplit(".", 1)[0]
        obs = tracks.in_image(name)
        raw.add(tracks, obs, read_image(survey / "images" / name))
        albedo.add(tracks, obs, tifffile.imread(truth / "albedo" / f"{stem}.tif"))
    raw_index, kept = track_inconsistency(raw)
    albedo_index, _ = track_inconsistency(albedo)
    held, _ = track_inconsistency(raw, mask=tracks.held_out)
    assert kept > 100
    assert albedo_index["mean"] < 0.5 * raw_index["mean"]
    assert abs(held["mean"] - raw_index["mean"]) < 0.25 * raw_index["mean"]


def test_a_model_that_names_images_by_their_path_still_finds_their_tracks(sim_survey):
    """COLMAP models written elsewhere may name images ``left/img_0001.png``; the survey's
    file is ``img_0001.png``: the tracks are found by the one model name with that file
    name, and an ambiguous or unknown one finds none."""
    tracks = read_tracks(sim_survey.survey / "sfm")
    first = tracks.names[0]
    moved = dataclasses.replace(tracks, names=tuple(f"left/{n}" for n in tracks.names))
    np.testing.assert_array_equal(moved.in_image(first, "fit"), tracks.in_image(first, "fit"))
    assert len(moved.in_image(first)) > 0 and moved.image_index(first) == 0
    twice = dataclasses.replace(tracks, names=(f"left/{first}", f"right/{first}",
                                               *tracks.names[2:]))
    assert twice.image_index(first) is None and len(twice.in_image(first)) == 0
    assert tracks.image_index("nothing.png") is None


def test_a_constant_image_set_is_refused_not_scored_zero(sim_survey):
    tracks = read_tracks(sim_survey.survey / "sfm")
    flat = TrackSamples.zeros(tracks.n_points)
    for name in tracks.names:
        flat.add(tracks, tracks.in_image(name), np.full((120, 160, 3), 0.4))
    with pytest.raises(ValueError, match="no spread"):
        track_inconsistency(flat)


def test_structure_kept_sees_haze_blur_speckle_and_flattening():
    import cv2

    rng = np.random.default_rng(1)
    base = cv2.GaussianBlur(rng.uniform(0.02, 0.6, (240, 320, 3)).astype(np.float32),
                            (0, 0), 2)
    lighting = np.linspace(0.5, 1.5, 320, dtype=np.float32)[None, :, None]
    assert structure_kept(base, base * lighting) > 0.97  # smooth lighting change: kept
    assert structure_kept(base, 0.3 * base + 0.5) < structure_kept(base, 0.8 * base + 0.05)
    blurred = cv2.GaussianBlur(base, (0, 0), 6)
    assert structure_kept(base, blurred) < 0.6
    speckled = base.copy()
    mask = rng.uniform(size=base.shape[:2]) < 0.05
    speckled[mask] = rng.choice([0.0, 1.0], size=(mask.sum(), 3))
    assert structure_kept(base, speckled) < 0.85
    assert structure_kept(base, np.full_like(base, 0.3)) == 0.0


@pytest.mark.slow
def test_exposure_from_a_chain_of_overlapping_frames_with_outliers():
    """A long sequence where each frame overlaps only its neighbours, 5% glints."""
    rng = np.random.default_rng(2)
    n_images, per_image = 40, 300
    truth = np.exp(rng.normal(0, 0.3, n_images))
    point, image = [], []
    for i in range(n_images):
        # points i*150 ... i*150+300: half shared with the next frame
        ids = np.arange(i * 150, i * 150 + per_image)
        point.append(ids)
        image.append(np.full(per_image, i))
    point, image = np.concatenate(point), np.concatenate(image)
    reflectance = rng.uniform(0.05, 0.4, point.max() + 1)
    y = reflectance[point] * truth[image] * np.exp(rng.normal(0, 0.02, len(point)))
    glint = rng.uniform(size=len(point)) < 0.05
    y[glint] *= 3.0
    values = np.clip(y[:, None] * np.ones(3), 0, 1.0)
    fit = fit_exposure(values, point, image, [f"i{k}" for k in range(n_images)])
    found = np.array([fit.gain(f"i{k}") for k in range(n_images)])
    expected = truth / np.exp(np.log(truth).mean())
    assert fit.source == "correspondences"
    np.testing.assert_allclose(found, expected, rtol=0.02)
    assert fit.spread == pytest.approx(expected.max() / expected.min(), rel=0.03)


def test_exposure_needs_every_image_recorded():
    assert exposure_from_values({"a": 0.01, "b": None}) is None
    fit = exposure_from_values({"a": 0.01, "b": 0.02, "c": 0.04})
    assert fit.gain("c") / fit.gain("a") == pytest.approx(4.0)
    assert np.prod([fit.gain(s) for s in "abc"]) == pytest.approx(1.0)


def test_choice_falls_back_to_exposure_only_when_nothing_beats_raw():
    raw = CandidateScore({"mean": 0.10}, 1.0)
    picks = {"none": CandidateScore({"mean": 0.105}, 1.0),
             "pixel": CandidateScore({"mean": 0.2}, 0.95),
             "attenuation": CandidateScore(None, 0.9, "no spread in channel R")}
    choice = choose_mode(raw, picks)
    assert (choice.chosen, choice.beats_raw) == ("none", False)
    assert "not below raw" in choice.reasons["pixel"]
    assert choice.reasons["attenuation"].startswith("cannot be scored")
    with pytest.raises(ValueError, match="none"):
        choose_mode(raw, {"pixel": picks["pixel"]})



def test_images_that_share_no_track_with_the_rest_keep_gain_one():
    rng = np.random.default_rng(4)
    point = np.concatenate([np.arange(0, 100), np.arange(0, 100),  # images 0, 1 linked
                            np.arange(1000, 1030), np.arange(1000, 1030)])  # 2, 3 apart
    image = np.repeat(np.arange(4), [100, 100, 30, 30])
    gains = np.array([1.0, 2.0, 4.0, 8.0])
    y = rng.uniform(0.05, 0.1, point.max() + 1)[point] * gains[image]
    fit = fit_exposure(y[:, None] * np.ones(3), point, image, list("abcd"))
    assert fit.gain("b") / fit.gain("a") == pytest.approx(2.0)
    assert set(fit.unconstrained) == {"c", "d"} and fit.gain("c") == 1.0


@pytest.mark.parametrize("power", [2.5, 0.3])
def test_the_fall_off_with_range_is_measured_and_kept_out_of_the_gains(power):
    """Strobe-like (d^-2.5) or sun-like (d^-0.3) lighting, frames from 1.5-3.5 m, fixed
    exposure: the fall-off is measured and neither set of gains takes it for exposure."""
    rng = np.random.default_rng(3)
    n_images, per_image = 30, 200
    altitude = rng.uniform(1.5, 3.5, n_images)
    point = np.concatenate([np.arange(i * 100, i * 100 + per_image) for i in range(n_images)])
    image = np.repeat(np.arange(n_images), per_image)
    d = altitude[image] * rng.uniform(0.9, 1.2, len(point))
    reflectance = rng.uniform(0.2, 0.8, point.max() + 1)
    y = 0.5 * reflectance[point] * d ** -power * np.exp(rng.normal(0, 0.01, len(d)))
    fit = fit_exposure(y[:, None] * np.ones(3), point, image,
                       [f"i{k}" for k in range(n_images)],
                       covariates=np.column_stack([np.log(d), d]), range_terms=(0, 1))
    assert fit.range_power == pytest.approx(power, abs=0.3)
    assert fit.range_constrained and fit.spread < 1.05
    if power > STROBE_POWER:  # strobe-like: no free gains (they would take the lighting)
        assert fit.free_gains == {} and fit.gain("i3", free=True) == fit.gain("i3")
    else:
        assert set(fit.free_gains) == set(fit.gains)
        assert ExposureFit(fit.free_gains).spread < 1.05
        assert fit.gain("i3", free=True) == fit.free_gains["i3"]


@pytest.mark.parametrize("auto", [False, True])
def test_an_auto_exposure_that_hides_the_fall_off_between_frames_is_measured(auto):
    """Strobe-like lighting (d^-2.5), frames from 1.5-3.5 m: at a fixed exposure the frames'
    own brightness falls as the tracks do; a camera exposing each frame to one mean level
    holds it flat, and frame_power shows it (the tracks' fall-off is the same)."""
    rng = np.random.default_rng(5)
    n_images, per_image = 30, 200
    altitude = rng.uniform(1.5, 3.5, n_images)
    point = np.concatenate([np.arange(i * 100, i * 100 + per_image) for i in range(n_images)])
    image = np.repeat(np.arange(n_images), per_image)
    d = altitude[image] * rng.uniform(0.9, 1.2, len(point))
    y = 0.5 * rng.uniform(0.2, 0.8, point.max() + 1)[point] * d ** -2.5
    if auto:  # each frame scaled to a mean of 0.2 (and 3% noise)
        frame_mean = np.bincount(image, y) / per_image
        y *= (0.2 / frame_mean * np.exp(rng.normal(0, 0.03, n_images)))[image]
    fit = fit_exposure(y[:, None] * np.ones(3), point, image,
                       [f"i{k}" for k in range(n_images)],
                       covariates=np.column_stack([np.log(d), d]), range_terms=(0, 1))
    assert fit.range_power == pytest.approx(2.5, abs=0.3)
    assert fit.frame_power == pytest.approx(0.0 if auto else 2.5, abs=0.3)
    assert ExposureFit.from_dict(fit.to_dict()).frame_power == pytest.approx(fit.frame_power)


def _frames(rng, n_images, per_image, power, *, field_angle, relief, frame_noise=0.0,
            altitudes=(1.5, 3.5)):
    """Tracks of a downward survey: each point seen by 3 consecutive frames from
    ``altitudes`` (m), at a field angle, over relief; brightness d^-power and lens vignetting in
    the squared distance from the image centre, with errors shared by a frame's
    observations (sunlight's caustics: a pattern over the frame that changes from frame
    to frame, ``frame_noise`` in log units)."""
    altitude = rng.uniform(*altitudes, n_images)
    point = np.concatenate([np.arange(i * per_image // 3, i * per_image // 3 + per_image)
                            for i in range(n_images)])
    image = np.repeat(np.arange(n_images), per_image)
    r2 = rng.uniform(0.0, 1.0, len(point))
    height = rng.uniform(-relief, relief, point.max() + 1)[point]
    d = (altitude[image] - height) * np.sqrt(1.0 + field_angle * r2)
    caustics = rng.normal(0, frame_noise, n_images)[image] * (r2 - 0.5)
    y = (0.3 * rng.uniform(0.2, 0.8, point.max() + 1)[point] * d ** -power
         * np.exp(-0.3 * r2 + rng.normal(0, 0.02, len(d)) + caustics))
    fit = fit_exposure(y[:, None] * np.ones(3), point, image,
                       [f"i{k}" for k in range(n_images)],
                       covariates=np.column_stack([np.log(d), d, r2]), range_terms=(0, 1))
    return fit


@pytest.mark.parametrize("power", [2.5, 0.3])
def test_the_fall_off_is_known_with_its_error_where_range_varies_on_its_own(power):
    """Relief and altitude change the range apart from the field angle: the fall-off's
    error is small and the evidence names the lighting."""
    fit = _frames(np.random.default_rng(7), 30, 150, power, field_angle=0.5, relief=0.4)
    assert fit.range_power == pytest.approx(power, abs=0.3)
    assert 0 < fit.range_power_error < 0.3
    assert fit.lighting_evidence == ("strobes" if power > STROBE_POWER else "none")
    assert "+/-" in fit.fall_off


def test_a_fall_off_the_views_cannot_measure_is_unclear_not_a_verdict():
    """A flat floor seen through a wide lens from one altitude, 20 frames under caustics:
    range is the field angle, which vignetting also follows. The error (or a fall-off no
    lighting gives) says so, and no lighting is claimed (on 20 sunlit real frames the point
    estimate moved from d^-1.2 to past d^-1.75 between SfM runs)."""
    for seed in range(5):
        fit = _frames(np.random.default_rng(seed), 20, 100, 0.3, field_angle=2.0,
                      relief=0.0, frame_noise=0.3, altitudes=(2.0, 2.05))
        assert fit.range_power_error > 0.5 or abs(fit.range_power) > MAX_STROBE_POWER
        assert fit.lighting_evidence == "unclear"
        assert not fit.held_by_camera
        assert fit.free_gains  # exposure-only gains kept: strobes are not shown


@pytest.mark.slow  # repeated surveys: about 5 s of CPU
def test_the_fall_off_error_covers_the_truth():
    """Over repeated surveys with per-frame errors, the truth lies within two standard
    errors of the fall-off about as often as it should (>= 85% of 40; 95% nominal)."""
    rng = np.random.default_rng(9)
    inside = []
    for _ in range(40):
        fit = _frames(rng, 15, 60, 2.0, field_angle=0.8, relief=0.15, frame_noise=0.05)
        inside.append(abs(fit.range_power - 2.0) < 2 * fit.range_power_error)
    assert np.mean(inside) >= 0.85


def test_exposure_fit_survives_its_serialisation():
    fit = ExposureFit({"a": 0.5, "b": 2.0}, "correspondences", 10, 0.1, (), 2.0, True, 2.2,
                      {"a": 0.6, "b": 1.6}, 1.1, 0.4)
    assert ExposureFit.from_dict(fit.to_dict()) == fit
    unmeasurable = dataclasses.replace(fit, range_power_error=float("inf"))
    assert ExposureFit.from_dict(json.loads(json.dumps(unmeasurable.to_dict()))) == unmeasurable
    assert unmeasurable.lighting_evidence == "unclear"
    assert ExposureFit.from_dict({**fit.to_dict(), "range_power_error": None}
                                 ).range_power_error == float("inf")
    old = {k: v for k, v in fit.to_dict().items() if k != "range_power_error"}
    assert ExposureFit.from_dict(old).lighting_evidence == "strobes"  # as models were read
    with pytest.raises(ValueError, match="finite and positive"):
        ExposureFit.from_dict({**fit.to_dict(), "free_gains": {"a": -1.0}})
