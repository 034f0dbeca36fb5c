"""A corpus of malformed inputs, driven through the CLI in-process.

Every case must stop with a non-zero exit code (1 for bad input, 2 for a flag value typer
refuses), one line naming the offending file or argument and the problem, no traceback, no
output written and every input file left exactly as it was (path, size, mtime, sha256).

Not covered here on purpose: truncated or corrupt image files in fit/correct (skipped with
a warning by default, an error with --strict) and the --scheduler option.
"""

from __future__ import annotations

import inspect
import json
import shutil
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from helpers import SMALL_N_IMAGES, one_line, snapshot
from helpers import SMALL_SIZE as SIZE  # width, height of the simulated survey
from seacolour.cli import app
from seacolour.survey import write_range

runner = CliRunner()

STEMS = [f"img_{k:04d}" for k in range(SMALL_N_IMAGES)]

# The survey and the pixel-mode model the cases damage are conftest's ``survey`` and
# ``model`` fixtures: private copies of one small simulated survey.


def refusal(args, *expected):
    """A run that must fail with exit code 1 and one line holding every ``expected`` text."""
    return [str(a) for a in args], 1, expected


def usage(args, option):
    """A run that typer must refuse as a usage error (exit code 2) on ``option``."""
    return [str(a) for a in args], 2, (f"Invalid value for '{option}'",)


# --------------------------------------------------------------------------------------------
# Building blocks of the cases
# --------------------------------------------------------------------------------------------

def _replace_image(root: Path, name: str, write) -> str:
    """Replace images/img_0002.png by ``images/<name>`` written by ``write(path)``."""
    (root / "images" / "img_0002.png").unlink()
    path = root / "images" / name
    write(path)
    return name


def _tiff(array, **kwargs):
    import tifffile

    return lambda path: tifffile.imwrite(path, array, **kwargs)


def _png_1bit(path: Path) -> None:
    """A 1-bit greyscale PNG (OpenCV cannot write one)."""
    width, height = SIZE

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))

    rows = (b"\x00" + b"\xaa" * ((width + 7) // 8)) * height
    header = struct.pack(">IIBBBBB", width, height, 1, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header)
                     + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))


def _grey_png(path: Path) -> None:
    import cv2

    cv2.imwrite(str(path), np.full(SIZE[::-1], 100, np.uint8))


def _set_range(root: Path, stem: str, array: np.ndarray, suffix: str = ".tif") -> str:
    """Replace ``ranges/<stem>.tif`` by ``array`` saved as ``ranges/<stem><suffix>``."""
    (root / "ranges" / f"{stem}.tif").unlink()
    path = root / "ranges" / f"{stem}{suffix}"
    if suffix == ".npy":
        np.save(path, array)
    else:
        write_range(path, array)
    return path.name


def _commands(root: Path, model: Path, *names: str) -> list[list]:
    """The command lines of ``names`` on the survey ``root``; outputs go beside it."""
    tmp = root.parent
    table = {
        "check": ["check", root],
        "fit": ["fit", root],
        "ranges": ["ranges", root],
        "evaluate": ["evaluate", root, "--images", root / "images", "--json",
                     tmp / "metrics.json"],
        "texture": ["texture", root, "--images", root / "images", "--out", tmp / "t.ply"],
        "texture-obj": ["texture", root, "--images", root / "images", "--out", tmp / "t.obj"],
        "consistency": ["consistency", root, "--images", root / "images", "--out",
                        tmp / "maps"],
        "correct": ["correct", root, "--model", model, "--out", tmp / "out"],
        "run": ["run", root, "--out", tmp / "run"],
        "sfm": ["sfm", root],
    }
    return [table[name] for name in names]


def _all(root, model, names, *expected):
    return [refusal(args, *expected) for args in _commands(root, model, *names)]


def _rename_in_model(root: Path, names: dict[str, str]) -> None:
    path = root / "sfm" / "images.txt"
    text = path.read_text()
    for old, new in names.items():
        assert old in text
        text = text.replace(old, new)
    path.write_text(text)


def _rewrite_header(src: Path, dst: Path, **changes) -> Path:
    with np.load(src, allow_pickle=False) as npz:
        entries = {name: npz[name] for name in npz.files}
    header = json.loads(str(entries["header"][()]))
    header.update(changes)
    entries["header"] = np.array(json.dumps(header))
    np.savez(dst, **entries)
    return dst


