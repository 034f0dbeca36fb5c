"""Beyond the paper: calibrate water and lights from cross-view constraints (mode ``multiview``).

The paper's correction (Sec. III-E) assumes that at every pixel and every range the scene
is grey on average; strongly coloured material at a biased range (red crusts on boulder
tops, seen from closer) breaks it, and ``a(u, v) exp(-b d) + c`` absorbs only part of the
lighting of strobes mounted off the camera. The SfM model gives what the paper does not
use: the *same surface point seen from several images* at different ranges and pixel
positions, whose reflectance must agree whatever its colour. This module fits, per channel
λ, a physical image-formation model to those correspondences::

    I_ij = G_j R_i A(u, v) [Σ_k P_k β(θ_k) w_k exp(-b r_k) + E_j f(n)] exp(-b d_ij)
           + B (1 - exp(-κ d_ij))
    w_k  = cos_k / r_k²,   f(n) = s max(0, n·up) + (1 - s) (1 + n·up) / 2

for surface point ``i`` seen in view ``j`` at pixel ``(u, v)`` and range ``d_ij``:

* ``R_i`` its reflectance (free, one per point: no grey-world assumption);
* ``A`` a smooth illumination and vignetting map over the image (bilinear on a coarse grid,
  with a second-difference smoothness prior);
* ``b(λ)`` the water's attenuation shared by all pixels (Eq. 3, along both light paths);
* ``G_j`` the view's exposure gain (log gains sum to zero). The strobe term fixes the
  inverse-square fall-off, but not the attenuation: in a survey that looks straight down,
  ``b d`` is nearly a view term (the altitude) plus a point term (the relief) plus a pixel
  term (the obliquity), which the gains, the reflectances and the map absorb (a simulated
  nadir survey fitted its 1% noise as well with ``b`` = -0.05 as with the true 0.12 /m).
  So the log gains are kept uncorrelated with the views' mean range, as
  :mod:`seacolour.exposure` keeps its range-constrained gains: ``b`` comes from how
  brightness follows range between views, the gains take the rest (an auto-exposure that
  follows the altitude biases ``b``; nothing in the images can tell the two apart);
* the strobes ``k`` of a :class:`Rig`: inverse square and attenuation along the light path
  ``r_k``, the cosine of incidence from the surface normal, a relative power ``P_k(λ)``
  (``P_0 = 1``: the first strobe's level is in ``A``) and a beam profile ``β(θ)``, a free
  smooth function of the angle off the strobe's axis (piecewise linear in the log domain
  on :data:`BEAM_KNOTS`, ``β(0) = 1``, with a second-difference smoothness prior) that
  replaces the ``cos^p`` of older models (those still load and correct as before);
* ambient, downwelling light (the paper's Sec. III names it as future work): a per-view
  strength ``E_j(λ)`` times ``f(n)``, a blend (:data:`AMBIENT_DIRECT`) of directional
  light from ``up`` and an isotropic upper hemisphere (whose irradiance on a surface tilted
  by θ is ``(1 + cos θ) / 2``). ``up`` is the survey's mean viewing direction reversed (the
  SfM frame has no gravity; a downward-looking survey views along it on average), turned
  into each view's camera frame;
* a backscatter term ``B`` rising with range at rate ``κ``.

``lighting`` picks the terms: ``"strobes"`` (no ambient), ``"sun"`` (no strobes: a sunlit
survey as in Sea-thru's model, attenuation and backscatter per channel; the view's sunlight
strength and its exposure are then one factor), ``"both"``, or ``"auto"``: both are fitted
and a term whose share of the light, or whose gain in agreement across views, is below
:data:`NEGLIGIBLE_SHARE` is dropped, the reason recorded in :attr:`MultiviewFit.notes`.

Fit (per channel): in the log domain the model is linear in ``log R_i``, the log
illumination nodes and the log gains; ``b``, the strobe powers, the beam profile and the
ambient strengths enter through the log of the light sum, which is linearised (Gauss-Newton,
damped). The reflectances are eliminated per point (variable projection), leaving a small
normal system, solved by iteratively reweighted least squares, Huber first and then, in the
later iterations, no weight at all beyond 4.685 robust standard deviations (Tukey's cut-off),
so that marine snow, fish, glints, shadows and misregistrations lose all weight.
Observations at grazing incidence (normal unreliable) are left out; :class:`SurfaceObserver`
also leaves out those at depth edges. The per-view gains of the three channels are pooled
(exposure is colour-neutral) and the channels refitted with them. The backscatter of each
channel and the rig's strobe offset and tilt are found by 1-D searches on the robust
residual scale. The normals' smoothing (:data:`NORMAL_SCALES`) is chosen on
correspondences the fit does not use, the survey's SfM tracks: each candidate, with its
own rig, corrects the tracks' observations as the correction would (grazing views too),
and the lowest inconsistency index wins (the variance of a track's views over the total,
as :mod:`seacolour.evaluate` and ``--mode auto`` score; the fit's robust scale on its own
points chose 4% on a simulated 3 cm-noisy mesh, where the tracks' 16% corrects it to a
mesh index of 0.039 against 0.061, because it discounts the few grazing views that a noisy
normal ruins). Without tracks the robust scale on the fit's points decides. The global
colour balance is then grey world on the fitted
reflectances (target mean and standard deviation, Eq. 13-14), the only place the grey-world
assumption remains.

Correction (:func:`correct_multiview`): from the range map and the camera rays each pixel
has its 3D point and surface normal in the camera frame, hence every term of the model;
``R = (I - B (1 - exp(-κ d))) / (G A L)`` is balanced to the target. Pixels at depth
discontinuities take the range (hence the lighting) of their surroundings, so that a mesh
silhouette a few pixels off leaves no halo.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from seacolour.errors import SeacolourError
from seacolour.fit import check_target
from seacolour.geometry import ViewCuller, clean_footprint, sample_bilinear, sample_surface_points
from seacolour.pointstats import PointStats, inconsistency_index
from seacolour.rangemap import depth_edges, inpaint_ranges, refill_ranges
from seacolour.sfm.model import View

if TYPE_CHECKING:
    from seacolour.correspondence import Tracks

__all__ = [
    "AMBIENT_DIRECT",
    "BEAM_KNOTS",
    "LIGHTINGS",
    "MIN_SCORING_TRACKS",
    "NEGLIGIBLE_SHARE",
    "NORMAL_SCALES",
    "NORMAL_SMOOTHING",
    "MultiviewFit",
    "Observations",
    "Rig",
    "SurfaceObserver",
    "correct_multiview",
    "fit_multiview",
    "read_rig",
    "reflectance_image",
    "smooth_normals",
]

DEFAULT_GRID = (12, 9)  # illumination nodes across x (u) and y (v)
DEFAULT_KAPPA = 0.8  # 1/m: backscatter saturates over a metre or two
_MIN_COS = 0.05  # incidence cosines below this are grazing: the normal is unreliable there
_MIN_VIEW_COS = 0.2  # observations seen this obliquely (> 78 deg) are left out of the fit
_HUBER = 1.345
_TUKEY = 4.685
_SEARCH_POINTS = 6000  # points used while searching backscatter and rig offsets

NORMAL_SMOOTHING = 0.01
"""Gaussian smoothing of the surface's tangents before the normals are taken, as a share of
the image's longer side: a mesh's triangles are larger than a pixel, and normals taken
pixel by pixel from its ray-cast range map jump at every edge, so dividing out the
Lambertian term printed the triangles into the image as bright and dark facets. The least
smoothing :func:`fit_multiview` chooses (:data:`NORMAL_SCALES`), and that of models saved
before it chose."""

NORMAL_SCALES = (NORMAL_SMOOTHING, 0.02, 0.04, 0.08, 0.16)
"""The normal smoothings (shares of the image's longer side) :func:`fit_multiview` chooses
from: the one whose normals make the views agree best on the survey's SfM tracks (else on
the fit's own points). A mesh is only as good as its reconstruction: noisy (a few cm of
height noise over a few dm) its normals tilt by tens of degrees and the Lambertian term
adds that noise to every correction, while a sharp mesh's boulders lose their shading when
smoothed. Which applies is measured on the
correspondences, not assumed."""

BEAM_KNOTS = np.arange(0.0, 81.0, 10.0)
"""Angles off a strobe's axis (degrees) at which the log beam profile is a free value
(linear in between, held beyond the last). Ten degrees resolve a reflector's ring and soft
edge; survey strobes light the camera's field with the inner 60-70 degrees of their beam."""

BEAM_SMOOTHNESS = 1e-4
"""Weight, per observation, of the beam profile's second-difference prior (log units per
knot²): a reflector's profile bends over tens of degrees, not from knot to knot."""

BEAM_RIDGE = 0.1
"""Pull of the log beam profile to ``cos^p`` and of the strobes' log powers to equal, per
unit of :data:`BEAM_SMOOTHNESS`."""

AMBIENT_DIRECT = 0.5
"""Share of the downwelling light that comes from straight above (``max(0, n·up)``); the rest
is isotropic over the upper hemisphere (``(1 + n·up) / 2``). Under water sunlight is
scattered into a broad cone about the vertical: half and half is between the two limits."""

LIGHTINGS = ("auto", "strobes", "sun", "both")

NEGLIGIBLE_SHARE = 0.03
"""``lighting="auto"``: the strobes are dropped where they give less than this share of the
light at the median observation in every channel; the ambient term where its share is below
it in every channel, or where it lowers the inconsistency index of the SfM tracks (scoring
rows, corrected with and without it; the mean of the channels) by less than this fraction
(it can take a part of the strobes' light, which it then does not explain better); without
:data:`MIN_SCORING_TRACKS` tracks, where it lowers the disagreement across views on the
fit's points by less than this fraction in every channel."""

_GAIN_RIDGE = 1e-4  # weak pull of each log gain to 0 (views without overlap stay at 1)
_AMBIENT_POOL = 0.05  # pull of each view's ambient strength to the survey's, per view's data
_DAMPING = 0.05  # Levenberg-Marquardt damping of the nonlinear light parameters

ILLUMINATION_RIDGE = 0.1
"""With the physical light model, pull of each illumination node to 0 (log), as a share of a
node's mean data. The strobes' beam and powers change the light across the image almost as
a free map does (only their parallax tells them apart), so a free map would take their
part and leave them unidentified; the map keeps what the physical terms leave (the lens's
vignetting, radial about the optical axis, goes mostly into the beam profile, whose angle
off the strobe's axis is close to the ray's)."""


