"""Diagnostic plots of a survey's correction (Fig. 4-6 of Bryson et al.).

* :func:`plot_pixel_fits` - Fig. 5/6: intensity against range at a few pixel locations over
  all survey images, per channel, with the model's mean curve ``mu_x(d) = a* exp(-b d) + c``
  (Eq. 21) and the curves ``mu_x(d) +- 3 sigma_x(d)``, ``sigma_x(d) = a* exp(-b d) sigma_R``
  (Eq. 22). The values come from one streaming pass (:func:`sample_pixels`); the curves
  from :func:`fit_curves`, which evaluates exactly what :func:`seacolour.correct.correct_image`
  uses at that pixel.
* :func:`plot_parameter_maps` - the fitted a*, b, c, sigma_R and R^2 per channel on the fit
  grid, the range samples per cell and the fallback reasons
  (:data:`seacolour.fit.REASONS`); for a model without a fit, the per-pixel grey-world
  mean and standard deviation (Eq. 16-17).
* :func:`plot_before_after` - example images of several image sets side by side (raw,
  pixel, attenuation, ...), and :func:`plot_histograms` - their per-channel intensity
  histograms (Fig. 4 style).
* :func:`make_plots` - all four with stable file names (:data:`PLOT_FILES`), by default in
  ``SURVEY/seacolour/plots/``.

Each ``plot_X(..., out)`` has a ``draw_X(...)`` twin (:func:`draw_pixel_fits`,
:func:`draw_parameter_maps`, :func:`draw_before_after`, :func:`draw_histograms`,
:func:`draw_illumination`, :func:`draw_exposure`) that returns the
:class:`matplotlib.figure.Figure` instead of writing it, for a notebook or a figure of one's
own; the example-image plots also take images in memory. ``plot_X`` is ``draw_X`` and a save:
the PNG is written atomically (rendered into memory, then
:func:`seacolour.survey.io.write_bytes_atomic`) and an existing file is only replaced with
``overwrite=True``. Matplotlib is imported on first use (keeps ``seacolour --help`` fast) and
only its object-oriented API with the Agg canvas is used: no pyplot global state, no
display needed. Library code never prints; the long pass reports ``progress(done, total)``.
"""

from __future__ import annotations

import io
import math
import os
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from itertools import chain
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from seacolour.checks import check_int, check_new_file
from seacolour.correct import CorrectionParams
from seacolour.errors import SeacolourError
from seacolour.exposure import ExposureFit
from seacolour.fit import REASONS, STD_FLOOR
from seacolour.layout import PLOTS_DIR
from seacolour.model import load_model
from seacolour.modes import MODES
from seacolour.progress import Progress, track
from seacolour.scheduler import default_workers
from seacolour.survey import (
    ImageOptions,
    Survey,
    SurveyError,
    SurveyItem,
    discover_survey,
    load_item,
    read_image,
)
from seacolour.survey.io import IMAGE_SUFFIXES, write_bytes_atomic

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "PLOT_FILES",
    "ImageSet",
    "PixelSamples",
    "default_pixels",
    "default_stems",
    "draw_before_after",
    "draw_exposure",
    "draw_histograms",
    "draw_illumination",
    "draw_parameter_maps",
    "draw_pixel_fits",
    "fit_curves",
    "make_plots",
    "plot_before_after",
    "plot_histograms",
    "plot_illumination",
    "plot_parameter_maps",
    "plot_pixel_fits",
    "sample_pixels",
]

#: Plot name -> file name written by :func:`make_plots`.
PLOT_FILES: dict[str, str] = {
    "pixel_fits": "pixel_fits.png",
    "parameter_maps": "parameter_maps.png",
    "before_after": "before_after.png",
    "histograms": "histograms.png",
}

#: The image set :func:`plot_before_after` scales for display.
RAW_SET = "raw"

CHANNELS = ("R", "G", "B")
_COLOURS = ("tab:red", "tab:green", "tab:blue")
_DPI = 100
_MAX_PIXELS = 16  # one subplot row each; more would make an unreadable figure
_N_STEMS = 3
# Fallback-reason colours, by code of REASONS (fitted is left pale: the fallbacks stand out).
_REASON_COLOURS = ("#f2f2f2", "tab:orange", "tab:purple", "tab:red", "black")

#: An example image set of :func:`plot_before_after` / :func:`plot_histograms`: a folder of
#: ``<stem>`` images, or the images themselves (``(H, W, 3)``, one per stem).
ImageSet = str | os.PathLike | Sequence[np.ndarray]


# --------------------------------------------------------------------------- helpers

def _as_survey(survey: str | os.PathLike | Survey) -> Survey:
    return survey if isinstance(survey, Survey) else discover_survey(survey)


def _as_model(model: str | os.PathLike | CorrectionParams) -> CorrectionParams:
    return model if isinstance(model, CorrectionParams) else load_model(model)


def _check_out(out: str | os.PathLike, overwrite: bool) -> Path:
    path = Path(out)
    if path.suffix.lower() != ".png":
        raise SeacolourError(f"out must be a .png path, got {path}")
    check_new_file(path, overwrite)
    return path


def _figure(width: float, height: float, layout: str | None = "constrained") -> Figure:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout=layout)
    FigureCanvasAgg(fig)  # attaches itself: savefig renders with Agg, no GUI backend
    return fig


def _save(fig: Figure, path: Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=_DPI)
    return write_bytes_atomic(path, buf.getvalue())


def _range_unit(params: CorrectionParams) -> str:
    # Survey range maps are metres by the contract; SfM-derived ones may be model units.
    return "m" if params.survey.get("range_units", "metres") == "metres" else "model unit"


