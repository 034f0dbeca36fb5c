"""Readers and writers for survey images and range maps.

Normalisation (what a reader returns)
-------------------------------------
Images are returned as ``float32`` arrays of shape ``(H, W, 3)`` in RGB order with values in
[0, 1]:

* 8-bit files are divided by 255;
* 16-bit files are divided by ``2**bit_depth - 1`` (``bit_depth`` defaults to 16; pass 12 for
  12-bit sensor data stored right-aligned in 16-bit words, the ``--bit-depth`` flag). A value
  above that maximum is an error, never silently clipped;
* float TIFFs are taken as they are and must already lie in [0, 1];
* single-channel files are Bayer mosaics and need ``bayer`` (RGGB, BGGR, GRBG or GBRG); they
  are demosaiced on the integer data, then normalised;
* the sRGB transfer function is inverted after normalisation for sRGB-encoded files:
  ``srgb=True``, or by default when the file says so or is 8-bit (:func:`image_encoding`).

Limits and layout (checked from the header, before anything is decoded)
------------------------------------------------------------------------
A file whose header declares more than ``max_pixels`` pixels (:data:`MAX_PIXELS`, 100
megapixels, by default; ``--max-pixels``) is refused, and so is one whose image data
(PNG chunks, JPEG scans, TIFF strips) would take far more bytes than its pixels: neither is
ever allocated or read. Only the bytes up to a PNG's ``IEND`` or a JPEG's ``EOI`` are
memory-mapped and decoded; bytes after the end marker are valid and never read, a missing
end marker is "corrupt or truncated" (:mod:`seacolour.survey.headers`). PNG grey+alpha is
refused like grey (without a Bayer pattern) and never taken as RGB. EXIF Orientation is not
applied: pixels are read as stored, as SfM tools read them (a warning says so).

Range maps are returned as ``float32`` arrays of shape ``(H, W)`` in metres (or model units):
the Euclidean distance from the camera centre to the surface point each pixel sees. Zero, NaN
and inf mean "unknown" in files and are returned as NaN; negative ranges are an error.

All writers are atomic: the data go to a temporary file in the destination folder, which is
then renamed over the destination, so an interrupted write never leaves a partial file. The
temporaries are named ``.seacolour-tmp-*`` (:data:`TEMP_PREFIX`), so that a resumed job
removes only its own; a write that fails (disk full, no permission) raises
:class:`WriteError` naming the destination.
"""

from __future__ import annotations

import errno
import logging
import math
import mmap
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from seacolour.errors import SeacolourError
from seacolour.survey.encoding import (
    ImageMetadata,
    copy_metadata_jpeg,
    detect_encoding,
    png_with_metadata,
    read_metadata,
)
from seacolour.survey.errors import SurveyError, UnreadableFileError, WriteError
from seacolour.survey.headers import HeaderError, jpeg_layout, npy_layout, png_layout

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".jpeg")
RANGE_SUFFIXES = (".tif", ".tiff", ".npy", ".exr")
IMAGE_FORMATS = {"png16": (".png",), "tif16": (".tif", ".tiff"), "jpg8": (".jpg", ".jpeg")}
BAYER_PATTERNS = ("RGGB", "BGGR", "GRBG", "GBRG")
ENCODINGS = ("linear", "srgb")

log = logging.getLogger(__name__)


#: Default limit on the pixels (width x height) an image or range-map file may declare,
#: checked from its header before anything is decoded (``--max-pixels``): 100 megapixels
#: already take 1.2 GB as float32 RGB.
MAX_PIXELS = 100_000_000

# A file's image data (PNG chunks, JPEG segments and scans, TIFF strips) may take at most
# this much beyond twice their decoded size: more is no image data. Refused, never read.
_DATA_SLACK = 64 << 20


