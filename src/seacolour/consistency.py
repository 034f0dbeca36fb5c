"""Texture consistency on the surface model: the paper's per-region variance maps.

Bryson et al. (Sec. IV, Fig. 9) measure how inconsistent a corrected image set is by
back-projecting every image onto the surface model and taking, per region of the surface, the
variance of the intensities the overlapping images record there. Attenuation makes a region
seen from several ranges look different in each image; a good correction lowers the variance
everywhere, in particular where the vehicle changed altitude.

Here the regions are the **mesh vertices** (simpler than faces, and on a survey mesh about as
dense): per image set, every image is streamed once and sampled at the vertices it sees, with
exactly the sampling of :mod:`seacolour.evaluate` (:func:`~seacolour.geometry.visible_points`'
2% range agreement via :class:`seacolour.geometry.ViewCuller`, bilinear samples, per-point sums
in a :class:`~seacolour.pointstats.PointStats`). Per vertex:

``variance``
    The unbiased (``ddof=1``) variance across the views that saw the vertex, per channel,
    averaged over R, G and B; in normalised intensity units squared (images in [0, 1]). NaN
    for vertices seen by fewer than 2 images.
``views``
    The number of images that saw the vertex.

Summaries use the vertices seen by at least ``min_views`` (3) images.

:func:`consistency_survey` writes, for a dict of image sets (``{"raw": ..., "pixel": ...,
"attenuation": ...}``):

* ``<set>.ply``: the mesh with float ``variance`` and int ``views`` vertex properties, and
  vertex colours showing the standard deviation on the shared scale of the maps;
* ``consistency_map.png``: a top-down map per set, side by side, with one shared colour bar in
  normalised intensity: the vertices are binned into square cells on the ground plane and a
  cell shows ``sqrt(mean variance of its vertices)`` (the RMS per-vertex standard deviation,
  as the paper's Fig. 9 shows standard deviations);
* ``views_map.png``: the mean number of views per cell (one panel when every set has the same
  views, as usual, else one per set);
* ``relative_map.png``: the relative variance (see below) per region of 4 x 4 map cells;
* ``regions.png``: the fraction of regions where each set's variance (and relative
  variance) is lower than each other's, against the side of the regions (see below);
* ``consistency.json``: per set the mean and median per-vertex variance, the vertices with
  ``>= min_views`` views, the fraction of map cells where the set's variance is lower than
  each other set's, and the foundation metric of :func:`seacolour.evaluate.evaluate_survey`
  (``inconsistency_index``); and ``regions``, the same comparison on coarser and coarser
  regions, for the variance and the relative variance (:func:`compare_regions`).

Why several region sizes: a vertex's variance across views has a floor that no correction
removes - sensor noise, and the fine texture sampled at a different resolution and
sub-pixel position in every view - and that floor scales with the contrast the correction
gives the region. Where every view of a region sees it at nearly the same range (a patch
crossed by one transect at constant altitude), the corrections differ by little more than
that floor, so which one is lower in a small region is partly chance; the systematic
differences (altitude changes, the far and near parts of the frames) show over larger
regions. And a correction that leaves a region dim and flat (the per-pixel grey world does
so far from the camera) has a low variance there without being more consistent: the
**relative variance** (:func:`region_variance`), the variance across views as a share of
the variance of the region's texture, compares sets without rewarding lost contrast.

The ground plane is world x-y when the surface's normal (its least principal axis) is within
30 degrees of world z, as in a survey frame; otherwise the surface's two principal axes.
"""

from __future__ import annotations

import io
import json
import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from seacolour.checks import check_int, check_new_file
from seacolour.errors import SeacolourError
from seacolour.evaluate import evaluate_survey
from seacolour.geometry import (
    RANGE_TOLERANCE,
    ImageLoader,
    ViewCuller,
    sample_bilinear,
    visible_samples,
)
from seacolour.guard import check_output_folder, check_outputs, output_lock
from seacolour.pointstats import PointStats
from seacolour.progress import Progress
from seacolour.sfm.mesh import read_mesh
from seacolour.sfm.model import View
from seacolour.survey.images import SurveyImages
from seacolour.survey.io import ImageOptions, SurveyError, write_bytes_atomic

