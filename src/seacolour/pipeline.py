"""File-level pipeline stages: ``fit``, ``correct`` and ``run`` on a survey folder.

Each stage takes paths and returns the paths or objects the next stage takes, so the same
pipeline runs from Python and from the CLI (a thin layer over this module). The array work
is in :mod:`seacolour.stats`, :mod:`seacolour.fit` and :mod:`seacolour.correct`; this module
only reads, schedules and writes.

Parallelism: every per-image loop runs on a :class:`~seacolour.scheduler.Scheduler` (a
local thread pool by default, or Dask's schedulers and clusters). The statistics pass cuts
the images into fixed jobs, each with its own :class:`~seacolour.stats.SurveyStats`, merged
by a fixed tree; the per-pixel fit runs in bands of rows; ``correct`` is one job per image.
Results are bit for bit the same on every scheduler.

Faults: an image (or range map) that cannot be decoded is skipped with a warning naming it
and listed in the model (``survey.skipped``) or in the correction's job journal, unless
``strict``. ``correct`` resumes an interrupted run of the same job (:mod:`seacolour.journal`);
``run`` checks every input before it writes and resumes stage by stage (its own journal,
:data:`RUN_JOURNAL`, and ``correct``'s for the images).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from seacolour.correct import (
    MODES,
    PAPER_MODES,
    RANGE_MODES,
    CorrectionParams,
    correct_image,
    correction_params,
)
from seacolour.correspondence import (
    Tracks,
    TrackSamples,
    read_tracks,
    sample_box,
    structure_kept,
    track_inconsistency,
)
from seacolour.errors import SeacolourError
from seacolour.exposure import ExposureFit, exposure_from_values, fit_exposure
from seacolour.fit import check_target, fit_attenuation
from seacolour.guard import OutputPathError, check_output, check_output_folder, output_lock
from seacolour.journal import Journal, file_digest, fingerprint
from seacolour.model import MODEL_NAME, load_model, model_bytes, save_model
from seacolour.progress import Progress
from seacolour.scheduler import Scheduler, job_chunks
from seacolour.selection import CandidateScore, choose_mode
from seacolour.stats import (
    OutlierBounds,
    OutlierPrior,
    SurveyStats,
    accumulate,
    accumulate_prior,
    global_moments,
    merge,
    merge_priors,
    outlier_bounds,
    range_bin_edges,
)
from seacolour.survey import (
    ImageOptions,
    Survey,
    SurveyError,
    SurveyItem,
    UnreadableFileError,
    discover_survey,
    load_item,
    read_range,
)
from seacolour.survey.io import (
    ENCODINGS,
    IMAGE_FORMATS,
    image_encoding,
    image_size,
    range_size,
    read_image,
    write_image,
)

log = logging.getLogger(__name__)

DEFAULT_GRID = 4
DEFAULT_BINS = 32
DEFAULT_SAMPLE = 200
#: What ``fit`` and ``run`` accept as a mode: every correction mode, or ``auto``.
FIT_MODES = ("auto", *MODES)
#: Where per-image exposures come from (``auto``: EXIF if every image has it, else tracks).
EXPOSURE_SOURCES = ("auto", "exif", "tracks", "off")
MAX_SCORE_IMAGES = 60  # images corrected per candidate to score --mode auto
MIN_IMAGES_PER_PIXEL = 100  # the per-pixel statistics' own assumption (paper: hundreds)
_EDGE_SAMPLE = 24  # range maps read to choose the bin edges
#: Images read for the outlier prior of robust statistics (evenly spread over the survey):
#: its bounds need quartiles per region and range bin, not tails, and 50 images give
#: hundreds of samples per region and bin even at 340x256 (a quarter of the 200-image
#: statistics pass's reads).
PRIOR_IMAGES = 50


def _check_int(name: str, value: object, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise SeacolourError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


def sample_items(items: Sequence[SurveyItem], sample: int | None, seed: int
                 ) -> list[SurveyItem]:
    """A seeded random subset of ``sample`` images (all when ``sample`` is None or larger).

    The subset keeps survey order, so the statistics pass reads files in order.
    """
    if sample is None or sample >= len(items):
        return list(items)
    pick = np.random.default_rng(seed).choice(len(items), size=sample, replace=False)
    return [items[i] for i in sorted(pick)]


def _image_size(items: Sequence[SurveyItem], options: ImageOptions | None,
                strict: bool = True) -> tuple[int, int]:
    """The survey's image size, from the first image that decodes (``strict``: the first)."""
    for item in items:
        try:
            return read_image(item.image, options).shape[:2]
        except UnreadableFileError:
            if strict:
                raise
    raise SurveyError(f"{items[0].image.parent}: no image of the survey can be read")


def _check_size(item: SurveyItem, image: np.ndarray, size: tuple[int, int]) -> None:
    if image.shape[:2] != size:
        raise SurveyError(f"{item.image}: image is {image.shape[1]}x{image.shape[0]} but the "
                          f"survey's images are {size[1]}x{size[0]}")


def _load(item: SurveyItem, options: ImageOptions | None, size: tuple[int, int],
          strict: bool, gain: float = 1.0) -> tuple[np.ndarray, np.ndarray | None] | str:
    """The item's image (divided by its exposure ``gain``) and range map, or (not
    ``strict``) why a file of it cannot be read."""
    try:
        image, ranges = load_item(item, options)
    except UnreadableFileError as exc:
        if strict:
            raise
        return str(exc)
    _check_size(item, image, size)
    if gain != 1.0:
        image = image / np.float32(gain)
    return image, ranges


def _warn_skipped(skipped: Sequence[str], stage: str) -> None:
    for message in skipped:
        log.warning("%s: skipped an unreadable file: %s", stage, message)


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
    prior_images = _check_int("prior_images", prior_images, 1)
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
    bins = _check_int("bins", bins, 1)
    grid = _check_int("grid", grid, 1)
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


def _check_new_file(path: Path, overwrite: bool) -> None:
    if path.exists() and not overwrite:
        raise SeacolourError(f"{path} exists; pass overwrite=True (--overwrite) to replace it")


