"""Benchmark: ``fit`` + ``correct`` on a Dask cluster, 1 vs 2 workers, and memory against N.

Prints, measured side by side in one run on the same simulated survey of a few thousand
reduced-size images (cached in ``benchmarks/.cache/``):

* wall time of ``fit`` (statistics of every image, tree-reduced on the workers, then the
  row-band fit) and of ``correct`` on a ``distributed.LocalCluster`` of 1 and of 2 worker
  processes (one thread each), and the speed-up;
* peak RSS of each worker process and of the client, for N/4 and N images on 2 workers:
  the ratio N / (N/4) should stay near 1 (memory flat in the number of images: partial
  statistics travel between workers, never images);
* that the models of all runs are identical bit for bit.

Each configuration runs in a fresh subprocess so that peak RSS (``VmHWM``) belongs to
that configuration alone. Run: ``.venv/bin/python benchmarks/bench_scale.py``
(``--n-images``, ``--size``; the first run simulates the survey, a few minutes).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_pipeline import cached_survey  # noqa: E402

DEFAULT_N = 2000
DEFAULT_SIZE = (170, 128)


def _peak_rss_mb() -> float:
    """This process's peak RSS (``VmHWM``; ``ru_maxrss`` would carry over the peak of the
    process that forked it)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def one(survey: Path, n: int, workers: int) -> dict:
    """Fit and correct the first ``n`` images on a fresh cluster of ``workers`` workers."""
    import numpy as np
    from distributed import Client, LocalCluster

    from seacolour.model import load_model
    from seacolour.pipeline import correct_survey, fit_survey
    from seacolour.survey import discover_survey

    with tempfile.TemporaryDirectory() as tmp:
        part = Path(tmp) / "survey"
        _link_subset(survey, part, n)
        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                          host="127.0.0.1", dashboard_address=None) as cluster, \
                Client(cluster) as client:
            address = cluster.scheduler_address
            start = time.perf_counter()
            model = fit_survey(part, out=Path(tmp) / "m.npz", sample=None, scheduler=address)
            fit_s = time.perf_counter() - start
            start = time.perf_counter()
            result = correct_survey(part, model, Path(tmp) / "out", scheduler=address)
            correct_s = time.perf_counter() - start
            worker_rss = sorted(client.run(_peak_rss_mb).values())
        params = load_model(model)
        digest = hashlib.sha256()
        for array in (params.pixel_mean, params.pixel_std, params.fit.a_star, params.fit.b,
                      params.fit.c, params.fit.sigma_r):
            digest.update(np.ascontiguousarray(array).tobytes())
        assert len(result.written) == len(discover_survey(part).items) == n
    return {"n": n, "workers": workers, "fit_s": fit_s, "correct_s": correct_s,
            "worker_rss_mb": worker_rss, "client_rss_mb": _peak_rss_mb(),
            "model": digest.hexdigest()}


def _link_subset(survey: Path, out: Path, n: int) -> None:
    """The first ``n`` images of a survey as a survey of symlinks (sfm/ is not needed)."""
    for folder in ("images", "ranges"):
        (out / folder).mkdir(parents=True)
        for path in sorted((survey / folder).iterdir())[:n]:
            (out / folder / path.name).symlink_to(path)


def run_config(survey: Path, n: int, workers: int) -> dict:
    done = subprocess.run([sys.executable, __file__, "--one", str(survey), str(n), str(workers)],
                          capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise SystemExit(f"configuration n={n} workers={workers} failed:\n{done.stderr}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-images", type=int, default=DEFAULT_N)
    parser.add_argument("--size", default=f"{DEFAULT_SIZE[0]}x{DEFAULT_SIZE[1]}")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--one", nargs=3, metavar=("SURVEY", "N", "WORKERS"),
                        help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(one(Path(args.one[0]), int(args.one[1]), int(args.one[2]))))
        return
    width, height = (int(v) for v in args.size.split("x"))
    survey = cached_survey(args.n_images, (width, height), args.seed)
    n = args.n_images
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
          f"survey: {n} images at {width}x{height}")
    runs = [run_config(survey, n, 1), run_config(survey, n, 2), run_config(survey, n // 4, 2)]
    print(f"{'images':>7} {'workers':>7} {'fit s':>7} {'correct s':>9} "
          f"{'worker peak RSS MB':>20} {'client MB':>9}")
    for r in runs:
        rss = " / ".join(f"{v:.0f}" for v in r["worker_rss_mb"])
        print(f"{r['n']:>7} {r['workers']:>7} {r['fit_s']:>7.1f} {r['correct_s']:>9.1f} "
              f"{rss:>20} {r['client_rss_mb']:>9.0f}")
    one_w, two_w, quarter = runs
    total = lambda r: r["fit_s"] + r["correct_s"]  # noqa: E731
    print(f"speed-up 2 vs 1 workers (fit + correct): {total(one_w) / total(two_w):.2f}x "
          f"(fit {one_w['fit_s'] / two_w['fit_s']:.2f}x, "
          f"correct {one_w['correct_s'] / two_w['correct_s']:.2f}x)")
    print(f"peak worker RSS, {n} vs {n // 4} images: "
          f"{max(two_w['worker_rss_mb']) / max(quarter['worker_rss_mb']):.2f}x; "
          f"client: {two_w['client_rss_mb'] / quarter['client_rss_mb']:.2f}x")
    print(f"models identical on 1 and 2 workers: {one_w['model'] == two_w['model']}")


if __name__ == "__main__":
    main()