@dataclass(frozen=True)
class ImageOptions:
    """How to turn stored pixel values into linear intensities in [0, 1].

    Parameters
    ----------
    bit_depth : int or None
        Significant bits of 16-bit data (9..16); ``None`` means the container's own depth.
    bayer : str or None
        Bayer pattern of single-channel raw images: one of RGGB, BGGR, GRBG, GBRG.
    srgb : bool or None
        True: the files are sRGB-encoded, linearise them on read; False: they hold linear
        values. None (default): detected per file (:func:`image_encoding`).
    max_pixels : int or float
        Most pixels (width x height) an image file may declare, :data:`MAX_PIXELS` by
        default; a file declaring more is refused from its header, before decoding.
    """

    bit_depth: int | None = None
    bayer: str | None = None
    srgb: bool | None = None
    # A limit, not a parameter of the result: kept out of repr(), which job fingerprints
    # use, so resuming a job with another --max-pixels is still the same job.
    max_pixels: float = field(default=MAX_PIXELS, repr=False)

    def __post_init__(self) -> None:
        if self.bit_depth is not None and not 8 <= int(self.bit_depth) <= 16:
            raise SeacolourError(f"bit_depth must be between 8 and 16, got {self.bit_depth!r}")
        if self.bayer is not None and self.bayer.upper() not in BAYER_PATTERNS:
            raise SeacolourError(
                f"bayer must be one of {', '.join(BAYER_PATTERNS)}, got {self.bayer!r}"
            )
        _check_limit(self.max_pixels)


def _check_limit(max_pixels: object) -> float:
    if isinstance(max_pixels, bool) or not isinstance(max_pixels, (int, float)) \
            or not math.isfinite(max_pixels) or max_pixels < 1:
        raise SeacolourError(f"max_pixels must be a number >= 1, got {max_pixels!r}")
    return float(max_pixels)


def pixel_count(value: float) -> str:
    """``1.6e9``, ``1e8``: a pixel count as the message and the flag write it.

    >>> pixel_count(1.6e9), pixel_count(1e8), pixel_count(640)
    ('1.6e9', '1e8', '640')
    """
    mantissa, _, exponent = f"{value:.3g}".partition("e")
    return f"{mantissa}e{int(exponent)}" if exponent else mantissa


def check_declared_pixels(path: str | os.PathLike, width: int, height: int,
                          max_pixels: float = MAX_PIXELS, depth: int = 1) -> None:
    """Refuse a file whose header declares more than ``max_pixels`` pixels.

    Raises
    ------
    SurveyError
        ``PATH: declares WxH pixels (N), more than --max-pixels M``.
    """
    pixels = width * height * depth
    if pixels > max_pixels:
        size = f"{width}x{height}" + (f"x{depth}" if depth > 1 else "")
        raise SurveyError(f"{path}: declares {size} pixels ({pixel_count(pixels)}), more than "
                          f"--max-pixels {pixel_count(max_pixels)}")


def _cv2():
    import cv2  # imported lazily: keeps `seacolour --help` fast

    return cv2


def _decode(path: Path, max_pixels: float = MAX_PIXELS) -> np.ndarray:
    """Decode an image file to its stored array (RGB order for colour data).

    The header is checked first (declared size against ``max_pixels``, the end marker's
    place); only the bytes up to the end marker are mapped and decoded, so neither a huge
    declared size nor a huge file costs memory. PNG grey+alpha comes back as 2 channels.
    """
    suffix = path.suffix.lower()
    if suffix not in IMAGE_SUFFIXES:
        raise SurveyError(f"{path}: unsupported image format {suffix!r} "
                          f"(supported: {', '.join(IMAGE_SUFFIXES)})")
    kind = "PNG" if suffix == ".png" else "TIFF" if suffix in (".tif", ".tiff") else "JPEG"
    try:
        f = open(path, "rb")  # noqa: SIM115 - closed below, after the mapped decode
    except OSError as exc:
        raise UnreadableFileError(f"{path}: cannot read file ({exc.strerror or exc})") from None
    with f:
        size = os.fstat(f.fileno()).st_size
        if size == 0:
            raise UnreadableFileError(f"{path}: file is empty")
        if kind == "TIFF":
            return _decode_tiff(path, max_pixels)
        layout_of = png_layout if kind == "PNG" else jpeg_layout
        try:
            declared = layout_of(f, size, to_end=False)
            check_declared_pixels(path, declared.width, declared.height, max_pixels)
            layout = layout_of(f, size)
        except (HeaderError, OSError):
            raise UnreadableFileError(f"{path}: corrupt or truncated {kind}") from None
        if layout.end > 2 * layout.raw_bytes + _DATA_SLACK:
            raise UnreadableFileError(f"{path}: corrupt {kind}: {layout.end} bytes of data "
                                      f"for {layout.width}x{layout.height} pixels")
        arr = _decode_mapped(path, f, layout.end, kind)
    if arr.shape[:2] != (layout.height, layout.width):
        raise UnreadableFileError(f"{path}: corrupt or unreadable {kind} file")
    if layout.grey and arr.ndim == 3 and arr.shape[2] == 4:
        # OpenCV expands grey+alpha (and grey with a transparent colour) to BGRA: keep
        # what is stored, grey (+ alpha), so that it is never taken for RGB
        arr = arr[..., [0, 3]] if layout.channels == 2 else arr[..., 0]
    elif arr.ndim == 3 and arr.shape[2] in (3, 4):
        arr = arr[..., 2::-1] if arr.shape[2] == 3 else arr[..., [2, 1, 0, 3]]
    return arr