def fit_survey(survey: str | os.PathLike, *, mode: str = "auto",
               out: str | os.PathLike | None = None, target_mean: float | None = None,
               target_std: float | None = None, bins: int = DEFAULT_BINS,
               grid: int = DEFAULT_GRID,
               sample: int | None = DEFAULT_SAMPLE, seed: int = 0,
               options: ImageOptions | None = None,
               scheduler: Scheduler | str | None = None, workers: int | None = None,
               strict: bool = False, rig: str | os.PathLike | None = None,
               robust: bool = False, exposure: str = "auto", overwrite: bool = False,
               progress: Progress | None = None, reject_outliers: bool = True,
               lighting: str = "auto") -> Path:
    """Fit a survey's correction model and write it (the ``fit`` stage).

    Parameters
    ----------
    survey : path-like
        Survey folder (the survey folder contract).
    mode : {"auto", "none", "greyworld", "pixel", "attenuation", "multiview"}
        ``auto`` (default) fits every applicable mode and keeps the one with the lowest
        inconsistency on held-out SfM tracks that keeps image structure, or ``none``
        without exposure normalisation (the raw images) when no mode beats the raw images
        (:mod:`seacolour.selection`; the model records every candidate's scores). Or
        one mode: exposure normalisation only (``none``), per-channel grey-world
        (Eq. 8-14), per-pixel grey-world (Eq. 15-17), per-pixel and range (Eq. 18-22), or
        the physical model calibrated from cross-view
        correspondences (:mod:`seacolour.multiview`; needs ``sfm/`` and a mesh; the same
        single pass over the images gathers them).
    out : path-like, optional
        Model file; default ``SURVEY/seacolour/model.npz``.
    target_mean, target_std : float, optional
        Desired mean and standard deviation of every channel; default: the survey's own
        brightness and contrast (:func:`seacolour.fit.natural_target`). The paper's are 0.5
        and 0.16.
    bins : int
        Range bins of the attenuation statistics.
    grid : int
        Pixel stride of the attenuation statistics; parameter maps are interpolated back to
        full resolution.
    sample : int or None
        Statistics from a seeded random subsample of at most this many images (None: all).
    seed : int
        Seed of the subsample.
    options : ImageOptions, optional
        How to read the images.
    scheduler : Scheduler or str, optional
        Where the statistics pass and the per-pixel fit run (:mod:`seacolour.scheduler`;
        default ``local``). The model is bit for bit the same on every scheduler.
    workers : int, optional
        Local workers.
    strict : bool
        Raise on an unreadable image or range map instead of skipping it with a warning;
        skipped images are listed in the model (``survey.skipped``, see ``inspect``).
    rig : path-like or Rig, optional
        Mode ``multiview``: the strobes (a rig file, :func:`seacolour.multiview.read_rig`);
        by default a symmetric pair is fitted.
    robust : bool
        Mode ``attenuation``: the robust per-pixel fit (range-stratified, Huber-weighted;
        :func:`seacolour.fit.fit_attenuation`) for scenes that are not grey at every range.
    exposure : {"auto", "exif", "tracks", "off"}
        Per-image exposure normalisation (:mod:`seacolour.exposure`): from EXIF exposure
        time, f-number and ISO when every image has them (``auto``, ``exif``), else fitted
        to the SfM tracks' luminance (``auto``, ``tracks``; one extra read of the registered
        images); ``off``: none.
    overwrite : bool
        Replace an existing model file.
    progress : callable, optional
        ``progress(done, total)`` per image.
    reject_outliers : bool
        Robust statistics for the paper's modes (default): marine snow, fish and glints
        (pixels more than 3 robust standard deviations above their image region's log
        intensity, over all ranges and at their range) are left out of the moments
        (:mod:`seacolour.stats`), at the cost of one extra read of up to
        :data:`PRIOR_IMAGES` images. Measured (``benchmarks/bench_outliers.py``, 200
        images): with synthetic snow touching 2.9% of the pixels the attenuation mode's index
        went from 0.105 to 0.064 (0.061 without snow), and on the clean survey every
        paper mode's index moved by at most 1.2%. False: the paper's plain moments.
    lighting : {"auto", "strobes", "sun", "both"}
        Mode ``multiview``: the light terms (:func:`seacolour.multiview.fit_multiview`):
        camera strobes, ambient sunlight, both, or ``auto`` (both, dropping a term whose
        share of the light is negligible; the reason is kept in the model).

    Returns
    -------
    pathlib.Path
        The model file.
    """
    params, path = _fit(survey, mode=mode, out=out, target_mean=target_mean,
                        target_std=target_std, bins=bins, grid=grid, sample=sample, seed=seed,
                        options=options, scheduler=scheduler, workers=workers,
                        strict=strict, overwrite=overwrite, progress=progress, rig=rig,
                        robust=robust, exposure=exposure, reject_outliers=reject_outliers,
                        lighting=lighting)
    return path


def _check_fit_args(*, mode: str, lighting: str, exposure: str, sample: int | None,
                    bins: int, grid: int, target_mean: float | None,
                    target_std: float | None) -> int | None:
    """The fit's arguments checked before any survey file is read (``fit`` and ``run``);
    returns ``sample``."""
    if mode not in FIT_MODES:
        raise SeacolourError(f"mode must be one of {', '.join(FIT_MODES)}, got {mode!r}")
    from seacolour.multiview import LIGHTINGS

    if lighting not in LIGHTINGS:
        raise SeacolourError(f"lighting must be one of {', '.join(LIGHTINGS)}, got {lighting!r}")
    if exposure not in EXPOSURE_SOURCES:
        raise SeacolourError(f"exposure must be one of {', '.join(EXPOSURE_SOURCES)}, "
                             f"got {exposure!r}")
    _check_int("bins", bins, 1)
    _check_int("grid", grid, 1)
    # None: the survey's own, known after the statistics pass
    check_target(0.5 if target_mean is None else target_mean,
                 0.16 if target_std is None else target_std)
    return None if sample is None else _check_int("sample", sample, 1)


def _fit(survey, *, mode, out, target_mean, target_std, bins, grid, sample, seed, options,
         scheduler, workers, strict, overwrite, progress, rig=None, robust=False,
         exposure="auto", reject_outliers=True, lighting="auto"
         ) -> tuple[CorrectionParams, Path]:
    sample = _check_fit_args(mode=mode, lighting=lighting, exposure=exposure, sample=sample,
                             bins=bins, grid=grid, target_mean=target_mean,
                             target_std=target_std)
    found = discover_survey(survey)
    path = Path(out) if out is not None else found.work_dir / MODEL_NAME
    # never over an image, range map or the SfM model, and not a folder path
    check_output(path, found, what="a model")
    if path.is_dir():
        raise OutputPathError(f"{path}: is a folder; give the model file's path (e.g. "
                         f"{path / MODEL_NAME})")
    _check_new_file(path, overwrite)
    # One fit at a time per model folder (the survey's work folder by default).
    with output_lock(check_output_folder(path.parent), "fit"):
        return _fit_locked(
            found, path, mode=mode, target_mean=target_mean, target_std=target_std,
            bins=bins, grid=grid, sample=sample, seed=seed, options=options,
            scheduler=scheduler, workers=workers, strict=strict, progress=progress, rig=rig,
            robust=robust, exposure=exposure, reject_outliers=reject_outliers,
            lighting=lighting)


#: Survey-wide standard deviation (image units, per channel) at or below which every image
#: read is one constant value (all black, all saturated): no statistic of Eq. 8-22 exists.
NO_SPREAD_STD = 1e-6


def _check_spread(stats: SurveyStats, found: Survey) -> None:
    """Refuse a survey whose images are all one constant value, before a model is written."""
    _, std = global_moments(stats)
    if np.all(std <= NO_SPREAD_STD):
        mean = " / ".join(f"{v:.3g}" for v in global_moments(stats)[0])
        raise SurveyError(f"{found.images_dir}: every image is one constant value (mean R/G/B "
                          f"{mean}, standard deviation 0): nothing to fit; all black or all "
                          "saturated images?")


