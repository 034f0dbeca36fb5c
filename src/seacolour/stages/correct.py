"""The ``correct`` stage: every image of a survey corrected with a model.

:func:`correct_survey` is resumable: each image is written atomically and the job is
recorded in ``OUT/.seacolour-correct.json`` (:func:`seacolour.layout.correct_journal`).
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path

from seacolour.checks import check_choice
from seacolour.correct import CorrectionParams, correct_image
from seacolour.errors import SeacolourError
from seacolour.guard import check_output, check_output_folder, output_lock
from seacolour.journal import Journal, file_digest, fingerprint
from seacolour.layout import correct_journal
from seacolour.model import load_model, model_bytes
from seacolour.modes import get_mode
from seacolour.options import ExecOptions
from seacolour.progress import Progress
from seacolour.scheduler import Scheduler
from seacolour.stages.common import (
    _camera_rays,
    _cameras,
    _image_size,
    _load,
    _warn_missing_ranges,
    _warn_skipped,
)
from seacolour.survey import ImageOptions, Survey, discover_survey
from seacolour.survey.io import (
    ENCODINGS,
    IMAGE_FORMATS,
    image_encoding,
    write_image,
)


def _output_dir(found: Survey, out_dir: str | os.PathLike) -> Path:
    # Never into (or replacing) a survey input, through symlinks too; never a file.
    out = check_output_folder(out_dir)
    return check_output(out, found, what="corrected images")


def correct_survey(survey: str | os.PathLike, model: str | os.PathLike | CorrectionParams,
                   out_dir: str | os.PathLike, *, fmt: str = "auto",
                   output_encoding: str = "auto",
                   overwrite: bool = False, options: ImageOptions | None = None,
                   scheduler: Scheduler | str | None = None, workers: int | None = None,
                   strict: bool = False, progress: Progress | None = None) -> CorrectResult:
    """Correct every image of a survey with a model (the ``correct`` stage).

    Pixels with unknown range, and images without a range map, get the per-pixel
    grey-world correction (Eq. 15); the others Eq. 18 in mode ``attenuation``.

    Resumable: each image is written atomically and ``OUT/.seacolour-correct.json`` records
    the job (model digest, format, options, images). Rerun with the same arguments after an
    interruption, it keeps the images already written and makes the missing ones; outputs
    of any other job are an error without ``overwrite``.

    Parameters
    ----------
    survey : path-like
        Survey folder.
    model : path-like or CorrectionParams
        A model file from :func:`fit_survey`, or the parameters themselves.
    out_dir : path-like
        Folder for ``<stem>.png|.tif|.jpg``; never the survey's ``images/``.
    fmt : {"auto", "png16", "tif16", "jpg8"}
        Output format; ``auto``: the input's container (JPEG in, JPEG out; TIFF in, 16-bit
        TIFF out; PNG in, 16-bit PNG out).
    output_encoding : {"auto", "srgb", "linear"}
        How the outputs encode their values; ``auto``: as the inputs do (8-bit JPEG outputs
        are always sRGB: eight bits cannot hold linear values without banding). The inputs'
        EXIF, XMP and ICC profile are copied to JPEG and PNG outputs.
    overwrite : bool
        Redo and replace every output.
    options : ImageOptions, optional
        How to read the images.
    scheduler : Scheduler or str, optional
        Where the per-image jobs run (:mod:`seacolour.scheduler`; default ``local``).
    workers : int, optional
        Local workers.
    strict : bool
        Raise on an unreadable image or range map instead of skipping it (with a warning).
    progress : callable, optional
        ``progress(done, total)`` per image.

    Returns
    -------
    CorrectResult
        The corrected images in survey order, and the skipped ones.
    """
    _check_format(fmt, output_encoding)
    execution = ExecOptions(scheduler=Scheduler.of(scheduler, workers), strict=strict,
                            image=options, progress=progress)
    found = discover_survey(survey)
    out = _output_dir(found, out_dir)
    fmt = _output_format(found, fmt)
    encoding = _output_encoding(found, fmt, output_encoding, options)
    suffix = IMAGE_FORMATS[fmt][0]
    targets = [out / f"{item.stem}{suffix}" for item in found.items]
    size = _image_size(found.items, options, strict)
    if isinstance(model, CorrectionParams):
        params = model
        if (params.height, params.width) != size:
            raise SeacolourError(f"model is for {params.width}x{params.height} images but the "
                                 f"survey's are {size[1]}x{size[0]}")
        digest = _params_digest(params)
    else:
        params = load_model(model, expect_size=size)
        digest = file_digest(model)
    job = fingerprint({"stage": "correct", "model": digest, "fmt": fmt, "encoding": encoding,
                       "options": repr(options), "survey": str(found.root.resolve()),
                       "images": [item.image.name for item in found.items]})
    # One job at a time per output folder: two models racing would each own some outputs.
    with output_lock(out, "correct"):
        return _correct_locked(found, params, out, job, targets, size, fmt, encoding,
                               execution, overwrite)


def _correct_locked(found, params, out, job, targets, size, fmt, encoding,
                    execution: ExecOptions, overwrite) -> CorrectResult:
    """:func:`correct_survey` once its output folder is locked."""
    options, strict, progress = execution.image, execution.strict, execution.progress
    journal = Journal.begin(correct_journal(out), job, targets,
                            [t for t in targets if t.exists()], overwrite)
    spec = get_mode(params.mode)
    if spec.needs_ranges:
        _warn_missing_ranges(found)
    cameras = _cameras(found) if spec.needs_geometry else {}
    rays = _camera_rays(cameras)
    todo = [(item, target, cameras.get(item.stem))
            for item, target in zip(found.items, targets, strict=True)
            if target not in journal.done]
    done = len(targets) - len(todo)

    def report(n: int, total: int) -> None:
        if progress is not None:
            progress(done + n, len(targets))

    messages = execution.scheduler.map(
        _correct_job, todo, shared=(params, size, fmt, encoding, options, strict, rays),
        progress=report)
    skipped = [m for m in messages if m is not None]
    _warn_skipped(skipped, "correct")
    journal.finish(skipped)
    return CorrectResult([t for t in targets if t.exists()], skipped)


@dataclass
class CorrectResult:
    """What :func:`correct_survey` wrote.

    Attributes
    ----------
    written : list of Path
        The corrected images, in survey order (kept ones of a resumed job included).
    skipped : list of str
        One message per image that could not be read (no output for it).
    """

    written: list[Path]
    skipped: list[str] = field(default_factory=list)


def _correct_job(job: tuple, params: CorrectionParams, size: tuple[int, int], fmt: str,
                 encoding: str, options: ImageOptions | None, strict: bool,
                 rays: dict) -> str | None:
    item, target, camera = job
    loaded = _load(item, options, size, strict)
    if isinstance(loaded, str):
        return loaded
    corrected = correct_image(*loaded, params, rays=rays.get(camera),
                              gain=params.gain(item.stem), stem=item.stem)
    write_image(target, corrected, fmt, encoding=encoding,
                metadata=item.image if fmt in ("jpg8", "png16") else None)
    return None


OUTPUT_FORMATS = ("auto", *IMAGE_FORMATS)
OUTPUT_ENCODINGS = ("auto", *ENCODINGS)


def _check_format(fmt: str, encoding: str) -> None:
    check_choice("fmt", fmt, OUTPUT_FORMATS)
    check_choice("output_encoding", encoding, OUTPUT_ENCODINGS)


def _output_format(found: Survey, fmt: str) -> str:
    """``fmt``, or for ``auto`` the container of the survey's images."""
    if fmt != "auto":
        return fmt
    suffix = found.items[0].image.suffix.lower()
    return {".jpg": "jpg8", ".jpeg": "jpg8", ".tif": "tif16", ".tiff": "tif16"}.get(
        suffix, "png16")


def _output_encoding(found: Survey, fmt: str, encoding: str,
                     options: ImageOptions | None) -> str:
    """``encoding``, or for ``auto`` the inputs' (sRGB for 8-bit JPEG outputs)."""
    if encoding != "auto":
        return encoding
    if fmt == "jpg8":
        return "srgb"
    if options is not None and options.srgb is not None:
        return "srgb" if options.srgb else "linear"
    return image_encoding(found.items[0].image)


def _params_digest(params: CorrectionParams) -> str:
    """Digest of everything a correction depends on: the model file's bytes."""
    return hashlib.sha256(model_bytes(params)).hexdigest()
