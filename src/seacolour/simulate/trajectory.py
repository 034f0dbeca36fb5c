"""Camera and lawnmower survey trajectory of a downward-looking AUV camera."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from seacolour.sfm.model import Camera, View
from seacolour.simulate.params import SimulationParams


def camera_for_size(params: SimulationParams, size: tuple[int, int]) -> Camera:
    """The PINHOLE camera of the reference AUV camera rendered at ``size = (width, height)``.

    The focal length scales with the width, so the horizontal field of view is the
    reference camera's (about 49 degrees for 1360 px at fx = 1500 px).
    """
    width, height = size
    f = params.focal_px * width / params.sensor_width
    return Camera("PINHOLE", int(width), int(height), (f, f, width / 2.0, height / 2.0))


@dataclass(frozen=True)
class SurveyPlan:
    """Where the images are taken, before the terrain is known.

    Attributes
    ----------
    xy : numpy.ndarray
        ``(N, 2)`` camera positions in the world frame (m), centred on the origin.
    heading : numpy.ndarray
        ``(N,)`` direction of travel (radians from +x): 0 or pi, alternating between lines.
    line : numpy.ndarray
        ``(N,)`` transect index of each image.
    path_length : numpy.ndarray
        ``(N,)`` distance travelled along the transects (m), for smooth altitude changes.
    step, line_spacing : float
        Along-track image spacing and distance between transects (m).
    footprint : tuple of float
        Across- and along-track footprint of one image at the mean altitude (m).
    """

    xy: np.ndarray = field(repr=False)
    heading: np.ndarray = field(repr=False)
    line: np.ndarray = field(repr=False)
    path_length: np.ndarray = field(repr=False)
    step: float
    line_spacing: float
    footprint: tuple[float, float]

    @property
    def n_lines(self) -> int:
        return int(self.line.max()) + 1

    def extent(self, reach_x: float, reach_y: float) -> tuple[float, float, float, float]:
        """Bounding box ``(xmin, ymin, xmax, ymax)`` of the camera positions, grown (m)."""
        reach = np.array([reach_x, reach_y])
        lo = self.xy.min(axis=0) - reach
        hi = self.xy.max(axis=0) + reach
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def plan_survey(params: SimulationParams, camera: Camera, n_images: int,
                rng: np.random.Generator) -> SurveyPlan:
    """Lay out ``n_images`` along lawnmower transects over a roughly square area.

    The spacing gives ``forward_overlap`` and ``side_overlap`` at the lowest commanded
    altitude, so that, higher up, every surface point is seen by more images (about
    ``1 / ((1 - forward) (1 - side))``, 3.6 with the defaults at the lowest altitude).
    Lines run along world x, the camera's image rows across track.
    """
    fx, fy, cx, cy = camera.params[:4]
    tan_x = cx / fx  # half-width over focal length: tan of the half field of view
    tan_y = cy / fy
    low = params.altitude - params.altitude_variation
    step = 2 * low * tan_y * (1 - params.forward_overlap)
    line_spacing = 2 * low * tan_x * (1 - params.side_overlap)
    # n_lines * line_spacing ~ (n / n_lines) * step: a square survey area
    n_lines = int(np.clip(round(np.sqrt(n_images * step / line_spacing)), 1, n_images // 2))
    counts = np.full(n_lines, n_images // n_lines)
    counts[: n_images % n_lines] += 1
    length = (counts.max() - 1) * step
    xy, heading, line, path = [], [], [], []
    travelled = 0.0
    for k, count in enumerate(counts):
        s = np.linspace(0.0, length, count) if count > 1 else np.array([length / 2])
        forward = k % 2 == 0
        x = s if forward else length - s
        y = np.full(count, k * line_spacing)
        y = y + params.track_wander * _smooth_noise(rng, count)
        xy.append(np.column_stack([x, y]))
        heading.append(np.full(count, 0.0 if forward else np.pi))
        line.append(np.full(count, k))
        path.append(travelled + s)
        travelled += length + line_spacing
    xy = np.concatenate(xy)
    xy -= (xy.min(axis=0) + xy.max(axis=0)) / 2  # centre the survey on the origin
    return SurveyPlan(xy, np.concatenate(heading), np.concatenate(line).astype(np.int64),
                      np.concatenate(path), float(step), float(line_spacing),
                      (2 * params.altitude * tan_x, 2 * params.altitude * tan_y))


def _smooth_noise(rng: np.random.Generator, n: int, memory: float = 0.8) -> np.ndarray:
    """Unit-variance AR(1) noise: a vehicle's wander is correlated from image to image."""
    out = np.empty(n)
    state = rng.standard_normal()
    for i in range(n):
        state = memory * state + np.sqrt(1 - memory ** 2) * rng.standard_normal()
        out[i] = state
    return out


