"""The survey simulator: the folder contract, the physics, Eq. 7, reproducibility, arguments."""

from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
import tifffile

from seacolour.geometry import RayCaster, cast_view
from seacolour.sfm import read_mesh, read_model
from seacolour.simulate import PRESETS, SimulationParams, simulate_survey, truth_dir
from seacolour.simulate.render import (
    Renderer,
    read_units_per_dn,
    sensor_counts,
    strobe_irradiance,
)
from seacolour.simulate.trajectory import camera_for_size, commanded_altitude, plan_survey
from seacolour.simulate.writer import build_scene
from seacolour.survey import discover_survey, load_item, read_image, read_range

N_IMAGES = 24
SIZE = (160, 120)
TINY = {"n_images": 4, "size": (48, 36)}


def _meta(result) -> dict:
    return json.loads((result.truth / "params.json").read_text())


def _stems(result) -> list[str]:
    return [f"img_{k:04d}" for k in range(result.n_images)]


def _truth(result, stem: str) -> tuple[np.ndarray, np.ndarray]:
    albedo = tifffile.imread(result.truth / "albedo" / f"{stem}.tif")
    return albedo, read_range(result.truth / "ranges" / f"{stem}.tif")


# --- the survey folder contract -----------------------------------------------------------

def test_survey_passes_the_contract(sim_survey):
    survey = discover_survey(sim_survey.survey)
    assert [item.stem for item in survey.items] == _stems(sim_survey)
    assert not survey.without_range and not survey.orphan_ranges and not survey.ignored
    assert survey.sfm == sim_survey.survey / "sfm"
    assert survey.mesh == sim_survey.survey / "mesh.ply"
    assert sim_survey.truth == truth_dir(sim_survey.survey)
    assert sim_survey.truth.name == "survey-truth"
    for item in survey.items[:6]:
        image, ranges = load_item(item)
        assert image.shape == (SIZE[1], SIZE[0], 3) and image.dtype == np.float32
        assert 0.0 <= image.min() and image.max() <= 1.0
        assert np.isfinite(ranges).mean() > 0.99
        albedo, true_ranges = _truth(sim_survey, item.stem)
        np.testing.assert_array_equal(ranges, true_ranges)
        assert albedo.shape == image.shape and albedo.dtype == np.float32


def test_png_holds_msb_aligned_12_bit_counts(sim_survey):
    for stem in _stems(sim_survey)[:6]:
        path = sim_survey.survey / "images" / f"{stem}.png"
        words = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)[..., ::-1]
        assert words.dtype == np.uint16
        assert (words % 16 == 0).all() and words.max() <= 4095 * 16
        counts = words // 16
        image = read_image(path)  # the default 16-bit normalisation
        np.testing.assert_array_equal(np.rint(image / read_units_per_dn(12)), counts)
        assert np.unique(counts).size > 200  # real 12-bit data, not 8-bit in disguise


def test_params_json_records_the_simulation(sim_survey):
    meta = _meta(sim_survey)
    assert SimulationParams.from_dict(meta["params"]) == sim_survey.params == PRESETS["default"]
    assert meta["seed"] == 0 and meta["n_images"] == N_IMAGES and meta["size"] == list(SIZE)
    assert meta["attenuation"] == list(sim_survey.params.attenuation)
    assert meta["camera"]["model"] == "PINHOLE"
    assert len(meta["strobes"]["positions"]) == 2
    assert [image["stem"] for image in meta["images"]] == _stems(sim_survey)
    assert "eq7" not in meta


# --- geometry: camera, survey design, sparse model, mesh ------------------------------------

def test_camera_keeps_the_auv_field_of_view(sim_survey):
    camera = read_model(sim_survey.survey / "sfm")[0].camera
    assert camera.model == "PINHOLE" and (camera.width, camera.height) == SIZE
    fx, fy, cx, cy = camera.params
    assert fx == fy == pytest.approx(1500 * SIZE[0] / 1360)
    assert (cx, cy) == (SIZE[0] / 2, SIZE[1] / 2)
    fov = np.degrees(2 * np.arctan(cx / fx))
    assert fov == pytest.approx(np.degrees(2 * np.arctan(680 / 1500)))
    assert camera_for_size(PRESETS["default"], (1360, 1024)).params == (1500, 1500, 680, 512)