def _decode_mapped(path: Path, f, length: int, kind: str) -> np.ndarray:
    """Decode the first ``length`` bytes of an open PNG or JPEG file, memory-mapped."""
    cv2 = _cv2()
    try:
        source = mmap.mmap(f.fileno(), length, access=mmap.ACCESS_READ)
    except (OSError, ValueError):
        # Not mappable (some network and FUSE file systems): read the same bytes, which
        # the caller has bounded by the declared pixels.
        try:
            f.seek(0)
            source = f.read(length)
        except OSError as exc:
            raise UnreadableFileError(f"{path}: cannot read file ({exc.strerror or exc})"
                                      ) from None
    try:
        buffer = np.frombuffer(source, np.uint8)
        try:
            arr = cv2.imdecode(buffer, cv2.IMREAD_UNCHANGED)
        finally:
            del buffer  # a map cannot close while an array still points into it
    finally:
        if isinstance(source, mmap.mmap):
            source.close()
    if arr is None:
        raise UnreadableFileError(f"{path}: corrupt or unreadable {kind} file")
    return arr


def _decode_tiff(path: Path, max_pixels: float = MAX_PIXELS) -> np.ndarray:
    import tifffile

    try:
        with tifffile.TiffFile(path) as tif:
            page = tif.pages[0]
            width, height = int(page.imagewidth), int(page.imagelength)
            check_declared_pixels(path, width, height, max_pixels, int(page.imagedepth or 1))
            samples = int(page.samplesperpixel)
            if samples > 4:
                raise SurveyError(f"{path}: unsupported channel count ({samples} samples "
                                  "per pixel); expected RGB, RGBA or one channel")
            # Strip/tile byte counts point anywhere in the file: more than the pixels can
            # take is no image data, and would be read into memory whole.
            stored = sum(int(n) for n in page.databytecounts)
            if stored > 2 * int(page.nbytes) + _DATA_SLACK:
                raise UnreadableFileError(f"{path}: corrupt TIFF: {stored} bytes of strips "
                                          f"for {width}x{height} pixels")
            arr = np.asarray(page.asarray())
            separate = page.planarconfig == tifffile.PLANARCONFIG.SEPARATE
    except SurveyError:
        raise
    except Exception as exc:  # tifffile raises many types for broken files
        raise UnreadableFileError(f"{path}: corrupt or unreadable TIFF ({exc})") from None
    # Planar ("separate") colour TIFFs store one plane per channel: samples come first.
    if separate and arr.ndim == 3 and arr.shape[0] in (3, 4):
        arr = np.moveaxis(arr, 0, -1)
    return arr


def read_tiff(path: str | os.PathLike, max_pixels: float = MAX_PIXELS) -> np.ndarray:
    """The first page of a TIFF as stored (any dtype and channels), its header checked first.

    For TIFF data that are neither images nor range maps (e.g. a simulator's albedo truth):
    the same size limit and error messages as :func:`read_image`.

    Raises
    ------
    SurveyError
        For a missing, corrupt or truncated file, or one declaring more than ``max_pixels``.
    """
    path = Path(path)
    max_pixels = _check_limit(max_pixels)
    if not path.is_file():
        raise UnreadableFileError(f"{path}: no such file")
    return _decode_tiff(path, max_pixels)


