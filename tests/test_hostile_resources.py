"""Hostile inputs against resources and file correctness (issue 14), driven through the CLI.

Files whose headers declare huge sizes, files with multi-GB tails, model-file zip bombs and
model headers with fields of the wrong type must each stop with exit code 1 (2 for a bad
flag value) and one ``error:`` line naming the file and the problem, without a traceback,
without writing anything and without touching an input, and without costing memory: the
bomb cases run again in a subprocess under a 2 GB address-space limit. Valid files the
readers used to drop (bytes after a JPEG's EOI or a PNG's IEND) must decode as the clean
file does; grey+alpha PNGs are refused like grey; EXIF orientation is ignored with one
warning per folder.
"""

from __future__ import annotations

import io
import json
import shutil
import struct
import subprocess
import sys
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest

from helpers import SMALL_SIZE as SIZE  # width, height of the simulated survey
from helpers import invoke, mesh_as_obj, one_line, snapshot

VICTIM = "img_0002"  # the image (and range map) the cases replace

# ``survey`` and ``model`` (conftest) are private copies of one small simulated survey and
# a pixel-mode model of it.

#: Files are hashed up to 64 MiB: the multi-GB sparse files of these tests cost no memory.
HASHED = 64 << 20


def refused_untouched(args, inputs: list[Path], *expected: str, code: int = 1,
                      absent: tuple[Path, ...] = ()) -> str:
    """Run ``args``: refused as :func:`helpers.one_line`, ``inputs`` unchanged, ``absent``
    (outputs) not created."""
    def state() -> dict:
        return {str(p): snapshot(p, max_bytes=HASHED) if p.is_dir()
                else snapshot(p.parent, max_bytes=HASHED).get(p.name) for p in inputs}

    before = state()
    line = one_line(invoke(args), *expected, code=code)
    after = state()
    assert before == after
    for path in absent:
        assert not path.exists(), path
    return line


def _chunk(kind: bytes, data: bytes) -> bytes:
    return (struct.pack(">I", len(data)) + kind + data
            + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))


def png_declaring(width: int, height: int, *, colour: int = 2, rows: bytes | None = None
                  ) -> bytes:
    """A complete PNG (IHDR, one IDAT, IEND) whose IHDR says ``width`` x ``height``; the
    IDAT holds ``rows`` (default: a few hundred zero bytes, far fewer than declared)."""
    header = struct.pack(">IIBBBBB", width, height, 8, colour, 0, 0, 0)
    idat = zlib.compress(rows if rows is not None else b"\0" * 500)
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", header) + _chunk(b"IDAT", idat)
            + _chunk(b"IEND", b""))


def tiff_declaring(width: int, height: int, size: int = 291) -> bytes:
    """A classic TIFF of ``size`` bytes whose one IFD declares ``width`` x ``height`` 8-bit
    grey pixels in one strip that is not there."""
    entries = [(256, 4, width), (257, 4, height), (258, 3, 8), (259, 3, 1), (262, 3, 1),
               (273, 4, 200), (277, 3, 1), (278, 4, height), (279, 4, width * height)]
    ifd = (struct.pack("<H", len(entries))
           + b"".join(struct.pack("<HHII", tag, kind, 1, value) for tag, kind, value in entries)
           + struct.pack("<I", 0))
    data = b"II*\0" + struct.pack("<I", 8) + ifd
    return data + b"\0" * (size - len(data))


