"""Image metadata: EXIF, XMP and ICC segments, the transfer function, exposure.

Reading
-------
:func:`read_metadata` reads only the headers of an image: JPEG segments up to the first SOS
(start of scan), PNG chunks up to the first ``IDAT``, and the first IFD of a TIFF with its
Exif and GPS sub-IFDs. It parses the EXIF (TIFF) structure itself, in both byte orders, and
never reads pixel data. Broken metadata never raises: a truncated segment, an offset past the
end, a loop between IFDs or a wrong tag type leaves the affected fields ``None`` (the reason is
logged at debug level); only a file that cannot be opened is an error.

Deciding the encoding
---------------------
:func:`detect_encoding` tells whether the stored values are sRGB-encoded or linear. The rules,
first match wins (the strongest statement about the pixels first):

1. an ICC profile whose description contains "sRGB" -> ``srgb``;
2. an ICC profile whose RGB (or grey) tone curve is the identity (gamma 1.0) -> ``linear``;
3. a PNG ``sRGB`` chunk -> ``srgb``;
4. a PNG ``gAMA`` of 1.0 -> ``linear``; a ``gAMA`` near 1/2.2 (0.43..0.48) -> ``srgb``;
5. EXIF ColorSpace 1 (sRGB) -> ``srgb`` (0xFFFF, "uncalibrated", says nothing);
6. otherwise 8-bit data -> ``srgb``, deeper integer or float data -> ``linear``.

PNG chunks rank above the EXIF ColorSpace tag because they are written by whoever wrote the
pixels, while EXIF is the camera's and is often copied through edits unchanged (as
:func:`png_with_metadata` does for linear outputs, which it marks with ``gAMA`` 1.0).

Writing
-------
:func:`copy_metadata_jpeg` and :func:`png_with_metadata` put a source image's EXIF, XMP and ICC
into freshly encoded JPEG or PNG bytes, so camera, lens, GPS, timestamps and orientation
survive the processing.
"""

from __future__ import annotations

import logging
import math
import os
import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import IO, Any, NamedTuple

from seacolour.errors import SeacolourError
from seacolour.survey.errors import SurveyError, UnreadableFileError

logger = logging.getLogger(__name__)

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_EXIF_HEADER = b"Exif\0\0"
_XMP_HEADER = b"http://ns.adobe.com/xap/1.0/\0"
_XMP_EXT_HEADER = b"http://ns.adobe.com/xmp/extension/\0"
_ICC_HEADER = b"ICC_PROFILE\0"
_XMP_PNG_KEYWORD = b"XML:com.adobe.xmp"
_MAX_SEGMENT = 65533  # a JPEG segment's payload: the 16-bit length counts its own 2 bytes
_ICC_CHUNK = _MAX_SEGMENT - len(_ICC_HEADER) - 2  # 65519 profile bytes per APP2
_MAX_BLOB = 16 << 20  # the largest ICC profile, XMP packet or EXIF blob read from a file
_MAX_IFD_ENTRIES = 1024

# EXIF / TIFF tags
_ORIENTATION, _MAKE, _MODEL = 0x0112, 0x010F, 0x0110
_EXIF_IFD, _GPS_IFD, _XMP_TAG, _ICC_TAG = 0x8769, 0x8825, 0x02BC, 0x8773
_EXPOSURE_TIME, _F_NUMBER, _DATETIME_ORIGINAL = 0x829A, 0x829D, 0x9003
_ISO, _SOS, _REI, _ISO_SPEED = 0x8827, 0x8831, 0x8832, 0x8833
_COLOR_SPACE, _LENS_MODEL = 0xA001, 0xA434
# TIFF field type -> bytes per value
_TYPE_SIZES = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 6: 1, 7: 1, 8: 2, 9: 4, 10: 8, 11: 4, 12: 8,
               13: 4, 16: 8, 17: 8, 18: 8}
_TYPE_FORMATS = {1: "B", 3: "H", 4: "I", 6: "b", 8: "h", 9: "i", 11: "f", 12: "d", 13: "I",
                 16: "Q", 17: "q", 18: "Q"}


class _Malformed(ValueError):
    """Broken metadata structure (internal: never escapes this module)."""


