"""Range maps by ray casting: Euclidean range, not z-depth."""

import shutil

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from seacolour.geometry import (
    MeshRanges,
    PixelGrid,
    Rasteriser,
    RayCaster,
    cast_view,
    interpolate_point_ranges,
    range_map,
)
from seacolour.ranges import compute_ranges, read_ranges_summary
from seacolour.sfm import Camera, View, read_mesh, read_model, write_colmap_text, write_ply
from seacolour.survey import (
    SurveyError,
    discover_survey,
    read_range,
    write_image,
    write_range,
)
from seacolour.survey.images import image_stem


def _plane(z=0.0, offset=(0.0, 0.0)):
    ox, oy = offset
    vertices = np.array([[ox - 50, oy - 50, z], [ox + 50, oy - 50, z], [ox - 50, oy + 50, z],
                         [ox + 50, oy + 50, z]])
    return vertices, np.array([[0, 1, 2], [1, 3, 2]])


def _down_view(centre, camera):
    rotation = Rotation.from_euler("x", 180, degrees=True).as_matrix()  # look along -z
    return View("a.png", camera, rotation, -rotation @ np.asarray(centre, float))


@pytest.mark.parametrize("offset", [(0.0, 0.0), (500_000.0, 6_000_000.0)])
def test_range_over_a_plane_is_euclidean(offset):
    camera = Camera("PINHOLE", 32, 24, (30.0, 30.0, 16.0, 12.0))
    vertices, faces = _plane(offset=offset)
    view = _down_view([offset[0], offset[1], 2.0], camera)
    ranges = range_map(view, RayCaster(vertices, faces))
    rays = camera.pixel_rays()
    expected = 2.0 / rays[..., 2]  # z-depth 2 m everywhere; range grows off-axis
    np.testing.assert_allclose(ranges, expected, rtol=2e-6)
    assert ranges.max() > 2.05  # so this is not z-depth


def test_misses_are_nan_and_faces_reported():
    camera = Camera("PINHOLE", 16, 12, (15.0, 15.0, 8.0, 6.0))
    view = _down_view([0.0, 0.0, 2.0], camera)
    vertices = np.array([[-5.0, -5, 0], [5, -5, 0], [-5, 5, 0]])  # half the view misses
    ranges, faces = cast_view(view, RayCaster(vertices, np.array([[0, 1, 2]])))
    assert np.isnan(ranges).any() and np.isfinite(ranges).any()
    assert ((faces == -1) == np.isnan(ranges)).all()


def test_raycaster_validates():
    with pytest.raises(ValueError, match="faces must be a non-empty"):
        RayCaster(np.zeros((3, 3)), np.zeros((0, 3), int))
    with pytest.raises(ValueError, match=r"faces index vertices outside 0\.\.2"):
        RayCaster(np.zeros((3, 3)), np.array([[0, 1, 5]]))


# --- the rasteriser: the same first hits as Embree, faster --------------------------------

def _bumpy(n=60, extent=6.0):
    x, y = np.meshgrid(np.linspace(-extent, extent, n), np.linspace(-extent, extent, n))
    z = 0.4 * np.sin(1.7 * x) * np.cos(1.3 * y) + 0.8 * np.exp(-(x ** 2 + y ** 2))
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = (idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(),
                  idx[1:, 1:].ravel())
    faces = np.concatenate([np.column_stack([a, b, c]), np.column_stack([b, d, c])])
    return np.column_stack([x.ravel(), y.ravel(), z.ravel()]), faces


@pytest.mark.parametrize("camera, euler", [
    (Camera("PINHOLE", 64, 48, (60.0, 61.0, 32.0, 24.5)), [180, 0, 0]),
    (Camera("SIMPLE_PINHOLE", 50, 40, (45.0, 25.0, 20.0)), [150, 20, 35]),  # oblique
    (Camera("OPENCV", 64, 48, (50.0, 50.5, 32.5, 23.5, -0.3, 0.09, 0.002, -0.001)),
     [170, -10, 80]),
    (Camera("OPENCV_FISHEYE", 64, 48, (30.0, 30.0, 32.0, 24.0, 0.05, -0.01, 0.0, 0.0)),
     [180, 5, 0]),
])
def test_rasteriser_agrees_with_embree(camera, euler):
    vertices, faces = _bumpy()
    rotation = Rotation.from_euler("xyz", euler, degrees=True).as_matrix()
    view = View("a.png", camera, rotation, -rotation @ np.array([0.3, -0.4, 2.5]))
    grid = PixelGrid.of(camera)
    depth, face = Rasteriser(vertices, faces, chunk_size=16).depth(view, grid)
    ranges, ref_face = cast_view(view, RayCaster(vertices, faces), grid.rays)
    hit = face >= 0
    assert hit.mean() > 0.5
    np.testing.assert_array_equal(hit, np.isfinite(ranges))
    np.testing.assert_allclose(depth[hit] * grid.norm[hit], ranges[hit], rtol=2e-6)
    assert (face == ref_face).mean() > 0.99  # differ only on shared edges


