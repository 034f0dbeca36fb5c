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

from seacolour.errors import SeacolourError
from seacolour.journal import Journal, file_digest, fingerprint
from seacolour.progress import Progress
from seacolour.scheduler import Scheduler
from seacolour.sfm.mesh import check_mesh
from seacolour.sfm.model import Camera, View
from seacolour.survey.io import (
    IMAGE_SUFFIXES,
    RANGE_SUFFIXES,
    SurveyError,
    image_size,
    read_range,
    write_bytes_atomic,
    write_range,
)

RANGE_METHODS = ("mesh", "points")
RANGES_JSON = "ranges.json"
#: Range maps whose median relative residual at the SfM points they observe exceeds this are
#: listed in a warning and in the summary (``suspect``); see :func:`point_residual`.
RESIDUAL_WARN = 0.10
log = logging.getLogger(__name__)
RANGES_JOURNAL = "ranges-job.json"
#: Bounds in metres on the ranges a ``scale`` may produce (no camera sees a surface 1000 km
#: away or a micrometre in front of it): beyond them a scale is a typo, and past float32's
#: ~3e38 every range would turn unknown (inf) without a word.
SANE_RANGES_M = (1e-6, 1e6)


@dataclass(frozen=True)
class Hits:
    """First hits of rays on a mesh.

    Attributes
    ----------
    distance : numpy.ndarray
        Ray parameter of the hit (the Euclidean range for unit rays); NaN on a miss.
    face : numpy.ndarray
        Index of the face hit, -1 on a miss.
    """

    distance: np.ndarray
    face: np.ndarray


class RayCaster:
    """First-hit ray casting against a triangle mesh with Embree (via embreex).

    The mesh is shifted to its centroid before conversion to float32, so georeferenced
    coordinates (e.g. UTM, ~1e6 m) keep millimetre precision. One caster may be shared by
    threads, but embreex holds the GIL while tracing, so threads do not make it faster.

    Parameters
    ----------
    vertices : numpy.ndarray
        ``(V, 3)`` vertex positions.
    faces : numpy.ndarray
        ``(F, 3)`` vertex indices.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        vertices, faces = check_mesh(vertices, faces)
        self.offset = vertices.mean(axis=0)
        self._scene = rtcore_scene.EmbreeScene()
        self._mesh = TriangleMesh(self._scene, (vertices - self.offset).astype(np.float32)[faces])

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        """Cast rays ``origins + t * directions`` (both ``(N, 3)``) and return the first hits."""
        origins = np.ascontiguousarray(np.asarray(origins, np.float64) - self.offset, np.float32)
        directions = np.ascontiguousarray(directions, np.float32)
        out = self._scene.run(origins, directions, output=1)
        face = np.asarray(out["primID"], dtype=np.int64)
        distance = np.where(face >= 0, out["tfar"].astype(np.float64), np.nan)
        return Hits(distance, face)


def cast_view(view: View, caster: RayCaster,
              rays: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Cast one ray per pixel of a view.

    Parameters
    ----------
    view : View
    caster : RayCaster
    rays : numpy.ndarray, optional
        ``(H, W, 3)`` unit rays in the camera frame (``view.camera.pixel_rays()``), to reuse
        them across views that share a camera.

    Returns
    -------
    ranges : numpy.ndarray
        ``(H, W)`` float32 Euclidean range, NaN where the ray misses.
    faces : numpy.ndarray
        ``(H, W)`` int64 index of the face seen, -1 where the ray misses.
    """
    if rays is None:
        rays = view.camera.pixel_rays()
    world = rays.reshape(-1, 3) @ view.rotation
    hits = caster.cast(np.broadcast_to(view.centre, world.shape), world)
    shape = (view.camera.height, view.camera.width)
    return hits.distance.astype(np.float32).reshape(shape), hits.face.reshape(shape)


def range_map(view: View, caster: RayCaster, rays: np.ndarray | None = None) -> np.ndarray:
    """Range map of one view: ``(H, W)`` float32 Euclidean range, NaN where unknown."""
    return cast_view(view, caster, rays)[0]