def npy_declaring(shape: tuple[int, ...], dtype: str = "<f4") -> bytes:
    """A ``.npy`` header for ``shape`` followed by a few bytes of data only."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": dtype, "fortran_order": False, "shape": shape})
    return buf.getvalue() + b"\0" * 64


def _replace_image(root: Path, name: str, data: bytes) -> Path:
    (root / "images" / f"{VICTIM}.png").unlink()
    path = root / "images" / name
    path.write_bytes(data)
    return path


def _jpeg_bytes(root: Path, exif_orientation: int | None = None) -> bytes:
    """The simulated ``img_0000`` as an 8-bit JPEG, with an EXIF Orientation tag if given."""
    import cv2

    bgr = cv2.imread(str(root / "images" / "img_0000.png"), cv2.IMREAD_UNCHANGED)
    ok, buf = cv2.imencode(".jpg", (bgr // 257).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    data = buf.tobytes()
    if exif_orientation is None:
        return data
    tiff = (b"II*\0" + struct.pack("<I", 8) + struct.pack("<H", 1)
            + struct.pack("<HHIHH", 0x0112, 3, 1, exif_orientation, 0) + struct.pack("<I", 0))
    app1 = b"Exif\0\0" + tiff
    return data[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + data[2:]


# --------------------------------------------------------------------------------------------
# Declared sizes: refused from the header, in every stage
# --------------------------------------------------------------------------------------------

def _bomb_tiff(root: Path) -> str:
    _replace_image(root, f"{VICTIM}.tif", tiff_declaring(40000, 40000))
    return f"{VICTIM}.tif"


def _bomb_png(root: Path) -> str:
    _replace_image(root, f"{VICTIM}.png", png_declaring(24000, 24000))
    return f"{VICTIM}.png"


STAGES = {
    "check": lambda root, model: ["check", root],
    "fit": lambda root, model: ["fit", root, "--mode", "pixel"],
    "correct": lambda root, model: ["correct", root, "--model", model, "--out",
                                    root.parent / "out"],
}


@pytest.mark.parametrize("stage", list(STAGES))
@pytest.mark.parametrize(("bomb", "size"), [(_bomb_tiff, "40000x40000"),
                                            (_bomb_png, "24000x24000")])
def test_declared_size_is_refused_before_decoding(survey, model, bomb, size, stage):
    name = bomb(survey)
    line = refused_untouched(STAGES[stage](survey, model), [survey, model], name, size,
                             absent=(survey / "seacolour", survey.parent / "out"))
    if stage != "correct":  # correct checks every header's size against the survey first
        pixels = "1.6e9" if size == "40000x40000" else "5.76e8"
        assert f"declares {size} pixels ({pixels}), more than --max-pixels 1e8" in line


def test_tiff_bomb_message(survey):
    _bomb_tiff(survey)
    assert (survey / "images" / f"{VICTIM}.tif").stat().st_size == 291
    refused_untouched(["check", survey], [survey], f"{VICTIM}.tif: declares 40000x40000 pixels "
                      "(1.6e9), more than --max-pixels 1e8")


def _exr_declaring(path: Path, width: int, height: int) -> bytes:
    """A real one-channel EXR whose dataWindow is patched to ``width`` x ``height``."""
    from seacolour.survey import write_range

    write_range(path, np.ones((4, 4), np.float32))
    data = bytearray(path.read_bytes())
    at = data.index(b"dataWindow\0box2i\0") + len(b"dataWindow\0box2i\0") + 4
    struct.pack_into("<iiii", data, at, 0, 0, width - 1, height - 1)
    return bytes(data)


@pytest.mark.parametrize("suffix", [".npy", ".exr", ".tif"])
def test_range_map_declared_size_is_refused(survey, suffix):
    (survey / "ranges" / f"{VICTIM}.tif").unlink()
    path = survey / "ranges" / f"{VICTIM}{suffix}"
    data = {".npy": lambda: npy_declaring((40000, 40000)),
            ".exr": lambda: _exr_declaring(path, 40000, 40000),
            ".tif": lambda: tiff_declaring(40000, 40000)}[suffix]()
    path.write_bytes(data)
    refused_untouched(["check", survey], [survey], f"{VICTIM}{suffix}: declares 40000x40000 "
                      "pixels (1.6e9), more than --max-pixels 1e8")


def test_max_pixels_flag(survey):
    # 64x48 = 3072 pixels: under a limit of 1000 even the real images are refused...
    refused_untouched(["check", survey, "--max-pixels", "1000"], [survey],
                      "img_0000.png: declares 64x48 pixels (3.07e3), more than --max-pixels 1e3")
    # ... and a limit of 5000 lets them through
    result = invoke(["check", survey, "--max-pixels", "5000"])
    assert result.exit_code == 0, result.output
    one_line(invoke(["check", survey, "--max-pixels", "0"]), "--max-pixels", code=2)
    one_line(invoke(["check", survey, "--max-pixels", "many"]), "--max-pixels", code=2)


# --------------------------------------------------------------------------------------------
# Bytes after the end marker: valid, decoded as the clean file, never read
# --------------------------------------------------------------------------------------------

def _with_tail(path: Path, tail: bytes | int) -> None:
    """Append ``tail`` to ``path``, or extend it (sparse) to ``tail`` bytes."""
    if isinstance(tail, int):
        with open(path, "r+b") as f:
            f.truncate(tail)
    else:
        with open(path, "ab") as f:
            f.write(tail)


@pytest.mark.parametrize("tail", [b"\0", b"trailing text \xff\xd9\xff\x00 more", 3 << 30],
                         ids=["one-byte", "text", "3GB-sparse"])
@pytest.mark.parametrize("suffix", [".png", ".jpg"])
def test_bytes_after_the_end_marker_are_valid(survey, tail, suffix):
    from seacolour.survey import read_image

    victim = survey / "images" / f"{VICTIM}.png"
    if suffix == ".jpg":
        victim = _replace_image(survey, f"{VICTIM}.jpg", _jpeg_bytes(survey))
    clean = read_image(victim)
    _with_tail(victim, tail)
    result = invoke(["check", survey])
    assert result.exit_code == 0, result.output
    assert "corrupt" not in result.output
    np.testing.assert_array_equal(read_image(victim), clean)


def test_progressive_jpeg_with_restarts_thumbnail_and_tail(survey):
    """Scans, restart markers and an EXIF segment holding its own EOI are walked right."""
    import cv2

    from seacolour.survey import read_image

    bgr = cv2.imread(str(survey / "images" / "img_0000.png"), cv2.IMREAD_UNCHANGED)
    ok, buf = cv2.imencode(".jpg", (bgr // 257).astype(np.uint8), [
        cv2.IMWRITE_JPEG_PROGRESSIVE, 1, cv2.IMWRITE_JPEG_RST_INTERVAL, 2])
    assert ok
    plain = _replace_image(survey, f"{VICTIM}.jpg", buf.tobytes())
    expected = read_image(plain)
    thumbnail = b"Exif\0\0" + b"\xff\xd8 a thumbnail \xff\xd9"
    data = buf.tobytes()
    plain.write_bytes(data[:2] + b"\xff\xe1" + struct.pack(">H", len(thumbnail) + 2)
                      + thumbnail + data[2:] + b"\xff\xd9 tail")
    result = invoke(["check", survey])
    assert result.exit_code == 0, result.output
    np.testing.assert_array_equal(read_image(plain), expected)


def test_truncated_files_are_still_refused(survey):
    """Truncation is a missing end marker: still 'corrupt or truncated' (and named)."""
    victim = survey / "images" / f"{VICTIM}.png"
    data = victim.read_bytes()
    jpeg = _jpeg_bytes(survey)
    victim.write_bytes(data[:-12])  # no IEND
    refused_untouched(["check", survey], [survey], f"{VICTIM}.png: corrupt or truncated PNG")
    victim.unlink()
    (survey / "images" / f"{VICTIM}.jpg").write_bytes(jpeg[:-2] + b"\0" * 100)  # no EOI
    refused_untouched(["check", survey], [survey], f"{VICTIM}.jpg: corrupt or truncated JPEG")


def test_multi_gb_tail_in_fit_and_correct(survey, model, tmp_path):
    """A sparse 3 GB tail after IEND: fit and correct use the image as the clean one."""
    clean_out = tmp_path / "clean"
    result = invoke(["correct", survey, "--model", model, "--out", clean_out])
    assert result.exit_code == 0, result.output
    victim = survey / "images" / f"{VICTIM}.png"
    _with_tail(victim, 3 << 30)
    for args in (["fit", survey, "--mode", "pixel"],
                 ["correct", survey, "--model", model, "--out", tmp_path / "tail"]):
        result = invoke([*args])
        assert result.exit_code == 0, result.output
        assert "Traceback" not in result.output
    assert (survey / "seacolour" / "model.npz").is_file()
    for name in (f"{VICTIM}.png", "img_0000.png"):
        assert (tmp_path / "tail" / name).read_bytes() == (clean_out / name).read_bytes()


# --------------------------------------------------------------------------------------------
# Odd sizes under --max-pixels: a real, decodable 9000x9000 image (8.1e7 pixels, 236 kB) in
# a 64x48 survey is named from its header, in every stage, before anything is decoded
# --------------------------------------------------------------------------------------------

ODD = (9000, 9000)  # width, height: under the default --max-pixels 1e8


def png_of_zeros(width: int, height: int) -> bytes:
    """A complete, valid 8-bit RGB PNG of black pixels (deflate keeps it small)."""
    packer = zlib.compressobj(9)
    row = bytes(1 + 3 * width)  # filter byte 0, then the row's samples
    idat = b"".join([packer.compress(row) for _ in range(height)] + [packer.flush()])
    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", header) + _chunk(b"IDAT", idat)
            + _chunk(b"IEND", b""))


@pytest.fixture(scope="module")
def odd_png() -> bytes:
    return png_of_zeros(*ODD)


def sparse_npy(path: Path, width: int, height: int) -> Path:
    """A ``.npy`` float64 range map of ``width`` x ``height``, its data a sparse hole (the
    file is as large as declared, and costs no disk)."""
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(
            f, {"descr": "<f8", "fortran_order": False, "shape": (height, width)})
        f.truncate(f.tell() + width * height * 8)
    return path


def _survey_stages(root: Path, model: Path) -> dict[str, list]:
    """Every stage that reads the survey's own images; outputs beside it."""
    tmp = root.parent
    return {"fit": ["fit", root, "--mode", "pixel", "--out", tmp / "m.npz"],
            "correct": ["correct", root, "--model", model, "--out", tmp / "out"],
            "run": ["run", root, "--out", tmp / "run", "--mode", "pixel"]}


