"""``run`` checks every input before it writes, and resumes an interrupted run.

Early refusals go through the CLI in process: exit code 1, one line naming the input, the
run folder not created and every input left as it was. Resumption: a ``run`` killed with
SIGKILL at four points (one after the other, on one folder; one point drawn at random) and
rerun ends with the same files, byte for byte, as an uninterrupted run; only
``report/index.html`` differs, in the date it shows. The fingerprint of ``correct`` covers
the model's serialised bytes, so two in-memory multiview models differing in one parameter
never resume each other's outputs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import random
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from helpers import kill_when, one_line, refused, snapshot
from seacolour.cli import app

runner = CliRunner()

# ``survey`` (conftest) is a private copy of a 6-image 64x48 simulated survey: the refusals
# are tried on it.


@pytest.fixture
def truth(small_sim, tmp_path) -> Path:
    root = tmp_path / "truth"
    shutil.copytree(small_sim.truth, root)
    return root


def untouched(files: dict[str, tuple]) -> dict[str, tuple]:
    """A :func:`helpers.snapshot` for "nothing redone": the journals a rerun writes again
    (the same record) by content only, every output by its mtime too."""
    return {rel: value[2:] if rel.endswith(".json") and os.path.basename(rel).startswith(
        ".seacolour-") else value for rel, value in files.items()}


def refused_run(tmp_path: Path, args: list, *expected: str) -> None:
    """``run`` refuses with one line holding every ``expected`` text and writes nothing."""
    out = tmp_path / "run"
    refused(tmp_path, ["run", *args, "--out", out, "--mode", "pixel"], *expected)
    assert not out.exists()


# --------------------------------------------------------------------------------------------
# Everything is checked before anything is written
# --------------------------------------------------------------------------------------------

def test_truth_folder_missing(survey, tmp_path):
    refused_run(tmp_path, [survey, "--truth", tmp_path / "nosuch"],
            "nosuch: ground truth folder does not exist")


def test_truth_folder_not_from_the_simulator(survey, tmp_path):
    (tmp_path / "notes").mkdir()
    refused_run(tmp_path, [survey, "--truth", tmp_path / "notes"],
            "notes: not a ground truth folder of `seacolour simulate` (no albedo/)")


def test_truth_folder_missing_an_albedo(survey, truth, tmp_path):
    (truth / "albedo" / "img_0004.tif").unlink()
    refused_run(tmp_path, [survey, "--truth", truth],
            "albedo/img_0004.tif: missing albedo file for image img_0004")


def test_sfm_model_that_does_not_load(survey, tmp_path):
    (survey / "sfm" / "images.txt").write_text("1 garbage\n")
    refused_run(tmp_path, [survey], f"{survey / 'sfm' / 'images.txt'}: line 1: expected "
                "IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got 2 fields")


def test_mesh_with_a_face_past_the_last_vertex(survey, tmp_path):
    from seacolour.sfm.mesh import read_mesh, write_ply

    vertices, faces = read_mesh(survey / "mesh.ply")
    faces[0, 0] = len(vertices) + 5
    write_ply(survey / "mesh.ply", vertices, faces)
    refused_run(tmp_path, [survey], f"{survey / 'mesh.ply'}: mesh face 0 indexes vertex "
                f"{len(vertices) + 5} but the mesh has {len(vertices)} vertices")


def test_image_name_not_utf8(survey, tmp_path):
    images = os.fsencode(survey / "images")
    shutil.copy(os.path.join(images, b"img_0003.png"), os.path.join(images, b"img_\xff.png"))
    refused_run(tmp_path, [survey], "img_\\xff.png: image file name is not valid UTF-8")


def test_one_image_survey(survey, tmp_path):
    for path in sorted((survey / "images").iterdir())[1:]:
        path.unlink()
    refused_run(tmp_path, [survey], "images: 1 image; run needs at least 3")


def test_two_images_cannot_be_evaluated(survey, tmp_path):
    for path in sorted((survey / "images").iterdir())[2:]:
        path.unlink()
    refused_run(tmp_path, [survey], "images: 2 images; run needs at least 3 (the metrics need "
            "surface points seen by 3 images)")


def test_one_image_survey_without_sfm(survey, tmp_path):
    shutil.rmtree(survey / "sfm")
    for path in sorted((survey / "images").iterdir())[1:]:
        path.unlink()
    refused_run(tmp_path, [survey], "images: 1 image; run needs at least 2")


def test_rig_file_missing(survey, tmp_path):
    refused_run(tmp_path, [survey, "--rig", tmp_path / "rig.json"],
                f"{tmp_path / 'rig.json'}: no such rig file")


def test_image_of_another_size(survey, tmp_path):
    from seacolour.survey import write_image

    write_image(survey / "images" / "img_0005.png", np.full((40, 64, 3), 0.3))
    refused_run(tmp_path, [survey], "img_0005.png: image is 64x40 but the survey's images are "
            "64x48")


def test_multiview_without_a_mesh(survey, tmp_path):
    (survey / "mesh.ply").unlink()
    result = runner.invoke(app, ["-q", "run", str(survey), "--out", str(tmp_path / "run"),
                                 "--mode", "multiview"])
    assert "mode 'multiview' needs the SfM model (sfm/) and a mesh" in one_line(result)
    assert not (tmp_path / "run").exists()


# --------------------------------------------------------------------------------------------
# An existing run folder: continued by the same job, refused to any other
# --------------------------------------------------------------------------------------------

FAST = ["--mode", "pixel", "--no-report"]


def _run(survey: Path, out: Path, *extra: str):
    return runner.invoke(app, ["-q", "run", str(survey), "--out", str(out), *FAST, *extra])


@pytest.mark.slow
def test_other_arguments_refused_naming_what_differs(survey, tmp_path):
    out = tmp_path / "run"
    assert _run(survey, out).exit_code == 0
    before = snapshot(tmp_path)
    line = one_line(_run(survey, out, "--seed", "3"))
    assert f"{out}: holds a run with other arguments (seed: 0 then, 3 now)" in line
    assert "--overwrite" in line
    (survey / "images" / "img_0001.png").touch()
    before = snapshot(tmp_path)
    line = one_line(_run(survey, out))
    assert "the survey's files changed since" in line
    assert snapshot(tmp_path) == before
    result = _run(survey, out, "--overwrite")  # --overwrite redoes it
    assert result.exit_code == 0, result.output


def test_folder_of_something_else_refused(survey, tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "notes.txt").write_text("mine\n")
    before = snapshot(tmp_path)
    line = one_line(_run(survey, out))
    assert f"{out} exists and is not empty (and is not a run folder" in line
    assert snapshot(tmp_path) == before


def test_interrupted_run_continues(survey, tmp_path, monkeypatch):
    """Ctrl-C during the corrected images' metrics: the rerun keeps the raw images'
    metrics, the model and the corrected images."""
    import seacolour.stages.run  # the run stage's metrics steps call evaluate_survey

    out = tmp_path / "run"
    whole = _run(survey, tmp_path / "whole")
    assert whole.exit_code == 0, whole.output
    evaluate = seacolour.stages.run.evaluate_survey
    raw_sets = []

    def interrupted(root, images, *args, **kwargs):
        if Path(images) == survey / "images":  # the raw images: evaluated first, before the fit
            raw_sets.append(images)
            return evaluate(root, images, *args, **kwargs)
        raise KeyboardInterrupt

    with monkeypatch.context() as patch:
        patch.setattr(seacolour.stages.run, "evaluate_survey", interrupted)
        result = _run(survey, out)
    assert result.exit_code == 130, result.output
    assert len(raw_sets) == 1
    kept = {p: snapshot(out)[p] for p in ("model.npz", "images/img_0003.png")}
    assert not (out / "metrics.json").exists()
    evaluated = []

    def spy(root, images, *args, **kwargs):
        evaluated.append(Path(images))
        return evaluate(root, images, *args, **kwargs)

    with monkeypatch.context() as patch:
        patch.setattr(seacolour.stages.run, "evaluate_survey", spy)
        result = _run(survey, out)
    assert result.exit_code == 0, result.output
    assert evaluated == [out / "images"]  # the raw images' metrics were kept, not redone
    after = snapshot(out)
    assert {p: after[p] for p in kept} == kept  # not redone
    assert _hashes(out) == _hashes(tmp_path / "whole")
    # and a finished run rerun redoes nothing
    assert _run(survey, out).exit_code == 0
    assert untouched(snapshot(out)) == untouched(after)


def test_run_folder_in_use_is_refused_naming_the_holder(survey, tmp_path):
    import threading

    from seacolour.guard import output_lock

    out = tmp_path / "run"
    assert _run(survey, out).exit_code == 0
    held, release = threading.Event(), threading.Event()

    def hold() -> None:  # another thread: the lock is not re-entrant across threads
        with output_lock(out, "run"):
            held.set()
            release.wait(30)

    holder = threading.Thread(target=hold)
    holder.start()
    try:
        assert held.wait(30)
        before = snapshot(tmp_path)
        line = one_line(_run(survey, out))
        assert f"{out}: in use by another seacolour job (pid {os.getpid()}, run" in line
        assert snapshot(tmp_path) == before
    finally:
        release.set()
        holder.join()


# --------------------------------------------------------------------------------------------
# correct's fingerprint: the model's bytes, multiview parameters included
# --------------------------------------------------------------------------------------------

def test_multiview_models_differing_in_one_parameter_do_not_resume_each_other(survey,
                                                                              tmp_path):
    from seacolour.model import load_model
    from seacolour.multiview import MultiviewFit, Rig
    from seacolour.pipeline import correct_survey, fit_survey

    base = load_model(fit_survey(survey, mode="pixel", out=tmp_path / "pixel.npz",
                                 exposure="off"))
    h, w = base.height, base.width
    fit = MultiviewFit(h, w, np.array([0.4, 0.1, 0.08]), np.ones((3, 3, 3)), np.zeros(3), 0.8,
                       Rig.symmetric(0.3, 5.0), False, np.ones(3), np.ones(3), np.zeros(3), 1,
                       1)
    a = dataclasses.replace(base, mode="multiview", multiview=fit)
    b = dataclasses.replace(a, multiview=dataclasses.replace(fit, kappa=0.9))
    out = tmp_path / "out"
    correct_survey(survey, a, out)
    first = snapshot(out)
    correct_survey(survey, a, out)  # the same model: resumed, nothing redone
    second = snapshot(out)
    assert untouched(second) == untouched(first)
    with pytest.raises(ValueError, match="not made by this same job"):
        correct_survey(survey, b, out)
    assert snapshot(out) == second


# --------------------------------------------------------------------------------------------
# Killed with SIGKILL at four points, then rerun: the files of an uninterrupted run
# --------------------------------------------------------------------------------------------

#: Files that hold a time by design: the report shows the date it was written.
DATED = {"report/index.html"}
DATE = re.compile(rb"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d(?:[+-]\d\d:\d\d|Z)?")


def _hashes(folder: Path) -> dict[str, str]:
    out = {}
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        rel = str(path.relative_to(folder))
        data = path.read_bytes()
        out[rel] = hashlib.sha256(DATE.sub(b"DATE", data) if rel in DATED else data
                                  ).hexdigest()
    return out


def _command(survey: Path) -> list[str]:
    # relative --out, so that the paths the outputs record are the same in every folder
    return [sys.executable, "-m", "seacolour", "-q", "run", str(survey), "--out", "run",
            "--mode", "pixel"]


def _run_killed(survey: Path, cwd: Path, files: int) -> None:
    """Start ``run`` and SIGKILL it once the run folder holds ``files`` files."""
    out = cwd / "run"
    kill_when(_command(survey), lambda: out.is_dir()
              and sum(1 for p in out.rglob("*") if p.is_file()) >= files, cwd=cwd)


@pytest.mark.slow
def test_run_killed_four_times_then_rerun_matches_an_uninterrupted_run(tmp_path):
    from seacolour.simulate import simulate_survey

    survey = simulate_survey(tmp_path / "survey", n_images=12, size=(96, 72), seed=1).survey
    # One folder for both runs: the report shows the run folder's absolute path.
    killed = tmp_path / "work"
    killed.mkdir()
    subprocess.run(_command(survey), cwd=killed, check=True, capture_output=True)
    reference = _hashes(killed / "run")
    assert len(reference) > 40 and DATED <= set(reference)
    shutil.rmtree(killed / "run")
    # before the fit (the journal and the lock only: the raw images' metrics, then the
    # fit), among the corrected images, in the report, and at one point drawn at random
    # (seeded, so that a failure is reproducible) among the other outputs: each killed run
    # continues what the one before it left
    drawn = random.Random(14).randrange(3, len(reference) - 8)
    fitted = None
    for files in sorted({2, 10, 35, drawn}):
        _run_killed(survey, killed, files)
        assert _hashes(killed / "run") != reference, files
        if fitted is None and (killed / "run" / "model.npz").is_file():
            fitted = (killed / "run" / "model.npz").stat().st_mtime_ns
    done = subprocess.run(_command(survey), cwd=killed, capture_output=True)
    assert done.returncode == 0, done.stderr.decode()
    assert _hashes(killed / "run") == reference
    assert (killed / "run" / "model.npz").stat().st_mtime_ns == fitted  # the fit was kept
    record = json.loads((killed / "run" / ".seacolour-run.json").read_text())
    assert record["complete"] is True
