"""The errors of the survey layer: a file or folder that breaks the contract, a failed write.

Kept apart from :mod:`seacolour.survey.io` so that the modules below it (the metadata of
:mod:`seacolour.survey.encoding`) can raise them without importing the readers; import them
from :mod:`seacolour.survey` or :mod:`seacolour.survey.io` as before.
"""

from __future__ import annotations

from seacolour.errors import SeacolourError

__all__ = ["SurveyError", "UnreadableFileError", "WriteError"]


class SurveyError(SeacolourError):
    """A survey file or folder that breaks the contract; the message names the path."""


class WriteError(OSError):
    """A write that failed (disk full, no permission, ...); the message names the path.

    Built as ``WriteError(errno, "PATH: what failed (reason)")``: ``errno`` is kept for
    callers, and ``str()`` is the message alone, without the ``[Errno N]`` prefix.
    """

    def __str__(self) -> str:
        return str(self.strerror) if self.strerror else super().__str__()


class UnreadableFileError(SurveyError):
    """A file that cannot be decoded at all: corrupt, truncated, empty or unreadable.

    Survey-wide passes may skip such an image (with a warning) where a file that decodes
    but breaks the contract (wrong size, dtype, channels) is always an error.
    """