def _fit_locked(found, path, *, mode, target_mean, target_std, bins, grid, sample, seed,
                options, scheduler, workers, strict, progress, rig, robust, exposure,
                reject_outliers, lighting) -> tuple[CorrectionParams, Path]:
    """:func:`_fit` once the arguments are checked and the model's folder is locked."""
    # before the long pass, not after it (None: the survey's own, known after it)
    check_target(0.5 if target_mean is None else target_mean,
                 0.16 if target_std is None else target_std)
    _warn_missing_ranges(found)
    scheduler = Scheduler.of(scheduler, workers)
    size = _image_size(found.items, options, strict)
    tracks = _survey_tracks(found, seed, needed=mode == "auto" or exposure == "tracks")
    gains = _exposure(found, tracks, exposure, options, size, scheduler, strict, progress)
    from seacolour.ranges import read_ranges_summary

    summary = read_ranges_summary(found.root)
    items = _without_suspect_ranges(sample_items(found.items, sample, seed), summary)
    has_ranges = bool(found.items) and len(found.without_range) < len(found.items)
    not_applicable = _not_applicable(found, has_ranges, tracks) if mode == "auto" else {}
    wants_mv = mode == "multiview" or (mode == "auto" and "multiview" not in not_applicable)
    observer = _surface_observer(found, seed) if wants_mv else None
    rig = _rig(rig)
    gathered = survey_stats(items, bins=bins, grid=grid, options=options, scheduler=scheduler,
                            strict=strict, observer=observer, exposure=gains,
                            progress=progress, reject_outliers=bool(reject_outliers))
    _warn_skipped(gathered.skipped, "fit")
    stats = gathered.stats
    _check_spread(stats, found)
    if mode in RANGE_MODES and not stats.bin_count.any():
        raise SurveyError(f"{found.root / 'ranges'}: no known range (finite, > 0) in any "
                          f"range map; mode {mode!r} needs them (or use --mode pixel)")
    if mode == "auto" and not stats.bin_count.any():
        for name in RANGE_MODES:
            not_applicable.setdefault(name, "no known range in any range map")
    # multiview models keep the paper's fit too, so that `run --compare` can show both
    fit = (fit_attenuation(stats, robust=robust,
                           mapper=lambda func, jobs: scheduler.map(func, jobs))
           if mode in RANGE_MODES or (mode == "auto" and "attenuation" not in not_applicable)
           else None)
    multiview = None
    if observer is not None:
        from seacolour.multiview import Observations, fit_multiview

        # The exposure fit measured how brightness falls with range: shallower than any
        # camera-mounted strobe gives, there are no strobes to fit (on a real sunlit set the
        # strobe term then took the sunlight's pattern as a bright polygon of the mesh).
        # When the fall-off cannot tell (too little range variation), strobes are not shown
        # and are not fitted either: the simpler model, said so in the assumptions.
        no_strobes = (lighting == "auto" and rig is None and gains is not None
                      and gains.lighting_evidence in ("none", "unclear"))
        try:
            multiview = fit_multiview(Observations.concat(gathered.observations),
                                      stats.height, stats.width, rig=rig,
                                      lighting="sun" if no_strobes else lighting,
                                      stems=observer.stems)
            if no_strobes:
                multiview = dataclasses.replace(multiview, notes={
                    **multiview.notes, "lighting": (
                        f"auto: sun only, brightness falls with range as {gains.fall_off} "
                        "(camera-mounted strobes give d^-2 or steeper)")})
        except ValueError as exc:
            if mode != "auto":
                raise SurveyError(f"{found.root}: {exc}") from None
            not_applicable["multiview"] = f"calibration failed: {exc}"
    # Range maps supplied with the survey are metres by the contract.
    units = "metres" if summary is None or summary.get("units") == "metres" else "model units"
    description = {"root": str(found.root.resolve()), "images": len(found.items),
                   "images_used": stats.n_images, "sample_seed": seed if sample else None,
                   "range_units": units, "skipped": gathered.skipped,
                   "assumptions": _assumptions(stats, gains, mode),
                   "outliers": _outlier_record(stats)}
    for warning in description["assumptions"]:
        log.warning("fit: %s", warning)
    base = "attenuation" if mode == "auto" and fit is not None else (
        "pixel" if mode == "auto" else mode)
    params = correction_params(stats, base, fit=fit, multiview=multiview,
                               target_mean=target_mean, target_std=target_std,
                               survey=description, exposure=gains)
    if mode == "auto":
        params = _select_mode(found, params, tracks, not_applicable, options, size,
                              scheduler, strict, seed, progress)
    return params, save_model(path, params)


def _outlier_record(stats: SurveyStats) -> dict:
    """What the robust statistics left out, for the model's survey description."""
    if stats.outliers is None:
        return {"rejected": False}
    pixels = int(stats.global_count.max()) + stats.n_rejected
    samples = int(stats.bin_count.sum()) + stats.n_rejected_binned
    return {"rejected": True, "k": stats.outliers.k,
            "rejected_fraction": stats.n_rejected / max(pixels, 1),
            "rejected_binned_fraction": stats.n_rejected_binned / max(samples, 1)}


def _without_suspect_ranges(items: list[SurveyItem], summary: dict | None
                            ) -> list[SurveyItem]:
    """Items whose range map disagrees with its SfM points (``ranges.json`` ``suspect``)
    enter the statistics without it: a wrong range map would bend every range fit."""
    suspect = set((summary or {}).get("suspect") or [])
    dropped = [item.stem for item in items if item.stem in suspect and item.range is not None]
    if dropped:
        residual = (summary or {}).get("point_residual") or {}
        log.warning("fit: %d range maps disagree with the SfM points they see and are left "
                    "out of the range statistics: %s", len(dropped),
                    ", ".join(f"{s} ({100 * (residual.get(s) or 0):.0f}%)" for s in dropped))
    return [dataclasses.replace(item, range=None) if item.stem in dropped else item
            for item in items]


def _survey_tracks(found: Survey, seed: int, needed: bool) -> Tracks | None:
    """The survey's SfM tracks with their held-out split, or None (warned if ``needed``)."""
    if found.sfm is None:
        if needed:
            log.warning("%s has no sfm/ model: no correspondences to normalise exposure or "
                        "to score the modes on (run `seacolour sfm` first)", found.root)
        return None
    try:
        return read_tracks(found.sfm, seed=seed)
    except SurveyError as exc:
        if needed:
            log.warning("no correspondences: %s", exc)
        return None


def _exposure(found: Survey, tracks: Tracks | None, source: str,
              options: ImageOptions | None, size: tuple[int, int], scheduler: Scheduler,
              strict: bool, progress: Progress | None) -> ExposureFit | None:
    """Per-image exposures: recorded in EXIF, or fitted to the SfM tracks' luminance."""
    if source == "off":
        return None
    if source in ("auto", "exif"):
        recorded = exposure_from_values(
            {item.stem: _recorded_exposure(item.image) for item in found.items})
        if recorded is not None:
            return recorded
        if source == "exif":
            raise SurveyError(f"{found.images_dir}: not every image records its exposure "
                              "(EXIF ExposureTime, FNumber and ISO); use --exposure tracks")
    if tracks is None:
        if source == "tracks":
            raise SurveyError(f"{found.root}: --exposure tracks needs the SfM model's tracks "
                              "(sfm/ with points3D)")
        return None
    items = [item for item in found.items if item.image.name in tracks.names]
    if len(items) < 2:
        return None
    jobs = [[items[i] for i in job] for job in job_chunks(len(items), least=4)]
    parts = scheduler.map(_track_sample_job, jobs, shared=(tracks, options, size, strict),
                          progress=None)
    values, point, image, extra = [], [], [], []
    stems = [item.stem for item in items]
    for part in parts:
        for stem, obs, sampled, covariates in part:
            values.append(sampled)
            point.append(tracks.point[obs])
            image.append(np.full(len(obs), stems.index(stem), np.int64))
            extra.append(covariates)
    if not values:
        return None
    extra = np.concatenate(extra)
    ranged = bool(np.isfinite(extra[:, :2]).any())
    if not ranged:
        extra = extra[:, 2:3]  # no range maps: radial vignetting only
    fitted = fit_exposure(np.concatenate(values), np.concatenate(point),
                          np.concatenate(image), stems, covariates=extra,
                          range_terms=(0, 1) if ranged else (),
                          lighting_terms=(3, 4, 5, 6) if ranged else ())
    if fitted.source == "none":
        return None
    log.info("exposure from %d correspondences: brightest/darkest frame %.2fx (%.2fx for "
             "exposure only); brightness falls with range as %s", fitted.observations,
             fitted.spread, ExposureFit(fitted.free_gains or fitted.gains).spread,
             fitted.fall_off)
    return fitted


def _recorded_exposure(path: Path) -> float | None:
    from seacolour.survey.encoding import exposure_value, read_metadata

    try:
        return exposure_value(read_metadata(path))
    except (OSError, ValueError):
        return None


def _track_sample_job(items: Sequence[SurveyItem], tracks: Tracks,
                      options: ImageOptions | None, size: tuple[int, int], strict: bool
                      ) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """Raw box samples at the fit part of the tracks (the held-out part stays unseen), with
    what else sets their brightness: log range, range, a quadratic over the frame."""
    out = []
    for item in items:
        loaded = _load(item, options, size, strict)
        if isinstance(loaded, str):
            continue
        image, ranges = loaded
        obs = tracks.in_image(item.image.name, "fit")
        uv = tracks.uv[obs]
        values, inside = sample_box(image, uv)
        if ranges is None:
            d = np.full(len(obs), np.nan)
        else:
            d = sample_box(ranges[..., None], uv)[0][:, 0]
        centre = np.array([size[1], size[0]]) / 2.0
        x, y = ((uv - centre) / centre.max()).T
        # log range, range, radial vignetting; then the rest of a quadratic over the frame,
        # for the fit that leaves the lighting to the lighting (fit_exposure's lighting_terms)
        with np.errstate(invalid="ignore", divide="ignore"):
            covariates = np.column_stack([np.log(d), d, x * x + y * y, x, y, x * y,
                                          x * x - y * y])
        out.append((item.stem, obs[inside], values[inside], covariates[inside]))
    return out


