"""The options of the ``fit``, ``correct`` and ``run`` stages, as frozen objects.

The public functions (:func:`seacolour.pipeline.fit_survey`, :func:`~seacolour.pipeline.
run_survey`, :func:`~seacolour.pipeline.correct_survey`) and the command line take the options
as keywords, build these objects once and pass them down, so that each default is written
here only:

* :class:`FitOptions` - how the model is fitted (target, statistics, exposures, lighting);
* :class:`ExecOptions` - how the work runs (scheduler, workers, strictness, image reading,
  progress), which never changes a result.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, fields, replace
from typing import Any

from seacolour.checks import check_choice, check_int, check_target
from seacolour.fit import PAPER_TARGET_MEAN, PAPER_TARGET_STD
from seacolour.multiview import LIGHTINGS
from seacolour.progress import Progress
from seacolour.scheduler import Scheduler
from seacolour.survey.io import ImageOptions

__all__ = ["DEFAULT_BINS", "DEFAULT_GRID", "DEFAULT_SAMPLE", "EXPOSURE_SOURCES", "LIGHTINGS",
           "PAPER_TARGET_MEAN", "PAPER_TARGET_STD", "ExecOptions", "FitOptions"]

DEFAULT_GRID = 4
DEFAULT_BINS = 32
DEFAULT_SAMPLE = 200
#: Where per-image exposures come from (``auto``: EXIF if every image has it, else tracks).
EXPOSURE_SOURCES = ("auto", "exif", "tracks", "off")


@dataclass(frozen=True)
class FitOptions:
    """How a survey's model is fitted (the parameters of :func:`seacolour.pipeline.fit_survey`
    but the survey, mode and output).

    Parameters
    ----------
    target_mean, target_std : float or None
        Desired mean and standard deviation of every channel; None: the survey's own.
    bins, grid : int
        Range bins and pixel stride of the attenuation statistics.
    sample : int or None
        Statistics from a seeded random subsample of at most this many images (None: all).
    seed : int
        Seed of the subsample (and of the held-out tracks).
    robust : bool
        The robust per-pixel attenuation fit.
    exposure : {"auto", "exif", "tracks", "off"}
        Source of the per-image exposure normalisation.
    reject_outliers : bool
        Robust statistics for the paper's modes.
    lighting : {"auto", "strobes", "sun", "both"}
        Light terms of mode ``multiview``.
    rig : path-like or Rig or None
        Strobe rig of mode ``multiview``.
    """

    target_mean: float | None = None
    target_std: float | None = None
    bins: int = DEFAULT_BINS
    grid: int = DEFAULT_GRID
    sample: int | None = DEFAULT_SAMPLE
    seed: int = 0
    robust: bool = False
    exposure: str = "auto"
    reject_outliers: bool = True
    lighting: str = "auto"
    rig: str | os.PathLike | Any | None = None

    def checked(self) -> FitOptions:
        """These options once checked (before any survey file is read), ``sample`` as an
        ``int``; raises :class:`~seacolour.errors.SeacolourError` naming a bad one."""
        check_choice("lighting", self.lighting, LIGHTINGS)
        check_choice("exposure", self.exposure, EXPOSURE_SOURCES)
        check_int("bins", self.bins, 1)
        check_int("grid", self.grid, 1)
        self.check_target()
        sample = None if self.sample is None else check_int("sample", self.sample, 1)
        return replace(self, sample=sample)

    def keywords(self) -> dict[str, Any]:
        """These options as the keyword arguments of :func:`seacolour.pipeline.fit_survey`
        (and :func:`~seacolour.pipeline.run_survey`).

        >>> FitOptions(bins=16).keywords()["bins"]
        16
        """
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def check_target(self) -> None:
        """Check the target; a None part (the survey's own, known after the statistics
        pass) is checked as the paper's."""
        check_target(PAPER_TARGET_MEAN if self.target_mean is None else self.target_mean,
                     PAPER_TARGET_STD if self.target_std is None else self.target_std)


@dataclass(frozen=True)
class ExecOptions:
    """How a stage's work runs; no result depends on these (bit for bit).

    Parameters
    ----------
    scheduler : Scheduler or str or None
        Where the per-image jobs run (:mod:`seacolour.scheduler`; None: ``local``).
    workers : int or None
        Local workers.
    strict : bool
        Raise on an unreadable image or range map instead of skipping it with a warning.
    image : ImageOptions or None
        How to read the images.
    progress : callable or None
        ``progress(done, total)`` per image.
    """

    scheduler: Scheduler | str | None = None
    workers: int | None = None
    strict: bool = False
    image: ImageOptions | None = None
    progress: Progress | None = None

    def keywords(self) -> dict[str, Any]:
        """These options as the keyword arguments of the stage functions (``image`` is their
        ``options``).

        >>> sorted(ExecOptions(workers=2).keywords())
        ['options', 'progress', 'scheduler', 'strict', 'workers']
        """
        return {"scheduler": self.scheduler, "workers": self.workers, "strict": self.strict,
                "options": self.image, "progress": self.progress}
