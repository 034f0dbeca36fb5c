"""Seconds per 1360x1024 range map: ray-casting engines on a 1M-triangle mesh, and more.

Run ``python benchmarks/bench_ranges.py`` (``--help`` for options). It builds a rough
seafloor heightfield of about one million triangles and a downward-looking 1360x1024 camera
(fx = fy = 1500 px, the simulator's reference) 2.5 m above it, then times, per image:

* ``raster``: :class:`seacolour.ranges.MeshRanges` with the default engine, the exact numba
  z-buffer :class:`~seacolour.geometry.Rasteriser` (frustum-culled chunks of faces, ray/plane
  intersection per pixel in float64), one thread and with a thread pool of ``--threads``
  (the kernel releases the GIL);
* ``embreex``: :func:`seacolour.geometry.range_map` (Embree 2 through embreex: rotation of the
  cached pixel rays into the world, tracing, conversion), likewise (embreex's tracing loop
  holds the GIL, so threads do not help it);
* ``trimesh intersects_id`` / ``intersects_location``: trimesh's Embree-backed ray queries;
* ``open3d RaycastingScene``: if ``open3d`` is importable (not a dependency);
* ``points``: :func:`seacolour.ranges.interpolate_point_ranges` from ``--points`` sparse
  points (the paper's method, no mesh);
and for scale, decoding a 16-bit PNG of that size and writing the range map (deflate TIFF).

All engines must agree with embreex (max difference printed). Numbers are medians over
``--repeats`` runs after one warm-up run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from seacolour.geometry import MeshRanges, RayCaster, interpolate_point_ranges, range_map
from seacolour.sfm.model import Camera, View

WIDTH, HEIGHT, FOCAL = 1360, 1024, 1500.0


def terrain(n: int, extent: float = 12.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """An ``n x n`` vertex heightfield (2 (n-1)^2 triangles) of rough seafloor."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.linspace(-extent / 2, extent / 2, n),
                       np.linspace(-extent / 2, extent / 2, n))
    z = 0.2 * np.sin(1.3 * x) * np.cos(0.9 * y)
    for _ in range(40):  # boulders
        cx, cy = rng.uniform(-extent / 2, extent / 2, 2)
        r = rng.uniform(0.2, 0.8)
        z += 0.6 * r * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * (0.5 * r) ** 2))
    z += 0.005 * rng.standard_normal(z.shape)
    idx = np.arange(n * n).reshape(n, n)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.column_stack([a, b, c]), np.column_stack([b, d, c])])
    return np.column_stack([x.ravel(), y.ravel(), z.ravel()]), faces


def view(k: int = 0) -> View:
    camera = Camera("PINHOLE", WIDTH, HEIGHT, (FOCAL, FOCAL, WIDTH / 2, HEIGHT / 2))
    rotation = Rotation.from_euler("xyz", [180 + 2 * k, 1.5, 3 * k], degrees=True).as_matrix()
    centre = np.array([0.3 * k, -0.2 * k, 2.5])
    return View(f"img_{k:04d}.png", camera, rotation, -rotation @ centre)


