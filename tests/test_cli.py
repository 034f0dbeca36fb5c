"""The CLI, run in-process: one-line errors, exit codes, refusal to overwrite."""

import numpy as np
import pytest
from typer.testing import CliRunner

from seacolour import __version__
from seacolour.cli import app
from seacolour.survey import write_image, write_range

runner = CliRunner()


def test_version():
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0 and __version__ in result.output


def test_check_reports_a_valid_survey(tmp_path, make_tiny_survey):
    result = runner.invoke(app, ["-q", "check", str(make_tiny_survey(tmp_path))])
    assert result.exit_code == 0, result.output
    assert "2 images 8x6, 2 with range maps" in result.output


def test_check_error_is_one_line_naming_the_file(tmp_path, make_tiny_survey):
    root = make_tiny_survey(tmp_path)
    (root / "images" / "s1.png").write_bytes(b"\x89PNG\r\n\x1a\nbroken")
    result = runner.invoke(app, ["-q", "check", str(root)])
    assert result.exit_code == 1
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and "s1.png: corrupt or truncated PNG" in lines[0]
    assert "Traceback" not in result.output


def test_a_refusal_without_quiet_is_one_line_and_no_empty_progress_bar(tmp_path,
                                                                         make_tiny_survey):
    root = make_tiny_survey(tmp_path)
    model = tmp_path / "m.npz"
    assert runner.invoke(app, ["-q", "fit", str(root), "--mode", "greyworld", "--out",
                               str(model)]).exit_code == 0
    # no -q (bars only on a terminal); correct refuses before any work
    result = runner.invoke(app, ["correct", str(root), "--model", str(model), "--out",
                                 str(root / "images")])
    assert result.exit_code == 1
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and "into an input folder" in lines[0], result.output


def test_check_mixed_sizes(tmp_path, make_tiny_survey):
    result = runner.invoke(app, ["-q", "check", str(make_tiny_survey(tmp_path, ((8, 6), (6, 8))))])
    assert result.exit_code == 1 and "images differ in size" in result.output


def test_check_empty_folder(tmp_path):
    (tmp_path / "images").mkdir()
    result = runner.invoke(app, ["check", str(tmp_path)])
    assert result.exit_code == 1 and "no images" in result.output


def test_bad_flag_value_is_a_usage_error(tmp_path, make_tiny_survey):
    result = runner.invoke(app, ["check", str(make_tiny_survey(tmp_path)), "--bit-depth", "40"])
    assert result.exit_code == 2 and "Traceback" not in result.output


def test_simulate_fit_inspect_correct_in_process(tmp_path):
    survey = tmp_path / "s"
    result = runner.invoke(app, ["-q", "simulate", str(survey), "--n-images", "6",
                                 "--size", "80x60", "--seed", "2"])
    assert result.exit_code == 0, result.output
    assert len(list((survey / "images").glob("*.png"))) == 6
    assert (tmp_path / "s-truth" / "params.json").is_file()

    model = tmp_path / "m.npz"
    # the paper's attenuation fit and target (not --mode auto's pick nor the natural target)
    paper = ["--mode", "attenuation", "--target-mean", "0.5", "--target-std", "0.16",
             "--exposure", "off"]
    result = runner.invoke(app, ["-q", "fit", str(survey), "--out", str(model), "--grid", "8",
                                 *paper])
    assert result.exit_code == 0, result.output
    again = runner.invoke(app, ["-q", "fit", str(survey), "--out", str(model), *paper])
    assert again.exit_code == 1 and "exists; pass overwrite=True (--overwrite)" in again.output

    shown = runner.invoke(app, ["inspect", str(model)])
    assert shown.exit_code == 0, shown.output
    for text in ("mode: attenuation", "image size: 80x60", "grid stride: 8", "range bins: 32",
                 "fits per cell and channel", "a_star", "sigma_r", "metres",
                 "attenuation b on", "SfM track observations"):
        assert text in shown.output

    out = tmp_path / "corrected"
    result = runner.invoke(app, ["-q", "correct", str(survey), "--model", str(model),
                                 "--out", str(out), "--format", "tif16"])
    assert result.exit_code == 0, result.output
    assert len(list(out.glob("*.tif"))) == 6
    before = {p: p.stat().st_mtime_ns for p in out.glob("*.tif")}
    again = runner.invoke(app, ["-q", "correct", str(survey), "--model", str(model),
                                "--out", str(out), "--format", "tif16"])
    assert again.exit_code == 0, again.output  # the same job: kept, nothing redone
    assert {p: p.stat().st_mtime_ns for p in out.glob("*.tif")} == before
    other = tmp_path / "g.npz"
    assert runner.invoke(app, ["-q", "fit", str(survey), "--out", str(other), "--mode",
                               "greyworld"]).exit_code == 0
    refused = runner.invoke(app, ["-q", "correct", str(survey), "--model", str(other),
                                  "--out", str(out), "--format", "tif16"])
    assert refused.exit_code == 1 and "--overwrite" in refused.output