def test_lawnmower_transects_look_down_with_jitter(sim_survey):
    views = read_model(sim_survey.survey / "sfm")
    meta = _meta(sim_survey)
    lines = np.array([image["line"] for image in meta["images"]])
    assert lines.max() >= 2
    centres = np.array([view.centre for view in views])
    for line in range(lines.max() + 1):
        dx = np.diff(centres[lines == line, 0])
        assert (np.sign(dx) == (1 if line % 2 == 0 else -1)).all()  # alternating heading
    axes = np.array([view.rotation[2] for view in views])  # optical axes in the world frame
    off_nadir = np.degrees(np.arccos(-axes[:, 2]))
    assert off_nadir.max() < 6.0 and off_nadir.std() > 0.3  # a few degrees of jitter
    altitudes = np.array([image["altitude"] for image in meta["images"]])
    assert 1.2 < altitudes.min() and altitudes.max() < 3.8


def test_commanded_altitude_spans_the_survey_range():
    params = PRESETS["default"]
    camera = camera_for_size(params, (340, 256))
    rng = np.random.default_rng(1)
    plan = plan_survey(params, camera, 200, rng)
    assert len(plan.xy) == 200 and plan.n_lines >= 6
    altitude = commanded_altitude(params, plan, rng)
    assert altitude.min() >= params.altitude - params.altitude_variation - 1e-9
    assert altitude.max() <= params.altitude + params.altitude_variation + 1e-9
    assert np.ptp(altitude) > 1.0


def test_most_surface_points_are_seen_by_three_images(sim_survey):
    rec = pycolmap.Reconstruction(str(sim_survey.survey / "sfm"))
    lengths = np.array([point.track.length() for point in rec.points3D.values()])
    assert len(lengths) > 10 * N_IMAGES
    assert lengths.min() >= 2
    assert np.mean(lengths >= 3) > 0.7


def test_sparse_points_project_onto_the_range_maps(sim_survey):
    sfm = sim_survey.survey / "sfm"
    views = {view.name: view for view in read_model(sfm)}
    rec = pycolmap.Reconstruction(str(sfm))
    ranges = {name: read_range(sim_survey.survey / "ranges" / f"{Path(name).stem}.tif")
              for name in views}
    checked = 0
    for point in rec.points3D.values():
        for element in point.track.elements:
            image = rec.image(element.image_id)
            view = views[image.name]
            uv, dist = view.project(np.asarray(point.xyz)[None])
            stored = np.asarray(image.points2D[element.point2D_idx].xy)
            np.testing.assert_allclose(uv[0], stored, atol=1e-6)
            j, i = np.floor(uv[0]).astype(int)
            assert abs(dist[0] - ranges[image.name][i, j]) < 0.01 * dist[0]
            checked += 1
    assert checked > 50 * N_IMAGES


def test_mesh_ray_casting_reproduces_the_ranges(sim_survey):
    caster = RayCaster(*read_mesh(sim_survey.survey / "mesh.ply"))
    for view in read_model(sim_survey.survey / "sfm")[::5]:
        cast, _ = cast_view(view, caster)
        stored = read_range(sim_survey.survey / "ranges" / f"{view.stem}.tif")
        np.testing.assert_array_equal(np.isnan(cast), np.isnan(stored))
        np.testing.assert_allclose(cast, stored, rtol=0, atol=1e-4)


# --- physics -------------------------------------------------------------------------------

def _pixels(result, stems):
    """Raw values, albedo and range of well-exposed, textured pixels of some images."""
    raw, albedo, dist = [], [], []
    for stem in stems:
        image = read_image(result.survey / "images" / f"{stem}.png").reshape(-1, 3)
        alb, rng = _truth(result, stem)
        raw.append(image)
        albedo.append(alb.reshape(-1, 3))
        dist.append(rng.ravel())
    raw, albedo, dist = np.concatenate(raw), np.concatenate(albedo), np.concatenate(dist)
    return raw, albedo, dist


