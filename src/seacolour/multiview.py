"""Beyond the paper: calibrate water and lights from cross-view constraints (mode ``multiview``).

The paper's correction (Sec. III-E) assumes that at every pixel and every range the scene
is grey on average; strongly coloured material at a biased range (red crusts on boulder
tops, seen from closer) breaks it, and ``a(u, v) exp(-b d) + c`` absorbs only part of the
lighting of strobes mounted off the camera. The SfM model gives what the paper does not
use: the *same surface point seen from several images* at different ranges and pixel
positions, whose reflectance must agree whatever its colour. This module fits, per channel
λ, a physical image-formation model to those correspondences::

    I_ij = R_i · A(u, v) · Σ_k w_k exp(-b r_k) · exp(-b d_ij) + B (1 - exp(-κ d_ij))
    w_k  = beam_k · cos_k / r_k²

for surface point ``i`` seen in view ``j`` at pixel ``(u, v)`` and range ``d_ij``: ``R_i``
its reflectance (free, one per point: no grey-world assumption), ``A`` a smooth
illumination and vignetting map over the image (bilinear on a coarse grid, with a
second-difference smoothness prior), ``b(λ)`` the water's attenuation shared by all pixels,
the strobes ``k`` of a :class:`Rig` (inverse square and attenuation along the light path
``r_k``, the cosine of incidence from the surface normal, a ``cos^p`` beam fall-off about
each strobe's axis; positions given in a rig file or fitted) and a backscatter term ``B``
rising with range at rate ``κ``.

Fit (per channel): in the log domain the model is linear in ``log R_i``, the log
illumination nodes and ``b`` once the strobe sum is linearised in ``b`` (Gauss-Newton); the
reflectances are eliminated per point (variable projection), leaving a small normal system,
solved with Huber-weighted iteratively reweighted least squares (shadows, specks and
misregistrations are outliers). The backscatter of each channel and the rig's strobe offset
and tilt are found by 1-D searches on the robust residual scale (the misfit is smallest at
the true values: backscatter bends the log-linear relation, strobe parallax changes the
range dependence across the image). The global colour balance is then grey world on the
fitted reflectances (target mean and standard deviation, Eq. 13-14), the only place the
grey-world assumption remains.

Correction (:func:`correct_multiview`): from the range map and the camera rays each pixel
has its 3D point and surface normal in the camera frame, hence every term of the model;
``R = (I - B (1 - exp(-κ d))) / (A G)`` is balanced to the target.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from numba import njit

from seacolour.fit import check_target
from seacolour.sfm.model import View

__all__ = [
    "MultiviewFit",
    "Observations",
    "Rig",
    "SurfaceObserver",
    "correct_multiview",
    "fit_multiview",
    "read_rig",
    "reflectance_image",
]

DEFAULT_GRID = (12, 9)  # illumination nodes across x (u) and y (v)
DEFAULT_KAPPA = 0.8  # 1/m: backscatter saturates over a metre or two
_MIN_COS = 0.05  # incidence cosines below this are grazing: the normal is unreliable there
_HUBER = 1.345
_SEARCH_POINTS = 6000  # points used while searching backscatter and rig offsets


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
        Beam fall-off ``cos(angle from axis) ** p``.
    """

    positions: np.ndarray
    axes: np.ndarray
    beam_exponent: float = 2.0

    def __post_init__(self) -> None:
        pos = np.asarray(self.positions, dtype=np.float64)
        axes = np.asarray(self.axes, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[1] != 3 or len(pos) < 1 or axes.shape != pos.shape:
            raise ValueError(f"positions and axes must be (K, 3) arrays with K >= 1, got "
                             f"{pos.shape} and {axes.shape}")
        if not (np.isfinite(pos).all() and np.isfinite(axes).all()):
            raise ValueError("rig positions and axes must be finite")
        norm = np.linalg.norm(axes, axis=1, keepdims=True)
        if (norm <= 0).any():
            raise ValueError("rig axes must be non-zero vectors")
        p = float(self.beam_exponent)
        if not (math.isfinite(p) and 0 <= p <= 50):
            raise ValueError(f"beam_exponent must be in [0, 50], got {self.beam_exponent!r}")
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
        raise ValueError(f"{path}: no such rig file") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: not a rig file ({exc})") from None


@njit(cache=True, nogil=True)
def _strobe_light(x, n, positions, axes, p, min_cos, weight, reach):
    """For a surface point ``x`` with normal ``n`` (camera frame), each strobe's
    ``w_k = beam cos / r_k²`` into ``weight`` and its distance ``r_k`` into ``reach``."""
    for s in range(positions.shape[0]):
        r2 = 0.0
        for k in range(3):
            r2 += (x[k] - positions[s, k]) ** 2
        r = math.sqrt(r2)
        along = 0.0
        facing = 0.0
        for k in range(3):
            unit = (x[k] - positions[s, k]) / r
            along += unit * axes[s, k]
            facing -= unit * n[k]
        along = max(along, 0.0)
        beam = along * along if p == 2.0 else along ** p
        weight[s] = beam * max(facing, min_cos) / r2
        reach[s] = r


@njit(cache=True, nogil=True)
def _light_kernel(points, normals, positions, axes, p, min_cos, w, r):
    for i in range(points.shape[0]):
        _strobe_light(points[i], normals[i], positions, axes, p, min_cos, w[:, i], r[:, i])


def _light(points: np.ndarray, normals: np.ndarray, rig: Rig
           ) -> tuple[np.ndarray, np.ndarray]:
    """Per strobe ``w_k = beam cos / r²`` and ``r_k`` for camera-frame points, ``(K, M)``."""
    w = np.empty((len(rig.positions), len(points)))
    r = np.empty_like(w)
    _light_kernel(np.ascontiguousarray(points, dtype=np.float64),
                  np.ascontiguousarray(normals, dtype=np.float64), rig.positions, rig.axes,
                  float(rig.beam_exponent), _MIN_COS, w, r)
    return w, r


# --------------------------------------------------------------------------------------
# Correspondences
# --------------------------------------------------------------------------------------

@dataclass(eq=False)
class Observations:
    """Surface points seen in images: one row per (point, view).

    Attributes
    ----------
    point : numpy.ndarray
        ``(M,)`` int64 index of the surface point.
    uv : numpy.ndarray
        ``(M, 2)`` pixel coordinates (pixel centres at ``j + 0.5``).
    xc : numpy.ndarray
        ``(M, 3)`` the point in the camera frame of the view.
    nc : numpy.ndarray
        ``(M, 3)`` its unit surface normal in that frame, facing the camera.
    intensity : numpy.ndarray
        ``(M, 3)`` linear RGB sampled there.
    """

    point: np.ndarray
    uv: np.ndarray
    xc: np.ndarray
    nc: np.ndarray
    intensity: np.ndarray

    @classmethod
    def empty(cls) -> Observations:
        return cls(np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 3)),
                   np.zeros((0, 3)), np.zeros((0, 3), np.float32))

    def __len__(self) -> int:
        return len(self.point)

    @classmethod
    def concat(cls, parts: Sequence[Observations]) -> Observations:
        parts = [p for p in parts if len(p)] or [cls.empty()]
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in _FIELDS))

    def take(self, rows: np.ndarray) -> Observations:
        """The observations selected by ``rows`` (a mask or indices)."""
        return Observations(*(getattr(self, f)[rows] for f in _FIELDS))


