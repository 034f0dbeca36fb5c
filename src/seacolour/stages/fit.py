"""The ``fit`` stage: a survey's correction model, fitted and written.

:func:`fit_survey` checks its arguments, discovers the survey, locks the model's folder and
then: the per-image exposures (EXIF or SfM tracks), one statistics pass
(:mod:`seacolour.stages.statistics`, with the multiview observer and the tracks' sampler
riding along), the fits of the modes asked for, and for ``auto`` the choice among them
(:mod:`seacolour.stages.select`); the model file is written last.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from seacolour.checks import check_choice, check_new_file
from seacolour.correct import CorrectionParams, correction_params
from seacolour.correspondence import Tracks, read_tracks, sample_box
from seacolour.exposure import (
    ExposureFit,
    attenuation_from_tracks,
    exposure_from_values,
    fit_exposure,
)
from seacolour.fit import AttenuationFit, fit_attenuation
from seacolour.guard import OutputPathError, check_output, check_output_folder, output_lock
from seacolour.layout import MODEL_NAME
from seacolour.model import save_model
from seacolour.modes import MODES, FitModeName, range_modes
from seacolour.multiview import (
    MultiviewFit,
    Observations,
    Rig,
    SurfaceObserver,
    fit_multiview,
    read_rig,
)
from seacolour.options import DEFAULT_BINS, DEFAULT_GRID, DEFAULT_SAMPLE, ExecOptions, FitOptions
from seacolour.progress import Progress
from seacolour.ranges import read_ranges_summary
from seacolour.scheduler import Scheduler, job_chunks
from seacolour.selection import unscored_choice
from seacolour.sfm.mesh import read_mesh
from seacolour.sfm.model import check_camera_sizes, read_model
from seacolour.stages.common import _image_size, _load, _warn_missing_ranges, _warn_skipped
from seacolour.stages.select import _select_mode
from seacolour.stages.statistics import StatsPass, sample_items, survey_stats
from seacolour.stats import SurveyStats, global_moments
from seacolour.survey import ImageOptions, Survey, SurveyError, SurveyItem, discover_survey
from seacolour.survey.encoding import exposure_value, read_metadata

log = logging.getLogger(__name__)


#: What ``fit`` and ``run`` accept as a mode: every built-in correction mode, or ``auto``
#: (and any mode registered later, :func:`seacolour.modes.register_mode`).
FIT_MODES = ("auto", *MODES)


MIN_IMAGES_PER_PIXEL = 100  # the per-pixel statistics' own assumption (paper: hundreds)


def fit_survey(survey: str | os.PathLike, *, mode: FitModeName | str = "auto",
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
    fitting = FitOptions(target_mean=target_mean, target_std=target_std, bins=bins, grid=grid,
                         sample=sample, seed=seed, robust=robust, exposure=exposure,
                         reject_outliers=reject_outliers, lighting=lighting, rig=rig)
    execution = ExecOptions(scheduler=scheduler, workers=workers, strict=strict,
                            image=options, progress=progress)
    _, path = _fit(survey, mode, fitting, execution, out=out, overwrite=overwrite)
    return path


def _check_fit_args(mode: str, fitting: FitOptions) -> FitOptions:
    """The fit's arguments checked before any survey file is read (``fit`` and ``run``);
    returns ``fitting`` with ``sample`` checked."""
    # ``auto`` or any registered mode (a mode registered after import too)
    check_choice("mode", mode, ("auto", *MODES))
    return fitting.checked()


def _fit(survey, mode: str, fitting: FitOptions, execution: ExecOptions, *, out,
         overwrite: bool) -> tuple[CorrectionParams, Path]:
    fitting = _check_fit_args(mode, fitting)
    found = discover_survey(survey)
    path = Path(out) if out is not None else found.work_dir / MODEL_NAME
    # never over an image, range map or the SfM model, and not a folder path
    check_output(path, found, what="a model")
    if path.is_dir():
        raise OutputPathError(f"{path}: is a folder; give the model file's path (e.g. "
                         f"{path / MODEL_NAME})")
    check_new_file(path, overwrite)
    # One fit at a time per model folder (the survey's work folder by default).
    with output_lock(check_output_folder(path.parent), "fit"):
        return _fit_locked(found, path, mode, fitting, execution)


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


def _fit_locked(found: Survey, path: Path, mode: str, fitting: FitOptions,
                execution: ExecOptions) -> tuple[CorrectionParams, Path]:
    """:func:`_fit` once the arguments are checked and the model's folder is locked."""
    target_mean, target_std = fitting.target_mean, fitting.target_std
    bins, grid, sample, seed = fitting.bins, fitting.grid, fitting.sample, fitting.seed
    exposure, lighting = fitting.exposure, fitting.lighting
    options, strict, progress = execution.image, execution.strict, execution.progress
    # before the long pass, not after it (None: the survey's own, known after it)
    fitting.check_target()
    _warn_missing_ranges(found)
    scheduler = Scheduler.of(execution.scheduler, execution.workers)
    size = _image_size(found.items, options, strict)
    tracks = _survey_tracks(found, seed, needed=mode == "auto" or exposure == "tracks")
    has_ranges = bool(found.items) and len(found.without_range) < len(found.items)
    not_applicable = _not_applicable(found, has_ranges, tracks) if mode == "auto" else {}
    # The tracks' samples (one read of the registered images), for the exposure fit when
    # EXIF has none and for the attenuation measured on the tracks; read once, if at all.
    samples = functools.cache(lambda: None if tracks is None else _track_samples(
        found, tracks, options, size, scheduler, strict))
    gains = _exposure(found, tracks, samples, exposure)
    summary = read_ranges_summary(found.root)
    items = _without_suspect_ranges(sample_items(found.items, sample, seed), summary)
    wants_mv = any(MODES[m].needs_geometry for m in _fitted_for(mode, not_applicable))
    wants_fit = any(MODES[m].needs_fit or MODES[m].needs_ranges
                    for m in _fitted_for(mode, not_applicable))
    surface = _surface_observer(found, seed, tracks) if wants_mv else None
    # Not read for the exposure (it came from EXIF): the attenuation's track samples ride
    # along the statistics pass instead of a read of their own.
    riding = (_TrackObserver(tracks, {item.stem: item.image.name for item in items}, size)
              if wants_fit and tracks is not None and not samples.cache_info().currsize
              else None)
    observer = (surface if riding is None else riding if surface is None
                else _Observers(surface, riding))
    rig = _rig(fitting.rig)
    gathered = survey_stats(items, bins=bins, grid=grid, options=options, scheduler=scheduler,
                            strict=strict, observer=observer, exposure=gains,
                            progress=progress, reject_outliers=bool(fitting.reject_outliers))
    _warn_skipped(gathered.skipped, "fit")
    if riding is not None:
        seen = gathered.observations
        gathered = dataclasses.replace(gathered, observations=[
            pair[0] for pair in seen] if surface is not None else [])
        ridden = [pair[1] for pair in seen] if surface is not None else seen
        ridden_samples = _gather_track_samples([item.stem for item in items], ridden, tracks,
                                               normalised=True)
        samples = functools.cache(lambda: ridden_samples)
    stats = gathered.stats
    _check_spread(stats, found)
    if mode != "auto" and MODES[mode].needs_ranges and not stats.bin_count.any():
        raise SurveyError(f"{found.ranges_dir}: no known range (finite, > 0) in any "
                          f"range map; mode {mode!r} needs them (or use --mode pixel)")
    if mode == "auto" and not stats.bin_count.any():
        for name in range_modes():
            not_applicable.setdefault(name, "no known range in any range map")
    # range modes' models keep the paper's fit too (multiview's: so that `run --compare` can
    # show both)
    fit = (_attenuation(stats, fitting, scheduler, samples(), gains)
           if any(MODES[m].needs_fit or MODES[m].needs_ranges
                  for m in _fitted_for(mode, not_applicable))
           else None)
    multiview = (_calibrate_multiview(found, mode, surface, gathered, rig, lighting, gains,
                                      not_applicable)
                 if surface is not None else None)
    description = _survey_description(found, gathered, summary, gains, mode, sample, seed,
                                      fit)
    for warning in description["assumptions"]:
        log.warning("fit: %s", warning)
    # auto: the unverified pick until the candidates are scored
    base = unscored_choice(_fitted_for(mode, not_applicable)) if mode == "auto" else mode
    params = correction_params(stats, base, fit=fit, multiview=multiview,
                               target_mean=target_mean, target_std=target_std,
                               survey=description, exposure=gains)
    if mode == "auto":
        params = _select_mode(found, params, tracks, not_applicable, options, size,
                              scheduler, strict, seed, progress)
    return params, save_model(path, params)