def _not_applicable(found: Survey, has_ranges: bool, tracks: Tracks | None) -> dict[str, str]:
    """Mode -> why ``--mode auto`` cannot try it on this survey."""
    reasons = {}
    if not has_ranges:
        reasons["attenuation"] = "no range maps (ranges/)"
    if found.sfm is None or found.mesh is None:
        reasons["multiview"] = "needs the SfM model (sfm/) and a mesh (mesh.ply)"
    elif not has_ranges:
        reasons["multiview"] = "no range maps (ranges/)"
    return reasons


def _assumptions(stats: SurveyStats, exposure: ExposureFit | None, mode: str) -> list[str]:
    """The paper's assumptions that this survey breaks, each with the number that shows it."""
    out = []
    per_pixel = int(np.median(stats.pixel_count)) if stats.pixel_count.size else 0
    if per_pixel < MIN_IMAGES_PER_PIXEL and mode in ("auto", "pixel", "attenuation"):
        out.append(f"only {per_pixel} images per pixel (the per-pixel statistics of Eq. 15-22 "
                   f"assume hundreds; below {MIN_IMAGES_PER_PIXEL} they follow the scene, "
                   "not the lighting)")
    if stats.bin_count.any():
        counts = stats.bin_count.reshape(-1, stats.bins).sum(axis=0)
        edges = stats.edges
        occupied = np.flatnonzero(counts > 0.01 * counts.sum())
        if len(occupied):
            lo, hi = edges[occupied[0]], edges[occupied[-1] + 1]
            if hi < 1.25 * lo:
                out.append(f"little range variation: 98% of the range samples lie between "
                           f"{lo:.2f} and {hi:.2f} (Eq. 21 cannot separate attenuation from "
                           "reflectance without it)")
    evidence = exposure.lighting_evidence if exposure is not None \
        and exposure.source == "correspondences" and mode in ("auto", "multiview") else ""
    if evidence == "none":
        out.append(f"brightness falls with range only as {exposure.fall_off} "
                   "(camera-mounted strobes give d^-2 or steeper): no strobes? multiview then "
                   "fits sunlight only (--lighting auto)")
    elif evidence == "unclear":
        out.append(f"brightness falls with range as {exposure.fall_off}, which cannot tell "
                   "camera-mounted strobes (d^-2 or steeper) from sunlight (range varies too "
                   "little apart from the angle off the lens axis?): multiview then fits "
                   "sunlight only (--lighting strobes or both for a strobe-lit survey)")
    if exposure is not None and exposure.held_by_camera:
        out.append(f"the frames' brightness falls with their range only as "
                   f"d^-{exposure.frame_power:.1f}, where the same points seen from different "
                   f"ranges fall as {exposure.fall_off}: unrecorded auto-exposure? "
                   "each frame's gain takes its whole change of brightness with altitude, "
                   "which the images cannot tell from the water's attenuation (record the "
                   "exposure in EXIF, or fix it, for the range modes' sake)")
    if exposure is not None and exposure.spread > 1.2:
        out.append(f"exposure varies {exposure.spread:.2f}x between frames "
                   f"(from {exposure.source}); every frame is normalised by its own")
    return out


def _select_mode(found: Survey, params: CorrectionParams, tracks: Tracks | None,
                 not_applicable: dict[str, str], options: ImageOptions | None,
                 size: tuple[int, int], scheduler: Scheduler, strict: bool, seed: int,
                 progress: Progress | None) -> CorrectionParams:
    """``--mode auto``: score every applicable mode on held-out tracks, keep the best."""
    modes = [m for m in MODES if m not in not_applicable]
    if tracks is None:
        chosen = "attenuation" if "attenuation" in modes else "pixel"
        log.warning("--mode auto: no SfM tracks to score the modes on; using %r unverified",
                    chosen)
        return _with_selection(params.with_mode(chosen), {
            "chosen": chosen, "scored": False, "not_applicable": not_applicable,
            "why": "no SfM tracks (sfm/ with points3D) to score on"})
    scored_items = [item for item in found.items
                    if len(tracks.in_image(item.image.name, "held_out"))]
    if len(scored_items) > MAX_SCORE_IMAGES:
        pick = np.random.default_rng(seed).choice(len(scored_items), MAX_SCORE_IMAGES,
                                                  replace=False)
        scored_items = [scored_items[i] for i in sorted(pick)]
    candidates = {m: params.with_mode(m) for m in modes}
    cameras = _cameras(found) if "multiview" in candidates else {}
    rays = _camera_rays(cameras)
    jobs = [(item, cameras.get(item.stem)) for item in scored_items]
    results = scheduler.map(_score_job, jobs,
                            shared=(tracks, candidates, options, size, strict, rays),
                            progress=progress)
    samples = {name: TrackSamples.zeros(tracks.n_points) for name in ("raw", *candidates)}
    structure: dict[str, list[float]] = {name: [] for name in candidates}
    for result in results:
        if result is None:
            continue
        points, values, kept = result
        for name, sampled in values.items():
            samples[name].stats.add(points, sampled)
        for name, value in kept.items():
            structure[name].append(value)
    scores = {name: _score(samples[name], tracks, structure.get(name))
              for name in ("raw", *candidates)}
    raw = scores.pop("raw")
    selection = choose_mode(raw, scores)
    record = {"chosen": selection.chosen, "scored": True, "beats_raw": selection.beats_raw,
              "raw": raw.to_dict(), "candidates": {k: v.to_dict() for k, v in scores.items()},
              "not_chosen": selection.reasons, "not_applicable": not_applicable,
              "images_scored": len(scored_items), "held_out_tracks": int(tracks.held_out.sum())}
    chosen = params.with_mode(selection.chosen)
    if not selection.beats_raw:
        # Not even exposure normalisation beats the raw images: write them as they are.
        log.warning("no mode beats the raw images on held-out correspondences (raw %.4f, "
                    "%s); writing the raw images (mode 'none' without exposure "
                    "normalisation)",
                    raw.held_out["mean"] if raw.held_out else float("nan"),
                    ", ".join(f"{k} {v.held_out['mean']:.4f}" for k, v in scores.items()
                              if v.held_out) or "none scored")
        chosen = dataclasses.replace(chosen, exposure=None)
        record["exposure_dropped"] = True
    else:
        log.info("--mode auto chose %r", selection.chosen)
    return _with_selection(chosen, record)


def _with_selection(params: CorrectionParams, selection: dict) -> CorrectionParams:
    """``params`` with its ``selection`` record replaced."""
    return dataclasses.replace(params, selection=selection)


def _score(samples: TrackSamples, tracks: Tracks, structure: list[float] | None
           ) -> CandidateScore:
    kept = float(np.median(structure)) if structure else 1.0
    try:
        index, _ = track_inconsistency(samples, mask=tracks.held_out)
    except ValueError as exc:
        return CandidateScore(None, kept, str(exc))
    if not np.isfinite(index["mean"]):
        return CandidateScore(None, kept, "no held-out track seen twice")
    return CandidateScore(index, kept)


def _score_job(job: tuple, tracks: Tracks, candidates: dict[str, CorrectionParams],
               options: ImageOptions | None, size: tuple[int, int], strict: bool,
               rays: dict) -> tuple | None:
    """One image: raw and every candidate's correction sampled at its held-out tracks."""
    item, camera = job
    loaded = _load(item, options, size, strict)
    if isinstance(loaded, str):
        return None
    image, ranges = loaded
    obs = tracks.in_image(item.image.name, "held_out")
    uv = tracks.uv[obs]
    raw, inside = sample_box(image, uv)
    values = {"raw": raw[inside]}
    kept = {}
    for name, params in candidates.items():
        corrected = correct_image(image, ranges, params, rays=rays.get(camera),
                                  gain=params.gain(item.stem), stem=item.stem)
        values[name] = sample_box(corrected, uv)[0][inside]
        kept[name] = structure_kept(image, corrected)
    return tracks.point[obs[inside]], values, kept


