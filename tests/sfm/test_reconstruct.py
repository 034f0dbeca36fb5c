"""Structure from motion with pycolmap: stages, metric scale, failures."""

import shutil

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from seacolour.ranges import compute_ranges
from seacolour.sfm import read_model
from seacolour.sfm.reconstruct import (
    BaselineScale,
    NavScale,
    _baseline_scale,
    _nav_alignment,
    parse_scale_from,
    read_nav,
    run_sfm,
    similarity_transform,
    stereo_pairs,
)
from seacolour.simulate import simulate_survey
from seacolour.survey import SurveyError, discover_survey, load_item, read_range, write_image

# --- pure parts ----------------------------------------------------------------------------


def test_parse_scale_from(tmp_path):
    assert parse_scale_from("baseline=0.12") == BaselineScale(0.12)
    assert parse_scale_from("baseline=0.3:a.png, b.png") == BaselineScale(0.3, (("a.png",
                                                                                  "b.png"),))
    assert parse_scale_from(f"nav={tmp_path / 'n.csv'}") == NavScale(tmp_path / "n.csv")
    for bad, message in (("baseline", "must be baseline=METRES"),
                         ("baseline=-1", "must be positive"),
                         ("baseline=x", "distance in metres"),
                         ("baseline=1:a", "IMAGE_A,IMAGE_B"), ("gps=f", "must be baseline")):
        with pytest.raises(ValueError, match=message):
            parse_scale_from(bad)


def test_read_nav(tmp_path):
    path = tmp_path / "nav.csv"
    path.write_text("name,x,y,z\n# a comment\nimg_0001.png,1,2,3\nimg_0002,4.5,5,6,extra\n")
    nav = read_nav(path)
    assert sorted(nav) == ["img_0001", "img_0002"]
    np.testing.assert_array_equal(nav["img_0002"], [4.5, 5, 6])
    path.write_text("img_0001.png,1,2,3\nimg_0002.png,1,2\n")
    with pytest.raises(SurveyError, match=r"nav\.csv: line 2: expected name,x,y,z"):
        read_nav(path)
    path.write_text("a.png,1,2,3\na.jpg,1,2,3\n")
    with pytest.raises(SurveyError, match="line 2: duplicate image 'a.jpg'"):
        read_nav(path)
    path.write_text("name,x,y,z\n")
    with pytest.raises(SurveyError, match="no camera positions"):
        read_nav(path)


def test_similarity_transform_recovers_a_known_one():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(20, 3))
    rot = Rotation.from_euler("xyz", [10, -70, 200], degrees=True).as_matrix()
    dst = 2.5 * src @ rot.T + [1.0, -2.0, 3.0]
    s, r, t = similarity_transform(src, dst)
    assert s == pytest.approx(2.5)
    np.testing.assert_allclose(r, rot, atol=1e-12)
    np.testing.assert_allclose(t, [1.0, -2.0, 3.0], atol=1e-12)
    with pytest.raises(ValueError, match="collinear"):
        similarity_transform(np.outer(np.arange(5.0), [1, 1, 0]), src[:5])


def test_stereo_pairs_by_name():
    names = ["PR_1_LC16.png", "PR_1_RM16.png", "dive_L_0001.png", "dive_R_0001.png",
             "left0002.png", "right0002.png", "Lonely_0003.png", "RM_only.png"]
    assert stereo_pairs(names) == [("PR_1_LC16.png", "PR_1_RM16.png"),
                                   ("dive_L_0001.png", "dive_R_0001.png"),
                                   ("left0002.png", "right0002.png")]
    assert stereo_pairs(["a_left_1.png", "a_right_1.png"]) == [("a_left_1.png",
                                                                "a_right_1.png")]


def _scaled_reconstruction(sim_survey, scale):
    import pycolmap

    rec = pycolmap.Reconstruction(str(sim_survey.survey / "sfm"))
    rot = pycolmap.Rotation3d(Rotation.from_euler("z", 40, degrees=True).as_matrix())
    rec.transform(pycolmap.Sim3d(scale, rot, np.array([1.0, 2.0, 3.0])))
    return rec


def test_baseline_scale(sim_survey):
    views = {v.name: v for v in read_model(sim_survey.survey / "sfm")}
    a, b = views["img_0003.png"], views["img_0009.png"]
    metres = float(np.linalg.norm(a.centre - b.centre))
    rec = _scaled_reconstruction(sim_survey, 0.25)
    assert _baseline_scale(rec, BaselineScale(metres, (("img_0003", "img_0009.png"),))
                           ) == pytest.approx(4.0)
    with pytest.raises(ValueError, match="no stereo pairs"):
        _baseline_scale(rec, BaselineScale(0.3))
    with pytest.raises(ValueError, match="'nope' is not registered"):
        _baseline_scale(rec, BaselineScale(0.3, (("img_0003", "nope"),)))