def _calibrate_multiview(found: Survey, mode: str, observer: SurfaceObserver,
                         gathered: StatsPass, rig: Rig | None, lighting: str,
                         gains: ExposureFit | None, not_applicable: dict[str, str]
                         ) -> MultiviewFit | None:
    """The multiview calibration from the surface points the statistics pass observed; for
    ``auto``, None when it fails (the reason goes to ``not_applicable``)."""
    stats = gathered.stats
    multiview = None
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
    if multiview is not None and "normals_warning" in multiview.notes:
        log.warning("fit: multiview: %s", multiview.notes["normals_warning"])
    return multiview


def _survey_description(found: Survey, gathered: StatsPass, summary: dict | None,
                        gains: ExposureFit | None, mode: str, sample: int | None, seed: int,
                        fit: AttenuationFit | None = None) -> dict:
    """The survey's description the model file keeps (images used, range units, skipped
    files, the assumptions the survey breaks, what the robust statistics left out)."""
    stats = gathered.stats
    # Range maps supplied with the survey are metres by the contract.
    units = "metres" if summary is None or summary.get("units") == "metres" else "model units"
    return {"root": str(found.root.resolve()), "images": len(found.items),
            "images_used": stats.n_images, "sample_seed": seed if sample else None,
            "range_units": units, "skipped": gathered.skipped,
            "assumptions": _assumptions(stats, gains, mode, fit),
            "outliers": _outlier_record(stats)}


