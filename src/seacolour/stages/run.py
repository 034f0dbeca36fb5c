"""The ``run`` stage: fit, correct, evaluate and report on a survey in one go.

:func:`run_survey` checks every input first (:func:`_check_run`), then runs its steps, each
returning the paths it wrote into the run folder (:class:`seacolour.layout.RunLayout`) and
kept by a rerun of the same job (the run's journal): :func:`_raw_metrics_step` (the raw
images' metrics, first: a set they refuse is refused before the fit writes), :func:`_fit_step`
(the model), :func:`_correct_step` (the corrected images of each mode), :func:`_metrics_step`
(``metrics.json``) and :func:`_report` (plots, consistency maps, textured model, HTML page).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from seacolour.consistency import consistency_survey
from seacolour.correct import CorrectionParams
from seacolour.errors import SeacolourError
from seacolour.evaluate import check_truth_folder, evaluate_survey, true_geometry
from seacolour.guard import check_output, check_output_folder, output_lock, survey_inputs
from seacolour.journal import fingerprint, remove_temporaries
from seacolour.layout import LOCK_NAME, RANGES_JSON, RUN_JOURNAL, RunLayout
from seacolour.model import load_model, save_model
from seacolour.modes import MODES, PAPER_MODES, FitModeName
from seacolour.options import DEFAULT_BINS, DEFAULT_GRID, DEFAULT_SAMPLE, ExecOptions, FitOptions
from seacolour.plots import make_plots
from seacolour.progress import Progress
from seacolour.report import write_report
from seacolour.scheduler import Scheduler
from seacolour.sfm.mesh import read_mesh
from seacolour.sfm.model import read_model
from seacolour.stages.common import _image_size
from seacolour.stages.correct import _check_format, _output_dir, correct_survey
from seacolour.stages.fit import _check_fit_args, _fit, _rig, _surface_observer
from seacolour.survey import ImageOptions, Survey, SurveyError, discover_survey
from seacolour.survey.io import TEMP_PREFIX, write_bytes_atomic
from seacolour.texture import texture_survey

log = logging.getLogger(__name__)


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


#: Fewest images that must see a surface point for ``run``'s metrics (the ``min_views`` of
#: :func:`seacolour.evaluate.evaluate_survey`): a survey with fewer images cannot be scored.
RUN_MIN_VIEWS = 3
#: Fewest images ``run`` fits on: the statistics are moments across images.
RUN_MIN_IMAGES = 2


@dataclass
class _RunPlan:
    """What :func:`_check_run` found valid: the survey, the run folder, the fit's options
    (``sample`` checked, the rig read) and the job."""

    found: Survey
    out: Path
    fitting: FitOptions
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


def _check_run(survey, out, *, mode: str, compare: bool, fmt: str, output_encoding: str,
               truth, evaluate: bool, report: bool, fitting: FitOptions,
               execution: ExecOptions) -> _RunPlan:
    """Every check of the ``run`` stages, before any of them writes: the same checks the
    stages make (arguments, survey, image sizes, SfM model, mesh, ground truth, output
    folders), so that a bad input is refused with nothing written rather than after the
    fit and the correction."""
    _check_format(fmt, output_encoding)
    fitting = _check_fit_args(mode, fitting)
    sample, seed, rig = fitting.sample, fitting.seed, fitting.rig
    options, strict = execution.image, execution.strict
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
        check_truth_folder(truth)
    inputs = [truth, None if rig is None or not isinstance(rig, (str, os.PathLike)) else rig]
    check_output(out, found, inputs=inputs, what="a run")
    layout = RunLayout(out)
    folders = [layout.images, *(layout.compared(m) for m in PAPER_MODES if compare)]
    for folder in folders:
        _output_dir(found, folder)
    rig = _rig(rig)
    _image_size(found.items, options, strict)  # every header's size, then one image decoded
    # the modes fitted from the SfM model and the mesh (auto may fit them)
    geometric = mode == "auto" or MODES[mode].needs_geometry
    if mode != "auto" and geometric and (found.sfm is None or found.mesh is None):
        _surface_observer(found, seed)  # refused, naming what multiview lacks
    wants_mesh = (geometric or evaluates) and found.mesh is not None
    if wants_mesh:
        read_mesh(found.mesh)
    if found.sfm is not None and (evaluates or geometric):
        views = read_model(found.sfm)
        geometry = true_geometry(truth) if evaluates else {}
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
           "fmt": fmt, "output_encoding": output_encoding,
           "target_mean": fitting.target_mean, "target_std": fitting.target_std,
           "bins": fitting.bins, "grid": fitting.grid, "sample": sample,
           "seed": seed, "truth": None if truth is None else str(Path(truth).resolve()),
           "evaluate": bool(evaluate), "report": bool(report), "options": repr(options),
           "strict": bool(strict), "robust": bool(fitting.robust), "exposure": fitting.exposure,
           "reject_outliers": bool(fitting.reject_outliers), "lighting": fitting.lighting,
           "rig": None if rig is None else repr(rig)}
    return _RunPlan(found, out, dataclasses.replace(fitting, rig=rig),
                    json.loads(json.dumps(job, default=str)))


def _inputs_digest(found: Survey) -> str:
    """Fingerprint of the survey's input files (path, size, modification time): a run is
    continued only on the inputs it started on."""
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
        path = RunLayout(out).journal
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
        record = {"job": self.job, "stages": self.stages, "complete": complete}
        write_bytes_atomic(self.path, (json.dumps(record, indent=2) + "\n").encode())


def run_survey(survey: str | os.PathLike, out: str | os.PathLike, *,
               mode: FitModeName | str = "auto", compare: bool = False, fmt: str = "auto",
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
    fitting = FitOptions(target_mean=target_mean, target_std=target_std, bins=bins, grid=grid,
                         sample=sample, seed=seed, robust=robust, exposure=exposure,
                         reject_outliers=reject_outliers, lighting=lighting, rig=rig)
    # progress here makes one callback per stage (``bar`` in :func:`_run_stages`)
    execution = ExecOptions(scheduler=scheduler, workers=workers, strict=strict,
                            image=options)
    plan = _check_run(survey, out, mode=mode, compare=compare, fmt=fmt,
                      output_encoding=output_encoding, truth=truth, evaluate=evaluate,
                      report=report, fitting=fitting, execution=execution)
    journal = _RunJournal.begin(plan.out, plan.job, overwrite)
    with output_lock(plan.out, "run"):
        # what a killed run's atomic writes left half done (only ours: TEMP_PREFIX)
        remove_temporaries({plan.out, *(p for p in plan.out.rglob("*") if p.is_dir())})
        journal.save()
        try:
            result = _run_stages(plan, journal, execution, mode=mode, compare=compare,
                                 fmt=fmt, output_encoding=output_encoding, truth=truth,
                                 evaluate=evaluate, report=report, command=command,
                                 overwrite=overwrite, progress=progress)
        except Exception:
            # A bad input only the fit's pass finds (a range map of negative values): if
            # nothing but the journal was written, leave nothing. Not on Ctrl-C (a
            # BaseException): that run is to be continued.
            if _own_files(plan.out) == [journal.path]:
                journal.path.unlink()
            raise
        journal.save(complete=True)
    return result


def _run_stages(plan: _RunPlan, journal: _RunJournal, execution: ExecOptions, *, mode,
                compare, fmt, output_encoding, truth, evaluate, report, command, overwrite,
                progress) -> RunResult:
    """:func:`run_survey`'s stages, each kept when the journal has it complete: the fit,
    the corrections, the metrics, then the report's plots, maps and page."""
    def bar(stage: str) -> Progress | None:
        return progress(stage) if progress is not None else None

    # The raw images first: they need no model, and a set the metrics refuse (constant
    # images, no point seen by enough of them) is refused before the fit writes anything.
    scored = evaluate and plan.found.sfm is not None
    raw = _raw_metrics_step(plan, journal, execution, truth=truth, bar=bar) if scored else None
    model_path, fit_kept = _fit_step(plan, journal, execution, mode=mode, compare=compare,
                                     bar=bar)
    # The correction is that of the model file (as `correct --model` makes it), also when
    # the fit is kept from an interrupted run.
    params = load_model(model_path)
    chosen = params.mode
    # correct's own journal keeps the images already made with this model; a new fit (even
    # of the same job) redoes them all
    folders, skipped = _correct_step(plan, params, execution, compare=compare, fmt=fmt,
                                     output_encoding=output_encoding,
                                     overwrite=overwrite or not fit_kept, bar=bar)
    result = RunResult(plan.out, model_path, folders[chosen],
                       compared={k: v for k, v in folders.items() if k != chosen},
                       skipped=skipped)
    if not evaluate:
        return result
    if plan.found.sfm is None:
        log.warning("%s has no sfm/ model: skipping the consistency metrics", plan.found.root)
        return result
    result.metrics_file, result.metrics = _metrics_step(plan, journal, execution, folders,
                                                        raw, truth=truth, bar=bar)
    if report:
        _report(result, plan.found, folders, chosen, execution.image,
                Scheduler.of(execution.scheduler, execution.workers), execution.strict,
                command, bar, journal)
    return result


