"""Applying the corrections to images (Eq. 8, 15 and 18-20).

:class:`CorrectionParams` carries everything a correction needs; build one from survey
statistics with :func:`correction_params` (or load one with
:func:`seacolour.model.load_model`) and apply it with :func:`correct_image`:

* ``"none"`` - exposure normalisation only: each image divided by its exposure factor
  (:mod:`seacolour.exposure`), no colour or lighting change; the baseline every other mode
  must beat (``--mode auto``);
* ``"greyworld"`` - ``I_y = m(lambda) I_x + n(lambda)`` (Eq. 8, 13-14);
* ``"pixel"`` - ``I_y = m(u, v, lambda) I_x + n(u, v, lambda)`` (Eq. 15-17);
* ``"attenuation"`` - ``I_y = m(u, v, lambda, d) I_x + n(u, v, lambda, d)`` (Eq. 18-20)
  with ``m = sigma_y / sigma_x(d)``, ``n = mu_y - m mu_x(d)``, ``mu_x(d) = a* exp(-b d) + c``
  (Eq. 21) and ``sigma_x(d) = a* exp(-b d) sigma_R`` (Eq. 22, reflectance in units of its
  mean, see :mod:`seacolour.fit`). Unknown ranges are filled from their known neighbours
  and the pixels at depth discontinuities take the filled range of their surroundings
  (:mod:`seacolour.rangemap`), so a hole in the mesh leaves no step and a silhouette no
  halo; images without any known range and pixels whose fit fell back use the per-pixel
  transform (Eq. 15);
* ``"multiview"`` - beyond the paper: the reflectance of a physical model calibrated from
  cross-view correspondences (:mod:`seacolour.multiview`), balanced by grey world; unknown
  ranges are filled from their known neighbours as above, and images without any known
  range (or without a camera) use the per-pixel transform.

Every mode first divides the image by its exposure factor (``gain``), when the model has
per-image exposures. What each mode needs and how it is applied is its entry in the mode
registry (:mod:`seacolour.modes`), where the corrections' kernels are too; this module
checks the arguments and dispatches.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from seacolour.checks import check_positive_int, check_target
from seacolour.errors import SeacolourError
from seacolour.exposure import ExposureFit
from seacolour.fit import STD_FLOOR, AttenuationFit, fit_attenuation, natural_target, upsample_fit
from seacolour.modes import (
    MODES,
    PAPER_MODES,
    SPREAD_RATIO,
    ModeName,
    fill_ranges,
    get_mode,
)
from seacolour.multiview import MultiviewFit
from seacolour.stats import SurveyStats, check_ranges, global_moments, pixel_moments

# MODES, PAPER_MODES, SPREAD_RATIO and fill_ranges are the registry's (seacolour.modes),
# named here too as this module's API has always had them.
__all__ = ["MODES", "PAPER_MODES", "SPREAD_RATIO", "CorrectionParams", "correct_image",
           "correction_params", "fill_ranges"]


@dataclass(frozen=True, eq=False)
class CorrectionParams:
    """Everything needed to correct images of one survey.

    Parameters
    ----------
    mode : {"none", "greyworld", "pixel", "attenuation", "multiview"} or str
        Which correction :func:`correct_image` applies: a mode of the registry
        (:data:`seacolour.modes.MODES`).
    target_mean, target_std : float
        Desired mean ``mu_y`` and standard deviation ``sigma_y`` of every channel.
    height, width : int
        Image size the parameters are for.
    global_mean, global_std : numpy.ndarray
        ``(3,)`` survey-wide moments per channel (Eq. 13-14).
    pixel_mean, pixel_std : numpy.ndarray
        ``(height, width, 3)`` per-pixel moments (Eq. 16-17), float32.
    fit : AttenuationFit, optional
        Attenuation parameters at grid resolution; required for mode ``"attenuation"``.
    multiview : MultiviewFit, optional
        The calibrated physical model; required for mode ``"multiview"``.
    samples : dict, optional
        Summary of the samples behind the parameters (see :func:`correction_params`).
    survey : dict, optional
        Free-form description of the survey (stored in the model file).
    exposure : ExposureFit, optional
        Per-image exposure factors; images are divided by theirs before any correction.
    selection : dict, optional
        How ``--mode auto`` chose the mode: every candidate's held-out scores, and why others
        were not applicable (see :func:`seacolour.pipeline.fit_survey`).
    natural : bool
        ``target_std`` was not given: each mode keeps the contrast its own corrected images
        have (:meth:`mode_target`), at the level ``target_mean``.
    mode_params : dict, optional
        Mode name -> the parameters its registry entry's ``fit`` hook found (JSON-able;
        :class:`seacolour.modes.CorrectionMode`); empty for the built-in modes.

    Attributes
    ----------
    a_star, b, c, sigma_r : numpy.ndarray or None
        ``(height, width, 3)`` float32 full-resolution attenuation maps, interpolated from
        ``fit`` by blending the fitted cells' curves (:func:`seacolour.fit.upsample_fit`).
    reason : numpy.ndarray or None
        ``(height, width, 3)`` uint8 fit outcome of each pixel's own cell (0 = fitted).
    """

    mode: ModeName | str
    target_mean: float
    target_std: float
    height: int
    width: int
    global_mean: np.ndarray
    global_std: np.ndarray
    pixel_mean: np.ndarray
    pixel_std: np.ndarray
    fit: AttenuationFit | None = None
    multiview: MultiviewFit | None = None
    samples: dict = field(default_factory=dict)
    survey: dict = field(default_factory=dict)
    exposure: ExposureFit | None = None
    selection: dict = field(default_factory=dict)
    natural: bool = False
    mode_params: dict = field(default_factory=dict)
    a_star: np.ndarray | None = field(init=False, default=None, repr=False)
    b: np.ndarray | None = field(init=False, default=None, repr=False)
    c: np.ndarray | None = field(init=False, default=None, repr=False)
    sigma_r: np.ndarray | None = field(init=False, default=None, repr=False)
    reason: np.ndarray | None = field(init=False, default=None, repr=False)

    def __post_init__(self) -> None:
        def put(name: str, value: object) -> None:
            object.__setattr__(self, name, value)

        spec = get_mode(self.mode)
        mean, std = check_target(self.target_mean, self.target_std)
        put("target_mean", mean)
        put("target_std", std)
        for name in ("height", "width"):
            put(name, check_positive_int(name, getattr(self, name)))
        size = (self.height, self.width, 3)
        for name, shape, dtype in (("global_mean", (3,), np.float64),
                                   ("global_std", (3,), np.float64),
                                   ("pixel_mean", size, np.float32),
                                   ("pixel_std", size, np.float32)):
            value = getattr(self, name)
            if not isinstance(value, np.ndarray) or value.shape != shape:
                got = value.shape if isinstance(value, np.ndarray) else type(value).__name__
                raise SeacolourError(f"{name} must be an array of shape {shape}, got {got}")
            value = np.ascontiguousarray(value, dtype=dtype)
            if not np.isfinite(value).all():
                raise SeacolourError(f"{name} has non-finite values")
            if name.endswith("std"):
                # Floor the spread once here: a gain sigma_y / sigma_x stays finite.
                value = np.maximum(value, dtype(STD_FLOOR))
            put(name, value)
        if self.exposure is not None and not isinstance(self.exposure, ExposureFit):
            raise SeacolourError(f"exposure must be an ExposureFit, got "
                                 f"{type(self.exposure).__name__}")
        for name in ("samples", "survey", "selection", "mode_params"):
            if not isinstance(getattr(self, name), dict):
                got = type(getattr(self, name)).__name__
                raise SeacolourError(f"{name} must be a dict, got {got}")
        fit = self.fit
        if fit is not None:
            if not isinstance(fit, AttenuationFit):
                raise SeacolourError(f"fit must be an AttenuationFit, got {type(fit).__name__}")
            if (fit.height, fit.width) != (self.height, self.width):
                raise SeacolourError(f"fit is for {fit.width}x{fit.height} images, parameters for "
                                     f"{self.width}x{self.height}")
        elif spec.needs_fit:
            raise SeacolourError(f"mode {self.mode!r} needs a fit (AttenuationFit)")
        if self.multiview is not None:
            if not isinstance(self.multiview, MultiviewFit):
                raise SeacolourError(f"multiview must be a MultiviewFit, got "
                                     f"{type(self.multiview).__name__}")
            if (self.multiview.height, self.multiview.width) != (self.height, self.width):
                raise SeacolourError("multiview fit is for another image size")
        elif spec.needs_geometry:
            raise SeacolourError(f"mode {self.mode!r} needs a multiview fit (MultiviewFit)")
        if fit is not None:
            h, w, g = self.height, self.width, fit.grid
            a_star, b, c, sigma_r = upsample_fit(fit)
            put("a_star", a_star)
            put("b", b)
            put("c", c)
            put("sigma_r", sigma_r)
            rows = np.arange(h) // g
            cols = np.arange(w) // g
            put("reason", np.ascontiguousarray(fit.reason[rows][:, cols]))

    @property
    def grid(self) -> int:
        """Grid stride of the attenuation fit (1 without a fit)."""
        return self.fit.grid if self.fit is not None else 1

    @property
    def edges(self) -> np.ndarray | None:
        """Range-bin edges of the fit (metres), None without a fit."""
        return self.fit.edges if self.fit is not None else None

    @property
    def diagnostics(self) -> dict:
        """Reason name -> number of (cell, channel) fits; empty without a fit."""
        return dict(self.fit.diagnostics) if self.fit is not None else {}

    def mode_target(self) -> tuple[float, float]:
        """The mean and standard deviation this mode maps every channel to.

        The given target, or with ``natural`` the survey's level ``target_mean`` and the
        relative contrast of this mode's own corrected images: ``target_std`` for
        ``none``/``greyworld`` (the survey's, :func:`seacolour.fit.natural_target`); for the
        modes that remove the lighting, the contrast of what is left, which the survey's
        overall contrast overstates (it holds the lighting's variation too, and mapping to
        it clipped 15% of a simulated survey's pixels to black): the median per-pixel
        ``std / mean`` (``pixel``), the median of the reflectance spread ``sigma_R`` (Eq.
        22: in units of the mean) where fitted and of the per-pixel ``std / mean`` where not
        (``attenuation``), the reflectances' ``std / mean`` (``multiview``).
        """
        contrast = get_mode(self.mode).contrast
        if not self.natural or contrast is None:
            return self.target_mean, self.target_std
        ratio = contrast(self)
        return self.target_mean, float(min(max(self.target_mean * ratio, STD_FLOOR), 0.5))

    def gain(self, stem: str) -> float:
        """Exposure factor of image ``stem`` (1 without exposures or for an unknown stem).

        Modes that do not model the lighting (``none``, ``greyworld``) take the exposure
        fit's free gains, the best exposure-only normalisation; the others the gains kept
        uncorrelated with the frames' range (:class:`seacolour.exposure.ExposureFit`).
        """
        if self.exposure is None:
            return 1.0
        return self.exposure.gain(stem, free=not get_mode(self.mode).models_lighting)

    def with_mode(self, mode: str) -> CorrectionParams:
        """The same statistics, fits and exposures, applied with another mode.

        The fits are kept whatever the mode, so one model can be applied (``--compare``)
        and inspected in every mode it was fitted for.
        """
        return CorrectionParams(
            mode=mode, target_mean=self.target_mean, target_std=self.target_std,
            height=self.height, width=self.width, global_mean=self.global_mean,
            global_std=self.global_std, pixel_mean=self.pixel_mean, pixel_std=self.pixel_std,
            fit=self.fit, multiview=self.multiview,
            samples=self.samples, survey=self.survey, exposure=self.exposure,
            selection=self.selection, natural=self.natural, mode_params=self.mode_params)


def _summary(values: np.ndarray) -> dict:
    if values.size == 0:
        return {"min": 0, "median": 0.0, "max": 0}
    return {"min": int(values.min()), "median": float(np.median(values)),
            "max": int(values.max())}


def correction_params(stats: SurveyStats, mode: ModeName | str = "attenuation", *,
                      fit: AttenuationFit | None = None,
                      multiview: MultiviewFit | None = None,
                      target_mean: float | None = None, target_std: float | None = None,
                      survey: dict | None = None,
                      fit_options: dict | None = None,
                      exposure: ExposureFit | None = None) -> CorrectionParams:
    """Correction parameters from survey statistics.

    Parameters
    ----------
    stats : SurveyStats
        Accumulated statistics.
    mode : {"none", "greyworld", "pixel", "attenuation", "multiview"} or str, optional
        Correction to apply (a mode of :data:`seacolour.modes.MODES`); every registered
        mode's ``fit`` hook runs on ``stats`` (``mode_params``).
    fit : AttenuationFit, optional
        A fit of ``stats``; for mode ``"attenuation"`` without one, ``fit_attenuation(stats,
        **fit_options)`` is run.
    multiview : MultiviewFit, optional
        The calibrated model (required for mode ``"multiview"``).
    target_mean, target_std : float, optional
        Desired mean and standard deviation of every channel; by default the survey's own
        level and contrast (:func:`seacolour.fit.natural_target`; the paper uses 0.5 and
        0.16, which turns dark real surveys into a bright haze).
    survey : dict, optional
        Free-form survey description carried into the model file.
    fit_options : dict, optional
        Keyword arguments of :func:`seacolour.fit.fit_attenuation`.
    exposure : ExposureFit, optional
        The images' exposure factors (``stats`` must have been gathered on images divided
        by them).

    Returns
    -------
    CorrectionParams
        With ``samples`` summarising the statistics: images, images with a range map,
        range samples outside the bin edges, and min/median/max of the samples per pixel
        (over pixels and channels) and of the range samples per grid cell.
    """
    if not isinstance(stats, SurveyStats):
        raise SeacolourError(f"stats must be a SurveyStats, got {type(stats).__name__}")
    spec = get_mode(mode)
    g_mean, g_std = global_moments(stats)
    natural = natural_target(g_mean, g_std)
    is_natural = target_std is None
    target_mean = natural[0] if target_mean is None else target_mean
    target_std = natural[1] if target_std is None else target_std
    check_target(target_mean, target_std)
    if fit is not None and fit_options:
        raise SeacolourError("pass either fit or fit_options, not both")
    if fit is None and spec.needs_fit:
        fit = fit_attenuation(stats, **(fit_options or {}))
    if fit is not None and (fit.height, fit.width, fit.grid) != (stats.height, stats.width,
                                                                 stats.grid):
        raise SeacolourError("fit does not belong to stats (image size or grid differ)")
    p_mean, p_std = pixel_moments(stats)
    # every registered mode's own parameters, so that one model serves each (with_mode)
    mode_params = {name: m.fit(stats) for name, m in MODES.items() if m.fit is not None}
    samples = {
        "images": stats.n_images,
        "images_with_range": stats.n_with_range,
        "out_of_range": stats.n_out_of_range,
        "grid": stats.grid,
        "bins": stats.bins,
        "pixel_samples": _summary(stats.pixel_count),
        "range_samples_per_cell": _summary(stats.bin_count.sum(axis=2)),
    }
    return CorrectionParams(
        mode=mode, target_mean=target_mean, target_std=target_std, height=stats.height,
        width=stats.width, global_mean=g_mean, global_std=g_std,
        pixel_mean=p_mean.astype(np.float32), pixel_std=p_std.astype(np.float32), fit=fit,
        multiview=multiview, samples=samples, survey=dict(survey or {}), exposure=exposure,
        natural=is_natural, mode_params=mode_params)


def correct_image(image: np.ndarray, ranges: np.ndarray | None, params: CorrectionParams,
                  target_mean: float | None = None, target_std: float | None = None,
                  rays: np.ndarray | None = None, gain: float = 1.0,
                  stem: str | None = None) -> np.ndarray:
    """Correct one image (Eq. 8, 15 or 18, or the multiview model, by ``params.mode``).

    Parameters
    ----------
    image : numpy.ndarray
        ``(H, W, 3)`` float32 (or float64) linear intensities, the size of ``params``.
    ranges : numpy.ndarray or None
        ``(H, W)`` range map in metres, NaN where unknown; None for an image without one.
        Only the range modes use it. Mode ``"attenuation"`` fills its unknown ranges and
        depth edges from their neighbours (:func:`fill_ranges`) and holds ranges outside
        the fit's bin edges at the nearest edge.
    params : CorrectionParams
        The survey's parameters.
    target_mean, target_std : float, optional
        Override the desired mean and standard deviation carried by ``params``
        (default: the paper's 0.5 and 0.16 unless ``params`` says otherwise).
    rays : numpy.ndarray, optional
        ``(H, W, 3)`` unit camera-frame pixel rays of the image's camera; mode
        ``"multiview"`` needs them (with the range map) to place each pixel's surface point.
        Without them, or without a range map, it falls back to the per-pixel transform.
    gain : float
        The image's exposure factor (``params.gain(stem)``): the image is divided by it
        first, as the statistics were.
    stem : str, optional
        The image's stem: mode ``"multiview"`` takes its own fitted exposure gain and ambient
        light (:meth:`seacolour.multiview.MultiviewFit.view_terms`).

    Returns
    -------
    numpy.ndarray
        ``(H, W, 3)`` float32 in [0, 1]: clipped, never NaN or inf (a NaN input becomes 0).
    """
    if not isinstance(params, CorrectionParams):
        raise SeacolourError(f"params must be a CorrectionParams, got {type(params).__name__}")
    h, w = params.height, params.width
    if not isinstance(image, np.ndarray):
        raise SeacolourError(f"image must be a numpy array, got {type(image).__name__}")
    if image.ndim != 3 or image.shape[2] != 3:
        raise SeacolourError(f"image must have shape (H, W, 3), got {image.shape}")
    if image.shape[:2] != (h, w):
        raise SeacolourError(f"image is {image.shape[1]}x{image.shape[0]} (width x height) but "
                             f"the parameters are for {w}x{h} images")
    if image.dtype not in (np.float32, np.float64):
        raise SeacolourError(f"image must be float32 (or float64), got dtype {image.dtype}")
    if ranges is not None:
        ranges = check_ranges("ranges", ranges, h, w)
    mode_mean, mode_std = params.mode_target()
    mu_y, sigma_y = check_target(mode_mean if target_mean is None else target_mean,
                                 mode_std if target_std is None else target_std)
    if not (isinstance(gain, (int, float, np.floating)) and math.isfinite(gain) and gain > 0):
        raise SeacolourError(f"gain must be a finite number > 0, got {gain!r}")
    image = np.ascontiguousarray(image)
    if gain != 1.0:
        image = image / np.float32(gain)
    out = np.empty((h, w, 3), dtype=np.float32)
    return get_mode(params.mode).apply(image, ranges, params, out, mu_y, sigma_y, rays, stem)