def test_red_falls_faster_with_range_than_blue(sim_survey):
    raw, albedo, dist = _pixels(sim_survey, _stems(sim_survey))
    ok = np.isfinite(dist) & (albedo.min(axis=1) > 0.1) & (raw.max(axis=1) < 0.99)

    def slopes(values):
        good = ok & (values.min(axis=1) > 0.002)
        assert good.sum() > 100_000
        return [np.polyfit(dist[good], np.log(values[good, c] / albedo[good, c]), 1)[0]
                for c in range(3)]

    red, green, blue = slopes(raw)
    assert red < green < blue < 0
    assert red - blue < -0.35
    # Without the (known) backscatter, both light paths (strobe to surface, surface to
    # camera) attenuate: the slopes then differ by about 2 (b_red - b_blue) per metre.
    params = sim_survey.params
    scatter = np.asarray(params.backscatter) * (1 - np.exp(-params.backscatter_rate
                                                           * dist))[:, None]
    red, _, blue = slopes(raw - scatter)
    b = np.asarray(params.attenuation)
    assert red - blue == pytest.approx(-2 * (b[0] - b[2]), rel=0.1)


def test_albedo_is_grey_on_average_and_textured(sim_survey):
    means = np.asarray(_meta(sim_survey)["terrain"]["albedo_mean"])
    np.testing.assert_allclose(means, sim_survey.params.albedo_mean, atol=2e-3)
    albedo = np.concatenate([_truth(sim_survey, stem)[0].reshape(-1, 3)
                             for stem in _stems(sim_survey)])
    seen = albedo[albedo.max(axis=1) > 0].mean(axis=0)
    assert np.ptp(seen) < 0.1 * seen.mean()  # the imaged part is roughly grey too
    albedo0 = _truth(sim_survey, "img_0000")[0][..., 1]
    detail = albedo0 - cv2.GaussianBlur(albedo0, (0, 0), 2.0)
    assert detail.std() > 0.01  # fine texture for feature matching
    # several materials: the hue varies across the seafloor, not just the brightness
    chroma = np.ptp(albedo, axis=1) / np.maximum(albedo.mean(axis=1), 1e-6)
    assert np.mean(chroma > 0.5) > 0.02


def test_exposure_is_mid_range_with_few_saturated_pixels(sim_survey):
    raw, _, _ = _pixels(sim_survey, _stems(sim_survey)[::3])
    top = 4095 * read_units_per_dn(12)
    assert np.mean(raw >= top - 1e-6) < 0.01
    assert 0.1 < np.median(raw.max(axis=1)) < 0.6


def test_shading_kernel_matches_the_formula():
    params = replace(PRESETS["default"], shadows=False, noise=False)
    scene = build_scene(params, 4, (40, 30), 7)
    renderer = Renderer(params, scene.terrain, scene.camera, scene.caster)
    view = scene.views[1]
    frame = renderer.render(view, np.random.default_rng(0))
    hit = frame.faces.ravel() >= 0
    assert hit.all()
    d = frame.ranges.ravel().astype(np.float64)
    rays = view.world_rays().reshape(-1, 3)
    points = view.centre + d[:, None] * rays
    normals = scene.terrain.face_normals[frame.faces.ravel()]
    positions, axes = renderer.strobes_cam, renderer.axes_cam
    strobes = positions @ view.rotation + view.centre
    light = strobe_irradiance(points, normals, strobes, axes @ view.rotation, params)
    b = np.asarray(params.attenuation)
    cos4 = view.camera.pixel_rays().reshape(-1, 3)[:, 2] ** 4
    albedo = frame.albedo.reshape(-1, 3)
    expected = (renderer.gain * albedo * light * np.exp(-np.outer(d, b)) * cos4[:, None]
                + np.asarray(params.backscatter) * (1 - np.exp(-0.8 * d))[:, None])
    np.testing.assert_allclose(frame.expected.reshape(-1, 3), expected, rtol=1e-4)
    np.testing.assert_allclose(albedo, scene.terrain.albedo_at(points[:, 0], points[:, 1]),
                               atol=1e-6)


def test_strobe_shadows_only_darken():
    params = replace(PRESETS["default"], noise=False)
    scene = build_scene(params, 8, (80, 60), 0)
    lit = Renderer(replace(params, shadows=False), scene.terrain, scene.camera, scene.caster)
    shaded = Renderer(params, scene.terrain, scene.camera, scene.caster)
    darker = 0
    for view in scene.views:
        a = lit.render(view, np.random.default_rng(0)).expected
        b = shaded.render(view, np.random.default_rng(0)).expected
        assert (b <= a + 1e-6).all()
        darker += int((b < 0.9 * a).any(axis=2).sum())
    assert darker > 0