def hit_fraction(views: Sequence[View], caster: RayCaster, grid: tuple[int, int] = (16, 12)
                 ) -> np.ndarray:
    """Fraction of a coarse grid of rays of each view that hit the mesh.

    A cheap check, before any range map is written, that mesh and cameras share a frame.

    Parameters
    ----------
    views : sequence of View
    caster : RayCaster
    grid : (int, int)
        Rays per image across and down.

    Returns
    -------
    numpy.ndarray
        ``(len(views),)`` fractions in [0, 1].
    """
    nx, ny = grid
    origins, directions, per_camera = [], [], {}
    for view in views:
        cam = view.camera
        if cam not in per_camera:
            uv = np.stack(np.meshgrid((np.arange(nx) + 0.5) * cam.width / nx,
                                      (np.arange(ny) + 0.5) * cam.height / ny), -1)
            xy = cam.cam_from_img(uv.reshape(-1, 2))
            rays = np.column_stack([xy, np.ones(len(xy))])
            per_camera[cam] = rays / np.linalg.norm(rays, axis=1, keepdims=True)
        rays = per_camera[cam] @ view.rotation
        directions.append(rays)
        origins.append(np.broadcast_to(view.centre, rays.shape))
    if not views:
        return np.zeros(0)
    hits = caster.cast(np.concatenate(origins), np.concatenate(directions))
    return np.isfinite(hits.distance).reshape(len(views), -1).mean(axis=1)


def mesh_coverage(views: Sequence[View], vertices: np.ndarray, max_vertices: int = 20000,
                  seed: int = 0) -> float:
    """Fraction of mesh vertices inside the field of view of at least one view.

    Occlusion is ignored; a random sample of at most ``max_vertices`` vertices is tested
    against at most 200 views spread evenly over ``views``.
    """
    views = list(views)
    if len(views) > 200:
        views = [views[i] for i in np.linspace(0, len(views) - 1, 200).round().astype(int)]
    vertices = np.asarray(vertices, dtype=np.float64)
    if len(vertices) > max_vertices:
        pick = np.random.default_rng(seed).choice(len(vertices), max_vertices, replace=False)
        vertices = vertices[pick]
    seen = np.zeros(len(vertices), bool)
    for view in views:
        uv, _ = view.project(vertices)
        cam = view.camera
        with np.errstate(invalid="ignore"):
            seen |= ((uv[:, 0] >= 0) & (uv[:, 0] <= cam.width) & (uv[:, 1] >= 0)
                     & (uv[:, 1] <= cam.height))
    return float(seen.mean()) if len(seen) else 0.0


def interpolate_point_ranges(view: View, points: np.ndarray,
                             rays: np.ndarray | None = None) -> np.ndarray:
    """Range map of a view from sparse 3D points it sees (the paper's Sec. III-A).

    The points are projected into the view and triangulated (Delaunay, in undistorted
    normalised image coordinates); each pixel inside the triangulation gets the range of the
    plane through its triangle's three points along the pixel's ray (linear interpolation of
    inverse depth), pixels outside are NaN. Pass only the points the view observes (its
    tracks): no visibility test is done here.

    Parameters
    ----------
    view : View
    points : numpy.ndarray
        ``(P, 3)`` world points.
    rays : numpy.ndarray, optional
        ``(H, W, 3)`` camera-frame pixel rays (``view.camera.pixel_rays()``), to reuse.

    Returns
    -------
    numpy.ndarray
        ``(H, W)`` float32 Euclidean range, NaN where unknown.
    """
    from scipy.spatial import Delaunay, QhullError

    cam = view.camera
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    out = np.full((cam.height, cam.width), np.nan, np.float32)
    local = view.to_camera(points)
    local = local[local[:, 2] > 1e-9]
    if len(local) < 3:
        return out
    xy = local[:, :2] / local[:, 2:3]
    inv_depth = 1.0 / local[:, 2]
    try:
        tri = Delaunay(xy)
    except QhullError:  # collinear or too few distinct points
        return out
    if rays is None:
        rays = cam.pixel_rays()
    with np.errstate(divide="ignore", invalid="ignore"):
        qx = np.where(rays[..., 2] > 1e-9, rays[..., 0] / rays[..., 2], np.nan)
        qy = np.where(rays[..., 2] > 1e-9, rays[..., 1] / rays[..., 2], np.nan)
    corners = xy[tri.simplices]  # (T, 3, 2)
    # Pixel bounding box of each triangle: project points along its edges, since lens
    # distortion bends straight edges in the image.
    s = np.linspace(0.0, 1.0, 9)[:, None]
    edges = [corners[:, k, None, :] * (1 - s) + corners[:, (k + 1) % 3, None, :] * s
             for k in range(3)]
    samples = np.concatenate(edges, axis=1).reshape(-1, 2)
    uv = cam.img_from_cam(np.column_stack([samples, np.ones(len(samples))]))
    uv = uv.reshape(len(corners), -1, 2)
    with np.errstate(invalid="ignore"):
        lo = np.floor(np.nanmin(uv, axis=1) - 0.5) - 1
        hi = np.ceil(np.nanmax(uv, axis=1) - 0.5) + 1
    good = np.isfinite(lo).all(axis=1) & np.isfinite(hi).all(axis=1)
    limit = np.array([cam.width - 1, cam.height - 1])
    lo = np.clip(np.nan_to_num(lo), 0, limit).astype(np.int64)
    hi = np.clip(np.nan_to_num(hi), -1, limit).astype(np.int64)
    hi[~good] = -1
    inv = np.zeros((cam.height, cam.width))
    _rasterise(corners, inv_depth[tri.simplices], lo, hi, qx, qy, inv)
    with np.errstate(divide="ignore", invalid="ignore"):
        ranges = np.sqrt(qx * qx + qy * qy + 1.0) / inv
    out[inv > 0] = ranges[inv > 0]
    return out