def test_rasteriser_hands_over_what_it_cannot_do():
    # a wall beside a horizontal camera, from behind it to far ahead: its triangles cross
    # the camera plane (z = 0) and are seen, so they cannot be projected
    wall = np.array([[1.0, -10, -5], [1, 10, -5], [1, -10, 5], [1, 10, 5]])
    faces = np.array([[0, 1, 2], [1, 3, 2]])
    rotation = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # looking along +y
    side = View("a.png", Camera("PINHOLE", 32, 24, (20.0, 20.0, 16.0, 12.0)), rotation,
                np.zeros(3))
    assert Rasteriser(wall, faces).depth(side, PixelGrid.of(side.camera)) is None
    meshes = MeshRanges(wall, faces)
    ranges = meshes.range_map(side)
    assert meshes.fallbacks == 1 and np.isfinite(ranges).any()
    np.testing.assert_array_equal(ranges, range_map(side, RayCaster(wall, faces)))
    # looking across a bumpy surface the camera is partly inside: nothing seen crosses
    vertices, faces = _bumpy()
    inside = View("b.png", side.camera, rotation, -rotation @ np.array([0.0, 0.0, 0.5]))
    depth, _ = Rasteriser(vertices, faces).depth(inside, PixelGrid.of(inside.camera))
    grid = PixelGrid.of(inside.camera)
    np.testing.assert_allclose(np.where(np.isfinite(depth), depth * grid.norm, np.nan),
                               range_map(inside, RayCaster(vertices, faces)), rtol=2e-6)
    with pytest.raises(ValueError, match="engine must be one of raster, embree, got 'gpu'"):
        MeshRanges(vertices, faces, engine="gpu")


# --- distortion: range maps follow the stored (distorted) pixel grid ----------------------

def test_distorted_camera_ranges_are_along_each_stored_pixels_ray():
    camera = Camera("OPENCV", 48, 36, (40.0, 41.0, 24.0, 18.5, -0.25, 0.06, 0.002, -0.001))
    vertices, faces = _plane(z=0.0)
    view = _down_view([0.3, -0.2, 2.0], camera)
    ranges = range_map(view, RayCaster(vertices, faces))
    rays = view.world_rays()
    hits = view.centre + ranges[..., None] * rays
    np.testing.assert_allclose(hits[..., 2], 0.0, atol=2e-5)  # on the plane
    uv, _ = view.project(hits.reshape(-1, 3))  # and seen at the pixel's own centre
    jj, ii = np.meshgrid(np.arange(48) + 0.5, np.arange(36) + 0.5)
    np.testing.assert_allclose(uv, np.column_stack([jj.ravel(), ii.ravel()]), atol=1e-3)
    pinhole = Camera("PINHOLE", 48, 36, camera.params[:4])
    undistorted = range_map(_down_view([0.3, -0.2, 2.0], pinhole), RayCaster(vertices, faces))
    assert np.abs(ranges[0, 0] - undistorted[0, 0]) > 0.05  # distortion matters at corners


# --- the points method ---------------------------------------------------------------------

def _tilted_plane_points(rng, n=60):
    xy = rng.uniform(-1.2, 1.2, size=(n, 2))
    return np.column_stack([xy, 0.2 * xy[:, 0] - 0.1 * xy[:, 1]])