_FIELDS = ("point", "uv", "xc", "nc", "intensity")


@dataclass(eq=False)
class SurfaceObserver:
    """Samples, in each image the statistics pass reads, the surface points it sees.

    Build with :meth:`of`; call as ``observer(stem, image, ranges)``. Only the survey's
    registered views take part; the points are area-uniform samples of the mesh.
    """

    points: np.ndarray = field(repr=False)
    normals: np.ndarray = field(repr=False)
    views: dict[str, View] = field(repr=False)
    culler: object = field(repr=False)
    tolerance: float = 0.02

    @classmethod
    def of(cls, vertices: np.ndarray, faces: np.ndarray, views: Sequence[View],
           n_points: int = 20000, seed: int = 0) -> SurfaceObserver:
        from seacolour.evaluate import sample_surface_points
        from seacolour.texture import ViewCuller

        points, face = sample_surface_points(vertices, faces, n_points, seed)
        tri = vertices[faces[face]]
        normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
        return cls(points, normals, {v.stem: v for v in views}, ViewCuller(points))

    def __call__(self, stem: str, image: np.ndarray, ranges: np.ndarray | None
                 ) -> Observations:
        from seacolour.evaluate import sample_bilinear
        from seacolour.texture import _clean_footprint

        view = self.views.get(stem)
        if view is None or ranges is None:
            return Observations.empty()
        index, uv = self.culler.visible(view, ranges)
        x = self.points[index]
        dist = np.linalg.norm(x - view.centre, axis=1)
        clean = _clean_footprint(ranges, uv, dist, self.tolerance)
        index, uv, x = index[clean], uv[clean], x[clean]
        xc = x @ view.rotation.T + view.translation
        nc = self.normals[index] @ view.rotation.T
        nc[np.einsum("ij,ij->i", nc, xc) > 0] *= -1.0  # face the camera
        return Observations(index.astype(np.int64), uv, xc, nc,
                            sample_bilinear(image, uv).astype(np.float32))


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
        The strobes (fitted or given).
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

    def __post_init__(self) -> None:
        for name in ("attenuation", "backscatter", "reflectance_mean", "reflectance_std",
                     "residual"):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != (3,) or not np.isfinite(value).all():
                raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
            object.__setattr__(self, name, value)
        grid = np.asarray(self.illumination, dtype=np.float64)
        if grid.ndim != 3 or grid.shape[2] != 3 or min(grid.shape[:2]) < 2 \
                or not np.isfinite(grid).all():
            raise ValueError(f"illumination must be a finite (GY, GX, 3) array with GX, GY >= 2, "
                             f"got shape {grid.shape}")
        object.__setattr__(self, "illumination", grid)
        for name in ("height", "width"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")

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

    def summary(self) -> dict:
        """JSON-able physical parameters (what ``inspect`` and the report show)."""
        channels = ("R", "G", "B")
        return {"attenuation": dict(zip(channels, self.attenuation.tolist(), strict=True)),
                "backscatter": dict(zip(channels, self.backscatter.tolist(), strict=True)),
                "kappa": self.kappa, "rig": self.rig.to_dict(), "rig_fitted": self.rig_fitted,
                "residual": dict(zip(channels, self.residual.tolist(), strict=True)),
                "illumination_grid": list(self.illumination.shape[:2]),
                "observations": self.n_observations, "points": self.n_points}


class _Problem:
    """The correspondences of one fit, with the pieces every solve reuses."""

    def __init__(self, obs: Observations, height: int, width: int, grid: tuple[int, int],
                 smoothness: float) -> None:
        import scipy.sparse as sp

        self.args = (height, width, grid, smoothness)
        _, self.point = np.unique(obs.point, return_inverse=True)
        self.n_points = int(self.point.max()) + 1 if len(self.point) else 0
        self.obs = obs
        self.intensity = obs.intensity.astype(np.float64)
        self.d = np.linalg.norm(obs.xc, axis=1)
        m = len(obs)
        self.phi = sp.csr_matrix(_bilinear_weights(obs.uv, height, width, grid),
                                 shape=(m, grid[0] * grid[1]))
        self.group = sp.csr_matrix((np.ones(m), (self.point, np.arange(m))),
                                   shape=(self.n_points, m))
        self.penalty = smoothness * m * _second_differences(*grid)

    def subset(self, n_points: int, seed: int = 0) -> _Problem:
        """The same problem on a seeded random subset of the points (for searches)."""
        if self.n_points <= n_points:
            return self
        keep = np.random.default_rng(seed).choice(self.n_points, n_points, replace=False)
        return _Problem(self.obs.take(np.isin(self.point, keep)), *self.args)

    def light(self, rig: Rig) -> tuple[np.ndarray, np.ndarray]:
        return _light(self.obs.xc, self.obs.nc, rig)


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


@dataclass
class _ChannelFit:
    b: float
    alpha: np.ndarray
    rho: np.ndarray
    scale: float  # robust residual scale (1.4826 MAD): what the fit reports
    loss: float  # mean Huber loss / delta² at a fixed threshold delta: smooth, for searches


def _solve_channel(prob: _Problem, intensity: np.ndarray, light: tuple[np.ndarray, np.ndarray],
                   backscatter: float, kappa: float, iterations: int,
                   delta: float = 0.05) -> _ChannelFit:
    """IRLS + Gauss-Newton fit of one channel for a given rig and backscatter."""
    import scipy.sparse as sp

    w, r = light
    signal = intensity - backscatter * (1.0 - np.exp(-kappa * prob.d))
    good = (signal > 1e-5) & np.isfinite(signal) & np.isfinite(w).all(axis=0) \
        & (w.sum(axis=0) > 0)
    y = np.log(np.where(good, signal, 1.0))
    weight = good.astype(np.float64)
    k = prob.phi.shape[1]
    b, alpha = 0.1, np.zeros(k)
    rho = np.zeros(prob.n_points)
    scale, loss = np.inf, np.inf
    for _ in range(iterations):
        e = w * np.exp(-b * r)
        total = np.maximum(e.sum(axis=0), 1e-300)
        f = np.log(total)
        slope = -(e * r).sum(axis=0) / total  # d f / d b
        target = np.where(good, y - f + slope * b, 0.0)
        x = sp.hstack([prob.phi, sp.csr_matrix((slope - prob.d)[:, None])]).tocsr()
        wx = x.multiply(weight[:, None]).tocsr()
        per_point = np.asarray(prob.group @ weight).ravel()
        live = per_point > 0
        sx = (prob.group @ wx).toarray()
        sy = prob.group @ (weight * target)
        inv = np.where(live, 1.0 / np.where(live, per_point, 1.0), 0.0)
        lhs = (x.T @ wx).toarray() - sx.T @ (sx * inv[:, None])
        rhs = wx.T @ target - sx.T @ (sy * inv)
        lhs[:k, :k] += prob.penalty + 1e-9 * len(y) * np.eye(k)
        sol = np.linalg.solve(lhs, rhs)
        rho = (sy - sx @ sol) * inv
        res = target - x @ sol - rho[prob.point]
        alpha, b = sol[:k], float(sol[k])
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
        weight = good * np.minimum(1.0, _HUBER * scale / np.maximum(np.abs(res), 1e-12))
    return _ChannelFit(b, alpha, rho, scale, loss)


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
                  tilt_bounds: tuple[float, float] = (0.0, 30.0), iterations: int = 8
                  ) -> MultiviewFit:
    """Fit water attenuation, illumination, backscatter and the rig to correspondences.

    Parameters
    ----------
    obs : Observations
        Surface points seen in several images (from :class:`SurfaceObserver`).
    height, width : int
        Image size.
    rig : Rig, optional
        Known strobes; by default a symmetric pair whose offset and tilt are fitted.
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

    Returns
    -------
    MultiviewFit

    Raises
    ------
    ValueError
        Bad parameters, or too few points seen in two or more images to fit.
    """
    from threadpoolctl import threadpool_limits

    # Many small dense solves: one BLAS thread is far faster than a pool fighting over the
    # cores with the rest of the pipeline (10x here).
    with threadpool_limits(limits=1, user_api="blas"):
        return _calibrate(obs, height, width, rig, fit_rig, grid, smoothness, kappa,
                          fit_backscatter, offset_bounds, tilt_bounds, iterations)


