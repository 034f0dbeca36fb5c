"""Cameras and poses of an SfM model, in COLMAP's conventions.

Conventions (COLMAP's): a pose is ``cam_from_world`` (``x_cam = R @ x_world + t``); the
camera looks along +z with +x right and +y down; pixel coordinates have (0, 0) at the
top-left *corner* of the image, so the centre of pixel ``[row i, column j]`` is at
``(u, v) = (j + 0.5, i + 0.5)``. Lens distortion is that of the COLMAP camera model, so
projections and rays are in the image as stored (the distorted pixel grid).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from seacolour.errors import SeacolourError
from seacolour.survey.io import SurveyError, image_size, write_bytes_atomic


@dataclass(frozen=True)
class Camera:
    """A COLMAP camera: model name, image size and parameters.

    Parameters
    ----------
    model : str
        A COLMAP camera model name, e.g. ``"PINHOLE"``, ``"OPENCV"``.
    width, height : int
        Image size in pixels.
    params : tuple of float
        The model's parameters in COLMAP's order (e.g. ``fx, fy, cx, cy`` for PINHOLE).
    """

    model: str
    width: int
    height: int
    params: tuple[float, ...]

    @cached_property
    def _colmap(self):
        import pycolmap

        try:
            return pycolmap.Camera(model=self.model, width=self.width, height=self.height,
                                   params=list(self.params))
        except Exception as exc:
            raise SeacolourError(f"unsupported camera model {self.model!r} with params "
                                 f"{self.params}: {exc}") from None

    def img_from_cam(self, points: np.ndarray) -> np.ndarray:
        """Project camera-frame points ``(N, 3)`` (z > 0) to pixel coordinates ``(N, 2)``."""
        points = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        return np.asarray(self._colmap.img_from_cam(points), dtype=np.float64)

    def cam_from_img(self, uv: np.ndarray) -> np.ndarray:
        """Undistorted normalised coordinates ``(N, 2)`` (x/z, y/z) of pixel coordinates."""
        uv = np.ascontiguousarray(np.asarray(uv, dtype=np.float64).reshape(-1, 2))
        return np.asarray(self._colmap.cam_from_img(uv), dtype=np.float64)

    def pixel_rays(self) -> np.ndarray:
        """Unit ray directions in the camera frame through every pixel centre, ``(H, W, 3)``."""
        jj, ii = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        xy = self.cam_from_img(np.column_stack([jj.ravel(), ii.ravel()]))
        rays = np.column_stack([xy, np.ones(len(xy))])
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        return rays.reshape(self.height, self.width, 3)


@dataclass(frozen=True)
class View:
    """One registered image: its file name, camera and ``cam_from_world`` pose.

    Parameters
    ----------
    name : str
        The image file name as stored in the model (e.g. ``"img_0001.png"``).
    camera : Camera
    rotation : numpy.ndarray
        ``(3, 3)`` rotation of ``cam_from_world``.
    translation : numpy.ndarray
        ``(3,)`` translation of ``cam_from_world``.
    """

    name: str
    camera: Camera
    rotation: np.ndarray = field(repr=False)
    translation: np.ndarray = field(repr=False)

    @property
    def stem(self) -> str:
        return Path(self.name).stem

    @property
    def centre(self) -> np.ndarray:
        """Camera centre in world coordinates."""
        return -self.rotation.T @ self.translation

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """World points ``(N, 3)`` to camera-frame points ``(N, 3)``."""
        return np.asarray(points, dtype=np.float64) @ self.rotation.T + self.translation

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points into this image.

        Returns
        -------
        uv : numpy.ndarray
            ``(N, 2)`` pixel coordinates (COLMAP convention); NaN for points behind the camera.
        ranges : numpy.ndarray
            ``(N,)`` Euclidean distance from the camera centre to each point.
        """
        cam = self.to_camera(points)
        ranges = np.linalg.norm(cam, axis=1)
        uv = np.full((len(cam), 2), np.nan)
        front = cam[:, 2] > 1e-9
        if front.any():
            uv[front] = self.camera.img_from_cam(cam[front])
        return uv, ranges

    def world_rays(self) -> np.ndarray:
        """Unit ray directions in the world frame through every pixel centre, ``(H, W, 3)``."""
        return self.camera.pixel_rays() @ self.rotation