def test_inspect_rejects_a_file_that_is_not_a_model(tmp_path):
    bogus = tmp_path / "bogus.npz"
    np.savez(bogus, x=np.zeros(3))
    result = runner.invoke(app, ["inspect", str(bogus)])
    assert result.exit_code == 1 and "bogus.npz" in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_absurd_values_are_refused(tmp_path, make_tiny_survey):
    root = make_tiny_survey(tmp_path)
    for args in (["--bins", "0"], ["--target-std", "-1"], ["--mode", "magic"],
                 ["--grid", "0"]):
        result = runner.invoke(app, ["-q", "fit", str(root), *args])
        assert result.exit_code in (1, 2), (args, result.output)
        assert "Traceback" not in result.output
    assert not (root / "seacolour").exists()


def _truncate(root):
    path = root / "images" / "s1.png"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return "s1.png: corrupt or truncated PNG"


def _range_of_other_size(root):
    write_range(root / "ranges" / "s1.tif", np.full((5, 8), 2.0))
    return "s1.tif: range map is 8x5 but image s1.png is 8x6"


def _duplicate_stem(root):
    write_image(root / "images" / "s1.tif", np.zeros((6, 8, 3)), "tif16")
    return "duplicate stem 's1'"


def _negative_range(root):
    np.save(root / "ranges" / "s0.npy", np.full((6, 8), -1.0, np.float32))
    (root / "ranges" / "s0.tif").unlink()
    return "s0.npy: range map has negative values"


def _int_image(root):
    import tifffile

    (root / "images" / "s0.png").unlink()
    tifffile.imwrite(root / "images" / "s0.tif", np.ones((6, 8, 3), np.int32), photometric="rgb")
    return "s0.tif: unsupported image dtype int32"


@pytest.mark.parametrize("breaks", [_truncate, _range_of_other_size, _duplicate_stem,
                                    _negative_range, _int_image])
def test_bad_survey_is_one_line_and_writes_nothing(tmp_path, breaks, make_tiny_survey):
    root = make_tiny_survey(tmp_path / "survey")
    expected = breaks(root)
    before = sorted(p.relative_to(root) for p in root.rglob("*"))
    # --strict: an unreadable image is an error, not a skipped image. The tiny survey has no
    # sfm/: fit the paper's mode without exposure normalisation, so that --mode auto's
    # "no sfm/ model" warning does not join the one error line.
    fit = ["fit", str(root), "--strict", "--mode", "attenuation", "--exposure", "off"]
    for args in (fit, ["check", str(root)]):
        result = runner.invoke(app, ["-q", *args])
        assert result.exit_code == 1, result.output
        lines = result.output.strip().splitlines()
        assert len(lines) == 1 and expected in lines[0], result.output
    assert sorted(p.relative_to(root) for p in root.rglob("*")) == before