# --------------------------------------------------------------------------------------
# The strobe rig
# --------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Rig:
    """Strobes in the camera frame (x right, y down, z forward; metres when the SfM is).

    Attributes
    ----------
    positions : numpy.ndarray
        ``(K, 3)`` strobe positions.
    axes : numpy.ndarray
        ``(K, 3)`` unit beam axes.
    beam_exponent : float
        Beam fall-off ``cos(angle from axis) ** p`` of models without a fitted beam profile
        (and the profile's starting point).
    """

    positions: np.ndarray
    axes: np.ndarray
    beam_exponent: float = 2.0

    def __post_init__(self) -> None:
        pos = np.asarray(self.positions, dtype=np.float64)
        axes = np.asarray(self.axes, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[1] != 3 or len(pos) < 1 or axes.shape != pos.shape:
            raise SeacolourError(f"positions and axes must be (K, 3) arrays with K >= 1, got "
                                 f"{pos.shape} and {axes.shape}")
        if not (np.isfinite(pos).all() and np.isfinite(axes).all()):
            raise SeacolourError("rig positions and axes must be finite")
        norm = np.linalg.norm(axes, axis=1, keepdims=True)
        if (norm <= 0).any():
            raise SeacolourError("rig axes must be non-zero vectors")
        p = float(self.beam_exponent)
        if not (math.isfinite(p) and 0 <= p <= 50):
            raise SeacolourError(f"beam_exponent must be in [0, 50], got {self.beam_exponent!r}")
        object.__setattr__(self, "positions", pos)
        object.__setattr__(self, "axes", axes / norm)
        object.__setattr__(self, "beam_exponent", p)

    @classmethod
    def symmetric(cls, offset: float, tilt_deg: float = 0.0, beam_exponent: float = 2.0
                  ) -> Rig:
        """Two strobes at ``(±offset, 0, 0)``, aimed forward and tilted inwards."""
        t = math.radians(tilt_deg)
        return cls(np.array([[offset, 0.0, 0.0], [-offset, 0.0, 0.0]]),
                   np.array([[-math.sin(t), 0.0, math.cos(t)], [math.sin(t), 0.0, math.cos(t)]]),
                   beam_exponent)

    def to_dict(self) -> dict:
        return {"strobes": [{"position": p.tolist(), "axis": a.tolist()}
                            for p, a in zip(self.positions, self.axes, strict=True)],
                "beam_exponent": self.beam_exponent}

    @classmethod
    def from_dict(cls, data: dict) -> Rig:
        strobes = data["strobes"]
        return cls(np.array([s["position"] for s in strobes], dtype=np.float64),
                   np.array([s["axis"] for s in strobes], dtype=np.float64),
                   float(data.get("beam_exponent", 2.0)))


def read_rig(path: str | os.PathLike) -> Rig:
    """A rig file: JSON ``{"strobes": [{"position": [x, y, z], "axis": [x, y, z]}, ...],
    "beam_exponent": p}`` in the camera frame (x right, y down, z forward).

    Raises
    ------
    ValueError
        Unreadable file or bad values; the message names the file.
    """
    path = Path(path)
    try:
        return Rig.from_dict(json.loads(path.read_text()))
    except FileNotFoundError:
        raise SeacolourError(f"{path}: no such rig file") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise SeacolourError(f"{path}: not a rig file ({exc})") from None


@njit(cache=True, nogil=True)
def _strobe_geometry(x, n, positions, axes, min_cos, weight, along, reach):
    """For a surface point ``x`` with normal ``n`` (camera frame), each strobe's
    ``w_k = cos / r_k²`` into ``weight``, the cosine of the angle off its axis into
    ``along`` and its distance ``r_k`` into ``reach``."""
    for s in range(positions.shape[0]):
        r2 = 0.0
        for k in range(3):
            r2 += (x[k] - positions[s, k]) ** 2
        r = math.sqrt(r2)
        cos_axis = 0.0
        facing = 0.0
        for k in range(3):
            unit = (x[k] - positions[s, k]) / r
            cos_axis += unit * axes[s, k]
            facing -= unit * n[k]
        weight[s] = max(facing, min_cos) / r2
        along[s] = cos_axis
        reach[s] = r


@njit(cache=True, nogil=True)
def _beam(cos_axis, p, knots, profile):
    """Beam factor at ``cos_axis``: ``cos^p`` without knots, else ``exp`` of the log profile
    (piecewise linear in degrees off the axis, held beyond the last knot); 0 behind."""
    if cos_axis <= 0.0:
        return 0.0
    if knots.shape[0] == 0:
        return cos_axis * cos_axis if p == 2.0 else cos_axis ** p
    theta = math.degrees(math.acos(min(cos_axis, 1.0)))
    last = knots.shape[0] - 1
    if theta >= knots[last]:
        return math.exp(profile[last])
    j = 0
    while theta > knots[j + 1]:
        j += 1
    t = (theta - knots[j]) / (knots[j + 1] - knots[j])
    return math.exp((1.0 - t) * profile[j] + t * profile[j + 1])


@njit(cache=True, nogil=True)
def _strobe_light(x, n, positions, axes, p, min_cos, weight, reach):
    """``w_k = beam cos / r_k²`` (``cos^p`` beam) into ``weight``, ``r_k`` into ``reach``."""
    along = np.empty(positions.shape[0])
    empty = np.empty(0)
    _strobe_geometry(x, n, positions, axes, min_cos, weight, along, reach)
    for s in range(positions.shape[0]):
        weight[s] *= _beam(along[s], p, empty, empty)


@njit(cache=True, nogil=True)
def _geometry_kernel(points, normals, positions, axes, min_cos, w, along, r):
    for i in range(points.shape[0]):
        _strobe_geometry(points[i], normals[i], positions, axes, min_cos, w[:, i], along[:, i],
                         r[:, i])


def _geometry(points: np.ndarray, normals: np.ndarray, rig: Rig
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per strobe ``w_k = cos / r²``, the cosine off its axis and ``r_k``, each ``(K, M)``."""
    w = np.empty((len(rig.positions), len(points)))
    along, r = np.empty_like(w), np.empty_like(w)
    _geometry_kernel(np.ascontiguousarray(points, dtype=np.float64),
                     np.ascontiguousarray(normals, dtype=np.float64), rig.positions, rig.axes,
                     _MIN_COS, w, along, r)
    return w, along, r


def _light(points: np.ndarray, normals: np.ndarray, rig: Rig
           ) -> tuple[np.ndarray, np.ndarray]:
    """Per strobe ``w_k = beam cos / r²`` (``cos^p`` beam) and ``r_k``, ``(K, M)``."""
    w, along, r = _geometry(points, normals, rig)
    p = rig.beam_exponent
    w *= np.where(along > 0, np.maximum(along, 0.0) ** p, 0.0)
    return w, r


def _beam_basis(along: np.ndarray, knots: np.ndarray) -> np.ndarray:
    """``(K, M, J)`` hat-function weights of each strobe's angle off axis on the knots
    (rows of zeros behind a strobe): ``log β = basis @ profile``."""
    theta = np.degrees(np.arccos(np.clip(along, -1.0, 1.0)))
    pos = np.interp(theta, knots, np.arange(len(knots), dtype=np.float64))
    j0 = np.clip(np.floor(pos).astype(np.int64), 0, len(knots) - 2)
    t = pos - j0
    out = np.zeros((*along.shape, len(knots)))
    np.put_along_axis(out, j0[..., None], (1.0 - t)[..., None], axis=-1)
    np.put_along_axis(out, j0[..., None] + 1, t[..., None], axis=-1)
    out[along <= 0] = 0.0
    return out


def cos_profile(p: float, knots: np.ndarray = BEAM_KNOTS) -> np.ndarray:
    """The log beam profile of ``cos^p`` at the knots (a profile's starting point)."""
    return p * np.log(np.cos(np.radians(np.asarray(knots, dtype=np.float64))))


def ambient_factor(normals: np.ndarray, up: np.ndarray) -> np.ndarray:
    """``f(n)`` of the ambient term for unit normals ``(..., 3)`` and ``up`` (same frame)."""
    c = np.clip(np.sum(normals * up, axis=-1), -1.0, 1.0)
    return AMBIENT_DIRECT * np.maximum(c, 0.0) + (1.0 - AMBIENT_DIRECT) * 0.5 * (1.0 + c)


# --------------------------------------------------------------------------------------
# Correspondences
# --------------------------------------------------------------------------------------

_DEFAULT_UP = np.array([0.0, 0.0, -1.0])  # against the optical axis: a camera looking down


@dataclass(eq=False)
class Observations:
    """Surface points seen in images: one row per (point, view).

    Attributes
    ----------
    point : numpy.ndarray
        ``(M,)`` int64 index of the surface point (or of the track, for scoring rows).
    uv : numpy.ndarray
        ``(M, 2)`` pixel coordinates (pixel centres at ``j + 0.5``).
    xc : numpy.ndarray
        ``(M, 3)`` the point in the camera frame of the view.
    nc : numpy.ndarray
        ``(M, 3)`` its unit surface normal in that frame, facing the camera.
    intensity : numpy.ndarray
        ``(M, 3)`` linear RGB sampled there.
    view : numpy.ndarray, optional
        ``(M,)`` int64 index of the view (default: all 0, one view).
    up : numpy.ndarray, optional
        ``(M, 3)`` the ambient light's "up" in the view's camera frame (default: against
        the optical axis, ``(0, 0, -1)``).
    smoothed : numpy.ndarray, optional
        ``(M, K, 3)`` the normal smoothed by each of :data:`NORMAL_SCALES` (``nc`` is the
        first), for :func:`fit_multiview` to choose from; None: ``nc`` only.
    scoring : numpy.ndarray, optional
        ``(M,)`` bool: the row is a correspondence that scores the fit and is not fitted
        (an SfM track's observation, :class:`SurfaceObserver`); default all False.
    """

    point: np.ndarray
    uv: np.ndarray
    xc: np.ndarray
    nc: np.ndarray
    intensity: np.ndarray
    view: np.ndarray | None = None
    up: np.ndarray | None = None
    smoothed: np.ndarray | None = None
    scoring: np.ndarray | None = None

    def __post_init__(self) -> None:
        m = len(self.point)
        if self.view is None:
            self.view = np.zeros(m, np.int64)
        self.scoring = (np.zeros(m, bool) if self.scoring is None
                        else np.asarray(self.scoring, dtype=bool))
        if self.scoring.shape != (m,):
            raise SeacolourError(f"scoring must have shape ({m},), got {self.scoring.shape}")
        if self.up is None:
            self.up = np.tile(_DEFAULT_UP, (m, 1))
        if self.smoothed is not None and np.shape(self.smoothed) != (m, len(NORMAL_SCALES), 3):
            raise SeacolourError(f"smoothed must have shape ({m}, {len(NORMAL_SCALES)}, 3), "
                                 f"got {np.shape(self.smoothed)}")

    @classmethod
    def empty(cls) -> Observations:
        return cls(np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 3)),
                   np.zeros((0, 3)), np.zeros((0, 3), np.float32))

    def __len__(self) -> int:
        return len(self.point)

    @classmethod
    def concat(cls, parts: Sequence[Observations]) -> Observations:
        """One set of all the parts' rows; ``smoothed`` only where every part has it."""
        parts = [p for p in parts if len(p)] or [cls.empty()]
        smoothed = None if any(p.smoothed is None for p in parts) else np.concatenate(
            [p.smoothed for p in parts])
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in _FIELDS),
                   smoothed=smoothed, scoring=np.concatenate([p.scoring for p in parts]))

    def take(self, rows: np.ndarray) -> Observations:
        """The observations selected by ``rows`` (a mask or indices)."""
        return Observations(*(getattr(self, f)[rows] for f in _FIELDS),
                            smoothed=None if self.smoothed is None else self.smoothed[rows],
                            scoring=self.scoring[rows])

    def with_normals(self, scale: int) -> Observations:
        """The same observations with the normals of :data:`NORMAL_SCALES` ``[scale]``."""
        if self.smoothed is None:
            raise SeacolourError("these observations carry no smoothed normals")
        return replace(self, nc=np.ascontiguousarray(self.smoothed[:, scale]))


_FIELDS = ("point", "uv", "xc", "nc", "intensity", "view", "up")


