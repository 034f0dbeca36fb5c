"""Every physical knob of the survey simulator, and the named presets.

Units: metres, degrees, and for image values the units that
:func:`seacolour.survey.read_image` returns for the written 16-bit PNGs (a 12-bit count ``DN``
stored as ``DN * 16`` reads back as ``DN * 16 / 65535``); "read units" below.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

from seacolour.errors import SeacolourError

MODELS = ("physical", "eq7")
BEAMS = ("cos", "reflector")


@dataclass(frozen=True)
class SimulationParams:
    """Physics and survey-design parameters of a simulated survey (JSON-serialisable).

    Parameters
    ----------
    model : {"physical", "eq7"}
        ``"physical"``: two strobes with beam pattern, inverse-square fall-off, Lambertian
        incidence, shadows, attenuation on both light paths, cos^4 vignetting and backscatter.
        ``"eq7"``: exactly Eq. 7 of Bryson et al., ``I = a(u, v, λ)·R·exp(-b(λ)·d) + c(λ)``.
    grid_spacing : float
        Vertex spacing of the terrain heightfield mesh (m).
    terrain_margin : float
        Terrain beyond the largest expected image footprint (m), so rays rarely miss.
    relief_amplitude, relief_wavelength : float
        Standard deviation (m) and wavelength (m) of the smooth large-scale seafloor relief.
    boulder_density : float
        Boulders per square metre of terrain (about a third of the floor is rock).
    boulder_radius : (float, float)
        Smallest and largest boulder radius (m); radii are log-uniform.
    boulder_height_max : float
        Cap on a boulder's height above the sand (m).
    rugosity_amplitude : float
        Standard deviation of the cm-scale surface roughness on sand (m); doubled on rock.
    rugosity_wavelengths : tuple of float
        Wavelengths (m) of the roughness octaves.
    texture_spacing : float
        Texel spacing of the albedo raster (m); the albedo is its bilinear interpolation.
    albedo_mean : float
        Mean albedo of every channel over the terrain (the seafloor is grey on average).
    top_crust : float
        Cover (0..1) of a strongly red crust (sponges, coralline algae) on boulder *tops*:
        coloured material at a biased range, since the vehicle sees tops from closer. The
        seafloor stays grey on average over the whole terrain, but not at every range.
    top_crust_height : (float, float)
        Height above the surrounding sand (m) over which the crust fades in.
    sensor_width, sensor_height, focal_px : float
        The reference AUV camera (1360x1024, fx = fy = 1500 px); rendering at another size
        scales the focal length with the width, so the horizontal field of view is kept.
    altitude : float
        Mean altitude above the smoothed seafloor (m).
    altitude_variation : float
        Largest deviation of the commanded altitude from ``altitude`` (m).
    terrain_following_sigma : float
        Smoothing (m, Gaussian sigma) of the terrain the vehicle follows.
    forward_overlap, side_overlap : float
        Overlap of consecutive images and of adjacent lines at the *lowest* commanded altitude
        (``altitude - altitude_variation``); higher images overlap more.
    attitude_jitter_deg : float
        Roll and pitch jitter (degrees, 2-sigma, clipped at this value); yaw gets a third.
    track_wander : float
        Cross-track position noise (m, standard deviation).
    attenuation : (float, float, float)
        Water attenuation coefficient b(λ) per RGB channel (1/m).
    backscatter : (float, float, float)
        Backscatter B(λ) at infinite range, read units; it adds ``B·(1 - exp(-k·d))``.
    backscatter_rate : float
        k in the backscatter term (1/m).
    strobe_offset : float
        Strobes at ``(±strobe_offset, 0, 0)`` in the camera frame (m).
    strobe_tilt_deg : float
        Inward tilt of each strobe's axis towards the camera axis (degrees).
    strobe_beam_exponent : float
        Beam pattern ``cos(angle from the strobe axis) ** p``.
    strobe_colour : (float, float, float)
        Relative strobe output per channel (also the channel factor of a(u, v) in eq7).
    strobe_power : (float, float)
        Relative power of strobe 0 (at +x) and strobe 1 (at -x); physical model only.
        Both may be 0 (a sunlit survey) where ``ambient`` is set.
    strobe_tint : (float, float, float)
        Colour of strobe 1 relative to strobe 0 (its output is
        ``strobe_power[1] * strobe_colour * strobe_tint``).
    strobe_shift : tuple of 6 float
        Camera-frame displacement (m) of strobe 0 (first three) and strobe 1 (last three)
        from their symmetric mounts ``(±strobe_offset, 0, 0)``: an asymmetric rig.
    strobe_beam : {"cos", "reflector"}
        Beam profile as a function of the angle α from the strobe axis. ``"cos"``:
        ``cos(α) ** strobe_beam_exponent``. ``"reflector"``: a reflector's beam, brighter
        in a ring and with a soft edge, ``(1 + G·exp(-(α - α_r)² / (2 w_r²))) /
        (1 + exp((α - α_e) / w_e))`` normalised to 1 on the axis.
    strobe_ring_deg, strobe_ring_width_deg, strobe_ring_gain : float
        α_r, w_r (degrees) and G of the reflector profile.
    strobe_edge_deg, strobe_edge_width_deg : float
        α_e and w_e (degrees) of the reflector profile's soft edge.
    shadows : bool
        Cast shadow rays to the strobes (physical model).
    vignetting_exponent : float
        ``cos(θ) ** n`` fall-off with the angle θ from the optical axis.
    eq7_bump_amplitude : (float, float, float)
        eq7 lighting pattern: a(u, v, λ) = g·strobe_colour·cos^n(θ)·(1 + A_λ·G(u, v)).
    eq7_bump_centre : (float, float)
        Centre of the Gaussian G in normalised pixel coordinates (u/W, v/H).
    eq7_bump_sigma : float
        Width of G in normalised pixel coordinates.
    eq7_offset : (float, float, float)
        c(λ) of Eq. 7, read units.
    bit_depth : int
        Sensor bits (stored MSB-aligned in 16-bit PNGs).
    full_well : float
        Electrons at the full-scale value (shot noise).
    read_noise_dn : float
        Gaussian read noise (DN, standard deviation).
    exposure_level : float
        The fixed exposure gain puts the brightest channel of a mean-albedo flat seafloor seen
        at ``altitude`` in the image centre at this fraction of full scale.
    noise : bool
        Add Poisson-Gaussian noise (quantisation to integers always happens).
    auto_exposure_target : float
        0: the fixed exposure gain for every image. Otherwise an auto-exposure camera: each
        image's gain is the fixed gain times ``auto_exposure_target / meter``, clipped to
        1/4 .. 4, times log-normal noise; ``meter`` is the mean Rec. 709 luminance of the
        noiseless image at the fixed gain (read units). Recorded only in the truth
        (``exposure.json``), as a camera without EXIF would.
    auto_exposure_noise : float
        Standard deviation of the log of the auto-exposure gain's noise factor.
    ambient : (float, float, float)
        Downwelling (sun) light per channel, physical model only: the image value (read
        units, at the fixed gain, before vignetting) of a white horizontal surface at zero
        range lit by it alone. It lights a surface by ``max(0, n · up)`` and is attenuated
        by ``exp(-b(λ) d)`` on the way to the camera (its attenuation down the water column
        is folded into these values); strobe shadows do not apply to it.
    ambient_variation : float
        Per-image strength of the ambient light: ``1 + ambient_variation · u``, u uniform
        in [-1, 1] (passing clouds, surface waves).
    marine_snow : float
        Mean number of marine-snow particles per 1360x1024 frame (scaled with the image
        area), physical model only. Particles are spread uniformly through the water
        between the camera (from 0.3 m) and the seafloor, lit by the strobes, and drawn as
        small soft discs (defocused near the camera) over the seafloor behind them.
    snow_radius_mm : (float, float)
        Smallest and largest particle radius (mm); radii are log-uniform.
    snow_albedo : float
        Reflectance of a particle towards the camera.
    pose_error_deg, pose_error_m : float
        RMS rotation (degrees) and centre (m) error of the poses written to ``sfm/``, random
        per image; the true poses go to ``OUT-truth/sfm/``.
    mesh_smoothing : float
        Gaussian sigma (m) by which the survey's ``mesh.ply`` (and so its ``ranges/``) is
        smoothed relative to the true terrain.
    mesh_decimation : int
        The survey's mesh keeps every ``mesh_decimation``-th height sample (coarser grid).
    mesh_noise : float
        Standard deviation (m) of spatially-correlated vertex height noise on the survey's
        mesh.
    mesh_noise_wavelength : float
        Correlation length (m) of that noise.
    points_per_image : int
        Sparse points sampled on the surface per image, for the COLMAP model.
    """

    model: str = "physical"
    # terrain
    grid_spacing: float = 0.04
    terrain_margin: float = 0.6
    relief_amplitude: float = 0.15
    relief_wavelength: float = 6.0
    boulder_density: float = 0.4
    boulder_radius: tuple[float, float] = (0.2, 1.0)
    boulder_height_max: float = 0.8
    rugosity_amplitude: float = 0.008
    rugosity_wavelengths: tuple[float, ...] = (0.12, 0.24, 0.48)
    # albedo
    texture_spacing: float = 0.01
    albedo_mean: float = 0.45
    top_crust: float = 0.0
    top_crust_height: tuple[float, float] = (0.15, 0.35)
    # camera
    sensor_width: int = 1360
    sensor_height: int = 1024
    focal_px: float = 1500.0
    # trajectory
    altitude: float = 2.5
    altitude_variation: float = 0.7
    terrain_following_sigma: float = 2.0
    forward_overlap: float = 0.6
    side_overlap: float = 0.3
    attitude_jitter_deg: float = 3.0
    track_wander: float = 0.05
    # water
    attenuation: tuple[float, float, float] = (0.45, 0.12, 0.09)
    backscatter: tuple[float, float, float] = (0.004, 0.012, 0.015)
    backscatter_rate: float = 0.8
    # strobes and lens
    strobe_offset: float = 0.4
    strobe_tilt_deg: float = 8.0
    strobe_beam_exponent: float = 2.0
    strobe_colour: tuple[float, float, float] = (1.0, 1.0, 1.0)
    shadows: bool = True
    vignetting_exponent: float = 4.0
    # eq7 lighting pattern
    eq7_bump_amplitude: tuple[float, float, float] = (0.5, 0.6, 0.7)
    eq7_bump_centre: tuple[float, float] = (0.45, 0.6)
    eq7_bump_sigma: float = 0.3
    eq7_offset: tuple[float, float, float] = (0.01, 0.02, 0.025)
    # sensor
    bit_depth: int = 12
    full_well: float = 10000.0
    read_noise_dn: float = 2.0
    exposure_level: float = 0.35
    noise: bool = True
    # sparse model
    points_per_image: int = 30
    # Field effects (issue #13): every default leaves the images and files of the presets
    # above unchanged; their randomness comes from a separate stream of the seed.
    strobe_power: tuple[float, float] = (1.0, 1.0)
    strobe_tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    strobe_shift: tuple[float, float, float, float, float, float] = (0.0,) * 6
    strobe_beam: str = "cos"
    strobe_ring_deg: float = 20.0
    strobe_ring_width_deg: float = 6.0
    strobe_ring_gain: float = 0.35
    strobe_edge_deg: float = 32.0
    strobe_edge_width_deg: float = 3.5
    auto_exposure_target: float = 0.0
    auto_exposure_noise: float = 0.0
    ambient: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ambient_variation: float = 0.0
    marine_snow: float = 0.0
    snow_radius_mm: tuple[float, float] = (0.5, 3.0)
    snow_albedo: float = 0.6
    pose_error_deg: float = 0.0
    pose_error_m: float = 0.0
    mesh_smoothing: float = 0.0
    mesh_decimation: int = 1
    mesh_noise: float = 0.0
    mesh_noise_wavelength: float = 0.2

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise SeacolourError(f"model must be one of {', '.join(MODELS)}, got {self.model!r}")
        positive = ("grid_spacing", "relief_wavelength", "texture_spacing", "sensor_width",
                    "sensor_height", "focal_px", "altitude", "terrain_following_sigma",
                    "strobe_beam_exponent", "eq7_bump_sigma", "full_well", "exposure_level",
                    "points_per_image", "backscatter_rate", "strobe_ring_width_deg",
                    "strobe_edge_width_deg", "mesh_noise_wavelength")
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise SeacolourError(f"{name} must be a positive number, got {value!r}")
        non_negative = ("terrain_margin", "relief_amplitude", "boulder_density",
                        "boulder_height_max", "rugosity_amplitude", "altitude_variation",
                        "attitude_jitter_deg", "track_wander", "strobe_offset",
                        "strobe_tilt_deg", "vignetting_exponent", "read_noise_dn",
                        "strobe_ring_deg", "strobe_ring_gain", "strobe_edge_deg",
                        "auto_exposure_target", "auto_exposure_noise", "ambient_variation",
                        "marine_snow", "snow_albedo", "pose_error_deg", "pose_error_m",
                        "mesh_smoothing", "mesh_noise")
        for name in non_negative:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise SeacolourError(f"{name} must be a non-negative number, got {value!r}")
        for name in ("forward_overlap", "side_overlap"):
            value = getattr(self, name)
            if not 0 <= value < 1:
                raise SeacolourError(f"{name} must be in [0, 1), got {value!r}")
        for name, length in (("attenuation", 3), ("backscatter", 3), ("strobe_colour", 3),
                             ("eq7_bump_amplitude", 3), ("eq7_offset", 3),
                             ("eq7_bump_centre", 2), ("boulder_radius", 2),
                             ("strobe_power", 2), ("strobe_tint", 3), ("ambient", 3),
                             ("snow_radius_mm", 2)):
            value = getattr(self, name)
            if len(value) != length or any(not math.isfinite(v) or v < 0 for v in value):
                raise SeacolourError(f"{name} must be {length} non-negative numbers, got {value!r}")
        if len(self.strobe_shift) != 6 or any(not math.isfinite(v) for v in self.strobe_shift):
            raise SeacolourError(f"strobe_shift must be 6 finite numbers (m), got "
                                 f"{self.strobe_shift!r}")
        if self.strobe_beam not in BEAMS:
            raise SeacolourError(f"strobe_beam must be one of {', '.join(BEAMS)}, "
                                 f"got {self.strobe_beam!r}")
        if not max(self.strobe_power) > 0 and not max(self.ambient) > 0:
            raise SeacolourError(f"strobe_power must have a positive entry unless there is "
                                 f"ambient light, got {self.strobe_power!r}")
        if self.ambient_variation >= 1:
            raise SeacolourError(f"ambient_variation must be below 1, got "
                                 f"{self.ambient_variation!r}")
        low, high = self.snow_radius_mm
        if not 0 < low <= high:
            raise SeacolourError(f"snow_radius_mm must be (min, max) with 0 < min <= max, "
                                 f"got {self.snow_radius_mm!r}")
        if (isinstance(self.mesh_decimation, bool) or not isinstance(self.mesh_decimation, int)
                or self.mesh_decimation < 1):
            raise SeacolourError(f"mesh_decimation must be an integer >= 1, got "
                                 f"{self.mesh_decimation!r}")
        if self.model == "eq7":
            for name in ("ambient", "marine_snow"):
                value = getattr(self, name)
                if (max(value) if isinstance(value, tuple) else value) > 0:
                    raise SeacolourError(f"{name} needs model='physical' (Eq. 7 has no such "
                                         f"term), got {value!r}")
        if not 0 <= self.top_crust <= 1:
            raise SeacolourError(f"top_crust must be in [0, 1], got {self.top_crust!r}")
        low, high = self.top_crust_height
        if not 0 <= low < high:
            raise SeacolourError(f"top_crust_height must be (low, high) with 0 <= low < high, "
                                 f"got {self.top_crust_height!r}")
        low, high = self.boulder_radius
        if not 0 < low <= high:
            raise SeacolourError(f"boulder_radius must be (min, max) with 0 < min <= max, "
                                 f"got {self.boulder_radius!r}")
        if not self.rugosity_wavelengths or min(self.rugosity_wavelengths) <= 0:
            raise SeacolourError("rugosity_wavelengths must be positive lengths, "
                                 f"got {self.rugosity_wavelengths!r}")
        if not 8 <= self.bit_depth <= 16:
            raise SeacolourError(f"bit_depth must be between 8 and 16, got {self.bit_depth!r}")
        if self.altitude_variation >= self.altitude:
            raise SeacolourError(f"altitude_variation must be below altitude ({self.altitude}), "
                                 f"got {self.altitude_variation!r}")

    @classmethod
    def from_dict(cls, data: dict) -> SimulationParams:
        """Rebuild parameters from :func:`dataclasses.asdict` output (lists become tuples)."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise SeacolourError(f"unknown simulation parameters: {', '.join(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


#: Named parameter sets. ``"eq7"`` renders the same scene and survey as ``"default"`` (same
#: seed, same terrain and poses) with Eq. 7 as the image formation model and less noise, so
#: that a fit of a*, b, c can be checked against the truth. ``"biased"`` is the default
#: scene with red crusts on the boulder tops (the paper's open problem, Sec. VI).
#: ``"field"`` is the default scene and survey with what real surveys add and our multiview
#: model fixes: two unequal strobes (the second at 60% power, warmer, mounted
#: asymmetrically) with a reflector's ring-and-soft-edge beam instead of cos^p, sunlight
#: from above varying +-20% per image, marine snow, an unrecorded auto-exposure (3% noise)
#: and imperfect SfM (poses off by 0.1 degree / 5 mm RMS, the mesh smoothed by 3 cm and on a
#: grid twice as coarse).
PRESETS: dict[str, SimulationParams] = {
    "default": SimulationParams(),
    "eq7": replace(SimulationParams(), model="eq7", full_well=40000.0, read_noise_dn=1.0),
    "biased": replace(SimulationParams(), top_crust=0.9),
    "field": replace(
        SimulationParams(),
        strobe_power=(1.0, 0.6), strobe_tint=(1.0, 0.96, 0.88),
        strobe_shift=(0.05, 0.03, 0.0, -0.08, -0.02, 0.04), strobe_beam="reflector",
        # Daylight under ~10 m of the same water, exp(-b * 10 m) per channel (so red is
        # almost gone), scaled to about a quarter of the strobes' blue on the seafloor.
        ambient=(0.008, 0.22, 0.30), ambient_variation=0.2,
        # Mid-grey metering: the mean luminance is put at 18% of full scale.
        auto_exposure_target=0.18, auto_exposure_noise=0.03,
        marine_snow=300.0,
        pose_error_deg=0.1, pose_error_m=0.005, mesh_smoothing=0.03, mesh_decimation=2,
    ),
}
