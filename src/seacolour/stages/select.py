"""``--mode auto``: score every applicable mode on held-out SfM tracks, keep the best.

Each candidate corrects up to :data:`MAX_SCORE_IMAGES` images; the inconsistency of the
held-out tracks and the image structure kept decide (:mod:`seacolour.selection`).
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from seacolour.correct import CorrectionParams, correct_image
from seacolour.correspondence import (
    Tracks,
    TrackSamples,
    sample_box,
    structure_kept,
    track_inconsistency,
)
from seacolour.modes import MODES
from seacolour.progress import Progress
from seacolour.scheduler import Scheduler
from seacolour.selection import CandidateScore, choose_mode, unscored_choice
from seacolour.stages.common import _camera_rays, _cameras, _load
from seacolour.survey import ImageOptions, Survey

log = logging.getLogger(__name__)


MAX_SCORE_IMAGES = 60  # images corrected per candidate to score --mode auto


def _select_mode(found: Survey, params: CorrectionParams, tracks: Tracks | None,
                 not_applicable: dict[str, str], options: ImageOptions | None,
                 size: tuple[int, int], scheduler: Scheduler, strict: bool, seed: int,
                 progress: Progress | None) -> CorrectionParams:
    """``--mode auto``: score every applicable mode on held-out tracks, keep the best."""
    modes = [m for m in MODES if m not in not_applicable]
    if tracks is None:
        chosen = unscored_choice(modes)
        log.warning("--mode auto: no SfM tracks to score the modes on; using %r unverified",
                    chosen)
        return _with_selection(params.with_mode(chosen), {
            "chosen": chosen, "scored": False, "not_applicable": not_applicable,
            "why": "no SfM tracks (sfm/ with points3D) to score on"})
    scored_items = [item for item in found.items
                    if len(tracks.in_image(item.image.name, "held_out"))]
    if len(scored_items) > MAX_SCORE_IMAGES:
        pick = np.random.default_rng(seed).choice(len(scored_items), MAX_SCORE_IMAGES,
                                                  replace=False)
        scored_items = [scored_items[i] for i in sorted(pick)]
    candidates = {m: params.with_mode(m) for m in modes}
    cameras = _cameras(found) if any(MODES[m].needs_geometry for m in candidates) else {}
    rays = _camera_rays(cameras)
    jobs = [(item, cameras.get(item.stem)) for item in scored_items]
    results = scheduler.map(_score_job, jobs,
                            shared=(tracks, candidates, options, size, strict, rays),
                            progress=progress)
    samples = {name: TrackSamples.zeros(tracks.n_points) for name in ("raw", *candidates)}
    structure: dict[str, list[float]] = {name: [] for name in candidates}
    for result in results:
        if result is None:
            continue
        points, values, kept = result
        for name, sampled in values.items():
            samples[name].stats.add(points, sampled)
        for name, value in kept.items():
            structure[name].append(value)
    scores = {name: _score(samples[name], tracks, structure.get(name))
              for name in ("raw", *candidates)}
    raw = scores.pop("raw")
    selection = choose_mode(raw, scores)
    record = {"chosen": selection.chosen, "scored": True, "beats_raw": selection.beats_raw,
              "raw": raw.to_dict(), "candidates": {k: v.to_dict() for k, v in scores.items()},
              "not_chosen": selection.reasons, "not_applicable": not_applicable,
              "images_scored": len(scored_items), "held_out_tracks": int(tracks.held_out.sum())}
    chosen = params.with_mode(selection.chosen)
    if not selection.beats_raw:
        # Not even exposure normalisation beats the raw images: write them as they are.
        log.warning("no mode beats the raw images on held-out correspondences (raw %.4f, "
                    "%s); writing the raw images (mode 'none' without exposure "
                    "normalisation)",
                    raw.held_out["mean"] if raw.held_out else float("nan"),
                    ", ".join(f"{k} {v.held_out['mean']:.4f}" for k, v in scores.items()
                              if v.held_out) or "none scored")
        chosen = dataclasses.replace(chosen, exposure=None)
        record["exposure_dropped"] = True
    else:
        log.info("--mode auto chose %r", selection.chosen)
    return _with_selection(chosen, record)


def _with_selection(params: CorrectionParams, selection: dict) -> CorrectionParams:
    """``params`` with its ``selection`` record replaced."""
    return dataclasses.replace(params, selection=selection)


def _score(samples: TrackSamples, tracks: Tracks, structure: list[float] | None
           ) -> CandidateScore:
    kept = float(np.median(structure)) if structure else 1.0
    try:
        index, _ = track_inconsistency(samples, mask=tracks.held_out)
    except ValueError as exc:
        return CandidateScore(None, kept, str(exc))
    if not np.isfinite(index["mean"]):
        return CandidateScore(None, kept, "no held-out track seen twice")
    return CandidateScore(index, kept)


def _score_job(job: tuple, tracks: Tracks, candidates: dict[str, CorrectionParams],
               options: ImageOptions | None, size: tuple[int, int], strict: bool,
               rays: dict) -> tuple | None:
    """One image: raw and every candidate's correction sampled at its held-out tracks."""
    item, camera = job
    loaded = _load(item, options, size, strict)
    if isinstance(loaded, str):
        return None
    image, ranges = loaded
    obs = tracks.in_image(item.image.name, "held_out")
    uv = tracks.uv[obs]
    raw, inside = sample_box(image, uv)
    values = {"raw": raw[inside]}
    kept = {}
    for name, params in candidates.items():
        corrected = correct_image(image, ranges, params, rays=rays.get(camera),
                                  gain=params.gain(item.stem), stem=item.stem)
        values[name] = sample_box(corrected, uv)[0][inside]
        kept[name] = structure_kept(image, corrected)
    return tracks.point[obs[inside]], values, kept
