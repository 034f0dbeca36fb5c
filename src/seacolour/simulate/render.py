"""Image formation: strobe lighting in attenuating water, vignetting, backscatter, sensor noise.

Image values are in "read units", those :func:`seacolour.survey.read_image` returns for the
written PNGs: a ``bit_depth``-bit count ``DN`` is stored MSB-aligned, ``DN << (16 - bit_depth)``,
and reads back as ``DN * 2**(16 - bit_depth) / 65535``.

Physical model (``model="physical"``), per pixel and channel λ, for the surface point at range
``d`` with albedo ``R`` and face normal ``n``, and strobes ``k`` at distance ``r_k`` along
unit direction ``l_k`` (strobe to point) with axes ``s_k``::

    E = Σ_k C_k(λ) · P(angle(l_k, s_k)) / r_k² · exp(-b(λ) r_k) · max(-l_k·n, 0) · visible_k
    I = e · [g · R · (E + A(λ) · max(n_z, 0) / g) · exp(-b(λ) d) · cos(θ)^m
             +  B(λ) · (1 - exp(-k d))]

with ``C_k = strobe_power[k] · strobe_colour`` (times ``strobe_tint`` for strobe 1), ``P``
the beam profile (``cos^p``, or a reflector's ring and soft edge, :func:`beam_profile`),
``A(λ)`` the ambient (sun) light of the image (``ambient`` times its per-image strength, read
units) on surfaces facing up (world +z) and ``e`` the auto-exposure factor of the image (1
for a fixed exposure). Marine snow particles (:func:`snow_particles`) are composited over
this image before the auto-exposure meters it.

Eq. 7 model (``model="eq7"``)::

    I = a(u, v, λ) · R · exp(-b(λ) d) + c(λ)
    a(u, v, λ) = g · colour(λ) · cos(θ)^m · (1 + A(λ) · exp(-|(u/W, v/H) - centre|² / (2 σ²)))

``g`` is the fixed exposure gain of :func:`exposure_gain`, θ the angle of the pixel ray from
the optical axis. A pixel whose ray misses the terrain sees open water: ``B(λ)`` (physical)
or ``c(λ)`` (eq7). The sensor (:func:`sensor_counts`) adds Poisson shot noise (``full_well``
electrons at full scale) and Gaussian read noise, quantises to integers and saturates.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from seacolour.errors import SeacolourError
from seacolour.geometry import RayCaster
from seacolour.sfm.model import Camera, View
from seacolour.simulate import _kernels
from seacolour.simulate.params import BEAMS, SimulationParams
from seacolour.simulate.terrain import Terrain

SHADOW_BIAS = 1e-3  # m: shadow rays start this far off the surface, to miss their own face
POISSON_EXACT_BELOW = 100.0  # electrons: exact Poisson draws below, normal approximation above
LUMINANCE = (0.2126, 0.7152, 0.0722)  # Rec. 709 weights: what an auto-exposure meters
AUTO_EXPOSURE_RANGE = (0.25, 4.0)  # an auto-exposure's gain limits, relative to the fixed gain
SNOW_NEAR = 0.3  # m: no particles closer to the lens (its port and the strobe arms are there)
# Entrance pupil of a ~10 mm f/4 lens (m): sets the defocus blur of particles off the focus
# distance (the mean altitude), so near particles are larger, softer discs.
LENS_APERTURE = 0.0025


def read_units_per_dn(bit_depth: int) -> float:
    """The read-back value of one count of a ``bit_depth``-bit sensor stored MSB-aligned."""
    return float(2 ** (16 - bit_depth)) / 65535.0


def strobe_geometry(params: SimulationParams) -> tuple[np.ndarray, np.ndarray]:
    """Strobe positions and unit beam axes in the camera frame, each ``(2, 3)``.

    The strobes sit at ``±strobe_offset`` along camera x (displaced by ``strobe_shift``),
    aimed along +z (forward) and tilted towards the optical axis by ``strobe_tilt_deg``.
    """
    tilt = np.radians(params.strobe_tilt_deg)
    positions = np.array([[params.strobe_offset, 0.0, 0.0], [-params.strobe_offset, 0.0, 0.0]])
    positions = positions + np.reshape(params.strobe_shift, (2, 3))
    axes = np.array([[-np.sin(tilt), 0.0, np.cos(tilt)], [np.sin(tilt), 0.0, np.cos(tilt)]])
    return positions, axes


def strobe_colours(params: SimulationParams) -> np.ndarray:
    """Output ``C_k(λ)`` of each strobe, ``(2, 3)``: power times colour (times tint for 1)."""
    colour = np.asarray(params.strobe_colour, np.float64)
    return np.array([colour * params.strobe_power[0],
                     colour * params.strobe_power[1] * np.asarray(params.strobe_tint)])


def beam_constants(params: SimulationParams) -> np.ndarray:
    """The reflector profile's constants for the kernels: ``(α_r, w_r, G, α_e, w_e, P_0)``.

    Angles in radians; ``P_0`` is the un-normalised profile on the axis.
    """
    ring, ring_w, gain, edge, edge_w = (np.radians(params.strobe_ring_deg),
                                        np.radians(params.strobe_ring_width_deg),
                                        params.strobe_ring_gain,
                                        np.radians(params.strobe_edge_deg),
                                        np.radians(params.strobe_edge_width_deg))
    axis = (1 + gain * np.exp(-0.5 * (ring / ring_w) ** 2)) / (1 + np.exp(-edge / edge_w))
    return np.array([ring, ring_w, gain, edge, edge_w, axis], np.float64)


def beam_profile(cos_angle: np.ndarray, params: SimulationParams) -> np.ndarray:
    """Relative strobe output at an angle from its axis, given as its cosine (1 on the axis).

    ``"cos"``: ``max(cos α, 0) ** strobe_beam_exponent``. ``"reflector"``: a brighter ring at
    ``strobe_ring_deg`` and a soft (logistic) edge at ``strobe_edge_deg``::

        P(α) = (1 + G exp(-(α - α_r)² / (2 w_r²))) / (1 + exp((α - α_e) / w_e)) / P_0

    a smooth function of α, zero behind the strobe.
    """
    cos_angle = np.asarray(cos_angle, np.float64)
    if params.strobe_beam == "cos":
        return np.clip(cos_angle, 0.0, None) ** params.strobe_beam_exponent
    ring, ring_w, gain, edge, edge_w, axis = beam_constants(params)
    alpha = np.arccos(np.clip(cos_angle, -1.0, 1.0))
    with np.errstate(over="ignore"):  # far outside the edge exp overflows to inf: P = 0
        profile = ((1 + gain * np.exp(-0.5 * ((alpha - ring) / ring_w) ** 2))
                   / (1 + np.exp((alpha - edge) / edge_w)) / axis)
    return np.where(cos_angle > 0, profile, 0.0)


def strobe_irradiance(points: np.ndarray, normals: np.ndarray | None, strobes: np.ndarray,
                      axes: np.ndarray, params: SimulationParams,
                      visible: np.ndarray | None = None) -> np.ndarray:
    """Irradiance ``(N, 3)`` from the strobes at surface points with the given normals.

    Parameters
    ----------
    points : numpy.ndarray
        ``(N, 3)`` world points.
    normals : numpy.ndarray or None
        ``(N, 3)`` unit normals; None for the light on a particle in the water (no
        incidence factor).
    strobes, axes : numpy.ndarray
        ``(K, 3)`` strobe positions and unit beam axes, world frame.
    params : SimulationParams
    visible : numpy.ndarray, optional
        ``(N, K)`` bool, False where a strobe is shadowed.
    """
    b = np.asarray(params.attenuation)
    colours = strobe_colours(params)
    total = np.zeros((len(points), 3))
    for k in range(len(strobes)):
        v = points - strobes[k]
        r = np.linalg.norm(v, axis=1)
        lvec = v / r[:, None]
        beam = beam_profile(lvec @ axes[k], params)
        if normals is None:
            power = beam / (r * r)
        else:
            incidence = np.clip(-np.einsum("ij,ij->i", lvec, normals), 0.0, None)
            power = beam * incidence / (r * r)
        if visible is not None:
            power = power * visible[:, k]
        total += power[:, None] * colours[k] * np.exp(-np.outer(r, b))
    return total


def eq7_pattern(params: SimulationParams, camera: Camera) -> np.ndarray:
    """The un-scaled eq7 lighting pattern ``a / g``, ``(H, W, 3)``."""
    cos_theta = camera.pixel_rays()[..., 2]
    u = (np.arange(camera.width) + 0.5) / camera.width
    v = (np.arange(camera.height) + 0.5) / camera.height
    cu, cv = params.eq7_bump_centre
    bump = np.exp(-((u[None, :] - cu) ** 2 + (v[:, None] - cv) ** 2)
                  / (2 * params.eq7_bump_sigma ** 2))
    amp = np.asarray(params.eq7_bump_amplitude)
    colour = np.asarray(params.strobe_colour)
    return (colour * (cos_theta ** params.vignetting_exponent)[..., None]
            * (1 + amp * bump[..., None]))


def exposure_gain(params: SimulationParams) -> float:
    """The fixed exposure gain g, chosen from the parameters alone (deterministic).

    A flat seafloor of albedo ``albedo_mean`` seen from ``altitude`` straight below the camera
    (image centre) gives ``exposure_level`` of full scale in its brightest channel, before
    backscatter (physical) or the offset c (eq7). Closer or brighter surfaces are brighter,
    so the level leaves head-room: few pixels saturate. The ambient light (already in read
    units at this gain) does not enter it; with both strobes off the gain is 1.
    """
    b = np.asarray(params.attenuation)
    alt = params.altitude
    if params.model == "eq7":
        cu, cv = params.eq7_bump_centre
        bump = np.exp(-((0.5 - cu) ** 2 + (0.5 - cv) ** 2) / (2 * params.eq7_bump_sigma ** 2))
        a = np.asarray(params.strobe_colour) * (1 + np.asarray(params.eq7_bump_amplitude) * bump)
        ref = a * params.albedo_mean * np.exp(-b * alt)
    else:
        positions, axes = strobe_geometry(params)
        # camera at (0, 0, alt) looking down: camera x = world -y, y = -x, z = -z
        world_from_cam = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]).T
        centre = np.array([0.0, 0.0, alt])
        strobes = positions @ world_from_cam.T + centre
        light = strobe_irradiance(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]), strobes,
                                  axes @ world_from_cam.T, params)[0]
        ref = light * params.albedo_mean * np.exp(-b * alt)
        if not ref.max() > 0 and max(params.ambient) > 0:
            return 1.0  # strobes off: the ambient light is in read units, no gain to set
    peak = float(ref.max())
    if not peak > 0:
        raise SeacolourError("the parameters give a black image (strobe_colour or "
                             "eq7_bump_amplitude zero?)")
    return params.exposure_level / peak


def auto_exposure(expected: np.ndarray, params: SimulationParams) -> float:
    """The auto-exposure gain of an image, relative to the fixed gain (noise aside).

    The camera meters the mean Rec. 709 luminance of the image it would take at the fixed
    gain (``expected``, ``(N, 3)`` read units) and scales it to ``auto_exposure_target``,
    within :data:`AUTO_EXPOSURE_RANGE`, as a camera's auto-exposure does.
    """
    meter = float(np.mean(expected @ np.asarray(LUMINANCE)))
    if not meter > 0:
        return AUTO_EXPOSURE_RANGE[1]
    return float(np.clip(params.auto_exposure_target / meter, *AUTO_EXPOSURE_RANGE))


def snow_particles(params: SimulationParams, view: View, ranges: np.ndarray, gain: float,
                   rng: np.random.Generator, strobes: np.ndarray, axes: np.ndarray,
                   ambient: np.ndarray | None = None) -> np.ndarray:
    """Marine snow of one image: ``(M, 7)`` rows for :func:`_kernels.composite_snow`.

    ``Poisson(marine_snow · W·H / (1360·1024))`` particles at uniform pixel positions, each
    at a range drawn uniformly through the volume of water between :data:`SNOW_NEAR` and the
    seafloor behind it (``ranges``, flat ``(H*W,)``; twice the altitude over open water),
    with a log-uniform radius ``snow_radius_mm``. A particle's radiance is
    ``cos(θ)^m · snow_albedo · (g E + A) · exp(-b d) + B (1 - exp(-k d))`` with ``E`` the
    strobe light on it (:func:`strobe_irradiance` without an incidence factor and shadows)
    and ``A`` the image's ambient light (``(3,)`` read units, none if None); it is
    drawn as a disc of its projected radius widened by pixel footprint and defocus blur
    (:data:`LENS_APERTURE`, focused at ``altitude``), its coverage thinned to keep its flux.
    Rows are sorted far to near.
    """
    camera = view.camera
    width, height = camera.width, camera.height
    ambient = np.zeros(3) if ambient is None else np.asarray(ambient, np.float64)
    mean = params.marine_snow * width * height / (params.sensor_width * params.sensor_height)
    count = int(rng.poisson(mean))
    uv = rng.uniform((0.0, 0.0), (width, height), size=(count, 2))
    low, high = np.log(np.asarray(params.snow_radius_mm) * 1e-3)
    radius = np.exp(rng.uniform(low, high, size=count))
    fill = rng.uniform(size=count)
    pixel = (np.minimum(uv[:, 1].astype(np.int64), height - 1) * width
             + np.minimum(uv[:, 0].astype(np.int64), width - 1))
    behind = np.nan_to_num(ranges[pixel], nan=2 * params.altitude, posinf=2 * params.altitude)
    keep = behind > SNOW_NEAR
    uv, radius, fill, behind = uv[keep], radius[keep], fill[keep], behind[keep]
    # uniform in the volume of the pixel's cone between SNOW_NEAR and the seafloor
    dist = np.cbrt(SNOW_NEAR ** 3 + fill * (behind ** 3 - SNOW_NEAR ** 3))
    rays_cam = np.column_stack([camera.cam_from_img(uv), np.ones(len(uv))])
    rays_cam /= np.linalg.norm(rays_cam, axis=1, keepdims=True)
    points = view.centre + dist[:, None] * _rotate_rows(rays_cam, view.rotation)
    # strobe light, and the (image's) sunlight, which a particle scatters whatever its facing
    light = gain * strobe_irradiance(points, None, strobes, axes, params) + ambient
    b = np.asarray(params.attenuation)
    radiance = ((rays_cam[:, 2] ** params.vignetting_exponent)[:, None]
                * params.snow_albedo * light * np.exp(-np.outer(dist, b))
                + np.asarray(params.backscatter)
                * (1 - np.exp(-params.backscatter_rate * dist))[:, None])
    focal = float(camera.params[0])
    size_px = focal * radius / dist
    blur_px = 0.5 * focal * LENS_APERTURE * np.abs(1 / dist - 1 / params.altitude)
    drawn = np.sqrt(size_px ** 2 + blur_px ** 2 + 0.25)  # at least half a pixel
    peak = np.minimum(1.0, (size_px / drawn) ** 2)
    order = np.argsort(-dist, kind="stable")
    return np.ascontiguousarray(np.column_stack([uv, drawn, peak, radiance])[order])


def sensor_counts(expected: np.ndarray, params: SimulationParams,
                  rng: np.random.Generator) -> np.ndarray:
    """Integer sensor counts (uint16, ``0 .. 2**bit_depth - 1``) for expected read values.

    Shot noise: Poisson in electrons, ``full_well`` electrons at full scale (drawn from its
    normal approximation above ``POISSON_EXACT_BELOW`` electrons, where the two cannot be told
    apart and the normal draw is several times faster); read noise: Gaussian,
    ``read_noise_dn`` counts. Values beyond full scale saturate.
    """
    top = 2 ** params.bit_depth - 1
    dn = np.maximum(np.asarray(expected, np.float64), 0.0) / read_units_per_dn(params.bit_depth)
    if params.noise:
        e_per_dn = params.full_well / top
        electrons = dn * e_per_dn
        shot = electrons + np.sqrt(electrons) * rng.standard_normal(electrons.shape,
                                                                    np.float32)
        low = electrons < POISSON_EXACT_BELOW
        if low.any():
            shot[low] = rng.poisson(electrons[low])
        dn = shot / e_per_dn
        if params.read_noise_dn > 0:
            dn += params.read_noise_dn * rng.standard_normal(dn.shape, np.float32)
    return np.clip(np.rint(dn), 0, top).astype(np.uint16)


class _Occluder:
    """Any-hit (shadow) queries on the terrain mesh with Embree.

    A scene of its own because :class:`seacolour.geometry.RayCaster` only exposes first hits;
    the same centroid shift keeps float32 precise.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.offset = vertices.mean(axis=0)
        self._scene = rtcore_scene.EmbreeScene()
        self._mesh = TriangleMesh(self._scene, (vertices - self.offset).astype(np.float32)[faces])
        # embreex commits the scene on its first query: do it now, before threads share it
        self.occluded(self.offset[None], np.array([[0.0, 0.0, 1.0]]), np.zeros(1))

    def occluded(self, origins: np.ndarray, directions: np.ndarray,
                 distances: np.ndarray) -> np.ndarray:
        """True where the segment ``origin + t * direction``, ``0 < t < distance``, hits."""
        out = self._scene.run(np.ascontiguousarray(origins - self.offset, np.float32),
                              np.ascontiguousarray(directions, np.float32),
                              dists=np.array(distances, np.float32),  # a copy: run writes it
                              query="OCCLUDED")
        return np.asarray(out) >= 0