@pytest.mark.parametrize("level", [0.002, 0.2])  # exact Poisson branch and normal branch
def test_sensor_noise_is_poisson_gaussian(level):
    params = PRESETS["default"]
    counts = sensor_counts(np.full((200_000, 3), level), params, np.random.default_rng(5))
    dn = level / read_units_per_dn(12)
    variance = dn * 4095 / params.full_well + params.read_noise_dn ** 2 + 1 / 12
    assert counts.mean() == pytest.approx(dn, rel=0.01)
    assert counts.astype(float).var() == pytest.approx(variance, rel=0.03)
    saturated = sensor_counts(np.full((10, 3), 2.0), params, np.random.default_rng(5))
    assert (saturated == 4095).all()


# --- Eq. 7 ---------------------------------------------------------------------------------

def test_eq7_preset_follows_eq7(sim_survey_eq7, sim_survey):
    result = sim_survey_eq7
    meta = _meta(result)
    params = result.params
    assert params.model == "eq7" and meta["eq7"]["a_map"] == "a.tif"
    a = tifffile.imread(result.truth / meta["eq7"]["a_map"])
    b = np.asarray(meta["eq7"]["b"])
    c = np.asarray(meta["eq7"]["c"])
    assert a.shape == (SIZE[1], SIZE[0], 3)
    unit = meta["units"]["read_units_per_count"]
    top = meta["units"]["full_scale_count"]
    z_scores = []
    for stem in _stems(result):
        image = read_image(result.survey / "images" / f"{stem}.png")
        albedo, dist = _truth(result, stem)
        predicted = a * albedo * np.exp(-b * dist[..., None]) + c
        variance = (predicted * unit * top / params.full_well
                    + (params.read_noise_dn ** 2 + 1 / 12) * unit ** 2)
        ok = np.isfinite(dist)[..., None] & (image < top * unit)
        z_scores.append(((image - predicted) / np.sqrt(variance))[ok])
        # the same scene and poses as the physical survey of the same seed
        np.testing.assert_array_equal(dist, _truth(sim_survey, stem)[1])
    z = np.concatenate(z_scores)
    assert abs(z.mean()) < 0.03
    assert z.std() == pytest.approx(1.0, abs=0.05)


def test_eq7_lighting_pattern_is_smooth_and_vignetted(sim_survey_eq7):
    a = tifffile.imread(sim_survey_eq7.truth / "a.tif")
    assert (a > 0).all()
    centre = a[SIZE[1] // 2, SIZE[0] // 2]
    assert (a[0, 0] < 0.8 * centre).all()  # vignetting in the corners
    assert np.abs(np.diff(a, axis=1)).max() < 0.05 * a.max()  # smooth
    assert not np.allclose(a[..., 0] / a[..., 0].max(), a[..., 2] / a[..., 2].max())


def test_physical_preset_is_not_eq7(sim_survey):
    """Guard for the eq7 test: the physical images break Eq. 7 with a constant a and c."""
    raw, albedo, dist = _pixels(sim_survey, _stems(sim_survey)[:6])
    ok = np.isfinite(dist) & (albedo.min(axis=1) > 0.1)
    b = np.asarray(sim_survey.params.attenuation)
    ratio = raw[ok] / (albedo[ok] * np.exp(-b * dist[ok, None]))
    assert (ratio.std(axis=0) / ratio.mean(axis=0) > 0.2).all()


# --- reproducibility, outputs and arguments -------------------------------------------------

def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


@pytest.mark.slow
def test_reproducible_by_seed(tmp_path):
    first = simulate_survey(tmp_path / "a", seed=3, **TINY)
    again = simulate_survey(tmp_path / "b", seed=3, **TINY)
    other = simulate_survey(tmp_path / "c", seed=4, **TINY)
    for root in ("survey", "truth"):
        files = _files(getattr(first, root))
        assert files and files == _files(getattr(again, root))
    pngs = [f"images/img_{k:04d}.png" for k in range(4)]
    one, two = _files(first.survey), _files(other.survey)
    assert all(one[name] != two[name] for name in pngs)


def test_progress_and_no_ranges(tmp_path):
    calls = []
    result = simulate_survey(tmp_path / "s", write_ranges=False,
                             progress=lambda done, total: calls.append((done, total)), **TINY)
    assert calls == [(k, 4) for k in range(1, 5)]
    assert not (result.survey / "ranges").exists()
    assert len(discover_survey(result.survey).without_range) == 4
    assert len(list((result.truth / "ranges").glob("*.tif"))) == 4


def test_refuses_a_non_empty_folder_unless_overwrite(tmp_path):
    out = tmp_path / "s"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="out"):
        simulate_survey(out, **TINY)
    simulate_survey(out, overwrite=True, **TINY)
    result = simulate_survey(out, overwrite=True, n_images=3, size=(48, 36))
    assert len(discover_survey(result.survey).items) == 3  # no stale images of the 4-image run
    assert len(list((result.truth / "albedo").glob("*.tif"))) == 3
    assert (out / "notes.txt").read_text() == "mine"  # only our own outputs are replaced


