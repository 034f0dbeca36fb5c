"""Structure from motion on a survey's images with COLMAP (through pycolmap), CPU only.

Stages (reported as ``progress(stage, done, total)``):

``images``, ``features``
    SIFT features of every survey image, one shared camera (``CameraMode.SINGLE``), found
    on contrast-normalised grey copies (:func:`feature_image`; dark, colour-cast linear
    underwater images starve SIFT's absolute contrast threshold).
``matching``
    ``auto`` (default): ``exhaustive`` for up to :data:`AUTO_EXHAUSTIVE_MAX` images, else
    ``sequential``. Exhaustive matching tries all N(N-1)/2 pairs; it cannot lose the track
    when consecutive images do not overlap (a turn, a blurred frame, shuffled names), which
    sequential matching does, but its cost is quadratic: 200 images make 19,900 pairs, about
    6 times the ~3,400 of sequential matching with the default overlap. Measured on 2 CPU
    cores at 4096 features (1920x696 frames), a pair costs about 60 ms: 20 minutes for 200
    images, 45 for 300, against about 2 for the 70 images of a typical dive transect.
    ``sequential`` (surveys are image sequences): each image with the next
    ``overlap`` images plus quadratic gaps. COLMAP's vocabulary-tree loop detection is used
    only if a vocabulary tree file is given (it would otherwise be downloaded); instead, after
    a first reconstruction, images are matched with their nearest neighbours *in space*
    (adjacent survey lines, revisits) and the model is rebuilt: loop closure by proximity.
    ``exhaustive``: every pair (small sets). ``spatial``: nearest neighbours by the camera
    positions of a navigation file (needs ``scale_from=NavScale(...)``).
``mapping``
    COLMAP's incremental mapper; the largest model is kept. Then, with ``retry``, images not
    in it are matched with every other image (at most :data:`RETRY_MAX_PAIRS` new pairs,
    spread evenly) and the mapper continues from the kept model, which also absorbs the
    images of smaller sub-models it can reach (pycolmap has no model merging). Images still
    left out are reported with a reason (:func:`unregistered_reasons`): no verified matches,
    too few inlier matches, a pose not found, or a separate sub-model.
``scale``
    Optional metric scale: a known distance between camera centres (a stereo baseline) or a
    navigation file of camera positions in metres, fitted by a similarity transform (which
    also puts the model in the navigation frame).
``write``
    ``SURVEY/sfm/`` (COLMAP text model and ``seacolour.json``: units, matcher, unregistered
    images with reasons, geometry), and with ``mesh`` set, ``SURVEY/mesh.ply`` from the
    sparse points (:mod:`seacolour.sfm.meshing`). ``mesh="auto"`` (the default) writes a
    heightfield mesh only for a downward survey (:func:`seacolour.sfm.meshing.survey_geometry`);
    for an oblique one no mesh is written and the range maps come from the SfM points per
    view (``seacolour ranges --method points``).

COLMAP is multi-threaded: registration and points can differ slightly between runs unless
``threads=1``.

Intrinsics: with known intrinsics (``intrinsics=``) they are fixed, which COLMAP needs on
flat-ish downward-looking surveys (estimated focal lengths stay at their initial guess
there). Without, they are estimated from ``camera_model``'s default initial values.

Navigation file format (``nav=FILE``): CSV, one camera per line ``name,x,y,z``: the image
file name or stem, then the camera centre in metres in a right-handed Cartesian frame (e.g.
east, north, up, or north, east, down; *not* east, north, depth, which is left-handed). An
optional first header line and ``#`` comment lines are skipped; extra columns are ignored.
"""

from __future__ import annotations

import contextlib
import csv
import json
import logging
import math
import os
import re
import shutil
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from seacolour.errors import SeacolourError
from seacolour.layout import SFM_DIR, SFM_JSON
from seacolour.progress import Progress
from seacolour.sfm import meshing
from seacolour.sfm.model import Camera, read_model
from seacolour.survey.contract import discover_survey
from seacolour.survey.images import image_stem
from seacolour.survey.io import (
    ImageOptions,
    SurveyError,
    image_size,
    read_image,
    write_bytes_atomic,
)

log = logging.getLogger(__name__)

StageProgress = Callable[[str, int, int], None]
MATCHERS = ("auto", "sequential", "exhaustive", "spatial")
#: ``matcher="auto"`` matches exhaustively up to this many images (see the module docstring).
AUTO_EXHAUSTIVE_MAX = 200
#: New image pairs the retry of unregistered images may match (those of 200 images).
RETRY_MAX_PAIRS = AUTO_EXHAUSTIVE_MAX * (AUTO_EXHAUSTIVE_MAX - 1) // 2
# COLMAP's two-view configurations that carry verified inlier matches.
_VERIFIED = (2, 3, 4, 5, 6, 8)  # calibrated, uncalibrated, planar, panoramic, both, multiple
MODEL_FILES = tuple(f"{name}.{ext}" for name in ("cameras", "images", "points3D", "rigs",
                                                   "frames") for ext in ("txt", "bin"))
# Left/right tokens of stereo image names, e.g. ACFR's ..._LC16.png / ..._RM16.png.
STEREO_TOKENS = (("LC", "RM"), ("left", "right"), ("Left", "Right"), ("LEFT", "RIGHT"),
                 ("L", "R"), ("l", "r"))


