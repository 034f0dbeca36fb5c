"""Argument checks shared by the library's entry points (scikit-image ``_shared/utils`` style).

Each check raises :class:`~seacolour.errors.SeacolourError` with a one-line message naming the
argument, and returns the value normalised (a numpy integer as ``int``, a target as
floats), so that every public function reports a bad argument in the same words.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from seacolour.errors import SeacolourError

__all__ = ["check_choice", "check_int", "check_int_between", "check_new_file", "check_new_files",
           "check_positive_int", "check_positive_number", "check_target"]


def check_int(name: str, value: object, low: int) -> int:
    """``value`` as an ``int`` if it is an integer (not a bool) of at least ``low``.

    >>> check_int("bins", np.int64(4), 1)
    4
    """
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise SeacolourError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


def check_int_between(name: str, value: object, low: int, high: int) -> int:
    """``value`` as an ``int`` if it is an integer (not a bool) from ``low`` to ``high``.

    >>> check_int_between("max_views", 8, 1, 255)
    8
    """
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) \
            or not low <= value <= high:
        raise SeacolourError(f"{name} must be an integer from {low} to {high}, got {value!r}")
    return int(value)


def check_positive_number(name: str, value: object) -> float:
    """``value`` as a ``float`` if it is a finite number > 0.

    >>> check_positive_number("scale", "2.5")
    2.5
    """
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise SeacolourError(f"{name} must be a positive number, got {value!r}") from None
    if not math.isfinite(number) or number <= 0:
        raise SeacolourError(f"{name} must be a positive number, got {value!r}")
    return number


def check_positive_int(name: str, value: object) -> int:
    """``value`` as an ``int`` if it is an integer (not a bool) of at least 1."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise SeacolourError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def check_choice(name: str, value: object, choices: Iterable[str]) -> str:
    """``value`` if it is one of ``choices`` (a tuple, or a mapping's keys).

    >>> check_choice("exposure", "off", ("auto", "off"))
    'off'
    """
    if value not in choices:
        raise SeacolourError(f"{name} must be one of {', '.join(choices)}, got {value!r}")
    return value  # type: ignore[return-value]


def check_new_file(path: str | os.PathLike, overwrite: bool) -> None:
    """Refuse to replace an existing ``path`` unless ``overwrite``."""
    if Path(path).exists() and not overwrite:
        raise SeacolourError(f"{path} exists; pass overwrite=True (--overwrite) to replace it")


def check_new_files(paths: Iterable[str | os.PathLike], overwrite: bool) -> None:
    """Refuse to replace any existing one of ``paths`` unless ``overwrite`` (naming it)."""
    for path in paths:
        check_new_file(path, overwrite)


def check_target(target_mean: float, target_std: float) -> tuple[float, float]:
    """The target mean and standard deviation as floats: a finite mean, a finite std > 0."""
    try:
        mean, std = float(target_mean), float(target_std)
    except (TypeError, ValueError):
        raise SeacolourError(f"target_mean and target_std must be numbers, got "
                             f"{target_mean!r}, {target_std!r}") from None
    if not math.isfinite(mean):
        raise SeacolourError(f"target_mean must be finite, got {target_mean!r}")
    if not (math.isfinite(std) and std > 0):
        raise SeacolourError(f"target_std must be finite and > 0, got {target_std!r}")
    return mean, std
