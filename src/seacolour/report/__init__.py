"""The ``report`` stage: one static HTML page that summarises a run.

:func:`write_report` reads a run folder (what ``seacolour run`` writes: ``model.npz``,
``metrics.json``, ``images/``, and, when other stages have run, ``plots/``, ``consistency/``
and ``texture/``) and writes ``REPORT/index.html`` with everything it shows beside it in
``REPORT/assets/``::

    REPORT/
      index.html
      assets/report.css, report.js, viewer.js   styles, the before/after sliders, the 3D viewer
      assets/mesh.js                            the mesh of the 3D view (window.SEACOLOUR_MESH)
      assets/plots/*.png, assets/consistency/*.png, assets/examples/*.jpg

The page works from ``file://`` with no server and no network: browsers block ``fetch()`` on
local files, so data travel inline or as scripts that assign globals, never as JSON to load.
"""

from __future__ import annotations

import datetime
import html
import json
import math
import os
import shlex
import string
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from urllib.parse import quote

import numpy as np

import seacolour
from seacolour.checks import check_new_files
from seacolour.consistency import later_pairs
from seacolour.errors import SeacolourError
from seacolour.guard import check_output, check_output_folder, output_lock
from seacolour.journal import read_skipped
from seacolour.layout import (
    REPORT_DIR,
    REPORT_NAME,
    RunLayout,
    SurveyLayout,
    correct_journal,
)
from seacolour.model import load_model, model_summary
from seacolour.modes import MODES
from seacolour.report.mesh import MAX_TRIANGLES, ViewMesh, load_view_mesh, mesh_script
from seacolour.sfm.model import read_model
from seacolour.survey.contract import files_by_stem
from seacolour.survey.io import (
    IMAGE_SUFFIXES,
    ImageOptions,
    SurveyError,
    image_encoding,
    image_size,
    linear_to_srgb,
    read_image,
    write_bytes_atomic,
)

__all__ = ["MAX_TRIANGLES", "REPORT_DIR", "write_report"]

# REPORT_DIR (the default report folder in the run folder) and what a report reads from its
# run folder and never writes over (RunLayout.inputs) are the run folder's layout's.
STATIC_FILES = ("report.css", "report.js", "viewer.js")
KNOWN_PLOTS = {
    "pixel_fits": "Intensity against range at a few pixels over all images, with the model's "
                  "curve μ(d) = a*·exp(−b·d) + c and μ ± 3σ (Eq. 21-22), or the per-pixel "
                  "mean where the fit fell back.",
    "parameter_maps": "The fitted parameters per grid cell and channel, the range samples per "
                      "cell and the fallback reasons.",
    "before_after": "Example images before and after correction.",
    "histograms": "Per-channel intensity histograms of the raw and corrected images.",
    "exposure": "The exposure found per image (EXIF or SfM correspondences); every image is "
                "divided by its own before any correction.",
}
#: Image set -> its caption: the raw images, or each correction mode's own label.
SET_LABELS = {"raw": "raw images", **{name: mode.label for name, mode in MODES.items()}}
CHANNELS = ("R", "G", "B")
EXAMPLES = 3
DISPLAY_WIDTH = 960
_JPEG_QUALITY = 90


@dataclass
class _Page:
    """What the page needs beside it: asset bytes by relative path, and its scripts in order."""

    assets: dict[str, bytes] = field(default_factory=dict)
    scripts: list[str] = field(default_factory=list)


def _e(value: object) -> str:
    return html.escape(str(value), quote=True)


def _src(rel: str) -> str:
    """A relative URL for an asset path (each part percent-encoded)."""
    return _e("/".join(quote(part) for part in rel.split("/")))


def _note(text: str) -> str:
    return f'<p class="note">{text}</p>'


def _fmt(value: object, digits: int = 3) -> str:
    if isinstance(value, bool) or value is None:
        return "–"
    if isinstance(value, int):
        return f"{value:,}"
    if isinstance(value, float):
        if not math.isfinite(value):
            return "–"
        if value != 0 and (abs(value) >= 1e5 or abs(value) < 10 ** -digits):
            return f"{value:.{digits}g}"
        return f"{value:.{digits}f}"
    return _e(value)


# --- inputs -------------------------------------------------------------------------------

def _read_metrics(path: Path) -> dict[str, dict]:
    if not path.is_file():
        raise SeacolourError(f"{path}: no metrics file; the report needs the metrics of "
                             "`seacolour run` (which needs the survey's sfm/ model)")
    try:
        metrics = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise SeacolourError(f"{path}: unreadable metrics file ({exc})") from None
    if not isinstance(metrics, dict) or not metrics or not all(
            isinstance(k, str) and isinstance(v, dict) for k, v in metrics.items()):
        raise SeacolourError(f"{path}: expected an object of image set name -> metrics")
    return metrics


def _png_size(data: bytes) -> tuple[int, int] | None:
    """``(width, height)`` of a complete PNG stream, or ``None`` if it is not one."""
    if (data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR"
            or data[-12:-4] != b"\0\0\0\0IEND"):
        return None
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    return (width, height) if width > 0 and height > 0 else None


