"""Dask scheduling: every scheduler gives the serial result bit for bit, and survives faults."""

import os
import signal
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from seacolour.model import load_model
from seacolour.pipeline import correct_survey, fit_survey
from seacolour.ranges import compute_ranges
from seacolour.scheduler import SCHEDULERS, Scheduler, _StreamingTree, _tree, chunks, job_chunks
from seacolour.texture import texture_model


def test_specs_are_validated():
    for bad in ("dask", "tcp://nohost", "tcp://:80", "", 3):
        with pytest.raises(ValueError, match="scheduler must be one of"):
            Scheduler.of(bad)
    with pytest.raises(ValueError, match="workers must be an integer >= 1, got 0"):
        Scheduler.of("threads", 0)
    assert Scheduler.of("tcp://127.0.0.1:8786").distributed
    assert Scheduler.of("synchronous", 3).workers == 1


def test_job_chunks_depend_on_the_count_only():
    assert [len(r) for r in chunks(10, 4)] == [4, 4, 2]
    assert [len(r) for r in job_chunks(20)] == [8, 8, 4]
    assert len(job_chunks(10_000)) == 64 and sum(map(len, job_chunks(10_000))) == 10_000


def _word(job, prefix):
    return f"{prefix}{job}"


def _concat(a, b):  # associative, not commutative: any reordering shows
    return a + b


# A process pool's start-up is most of this test's time: that one is in the slow tier.
@pytest.mark.parametrize("spec", [pytest.param(s, marks=pytest.mark.slow) if s == "processes"
                                  else s for s in SCHEDULERS])
def test_map_and_reduce_keep_job_order(spec):
    scheduler = Scheduler.of(spec, 2)
    jobs = list(range(11))
    seen = []
    assert scheduler.map(_word, jobs, shared=("x",), weights=[2] * 11,
                         progress=lambda d, t: seen.append((d, t))) == [f"x{j}" for j in jobs]
    assert seen[-1] == (22, 22) and len(seen) == 11
    assert scheduler.reduce(_word, jobs, _concat, shared=("",)) == "012345678910"


def _bracket(a, b):  # neither associative nor commutative: shows the tree's shape
    return f"({a} {b})"


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 80), st.integers(2, 9))
def test_streaming_tree_merges_exactly_like_the_tree(n, split_every):
    leaves = [str(k) for k in range(n)]
    tree = _StreamingTree(_bracket, split_every)
    for leaf in leaves:
        tree.push(leaf)
    assert tree.result() == _tree(leaves, _bracket, split_every)
    fold = _StreamingTree(_bracket, n + 1)
    for leaf in leaves:
        fold.push(leaf)
    assert fold.result() == _tree(leaves, _bracket, n + 1)
    assert _tree(["a", "b", "c", "d", "e"], _bracket, 2) == "(((a b) (c d)) e)"


class _Counted:
    """Leaves and merges that count the partial results alive at once."""

    def __init__(self) -> None:
        self.lock, self.alive, self.most = threading.Lock(), 0, 0

    def leaf(self, job):
        with self.lock:
            self.alive += 1
            self.most = max(self.most, self.alive)
        time.sleep(0.002 * (job % 3))  # finish out of order
        return [job]

    def merge(self, a, b):
        with self.lock:
            self.alive -= 1
        return a + b


@pytest.mark.parametrize("spec", ["synchronous", "local", "threads"])
def test_a_local_reduction_holds_few_partials_whatever_the_number_of_jobs(spec):
    for split_every in (None, 4):
        counted = _Counted()
        result = Scheduler.of(spec, 2).reduce(counted.leaf, range(60), counted.merge,
                                              split_every=split_every)
        assert result == list(range(60))
        # The running total, the jobs on the two threads and one finished, waiting to be
        # merged (a tree of groups of 4 adds one partial per level).
        bound = {None: 4, 4: 6}[split_every] if spec != "synchronous" else \
            {None: 2, 4: 4}[split_every]
        assert counted.most <= bound, (spec, split_every, counted.most)


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 40), st.sampled_from(["synchronous", "threads"]))
def test_reduce_is_the_ordered_fold_for_any_number_of_jobs(n, spec):
    jobs = list(range(n))
    assert Scheduler.of(spec, 2).reduce(_word, jobs, _concat, shared=(",",)) == \
        "".join(f",{j}" for j in jobs)