def _fitted_for(mode: str, not_applicable: dict[str, str]) -> list[str]:
    """The modes a fit in ``mode`` is for: that one, or (``auto``) every applicable one."""
    return [m for m in MODES if m not in not_applicable] if mode == "auto" else [mode]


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


@dataclasses.dataclass(frozen=True)
class TrackSamples:
    """Raw box samples of the fit part of the SfM tracks (the held-out part stays unseen):
    per observation, its value, point, image (an index of ``stems``) and covariates (log
    range, range, then a quadratic over the frame: :func:`_track_sample`)."""

    stems: list[str]
    values: np.ndarray
    point: np.ndarray
    image: np.ndarray
    covariates: np.ndarray
    normalised: bool = False  # the values divided by each image's exposure already


def _track_samples(found: Survey, tracks: Tracks, options: ImageOptions | None,
                   size: tuple[int, int], scheduler: Scheduler, strict: bool
                   ) -> TrackSamples | None:
    """One read of the registered images for their tracks' samples (None: fewer than two
    images, or no observation)."""
    items = [item for item in found.items if tracks.image_index(item.image.name) is not None]
    if len(items) < 2:
        return None
    jobs = [[items[i] for i in job] for job in job_chunks(len(items), least=4)]
    parts = scheduler.map(_track_sample_job, jobs, shared=(tracks, options, size, strict),
                          progress=None)
    return _gather_track_samples([item.stem for item in items],
                                 [one for part in parts for one in part], tracks)


