"""Tests of the stages' option objects (seacolour.options) and the shared checks."""

from __future__ import annotations

import dataclasses
import inspect

import numpy as np
import pytest

from seacolour import fit as fit_module
from seacolour import pipeline
from seacolour.checks import (
    check_choice,
    check_int,
    check_new_file,
    check_positive_int,
    check_target,
)
from seacolour.errors import SeacolourError
from seacolour.options import (
    DEFAULT_BINS,
    DEFAULT_GRID,
    DEFAULT_SAMPLE,
    PAPER_TARGET_MEAN,
    PAPER_TARGET_STD,
    ExecOptions,
    FitOptions,
)


def test_options_are_frozen_with_the_documented_defaults():
    fitting = FitOptions()
    assert (fitting.bins, fitting.grid, fitting.sample) == (32, 4, 200)
    assert (fitting.target_mean, fitting.target_std, fitting.seed) == (None, None, 0)
    assert (fitting.exposure, fitting.lighting) == ("auto", "auto")
    assert fitting.reject_outliers and not fitting.robust and fitting.rig is None
    assert (PAPER_TARGET_MEAN, PAPER_TARGET_STD) == (0.5, 0.16)
    with pytest.raises(dataclasses.FrozenInstanceError):
        fitting.bins = 8  # type: ignore[misc]
    execution = ExecOptions()
    assert (execution.scheduler, execution.workers, execution.strict) == (None, None, False)
    with pytest.raises(dataclasses.FrozenInstanceError):
        execution.strict = True  # type: ignore[misc]


@pytest.mark.parametrize("function", [pipeline.fit_survey, pipeline.run_survey])
def test_the_public_functions_take_the_options_defaults(function):
    # The keywords of the public functions are the option objects' fields, with the same
    # defaults (written once, in seacolour.options).
    signature = inspect.signature(function).parameters
    for field in dataclasses.fields(FitOptions):
        assert signature[field.name].default == field.default, field.name
    for name in ("scheduler", "workers", "strict", "progress"):
        assert signature[name].default == getattr(ExecOptions(), name)
    assert signature["options"].default == ExecOptions().image
    assert set(FitOptions().keywords()) | set(ExecOptions().keywords()) <= set(signature)


def test_the_paper_target_is_the_grey_world_default():
    for function in (fit_module.grey_world, fit_module.pixel_grey_world):
        parameters = inspect.signature(function).parameters
        assert parameters["target_mean"].default == PAPER_TARGET_MEAN
        assert parameters["target_std"].default == PAPER_TARGET_STD
    assert (DEFAULT_BINS, DEFAULT_GRID, DEFAULT_SAMPLE) == (32, 4, 200)


@pytest.mark.parametrize(("change", "message"), [
    ({"bins": 0}, "bins must be an integer >= 1, got 0"),
    ({"grid": 2.0}, "grid must be an integer >= 1, got 2.0"),
    ({"sample": True}, "sample must be an integer >= 1, got True"),
    ({"exposure": "flash"}, "exposure must be one of auto, exif, tracks, off, got 'flash'"),
    ({"lighting": "moon"}, "lighting must be one of auto, strobes, sun, both, got 'moon'"),
    ({"target_std": 0.0}, "target_std must be finite and > 0, got 0.0"),
    ({"target_mean": float("nan")}, "target_mean must be finite, got nan"),
])
def test_fit_options_are_checked_naming_the_bad_one(change, message):
    with pytest.raises(SeacolourError) as info:
        FitOptions(**change).checked()
    assert str(info.value) == message


def test_checked_normalises_the_sample():
    assert FitOptions(sample=np.int64(5)).checked().sample == 5
    assert type(FitOptions(sample=np.int64(5)).checked().sample) is int
    assert FitOptions(sample=None).checked().sample is None


def test_checks(tmp_path):
    assert check_int("n", np.int32(3), 2) == 3
    with pytest.raises(SeacolourError, match="n must be an integer >= 2, got 1"):
        check_int("n", 1, 2)
    with pytest.raises(SeacolourError, match="must be a positive integer, got False"):
        check_positive_int("height", False)
    assert check_choice("mode", "a", {"a": 1}) == "a"
    with pytest.raises(SeacolourError, match="mode must be one of a, b, got 'c'"):
        check_choice("mode", "c", ("a", "b"))
    assert check_target("0.4", 1) == (0.4, 1.0)
    with pytest.raises(SeacolourError, match="must be numbers"):
        check_target(None, 0.1)
    path = tmp_path / "model.npz"
    check_new_file(path, overwrite=False)
    path.write_bytes(b"")
    check_new_file(path, overwrite=True)
    with pytest.raises(SeacolourError, match="exists; pass overwrite=True"):
        check_new_file(path, overwrite=False)