def rotation_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` of a rotation matrix (w >= 0)."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(rotation).as_quat()
    q = np.array([w, x, y, z])
    return q if w >= 0 else -q


def write_colmap_text(folder: str | os.PathLike, views: list[View],
                      points: np.ndarray | None = None,
                      colors: np.ndarray | None = None,
                      tracks: list[list[tuple[int, np.ndarray]]] | None = None) -> Path:
    """Write a COLMAP text model (cameras, images, points3D, plus trivial rigs and frames).

    ``rigs.txt`` and ``frames.txt`` (one single-camera rig per camera, one frame per image)
    make the model readable by COLMAP >= 3.12; older readers ignore them.

    Parameters
    ----------
    folder : path-like
        Destination folder (created).
    views : list of View
        Registered images; image ids are 1-based positions in this list, and views sharing an
        equal :class:`Camera` share a camera id.
    points : numpy.ndarray, optional
        ``(P, 3)`` sparse points in world coordinates.
    colors : numpy.ndarray, optional
        ``(P, 3)`` uint8 colours of the points.
    tracks : list, optional
        For each point, its observations as ``(view index, uv)`` pairs.

    Returns
    -------
    pathlib.Path
        The folder.
    """
    folder = Path(folder)
    cameras: dict[Camera, int] = {}
    for view in views:
        cameras.setdefault(view.camera, len(cameras) + 1)
    cam_lines = ["# Camera list with one line of data per camera:",
                 "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
    for cam, cid in cameras.items():
        params = " ".join(repr(float(p)) for p in cam.params)
        cam_lines.append(f"{cid} {cam.model} {cam.width} {cam.height} {params}")
    points = np.zeros((0, 3)) if points is None else np.asarray(points, dtype=np.float64)
    tracks = tracks or [[] for _ in range(len(points))]
    colors = (np.full((len(points), 3), 128, np.uint8) if colors is None
              else np.asarray(colors, dtype=np.uint8))
    per_view: list[list[str]] = [[] for _ in views]
    point_tracks: list[list[str]] = []
    for pid, track in enumerate(tracks, start=1):
        entries = []
        for view_index, uv in track:
            idx = len(per_view[view_index])
            per_view[view_index].append(f"{float(uv[0])!r} {float(uv[1])!r} {pid}")
            entries.append(f"{view_index + 1} {idx}")
        point_tracks.append(entries)
    img_lines = ["# Image list with two lines of data per image:",
                 "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
                 "#   POINTS2D[] as (X, Y, POINT3D_ID)"]
    for index, view in enumerate(views):
        q = rotation_to_quaternion(view.rotation)
        t = view.translation
        img_lines.append(" ".join([str(index + 1), *(repr(float(x)) for x in (*q, *t)),
                                   str(cameras[view.camera]), view.name]))
        img_lines.append(" ".join(per_view[index]))
    pt_lines = ["# 3D point list with one line of data per point:",
                "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)"]
    for pid, (xyz, rgb, entries) in enumerate(zip(points, colors, point_tracks, strict=True),
                                              start=1):
        pt_lines.append(" ".join([str(pid), *(repr(float(x)) for x in xyz),
                                  *(str(int(c)) for c in rgb), "0.5", *entries]))
    rig_lines = ["# RIG_ID, NUM_SENSORS, REF_SENSOR_TYPE, REF_SENSOR_ID, SENSORS[]"]
    rig_lines += [f"{cid} 1 CAMERA {cid}" for cid in cameras.values()]
    frame_lines = ["# FRAME_ID, RIG_ID, RIG_FROM_WORLD[QW, QX, QY, QZ, TX, TY, TZ], "
                   "NUM_DATA_IDS, DATA_IDS[] as (SENSOR_TYPE, SENSOR_ID, DATA_ID)"]
    for index, view in enumerate(views):
        cid = cameras[view.camera]
        pose = " ".join(repr(float(x)) for x in (*rotation_to_quaternion(view.rotation),
                                                  *view.translation))
        frame_lines.append(f"{index + 1} {cid} {pose} 1 CAMERA {cid} {index + 1}")
    for name, lines in (("cameras.txt", cam_lines), ("images.txt", img_lines),
                        ("points3D.txt", pt_lines), ("rigs.txt", rig_lines),
                        ("frames.txt", frame_lines)):
        write_bytes_atomic(folder / name, ("\n".join(lines) + "\n").encode())
    return folder


def _int(text: str) -> int | None:
    try:
        return int(text)
    except ValueError:
        return None


def _floats(parts: list[str]) -> str | None:
    """The first of ``parts`` that is not a number, quoted, or ``None``."""
    for part in parts:
        try:
            float(part)
        except ValueError:
            return repr(part)
    return None


def _data_lines(path: Path) -> list[tuple[int, str]]:
    """``(line number, line)`` of a COLMAP text file, comments and blank lines left out."""
    return [(number, line) for number, line in enumerate(_text_lines(path), start=1)
            if line.strip() and not line.lstrip().startswith("#")]


def _text_lines(path: Path) -> list[str]:
    try:
        return path.read_bytes().decode("utf-8").splitlines()
    except UnicodeDecodeError as exc:
        raise _TextProblem(path, None, f"not a text file (byte {exc.start} is not UTF-8)"
                           ) from None


#: Largest image side a camera may declare (pycolmap reads a negative size as a huge one).
_MAX_SIDE = 1 << 20


def _bad_camera_size(folder: Path, camera_id: int, width: int, height: int) -> None:
    """Raise for a camera of an impossible size, naming the line of a text model."""
    text = folder / "cameras.txt"
    if text.is_file():
        try:
            _check_cameras(text)
        except _TextProblem as exc:
            raise SurveyError(str(exc)) from None
    raise SurveyError(f"{folder}: camera {camera_id} declares {width}x{height} pixels "
                      f"(each side must be 1 to {_MAX_SIDE})")


class _TextProblem(Exception):
    def __init__(self, path: Path, line: int | None, problem: str) -> None:
        where = f"{path}: line {line}" if line is not None else str(path)
        super().__init__(f"{where}: {problem}")


def _check_cameras(path: Path) -> set[int]:
    import pycolmap

    ids: set[int] = set()
    for number, line in _data_lines(path):
        parts = line.split()
        if len(parts) < 4:
            raise _TextProblem(path, number, f"expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[], "
                                             f"got {len(parts)} fields")
        cid, width, height = _int(parts[0]), _int(parts[2]), _int(parts[3])
        if cid is None or width is None or height is None or width < 1 or height < 1:
            raise _TextProblem(path, number, "CAMERA_ID, WIDTH and HEIGHT must be positive "
                                             f"integers, got {' '.join(parts[:4])!r}")
        try:
            expected = len(pycolmap.Camera.create_from_model_name(1, parts[1], 1.0, 2, 2).params)
        except Exception:
            raise _TextProblem(path, number, f"unsupported camera model {parts[1]!r}"
                               ) from None
        if len(parts) - 4 != expected:
            raise _TextProblem(path, number, f"camera model {parts[1]} takes {expected} "
                                             f"parameters, got {len(parts) - 4}")
        bad = _floats(parts[4:])
        if bad is not None:
            raise _TextProblem(path, number, f"camera parameter {bad} is not a number")
        if cid in ids:
            raise _TextProblem(path, number, f"camera {cid} is defined twice")
        ids.add(cid)
    return ids


def _check_images(path: Path, cameras: set[int]) -> set[int]:
    ids: set[int] = set()
    lines = _text_lines(path)
    number = 0
    while number < len(lines):
        line = lines[number]
        number += 1
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = line.split()
        if len(parts) < 10:
            raise _TextProblem(path, number, "expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID "
                                             f"NAME, got {len(parts)} fields")
        iid, cid = _int(parts[0]), _int(parts[8])
        bad = _floats(parts[1:8])
        if iid is None or cid is None:
            raise _TextProblem(path, number, "IMAGE_ID and CAMERA_ID must be integers, got "
                                             f"{parts[0]!r} and {parts[8]!r}")
        if bad is not None:
            raise _TextProblem(path, number, f"pose value {bad} is not a number")
        if cameras and cid not in cameras:
            raise _TextProblem(path, number, f"camera {cid} is not in cameras.txt")
        if iid in ids:
            raise _TextProblem(path, number, f"image {iid} is listed twice")
        ids.add(iid)
        # The next line, empty or not, holds the image's 2D points: (X, Y, POINT3D_ID)...
        points = lines[number].split() if number < len(lines) else []
        number += 1
        if len(points) % 3 or _floats(points) is not None or any(
                _int(v) is None for v in points[2::3]):
            raise _TextProblem(path, number, "expected the image's 2D points as triples X Y "
                                             "POINT3D_ID after its pose line")
    return ids


def _check_points(path: Path, images: set[int]) -> None:
    ids: set[int] = set()
    for number, line in _data_lines(path):
        parts = line.split()
        if len(parts) < 8 or (len(parts) - 8) % 2:
            raise _TextProblem(path, number, "expected POINT3D_ID X Y Z R G B ERROR and "
                                             "(IMAGE_ID POINT2D_IDX) pairs, got "
                                             f"{len(parts)} fields")
        pid = _int(parts[0])
        bad = _floats(parts[1:8])
        if pid is None or bad is not None:
            raise _TextProblem(path, number, f"point value {bad or repr(parts[0])} is not a "
                                             "number")
        rgb = [_int(v) for v in parts[4:7]]
        if any(c is None or not 0 <= c <= 255 for c in rgb):
            raise _TextProblem(path, number, f"colour must be three integers 0-255, got "
                                             f"{' '.join(parts[4:7])!r}")
        track = [_int(v) for v in parts[8:]]
        if any(v is None for v in track):
            raise _TextProblem(path, number, "track entries must be integers")
        missing = [v for v in track[::2] if images and v not in images]
        if missing:
            raise _TextProblem(path, number, f"track names image {missing[0]}, which is not "
                                             "in images.txt")
        if pid in ids:
            raise _TextProblem(path, number, f"point {pid} is listed twice")
        ids.add(pid)


def _text_problem(folder: Path) -> str | None:
    """Name the file and line of the first malformed entry of a COLMAP text model.

    COLMAP's own reader reports only its C++ check (``Check failed: line_stream >> ...``):
    this reads the text files the same way, to say which line is wrong and why.
    """
    try:
        cameras = _check_cameras(folder / "cameras.txt") if (folder / "cameras.txt"
                                                             ).is_file() else set()
        images = _check_images(folder / "images.txt", cameras) if (folder / "images.txt"
                                                                   ).is_file() else set()
        if (folder / "points3D.txt").is_file():
            _check_points(folder / "points3D.txt", images)
    except _TextProblem as exc:
        return str(exc)
    except OSError as exc:
        return f"{exc.filename}: cannot read ({exc.strerror})"
    return None


def _colmap_error(folder: Path, exc: Exception) -> SurveyError:
    """One line for a model pycolmap could not read: the file and line when it is text."""
    problem = _text_problem(folder)
    if problem is not None:
        return SurveyError(problem)
    message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    # COLMAP's check strings ("[file.cc:123] Check failed: stream >> x >> y") and C++
    # library errors ("unordered_map::at") name its own source, not the input.
    if re.search(r"Check failed|::|\.(cc|h|cpp):\d", message):
        files = sorted(p.name for p in folder.glob("*") if p.suffix in (".bin", ".txt")
                       and p.stem in ("cameras", "images", "points3D", "rigs", "frames"))
        message = "corrupt or truncated model files" + (f": {', '.join(files)}" if files
                                                        else "")
    return SurveyError(f"{folder}: cannot read COLMAP model ({message})")


def read_model(folder: str | os.PathLike) -> list[View]:
    """Read the registered images of a COLMAP model (text or binary) with pycolmap.

    Raises
    ------
    SurveyError
        If the folder holds no readable model, or the model has no registered image.
    """
    import pycolmap

    folder = Path(folder)
    if not any((folder / f"images.{ext}").is_file() for ext in ("txt", "bin")):
        raise SurveyError(f"{folder}: no COLMAP model (images.txt or images.bin)")
    try:
        rec = pycolmap.Reconstruction(str(folder))
    except Exception as exc:
        raise _colmap_error(folder, exc) from None
    views = []
    for image_id in sorted(rec.reg_image_ids()):
        image = rec.image(image_id)
        cam = rec.camera(image.camera_id)
        if not (0 < int(cam.width) <= _MAX_SIDE and 0 < int(cam.height) <= _MAX_SIDE):
            _bad_camera_size(folder, image.camera_id, int(cam.width), int(cam.height))
        pose = image.cam_from_world()
        camera = Camera(cam.model.name, int(cam.width), int(cam.height),
                        tuple(float(p) for p in cam.params))
        views.append(View(image.name, camera, np.asarray(pose.rotation.matrix()),
                          np.asarray(pose.translation, dtype=np.float64)))
    if not views:
        raise SurveyError(f"{folder}: COLMAP model has no registered images")
    return views


def check_camera_sizes(views: list[View], images: dict[str, Path],
                       model: str | os.PathLike) -> None:
    """Refuse an image whose size (from its header) differs from its camera's in the model.

    Parameters
    ----------
    views : list of View
        The model's registered views.
    images : dict of str to pathlib.Path
        Image stem -> file; stems without a view are not checked.
    model : path-like
        The model folder, named in the message.

    Raises
    ------
    SurveyError
        Naming the first image file whose size is not its camera's.
    """
    for view in views:
        path = images.get(view.stem)
        size = None if path is None else image_size(path)
        if size is not None and size != (view.camera.width, view.camera.height):
            raise SurveyError(f"{path}: image is {size[0]}x{size[1]} but its camera in "
                              f"{model} is {view.camera.width}x{view.camera.height}")


@dataclass(frozen=True)
class SparsePoints:
    """The sparse 3D points of an SfM model and which images observe them.

    Attributes
    ----------
    xyz : numpy.ndarray
        ``(P, 3)`` float64 world coordinates.
    colors : numpy.ndarray
        ``(P, 3)`` uint8 RGB colours.
    observed : dict of str to numpy.ndarray
        Image name -> int64 indices into ``xyz`` of the points that image observes (its
        feature track entries). Empty when the model stores no tracks.
    """

    xyz: np.ndarray = field(repr=False)
    colors: np.ndarray = field(repr=False)
    observed: dict[str, np.ndarray] = field(repr=False)

    def __len__(self) -> int:
        return len(self.xyz)


def read_points(folder: str | os.PathLike) -> SparsePoints:
    """Read the sparse points and their tracks of a COLMAP model (text or binary).

    Raises
    ------
    SurveyError
        If the folder holds no readable model.
    """
    import pycolmap

    folder = Path(folder)
    if not any((folder / f"points3D.{ext}").is_file() for ext in ("txt", "bin")):
        raise SurveyError(f"{folder}: no COLMAP points (points3D.txt or points3D.bin)")
    try:
        rec = pycolmap.Reconstruction(str(folder))
    except Exception as exc:
        raise _colmap_error(folder, exc) from None
    names = {image_id: rec.image(image_id).name for image_id in rec.reg_image_ids()}
    xyz = np.zeros((rec.num_points3D(), 3))
    colors = np.zeros((len(xyz), 3), np.uint8)
    per_image: dict[str, list[int]] = {name: [] for name in names.values()}
    for index, (_, point) in enumerate(sorted(rec.points3D.items())):
        xyz[index] = point.xyz
        colors[index] = point.color
        for element in point.track.elements:
            name = names.get(element.image_id)
            if name is not None:
                per_image[name].append(index)
    observed = {name: np.unique(np.asarray(idx, np.int64)) for name, idx in per_image.items()
                if idx}
    return SparsePoints(xyz, colors, observed)