def _rig(rig):
    from seacolour.multiview import Rig, read_rig

    return rig if rig is None or isinstance(rig, Rig) else read_rig(rig)


def _surface_observer(found: Survey, seed: int):
    """The sampler of surface points that the multiview calibration's pass uses."""
    from seacolour.multiview import SurfaceObserver
    from seacolour.sfm.mesh import read_mesh
    from seacolour.sfm.model import check_camera_sizes, read_model

    if found.sfm is None or found.mesh is None:
        raise SurveyError(f"{found.root}: mode 'multiview' needs the SfM model (sfm/) and a "
                          "mesh (mesh.ply) to match surface points across images")
    views = read_model(found.sfm)
    check_camera_sizes(views, {item.stem: item.image for item in found.items}, found.sfm)
    return SurfaceObserver.of(*read_mesh(found.mesh), views, seed=seed)


def _warn_missing_ranges(found: Survey) -> None:
    missing = found.without_range
    if missing:
        log.warning("%d of %d images have no range map; they get per-pixel grey-world "
                    "corrections only (first: %s)", len(missing), len(found.items),
                    missing[0].image.name)


def _output_dir(found: Survey, out_dir: str | os.PathLike) -> Path:
    # Never into (or replacing) a survey input, through symlinks too; never a file.
    out = check_output_folder(out_dir)
    return check_output(out, found, what="corrected images")


JOURNAL = ".seacolour-correct.json"


def correct_survey(survey: str | os.PathLike, model: str | os.PathLike | CorrectionParams,
                   out_dir: str | os.PathLike, *, fmt: str = "auto",
                   output_encoding: str = "auto",
                   overwrite: bool = False, options: ImageOptions | None = None,
                   scheduler: Scheduler | str | None = None, workers: int | None = None,
                   strict: bool = False, progress: Progress | None = None) -> CorrectResult:
    """Correct every image of a survey with a model (the ``correct`` stage).

    Pixels with unknown range, and images without a range map, get the per-pixel
    grey-world correction (Eq. 15); the others Eq. 18 in mode ``attenuation``.

    Resumable: each image is written atomically and ``OUT/.seacolour-correct.json`` records
    the job (model digest, format, options, images). Rerun with the same arguments after an
    interruption, it keeps the images already written and makes the missing ones; outputs
    of any other job are an error without ``overwrite``.

    Parameters
    ----------
    survey : path-like
        Survey folder.
    model : path-like or CorrectionParams
        A model file from :func:`fit_survey`, or the parameters themselves.
    out_dir : path-like
        Folder for ``<stem>.png|.tif|.jpg``; never the survey's ``images/``.
    fmt : {"auto", "png16", "tif16", "jpg8"}
        Output format; ``auto``: the input's container (JPEG in, JPEG out; TIFF in, 16-bit
        TIFF out; PNG in, 16-bit PNG out).
    output_encoding : {"auto", "srgb", "linear"}
        How the outputs encode their values; ``auto``: as the inputs do (8-bit JPEG outputs
        are always sRGB: eight bits cannot hold linear values without banding). The inputs'
        EXIF, XMP and ICC profile are copied to JPEG and PNG outputs.
    overwrite : bool
        Redo and replace every output.
    options : ImageOptions, optional
        How to read the images.
    scheduler : Scheduler or str, optional
        Where the per-image jobs run (:mod:`seacolour.scheduler`; default ``local``).
    workers : int, optional
        Local workers.
    strict : bool
        Raise on an unreadable image or range map instead of skipping it (with a warning).
    progress : callable, optional
        ``progress(done, total)`` per image.

    Returns
    -------
    CorrectResult
        The corrected images in survey order, and the skipped ones.
    """
    _check_format(fmt, output_encoding)
    scheduler = Scheduler.of(scheduler, workers)
    found = discover_survey(survey)
    out = _output_dir(found, out_dir)
    fmt = _output_format(found, fmt)
    encoding = _output_encoding(found, fmt, output_encoding, options)
    suffix = IMAGE_FORMATS[fmt][0]
    targets = [out / f"{item.stem}{suffix}" for item in found.items]
    size = _image_size(found.items, options, strict)
    if isinstance(model, CorrectionParams):
        params = model
        if (params.height, params.width) != size:
            raise SeacolourError(f"model is for {params.width}x{params.height} images but the "
                                 f"survey's are {size[1]}x{size[0]}")
        digest = _params_digest(params)
    else:
        params = load_model(model, expect_size=size)
        digest = file_digest(model)
    _preflight(found.items, size)
    job = fingerprint({"stage": "correct", "model": digest, "fmt": fmt, "encoding": encoding,
                       "options": repr(options), "survey": str(found.root.resolve()),
                       "images": [item.image.name for item in found.items]})
    # One job at a time per output folder: two models racing would each own some outputs.
    with output_lock(out, "correct"):
        return _correct_locked(found, params, out, job, targets, size, fmt, encoding, options,
                               scheduler, strict, overwrite, progress)


def _correct_locked(found, params, out, job, targets, size, fmt, encoding, options, scheduler,
                    strict, overwrite, progress) -> CorrectResult:
    """:func:`correct_survey` once its output folder is locked."""
    journal = Journal.begin(out / JOURNAL, job, targets,
                            [t for t in targets if t.exists()], overwrite)
    if params.mode in ("attenuation", "multiview"):
        _warn_missing_ranges(found)
    cameras = _cameras(found) if params.mode == "multiview" else {}
    rays = _camera_rays(cameras)
    todo = [(item, target, cameras.get(item.stem))
            for item, target in zip(found.items, targets, strict=True)
            if target not in journal.done]
    done = len(targets) - len(todo)

    def report(n: int, total: int) -> None:
        if progress is not None:
            progress(done + n, len(targets))

    messages = scheduler.map(_correct_job, todo,
                             shared=(params, size, fmt, encoding, options, strict, rays),
                             progress=report)
    skipped = [m for m in messages if m is not None]
    _warn_skipped(skipped, "correct")
    journal.finish(skipped)
    return CorrectResult([t for t in targets if t.exists()], skipped)


@dataclass
class CorrectResult:
    """What :func:`correct_survey` wrote.

    Attributes
    ----------
    written : list of Path
        The corrected images, in survey order (kept ones of a resumed job included).
    skipped : list of str
        One message per image that could not be read (no output for it).
    """

    written: list[Path]
    skipped: list[str] = field(default_factory=list)


def _preflight(items: Sequence[SurveyItem], size: tuple[int, int]) -> None:
    """Refuse, before any output, images and range maps whose headers give another size."""
    for item in items:
        found = image_size(item.image)
        if found is not None and found != (size[1], size[0]):
            raise SurveyError(f"{item.image}: image is {found[0]}x{found[1]} but the survey's "
                              f"images are {size[1]}x{size[0]}")
        found = None if item.range is None else range_size(item.range)
        if found is not None and found != (size[1], size[0]):
            raise SurveyError(f"{item.range}: range map is {found[0]}x{found[1]} but image "
                              f"{item.image.name} is {size[1]}x{size[0]}")


def _correct_job(job: tuple, params: CorrectionParams, size: tuple[int, int], fmt: str,
                 encoding: str, options: ImageOptions | None, strict: bool,
                 rays: dict) -> str | None:
    item, target, camera = job
    loaded = _load(item, options, size, strict)
    if isinstance(loaded, str):
        return loaded
    corrected = correct_image(*loaded, params, rays=rays.get(camera),
                              gain=params.gain(item.stem), stem=item.stem)
    write_image(target, corrected, fmt, encoding=encoding,
                metadata=item.image if fmt in ("jpg8", "png16") else None)
    return None


