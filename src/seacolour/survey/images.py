"""An image set of a survey matched to its SfM views and range maps.

Evaluating, texturing and the consistency maps all read an image set (the survey's own
``images/`` or a correction's output folder) the same way: the images are matched by stem to
the views of the survey's SfM model, each view gets its range map, and every image and map is
checked against its camera's size when loaded. :class:`SurveyImages` is that one loader;
:func:`image_stem` is how an image name in a camera model (COLMAP or Metashape) is matched to
a file.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from seacolour.sfm.model import View, read_model
from seacolour.survey.contract import Survey, discover_survey, files_by_stem
from seacolour.survey.io import (
    IMAGE_SUFFIXES,
    RANGE_SUFFIXES,
    ImageOptions,
    SurveyError,
    UnreadableFileError,
    check_declared_pixels,
    image_size,
    range_size,
    read_image,
    read_range,
)

log = logging.getLogger(__name__)

__all__ = ["SurveyImages", "image_stem"]


def image_stem(name: str) -> str:
    """Stem of an image name as stored in a model: directories and a known suffix dropped.

    ``"cam0/img_0001.png"`` -> ``"img_0001"``; a Metashape label without suffix such as
    ``"PR_20101027_233023_464_LC16"`` is kept whole (``"img.0001"`` too).
    """
    base = Path(name.replace("\\", "/")).name
    suffix = Path(base).suffix
    return base[: -len(suffix)] if suffix.lower() in IMAGE_SUFFIXES else base


@dataclass(eq=False)
class SurveyImages:
    """An image set of a survey matched to its SfM views and range maps.

    Use :meth:`open`. ``views`` are the views with an image in the set (and, unless opened
    with ``need_ranges=False``, a range map), in model order.

    Attributes
    ----------
    survey : Survey
    images_dir : Path
    views : list of View
    images : dict of str to Path
        Stem -> image file.
    ranges : dict of str to Path
        Stem -> range map.
    options : ImageOptions or None
    strict : bool
        When False (default), a view whose image or range map cannot be decoded is skipped
        (the loader returns None) with a warning naming the file.
    """

    survey: Survey
    images_dir: Path
    views: list[View]
    images: dict[str, Path]
    ranges: dict[str, Path]
    options: ImageOptions | None = None
    strict: bool = False

    @classmethod
    def open(cls, survey_root: str | os.PathLike, images_dir: str | os.PathLike,
             options: ImageOptions | None = None, strict: bool = False, *,
             sfm: str | os.PathLike | None = None,
             ranges_dir: str | os.PathLike | None = None, need_ranges: bool = True,
             purpose: str = "texturing") -> SurveyImages:
        """Match ``images_dir/<stem>.*`` to the views of the survey's SfM model.

        Parameters
        ----------
        survey_root : path-like
            The survey folder.
        images_dir : path-like
            The image set, ``<stem>.png|.tif|.tiff|.jpg|.jpeg`` per view.
        options : ImageOptions, optional
            How to read the images.
        strict : bool
            Raise on an unreadable image or range map (:meth:`__call__`) instead of skipping.
        sfm : path-like, optional
            Read the views from this COLMAP model instead of the survey's (ground truth
            poses); the survey must still have a model of its own.
        ranges_dir : path-like, optional
            Take the range maps from this folder (``<stem>.tif|.tiff|.npy|.exr``, any stem;
            none if it does not exist) instead of those the survey pairs with its images.
        need_ranges : bool
            Keep only the views with a range map, and refuse a set without any (texturing);
            with False, views without one stay and :meth:`load_ranges` gives None for them.
        purpose : str
            What the poses are needed for, in the error of a survey without a model.

        Raises
        ------
        SurveyError
            No SfM model, a missing ``images_dir``, or no view with an image (and a range
            map, with ``need_ranges``).
        """
        survey = discover_survey(survey_root)
        if survey.sfm is None:
            raise SurveyError(f"{survey.root / 'sfm'}: no COLMAP model (images.txt or "
                              f"images.bin); {purpose} needs the camera poses")
        views = read_model(survey.sfm if sfm is None else Path(sfm))
        images_dir = Path(images_dir)
        if not images_dir.is_dir():
            raise SurveyError(f"{images_dir}: is a file, not an images folder"
                              if images_dir.exists() else
                              f"{images_dir}: images folder does not exist")
        images = files_by_stem(images_dir, IMAGE_SUFFIXES)[0]
        if not images:
            raise SurveyError(f"{images_dir}: no images ({', '.join(IMAGE_SUFFIXES)})")
        views = [view for view in views if view.stem in images]
        if not views:
            raise SurveyError(f"{images_dir}: no image matches a view of the SfM model in "
                              f"{survey.sfm} (expected <stem>{'|'.join(IMAGE_SUFFIXES)})")
        if ranges_dir is None:
            ranges = {item.stem: item.range for item in survey.items if item.range is not None}
        else:
            ranges_dir = Path(ranges_dir)
            ranges = files_by_stem(ranges_dir, RANGE_SUFFIXES)[0] if ranges_dir.is_dir() else {}
        if need_ranges:
            views = [view for view in views if view.stem in ranges]
            if not views:
                raise SurveyError(f"{survey.root / 'ranges'}: no range map for any image of "
                                  f"{images_dir}; run `seacolour ranges` first")
        return cls(survey, images_dir, views, images, ranges, options, strict)

    def load_ranges(self, view: View) -> np.ndarray | None:
        """The view's range map, checked against its camera; None if it has none."""
        path = self.ranges.get(view.stem)
        if path is None:
            return None
        shape = (view.camera.height, view.camera.width)
        limit = (self.options or ImageOptions()).max_pixels
        _check_declared(path, range_size(path), shape, "range map", limit)
        ranges = read_range(path, limit)
        if ranges.shape != shape:
            raise SurveyError(f"{path}: range map is {ranges.shape[1]}x{ranges.shape[0]} but "
                              f"its camera is {shape[1]}x{shape[0]}")
        return ranges

    def load_image(self, view: View) -> np.ndarray:
        """The view's image (linear RGB in [0, 1]), checked against its camera."""
        shape = (view.camera.height, view.camera.width)
        path = self.images[view.stem]
        _check_declared(path, image_size(path), shape, "image",
                        (self.options or ImageOptions()).max_pixels)
        image = read_image(path, self.options)
        if image.shape[:2] != shape:
            raise SurveyError(f"{path}: image is {image.shape[1]}x{image.shape[0]} but its "
                              f"camera is {shape[1]}x{shape[0]}")
        return image

    def __call__(self, view: View) -> tuple[np.ndarray, np.ndarray] | None:
        """The :data:`~seacolour.geometry.ImageLoader` of the set: ``(image, ranges)``, or
        None to skip an unreadable view (unless ``strict``)."""
        try:
            return self.load_image(view), self.load_ranges(view)
        except UnreadableFileError as exc:
            if self.strict:
                raise
            log.warning("texture: skipped an unreadable file: %s", exc)
            return None


def _check_declared(path: Path, declared: tuple[int, int] | None, shape: tuple[int, int],
                    what: str, max_pixels: float) -> None:
    """Refuse a file whose header declares another size than its camera's ``(h, w)`` (or,
    first, more than ``max_pixels``), before it is decoded (what the reader checks after)."""
    if declared is not None and declared != (shape[1], shape[0]):
        check_declared_pixels(path, *declared, max_pixels)
        raise SurveyError(f"{path}: {what} is {declared[0]}x{declared[1]} but its camera is "
                          f"{shape[1]}x{shape[0]}")
