"""Hostile use that would lose data, driven through the CLI (issue 14, "Data loss").

Every refused case: exit code 1, one line ``error: PATH: ...`` naming the path and the
problem, no traceback, and every input (the survey, its truth, the models, the run folder)
exactly as it was. Also: two jobs on one output folder (one fails naming the holder, the
other's outputs are those of a solo run), resumed jobs that keep a user's files, a disk
that fills up.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest

from helpers import invoke, one_line, refused, snapshot
from seacolour.guard import LOCK_NAME


@pytest.fixture(scope="module")
def base(small_sim, tmp_path_factory) -> Path:
    """A copy of conftest's 6-image 64x48 simulated survey, two models (pixel, greyworld)
    and a run folder."""
    from seacolour.pipeline import fit_survey, run_survey

    root = tmp_path_factory.mktemp("dataloss")
    survey = Path(shutil.copytree(small_sim.survey, root / "survey"))
    fit_survey(survey, mode="pixel", out=root / "pixel.npz")
    fit_survey(survey, mode="greyworld", out=root / "greyworld.npz")
    run = root / "run"
    run_survey(survey, run, mode="pixel", report=False)
    (run / "plots").mkdir()
    shutil.copy(survey / "images" / "img_0000.png", run / "plots" / "before_after.png")
    return root


@pytest.fixture
def work(base, tmp_path) -> Path:
    """A private copy of :func:`base` (tests may try to damage it)."""
    shutil.copytree(base, tmp_path / "w", symlinks=True)
    return tmp_path / "w"


def cli(*args):
    """:func:`helpers.invoke` on ``args`` (``-q``): ``cli("fit", survey, ...)``."""
    return invoke(args)


def pngs(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.glob("*.png"))}


# --- no stage writes into (or over) the survey's inputs -------------------------------------

def test_no_stage_writes_into_the_inputs(work):
    s, images = work / "survey", work / "survey" / "images"
    (work / "link").symlink_to(images)
    cases = [
        (["consistency", s, "--images", images, "--out", images],
         f"{images}: refusing to write consistency maps into an input folder"),
        (["consistency", s, "--images", images, "--out", s / "sfm" / "maps"],
         "into an input folder", "sfm"),
        (["fit", s, "--mode", "pixel", "--out", images / "model.png"],
         "model.png: refusing to write a model into an input folder"),
        (["fit", s, "--mode", "pixel", "--out", images / "img_0001.png", "--overwrite"],
         "img_0001.png: refusing to write a model into an input folder"),
        (["fit", s, "--mode", "pixel", "--out", s / "ranges" / "m.npz"],
         "into an input folder", "ranges"),
        (["texture", s, "--images", images, "--out", s / "mesh.ply", "--overwrite"],
         "mesh.ply: refusing to replace an input file"),
        (["texture", s, "--images", images, "--out", images / "t.ply"],
         "t.ply: refusing to write a textured model into an input folder"),
        (["evaluate", s, "--images", images, "--json", s / "sfm" / "images.txt",
          "--overwrite"], "images.txt: refusing to write metrics into an input folder"),
        (["evaluate", s, "--images", images, "--json", s / "mesh.ply", "--overwrite"],
         "mesh.ply: refusing to replace an input file"),
        (["evaluate", s, "--images", images, "--truth", work / "survey-truth", "--json",
          work / "survey-truth" / "params.json", "--overwrite"],
         "params.json: refusing to write metrics into an input folder", "survey-truth"),
        (["consistency", s, "--images", images, "--images", f"run={work / 'run' / 'images'}",
          "--out", work / "run" / "images"], "into an input folder", "run/images"),
        (["correct", s, "--model", work / "pixel.npz", "--out", images],
         "images: refusing to write corrected images into an input folder"),
        (["correct", s, "--model", work / "pixel.npz", "--out", work / "link"],
         "link: refusing to write corrected images into an input folder", str(images)),
        (["correct", s, "--model", work / "pixel.npz", "--out", s / "ranges"],
         "into an input folder"),
        (["report", work / "run", "--out", images, "--survey", s],
         "refusing to write a report into an input folder"),
        (["report", work / "run", "--out", work / "run" / "images"],
         "refusing to write a report into an input folder"),
        (["run", s, "--out", s, "--overwrite"],
         "refusing to write corrected images into an input folder"),
    ]
    for args, *expected in cases:
        refused(work, args, *expected)


# --- report --out replaces nothing without --overwrite --------------------------------------

def test_report_refuses_to_replace_its_assets(work):
    out = work / "rep"
    plot = out / "assets" / "plots" / "before_after.png"
    plot.parent.mkdir(parents=True)
    plot.write_bytes(b"a user's file")
    refused(work, ["report", work / "run", "--out", out],
            f"{plot} exists; pass overwrite=True (--overwrite)")
    plot.unlink()
    css = out / "assets" / "report.css"
    css.write_bytes(b"mine")
    refused(work, ["report", work / "run", "--out", out], f"{css} exists")
    css.unlink()
    assert cli("report", work / "run", "--out", out).exit_code == 0
    assert plot.read_bytes() != b"a user's file" and (out / "index.html").is_file()
    refused(work, ["report", work / "run", "--out", out], "index.html exists")


# --- locks: a second job on one folder fails at once, naming the first ----------------------

HOLDER = textwrap.dedent("""
    import sys, time
    from seacolour.guard import output_lock
    with output_lock(sys.argv[1], sys.argv[2]):
        print("locked", flush=True)
        sys.stdin.readline()
