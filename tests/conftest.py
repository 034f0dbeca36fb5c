"""Shared fixtures: small simulated surveys, simulated once per test session.

Plain helpers for the tests of the one-line error contract (``snapshot``, ``one_line``,
``refused``, ``invoke``) are in ``tests/helpers.py``.
"""

from __future__ import annotations

import functools
import shutil
from pathlib import Path

import pytest
import typer.main
import typer.testing

from helpers import SMALL_N_IMAGES, SMALL_SIZE
from seacolour import fit_survey  # the public name: stable when the pipeline moves
from seacolour.simulate import SimulationResult, simulate_survey

SIM_N_IMAGES = 24
SIM_SIZE = (160, 120)

# typer's CliRunner builds the click command of the app anew on every ``invoke``, evaluating
# the annotations of every option of every command (about 40 ms of CPU for seacolour's CLI,
# more than most refused runs take themselves; hundreds of in-process runs in the fast
# tier). Built once per app instead: click commands hold no state between runs, and no
# test changes the app. (If typer renames the private name, runs are only slower again.)
if hasattr(typer.testing, "_get_command"):
    typer.testing._get_command = functools.cache(typer.main.get_command)


@pytest.fixture(scope="session")
def small_sim(tmp_path_factory) -> SimulationResult:
    """A 6-image, 64x48 survey (images, ranges, sfm/, mesh.ply), seed 0, and its truth.

    Read-only and shared by every test of a worker: tests that change it take the
    :func:`survey` copy.
    """
    out = tmp_path_factory.mktemp("small") / "survey"
    return simulate_survey(out, n_images=SMALL_N_IMAGES, size=SMALL_SIZE, seed=0)


@pytest.fixture(scope="session")
def small_pixel_model(small_sim, tmp_path_factory) -> Path:
    """A pixel-mode model of :func:`small_sim` (read-only, shared: copy it with :func:`model`)."""
    return fit_survey(small_sim.survey, mode="pixel",
                      out=tmp_path_factory.mktemp("small_model") / "model.npz")


@pytest.fixture
def survey(small_sim, tmp_path) -> Path:
    """A private copy of :func:`small_sim`'s survey, ``tmp_path / "survey"`` (tests may
    damage it). Modules with a survey of their own define a ``survey`` fixture of theirs."""
    root = tmp_path / "survey"
    shutil.copytree(small_sim.survey, root)
    return root


@pytest.fixture
def model(small_pixel_model, tmp_path) -> Path:
    """A private copy of :func:`small_pixel_model`, ``tmp_path / "model.npz"``."""
    return Path(shutil.copy(small_pixel_model, tmp_path / "model.npz"))


@pytest.fixture(scope="session")
def sim_survey(tmp_path_factory) -> SimulationResult:
    """A 24-image, 160x120 survey with the physical ("default") model, seed 0.

    The survey is ``result.survey`` (images, ranges, sfm, mesh.ply), the ground truth
    ``result.truth``. Treat both as read-only: other tests share them.
    """
    out = tmp_path_factory.mktemp("sim") / "survey"
    return simulate_survey(out, n_images=SIM_N_IMAGES, size=SIM_SIZE, seed=0)


@pytest.fixture(scope="session")
def sim_survey_eq7(tmp_path_factory) -> SimulationResult:
    """The same scene and poses as :func:`sim_survey`, rendered with Eq. 7 exactly.

    The truth folder also holds ``a.tif`` (a(u, v, λ)); b and c are in ``params.json``
    (``eq7.b``, ``eq7.c``). Read-only, shared.
    """
    out = tmp_path_factory.mktemp("sim_eq7") / "survey"
    return simulate_survey(out, preset="eq7", n_images=SIM_N_IMAGES, size=SIM_SIZE, seed=0)


@pytest.fixture
def make_tiny_survey():
    """Factory for a flat grey survey without SfM: ``make_tiny_survey(root, sizes, ranges)``.

    Writes ``images/s<k>.png`` (0.25, with a faint left-right gradient) of the given
    ``(width, height)`` sizes and, with ``ranges``, ``ranges/s<k>.tif`` (2.0 m everywhere);
    returns ``root``.
    """
    import numpy as np

    from seacolour.survey import write_image, write_range

    def make(root, sizes=((8, 6), (8, 6)), ranges=True):
        for k, (w, h) in enumerate(sizes):
            # grey with a faint gradient: a survey of constant images is refused by fit
            shade = 0.25 + 0.01 * np.linspace(-1, 1, w)[None, :, None]
            write_image(root / "images" / f"s{k}.png", np.broadcast_to(shade, (h, w, 3)))
            if ranges:
                write_range(root / "ranges" / f"s{k}.tif", np.full((h, w), 2.0))
        return root

    return make


@pytest.fixture
def survey_with_a_wrong_range_map(sim_survey, tmp_path, monkeypatch):
    """A copy of :func:`sim_survey` without range maps, whose ``compute_ranges`` makes
    ``img_0007``'s range map 1.3x too long (the others true): returns the survey folder."""
    import shutil

    from seacolour.ranges import MeshRanges

    root = tmp_path / "survey"
    shutil.copytree(sim_survey.survey, root, ignore=shutil.ignore_patterns("ranges"))
    original = MeshRanges.range_map_by

    def perturbed(self, view):
        ranges, fell_back = original(self, view)
        return (1.3 * ranges if view.name == "img_0007.png" else ranges), fell_back

    monkeypatch.setattr(MeshRanges, "range_map_by", perturbed)
    return root


@pytest.fixture
def tilted_plane():
    """A 64x48 view of the plane n·X = -2.2 (it faces the camera), n = (0.2, -0.1, -1)
    normalised, through pinhole rays of focal 60 px: ``h, w, rays, normal, ranges,
    points`` and a random ``(4, 5, 3)`` log-illumination ``grid`` (seed 3)."""
    from types import SimpleNamespace

    import numpy as np

    h, w = 48, 64
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.dstack([(jj - w / 2) / 60.0, (ii - h / 2) / 60.0, np.ones((h, w))])
    rays /= np.linalg.norm(rays, axis=2, keepdims=True)
    normal = np.array([0.2, -0.1, -1.0]) / np.linalg.norm([0.2, -0.1, -1.0])
    ranges = -2.2 / (rays @ normal)
    return SimpleNamespace(h=h, w=w, rays=rays, normal=normal, ranges=ranges,
                           points=rays * ranges[..., None],
                           grid=np.random.default_rng(3).normal(0, 0.2, (4, 5, 3)))