def _by_stem(folder: Path) -> dict[str, Path]:
    return files_by_stem(folder, IMAGE_SUFFIXES)[0] if folder.is_dir() else {}


def _survey_root(survey: str | os.PathLike | None, model_survey: dict) -> tuple[Path | None, str]:
    """The survey folder and, when there is none, why."""
    if survey is not None:
        root = Path(survey)
        if not SurveyLayout(root).images.is_dir():
            raise SurveyError(f"{root}: not a survey folder (no images/)")
        return root, ""
    recorded = model_survey.get("root")
    if not recorded:
        return None, "the model does not record its survey folder; pass <code>survey</code>"
    root = Path(recorded)
    if not SurveyLayout(root).images.is_dir():
        return None, (f"the model's survey folder <code>{_e(root)}</code> is not there any more; "
                      "pass <code>survey</code>")
    return root, ""


# --- sections -----------------------------------------------------------------------------

def _section(ident: str, title: str, body: str) -> str:
    return f'<section id="{ident}">\n<h2>{_e(title)}</h2>\n{body}\n</section>'


def _provenance(command: str, run_dir: Path, survey_root: Path | None, date: str,
                summary: dict) -> str:
    rows = [("Command", f"<code>{_e(command)}</code>"),
            ("seacolour", _e(seacolour.__version__)),
            ("Written", _e(date)),
            ("Run folder", f"<code>{_e(run_dir.resolve())}</code>"),
            ("Survey", f"<code>{_e(survey_root.resolve())}</code>" if survey_root else
             "not found"),
            ("Correction", f"<code>{_e(summary.get('mode'))}</code>")]
    body = "\n".join(f"<dt>{k}</dt><dd>{v}</dd>" for k, v in rows)
    return f'<dl class="provenance">\n{body}\n</dl>'


_METRIC_COLUMNS = (  # (group key, channel or None, "low"/"high"/None is better, digits)
    [("inconsistency_index", ch, "low", 3) for ch in (*CHANNELS, "mean")]
    + [("albedo_r2", ch, "high", 3) for ch in (*CHANNELS, "mean")]
    + [("colour_cast", None, "low", 4), ("points", None, None, 0), ("images", None, None, 0)]
    + [("correspondence_index", "mean", "low", 3), ("held_out_index", "mean", "low", 3),
       ("structure_kept", None, "high", 3)]
)


def _metric(entry: dict, key: str, channel: str | None) -> float | int | None:
    value = entry.get(key)
    if channel is not None:
        value = value.get(channel) if isinstance(value, dict) else None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return value if math.isfinite(value) else None


def _metrics_table(metrics: dict[str, dict], metrics_path: Path) -> str:
    has_r2 = any(isinstance(m.get("albedo_r2"), dict) for m in metrics.values())
    has_tracks = any(isinstance(m.get("held_out_index"), dict) for m in metrics.values())
    columns = [c for c in _METRIC_COLUMNS if (has_r2 or c[0] != "albedo_r2")
               and (has_tracks or c[0] not in ("correspondence_index", "held_out_index",
                                                "structure_kept"))]
    best: dict[int, float] = {}
    for j, (key, channel, better, _) in enumerate(columns):
        values = [v for m in metrics.values() if (v := _metric(m, key, channel)) is not None]
        if better and len(values) > 1:
            best[j] = min(values) if better == "low" else max(values)
    head1 = ['<th rowspan="2" class="name">image set</th>',
             '<th colspan="4">inconsistency index ↓</th>']
    if has_r2:
        head1.append('<th colspan="4">albedo R² ↑</th>')
    head1 += ['<th rowspan="2">colour cast ↓</th>', '<th rowspan="2">points</th>',
              '<th rowspan="2">images</th>']
    if has_tracks:
        head1 += ['<th colspan="2">on SfM tracks ↓</th>',
                  '<th rowspan="2">structure kept ↑</th>']
    head2 = [f"<th>{ch}</th>" for ch in (*CHANNELS, "mean")] * (2 if has_r2 else 1)
    if has_tracks:
        head2 += ["<th>all</th>", "<th>held-out</th>"]
    rows = []
    for name, entry in metrics.items():
        label = SET_LABELS.get(name, "")
        cells = [f'<td class="name"><strong>{_e(name)}</strong>'
                 + (f'<br><span class="caption">{_e(label)}</span>' if label else "") + "</td>"]
        for j, (key, channel, _, digits) in enumerate(columns):
            value = _metric(entry, key, channel)
            is_best = j in best and value is not None and value == best[j]
            klass = ' class="best" title="best of the image sets"' if is_best else ""
            cells.append(f"<td{klass}>{_fmt(value, digits)}</td>")
        rows.append(f'<tr data-set="{_e(name)}">' + "".join(cells) + "</tr>")
    table = (f'<div class="table-scroll"><table class="metrics">\n<thead>\n<tr>{"".join(head1)}'
             f'</tr>\n<tr>{"".join(head2)}</tr>\n</thead>\n<tbody>\n' + "\n".join(rows)
             + "\n</tbody>\n</table></div>")
    legend = ('<p class="legend"><span class="swatch"></span>best value of each column. '
              "Inconsistency index (on the mesh): within-point variance of the intensities "
              "different images record for the same surface point of our reconstructed mesh "
              "over their total variance (lower is more consistent); where the mesh is wrong "
              "it compares pixels that do not see the same surface. On SfM tracks: the same "
              "index on the feature matches that SfM found and verified on the raw images "
              "(no mesh involved), for all tracks and for the held-out half that no fit saw "
              "(what <code>--mode auto</code> decides on). Structure kept: median "
              "correlation of high-passed log luminance between corrected and raw images "
              "(1 = fine structure unchanged; a haze, speckle or flattened image lowers it). "
              "Albedo R²: how much of the true albedo the images explain "
              "(simulated surveys only; higher is better). Colour cast: spread of the channel "
              "means over their mean (lower is more neutral).</p>")
    raw = (f"<details><summary>{_e(metrics_path.name)}</summary>"
           f"<pre>{_e(json.dumps(metrics, indent=2))}</pre></details>")
    return table + "\n" + legend + "\n" + raw


