"""Acceptance of issue #13 (field physics), measured side by side in one run.

Presets (200 images at 340x256 by default, simulated once into ``benchmarks/.cache/``):
``default``, ``biased``, ``eq7``, ``field`` and the default preset with 1 cm and 3 cm of mesh
noise (``mesh_noise``). For each: the raw images, per-pixel grey world (``pixel``), the paper's
attenuation mode and ``multiview`` are fitted on the survey (its own, imperfect, SfM and
ranges), corrected and evaluated on the mesh (index per channel), on held-out SfM tracks and
against the true albedo (R²). Then it prints the targets:

* ``field``: multiview <= 1.5x its own ``default`` index and <= 1/2 of attenuation's on
  ``field``; albedo R² >= 0.90; per-image exposure within 3% of the truth (one global factor
  aside); strobe power ratio within 10%; attenuation below pixel in every channel;
* ``eq7``: attenuation <= 3x the index of the Eq. 7 oracle (the true a, b, c), b within 10%;
* mesh noise 1 / 3 cm: multiview <= 1.5x / 3x its noise-free index and never worse than
  attenuation.

Run: ``.venv/bin/python benchmarks/bench_field.py`` (``--n-images``, ``--size``,
``--presets``).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_pipeline import CACHE  # noqa: E402
from seacolour.evaluate import evaluate_survey  # noqa: E402
from seacolour.model import load_model  # noqa: E402
from seacolour.pipeline import correct_survey, fit_survey  # noqa: E402
from seacolour.simulate import PRESETS, simulate_survey  # noqa: E402
from seacolour.survey import discover_survey, read_image, read_range, write_image  # noqa: E402

VARIANTS = {"default": "default", "biased": "biased", "eq7": "eq7", "field": "field",
            "noise1cm": ("default", 0.01), "noise3cm": ("default", 0.03)}


def cached(name: str, n_images: int, size: tuple[int, int]) -> Path:
    """The survey of a variant, simulated once (same folder names as bench_pipeline's)."""
    spec = VARIANTS[name]
    tag = "" if name == "default" else f"-{name}"
    root = CACHE / f"survey-{n_images}-{size[0]}x{size[1]}-s0{tag}"
    if not (root / ".complete").exists():
        params = PRESETS[spec] if isinstance(spec, str) else replace(PRESETS[spec[0]],
                                                                     mesh_noise=spec[1])
        print(f"simulating {n_images} images at {size[0]}x{size[1]} ({name}) into {root} "
              "(once) ...", flush=True)
        simulate_survey(root, preset=params, n_images=n_images, size=size, seed=0,
                        overwrite=True)
        (root / ".complete").write_text("ok")
    return root


def scores(metrics: dict) -> dict:
    return {"index": metrics["inconsistency_index"],
            "held": metrics.get("held_out_index", {}).get("mean", float("nan")),
            "r2": metrics.get("albedo_r2", {}).get("mean", float("nan")),
            "structure": metrics.get("structure_kept", 1.0)}


def eq7_oracle(survey: Path, truth: Path, out: Path) -> Path:
    """Correct with the true a(u, v, λ), b(λ), c(λ) of Eq. 7: R = (I - c) / (a exp(-b d))."""
    import tifffile

    info = json.loads((truth / "params.json").read_text())["eq7"]
    a = tifffile.imread(truth / "a.tif").astype(np.float64)
    b, c = np.asarray(info["b"]), np.asarray(info["c"])
    out.mkdir(parents=True, exist_ok=True)
    for item in discover_survey(survey).items:
        image = read_image(item.image).astype(np.float64)
        d = read_range(truth / "ranges" / f"{item.stem}.tif").astype(np.float64)
        albedo = (image - c) / (a * np.exp(-b * d[..., None]))
        albedo = np.where(np.isfinite(albedo), albedo, 0.0)
        write_image(out / f"{item.stem}.png", np.clip(albedo, 0.0, 1.0), "png16")
    return out


def multiview_checks(model: Path, truth: Path) -> dict:
    """Per-image exposure (the exposure stage's gain times the multiview fit's own) and the
    strobes' power ratio per channel, against the truth."""
    params = load_model(model)
    mv = params.multiview
    out: dict = {}
    exposure_file = truth / "exposure.json"
    if exposure_file.exists() and mv.views:
        true = json.loads(exposure_file.read_text())
        own = np.ones(len(mv.views)) if mv.view_gain is None else np.asarray(mv.view_gain)
        gains = {stem: params.gain(stem) * g for stem, g in zip(mv.views, own, strict=True)}
        stems = sorted(set(true) & set(gains))
        ratio = np.log([gains[s] / true[s] for s in stems])
        ratio -= np.median(ratio)  # one global factor aside
        error = np.abs(np.expm1(ratio))
        out["exposure_error"] = (float(np.median(error)), float(np.percentile(error, 95)))
    lighting_file = truth / "lighting.json"
    if lighting_file.exists() and mv.strobe_power is not None:
        strobes = json.loads(lighting_file.read_text())["strobes"]
        true = np.asarray(strobes[1]["output"]) / np.asarray(strobes[0]["output"])
        fitted = np.asarray(mv.strobe_power)
        fitted = fitted[1] / fitted[0]
        out["strobe_ratio"] = (fitted.tolist(), true.tolist())
    return out


def one(name: str, n_images: int, size: tuple[int, int], tmp: Path) -> dict:
    survey = cached(name, n_images, size)
    truth = survey.parent / f"{survey.name}-truth"
    start = time.perf_counter()
    rows = {"raw": scores(evaluate_survey(survey, survey / "images", truth))}
    att_model = fit_survey(survey, mode="attenuation", out=tmp / "attenuation.npz",
                           sample=None)
    mv_model = fit_survey(survey, mode="multiview", out=tmp / "multiview.npz", sample=None)
    params = load_model(att_model)
    for mode, model in (("pixel", params.with_mode("pixel")), ("attenuation", att_model),
                        ("multiview", mv_model)):
        correct_survey(survey, model, tmp / mode)
        rows[mode] = scores(evaluate_survey(survey, tmp / mode, truth, reference=survey / "images"))
    extra: dict = {"b": np.median(params.fit.b.reshape(-1, 3), axis=0).tolist(),
                   "true_b": json.loads((truth / "params.json").read_text())["attenuation"]}
    if name == "eq7":
        rows["oracle"] = scores(evaluate_survey(survey, eq7_oracle(survey, truth, tmp / "oracle"),
                                                truth))
    extra.update(multiview_checks(mv_model, truth))
    return {"rows": rows, "extra": extra, "seconds": time.perf_counter() - start}


def show(name: str, result: dict) -> None:
    print(f"\n{name} ({result['seconds']:.0f} s): mesh index R / G / B / mean, held-out tracks, "
          "albedo R², structure kept")
    for mode, row in result["rows"].items():
        idx = row["index"]
        print(f"  {mode:12s} {idx['R']:.4f} / {idx['G']:.4f} / {idx['B']:.4f} / "
              f"{idx['mean']:.4f}   held {row['held']:.4f}   R² {row['r2']:.3f}   "
              f"struct {row['structure']:.3f}")
    extra = result["extra"]
    print("  attenuation b fitted " + " / ".join(f"{v:.3f}" for v in extra["b"]) + "  true "
          + " / ".join(f"{v:.3f}" for v in extra["true_b"]))


def verdict(results: dict) -> None:
    print("\ntargets")

    def mean(name: str, mode: str) -> float:
        return results[name]["rows"][mode]["index"]["mean"]

    def line(text: str, value: float, target: str, ok: bool) -> None:
        print(f"  {text:72s} {value:8.3f}  (target {target})  {'ok' if ok else 'MISSED'}")

    if "field" in results:
        rows, extra = results["field"]["rows"], results["field"]["extra"]
        if "default" in results:
            ratio = mean("field", "multiview") / mean("default", "multiview")
            line("field: multiview / its default-preset index", ratio, "<= 1.5", ratio <= 1.5)
        ratio = mean("field", "multiview") / mean("field", "attenuation")
        line("field: multiview / attenuation", ratio, "<= 0.5", ratio <= 0.5)
        r2 = rows["multiview"]["r2"]
        line("field: multiview albedo R²", r2, ">= 0.90", r2 >= 0.90)
        if "exposure_error" in extra:
            median, p95 = extra["exposure_error"]
            line(f"field: per-image exposure error, 95th pct (median {median:.3f})", p95,
                 "<= 0.03", p95 <= 0.03)
        else:
            print("  field: per-image exposure: the multiview fit gives no per-image gains")
        if "strobe_ratio" in extra:
            fitted, true = extra["strobe_ratio"]
            err = max(abs(f / t - 1) for f, t in zip(fitted, true, strict=True))
            line("field: strobe power ratio, worst channel error (fitted "
                 + "/".join(f"{v:.2f}" for v in fitted) + ", true "
                 + "/".join(f"{v:.2f}" for v in true) + ")", err, "<= 0.10", err <= 0.10)
        else:
            print("  field: strobe power ratio: the multiview fit gives no strobe powers")
        att, px = rows["attenuation"]["index"], rows["pixel"]["index"]
        worst = max(att[c] / px[c] for c in "RGB")
        line("field: attenuation / pixel, worst channel", worst, "< 1", worst < 1)
    if "eq7" in results:
        ratio = mean("eq7", "attenuation") / mean("eq7", "oracle")
        line("eq7: attenuation / Eq. 7 oracle", ratio, "<= 3", ratio <= 3)
        extra = results["eq7"]["extra"]
        err = max(abs(f / t - 1) for f, t in zip(extra["b"], extra["true_b"], strict=True))
        line("eq7: b recovered, largest relative error", err, "<= 0.10", err <= 0.10)
    for name, factor in (("noise1cm", 1.5), ("noise3cm", 3.0)):
        if name in results and "default" in results:
            ratio = mean(name, "multiview") / mean("default", "multiview")
            line(f"{name}: multiview / noise-free", ratio, f"<= {factor}", ratio <= factor)
            ratio = mean(name, "multiview") / mean(name, "attenuation")
            line(f"{name}: multiview / attenuation", ratio, "<= 1", ratio <= 1)
    for name in ("default", "biased"):
        if name in results:
            print(f"  {name}: multiview {mean(name, 'multiview'):.4f}, attenuation "
                  f"{mean(name, 'attenuation'):.4f} (README before #13: multiview 0.023 / 0.024)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-images", type=int, default=200)
    parser.add_argument("--size", default="340x256")
    parser.add_argument("--presets", default=",".join(VARIANTS))
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
    results = {}
    for name in args.presets.split(","):
        with tempfile.TemporaryDirectory() as tmp:
            results[name] = one(name, args.n_images, (width, height), Path(tmp))
        show(name, results[name])
    verdict(results)


if __name__ == "__main__":
    main()
