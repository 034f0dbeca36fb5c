"""Surface meshes from the sparse points of an SfM model.

Two methods, both trimmed to the area the points support:

``heightfield`` (default)
    A 2.5D mesh for downward-looking surveys: the points are expressed in a frame whose z is
    "up" (opposite the cameras' mean viewing direction), isolated height outliers are
    dropped, the rest are triangulated (Delaunay) in the horizontal plane, and triangles with
    an edge much longer than the local point spacing (holes, the hull's concave parts) are
    removed. The mesh passes through the points; overhangs cannot be represented.
``poisson``
    Screened Poisson reconstruction (COLMAP's, through pycolmap) of the points with normals
    estimated from their neighbours and oriented towards the cameras that observe them; no
    trimming inside COLMAP (its default trim removes everything on sparse points), instead
    faces farther than a few point spacings from any point are removed. Smoother, handles
    overhangs, slower.

Neither suits every survey: a heightfield of an oblique or forward-looking survey (a reef
slope seen from the side) has spikes where the surface folds over in the chosen "up"
direction. :func:`survey_geometry` tells a downward survey (heightfield) from an oblique one,
whose range maps are better interpolated from the SfM points each view observes
(``seacolour ranges --method points``); ``seacolour sfm`` and ``ranges --build-mesh auto``
use it.
"""

from __future__ import annotations

import logging
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from seacolour.errors import SeacolourError
from seacolour.layout import SurveyLayout
from seacolour.progress import Progress
from seacolour.sfm.mesh import write_ply
from seacolour.sfm.model import read_model, read_points
from seacolour.survey.io import SurveyError

log = logging.getLogger(__name__)

MESH_METHODS = ("heightfield", "poisson")
#: :func:`survey_geometry`: a downward survey's median view angle from the surface normal.
DOWNWARD_MAX_ANGLE = 30.0
#: :func:`survey_geometry`: the fraction of points a heightfield must describe.
HEIGHTFIELD_MIN_FIT = 0.9


def up_direction(rotations: np.ndarray) -> np.ndarray:
    """Unit "up" vector: opposite the mean optical axis of ``(N, 3, 3)`` cam_from_world
    rotations (the optical axis of a view in world coordinates is its rotation's third row).
    """
    axes = np.asarray(rotations, dtype=np.float64)[:, 2, :]
    mean = axes.mean(axis=0)
    norm = np.linalg.norm(mean)
    if norm < 1e-6:
        raise SeacolourError("cameras look in all directions: no up direction for a heightfield")
    return -mean / norm


def _frame(up: np.ndarray) -> np.ndarray:
    """Rows: two horizontal unit vectors and ``up`` (a right-handed basis)."""
    up = np.asarray(up, dtype=np.float64)
    up = up / np.linalg.norm(up)
    helper = np.array([1.0, 0, 0]) if abs(up[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(helper, up)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(up, e1), up])


def _spacing(xy: np.ndarray, k: int) -> np.ndarray:
    from scipy.spatial import cKDTree

    k = min(k, len(xy) - 1)
    dist, _ = cKDTree(xy).query(xy, k=k + 1)
    return dist[:, 1:].mean(axis=1)


def height_outliers(points: np.ndarray, up: np.ndarray, *, k: int = 8,
                    threshold: float = 5.0) -> np.ndarray:
    """Boolean mask of points whose height departs from their neighbours' median.

    The residual is the height minus the median height of the ``k`` nearest neighbours in
    the horizontal plane; a point is an outlier beyond ``threshold`` robust standard
    deviations (1.4826 MAD) of all residuals.
    """
    from scipy.spatial import cKDTree

    points = np.asarray(points, dtype=np.float64)
    if len(points) <= k:
        return np.zeros(len(points), bool)
    local = points @ _frame(up).T
    _, idx = cKDTree(local[:, :2]).query(local[:, :2], k=k + 1)
    residual = local[:, 2] - np.median(local[idx[:, 1:], 2], axis=1)
    sigma = 1.4826 * np.median(np.abs(residual - np.median(residual)))
    if sigma == 0:
        return np.zeros(len(points), bool)
    return np.abs(residual) > threshold * sigma


