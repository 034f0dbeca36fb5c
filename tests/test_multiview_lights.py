"""Multiview with strobes as they are: beam profile, unequal strobes, ambient light, gains.

Correspondences simulated with known truth (the model's own form, so that every term can be
checked against the value it was made with): a ring-shaped reflector beam that is not
``cos^p``, one strobe at 60% of the other's power and slightly warmer, downwelling light of
a per-view strength, an auto-exposure gain per view, and marine-snow specks.
"""

import re

import numpy as np
import pytest

from seacolour.multiview import (
    BEAM_KNOTS,
    Observations,
    Rig,
    _geometry,
    ambient_factor,
    fit_multiview,
)

W, H = 160, 120
FOCAL = 180.0
TRUE_B = np.array([0.45, 0.12, 0.09])
TRUE_BACK = np.array([0.004, 0.012, 0.015])
KAPPA = 0.8
POWER = np.array([[1.0, 1.0, 1.0], [0.66, 0.6, 0.56]])  # second strobe 60%, warmer
AMBIENT = np.array([0.0, 0.05, 0.08])  # downwelling light: weak in red


def ring_beam(theta_deg):
    """A reflector's beam: a brighter ring about 30 degrees off axis and a soft edge."""
    theta = np.asarray(theta_deg, dtype=np.float64)
    ring = 0.8 + 0.45 * np.exp(-(((theta - 30.0) / 11.0) ** 2))
    edge = 1.0 / (1.0 + np.exp((theta - 58.0) / 5.0))
    return ring * edge / (0.8 + 0.45 * np.exp(-(30.0 / 11.0) ** 2)) / (
        1.0 / (1.0 + np.exp(-58.0 / 5.0)))


def _illumination(xc):
    """cos^4 vignetting of the ray off the optical axis, and a gentle off-centre tilt a
    lens's housing could add."""
    cos = xc[:, 2] / np.linalg.norm(xc, axis=1)
    return 1.6 * cos ** 4 * (1.0 + 0.05 * xc[:, 0] / xc[:, 2])


