"""Tests of the correction-mode registry (seacolour.modes)."""

from __future__ import annotations

from typing import get_args

import numpy as np
import pytest
from numpy.testing import assert_array_equal

import seacolour
from seacolour.errors import SeacolourError
from seacolour.modes import (
    MODES,
    PAPER_MODES,
    CorrectionMode,
    FitModeName,
    ModeName,
    get_mode,
    range_modes,
    register_mode,
    unregister_mode,
)
from seacolour.stats import global_moments
from seacolour.survey.io import read_image

# --- a toy mode: one registry entry plus these two functions, nothing else --------------

TOY_LEVEL = 0.4


def fit_constant_gain(stats) -> dict:
    """One gain per channel mapping the survey's mean to TOY_LEVEL."""
    mean, _ = global_moments(stats)
    return {"gain": [float(TOY_LEVEL / m) for m in mean]}


def apply_constant_gain(image, ranges, params, out, mu_y, sigma_y, rays, stem):
    gain = np.asarray(params.mode_params["constant"]["gain"], dtype=np.float32)
    np.clip(np.nan_to_num(image * gain, nan=0.0), 0.0, 1.0, out=out)
    return out


TOY = CorrectionMode("constant", "a constant gain per channel", "a test's toy",
                     apply_constant_gain, models_lighting=False, fit=fit_constant_gain,
                     fitted="the survey's mean per channel")


@pytest.fixture
def toy_mode():
    register_mode(TOY)
    try:
        yield TOY
    finally:
        unregister_mode(TOY.name)


def test_a_registered_mode_is_fitted_saved_loaded_and_applied(toy_mode, survey, tmp_path):
    model = seacolour.fit_survey(survey, mode="constant", out=tmp_path / "model.npz",
                                 exposure="off")
    params = seacolour.load_model(model)
    assert params.mode == "constant" and params.fit is None and params.multiview is None
    gain = params.mode_params["constant"]["gain"]
    assert len(gain) == 3 and all(g > 0 for g in gain)
    result = seacolour.correct_survey(survey, model, tmp_path / "out", fmt="tif16")
    assert len(result.written) == len(list((survey / "images").iterdir()))
    raw = read_image(sorted((survey / "images").iterdir())[0])
    written = read_image(result.written[0])
    expected = np.clip(raw * np.asarray(gain, dtype=np.float32), 0.0, 1.0)
    assert np.abs(written - expected).max() < 2e-5  # a 16-bit file's rounding
    # the image function applies it in memory as well
    assert_array_equal(seacolour.correct_image(raw, None, params), expected)
    assert seacolour.model_summary(params)["mode_params"]["constant"]["gain"] == gain


@pytest.mark.slow  # fits every candidate mode: about 4 s of CPU
def test_auto_scores_a_registered_mode(toy_mode, survey, tmp_path):
    params = seacolour.load_model(seacolour.fit_survey(survey, out=tmp_path / "m.npz"))
    assert "constant" in params.selection["candidates"]
    assert "constant" in params.mode_params


def test_a_model_of_an_unregistered_mode_is_refused(survey, tmp_path):
    register_mode(TOY)
    try:
        model = seacolour.fit_survey(survey, mode="constant", out=tmp_path / "m.npz",
                                     exposure="off")
    finally:
        unregister_mode("constant")
    with pytest.raises(SeacolourError, match="mode"):
        seacolour.load_model(model)
    with pytest.raises(SeacolourError, match="mode must be one of auto, none, greyworld"):
        seacolour.fit_survey(survey, mode="constant", out=tmp_path / "n.npz")


def test_the_builtin_modes_and_their_needs():
    assert tuple(MODES)[:5] == get_args(ModeName)
    assert get_args(FitModeName) == ("auto", *get_args(ModeName))
    assert PAPER_MODES == ("greyworld", "pixel", "attenuation")
    assert range_modes() == ("attenuation", "multiview")
    assert [m for m in MODES if MODES[m].needs_fit] == ["attenuation"]
    assert [m for m in MODES if MODES[m].needs_geometry] == ["multiview"]
    assert [m for m in MODES if not MODES[m].models_lighting] == ["none", "greyworld"]
    references = {m: MODES[m].reference for m in PAPER_MODES}
    assert references == {"greyworld": "Eq. 8-14", "pixel": "Eq. 15-17",
                          "attenuation": "Eq. 18-22"}
    assert MODES["multiview"].reference == "beyond the paper"
    assert all(MODES[m].label and MODES[m].fitted for m in MODES)


def test_the_registry_refuses_bad_entries():
    with pytest.raises(SeacolourError, match="mode must be one of none, greyworld"):
        get_mode("nope")
    with pytest.raises(SeacolourError, match="already registered"):
        register_mode(MODES["pixel"])
    with pytest.raises(SeacolourError, match="built in"):
        unregister_mode("pixel")
    with pytest.raises(SeacolourError, match="identifier other than 'auto'"):
        register_mode(CorrectionMode("auto", "", "", apply_constant_gain))
    with pytest.raises(SeacolourError, match="CorrectionMode"):
        register_mode("pixel")  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        MODES["x"] = MODES["pixel"]  # type: ignore[index]
    assert "constant" not in MODES
