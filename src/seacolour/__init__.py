"""seacolour: colour-consistent underwater survey imagery from the 3D structure of the scene.

Implements and extends

    Mitch Bryson, Matthew Johnson-Roberson, Oscar Pizarro and Stefan B. Williams,
    "Colour-Consistent Structure-from-Motion Models using Underwater Imagery",
    Robotics: Science and Systems VIII (RSS), Sydney, Australia, 2012.

The package reads like the pipeline: survey I/O (:mod:`seacolour.survey`) -> SfM and range
maps (:mod:`seacolour.sfm`, :mod:`seacolour.ranges`) -> statistics -> fitting -> correction
-> evaluation (:mod:`seacolour.evaluate`) -> report, with the CLI (:mod:`seacolour.cli`) a
thin layer on top.

The core public functions are reachable from the top level, for a script or a notebook::

    import seacolour

    model = seacolour.fit_survey("SURVEY", mode="attenuation")
    params = seacolour.load_model(model)
    image = seacolour.correct_image(seacolour.read_image(path), seacolour.read_range(rpath),
                                    params)

They are loaded on first use (PEP 562 module ``__getattr__``, as scikit-image does), so
``import seacolour`` stays cheap: no numba, dask or matplotlib until a name that needs them
is touched. The submodules hold the rest of the API and their own documentation; the names
here are the same objects, re-exported (``seacolour.fit_survey is
seacolour.pipeline.fit_survey``). ``docs/api.md`` walks through the in-memory API.
"""

from __future__ import annotations

import importlib
from importlib.metadata import PackageNotFoundError, version
from typing import TYPE_CHECKING

try:
    __version__ = version("seacolour")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

#: Public name -> the module that defines it, imported on first access. One table: the
#: TYPE_CHECKING imports below repeat it for type checkers and IDEs, and a test keeps the
#: two (and ``__all__``) equal.
_EXPORTS: dict[str, str] = {
    # stages, on a survey folder
    "fit_survey": "seacolour.pipeline",
    "correct_survey": "seacolour.pipeline",
    "run_survey": "seacolour.pipeline",
    "survey_stats": "seacolour.pipeline",
    "RunResult": "seacolour.pipeline",
    "CorrectResult": "seacolour.pipeline",
    "compute_ranges": "seacolour.ranges",
    "run_sfm": "seacolour.sfm.reconstruct",
    "evaluate_survey": "seacolour.evaluate",
    "consistency_survey": "seacolour.consistency",
    "texture_survey": "seacolour.texture",
    "write_report": "seacolour.report",
    "simulate_survey": "seacolour.simulate",
    "SimulationParams": "seacolour.simulate",
    "SimulationResult": "seacolour.simulate",
    # survey I/O
    "discover_survey": "seacolour.survey",
    "load_item": "seacolour.survey",
    "read_image": "seacolour.survey",
    "read_range": "seacolour.survey",
    "write_image": "seacolour.survey",
    "write_range": "seacolour.survey",
    "ImageOptions": "seacolour.survey",
    "Survey": "seacolour.survey",
    "SurveyItem": "seacolour.survey",
    "SurveyError": "seacolour.survey",
    # the array core: statistics, fits, correction, model files
    "SurveyStats": "seacolour.stats",
    "accumulate": "seacolour.stats",
    "range_bin_edges": "seacolour.stats",
    "fit_attenuation": "seacolour.fit",
    "grey_world": "seacolour.fit",
    "pixel_grey_world": "seacolour.fit",
    "AttenuationFit": "seacolour.fit",
    "fit_multiview": "seacolour.multiview",
    "read_rig": "seacolour.multiview",
    "fit_exposure": "seacolour.exposure",
    "ExposureFit": "seacolour.exposure",
    "CorrectionParams": "seacolour.correct",
    "correction_params": "seacolour.correct",
    "correct_image": "seacolour.correct",
    "load_model": "seacolour.model",
    "save_model": "seacolour.model",
    "model_summary": "seacolour.model",
    "inconsistency_index": "seacolour.evaluate",
    # plots, as Figures or files
    "draw_pixel_fits": "seacolour.plots",
    "draw_parameter_maps": "seacolour.plots",
    "draw_before_after": "seacolour.plots",
    "draw_histograms": "seacolour.plots",
    "draw_illumination": "seacolour.plots",
    "draw_exposure": "seacolour.plots",
    "sample_pixels": "seacolour.plots",
    "make_plots": "seacolour.plots",
    # modes, options, folder layouts
    "CorrectionMode": "seacolour.modes",
    "register_mode": "seacolour.modes",
    "get_mode": "seacolour.modes",
    "FitOptions": "seacolour.options",
    "ExecOptions": "seacolour.options",
    "SurveyLayout": "seacolour.layout",
    "RunLayout": "seacolour.layout",
    # errors
    "SeacolourError": "seacolour.errors",
}