_KERNELS: dict = {}


def _kernels() -> dict:
    """The numba kernels, compiled (or loaded from numba's cache) on first use."""
    if _KERNELS:
        return _KERNELS
    import numba

    @numba.njit(cache=True, nogil=True)
    def interpolate(corners, values, lo, hi, qx, qy, out):  # pragma: no cover - jitted
        # barycentric interpolation of values over triangles, into the pixels of each
        # triangle's bounding box lo..hi (columns, rows) whose query point is inside it
        for t in range(corners.shape[0]):
            x0, y0 = corners[t, 0, 0], corners[t, 0, 1]
            x1, y1 = corners[t, 1, 0], corners[t, 1, 1]
            x2, y2 = corners[t, 2, 0], corners[t, 2, 1]
            det = (y1 - y2) * (x0 - x2) + (x2 - x1) * (y0 - y2)
            if abs(det) < 1e-300:
                continue
            eps = -1e-9 * abs(det)
            for i in range(lo[t, 1], hi[t, 1] + 1):
                for j in range(lo[t, 0], hi[t, 0] + 1):
                    x, y = qx[i, j], qy[i, j]
                    w0 = ((y1 - y2) * (x - x2) + (x2 - x1) * (y - y2))
                    w1 = ((y2 - y0) * (x - x2) + (x0 - x2) * (y - y2))
                    w2 = det - w0 - w1
                    if det < 0:
                        w0, w1, w2 = -w0, -w1, -w2
                    if w0 >= eps and w1 >= eps and w2 >= eps:
                        out[i, j] = (w0 * values[t, 0] + w1 * values[t, 1]
                                     + w2 * values[t, 2]) / abs(det)

    @numba.njit(cache=True, nogil=True)
    def cell_table(qx, qy, lo, scale, cells):  # pragma: no cover - jitted
        # per cell of a cells x cells grid over the normalised image plane: the range of
        # rows and columns of the pixels whose rays fall in it (empty: max < 0)
        table = np.empty((cells, cells, 4), np.int64)
        table[:, :, 0] = 1 << 40
        table[:, :, 1] = -1
        table[:, :, 2] = 1 << 40
        table[:, :, 3] = -1
        for i in range(qx.shape[0]):
            for j in range(qx.shape[1]):
                x, y = qx[i, j], qy[i, j]
                if not (x == x):
                    continue
                a = min(max(int((x - lo[0]) * scale[0]), 0), cells - 1)
                b = min(max(int((y - lo[1]) * scale[1]), 0), cells - 1)
                table[b, a, 0] = min(table[b, a, 0], i)
                table[b, a, 1] = max(table[b, a, 1], i)
                table[b, a, 2] = min(table[b, a, 2], j)
                table[b, a, 3] = max(table[b, a, 3], j)
        return table

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def zbuffer(vertices, faces, chunks, chunk_size, rotation, centre, qx, qy, lo, hi,
                scale, table, separable, depth, face_out):  # pragma: no cover - jitted
        # nearest hit along each pixel ray (unit z-depth), over the faces of the chunks
        # given; returns the number of faces that cross the camera plane (not handled).
        # separable: qx depends on the column only and qy on the row only, linearly (an
        # undistorted camera), so each triangle is scanned row by row over its own span.
        near = 1e-9
        cells = table.shape[0]
        n_rows, n_cols = qx.shape
        x00, y00 = qx[0, 0], qy[0, 0]
        dxj = qx[0, 1] - x00 if n_cols > 1 else 1.0
        dyi = qy[1, 0] - y00 if n_rows > 1 else 1.0
        straddling = 0
        p = np.empty((3, 3))
        for chunk in chunks:
            for f in range(chunk * chunk_size, min((chunk + 1) * chunk_size, faces.shape[0])):
                behind = 0
                for k in range(3):
                    v = faces[f, k]
                    dx = vertices[v, 0] - centre[0]
                    dy = vertices[v, 1] - centre[1]
                    dz = vertices[v, 2] - centre[2]
                    for r in range(3):
                        p[k, r] = rotation[r, 0] * dx + rotation[r, 1] * dy + rotation[r, 2] * dz
                    if p[k, 2] <= near:
                        behind += 1
                if behind:
                    if behind < 3:  # crosses the camera plane: count it if it may be seen
                        seen = True
                        for side in range(4):
                            out = 0
                            for k in range(3):
                                x, y, z = p[k, 0], p[k, 1], p[k, 2]
                                if ((side == 0 and x < lo[0] * z) or (side == 1 and x > hi[0] * z)
                                        or (side == 2 and y < lo[1] * z)
                                        or (side == 3 and y > hi[1] * z)):
                                    out += 1
                            if out == 3:
                                seen = False
                        if seen:
                            straddling += 1
                    continue
                x0, y0 = p[0, 0] / p[0, 2], p[0, 1] / p[0, 2]
                x1, y1 = p[1, 0] / p[1, 2], p[1, 1] / p[1, 2]
                x2, y2 = p[2, 0] / p[2, 2], p[2, 1] / p[2, 2]
                bx0, bx1 = min(x0, x1, x2), max(x0, x1, x2)
                by0, by1 = min(y0, y1, y2), max(y0, y1, y2)
                if bx1 < lo[0] or bx0 > hi[0] or by1 < lo[1] or by0 > hi[1]:
                    continue
                det = (y1 - y2) * (x0 - x2) + (x2 - x1) * (y0 - y2)
                if det == 0.0:
                    continue
                ux, uy, uz = p[1, 0] - p[0, 0], p[1, 1] - p[0, 1], p[1, 2] - p[0, 2]
                vx, vy, vz = p[2, 0] - p[0, 0], p[2, 1] - p[0, 1], p[2, 2] - p[0, 2]
                nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
                nd = nx * p[0, 0] + ny * p[0, 1] + nz * p[0, 2]
                if separable:
                    r0 = max(int(np.ceil((by0 - y00) / dyi)) - 1, 0)
                    r1 = min(int(np.floor((by1 - y00) / dyi)) + 1, n_rows - 1)
                    c0 = max(int(np.ceil((bx0 - x00) / dxj)) - 1, 0)
                    c1 = min(int(np.floor((bx1 - x00) / dxj)) + 1, n_cols - 1)
                else:
                    a0 = min(max(int((bx0 - lo[0]) * scale[0]), 0), cells - 1)
                    a1 = min(max(int((bx1 - lo[0]) * scale[0]), 0), cells - 1)
                    b0 = min(max(int((by0 - lo[1]) * scale[1]), 0), cells - 1)
                    b1 = min(max(int((by1 - lo[1]) * scale[1]), 0), cells - 1)
                    r0, r1, c0, c1 = 1 << 40, -1, 1 << 40, -1
                    for b in range(b0, b1 + 1):
                        for a in range(a0, a1 + 1):
                            if table[b, a, 1] >= 0:
                                r0 = min(r0, table[b, a, 0])
                                r1 = max(r1, table[b, a, 1])
                                c0 = min(c0, table[b, a, 2])
                                c1 = max(c1, table[b, a, 3])
                eps = -1e-12 * abs(det)
                for i in range(r0, r1 + 1):
                    j0, j1 = c0, c1
                    if separable:  # the triangle's span on this row, plus one pixel
                        y = qy[i, 0]
                        xl, xr = np.inf, -np.inf
                        if (y0 - y) * (y1 - y) <= 0.0 and y0 != y1:
                            xe = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
                            xl, xr = min(xl, xe), max(xr, xe)
                        if (y1 - y) * (y2 - y) <= 0.0 and y1 != y2:
                            xe = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
                            xl, xr = min(xl, xe), max(xr, xe)
                        if (y2 - y) * (y0 - y) <= 0.0 and y2 != y0:
                            xe = x2 + (y - y2) * (x0 - x2) / (y0 - y2)
                            xl, xr = min(xl, xe), max(xr, xe)
                        if xl > xr:
                            continue
                        j0 = max(j0, int(np.ceil((xl - x00) / dxj)) - 1)
                        j1 = min(j1, int(np.floor((xr - x00) / dxj)) + 1)
                    for j in range(j0, j1 + 1):
                        x, y = qx[i, j], qy[i, j]
                        w0 = (y1 - y2) * (x - x2) + (x2 - x1) * (y - y2)
                        w1 = (y2 - y0) * (x - x2) + (x0 - x2) * (y - y2)
                        w2 = det - w0 - w1
                        if det < 0:
                            w0, w1, w2 = -w0, -w1, -w2
                        if w0 >= eps and w1 >= eps and w2 >= eps:
                            den = nx * x + ny * y + nz
                            if den != 0.0:
                                t = nd / den
                                if near < t < depth[i, j]:
                                    depth[i, j] = t
                                    face_out[i, j] = f
        return straddling

    @numba.njit(cache=True, nogil=True)
    def to_range(depth, norm, out):  # pragma: no cover - jitted
        for i in range(depth.shape[0]):
            for j in range(depth.shape[1]):
                d = depth[i, j]
                out[i, j] = d * norm[i, j] if d < np.inf else np.nan

    _KERNELS.update(interpolate=interpolate, cell_table=cell_table, zbuffer=zbuffer,
                    to_range=to_range)
    return _KERNELS