""")


def _hold(folder: Path, job: str) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(folder), job],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "locked"
    return proc


def _release(proc: subprocess.Popen) -> None:
    proc.communicate("\n", timeout=30)
    assert proc.returncode == 0


def test_a_locked_folder_refuses_correct_fit_and_ranges(work):
    s = work / "survey"
    out = work / "out"
    holder = _hold(out, "correct")
    ranges = _hold(s / "ranges", "ranges")
    work_dir = _hold(s / "seacolour", "ranges")  # ranges writes its journal there
    try:
        busy = f"in use by another seacolour job (pid {holder.pid}, correct, started 20"
        refused(work, ["correct", s, "--model", work / "pixel.npz", "--out", out],
                f"{out}: {busy}")
        refused(work, ["fit", s, "--mode", "pixel", "--out", out / "m.npz"], f"{out}: {busy}")
        refused(work, ["ranges", s, "--overwrite"],
                f"{s / 'ranges'}: in use by another seacolour job (pid {ranges.pid}, ranges")
        # fit's default model folder is the survey's work folder: not while ranges runs
        refused(work, ["fit", s, "--mode", "pixel"],
                f"{s / 'seacolour'}: in use by another seacolour job (pid {work_dir.pid}")
    finally:
        _release(holder)
        _release(ranges)
        _release(work_dir)
    # released (and the lock file gone): the same job now runs
    assert not (out / LOCK_NAME).exists() and not (s / "ranges" / LOCK_NAME).exists()
    assert cli("correct", s, "--model", work / "pixel.npz", "--out", out).exit_code == 0
    assert len(pngs(out)) == 6 and not (out / LOCK_NAME).exists()


def test_a_locked_folder_refuses_consistency_and_texture(work):
    s = work / "survey"
    maps, models = work / "maps", work / "models"
    holder, other = _hold(maps, "consistency"), _hold(models, "texture")
    try:
        refused(work, ["consistency", s, "--images", s / "images", "--out", maps],
                f"{maps}: in use by another seacolour job (pid {holder.pid}, consistency")
        refused(work, ["texture", s, "--images", s / "images", "--out", models / "m.ply"],
                f"{models}: in use by another seacolour job (pid {other.pid}, texture")
    finally:
        _release(holder)
        _release(other)
    assert cli("texture", s, "--images", s / "images", "--out", models / "m.ply").exit_code == 0
    assert (models / "m.ply").is_file() and not (models / LOCK_NAME).exists()


@pytest.mark.slow
def test_a_killed_holder_leaves_no_lock(work):
    out = work / "out"
    holder = _hold(out, "correct")
    holder.kill()
    holder.communicate(timeout=30)  # (closes its pipes)
    # the kernel dropped the lock with the process; the stale file is taken over
    result = cli("correct", work / "survey", "--model", work / "pixel.npz", "--out", out)
    assert result.exit_code == 0, result.output
    assert not (out / LOCK_NAME).exists()


GATED = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from seacolour import journal
    from seacolour.cli import app

    gate = Path(sys.argv[1])
    begin = journal.Journal.begin.__func__

    def gated(cls, *args, **kwargs):
        # the output folder is locked by now: let the test start the second job
        print("locked", flush=True)
        while not gate.exists():
            time.sleep(0.01)
        return begin(cls, *args, **kwargs)

    journal.Journal.begin = classmethod(gated)
    app(sys.argv[2:], prog_name="seacolour")
""")