def _copy_pngs(files: Iterable[Path], dest: str, page: _Page, captions: dict[str, str]
               ) -> tuple[list[str], list[str]]:
    """``<figure>`` elements for the valid PNGs (copied to ``dest``) and notes on bad ones."""
    figures, notes = [], []
    for path in files:
        try:
            data = path.read_bytes()
        except OSError as exc:
            notes.append(f"<code>{_e(path)}</code> is unreadable ({_e(exc.strerror or exc)}).")
            continue
        size = _png_size(data)
        if size is None:
            notes.append(f"<code>{_e(path)}</code> is not a complete PNG: left out.")
            continue
        rel = f"{dest}/{path.name}"
        page.assets[rel] = data
        caption = captions.get(path.stem) or path.stem.replace("_", " ").capitalize() + "."
        figures.append(
            f'<figure><a href="{_src(rel)}"><img src="{_src(rel)}" width="{size[0]}" '
            f'height="{size[1]}" alt="{_e(path.stem)}"></a>'
            f"<figcaption><code>{_e(path.name)}</code>: {_e(caption)}</figcaption></figure>")
    return figures, notes


def _plots(run_dir: Path, page: _Page) -> str:
    folder = RunLayout(run_dir).plots
    found = sorted(folder.glob("*.png")) if folder.is_dir() else []
    order = {name: i for i, name in enumerate(KNOWN_PLOTS)}
    found.sort(key=lambda p: (order.get(p.stem, len(order)), p.name))
    figures, notes = _copy_pngs(found, "assets/plots", page, KNOWN_PLOTS)
    missing = [f"<code>{name}.png</code>" for name in KNOWN_PLOTS
               if name not in {p.stem for p in found}]
    if missing:
        where = f"<code>{_e(folder)}</code>"
        notes.append(f"Not in {where}: {', '.join(missing)}." if found or folder.is_dir()
                     else f"No plots: {where} does not exist (the plots stage has not run).")
    body = "".join(_note(text) for text in notes)
    if figures:
        body += '\n<div class="plots">\n' + "\n".join(figures) + "\n</div>"
    return body


def _flatten(obj: object, prefix: str = "") -> list[tuple[str, str]]:
    if isinstance(obj, dict):
        rows: list[tuple[str, str]] = []
        for key, value in obj.items():
            rows += _flatten(value, f"{prefix}.{key}" if prefix else str(key))
        return rows
    if isinstance(obj, list) and len(obj) <= 8 and all(
            isinstance(v, (int, float, str)) or v is None for v in obj):
        return [(prefix, ", ".join(_fmt(v) for v in obj))]
    if isinstance(obj, (list, tuple)):
        return [(prefix, f"{len(obj)} values (see the JSON)")]
    return [(prefix, _fmt(obj))]


def _regions_table(regions: object) -> str:
    """consistency.json's ``regions``: per region size, the fraction of regions where each
    set is lower than each set listed before it (variance / relative variance)."""
    if not isinstance(regions, list) or not regions or not all(
            isinstance(r, dict) and isinstance(r.get("lower_than"), dict) for r in regions):
        return ""
    pairs = later_pairs(list(regions[0]["lower_than"]))
    if not pairs:
        return ""

    def cell(row: dict, a: str, b: str) -> str:
        values = [row.get(key, {}).get(a, {}).get(b) for key in
                  ("lower_than", "relative_lower_than")]
        return " / ".join(_fmt(v) for v in values)

    head = "".join(f"<th>{_e(a)} &lt; {_e(b)}</th>" for a, b in pairs)
    body = "\n".join(
        f'<tr><td>{_fmt(row.get("size"))}</td><td>{_fmt(row.get("regions"))}</td>'
        + "".join(f"<td>{cell(row, a, b)}</td>" for a, b in pairs) + "</tr>"
        for row in regions)
    return ("<h3>Regions where a set is more consistent</h3>"
            "<p>Fraction of the regions of each size (side in world units) where the first "
            "set has the lower variance across views / the lower relative variance (the "
            "variance as a share of the region's texture variance, which does not reward a "
            "correction for flattening contrast).</p>"
            f'<div class="table-scroll"><table class="consistency"><thead><tr>'
            f"<th>region side</th><th>regions</th>{head}</tr></thead>"
            f"<tbody>\n{body}\n</tbody></table></div>")