def _rasterise(corners, values, lo, hi, qx, qy, out) -> None:
    """Barycentric interpolation of ``values`` over triangles ``corners`` into ``out``."""
    _kernels()["interpolate"](np.ascontiguousarray(corners, np.float64),
                              np.ascontiguousarray(values, np.float64), lo, hi,
                              np.ascontiguousarray(qx, np.float64),
                              np.ascontiguousarray(qy, np.float64), out)


@dataclass(frozen=True, eq=False)
class PixelGrid:
    """The undistorted normalised coordinates of a camera's pixel centres, for rasterising.

    Attributes
    ----------
    rays : numpy.ndarray
        ``(H, W, 3)`` unit camera-frame rays (:meth:`Camera.pixel_rays`).
    qx, qy : numpy.ndarray
        ``(H, W)`` ``x/z`` and ``y/z`` of the rays, NaN where a ray does not point forward.
    norm : numpy.ndarray
        ``(H, W)`` ``sqrt(qx² + qy² + 1)``: range per unit z-depth.
    forward : bool
        Every ray points forward (z > 0); otherwise the rasteriser cannot serve the camera.
    separable : bool
        ``qx`` is linear in the column only and ``qy`` in the row only (no distortion).
    lo, hi, scale : numpy.ndarray
        Bounds of ``(qx, qy)`` and cells per unit, for the cell ``table``.
    table : numpy.ndarray
        ``(C, C, 4)`` per cell of the normalised plane: first/last row and column of the
        pixels whose rays fall in it; lets a triangle find its pixels under any distortion.
    """

    rays: np.ndarray
    qx: np.ndarray
    qy: np.ndarray
    norm: np.ndarray
    forward: bool
    separable: bool
    lo: np.ndarray
    hi: np.ndarray
    scale: np.ndarray
    table: np.ndarray

    @classmethod
    def of(cls, camera: Camera, cells: int = 256) -> PixelGrid:
        rays = camera.pixel_rays()
        ahead = rays[..., 2] > 1e-9
        with np.errstate(divide="ignore", invalid="ignore"):
            qx = np.where(ahead, rays[..., 0] / rays[..., 2], np.nan)
            qy = np.where(ahead, rays[..., 1] / rays[..., 2], np.nan)
        forward = bool(ahead.all())
        separable = forward and camera.model in ("SIMPLE_PINHOLE", "PINHOLE")
        if ahead.any():
            lo = np.array([np.nanmin(qx), np.nanmin(qy)])
            hi = np.array([np.nanmax(qx), np.nanmax(qy)])
        else:
            lo, hi = np.zeros(2), np.ones(2)
        scale = cells / np.maximum(hi - lo, 1e-12) * (1 - 1e-9)
        table = _kernels()["cell_table"](qx, qy, lo, scale, cells)
        return cls(rays, qx, qy, np.sqrt(qx * qx + qy * qy + 1.0), forward, separable, lo, hi,
                   scale, table)