def _gather_track_samples(stems: list[str], parts: Sequence[tuple | None], tracks: Tracks,
                          normalised: bool = False) -> TrackSamples | None:
    """:class:`TrackSamples` of the per-image samples ``(stem, obs, values, covariates)``
    (None entries: images without tracks), each stem an entry of ``stems``."""
    values, point, image, extra = [], [], [], []
    index = {stem: k for k, stem in enumerate(stems)}
    for part in parts:
        if part is None:
            continue
        stem, obs, sampled, covariates = part
        values.append(sampled)
        point.append(tracks.point[obs])
        image.append(np.full(len(obs), index[stem], np.int64))
        extra.append(covariates)
    if not values:
        return None
    return TrackSamples(stems, np.concatenate(values), np.concatenate(point),
                        np.concatenate(image), np.concatenate(extra), normalised)


@dataclasses.dataclass(frozen=True)
class _TrackObserver:
    """The tracks' samples of each image the statistics pass reads (divided by the image's
    exposure there already): the attenuation measured on the tracks then needs no read of
    its own when the exposure came from EXIF (else the exposure fit has read them)."""

    tracks: Tracks
    names: dict[str, str]  # stem -> the image's file name, as the SfM model names it
    size: tuple[int, int]

    def __call__(self, stem: str, image: np.ndarray, ranges: np.ndarray | None):
        name = self.names.get(stem)
        if name is None or self.tracks.image_index(name) is None:
            return None
        return _track_sample(stem, name, image, ranges, self.tracks, self.size)


@dataclasses.dataclass(frozen=True)
class _Observers:
    """Two observers of one statistics pass; each image's results as a pair."""

    surface: Callable
    tracks: Callable

    def __call__(self, stem: str, image: np.ndarray, ranges: np.ndarray | None) -> tuple:
        return self.surface(stem, image, ranges), self.tracks(stem, image, ranges)


#: The error assumed of per-range grey world's ``b`` (Eq. 21), times the survey's mean range
#: (scale-free: 0.02/m at 2.5 m): the tracks' ``b`` and grey world's are combined by inverse
#: variance with it, so the tracks' count in proportion to how well they pin ``b``, with no
#: threshold to flip at. Grey world's error is a bias (coloured material at a biased range
#: reads as attenuation): on the simulator's eq7 preset it read b 30% low (0.32 against
#: 0.45, 0.13 times the mean range of 2.6), where the tracks' errors are 0.004-0.006 times.
GREY_WORLD_B_ERROR = 0.05


def _attenuation(stats: SurveyStats, fitting: FitOptions, scheduler: Scheduler,
                 samples: TrackSamples | None, gains: ExposureFit | None) -> AttenuationFit:
    """The paper's attenuation fit (Eq. 21-22), with ``b`` and ``c`` measured on the SfM
    tracks too (:func:`seacolour.exposure.attenuation_from_tracks`): per-range grey world
    reads coloured material at a biased range as attenuation, and trades ``c`` for ``b``; on
    the tracks each point's own reflectance cancels. Per channel, the two are combined by
    inverse variance (grey world's error :data:`GREY_WORLD_B_ERROR` / the mean range, the
    tracks' their standard error); grey world then fits ``a*`` per cell at that ``b``, ``c``.
    """
    def mapper(func, jobs):
        return scheduler.map(func, jobs)

    grey = fit_attenuation(stats, robust=fitting.robust, mapper=mapper)
    if samples is None or not np.isfinite(samples.covariates[:, 1]).any():
        return grey
    scale = np.array([1.0 if gains is None or samples.normalised else gains.gain(stem)
                      for stem in samples.stems])
    prior = GREY_WORLD_B_ERROR / _mean_range(stats)
    measured = attenuation_from_tracks(samples.values, samples.point, samples.image,
                                       samples.covariates[:, 1], samples.covariates[:, 3:5],
                                       gains=scale[samples.image])
    b_grey, c_grey = _shared_values(grey)
    # Grey world's bias shows where it disagrees with the tracks by more than their error
    # allows: its error is then at least that disagreement (a random-effects estimate of
    # its bias from the one pair), so a clear disagreement does not pull b halfway back.
    with np.errstate(invalid="ignore"):
        shown = np.nan_to_num(np.subtract(measured.b, b_grey) ** 2
                              - np.square(measured.error), nan=0.0)
    prior_error = np.sqrt(np.maximum(prior ** 2, shown))
    weights = measured.weights(prior_error)
    b_known, c_known = [np.nan] * 3, [np.nan] * 3
    for ch, w in enumerate(weights):
        if np.isfinite(b_grey[ch]):
            if w > 0:
                b_known[ch] = w * measured.b[ch] + (1.0 - w) * b_grey[ch]
                c_known[ch] = w * measured.offset[ch] + (1.0 - w) * c_grey[ch]
        elif w >= 0.5:  # grey world fell back: the tracks alone, where they pin b as well
            b_known[ch], c_known[ch] = measured.b[ch], measured.offset[ch]
    log.info("fit: attenuation b on the SfM tracks: %s, per-range grey world's %s "
             "(+/- %s): weights of the tracks %s", measured.describe(),
             " / ".join(f"{b:.3f}" if np.isfinite(b) else "n/a (fell back)" for b in b_grey),
             " / ".join(f"{e:.3g}" for e in prior_error),
             " / ".join(f"{w:.2f}" for w in weights))
    fit = grey if np.isnan(b_known).all() else fit_attenuation(
        stats, robust=fitting.robust, mapper=mapper, b_known=b_known, c_known=c_known)

    def finite(values):
        return [float(v) if np.isfinite(v) else None for v in values]

    return dataclasses.replace(fit, options={**fit.options, "b_tracks": {
        "b": finite(measured.b), "error": finite(measured.error),
        "c": finite(measured.offset), "observations": list(measured.observations),
        "weight": [float(w) for w in weights], "grey_world_b": finite(b_grey),
        "grey_world_c": finite(c_grey), "grey_world_error": prior_error.tolist()}})


