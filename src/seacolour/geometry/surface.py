"""Measures of a triangle mesh: vertex normals and surface area."""

from __future__ import annotations

import numpy as np

from seacolour.sfm.mesh import check_mesh

__all__ = ["surface_area", "vertex_normals"]


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (zero for vertices of no or degenerate faces).

    Parameters
    ----------
    vertices : numpy.ndarray
        ``(V, 3)`` positions.
    faces : numpy.ndarray
        ``(F, 3)`` vertex indices.

    Returns
    -------
    numpy.ndarray
        ``(V, 3)`` float32.

    Examples
    --------
    >>> import numpy as np
    >>> vertices = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    >>> vertex_normals(vertices, np.array([[0, 1, 2], [0, 2, 3]]))
    array([[0., 0., 1.],
           [0., 0., 1.],
           [0., 0., 1.],
           [0., 0., 1.]], dtype=float32)
    """
    vertices, faces = check_mesh(vertices, faces)
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    # The unnormalised cross product is twice the face area times its normal: summing it
    # weights each face by its area. bincount is far faster than np.add.at on millions.
    cross = np.cross(b - a, c - a)
    normals = np.empty((len(vertices), 3))
    flat = faces.ravel()
    for k in range(3):
        normals[:, k] = np.bincount(flat, weights=np.repeat(cross[:, k], 3),
                                    minlength=len(vertices))
    norm = np.linalg.norm(normals, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        normals = np.where(norm > 0, normals / norm, 0.0)
    return normals.astype(np.float32)


def surface_area(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Total area of a triangle mesh.

    Parameters
    ----------
    vertices : numpy.ndarray
        ``(V, 3)`` positions.
    faces : numpy.ndarray
        ``(F, 3)`` vertex indices.

    Returns
    -------
    float

    Examples
    --------
    >>> import numpy as np
    >>> vertices = np.array([[0.0, 0, 0], [2, 0, 0], [2, 1, 0], [0, 1, 0]])
    >>> surface_area(vertices, np.array([[0, 1, 2], [0, 2, 3]]))
    2.0
    """
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    return float(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())
