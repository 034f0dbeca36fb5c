"""Procedural seafloor: a boulder-field heightfield mesh and its albedo.

Both are rasters over the same world rectangle (z up): heights on a regular vertex grid
(``grid_spacing``, triangulated into the mesh that is rendered, ray cast and written), albedo
on a finer texel grid (``texture_spacing``). The albedo of a surface point is the bilinear
interpolation of the albedo raster at its world ``(x, y)``, so a point has the same albedo in
every view, and it is grey on average: every channel has mean ``albedo_mean`` over the raster.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from seacolour.errors import SeacolourError
from seacolour.simulate._kernels import bilinear_rgb
from seacolour.simulate.params import SimulationParams

# Material colours (linear RGB, before the per-channel grey normalisation).
SAND = (0.62, 0.56, 0.45)
ROCK = (0.36, 0.34, 0.33)
ALGAE = (0.16, 0.42, 0.12)
SPONGE = (0.78, 0.22, 0.12)
DARK = (0.06, 0.06, 0.07)
CORALLINE = (0.62, 0.34, 0.46)


def _cv2():
    import cv2  # lazily: importing seacolour must stay fast

    return cv2


def _normalise(field: np.ndarray) -> np.ndarray:
    """Zero mean, unit variance (statistics from every third sample: plenty, and fast)."""
    sample = field[::3, ::3]
    field -= sample.mean()
    std = float(sample.std())
    if std > 0:
        field /= std
    return field


def lattice_noise(rng: np.random.Generator, shape: tuple[int, int],
                  wavelength: float) -> np.ndarray:
    """Smooth zero-mean, unit-variance float32 noise, features ``wavelength`` cells apart.

    A Gaussian random lattice one wavelength apart, upsampled bicubically to ``shape``.
    """
    ny, nx = shape
    wavelength = max(float(wavelength), 1.0)
    lattice = rng.standard_normal((int(np.ceil(ny / wavelength)) + 2,
                                   int(np.ceil(nx / wavelength)) + 2), np.float32)
    cv2 = _cv2()
    return _normalise(cv2.resize(lattice, (nx, ny), interpolation=cv2.INTER_CUBIC))


def fbm(rng: np.random.Generator, shape: tuple[int, int], wavelengths, amplitudes
        ) -> np.ndarray:
    """Sum of :func:`lattice_noise` octaves (wavelengths in cells) with the given amplitudes."""
    total = np.zeros(shape, np.float32)
    for wavelength, amplitude in zip(wavelengths, amplitudes, strict=True):
        total += np.float32(amplitude) * lattice_noise(rng, shape, wavelength)
    return total


def _smoothstep(x: np.ndarray, low: float, high: float) -> np.ndarray:
    t = np.clip((x - low) / (high - low), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def bilinear(raster: np.ndarray, origin: np.ndarray, spacing: float, x: np.ndarray,
             y: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of a raster (``(ny, nx)`` or ``(ny, nx, C)``) at world ``x, y``.

    Sample ``[i, j]`` sits at ``origin + spacing * (j, i)``; points outside are clamped to the
    border.
    """
    ny, nx = raster.shape[:2]
    fx = np.clip((np.asarray(x, np.float64) - origin[0]) / spacing, 0.0, nx - 1.0)
    fy = np.clip((np.asarray(y, np.float64) - origin[1]) / spacing, 0.0, ny - 1.0)
    j0 = np.minimum(fx.astype(np.int64), nx - 2)
    i0 = np.minimum(fy.astype(np.int64), ny - 2)
    wx = fx - j0
    wy = fy - i0
    if raster.ndim == 3:
        wx = wx[..., None]
        wy = wy[..., None]
    top = raster[i0, j0] * (1 - wx) + raster[i0, j0 + 1] * wx
    bottom = raster[i0 + 1, j0] * (1 - wx) + raster[i0 + 1, j0 + 1] * wx
    return top * (1 - wy) + bottom * wy