def _shared_values(fit: AttenuationFit) -> tuple[np.ndarray, np.ndarray]:
    """Per channel, the ``b`` and ``c`` a shared (``share="image"``) fit gives its fitted
    cells (NaN where it fitted none)."""
    b, c = np.full(3, np.nan), np.full(3, np.nan)
    for ch in range(3):
        fitted = fit.fitted[..., ch]
        if fitted.any():
            b[ch] = float(np.median(fit.b[..., ch][fitted]))
            c[ch] = float(np.median(fit.c[..., ch][fitted]))
    return b, c


def _mean_range(stats: SurveyStats) -> float:
    """The count-weighted mean range of the survey's binned samples."""
    count = float(stats.bin_count.sum())
    return float(stats.bin_moments[..., 1].sum()) / count if count > 0 else 1.0


def _exposure(found: Survey, tracks: Tracks | None,
              samples: Callable[[], TrackSamples | None], source: str) -> ExposureFit | None:
    """Per-image exposures: recorded in EXIF, or fitted to the SfM tracks' luminance
    (``samples()``: the tracks' samples, read when first asked for)."""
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
    samples = samples()
    if samples is None:
        return None
    extra = samples.covariates
    ranged = bool(np.isfinite(extra[:, :2]).any())
    if not ranged:
        extra = extra[:, 2:3]  # no range maps: radial vignetting only
    fitted = fit_exposure(samples.values, samples.point, samples.image, samples.stems,
                          covariates=extra, range_terms=(0, 1) if ranged else (),
                          lighting_terms=(3, 4, 5, 6) if ranged else ())
    if fitted.source == "none":
        return None
    log.info("exposure from %d correspondences: brightest/darkest frame %.2fx (%.2fx for "
             "exposure only); brightness falls with range as %s", fitted.observations,
             fitted.spread, ExposureFit(fitted.free_gains or fitted.gains).spread,
             fitted.fall_off)
    return fitted


def _recorded_exposure(path: Path) -> float | None:
    try:
        return exposure_value(read_metadata(path))
    except (OSError, ValueError):
        return None