def test_an_unreadable_image_is_skipped_with_a_warning_unless_strict(tmp_path, make_tiny_survey):
    root = make_tiny_survey(tmp_path / "survey")
    expected = _truncate(root)
    result = runner.invoke(app, ["fit", str(root), "--mode", "pixel"])
    assert result.exit_code == 0, result.output
    assert "skipped an unreadable file" in result.output and "s1.png" in result.output
    shown = runner.invoke(app, ["inspect", str(root / "seacolour" / "model.npz")])
    assert "1 used for the statistics" in shown.output
    assert f"skipped (unreadable): {root / 'images' / 's1.png'}" in shown.output
    out = tmp_path / "out"
    result = runner.invoke(app, ["-q", "correct", str(root), "--model",
                                 str(root / "seacolour" / "model.npz"), "--out", str(out),
                                 "--strict"])
    assert result.exit_code == 1 and expected in result.output
    assert not (out / "s1.png").exists()
    # Mended, the same command resumes the stopped job (s0 may be done already).
    write_image(root / "images" / "s1.png", np.full((6, 8, 3), 0.25))
    result = runner.invoke(app, ["-q", "correct", str(root), "--model",
                                 str(root / "seacolour" / "model.npz"), "--out", str(out),
                                 "--strict"])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in out.glob("*.png")) == ["s0.png", "s1.png"]


@pytest.mark.slow
def test_ranges_from_the_simulated_model_and_mesh(sim_survey, tmp_path):
    import shutil

    from seacolour.survey import read_range

    root = tmp_path / "s"
    shutil.copytree(sim_survey.survey, root, ignore=shutil.ignore_patterns("ranges"))
    result = runner.invoke(app, ["ranges", str(root)])
    assert result.exit_code == 0, result.output
    assert "24 range maps written (mesh, engine raster), in metres" in result.output
    truth = read_range(sim_survey.truth / "ranges" / "img_0005.tif")
    np.testing.assert_allclose(read_range(root / "ranges" / "img_0005.tif"), truth, rtol=1e-4)
    again = runner.invoke(app, ["ranges", str(root)])  # the same job: nothing left to do
    assert again.exit_code == 0, again.output
    other = runner.invoke(app, ["ranges", str(root), "--method", "points"])
    assert other.exit_code == 1 and "not made by this same job" in other.output
    points = runner.invoke(app, ["-q", "ranges", str(root), "--method", "points",
                                 "--overwrite", "--scale", "2"])
    assert points.exit_code == 0, points.output


def test_sfm_refuses_a_bad_scale_source(sim_survey):
    result = runner.invoke(app, ["sfm", str(sim_survey.survey), "--scale-from", "gps=x"])
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert len(result.output.strip().splitlines()) == 1 and "scale" in result.output


@pytest.mark.slow
def test_texture_and_consistency_commands(sim_survey, tmp_path):
    survey = str(sim_survey.survey)
    out = tmp_path / "raw.ply"
    result = runner.invoke(app, ["-q", "texture", survey, "--images", f"{survey}/images",
                                 "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "textured model (vertex)" in result.output and out.is_file()
    again = runner.invoke(app, ["-q", "texture", survey, "--images", f"{survey}/images",
                                "--out", str(out)])
    assert again.exit_code == 1 and "overwrite" in again.output
    maps = tmp_path / "maps"
    result = runner.invoke(app, ["-q", "consistency", survey, "--images",
                                 f"raw={survey}/images", "--images",
                                 f"truth={sim_survey.truth}/albedo", "--out", str(maps)])
    assert result.exit_code == 0, result.output
    assert (maps / "consistency.json").is_file()
    assert len(list(maps.glob("*.png"))) >= 1 and len(list(maps.glob("*.ply"))) == 2


@pytest.mark.slow
def test_run_writes_the_report(sim_survey, tmp_path):
    out = tmp_path / "run"
    result = runner.invoke(app, ["-q", "run", str(sim_survey.survey), "--out", str(out),
                                 "--grid", "8"])
    assert result.exit_code == 0, result.output
    assert f"report: {out / 'report' / 'index.html'}" in result.output
    assert (out / "texture" / "model.ply").is_file()
    assert {p.name for p in (out / "plots").glob("*.png")} >= {"pixel_fits.png",
                                                               "parameter_maps.png"}
