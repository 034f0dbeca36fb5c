"""What every file-level stage shares: reading a survey's images the same way.

The survey's image size (from the first image that decodes), one image with its range map
and exposure gain (or, not ``strict``, why it cannot be read), the warnings for skipped
files and missing range maps, and the SfM cameras' pixel rays that multiview corrections
need.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np

from seacolour.sfm.model import read_model
from seacolour.survey import (
    ImageOptions,
    Survey,
    SurveyError,
    SurveyItem,
    UnreadableFileError,
    load_item,
)
from seacolour.survey.contract import check_header_sizes, declared_size
from seacolour.survey.io import read_image

log = logging.getLogger(__name__)


def _image_size(items: Sequence[SurveyItem], options: ImageOptions | None,
                strict: bool = True) -> tuple[int, int]:
    """The survey's image size, from the first image that decodes (``strict``: the first).

    The images' headers are read first: the size most of them declare is the survey's, and
    an image or range map declaring another is refused before anything is decoded
    (:func:`seacolour.survey.contract.check_header_sizes`), so an odd file of up to
    ``--max-pixels`` pixels costs no memory.
    """
    declared = declared_size(items)
    if declared is not None:
        check_header_sizes(items, declared, (options or ImageOptions()).max_pixels)
    for item in items:
        try:
            return read_image(item.image, options).shape[:2]
        except UnreadableFileError:
            if strict:
                raise
    raise SurveyError(f"{items[0].image.parent}: no image of the survey can be read")


def _check_size(item: SurveyItem, image: np.ndarray, size: tuple[int, int]) -> None:
    if image.shape[:2] != size:
        raise SurveyError(f"{item.image}: image is {image.shape[1]}x{image.shape[0]} but the "
                          f"survey's images are {size[1]}x{size[0]}")


def _load(item: SurveyItem, options: ImageOptions | None, size: tuple[int, int],
          strict: bool, gain: float = 1.0) -> tuple[np.ndarray, np.ndarray | None] | str:
    """The item's image (divided by its exposure ``gain``) and range map, or (not
    ``strict``) why a file of it cannot be read."""
    try:
        image, ranges = load_item(item, options)
    except UnreadableFileError as exc:
        if strict:
            raise
        return str(exc)
    _check_size(item, image, size)
    if gain != 1.0:
        image = image / np.float32(gain)
    return image, ranges


def _warn_skipped(skipped: Sequence[str], stage: str) -> None:
    for message in skipped:
        log.warning("%s: skipped an unreadable file: %s", stage, message)


def _warn_missing_ranges(found: Survey) -> None:
    missing = found.without_range
    if missing:
        log.warning("%d of %d images have no range map; they get per-pixel grey-world "
                    "corrections only (first: %s)", len(missing), len(found.items),
                    missing[0].image.name)


def _cameras(found: Survey) -> dict:
    """Image stem -> its camera in the SfM model (multiview needs the pixel rays)."""
    if found.sfm is None:
        raise SurveyError(f"{found.root}: a multiview model needs the survey's SfM model "
                          "(sfm/) for the camera rays")
    return {view.stem: view.camera for view in read_model(found.sfm)}


def _camera_rays(cameras: dict) -> dict:
    """Camera -> its float32 pixel rays, for the cameras of ``cameras`` (stem -> camera)."""
    return {camera: camera.pixel_rays().astype(np.float32) for camera in set(cameras.values())}