def _vertices_only_ply(path: Path, vertices: np.ndarray) -> None:
    head = ("ply\nformat ascii 1.0\n"
            f"element vertex {len(vertices)}\n"
            "property float x\nproperty float y\nproperty float z\nend_header\n")
    path.write_text(head + "".join(f"{x} {y} {z}\n" for x, y, z in vertices))


def _read_vertices(path: Path) -> np.ndarray:
    from seacolour.sfm.mesh import read_mesh

    return read_mesh(path)[0]


# --------------------------------------------------------------------------------------------
# The cases: each takes (survey, model), may break them, and returns the runs to check
# --------------------------------------------------------------------------------------------

IMAGE_COMMANDS = ("check", "fit", "evaluate")


def image_1bit_grey_png(root, model):
    name = _replace_image(root, "img_0002.png", _png_1bit)
    return _all(root, model, IMAGE_COMMANDS, f"{name}: single-channel image; pass its Bayer")


def image_grey_png_in_rgb_survey(root, model):
    name = _replace_image(root, "img_0002.png", _grey_png)
    return _all(root, model, IMAGE_COMMANDS, f"{name}: single-channel image; pass its Bayer")


def image_uint32_tiff(root, model):
    name = _replace_image(root, "img_0002.tif",
                          _tiff(np.ones((*SIZE[::-1], 3), np.uint32), photometric="rgb"))
    return _all(root, model, IMAGE_COMMANDS, f"{name}: unsupported image dtype uint32")


def image_int32_tiff(root, model):
    name = _replace_image(root, "img_0002.tif",
                          _tiff(np.ones((*SIZE[::-1], 3), np.int32), photometric="rgb"))
    return _all(root, model, IMAGE_COMMANDS, f"{name}: unsupported image dtype int32")


def image_int16_tiff(root, model):
    name = _replace_image(root, "img_0002.tif",
                          _tiff(np.ones((*SIZE[::-1], 3), np.int16), photometric="rgb"))
    return _all(root, model, IMAGE_COMMANDS, f"{name}: unsupported image dtype int16")


def image_bool_rgb_tiff(root, model):
    name = _replace_image(root, "img_0002.tif",
                          _tiff(np.ones((*SIZE[::-1], 3), bool), photometric="rgb"))
    return _all(root, model, IMAGE_COMMANDS, f"{name}: unsupported image dtype bool")


def image_float64_above_one(root, model):
    # float64 TIFFs in [0, 1] are accepted; values outside are not clipped but refused.
    name = _replace_image(root, "img_0002.tif",
                          _tiff(np.full((*SIZE[::-1], 3), 3.0), photometric="rgb"))
    return _all(root, model, IMAGE_COMMANDS,
                f"{name}: float image values must be finite and in [0, 1]")


def image_float32_nan(root, model):
    name = _replace_image(root, "img_0002.tif",
                          _tiff(np.full((*SIZE[::-1], 3), np.nan, np.float32),
                                photometric="rgb"))
    return _all(root, model, IMAGE_COMMANDS,
                f"{name}: float image values must be finite and in [0, 1]")


def image_two_channels(root, model):
    name = _replace_image(root, "img_0002.tif",
                          _tiff(np.ones((*SIZE[::-1], 2), np.uint8), photometric="minisblack",
                                planarconfig="contig"))
    return _all(root, model, IMAGE_COMMANDS,
                f"{name}: unsupported channel count (array shape 48x64x2)")


def image_16bit_beyond_bit_depth(root, model):
    return [refusal([*args, "--bit-depth", "12"], "img_0000.png: value",
                    "does not fit --bit-depth 12 (max 4095)")
            for args in _commands(root, model, "check", "fit", "correct")]


def image_8bit_with_bit_depth(root, model):
    import cv2

    cv2.imwrite(str(root / "images" / "img_0000.png"), np.full((*SIZE[::-1], 3), 9, np.uint8))
    return [refusal([*args, "--bit-depth", "12"],
                    "img_0000.png: 8-bit image but --bit-depth 12 was given")
            for args in _commands(root, model, "check", "fit")]


def image_rgb_with_bayer(root, model):
    return [refusal([*args, "--bayer", "RGGB"],
                    "img_0000.png: --bayer given but the image already has colour channels")
            for args in _commands(root, model, "check", "fit")]