def _calibrate(obs, height, width, rig, fit_rig, grid, smoothness, kappa, fit_backscatter,
               offset_bounds, tilt_bounds, iterations) -> MultiviewFit:
    if not isinstance(obs, Observations):
        raise ValueError(f"obs must be Observations, got {type(obs).__name__}")
    gx, gy = (int(v) for v in grid)
    if gx < 2 or gy < 2:
        raise ValueError(f"grid must have at least 2 nodes each way, got {grid!r}")
    for name, value in (("smoothness", smoothness), ("kappa", kappa)):
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    seen = np.bincount(obs.point)[obs.point] if len(obs) else np.zeros(0, np.int64)
    obs = obs.take(seen >= 2)
    n_multi = len(np.unique(obs.point))
    if n_multi < 50:
        raise ValueError(f"only {n_multi} surface points are seen in two or more images; "
                         "multiview calibration needs overlapping images with range maps")
    fit_rig = rig is None if fit_rig is None else bool(fit_rig)
    rig = rig if rig is not None else Rig.symmetric(0.3, 5.0)
    prob = _Problem(obs, height, width, (gx, gy), smoothness)
    search = prob.subset(_SEARCH_POINTS)
    quick = max(3, iterations // 2)

    def solve(p: _Problem, light, ch: int, c: float, delta: float = 0.05) -> _ChannelFit:
        return _solve_channel(p, p.intensity[:, ch], light, c, kappa, quick, delta)

    def backscatters(p: _Problem, light) -> np.ndarray:
        out = np.zeros(3)
        if not fit_backscatter:
            return out
        for ch in range(3):
            vals = p.obs.intensity[:, ch]
            hi = 0.9 * float(np.percentile(vals[vals > 0], 2)) if (vals > 0).any() else 0.0
            if hi > 0:
                # The robust scale picks the backscatter best (it ignores shadows).
                out[ch] = _golden(lambda c, ch=ch: solve(p, light, ch, c).scale, 0.0, hi, 12)
        return out

    back = backscatters(search, search.light(rig))
    if fit_rig:
        offset = float(np.linalg.norm(rig.positions[0]))
        tilt = math.degrees(math.atan2(abs(rig.axes[0, 0]), rig.axes[0, 2]))

        # The rig by a smooth objective (the scale is a median: piecewise flat), Huber with
        # each channel's own threshold, so that the noisy dark channel does not dominate.
        light0 = search.light(rig)
        deltas = [_HUBER * solve(search, light0, ch, back[ch]).scale for ch in range(3)]

        def rig_loss(o: float, t: float) -> float:
            light = search.light(Rig.symmetric(o, t, rig.beam_exponent))
            return sum(solve(search, light, ch, back[ch], deltas[ch]).loss for ch in range(3))

        # Coordinate descent, two rounds (offset and tilt trade off a little): offset to
        # ~1 cm of a 1 m bracket, tilt to ~0.5 degree.
        for _ in range(2):
            offset = _golden(lambda o, t=tilt: rig_loss(o, t), *offset_bounds, 10)
            tilt = _golden(lambda t, o=offset: rig_loss(o, t), *tilt_bounds, 8)
        rig = Rig.symmetric(offset, tilt, rig.beam_exponent)
        back = backscatters(search, search.light(rig))

    light = prob.light(rig)
    fits = [_solve_channel(prob, prob.intensity[:, ch], light, back[ch], kappa, iterations)
            for ch in range(3)]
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
    return MultiviewFit(height, width, np.array([f.b for f in fits]), illumination, back,
                        float(kappa), rig, fit_rig, mean, std,
                        np.array([f.scale for f in fits]), len(obs), prob.n_points)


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
                        p, min_cos, out):
    """Per pixel: surface point (from ``ranges``), its unit normal (``normals``, facing the
    camera; NaN where unknown), the model's gain, the reflectance."""
    h, w, _ = image.shape
    x = np.empty(3)
    n = np.empty(3)
    weight = np.empty(positions.shape[0])
    reach = np.empty(positions.shape[0])
    for v in range(h):
        for u in range(w):
            d = ranges[v, u]
            if not (d > 0) or not (normals[v, u, 0] == normals[v, u, 0]):
                for ch in range(3):
                    out[v, u, ch] = np.nan
                continue
            _point(ranges, rays, v, u, x)
            for k in range(3):
                n[k] = normals[v, u, k]
            # Geometry of each strobe once (it does not depend on the channel).
            _strobe_light(x, n, positions, axes, p, min_cos, weight, reach)
            scatter = 1.0 - math.exp(-kappa * d)
            for ch in range(3):
                gain = 0.0
                for s in range(positions.shape[0]):
                    # light path: strobe to surface (reach), surface to camera (d)
                    gain += weight[s] * math.exp(log_a[v, u, ch] - b[ch] * (reach[s] + d))
                signal = image[v, u, ch] - back[ch] * scatter
                out[v, u, ch] = signal / gain if gain > 0 else np.nan