def _is_int(value: object) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def default_pixels(width: int, height: int) -> list[tuple[int, int]]:
    """Default pixel locations for :func:`plot_pixel_fits`.

    The centre (the paper's Fig. 5-6 pixel, ``u = W/2, v = H/2``) and three points an
    eighth of the image in from the top-left, top-right and bottom-right corners, where
    vignetting and the lighting pattern differ most from the centre.

    Returns
    -------
    list of (int, int)
        ``(u, v)`` = (column, row), without duplicates (tiny images).
    """
    du, dv = width // 8, height // 8
    points = [(width // 2, height // 2), (du, dv), (width - 1 - du, dv),
              (width - 1 - du, height - 1 - dv)]
    return list(dict.fromkeys(points))


def _check_pixels(pixels: object, width: int, height: int) -> np.ndarray:
    """``pixels`` as an ``(P, 2)`` int64 array of ``(u, v)``, or ValueError naming it."""
    if isinstance(pixels, (str, bytes)) or not isinstance(pixels, Sequence) or not pixels:
        raise SeacolourError(f"pixels must be a non-empty list of (u, v) pairs, got {pixels!r}")
    if len(pixels) > _MAX_PIXELS:
        raise SeacolourError(f"pixels holds {len(pixels)} locations; at most {_MAX_PIXELS}")
    out = np.empty((len(pixels), 2), dtype=np.int64)
    for k, p in enumerate(pixels):
        if (isinstance(p, (str, bytes)) or not isinstance(p, (Sequence, np.ndarray))
                or len(p) != 2 or not all(_is_int(x) for x in p)):
            raise SeacolourError(f"pixels[{k}] must be a pair of integers (u, v) = (column, row), "
                                 f"got {p!r}")
        u, v = int(p[0]), int(p[1])
        if not (0 <= u < width and 0 <= v < height):
            raise SeacolourError(f"pixels[{k}] = ({u}, {v}) is outside the {width}x{height} "
                                 f"image: u (column) must be in [0, {width}) and v (row) in "
                                 f"[0, {height})")
        out[k] = u, v
    return out


# --------------------------------------------------------------------------- pixel fits

@dataclass(frozen=True, eq=False)
class PixelSamples:
    """Intensities and ranges at a few pixel locations over a survey's images.

    Attributes
    ----------
    pixels : numpy.ndarray
        ``(P, 2)`` int64 ``(u, v)`` = (column, row).
    stems : list of str
        The images, in survey order (N of them).
    intensity : numpy.ndarray
        ``(N, P, 3)`` float32 linear RGB at each pixel (as :func:`~seacolour.survey.read_image`
        returns it).
    ranges : numpy.ndarray
        ``(N, P)`` float32 range at each pixel, NaN where unknown or the image has no range
        map.
    """

    pixels: np.ndarray
    stems: list[str]
    intensity: np.ndarray
    ranges: np.ndarray


def sample_pixels(survey: str | os.PathLike | Survey, pixels: Sequence[tuple[int, int]],
                  *, options: ImageOptions | None = None,
                  expect_size: tuple[int, int] | None = None, workers: int | None = None,
                  progress: Progress | None = None) -> PixelSamples:
    """Pick the intensity and range at given pixels from every survey image.

    One streaming pass: each image and range map is read once, and only the values at the
    pixels are kept, so memory does not grow with the image size. The value is the pixel's
    own (no window average), as in the paper's Fig. 5: a window would mix ranges.

    Parameters
    ----------
    survey : path-like or Survey
        The survey folder (or a discovered survey).
    pixels : sequence of (int, int)
        ``(u, v)`` = (column, row) locations, at most 16.
    options : ImageOptions, optional
        How to read the images.
    expect_size : (int, int), optional
        ``(height, width)`` the images must have (e.g. the model's).
    workers : int, optional
        Threads reading images (default: the machine's cores, at most 4).
    progress : callable, optional
        ``progress(done, total)`` after each image, from the calling thread.

    Returns
    -------
    PixelSamples

    Raises
    ------
    ValueError
        Naming ``pixels`` for a malformed or out-of-image location; for images of another
        size than ``expect_size`` or than the first image (:class:`SurveyError`).
    """
    found = _as_survey(survey)
    items = found.items
    if expect_size is not None:
        # Check against the expected size before reading anything.
        size = (int(expect_size[0]), int(expect_size[1]))
        pix = _check_pixels(pixels, size[1], size[0])
    workers = default_workers() if workers is None else workers
    check_int("workers", workers, 1)

    def pick(item: SurveyItem, loaded: tuple[np.ndarray, np.ndarray | None] | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
        image, ranges = load_item(item, options) if loaded is None else loaded
        if image.shape[:2] != size:
            raise SurveyError(f"{item.image}: image is {image.shape[1]}x{image.shape[0]} but "
                              f"expected {size[1]}x{size[0]}")
        values = image[pix[:, 1], pix[:, 0]]
        if ranges is None:
            return values, np.full(len(pix), np.nan, dtype=np.float32)
        return values, ranges[pix[:, 1], pix[:, 0]]

    # Without an expected size the first image fixes it (and validates the pixels); the
    # rest are read in a small pool (decoding releases the GIL), results in survey order.
    loaded = load_item(items[0], options)
    if expect_size is None:
        size = loaded[0].shape[:2]
        pix = _check_pixels(pixels, size[1], size[0])
    first = pick(items[0], loaded)
    del loaded
    rest = items[1:]
    if workers == 1 or not rest:
        results = chain([first], (pick(item) for item in rest))
        collected = list(track(results, len(items), progress))
    else:
        with ThreadPoolExecutor(min(workers, len(rest))) as pool:
            try:
                results = chain([first], pool.map(pick, rest))
                collected = list(track(results, len(items), progress))
            except BaseException:
                # A bad file (or Ctrl-C): don't read the rest of the survey before raising.
                pool.shutdown(wait=True, cancel_futures=True)
                raise
    return PixelSamples(
        pixels=pix, stems=[item.stem for item in items],
        intensity=np.stack([c[0] for c in collected]).astype(np.float32),
        ranges=np.stack([c[1] for c in collected]).astype(np.float32))


def _check_uv(params: CorrectionParams, u: object, v: object) -> tuple[int, int]:
    for name, value, limit in (("u", u, params.width), ("v", v, params.height)):
        if not _is_int(value) or not 0 <= int(value) < limit:
            raise SeacolourError(f"{name} must be an integer in [0, {limit}) for the model's "
                                 f"{params.width}x{params.height} images, got {value!r}")
    return int(u), int(v)


def _curve_kinds(params: CorrectionParams, u: int, v: int) -> list[str]:
    """Per channel what :func:`fit_curves` draws: ``"fitted"`` or why it falls back."""
    if not MODES[params.mode].needs_fit:
        return [f"mode {params.mode}"] * 3
    return [REASONS[int(params.reason[v, u, ch])] for ch in range(3)]  # type: ignore[index]


def fit_curves(params: CorrectionParams, u: int, v: int, d: object
               ) -> tuple[np.ndarray, np.ndarray]:
    """The mean and standard deviation the correction uses at one pixel, against range.

    Mirrors :func:`seacolour.correct.correct_image` at pixel ``(u, v)``:

    * mode ``"attenuation"``, fitted channel (reason 0): ``mu(d) = a* exp(-b d) + c`` and
      ``sigma(d) = a* exp(-b d) sigma_R`` (Eq. 21-22) from the model's full-resolution maps,
      with ``d`` held at the fit's outer bin edges and ``sigma`` at least
      :data:`seacolour.fit.STD_FLOOR`; a NaN range gives the per-pixel moments;
    * a fallback channel, or mode ``"pixel"``: the per-pixel grey-world mean and standard
      deviation (Eq. 16-17), constant in ``d``;
    * mode ``"greyworld"``: the survey-wide moments per channel (Eq. 13-14).

    Parameters
    ----------
    params : CorrectionParams
        The model.
    u, v : int
        Column and row.
    d : array-like
        Ranges (``(K,)`` or scalar), in the range maps' units.

    Returns
    -------
    mu, sigma : numpy.ndarray
        ``(K, 3)`` float64 (``(3,)`` for a scalar ``d``).
    """
    if not isinstance(params, CorrectionParams):
        raise SeacolourError(f"params must be a CorrectionParams, got {type(params).__name__}")
    u, v = _check_uv(params, u, v)
    d = np.asarray(d, dtype=np.float64)
    scalar = d.ndim == 0
    d = d.reshape(-1)
    moments = MODES[params.mode].moments
    if moments == "survey":
        mean, std = params.global_mean, params.global_std
    else:
        mean = params.pixel_mean[v, u].astype(np.float64)
        std = params.pixel_std[v, u].astype(np.float64)
    mu = np.broadcast_to(mean, (d.size, 3)).copy()
    sigma = np.broadcast_to(std, (d.size, 3)).copy()
    if moments == "range":
        edges = params.edges
        known = np.isfinite(d)
        dc = np.clip(d[known], edges[0], edges[-1])
        for ch in range(3):
            if params.reason[v, u, ch] != 0:  # type: ignore[index]
                continue
            a, b, c, s = (float(m[v, u, ch]) for m in (params.a_star, params.b, params.c,
                                                      params.sigma_r))
            g = a * np.exp(-b * dc)
            mu[known, ch] = g + c
            # The floor correct_image applies (the per-pixel moments are floored already).
            sigma[known, ch] = np.maximum(g * s, STD_FLOOR)
    if scalar:
        return mu[0], sigma[0]
    return mu, sigma


def _curve_label(params: CorrectionParams, u: int, v: int, ch: int, kind: str) -> str:
    if kind == "fitted":
        a, b, c, s = (float(m[v, u, ch]) for m in (params.a_star, params.b, params.c,
                                                  params.sigma_r))
        return f"μ = {a:.3g}·exp(−{b:.3g} d) {'+' if c >= 0 else '−'} {abs(c):.3g}, σ_R = {s:.3g}"
    survey = kind.startswith("mode ") and MODES[params.mode].moments == "survey"
    return "survey mean" if survey else "per-pixel mean"


def _draw_pixel_fits(fig: Figure, samples: PixelSamples, params: CorrectionParams) -> None:
    unit = _range_unit(params)
    n_images = samples.intensity.shape[0]
    axes = fig.subplots(len(samples.pixels), 3, squeeze=False)
    edges = params.edges if MODES[params.mode].needs_fit else None
    for row, (u, v) in enumerate(samples.pixels.tolist()):
        d = samples.ranges[:, row]
        known = np.isfinite(d)
        span = [float(d[known].min()), float(d[known].max())] if known.any() else []
        if edges is not None:
            span += [float(edges[0]), float(edges[-1])]
        if not span:
            span = [0.0, 1.0]  # nothing to place on a range axis: draw the constants only
        lo, hi = min(span), max(span)
        pad = 0.05 * (hi - lo) if hi > lo else 0.5
        grid = np.linspace(lo - pad, hi + pad, 200)
        mu, sigma = fit_curves(params, u, v, grid)
        kinds = _curve_kinds(params, u, v)
        for ch in range(3):
            ax = axes[row, ch]
            colour = _COLOURS[ch]
            ax.scatter(d[known], samples.intensity[known, row, ch], s=6, color=colour,
                       alpha=min(0.8, max(0.1, 300.0 / max(known.sum(), 1))),
                       linewidths=0, label=f"{int(known.sum())} samples")
            ax.plot(grid, mu[:, ch], color="black", lw=1.5,
                    label=_curve_label(params, u, v, ch, kinds[ch]))
            ax.plot(grid, mu[:, ch] + 3 * sigma[:, ch], color="black", lw=1, ls="--",
                    label="±3σ")
            ax.plot(grid, mu[:, ch] - 3 * sigma[:, ch], color="black", lw=1, ls="--")
            if edges is not None:
                # Beyond the fitted ranges the correction holds the curve at the edge.
                for e in (edges[0], edges[-1]):
                    ax.axvline(float(e), color="0.6", lw=0.8, ls=":")
            if kinds[ch] == "fitted":
                state = "fitted"
            elif kinds[ch].startswith("mode "):
                state = f"no fit ({kinds[ch]})"
            else:
                state = f"fallback: {kinds[ch]}"
            ax.set_title(f"{CHANNELS[ch]} at (u={u}, v={v}) - {state}", fontsize=9)
            ax.set_xlim(grid[0], grid[-1])
            ax.set_xlabel(f"range ({unit})")
            if ch == 0:
                ax.set_ylabel("intensity (linear)")
            ax.legend(fontsize=7, loc="upper right")
            if not known.any():
                ax.text(0.5, 0.1, "no range samples at this pixel", transform=ax.transAxes,
                        ha="center", va="bottom", fontsize=9, color="0.3",
                        bbox={"facecolor": "white", "edgecolor": "none"})
    no_range = int((~np.isfinite(samples.ranges).all(axis=1)).sum())
    notes = [f"model mode {params.mode}"]
    if edges is not None:
        notes.append("dotted: fitted range")
    if no_range:
        notes.append(f"{no_range} images without a known range at some pixel (not plotted "
                     "there)")
    fig.suptitle(f"Intensity vs range over {n_images} images ({'; '.join(notes)})",
                 fontsize=10)


def plot_pixel_fits(survey: str | os.PathLike | Survey,
                    model: str | os.PathLike | CorrectionParams, out: str | os.PathLike, *,
                    pixels: Sequence[tuple[int, int]] | None = None,
                    options: ImageOptions | None = None, workers: int | None = None,
                    overwrite: bool = False, progress: Progress | None = None) -> Path:
    """Fig. 5/6: intensity against range at a few pixels, with the model's curves.

    One row of subplots per pixel, one column per channel: the scatter of the pixel's
    intensity against its range in every survey image with a known range there
    (:func:`sample_pixels`), the mean curve and the ``+-3 sigma`` curves the correction uses
    (:func:`fit_curves`; horizontal lines where the channel falls back to the per-pixel grey
    world, titled ``fallback: <reason>``), and dotted lines at the fit's outer bin edges.

    Parameters
    ----------
    survey : path-like or Survey
        The survey folder.
    model : path-like or CorrectionParams
        A model file or the parameters.
    out : path-like
        The PNG to write.
    pixels : sequence of (int, int), optional
        ``(u, v)`` = (column, row) locations; default :func:`default_pixels`.
    options : ImageOptions, optional
        How to read the images.
    workers : int, optional
        Threads reading images.
    overwrite : bool
        Replace an existing ``out``.
    progress : callable, optional
        ``progress(done, total)`` per image.

    Returns
    -------
    pathlib.Path
        The written file.
    """
    path = _check_out(out, overwrite)
    fig = draw_pixel_fits(survey, _as_model(model), pixels=pixels, options=options,
                          workers=workers, progress=progress)
    return _save(fig, path)


def draw_pixel_fits(samples: PixelSamples | str | os.PathLike | Survey,
                    model: str | os.PathLike | CorrectionParams, *,
                    pixels: Sequence[tuple[int, int]] | None = None,
                    options: ImageOptions | None = None, workers: int | None = None,
                    progress: Progress | None = None) -> Figure:
    """The figure of :func:`plot_pixel_fits`, returned instead of written.

    Parameters
    ----------
    samples : PixelSamples, path-like or Survey
        Values already picked by :func:`sample_pixels`, or the survey to pick them from
        (one streaming pass over its images, as :func:`plot_pixel_fits` does).
    model : path-like or CorrectionParams
        A model file or the parameters.
    pixels : sequence of (int, int), optional
        With a survey: the ``(u, v)`` locations (default :func:`default_pixels`). Not with
        ``samples``, which hold their own.
    options, workers, progress
        With a survey: as for :func:`sample_pixels`.

    Returns
    -------
    matplotlib.figure.Figure
        One row of three axes (R, G, B) per pixel.

    Raises
    ------
    ValueError
        For ``pixels`` given with ``samples``, and as :func:`plot_pixel_fits`.
    """
    params = _as_model(model)
    if isinstance(samples, PixelSamples):
        if pixels is not None:
            raise SeacolourError("pixels: the samples hold their own pixel locations; pass "
                                 "either PixelSamples or a survey and pixels")
    else:
        pixels = default_pixels(params.width, params.height) if pixels is None else pixels
        samples = sample_pixels(samples, pixels, options=options,
                                expect_size=(params.height, params.width), workers=workers,
                                progress=progress)
    return _pixel_fits_figure(samples, params)


def _pixel_fits_figure(samples: PixelSamples, params: CorrectionParams) -> Figure:
    fig = _figure(13.0, 1.0 + 3.2 * len(samples.pixels))
    _draw_pixel_fits(fig, samples, params)
    return fig


# --------------------------------------------------------------------------- parameter maps

def _limits(values: np.ndarray, log: bool = False) -> tuple[float, float]:
    """Robust colour limits (1st-99th percentile); never empty or degenerate."""
    finite = values[np.isfinite(values) & (values > 0 if log else True)]
    if finite.size == 0:
        return (1.0, 10.0) if log else (0.0, 1.0)
    lo, hi = (float(x) for x in np.percentile(finite, [1, 99]))
    if not hi > lo:
        if log:
            return lo / 1.1, hi * 1.1
        half = max(abs(lo) * 0.05, 1e-6)
        lo, hi = lo - half, hi + half
    return lo, hi


#: A map row: colour-bar label, ``(rows, cols, 3)`` values, logarithmic colour scale.
_MapRow = tuple[str, np.ndarray, bool]


def _draw_maps(fig: Figure, axes: np.ndarray, caxes: Sequence[Axes],
               maps: Sequence[_MapRow], extent: tuple[float, float, float, float],
               size: tuple[int, int], mask: np.ndarray | None) -> None:
    """One row per map, one column per channel, one colour bar per row (shared limits).

    Channels share a row's colour scale so that they compare at a glance (b of red above
    b of blue, say).
    """
    import matplotlib
    from matplotlib.colors import LogNorm, Normalize

    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="0.75")
    for row, (label, values, log) in enumerate(maps):
        values = np.asarray(values, dtype=np.float64)
        shown = np.ma.masked_array(values, mask=mask) if mask is not None else values
        lo, hi = _limits(np.ma.filled(shown, np.nan) if mask is not None else values, log)
        norm = LogNorm(lo, hi, clip=False) if log else Normalize(lo, hi)
        image = None
        for ch in range(3):
            ax = axes[row, ch]
            image = ax.imshow(shown[..., ch], cmap=cmap, norm=norm, interpolation="nearest",
                              extent=extent)
            _pixel_axes(ax, size, ch == 0)
            ax.set_title(f"{label.split(' (')[0]} - {CHANNELS[ch]}", fontsize=9)
        fig.colorbar(image, cax=caxes[row], label=label + (", log scale" if log else ""))


def _pixel_axes(ax: Axes, size: tuple[int, int], ticks: bool) -> None:
    from matplotlib.ticker import MaxNLocator

    height, width = size
    ax.set_xlim(-0.5, width - 0.5)
    ax.set_ylim(height - 0.5, -0.5)
    if ticks:
        # Pixel coordinates on the first column only: tick labels dominate render time.
        for axis in (ax.xaxis, ax.yaxis):
            axis.set_major_locator(MaxNLocator(3, integer=True))
        ax.tick_params(labelsize=7)
    else:
        ax.set_xticks([])
        ax.set_yticks([])


def _draw_parameter_maps(fig: Figure, params: CorrectionParams) -> None:
    import matplotlib
    from matplotlib.colors import BoundaryNorm, ListedColormap
    from matplotlib.patches import Patch

    size = (params.height, params.width)
    fit = params.fit
    if fit is None:
        axes, caxes = _map_axes(fig, 2, params.height / params.width)
        extent = (-0.5, params.width - 0.5, params.height - 0.5, -0.5)
        _draw_maps(fig, axes, caxes, [("mean (intensity)", params.pixel_mean, False),
                               ("std (intensity)", params.pixel_std, False)], extent, size,
                   None)
        title = (f"Model mode {params.mode!r} has no attenuation fit: per-pixel grey-world "
                 f"moments (Eq. 16-17) shown")
        if MODES[params.mode].moments == "survey":  # not what it uses: say what it does
            title += ("; the correction uses the survey-wide mean "
                      f"{_rgb(params.global_mean)} and std {_rgb(params.global_std)}")
        fig.suptitle(title, fontsize=10, y=_title_y(fig))
        return
    unit = _range_unit(params)
    g = fit.grid
    hc, wc = fit.samples.shape
    # Cell k covers pixels [k g, (k + 1) g): draw cells in pixel coordinates.
    extent = (-0.5, wc * g - 0.5, hc * g - 0.5, -0.5)
    axes, caxes = _map_axes(fig, 7, params.height / params.width)
    # Fallback cells hold a grey-world stand-in (b = c = 0) that the correction does not
    # use; masking them keeps the colour scales on the fitted values.
    # a* (the curve extrapolated to d = 0) and sigma_R are positive and spread over
    # orders of magnitude where b is large: log scales.
    _draw_maps(fig, axes, caxes, [("a* (intensity at d = 0)", fit.a_star, True),
                           (f"b (1/{unit})", fit.b, False), ("c (intensity)", fit.c, False),
                           ("σ_R (× mean reflectance)", fit.sigma_r, True),
                           ("R² (fit to bin means)", fit.r2, False)], extent, size,
               fit.reason != 0)
    codes = sorted(REASONS)
    cmap = ListedColormap(list(_REASON_COLOURS[:len(codes)]))
    norm = BoundaryNorm(np.arange(len(codes) + 1) - 0.5, len(codes))
    caxes[5].axis("off")  # the legend below names the categories
    for ch in range(3):
        ax = axes[5, ch]
        ax.imshow(fit.reason[..., ch], cmap=cmap, norm=norm, interpolation="nearest",
                  extent=extent)
        _pixel_axes(ax, size, ch == 0)
        ax.set_title(f"fit outcome - {CHANNELS[ch]}", fontsize=9)
    ax = axes[6, 2]
    image = ax.imshow(fit.samples, cmap=matplotlib.colormaps["magma"],
                      interpolation="nearest", extent=extent)
    _pixel_axes(ax, size, False)
    min_count = fit.options.get("min_count")
    ax.set_title("range samples per cell" + (f" (min_count {min_count})"
                                             if min_count is not None else ""), fontsize=9)
    fig.colorbar(image, cax=caxes[6], label="samples")
    legend_ax = axes[6, 0]
    legend_ax.axis("off")
    counts = fit.diagnostics
    handles = [Patch(facecolor=_REASON_COLOURS[code], edgecolor="black",
                     label=f"{code} {REASONS[code]} ({counts.get(REASONS[code], 0)})")
               for code in codes]
    legend_ax.legend(handles=handles, loc="center", title="fit outcome (cell × channel fits)",
                     fontsize=8, title_fontsize=8)
    info = axes[6, 1]
    info.axis("off")
    info.text(0.0, 0.5, f"grid {g} px ({hc}x{wc} cells)\nranges {fit.edges[0]:.3g}-"
              f"{fit.edges[-1]:.3g} {unit}, {len(fit.edges) - 1} bins\n"
              f"images {params.samples.get('images', '?')}, with range "
              f"{params.samples.get('images_with_range', '?')}\n"
              "grey cells: fallback (per-pixel grey world)",
              transform=info.transAxes, va="center", fontsize=8)
    fig.suptitle(f"Attenuation parameters per grid cell (Eq. 21-22), mode {params.mode}",
                 fontsize=10, y=_title_y(fig))


def plot_parameter_maps(model: str | os.PathLike | CorrectionParams, out: str | os.PathLike,
                        *, overwrite: bool = False) -> Path:
    """Maps of the model's parameters.

    With an attenuation fit: a*, b (1/range unit), c, sigma_R and R^2 per channel on the
    fit grid (fallback cells grey), the fit outcome per channel (categorical, legend naming
    :data:`seacolour.fit.REASONS` with their counts) and the range samples per cell. Without
    one (modes ``pixel``, ``greyworld``): the per-pixel grey-world mean and standard
    deviation per channel, and a title saying that the model has no fit.

    Parameters
    ----------
    model : path-like or CorrectionParams
        A model file or the parameters.
    out : path-like
        The PNG to write.
    overwrite : bool
        Replace an existing ``out``.

    Returns
    -------
    pathlib.Path
        The written file.
    """
    path = _check_out(out, overwrite)
    return _save(draw_parameter_maps(model), path)


def draw_parameter_maps(model: str | os.PathLike | CorrectionParams) -> Figure:
    """The figure of :func:`plot_parameter_maps`, returned instead of written.

    Parameters
    ----------
    model : path-like or CorrectionParams
        A model file or the parameters.

    Returns
    -------
    matplotlib.figure.Figure
        With an attenuation fit: 7 rows of 3 map axes and 7 colour-bar axes (28); without
        one: 2 rows and 2 colour bars (8).
    """
    params = _as_model(model)
    rows = 7 if params.fit is not None else 2
    fig = _figure(*_map_figure_size(rows, params.height / params.width), layout=None)
    _draw_parameter_maps(fig, params)
    return fig


# Geometry of the parameter-map figure, inches. Laid out by hand: the layout engine
# (constrained layout) more than doubles the render time of these 20-odd axes.
_MAP_WIDTH = 3.4
_MAP_GAP = 0.12
_MAP_CBAR = 0.16
_MAP_MARGINS = {"left": 0.55, "right": 1.0, "top": 0.3, "bottom": 0.3, "title": 0.45}


def _rgb(values: np.ndarray) -> str:
    return "(" + ", ".join(f"{v:.3g}" for v in values) + ")"


def _title_y(fig: Figure) -> float:
    """Figure-fraction height of a suptitle 0.2 inch below the top edge."""
    return 1.0 - 0.2 / fig.get_size_inches()[1]


def _map_figure_size(rows: int, aspect: float) -> tuple[float, float]:
    m = _MAP_MARGINS
    width = m["left"] + 3 * _MAP_WIDTH + 3 * _MAP_GAP + _MAP_CBAR + m["right"]
    height = m["top"] + m["bottom"] + rows * (_MAP_WIDTH * aspect + m["title"])
    return width, height


def _map_axes(fig: Figure, rows: int, aspect: float) -> tuple[np.ndarray, list[Axes]]:
    """``(rows, 3)`` map axes and one colour-bar axes per row, at fixed spacing."""
    fw, fh = fig.get_size_inches()
    m = _MAP_MARGINS
    map_h = _MAP_WIDTH * aspect
    axes = np.empty((rows, 3), dtype=object)
    caxes = []
    for row in range(rows):
        top = fh - m["top"] - row * (map_h + m["title"]) - m["title"]
        bottom = top - map_h
        for col in range(4):
            left = m["left"] + col * (_MAP_WIDTH + _MAP_GAP)
            width = _MAP_WIDTH if col < 3 else _MAP_CBAR
            rect = (left / fw, bottom / fh, width / fw, map_h / fh)
            if col < 3:
                axes[row, col] = fig.add_axes(rect)
            else:
                caxes.append(fig.add_axes(rect))
    return axes, caxes


def plot_illumination(model: str | os.PathLike | CorrectionParams, out: str | os.PathLike,
                      *, overwrite: bool = False) -> Path:
    """The multiview calibration: its illumination map per channel, and in the title the
    water attenuation, backscatter, strobes and residual disagreement.

    Parameters
    ----------
    model : path-like or CorrectionParams
        A model with a multiview calibration (mode ``multiview``).
    out : path-like
        The PNG to write.
    overwrite : bool
        Replace an existing ``out``.

    Returns
    -------
    pathlib.Path
    """
    path = _check_out(out, overwrite)
    return _save(draw_illumination(model), path)


def draw_illumination(model: str | os.PathLike | CorrectionParams) -> Figure:
    """The figure of :func:`plot_illumination`, returned instead of written.

    Parameters
    ----------
    model : path-like or CorrectionParams
        A model with a multiview calibration (mode ``multiview``).

    Returns
    -------
    matplotlib.figure.Figure
        Three map axes (R, G, B), each with its colour bar (6 axes).
    """
    params = _as_model(model)
    if params.multiview is None:
        raise SeacolourError("model has no multiview calibration (fit with mode 'multiview')")
    mv = params.multiview
    # The map every correction uses, thinned to at most ~320 px across for display.
    step = max(1, -(-params.width // 320))
    log_a = mv.log_illumination()[::step, ::step]
    h, w = log_a.shape[:2]
    fig = _figure(3 * _MAP_WIDTH, _MAP_WIDTH * h / w + 1.2)
    axes = fig.subplots(1, 3)
    for ch, ax in enumerate(axes):
        level = np.exp(log_a[..., ch])
        shown = ax.imshow(level / level.max(), cmap="magma", vmin=0, vmax=1,
                          extent=(0, params.width, params.height, 0))
        ax.set_title(f"{CHANNELS[ch]}: b = {mv.attenuation[ch]:.3f}, "
                     f"residual {mv.residual[ch]:.3f}", fontsize=9)
        ax.set_xlabel("u (px)", fontsize=8)
        fig.colorbar(shown, ax=ax, fraction=0.046, pad=0.02)
    strobes = "; ".join("(" + ", ".join(f"{v:+.2f}" for v in p) + ")"
                        for p in mv.rig.positions)
    fig.suptitle(f"Multiview illumination A(u, v) (relative); strobes "
                 f"{'fitted' if mv.rig_fitted else 'given'} at {strobes} (camera frame); "
                 f"backscatter {_rgb(mv.backscatter)}", fontsize=9)
    return fig


def draw_exposure(exposure: ExposureFit) -> Figure:
    """The per-image exposure factors found (:mod:`seacolour.exposure`), as a Figure.

    One point per image in survey order (relative exposure, geometric mean 1), log scale.
    """
    stems = list(exposure.gains)
    gains = np.array([exposure.gains[s] for s in stems], dtype=np.float64)
    index = np.arange(len(gains))
    fig = _figure(2 * _MAP_WIDTH, 3.0)
    ax = fig.subplots()
    # Only positive, finite gains can be drawn on a log axis (all-black images give none):
    # the others are left out, and an axis without any is drawn empty with a note.
    shown = np.isfinite(gains) & (gains > 0)
    ax.plot(index[shown], gains[shown], "o-", ms=3, lw=1,
            label="gains (uncorrelated with the frames' range)" if exposure.free_gains
            else "gains")
    if exposure.free_gains:
        free = np.array([exposure.gain(s, free=True) for s in stems], dtype=np.float64)
        free_shown = np.isfinite(free) & (free > 0)
        ax.plot(index[free_shown], free[free_shown], "s--", ms=2, lw=0.8,
                label="exposure only (none, greyworld)")
        ax.legend(fontsize=7)
    if shown.any():
        ax.set_yscale("log")
    else:
        ax.text(0.5, 0.5, "no finite positive exposure to draw", ha="center",
                transform=ax.transAxes)
    ax.axhline(1.0, color="0.6", lw=0.8)
    ax.set_xlabel("image (survey order)", fontsize=8)
    ax.set_ylabel("relative exposure", fontsize=8)
    with np.errstate(all="ignore"):  # gains of 0 (black images): a spread of nan
        spread = exposure.spread
    ax.set_title(f"Exposure per image (from {exposure.source}): brightest/darkest "
                 f"{spread:.2f}x; every image is divided by its own", fontsize=9)
    return fig


# --------------------------------------------------------------------------- example images

def default_stems(survey: str | os.PathLike | Survey, n: int = _N_STEMS) -> list[str]:
    """``n`` evenly spaced stems of the survey (first and last included)."""
    items = _as_survey(survey).items
    picks = np.linspace(0, len(items) - 1, min(n, len(items))).round().astype(int)
    return [items[k].stem for k in dict.fromkeys(picks.tolist())]


def _check_sets(image_sets: object) -> dict[str, Path | list[np.ndarray]]:
    """Set name -> folder, or -> its images (float32) where they are given as arrays."""
    if not isinstance(image_sets, Mapping) or not image_sets:
        raise SeacolourError(f"image_sets must be a non-empty dict of name -> folder, got "
                             f"{image_sets!r}")
    sets: dict[str, Path | list[np.ndarray]] = {}
    for name, folder in image_sets.items():
        if not isinstance(name, str) or not name:
            raise SeacolourError(f"image_sets names must be non-empty strings, got {name!r}")
        if not isinstance(folder, (str, os.PathLike)):
            sets[name] = _check_arrays(name, folder)
            continue
        folder = Path(folder)
        if not folder.is_dir():
            raise SeacolourError(f"image_sets[{name!r}]: {folder} is not a folder")
        sets[name] = folder
    return sets


def _check_arrays(name: str, images: object) -> list[np.ndarray]:
    """In-memory images of a set: ``(H, W, 3)`` each, as float32 (what read_image gives)."""
    if isinstance(images, np.ndarray) and images.ndim == 4:
        images = list(images)
    if not isinstance(images, Sequence) or isinstance(images, (str, bytes)) or not images:
        raise SeacolourError(f"image_sets[{name!r}] must be a folder or a non-empty list of "
                             f"(H, W, 3) images, got {type(images).__name__}")
    out = []
    for k, image in enumerate(images):
        array = np.asarray(image)
        if array.ndim != 3 or array.shape[2] != 3 or not np.issubdtype(array.dtype, np.number):
            raise SeacolourError(f"image_sets[{name!r}][{k}] must be an (H, W, 3) numeric "
                                 f"image, got shape {array.shape} of {array.dtype}")
        out.append(array.astype(np.float32, copy=False))
    return out


def _check_stems(stems: object) -> list[str]:
    if isinstance(stems, str) or not isinstance(stems, Sequence) or not stems:
        raise SeacolourError(f"stems must be a non-empty list of image stems, got {stems!r}")
    if not all(isinstance(s, str) and s for s in stems):
        raise SeacolourError(f"stems must be non-empty strings, got {stems!r}")
    return list(stems)


def _find_image(name: str, folder: Path, stem: str) -> Path:
    found = [folder / f"{stem}{suffix}" for suffix in IMAGE_SUFFIXES]
    found += [p.with_suffix(p.suffix.upper()) for p in found]
    found = [p for p in dict.fromkeys(found) if p.is_file()]
    if not found:
        raise SeacolourError(f"image_sets[{name!r}]: no image {stem!r} in {folder} "
                             f"({', '.join(IMAGE_SUFFIXES)})")
    if len(found) > 1:
        raise SeacolourError(f"image_sets[{name!r}]: several images of stem {stem!r} in {folder}: "
                             f"{', '.join(p.name for p in found)}")
    return found[0]


def _load_examples(image_sets: dict[str, Path | list[np.ndarray]], stems: list[str],
                   options: ImageOptions | None) -> dict[str, list[np.ndarray]]:
    """Set name -> the example images in ``stems`` order (linear RGB float32)."""
    for name, images in image_sets.items():
        if isinstance(images, list) and len(images) != len(stems):
            raise SeacolourError(f"image_sets[{name!r}] holds {len(images)} images for "
                                 f"{len(stems)} stems; give one image per stem")
    # Locate every file first: a missing one is reported before any decoding.
    paths = {name: [_find_image(name, folder, stem) for stem in stems]
             for name, folder in image_sets.items() if isinstance(folder, Path)}
    # ``options`` describe the survey's own files; corrected outputs are plain 8/16-bit.
    return {name: [read_image(p, options if name == RAW_SET else None) for p in paths[name]]
            if isinstance(images, Path) else images for name, images in image_sets.items()}


def _raw_factor(images: list[np.ndarray], raw_scale: object) -> float:
    if raw_scale is None:
        return 1.0
    if raw_scale == "auto":
        top = float(np.percentile(np.concatenate([im.reshape(-1) for im in images]), 99.5))
        return 1.0 / top if top > 0 else 1.0
    if isinstance(raw_scale, bool) or not isinstance(raw_scale, (int, float, np.number)) or \
            not (math.isfinite(float(raw_scale)) and float(raw_scale) > 0):
        raise SeacolourError(f"raw_scale must be 'auto', None or a positive number, got "
                             f"{raw_scale!r}")
    return float(raw_scale)


def _check_raw_scale(raw_scale: object) -> None:
    # Validate before any image is read (a factor of 1 on a dummy).
    if raw_scale not in ("auto", None):
        _raw_factor([np.ones(1, np.float32)], raw_scale)


def _before_after_figure(examples: dict[str, list[np.ndarray]], stems: list[str],
                         raw_scale: object) -> Figure:
    names = list(examples)
    height, width = examples[names[0]][0].shape[:2]
    aspect = height / width
    fig = _figure(0.6 + 4.0 * len(names), 0.7 + len(stems) * (4.0 * aspect + 0.35))
    axes = fig.subplots(len(stems), len(names), squeeze=False)
    for col, name in enumerate(names):
        factor = _raw_factor(examples[name], raw_scale) if name == RAW_SET else 1.0
        title = name
        if name == RAW_SET and raw_scale == "auto":
            title = f"{name} × {factor:.3g} (99.5th percentile → 1)"
        elif name == RAW_SET and factor != 1.0:
            title = f"{name} × {factor:.3g}"
        for row, image in enumerate(examples[name]):
            ax = axes[row, col]
            # Linear values as they are (no display gamma), so sets compare like for like.
            ax.imshow(np.clip(image * np.float32(factor), 0.0, 1.0), interpolation="antialiased")
            ax.set_xticks([])
            ax.set_yticks([])
            if row == 0:
                ax.set_title(title, fontsize=10)
            if col == 0:
                ax.set_ylabel(stems[row], fontsize=9)
    fig.suptitle("Example images (linear intensities, clipped to [0, 1])", fontsize=10)
    return fig


def plot_before_after(image_sets: Mapping[str, ImageSet], stems: Sequence[str],
                      out: str | os.PathLike, *, raw_scale: str | float | None = "auto",
                      options: ImageOptions | None = None, overwrite: bool = False) -> Path:
    """A grid of example images: one row per stem, one column per image set.

    Parameters
    ----------
    image_sets : dict of str -> path-like or list of numpy.ndarray
        Set name -> folder of ``<stem>.png|.tif|.jpg`` images, in column order (e.g. ``raw``
        the survey's ``images/``, ``pixel``, ``attenuation``); or -> the images themselves,
        ``(H, W, 3)`` linear RGB, one per stem in ``stems`` order (e.g. from
        :func:`seacolour.correct.correct_image`).
    stems : sequence of str
        The example images (rows).
    out : path-like
        The PNG to write.
    raw_scale : "auto", float or None, optional
        Display factor of the set named ``raw`` (raw images are too dark to see, Sec. IV):
        ``"auto"`` divides all raw examples by one common factor, their 99.5th percentile
        (over pixels and channels), so relative brightness between them is kept; a number
        multiplies by it; None shows them unscaled. The column title states the factor.
        Other sets are shown as they are.
    options : ImageOptions, optional
        How to read the ``raw`` set (the survey's own files).
    overwrite : bool
        Replace an existing ``out``.

    Returns
    -------
    pathlib.Path
        The written file.
    """
    path = _check_out(out, overwrite)
    return _save(draw_before_after(image_sets, stems, raw_scale=raw_scale, options=options),
                 path)


def draw_before_after(image_sets: Mapping[str, ImageSet], stems: Sequence[str], *,
                      raw_scale: str | float | None = "auto",
                      options: ImageOptions | None = None) -> Figure:
    """The figure of :func:`plot_before_after`, returned instead of written.

    Parameters
    ----------
    image_sets, stems, raw_scale, options
        As for :func:`plot_before_after`: a set may be a folder or the images in memory.

    Returns
    -------
    matplotlib.figure.Figure
        One axes per stem and set (rows: stems, columns: sets).
    """
    sets, stems = _check_sets(image_sets), _check_stems(stems)
    _check_raw_scale(raw_scale)
    return _before_after_figure(_load_examples(sets, stems, options), stems, raw_scale)


def _histograms_figure(examples: dict[str, list[np.ndarray]], stems: list[str],
                       bins: int) -> Figure:
    names = list(examples)
    fig = _figure(0.6 + 4.2 * len(names), 3.6)
    axes = fig.subplots(1, len(names), squeeze=False)[0]
    for ax, name in zip(axes, names, strict=True):
        pixels = np.concatenate([im.reshape(-1, 3) for im in examples[name]])
        # Each set on its own intensity axis: raw data may use a small part of [0, 1].
        top = float(pixels.max())
        top = 1.0 if top <= 0 else min(1.0, top)
        for ch in range(3):
            counts, edges = np.histogram(pixels[:, ch], bins=bins, range=(0.0, top))
            ax.stairs(counts / len(pixels), edges, color=_COLOURS[ch],
                      label=f"{CHANNELS[ch]}: mean {pixels[:, ch].mean():.3f}, "
                            f"std {pixels[:, ch].std():.3f}")
        ax.set_xlim(0.0, top)
        ax.set_title(name, fontsize=10)
        ax.set_xlabel("intensity (linear)")
        ax.set_ylabel("fraction of pixels")
        ax.legend(fontsize=7)
    fig.suptitle(f"Intensity histograms of {len(stems)} example images "
                 f"({', '.join(stems)})", fontsize=10)
    return fig


def plot_histograms(image_sets: Mapping[str, ImageSet], stems: Sequence[str],
                    out: str | os.PathLike, *, bins: int = 64,
                    options: ImageOptions | None = None, overwrite: bool = False) -> Path:
    """Per image set, the per-channel intensity histograms of the example images (Fig. 4).

    The examples' pixels are pooled per set; the legend gives each channel's mean and
    standard deviation (a grey-world correction aims at the target, e.g. 0.5 and 0.16).

    Parameters
    ----------
    image_sets : dict of str -> path-like or list of numpy.ndarray
        Set name -> folder or images, as for :func:`plot_before_after` (one subplot each,
        in order).
    stems : sequence of str
        The example images.
    out : path-like
        The PNG to write.
    bins : int, optional
        Histogram bins over ``[0, max]`` of each set (max at most 1).
    options : ImageOptions, optional
        How to read the ``raw`` set.
    overwrite : bool
        Replace an existing ``out``.

    Returns
    -------
    pathlib.Path
        The written file.
    """
    path = _check_out(out, overwrite)
    return _save(draw_histograms(image_sets, stems, bins=bins, options=options), path)


def draw_histograms(image_sets: Mapping[str, ImageSet], stems: Sequence[str], *,
                    bins: int = 64, options: ImageOptions | None = None) -> Figure:
    """The figure of :func:`plot_histograms`, returned instead of written.

    Parameters
    ----------
    image_sets, stems, bins, options
        As for :func:`plot_histograms`: a set may be a folder or the images in memory.

    Returns
    -------
    matplotlib.figure.Figure
        One axes per set.
    """
    sets, stems = _check_sets(image_sets), _check_stems(stems)
    bins = _check_bins(bins)
    return _histograms_figure(_load_examples(sets, stems, options), stems, bins)


def _check_bins(bins: object) -> int:
    return check_int("bins", bins, 1)


# --------------------------------------------------------------------------- all of them

def make_plots(survey: str | os.PathLike | Survey,
               model: str | os.PathLike | CorrectionParams,
               image_sets: Mapping[str, str | os.PathLike] | None = None,
               out_dir: str | os.PathLike | None = None, *,
               stems: Sequence[str] | None = None,
               pixels: Sequence[tuple[int, int]] | None = None,
               raw_scale: str | float | None = "auto", options: ImageOptions | None = None,
               workers: int | None = None, overwrite: bool = False,
               progress: Progress | None = None) -> dict[str, Path]:
    """All diagnostic plots of a survey and its model.

    Parameters
    ----------
    survey : path-like or Survey
        The survey folder.
    model : path-like or CorrectionParams
        A model file or the parameters.
    image_sets : dict of str -> path-like, optional
        Set name -> folder for the example images, in column order, e.g. ``{"raw":
        SURVEY/images, "pixel": RUN/compare/pixel, "attenuation": RUN/images}`` after
        ``run_survey(SURVEY, RUN, compare=True)``; default just ``{"raw": SURVEY/images}``.
    out_dir : path-like, optional
        Folder for the plots; default ``SURVEY/seacolour/plots/``.
    stems : sequence of str, optional
        Example images; default three evenly spaced survey stems (:func:`default_stems`).
    pixels : sequence of (int, int), optional
        Pixel locations of the fits plot (default :func:`default_pixels`).
    raw_scale : "auto", float or None, optional
        Display scaling of the ``raw`` set (see :func:`plot_before_after`).
    options : ImageOptions, optional
        How to read the survey's images.
    workers : int, optional
        Threads of the pixel pass.
    overwrite : bool
        Replace existing plots; otherwise any existing one is an error before anything is
        read or written.
    progress : callable, optional
        ``progress(done, total)``: one unit per survey image of the pixel pass, then one per
        other plot.

    Returns
    -------
    dict of str -> pathlib.Path
        Plot name (keys of :data:`PLOT_FILES`, and ``illumination`` for a multiview model,
        :func:`plot_illumination`) -> written file.
    """
    found = _as_survey(survey)
    out = Path(out_dir) if out_dir is not None else found.work_dir / PLOTS_DIR
    targets = {name: _check_out(out / file, overwrite) for name, file in PLOT_FILES.items()}
    params = _as_model(model)
    if params.multiview is not None:
        targets["illumination"] = _check_out(out / "illumination.png", overwrite)
    if params.exposure is not None and params.exposure.gains:
        targets["exposure"] = _check_out(out / "exposure.png", overwrite)
    pixels = default_pixels(params.width, params.height) if pixels is None else pixels
    _check_pixels(pixels, params.width, params.height)
    sets = _check_sets({RAW_SET: found.images_dir} if image_sets is None else image_sets)
    stems = default_stems(found) if stems is None else _check_stems(stems)
    _check_raw_scale(raw_scale)
    # The cheap example images first, so a missing one is reported before the long pass.
    examples = _load_examples(sets, stems, options)
    total = len(found.items) + len(PLOT_FILES) - 1

    def step(done: int) -> None:
        if progress is not None:
            progress(done, total)

    samples = sample_pixels(found, pixels, options=options,
                            expect_size=(params.height, params.width), workers=workers,
                            progress=None if progress is None else lambda d, _t: step(d))
    written = {"pixel_fits": _save(_pixel_fits_figure(samples, params),
                                   targets["pixel_fits"])}
    done = len(found.items)
    written["parameter_maps"] = _save(draw_parameter_maps(params), targets["parameter_maps"])
    step(done + 1)
    written["before_after"] = _save(_before_after_figure(examples, stems, raw_scale),
                                    targets["before_after"])
    step(done + 2)
    written["histograms"] = _save(_histograms_figure(examples, stems, 64),
                                  targets["histograms"])
    step(done + 3)
    if params.multiview is not None:
        written["illumination"] = _save(draw_illumination(params), targets["illumination"])
    if "exposure" in targets:
        written["exposure"] = _save(draw_exposure(params.exposure), targets["exposure"])
    return written