def _trim_long_edges(xy: np.ndarray, faces: np.ndarray, spacing: np.ndarray,
                     max_edge: float) -> np.ndarray:
    corners = xy[faces]
    edges = np.linalg.norm(corners - np.roll(corners, -1, axis=1), axis=2)
    local = spacing[faces].max(axis=1)
    return faces[edges.max(axis=1) <= max_edge * local]


def heightfield_mesh(points: np.ndarray, up: np.ndarray, *, max_edge: float = 5.0,
                     outlier_threshold: float = 5.0, k: int = 6
                     ) -> tuple[np.ndarray, np.ndarray]:
    """2.5D Delaunay mesh through sparse points, trimmed to where they are dense.

    Parameters
    ----------
    points : numpy.ndarray
        ``(P, 3)`` world points.
    up : numpy.ndarray
        ``(3,)`` the up direction (e.g. :func:`up_direction`).
    max_edge : float
        Remove triangles with an edge longer than this many times the mean distance of
        their vertices to their ``k`` nearest neighbours.
    outlier_threshold : float
        Robust standard deviations for :func:`height_outliers`; ``inf`` keeps every point.
    k : int
        Neighbours for the local point spacing.

    Returns
    -------
    vertices : numpy.ndarray
        ``(V, 3)`` the kept points.
    faces : numpy.ndarray
        ``(F, 3)`` triangles, counter-clockwise seen from above.

    Raises
    ------
    ValueError
        Fewer than 3 usable points, or nothing left after trimming.
    """
    from scipy.spatial import Delaunay, QhullError

    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise SeacolourError(f"points must have shape (P, 3), got {points.shape}")
    points = points[np.isfinite(points).all(axis=1)]
    if np.isfinite(outlier_threshold):
        points = points[~height_outliers(points, up, threshold=outlier_threshold)]
    if len(points) < 3:
        raise SeacolourError(f"points: need at least 3 points for a mesh, got {len(points)}")
    local = points @ _frame(up).T
    xy = local[:, :2]
    try:
        faces = Delaunay(xy).simplices.astype(np.int64)
    except QhullError as exc:
        raise SeacolourError(f"points: cannot triangulate ({str(exc).splitlines()[0]})") from None
    faces = _trim_long_edges(xy, faces, _spacing(xy, k), max_edge)
    if len(faces) == 0:
        raise SeacolourError("points: no triangle left after trimming long edges")
    c = xy[faces]
    area = ((c[:, 1, 0] - c[:, 0, 0]) * (c[:, 2, 1] - c[:, 0, 1])
            - (c[:, 2, 0] - c[:, 0, 0]) * (c[:, 1, 1] - c[:, 0, 1]))
    faces[area < 0] = faces[area < 0][:, [0, 2, 1]]
    used = np.unique(faces)
    remap = np.full(len(points), -1, np.int64)
    remap[used] = np.arange(len(used))
    return points[used], remap[faces]


def estimate_normals(points: np.ndarray, towards: np.ndarray, k: int = 12) -> np.ndarray:
    """Unit normals by PCA of the ``k`` nearest neighbours, flipped to face ``towards``.

    ``towards`` is ``(P, 3)``: for each point, a position it must face (e.g. the centre of a
    camera observing it) or ``(3,)`` a direction common to all (e.g. up).
    """
    from scipy.spatial import cKDTree

    points = np.asarray(points, dtype=np.float64)
    k = min(k, len(points))
    _, idx = cKDTree(points).query(points, k=k)
    nb = points[idx] - points[idx].mean(axis=1, keepdims=True)
    _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))
    normals = vecs[:, :, 0]
    towards = np.asarray(towards, dtype=np.float64)
    direction = towards - points if towards.ndim == 2 else np.broadcast_to(towards,
                                                                           points.shape)
    flip = (normals * direction).sum(axis=1) < 0
    normals[flip] *= -1
    return normals