def _consistency(run_dir: Path, page: _Page) -> str:
    folder = RunLayout(run_dir).consistency
    if not folder.is_dir():
        return _note(f"No consistency maps: <code>{_e(folder)}</code> does not exist "
                     "(the consistency stage has not run).")
    parts, notes = [], []
    summary_path = folder / "consistency.json"
    if summary_path.is_file():
        try:
            summary = json.loads(summary_path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            notes.append(f"<code>{_e(summary_path)}</code> is unreadable ({_e(exc)}).")
        else:
            parts.append(_regions_table(summary.get("regions")))
            rows = _flatten(summary)[:200]
            table = "\n".join(f'<tr><td class="name"><code>{_e(k)}</code></td><td>{v}</td></tr>'
                              for k, v in rows)
            parts.append(f'<h3>Summary (<code>{_e(summary_path.name)}</code>)</h3>'
                         f'<div class="table-scroll"><table class="consistency">'
                         f'<tbody>\n{table}\n</tbody></table></div>'
                         f"<details><summary>{_e(summary_path.name)}</summary>"
                         f"<pre>{_e(json.dumps(summary, indent=2))}</pre></details>")
    else:
        notes.append(f"No summary: <code>{_e(summary_path)}</code> does not exist.")
    figures, bad = _copy_pngs(sorted(folder.glob("*.png")), "assets/consistency", page, {})
    notes += bad
    if figures:
        parts.append('<h3>Maps</h3>\n<div class="gallery">\n' + "\n".join(figures) + "\n</div>")
    else:
        notes.append(f"No consistency maps (<code>*.png</code>) in <code>{_e(folder)}</code>.")
    return "".join(_note(text) for text in notes) + "\n" + "\n".join(parts)


def _kv_table(rows: Sequence[tuple[str, str]], klass: str) -> str:
    body = "\n".join(f'<tr><th class="name">{k}</th><td>{v}</td></tr>' for k, v in rows)
    return (f'<div class="table-scroll"><table class="{klass}"><tbody>\n{body}\n'
            "</tbody></table></div>")


def _spread(value: object, counts: bool = False) -> str:
    """``min / median / max`` of a ``{"min", "median", "max"}`` dict or a 3-list."""
    def fmt(v: object) -> str:
        if counts and isinstance(v, float) and v.is_integer():
            v = int(v)
        return _fmt(v)

    if isinstance(value, dict):
        return " / ".join(fmt(value.get(k)) for k in ("min", "median", "max"))
    if isinstance(value, list) and len(value) == 3:
        return " / ".join(fmt(v) for v in value)
    return fmt(value)


def _selection(summary: dict) -> str:
    """The mode --mode auto chose, every candidate's scores, the assumptions not met."""
    parts = []
    sel = summary.get("selection")
    if isinstance(sel, dict) and sel.get("scored"):
        raw = sel["raw"]["held_out"]["mean"]
        warn = "" if sel.get("beats_raw") else (
            '<p class="warning"><strong>No mode beats the raw images</strong> on held-out '
            "correspondences, not even exposure normalisation: the output is the raw "
            "images.</p>")
        rows = []
        for mode, score in sel["candidates"].items():
            held = score.get("held_out")
            why = sel.get("not_chosen", {}).get(mode, "chosen")
            rows.append(f'<tr data-mode="{_e(mode)}"><td><code>{_e(mode)}</code></td>'
                        f'<td>{_fmt(held["mean"] if held else None, 4)}</td>'
                        f'<td>{_fmt(score.get("structure"))}</td><td>{_e(why)}</td></tr>')
        for mode, why in (sel.get("not_applicable") or {}).items():
            rows.append(f'<tr data-mode="{_e(mode)}"><td><code>{_e(mode)}</code></td>'
                        f"<td>-</td><td>-</td><td>not applicable: {_e(why)}</td></tr>")
        parts.append(
            f'<h3>Mode chosen: <code>{_e(sel["chosen"])}</code></h3>' + warn
            + f'<p class="caption"><code>--mode auto</code> fitted every applicable mode and '
            f"scored each on {_fmt(sel.get('held_out_tracks'))} held-out SfM tracks in "
            f"{_fmt(sel.get('images_scored'))} images (raw images: {_fmt(raw, 4)}).</p>"
            '<div class="table-scroll"><table class="selection"><thead><tr><th>mode</th>'
            "<th>held-out inconsistency ↓</th><th>structure kept ↑</th><th>decision</th>"
            "</tr></thead><tbody>" + "".join(rows) + "</tbody></table></div>")
    elif isinstance(sel, dict) and sel:
        parts.append(f'<h3>Mode chosen: <code>{_e(sel.get("chosen"))}</code></h3>'
                     f'<p class="warning">Unverified: {_e(sel.get("why"))}.</p>')
    exposure = summary.get("exposure")
    if isinstance(exposure, dict):
        parts.append(f'<p class="caption">Exposure ({_e(exposure.get("source"))}): '
                     f'{_fmt(len(exposure.get("gains") or {}), 0)} images, brightest/darkest '
                     f'{_fmt(exposure.get("spread"))}×; see the exposure plot.</p>')
    notes = (summary.get("survey") or {}).get("assumptions") or []
    if notes:
        parts.append('<h3>Assumptions not met</h3><ul class="assumptions">'
                     + "".join(f"<li>{_e(n)}</li>" for n in notes) + "</ul>")
    return "".join(parts)


def _fit_diagnostics(summary: dict, model_path: Path) -> str:
    size = summary.get("image_size", {})
    target = summary.get("target", {})
    samples = summary.get("samples") or {}
    survey = summary.get("survey") or {}
    rows = [("mode", f"<code>{_e(summary.get('mode'))}</code>"),
            ("target mean / std", f"{_fmt(target.get('mean'))} / {_fmt(target.get('std'))}"),
            ("image size", f"{_e(size.get('width'))} × {_e(size.get('height'))} px"),
            ("grid stride", f"{_e(summary.get('grid'))} px")]
    if "bins" in summary:
        units = survey.get("range_units", "")
        lo, hi = summary.get("range", [None, None])
        rows += [("range bins", _fmt(summary["bins"])),
                 ("range span", f"{_fmt(lo)} – {_fmt(hi)} {_e(units)}")]
    labels = {"images": "images", "images_with_range": "images with a range map",
              "out_of_range": "samples outside the range bins",
              "pixel_samples": "samples per pixel (min / median / max)",
              "range_samples_per_cell": "range samples per cell (min / median / max)"}
    for key, label in labels.items():
        if key in samples:
            rows.append((_e(label), _spread(samples[key], counts=True)))
    if survey.get("images_used") is not None and survey.get("images") is not None:
        rows.append(("images used for the fit",
                     f"{_fmt(survey['images_used'])} of {_fmt(survey['images'])}"))
    parts = [f'<p class="lead">From <code>{_e(model_path.name)}</code> '
             "(<code>seacolour inspect</code> shows the same).</p>", _kv_table(rows, "fit")]
    skipped = {"fit (statistics)": list(survey.get("skipped") or []),
               "correct": read_skipped(correct_journal(RunLayout(model_path.parent).images))}
    skipped_rows = "\n".join(f'<li><b>{_e(stage)}</b>: {_e(message)}</li>'
                              for stage, messages in skipped.items() for message in messages)
    parts.append(_selection(summary))
    mv = summary.get("multiview")
    if isinstance(mv, dict):
        units = "1/m" if survey.get("range_units", "metres") == "metres" else "1/model unit"
        strobes = "; ".join("(" + ", ".join(f"{v:+.3f}" for v in st["position"]) + ")"
                            for st in mv["rig"]["strobes"])
        channels = ("R", "G", "B")
        mrows = [(f"water attenuation b ({units})",
                  " / ".join(_fmt(mv["attenuation"][c]) for c in channels)),
                 ("backscatter B (R / G / B)",
                  " / ".join(_fmt(mv["backscatter"][c]) for c in channels)),
                 (f"strobes, camera frame ({'fitted' if mv['rig_fitted'] else 'given'})",
                  _e(strobes)),
                 ("residual disagreement across views (log, robust)",
                  " / ".join(_fmt(mv["residual"][c]) for c in channels)),
                 ("correspondences", f"{_fmt(mv['points'])} points, "
                                     f"{_fmt(mv['observations'])} observations")]
        parts.append("<h3>Multiview calibration</h3>"
                     '<p class="caption">Water, strobes and lighting fitted to surface points '
                     "seen in several images; the illumination map is in the plots.</p>"
                     + _kv_table(mrows, "multiview"))
    count = sum(len(m) for m in skipped.values())
    parts.append(f'<h3>Unreadable images skipped: {count}</h3>'
                 + (f'<ul class="skipped">{skipped_rows}</ul>' if count else
                    '<p class="caption">Every image could be read.</p>'))

    fallbacks = summary.get("fallbacks")
    if isinstance(fallbacks, dict) and fallbacks:
        total = sum(v for v in fallbacks.values() if isinstance(v, int)) or 1
        explain = {"fitted": "fitted", "few_samples": "too few range samples in the cell",
                   "narrow_range": "too few range bins or too narrow a range spread",
                   "bound": "b or c on its bound with a poor fit",
                   "degenerate": "no decay with range, or unusable σ_R"}
        frows = "\n".join(
            f'<tr><td class="name"><code>{_e(k)}</code></td><td class="name">'
            f'{_e(explain.get(k, ""))}</td><td>{_fmt(v)}</td><td>{100 * v / total:.1f}%</td></tr>'
            for k, v in fallbacks.items() if isinstance(v, int))
        parts.append('<h3>Fit outcomes per (cell, channel)</h3>'
                     '<p class="caption">Cells not fitted fall back to the per-pixel grey world.'
                     '</p><div class="table-scroll"><table class="fallbacks"><thead><tr>'
                     '<th class="name">outcome</th><th class="name">meaning</th>'
                     f'<th>fits</th><th>share</th></tr></thead><tbody>\n{frows}\n'
                     '</tbody></table></div>')
    else:
        parts.append(_note("No attenuation fit in this model (mode "
                           f"<code>{_e(summary.get('mode'))}</code>): no fit outcomes."))

    params = summary.get("parameters") or {}
    names = {"a_star": "a*", "b": "b", "c": "c", "sigma_r": "σ_R",
             "pixel_mean": "per-pixel mean", "pixel_std": "per-pixel std"}
    prows = []
    for key, label in names.items():
        if key in params:
            cells = "".join(f"<td>{_spread(params[key].get(ch))}</td>" for ch in CHANNELS)
            prows.append(f'<tr><td class="name">{_e(label)}</td>{cells}</tr>')
    if prows:
        parts.append('<h3>Parameter ranges (min / median / max)</h3>'
                     '<p class="caption">a*, b, c and σ_R over the fitted cells only.</p>'
                     '<div class="table-scroll"><table class="parameters"><thead><tr>'
                     '<th class="name">parameter</th>'
                     + "".join(f"<th>{ch}</th>" for ch in CHANNELS)
                     + "</tr></thead><tbody>\n" + "\n".join(prows) + "\n</tbody></table></div>")
    return "\n".join(parts)


def _to_8bit(rgb: np.ndarray) -> np.ndarray:
    return np.rint(np.clip(np.nan_to_num(rgb), 0.0, 1.0) * 255.0).astype(np.uint8)


def _jpeg(rgb8: np.ndarray, full: bool = False) -> bytes:
    import cv2

    height, width = rgb8.shape[:2]
    if width > DISPLAY_WIDTH and not full:
        size = (DISPLAY_WIDTH, max(1, round(height * DISPLAY_WIDTH / width)))
        rgb8 = cv2.resize(rgb8, size, interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb8[..., ::-1]),
                           [cv2.IMWRITE_JPEG_QUALITY, _JPEG_QUALITY])
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 RGB array
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def _examples(run_dir: Path, survey_root: Path | None, why: str, mode: str, n: int,
              options: ImageOptions | None, page: _Page) -> str:
    if n <= 0:
        return _note("No examples asked for.")
    if survey_root is None:
        return _note(f"No before/after examples: {why}.")
    raw_files = _by_stem(SurveyLayout(survey_root).images)
    corrected = _by_stem(RunLayout(run_dir).images)
    stems = sorted(set(raw_files) & set(corrected))
    if not stems:
        return _note(f"No before/after examples: no image of <code>{_e(run_dir / 'images')}"
                     f"</code> matches one of <code>{_e(survey_root / 'images')}</code>.")
    picks = sorted({stems[i] for i in np.linspace(0, len(stems) - 1, min(n, len(stems)))
                    .round().astype(int)})
    pairs, notes = [], []
    for stem in picks:
        # sizes from the headers first: an odd corrected file is left out undecoded
        declared = image_size(raw_files[stem]), image_size(corrected[stem])
        if None not in declared and declared[0] != declared[1]:
            notes.append(f"{_e(stem)} left out: the raw and corrected images differ in size.")
            continue
        try:
            raw, fixed = read_image(raw_files[stem], options), read_image(corrected[stem])
        except SurveyError as exc:
            notes.append(f"{_e(stem)} left out: {_e(exc)}")
            continue
        if raw.shape != fixed.shape:
            notes.append(f"{_e(stem)} left out: the raw and corrected images differ in size.")
            continue
        pairs.append((stem, raw, fixed))
    if not pairs:
        return "".join(_note(text) for text in notes)
    # Linear raw images are dark: one common factor for all raw examples keeps their colour
    # cast and relative brightness. sRGB-encoded ones are shown as they were taken.
    srgb = image_encoding(raw_files[pairs[0][0]]) == "srgb" if options is None \
        or options.srgb is None else bool(options.srgb)
    scale = 1.0 if srgb else float(
        np.percentile(np.concatenate([r.ravel() for _, r, _ in pairs]), 99.5)) or 1.0
    figures = []
    for stem, raw, fixed in pairs:
        before, after = f"assets/examples/{stem}_raw.jpg", f"assets/examples/{stem}_{mode}.jpg"
        # Shown as the files would be: sRGB, at full resolution (the page scales them).
        page.assets[before] = _jpeg(_to_8bit(linear_to_srgb(raw / scale)), full=True)
        page.assets[after] = _jpeg(_to_8bit(linear_to_srgb(fixed)), full=True)
        height, width = raw.shape[:2]
        figures.append(
            f'<figure class="compare" data-stem="{_e(stem)}">'
            f'<div class="compare-frame">'
            f'<img class="before" src="{_src(before)}" width="{width}" height="{height}" '
            f'alt="{_e(stem)} raw">'
            f'<img class="after" src="{_src(after)}" width="{width}" height="{height}" '
            f'alt="{_e(stem)} corrected">'
            f'<div class="divider"></div><span class="tag before">raw</span>'
            f'<span class="tag after">{_e(mode)}</span></div>'
            f'<input type="range" min="0" max="100" value="50" step="0.5" '
            f'aria-label="split between raw and corrected, {_e(stem)}">'
            f"<figcaption><code>{_e(stem)}</code>: raw (left of the split) and corrected "
            f"(right); drag the slider to move the split.</figcaption></figure>")
    lead = ('<p class="lead">Raw and corrected images side by side at full resolution, '
            "sRGB-encoded for display. "
            + ("Raw images are shown as taken. " if srgb else
               "Raw images are linear and dark: all of them are scaled by one common factor "
               f"(×{1 / scale:.2f}, the 99.5th percentile of the raw pixels shown maps to "
               "white), so their colour cast and relative brightness are kept. ")
            + f"Corrected images (<code>{_e(mode)}</code>) are shown as written.</p>")
    return (lead + "".join(_note(text) for text in notes) + '\n<div class="compare-grid">\n'
            + "\n".join(figures) + "\n</div>")