@pytest.mark.parametrize("model, params", [
    ("PINHOLE", (30.0, 30.0, 16.0, 12.0)),
    ("OPENCV", (30.0, 31.0, 16.0, 12.5, -0.2, 0.05, 0.001, 0.002)),
])
def test_point_interpolation_is_exact_on_a_plane_and_unknown_outside_the_hull(model, params):
    camera = Camera(model, 32, 24, params)
    points = _tilted_plane_points(np.random.default_rng(1))
    view = _down_view([0.0, 0.0, 2.0], camera)
    ranges = interpolate_point_ranges(view, points)
    # the same plane, ray-cast
    plane = np.array([[-9.0, -9, 0], [9, -9, 0], [-9, 9, 0], [9, 9, 0]])
    plane[:, 2] = 0.2 * plane[:, 0] - 0.1 * plane[:, 1]
    truth = range_map(view, RayCaster(plane, np.array([[0, 1, 2], [1, 3, 2]])))
    known = np.isfinite(ranges)
    assert 0.3 < known.mean() < 1.0  # some pixels fall outside the points' hull
    np.testing.assert_allclose(ranges[known], truth[known], rtol=1e-5)
    # outside: the hull of the projected points
    from scipy.spatial import Delaunay

    cam = view.to_camera(points)
    hull = Delaunay(cam[:, :2] / cam[:, 2:])
    rays = camera.pixel_rays()
    inside = hull.find_simplex((rays[..., :2] / rays[..., 2:]).reshape(-1, 2)) >= 0
    assert (inside.reshape(known.shape) == known).mean() > 0.99


def test_point_interpolation_degenerate_inputs_give_unknown():
    camera = Camera("PINHOLE", 16, 12, (15.0, 15.0, 8.0, 6.0))
    view = _down_view([0.0, 0.0, 2.0], camera)
    assert np.isnan(interpolate_point_ranges(view, np.zeros((0, 3)))).all()
    line = np.column_stack([np.linspace(-1, 1, 5), np.zeros(5), np.zeros(5)])
    assert np.isnan(interpolate_point_ranges(view, line)).all()
    behind = np.array([[0.0, 0, 5], [1, 0, 5], [0, 1, 5]])  # above the camera: behind it
    assert np.isnan(interpolate_point_ranges(view, behind)).all()


def test_image_stem():
    assert image_stem("cam0/img_0001.png") == "img_0001"
    assert image_stem("PR_20101027_233023_464_LC16") == "PR_20101027_233023_464_LC16"
    assert image_stem("img.0001") == "img.0001"
    assert image_stem("a\\b\\c.JPG") == "c"


# --- compute_ranges on the simulator ------------------------------------------------------

@pytest.fixture()
def survey(sim_survey, tmp_path):
    """A private copy of the shared simulated survey, without its range maps."""
    root = tmp_path / "survey"
    shutil.copytree(sim_survey.survey, root, ignore=shutil.ignore_patterns("ranges"))
    return root


def _errors_away_from_edges(written, truth_dir):
    import cv2

    errors, coverage = [], []
    for path in written:
        ranges = read_range(path)
        truth = read_range(truth_dir / "ranges" / path.name)
        grad = np.nan_to_num(np.abs(cv2.Laplacian(np.nan_to_num(truth), cv2.CV_32F)))
        edge = cv2.dilate((grad > 0.02 * np.nanmedian(truth)).astype(np.uint8),
                          np.ones((5, 5), np.uint8)) > 0
        ok = np.isfinite(ranges) & np.isfinite(truth) & ~edge
        errors.append(np.abs(ranges[ok] - truth[ok]) / truth[ok])
        coverage.append(np.isfinite(ranges[np.isfinite(truth)]).mean())
    return np.concatenate(errors), float(np.mean(coverage))


@pytest.mark.slow
def test_mesh_ranges_match_the_truth(survey, sim_survey):
    calls = []
    result = compute_ranges(survey, progress=lambda d, t: calls.append((d, t)))
    assert result.method == "mesh" and result.mesh == survey / "mesh.ply"
    assert len(result.written) == sim_survey.n_images and not result.missing_from_model
    assert calls[-1] == (sim_survey.n_images, sim_survey.n_images)
    errors, coverage = _errors_away_from_edges(result.written, sim_survey.truth)
    assert np.median(errors) < 0.005 and np.percentile(errors, 99) < 0.02
    assert coverage > 0.99 and result.hit_fraction > 0.99
    # the simulator records its metric poses in sfm/seacolour.json
    assert result.units_metric and result.units == "metres"
    summary = read_ranges_summary(survey)
    assert summary["units"] == "metres" and summary["written"] == sim_survey.n_images


def test_point_ranges_match_the_truth_where_supported(survey, sim_survey):
    result = compute_ranges(survey, method="points", workers=2)
    assert result.method == "points" and result.mesh is None
    errors, coverage = _errors_away_from_edges(result.written, sim_survey.truth)
    assert np.median(errors) < 0.01 and np.percentile(errors, 90) < 0.03
    assert coverage > 0.6


