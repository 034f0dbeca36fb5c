"""Image metadata: EXIF/XMP/ICC reading, encoding detection, exposure, metadata copying."""

from __future__ import annotations

import doctest
import struct
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

from seacolour.survey import encoding
from seacolour.survey.encoding import (
    ImageMetadata,
    copy_metadata_jpeg,
    detect_encoding,
    exposure_value,
    png_with_metadata,
    read_metadata,
)
from seacolour.survey.io import SurveyError, UnreadableFileError

REAL_IMAGES = sorted(Path("/work/shared/data/whitepoint-rov/images").glob("*.jpg"))
THUMBNAIL = b"\xff\xd8\xff\xd9"  # stands in for a JPEG thumbnail: only its bytes matter here
XMP = b'<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF/></x:xmpmeta>'

# --- building EXIF (TIFF) blobs ---------------------------------------------------------------


def short(tag: int, value: int) -> tuple:
    return tag, 3, 1, ("H", value)


def long(tag: int, value: int) -> tuple:
    return tag, 4, 1, ("I", value)


def rational(tag: int, *pairs: tuple[int, int]) -> tuple:
    return tag, 5, len(pairs), ("I", *[v for pair in pairs for v in pair])


def ascii_(tag: int, text: str) -> tuple:
    raw = text.encode() + b"\0"
    return tag, 2, len(raw), raw


def byte(tag: int, value: int) -> tuple:
    return tag, 1, 1, bytes([value])


def ifd(order: str, entries: list[tuple], offset: int, next_ifd: int = 0) -> bytes:
    """One IFD at ``offset`` with its out-of-line values right after it."""
    data_start = offset + 2 + 12 * len(entries) + 4
    table, data = struct.pack(order + "H", len(entries)), b""
    for tag, kind, count, value in sorted(entries, key=lambda e: e[0]):
        raw = value if isinstance(value, bytes) else struct.pack(
            order + value[0] * (len(value) - 1), *value[1:])
        if len(raw) <= 4:
            value_field = raw.ljust(4, b"\0")
        else:
            value_field = struct.pack(order + "I", data_start + len(data))
            data += raw + b"\0" * (len(raw) % 2)
        table += struct.pack(order + "HHI", tag, kind, count) + value_field
    return table + struct.pack(order + "I", next_ifd) + data


def exif_blob(order: str = "<", *, color_space: int = 1, exif_extra: list | None = None,
              exif_pointer: int | None = None, gps_pointer: int | None = None) -> bytes:
    """A camera-like EXIF: IFD0, Exif IFD, GPS IFD and IFD1 with a thumbnail.

    Orientation 6, Make GoPro, ExposureTime 1/125, FNumber 2.8, ISO 400, 33deg 51' 54"S
    151deg 12' 36"E, 12.5 m below sea level. ``exif_pointer``/``gps_pointer`` override the
    sub-IFD pointers (to build broken EXIF).
    """
    exif = [rational(0x829A, (1, 125)), rational(0x829D, (28, 10)), short(0x8827, 400),
            ascii_(0x9003, "2024:03:05 10:11:12"), short(0xA001, color_space),
            ascii_(0xA434, "HERO9 lens"), *(exif_extra or [])]
    gps = [ascii_(1, "S"), rational(2, (33, 1), (51, 1), (54, 1)), ascii_(3, "E"),
           rational(4, (151, 1), (12, 1), (36, 1)), byte(5, 1), rational(6, (25, 2))]

    def ifd0(exif_at: int, gps_at: int, ifd1_at: int) -> bytes:
        return ifd(order, [ascii_(0x010F, "GoPro"), ascii_(0x0110, "HERO9 Black"),
                           short(0x0112, 6), long(0x8769, exif_at), long(0x8825, gps_at)],
                   8, ifd1_at)

    n0 = len(ifd0(0, 0, 0))
    exif_at = 8 + n0
    exif_ifd = ifd(order, exif, exif_at)
    gps_at = exif_at + len(exif_ifd)
    gps_ifd = ifd(order, gps, gps_at)
    ifd1_at = gps_at + len(gps_ifd)
    thumb_at = ifd1_at + 2 + 2 * 12 + 4
    ifd1 = ifd(order, [long(0x0201, thumb_at), long(0x0202, len(THUMBNAIL))], ifd1_at)
    head = (b"II*\0" if order == "<" else b"MM\0*") + struct.pack(order + "I", 8)
    ifd_0 = ifd0(exif_at if exif_pointer is None else exif_pointer,
                 gps_at if gps_pointer is None else gps_pointer, ifd1_at)
    return head + ifd_0 + exif_ifd + gps_ifd + ifd1 + THUMBNAIL


