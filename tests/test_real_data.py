"""The real public-domain set ../shared/data/whitepoint-rov end to end (sfm, then run)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from seacolour.cli import app

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "whitepoint-rov"

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not (DATA / "images").is_dir(),
                                 reason=f"real data set not found at {DATA}")]


def _edge_step(raw: np.ndarray, corrected: np.ndarray, known: np.ndarray) -> float:
    """How much more the corrected image's level changes along the edge of the known range
    map than the raw image's (each relative to its own mean change): about 1 without a
    seam there. Level, not texture: the grey images are blurred (sigma 2 px) first."""
    edge = cv2.dilate(known, np.ones((3, 3))) != cv2.erode(known, np.ones((3, 3)))
    edge[:2] = edge[-2:] = False
    edge[:, :2] = edge[:, -2:] = False

    def gradient(image: np.ndarray) -> np.ndarray:
        grey = cv2.GaussianBlur(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float32),
                                (0, 0), 2)
        return np.hypot(cv2.Sobel(grey, cv2.CV_32F, 1, 0), cv2.Sobel(grey, cv2.CV_32F, 0, 1))

    g_raw, g_corrected = gradient(raw), gradient(corrected)
    return float((g_corrected[edge].mean() / g_corrected.mean())
                 / (g_raw[edge].mean() / g_raw.mean()))


def test_whitepoint_sfm_then_run_with_defaults(tmp_path):
    from typer.testing import CliRunner

    survey = tmp_path / "wp"
    shutil.copytree(DATA / "images", survey / "images")
    for path in (survey / "images").iterdir():
        path.chmod(0o644)
    runner = CliRunner()
    done = runner.invoke(app, ["-q", "sfm", str(survey)])
    assert done.exit_code == 0, done.output
    assert "20 of 20 images registered" in done.output
    done = runner.invoke(app, ["-q", "run", str(survey), "--out", str(tmp_path / "run"),
                               "--no-report"])
    assert done.exit_code == 0, done.output
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    model_sets = [name for name in metrics if name != "raw"]
    assert len(model_sets) == 1
    chosen = metrics[model_sets[0]]
    # held-out correspondences: below the raw images; image structure kept
    assert chosen["held_out_index"]["mean"] < metrics["raw"]["held_out_index"]["mean"]
    assert chosen["structure_kept"] >= 0.85
    # the assumptions that do not hold, said with their numbers
    from seacolour.model import load_model

    model = load_model(tmp_path / "run" / "model.npz")
    notes = " ".join(model.survey["assumptions"])
    assert "only 20 images per pixel" in notes
    # Sunlit, no strobes; 20 frames from one altitude cannot show it (the fall-off moved
    # from d^-1.2 to past d^-1.75 between SfM runs, +/- 1): said so with its error, and
    # neither strobes nor an auto-exposure claimed from it
    assert model.exposure.lighting_evidence in ("none", "unclear"), model.exposure.fall_off
    assert "+/-" in notes and "fits sunlight only" in notes
    assert "auto-exposure?" not in notes
    # multiview's normals: their smoothing chosen on the fit part of the SfM tracks (the
    # held-out part scored the modes above), every candidate's number in the note
    normals = model.multiview.notes["normals"]
    assert "SfM tracks" in normals and " at 1%, " in normals, normals
    # the paper's b: the tracks' and grey world's, combined by their errors (which the model
    # records); a channel where the tracks weigh less than half is named in the notes, and
    # so is one that neither pins
    tracks = model.fit.options["b_tracks"]
    for ch, (weight, used) in enumerate(zip(tracks["weight"], model.fit.options.get(
            "b_known") or [None] * 3, strict=True)):
        assert 0.0 <= weight <= 1.0
        if used is not None and tracks["grey_world_b"][ch] is not None:
            expected = weight * tracks["b"][ch] + (1 - weight) * tracks["grey_world_b"][ch]
            assert used == pytest.approx(expected)
        if weight < 0.5 and tracks["grey_world_b"][ch] is not None:
            assert f"{'RGB'[ch]} +/- " in notes and "less well than per-range grey" in notes
        elif weight < 0.5:  # grey world fell back too
            assert f"{'RGB'[ch]} (tracks " in notes and "neither the SfM tracks" in notes
    # No seam along the mesh's edge (the range map stops short of most frames' borders):
    # the correction runs on past it. With the per-pixel correction beyond it the level
    # changed there 1.8x as much as in the raw frames (median of 20); now 0.96x.
    from seacolour.survey import read_range

    steps = []
    for source in sorted((survey / "images").iterdir()):
        ranges = read_range(survey / "ranges" / f"{source.stem}.tif")
        known = (np.isfinite(ranges) & (ranges > 0)).astype(np.uint8)
        if 0 < known.mean() < 1:
            steps.append(_edge_step(cv2.imread(str(source)),
                                    cv2.imread(str(tmp_path / "run" / "images" / source.name)),
                                    known))
    assert len(steps) >= 5 and np.median(steps) < 1.25, steps
    # JPEG in, JPEG out: same names, size and 8-bit sRGB encoding
    for source in sorted((survey / "images").iterdir()):
        out = tmp_path / "run" / "images" / source.name
        assert out.is_file()
        assert cv2.imread(str(out)).shape == cv2.imread(str(source)).shape
