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
     "arrays": {"pixel_mean": {"shape": [...], "dtype": "float32"}, ...},
     "mode_params": {"MODE": {...}}}                # only with a registered mode's own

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
import struct
import zipfile
from pathlib import Path

import numpy as np

import seacolour
from seacolour.correct import CorrectionParams
from seacolour.errors import SeacolourError
from seacolour.exposure import ExposureFit
from seacolour.fit import AttenuationFit
from seacolour.layout import MODEL_NAME
from seacolour.modes import MODES
from seacolour.multiview import MultiviewFit
from seacolour.survey.headers import npy_layout
from seacolour.survey.io import MAX_PIXELS, pixel_count, write_bytes_atomic

__all__ = ["FORMAT", "VERSION", "ModelFieldError", "load_model", "model_summary", "save_model"]

FORMAT = "seacolour-model"
VERSION = 1
# MODEL_NAME, the model's file name where a stage picks it (``SURVEY/seacolour/``, a run
# folder), is a name of the folders' layout (seacolour.layout).

_FIT_ARRAYS = ("a_star", "b", "c", "sigma_r", "r2", "reason")


def _json_safe(name: str, value: object) -> object:
    try:
        return json.loads(json.dumps(value, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise SeacolourError(f"{name} must be JSON-serialisable (finite numbers, strings, lists, "
                             f"dicts): {exc}") from None


def model_bytes(params: CorrectionParams, *, survey: dict | None = None) -> bytes:
    """The model file's bytes for ``params`` (what :func:`save_model` writes)."""
    if not isinstance(params, CorrectionParams):
        raise SeacolourError(f"model must be a CorrectionParams, got {type(params).__name__}")
    if survey is not None and not isinstance(survey, dict):
        raise SeacolourError(f"survey must be a dict, got {type(survey).__name__}")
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
    if params.mode_params:  # a registered mode's own parameters (none for the built-in ones)
        header["mode_params"] = _json_safe("mode_params", params.mode_params)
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


#: Most bytes the model's ``header`` entry may take uncompressed; it is read before anything
#: else. Per-image entries (exposure gains, skipped files) need about 150 bytes an image
#: stored, so this leaves room for surveys of 200 000 images.
MAX_HEADER_BYTES = 32 << 20
# A stored array's .npy header: numpy pads it to 64 bytes and refuses more than 10 000.
_NPY_HEADER_SLACK = 16 << 10
# The arrays a model holds, in elements: pixel_mean, pixel_std (H, W, 3), the grid maps and
# multiview's terms are smaller. More is no model of this size.
_ELEMENTS_PER_PIXEL = 12
_NUMERIC_KINDS = "biuf"


class ModelFieldError(ValueError):
    """A model header field of the wrong type or value; the message names the field."""

    def __init__(self, field: str, expected: str, got: object) -> None:
        text = json.dumps(got) if _json_able(got) else repr(got)
        if len(text) > 60:
            text = text[:57] + "..."
        super().__init__(f"model header field {field!r} must be {expected}, got {text}")


def _json_able(value: object) -> bool:
    try:
        json.dumps(value)
    except (TypeError, ValueError):
        return False
    return True


def load_model(path: str | os.PathLike, expect_size: tuple[int, int] | None = None, *,
               max_pixels: float | None = None) -> CorrectionParams:
    """Read and validate a model file.

    The archive is read defensively: the ``header`` entry first (at most
    :data:`MAX_HEADER_BYTES`), every field of it checked for its type, then each array entry
    only after its declared size (in the zip directory and in its own ``.npy`` header) is
    checked against what the header says, so a small file cannot make this allocate or
    inflate more than the model it describes.

    Parameters
    ----------
    path : path-like
        A file written by :func:`save_model`.
    expect_size : (int, int), optional
        ``(height, width)`` of the images to be corrected (e.g. ``image.shape[:2]``); a
        model for another size is refused.
    max_pixels : int or float, optional
        Most pixels the model's images may have: :data:`seacolour.survey.io.MAX_PIXELS` by
        default, and never less than ``expect_size`` (images that were read).

    Returns
    -------
    CorrectionParams
        With the full-resolution maps interpolated from the stored grid.

    Raises
    ------
    ValueError
        Naming the file: when it is missing, not a seacolour model, of an unknown format
        version, corrupt, has a header field of the wrong type (naming the field), declares
        more than it holds, or is for images of another size than ``expect_size``.
    """
    path = Path(path)
    limit = float(MAX_PIXELS if max_pixels is None else max_pixels)
    if expect_size is not None:
        try:
            exp_h, exp_w = (int(v) for v in expect_size)
        except (TypeError, ValueError):
            raise SeacolourError(f"expect_size must be (height, width), got "
                                 f"{expect_size!r}") from None
        limit = max(limit, float(exp_h * exp_w))
    if path.is_dir():
        inside = path / MODEL_NAME
        hint = f"; did you mean {inside}?" if inside.is_file() else ""
        raise SeacolourError(f"{path}: is a folder, not a model file{hint}")
    if not path.is_file():
        raise SeacolourError(f"{path}: no such model file")
    try:
        # Our own handle, read through zipfile entry by entry (not np.load, which reads an
        # entry whole, whatever it declares).
        with open(path, "rb") as fh:
            # An .npz is a zip archive: check its signature, so that a text file or an image
            # passed by mistake is called what it is.
            if fh.read(4) not in (b"PK\x03\x04", b"PK\x05\x06"):
                raise SeacolourError("not an .npz archive")
            _check_directory(fh)
            fh.seek(0)
            with zipfile.ZipFile(fh) as archive:
                header, arrays = _read_archive(archive, limit)
    except _NotOurs as exc:
        raise SeacolourError(f"{path}: not a seacolour model file (format {exc.args[0]!r}, "
                             f"expected {FORMAT!r})") from None
    except _BadVersion as exc:
        raise SeacolourError(f"{path}: unsupported model file version {exc.args[0]!r} "
                             f"(this seacolour {seacolour.__version__} reads version {VERSION})"
                             ) from None
    except (ModelFieldError, _TooLarge) as exc:
        raise SeacolourError(f"{path}: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - anything a damaged archive raises
        raise _corrupt(path, exc) from None

    try:
        params = _params_from(header, arrays)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise _corrupt(path, exc) from None
    if expect_size is not None and (exp_h, exp_w) != (params.height, params.width):
        raise SeacolourError(f"{path}: the model is for {params.width}x{params.height} images "
                             f"(width x height) but these images are {exp_w}x{exp_h}")
    return params


# The zip directory, which zipfile reads whole before any entry: a model's lists a few
# dozen entries in a few kB.
_MAX_DIRECTORY_BYTES = 16 << 20


def _check_directory(fh) -> None:
    """Refuse a zip directory declaring more than :data:`_MAX_DIRECTORY_BYTES`.

    Read from the end-of-directory record (and its zip64 form) as zipfile would, before
    zipfile reads the directory into memory: a sparse multi-GB file could declare GBs.
    """
    size = fh.seek(0, os.SEEK_END)
    tail_length = min(size, 22 + 0xFFFF)  # the record, then a comment of at most 64 kB
    fh.seek(size - tail_length)
    tail = fh.read(tail_length)
    at = tail.rfind(b"PK\x05\x06")
    if at < 0 or at + 22 > len(tail):
        return  # no record: zipfile says it is no zip file
    declared = struct.unpack_from("<I", tail, at + 12)[0]
    if declared == 0xFFFFFFFF and at >= 20 and tail[at - 20:at - 16] == b"PK\x06\x07":
        fh.seek(struct.unpack_from("<Q", tail, at - 12)[0])  # the zip64 record's offset
        record = fh.read(56)
        if len(record) == 56 and record[:4] == b"PK\x06\x06":
            declared = struct.unpack_from("<Q", record, 40)[0]
    if declared > _MAX_DIRECTORY_BYTES:
        raise _TooLarge(f"zip directory declares {declared} bytes, more than "
                        f"{_MAX_DIRECTORY_BYTES}")


class _NotOurs(Exception):
    pass


class _BadVersion(Exception):
    pass


class _TooLarge(Exception):
    """An entry declaring more than the header allows (a zip bomb, or damage)."""


def _read_header(archive: zipfile.ZipFile, limit: float) -> dict:
    """The ``header`` entry, read within :data:`MAX_HEADER_BYTES`, and validated."""
    try:
        info = archive.getinfo("header.npy")
    except KeyError:
        raise SeacolourError("no header entry") from None
    if info.file_size > MAX_HEADER_BYTES:
        raise _TooLarge(f"header entry inflates to {info.file_size} bytes, more than "
                        f"{MAX_HEADER_BYTES}")
    stored = _read_entry(archive, info, "header", kinds="U")
    if stored.shape != ():
        raise SeacolourError("header entry is not a string")
    header = json.loads(str(stored[()]))
    if not isinstance(header, dict):
        raise SeacolourError("header is not a JSON object")
    fmt = header.get("format")
    if fmt != FORMAT:
        raise _NotOurs(fmt)
    version = header.get("version")
    if version != VERSION:
        raise _BadVersion(version)
    _validate_header(header, limit)
    return header


def _read_archive(archive: zipfile.ZipFile, limit: float
                  ) -> tuple[dict, dict[str, np.ndarray]]:
    header = _read_header(archive, limit)
    arrays = {}
    for name, spec in header["arrays"].items():
        try:
            info = archive.getinfo(f"{name}.npy")
        except KeyError:
            raise SeacolourError(f"no array entry {name!r}") from None
        dtype = np.dtype(spec["dtype"])
        nbytes = math.prod(spec["shape"]) * dtype.itemsize
        # zipfile stops inflating at the declared size (and then fails its CRC check), so
        # bounding the declared size bounds what reading the entry can cost.
        if info.file_size > nbytes + _NPY_HEADER_SLACK:
            raise _TooLarge(f"array entry {name!r} inflates to {info.file_size} bytes but the "
                            f"header declares {dtype} {tuple(spec['shape'])} ({nbytes} bytes)")
        arrays[name] = _read_entry(archive, info, name, expect=(tuple(spec["shape"]), dtype))
    return header, arrays


def _read_entry(archive: zipfile.ZipFile, info: zipfile.ZipInfo, name: str, *,
                kinds: str = _NUMERIC_KINDS,
                expect: tuple[tuple[int, ...], np.dtype] | None = None) -> np.ndarray:
    """One ``.npy`` entry, its own header checked before its data are allocated."""
    with archive.open(info) as entry:
        shape, dtype = npy_layout(entry)
        nbytes = math.prod(shape) * dtype.itemsize
        if dtype.kind not in kinds:
            raise SeacolourError(f"array {name} has dtype {dtype}")
        if expect is not None and (shape, dtype) != expect:
            raise SeacolourError(f"array {name} is {dtype} {shape}, header says "
                                 f"{expect[1]} {expect[0]}")
        if nbytes > info.file_size:
            raise SeacolourError(f"array {name} declares {nbytes} bytes in a {info.file_size}-byte "
                                 "entry")
        entry.seek(0)
        return np.lib.format.read_array(entry, allow_pickle=False)


# --------------------------------------------------------------------------------------------
# Header validation: every field a reader (correct, inspect, report) uses, checked once here


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


_POSITIVE = ("a positive integer", lambda v: _is_int(v) and v > 0)
_COUNT = ("a non-negative integer", lambda v: _is_int(v) and v >= 0)
_NUMBER = ("a finite number", _is_number)
_POSITIVE_NUMBER = ("a positive finite number", lambda v: _is_number(v) and v > 0)
_TEXT = ("a string", lambda v: isinstance(v, str))
_FLAG = ("true or false", lambda v: isinstance(v, bool))
_OBJECT = ("a JSON object", lambda v: isinstance(v, dict))
_TEXTS = ("a list of strings", lambda v: isinstance(v, list)
          and all(isinstance(x, str) for x in v))
_NUMBERS_OR_NULL = ("a JSON object of numbers or nulls", lambda v: isinstance(v, dict)
                    and all(x is None or _is_number(x) for x in v.values()))


def _field(header: dict, dotted: str, spec: tuple, *, required: bool = False) -> object:
    """The value at ``dotted`` ("a.b"), checked against ``spec`` unless absent or null."""
    value: object = header
    for key in dotted.split("."):
        value = value.get(key) if isinstance(value, dict) else None
    if value is None:
        if required:
            raise ModelFieldError(dotted, spec[0], value)
        return None
    if not spec[1](value):
        raise ModelFieldError(dotted, spec[0], value)
    return value


def _map_of(header: dict, dotted: str, spec: tuple) -> None:
    """Every value of the object at ``dotted`` checked against ``spec``."""
    values = _field(header, dotted, _OBJECT) or {}
    for key, value in values.items():
        if not spec[1](value):
            raise ModelFieldError(f"{dotted}.{key}", spec[0], value)


def _validate_header(header: dict, limit: float) -> None:
    """Refuse, naming the field, any header field of the wrong type (:class:`ModelFieldError`).

    Also refuses an ``image_size`` over ``limit`` pixels and ``arrays`` entries of other
    shapes than the image size allows, before any array is read.
    """
    mode = header.get("mode")
    if mode not in MODES:
        raise ModelFieldError("mode", "one of " + ", ".join(MODES), mode)
    _field(header, "target", _OBJECT, required=True)
    _field(header, "target.mean", _NUMBER, required=True)
    _field(header, "target.std", _NUMBER, required=True)
    _field(header, "target.natural", _FLAG)
    _field(header, "image_size", _OBJECT, required=True)
    height = _field(header, "image_size.height", _POSITIVE, required=True)
    width = _field(header, "image_size.width", _POSITIVE, required=True)
    if height * width > limit:
        raise _TooLarge(f"model header field 'image_size' declares {width}x{height} pixels "
                        f"({pixel_count(height * width)}), more than --max-pixels "
                        f"{pixel_count(limit)}")
    _field(header, "grid", _POSITIVE, required=True)
    fit = _field(header, "fit", _OBJECT)
    edges = ("a list of at least 2 increasing finite numbers",
             lambda v: isinstance(v, list) and len(v) >= 2 and all(map(_is_number, v))
             and all(a < b for a, b in zip(v, v[1:], strict=False)))
    _field(header, "bin_edges", edges, required=fit is not None)
    if fit is not None:
        _field(header, "fit.options", _OBJECT, required=True)
        _map_of(header, "fit.diagnostics", _COUNT)
    _field(header, "multiview", _OBJECT)
    _field(header, "samples", _OBJECT)
    for key in ("images", "images_with_range", "out_of_range"):
        _field(header, f"samples.{key}", _COUNT)
    for key in ("pixel_samples", "range_samples_per_cell"):
        _field(header, f"samples.{key}", _NUMBERS_OR_NULL)
    _field(header, "survey", _OBJECT)
    _field(header, "survey.root", _TEXT)
    _field(header, "survey.images", _COUNT)
    _field(header, "survey.images_used", _COUNT)
    _field(header, "survey.range_units", _TEXT)
    _field(header, "survey.skipped", _TEXTS)
    _field(header, "survey.assumptions", _TEXTS)
    if _field(header, "exposure", _OBJECT) is not None:
        _field(header, "exposure.source", _TEXT)
        _map_of(header, "exposure.gains", _POSITIVE_NUMBER)
        _map_of(header, "exposure.free_gains", _POSITIVE_NUMBER)
        for key in ("residual", "range_power", "range_effect", "range_power_error"):
            _field(header, f"exposure.{key}", _NUMBER)
    if _field(header, "selection", _OBJECT):
        _validate_selection(header)
    _map_of(header, "mode_params", _OBJECT)
    _validate_arrays(header, height, width)


def _validate_selection(header: dict) -> None:
    _field(header, "selection.chosen", _TEXT, required=True)
    if not _field(header, "selection.scored", _FLAG):
        return
    _field(header, "selection.raw.held_out.mean", _NUMBER, required=True)
    for key in ("held_out_tracks", "images_scored"):
        _field(header, f"selection.{key}", _COUNT)
    _map_of(header, "selection.not_chosen", _TEXT)
    _map_of(header, "selection.not_applicable", _TEXT)
    candidates = _field(header, "selection.candidates", _OBJECT, required=True)
    for mode, score in candidates.items():
        field = f"selection.candidates.{mode}"
        _value(field, score, _OBJECT)
        _value(f"{field}.structure", score.get("structure"), _NUMBER)
        held = score.get("held_out")
        if held is not None:
            _value(f"{field}.held_out", held, _OBJECT)
            _value(f"{field}.held_out.mean", held.get("mean"), _NUMBER)


def _value(field: str, value: object, spec: tuple) -> None:
    if not spec[1](value):
        raise ModelFieldError(field, spec[0], value)


def _validate_arrays(header: dict, height: int, width: int) -> None:
    arrays = _field(header, "arrays", _OBJECT, required=True)
    # Shapes are checked against each other when the model is built (CorrectionParams):
    # here only their total, so that nothing is read for arrays no model of this size has.
    total = 0
    for name, spec in arrays.items():
        field = f"arrays.{name}"
        if not isinstance(spec, dict):
            raise ModelFieldError(field, "a JSON object with shape and dtype", spec)
        shape = spec.get("shape")
        if not (isinstance(shape, list) and len(shape) <= 4
                and all(_is_int(n) and n >= 0 for n in shape)):
            raise ModelFieldError(f"{field}.shape", "a list of at most 4 non-negative "
                                  "integers", shape)
        try:
            dtype = np.dtype(spec.get("dtype")) if isinstance(spec.get("dtype"), str) else None
        except (TypeError, ValueError):
            dtype = None
        if dtype is None or dtype.kind not in _NUMERIC_KINDS or dtype.itemsize > 8:
            raise ModelFieldError(f"{field}.dtype", "a numeric dtype name (e.g. 'float32')",
                                  spec.get("dtype"))
        total += math.prod(shape)
    if total > _ELEMENTS_PER_PIXEL * height * width:
        raise _TooLarge(f"model header field 'arrays' declares {total} values, more than a "
                        f"model of {width}x{height} images holds")


def _params_from(header: dict, arrays: dict[str, np.ndarray]) -> CorrectionParams:
    mode = header["mode"]
    if mode not in MODES:
        raise SeacolourError(f"unknown mode {mode!r}")
    size = header["image_size"]
    height, width = int(size["height"]), int(size["width"])
    target = header["target"]
    for name, spec in header["arrays"].items():
        a = arrays[name]
        if list(a.shape) != list(spec["shape"]) or str(a.dtype) != spec["dtype"]:
            raise SeacolourError(f"array {name} is {a.dtype} {a.shape}, header says "
                                 f"{spec['dtype']} {tuple(spec['shape'])}")
    fit = None
    if header.get("fit") is not None:
        edges = header["bin_edges"]
        if not isinstance(edges, list) or not all(isinstance(e, (int, float)) and
                                                  math.isfinite(e) for e in edges):
            raise SeacolourError("bin_edges must be a list of finite numbers")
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
        selection=dict(header.get("selection") or {}), natural=bool(target.get("natural")),
        mode_params=dict(header.get("mode_params") or {}))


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
        if isinstance(fit.options.get("b_tracks"), dict):
            summary["b_tracks"] = {**fit.options["b_tracks"],
                                   "used": fit.options.get("b_known") or [None] * 3}
    if params.multiview is not None:
        summary["multiview"] = params.multiview.summary()
    if params.exposure is not None:
        summary["exposure"] = {**params.exposure.to_dict(), "spread": params.exposure.spread,
                               "fall_off": params.exposure.fall_off,
                               "lighting_evidence": params.exposure.lighting_evidence}
    if params.selection:
        summary["selection"] = params.selection
    if params.mode_params:
        summary["mode_params"] = params.mode_params
    return summary
