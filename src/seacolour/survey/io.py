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

Range maps are returned as ``float32`` arrays of shape ``(H, W)`` in metres (or model units):
the Euclidean distance from the camera centre to the surface point each pixel sees. Zero, NaN
and inf mean "unknown" in files and are returned as NaN; negative ranges are an error.

All writers are atomic: the data go to a temporary file in the destination folder, which is
then renamed over the destination, so an interrupted write never leaves a partial file.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".jpeg")
RANGE_SUFFIXES = (".tif", ".tiff", ".npy", ".exr")
IMAGE_FORMATS = {"png16": (".png",), "tif16": (".tif", ".tiff"), "jpg8": (".jpg", ".jpeg")}
BAYER_PATTERNS = ("RGGB", "BGGR", "GRBG", "GBRG")
ENCODINGS = ("linear", "srgb")


class SurveyError(ValueError):
    """A survey file or folder that breaks the contract; the message names the path."""


class UnreadableFileError(SurveyError):
    """A file that cannot be decoded at all: corrupt, truncated, empty or unreadable.

    Survey-wide passes may skip such an image (with a warning) where a file that decodes
    but breaks the contract (wrong size, dtype, channels) is always an error.
    """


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
    """

    bit_depth: int | None = None
    bayer: str | None = None
    srgb: bool | None = None

    def __post_init__(self) -> None:
        if self.bit_depth is not None and not 8 <= int(self.bit_depth) <= 16:
            raise ValueError(f"bit_depth must be between 8 and 16, got {self.bit_depth!r}")
        if self.bayer is not None and self.bayer.upper() not in BAYER_PATTERNS:
            raise ValueError(
                f"bayer must be one of {', '.join(BAYER_PATTERNS)}, got {self.bayer!r}"
            )


def _cv2():
    import cv2  # imported lazily: keeps `seacolour --help` fast

    return cv2


def _decode(path: Path) -> np.ndarray:
    """Decode an image file to its stored array (RGB order for colour data)."""
    suffix = path.suffix.lower()
    if suffix not in IMAGE_SUFFIXES:
        raise SurveyError(f"{path}: unsupported image format {suffix!r} "
                          f"(supported: {', '.join(IMAGE_SUFFIXES)})")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise UnreadableFileError(f"{path}: cannot read file ({exc.strerror or exc})") from None
    if not data:
        raise UnreadableFileError(f"{path}: file is empty")
    if suffix in (".tif", ".tiff"):
        return _decode_tiff(path)
    if suffix == ".png" and not _png_complete(data):
        raise UnreadableFileError(f"{path}: corrupt or truncated PNG")
    if suffix in (".jpg", ".jpeg") and not data.rstrip(b"\0").endswith(b"\xff\xd9"):
        raise UnreadableFileError(f"{path}: corrupt or truncated JPEG")
    cv2 = _cv2()
    arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if arr is None:
        raise UnreadableFileError(f"{path}: corrupt or unreadable {suffix[1:].upper()} file")
    if arr.ndim == 3 and arr.shape[2] in (3, 4):
        arr = arr[..., 2::-1] if arr.shape[2] == 3 else arr[..., [2, 1, 0, 3]]
    return arr


def _png_complete(data: bytes) -> bool:
    # libpng would print to stderr and OpenCV may return a partly decoded image: check the
    # signature and that the stream ends with an IEND chunk instead.
    return data[:8] == b"\x89PNG\r\n\x1a\n" and data[-12:-4] == b"\0\0\0\0IEND"


def _decode_tiff(path: Path) -> np.ndarray:
    import tifffile

    try:
        with tifffile.TiffFile(path) as tif:
            page = tif.pages[0]
            arr = np.asarray(page.asarray())
            separate = page.planarconfig == tifffile.PLANARCONFIG.SEPARATE
    except Exception as exc:  # tifffile raises many types for broken files
        raise UnreadableFileError(f"{path}: corrupt or unreadable TIFF ({exc})") from None
    # Planar ("separate") colour TIFFs store one plane per channel: samples come first.
    if separate and arr.ndim == 3 and arr.shape[0] in (3, 4):
        arr = np.moveaxis(arr, 0, -1)
    return arr


def read_image(path: str | os.PathLike, options: ImageOptions | None = None) -> np.ndarray:
    """Read a survey image as linear RGB ``float32`` in [0, 1].

    Parameters
    ----------
    path : path-like
        A ``.png``, ``.tif``/``.tiff`` or ``.jpg``/``.jpeg`` file.
    options : ImageOptions, optional
        Bit depth, Bayer pattern and transfer function (see the module docstring).

    Returns
    -------
    numpy.ndarray
        ``(H, W, 3)`` ``float32`` array in [0, 1].

    Raises
    ------
    SurveyError
        For an unreadable file, an unsupported dtype or channel count, or values that do not
        fit the given bit depth; the message names the file.
    """
    path = Path(path)
    options = options or ImageOptions()
    arr = _decode(path)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[..., 0]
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
    srgb = options.srgb
    if srgb is None:
        srgb = image_encoding(path, rgb.dtype) == "srgb"
    if srgb:
        out = srgb_to_linear(out)
    return out


def image_encoding(path: str | os.PathLike, dtype: np.dtype | None = None) -> str:
    """``"srgb"`` or ``"linear"``: how an image file's values are encoded.

    From the file's own metadata where it says (ICC profile, EXIF colour space, PNG
    ``sRGB``/``gAMA`` chunks; :func:`seacolour.survey.encoding.detect_encoding`), otherwise
    by its bit depth: 8-bit files are sRGB (what cameras and every viewer assume), 16-bit
    and float files linear (what raw converters and our simulator write).
    """
    from seacolour.survey.encoding import detect_encoding, read_metadata

    path = Path(path)
    if dtype is None:
        dtype = _decode(path).dtype
    try:
        meta = read_metadata(path)
    except (OSError, ValueError):
        meta = None
    return detect_encoding(meta, 8 if np.dtype(dtype) == np.uint8 else 16)[0]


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
        if suffix == ".png":
            with open(path, "rb") as f:
                head = f.read(24)
            if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
                return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
        elif suffix in (".tif", ".tiff"):
            import tifffile

            with tifffile.TiffFile(path) as tif:
                page = tif.pages[0]
                return int(page.imagewidth), int(page.imagelength)
        elif suffix in (".jpg", ".jpeg"):
            return _jpeg_size(path.read_bytes())
    except Exception:  # unreadable here: the image reader will report it properly
        return None
    return None


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    i = 2
    while i + 9 < len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        length = int.from_bytes(data[i + 2:i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            return int.from_bytes(data[i + 7:i + 9], "big"), int.from_bytes(data[i + 5:i + 7],
                                                                             "big")
        i += 2 + length
    return None


def range_size(path: str | os.PathLike) -> tuple[int, int] | None:
    """``(width, height)`` of a range map from its header; None if it cannot be told cheaply."""
    path = Path(path)
    suffix = path.suffix.lower()
    try:
        if suffix in (".tif", ".tiff"):
            return image_size(path)
        if suffix == ".npy":
            shape = np.load(path, mmap_mode="r", allow_pickle=False).shape
            return (int(shape[1]), int(shape[0])) if len(shape) >= 2 else None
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


def read_range(path: str | os.PathLike) -> np.ndarray:
    """Read a range map as ``float32`` metres, unknown pixels as NaN.

    Parameters
    ----------
    path : path-like
        A ``.tif``/``.tiff``, ``.npy`` or ``.exr`` file holding one float channel.

    Returns
    -------
    numpy.ndarray
        ``(H, W)`` ``float32``; 0, NaN and inf in the file become NaN.

    Raises
    ------
    SurveyError
        For an unreadable file, a non-float dtype, more than one channel, or negative ranges.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in RANGE_SUFFIXES:
        raise SurveyError(f"{path}: unsupported range-map format {suffix!r} "
                          f"(supported: {', '.join(RANGE_SUFFIXES)})")
    if not path.is_file():
        raise SurveyError(f"{path}: no such file")
    if suffix in (".tif", ".tiff"):
        arr = _decode_tiff(path)
    elif suffix == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except Exception as exc:  # ValueError, EOFError, UnpicklingError, ...
            raise UnreadableFileError(f"{path}: corrupt or unreadable .npy file ({exc})") from None
    else:
        arr = _read_exr(path)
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