def image_1bit_tiff_as_bayer(root, model, make_tiny_survey):
    # A survey of single-channel Bayer mosaics where one is a 1-bit (bilevel) TIFF.
    import tifffile

    raw = make_tiny_survey(root.parent / "raw")
    for k, mosaic in enumerate((np.full((6, 8), 7, np.uint8), np.ones((6, 8), bool))):
        (raw / "images" / f"s{k}.png").unlink()
        tifffile.imwrite(raw / "images" / f"s{k}.tif", mosaic)
    # The tiny survey has no sfm/: fit the paper's mode without exposure normalisation, so
    # --mode auto's "no sfm/ model" warning does not join the one error line.
    paper = {"check": [], "fit": ["--mode", "attenuation", "--exposure", "off"]}
    return [refusal([cmd, raw, "--bayer", "RGGB", *paper[cmd]],
                    "s1.tif: Bayer mosaic must be 8- or 16-bit integers, got bool")
            for cmd in ("check", "fit")]


def range_negative(root, model):
    name = _set_range(root, "img_0003", np.full(SIZE[::-1], -2.0))
    return _all(root, model, ("check", "fit", "evaluate", "texture", "consistency", "run"),
                f"{name}: range map has negative values")


def range_minus_inf(root, model):
    name = _set_range(root, "img_0003", np.full(SIZE[::-1], -np.inf))
    return _all(root, model, ("check", "fit", "evaluate", "texture"),
                f"{name}: range map has negative values")


def range_other_size(root, model):
    name = _set_range(root, "img_0003", np.full((47, 64), 2.0))
    return (_all(root, model, ("check", "fit", "run"),
                 f"{name}: range map is 64x47 but image img_0003.png is 64x48")
            + _all(root, model, ("evaluate", "texture", "consistency"),
                   f"{name}: range map is 64x47 but its camera is 64x48"))


def range_three_channels(root, model):
    name = _set_range(root, "img_0003", np.ones((*SIZE[::-1], 3), np.float32), ".npy")
    return _all(root, model, ("check", "fit", "evaluate", "texture"),
                f"{name}: range map must have one channel, got array shape 48x64x3")


def range_one_dimensional(root, model):
    name = _set_range(root, "img_0003", np.ones(SIZE[0], np.float32), ".npy")
    return _all(root, model, ("check", "fit"),
                f"{name}: range map must have one channel, got array shape 64")


def range_integer_dtype(root, model):
    name = _set_range(root, "img_0003", np.full(SIZE[::-1], 2, np.int16), ".npy")
    return _all(root, model, ("check", "fit", "evaluate"),
                f"{name}: range map must hold float metres, got dtype int16")


def _unknown_everywhere(root: Path) -> None:
    # NaN and +inf both mean "unknown" by the contract.
    for k, stem in enumerate(STEMS):
        write_range(root / "ranges" / f"{stem}.tif",
                    np.full(SIZE[::-1], np.nan if k % 2 else np.inf, np.float32))


def range_unknown_everywhere(root, model):
    _unknown_everywhere(root)
    return (_all(root, model, ("evaluate",), "images: no surface point was seen by at least 3")
            + _all(root, model, ("consistency",), "images: no vertex of",
                   "mesh.ply was seen by at least 3")
            + _all(root, model, ("texture", "texture-obj"), "images: none of the 6 images sees",
                   "mesh.ply", "nothing written"))


def range_unknown_everywhere_fit(root, model):
    _unknown_everywhere(root)
    # The paper's range-dependent mode needs known ranges (--mode auto would fall back).
    return [refusal([*args, "--mode", "attenuation"], "/ranges", "no known")
            for args in _commands(root, model, "fit")]


def range_other_size_correct(root, model):
    # The last image's range map, one worker: the earlier images are corrected first.
    name = _set_range(root, "img_0005", np.full((47, 64), 2.0))
    return [refusal([*args, "--workers", "1"],
                    f"{name}: range map is 64x47 but image img_0005.png is 64x48")
            for args in _commands(root, model, "correct")]


def survey_folder_empty(root, model):
    shutil.rmtree(root)
    root.mkdir()
    return _all(root, model, ("check", "fit", "ranges", "sfm", "evaluate", "texture",
                              "consistency", "correct", "run"),
                "survey: no images/ folder")


def survey_folder_missing(root, model):
    shutil.rmtree(root)
    return _all(root, model, ("check", "fit", "ranges", "evaluate", "correct"),
                "survey: survey folder does not exist")