@pytest.mark.slow
def test_threads_and_engines_give_the_same_ranges(survey, tmp_path):
    one = compute_ranges(survey, workers=1)
    assert one.engine == "raster" and one.fallbacks == 0
    first = [read_range(p) for p in one.written]
    two = compute_ranges(survey, workers=2, overwrite=True)
    for a, path in zip(first, two.written, strict=True):
        np.testing.assert_array_equal(a, read_range(path))
    embree = compute_ranges(survey, engine="embree", overwrite=True)
    for a, path in zip(first, embree.written, strict=True):
        np.testing.assert_allclose(read_range(path), a, rtol=1e-5)


@pytest.mark.slow
def test_existing_range_maps_are_not_overwritten(survey):
    (survey / "ranges").mkdir()
    write_range(survey / "ranges" / "img_0003.npy", np.ones((120, 160), np.float32))
    with pytest.raises(ValueError, match=r"img_0003\.npy exists.*overwrite"):
        compute_ranges(survey)
    assert not (survey / "ranges" / "img_0000.tif").exists()  # nothing written
    compute_ranges(survey, overwrite=True)
    assert not (survey / "ranges" / "img_0003.npy").exists()  # replaced by the .tif
    assert (survey / "ranges" / "img_0003.tif").is_file()
    discover_survey(survey)  # still one range map per stem


def test_scale_makes_ranges_metric_and_scales_them(survey, sim_survey):
    result = compute_ranges(survey, scale=2.5)
    assert result.units_metric and result.scale == 2.5
    truth = read_range(sim_survey.truth / "ranges" / "img_0005.tif")
    np.testing.assert_allclose(read_range(survey / "ranges" / "img_0005.tif"), 2.5 * truth,
                               rtol=1e-5)
    assert read_ranges_summary(survey)["units"] == "metres"
    with pytest.raises(ValueError, match="scale must be a positive number, got -1"):
        compute_ranges(survey, scale=-1, overwrite=True)


@pytest.mark.slow
def test_sfm_metadata_declares_metric_units(survey):
    (survey / "sfm" / "seacolour.json").unlink()  # a model nothing scaled: model units
    result = compute_ranges(survey)
    assert not result.units_metric and result.units == "model units"
    assert read_ranges_summary(survey)["units"] == "model"
    (survey / "sfm" / "seacolour.json").write_text('{"units": "metres"}')
    assert compute_ranges(survey, overwrite=True).units_metric


def test_images_the_model_lacks_are_listed(survey):
    views = read_model(survey / "sfm")
    write_colmap_text(survey / "sfm", [v for v in views if v.stem != "img_0007"])
    result = compute_ranges(survey)
    assert result.missing_from_model == ["img_0007.png"]
    assert not (survey / "ranges" / "img_0007.tif").exists()
    assert len(result.written) == len(views) - 1


def test_model_names_matching_no_image_fail(survey):
    views = read_model(survey / "sfm")
    renamed = [View(f"other_{v.name}", v.camera, v.rotation, v.translation) for v in views]
    write_colmap_text(survey / "sfm", renamed)
    with pytest.raises(SurveyError, match=r"none of its 24 image names \('other_img_0000"):
        compute_ranges(survey)


def test_mesh_in_another_frame_fails(survey):
    vertices, faces = read_mesh(survey / "mesh.ply")
    write_ply(survey / "mesh.ply", vertices + [40.0, 0.0, 0.0], faces)
    with pytest.raises(SurveyError, match=r"mesh\.ply: only 0\.0% of sample rays .* most rays "
                                          "miss"):
        compute_ranges(survey)


def test_unsupported_camera_model_fails(survey):
    path = survey / "sfm" / "cameras.txt"
    path.write_text(path.read_text().replace("PINHOLE", "KANNALA_FOO"))
    with pytest.raises(SurveyError, match="unsupported camera model 'KANNALA_FOO'"):
        compute_ranges(survey)


def test_empty_model_fails(survey):
    write_colmap_text(survey / "sfm", [])
    with pytest.raises(SurveyError, match="no registered images"):
        compute_ranges(survey)