def icc_profile(description: str, size: int = 0, gamma: float | None = None) -> bytes:
    """A minimal ICC v2 profile: ``desc`` and (optionally) ``rTRC`` tags, padded to ``size``."""
    desc = b"desc\0\0\0\0" + struct.pack(">I", len(description) + 1) + description.encode() \
        + b"\0" + bytes(79)
    tags = [(b"desc", desc)]
    if gamma is not None:
        tags.append((b"rTRC", b"curv\0\0\0\0" + struct.pack(">IH", 1, round(gamma * 256))))
    offset, table, body = 128 + 4 + 12 * len(tags), b"", b""
    for sig, data in tags:
        table += sig + struct.pack(">II", offset + len(body), len(data))
        body += data + bytes(-len(data) % 4)
    profile = bytearray(bytes(128) + struct.pack(">I", len(tags)) + table + body)
    profile[36:40] = b"acsp"
    profile += bytes(max(0, size - len(profile)))
    profile[:4] = struct.pack(">I", len(profile))
    return bytes(profile)


# --- building JPEGs -----------------------------------------------------------------------


def segment(marker: int, payload: bytes) -> bytes:
    return b"\xff" + bytes([marker]) + struct.pack(">H", len(payload) + 2) + payload


def cv2_jpeg(seed: int = 0, shape: tuple[int, int] = (24, 32)) -> bytes:
    rng = np.random.default_rng(seed)
    ok, buf = cv2.imencode(".jpg", rng.integers(0, 256, (*shape, 3), dtype=np.uint8))
    assert ok
    return buf.tobytes()


def splice(jpeg: bytes, *segments: bytes) -> bytes:
    """Insert segments after SOI and the JFIF APP0 that cv2 writes."""
    assert jpeg[2:4] == b"\xff\xe0"
    end = 4 + int.from_bytes(jpeg[4:6], "big")
    return jpeg[:end] + b"".join(segments) + jpeg[end:]


def icc_segments(profile: bytes, chunk: int = 65519) -> list[bytes]:
    parts = [profile[i:i + chunk] for i in range(0, len(profile), chunk)]
    return [segment(0xE2, b"ICC_PROFILE\0" + bytes([i + 1, len(parts)]) + p)
            for i, p in enumerate(parts)]


def markers(jpeg: bytes) -> list[tuple[int, bytes]]:
    """``(marker, first 16 payload bytes)`` of each segment up to SOS."""
    out, i = [], 2
    while jpeg[i + 1] != 0xDA:
        length = int.from_bytes(jpeg[i + 2:i + 4], "big")
        out.append((jpeg[i + 1], jpeg[i + 4:i + 20]))
        i += 2 + length
    return out


def decode(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)


@pytest.fixture
def camera_jpeg(tmp_path) -> Path:
    """A JPEG with EXIF (little-endian), XMP and a three-chunk sRGB ICC profile."""
    profile = icc_profile("sRGB IEC61966-2.1", size=150_000)
    data = splice(cv2_jpeg(), segment(0xE1, b"Exif\0\0" + exif_blob("<")),
                  segment(0xE1, b"http://ns.adobe.com/xap/1.0/\0" + XMP), *icc_segments(profile))
    path = tmp_path / "camera.jpg"
    path.write_bytes(data)
    return path


# --- reading ----------------------------------------------------------------------------------


@pytest.mark.parametrize("order", ["<", ">"])
def test_exif_fields_in_both_byte_orders(tmp_path, order):
    blob = exif_blob(order)
    path = tmp_path / "a.jpg"
    path.write_bytes(splice(cv2_jpeg(), segment(0xE1, b"Exif\0\0" + blob)))
    meta = read_metadata(path)
    assert meta.format == "jpeg" and meta.source == str(path)
    assert meta.exif == blob and meta.exif_segments == (b"Exif\0\0" + blob,)
    assert meta.orientation == 6 and meta.color_space == 1
    assert meta.exposure_time == pytest.approx(1 / 125)
    assert meta.f_number == pytest.approx(2.8) and meta.iso == 400
    assert (meta.make, meta.model, meta.lens_model) == ("GoPro", "HERO9 Black", "HERO9 lens")
    assert meta.datetime_original == "2024:03:05 10:11:12"
    assert meta.gps_latitude == pytest.approx(-(33 + 51 / 60 + 54 / 3600))
    assert meta.gps_longitude == pytest.approx(151 + 12 / 60 + 36 / 3600)
    assert meta.gps_altitude == pytest.approx(-12.5)
    assert meta.icc is None and meta.xmp is None
    assert exposure_value(meta) == pytest.approx(1 / 125 * 400 / 2.8 ** 2)