def read_image(path: str | os.PathLike, options: ImageOptions | None = None) -> np.ndarray:
    """Read a survey image as linear RGB ``float32`` in [0, 1].

    Pixels are read as stored: an EXIF Orientation tag is not applied (SfM tools such as
    COLMAP ignore it too, so poses, range maps and images agree); a logged warning says so,
    once per folder.

    Parameters
    ----------
    path : path-like
        A ``.png``, ``.tif``/``.tiff`` or ``.jpg``/``.jpeg`` file.
    options : ImageOptions, optional
        Bit depth, Bayer pattern, transfer function and pixel limit (see the module
        docstring).

    Returns
    -------
    numpy.ndarray
        ``(H, W, 3)`` ``float32`` array in [0, 1].

    Raises
    ------
    SurveyError
        For an unreadable file, one whose header declares more than ``options.max_pixels``
        pixels, an unsupported dtype or channel count (grey and grey+alpha without a Bayer
        pattern), or values that do not fit the given bit depth; the message names the file.
    """
    path = Path(path)
    options = options or ImageOptions()
    arr = _decode(path, options.max_pixels)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[..., 0]
    if arr.ndim == 3 and arr.shape[2] == 2:
        raise SurveyError(f"{path}: unsupported channel count (array shape "
                          f"{'x'.join(map(str, arr.shape))}): grey+alpha, refused like a "
                          "grey image; expected RGB, RGBA or a single-channel Bayer mosaic")
    if arr.ndim == 2:
        if options.bayer is None:
            raise SurveyError(f"{path}: single-channel image; pass its Bayer pattern "
                              f"(--bayer {'|'.join(BAYER_PATTERNS)}) to demosaic it")
        arr = _demosaic(path, arr, options.bayer.upper())
    elif arr.ndim != 3 or arr.shape[2] not in (3, 4):
        shape = "x".join(map(str, arr.shape))
        raise SurveyError(f"{path}: unsupported channel count (array shape {shape}); "
                          "expected RGB, RGBA or a single-channel Bayer mosaic")
    elif options.bayer is not None:
        raise SurveyError(f"{path}: --bayer given but the image already has colour channels")
    rgb = arr[..., :3]
    out = _normalise(path, rgb, options.bit_depth)
    meta = _metadata(path)
    _warn_orientation(path, meta)
    srgb = options.srgb
    if srgb is None:
        srgb = _encoding(meta, rgb.dtype) == "srgb"
    if srgb:
        out = srgb_to_linear(out)
    return out


def _metadata(path: Path):
    """The file's metadata (:func:`seacolour.survey.encoding.read_metadata`) or None."""
    try:
        return read_metadata(path)
    except (OSError, ValueError):
        return None


def _encoding(meta, dtype: np.dtype) -> str:
    return detect_encoding(meta, 8 if np.dtype(dtype) == np.uint8 else 16)[0]


# Folders already warned about EXIF orientation: one warning per survey, not per image.
_ORIENTATION_WARNED: set[str] = set()


def _warn_orientation(path: Path, meta) -> None:
    orientation = getattr(meta, "orientation", None)
    if orientation in (None, 1):
        return
    folder = str(path.parent.absolute())
    if folder in _ORIENTATION_WARNED:
        return
    _ORIENTATION_WARNED.add(folder)
    log.warning("%s: EXIF orientation %d is ignored: images are read as stored, as SfM tools "
                "(COLMAP) read them (one warning for %s)", path, orientation, path.parent)


def image_encoding(path: str | os.PathLike, dtype: np.dtype | None = None) -> str:
    """``"srgb"`` or ``"linear"``: how an image file's values are encoded.

    From the file's own metadata where it says (ICC profile, EXIF colour space, PNG
    ``sRGB``/``gAMA`` chunks; :func:`seacolour.survey.encoding.detect_encoding`), otherwise
    by its bit depth: 8-bit files are sRGB (what cameras and every viewer assume), 16-bit
    and float files linear (what raw converters and our simulator write).
    """
    path = Path(path)
    if dtype is None:
        dtype = _decode(path).dtype
    return _encoding(_metadata(path), dtype)


