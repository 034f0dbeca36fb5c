"""Geometry has a home: the stages use :mod:`seacolour.geometry`, not each other's helpers.

Before issue #15, visibility and sampling lived in ``evaluate``, culling and footprints in
``texture`` and ray casting in ``ranges``: texture imported evaluate, consistency imported
texture, multiview borrowed ``texture._clean_footprint`` and the simulator imported the
ranges stage. These tests read each module's imports from its source (all of them, in
functions too) and hold the new layering.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import seacolour

PACKAGE = Path(seacolour.__file__).resolve().parent


def imported(module: str) -> set[str]:
    """Every ``seacolour`` module or name a module imports, as dotted names."""
    path = PACKAGE.joinpath(*module.split(".")[1:])
    path = path / "__init__.py" if path.is_dir() else path.with_suffix(".py")
    names = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names |= {f"{node.module}.{alias.name}" for alias in node.names}
    return {name for name in names if name.split(".")[0] == "seacolour"}


def imports_from(module: str, other: str) -> list[str]:
    return sorted(n for n in imported(module) if n == other or n.startswith(other + "."))


# (stage, a stage it must not import): what issue #15 moved into seacolour.geometry.
FORBIDDEN = [
    ("seacolour.texture", "seacolour.evaluate"),
    ("seacolour.consistency", "seacolour.texture"),
    ("seacolour.multiview", "seacolour.texture"),
    ("seacolour.multiview", "seacolour.evaluate"),
    ("seacolour.simulate.render", "seacolour.ranges"),
    ("seacolour.simulate.writer", "seacolour.ranges"),
    ("seacolour.sfm.reconstruct", "seacolour.ranges"),
    # The per-point sums sit below both metrics, so the tracks do not import the mesh metric.
    ("seacolour.correspondence", "seacolour.evaluate"),
    # The survey's errors sit below its readers, so the metadata does not import them.
    ("seacolour.survey.encoding", "seacolour.survey.io"),
]


@pytest.mark.parametrize(("module", "other"), FORBIDDEN)
def test_a_stage_does_not_import_another_for_geometry(module, other):
    assert imports_from(module, other) == []


@pytest.mark.parametrize("module", ["seacolour.evaluate", "seacolour.texture",
                                    "seacolour.consistency", "seacolour.multiview",
                                    "seacolour.ranges", "seacolour.simulate.render"])
def test_the_stages_take_their_geometry_from_the_geometry_package(module):
    assert imports_from(module, "seacolour.geometry")


@pytest.mark.parametrize("module", [f"seacolour.geometry.{p.stem}"
                                    for p in sorted((PACKAGE / "geometry").glob("*.py"))])
def test_geometry_imports_no_stage(module):
    # Below every stage: only the SfM model and mesh types, checks, errors and progress.
    allowed = ("seacolour.geometry", "seacolour.sfm.mesh", "seacolour.sfm.model",
               "seacolour.checks", "seacolour.errors", "seacolour.progress")
    assert [n for n in imported(module) if not n.startswith(allowed)] == []


def test_the_check_sees_an_import():
    # The checks above can fail: the helper does see the imports that used to be there.
    assert imports_from("seacolour.texture", "seacolour.geometry")
    assert "seacolour.geometry.clean_footprint" in imported("seacolour.multiview")