OUTPUT_FORMATS = ("auto", *IMAGE_FORMATS)
OUTPUT_ENCODINGS = ("auto", *ENCODINGS)


def _check_format(fmt: str, encoding: str) -> None:
    if fmt not in OUTPUT_FORMATS:
        raise SeacolourError(f"fmt must be one of {', '.join(OUTPUT_FORMATS)}, got {fmt!r}")
    if encoding not in OUTPUT_ENCODINGS:
        raise SeacolourError(f"output_encoding must be one of {', '.join(OUTPUT_ENCODINGS)}, "
                             f"got {encoding!r}")


def _output_format(found: Survey, fmt: str) -> str:
    """``fmt``, or for ``auto`` the container of the survey's images."""
    if fmt != "auto":
        return fmt
    suffix = found.items[0].image.suffix.lower()
    return {".jpg": "jpg8", ".jpeg": "jpg8", ".tif": "tif16", ".tiff": "tif16"}.get(
        suffix, "png16")


def _output_encoding(found: Survey, fmt: str, encoding: str,
                     options: ImageOptions | None) -> str:
    """``encoding``, or for ``auto`` the inputs' (sRGB for 8-bit JPEG outputs)."""
    if encoding != "auto":
        return encoding
    if fmt == "jpg8":
        return "srgb"
    if options is not None and options.srgb is not None:
        return "srgb" if options.srgb else "linear"
    return image_encoding(found.items[0].image)


def _cameras(found: Survey) -> dict:
    """Image stem -> its camera in the SfM model (multiview needs the pixel rays)."""
    from seacolour.sfm.model import read_model

    if found.sfm is None:
        raise SurveyError(f"{found.root}: a multiview model needs the survey's SfM model "
                          "(sfm/) for the camera rays")
    return {view.stem: view.camera for view in read_model(found.sfm)}


def _camera_rays(cameras: dict) -> dict:
    """Camera -> its float32 pixel rays, for the cameras of ``cameras`` (stem -> camera)."""
    return {camera: camera.pixel_rays().astype(np.float32) for camera in set(cameras.values())}


def _params_digest(params: CorrectionParams) -> str:
    """Digest of everything a correction depends on: the model file's bytes."""
    return hashlib.sha256(model_bytes(params)).hexdigest()


@dataclass
class RunResult:
    """What :func:`run_survey` produced.

    Attributes
    ----------
    out : Path
        The run folder.
    model : Path
        The model file.
    images : Path
        Folder of the corrected images.
    metrics : dict
        Image set name (``raw``, ``greyworld``, ``pixel``, ``attenuation``) -> the metrics of
        :func:`seacolour.evaluate.evaluate_survey`; empty when the survey has no SfM model.
    metrics_file : Path or None
        ``metrics.json`` beside the images.
    compared : dict
        Mode -> folder of the other modes' corrected images (``--compare``).
    plots : dict
        Plot name -> PNG (``OUT/plots``).
    consistency : Path or None
        Folder of the per-vertex consistency maps (``OUT/consistency``).
    texture : Path or None
        The colour-consistent textured model (``OUT/texture/model.ply``).
    report : Path or None
        ``OUT/report/index.html``.
    skipped : list of str
        Images the correction skipped as unreadable (the fit's are in the model).
    """

    out: Path
    model: Path
    images: Path
    metrics: dict = field(default_factory=dict)
    metrics_file: Path | None = None
    compared: dict = field(default_factory=dict)
    plots: dict = field(default_factory=dict)
    consistency: Path | None = None
    texture: Path | None = None
    report: Path | None = None
    skipped: list[str] = field(default_factory=list)


#: The run folder's journal: the job's arguments and the stages it finished, so that
#: rerunning the same job continues it (:func:`run_survey`).
RUN_JOURNAL = ".seacolour-run.json"
#: Fewest images that must see a surface point for ``run``'s metrics (the ``min_views`` of
#: :func:`seacolour.evaluate.evaluate_survey`): a survey with fewer images cannot be scored.
RUN_MIN_VIEWS = 3
#: Fewest images ``run`` fits on: the statistics are moments across images.
RUN_MIN_IMAGES = 2


@dataclass
class _RunPlan:
    """What :func:`_check_run` found valid: the survey, the run folder and the job."""

    found: Survey
    out: Path
    rig: object
    sample: int | None
    job: dict


def _printable(path: Path) -> str:
    """``path`` with the bytes of a name that is not valid UTF-8 shown as ``\\xff``."""
    return os.fsencode(path).decode("utf-8", "backslashreplace")


def _check_utf8(path: Path, what: str) -> None:
    try:
        str(path).encode("utf-8")
    except UnicodeEncodeError:
        raise SurveyError(f"{_printable(path)}: {what} name is not valid UTF-8; rename it (the "
                          "metrics, plots and report name every file)") from None


def _check_run(survey, out, *, mode, compare, fmt, output_encoding, target_mean, target_std,
               bins, grid, sample, seed, truth, evaluate, report, options, strict, rig,
               robust, exposure, reject_outliers, lighting) -> _RunPlan:
    """Every check of the ``run`` stages, before any of them writes: the same checks the
    stages make (arguments, survey, image sizes, SfM model, mesh, ground truth, output
    folders), so that a bad input is refused with nothing written rather than after the
    fit and the correction."""
    from seacolour.evaluate import _true_geometry
    from seacolour.guard import check_output
    from seacolour.sfm.mesh import read_mesh
    from seacolour.sfm.model import read_model

    _check_format(fmt, output_encoding)
    sample = _check_fit_args(mode=mode, lighting=lighting, exposure=exposure, sample=sample,
                             bins=bins, grid=grid, target_mean=target_mean,
                             target_std=target_std)
    out = check_output_folder(out)  # a file there: one line, not "[Errno 20]"
    _check_utf8(Path(os.path.abspath(out)), "run folder")
    found = discover_survey(survey)
    _check_utf8(Path(os.path.abspath(found.root)), "survey folder")
    for item in found.items:
        _check_utf8(item.image, "image file")
        if item.range is not None:
            _check_utf8(item.range, "range map file")
    evaluates = evaluate and found.sfm is not None
    least = RUN_MIN_VIEWS if evaluates else RUN_MIN_IMAGES
    if len(found.items) < least:
        why = (f"the metrics need surface points seen by {RUN_MIN_VIEWS} images" if evaluates
               else "its statistics are moments across images")
        raise SurveyError(f"{found.images_dir}: {len(found.items)} image"
                          f"{'s' if len(found.items) != 1 else ''}; run needs at least {least} "
                          f"({why})")
    if truth is not None:
        truth = Path(truth)
        _check_utf8(Path(os.path.abspath(truth)), "ground truth folder")
        if not truth.is_dir():
            raise SurveyError(f"{truth}: ground truth folder does not exist" if not
                              truth.exists() else f"{truth}: ground truth is not a folder")
        if not (truth / "albedo").is_dir():
            raise SurveyError(f"{truth}: not a ground truth folder of `seacolour simulate` "
                              "(no albedo/)")
    inputs = [truth, None if rig is None or not isinstance(rig, (str, os.PathLike)) else rig]
    check_output(out, found, inputs=inputs, what="a run")
    folders = [out / "images", *(out / "compare" / m for m in PAPER_MODES if compare)]
    for folder in folders:
        _output_dir(found, folder)
    rig = _rig(rig)
    size = _image_size(found.items, options, strict)
    _preflight(found.items, size)
    if mode == "multiview" and (found.sfm is None or found.mesh is None):
        _surface_observer(found, seed)  # refused, naming what multiview lacks
    wants_mesh = (mode in ("auto", "multiview") or evaluates) and found.mesh is not None
    if wants_mesh:
        read_mesh(found.mesh)
    if found.sfm is not None and (evaluates or mode in ("auto", "multiview")):
        views = read_model(found.sfm)
        geometry = _true_geometry(truth) if evaluates else {}
        if "sfm" in geometry:
            views = read_model(geometry["sfm"])
        if "mesh" in geometry:
            read_mesh(geometry["mesh"])
        if truth is not None and evaluates:
            stems = {item.stem for item in found.items}
            for view in views:
                path = truth / "albedo" / f"{view.stem}.tif"
                if view.stem in stems and not path.is_file():
                    raise SurveyError(f"{path}: missing albedo file for image {view.stem}")
    job = {"stage": "run", "survey": str(found.root.resolve()),
           "images": [item.image.name for item in found.items],
           "inputs": _inputs_digest(found), "mode": mode, "compare": bool(compare),
           "fmt": fmt, "output_encoding": output_encoding, "target_mean": target_mean,
           "target_std": target_std, "bins": bins, "grid": grid, "sample": sample,
           "seed": seed, "truth": None if truth is None else str(Path(truth).resolve()),
           "evaluate": bool(evaluate), "report": bool(report), "options": repr(options),
           "strict": bool(strict), "robust": bool(robust), "exposure": exposure,
           "reject_outliers": bool(reject_outliers), "lighting": lighting,
           "rig": None if rig is None else repr(rig)}
    return _RunPlan(found, out, rig, sample, json.loads(json.dumps(job, default=str)))