def _demosaic(path: Path, raw: np.ndarray, pattern: str) -> np.ndarray:
    if raw.dtype not in (np.uint8, np.uint16):
        raise SurveyError(f"{path}: Bayer mosaic must be 8- or 16-bit integers, got {raw.dtype}")
    cv2 = _cv2()
    code = getattr(cv2, f"COLOR_Bayer{pattern}2RGB")
    return cv2.cvtColor(np.ascontiguousarray(raw), code)


def _normalise(path: Path, arr: np.ndarray, bit_depth: int | None) -> np.ndarray:
    if arr.dtype == np.uint8:
        if bit_depth not in (None, 8):
            raise SurveyError(f"{path}: 8-bit image but --bit-depth {bit_depth} was given")
        return arr.astype(np.float32) / np.float32(255.0)
    if arr.dtype == np.uint16:
        depth = 16 if bit_depth is None else bit_depth
        top = (1 << depth) - 1
        if depth < 16:
            peak = int(arr.max())
            if peak > top:
                raise SurveyError(f"{path}: value {peak} does not fit --bit-depth {depth} "
                                  f"(max {top}); wrong bit depth?")
        return arr.astype(np.float32) / np.float32(top)
    if arr.dtype in (np.float32, np.float64, np.float16):
        out = arr.astype(np.float32)
        if not np.isfinite(out).all() or out.min() < 0.0 or out.max() > 1.0:
            raise SurveyError(f"{path}: float image values must be finite and in [0, 1]")
        return out
    raise SurveyError(f"{path}: unsupported image dtype {arr.dtype} "
                      "(expected 8- or 16-bit integers or float in [0, 1])")


def image_size(path: str | os.PathLike) -> tuple[int, int] | None:
    """``(width, height)`` of an image from its header; None if it cannot be told cheaply."""
    path = Path(path)
    suffix = path.suffix.lower()
    try:
        if suffix in (".png", ".jpg", ".jpeg"):
            with open(path, "rb") as f:
                layout = (png_layout if suffix == ".png" else jpeg_layout)(
                    f, os.fstat(f.fileno()).st_size, to_end=False)
            return layout.width, layout.height
        if suffix in (".tif", ".tiff"):
            import tifffile

            with tifffile.TiffFile(path) as tif:
                page = tif.pages[0]
                return int(page.imagewidth), int(page.imagelength)
    except Exception:  # unreadable here: the image reader will report it properly
        return None
    return None


def range_size(path: str | os.PathLike) -> tuple[int, int] | None:
    """``(width, height)`` of a range map from its header; None if it cannot be told cheaply."""
    path = Path(path)
    suffix = path.suffix.lower()
    try:
        if suffix in (".tif", ".tiff"):
            return image_size(path)
        if suffix == ".npy":
            with open(path, "rb") as f:
                shape, _ = npy_layout(f)
            return (shape[1], shape[0]) if len(shape) >= 2 else None
        if suffix == ".exr":
            width, height, _ = _exr_header(path)
            return width, height
    except Exception:  # unreadable here: read_range will report it properly
        return None
    return None


def linear_to_srgb(values: np.ndarray) -> np.ndarray:
    """Apply the sRGB transfer function (IEC 61966-2-1) to linear values in [0, 1]."""
    v = np.clip(np.asarray(values, dtype=np.float32), 0.0, 1.0)
    low = v * np.float32(12.92)
    high = np.float32(1.055) * v ** np.float32(1 / 2.4) - np.float32(0.055)
    return np.where(v <= 0.0031308, low, high).astype(np.float32)


def srgb_to_linear(values: np.ndarray) -> np.ndarray:
    """Invert the sRGB transfer function (IEC 61966-2-1) on values in [0, 1]."""
    v = np.asarray(values, dtype=np.float32)
    low = v / np.float32(12.92)
    high = ((v + np.float32(0.055)) / np.float32(1.055)) ** np.float32(2.4)
    return np.where(v <= 0.04045, low, high).astype(np.float32)


