"""Per-vertex texture consistency and its maps (Sec. IV, Fig. 9 of Bryson et al.)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from seacolour.consistency import (
    ConsistencyResult,
    VertexMap,
    compare_regions,
    consistency_survey,
    region_variance,
    vertex_stats,
    vertex_variance,
)
from seacolour.evaluate import PointStats, evaluate_survey, visible_points
from seacolour.geometry import RayCaster, cast_view
from seacolour.sfm import Camera, View, read_mesh
from seacolour.survey import SurveyError

DOWN = Rotation.from_euler("x", 180, degrees=True).as_matrix()
CAMERA = Camera("PINHOLE", 64, 48, (50.0, 50.0, 32.0, 24.0))


def _plane(half: float = 2.0, n: int = 21) -> tuple[np.ndarray, np.ndarray]:
    g = np.linspace(-half, half, n)
    xx, yy = np.meshgrid(g, g)
    vertices = np.column_stack([xx.ravel(), yy.ravel(), np.zeros(n * n)])
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = (idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(),
                  idx[1:, 1:].ravel())
    return vertices, np.concatenate([np.column_stack([a, b, c]), np.column_stack([b, d, c])])


@pytest.fixture(scope="module")
def plane():
    vertices, faces = _plane()
    centres = [(0.0, 0.0, 2.0), (0.4, -0.3, 2.6), (-0.3, 0.4, 3.0), (0.2, 0.3, 1.8)]
    views = [View(f"v{k}.png", CAMERA, DOWN, -DOWN @ np.asarray(c)) for k, c in
             enumerate(centres)]
    caster = RayCaster(vertices, faces)
    ranges = [cast_view(view, caster)[0] for view in views]
    return vertices, faces, views, ranges


def _loader(views, ranges, values):
    table = {v.name: (np.full((48, 64, 3), value, dtype=np.float32), r)
             for v, r, value in zip(views, ranges, values, strict=True)}
    return lambda view: table[view.name]


def test_variance_is_zero_for_consistent_images_and_exact_for_known_gains(plane):
    vertices, _, views, ranges = plane
    stats, used = vertex_stats(vertices, views, _loader(views, ranges, [0.4] * 4))
    assert used == 4
    seen = np.zeros((len(views), len(vertices)), bool)
    for k, (view, r) in enumerate(zip(views, ranges, strict=True)):
        seen[k, visible_points(vertices, view, r)[0]] = True
    np.testing.assert_array_equal(stats.count, seen.sum(axis=0))
    variance = vertex_variance(stats)
    two = stats.count >= 2
    assert two.sum() > 100
    assert np.nanmax(variance[two]) < 1e-20
    assert np.isnan(variance[~two]).all()
    # Each view a different constant: the per-vertex variance is that of the constants of
    # the views that see the vertex (ddof=1).
    values = np.array([0.2, 0.3, 0.45, 0.6])
    stats, _ = vertex_stats(vertices, views, _loader(views, ranges, values))
    variance = vertex_variance(stats)
    expected = np.array([np.var(values[seen[:, i]], ddof=1) if seen[:, i].sum() >= 2
                         else np.nan for i in range(len(vertices))])
    np.testing.assert_allclose(variance, expected, rtol=1e-6, atol=1e-7)


def test_vertex_map_bins_vertices_on_the_ground_plane():
    vertices, _ = _plane(half=1.0, n=11)
    grid = VertexMap.of(vertices, cells=4)
    assert grid.shape == (4, 4) and grid.cell_size == pytest.approx(0.5)
    np.testing.assert_allclose(grid.extent, (-1.0, 1.0, -1.0, 1.0))
    values = vertices[:, 0]  # per-cell means of x increase along the columns
    means = grid.mean(values)
    assert (np.diff(means, axis=1) > 0).all() and np.allclose(means[0], means[-1])
    assert np.isnan(grid.mean(values, where=np.zeros(len(vertices), bool))).all()
    # A survey frame that is not z-up: the map is on the surface's principal plane.
    strip = vertices * [1.0, 0.5, 1.0]  # 2 x 1 m, so that the principal axes are defined
    tilted = strip @ Rotation.from_euler("y", 90, degrees=True).as_matrix().T
    other = VertexMap.of(tilted, cells=4)
    assert other.shape == (2, 4) and other.cell_size == pytest.approx(0.5)
    assert VertexMap.of(strip, cells=4).shape == (2, 4)


@pytest.fixture(scope="module")
def sim_consistency(sim_survey, tmp_path_factory):
    out = tmp_path_factory.mktemp("consistency")
    sets = {"albedo": sim_survey.truth / "albedo", "raw": sim_survey.survey / "images"}
    calls = []
    result = consistency_survey(sim_survey.survey, sets, out,
                                progress=lambda d, t: calls.append((d, t)))
    return result, calls


def _lattice_stats(spread: np.ndarray, texture: np.ndarray, views: int = 3) -> PointStats:
    """Per-vertex sums of ``views`` samples ``texture + spread * e`` (e = -1, 0, 1, ...):
    vertex means ``texture``, variance across views ``spread**2`` (ddof=1, 3 views)."""
    e = np.linspace(-1.0, 1.0, views)
    samples = texture[:, None, None] + spread[:, None, None] * e[None, :, None]
    samples = np.repeat(samples, 3, axis=2)
    return PointStats(np.full(len(texture), views), samples.sum(axis=1),
                      (samples ** 2).sum(axis=1))


def _lattice() -> np.ndarray:
    g = np.array([0.25, 0.75, 1.25, 1.75])
    xx, yy = np.meshgrid(g, g)
    return np.column_stack([xx.ravel(), yy.ravel(), np.zeros(16)])


def test_region_variance_is_the_variance_and_its_share_of_the_texture():
    vertices = _lattice()
    texture = 0.5 + 0.1 * np.sin(np.arange(16.0))
    stats = _lattice_stats(np.full(16, 0.1), texture)
    grid = VertexMap.of(vertices, 1)
    variance, relative = region_variance(grid, stats)
    assert variance.shape == relative.shape == (1, 1)
    assert variance[0, 0] == pytest.approx(0.01)
    assert relative[0, 0] == pytest.approx(0.01 / np.var(texture, ddof=1))
    # Scaling every intensity by k scales the variance by k^2 and leaves the share alone:
    # flattening a region's contrast is not consistency.
    flat = PointStats(stats.count, 0.25 * stats.sum, 0.0625 * stats.sumsq)
    variance_flat, relative_flat = region_variance(grid, flat)
    assert variance_flat[0, 0] == pytest.approx(0.0625 * variance[0, 0])
    assert relative_flat[0, 0] == pytest.approx(relative[0, 0])
    # Too few vertices for a texture variance (4 per region < MIN_REGION_VERTICES); a
    # region without texture has no relative variance either.
    assert np.isnan(region_variance(VertexMap.of(vertices, 2), stats)[1]).all()
    assert np.isnan(region_variance(grid, _lattice_stats(np.full(16, 0.1),
                                                         np.full(16, 0.5)))[1]).all()
    with pytest.raises(ValueError, match="stats has 3 points but the grid 16 vertices"):
        region_variance(grid, PointStats.zeros(3))
    with pytest.raises(ValueError, match="min_views must be an integer >= 2, got 1"):
        region_variance(grid, stats, min_views=1)


def test_compare_regions_counts_the_regions_where_a_set_is_lower():
    # Set "a" disagrees half as much as "b" between views on the left half of the square
    # and as much on the right, so it is lower in half of the regions until one holds all.
    vertices = _lattice()
    texture = 0.5 + 0.1 * np.sin(np.arange(16.0))
    b = _lattice_stats(np.full(16, 0.1), texture)
    a = _lattice_stats(np.where(vertices[:, 0] < 1.0, 0.05, 0.1), texture)
    a.count[0] = 2  # seen by too few images to count
    rows = compare_regions(vertices, {"a": a, "b": b}, [4, 2, 1])
    assert [r["cells"] for r in rows] == [4, 2, 1]
    assert [r["size"] for r in rows] == pytest.approx([0.375, 0.75, 1.5])
    assert [r["regions"] for r in rows] == [15, 4, 1]
    assert rows[0]["lower_than"] == {"a": {"b": pytest.approx(7 / 15)}, "b": {"a": 0.0}}
    assert rows[1]["lower_than"]["a"]["b"] == 0.5
    assert rows[2]["lower_than"] == {"a": {"b": 1.0}, "b": {"a": 0.0}}
    # The relative variance needs MIN_REGION_VERTICES per region: only the whole square.
    assert [r["relative_regions"] for r in rows] == [0, 0, 1]
    assert rows[0]["relative_lower_than"]["a"]["b"] is None
    assert rows[2]["relative_lower_than"] == {"a": {"b": 1.0}, "b": {"a": 0.0}}
    with pytest.raises(ValueError, match="stats of 'b' must be a PointStats of 16 points"):
        compare_regions(vertices, {"a": a, "b": PointStats.zeros(3)}, [2])
    with pytest.raises(ValueError, match="cells must hold positive integers, got 0"):
        compare_regions(vertices, {"a": a}, [0])
    with pytest.raises(ValueError, match=r"vertices must be a \(V, 3\) array"):
        compare_regions(vertices[:, :2], {"a": a}, [2])


@pytest.mark.slow  # with its fixture (consistency maps of a 24-image survey): about 4 s of CPU
def test_truth_albedo_is_far_more_consistent_than_raw(sim_consistency):
    result, _ = sim_consistency
    albedo, raw = result.sets["albedo"].summary, result.sets["raw"].summary
    # The true albedo only differs between views by resampling its texture at other
    # resolutions; raw images differ by attenuation and lighting.
    assert albedo["mean_variance"] < 0.25 * raw["mean_variance"]
    assert albedo["median_variance"] < 0.25 * raw["median_variance"]
    assert result.fraction_lower("albedo", "raw") > 0.9
    assert albedo["inconsistency_index"]["mean"] < 0.25 * raw["inconsistency_index"]["mean"]
    assert albedo["vertices_min_views"] == raw["vertices_min_views"] > 1000


@pytest.mark.slow  # shares that fixture: alone, as slow
def test_outputs_read_back(sim_consistency, sim_survey):
    import cv2
    import trimesh

    result, calls = sim_consistency
    assert isinstance(result, ConsistencyResult)
    out = result.out_dir
    assert {p.name for p in out.iterdir()} == {"albedo.ply", "raw.ply", "consistency.json",
                                               "consistency_map.png", "views_map.png",
                                               "relative_map.png", "regions.png"}
    assert calls[-1] == (96, 96) and [d for d, _ in calls] == sorted(d for d, _ in calls)
    vertices, faces = read_mesh(sim_survey.survey / "mesh.ply")
    for name, item in result.sets.items():
        mesh = trimesh.load(out / f"{name}.ply", process=False)
        assert len(mesh.vertices) == len(vertices) and len(mesh.faces) == len(faces)
        data = mesh.metadata["_ply_raw"]["vertex"]["data"]
        assert data["variance"].dtype == np.float32 and data["views"].dtype == np.int32
        np.testing.assert_array_equal(data["views"], item.views)
        np.testing.assert_allclose(data["variance"], item.variance.astype(np.float32),
                                   equal_nan=True)
        assert mesh.visual.vertex_colors.shape == (len(vertices), 4)
    summary = json.loads((out / "consistency.json").read_text())
    assert summary == result.summary and summary["min_views"] == 3
    raw = summary["sets"]["raw"]
    assert set(raw) >= {"mean_variance", "median_variance", "vertices_min_views",
                        "inconsistency_index", "cells_lower_than", "images", "map_cells"}
    assert raw["cells_lower_than"]["albedo"] == pytest.approx(
        result.fraction_lower("raw", "albedo"))
    # The foundation metric is evaluate_survey's, unchanged.
    assert raw["inconsistency_index"] == evaluate_survey(
        sim_survey.survey, sim_survey.survey / "images")["inconsistency_index"]
    # The finest regions are the map's cells, then twice as large each time.
    regions = summary["regions"]
    assert [r["cells"] for r in regions] == [128, 64, 32, 16, 8, 4, 2]
    assert regions[0]["lower_than"]["raw"]["albedo"] == pytest.approx(
        result.fraction_lower("raw", "albedo"))
    assert regions[0]["size"] == pytest.approx(result.grid.cell_size)
    assert [r["size"] for r in regions] == sorted(r["size"] for r in regions)
    assert set(regions[0]) == {"cells", "size", "regions", "lower_than", "relative_regions",
                               "relative_lower_than"}
    assert summary["relative_map"]["cell_size"] == pytest.approx(regions[2]["size"])
    # The true albedo differs between views by resampling only: a small share of its
    # texture; raw images by attenuation and lighting, about as much as the texture.
    assert summary["sets"]["albedo"]["median_relative_variance"] < \
        0.25 * raw["median_relative_variance"]
    for name in ("consistency_map.png", "views_map.png", "relative_map.png", "regions.png"):
        image = cv2.imread(str(out / name))
        assert image is not None and image.shape[0] > 200 and image.std() > 10


@pytest.mark.slow
def test_refuses_to_overwrite_and_names_bad_inputs(sim_survey, tmp_path):
    survey = sim_survey.survey
    sets = {"raw": survey / "images"}
    (tmp_path / "raw.ply").write_bytes(b"x")
    with pytest.raises(ValueError, match=f"{tmp_path / 'raw.ply'} exists; pass overwrite"):
        consistency_survey(survey, sets, tmp_path, evaluate=False)
    with pytest.raises(ValueError, match="image set name 'a b' must be letters"):
        consistency_survey(survey, {"a b": survey / "images"}, tmp_path / "x")
    with pytest.raises(ValueError, match="image_sets must be a non-empty dict"):
        consistency_survey(survey, {}, tmp_path / "x")
    with pytest.raises(ValueError, match="min_views must be an integer >= 2"):
        consistency_survey(survey, sets, tmp_path / "x", min_views=1)
    with pytest.raises(SurveyError, match=f"^{tmp_path / 'missing'}: images folder does not"):
        consistency_survey(survey, {"gone": tmp_path / "missing"}, tmp_path / "x")
    assert not (tmp_path / "x").exists()
    result = consistency_survey(survey, sets, tmp_path, evaluate=False, overwrite=True)
    assert "inconsistency_index" not in result.summary["sets"]["raw"]
    assert result.files["mesh:raw"] == tmp_path / "raw.ply"
    # Metrics the run already has are taken as they are, not computed again.
    known = {"inconsistency_index": {"R": 0.5, "G": 0.4, "B": 0.3, "mean": 0.4}, "points": 7}
    calls = []
    result = consistency_survey(survey, sets, tmp_path, metrics={"raw": known},
                                overwrite=True, progress=lambda d, t: calls.append((d, t)))
    raw = result.summary["sets"]["raw"]
    assert raw["inconsistency_index"] == known["inconsistency_index"]
    assert raw["evaluate_points"] == 7 and calls[-1] == (24, 24)


# --- acceptance: the paper's Fig. 9 on the simulator -----------------------------------------

@pytest.fixture(scope="module")
def corrected_run(tmp_path_factory):
    """300 small images of the default preset, corrected pixel-wise and with attenuation."""
    from seacolour.pipeline import run_survey
    from seacolour.simulate import simulate_survey

    root = tmp_path_factory.mktemp("fig9")
    sim = simulate_survey(root / "survey", n_images=300, size=(96, 72), seed=0)
    run = run_survey(sim.survey, root / "run", mode="attenuation", compare=True,
                     evaluate=False, target_mean=0.5, target_std=0.16, exposure="off")
    sets = {"pixel": run.compared["pixel"], "attenuation": run.images}
    return consistency_survey(sim.survey, sets, root / "consistency", evaluate=False,
                              map_cells=32)


@pytest.mark.slow
def test_attenuation_correction_lowers_the_variance_across_the_map(corrected_run):
    pixel = corrected_run.sets["pixel"].summary
    attenuation = corrected_run.sets["attenuation"].summary
    # Measured (seed 0): mean 0.0026 vs 0.0058, median 0.0016 vs 0.0021; lower in 69% of
    # the 0.54 m regions, 77% of 1.1 m, 75% of 2.2 m, 88% of 4.3 m and all four 8.7 m ones.
    assert attenuation["mean_variance"] < 0.7 * pixel["mean_variance"]
    assert attenuation["median_variance"] < 0.9 * pixel["median_variance"]
    assert corrected_run.fraction_lower("attenuation", "pixel") >= 0.6
    regions = [r["lower_than"]["attenuation"]["pixel"] for r in
               corrected_run.summary["regions"]]
    assert regions[0] == corrected_run.fraction_lower("attenuation", "pixel")
    assert regions[-1] == 1.0 and min(regions[1:]) > regions[0]
    # Where pixel-wise correction has the lower variance, it is mostly by leaving the far
    # parts of the frames dim and flat; as a share of each region's contrast, attenuation
    # is lower almost everywhere. Measured: 93%, 96%, 98% and 100% of the regions from 0.54
    # to 8.7 m; median relative variance 0.15 vs 0.51.
    relative = [r["relative_lower_than"]["attenuation"]["pixel"] for r in
                corrected_run.summary["regions"]]
    assert min(relative) >= 0.85 and relative[-2:] == [1.0, 1.0]
    assert attenuation["median_relative_variance"] < 0.5 * pixel["median_relative_variance"]
    # The regions that pixel-wise correction leaves inconsistent (altitude changes) are
    # where attenuation correction gains most: the worst tenth of the cells.
    cells = {name: item.cell_variance[np.isfinite(item.cell_variance)]
             for name, item in corrected_run.sets.items()}
    assert np.percentile(cells["attenuation"], 90) < 0.6 * np.percentile(cells["pixel"], 90)
