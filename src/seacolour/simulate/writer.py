"""simulate_survey: the array core of :mod:`seacolour.simulate` written out as a survey folder."""

from __future__ import annotations

import json
import numbers
import os
import shutil
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from seacolour.errors import SeacolourError
from seacolour.geometry import RayCaster
from seacolour.guard import OutputPathError, check_not_in_use, check_output_folder
from seacolour.layout import IMAGES_DIR, MESH_NAME, RANGES_DIR, SFM_DIR, SFM_JSON, SurveyLayout
from seacolour.progress import track
from seacolour.sfm.mesh import write_ply
from seacolour.sfm.model import Camera, View, write_colmap_text
from seacolour.simulate.params import PRESETS, SimulationParams
from seacolour.simulate.render import (
    AUTO_EXPOSURE_RANGE,
    LUMINANCE,
    Frame,
    Renderer,
    beam_constants,
    read_units_per_dn,
    strobe_colours,
    strobe_geometry,
)
from seacolour.simulate.terrain import Terrain, bilinear, make_terrain, survey_terrain
from seacolour.simulate.trajectory import (
    SurveyPlan,
    camera_for_size,
    camera_poses,
    commanded_altitude,
    make_views,
    perturb_views,
    plan_survey,
)
from seacolour.survey.io import write_bytes_atomic, write_float_tiff, write_image, write_range

VISIBILITY_TOLERANCE = 0.005  # a sparse point is seen where it agrees with the range map to 0.5%
MAX_N_IMAGES = 100_000
MAX_SIDE = 8192


@dataclass(frozen=True)
class SimulationResult:
    """Where a simulated survey was written.

    Attributes
    ----------
    survey : Path
        The survey folder (``images/``, ``ranges/``, ``sfm/``, ``mesh.ply``).
    truth : Path
        The ground-truth folder beside it, ``<survey>-truth``.
    n_images : int
    params : SimulationParams
        The parameters it was simulated with.
    """

    survey: Path
    truth: Path
    n_images: int
    params: SimulationParams


def _workers() -> int:
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cpus = os.cpu_count() or 1
    return max(1, min(4, cpus))


def truth_dir(out: str | os.PathLike) -> Path:
    """The ground-truth folder of the survey folder ``out``: ``<out>-truth``."""
    return Path(str(Path(out)) + "-truth")


def _check_args(out, preset, n_images, size, seed, progress) -> tuple[Path, SimulationParams,
                                                                      tuple[int, int]]:
    if isinstance(preset, SimulationParams):
        params = preset
    elif isinstance(preset, str) and preset in PRESETS:
        params = PRESETS[preset]
    else:
        raise SeacolourError(f"preset must be one of {', '.join(PRESETS)} or a SimulationParams, "
                             f"got {preset!r}")
    if (isinstance(n_images, bool) or not isinstance(n_images, numbers.Integral)
            or not 2 <= n_images <= MAX_N_IMAGES):
        raise SeacolourError(f"n_images must be an integer from 2 to {MAX_N_IMAGES}, "
                             f"got {n_images!r}")
    try:
        width, height = size
    except (TypeError, ValueError):
        raise SeacolourError(f"size must be (width, height), got {size!r}") from None
    for side in (width, height):
        if (isinstance(side, bool) or not isinstance(side, numbers.Integral)
                or not 8 <= side <= MAX_SIDE):
            raise SeacolourError(f"size must be two integers from 8 to {MAX_SIDE} "
                                 f"(width, height), got {size!r}")
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise SeacolourError(f"seed must be a non-negative integer, got {seed!r}")
    if progress is not None and not callable(progress):
        raise SeacolourError(f"progress must be callable or None, got {progress!r}")
    if not isinstance(out, (str, os.PathLike)) or not str(out):
        raise SeacolourError(f"out must be a folder path, got {out!r}")
    return Path(out), params, (int(width), int(height))


#: Written first into the survey and the truth folder: ``overwrite`` only deletes the
#: outputs of a folder that holds it (a real survey has none).
MARKER = "simulation.json"
SURVEY_OUTPUTS = (IMAGES_DIR, RANGES_DIR, SFM_DIR, MESH_NAME, MARKER)
TRUTH_OUTPUTS = ("albedo", RANGES_DIR, "params.json", "a.tif", SFM_DIR, MESH_NAME, "snow",
                 "exposure.json", "lighting.json", MARKER)