def _track_sample_job(items: Sequence[SurveyItem], tracks: Tracks,
                      options: ImageOptions | None, size: tuple[int, int], strict: bool
                      ) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """:func:`_track_sample` of each readable image of ``items``."""
    out = []
    for item in items:
        loaded = _load(item, options, size, strict)
        if not isinstance(loaded, str):
            out.append(_track_sample(item.stem, item.image.name, *loaded, tracks, size))
    return out


def _track_sample(stem: str, name: str, image: np.ndarray, ranges: np.ndarray | None,
                  tracks: Tracks, size: tuple[int, int]
                  ) -> tuple[str, np.ndarray, np.ndarray, np.ndarray]:
    """Box samples of one image at the fit part of its tracks (the held-out part stays
    unseen), with what else sets their brightness: log range, range, a quadratic over the
    frame."""
    obs = tracks.in_image(name, "fit")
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
    return stem, obs[inside], values[inside], covariates[inside]


def _not_applicable(found: Survey, has_ranges: bool, tracks: Tracks | None) -> dict[str, str]:
    """Mode -> why ``--mode auto`` cannot try it on this survey."""
    reasons = {}
    for name, spec in MODES.items():
        if spec.needs_geometry and (found.sfm is None or found.mesh is None):
            reasons[name] = "needs the SfM model (sfm/) and a mesh (mesh.ply)"
        elif spec.needs_ranges and not has_ranges:
            reasons[name] = "no range maps (ranges/)"
    return reasons


def _assumptions(stats: SurveyStats, exposure: ExposureFit | None, mode: str,
                 fit: AttenuationFit | None = None) -> list[str]:
    """The paper's assumptions that this survey breaks, each with the number that shows it."""
    out = []
    tracks = (fit.options.get("b_tracks") if fit is not None else None) or {}
    loose, neither = [], []
    for channel, error, prior, weight, grey_b in zip(
            "RGB", tracks.get("error") or [], tracks.get("grey_world_error") or [],
            tracks.get("weight") or [], tracks.get("grey_world_b") or [], strict=False):
        shown = "n/a" if error is None else f"+/- {error:.3g}"
        if weight < 0.5 and grey_b is not None:
            loose.append(f"{channel} {shown} against +/- {prior:.3g} (weight "
                         f"{100 * weight:.0f}%)")
        elif weight < 0.5:
            neither.append(f"{channel} (tracks {shown})")
    if (loose or neither) and (mode == "auto" or MODES[mode].needs_fit):
        if loose:
            out.append(f"the SfM tracks pin the attenuation b less well than per-range grey "
                       f"world: {', '.join(loose)}; there b leans on grey world's (Eq. 21), "
                       "which reads colour at a biased range as attenuation")
        if neither:
            out.append(f"neither the SfM tracks nor per-range grey world pin the attenuation "
                       f"b of {', '.join(neither)}: that channel falls back (Eq. 15)")
    per_pixel = int(np.median(stats.pixel_count)) if stats.pixel_count.size else 0
    if per_pixel < MIN_IMAGES_PER_PIXEL and (mode == "auto" or MODES[mode].per_pixel):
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
                           f"{lo:.3g} and {hi:.3g} (Eq. 21 cannot separate attenuation from "
                           "reflectance without it)")
    evidence = exposure.lighting_evidence if exposure is not None \
        and exposure.source == "correspondences" and (
            mode == "auto" or MODES[mode].needs_geometry) else ""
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


def _rig(rig):
    return rig if rig is None or isinstance(rig, Rig) else read_rig(rig)


def _surface_observer(found: Survey, seed: int, tracks: Tracks | None = None):
    """The sampler of surface points that the multiview calibration's pass uses, and of
    the tracks' fit part that chooses its normals and lighting (:class:`SurfaceObserver`)."""
    if found.sfm is None or found.mesh is None:
        raise SurveyError(f"{found.root}: mode 'multiview' needs the SfM model (sfm/) and a "
                          "mesh (mesh.ply) to match surface points across images")
    views = read_model(found.sfm)
    check_camera_sizes(views, {item.stem: item.image for item in found.items}, found.sfm)
    return SurfaceObserver.of(*read_mesh(found.mesh), views, seed=seed, tracks=tracks)