def test_nav_alignment_and_a_left_handed_frame(sim_survey, tmp_path):
    views = read_model(sim_survey.survey / "sfm")
    nav = {v.stem: v.centre for v in views}
    rec = _scaled_reconstruction(sim_survey, 0.25)
    s, r, t, rms = _nav_alignment(rec, nav, tmp_path / "nav.csv")
    assert s == pytest.approx(4.0) and rms < 1e-9
    mirrored = {k: c * [1.0, 1.0, -1.0] for k, c in nav.items()}  # east, north, depth
    with pytest.raises(SurveyError, match="left-handed"):
        _nav_alignment(rec, mirrored, tmp_path / "nav.csv")
    with pytest.raises(SurveyError, match="positions for 2 registered images"):
        _nav_alignment(rec, dict(list(nav.items())[:2]), tmp_path / "nav.csv")


# --- argument checks (before any work) ----------------------------------------------------


def test_bad_arguments_fail_before_running(sim_survey, tmp_path):
    root = sim_survey.survey
    with pytest.raises(ValueError, match="matcher must be one of"):
        run_sfm(root, matcher="vocab")
    with pytest.raises(ValueError, match="matcher 'spatial' needs camera positions"):
        run_sfm(root, matcher="spatial")
    with pytest.raises(ValueError, match=r"sfm/cameras\.txt exists; pass overwrite=True"):
        run_sfm(root)
    copy = tmp_path / "s"
    shutil.copytree(root / "images", copy / "images")
    with pytest.raises(ValueError, match="unsupported camera model 'FANCY'"):
        run_sfm(copy, camera_model="FANCY")
    with pytest.raises(ValueError, match="no stereo pairs among the images"):
        run_sfm(copy, scale_from="baseline=0.3")
    with pytest.raises(ValueError, match="image 'left.png' is not in the survey"):
        run_sfm(copy, scale_from="baseline=0.3:img_0000.png,left.png")
    with pytest.raises(ValueError, match="PINHOLE takes 4 parameters, got 3"):
        run_sfm(copy, camera_model="PINHOLE", intrinsics=(100.0, 80.0, 60.0))
    with pytest.raises(ValueError, match="intrinsics are for 10x10 images"):
        from seacolour.sfm import Camera

        run_sfm(copy, intrinsics=Camera("PINHOLE", 10, 10, (10.0, 10.0, 5.0, 5.0)))


def test_too_few_registered_images_are_named(tmp_path):
    rng = np.random.default_rng(0)
    for k in range(4):  # unrelated noise images: nothing matches geometrically
        write_image(tmp_path / "images" / f"noise_{k}.png",
                    rng.uniform(size=(64, 80, 3)).astype(np.float32))
    with pytest.raises(SurveyError, match=r"images: only 0 of 4 images registered .*"
                                          r"not registered: noise_0\.png, noise_1\.png"):
        run_sfm(tmp_path, max_features=256, mesh=None)
    assert not (tmp_path / "sfm").exists()


# --- end to end on the simulator -----------------------------------------------------------


@pytest.fixture(scope="module")
def textured(tmp_path_factory):
    """24 images at 340x256: enough texture for SIFT (160x120 is not)."""
    return simulate_survey(tmp_path_factory.mktemp("sfm") / "survey", n_images=24,
                           size=(340, 256), seed=0)


