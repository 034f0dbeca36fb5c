"""The survey folder contract: discovery and validation.

::

    SURVEY/
      images/<stem>.png|.tif|.tiff|.jpg|.jpeg   RGB 8/16-bit, or single-channel Bayer raw
      ranges/<stem>.tif|.tiff|.npy|.exr         float32 Euclidean range (not z-depth), metres
      sfm/                                      optional COLMAP model (text or binary)
      mesh.ply | mesh.obj                       optional surface model in the SfM world frame

An image without a range map is allowed but flagged: it can only get grey-world corrections.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from seacolour.layout import SurveyLayout
from seacolour.survey.io import (
    IMAGE_SUFFIXES,
    MAX_PIXELS,
    RANGE_SUFFIXES,
    ImageOptions,
    SurveyError,
    check_declared_pixels,
    image_size,
    range_size,
    read_image,
    read_range,
)


@dataclass(frozen=True)
class SurveyItem:
    """One image of a survey and its range map, if it has one."""

    stem: str
    image: Path
    range: Path | None


@dataclass(frozen=True)
class Survey:
    """A discovered survey folder.

    Attributes
    ----------
    root : Path
        The survey folder.
    items : list of SurveyItem
        Images sorted by stem.
    sfm : Path or None
        ``root/sfm`` when it holds a COLMAP model.
    mesh : Path or None
        ``root/mesh.ply`` or ``root/mesh.obj`` when present.
    orphan_ranges : list of Path
        Range maps with no image of the same stem.
    ignored : list of Path
        Files in ``images/`` that are not a supported image format.
    """

    root: Path
    items: list[SurveyItem]
    sfm: Path | None = None
    mesh: Path | None = None
    orphan_ranges: list[Path] = field(default_factory=list)
    ignored: list[Path] = field(default_factory=list)

    @property
    def layout(self) -> SurveyLayout:
        """The paths of the survey folder, whether or not they exist."""
        return SurveyLayout(self.root)

    @property
    def images_dir(self) -> Path:
        """``SURVEY/images``."""
        return self.layout.images

    @property
    def ranges_dir(self) -> Path:
        """``SURVEY/ranges``, whether or not it exists (``ranges`` writes it)."""
        return self.layout.ranges

    @property
    def sfm_dir(self) -> Path:
        """``SURVEY/sfm``, whether or not it holds a model (``sfm`` writes it); see ``sfm``."""
        return self.layout.sfm

    @property
    def mesh_path(self) -> Path:
        """``SURVEY/mesh.ply``, where ``sfm`` writes the mesh (the discovered one, which may
        be ``mesh.obj``, is ``mesh``)."""
        return self.layout.mesh

    @property
    def without_range(self) -> list[SurveyItem]:
        """Images that have no range map (grey-world corrections only)."""
        return [item for item in self.items if item.range is None]

    @property
    def work_dir(self) -> Path:
        """``SURVEY/seacolour``: where stages put their default outputs."""
        return self.layout.work


def files_by_stem(folder: Path, suffixes: tuple[str, ...]
                  ) -> tuple[dict[str, Path], list[Path]]:
    """The files of ``folder`` with one of ``suffixes``, by stem, and the other files.

    Hidden files and folders are skipped; two files with the same stem, and an entry with
    one of ``suffixes`` that is not a regular file (a FIFO, a broken link), are errors.
    """
    found: dict[str, Path] = {}
    ignored: list[Path] = []
    for entry in sorted(folder.iterdir()):
        if entry.name.startswith("."):
            continue
        if not entry.is_file():
            # A subfolder is skipped; an entry named as data that is no readable file (a
            # FIFO, a device, a broken or looping link) would be dropped unnoticed.
            if entry.suffix.lower() in suffixes and not entry.is_dir():
                raise SurveyError(f"{entry}: not a regular file (a FIFO, a device or a broken "
                                  "link)")
            continue
        if entry.suffix.lower() not in suffixes:
            ignored.append(entry)
            continue
        if entry.stem in found:
            raise SurveyError(f"{entry}: duplicate stem {entry.stem!r} "
                              f"(also {found[entry.stem].name}); keep one file per stem")
        found[entry.stem] = entry
    return found, ignored


def discover_survey(root: str | os.PathLike) -> Survey:
    """Find the images, range maps, SfM model and mesh of a survey folder.

    Only names are inspected here; pixel data are checked when read (:func:`load_item`).

    Parameters
    ----------
    root : path-like
        The survey folder.

    Returns
    -------
    Survey

    Raises
    ------
    SurveyError
        If the folder or its ``images/`` is missing or empty, ``images/``, ``ranges/`` or
        ``sfm/`` is a file or a broken link, or two files share a stem.
    """
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise SurveyError(f"{root}: is a file, not a survey folder")
    if not root.is_dir():
        raise SurveyError(f"{root}: survey folder does not exist")
    layout = SurveyLayout(root)
    for folder in (layout.images, layout.ranges, layout.sfm):
        # a file, or a broken or looping link, where a folder of the contract belongs: named,
        # not taken for a survey without it
        if folder.is_symlink() and not folder.exists():
            raise SurveyError(f"{folder}: a broken or looping link, not a folder")
        if folder.exists() and not folder.is_dir():
            raise SurveyError(f"{folder}: exists and is not a folder")
    images_dir = layout.images
    if not images_dir.is_dir():
        raise SurveyError(f"{root}: no images/ folder (see the survey folder contract)")
    images, ignored = files_by_stem(images_dir, IMAGE_SUFFIXES)
    if not images:
        raise SurveyError(f"{images_dir}: no images ({', '.join(IMAGE_SUFFIXES)})")
    ranges: dict[str, Path] = {}
    ranges_dir = layout.ranges
    if ranges_dir.is_dir():
        ranges, _ = files_by_stem(ranges_dir, RANGE_SUFFIXES)
    items = [SurveyItem(stem, path, ranges.get(stem)) for stem, path in sorted(images.items())]
    orphans = [path for stem, path in sorted(ranges.items()) if stem not in images]
    sfm_dir = layout.sfm
    has_model = sfm_dir.is_dir() and any(
        (sfm_dir / f"images.{ext}").is_file() for ext in ("txt", "bin"))
    mesh = next((path for path in layout.meshes if path.is_file()), None)
    return Survey(root, items, sfm_dir if has_model else None, mesh, orphans, ignored)


def load_item(item: SurveyItem, options: ImageOptions | None = None
              ) -> tuple[np.ndarray, np.ndarray | None]:
    """Read one survey image and its range map, checking that they agree in size.

    Returns
    -------
    image : numpy.ndarray
        ``(H, W, 3)`` float32 in [0, 1].
    ranges : numpy.ndarray or None
        ``(H, W)`` float32, NaN where unknown; ``None`` if the image has no range map.
    """
    image = read_image(item.image, options)
    if item.range is None:
        return image, None
    # The range map's header first: one of another size is refused before it is read (a
    # small file may declare a map of up to --max-pixels).
    declared = range_size(item.range)
    if declared is not None and declared != (image.shape[1], image.shape[0]):
        raise SurveyError(
            f"{item.range}: range map is {declared[0]}x{declared[1]} but image "
            f"{item.image.name} is {image.shape[1]}x{image.shape[0]}")
    ranges = read_range(item.range, (options or ImageOptions()).max_pixels)
    if ranges.shape != image.shape[:2]:
        raise SurveyError(
            f"{item.range}: range map is {ranges.shape[1]}x{ranges.shape[0]} but image "
            f"{item.image.name} is {image.shape[1]}x{image.shape[0]}")
    return image, ranges


def declared_size(items: Sequence[SurveyItem]) -> tuple[int, int] | None:
    """``(height, width)`` that most of the images' headers declare, read without decoding.

    Ties go to the size of the earliest image; None when no header can be read cheaply (the
    readers then report the files). The survey's size is taken from here, not from the
    first image decoded: an odd image that declares up to ``--max-pixels`` pixels would
    otherwise be decoded (and become the size every other image is refused against).
    """
    counts: dict[tuple[int, int], int] = {}
    for item in items:
        size = image_size(item.image)
        if size is not None:
            counts[size[1], size[0]] = counts.get((size[1], size[0]), 0) + 1
    if not counts:
        return None
    return max(counts, key=counts.__getitem__)  # the first of the largest counts


def check_header_sizes(items: Sequence[SurveyItem], size: tuple[int, int],
                       max_pixels: float = MAX_PIXELS) -> None:
    """Refuse, before anything is decoded, an image or range map whose header declares
    another size than the survey's ``(height, width)``.

    Raises
    ------
    SurveyError
        ``PATH: declares WxH pixels (N), more than --max-pixels M`` for an odd file that
        also declares more than ``max_pixels``; else ``IMAGE: image is WxH but the survey's
        images are WxH`` or ``RANGE: range map is WxH but image NAME is WxH``. A header
        that cannot be read is left to the readers.
    """
    height, width = size
    for item in items:
        found = image_size(item.image)
        if found is not None and found != (width, height):
            check_declared_pixels(item.image, *found, max_pixels)
            raise SurveyError(f"{item.image}: image is {found[0]}x{found[1]} but the survey's "
                              f"images are {width}x{height}")
        found = None if item.range is None else range_size(item.range)
        if found is not None and found != (width, height):
            check_declared_pixels(item.range, *found, max_pixels)
            raise SurveyError(f"{item.range}: range map is {found[0]}x{found[1]} but image "
                              f"{item.image.name} is {width}x{height}")