def _set_stages(root: Path, images: Path, tmp: Path | None = None) -> dict[str, list]:
    """Every stage that reads an image set of the survey (``--images``); outputs in
    ``tmp`` (default: beside the survey)."""
    tmp = root.parent if tmp is None else tmp
    return {"evaluate": ["evaluate", root, "--images", images, "--json", tmp / "m.json"],
            "texture": ["texture", root, "--images", images, "--out", tmp / "t.ply"],
            "consistency": ["consistency", root, "--images", images, "--out", tmp / "maps"]}


def _outputs(root: Path) -> tuple[Path, ...]:
    tmp = root.parent
    return (root / "seacolour", tmp / "m.npz", tmp / "out", tmp / "run", tmp / "m.json",
            tmp / "t.ply", tmp / "maps")


@pytest.mark.parametrize("stem", ["img_0000", VICTIM], ids=["first", "later"])
def test_an_odd_image_size_is_named_from_its_header(survey, model, odd_png, stem):
    odd = survey / "images" / f"{stem}.png"
    odd.write_bytes(odd_png)
    w, h = SIZE
    refused_untouched(["check", survey], [survey, model],
                      f"{survey / 'images'}: images differ in size ({w}x{h}, 9000x9000): "
                      f"{stem}.png is 9000x9000, most are {w}x{h}", absent=_outputs(survey))
    for args in _survey_stages(survey, model).values():
        refused_untouched(args, [survey, model], f"{odd}: image is 9000x9000 but the survey's "
                          f"images are {w}x{h}", absent=_outputs(survey))
    refused_untouched(["ranges", survey, "--overwrite"], [survey, model],
                      f"{odd}: image is 9000x9000 but its camera in {survey / 'sfm'} is "
                      f"{w}x{h}", absent=_outputs(survey))
    refused_untouched(["sfm", survey, "--overwrite"], [survey, model],
                      f"{survey / 'images'}: images differ in size", f"9000x9000 ({stem}.png)",
                      absent=_outputs(survey))


