"""The folders' layout (``seacolour.layout``): every name in one place, used by the stages.

A survey's paths (``Survey.ranges_dir`` ...) and a run folder's (``RunLayout``) are given by
the layout; a run writes exactly where its layout says; the layout imports nothing of
seacolour (so the report reads a run folder without importing the pipeline).
"""

from __future__ import annotations

import ast
import doctest
from pathlib import Path

import numpy as np
import pytest

import seacolour.layout
from seacolour.layout import MESH_NAMES, RUN_INPUTS, RunLayout, SurveyLayout
from seacolour.pipeline import run_survey
from seacolour.survey import discover_survey, write_image


def test_the_layout_examples_run():
    result = doctest.testmod(seacolour.layout)
    assert result.attempted >= 2 and result.failed == 0


def test_the_layout_imports_nothing_of_seacolour():
    tree = ast.parse(Path(seacolour.layout.__file__).read_text())
    imported = [alias.name for node in ast.walk(tree) if isinstance(node, ast.Import)
                for alias in node.names]
    imported += [node.module or "" for node in ast.walk(tree)
                 if isinstance(node, ast.ImportFrom)]
    assert imported and not [name for name in imported if name.startswith("seacolour")]


def test_a_survey_s_paths_are_its_layout_s(tmp_path):
    root = tmp_path / "dive"
    write_image(root / "images" / "a.png", np.full((4, 6, 3), 0.5, np.float32), "png16")
    found = discover_survey(root)
    assert found.layout == SurveyLayout.of(root)
    assert (found.images_dir, found.ranges_dir, found.sfm_dir, found.mesh_path,
            found.work_dir) == (root / "images", root / "ranges", root / "sfm",
                                root / "mesh.ply", root / "seacolour")
    assert found.sfm is None and found.mesh is None  # the paths exist or not: no matter
    (root / "mesh.obj").write_text("")
    assert discover_survey(root).mesh == root / "mesh.obj"
    (root / "mesh.ply").write_text("")
    assert discover_survey(root).mesh == root / MESH_NAMES[0] == root / "mesh.ply"


def test_a_run_without_metrics_writes_where_its_layout_says(survey, tmp_path):
    out = tmp_path / "run"
    result = run_survey(survey, out, mode="pixel", compare=True, evaluate=False)
    layout = RunLayout.of(out)
    assert (result.model, result.images) == (layout.model, layout.images)
    assert result.compared == {mode: layout.compared(mode) for mode in ("greyworld",
                                                                        "attenuation")}
    assert layout.journal.is_file() and layout.model.is_file()
    assert all(any(folder.iterdir()) for folder in (layout.images, *result.compared.values()))
    assert {path.name for path in out.iterdir()} == {layout.journal.name, layout.model.name,
                                                      layout.images.name, layout.compare.name}


@pytest.mark.slow
def test_a_run_writes_where_its_layout_says(survey, tmp_path):
    out = tmp_path / "run"
    result = run_survey(survey, out, mode="pixel", compare=True)
    layout = RunLayout.of(out)
    assert (result.model, result.images, result.metrics_file, result.consistency,
            result.texture, result.report) == (
        layout.model, layout.images, layout.metrics, layout.consistency, layout.texture,
        layout.report)
    assert result.compared == {mode: layout.compared(mode) for mode in ("greyworld",
                                                                        "attenuation")}
    assert all(path.parent == layout.plots for path in result.plots.values())
    for path in (layout.journal, layout.model, layout.metrics, layout.texture, layout.report):
        assert path.is_file(), path
    for folder in (layout.images, *result.compared.values(), layout.plots,
                   layout.consistency):
        assert any(folder.iterdir()), folder
    # nothing else at the top of the run folder: every name the run writes is the layout's
    names = {path.name for path in out.iterdir()}
    assert names == {layout.journal.name, layout.report_dir.name, *RUN_INPUTS}