class Rasteriser:
    """Exact per-pixel first hits on a triangle mesh by z-buffer rasterisation (numba).

    For a camera whose pixel rays all point forward, the first surface point along each
    pixel's ray is the nearest triangle, among those whose projection contains the pixel's
    undistorted normalised coordinates, intersected with that ray: computed in float64, the
    same answer as ray casting (to Embree's float32 precision), several times faster because
    a view touches only the triangles in its frustum. Faces are sorted along a Morton curve
    into chunks with bounding boxes, so whole chunks outside the frustum are skipped.

    Parameters
    ----------
    vertices, faces : numpy.ndarray
        The mesh, as for :class:`RayCaster`.
    chunk_size : int
        Faces per culling chunk.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, chunk_size: int = 256) -> None:
        vertices, faces = check_mesh(vertices, faces)
        self.offset = vertices.mean(axis=0)
        self.vertices = np.ascontiguousarray(vertices - self.offset)
        centroids = self.vertices[faces].mean(axis=1)
        self.order = np.argsort(_morton(centroids), kind="stable")
        self.faces = np.ascontiguousarray(faces[self.order])
        self.chunk_size = int(chunk_size)
        n = -(-len(self.faces) // self.chunk_size)
        pad = n * self.chunk_size - len(self.faces)
        corners = self.vertices[np.concatenate([self.faces, np.repeat(self.faces[-1:], pad, 0)])]
        corners = corners.reshape(n, self.chunk_size * 3, 3)
        self.box_lo, self.box_hi = corners.min(axis=1), corners.max(axis=1)

    def _visible_chunks(self, view: View, grid: PixelGrid) -> np.ndarray:
        """Chunks whose bounding box is not entirely outside one frustum plane."""
        sel = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], bool)
        boxes = np.where(sel[None], self.box_hi[:, None], self.box_lo[:, None])  # (n, 8, 3)
        cam = (boxes - (view.centre - self.offset)) @ view.rotation.T
        x, y, z = cam[..., 0], cam[..., 1], cam[..., 2]
        outside = ((z <= 0).all(axis=1) | (x < grid.lo[0] * z).all(axis=1)
                   | (x > grid.hi[0] * z).all(axis=1) | (y < grid.lo[1] * z).all(axis=1)
                   | (y > grid.hi[1] * z).all(axis=1))
        return np.flatnonzero(~outside)

    def depth(self, view: View, grid: PixelGrid, faces: bool = True
              ) -> tuple[np.ndarray, np.ndarray | None] | None:
        """Z-depth and face index per pixel (inf / -1 on a miss); None if not applicable.

        Not applicable (use :class:`RayCaster`): a camera with rays that do not point
        forward, or visible faces that cross the camera's z = 0 plane. With ``faces=False``
        the face indices are not computed (returned as None).
        """
        if not grid.forward:
            return None
        shape = grid.qx.shape
        depth = np.full(shape, np.inf)
        face = np.full(shape, -1, np.int32)
        chunks = self._visible_chunks(view, grid)
        straddling = _kernels()["zbuffer"](
            self.vertices, self.faces, chunks, self.chunk_size,
            np.ascontiguousarray(view.rotation), view.centre - self.offset, grid.qx, grid.qy,
            grid.lo, grid.hi, grid.scale, grid.table, grid.separable, depth, face)
        if straddling:
            return None
        if not faces:
            return depth, None
        face = face.astype(np.int64)
        hit = face >= 0
        face[hit] = self.order[face[hit]]
        return depth, face


ENGINES = ("raster", "embree")


class MeshRanges:
    """Range maps of views of one mesh, by the fastest exact engine that applies.

    ``engine="raster"`` (default) uses :class:`Rasteriser` and falls back to Embree
    (:class:`RayCaster`) for views it cannot serve (rays that do not point forward, faces
    crossing the camera plane); ``"embree"`` always ray-casts. Both give the Euclidean range
    along each pixel's undistorted ray, NaN on a miss; they agree to float32 precision
    (``benchmarks/bench_ranges.py``). Thread-safe: per-camera pixel grids are cached.

    Parameters
    ----------
    vertices, faces : numpy.ndarray
        The mesh.
    engine : {"raster", "embree"}
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, engine: str = "raster") -> None:
        import threading

        if engine not in ENGINES:
            raise SeacolourError(f"engine must be one of {', '.join(ENGINES)}, got {engine!r}")
        self.engine = engine
        self.caster = RayCaster(vertices, faces)
        self.rasteriser = Rasteriser(vertices, faces) if engine == "raster" else None
        self._grids: dict[Camera, PixelGrid] = {}
        self._lock = threading.Lock()
        self.fallbacks = 0

    def grid(self, camera: Camera) -> PixelGrid:
        """The camera's :class:`PixelGrid` (computed once)."""
        with self._lock:
            if camera not in self._grids:
                self._grids[camera] = PixelGrid.of(camera)
            return self._grids[camera]

    def range_map(self, view: View) -> np.ndarray:
        """``(H, W)`` float32 Euclidean range of every pixel of ``view``, NaN on a miss."""
        return self.range_map_by(view)[0]

    def range_map_by(self, view: View) -> tuple[np.ndarray, bool]:
        """:meth:`range_map`, and whether the rasteriser fell back to Embree for it."""
        grid = self.grid(view.camera)
        if self.rasteriser is not None:
            result = self.rasteriser.depth(view, grid, faces=False)
            if result is not None:
                out = np.empty(result[0].shape, np.float32)
                _kernels()["to_range"](result[0], grid.norm, out)
                return out, False
            with self._lock:
                self.fallbacks += 1
        return range_map(view, self.caster, grid.rays), self.rasteriser is not None


