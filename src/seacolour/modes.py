"""The correction modes: one registry entry per mode (colour-science's method mappings style).

Each :class:`CorrectionMode` says what the mode needs (the attenuation fit, range maps, the
SfM model and a mesh), how it is fitted and stored in the model file, how it is applied to
an image, and where it comes from (the equations of Bryson et al., RSS 2012). Every stage
asks the registry (:data:`MODES`, :func:`get_mode`) instead of comparing mode names, so a new
mode is one :func:`register_mode` call and its own functions:

===============  ==============================================  ================
mode             correction                                      reference
===============  ==============================================  ================
``none``         exposure normalisation only                     the baseline
``greyworld``    ``I_y = m(lambda) I_x + n(lambda)``             Eq. 8-14
``pixel``        ``m(u, v, lambda)``, ``n(u, v, lambda)``        Eq. 15-17
``attenuation``  ``m(u, v, lambda, d)``, ``n(u, v, lambda, d)``  Eq. 18-22
``multiview``    reflectance of a calibrated physical model      beyond the paper
===============  ==============================================  ================

The per-mode corrections are here too (the kernels of Eq. 8 and 15-20); :func:`seacolour.
correct.correct_image` checks its arguments, divides by the exposure and dispatches.
"""

from __future__ import annotations

import math
import types
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numba import njit

from seacolour.checks import check_choice
from seacolour.errors import SeacolourError
from seacolour.fit import STD_FLOOR
from seacolour.multiview import correct_multiview
from seacolour.rangemap import known_ranges, refill_ranges
from seacolour.stats import SurveyStats

# The parameters a mode's functions take are seacolour.correct.CorrectionParams, which is
# built on this registry: typed Any here so that this module does not import it back.
CorrectionParams = Any

__all__ = ["MODES", "PAPER_MODES", "SPREAD_RATIO", "CorrectionMode", "FitModeName",
           "ModeName", "fill_ranges", "get_mode", "range_modes", "register_mode",
           "unregister_mode"]

#: The built-in correction modes' names.
ModeName = Literal["none", "greyworld", "pixel", "attenuation", "multiview"]
#: What ``fit`` and ``run`` take as a mode: a correction mode or ``auto`` (the best one).
FitModeName = Literal["auto", "none", "greyworld", "pixel", "attenuation", "multiview"]

#: ``apply(image, ranges, params, out, mu_y, sigma_y, rays, stem) -> out``: fill ``out``
#: (``(H, W, 3)`` float32) with the corrected ``image`` (already divided by its exposure),
#: mapped to mean ``mu_y`` and standard deviation ``sigma_y``, clipped to [0, 1].
ApplyFunction = Callable[..., np.ndarray]


@dataclass(frozen=True)
class CorrectionMode:
    """One correction mode: what it needs, how it is fitted, stored and applied.

    Parameters
    ----------
    name : str
        The mode's name (``--mode NAME``, the model file's ``mode``).
    label : str
        What it does, in a few words (report, ``inspect``).
    reference : str
        Where it comes from: the paper's equations, or ``beyond the paper``.
    apply : callable
        The correction of one image (:data:`ApplyFunction`).
    needs_fit : bool
        Needs the per-pixel attenuation fit (:class:`seacolour.fit.AttenuationFit`, stored as
        the model file's fit arrays).
    needs_ranges : bool
        Its correction uses the range maps: a survey without known ranges cannot have it.
    needs_geometry : bool
        Fitted from surface points seen in several images: needs the SfM model (``sfm/``),
        a mesh and the cameras' pixel rays (:mod:`seacolour.multiview`, stored as the model
        file's ``multiview``).
    paper : bool
        One of the paper's three modes (``run --compare`` writes them all).
    per_pixel : bool
        Uses the per-pixel statistics, which assume hundreds of images per pixel.
    moments : {"survey", "pixel", "range"} or None
        The moments its correction maps to the target, as the plots draw them: per channel
        over the survey (Eq. 13-14), per pixel (Eq. 16-17; also the fallback of the range
        modes), or per pixel and range (Eq. 21-22); None: none (exposure only).
    models_lighting : bool
        Removes the lighting: takes the exposure gains kept uncorrelated with range (else the
        free gains, the best exposure-only normalisation).
    contrast : callable, optional
        ``contrast(params) -> float``: the relative contrast (``std / mean``) of this mode's
        own corrected images, for a natural target; None: the survey's (target as given).
    fit : callable, optional
        ``fit(stats) -> dict``: the mode's own parameters from the survey statistics
        (:class:`seacolour.stats.SurveyStats`), JSON-serialisable; stored in the model file
        under ``mode_params[name]`` and read by ``apply`` as ``params.mode_params[name]``.
    fitted : str
        How it is fitted, in words (what ``fit`` runs for it).
    """

    name: str
    label: str
    reference: str
    apply: ApplyFunction
    needs_fit: bool = False
    needs_ranges: bool = False
    needs_geometry: bool = False
    paper: bool = False
    per_pixel: bool = False
    moments: Literal["survey", "pixel", "range"] | None = "pixel"
    models_lighting: bool = True
    contrast: Callable[[CorrectionParams], Any] | None = None
    fit: Callable[[SurveyStats], dict] | None = None
    fitted: str = ""


