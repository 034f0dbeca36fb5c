"""The report's 3D view: a vertex-coloured mesh, decimated and embedded as a script.

Browsers refuse ``fetch()`` from ``file://`` pages, so the mesh travels as a small script,
``mesh.js``, that assigns ``window.SEACOLOUR_MESH``: little-endian typed arrays in base64
(``positions`` float32 xyz, ``colors`` uint8 rgb, ``indices`` uint32), read by ``viewer.js``.

The mesh is moved into a viewing frame first: centred, scaled to unit radius and rotated so
that the seabed lies in the x-y plane with +z pointing to the cameras (the smallest principal
axis of the vertices, signed towards the mean camera centre when the poses are known).
Meshes above the triangle budget are decimated by vertex clustering on a regular grid
(:func:`cluster_decimate`): no extra dependency, deterministic, and good enough for a view.
"""

from __future__ import annotations

import base64
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from seacolour.errors import SeacolourError
from seacolour.sfm.mesh import validate_mesh
from seacolour.survey.io import SurveyError

MAX_TRIANGLES = 200_000
"""Default triangle budget of the report's 3D view."""

__all__ = ["MAX_TRIANGLES", "ViewMesh", "cluster_decimate", "load_view_mesh", "mesh_script",
           "to_view_frame"]


@dataclass
class ViewMesh:
    """A triangle mesh ready for the browser.

    Attributes
    ----------
    vertices : numpy.ndarray
        ``(V, 3)`` float32, in the viewing frame (centred, unit radius, +z up).
    faces : numpy.ndarray
        ``(F, 3)`` uint32 vertex indices.
    colors : numpy.ndarray
        ``(V, 3)`` uint8 RGB.
    source : Path
        The file the mesh was read from.
    coloring : str
        ``"vertex colours"`` or ``"height"`` (no colours in the file).
    original_triangles : int
        Triangles in the file, before decimation.
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    source: Path
    coloring: str
    original_triangles: int


def _read_coloured(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Vertices, faces and ``(V, 3)`` uint8 vertex colours (or ``None``) of a mesh file."""
    import trimesh

    if not path.is_file():
        raise SurveyError(f"{path}: no such mesh file")
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for broken files
        raise SurveyError(f"{path}: cannot read mesh ({exc})") from None
    # The one mesh validation every command uses (same message for the same fault).
    vertices, faces = validate_mesh(getattr(mesh, "vertices", np.zeros((0, 3))),
                                    getattr(mesh, "faces", np.zeros((0, 3), np.int64)), path)
    colors = None
    visual = getattr(mesh, "visual", None)
    kind = getattr(visual, "kind", None)
    try:
        if kind == "texture":  # a texture atlas: sample it at the vertices
            visual = visual.to_color()
            kind = "vertex"
        if kind in ("vertex", "face"):
            colors = np.asarray(visual.vertex_colors)[:, :3].astype(np.uint8)
    except Exception:  # noqa: BLE001 - colours are optional; fall back to height colours
        colors = None
    if colors is not None and colors.shape != (len(vertices), 3):
        colors = None
    return vertices, faces, colors


def to_view_frame(vertices: np.ndarray, up_hint: np.ndarray | None = None) -> np.ndarray:
    """Centre, scale to unit radius and rotate a point set so that its flattest axis is +z.

    Parameters
    ----------
    vertices : numpy.ndarray
        ``(V, 3)`` points.
    up_hint : numpy.ndarray, optional
        ``(3,)`` direction in the input frame that should end up with positive z (e.g. from
        the mesh centre towards the mean camera centre); default the input's +z.

    Returns
    -------
    numpy.ndarray
        ``(V, 3)`` float32.
    """
    v = np.asarray(vertices, dtype=np.float64)
    centre = 0.5 * (v.min(0) + v.max(0))
    d = v - centre
    cov = np.cov(d.T) if len(d) > 3 else np.eye(3)
    _, vecs = np.linalg.eigh(cov)  # ascending eigenvalues: column 0 is the flattest axis
    z = vecs[:, 0]
    hint = np.array([0.0, 0.0, 1.0]) if up_hint is None else np.asarray(up_hint, float)
    if z @ hint < 0:
        z = -z
    x = vecs[:, 2]
    y = np.cross(z, x)
    rotated = d @ np.column_stack([x, y, z])
    radius = float(np.max(np.linalg.norm(rotated, axis=1))) or 1.0
    return (rotated / radius).astype(np.float32)