def _check_folder(path: Path, name: str, overwrite: bool, ours: tuple[str, ...]) -> None:
    """Refuse a file, a non-empty folder unless ``overwrite``, and with ``overwrite`` a
    folder holding any of ``ours`` that is not a simulator output (no :data:`MARKER`)."""
    check_output_folder(path)  # a file there, or at a parent: one line, not "[Errno 20]"
    if not path.is_dir() or not any(path.iterdir()):
        return
    if not overwrite:
        raise SeacolourError(f"{name} {str(path)!r} is not empty; pass overwrite=True to "
                             "replace a simulated survey there")
    doomed = [entry for entry in ours if entry != MARKER
              and ((path / entry).exists() or (path / entry).is_symlink())]
    if doomed and not _simulated(path):
        raise OutputPathError(f"{path}: not a simulated survey (no {MARKER}); overwrite "
                              f"would delete its {', '.join(doomed)}: refusing (remove them "
                              "yourself or simulate into another folder)")
    if doomed:
        check_not_in_use(path)  # a job reading this survey (fit holds SURVEY/seacolour)


def _simulated(path: Path) -> bool:
    """Whether ``path`` was written by the simulator: its marker, or (folders written
    before the marker existed) the simulator's sfm/seacolour.json or truth params.json."""
    if (path / MARKER).is_file():
        return True
    try:
        units = json.loads((SurveyLayout(path).sfm / SFM_JSON).read_text())
        if isinstance(units, dict) and units.get("source") == "seacolour simulate":
            return True
    except (OSError, ValueError):
        pass
    try:
        meta = json.loads((path / "params.json").read_text())
        return isinstance(meta, dict) and {"params", "preset", "seed"} <= meta.keys()
    except (OSError, ValueError):
        return False


def _clear_outputs(path: Path, ours: tuple[str, ...]) -> None:
    """Remove our earlier outputs (stale images of a larger run would join the survey)."""
    for entry in ours:
        target = path / entry
        if target.is_dir() and not target.is_symlink():
            shutil.rmtree(target)
        elif target.exists() or target.is_symlink():
            target.unlink()
    path.mkdir(parents=True, exist_ok=True)


def _write_marker(path: Path, preset: object, seed: int, n_images: int,
                  size: tuple[int, int]) -> None:
    """Mark ``path`` as a simulator output (same arguments, same bytes: no paths, no time)."""
    record = {"written_by": "seacolour simulate", "preset": preset if isinstance(preset, str)
              else "custom", "seed": int(seed), "n_images": int(n_images),
              "size": list(size)}
    write_bytes_atomic(path / MARKER, (json.dumps(record, indent=1) + "\n").encode())


