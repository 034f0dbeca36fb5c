"""Acceptance of ``--mode auto`` on the simulator presets, measured side by side in one run.

For each preset (``default``, ``eq7``, ``biased``; 200 images at 340x256 by default):
``seacolour run --compare`` with the default mode (auto) corrects with the chosen mode and
the paper's three, and evaluates every set on the mesh and on the SfM tracks. Prints per
preset:

* every set's mesh index, track index (all and held-out) and structure kept;
* the mode auto chose and the candidates' held-out scores from the model;
* auto's result over the best single mode's, on the held-out tracks and on the mesh
  (target: within 5%, i.e. ratio <= 1.05);
* whether the track measure ranks the paper's three modes as the mesh measure does;
* the least structure kept by the default output (target >= 0.85).

Run: ``.venv/bin/python benchmarks/bench_auto.py`` (``--n-images``, ``--size``,
``--presets``). Surveys are simulated once into ``benchmarks/.cache/``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_pipeline import cached_survey  # noqa: E402
from seacolour.correct import PAPER_MODES  # noqa: E402
from seacolour.model import load_model  # noqa: E402
from seacolour.pipeline import run_survey  # noqa: E402


def one_preset(preset: str, n_images: int, size: tuple[int, int], tmp: Path) -> dict:
    survey = cached_survey(n_images, size, 0, preset)
    start = time.perf_counter()
    result = run_survey(survey, tmp / preset, compare=True, report=False)
    seconds = time.perf_counter() - start
    selection = load_model(result.model).selection
    return {"metrics": result.metrics, "selection": selection, "seconds": seconds}


def ranking(metrics: dict, key: str) -> list[str]:
    return sorted(PAPER_MODES, key=lambda m: metrics[m][key]["mean"])


def report(preset: str, row: dict) -> tuple[float, float, bool, float]:
    metrics, selection = row["metrics"], row["selection"]
    chosen = selection["chosen"]
    print(f"\npreset {preset} ({row['seconds']:.0f} s): auto chose {chosen!r}"
          + ("" if selection.get("beats_raw") else " (no mode beats raw)"))
    print(f"  {'set':12s} {'mesh':>7s} {'tracks':>7s} {'held':>7s} {'struct':>7s}")
    for name, m in metrics.items():
        print(f"  {name:12s} {m['inconsistency_index']['mean']:7.4f} "
              f"{m['correspondence_index']['mean']:7.4f} {m['held_out_index']['mean']:7.4f} "
              f"{m.get('structure_kept', 1.0):7.3f}")
    print("  candidates (held-out, structure): " + ", ".join(
        f"{k} {v['held_out']['mean']:.4f}/{v['structure']:.2f}"
        for k, v in selection["candidates"].items() if v["held_out"]))
    scores = {k: v["held_out"]["mean"] for k, v in selection["candidates"].items()
              if v["held_out"]}
    held_ratio = scores[chosen] / min(scores.values())
    singles = [m for m in metrics if m != "raw"]
    mesh_ratio = (metrics[chosen]["inconsistency_index"]["mean"]
                  / min(metrics[m]["inconsistency_index"]["mean"] for m in singles))
    agree = ranking(metrics, "held_out_index") == ranking(metrics, "inconsistency_index")
    structure = metrics[chosen].get("structure_kept", 1.0)
    print(f"  auto / best single mode: held-out {held_ratio:.3f}, mesh {mesh_ratio:.3f} "
          f"(target <= 1.05); paper modes ranked by tracks "
          f"{' < '.join(ranking(metrics, 'held_out_index'))}, by mesh "
          f"{' < '.join(ranking(metrics, 'inconsistency_index'))}: "
          f"{'agree' if agree else 'DISAGREE'}; structure kept {structure:.3f}")
    return held_ratio, mesh_ratio, agree, structure


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-images", type=int, default=200)
    parser.add_argument("--size", default="340x256")
    parser.add_argument("--presets", default="default,eq7,biased")
    args = parser.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for preset in args.presets.split(","):
            row = one_preset(preset, args.n_images, size, Path(tmp))
            results.append(report(preset, row))
    print("\nsummary: worst auto / best single mode on held-out tracks "
          f"{max(r[0] for r in results):.3f}, on the mesh {max(r[1] for r in results):.3f}; "
          f"rankings agree on {sum(r[2] for r in results)} of {len(results)} presets; "
          f"least structure kept {min(r[3] for r in results):.3f}")


if __name__ == "__main__":
    main()