def field_observations(rig, *, ambient=AMBIENT, strobes=True, gains=True, snow=0.0,
                       n_points=3000, seed=0, beam=ring_beam, power=POWER):
    """Points on a rough seafloor seen from a lawnmower of cameras looking down; returns
    the observations, the reflectances, the per-view gains and ambient strengths."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-3, 3, (n_points, 2))
    z = 0.6 * np.sin(xy[:, 0] * 1.3) * np.cos(xy[:, 1] * 0.9)
    points = np.column_stack([xy, z])
    dzdx = 0.78 * np.cos(xy[:, 0] * 1.3) * np.cos(xy[:, 1] * 0.9)
    dzdy = -0.54 * np.sin(xy[:, 0] * 1.3) * np.sin(xy[:, 1] * 0.9)
    normals = np.column_stack([-dzdx, -dzdy, np.ones(n_points)])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    refl = rng.uniform(0.2, 0.7, (n_points, 3))
    refl[z > 0.2] *= np.array([1.8, 0.6, 0.5])
    rotation = np.diag([1.0, -1.0, -1.0])  # looking down: world up is camera -z
    up = rotation @ np.array([0.0, 0.0, 1.0])
    parts, view_gain, view_ambient = [], [], []
    view = 0
    for cx in np.arange(-2.5, 2.6, 0.5):
        for cy in np.arange(-2.5, 2.6, 0.5):
            altitude = 1.8 + 1.4 * rng.uniform()
            gain = float(np.exp(0.15 * rng.standard_normal())) if gains else 1.0
            strength = float(np.exp(0.3 * rng.standard_normal()))
            centre = np.array([cx, cy, altitude])
            xc = (points - centre) @ rotation.T
            u = FOCAL * xc[:, 0] / xc[:, 2] + W / 2
            v = FOCAL * xc[:, 1] / xc[:, 2] + H / 2
            idx = np.flatnonzero((xc[:, 2] > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H))
            xc, uv = xc[idx], np.column_stack([u[idx], v[idx]])
            nc = normals[idx] @ rotation.T
            d = np.linalg.norm(xc, axis=1)
            w, along, r = _geometry(xc, nc, rig)
            lit = np.where(along > 0, beam(np.degrees(np.arccos(np.clip(along, -1, 1)))), 0.0)
            sky = ambient_factor(nc, up)
            intensity = np.empty((len(idx), 3))
            for ch in range(3):
                light = strength * ambient[ch] * sky
                if strobes:
                    light = light + (power[:, ch, None] * lit * w
                                     * np.exp(-TRUE_B[ch] * r)).sum(axis=0)
                g = _illumination(xc) * light * np.exp(-TRUE_B[ch] * d)
                intensity[:, ch] = gain * refl[idx, ch] * g * 3.0 \
                    + TRUE_BACK[ch] * (1 - np.exp(-KAPPA * d))
            intensity *= 1 + 0.01 * rng.standard_normal(intensity.shape)
            if snow:
                specks = rng.uniform(size=len(idx)) < snow
                intensity[specks] += rng.uniform(0.05, 0.3, (int(specks.sum()), 1))
            parts.append(Observations(idx.astype(np.int64), uv, xc, nc,
                                      intensity.astype(np.float32),
                                      np.full(len(idx), view, np.int64),
                                      np.tile(up, (len(idx), 1))))
            view_gain.append(gain)
            view_ambient.append(strength)
            view += 1
    return (Observations.concat(parts), refl, np.array(view_gain), np.array(view_ambient))


COS2 = {"beam": lambda t: np.cos(np.radians(t)) ** 2, "power": np.ones((2, 3))}


@pytest.fixture(scope="module")
def rig():
    return Rig.symmetric(0.4, 8.0, 2.0)


@pytest.mark.slow
def test_unequal_strobes_and_a_ring_beam_are_recovered(rig):
    obs, _, _, _ = field_observations(rig, ambient=np.zeros(3), gains=False, n_points=1500)
    # Fixed exposure here, and not fitted: with per-view gains fitted too the ratio comes out
    # 0.79 / 0.76 / 0.72 (the gains, kept uncorrelated with the views' range, still trade
    # with the powers)
    fit = fit_multiview(obs, H, W, rig=rig, grid=(8, 6), lighting="strobes", fit_gains=False)
    assert fit.lighting == "strobes"
    ratio = fit.strobe_power[1] / fit.strobe_power[0]
    # 0.58 / 0.53 / 0.50 against 0.66 / 0.60 / 0.56: the beam, the powers and the map share
    # the light across the image; only the strobes' parallax tells them apart
    np.testing.assert_allclose(ratio, POWER[1], rtol=0.15)
    # the ring: brighter 30 degrees off the axis than 10 degrees off (cos^2: 0.77x)
    beam = np.exp(fit.beam_profile[:, 1])
    at = {int(k): v for k, v in zip(BEAM_KNOTS, beam, strict=True)}
    assert at[30] / at[10] > 1.0, beam
    np.testing.assert_allclose(fit.attenuation, TRUE_B, rtol=0.08)
    assert (fit.residual < 0.02).all()  # the noise is 1%: the model explains the light


@pytest.mark.slow
def test_per_view_exposure_gains_are_recovered(rig):
    obs, _, gains, _ = field_observations(rig, ambient=np.zeros(3), n_points=1500, seed=3,
                                          **COS2)
    stems = [f"img{i:03d}" for i in range(len(gains))]
    fit = fit_multiview(obs, H, W, rig=rig, grid=(8, 6), lighting="strobes", stems=stems)
    got = fit.view_gain / np.exp(np.mean(np.log(fit.view_gain)))
    want = gains / np.exp(np.mean(np.log(gains)))
    error = np.abs(got / want - 1)
    # 2.1% / 4.7%: the gains are kept uncorrelated with the views' mean range (else they
    # take the attenuation), and these random gains are not, quite
    assert np.median(error) < 0.03 and error.max() < 0.07, (np.median(error), error.max())
    assert fit.view_terms("img005")[0] == pytest.approx(fit.view_gain[5])
    assert fit.view_terms("unknown")[0] == 1.0


@pytest.mark.slow
def test_ambient_light_is_kept_where_it_explains_the_images(rig):
    obs, _, _, strength = field_observations(rig, gains=False, n_points=1500, seed=4, **COS2)
    fit = fit_multiview(obs, H, W, rig=rig, grid=(8, 6), lighting="auto")
    assert fit.lighting == "both", fit.notes
    assert "strobes and ambient light" in fit.notes["lighting"]
    # the per-view strengths follow the truth, up to one factor per channel (the units);
    # not closely: 0.18-0.20 in log (see the module docstring on what is separable)
    for ch in (1, 2):
        ratio = fit.ambient[:, ch] / strength
        assert np.std(np.log(ratio)) < 0.3, np.std(np.log(ratio))
    assert (fit.residual < 0.035).all()


@pytest.mark.slow
def test_auto_drops_ambient_light_that_is_not_there(rig):
    obs, _, _, _ = field_observations(rig, ambient=np.zeros(3), gains=False, n_points=1500,
                                      seed=1, **COS2)
    fit = fit_multiview(obs, H, W, rig=rig, grid=(8, 6), lighting="auto")
    assert fit.lighting == "strobes" and fit.ambient is None
    assert "strobes only" in fit.notes["lighting"]


@pytest.mark.slow
def test_a_sunlit_survey_without_strobes(rig):
    obs, _, _, strength = field_observations(rig, ambient=np.array([0.02, 0.3, 0.4]),
                                             strobes=False, gains=False, n_points=1500,
                                             seed=2)
    fit = fit_multiview(obs, H, W, grid=(8, 6), lighting="sun")
    assert fit.lighting == "sun" and not fit.rig_fitted and fit.strobe_power is None
    # the sunlight's strength per view (exposure fixed here), up to one factor per channel
    ratio = fit.ambient[:, 1] / strength
    assert np.std(np.log(ratio)) < 0.05, np.std(np.log(ratio))


def test_lighting_is_checked(rig):
    obs, _, _, _ = field_observations(rig, n_points=200)
    with pytest.raises(ValueError, match="lighting must be one of"):
        fit_multiview(obs, H, W, lighting="moon")


def test_a_model_saved_before_beam_profiles_loads_and_corrects_as_before(rig, tilted_plane):
    """A header without lighting, powers, beam or per-view terms: the cos^p model."""
    from seacolour.multiview import MultiviewFit, reflectance_image

    p = tilted_plane
    h, w, rays, normal, ranges, points, grid = (p.h, p.w, p.rays, p.normal, p.ranges,
                                                p.points, p.grid)
    old = {"attenuation": TRUE_B.tolist(), "backscatter": TRUE_BACK.tolist(), "kappa": KAPPA,
           "rig": rig.to_dict(), "rig_fitted": False, "reflectance_mean": [1.0] * 3,
           "reflectance_std": [1.0] * 3, "residual": [0.0] * 3, "observations": 1,
           "points": 1}
    fit = MultiviewFit.from_header(old, {"illumination": grid}, h, w)
    assert fit.lighting == "strobes" and fit.beam_knots is None and fit.strobe_power is None
    wk, along, rk = _geometry(points.reshape(-1, 3), np.tile(normal, (h * w, 1)), rig)
    beam = np.maximum(along, 0.0) ** 2  # the rig's cos^p, p = 2
    image = np.empty((h, w, 3))
    for ch in range(3):
        g = np.exp(fit.log_illumination()[..., ch].ravel() - TRUE_B[ch] * ranges.ravel()) * (
            beam * wk * np.exp(-TRUE_B[ch] * rk)).sum(axis=0)
        image[..., ch] = (0.3 * g + TRUE_BACK[ch] * (1 - np.exp(-KAPPA * ranges.ravel()))
                          ).reshape(h, w)
    refl = reflectance_image(image.astype(np.float32), ranges.astype(np.float32),
                             rays.astype(np.float32), fit)
    np.testing.assert_allclose(refl, 0.3, rtol=2e-3)
    header, arrays = fit.to_header()
    again = MultiviewFit.from_header(header, arrays, h, w)
    np.testing.assert_array_equal(
        reflectance_image(image.astype(np.float32), ranges.astype(np.float32),
                          rays.astype(np.float32), again), refl)


def test_no_halo_where_the_mesh_silhouette_is_off(rig, monkeypatch):
    """A boulder 0.6 m proud of a plane; the range map's silhouette 2 px off the image's."""
    from seacolour import rangemap
    from seacolour.multiview import MultiviewFit, reflectance_image

    h, w = 60, 80
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.dstack([(jj - w / 2) / 70.0, (ii - h / 2) / 70.0, np.ones((h, w))])
    rays /= np.linalg.norm(rays, axis=2, keepdims=True)

    def scene(shift):
        z = np.full((h, w), 2.2)
        z[20:40, 30 + shift:50 + shift] = 1.6  # flat top, facing the camera
        return (z / rays[..., 2]).astype(np.float32)

    fit = MultiviewFit(h, w, TRUE_B, np.zeros((3, 3, 3)), np.zeros(3), KAPPA, rig, False,
                       np.ones(3), np.ones(3), np.zeros(3), 1, 1)
    true_ranges = scene(0)
    image = np.ones((h, w, 3), np.float32)
    light = 1.0 / reflectance_image(image, true_ranges, rays.astype(np.float32), fit)
    image = (0.3 * light).astype(np.float32)  # reflectance 0.3 everywhere
    mesh = scene(2)
    band = np.zeros((h, w), bool)
    band[20:40, 29:33] = band[20:40, 49:53] = True  # where the silhouettes disagree
    fixed = reflectance_image(image, mesh, rays.astype(np.float32), fit)
    monkeypatch.setattr(rangemap, "depth_edges", lambda r: np.zeros(r.shape, bool))
    naive = reflectance_image(image, mesh, rays.astype(np.float32), fit)
    err_naive = np.abs(naive[band] / 0.3 - 1).max()
    err_fixed = np.abs(fixed[band] / 0.3 - 1).max()
    assert err_naive > 0.5  # a bright (or dark) halo: the far surface's light on the near
    assert err_fixed < 0.5 * err_naive, (err_fixed, err_naive)
    # away from the edges the correction is exact
    inner = np.zeros((h, w), bool)
    inner[25:35, 38:44] = True
    np.testing.assert_allclose(fixed[inner], 0.3, rtol=1e-3)


@pytest.mark.slow
@pytest.mark.parametrize(("ambient", "seed", "kept"), [(AMBIENT, 4, True),
                                                       (np.zeros(3), 1, False)])
def test_auto_decides_ambient_light_on_the_sfm_tracks(rig, ambient, seed, kept):
    """With scoring rows (SfM tracks, never fitted) the ambient term stays where the tracks'
    inconsistency, once corrected, falls by 3% with it, and goes where it does not; the
    note gives both numbers."""
    from dataclasses import replace

    obs, _, _, _ = field_observations(rig, ambient=ambient, gains=False, n_points=2000,
                                      seed=seed, **COS2)
    tracked = replace(obs, scoring=obs.point % 4 == 0)
    fit = fit_multiview(tracked, H, W, rig=rig, grid=(8, 6), lighting="auto")
    assert fit.lighting == ("both" if kept else "strobes"), fit.notes
    note = fit.notes["lighting"]
    n = len(np.unique(obs.point[tracked.scoring]))
    assert f"inconsistency on {n} SfM tracks " in note and " without it, " in note, note
    without, with_it = (float(v) for v in re.findall(r"(\d\.\d{4}) with", note.replace(
        " without it, ", " with ")))
    assert (with_it <= 0.97 * without) == kept, (with_it, without)