def images_folder_empty(root, model):
    shutil.rmtree(root / "images")
    (root / "images").mkdir()
    return _all(root, model, ("check", "fit", "ranges", "sfm", "evaluate", "texture",
                              "consistency", "correct", "run"),
                "images: no images (.png, .tif")


def images_option_empty(root, model):
    empty = root.parent / "empty"
    empty.mkdir()
    return [refusal(["texture", root, "--images", empty, "--out", root.parent / "t.ply"],
                    "empty: no images (.png"),
            refusal(["evaluate", root, "--images", empty], "empty: no images (.png"),
            refusal(["consistency", root, "--images", empty, "--out", root.parent / "maps"],
                    "empty: no images (.png")]


def images_option_missing(root, model):
    gone = root.parent / "gone"
    return [refusal(["texture", root, "--images", gone, "--out", root.parent / "t.ply"],
                    "gone: images folder does not exist"),
            refusal(["evaluate", root, "--images", gone], "gone: images folder does not exist")]


def images_option_matching_no_view(root, model):
    other = root.parent / "other"
    other.mkdir()
    shutil.copy(root / "images" / "img_0000.png", other / "unrelated.png")
    return [refusal(["texture", root, "--images", other, "--out", root.parent / "t.ply"],
                    "other: no image matches a view of the SfM model"),
            refusal(["evaluate", root, "--images", other],
                    "other: no image matches a view of the SfM model")]


def model_of_other_image_size(root, model, make_tiny_survey):
    from seacolour.pipeline import fit_survey

    other = fit_survey(make_tiny_survey(root.parent / "other"), mode="pixel",
                       out=root.parent / "other.npz")
    return [refusal(["correct", root, "--model", other, "--out", root.parent / "out"],
                    "other.npz: the model is for 8x6 images (width x height) but these "
                    "images are 64x48")]


def model_future_version(root, model):
    future = _rewrite_header(model, root.parent / "future.npz", version=2)
    return [refusal(["correct", root, "--model", future, "--out", root.parent / "out"],
                    "future.npz: unsupported model file version 2"),
            refusal(["inspect", future], "future.npz: unsupported model file version 2")]


def model_other_format(root, model):
    other = _rewrite_header(model, root.parent / "other.npz", format="someone-else")
    return [refusal(["correct", root, "--model", other, "--out", root.parent / "out"],
                    "other.npz: not a seacolour model file (format 'someone-else'"),
            refusal(["inspect", other], "other.npz: not a seacolour model file")]


def model_text_file(root, model):
    text = root.parent / "notes.npz"
    text.write_text("this is not a model\n")
    return [refusal(["correct", root, "--model", text, "--out", root.parent / "out"],
                    "notes.npz: corrupt or unreadable model file (not an .npz archive)"),
            refusal(["inspect", text], "notes.npz: corrupt or unreadable model file "
                                       "(not an .npz archive)")]


def model_is_an_image(root, model):
    image = root / "images" / "img_0000.png"
    return [refusal(["correct", root, "--model", image, "--out", root.parent / "out"],
                    "img_0000.png: corrupt or unreadable model file (not an .npz archive)")]


def model_npz_without_header(root, model):
    plain = root.parent / "plain.npz"
    np.savez(plain, pixel_mean=np.zeros((48, 64, 3), np.float32))
    return [refusal(["correct", root, "--model", plain, "--out", root.parent / "out"],
                    "plain.npz: corrupt or unreadable model file (no header entry)"),
            refusal(["inspect", plain], "plain.npz: corrupt or unreadable model file")]


def model_missing(root, model):
    return [refusal(["correct", root, "--model", root.parent / "nope.npz", "--out",
                     root.parent / "out"], "nope.npz: no such model file")]


def model_is_a_folder(root, model):
    run = root.parent / "run"
    run.mkdir()
    shutil.copy(model, run / "model.npz")
    empty = root.parent / "empty"
    empty.mkdir()
    out = ["--out", root.parent / "out"]
    return [refusal(["correct", root, "--model", run, *out],
                    "run: is a folder, not a model file; did you mean", "run/model.npz?"),
            refusal(["correct", root, "--model", empty, *out],
                    "empty: is a folder, not a model file")]