def read_range(path: str | os.PathLike, max_pixels: float = MAX_PIXELS) -> np.ndarray:
    """Read a range map as ``float32`` metres, unknown pixels as NaN.

    Parameters
    ----------
    path : path-like
        A ``.tif``/``.tiff``, ``.npy`` or ``.exr`` file holding one float channel.
    max_pixels : int or float
        Most pixels the file may declare (:data:`MAX_PIXELS`; the images' ``--max-pixels``
        where read with an image); checked from the header, before reading the data.

    Returns
    -------
    numpy.ndarray
        ``(H, W)`` ``float32``; 0, NaN and inf in the file become NaN.

    Raises
    ------
    SurveyError
        For an unreadable file, one declaring more than ``max_pixels`` pixels, a non-float
        dtype, more than one channel, or negative ranges.
    """
    path = Path(path)
    max_pixels = _check_limit(max_pixels)
    suffix = path.suffix.lower()
    if suffix not in RANGE_SUFFIXES:
        raise SurveyError(f"{path}: unsupported range-map format {suffix!r} "
                          f"(supported: {', '.join(RANGE_SUFFIXES)})")
    if not path.is_file():
        raise SurveyError(f"{path}: no such file")
    if suffix in (".tif", ".tiff"):
        arr = _decode_tiff(path, max_pixels)
    elif suffix == ".npy":
        arr = _read_npy(path, max_pixels)
    else:
        arr = _read_exr(path, max_pixels)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[..., 0]
    if arr.ndim != 2:
        shape = "x".join(map(str, arr.shape))
        raise SurveyError(f"{path}: range map must have one channel, got array shape {shape}")
    if arr.dtype.kind != "f":
        raise SurveyError(f"{path}: range map must hold float metres, got dtype {arr.dtype}")
    out = arr.astype(np.float32)
    with np.errstate(invalid="ignore"):
        if (out < 0).any():
            raise SurveyError(f"{path}: range map has negative values")
        out[~np.isfinite(out) | (out == 0)] = np.nan
    return out


def _read_npy(path: Path, max_pixels: float) -> np.ndarray:
    """A ``.npy`` range map, its header checked before the data are allocated and read."""
    try:
        with open(path, "rb") as f:
            shape, dtype = npy_layout(f)
            if len(shape) >= 2:
                check_declared_pixels(path, shape[1], shape[0], max_pixels)
            if not (len(shape) == 2 or len(shape) == 3 and shape[2] == 1):
                raise SurveyError(f"{path}: range map must have one channel, got array shape "
                                  f"{'x'.join(map(str, shape))}")
            if dtype.kind != "f":
                raise SurveyError(f"{path}: range map must hold float metres, got dtype "
                                  f"{dtype}")
            f.seek(0)
            # Reads exactly the declared bytes from the file (no whole-file read).
            return np.lib.format.read_array(f, allow_pickle=False)
    except SurveyError:
        raise
    except OSError as exc:
        raise UnreadableFileError(f"{path}: cannot read file ({exc.strerror or exc})") from None
    except (HeaderError, Exception) as exc:  # ValueError, EOFError from damaged data
        raise UnreadableFileError(f"{path}: corrupt or unreadable .npy file ({exc})") from None


def _exr_header(path: Path) -> tuple[int, int, list[str]]:
    """``(width, height, channel names)`` of a single-part EXR, from its header alone."""
    import OpenEXR

    try:
        with OpenEXR.File(str(path), header_only=True) as exr:
            parts = [(p.header["dataWindow"], [c.name for c in p.header["channels"]])
                     for p in exr.parts]
    except Exception as exc:
        raise UnreadableFileError(f"{path}: corrupt or unreadable EXR file ({exc})") from None
    if len(parts) != 1:
        raise SurveyError(f"{path}: EXR has {len(parts)} parts; expected one")
    (low, high), names = parts[0]
    return int(high[0]) - int(low[0]) + 1, int(high[1]) - int(low[1]) + 1, names


# Channels an EXR range map may have (RGBA and a depth, say): the reader decodes them all.
_EXR_MAX_CHANNELS = 8


def _read_exr(path: Path, max_pixels: float = MAX_PIXELS) -> np.ndarray:
    import OpenEXR

    width, height, names = _exr_header(path)
    check_declared_pixels(path, width, height, max_pixels)
    if len(names) > _EXR_MAX_CHANNELS:
        raise SurveyError(f"{path}: EXR has {len(names)} channels; expected one, or one "
                          "named Z, R or Y")
    try:
        with OpenEXR.File(str(path)) as exr:
            channels = exr.channels()
            names = list(channels)
            for preferred in ("Z", "R", "Y", "depth"):
                if preferred in channels:
                    return np.asarray(channels[preferred].pixels)
            if len(names) == 1:
                return np.asarray(channels[names[0]].pixels)
    except Exception as exc:
        raise UnreadableFileError(f"{path}: corrupt or unreadable EXR file ({exc})") from None
    raise SurveyError(f"{path}: EXR has channels {names}; expected one, or one named Z, R or Y")