def _fit_step(plan: _RunPlan, journal: _RunJournal, execution: ExecOptions, *, mode: str,
              compare: bool, bar: Callable[[str], Progress | None]) -> tuple[Path, bool]:
    """The run's model file (``OUT/model.npz``), and whether it was kept from an earlier
    run of the job."""
    model_path = RunLayout(plan.out).model
    fit_kept = journal.kept("fit")
    if not fit_kept:
        # One statistics pass serves every mode compared: the attenuation fit (and the
        # multiview calibration) include what the simpler modes need; auto fits them all.
        # (--compare: a model with the paper's fit, that of a range mode)
        fit_mode = (mode if mode == "auto" or not compare or MODES[mode].needs_ranges
                    else "attenuation")
        fitted, _ = _fit(plan.found.root, fit_mode, plan.fitting,
                         dataclasses.replace(execution, progress=bar("fit")), out=model_path,
                         overwrite=True)
        chosen = fitted.mode if mode == "auto" else mode
        if fitted.mode != chosen:  # the model file holds the mode asked for
            save_model(model_path, fitted.with_mode(chosen))
        journal.done("fit", [model_path])
    return model_path, fit_kept


def _correct_step(plan: _RunPlan, params: CorrectionParams, execution: ExecOptions, *,
                  compare: bool, fmt: str, output_encoding: str, overwrite: bool,
                  bar: Callable[[str], Progress | None]) -> tuple[dict[str, Path], list[str]]:
    """The folders of the corrected images by mode (the model's in ``OUT/images``, with
    ``compare`` the paper's other modes in ``OUT/compare/<mode>``), and the images the
    model's correction skipped."""
    layout = RunLayout(plan.out)
    chosen = params.mode
    # --compare: the paper's three modes beside the run's own
    modes = [m for m in MODES if m == chosen or (compare and m in PAPER_MODES)]
    folders: dict[str, Path] = {}
    skipped: list[str] = []
    for name in modes:
        folder = layout.images if name == chosen else layout.compared(name)
        corrected = correct_survey(plan.found.root, params.with_mode(name), folder, fmt=fmt,
                                   output_encoding=output_encoding, overwrite=overwrite,
                                   options=execution.image, scheduler=execution.scheduler,
                                   workers=execution.workers, strict=execution.strict,
                                   progress=bar(f"correct {name}"))
        if name == chosen:
            skipped = corrected.skipped
        folders[name] = folder
    return folders, skipped


