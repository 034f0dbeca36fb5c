"""File-level pipeline stages: ``fit``, ``correct`` and ``run`` on a survey folder.

The stages live in :mod:`seacolour.stages`, one module each (:mod:`~seacolour.stages.fit`,
:mod:`~seacolour.stages.correct`, :mod:`~seacolour.stages.run`); this module keeps the
names users, the CLI and the package namespace import from it (``seacolour.pipeline.
fit_survey`` ...), so that they do not change when a stage's insides move.
"""

from __future__ import annotations

from seacolour.layout import CORRECT_JOURNAL as JOURNAL
from seacolour.layout import RUN_JOURNAL
from seacolour.options import DEFAULT_BINS, DEFAULT_GRID, DEFAULT_SAMPLE, EXPOSURE_SOURCES
from seacolour.stages.correct import OUTPUT_ENCODINGS, OUTPUT_FORMATS, CorrectResult, correct_survey
from seacolour.stages.fit import FIT_MODES, MIN_IMAGES_PER_PIXEL, NO_SPREAD_STD, fit_survey
from seacolour.stages.run import RUN_MIN_IMAGES, RUN_MIN_VIEWS, RunResult, run_survey
from seacolour.stages.select import MAX_SCORE_IMAGES
from seacolour.stages.statistics import (
    PRIOR_IMAGES,
    StatsPass,
    sample_items,
    survey_outliers,
    survey_stats,
)

__all__ = ["DEFAULT_BINS", "DEFAULT_GRID", "DEFAULT_SAMPLE", "EXPOSURE_SOURCES", "FIT_MODES",
           "JOURNAL", "MAX_SCORE_IMAGES", "MIN_IMAGES_PER_PIXEL", "NO_SPREAD_STD",
           "OUTPUT_ENCODINGS", "OUTPUT_FORMATS", "PRIOR_IMAGES", "RUN_JOURNAL", "RUN_MIN_IMAGES",
           "RUN_MIN_VIEWS", "CorrectResult", "RunResult", "StatsPass", "correct_survey",
           "fit_survey", "run_survey", "sample_items", "survey_outliers", "survey_stats"]