def _inputs_digest(found: Survey) -> str:
    """Fingerprint of the survey's input files (path, size, modification time): a run is
    continued only on the inputs it started on."""
    from seacolour.guard import survey_inputs
    from seacolour.ranges import RANGES_JSON

    paths = {path for path, _ in survey_inputs(found)}
    paths.add(found.work_dir / RANGES_JSON)  # the range maps' units (read by fit)
    entries = []
    for path in sorted(paths):
        files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else (
            [path] if path.is_file() else [])
        for file in files:
            st = file.stat()
            entries.append([_printable(file.relative_to(found.root)), st.st_size,
                            st.st_mtime_ns])
    return fingerprint({"files": entries})


def _own_files(folder: Path) -> list[Path]:
    """The files under ``folder`` but the locks and temporaries of this program."""
    from seacolour.guard import LOCK_NAME
    from seacolour.survey.io import TEMP_PREFIX

    if not folder.is_dir():
        return []
    return sorted(p for p in folder.rglob("*") if not p.is_dir() and p.name != LOCK_NAME
                  and not p.name.startswith(TEMP_PREFIX))


def _differences(old: dict, new: dict) -> str:
    """What differs between two runs' arguments, for the message."""
    parts = []
    for key in sorted(set(old) | set(new)):
        then, now = old.get(key), new.get(key)
        if then == now:
            continue
        if key == "inputs":
            parts.append("the survey's files changed since")
        elif key == "images":
            parts.append(f"images: {len(then or [])} then, {len(now or [])} now")
        else:
            parts.append(f"{key}: {then!r} then, {now!r} now")
    return "; ".join(parts[:3]) + ("; ..." if len(parts) > 3 else "")


@dataclass
class _RunJournal:
    """The run folder's journal (:data:`RUN_JOURNAL`): ``{"job": {arguments}, "stages":
    {name: {"files": [paths relative to the run folder], "value": ...}}, "complete": bool}``.

    A stage is recorded once all its files are written (each atomically), so a stage on
    record whose files all exist is complete and is kept by a rerun of the same job;
    redoing a stage drops the record of every later one (they depend on it).
    """

    path: Path
    job: dict
    stages: dict = field(default_factory=dict)
    confirmed: set = field(default_factory=set)

    @classmethod
    def begin(cls, out: Path, job: dict, overwrite: bool) -> _RunJournal:
        """The journal of ``job`` in ``out``: with the stages of an earlier run of the same
        job on record (none when ``out`` is new or empty, or with ``overwrite``).

        Raises
        ------
        ValueError
            ``out`` holds files of another job (or of no run) and not ``overwrite``.
        """
        path = out / RUN_JOURNAL
        if not _own_files(out) or overwrite:
            return cls(path, job)
        try:
            record = json.loads(path.read_text())
            previous, stages = record["job"], record["stages"]
            if not isinstance(previous, dict) or not isinstance(stages, dict):
                raise TypeError
        except (OSError, ValueError, KeyError, TypeError):
            raise SeacolourError(f"{out} exists and is not empty (and is not a run folder: no "
                                 f"readable {RUN_JOURNAL}); pass overwrite=True (--overwrite) "
                                 "to replace its outputs") from None
        if previous != job:
            raise SeacolourError(f"{out}: holds a run with other arguments "
                                 f"({_differences(previous, job)}); rerun with the same ones to "
                                 "continue it, or pass overwrite=True (--overwrite) to replace it")
        return cls(path, job, stages)

    def kept(self, name: str) -> bool:
        """Whether stage ``name`` is on record with all its files; if not, it and every
        later stage are dropped from the record."""
        entry = self.stages.get(name)
        out = self.path.parent
        if isinstance(entry, dict) and all((out / rel).is_file()
                                           for rel in entry.get("files", [])):
            self.confirmed.add(name)
            return True
        for later in [k for k in self.stages if k not in self.confirmed]:
            del self.stages[later]
        return False

    def value(self, name: str) -> object:
        return self.stages[name].get("value")

    def done(self, name: str, files: Sequence[Path], value: object = None) -> None:
        """Record stage ``name`` as complete with its ``files``."""
        out = self.path.parent
        self.stages.pop(name, None)
        self.confirmed.add(name)
        self.stages[name] = {"files": [str(Path(f).relative_to(out)) for f in files],
                             "value": value}
        self.save()

    def save(self, complete: bool = False) -> None:
        from seacolour.survey.io import write_bytes_atomic

        record = {"job": self.job, "stages": self.stages, "complete": complete}
        write_bytes_atomic(self.path, (json.dumps(record, indent=2) + "\n").encode())


