"""Multiview normals: the fit chooses their smoothing from the correspondences (a noisy mesh
gets smoother normals, a sharp one keeps its relief), and the correction uses the choice."""

from dataclasses import replace

import numpy as np
import pytest

from seacolour.errors import SeacolourError
from seacolour.multiview import (
    NORMAL_SCALES,
    NORMAL_SMOOTHING,
    MultiviewFit,
    Observations,
    Rig,
    fit_multiview,
    reflectance_image,
    smooth_normals,
)
from test_multiview import H, W, synthetic_observations

# the synthetic views all look straight down: camera frame = world frame times this
_DOWN = np.diag([1.0, -1.0, -1.0])


@pytest.fixture(scope="module")
def rig():
    return Rig.symmetric(0.4, 8.0, 2.0)


@pytest.fixture(scope="module")
def observed(rig):
    obs, _ = synthetic_observations(rig, n_points=2500, seed=3)
    first = np.unique(obs.point, return_index=True)[1]
    world = np.zeros((int(obs.point.max()) + 1, 3))
    world[obs.point[first]] = obs.nc[first] @ _DOWN  # the true normals, world frame
    return obs, world


def _candidates(obs: Observations, normals: list[np.ndarray]) -> Observations:
    """The observations with one candidate normal per point for each of NORMAL_SCALES."""
    unit = [n / np.linalg.norm(n, axis=1, keepdims=True) for n in normals]
    smoothed = np.stack([n[obs.point] @ _DOWN.T for n in unit], axis=1)
    return replace(obs, nc=np.ascontiguousarray(smoothed[:, 0]), smoothed=smoothed)


def _fit(obs, rig, **kwargs):
    return fit_multiview(obs, H, W, rig=rig, grid=(8, 6), lighting="strobes", fit_beam=False,
                         fit_gains=False, **kwargs)


def test_a_noisy_mesh_gets_the_smoothing_that_makes_the_views_agree(observed, rig):
    """Mesh noise tilts each point's normal (the same way in every view); smoothing takes
    the noise out until it takes the relief out too: the fit picks the least error."""
    obs, world = observed
    rng = np.random.default_rng(0)
    errors = (0.35, 0.15, 0.02, 0.10, 0.20)  # the normal's error at each candidate
    noisy = _candidates(obs, [world + rng.normal(0, e, world.shape) for e in errors])
    fit = _fit(noisy, rig)
    assert fit.normal_smoothing == NORMAL_SCALES[2]
    tried = fit.notes["normals"]
    assert tried.startswith(f"smoothed over {NORMAL_SCALES[2]:.0%}")
    assert all(f"at {s:.0%}" in tried for s in NORMAL_SCALES[:4])  # up to the first worse
    assert f"at {NORMAL_SCALES[4]:.0%}" not in tried
    # the choice can be fixed; the noisiest normals leave the views disagreeing more
    worst = _fit(noisy, rig, normal_smoothing=NORMAL_SCALES[0])
    assert worst.normal_smoothing == NORMAL_SCALES[0] and "normals" not in worst.notes
    assert (worst.residual > 1.5 * fit.residual).all(), (worst.residual, fit.residual)


def test_a_sharp_mesh_keeps_its_finest_normals(observed, rig):
    """Smoothing a sharp mesh flattens its relief (the normals turn toward the mean
    surface's): the finest candidate wins, and the search stops at the first worse one."""
    obs, world = observed
    up = np.array([0.0, 0.0, 1.0])
    flattened = _candidates(obs, [world + t * (up - world) for t in (0.0, 0.3, 0.6, 0.8, 0.9)])
    fit = _fit(flattened, rig)
    assert fit.normal_smoothing == NORMAL_SMOOTHING
    assert f"at {NORMAL_SCALES[1]:.0%}" in fit.notes["normals"]
    assert f"at {NORMAL_SCALES[2]:.0%}" not in fit.notes["normals"]


def test_the_coarsest_choice_says_the_mesh_is_noisy(observed, rig):
    obs, world = observed
    rng = np.random.default_rng(1)
    noisy = _candidates(obs, [world + rng.normal(0, e, world.shape)
                              for e in (0.4, 0.3, 0.2, 0.1, 0.02)])
    fit = _fit(noisy, rig)
    assert fit.normal_smoothing == NORMAL_SCALES[-1]
    assert fit.notes["normals"].endswith("; the coarsest tried")
    assert fit.notes["normals_warning"].startswith(
        "the mesh's normals are noisy: the views agree best with them smoothed over 16% of "
        "the image's side, the coarsest tried (")