def _cluster(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray, cell: float
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    keys = np.floor((vertices - vertices.min(0)) / cell).astype(np.int64)
    dims = keys.max(0) + 1
    linear = np.ravel_multi_index(keys.T, dims)
    cells, inverse = np.unique(linear, return_inverse=True)
    inverse = inverse.reshape(-1)
    counts = np.bincount(inverse, minlength=len(cells)).astype(np.float64)[:, None]
    new_v = np.column_stack([np.bincount(inverse, vertices[:, k], len(cells))
                             for k in range(3)]) / counts
    new_c = np.column_stack([np.bincount(inverse, colors[:, k].astype(np.float64), len(cells))
                             for k in range(3)]) / counts
    f = inverse[faces]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = f[keep]
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    f = f[np.sort(first)]
    return new_v, f, np.rint(new_c).astype(np.uint8)


def _compact(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    used, inverse = np.unique(faces.ravel(), return_inverse=True)
    return vertices[used], inverse.reshape(faces.shape), colors[used]


def cluster_decimate(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray,
                     max_triangles: int = MAX_TRIANGLES
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Reduce a mesh to at most ``max_triangles`` by merging the vertices of each grid cell.

    Vertices falling in the same cubic cell become one (mean position, mean colour);
    triangles that collapse are dropped, duplicates kept once. The cell starts at the size
    that would give about ``max_triangles`` on the mesh's surface area and grows by 20% until
    the budget holds. Meshes within the budget come back unchanged (less unused vertices).

    Parameters
    ----------
    vertices : numpy.ndarray
        ``(V, 3)`` positions.
    faces : numpy.ndarray
        ``(F, 3)`` vertex indices.
    colors : numpy.ndarray
        ``(V, 3)`` uint8 colours.
    max_triangles : int
        Triangle budget (at least 1).

    Returns
    -------
    vertices : numpy.ndarray
        ``(V', 3)`` float64.
    faces : numpy.ndarray
        ``(F', 3)`` int64, ``F' <= max_triangles``.
    colors : numpy.ndarray
        ``(V', 3)`` uint8.
    """
    if max_triangles < 1:
        raise SeacolourError(f"max_triangles must be at least 1, got {max_triangles!r}")
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    c = np.asarray(colors, dtype=np.uint8)
    if len(f) <= max_triangles:
        return _compact(v, f, c)
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]),
                                axis=1).sum()
    extent = float(np.max(np.ptp(v, axis=0))) or 1.0
    cell = max(np.sqrt(2.0 * area / max_triangles), extent * 1e-6)
    while True:
        nv, nf, nc = _cluster(v, f, c, cell)
        if len(nf) <= max_triangles:
            return _compact(nv, nf, nc)
        cell *= 1.2


def _height_colors(z: np.ndarray) -> np.ndarray:
    """Viridis colours of heights, low to high."""
    from matplotlib import colormaps

    lo, hi = np.percentile(z, [1, 99]) if len(z) else (0.0, 1.0)
    t = np.clip((z - lo) / ((hi - lo) or 1.0), 0, 1)
    return (colormaps["viridis"](t)[:, :3] * 255).round().astype(np.uint8)


def load_view_mesh(path: str | os.PathLike, *, camera_centres: np.ndarray | None = None,
                   max_triangles: int = MAX_TRIANGLES) -> ViewMesh:
    """Read a mesh file and prepare it for the report's 3D view.

    Parameters
    ----------
    path : path-like
        A PLY or OBJ mesh; vertex (or face, or texture-sampled) colours are kept, a mesh
        without colours is coloured by height.
    camera_centres : numpy.ndarray, optional
        ``(N, 3)`` camera centres in the mesh's frame: the view's +z points from the mesh
        towards their mean. Default: the file's +z.
    max_triangles : int
        Triangle budget (:func:`cluster_decimate`).

    Returns
    -------
    ViewMesh

    Raises
    ------
    SurveyError
        Naming the file, if it cannot be read or holds no triangles.
    """
    path = Path(path)
    vertices, faces, colors = _read_coloured(path)
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise SurveyError(f"{path}: face indices out of range")
    up_hint = None
    if camera_centres is not None and len(camera_centres):
        centre = 0.5 * (vertices.min(0) + vertices.max(0))
        up_hint = np.asarray(camera_centres, dtype=np.float64).mean(0) - centre
    view = to_view_frame(vertices, up_hint)
    coloring = "vertex colours"
    if colors is None:
        colors = _height_colors(view[:, 2].astype(np.float64))
        coloring = "height"
    v, f, c = cluster_decimate(view, faces, colors, max_triangles)
    return ViewMesh(v.astype(np.float32), f.astype(np.uint32), c, path, coloring, len(faces))


def _b64(array: np.ndarray, dtype: str) -> str:
    return base64.b64encode(np.ascontiguousarray(array, dtype=dtype).tobytes()).decode("ascii")


def mesh_script(mesh: ViewMesh) -> bytes:
    """The ``mesh.js`` that hands ``mesh`` to ``viewer.js`` as ``window.SEACOLOUR_MESH``."""
    data = {
        "vertexCount": int(len(mesh.vertices)),
        "triangleCount": int(len(mesh.faces)),
        "positions": _b64(mesh.vertices, "<f4"),
        "colors": _b64(mesh.colors, "u1"),
        "indices": _b64(mesh.faces, "<u4"),
        "coloring": mesh.coloring,
    }
    return ("// Written by seacolour report: the mesh of the 3D view.\n"
            f"window.SEACOLOUR_MESH = {json.dumps(data)};\n").encode("ascii")
