"""Interrupted per-image stages resume: SIGKILL part way, rerun, same result as one run."""

import shutil
import subprocess
import sys

import pytest

from helpers import kill_when
from seacolour.journal import Journal, fingerprint, read_skipped
from seacolour.pipeline import fit_survey
from seacolour.simulate import simulate_survey


def test_journal_resumes_only_the_same_job(tmp_path):
    targets = [tmp_path / f"{k}.png" for k in range(3)]
    journal = Journal.begin(tmp_path / "j.json", fingerprint({"a": 1}), targets, [], False)
    targets[0].write_bytes(b"done")
    (tmp_path / ".seacolour-tmp-1.abc.png").write_bytes(b"half")  # a killed write's
    (tmp_path / ".notes.tmp.txt").write_bytes(b"mine")  # a user's file: it stays
    again = Journal.begin(tmp_path / "j.json", fingerprint({"a": 1}), targets, [targets[0]],
                          False)
    assert again.done == {targets[0]} and not (tmp_path / ".seacolour-tmp-1.abc.png").exists()
    assert (tmp_path / ".notes.tmp.txt").read_bytes() == b"mine"
    with pytest.raises(ValueError, match=r"0\.png exists \(1 outputs would be replaced\) and "
                                         "was not made by this same job"):
        Journal.begin(tmp_path / "j.json", fingerprint({"a": 2}), targets, [targets[0]], False)
    assert Journal.begin(tmp_path / "j.json", fingerprint({"a": 2}), targets, [targets[0]],
                         True).done == set()
    journal.finish(["x.png: corrupt"])
    assert read_skipped(tmp_path / "j.json") == ["x.png: corrupt"]


@pytest.fixture(scope="module")
def big_survey(tmp_path_factory):
    """Images large enough that a stage takes a few seconds, so it can be killed part way."""
    root = tmp_path_factory.mktemp("resume") / "survey"
    simulate_survey(root, n_images=30, size=(480, 360), seed=5)
    return root


def _run_killed(args, watch, pattern, after):
    """Start the CLI, SIGKILL it once ``after`` outputs exist; return how many there were."""
    kill_when([sys.executable, "-m", "seacolour", "-q", *args],
              lambda: watch.is_dir() and len(list(watch.glob(pattern))) >= after)
    return len(list(watch.glob(pattern)))


def _cli(args):
    done = subprocess.run([sys.executable, "-m", "seacolour", "-q", *args],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return done


def _files(folder, pattern):
    return {p.name: p.read_bytes() for p in sorted(folder.glob(pattern))}


@pytest.mark.slow
def test_killed_correct_resumes_to_the_uninterrupted_result(big_survey, tmp_path):
    model = fit_survey(big_survey, out=tmp_path / "m.npz", grid=8)
    args = ["correct", str(big_survey), "--model", str(model), "--scheduler", "synchronous"]
    _cli([*args, "--out", str(tmp_path / "whole")])
    partial = _run_killed([*args, "--out", str(tmp_path / "resumed")], tmp_path / "resumed",
                          "*.png", 3)
    assert 3 <= partial < 30
    _cli([*args, "--out", str(tmp_path / "resumed")])
    assert _files(tmp_path / "resumed", "*.png") == _files(tmp_path / "whole", "*.png")
    assert not list((tmp_path / "resumed").glob(".seacolour-tmp-*"))


@pytest.mark.slow
def test_killed_ranges_resume_to_the_uninterrupted_result(big_survey, tmp_path):
    copies = {}
    for name in ("whole", "resumed"):
        copies[name] = tmp_path / name
        shutil.copytree(big_survey, copies[name], ignore=shutil.ignore_patterns("ranges"))
    args = ["--scheduler", "synchronous"]
    _cli(["ranges", str(copies["whole"]), *args])
    partial = _run_killed(["ranges", str(copies["resumed"]), *args],
                          copies["resumed"] / "ranges", "*.tif", 3)
    assert 3 <= partial < 30
    _cli(["ranges", str(copies["resumed"]), *args])
    assert _files(copies["resumed"] / "ranges", "*.tif") == \
        _files(copies["whole"] / "ranges", "*.tif")
    assert len(_files(copies["whole"] / "ranges", "*.tif")) == 30
