"""The root of the errors seacolour raises for bad input.

Every error the library raises on purpose for an input that breaks the contract (a file, a
folder, an argument) derives from :class:`SeacolourError`, itself a :class:`ValueError` so
that callers catching ``ValueError`` keep working. The command line reports these as one
line; anything else is a bug or an environment failure, and ``-v`` shows its traceback.
"""

from __future__ import annotations

__all__ = ["SeacolourError", "is_input_error"]


class SeacolourError(ValueError):
    """Bad input: a file, folder or argument that breaks the contract; the message names it."""


def is_input_error(exc: BaseException) -> bool:
    """Whether ``exc`` reports bad input on purpose (rather than a bug).

    True for :class:`SeacolourError`, for any exception class defined in the ``seacolour``
    package (its own ``ValueError`` and ``OSError`` subclasses), and for ``OSError`` (a file
    that cannot be read or written). A bare ``ValueError``, ``TypeError``, ... may come from
    numpy or a bug: not an input error.
    """
    if isinstance(exc, SeacolourError | OSError):
        return True
    return type(exc).__module__.split(".")[0] == "seacolour"