def model_not_a_model_in_run_folder(root, model):
    run = root.parent / "run"
    run.mkdir()
    (run / "metrics.json").write_text('{"raw": {}}\n')
    (run / "model.npz").write_text("not a model\n")
    return [refusal(["report", run], "run/model.npz: corrupt or unreadable model file")]


def sfm_matches_no_image(root, model):
    _rename_in_model(root, {f"{stem}.png": f"ghost_{stem}.png" for stem in STEMS})
    expected = "sfm: none of its 6 image names ('ghost_img_0000.png'"
    no_view = "images: no image matches a view of the SfM model"
    shutil.rmtree(root / "ranges")
    return ([refusal(["ranges", root], expected, "matches a file in"),
             refusal(["ranges", root, "--method", "points"], expected)]
            + _all(root, model, ("evaluate", "texture", "consistency"), no_view))


def mesh_without_faces_ranges(root, model):
    _vertices_only_ply(root / "mesh.ply", _read_vertices(root / "mesh.ply")[::50])
    shutil.rmtree(root / "ranges")
    return [refusal(["ranges", root], "mesh.ply: mesh has no faces")]


def mesh_without_faces(root, model):
    _vertices_only_ply(root / "mesh.ply", _read_vertices(root / "mesh.ply")[::50])
    return _all(root, model, ("texture", "texture-obj", "evaluate", "consistency"),
                "mesh.ply: mesh has no faces")


def mesh_of_zero_area(root, model):
    (root / "mesh.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
        "end_header\n0 0 0\n0 0 0\n0 0 0\n3 0 1 2\n")
    return _all(root, model, ("texture", "texture-obj", "evaluate", "consistency"),
                "mesh.ply:", "zero surface area")


def mesh_option_missing(root, model):
    nope = root.parent / "nope.ply"
    return [refusal(["texture", root, "--images", root / "images", "--out",
                     root.parent / "t.ply", "--mesh", nope], "nope.ply: no such mesh file"),
            refusal(["ranges", root, "--mesh", nope, "--overwrite"],
                    "nope.ply: no such mesh file")]


# Absurd flag values, per command.

def _without_sfm(root: Path) -> Path:
    shutil.rmtree(root / "sfm")
    shutil.rmtree(root / "ranges")
    (root / "mesh.ply").unlink()
    return root


def simulate_values(root, model):
    new = root.parent / "new"
    small = ["--n-images", "2", "--size", "16x12"]
    return [refusal(["simulate", new, "--n-images", "0"],
                    "n_images must be an integer from 2 to 100000, got 0"),
            refusal(["simulate", new, "--n-images", "-3"], "n_images must be", "got -3"),
            refusal(["simulate", new, "--size", "0x0"],
                    "size must be two integers from 8 to 8192 (width, height), got (0, 0)"),
            refusal(["simulate", new, "--size", "64x-48"], "got (64, -48)"),
            refusal(["simulate", new, "--size", "abc"],
                    "--size must look like WIDTHxHEIGHT (e.g. 340x256), got 'abc'"),
            refusal(["simulate", new, "--size", "64x48x3"], "--size must look like"),
            usage(["simulate", new, "--preset", "magic", *small], "--preset"),
            usage(["simulate", new, "--n-images", "many"], "--n-images")]


def fit_values(root, model):
    fit = ["fit", root]
    return [usage([*fit, "--bins", "0"], "--bins"),
            usage([*fit, "--bins", "100000"], "--bins"),
            usage([*fit, "--grid", "0"], "--grid"),
            usage([*fit, "--grid", "1000"], "--grid"),
            usage([*fit, "--sample", "-1"], "--sample"),
            usage([*fit, "--workers", "0"], "--workers"),
            usage([*fit, "--bit-depth", "4"], "--bit-depth"),
            usage([*fit, "--target-mean", "2"], "--target-mean"),
            usage([*fit, "--target-mean", "-0.1"], "--target-mean"),
            usage([*fit, "--target-mean", "nan"], "--target-mean"),
            refusal([*fit, "--target-std", "-1"], "target_std must be finite and > 0, got -1.0"),
            refusal([*fit, "--target-std", "0"], "target_std must be finite and > 0, got 0.0"),
            usage([*fit, "--target-std", "inf"], "--target-std"),
            usage([*fit, "--target-std", "0.9"], "--target-std"),
            usage([*fit, "--mode", "magic"], "--mode"),
            usage([*fit, "--bayer", "XYZW"], "--bayer")]


