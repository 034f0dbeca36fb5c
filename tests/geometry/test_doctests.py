"""The Examples of the geometry package run as doctests (pytest does not collect doctests).

Each module of :mod:`seacolour.geometry` is handed to :func:`doctest.testmod`: a failing or
raising example fails that module's test, and every public function and class of the package
must have an Examples section for it to run.
"""

from __future__ import annotations

import doctest
import importlib
import pkgutil
import types

import pytest

import seacolour.geometry

MODULES = sorted(f"seacolour.geometry.{info.name}"
                 for info in pkgutil.iter_modules(seacolour.geometry.__path__))
# Plain data, not operations: a constant, a type alias, and the result record of RayCaster.cast
# (its example shows it).
WITHOUT_EXAMPLES = {"ENGINES", "RANGE_TOLERANCE", "ImageLoader", "Hits"}


def _run(module: types.ModuleType) -> doctest.TestResults:
    return doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE, report=False)


def test_the_geometry_modules_are_found():
    assert {"seacolour.geometry.raster", "seacolour.geometry.visibility",
            "seacolour.geometry.sampling"} <= set(MODULES)


@pytest.mark.parametrize("name", MODULES)
def test_examples_run(name):
    module = importlib.import_module(name)
    result = _run(module)
    assert result.attempted > 0, f"{name} has no examples"
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples of {name} failed"


@pytest.mark.parametrize("name", sorted(set(seacolour.geometry.__all__) - WITHOUT_EXAMPLES))
def test_every_public_name_has_examples(name):
    doc = getattr(seacolour.geometry, name).__doc__ or ""
    assert "\n    Examples\n    --------\n" in doc and ">>> " in doc, name


def test_a_wrong_example_fails():
    # The check above can fail: an example whose output is wrong counts as a failure.
    module = types.ModuleType("wrong")
    module.__doc__ = ">>> 1 + 1\n3\n"
    assert _run(module) == doctest.TestResults(failed=1, attempted=1)
