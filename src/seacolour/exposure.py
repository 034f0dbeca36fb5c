"""Per-image exposure: from EXIF when the camera recorded it, else from correspondences.

Cameras on ROVs and in divers' hands expose each frame on their own (auto-exposure), so the
same surface point is brighter in one frame than in the next by a factor that has nothing to
do with water or lights. Every correction assumes a fixed exposure; this module finds the
factor of each image so that frames can be normalised before anything else:

* from EXIF, the sensor signal is proportional to ``exposure_time * ISO / f_number**2``
  (:func:`exposure_from_values`);
* otherwise from SfM tracks seen in several frames (:func:`fit_exposure`): in log luminance
  ``log Y_obs = log R_point + log g_image``, solved by sparse least squares with a Huber
  loss (glints, fish and marine snow are outliers), one gain per image shared by the three
  channels.

Only ratios between images are known: the gains are normalised to a geometric mean of 1,
so normalising keeps the survey's overall brightness (the global scale is grey world's).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from seacolour.errors import SeacolourError

__all__ = ["ExposureFit", "TrackAttenuation", "attenuation_from_tracks", "exposure_from_values",
           "fit_exposure"]

_DARK = 2.0 / 255.0  # below: log luminance is mostly noise and quantisation
_BRIGHT = 0.98  # above, in any channel: clipped, the ratio is wrong
STROBE_POWER = 1.75
"""Fall-off with range, as the power ``p`` of an equivalent ``d**-p``, below which the lighting
does not look like camera-mounted strobes: those fall off about as the inverse square or
faster (``p >= 2``, more with the attenuation on the light's path; 3.3 measured on the
simulator), sunlight only with the water's attenuation along the view (``p`` about ``b * d``:
1.2-1.5 +- 0.7 measured on the sunlit, shallow whitepoint-rov set)."""
#: Below this share of the tracks' fall-off with range, the frames' own brightness is taken
#: to be held by the camera (auto-exposure; :attr:`ExposureFit.held_by_camera`).
AUTO_EXPOSURE_SHARE = 0.5

#: Standard errors by which the fall-off must clear ``STROBE_POWER`` to show strobes, or
#: fall short of it to show none (on 20 real sunlit frames it was d^-1.2 to d^-1.5 +- 0.7
#: between SfM runs; on the simulator's strobe-lit presets d^-2.2 to d^-3.3 +- 0.07-0.12).
EVIDENCE_Z = 2.0
#: Steepest fall-off taken for lighting: the inverse square and the light's own attenuation
#: (``p`` about ``2 + b * d``: 4 with b = 1/m at 2 m; the simulator's strobes give 3.3).
#: Steeper is a fit that could not separate range from the frame's other terms.
MAX_STROBE_POWER = 6.0


@dataclass(frozen=True)
class ExposureFit:
    """One exposure factor per image.

    Attributes
    ----------
    gains : dict of str to float
        Image stem -> relative exposure (the image is ``gain`` times brighter than a frame
        of the survey's mean exposure); geometric mean 1 over the images found.
    source : str
        ``"exif"``, ``"correspondences"`` or ``"none"`` (no information: every gain 1).
    observations : int
        Observations used (correspondences only).
    residual : float
        Robust spread of the log-luminance residuals (correspondences only; 0 otherwise).
    unconstrained : tuple of str
        Images without enough observations to fit a gain (kept at 1).
    range_effect : float
        How much brighter the range terms predict the nearest (5th percentile) surfaces than
        the farthest (95th), as a ratio (1: range does not set brightness).
    range_power : float
        ``range_effect`` as the power ``p`` of an equivalent ``d**-p`` fall-off (negative
        when brightness rises with range).
    range_constrained : bool
        ``gains`` are kept uncorrelated with the frames' mean range (the survey has range
        maps); ``free_gains`` are not.
    free_gains : dict of str to float
        With ``range_constrained`` and lighting not shown to follow range (no strobes, or
        not enough range variation to tell, :attr:`lighting_evidence`): the gains fitted
        without that constraint, the best exposure-only normalisation (modes that do not
        model the lighting use them); they also take the part of the lighting that follows
        a frame's altitude, which the range modes need to see. Empty otherwise.
    frame_power : float
        How the frames' own mean brightness falls with their mean range, as the power ``p``
        of ``d**-p`` over the images (None without range terms or range variation between
        frames). At a fixed exposure it is about ``range_power``; a camera that exposes each
        frame by its own brightness (auto-exposure) holds it near 0, and then, in a survey
        seen from one direction, a frame's gain and the water's attenuation cannot be told
        apart from the images (see :func:`fit_exposure`).
    range_power_error : float
        Standard error of ``range_power`` (clustered by image; 0 when not measured, as in
        models written before it was). With little range variation, or range nearly
        collinear with the distance from the image centre (one viewing direction through a
        wide lens), it is large and the fall-off tells nothing about the lighting:
        :attr:`lighting_evidence` says so.
    """

    gains: dict[str, float] = field(default_factory=dict)
    source: str = "none"
    observations: int = 0
    residual: float = 0.0
    unconstrained: tuple[str, ...] = ()
    range_effect: float = 1.0
    range_constrained: bool = False
    range_power: float = 0.0
    free_gains: dict[str, float] = field(default_factory=dict)
    frame_power: float | None = None
    range_power_error: float = 0.0

    def gain(self, stem: str, free: bool = False) -> float:
        """The factor of image ``stem`` (1 when unknown); ``free``: from ``free_gains``
        where there are any."""
        gains = self.free_gains if free and self.free_gains else self.gains
        return float(gains.get(stem, 1.0))

    @property
    def fall_off(self) -> str:
        """``range_power`` as text, with its standard error where measured."""
        power = f"d^{-self.range_power:+.1f}"
        if not np.isfinite(self.range_power_error):
            return f"{power} (its error not measurable)"
        if self.range_power_error > 0:
            return f"{power} +/- {self.range_power_error:.1f}"
        return power

    @property
    def lighting_evidence(self) -> str:
        """What the fall-off with range says of the lighting: ``"strobes"`` (``range_power``
        at least ``STROBE_POWER`` by ``EVIDENCE_Z`` standard errors), ``"none"`` (below it
        by as many: no camera-mounted strobes), ``"unclear"`` (the data cannot tell, or the
        fall-off, either way, is steeper than ``MAX_STROBE_POWER``, which no lighting
        gives), or
        ``""`` without range-constrained gains."""
        if not self.range_constrained:
            return ""
        margin = EVIDENCE_Z * self.range_power_error
        if abs(self.range_power) > MAX_STROBE_POWER:
            return "unclear"  # steeper than any lighting: a degenerate fit, no verdict
        if self.range_power - margin >= STROBE_POWER:
            return "strobes"
        if self.range_power + margin < STROBE_POWER:
            return "none"
        return "unclear"

    @property
    def held_by_camera(self) -> bool:
        """The camera held each frame's brightness (unrecorded auto-exposure): with strobe
        lighting shown (:attr:`lighting_evidence`) the frames' mean brightness falls with
        their range by less than ``AUTO_EXPOSURE_SHARE`` of the fall-off the tracks show;
        at a fixed exposure both are the same fall-off."""
        return (self.lighting_evidence == "strobes" and self.frame_power is not None
                and self.frame_power < AUTO_EXPOSURE_SHARE * self.range_power)

    @property
    def spread(self) -> float:
        """Brightest over darkest exposure (1 when every gain is equal)."""
        if not self.gains:
            return 1.0
        values = np.array(list(self.gains.values()))
        return float(values.max() / values.min())

    def to_dict(self) -> dict:
        return {"source": self.source, "gains": dict(self.gains),
                "observations": self.observations, "residual": self.residual,
                "unconstrained": list(self.unconstrained),
                "range_effect": self.range_effect, "range_constrained": self.range_constrained,
                "range_power": self.range_power, "free_gains": dict(self.free_gains),
                "frame_power": self.frame_power,
                # JSON has no infinity: None is an error that could not be measured
                "range_power_error": (self.range_power_error
                                      if np.isfinite(self.range_power_error) else None)}

    @classmethod
    def from_dict(cls, data: dict) -> ExposureFit:
        gains = {str(k): float(v) for k, v in dict(data.get("gains") or {}).items()}
        free = {str(k): float(v) for k, v in dict(data.get("free_gains") or {}).items()}
        if not all(np.isfinite(v) and v > 0 for v in (*gains.values(), *free.values())):
            raise SeacolourError("exposure gains must be finite and positive")
        return cls(gains, str(data.get("source", "none")), int(data.get("observations", 0)),
                   float(data.get("residual", 0.0)),
                   tuple(str(s) for s in data.get("unconstrained", ())),
                   float(data.get("range_effect", 1.0)), bool(data.get("range_constrained")),
                   float(data.get("range_power", 0.0)), free,
                   None if data.get("frame_power") is None else float(data["frame_power"]),
                   float("inf") if "range_power_error" in data
                   and data["range_power_error"] is None
                   else float(data.get("range_power_error", 0.0)))


def _normalised(stems, values) -> dict[str, float]:
    values = np.asarray(values, dtype=np.float64)
    scale = np.exp(np.mean(np.log(values)))
    return {stem: float(v / scale) for stem, v in zip(stems, values, strict=True)}


def exposure_from_values(values: dict[str, float | None]) -> ExposureFit | None:
    """Gains from recorded exposures (``exposure_time * ISO / f_number**2`` per stem).

    Returns None unless every image has a positive, finite value: a survey with exposures
    recorded for only some frames cannot be normalised from them.

    Examples
    --------
    >>> fit = exposure_from_values({"a": 1 / 100, "b": 1 / 400})
    >>> round(fit.gain("a") / fit.gain("b"), 6), fit.source
    (4.0, 'exif')
    """
    if not values or any(v is None or not np.isfinite(v) or v <= 0 for v in values.values()):
        return None
    return ExposureFit(_normalised(list(values), list(values.values())), "exif")


def _largest_component(point: np.ndarray, image: np.ndarray, usable: np.ndarray,
                       n_images: int) -> np.ndarray:
    """Mask of the observations in the largest set of images linked by shared tracks.

    Gains of images that share no track with the rest are not comparable with theirs: only
    the largest connected part of the track graph is fitted, the rest keeps gain 1.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if not usable.any():
        return usable
    n_points = int(point.max()) + 1
    graph = coo_matrix((np.ones(int(usable.sum())),
                        (image[usable], n_images + point[usable])),
                       shape=(n_images + n_points, n_images + n_points))
    _, labels = connected_components(graph, directed=False)
    largest = np.bincount(labels[image[usable]]).argmax()
    return usable & (labels[image] == largest)