SPREAD_RATIO = 0.25
"""Least spread of the attenuation model, as a share of the pixel's own (Eq. 22's sigma(d))."""


@njit(cache=True, nogil=True)
def _finish(y):
    # NaN only comes from a NaN input; write it as 0 like seacolour.survey.io.write_image.
    if not (y == y):
        return np.float32(0.0)
    return np.float32(min(max(y, 0.0), 1.0))


@njit(cache=True, nogil=True)
def _correct_greyworld(image, gain, offset, out):
    height, width, _ = image.shape
    for v in range(height):
        for u in range(width):
            for ch in range(3):
                out[v, u, ch] = _finish(gain[ch] * np.float64(image[v, u, ch]) + offset[ch])


@njit(cache=True, nogil=True)
def _correct_pixelwise(image, ranges, use_range, a_star, b, c, sigma_r, reason,
                       p_mean, p_std, d_lo, d_hi, mu_y, sigma_y, floor, out):
    ratio = np.float32(SPREAD_RATIO)
    # float32 arithmetic (the maps are float32): twice as fast as float64, exp above all,
    # and its rounding (1e-7 relative) is far below a 16-bit output's step (1.5e-5).
    height, width, _ = image.shape
    lo, hi = np.float32(d_lo), np.float32(d_hi)
    mean, spread, least = np.float32(mu_y), np.float32(sigma_y), np.float32(floor)
    for v in range(height):
        for u in range(width):
            d = np.float32(ranges[v, u]) if use_range else np.float32(np.nan)
            known = math.isfinite(d)
            if known:
                # Hold the model at the ranges it was fitted on; extrapolating the
                # exponential far beyond them sends sigma_x to 0 and the gain to infinity.
                d = min(max(d, lo), hi)
            for ch in range(3):
                if known and reason[v, u, ch] == 0:
                    g = a_star[v, u, ch] * math.exp(-b[v, u, ch] * d)
                    mu = g + c[v, u, ch]
                    sd = g * sigma_r[v, u, ch]
                    # A curve fitted to few or scene-dominated samples can predict almost
                    # no spread at some range: its gain then turns noise into black, blue
                    # and red speckle. Bound the gain at SPREAD_RATIO times the pixel's.
                    bound = ratio * p_std[v, u, ch]
                    if sd < bound:
                        sd = bound
                else:
                    mu = p_mean[v, u, ch]
                    sd = p_std[v, u, ch]
                if not (sd > least):
                    sd = least
                y = mean + spread * (np.float32(image[v, u, ch]) - mu) / sd
                out[v, u, ch] = _finish(y)


