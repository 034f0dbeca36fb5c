"""Benchmark: robust (outlier-rejecting) statistics against plain moments, with marine snow.

Prints, measured in one run on the cached 200-image default survey:

* the wall time of the statistics pass (:func:`seacolour.pipeline.survey_stats`) with plain
  and with robust statistics (outlier prior + rejecting pass), and their ratio;
* for the paper's modes (grey world, per-pixel grey world, attenuation), the inconsistency
  index on the clean survey of a model fitted with plain or robust statistics, on the clean
  images and on a copy of them with synthetic marine snow (bright small soft discs, 400 per
  frame, sized with the image; ranges, sfm and mesh shared through symlinks). The
  snowy fits are applied to the clean images, so the index measures what the snow did to
  the statistics alone, not the snow left in the images;
* the same on the ``field`` preset (its own marine snow), once ``/tmp/h/FIELD_READY``
  exists, with the albedo R^2 against its truth folder.

Exposure normalisation is off in the fits of the default survey (which has none to
normalise; the benchmark isolates the statistics) and ``auto`` on ``field`` (its
auto-exposure is not recorded), the same for plain and robust statistics.
Run: ``.venv/bin/python benchmarks/bench_outliers.py`` (``--n-images``, ``--size``;
``--skip-timing`` / ``--skip-field`` / ``--timing-only`` for a quick look).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_pipeline import cached_survey  # noqa: E402
from seacolour.evaluate import evaluate_survey  # noqa: E402
from seacolour.pipeline import correct_survey, fit_survey, survey_stats  # noqa: E402
from seacolour.scheduler import default_workers  # noqa: E402
from seacolour.survey import discover_survey  # noqa: E402
from seacolour.survey.io import read_image, write_image  # noqa: E402

MODES = ("greyworld", "pixel", "attenuation")
FIELD_READY = Path("/tmp/h/FIELD_READY")


def add_snow(image: np.ndarray, rng: np.random.Generator, per_frame: float = 400.0
             ) -> tuple[np.ndarray, float]:
    """``image`` with marine snow: soft bright discs, and the fraction of pixels touched.

    ``per_frame`` particles of radius 1.5-6 px at 1360x1024, the radius scaled with the
    image width: the particles are the same in the scene whatever the resolution, so the
    fraction of the pixels they touch (2.9% at 340x256) is too. Each is lit near white (slightly
    less red: a short path through water) at 30-100% of full scale and blends over the
    seabed by its antialiased coverage.
    """
    h, w, _ = image.shape
    scale = w / 1360.0
    count = rng.poisson(per_frame)
    out = image.copy()
    touched = np.zeros((h, w), bool)
    for _ in range(count):
        r = rng.uniform(1.5, 6.0) * scale
        cy, cx = rng.uniform(0, h), rng.uniform(0, w)
        level = rng.uniform(0.3, 1.0) * np.array([0.85, 1.0, 1.0], np.float32)
        y0, y1 = max(0, int(cy - r - 2)), min(h, int(cy + r + 3))
        x0, x1 = max(0, int(cx - r - 2)), min(w, int(cx + r + 3))
        yy, xx = np.mgrid[y0:y1, x0:x1]
        dist = np.hypot(yy + 0.5 - cy, xx + 0.5 - cx)
        # Coverage of a pixel by the disc, with a one-pixel soft edge; a disc smaller than
        # a pixel covers it by its area.
        alpha = np.clip(r + 0.5 - dist, 0.0, 1.0) * min(1.0, np.pi * r * r)
        alpha = alpha.astype(np.float32)[..., None]
        patch = out[y0:y1, x0:x1]
        out[y0:y1, x0:x1] = patch * (1 - alpha) + level * alpha
        touched[y0:y1, x0:x1] |= alpha[..., 0] > 0.05
    return out, float(touched.mean())


def snowy_copy(survey: Path, dest: Path, seed: int = 7) -> tuple[Path, float]:
    """A copy of ``survey`` with snow in every image (ranges, sfm, mesh: symlinks)."""
    found = discover_survey(survey)
    (dest / "images").mkdir(parents=True)
    for name in ("ranges", "sfm"):
        if (survey / name).exists():
            (dest / name).symlink_to((survey / name).resolve())
    if found.mesh is not None:
        (dest / found.mesh.name).symlink_to(found.mesh.resolve())
    rng = np.random.default_rng(seed)
    fractions = []
    for item in found.items:
        image, fraction = add_snow(read_image(item.image), rng)
        write_image(dest / "images" / f"{item.stem}.png", image, "png16")
        fractions.append(fraction)
    return dest, float(np.mean(fractions))


def time_stats(survey: Path, workers: int, repeat: int) -> tuple[float, float]:
    items = discover_survey(survey).items
    survey_stats(items[:8], workers=workers, reject_outliers=True)  # compile the kernels
    times = {False: [], True: []}
    for _ in range(repeat):
        for robust in (False, True):
            start = time.perf_counter()
            survey_stats(items, workers=workers, reject_outliers=robust)
            times[robust].append(time.perf_counter() - start)
    return float(np.median(times[False])), float(np.median(times[True]))


def index_of(fit_on: Path, evaluate_on: Path, mode: str, robust: bool, tmp: Path,
             workers: int, truth: Path | None = None, exposure: str = "off"
             ) -> tuple[float, float | None, dict]:
    """Fit ``mode`` on ``fit_on``, correct ``evaluate_on``'s images, score them there."""
    tag = f"{fit_on.name}-{mode}-{'robust' if robust else 'plain'}"
    model = fit_survey(fit_on, mode=mode, out=tmp / f"{tag}.npz", exposure=exposure,
                       workers=workers, reject_outliers=robust, overwrite=True)
    out = correct_survey(evaluate_on, model, tmp / tag, workers=workers).written[0].parent
    metrics = evaluate_survey(evaluate_on, out, truth)
    shutil.rmtree(out)
    from seacolour.model import load_model

    survey = load_model(model).survey or {}
    r2 = metrics.get("albedo_r2", {}).get("mean") if truth is not None else None
    return float(metrics["inconsistency_index"]["mean"]), r2, survey.get("outliers", {})


