"""--mode auto, exposure normalisation and the JPEG path through the pipeline."""

from __future__ import annotations

import logging
import shutil

import cv2
import numpy as np
import pytest

from seacolour.model import load_model
from seacolour.pipeline import correct_survey, fit_survey
from seacolour.survey.encoding import read_metadata
from seacolour.survey.io import linear_to_srgb, read_image, write_range


def _copy(survey, dest):
    shutil.copytree(survey, dest)
    return dest


@pytest.mark.slow
def test_auto_keeps_the_best_held_out_mode_and_records_every_score(sim_survey, tmp_path):
    path = fit_survey(sim_survey.survey, mode="auto", out=tmp_path / "m.npz")
    params = load_model(path)
    sel = params.selection
    assert sel["scored"] and sel["chosen"] == params.mode
    scores = {m: s["held_out"]["mean"] for m, s in sel["candidates"].items()
              if s["held_out"] is not None and s["structure"] >= 0.85}
    assert {"none", "greyworld", "pixel", "attenuation", "multiview"} <= set(
        sel["candidates"])
    assert params.mode == min(scores, key=scores.get)
    # on the simulator the range-aware modes beat the raw images by far
    assert scores[params.mode] < 0.5 * sel["raw"]["held_out"]["mean"]
    assert params.mode in ("attenuation", "multiview")
    assert sel["beats_raw"]


@pytest.mark.slow
def test_a_survey_no_mode_can_improve_gets_exposure_only_and_a_warning(
        sim_survey, tmp_path, caplog):
    """Raw images already consistent (the true albedo) and scrambled range maps."""
    import tifffile

    survey = _copy(sim_survey.survey, tmp_path / "s")
    rng = np.random.default_rng(0)
    for image in sorted((survey / "images").iterdir()):
        albedo = tifffile.imread(sim_survey.truth / "albedo" / f"{image.stem}.tif")
        data = np.round(np.clip(albedo, 0, 1)[..., ::-1] * 65535).astype(np.uint16)
        cv2.imwrite(str(image), data)
    for ranges in sorted((survey / "ranges").iterdir()):
        write_range(ranges, rng.uniform(1.0, 4.0, (120, 160)).astype(np.float32))
    with caplog.at_level(logging.WARNING):
        path = fit_survey(survey, mode="auto", out=tmp_path / "m.npz")
    params = load_model(path)
    assert params.mode == "none" and params.exposure is None  # the raw images, unchanged
    assert not params.selection["beats_raw"] and params.selection["exposure_dropped"]
    assert "no mode beats the raw images" in caplog.text
    raw = params.selection["raw"]["held_out"]["mean"]
    for mode in ("pixel", "attenuation"):
        assert params.selection["candidates"][mode]["held_out"]["mean"] > raw


def test_exposure_of_each_frame_is_found_and_undone(sim_survey, tmp_path):
    """Frames scaled by unknown factors (auto-exposure) get the factors back."""
    survey = _copy(sim_survey.survey, tmp_path / "s")
    rng = np.random.default_rng(5)
    factors = {}
    for image in sorted((survey / "images").iterdir()):
        factors[image.stem] = float(np.exp(rng.normal(0, 0.25)))
        raw = cv2.imread(str(image), cv2.IMREAD_UNCHANGED).astype(np.float64)
        cv2.imwrite(str(image), np.clip(raw * factors[image.stem], 0, 65535).astype(np.uint16))
    path = fit_survey(survey, mode="pixel", out=tmp_path / "m.npz")
    exposure = load_model(path).exposure
    assert exposure.source == "correspondences"
    truth = np.array(list(factors.values()))
    truth /= np.exp(np.log(truth).mean())
    found = np.array([exposure.gain(stem) for stem in factors])
    # within 10% once one global factor is removed (measured 7.6%: strobe parallax and
    # Lambertian shading are not among the covariates; clipped highlights aside)
    ratio = found / truth
    assert np.abs(ratio / np.exp(np.log(ratio).mean()) - 1).max() < 0.10


def _exif_blob() -> bytes:
    """A little-endian EXIF APP1 payload: Make "TestCam", Orientation 6."""
    make = b"TestCam\0"
    entries = [(0x010F, 2, len(make), (8 + 2 + 2 * 12 + 4).to_bytes(4, "little")),
               (0x0112, 3, 1, (6).to_bytes(2, "little") + b"\0\0")]
    ifd = len(entries).to_bytes(2, "little") + b"".join(
        tag.to_bytes(2, "little") + kind.to_bytes(2, "little") + count.to_bytes(4, "little")
        + value for tag, kind, count, value in entries) + b"\0\0\0\0"
    return b"Exif\0\0" + b"II*\0" + (8).to_bytes(4, "little") + ifd + make