@dataclass(eq=False)
class SurfaceObserver:
    """Samples, in each image the statistics pass reads, the surface points it sees.

    Build with :meth:`of`; call as ``observer(stem, image, ranges)``. Only the survey's
    registered views take part; the points are area-uniform samples of the mesh. Each
    observation's normal is the one the correction uses at that pixel
    (:func:`smooth_normals` of the range map: the mesh at the accuracy it is rendered
    with, so that fit and correction agree), the mesh face's where that is unknown;
    observations within :func:`seacolour.rangemap.depth_edges` of a depth discontinuity
    are left out (their range and normal are the least certain). :attr:`stems` numbers
    the views (:attr:`Observations.view`); :attr:`up` is the survey's mean viewing
    direction reversed (world frame), the ambient light's "up".

    With :attr:`tracks` (the SfM tracks of the same model as the views; an image's are
    found by its view's name), each image's observations also hold its tracks' fit part as
    scoring rows (:attr:`Observations.scoring`, points numbered after the surface points):
    feature matches that the mesh did not make, on which :func:`fit_multiview` chooses the
    normals and the lighting terms.
    """

    points: np.ndarray = field(repr=False)
    normals: np.ndarray = field(repr=False)
    views: dict[str, View] = field(repr=False)
    culler: object = field(repr=False)
    tolerance: float = 0.02
    stems: tuple[str, ...] = ()
    up: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]), repr=False)
    tracks: Tracks | None = field(default=None, repr=False)

    @classmethod
    def of(cls, vertices: np.ndarray, faces: np.ndarray, views: Sequence[View],
           n_points: int = 20000, seed: int = 0, tracks: Tracks | None = None
           ) -> SurfaceObserver:
        points, face = sample_surface_points(vertices, faces, n_points, seed)
        tri = vertices[faces[face]]
        normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
        views = list(views)
        return cls(points, normals, {v.stem: v for v in views}, ViewCuller(points),
                   stems=tuple(sorted(v.stem for v in views)), up=survey_up(views),
                   tracks=tracks)

    def __call__(self, stem: str, image: np.ndarray, ranges: np.ndarray | None
                 ) -> Observations:
        view = self.views.get(stem)
        if view is None or ranges is None:
            return Observations.empty()
        index, uv = self.culler.visible(view, ranges)
        x = self.points[index]
        dist = np.linalg.norm(x - view.centre, axis=1)
        clean = clean_footprint(ranges, uv, dist, self.tolerance)
        edges = depth_edges(ranges)
        row, col = _pixel_of(uv, ranges.shape)
        clean &= ~edges[row, col]
        index, uv, x, row, col = index[clean], uv[clean], x[clean], row[clean], col[clean]
        xc = x @ view.rotation.T + view.translation
        nc = self.normals[index] @ view.rotation.T
        nc[np.einsum("ij,ij->i", nc, xc) > 0] *= -1.0  # face the camera
        smoothed = np.repeat(nc[:, None, :], len(NORMAL_SCALES), axis=1)
        scales = None
        if (view.camera.height, view.camera.width) == ranges.shape:
            refilled = refill_ranges(ranges, edges=edges, keep_unknown=True)
            rays = view.camera.pixel_rays().astype(np.float32)
            scales = _smooth_normals_at(refilled, rays, NORMAL_SCALES)
            for k, normals in enumerate(scales):
                rendered = normals[row, col]
                known = np.isfinite(rendered).all(axis=1)
                smoothed[known, k] = rendered[known]
        number = self.stems.index(stem) if stem in self.stems else 0
        up = view.rotation @ self.up
        surface = Observations(index.astype(np.int64), uv, xc,
                               np.ascontiguousarray(smoothed[:, 0]),
                               sample_bilinear(image, uv).astype(np.float32),
                               np.full(len(index), number, np.int64),
                               np.tile(up, (len(index), 1)), smoothed)
        if self.tracks is None or scales is None:
            return surface
        return Observations.concat([surface, self._at_tracks(view, image, ranges, edges,
                                                             scales, number, up)])

    def _at_tracks(self, view: View, image: np.ndarray, ranges: np.ndarray,
                   edges: np.ndarray, scales: Sequence[np.ndarray], number: int,
                   up: np.ndarray) -> Observations:
        """The scoring rows of one image: its tracks' fit part where the range and every
        candidate normal are known, off depth edges (as the surface points)."""
        obs = self.tracks.in_image(view.name, "fit")
        uv = self.tracks.uv[obs]
        row, col = _pixel_of(uv, ranges.shape)
        d = sample_bilinear(ranges, uv)  # NaN next to an unknown range
        normals = np.stack([n[row, col] for n in scales], axis=1)
        keep = (d > 0) & ~edges[row, col] & np.isfinite(normals).all(axis=(1, 2))
        rays = np.column_stack([view.camera.cam_from_img(uv[keep]), np.ones(int(keep.sum()))])
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        normals = normals[keep]
        n = int(keep.sum())
        return Observations(len(self.points) + self.tracks.point[obs[keep]], uv[keep],
                            d[keep, None] * rays, np.ascontiguousarray(normals[:, 0]),
                            sample_bilinear(image, uv[keep]).astype(np.float32),
                            np.full(n, number, np.int64), np.tile(up, (n, 1)), normals,
                            scoring=np.ones(n, bool))


