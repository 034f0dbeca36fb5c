"""Eq. 7's attenuation measured on SfM tracks (seacolour.exposure.attenuation_from_tracks)."""

from __future__ import annotations

import numpy as np
import pytest

from seacolour.errors import SeacolourError
from seacolour.exposure import TrackAttenuation, attenuation_from_tracks

B = np.array([0.45, 0.12, 0.09])
C = np.array([0.01, 0.02, 0.025])


def _tracks(rng, *, n_points=800, views=3, n_images=40, altitudes=(1.5, 3.5),
            albedo_follows_range=True, frame_noise=0.0, relief=0.6):
    """Tracks of a downward survey rendered with Eq. 7: each point seen by ``views`` frames
    from ``altitudes``, at a frame position under a vignetted, off-centre light, with
    backscatter; higher points (boulder tops, seen from closer) brighter when
    ``albedo_follows_range``; ``frame_noise``: a log gain error per frame (sunlight's
    flicker, exposure noise)."""
    altitude = rng.uniform(*altitudes, n_images)
    point = np.repeat(np.arange(n_points), views)
    image = np.concatenate([rng.choice(n_images, views, replace=False)
                            for _ in range(n_points)])
    height = rng.uniform(0.0, relief, n_points)
    xy = rng.uniform(-1.0, 1.0, (len(point), 2)) * [1.0, 0.75]
    d = (altitude[image] - height[point]) * np.sqrt(1.0 + 0.3 * (xy ** 2).sum(axis=1))
    albedo = rng.uniform(0.2, 0.6, n_points)
    if albedo_follows_range and relief > 0:  # tops 2x brighter than the floor
        albedo = albedo * (1.0 + height / relief)
    light = 0.9 * np.exp(-0.4 * (xy ** 2).sum(axis=1) + 0.2 * xy[:, 0])
    gain = np.exp(rng.normal(0.0, frame_noise, n_images))[image]
    clean = (light * albedo[point])[:, None] * np.exp(-B * d[:, None]) + C
    values = gain[:, None] * clean * rng.lognormal(0.0, 0.02, (len(point), 3))
    return values, point, image, d, xy


def test_tracks_measure_b_and_c_where_albedo_follows_range():
    """Brighter boulder tops seen from closer read as less attenuation in per-range grey
    world (the eq7 preset's b came out 30% low); on tracks each point's own albedo
    cancels: b within 5%, and c (pinned by the curvature of log(I - c) in range: well
    where b is large) within 20% in red."""
    values, point, image, d, xy = _tracks(np.random.default_rng(0))
    fit = attenuation_from_tracks(values, point, image, d, xy)
    assert np.allclose(fit.b, B, rtol=0.05)
    assert all(0.0 <= c < 0.05 for c in fit.offset)
    assert fit.offset[0] == pytest.approx(C[0], rel=0.2)
    assert min(fit.weights(0.01)) > 0.8 and min(fit.observations) > 0.9 * len(point)
    assert "+/-" in fit.describe()


def test_a_known_offset_is_used_as_given():
    values, point, image, d, xy = _tracks(np.random.default_rng(1))
    fit = attenuation_from_tracks(values, point, image, d, xy, offset=C)
    assert fit.offset == tuple(C)
    assert np.allclose(fit.b, B, rtol=0.03, atol=0.003)
    wrong = attenuation_from_tracks(values, point, image, d, xy, offset=(0.0, 0.0, 0.0))
    assert wrong.b[2] < 0.95 * B[2]  # backscatter taken for reflected light bends b


def test_exposure_gains_are_divided_out():
    rng = np.random.default_rng(2)
    values, point, image, d, xy = _tracks(rng)
    gains = np.exp(-rng.uniform(0.0, 0.5, image.max() + 1))[image]  # none clips
    fit = attenuation_from_tracks(values * gains[:, None], point, image, d, xy, gains=gains)
    plain = attenuation_from_tracks(values, point, image, d, xy)
    assert np.allclose(fit.b, plain.b, rtol=1e-6) and np.allclose(fit.offset, plain.offset)
    assert fit.b[0] == pytest.approx(B[0], rel=0.05)


@pytest.mark.slow  # repeated surveys: about 10 s of CPU
def test_the_error_of_b_covers_the_truth_under_frame_noise():
    """Each frame off by its own gain (5%): the truth lies within two standard errors of b
    about as often as it should (>= 80% of 30 per channel; 95% nominal)."""
    rng = np.random.default_rng(3)
    inside = []
    for _ in range(30):
        values, point, image, d, xy = _tracks(rng, n_points=500, n_images=25,
                                              frame_noise=0.05)
        fit = attenuation_from_tracks(values, point, image, d, xy, offset=C)
        inside.append(np.abs(np.array(fit.b) - B) < 2 * np.array(fit.error))
    assert np.mean(inside, axis=0).min() >= 0.8


def test_tracks_from_one_range_do_not_pin_b():
    """A flat floor from one altitude through a narrow lens: every view of a point is at
    the same range, nothing to measure b on; said by its error, not guessed."""
    values, point, image, d, xy = _tracks(np.random.default_rng(4), altitudes=(2.0, 2.001),
                                          relief=0.0, frame_noise=0.2)
    d = np.full_like(d, 2.0) + np.random.default_rng(5).normal(0, 1e-4, len(d))
    fit = attenuation_from_tracks(values, point, image, d, xy)
    assert max(fit.weights(0.02)) < 0.01


def test_too_few_images_leave_b_unknown():
    values, point, image, d, xy = _tracks(np.random.default_rng(6), n_images=40)
    keep = image < 2
    fit = attenuation_from_tracks(values[keep], point[keep], image[keep], d[keep], xy[keep])
    assert np.isnan(fit.b).all() and fit.observations == (0, 0, 0)
    assert fit.weights(1.0) == (0.0, 0.0, 0.0)


def test_shapes_are_checked():
    with pytest.raises(SeacolourError, match="values must be"):
        attenuation_from_tracks(np.zeros((4, 3)), np.zeros(4), np.zeros(4), np.ones(3),
                                np.zeros((4, 2)))


def test_weights_follow_the_errors_and_refuse_a_significantly_negative_b():
    fit = TrackAttenuation((0.4, -0.1, np.nan), (0.01, 0.01, 0.0), (0.0, 0.0, 0.0), (9, 9, 0))
    assert fit.weights(0.02) == pytest.approx((0.8, 0.0, 0.0))
    assert fit.weights(0.01) == pytest.approx((0.5, 0.0, 0.0))
    assert fit.weights(0.0) == (0.0, 0.0, 0.0)  # nothing weighs against a certain prior
    assert TrackAttenuation((0.4,) * 3, (0.0,) * 3, (0.0,) * 3, (9,) * 3).weights(0.01) == \
        (1.0, 1.0, 1.0)
    with pytest.raises(SeacolourError, match="prior_error must be >= 0, got -1"):
        fit.weights(-1)