def test_missing_inputs_and_bad_arguments(survey, tmp_path):
    with pytest.raises(ValueError, match="method must be one of mesh, points, got 'rays'"):
        compute_ranges(survey, method="rays")
    with pytest.raises(ValueError, match="workers must be an integer >= 1, got 0"):
        compute_ranges(survey, workers=0)
    (survey / "mesh.ply").unlink()
    with pytest.raises(SurveyError, match="method 'mesh' needs a mesh"):
        compute_ranges(survey, method="mesh")
    assert compute_ranges(survey).method == "points"  # the default without a mesh
    shutil.rmtree(survey / "sfm")
    with pytest.raises(SurveyError, match=r"no SfM model .*seacolour sfm"):
        compute_ranges(survey, overwrite=True)


def test_image_size_must_match_the_camera(survey):
    views = read_model(survey / "sfm")
    camera = views[0].camera
    half = Camera(camera.model, camera.width // 2, camera.height // 2,
                  tuple(p / 2 for p in camera.params))
    write_colmap_text(survey / "sfm", [View(v.name, half, v.rotation, v.translation)
                                       for v in views])
    with pytest.raises(SurveyError, match=r"img_0000\.png: image is 160x120 but its camera in "
                                          ".* is 80x60"):
        compute_ranges(survey)


def test_distorted_colmap_model_end_to_end(tmp_path):
    """A distorted camera in a binary COLMAP model: ranges on the stored pixel grid."""
    import pycolmap

    root = tmp_path / "survey"
    camera = Camera("OPENCV", 40, 30, (36.0, 36.5, 20.0, 15.5, -0.3, 0.08, 0.001, 0.001))
    view = _down_view([0.1, 0.2, 1.5], camera)
    view = View("a.png", camera, view.rotation, view.translation)
    write_image(root / "images" / "a.png", np.full((30, 40, 3), 0.5, np.float32))
    write_colmap_text(tmp_path / "text", [view])
    rec = pycolmap.Reconstruction(str(tmp_path / "text"))
    (root / "sfm").mkdir()
    rec.write_binary(str(root / "sfm"))
    vertices, faces = _plane(z=0.0)
    write_ply(root / "mesh.ply", vertices, faces)
    result = compute_ranges(root)
    ranges = read_range(result.written[0])
    rays = camera.pixel_rays()
    np.testing.assert_allclose(ranges, 1.5 / rays[..., 2], rtol=1e-5)


def test_correction_needs_ranges_only_up_to_scale(sim_survey_eq7):
    """Ranges in model units (metres * s) give the same correction: b absorbs s.

    The fit's options that are lengths (``min_spread``, metres) or inverse lengths
    (``b_bounds``, 1/m) must be given in the same units.
    """
    from dataclasses import replace

    from seacolour.correct import correct_image, correction_params
    from seacolour.fit import fit_attenuation
    from seacolour.stats import SurveyStats, accumulate, range_bin_edges
    from seacolour.survey import load_item

    s = 3.7
    items = [load_item(item) for item in discover_survey(sim_survey_eq7.survey).items]
    stats, fits = {}, {}
    for k in (1.0, s):
        ranges = [r * np.float32(k) for _, r in items]
        stats[k] = SurveyStats.empty(*ranges[0].shape, range_bin_edges(ranges, bins=16),
                                     grid=8)
        for (image, _), r in zip(items, ranges, strict=True):
            accumulate(stats[k], image, r)
        fits[k] = fit_attenuation(stats[k], b_bounds=(0.0, 5.0 / k), min_spread=0.25 * k)
    # the fit: b scales by 1/s, a*, c and sigma_R do not change
    both = fits[1.0].fitted & fits[s].fitted
    assert both.sum() > 0.9 * max(fits[1.0].fitted.sum(), fits[s].fitted.sum()) > 0
    np.testing.assert_allclose(fits[s].b[both], fits[1.0].b[both] / s, rtol=1e-2, atol=1e-4)
    for name in ("a_star", "c", "sigma_r"):
        np.testing.assert_allclose(getattr(fits[s], name)[both],
                                   getattr(fits[1.0], name)[both], rtol=1e-2, atol=1e-4)
    # the correction: with b / s and ranges * s, the same image comes out
    fit = fits[1.0]
    scaled = replace(fit, b=(fit.b / np.float32(s)).astype(np.float32), edges=fit.edges * s)
    image, ranges = items[5]
    metres = correct_image(image, ranges, correction_params(stats[1.0], fit=fit))
    units = correct_image(image, ranges * np.float32(s), correction_params(stats[s], fit=scaled))
    np.testing.assert_allclose(units, metres, atol=1e-4)