def _jpeg_with_exif(rgb8: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", rgb8[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
    payload = _exif_blob()
    data = buf.tobytes()
    return data[:2] + b"\xff\xe1" + (len(payload) + 2).to_bytes(2, "big") + payload + data[2:]


def test_jpeg_survey_is_corrected_into_jpegs_with_the_same_size_encoding_and_exif(
        sim_survey, tmp_path):
    survey = _copy(sim_survey.survey, tmp_path / "s")
    for image in sorted((survey / "images").iterdir()):
        linear = read_image(image)
        rgb8 = np.round(linear_to_srgb(np.clip(linear * 4, 0, 1)) * 255).astype(np.uint8)
        (survey / "images" / f"{image.stem}.jpg").write_bytes(_jpeg_with_exif(rgb8))
        image.unlink()
    model = fit_survey(survey, mode="pixel", out=tmp_path / "m.npz")
    result = correct_survey(survey, model, tmp_path / "out")
    assert all(p.suffix == ".jpg" for p in result.written)
    source = survey / "images" / result.written[0].name
    meta, src_meta = read_metadata(result.written[0]), read_metadata(source)
    assert meta.exif == src_meta.exif and meta.make == "TestCam" and meta.orientation == 6
    out = cv2.imread(str(result.written[0]), cv2.IMREAD_UNCHANGED)
    assert out.shape == cv2.imread(str(source), cv2.IMREAD_UNCHANGED).shape
    # sRGB out: the corrected mid-grey sits near the sRGB middle, not the linear one
    corrected = read_image(result.written[0])
    inp = read_image(source)
    assert abs(float(np.median(corrected)) - float(np.median(inp))) < 0.5 * float(
        np.median(inp))
    with pytest.raises(ValueError, match="output_encoding"):
        correct_survey(survey, model, tmp_path / "o2", output_encoding="gamma")


def test_strobe_lighting_from_varying_altitude_is_not_taken_for_exposure(sim_survey, tmp_path):
    """The simulator's exposure is fixed while its altitude varies 1.4-3.3 m."""
    import json

    path = fit_survey(sim_survey.survey, mode="pixel", out=tmp_path / "m.npz")
    exposure = load_model(path).exposure
    params = json.loads((sim_survey.truth / "params.json").read_text())
    altitude = {image["stem"]: image["altitude"] for image in params["images"]}
    stems = list(exposure.gains)
    log_gain = np.log([exposure.gain(s) for s in stems])
    log_altitude = np.log([altitude[s] for s in stems])
    assert exposure.spread < 1.3
    assert abs(np.corrcoef(log_gain, log_altitude)[0, 1]) < 0.5


def test_a_range_map_that_disagrees_with_its_points_stays_out_of_the_range_fit(
        survey_with_a_wrong_range_map, tmp_path, caplog):
    from seacolour.ranges import compute_ranges

    root = survey_with_a_wrong_range_map
    compute_ranges(root)
    with caplog.at_level(logging.WARNING):
        params = load_model(fit_survey(root, mode="attenuation", out=tmp_path / "m.npz"))
    assert params.samples["images"] == 24 and params.samples["images_with_range"] == 23
    assert "left out of the range statistics: img_0007 (30%)" in caplog.text


def test_natural_target_keeps_the_level_and_clips_almost_nothing(sim_survey, tmp_path):
    """Default target: the survey's own level, each mode the contrast of its own result."""
    from seacolour.correct import correct_image
    from seacolour.survey import discover_survey, load_item

    params = load_model(fit_survey(sim_survey.survey, mode="attenuation",
                                   out=tmp_path / "m.npz"))
    assert params.natural
    level = float(np.mean(params.global_mean))
    assert params.target_mean == pytest.approx(level)
    mean, std = params.mode_target()
    # the lighting removed, less contrast is left than the raw survey's
    assert std < params.with_mode("greyworld").mode_target()[1]
    black, means = [], []
    for item in discover_survey(sim_survey.survey).items[::4]:
        image, ranges = load_item(item)
        out = correct_image(image, ranges, params, gain=params.gain(item.stem))
        black.append(float((out <= 0).mean()))
        means.append(float(out.mean()))
    assert np.mean(black) < 0.01 and max(black) < 0.03  # 15% with the raw contrast
    assert np.mean(means) == pytest.approx(level, rel=0.15)


@pytest.mark.slow
def test_an_unrecorded_auto_exposure_that_hides_the_altitude_is_said(sim_survey, tmp_path):
    """Each frame scaled to one mean level, as a camera's auto-exposure does: the frames'
    brightness no longer falls with their range while the tracks' still does, and the fit
    says so with both numbers; the fixed-exposure survey gets no such line."""
    survey = _copy(sim_survey.survey, tmp_path / "s")
    for image in sorted((survey / "images").iterdir()):
        raw = cv2.imread(str(image), cv2.IMREAD_UNCHANGED).astype(np.float64)
        cv2.imwrite(str(image), np.clip(raw * (12000.0 / raw.mean()), 0, 65535).astype(np.uint16))
    notes = {}
    for name, root in (("fixed", sim_survey.survey), ("auto", survey)):
        path = fit_survey(root, mode="pixel", out=tmp_path / f"{name}.npz")
        exposure = load_model(path).exposure
        notes[name] = " ".join(load_model(path).survey["assumptions"])
        assert exposure.range_power > 1.75  # strobe-lit either way
        if name == "fixed":
            assert exposure.frame_power > 0.5 * exposure.range_power
        else:
            assert abs(exposure.frame_power) < 0.5
    assert "auto-exposure" not in notes["fixed"]
    assert "unrecorded auto-exposure?" in notes["auto"]


@pytest.mark.slow
def test_multiview_fits_sunlight_only_where_brightness_does_not_fall_as_strobes_give(
        sim_survey_eq7, tmp_path):
    """Eq. 7 has no strobes: the exposure fit's fall-off is shallower than d^-1.75, so
    ``--lighting auto`` fits the sun term alone and the model says why."""
    from seacolour.exposure import STROBE_POWER

    path = fit_survey(sim_survey_eq7.survey, mode="multiview", out=tmp_path / "m.npz")
    model = load_model(path)
    assert model.exposure.range_power < STROBE_POWER
    assert model.multiview.lighting == "sun"
    assert "sun only, brightness falls with range as d^-" in model.multiview.notes["lighting"]