def fill_ranges(ranges: np.ndarray) -> np.ndarray | None:
    """The range map a range-dependent correction uses: no holes, no depth edges.

    Unknown ranges are filled smoothly from their known neighbours, and the pixels near a
    depth discontinuity (:func:`seacolour.rangemap.depth_edges`) are refilled likewise from
    their surroundings: a range map from an imperfect mesh puts the near surface's range on
    pixels of the far one (and vice versa) along a silhouette, which Eq. 18-20 turns into
    a bright or dark halo, and switching a hole's pixels to another correction (Eq. 15)
    leaves a step at its border.

    Parameters
    ----------
    ranges : numpy.ndarray
        ``(H, W)`` range map, NaN (or <= 0) where unknown.

    Returns
    -------
    numpy.ndarray or None
        ``(H, W)`` float32 ranges, all known; None if the map has no known range.
    """
    if not known_ranges(ranges).any():
        return None
    return np.ascontiguousarray(refill_ranges(np.asarray(ranges, dtype=np.float32)),
                                dtype=np.float32)


_DUMMY_RANGES = np.full((1, 1), np.nan, dtype=np.float32)
_DUMMY_MAP = np.zeros((1, 1, 3), dtype=np.float32)
_DUMMY_REASON = np.ones((1, 1, 3), dtype=np.uint8)


def _apply_none(image, ranges, params, out, mu_y, sigma_y, rays, stem) -> np.ndarray:
    np.clip(np.nan_to_num(image, nan=0.0), 0.0, 1.0, out=out)
    return out


def _apply_greyworld(image, ranges, params, out, mu_y, sigma_y, rays, stem) -> np.ndarray:
    gain = sigma_y / params.global_std
    _correct_greyworld(image, gain, mu_y - gain * params.global_mean, out)
    return out


def _apply_pixel(image, ranges, params, out, mu_y, sigma_y, rays, stem) -> np.ndarray:
    _correct_pixelwise(image, _DUMMY_RANGES, False, _DUMMY_MAP, _DUMMY_MAP, _DUMMY_MAP,
                       _DUMMY_MAP, _DUMMY_REASON, params.pixel_mean, params.pixel_std,
                       0.0, 1.0, mu_y, sigma_y, STD_FLOOR, out)
    return out


def _apply_attenuation(image, ranges, params, out, mu_y, sigma_y, rays, stem) -> np.ndarray:
    if ranges is not None:
        ranges = fill_ranges(ranges)
    if ranges is None:  # no known range in the image: the per-pixel transform (Eq. 15)
        return _apply_pixel(image, ranges, params, out, mu_y, sigma_y, rays, stem)
    edges = params.fit.edges
    _correct_pixelwise(image, np.ascontiguousarray(ranges), True, params.a_star, params.b,
                       params.c, params.sigma_r, params.reason, params.pixel_mean,
                       params.pixel_std, float(edges[0]), float(edges[-1]), mu_y, sigma_y,
                       STD_FLOOR, out)
    return out


def _apply_multiview(image, ranges, params, out, mu_y, sigma_y, rays, stem) -> np.ndarray:
    if ranges is None or rays is None:  # no surface point to place: Eq. 15
        return _apply_pixel(image, ranges, params, out, mu_y, sigma_y, rays, stem)
    h, w = params.height, params.width
    rays = np.asarray(rays)
    if rays.shape != (h, w, 3):
        raise SeacolourError(f"rays must have shape {(h, w, 3)}, got {rays.shape}")
    physical = correct_multiview(image, ranges, rays, params.multiview, mu_y, sigma_y,
                                 stem=stem)
    _apply_pixel(image, ranges, params, out, mu_y, sigma_y, rays, stem)
    known = np.isfinite(physical)
    out[known] = np.clip(physical[known], 0.0, 1.0)
    return out


def _pixel_contrast(params: CorrectionParams) -> Any:
    return np.median(params.pixel_std / np.maximum(params.pixel_mean, STD_FLOOR))


def _attenuation_contrast(params: CorrectionParams) -> Any:
    # What each pixel and channel is corrected with: Eq. 22's sigma_R where fitted, the
    # per-pixel spread where it falls back (a whole channel may, e.g. one that does not
    # decay with range), so a fallback channel is not stretched to the fitted channels'
    # contrast and clipped.
    return np.median(np.where(params.reason == 0, params.sigma_r,
                              params.pixel_std / np.maximum(params.pixel_mean, STD_FLOOR)))


def _multiview_contrast(params: CorrectionParams) -> Any:
    mv = params.multiview
    return np.mean(mv.reflectance_std / np.maximum(mv.reflectance_mean, STD_FLOOR))


