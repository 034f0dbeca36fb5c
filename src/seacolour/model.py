"""The model file: a survey's correction parameters on disk.

A model file is a NumPy ``.npz`` archive, read with ``allow_pickle=False``. Its entry
``header`` is a 0-d string array holding a JSON object that describes the file::

    {"format": "seacolour-model", "version": 1, "package_version": "0.1.0",
     "mode": "attenuation", "target": {"mean": 0.5, "std": 0.16},
     "image_size": {"height": 1024, "width": 1360}, "grid": 4,
     "bin_edges": [1.5, ...],                      # metres, null without a fit
     "fit": {"options": {...}, "diagnostics": {"fitted": ..., ...}} | null,
     "multiview": {"attenuation": [...], "backscatter": [...], "rig": {...}, ...} | null,
     "samples": {...}, "survey": {...},             # free-form survey description
     "arrays": {"pixel_mean": {"shape": [...], "dtype": "float32"}, ...}}

The other entries are the arrays: ``global_mean``, ``global_std`` ``(3,)``; ``pixel_mean``,
``pixel_std`` ``(H, W, 3)``; with a fit, at grid resolution ``(Hc, Wc, 3)``: ``a_star``,
``b``, ``c``, ``sigma_r``, ``r2``, ``reason`` and ``(Hc, Wc)`` ``fit_samples``; with a
multiview calibration, ``(GY, GX, 3)`` ``illumination`` and, from models with per-view
terms, ``multiview_view_gain`` ``(V,)``, ``multiview_ambient`` and ``multiview_view_up``
``(V, 3)`` (:meth:`seacolour.multiview.MultiviewFit.to_header`). The full-resolution maps are
interpolated again on load.
"""

from __future__ import annotations

import io
import json
import math
import os
from pathlib import Path

import numpy as np

import seacolour
from seacolour.correct import MODES, CorrectionParams
from seacolour.exposure import ExposureFit
from seacolour.fit import AttenuationFit
from seacolour.multiview import MultiviewFit
from seacolour.survey.io import write_bytes_atomic

__all__ = ["FORMAT", "VERSION", "load_model", "model_summary", "save_model"]

FORMAT = "seacolour-model"
VERSION = 1
#: The model's file name where a stage picks it (``SURVEY/seacolour/``, a run folder).
MODEL_NAME = "model.npz"

_FIT_ARRAYS = ("a_star", "b", "c", "sigma_r", "r2", "reason")


