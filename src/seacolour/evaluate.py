"""Cross-view consistency metrics: how alike overlapping images see the same surface.

Bryson et al. (Sec. IV) judge a correction by back-projecting every image onto the surface
model and measuring the variance of the intensities that different images record for the same
surface patch: depth-dependent attenuation makes a patch seen from several ranges look
different in each image (high variance); a good correction makes them agree. This module turns
that into numbers:

* surface points are sampled on the mesh (:func:`~seacolour.geometry.sample_surface_points`),
  or, without a mesh, back-projected from random pixels of known range
  (:func:`~seacolour.geometry.backproject_points`);
* images are streamed one at a time (:func:`accumulate_view`): each projects all points, keeps
  the ones inside its frame whose distance agrees with its own range map (so occluded points
  are rejected), samples itself bilinearly there and adds the samples to per-point, per-channel
  running sums (:class:`~seacolour.pointstats.PointStats`). Memory depends on the number of
  points, never on the number of images, and the sums of separate runs simply add up;
* :func:`~seacolour.pointstats.inconsistency_index` reduces the sums to one scale-free number
  per channel: the mean within-point variance over the total variance of the same samples;
* with ground truth, :func:`albedo_r2` scores how much of the true albedo an image set explains
  up to a per-channel affine map, and :func:`colour_cast` how far the channel means are apart.

The per-point sums are kept public so that the same sampling can drive per-surface-region
variance maps (the paper's Fig. 9): aggregate ``PointStats`` by the face index that
:func:`sample_surface_points` returns.

:func:`evaluate_survey` is the file-reading orchestration on top; it reads the image set with
:class:`seacolour.survey.images.SurveyImages`, as texturing does.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from seacolour.checks import check_positive_int
from seacolour.correspondence import TrackSamples, read_tracks, structure_kept, track_inconsistency
from seacolour.errors import SeacolourError
from seacolour.geometry import (
    RANGE_TOLERANCE,
    backproject_points,
    sample_bilinear,
    sample_surface_points,
    visible_points,
)
from seacolour.layout import SurveyLayout
from seacolour.pointstats import (
    CHANNELS,
    NO_SPREAD,
    PointStats,
    channel_dict,
    inconsistency_index,
)
from seacolour.progress import Progress
from seacolour.sfm.mesh import read_mesh
from seacolour.sfm.model import View
from seacolour.survey.contract import files_by_stem
from seacolour.survey.images import SurveyImages
from seacolour.survey.io import (
    IMAGE_SUFFIXES,
    ImageOptions,
    SurveyError,
    image_size,
    read_image,
    read_tiff,
)

log = logging.getLogger(__name__)

# The surface points, visibility and sampling are seacolour.geometry's, the per-point sums
# and the index seacolour.pointstats' (#15); they are imported here, and stay importable from
# here, because the metrics are defined by them.
__all__ = [
    "CHANNELS",
    "RANGE_TOLERANCE",
    "AlbedoSums",
    "ChannelSums",
    "PointStats",
    "accumulate_view",
    "albedo_r2",
    "backproject_points",
    "check_truth_folder",
    "colour_cast",
    "evaluate_survey",
    "inconsistency_index",
    "sample_bilinear",
    "sample_surface_points",
    "true_geometry",
    "visible_points",
]


def accumulate_view(stats: PointStats, points: np.ndarray, view: View, image: np.ndarray,
                    ranges: np.ndarray, tolerance: float = RANGE_TOLERANCE) -> int:
    """Add one image's samples at the points it sees to ``stats`` (in place).

    Parameters
    ----------
    stats : PointStats
        Running sums for ``points`` (updated).
    points : numpy.ndarray
        ``(N, 3)`` world positions.
    view : View
        The image's pose and camera.
    image : numpy.ndarray
        ``(H, W, C)`` evaluated image, the camera's size.
    ranges : numpy.ndarray
        ``(H, W)`` range map of the view (NaN = unknown).
    tolerance : float
        Relative range agreement for visibility (see :func:`visible_points`).

    Returns
    -------
    int
        Number of points the image saw.
    """
    image = np.asarray(image)
    if len(stats) != len(points):
        raise SeacolourError(f"stats holds {len(stats)} points but points has {len(points)}")
    expected = (view.camera.height, view.camera.width, stats.channels)
    if image.shape != expected:
        raise SeacolourError(f"image must have shape {expected}, got {image.shape}")
    index, uv = visible_points(points, view, ranges, tolerance)
    stats.add(index, sample_bilinear(image, uv))
    return len(index)


# --------------------------------------------------------------------------------------------
# Ground-truth scores
# --------------------------------------------------------------------------------------------

@dataclass(eq=False)
class AlbedoSums:
    """Streaming sufficient statistics of a per-channel regression of images on true albedo.

    Attributes (all ``(C,)`` float64): ``n`` pixels used, ``sx``/``sxx`` sums of albedo and
    its square, ``sy``/``syy`` of the image and its square, ``sxy`` of their product.
    """

    n: np.ndarray
    sx: np.ndarray
    sy: np.ndarray
    sxx: np.ndarray
    syy: np.ndarray
    sxy: np.ndarray

    @classmethod
    def zeros(cls, channels: int = 3) -> AlbedoSums:
        check_positive_int("channels", channels)
        return cls(*(np.zeros(channels) for _ in range(6)))

    def add(self, image: np.ndarray, albedo: np.ndarray) -> int:
        """Add the pixels of one image and its true albedo (in place).

        Pixels whose albedo is not finite in every channel, or is 0 in every channel (rays
        that missed the scene), are left out. Returns the number of pixels used.
        """
        image = np.asarray(image)
        albedo = np.asarray(albedo)
        channels = len(self.n)
        if image.ndim != 3 or image.shape[2] != channels:
            raise SeacolourError(f"image must have shape (H, W, {channels}), got {image.shape}")
        if albedo.shape != image.shape:
            raise SeacolourError(f"albedo must have the image's shape {image.shape}, "
                                 f"got {albedo.shape}")
        x = albedo.reshape(-1, channels)
        y = image.reshape(-1, channels)
        # Channel by channel: reductions along a length-3 axis are slow on 1.4M pixels.
        with np.errstate(invalid="ignore", over="ignore"):
            valid = np.isfinite(sum(x[:, c] for c in range(channels)))  # NaN/inf anywhere
            valid &= sum(np.abs(x[:, c]) for c in range(channels)) > 0
            if not np.isfinite(y).all():
                valid &= np.isfinite(sum(y[:, c] for c in range(channels)))
        used = int(valid.sum())
        self.n += used
        if used < len(x):
            x = x[valid]
            y = y[valid]
        # One contiguous float64 vector per channel: BLAS dot products are several times faster
        # than reductions over the interleaved (N, 3) array.
        for c in range(channels):
            xc = x[:, c].astype(np.float64)
            yc = y[:, c].astype(np.float64)
            self.sx[c] += xc.sum()
            self.sy[c] += yc.sum()
            self.sxx[c] += xc @ xc
            self.syy[c] += yc @ yc
            self.sxy[c] += xc @ yc
        return used


def albedo_r2(sums: AlbedoSums) -> dict[str, float]:
    """R² of the affine least-squares fit of image values to the true albedo, per channel.

    For a simple affine fit R² is the squared correlation of image and albedo, so it does not
    matter which is regressed on which; 1 means the images are an exact per-channel
    gain-and-offset of the albedo.

    Parameters
    ----------
    sums : AlbedoSums
        Sums over all pixels of all images.

    Returns
    -------
    dict
        ``{"R", "G", "B", "mean"}``; a channel with no variance (or no pixels) scores 0.0.
    """
    if not isinstance(sums, AlbedoSums):
        raise SeacolourError(f"sums must be an AlbedoSums, got {type(sums).__name__}")
    if len(sums.n) != len(CHANNELS):
        raise SeacolourError(f"sums must have 3 channels (R, G, B), got {len(sums.n)}")
    n = np.maximum(sums.n, 1.0)
    cxx = sums.sxx - sums.sx ** 2 / n
    cyy = sums.syy - sums.sy ** 2 / n
    cxy = sums.sxy - sums.sx * sums.sy / n
    with np.errstate(invalid="ignore", divide="ignore"):
        # A relative floor: cancellation leaves ~1e-16 of the raw sums in a constant channel.
        ok = (cxx > 1e-12 * sums.sxx) & (cyy > 1e-12 * sums.syy) & (sums.n > 1)
        r2 = np.where(ok, cxy ** 2 / (cxx * cyy), 0.0)
    return channel_dict(np.clip(r2, 0.0, 1.0))


@dataclass(eq=False)
class ChannelSums:
    """Streaming per-channel sums of image values: ``n`` pixels and ``total`` ``(C,)``."""

    n: int
    total: np.ndarray

    @classmethod
    def zeros(cls, channels: int = 3) -> ChannelSums:
        check_positive_int("channels", channels)
        return cls(0, np.zeros(channels))

    def add(self, image: np.ndarray) -> None:
        """Add every pixel of one ``(H, W, C)`` image (in place)."""
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != len(self.total):
            raise SeacolourError(f"image must have shape (H, W, {len(self.total)}), "
                                 f"got {image.shape}")
        flat = image.reshape(-1, image.shape[2])
        self.n += len(flat)
        self.total += [flat[:, c].sum(dtype=np.float64) for c in range(flat.shape[1])]


def colour_cast(sums: ChannelSums) -> float:
    """Spread of the channel means relative to their mean: ``(max - min) / mean``.

    0 for a grey-balanced image set; a black set (mean 0) also scores 0.
    """
    if not isinstance(sums, ChannelSums):
        raise SeacolourError(f"sums must be a ChannelSums, got {type(sums).__name__}")
    if sums.n == 0:
        raise SeacolourError("sums holds no pixels")
    means = sums.total / sums.n
    centre = means.mean()
    return float((means.max() - means.min()) / centre) if centre > 0 else 0.0


# --------------------------------------------------------------------------------------------
# File orchestration
# --------------------------------------------------------------------------------------------

def _read_albedo(path: Path, shape: tuple[int, int]) -> np.ndarray:
    declared = image_size(path)  # another size is refused from the header, undecoded
    if declared is not None and declared != (shape[1], shape[0]):
        raise SurveyError(f"{path}: albedo is {declared[0]}x{declared[1]} but its camera is "
                          f"{shape[1]}x{shape[0]}")
    albedo = read_tiff(path)  # header checked (declared size) before decoding
    if albedo.shape != (*shape, 3) or albedo.dtype.kind != "f":
        raise SurveyError(f"{path}: albedo must be float RGB of shape {(*shape, 3)}, got "
                          f"{albedo.dtype} {albedo.shape}")
    return albedo


def evaluate_survey(survey_root: str | os.PathLike, images_dir: str | os.PathLike,
                    truth_dir: str | os.PathLike | None = None, *, n_points: int = 20000,
                    seed: int = 0, options: ImageOptions | None = None,
                    progress: Progress | None = None, min_views: int = 3,
                    reference: str | os.PathLike | None = None,
                    reference_options: ImageOptions | None = None) -> dict:
    """Score an image set of a survey for cross-view consistency (and against truth).

    Parameters
    ----------
    survey_root : path-like
        The survey folder: poses from ``sfm/``, range maps from ``ranges/``, surface points
        from ``mesh.ply``/``mesh.obj`` if present, else back-projected from the range maps.
    images_dir : path-like
        The images to evaluate, ``<stem>.png|.tif|.tiff|.jpg|.jpeg`` per view of the model (a
        corrected-image folder, or the survey's own ``images/``); views without an image there
        are skipped.
    truth_dir : path-like, optional
        Ground truth holding ``albedo/<stem>.tif`` (float32 RGB) for every evaluated image;
        where it also holds the true poses and range maps (``sfm/`` and ``ranges/``) and
        mesh (``mesh.ply``), as the simulator writes them, the mesh index is measured with
        those instead of the survey's own (the tracks' observations are the same).
    n_points : int
        Surface points to sample.
    seed : int
        Seed of the point sampling (the result is deterministic for a given seed).
    options : ImageOptions, optional
        How to read the evaluated images.
    progress : callable, optional
        ``progress(done, total)`` per image pass (twice per image when back-projecting).
    min_views : int
        Fewest images a point must be seen in to count.
    reference : path-like, optional
        The raw images the evaluated set was corrected from (the survey's ``images/``):
        adds ``structure_kept``, the median over images of
        :func:`seacolour.correspondence.structure_kept`.
    reference_options : ImageOptions, optional
        How to read the reference images.

    Returns
    -------
    dict
        ``{"inconsistency_index": {"R", "G", "B", "mean"}`` (on the mesh), ``"albedo_r2":
        {"R", "G", "B", "mean"}`` (only with ``truth_dir``) ``, "colour_cast": float,
        "points": int (points kept), "images": int (images evaluated)``, and when the SfM
        model has tracks ``"correspondence_index"`` and ``"held_out_index"`` (the same
        index on the SfM tracks' observations, all and the held-out part, independent of
        the mesh; see :mod:`seacolour.correspondence`) with ``"tracks"``; with
        ``reference``, ``"structure_kept"``.

    Raises
    ------
    SurveyError
        No SfM model, a missing or empty ``images_dir`` (no image matching a view), a missing
        albedo file, an image or map whose size does not match its camera, or no point seen
        by ``min_views`` images.
    """
    n_points = check_positive_int("n_points", n_points)
    geometry = true_geometry(truth_dir)
    ranges_dir = geometry.get("ranges", SurveyLayout.of(survey_root).ranges)
    # Views without a range map stay: they count for the colour cast and the tracks.
    image_set = SurveyImages.open(survey_root, images_dir, options, strict=True,
                                  sfm=geometry.get("sfm"), ranges_dir=ranges_dir,
                                  need_ranges=False, purpose="evaluation")
    survey, images_dir, views = image_set.survey, image_set.images_dir, image_set.views
    images = image_set.images
    mesh_path = geometry.get("mesh", survey.mesh)
    albedo_files: dict[str, Path] = {}
    if truth_dir is not None:
        albedo_dir = Path(truth_dir) / "albedo"
        for view in views:  # check them all now rather than fail after a long pass
            path = albedo_dir / f"{view.stem}.tif"
            if not path.is_file():
                raise SurveyError(f"{path}: missing albedo file for image {view.stem}")
            albedo_files[view.stem] = path

    load_ranges = image_set.load_ranges

    total_steps = len(views) * (1 if mesh_path is not None else 2)
    done = 0

    def step() -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(done, total_steps)

    rng = np.random.default_rng(seed)
    if mesh_path is not None:
        vertices, faces = read_mesh(mesh_path)
        try:
            points, _ = sample_surface_points(vertices, faces, n_points, rng)
        except ValueError as exc:  # e.g. a mesh of degenerate triangles only
            raise SurveyError(f"{mesh_path}: cannot sample surface points ({exc})") from None
    else:
        def load_and_step(view: View) -> np.ndarray | None:
            ranges = load_ranges(view)
            step()
            return ranges

        try:
            points, _ = backproject_points(views, load_and_step, n_points, rng)
        except SurveyError:
            raise
        except ValueError as exc:
            raise SurveyError(f"{ranges_dir}: cannot back-project surface points ({exc})"
                              ) from None

    stats = PointStats.zeros(len(points))
    channel_sums = ChannelSums.zeros()
    albedo_sums = AlbedoSums.zeros()
    tracks = _tracks_or_none(survey.sfm, seed)
    track_samples = None if tracks is None else TrackSamples.zeros(tracks.n_points)
    raw_files = None if reference is None else files_by_stem(Path(reference),
                                                             IMAGE_SUFFIXES)[0]
    kept_structure: list[float] = []
    flat: list[str] = []  # images without spatial variance: constant, e.g. all black
    for view in views:
        image = image_set.load_image(view)
        shape = (view.camera.height, view.camera.width)
        if _is_flat(image):
            flat.append(images[view.stem].name)
        ranges = load_ranges(view)
        if ranges is not None:  # without a range map nothing can be shown visible
            accumulate_view(stats, points, view, image, ranges)
        channel_sums.add(image)
        if track_samples is not None:
            track_samples.add(tracks, tracks.in_image(view.name), image)
        if raw_files is not None and view.stem in raw_files:
            raw = read_image(raw_files[view.stem], reference_options)
            if raw.shape == image.shape:
                kept_structure.append(structure_kept(raw, image))
        if truth_dir is not None:
            albedo_sums.add(image, _read_albedo(albedo_files[view.stem], shape))
        step()

    if views and len(flat) == len(views):
        # Constant images agree perfectly across views: they would score a perfect 0.
        raise SurveyError(f"{images_dir}: all {len(views)} images are constant (no spatial "
                          "variance); a constant image set cannot be scored for consistency")
    if flat:
        log.warning("%s: %d of %d images are constant (no spatial variance): %s", images_dir,
                    len(flat), len(views), ", ".join(flat[:5]) + (" ..." if len(flat) > 5
                                                                  else ""))
    try:
        index, kept = inconsistency_index(stats, min_views)
    except ValueError as exc:
        raise SurveyError(f"{images_dir}: {exc}") from None
    if kept < 1:
        raise SurveyError(f"{images_dir}: no surface point was seen by at least {min_views} of "
                          f"the {len(views)} images (check the poses, range maps and overlap)")
    result: dict = {"inconsistency_index": index}
    if truth_dir is not None:
        result["albedo_r2"] = albedo_r2(albedo_sums)
    result["colour_cast"] = colour_cast(channel_sums)
    result["points"] = kept
    result["images"] = len(views)
    if track_samples is not None:
        try:
            every, n_tracks = track_inconsistency(track_samples, min_views=2)
            held, _ = track_inconsistency(track_samples, min_views=2, mask=tracks.held_out)
        except ValueError as exc:
            raise SurveyError(f"{images_dir}: {exc}") from None
        if n_tracks:
            result["correspondence_index"] = every
            result["held_out_index"] = held
            result["tracks"] = n_tracks
    if kept_structure:
        result["structure_kept"] = float(np.median(kept_structure))
    return result


def _is_flat(image: np.ndarray) -> bool:
    """Whether an image has (near-)zero variance over its pixels in every channel."""
    pixels = np.asarray(image, dtype=np.float64).reshape(-1, image.shape[-1])
    return bool((pixels.var(axis=0) <= NO_SPREAD).all())


def check_truth_folder(truth_dir: str | os.PathLike) -> Path:
    """``truth_dir`` as a Path if it is a ground truth folder of ``seacolour simulate``.

    Raises
    ------
    SurveyError
        ``TRUTH: ground truth folder does not exist``, ``... is a file, not a ground truth
        folder`` or ``... not a ground truth folder of `seacolour simulate` (no albedo/)``.
    """
    truth = Path(truth_dir)
    if not truth.is_dir():
        raise SurveyError(f"{truth}: ground truth folder does not exist" if not truth.exists()
                          else f"{truth}: is a file, not a ground truth folder")
    if not (truth / "albedo").is_dir():
        raise SurveyError(f"{truth}: not a ground truth folder of `seacolour simulate` "
                          "(no albedo/)")
    return truth


def true_geometry(truth_dir: str | os.PathLike | None) -> dict[str, Path]:
    """The true poses (``sfm/``), range maps (``ranges/``) and mesh (``mesh.ply``) a truth
    folder holds (the simulator writes them where the survey's own are imperfect): the
    mesh index is then measured with the true geometry, so that an error of the survey's
    SfM does not count against (or for) a correction. Poses and range maps go together:
    ranges cast from other poses would put the points in the wrong pixels."""
    if truth_dir is None:
        return {}
    check_truth_folder(truth_dir)
    truth = SurveyLayout.of(truth_dir)  # a truth folder is laid out as a survey
    out: dict[str, Path] = {}
    has_model = any((truth.sfm / f"images.{ext}").is_file() for ext in ("txt", "bin"))
    if has_model and truth.ranges.is_dir():
        out["sfm"], out["ranges"] = truth.sfm, truth.ranges
    if truth.mesh.is_file():
        out["mesh"] = truth.mesh
    return out


def _tracks_or_none(folder: Path, seed: int):
    try:
        return read_tracks(folder, seed=seed)
    except SurveyError:
        return None  # a model without tracks (points3D) is scored on the mesh only