DEFAULT_MIN_VIEWS = 3
DEFAULT_MAP_CELLS = 128
JSON_NAME = "consistency.json"
MAP_NAME = "consistency_map.png"
VIEWS_MAP_NAME = "views_map.png"
RELATIVE_MAP_NAME = "relative_map.png"
REGIONS_NAME = "regions.png"
#: Fewest counted vertices a region needs for its relative variance (its texture variance
#: is estimated from them).
MIN_REGION_VERTICES = 8
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")

__all__ = [
    "DEFAULT_MAP_CELLS",
    "DEFAULT_MIN_VIEWS",
    "ConsistencyResult",
    "SetConsistency",
    "VertexMap",
    "compare_regions",
    "region_variance",
    "consistency_survey",
    "later_pairs",
    "vertex_stats",
    "vertex_variance",
]


def vertex_stats(vertices: np.ndarray, views: Sequence[View], image_loader: ImageLoader, *,
                 tolerance: float = RANGE_TOLERANCE, progress: Progress | None = None
                 ) -> tuple[PointStats, int]:
    """Per-vertex sums of the samples a stream of images records at the mesh vertices.

    The sampling is :func:`seacolour.evaluate.accumulate_view`'s (visibility by 2% range
    agreement, bilinear samples), with per-view culling of vertices that cannot be seen.

    Parameters
    ----------
    vertices : numpy.ndarray
        ``(V, 3)`` positions in the SfM world frame.
    views : sequence of View
        Views to stream.
    image_loader : callable
        ``image_loader(view)`` returns ``(image (H, W, 3), ranges (H, W))`` or ``None`` to
        skip the view.
    tolerance : float
        Relative range agreement for visibility.
    progress : callable, optional
        ``progress(done, len(views))`` after each view.

    Returns
    -------
    stats : PointStats
        One entry per vertex, 3 channels.
    images : int
        Images that took part.
    """
    culler = ViewCuller(vertices, tolerance)
    stats = PointStats.zeros(len(vertices))
    used = 0
    for _, image, _, index, uv in visible_samples(views, image_loader, culler, progress):
        stats.add(index, sample_bilinear(image, uv))
        used += 1
    return stats, used


def vertex_variance(stats: PointStats) -> np.ndarray:
    """``(V,)`` mean over the channels of the within-vertex variance (``ddof=1``; NaN if < 2)."""
    return stats.variance(ddof=1).mean(axis=1)


# --------------------------------------------------------------------------------------------
# Top-down maps
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class VertexMap:
    """A square grid on the ground plane and each vertex's cell.

    Attributes
    ----------
    axes : numpy.ndarray
        ``(3, 2)`` world directions of the map's x and y axes.
    extent : tuple of float
        ``(x0, x1, y0, y1)`` of the grid in map coordinates.
    cell_size : float
        Cell side in world units.
    shape : tuple of int
        ``(rows, cols)``; row 0 is at ``y0``.
    cell : numpy.ndarray
        ``(V,)`` int64 flat cell index of each vertex.
    """

    axes: np.ndarray = field(repr=False)
    extent: tuple[float, float, float, float]
    cell_size: float
    shape: tuple[int, int]
    cell: np.ndarray = field(repr=False)

    @classmethod
    def of(cls, vertices: np.ndarray, cells: int = DEFAULT_MAP_CELLS) -> VertexMap:
        """A grid of ``cells`` cells along the longer side of the vertices' footprint."""
        vertices = np.asarray(vertices, dtype=np.float64)
        centred = vertices - vertices.mean(axis=0)
        # Principal axes, largest first; the last one is the surface normal of a 2.5D survey.
        _, _, vt = np.linalg.svd(centred[:: max(1, len(centred) // 200_000)],
                                 full_matrices=False)
        if abs(vt[2, 2]) >= math.cos(math.radians(30.0)):
            axes = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]])
        else:
            axes = vt[:2].T
        xy = vertices @ axes
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        size = float(max((hi - lo).max(), 1e-12)) / cells
        ncols = max(1, int(math.ceil((hi[0] - lo[0]) / size - 1e-9)))
        nrows = max(1, int(math.ceil((hi[1] - lo[1]) / size - 1e-9)))
        col = np.clip(((xy[:, 0] - lo[0]) / size).astype(np.int64), 0, ncols - 1)
        row = np.clip(((xy[:, 1] - lo[1]) / size).astype(np.int64), 0, nrows - 1)
        extent = (float(lo[0]), float(lo[0] + ncols * size), float(lo[1]),
                  float(lo[1] + nrows * size))
        return cls(axes, extent, size, (nrows, ncols), row * ncols + col)

    def mean(self, values: np.ndarray, where: np.ndarray | None = None) -> np.ndarray:
        """``(rows, cols)`` mean of ``values`` over the selected vertices of each cell (NaN
        where a cell has none)."""
        values = np.asarray(values, dtype=np.float64)
        keep = np.isfinite(values) if where is None else (np.asarray(where) & np.isfinite(values))
        n = self.shape[0] * self.shape[1]
        total = np.bincount(self.cell[keep], weights=values[keep], minlength=n)
        count = np.bincount(self.cell[keep], minlength=n)
        out = np.full(n, np.nan)
        np.divide(total, count, out=out, where=count > 0)
        return out.reshape(self.shape)


