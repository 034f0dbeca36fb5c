"""The streaming statistics pass over a survey's images (the ``fit`` stage's one pass).

:func:`survey_stats` cuts the images into fixed jobs, each accumulating its own
:class:`~seacolour.stats.SurveyStats`, merged by a left fold on the scheduler, so the
statistics are bit for bit the same on every scheduler; with robust statistics a first,
smaller pass (:func:`survey_outliers`) sets the outlier bounds.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from seacolour.checks import check_int
from seacolour.errors import SeacolourError
from seacolour.exposure import ExposureFit
from seacolour.options import DEFAULT_BINS, DEFAULT_GRID
from seacolour.progress import Progress
from seacolour.scheduler import Scheduler, job_chunks
from seacolour.stages.common import _image_size, _load
from seacolour.stats import (
    OutlierBounds,
    OutlierPrior,
    SurveyStats,
    accumulate,
    accumulate_prior,
    merge,
    merge_priors,
    outlier_bounds,
    range_bin_edges,
)
from seacolour.survey import ImageOptions, SurveyError, SurveyItem, UnreadableFileError, read_range

_EDGE_SAMPLE = 24  # range maps read to choose the bin edges
#: Images read for the outlier prior of robust statistics (evenly spread over the survey):
#: its bounds need quartiles per region and range bin, not tails, and 50 images give
#: hundreds of samples per region and bin even at 340x256 (a quarter of the 200-image
#: statistics pass's reads).
PRIOR_IMAGES = 50


def sample_items(items: Sequence[SurveyItem], sample: int | None, seed: int
                 ) -> list[SurveyItem]:
    """A seeded random subset of ``sample`` images (all when ``sample`` is None or larger).

    The subset keeps survey order, so the statistics pass reads files in order.
    """
    if sample is None or sample >= len(items):
        return list(items)
    pick = np.random.default_rng(seed).choice(len(items), size=sample, replace=False)
    return [items[i] for i in sorted(pick)]


@dataclass
class StatsPass:
    """What one statistics pass gathered.

    Attributes
    ----------
    stats : SurveyStats
    skipped : list of str
        One message per image left out because it (or its range map) cannot be read.
    observations : list
        With an ``observer``, what it returned for each image, in survey order.
    """

    stats: SurveyStats
    skipped: list[str] = field(default_factory=list)
    observations: list = field(default_factory=list)


def _stats_job(items: Sequence[SurveyItem], size: tuple[int, int], edges: np.ndarray,
               grid: int, options: ImageOptions | None, strict: bool,
               observer: Callable | None, exposure: ExposureFit | None,
               outliers: OutlierBounds | None = None) -> StatsPass:
    part = StatsPass(SurveyStats.empty(size[0], size[1], edges, grid=grid, outliers=outliers))
    for item in items:
        gain = 1.0 if exposure is None else exposure.gain(item.stem)
        loaded = _load(item, options, size, strict, gain)
        if isinstance(loaded, str):
            part.skipped.append(loaded)
            continue
        accumulate(part.stats, *loaded)
        if observer is not None:
            part.observations.append(observer(item.stem, *loaded))
    return part


def _prior_job(items: Sequence[SurveyItem], size: tuple[int, int], edges: np.ndarray,
               options: ImageOptions | None, strict: bool, exposure: ExposureFit | None
               ) -> OutlierPrior:
    prior = OutlierPrior.empty(size[0], size[1], edges)
    for item in items:
        gain = 1.0 if exposure is None else exposure.gain(item.stem)
        loaded = _load(item, options, size, strict, gain)
        if not isinstance(loaded, str):  # skipped: the statistics pass reports it
            accumulate_prior(prior, *loaded)
    return prior


def _merge_priors(a: OutlierPrior, b: OutlierPrior) -> OutlierPrior:
    return merge_priors(a, b, inplace=True)  # each partial feeds one merge (_merge_passes)


def survey_outliers(items: Sequence[SurveyItem], size: tuple[int, int], edges: np.ndarray, *,
                    options: ImageOptions | None = None, scheduler: Scheduler | None = None,
                    strict: bool = False, exposure: ExposureFit | None = None,
                    prior_images: int = PRIOR_IMAGES) -> OutlierBounds | None:
    """The outlier bounds of robust statistics, from up to ``prior_images`` of ``items``.

    The first of the two mergeable passes of :mod:`seacolour.stats` (outlier prior, then
    statistics of the accepted samples), on images evenly spread over the survey; None
    when none of them can be read.
    """
    prior_images = check_int("prior_images", prior_images, 1)
    scheduler = Scheduler.of(scheduler)
    pick = np.unique(np.linspace(0, len(items) - 1, min(prior_images, len(items))).round()
                     .astype(np.int64))
    chosen = [items[i] for i in pick]
    jobs = [[chosen[i] for i in job] for job in job_chunks(len(chosen), least=8)]
    prior = scheduler.reduce(_prior_job, jobs, _merge_priors,
                             shared=(size, edges, options, bool(strict), exposure),
                             weights=[len(job) for job in jobs], split_every=None)
    return outlier_bounds(prior) if prior.hist_all.any() else None


def _merge_passes(a: StatsPass, b: StatsPass) -> StatsPass:
    # In place: every partial feeds exactly one merge of the scheduler's tree, and a task
    # that is rerun (a lost worker) recomputes its inputs, so nothing is counted twice.
    return StatsPass(merge(a.stats, b.stats, inplace=True), a.skipped + b.skipped,
                     a.observations + b.observations)


def survey_stats(items: Sequence[SurveyItem], *, bins: int = DEFAULT_BINS,
                 grid: int = DEFAULT_GRID, options: ImageOptions | None = None,
                 scheduler: Scheduler | str | None = None, workers: int | None = None,
                 strict: bool = False, observer: Callable | None = None,
                 exposure: ExposureFit | None = None,
                 progress: Progress | None = None,
                 reject_outliers: bool = False) -> StatsPass:
    """One streaming statistics pass over survey images (memory independent of their number).

    The images are cut into jobs (:func:`~seacolour.scheduler.job_chunks`); each job
    accumulates its own :class:`~seacolour.stats.SurveyStats` and the partial statistics
    are merged in job order by a left fold on the workers
    (:meth:`~seacolour.scheduler.Scheduler.reduce`), so the result is bit for bit the same
    on every scheduler and about one partial per worker is alive at a time.

    Parameters
    ----------
    items : sequence of SurveyItem
        The images (and range maps) to accumulate.
    bins : int
        Range bins; the edges span robust percentiles of up to 24 range maps.
    grid : int
        Grid stride of the range-binned statistics (see :class:`~seacolour.stats.SurveyStats`).
    options : ImageOptions, optional
        How to read the images.
    scheduler : Scheduler or str, optional
        Where the jobs run (see :mod:`seacolour.scheduler`; default ``local``).
    workers : int, optional
        Local workers (default :func:`~seacolour.scheduler.default_workers`).
    strict : bool
        Raise on an image or range map that cannot be read, instead of skipping it.
    observer : callable, optional
        ``observer(stem, image, ranges)`` called on every image read (e.g. a
        :class:`~seacolour.multiview.SurfaceObserver`): what it returns is collected in
        ``observations``, so that a calibration needs no pass of its own.
    exposure : ExposureFit, optional
        Per-image exposure factors: each image is divided by its own before it is counted.
    progress : callable, optional
        ``progress(done, total)`` in images, as jobs finish.
    reject_outliers : bool
        Robust statistics (:mod:`seacolour.stats`): first an outlier prior from up to
        :data:`PRIOR_IMAGES` images (:func:`survey_outliers`), then the pass counts only
        the pixels inside its bounds, so marine snow, fish and glints do not bias the
        moments of grey world and the attenuation fit.

    Returns
    -------
    StatsPass
        The statistics and the messages of the skipped images.
    """
    if not items:
        raise SeacolourError("items must hold at least one image")
    bins = check_int("bins", bins, 1)
    grid = check_int("grid", grid, 1)
    scheduler = Scheduler.of(scheduler, workers)
    size = _image_size(items, options, strict)
    with_range = [item for item in items if item.range is not None]
    edges = None
    if with_range:
        step = max(1, len(with_range) // _EDGE_SAMPLE)
        maps = []
        for item in with_range[::step][:_EDGE_SAMPLE]:
            try:
                maps.append(read_range(item.range)[::4, ::4])
            except UnreadableFileError:
                if strict:
                    raise
        if maps and any(np.isfinite(m).any() for m in maps):
            edges = range_bin_edges(maps)
            if bins != len(edges) - 1:
                edges = np.linspace(edges[0], edges[-1], bins + 1)
    if edges is None:
        edges = np.linspace(0.0, 1.0, bins + 1)  # unused: no image has a range map
    outliers = (survey_outliers(items, size, edges, options=options, scheduler=scheduler,
                                strict=strict, exposure=exposure)
                if reject_outliers else None)
    # Jobs of >= 32 images: each merge adds two full statistics (300 MB at 1360x1024).
    jobs = [[items[i] for i in job] for job in job_chunks(len(items), least=32)]
    # A left fold: each partial holds full-size statistics (300 MB at 1360x1024), and the
    # fold keeps about one per worker alive whatever the number of images.
    result = scheduler.reduce(_stats_job, jobs, _merge_passes,
                              shared=(size, edges, grid, options, bool(strict), observer,
                                      exposure, outliers),
                              weights=[len(job) for job in jobs], progress=progress,
                              split_every=None)
    if result.stats.n_images == 0:
        raise SurveyError(f"{items[0].image.parent}: none of the {len(items)} images can be "
                          f"read (first: {result.skipped[0]})")
    return result
