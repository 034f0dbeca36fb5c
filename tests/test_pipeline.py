"""The fit / correct / run stages on simulated surveys with known ground truth."""

import hashlib
from pathlib import Path

import numpy as np
import pytest

from seacolour.correct import MODES
from seacolour.model import load_model
from seacolour.pipeline import correct_survey, fit_survey, run_survey, sample_items
from seacolour.simulate import simulate_survey
from seacolour.survey import discover_survey, read_image


def _digest(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def survey(sim_survey, tmp_path_factory):
    return sim_survey.survey


def test_fit_then_correct_greyworld_hits_the_target(survey, tmp_path):
    # The paper's target (the default is now the survey's own level and contrast), on the
    # raw images (no exposure normalisation), so Eq. 13-14's numbers hold.
    model = fit_survey(survey, mode="greyworld", out=tmp_path / "m.npz", sample=None,
                       target_mean=0.5, target_std=0.16, exposure="off")
    written = correct_survey(survey, model, tmp_path / "out").written
    assert [p.stem for p in written] == [i.stem for i in discover_survey(survey).items]
    pixels = np.concatenate([read_image(p).reshape(-1, 3) for p in written])
    # Eq. 13-14 over the whole survey: mean 0.5 and std 0.16 per channel (up to clipping)
    np.testing.assert_allclose(pixels.mean(0), 0.5, atol=0.01)
    np.testing.assert_allclose(pixels.std(0), 0.16, atol=0.01)


@pytest.mark.slow
def test_inputs_untouched_and_outputs_refused_without_overwrite(survey, tmp_path):
    before = _digest(survey)
    model = fit_survey(survey, mode="pixel", out=tmp_path / "m.npz", grid=8)
    with pytest.raises(ValueError, match="m.npz exists; pass overwrite=True"):
        fit_survey(survey, mode="pixel", out=tmp_path / "m.npz")
    correct_survey(survey, model, tmp_path / "out", fmt="jpg8")
    first = {p: p.stat().st_mtime_ns for p in (tmp_path / "out").glob("*.jpg")}
    # The same job again keeps what is there (a resume with nothing left to do) ...
    again = correct_survey(survey, model, tmp_path / "out", fmt="jpg8")
    assert {p: p.stat().st_mtime_ns for p in again.written} == first
    # ... but another job's outputs are never replaced without overwrite.
    other = fit_survey(survey, mode="greyworld", out=tmp_path / "g.npz")
    with pytest.raises(ValueError, match=r"\.jpg exists \(24 outputs would be replaced\) "
                                         "and was not made by this same job"):
        correct_survey(survey, other, tmp_path / "out", fmt="jpg8")
    correct_survey(survey, other, tmp_path / "out", fmt="jpg8", overwrite=True)
    with pytest.raises(ValueError, match="refusing to write corrected images into an input"):
        correct_survey(survey, model, survey / "images", overwrite=True)
    assert _digest(survey) == before
    names = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert names[0] == ".seacolour-correct.json"  # the job journal, nothing else
    assert [Path(n).suffix for n in names[1:]] == [".jpg"] * 24


@pytest.mark.slow
def test_unreadable_images_are_skipped_counted_and_strict_refuses(survey, tmp_path):
    import shutil

    from seacolour.journal import read_skipped
    from seacolour.pipeline import JOURNAL
    from seacolour.survey import UnreadableFileError

    copy = tmp_path / "s"
    shutil.copytree(survey, copy)
    bad = copy / "images" / "img_0011.png"
    bad.write_bytes(bad.read_bytes()[:500])
    with pytest.raises(UnreadableFileError, match=r"img_0011\.png: corrupt or truncated PNG"):
        fit_survey(copy, out=tmp_path / "strict.npz", grid=8, sample=None, strict=True)
    assert not (tmp_path / "strict.npz").exists()
    params = load_model(fit_survey(copy, out=tmp_path / "m.npz", grid=8, sample=None))
    assert params.survey["images_used"] == 23 and params.samples["images"] == 23
    assert params.survey["skipped"] == [f"{bad}: corrupt or truncated PNG"]
    result = correct_survey(copy, tmp_path / "m.npz", tmp_path / "out")
    assert len(result.written) == 23 and not (tmp_path / "out" / "img_0011.png").exists()
    assert result.skipped == read_skipped(tmp_path / "out" / JOURNAL) == params.survey["skipped"]


@pytest.mark.slow
def test_default_model_location_and_survey_description(survey, tmp_path):
    import shutil

    copy = tmp_path / "s"
    shutil.copytree(survey, copy)
    path = fit_survey(copy, grid=8, sample=10, seed=3)
    assert path == copy / "seacolour" / "model.npz"
    params = load_model(path)
    assert params.survey["images"] == 24 and params.survey["images_used"] == 10
    # The default mode is "auto": it picks one of the modes and records why.
    assert params.samples["images"] == 10 and params.mode in MODES
    assert params.selection


@pytest.mark.slow
def test_statistics_do_not_depend_on_the_number_of_threads(survey, tmp_path):
    one = load_model(fit_survey(survey, out=tmp_path / "1.npz", grid=8, workers=1))
    two = load_model(fit_survey(survey, out=tmp_path / "2.npz", grid=8, workers=2))
    np.testing.assert_allclose(one.pixel_mean, two.pixel_mean, rtol=1e-6)
    np.testing.assert_array_equal(one.fit.reason, two.fit.reason)
    # a*, b and c trade off against each other, so compare the fitted curves mu(d) (Eq. 21)
    d = 0.5 * (one.fit.edges[0] + one.fit.edges[-1])
    curve = [p.fit.a_star * np.exp(-p.fit.b * d) + p.fit.c for p in (one, two)]
    np.testing.assert_allclose(curve[0], curve[1], rtol=1e-4, atol=1e-6)


def test_model_for_another_image_size_is_refused(survey, tmp_path):
    other = simulate_survey(tmp_path / "small", n_images=4, size=(80, 60), seed=1)
    model = fit_survey(other.survey, mode="pixel", out=tmp_path / "m.npz")
    with pytest.raises(ValueError, match=r"m\.npz.*80x60.*160x120"):
        correct_survey(survey, model, tmp_path / "out")


def test_sample_items_is_seeded_and_ordered(survey):
    items = discover_survey(survey).items
    a, b = sample_items(items, 5, seed=1), sample_items(items, 5, seed=1)
    assert a == b and [i.stem for i in a] == sorted(i.stem for i in a)
    assert sample_items(items, 5, seed=2) != a
    assert sample_items(items, 100, seed=0) == items


def test_bad_arguments_fail_before_any_work(survey, tmp_path):
    with pytest.raises(ValueError, match="mode must be one of"):
        fit_survey(survey, mode="magic", out=tmp_path / "m.npz")
    with pytest.raises(ValueError, match="target_std"):
        fit_survey(survey, target_std=-1, out=tmp_path / "m.npz")
    with pytest.raises(ValueError, match="bins must be an integer >= 1, got 0"):
        fit_survey(survey, bins=0, out=tmp_path / "m.npz")
    assert not (tmp_path / "m.npz").exists()


@pytest.fixture(scope="module")
def acceptance_run(tmp_path_factory):
    """>= 200 images of the default preset: the issue's acceptance survey, at test size."""
    root = tmp_path_factory.mktemp("acceptance")
    sim = simulate_survey(root / "survey", n_images=200, size=(170, 128), seed=0)
    # The paper's setting: its correction, target and no exposure normalisation.
    return run_survey(sim.survey, root / "run", mode="attenuation", compare=True,
                      truth=sim.truth, grid=4, report=False, target_mean=0.5,
                      target_std=0.16, exposure="off")


@pytest.mark.slow
def test_paper_ordering_of_the_corrections(acceptance_run):
    index = {name: m["inconsistency_index"]["mean"]
             for name, m in acceptance_run.metrics.items()}
    assert index["attenuation"] < index["pixel"] < index["greyworld"] < index["raw"]
    assert index["attenuation"] <= 0.5 * index["pixel"]
    r2 = {name: m["albedo_r2"] for name, m in acceptance_run.metrics.items()}
    for channel in "RGB":
        assert r2["attenuation"][channel] > r2["pixel"][channel]


@pytest.mark.slow
def test_run_writes_images_model_and_metrics(acceptance_run):
    import json

    out = acceptance_run.out
    assert acceptance_run.images == out / "images" and len(list(out.glob("images/*.png"))) == 200
    assert {p.name for p in (out / "compare").iterdir()} == {"greyworld", "pixel"}
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) == {"raw", "greyworld", "pixel", "attenuation"}
    assert load_model(acceptance_run.model).mode == "attenuation"
    for image in acceptance_run.images.glob("*.png"):
        assert np.isfinite(read_image(image)).all()