def _fraction_lower(a: np.ndarray, b: np.ndarray) -> float:
    """Fraction of the entries finite in both where ``a < b`` (NaN when there are none)."""
    both = np.isfinite(a) & np.isfinite(b)
    if not both.any():
        return float("nan")
    return float(np.mean(a[both] < b[both]))


def region_variance(grid: VertexMap, stats: PointStats, min_views: int = DEFAULT_MIN_VIEWS
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Per region of ``grid``: the mean per-vertex variance, and the relative variance.

    The **relative variance** of a region is, per channel, the mean variance across views
    of its vertices over the variance across the region of the vertices' mean intensities
    (the texture), averaged over R, G and B: the disagreement between views as a share of
    the region's contrast. Unlike the variance, it does not reward a correction for
    flattening a region's contrast (a correction that made every pixel 0.5 would have zero
    variance); it is unchanged when a region's intensities are all scaled by one factor.

    Parameters
    ----------
    grid : VertexMap
        The regions.
    stats : PointStats
        Per-vertex sums of one image set (:func:`vertex_stats`), on ``grid``'s vertices.
    min_views : int
        Fewest views a vertex needs to count.

    Returns
    -------
    variance, relative : numpy.ndarray
        ``(rows, cols)``; NaN where a region has no counted vertex (``variance``) or fewer
        than :data:`MIN_REGION_VERTICES` of them or no texture (``relative``).
    """
    if len(stats) != len(grid.cell):
        raise SeacolourError(f"stats has {len(stats)} points but the grid {len(grid.cell)} "
                             "vertices")
    check_int("min_views", min_views, 2)
    counted = stats.count >= min_views
    per_vertex = stats.variance(ddof=1)
    variance = grid.mean(per_vertex.mean(axis=1), counted)
    n = np.bincount(grid.cell[counted], minlength=variance.size).reshape(grid.shape)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = stats.sum / np.maximum(stats.count, 1)[:, None]
        shares = []
        for ch in range(stats.channels):
            texture = grid.mean(mean[:, ch] ** 2, counted) - grid.mean(mean[:, ch], counted) ** 2
            # Unbiased across the region's vertices, like the variance across views.
            texture = texture * n / np.maximum(n - 1, 1)
            shares.append(grid.mean(per_vertex[:, ch], counted) / texture)
        relative = np.mean(shares, axis=0)
    relative[(n < MIN_REGION_VERTICES) | ~np.isfinite(relative)] = np.nan
    return variance, relative


def compare_regions(vertices: np.ndarray, stats: Mapping[str, PointStats],
                    cells: Sequence[int], min_views: int = DEFAULT_MIN_VIEWS) -> list[dict]:
    """Which set is more consistent, region by region, for several region sizes.

    For each entry of ``cells`` the ground plane is cut into square regions,
    ``cells`` of them along the longer side of the footprint (:meth:`VertexMap.of`), and
    for every ordered pair of sets the fraction of the regions with data in both where the
    first has the lower variance (and the lower relative variance, see
    :func:`region_variance`) is reported.

    Parameters
    ----------
    vertices : numpy.ndarray
        ``(V, 3)`` vertex positions.
    stats : dict of str to PointStats
        Set name -> per-vertex sums on ``vertices`` (:func:`vertex_stats`).
    cells : sequence of int
        Regions along the longer side, one comparison per value (each >= 1).
    min_views : int
        Fewest views a vertex needs to count.

    Returns
    -------
    list of dict
        Per entry of ``cells``: ``cells``, ``size`` (region side, world units),
        ``regions`` (regions with a variance in every set), ``lower_than`` (``{a: {b:
        fraction}}``, None where no region has data in both), and ``relative_regions``
        and ``relative_lower_than``, the same for the relative variance.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise SeacolourError(f"vertices must be a (V, 3) array, got shape {vertices.shape}")
    for name, item in stats.items():
        if not isinstance(item, PointStats) or len(item) != len(vertices):
            raise SeacolourError(f"stats of {name!r} must be a PointStats of {len(vertices)} "
                                 f"points, got {item!r:.60}")
    rows = []
    for n in cells:
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise SeacolourError(f"cells must hold positive integers, got {n!r}")
        grid = VertexMap.of(vertices, int(n))
        both = {name: region_variance(grid, item, min_views) for name, item in stats.items()}
        row: dict = {"cells": int(n), "size": grid.cell_size}
        for key, k in (("", 0), ("relative_", 1)):
            values = {name: pair[k] for name, pair in both.items()}
            every = np.logical_and.reduce([np.isfinite(v) for v in values.values()])
            row[f"{key}regions"] = int(every.sum())
            row[f"{key}lower_than"] = {
                a: {b: _finite(_fraction_lower(values[a], values[b])) for b in values
                    if b != a} for a in values}
        rows.append(row)
    return rows