#: Submodules reachable as attributes without importing them first (``seacolour.plots``).
_SUBMODULES = frozenset({
    "checks", "cli", "consistency", "correct", "correspondence", "errors", "evaluate",
    "exposure", "fit", "geometry", "guard", "journal", "layout", "model", "modes",
    "multiview", "options", "pipeline", "plots", "pointstats", "progress", "rangemap",
    "ranges", "report", "scheduler", "selection", "sfm", "simulate", "stages", "stats",
    "survey", "texture",
})

__all__ = [
    "AttenuationFit",
    "CorrectResult",
    "CorrectionMode",
    "CorrectionParams",
    "ExecOptions",
    "ExposureFit",
    "FitOptions",
    "ImageOptions",
    "RunLayout",
    "RunResult",
    "SeacolourError",
    "SimulationParams",
    "SimulationResult",
    "Survey",
    "SurveyError",
    "SurveyItem",
    "SurveyLayout",
    "SurveyStats",
    "__version__",
    "accumulate",
    "compute_ranges",
    "consistency_survey",
    "correct_image",
    "correct_survey",
    "correction_params",
    "discover_survey",
    "draw_before_after",
    "draw_exposure",
    "draw_histograms",
    "draw_illumination",
    "draw_parameter_maps",
    "draw_pixel_fits",
    "evaluate_survey",
    "fit_attenuation",
    "fit_exposure",
    "fit_multiview",
    "fit_survey",
    "get_mode",
    "grey_world",
    "inconsistency_index",
    "load_item",
    "load_model",
    "make_plots",
    "model_summary",
    "pixel_grey_world",
    "range_bin_edges",
    "read_image",
    "read_range",
    "read_rig",
    "register_mode",
    "run_sfm",
    "run_survey",
    "sample_pixels",
    "save_model",
    "simulate_survey",
    "survey_stats",
    "texture_survey",
    "write_image",
    "write_range",
    "write_report",
]


def __getattr__(name: str) -> object:
    """Import a public name's module on first access and cache the name here."""
    module = _EXPORTS.get(name)
    if module is not None:
        value = getattr(importlib.import_module(module), name)
    elif name in _SUBMODULES:
        value = importlib.import_module(f"{__name__}.{name}")
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    # Cached in the module's namespace: later lookups no longer reach __getattr__.
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__, *_SUBMODULES})


if TYPE_CHECKING:  # what the lazy table resolves to, spelled out for type checkers
    from seacolour.consistency import consistency_survey
    from seacolour.correct import CorrectionParams, correct_image, correction_params
    from seacolour.errors import SeacolourError
    from seacolour.evaluate import evaluate_survey, inconsistency_index
    from seacolour.exposure import ExposureFit, fit_exposure
    from seacolour.fit import AttenuationFit, fit_attenuation, grey_world, pixel_grey_world
    from seacolour.layout import RunLayout, SurveyLayout
    from seacolour.model import load_model, model_summary, save_model
    from seacolour.modes import CorrectionMode, get_mode, register_mode
    from seacolour.multiview import fit_multiview, read_rig
    from seacolour.options import ExecOptions, FitOptions
    from seacolour.pipeline import (
        CorrectResult,
        RunResult,
        correct_survey,
        fit_survey,
        run_survey,
        survey_stats,
    )
    from seacolour.plots import (
        draw_before_after,
        draw_exposure,
        draw_histograms,
        draw_illumination,
        draw_parameter_maps,
        draw_pixel_fits,
        make_plots,
        sample_pixels,
    )
    from seacolour.ranges import compute_ranges
    from seacolour.report import write_report
    from seacolour.sfm.reconstruct import run_sfm
    from seacolour.simulate import SimulationParams, SimulationResult, simulate_survey
    from seacolour.stats import SurveyStats, accumulate, range_bin_edges
    from seacolour.survey import (
        ImageOptions,
        Survey,
        SurveyError,
        SurveyItem,
        discover_survey,
        load_item,
        read_image,
        read_range,
        write_image,
        write_range,
    )
    from seacolour.texture import texture_survey
