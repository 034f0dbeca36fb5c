"""The paper's attenuation mode (Eq. 18-22) against per-pixel grey world and the Eq. 7 oracle.

For each preset (``default``, ``eq7``, ``biased``, and ``field`` when that preset exists;
200 images at 340x256 by default, simulated once into ``benchmarks/.cache/`` by
:func:`bench_pipeline.cached_survey`), measured side by side in one run:

* ``raw``: the survey's images as they are;
* ``pixel``: per-pixel grey world (Eq. 15-17);
* ``attenuation``: the paper's mode as ``fit_survey(mode="attenuation")`` fits it (b and c
  measured on the SfM tracks and combined with per-range grey world's by their errors);
* ``grey-world b``: the same with b and c left to per-range grey world (Eq. 21), as before;
* ``oracle`` (``eq7`` only, whose images follow Eq. 7 exactly): the images corrected with
  the true ``a(u, v, λ)``, ``b(λ)``, ``c(λ)`` of the truth folder (``a.tif``,
  ``params.json``), ``R = (I - c) / (a exp(-b d))``.

Each set is scored by :func:`seacolour.evaluate.evaluate_survey`: the inconsistency index on
the mesh per channel, and on all / held-out SfM tracks. Also printed: the attenuation fit's
outcome counts and its ``b`` (median over cells) against the truth. Targets (issue #13):
``eq7``: attenuation at most 3x the oracle's index, ``b`` within 10%; ``field``:
attenuation below pixel in every channel.

Run: ``.venv/bin/python benchmarks/bench_attenuation.py`` (``--n-images``, ``--size``,
``--presets``).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_pipeline import cached_survey  # noqa: E402
from seacolour.evaluate import evaluate_survey  # noqa: E402
from seacolour.fit import fit_attenuation  # noqa: E402
from seacolour.model import load_model  # noqa: E402
from seacolour.pipeline import correct_survey, fit_survey  # noqa: E402
from seacolour.simulate import PRESETS  # noqa: E402
from seacolour.stages import fit as fit_stage  # noqa: E402
from seacolour.survey import discover_survey, load_item, write_image  # noqa: E402

#: Mean mesh index of the attenuation mode before issue #13 (b, c and a* per cell, hard
#: fallbacks to Eq. 15, unknown ranges by Eq. 15), measured by this script on the same
#: cached surveys: for reference (the "no worse than today" target).
BEFORE = {"eq7": 0.0364, "default": 0.0674, "biased": 0.0988}


def oracle(survey: Path, truth: Path, out: Path) -> Path:
    """Eq. 7 inverted with the true parameters, on the survey's own range maps."""
    import tifffile

    info = json.loads((truth / "params.json").read_text())["eq7"]
    a = tifffile.imread(truth / "a.tif").astype(np.float64)
    b, c = np.asarray(info["b"], float), np.asarray(info["c"], float)
    out.mkdir(parents=True, exist_ok=True)
    for item in discover_survey(survey).items:
        image, ranges = load_item(item)
        with np.errstate(invalid="ignore", over="ignore"):
            albedo = (image - c) / (a * np.exp(-b * ranges[..., None].astype(np.float64)))
        albedo = np.where(np.isfinite(albedo), albedo, 0.0)
        write_image(out / f"{item.stem}.png", np.clip(albedo, 0.0, 1.0), "png16")
    return out


def scores(metrics: dict) -> dict:
    return {"index": metrics["inconsistency_index"],
            "tracks": metrics.get("correspondence_index", {}).get("mean", float("nan")),
            "held": metrics.get("held_out_index", {}).get("mean", float("nan"))}


def _grey_world_only(stats, fitting, scheduler, samples, gains):
    """The attenuation fit as before #13's tracks: b and c from per-range grey world."""
    return fit_attenuation(stats, robust=fitting.robust,
                           mapper=lambda func, jobs: scheduler.map(func, jobs))


def one_preset(preset: str, n_images: int, size: tuple[int, int], tmp: Path) -> dict:
    survey = cached_survey(n_images, size, 0, preset)
    truth = survey.parent / f"{survey.name}-truth"
    start = time.perf_counter()
    rows = {"raw": scores(evaluate_survey(survey, survey / "images"))}
    model = fit_survey(survey, mode="attenuation", out=tmp / "attenuation.npz", sample=None)
    params = load_model(model)
    # the same fit with b and c left to per-range grey world (nothing pinned by the tracks)
    measured = fit_stage._attenuation
    fit_stage._attenuation = _grey_world_only
    try:
        grey = load_model(fit_survey(survey, mode="attenuation", out=tmp / "grey.npz",
                                     sample=None))
    finally:
        fit_stage._attenuation = measured
    for mode, source in (("pixel", params.with_mode("pixel")), ("attenuation", params),
                         ("grey-world b", grey)):
        correct_survey(survey, source, tmp / mode)
        rows[mode] = scores(evaluate_survey(survey, tmp / mode))
    info = json.loads((truth / "params.json").read_text())
    if (truth / "a.tif").exists():
        rows["oracle"] = scores(evaluate_survey(survey, oracle(survey, truth, tmp / "oracle")))
    fit = params.fit
    return {"rows": rows, "seconds": time.perf_counter() - start,
            "b": np.median(fit.b.reshape(-1, 3), axis=0).tolist(),
            "c": np.median(fit.c.reshape(-1, 3), axis=0).tolist(),
            "grey_b": np.median(grey.fit.b.reshape(-1, 3), axis=0).tolist(),
            "tracks": fit.options.get("b_tracks"),
            "true_b": info.get("eq7", {}).get("b", info["params"]["attenuation"]),
            "true_c": info.get("eq7", {}).get("c"),
            "diagnostics": fit.diagnostics}


