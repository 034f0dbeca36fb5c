"""Surface meshes (PLY/OBJ) in the SfM world frame."""

from __future__ import annotations

import codecs
import io
import os
from pathlib import Path

import numpy as np

from seacolour.errors import SeacolourError
from seacolour.survey.io import SurveyError, write_bytes_atomic


def check_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Validate a triangle mesh; return float64 ``(V, 3)`` vertices and int64 ``(F, 3)`` faces.

    Raises
    ------
    ValueError
        Non-finite or misshapen vertices, no faces, non-integer faces, or faces indexing
        vertices that do not exist.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or not np.isfinite(vertices).all():
        raise SeacolourError(f"vertices must be a finite (V, 3) array, got shape {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0 or faces.dtype.kind not in "iu":
        raise SeacolourError(f"faces must be a non-empty (F, 3) integer array, got shape "
                             f"{faces.shape} and dtype {faces.dtype}")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise SeacolourError(f"faces index vertices outside 0..{len(vertices) - 1}")
    return vertices, faces.astype(np.int64, copy=False)


def validate_mesh(vertices: np.ndarray, faces: np.ndarray, path: str | os.PathLike
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Validate a mesh read from ``path``; every command that loads a mesh goes through this.

    One check, so that a malformed mesh gets the same one-line message from every command
    (ranges, texture, evaluate, consistency, fit/run in mode multiview) instead of an
    ``IndexError`` deep inside one stage and unrelated messages in the others.

    Parameters
    ----------
    vertices : numpy.ndarray
        ``(V, 3)`` vertex coordinates.
    faces : numpy.ndarray
        ``(F, 3)`` integer vertex indices.
    path : str or os.PathLike
        The mesh file, named in the messages.

    Returns
    -------
    vertices : numpy.ndarray
        ``(V, 3)`` float64.
    faces : numpy.ndarray
        ``(F, 3)`` int64.

    Raises
    ------
    SurveyError
        No faces, faces that are not triangles, a face index that is negative or past the
        last vertex, a non-finite vertex coordinate, or zero total surface area.
    """
    vertices = np.asarray(vertices)
    faces = np.asarray(faces)
    if faces.ndim != 2 or len(faces) == 0:
        raise SurveyError(f"{path}: mesh has no faces")
    if faces.shape[1] != 3 or faces.dtype.kind not in "iu":
        raise SurveyError(f"{path}: mesh faces must be triangles of integer vertex indices, "
                          f"got shape {faces.shape} and dtype {faces.dtype}")
    if vertices.ndim != 2 or vertices.shape[1] != 3 or vertices.dtype.kind not in "fiu":
        raise SurveyError(f"{path}: mesh vertices must be (V, 3) numbers, got shape "
                          f"{vertices.shape} and dtype {vertices.dtype}")
    vertices = vertices.astype(np.float64, copy=False)
    faces = faces.astype(np.int64, copy=False)
    bad = np.flatnonzero(~np.isfinite(vertices).all(axis=1))
    if len(bad):
        raise SurveyError(f"{path}: mesh vertex {bad[0]} has a non-finite coordinate "
                          f"({', '.join(f'{c:g}' for c in vertices[bad[0]])})"
                          + (f" ({len(bad)} such vertices)" if len(bad) > 1 else ""))
    low, high = faces.min(axis=1), faces.max(axis=1)
    if low.min() < 0:
        k = int(np.argmax(low < 0))
        raise SurveyError(f"{path}: mesh face {k} has a negative vertex index {low[k]}")
    if high.max() >= len(vertices):
        k = int(np.argmax(high >= len(vertices)))
        raise SurveyError(f"{path}: mesh face {k} indexes vertex {high[k]} but the mesh has "
                          f"{len(vertices)} vertices (0..{len(vertices) - 1})")
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    with np.errstate(all="ignore"):  # huge coordinates overflow to inf: area > 0 all the same
        area = 0.5 * float(np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())
    if not area > 0:
        raise SurveyError(f"{path}: mesh has zero surface area ({len(faces)} degenerate "
                          "faces)")
    return vertices, faces


def read_mesh(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read and validate a triangle mesh (see :func:`validate_mesh`).

    Returns
    -------
    vertices : numpy.ndarray
        ``(V, 3)`` float64.
    faces : numpy.ndarray
        ``(F, 3)`` int64 vertex indices.

    Raises
    ------
    SurveyError
        If the file cannot be read or fails :func:`validate_mesh`.
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise SurveyError(f"{path}: no such mesh file" if not path.exists()
                          else f"{path}: is a folder, not a mesh file")
    if path.suffix.lower() == ".obj":
        _check_text(path)
    try:
        with np.errstate(all="ignore"):  # trimesh's own arithmetic on odd files
            mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for broken files
        raise SurveyError(f"{path}: cannot read mesh ({_first_line(exc)})") from None
    faces = getattr(mesh, "faces", None)
    vertices = getattr(mesh, "vertices", None)
    if faces is None or vertices is None:
        raise SurveyError(f"{path}: mesh has no faces")
    return validate_mesh(vertices, faces, path)


def _first_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return lines[0] if lines else type(exc).__name__


def _check_text(path: Path, block: int = 1 << 20) -> None:
    """Refuse an OBJ that is no UTF-8 text (or holds NUL bytes), read in blocks: trimesh
    reads the whole file into memory, and on other bytes fails in its charset detection."""
    decoder = codecs.getincrementaldecoder("utf-8")()
    at = 0
    try:
        with open(path, "rb") as f:
            while chunk := f.read(block):
                nul = chunk.find(b"\0")
                if nul >= 0:
                    raise SurveyError(f"{path}: not a text OBJ file (byte {at + nul} is NUL)")
                try:
                    decoder.decode(chunk)
                except UnicodeDecodeError as exc:
                    raise SurveyError(f"{path}: not a text OBJ file (byte {at + exc.start} is "
                                      "not UTF-8)") from None
                at += len(chunk)
            decoder.decode(b"", final=True)
    except UnicodeDecodeError:
        raise SurveyError(f"{path}: not a text OBJ file (it ends inside a UTF-8 character)"
                          ) from None
    except OSError as exc:
        raise SurveyError(f"{path}: cannot read mesh ({exc.strerror or exc})") from None


def write_ply(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray,
              vertex_colors: np.ndarray | None = None) -> Path:
    """Write a binary PLY mesh atomically (optional ``(V, 3|4)`` uint8 vertex colours)."""
    import trimesh

    mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64),
                           np.asarray(faces, dtype=np.int64), process=False,
                           vertex_colors=vertex_colors)
    buf = io.BytesIO()
    mesh.export(buf, file_type="ply", encoding="binary")
    return write_bytes_atomic(path, buf.getvalue())