@dataclass(frozen=True)
class BaselineScale:
    """Metric scale from known distances between camera centres.

    Parameters
    ----------
    metres : float
        The distance (e.g. a stereo rig's baseline).
    pairs : tuple of (str, str), optional
        Image names (or stems) of camera pairs that far apart. By default stereo pairs are
        found by name: stems that differ only in a left/right token (``LC``/``RM``,
        ``left``/``right``, ``L``/``R``, ...) not glued to other letters, e.g.
        ``dive3_L_0001``/``dive3_R_0001`` or ``PR_..._LC16``/``PR_..._RM16``. The median ratio
        over the pairs is used.
    """

    metres: float
    pairs: tuple[tuple[str, str], ...] | None = None


@dataclass(frozen=True)
class NavScale:
    """Metric scale and frame from a navigation CSV of camera positions (see the module)."""

    path: Path


ScaleFrom = BaselineScale | NavScale


def parse_scale_from(text: str) -> ScaleFrom:
    """Parse the CLI's ``--scale-from``: ``baseline=M``, ``baseline=M:A,B`` or ``nav=FILE``.

    Raises
    ------
    ValueError
        For anything else (the message shows the accepted forms).
    """
    forms = "baseline=METRES, baseline=METRES:IMAGE_A,IMAGE_B or nav=FILE"
    key, sep, value = str(text).partition("=")
    if not sep or not value:
        raise SeacolourError(f"scale_from must be {forms}, got {text!r}")
    key = key.strip().lower()
    if key == "nav":
        return NavScale(Path(value))
    if key == "baseline":
        metres, _, names = value.partition(":")
        try:
            distance = float(metres)
        except ValueError:
            raise SeacolourError(f"scale_from baseline must be a distance in metres, got {text!r}"
                                 ) from None
        if not math.isfinite(distance) or distance <= 0:
            raise SeacolourError(f"scale_from baseline must be positive, got {text!r}")
        if not names:
            return BaselineScale(distance)
        parts = [p.strip() for p in names.split(",")]
        if len(parts) != 2 or not all(parts):
            raise SeacolourError(f"scale_from baseline pair must be IMAGE_A,IMAGE_B, got {text!r}")
        return BaselineScale(distance, ((parts[0], parts[1]),))
    raise SeacolourError(f"scale_from must be {forms}, got {text!r}")


def read_nav(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a navigation CSV (``name,x,y,z`` in metres): stem -> ``(3,)`` position.

    Raises
    ------
    SurveyError
        Unreadable file, a malformed line (named by number), or duplicate names.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise SurveyError(f"{path}: cannot read navigation file ({exc.strerror or exc})"
                          ) from None
    out: dict[str, np.ndarray] = {}
    for number, row in enumerate(csv.reader(text.splitlines()), start=1):
        if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
            continue
        try:
            if len(row) < 4:
                raise ValueError
            xyz = np.array([float(v) for v in row[1:4]])
        except ValueError:
            if number == 1 or not out and all(not _is_number(v) for v in row[1:4]):
                continue  # a header line
            raise SurveyError(f"{path}: line {number}: expected name,x,y,z (metres), got "
                              f"{','.join(row)!r}") from None
        if not np.isfinite(xyz).all():
            raise SurveyError(f"{path}: line {number}: position is not finite")
        stem = image_stem(row[0].strip())
        if stem in out:
            raise SurveyError(f"{path}: line {number}: duplicate image {row[0].strip()!r}")
        out[stem] = xyz
    if not out:
        raise SurveyError(f"{path}: no camera positions (expected lines name,x,y,z)")
    return out


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def similarity_transform(src: np.ndarray, dst: np.ndarray, *, allow_reflection: bool = False
                         ) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity ``dst ≈ s R src + t`` (Umeyama 1991).

    Parameters
    ----------
    src, dst : numpy.ndarray
        ``(N, 3)`` corresponding points, N >= 3 and not collinear.
    allow_reflection : bool
        Let ``R`` be an improper rotation (det -1).

    Returns
    -------
    s : float
    R : numpy.ndarray
        ``(3, 3)``.
    t : numpy.ndarray
        ``(3,)``.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise SeacolourError(f"src and dst must both be (N >= 3, 3), got {src.shape} and "
                             f"{dst.shape}")
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_s, dst - mu_d
    var = (a ** 2).sum() / len(a)
    u, d, vt = np.linalg.svd(b.T @ a / len(a))
    if var <= 0 or d[1] <= 1e-12 * max(d[0], 1e-300):
        raise SeacolourError("src points are coincident or collinear: no unique similarity")
    sign = np.ones(3)
    if not allow_reflection and np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2] = -1
    rotation = u @ np.diag(sign) @ vt
    scale = float((d * sign).sum() / var)
    return scale, rotation, mu_d - scale * rotation @ mu_s