_REGISTRY: dict[str, CorrectionMode] = {}
#: Every registered mode by name, simplest first: exposure only, the paper's three, ours,
#: then any registered later (:func:`register_mode`). A read-only view of the registry.
MODES: Mapping[str, CorrectionMode] = types.MappingProxyType(_REGISTRY)


def register_mode(mode: CorrectionMode, *, replace: bool = False) -> CorrectionMode:
    """Add a correction mode to the registry (after the others); returns it.

    Every stage then offers it: :func:`seacolour.pipeline.fit_survey` fits it (its ``fit``
    hook runs on the survey statistics), the model file stores its parameters,
    :func:`seacolour.correct.correct_image` applies it and ``--mode auto`` scores it.

    Raises
    ------
    SeacolourError
        ``mode`` is not a :class:`CorrectionMode`, its name is ``auto`` or taken (and not
        ``replace``).
    """
    if not isinstance(mode, CorrectionMode):
        raise SeacolourError(f"mode must be a CorrectionMode, got {type(mode).__name__}")
    if mode.name == "auto" or not mode.name.isidentifier():
        raise SeacolourError(f"a mode's name must be an identifier other than 'auto', got "
                             f"{mode.name!r}")
    if mode.name in _REGISTRY and not replace:
        raise SeacolourError(f"mode {mode.name!r} is already registered")
    _REGISTRY[mode.name] = mode
    return mode


def unregister_mode(name: str) -> None:
    """Remove a mode added by :func:`register_mode` (not a built-in one)."""
    if name in _BUILTIN:
        raise SeacolourError(f"mode {name!r} is built in")
    get_mode(name)
    del _REGISTRY[name]


def get_mode(name: object) -> CorrectionMode:
    """The registered mode called ``name`` (``validate_method`` style).

    >>> get_mode("pixel").reference
    'Eq. 15-17'

    Raises
    ------
    SeacolourError
        No mode has that name; the message lists them.
    """
    return _REGISTRY[check_choice("mode", name, _REGISTRY)]


def range_modes() -> tuple[str, ...]:
    """The registered modes whose correction uses the range maps."""
    return tuple(name for name, mode in _REGISTRY.items() if mode.needs_ranges)


for _mode in (
    CorrectionMode(
        "none", "exposure normalisation only", "the baseline every other mode must beat",
        _apply_none, moments=None, models_lighting=False,
        fitted="nothing: each image is divided by its exposure factor"),
    CorrectionMode(
        "greyworld", "per-channel grey world (Eq. 8-14)", "Eq. 8-14", _apply_greyworld,
        paper=True, moments="survey", models_lighting=False,
        fitted="the survey-wide mean and standard deviation per channel (Eq. 13-14)"),
    CorrectionMode(
        "pixel", "per-pixel grey world (Eq. 15-17)", "Eq. 15-17", _apply_pixel, paper=True,
        per_pixel=True, contrast=_pixel_contrast,
        fitted="the mean and standard deviation per pixel and channel (Eq. 16-17)"),
    CorrectionMode(
        "attenuation", "per pixel and range (Eq. 18-22)", "Eq. 18-22", _apply_attenuation,
        needs_fit=True, needs_ranges=True, paper=True, per_pixel=True, moments="range",
        contrast=_attenuation_contrast,
        fitted="mu(d) = a* exp(-b d) + c and sigma(d) = a* exp(-b d) sigma_R per grid cell "
               "and channel (Eq. 21-22, seacolour.fit.fit_attenuation)"),
    CorrectionMode(
        "multiview", "physical model from multiview correspondences", "beyond the paper",
        _apply_multiview, needs_ranges=True, needs_geometry=True,
        contrast=_multiview_contrast,
        fitted="water, strobes and ambient light calibrated from surface points seen in "
               "several images (seacolour.multiview.fit_multiview)"),
):
    register_mode(_mode)
_BUILTIN = frozenset(_REGISTRY)
del _mode

#: The paper's three modes (``run --compare`` writes each).
PAPER_MODES = tuple(name for name, mode in _REGISTRY.items() if mode.paper)
