"""Points on a surface, and image values at points: where the metrics and textures sample.

* :func:`sample_surface_points` draws points uniformly over the area of a triangle mesh;
  :func:`backproject_points` takes them from random pixels of known range when there is no
  mesh;
* :func:`bilinear_corners` and :func:`sample_bilinear` read an image between its pixel
  centres (COLMAP convention: pixel ``[i, j]`` has its centre at ``(j + 0.5, i + 0.5)``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from seacolour.checks import check_positive_int
from seacolour.errors import SeacolourError
from seacolour.sfm.mesh import check_mesh
from seacolour.sfm.model import View

__all__ = ["backproject_points", "bilinear_corners", "sample_bilinear", "sample_surface_points"]


def _generator(rng: np.random.Generator | int | None) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is None or isinstance(rng, (int, np.integer)):
        return np.random.default_rng(rng)
    raise SeacolourError(f"rng must be a numpy Generator, an int seed or None, got {rng!r}")


def sample_surface_points(vertices: np.ndarray, faces: np.ndarray, n: int,
                          rng: np.random.Generator | int | None = None
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Draw points uniformly over the area of a triangle mesh.

    Parameters
    ----------
    vertices : numpy.ndarray
        ``(V, 3)`` vertex positions.
    faces : numpy.ndarray
        ``(F, 3)`` vertex indices.
    n : int
        Number of points.
    rng : numpy.random.Generator or int or None
        Random generator or seed.

    Returns
    -------
    points : numpy.ndarray
        ``(n, 3)`` float64 positions.
    face : numpy.ndarray
        ``(n,)`` int64 index of the face each point lies on (for per-face statistics).

    Raises
    ------
    ValueError
        For malformed arrays, ``n < 1`` or a mesh of zero area.

    Examples
    --------
    >>> import numpy as np
    >>> vertices = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])  # a unit square
    >>> faces = np.array([[0, 1, 2], [0, 2, 3]])
    >>> points, face = sample_surface_points(vertices, faces, 5, rng=0)
    >>> points.shape, face.shape
    ((5, 3), (5,))
    >>> bool((points[:, 2] == 0).all() and (points[:, :2] >= 0).all()
    ...      and (points[:, :2] <= 1).all())
    True
    """
    vertices, faces = check_mesh(vertices, faces)
    n = check_positive_int("n", n)
    rng = _generator(rng)
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    areas = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    total = areas.sum()
    if not total > 0:
        raise SeacolourError("faces: the mesh has zero surface area")
    face = rng.choice(len(faces), size=n, p=areas / total).astype(np.int64)
    # Uniform barycentric coordinates: the square root makes the density flat over the triangle
    # instead of piling up at vertex a.
    s = np.sqrt(rng.random(n))
    r = rng.random(n)
    wa, wb, wc = 1.0 - s, s * (1.0 - r), s * r
    points = wa[:, None] * a[face] + wb[:, None] * b[face] + wc[:, None] * c[face]
    return points, face