def stereo_pairs(names: Sequence[str]) -> list[tuple[str, str]]:
    """Left/right image pairs among ``names`` by their stems (see :class:`BaselineScale`)."""
    by_stem = {image_stem(n): n for n in names}
    pairs = []
    for stem, name in sorted(by_stem.items()):
        for left, right in STEREO_TOKENS:
            pattern = re.compile(rf"(?<![A-Za-z]){left}(?![A-Za-z])")
            for match in pattern.finditer(stem):
                other = stem[:match.start()] + right + stem[match.end():]
                if other in by_stem:
                    pairs.append((name, by_stem[other]))
            if any(p[0] == name for p in pairs):
                break
    return pairs


@dataclass(frozen=True)
class SfmResult:
    """What :func:`run_sfm` produced.

    Attributes
    ----------
    model : Path
        ``SURVEY/sfm`` (COLMAP text model).
    mesh : Path or None
        The mesh written from the sparse points (``SURVEY/mesh.ply``), if asked for.
    registered : list of str
        Image names in the model.
    unregistered : list of str
        Survey images the model does not contain.
    n_points : int
        Sparse 3D points.
    camera : Camera
        The (fixed or refined) camera.
    units_metric : bool
        The model is in metres (``scale_from`` given); otherwise model units.
    scale : float or None
        Metres per unit of the raw reconstruction (``scale_from`` given).
    alignment_rms : float or None
        RMS distance (m) between the aligned and the navigation camera centres (``nav``).
    n_models : int
        Disconnected models COLMAP found (only the largest is kept).
    database : Path
        COLMAP's feature database, kept for inspection under ``SURVEY/seacolour/sfm``.
    reasons : dict of str to str
        Why each unregistered image is not in the model (:func:`unregistered_reasons`).
    matcher : str
        The matcher used (``"auto"`` resolved).
    geometry : SurveyGeometry or None
        The downward/oblique decision of ``mesh="auto"``.
    """

    model: Path
    mesh: Path | None
    registered: list[str]
    unregistered: list[str]
    n_points: int
    camera: Camera
    units_metric: bool
    scale: float | None
    alignment_rms: float | None
    n_models: int
    database: Path
    reasons: dict[str, str] = field(default_factory=dict)
    matcher: str = "sequential"
    geometry: object | None = None


def feature_image(image: np.ndarray, clahe_clip: float = 2.0) -> np.ndarray:
    """8-bit grey image for feature extraction from a linear RGB survey image.

    Underwater images are dark, colour-cast and unevenly lit; SIFT's contrast threshold is
    absolute, so each channel is divided by its mean (grey world), the channels averaged,
    the 0.5-99.5 percentiles stretched to 0-255, and local contrast equalised (CLAHE,
    ``clahe_clip``; 0 to skip). Geometry is untouched: the pixel grid is the stored one.
    """
    import cv2

    image = np.asarray(image, dtype=np.float32)
    means = image.reshape(-1, 3).mean(axis=0)
    grey = (image / np.maximum(means, 1e-6)).mean(axis=2)
    lo, hi = np.percentile(grey, [0.5, 99.5])
    grey = np.clip((grey - lo) / max(hi - lo, 1e-6), 0.0, 1.0)
    out = (grey * 255.0 + 0.5).astype(np.uint8)
    if clahe_clip > 0:
        out = cv2.createCLAHE(clipLimit=float(clahe_clip), tileGridSize=(8, 8)).apply(out)
    return out


def write_feature_images(survey, folder: Path, *, options: ImageOptions | None = None,
                         threads: int = -1, progress: Progress | None = None) -> Path:
    """Write :func:`feature_image` of every survey image to ``folder`` under the same name."""
    from concurrent.futures import ThreadPoolExecutor

    import cv2


    folder.mkdir(parents=True, exist_ok=True)

    def one(item) -> None:
        grey = feature_image(read_image(item.image, options))
        suffix = item.image.suffix.lower()
        params = [cv2.IMWRITE_JPEG_QUALITY, 95] if suffix in (".jpg", ".jpeg") else []
        ok, buf = cv2.imencode(suffix if suffix != ".tiff" else ".tif", grey, params)
        if not ok:
            raise SurveyError(f"{item.image}: cannot encode its feature image")
        (folder / item.image.name).write_bytes(buf.tobytes())

    workers = (os.cpu_count() or 1) if threads < 1 else threads
    with ThreadPoolExecutor(max_workers=workers) as pool:
        for done, _ in enumerate(pool.map(one, survey.items), start=1):
            if progress is not None:
                progress(done, len(survey.items))
    return folder


@contextlib.contextmanager
def _quiet_colmap() -> Iterator[None]:
    """Silence COLMAP's glog INFO/WARNING lines (the library never prints)."""
    import pycolmap

    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 2
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


def _intrinsics(intrinsics, camera_model: str, size: tuple[int, int]) -> Camera | None:
    if intrinsics is None:
        return None
    width, height = size
    if isinstance(intrinsics, Camera):
        camera = intrinsics
    elif isinstance(intrinsics, (str, os.PathLike)):
        camera = read_model(intrinsics)[0].camera
    else:
        try:
            params = tuple(float(p) for p in intrinsics)
        except (TypeError, ValueError):
            raise SeacolourError("intrinsics must be a Camera, a COLMAP model folder or the "
                                 f"parameters of {camera_model}, got {intrinsics!r}") from None
        camera = Camera(camera_model, width, height, params)
    if (camera.width, camera.height) != (width, height):
        raise SeacolourError(f"intrinsics are for {camera.width}x{camera.height} images but the "
                             f"survey images are {width}x{height}")
    expected = _n_params(camera.model)
    if expected != len(camera.params):
        raise SeacolourError(f"intrinsics: camera model {camera.model} takes {expected} "
                             f"parameters, got {len(camera.params)}")
    _check_intrinsic_values(camera)
    return camera


