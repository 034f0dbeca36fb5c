"""Where per-image work runs: a local pool, one of Dask's schedulers, or a Dask cluster.

Every stage that loops over images (``ranges``, the statistics pass of ``fit``, ``correct``,
``texture``) and the per-pixel fit hand their work to a :class:`Scheduler` as a list of
*jobs* (an image, a chunk of images, a band of pixel rows). Two patterns cover them all:

* :meth:`Scheduler.map`: one result per job, in job order (corrected images, range maps);
* :meth:`Scheduler.reduce`: partial results (statistics of a chunk of images, a texture
  reservoir of a chunk of views) combined by a fixed tree of ordered merges, so only
  partial results travel, never images. The tree's fan-in is the caller's choice: groups of
  4 by default; ``split_every=None`` is the left fold (each partial merged into the running
  total as soon as it and its predecessors are done), which holds the fewest partials at
  once (about one per worker, whatever the number of jobs) for large partials.

Results do not depend on the scheduler or the number of workers: the jobs (and the chunks
of images inside them) are fixed by the data alone, and the merge tree is fixed by the
number of jobs, so every scheduler does the same floating-point operations in the same
order. The serial path (``synchronous``) is therefore bit for bit the same as a cluster's.

Schedulers (``spec``):

``local`` (default)
    :func:`default_workers` threads: the decoders and the numba kernels release the GIL, so
    threads overlap reading one image with computing on another without copying anything.
    Maps run on Dask's threaded scheduler; reductions on a thread pool that keeps at most
    ``workers + 1`` jobs ahead of the merges, which run in order in the calling thread
    (Dask's threaded scheduler starts every ready leaf, and large partials piled up).
``synchronous``
    Everything in the calling thread (debugging, profiling, the serial reference); a
    reduction merges each partial as it comes.
``threads`` / ``processes``
    As ``local`` with ``workers`` threads, or Dask's multiprocessing scheduler with
    ``workers`` processes.
``tcp://HOST:PORT``
    An existing ``distributed`` scheduler. Tasks that die with a worker are recomputed
    elsewhere by Dask; partial statistics stay on the workers until merged.
"""

from __future__ import annotations

import functools
import itertools
import os
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from seacolour.errors import SeacolourError
from seacolour.progress import Progress

__all__ = ["SCHEDULERS", "Scheduler", "chunks", "default_workers", "job_chunks"]

SCHEDULERS = ("local", "synchronous", "threads", "processes")


def default_workers() -> int:
    """Workers of the local pool: the machine's cores, at most 4."""
    return max(1, min(4, os.cpu_count() or 1))