def report(preset: str, result: dict) -> None:
    print(f"\npreset {preset} ({result['seconds']:.0f} s): mesh index R / G / B / mean, "
          "tracks all / held-out")
    for mode, row in result["rows"].items():
        idx = row["index"]
        print(f"  {mode:12s} {idx['R']:.4f} / {idx['G']:.4f} / {idx['B']:.4f} / "
              f"{idx['mean']:.4f}   tracks {row['tracks']:.4f} / {row['held']:.4f}")
    print("  attenuation b (median over cells) " + " / ".join(f"{v:.4f}" for v in result["b"])
          + "   true " + " / ".join(f"{v:.4f}" for v in result["true_b"]))
    print("  grey-world b (median over cells) "
          + " / ".join(f"{v:.4f}" for v in result["grey_b"]))
    if result["tracks"]:
        tracks = result["tracks"]
        print("  b on the SfM tracks " + " / ".join(
            "n/a" if b is None else f"{b:.4f} +/- {e:.4f}"
            for b, e in zip(tracks["b"], tracks["error"], strict=True))
              + " (weights " + " / ".join(f"{w:.2f}" for w in tracks["weight"])
              + "; grey world's +/- " + " / ".join(
                  f"{e:.4f}" for e in tracks["grey_world_error"]) + ")")
    if result["true_c"] is not None:
        print("  attenuation c (median over cells) "
              + " / ".join(f"{v:.4f}" for v in result["c"]) + "   true "
              + " / ".join(f"{v:.4f}" for v in result["true_c"]))
    print(f"  fit outcomes (cell-channels): {result['diagnostics']}")


def verdict(results: dict) -> None:
    print("\ntargets")
    if "eq7" in results:
        rows = results["eq7"]["rows"]
        ratio = rows["attenuation"]["index"]["mean"] / rows["oracle"]["index"]["mean"]
        grey = rows["grey-world b"]["index"]["mean"] / rows["oracle"]["index"]["mean"]
        print(f"  eq7: attenuation / oracle {ratio:.2f} (target <= 3): "
              f"{'ok' if ratio <= 3 else 'MISSED'} (attenuation "
              f"{rows['attenuation']['index']['mean']:.4f}, grey-world b {grey:.2f}x, "
              f"before #13 {BEFORE['eq7']:.4f})")
        b, true = results["eq7"]["b"], results["eq7"]["true_b"]
        err = max(abs(f / t - 1) for f, t in zip(b, true, strict=True))
        print(f"  eq7: b largest relative error {err:.3f} (target <= 0.10): "
              f"{'ok' if err <= 0.10 else 'MISSED'}")
    if "field" in results:
        rows = results["field"]["rows"]
        worst = max(rows["attenuation"]["index"][c] / rows["pixel"]["index"][c] for c in "RGB")
        print(f"  field: attenuation / pixel, worst channel {worst:.3f} (target < 1): "
              f"{'ok' if worst < 1 else 'MISSED'}")
    for name in ("default", "biased"):
        if name in results:
            rows = results[name]["rows"]
            now = rows["attenuation"]["index"]["mean"]
            print(f"  {name}: attenuation {now:.4f} (before #13: {BEFORE[name]:.4f}; target "
                  f"no worse): {'ok' if now <= BEFORE[name] else 'MISSED'}; grey-world b "
                  f"{rows['grey-world b']['index']['mean']:.4f}; pixel "
                  f"{rows['pixel']['index']['mean']:.4f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-images", type=int, default=200)
    parser.add_argument("--size", default="340x256")
    default = ",".join(p for p in ("default", "eq7", "biased", "field") if p in PRESETS)
    parser.add_argument("--presets", default=default)
    args = parser.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))
    results = {}
    for preset in args.presets.split(","):
        with tempfile.TemporaryDirectory() as tmp:
            results[preset] = one_preset(preset, args.n_images, size, Path(tmp))
        report(preset, results[preset])
    verdict(results)


if __name__ == "__main__":
    main()
