"""Meshes from sparse SfM points: 2.5D heightfield and trimmed Poisson."""

import shutil

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from seacolour.geometry import RayCaster, point_residual
from seacolour.ranges import compute_ranges
from seacolour.sfm import read_mesh, read_model
from seacolour.sfm.meshing import (
    build_mesh,
    estimate_normals,
    height_outliers,
    heightfield_fit,
    heightfield_mesh,
    model_geometry,
    poisson_mesh,
    survey_geometry,
    up_direction,
)
from seacolour.sfm.model import read_points
from seacolour.survey import SurveyError, read_range


def _surface(xy):
    return 0.3 * np.sin(xy[:, 0]) * np.cos(0.7 * xy[:, 1])


def _sample(rng, n=1500, hole=True):
    xy = rng.uniform(-3, 3, size=(n, 2))
    if hole:
        xy = xy[np.linalg.norm(xy - [1.0, 1.0], axis=1) > 0.9]
    return np.column_stack([xy, _surface(xy)])


def _heights_at(vertices, faces, xy):
    caster = RayCaster(vertices, faces)
    origins = np.column_stack([xy, np.full(len(xy), 10.0)])
    return 10.0 - caster.cast(origins, np.tile([0.0, 0, -1], (len(xy), 1))).distance


def test_heightfield_follows_the_surface_and_is_trimmed_at_holes():
    rng = np.random.default_rng(0)
    points = _sample(rng)
    vertices, faces = heightfield_mesh(points, np.array([0.0, 0, 1]))
    assert len(vertices) > 0.99 * len(points)  # no outliers in clean data
    probe = rng.uniform(-2.5, 2.5, size=(4000, 2))
    heights = _heights_at(vertices, faces, probe)
    in_hole = np.linalg.norm(probe - [1.0, 1.0], axis=1) < 0.6
    assert np.isnan(heights[in_hole]).mean() > 0.95  # the hole is not bridged
    ok = ~in_hole & np.isfinite(heights)
    assert ok.mean() > 0.85
    assert np.abs(heights[ok] - _surface(probe[ok])).max() < 0.03
    # counter-clockwise seen from up: normals point up
    c = vertices[faces]
    normals = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
    assert (normals[:, 2] > 0).all()


def test_height_outliers_are_dropped():
    rng = np.random.default_rng(1)
    points = _sample(rng, hole=False)
    spikes = points[:5] + [0, 0, 1.5]
    cloud = np.vstack([points, spikes])
    assert height_outliers(cloud, [0, 0, 1])[-5:].all()
    vertices, _ = heightfield_mesh(cloud, np.array([0.0, 0, 1]))
    assert not any((np.abs(vertices - s).sum(axis=1) < 1e-12).any() for s in spikes)


def test_heightfield_in_a_tilted_frame():
    rng = np.random.default_rng(2)
    rot = Rotation.from_euler("xy", [30, -20], degrees=True).as_matrix()
    points = _sample(rng, hole=False) @ rot.T + [100.0, -50.0, 7.0]
    vertices, faces = heightfield_mesh(points, rot[:, 2])
    assert len(faces) > 1.8 * len(vertices) * 0.9


def test_up_direction_is_opposite_the_view_direction():
    down = Rotation.from_euler("x", 180, degrees=True).as_matrix()
    np.testing.assert_allclose(up_direction(np.stack([down, down])), [0, 0, 1], atol=1e-12)
    with pytest.raises(ValueError, match="all directions"):
        up_direction(np.stack([down, np.eye(3)]))


def test_poisson_mesh_is_trimmed_to_the_points():
    rng = np.random.default_rng(3)
    points = _sample(rng)
    normals = estimate_normals(points, np.array([0.0, 0, 1]))
    assert (normals[:, 2] > 0.8).all()
    vertices, faces = poisson_mesh(points, normals, depth=7)
    probe = rng.uniform(-2.5, 2.5, size=(3000, 2))
    heights = _heights_at(vertices, faces, probe)
    ok = np.isfinite(heights)
    assert ok.mean() > 0.8
    assert np.median(np.abs(heights[ok] - _surface(probe[ok]))) < 0.02
    assert np.abs(vertices[:, 2]).max() < 1.0  # no closed balloon around the points