def _camera_centres(survey_root: Path | None) -> np.ndarray | None:
    """The survey's camera centres, if its SfM poses are readable."""
    if survey_root is None or not SurveyLayout(survey_root).sfm.is_dir():
        return None
    try:
        return np.array([view.centre for view in read_model(SurveyLayout(survey_root).sfm)])
    except SurveyError:
        return None


def _mesh_candidates(run_dir: Path, survey_root: Path | None) -> list[tuple[Path, str]]:
    texture = RunLayout(run_dir).texture_dir
    found = [(p, "the textured model") for p in
             (sorted(texture.glob("*.ply")) if texture.is_dir() else [])]
    if survey_root is not None:
        for path in SurveyLayout(survey_root).meshes:
            if path.is_file():
                found.append((path, "the survey's mesh"))
                break
    return found


def _viewer(run_dir: Path, survey_root: Path | None, max_triangles: int, page: _Page) -> str:
    notes = []
    candidates = _mesh_candidates(run_dir, survey_root)
    texture = RunLayout(run_dir).texture_dir
    if not texture.is_dir():
        notes.append(f"No textured model: <code>{_e(texture)}</code> does not exist "
                     "(the texture stage has not run).")
    mesh: ViewMesh | None = None
    what = ""
    centres = _camera_centres(survey_root) if candidates else None
    for path, kind in candidates:
        try:
            mesh = load_view_mesh(path, camera_centres=centres, max_triangles=max_triangles)
            what = kind
            break
        except SurveyError as exc:
            notes.append(f"<code>{_e(path)}</code> left out: {_e(exc)}")
    if mesh is None:
        notes.append("No mesh to show (neither <code>texture/*.ply</code> in the run folder nor "
                     "<code>mesh.ply</code>/<code>mesh.obj</code> in the survey).")
        return "".join(_note(text) for text in notes)
    page.assets["assets/mesh.js"] = mesh_script(mesh)
    page.scripts.insert(0, "assets/mesh.js")
    decimated = (f", decimated from {mesh.original_triangles:,} by vertex clustering"
                 if len(mesh.faces) < mesh.original_triangles else "")
    colouring = ("its vertex colours" if mesh.coloring == "vertex colours"
                 else "height (the file has no colours)")
    caption = (f"{_e(what).capitalize()}, <code>{_e(mesh.source)}</code>: "
               f"{len(mesh.faces):,} triangles{decimated}, coloured by {_e(colouring)}. "
               "Centred and scaled for viewing, +z towards the cameras.")
    return ("".join(_note(text) for text in notes) +
            '<div class="viewer" id="viewer3d">'
            '<canvas aria-label="3D view of the model"></canvas>'
            '<div class="viewer-message">Starting the 3D view… (it needs JavaScript and '
            'WebGL)</div>'
            '<button type="button" class="reset">reset view</button>'
            '<div class="viewer-help">drag: orbit · wheel: zoom · right- or shift-drag: pan · '
            'double-click: reset</div></div>'
            f'<p class="caption">{caption}</p>')