def test_refuses_a_file_as_out(tmp_path):
    out = tmp_path / "file"
    out.write_text("x")
    with pytest.raises(ValueError, match="out"):
        simulate_survey(out, **TINY)


@pytest.mark.parametrize(("kwargs", "name"), [
    ({"n_images": 1}, "n_images"),
    ({"n_images": 2.5}, "n_images"),
    ({"n_images": True}, "n_images"),
    ({"size": (0, 120)}, "size"),
    ({"size": (160, 0)}, "size"),
    ({"size": (160,)}, "size"),
    ({"size": "160x120"}, "size"),
    ({"preset": "nope"}, "preset"),
    ({"seed": -1}, "seed"),
    ({"progress": 3}, "progress"),
])
def test_bad_arguments_name_themselves(tmp_path, kwargs, name):
    args = {"n_images": 4, "size": (48, 36), **kwargs}
    with pytest.raises(ValueError, match=name):
        simulate_survey(tmp_path / "s", **args)
    assert not (tmp_path / "s").exists()  # nothing written for a bad call


@pytest.mark.parametrize(("change", "name"), [
    ({"model": "ray-tracing"}, "model"),
    ({"attenuation": (0.4, 0.1)}, "attenuation"),
    ({"full_well": 0.0}, "full_well"),
    ({"forward_overlap": 1.0}, "forward_overlap"),
    ({"bit_depth": 20}, "bit_depth"),
    ({"altitude_variation": 3.0}, "altitude_variation"),
])
def test_bad_parameters_name_themselves(change, name):
    with pytest.raises(ValueError, match=name):
        SimulationParams(**change)


def test_params_round_trip_through_json():
    for params in PRESETS.values():
        data = json.loads(json.dumps(asdict(params)))
        assert SimulationParams.from_dict(data) == params
    with pytest.raises(ValueError, match="colour_temperature"):
        SimulationParams.from_dict({"colour_temperature": 5600})


def test_custom_params_are_accepted(tmp_path):
    params = replace(PRESETS["default"], attenuation=(0.6, 0.2, 0.1), noise=False)
    result = simulate_survey(tmp_path / "s", preset=params, **TINY)
    meta = _meta(result)
    assert meta["preset"] == "custom" and meta["attenuation"] == [0.6, 0.2, 0.1]


def test_biased_preset_puts_red_crusts_on_boulder_tops(tmp_path):
    from seacolour.survey import read_range

    out = simulate_survey(tmp_path / "b", preset="biased", n_images=6, size=(96, 72), seed=3)
    near, far = [], []
    for path in sorted((out.truth / "albedo").glob("*.tif")):
        albedo = tifffile.imread(path).astype(np.float64)
        ranges = read_range(out.truth / "ranges" / f"{path.stem}.tif")
        cut = np.nanpercentile(ranges, [20, 80])
        near.append(albedo[ranges < cut[0]])
        far.append(albedo[ranges > cut[1]])
    near, far = np.concatenate(near), np.concatenate(far)
    redness = lambda a: (a[:, 0] / a[:, 1:].mean(axis=1)).mean()  # noqa: E731
    # Closer surfaces (boulder tops) are redder: grey on average, but not at every range.
    assert redness(near) > 1.15 * redness(far)
