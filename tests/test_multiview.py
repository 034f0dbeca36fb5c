"""Multiview calibration: physics recovered from correspondences, files round-trip."""

import json

import numpy as np
import pytest

from seacolour.correct import correct_image
from seacolour.model import load_model
from seacolour.multiview import (
    Observations,
    Rig,
    _light,
    correct_multiview,
    fit_multiview,
    read_rig,
)

W, H = 160, 120
FOCAL = 180.0
TRUE_B = np.array([0.45, 0.12, 0.09])
TRUE_BACK = np.array([0.004, 0.012, 0.015])
KAPPA = 0.8


def _illumination(uv):
    """A smooth lighting pattern and vignetting (the A(u, v) the fit must find)."""
    x = uv[:, 0] / W - 0.45
    y = uv[:, 1] / H - 0.55
    return 1.6 * np.exp(-(x * x + y * y) / 0.35)


def synthetic_observations(rig, n_points=3000, seed=0):
    """Points on a rough seafloor seen from a lawnmower of cameras looking down.

    Every intensity follows the multiview model exactly (plus 1% noise), with reflectances
    that are strongly coloured and correlated with height (a biased scene).
    """
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-3, 3, (n_points, 2))
    # Boulder-field relief: ranges vary across an image, which separates the strobes'
    # offset from their tilt (both move light across the image).
    z = 0.6 * np.sin(xy[:, 0] * 1.3) * np.cos(xy[:, 1] * 0.9)
    points = np.column_stack([xy, z])
    dzdx = 0.78 * np.cos(xy[:, 0] * 1.3) * np.cos(xy[:, 1] * 0.9)
    dzdy = -0.54 * np.sin(xy[:, 0] * 1.3) * np.sin(xy[:, 1] * 0.9)
    normals = np.column_stack([-dzdx, -dzdy, np.ones(n_points)])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    # Reflectance: red crusts on the high ground, everything else grey-ish.
    refl = rng.uniform(0.2, 0.7, (n_points, 3))
    refl[z > 0.2] *= np.array([1.8, 0.6, 0.5])
    parts = []
    # camera looking down (-z world): cam x = world x, cam y = -world y, cam z = -world z
    rotation = np.diag([1.0, -1.0, -1.0])
    for cx in np.arange(-2.5, 2.6, 0.5):
        for cy in np.arange(-2.5, 2.6, 0.5):
            altitude = 1.8 + 1.4 * rng.uniform()
            centre = np.array([cx, cy, altitude])
            xc = (points - centre) @ rotation.T
            u = FOCAL * xc[:, 0] / xc[:, 2] + W / 2
            v = FOCAL * xc[:, 1] / xc[:, 2] + H / 2
            seen = (xc[:, 2] > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
            idx = np.flatnonzero(seen)
            xc, uv = xc[idx], np.column_stack([u[idx], v[idx]])
            nc = normals[idx] @ rotation.T
            d = np.linalg.norm(xc, axis=1)
            w, r = _light(xc, nc, rig)
            intensity = np.empty((len(idx), 3))
            for ch in range(3):
                g = _illumination(uv) * (w * np.exp(-TRUE_B[ch] * r)).sum(axis=0) \
                    * np.exp(-TRUE_B[ch] * d)
                intensity[:, ch] = refl[idx, ch] * g * 3.0 \
                    + TRUE_BACK[ch] * (1 - np.exp(-KAPPA * d))
            intensity *= 1 + 0.01 * rng.standard_normal(intensity.shape)
            parts.append(Observations(idx.astype(np.int64), uv, xc, nc,
                                      intensity.astype(np.float32)))
    return Observations.concat(parts), refl


@pytest.fixture(scope="module")
def true_rig():
    return Rig.symmetric(0.4, 8.0, 2.0)


@pytest.mark.slow
def test_water_backscatter_and_lighting_are_recovered_with_a_known_rig(true_rig):
    obs, _ = synthetic_observations(true_rig)
    # the model the data follow: cos^p beams of equal power, fixed exposure, no ambient light
    fit = fit_multiview(obs, H, W, rig=true_rig, grid=(8, 6), lighting="strobes",
                        fit_beam=False, fit_gains=False)
    np.testing.assert_allclose(fit.attenuation, TRUE_B, rtol=0.05)
    np.testing.assert_allclose(fit.backscatter, TRUE_BACK, rtol=0.25)
    assert not fit.rig_fitted and (fit.residual < 0.03).all()


@pytest.mark.slow
def test_the_strobe_offset_is_fitted_within_5_cm(true_rig):
    obs, _ = synthetic_observations(true_rig, seed=1)
    fit = fit_multiview(obs, H, W, grid=(8, 6))
    assert fit.rig_fitted
    offset = float(np.abs(fit.rig.positions[:, 0]).mean())
    assert abs(offset - 0.4) < 0.05, fit.rig.positions
    np.testing.assert_allclose(fit.attenuation, TRUE_B, rtol=0.10)


@pytest.mark.slow
def test_corrected_reflectance_agrees_across_views_whatever_the_colour(true_rig):
    obs, refl = synthetic_observations(true_rig, seed=2)
    # the cos^p model, which the inversion below writes out by hand
    fit = fit_multiview(obs, H, W, rig=true_rig, grid=(8, 6), lighting="strobes",
                        fit_beam=False, fit_gains=False)
    # Invert the observations themselves: every view of a point gives the same value.
    w, r = _light(obs.xc, obs.nc, fit.rig)
    d = np.linalg.norm(obs.xc, axis=1)
    from seacolour.multiview import _bilinear_weights

    vals, (rows, cols) = _bilinear_weights(obs.uv, H, W, fit.illumination.shape[1::-1])
    spread = []
    for ch in range(3):
        log_a = np.bincount(rows, vals * fit.illumination[..., ch].ravel()[cols],
                            minlength=len(obs))
        g = np.exp(log_a - fit.attenuation[ch] * d) * (
            w * np.exp(-fit.attenuation[ch] * r)).sum(axis=0)
        est = (obs.intensity[:, ch] - fit.backscatter[ch] * (1 - np.exp(-KAPPA * d))) / g
        ratio = est / refl[obs.point, ch]  # the same constant for every observation
        # over the observations the fit takes (not grazing: cos of the view >= 0.2)
        facing = -np.einsum("ij,ij->i", obs.nc, obs.xc) / d >= 0.2
        spread.append(np.std(np.log(ratio[facing])))
    # 0.030 with 1% noise (the cut-off at 4.685 robust sigma also drops a few inliers)
    assert max(spread) < 0.035, spread


def test_too_few_overlapping_points_is_a_clear_error(true_rig):
    obs, _ = synthetic_observations(true_rig, n_points=30)
    with pytest.raises(ValueError, match="surface points are seen in two or more images"):
        fit_multiview(obs, H, W)


def test_rig_files(tmp_path, true_rig):
    path = tmp_path / "rig.json"
    path.write_text(json.dumps(true_rig.to_dict()))
    rig = read_rig(path)
    np.testing.assert_allclose(rig.positions, true_rig.positions)
    np.testing.assert_allclose(rig.axes, true_rig.axes)
    with pytest.raises(ValueError, match="nowhere.json: no such rig file"):
        read_rig(tmp_path / "nowhere.json")
    path.write_text('{"strobes": [{"position": [0, 0]}]}')
    with pytest.raises(ValueError, match="rig.json: not a rig file"):
        read_rig(path)
    with pytest.raises(ValueError, match="beam_exponent must be in"):
        Rig.symmetric(0.3, 0.0, -1.0)


@pytest.mark.slow
def test_multiview_mode_end_to_end(sim_survey, tmp_path):
    from seacolour.evaluate import evaluate_survey
    from seacolour.pipeline import correct_survey, fit_survey
    from seacolour.sfm.model import read_model
    from seacolour.survey import discover_survey, load_item

    survey = sim_survey.survey
    # With the default exposure="auto": the simulator's exposure is fixed, and the fitted
    # gains must not take the altitude-dependent strobe lighting away from the model.
    path = fit_survey(survey, mode="multiview", out=tmp_path / "m.npz", grid=8, sample=None)
    params = load_model(path)
    assert params.mode == "multiview" and params.fit is not None
    mv = params.multiview
    assert mv.rig_fitted and mv.n_points > 500
    # The simulator's water: b within 10% per channel (metric poses).
    truth = np.asarray(json.loads((sim_survey.truth / "params.json").read_text())
                       ["attenuation"])
    # 0.428 / 0.133 / 0.108 against 0.45 / 0.12 / 0.09 on these 24 images with the exposure
    # normalisation (0.420 / 0.115 / 0.090 fitted to the raw images; within 3% on the
    # 200-image survey of benchmarks/bench_multiview.py)
    np.testing.assert_allclose(mv.attenuation, truth, rtol=0.25)
    # Without rays (no camera), the correction falls back to the per-pixel grey world.
    item = discover_survey(survey).items[3]
    image, ranges = load_item(item)
    pixel = correct_image(image, None, params)
    np.testing.assert_array_equal(correct_image(image, ranges, params), pixel)
    camera = {v.stem: v.camera for v in read_model(survey / "sfm")}[item.stem]
    physical = correct_multiview(image, ranges, camera.pixel_rays(), mv)
    assert np.isfinite(physical).mean() > 0.9
    out = correct_survey(survey, path, tmp_path / "mv").written
    assert len(out) == 24
    index = {name: evaluate_survey(survey, folder)["inconsistency_index"]["mean"]
             for name, folder in (("multiview", tmp_path / "mv"),)}
    attenuation = fit_survey(survey, mode="attenuation", out=tmp_path / "a.npz", grid=8,
                             sample=None)
    correct_survey(survey, attenuation, tmp_path / "att")
    index["attenuation"] = evaluate_survey(survey, tmp_path / "att")["inconsistency_index"][
        "mean"]
    assert index["multiview"] < 0.75 * index["attenuation"], index


@pytest.mark.slow
def test_a_given_rig_through_the_cli_and_what_inspect_and_plots_show(sim_survey, tmp_path,
                                                                    true_rig):
    from typer.testing import CliRunner

    from seacolour.cli import app
    from seacolour.pipeline import fit_survey
    from seacolour.plots import plot_illumination

    rig = tmp_path / "rig.json"
    rig.write_text(json.dumps(true_rig.to_dict()))
    path = tmp_path / "m.npz"
    runner = CliRunner()
    made = runner.invoke(app, ["-q", "fit", str(sim_survey.survey), "--mode", "multiview",
                               "--rig", str(rig), "--out", str(path), "--grid", "8",
                               "--sample", "12"])
    assert made.exit_code == 0, made.output
    shown = runner.invoke(app, ["inspect", str(path)])
    assert shown.exit_code == 0, shown.output
    for text in ("multiview: water attenuation b R", "1/m", "strobes (given, camera frame)",
                 "(+0.400, +0.000, +0.000)", "residual disagreement across views",
                 "  lighting: ", "(auto: ", "strobe power (relative to the first)",
                 "  normals: smoothed over ", "of the image's side, where the views agree "
                 "best (inconsistency on ", " SfM tracks "):
        assert text in shown.output
    bad = runner.invoke(app, ["-q", "fit", str(sim_survey.survey), "--mode", "multiview",
                              "--lighting", "moon", "--out", str(tmp_path / "x.npz")])
    assert bad.exit_code == 2 and "'moon' is not one of" in bad.output
    png = plot_illumination(path, tmp_path / "ill.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="no multiview calibration"):
        plot_illumination(fit_survey(sim_survey.survey, mode="pixel", out=tmp_path / "p.npz"),
                          tmp_path / "p.png")


def test_reflectance_image_inverts_the_model_on_a_tilted_plane(true_rig, tilted_plane):
    from seacolour.multiview import MultiviewFit, reflectance_image

    p = tilted_plane
    h, w, rays, normal, ranges, points, grid = (p.h, p.w, p.rays, p.normal, p.ranges,
                                                p.points, p.grid)
    fit = MultiviewFit(h, w, TRUE_B, grid, TRUE_BACK, KAPPA, true_rig, False,
                       np.ones(3), np.ones(3), np.zeros(3), 1, 1)
    wk, rk = _light(points.reshape(-1, 3), np.tile(normal, (h * w, 1)), true_rig)
    image = np.empty((h, w, 3))
    for ch in range(3):
        g = np.exp(fit.log_illumination()[..., ch].ravel() - TRUE_B[ch] * ranges.ravel()) * (
            wk * np.exp(-TRUE_B[ch] * rk)).sum(axis=0)
        image[..., ch] = (0.3 * g + TRUE_BACK[ch] * (1 - np.exp(-KAPPA * ranges.ravel()))
                          ).reshape(h, w)
    refl = reflectance_image(image.astype(np.float32), ranges.astype(np.float32),
                             rays.astype(np.float32), fit)
    np.testing.assert_allclose(refl, 0.3, rtol=2e-3)
    holes = ranges.astype(np.float32)
    holes[10, 10] = np.nan
    with_hole = reflectance_image(image.astype(np.float32), holes, rays.astype(np.float32),
                                  fit)
    # the hole is filled from its neighbours (a plane's range: the same reflectance); its
    # neighbours keep their (smoothed) normals
    np.testing.assert_allclose(with_hole[10, 9:12], 0.3, rtol=2e-3)
    # The mesh stops short of the image's top: the correction runs on past its edge (the
    # range continued flat from the edge), no step there, and NaN only without any range.
    short = ranges.astype(np.float32)
    short[:6] = np.nan
    cut = reflectance_image(image.astype(np.float32), short, rays.astype(np.float32), fit)
    assert np.isfinite(cut).all()
    np.testing.assert_allclose(cut[6:], 0.3, rtol=5e-3)
    # the filled band's range continues the edge's (not the plane's slope): its reflectance
    # drifts off with the distance from the edge, but no more at the edge than inside
    np.testing.assert_allclose(cut[5].mean(axis=0), 0.3, rtol=0.1)  # next to the edge
    steps = np.abs(np.diff(cut, axis=0)).mean(axis=(1, 2))
    assert steps[5] <= 1.5 * steps[:5].max()  # rows 5 -> 6: the mesh's edge
    empty = np.full_like(short, np.nan)
    assert np.isnan(reflectance_image(image.astype(np.float32), empty,
                                      rays.astype(np.float32), fit)).all()


def test_normals_of_a_faceted_range_map_do_not_jump_at_the_facets():
    """A ridged surface of 12-pixel planar facets: pixel-by-pixel normals jump at each
    ridge, which the correction would print into the image; the smoothed ones turn slowly."""
    from seacolour.multiview import smooth_normals

    h, w = 480, 640  # smoothing: 1% of 640 px, half a facet
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.dstack([(jj - w / 2) / 150.0, (ii - h / 2) / 150.0, np.ones((h, w))])
    rays /= np.linalg.norm(rays, axis=2, keepdims=True)
    # depth z(x) a triangle wave of 12-pixel facets (slopes +-0.3), seen from above
    x = rays[..., 0] / rays[..., 2]
    z = 2.0 + 0.3 * np.abs(((x * 150.0 / 12.0) % 2.0) - 1.0) * 12.0 / 150.0
    ranges = (z / rays[..., 2]).astype(np.float32)

    def jump(normals):
        return np.degrees(np.arccos(np.clip((normals[:, 1:] * normals[:, :-1]).sum(axis=2),
                                            -1, 1)))[10:-10, 10:-10].max()

    sharp = smooth_normals(ranges, rays.astype(np.float32), share=0.0)
    smooth = smooth_normals(ranges, rays.astype(np.float32))
    assert jump(sharp) > 5.0
    assert jump(smooth) < 0.25 * jump(sharp)
    assert (smooth[..., 2] < 0).all()  # facing the camera