def _json_safe(name: str, value: object) -> object:
    try:
        return json.loads(json.dumps(value, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be JSON-serialisable (finite numbers, strings, lists, "
                         f"dicts): {exc}") from None


def model_bytes(params: CorrectionParams, *, survey: dict | None = None) -> bytes:
    """The model file's bytes for ``params`` (what :func:`save_model` writes)."""
    if not isinstance(params, CorrectionParams):
        raise ValueError(f"model must be a CorrectionParams, got {type(params).__name__}")
    if survey is not None and not isinstance(survey, dict):
        raise ValueError(f"survey must be a dict, got {type(survey).__name__}")
    arrays: dict[str, np.ndarray] = {
        "global_mean": params.global_mean,
        "global_std": params.global_std,
        "pixel_mean": params.pixel_mean,
        "pixel_std": params.pixel_std,
    }
    fit = params.fit
    fit_header = None
    if fit is not None:
        for name in _FIT_ARRAYS:
            arrays[name] = getattr(fit, name)
        arrays["fit_samples"] = fit.samples
        fit_header = {"options": fit.options, "diagnostics": fit.diagnostics}
    mv = params.multiview
    mv_header = None
    if mv is not None:
        mv_header, mv_arrays = mv.to_header()
        arrays.update(mv_arrays)
    header = {
        "format": FORMAT,
        "version": VERSION,
        "package_version": seacolour.__version__,
        "mode": params.mode,
        "target": {"mean": params.target_mean, "std": params.target_std,
                   "natural": params.natural},
        "image_size": {"height": params.height, "width": params.width},
        "grid": params.grid,
        "bin_edges": None if fit is None else [float(e) for e in fit.edges],
        "fit": _json_safe("fit options", fit_header),
        "multiview": _json_safe("multiview", mv_header),
        "samples": _json_safe("samples", params.samples),
        "survey": _json_safe("survey", params.survey if survey is None else survey),
        "exposure": None if params.exposure is None else _json_safe(
            "exposure", params.exposure.to_dict()),
        "selection": _json_safe("selection", params.selection),
        "arrays": {name: {"shape": list(a.shape), "dtype": str(a.dtype)}
                   for name, a in arrays.items()},
    }
    buf = io.BytesIO()
    np.savez(buf, header=np.array(json.dumps(header, allow_nan=False)), **arrays)
    return buf.getvalue()


def save_model(path: str | os.PathLike, model: CorrectionParams, *,
               survey: dict | None = None) -> Path:
    """Write a model file atomically.

    Parameters
    ----------
    path : path-like
        Destination (conventionally ``.npz``).
    model : CorrectionParams
        The parameters to store.
    survey : dict, optional
        Free-form, JSON-serialisable description of the survey (e.g. its folder and number
        of images); replaces ``model.survey`` in the file when given.

    Returns
    -------
    pathlib.Path
        The written path.
    """
    return write_bytes_atomic(path, model_bytes(model, survey=survey))


def _corrupt(path: Path, why: object) -> ValueError:
    return ValueError(f"{path}: corrupt or unreadable model file ({why})")


def load_model(path: str | os.PathLike,
               expect_size: tuple[int, int] | None = None) -> CorrectionParams:
    """Read and validate a model file.

    Parameters
    ----------
    path : path-like
        A file written by :func:`save_model`.
    expect_size : (int, int), optional
        ``(height, width)`` of the images to be corrected (e.g. ``image.shape[:2]``); a
        model for another size is refused.

    Returns
    -------
    CorrectionParams
        With the full-resolution maps interpolated from the stored grid.

    Raises
    ------
    ValueError
        Naming the file: when it is missing, not a seacolour model, of an unknown format
        version, corrupt, or for images of another size than ``expect_size``.
    """
    path = Path(path)
    if expect_size is not None:
        try:
            exp_h, exp_w = (int(v) for v in expect_size)
        except (TypeError, ValueError):
            raise ValueError(f"expect_size must be (height, width), got {expect_size!r}") from None
    if path.is_dir():
        inside = path / MODEL_NAME
        hint = f"; did you mean {inside}?" if inside.is_file() else ""
        raise ValueError(f"{path}: is a folder, not a model file{hint}")
    if not path.is_file():
        raise ValueError(f"{path}: no such model file")
    try:
        # Our own handle: np.load leaks the one it opens when the archive is corrupt.
        with open(path, "rb") as fh:
            # np.load takes anything that is neither .npz nor .npy for a pickle and says
            # so ("contains pickled (object) data"), which misleads about a text file or
            # an image passed by mistake: an .npz is a zip archive, so check its signature.
            if fh.read(4) not in (b"PK\x03\x04", b"PK\x05\x06"):
                raise ValueError("not an .npz archive")
            fh.seek(0)
            npz = np.load(fh, allow_pickle=False)
            if not isinstance(npz, np.lib.npyio.NpzFile):
                raise ValueError("not an .npz archive")
            if "header" not in npz.files:
                raise ValueError("no header entry")
            header = json.loads(str(npz["header"][()]))
            if not isinstance(header, dict):
                raise ValueError("header is not a JSON object")
            fmt = header.get("format")
            if fmt != FORMAT:
                raise _NotOurs(fmt)
            version = header.get("version")
            if version != VERSION:
                raise _BadVersion(version)
            arrays = {name: npz[name] for name in npz.files if name != "header"}
    except _NotOurs as exc:
        raise ValueError(f"{path}: not a seacolour model file (format {exc.args[0]!r}, "
                         f"expected {FORMAT!r})") from None
    except _BadVersion as exc:
        raise ValueError(f"{path}: unsupported model file version {exc.args[0]!r} "
                         f"(this seacolour {seacolour.__version__} reads version {VERSION})"
                         ) from None
    except Exception as exc:  # noqa: BLE001 - anything a damaged archive raises
        raise _corrupt(path, exc) from None

    try:
        params = _params_from(header, arrays)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise _corrupt(path, exc) from None
    if expect_size is not None and (exp_h, exp_w) != (params.height, params.width):
        raise ValueError(f"{path}: the model is for {params.width}x{params.height} images "
                         f"(width x height) but these images are {exp_w}x{exp_h}")
    return params


class _NotOurs(Exception):
    pass


class _BadVersion(Exception):
    pass


def _params_from(header: dict, arrays: dict[str, np.ndarray]) -> CorrectionParams:
    mode = header["mode"]
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}")
    size = header["image_size"]
    height, width = int(size["height"]), int(size["width"])
    target = header["target"]
    for name, spec in header["arrays"].items():
        a = arrays[name]
        if list(a.shape) != list(spec["shape"]) or str(a.dtype) != spec["dtype"]:
            raise ValueError(f"array {name} is {a.dtype} {a.shape}, header says "
                             f"{spec['dtype']} {tuple(spec['shape'])}")
    fit = None
    if header.get("fit") is not None:
        edges = header["bin_edges"]
        if not isinstance(edges, list) or not all(isinstance(e, (int, float)) and
                                                  math.isfinite(e) for e in edges):
            raise ValueError("bin_edges must be a list of finite numbers")
        fit = AttenuationFit(
            height=height, width=width, grid=int(header["grid"]), edges=np.array(edges),
            samples=arrays["fit_samples"], options=dict(header["fit"]["options"]),
            diagnostics={str(k): int(v) for k, v in header["fit"]["diagnostics"].items()},
            **{name: arrays[name] for name in _FIT_ARRAYS})
    multiview = None
    mv = header.get("multiview")
    if mv is not None:
        multiview = MultiviewFit.from_header(mv, arrays, height, width)
    return CorrectionParams(
        mode=mode, target_mean=float(target["mean"]), target_std=float(target["std"]),
        height=height, width=width, global_mean=arrays["global_mean"],
        global_std=arrays["global_std"], pixel_mean=arrays["pixel_mean"],
        pixel_std=arrays["pixel_std"], fit=fit, multiview=multiview,
        samples=dict(header.get("samples") or {}), survey=dict(header.get("survey") or {}),
        exposure=(None if header.get("exposure") is None
                  else ExposureFit.from_dict(dict(header["exposure"]))),
        selection=dict(header.get("selection") or {}), natural=bool(target.get("natural")))


def model_summary(params: CorrectionParams) -> dict:
    """A readable, JSON-able summary of a model (what ``seacolour inspect`` shows).

    Returns
    -------
    dict
        ``mode``, ``target``, ``image_size``, ``grid``, ``bins`` and ``range`` (bin edges
        span), ``samples`` (images and samples per pixel / per cell), ``survey``,
        ``fallbacks`` (reason -> number of (cell, channel) fits), ``parameters``: per
        channel the min / median / max of a*, b, c and sigma_R over fitted cells, and of the
        per-pixel mean and std; with a multiview calibration ``multiview``
        (:meth:`seacolour.multiview.MultiviewFit.summary`).
    """
    channels = ("R", "G", "B")

    def spread(values: np.ndarray, mask: np.ndarray | None = None) -> dict:
        out = {}
        for k, name in enumerate(channels):
            v = values[..., k]
            v = v[mask[..., k]] if mask is not None else v.ravel()
            out[name] = ([float(np.min(v)), float(np.median(v)), float(np.max(v))]
                         if v.size else None)
        return out

    summary: dict = {
        "mode": params.mode,
        "target": {"mean": params.target_mean, "std": params.target_std},
        "image_size": {"width": params.width, "height": params.height},
        "grid": params.grid,
        "samples": params.samples,
        "survey": params.survey,
        "parameters": {"pixel_mean": spread(params.pixel_mean),
                       "pixel_std": spread(params.pixel_std)},
    }
    fit = params.fit
    if fit is not None:
        fitted = fit.reason == 0
        summary["bins"] = len(fit.edges) - 1
        summary["range"] = [float(fit.edges[0]), float(fit.edges[-1])]
        summary["fallbacks"] = dict(fit.diagnostics)
        for name in ("a_star", "b", "c", "sigma_r"):
            summary["parameters"][name] = spread(getattr(fit, name), fitted)
    if params.multiview is not None:
        summary["multiview"] = params.multiview.summary()
    if params.exposure is not None:
        summary["exposure"] = {**params.exposure.to_dict(), "spread": params.exposure.spread}
    if params.selection:
        summary["selection"] = params.selection
    return summary