@pytest.mark.slow
def test_sfm_end_to_end_with_navigation_scale(textured, tmp_path):
    truth_views = read_model(textured.survey / "sfm")
    root = tmp_path / "survey"
    shutil.copytree(textured.survey / "images", root / "images")
    nav = tmp_path / "nav.csv"
    nav.write_text("name,x,y,z\n" + "".join(
        f"{v.name},{v.centre[0]},{v.centre[1]},{v.centre[2]}\n" for v in truth_views))
    stages = []
    result = run_sfm(root, intrinsics=truth_views[0].camera, scale_from=f"nav={nav}",
                     first_octave=0, max_features=2048, overlap=6,
                     progress=lambda stage, done, total: stages.append(stage))
    assert len(result.registered) >= 0.9 * textured.n_images
    assert result.unregistered == [n for n in (v.name for v in truth_views)
                                   if n not in result.registered]
    assert {"features", "matching", "mapping", "write"} <= set(stages)
    assert result.units_metric and result.alignment_rms < 0.02
    assert result.camera == truth_views[0].camera  # fixed
    assert result.mesh == root / "mesh.ply" and result.mesh.is_file()
    assert (root / "sfm" / "seacolour.json").is_file()
    with pytest.raises(ValueError, match="exists; pass overwrite=True"):
        run_sfm(root)
    # aligned to the true poses, the SfM ranges agree with the true ones
    ranges = compute_ranges(root)
    assert ranges.units_metric
    errors = []
    for path in ranges.written:
        r, t = read_range(path), read_range(textured.truth / "ranges" / path.name)
        ok = np.isfinite(r) & np.isfinite(t)
        errors.append(np.abs(r[ok] - t[ok]) / t[ok])
    assert np.median(np.concatenate(errors)) < 0.03
    assert np.mean(list(ranges.coverage.values())) > 0.5
    # and the correction run on those ranges is as consistent as on the true ones
    correct = pytest.importorskip("seacolour.correct")
    evaluate = pytest.importorskip("seacolour.evaluate")
    stats_mod = pytest.importorskip("seacolour.stats")
    index = {}
    for name, survey in (("sfm", root), ("truth", textured.survey)):
        items = discover_survey(survey).items
        loaded = [load_item(item) for item in items]
        stats = stats_mod.SurveyStats.empty(*loaded[0][0].shape[:2], stats_mod.range_bin_edges(
            [r for _, r in loaded if r is not None], bins=32), grid=8)
        for image, r in loaded:
            stats_mod.accumulate(stats, image, r)
        params = correct.correction_params(stats, "attenuation")
        out = tmp_path / f"corrected_{name}"
        for item, (image, r) in zip(items, loaded, strict=True):
            write_image(out / f"{item.stem}.png", correct.correct_image(image, r, params))
        metrics = evaluate.evaluate_survey(textured.survey, out, n_points=5000)
        index[name] = metrics["inconsistency_index"]["mean"]
    assert abs(index["sfm"] / index["truth"] - 1) < 0.2


# --- registration that holds: auto matcher, retry of unregistered images ------------------


def test_unregistered_reasons():
    from seacolour.sfm.reconstruct import unregistered_reasons

    names = ["a", "b", "c", "d", "e", "f", "g", "h"]
    inliers = {}
    for x, y, n in (("a", "b", 300), ("c", "a", 40), ("d", "b", 5), ("e", "g", 50),
                    ("g", "h", 200)):
        inliers[x, y] = inliers[y, x] = n
    reasons = unregistered_reasons(names, ["a", "b"], inliers, [["g", "h"]])
    assert reasons == {
        "c": "pose not found (40 inlier matches with a registered image)",
        "d": "too few inlier matches with registered images (5)",
        "e": "verified matches only with unregistered images (at most 50 inliers)",
        "f": "no verified matches",
        "g": "in a separate sub-model of 2 images",
        "h": "in a separate sub-model of 2 images"}


def test_retry_pairs_cover_every_other_image_within_the_budget():
    from seacolour.sfm.reconstruct import _retry_pairs

    names = [f"i{k}" for k in range(10)]
    pairs = _retry_pairs(["i3", "i7"], names, skip={("i2", "i3")})
    assert len(pairs) == 9 + 9 - 1 - 1  # all pairs with i3 or i7, less one matched, one shared
    assert ("i2", "i3") not in pairs and ("i3", "i7") in pairs
    limited = _retry_pairs(["i3", "i7"], names, skip=set(), budget=6)
    assert sum("i3" in p for p in limited) >= 3 and len(limited) <= 6
    assert {"i0", "i9"} <= {n for p in limited if "i3" in p for n in p}  # spread out
    assert _retry_pairs([], names, set()) == []


@pytest.fixture(scope="module")
def shuffled(tmp_path_factory):
    """The textured simulator survey with its images renamed in a random order, so that
    consecutive names rarely overlap; returns (images folder, true views by new name)."""
    sim = simulate_survey(tmp_path_factory.mktemp("shuffled") / "sim", n_images=24,
                          size=(340, 256), seed=0)
    views = sorted(read_model(sim.survey / "sfm"), key=lambda v: v.name)
    folder = tmp_path_factory.mktemp("shuffled") / "images"
    folder.mkdir()
    truth = {}
    for k, i in enumerate(np.random.default_rng(1).permutation(len(views))):
        shutil.copy(sim.survey / "images" / views[i].name, folder / f"s{k:03d}.png")
        truth[f"s{k:03d}.png"] = views[i]
    return folder, truth