def test_too_few_points():
    with pytest.raises(ValueError, match="at least 3 points"):
        heightfield_mesh(np.zeros((2, 3)), np.array([0.0, 0, 1]))
    with pytest.raises(ValueError, match=r"points must have shape \(P, 3\)"):
        heightfield_mesh(np.zeros((5, 2)), np.array([0.0, 0, 1]))


@pytest.mark.parametrize("method", ["heightfield", "poisson"])
def test_build_mesh_on_the_simulator(sim_survey, tmp_path, method):
    root = tmp_path / "survey"
    shutil.copytree(sim_survey.survey, root, ignore=shutil.ignore_patterns("ranges", "mesh.ply"))
    result = build_mesh(root, method=method)
    assert result.path == root / "mesh.ply" and result.n_faces > 100
    vertices, faces = read_mesh(result.path)
    assert len(faces) == result.n_faces
    with pytest.raises(ValueError, match=r"mesh\.ply exists"):
        build_mesh(root)
    ranges = compute_ranges(root)
    errors = []
    for path in ranges.written:
        r, t = read_range(path), read_range(sim_survey.truth / "ranges" / path.name)
        ok = np.isfinite(r) & np.isfinite(t)
        errors.append(np.abs(r[ok] - t[ok]) / t[ok])
    errors = np.concatenate(errors)
    assert np.median(errors) < 0.01 and np.percentile(errors, 90) < 0.04


def test_build_mesh_errors(sim_survey, tmp_path):
    with pytest.raises(ValueError, match="method must be one of heightfield, poisson"):
        build_mesh(sim_survey.survey, method="marching")
    with pytest.raises(SurveyError, match="no COLMAP model"):
        build_mesh(tmp_path)


# --- which geometry fits the survey ------------------------------------------------------


def _slope(rng, n=2000, degrees=25.0):
    """Points on a plane rising ``degrees`` along +y (a reef slope), 2 cm noise."""
    xy = rng.uniform(-3, 3, size=(n, 2))
    return np.column_stack([xy, np.tan(np.radians(degrees)) * xy[:, 1]
                            + 0.02 * rng.normal(size=n)])


def test_survey_geometry_of_the_simulator_is_downward(sim_survey):
    geometry = model_geometry(sim_survey.survey / "sfm")
    assert geometry.method == "heightfield"
    assert geometry.view_angle < 10 and geometry.fit > 0.95
    assert geometry.down[2] < -0.99  # the simulator's world z is up
    assert geometry.n_views == 24
    assert geometry.message.startswith("downward survey: median view angle")
    assert geometry.to_dict()["method"] == "heightfield"


def test_survey_geometry_of_cameras_looking_at_a_slope_from_the_side():
    rng = np.random.default_rng(4)
    points = _slope(rng)
    centres = np.column_stack([np.linspace(-2, 2, 10), np.full(10, -6.0), np.zeros(10)])
    side = survey_geometry(points, centres, np.tile([0.0, 1, 0], (10, 1)))
    assert side.method == "points"
    assert side.view_angle == pytest.approx(65, abs=1)  # 90 - 25
    assert np.dot(side.down, [0, np.sin(np.radians(25)), -np.cos(np.radians(25))]
                  ) == pytest.approx(1, abs=1e-3)  # the slope's normal, away from the cameras
    assert "oblique survey: median view angle 65 deg" in side.message
    above = survey_geometry(points, centres + [0, 6, 6], np.tile([0.0, 0, -1], (10, 1)))
    assert above.method == "heightfield" and above.view_angle == pytest.approx(25, abs=1)
    steep = survey_geometry(points, centres + [0, 6, 6], np.tile([0.0, 0, -1], (10, 1)),
                            max_view_angle=20)
    assert steep.method == "points"