def run_survey(survey: str | os.PathLike, out: str | os.PathLike, *,
               mode: str = "auto", compare: bool = False, fmt: str = "auto",
               output_encoding: str = "auto",
               target_mean: float | None = None, target_std: float | None = None,
               bins: int = DEFAULT_BINS, grid: int = DEFAULT_GRID,
               sample: int | None = DEFAULT_SAMPLE, seed: int = 0,
               truth: str | os.PathLike | None = None, evaluate: bool = True,
               report: bool = True, command: str | None = None,
               options: ImageOptions | None = None,
               scheduler: Scheduler | str | None = None, workers: int | None = None,
               strict: bool = False, rig: str | os.PathLike | None = None,
               robust: bool = False, exposure: str = "auto", overwrite: bool = False,
               progress: Callable[[str], Progress] | None = None,
               reject_outliers: bool = True, lighting: str = "auto") -> RunResult:
    """Fit, correct, evaluate and report on a survey in one go (the ``run`` stage).

    Writes ``OUT/model.npz``, the corrected images in ``OUT/images/`` and, when the survey has
    an SfM model, ``OUT/metrics.json`` with the metrics of the raw and corrected images. With
    ``compare`` the other modes' corrections go to ``OUT/compare/<mode>/`` and are evaluated
    too (the statistics pass and the fit are shared). With ``report`` (and ``evaluate``) it
    then writes the plots (``OUT/plots``), the consistency maps on the mesh
    (``OUT/consistency``), the textured model of the corrected images (``OUT/texture``) and the
    HTML report ``OUT/report/index.html``; ``command`` is the command line the report shows.

    Every input is checked before anything is written (:func:`_check_run`): arguments, the
    survey and its image sizes, file names (UTF-8), the SfM model, the mesh, the ground
    truth and the output folders; a survey needs :data:`RUN_MIN_IMAGES` images, and
    :data:`RUN_MIN_VIEWS` to be evaluated.

    Resumable: ``OUT/.seacolour-run.json`` records the job (its arguments and a fingerprint
    of the survey's files) and each stage it finished. Rerun with the same arguments after
    an interruption (Ctrl-C, a kill), it keeps the finished stages (and the corrected
    images already written) and does the rest; the final files are the same as those of an
    uninterrupted run (``report/index.html`` but for the date it shows). A folder holding
    another job's (or no run's) files is refused unless ``overwrite``, which redoes every
    stage. The run folder is locked while the run writes (:func:`seacolour.guard.output_lock`).

    ``progress``, if given, is called with a stage name (``"fit"``, ``"correct"``,
    ``"evaluate raw"`` ...) and returns that stage's ``progress(done, total)`` callback.
    Other parameters are those of :func:`fit_survey` and :func:`correct_survey`.
    """
    plan = _check_run(survey, out, mode=mode, compare=compare, fmt=fmt,
                      output_encoding=output_encoding, target_mean=target_mean,
                      target_std=target_std, bins=bins, grid=grid, sample=sample, seed=seed,
                      truth=truth, evaluate=evaluate, report=report, options=options,
                      strict=strict, rig=rig, robust=robust, exposure=exposure,
                      reject_outliers=reject_outliers, lighting=lighting)
    journal = _RunJournal.begin(plan.out, plan.job, overwrite)
    with output_lock(plan.out, "run"):
        # what a killed run's atomic writes left half done (only ours: TEMP_PREFIX)
        from seacolour.journal import _remove_temporaries

        _remove_temporaries({plan.out, *(p for p in plan.out.rglob("*") if p.is_dir())})
        journal.save()
        try:
            result = _run_stages(plan, journal, mode=mode, compare=compare, fmt=fmt,
                                 output_encoding=output_encoding, target_mean=target_mean,
                                 target_std=target_std, bins=bins, grid=grid, seed=seed,
                                 truth=truth, evaluate=evaluate, report=report,
                                 command=command, options=options, scheduler=scheduler,
                                 workers=workers, strict=strict, robust=robust,
                                 exposure=exposure, overwrite=overwrite, progress=progress,
                                 reject_outliers=reject_outliers, lighting=lighting)
        except Exception:
            # A bad input only the fit's pass finds (a range map of negative values): if
            # nothing but the journal was written, leave nothing. Not on Ctrl-C (a
            # BaseException): that run is to be continued.
            if _own_files(plan.out) == [journal.path]:
                journal.path.unlink()
            raise
        journal.save(complete=True)
    return result


def _run_stages(plan: _RunPlan, journal: _RunJournal, *, mode, compare, fmt,
                output_encoding, target_mean, target_std, bins, grid, seed, truth, evaluate,
                report, command, options, scheduler, workers, strict, robust, exposure,
                overwrite, progress, reject_outliers, lighting) -> RunResult:
    """:func:`run_survey`'s stages, each kept when the journal has it complete."""
    from seacolour.evaluate import evaluate_survey
    from seacolour.survey.io import write_bytes_atomic

    def bar(stage: str) -> Progress | None:
        return progress(stage) if progress is not None else None

    found, out = plan.found, plan.out
    model_path = out / MODEL_NAME
    fit_kept = journal.kept("fit")
    if not fit_kept:
        # One statistics pass serves every mode compared: the attenuation fit (and the
        # multiview calibration) include what the simpler modes need; auto fits them all.
        fit_mode = mode if mode in ("auto", "multiview") or not compare else "attenuation"
        fitted, _ = _fit(found.root, mode=fit_mode, out=model_path, target_mean=target_mean,
                         target_std=target_std, bins=bins, grid=grid, sample=plan.sample,
                         seed=seed, options=options, scheduler=scheduler, workers=workers,
                         strict=strict, overwrite=True, progress=bar("fit"), rig=plan.rig,
                         robust=robust, exposure=exposure, reject_outliers=reject_outliers,
                         lighting=lighting)
        chosen = fitted.mode if mode == "auto" else mode
        if fitted.mode != chosen:  # the model file holds the mode asked for
            save_model(model_path, fitted.with_mode(chosen))
        journal.done("fit", [model_path])
    # The correction is that of the model file (as `correct --model` makes it), also when
    # the fit is kept from an interrupted run.
    params = load_model(model_path)
    chosen = params.mode
    # --compare: the paper's three modes beside the run's own
    modes = [m for m in MODES if m == chosen or (compare and m in PAPER_MODES)]
    folders: dict[str, Path] = {}
    skipped: list[str] = []
    for name in modes:
        folder = out / "images" if name == chosen else out / "compare" / name
        # correct's own journal keeps the images already made with this model; a new fit
        # (even of the same job) redoes them all
        corrected = correct_survey(found.root, params.with_mode(name), folder, fmt=fmt,
                                   output_encoding=output_encoding,
                                   overwrite=overwrite or not fit_kept, options=options,
                                   scheduler=scheduler, workers=workers, strict=strict,
                                   progress=bar(f"correct {name}"))
        if name == chosen:
            skipped = corrected.skipped
        folders[name] = folder
    result = RunResult(out, model_path, folders[chosen],
                       compared={k: v for k, v in folders.items() if k != chosen},
                       skipped=skipped)
    if not evaluate:
        return result
    if found.sfm is None:
        log.warning("%s has no sfm/ model: skipping the consistency metrics", found.root)
        return result
    metrics_path = out / "metrics.json"
    if journal.kept("metrics"):
        result.metrics = json.loads(metrics_path.read_text())
    else:
        sets = {"raw": found.images_dir, **{name: folders[name] for name in modes}}
        for name, folder in sets.items():
            result.metrics[name] = evaluate_survey(
                found.root, folder, truth, seed=seed, min_views=RUN_MIN_VIEWS,
                options=options if name == "raw" else None,
                progress=bar(f"evaluate {name}"),
                reference=None if name == "raw" else found.images_dir,
                reference_options=options)
        write_bytes_atomic(metrics_path, (_json(result.metrics) + "\n").encode())
        journal.done("metrics", [metrics_path])
    result.metrics_file = metrics_path
    if report:
        _report(result, found, folders, chosen, options, Scheduler.of(scheduler, workers),
                strict, command, bar, journal)
    return result


def _report(result: RunResult, found: Survey, folders: dict[str, Path], mode: str,
            options: ImageOptions | None, scheduler: Scheduler, strict: bool,
            command: str | None, bar: Callable[[str], Progress | None],
            journal: _RunJournal) -> None:
    """The run's plots, surface consistency maps, textured model and HTML report; each
    kept when the journal has it complete."""
    from seacolour.plots import make_plots
    from seacolour.report import write_report

    out = result.out
    sets = {"raw": found.images_dir,
            **{name: folders[name] for name in MODES if name in folders}}
    if journal.kept("plots"):
        result.plots = {name: out / rel for name, rel in journal.value("plots").items()}
    else:
        result.plots = make_plots(found, result.model, sets, out / "plots", options=options,
                                  overwrite=True, progress=bar("plots"))
        journal.done("plots", _own_files(out / "plots"),
                     {name: str(path.relative_to(out)) for name, path in result.plots.items()})
    if found.mesh is not None:
        from seacolour.consistency import consistency_survey
        from seacolour.texture import texture_survey

        shown = {name: folder for name, folder in sets.items() if name != "greyworld"}
        if not journal.kept("consistency"):
            consistency_survey(found.root, shown, out / "consistency", metrics=result.metrics,
                               options=options, overwrite=True, progress=bar("consistency"))
            journal.done("consistency", _own_files(out / "consistency"))
        result.consistency = out / "consistency"
        result.texture = out / "texture" / "model.ply"
        if not journal.kept("texture"):
            texture_survey(found.root, folders[mode], result.texture, overwrite=True,
                           scheduler=scheduler, strict=strict, progress=bar("texture"))
            journal.done("texture", _own_files(out / "texture"))
    result.report = out / "report" / "index.html"
    if not journal.kept("report"):
        write_report(out, out / "report", survey=found.root, command=command,
                     overwrite=True, options=options)
        journal.done("report", _own_files(out / "report"))


def _json(value: object) -> str:
    import json

    return json.dumps(value, indent=2, allow_nan=False)
