"""Benchmark: ``texture`` on meshes of up to a few million faces, time and peak memory.

Prints, measured side by side in one run, for the simulated 200-image survey at 340x256
(cached in ``benchmarks/.cache/``) and its mesh subdivided 0, 1 and 2 times (each
subdivision splits every triangle in four, so the surface and the range maps stay exactly
the same):

* wall time and peak RSS (``VmHWM``) of ``texture`` writing per-vertex colours (``.ply``)
  and a texture atlas (``.obj``), each in a fresh subprocess;
* the ratios between the largest mesh and the one four times smaller: memory should grow
  about linearly in the faces (a fixed number of bytes per point, images streamed one at a
  time), and stay under the target of 4 GB at a few million faces.

Run: ``.venv/bin/python benchmarks/bench_texture.py`` (``--levels``, ``--skip-obj``; the
first run simulates the survey, about a minute).
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_pipeline import cached_survey  # noqa: E402

CHILD = r"""
import json, sys, time
from pathlib import Path
from seacolour.texture import texture_model
survey, mesh, out = sys.argv[1:4]
start = time.perf_counter()
result = texture_model(survey, Path(survey) / "images", out, mesh=mesh)
seconds = time.perf_counter() - start
peak = next(int(line.split()[1]) / 1024.0 for line in
            Path("/proc/self/status").read_text().splitlines() if line.startswith("VmHWM:"))
print(json.dumps({"seconds": seconds, "peak_mb": peak, "points": result.points,
                  "unseen": result.unseen}))
"""

TARGET_GB = 4.0


def subdivided(survey: Path, levels: int, folder: Path) -> list[tuple[int, Path]]:
    """The survey's mesh subdivided 0..levels times: ``[(faces, path), ...]``."""
    import trimesh

    from seacolour.sfm.mesh import read_mesh, write_ply

    vertices, faces = read_mesh(survey / "mesh.ply")
    meshes = []
    for level in range(levels + 1):
        if level:
            vertices, faces = trimesh.remesh.subdivide(vertices, faces)
        path = folder / f"mesh-{level}.ply"
        write_ply(path, vertices, faces)
        meshes.append((len(faces), path))
    return meshes


def run(survey: Path, mesh: Path, out: Path) -> dict:
    done = subprocess.run([sys.executable, "-c", CHILD, str(survey), str(mesh), str(out)],
                          capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-images", type=int, default=200)
    parser.add_argument("--size", default="340x256")
    parser.add_argument("--levels", type=int, default=2, help="subdivisions of the mesh")
    parser.add_argument("--skip-obj", action="store_true")
    args = parser.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))
    survey = cached_survey(args.n_images, size, 0)
    print(f"machine: {platform.machine()}, python {platform.python_version()}; survey: "
          f"{args.n_images} images {size[0]}x{size[1]}")
    formats = ["ply"] if args.skip_obj else ["ply", "obj"]
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for faces, mesh in subdivided(survey, args.levels, tmp):
            for fmt in formats:
                result = run(survey, mesh, tmp / f"model-{faces}.{fmt}")
                rows[(fmt, faces)] = result
                print(f"{fmt}  {faces:>10,} faces: {result['seconds']:6.1f} s, peak RSS "
                      f"{result['peak_mb']:7.0f} MB ({result['peak_mb'] * 2**20 / faces:5.0f} "
                      f"bytes/face), {result['points']:,} points, {result['unseen']:,} unseen",
                      flush=True)
    counts = sorted({faces for _, faces in rows})
    if len(counts) >= 2:
        big, small = counts[-1], counts[-2]
        for fmt in formats:
            a, b = rows[(fmt, big)], rows[(fmt, small)]
            gb = a["peak_mb"] / 1024
            verdict = "met" if gb < TARGET_GB else "NOT met"
            print(f"{fmt}: {big / small:.1f}x the faces -> time "
                  f"{a['seconds'] / b['seconds']:.2f}x, peak RSS "
                  f"{a['peak_mb'] / b['peak_mb']:.2f}x; {big:,} faces in {gb:.2f} GB "
                  f"(target < {TARGET_GB:g} GB: {verdict})")


if __name__ == "__main__":
    main()
