"""Every public function and class of the geometry package has a doctested Examples section.

pytest runs the examples themselves (``--doctest-modules`` on ``src/seacolour`` in
pyproject.toml); this checks that they exist, so a new geometry function cannot go without.
"""

from __future__ import annotations

import doctest
import importlib
import pkgutil

import pytest

import seacolour.geometry

MODULES = sorted(f"seacolour.geometry.{info.name}"
                 for info in pkgutil.iter_modules(seacolour.geometry.__path__))
# Plain data, not operations: a constant, a type alias, and the result record of RayCaster.cast
# (its example shows it).
WITHOUT_EXAMPLES = {"ENGINES", "RANGE_TOLERANCE", "ImageLoader", "Hits"}


def test_the_geometry_modules_are_found():
    assert {"seacolour.geometry.raster", "seacolour.geometry.visibility",
            "seacolour.geometry.sampling"} <= set(MODULES)


@pytest.mark.parametrize("name", MODULES)
def test_every_module_has_examples(name):
    module = importlib.import_module(name)
    finder = doctest.DocTestFinder()
    assert any(test.examples for test in finder.find(module)), f"{name} has no examples"


@pytest.mark.parametrize("name", sorted(set(seacolour.geometry.__all__) - WITHOUT_EXAMPLES))
def test_every_public_name_has_examples(name):
    doc = getattr(seacolour.geometry, name).__doc__ or ""
    assert "\n    Examples\n    --------\n" in doc and ">>> " in doc, name