def test_a_coarsest_choice_by_a_hair_is_no_warning():
    """Candidates that agree about as well (sunlight from above: the real ROV set's
    disagreement moved by 0.2%) may let the coarsest win by a hair, which is weak evidence
    of a noisy mesh: no warning, and the note gives the number."""
    from seacolour.multiview import _normals_notes

    def tried(*scales):
        return dict(zip(NORMAL_SCALES, np.log(scales), strict=True))

    hair = _normals_notes(0.16, tried(0.2935, 0.2934, 0.2934, 0.2931, 0.2929))
    assert set(hair) == {"normals"}
    assert hair["normals"].endswith("; the coarsest tried, by 0.2% only: weak evidence of "
                                    "a noisy mesh")
    noisy = _normals_notes(0.16, tried(0.098, 0.095, 0.093, 0.092, 0.090))
    assert "(the views agree 8.2% better than with the finest)" in noisy["normals_warning"]
    assert _normals_notes(0.04, dict(list(tried(0.098, 0.095, 0.093, 0.094, 0.1).items())[
        :4])) == {"normals": (
            "smoothed over 4% of the image's side, where the views agree best (disagreement "
            "0.0980 at 1%, 0.0950 at 2%, 0.0930 at 4%, 0.0940 at 8%)")}


def test_observations_without_candidates_use_their_normals(observed, rig):
    obs, _ = observed
    assert obs.smoothed is None
    fit = _fit(obs, rig)
    assert fit.normal_smoothing == NORMAL_SMOOTHING and "normals" not in fit.notes
    with pytest.raises(SeacolourError, match="normal_smoothing 0.04 needs observations "
                                             "with smoothed normals"):
        _fit(obs, rig, normal_smoothing=0.04)
    with pytest.raises(SeacolourError, match=r"normal_smoothing must be one of 0.01, 0.02, "
                                             r"0.04, 0.08, 0.16, got 0.03"):
        _fit(obs, rig, normal_smoothing=0.03)


def test_candidate_normals_ride_along_take_and_concat(observed):
    obs, world = observed
    both = _candidates(obs, [world] * len(NORMAL_SCALES))
    rows = np.arange(0, len(both) - 1, 7)
    taken = both.take(rows)
    np.testing.assert_array_equal(taken.smoothed, both.smoothed[rows])
    joined = Observations.concat([taken, both.take(rows + 1)])
    assert joined.smoothed.shape == (2 * len(rows), len(NORMAL_SCALES), 3)
    # a part without them: the whole has none (nothing to choose from for its rows)
    assert Observations.concat([taken, obs.take(rows)]).smoothed is None
    np.testing.assert_array_equal(both.with_normals(2).nc, both.smoothed[:, 2])
    with pytest.raises(SeacolourError, match=r"smoothed must have shape \(3, 5, 3\), "
                                             r"got \(3, 2, 3\)"):
        Observations(obs.point[:3], obs.uv[:3], obs.xc[:3], obs.nc[:3], obs.intensity[:3],
                     smoothed=np.zeros((3, 2, 3)))


def test_the_correction_uses_the_chosen_smoothing_and_files_keep_it(rig):
    """A bumpy surface: the chosen smoothing changes the shading divided out, the header
    round trip keeps it, and a header from before the choice reads as the old 1%."""
    import cv2

    h, w = 96, 128
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.dstack([(jj - w / 2) / 120.0, (ii - h / 2) / 120.0, np.ones((h, w))])
    rays = (rays / np.linalg.norm(rays, axis=2, keepdims=True)).astype(np.float32)
    depth = 2.0 + 0.05 * np.sin(jj / 6.0) * np.cos(ii / 5.0)
    ranges = (depth / rays[..., 2]).astype(np.float32)
    image = np.full((h, w, 3), 0.3, np.float32)
    base = {"attenuation": [0.4, 0.1, 0.08], "backscatter": [0.0] * 3, "kappa": 0.8,
            "rig": rig.to_dict(), "rig_fitted": False, "reflectance_mean": [1.0] * 3,
            "reflectance_std": [1.0] * 3, "residual": [0.0] * 3, "observations": 1,
            "points": 1}
    grid = np.zeros((6, 8, 3))
    old = MultiviewFit.from_header(base, {"illumination": grid}, h, w)
    assert old.normal_smoothing == NORMAL_SMOOTHING
    coarse = replace(old, normal_smoothing=0.08)
    header, arrays = coarse.to_header()
    again = MultiviewFit.from_header(header, arrays, h, w)
    assert again.normal_smoothing == 0.08 and again.summary()["normal_smoothing"] == 0.08
    fine_refl = reflectance_image(image, ranges, rays, old)
    coarse_refl = reflectance_image(image, ranges, rays, again)
    # the bumps' shading (a period of ~35 px, above the lights' smooth pattern) is divided
    # out at 1%, mostly smoothed away at 8%
    def bumps(refl):
        log = np.log(refl[..., 1]).astype(np.float32)
        return float(np.std((log - cv2.GaussianBlur(log, (0, 0), 12.0))[16:-16, 16:-16]))

    assert bumps(fine_refl) > 2 * bumps(coarse_refl), (bumps(fine_refl), bumps(coarse_refl))
    with pytest.raises(SeacolourError, match=r"normal_smoothing must be a number in "
                                             r"\[0, 0.5\], got 'x'"):
        MultiviewFit.from_header({**base, "normal_smoothing": "x"}, {"illumination": grid},
                                 h, w)