def _copy_survey(images, root):
    shutil.copytree(images, root / "images")
    return root


def _centre_rms(result, truth) -> float:
    """RMS distance (m) of the registered centres from the true ones after a similarity."""
    views = {v.name: v for v in read_model(result.model)}
    names = sorted(views)
    src = np.stack([views[n].centre for n in names])
    dst = np.stack([truth[n].centre for n in names])
    s, r, t = similarity_transform(src, dst)
    return float(np.sqrt(np.mean(np.sum((dst - (s * src @ r.T + t)) ** 2, axis=1))))


@pytest.mark.slow
def test_sequential_matching_loses_shuffled_images_and_the_retry_finds_them(shuffled, tmp_path,
                                                                           monkeypatch):
    import json

    import seacolour.sfm.meshing as meshing

    images, truth = shuffled
    camera = next(iter(truth.values())).camera
    common = dict(intrinsics=camera, first_octave=0, max_features=2048, overlap=2,
                  matcher="sequential", mesh=None, min_registered=0.0)
    lost = run_sfm(_copy_survey(images, tmp_path / "a"), retry=False, **common)
    assert len(lost.registered) <= 0.75 * len(truth)  # the track breaks
    assert sorted(lost.reasons) == lost.unregistered
    assert all(r.startswith(("no verified", "verified matches only", "too few", "pose not",
                             "in a separate")) for r in lost.reasons.values())
    meta = json.loads((tmp_path / "a" / "sfm" / "seacolour.json").read_text())
    assert [u["name"] for u in meta["unregistered"]] == lost.unregistered
    assert meta["unregistered"][0]["reason"] == lost.reasons[lost.unregistered[0]]
    assert meta["registered"] == len(lost.registered) and meta["images"] == len(truth)

    # retry (the default); mesh auto deciding "oblique" (pretended): no mesh, and the stale
    # mesh of an earlier model is removed
    oblique = meshing.SurveyGeometry("points", 55.0, 1.0, (0.0, 1.0, 0.0), 100, 24)
    monkeypatch.setattr(meshing, "model_geometry", lambda sfm: oblique)
    root = _copy_survey(images, tmp_path / "b")
    (root / "mesh.ply").write_text("stale")
    found = run_sfm(root, overwrite=True, **{**common, "mesh": "auto"})
    assert found.registered == sorted(truth) and found.unregistered == []
    assert found.reasons == {} and found.n_models == 1
    assert _centre_rms(found, truth) < 0.02  # the retried images are where they belong
    assert found.mesh is None and not (root / "mesh.ply").exists()
    assert found.geometry is oblique
    meta = json.loads((root / "sfm" / "seacolour.json").read_text())
    assert meta["geometry"]["method"] == "points" and meta["geometry"]["view_angle_deg"] == 55


@pytest.mark.slow
def test_auto_matcher_registers_shuffled_images_from_the_cli(shuffled, tmp_path):
    import json

    from typer.testing import CliRunner

    from seacolour.cli import app

    images, truth = shuffled
    root = _copy_survey(images, tmp_path / "s")
    camera = next(iter(truth.values())).camera
    result = CliRunner().invoke(app, ["sfm", str(root), "--camera-model", camera.model,
                                      "--intrinsics", ",".join(map(repr, camera.params)),
                                      "--max-features", "1024", "--overlap", "2",
                                      "--no-ranges"])
    assert result.exit_code == 0, result.output
    assert "24 of 24 images registered (exhaustive matching)" in result.output
    meta = json.loads((root / "sfm" / "seacolour.json").read_text())
    assert meta["matcher"] == "exhaustive" and meta["unregistered"] == []
    # a downward survey: heightfield mesh, decision recorded with its numbers
    assert meta["geometry"]["method"] == "heightfield"
    assert meta["geometry"]["view_angle_deg"] < 10
    assert (root / "mesh.ply").is_file()
    views = {v.name: v for v in read_model(root / "sfm")}
    src = np.stack([views[n].centre for n in sorted(truth)])
    dst = np.stack([truth[n].centre for n in sorted(truth)])
    s, r, t = similarity_transform(src, dst)
    assert np.sqrt(np.mean(np.sum((dst - (s * src @ r.T + t)) ** 2, axis=1))) < 0.02
