"""Image and array file headers, read without decoding: declared sizes and where data end.

The survey readers (:mod:`seacolour.survey.io`) check what a file declares (its pixel count,
the bytes its data take) before anything is decoded or allocated, and hand the decoder only
the bytes up to the format's end marker. Bytes after a PNG's ``IEND`` chunk or a JPEG's
``EOI`` marker are valid (cameras and tools append padding, thumbnails and maker notes) and
are never read; a file is truncated when its end marker is missing, not when it has more.

Everything here reads a binary file object through ``seek``/``read`` in small pieces, so a
file's size costs no memory: a PNG is walked chunk by chunk, a JPEG segment by segment, its
entropy-coded data in 1 MiB blocks.
"""

from __future__ import annotations

import dataclasses
import struct
from dataclasses import dataclass
from typing import IO

import numpy as np

__all__ = ["HeaderError", "Layout", "jpeg_layout", "npy_layout", "png_layout"]

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# Samples per pixel of each PNG colour type (grey, RGB, palette, grey+alpha, RGBA).
_PNG_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}
# Start-of-frame markers: every 0xC0..0xCF but DHT (C4), JPG (C8) and DAC (CC).
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_BLOCK = 1 << 20


class HeaderError(Exception):
    """A header or file structure that is broken; ``str()`` says how (no path)."""


@dataclass(frozen=True)
class Layout:
    """What an image file's header declares.

    Attributes
    ----------
    width, height : int
        Declared size in pixels.
    channels : int
        Stored samples per pixel (PNG grey+alpha: 2, whatever a decoder expands it to).
    bytes_per_sample : int
        1 for 8-bit (or fewer) samples, 2 for 16-bit.
    end : int or None
        Offset just past the end marker (what the decoder is given); None when the
        structure was only read as far as the size.
    grey : bool
        Grey data (PNG colour types 0 and 4), whatever a decoder expands them to (libpng
        makes a grey PNG with a transparency chunk BGRA).
    """

    width: int
    height: int
    channels: int
    bytes_per_sample: int
    end: int | None = None
    grey: bool = False

    @property
    def raw_bytes(self) -> int:
        """The decoded pixels' size in bytes, as stored (before any conversion)."""
        return self.width * self.height * self.channels * self.bytes_per_sample


def png_layout(f: IO[bytes], size: int, *, to_end: bool = True) -> Layout:
    """Read a PNG's ``IHDR`` and (``to_end``) walk its chunks to ``IEND``.

    Parameters
    ----------
    f : binary file
        Positioned anywhere; read with ``seek``/``read``.
    size : int
        The file's size in bytes.
    to_end : bool
        Walk the chunk lengths to the ``IEND`` chunk and return its end in ``end``.

    Raises
    ------
    HeaderError
        No PNG signature or ``IHDR``, a chunk running past the end of the file, or no
        ``IEND``.
    """
    f.seek(0)
    head = f.read(33)
    if len(head) < 33 or head[:8] != PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise HeaderError("no PNG signature and IHDR chunk" if len(head) >= 33 else
                          "truncated before the end of IHDR")
    width, height, depth, colour = struct.unpack(">IIBB", head[16:26])
    if width == 0 or height == 0 or colour not in _PNG_CHANNELS:
        raise HeaderError(f"IHDR declares {width}x{height} pixels of colour type {colour}")
    layout = Layout(width, height, _PNG_CHANNELS[colour], 2 if depth > 8 else 1,
                    grey=colour in (0, 4))
    if not to_end:
        return layout
    pos = 8
    while True:
        f.seek(pos)
        chunk = f.read(8)
        if len(chunk) < 8:
            raise HeaderError("no IEND chunk")
        length, kind = struct.unpack(">I4s", chunk)
        end = pos + 12 + length  # length, type, data, CRC
        if length >= 1 << 31 or end > size:
            raise HeaderError(f"chunk {kind!r} at byte {pos} runs past the end of the file")
        if kind == b"IEND":
            return dataclasses.replace(layout, end=end)
        pos = end