def test_wide_smoothing_on_a_reduced_image_matches_the_full_blur():
    """Sigma beyond 16 px runs on a reduced image: the normals agree with the full-size
    Gaussian's to a small fraction of a degree on a smooth surface, at a share of the cost."""
    import cv2

    import seacolour.multiview as mv

    h, w = 300, 400
    rng = np.random.default_rng(0)
    field = cv2.GaussianBlur(rng.normal(0, 1, (h, w, 3)).astype(np.float32), (0, 0), 6.0)
    sigma = 0.08 * w
    reduced = mv._gaussian_blur(field, sigma)
    full = cv2.GaussianBlur(field, (0, 0), sigma)
    assert reduced.shape == full.shape
    assert np.abs(reduced - full)[40:-40, 40:-40].max() < 0.05 * np.abs(full).max()
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.dstack([(jj - w / 2) / 300.0, (ii - h / 2) / 300.0, np.ones((h, w))])
    rays = (rays / np.linalg.norm(rays, axis=2, keepdims=True)).astype(np.float32)
    ranges = ((2.0 + 0.1 * np.sin(jj / 40.0)) / rays[..., 2]).astype(np.float32)
    normals = smooth_normals(ranges, rays, 0.08)
    saved = mv._PYRAMID_SIGMA
    try:
        mv._PYRAMID_SIGMA = 1e9  # the full-size blur
        exact = smooth_normals(ranges, rays, 0.08)
    finally:
        mv._PYRAMID_SIGMA = saved
    angle = np.degrees(np.arccos(np.clip((normals * exact).sum(axis=2), -1, 1)))
    assert angle[40:-40, 40:-40].max() < 0.2, angle.max()


def _scoring(obs: Observations, every: int = 4) -> np.ndarray:
    """A mask of the rows of every ``every``-th point: the held SfM tracks' stand-in."""
    return obs.point % every == 0


def test_sfm_tracks_choose_the_normals_and_are_not_fitted(observed, rig):
    """Scoring rows (SfM tracks) choose the candidate where their reflectances agree best,
    even where the fit's own points would choose another, and take no part in the fit."""
    obs, world = observed
    rng = np.random.default_rng(4)
    k = len(NORMAL_SCALES)
    own = [world + rng.normal(0, e, world.shape) for e in (0.35, 0.15, 0.02, *[0.1] * (k - 3))]
    held = [world + rng.normal(0, e, world.shape) for e in (0.35, 0.02, 0.15, *[0.3] * (k - 3))]
    scoring = _scoring(obs)
    both = _candidates(obs, own)
    both = replace(both, smoothed=np.where(scoring[:, None, None],
                                           _candidates(obs, held).smoothed, both.smoothed),
                   scoring=scoring)
    both = replace(both, nc=np.ascontiguousarray(both.smoothed[:, 0]))
    fit = _fit(both, rig)
    n_tracks = len(np.unique(obs.point[scoring]))
    assert fit.normal_smoothing == NORMAL_SCALES[1], fit.notes
    assert (f"where the views agree best (inconsistency on {n_tracks} SfM tracks "
            in fit.notes["normals"])
    assert f"at {NORMAL_SCALES[2]:.0%}" in fit.notes["normals"]  # the first worse one
    assert f"at {NORMAL_SCALES[3]:.0%}" not in fit.notes["normals"]
    # without the tracks the fit's own points choose (their best is the third)
    alone = _fit(both.take(~scoring), rig)
    assert alone.normal_smoothing == NORMAL_SCALES[2]
    assert "(disagreement " in alone.notes["normals"]
    # the tracks are not fitted: with the choice fixed, scrambling their intensities
    # changes nothing, and the observations counted are the fit's
    fixed = _fit(both, rig, normal_smoothing=NORMAL_SCALES[1])
    scrambled = replace(both, intensity=np.where(
        scoring[:, None], rng.uniform(0.01, 1.0, both.intensity.shape),
        both.intensity).astype(np.float32))
    again = _fit(scrambled, rig, normal_smoothing=NORMAL_SCALES[1])
    np.testing.assert_array_equal(fixed.attenuation, again.attenuation)
    np.testing.assert_array_equal(fixed.illumination, again.illumination)
    assert fixed.n_observations == again.n_observations
    assert fixed.n_observations < int((~scoring).sum()) + 1