def test_an_odd_image_in_an_image_set_is_named_from_its_header(survey, odd_png, tmp_path):
    images = tmp_path / "corrected"
    shutil.copytree(survey / "images", images)
    (images / "img_0000.png").write_bytes(odd_png)
    w, h = SIZE
    for args in _set_stages(survey, images).values():
        refused_untouched(args, [survey, images], f"{images / 'img_0000.png'}: image is "
                          f"9000x9000 but its camera is {w}x{h}", absent=_outputs(survey))


def test_an_odd_range_map_size_is_named_from_its_header(survey, model):
    (survey / "ranges" / f"{VICTIM}.tif").unlink()
    odd = sparse_npy(survey / "ranges" / f"{VICTIM}.npy", *ODD)
    w, h = SIZE
    expected = f"{odd}: range map is 9000x9000 but image {VICTIM}.png is {w}x{h}"
    refused_untouched(["check", survey], [survey, model], expected, absent=_outputs(survey))
    for args in _survey_stages(survey, model).values():
        refused_untouched(args, [survey, model], expected, absent=_outputs(survey))
    args = _set_stages(survey, survey / "images")["evaluate"]
    refused_untouched(args, [survey, model], f"{odd}: range map is 9000x9000 but its camera is "
                      f"{w}x{h}", absent=_outputs(survey))