@dataclass(frozen=True)
class ImageMetadata:
    """What an image's headers say about it; every field may be missing (``None``).

    Parameters
    ----------
    source : str
        The file the metadata came from (for messages); empty if built by hand.
    format : {"jpeg", "png", "tiff"} or None
        The container, from the file's signature; None if not recognised.
    exif : bytes or None
        The EXIF TIFF structure (byte-order mark first, without JPEG's ``Exif\\0\\0``).
    exif_segments : tuple of bytes
        JPEG only: the raw APP1 EXIF payloads (with ``Exif\\0\\0``), in file order.
    xmp : bytes or None
        The XMP packet (XML).
    xmp_segments : tuple of bytes
        JPEG only: the raw APP1 XMP payloads (standard and extended XMP), in file order.
    icc : bytes or None
        The whole ICC profile (JPEG APP2 chunks joined in sequence order).
    png_srgb : int or None
        PNG ``sRGB`` chunk: the rendering intent (0..3).
    png_gamma : float or None
        PNG ``gAMA`` chunk: the file gamma (0.45455 for sRGB-like data, 1.0 for linear).
    orientation : int or None
        EXIF Orientation (0x0112), 1..8.
    color_space : int or None
        EXIF ColorSpace (0xA001): 1 is sRGB, 0xFFFF uncalibrated.
    exposure_time : float or None
        EXIF ExposureTime (0x829A), seconds.
    f_number : float or None
        EXIF FNumber (0x829D).
    iso : float or None
        EXIF PhotographicSensitivity (0x8827), or ISOSpeed, RecommendedExposureIndex or
        StandardOutputSensitivity (0x8833, 0x8832, 0x8831) where 0x8827 is missing or
        saturated at 65535.
    make, model, lens_model : str or None
        EXIF Make (0x010F), Model (0x0110), LensModel (0xA434).
    datetime_original : str or None
        EXIF DateTimeOriginal (0x9003) as stored, ``"YYYY:MM:DD HH:MM:SS"``.
    gps_latitude, gps_longitude : float or None
        Decimal degrees, north and east positive.
    gps_altitude : float or None
        Metres above sea level (negative below it).
    """

    source: str = ""
    format: str | None = None
    exif: bytes | None = field(default=None, repr=False)
    exif_segments: tuple[bytes, ...] = field(default=(), repr=False)
    xmp: bytes | None = field(default=None, repr=False)
    xmp_segments: tuple[bytes, ...] = field(default=(), repr=False)
    icc: bytes | None = field(default=None, repr=False)
    png_srgb: int | None = None
    png_gamma: float | None = None
    orientation: int | None = None
    color_space: int | None = None
    exposure_time: float | None = None
    f_number: float | None = None
    iso: float | None = None
    make: str | None = None
    model: str | None = None
    lens_model: str | None = None
    datetime_original: str | None = None
    gps_latitude: float | None = None
    gps_longitude: float | None = None
    gps_altitude: float | None = None

    @property
    def icc_description(self) -> str | None:
        """The ICC profile's description (its ``desc`` tag), or None."""
        return _icc_description(self.icc) if self.icc else None

    @property
    def icc_gamma(self) -> float | None:
        """The gamma of the ICC profile's tone curve where it is a pure power law, or None."""
        return _icc_gamma(self.icc) if self.icc else None


class Encoding(NamedTuple):
    """The result of :func:`detect_encoding`: ``"srgb"`` or ``"linear"``, and why."""

    encoding: str
    reason: str


# ---------------------------------------------------------------------------------------------
# Reading