def fit_exposure(values: np.ndarray, point: np.ndarray, image: np.ndarray,
                 stems: list[str] | tuple[str, ...], *, covariates: np.ndarray | None = None,
                 range_terms: tuple[int, ...] = (), lighting_terms: tuple[int, ...] = (),
                 iterations: int = 5, huber: float = 0.1,
                 min_observations: int = 10) -> ExposureFit:
    """Per-image gains from the luminance of SfM tracks seen in several images.

    Solves ``log Y_obs = log R_point + log g_image`` in the least-squares sense, robustly
    (iteratively reweighted: a Huber loss first, ``huber`` in log units, 0.1 = 10%, then
    Tukey's biweight at 4.685 robust standard deviations), by sparse LSQR
    over the point reflectances and the image gains together (the track graph of a survey
    is a long chain: alternating means converge far too slowly on it).

    Parameters
    ----------
    values : numpy.ndarray
        ``(M, 3)`` linear RGB box samples of the observations.
    point, image : numpy.ndarray
        ``(M,)`` track and image index of each observation (image indexes ``stems``).
    stems : sequence of str
        The images.
    covariates : numpy.ndarray, optional
        ``(M, K)`` what else makes an observation brighter or darker, fitted as shared
        linear terms of the log luminance: e.g. ``log d`` and ``d`` (strobes' spreading and
        the water's attenuation: a strobe-lit frame taken from higher up is darker without
        any change of exposure) and the squared distance from the image centre
        (vignetting). Rows with a non-finite covariate are left out.
    range_terms : tuple of int
        Covariates that are functions of the range. A downward camera sees most of a frame
        from about one altitude, so a gain and the range terms explain a frame's brightness
        about equally well: the data cannot tell auto-exposure from a strobe-lit frame
        taken from higher up. With range terms the fit is done twice: ``free_gains``
        without constraint (and without ``lighting_terms``), then ``gains`` constrained to
        be uncorrelated over the images with the frames' mean of each range term, which
        gives all range-related brightness to the lighting, where the range modes model
        it (freeing it doubled the paper's mode's inconsistency on the simulator's Eq. 7
        preset, 0.036 -> 0.068). The free fit's fall-off is reported (``range_power``,
        with its standard error); the free gains are kept unless it shows strobes
        (:attr:`ExposureFit.lighting_evidence`).
        The first range term must be the log range.
    lighting_terms : tuple of int
        Covariates used only in the constrained fit (e.g. the asymmetric part of a
        quadratic over the frame: strobes mounted off the camera's axis light the frame
        unevenly, where lens vignetting is radial).
    iterations : int
        Reweighting rounds.
    huber : float
        Huber threshold on log-luminance residuals.
    min_observations : int
        Images with fewer usable observations keep gain 1 (listed as unconstrained), and
        so do images outside the largest set of images linked by shared tracks.

    Returns
    -------
    ExposureFit
        Gains with geometric mean 1 over the constrained images.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> R = rng.uniform(0.1, 0.5, 200)
    >>> g = np.array([1.0, 2.0, 0.5])
    >>> point = np.tile(np.arange(200), 3)
    >>> image = np.repeat(np.arange(3), 200)
    >>> values = (R[point] * g[image])[:, None] * np.ones(3)
    >>> fit = fit_exposure(values, point, image, ["a", "b", "c"])
    >>> round(fit.gain("b") / fit.gain("a"), 3), round(fit.gain("c") / fit.gain("a"), 3)
    (2.0, 0.5)
    """
    values = np.asarray(values, dtype=np.float64)
    point = np.asarray(point, dtype=np.int64)
    image = np.asarray(image, dtype=np.int64)
    stems = list(stems)
    if values.ndim != 2 or values.shape[1] != 3 or values.shape[0] != len(point) \
            or len(image) != len(point):
        raise SeacolourError("values must be (M, 3) with one point and image index per row")
    usable = (np.isfinite(values).all(axis=1) & (values.max(axis=1) < _BRIGHT))
    y = values @ np.array([0.2126, 0.7152, 0.0722])
    usable &= y > _DARK
    extra = np.zeros((len(point), 0)) if covariates is None else np.asarray(
        covariates, dtype=np.float64).reshape(len(point), -1)
    usable &= np.isfinite(extra).all(axis=1)
    per_image = np.bincount(image[usable], minlength=len(stems))
    usable &= per_image[image] >= min_observations
    # A track needs two usable views to tell gains apart.
    per_point = np.bincount(point[usable], minlength=point.max() + 1 if len(point) else 0)
    usable &= per_point[point] >= 2
    per_image = np.bincount(image[usable], minlength=len(stems))
    usable &= per_image[image] >= min_observations
    usable &= _largest_component(point, image, usable, len(stems))
    per_image = np.bincount(image[usable], minlength=len(stems))
    constrained = per_image >= min_observations
    loose = tuple(s for s, c in zip(stems, constrained, strict=True) if not c)
    if constrained.sum() < 2:
        return ExposureFit({s: 1.0 for s in stems}, "none", 0, 0.0, tuple(stems))
    p_ids, p_col = np.unique(point[usable], return_inverse=True)
    i_ids, i_col = np.unique(image[usable], return_inverse=True)
    n_p, n_i = len(p_ids), len(i_ids)
    target = np.log(y[usable])
    shared = extra[usable]
    shared = shared - shared.mean(axis=0)  # centred: the constant belongs to the points
    plain = [k for k in range(shared.shape[1]) if k not in lighting_terms]
    solution, residual, weights, slopes = _solve(target, p_col, i_col, n_p, n_i,
                                                 shared[:, plain], (), iterations, huber)
    plain_range = tuple(plain.index(k) for k in range_terms)
    effect, power = _range_effect(shared[:, plain], solution[n_p + n_i:], plain_range)
    slope, power_error = _power_error(shared[:, plain], solution[n_p + n_i:], residual,
                                      weights, slopes, p_col, i_col, n_p, n_i, plain_range)
    if slope < 0:  # brightness rises with range: no lighting from the camera does that
        power = -power

    def gains_of(solution: np.ndarray) -> dict[str, float]:
        log_gain = solution[n_p:n_p + n_i] - solution[n_p:n_p + n_i].mean()
        gains = {s: 1.0 for s in stems}
        for index, value in zip(i_ids, log_gain, strict=True):
            gains[stems[index]] = float(np.exp(value))
        return gains

    free = gains_of(solution)
    frame_power = _frame_power(target, shared[:, range_terms[0]] if range_terms else None,
                               i_col, n_i)
    constrained = bool(range_terms)
    if constrained:
        solution, residual, _, _ = _solve(target, p_col, i_col, n_p, n_i, shared,
                                          range_terms, iterations, huber)
    scale = 1.4826 * float(np.median(np.abs(residual - np.median(residual))))
    # Free gains only where the lighting does not follow range (no strobes): with strobes
    # they take the altitude's lighting for exposure (on the simulator they made the
    # exposure-only result less consistent than the raw images).
    fit = ExposureFit(gains_of(solution), "correspondences", len(target), scale, loose,
                      float(np.exp(effect)), constrained, float(power), {}, frame_power,
                      power_error)
    if constrained and fit.lighting_evidence != "strobes":
        fit = replace(fit, free_gains=free)
    if fit.held_by_camera:
        # The camera held each frame's level, so the frames' brightness change with
        # altitude is exposure, not lighting: the free gains are the exposure (on the
        # simulator's field preset, median error 3% against 30% for the constrained ones).
        return replace(fit, gains=free, free_gains=free)
    return fit


