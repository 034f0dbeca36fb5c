"""Every physical knob of the survey simulator, and the named presets.

Units: metres, degrees, and for image values the units that
:func:`seacolour.survey.read_image` returns for the written 16-bit PNGs (a 12-bit count ``DN``
stored as ``DN * 16`` reads back as ``DN * 16 / 65535``); "read units" below.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

MODELS = ("physical", "eq7")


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

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"model must be one of {', '.join(MODELS)}, got {self.model!r}")
        positive = ("grid_spacing", "relief_wavelength", "texture_spacing", "sensor_width",
                    "sensor_height", "focal_px", "altitude", "terrain_following_sigma",
                    "strobe_beam_exponent", "eq7_bump_sigma", "full_well", "exposure_level",
                    "points_per_image", "backscatter_rate")
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        non_negative = ("terrain_margin", "relief_amplitude", "boulder_density",
                        "boulder_height_max", "rugosity_amplitude", "altitude_variation",
                        "attitude_jitter_deg", "track_wander", "strobe_offset",
                        "strobe_tilt_deg", "vignetting_exponent", "read_noise_dn")
        for name in non_negative:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a non-negative number, got {value!r}")
        for name in ("forward_overlap", "side_overlap"):
            value = getattr(self, name)
            if not 0 <= value < 1:
                raise ValueError(f"{name} must be in [0, 1), got {value!r}")
        for name, length in (("attenuation", 3), ("backscatter", 3), ("strobe_colour", 3),
                             ("eq7_bump_amplitude", 3), ("eq7_offset", 3),
                             ("eq7_bump_centre", 2), ("boulder_radius", 2)):
            value = getattr(self, name)
            if len(value) != length or any(not math.isfinite(v) or v < 0 for v in value):
                raise ValueError(f"{name} must be {length} non-negative numbers, got {value!r}")
        if not 0 <= self.top_crust <= 1:
            raise ValueError(f"top_crust must be in [0, 1], got {self.top_crust!r}")
        low, high = self.top_crust_height
        if not 0 <= low < high:
            raise ValueError(f"top_crust_height must be (low, high) with 0 <= low < high, "
                             f"got {self.top_crust_height!r}")
        low, high = self.boulder_radius
        if not 0 < low <= high:
            raise ValueError(f"boulder_radius must be (min, max) with 0 < min <= max, "
                             f"got {self.boulder_radius!r}")
        if not self.rugosity_wavelengths or min(self.rugosity_wavelengths) <= 0:
            raise ValueError("rugosity_wavelengths must be positive lengths, "
                             f"got {self.rugosity_wavelengths!r}")
        if not 8 <= self.bit_depth <= 16:
            raise ValueError(f"bit_depth must be between 8 and 16, got {self.bit_depth!r}")
        if self.altitude_variation >= self.altitude:
            raise ValueError(f"altitude_variation must be below altitude ({self.altitude}), "
                             f"got {self.altitude_variation!r}")

    @classmethod
    def from_dict(cls, data: dict) -> SimulationParams:
        """Rebuild parameters from :func:`dataclasses.asdict` output (lists become tuples)."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown simulation parameters: {', '.join(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


#: Named parameter sets. ``"eq7"`` renders the same scene and survey as ``"default"`` (same
#: seed, same terrain and poses) with Eq. 7 as the image formation model and less noise, so
#: that a fit of a*, b, c can be checked against the truth. ``"biased"`` is the default
#: scene with red crusts on the boulder tops (the paper's open problem, Sec. VI).
PRESETS: dict[str, SimulationParams] = {
    "default": SimulationParams(),
    "eq7": replace(SimulationParams(), model="eq7", full_well=40000.0, read_noise_dn=1.0),
    "biased": replace(SimulationParams(), top_crust=0.9),
}
