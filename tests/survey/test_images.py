"""The one image-set loader that evaluate, texture and consistency share (issue #15)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from seacolour.survey.errors import SurveyError
from seacolour.survey.images import SurveyImages, image_stem
from seacolour.survey.io import write_range


def test_views_are_matched_by_stem_and_loaded_checked(small_sim):
    images = SurveyImages.open(small_sim.survey, small_sim.survey / "images")
    assert [v.stem for v in images.views] == sorted(images.images)
    view = images.views[0]
    image, ranges = images(view)
    assert image.shape == (view.camera.height, view.camera.width, 3)
    assert ranges.shape == image.shape[:2] and np.isfinite(ranges).any()


def test_views_without_a_range_map_stay_only_when_asked(survey):
    gone = sorted((survey / "ranges").iterdir())[0]
    gone.unlink()
    kept = SurveyImages.open(survey, survey / "images", need_ranges=False,
                             ranges_dir=survey / "ranges")
    assert gone.stem in {v.stem for v in kept.views}
    assert kept.load_ranges(next(v for v in kept.views if v.stem == gone.stem)) is None
    textured = SurveyImages.open(survey, survey / "images")
    assert gone.stem not in {v.stem for v in textured.views}
    assert len(textured.views) == len(kept.views) - 1


def test_no_range_map_at_all_is_refused_for_texturing(survey):
    shutil.rmtree(survey / "ranges")
    with pytest.raises(SurveyError, match="no range map for any image"):
        SurveyImages.open(survey, survey / "images")
    assert len(SurveyImages.open(survey, survey / "images", need_ranges=False).views) == 6


def test_a_survey_without_poses_names_what_needs_them(survey):
    shutil.rmtree(survey / "sfm")
    with pytest.raises(SurveyError, match="evaluation needs the camera poses"):
        SurveyImages.open(survey, survey / "images", purpose="evaluation")


def test_a_range_map_of_the_wrong_size_names_the_file(survey):
    images = SurveyImages.open(survey, survey / "images")
    view = images.views[0]
    path = images.ranges[view.stem]
    write_range(path, np.ones((3, 5), np.float32))
    with pytest.raises(SurveyError, match=f"{path.name}: range map is 5x3"):
        images.load_ranges(view)


@pytest.mark.parametrize(("name", "stem"), [
    ("cam0/img_0001.png", "img_0001"),
    ("cam0\\img_0001.JPG", "img_0001"),
    ("PR_20101027_233023_464_LC16", "PR_20101027_233023_464_LC16"),  # a Metashape label
    ("img.0001", "img.0001"),  # not an image suffix: kept
])
def test_image_stem(name, stem):
    assert image_stem(name) == stem