#: Prefix of the temporary files the writers make (and only they): resuming a job removes
#: the ones an interrupted write left, and never a user's own ``.notes.tmp.txt``.
TEMP_PREFIX = ".seacolour-tmp-"


def _atomic_write(path: Path, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then rename it to ``path``.

    The temporary is ``.seacolour-tmp-<stem>.<random><suffix>`` (:data:`TEMP_PREFIX`; the
    suffix kept, writers pick the format by it). A failing write leaves neither it nor a
    partial ``path``; an ``OSError`` is raised again as :class:`WriteError` naming ``path``
    ("No space left on device" alone does not say where).
    """
    # the folders made here (missing parents): removed again if the write fails, so that a
    # failed write leaves nothing
    created = missing_folders(path.parent)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        blocker = next((p for p in (path.parent, *path.parent.parents)
                        if p.exists() and not p.is_dir()), path.parent)
        raise WriteError(errno.ENOTDIR, f"{blocker}: exists and is not a folder") from None
    except OSError as exc:
        raise WriteError(exc.errno, f"{path.parent}: cannot create folder "
                                    f"({exc.strerror or exc})") from None
    if path.exists() and not path.is_symlink() and not path.is_file():
        # a folder, a device (/dev/full), a FIFO: the rename would replace it by a file
        raise WriteError(errno.EEXIST, f"{path}: exists and is not a regular file; refusing "
                                       "to replace it")
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f"{TEMP_PREFIX}{path.stem}.",
                                        suffix=path.suffix, dir=path.parent)
    except OSError as exc:
        remove_empty_folders(created)
        raise WriteError(exc.errno, f"{path}: cannot write ({exc.strerror or exc})") from None
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)  # mkstemp makes it 0600; outputs are meant to be shared
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        remove_empty_folders(created)
        if isinstance(exc, WriteError):
            raise
        raise WriteError(exc.errno, f"{path}: cannot write ({exc.strerror or exc})") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        remove_empty_folders(created)
        raise
    return path


def missing_folders(folder: Path) -> list[Path]:
    """``folder`` and its parents that do not exist yet, deepest first (what a
    ``mkdir(parents=True)`` of it makes)."""
    out = []
    for candidate in (folder, *folder.parents):
        if candidate.exists():
            break
        out.append(candidate)
    return out


def remove_empty_folders(folders: list[Path]) -> None:
    """Remove the folders (deepest first, as :func:`missing_folders` lists them) that are
    still empty; stop at the first that is not."""
    for folder in folders:
        try:
            folder.rmdir()
        except OSError:
            break


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file, then rename)."""
    return _atomic_write(Path(path), lambda tmp: tmp.write_bytes(data))


def write_image(path: str | os.PathLike, rgb: np.ndarray, fmt: str = "png16", *,
                encoding: str = "linear", metadata: object | None = None) -> Path:
    """Write a linear RGB image in [0, 1] atomically, in the given encoding.

    Parameters
    ----------
    path : path-like
        Destination; its suffix must match ``fmt`` (``.png``, ``.tif`` or ``.jpg``).
    rgb : numpy.ndarray
        ``(H, W, 3)`` float array; values are clipped to [0, 1], NaN is written as 0.
    fmt : {"png16", "tif16", "jpg8"}
        16-bit PNG, 16-bit TIFF (deflate) or an 8-bit JPEG (quality 95).
    encoding : {"linear", "srgb"}
        How the stored values encode the linear ``rgb``: as they are, or through the sRGB
        transfer function (what 8-bit files and every viewer expect).
    metadata : ImageMetadata or path-like, optional
        A source image whose EXIF, XMP and ICC profile go into the output (JPEG and PNG;
        :func:`seacolour.survey.encoding.copy_metadata_jpeg`): camera, lens, GPS, time
        stamps and orientation survive, so a corrected set drops into photogrammetry tools
        unchanged. A PNG output is marked ``gAMA`` 1.0 when linear.

    Returns
    -------
    pathlib.Path
        The written path.
    """
    path = Path(path)
    if fmt not in IMAGE_FORMATS:
        raise SeacolourError(f"fmt must be one of {', '.join(IMAGE_FORMATS)}, got {fmt!r}")
    if path.suffix.lower() not in IMAGE_FORMATS[fmt]:
        raise SeacolourError(f"path suffix {path.suffix!r} does not match fmt {fmt!r}")
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise SeacolourError(f"rgb must have shape (H, W, 3), got {rgb.shape}")
    if encoding not in ENCODINGS:
        raise SeacolourError(f"encoding must be one of {', '.join(ENCODINGS)}, got {encoding!r}")
    clean = np.clip(np.nan_to_num(rgb.astype(np.float32), nan=0.0), 0.0, 1.0)
    if encoding == "srgb":
        clean = linear_to_srgb(clean)
    meta = None
    if metadata is not None:
        meta = metadata if isinstance(metadata, ImageMetadata) else read_metadata(metadata)
    if fmt == "tif16":
        import tifffile

        data16 = np.round(clean * 65535.0).astype(np.uint16)
        return _atomic_write(path, lambda tmp: tifffile.imwrite(
            tmp, data16, photometric="rgb", compression="zlib", predictor=True))
    cv2 = _cv2()
    if fmt == "png16":
        bgr = np.round(clean[..., ::-1] * 65535.0).astype(np.uint16)
        # Huffman-only deflate after the SUB filter: on noisy 16-bit data it is about twice
        # as fast as zlib level 1 with adaptive filters, and the files come out no larger.
        ok, buf = cv2.imencode(".png", bgr, [
            cv2.IMWRITE_PNG_COMPRESSION, 1,
            cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
            cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB])
    else:
        bgr = np.round(clean[..., ::-1] * 255.0).astype(np.uint8)
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])
    if not ok:
        raise SeacolourError(f"{path}: could not encode image as {fmt}")
    data = buf.tobytes()
    if meta is not None:
        if fmt == "jpg8":
            # The source's ICC profile describes sRGB values: only keep it for sRGB output.
            data = copy_metadata_jpeg(meta, data, icc=encoding == "srgb")
        else:
            data = png_with_metadata(data, meta, linear=encoding == "linear")
    return write_bytes_atomic(path, data)


