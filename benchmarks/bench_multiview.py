"""Acceptance of the multiview calibration against the paper's modes, on the simulator.

Prints, measured side by side in one run:

* for the ``default`` and ``biased`` presets (200 images at 340x256 by default, every image
  in the statistics): the inconsistency index per channel and the albedo R² against the
  simulator's truth for per-pixel grey world, the paper's attenuation mode, the robust
  attenuation fit and multiview; the ratios multiview / attenuation;
* the recovered water attenuation b(λ) against the simulated one, the fitted strobe
  positions against the simulated rig, and the residual disagreement;
* the lighting ``auto`` chose and why, the strobes' fitted power ratio and the per-image
  exposure recovered (the pipeline's exposure fit times multiview's own gains, one global
  factor aside) against the truth's ``lighting.json`` / ``exposure.json`` where it has them
  (the ``field`` preset, ``--presets default biased field``);
* the cost of the calibration at full size (``--cost-images`` images at 1360x1024, the
  cached survey of ``bench_pipeline.py``): ``fit --mode multiview`` against
  ``fit --mode attenuation``, in the same single pass over the images.

Run: ``.venv/bin/python benchmarks/bench_multiview.py`` (``--n-images``, ``--size``,
``--skip-cost``). Surveys are simulated once into ``benchmarks/.cache/``.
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
from seacolour.model import load_model  # noqa: E402
from seacolour.pipeline import correct_survey, fit_survey  # noqa: E402

VARIANTS = (("pixel", "pixel", False), ("attenuation", "attenuation", False),
            ("attenuation robust", "attenuation", True), ("multiview", "multiview", False))


def quality(survey: Path, truth: Path, tmp: Path) -> tuple[dict, dict]:
    rows, fitted = {}, {}
    for name, mode, robust in VARIANTS:
        model = tmp / f"{name.replace(' ', '-')}.npz"
        start = time.perf_counter()
        fit_survey(survey, mode=mode, robust=robust, out=model, sample=None)
        fit_s = time.perf_counter() - start
        out = tmp / name.replace(" ", "-")
        correct_survey(survey, model, out)
        metrics = evaluate_survey(survey, out, truth)
        rows[name] = {"index": metrics["inconsistency_index"],
                      "r2": metrics["albedo_r2"], "fit_s": fit_s}
        if mode == "multiview":
            params = load_model(model)
            fitted = params.multiview.summary()
            fitted["recovered"] = recovered(params, truth)
    return rows, fitted


def recovered(params, truth: Path) -> dict:
    """Per-image exposure (within 3%, one global factor aside) and the strobe power ratio
    against the truth, where the truth folder records them."""
    mv = params.multiview
    out: dict = {}
    exposure = truth / "exposure.json"
    if exposure.exists():
        true = json.loads(exposure.read_text())
        stems = [s for s in true if s in mv.views]
        got = np.array([params.gain(s) * mv.view_terms(s)[0] for s in stems])
        rel = got / np.array([true[s] for s in stems])
        rel /= np.exp(np.mean(np.log(rel)))
        out["exposure_within_3pct"] = float(np.mean(np.abs(rel - 1) < 0.03))
        out["exposure_median_error"] = float(np.median(np.abs(rel - 1)))
    lighting = truth / "lighting.json"
    if lighting.exists() and mv.strobe_power is not None:
        strobes = json.loads(lighting.read_text())["strobes"]
        out["power_ratio"] = (mv.strobe_power[1] / mv.strobe_power[0]).tolist()
        out["true_power_ratio"] = (np.array(strobes[1]["output"])
                                   / np.array(strobes[0]["output"])).tolist()
    return out


def print_quality(preset: str, rows: dict, fitted: dict, truth: dict) -> None:
    print(f"\npreset {preset}: inconsistency index (R / G / B / mean) and albedo R² (mean)")
    for name, row in rows.items():
        idx, r2 = row["index"], row["r2"]
        print(f"  {name:20s} {idx['R']:.4f} / {idx['G']:.4f} / {idx['B']:.4f} / "
              f"{idx['mean']:.4f}   R² {r2['mean']:.3f}   (fit {row['fit_s']:.1f} s)")
    mv, att, px = rows["multiview"]["index"], rows["attenuation"]["index"], rows["pixel"]["index"]
    print(f"  multiview / attenuation: {mv['mean'] / att['mean']:.3f} (mean); per channel "
          + " / ".join(f"{mv[c] / att[c]:.3f}" for c in "RGB"))
    print("  multiview below per-pixel grey world in every channel: "
          f"{all(mv[c] < px[c] for c in 'RGB')}")
    print(f"  lighting {fitted.get('lighting')}: {fitted.get('notes', {}).get('lighting', '')}")
    rec = fitted.get("recovered", {})
    if "exposure_within_3pct" in rec:
        print(f"  exposure within 3% (one factor aside): {100 * rec['exposure_within_3pct']:.0f}% "
              f"of images, median error {100 * rec['exposure_median_error']:.1f}%")
    if "power_ratio" in rec:
        print("  strobe power ratio fitted " + " / ".join(f"{v:.3f}" for v in rec["power_ratio"])
              + "  true " + " / ".join(f"{v:.3f}" for v in rec["true_power_ratio"]))
    b = np.array([fitted["attenuation"][c] for c in "RGB"])
    true_b = np.asarray(truth["attenuation"])
    print("  water attenuation b fitted " + " / ".join(f"{v:.4f}" for v in b)
          + "  true " + " / ".join(f"{v:.4f}" for v in true_b)
          + "  error " + " / ".join(f"{100 * (f / t - 1):+.1f}%" for f, t in zip(b, true_b,
                                                                              strict=True)))
    if "strobes" not in truth or "positions" not in truth["strobes"]:
        return
    fitted_pos = np.array([s["position"] for s in fitted["rig"]["strobes"]])
    true_pos = np.asarray(truth["strobes"]["positions"])
    error = np.linalg.norm(fitted_pos - true_pos, axis=1)
    axis = np.array(fitted["rig"]["strobes"][0]["axis"])
    tilt = np.degrees(np.arctan2(abs(axis[0]), axis[2]))
    print(f"  strobes fitted {fitted_pos.round(3).tolist()}  true {true_pos.tolist()}  "
          f"error {', '.join(f'{100 * e:.1f} cm' for e in error)}; tilt {tilt:.1f} deg "
          f"(true {truth['params']['strobe_tilt_deg']:g})")
    print("  residual disagreement across views (log): "
          + " / ".join(f"{fitted['residual'][c]:.4f}" for c in "RGB"))
    if fitted.get("strobe_power"):
        print("  beam profile (G, 0-80 deg): "
              + ", ".join(f"{v:.2f}" for v in fitted["beam_profile"]["G"]))


def cost(n_images: int) -> None:
    survey = cached_survey(n_images, (1360, 1024), 0)
    with tempfile.TemporaryDirectory() as tmp:
        times = {}
        for mode in ("attenuation", "multiview", "attenuation"):
            start = time.perf_counter()
            fit_survey(survey, mode=mode, out=Path(tmp) / f"{mode}.npz", overwrite=True)
            times.setdefault(mode, []).append(time.perf_counter() - start)
    att = float(np.mean(times["attenuation"]))
    mv = times["multiview"][0]
    print(f"\ncost at 1360x1024, {n_images} images (statistics from the default 200): "
          f"fit attenuation {att:.1f} s (mean of before/after), fit multiview {mv:.1f} s: "
          f"the calibration adds {mv - att:.1f} s and no pass over the images")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-images", type=int, default=200)
    parser.add_argument("--size", default="340x256")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cost-images", type=int, default=300)
    parser.add_argument("--skip-cost", action="store_true")
    parser.add_argument("--presets", nargs="+", default=["default", "biased"],
                        help="Simulator presets (field: the cached survey of bench_field.py).")
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
    for preset in args.presets:
        survey = cached_survey(args.n_images, (width, height), args.seed, preset)
        truth_dir = survey.parent / f"{survey.name}-truth"
        truth = json.loads((truth_dir / "params.json").read_text())
        with tempfile.TemporaryDirectory() as tmp:
            rows, fitted = quality(survey, truth_dir, Path(tmp))
        print_quality(preset, rows, fitted, truth)
    if not args.skip_cost:
        cost(args.cost_images)


if __name__ == "__main__":
    main()