def _pixel_of(uv: np.ndarray, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Row and column of the pixel that holds each of ``uv`` (clamped into ``shape``)."""
    col = np.clip(np.floor(uv[:, 0]).astype(np.int64), 0, shape[1] - 1)
    row = np.clip(np.floor(uv[:, 1]).astype(np.int64), 0, shape[0] - 1)
    return row, col


def survey_up(views: Sequence[View]) -> np.ndarray:
    """The survey's mean viewing direction reversed (world frame, unit): the "up" of the
    ambient light where the SfM frame records no gravity."""
    axes = np.array([v.rotation[2] for v in views]) if len(views) else np.zeros((0, 3))
    mean = -axes.sum(axis=0)
    norm = float(np.linalg.norm(mean))
    return mean / norm if norm > 0 else np.array([0.0, 0.0, 1.0])


# --------------------------------------------------------------------------------------
# The fit
# --------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class MultiviewFit:
    """The calibrated image-formation model of a survey (module docstring).

    Attributes
    ----------
    height, width : int
        Image size.
    attenuation : numpy.ndarray
        ``(3,)`` water attenuation b(λ) (1/m when the SfM is metric).
    illumination : numpy.ndarray
        ``(GY, GX, 3)`` log illumination map nodes (bilinear over the image).
    backscatter : numpy.ndarray
        ``(3,)`` backscatter B(λ) at infinite range, image units.
    kappa : float
        Backscatter rate κ (1/m).
    rig : Rig
        The strobes (fitted or given; unused with ``lighting="sun"``).
    rig_fitted : bool
        Whether the rig's offset and tilt were fitted.
    reflectance_mean, reflectance_std : numpy.ndarray
        ``(3,)`` mean and standard deviation of the fitted reflectances over the surface
        points (in the units of :func:`reflectance_image`): the global grey-world balance.
    residual : numpy.ndarray
        ``(3,)`` robust scale (1.4826 MAD) of the log residuals: the disagreement across views
        that the model leaves, about a relative error.
    n_observations, n_points : int
        Correspondences behind the fit.
    lighting : {"strobes", "sun", "both"}
        The light terms of the model.
    strobe_power : numpy.ndarray, optional
        ``(K, 3)`` relative power of each strobe per channel (first row 1); None: all 1.
    beam_knots : numpy.ndarray, optional
        ``(J,)`` degrees off the strobe axis of the beam profile's nodes; None: the rig's
        ``cos^p`` beam (models saved before beam profiles were fitted).
    beam_profile : numpy.ndarray, optional
        ``(J, 3)`` log beam factor at the knots per channel (0 on the axis).
    views : tuple of str
        Image stems of the per-view terms below.
    view_gain : numpy.ndarray, optional
        ``(V,)`` exposure gain of each view relative to the exposures the images were
        divided by before the fit (geometric mean 1).
    ambient : numpy.ndarray, optional
        ``(V, 3)`` ambient (downwelling) light strength per view and channel, in the units of
        the strobe term (with ``lighting="sun"``: the whole light, exposure included).
    view_up : numpy.ndarray, optional
        ``(V, 3)`` the ambient light's "up" in each view's camera frame.
    notes : dict
        Why the lighting is what it is (``lighting="auto"``) and other fit decisions.
    normal_smoothing : float
        The normals' smoothing, share of the image's longer side (:func:`smooth_normals`):
        the fit's choice (:data:`NORMAL_SCALES`), which the correction uses too.
    """

    height: int
    width: int
    attenuation: np.ndarray
    illumination: np.ndarray
    backscatter: np.ndarray
    kappa: float
    rig: Rig
    rig_fitted: bool
    reflectance_mean: np.ndarray
    reflectance_std: np.ndarray
    residual: np.ndarray
    n_observations: int
    n_points: int
    lighting: str = "strobes"
    strobe_power: np.ndarray | None = None
    beam_knots: np.ndarray | None = None
    beam_profile: np.ndarray | None = None
    views: tuple[str, ...] = ()
    view_gain: np.ndarray | None = None
    ambient: np.ndarray | None = None
    view_up: np.ndarray | None = None
    notes: dict = field(default_factory=dict)
    normal_smoothing: float = NORMAL_SMOOTHING

    def __post_init__(self) -> None:
        for name in ("attenuation", "backscatter", "reflectance_mean", "reflectance_std",
                     "residual"):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != (3,) or not np.isfinite(value).all():
                raise SeacolourError(f"{name} must be 3 finite numbers, got {value!r}")
            object.__setattr__(self, name, value)
        grid = np.asarray(self.illumination, dtype=np.float64)
        if grid.ndim != 3 or grid.shape[2] != 3 or min(grid.shape[:2]) < 2 \
                or not np.isfinite(grid).all():
            raise SeacolourError("illumination must be a finite (GY, GX, 3) array with GX, "
                                 f"GY >= 2, got shape {grid.shape}")
        object.__setattr__(self, "illumination", grid)
        for name in ("height", "width"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise SeacolourError(f"{name} must be a positive integer, got {value!r}")
        if self.lighting not in ("strobes", "sun", "both"):
            raise SeacolourError(f"lighting must be 'strobes', 'sun' or 'both', got "
                                 f"{self.lighting!r}")
        k = len(self.rig.positions)
        v = len(self.views)
        object.__setattr__(self, "views", tuple(str(s) for s in self.views))
        for name, shape, positive in (("strobe_power", (k, 3), True),
                                      ("view_gain", (v,), True), ("ambient", (v, 3), False),
                                      ("view_up", (v, 3), False)):
            value = getattr(self, name)
            if value is None:
                continue
            value = np.asarray(value, dtype=np.float64)
            bad_sign = (value <= 0).any() if positive else (
                name != "view_up" and (value < 0).any())
            if value.shape != shape or not np.isfinite(value).all() or bad_sign:
                raise SeacolourError(f"{name} must be a finite {'positive ' if positive else ''}"
                                     f"array of shape {shape}, got {value!r}")
            object.__setattr__(self, name, value)
        if (self.beam_knots is None) != (self.beam_profile is None):
            raise SeacolourError("beam_knots and beam_profile go together (both or neither)")
        if self.beam_knots is not None:
            knots = np.asarray(self.beam_knots, dtype=np.float64)
            profile = np.asarray(self.beam_profile, dtype=np.float64)
            if knots.ndim != 1 or len(knots) < 2 or not (np.diff(knots) > 0).all() \
                    or knots[0] != 0 or knots[-1] >= 90 or profile.shape != (len(knots), 3) \
                    or not np.isfinite(profile).all():
                raise SeacolourError(f"beam_knots must increase from 0 to below 90 degrees and "
                                     f"beam_profile be finite (J, 3), got {knots!r}, "
                                     f"{profile.shape}")
            object.__setattr__(self, "beam_knots", knots)
            object.__setattr__(self, "beam_profile", profile)
        if not isinstance(self.notes, dict):
            raise SeacolourError(f"notes must be a dict, got {type(self.notes).__name__}")
        share = self.normal_smoothing
        if isinstance(share, bool) or not isinstance(share, (int, float)) \
                or not 0 <= share <= 0.5:
            raise SeacolourError(f"normal_smoothing must be a number in [0, 0.5], got {share!r}")
        object.__setattr__(self, "normal_smoothing", float(share))

    @property
    def has_strobes(self) -> bool:
        return self.lighting in ("strobes", "both")

    @property
    def has_ambient(self) -> bool:
        return self.lighting in ("sun", "both")

    def view_terms(self, stem: str | None) -> tuple[float, np.ndarray, np.ndarray]:
        """Exposure gain, ambient strength ``(3,)`` and up ``(3,)`` of the image ``stem``:
        its own where it took part in the fit, else gain 1 and the survey's median ambient
        and mean up."""
        if stem is not None and stem in self.views:
            i = self.views.index(stem)
            gain = 1.0 if self.view_gain is None else float(self.view_gain[i])
            ambient = np.zeros(3) if self.ambient is None else self.ambient[i]
            up = _DEFAULT_UP if self.view_up is None else self.view_up[i]
            return gain, ambient, up
        ambient = np.zeros(3) if self.ambient is None or not len(self.ambient) \
            else np.median(self.ambient, axis=0)
        up = _DEFAULT_UP
        if self.view_up is not None and len(self.view_up):
            mean = self.view_up.mean(axis=0)
            up = mean / max(float(np.linalg.norm(mean)), 1e-12)
        return 1.0, ambient, up

    def log_illumination(self) -> np.ndarray:
        """``(height, width, 3)`` float32 log illumination at every pixel centre (computed
        once: every image of the survey needs the same map)."""
        cached = self.__dict__.get("_log_illumination")
        if cached is None:
            h, w = self.height, self.width
            jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
            vals, (rows, cols) = _bilinear_weights(np.column_stack([jj.ravel(), ii.ravel()]),
                                                   h, w, self.illumination.shape[1::-1])
            cached = np.stack([np.bincount(rows, vals * self.illumination[..., ch].ravel()[cols],
                                           minlength=h * w) for ch in range(3)],
                              axis=1).reshape(h, w, 3).astype(np.float32)
            object.__setattr__(self, "_log_illumination", cached)
        return cached

    def to_header(self) -> tuple[dict, dict[str, np.ndarray]]:
        """The model file's ``multiview`` header entry and arrays (:mod:`seacolour.model`)."""
        header = {"attenuation": self.attenuation.tolist(),
                  "backscatter": self.backscatter.tolist(), "kappa": self.kappa,
                  "rig": self.rig.to_dict(), "rig_fitted": self.rig_fitted,
                  "reflectance_mean": self.reflectance_mean.tolist(),
                  "reflectance_std": self.reflectance_std.tolist(),
                  "residual": self.residual.tolist(), "observations": self.n_observations,
                  "points": self.n_points, "lighting": self.lighting,
                  "strobe_power": None if self.strobe_power is None
                  else self.strobe_power.tolist(),
                  "beam_knots": None if self.beam_knots is None else self.beam_knots.tolist(),
                  "beam_profile": None if self.beam_profile is None
                  else self.beam_profile.tolist(),
                  "views": list(self.views), "notes": self.notes,
                  "normal_smoothing": self.normal_smoothing}
        arrays = {"illumination": self.illumination}
        for name in ("view_gain", "ambient", "view_up"):
            value = getattr(self, name)
            if value is not None:
                arrays[f"multiview_{name}"] = value
        return header, arrays

    @classmethod
    def from_header(cls, header: dict, arrays: dict[str, np.ndarray], height: int,
                    width: int) -> MultiviewFit:
        """Inverse of :meth:`to_header`; headers written before strobe powers, beam profiles,
        ambient light, per-view gains and chosen normal smoothings give the model they
        described (``cos^p`` beam, :data:`NORMAL_SMOOTHING`)."""
        def optional(name: str):
            value = header.get(name)
            return None if value is None else np.array(value, dtype=np.float64)

        return cls(height=height, width=width, attenuation=np.array(header["attenuation"]),
                   illumination=arrays["illumination"],
                   backscatter=np.array(header["backscatter"]), kappa=float(header["kappa"]),
                   rig=Rig.from_dict(header["rig"]), rig_fitted=bool(header["rig_fitted"]),
                   reflectance_mean=np.array(header["reflectance_mean"]),
                   reflectance_std=np.array(header["reflectance_std"]),
                   residual=np.array(header["residual"]),
                   n_observations=int(header["observations"]), n_points=int(header["points"]),
                   lighting=str(header.get("lighting", "strobes")),
                   strobe_power=optional("strobe_power"), beam_knots=optional("beam_knots"),
                   beam_profile=optional("beam_profile"),
                   views=tuple(header.get("views") or ()),
                   view_gain=arrays.get("multiview_view_gain"),
                   ambient=arrays.get("multiview_ambient"),
                   view_up=arrays.get("multiview_view_up"),
                   notes=dict(header.get("notes") or {}),
                   normal_smoothing=header.get("normal_smoothing", NORMAL_SMOOTHING))

    def summary(self) -> dict:
        """JSON-able physical parameters (what ``inspect`` and the report show)."""
        channels = ("R", "G", "B")

        def per_channel(values) -> dict:
            return dict(zip(channels, np.asarray(values, dtype=float).tolist(), strict=True))

        out = {"attenuation": per_channel(self.attenuation),
               "backscatter": per_channel(self.backscatter),
               "kappa": self.kappa, "rig": self.rig.to_dict(), "rig_fitted": self.rig_fitted,
               "residual": per_channel(self.residual),
               "illumination_grid": list(self.illumination.shape[:2]),
               "observations": self.n_observations, "points": self.n_points,
               "lighting": self.lighting, "notes": self.notes,
               "normal_smoothing": self.normal_smoothing}
        if self.strobe_power is not None:
            out["strobe_power"] = [per_channel(p) for p in self.strobe_power]
        if self.beam_knots is not None:
            out["beam_profile"] = {"degrees": self.beam_knots.tolist(),
                                   **{c: np.exp(self.beam_profile[:, k]).tolist()
                                      for k, c in enumerate(channels)}}
        if self.ambient is not None and len(self.ambient):
            out["ambient"] = per_channel(np.median(self.ambient, axis=0))
        if self.view_gain is not None and len(self.view_gain):
            out["view_gain_spread"] = float(self.view_gain.max() / self.view_gain.min())
        return out


class _Problem:
    """The correspondences of one fit, with the pieces every solve reuses."""

    def __init__(self, obs: Observations, height: int, width: int, grid: tuple[int, int],
                 smoothness: float) -> None:
        import scipy.sparse as sp

        self.args = (height, width, grid, smoothness)
        _, self.point = np.unique(obs.point, return_inverse=True)
        self.view_ids, self.view = np.unique(obs.view, return_inverse=True)
        self.n_points = int(self.point.max()) + 1 if len(self.point) else 0
        self.n_views = len(self.view_ids)
        self.obs = obs
        self.intensity = obs.intensity.astype(np.float64)
        self.d = np.linalg.norm(obs.xc, axis=1)
        self.ambient = ambient_factor(obs.nc, obs.up)
        count = np.maximum(np.bincount(self.view, minlength=self.n_views), 1)
        self.view_range = np.bincount(self.view, self.d, minlength=self.n_views) / count
        m = len(obs)
        self.phi = sp.csr_matrix(_bilinear_weights(obs.uv, height, width, grid),
                                 shape=(m, grid[0] * grid[1]))
        self.group = sp.csr_matrix((np.ones(m), (self.point, np.arange(m))),
                                   shape=(self.n_points, m))
        self.views = sp.csr_matrix((np.ones(m), (np.arange(m), self.view)),
                                   shape=(m, self.n_views))
        self.penalty = smoothness * m * _second_differences(*grid)

    def subset(self, n_points: int, seed: int = 0) -> _Problem:
        """The same problem on a seeded random subset of the points (for searches)."""
        if self.n_points <= n_points:
            return self
        keep = np.random.default_rng(seed).choice(self.n_points, n_points, replace=False)
        return _Problem(self.obs.take(np.isin(self.point, keep)), *self.args)

    def light(self, rig: Rig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return _geometry(self.obs.xc, self.obs.nc, rig)


def _bilinear_weights(uv: np.ndarray, height: int, width: int, grid: tuple[int, int]):
    """Rows, columns and weights of the bilinear illumination basis at pixel coordinates."""
    gx, gy = grid
    fx = np.clip(uv[:, 0] / width, 0.0, 1.0) * (gx - 1)
    fy = np.clip(uv[:, 1] / height, 0.0, 1.0) * (gy - 1)
    x0 = np.clip(np.floor(fx).astype(np.int64), 0, gx - 2)
    y0 = np.clip(np.floor(fy).astype(np.int64), 0, gy - 2)
    ax, ay = fx - x0, fy - y0
    cols = np.stack([y0 * gx + x0, y0 * gx + x0 + 1, (y0 + 1) * gx + x0,
                     (y0 + 1) * gx + x0 + 1], axis=1).ravel()
    vals = np.stack([(1 - ax) * (1 - ay), ax * (1 - ay), (1 - ax) * ay, ax * ay],
                    axis=1).ravel()
    rows = np.repeat(np.arange(len(uv)), 4)
    return vals, (rows, cols)


def _second_differences(gx: int, gy: int) -> np.ndarray:
    rows = []
    for y in range(gy):
        for x in range(1, gx - 1):
            r = np.zeros(gx * gy)
            r[[y * gx + x - 1, y * gx + x, y * gx + x + 1]] = (1.0, -2.0, 1.0)
            rows.append(r)
    for x in range(gx):
        for y in range(1, gy - 1):
            r = np.zeros(gx * gy)
            r[[(y - 1) * gx + x, y * gx + x, (y + 1) * gx + x]] = (1.0, -2.0, 1.0)
            rows.append(r)
    d = np.array(rows) if rows else np.zeros((0, gx * gy))
    return d.T @ d


@dataclass(frozen=True)
class _Spec:
    """Which terms a channel solve fits."""

    strobes: bool = True
    ambient: bool = False  # the ambient term (fitted strengths unless sun-only)
    beam: bool = False  # the beam profile and the strobe powers (else cos^p, equal powers)
    gains: bool = False  # per-view log gains (sum zero)
    p: float = 2.0  # the cos^p beam, and the profile's start


@dataclass
class _ChannelFit:
    b: float
    alpha: np.ndarray
    rho: np.ndarray
    scale: float  # robust residual scale (1.4826 MAD): what the fit reports
    loss: float  # mean Huber loss / delta² at a fixed threshold delta: smooth, for searches
    log_power: np.ndarray | None = None  # (S,) with 0 first
    profile: np.ndarray | None = None  # (J,) log beam with 0 first
    gamma: np.ndarray | None = None  # (V,) log gains
    ambient: np.ndarray | None = None  # (V,) ambient strengths
    ambient_share: float = 0.0  # median share of the ambient term in the light


def _strobe_irradiance(light, b: float, log_power: np.ndarray, spec: _Spec,
                       basis: np.ndarray | None, profile: np.ndarray | None) -> np.ndarray:
    """``(K, M)`` each strobe's light at each observation: ``P_k β(θ_k) w_k exp(-b r_k)``
    (``light``: :func:`_geometry`'s ``w``, ``along``, ``r``; the beam from ``basis`` and the
    log ``profile`` with ``spec.beam``, else ``cos^p``)."""
    w, along, r = light
    if spec.beam:
        beam = np.exp(np.einsum("smj,j->sm", basis, profile)) * (along > 0)
    else:
        beam = np.where(along > 0, np.maximum(along, 0.0) ** spec.p, 0.0)
    return np.exp(log_power)[:, None] * beam * w * np.exp(-b * r)


def _solve_channel(prob: _Problem, intensity: np.ndarray,
                   light: tuple[np.ndarray, np.ndarray, np.ndarray], backscatter: float,
                   kappa: float, iterations: int, delta: float = 0.05, spec: _Spec = _Spec(),
                   gamma: np.ndarray | None = None, tukey: bool = True) -> _ChannelFit:
    """IRLS + damped Gauss-Newton fit of one channel for a given rig and backscatter.

    ``gamma``: fixed per-view log gains (else fitted when ``spec.gains``); ``tukey``: no
    weight beyond Tukey's cut-off in the later iterations (else Huber throughout: a smoother
    loss for searches).
    """
    import scipy.sparse as sp

    w, along, r = light
    m, v = len(prob.d), prob.n_views
    signal = intensity - backscatter * (1.0 - np.exp(-kappa * prob.d))
    lit = np.zeros(m, bool)
    if spec.strobes:
        lit |= (w * (along > 0)).sum(axis=0) > 0
    if spec.ambient:
        lit |= prob.ambient > 0
    good = (signal > 1e-5) & np.isfinite(signal) & lit
    y = np.log(np.where(good, signal, 1.0))
    weight = good.astype(np.float64)
    n_alpha = prob.phi.shape[1]
    n_strobes = w.shape[0]
    b = 0.1
    log_power = np.zeros(n_strobes)
    profile = cos_profile(spec.p) if spec.beam else None
    basis = _beam_basis(along, BEAM_KNOTS) if spec.strobes and spec.beam else None
    fit_gains = spec.gains and gamma is None
    gam = np.zeros(v) if gamma is None else np.asarray(gamma, dtype=np.float64)
    fit_ambient = spec.ambient and spec.strobes  # sun only: the gains are the strengths
    amb = np.ones(v) if spec.ambient else np.zeros(v)
    if fit_ambient:
        w0 = (w * np.where(along > 0, np.maximum(along, 0.0) ** spec.p, 0.0)).sum(axis=0)
        # start at a tenth of the light: Gauss-Newton then moves it either way
        amb[:] = 0.1 * float(np.median(w0[good])) / max(float(np.median(prob.ambient)), 1e-12)
    alpha = np.zeros(n_alpha)
    # With the physical light model (fitted beam and powers): the free map pulled to 0.
    physical = spec.strobes and spec.beam
    rho = np.zeros(prob.n_points)
    scale, loss, share = np.inf, np.inf, 0.0
    for it in range(iterations):
        dense, theta0 = [], []
        strobe_sum = np.zeros(m)
        strobe_r = np.zeros(m)
        if spec.strobes:
            e = _strobe_irradiance(light, b, log_power, spec, basis, profile)
            strobe_sum = e.sum(axis=0)
            strobe_r = (e * r).sum(axis=0)
        ambient = amb[prob.view] * prob.ambient if spec.ambient else np.zeros(m)
        total = np.maximum(strobe_sum + ambient, 1e-300)
        f = np.log(total)
        dense.append(-strobe_r / total - prob.d)  # d model / d b
        theta0.append(b)
        if spec.strobes and spec.beam:
            for k in range(1, n_strobes):
                dense.append(e[k] / total)
                theta0.append(log_power[k])
            along_knots = np.einsum("sm,smj->mj", e, basis) / total[:, None]
            for j in range(1, len(BEAM_KNOTS)):
                dense.append(along_knots[:, j])
                theta0.append(profile[j])
        n_light = len(dense)  # b and the light's parameters (the rest are linear)
        n_dense = len(dense)
        # Parameters: [illumination nodes | log gains | ambient strengths | b, log powers,
        # beam profile]; the sparse ones first.
        blocks = [prob.phi]
        start = {}
        offset = n_alpha
        theta_sparse = [np.zeros(n_alpha)]
        if fit_gains:
            blocks.append(prob.views)
            start["gains"] = offset
            offset += v
            theta_sparse.append(np.zeros(v))
        if fit_ambient:
            blocks.append(prob.views.multiply((prob.ambient / total)[:, None]).tocsr())
            start["ambient"] = offset
            offset += v
            theta_sparse.append(amb)
        start["dense"] = offset
        xv = sp.hstack(blocks[1:]).tocsr() if len(blocks) > 1 else None
        xd = np.column_stack(dense)
        theta_lin = np.concatenate([*theta_sparse, theta0])
        n = offset + n_dense
        # The model at the current parameters, less its linearisation there (Gauss-Newton).
        target = y - (f - b * prob.d) + xd @ theta_lin[offset:] \
            - (0.0 if fit_gains else gam[prob.view])
        if xv is not None:
            target += xv @ theta_lin[n_alpha:offset]
        target = np.where(good, target, 0.0)
        lhs, rhs, project = _normal_equations(prob.group, prob.phi, xv, xd, weight, target)
        per_point = np.asarray(prob.group @ weight).ravel()
        lhs[:n_alpha, :n_alpha] += prob.penalty + 1e-9 * m * np.eye(n_alpha)
        nonlinear = np.arange(offset + 1, offset + n_light)
        if physical:
            lhs[:n_alpha, :n_alpha] += ILLUMINATION_RIDGE * m / n_alpha * np.eye(n_alpha)
        if spec.strobes and spec.beam:
            j = len(BEAM_KNOTS)
            second = np.zeros((j - 2, j))
            for i in range(j - 2):
                second[i, i:i + 3] = (1.0, -2.0, 1.0)
            beam_rows = np.arange(offset + n_strobes, offset + n_light)
            # Smooth departures from the cos^p start: the beam and the free illumination
            # map change the light across the image almost alike (only the strobes'
            # parallax tells them apart), so what the data do not ask for stays cos^p.
            prior = BEAM_SMOOTHNESS * m * (second[:, 1:].T @ second[:, 1:]
                                           + BEAM_RIDGE * np.eye(j - 1))
            start_profile = cos_profile(spec.p)[1:]
            lhs[np.ix_(beam_rows, beam_rows)] += prior
            rhs[beam_rows] += prior @ start_profile
            power_rows = np.arange(offset + 1, offset + n_strobes)
            lhs[power_rows, power_rows] += BEAM_SMOOTHNESS * BEAM_RIDGE * m
        if fit_gains:
            g = np.arange(start["gains"], start["gains"] + v)
            # log gains sum to zero (a common factor is the reflectances'); a weak pull to 0
            # keeps views without overlap at 1; and they are uncorrelated with the views'
            # mean range (module docstring: else they take the attenuation)
            altitude = prob.view_range - prob.view_range.mean()
            spread = max(float(altitude @ altitude), 1e-12)
            lhs[np.ix_(g, g)] += m / v * (np.ones((v, v)) / v + _GAIN_RIDGE * np.eye(v)
                                          + 1e3 * np.outer(altitude, altitude) / spread)
        if fit_ambient:
            a = np.arange(start["ambient"], start["ambient"] + v)
            data = np.diag(lhs)[a]
            pool = _AMBIENT_POOL * float(np.median(data[data > 0])) if (data > 0).any() else 1.0
            lhs[np.ix_(a, a)] += pool * (np.eye(v) - np.ones((v, v)) / v) + 1e-12 * np.eye(v)
            # Downwelling light at the seafloor does not depend on the camera's height above
            # it: strengths that followed the views' mean range would take the attenuation.
            altitude = prob.view_range - prob.view_range.mean()
            lhs[np.ix_(a, a)] += 1e3 * pool * v * np.outer(altitude, altitude) / max(
                float(altitude @ altitude), 1e-12)
            nonlinear = np.concatenate([nonlinear, a])
        if len(nonlinear):
            damp = _DAMPING * np.maximum(np.diag(lhs)[nonlinear], 1e-12)
            lhs[nonlinear, nonlinear] += damp
            rhs[nonlinear] += damp * theta_lin[nonlinear]
        lhs += 1e-12 * np.eye(n)
        try:
            sol = np.linalg.solve(lhs, rhs)
        except np.linalg.LinAlgError:
            sol = np.linalg.lstsq(lhs, rhs, rcond=None)[0]
        fitted, rho = project(sol)
        res = target - fitted - rho[prob.point]
        alpha, b = sol[:n_alpha], float(sol[offset])
        if spec.strobes and spec.beam:
            log_power[1:] = sol[offset + 1:offset + n_strobes]
            profile = profile.copy()
            profile[1:] = sol[offset + n_strobes:offset + n_light]
        if fit_gains:
            gam = sol[start["gains"]:start["gains"] + v]
        if fit_ambient:
            amb = np.maximum(sol[start["ambient"]:start["ambient"] + v], 0.0)
            share = float(np.median((ambient / total)[good])) if good.any() else 0.0
        elif spec.ambient:
            share = 1.0
        # Points seen once carry no cross-view information: they fit exactly (res 0).
        multi = good & (per_point[prob.point] > weight + 1e-12)
        if not multi.any():
            break
        magnitude = np.abs(res[multi])
        scale = 1.4826 * float(np.median(magnitude))
        loss = float(np.where(magnitude <= delta, 0.5 * magnitude ** 2,
                              delta * (magnitude - 0.5 * delta)).mean()) / delta ** 2
        if not (scale > 0 and math.isfinite(scale)):
            break
        size = np.abs(res)
        weight = good * np.minimum(1.0, _HUBER * scale / np.maximum(size, 1e-12))
        if tukey and it + 1 >= max(2, iterations // 2):
            # Then no weight beyond Tukey's 4.685 robust standard deviations: specks of
            # marine snow, fish and glints are bright by a factor no lighting explains, and
            # even Huber's weight lets enough of them bend the fit.
            weight = weight * (size < _TUKEY * scale)
    return _ChannelFit(b, alpha, rho, scale, loss, log_power, profile,
                       gam if spec.gains else None, amb if spec.ambient else None, share)


def _normal_equations(group, xp, xv, xd: np.ndarray, weight: np.ndarray, target: np.ndarray):
    """The weighted least-squares system of ``target ~ [xp xv xd] theta + rho[point]`` with
    the per-point ``rho`` eliminated (variable projection).

    ``xp``: the illumination basis (sparse, but dense once summed per point), ``xv``: the
    per-view columns (sparse, and sparse per point; None without), ``xd``: a few dense
    columns. Each product is taken in the form that is cheap for it (sparse products with
    dense columns, or dense ones with hundreds of view columns, cost 10x more).

    Returns ``lhs``, ``rhs`` (``[xp xv xd]`` order) and ``project(theta) -> (x theta, rho)``.
    """
    import scipy.sparse as sp

    per_point = np.asarray(group @ weight).ravel()
    live = per_point > 0
    inv = np.where(live, 1.0 / np.where(live, per_point, 1.0), 0.0)
    w = sp.diags(weight)
    wp = (w @ xp).tocsr()
    wd = xd * weight[:, None]
    gp = (group @ wp).toarray()
    gd = np.asarray(group @ wd)
    gpi, gdi = gp * inv[:, None], gd * inv[:, None]
    sy = group @ (weight * target)
    syi = sy * inv
    a_pp = (xp.T @ wp).toarray() - gp.T @ gpi
    a_pd = np.asarray(xp.T @ wd) - gp.T @ gdi
    a_dd = xd.T @ wd - gd.T @ gdi
    r_p = wp.T @ target - gp.T @ syi
    r_d = wd.T @ target - gd.T @ syi
    np_, nd = xp.shape[1], xd.shape[1]
    if xv is None or xv.shape[1] == 0:
        lhs = np.block([[a_pp, a_pd], [a_pd.T, a_dd]])
        rhs = np.concatenate([r_p, r_d])

        def project(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            tp, td = theta[:np_], theta[np_:]
            return xp @ tp + xd @ td, (sy - gp @ tp - gd @ td) * inv

        return lhs, rhs, project
    wv = (w @ xv).tocsr()
    gv = (group @ wv).tocsr()
    gvi = (sp.diags(inv) @ gv).tocsr()
    a_vv = (xv.T @ wv).toarray() - (gv.T @ gvi).toarray()
    a_vp = (xv.T @ wp).toarray() - np.asarray(gvi.T @ gp)
    a_vd = np.asarray(xv.T @ wd) - np.asarray(gvi.T @ gd)
    lhs = np.block([[a_pp, a_vp.T, a_pd], [a_vp, a_vv, a_vd], [a_pd.T, a_vd.T, a_dd]])
    rhs = np.concatenate([r_p, wv.T @ target - gv.T @ syi, r_d])
    nv = xv.shape[1]

    def project_all(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tp, tv, td = theta[:np_], theta[np_:np_ + nv], theta[np_ + nv:np_ + nv + nd]
        return (xp @ tp + xv @ tv + xd @ td,
                (sy - gp @ tp - gv @ tv - gd @ td) * inv)

    return lhs, rhs, project_all

def _golden(func, lo: float, hi: float, steps: int) -> float:
    """Minimise a unimodal ``func`` on ``[lo, hi]`` by golden-section search."""
    g = (math.sqrt(5) - 1) / 2
    a, c = lo, hi
    x1, x2 = c - g * (c - a), a + g * (c - a)
    f1, f2 = func(x1), func(x2)
    for _ in range(steps):
        if f1 <= f2:
            c, x2, f2 = x2, x1, f1
            x1 = c - g * (c - a)
            f1 = func(x1)
        else:
            a, x1, f1 = x1, x2, f2
            x2 = a + g * (c - a)
            f2 = func(x2)
    return x1 if f1 <= f2 else x2


def fit_multiview(obs: Observations, height: int, width: int, *, rig: Rig | None = None,
                  fit_rig: bool | None = None, grid: tuple[int, int] = DEFAULT_GRID,
                  smoothness: float = 1e-3, kappa: float = DEFAULT_KAPPA,
                  fit_backscatter: bool = True, offset_bounds: tuple[float, float] = (0.0, 1.0),
                  tilt_bounds: tuple[float, float] = (0.0, 30.0), iterations: int = 8,
                  lighting: str = "auto", stems: Sequence[str] | None = None,
                  fit_beam: bool = True, fit_gains: bool = True,
                  normal_smoothing: float | None = None) -> MultiviewFit:
    """Fit water attenuation, illumination, backscatter, the lights and the per-view
    exposure gains to correspondences (module docstring).

    Parameters
    ----------
    obs : Observations
        Surface points seen in several images (from :class:`SurfaceObserver`).
    height, width : int
        Image size.
    rig : Rig, optional
        Known strobe positions and axes; by default a symmetric pair whose offset and tilt
        are fitted.
    fit_rig : bool, optional
        Fit the symmetric pair's offset and tilt (default: when no ``rig`` is given). A
        given rig's offset and tilt are the starting point.
    grid : (int, int)
        Illumination nodes across x and y (each >= 2).
    smoothness : float
        Weight of the illumination map's second-difference prior, per observation.
    kappa : float
        Backscatter rate (1/m).
    fit_backscatter : bool
        Fit B(λ) (else 0).
    offset_bounds, tilt_bounds : (float, float)
        Search ranges of the strobe offset (m) and inward tilt (degrees).
    iterations : int
        IRLS / Gauss-Newton iterations of each solve.
    lighting : {"auto", "strobes", "sun", "both"}
        The light terms (module docstring); ``auto`` fits both and drops one whose share of
        the light, or the ambient term whose gain in agreement across views, is below
        :data:`NEGLIGIBLE_SHARE` (which says how each is measured).
    stems : sequence of str, optional
        Image stems of the view numbers in ``obs.view`` (:attr:`SurfaceObserver.stems`),
        under which the per-view terms are stored; default the numbers themselves.
    fit_beam : bool
        Fit the beam profile and the strobes' relative powers (else the rig's ``cos^p`` and
        equal powers, the model of older versions).
    fit_gains : bool
        Fit a per-view exposure gain.
    normal_smoothing : float, optional
        The normals' smoothing, one of :data:`NORMAL_SCALES`. By default, with observations
        that carry them (:attr:`Observations.smoothed`), the one whose normals make the
        views agree best (each with its own rig search: the rig's offset trades against the
        normals' tilts), from the finest up until the agreement gets worse: on the scoring
        rows (:attr:`Observations.scoring`, SfM tracks; the inconsistency index of their
        corrected values) when they hold :data:`MIN_SCORING_TRACKS` tracks seen twice, else
        on the search points (robust scale); else :data:`NORMAL_SMOOTHING`, the normals
        ``nc``. Scoring rows are never fitted.

    Returns
    -------
    MultiviewFit

    Raises
    ------
    ValueError
        Bad parameters, or too few points seen in two or more images to fit.
    """
    from threadpoolctl import threadpool_limits

    if lighting not in LIGHTINGS:
        raise SeacolourError(f"lighting must be one of {', '.join(LIGHTINGS)}, got {lighting!r}")
    # Many small dense solves: one BLAS thread is far faster than a pool fighting over the
    # cores with the rest of the pipeline (10x here).
    with threadpool_limits(limits=1, user_api="blas"):
        return _calibrate(obs, height, width, rig, fit_rig, grid, smoothness, kappa,
                          fit_backscatter, offset_bounds, tilt_bounds, iterations, lighting,
                          stems, bool(fit_beam), bool(fit_gains), normal_smoothing)


def _calibrate(obs, height, width, rig, fit_rig, grid, smoothness, kappa, fit_backscatter,
               offset_bounds, tilt_bounds, iterations, lighting, stems, fit_beam,
               fit_gains, normal_smoothing) -> MultiviewFit:
    if not isinstance(obs, Observations):
        raise SeacolourError(f"obs must be Observations, got {type(obs).__name__}")
    gx, gy = (int(v) for v in grid)
    if gx < 2 or gy < 2:
        raise SeacolourError(f"grid must have at least 2 nodes each way, got {grid!r}")
    for name, value in (("smoothness", smoothness), ("kappa", kappa)):
        if not (math.isfinite(value) and value >= 0):
            raise SeacolourError(f"{name} must be a finite number >= 0, got {value!r}")
    scales = _normal_candidates(obs, normal_smoothing)
    scoring = _scoring_tracks(obs.take(obs.scoring))
    obs = obs.take(~obs.scoring)
    if len(obs):
        # Grazing views: the normal's error is multiplied there (and the pixel's footprint
        # smears over the surface). Left out by every candidate's normals, so that they
        # are compared on the same observations.
        d = np.maximum(np.linalg.norm(obs.xc, axis=1), 1e-300)
        normals = obs.nc[:, None] if obs.smoothed is None else obs.smoothed[:, scales]
        cos = -np.einsum("ikj,ij->ik", normals, obs.xc) / d[:, None]
        obs = obs.take((cos >= _MIN_VIEW_COS).all(axis=1))
    seen = np.bincount(obs.point)[obs.point] if len(obs) else np.zeros(0, np.int64)
    obs = obs.take(seen >= 2)
    n_multi = len(np.unique(obs.point))
    if n_multi < 50:
        raise SeacolourError(f"only {n_multi} surface points are seen in two or more images; "
                             "multiview calibration needs overlapping images with range maps")
    if stems is not None and len(obs) and int(obs.view.max()) >= len(stems):
        raise SeacolourError(f"stems names {len(stems)} views but the observations number "
                             f"{int(obs.view.max()) + 1}")
    fit_rig = rig is None if fit_rig is None else bool(fit_rig)
    rig = rig if rig is not None else Rig.symmetric(0.3, 5.0)
    quick = max(3, iterations // 2)
    p = rig.beam_exponent

    def backscatters(pr: _Problem, light, spec: _Spec) -> np.ndarray:
        out = np.zeros(3)
        if not fit_backscatter:
            return out
        for ch in range(3):
            vals = pr.obs.intensity[:, ch]
            hi = 0.9 * float(np.percentile(vals[vals > 0], 2)) if (vals > 0).any() else 0.0
            if hi > 0:
                # The robust scale picks the backscatter best (it ignores shadows).
                out[ch] = _golden(lambda c, ch=ch: _solve_channel(
                    pr, pr.intensity[:, ch], light, c, kappa, quick, spec=spec).scale,
                    0.0, hi, 12)
        return out

    # The rig search's model (strobes, cos^p) scores the candidate normals (on the
    # tracks, or the search points); sunlight alone, its own.
    plain = (_Spec(strobes=True, p=p) if lighting != "sun"
             else _Spec(strobes=False, ambient=True, gains=True, p=p))
    first_back, last_rig = None, None

    def tracks_index(k: int | None, rig: Rig, fits, back, spec: _Spec, views) -> float:
        """The scoring tracks' inconsistency corrected by ``fits`` with the normals of
        candidate ``k`` (None: ``nc``); NaN without tracks."""
        if scoring is None:
            return float("nan")
        if k not in tracked:
            rows = scoring if k is None or scoring.smoothed is None else scoring.with_normals(k)
            tracked[k] = _Problem(rows, height, width, (gx, gy), 0.0)
        return _tracks_index(tracked[k], tracked[k].light(rig), fits, back, kappa, spec,
                             views)

    tracked: dict[int | None, _Problem] = {}  # the tracks' problem per candidate, built once

    def searched(k: int | None) -> tuple[_Problem, _Problem, Rig, dict[str, float]]:
        """The problem with the normals of candidate ``k`` (None: ``nc``), its search
        points, its rig and the views' disagreement: ``{"tracks": log of the tracks'
        inconsistency index, "points": mean log robust scale on the search points}``
        (NaN where not scored)."""
        nonlocal first_back, last_rig
        pr = _Problem(obs if k is None else obs.with_normals(k), height, width, (gx, gy),
                      smoothness)
        se = pr.subset(_SEARCH_POINTS)
        light = se.light(rig)
        searching = fit_rig and lighting != "sun"
        if first_back is None and (searching or len(scales) > 1):
            first_back = backscatters(se, light, plain)  # barely depends on the normals
        found = rig
        if searching:
            # the next candidate's normals are a little smoother: its search goes on from
            # the last one's rig, one round
            found = _search_rig(se, last_rig or rig, first_back, kappa, quick, plain,
                                offset_bounds, tilt_bounds, rounds=1 if last_rig else 2)
            last_rig = found
            light = se.light(found)
        score = {"tracks": float("nan"), "points": float("nan")}
        if len(scales) > 1:
            fits = [_solve_channel(se, se.intensity[:, ch], light, first_back[ch], kappa,
                                   quick, spec=plain) for ch in range(3)]
            score["points"] = float(np.mean([math.log(max(f.scale, 1e-12)) for f in fits]))
            index = tracks_index(k, found, fits, first_back, plain, se.view_ids)
            if math.isfinite(index) and index > 0:
                score["tracks"] = math.log(index)
        return pr, se, found, score

    notes: dict = {}
    prob, search, rig, chosen_scale, tried, basis = _choose_normals(searched, scales)
    if len(tried) > 1:
        notes.update(_normals_notes(chosen_scale, tried,
                                    scoring if basis == "tracks" else None))
    fitted_rig = bool(fit_rig and lighting != "sun")

    def fit_with(chosen: str):
        spec = _Spec(strobes=chosen != "sun", ambient=chosen != "strobes",
                     beam=fit_beam and chosen != "sun", gains=fit_gains or chosen == "sun",
                     p=p)
        back = backscatters(search, search.light(rig), spec)
        fits = _fit_channels(prob, prob.light(rig), back, kappa, iterations, spec,
                             pool=chosen != "sun")
        return spec, back, fits

    chosen = "both" if lighting == "auto" else lighting
    spec, back, fits = fit_with(chosen)
    if lighting == "auto":
        shares = np.array([f.ambient_share for f in fits])
        both = np.array([f.scale for f in fits])
        if shares.min() > 1.0 - NEGLIGIBLE_SHARE:
            notes["lighting"] = (f"auto: sunlight only; the strobes' median share of the light "
                                 f"R/G/B {_shares(1 - shares)} below {NEGLIGIBLE_SHARE:.0%} "
                                 "in every channel")
            chosen, fitted_rig = "sun", False
            spec, back, fits = fit_with(chosen)
        else:
            # The ambient term can take a part of the strobes' light (its per-view strength
            # follows the altitude as they do): it stays only where it has a share and
            # explains what the strobes alone do not, by NEGLIGIBLE_SHARE: on the SfM
            # tracks (their inconsistency once corrected, as the normals are chosen), else
            # by a lower disagreement across views on the fit's points.
            strobes_only = fit_with("strobes")
            alone = np.array([f.scale for f in strobes_only[2]])
            k = NORMAL_SCALES.index(chosen_scale) if scales else None
            on_tracks = (tracks_index(k, rig, fits, back, spec, prob.view_ids),
                         tracks_index(k, rig, strobes_only[2], strobes_only[1],
                                      strobes_only[0], prob.view_ids))
            if all(math.isfinite(v) and v > 0 for v in on_tracks):
                tracked = 1.0 - on_tracks[0] / on_tracks[1]
                evidence = (f"inconsistency on {len(np.unique(scoring.point))} SfM tracks "
                            f"{on_tracks[1]:.4f} without it, {on_tracks[0]:.4f} with it "
                            f"({-tracked:+.2%})")
                explains = tracked >= NEGLIGIBLE_SHARE
            else:
                gain = 1.0 - both / np.maximum(alone, 1e-12)
                evidence = f"disagreement across views lower by {_shares(gain)} with it"
                explains = gain.max() >= NEGLIGIBLE_SHARE
            if shares.max() < NEGLIGIBLE_SHARE or not explains:
                notes["lighting"] = (f"auto: strobes only; ambient light's median share of "
                                     f"the light R/G/B {_shares(shares)}, {evidence} "
                                     f"(dropped unless both gain {NEGLIGIBLE_SHARE:.0%})")
                chosen = "strobes"
                spec, back, fits = strobes_only
            else:
                notes["lighting"] = (f"auto: strobes and ambient light; ambient share R/G/B "
                                     f"{_shares(shares)}, {evidence}; the share bounds the "
                                     "sunlight from above: a smooth term from above also "
                                     "takes light that the strobes' model misses")
    return replace(_assemble(prob, fits, height, width, back, kappa, rig, fitted_rig, chosen,
                             spec, stems, notes, len(obs)),
                   normal_smoothing=chosen_scale)


def _normal_candidates(obs: Observations, normal_smoothing: float | None) -> list[int]:
    """Indices into :data:`NORMAL_SCALES` of the normals a fit tries (``[]``: ``nc`` only)."""
    if normal_smoothing is None:
        return [] if obs.smoothed is None else list(range(len(NORMAL_SCALES)))
    if normal_smoothing not in NORMAL_SCALES:
        raise SeacolourError(f"normal_smoothing must be one of "
                             f"{', '.join(map(str, NORMAL_SCALES))}, got {normal_smoothing!r}")
    if obs.smoothed is None:
        if normal_smoothing != NORMAL_SMOOTHING:
            raise SeacolourError(f"normal_smoothing {normal_smoothing} needs observations "
                                 "with smoothed normals (Observations.smoothed)")
        return []
    return [NORMAL_SCALES.index(normal_smoothing)]


MIN_SCORING_TRACKS = 100
"""Fewest SfM tracks seen in two or more images (their fit part) on which the normals and
``auto``'s ambient term are chosen; with fewer, the views' robust disagreement on the fit's
own points decides."""


def _scoring_tracks(rows: Observations) -> Observations | None:
    """The scoring rows of tracks seen in two or more views, or None with fewer than
    :data:`MIN_SCORING_TRACKS` such tracks."""
    if not len(rows):
        return None
    seen = np.bincount(rows.point)[rows.point]
    rows = rows.take(seen >= 2)
    return rows if len(np.unique(rows.point)) >= MIN_SCORING_TRACKS else None


def _tracks_index(prob: _Problem, light, fits: list[_ChannelFit], back: np.ndarray,
                  kappa: float, spec: _Spec, fitted_views: np.ndarray) -> float:
    """The inconsistency index (:func:`seacolour.pointstats.inconsistency_index`, mean of
    the channels) of the reflectances that ``fits`` give the rows of ``prob``, as the
    correction computes them (every view, grazing ones too): the mean within-track
    variance over the total variance, on correspondences the fit did not see. NaN when
    it cannot be scored. ``fitted_views``: the view ids the fits' per-view terms belong to."""
    # both sorted and unique (np.unique): the fit's index of each scoring view, if it has it
    where = np.clip(np.searchsorted(fitted_views, prob.view_ids), 0, len(fitted_views) - 1)
    known = fitted_views[where] == prob.view_ids
    basis = _beam_basis(light[1], BEAM_KNOTS) if spec.strobes and spec.beam else None
    reflectance = np.empty((len(prob.d), 3))
    for ch, f in enumerate(fits):
        total = np.zeros(len(prob.d))
        if spec.strobes:
            total += _strobe_irradiance(light, f.b, f.log_power, spec, basis,
                                        f.profile).sum(axis=0)
        # views the fit did not see: no gain (their mean), the ambient strengths' median
        gam = np.where(known, 0.0 if f.gamma is None else f.gamma[where], 0.0)
        if spec.ambient:
            strength = np.median(f.ambient) if f.ambient is not None else 1.0
            amb = np.where(known, strength if f.ambient is None else f.ambient[where],
                           strength)
            total += amb[prob.view] * prob.ambient
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            gain = total * np.exp(prob.phi @ f.alpha - f.b * prob.d + gam[prob.view])
            signal = prob.intensity[:, ch] - back[ch] * (1.0 - np.exp(-kappa * prob.d))
            reflectance[:, ch] = np.where(gain > 0, signal / gain, np.nan)
    good = np.isfinite(reflectance).all(axis=1)
    stats = PointStats.of_rows(prob.point[good], reflectance[good], prob.n_points)
    try:
        index, kept = inconsistency_index(stats, min_views=2)
    except SeacolourError:
        return float("nan")
    return index["mean"] if kept >= MIN_SCORING_TRACKS else float("nan")


def _choose_normals(searched, scales: list[int]):
    """The candidate normals whose views agree best, from the finest up until the
    agreement gets worse (it falls while smoothing removes the mesh's noise, then rises as
    it removes real relief): ``(problem, search points, rig, share, {share: score}, basis)``.

    ``basis`` is ``"tracks"`` while every candidate tried has a finite score on the SfM
    tracks, else ``"points"`` (the robust scale on the fit's points) for all of them: the
    candidates are never compared on mixed scores.
    """
    if not scales:
        prob, search, rig, _ = searched(None)
        return prob, search, rig, NORMAL_SMOOTHING, {}, "points"
    found: dict[int, tuple] = {}
    for k in scales:
        found[k] = searched(k)
        basis = ("tracks" if all(math.isfinite(f[3]["tracks"]) for f in found.values())
                 else "points")
        score = {j: f[3][basis] for j, f in found.items()}
        best = min(score, key=score.get)  # the first of equals: a tie is no improvement
        if best != k:
            break
    prob, search, rig, _ = found[best]
    return (prob, search, rig, NORMAL_SCALES[best],
            {NORMAL_SCALES[j]: v for j, v in score.items()}, basis)


NOISY_NORMALS_GAIN = 0.02
"""The views' agreement gained by the coarsest normals over the finest (in scale: the robust
scale, or the square root of the tracks' inconsistency index, a variance ratio) beyond which
the mesh's normals are called noisy (a warning); a smaller gain is said to be weak
evidence."""


def _normals_notes(share: float, tried: dict[float, float],
                   scoring: Observations | None = None) -> dict[str, str]:
    """The fit's notes on its choice of normals: ``normals``, and ``normals_warning`` when
    the coarsest won by more than :data:`NOISY_NORMALS_GAIN`; ``scoring``: the tracks that
    scored them (else the fit's own points did)."""
    what = ("disagreement" if scoring is None else
            f"inconsistency on {len(np.unique(scoring.point))} SfM tracks")
    text = (f"smoothed over {share:.0%} of the image's side, where the views agree best "
            f"({what} " + ", ".join(f"{math.exp(v):.4f} at {s:.0%}"
                                    for s, v in tried.items()) + ")")
    if share != NORMAL_SCALES[-1]:
        return {"normals": text}
    # the index is a variance ratio: its square root compares with a scale
    power = 1.0 if scoring is None else 0.5
    gain = 1.0 - math.exp(power * (tried[share] - tried[NORMAL_SCALES[0]]))
    if gain <= NOISY_NORMALS_GAIN:
        return {"normals": text + f"; the coarsest tried, by {gain:.1%} only: weak "
                                  "evidence of a noisy mesh"}
    warning = (f"the mesh's normals are noisy: the views agree best with them smoothed over "
               f"{share:.0%} of the image's side, the coarsest tried (the views agree "
               f"{gain:.1%} better than with the finest), so relief smaller than that is not "
               "shaded; a denser or less noisy mesh would correct it")
    return {"normals": text + "; the coarsest tried", "normals_warning": warning}


def _shares(values: np.ndarray) -> str:
    return " / ".join(f"{100 * v:.1f}%" for v in values)


def _search_rig(search: _Problem, rig: Rig, back: np.ndarray, kappa: float, quick: int,
                spec: _Spec, offset_bounds, tilt_bounds, rounds: int = 2) -> Rig:
    """The symmetric pair's offset and tilt by coordinate descent on the robust loss,
    ``rounds`` rounds from ``rig``'s tilt."""
    offset = float(np.linalg.norm(rig.positions[0]))
    tilt = math.degrees(math.atan2(abs(rig.axes[0, 0]), rig.axes[0, 2]))

    def solve(light, ch: int, delta: float = 0.05) -> _ChannelFit:
        # Huber only: Tukey's zero weights make the loss jump as the rig moves
        return _solve_channel(search, search.intensity[:, ch], light, back[ch], kappa, quick,
                              delta, spec, tukey=False)

    # The rig by a smooth objective (the scale is a median: piecewise flat), Huber with
    # each channel's own threshold, so that the noisy dark channel does not dominate.
    light0 = search.light(rig)
    deltas = [_HUBER * solve(light0, ch).scale for ch in range(3)]

    def rig_loss(o: float, t: float) -> float:
        light = search.light(Rig.symmetric(o, t, rig.beam_exponent))
        return sum(solve(light, ch, deltas[ch]).loss for ch in range(3))

    # Coordinate descent, two rounds (offset and tilt trade off a little): offset to
    # ~1 cm of a 1 m bracket, tilt to ~0.5 degree.
    for _ in range(rounds):
        offset = _golden(lambda o, t=tilt: rig_loss(o, t), *offset_bounds, 10)
        tilt = _golden(lambda t, o=offset: rig_loss(o, t), *tilt_bounds, 8)
    return Rig.symmetric(offset, tilt, rig.beam_exponent)


def _fit_channels(prob: _Problem, light, back: np.ndarray, kappa: float, iterations: int,
                  spec: _Spec, pool: bool) -> list[_ChannelFit]:
    """The three channels; with ``pool``, their per-view gains are pooled (exposure is
    colour-neutral: weighted by each channel's precision) and the channels refitted with
    the pooled gains."""
    fits = [_solve_channel(prob, prob.intensity[:, ch], light, back[ch], kappa, iterations,
                           spec=spec) for ch in range(3)]
    if not (pool and spec.gains):
        return fits
    precision = np.array([1.0 / max(f.scale, 1e-6) ** 2 for f in fits])
    gamma = sum(q * f.gamma for q, f in zip(precision, fits, strict=True)) / precision.sum()
    gamma -= gamma.mean()
    return [_solve_channel(prob, prob.intensity[:, ch], light, back[ch], kappa, iterations,
                           spec=spec, gamma=gamma) for ch in range(3)]


def _assemble(prob: _Problem, fits: list[_ChannelFit], height, width, back, kappa, rig,
              fitted_rig, chosen, spec, stems, notes, n_observations) -> MultiviewFit:
    gx, gy = prob.args[2]
    # The reflectances are known up to one scale per channel (it trades against the
    # illumination map); fix it so that the median point has reflectance 1, and keep the
    # points' mean and spread for the global grey-world balance.
    mean, std = np.zeros(3), np.zeros(3)
    for ch, f in enumerate(fits):
        level = float(np.median(f.rho))
        fits[ch] = replace(f, alpha=f.alpha + level)
        refl = np.exp(f.rho - level)
        mean[ch], std[ch] = float(refl.mean()), max(float(refl.std()), 1e-12)
    illumination = np.stack([f.alpha.reshape(gy, gx) for f in fits], axis=2)
    ids = prob.view_ids
    views = tuple(str(stems[i]) if stems is not None else str(int(i)) for i in ids)
    first = np.zeros(prob.n_views, np.int64)
    first[prob.view[::-1]] = np.arange(len(prob.view))[::-1]
    view_up = prob.obs.up[first]
    gain, ambient = None, None
    if chosen == "sun":
        # The sunlight's strength and the exposure are one factor per view and channel.
        ambient = np.exp(np.column_stack([f.gamma for f in fits]))
        gain = np.ones(prob.n_views)
    else:
        if spec.gains:
            gain = np.exp(fits[0].gamma)
        if spec.ambient:
            ambient = np.column_stack([f.ambient for f in fits])
    power, knots, profile = None, None, None
    if spec.strobes and spec.beam:
        power = np.exp(np.column_stack([f.log_power for f in fits]))
        knots = BEAM_KNOTS.copy()
        profile = np.column_stack([f.profile for f in fits])
    return MultiviewFit(height, width, np.array([f.b for f in fits]), illumination, back,
                        float(kappa), rig, fitted_rig, mean, std,
                        np.array([f.scale for f in fits]), n_observations, prob.n_points,
                        lighting=chosen, strobe_power=power, beam_knots=knots,
                        beam_profile=profile, views=views, view_gain=gain, ambient=ambient,
                        view_up=view_up, notes=notes)


# --------------------------------------------------------------------------------------
# Correction
# --------------------------------------------------------------------------------------

@njit(cache=True, nogil=True)
def _point(ranges, rays, v, u, out):
    d = ranges[v, u]
    for k in range(3):
        out[k] = d * rays[v, u, k]


@njit(cache=True, nogil=True)
def _reflectance_kernel(image, ranges, normals, rays, log_a, b, back, kappa, positions, axes,
                        p, min_cos, power, knots, profile, strobes, ambient, up, direct,
                        view_gain, out):
    """Per pixel: surface point (from ``ranges``), its unit normal (``normals``, facing the
    camera; NaN where unknown), the model's gain, the reflectance."""
    h, w, _ = image.shape
    x = np.empty(3)
    n = np.empty(3)
    weight = np.empty(positions.shape[0])
    along = np.empty(positions.shape[0])
    reach = np.empty(positions.shape[0])
    for v in range(h):
        for u in range(w):
            d = ranges[v, u]
            if not (d > 0) or not (normals[v, u, 0] == normals[v, u, 0]):
                for ch in range(3):
                    out[v, u, ch] = np.nan
                continue
            _point(ranges, rays, v, u, x)
            cos_up = 0.0
            for k in range(3):
                n[k] = normals[v, u, k]
                cos_up += n[k] * up[k]
            cos_up = min(max(cos_up, -1.0), 1.0)
            sky = direct * max(cos_up, 0.0) + (1.0 - direct) * 0.5 * (1.0 + cos_up)
            # Geometry of each strobe once (it does not depend on the channel).
            _strobe_geometry(x, n, positions, axes, min_cos, weight, along, reach)
            scatter = 1.0 - math.exp(-kappa * d)
            for ch in range(3):
                light = ambient[ch] * sky
                if strobes:
                    for s in range(positions.shape[0]):
                        # light path: strobe to surface (reach); to the camera below (d)
                        light += power[s, ch] * _beam(along[s], p, knots, profile[:, ch]) \
                            * weight[s] * math.exp(-b[ch] * reach[s])
                gain = view_gain * light * math.exp(log_a[v, u, ch] - b[ch] * d)
                signal = image[v, u, ch] - back[ch] * scatter
                out[v, u, ch] = signal / gain if gain > 0 else np.nan


def smooth_normals(ranges: np.ndarray, rays: np.ndarray, share: float = NORMAL_SMOOTHING
                   ) -> np.ndarray:
    """Unit surface normals ``(H, W, 3)`` (camera frame, facing the camera) of a range map.

    The tangents (central differences of the pixels' surface points, one-sided at the
    border, as :func:`numpy.gradient`) are smoothed by a Gaussian of ``share`` times the
    image's longer side, ignoring unknown pixels (normalised convolution), before their
    cross product: a plane keeps its exact normal (its tangents are smooth), a faceted mesh
    gets smooth ones. NaN where the range is unknown. Wide blurs run on a reduced image
    (:func:`_gaussian_blur`).
    """
    return _smooth_normals_at(ranges, rays, (share,))[0]


def _smooth_normals_at(ranges: np.ndarray, rays: np.ndarray, shares: Sequence[float]
                       ) -> list[np.ndarray]:
    """:func:`smooth_normals` at each of ``shares``, the points and tangents taken once."""
    ranges = np.asarray(ranges, dtype=np.float32)
    points = ranges[..., None] * np.asarray(rays, dtype=np.float32)
    known = np.isfinite(ranges) & (ranges > 0)
    points[~known] = np.nan
    raw = []
    for axis in (1, 0):
        tangent = np.gradient(points, axis=axis)
        valid = np.isfinite(tangent).all(axis=2)
        tangent[~valid] = 0.0
        raw.append((tangent, valid))
    out = []
    for share in shares:
        sigma = share * max(ranges.shape)
        tangents = []
        for tangent, valid in raw:
            if sigma >= 0.5:
                weight = _gaussian_blur(valid.astype(np.float32), sigma)
                with np.errstate(invalid="ignore", divide="ignore"):
                    tangent = _gaussian_blur(tangent, sigma) / weight[..., None]
                valid = weight > 1e-3
            else:
                tangent = tangent.copy()
            tangent[~valid] = np.nan
            tangents.append(tangent)
        normal = np.cross(tangents[0], tangents[1])
        with np.errstate(invalid="ignore", divide="ignore"):
            normal /= np.linalg.norm(normal, axis=2, keepdims=True)
            facing = np.where((normal * points).sum(axis=2, keepdims=True) > 0, -1.0, 1.0)
        normal = (normal * facing).astype(np.float32)
        normal[~known] = np.nan
        out.append(np.ascontiguousarray(normal))
    return out


_PYRAMID_SIGMA = 16.0  # pixels: wider blurs run on an image reduced to about this sigma / 2


def _gaussian_blur(values: np.ndarray, sigma: float) -> np.ndarray:
    """A Gaussian blur of ``sigma`` pixels (reflected border, as cv2's default); a wide one
    on the image reduced by area averaging and enlarged again (bilinear): the blurred field
    is smooth at that scale, and a kernel of thousands of pixels on a full-resolution frame
    (8% of a 6000 px side) would take minutes."""
    import cv2

    if sigma <= _PYRAMID_SIGMA:
        return cv2.GaussianBlur(values, (0, 0), sigma)
    h, w = values.shape[:2]
    factor = sigma / (_PYRAMID_SIGMA / 2)
    small = (max(1, round(w / factor)), max(1, round(h / factor)))
    reduced = cv2.resize(values, small, interpolation=cv2.INTER_AREA)
    # the reduction's own box of ``factor`` pixels is a blur of about factor / sqrt(12)
    inner = math.sqrt(max(sigma ** 2 - factor ** 2 / 12.0, 0.25)) / factor
    blurred = cv2.GaussianBlur(reduced, (0, 0), inner)
    return cv2.resize(blurred, (w, h), interpolation=cv2.INTER_LINEAR)


def _fill_normals(normals: np.ndarray, unknown: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` normals with the ``unknown`` pixels' filled from their known neighbours
    (each component by :func:`seacolour.rangemap.inpaint_ranges`, then renormalised): they
    continue the surface's orientation at the mesh's edge (normals of the filled range map
    would turn there, a step in the lighting)."""
    out = np.empty_like(normals)
    for k in range(3):
        # inpaint_ranges fills positive values: a component plus 2 is in [1, 3]
        shifted = np.where(unknown, np.nan, normals[..., k] + 2.0).astype(np.float32)
        out[..., k] = inpaint_ranges(shifted) - 2.0
    out /= np.maximum(np.linalg.norm(out, axis=2, keepdims=True), 1e-12)
    return out


def reflectance_image(image: np.ndarray, ranges: np.ndarray, rays: np.ndarray,
                      fit: MultiviewFit, stem: str | None = None) -> np.ndarray:
    """Unbalanced reflectance ``(H, W, 3)`` of an image; NaN only where no range of the
    image is known.

    Pixels at depth discontinuities (:func:`seacolour.rangemap.depth_edges`) take the range,
    normal and so the lighting of their surroundings (the range map refilled there,
    :func:`seacolour.rangemap.inpaint_ranges`): a mesh silhouette a few pixels off the
    image's would otherwise divide a near surface's pixels by a far surface's (dim) light,
    a white halo. Unknown ranges (beyond the mesh's edge, holes in it) are filled from their
    known neighbours likewise, as the attenuation mode does, so the correction runs on
    across the mesh's edge: another correction there (the per-pixel one, as before) left a
    seam along it in real frames where the mesh stops short of the image's border.

    Parameters
    ----------
    image : numpy.ndarray
        ``(H, W, 3)`` linear intensities.
    ranges : numpy.ndarray
        ``(H, W)`` range map (NaN unknown).
    rays : numpy.ndarray
        ``(H, W, 3)`` unit camera-frame rays through the pixel centres
        (:meth:`seacolour.sfm.Camera.pixel_rays`).
    fit : MultiviewFit
    stem : str, optional
        The image's stem: its exposure gain, ambient light and "up" where it took part in
        the fit (:meth:`MultiviewFit.view_terms`).
    """
    h, w = fit.height, fit.width
    for name, value, shape in (("image", image, (h, w, 3)), ("ranges", ranges, (h, w)),
                               ("rays", rays, (h, w, 3))):
        if not isinstance(value, np.ndarray) or value.shape != shape:
            got = value.shape if isinstance(value, np.ndarray) else type(value).__name__
            raise SeacolourError(f"{name} must have shape {shape}, got {got}")
    out = np.empty((h, w, 3), np.float32)
    ranges = np.ascontiguousarray(ranges, dtype=np.float32)
    rays = np.ascontiguousarray(rays, dtype=np.float32)
    # The known pixels' normals from the known ranges only (a filled range near the mesh's
    # edge would bend them); the unknown pixels' range and normal filled from their
    # neighbours'.
    ranges = np.ascontiguousarray(refill_ranges(ranges, keep_unknown=True), dtype=np.float32)
    normals = smooth_normals(ranges, rays, fit.normal_smoothing)
    filled = ~np.isfinite(ranges)
    if filled.any() and not filled.all():
        ranges = np.ascontiguousarray(inpaint_ranges(ranges), dtype=np.float32)
        normals = _fill_normals(normals, filled)
    gain, ambient, up = fit.view_terms(stem)
    log_a = fit.log_illumination()
    k = len(fit.rig.positions)
    power = np.ones((k, 3)) if fit.strobe_power is None else fit.strobe_power
    if fit.beam_knots is None:
        knots, profile = np.zeros(0), np.zeros((0, 3))
    else:
        knots, profile = fit.beam_knots, fit.beam_profile
    _reflectance_kernel(np.ascontiguousarray(image, dtype=np.float32), ranges,
                        np.ascontiguousarray(normals), rays, np.ascontiguousarray(log_a),
                        fit.attenuation, fit.backscatter, float(fit.kappa), fit.rig.positions,
                        fit.rig.axes, float(fit.rig.beam_exponent), _MIN_COS,
                        np.ascontiguousarray(power, dtype=np.float64),
                        np.ascontiguousarray(knots, dtype=np.float64),
                        np.ascontiguousarray(profile, dtype=np.float64), fit.has_strobes,
                        np.ascontiguousarray(ambient if fit.has_ambient else np.zeros(3),
                                             dtype=np.float64),
                        np.ascontiguousarray(up, dtype=np.float64), AMBIENT_DIRECT,
                        float(gain), out)
    return out


def correct_multiview(image: np.ndarray, ranges: np.ndarray, rays: np.ndarray,
                      fit: MultiviewFit, target_mean: float = 0.5, target_std: float = 0.16,
                      stem: str | None = None) -> np.ndarray:
    """Reflectance balanced to the target: ``m R + n`` with ``m = target_std / std(R)`` and
    ``n = target_mean - m mean(R)`` over the survey's surface points (grey world, Eq. 13-14).

    ``stem``: the image's, for its own exposure gain and ambient light
    (:func:`reflectance_image`). Returns float32, unclipped, NaN only where no range of the
    image is known.
    """
    mu_y, sigma_y = check_target(target_mean, target_std)
    gain = sigma_y / fit.reflectance_std
    offset = mu_y - gain * fit.reflectance_mean
    return (reflectance_image(image, ranges, rays, fit, stem) * gain + offset).astype(
        np.float32)
