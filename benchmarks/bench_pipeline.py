"""Benchmark: fit + correct against the I/O floor, and memory against the number of images.

Prints, measured side by side in one run on the same survey:

* the I/O floor: reading every image and range map once and writing every output once, with
  the pipeline's own readers and writers and the same number of threads as ``correct``,
  measured before and after ``correct`` (the mean is used); every write is of a real
  corrected image, since PNG encoding time depends on the content;
* ``fit`` and ``correct`` wall times and ``(fit + correct) / floor`` (target <= 1.5);
* the effect of the statistics subsample (``--sample``) and of the grid stride on the
  inconsistency index, on the first ``--quality-images`` images;
* peak RSS of a ``fit`` + ``correct`` process for N/2 and N images (must not grow with N).

The survey is simulated once into ``benchmarks/.cache/`` (about 7 MB per 1360x1024 image plus
its ground truth) and reused. Run: ``.venv/bin/python benchmarks/bench_pipeline.py``
(``--n-images``, ``--size`` to change; ``--skip-quality`` / ``--skip-memory`` for a quick
look).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from seacolour.pipeline import correct_survey, fit_survey
from seacolour.scheduler import default_workers
from seacolour.simulate import simulate_survey
from seacolour.survey import discover_survey, load_item, write_image

CACHE = Path(__file__).resolve().parent / ".cache"


def cached_survey(n_images: int, size: tuple[int, int], seed: int,
                  preset: str = "default") -> Path:
    tag = "" if preset == "default" else f"-{preset}"
    root = CACHE / f"survey-{n_images}-{size[0]}x{size[1]}-s{seed}{tag}"
    if not (root / ".complete").exists():
        print(f"simulating {n_images} images at {size[0]}x{size[1]} ({preset}) into {root} "
              "(once) ...", flush=True)
        simulate_survey(root, preset=preset, n_images=n_images, size=size, seed=seed,
                        overwrite=True)
        (root / ".complete").write_text("ok")
    return root


def output_like(survey: Path, model: Path) -> np.ndarray:
    """A real corrected image (the survey's first), the content every floor write repeats.

    PNG encoding time depends on the content (raw 12-bit data compress faster than corrected
    images), so the floor writes what ``correct`` writes, without computing it per image.
    """
    from seacolour.correct import correct_image
    from seacolour.model import load_model

    image, ranges = load_item(discover_survey(survey).items[0])
    return correct_image(image, ranges, load_model(model))


def io_floor(survey: Path, out: Path, workers: int, payload: np.ndarray) -> float:
    """Read every image and range map once, write every output once (png16)."""
    items = discover_survey(survey).items
    out.mkdir(parents=True, exist_ok=True)

    def one(item):
        load_item(item)
        write_image(out / f"{item.stem}.png", payload, "png16")

    start = time.perf_counter()
    with ThreadPoolExecutor(workers) as pool:
        list(pool.map(one, items))
    return time.perf_counter() - start


def subset(survey: Path, n: int, dest: Path) -> Path:
    """A survey folder of the first ``n`` images (symlinks), for the memory runs."""
    found = discover_survey(survey)
    for sub in ("images", "ranges"):
        (dest / sub).mkdir(parents=True, exist_ok=True)
    for item in found.items[:n]:
        (dest / "images" / item.image.name).symlink_to(item.image.resolve())
        (dest / "ranges" / item.range.name).symlink_to(item.range.resolve())
    if found.sfm is not None:
        (dest / "sfm").symlink_to(found.sfm.resolve())
    if found.mesh is not None:
        (dest / found.mesh.name).symlink_to(found.mesh.resolve())
    return dest


MEMORY_CHILD = """
import sys
from seacolour.pipeline import correct_survey, fit_survey
survey, out, grid, sample = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
model = fit_survey(survey, out=out + '/model.npz', grid=grid, sample=sample or None)
correct_survey(survey, model, out + '/images')
# VmHWM is this process's own peak since exec (ru_maxrss of a forked child would also count
# the parent's pages from before the exec).
status = open('/proc/self/status').read()
print(int(status.split('VmHWM:')[1].split()[0]))
"""


def peak_rss_gb(survey: Path, grid: int, sample: int) -> float:
    with tempfile.TemporaryDirectory() as out:
        done = subprocess.run([sys.executable, "-c", MEMORY_CHILD, str(survey), out, str(grid),
                               str(sample)], capture_output=True, text=True, check=False)
        if done.returncode != 0:
            raise SystemExit(f"memory child failed: {done.stderr.strip()[-500:]}")
    return int(done.stdout.split()[-1]) / 1024**2  # kB


def quality(survey: Path, n: int, variants: list[tuple[str, int, int | None]],
            workers: int) -> list[tuple[str, float, float]]:
    from seacolour.evaluate import evaluate_survey

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        part = subset(survey, n, Path(tmp) / "survey")
        for name, grid, sample in variants:
            start = time.perf_counter()
            model = fit_survey(part, out=Path(tmp) / f"{name}.npz", grid=grid, sample=sample,
                               workers=1 if grid == 1 else workers)
            fit_s = time.perf_counter() - start
            out = correct_survey(part, model, Path(tmp) / name, workers=workers).written[0].parent
            index = evaluate_survey(part, out)["inconsistency_index"]["mean"]
            rows.append((name, fit_s, index))
            shutil.rmtree(out)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-images", type=int, default=300)
    parser.add_argument("--size", default="1360x1024")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--grid", type=int, default=4)
    parser.add_argument("--sample", type=int, default=200, help="0: all images")
    parser.add_argument("--workers", type=int, default=default_workers())
    parser.add_argument("--quality-images", type=int, default=100)
    parser.add_argument("--skip-quality", action="store_true")
    parser.add_argument("--skip-memory", action="store_true")
    args = parser.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))
    survey = cached_survey(args.n_images, size, args.seed)
    sample = args.sample or None

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"python {platform.python_version()}; survey: {args.n_images} images "
          f"{size[0]}x{size[1]}; workers {args.workers}, grid {args.grid}, sample {sample}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        # Warm the page cache and the numba caches once, so every timing below sees the same.
        io_floor(survey, tmp / "warm", args.workers, np.zeros((*size[::-1], 3)))
        start = time.perf_counter()
        model = fit_survey(survey, out=tmp / "model.npz", grid=args.grid, sample=sample,
                           seed=args.seed, workers=args.workers)
        fit_s = time.perf_counter() - start
        payload = output_like(survey, model)
        # The machine is shared: measure the floor before and after `correct`, use the mean.
        floor_a = io_floor(survey, tmp / "floor", args.workers, payload)
        start = time.perf_counter()
        correct_survey(survey, model, tmp / "corrected", workers=args.workers)
        correct_s = time.perf_counter() - start
        floor_b = io_floor(survey, tmp / "floor", args.workers, payload)
        floor = 0.5 * (floor_a + floor_b)
    per = 1000 / args.n_images
    print(f"I/O floor, {args.workers} threads      : {floor:7.1f} s  ({floor * per:6.1f} "
          f"ms/image; {floor_a:.1f} s before and {floor_b:.1f} s after correct)")
    print(f"fit                        : {fit_s:7.1f} s  = {fit_s / floor:.2f} x floor")
    print(f"correct                    : {correct_s:7.1f} s  = {correct_s / floor:.2f} x floor")
    total = (fit_s + correct_s) / floor
    print(f"(fit + correct) / floor    : {total:.2f}   (target <= 1.5: "
          f"{'met' if total <= 1.5 else 'NOT met'})")

    if not args.skip_quality:
        n = min(args.quality_images, args.n_images)
        variants = [("all images, grid 1", 1, None), ("all images, grid 2", 2, None),
                    (f"all images, grid {args.grid}", args.grid, None),
                    ("all images, grid 8", 8, None),
                    (f"sample {n // 2}, grid {args.grid}", args.grid, n // 2)]
        print(f"\ninconsistency index (mean; lower is better) on the first {n} images:")
        for name, fit_time, index in quality(survey, n, variants, args.workers):
            print(f"  {name:28s}: {index:.4f}   (fit {fit_time:5.1f} s)")

    if not args.skip_memory:
        half = args.n_images // 2
        with tempfile.TemporaryDirectory() as tmp:
            small = subset(survey, half, Path(tmp) / "half")
            rss_half = peak_rss_gb(small, args.grid, args.sample)
            rss_full = peak_rss_gb(survey, args.grid, args.sample)
        print(f"\npeak RSS fit+correct, {half} images : {rss_half:.2f} GB")
        print(f"peak RSS fit+correct, {args.n_images} images : {rss_full:.2f} GB   "
              f"(ratio {rss_full / rss_half:.3f}; target <= 1.10 and < 4 GB)")
    print(json.dumps({"floor_s": floor, "fit_s": fit_s, "correct_s": correct_s,
                      "ratio": total}))


if __name__ == "__main__":
    main()