def simulate_survey(out: str | os.PathLike, *, preset: str | SimulationParams = "default",
                    n_images: int = 200, size: tuple[int, int] = (340, 256), seed: int = 0,
                    write_ranges: bool = True,
                    progress: Callable[[int, int], None] | None = None,
                    overwrite: bool = False) -> SimulationResult:
    """Simulate a downward-looking AUV survey over a boulder field, with its ground truth.

    Writes the survey folder contract to ``out`` and the ground truth to ``<out>-truth``::

        OUT/images/<stem>.png        16-bit PNG RGB: 12-bit linear counts stored MSB-aligned
                                     (count * 16), so read_image's default scaling reads them
        OUT/ranges/<stem>.tif        float32 Euclidean range, NaN = miss (if write_ranges)
        OUT/sfm/                     COLMAP text model: PINHOLE camera, poses (true unless
                                     pose_error_*), sparse surface points (true positions)
                                     with their true observations
        OUT/mesh.ply                 the terrain mesh that was rendered (albedo vertex
                                     colours), or its imperfect reconstruction (mesh_*)
        OUT/simulation.json          marks a simulator output (also in OUT-truth/): only
                                     such a folder is replaced with ``overwrite``
        OUT-truth/albedo/<stem>.tif  float32 RGB true albedo seen by each pixel, 0 on a miss
        OUT-truth/ranges/<stem>.tif  the true range maps
        OUT-truth/sfm/               the same COLMAP model with the true poses
        OUT-truth/mesh.ply           the true mesh, where OUT/mesh.ply is not it
        OUT-truth/params.json        everything needed to interpret the simulation
        OUT-truth/exposure.json      per image stem, its gain relative to the fixed gain
                                     (auto-exposure; all 1 without)
        OUT-truth/lighting.json      strobes (position, axis, colour, power ratio, beam),
                                     ambient light and its strength per image, and the
                                     marine snow particles per image
        OUT-truth/snow/<stem>.png    8-bit share of each pixel covered by marine snow
                                     (marine_snow > 0 only)
        OUT-truth/a.tif              eq7 model only: float32 (H, W, 3) true a(u, v, λ)

    ``OUT/ranges`` are cast on ``OUT/mesh.ply`` from the poses in ``OUT/sfm`` (what a
    survey's own reconstruction gives), so they are the true ranges unless ``mesh_*`` or
    ``pose_error_*`` make the reconstruction imperfect.

    In ``params.json``: ``params`` (:class:`SimulationParams` as a dict), ``preset``,
    ``seed``, ``n_images``, ``size``, ``camera`` (COLMAP model and parameters),
    ``attenuation`` (b per RGB channel, 1/m), ``exposure_gain`` (the fixed gain),
    ``strobes`` (camera-frame positions and axes), ``units`` (how image values relate to
    counts), ``terrain`` (extent, spacing, boulders, per-channel mean albedo),
    ``trajectory`` and, per image, ``images`` (true centre, altitude above the seafloor
    below the camera, transect, attitude jitter, the error of its pose in ``sfm/``). For
    the eq7 model, ``eq7`` holds ``b`` and ``c`` (per RGB channel), the formula of a, its
    map ``a_map: "a.tif"`` and the noise variance; an image is then exactly
    ``a·albedo·exp(-b·range) + c`` plus sensor noise, with a and c in the units
    :func:`seacolour.survey.read_image` returns for the PNGs (``units`` in params.json).
    The physical model is described in :mod:`seacolour.simulate.render`.

    Parameters
    ----------
    out : path-like
        The survey folder; must be empty or absent unless ``overwrite``.
    preset : str or SimulationParams
        A key of :data:`PRESETS` (``"default"``: physical strobe model; ``"eq7"``: Eq. 7
        exactly, less noise; ``"biased"``: red crusts on boulder tops; ``"field"``: unequal
        reflector strobes, sunlight, marine snow, auto-exposure and imperfect SfM), or the
        parameters themselves.
    n_images : int
        Number of images (at least 2); the surveyed area grows with it.
    size : (int, int)
        Image width and height in pixels; the focal length scales with the width, keeping
        the 1360x1024 reference camera's horizontal field of view.
    seed : int
        Seeds everything (terrain, albedo, trajectory, noise): same seed, same bytes.
    write_ranges : bool
        Also write ``OUT/ranges``, the survey's range maps (the true ones, in
        ``OUT-truth/ranges``, are always written).
    progress : callable, optional
        Called as ``progress(done, n_images)`` after each image.
    overwrite : bool
        Replace the outputs of an earlier simulation in non-empty ``out`` / ``<out>-truth``
        (only the files and folders listed above are removed), and only of a folder the
        simulator wrote (its ``simulation.json``): a real survey is never deleted.

    Returns
    -------
    SimulationResult

    Raises
    ------
    ValueError
        For a bad argument (the message names it), or a non-empty ``out`` or
        ``<out>-truth`` without ``overwrite``.
    """
    out, params, size = _check_args(out, preset, n_images, size, seed, progress)
    n_images = int(n_images)
    truth = truth_dir(out)
    _check_folder(out, "out", overwrite, SURVEY_OUTPUTS)
    _check_folder(truth, "truth folder", overwrite, TRUTH_OUTPUTS)
    made = [folder for folder in (out, truth) if not folder.exists()]
    _clear_outputs(out, SURVEY_OUTPUTS)
    _clear_outputs(truth, TRUTH_OUTPUTS)
    # Before anything else: an interrupted simulation is still ours to overwrite.
    try:
        for folder in (out, truth):
            _write_marker(folder, preset, seed, n_images, size)
    except OSError:
        for folder in made:  # the disk is full (or read-only): leave no empty folders
            if folder.is_dir() and not any(folder.iterdir()):
                folder.rmdir()
        raise

    scene = build_scene(params, n_images, size, seed)
    renderer = Renderer(params, scene.terrain, scene.camera, scene.caster)
    points, colors = sample_surface_points(scene, params.points_per_image * n_images,
                                           np.random.default_rng(scene.streams[4]))
    noise_streams = scene.streams[5].spawn(n_images)
    # The field effects draw from a stream of their own, so the other presets keep theirs.
    effect_streams, pose_stream, mesh_stream = scene.streams[6].spawn(3)
    effect_streams = effect_streams.spawn(n_images)
    shift = 16 - params.bit_depth
    survey = survey_terrain(scene.terrain, params, np.random.default_rng(mesh_stream))
    survey_caster = None if survey is scene.terrain else RayCaster(survey.vertices,
                                                                   survey.faces)
    survey_views, rotation_error, centre_error = perturb_views(
        scene.views, params, np.random.default_rng(pose_stream))
    exact_poses = params.pose_error_deg == 0 and params.pose_error_m == 0
    if exact_poses:
        survey_views = scene.views
    exact = exact_poses and survey_caster is None

    def render_and_write(k: int) -> Frame:
        view = scene.views[k]
        frame = renderer.render(view, np.random.default_rng(noise_streams[k]),
                                effect_streams[k])
        seen = None if exact or not write_ranges else renderer.range_map(
            survey_views[k], survey_caster or scene.caster)
        _write_frame(out, truth, view.stem, frame, shift, write_ranges, seen)
        return frame

    # Images render on threads: Embree holds the GIL, but the numba kernels, PNG and TIFF
    # encoding release it, so two images overlap well on two cores. Every image has its
    # own noise stream and results are consumed in order, so the output does not depend
    # on the scheduling.
    observations: list[list[tuple[int, np.ndarray]]] = [[] for _ in range(len(points))]
    per_image: list[tuple[float, float, int]] = []  # exposure, ambient strength, particles
    workers = _workers()
    pool = ThreadPoolExecutor(max_workers=workers)
    pending: deque = deque()  # a few images ahead of the one consumed: bounded memory
    try:
        for k in track(range(n_images), n_images, progress):
            while len(pending) < 2 * workers and k + len(pending) < n_images:
                pending.append(pool.submit(render_and_write, k + len(pending)))
            frame = pending.popleft().result()
            # the true poses and ranges: the observations are where the points really are
            _observe(scene.views[k], frame.ranges, points, observations, k)
            per_image.append((frame.exposure, frame.ambient, frame.n_snow))
    finally:
        pool.shutdown(wait=True, cancel_futures=True)

    keep = [p for p, obs in enumerate(observations) if len(obs) >= 2]
    tracks = [observations[p] for p in keep]
    # The simulated poses are metric: say so, as `seacolour sfm --scale-from` does.
    units = (json.dumps({"units": "metres", "source": "seacolour simulate"}, indent=2)
             + "\n").encode()
    for folder, views in ((SurveyLayout(out).sfm, survey_views),
                          (SurveyLayout(truth).sfm, scene.views)):
        write_colmap_text(folder, views, points[keep], colors[keep], tracks)
        write_bytes_atomic(folder / SFM_JSON, units)
    _write_mesh(SurveyLayout(out).mesh, survey)
    if survey is not scene.terrain:
        _write_mesh(SurveyLayout(truth).mesh, scene.terrain)
    if renderer.a_map is not None:
        write_float_tiff(truth / "a.tif", renderer.a_map)
    stems = [view.stem for view in scene.views]
    meta = _metadata(params, preset, seed, n_images, size, scene, renderer,
                     track_lengths=[len(observations[p]) for p in keep],
                     pose_errors=(rotation_error, centre_error) if not exact_poses else None,
                     survey=survey)
    write_bytes_atomic(truth / "params.json", (json.dumps(meta, indent=1) + "\n").encode())
    exposure = {stem: float(e) for stem, (e, _, _) in zip(stems, per_image, strict=True)}
    write_bytes_atomic(truth / "exposure.json", (json.dumps(exposure, indent=1) + "\n"
                                                 ).encode())
    lighting = _lighting(params, renderer, stems, per_image)
    write_bytes_atomic(truth / "lighting.json", (json.dumps(lighting, indent=1) + "\n"
                                                 ).encode())
    return SimulationResult(out, truth, n_images, params)