def jpeg_layout(f: IO[bytes], size: int, *, to_end: bool = True) -> Layout:
    """Read a JPEG's frame header (SOF) and (``to_end``) find its ``EOI`` marker.

    Segments are skipped by their lengths (an EXIF thumbnail's own markers are never
    mistaken for the image's); entropy-coded data after each SOS are scanned for the next
    marker (``FF`` not followed by ``00``, ``FF`` or a restart marker), so progressive
    files with several scans work too.

    Raises
    ------
    HeaderError
        No SOI, a broken segment, no frame header before the first scan, or no ``EOI``.
    """
    f.seek(0)
    if f.read(2) != b"\xff\xd8":
        raise HeaderError("no SOI marker")
    pos = 2
    layout: Layout | None = None
    while True:
        f.seek(pos)
        two = f.read(2)
        if len(two) < 2:
            raise HeaderError("no EOI marker")
        if two[0] != 0xFF:
            raise HeaderError(f"expected a marker at byte {pos}")
        marker = two[1]
        if marker == 0xFF:  # fill byte before a marker
            pos += 1
            continue
        pos += 2
        if marker == 0xD9:
            if layout is None:
                raise HeaderError("EOI before a frame header")
            return dataclasses.replace(layout, end=pos)
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:
            continue
        if marker in (0x00, 0xD8):
            raise HeaderError(f"unexpected marker 0x{marker:02X} at byte {pos - 2}")
        length_bytes = f.read(2)
        length = int.from_bytes(length_bytes, "big")
        if len(length_bytes) < 2 or length < 2 or pos + length > size:
            raise HeaderError(f"segment 0x{marker:02X} at byte {pos - 2} is truncated")
        if marker in _JPEG_SOF:
            frame = f.read(6)
            if len(frame) < 6:
                raise HeaderError("truncated frame header")
            precision, height, width, components = struct.unpack(">BHHB", frame)
            if width == 0 or height == 0 or components == 0:
                raise HeaderError(f"frame header declares {width}x{height} pixels, "
                                  f"{components} components")
            layout = Layout(width, height, components, 2 if precision > 8 else 1)
            if not to_end:
                return layout
        pos += length
        if marker == 0xDA:
            if layout is None:
                raise HeaderError("scan before a frame header")
            pos = _next_marker(f, pos, size)


def _next_marker(f: IO[bytes], pos: int, size: int) -> int:
    """Offset of the first marker at or after ``pos`` in entropy-coded data."""
    while pos < size:
        f.seek(pos)
        block = f.read(_BLOCK)
        if not block:
            break
        i = 0
        while True:
            j = block.find(b"\xff", i)
            if j < 0:
                pos += len(block)
                break
            if j + 1 >= len(block):  # the byte after FF is in the next block
                if pos + j + 1 >= size:
                    raise HeaderError("no EOI marker")
                pos += j
                break
            following = block[j + 1]
            if following == 0x00 or 0xD0 <= following <= 0xD7:  # stuffed byte, restart
                i = j + 2
            elif following == 0xFF:  # fill bytes: the marker starts at the last FF
                i = j + 1
            else:
                return pos + j
    raise HeaderError("no EOI marker")


def npy_layout(f: IO[bytes]) -> tuple[tuple[int, ...], np.dtype]:
    """``(shape, dtype)`` from a ``.npy`` header, without reading or allocating the data.

    Raises
    ------
    HeaderError
        Not a ``.npy`` file, an unsupported format version, a broken header, or an object
        dtype (which would need pickles).
    """
    f.seek(0)
    try:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, _, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            raise HeaderError(f"unsupported .npy format version {version}")
    except HeaderError:
        raise
    except Exception as exc:  # ValueError, EOFError, SyntaxError from a damaged header
        raise HeaderError(str(exc) or type(exc).__name__) from None
    if dtype.hasobject:
        raise HeaderError("object arrays are not allowed")
    return tuple(int(n) for n in shape), dtype