def table(title: str, rows: dict[str, dict[str, float]]) -> None:
    print(f"\n{title}")
    print(f"{'mode':<12} {'plain':>8} {'robust':>8} {'robust/plain':>13}")
    for mode, row in rows.items():
        print(f"{mode:<12} {row['plain']:8.4f} {row['robust']:8.4f} "
              f"{row['robust'] / row['plain']:13.3f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-images", type=int, default=200)
    parser.add_argument("--size", type=int, nargs=2, default=(340, 256))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=default_workers())
    parser.add_argument("--repeat", type=int, default=3, help="timing repetitions (median)")
    parser.add_argument("--skip-timing", action="store_true")
    parser.add_argument("--skip-field", action="store_true")
    parser.add_argument("--timing-only", action="store_true")
    parser.add_argument("--json", type=Path, help="also write the numbers here")
    args = parser.parse_args()
    size = tuple(args.size)
    clean = cached_survey(args.n_images, size, args.seed)
    results: dict = {"survey": str(clean), "workers": args.workers}
    if not args.skip_timing:
        plain_s, robust_s = time_stats(clean, args.workers, args.repeat)
        results["timing"] = {"plain_s": plain_s, "robust_s": robust_s,
                             "ratio": robust_s / plain_s}
        print(f"statistics pass, {args.n_images} images at {size[0]}x{size[1]}, "
              f"{args.workers} workers (median of {args.repeat}): plain {plain_s:.2f} s, "
              f"robust {robust_s:.2f} s, ratio {robust_s / plain_s:.2f}")
    with tempfile.TemporaryDirectory() as tmp_name:
        if not args.timing_only:
            quality(args, clean, size, Path(tmp_name), results)
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=1))


def quality(args: argparse.Namespace, clean: Path, size: tuple[int, int], tmp: Path,
            results: dict) -> None:
    """The index tables: default survey without and with snow, then the field preset."""
    snowy, fraction = snowy_copy(clean, tmp / "snowy")
    print(f"synthetic snow touches {100 * fraction:.2f}% of the pixels per frame")
    results["snow_fraction"] = fraction
    for label, fit_on in (("clean", clean), ("snow", snowy)):
        rows = {}
        for mode in MODES:
            plain, _, _ = index_of(fit_on, clean, mode, False, tmp, args.workers)
            robust, _, info = index_of(fit_on, clean, mode, True, tmp, args.workers)
            rows[mode] = {"plain": plain, "robust": robust, **info}
        results[label] = rows
        table(f"index on the clean survey, fitted on the {label} images", rows)
    if not args.skip_field and FIELD_READY.exists():
        field = cached_survey(args.n_images, size, args.seed, preset="field")
        truth = field.with_name(field.name + "-truth")
        rows = {}
        for mode in MODES:
            plain, r2p, _ = index_of(field, field, mode, False, tmp, args.workers, truth,
                                     "auto")
            robust, r2r, info = index_of(field, field, mode, True, tmp, args.workers,
                                         truth, "auto")
            rows[mode] = {"plain": plain, "robust": robust, "r2_plain": r2p,
                          "r2_robust": r2r, **info}
        results["field"] = rows
        table("field preset (its own snow), index on the field survey", rows)
        for mode, row in rows.items():
            print(f"  {mode}: albedo R^2 plain {row['r2_plain']}, robust {row['r2_robust']}")
    elif not args.skip_field:
        print(f"\nfield preset: not run ({FIELD_READY} does not exist yet)")


if __name__ == "__main__":
    main()