def test_heightfield_fit_of_an_overhang():
    rng = np.random.default_rng(5)
    floor = np.column_stack([rng.uniform(0, 2, (1000, 2)), np.zeros(1000)])
    shelf = np.column_stack([rng.uniform(1, 2, 500), rng.uniform(0, 2, 500), np.full(500, 0.5)])
    up = np.array([0.0, 0, 1])
    assert heightfield_fit(floor, up) == 1.0
    assert heightfield_fit(np.vstack([floor, shelf]), up) < 0.7  # the shelf hides the floor
    cameras = np.column_stack([rng.uniform(0, 2, (8, 2)), np.full(8, 3.0)])
    geometry = survey_geometry(np.vstack([floor, shelf]), cameras, np.tile(-up, (8, 1)))
    assert geometry.method == "points" and geometry.view_angle < 30  # downward, yet
    assert geometry.message.startswith("rough surface: only 64% of the SfM points fit")


# --- range maps checked against the SfM points they see ----------------------------------


def test_point_residual_of_a_true_and_a_scaled_range_map(sim_survey):
    views = read_model(sim_survey.survey / "sfm")
    sparse = read_points(sim_survey.survey / "sfm")
    view = views[5]
    seen = sparse.xyz[sparse.observed[view.name]]
    truth = read_range(sim_survey.truth / "ranges" / f"{view.stem}.tif")
    assert point_residual(view, truth, seen) < 0.01
    assert point_residual(view, 1.2 * truth, seen) == pytest.approx(0.2, abs=0.01)
    assert point_residual(view, 2.0 * truth, seen, scale=2.0) < 0.01  # metres per unit
    assert np.isnan(point_residual(view, np.full_like(truth, np.nan), seen))


def test_a_range_map_that_disagrees_with_its_points_is_flagged(survey_with_a_wrong_range_map,
                                                               caplog):
    from seacolour.ranges import read_ranges_summary

    root = survey_with_a_wrong_range_map
    with caplog.at_level("WARNING", logger="seacolour.ranges"):
        result = compute_ranges(root)
    assert result.method == "mesh" and result.suspect == ["img_0007"]
    summary = read_ranges_summary(root)
    assert summary["suspect"] == ["img_0007"]
    assert summary["point_residual"]["img_0007"] == pytest.approx(0.3, abs=0.01)
    others = [r for s, r in summary["point_residual"].items() if s != "img_0007"]
    assert len(others) == 23 and max(others) < 0.01  # the true mesh agrees with its points
    assert "1 range maps disagree with the SfM points they see" in caplog.text
    assert "img_0007 (30%)" in caplog.text


# --- ranges --build-mesh auto ------------------------------------------------------------


def test_ranges_build_mesh_auto_on_a_downward_and_an_oblique_survey(sim_survey, tmp_path,
                                                                     monkeypatch):
    from typer.testing import CliRunner

    import seacolour.sfm.meshing as meshing
    from seacolour.cli import app
    from seacolour.ranges import read_ranges_summary

    root = tmp_path / "survey"
    shutil.copytree(sim_survey.survey, root, ignore=shutil.ignore_patterns("ranges", "mesh.ply"))
    result = CliRunner().invoke(app, ["ranges", str(root), "--build-mesh", "auto"])
    assert result.exit_code == 0, result.output
    assert (root / "mesh.ply").is_file() and read_ranges_summary(root)["method"] == "mesh"
    assert "downward survey: median view angle" in result.output
    # an oblique survey gets range maps from its points and no mesh
    oblique = meshing.SurveyGeometry("points", 60.0, 1.0, (0.0, 1.0, 0.0), 100, 24)
    monkeypatch.setattr(meshing, "model_geometry", lambda sfm: oblique)
    (root / "mesh.ply").unlink()
    result = CliRunner().invoke(app, ["ranges", str(root), "--build-mesh", "auto",
                                      "--overwrite"])
    assert result.exit_code == 0, result.output
    assert not (root / "mesh.ply").exists() and read_ranges_summary(root)["method"] == "points"
    assert "oblique survey: median view angle 60 deg" in result.output