def test_iso_falls_back_when_saturated(tmp_path):
    # ISO 102400 does not fit the SHORT PhotographicSensitivity: 65535 there, ISOSpeed has it
    blob = exif_blob(exif_extra=[short(0x8830, 3), long(0x8833, 102400)])
    blob = blob.replace(struct.pack("<HHIH", 0x8827, 3, 1, 400),
                        struct.pack("<HHIH", 0x8827, 3, 1, 65535))
    path = tmp_path / "a.jpg"
    path.write_bytes(splice(cv2_jpeg(), segment(0xE1, b"Exif\0\0" + blob)))
    assert read_metadata(path).iso == 102400


def test_xmp_and_multichunk_icc(camera_jpeg):
    meta = read_metadata(camera_jpeg)
    assert meta.xmp == XMP
    assert meta.icc is not None and len(meta.icc) == 150_000
    assert meta.icc == icc_profile("sRGB IEC61966-2.1", size=150_000)
    assert meta.icc_description == "sRGB IEC61966-2.1"


def test_icc_chunks_joined_by_sequence_number(tmp_path):
    profile = icc_profile("Display P3", size=140_000)
    chunks = icc_segments(profile)
    path = tmp_path / "a.jpg"
    path.write_bytes(splice(cv2_jpeg(), chunks[2], chunks[0], chunks[1]))
    assert read_metadata(path).icc == profile
    path.write_bytes(splice(cv2_jpeg(), chunks[0], chunks[2]))  # chunk 2 of 3 is missing
    assert read_metadata(path).icc is None


def _read_blob(tmp_path: Path, blob: bytes) -> ImageMetadata:
    path = tmp_path / "bad.jpg"
    path.write_bytes(splice(cv2_jpeg(), segment(0xE1, b"Exif\0\0" + blob)))
    return read_metadata(path)


@pytest.mark.parametrize("order", ["<", ">"])
def test_truncated_exif_never_raises(tmp_path, order):
    blob = exif_blob(order)
    start = time.perf_counter()
    results = [_read_blob(tmp_path, blob[:n]) for n in range(0, len(blob), 3)]
    assert time.perf_counter() - start < 10
    assert all(r.exposure_time is None for r in results[:3])
    # the values of IFD0 come first, so some prefixes keep Orientation and lose the rest
    assert any(r.orientation == 6 and r.exposure_time is None for r in results)
    assert results[-1].gps_altitude is not None  # cut inside the thumbnail: all fields read


def test_bad_offsets_lose_only_their_fields(tmp_path):
    meta = _read_blob(tmp_path, exif_blob(exif_pointer=10**6, gps_pointer=0xFFFFFFFF))
    assert meta.orientation == 6 and meta.make == "GoPro"
    assert meta.exposure_time is None and meta.iso is None and meta.gps_latitude is None
    # an out-of-line value (the rational ExposureTime) pointing past the end
    blob = bytearray(exif_blob(">"))
    i = blob.find(struct.pack(">HHI", 0x829A, 5, 1))
    blob[i + 8:i + 12] = struct.pack(">I", 10**8)
    meta = _read_blob(tmp_path, bytes(blob))
    assert meta.exposure_time is None and meta.f_number == pytest.approx(2.8)
    assert exposure_value(meta) is None
    # a wrong byte-order mark: nothing can be read
    assert _read_blob(tmp_path, b"XX" + exif_blob()[2:]).orientation is None


def test_ifd_pointer_loops_terminate(tmp_path):
    # the Exif IFD pointer and the GPS IFD pointer both point back at IFD0
    meta = _read_blob(tmp_path, exif_blob(exif_pointer=8, gps_pointer=8))
    assert meta.orientation == 6 and meta.exposure_time is None and meta.gps_latitude is None
    # an IFD claiming 65535 entries, and a huge count on an entry
    blob = bytearray(exif_blob())
    blob[8:10] = struct.pack("<H", 65535)
    assert _read_blob(tmp_path, bytes(blob)).orientation == 6
    blob = bytearray(exif_blob())
    i = blob.find(struct.pack("<HHI", 0x010F, 2, 6))
    blob[i + 4:i + 8] = struct.pack("<I", 0xFFFFFFFF)
    meta = _read_blob(tmp_path, bytes(blob))
    assert meta.make is None and meta.model == "HERO9 Black"