def correct_values(root, model):
    correct = ["correct", root, "--model", model]
    out = ["--out", root.parent / "out"]
    return [usage([*correct, *out, "--workers", "0"], "--workers"),
            usage([*correct, *out, "--format", "bmp"], "--format"),
            refusal([*correct, "--out", root / "images"],
                    "images: refusing to write corrected images into an input folder")]


def run_values(root, model):
    run = ["run", root, "--out", root.parent / "run"]
    return [usage([*run, "--bins", "0"], "--bins"),
            usage([*run, "--grid", "0"], "--grid"),
            usage([*run, "--sample", "-1"], "--sample"),
            usage([*run, "--workers", "0"], "--workers"),
            usage([*run, "--target-mean", "2"], "--target-mean"),
            refusal([*run, "--target-std", "-1"], "target_std must be finite and > 0"),
            usage([*run, "--mode", "magic"], "--mode")]


def run_format(root, model):
    return [usage(["run", root, "--out", root.parent / "run", "--format", "bmp"], "--format")]


def ranges_values(root, model):
    shutil.rmtree(root / "ranges")  # so a value let through would write range maps
    ranges = ["ranges", root]
    return [*(refusal([*ranges, "--scale", value], f"scale must be a positive number, got "
                                                   f"{float(value)!r}")
              for value in ("-1", "0", "nan", "inf")),
            usage([*ranges, "--workers", "0"], "--workers"),
            usage([*ranges, "--method", "magic"], "--method"),
            usage([*ranges, "--engine", "magic"], "--engine"),
            usage([*ranges, "--build-mesh", "magic"], "--build-mesh")]


def sfm_values(root, model):
    sfm = ["sfm", _without_sfm(root)]
    pinhole = [*sfm, "--camera-model", "PINHOLE", "--intrinsics"]
    return [usage([*sfm, "--overlap", "0"], "--overlap"),
            usage([*sfm, "--max-features", "0"], "--max-features"),
            usage([*sfm, "--workers", "0"], "--workers"),
            usage([*sfm, "--matcher", "magic"], "--matcher"),
            refusal([*sfm, "--camera-model", "MAGIC"],
                    "unsupported camera model 'MAGIC' (not a COLMAP camera model)"),
            refusal([*sfm, "--intrinsics", "a,b"],
                    "--intrinsics must be numbers separated by commas or a COLMAP model "
                    "folder, got 'a,b'"),
            refusal([*pinhole, "1,2"], "intrinsics: camera model PINHOLE takes 4 parameters, "
                                       "got 2"),
            refusal([*pinhole, "-50,50,32,24"],
                    "intrinsics: focal length of PINHOLE must be positive, got -50, 50"),
            refusal([*pinhole, "50,nan,32,24"],
                    "intrinsics: parameters of PINHOLE must be finite"),
            refusal([*sfm, "--scale-from", "baseline=-1"],
                    "scale_from baseline must be positive, got 'baseline=-1'"),
            refusal([*sfm, "--vocab-tree", root.parent / "vocab.bin"],
                    "vocab.bin: no such vocabulary tree file"),
            usage([*sfm, "--mesh", "magic"], "--mesh")]


def texture_values(root, model):
    texture = ["texture", root, "--images", root / "images"]
    out = ["--out", root.parent / "t.ply"]
    return [usage([*texture, *out, "--max-views", "0"], "--max-views"),
            refusal([*texture, *out, "--max-views", "1000"],
                    "max_views must be an integer from 1 to 255, got 1000"),
            refusal([*texture, "--out", root.parent / "t.xyz"],
                    "t.xyz: unsupported model format '.xyz' (supported: .ply, .obj, .glb)")]


def consistency_values(root, model):
    out = ["--out", root.parent / "maps"]
    return [usage(["consistency", root, "--images", root / "images", *out, "--min-views",
                   "1"], "--min-views"),
            refusal(["consistency", root, "--images", f"bad name={root / 'images'}", *out],
                    "image set name 'bad name' must be letters, digits")]


def evaluate_values(root, model):
    evaluate = ["evaluate", root, "--images", root / "images", "--json",
                root.parent / "metrics.json"]
    return [usage([*evaluate, "--points", "0"], "--points"),
            usage([*evaluate, "--points", "-5"], "--points"),
            usage([*evaluate, "--points", "100000000"], "--points"),
            usage([*evaluate, "--bit-depth", "17"], "--bit-depth")]


