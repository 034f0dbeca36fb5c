"""The simulator's field effects (issue #13): unequal reflector strobes, sunlight, marine snow,
auto-exposure and imperfect SfM; and that their defaults leave the other presets alone."""

from __future__ import annotations

import json
from dataclasses import replace

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from seacolour.geometry import RayCaster, cast_view
from seacolour.sfm import read_mesh, read_model
from seacolour.simulate import PRESETS, SimulationParams, simulate_survey
from seacolour.simulate.render import (
    Renderer,
    beam_profile,
    read_units_per_dn,
    strobe_geometry,
    strobe_irradiance,
)
from seacolour.simulate.terrain import survey_terrain
from seacolour.simulate.writer import MARKER, build_scene
from seacolour.survey import read_image, read_range

N_FIELD = 12
FIELD_SIZE = (170, 128)
TINY = {"n_images": 4, "size": (48, 36), "seed": 3}
LUMA = np.array([0.2126, 0.7152, 0.0722])


def _files(root) -> dict[str, bytes]:
    """Every rendered file (not the marker, which records the call: its preset name)."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != MARKER}


def _json(result, name: str) -> dict:
    return json.loads((result.truth / name).read_text())


@pytest.fixture(scope="module")
def field(tmp_path_factory):
    """A small survey of the ``field`` preset (read-only)."""
    out = tmp_path_factory.mktemp("field") / "survey"
    return simulate_survey(out, preset="field", n_images=N_FIELD, size=FIELD_SIZE, seed=0)


# --- the defaults change nothing ------------------------------------------------------------

def test_neutral_knobs_leave_the_survey_byte_identical(tmp_path):
    # Knobs that only matter with another one on, and the other knobs at explicit zeros:
    # none of them may draw from the streams the default preset uses.
    neutral = replace(PRESETS["default"], strobe_power=(1.0, 1.0), strobe_tint=(1.0, 1.0, 1.0),
                      strobe_shift=(0.0,) * 6, ambient=(0.0, 0.0, 0.0), ambient_variation=0.5,
                      auto_exposure_target=0.0, auto_exposure_noise=0.2, marine_snow=0.0,
                      snow_radius_mm=(1.0, 5.0), pose_error_deg=0.0, pose_error_m=0.0,
                      mesh_smoothing=0.0, mesh_decimation=1, mesh_noise=0.0,
                      mesh_noise_wavelength=0.5, strobe_ring_gain=2.0)
    assert neutral != PRESETS["default"]
    plain = simulate_survey(tmp_path / "a", **TINY)
    other = simulate_survey(tmp_path / "b", preset=neutral, **TINY)
    assert _files(plain.survey) == _files(other.survey)
    for name in ("albedo", "ranges", "sfm"):
        assert _files(plain.truth / name) == _files(other.truth / name)
    assert set(_json(plain, "exposure.json").values()) == {1.0}
    lighting = _json(plain, "lighting.json")
    assert lighting["power_ratio"] == 1.0 and lighting["beam"]["profile"] == "cos"
    assert set(lighting["ambient"]["strength"].values()) == {1.0}
    assert set(lighting["marine_snow"]["particles"].values()) == {0}


def test_mesh_noise_alone_changes_only_the_survey_mesh_and_ranges(tmp_path):
    plain = simulate_survey(tmp_path / "a", **TINY)
    noisy = simulate_survey(tmp_path / "b", preset=replace(PRESETS["default"], mesh_noise=0.01),
                            **TINY)
    assert _files(plain.survey / "images") == _files(noisy.survey / "images")
    assert _files(plain.survey / "sfm") == _files(noisy.survey / "sfm")
    assert _files(plain.truth / "ranges") == _files(noisy.truth / "ranges")
    assert (noisy.truth / "mesh.ply").exists() and not (plain.truth / "mesh.ply").exists()
    diffs = []
    for path in sorted((noisy.survey / "ranges").glob("*.tif")):
        diffs.append((read_range(path) - read_range(noisy.truth / "ranges" / path.name)).ravel())
    diffs = np.concatenate(diffs)
    diffs = diffs[np.isfinite(diffs)]
    # ranges along near-vertical rays change about as much as the heights
    assert 0.005 < np.sqrt(np.mean(diffs ** 2)) < 0.02


def test_mesh_noise_has_the_configured_std_and_is_correlated():
    params = replace(PRESETS["default"], mesh_noise=0.01)
    scene = build_scene(params, 6, (64, 48), 0)
    noisy = survey_terrain(scene.terrain, params, np.random.default_rng(0))
    change = noisy.heights - scene.terrain.heights
    assert change.std() == pytest.approx(0.01, rel=0.1)
    assert abs(change.mean()) < 0.003
    lag = np.corrcoef(change[:, :-1].ravel(), change[:, 1:].ravel())[0, 1]
    assert lag > 0.5  # spatially correlated (0.2 m apart, 4 cm grid), not per-vertex
    assert survey_terrain(scene.terrain, PRESETS["default"], None) is scene.terrain


# --- auto-exposure --------------------------------------------------------------------------

def test_auto_exposure_scales_each_frame_to_the_target():
    fixed = replace(PRESETS["default"], noise=False)
    auto = replace(fixed, auto_exposure_target=0.18)
    scene = build_scene(fixed, 10, (64, 48), 2)
    plain = Renderer(fixed, scene.terrain, scene.camera, scene.caster)
    metered = Renderer(auto, scene.terrain, scene.camera, scene.caster)
    gains, meters = [], []
    for view in scene.views:
        a = plain.render(view, np.random.default_rng(0))
        b = metered.render(view, np.random.default_rng(0))
        np.testing.assert_allclose(b.expected, b.exposure * a.expected, rtol=1e-5, atol=1e-7)
        meters.append(float((a.expected.astype(np.float64) @ LUMA).mean()))
        gains.append(b.exposure)
        assert float((b.expected.astype(np.float64) @ LUMA).mean()) == pytest.approx(0.18,
                                                                                    rel=1e-4)
    gains, meters = np.array(gains), np.array(meters)
    assert np.std(np.log(gains)) > 0.05  # the gain varies from frame to frame ...
    np.testing.assert_allclose(gains * meters, 0.18, rtol=1e-4)  # ... against brightness


@pytest.mark.slow
def test_exposure_json_holds_the_gains_the_images_show(field, tmp_path):
    fixed = simulate_survey(tmp_path / "fixed", preset=replace(field.params,
                                                               auto_exposure_target=0.0),
                            n_images=N_FIELD, size=FIELD_SIZE, seed=0)
    gains = _json(field, "exposure.json")
    assert sorted(gains) == [f"img_{k:04d}" for k in range(N_FIELD)]
    assert set(_json(fixed, "exposure.json").values()) == {1.0}
    top = 4095 * read_units_per_dn(12)
    measured = []
    for stem, gain in gains.items():
        a = read_image(field.survey / "images" / f"{stem}.png").astype(np.float64)
        b = read_image(fixed.survey / "images" / f"{stem}.png").astype(np.float64)
        ok = (a < top) & (b < top)
        measured.append(a[ok].sum() / b[ok].sum())
        assert measured[-1] == pytest.approx(gain, rel=0.01)
    assert np.ptp(np.log(measured)) > 0.1


# --- strobes --------------------------------------------------------------------------------

def test_strobe_power_ratio_colour_and_asymmetric_mount():
    params = PRESETS["field"]
    positions, axes = strobe_geometry(params)
    np.testing.assert_allclose(positions, [[0.45, 0.03, 0.0], [-0.48, -0.02, 0.04]])
    # the same geometry relative to each strobe: a point 2 m down its axis, facing it
    points = positions + 2.0 * axes
    normals = -axes
    light = [strobe_irradiance(points[k:k + 1], normals[k:k + 1], positions, axes, params,
                               visible=np.eye(2, dtype=bool)[k:k + 1])[0] for k in range(2)]
    ratio = light[1] / light[0]
    np.testing.assert_allclose(ratio, 0.6 * np.asarray(params.strobe_tint), rtol=1e-9)
    assert ratio[0] > ratio[2]  # the second strobe is warmer


def test_reflector_beam_has_a_ring_and_a_soft_edge():
    params = PRESETS["field"]
    position, axis = np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]])
    angles = np.radians(np.arange(0.0, 70.0, 0.25))
    # points 1.5 m from the strobe at each angle off its axis, facing it
    dirs = np.column_stack([np.sin(angles), np.zeros_like(angles), np.cos(angles)])
    light = strobe_irradiance(1.5 * dirs, -dirs, position, axis, params)[:, 1]
    profile = light / light[0]
    np.testing.assert_allclose(profile, beam_profile(np.cos(angles), params), rtol=1e-9)
    degrees = np.degrees(angles)
    ring = degrees[np.argmax(profile)]
    assert abs(ring - params.strobe_ring_deg) < 3.0 and profile.max() > 1.2  # brighter ring
    assert profile[degrees >= 45.0].max() < 0.1  # dark beyond the edge ...
    # ... through a soft edge: a smooth fall, no step anywhere
    assert np.abs(np.diff(profile)).max() < 0.03
    falling = (degrees > ring) & (degrees < 50)
    assert (np.diff(profile[falling]) < 0).all()
    # no cos^p beam has a ring: every cos^p decreases from the axis
    assert profile[degrees <= ring].min() >= 1.0 - 1e-12
    cos = PRESETS["default"]
    assert (np.diff(beam_profile(np.cos(angles), cos)) <= 0).all()


def test_field_shading_kernel_matches_the_formula():
    params = replace(PRESETS["field"], shadows=False, noise=False, marine_snow=0.0,
                     auto_exposure_target=0.0)
    scene = build_scene(params, 4, (40, 30), 7)
    renderer = Renderer(params, scene.terrain, scene.camera, scene.caster)
    view = scene.views[1]
    frame = renderer.render(view, np.random.default_rng(0), 1)
    assert 0.8 <= frame.ambient <= 1.2
    d = frame.ranges.ravel().astype(np.float64)
    points = view.centre + d[:, None] * view.world_rays().reshape(-1, 3)
    normals = scene.terrain.face_normals[frame.faces.ravel()]
    strobes = renderer.strobes_cam @ view.rotation + view.centre
    light = strobe_irradiance(points, normals, strobes, renderer.axes_cam @ view.rotation, params)
    b = np.asarray(params.attenuation)
    vignetting = view.camera.pixel_rays().reshape(-1, 3)[:, 2] ** 4
    sun = frame.ambient * np.asarray(params.ambient) * np.clip(normals[:, 2:3], 0, None)
    albedo = frame.albedo.reshape(-1, 3)
    expected = ((renderer.gain * light + sun) * albedo * np.exp(-np.outer(d, b))
                * vignetting[:, None]
                + np.asarray(params.backscatter) * (1 - np.exp(-0.8 * d))[:, None])
    np.testing.assert_allclose(frame.expected.reshape(-1, 3), expected, rtol=1e-4)


# --- ambient light --------------------------------------------------------------------------

def test_ambient_light_lights_a_frame_with_the_strobes_off():
    sun = (0.01, 0.2, 0.3)
    params = replace(PRESETS["default"], strobe_power=(0.0, 0.0), ambient=sun, noise=False)
    scene = build_scene(params, 4, (64, 48), 1)
    renderer = Renderer(params, scene.terrain, scene.camera, scene.caster)
    view = scene.views[2]
    frame = renderer.render(view, np.random.default_rng(0))
    d = frame.ranges.ravel().astype(np.float64)
    normals = scene.terrain.face_normals[frame.faces.ravel()]
    b = np.asarray(params.attenuation)
    vignetting = view.camera.pixel_rays().reshape(-1, 3)[:, 2] ** 4
    formula = (np.asarray(sun) * frame.albedo.reshape(-1, 3) * np.clip(normals[:, 2:3], 0, None)
               * np.exp(-np.outer(d, b)) * vignetting[:, None]
               + np.asarray(params.backscatter) * (1 - np.exp(-0.8 * d))[:, None])
    np.testing.assert_allclose(frame.expected.reshape(-1, 3), formula, rtol=1e-4)
    # lit, weak in red: blue well above what the backscatter alone gives
    means = frame.expected.reshape(-1, 3).mean(axis=0)
    assert means[2] > 5 * params.backscatter[2] and means[0] < 0.1 * means[2]


def test_ambient_strength_varies_per_frame_and_is_recorded(field):
    lighting = _json(field, "lighting.json")
    strength = np.array(list(lighting["ambient"]["strength"].values()))
    assert len(strength) == N_FIELD
    assert strength.min() >= 0.8 - 1e-12 and strength.max() <= 1.2 + 1e-12
    assert strength.std() > 0.05
    assert lighting["ambient"]["E_amb"] == list(field.params.ambient)
    assert lighting["power_ratio"] == pytest.approx(0.6)
    assert lighting["beam"]["profile"] == "reflector"


# --- marine snow ----------------------------------------------------------------------------

def test_marine_snow_is_small_bright_particles():
    params = replace(PRESETS["default"], noise=False, marine_snow=20000.0)
    clear = replace(params, marine_snow=0.0)
    size = (170, 128)
    scene = build_scene(params, 4, size, 0)
    snowy = Renderer(params, scene.terrain, scene.camera, scene.caster)
    plain = Renderer(clear, scene.terrain, scene.camera, scene.caster)
    expected_count = 20000.0 * size[0] * size[1] / (1360 * 1024)
    areas, counts = [], []
    for view in scene.views:
        a = snowy.render(view, np.random.default_rng(0), 5)
        b = plain.render(view, np.random.default_rng(0), 5)
        assert a.snow is not None and b.snow is None
        counts.append(a.n_snow)
        untouched = a.snow == 0
        np.testing.assert_array_equal(a.expected[untouched], b.expected[untouched])
        covered = a.snow > 0.2
        assert covered.any()
        lum_a, lum_b = a.expected @ LUMA, b.expected @ LUMA
        assert np.median(lum_a[covered] / lum_b[covered]) > 1.2  # brighter than the seafloor
        assert (lum_a[covered] >= lum_b[covered] * 0.95).mean() > 0.9
        n, labels, stats, _ = cv2.connectedComponentsWithStats(
            (a.snow > 0.02).astype(np.uint8), connectivity=8)
        areas.extend(stats[1:, cv2.CC_STAT_AREA])
        assert a.snow.mean() < 0.05  # particles, not a veil
    assert np.median(areas) <= 12  # a few pixels across
    assert abs(np.mean(counts) - expected_count) < 4 * np.sqrt(expected_count / len(counts))


def test_field_snow_masks_are_written(field):
    particles = _json(field, "lighting.json")["marine_snow"]["particles"]
    expected = 300.0 * FIELD_SIZE[0] * FIELD_SIZE[1] / (1360 * 1024)
    assert np.mean(list(particles.values())) == pytest.approx(expected, abs=2.5)
    masks = sorted((field.truth / "snow").glob("*.png"))
    assert len(masks) == N_FIELD
    total = sum(int((cv2.imread(str(m), cv2.IMREAD_UNCHANGED) > 0).sum()) for m in masks)
    assert total > 0


# --- imperfect SfM --------------------------------------------------------------------------

def test_sfm_poses_are_off_by_the_configured_amount(field):
    survey = {view.name: view for view in read_model(field.survey / "sfm")}
    truth = {view.name: view for view in read_model(field.truth / "sfm")}
    assert sorted(survey) == sorted(truth) and len(truth) == N_FIELD
    meta = _json(field, "params.json")["images"]
    angles, moves = [], []
    for image in meta:
        name = f"{image['stem']}.png"
        s, t = survey[name], truth[name]
        np.testing.assert_allclose(t.centre, image["centre"], atol=1e-9)
        error = Rotation.from_matrix(s.rotation @ t.rotation.T).magnitude()
        angles.append(np.degrees(error))
        moves.append(np.linalg.norm(s.centre - t.centre))
        assert angles[-1] == pytest.approx(image["sfm_rotation_error_deg"], abs=1e-6)
        np.testing.assert_allclose(s.centre - t.centre, image["sfm_centre_error_m"], atol=1e-7)
    assert np.sqrt(np.mean(np.square(angles))) == pytest.approx(0.1, rel=0.35)
    assert np.sqrt(np.mean(np.square(moves))) == pytest.approx(0.005, rel=0.35)


def test_survey_ranges_come_from_the_imperfect_mesh_and_poses(field):
    vertices, faces = read_mesh(field.survey / "mesh.ply")
    true_vertices, _ = read_mesh(field.truth / "mesh.ply")
    assert len(vertices) < 0.3 * len(true_vertices)  # decimated x2: a quarter of the vertices
    caster = RayCaster(vertices, faces)
    views = read_model(field.survey / "sfm")
    diffs = []
    for view in views:
        stored = read_range(field.survey / "ranges" / f"{view.stem}.tif")
        if view is views[0] or view is views[-1]:
            cast, _ = cast_view(view, caster)
            np.testing.assert_allclose(cast, stored, rtol=0, atol=1e-4)
        true = read_range(field.truth / "ranges" / f"{view.stem}.tif")
        diff = (stored - true)[np.isfinite(stored) & np.isfinite(true)]
        diffs.append(diff)
    diffs = np.abs(np.concatenate(diffs))
    assert np.median(diffs) > 0.001  # not the truth ...
    assert np.median(diffs) < 0.015  # ... but close: smoothed over 3 cm, 5 mm pose error
    assert np.percentile(diffs, 99) < 0.15  # larger only at depth edges


def test_field_images_are_well_exposed(field):
    top = 4095 * read_units_per_dn(12)
    images = [read_image(p) for p in sorted((field.survey / "images").glob("*.png"))]
    saturated = np.mean([np.mean(image >= top - 1e-6) for image in images])
    assert saturated < 0.01
    assert 0.1 < np.median([np.median(image.max(axis=2)) for image in images]) < 0.6


# --- arguments and the CLI --------------------------------------------------------------------

@pytest.mark.parametrize(("change", "name"), [
    ({"strobe_beam": "spot"}, "strobe_beam"),
    ({"strobe_power": (0.0, 0.0)}, "strobe_power"),
    ({"strobe_power": (1.0,)}, "strobe_power"),
    ({"strobe_tint": (1.0, -0.1, 1.0)}, "strobe_tint"),
    ({"strobe_shift": (0.0,) * 5}, "strobe_shift"),
    ({"strobe_shift": (0.0,) * 5 + (float("nan"),)}, "strobe_shift"),
    ({"strobe_edge_width_deg": 0.0}, "strobe_edge_width_deg"),
    ({"ambient": (0.1, 0.2)}, "ambient"),
    ({"ambient_variation": 1.0}, "ambient_variation"),
    ({"auto_exposure_target": -0.1}, "auto_exposure_target"),
    ({"marine_snow": -1.0}, "marine_snow"),
    ({"snow_radius_mm": (2.0, 1.0)}, "snow_radius_mm"),
    ({"pose_error_deg": -0.1}, "pose_error_deg"),
    ({"mesh_noise": float("nan")}, "mesh_noise"),
    ({"mesh_decimation": 0}, "mesh_decimation"),
    ({"mesh_decimation": 1.5}, "mesh_decimation"),
    ({"mesh_noise_wavelength": 0.0}, "mesh_noise_wavelength"),
    ({"model": "eq7", "ambient": (0.0, 0.1, 0.1)}, "ambient"),
    ({"model": "eq7", "marine_snow": 10.0}, "marine_snow"),
])
def test_bad_field_parameters_name_themselves(change, name):
    with pytest.raises(ValueError, match=name):
        SimulationParams(**change)


def test_cli_simulates_the_field_preset(tmp_path):
    from seacolour.cli import app

    out = tmp_path / "s"
    result = CliRunner().invoke(app, ["-q", "simulate", str(out), "--preset", "field",
                                      "--n-images", "3", "--size", "48x36"])
    assert result.exit_code == 0, result.output
    meta = json.loads((tmp_path / "s-truth" / "params.json").read_text())
    assert meta["preset"] == "field"
    assert SimulationParams.from_dict(meta["params"]) == PRESETS["field"]
    assert len(json.loads((tmp_path / "s-truth" / "exposure.json").read_text())) == 3