@dataclass(frozen=True)
class Terrain:
    """A simulated seafloor.

    Attributes
    ----------
    origin : numpy.ndarray
        World ``(x, y)`` of height sample ``[0, 0]`` (and of albedo texel ``[0, 0]``).
    spacing : float
        Height grid spacing (m).
    heights : numpy.ndarray
        ``(ny, nx)`` float64 heights; vertex ``[i, j]`` is at ``origin + spacing * (j, i)``.
    texture_spacing : float
        Albedo texel spacing (m).
    albedo : numpy.ndarray
        ``(ty, tx, 3)`` float32 albedo raster.
    boulders : numpy.ndarray
        ``(K, 4)`` boulder centre x, centre y, radius, height (m).
    """

    origin: np.ndarray
    spacing: float
    heights: np.ndarray = field(repr=False)
    texture_spacing: float
    albedo: np.ndarray = field(repr=False)
    boulders: np.ndarray = field(repr=False)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)`` of the terrain (m)."""
        ny, nx = self.heights.shape
        return (float(self.origin[0]), float(self.origin[1]),
                float(self.origin[0] + (nx - 1) * self.spacing),
                float(self.origin[1] + (ny - 1) * self.spacing))

    @cached_property
    def vertices(self) -> np.ndarray:
        """``(ny * nx, 3)`` float64 mesh vertices, row-major over the height grid."""
        ny, nx = self.heights.shape
        jj, ii = np.meshgrid(np.arange(nx), np.arange(ny))
        return np.column_stack([self.origin[0] + jj.ravel() * self.spacing,
                                self.origin[1] + ii.ravel() * self.spacing,
                                self.heights.ravel()])

    @cached_property
    def faces(self) -> np.ndarray:
        """``(2 (ny-1)(nx-1), 3)`` int64 triangles, counter-clockwise seen from above."""
        ny, nx = self.heights.shape
        idx = np.arange(ny * nx).reshape(ny, nx)
        a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
        c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
        return np.concatenate([np.column_stack([a, b, d]), np.column_stack([a, d, c])])

    @cached_property
    def face_normals(self) -> np.ndarray:
        """``(F, 3)`` unit normals of the faces, pointing up (z > 0)."""
        v = self.vertices[self.faces]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    def height_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinearly interpolated height (close to, not exactly on, the triangle mesh)."""
        return bilinear(self.heights, self.origin, self.spacing, x, y)

    def albedo_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """True albedo ``(N, 3)`` float32 at world points ``(x, y)`` (1-D arrays)."""
        x = np.ascontiguousarray(x, np.float64).ravel()
        y = np.ascontiguousarray(y, np.float64).ravel()
        out = np.empty((len(x), 3), np.float32)
        bilinear_rgb(self.albedo, float(self.origin[0]), float(self.origin[1]),
                     float(self.texture_spacing), x, y, out)
        return out


def make_terrain(params: SimulationParams, extent: tuple[float, float, float, float],
                 rng: np.random.Generator) -> Terrain:
    """Generate a boulder field covering ``extent = (xmin, ymin, xmax, ymax)``.

    Parameters
    ----------
    params : SimulationParams
    extent : tuple of float
        The world rectangle to cover (m); the grids are snapped outwards to their spacing.
    rng : numpy.random.Generator
        The only source of randomness.

    Returns
    -------
    Terrain
    """
    xmin, ymin, xmax, ymax = extent
    if not (xmax > xmin and ymax > ymin):
        raise SeacolourError(f"extent must have xmax > xmin and ymax > ymin, got {extent!r}")
    h = params.grid_spacing
    nx = int(np.ceil((xmax - xmin) / h)) + 1
    ny = int(np.ceil((ymax - ymin) / h)) + 1
    origin = np.array([xmin, ymin], dtype=np.float64)
    shape = (ny, nx)

    # Large-scale relief: two octaves of smooth noise.
    relief_cells = params.relief_wavelength / h
    sand = params.relief_amplitude * fbm(rng, shape, (relief_cells, relief_cells / 2.5),
                                         (0.85, 0.5)) / np.hypot(0.85, 0.5)

    boulders, boulder_top = _boulders(params, origin, shape, sand, rng)
    rock = boulder_top > sand + 0.005  # where a boulder stands proud of the sand
    base = np.maximum(sand, boulder_top)

    # Rugosity: brown-ish multi-octave roughness, rougher on rock than on sand.
    waves = [w / h for w in params.rugosity_wavelengths]
    amps = np.asarray(params.rugosity_wavelengths) / max(params.rugosity_wavelengths)
    rough = fbm(rng, shape, waves, amps)
    rough *= params.rugosity_amplitude / max(rough.std(), 1e-12)
    heights = base + rough * np.where(rock, 2.0, 1.0)

    rock_cover = _cv2().GaussianBlur(rock.astype(np.float32), (0, 0), 1.0)
    low, high = params.top_crust_height
    top_cover = rock_cover * _smoothstep(base - sand, low, high).astype(np.float32)
    albedo = _albedo(params, origin, h, rock_cover, top_cover, (xmax - xmin, ymax - ymin),
                     rng)
    return Terrain(origin, h, heights, params.texture_spacing, albedo, boulders)