def _region_cells(map_cells: int) -> list[int]:
    """The map's cells, then regions twice as large each time, down to 2 along a side."""
    cells = [int(map_cells)]
    while cells[-1] // 2 >= 2:
        cells.append(cells[-1] // 2)
    return cells


# --------------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------------

@dataclass(eq=False)
class SetConsistency:
    """The per-vertex consistency of one image set.

    Attributes
    ----------
    name : str
    images_dir : Path
    images : int
        Images streamed.
    stats : PointStats
        Per-vertex sums.
    cell_variance : numpy.ndarray
        ``(rows, cols)`` mean per-vertex variance of the vertices with ``>= min_views`` views
        in each map cell (NaN where none).
    cell_views : numpy.ndarray
        ``(rows, cols)`` mean number of views of the vertices in each cell.
    mesh : Path or None
        The PLY written.
    summary : dict
        This set's entry of ``consistency.json``.
    """

    name: str
    images_dir: Path
    images: int
    stats: PointStats = field(repr=False)
    cell_variance: np.ndarray = field(repr=False)
    cell_views: np.ndarray = field(repr=False)
    mesh: Path | None = None
    summary: dict = field(default_factory=dict, repr=False)

    @property
    def variance(self) -> np.ndarray:
        """``(V,)`` per-vertex variance (see :func:`vertex_variance`)."""
        return vertex_variance(self.stats)

    @property
    def views(self) -> np.ndarray:
        """``(V,)`` int64 number of images that saw each vertex."""
        return self.stats.count


@dataclass(eq=False)
class ConsistencyResult:
    """What :func:`consistency_survey` computed and wrote.

    Attributes
    ----------
    out_dir : Path
    sets : dict of str to SetConsistency
        In the order given.
    grid : VertexMap
        The map grid shared by all sets.
    min_views : int
    files : dict of str to Path
        ``"json"``, ``"map"``, ``"views_map"``, ``"relative_map"``, ``"regions"`` and
        ``"mesh:<set>"`` for each set's PLY.
    summary : dict
        The content of ``consistency.json``.
    """

    out_dir: Path
    sets: dict[str, SetConsistency]
    grid: VertexMap = field(repr=False)
    min_views: int = DEFAULT_MIN_VIEWS
    files: dict[str, Path] = field(default_factory=dict)
    summary: dict = field(default_factory=dict, repr=False)

    def fraction_lower(self, a: str, b: str) -> float:
        """Fraction of the map cells with data in both sets where ``a``'s variance is lower.

        NaN when no cell has data in both.
        """
        return _fraction_lower(self.sets[a].cell_variance, self.sets[b].cell_variance)


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------

def _figure_png(draw) -> bytes:
    """Render with matplotlib's Agg canvas directly: no pyplot, no global backend switch."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(layout="constrained")
    FigureCanvasAgg(fig)
    draw(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return buf.getvalue()


def _panel_size(grid: VertexMap, panels: int) -> tuple[float, float]:
    rows, cols = grid.shape
    width = 3.6
    return panels * width + 1.2, max(2.4, width * rows / cols + 0.9)


def _maps_png(panels: Sequence[tuple[str, np.ndarray]], grid: VertexMap, *, colormap: str,
              vmax: float, label: str, title: str, extend: str = "neither") -> bytes:
    """Top-down maps side by side with one colour scale: ``(panel title, (rows, cols))``."""
    import matplotlib

    cmap = matplotlib.colormaps[colormap].with_extremes(bad="0.85")

    def draw(fig) -> None:
        fig.set_size_inches(*_panel_size(grid, len(panels)))
        axes = fig.subplots(1, len(panels), squeeze=False)[0]
        image = None
        for ax, (name, values) in zip(axes, panels, strict=True):
            image = ax.imshow(values, origin="lower", extent=grid.extent, cmap=cmap,
                              vmin=0.0, vmax=vmax, interpolation="nearest")
            ax.set_title(name, fontsize=10)
            ax.set_aspect("equal")
            ax.tick_params(labelsize=7)
        fig.colorbar(image, ax=list(axes), shrink=0.85, label=label, extend=extend)
        fig.suptitle(title, fontsize=11)

    return _figure_png(draw)


def _std_map_png(result_sets: Sequence[SetConsistency], grid: VertexMap, vmax: float,
                 min_views: int) -> bytes:
    panels = []
    for item in result_sets:
        mean = item.summary.get("mean_variance")
        label = "n/a" if mean is None else f"{math.sqrt(mean):.4f}"
        panels.append((f"{item.name}\nRMS std {label}", np.sqrt(item.cell_variance)))
    return _maps_png(panels, grid, colormap="viridis", vmax=vmax,
                     label="std across views (normalised intensity)",
                     title=f"Texture inconsistency per region (vertices seen by >= {min_views} "
                           "images)")


def _relative_map_png(panels: Sequence[tuple[str, np.ndarray]], grid: VertexMap) -> bytes:
    # 1 is where the views disagree as much as the texture varies: the scale stops there.
    titles = [(f"{name}\nmedian {np.nanmedian(v):.3f}" if np.isfinite(v).any() else name, v)
              for name, v in panels]
    return _maps_png(titles, grid, colormap="viridis", vmax=1.0, extend="max",
                     label="variance across views / variance of the texture",
                     title=f"Relative inconsistency per {grid.cell_size:.2g} region (share of "
                           "the region's contrast that views disagree on)")


def _views_map_png(panels: Sequence[tuple[str, np.ndarray]], grid: VertexMap) -> bytes:
    vmax = max(1.0, max(float(np.nanmax(v)) if np.isfinite(v).any() else 0.0
                        for _, v in panels))
    return _maps_png(panels, grid, colormap="magma", vmax=vmax, label="mean number of views",
                     title="Overlapping views per region")


def later_pairs(names: Sequence[str]) -> list[tuple[str, str]]:
    """``(later, earlier)`` pairs of set names: each correction against those listed before it
    (raw, then pixel, then attenuation: "is the later one better?")."""
    names = list(names)
    return [(a, b) for i, a in enumerate(names) for b in names[:i]]


def _regions_png(regions: Sequence[dict], names: Sequence[str]) -> bytes:
    pairs = later_pairs(names)

    def draw(fig) -> None:
        fig.set_size_inches(11.0, 3.9)
        axes = fig.subplots(1, 2, sharey=True)
        sizes = np.array([row["size"] for row in regions], dtype=np.float64)
        for ax, key, title in ((axes[0], "lower_than", "variance across views"),
                               (axes[1], "relative_lower_than",
                                "relative variance (share of the region's contrast)")):
            drawn = False
            for a, b in pairs:
                fraction = np.array([np.nan if row[key][a][b] is None else row[key][a][b]
                                     for row in regions], dtype=np.float64)
                shown = np.isfinite(fraction) & (sizes > 0)
                drawn |= bool(shown.any())
                ax.plot(sizes[shown], fraction[shown], "o-", label=f"{a} lower than {b}")
            if not pairs:
                ax.text(0.5, 0.5, "one image set: nothing to compare", ha="center",
                        transform=ax.transAxes)
            elif not drawn:  # e.g. constant images: no region has a variance to compare
                ax.text(0.5, 0.5, "no region could be compared", ha="center",
                        transform=ax.transAxes)
            ax.axhline(0.5, color="0.6", lw=0.8, ls="--")
            # A log axis without one positive point is an error in matplotlib.
            if drawn:
                ax.set_xscale("log")
            ax.set_ylim(0, 1.02)
            ax.set_xlabel("region side (world units)")
            ax.set_title(title, fontsize=10)
            ax.grid(alpha=0.3)
        axes[0].set_ylabel("fraction of regions")
        if pairs:
            axes[1].legend(fontsize=8)
        fig.suptitle("Where each image set is more consistent, by region size", fontsize=11)

    return _figure_png(draw)


def _mesh_ply(vertices: np.ndarray, faces: np.ndarray, variance: np.ndarray,
              views: np.ndarray, vmax: float) -> bytes:
    import matplotlib
    import trimesh

    with np.errstate(invalid="ignore"):
        level = np.clip(np.sqrt(variance) / vmax, 0.0, 1.0) if vmax > 0 else \
            np.zeros_like(variance)
    rgba = matplotlib.colormaps["viridis"](np.nan_to_num(level))
    colours = np.round(rgba[:, :3] * 255.0).astype(np.uint8)
    colours[~np.isfinite(variance)] = 128  # grey: fewer than 2 views
    mesh = trimesh.Trimesh(vertices, faces, vertex_colors=colours, process=False)
    mesh.vertex_attributes["variance"] = variance.astype(np.float32)
    mesh.vertex_attributes["views"] = views.astype(np.int32)
    buf = io.BytesIO()
    mesh.export(buf, file_type="ply", encoding="binary")
    return buf.getvalue()


# --------------------------------------------------------------------------------------------
# File orchestration
# --------------------------------------------------------------------------------------------

def _finite(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def _check_sets(image_sets: Mapping[str, str | os.PathLike]) -> dict[str, Path]:
    if not isinstance(image_sets, Mapping) or not image_sets:
        raise SeacolourError("image_sets must be a non-empty dict of name -> images folder")
    sets: dict[str, Path] = {}
    for name, folder in image_sets.items():
        if not isinstance(name, str) or not _NAME.match(name):
            raise SeacolourError(f"image set name {name!r} must be letters, digits, '.', '_' or "
                                 "'-' (it names the output mesh)")
        sets[name] = Path(folder)
    return sets


def consistency_survey(survey: str | os.PathLike,
                       image_sets: Mapping[str, str | os.PathLike],
                       out_dir: str | os.PathLike, *, mesh: str | os.PathLike | None = None,
                       min_views: int = DEFAULT_MIN_VIEWS, map_cells: int = DEFAULT_MAP_CELLS,
                       evaluate: bool = True, metrics: Mapping[str, dict] | None = None,
                       options: ImageOptions | None = None, overwrite: bool = False,
                       progress: Progress | None = None) -> ConsistencyResult:
    """Per-vertex texture consistency of image sets of a survey (the ``consistency`` stage).

    Parameters
    ----------
    survey : path-like
        The survey folder: poses from ``sfm/``, range maps from ``ranges/``, the mesh
        ``mesh.ply``/``mesh.obj`` unless ``mesh`` is given.
    image_sets : dict of str to path-like
        Set name -> images folder (``<stem>.*`` per view), e.g. ``{"raw": SURVEY/images,
        "pixel": RUN/compare/pixel, "attenuation": RUN/images}``. Names become file names.
    out_dir : path-like
        Output folder (created): ``<set>.ply`` per set, ``consistency_map.png``,
        ``views_map.png``, ``relative_map.png``, ``regions.png``, ``consistency.json``.
    mesh : path-like, optional
        A mesh in the SfM world frame instead of the survey's.
    min_views : int
        Fewest views a vertex needs to count in the summaries and maps (>= 2).
    map_cells : int
        Map cells along the longer side of the survey's footprint.
    evaluate : bool
        Also run :func:`seacolour.evaluate.evaluate_survey` per set for the foundation metric
        (another pass over the images).
    metrics : dict, optional
        Set name -> an ``evaluate_survey`` result already computed (e.g. ``RunResult.metrics``
        of the same run): used instead of evaluating that set again.
    options : ImageOptions, optional
        How to read the survey's own ``images/`` (a set pointing there); corrected sets are
        read as written.
    overwrite : bool
        Replace existing output files.
    progress : callable, optional
        ``progress(done, total)`` over all image passes.

    Returns
    -------
    ConsistencyResult

    Raises
    ------
    SurveyError
        No SfM model, no mesh, a missing images folder, no range maps, an image or map of the
        wrong size, or no vertex seen by ``min_views`` images in some set; the message names
        the path.
    ValueError
        Bad arguments, or an output file that exists (without ``overwrite``).
    """
    sets = _check_sets(image_sets)
    check_int("min_views", min_views, 2)
    if isinstance(map_cells, bool) or not isinstance(map_cells, (int, np.integer)) \
            or not 4 <= map_cells <= 4096:
        raise SeacolourError(f"map_cells must be an integer from 4 to 4096, got {map_cells!r}")
    out_dir = Path(out_dir)
    meshes = {name: out_dir / f"{name}.ply" for name in sets}
    outputs = [*meshes.values(), out_dir / MAP_NAME, out_dir / VIEWS_MAP_NAME,
               out_dir / RELATIVE_MAP_NAME, out_dir / REGIONS_NAME, out_dir / JSON_NAME]
    for path in outputs:
        check_new_file(path, overwrite)

    opened = {}
    for name, folder in sets.items():
        opened[name] = SurveyImages.open(survey, folder)
    root = next(iter(opened.values())).survey
    own = root.images_dir.resolve()
    for image_set in opened.values():
        if image_set.images_dir.resolve() == own:
            image_set.options = options
    mesh_path = Path(mesh) if mesh is not None else root.mesh
    if mesh_path is None:
        raise SurveyError(f"{root.root}: no mesh.ply or mesh.obj; consistency maps need the "
                          "surface model")
    # Never into (or over) the survey's inputs, an image set compared or the mesh.
    check_output_folder(out_dir)
    check_outputs([out_dir, *outputs], root, inputs=[*sets.values(), mesh_path],
                  what="consistency maps")
    # One job per output folder; the outputs checked again under the lock (another job
    # may have written them since).
    with output_lock(out_dir, "consistency"):
        for path in outputs:
            check_new_file(path, overwrite)
        vertices, faces = read_mesh(mesh_path)
        grid = VertexMap.of(vertices, int(map_cells))

        metrics = dict(metrics or {})
        per_set = {name: len(s.views) for name, s in opened.items()}
        total = sum(n * (2 if evaluate and name not in metrics else 1)
                    for name, n in per_set.items())
        offset = 0

        def bar(n: int):
            start = offset

            def report(done: int, of: int) -> None:
                if progress is not None:
                    progress(start + min(n, round(done * n / max(of, 1))), total)
            return report

        results: dict[str, SetConsistency] = {}
        for name, image_set in opened.items():
            stats, used = vertex_stats(vertices, image_set.views, image_set,
                                       progress=bar(per_set[name]))
            offset += per_set[name]
            variance = vertex_variance(stats)
            counted = stats.count >= min_views
            if not counted.any():
                raise SurveyError(f"{image_set.images_dir}: no vertex of {mesh_path} was seen by "
                                  f"at least {min_views} of the {used} images")
            summary: dict = {
                "images_dir": str(image_set.images_dir),
                "images": used,
                "mesh": meshes[name].name,
                "vertices": len(vertices),
                "vertices_seen": int(np.count_nonzero(stats.count > 0)),
                "vertices_min_views": int(counted.sum()),
                "mean_variance": float(np.mean(variance[counted])),
                "median_variance": float(np.median(variance[counted])),
                "mean_views": float(np.mean(stats.count[counted])),
            }
            metric = metrics.get(name)
            if metric is None and evaluate:
                metric = evaluate_survey(survey, image_set.images_dir, options=image_set.options,
                                         progress=bar(per_set[name]), min_views=min_views)
                offset += per_set[name]
            if metric is not None:
                summary["inconsistency_index"] = metric["inconsistency_index"]
                summary["evaluate_points"] = metric.get("points")
            results[name] = SetConsistency(
                name, image_set.images_dir, used, stats, grid.mean(variance, counted),
                grid.mean(stats.count.astype(np.float64)), meshes[name], summary)

        result = ConsistencyResult(out_dir, results, grid, int(min_views))
        for name, item in results.items():
            item.summary["map_cells"] = int(np.isfinite(item.cell_variance).sum())
            item.summary["cells_lower_than"] = {
                other: _finite(result.fraction_lower(name, other)) for other in results
                if other != name}

        regions = compare_regions(vertices, {name: r.stats for name, r in results.items()},
                                  _region_cells(map_cells), int(min_views))
        # The relative variance needs a texture variance per region, so its map has regions of
        # 4 x 4 map cells (on a survey mesh, tens to hundreds of vertices each).
        relative_grid = VertexMap.of(vertices, max(2, int(map_cells) // 4))
        relative = {name: region_variance(relative_grid, r.stats, int(min_views))[1]
                    for name, r in results.items()}
        for name, item in results.items():
            values = relative[name][np.isfinite(relative[name])]
            item.summary["median_relative_variance"] = (float(np.median(values)) if values.size
                                                        else None)

        # One colour scale for every panel and mesh: a high percentile, so that the few sharp
        # peaks (registration errors, occlusion edges) do not wash the maps out.
        cells = np.concatenate([np.sqrt(r.cell_variance[np.isfinite(r.cell_variance)])
                                for r in results.values()])
        vmax = float(np.percentile(cells, 99)) if cells.size else 1.0
        vmax = vmax if vmax > 0 else 1.0

        for name, item in results.items():
            result.files[f"mesh:{name}"] = write_bytes_atomic(
                meshes[name], _mesh_ply(vertices, faces, item.variance, item.views, vmax))
        result.files["map"] = write_bytes_atomic(
            out_dir / MAP_NAME, _std_map_png(list(results.values()), grid, vmax, int(min_views)))
        first = next(iter(results.values()))
        if all(np.array_equal(r.views, first.views) for r in results.values()):
            panels = [("all sets", first.cell_views)]
        else:
            panels = [(name, r.cell_views) for name, r in results.items()]
        result.files["views_map"] = write_bytes_atomic(out_dir / VIEWS_MAP_NAME,
                                                       _views_map_png(panels, grid))
        result.files["relative_map"] = write_bytes_atomic(
            out_dir / RELATIVE_MAP_NAME, _relative_map_png(list(relative.items()), relative_grid))
        result.files["regions"] = write_bytes_atomic(out_dir / REGIONS_NAME,
                                                     _regions_png(regions, list(results)))
        result.summary = {
            "survey": str(root.root),
            "mesh": str(mesh_path),
            "min_views": int(min_views),
            "variance": "per vertex: mean over R, G, B of the variance (ddof=1) across the "
                        "images that see it, normalised intensity units squared",
            "map": {"cell_size": grid.cell_size, "shape": list(grid.shape),
                    "extent": list(grid.extent), "std_colour_max": vmax,
                    "cell_value": "sqrt(mean variance of the cell's vertices)"},
            "relative_map": {"cell_size": relative_grid.cell_size,
                             "shape": list(relative_grid.shape),
                             "cell_value": "mean over R, G, B of the mean variance across views "
                                           "of the region's vertices over the variance of their "
                                           "mean intensities"},
            "sets": {name: r.summary for name, r in results.items()},
            "regions": regions,
        }
        result.files["json"] = write_bytes_atomic(
            out_dir / JSON_NAME,
            (json.dumps(result.summary, indent=2, allow_nan=False) + "\n").encode())
        return result
