"""Rasterising triangles in numba: range maps of a mesh, interpolated point ranges, texels.

* :class:`Rasteriser` - exact per-pixel first hits on a mesh by z-buffer rasterisation, and
  :class:`MeshRanges`, which falls back to Embree (:class:`~seacolour.geometry.raycast.
  RayCaster`) for the views the rasteriser cannot serve;
* :func:`interpolate_point_ranges` - a range map from sparse points by Delaunay
  triangulation (the paper's Sec. III-A);
* :func:`rasterise_texels` - the texels of a texture atlas inside each face's UV triangle.

The numba kernels compile (or load from numba's cache) on first use, so importing this
module does not start numba's compiler.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from seacolour.errors import SeacolourError
from seacolour.geometry.raycast import RayCaster, range_map
from seacolour.sfm.mesh import check_mesh
from seacolour.sfm.model import Camera, View

__all__ = ["ENGINES", "MeshRanges", "PixelGrid", "Rasteriser", "interpolate_point_ranges",
           "rasterise_texels"]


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

    Examples
    --------
    >>> import numpy as np
    >>> from seacolour.sfm.model import Camera, View
    >>> camera = Camera("PINHOLE", 4, 4, (4.0, 4.0, 2.0, 2.0))
    >>> view = View("a.png", camera, np.eye(3), np.zeros(3))  # at the origin, looking along +z
    >>> corners = np.array([[-2.0, -2, 2], [2, -2, 2], [2, 2, 2], [-2, 2, 2]])  # plane z = 2
    >>> ranges = interpolate_point_ranges(view, corners)
    >>> bool(np.isfinite(ranges).all()), round(float(ranges.min()), 4)
    (True, 2.031)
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

    Examples
    --------
    >>> from seacolour.sfm.model import Camera
    >>> grid = PixelGrid.of(Camera("PINHOLE", 4, 4, (4.0, 4.0, 2.0, 2.0)))
    >>> grid.qx[0]  # x/z of the pixel centres of the first row
    array([-0.375, -0.125,  0.125,  0.375])
    >>> grid.forward, grid.separable
    (True, True)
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

    Examples
    --------
    >>> import numpy as np
    >>> from seacolour.sfm.model import Camera, View
    >>> camera = Camera("PINHOLE", 4, 4, (4.0, 4.0, 2.0, 2.0))
    >>> view = View("a.png", camera, np.eye(3), np.zeros(3))  # at the origin, looking along +z
    >>> vertices = np.array([[-5.0, -5, 2], [5, -5, 2], [5, 5, 2], [-5, 5, 2]])  # z = 2
    >>> faces = np.array([[0, 1, 2], [0, 2, 3]])
    >>> depth, face = Rasteriser(vertices, faces).depth(view, PixelGrid.of(camera))
    >>> bool(np.allclose(depth, 2.0)), sorted(set(face.ravel().tolist()))
    (True, [0, 1])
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

    Examples
    --------
    >>> import numpy as np
    >>> from seacolour.sfm.model import Camera, View
    >>> camera = Camera("PINHOLE", 4, 4, (4.0, 4.0, 2.0, 2.0))
    >>> view = View("a.png", camera, np.eye(3), np.zeros(3))  # at the origin, looking along +z
    >>> vertices = np.array([[-5.0, -5, 2], [5, -5, 2], [5, 5, 2], [-5, 5, 2]])  # z = 2
    >>> faces = np.array([[0, 1, 2], [0, 2, 3]])
    >>> from seacolour.geometry.raycast import RayCaster, range_map
    >>> raster = MeshRanges(vertices, faces).range_map(view)
    >>> bool(np.allclose(raster, range_map(view, RayCaster(vertices, faces)), rtol=1e-6))
    True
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


_RASTER: dict = {}


def _raster_kernel():
    """The numba texel rasteriser, compiled (or loaded from numba's cache) on first use."""
    if _RASTER:
        return _RASTER["kernel"]
    import numba

    @numba.njit(cache=True, nogil=True)
    def rasterise(uv, faces, face_out, bary_out):  # pragma: no cover - jitted
        # every texel whose centre lies in a face's UV triangle gets that face and the
        # centre's barycentric coordinates
        height, width = face_out.shape
        for f in range(faces.shape[0]):
            i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
            x0, y0 = uv[i0, 0], uv[i0, 1]
            x1, y1 = uv[i1, 0], uv[i1, 1]
            x2, y2 = uv[i2, 0], uv[i2, 1]
            det = (y1 - y2) * (x0 - x2) + (x2 - x1) * (y0 - y2)
            if abs(det) < 1e-12:
                continue
            eps = -1e-7
            c0 = max(int(np.floor(min(x0, x1, x2) - 0.5)), 0)
            c1 = min(int(np.ceil(max(x0, x1, x2) - 0.5)), width - 1)
            r0 = max(int(np.floor(min(y0, y1, y2) - 0.5)), 0)
            r1 = min(int(np.ceil(max(y0, y1, y2) - 0.5)), height - 1)
            for i in range(r0, r1 + 1):
                y = i + 0.5
                for j in range(c0, c1 + 1):
                    x = j + 0.5
                    w0 = ((y1 - y2) * (x - x2) + (x2 - x1) * (y - y2)) / det
                    w1 = ((y2 - y0) * (x - x2) + (x0 - x2) * (y - y2)) / det
                    w2 = 1.0 - w0 - w1
                    if w0 >= eps and w1 >= eps and w2 >= eps:
                        face_out[i, j] = f
                        bary_out[i, j, 0] = w0
                        bary_out[i, j, 1] = w1
                        bary_out[i, j, 2] = w2

    _RASTER["kernel"] = rasterise
    return rasterise


def rasterise_texels(uv: np.ndarray, faces: np.ndarray, texel_face: np.ndarray,
                     texel_bary: np.ndarray) -> None:
    """Give every texel whose centre lies in a face's UV triangle that face (in place).

    Parameters
    ----------
    uv : numpy.ndarray
        ``(V, 2)`` float64 texture coordinates in texels (``x`` right, ``y`` down; texel
        ``[i, j]`` has its centre at ``(j + 0.5, i + 0.5)``).
    faces : numpy.ndarray
        ``(F, 3)`` int64 indices into ``uv``.
    texel_face : numpy.ndarray
        ``(H, W)`` int32, updated: the face holding each texel centre (a later face wins
        where UV triangles overlap); texels outside every face are left as they are.
    texel_bary : numpy.ndarray
        ``(H, W, 3)`` float32, updated: the centre's barycentric coordinates in that face.

    Examples
    --------
    >>> import numpy as np
    >>> texel_face = np.full((2, 2), -1, np.int32)
    >>> texel_bary = np.zeros((2, 2, 3), np.float32)
    >>> uv = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0]])  # one triangle, half the texture
    >>> rasterise_texels(uv, np.array([[0, 1, 2]]), texel_face, texel_bary)
    >>> texel_face
    array([[ 0,  0],
           [ 0, -1]], dtype=int32)
    """
    _raster_kernel()(uv, faces, texel_face, texel_bary)
