"""Resumable per-image stages: a small job journal beside their outputs.

``correct`` and ``ranges`` write one output per image, each atomically (temporary file,
then rename), so after an interruption every output on disk is complete. The journal
records *which job* made them: a fingerprint of everything the outputs depend on (the
model or mesh file's digest, formats, options, the image list). A rerun with the same
fingerprint keeps the outputs already there and makes the missing ones; any other job
refuses to touch existing outputs unless told to overwrite them. The journal is JSON:
``{"job": <fingerprint>, "complete": bool, "skipped": [messages]}``.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from seacolour.errors import SeacolourError
from seacolour.survey.io import TEMP_PREFIX, write_bytes_atomic

__all__ = ["Journal", "file_digest", "fingerprint", "read_skipped", "remove_temporaries"]


def file_digest(path: str | os.PathLike) -> str:
    """SHA-256 of a file's bytes (hex)."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def fingerprint(job: dict) -> str:
    """SHA-256 of a JSON-able description of a job (keys sorted)."""
    return hashlib.sha256(json.dumps(job, sort_keys=True, default=str).encode()).hexdigest()


@dataclass
class Journal:
    """The journal of one per-image job; build with :meth:`begin`.

    Attributes
    ----------
    path : Path
        The journal file.
    job : str
        The job's fingerprint.
    done : set of Path
        Outputs a previous run of the same job finished (kept, not redone).
    """

    path: Path
    job: str
    done: set[Path] = field(default_factory=set)

    @classmethod
    def begin(cls, path: str | os.PathLike, job: str, targets: Sequence[Path],
              existing: Sequence[Path], overwrite: bool) -> Journal:
        """Start (or resume) a job whose outputs are ``targets``.

        Parameters
        ----------
        path : path-like
            The journal file.
        job : str
            The job's :func:`fingerprint`.
        targets : sequence of Path
            The outputs the job makes, one per image.
        existing : sequence of Path
            Files already there that the job would replace (targets or, for range maps,
            the same stem with another suffix).
        overwrite : bool
            Redo every output.

        Raises
        ------
        ValueError
            Existing outputs of another (or an unknown) job, without ``overwrite``.
        """
        path = Path(path)
        journal = cls(path, job)
        if existing and not overwrite:
            if journal._previous_job() != job:
                raise SeacolourError(
                    f"{existing[0]} exists ({len(existing)} outputs would be replaced) and was "
                    "not made by this same job; pass overwrite=True (--overwrite) to replace "
                    "them")
            journal.done = {t for t in targets if t.exists()}
            remove_temporaries({t.parent for t in targets})
        journal._write(complete=False, skipped=[])
        return journal

    def finish(self, skipped: Sequence[str] = ()) -> None:
        """Mark the job complete, recording the messages of the inputs it skipped."""
        self._write(complete=True, skipped=list(skipped))

    def _previous_job(self) -> str | None:
        try:
            return json.loads(self.path.read_text()).get("job")
        except (OSError, ValueError, AttributeError):
            return None

    def _write(self, complete: bool, skipped: list[str]) -> None:
        record = {"job": self.job, "complete": complete, "skipped": skipped}
        write_bytes_atomic(self.path, (json.dumps(record, indent=2) + "\n").encode())


def read_skipped(path: str | os.PathLike) -> list[str]:
    """The skipped-input messages of a journal (empty when there is none)."""
    try:
        return list(json.loads(Path(path).read_text()).get("skipped", []))
    except (OSError, ValueError, AttributeError, TypeError):
        return []


def remove_temporaries(folders: set[Path]) -> None:
    """Delete the temporary files an interrupted atomic write left.

    Only ours (:data:`seacolour.survey.io.TEMP_PREFIX`): a user's ``.notes.tmp.txt`` in
    the output folder is not a temporary of this program and stays.
    """
    for folder in folders:
        for tmp in folder.glob(f"{TEMP_PREFIX}*"):
            if tmp.is_file() and not tmp.is_symlink():
                tmp.unlink(missing_ok=True)