def _evaluate_set(plan: _RunPlan, execution: ExecOptions, name: str, folder: Path, *, truth,
                  bar: Callable[[str], Progress | None]) -> dict:
    """The metrics of one image set of the run (``raw``: the survey's own images)."""
    found, options = plan.found, execution.image
    return evaluate_survey(
        found.root, folder, truth, seed=plan.fitting.seed, min_views=RUN_MIN_VIEWS,
        options=options if name == "raw" else None, progress=bar(f"evaluate {name}"),
        reference=None if name == "raw" else found.images_dir, reference_options=options)


def _raw_metrics_step(plan: _RunPlan, journal: _RunJournal, execution: ExecOptions, *, truth,
                      bar: Callable[[str], Progress | None]) -> dict:
    """The metrics of the survey's raw images, kept in the journal until ``metrics.json``
    is written with them."""
    if journal.kept("raw metrics"):
        return journal.value("raw metrics")
    metrics = _evaluate_set(plan, execution, "raw", plan.found.images_dir, truth=truth,
                            bar=bar)
    journal.done("raw metrics", [], metrics)
    return metrics


def _metrics_step(plan: _RunPlan, journal: _RunJournal, execution: ExecOptions,
                  folders: dict[str, Path], raw: dict, *, truth,
                  bar: Callable[[str], Progress | None]) -> tuple[Path, dict]:
    """``OUT/metrics.json`` (the metrics of the raw images, ``raw``, and of every corrected
    set), and the metrics."""
    metrics_path = RunLayout(plan.out).metrics
    if journal.kept("metrics"):
        return metrics_path, json.loads(metrics_path.read_text())
    metrics = {"raw": raw}
    for name, folder in folders.items():
        metrics[name] = _evaluate_set(plan, execution, name, folder, truth=truth, bar=bar)
    write_bytes_atomic(metrics_path, (_json(metrics) + "\n").encode())
    journal.done("metrics", [metrics_path])
    return metrics_path, metrics


