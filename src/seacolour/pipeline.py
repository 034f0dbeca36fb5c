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
``strict``. ``correct`` resumes an interrupted run of the same job (:mod:`seacolour.journal`).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from seacolour.correct import (
    MODES,
    PAPER_MODES,
    CorrectionParams,
    correct_image,
    correction_params,
)
from seacolour.fit import check_target, fit_attenuation
from seacolour.journal import Journal, file_digest, fingerprint
from seacolour.model import MODEL_NAME, load_model, save_model
from seacolour.progress import Progress
from seacolour.scheduler import Scheduler, job_chunks
from seacolour.stats import SurveyStats, accumulate, merge, range_bin_edges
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
from seacolour.survey.io import IMAGE_FORMATS, image_size, range_size, read_image, write_image

log = logging.getLogger(__name__)

DEFAULT_GRID = 4
DEFAULT_BINS = 32
DEFAULT_SAMPLE = 200
_EDGE_SAMPLE = 24  # range maps read to choose the bin edges


def _check_int(name: str, value: object, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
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
          strict: bool) -> tuple[np.ndarray, np.ndarray | None] | str:
    """The item's image and range map, or (not ``strict``) why a file of it cannot be read."""
    try:
        image, ranges = load_item(item, options)
    except UnreadableFileError as exc:
        if strict:
            raise
        return str(exc)
    _check_size(item, image, size)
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
               observer: Callable | None) -> StatsPass:
    part = StatsPass(SurveyStats.empty(size[0], size[1], edges, grid=grid))
    for item in items:
        loaded = _load(item, options, size, strict)
        if isinstance(loaded, str):
            part.skipped.append(loaded)
            continue
        accumulate(part.stats, *loaded)
        if observer is not None:
            part.observations.append(observer(item.stem, *loaded))
    return part


def _merge_passes(a: StatsPass, b: StatsPass) -> StatsPass:
    # In place: every partial feeds exactly one merge of the scheduler's tree, and a task
    # that is rerun (a lost worker) recomputes its inputs, so nothing is counted twice.
    return StatsPass(merge(a.stats, b.stats, inplace=True), a.skipped + b.skipped,
                     a.observations + b.observations)