def _check_intrinsic_values(camera: Camera) -> None:
    """Finite parameters and positive focal lengths, before COLMAP spends any time on them."""
    import pycolmap

    if not all(math.isfinite(p) for p in camera.params):
        raise SeacolourError(f"intrinsics: parameters of {camera.model} must be finite, got "
                             f"{list(camera.params)}")
    probe = pycolmap.Camera.create_from_model_name(1, camera.model, 1.0, 2, 2)
    focal = [camera.params[i] for i in probe.focal_length_idxs()]
    if not all(f > 0 for f in focal):
        raise SeacolourError(f"intrinsics: focal length of {camera.model} must be positive, got "
                             f"{', '.join(f'{f:g}' for f in focal)}")


def _n_params(model: str) -> int:
    """Number of parameters of a COLMAP camera model; ValueError if it is not one."""
    import pycolmap

    try:
        return len(pycolmap.Camera.create_from_model_name(1, str(model), 1.0, 2, 2).params)
    except Exception:
        raise SeacolourError(f"unsupported camera model {model!r} (not a COLMAP camera model)"
                             ) from None


def _survey_images(survey) -> tuple[list[str], tuple[int, int]]:
    names = [item.image.name for item in survey.items]
    sizes: dict[tuple[int, int], str] = {}
    for item in survey.items:
        size = image_size(item.image)
        if size is None:
            h, w = read_image(item.image).shape[:2]
            size = (w, h)
        sizes.setdefault(size, item.image.name)
    if len(sizes) > 1:
        listed = ", ".join(f"{w}x{h} ({n})" for (w, h), n in sizes.items())
        raise SurveyError(f"{survey.images_dir}: images differ in size ({listed}); one "
                          "camera per survey is supported")
    return names, next(iter(sizes))


def _pairs_file(path: Path, pairs: list[tuple[str, str]]) -> Path:
    path.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    return path


def _neighbour_pairs(names: list[str], positions: np.ndarray, k: int,
                     skip: set[tuple[str, str]] = frozenset()) -> list[tuple[str, str]]:
    from scipy.spatial import cKDTree

    if len(names) < 2:
        return []
    k = min(k + 1, len(names))
    _, idx = cKDTree(positions).query(positions, k=k)
    out = set()
    for i, row in enumerate(idx):
        for j in row[1:]:
            pair = tuple(sorted((names[i], names[j])))
            if pair not in skip:
                out.add(pair)
    return sorted(out)


def _matched_pairs(database: Path) -> set[tuple[str, str]]:
    """Image pairs already matched (raw matches or a two-view geometry in the database)."""
    import pycolmap

    with contextlib.closing(pycolmap.Database.open(str(database))) as db:
        names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, _ = db.read_two_view_geometry_num_inliers()
        matched, _ = db.read_all_matches()
    pairs = set()
    for pair_id in list(pair_ids) + list(matched):
        a, b = pycolmap.pair_id_to_image_pair(pair_id)
        pairs.add(tuple(sorted((names[a], names[b]))))
    return pairs


def _inlier_counts(database: Path) -> dict[tuple[str, str], int]:
    """Verified inlier matches per image pair (both orders) from COLMAP's database."""
    import pycolmap

    with contextlib.closing(pycolmap.Database.open(str(database))) as db:
        names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, geometries = db.read_two_view_geometries()
    out: dict[tuple[str, str], int] = {}
    for pair_id, geometry in zip(pair_ids, geometries, strict=True):
        if int(geometry.config) not in _VERIFIED:
            continue
        a, b = pycolmap.pair_id_to_image_pair(pair_id)
        out[names[a], names[b]] = out[names[b], names[a]] = len(geometry.inlier_matches)
    return out


def unregistered_reasons(names: Sequence[str], registered: Sequence[str],
                         inliers: dict[tuple[str, str], int],
                         submodels: Sequence[Sequence[str]] = (), min_matches: int = 15
                         ) -> dict[str, str]:
    """Why each image of ``names`` not in ``registered`` is not: one phrase per image.

    Parameters
    ----------
    names : sequence of str
        All survey images.
    registered : sequence of str
        The images of the kept model.
    inliers : dict of (str, str) to int
        Verified inlier matches per image pair, both orders (from COLMAP's database).
    submodels : sequence of sequences of str
        The images of the other models COLMAP built (not kept).
    min_matches : int
        Inlier matches a pair needs for COLMAP's mapper to use it (its ``min_num_matches``).

    Returns
    -------
    dict of str to str
        ``"in a separate sub-model of K images"``, ``"no verified matches"``, ``"verified
        matches only with unregistered images (...)"``, ``"too few inlier matches with
        registered images (N)"`` (N: the most with one registered image) or ``"pose not
        found (N inlier matches with a registered image)"``.
    """
    reg = set(registered)
    best_reg: dict[str, int] = {}
    best_any: dict[str, int] = {}
    for (a, b), n in inliers.items():
        best_any[a] = max(best_any.get(a, 0), n)
        if b in reg:
            best_reg[a] = max(best_reg.get(a, 0), n)
    model_of = {n: len(m) for m in submodels for n in m}
    out = {}
    for name in names:
        if name in reg:
            continue
        if name in model_of:
            out[name] = f"in a separate sub-model of {model_of[name]} images"
        elif best_any.get(name, 0) == 0:
            out[name] = "no verified matches"
        elif best_reg.get(name, 0) == 0:
            out[name] = (f"verified matches only with unregistered images (at most "
                         f"{best_any[name]} inliers)")
        elif best_reg[name] < min_matches:
            out[name] = f"too few inlier matches with registered images ({best_reg[name]})"
        else:
            out[name] = f"pose not found ({best_reg[name]} inlier matches with a registered image)"
    return out