def backproject_points(views: Sequence[View],
                       range_maps_loader: Callable[[View], np.ndarray | None], n: int,
                       rng: np.random.Generator | int | None = None
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Surface points from random pixels of known range, when there is no mesh.

    Each range map is loaded once. The ``n`` points are shared evenly over the views; a view
    with no range map or too few known pixels passes its unused share on to the later views.
    A pixel ``[i, j]`` becomes ``centre + range * ray`` with the world ray through its centre
    ``(u, v) = (j + 0.5, i + 0.5)``.

    Parameters
    ----------
    views : sequence of View
        Registered views.
    range_maps_loader : callable
        ``range_maps_loader(view)`` returns that view's ``(H, W)`` range map (NaN = unknown),
        or ``None`` if it has none.
    n : int
        Number of points wanted.
    rng : numpy.random.Generator or int or None
        Random generator or seed.

    Returns
    -------
    points : numpy.ndarray
        ``(M, 3)`` float64 world positions, ``M <= n`` (less only if the maps hold fewer known
        pixels).
    view_index : numpy.ndarray
        ``(M,)`` int64 index into ``views`` of the view each point was taken from.

    Raises
    ------
    ValueError
        If ``n < 1``, a range map's shape does not match its camera, or no view has a pixel of
        known range.

    Examples
    --------
    >>> import numpy as np
    >>> from seacolour.sfm.model import Camera, View
    >>> camera = Camera("PINHOLE", 4, 4, (4.0, 4.0, 2.0, 2.0))
    >>> view = View("a.png", camera, np.eye(3), np.zeros(3))  # at the origin, looking along +z
    >>> points, source = backproject_points([view], lambda v: np.full((4, 4), 2.0), 3, rng=0)
    >>> np.linalg.norm(points, axis=1).round(12), source
    (array([2., 2., 2.]), array([0, 0, 0]))
    """
    n = check_positive_int("n", n)
    views = list(views)
    if not views:
        raise SeacolourError("views must not be empty")
    rng = _generator(rng)
    chunks: list[np.ndarray] = []
    sources: list[np.ndarray] = []
    remaining = n
    for index, view in enumerate(views):
        if remaining == 0:
            break
        quota = math.ceil(remaining / (len(views) - index))
        ranges = range_maps_loader(view)
        if ranges is None:
            continue
        ranges = np.asarray(ranges)
        cam = view.camera
        if ranges.shape != (cam.height, cam.width):
            raise SeacolourError(f"range map of {view.name} has shape {ranges.shape}, expected "
                                 f"{(cam.height, cam.width)} from its camera")
        flat = ranges.reshape(-1)
        with np.errstate(invalid="ignore"):
            known = np.flatnonzero(np.isfinite(flat) & (flat > 0))
        if len(known) == 0:
            continue
        pick = known[rng.choice(len(known), size=min(quota, len(known)), replace=False)]
        rows, cols = np.divmod(pick, cam.width)
        uv = np.column_stack([cols + 0.5, rows + 0.5])
        # Rays only for the chosen pixels: a full world_rays() grid would cost far more.
        rays = np.column_stack([cam.cam_from_img(uv), np.ones(len(uv))])
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        rays = rays @ view.rotation  # camera to world: R^T applied to row vectors
        chunks.append(view.centre + flat[pick].astype(np.float64)[:, None] * rays)
        sources.append(np.full(len(pick), index, dtype=np.int64))
        remaining -= len(pick)
    if not chunks:
        raise SeacolourError("range_maps_loader: no view has a pixel of known range")
    return np.concatenate(chunks), np.concatenate(sources)


def bilinear_corners(uv: np.ndarray, height: int, width: int
                     ) -> tuple[np.ndarray, ...]:
    """The four pixels around each ``(u, v)`` and the weights between them.

    Returns ``x0, y0, x1, y1`` (int64 columns and rows, edge-clamped) and ``fx, fy`` (the
    fractional offsets from ``x0, y0``); pixel centres are at ``(j + 0.5, i + 0.5)``.

    Examples
    --------
    >>> import numpy as np
    >>> x0, y0, x1, y1, fx, fy = bilinear_corners(np.array([[1.0, 1.25]]), 4, 4)
    >>> x0, y0, x1, y1
    (array([0]), array([0]), array([1]), array([1]))
    >>> fx, fy
    (array([0.5]), array([0.75]))
    """
    x = np.clip(uv[:, 0] - 0.5, 0.0, width - 1.0)
    y = np.clip(uv[:, 1] - 0.5, 0.0, height - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.int64), max(width - 2, 0))
    y0 = np.minimum(np.floor(y).astype(np.int64), max(height - 2, 0))
    x1 = np.minimum(x0 + 1, width - 1)
    y1 = np.minimum(y0 + 1, height - 1)
    return x0, y0, x1, y1, x - x0, y - y0


def sample_bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinearly interpolate an image at pixel coordinates.

    Parameters
    ----------
    image : numpy.ndarray
        ``(H, W, C)`` (or ``(H, W)``) array.
    uv : numpy.ndarray
        ``(K, 2)`` COLMAP pixel coordinates; the centre of pixel ``[i, j]`` is
        ``(j + 0.5, i + 0.5)``. Coordinates within half a pixel of the border take the edge
        pixels (clamped).

    Returns
    -------
    numpy.ndarray
        ``(K, C)`` (or ``(K,)``) float64 values.

    Examples
    --------
    >>> import numpy as np
    >>> image = np.array([[0.0, 1.0], [2.0, 3.0]])
    >>> sample_bilinear(image, [[0.5, 0.5], [1.0, 1.0], [1.5, 0.5]])  # centres, and between
    array([0. , 1.5, 1. ])
    """
    image = np.asarray(image)
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    if image.ndim not in (2, 3):
        raise SeacolourError(f"image must have shape (H, W) or (H, W, C), got {image.shape}")
    x0, y0, x1, y1, fx, fy = bilinear_corners(uv, *image.shape[:2])
    if image.ndim == 3:
        fx = fx[:, None]
        fy = fy[:, None]
    top = image[y0, x0] * (1.0 - fx) + image[y0, x1] * fx
    bottom = image[y1, x0] * (1.0 - fx) + image[y1, x1] * fx
    return (top * (1.0 - fy) + bottom * fy).astype(np.float64)
