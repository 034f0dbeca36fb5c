"""``--mode auto``: keep the correction that is most consistent on correspondences no fit saw.

Every applicable mode is fitted; each then corrects the images that hold **held-out** SfM
tracks (a fixed, seeded part that no fit uses, :func:`seacolour.correspondence.split_tracks`)
and is scored by the tracks' inconsistency and by how much image structure it keeps
(:func:`seacolour.correspondence.structure_kept`). :func:`choose_mode` keeps the lowest
inconsistency among the candidates that keep structure, and falls back to mode ``"none"``
when no candidate beats the raw images (the pipeline then also drops the exposure
normalisation, which did not beat them either, and writes the raw images): a correction
that makes a survey less consistent than doing nothing is never the default.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

from seacolour.correspondence import STRUCTURE_FLOOR
from seacolour.errors import SeacolourError

__all__ = ["CandidateScore", "choose_mode", "unscored_choice"]

FALLBACK = "none"
"""The mode kept when no candidate beats the raw images (exposure normalisation only)."""
UNSCORED = ("attenuation", "pixel")
"""The modes ``--mode auto`` keeps unverified, without tracks to score on: the first
applicable one (the per-pixel grey world applies to every survey)."""


def unscored_choice(applicable: Iterable[str]) -> str:
    """The first of :data:`UNSCORED` among the ``applicable`` modes.

    >>> unscored_choice(["none", "greyworld", "pixel"])
    'pixel'
    """
    applicable = set(applicable)
    for name in UNSCORED:
        if name in applicable:
            return name
    raise SeacolourError(f"none of the modes {', '.join(UNSCORED)} applies")


@dataclass(frozen=True)
class CandidateScore:
    """How one image set scored on the held-out tracks.

    Attributes
    ----------
    held_out : dict or None
        ``{"R", "G", "B", "mean"}`` inconsistency on the held-out tracks; None when the set
        could not be scored (``problem`` says why).
    structure : float
        Median over the scored images of :func:`~seacolour.correspondence.structure_kept`.
    problem : str or None
        Why the set cannot be scored (e.g. a constant image), else None.
    """

    held_out: dict | None
    structure: float
    problem: str | None = None

    def to_dict(self) -> dict:
        return {"held_out": self.held_out, "structure": self.structure,
                "problem": self.problem}


@dataclass(frozen=True)
class Selection:
    """What :func:`choose_mode` decided and why."""

    chosen: str
    beats_raw: bool
    reasons: dict[str, str] = field(default_factory=dict)


def choose_mode(raw: CandidateScore, candidates: dict[str, CandidateScore], *,
                structure_floor: float = STRUCTURE_FLOOR) -> Selection:
    """Pick the candidate with the lowest held-out inconsistency that keeps structure.

    Parameters
    ----------
    raw : CandidateScore
        The raw images' score (what doing nothing gives).
    candidates : dict
        Mode -> its score. Must contain ``"none"`` (exposure only), the fallback.
    structure_floor : float
        Least median structure a candidate must keep.

    Returns
    -------
    Selection
        The mode, whether it beats the raw images, and for every other candidate the reason
        it was not chosen.

    Examples
    --------
    >>> raw = CandidateScore({"mean": 0.30}, 1.0)
    >>> picks = {"none": CandidateScore({"mean": 0.28}, 1.0),
    ...          "pixel": CandidateScore({"mean": 0.20}, 0.95),
    ...          "attenuation": CandidateScore({"mean": 0.10}, 0.40)}
    >>> choice = choose_mode(raw, picks)
    >>> choice.chosen, choice.beats_raw
    ('pixel', True)
    >>> choice.reasons["attenuation"]
    'keeps too little image structure (0.40 < 0.85)'
    """
    if FALLBACK not in candidates:
        raise SeacolourError(f"candidates must include {FALLBACK!r} (exposure only)")
    reasons: dict[str, str] = {}
    usable: dict[str, float] = {}
    for mode, score in candidates.items():
        if score.problem is not None or score.held_out is None:
            reasons[mode] = f"cannot be scored: {score.problem}"
        elif score.structure < structure_floor:
            reasons[mode] = (f"keeps too little image structure ({score.structure:.2f} < "
                             f"{structure_floor:.2f})")
        else:
            usable[mode] = float(score.held_out["mean"])
    raw_index = None if raw.held_out is None else float(raw.held_out["mean"])
    best = min(usable, key=lambda m: (usable[m], m)) if usable else None
    if best is None or raw_index is None or usable[best] >= raw_index:
        chosen = FALLBACK
        beats = bool(best is not None and raw_index is not None
                     and FALLBACK in usable and usable[FALLBACK] < raw_index)
    else:
        chosen, beats = best, True
    for mode, value in usable.items():
        if mode != chosen:
            reasons[mode] = (f"held-out inconsistency {value:.4f}"
                             + (f" (chosen: {usable[chosen]:.4f})" if chosen in usable else "")
                             + ("" if raw_index is None or value < raw_index
                                else f", not below raw {raw_index:.4f}"))
    return Selection(chosen, beats, reasons)