NORMAL_SMOOTHING = 0.01
"""Gaussian smoothing of the surface's tangents before the normals are taken, as a share of
the image's longer side: a mesh's triangles are larger than a pixel, and normals taken
pixel by pixel from its ray-cast range map jump at every edge, so dividing out the
Lambertian term printed the triangles into the image as bright and dark facets."""


def smooth_normals(ranges: np.ndarray, rays: np.ndarray, share: float = NORMAL_SMOOTHING
                   ) -> np.ndarray:
    """Unit surface normals ``(H, W, 3)`` (camera frame, facing the camera) of a range map.

    The tangents (central differences of the pixels' surface points, one-sided at the
    border, as :func:`numpy.gradient`) are smoothed by a Gaussian of ``share`` times the
    image's longer side, ignoring unknown pixels (normalised convolution), before their
    cross product: a plane keeps its exact normal (its tangents are smooth), a faceted mesh
    gets smooth ones. NaN where the range is unknown.
    """
    import cv2

    ranges = np.asarray(ranges, dtype=np.float32)
    points = ranges[..., None] * np.asarray(rays, dtype=np.float32)
    known = np.isfinite(ranges) & (ranges > 0)
    points[~known] = np.nan
    tangents = []
    for axis in (1, 0):
        tangent = np.gradient(points, axis=axis)
        valid = np.isfinite(tangent).all(axis=2)
        tangent[~valid] = 0.0
        sigma = share * max(ranges.shape)
        if sigma >= 0.5:
            weight = cv2.GaussianBlur(valid.astype(np.float32), (0, 0), sigma)
            tangent = cv2.GaussianBlur(tangent, (0, 0), sigma)
            with np.errstate(invalid="ignore", divide="ignore"):
                tangent = tangent / weight[..., None]
            valid = weight > 1e-3
        tangent[~valid] = np.nan
        tangents.append(tangent)
    normal = np.cross(tangents[0], tangents[1])
    with np.errstate(invalid="ignore", divide="ignore"):
        normal /= np.linalg.norm(normal, axis=2, keepdims=True)
        facing = np.where((normal * points).sum(axis=2, keepdims=True) > 0, -1.0, 1.0)
    normal = (normal * facing).astype(np.float32)
    normal[~known] = np.nan
    return np.ascontiguousarray(normal)