def check_values(root, model):
    return [usage(["check", root, "--bit-depth", "40"], "--bit-depth"),
            usage(["check", root, "--bayer", "RGGX"], "--bayer")]


# These fit in auto mode or run several commands, seconds each: in the slow tier.
SLOW_CASES = {"range_unknown_everywhere", "fit_values"}
CASES = [pytest.param(func, id=func.__name__,
                      marks=[pytest.mark.slow] if func.__name__ in SLOW_CASES else [])
         for func in (
    image_1bit_grey_png, image_grey_png_in_rgb_survey, image_uint32_tiff, image_int32_tiff,
    image_int16_tiff, image_bool_rgb_tiff, image_float64_above_one, image_float32_nan,
    image_two_channels,
    image_16bit_beyond_bit_depth, image_8bit_with_bit_depth, image_rgb_with_bayer,
    image_1bit_tiff_as_bayer,
    range_negative, range_minus_inf, range_other_size, range_three_channels,
    range_one_dimensional, range_integer_dtype, range_unknown_everywhere,
    survey_folder_empty, survey_folder_missing, images_folder_empty, images_option_empty,
    images_option_missing, images_option_matching_no_view,
    model_of_other_image_size, model_future_version, model_other_format, model_text_file,
    model_is_an_image, model_npz_without_header, model_missing,
    model_not_a_model_in_run_folder, model_is_a_folder,
    sfm_matches_no_image,
    mesh_without_faces_ranges, mesh_without_faces, mesh_of_zero_area, mesh_option_missing,
    simulate_values, fit_values, correct_values, run_values, ranges_values, sfm_values,
    texture_values, consistency_values, evaluate_values, check_values,
    range_unknown_everywhere_fit, range_other_size_correct, run_format,
)]


@pytest.mark.parametrize("case", CASES)
def test_bad_input_is_one_line_and_touches_nothing(case, survey, model, make_tiny_survey):
    extra = (make_tiny_survey,) if "make_tiny_survey" in inspect.signature(case).parameters \
        else ()
    runs = case(survey, model, *extra)
    assert runs
    before = snapshot(survey.parent)
    for argv, code, expected in runs:
        result = runner.invoke(app, ["-q", *argv])
        one_line(result, *expected, code=code)
        assert snapshot(survey.parent) == before, argv


# --------------------------------------------------------------------------------------------
# Partial input by design: warned about (or skipped), not refused
# --------------------------------------------------------------------------------------------

def test_one_unknown_range_map_is_allowed(survey):
    # By the contract NaN (and 0, inf) mean "unknown": a map with no known pixel is valid.
    write_range(survey / "ranges" / "img_0002.tif", np.full(SIZE[::-1], np.nan))
    result = runner.invoke(app, ["-q", "check", str(survey)])
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["-q", "fit", str(survey), "--mode", "pixel"])
    assert result.exit_code == 0, result.output


def test_partial_model_overlap_warns_and_continues(survey):
    """sfm/ names images that images/ lacks, and images/ holds files the model lacks."""
    _rename_in_model(survey, {"img_0000.png": "ghost_0000.png",
                              "img_0001.png": "ghost_0001.png"})
    shutil.rmtree(survey / "ranges")
    before = snapshot(survey)

    result = runner.invoke(app, ["-q", "ranges", str(survey)])
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())  # rich wraps the warning
    assert "4 range maps written" in text
    assert "2 images are not in the model and got no range map: img_0000.png, " \
           "img_0001.png" in text
    assert "2 images of the model have no file in images/ (ignored): ghost_0000.png, " \
           "ghost_0001.png" in text
    after = snapshot(survey)
    new = sorted(set(after) - set(before))
    assert [p for p in new if not p.startswith("seacolour")] == [
        "ranges", *(f"ranges/img_{k:04d}.tif" for k in range(2, 6))]  # none for img_0000/1
    assert {k: v for k, v in after.items() if k in before} == before  # inputs untouched

    metrics = survey.parent / "metrics.json"
    result = runner.invoke(app, ["-q", "evaluate", str(survey), "--images",
                                 str(survey / "images"), "--json", str(metrics)])
    assert result.exit_code == 0, result.output
    assert json.loads(metrics.read_text())["images"] == 4  # the views with an image
    assert snapshot(survey) == after