def test_random_corruption_never_raises(tmp_path):
    rng = np.random.default_rng(5)
    blob = exif_blob(">")
    start = time.perf_counter()
    for _ in range(300):
        bad = bytearray(blob)
        for i in rng.integers(0, len(bad), rng.integers(1, 12)):
            bad[i] = rng.integers(0, 256)
        meta = _read_blob(tmp_path, bytes(bad))
        assert meta.orientation in (None, *range(1, 9))
    assert time.perf_counter() - start < 20


def test_truncated_jpeg_header_keeps_what_was_read(tmp_path, camera_jpeg):
    data = camera_jpeg.read_bytes()
    xmp_at = data.find(b"http://ns.adobe.com/xap")
    path = tmp_path / "cut.jpg"
    path.write_bytes(data[:xmp_at + 10])
    meta = read_metadata(path)
    assert meta.orientation == 6 and meta.xmp is None and meta.icc is None
    path.write_bytes(b"\xff\xd8\xff")
    assert read_metadata(path).exif is None


def test_reads_only_the_header(tmp_path, monkeypatch):
    big = cv2_jpeg(1, (1500, 1500))
    path = tmp_path / "big.jpg"
    path.write_bytes(splice(big, segment(0xE1, b"Exif\0\0" + exif_blob())))
    png = tmp_path / "big.png"
    ok, buf = cv2.imencode(".png", np.random.default_rng(0).integers(
        0, 65535, (600, 600, 3), dtype=np.uint16))
    png.write_bytes(buf.tobytes())
    assert path.stat().st_size > 2_000_000 and png.stat().st_size > 1_000_000
    requested = []

    class Counting:
        def __init__(self, f):
            self.f = f

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

        def read(self, n=-1):
            assert n >= 0, "read() of the whole file"
            requested.append(n)
            return self.f.read(n)

        def seek(self, *args):
            return self.f.seek(*args)

        def tell(self):
            return self.f.tell()

    monkeypatch.setattr(encoding, "open", lambda p, mode: Counting(open(p, mode)),
                        raising=False)
    assert read_metadata(path).orientation == 6
    assert 0 < sum(requested) < 20_000
    requested.clear()
    assert read_metadata(png).format == "png"
    assert 0 < sum(requested) < 1_000


def test_png_chunks_after_idat_are_not_read(tmp_path):
    data = png_with_metadata(_png16(), ImageMetadata(exif=exif_blob()), linear=True)
    iend = data.rindex(b"IEND") - 4
    idat = data.index(b"IDAT") - 4
    moved = data[:idat].replace(b"eXIf", b"eXIx") + data[idat:iend] \
        + data[data.index(b"eXIf") - 4:idat] + data[iend:]  # a valid eXIf after IDAT
    path = tmp_path / "late.png"
    path.write_bytes(moved)
    meta = read_metadata(path)
    assert meta.png_gamma == 1.0 and meta.exif is None


def test_tiff_tags(tmp_path):
    profile = icc_profile("sRGB built-in")
    for bigtiff in (False, True):
        path = tmp_path / f"a{int(bigtiff)}.tif"
        tifffile.imwrite(path, np.zeros((4, 5, 3), np.uint16), photometric="rgb",
                         bigtiff=bigtiff, extratags=[(34675, 7, len(profile), profile, True),
                                                     (274, 3, 1, 3, True),
                                                     (271, 2, 0, "Sony", True)])
        meta = read_metadata(path)
        assert meta.format == "tiff"
        assert (meta.icc, meta.orientation, meta.make) == (profile, 3, "Sony")
        assert detect_encoding(meta, 16) == ("srgb", "ICC profile 'sRGB built-in'")


def test_unknown_and_missing_files(tmp_path):
    path = tmp_path / "a.jpg"
    path.write_bytes(b"GIF89a not a jpeg")
    assert read_metadata(path) == ImageMetadata(source=str(path))
    with pytest.raises(UnreadableFileError, match="nope.jpg: cannot read file"):
        read_metadata(tmp_path / "nope.jpg")