def _rotate_rows(rows: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """``rows @ rotation`` for ``(N, 3)`` rows, without BLAS.

    A multithreaded BLAS busy-waits its threads after every call; on the simulator's
    rendering threads that burned a third of the CPU time for a 3x3 product.
    """
    return (rows[:, 0:1] * rotation[0] + rows[:, 1:2] * rotation[1]
            + rows[:, 2:3] * rotation[2])


@dataclass(frozen=True)
class Frame:
    """One rendered image.

    Attributes
    ----------
    counts : numpy.ndarray
        ``(H, W, 3)`` uint16 sensor counts (``bit_depth`` bits).
    expected : numpy.ndarray
        ``(H, W, 3)`` float32 noiseless image, read units (before quantisation/saturation).
    ranges : numpy.ndarray
        ``(H, W)`` float32 Euclidean range, NaN where the ray misses the terrain.
    albedo : numpy.ndarray
        ``(H, W, 3)`` float32 true albedo seen by each pixel, 0 where it misses.
    faces : numpy.ndarray
        ``(H, W)`` int64 mesh face seen, -1 where it misses.
    exposure : float
        The image's gain relative to the fixed gain (auto-exposure; 1 without).
    ambient : float
        The image's ambient strength, relative to ``params.ambient`` (1 without variation).
    snow : numpy.ndarray or None
        ``(H, W)`` float32 share of each pixel covered by marine snow; None without snow.
    n_snow : int
        Particles drawn in the image.
    """

    counts: np.ndarray = field(repr=False)
    expected: np.ndarray = field(repr=False)
    ranges: np.ndarray = field(repr=False)
    albedo: np.ndarray = field(repr=False)
    faces: np.ndarray = field(repr=False)
    exposure: float = 1.0
    ambient: float = 1.0
    snow: np.ndarray | None = field(default=None, repr=False)
    n_snow: int = 0


class Renderer:
    """Renders views of a terrain with the image formation model of ``params``.

    Parameters
    ----------
    params : SimulationParams
    terrain : Terrain
    camera : Camera
        The camera all views share (its pixel rays are computed once).
    caster : RayCaster, optional
        A ray caster of the terrain mesh, if one is built already.
    """

    def __init__(self, params: SimulationParams, terrain: Terrain, camera: Camera,
                 caster: RayCaster | None = None) -> None:
        self.params = params
        self.terrain = terrain
        self.camera = camera
        self.caster = caster or RayCaster(terrain.vertices, terrain.faces)
        self._occluder = (_Occluder(terrain.vertices, terrain.faces)
                          if params.shadows and params.model == "physical" else None)
        # the camera-frame rays of View.world_rays(), computed once for all views
        self._rays_cam = camera.pixel_rays().reshape(-1, 3)
        self._vignetting = self._rays_cam[:, 2] ** params.vignetting_exponent
        self.gain = exposure_gain(params)
        self.a_map = (self.gain * eq7_pattern(params, camera)).astype(np.float32) \
            if params.model == "eq7" else None
        self.strobes_cam, self.axes_cam = strobe_geometry(params)
        self.colours = strobe_colours(params)
        self._beam_mode = BEAMS.index(params.strobe_beam)
        self._beam_consts = beam_constants(params)

    def render(self, view: View, rng: np.random.Generator,
               effects_seed: int | np.random.SeedSequence | None = None) -> Frame:
        """Render one view; ``rng`` draws its sensor noise.

        ``effects_seed`` seeds the image's ambient strength, auto-exposure noise and marine
        snow, each from a stream of its own (so turning one off leaves the others as they
        were) and apart from the sensor noise; without it they draw from ``rng``.
        """
        params = self.params
        if effects_seed is None:
            sun_rng = exposure_rng = snow_rng = rng
        else:
            if not isinstance(effects_seed, np.random.SeedSequence):
                effects_seed = np.random.SeedSequence(effects_seed)
            sun_rng, exposure_rng, snow_rng = (np.random.default_rng(s)
                                               for s in effects_seed.spawn(3))
        ambient_scale, exposure_noise = 1.0, 1.0
        if params.ambient_variation > 0:
            ambient_scale = 1.0 + params.ambient_variation * sun_rng.uniform(-1.0, 1.0)
        if params.auto_exposure_target > 0 and params.auto_exposure_noise > 0:
            exposure_noise = float(np.exp(params.auto_exposure_noise
                                          * exposure_rng.standard_normal()))
        height, width = self.camera.height, self.camera.width
        rays = _rotate_rows(self._rays_cam, view.rotation)  # View.world_rays(), flattened
        centre = view.centre
        hits = self.caster.cast(np.broadcast_to(centre, rays.shape), rays)
        hit = hits.face >= 0
        dist = np.where(hit, hits.distance, 0.0)
        points = centre + dist[:, None] * rays
        albedo = np.zeros((len(rays), 3), np.float32)
        albedo[hit] = self.terrain.albedo_at(points[hit, 0], points[hit, 1])
        b = np.asarray(params.attenuation, np.float64)
        expected = np.empty((len(rays), 3))
        ambient = ambient_scale * np.asarray(params.ambient, np.float64)
        if params.model == "eq7":
            _kernels.shade_eq7(self.a_map.reshape(-1, 3), albedo, dist, hit, b,
                               np.asarray(params.eq7_offset, np.float64), expected)
        else:
            normals = np.zeros_like(points)
            normals[hit] = self.terrain.face_normals[hits.face[hit]]
            world_from_cam = view.rotation.T
            strobes = self.strobes_cam @ world_from_cam.T + centre
            axes = self.axes_cam @ world_from_cam.T
            visible = self._visible(points, normals, hit, strobes)
            _kernels.shade_physical(
                points, normals, albedo, dist, hit, visible, strobes, axes, b, self.colours,
                self._beam_mode, float(params.strobe_beam_exponent), self._beam_consts,
                float(self.gain), self._vignetting,
                np.asarray(params.backscatter, np.float64), float(params.backscatter_rate),
                ambient, expected)
        snow, n_snow = None, 0
        if params.marine_snow > 0:
            particles = snow_particles(params, view, hits.distance, self.gain, snow_rng,
                                       strobes, axes, ambient)
            snow = np.zeros(len(rays), np.float64)
            _kernels.composite_snow(expected, snow, width, height, particles)
            snow, n_snow = snow.astype(np.float32).reshape(height, width), len(particles)
        exposure = 1.0
        if params.auto_exposure_target > 0:
            exposure = auto_exposure(expected, params) * exposure_noise
            expected *= exposure
        counts = sensor_counts(expected, params, rng)
        faces = np.where(hit, hits.face, -1)
        return Frame(counts.reshape(height, width, 3),
                     expected.astype(np.float32).reshape(height, width, 3),
                     hits.distance.astype(np.float32).reshape(height, width),
                     albedo.reshape(height, width, 3), faces.reshape(height, width),
                     exposure, ambient_scale, snow, n_snow)

    def range_map(self, view: View, caster: RayCaster) -> np.ndarray:
        """``(H, W)`` float32 range map of ``view`` on another mesh (an imperfect survey's)."""
        rays = _rotate_rows(self._rays_cam, view.rotation)
        hits = caster.cast(np.broadcast_to(view.centre, rays.shape), rays)
        return hits.distance.astype(np.float32).reshape(self.camera.height, self.camera.width)

    def _visible(self, points: np.ndarray, normals: np.ndarray, hit: np.ndarray,
                 strobes: np.ndarray) -> np.ndarray:
        """``(N, K)`` True where strobe k lights the point (no terrain in between)."""
        if self._occluder is None:
            return np.ones((len(points), len(strobes)), np.bool_)
        origins, dirs, length = _kernels.shadow_rays(points, normals, hit, strobes, SHADOW_BIAS)
        blocked = self._occluder.occluded(origins, dirs, length)
        return ~blocked.reshape(len(points), len(strobes))