# --- the stage ----------------------------------------------------------------------------

def write_report(run_dir: str | os.PathLike, out_dir: str | os.PathLike | None = None, *,
                 survey: str | os.PathLike | None = None, command: str | None = None,
                 overwrite: bool = False, options: ImageOptions | None = None,
                 examples: int = EXAMPLES, max_triangles: int = MAX_TRIANGLES) -> Path:
    """Write the static HTML report of a run folder.

    Parameters
    ----------
    run_dir : path-like
        A folder written by :func:`seacolour.pipeline.run_survey` (``model.npz``,
        ``metrics.json``, ``images/``), optionally with ``plots/``, ``consistency/`` and
        ``texture/`` from the later stages.
    out_dir : path-like, optional
        Where to write ``index.html`` and its ``assets/``; default ``run_dir/report``.
    survey : path-like, optional
        The survey folder (raw images for the before/after sliders, ``mesh.ply`` for the 3D
        view when the run has no textured model); default the folder the model records.
    command : str, optional
        The command line to show as the report's origin; default ``sys.argv``, shell-quoted.
    overwrite : bool
        Replace an existing ``index.html`` and the assets this report writes; without it,
        any of them existing is an error (checked before anything is written).
    options : ImageOptions, optional
        How to read the survey's raw images (bit depth, Bayer pattern, sRGB), as for the run.
    examples : int
        Number of before/after examples (evenly spread over the image stems).
    max_triangles : int
        Triangle budget of the 3D view; larger meshes are decimated.

    Returns
    -------
    pathlib.Path
        The written ``index.html``.

    Raises
    ------
    ValueError
        Naming the file: ``run_dir`` is not a folder, has no (or an unreadable)
        ``metrics.json`` or ``model.npz``, ``index.html`` or any asset the report would
        write (``assets/*``, ``assets/plots/*``, ...) exists and ``overwrite`` is false,
        or ``out_dir`` is a file or lies in an input (the run's images, model, plots, ...,
        the survey's ``images/``, ``sfm/``, ...): nothing is written then.
    SurveyError
        If ``survey`` is given and is not a survey folder.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise SeacolourError(f"{run_dir}: is a file, not a run folder" if run_dir.exists()
                             else f"{run_dir}: run folder does not exist")
    out = check_output_folder(Path(out_dir) if out_dir is not None else run_dir / REPORT_DIR)
    index = out / REPORT_NAME
    # Early, before any work: the files every report writes (the others are checked once
    # the page knows them, still before anything is written).
    check_new_files([index, *(out / "assets" / name for name in STATIC_FILES)], overwrite)
    if max_triangles < 1:
        raise SeacolourError(f"max_triangles must be at least 1, got {max_triangles!r}")
    metrics_path, model_path = RunLayout(run_dir).metrics, RunLayout(run_dir).model
    metrics = _read_metrics(metrics_path)
    if not model_path.is_file():
        raise SeacolourError(f"{model_path}: no model file; is {run_dir} a `seacolour run` folder?")
    summary = model_summary(load_model(model_path))
    survey_root, why = _survey_root(survey, summary.get("survey") or {})
    # Not into the run's own inputs (images, model, plots, ...) nor the survey's.
    check_output(out, survey_root, inputs=RunLayout(run_dir).inputs,
                 what="a report")
    mode = str(summary.get("mode"))
    if command is None:
        command = shlex.join(sys.argv)
    date = datetime.datetime.now().astimezone().isoformat(timespec="seconds")

    page = _Page(scripts=["assets/report.js", "assets/viewer.js"])
    static = resources.files("seacolour.report") / "static"
    for name in STATIC_FILES:
        page.assets[f"assets/{name}"] = (static / name).read_bytes()

    sections = [
        ("run", "Run", _provenance(command, run_dir, survey_root, date, summary)),
        ("metrics", "Consistency metrics", _metrics_table(metrics, metrics_path)),
        ("examples", "Before / after",
         _examples(run_dir, survey_root, why, mode, examples, options, page)),
        ("model3d", "3D model", _viewer(run_dir, survey_root, max_triangles, page)),
        ("plots", "Plots", _plots(run_dir, page)),
        ("consistency", "Consistency maps", _consistency(run_dir, page)),
        ("fit", "Fit diagnostics", _fit_diagnostics(summary, model_path)),
    ]
    name = survey_root.resolve().name if survey_root is not None else run_dir.resolve().name
    template = (resources.files("seacolour.report") / "templates" / "index.html").read_text(
        encoding="utf-8")
    text = string.Template(template).substitute(
        title=_e(f"seacolour report: {name}"),
        subtitle=_e(f"{len(metrics)} image sets, correction {mode}"),
        version=_e(seacolour.__version__), date=_e(date),
        nav="".join(f'<a href="#{ident}">{_e(title)}</a>' for ident, title, _ in sections),
        sections="\n".join(_section(*s) for s in sections),
        scripts="\n".join(f'<script src="{_src(s)}"></script>' for s in page.scripts))
    # One report at a time per folder, its files checked again under the lock: two
    # reports into one folder would each own some of the assets.
    with output_lock(out, "report"):
        check_new_files([index, *(out / rel for rel in page.assets)], overwrite)
        for rel, data in page.assets.items():  # the page last: never points at missing files
            _write(out / rel, data)
        return _write(index, text.encode("utf-8"))


def _write(path: Path, data: bytes) -> Path:
    """Write atomically, readable by all (the temporary file is private), as a web page."""
    write_bytes_atomic(path, data)
    path.chmod(0o644)
    return path