def reflectance_image(image: np.ndarray, ranges: np.ndarray, rays: np.ndarray,
                      fit: MultiviewFit) -> np.ndarray:
    """Unbalanced reflectance ``(H, W, 3)`` of an image; NaN where the range is unknown.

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
    """
    h, w = fit.height, fit.width
    for name, value, shape in (("image", image, (h, w, 3)), ("ranges", ranges, (h, w)),
                               ("rays", rays, (h, w, 3))):
        if not isinstance(value, np.ndarray) or value.shape != shape:
            got = value.shape if isinstance(value, np.ndarray) else type(value).__name__
            raise ValueError(f"{name} must have shape {shape}, got {got}")
    out = np.empty((h, w, 3), np.float32)
    ranges = np.ascontiguousarray(ranges, dtype=np.float32)
    rays = np.ascontiguousarray(rays, dtype=np.float32)
    _reflectance_kernel(np.ascontiguousarray(image, dtype=np.float32), ranges,
                        smooth_normals(ranges, rays), rays, fit.log_illumination(),
                        fit.attenuation, fit.backscatter, float(fit.kappa), fit.rig.positions,
                        fit.rig.axes, float(fit.rig.beam_exponent), _MIN_COS, out)
    return out


def correct_multiview(image: np.ndarray, ranges: np.ndarray, rays: np.ndarray,
                      fit: MultiviewFit, target_mean: float = 0.5, target_std: float = 0.16
                      ) -> np.ndarray:
    """Reflectance balanced to the target: ``m R + n`` with ``m = target_std / std(R)`` and
    ``n = target_mean - m mean(R)`` over the survey's surface points (grey world, Eq. 13-14).

    Returns float32, unclipped, NaN where the range is unknown.
    """
    mu_y, sigma_y = check_target(target_mean, target_std)
    gain = sigma_y / fit.reflectance_std
    offset = mu_y - gain * fit.reflectance_mean
    return (reflectance_image(image, ranges, rays, fit) * gain + offset).astype(np.float32)