def _morton(points: np.ndarray, bits: int = 10) -> np.ndarray:
    """Morton (Z-order) codes of 3D points, ``bits`` per axis."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    q = ((points - lo) / np.maximum(hi - lo, 1e-12) * ((1 << bits) - 1)).astype(np.int64)
    code = np.zeros(len(points), np.int64)
    for bit in range(bits):
        for axis in range(3):
            code |= ((q[:, axis] >> bit) & 1) << (3 * bit + axis)
    return code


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


def image_stem(name: str) -> str:
    """Stem of an image name as stored in a model: directories and a known suffix dropped.

    ``"cam0/img_0001.png"`` -> ``"img_0001"``; a Metashape label without suffix such as
    ``"PR_20101027_233023_464_LC16"`` is kept whole (``"img.0001"`` too).
    """
    base = Path(name.replace("\\", "/")).name
    suffix = Path(base).suffix
    return base[: -len(suffix)] if suffix.lower() in IMAGE_SUFFIXES else base


def _check_positive(name: str, value: float) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise SeacolourError(f"{name} must be a positive number, got {value!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise SeacolourError(f"{name} must be a positive number, got {value!r}")
    return value


def farthest_range(views: Sequence[View], geometry: np.ndarray) -> float:
    """An upper bound on any range: the farthest corner of the geometry's bounding box from a
    camera centre, in model units (0 without geometry or views)."""
    geometry = np.asarray(geometry, dtype=np.float64).reshape(-1, 3)
    geometry = geometry[np.isfinite(geometry).all(axis=1)]
    if len(geometry) == 0 or len(views) == 0:
        return 0.0
    lo, hi = geometry.min(axis=0), geometry.max(axis=0)
    corners = np.array([[(lo, hi)[(k >> i) & 1][i] for i in range(3)] for k in range(8)])
    centres = np.array([v.centre for v in views])
    with np.errstate(all="ignore"):  # absurd coordinates: inf, refused by the caller
        return float(np.linalg.norm(centres[:, None] - corners[None], axis=2).max())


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
        from seacolour.sfm.metashape import read_metashape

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
    from seacolour.sfm.model import read_model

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
        root = Path(survey_root)
        if not (root / "images").is_dir():
            return func(survey_root, *args, **kwargs)
        from seacolour.guard import output_lock

        with output_lock(root / "ranges", "ranges"), \
                output_lock(root / "seacolour", "ranges"):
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
    from seacolour.survey.contract import discover_survey

    survey = discover_survey(survey_root)
    if method is not None and method not in RANGE_METHODS:
        raise SeacolourError(f"method must be one of {', '.join(RANGE_METHODS)}, got {method!r}")
    if scale is not None:
        scale = _check_positive("scale", scale)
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
    targets = {stem: survey.root / "ranges" / f"{stem}.tif" for stem in matched}
    existing = {stem: [survey.root / "ranges" / f"{stem}{suffix}" for suffix in RANGE_SUFFIXES
                       if (survey.root / "ranges" / f"{stem}{suffix}").exists()]
                for stem in matched}
    clash = [p for paths in existing.values() for p in paths]

    frame_name, extra_scale, meshes, fraction = "model", 1.0, None, None
    views_by_stem = {stem: view for stem, (view, _) in matched.items()}
    points = None
    checked = None  # the SfM points with tracks, to check the range maps against
    if method == "mesh" and metashape is None:
        from seacolour.sfm.model import read_points

        try:
            checked = read_points(model_path)
        except SurveyError:
            checked = None
    if method == "mesh":
        from seacolour.sfm.mesh import read_mesh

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
        from seacolour.sfm.model import read_points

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
                xyz = _points_in_view(view, points.xyz)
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
            from seacolour.sfm.mesh import read_mesh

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


def point_residual(view: View, ranges: np.ndarray, points: np.ndarray, scale: float = 1.0,
                   min_points: int = 5) -> float:
    """Median relative difference of a range map from the SfM points its view observes.

    Each point is projected into the view; the range map's pixel there is compared with the
    camera-to-point distance: ``|range - distance| / distance``. NaN when fewer than
    ``min_points`` points land on known pixels.

    Parameters
    ----------
    view : View
    ranges : numpy.ndarray
        ``(H, W)`` the view's range map (NaN unknown).
    points : numpy.ndarray
        ``(P, 3)`` the points, in the model's frame and units.
    scale : float
        Units of ``ranges`` per model unit.
    min_points : int
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    uv, distance = view.project(points)
    h, w = ranges.shape
    with np.errstate(invalid="ignore"):
        ok = ((uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
              & (distance > 0))
    measured = ranges[uv[ok, 1].astype(np.int64), uv[ok, 0].astype(np.int64)] / scale
    distance = distance[ok]
    good = np.isfinite(measured)
    if good.sum() < min_points:
        return float("nan")
    return float(np.median(np.abs(measured[good] - distance[good]) / distance[good]))


def _model_digest(model: Path) -> str:
    files = sorted(model.iterdir()) if model.is_dir() else [model]
    return fingerprint({f.name: file_digest(f) for f in files if f.is_file()})


def _points_in_view(view: View, xyz: np.ndarray) -> np.ndarray:
    uv, _ = view.project(xyz)
    cam = view.camera
    with np.errstate(invalid="ignore"):
        inside = ((uv[:, 0] >= 0) & (uv[:, 0] <= cam.width) & (uv[:, 1] >= 0)
                  & (uv[:, 1] <= cam.height))
    return xyz[inside]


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
    path = Path(survey_root) / "seacolour" / RANGES_JSON
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise SurveyError(f"{path}: unreadable ranges summary ({exc})") from None