@dataclass(frozen=True)
class TrackAttenuation:
    """Eq. 7's ``b(lambda)`` and ``c(lambda)`` measured on SfM tracks
    (:func:`attenuation_from_tracks`).

    Attributes
    ----------
    b : tuple of float
        Per channel (R, G, B), in 1 / (the ranges' unit); NaN where not fitted.
    error : tuple of float
        Its standard error (infinite where it does not exist).
    offset : tuple of float
        ``c`` per channel, in the units of the exposure-normalised images.
    observations : tuple of int
        Observations the fit used, per channel.
    """

    b: tuple[float, float, float]
    error: tuple[float, float, float]
    offset: tuple[float, float, float]
    observations: tuple[int, int, int]

    def weights(self, prior_error: float | Sequence[float]) -> tuple[float, float, float]:
        """Per channel, the share of the tracks' ``b`` in an inverse-variance combination
        with another estimate whose error is ``prior_error`` (one, or one per channel):
        ``prior_error**2 / (prior_error**2 + error**2)``; 0 where ``b`` is not finite or is
        below 0 by more than 2 errors (no attenuation is negative).

        Examples
        --------
        >>> fit = TrackAttenuation((0.4, 0.3, -0.1), (0.01, 0.03, 0.01), (0, 0, 0), (9, 9, 9))
        >>> [round(w, 2) for w in fit.weights(0.01)]
        [0.5, 0.1, 0.0]
        >>> [round(w, 2) for w in fit.weights([0.01, 0.09, 0.01])]
        [0.5, 0.9, 0.0]
        """
        priors = np.broadcast_to(np.asarray(prior_error, dtype=np.float64), (3,))
        if not (priors >= 0).all():
            raise SeacolourError(f"prior_error must be >= 0, got {prior_error!r}")
        out = []
        for b, e, prior in zip(self.b, self.error, priors, strict=True):
            usable = bool(np.isfinite(b) and np.isfinite(e) and b >= -2.0 * e)
            total = prior ** 2 + e ** 2 if usable else 0.0
            out.append(float(prior ** 2 / total) if usable and total > 0 else 0.0)
        return tuple(out)

    def describe(self) -> str:
        """``b`` per channel with its error, as ``fit`` and ``inspect`` print it."""
        return " / ".join(f"{b:.3f} +/- {e:.3f}" if np.isfinite(b) else "n/a"
                          for b, e in zip(self.b, self.error, strict=True))