def _write_mesh(path: Path, terrain: Terrain) -> None:
    vertex_colors = np.round(255 * terrain.albedo_at(
        terrain.vertices[:, 0], terrain.vertices[:, 1])).astype(np.uint8)
    write_ply(path, terrain.vertices, terrain.faces, vertex_colors)


def _lighting(params: SimulationParams, renderer: Renderer, stems: list[str],
              per_image: list[tuple[float, float, int]]) -> dict:
    """``lighting.json``: the strobes as rendered, the ambient light, the auto-exposure."""
    positions, axes = strobe_geometry(params)
    colours = strobe_colours(params)
    ring, ring_w, gain, edge, edge_w, _ = beam_constants(params)
    if params.strobe_beam == "cos":
        beam = {"profile": "cos", "formula": f"cos(a) ** {params.strobe_beam_exponent}"}
    else:
        beam = {"profile": "reflector",
                "formula": ("(1 + G * exp(-(a - a_r)**2 / (2 * w_r**2))) / "
                            "(1 + exp((a - a_e) / w_e)) / P0, a the angle from the axis"),
                "a_r_deg": params.strobe_ring_deg, "w_r_deg": params.strobe_ring_width_deg,
                "G": gain, "a_e_deg": params.strobe_edge_deg,
                "w_e_deg": params.strobe_edge_width_deg,
                "P0": float(beam_constants(params)[5])}
    return {
        "frame": "camera",
        "strobes": [{"position": positions[k].tolist(), "axis": axes[k].tolist(),
                     "power": float(params.strobe_power[k]),
                     "colour": (colours[k] / params.strobe_power[k]).tolist()
                     if params.strobe_power[k] > 0 else None,
                     "output": colours[k].tolist()}
                    for k in range(len(positions))],
        "power_ratio": float(params.strobe_power[1] / params.strobe_power[0])
        if params.strobe_power[0] > 0 else None,
        "beam": beam,
        "ambient": {"E_amb": list(params.ambient),
                    "formula": ("I += exposure * E_amb * strength * albedo * max(0, n_z) "
                                "* exp(-b * range) * cos(theta)**vignetting_exponent "
                                "(read units at the fixed gain; world +z is up)"),
                    "strength": {stem: float(a) for stem, (_, a, _) in zip(
                        stems, per_image, strict=True)}},
        "auto_exposure": {"target": params.auto_exposure_target,
                          "meter": f"mean luminance {list(LUMINANCE)} at the fixed gain",
                          "range": list(AUTO_EXPOSURE_RANGE),
                          "noise_log_std": params.auto_exposure_noise,
                          "fixed_gain": renderer.gain, "gains": "exposure.json"},
        "marine_snow": {"mean_per_1360x1024": params.marine_snow,
                        "particles": {stem: int(n) for stem, (_, _, n) in zip(
                            stems, per_image, strict=True)},
                        "masks": "snow/<stem>.png" if params.marine_snow > 0 else None},
    }


