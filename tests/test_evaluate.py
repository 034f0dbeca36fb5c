"""Cross-view consistency metrics on a small synthetic scene with known albedo."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from seacolour.evaluate import (
    AlbedoSums,
    ChannelSums,
    PointStats,
    accumulate_view,
    albedo_r2,
    backproject_points,
    colour_cast,
    evaluate_survey,
    inconsistency_index,
    sample_bilinear,
    sample_surface_points,
    visible_points,
)
from seacolour.geometry import RayCaster, cast_view
from seacolour.sfm import Camera, View, write_colmap_text, write_ply
from seacolour.survey import SurveyError, write_float_tiff, write_image, write_range

ATTENUATION = np.array([0.8, 0.4, 0.2])  # per metre, R attenuates fastest as in water
DOWN = Rotation.from_euler("x", 180, degrees=True).as_matrix()  # camera +z = world -z


def _albedo(xy: np.ndarray) -> np.ndarray:
    """A smooth RGB texture on the sea floor, in [0.2, 0.8]."""
    x, y = xy[..., 0], xy[..., 1]
    return np.stack([0.5 + 0.3 * np.sin(2.1 * x + 0.5) * np.cos(1.7 * y),
                     0.5 + 0.3 * np.cos(1.3 * x - 0.4) * np.sin(2.3 * y + 1.0),
                     0.5 + 0.3 * np.sin(1.1 * x + 1.9 * y)], axis=-1)


def _heightfield(half=3.0, n=31):
    g = np.linspace(-half, half, n)
    xx, yy = np.meshgrid(g, g)
    zz = 0.15 * np.sin(1.3 * xx) * np.cos(0.9 * yy)
    vertices = np.column_stack([xx.ravel(), yy.ravel(), zz.ravel()])
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), \
        idx[1:, 1:].ravel()
    faces = np.concatenate([np.column_stack([a, b, c]), np.column_stack([b, d, c])])
    return vertices, faces


def _down_view(name, centre, camera):
    return View(name, camera, DOWN, -DOWN @ np.asarray(centre, float))


class Scene:
    """Eight downward PINHOLE cameras at 1.5-3 m over a gentle textured heightfield."""

    def __init__(self):
        self.camera = Camera("PINHOLE", 64, 48, (50.0, 50.0, 32.0, 24.0))
        self.vertices, self.faces = _heightfield()
        caster = RayCaster(self.vertices, self.faces)
        centres = [(-0.6, -0.4, 1.5), (0.0, -0.4, 2.0), (0.6, -0.4, 2.5), (-0.6, 0.4, 3.0),
                   (0.0, 0.4, 1.7), (0.6, 0.4, 2.2), (-0.3, 0.0, 2.8), (0.3, 0.0, 1.9)]
        self.views = [_down_view(f"img_{k:02d}.png", c, self.camera)
                      for k, c in enumerate(centres)]
        self.ranges, self.albedo, self.raw = [], [], []
        for view in self.views:
            ranges, _ = cast_view(view, caster)
            hits = view.centre + ranges[..., None].astype(np.float64) * view.world_rays()
            albedo = _albedo(hits[..., :2])
            self.ranges.append(ranges)
            self.albedo.append(albedo)
            self.raw.append(albedo * np.exp(-ATTENUATION * ranges[..., None]))

    def stats(self, points, images):
        stats = PointStats.zeros(len(points))
        for view, image, ranges in zip(self.views, images, self.ranges, strict=True):
            accumulate_view(stats, points, view, image, ranges)
        return stats


@pytest.fixture(scope="module")
def scene():
    return Scene()


@pytest.fixture(scope="module")
def mesh_points(scene):
    points, _ = sample_surface_points(scene.vertices, scene.faces, 4000, 0)
    return points


# --- point sampling --------------------------------------------------------------------------

def test_surface_points_are_area_weighted_and_on_their_faces():
    # Two triangles, the second with 3x the area of the first.
    vertices = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [10, 0, 0], [13, 0, 0], [10, 1, 0]])
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    points, face = sample_surface_points(vertices, faces, 20000, np.random.default_rng(1))
    assert points.shape == (20000, 3) and face.shape == (20000,)
    assert abs((face == 1).mean() - 0.75) < 0.015
    first = points[face == 0]
    assert (first[:, 0] >= 0).all() and (first[:, 1] >= 0).all()
    assert (first[:, 0] + first[:, 1] <= 1 + 1e-12).all()
    # Uniform over the triangle: the mean is the centroid, and a quarter of the points lie in
    # the corner triangle of half the side length at vertex 0 (not piled up at a vertex).
    np.testing.assert_allclose(first[:, :2].mean(axis=0), [1 / 3, 1 / 3], atol=0.01)
    assert abs((first[:, 0] + first[:, 1] <= 0.5).mean() - 0.25) < 0.02


def test_surface_points_validate():
    vertices = np.zeros((3, 3))
    with pytest.raises(ValueError, match="zero surface area"):
        sample_surface_points(vertices, np.array([[0, 1, 2]]), 5, 0)
    with pytest.raises(ValueError, match="n must be a positive integer"):
        sample_surface_points(np.eye(3), np.array([[0, 1, 2]]), 0, 0)
    with pytest.raises(ValueError, match="faces index vertices"):
        sample_surface_points(np.eye(3), np.array([[0, 1, 3]]), 5, 0)


def test_backprojected_points_lie_on_the_surface(scene):
    maps = dict(zip((v.name for v in scene.views), scene.ranges, strict=True))
    points, source = backproject_points(scene.views, lambda v: maps[v.name], 1000, 3)
    assert points.shape == (1000, 3)
    np.testing.assert_array_equal(np.bincount(source), np.full(8, 125))
    surface = 0.15 * np.sin(1.3 * points[:, 0]) * np.cos(0.9 * points[:, 1])
    # Planar facets of a 0.2 m grid deviate from the analytic surface by a few mm at most.
    assert np.abs(points[:, 2] - surface).max() < 5e-3


def test_backprojection_passes_on_the_share_of_views_without_ranges(scene):
    maps = {v.name: r for v, r in zip(scene.views, scene.ranges, strict=True)}
    maps[scene.views[0].name] = None
    points, source = backproject_points(scene.views, lambda v: maps[v.name], 1001, 0)
    assert len(points) == 1001 and 0 not in source
    with pytest.raises(ValueError, match="no view has a pixel of known range"):
        backproject_points(scene.views, lambda v: None, 10, 0)


# --- visibility and sampling -----------------------------------------------------------------

def test_bilinear_sampling_uses_pixel_centres():
    image = np.arange(12, dtype=np.float64).reshape(3, 4)
    # The centre of pixel [1, 2] is (u, v) = (2.5, 1.5).
    np.testing.assert_allclose(sample_bilinear(image, [[2.5, 1.5]]), [6.0])
    np.testing.assert_allclose(sample_bilinear(image, [[3.0, 1.5]]), [6.5])
    np.testing.assert_allclose(sample_bilinear(image, [[2.5, 2.0]]), [8.0])
    np.testing.assert_allclose(sample_bilinear(image, [[0.1, 0.2]]), [0.0])  # clamped edge
    rgb = np.stack([image, 2 * image, 3 * image], axis=-1)
    np.testing.assert_allclose(sample_bilinear(rgb, [[3.0, 1.5]]), [[6.5, 13.0, 19.5]])


def test_occluded_points_are_not_visible():
    # A floor at z = 0 with a small plate 1 m above it; the camera looks down from 3 m.
    floor = np.array([[-9.0, -9, 0], [9, -9, 0], [-9, 9, 0], [9, 9, 0]])
    plate = np.array([[-0.3, -0.3, 1], [0.3, -0.3, 1], [-0.3, 0.3, 1], [0.3, 0.3, 1]])
    vertices = np.concatenate([floor, plate])
    faces = np.array([[0, 1, 2], [1, 3, 2], [4, 5, 6], [5, 7, 6]])
    camera = Camera("PINHOLE", 64, 48, (40.0, 40.0, 32.0, 24.0))
    view = _down_view("a.png", (0.0, 0.0, 3.0), camera)
    ranges, _ = cast_view(view, RayCaster(vertices, faces))
    points = np.array([[0.0, 0.0, 0.0],     # under the plate: hidden
                       [1.0, 0.5, 0.0],     # open floor: seen
                       [0.1, -0.1, 1.0],    # on the plate: seen
                       [0.1, 0.1, 0.3],     # floating in the water: not on any surface
                       [20.0, 0.0, 0.0]])   # outside the frame
    index, uv = visible_points(points, view, ranges)
    np.testing.assert_array_equal(index, [1, 2])
    assert uv.shape == (2, 2)
    stats = PointStats.zeros(len(points))
    image = np.ones((48, 64, 3))
    assert accumulate_view(stats, points, view, image, ranges) == 2
    np.testing.assert_array_equal(stats.count, [0, 1, 1, 0, 0])


def test_points_folded_in_by_lens_distortion_are_not_visible():
    # With k1 = -0.5 the radial polynomial folds back beyond r = 0.82: a point at r = 1.2
    # (far outside the frame) would land at r = 0.34, inside it.
    camera = Camera("OPENCV", 100, 80, (50.0, 50.0, 50.0, 40.0, -0.5, 0.0, 0.0, 0.0))
    view = View("a.png", camera, np.eye(3), np.zeros(3))
    points = np.array([[1.2, 0.0, 1.0], [0.3, 0.1, 1.0]])
    uv, distance = view.project(points)
    assert ((uv >= 0) & (uv < [100, 80])).all()  # both project inside the frame
    ranges = np.full((80, 100), np.nan, np.float32)
    cols, rows = uv.astype(int).T
    ranges[rows, cols] = distance  # and both pass the range test
    index, _ = visible_points(points, view, ranges)
    np.testing.assert_array_equal(index, [1])


def test_unknown_range_means_not_visible(scene):
    points = np.array([[0.0, 0.0, 0.0]])
    view = scene.views[1]
    ranges = scene.ranges[1].copy()
    points[0, 2] = 0.15 * np.sin(0.0)  # on the surface, in view
    assert len(visible_points(points, view, ranges)[0]) == 1
    ranges[:] = np.nan
    assert len(visible_points(points, view, ranges)[0]) == 0


# --- the inconsistency index -----------------------------------------------------------------

def test_consistent_images_score_near_zero_and_attenuated_far_higher(scene, mesh_points):
    consistent, kept = inconsistency_index(scene.stats(mesh_points, scene.albedo))
    raw, kept_raw = inconsistency_index(scene.stats(mesh_points, scene.raw))
    assert kept == kept_raw > 600  # visibility depends on geometry only
    assert set(consistent) == {"R", "G", "B", "mean"}
    assert consistent["mean"] < 1e-3  # only bilinear interpolation error is left
    assert raw["mean"] > 100 * consistent["mean"] and raw["mean"] > 0.2
    # Red attenuates fastest, so it is the least consistent channel.
    assert raw["R"] > raw["G"] > raw["B"]
    assert consistent["mean"] == pytest.approx(np.mean([consistent[c] for c in "RGB"]))


def test_index_is_invariant_to_gain_and_offset(scene, mesh_points):
    base, _ = inconsistency_index(scene.stats(mesh_points, scene.raw))
    scaled = [1.7 * image + np.array([0.05, 0.2, -0.1]) for image in scene.raw]
    moved, _ = inconsistency_index(scene.stats(mesh_points, scaled))
    for channel in ("R", "G", "B", "mean"):
        assert moved[channel] == pytest.approx(base[channel], rel=1e-9)


def test_min_views_filters_points():
    # Point 0: seen 4 times, consistent; point 1: seen 2 times, wildly inconsistent.
    values = {0: [0.2, 0.2, 0.2, 0.2], 1: [0.0, 1.0], 2: [0.6, 0.6, 0.6]}
    stats = PointStats.zeros(3)
    for k in range(4):
        index = np.array([p for p, v in values.items() if k < len(v)])
        samples = np.array([[values[p][k]] * 3 for p in index])
        stats.add(index, samples)
    np.testing.assert_array_equal(stats.count, [4, 2, 3])
    strict, kept = inconsistency_index(stats, min_views=3)
    assert kept == 2 and strict["mean"] == pytest.approx(0.0, abs=1e-12)
    loose, kept = inconsistency_index(stats, min_views=2)
    assert kept == 3 and loose["mean"] > 0.5
    none, kept = inconsistency_index(stats, min_views=5)
    assert kept == 0 and np.isnan(none["mean"])
    with pytest.raises(ValueError, match="min_views"):
        inconsistency_index(stats, min_views=1)


def test_point_stats_add_up_and_give_per_point_variance():
    a, b = PointStats.zeros(2), PointStats.zeros(2)
    a.add(np.array([0, 1]), np.array([[1.0, 2, 3], [4, 5, 6]]))
    b.add(np.array([0]), np.array([[3.0, 2, 1]]))
    total = a + b
    np.testing.assert_array_equal(total.count, [2, 1])
    np.testing.assert_allclose(total.mean()[0], [2, 2, 2])
    np.testing.assert_allclose(total.variance()[0], [2, 0, 2])
    assert np.isnan(total.variance()[1]).all()
    with pytest.raises(ValueError, match="samples must have shape"):
        a.add(np.array([0]), np.zeros((1, 2)))


def test_point_stats_of_rows_equal_the_images_added_one_by_one():
    """Rows in any order, a point many times: the same sums as one add per image."""
    rng = np.random.default_rng(0)
    by_image = PointStats.zeros(5)
    points, values = [], []
    for _ in range(4):
        seen = rng.choice(5, 3, replace=False)
        sampled = rng.uniform(0, 1, (3, 3))
        by_image.add(seen, sampled)
        points.append(seen)
        values.append(sampled)
    order = rng.permutation(12)
    rows = PointStats.of_rows(np.concatenate(points)[order], np.concatenate(values)[order], 5)
    np.testing.assert_array_equal(rows.count, by_image.count)
    np.testing.assert_allclose(rows.sum, by_image.sum)
    np.testing.assert_allclose(rows.sumsq, by_image.sumsq)
    with pytest.raises(ValueError, match=r"index must lie in 0 \.\. 4"):
        PointStats.of_rows(np.array([5]), np.zeros((1, 3)), 5)
    with pytest.raises(ValueError, match=r"samples must have shape \(2, C\) with C >= 1, "
                                         r"got \(3,\)"):
        PointStats.of_rows(np.array([0, 1]), np.zeros(3), 5)
    with pytest.raises(ValueError, match=r"index must be 1-D, got shape \(1, 1\)"):
        PointStats.of_rows(np.array([[0]]), np.zeros((1, 3)), 5)
    with pytest.raises(ValueError, match="n_points must be a non-negative integer, got -1"):
        PointStats.of_rows(np.array([0]), np.zeros((1, 3)), -1)


def test_backprojection_agrees_with_the_mesh_path(scene, mesh_points):
    maps = dict(zip((v.name for v in scene.views), scene.ranges, strict=True))
    points, _ = backproject_points(scene.views, lambda v: maps[v.name], 4000, 5)
    from_mesh, _ = inconsistency_index(scene.stats(mesh_points, scene.raw))
    from_pixels, kept = inconsistency_index(scene.stats(points, scene.raw))
    assert kept > 1000  # pixels of known range are all on the imaged surface
    assert from_pixels["mean"] == pytest.approx(from_mesh["mean"], rel=0.25)
    consistent, _ = inconsistency_index(scene.stats(points, scene.albedo))
    assert consistent["mean"] < 1e-3


# --- ground-truth scores ---------------------------------------------------------------------

def test_r2_is_one_for_an_affine_transform_of_albedo(scene):
    sums = AlbedoSums.zeros()
    for albedo in scene.albedo:
        image = albedo * np.array([0.3, 0.6, 0.9]) + np.array([0.1, 0.0, 0.05])
        albedo = albedo.copy()
        albedo[:5] = 0.0  # rays that missed: excluded, whatever the image holds there
        image[:5] = 0.77
        sums.add(image, albedo)
    r2 = albedo_r2(sums)
    for channel in ("R", "G", "B", "mean"):
        assert r2[channel] == pytest.approx(1.0, abs=1e-9)
    raw = AlbedoSums.zeros()
    for image, albedo in zip(scene.raw, scene.albedo, strict=True):
        raw.add(image, albedo)
    scores = albedo_r2(raw)
    assert scores["mean"] < 0.99 and scores["R"] < scores["B"]


def test_r2_of_unrelated_or_constant_images_is_low():
    rng = np.random.default_rng(0)
    albedo = rng.random((50, 60, 3))
    sums = AlbedoSums.zeros()
    sums.add(rng.random((50, 60, 3)), albedo)
    assert albedo_r2(sums)["mean"] < 0.01
    flat = AlbedoSums.zeros()
    flat.add(np.full((50, 60, 3), 0.4), albedo)
    assert albedo_r2(flat)["mean"] == 0.0


def test_colour_cast():
    grey = ChannelSums.zeros()
    grey.add(np.full((10, 12, 3), 0.37))
    assert colour_cast(grey) == pytest.approx(0.0, abs=1e-12)
    tinted = ChannelSums.zeros()
    tinted.add(np.ones((4, 5, 3)) * [0.2, 0.4, 0.6])
    tinted.add(np.ones((2, 5, 3)) * [0.2, 0.4, 0.6])
    assert colour_cast(tinted) == pytest.approx(1.0)
    black = ChannelSums.zeros()
    black.add(np.zeros((2, 2, 3)))
    assert colour_cast(black) == 0.0


# --- the file orchestration ------------------------------------------------------------------

@pytest.fixture(scope="module")
def survey_files(scene, tmp_path_factory):
    """The scene on disk: raw images in the survey, albedo images as a "corrected" folder."""
    root = tmp_path_factory.mktemp("eval")
    survey = root / "survey"
    truth = root / "truth"
    corrected = root / "corrected"
    for view, ranges, albedo, raw in zip(scene.views, scene.ranges, scene.albedo, scene.raw,
                                         strict=True):
        stem = view.stem
        write_image(survey / "images" / f"{stem}.png", raw)
        write_range(survey / "ranges" / f"{stem}.tif", ranges)
        write_float_tiff(truth / "albedo" / f"{stem}.tif", albedo)
        write_image(corrected / f"{stem}.tif", albedo, fmt="tif16")
    write_colmap_text(survey / "sfm", scene.views)
    write_ply(survey / "mesh.ply", scene.vertices, scene.faces)
    return survey, corrected, truth


def test_evaluate_survey_scores_corrected_and_raw_images(survey_files):
    survey, corrected, truth = survey_files
    calls = []
    good = evaluate_survey(survey, corrected, truth, n_points=3000,
                           progress=lambda done, total: calls.append((done, total)))
    assert set(good) == {"inconsistency_index", "albedo_r2", "colour_cast", "points", "images"}
    assert calls[-1] == (8, 8) and len(calls) == 8
    assert good["images"] == 8 and good["points"] > 400
    assert good["inconsistency_index"]["mean"] < 0.01
    assert good["albedo_r2"]["mean"] > 0.9999
    raw = evaluate_survey(survey, survey / "images", truth, n_points=3000)
    assert raw["points"] == good["points"]
    assert raw["inconsistency_index"]["mean"] > 20 * good["inconsistency_index"]["mean"]
    assert raw["albedo_r2"]["mean"] < good["albedo_r2"]["mean"]
    assert raw["colour_cast"] > 0.5 > good["colour_cast"]  # red is lost first in water
    plain = evaluate_survey(survey, corrected, n_points=3000)
    assert "albedo_r2" not in plain
    assert plain["inconsistency_index"] == good["inconsistency_index"]  # deterministic
    import json

    json.dumps(good)  # other tools read the result as JSON


def test_evaluate_survey_without_a_mesh_back_projects(survey_files, tmp_path):
    survey, _, _ = survey_files
    copy = tmp_path / "survey"
    shutil.copytree(survey, copy)
    (copy / "mesh.ply").unlink()
    calls = []
    result = evaluate_survey(copy, copy / "images", n_points=3000,
                             progress=lambda done, total: calls.append((done, total)))
    assert calls[-1] == (16, 16)  # one pass for the points, one for the images
    with_mesh = evaluate_survey(survey, survey / "images", n_points=3000)
    assert result["inconsistency_index"]["mean"] == pytest.approx(
        with_mesh["inconsistency_index"]["mean"], rel=0.25)


def test_evaluate_survey_errors(survey_files, tmp_path):
    survey, corrected, truth = survey_files
    with pytest.raises(SurveyError, match="does not exist"):
        evaluate_survey(survey, tmp_path / "nowhere")
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "other.png").write_bytes(b"")
    with pytest.raises(SurveyError, match="no image matches"):
        evaluate_survey(survey, empty)
    partial = tmp_path / "truth"
    shutil.copytree(truth, partial)
    (partial / "albedo" / "img_03.tif").unlink()
    with pytest.raises(SurveyError, match=r"img_03\.tif: missing albedo"):
        evaluate_survey(survey, corrected, partial)
    with pytest.raises(SurveyError, match="no surface point was seen by at least 9"):
        evaluate_survey(survey, corrected, min_views=9, n_points=500)
    bare = tmp_path / "bare"
    shutil.copytree(survey, bare)
    shutil.rmtree(bare / "sfm")
    with pytest.raises(SurveyError, match=r"sfm: no COLMAP model"):
        evaluate_survey(bare, corrected)


# --- against the survey simulator ------------------------------------------------------------

@pytest.fixture(scope="module")
def simulated(request, tmp_path_factory):
    """(survey root, truth folder) of a small simulated survey; reuses ``sim_survey``."""
    simulate = pytest.importorskip("seacolour.simulate")
    try:
        result = request.getfixturevalue("sim_survey")
    except pytest.FixtureLookupError:
        result = simulate.simulate_survey(tmp_path_factory.mktemp("sim") / "survey",
                                          n_images=30, size=(160, 120), seed=0)
    survey = result.survey if isinstance(result.survey, Path) else result.survey.root
    return survey, Path(result.truth)


@pytest.mark.slow
def test_true_albedo_is_consistent_and_raw_images_are_not(simulated):
    survey, truth = simulated
    albedo = evaluate_survey(survey, truth / "albedo", truth, n_points=5000)
    raw = evaluate_survey(survey, survey / "images", truth, n_points=5000)
    assert albedo["points"] == raw["points"] > 500
    assert albedo["albedo_r2"]["mean"] > 0.999 > raw["albedo_r2"]["mean"]
    assert albedo["inconsistency_index"]["mean"] < 0.05
    assert raw["inconsistency_index"]["mean"] > 5 * albedo["inconsistency_index"]["mean"]


@pytest.mark.slow
def test_with_the_true_geometry_in_the_truth_folder_the_mesh_index_ignores_sfm_errors(
        sim_survey, tmp_path):
    """A survey whose own poses are off (3 cm per image) scores worse on its own geometry;
    with the true sfm/ and ranges/ in the truth folder (as the simulator writes them) it
    scores as the exact survey does."""
    from seacolour.sfm.model import read_model

    survey = tmp_path / "survey"
    shutil.copytree(sim_survey.survey, survey, symlinks=True)
    rng = np.random.default_rng(1)
    views = [View(v.name, v.camera, v.rotation, v.translation + rng.normal(0, 0.03, 3))
             for v in read_model(sim_survey.survey / "sfm")]
    shutil.rmtree(survey / "sfm")
    write_colmap_text(survey / "sfm", views)
    truth = tmp_path / "truth"
    truth.mkdir()
    (truth / "albedo").symlink_to(sim_survey.truth / "albedo")
    plain = evaluate_survey(survey, survey / "images", truth)["inconsistency_index"]["mean"]
    exact = evaluate_survey(sim_survey.survey, survey / "images", truth)
    shutil.copytree(sim_survey.survey / "sfm", truth / "sfm")
    shutil.copytree(sim_survey.survey / "ranges", truth / "ranges")
    with_truth = evaluate_survey(survey, survey / "images", truth)
    assert with_truth["inconsistency_index"]["mean"] == pytest.approx(
        exact["inconsistency_index"]["mean"], rel=1e-6)
    assert plain > 1.05 * exact["inconsistency_index"]["mean"]