def timed(func, repeats: int) -> tuple[float, object]:
    result = func()  # warm-up (JIT, caches, page faults)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = func()
        times.append(time.perf_counter() - start)
    return statistics.median(times), result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", type=int, default=708,
                        help="heightfield vertices per side (708: ~1.0M triangles)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2, help="thread pool for throughput")
    parser.add_argument("--points", type=int, default=2000,
                        help="sparse points for the points method")
    parser.add_argument("--skip-trimesh", action="store_true")
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args(argv)

    vertices, faces = terrain(args.grid)
    results: dict[str, object] = {
        "triangles": len(faces), "image": f"{WIDTH}x{HEIGHT}", "cpus": os.cpu_count(),
        "python": sys.version.split()[0], "machine": platform.machine(), "seconds": {}}
    seconds: dict[str, float] = results["seconds"]  # type: ignore[assignment]
    print(f"mesh: {len(faces):,} triangles; image {WIDTH}x{HEIGHT} "
          f"({WIDTH * HEIGHT:,} rays); {os.cpu_count()} CPUs")

    start = time.perf_counter()
    caster = RayCaster(vertices, faces)
    seconds["embreex build (once per survey)"] = time.perf_counter() - start
    v = view()
    rays = v.camera.pixel_rays()
    seconds["pixel rays (once per camera)"], _ = timed(v.camera.pixel_rays, args.repeats)
    seconds["embreex range_map, 1 thread"], ref = timed(lambda: range_map(v, caster, rays),
                                                        args.repeats)
    views = [view(k) for k in range(4 * args.threads)]
    with ThreadPoolExecutor(args.threads) as pool:
        total, _ = timed(lambda: list(pool.map(lambda w: range_map(w, caster, rays), views)),
                         args.repeats)
    seconds[f"embreex range_map, {args.threads} threads (per image)"] = total / len(views)
    agree: dict[str, float] = {}

    start = time.perf_counter()
    meshes = MeshRanges(vertices, faces, engine="raster")
    seconds["raster build (once per survey, with embree)"] = time.perf_counter() - start
    start = time.perf_counter()
    meshes.grid(v.camera)
    seconds["raster pixel grid (once per camera)"] = time.perf_counter() - start
    seconds["raster range_map, 1 thread"], got = timed(lambda: meshes.range_map(v),
                                                       args.repeats)
    agree["raster"] = float(np.nanmax(np.abs(got - ref)))
    assert meshes.fallbacks == 0
    with ThreadPoolExecutor(args.threads) as pool:
        total, _ = timed(lambda: list(pool.map(meshes.range_map, views)), args.repeats)
    seconds[f"raster range_map, {args.threads} threads (per image)"] = total / len(views)
    world = (rays.reshape(-1, 3) @ v.rotation)
    origins = np.broadcast_to(v.centre, world.shape)

    if not args.skip_trimesh:
        import trimesh

        mesh = trimesh.Trimesh(vertices, faces, process=False)
        start = time.perf_counter()
        mesh.ray.intersects_id(origins[:1], world[:1])  # builds its Embree scene
        seconds["trimesh build"] = time.perf_counter() - start
        engine = type(mesh.ray).__module__

        def trimesh_id():
            tri, ray, loc = mesh.ray.intersects_id(origins, world, multiple_hits=False,
                                                   return_locations=True)
            out = np.full(len(world), np.nan)
            out[ray] = np.linalg.norm(loc - origins[ray], axis=1)
            return out

        def trimesh_location():
            loc, ray, _ = mesh.ray.intersects_location(origins, world, multiple_hits=False)
            out = np.full(len(world), np.nan)
            out[ray] = np.linalg.norm(loc - origins[ray], axis=1)
            return out

        for name, func in ((f"trimesh intersects_id ({engine})", trimesh_id),
                           (f"trimesh intersects_location ({engine})", trimesh_location)):
            seconds[name], got = timed(func, args.repeats)
            agree[name] = float(np.nanmax(np.abs(got.reshape(ref.shape) - ref)))

    try:
        import open3d as o3d
    except ImportError:
        results["open3d"] = "not installed (optional: pip install open3d-cpu)"
    else:
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)),
                            o3d.core.Tensor(faces.astype(np.uint32)))
        query = o3d.core.Tensor(np.column_stack([origins, world]).astype(np.float32))

        def open3d_cast():
            return scene.cast_rays(query)["t_hit"].numpy()

        seconds["open3d RaycastingScene"], got = timed(open3d_cast, args.repeats)
        got = np.where(np.isfinite(got), got, np.nan)
        agree["open3d RaycastingScene"] = float(np.nanmax(np.abs(got.reshape(ref.shape) - ref)))

    # points method: sparse points on the surface the view sees
    known = np.isfinite(ref.ravel())
    pick = np.random.default_rng(1).choice(np.flatnonzero(known), args.points, replace=False)
    points = v.centre + ref.ravel()[pick, None] * world[pick]
    seconds[f"points method ({args.points} points)"], got = timed(
        lambda: interpolate_point_ranges(v, points, rays), args.repeats)
    err = np.abs(got - ref) / ref
    results["points method median relative error"] = float(np.nanmedian(err))

    # the I/O floor
    import cv2

    from seacolour.survey.io import read_image, write_range

    with tempfile.TemporaryDirectory() as tmp:
        image = (np.random.default_rng(2).uniform(size=(HEIGHT, WIDTH, 3)) * 0.3
                 + np.linspace(0, 0.5, WIDTH)[None, :, None])
        png = Path(tmp) / "img.png"
        cv2.imwrite(str(png), np.round(image * 65535).astype(np.uint16),
                    [cv2.IMWRITE_PNG_COMPRESSION, 1])
        seconds["decode 16-bit PNG (read_image)"], _ = timed(lambda: read_image(png),
                                                             args.repeats)
        seconds["write range map (deflate TIFF)"], _ = timed(
            lambda: write_range(Path(tmp) / "r.tif", ref), args.repeats)
    results["max |difference| vs embreex (m)"] = agree

    width = max(len(k) for k in seconds)
    print(f"{'step':<{width}}  seconds per image")
    for name, value in seconds.items():
        print(f"{name:<{width}}  {value:8.3f}")
    for name, value in agree.items():
        print(f"agreement with embreex, {name}: max |diff| {value:.2e} m")
    print(f"points method: median relative error vs ray casting "
          f"{results['points method median relative error']:.2e}")
    if "open3d" in results:
        print(f"open3d: {results['open3d']}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
