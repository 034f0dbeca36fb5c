"""Survey I/O: the survey folder contract, image and range-map readers and writers."""

from seacolour.survey.contract import Survey, SurveyItem, discover_survey, load_item
from seacolour.survey.io import (
    ImageOptions,
    SurveyError,
    UnreadableFileError,
    read_image,
    read_range,
    write_float_tiff,
    write_image,
    write_range,
)

__all__ = [
    "ImageOptions",
    "Survey",
    "SurveyError",
    "SurveyItem",
    "UnreadableFileError",
    "discover_survey",
    "load_item",
    "read_image",
    "read_range",
    "write_float_tiff",
    "write_image",
    "write_range",
]