def read_metadata(path: str | os.PathLike) -> ImageMetadata:
    """Read the EXIF, XMP, ICC and transfer-function metadata of a JPEG, PNG or TIFF.

    Only the headers are read (see the module docstring), so this is cheap on any file size.

    Parameters
    ----------
    path : path-like
        An image file; its format is told from its signature, not its suffix.

    Returns
    -------
    ImageMetadata
        The metadata found; fields the file lacks, or whose structure is broken, are None.
        A file of another format (or a corrupt one) gives ``format=None`` and no fields.

    Raises
    ------
    UnreadableFileError
        If the file cannot be opened or read.
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(16)
            f.seek(0)
            if head[:2] == b"\xff\xd8":
                return _read_jpeg(path, f)
            if head[:8] == _PNG_SIGNATURE:
                return _read_png(path, f)
            if head[:4] in (b"II*\0", b"MM\0*", b"II+\0", b"MM\0+"):
                return _read_tiff(path, f)
    except OSError as exc:
        raise UnreadableFileError(
            f"{path}: cannot read file ({exc.strerror or exc})") from None
    logger.debug("%s: not a JPEG, PNG or TIFF file; no metadata read", path)
    return ImageMetadata(source=str(path))


def _iter_jpeg(f: IO[bytes], want: Callable[[int], bool]) -> Iterator[tuple[int, bytes | None]]:
    """Yield ``(marker, payload)`` for each JPEG segment before the first SOS.

    The payload is read only where ``want(marker)``; otherwise it is skipped and None.
    Standalone markers yield an empty payload. SOS itself is yielded last, payload None, with
    the file positioned at its ``FF`` byte.
    """
    if f.read(2) != b"\xff\xd8":
        raise _Malformed("no SOI marker")
    while True:
        byte = f.read(1)
        if byte != b"\xff":
            raise _Malformed("truncated before SOS" if not byte else
                             f"expected a marker at byte {f.tell() - 1}")
        start = f.tell() - 1
        code = f.read(1)
        while code == b"\xff":  # fill bytes
            start += 1
            code = f.read(1)
        if not code:
            raise _Malformed("truncated before SOS")
        marker = code[0]
        if marker == 0xDA:
            f.seek(start)
            yield marker, None
            return
        if marker == 0xD9:
            raise _Malformed("EOI before SOS")
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:
            yield marker, b""
            continue
        if marker in (0x00, 0xD8):
            raise _Malformed(f"unexpected marker 0x{marker:02X} at byte {start}")
        length_bytes = f.read(2)
        if len(length_bytes) < 2:
            raise _Malformed("truncated segment length")
        length = int.from_bytes(length_bytes, "big") - 2
        if length < 0:
            raise _Malformed(f"bad segment length at byte {start}")
        if want(marker):
            payload = f.read(length)
            if len(payload) < length:
                raise _Malformed(f"segment 0x{marker:02X} at byte {start} is truncated")
            yield marker, payload
        else:
            f.seek(length, os.SEEK_CUR)
            yield marker, None


def _read_jpeg(path: Path, f: IO[bytes]) -> ImageMetadata:
    exif: list[bytes] = []
    xmp: list[bytes] = []
    icc: list[bytes] = []
    try:
        for marker, payload in _iter_jpeg(f, lambda m: m in (0xE1, 0xE2)):
            if payload is None:
                continue
            kind = _jpeg_kind(marker, payload)
            if kind == "exif":
                exif.append(payload)
            elif kind == "xmp":
                xmp.append(payload)
            elif kind == "icc":
                icc.append(payload)
    except _Malformed as exc:
        logger.debug("%s: JPEG header: %s; keeping the segments read so far", path, exc)
    blob = exif[0][len(_EXIF_HEADER):] if exif else b""
    blob = blob or None
    packet = next((p[len(_XMP_HEADER):] for p in xmp if p.startswith(_XMP_HEADER)), None)
    return ImageMetadata(source=str(path), format="jpeg", exif=blob, exif_segments=tuple(exif),
                         xmp=packet, xmp_segments=tuple(xmp), icc=_join_icc(path, icc),
                         **(_exif_fields(path, blob) if blob else {}))


def _jpeg_kind(marker: int, payload: bytes) -> str | None:
    """``"exif"``, ``"xmp"`` or ``"icc"`` for the segments this module copies, else None."""
    if marker == 0xE1:
        if payload.startswith(b"Exif\0"):
            return "exif"
        if payload.startswith((_XMP_HEADER, _XMP_EXT_HEADER)):
            return "xmp"
    elif marker == 0xE2 and payload.startswith(_ICC_HEADER):
        return "icc"
    return None


def _join_icc(path: Path, chunks: list[bytes]) -> bytes | None:
    """Join APP2 ICC chunks by their sequence numbers (1..count); None if inconsistent."""
    if not chunks:
        return None
    h = len(_ICC_HEADER)
    parts = {}
    counts = set()
    for chunk in chunks:
        if len(chunk) < h + 2:
            logger.debug("%s: ICC chunk too short; ICC profile ignored", path)
            return None
        parts.setdefault(chunk[h], chunk[h + 2:])
        counts.add(chunk[h + 1])
    if len(counts) != 1 or sorted(parts) != list(range(1, counts.pop() + 1)) \
            or len(parts) != len(chunks):
        logger.debug("%s: ICC chunks %s are not numbered 1..n; ICC profile ignored", path,
                     sorted(parts))
        return None
    return b"".join(parts[i] for i in sorted(parts))


def _read_png(path: Path, f: IO[bytes]) -> ImageMetadata:
    found: dict[str, Any] = {}
    f.seek(8)
    try:
        while True:
            head = f.read(8)
            if len(head) < 8:
                raise _Malformed("truncated before IDAT")
            length, kind = int.from_bytes(head[:4], "big"), head[4:]
            if kind in (b"IDAT", b"IEND"):
                break
            if kind not in (b"iCCP", b"sRGB", b"gAMA", b"eXIf", b"iTXt") or length > _MAX_BLOB:
                f.seek(length + 4, os.SEEK_CUR)
                continue
            body = f.read(length + 4)
            if len(body) < length + 4:
                raise _Malformed(f"{kind.decode('latin-1')} chunk truncated")
            data, crc = body[:length], int.from_bytes(body[length:], "big")
            if zlib.crc32(kind + data) != crc:
                logger.debug("%s: PNG %s chunk has a bad CRC; ignored", path, kind)
                continue
            _png_chunk(path, kind, data, found)
    except _Malformed as exc:
        logger.debug("%s: PNG header: %s; keeping the chunks read so far", path, exc)
    blob = found.pop("exif", None)
    return ImageMetadata(source=str(path), format="png", exif=blob, **found,
                         **(_exif_fields(path, blob) if blob else {}))


def _png_chunk(path: Path, kind: bytes, data: bytes, found: dict[str, Any]) -> None:
    if kind == b"sRGB" and len(data) == 1:
        found["png_srgb"] = data[0]
    elif kind == b"gAMA" and len(data) == 4:
        gamma = int.from_bytes(data, "big") / 100000.0
        found["png_gamma"] = gamma if gamma > 0 else None
    elif kind == b"eXIf" and len(data) >= 8:
        found.setdefault("exif", data)
    elif kind == b"iCCP":
        name_end = data.find(b"\0")
        if 0 < name_end < 80 and data[name_end + 1:name_end + 2] == b"\0":
            profile = _inflate(path, data[name_end + 2:])
            if profile is not None:
                found.setdefault("icc", profile)
    elif kind == b"iTXt" and data.startswith(_XMP_PNG_KEYWORD + b"\0"):
        rest = data[len(_XMP_PNG_KEYWORD) + 1:]
        if len(rest) < 2:
            return
        compressed, text = rest[0], rest[2:]
        for _ in range(2):  # language tag, translated keyword
            end = text.find(b"\0")
            if end < 0:
                return
            text = text[end + 1:]
        packet = _inflate(path, text) if compressed else text
        if packet:
            found.setdefault("xmp", packet)


def _inflate(path: Path, data: bytes) -> bytes | None:
    try:
        d = zlib.decompressobj()
        out = d.decompress(data, _MAX_BLOB)
        if d.unconsumed_tail:
            logger.debug("%s: compressed PNG chunk inflates past %d bytes; ignored", path,
                         _MAX_BLOB)
            return None
        return out
    except zlib.error as exc:
        logger.debug("%s: cannot inflate PNG chunk (%s)", path, exc)
        return None


def _read_tiff(path: Path, f: IO[bytes]) -> ImageMetadata:
    def read(offset: int, size: int) -> bytes:
        f.seek(offset)
        return f.read(size)

    found: dict[str, Any] = {}
    try:
        tiff = _Tiff(read)
        ifd0 = tiff.entries(tiff.first)
        for tag, name in ((_ICC_TAG, "icc"), (_XMP_TAG, "xmp")):
            blob = tiff.blob(ifd0.get(tag))
            if blob:
                found[name] = blob
        found.update(_tiff_fields(tiff, ifd0))
    except _Malformed as exc:
        logger.debug("%s: TIFF header: %s", path, exc)
    return ImageMetadata(source=str(path), format="tiff", **found)


# ---------------------------------------------------------------------------------------------
# The TIFF structure (EXIF blobs and TIFF files)


class _Tiff:
    """Random access to a classic or Big TIFF structure through ``read(offset, size)``.

    Reads past the end return short data; every accessor returns None (or ``{}``) for
    anything it cannot read, so broken structures only lose the broken fields.
    """

    def __init__(self, read: Callable[[int, int], bytes]) -> None:
        self.read = read
        head = read(0, 16)
        if head[:2] == b"II":
            self.order = "<"
        elif head[:2] == b"MM":
            self.order = ">"
        else:
            raise _Malformed("no TIFF byte-order mark")
        version = self._unpack("H", head[2:4])
        if version == 42 and len(head) >= 8:
            self.big, self.first = False, self._unpack("I", head[4:8])
        elif version == 43 and len(head) >= 16 and self._unpack("H", head[4:6]) == 8:
            self.big, self.first = True, self._unpack("Q", head[8:16])
        else:
            raise _Malformed("bad TIFF header")
        self.visited: set[int] = set()

    def _unpack(self, fmt: str, data: bytes) -> Any:
        return struct.unpack(self.order + fmt, data)[0]

    def entries(self, offset: int | None) -> dict[int, tuple[int, int, bytes]]:
        """The entries of the IFD at ``offset``: ``tag -> (type, count, value field)``."""
        if offset is None or offset < 8:
            return {}
        if offset in self.visited:
            logger.debug("IFD at byte %d is visited twice (a pointer loop); skipped", offset)
            return {}
        self.visited.add(offset)
        count_size, entry_size = (8, 20) if self.big else (2, 12)
        raw = self.read(offset, count_size)
        if len(raw) < count_size:
            logger.debug("IFD offset %d is past the end", offset)
            return {}
        n = self._unpack("Q" if self.big else "H", raw)
        if n > _MAX_IFD_ENTRIES:
            logger.debug("IFD at byte %d claims %d entries; reading %d", offset, n,
                         _MAX_IFD_ENTRIES)
            n = _MAX_IFD_ENTRIES
        block = self.read(offset + count_size, n * entry_size)
        if len(block) < n * entry_size:
            logger.debug("IFD at byte %d is truncated", offset)
        out: dict[int, tuple[int, int, bytes]] = {}
        for i in range(len(block) // entry_size):
            e = block[i * entry_size:(i + 1) * entry_size]
            if self.big:
                tag, kind, count = struct.unpack(self.order + "HHQ", e[:12])
                out.setdefault(tag, (kind, count, e[12:20]))
            else:
                tag, kind, count = struct.unpack(self.order + "HHI", e[:8])
                out.setdefault(tag, (kind, count, e[8:12]))
        return out

    def data(self, entry: tuple[int, int, bytes] | None, count: int | None = None,
             cap: int = _MAX_BLOB) -> bytes | None:
        """The value bytes of ``entry`` (its first ``count`` values); None if unreadable."""
        if entry is None:
            return None
        kind, total, value_field = entry
        size = _TYPE_SIZES.get(kind)
        if size is None or total == 0:
            return None
        n = total if count is None else min(count, total)
        if n * size > cap:
            return None
        if total * size <= len(value_field):
            return value_field[:n * size]
        offset = self._unpack("Q" if self.big else "I", value_field)
        data = self.read(offset, n * size)
        return data if len(data) == n * size else None

    def numbers(self, entry: tuple[int, int, bytes] | None, count: int = 1) -> list[float]:
        """Up to ``count`` numeric values of ``entry``; empty if not numeric or unreadable."""
        data = self.data(entry, count, cap=64 * 8)
        if data is None or entry is None:
            return []
        kind = entry[0]
        if kind in (5, 10):
            pairs = struct.unpack(f"{self.order}{len(data) // 4}{'I' if kind == 5 else 'i'}",
                                  data)
            return [num / den if den else math.nan for num, den in zip(pairs[::2], pairs[1::2],
                                                                        strict=True)]
        fmt = _TYPE_FORMATS.get(kind)
        if fmt is None:
            return []
        return [float(v) for v in struct.unpack(f"{self.order}{len(data) // _TYPE_SIZES[kind]}"
                                                f"{fmt}", data)]

    def number(self, entry: tuple[int, int, bytes] | None) -> float | None:
        """The first value of ``entry`` if it is a finite number, else None."""
        values = self.numbers(entry)
        return values[0] if values and math.isfinite(values[0]) else None

    def text(self, entry: tuple[int, int, bytes] | None) -> str | None:
        """An ASCII (or byte/undefined) value up to its first NUL, stripped; None if empty."""
        if entry is None or entry[0] not in (1, 2, 7):
            return None
        data = self.data(entry, cap=4096)
        if data is None:
            return None
        text = data.split(b"\0", 1)[0].decode("utf-8", errors="replace").strip()
        return text or None

    def blob(self, entry: tuple[int, int, bytes] | None) -> bytes | None:
        """A byte/undefined value (ICC profile, XMP packet) as bytes."""
        if entry is None or entry[0] not in (1, 2, 7):
            return None
        return self.data(entry)

    def pointer(self, entry: tuple[int, int, bytes] | None) -> int | None:
        value = self.number(entry)
        return int(value) if value is not None and value >= 8 else None


def _exif_fields(path: Path, blob: bytes) -> dict[str, Any]:
    """The fields of an EXIF TIFF blob; broken parts are left out (logged at debug level)."""
    try:
        tiff = _Tiff(lambda offset, size: blob[offset:offset + size] if offset >= 0 else b"")
        return _tiff_fields(tiff, tiff.entries(tiff.first))
    except Exception as exc:  # a malformed EXIF must never break reading an image
        logger.debug("%s: cannot parse EXIF (%s)", path, exc)
        return {}


def _tiff_fields(tiff: _Tiff, ifd0: dict[int, tuple[int, int, bytes]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    orientation = tiff.number(ifd0.get(_ORIENTATION))
    if orientation is not None and orientation in range(1, 9):
        out["orientation"] = int(orientation)
    for tag, name in ((_MAKE, "make"), (_MODEL, "model")):
        if (value := tiff.text(ifd0.get(tag))) is not None:
            out[name] = value
    exif = tiff.entries(tiff.pointer(ifd0.get(_EXIF_IFD)))
    for tag, name in ((_EXPOSURE_TIME, "exposure_time"), (_F_NUMBER, "f_number")):
        value = tiff.number(exif.get(tag))
        if value is not None and value > 0:
            out[name] = value
    iso = tiff.number(exif.get(_ISO))
    if iso is None or iso <= 0 or iso >= 65535:
        for tag in (_ISO_SPEED, _REI, _SOS):
            better = tiff.number(exif.get(tag))
            if better is not None and better > 0:
                iso = better
                break
    if iso is not None and iso > 0:
        out["iso"] = iso
    color_space = tiff.number(exif.get(_COLOR_SPACE))
    if color_space is not None:
        out["color_space"] = int(color_space)
    for tag, name in ((_LENS_MODEL, "lens_model"), (_DATETIME_ORIGINAL, "datetime_original")):
        if (value := tiff.text(exif.get(tag))) is not None:
            out[name] = value
    out.update(_gps_fields(tiff, tiff.entries(tiff.pointer(ifd0.get(_GPS_IFD)))))
    return out


def _gps_fields(tiff: _Tiff, gps: dict[int, tuple[int, int, bytes]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for ref_tag, tag, name, negative in ((1, 2, "gps_latitude", "S"),
                                         (3, 4, "gps_longitude", "W")):
        dms = tiff.numbers(gps.get(tag), 3)
        if len(dms) == 3 and all(math.isfinite(v) for v in dms):
            degrees = dms[0] + dms[1] / 60.0 + dms[2] / 3600.0
            out[name] = -degrees if tiff.text(gps.get(ref_tag)) == negative else degrees
    altitude = tiff.number(gps.get(6))
    if altitude is not None:
        out["gps_altitude"] = -altitude if tiff.number(gps.get(5)) == 1 else altitude
    return out


# ---------------------------------------------------------------------------------------------
# ICC profiles


def _icc_tags(icc: bytes) -> Iterator[tuple[bytes, bytes]]:
    """``(signature, body)`` for each tag of an ICC profile."""
    if len(icc) < 132:
        return
    n = min(int.from_bytes(icc[128:132], "big"), (len(icc) - 132) // 12)
    for i in range(n):
        sig, offset, size = struct.unpack(">4sII", icc[132 + 12 * i:144 + 12 * i])
        yield sig, icc[offset:offset + size]


def _icc_description(icc: bytes) -> str | None:
    for sig, body in _icc_tags(icc):
        if sig != b"desc":
            continue
        if body[:4] == b"desc" and len(body) >= 12:  # ICC v2 textDescriptionType
            n = int.from_bytes(body[8:12], "big")
            text = body[12:12 + n].split(b"\0", 1)[0].decode("latin-1")
        elif body[:4] == b"mluc" and len(body) >= 28 and body[8:12] != bytes(4):
            # ICC v4 multiLocalizedUnicodeType: the first record
            n, offset = struct.unpack(">II", body[20:28])
            text = body[offset:offset + n].decode("utf-16-be", errors="replace")
        else:
            return None
        return text.strip("\0 ") or None
    return None


def _icc_gamma(icc: bytes) -> float | None:
    """The gamma of the red (or grey) tone curve where it is a pure power law."""
    curves = dict(_icc_tags(icc))
    body = curves.get(b"rTRC", curves.get(b"kTRC"))
    if body is None or len(body) < 12:
        return None
    if body[:4] == b"curv":
        n = int.from_bytes(body[8:12], "big")
        if n == 0:
            return 1.0
        if n == 1 and len(body) >= 14:
            return int.from_bytes(body[12:14], "big") / 256.0
    elif body[:4] == b"para" and len(body) >= 16 and body[8:10] == b"\0\0":
        return int.from_bytes(body[12:16], "big", signed=True) / 65536.0
    return None


# ---------------------------------------------------------------------------------------------
# Encoding and exposure


def detect_encoding(meta: ImageMetadata | None, dtype_bits: int) -> Encoding:
    """Tell whether an image's stored values are sRGB-encoded or linear.

    The rules are those of the module docstring, first match wins: an sRGB ICC profile, a
    linear ICC profile, a PNG ``sRGB`` chunk, a PNG ``gAMA`` of 1.0 or about 1/2.2, EXIF
    ColorSpace 1; failing all, 8-bit data are sRGB and deeper data linear.

    Parameters
    ----------
    meta : ImageMetadata or None
        From :func:`read_metadata`; None means no metadata.
    dtype_bits : int
        Bits per stored sample: 8, 16 (also for 9..16 significant bits), 32 for float.

    Returns
    -------
    Encoding
        ``(encoding, reason)``: ``encoding`` is ``"srgb"`` or ``"linear"``, ``reason`` a short
        phrase naming the rule that decided.

    Examples
    --------
    >>> detect_encoding(None, 8)
    Encoding(encoding='srgb', reason='8-bit data without colour metadata')
    >>> detect_encoding(ImageMetadata(png_gamma=1.0), 16).encoding
    'linear'
    >>> detect_encoding(ImageMetadata(color_space=1), 16).reason
    'EXIF ColorSpace is sRGB'
    """
    if dtype_bits < 1:
        raise SeacolourError(f"dtype_bits must be positive, got {dtype_bits!r}")
    meta = meta or ImageMetadata()
    if meta.icc:
        description = meta.icc_description
        if description and "srgb" in description.lower():
            return Encoding("srgb", f"ICC profile {description!r}")
        gamma = meta.icc_gamma
        if gamma is not None and abs(gamma - 1.0) < 0.01:
            return Encoding("linear", "ICC profile with a linear tone curve")
    if meta.png_srgb is not None:
        return Encoding("srgb", "PNG sRGB chunk")
    if meta.png_gamma is not None:
        if abs(meta.png_gamma - 1.0) < 0.01:
            return Encoding("linear", "PNG gAMA 1.0")
        if 0.43 <= meta.png_gamma <= 0.48:
            return Encoding("srgb", f"PNG gAMA {meta.png_gamma:.5f} (about 1/2.2)")
    if meta.color_space == 1:
        return Encoding("srgb", "EXIF ColorSpace is sRGB")
    if dtype_bits <= 8:
        return Encoding("srgb", f"{dtype_bits}-bit data without colour metadata")
    return Encoding("linear", f"{dtype_bits}-bit data without colour metadata")


def exposure_value(meta: ImageMetadata | None) -> float | None:
    """The relative exposure ``exposure_time * iso / f_number**2`` of an image.

    The sensor signal of a given scene is proportional to it, so the ratio of two images'
    values is the ratio of their brightness.

    Parameters
    ----------
    meta : ImageMetadata or None
        From :func:`read_metadata`.

    Returns
    -------
    float or None
        None when the exposure time, ISO or f-number is missing.

    Examples
    --------
    >>> exposure_value(ImageMetadata(exposure_time=1 / 125, f_number=2.0, iso=100))
    0.2
    >>> exposure_value(ImageMetadata(exposure_time=1 / 125, iso=100)) is None
    True
    """
    if meta is None:
        return None
    time, iso, f_number = meta.exposure_time, meta.iso, meta.f_number
    if time is None or iso is None or f_number is None or f_number <= 0:
        return None
    return time * iso / f_number ** 2


# ---------------------------------------------------------------------------------------------
# Writing


def _segment(marker: int, payload: bytes) -> bytes:
    return b"\xff" + bytes([marker]) + (len(payload) + 2).to_bytes(2, "big") + payload


def copy_metadata_jpeg(source: str | os.PathLike | ImageMetadata, jpeg_bytes: bytes, *,
                       icc: bool = True) -> bytes:
    """Put a source image's EXIF, XMP and ICC profile into freshly encoded JPEG bytes.

    The segments go right after SOI and any JFIF APP0 (as ``cv2.imencode`` writes), in the
    order EXIF (APP1), XMP (APP1, standard then extended), ICC (APP2, split into numbered
    chunks of at most 65519 bytes). Each kind the source carries replaces that kind in
    ``jpeg_bytes``; kinds the source lacks are left as ``jpeg_bytes`` has them.

    The EXIF bytes are copied unchanged: camera, lens, GPS, timestamps and Orientation
    survive. Pixels are processed as stored, so the same Orientation makes viewers show the
    output as they show the input. An EXIF thumbnail is kept as it is (it shows the
    unprocessed image), and so are PixelXDimension/PixelYDimension.

    Parameters
    ----------
    source : path-like or ImageMetadata
        The original image (JPEG, PNG or TIFF), or its :func:`read_metadata`.
    jpeg_bytes : bytes
        The new JPEG.
    icc : bool
        Copy the ICC profile. Pass False where the new pixels are not in the source's colour
        encoding (e.g. linear values written to an 8-bit file).

    Returns
    -------
    bytes
        The new JPEG with the metadata; the image data are unchanged.

    Raises
    ------
    SurveyError
        If ``jpeg_bytes`` is not a JPEG, or the source's EXIF or XMP (from a PNG or TIFF) is
        larger than one JPEG segment can hold.
    """
    meta = source if isinstance(source, ImageMetadata) else read_metadata(source)
    data = bytes(jpeg_bytes)
    stream = BytesIO(data)
    head: list[bytes] = []  # APP0 segments right after SOI
    kept: list[bytes] = []
    try:
        for marker, payload in _iter_jpeg(stream, lambda m: True):
            if marker == 0xDA:
                break
            payload = payload or b""
            if marker == 0xE0 and not kept:
                head.append(_segment(marker, payload))
            elif marker == 0x01 or 0xD0 <= marker <= 0xD7:
                kept.append(b"\xff" + bytes([marker]))
            else:
                kept.append(_segment(marker, payload))
    except _Malformed as exc:
        raise SurveyError(f"new JPEG bytes: not a valid JPEG ({exc})") from None
    inserted = _jpeg_metadata_segments(meta, icc)
    replaced = {kind for kind, _ in inserted}
    kept = [s for s in kept if _jpeg_kind(s[1], s[4:]) not in replaced]
    return b"".join([b"\xff\xd8", *head, *(s for _, s in inserted), *kept,
                     data[stream.tell():]])


def _jpeg_metadata_segments(meta: ImageMetadata, icc: bool) -> list[tuple[str, bytes]]:
    out: list[tuple[str, bytes]] = []
    exif = meta.exif_segments or ((_EXIF_HEADER + meta.exif,) if meta.exif else ())
    xmp = meta.xmp_segments or ((_XMP_HEADER + meta.xmp,) if meta.xmp else ())
    for kind, payloads in (("exif", exif), ("xmp", xmp)):
        for payload in payloads:
            if len(payload) > _MAX_SEGMENT:
                raise SurveyError(f"{meta.source or 'source'}: {kind.upper()} of "
                                            f"{len(payload)} bytes does not fit a JPEG "
                                            f"segment (at most {_MAX_SEGMENT})")
            out.append((kind, _segment(0xE1, payload)))
    if icc and meta.icc:
        n = -(-len(meta.icc) // _ICC_CHUNK)
        if n > 255:
            raise SurveyError(f"{meta.source or 'source'}: ICC profile of "
                                        f"{len(meta.icc)} bytes is too large for JPEG "
                                        "(255 chunks at most)")
        for i in range(n):
            chunk = meta.icc[i * _ICC_CHUNK:(i + 1) * _ICC_CHUNK]
            out.append(("icc", _segment(0xE2, _ICC_HEADER + bytes([i + 1, n]) + chunk)))
    return out


def _png_chunk_bytes(kind: bytes, data: bytes) -> bytes:
    return (len(data).to_bytes(4, "big") + kind + data
            + zlib.crc32(kind + data).to_bytes(4, "big"))


def png_with_metadata(png_bytes: bytes, meta: ImageMetadata, *, linear: bool) -> bytes:
    """Put a source image's EXIF, XMP and colour information into freshly encoded PNG bytes.

    ``eXIf`` (the EXIF bytes unchanged, as in :func:`copy_metadata_jpeg`), ``iTXt``
    ``XML:com.adobe.xmp`` and the colour chunks go right after ``IHDR``, replacing any such
    chunks ``png_bytes`` has. With ``linear=True`` the colour chunk is ``gAMA`` 1.0 and the
    source's ICC profile is left out (it describes the source's encoding, not linear values);
    otherwise the ICC profile goes in an ``iCCP`` chunk.

    Parameters
    ----------
    png_bytes : bytes
        The new PNG (as ``cv2.imencode('.png', ...)`` writes it).
    meta : ImageMetadata
        The source's metadata, from :func:`read_metadata`.
    linear : bool
        The new pixels hold linear values.

    Returns
    -------
    bytes
        The new PNG with the metadata; the image data are unchanged.

    Raises
    ------
    SurveyError
        If ``png_bytes`` is not a well-formed PNG.
    """
    data = bytes(png_bytes)
    if data[:8] != _PNG_SIGNATURE:
        raise SurveyError("new PNG bytes: not a PNG (bad signature)")
    chunks: list[tuple[bytes, bytes]] = []
    pos = 8
    while pos < len(data):
        if pos + 12 > len(data):
            raise SurveyError(f"new PNG bytes: truncated chunk at byte {pos}")
        length, kind = int.from_bytes(data[pos:pos + 4], "big"), data[pos + 4:pos + 8]
        end = pos + 12 + length
        if end > len(data):
            raise SurveyError(f"new PNG bytes: truncated {kind!r} chunk at byte {pos}")
        chunks.append((kind, data[pos:end]))
        pos = end
    if not chunks or chunks[0][0] != b"IHDR":
        raise SurveyError("new PNG bytes: no IHDR chunk first")
    new: list[bytes] = []
    drop = {b"eXIf"} if meta.exif else set()
    if linear:
        new.append(_png_chunk_bytes(b"gAMA", (100000).to_bytes(4, "big")))
        drop |= {b"gAMA", b"sRGB", b"iCCP"}
    elif meta.icc:
        new.append(_png_chunk_bytes(b"iCCP", b"ICC profile\0\0" + zlib.compress(meta.icc)))
        drop |= {b"gAMA", b"sRGB", b"iCCP"}
    if meta.exif:
        new.append(_png_chunk_bytes(b"eXIf", meta.exif))
    xmp_prefix = _XMP_PNG_KEYWORD + b"\0"
    if meta.xmp:
        new.append(_png_chunk_bytes(b"iTXt", xmp_prefix + b"\0\0\0\0" + meta.xmp))

    def keep(kind: bytes, chunk: bytes) -> bool:
        if kind == b"iTXt" and meta.xmp:
            return chunk[8:8 + len(xmp_prefix)] != xmp_prefix
        return kind not in drop

    return b"".join([_PNG_SIGNATURE, chunks[0][1], *new,
                     *(c for k, c in chunks[1:] if keep(k, c))])