def write_float_tiff(path: str | os.PathLike, array: np.ndarray) -> Path:
    """Write a float32 array (``(H, W)`` or ``(H, W, C)``) as a deflate TIFF, atomically."""
    import tifffile

    data = np.ascontiguousarray(array, dtype=np.float32)
    return _atomic_write(Path(path), lambda tmp: tifffile.imwrite(
        tmp, data, compression="zlib", predictor=True,
        photometric="rgb" if data.ndim == 3 and data.shape[2] == 3 else "minisblack"))


def write_range(path: str | os.PathLike, ranges: np.ndarray) -> Path:
    """Write a range map (float metres, NaN = unknown) atomically.

    The suffix picks the format: ``.tif``/``.tiff`` (deflate, float predictor), ``.npy`` or
    ``.exr`` (single channel ``Z``). Unknown pixels are stored as NaN.
    """
    path = Path(path)
    ranges = np.asarray(ranges, dtype=np.float32)
    if ranges.ndim != 2:
        raise SeacolourError(f"ranges must be a 2-D array, got shape {ranges.shape}")
    suffix = path.suffix.lower()
    if suffix in (".tif", ".tiff"):
        return write_float_tiff(path, ranges)
    if suffix == ".npy":
        return _atomic_write(path, lambda tmp: np.save(tmp, ranges))
    if suffix == ".exr":
        import OpenEXR

        def _write_exr(tmp: Path) -> None:
            header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
            with OpenEXR.File(header, {"Z": np.ascontiguousarray(ranges)}) as exr:
                exr.write(str(tmp))

        return _atomic_write(path, _write_exr)
    raise SeacolourError(f"unsupported range-map suffix {path.suffix!r} "
                         f"(supported: {', '.join(RANGE_SUFFIXES)})")