def _retry_pairs(missing: Sequence[str], names: Sequence[str],
                 skip: set[tuple[str, str]], budget: int = RETRY_MAX_PAIRS
                 ) -> list[tuple[str, str]]:
    """Pairs of each missing image with every other image not yet matched, within budget.

    Over budget, each missing image is paired with an evenly spaced subset of the others.
    """
    if not missing:
        return []
    per_image = max(1, budget // len(missing))
    out = set()
    for name in missing:
        others = [n for n in names if n != name and tuple(sorted((name, n))) not in skip]
        if len(others) > per_image:
            others = [others[i] for i in np.linspace(0, len(others) - 1, per_image).astype(int)]
        out.update(tuple(sorted((name, n))) for n in others)
    return sorted(out)


def _largest(recs: dict) -> tuple[object | None, int]:
    if not recs:
        return None, 0
    best = max(recs.values(), key=lambda r: r.num_reg_images())
    return best, len(recs)


def _centres(rec) -> dict[str, np.ndarray]:
    return {rec.image(i).name: np.asarray(rec.image(i).projection_center())
            for i in rec.reg_image_ids()}


def run_sfm(survey_root: str | os.PathLike, *, matcher: str = "auto",
            camera_model: str = "SIMPLE_RADIAL",
            intrinsics: Camera | Sequence[float] | str | os.PathLike | None = None,
            refine_intrinsics: bool | None = None, scale_from: ScaleFrom | str | None = None,
            overlap: int = 10, loop_closure: bool = True,
            vocab_tree: str | os.PathLike | None = None, max_features: int = 4096,
            max_image_size: int = 2000, first_octave: int | None = None,
            mesh: str | None = "auto", min_registered: float = 0.5, retry: bool = True,
            options: ImageOptions | None = None, threads: int = -1, seed: int = 0,
            overwrite: bool = False, progress: StageProgress | None = None) -> SfmResult:
    """Reconstruct a survey's cameras and sparse points with COLMAP; write ``SURVEY/sfm``.

    Parameters
    ----------
    survey_root : path-like
        The survey folder; its ``images/`` are used (one camera, same size).
    matcher : {"auto", "sequential", "exhaustive", "spatial"}
        See the module docstring; ``"auto"``: exhaustive up to :data:`AUTO_EXHAUSTIVE_MAX`
        images, else sequential.
    camera_model : str
        COLMAP camera model to estimate (or of ``intrinsics`` given as numbers).
    intrinsics : Camera, sequence of float, or path, optional
        Known intrinsics: a Camera, the parameters of ``camera_model`` in COLMAP's order, or
        a COLMAP model folder whose first camera is used.
    refine_intrinsics : bool, optional
        Let bundle adjustment refine the intrinsics; default: only when none were given.
    scale_from : BaselineScale, NavScale or str, optional
        Metric scale (a string is parsed by :func:`parse_scale_from`).
    overlap : int
        Sequential neighbours per image, also the neighbours for spatial matching and
        for loop closure by proximity.
    loop_closure : bool
        Sequential matcher: match spatial neighbours of a first model and rebuild it.
    vocab_tree : path-like, optional
        A COLMAP vocabulary tree file for COLMAP's own loop detection (sequential).
    max_features, max_image_size, first_octave : int
        SIFT settings; ``first_octave`` defaults to -1 (upsampled, more features) for
        images under 600 px wide and 0 above.
    mesh : {"auto", "heightfield", "poisson"} or None
        Also write ``SURVEY/mesh.ply`` from the sparse points; ``"auto"``: a heightfield for a
        downward survey, no mesh for an oblique one (its range maps then come from the points,
        see :func:`seacolour.sfm.meshing.survey_geometry`).
    min_registered : float
        Fail if fewer than this fraction of the images register.
    retry : bool
        Match the images left out with all others and continue the mapping (see the module
        docstring).
    options : ImageOptions, optional
        How to read the survey images (bit depth, Bayer pattern, sRGB).
    threads : int
        CPU threads (-1: all).
    seed : int
        COLMAP's random seed.
    overwrite : bool
        Replace an existing ``SURVEY/sfm`` model and mesh.
    progress : callable, optional
        ``progress(stage, done, total)``; stages ``images``, ``features``, ``matching``,
        ``mapping``, ``loop closure``, ``retry``, ``write``.

    Returns
    -------
    SfmResult

    Raises
    ------
    SurveyError
        Too few registered images (named), unreadable navigation file, image sizes differ.
    ValueError
        Bad arguments, or an existing model/mesh without ``overwrite``.
    """
    import pycolmap


    survey = discover_survey(survey_root)
    if matcher not in MATCHERS:
        raise SeacolourError(f"matcher must be one of {', '.join(MATCHERS[1:])}, got {matcher!r} "
                             f"(or auto, the default: exhaustive up to {AUTO_EXHAUSTIVE_MAX} "
                             "images, else sequential)")
    if isinstance(scale_from, str):
        scale_from = parse_scale_from(scale_from)
    if scale_from is not None and not isinstance(scale_from, (BaselineScale, NavScale)):
        raise SeacolourError(f"scale_from must be a BaselineScale, NavScale or string, got "
                             f"{scale_from!r}")
    if matcher == "spatial" and not isinstance(scale_from, NavScale):
        raise SeacolourError("matcher 'spatial' needs camera positions: pass scale_from "
                             "nav=FILE")
    for name, value, low in (("overlap", overlap, 1), ("max_features", max_features, 16),
                             ("max_image_size", max_image_size, 64)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise SeacolourError(f"{name} must be an integer >= {low}, got {value!r}")
    if not 0 <= float(min_registered) <= 1:
        raise SeacolourError(f"min_registered must be in [0, 1], got {min_registered!r}")
    if mesh is not None and mesh != "auto" and mesh not in meshing.MESH_METHODS:
        raise SeacolourError(f"mesh must be one of {', '.join(meshing.MESH_METHODS)} or None, "
                             f"got {mesh!r} "
                             "(or auto, the default: a heightfield for a downward survey)")
    if vocab_tree is not None and not Path(vocab_tree).is_file():
        # COLMAP aborts the whole process (not an exception) on a missing vocabulary tree.
        raise SeacolourError(f"{vocab_tree}: no such vocabulary tree file")
    sfm_dir = survey.sfm_dir
    mesh_path = survey.mesh_path
    if not overwrite:
        for path in [sfm_dir / f for f in MODEL_FILES] + ([mesh_path] if mesh else []):
            if path.exists():
                raise SeacolourError(f"{path} exists; pass overwrite=True (--overwrite) to "
                                     "replace it")
    names, size = _survey_images(survey)
    if len(names) < 2:
        raise SurveyError(f"{survey.images_dir}: SfM needs at least 2 images, got {len(names)}")
    if matcher == "auto":
        matcher = "exhaustive" if len(names) <= AUTO_EXHAUSTIVE_MAX else "sequential"
        log.info("matcher auto: %s for %d images (exhaustive up to %d: %d pairs)", matcher,
                 len(names), AUTO_EXHAUSTIVE_MAX, len(names) * (len(names) - 1) // 2)
    known = _intrinsics(intrinsics, camera_model, size)
    if known is None:
        _n_params(camera_model)
    refine = known is None if refine_intrinsics is None else bool(refine_intrinsics)
    nav = read_nav(scale_from.path) if isinstance(scale_from, NavScale) else None
    if isinstance(scale_from, BaselineScale):  # check the pairs before the long work
        stems = {image_stem(n) for n in names}
        pairs = scale_from.pairs if scale_from.pairs is not None else stereo_pairs(names)
        unknown = [n for pair in pairs for n in pair if image_stem(n) not in stems]
        if not pairs or unknown:
            raise SeacolourError(f"scale_from baseline: image {unknown[0]!r} is not in the survey"
                                 if unknown else "scale_from baseline: no stereo pairs among the "
                                 "images (expected names differing only in a left/right token "
                                 "such as _L_/_R_, left/right or LC/RM); name the pair: "
                                 "baseline=M:A,B")

    def report(stage: str, done: int, total: int) -> None:
        if progress is not None:
            progress(stage, done, total)

    work = survey.work_dir / SFM_DIR  # the reconstruction's scratch, beside the outputs
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    database = work / "database.db"
    images = str(write_feature_images(survey, work / "feature_images", options=options,
                                      threads=threads,
                                      progress=lambda d, t: report("images", d, t)))
    device = pycolmap.Device.cpu
    with _quiet_colmap():
        pycolmap.set_random_seed(int(seed))
        # -- features, in chunks for progress; later chunks reuse the first chunk's camera
        reader = pycolmap.ImageReaderOptions()
        if known is not None:
            reader.camera_model = known.model
            reader.camera_params = ",".join(repr(float(p)) for p in known.params)
        else:
            reader.camera_model = camera_model
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.num_threads = threads
        extraction.max_image_size = max_image_size
        extraction.sift.max_num_features = max_features
        extraction.sift.first_octave = (first_octave if first_octave is not None
                                        else -1 if max(size) < 600 else 0)
        chunk = max(8, len(names) // 20)
        for start in range(0, len(names), chunk):
            pycolmap.extract_features(database, images, image_names=names[start:start + chunk],
                                      camera_mode=pycolmap.CameraMode.SINGLE,
                                      reader_options=reader, extraction_options=extraction,
                                      device=device)
            reader.existing_camera_id = 1
            report("features", min(start + chunk, len(names)), len(names))
        # -- matching
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = threads
        report("matching", 0, 1)
        if matcher == "sequential":
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = overlap
            pairing.quadratic_overlap = True
            if vocab_tree is not None:
                pairing.loop_detection = True
                pairing.vocab_tree_path = str(vocab_tree)
            pycolmap.match_sequential(database, matching_options=matching,
                                      pairing_options=pairing, device=device)
        elif matcher == "exhaustive":
            pycolmap.match_exhaustive(database, matching_options=matching, device=device)
        else:
            with_nav = [n for n in names if image_stem(n) in nav]
            if len(with_nav) < 2:
                raise SurveyError(f"{scale_from.path}: positions for {len(with_nav)} of "
                                  f"{len(names)} images; spatial matching needs them")
            pairs = _neighbour_pairs(with_nav, np.stack([nav[image_stem(n)]
                                                         for n in with_nav]), overlap)
            imported = pycolmap.ImportedPairingOptions()
            imported.match_list_path = _pairs_file(work / "pairs.txt", pairs)
            pycolmap.match_image_pairs(database, matching_options=matching,
                                       pairing_options=imported, device=device)
        report("matching", 1, 1)
        # -- mapping
        options = pycolmap.IncrementalPipelineOptions()
        options.num_threads = threads
        options.random_seed = int(seed)
        options.ba_refine_focal_length = refine
        options.ba_refine_principal_point = False
        options.ba_refine_extra_params = refine

        def mapping(stage: str, start: object | None = None) -> tuple[object | None, list]:
            out = work / stage.replace(" ", "_")
            out.mkdir()
            count = [0]

            def next_image() -> None:
                count[0] += 1
                report(stage, min(count[0], len(names)), len(names))

            extra = {}
            if start is not None:  # continue from this model
                (out / "input").mkdir()
                start.write(str(out / "input"))
                extra["input_path"] = str(out / "input")
                (out / "models").mkdir()
            recs = pycolmap.incremental_mapping(database, images, out / "models" if extra
                                                else out, options,
                                                next_image_callback=next_image, **extra)
            rec, _ = _largest(recs)
            report(stage, len(names), len(names))
            return rec, [r for r in recs.values() if r is not rec]

        rec, others = mapping("mapping")
        if rec is not None and matcher == "sequential" and loop_closure:
            centres = _centres(rec)
            reg = sorted(centres)
            pairs = _neighbour_pairs(reg, np.stack([centres[n] for n in reg]), overlap,
                                     skip=_matched_pairs(database))
            if pairs:
                imported = pycolmap.ImportedPairingOptions()
                imported.match_list_path = _pairs_file(work / "loop_pairs.txt", pairs)
                pycolmap.match_image_pairs(database, matching_options=matching,
                                           pairing_options=imported, device=device)
                again, others_again = mapping("loop closure")
                if again is not None and again.num_reg_images() >= rec.num_reg_images():
                    rec, others = again, others_again
        if rec is not None and retry and rec.num_reg_images() < len(names):
            done = {rec.image(i).name for i in rec.reg_image_ids()}
            missing = [n for n in names if n not in done]
            pairs = _retry_pairs(missing, names, _matched_pairs(database))
            if pairs:
                imported = pycolmap.ImportedPairingOptions()
                imported.match_list_path = _pairs_file(work / "retry_pairs.txt", pairs)
                pycolmap.match_image_pairs(database, matching_options=matching,
                                           pairing_options=imported, device=device)
            before = rec.num_reg_images()
            again, others_again = mapping("retry", start=rec)
            if again is not None and again.num_reg_images() > before:
                log.info("retry of %d unregistered images (%d new pairs): %d registered",
                         len(missing), len(pairs), again.num_reg_images() - before)
                rec, others = again, others_again
    registered = [] if rec is None else sorted(rec.image(i).name for i in rec.reg_image_ids())
    unregistered = [n for n in names if n not in set(registered)]
    n_models = 0 if rec is None else 1 + len(others)
    reasons = unregistered_reasons(
        names, registered, _inlier_counts(database),
        [[r.image(i).name for i in r.reg_image_ids()] for r in others],
        min_matches=options.min_num_matches) if unregistered else {}
    if unregistered:
        log.warning("%d of %d images registered; not registered: %s", len(registered),
                    len(names), "; ".join(f"{n} ({reasons[n]})" for n in unregistered))
    if len(registered) < max(2, math.ceil(float(min_registered) * len(names))):
        listed = ", ".join(unregistered[:10]) + (f" and {len(unregistered) - 10} more"
                                                 if len(unregistered) > 10 else "")
        hint = "check overlap and texture" + (", pass known intrinsics" if known is None
                                              else "") + (", or try matcher 'exhaustive'"
                                                          if matcher != "exhaustive" else "")
        raise SurveyError(f"{survey.images_dir}: only {len(registered)} of {len(names)} images "
                          f"registered (need {100 * float(min_registered):.0f}%); not "
                          f"registered: {listed}; {hint}")
    # -- scale
    scale, rms, metric = None, None, False
    if isinstance(scale_from, BaselineScale):
        scale = _baseline_scale(rec, scale_from)
        rec.transform(pycolmap.Sim3d(scale, pycolmap.Rotation3d(np.eye(3)), np.zeros(3)))
        metric = True
    elif nav is not None:
        scale, rotation, translation, rms = _nav_alignment(rec, nav, scale_from.path)
        rec.transform(pycolmap.Sim3d(scale, pycolmap.Rotation3d(rotation), translation))
        metric = True
    # -- write
    report("write", 0, 2 if mesh else 1)
    sfm_dir.mkdir(parents=True, exist_ok=True)
    for name in MODEL_FILES + (SFM_JSON,):
        (sfm_dir / name).unlink(missing_ok=True)
    rec.write_text(str(sfm_dir))
    cam = rec.camera(next(iter(rec.cameras)))
    camera = Camera(cam.model.name, int(cam.width), int(cam.height),
                    tuple(float(p) for p in cam.params))
    geometry = None
    if mesh == "auto":
        geometry = meshing.model_geometry(sfm_dir)
        log.info("%s", geometry.message)
        mesh = geometry.method if geometry.method in meshing.MESH_METHODS else None
        if mesh is None and mesh_path.exists():  # in the frame of the model just replaced
            mesh_path.unlink()
            log.info("removed %s (made for the replaced model)", mesh_path)
    meta = {"units": "metres" if metric else "model",
            "scale_from": None if scale_from is None else _describe(scale_from),
            "scale": scale, "alignment_rms_m": rms, "matcher": matcher,
            "registered": len(registered), "images": len(names),
            "unregistered": [{"name": n, "reason": reasons[n]} for n in unregistered],
            "models": n_models,
            "geometry": None if geometry is None else geometry.to_dict(),
            "camera": {"model": camera.model, "params": list(camera.params),
                       "fixed": not refine},
            "pycolmap": pycolmap.__version__}
    write_bytes_atomic(sfm_dir / SFM_JSON, (json.dumps(meta, indent=2) + "\n").encode())
    written_mesh = None
    if mesh:
        written_mesh = meshing.build_mesh(survey.root, sfm=sfm_dir, method=mesh,
                                          out=mesh_path, overwrite=True).path
        report("write", 2, 2)
    else:
        report("write", 1, 1)
    return SfmResult(sfm_dir, written_mesh, registered, unregistered, rec.num_points3D(),
                     camera, metric, scale, rms, n_models, database, reasons, matcher,
                     geometry)


def _describe(scale_from: ScaleFrom) -> str:
    if isinstance(scale_from, NavScale):
        return f"nav={scale_from.path}"
    pairs = "" if scale_from.pairs is None else ":" + ";".join(",".join(p)
                                                              for p in scale_from.pairs)
    return f"baseline={scale_from.metres}{pairs}"


def _baseline_scale(rec, spec: BaselineScale) -> float:
    centres = {image_stem(n): c for n, c in _centres(rec).items()}
    pairs = spec.pairs if spec.pairs is not None else stereo_pairs(sorted(centres))
    if not pairs:
        raise SeacolourError("scale_from baseline: no stereo pairs among the registered images "
                          "(expected names differing only in a left/right token such as "
                          "_L_/_R_, left/right or LC/RM); name the pair: baseline=M:A,B")
    ratios = []
    for a, b in pairs:
        ca, cb = centres.get(image_stem(a)), centres.get(image_stem(b))
        if ca is None or cb is None:
            missing = a if ca is None else b
            raise SeacolourError(f"scale_from baseline: image {missing!r} is not registered")
        distance = float(np.linalg.norm(ca - cb))
        if distance <= 0:
            raise SeacolourError(f"scale_from baseline: {a} and {b} have the same centre")
        ratios.append(spec.metres / distance)
    return float(np.median(ratios))


def _nav_alignment(rec, nav: dict[str, np.ndarray], path: Path
                   ) -> tuple[float, np.ndarray, np.ndarray, float]:
    centres = _centres(rec)
    common = [n for n in sorted(centres) if image_stem(n) in nav]
    if len(common) < 3:
        raise SurveyError(f"{path}: positions for {len(common)} registered images; need at "
                          "least 3 (names must match the image names or stems)")
    src = np.stack([centres[n] for n in common])
    dst = np.stack([nav[image_stem(n)] for n in common])
    try:
        s, r, t = similarity_transform(src, dst)
    except ValueError as exc:
        raise SurveyError(f"{path}: {exc} (collinear camera track?)") from None
    residual = np.linalg.norm(dst - (s * src @ r.T + t), axis=1)
    # one robust pass: refit without gross outliers (bad fixes)
    keep = residual <= max(3 * np.median(residual), 1e-9)
    if 3 <= keep.sum() < len(keep):
        s, r, t = similarity_transform(src[keep], dst[keep])
        residual = np.linalg.norm(dst - (s * src @ r.T + t), axis=1)
    rms = float(np.sqrt(np.mean(residual[keep] ** 2)))
    s2, r2, t2 = similarity_transform(src, dst, allow_reflection=True)
    mirrored = float(np.sqrt(np.mean(np.linalg.norm(dst - (s2 * src @ r2.T + t2),
                                                    axis=1) ** 2)))
    if np.linalg.det(r2) < 0 and mirrored < 0.5 * rms:
        raise SurveyError(f"{path}: positions fit the model far better mirrored (RMS "
                          f"{mirrored:.3g} m vs {rms:.3g} m): the frame looks left-handed "
                          "(e.g. east, north, depth); use up = -depth, or north, east, down")
    return s, r, t, rms