def survey_stats(items: Sequence[SurveyItem], *, bins: int = DEFAULT_BINS,
                 grid: int = DEFAULT_GRID, options: ImageOptions | None = None,
                 scheduler: Scheduler | str | None = None, workers: int | None = None,
                 strict: bool = False, observer: Callable | None = None,
                 progress: Progress | None = None) -> StatsPass:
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
    progress : callable, optional
        ``progress(done, total)`` in images, as jobs finish.

    Returns
    -------
    StatsPass
        The statistics and the messages of the skipped images.
    """
    if not items:
        raise ValueError("items must hold at least one image")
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
    # Jobs of >= 32 images: each merge adds two full statistics (300 MB at 1360x1024).
    jobs = [[items[i] for i in job] for job in job_chunks(len(items), least=32)]
    # A left fold: each partial holds full-size statistics (300 MB at 1360x1024), and the
    # fold keeps about one per worker alive whatever the number of images.
    result = scheduler.reduce(_stats_job, jobs, _merge_passes,
                              shared=(size, edges, grid, options, bool(strict), observer),
                              weights=[len(job) for job in jobs], progress=progress,
                              split_every=None)
    if result.stats.n_images == 0:
        raise SurveyError(f"{items[0].image.parent}: none of the {len(items)} images can be "
                          f"read (first: {result.skipped[0]})")
    return result


def _check_new_file(path: Path, overwrite: bool) -> None:
    if path.exists() and not overwrite:
        raise ValueError(f"{path} exists; pass overwrite=True (--overwrite) to replace it")


def fit_survey(survey: str | os.PathLike, *, mode: str = "attenuation",
               out: str | os.PathLike | None = None, target_mean: float = 0.5,
               target_std: float = 0.16, bins: int = DEFAULT_BINS, grid: int = DEFAULT_GRID,
               sample: int | None = DEFAULT_SAMPLE, seed: int = 0,
               options: ImageOptions | None = None,
               scheduler: Scheduler | str | None = None, workers: int | None = None,
               strict: bool = False, rig: str | os.PathLike | None = None,
               robust: bool = False, overwrite: bool = False,
               progress: Progress | None = None) -> Path:
    """Fit a survey's correction model and write it (the ``fit`` stage).

    Parameters
    ----------
    survey : path-like
        Survey folder (the survey folder contract).
    mode : {"greyworld", "pixel", "attenuation", "multiview"}
        Per-channel grey-world (Eq. 8-14), per-pixel grey-world (Eq. 15-17), per-pixel
        and range (Eq. 18-22), or the physical model calibrated from cross-view
        correspondences (:mod:`seacolour.multiview`; needs ``sfm/`` and a mesh; the same
        single pass over the images gathers them).
    out : path-like, optional
        Model file; default ``SURVEY/seacolour/model.npz``.
    target_mean, target_std : float
        Desired mean and standard deviation of every channel (the paper's 0.5 and 0.16).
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
    overwrite : bool
        Replace an existing model file.
    progress : callable, optional
        ``progress(done, total)`` per image.

    Returns
    -------
    pathlib.Path
        The model file.
    """
    params, path = _fit(survey, mode=mode, out=out, target_mean=target_mean,
                        target_std=target_std, bins=bins, grid=grid, sample=sample, seed=seed,
                        options=options, scheduler=scheduler, workers=workers,
                        strict=strict, overwrite=overwrite, progress=progress, rig=rig,
                        robust=robust)
    return path


def _fit(survey, *, mode, out, target_mean, target_std, bins, grid, sample, seed, options,
         scheduler, workers, strict, overwrite, progress, rig=None, robust=False
         ) -> tuple[CorrectionParams, Path]:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    if sample is not None:
        sample = _check_int("sample", sample, 1)
    found = discover_survey(survey)
    path = Path(out) if out is not None else found.work_dir / MODEL_NAME
    _check_new_file(path, overwrite)
    check_target(target_mean, target_std)  # before the long pass, not after it
    _warn_missing_ranges(found)
    items = sample_items(found.items, sample, seed)
    scheduler = Scheduler.of(scheduler, workers)
    observer = _surface_observer(found, seed) if mode == "multiview" else None
    rig = _rig(rig)
    gathered = survey_stats(items, bins=bins, grid=grid, options=options, scheduler=scheduler,
                            strict=strict, observer=observer, progress=progress)
    _warn_skipped(gathered.skipped, "fit")
    stats = gathered.stats
    if mode in ("attenuation", "multiview") and not stats.bin_count.any():
        raise SurveyError(f"{found.root / 'ranges'}: no known range (finite, > 0) in any "
                          f"range map; mode {mode!r} needs them (or use --mode pixel)")
    # multiview models keep the paper's fit too, so that `run --compare` can show both
    fit = (fit_attenuation(stats, robust=robust,
                           mapper=lambda func, jobs: scheduler.map(func, jobs))
           if mode in ("attenuation", "multiview") else None)
    multiview = None
    if observer is not None:
        from seacolour.multiview import Observations, fit_multiview

        try:
            multiview = fit_multiview(Observations.concat(gathered.observations),
                                      stats.height, stats.width, rig=rig)
        except ValueError as exc:
            raise SurveyError(f"{found.root}: {exc}") from None
    from seacolour.ranges import read_ranges_summary

    summary = read_ranges_summary(found.root)
    # Range maps supplied with the survey are metres by the contract.
    units = "metres" if summary is None or summary.get("units") == "metres" else "model units"
    description = {"root": str(found.root.resolve()), "images": len(found.items),
                   "images_used": stats.n_images, "sample_seed": seed if sample else None,
                   "range_units": units, "skipped": gathered.skipped}
    params = correction_params(stats, mode, fit=fit, multiview=multiview,
                               target_mean=target_mean, target_std=target_std,
                               survey=description)
    return params, save_model(path, params)


def _rig(rig):
    from seacolour.multiview import Rig, read_rig

    return rig if rig is None or isinstance(rig, Rig) else read_rig(rig)


def _surface_observer(found: Survey, seed: int):
    """The sampler of surface points that the multiview calibration's pass uses."""
    from seacolour.multiview import SurfaceObserver
    from seacolour.sfm.mesh import read_mesh
    from seacolour.sfm.model import read_model

    if found.sfm is None or found.mesh is None:
        raise SurveyError(f"{found.root}: mode 'multiview' needs the SfM model (sfm/) and a "
                          "mesh (mesh.ply) to match surface points across images")
    return SurfaceObserver.of(*read_mesh(found.mesh), read_model(found.sfm), seed=seed)


def _warn_missing_ranges(found: Survey) -> None:
    missing = found.without_range
    if missing:
        log.warning("%d of %d images have no range map; they get per-pixel grey-world "
                    "corrections only (first: %s)", len(missing), len(found.items),
                    missing[0].image.name)


def _output_dir(found: Survey, out_dir: str | os.PathLike) -> Path:
    out = Path(out_dir)
    inputs = {found.images_dir.resolve(), (found.root / "ranges").resolve()}
    if out.resolve() in inputs:
        raise ValueError(f"{out}: refusing to write corrected images into an input folder")
    return out


JOURNAL = ".seacolour-correct.json"


def correct_survey(survey: str | os.PathLike, model: str | os.PathLike | CorrectionParams,
                   out_dir: str | os.PathLike, *, fmt: str = "png16",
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
    fmt : {"png16", "tif16", "jpg8"}
        Output format.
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
    if fmt not in IMAGE_FORMATS:
        raise ValueError(f"fmt must be one of {', '.join(IMAGE_FORMATS)}, got {fmt!r}")
    scheduler = Scheduler.of(scheduler, workers)
    found = discover_survey(survey)
    out = _output_dir(found, out_dir)
    suffix = IMAGE_FORMATS[fmt][0]
    targets = [out / f"{item.stem}{suffix}" for item in found.items]
    size = _image_size(found.items, options, strict)
    if isinstance(model, CorrectionParams):
        params = model
        if (params.height, params.width) != size:
            raise ValueError(f"model is for {params.width}x{params.height} images but the "
                             f"survey's are {size[1]}x{size[0]}")
        digest = _params_digest(params)
    else:
        params = load_model(model, expect_size=size)
        digest = file_digest(model)
    _preflight(found.items, size)
    job = fingerprint({"stage": "correct", "model": digest, "fmt": fmt,
                       "options": repr(options), "survey": str(found.root.resolve()),
                       "images": [item.image.name for item in found.items]})
    journal = Journal.begin(out / JOURNAL, job, targets,
                            [t for t in targets if t.exists()], overwrite)
    if params.mode in ("attenuation", "multiview"):
        _warn_missing_ranges(found)
    cameras = _cameras(found) if params.mode == "multiview" else {}
    rays = {camera: camera.pixel_rays().astype(np.float32)
            for camera in set(cameras.values())}
    todo = [(item, target, cameras.get(item.stem))
            for item, target in zip(found.items, targets, strict=True)
            if target not in journal.done]
    done = len(targets) - len(todo)

    def report(n: int, total: int) -> None:
        if progress is not None:
            progress(done + n, len(targets))

    messages = scheduler.map(_correct_job, todo,
                             shared=(params, size, fmt, options, strict, rays),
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
                 options: ImageOptions | None, strict: bool, rays: dict) -> str | None:
    item, target, camera = job
    loaded = _load(item, options, size, strict)
    if isinstance(loaded, str):
        return loaded
    write_image(target, correct_image(*loaded, params, rays=rays.get(camera)), fmt)
    return None


def _cameras(found: Survey) -> dict:
    """Image stem -> its camera in the SfM model (multiview needs the pixel rays)."""
    from seacolour.sfm.model import read_model

    if found.sfm is None:
        raise SurveyError(f"{found.root}: a multiview model needs the survey's SfM model "
                          "(sfm/) for the camera rays")
    return {view.stem: view.camera for view in read_model(found.sfm)}


def _params_digest(params: CorrectionParams) -> str:
    import hashlib

    digest = hashlib.sha256(repr((params.mode, params.target_mean, params.target_std,
                                  params.height, params.width)).encode())
    arrays = [params.global_mean, params.global_std, params.pixel_mean, params.pixel_std]
    if params.fit is not None:
        fit = params.fit
        arrays += [fit.edges, fit.a_star, fit.b, fit.c, fit.sigma_r, fit.reason]
    for array in arrays:
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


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


def run_survey(survey: str | os.PathLike, out: str | os.PathLike, *,
               mode: str = "attenuation", compare: bool = False, fmt: str = "png16",
               target_mean: float = 0.5, target_std: float = 0.16,
               bins: int = DEFAULT_BINS, grid: int = DEFAULT_GRID,
               sample: int | None = DEFAULT_SAMPLE, seed: int = 0,
               truth: str | os.PathLike | None = None, evaluate: bool = True,
               report: bool = True, command: str | None = None,
               options: ImageOptions | None = None,
               scheduler: Scheduler | str | None = None, workers: int | None = None,
               strict: bool = False, rig: str | os.PathLike | None = None,
               robust: bool = False, overwrite: bool = False,
               progress: Callable[[str], Progress] | None = None) -> RunResult:
    """Fit, correct, evaluate and report on a survey in one go (the ``run`` stage).

    Writes ``OUT/model.npz``, the corrected images in ``OUT/images/`` and, when the survey has
    an SfM model, ``OUT/metrics.json`` with the metrics of the raw and corrected images. With
    ``compare`` the other modes' corrections go to ``OUT/compare/<mode>/`` and are evaluated
    too (the statistics pass and the fit are shared). With ``report`` (and ``evaluate``) it
    then writes the plots (``OUT/plots``), the consistency maps on the mesh
    (``OUT/consistency``), the textured model of the corrected images (``OUT/texture``) and the
    HTML report ``OUT/report/index.html``; ``command`` is the command line the report shows.

    ``progress``, if given, is called with a stage name (``"fit"``, ``"correct"``,
    ``"evaluate raw"`` ...) and returns that stage's ``progress(done, total)`` callback.
    Other parameters are those of :func:`fit_survey` and :func:`correct_survey`.
    """
    from seacolour.evaluate import evaluate_survey
    from seacolour.survey.io import write_bytes_atomic

    def bar(stage: str) -> Progress | None:
        return progress(stage) if progress is not None else None

    if fmt not in IMAGE_FORMATS:
        raise ValueError(f"fmt must be one of {', '.join(IMAGE_FORMATS)}, got {fmt!r}")
    out = Path(out)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise ValueError(f"{out} exists and is not empty; pass overwrite=True (--overwrite)")
    found = discover_survey(survey)
    _output_dir(found, out / "images")
    # One statistics pass serves every mode compared: the attenuation fit (and the
    # multiview calibration) include what the simpler modes need.
    fit_mode = mode if mode == "multiview" or not compare else "attenuation"
    params, model_path = _fit(survey, mode=fit_mode, out=out / MODEL_NAME,
                              target_mean=target_mean, target_std=target_std, bins=bins,
                              grid=grid, sample=sample, seed=seed, options=options,
                              scheduler=scheduler, workers=workers, strict=strict,
                              overwrite=True, progress=bar("fit"), rig=rig, robust=robust)
    # --compare: the paper's three modes, and multiview when it is the run's mode
    modes = [m for m in MODES if m == mode or (compare and m in PAPER_MODES)]
    folders: dict[str, Path] = {}
    for name in modes:
        folder = out / "images" if name == mode else out / "compare" / name
        these = params if name == params.mode else _with_mode(params, name)
        corrected = correct_survey(survey, these, folder, fmt=fmt, overwrite=True,
                                   options=options, scheduler=scheduler, workers=workers,
                                   strict=strict, progress=bar(f"correct {name}"))
        if name == mode:
            skipped = corrected.skipped
        folders[name] = folder
    if params.mode != mode:  # the model file holds the mode asked for
        params = _with_mode(params, mode)
        save_model(model_path, params)
    result = RunResult(out, model_path, folders[mode],
                       compared={k: v for k, v in folders.items() if k != mode},
                       skipped=skipped)
    if not evaluate:
        return result
    if found.sfm is None:
        log.warning("%s has no sfm/ model: skipping the consistency metrics", found.root)
        return result
    sets = {"raw": found.images_dir, **{name: folders[name] for name in modes}}
    for name, folder in sets.items():
        result.metrics[name] = evaluate_survey(
            found.root, folder, truth, seed=seed,
            options=options if name == "raw" else None, progress=bar(f"evaluate {name}"))
    result.metrics_file = write_bytes_atomic(
        out / "metrics.json", (_json(result.metrics) + "\n").encode())
    if report:
        _report(result, found, folders, mode, options, Scheduler.of(scheduler, workers),
                strict, command, bar)
    return result


def _report(result: RunResult, found: Survey, folders: dict[str, Path], mode: str,
            options: ImageOptions | None, scheduler: Scheduler, strict: bool,
            command: str | None,
            bar: Callable[[str], Progress | None]) -> None:
    """The run's plots, surface consistency maps, textured model and HTML report."""
    from seacolour.plots import make_plots
    from seacolour.report import write_report

    out = result.out
    sets = {"raw": found.images_dir,
            **{name: folders[name] for name in MODES if name in folders}}
    result.plots = make_plots(found, result.model, sets, out / "plots", options=options,
                              overwrite=True, progress=bar("plots"))
    if found.mesh is not None:
        from seacolour.consistency import consistency_survey
        from seacolour.texture import texture_survey

        shown = {name: folder for name, folder in sets.items() if name != "greyworld"}
        consistency_survey(found.root, shown, out / "consistency", metrics=result.metrics,
                           options=options, overwrite=True, progress=bar("consistency"))
        result.consistency = out / "consistency"
        result.texture = texture_survey(found.root, folders[mode],
                                        out / "texture" / "model.ply", overwrite=True,
                                        scheduler=scheduler, strict=strict,
                                        progress=bar("texture"))
    result.report = write_report(out, out / "report", survey=found.root, command=command,
                                 overwrite=True, options=options)


def _with_mode(params: CorrectionParams, mode: str) -> CorrectionParams:
    """The same statistics and fit, applied with another correction mode."""
    return CorrectionParams(
        mode=mode, target_mean=params.target_mean, target_std=params.target_std,
        height=params.height, width=params.width, global_mean=params.global_mean,
        global_std=params.global_std, pixel_mean=params.pixel_mean,
        pixel_std=params.pixel_std,
        fit=params.fit if mode in ("attenuation", "multiview") else None,
        multiview=params.multiview if mode == "multiview" else None,
        samples=params.samples, survey=params.survey)


def _json(value: object) -> str:
    import json

    return json.dumps(value, indent=2, allow_nan=False)