@pytest.mark.slow
def test_two_corrects_on_one_folder_one_fails_the_other_is_intact(work):
    s, out = work / "survey", work / "out"
    assert cli("correct", s, "--model", work / "pixel.npz", "--out", work / "solo",
               "--scheduler", "synchronous").exit_code == 0
    gate = work / "gate"
    first = subprocess.Popen(
        [sys.executable, "-c", GATED, str(gate), "-q", "correct", str(s), "--model",
         str(work / "pixel.npz"), "--out", str(out), "--scheduler", "synchronous"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert first.stdout.readline().strip() == "locked"
        # the second job, with another model, while the first holds the folder
        line = one_line(cli("correct", s, "--model", work / "greyworld.npz", "--out", out),
                        f"{out}: in use by another seacolour job (pid {first.pid}, correct")
        assert "started" in line
    finally:
        gate.touch()
        _, err = first.communicate(timeout=120)
    assert first.returncode == 0, err
    assert pngs(out) == pngs(work / "solo") and len(pngs(out)) == 6
    assert not (out / LOCK_NAME).exists()


@pytest.mark.slow
def test_two_real_corrects_race(work):
    """Two real processes at once: exactly one wins, its outputs are its solo run's."""
    s = work / "survey"
    solo = {}
    for name in ("pixel", "greyworld"):
        assert cli("correct", s, "--model", work / f"{name}.npz", "--out", work / name,
                   "--scheduler", "synchronous").exit_code == 0
        solo[name] = pngs(work / name)
    procs = {name: subprocess.Popen(
        [sys.executable, "-m", "seacolour", "-q", "correct", str(s), "--model",
         str(work / f"{name}.npz"), "--out", str(work / "out"), "--scheduler", "synchronous"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for name in solo}
    done = {name: proc.communicate(timeout=300) + (proc.returncode,)
            for name, proc in procs.items()}
    winners = [name for name, (_, _, code) in done.items() if code == 0]
    assert len(winners) == 1, done
    (loser,) = set(done) - set(winners)
    message = done[loser][1].strip()
    assert message.count("\n") == 0 and message.startswith("error: "), message
    # overlapping: the lock; one after the other: the journal of another job
    assert "in use by another seacolour job" in message or "not made by this same job" \
        in message, message
    assert pngs(work / "out") == solo[winners[0]]


# --- resuming removes only our temporaries ---------------------------------------------------

def test_resumed_correct_keeps_a_users_tmp_files(work):
    s, out = work / "survey", work / "out"
    args = ["correct", s, "--model", work / "pixel.npz", "--out", out]
    assert cli(*args).exit_code == 0
    whole = pngs(out)
    (out / "img_0003.png").unlink()  # as after an interruption
    (out / ".notes.tmp.txt").write_text("mine")
    (out / "draft.tmp").write_text("mine too")
    (out / ".seacolour-tmp-img_0003.x1y2.png").write_bytes(b"half written")
    result = cli(*args)
    assert result.exit_code == 0, result.output
    assert pngs(out) == whole
    assert (out / ".notes.tmp.txt").read_text() == "mine"
    assert (out / "draft.tmp").read_text() == "mine too"
    assert not list(out.glob(".seacolour-tmp-*"))


def test_temporaries_carry_the_program_prefix(tmp_path, monkeypatch):
    from seacolour.survey import io

    seen = []

    def spy(tmp: Path) -> None:
        seen.append(tmp.name)
        tmp.write_bytes(b"x")

    io._atomic_write(tmp_path / "out.png", spy)
    assert seen[0].startswith(".seacolour-tmp-out.") and seen[0].endswith(".png")
    assert [p.name for p in tmp_path.iterdir()] == ["out.png"]


# --- simulate --overwrite deletes only a simulator's output ----------------------------------

def test_simulate_overwrite_refuses_a_real_survey(work):
    real = work / "real"
    shutil.copytree(work / "survey", real)
    (real / "simulation.json").unlink()  # what a real survey looks like: no marker
    (real / "sfm" / "seacolour.json").unlink(missing_ok=True)
    tiny = ["--n-images", "2", "--size", "16x12"]
    refused(work, ["simulate", real, "--overwrite", *tiny],
            f"{real}: not a simulated survey (no simulation.json)", "images", "sfm")
    # a real folder at OUT-truth is protected the same way
    (work / "fresh-truth" / "albedo").mkdir(parents=True)
    (work / "fresh-truth" / "albedo" / "a.tif").write_bytes(b"field data")
    refused(work, ["simulate", work / "fresh", "--overwrite", *tiny],
            "fresh-truth: not a simulated survey", "albedo")
    # not while a job holds a folder of it (fit holds SURVEY/seacolour)
    holder = _hold(work / "survey" / "seacolour", "fit")
    try:
        refused(work, ["simulate", work / "survey", "--overwrite", *tiny],
                f"{work / 'survey' / 'seacolour'}: in use by another seacolour job "
                f"(pid {holder.pid}, fit")
    finally:
        _release(holder)
    # a simulated survey is still replaced
    assert cli("simulate", work / "survey", "--overwrite", *tiny).exit_code == 0
    assert len(list((work / "survey" / "images").glob("*.png"))) == 2


# --- one line naming the path: a full disk, a file where a folder belongs ---------------------

def test_disk_full_names_the_file(work, monkeypatch):
    real = Path.write_bytes

    def full(self, data):
        if self.name.startswith(".seacolour-tmp-img_"):
            raise OSError(28, "No space left on device")
        return real(self, data)

    monkeypatch.setattr(Path, "write_bytes", full)
    out = work / "out"
    before = snapshot(work / "survey")
    line = one_line(cli("correct", work / "survey", "--model", work / "pixel.npz", "--out",
                        out, "--scheduler", "synchronous"),
                    f"{out / 'img_0000.png'}: cannot write (No space left on device)")
    assert "Errno" not in line
    assert snapshot(work / "survey") == before
    assert not pngs(out) and not list(out.glob(".seacolour-tmp-*"))
    assert not (out / LOCK_NAME).exists()


def test_a_file_where_a_folder_belongs(work):
    s = work / "survey"
    afile = work / "afile"
    afile.write_text("not a folder")
    cases = [
        (["correct", s, "--model", work / "pixel.npz", "--out", afile],
         f"{afile}: exists and is not a folder"),
        (["consistency", s, "--images", s / "images", "--out", afile],
         f"{afile}: exists and is not a folder"),
        (["fit", s, "--mode", "pixel", "--out", afile / "m.npz"],
         f"{afile}: exists and is not a folder"),
        (["report", work / "run", "--out", afile], f"{afile}: exists and is not a folder"),
        (["run", s, "--out", afile], f"{afile}: exists and is not a folder"),
        (["texture", s, "--images", s / "images", "--out", afile / "t.ply"],
         f"{afile}: exists and is not a folder"),
        (["check", afile], f"{afile}: is a file, not a survey folder"),
        (["fit", afile], f"{afile}: is a file, not a survey folder"),
        (["correct", afile, "--model", work / "pixel.npz", "--out", work / "o"],
         f"{afile}: is a file, not a survey folder"),
    ]
    for args, *expected in cases:
        refused(work, args, *expected)
    assert not (work / "o").exists()
    flat = work / "flat"  # a survey whose ranges/ is a file
    shutil.copytree(s, flat, ignore=shutil.ignore_patterns("ranges"))
    (flat / "ranges").write_text("not a folder")
    refused(work, ["ranges", flat, "--overwrite"], f"{flat / 'ranges'}: exists and is not a folder")


def test_lock_holder_record(tmp_path):
    from seacolour.guard import FolderBusyError, output_lock

    folder = tmp_path / "new" / "deeper"
    with output_lock(folder, "fit") as lock:
        record = json.loads(lock.read_text())
        assert record["pid"] == os.getpid() and record["job"] == "fit"
        with output_lock(folder, "correct"):  # the same thread: nested, allowed
            pass
        assert lock.exists()
        errors = []

        def other():
            try:
                with output_lock(folder, "correct"):
                    pass
            except FolderBusyError as exc:
                errors.append(str(exc))

        thread = threading.Thread(target=other)
        thread.start()
        thread.join()
        assert errors and f"pid {os.getpid()}, fit, started " in errors[0]
    # the folders the lock made, left empty by the job, are removed again
    assert not (tmp_path / "new").exists()
    with output_lock(folder, "fit"):
        (folder / "result.txt").write_text("kept")
    assert [p.name for p in folder.iterdir()] == ["result.txt"]


# --- found by the audit of issue 14 ----------------------------------------------------------

def test_a_locked_folder_refuses_report(work):
    out = work / "rep"
    holder = _hold(out, "report")
    try:
        refused(work, ["report", work / "run", "--out", out],
                f"{out}: in use by another seacolour job (pid {holder.pid}, report")
    finally:
        _release(holder)
    assert cli("report", work / "run", "--out", out).exit_code == 0
    assert (out / "index.html").is_file() and not (out / LOCK_NAME).exists()


def _stages_that_write(work: Path) -> dict[str, list]:
    s = work / "survey"
    return {
        "fit": ["fit", s, "--mode", "pixel", "--out", work / "new" / "m.npz"],
        "ranges": ["ranges", s, "--overwrite", "--scheduler", "synchronous"],
        "evaluate": ["evaluate", s, "--images", s / "images", "--json", work / "new" / "m.json"],
        "texture": ["texture", s, "--images", s / "images", "--out", work / "new" / "t.ply"],
        "consistency": ["consistency", s, "--images", s / "images", "--out", work / "new"],
        "report": ["report", work / "run", "--out", work / "new"],
        "simulate": ["simulate", work / "new", "--n-images", "2", "--size", "16x12"],
    }


@pytest.mark.parametrize("stage", ["fit", "ranges", "evaluate", "texture", "consistency",
                                   "report", "simulate"])
def test_disk_full_names_the_file_in_every_stage(work, stage, monkeypatch):
    """A write that fails with ENOSPC (when the data are in the temporary file, before the
    rename): one line naming the destination, no "[Errno 28]", no temporary left."""
    from seacolour.survey.io import TEMP_PREFIX

    chmod = os.chmod

    def full(path, mode, *args, **kwargs):
        if os.path.basename(path).startswith(TEMP_PREFIX):
            raise OSError(28, "No space left on device")
        return chmod(path, mode, *args, **kwargs)

    monkeypatch.setattr(os, "chmod", full)
    survey = snapshot(work / "survey", max_bytes=0) if stage == "ranges" else None
    before = snapshot(work)
    result = cli(*_stages_that_write(work)[stage])
    # (a stage that ran before its write failed may have warned about the survey first)
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, result.output
    line = errors[0]
    assert line.endswith(": cannot write (No space left on device)"), line
    assert "Errno" not in line and line.startswith(f"error: {work}"), line
    assert not [p for p in work.rglob(f"{TEMP_PREFIX}*")]
    if stage == "ranges":  # its outputs are the survey's range maps: none replaced
        after = snapshot(work / "survey", max_bytes=0)
        assert {k: v for k, v in after.items() if not k.startswith("seacolour")} == \
            {k: v for k, v in survey.items() if not k.startswith("seacolour")}
    else:
        assert snapshot(work) == before


def test_a_file_where_a_folder_belongs_in_every_command(work):
    s = work / "survey"
    afile = work / "afile"
    afile.write_text("not a folder")
    cases = [
        (["report", afile], f"{afile}: is a file, not a run folder"),
        (["evaluate", s, "--images", afile], f"{afile}: is a file, not an images folder"),
        (["texture", s, "--images", afile, "--out", work / "t.ply"],
         f"{afile}: is a file, not an images folder"),
        (["consistency", s, "--images", afile, "--out", work / "maps"],
         f"{afile}: is a file, not an images folder"),
        (["evaluate", s, "--images", s / "images", "--truth", afile],
         f"{afile}: is a file, not a ground truth folder"),
        (["evaluate", s, "--images", s / "images", "--truth", work / "nosuch"],
         f"{work / 'nosuch'}: ground truth folder does not exist"),
        (["evaluate", s, "--images", s / "images", "--truth", s],
         f"{s}: not a ground truth folder of `seacolour simulate` (no albedo/)"),
        (["run", s, "--out", work / "r", "--truth", afile],
         f"{afile}: is a file, not a ground truth folder"),
        # refused before the evaluation, not after it
        (["evaluate", s, "--images", s / "images", "--json", afile / "m.json"],
         f"{afile}: exists and is not a folder"),
        (["simulate", afile], f"{afile}: exists and is not a folder"),
        (["simulate", afile / "new"], f"{afile}: exists and is not a folder"),
        (["ranges", afile], f"{afile}: is a file, not a survey folder"),
        (["sfm", afile], f"{afile}: is a file, not a survey folder"),
        (["texture", afile, "--images", s / "images", "--out", work / "t.ply"],
         f"{afile}: is a file, not a survey folder"),
        (["evaluate", afile, "--images", s / "images"], f"{afile}: is a file, not a survey folder"),
        (["consistency", afile, "--images", s / "images", "--out", work / "maps"],
         f"{afile}: is a file, not a survey folder"),
        (["run", afile, "--out", work / "r"], f"{afile}: is a file, not a survey folder"),
    ]
    for args, expected in cases:
        line = refused(work, args, expected)
        assert "Errno" not in line, line
