"""Ranges in model units: the paper's attenuation mode does not depend on the range unit."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from seacolour.model import load_model
from seacolour.pipeline import correct_survey, fit_survey
from seacolour.stages import fit as fit_stage
from seacolour.survey import discover_survey, read_image, read_range, write_range


@pytest.mark.slow  # two fits and corrections of a 24-image survey each: about 3 s of CPU
@pytest.mark.parametrize("k", [4.7, 0.05])
def test_ranges_in_model_units_give_the_same_images(sim_survey_eq7, tmp_path, k):
    """All ranges x k (an SfM model's unit): through fit_survey, the same corrected images.

    The fit's defaults (the upper bound on b, the least spread of range) are ratios to the
    survey's mean range, and the range-map filling (depth edges, holes) is relative too, so
    b scales by 1/k and nothing else changes (with k = 0.05, b in 1/unit is well above
    the 5/m that bounded it in metres).
    """
    source = sim_survey_eq7.survey
    scaled = tmp_path / "units"
    shutil.copytree(source, scaled, ignore=shutil.ignore_patterns("ranges", "seacolour"))
    for item in discover_survey(source).items:
        write_range(scaled / "ranges" / item.range.name, read_range(item.range) * np.float32(k))
    outputs = {}
    fits = {}
    for name, root in (("metres", source), ("units", scaled)):
        model = fit_survey(root, mode="attenuation", out=tmp_path / f"{name}.npz")
        fits[name] = load_model(model).fit
        correct_survey(root, model, tmp_path / name)
        outputs[name] = np.stack([read_image(p) for p in sorted((tmp_path / name).iterdir())
                                  if p.suffix == ".png"])
    metres, units = fits["metres"], fits["units"]
    assert metres.fitted.mean() > 0.9 and units.options["share"] == "image"
    np.testing.assert_allclose(units.edges, metres.edges * k, rtol=1e-5)
    np.testing.assert_allclose(units.b, metres.b / k, rtol=2e-3)
    np.testing.assert_allclose(units.options["b_bounds"][1], metres.options["b_bounds"][1] / k,
                               rtol=1e-5)
    for name in ("a_star", "c", "sigma_r"):
        np.testing.assert_allclose(getattr(units, name), getattr(metres, name), rtol=2e-3,
                                   atol=1e-5)
    assert len(outputs["metres"]) == len(discover_survey(source).items)
    # 16-bit outputs: equal to a few steps of 1/65535.
    assert np.abs(outputs["units"] - outputs["metres"]).max() < 2e-4


def test_attenuation_is_measured_on_the_tracks_where_they_pin_it(sim_survey_eq7, tmp_path):
    """On the Eq. 7 survey, boulder tops seen from closer make per-range grey world read b
    low; the SfM tracks, where each point's albedo cancels, pin b to a small error and
    disagree with grey world by far more, so b and c are nearly the tracks'
    (inverse-variance weights, grey world's error at least the disagreement), b nearer
    the truth; the model records what both measured."""
    truth = np.array(json.loads((sim_survey_eq7.truth / "params.json").read_text())
                     ["eq7"]["b"])
    tracked = load_model(fit_survey(sim_survey_eq7.survey, mode="attenuation",
                                    out=tmp_path / "tracks.npz")).fit
    record = tracked.options["b_tracks"]
    weight = np.array(record["weight"])
    assert (weight > 0.5).all() and (weight < 1).all()
    assert weight[1:].min() > 0.9  # G, B: grey world's b 2-4x the truth, the tracks' near it
    for known, mine, grey in (("b_known", "b", "grey_world_b"), ("c_known", "c", "grey_world_c")):
        expected = weight * np.array(record[mine]) + (1 - weight) * np.array(record[grey])
        assert tracked.options[known] == pytest.approx(expected.tolist())
    b_tracks, b_grey = tracked.b.reshape(-1, 3)[0], np.array(record["grey_world_b"])
    assert np.abs(b_tracks / truth - 1).max() < 0.2
    assert np.abs(b_tracks - truth).sum() < 0.5 * np.abs(b_grey - truth).sum()


def test_channels_the_tracks_pin_loosely_are_named_with_both_errors():
    """A channel where the tracks weigh less than half is named with both errors; one where
    grey world fell back as well is named as pinned by neither; well-pinned ones are not."""
    from types import SimpleNamespace

    from seacolour.stats import SurveyStats

    stats = SurveyStats.empty(4, 5, [1.0, 2.0, 3.0])
    tracks = {"b": [0.4, 0.2, 0.1], "error": [0.001, 0.03, 0.04], "weight": [0.99, 0.1, 0.05],
              "grey_world_b": [0.3, 0.25, None], "grey_world_error": [0.1, 0.01, 0.01]}
    fit = SimpleNamespace(options={"b_tracks": tracks})
    notes = " ".join(fit_stage._assumptions(stats, None, "attenuation", fit))
    assert ("pin the attenuation b less well than per-range grey world: G +/- 0.03 against "
            "+/- 0.01 (weight 10%); there b leans") in notes
    assert "neither the SfM tracks nor per-range grey world pin the attenuation b of B " \
           "(tracks +/- 0.04)" in notes
    assert "R +/-" not in notes
    assert "attenuation b" not in " ".join(fit_stage._assumptions(stats, None, "pixel", fit))


def test_the_tracks_samples_ride_along_the_statistics_pass(sim_survey_eq7, tmp_path,
                                                           monkeypatch):
    """Exposure not fitted on the tracks (here: off; or from EXIF): the attenuation's track
    samples come from the statistics pass, no read of their own, with the same result as
    that read gives."""
    survey = sim_survey_eq7.survey
    exposure = fit_stage._exposure

    def read_first(found, tracks, samples, source):  # the tracks read, as for the exposure
        samples()
        return exposure(found, tracks, samples, source)

    with monkeypatch.context() as patch:
        patch.setattr(fit_stage, "_exposure", read_first)
        read = load_model(fit_survey(survey, mode="attenuation", exposure="off",
                                     out=tmp_path / "read.npz")).fit.options["b_tracks"]

    def no_read(*args, **kwargs):
        raise AssertionError("the tracks' samples were read in a pass of their own")

    monkeypatch.setattr(fit_stage, "_track_samples", no_read)
    ridden = load_model(fit_survey(survey, mode="attenuation", exposure="off",
                                   out=tmp_path / "ridden.npz")).fit.options["b_tracks"]
    assert ridden["observations"] == read["observations"]
    assert ridden["b"] == pytest.approx(read["b"], rel=1e-6)
    assert ridden["weight"] == pytest.approx(read["weight"], rel=1e-6)