def commanded_altitude(params: SimulationParams, plan: SurveyPlan,
                       rng: np.random.Generator) -> np.ndarray:
    """Altitude above the smoothed seafloor for each image, in ``altitude ± variation``.

    Slow sinusoids along the path plus a per-line offset, as when swaths are flown at slightly
    different heights (the banding the paper describes in Fig. 8).
    """
    phase = rng.uniform(0, 2 * np.pi, size=2)
    wave1, wave2 = rng.uniform(12.0, 20.0), rng.uniform(5.0, 8.0)
    line_offset = rng.uniform(-1, 1, size=plan.n_lines)[plan.line]
    s = (0.65 * np.sin(2 * np.pi * plan.path_length / wave1 + phase[0])
         + 0.3 * np.sin(2 * np.pi * plan.path_length / wave2 + phase[1])
         + 0.3 * line_offset)
    return params.altitude + params.altitude_variation * np.clip(s, -1.0, 1.0)


def camera_poses(params: SimulationParams, plan: SurveyPlan, z: np.ndarray,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Downward-looking camera poses with small attitude jitter.

    The image's up (-y) points along the direction of travel, +x across track; roll and
    pitch are jittered by ``attitude_jitter_deg`` (2-sigma, clipped), yaw by a third of that.

    Returns
    -------
    rotations : numpy.ndarray
        ``(N, 3, 3)`` ``cam_from_world`` rotations.
    translations : numpy.ndarray
        ``(N, 3)`` ``cam_from_world`` translations.
    attitude_deg : numpy.ndarray
        ``(N, 3)`` roll, pitch, yaw jitter (degrees).
    """
    from scipy.spatial.transform import Rotation

    n = len(plan.xy)
    jitter = params.attitude_jitter_deg
    attitude = np.column_stack([
        np.clip(rng.normal(0, jitter / 2, size=n), -jitter, jitter),
        np.clip(rng.normal(0, jitter / 2, size=n), -jitter, jitter),
        np.clip(rng.normal(0, jitter / 6, size=n), -jitter / 3, jitter / 3),
    ])
    rotations = np.empty((n, 3, 3))
    translations = np.empty((n, 3))
    for k in range(n):
        travel = np.array([np.cos(plan.heading[k]), np.sin(plan.heading[k]), 0.0])
        z_cam = np.array([0.0, 0.0, -1.0])  # looking straight down
        y_cam = -travel  # image up is forward
        x_cam = np.cross(y_cam, z_cam)
        nominal = np.column_stack([x_cam, y_cam, z_cam])  # world_from_cam
        # roll about the along-track axis (camera y), pitch about camera x, yaw about z
        jitter_rot = Rotation.from_euler("yxz", attitude[k], degrees=True).as_matrix()
        world_from_cam = nominal @ jitter_rot
        centre = np.array([plan.xy[k, 0], plan.xy[k, 1], z[k]])
        rotations[k] = world_from_cam.T
        translations[k] = -world_from_cam.T @ centre
    return rotations, translations, attitude


def make_views(camera: Camera, rotations: np.ndarray, translations: np.ndarray,
               names: list[str]) -> list[View]:
    """Views named ``names`` with the given ``cam_from_world`` poses."""
    return [View(name, camera, np.array(r), np.array(t))
            for name, r, t in zip(names, rotations, translations, strict=True)]


def perturb_views(views: list[View], params: SimulationParams,
                  rng: np.random.Generator) -> tuple[list[View], np.ndarray, np.ndarray]:
    """The poses an imperfect SfM would report: each view rotated and moved a little.

    Each view's camera is turned by a random rotation vector and its centre moved by a
    random vector, both with independent normal components scaled so that their RMS
    magnitudes are ``pose_error_deg`` and ``pose_error_m``.

    Returns
    -------
    views : list of View
        The perturbed views (same names and camera).
    rotation_error_deg : numpy.ndarray
        ``(N,)`` angle of each view's rotation error (degrees).
    centre_error : numpy.ndarray
        ``(N, 3)`` world displacement of each view's centre (m).
    """
    from scipy.spatial.transform import Rotation

    n = len(views)
    turn = rng.standard_normal((n, 3)) * np.radians(params.pose_error_deg) / np.sqrt(3)
    shift = rng.standard_normal((n, 3)) * params.pose_error_m / np.sqrt(3)
    out = []
    for view, rotvec, move in zip(views, turn, shift, strict=True):
        # cam_from_world' = E^T cam_from_world: the camera frame turned by E in the world
        rotation = Rotation.from_rotvec(rotvec).as_matrix().T @ view.rotation
        centre = view.centre + move
        out.append(View(view.name, view.camera, rotation, -rotation @ centre))
    return out, np.degrees(np.linalg.norm(turn, axis=1)), shift
