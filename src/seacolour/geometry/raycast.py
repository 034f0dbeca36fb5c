"""First hits of rays on a triangle mesh with Embree (via embreex, imported when used)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from seacolour.sfm.mesh import check_mesh
from seacolour.sfm.model import View

__all__ = ["Hits", "RayCaster", "cast_view", "hit_fraction", "range_map"]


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

    Examples
    --------
    >>> import numpy as np
    >>> vertices = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    >>> caster = RayCaster(vertices, np.array([[0, 1, 2], [0, 2, 3]]))
    >>> hits = caster.cast(np.array([[0.75, 0.25, 1.0], [3, 3, 1]]), np.array([[0.0, 0, -1]] * 2))
    >>> hits.distance.round(5), hits.face  # Embree works in float32; the second ray misses
    (array([ 1., nan]), array([ 0, -1]))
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

    Examples
    --------
    >>> import numpy as np
    >>> from seacolour.sfm.model import Camera, View
    >>> camera = Camera("PINHOLE", 4, 4, (4.0, 4.0, 2.0, 2.0))
    >>> view = View("a.png", camera, np.eye(3), np.zeros(3))  # at the origin, looking along +z
    >>> vertices = np.array([[-5.0, -5, 2], [5, -5, 2], [5, 5, 2], [-5, 5, 2]])  # z = 2
    >>> faces = np.array([[0, 1, 2], [0, 2, 3]])
    >>> ranges, face = cast_view(view, RayCaster(vertices, faces))
    >>> ranges.shape, float(ranges.min()).__round__(4), sorted(set(face.ravel().tolist()))
    ((4, 4), 2.031, [0, 1])
    """
    if rays is None:
        rays = view.camera.pixel_rays()
    world = rays.reshape(-1, 3) @ view.rotation
    hits = caster.cast(np.broadcast_to(view.centre, world.shape), world)
    shape = (view.camera.height, view.camera.width)
    return hits.distance.astype(np.float32).reshape(shape), hits.face.reshape(shape)


def range_map(view: View, caster: RayCaster, rays: np.ndarray | None = None) -> np.ndarray:
    """Range map of one view: ``(H, W)`` float32 Euclidean range, NaN where unknown.

    :func:`cast_view` without the face indices.

    Examples
    --------
    >>> import numpy as np
    >>> from seacolour.sfm.model import Camera, View
    >>> camera = Camera("PINHOLE", 4, 4, (4.0, 4.0, 2.0, 2.0))
    >>> view = View("a.png", camera, np.eye(3), np.zeros(3))  # at the origin, looking along +z
    >>> vertices = np.array([[-5.0, -5, 2], [5, -5, 2], [5, 5, 2], [-5, 5, 2]])  # z = 2
    >>> faces = np.array([[0, 1, 2], [0, 2, 3]])
    >>> ranges = range_map(view, RayCaster(vertices, faces))
    >>> ranges.dtype, bool(np.isfinite(ranges).all())
    (dtype('float32'), True)
    """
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

    Examples
    --------
    >>> import numpy as np
    >>> from seacolour.sfm.model import Camera, View
    >>> camera = Camera("PINHOLE", 4, 4, (4.0, 4.0, 2.0, 2.0))
    >>> view = View("a.png", camera, np.eye(3), np.zeros(3))  # at the origin, looking along +z
    >>> vertices = np.array([[-5.0, -5, 2], [5, -5, 2], [5, 5, 2], [-5, 5, 2]])  # z = 2
    >>> faces = np.array([[0, 1, 2], [0, 2, 3]])
    >>> hit_fraction([view], RayCaster(vertices, faces))
    array([1.])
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