def poisson_mesh(points: np.ndarray, normals: np.ndarray, *, depth: int = 9,
                 max_distance: float = 3.0, k: int = 6, threads: int = 1
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Screened Poisson mesh (pycolmap) of oriented points, trimmed to their support.

    Faces whose centroid is farther from the nearest point than ``max_distance`` times the
    mean point spacing (distance to ``k`` neighbours) are removed. One thread by default:
    the result is then deterministic (and on sparse points no slower).
    """
    import pycolmap
    import trimesh
    from scipy.spatial import cKDTree

    points = np.asarray(points, dtype=np.float64)
    if len(points) < 3:
        raise SeacolourError(f"points: need at least 3 points for a mesh, got {len(points)}")
    offset = points.mean(axis=0)
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "points.ply", Path(tmp) / "mesh.ply"
        header = ("ply\nformat binary_little_endian 1.0\n"
                  f"element vertex {len(points)}\n"
                  + "".join(f"property float {a}\n" for a in ("x", "y", "z", "nx", "ny", "nz"))
                  + "property uchar red\nproperty uchar green\nproperty uchar blue\n"
                  "end_header\n")
        record = np.zeros(len(points), dtype=[("p", "<f4", 6), ("c", "u1", 3)])
        record["p"] = np.column_stack([points - offset, normals])
        record["c"] = 128
        src.write_bytes(header.encode() + record.tobytes())
        options = pycolmap.PoissonMeshingOptions()
        options.trim = 0.0
        options.depth = int(depth)
        options.color = False
        options.num_threads = int(threads)
        pycolmap.poisson_meshing(str(src), str(dst), options)
        mesh = trimesh.load(dst, force="mesh", process=False)
    vertices = np.asarray(mesh.vertices, dtype=np.float64) + offset
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if len(faces) == 0:
        raise SeacolourError("points: Poisson reconstruction produced no surface")
    spacing = float(np.mean(_spacing(points, k)))
    dist, _ = cKDTree(points).query(vertices[faces].mean(axis=1))
    faces = faces[dist <= max_distance * spacing]
    if len(faces) == 0:
        raise SeacolourError("points: no face of the Poisson surface near the points")
    used = np.unique(faces)
    remap = np.full(len(vertices), -1, np.int64)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[faces]


def fit_plane(points: np.ndarray, iterations: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Robust least-squares plane through ``(P, 3)`` points: ``(centroid, unit normal)``.

    Principal components, refitted ``iterations`` times without the points farther from the
    plane than 3 robust standard deviations (1.4826 MAD) of the distances.
    """
    points = np.asarray(points, dtype=np.float64)
    keep = np.ones(len(points), bool)
    for _ in range(max(1, iterations)):
        centroid = points[keep].mean(axis=0)
        _, vecs = np.linalg.eigh(np.cov((points[keep] - centroid).T))
        normal = vecs[:, 0]
        dist = (points - centroid) @ normal
        mad = 1.4826 * np.median(np.abs(dist - np.median(dist)))
        new = np.abs(dist - np.median(dist)) <= 3 * mad if mad > 0 else keep
        if new.sum() < 3 or (new == keep).all():
            break
        keep = new
    return centroid, normal


def heightfield_fit(points: np.ndarray, up: np.ndarray, *, k: int = 8,
                    tolerance: float = 3.0) -> float:
    """Fraction of points a heightfield over the plane normal to ``up`` describes.

    A point fits when its height differs from the median height of its ``k`` nearest
    neighbours in the plane by at most ``tolerance`` times their mean distance in the plane
    (slopes up to about 70 degrees). Walls, overhangs and surfaces folded over in ``up``
    put neighbours in the plane at very different heights.
    """
    from scipy.spatial import cKDTree

    points = np.asarray(points, dtype=np.float64)
    if len(points) <= k:
        return 1.0
    local = points @ _frame(up).T
    dist, idx = cKDTree(local[:, :2]).query(local[:, :2], k=k + 1)
    residual = np.abs(local[:, 2] - np.median(local[idx[:, 1:], 2], axis=1))
    return float(np.mean(residual <= tolerance * dist[:, 1:].mean(axis=1)))


@dataclass(frozen=True)
class SurveyGeometry:
    """Is the survey downward-looking (a heightfield fits) or oblique?

    Attributes
    ----------
    method : str
        ``"heightfield"`` (downward) or ``"points"`` (oblique: range maps from the SfM points
        each view observes, no mesh).
    view_angle : float
        Median angle (degrees) between the cameras' optical axes and ``down``.
    fit : float
        :func:`heightfield_fit` of the points over the plane.
    down : tuple of float
        Normal of the plane fitted to the points, pointing away from the cameras.
    n_points, n_views : int
        Points and cameras used.
    """

    method: str
    view_angle: float
    fit: float
    down: tuple[float, float, float]
    n_points: int
    n_views: int

    @property
    def message(self) -> str:
        """One line: the decision and the numbers behind it."""
        if self.method == "heightfield":
            return (f"downward survey: median view angle {self.view_angle:.0f} deg from the "
                    f"surface normal, {100 * self.fit:.0f}% of the SfM points fit a "
                    "heightfield; heightfield mesh")
        why = (f"median view angle {self.view_angle:.0f} deg from the surface normal"
               if self.view_angle >= DOWNWARD_MAX_ANGLE else
               f"only {100 * self.fit:.0f}% of the SfM points fit a heightfield")
        kind = "oblique survey" if self.view_angle >= DOWNWARD_MAX_ANGLE else "rough surface"
        return (f"{kind}: {why}; range maps from the SfM points per view instead of a "
                "heightfield mesh")

    def to_dict(self) -> dict:
        """JSON-ready fields (the sfm summary's ``geometry``)."""
        return {"method": self.method, "view_angle_deg": round(self.view_angle, 2),
                "heightfield_fit": round(self.fit, 4),
                "down": [round(float(v), 6) for v in self.down],
                "n_points": self.n_points, "n_views": self.n_views,
                "max_view_angle_deg": DOWNWARD_MAX_ANGLE,
                "min_heightfield_fit": HEIGHTFIELD_MIN_FIT}


def survey_geometry(points: np.ndarray, centres: np.ndarray, axes: np.ndarray, *,
                    max_view_angle: float = DOWNWARD_MAX_ANGLE,
                    min_fit: float = HEIGHTFIELD_MIN_FIT) -> SurveyGeometry:
    """Decide between a heightfield mesh and per-view point ranges for a survey.

    A plane is fitted to the points (:func:`fit_plane`); "down" is its normal oriented away
    from the cameras. The survey is downward, and gets a heightfield, when the median angle
    between the optical axes and down is under ``max_view_angle`` and at least ``min_fit``
    of the points fit a heightfield over the plane (:func:`heightfield_fit`).

    Parameters
    ----------
    points : numpy.ndarray
        ``(P, 3)`` SfM points (P >= 3).
    centres : numpy.ndarray
        ``(N, 3)`` camera centres.
    axes : numpy.ndarray
        ``(N, 3)`` optical axes in world coordinates (third rows of cam_from_world).
    max_view_angle : float
        Degrees.
    min_fit : float
        In [0, 1].

    Returns
    -------
    SurveyGeometry
    """
    points = np.asarray(points, dtype=np.float64)
    points = points[np.isfinite(points).all(axis=1)]
    if len(points) < 3:
        raise SeacolourError(f"points: need at least 3 points to fit a surface, got {len(points)}")
    centres = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    axes = np.asarray(axes, dtype=np.float64).reshape(-1, 3)
    axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    centroid, down = fit_plane(points)
    if np.mean((centroid - centres) @ down) < 0:
        down = -down
    angles = np.degrees(np.arccos(np.clip(axes @ down, -1.0, 1.0)))
    view_angle = float(np.median(angles))
    fit = heightfield_fit(points, -down)
    method = "heightfield" if view_angle < max_view_angle and fit >= min_fit else "points"
    return SurveyGeometry(method, view_angle, fit, tuple(float(v) for v in down), len(points),
                          len(centres))


def model_geometry(sfm: str | os.PathLike, min_track: int = 2) -> SurveyGeometry:
    """:func:`survey_geometry` of a COLMAP model: its cameras and the points seen by at least
    ``min_track`` images (all points when the model has no tracks).

    Raises
    ------
    SurveyError
        Unreadable model, or fewer than 3 points.
    """
    views = read_model(sfm)
    sparse = read_points(sfm)
    xyz = sparse.xyz
    if sparse.observed:
        track = np.zeros(len(xyz), np.int64)
        for idx in sparse.observed.values():
            track[idx] += 1
        xyz = xyz[track >= min_track]
    if len(xyz) < 3:
        raise SurveyError(f"{sfm}: {len(xyz)} sparse points (seen by >= {min_track} images): "
                          "too few to tell the survey's geometry")
    return survey_geometry(xyz, np.stack([v.centre for v in views]),
                           np.stack([v.rotation[2] for v in views]))


@dataclass(frozen=True)
class MeshResult:
    """What :func:`build_mesh` wrote.

    Attributes
    ----------
    path : Path
        The mesh file (``SURVEY/mesh.ply`` by default).
    method : str
    n_points : int
        Sparse points available.
    n_vertices, n_faces : int
    """

    path: Path
    method: str
    n_points: int
    n_vertices: int
    n_faces: int


def build_mesh(survey_root: str | os.PathLike, *, sfm: str | os.PathLike | None = None,
               method: str = "heightfield", out: str | os.PathLike | None = None,
               min_track: int = 2, overwrite: bool = False,
               progress: Progress | None = None) -> MeshResult:
    """Mesh the sparse points of a survey's COLMAP model and write it as PLY.

    Parameters
    ----------
    survey_root : path-like
        The survey folder.
    sfm : path-like, optional
        The COLMAP model; default ``SURVEY/sfm``.
    method : {"heightfield", "poisson"}
        See the module docstring.
    out : path-like, optional
        Destination; default ``SURVEY/mesh.ply``.
    min_track : int
        Use only points observed by at least this many images (when the model has tracks).
    overwrite : bool
        Replace an existing mesh file.
    progress : callable, optional
        ``progress(done, 3)`` after reading, meshing and writing.

    Returns
    -------
    MeshResult
    """
    if method not in MESH_METHODS:
        raise SeacolourError(f"build_mesh method must be one of {', '.join(MESH_METHODS)}, "
                             f"got {method!r}")
    root = Path(survey_root)
    sfm_dir = Path(sfm) if sfm is not None else SurveyLayout(root).sfm
    path = Path(out) if out is not None else SurveyLayout(root).mesh
    if path.exists() and not overwrite:
        raise SeacolourError(f"{path} exists; pass overwrite=True (--overwrite) to replace it")
    views = read_model(sfm_dir)
    sparse = read_points(sfm_dir)
    xyz = sparse.xyz
    up = up_direction(np.stack([v.rotation for v in views]))
    track = np.zeros(len(xyz), np.int64)
    towards = np.broadcast_to(up * 1e6, xyz.shape).copy()  # far above: "face up"
    centres = {v.name: v.centre for v in views}
    for name, idx in sparse.observed.items():
        track[idx] += 1
        towards[idx] = centres[name]  # some camera that observes the point
    if sparse.observed:
        keep = track >= min_track
        xyz, towards = xyz[keep], towards[keep]
    if len(xyz) < 3:
        raise SurveyError(f"{sfm_dir}: {len(xyz)} sparse points (seen by >= {min_track} "
                          "images): too few for a mesh")
    if progress is not None:
        progress(1, 3)
    try:
        if method == "heightfield":
            vertices, faces = heightfield_mesh(xyz, up)
        else:
            vertices, faces = poisson_mesh(xyz, estimate_normals(xyz, towards))
    except ValueError as exc:
        raise SurveyError(f"{sfm_dir}: {exc}") from None
    if progress is not None:
        progress(2, 3)
    write_ply(path, vertices, faces)
    if progress is not None:
        progress(3, 3)
    return MeshResult(path, method, len(xyz), len(vertices), len(faces))
