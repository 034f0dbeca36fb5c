"""The public API: the lazy top-level namespace, the citation, docs/api.md, draw_* Figures."""

from __future__ import annotations

import ast
import dataclasses
import importlib
import io
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import seacolour
from helpers import SMALL_SIZE
from seacolour import plots

ROOT = Path(__file__).resolve().parents[1]
INIT = ROOT / "src" / "seacolour" / "__init__.py"
API_DOC = ROOT / "docs" / "api.md"

# The paper: authors and title as on its first page (the stored text of the paper lacks
# the author line), and where and when it appeared.
CITATION = ("Mitch Bryson", "Matthew Johnson-Roberson", "Oscar Pizarro", "Stefan B. Williams",
            "Colour-Consistent Structure-from-Motion Models using Underwater Imagery",
            "Robotics: Science and Systems VIII", "2012")


# --------------------------------------------------------------------------- namespace

def test_import_seacolour_loads_nothing_heavy():
    code = ("import json, sys, seacolour; "
            "print(json.dumps(sorted(m for m in sys.modules "
            "if m.split('.')[0] in ('seacolour', 'numba', 'dask', 'matplotlib', 'distributed'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=ROOT)
    # Not even a seacolour submodule: every public name is loaded on first access.
    assert json.loads(out.stdout) == ["seacolour"]


def test_a_public_name_loads_its_module_on_first_access():
    code = ("import sys, seacolour; assert 'seacolour.model' not in sys.modules; "
            "f = seacolour.load_model; "
            "import seacolour.model as m; assert f is m.load_model; "
            "assert 'load_model' in vars(seacolour); "  # cached: __getattr__ runs once
            "assert 'matplotlib' not in sys.modules; print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_every_public_name_is_its_modules_object():
    exports = seacolour._EXPORTS
    assert sorted(seacolour.__all__) == sorted([*exports, "__version__"])
    assert len(set(seacolour.__all__)) == len(seacolour.__all__)
    for name, module in exports.items():
        assert getattr(seacolour, name) is getattr(importlib.import_module(module), name), name
    for name in ("fit_survey", "correct_survey", "run_survey", "load_model", "save_model",
                 "correct_image", "read_image", "read_range", "discover_survey",
                 "simulate_survey", "evaluate_survey", "fit_attenuation", "draw_pixel_fits"):
        assert callable(getattr(seacolour, name)), name
    assert set(seacolour.__all__) <= set(dir(seacolour))
    assert {"plots", "survey", "cli"} <= set(dir(seacolour))


def test_submodules_are_attributes_and_unknown_names_fail():
    assert seacolour.stats is importlib.import_module("seacolour.stats")
    assert seacolour.survey.read_image is seacolour.read_image
    with pytest.raises(AttributeError, match="module 'seacolour' has no attribute 'nope'"):
        seacolour.nope  # noqa: B018
    assert not hasattr(seacolour, "_private")


def test_the_type_checking_imports_are_the_lazy_table():
    """Type checkers and IDEs see the ``if TYPE_CHECKING:`` imports; the runtime uses
    ``_EXPORTS``: they must name the same objects."""
    tree = ast.parse(INIT.read_text(encoding="utf-8"))
    blocks = [node for node in tree.body if isinstance(node, ast.If)
              and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING"]
    assert len(blocks) == 1
    imported = {}
    for node in blocks[0].body:
        assert isinstance(node, ast.ImportFrom)
        for alias in node.names:
            assert alias.asname is None
            imported[alias.name] = node.module
    assert imported == seacolour._EXPORTS


def test_the_citation_is_in_the_package_docstring_and_the_readme():
    doc = " ".join(seacolour.__doc__.split())
    readme = " ".join((ROOT / "README.md").read_text(encoding="utf-8").split())
    for part in CITATION:
        assert part in doc, part
        assert part in readme, part
    assert "docs/api.md" in readme


# --------------------------------------------------------------------------- docs/api.md

def _python_blocks(text: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```$", text, flags=re.S | re.M)


def test_python_blocks_are_found():
    blocks = _python_blocks("x\n```python\na = 1\n```\n```sh\nno\n```\n```python\nb = 2\n```\n")
    assert blocks == ["a = 1\n", "b = 2\n"]


@pytest.mark.slow  # simulates, fits, corrects, scores and draws: about 4 s of CPU
def test_the_api_example_runs(tmp_path, monkeypatch):
    """Every ``python`` block of docs/api.md, in order, in one namespace, in a fresh folder
    (the example simulates its own 12-image survey there)."""
    blocks = _python_blocks(API_DOC.read_text(encoding="utf-8"))
    assert len(blocks) >= 8
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": "api_md"}
    for k, block in enumerate(blocks):
        try:
            exec(compile(block, f"docs/api.md, block {k + 1}", "exec"), namespace)
        except Exception as error:  # name the block: the traceback points into a string
            raise AssertionError(f"docs/api.md block {k + 1} failed:\n{block}") from error
    # What the page claims, checked: a correction in memory, a better score, Figures.
    assert namespace["corrected"].shape == namespace["image"].shape
    assert namespace["corrected"].dtype == np.float32
    raw, ours = namespace["raw"], namespace["ours"]
    assert ours["inconsistency_index"]["mean"] < raw["inconsistency_index"]["mean"]
    from matplotlib.figure import Figure

    assert isinstance(namespace["fig"], Figure) and isinstance(namespace["maps"], Figure)
    assert (tmp_path / "before_after.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(list((tmp_path / "pixel-images").glob("*.png"))) == 12


# --------------------------------------------------------------------------- draw_* Figures

W, H = SMALL_SIZE  # the size of conftest's small survey


@pytest.fixture(scope="module")
def tiny(small_sim):
    """conftest's 6-image 64x48 survey (shared, read-only), its images in memory, and
    attenuation and pixel models fitted in memory (no pipeline: fast)."""
    survey = seacolour.discover_survey(small_sim.survey)
    images = [seacolour.load_item(item) for item in survey.items]
    edges = seacolour.range_bin_edges([r for _, r in images], bins=8)
    stats = seacolour.SurveyStats.empty(H, W, edges, grid=8)
    for image, ranges in images:
        seacolour.accumulate(stats, image, ranges)
    attenuation = seacolour.correction_params(stats, "attenuation", target_mean=0.5,
                                              target_std=0.16)
    pixel = seacolour.correction_params(stats, "pixel", target_mean=0.5, target_std=0.16)
    return survey, images, attenuation, pixel


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=plots._DPI)
    return buf.getvalue()


def _same_file(path: Path, fig) -> None:
    """``plot_X`` is ``draw_X`` and a save: the file holds exactly that Figure's PNG."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert data == _png(fig)


@pytest.mark.slow  # four 12-panel Figures rendered to PNG: about 9 s of CPU
def test_draw_pixel_fits(tiny, tmp_path):
    survey, _, params, _ = tiny
    samples = seacolour.sample_pixels(survey, [(32, 24), (5, 40)], workers=1)
    fig = seacolour.draw_pixel_fits(samples, params)
    assert len(fig.axes) == 2 * 3
    from_survey = seacolour.draw_pixel_fits(survey, params, pixels=[(32, 24), (5, 40)],
                                            workers=1)
    assert _png(from_survey) == _png(fig)
    assert len(seacolour.draw_pixel_fits(survey, params, workers=1).axes) == 4 * 3  # defaults
    with pytest.raises(ValueError, match="samples hold their own pixel locations"):
        seacolour.draw_pixel_fits(samples, params, pixels=[(1, 1)])
    out = plots.plot_pixel_fits(survey, params, tmp_path / "pf.png", pixels=[(32, 24), (5, 40)],
                                workers=1)
    _same_file(out, fig)


def test_draw_parameter_maps(tiny, tmp_path):
    _, _, attenuation, pixel = tiny
    fig = seacolour.draw_parameter_maps(attenuation)
    assert len(fig.axes) == 7 * 3 + 7  # 5 parameter rows, fit outcome, samples; colour bars
    assert "Attenuation parameters" in fig.get_suptitle()
    without = seacolour.draw_parameter_maps(pixel)
    assert len(without.axes) == 2 * 3 + 2
    assert "has no attenuation fit" in without.get_suptitle()
    path = seacolour.save_model(tmp_path / "m.npz", pixel)
    assert len(seacolour.draw_parameter_maps(path).axes) == 8  # a model file works too
    _same_file(plots.plot_parameter_maps(pixel, tmp_path / "pm.png"), without)


@pytest.mark.slow  # eight Figures rendered to PNG: about 3.5 s of CPU
def test_draw_before_after_and_histograms_from_folders_and_arrays(tiny, tmp_path):
    survey, images, params, _ = tiny
    stems = [survey.items[0].stem, survey.items[5].stem]
    raw = [images[0][0], images[5][0]]
    corrected = [seacolour.correct_image(im, r, params) for im, r in (images[0], images[5])]
    folder = tmp_path / "corrected"
    for stem, image in zip(stems, corrected, strict=True):
        seacolour.write_image(folder / f"{stem}.png", image)

    fig = seacolour.draw_before_after({"raw": survey.images_dir, "ours": folder}, stems)
    assert len(fig.axes) == 2 * 2
    _same_file(plots.plot_before_after({"raw": survey.images_dir, "ours": folder}, stems,
                                       tmp_path / "ba.png"), fig)
    # In memory: the raw set is the same pixels as the survey's files, so the same Figure.
    assert _png(seacolour.draw_before_after({"raw": raw, "ours": folder}, stems)) == _png(fig)
    assert len(seacolour.draw_before_after({"ours": corrected}, stems[:1] * 2).axes) == 2

    hist = seacolour.draw_histograms({"raw": survey.images_dir, "ours": folder}, stems, bins=16)
    assert len(hist.axes) == 2
    _same_file(plots.plot_histograms({"raw": survey.images_dir, "ours": folder}, stems,
                                     tmp_path / "hi.png", bins=16), hist)
    assert _png(seacolour.draw_histograms({"raw": np.stack(raw), "ours": folder}, stems,
                                          bins=16)) == _png(hist)


@pytest.mark.parametrize("images, match", [
    ([np.zeros((4, 5, 3))], r"image_sets\['x'\] holds 1 images for 2 stems"),
    ([np.zeros((4, 5))] * 2, r"image_sets\['x'\]\[0\] must be an \(H, W, 3\) numeric image"),
    ([], r"image_sets\['x'\] must be a folder or a non-empty list"),
    (42, r"image_sets\['x'\] must be a folder or a non-empty list"),
])
def test_draw_refuses_bad_images_in_memory(images, match):
    for draw in (seacolour.draw_before_after, seacolour.draw_histograms):
        with pytest.raises(ValueError, match=match):
            draw({"x": images}, ["a", "b"])


def test_draw_illumination(tiny, tmp_path):
    from seacolour.multiview import MultiviewFit, Rig

    _, _, _, pixel = tiny
    log_grid = np.random.default_rng(3).normal(0.0, 0.2, (4, 5, 3))
    calibration = MultiviewFit(H, W, np.array([0.4, 0.1, 0.08]), log_grid,
                               np.array([0.02, 0.05, 0.06]), 0.3, Rig.symmetric(0.4, 8.0, 2.0),
                               False, np.ones(3), np.ones(3), np.zeros(3), 1, 1)
    params = dataclasses.replace(pixel, multiview=calibration)
    fig = seacolour.draw_illumination(params)
    assert len(fig.axes) == 3 + 3  # a map and its colour bar per channel
    _same_file(plots.plot_illumination(params, tmp_path / "il.png"), fig)
    with pytest.raises(ValueError, match="no multiview calibration"):
        seacolour.draw_illumination(pixel)


def test_draw_exposure_is_public():
    from seacolour.exposure import ExposureFit

    fig = seacolour.draw_exposure(ExposureFit(gains={"a": 1.0, "b": 2.0}, source="exif"))
    assert len(fig.axes) == 1