def test_an_odd_albedo_size_is_named_from_its_header(small_sim, survey, tmp_path):
    truth = Path(shutil.copytree(small_sim.truth, tmp_path / "truth"))
    victim = truth / "albedo" / f"{VICTIM}.tif"
    victim.write_bytes(tiff_declaring(*ODD))  # 291 bytes declaring 8.1e7 pixels
    w, h = SIZE
    refused_untouched(["evaluate", survey, "--images", survey / "images", "--truth", truth,
                       "--json", tmp_path / "m.json"], [survey, truth],
                      f"{victim}: albedo is 9000x9000 but its camera is {w}x{h}",
                      absent=(tmp_path / "m.json",))


@pytest.fixture
def run_folder(survey, tmp_path) -> Path:
    """A ``run`` folder of the survey (pixel mode, no report)."""
    from seacolour.pipeline import run_survey

    run_survey(survey, tmp_path / "run", mode="pixel", report=False)
    return tmp_path / "run"


def test_report_leaves_out_an_odd_corrected_image_undecoded(survey, run_folder, odd_png,
                                                            monkeypatch):
    import seacolour.report

    (run_folder / "images" / "img_0000.png").write_bytes(odd_png)  # a picked example
    decoded = []
    read = seacolour.report.read_image
    monkeypatch.setattr(seacolour.report, "read_image",
                        lambda path, *a, **k: decoded.append(Path(path).name) or read(path, *a,
                                                                                      **k))
    before = snapshot(survey)
    result = invoke(["report", run_folder, "--survey", survey])
    assert result.exit_code == 0, result.output
    assert snapshot(survey) == before
    page = (run_folder / "report" / "index.html").read_text()
    assert "img_0000 left out: the raw and corrected images differ in size." in page
    assert "img_0000.png" not in decoded and decoded  # the other examples were read


# --------------------------------------------------------------------------------------------
# Channels and orientation
# --------------------------------------------------------------------------------------------

def test_grey_alpha_png_is_refused_like_grey(survey):
    from seacolour.survey import ImageOptions, SurveyError, read_image

    width, height = SIZE
    rows = (b"\x00" + b"\x80\xff" * width) * height
    victim = _replace_image(survey, f"{VICTIM}.png",
                            png_declaring(width, height, colour=4, rows=rows))
    expected = f"{VICTIM}.png: unsupported channel count (array shape 48x64x2): grey+alpha"
    refused_untouched(["check", survey], [survey], expected)
    with pytest.raises(SurveyError, match="grey\\+alpha"):  # not demosaiced either
        read_image(victim, ImageOptions(bayer="RGGB"))


def test_exif_orientation_is_ignored_with_one_warning(survey):
    from seacolour.survey import read_image

    plain = _replace_image(survey, f"{VICTIM}.jpg", _jpeg_bytes(survey))
    expected = read_image(plain)
    plain.write_bytes(_jpeg_bytes(survey, exif_orientation=6))
    other = survey / "images" / "img_0003.png"
    other.unlink()
    (survey / "images" / "img_0003.jpg").write_bytes(_jpeg_bytes(survey, exif_orientation=3))
    result = invoke(["check", survey])
    assert result.exit_code == 0, result.output
    assert result.output.count("EXIF orientation") == 1, result.output
    assert "is ignored" in result.output
    # read as stored: the same pixels (and size) as without the tag
    np.testing.assert_array_equal(read_image(plain), expected)


# --------------------------------------------------------------------------------------------
# Model files: zip bombs and header fields of the wrong type
# --------------------------------------------------------------------------------------------

def _entries(path: Path) -> dict[str, bytes]:
    with zipfile.ZipFile(path) as z:
        return {info.filename: z.read(info) for info in z.infolist()}


def _write_entries(path: Path, entries: dict[str, bytes], deflate: bool = True) -> Path:
    mode = zipfile.ZIP_DEFLATED if deflate else zipfile.ZIP_STORED
    with zipfile.ZipFile(path, "w", mode) as z:
        for name, data in entries.items():
            z.writestr(name, data)
    return path


def _header(entries: dict[str, bytes]) -> dict:
    return json.loads(str(np.load(io.BytesIO(entries["header.npy"]))[()]))


