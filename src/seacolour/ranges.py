"""Range maps from a structure-from-motion model (Sec. III-A of Bryson et al.).

A range map holds, per pixel, the Euclidean distance from the camera centre to the surface
point the pixel sees (not the z-depth), NaN where unknown. It is aligned with the image *as
stored*: for a camera model with lens distortion, pixel ``[i, j]`` gets the range along the
undistorted ray of the distorted pixel centre ``(j + 0.5, i + 0.5)``, so range maps never need
undistorting and line up with the raw images pixel for pixel.

Two methods:

``mesh``
    The first surface point along each pixel's ray on a triangle mesh of the scene; a miss is
    unknown. Two exact engines (:class:`MeshRanges`): by default a z-buffer rasteriser in
    numba (:class:`Rasteriser`: the nearest triangle whose projection holds the pixel,
    intersected with the pixel's ray in float64), which falls back to Embree ray casting
    (via embreex, :class:`RayCaster`) for views it cannot project (faces crossing the camera
    plane); or Embree throughout. They agree to Embree's float32 precision; the rasteriser is
    ~10x faster on a 1M-triangle mesh (``benchmarks/bench_ranges.py``).
``points``
    The paper's approach: the sparse SfM points an image observes (its feature tracks) are
    projected into it and their ranges interpolated linearly over a Delaunay triangulation
    of the projections; pixels outside the triangulation's hull are unknown. Interpolation is
    of inverse depth in undistorted normalised coordinates, which is exact for the planar
    triangle spanned by three points in 3D.

Inputs and their frames
-----------------------
* A COLMAP model (``SURVEY/sfm`` or ``sfm=``; text or binary, any COLMAP camera model) and
  optionally a mesh (``SURVEY/mesh.ply|obj`` or ``mesh=``, PLY or OBJ) **in the model's world
  frame and units**: COLMAP's own meshers, OpenMVS run on the COLMAP model
  (``InterfaceCOLMAP``), or :mod:`seacolour.sfm.meshing`. Image names in the model are
  matched to ``images/`` by stem (directories and suffix dropped).
* An Agisoft Metashape ``cameras.xml`` (``metashape=``) and the mesh exported from the same
  chunk; see :mod:`seacolour.sfm.metashape` for its frames (world or chunk-internal, picked
  automatically) and units.

A mesh in another frame is refused before anything is written: a coarse grid of rays from
every camera is cast first, and if most miss the mesh the error says so.

Units
-----
Ranges are in the units of the model. A COLMAP model has metric units only if something
scaled it (``seacolour sfm --scale-from``, which records it in ``sfm/seacolour.json``); a
Metashape chunk is metric when it has a chunk transform (markers, scale bars or camera
references). Otherwise the ranges are in *model units*; ``scale`` converts them to metres.
The correction itself only needs ranges up to a common scale factor: the attenuation
coefficient ``b`` of ``exp(-b d)`` absorbs it (``b' d' = b d`` for ``d' = s d``, ``b' = b /
s``), so model units give the same corrected images, only ``b`` is no longer per metre.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import os
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from seacolour.checks import check_positive_number
from seacolour.errors import SeacolourError
from seacolour.geometry import (
    ENGINES,
    MeshRanges,
    farthest_range,
    hit_fraction,
    interpolate_point_ranges,
    mesh_coverage,
    point_residual,
    points_in_view,
)
from seacolour.guard import output_lock
from seacolour.journal import Journal, file_digest, fingerprint
from seacolour.layout import RANGES_JOURNAL, RANGES_JSON, SurveyLayout
from seacolour.progress import Progress
from seacolour.scheduler import Scheduler
from seacolour.sfm.mesh import read_mesh
from seacolour.sfm.metashape import read_metashape
from seacolour.sfm.model import Camera, View, read_model, read_points
from seacolour.survey.contract import discover_survey
from seacolour.survey.images import image_stem
from seacolour.survey.io import (
    RANGE_SUFFIXES,
    SurveyError,
    image_size,
    read_range,
    write_bytes_atomic,
    write_range,
)

RANGE_METHODS = ("mesh", "points")
#: Range maps whose median relative residual at the SfM points they observe exceeds this are
#: listed in a warning and in the summary (``suspect``); see :func:`point_residual`.
RESIDUAL_WARN = 0.10
log = logging.getLogger(__name__)
#: Bounds in metres on the ranges a ``scale`` may produce (no camera sees a surface 1000 km
#: away or a micrometre in front of it): beyond them a scale is a typo, and past float32's
#: ~3e38 every range would turn unknown (inf) without a word.
SANE_RANGES_M = (1e-6, 1e6)


# --------------------------------------------------------------------------------------------
# The `ranges` stage: a survey folder in, ranges/<stem>.tif out.


@dataclass(frozen=True)
class RangesResult:
    """What :func:`compute_ranges` did.

    Attributes
    ----------
    written : list of Path
        The range maps written, one per registered image of the survey, sorted by stem.
    missing_from_model : list of str
        Survey images (file names) the camera model does not contain: no range map written.
    not_in_survey : list of str
        Image names of the model with no file in ``images/`` (ignored).
    empty : list of str
        Stems whose range map came out all unknown (nothing of the surface in view).
    coverage : dict of str to float
        Fraction of known pixels per stem.
    method : str
        ``"mesh"`` or ``"points"``.
    units_metric : bool
        Ranges are in metres; otherwise in model units (see the module docstring).
    scale : float
        The factor applied to model units.
    model : Path
        The camera model read (COLMAP folder or Metashape ``cameras.xml``).
    mesh : Path or None
        The mesh ray-cast (``method="mesh"``).
    frame : str
        For Metashape, which frame the mesh matched: ``"chunk"`` (the chunk transform
        applied) or ``"internal"``; ``"model"`` for COLMAP.
    hit_fraction : float or None
        Fraction of coarse sample rays that hit the mesh (``method="mesh"``).
    notes : list of str
        Things worth telling the user (unaligned cameras, frame choice, ...).
    engine : str or None
        ``"raster"`` or ``"embree"`` (``method="mesh"``).
    fallbacks : int
        Views the rasteriser handed to Embree.
    residuals : dict of str to float
        Per stem, :func:`point_residual` of its range map (COLMAP models with tracks; NaN
        with too few points in the map).
    """

    written: list[Path]
    missing_from_model: list[str]
    not_in_survey: list[str]
    empty: list[str]
    coverage: dict[str, float]
    method: str
    units_metric: bool
    scale: float
    model: Path
    mesh: Path | None = None
    frame: str = "model"
    hit_fraction: float | None = None
    notes: list[str] = field(default_factory=list)
    engine: str | None = None
    fallbacks: int = 0
    residuals: dict[str, float] = field(default_factory=dict)

    @property
    def suspect(self) -> list[str]:
        """Stems whose range map disagrees with its SfM points (residual > RESIDUAL_WARN)."""
        return sorted(s for s, r in self.residuals.items() if r > RESIDUAL_WARN)

    @property
    def units(self) -> str:
        """``"metres"`` or ``"model units"``."""
        return "metres" if self.units_metric else "model units"


def _check_scaled_extent(scale: float, factor: float, views: Sequence[View],
                         geometry: np.ndarray) -> None:
    """Refuse a ``scale`` that would put the ranges outside :data:`SANE_RANGES_M`."""
    with np.errstate(all="ignore"):
        far = farthest_range(views, geometry) * factor
    lo, hi = SANE_RANGES_M
    if far == 0.0:
        return  # no geometry in view: nothing to scale
    if not math.isfinite(far) or far > hi:
        raise SeacolourError(f"scale {scale:g} makes the ranges up to {far:.3g} m, beyond "
                             f"{hi:g} m: pass the metres per model unit")
    if far < lo:
        raise SeacolourError(f"scale {scale:g} makes every range below {far:.3g} m, under "
                             f"{lo:g} m: pass the metres per model unit")


def _sfm_metric(sfm_dir: Path) -> bool:
    meta = sfm_dir / "seacolour.json"
    if not meta.is_file():
        return False
    try:
        return json.loads(meta.read_text()).get("units") == "metres"
    except (OSError, ValueError, AttributeError):
        return False


def _frames_from_model(survey_root: Path, sfm: Path | None, metashape: Path | None,
                       default_sfm: Path | None):
    """[(frame name, views, extra scale)], model path, units metric, notes."""
    if metashape is not None:
        if sfm is not None:
            raise SeacolourError("give either sfm (a COLMAP model) or metashape (cameras.xml), "
                                 "not both")
        chunk = read_metashape(metashape)
        frames = [("chunk", chunk.views, 1.0)]
        if chunk.internal_views is not None:
            frames.append(("internal", chunk.internal_views, chunk.scale))
        notes = [f"{metashape}: {len(chunk.not_aligned)} cameras not aligned: "
                 + ", ".join(chunk.not_aligned[:5]) + (" ..." if len(chunk.not_aligned) > 5
                                                       else "")] if chunk.not_aligned else []
        return frames, Path(metashape), chunk.metric, notes
    sfm_dir = Path(sfm) if sfm is not None else default_sfm
    if sfm_dir is None:
        raise SurveyError(f"{survey_root}: no SfM model (sfm/ with images.txt or images.bin); "
                          "run `seacolour sfm`, or pass --sfm DIR or --metashape cameras.xml")

    return [("model", read_model(sfm_dir), 1.0)], sfm_dir, _sfm_metric(sfm_dir), []


def _match_survey(views: list[View], survey, model: Path):
    by_stem = {item.stem: item for item in survey.items}
    matched: dict[str, tuple[View, object]] = {}
    not_in_survey = []
    for view in views:
        stem = image_stem(view.name)
        item = by_stem.get(stem)
        if item is None:
            not_in_survey.append(view.name)
        elif stem in matched:
            raise SurveyError(f"{model}: images {matched[stem][0].name!r} and {view.name!r} "
                              f"both map to {item.image.name}")
        else:
            matched[stem] = (view, item)
    if not matched:
        examples = ", ".join(repr(v.name) for v in views[:3])
        raise SurveyError(f"{model}: none of its {len(views)} image names ({examples}"
                          f"{' ...' if len(views) > 3 else ''}) matches a file in "
                          f"{survey.images_dir}")
    return matched, not_in_survey


def _locks_ranges(func):
    """Run ``func(survey_root, ...)`` holding the locks of ``SURVEY/ranges`` (its outputs)
    and of ``SURVEY/seacolour`` (its journal and summary; a ``fit`` writing its model there
    must not read range maps being replaced).

    A second job fails at once naming the first (:func:`seacolour.guard.output_lock`). Not
    a survey: nothing to lock, ``func`` says what is wrong.
    """
    @functools.wraps(func)
    def locked(survey_root, *args, **kwargs):
        layout = SurveyLayout.of(survey_root)
        if not layout.images.is_dir():
            return func(survey_root, *args, **kwargs)

        with output_lock(layout.ranges, "ranges"), output_lock(layout.work, "ranges"):
            return func(survey_root, *args, **kwargs)

    return locked


@_locks_ranges
def compute_ranges(survey_root: str | os.PathLike, *, sfm: str | os.PathLike | None = None,
                   mesh: str | os.PathLike | None = None,
                   metashape: str | os.PathLike | None = None, method: str | None = None,
                   scale: float | None = None, scheduler: Scheduler | str | None = None,
                   workers: int | None = None, overwrite: bool = False,
                   engine: str = "raster", min_hit_fraction: float = 0.25,
                   progress: Progress | None = None) -> RangesResult:
    """Write ``ranges/<stem>.tif`` for every survey image the camera model registers.

    Parameters
    ----------
    survey_root : path-like
        The survey folder (see :mod:`seacolour.survey.contract`).
    sfm : path-like, optional
        A COLMAP model folder (text or binary, any COLMAP camera model); default
        ``SURVEY/sfm``. Image names are matched to ``images/`` by stem.
    mesh : path-like, optional
        A PLY/OBJ mesh in the model's world frame and units; default ``SURVEY/mesh.ply`` or
        ``mesh.obj`` if present.
    metashape : path-like, optional
        An Agisoft Metashape ``cameras.xml`` to use instead of a COLMAP model (see
        :mod:`seacolour.sfm.metashape` for frames and units). Needs a mesh.
    method : {"mesh", "points"}, optional
        Default ``"mesh"`` when a mesh exists, else ``"points"`` (the SfM points each image
        observes, interpolated; needs a COLMAP model with tracks).
    scale : float, optional
        Metres per model unit. Giving it (even 1.0) declares the result metric.
    scheduler : Scheduler or str, optional
        Where the per-image jobs run (:mod:`seacolour.scheduler`; default ``local``: threads,
        as the rasteriser, the point interpolation and the TIFF writer release the GIL).
        Worker processes read and index the mesh once each.
    workers : int, optional
        Local workers.
    overwrite : bool
        Replace existing range maps of the registered images (of any range suffix).
        Without it, existing range maps are an error unless a run of this same job
        (``SURVEY/seacolour/ranges-job.json``: same model, mesh, method, scale) made them:
        then the run resumes, keeping them and making the missing ones.
    engine : {"raster", "embree"}
        Method ``"mesh"``: exact z-buffer rasterisation with Embree as fallback, or Embree
        ray casting throughout (see :class:`MeshRanges`); same ranges, raster is faster.
    min_hit_fraction : float
        Refuse a mesh that fewer than this fraction of coarse sample rays hit: it is most
        likely in another frame than the cameras.
    progress : callable, optional
        ``progress(done, total)`` after each image.

    Returns
    -------
    RangesResult

    Raises
    ------
    SurveyError
        Missing or unreadable model/mesh, names matching no image, image sizes differing
        from the camera's, a mesh most rays miss.
    ValueError
        Bad arguments, or existing range maps without ``overwrite``.
    """

    survey = discover_survey(survey_root)
    if method is not None and method not in RANGE_METHODS:
        raise SeacolourError(f"method must be one of {', '.join(RANGE_METHODS)}, got {method!r}")
    if scale is not None:
        scale = check_positive_number("scale", scale)
    scheduler = Scheduler.of(scheduler, workers)
    if engine not in ENGINES:
        raise SeacolourError(f"engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    if not 0 <= float(min_hit_fraction) <= 1:
        raise SeacolourError(f"min_hit_fraction must be in [0, 1], got {min_hit_fraction!r}")
    mesh_path = Path(mesh) if mesh is not None else (survey.mesh if method != "points"
                                                     else None)
    method = method or ("mesh" if mesh_path is not None else "points")
    if method == "mesh" and mesh_path is None:
        raise SurveyError(f"{survey.root}: method 'mesh' needs a mesh (mesh.ply or --mesh)")
    if method == "points" and metashape is not None:
        raise SeacolourError("method 'points' needs a COLMAP model with points; a Metashape "
                             "cameras.xml has none: pass its exported mesh (--mesh)")

    frames, model_path, metric, notes = _frames_from_model(
        survey.root, None if sfm is None else Path(sfm),
        None if metashape is None else Path(metashape), survey.sfm)

    matched, not_in_survey = _match_survey(frames[0][1], survey, model_path)
    for view, item in matched.values():
        size = image_size(item.image)
        if size is not None and size != (view.camera.width, view.camera.height):
            raise SurveyError(f"{item.image}: image is {size[0]}x{size[1]} but its camera in "
                              f"{model_path} is {view.camera.width}x{view.camera.height}")
    targets = {stem: survey.ranges_dir / f"{stem}.tif" for stem in matched}
    existing = {stem: [survey.ranges_dir / f"{stem}{suffix}" for suffix in RANGE_SUFFIXES
                       if (survey.ranges_dir / f"{stem}{suffix}").exists()]
                for stem in matched}
    clash = [p for paths in existing.values() for p in paths]

    frame_name, extra_scale, meshes, fraction = "model", 1.0, None, None
    views_by_stem = {stem: view for stem, (view, _) in matched.items()}
    points = None
    checked = None  # the SfM points with tracks, to check the range maps against
    if method == "mesh" and metashape is None:
        try:
            checked = read_points(model_path)
        except SurveyError:
            checked = None
    if method == "mesh":
        vertices, faces = read_mesh(mesh_path)
        meshes = MeshRanges(vertices, faces, engine)
        caster = meshes.caster
        best = None
        for name, views, factor in frames:
            by_name = {v.name: v for v in views}
            chosen = [by_name[matched[s][0].name] for s in matched]
            frac = float(hit_fraction(chosen, caster).mean())
            # Several candidate frames (Metashape): a mesh that surrounds the cameras may be
            # hit from anywhere, so also ask how much of the mesh the cameras look at.
            score = frac + (mesh_coverage(chosen, vertices) if len(frames) > 1 else 0.0)
            if best is None or score > best[0]:
                best = (score, frac, name, chosen, factor)
        _, fraction, frame_name, chosen, extra_scale = best
        if fraction < min_hit_fraction:
            raise SurveyError(
                f"{mesh_path}: only {100 * fraction:.1f}% of sample rays from "
                f"{len(chosen)} cameras hit the mesh; most rays miss, so the mesh is probably "
                f"in another frame or units than the cameras of {model_path}")
        views_by_stem = dict(zip(matched, chosen, strict=True))
    else:
        points = checked = read_points(model_path)
        if len(points) == 0:
            raise SurveyError(f"{model_path}: model has no 3D points; method 'points' needs "
                              "them (or give a mesh)")
        if not points.observed:
            notes.append(f"{model_path}: points have no tracks; using every point in front of "
                         "each camera and inside its image (no occlusion test)")

    if scale is not None:
        metric = True
    factor = extra_scale * (1.0 if scale is None else scale)
    if scale is not None:
        _check_scaled_extent(scale, factor, [v for v, _ in matched.values()],
                             vertices if method == "mesh" else points.xyz)
    if extra_scale != 1.0:
        notes.append(f"mesh matched Metashape's internal frame: ranges scaled by the chunk "
                     f"scale {extra_scale:g}")

    stems = sorted(matched)
    if method == "mesh":
        source = _MeshSource(str(mesh_path.resolve()), engine, file_digest(mesh_path))
        _remember_mesh(source, meshes)  # local workers use the one built here
    else:
        source = None
    job = fingerprint({"stage": "ranges", "method": method, "engine": engine,
                       "factor": factor, "model": _model_digest(model_path),
                       "mesh": None if source is None else source.digest,
                       "views": [views_by_stem[s].name for s in stems]})
    journal = Journal.begin(survey.work_dir / RANGES_JOURNAL, job,
                            [targets[s] for s in stems], clash, overwrite)
    todo = [s for s in stems if targets[s] not in journal.done]
    jobs = []
    for stem in todo:
        view = views_by_stem[stem]
        xyz = None
        if points is not None:
            idx = points.observed.get(matched[stem][0].name)
            if points.observed:
                xyz = points.xyz[idx] if idx is not None else np.zeros((0, 3))
            else:
                xyz = points_in_view(view, points.xyz)
        seen = None
        if checked is not None and checked.observed:
            idx = checked.observed.get(matched[stem][0].name)
            seen = checked.xyz[idx] if idx is not None else np.zeros((0, 3))
        jobs.append((stem, view, xyz, targets[stem], existing[stem], seen))
    done = len(stems) - len(todo)

    def report(n: int, total: int) -> None:
        if progress is not None:
            progress(done + n, len(stems))

    results = scheduler.map(_range_job, jobs, shared=(source, factor),
                                                   progress=report)
    coverage = {stem: cov for stem, cov, _, _ in results}
    fell_back = sum(fb for _, _, fb, _ in results)
    residuals = {stem: res for stem, _, _, res in results if res is not None}
    for stem in stems:
        if stem not in coverage:  # kept from an interrupted run of this same job
            kept = read_range(targets[stem])
            coverage[stem] = float(np.isfinite(kept).mean())
    journal.finish()

    missing = [item.image.name for item in survey.items if item.stem not in matched]
    result = RangesResult(
        written=[targets[s] for s in stems], missing_from_model=missing,
        not_in_survey=not_in_survey, empty=[s for s in stems if coverage[s] == 0.0],
        coverage=coverage, method=method, units_metric=metric, scale=factor, model=model_path,
        mesh=mesh_path if method == "mesh" else None, frame=frame_name,
        hit_fraction=fraction, notes=notes,
        engine=None if meshes is None else engine,
        fallbacks=0 if meshes is None else fell_back, residuals=residuals)
    if result.suspect:
        log.warning("%d range maps disagree with the SfM points they see (median relative "
                    "residual > %.0f%%): %s", len(result.suspect), 100 * RESIDUAL_WARN,
                    ", ".join(f"{s} ({100 * residuals[s]:.0f}%)" for s in result.suspect))
    _write_summary(survey.work_dir / RANGES_JSON, result)
    return result


@dataclass(frozen=True)
class _MeshSource:
    """What a worker needs to build (once) the :class:`MeshRanges` of a job."""

    path: str
    engine: str
    digest: str


# Per-process memo of the job's mesh: a worker process or cluster worker reads and indexes
# the mesh once for all the range maps it makes, and local threads share the parent's.
_MESHES: dict[_MeshSource, MeshRanges] = {}
_MESHES_LOCK = threading.Lock()


def _remember_mesh(source: _MeshSource, meshes: MeshRanges) -> None:
    with _MESHES_LOCK:
        _MESHES.clear()
        _MESHES[source] = meshes


def _mesh_for(source: _MeshSource) -> MeshRanges:
    with _MESHES_LOCK:
        if source not in _MESHES:
            _MESHES.clear()
            _MESHES[source] = MeshRanges(*read_mesh(Path(source.path)), source.engine)
        return _MESHES[source]


@functools.lru_cache(maxsize=8)
def _pixel_rays(camera: Camera) -> np.ndarray:
    return camera.pixel_rays()


def _range_job(job: tuple, source: _MeshSource | None, factor: float
               ) -> tuple[str, float, bool, float | None]:
    """Make and write one range map: ``(stem, coverage, fell back to Embree, residual)``."""
    stem, view, xyz, target, existing, seen = job
    fell_back = False
    if source is not None:
        ranges, fell_back = _mesh_for(source).range_map_by(view)
    else:
        ranges = interpolate_point_ranges(view, xyz, _pixel_rays(view.camera))
    if factor != 1.0:
        ranges = ranges * np.float32(factor)
    write_range(target, ranges)
    for old in existing:
        if old != target:
            old.unlink(missing_ok=True)
    residual = None if seen is None else point_residual(view, ranges, seen, factor)
    return stem, float(np.isfinite(ranges).mean()), fell_back, residual


def _model_digest(model: Path) -> str:
    files = sorted(model.iterdir()) if model.is_dir() else [model]
    return fingerprint({f.name: file_digest(f) for f in files if f.is_file()})


def _write_summary(path: Path, result: RangesResult) -> None:
    summary = {
        "units": "metres" if result.units_metric else "model",
        "scale": result.scale,
        "method": result.method,
        "model": str(result.model),
        "mesh": None if result.mesh is None else str(result.mesh),
        "frame": result.frame,
        "written": len(result.written),
        "missing_from_model": result.missing_from_model,
        "empty": result.empty,
        "mean_coverage": (float(np.mean(list(result.coverage.values())))
                          if result.coverage else 0.0),
        "point_residual": {s: (None if math.isnan(r) else round(r, 5))
                           for s, r in sorted(result.residuals.items())},
        "suspect": result.suspect,
    }
    write_bytes_atomic(path, (json.dumps(summary, indent=2) + "\n").encode())


def read_ranges_summary(survey_root: str | os.PathLike) -> dict | None:
    """What the last :func:`compute_ranges` recorded in ``SURVEY/seacolour/ranges.json``.

    For ``inspect``: ``summary["units"]`` is ``"metres"`` or ``"model"`` (model units). Returns
    ``None`` when the ranges were not made by :func:`compute_ranges` (e.g. supplied by the
    user, which the survey contract defines as metres).
    """
    path = SurveyLayout.of(survey_root).work / RANGES_JSON
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise SurveyError(f"{path}: unreadable ranges summary ({exc})") from None