def job_chunks(n: int, least: int = 8, most: int = 64) -> list[range]:
    """``range(n)`` cut into at most ``most`` consecutive jobs of at least ``least`` items.

    Fixed by ``n`` alone (never by the workers), so a reduction over the jobs does the same
    operations in the same order on every scheduler.
    """
    return chunks(n, max(least, -(-n // most)))


def chunks(n: int, size: int) -> list[range]:
    """``range(n)`` cut into consecutive chunks of ``size`` (the last one shorter)."""
    if isinstance(size, bool) or not isinstance(size, int) or size < 1:
        raise SeacolourError(f"size must be a positive integer, got {size!r}")
    return [range(start, min(start + size, n)) for start in range(0, n, size)]


@dataclass
class Scheduler:
    """A place to run jobs; build with :meth:`of`, use as a context manager.

    Attributes
    ----------
    spec : str
        One of :data:`SCHEDULERS` or a ``tcp://HOST:PORT`` address.
    workers : int
        Local workers (threads or processes); the cluster decides for an address.
    """

    spec: str = "local"
    workers: int = field(default_factory=default_workers)
    _client: Any = field(default=None, repr=False)

    @classmethod
    def of(cls, spec: str | Scheduler | None = None, workers: int | None = None
           ) -> Scheduler:
        """Validate a scheduler spec (``None`` is ``local``); a Scheduler passes through.

        Raises
        ------
        ValueError
            An unknown spec, a malformed address or a bad number of workers.
        """
        if isinstance(spec, Scheduler):
            return spec
        spec = "local" if spec is None else spec
        if not isinstance(spec, str) or not (spec in SCHEDULERS or _is_address(spec)):
            raise SeacolourError(f"scheduler must be one of {', '.join(SCHEDULERS)} or a "
                                 f"tcp://HOST:PORT address, got {spec!r}")
        if workers is None:
            workers = default_workers()
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise SeacolourError(f"workers must be an integer >= 1, got {workers!r}")
        return cls(spec, 1 if spec == "synchronous" else workers)

    @property
    def distributed(self) -> bool:
        """Whether jobs go to a ``distributed`` cluster."""
        return _is_address(self.spec)

    def __enter__(self) -> Scheduler:
        if self.distributed and self._client is None:
            from distributed import Client

            try:
                self._client = Client(self.spec, set_as_default=False, timeout="10s")
            except (OSError, TimeoutError) as exc:
                raise SeacolourError(f"scheduler {self.spec}: cannot connect ({exc})") from None
        return self

    def __exit__(self, *exc: object) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None

    # ----------------------------------------------------------------------------------
    def map(self, func: Callable, jobs: Sequence, *, shared: tuple = (),
            weights: Sequence[int] | None = None, progress: Progress | None = None) -> list:
        """``[func(job, *shared) for job in jobs]``, run on the scheduler.

        Parameters
        ----------
        func : callable
            A module-level function (it is pickled for processes and clusters).
        jobs : sequence
            The per-job arguments.
        shared : tuple
            Arguments every job takes (sent to each worker once on a cluster).
        weights : sequence of int, optional
            Units of work per job for ``progress`` (default 1 each).
        progress : callable, optional
            ``progress(done, total)`` in units of ``weights`` as jobs finish.
        """
        return self._run(func, list(jobs), shared, None, weights, progress)

    def reduce(self, func: Callable, jobs: Sequence, combine: Callable, *,
               shared: tuple = (), weights: Sequence[int] | None = None,
               progress: Progress | None = None, split_every: int | None = 4) -> Any:
        """``combine`` over ``func(job, *shared)`` of every job, by a fixed merge tree.

        ``combine(a, b)`` must be associative; leaves are merged in job order, groups of
        up to ``split_every`` at a time (``combine(combine(combine(p0, p1), p2), p3)``)
        level by level, or all in one left fold when ``split_every`` is None, so the result
        is the same whatever the scheduler.
        """
        jobs = list(jobs)
        if not jobs:
            raise SeacolourError("jobs must not be empty")
        if split_every is not None and (isinstance(split_every, bool)
                                        or not isinstance(split_every, int) or split_every < 2):
            raise SeacolourError(f"split_every must be an integer >= 2 or None, got "
                                 f"{split_every!r}")
        return self._run(func, jobs, shared, (combine, split_every or len(jobs) + 1), weights,
                         progress)

    # ----------------------------------------------------------------------------------
    def _run(self, func, jobs, shared, combine, weights, progress):
        weights = [1] * len(jobs) if weights is None else [int(w) for w in weights]
        if len(weights) != len(jobs):
            raise SeacolourError(f"weights must have one entry per job ({len(jobs)}), "
                                 f"got {len(weights)}")
        if not jobs:
            return []
        if self.spec == "synchronous":
            return _serial(func, jobs, shared, combine, weights, progress)
        if combine is not None and self.spec in ("local", "threads"):
            return _reduce_in_threads(self.workers, func, jobs, shared, combine, weights,
                                      progress)
        if self.distributed:
            with self:
                return _on_cluster(self._client, func, jobs, shared, combine, weights,
                                   progress)
        return _on_local(self.spec, self.workers, func, jobs, shared, combine, weights,
                         progress)


def _is_address(spec: object) -> bool:
    if not isinstance(spec, str) or not spec.startswith("tcp://"):
        return False
    host, _, port = spec[len("tcp://"):].rpartition(":")
    return bool(host) and port.isdigit()


def _tree(nodes: list, combine: Callable, split_every: int) -> Any:
    """Merge ``nodes`` level by level in groups of ``split_every``, in order."""
    while len(nodes) > 1:
        nodes = [functools.reduce(combine, nodes[i:i + split_every])
                 for i in range(0, len(nodes), split_every)]
    return nodes[0]


class _Tally:
    def __init__(self, weights: list[int], progress: Progress | None) -> None:
        self.weights, self.progress = weights, progress
        self.total, self.done = sum(weights), 0

    def __call__(self, index: int) -> None:
        self.done += self.weights[index]
        if self.progress is not None:
            self.progress(self.done, self.total)


class _StreamingTree:
    """:func:`_tree`'s merges, done as the leaves arrive in order.

    Each level holds its current group (the fold of its first members so far); a group that
    reaches ``split_every`` members moves up as one node. The groups, and the order of the
    merges inside them, are those of ``_tree`` on all the leaves, so the result is the same
    bit for bit, while only one partial per level is alive (one in all for the left fold).
    """

    def __init__(self, merge: Callable, split_every: int) -> None:
        self.merge, self.split_every = merge, split_every
        self.levels: list[tuple[Any, int] | None] = []

    def push(self, node: Any, level: int = 0) -> None:
        if level == len(self.levels):
            self.levels.append(None)
        group = self.levels[level]
        if group is None:
            self.levels[level] = (node, 1)
            return
        merged, size = self.merge(group[0], node), group[1] + 1
        if size == self.split_every:
            self.levels[level] = None
            self.push(merged, level + 1)
        else:
            self.levels[level] = (merged, size)

    def result(self) -> Any:
        level = 0
        while True:
            group = self.levels[level]
            if not any(g is not None for g in self.levels[level + 1:]):
                return group[0]  # the last node standing
            if group is not None:  # the level's last, short group moves up
                self.levels[level] = None
                self.push(group[0], level + 1)
            level += 1


def _serial(func, jobs, shared, combine, weights, progress):
    tally = _Tally(weights, progress)
    if combine is None:
        results = []
        for i, job in enumerate(jobs):
            results.append(func(job, *shared))
            tally(i)
        return results
    tree = _StreamingTree(*combine)
    for i, job in enumerate(jobs):
        tree.push(func(job, *shared))
        tally(i)
    return tree.result()


def _reduce_in_threads(workers, func, jobs, shared, combine, weights, progress):
    """A reduction on a thread pool: at most ``workers + 1`` jobs ahead of the merges.

    Dask's threaded scheduler runs every ready leaf as soon as a thread is free, so the
    partials of a reduction pile up (measured: nine 185 MB texture reservoirs alive at once
    on two threads); here the merges run in the calling thread, in job order, as soon as
    each leaf and its predecessors are done, and no new job starts while ``workers + 1``
    finished or running ones wait to be merged.
    """
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor

    tally = _Tally(weights, progress)
    tree = _StreamingTree(*combine)
    pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="seacolour")
    waiting: deque = deque()

    def merge_oldest() -> None:
        index, future = waiting.popleft()
        tree.push(future.result())
        tally(index)

    try:
        for i, job in enumerate(jobs):
            waiting.append((i, pool.submit(func, job, *shared)))
            if len(waiting) > workers:
                merge_oldest()
        while waiting:
            merge_oldest()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return tree.result()


def _on_local(spec, workers, func, jobs, shared, combine, weights, progress):
    import dask
    from dask.callbacks import Callback

    token = f"seacolour-{uuid.uuid4().hex}"
    args = [dask.delayed(obj, name=f"{token}-shared-{k}") for k, obj in enumerate(shared)]
    call = dask.delayed(func, pure=False)
    leaves = [call(job, *args, dask_key_name=(token, i)) for i, job in enumerate(jobs)]
    tally = _Tally(weights, progress)

    class Report(Callback):
        def _posttask(self, key, result, dsk, state, worker_id):  # noqa: D401
            if isinstance(key, tuple) and key[0] == token:
                tally(key[1])

    if combine is None:
        targets = leaves
    else:
        merge, split_every = combine
        merge = dask.delayed(merge, pure=False)
        counter = itertools.count()
        targets = [_tree(leaves, lambda a, b: merge(
            a, b, dask_key_name=f"{token}-merge-{next(counter)}"), split_every)]
    scheduler = "threads" if spec == "local" else spec
    with Report():
        results = dask.compute(*targets, scheduler=scheduler, num_workers=workers,
                               optimize_graph=False)
    return list(results) if combine is None else results[0]


def _shared(obj):
    return obj


def _on_cluster(client, func, jobs, shared, combine, weights, progress):
    import dask
    from distributed import as_completed

    token = uuid.uuid4().hex
    # Shared arguments enter the graph once each, as the result of a task, and not by
    # scatter: the scheduler recomputes a task's result when the worker holding it dies, but
    # scattered data is lost with its worker, and the memory manager drops the replicas of
    # a broadcast. The graph carrying them is big on purpose (a model at full resolution).
    with dask.config.set({"distributed.admin.large-graph-warning-threshold": "2GB"}):
        args = [client.submit(_shared, obj, key=f"seacolour-{token}-shared-{k}", pure=False)
                for k, obj in enumerate(shared)]
    tally = _Tally(weights, progress)
    if combine is None:
        leaves = [client.submit(func, job, *args, key=f"seacolour-{token}-{i}", pure=False)
                  for i, job in enumerate(jobs)]
        index = {f.key: i for i, f in enumerate(leaves)}
        for future in as_completed(leaves, loop=client.loop):
            tally(index[future.key])
        return client.gather(leaves)
    # A reduction: the client holds only the root, so the scheduler frees each partial once
    # merged and, when a worker dies, recomputes what it held from the graph. Progress
    # comes from events the leaves log on their worker (a leaf recomputed after a worker
    # died logs again, hence the set).
    topic = f"seacolour-{token}"
    finished: set[int] = set()

    def on_event(event) -> None:
        index = int(event[1])
        if index not in finished:
            finished.add(index)
            tally(index)

    client.subscribe_topic(topic, on_event)
    merge, split_every = combine
    counter = itertools.count()

    # The scheduler runs tasks in submission order where it can, so submit in post-order
    # (each merge right after its inputs): merges then run as soon as their partials exist
    # instead of after every leaf, and the partials do not pile up on the workers.
    def leaf(i: int) -> Callable:
        return lambda: client.submit(_logged, func, topic, i, jobs[i], *args,
                                     key=f"seacolour-{token}-leaf-{i}", pure=False)

    def merged(a: Callable, b: Callable) -> Callable:
        def submit():
            left, right = a(), b()
            return client.submit(merge, left, right, pure=False,
                                 key=f"seacolour-{token}-merge-{next(counter)}")
        return submit

    try:
        return _tree([leaf(i) for i in range(len(jobs))], merged, split_every)().result()
    finally:
        client.unsubscribe_topic(topic)


def _logged(func: Callable, topic: str, index: int, job: Any, *shared: Any) -> Any:
    """Run one job on a cluster worker and log its index for the client's progress."""
    from distributed import get_worker

    result = func(job, *shared)
    get_worker().log_event(topic, index)
    return result