def _with_header(entries: dict[str, bytes], header: dict) -> dict[str, bytes]:
    buf = io.BytesIO()
    np.save(buf, np.array(json.dumps(header)))
    return {**entries, "header.npy": buf.getvalue()}


def _declare_size(path: Path, entry: str, size: int) -> Path:
    """Patch the zip directory so that ``entry`` declares ``size`` bytes uncompressed."""
    data = bytearray(path.read_bytes())
    pos = data.find(b"PK\x01\x02")
    while pos >= 0:
        name_len = struct.unpack_from("<H", data, pos + 28)[0]
        if data[pos + 46:pos + 46 + name_len] == entry.encode():
            struct.pack_into("<I", data, pos + 24, size)
        pos = data.find(b"PK\x01\x02", pos + 46)
    path.write_bytes(bytes(data))
    return path


def bomb_entry_declares_4gb(model: Path) -> tuple[Path, str]:
    bad = _declare_size(Path(shutil.copy(model, model.parent / "bomb.npz")),
                        "pixel_mean.npy", 0xF0000000)
    return bad, "array entry 'pixel_mean' inflates to 4026531840 bytes but the header declares"


def bomb_npy_header_declares_19gb(model: Path) -> tuple[Path, str]:
    entries = _entries(model)
    height, width = SIZE[1], SIZE[0]
    # an .npy header claiming 40000x40000x3 float32 (19 GB) in front of 64 bytes
    entries["pixel_mean.npy"] = npy_declaring((40000, 40000, 3))
    bad = _write_entries(model.parent / "bomb.npz", entries)
    return bad, (f"corrupt or unreadable model file (array pixel_mean is float32 "
                 f"(40000, 40000, 3), header says float32 ({height}, {width}, 3))")


def bomb_entry_inflates(model: Path) -> tuple[Path, str]:
    entries = _entries(model)
    # the right .npy header, then zeros inflating to 20 MB (a 20 kB entry)
    entries["pixel_mean.npy"] = entries["pixel_mean.npy"] + bytes(20 << 20)
    bad = _write_entries(model.parent / "bomb.npz", entries)
    assert bad.stat().st_size < 1 << 20
    return bad, "array entry 'pixel_mean' inflates to 21008512 bytes but the header declares"


def bomb_header_entry(model: Path) -> tuple[Path, str]:
    bad = _declare_size(Path(shutil.copy(model, model.parent / "bomb.npz")), "header.npy",
                        3 << 30)
    return bad, "header entry inflates to 3221225472 bytes, more than 33554432"


def bomb_image_size(model: Path) -> tuple[Path, str]:
    entries = _entries(model)
    header = _header(entries)
    header["image_size"] = {"height": 40000, "width": 40000}
    header["arrays"]["pixel_mean"]["shape"] = [40000, 40000, 3]
    bad = _write_entries(model.parent / "bomb.npz", _with_header(entries, header))
    return bad, ("model header field 'image_size' declares 40000x40000 pixels (1.6e9), more "
                 "than --max-pixels 1e8")


def bomb_arrays_total(model: Path) -> tuple[Path, str]:
    entries = _entries(model)
    header = _header(entries)
    header["arrays"]["extra"] = {"shape": [10000, 10000], "dtype": "float64"}
    entries["extra.npy"] = npy_declaring((10000, 10000), "<f8")
    bad = _write_entries(model.parent / "bomb.npz", _with_header(entries, header))
    return bad, "model header field 'arrays' declares"


def bomb_zip_directory(model: Path) -> tuple[Path, str]:
    """A sparse 3 GB file ending in an end-of-directory record that declares a directory
    of almost all of it (zipfile would read it whole)."""
    bad = model.parent / "bomb.npz"
    bad.write_bytes(b"PK\x03\x04")
    with open(bad, "r+b") as f:
        f.truncate(3 << 30)
        f.seek(0, 2)
        f.write(b"PK\x05\x06" + struct.pack("<HHHHIIH", 0, 0, 1, 1, (3 << 30) - 64, 64, 0))
    return bad, f"zip directory declares {(3 << 30) - 64} bytes, more than 16777216"


MODEL_BOMBS = [bomb_entry_declares_4gb, bomb_npy_header_declares_19gb, bomb_entry_inflates,
               bomb_header_entry, bomb_image_size, bomb_arrays_total, bomb_zip_directory]