def _report(result: RunResult, found: Survey, folders: dict[str, Path], mode: str,
            options: ImageOptions | None, scheduler: Scheduler, strict: bool,
            command: str | None, bar: Callable[[str], Progress | None],
            journal: _RunJournal) -> None:
    """The run's plots, surface consistency maps, textured model and HTML report; each
    kept when the journal has it complete."""
    out = result.out
    layout = RunLayout(out)
    sets = {"raw": found.images_dir,
            **{name: folders[name] for name in MODES if name in folders}}
    if journal.kept("plots"):
        result.plots = {name: out / rel for name, rel in journal.value("plots").items()}
    else:
        result.plots = make_plots(found, result.model, sets, layout.plots, options=options,
                                  overwrite=True, progress=bar("plots"))
        journal.done("plots", _own_files(layout.plots),
                     {name: str(path.relative_to(out)) for name, path in result.plots.items()})
    if found.mesh is not None:
        shown = {name: folder for name, folder in sets.items() if name != "greyworld"}
        if not journal.kept("consistency"):
            consistency_survey(found.root, shown, layout.consistency, metrics=result.metrics,
                               options=options, overwrite=True, progress=bar("consistency"))
            journal.done("consistency", _own_files(layout.consistency))
        result.consistency = layout.consistency
        result.texture = layout.texture
        if not journal.kept("texture"):
            texture_survey(found.root, folders[mode], result.texture, overwrite=True,
                           scheduler=scheduler, strict=strict, progress=bar("texture"))
            journal.done("texture", _own_files(layout.texture_dir))
    result.report = layout.report
    if not journal.kept("report"):
        write_report(out, layout.report_dir, survey=found.root, command=command,
                     overwrite=True, options=options)
        journal.done("report", _own_files(layout.report_dir))


def _json(value: object) -> str:
    return json.dumps(value, indent=2, allow_nan=False)