@pytest.mark.skipif(not REAL_IMAGES, reason="whitepoint-rov data not available")
def test_real_rov_frames_have_no_metadata():
    assert len(REAL_IMAGES) == 20
    jpeg = cv2_jpeg()
    for path in REAL_IMAGES:
        meta = read_metadata(path)
        assert meta.format == "jpeg" and meta.exif is None and meta.icc is None
        assert meta.orientation is None and exposure_value(meta) is None
        assert detect_encoding(meta, 8) == ("srgb", "8-bit data without colour metadata")
        assert copy_metadata_jpeg(path, jpeg) == jpeg  # nothing to copy: bytes unchanged


# --- detecting the encoding ------------------------------------------------------------------


def _png16(seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    ok, buf = cv2.imencode(".png", rng.integers(0, 65535, (6, 7, 3), dtype=np.uint16))
    assert ok
    return buf.tobytes()


def _png_meta(tmp_path: Path, data: bytes) -> ImageMetadata:
    path = tmp_path / "x.png"
    path.write_bytes(data)
    return read_metadata(path)


def _add_chunk(png: bytes, kind: bytes, data: bytes) -> bytes:
    chunk = struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    return png[:33] + chunk + png[33:]  # after the signature and IHDR


def test_detect_encoding_rules(tmp_path):
    assert detect_encoding(None, 8).encoding == "srgb"
    assert detect_encoding(ImageMetadata(), 8).encoding == "srgb"
    plain16 = _png_meta(tmp_path, _png16())
    assert plain16.format == "png" and plain16.png_gamma is None
    assert detect_encoding(plain16, 16) == ("linear", "16-bit data without colour metadata")
    assert detect_encoding(None, 32).encoding == "linear"
    gamma1 = _png_meta(tmp_path, _add_chunk(_png16(), b"gAMA", struct.pack(">I", 100000)))
    assert gamma1.png_gamma == 1.0
    assert detect_encoding(gamma1, 16) == ("linear", "PNG gAMA 1.0")
    assert detect_encoding(gamma1, 8).encoding == "linear"
    gamma22 = _png_meta(tmp_path, _add_chunk(_png16(), b"gAMA", struct.pack(">I", 45455)))
    assert detect_encoding(gamma22, 16).encoding == "srgb"
    srgb = _png_meta(tmp_path, _add_chunk(_png16(), b"sRGB", b"\0"))
    assert srgb.png_srgb == 0 and detect_encoding(srgb, 16) == ("srgb", "PNG sRGB chunk")
    bad_crc = _add_chunk(_png16(), b"sRGB", b"\0")
    bad_crc = bad_crc[:33 + 9] + b"\1" + bad_crc[33 + 10:]
    assert _png_meta(tmp_path, bad_crc).png_srgb is None
    assert detect_encoding(ImageMetadata(color_space=1), 16).encoding == "srgb"
    assert detect_encoding(ImageMetadata(color_space=0xFFFF), 16).encoding == "linear"
    assert detect_encoding(ImageMetadata(icc=icc_profile("sRGB")), 16).encoding == "srgb"
    linear_icc = ImageMetadata(icc=icc_profile("Linear Rec709", gamma=1.0), color_space=1)
    assert detect_encoding(linear_icc, 8) == ("linear", "ICC profile with a linear tone curve")
    adobe = ImageMetadata(icc=icc_profile("Adobe RGB (1998)", gamma=2.2))
    assert adobe.icc_gamma == pytest.approx(2.2, abs=0.01)
    assert detect_encoding(adobe, 16).encoding == "linear"
    with pytest.raises(ValueError, match="dtype_bits"):
        detect_encoding(None, 0)


def test_exposure_value_needs_all_fields():
    full = ImageMetadata(exposure_time=0.01, f_number=4.0, iso=200)
    assert exposure_value(full) == pytest.approx(0.125)
    brighter = ImageMetadata(exposure_time=0.02, f_number=4.0, iso=200)
    assert exposure_value(brighter) == pytest.approx(2 * exposure_value(full))
    assert exposure_value(ImageMetadata(exposure_time=0.01, f_number=4.0)) is None
    assert exposure_value(ImageMetadata(exposure_time=0.01, iso=200)) is None
    assert exposure_value(None) is None


# --- copying metadata ------------------------------------------------------------------------


def test_copy_metadata_jpeg_round_trip(tmp_path, camera_jpeg):
    source = read_metadata(camera_jpeg)
    new = cv2_jpeg(seed=3)
    out = copy_metadata_jpeg(camera_jpeg, new)
    kinds = markers(out)
    assert [m for m, _ in kinds[:6]] == [0xE0, 0xE1, 0xE1, 0xE2, 0xE2, 0xE2]
    assert kinds[1][1].startswith(b"Exif\0\0") and kinds[2][1].startswith(b"http://ns.ad")
    assert [p[12:14] for _, p in kinds[3:6]] == [b"\1\3", b"\2\3", b"\3\3"]
    path = tmp_path / "out.jpg"
    path.write_bytes(out)
    back = read_metadata(path)
    assert back.exif_segments == source.exif_segments and back.exif == exif_blob("<")
    assert back.xmp_segments == source.xmp_segments and back.icc == source.icc
    fields = ("orientation", "exposure_time", "f_number", "iso", "make", "model",
              "datetime_original", "gps_latitude", "gps_longitude", "gps_altitude",
              "color_space")
    assert [getattr(back, f) for f in fields] == [getattr(source, f) for f in fields]
    assert back.exif.endswith(THUMBNAIL)  # the thumbnail travels unchanged
    np.testing.assert_array_equal(decode(out), decode(new))
    # copying again (from the metadata) replaces the segments instead of adding more
    assert copy_metadata_jpeg(source, out) == out


def test_copy_replaces_existing_segments(camera_jpeg):
    profile = icc_profile("Old profile", size=70_000)
    stale = splice(cv2_jpeg(seed=4), segment(0xE1, b"Exif\0\0" + exif_blob(">", color_space=2)),
                   *icc_segments(profile), segment(0xFE, b"a comment"))
    out = copy_metadata_jpeg(camera_jpeg, stale)
    exif = [p for m, p in markers(out) if m == 0xE1 and p.startswith(b"Exif")]
    assert len(exif) == 1 and exif[0].startswith(b"Exif\0\0II")
    assert sum(m == 0xE2 for m, _ in markers(out)) == 3
    assert b"a comment" in out and b"Old profile" not in out
    np.testing.assert_array_equal(decode(out), decode(stale))
    # without icc=True the new bytes' own profile stays
    kept = copy_metadata_jpeg(camera_jpeg, stale, icc=False)
    assert b"Old profile" in kept and b"sRGB IEC61966" not in kept


def test_copy_from_png_source_and_errors(tmp_path):
    meta = ImageMetadata(exif=exif_blob(">"), xmp=XMP, icc=icc_profile("sRGB x"))
    out = copy_metadata_jpeg(meta, cv2_jpeg())
    path = tmp_path / "o.jpg"
    path.write_bytes(out)
    back = read_metadata(path)
    assert (back.exif, back.xmp, back.icc) == (meta.exif, meta.xmp, meta.icc)
    with pytest.raises(SurveyError, match=r"big.png: EXIF of 70006 bytes does not fit"):
        copy_metadata_jpeg(ImageMetadata(source="big.png", exif=bytes(70000)), cv2_jpeg())
    with pytest.raises(SurveyError, match="not a valid JPEG"):
        copy_metadata_jpeg(meta, _png16())
    with pytest.raises(SurveyError, match="not a valid JPEG"):
        copy_metadata_jpeg(meta, cv2_jpeg()[:100])


def test_png_with_metadata_round_trip(tmp_path, camera_jpeg):
    source = read_metadata(camera_jpeg)
    new = _png16(seed=2)
    for linear in (True, False):
        out = png_with_metadata(new, source, linear=linear)
        back = _png_meta(tmp_path, out)
        assert back.exif == source.exif and back.orientation == 6 and back.xmp == XMP
        assert back.icc == (None if linear else source.icc)
        assert back.png_gamma == (1.0 if linear else None)
        assert detect_encoding(back, 16).encoding == ("linear" if linear else "srgb")
        assert back.gps_altitude == pytest.approx(-12.5)
        np.testing.assert_array_equal(decode(out), decode(new))
        assert png_with_metadata(out, source, linear=linear) == out
    with pytest.raises(SurveyError, match="not a PNG"):
        png_with_metadata(cv2_jpeg(), source, linear=True)
    with pytest.raises(SurveyError, match="truncated"):
        png_with_metadata(new[:-5], source, linear=True)


def test_doctests():
    result = doctest.testmod(encoding)
    assert result.attempted >= 5 and result.failed == 0