def test_too_few_tracks_leave_the_choice_to_the_fit_s_points(observed, rig):
    from seacolour.multiview import MIN_SCORING_TRACKS

    obs, world = observed
    rng = np.random.default_rng(5)
    k = len(NORMAL_SCALES)
    noisy = _candidates(obs, [world + rng.normal(0, e, world.shape)
                              for e in (0.35, 0.15, 0.02, *[0.1] * (k - 3))])
    points = np.unique(obs.point)[:MIN_SCORING_TRACKS - 1]
    few = replace(noisy, scoring=np.isin(obs.point, points))
    fit = _fit(few, rig)
    assert fit.normal_smoothing == NORMAL_SCALES[2]
    assert "(disagreement " in fit.notes["normals"]
    with pytest.raises(SeacolourError, match=r"scoring must have shape \(3,\), got \(2,\)"):
        Observations(obs.point[:3], obs.uv[:3], obs.xc[:3], obs.nc[:3], obs.intensity[:3],
                     scoring=np.zeros(2, bool))


def test_the_observer_samples_the_tracks_where_the_correction_would(sim_survey):
    """Each image's scoring rows sit on its tracks' fit part: their camera-frame point
    projects back onto the track's pixel at the range map's range, numbered after the
    surface points; the held-out part stays unseen."""
    from seacolour.correspondence import read_tracks
    from seacolour.multiview import SurfaceObserver
    from seacolour.sfm import read_mesh, read_model
    from seacolour.survey import discover_survey, read_image, read_range

    survey = discover_survey(sim_survey.survey)
    views = read_model(survey.sfm)
    tracks = read_tracks(survey.sfm)
    observer = SurfaceObserver.of(*read_mesh(survey.mesh), views, n_points=4000,
                                  tracks=tracks)
    item = survey.items[3]
    ranges = read_range(item.range)
    obs = observer(item.stem, read_image(item.image), ranges)
    rows = obs.take(obs.scoring)
    assert len(rows) > 20 and (~obs.scoring).sum() > 100
    assert (rows.point >= len(observer.points)).all()
    assert (obs.point[~obs.scoring] < len(observer.points)).all()
    fit_part = tracks.in_image(item.image.name, "fit")
    assert set(rows.point - len(observer.points)) <= set(tracks.point[fit_part].tolist())
    view = observer.views[item.stem]
    np.testing.assert_allclose(view.camera.img_from_cam(rows.xc), rows.uv, atol=1e-6)
    matched = {tuple(p) for p in tracks.uv[fit_part]}
    assert all(tuple(p) in matched for p in rows.uv)
    col, row = np.floor(rows.uv).astype(int).T
    np.testing.assert_allclose(np.linalg.norm(rows.xc, axis=1), ranges[row, col], rtol=0.05)
    assert rows.smoothed.shape == (len(rows), len(NORMAL_SCALES), 3)
    # without tracks: the surface points only
    plain = SurfaceObserver.of(*read_mesh(survey.mesh), views, n_points=4000)
    assert not plain(item.stem, read_image(item.image), ranges).scoring.any()


def test_a_track_score_that_cannot_be_had_leaves_every_candidate_to_the_points(
        observed, rig, monkeypatch):
    """A NaN on the tracks (too few of them with two usable views, or no spread) does not
    stop the search at the finest: the fit's points score every candidate instead."""
    import seacolour.multiview as mv

    obs, world = observed
    rng = np.random.default_rng(5)
    k = len(NORMAL_SCALES)
    noisy = _candidates(obs, [world + rng.normal(0, e, world.shape)
                              for e in (0.35, 0.15, 0.02, *[0.1] * (k - 3))])
    tracked = replace(noisy, scoring=_scoring(obs))
    monkeypatch.setattr(mv, "_tracks_index", lambda *args: float("nan"))
    fit = _fit(tracked, rig)
    assert fit.normal_smoothing == NORMAL_SCALES[2], fit.notes
    assert "(disagreement " in fit.notes["normals"] and "nan" not in fit.notes["normals"]


def test_the_tracks_noisy_mesh_warning_compares_in_scale():
    """The tracks' index is a variance ratio: an 8% lower index is a 4% better agreement."""
    from seacolour.multiview import _normals_notes

    tracks = Observations(np.arange(3), np.zeros((3, 2)), np.ones((3, 3)), np.ones((3, 3)),
                          np.ones((3, 3), np.float32))
    tried = dict(zip(NORMAL_SCALES, np.log([0.10, 0.099, 0.098, 0.095, 0.092]), strict=True))
    notes = _normals_notes(NORMAL_SCALES[-1], tried, tracks)
    assert "(the views agree 4.1% better than with the finest)" in notes["normals_warning"]
    assert "(inconsistency on 3 SfM tracks 0.1000 at 1%, " in notes["normals"]
