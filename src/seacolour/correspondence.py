"""Correspondences the correction did not make: SfM tracks, held-out splits, structure kept.

The mesh-based measure of :mod:`seacolour.evaluate` depends on our own reconstruction: where
the mesh is wrong (a 2.5D heightfield over an oblique reef slope), it compares pixels that do
not see the same surface, and it can reward a correction that agrees with the mesh's errors.
This module judges an image set by what neither the correction nor the mesh made:

* :class:`Tracks` - the 2-D observations of the SfM model's 3-D points (``sfm/``): features
  found and verified by epipolar geometry on the *raw* images, so the same surface point in
  several views, independent of any correction and of the mesh;
* a fixed, seeded split of the tracks into a part a fit may use and a **held-out** part that
  only scores (:func:`split_tracks`);
* :func:`sample_box` - the mean of a small box of pixels around each observation at full
  resolution (a feature's position is only good to a pixel or so);
* :func:`track_inconsistency` - the same scale-free index as the mesh measure (mean variance
  across the views of a track over the variance of all its samples), and an error for an
  image set without any spread (a constant image is not consistent, it is destroyed);
* :func:`structure_kept` - how much image structure survives a correction: the correlation
  of high-passed log luminance between the corrected and the raw image. A consistency number
  alone can be won by flattening the image; this one cannot.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from seacolour.errors import SeacolourError
from seacolour.pointstats import PointStats, inconsistency_index
from seacolour.survey.io import SurveyError

__all__ = [
    "HELD_OUT_FRACTION",
    "STRUCTURE_FLOOR",
    "Tracks",
    "TrackSamples",
    "luminance",
    "read_tracks",
    "sample_box",
    "split_tracks",
    "structure_kept",
    "track_inconsistency",
]

HELD_OUT_FRACTION = 0.5
"""Share of the SfM tracks that no fit sees, kept for scoring (``--mode auto``)."""

STRUCTURE_FLOOR = 0.85
"""Least median :func:`structure_kept` a correction must keep to be acceptable."""

MAX_TRACKS = 20000
"""Tracks read by default (a seeded subset of longer models): enough for a stable index."""

_LUMA = np.array([0.2126, 0.7152, 0.0722])  # Rec. 709 / sRGB primaries, linear light


@dataclass(frozen=True, eq=False)
class Tracks:
    """The 2-D observations of an SfM model's tracks (3-D points seen in several images).

    Attributes
    ----------
    names : tuple of str
        Image file names of the model; ``image`` indexes them.
    point : numpy.ndarray
        ``(M,)`` int64 track of each observation, in ``0 .. n_points - 1``.
    image : numpy.ndarray
        ``(M,)`` int64 image of each observation (index into ``names``).
    uv : numpy.ndarray
        ``(M, 2)`` float64 pixel coordinates (COLMAP's: ``(0, 0)`` is the top-left corner of
        the image, the centre of pixel ``[i, j]`` is ``(j + 0.5, i + 0.5)``).
    held_out : numpy.ndarray
        ``(n_points,)`` bool: the track is for scoring only (see :func:`split_tracks`).
    """

    names: tuple[str, ...]
    point: np.ndarray = field(repr=False)
    image: np.ndarray = field(repr=False)
    uv: np.ndarray = field(repr=False)
    held_out: np.ndarray = field(repr=False)

    def __post_init__(self) -> None:
        m = len(self.point)
        if self.image.shape != (m,) or self.uv.shape != (m, 2):
            raise SeacolourError("point, image and uv must describe the same observations")
        if m and (self.point.min() < 0 or self.point.max() >= len(self.held_out)):
            raise SeacolourError("point indices must lie in 0 .. len(held_out) - 1")
        if m and (self.image.min() < 0 or self.image.max() >= len(self.names)):
            raise SeacolourError("image indices must lie in 0 .. len(names) - 1")

    @property
    def n_points(self) -> int:
        """Number of tracks."""
        return len(self.held_out)

    def __len__(self) -> int:
        return len(self.point)

    def image_index(self, name: str) -> int | None:
        """The index into :attr:`names` of image ``name``, or None: its name in the model,
        else the one model name with that file name (a model may name images by their
        path, ``left/img_0001.png``, where the survey has the file, ``img_0001.png``).

        Examples
        --------
        >>> tracks = Tracks(("left/a.png", "b.png"), np.zeros(0, np.int64),
        ...                 np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0, bool))
        >>> tracks.image_index("a.png"), tracks.image_index("b.png"), tracks.image_index("c")
        (0, 1, None)
        """
        exact, by_file = self._name_index
        if name in exact:
            return exact[name]
        found = by_file.get(name)
        return found if found is not None and found >= 0 else None

    @functools.cached_property
    def _name_index(self) -> tuple[dict[str, int], dict[str, int]]:
        """Model name -> index, and file name -> index (-1 where two share it): built once,
        as every image of a survey looks its tracks up."""
        exact = {name: k for k, name in enumerate(self.names)}
        by_file: dict[str, int] = {}
        for k, name in enumerate(self.names):
            file = Path(name).name
            by_file[file] = -1 if file in by_file else k
        return exact, by_file

    def in_image(self, name: str, part: str = "all") -> np.ndarray:
        """Indices of the observations in image ``name`` (:meth:`image_index`); ``part`` is
        all, fit or held_out."""
        if part not in ("all", "fit", "held_out"):
            raise SeacolourError(f"part must be 'all', 'fit' or 'held_out', got {part!r}")
        index = self.image_index(name)
        if index is None:
            return np.zeros(0, np.int64)
        mask = self.image == index
        if part != "all":
            mask &= self.held_out[self.point] == (part == "held_out")
        return np.flatnonzero(mask)

    def views_per_track(self) -> np.ndarray:
        """``(n_points,)`` number of observations of each track."""
        return np.bincount(self.point, minlength=self.n_points)


def split_tracks(n_points: int, fraction: float = HELD_OUT_FRACTION, seed: int = 0
                 ) -> np.ndarray:
    """A fixed, seeded split of ``n_points`` tracks: True for the held-out ones.

    Exactly ``round(fraction * n_points)`` tracks are held out, chosen by a seeded
    permutation, so the same model and seed always give the same split.

    Examples
    --------
    >>> held = split_tracks(10, 0.5, seed=0)
    >>> int(held.sum())
    5
    >>> bool((split_tracks(10, 0.5, seed=0) == held).all())
    True
    """
    if isinstance(n_points, bool) or not isinstance(n_points, (int, np.integer)) \
            or n_points < 0:
        raise SeacolourError(f"n_points must be a non-negative integer, got {n_points!r}")
    if not 0.0 < float(fraction) < 1.0:
        raise SeacolourError(f"fraction must be between 0 and 1 (exclusive), got {fraction!r}")
    held = np.zeros(n_points, bool)
    order = np.random.default_rng(seed).permutation(n_points)
    held[order[:int(round(fraction * n_points))]] = True
    return held


def read_tracks(folder: str | os.PathLike, *, min_views: int = 2,
                max_points: int | None = MAX_TRACKS, fraction: float = HELD_OUT_FRACTION,
                seed: int = 0) -> Tracks:
    """Read the tracks of a COLMAP model (text or binary) with their 2-D observations.

    Parameters
    ----------
    folder : path-like
        The model folder (``sfm/``).
    min_views : int
        Keep tracks observed in at least this many images (>= 2).
    max_points : int or None
        At most this many tracks, a seeded random subset of the longer model (None: all).
    fraction : float
        Share of the kept tracks held out (see :func:`split_tracks`).
    seed : int
        Seed of the subset and of the split.

    Raises
    ------
    SurveyError
        If the folder holds no readable model or no track of ``min_views`` observations.
    """
    import pycolmap

    folder = Path(folder)
    if not any((folder / f"points3D.{ext}").is_file() for ext in ("txt", "bin")):
        raise SurveyError(f"{folder}: no COLMAP points (points3D.txt or points3D.bin); "
                          "correspondence measures need the SfM tracks")
    if isinstance(min_views, bool) or not isinstance(min_views, (int, np.integer)) \
            or min_views < 2:
        raise SeacolourError(f"min_views must be an integer >= 2, got {min_views!r}")
    try:
        rec = pycolmap.Reconstruction(str(folder))
    except Exception as exc:
        raise SurveyError(f"{folder}: cannot read COLMAP model ({exc})") from None
    names: list[str] = []
    ids, images, uvs = [], [], []
    for image_id in sorted(rec.reg_image_ids()):
        image = rec.image(image_id)
        seen = [(p.point3D_id, p.xy) for p in image.points2D if p.has_point3D()]
        if not seen:
            continue
        ids.append(np.array([s[0] for s in seen], np.int64))
        uvs.append(np.array([s[1] for s in seen], np.float64).reshape(-1, 2))
        images.append(np.full(len(seen), len(names), np.int64))
        names.append(image.name)
    if not ids:
        raise SurveyError(f"{folder}: the SfM model has no tracks (no 3-D point observed)")
    point_id = np.concatenate(ids)
    unique, inverse, counts = np.unique(point_id, return_inverse=True, return_counts=True)
    keep = counts >= min_views
    if max_points is not None and keep.sum() > max_points:
        chosen = np.flatnonzero(keep)
        pick = np.random.default_rng(seed).choice(len(chosen), size=max_points, replace=False)
        keep[:] = False
        keep[chosen[pick]] = True
    if not keep.any():
        raise SurveyError(f"{folder}: no SfM track is observed in {min_views} or more images")
    renumber = np.cumsum(keep) - 1
    obs = keep[inverse]
    return Tracks(tuple(names), renumber[inverse[obs]], np.concatenate(images)[obs],
                  np.concatenate(uvs)[obs], split_tracks(int(keep.sum()), fraction, seed))


def sample_box(image: np.ndarray, uv: np.ndarray, radius: int = 1
               ) -> tuple[np.ndarray, np.ndarray]:
    """Mean of the ``(2 radius + 1)^2`` pixels around each position, at full resolution.

    Parameters
    ----------
    image : numpy.ndarray
        ``(H, W, C)`` image.
    uv : numpy.ndarray
        ``(N, 2)`` pixel coordinates (COLMAP's convention).
    radius : int
        Half-size of the box (1: 3x3 pixels).

    Returns
    -------
    values : numpy.ndarray
        ``(N, C)`` float64 box means (NaN where the box leaves the image).
    inside : numpy.ndarray
        ``(N,)`` bool: the whole box lies in the image.

    Examples
    --------
    >>> img = np.arange(25, dtype=float).reshape(5, 5, 1)
    >>> values, inside = sample_box(img, np.array([[2.5, 2.5], [0.2, 0.2]]))
    >>> float(values[0, 0]), bool(inside[1])
    (12.0, False)
    """
    image = np.asarray(image)
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    h, w = image.shape[:2]
    col = np.floor(uv[:, 0]).astype(np.int64)
    row = np.floor(uv[:, 1]).astype(np.int64)
    inside = (col >= radius) & (col < w - radius) & (row >= radius) & (row < h - radius)
    values = np.full((len(uv), image.shape[2]), np.nan)
    r, c = row[inside], col[inside]
    acc = np.zeros((len(r), image.shape[2]))
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            acc += image[r + dy, c + dx]
    values[inside] = acc / (2 * radius + 1) ** 2
    return values, inside


@dataclass(eq=False)
class TrackSamples:
    """Per-track running sums of the box samples that an image set records.

    Attributes
    ----------
    stats : PointStats
        One entry per track.
    """

    stats: PointStats

    @classmethod
    def zeros(cls, n_points: int) -> TrackSamples:
        return cls(PointStats.zeros(n_points))

    def add(self, tracks: Tracks, observations: np.ndarray, image: np.ndarray,
            radius: int = 1) -> None:
        """Sample ``image`` at the given observations (indices into ``tracks``)."""
        values, inside = sample_box(image, tracks.uv[observations], radius)
        self.stats.add(tracks.point[observations[inside]], values[inside])


def track_inconsistency(samples: TrackSamples | PointStats, *, min_views: int = 2,
                        mask: np.ndarray | None = None) -> tuple[dict[str, float], int]:
    """Scale-free inconsistency of an image set on its SfM tracks.

    The mean variance across the views of a track over the variance of all samples of the
    kept tracks, per channel (:func:`seacolour.pointstats.inconsistency_index`): 0 when every
    view records the same value, about 1 when views of one point agree no better than views
    of different points.

    Parameters
    ----------
    samples : TrackSamples or PointStats
        The accumulated box samples.
    min_views : int
        Fewest views a track needs to count.
    mask : numpy.ndarray, optional
        ``(n_points,)`` bool: score only these tracks (e.g. the held-out ones).

    Returns
    -------
    index : dict
        ``{"R", "G", "B", "mean"}``.
    kept : int
        Tracks used.

    Raises
    ------
    ValueError
        If a channel's samples have no spread at all: a constant image set cannot be scored
        as consistent (it has destroyed the image), so it is refused rather than scored 0.

    Examples
    --------
    Two tracks (a dark and a bright point), each seen by three images; ``views`` holds what
    each image sampled at the two tracks, the same in R, G and B:

    >>> from seacolour.pointstats import PointStats
    >>> def score(views, mask=None):
    ...     stats = PointStats.zeros(2)
    ...     for view in views:  # one image: one sample per track
    ...         stats.add(np.arange(2), np.repeat(np.array(view)[:, None], 3, axis=1))
    ...     index, kept = track_inconsistency(stats, mask=mask)
    ...     return round(index["mean"], 3), kept
    >>> score([[0.2, 0.6], [0.2, 0.6], [0.2, 0.6]])  # every view agrees
    (0.0, 2)
    >>> score([[0.2, 0.6], [0.3, 0.5], [0.1, 0.7]])  # the views disagree a little
    (0.214, 2)
    >>> score([[0.2, 0.6], [0.3, 0.5], [0.1, 0.7]], mask=np.array([True, False]))[1]
    1
    """
    stats = samples.stats if isinstance(samples, TrackSamples) else samples
    if mask is not None:
        mask = np.asarray(mask, bool)
        if mask.shape != (len(stats),):
            raise SeacolourError(f"mask must have shape {(len(stats),)}, got {mask.shape}")
        stats = PointStats(stats.count[mask], stats.sum[mask], stats.sumsq[mask])
    return inconsistency_index(stats, min_views)


def luminance(image: np.ndarray) -> np.ndarray:
    """Linear-light luminance ``Y`` of an ``(H, W, 3)`` linear RGB image (Rec. 709)."""
    return np.asarray(image, dtype=np.float32) @ _LUMA.astype(np.float32)


def _high_pass_log(image: np.ndarray, max_side: int) -> np.ndarray:
    import cv2

    y = luminance(image)
    h, w = y.shape
    scale = min(1.0, max_side / max(h, w))
    if scale < 1.0:
        y = cv2.resize(y, (max(1, round(w * scale)), max(1, round(h * scale))),
                       interpolation=cv2.INTER_AREA)
    # A floor of half an 8-bit step: log of the darkest pixels is all noise otherwise.
    log_y = np.log(np.maximum(y, np.float32(0.5 / 255)))
    sigma = max(1.5, 0.01 * max(log_y.shape))
    return log_y - cv2.GaussianBlur(log_y, (0, 0), sigma)


def structure_kept(raw: np.ndarray, corrected: np.ndarray, *, max_side: int = 1024) -> float:
    """How much image structure a correction keeps: correlation of high-passed log luminance.

    Both images (linear RGB) are reduced to log luminance at most ``max_side`` pixels wide,
    high-passed by subtracting a Gaussian blur of 1% of the image's side (what a lighting or
    attenuation correction legitimately changes is smoother than that), and correlated
    (Pearson). 1 means the fine structure is unchanged up to a contrast scale; a haze,
    speckle, mesh facets or a flattened image lower it. A constant corrected image scores 0.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> raw = rng.uniform(0.05, 0.9, (64, 64, 3)).astype(np.float32)
    >>> round(structure_kept(raw, 0.5 * raw), 6)
    1.0
    >>> structure_kept(raw, np.full_like(raw, 0.5))
    0.0
    """
    raw = np.asarray(raw)
    corrected = np.asarray(corrected)
    if raw.shape != corrected.shape or raw.ndim != 3 or raw.shape[2] != 3:
        raise SeacolourError(f"raw and corrected must be (H, W, 3) arrays of one shape, got "
                             f"{raw.shape} and {corrected.shape}")
    a = _high_pass_log(raw, max_side).ravel().astype(np.float64)
    b = _high_pass_log(corrected, max_side).ravel().astype(np.float64)
    a -= a.mean()
    b -= b.mean()
    norm = np.sqrt((a * a).sum() * (b * b).sum())
    if not norm > 0:
        return 0.0
    return float((a * b).sum() / norm)