@pytest.mark.parametrize("command", ["inspect", "correct"])
@pytest.mark.parametrize("bomb", MODEL_BOMBS, ids=lambda f: f.__name__)
def test_model_zip_bomb(survey, model, bomb, command):
    bad, expected = bomb(model)
    args = (["inspect", bad] if command == "inspect" else
            ["correct", survey, "--model", bad, "--out", survey.parent / "out"])
    refused_untouched(args, [survey, bad], "bomb.npz: ", expected,
                      absent=(survey.parent / "out",))


HEADER_CASES = [
    ({"grid": "x"}, "model header field 'grid' must be a positive integer, got \"x\""),
    ({"target": [1]}, "model header field 'target' must be a JSON object, got [1]"),
    ({"image_size": {"height": "a", "width": 64}},
     "model header field 'image_size.height' must be a positive integer, got \"a\""),
    ({"mode": 5}, "model header field 'mode' must be one of none, greyworld, pixel, "
                  "attenuation, multiview, got 5"),
    ({"bin_edges": "abc"}, "model header field 'bin_edges' must be a list of at least 2 "
                           "increasing finite numbers, got \"abc\""),
    ({"samples": {"pixel_samples": [1, 2]}},
     "model header field 'samples.pixel_samples' must be a JSON object of numbers or nulls"),
    ({"survey": {"skipped": "all"}},
     "model header field 'survey.skipped' must be a list of strings, got \"all\""),
    ({"survey": {"range_units": 3}},
     "model header field 'survey.range_units' must be a string, got 3"),
    ({"selection": {"chosen": "pixel", "scored": True, "raw": {"held_out": {"mean": 0.1}},
                    "candidates": {"pixel": {"structure": "high"}}}},
     "model header field 'selection.candidates.pixel.structure' must be a finite number"),
    ({"exposure": {"gains": {"img_0000": -1}}},
     "model header field 'exposure.gains.img_0000' must be a positive finite number, got -1"),
    ({"arrays": {"pixel_mean": {"shape": "big", "dtype": "float32"}}},
     "model header field 'arrays.pixel_mean.shape' must be a list of at most 4"),
    ({"arrays": {"pixel_mean": {"shape": [48, 64, 3], "dtype": "object"}}},
     "model header field 'arrays.pixel_mean.dtype' must be a numeric dtype name"),
]


@pytest.mark.parametrize("command", ["inspect", "report", "correct"])
@pytest.mark.parametrize(("change", "expected"), HEADER_CASES,
                         ids=[",".join(c) for c, _ in HEADER_CASES])
def test_model_header_field_of_the_wrong_type(survey, model, change, expected, command):
    entries = _entries(model)
    header = _header(entries)
    for key, value in change.items():
        if key == "arrays":
            header["arrays"].update(value)
        else:
            header[key] = value
    folder = survey.parent / "run"
    folder.mkdir()
    bad = _write_entries(folder / "model.npz", _with_header(entries, header))
    (folder / "metrics.json").write_text('{"raw": {}}\n')
    args = {"inspect": ["inspect", bad], "report": ["report", folder],
            "correct": ["correct", survey, "--model", bad, "--out", survey.parent / "out"]}
    refused_untouched(args[command], [survey, folder], "run/model.npz: ", expected,
                      absent=(survey.parent / "out", folder / "report"))


# --------------------------------------------------------------------------------------------
# Memory: every bomb case again, in a subprocess under a 2 GB address-space limit
# --------------------------------------------------------------------------------------------

_UNDER_LIMIT = r"""
import json, resource, sys
limit = 2 << 30
resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
from typer.testing import CliRunner
from seacolour.cli import app
runner = CliRunner()
try:  # the limit bites: 3 GB cannot be had (else no case below would show anything)
    import numpy
    numpy.ones(3 << 30, numpy.uint8)
    print("canary: allocated 3 GB")
except MemoryError:
    print("canary: refused")
out = []
for args in json.loads(sys.argv[1]):
    result = runner.invoke(app, args)
    out.append([result.exit_code, result.output, type(result.exception).__name__])
print(json.dumps(out))
"""