@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None) as local:
        with distributed.Client(local, set_as_default=False) as client:
            yield local.scheduler_address, client


def _same_model(a, b):
    for name in ("global_mean", "global_std", "pixel_mean", "pixel_std"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    for name in ("a_star", "b", "c", "sigma_r", "r2", "reason", "samples"):
        np.testing.assert_array_equal(getattr(a.fit, name), getattr(b.fit, name))


def _bytes(folder, pattern):
    return {p.name: p.read_bytes() for p in sorted(folder.glob(pattern))}


@pytest.mark.slow
def test_cluster_results_equal_the_serial_path_bit_for_bit(sim_survey, tmp_path, cluster):
    address, _ = cluster
    survey = sim_survey.survey
    models = {}
    for spec in ("synchronous", "processes", address):
        tag = "cluster" if spec == address else spec
        models[tag] = fit_survey(survey, out=tmp_path / f"{tag}.npz", sample=None,
                                 scheduler=spec, workers=2)
    serial = load_model(models["synchronous"])
    for tag in ("processes", "cluster"):
        _same_model(serial, load_model(models[tag]))
    outs = {}
    for spec, tag in (("synchronous", "serial"), (address, "cluster")):
        outs[tag] = tmp_path / f"out-{tag}"
        correct_survey(survey, models["synchronous"], outs[tag], scheduler=spec)
    assert _bytes(outs["serial"], "*.png") == _bytes(outs["cluster"], "*.png")
    assert len(_bytes(outs["serial"], "*.png")) == 24
    colours = [texture_model(survey, survey / "images", tmp_path / f"{tag}.ply",
                             scheduler=spec).path.read_bytes()
               for spec, tag in (("synchronous", "serial"), (address, "cluster"))]
    assert colours[0] == colours[1]


@pytest.mark.slow
def test_cluster_range_maps_equal_the_serial_ones(sim_survey, tmp_path, cluster):
    import shutil

    address, _ = cluster
    maps = {}
    for spec, tag in (("synchronous", "serial"), (address, "cluster")):
        copy = tmp_path / tag
        shutil.copytree(sim_survey.survey, copy)
        shutil.rmtree(copy / "ranges")
        result = compute_ranges(copy, scheduler=spec)
        assert len(result.written) == 24
        maps[tag] = _bytes(copy / "ranges", "*.tif")
    assert maps["serial"] == maps["cluster"]


def _kill_one_worker(client):
    pids = client.run(os.getpid)
    os.kill(next(iter(pids.values())), signal.SIGKILL)


@pytest.mark.slow
@pytest.mark.parametrize("stage", ["fit", "correct"])
def test_a_worker_killed_mid_run_changes_nothing(sim_survey, tmp_path, cluster, stage):
    address, client = cluster
    survey = sim_survey.survey
    reference = fit_survey(survey, out=tmp_path / "ref.npz", sample=None,
                           scheduler="synchronous")
    killed = threading.Event()

    def kill_once(done, total):
        if not killed.is_set():
            killed.set()
            # After a cycle of the scheduler's memory manager (2 s), which drops the extra
            # replicas of data held on several workers: the shared inputs must survive it.
            time.sleep(2.5)
            _kill_one_worker(client)

    if stage == "fit":
        model = fit_survey(survey, out=tmp_path / "m.npz", sample=None, scheduler=address,
                           progress=kill_once)
        _same_model(load_model(reference), load_model(model))
    else:
        correct_survey(survey, reference, tmp_path / "serial", scheduler="synchronous")
        correct_survey(survey, reference, tmp_path / "killed", scheduler=address,
                       progress=kill_once)
        assert _bytes(tmp_path / "serial", "*.png") == _bytes(tmp_path / "killed", "*.png")
    assert killed.is_set()
    # the nanny restarts it for the next test (slow on a loaded 2-core machine)
    client.wait_for_workers(2, timeout=300)