def _boulders(params: SimulationParams, origin: np.ndarray, shape: tuple[int, int],
              sand: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Place boulders; returns their ``(K, 4)`` table and the upper envelope of their tops."""
    ny, nx = shape
    h = params.grid_spacing
    area = (nx - 1) * (ny - 1) * h * h
    count = int(rng.poisson(params.boulder_density * area))
    rmin, rmax = params.boulder_radius
    top = np.full(shape, -np.inf)
    table = np.zeros((count, 4))
    for k in range(count):
        # log-uniform radius: many small stones, few large boulders
        radius = rmin * (rmax / rmin) ** rng.uniform()
        height = min(params.boulder_height_max, radius * rng.uniform(0.45, 0.9))
        cx = origin[0] + rng.uniform(0, (nx - 1) * h)
        cy = origin[1] + rng.uniform(0, (ny - 1) * h)
        elong = rng.uniform(0.65, 1.0)
        angle = rng.uniform(0, np.pi)
        lobes = rng.uniform(0, 2 * np.pi, size=2)
        reach = radius * 1.25
        j0, j1 = (max(0, int((cx - reach - origin[0]) / h)),
                  min(nx, int((cx + reach - origin[0]) / h) + 2))
        i0, i1 = (max(0, int((cy - reach - origin[1]) / h)),
                  min(ny, int((cy + reach - origin[1]) / h) + 2))
        if j0 >= j1 or i0 >= i1:
            continue
        xx, yy = np.meshgrid(origin[0] + np.arange(j0, j1) * h,
                             origin[1] + np.arange(i0, i1) * h)
        dx, dy = xx - cx, yy - cy
        u = (dx * np.cos(angle) + dy * np.sin(angle)) / radius
        v = (-dx * np.sin(angle) + dy * np.cos(angle)) / (radius * elong)
        theta = np.arctan2(v, u)
        # irregular outline: a few low-order lobes on the radius
        rho = np.hypot(u, v) / (1 + 0.12 * np.sin(3 * theta + lobes[0])
                                + 0.07 * np.sin(5 * theta + lobes[1]))
        ci = min(ny - 1, max(0, int(round((cy - origin[1]) / h))))
        cj = min(nx - 1, max(0, int(round((cx - origin[0]) / h))))
        # rounded dome sunk a little into the sand, so its foot meets the seafloor
        dome = np.where(rho < 1, 1.1 * np.clip(1 - rho ** 2, 0, 1) ** 0.75 - 0.1, -np.inf)
        surface = sand[ci, cj] + height * dome
        top[i0:i1, j0:j1] = np.maximum(top[i0:i1, j0:j1], surface)
        table[k] = (cx, cy, radius, height)
    return table, top


def _albedo(params: SimulationParams, origin: np.ndarray, grid_spacing: float,
            rock_cover: np.ndarray, top_cover: np.ndarray, size: tuple[float, float],
            rng: np.random.Generator) -> np.ndarray:
    """The albedo raster: materials from procedural noise, fine texture, grey on average."""
    ts = params.texture_spacing
    tx = int(np.ceil(size[0] / ts)) + 1
    ty = int(np.ceil(size[1] / ts)) + 1
    shape = (ty, tx)
    cells = 1.0 / ts  # texels per metre

    cv2 = _cv2()
    # Rock cover at the texels: texel [i, j] and grid sample [i, j] share the origin, so
    # texel (j, i) is at grid coordinates (j, i) * ts / grid_spacing (bilinear).
    scale = ts / grid_spacing

    def at_texels(cover: np.ndarray) -> np.ndarray:
        out = cv2.warpAffine(cover.astype(np.float32),
                             np.array([[scale, 0, 0], [0, scale, 0]], np.float64), (tx, ty),
                             flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                             borderMode=cv2.BORDER_REPLICATE)
        return np.clip(out, 0, 1, out=out)

    rock = at_texels(rock_cover)

    def noise(*wavelengths_m: float) -> np.ndarray:
        amps = np.asarray(wavelengths_m) ** 0.5  # fine octaves weaker than coarse ones
        return _normalise(fbm(rng, shape, [w * cells for w in wavelengths_m], amps))

    def rgb(values) -> np.ndarray:
        return np.asarray(values, np.float32)

    colour = np.empty((ty, tx, 3), np.float32)
    # Sand: grainy, with a little medium-scale variation.
    grain = noise(0.015, 0.03, 0.06)
    sand_shade = 1 + 0.12 * noise(0.15, 0.4) + 0.14 * grain
    colour[:] = rgb(SAND) * sand_shade[..., None]
    # Dark patches (sediment, shadows of weed) on the sand.
    dark = _smoothstep(noise(0.5, 1.2), 1.0, 1.4)
    colour += (rgb(DARK) - colour) * (dark * (1 - rock))[..., None]
    # Rock: mottled grey, with pink coralline crusts.
    mottle = 1 + 0.25 * noise(0.02, 0.05, 0.15)
    rock_colour = rgb(ROCK) * mottle[..., None]
    crust = _smoothstep(noise(0.1, 0.3), 0.6, 1.0)[..., None]
    rock_colour += (rgb(CORALLINE) * mottle[..., None] - rock_colour) * crust
    colour += (rock_colour - colour) * rock[..., None]
    # Green algae: large blobs, preferring rock.
    algae = _smoothstep(noise(0.3, 0.8) + 0.8 * rock, 1.0, 1.5)
    algae_colour = rgb(ALGAE) * (1 + 0.3 * noise(0.02, 0.04))[..., None]
    colour += (algae_colour - colour) * algae[..., None]
    # Reddish sponges: small, sharp-edged blobs anywhere.
    sponge = _smoothstep(noise(0.08, 0.2), 1.9, 2.2)
    sponge_colour = rgb(SPONGE) * (1 + 0.2 * grain)[..., None]
    colour += (sponge_colour - colour) * sponge[..., None]
    # Red crusts on boulder tops (preset "biased"); drawn only when asked for, so the
    # other presets keep their random stream and scene.
    if params.top_crust > 0:
        crust_cover = params.top_crust * at_texels(top_cover)
        crust_colour = rgb(SPONGE) * (1 + 0.2 * noise(0.03, 0.08))[..., None]
        colour += (crust_colour - colour) * crust_cover[..., None]
    # Fine speckle over everything: the texture SIFT will match.
    colour *= (1 + 0.18 * noise(0.012, 0.025))[..., None]

    # Grey on average: scale each channel to the same mean; clipping to physical albedo
    # shifts the mean a little, so iterate.
    for _ in range(4):
        colour *= (params.albedo_mean / colour.reshape(-1, 3).mean(axis=0, dtype=np.float64)
                   ).astype(np.float32)
        np.clip(colour, 0.005, 0.98, out=colour)
    return colour


def survey_terrain(terrain: Terrain, params: SimulationParams,
                   rng: np.random.Generator) -> Terrain:
    """The terrain as an imperfect reconstruction sees it: the survey's ``mesh.ply``.

    The true heights smoothed by a Gaussian of sigma ``mesh_smoothing`` (m), kept on every
    ``mesh_decimation``-th grid sample (the smoothing also keeps that from aliasing), plus
    ``mesh_noise`` (m, standard deviation) of smooth height noise, ``mesh_noise_wavelength``
    apart. Same origin and albedo; the grid spacing grows with the decimation. Returns
    ``terrain`` itself when all three are zero (or one).
    """
    if params.mesh_smoothing == 0 and params.mesh_decimation == 1 and params.mesh_noise == 0:
        return terrain
    heights = terrain.heights
    if params.mesh_smoothing > 0:
        heights = _cv2().GaussianBlur(heights, (0, 0), params.mesh_smoothing / terrain.spacing,
                                      borderType=_cv2().BORDER_REFLECT)
    step = params.mesh_decimation
    heights = np.array(heights[::step, ::step], np.float64)
    spacing = terrain.spacing * step
    if params.mesh_noise > 0:
        noise = lattice_noise(rng, heights.shape, params.mesh_noise_wavelength / spacing)
        heights += params.mesh_noise * noise.astype(np.float64)
    return Terrain(terrain.origin, spacing, heights, terrain.texture_spacing, terrain.albedo,
                   terrain.boulders)