@dataclass(frozen=True)
class Scene:
    """The seeded, image-independent part of a simulation: terrain, camera, poses."""

    terrain: Terrain
    camera: Camera
    plan: SurveyPlan
    views: list[View]
    altitudes: np.ndarray
    attitude_deg: np.ndarray
    caster: RayCaster
    streams: list[np.random.SeedSequence]


def build_scene(params: SimulationParams, n_images: int, size: tuple[int, int],
                seed: int) -> Scene:
    """Terrain, camera and poses of a simulation (no images rendered).

    Independent random streams (``numpy.random.SeedSequence(seed).spawn``) feed the plan,
    terrain, altitude, attitude, sparse points, per-image noise and the field effects
    (ambient strength, auto-exposure noise, marine snow, pose and mesh errors), so the scene
    does not depend on the image formation model: ``"default"``, ``"eq7"`` and ``"field"``
    with the same seed show the same seafloor from the same poses.
    """
    # the seventh stream (field effects) was added later: the first six are unchanged
    streams = np.random.SeedSequence(seed).spawn(7)
    rng = [np.random.default_rng(s) for s in streams[:4]]
    camera = camera_for_size(params, size)
    plan = plan_survey(params, camera, n_images, rng[0])
    fx, fy, cx, cy = camera.params[:4]
    # The largest footprint: highest commanded altitude over the lowest seafloor, tilted.
    high = params.altitude + params.altitude_variation + 3 * params.relief_amplitude
    tilt = np.tan(np.radians(params.attitude_jitter_deg))
    reach_x = high * (cy / fy + tilt) + params.terrain_margin  # lines run along world x
    reach_y = high * (cx / fx + tilt) + params.terrain_margin
    extent = plan.extent(reach_x, reach_y)
    terrain = make_terrain(params, extent, rng[1])
    import cv2

    smooth = cv2.GaussianBlur(terrain.heights.astype(np.float32), (0, 0),
                              params.terrain_following_sigma / terrain.spacing,
                              borderType=cv2.BORDER_REFLECT).astype(np.float64)
    ground = bilinear(smooth, terrain.origin, terrain.spacing, plan.xy[:, 0], plan.xy[:, 1])
    z = ground + commanded_altitude(params, plan, rng[2])
    rotations, translations, attitude = camera_poses(params, plan, z, rng[3])
    width = max(4, len(str(n_images - 1)))
    names = [f"img_{k:0{width}d}.png" for k in range(n_images)]
    views = make_views(camera, rotations, translations, names)
    caster = RayCaster(terrain.vertices, terrain.faces)
    # altitude above the seafloor straight below the camera (what an altimeter reads)
    below = caster.cast(np.column_stack([plan.xy, z]),
                        np.tile([0.0, 0.0, -1.0], (n_images, 1))).distance
    return Scene(terrain, camera, plan, views, below, attitude, caster, list(streams))