@pytest.mark.slow
def test_bombs_stay_under_2gb(small_sim, small_pixel_model, odd_png, tmp_path):
    """Declared-size images and range maps, odd sizes under --max-pixels, a 3 GB tail,
    model bombs (through inspect, correct and report): all within 2 GB of address space,
    which a 3 GB allocation in the same process is shown to exceed (a normal check, fit,
    correct and report of this survey pass under the same limit)."""
    from seacolour.pipeline import run_survey

    model = Path(shutil.copy(small_pixel_model, tmp_path / "model.npz"))
    cases: list[tuple[list[str], int, str]] = []
    for name, make in (("tiff", _bomb_tiff), ("png", _bomb_png)):
        root = tmp_path / name / "survey"
        shutil.copytree(small_sim.survey, root)
        bad = f"{make(root)}: declares"
        cases.append((["check", root], 1, bad))
        cases.append((["fit", root, "--mode", "pixel"], 1, bad))
        cases.append((["correct", root, "--model", model, "--out", root.parent / "out"], 1,
                      bad))
    for stem in ("img_0000", VICTIM):  # a real 9000x9000 image: 972 MB as float32 RGB
        root = tmp_path / f"odd-{stem}" / "survey"
        shutil.copytree(small_sim.survey, root)
        (root / "images" / f"{stem}.png").write_bytes(odd_png)
        cases.append((["check", root], 1, f"{stem}.png is 9000x9000"))
        for args in _survey_stages(root, model).values():
            cases.append((args, 1, f"{stem}.png: image is 9000x9000"))
        for args in _set_stages(small_sim.survey, root / "images", root.parent).values():
            cases.append((args, 1, f"{stem}.png: image is 9000x9000 but its camera"))
    odd_ranges = tmp_path / "odd-ranges" / "survey"
    shutil.copytree(small_sim.survey, odd_ranges)
    (odd_ranges / "ranges" / f"{VICTIM}.tif").unlink()
    sparse_npy(odd_ranges / "ranges" / f"{VICTIM}.npy", *ODD)  # 648 MB declared float64
    for args in [["check", odd_ranges], *_survey_stages(odd_ranges, model).values()]:
        cases.append((args, 1, f"{VICTIM}.npy: range map is 9000x9000"))
    obj = tmp_path / "obj" / "survey"  # an OBJ mesh with a 3 GB NUL tail (trimesh reads it all)
    shutil.copytree(small_sim.survey, obj)
    mesh_as_obj(obj)
    _with_tail(obj / "mesh.obj", (obj / "mesh.obj").stat().st_size + (3 << 30))
    cases.append((["check", obj], 1, "mesh.obj: not a text OBJ file"))
    run = tmp_path / "run"
    run_survey(small_sim.survey, run, mode="pixel", report=False)
    reported = tmp_path / "odd-run"
    shutil.copytree(run, reported)
    (reported / "images" / "img_0000.png").write_bytes(odd_png)
    cases.append((["report", reported, "--survey", small_sim.survey], 0, ""))
    tail = tmp_path / "tail" / "survey"
    shutil.copytree(small_sim.survey, tail)
    _with_tail(tail / "images" / f"{VICTIM}.png", 3 << 30)
    cases += [(["check", tail], 0, ""), (["fit", tail, "--mode", "pixel"], 0, ""),
              (["correct", tail, "--model", model, "--out", tmp_path / "out"], 0, "")]
    for k, bomb in enumerate(MODEL_BOMBS):
        folder = tmp_path / f"model{k}"
        folder.mkdir()
        bad, expected = bomb(Path(shutil.copy(model, folder / "model.npz")))
        cases.append((["inspect", bad], 1, expected))
        cases.append((["correct", tail, "--model", bad, "--out", folder / "out"], 1, expected))
        bombed = folder / "run"
        shutil.copytree(run, bombed)
        shutil.copy(bad, bombed / "model.npz")
        cases.append((["report", bombed], 1, expected))
    args = [["-q", *map(str, a)] for a, _, _ in cases]
    proc = subprocess.run([sys.executable, "-c", _UNDER_LIMIT, json.dumps(args)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.splitlines()[0] == "canary: refused", proc.stdout[:200]
    results = json.loads(proc.stdout.splitlines()[-1])
    for (command, code, text), (exit_code, output, exc) in zip(cases, results, strict=True):
        assert "Traceback" not in output and "MemoryError" not in output, (command, output)
        assert exit_code == code, (command, exit_code, output, exc)
        assert exc in ("NoneType", "SystemExit"), (command, exc, output)
        if code:
            lines = [line for line in output.splitlines() if line.strip()]
            assert len(lines) == 1 and text in lines[0], (command, output)