def _read_exr(path: Path) -> np.ndarray:
    import OpenEXR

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


def _atomic_write(path: Path, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then rename it to ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}",
                                    dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)  # mkstemp makes it 0600; outputs are meant to be shared
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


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
        raise ValueError(f"fmt must be one of {', '.join(IMAGE_FORMATS)}, got {fmt!r}")
    if path.suffix.lower() not in IMAGE_FORMATS[fmt]:
        raise ValueError(f"path suffix {path.suffix!r} does not match fmt {fmt!r}")
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb must have shape (H, W, 3), got {rgb.shape}")
    if encoding not in ENCODINGS:
        raise ValueError(f"encoding must be one of {', '.join(ENCODINGS)}, got {encoding!r}")
    clean = np.clip(np.nan_to_num(rgb.astype(np.float32), nan=0.0), 0.0, 1.0)
    if encoding == "srgb":
        clean = linear_to_srgb(clean)
    meta = None
    if metadata is not None:
        from seacolour.survey.encoding import ImageMetadata, read_metadata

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
        raise ValueError(f"{path}: could not encode image as {fmt}")
    data = buf.tobytes()
    if meta is not None:
        from seacolour.survey.encoding import copy_metadata_jpeg, png_with_metadata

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
        raise ValueError(f"ranges must be a 2-D array, got shape {ranges.shape}")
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
    raise ValueError(f"unsupported range-map suffix {path.suffix!r} "
                     f"(supported: {', '.join(RANGE_SUFFIXES)})")
