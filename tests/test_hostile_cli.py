"""Hostile input that gave wrong answers, tracebacks or unclear messages (issue 14, CLI side).

Every refused case goes through the CLI in process: exit code 1 (2 for a flag value typer
refuses), one line ``error: ...`` naming the input and the problem, no traceback, no output
written and every input exactly as it was. Also: malformed meshes get the same line from
every command that loads a mesh, choice flags are usage errors listed in --help, ``-v``
shows the traceback of an unexpected error, and plots draw empty or constant data.
"""

from __future__ import annotations

import re
import shutil
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from helpers import SMALL_SIZE as SIZE  # width, height
from helpers import invoke, mesh_as_obj, one_line, refused, snapshot
from seacolour.cli import app

runner = CliRunner()

# ``survey`` (conftest) is a private copy of a 6-image 64x48 simulated survey (images,
# ranges, sfm/, mesh.ply): tests damage it. ``refused(survey.parent, args, ...)``: nothing
# beside it changes either (inputs untouched, nothing written).


def _write_ascii_ply(path: Path, vertices, faces) -> None:
    head = ("ply\nformat ascii 1.0\n"
            f"element vertex {len(vertices)}\n"
            "property float x\nproperty float y\nproperty float z\n"
            f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    path.write_text(head + "".join(f"{x} {y} {z}\n" for x, y, z in vertices)
                    + "".join(f"3 {a} {b} {c}\n" for a, b, c in faces))


def _mesh_commands(root: Path) -> list[list]:
    """Every command that loads the survey's mesh; outputs beside the survey."""
    tmp = root.parent
    return [["check", root],
            ["ranges", root, "--overwrite"],
            ["texture", root, "--images", root / "images", "--out", tmp / "t.ply"],
            ["evaluate", root, "--images", root / "images", "--json", tmp / "m.json"],
            ["consistency", root, "--images", root / "images", "--out", tmp / "maps"],
            ["fit", root, "--mode", "multiview", "--out", tmp / "model.npz"]]


# --------------------------------------------------------------------------------------------
# 1. One mesh validation: the same line from every command
# --------------------------------------------------------------------------------------------

def _broken(kind: str, vertices: np.ndarray, faces: np.ndarray):
    if kind == "index_past_last_vertex":
        return vertices, np.vstack([faces, [[0, 1, len(vertices)]]])
    if kind == "negative_index":
        return vertices, np.vstack([faces, [[0, 1, -1]]])
    if kind == "nan_vertex":
        return np.vstack([vertices[:-1], [[np.nan, 0.0, 0.0]]]), faces
    if kind == "inf_vertex":
        return np.vstack([[[0.0, np.inf, 0.0]], vertices[1:]]), faces
    if kind == "zero_area":
        return np.zeros((3, 3)), np.array([[0, 1, 2]])
    raise AssertionError(kind)


MESH_PROBLEMS = {
    "index_past_last_vertex": ("mesh face", "indexes vertex 3000 but the mesh has 3000 "
                                            "vertices (0..2999)"),
    "negative_index": ("mesh face", "has a negative vertex index -1"),
    "nan_vertex": ("mesh vertex 2999 has a non-finite coordinate (nan, 0, 0)",),
    "inf_vertex": ("mesh vertex 0 has a non-finite coordinate (0, inf, 0)",),
    "zero_area": ("mesh has zero surface area",),
}


@pytest.mark.parametrize("kind", list(MESH_PROBLEMS))
def test_malformed_mesh_same_line_from_every_command(kind, survey):
    from seacolour.sfm.mesh import read_mesh

    vertices, faces = read_mesh(survey / "mesh.ply")
    vertices, faces = vertices[:3000], faces[(faces < 3000).all(axis=1)]
    _write_ascii_ply(survey / "mesh.ply", *_broken(kind, vertices, faces))
    lines = {refused(survey.parent, args, f"{survey / 'mesh.ply'}: ", *MESH_PROBLEMS[kind])
             for args in _mesh_commands(survey)}
    assert len(lines) == 1, lines  # the same line, word for word


def test_malformed_mesh_refused_by_run(survey):
    from seacolour.sfm.mesh import read_mesh

    vertices, faces = read_mesh(survey / "mesh.ply")
    _write_ascii_ply(survey / "mesh.ply", vertices[:100], [[0, 1, 100]])
    before = snapshot(survey)
    line = one_line(invoke(["run", survey, "--out", survey.parent / "run", "--mode",
                            "multiview"]))
    assert line == (f"error: {survey / 'mesh.ply'}: mesh face 0 indexes vertex 100 but the "
                    "mesh has 100 vertices (0..99)")
    assert snapshot(survey) == before


def test_validate_mesh_accepts_a_good_mesh_and_names_the_file(tmp_path):
    from seacolour.sfm.mesh import validate_mesh
    from seacolour.survey.io import SurveyError

    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    v, f = validate_mesh(vertices, np.array([[0, 1, 2]], np.int32), tmp_path / "m.ply")
    assert v.dtype == np.float64 and f.dtype == np.int64
    with pytest.raises(SurveyError, match=r"m\.ply: mesh has no faces"):
        validate_mesh(vertices, np.zeros((0, 3), np.int64), tmp_path / "m.ply")
    with pytest.raises(SurveyError, match="triangles of integer vertex indices"):
        validate_mesh(vertices, np.array([[0.0, 1.0, 2.0]]), tmp_path / "m.ply")


# --------------------------------------------------------------------------------------------
# 2. All-black / all-saturated images: no crash inside matplotlib
# --------------------------------------------------------------------------------------------

def _flatten_images(root: Path, value: int) -> None:
    import cv2

    for path in sorted((root / "images").glob("*.png")):
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        image[:] = value if image.dtype == np.uint8 else value * 257
        cv2.imwrite(str(path), image)


@pytest.mark.parametrize("value", [0, 255], ids=["black", "saturated"])
def test_constant_images_refused_by_consistency_and_evaluate(value, survey):
    _flatten_images(survey, value)
    expected = (f"{survey / 'images'}: all 6 images are constant (no spatial variance)",)
    refused(survey.parent, ["evaluate", survey, "--images", survey / "images", "--json",
                            survey.parent / "m.json"], *expected)
    refused(survey.parent, ["consistency", survey, "--images", survey / "images", "--out",
                            survey.parent / "maps"], *expected)


@pytest.mark.parametrize("value", [0, 255], ids=["black", "saturated"])
@pytest.mark.parametrize("report", ["--report", "--no-report"])
def test_constant_images_refused_by_run(value, report, survey):
    _flatten_images(survey, value)
    # refused by the raw images' metrics, the first step: before any model or image is
    # written (and long before a plot could meet the constant data)
    refused(survey.parent, ["run", survey, "--out", survey.parent / "run", "--mode", "pixel",
                            report],
            f"{survey / 'images'}: all 6 images are constant (no spatial variance)")
    mean = "0 / 0 / 0" if value == 0 else "1 / 1 / 1"
    refused(survey.parent, ["fit", survey, "--out", survey.parent / "m.npz"],
            f"{survey / 'images'}: every image is one constant value (mean R/G/B {mean}")


def test_nearly_constant_images_refused_by_run_before_the_fit(survey):
    """One barely lit pixel per image: the fit would take them, the metrics cannot; run
    refuses them before it fits or corrects anything."""
    import cv2

    for k, path in enumerate(sorted((survey / "images").glob("*.png"))):
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        image[:] = 0
        image[k, 2 * k] = 16
        cv2.imwrite(str(path), image)
    refused(survey.parent, ["run", survey, "--out", survey.parent / "run", "--mode", "pixel"],
            f"{survey / 'images'}: all 6 images are constant (no spatial variance)")


@pytest.mark.slow
def test_plots_draw_empty_and_constant_data():
    import matplotlib

    matplotlib.use("Agg")
    from seacolour.consistency import _regions_png
    from seacolour.exposure import ExposureFit
    from seacolour.plots import draw_exposure

    none = {"b": {"a": None}}
    regions = [{"size": s, "regions": 3, "lower_than": none, "relative_lower_than": none}
               for s in (0.5, 1.0)]
    for rows in (regions, []):
        assert _regions_png(rows, ["a", "b"]).startswith(b"\x89PNG")
    for gains in ({"a": 0.0, "b": 0.0}, {"a": np.nan, "b": 1.0}, {}):
        fig = draw_exposure(ExposureFit(gains=gains, source="correspondences"))
        fig.canvas.draw()  # the log axis is only evaluated when drawn


# --------------------------------------------------------------------------------------------
# 3. Ranges at any scale; --scale that would make them absurd
# --------------------------------------------------------------------------------------------

def test_ranges_of_one_tiny_value_are_fitted(survey):
    from seacolour.survey import write_range

    for path in sorted((survey / "ranges").glob("*.tif")):
        write_range(path, np.full(SIZE[::-1], 1e-4, np.float32))
    out = survey.parent / "model.npz"
    result = invoke(["fit", survey, "--mode", "attenuation", "--out", out])
    assert result.exit_code == 0, result.output
    assert "edges must be" not in result.output
    assert out.is_file()


def test_range_bin_edges_are_scale_free():
    from seacolour.stats import range_bin_edges

    for value in (1e-4, 2.0, 3e5):
        edges = range_bin_edges([np.full((4, 4), value)], bins=4)
        assert edges[0] > 0 and edges[0] < value < edges[-1]
        assert np.allclose(edges / value, range_bin_edges([np.full((4, 4), 1.0)], bins=4))


@pytest.mark.parametrize(("scale", "text"), [
    ("1e39", "scale 1e+39 makes the ranges up to"),
    ("1e7", "scale 1e+07 makes the ranges up to"),
    ("1e-12", "scale 1e-12 makes every range below"),
])
def test_ranges_scale_outside_sane_bounds_refused(scale, text, survey):
    shutil.rmtree(survey / "ranges")  # so that a scale let through would write range maps
    line = refused(survey.parent, ["ranges", survey, "--scale", scale], text)
    assert "pass the metres per model unit" in line


# --------------------------------------------------------------------------------------------
# 4. A constant corrected image set scores worst or is refused
# --------------------------------------------------------------------------------------------

def test_constant_corrected_set_refused_by_evaluate(survey):
    from seacolour.survey import write_image

    flat = survey.parent / "flat"
    for path in sorted((survey / "images").glob("*.png")):
        write_image(flat / path.name, np.full((*SIZE[::-1], 3), 0.5))
    refused(survey.parent, ["evaluate", survey, "--images", flat],
            f"{flat}: all 6 images are constant (no spatial variance); a constant image set "
            "cannot be scored")


def test_one_constant_image_in_a_set_is_warned_about(survey, tmp_path):
    from seacolour.survey import write_image

    corrected = tmp_path / "corrected"
    shutil.copytree(survey / "images", corrected)
    write_image(corrected / "img_0003.png", np.full((*SIZE[::-1], 3), 0.5))
    result = invoke(["evaluate", survey, "--images", corrected])
    assert result.exit_code == 0, result.output
    assert "1 of 6 images are constant" in " ".join(result.output.split())


# --------------------------------------------------------------------------------------------
# 5. COLMAP text models: file and line; no native lines on stderr
# --------------------------------------------------------------------------------------------

def _edit_line(path: Path, number: int, edit) -> None:
    lines = path.read_text().splitlines()
    lines[number - 1] = edit(lines[number - 1])
    path.write_text("\n".join(lines) + "\n")


COLMAP_CASES = {
    "image_line_short": ("images.txt", 4, lambda s: " ".join(s.split()[:5]),
                         "line 4: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got 5 "
                         "fields"),
    "image_pose_text": ("images.txt", 4, lambda s: " ".join(["1", "abc", *s.split()[2:]]),
                        "line 4: pose value 'abc' is not a number"),
    "image_unknown_camera": ("images.txt", 4,
                             lambda s: " ".join([*s.split()[:8], "9", *s.split()[9:]]),
                             "line 4: camera 9 is not in cameras.txt"),
    "camera_line_short": ("cameras.txt", 3, lambda s: " ".join(s.split()[:3]),
                          "line 3: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[], got 3"),
    "camera_width_text": ("cameras.txt", 3, lambda s: s.replace(" 64 ", " sixty ", 1),
                          "line 3: CAMERA_ID, WIDTH and HEIGHT must be positive integers"),
    "point_line_short": ("points3D.txt", 3, lambda s: " ".join(s.split()[:5]),
                         "line 3: expected POINT3D_ID X Y Z R G B ERROR"),
    "point_track_unknown_image": ("points3D.txt", 3, lambda s: s + " 99 0",
                                  "line 3: track names image 99, which is not in images.txt"),
}


@pytest.mark.parametrize("case", list(COLMAP_CASES))
def test_corrupt_colmap_text_model_names_file_and_line(case, survey):
    name, number, edit, text = COLMAP_CASES[case]
    _edit_line(survey / "sfm" / name, number, edit)
    for args in (["ranges", survey, "--overwrite"],
                 ["evaluate", survey, "--images", survey / "images"]):
        line = refused(survey.parent, args, f"{survey / 'sfm' / name}: {text}")
        assert "Check failed" not in line and ".cc:" not in line


def test_colmap_text_model_not_utf8(survey):
    (survey / "sfm" / "images.txt").write_bytes(b"\xff\xfe\x00garbage\x00" * 10)
    refused(survey.parent, ["ranges", survey, "--overwrite"],
            f"{survey / 'sfm' / 'images.txt'}: not a text file (byte 0 is not UTF-8)")


def test_truncated_colmap_binary_model_names_the_files(survey):
    import pycolmap

    sfm = survey / "sfm"
    pycolmap.Reconstruction(str(sfm)).write_binary(str(sfm))
    for name in ("cameras", "images", "points3D", "rigs", "frames"):
        (sfm / f"{name}.txt").unlink()
    data = (sfm / "images.bin").read_bytes()
    (sfm / "images.bin").write_bytes(data[:len(data) // 2])
    line = refused(survey.parent, ["ranges", survey, "--overwrite"],
                   f"{sfm}: cannot read COLMAP model (corrupt or truncated model files: ",
                   "images.bin")
    assert "::" not in line


def _png_with_short_iccp(path: Path) -> None:
    """A valid PNG with a malformed iCCP chunk: libpng warns on stderr, the image decodes."""
    data = path.read_bytes()
    at = data.index(b"IDAT") - 4
    body = b"bad\x00\x00" + zlib.compress(b"not a profile")
    chunk = (struct.pack(">I", len(body)) + b"iCCP" + body
             + struct.pack(">I", zlib.crc32(b"iCCP" + body) & 0xFFFFFFFF))
    path.write_bytes(data[:at] + chunk + data[at:])


def _broken_range_offset(path: Path) -> None:
    """A range map TIFF whose first-page offset is garbage (tifffile logs a warning)."""
    data = bytearray(path.read_bytes())
    data[4:8] = b"\xff\xff\xff\x00"
    path.write_bytes(bytes(data))


def _check_in_subprocess(survey: Path) -> subprocess.CompletedProcess:
    # A subprocess: libpng writes to file descriptor 2, which CliRunner does not capture.
    return subprocess.run([sys.executable, "-m", "seacolour", "-q", "check", str(survey)],
                          capture_output=True, text=True, timeout=300)


@pytest.mark.slow
def test_no_native_or_library_lines_on_stderr(survey):
    """libpng's warnings (fd 2, from C) and tifffile's log lines never reach stderr."""
    _png_with_short_iccp(survey / "images" / "img_0002.png")
    done = _check_in_subprocess(survey)
    assert done.returncode == 0, done.stderr
    assert done.stderr == "", done.stderr  # libpng warned "iCCP: too short" here
    _broken_range_offset(survey / "ranges" / "img_0004.tif")
    done = _check_in_subprocess(survey)
    assert done.returncode == 1, done.stderr
    assert done.stderr.splitlines() == [
        f"error: {survey / 'ranges' / 'img_0004.tif'}: corrupt or unreadable TIFF (index 0 "
        "out of range(0))"], done.stderr  # tifffile logged "invalid offset to first page"


@pytest.mark.slow
def test_no_colmap_lines_on_stderr(survey, tmp_path):
    """COLMAP's glog lines (``E20261217 17:14:35.797629 ... sfm.cc:310] Failed to create any
    sparse model`` on 6 tiny images that do not match) never reach stderr: our warning and
    the one error line do."""
    images_only = tmp_path / "new"
    shutil.copytree(survey / "images", images_only / "images")
    done = subprocess.run([sys.executable, "-m", "seacolour", "-q", "sfm", str(images_only)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 1, done.stderr
    assert not re.search(r"^[IWEF]\d{4,8} \d\d:", done.stderr, re.M), done.stderr
    errors = [line for line in done.stderr.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and "images registered" in errors[0], done.stderr


def test_native_stderr_filter_relays_everything_else():
    code = ("import os, sys\n"
            "from seacolour.cli import native_stderr_filtered\n"
            "with native_stderr_filtered():\n"
            "    os.write(2, b'libpng warning: iCCP: too short\\n')\n"
            "    os.write(2, b'kept 1\\n')\n"
            "    print('kept 2', file=sys.stderr, flush=True)\n"
            "    os.write(2, b'partial')\n"
            "    os.write(2, b' line\\nW1217 11:30:00.123456 42 x.cc:1] glog\\n')\n"
            "    os.write(2, b'E20261217 17:14:35.797629 1405 sfm.cc:310] glog 0.7\\n')\n"
            "print('after', file=sys.stderr)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stderr.splitlines() == ["kept 1", "kept 2", "partial line", "after"]


# --------------------------------------------------------------------------------------------
# 6. Choice flags: usage errors (exit code 2), listed in --help
# --------------------------------------------------------------------------------------------

CHOICE_FLAGS = [
    (["fit", "{s}"], "--mode"), (["fit", "{s}"], "--exposure"), (["fit", "{s}"], "--bayer"),
    (["fit", "{s}"], "--scheduler"), (["run", "{s}", "--out", "{t}/run"], "--mode"),
    (["run", "{s}", "--out", "{t}/run"], "--format"),
    (["run", "{s}", "--out", "{t}/run"], "--output-encoding"),
    (["run", "{s}", "--out", "{t}/run"], "--exposure"),
    (["correct", "{s}", "--model", "{t}/m.npz", "--out", "{t}/out"], "--format"),
    (["correct", "{s}", "--model", "{t}/m.npz", "--out", "{t}/out"], "--output-encoding"),
    (["correct", "{s}", "--model", "{t}/m.npz", "--out", "{t}/out"], "--scheduler"),
    (["check", "{s}"], "--bayer"), (["ranges", "{s}"], "--method"),
    (["ranges", "{s}"], "--engine"), (["ranges", "{s}"], "--build-mesh"),
    (["ranges", "{s}"], "--scheduler"), (["sfm", "{s}"], "--matcher"), (["sfm", "{s}"], "--mesh"),
    (["simulate", "{t}/new"], "--preset"), (["texture", "{s}", "--images", "{s}/images",
                                             "--out", "{t}/t.ply"], "--scheduler"),
    (["fit", "{s}"], "--lighting"), (["run", "{s}", "--out", "{t}/run"], "--lighting"),
    (["run", "{s}", "--out", "{t}/run"], "--scheduler"), (["sfm", "{s}"], "--scheduler"),
    (["run", "{s}", "--out", "{t}/run"], "--bayer"),
    (["correct", "{s}", "--model", "{t}/m.npz", "--out", "{t}/out"], "--bayer"),
    (["evaluate", "{s}", "--images", "{s}/images"], "--bayer"),
    (["consistency", "{s}", "--images", "{s}/images", "--out", "{t}/maps"], "--bayer"),
    (["report", "{t}/run"], "--bayer"), (["sfm", "{s}"], "--bayer"),
]


@pytest.mark.parametrize(("args", "flag"), CHOICE_FLAGS,
                         ids=[f"{a[0]}{f}" for a, f in CHOICE_FLAGS])
def test_choice_flag_bad_value_is_a_usage_error(args, flag, tmp_path):
    argv = [a.format(s=tmp_path / "survey", t=tmp_path) for a in args]
    result = invoke([*argv, flag, "bogus"])
    assert result.exit_code == 2, result.output
    assert f"Invalid value for '{flag}'" in result.output, result.output
    assert "Traceback" not in result.output
    assert list(tmp_path.iterdir()) == []  # nothing written


@pytest.mark.parametrize(("command", "flag", "choices"), [
    ("fit", "--mode", ("auto", "none", "greyworld", "pixel", "attenuation", "multiview")),
    ("run", "--format", ("png16", "tif16", "jpg8")),
    ("correct", "--output-encoding", ("srgb", "linear")),
    ("fit", "--exposure", ("exif", "tracks", "off")),
    ("ranges", "--engine", ("raster", "embree")),
    ("sfm", "--matcher", ("sequential", "exhaustive", "spatial")),
    ("fit", "--lighting", ("auto", "strobes", "sun", "both")),
])
def test_help_lists_the_choices(command, flag, choices):
    result = runner.invoke(app, [command, "--help"], env={"COLUMNS": "400"})
    assert result.exit_code == 0, result.output
    line = next(line for line in result.output.splitlines() if flag in line)
    for choice in choices:
        assert choice in line.lower(), (choice, line)


def test_lowercase_bayer_accepted(survey):
    # A Bayer pattern in lower case reaches the library as the pattern.
    result = invoke(["check", survey, "--bayer", "rggb"])
    assert one_line(result).endswith("--bayer given but the image already has colour "
                                      "channels")


def test_cli_choices_match_the_library():
    from seacolour import cli
    from seacolour.pipeline import EXPOSURE_SOURCES, FIT_MODES, OUTPUT_ENCODINGS, OUTPUT_FORMATS
    from seacolour.ranges import ENGINES, RANGE_METHODS
    from seacolour.scheduler import SCHEDULERS
    from seacolour.sfm.meshing import MESH_METHODS
    from seacolour.sfm.reconstruct import MATCHERS
    from seacolour.simulate.params import PRESETS
    from seacolour.survey.io import BAYER_PATTERNS

    assert cli.FIT_MODES == FIT_MODES
    assert cli.EXPOSURE_SOURCES == EXPOSURE_SOURCES
    assert set(cli.OUTPUT_FORMATS) == set(OUTPUT_FORMATS)
    assert set(cli.OUTPUT_ENCODINGS) == set(OUTPUT_ENCODINGS)
    assert cli.BAYER_PATTERNS == BAYER_PATTERNS
    assert cli.SCHEDULERS == SCHEDULERS
    assert set(cli.PRESETS) == set(PRESETS)
    assert cli.RANGE_METHODS == RANGE_METHODS
    assert cli.ENGINES == ENGINES
    assert cli.BUILD_MESH == ("auto", *MESH_METHODS)
    assert cli.MATCHERS == MATCHERS
    assert cli.SFM_MESH == ("auto", *MESH_METHODS, "none")


# --------------------------------------------------------------------------------------------
# 7. -v shows the traceback of an unexpected error; one line without it
# --------------------------------------------------------------------------------------------

def _explode(*args, **kwargs):
    return 1 / 0


def test_unexpected_error_one_line_and_traceback_with_verbose(survey, monkeypatch):
    import seacolour.pipeline

    monkeypatch.setattr(seacolour.pipeline, "fit_survey", _explode)
    line = one_line(invoke(["fit", survey]))
    assert line == ("error: unexpected ZeroDivisionError: division by zero (run with -v for "
                    "the traceback)")
    result = invoke(["-v", "fit", survey], quiet=False)
    assert result.exit_code == 1
    assert "Traceback" in result.output and "ZeroDivisionError" in result.output
    assert "_explode" in result.output  # the frame that raised
    assert result.output.rstrip().splitlines()[-1] == \
        "error: unexpected ZeroDivisionError: division by zero"


def test_bare_value_error_keeps_its_line_and_shows_traceback_with_verbose(survey,
                                                                          monkeypatch):
    import seacolour.pipeline

    def bare(*args, **kwargs):
        raise ValueError("operands could not be broadcast together")

    monkeypatch.setattr(seacolour.pipeline, "fit_survey", bare)
    assert one_line(invoke(["fit", survey])) == \
        "error: operands could not be broadcast together"
    result = invoke(["-v", "fit", survey], quiet=False)
    assert result.exit_code == 1 and "Traceback" in result.output


@pytest.mark.parametrize(("error", "expected"), [
    (PermissionError(13, "Permission denied", "/data/survey/images/a.png"),
     "error: /data/survey/images/a.png: Permission denied"),
    (OSError(18, "Invalid cross-device link", "/a/x", None, "/b/x"),
     "error: /a/x: Invalid cross-device link (/b/x)"),
    (NotADirectoryError(20, "Not a directory", b"/raw/\xff"),
     "error: /raw/\\xff: Not a directory"),
])
def test_an_os_error_names_its_path_first_without_errno(survey, monkeypatch, error, expected):
    import seacolour.pipeline

    def fails(*args, **kwargs):
        raise error

    monkeypatch.setattr(seacolour.pipeline, "fit_survey", fails)
    line = one_line(invoke(["fit", survey]))
    assert line == expected and "Errno" not in line


def test_input_errors_stay_one_line_with_verbose(survey):
    from seacolour.errors import SeacolourError, is_input_error
    from seacolour.survey.io import SurveyError, WriteError

    assert issubclass(SurveyError, SeacolourError) and issubclass(SeacolourError, ValueError)
    assert is_input_error(SurveyError("x")) and is_input_error(WriteError(28, "x"))
    assert is_input_error(FileNotFoundError(2, "x"))
    assert not is_input_error(ValueError("x")) and not is_input_error(ZeroDivisionError())
    shutil.rmtree(survey / "images")
    result = invoke(["-v", "check", survey], quiet=False)
    assert result.exit_code == 1
    assert "Traceback" not in result.output
    assert result.output.strip().splitlines()[-1].startswith(
        f"error: {survey}: no images/ folder")


# --------------------------------------------------------------------------------------------
# 8. Duplicate image set names; camera size mismatch names the file
# --------------------------------------------------------------------------------------------

def test_consistency_duplicate_set_name_refused(survey, tmp_path):
    other = tmp_path / "other"
    shutil.copytree(survey / "images", other)
    out = ["--out", survey.parent / "maps"]
    refused(survey.parent, ["consistency", survey, "--images", f"a={survey / 'images'}",
                            "--images", f"a={other}", *out],
            "--images: image set name 'a' given twice")
    # Named after their folders, two sets called "images" collide the same way.
    (tmp_path / "run" / "images").parent.mkdir()
    shutil.copytree(survey / "images", tmp_path / "run" / "images")
    refused(survey.parent, ["consistency", survey, "--images", survey / "images", "--images",
                            tmp_path / "run" / "images", *out],
            "image set name 'images' given twice")
    refused(survey.parent, ["consistency", survey, "--images", "a=", *out],
            "--images 'a=': no folder")


def test_multiview_camera_size_mismatch_names_the_image(survey):
    cameras = survey / "sfm" / "cameras.txt"
    text = cameras.read_text()
    assert " PINHOLE 64 48 " in text
    cameras.write_text(text.replace(" PINHOLE 64 48 ", " PINHOLE 32 24 "))
    expected = (f"{survey / 'images' / 'img_0000.png'}: image is 64x48 but its camera in "
                f"{survey / 'sfm'} is 32x24")
    for mode in ("multiview", "auto"):
        refused(survey.parent, ["fit", survey, "--mode", mode, "--out", survey.parent / "m.npz"],
                expected)


# --------------------------------------------------------------------------------------------
# Found by an adversarial pass over the cases
# --------------------------------------------------------------------------------------------

def test_an_image_entry_that_is_no_regular_file_is_named(survey):
    import os

    target = survey / "images" / "img_0003.png"
    target.unlink()
    os.mkfifo(target)  # read, it would block; listed, it was dropped silently
    line = one_line(invoke(["check", survey]))  # (a snapshot would block on the FIFO)
    assert f"{target}: not a regular file" in line
    assert target.is_fifo() and not (survey / "seacolour").exists()
    target.unlink()
    target.symlink_to(survey / "images" / "missing.png")  # a broken link
    line = one_line(invoke(["fit", survey, "--mode", "pixel", "--out", survey.parent / "m.npz"]))
    assert f"{target}: not a regular file" in line and not (survey.parent / "m.npz").exists()


def test_a_negative_camera_width_names_the_line(survey):
    from seacolour.sfm import read_model

    text = survey.parent / "text"
    text.mkdir()
    read_model(survey / "sfm")  # binary or text: rewrite it as text with one bad camera
    import pycolmap

    rec = pycolmap.Reconstruction(str(survey / "sfm"))
    rec.write_text(str(text))
    lines = (text / "cameras.txt").read_text().splitlines()
    k = next(i for i, line in enumerate(lines) if line and not line.startswith("#"))
    parts = lines[k].split()
    parts[2] = f"-{parts[2]}"
    lines[k] = " ".join(parts)
    (text / "cameras.txt").write_text("\n".join(lines) + "\n")
    shutil.rmtree(survey / "sfm")
    shutil.copytree(text, survey / "sfm")
    refused(survey.parent, ["ranges", survey, "--overwrite"],
            f"{survey / 'sfm' / 'cameras.txt'}: line {k + 1}",
            "WIDTH and HEIGHT must be positive integers")


def test_an_output_that_is_no_regular_file_is_not_replaced(survey, tmp_path):
    import os

    fifo = tmp_path / "metrics.json"
    os.mkfifo(fifo)
    line = one_line(invoke(["evaluate", survey, "--images", survey / "images", "--json", fifo,
                            "--overwrite"]))
    assert f"{fifo}: exists and is not a regular file" in line
    assert fifo.is_fifo()


def test_an_image_set_needs_a_name_before_the_equals_sign(survey):
    refused(survey.parent, ["consistency", survey, "--images", f"={survey / 'images'}", "--out",
                            survey.parent / "maps"], "no set name before '='")


# --------------------------------------------------------------------------------------------
# Found by the audit of issue 14
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("folder", ["images", "ranges", "sfm"])
@pytest.mark.parametrize("kind", ["file", "looping link", "broken link"])
def test_a_contract_folder_that_is_no_folder_is_named(survey, folder, kind):
    """A file (or a dangling link) where images/, ranges/ or sfm/ belongs is named, not
    taken for a survey without range maps or without a model."""
    path = survey / folder
    shutil.rmtree(path)
    if kind == "file":
        path.write_text("not a folder")
        expected = f"{path}: exists and is not a folder"
    else:
        path.symlink_to(survey / "loop" if kind == "looping link" else survey / "gone")
        if kind == "looping link":
            (survey / "loop").symlink_to(path)
        expected = f"{path}: a broken or looping link, not a folder"
    for args in (["check", survey], ["fit", survey, "--mode", "greyworld", "--out",
                                     survey.parent / "m.npz"]):
        refused(survey.parent, args, expected)


def test_an_obj_mesh_that_is_no_text_is_named(survey):
    obj = mesh_as_obj(survey)
    assert invoke(["check", survey]).exit_code == 0
    text = obj.read_bytes()
    obj.write_bytes(text[:100] + b"\xff\xfe binary" + text[100:])
    for args in _mesh_commands(survey):
        if args[0] != "ranges":  # (ranges --overwrite would find the same)
            refused(survey.parent, args, f"{obj}: not a text OBJ file (byte 100 is not UTF-8)")
    obj.write_bytes(text)
    with open(obj, "ab") as f:  # a NUL tail: trimesh would read all of it into memory
        f.truncate(len(text) + (1 << 30))
    refused(survey.parent, ["check", survey], f"{obj}: not a text OBJ file (byte {len(text)} "
                                              "is NUL)")