def sample_surface_points(scene: Scene, count: int, rng: np.random.Generator
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Points exactly on the terrain mesh over the surveyed area, and their albedo colours.

    Returns
    -------
    points : numpy.ndarray
        ``(P, 3)`` world points (P <= count: points whose vertical ray misses are dropped).
    colors : numpy.ndarray
        ``(P, 3)`` uint8 true albedo * 255.
    """
    half = np.asarray(scene.plan.footprint[::-1]) / 2  # world x is along track
    lo = scene.plan.xy.min(axis=0) - half
    hi = scene.plan.xy.max(axis=0) + half
    xy = rng.uniform(lo, hi, size=(count, 2))
    top = float(scene.terrain.heights.max()) + 1.0
    origins = np.column_stack([xy, np.full(count, top)])
    hits = scene.caster.cast(origins, np.tile([0.0, 0.0, -1.0], (count, 1)))
    ok = hits.face >= 0
    points = origins[ok] - hits.distance[ok, None] * np.array([0.0, 0.0, 1.0])
    colors = np.round(255 * scene.terrain.albedo_at(points[:, 0], points[:, 1]))
    return points, colors.astype(np.uint8)


def _observe(view: View, ranges: np.ndarray, points: np.ndarray,
             observations: list[list[tuple[int, np.ndarray]]], index: int) -> None:
    """Add the points that ``view`` sees (in frame, and not hidden) to their tracks."""
    if len(points) == 0:
        return
    uv, dist = view.project(points)
    height, width = ranges.shape
    with np.errstate(invalid="ignore"):
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    idx = np.flatnonzero(inside)
    seen = ranges[uv[idx, 1].astype(np.int64), uv[idx, 0].astype(np.int64)].astype(np.float64)
    with np.errstate(invalid="ignore"):
        agree = np.abs(dist[idx] - seen) <= VISIBILITY_TOLERANCE * seen
    for p in idx[agree]:
        observations[p].append((index, uv[p]))


def _write_frame(out: Path, truth: Path, stem: str, frame: Frame, shift: int,
                 write_ranges: bool, survey_ranges: np.ndarray | None = None) -> None:
    """Write one image; ``survey_ranges``: the survey's own range map, if not the truth."""
    # The stored 16-bit words are count << shift; write_image rounds value * 65535, which
    # reproduces them exactly from float32 value = word / 65535.
    words = (frame.counts.astype(np.uint32) << shift).astype(np.float32)
    survey, truths = SurveyLayout(out), SurveyLayout(truth)
    write_image(survey.images / f"{stem}.png", words / np.float32(65535.0), "png16")
    true_ranges = write_range(truths.ranges / f"{stem}.tif", frame.ranges)
    if write_ranges and survey_ranges is not None:
        write_range(survey.ranges / f"{stem}.tif", survey_ranges)
    elif write_ranges:  # the same bytes: copying them is cheaper than compressing again
        write_bytes_atomic(survey.ranges / f"{stem}.tif", true_ranges.read_bytes())
    write_float_tiff(truth / "albedo" / f"{stem}.tif", frame.albedo)
    if frame.snow is not None:
        import cv2

        mask = np.round(255 * np.clip(frame.snow, 0, 1)).astype(np.uint8)
        write_bytes_atomic(truth / "snow" / f"{stem}.png", cv2.imencode(".png", mask)[1]
                           .tobytes())


def _metadata(params: SimulationParams, preset, seed: int, n_images: int,
              size: tuple[int, int], scene: Scene, renderer: Renderer,
              track_lengths: list[int], pose_errors: tuple[np.ndarray, np.ndarray] | None,
              survey: Terrain) -> dict:
    positions, axes = strobe_geometry(params)
    terrain = scene.terrain
    unit = read_units_per_dn(params.bit_depth)
    meta = {
        "preset": preset if isinstance(preset, str) else "custom",
        "model": params.model,
        "seed": int(seed),
        "n_images": n_images,
        "size": list(size),
        "params": asdict(params),
        "camera": {"model": scene.camera.model, "width": scene.camera.width,
                   "height": scene.camera.height, "params": list(scene.camera.params),
                   "horizontal_fov_deg": float(np.degrees(
                       2 * np.arctan(scene.camera.params[2] / scene.camera.params[0])))},
        "attenuation": list(params.attenuation),
        "exposure_gain": renderer.gain,
        "units": {
            "image": ("linear; read_image(png) = count * 2**(16 - bit_depth) / 65535 "
                      "('read units'); models below are in read units"),
            "read_units_per_count": unit,
            "full_scale_count": 2 ** params.bit_depth - 1,
            "range": "m, Euclidean from the camera centre",
        },
        "strobes": {"frame": "camera", "positions": positions.tolist(), "axes": axes.tolist(),
                    "colours": strobe_colours(params).tolist(),
                    "beam": (f"cos(angle from axis) ** {params.strobe_beam_exponent}"
                             if params.strobe_beam == "cos" else
                             "reflector (ring and soft edge; lighting.json)")},
        "terrain": {
            "extent": list(terrain.extent), "grid_spacing": terrain.spacing,
            "grid_shape": list(terrain.heights.shape),
            "texture_spacing": terrain.texture_spacing,
            "height_range": [float(terrain.heights.min()), float(terrain.heights.max())],
            "albedo_mean": terrain.albedo.reshape(-1, 3).mean(axis=0).tolist(),
            "survey_mesh": {"grid_spacing": survey.spacing,
                            "grid_shape": list(survey.heights.shape),
                            "smoothing_sigma": params.mesh_smoothing,
                            "noise_std": params.mesh_noise,
                            "truth": "mesh.ply" if survey is not terrain else "OUT/mesh.ply"},
            "n_boulders": len(terrain.boulders),
            "boulders": {"columns": ["x", "y", "radius", "height"],
                         "rows": np.round(terrain.boulders, 4).tolist()},
        },
        "trajectory": {
            "n_lines": scene.plan.n_lines, "along_track_step": scene.plan.step,
            "line_spacing": scene.plan.line_spacing,
            "footprint_at_mean_altitude": list(scene.plan.footprint),
            "altitude_range": [float(np.nanmin(scene.altitudes)),
                               float(np.nanmax(scene.altitudes))],
        },
        "sparse_points": {"count": len(track_lengths),
                          "median_track_length": float(np.median(track_lengths))
                          if track_lengths else 0.0,
                          "visibility_tolerance": VISIBILITY_TOLERANCE},
        "images": [{"stem": view.stem, "centre": view.centre.tolist(),
                    "altitude": float(alt), "line": int(line),
                    "roll_pitch_yaw_jitter_deg": att.tolist()}
                   for view, alt, line, att in zip(scene.views, scene.altitudes,
                                                   scene.plan.line, scene.attitude_deg,
                                                   strict=True)],
    }
    if pose_errors is not None:
        for image, angle, move in zip(meta["images"], *pose_errors, strict=True):
            image["sfm_rotation_error_deg"] = float(angle)
            image["sfm_centre_error_m"] = move.tolist()
    if params.model == "eq7":
        meta["eq7"] = {
            "formula": "I = a(u, v, λ) * albedo * exp(-b(λ) * range) + c(λ)",
            "a_map": "a.tif",
            "a_formula": ("a = exposure_gain * strobe_colour * cos(theta)**vignetting_exponent "
                          "* (1 + eq7_bump_amplitude * exp(-((u/W - cu)**2 + (v/H - cv)**2) "
                          "/ (2 * eq7_bump_sigma**2))), (u, v) pixel centres, theta the "
                          "angle of the pixel ray from the optical axis"),
            "b": list(params.attenuation),
            "c": list(params.eq7_offset),
            "noise_var_read_units2": ("I * read_units_per_count * full_scale_count / full_well "
                                      "+ (read_noise_dn**2 + 1/12) * read_units_per_count**2"),
        }
    return meta