def _frame_basis(xy: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """Bilinear hat functions on a ``grid`` of nodes spanning the points ``xy``, less the
    first (the constant belongs to the points): a smooth free pattern over the frame."""
    nx, ny = grid
    out = np.zeros((len(xy), nx * ny))
    if not len(xy):
        return out[:, 1:]
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    span = np.where(hi > lo, hi - lo, 1.0)
    f = (xy - lo) / span * (np.array([nx, ny]) - 1)
    f = np.clip(f, 0.0, np.array([nx, ny]) - 1 - 1e-9)
    cell = f.astype(np.int64)
    t = f - cell
    rows = np.arange(len(xy))
    for dx in (0, 1):
        for dy in (0, 1):
            weight = (t[:, 0] if dx else 1 - t[:, 0]) * (t[:, 1] if dy else 1 - t[:, 1])
            np.add.at(out, (rows, (cell[:, 1] + dy) * nx + cell[:, 0] + dx), weight)
    return out[:, 1:]


def attenuation_from_tracks(values: np.ndarray, point: np.ndarray, image: np.ndarray,
                            ranges: np.ndarray, xy: np.ndarray, *,
                            offset: np.ndarray | Sequence[float] | None = None,
                            gains: np.ndarray | None = None, grid: tuple[int, int] = (7, 5),
                            iterations: int = 5, huber: float = 0.1,
                            min_observations: int = 10) -> TrackAttenuation:
    r"""Eq. 7's ``b(lambda)`` and ``c(lambda)`` from surface points seen at several ranges.

    Per channel, Eq. 7 for observation j of point p (an SfM track) in image i, at frame
    position :math:`(u, v)_j` and range :math:`d_j`, with the image's exposure :math:`g_i`:
    :math:`I_j / g_i - c = a(u, v) R_p e^{-b d_j}`, so

    .. math:: \log(I_j / g_i - c) = \log R_p + \log a(u, v)_j - b d_j + \epsilon_j,

    fitted by robust least squares (Huber, then Tukey, as :func:`fit_exposure`) with a
    reflectance per point (taken out by the within transformation), a smooth free pattern
    over the frame for :math:`\log a` (bilinear on ``grid`` nodes) and ``b``. Each point's
    own reflectance cancels, so coloured material at a biased range - boulder tops seen
    from closer, crusts - does not bend ``b``, where per-range grey-world statistics
    (Eq. 21) read it as attenuation (the paper's future work, Sec. VI). Without ``offset``,
    ``c`` is the value in ``[0, 0.9 x`` the 2nd percentile of the samples``]`` that
    maximises the profile likelihood of the samples themselves (the log-normal fit's
    :math:`m \log \hat\sigma + \sum_j \log(I_j / g_i - c)`, the second term the
    Jacobian of the log): the tracks see each point at several ranges, so the curvature of
    :math:`\log(I - c)` in ``d`` pins ``c`` too, where the grey-world fit trades it for
    ``b``. The error of ``b`` is the M-estimator's sandwich, clustered by image (as
    :func:`_power_error`), at the chosen ``c``.

    Parameters
    ----------
    values : numpy.ndarray
        ``(M, 3)`` linear RGB samples of the observations, as the camera recorded them.
    point, image : numpy.ndarray
        ``(M,)`` track and image index of each observation.
    ranges : numpy.ndarray
        ``(M,)`` range of each observation (non-finite or <= 0: left out).
    xy : numpy.ndarray
        ``(M, 2)`` frame position of each observation (any linear scale).
    offset : sequence of 3 float, optional
        Eq. 7's ``c`` per channel, in the units of ``values / gains``, if known; by
        default fitted (above).
    gains : numpy.ndarray, optional
        ``(M,)`` the exposure of each observation's image (default 1).
    grid : (int, int), optional
        Nodes of the frame pattern across and down.
    iterations, huber : optional
        Reweighting rounds and the Huber threshold in log units (:func:`fit_exposure`).
    min_observations : int, optional
        Images with fewer usable observations are left out.

    Returns
    -------
    TrackAttenuation

    Examples
    --------
    Three hundred points, each seen by three of five frames at ranges of 1.5-3.5 m, lit by a
    vignetted light, with backscatter: ``I = a(u, v) R exp(-0.4 d) + 0.02``.

    >>> rng = np.random.default_rng(0)
    >>> point = np.repeat(np.arange(300), 3)
    >>> image = np.concatenate([rng.choice(5, 3, replace=False) for _ in range(300)])
    >>> xy = rng.uniform(-1, 1, (900, 2))
    >>> d = rng.uniform(1.5, 3.5, 900)
    >>> reflectance = rng.uniform(0.2, 0.8, 300)[point]
    >>> light = 0.8 * np.exp(-0.3 * (xy ** 2).sum(axis=1))
    >>> clean = light * reflectance * np.exp(-0.4 * d) + 0.02
    >>> values = clean[:, None] * rng.lognormal(0.0, 0.01, (900, 3))  # 1% noise
    >>> fit = attenuation_from_tracks(values, point, image, d, xy)
    >>> bool(np.allclose(fit.b, 0.4, atol=0.03)), bool(np.allclose(fit.offset, 0.02, atol=0.005))
    (True, True)
    """
    values = np.asarray(values, dtype=np.float64)
    point = np.asarray(point, dtype=np.int64)
    image = np.asarray(image, dtype=np.int64)
    d = np.asarray(ranges, dtype=np.float64)
    xy = np.asarray(xy, dtype=np.float64)
    m = len(point)
    if values.shape != (m, 3) or image.shape != (m,) or d.shape != (m,) or xy.shape != (m, 2):
        raise SeacolourError("values must be (M, 3), point, image and ranges (M,) and xy "
                             "(M, 2)")
    g = np.ones(m) if gains is None else np.asarray(gains, dtype=np.float64)
    n_images = int(image.max()) + 1 if m else 0
    b, error, c, used = [np.nan] * 3, [np.inf] * 3, [0.0] * 3, [0] * 3
    with np.errstate(invalid="ignore", divide="ignore"):
        base = (np.isfinite(values).all(axis=1) & (values.max(axis=1) < _BRIGHT)
                & np.isfinite(d) & (d > 0) & np.isfinite(xy).all(axis=1) & np.isfinite(g)
                & (g > 0))
        normalised = values / g[:, None]
    for ch in range(3):
        y = normalised[:, ch]
        usable = base & (y > _DARK)
        if not usable.any():
            continue
        # The observations stay the same for every c tried (the likelihoods compare).
        c_max = 0.0 if offset is not None else 0.9 * float(np.percentile(y[usable], 2))
        lowest = float(offset[ch]) if offset is not None else 0.0
        usable &= y - max(c_max, lowest) > _DARK
        for _ in range(2):  # both counts depend on each other; twice settles them
            per_image = np.bincount(image[usable], minlength=n_images)
            usable &= per_image[image] >= min_observations
            per_point = np.bincount(point[usable], minlength=int(point.max()) + 1 if m else 0)
            usable &= per_point[point] >= 2
        usable = _largest_component(point, image, usable, n_images)
        if np.bincount(image[usable], minlength=n_images).astype(bool).sum() < 3:
            continue
        span = d[usable]
        if not span.max() - span.min() > 1e-6 * span.max():  # one range pins no b
            continue
        _, p_col = np.unique(point[usable], return_inverse=True)
        _, i_col = np.unique(image[usable], return_inverse=True)
        shared = np.column_stack([d[usable], _frame_basis(xy[usable], grid)])
        found = _track_channel(y[usable], shared, p_col, i_col, lowest, c_max, offset is None,
                               iterations, huber)
        if found is not None:
            b[ch], error[ch], c[ch] = found
            used[ch] = int(usable.sum())
    return TrackAttenuation(tuple(b), tuple(error), tuple(c), tuple(used))


def _track_channel(y: np.ndarray, shared: np.ndarray, p_col: np.ndarray, i_col: np.ndarray,
                   c_fixed: float, c_max: float, fit_c: bool, iterations: int, huber: float
                   ) -> tuple[float, float, float] | None:
    """One channel of :func:`attenuation_from_tracks`: ``(b, its error, c)``, or None."""
    from scipy.optimize import minimize_scalar

    def fitted(c: float) -> tuple[float, float, float] | None:
        return _within_points(np.log(y - c), shared, p_col, i_col, iterations, huber)

    def objective(c: float) -> float:
        found = fitted(c)
        if found is None:
            return float("inf")
        return len(y) * math.log(max(found[2], 1e-12)) + float(np.log(y - c).sum())

    c = c_fixed
    if not (fit_c and c_max > 0):
        found = fitted(c)
        return None if found is None else (-found[0], found[1], c)
    at_zero = objective(0.0)
    if not math.isfinite(at_zero):  # degenerate columns at every c: nothing to profile
        return None
    best = minimize_scalar(objective, bounds=(0.0, c_max), method="bounded",
                           options={"xatol": 1e-3 * c_max})
    c = float(best.x) if best.fun <= at_zero else 0.0
    # The error of b includes that of c: Gauss-Newton's column for c, d log(y - c) / dc,
    # joins the columns b is partialled on (weakly pinned c, in blue where b is small,
    # would otherwise leave b's error far too small).
    found = _within_points(np.log(y - c), shared, p_col, i_col, iterations, huber,
                           nuisance=1.0 / (y - c))
    return None if found is None else (-found[0], found[1], c)


def _least_squares(a: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``argmin |a x - y|`` through the normal equations (a tall, thin ``a``; the minimum
    norm solution where its columns are dependent, e.g. a frame node no point reaches)."""
    return np.linalg.lstsq(a.T @ a, a.T @ y, rcond=None)[0]


def _within_points(target: np.ndarray, shared: np.ndarray, p_col: np.ndarray,
                   i_col: np.ndarray, iterations: int, huber: float,
                   nuisance: np.ndarray | None = None) -> tuple[float, float, float] | None:
    """Robust ``target = R[p] + shared @ coef``: the first coefficient, its error and the
    residuals' robust scale.

    The point effects are taken out by the within transformation (each point's weighted
    mean subtracted), which leaves a small dense problem; reweighted as :func:`_solve`
    (Huber, then Tukey). The error is the M-estimator's sandwich clustered by image, with
    the CR1 factors (:func:`_power_error`); ``nuisance``: the linearised column of a
    parameter fitted outside (by profiling), which the error then accounts for. None when
    the columns are degenerate.
    """
    from scipy.sparse import csr_matrix

    m = shared.shape[0]
    n_p, n_i = int(p_col.max()) + 1, int(i_col.max()) + 1
    indicator = csr_matrix((np.ones(m), (p_col, np.arange(m))), shape=(n_p, m))

    def within(values: np.ndarray, w: np.ndarray) -> np.ndarray:
        total = indicator @ w
        mean = (indicator @ (values * w[:, None])) / np.where(total > 0, total, 1.0)[:, None]
        return values - mean[p_col]

    data = np.column_stack([target, shared])
    weights, slopes = np.ones(m), np.ones(m)
    rule = "squares"
    for round_ in range(max(1, iterations)):
        t = within(data, weights)
        root = np.sqrt(weights)
        coef = _least_squares(t[:, 1:] * root[:, None], t[:, 0] * root)
        residual = t[:, 0] - t[:, 1:] @ coef
        if round_ < iterations - 1:
            rule = "huber" if round_ == 0 else "tukey"
            weights = _robust_weights(residual, rule, huber)[0]
    weights, slopes = _robust_weights(residual, rule, huber)
    # Frisch-Waugh-Lovell: the first column partialled on the rest (and the points) with
    # psi' weights; its sandwich error, clustered by image.
    slopes = np.clip(slopes, 0.0, None)
    columns = data[:, 1:] if nuisance is None else np.column_stack([data[:, 1:], nuisance])
    t = within(columns, slopes)
    root = np.sqrt(slopes)
    rest = _least_squares(t[:, 1:] * root[:, None], t[:, 0] * root)
    partial = t[:, 0] - t[:, 1:] @ rest
    bread = float(slopes @ (partial * partial))
    kept = float(np.count_nonzero(slopes > 0))
    dof = kept - n_p - columns.shape[1] + 1
    if not bread > 0 or dof < 1 or n_i < 3:
        return None
    scores = np.bincount(i_col, partial * weights * residual, minlength=n_i)
    variance = float(scores @ scores) / bread ** 2 * n_i / (n_i - 1) * (kept - 1) / dof
    scale = 1.4826 * float(np.median(np.abs(residual)))
    return float(coef[0]), float(np.sqrt(max(variance, 0.0))), scale


#: Least spread (std of the frames' mean log range) for a fall-off between frames.
_FRAME_RANGE_SPREAD = 0.05


def _frame_power(log_y: np.ndarray, log_d: np.ndarray | None, i_col: np.ndarray, n_i: int
                 ) -> float | None:
    """The power ``p`` of ``d**-p`` with which the frames' mean log luminance falls with
    their mean log range (a regression over the images); None when the frames' ranges hardly
    differ."""
    if log_d is None or n_i < 3:
        return None
    count = np.bincount(i_col, minlength=n_i)
    frame_y = np.bincount(i_col, log_y, minlength=n_i) / count
    frame_d = np.bincount(i_col, log_d, minlength=n_i) / count
    frame_d = frame_d - frame_d.mean()
    if frame_d.std() < _FRAME_RANGE_SPREAD:
        return None
    return float(-(frame_d @ (frame_y - frame_y.mean())) / (frame_d @ frame_d))


def _range_effect(shared: np.ndarray, coefficients: np.ndarray, terms: tuple[int, ...]
                  ) -> tuple[float, float]:
    """How strongly the range terms set brightness: the spread (5th to 95th percentile, log
    units) of the brightness they predict, and that spread over the spread of log range
    (the first term), i.e. the power ``p`` of an equivalent ``d**-p`` fall-off."""
    if not terms:
        return 0.0, 0.0
    terms = list(terms)
    contribution = shared[:, terms] @ coefficients[terms]
    low, high = np.percentile(contribution, [5, 95])
    near, far = np.percentile(shared[:, terms[0]], [5, 95])
    effect = float(high - low)
    return effect, effect / max(float(far - near), 1e-6)


def _power_error(shared: np.ndarray, coefficients: np.ndarray, residual: np.ndarray,
                 weights: np.ndarray, slopes: np.ndarray, p_col: np.ndarray,
                 i_col: np.ndarray, n_p: int, n_i: int, terms: tuple[int, ...]
                 ) -> tuple[float, float]:
    """The fall-off as a slope and its standard error, clustered by image.

    The slope is ``p`` of ``d**-p`` as the range terms' predicted log brightness regressed
    on log range (about ``range_power``, with a sign: negative when brightness rises with
    range). Its error is the sandwich (cluster-robust, one cluster per image) error of the
    shared coefficients once the point and image effects are partialled out (the
    Frisch-Waugh-Lovell theorem), with the CR1 small-sample factors, carried to the slope.
    For the robust loss it is the M-estimator's sandwich: ``psi'`` (``slopes``, negative
    ones taken as 0) in the bread and the partialling, ``psi = weights * residual`` in the
    meat (on synthetic tracks with errors shared by frames, the error then matches the
    spread of the estimate over repeated surveys; without the ``psi'`` it was half of it).

    Range and the distance from the image centre are nearly collinear in a survey seen
    from one direction through a wide lens, so the split between the lighting's fall-off
    and vignetting can be ill-determined; this says how much.
    """
    if not terms or n_i < 3:
        return 0.0, float("inf")
    covariance = _coefficient_covariance(shared, residual, weights, slopes, p_col, i_col,
                                         n_p, n_i)
    if covariance is None:
        return 0.0, float("inf")
    n_k = shared.shape[1]
    log_d = shared[:, terms[0]] - shared[:, terms[0]].mean()
    gradient = np.zeros(n_k)
    gradient[list(terms)] = -(shared[:, list(terms)].T @ log_d) / max(log_d @ log_d, 1e-12)
    slope = float(gradient @ coefficients)
    return slope, float(np.sqrt(max(gradient @ covariance @ gradient, 0.0)))


def _coefficient_covariance(shared: np.ndarray, residual: np.ndarray, weights: np.ndarray,
                            slopes: np.ndarray, p_col: np.ndarray, i_col: np.ndarray,
                            n_p: int, n_i: int) -> np.ndarray | None:
    """The sandwich covariance of the shared coefficients of :func:`_solve`, clustered by
    image (see :func:`_power_error`); None where it does not exist (singular bread, too few
    degrees of freedom)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.linalg import lsqr

    m, n_k = shared.shape
    slopes = np.clip(slopes, 0.0, None)
    root = np.sqrt(slopes)
    rows = np.concatenate([np.arange(m), np.arange(m), np.full(n_i, m)])
    cols = np.concatenate([p_col, n_p + i_col, n_p + np.arange(n_i)])
    design = coo_matrix((np.concatenate([root, root, np.full(n_i, np.sqrt(m))]),
                         (rows, cols)), shape=(m + 1, n_p + n_i)).tocsr()
    partial = np.empty_like(shared)
    for k in range(n_k):
        effects = lsqr(design, np.concatenate([root * shared[:, k], [0.0]]), atol=1e-10,
                       btol=1e-10, iter_lim=20 * (n_p + n_i))[0]
        partial[:, k] = shared[:, k] - effects[p_col] - effects[n_p + i_col]
    bread = (partial * slopes[:, None]).T @ partial
    scores = np.zeros((n_i, n_k))
    np.add.at(scores, i_col, partial * (weights * residual)[:, None])
    try:
        inverse = np.linalg.inv(bread)
    except np.linalg.LinAlgError:
        return None
    # CR1 small-sample factors: the clusters', and the residuals' degrees of freedom, of
    # which the point effects take a large share (a point seen 3 times leaves 2)
    kept = float(np.count_nonzero(slopes > 0))
    dof = kept - n_p - n_i - n_k + 1
    if dof < 1:
        return None
    return (inverse @ (scores.T @ scores) @ inverse
            * n_i / (n_i - 1) * (kept - 1) / dof)


def _solve(target: np.ndarray, p_col: np.ndarray, i_col: np.ndarray, n_p: int, n_i: int,
           shared: np.ndarray, frame_terms: tuple[int, ...], iterations: int, huber: float
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robust sparse least squares of ``target = R[p] + g[i] + shared @ coef``.

    Constraint rows after the observations: the gauge (log gains sum to 0), then one per
    frame term (log gains orthogonal over the images to the frames' mean of that term).
    Returns the solution ``[R, g, coef]``, the residuals and the weights of the last solve.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.linalg import lsqr

    m, n_k = len(target), shared.shape[1]
    per_image_count = np.bincount(i_col, minlength=n_i).astype(np.float64)
    constraints = [np.ones(n_i)]
    for k in frame_terms:
        frame_mean = np.bincount(i_col, shared[:, k], minlength=n_i) / per_image_count
        frame_mean -= frame_mean.mean()
        norm = np.linalg.norm(frame_mean)
        if norm > 1e-9:
            constraints.append(frame_mean / norm * np.sqrt(n_i))
    n_c = len(constraints)
    rows = np.concatenate([np.arange(m), np.arange(m), np.repeat(np.arange(m), n_k),
                           np.repeat(m + np.arange(n_c), n_i)])
    cols = np.concatenate([p_col, n_p + i_col, np.tile(n_p + n_i + np.arange(n_k), m),
                           np.tile(n_p + np.arange(n_i), n_c)])
    # Strong enough to hold against m observation rows of weight <= 1.
    constraint_data = np.concatenate(constraints) * np.sqrt(m)
    weights = np.ones(m)
    solution = np.zeros(n_p + n_i + n_k)
    residual = target
    rule = "squares"
    for round_ in range(max(1, iterations)):
        w = np.sqrt(weights)
        data = np.concatenate([w, w, (shared * w[:, None]).ravel(), constraint_data])
        a = coo_matrix((data, (rows, cols)), shape=(m + n_c, n_p + n_i + n_k)).tocsr()
        rhs = np.concatenate([w * target, np.zeros(n_c)])
        solution = lsqr(a, rhs, atol=1e-10, btol=1e-10, iter_lim=20 * (n_p + n_i),
                        x0=solution)[0]
        residual = (target - solution[p_col] - solution[n_p + i_col]
                    - shared @ solution[n_p + n_i:])
        if round_ < iterations - 1:
            # Then Tukey's biweight at 4.685 robust sigmas: a Huber loss still lets glints
            # and fish pull every gain along a chain of frames; a redescending one does not.
            rule = "huber" if round_ == 0 else "tukey"
            weights = _robust_weights(residual, rule, huber)[0]
    return (solution, residual, *_robust_weights(residual, rule, huber))


def _robust_weights(residual: np.ndarray, rule: str, huber: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The loss's weight ``psi(e) / e`` and slope ``psi'(e)`` at each residual."""
    size = np.abs(residual)
    if rule == "squares":
        return np.ones_like(size), np.ones_like(size)
    if rule == "huber":
        inside = size <= huber
        return np.where(inside, 1.0, huber / np.maximum(size, 1e-12)), inside.astype(float)
    scale = max(1.4826 * float(np.median(size)), 1e-4)
    u2 = np.minimum((size / (4.685 * scale)) ** 2, 1.0)
    return (1.0 - u2) ** 2, (1.0 - u2) * (1.0 - 5.0 * u2)
