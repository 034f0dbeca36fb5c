"""The ``seacolour`` command line: one thin command per pipeline stage.

Commands only parse flags, set up logging and progress bars, and call the library; every
error is reported as one line on stderr with exit code 1, never as a traceback (bad flag
values are typer's usage errors, exit code 2). An error that is not the library's input
error (:func:`seacolour.errors.is_input_error`) may be a bug: ``-v`` logs its traceback.
Lines that libraries print on their own (tifffile's log, Python warnings, and, under
:func:`main`, libpng/libjpeg/COLMAP on file descriptor 2) go to the debug log.
"""

from __future__ import annotations

import enum
import functools
import json
import logging
import os
import re
import shlex
import sys
import threading
import warnings
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar, get_args

import typer

from seacolour import __version__, pipeline
from seacolour.consistency import consistency_survey, later_pairs
from seacolour.errors import SeacolourError, is_input_error
from seacolour.evaluate import evaluate_survey
from seacolour.guard import check_output, check_output_folder
from seacolour.layout import SurveyLayout
from seacolour.model import load_model, model_summary
from seacolour.modes import FitModeName
from seacolour.multiview import LIGHTINGS
from seacolour.options import (
    DEFAULT_BINS,
    DEFAULT_GRID,
    DEFAULT_SAMPLE,
    EXPOSURE_SOURCES,
    ExecOptions,
    FitOptions,
)
from seacolour.progress import track
from seacolour.ranges import compute_ranges
from seacolour.report import write_report
from seacolour.sfm import meshing
from seacolour.sfm.mesh import read_mesh
from seacolour.sfm.reconstruct import run_sfm
from seacolour.simulate import simulate_survey
from seacolour.survey import ImageOptions, discover_survey, load_item
from seacolour.survey.contract import check_header_sizes, declared_size
from seacolour.survey.io import check_declared_pixels, image_size, write_bytes_atomic
from seacolour.texture import texture_model

log = logging.getLogger("seacolour")

app = typer.Typer(
    name="seacolour",
    help="Colour-consistent underwater survey imagery from the 3D structure of the scene.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

F = TypeVar("F", bound=Callable[..., Any])

# The fixed sets of strings the choice flags take; tests/test_hostile_cli.py checks them
# against the library's constants. As a Literal (or an Enum), a bad value is a usage error (exit
# code 2) and --help lists the choices. The modes are the registry's built-in ones (its
# Literal type), the fit's choices and defaults those of its options (seacolour.options).
FIT_MODES = get_args(FitModeName)
OUTPUT_FORMATS = ("auto", "png16", "tif16", "jpg8")
OUTPUT_ENCODINGS = ("auto", "linear", "srgb")
BAYER_PATTERNS = ("RGGB", "BGGR", "GRBG", "GBRG")
SCHEDULERS = ("local", "synchronous", "threads", "processes")
PRESETS = ("default", "eq7", "biased", "field")
RANGE_METHODS = ("mesh", "points")
ENGINES = ("raster", "embree")
BUILD_MESH = ("auto", "heightfield", "poisson")
MATCHERS = ("auto", "sequential", "exhaustive", "spatial")
SFM_MESH = ("auto", "heightfield", "poisson", "none")


# Bayer patterns are taken in any case (rggb too): an Enum, as Literal is case-sensitive.
BayerChoice = enum.Enum("BayerChoice", {v: v for v in BAYER_PATTERNS}, type=str)


def _enum_value(value: enum.Enum | None) -> str | None:
    """The plain string of an Enum choice, so that the library gets what it documents."""
    return value if value is None else value.value


def _scheduler_value(value: str) -> str:
    """--scheduler: one of SCHEDULERS or a tcp://HOST:PORT address, else a usage error."""
    host, _, port = value.removeprefix("tcp://").rpartition(":")
    if value in SCHEDULERS or (value.startswith("tcp://") and host and port.isdigit()):
        return value
    raise typer.BadParameter(f"{value!r} is not one of {', '.join(SCHEDULERS)} or a "
                             "tcp://HOST:PORT address")


class _Exit(Exception):
    """Raised inside a command to stop with a message and a non-zero code."""


def _error(message: str) -> None:
    typer.secho(f"error: {message}", err=True, fg=typer.colors.RED)


def _path_text(name: object) -> str:
    """A path as the message shows it: the bytes of a name that is not UTF-8 as ``\\xff``
    (printing a lone surrogate would fail)."""
    if not isinstance(name, (str, bytes, os.PathLike)):
        return str(name)
    return os.fsencode(name).decode("utf-8", "backslashreplace")


def _first_line(exc: BaseException) -> str:
    if (isinstance(exc, OSError) and exc.strerror and exc.filename is not None
            and type(exc).__module__.split(".")[0] != "seacolour"):
        # Python's own "[Errno 13] Permission denied: 'x'": the path first, as every line
        return f"{_path_text(exc.filename)}: {exc.strerror}" + (
            f" ({_path_text(exc.filename2)})" if exc.filename2 is not None else "")
    lines = str(exc).strip().splitlines()
    return lines[0] if lines else type(exc).__name__


def _log_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Python warnings (numpy's RuntimeWarnings, ...) go to the debug log, not stderr."""
    log.debug("%s: %s (%s:%s)", category.__name__, message, filename, lineno)


# Third-party loggers without handlers of their own, whose warnings would reach stderr
# through logging's last resort (tifffile: "<tifffile.TiffPages @...> invalid offset ..."):
# a NullHandler keeps them off stderr (they still propagate to any root handler), -v shows
# them with ours.
_LIBRARY_LOGGERS = ("tifffile", "trimesh", "PIL")


def handle_errors(func: F) -> F:
    """Turn every error into one line on stderr and exit code 1 (130 on Ctrl-C).

    The library's input errors (:func:`seacolour.errors.is_input_error`) are the message
    alone. Anything else may be a bug: a bare ``ValueError`` (numpy's too) keeps its message,
    other types get their name and a hint; with ``-v`` their traceback is logged first.
    """
    import click

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:

        try:
            with warnings.catch_warnings():  # restores showwarning (and the filters) after
                warnings.showwarning = _log_warning
                return func(*args, **kwargs)
        except (click.exceptions.Exit, click.exceptions.Abort, click.ClickException):
            raise
        except KeyboardInterrupt:
            _error("interrupted")
            raise typer.Exit(130) from None
        except _Exit as exc:
            _error(_first_line(exc))
            raise typer.Exit(1) from None
        except Exception as exc:  # noqa: BLE001 - the CLI's one line for every error
            if is_input_error(exc):
                _error(_first_line(exc))
                raise typer.Exit(1) from None
            if _STATE["verbose"]:
                log.error("unexpected %s", type(exc).__name__, exc_info=exc)
            if isinstance(exc, ValueError):
                _error(_first_line(exc))
            else:
                _error(f"unexpected {type(exc).__name__}: {_first_line(exc)}"
                       + ("" if _STATE["verbose"] else " (run with -v for the traceback)"))
            raise typer.Exit(1) from None

    return wrapper  # type: ignore[return-value]


def _version(value: bool) -> None:
    if value:
        typer.echo(f"seacolour {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    verbose: Annotated[bool, typer.Option("-v", "--verbose", help="Debug logging.")] = False,
    quiet: Annotated[bool, typer.Option("-q", "--quiet",
                                        help="Only warnings and errors; no progress bars.")
                     ] = False,
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="Print the version and exit.")] = False,
) -> None:
    """Colour-consistent underwater survey imagery from the 3D structure of the scene."""
    from rich.logging import RichHandler

    level = logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO
    log.handlers[:] = [RichHandler(show_time=False, show_path=False,
                                   console=_console())]
    log.setLevel(level)
    log.propagate = False
    for name in _LIBRARY_LOGGERS:
        logging.getLogger(name).handlers[:] = ([*log.handlers] if verbose
                                               else [logging.NullHandler()])
    _STATE["quiet"] = quiet
    _STATE["verbose"] = verbose


_STATE: dict[str, bool] = {"quiet": False, "verbose": False}


def _console():
    from rich.console import Console

    # Under native_stderr_filtered fd 2 is a pipe: ask the real stderr whether it is a
    # terminal, so that progress bars stay live.
    return Console(stderr=True, force_terminal=_TERMINAL[0])


_TERMINAL: list[bool | None] = [None]  # None: let rich tell


@contextmanager
def progress_bar(description: str) -> Iterator[Callable[[int, int], None]]:
    """A rich progress bar on stderr, as a ``progress(done, total)`` callback.

    None with ``-q``, or where stderr is no terminal (a log file, a pipe, a batch job): there
    a bar is one frozen line among the messages, and the one-line error contract counts it.
    """
    if _STATE["quiet"] or not _console().is_terminal:
        yield lambda done, total: None
        return
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    # Shown from the first update on: a stage that refuses its input before any work prints
    # its one error line and no empty bar.
    state: dict = {}

    def update(done: int, total: int) -> None:
        if "bar" not in state:
            bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                           TimeElapsedColumn(), TimeRemainingColumn(), console=_console(),
                           transient=False)
            bar.start()
            state["bar"], state["task"] = bar, bar.add_task(description, total=None)
        state["bar"].update(state["task"], completed=done, total=total)

    try:
        yield update
    finally:
        if "bar" in state:
            state["bar"].stop()


@contextmanager
def staged_progress() -> Iterator[Callable[[str], Callable[[int, int], None]]]:
    """One progress bar per stage of a multi-stage command, each closed when the next opens.

    Yields a function ``stage(name) -> progress(done, total)``.
    """
    with ExitStack() as stack:
        current: list[ExitStack] = []

        def stage(name: str) -> Callable[[int, int], None]:
            if current:
                current.pop().close()
            inner = ExitStack()
            current.append(inner)
            return inner.enter_context(progress_bar(name))

        stack.callback(lambda: current and current.pop().close())
        yield stage


# Options shared by every command that reads survey images.
Workers = Annotated[int | None, typer.Option(min=1, help="Local workers for per-image work "
                                             "(default: the cores, at most 4).")]
SchedulerOpt = Annotated[str, typer.Option(
    "--scheduler", callback=_scheduler_value,
    help="Where per-image work runs: local (a thread pool sized to the machine), "
         "synchronous, threads, processes, or tcp://HOST:PORT of a Dask distributed "
         "scheduler. Results are identical on all of them.")]
Strict = Annotated[bool, typer.Option(help="Stop at an unreadable image or range map "
                                           "instead of skipping it with a warning.")]
BitDepth = Annotated[int | None, typer.Option(
    "--bit-depth", min=8, max=16,
    help="Significant bits of 16-bit images (e.g. 12 for right-aligned 12-bit data).")]
Bayer = Annotated[BayerChoice | None, typer.Option(
    "--bayer", case_sensitive=False, callback=_enum_value,
    help="Bayer pattern of single-channel raw images: RGGB, BGGR, GRBG or GBRG.")]
Srgb = Annotated[bool | None, typer.Option(
    "--srgb/--linear", show_default=False,
    help="Force the images' encoding: sRGB (linearised on read) or linear sensor values. "
         "Default: detected per file (ICC profile, EXIF colour space, PNG sRGB/gAMA; "
         "otherwise 8-bit = sRGB, 16-bit and float = linear).")]
MaxPixels = Annotated[float | None, typer.Option(
    "--max-pixels", min=1, show_default=False,
    help="Refuse an image or range map whose header declares more pixels (width x height) "
         "than this, before decoding it. Default: 1e8 (100 megapixels).")]


def image_options(bit_depth: int | None, bayer: str | None, srgb: bool | None,
                  max_pixels: float | None = None):

    limit = {} if max_pixels is None else {"max_pixels": max_pixels}
    return ImageOptions(bit_depth=bit_depth, bayer=bayer, srgb=srgb, **limit)


def _parse_size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise SeacolourError(f"--size must look like WIDTHxHEIGHT (e.g. 340x256), got {text!r}"
                             ) from None
    return width, height


@app.command()
@handle_errors
def simulate(
    out: Annotated[Path, typer.Argument(help="Survey folder to create.")],
    preset: Annotated[Literal[PRESETS], typer.Option(
        help="Simulation preset: default, eq7 (exactly Eq. 7), biased (red crusts on "
             "boulder tops) or field (unequal reflector strobes, sunlight, marine snow, "
             "auto-exposure, imperfect SfM).")] = "default",
    n_images: Annotated[int, typer.Option("--n-images", help="Number of images.")] = 200,
    size: Annotated[str, typer.Option(help="Rendered image size WIDTHxHEIGHT; the FOV is "
                                      "that of a 1360x1024 AUV camera.")] = "340x256",
    seed: Annotated[int, typer.Option(help="Random seed (fully reproducible).")] = 0,
    ranges: Annotated[bool, typer.Option("--ranges/--no-ranges",
                                         help="Write range maps into OUT/ranges (the true ones "
                                              "unless the preset's SfM is imperfect).")
                      ] = True,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing OUT.")] = False,
) -> None:
    """Simulate a physically based AUV survey with ground truth in OUT-truth/."""

    with progress_bar("simulate") as bar:
        result = simulate_survey(out, preset=preset, n_images=n_images, size=_parse_size(size),
                                 seed=seed, write_ranges=ranges, progress=bar,
                                 overwrite=overwrite)
    log.info("survey: %s (%d images); ground truth: %s", result.survey, result.n_images,
             result.truth)


def _print_metrics(rows: dict[str, dict]) -> None:
    from rich.console import Console
    from rich.table import Table

    has_truth = any("albedo_r2" in m for m in rows.values())
    table = Table(title="inconsistency on the mesh (inc) and on SfM tracks (trk: all, held: "
                        "held-out; lower is better), structure kept (higher is better)"
                  + (" | albedo R² (higher is better)" if has_truth else ""))
    table.add_column("images", no_wrap=True)
    for key in ("R", "G", "B", "mean"):
        table.add_column(f"inc {key}", justify="right")
    if has_truth:
        for key in ("R", "G", "B"):
            table.add_column(f"R² {key}", justify="right")
    table.add_column("cast", justify="right")
    has_tracks = any("held_out_index" in m for m in rows.values())
    if has_tracks:
        table.add_column("trk", justify="right")
        table.add_column("held", justify="right")
        table.add_column("struct", justify="right")
    for name, metrics in rows.items():
        cells = [name, *(f"{metrics['inconsistency_index'][k]:.3f}"
                         for k in ("R", "G", "B", "mean"))]
        if has_truth:
            r2 = metrics.get("albedo_r2", {})
            cells += [f"{r2[k]:.3f}" if k in r2 else "-" for k in ("R", "G", "B")]
        cells.append(f"{metrics['colour_cast']:.3f}")
        if has_tracks:
            for key in ("correspondence_index", "held_out_index"):
                cells.append(f"{metrics[key]['mean']:.3f}" if key in metrics else "-")
            cells.append(f"{metrics.get('structure_kept', 1.0):.3f}")
        table.add_row(*cells)
    Console().print(table)


_EVIDENCE_WORDS = {"strobes": " (strobes)", "none": " (no strobes)",
                   "unclear": " (cannot tell strobes from sunlight)"}


def _selection_lines(selection: dict | None) -> list[str]:
    """How --mode auto chose, one line per candidate."""
    if not selection:
        return []
    if not selection.get("scored"):
        return [f"mode chosen by auto: {selection['chosen']} (unverified: "
                f"{selection.get('why')})"]
    raw = selection["raw"]["held_out"]["mean"]
    lines = [f"mode chosen by auto: {selection['chosen']} (held-out inconsistency on "
             f"{selection['held_out_tracks']} SfM tracks in {selection['images_scored']} "
             f"images; raw {raw:.4f}"
             + ("" if selection.get("beats_raw") else "; NO mode beats the raw images") + ")"]
    for mode, score in selection["candidates"].items():
        held = score["held_out"]
        value = "-" if held is None else f"{held['mean']:.4f}"
        why = selection["not_chosen"].get(mode, "chosen")
        lines.append(f"  {mode:12s} held-out {value}  structure {score['structure']:.3f}  "
                     f"{why}")
    for mode, why in selection.get("not_applicable", {}).items():
        lines.append(f"  {mode:12s} not applicable: {why}")
    return lines


def _refuse_overwrite(path: Path, overwrite: bool) -> None:
    if path.exists() and not overwrite:
        raise _Exit(f"{path} exists; pass --overwrite to replace it")


@app.command()
@handle_errors
def evaluate(
    survey: Annotated[Path, typer.Argument(help="Survey folder (needs sfm/ and ranges/).")],
    images: Annotated[Path, typer.Option(help="Folder of images to evaluate (raw images/ or "
                                         "a corrected set), one per survey stem.")],
    truth: Annotated[Path | None, typer.Option(help="Ground-truth folder with albedo/ "
                                               "(from `simulate`).")] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the metrics here.")
                        ] = None,
    points: Annotated[int, typer.Option(min=1, max=5_000_000,
                                        help="Surface points to sample.")] = 20000,
    seed: Annotated[int, typer.Option(help="Seed of the point sample.")] = 0,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing --json file.")] = False,
    bit_depth: BitDepth = None,
    bayer: Bayer = None,
    srgb: Srgb = None,
    max_pixels: MaxPixels = None,
) -> None:
    """Cross-view inconsistency index (and albedo R² with --truth) of an image set."""

    if json_out is not None:
        # never over sfm/images.txt, an image or the mesh (--overwrite or not); a file where
        # its folder belongs is named now, not after the whole evaluation
        check_output(json_out, survey, inputs=[images, truth], what="metrics")
        check_output_folder(json_out.parent)
        _refuse_overwrite(json_out, overwrite)
    with progress_bar("evaluate") as bar:
        metrics = evaluate_survey(survey, images, truth, n_points=points, seed=seed,
                                  options=image_options(bit_depth, bayer, srgb, max_pixels),
                                  progress=bar)
    _print_metrics({str(images): metrics})
    if json_out is not None:
        write_bytes_atomic(json_out, (json.dumps(metrics, indent=2) + "\n").encode())
        log.info("metrics written to %s", json_out)


@app.command()
@handle_errors
def check(
    survey: Annotated[Path, typer.Argument(help="Survey folder to validate.")],
    bit_depth: BitDepth = None,
    bayer: Bayer = None,
    srgb: Srgb = None,
    max_pixels: MaxPixels = None,
) -> None:
    """Validate a survey folder against the contract, reading every image and range map
    and the mesh."""

    found = discover_survey(survey)
    options = image_options(bit_depth, bayer, srgb, max_pixels)
    if found.mesh is not None:
        read_mesh(found.mesh)  # validated as every stage that uses it does
    for path in found.ignored:
        log.warning("%s: not a supported image format; ignored", path)
    for path in found.orphan_ranges:
        log.warning("%s: range map without an image; ignored", path)
    # Sizes from the headers first: an odd image (or range map) declaring up to
    # --max-pixels pixels is named before anything is decoded, which would cost its size.
    common = declared_size(found.items)
    if common is not None:
        declared = {item.image: image_size(item.image) for item in found.items}
        sizes = {size for size in declared.values() if size is not None}
        odd = next((p for p, size in declared.items() if size not in (None, common[::-1])),
                   None)
        if odd is not None:
            check_declared_pixels(odd, *declared[odd], options.max_pixels)  # a bomb's line
            raise _Exit(f"{found.images_dir}: images differ in size "
                        f"({', '.join(f'{w}x{h}' for w, h in sorted(sizes))}): {odd.name} is "
                        f"{declared[odd][0]}x{declared[odd][1]}, most are "
                        f"{common[1]}x{common[0]}")
        check_header_sizes(found.items, common, options.max_pixels)  # the range maps
    sizes = set()
    with progress_bar("check") as bar:
        for item in track(found.items, len(found.items), bar):
            image, _ = load_item(item, options)
            sizes.add(image.shape[:2])
    if len(sizes) > 1:
        raise _Exit(f"{found.images_dir}: images differ in size "
                    f"({', '.join(f'{w}x{h}' for h, w in sorted(sizes))})")
    missing = found.without_range
    if missing:
        log.warning("%d of %d images have no range map (grey-world corrections only): %s",
                    len(missing), len(found.items),
                    ", ".join(item.image.name for item in missing[:5])
                    + (" ..." if len(missing) > 5 else ""))
    (height, width), = sizes
    typer.echo(f"{found.root}: {len(found.items)} images {width}x{height}, "
               f"{len(found.items) - len(missing)} with range maps, "
               f"sfm model: {'yes' if found.sfm else 'no'}, "
               f"mesh: {found.mesh.name if found.mesh else 'no'}")


def _some(names: list[str], most: int = 10) -> str:
    return ", ".join(names[:most]) + (" ..." if len(names) > most else "")


def _report_ranges(result) -> None:
    typer.echo(f"{len(result.written)} range maps written ({result.method}"
               + (f", engine {result.engine}" if result.engine else "")
               + f"), in {result.units}" + ("" if result.units_metric else
                                           " (pass --scale FACTOR if you know metres per unit)"))
    if result.missing_from_model:
        log.warning("%d images are not in the model and got no range map: %s",
                    len(result.missing_from_model), _some(result.missing_from_model))
    if result.not_in_survey:
        log.warning("%d images of the model have no file in images/ (ignored): %s",
                    len(result.not_in_survey), _some(result.not_in_survey))
    if result.empty:
        log.warning("%d range maps are all unknown (no surface in view): %s",
                    len(result.empty), _some(result.empty))
    for note in result.notes:
        log.info("%s", note)


@app.command()
@handle_errors
def ranges(
    survey: Annotated[Path, typer.Argument(help="Survey folder.")],
    sfm: Annotated[Path | None, typer.Option(help="COLMAP model folder, text or binary "
                                             "(default: SURVEY/sfm).")] = None,
    metashape: Annotated[Path | None, typer.Option(help="Agisoft Metashape cameras.xml "
                                                   "instead of a COLMAP model (needs --mesh).")
                         ] = None,
    mesh: Annotated[Path | None, typer.Option(help="Mesh in the model's frame (default: "
                                              "SURVEY/mesh.ply|obj).")] = None,
    method: Annotated[Literal[RANGE_METHODS] | None, typer.Option(
        help="mesh (default when a mesh exists) or points (interpolate the SfM "
             "points).")] = None,
    build_mesh: Annotated[Literal[BUILD_MESH] | None, typer.Option(
        "--build-mesh", help="First mesh the SfM points (heightfield or poisson) into "
                             "SURVEY/mesh.ply, then ray-cast it; auto: a heightfield for a "
                             "downward survey, else --method points.")] = None,
    engine: Annotated[Literal[ENGINES], typer.Option(
        help="raster (z-buffer, default) or embree.")] = "raster",
    scale: Annotated[float | None, typer.Option(help="Metres per model unit; declares the "
                                                "ranges metric.")] = None,
    scheduler: SchedulerOpt = "local",
    workers: Workers = None,
    overwrite: Overwrite = False,
) -> None:
    """Range maps (Euclidean, per pixel of the images as stored) from an SfM model."""

    if build_mesh == "auto":

        if metashape is not None:
            raise SeacolourError("--build-mesh auto needs a COLMAP model with points, not "
                                 "--metashape")
        geometry = meshing.model_geometry(sfm if sfm is not None
                                          else SurveyLayout.of(survey).sfm)
        log.info("%s", geometry.message)
        build_mesh = "heightfield" if geometry.method == "heightfield" else None
        if build_mesh is None:
            if method == "mesh":
                raise SeacolourError(f"--build-mesh auto chose no mesh ({geometry.message}); "
                                     "drop --method mesh or pass --build-mesh heightfield")
            method = "points"
    if build_mesh is not None:

        with progress_bar("mesh") as bar:
            made = meshing.build_mesh(survey, sfm=sfm, method=build_mesh, out=mesh,
                                      overwrite=overwrite, progress=bar)
        mesh = made.path
    with progress_bar("ranges") as bar:
        result = compute_ranges(survey, sfm=sfm, mesh=mesh, metashape=metashape,
                                method=method, scale=scale, scheduler=scheduler,
                                workers=workers, overwrite=overwrite, engine=engine,
                                progress=bar)
    _report_ranges(result)


@app.command(name="sfm")
@handle_errors
def sfm_command(
    survey: Annotated[Path, typer.Argument(help="Survey folder.")],
    matcher: Annotated[Literal[MATCHERS], typer.Option(
        help="auto (exhaustive up to 200 images, else sequential), sequential (with loop "
             "closure), exhaustive or spatial.")] = "auto",
    camera_model: Annotated[str, typer.Option("--camera-model", help="COLMAP camera model.")
                            ] = "SIMPLE_RADIAL",
    intrinsics: Annotated[str | None, typer.Option(
        help="Known intrinsics: comma-separated parameters of --camera-model in COLMAP "
             "order, or a COLMAP model folder; they are then fixed.")] = None,
    refine_intrinsics: Annotated[bool | None, typer.Option(
        "--refine-intrinsics/--fix-intrinsics",
        help="Let bundle adjustment refine the intrinsics (default: only if not given).")
                                 ] = None,
    scale_from: Annotated[str | None, typer.Option(
        "--scale-from", help="Metric scale: baseline=M[:LEFT,RIGHT] (stereo baseline in "
                             "metres) or nav=FILE (CSV name,x,y,z in metres).")] = None,
    overlap: Annotated[int, typer.Option(min=1, help="Sequential / spatial neighbours.")] = 10,
    loop_closure: Annotated[bool, typer.Option(help="Match spatial neighbours of a first "
                                               "model and rebuild it.")] = True,
    vocab_tree: Annotated[Path | None, typer.Option(help="COLMAP vocabulary tree for its own "
                                                    "loop detection.")] = None,
    max_features: Annotated[int, typer.Option(min=100, help="SIFT features per image.")
                            ] = 4096,
    retry: Annotated[bool, typer.Option(help="Match unregistered images with all others and "
                                        "continue the mapping.")] = True,
    mesh: Annotated[Literal[SFM_MESH], typer.Option(
        help="Mesh the sparse points: auto (a heightfield for a downward survey, none for an "
             "oblique one: range maps from the points), heightfield, poisson or none.")
                    ] = "auto",
    make_ranges: Annotated[bool, typer.Option("--ranges/--no-ranges",
                                              help="Then compute the range maps.")] = True,
    scheduler: SchedulerOpt = "local",
    workers: Workers = None,
    overwrite: Overwrite = False,
    bit_depth: BitDepth = None,
    bayer: Bayer = None,
    srgb: Srgb = None,
    max_pixels: MaxPixels = None,
) -> None:
    """Structure from motion with COLMAP (pycolmap) on images/, then range maps."""

    known = intrinsics
    if intrinsics is not None and not Path(intrinsics).is_dir():
        try:
            known = [float(v) for v in intrinsics.split(",")]
        except ValueError:
            raise SeacolourError(f"--intrinsics must be numbers separated by commas or a COLMAP "
                                 f"model folder, got {intrinsics!r}") from None
    with staged_progress() as stage:
        current: dict[str, Callable[[int, int], None]] = {}

        def progress(name: str, done: int, total: int) -> None:
            if name not in current:
                current.clear()
                current[name] = stage(f"sfm: {name}")
            current[name](done, total)

        result = run_sfm(survey, matcher=matcher, camera_model=camera_model,
                         intrinsics=known, refine_intrinsics=refine_intrinsics,
                         scale_from=scale_from, overlap=overlap, loop_closure=loop_closure,
                         vocab_tree=vocab_tree, max_features=max_features,
                         mesh=None if mesh == "none" else mesh, retry=retry,
                         options=image_options(bit_depth, bayer, srgb, max_pixels),
                         overwrite=overwrite, progress=progress)
    total = len(result.registered) + len(result.unregistered)
    typer.echo(f"{len(result.registered)} of {total} images registered ({result.matcher} "
               f"matching), {result.n_points} points, "
               f"{'metres' if result.units_metric else 'model units'}: {result.model}")
    if result.unregistered:  # the reasons are in the library's warning and sfm/seacolour.json
        typer.echo(f"not registered: {', '.join(result.unregistered)}")
    if make_ranges:
        with progress_bar("ranges") as bar:
            oblique = result.geometry is not None and result.geometry.method == "points"
            ranged = compute_ranges(survey, method="points" if oblique else None,
                                    scheduler=scheduler, workers=workers,
                                    overwrite=overwrite, progress=bar)
        _report_ranges(ranged)


Mode = Annotated[Literal[FIT_MODES], typer.Option(
    help="auto: fit every applicable mode and keep the one most consistent on held-out SfM "
         "tracks that keeps image structure, or the raw images when no mode beats them; "
         "none: exposure normalisation only; greyworld: per channel (Eq. 8-14); pixel: per "
         "pixel (Eq. 15-17); attenuation: per pixel and range (Eq. 18-22); multiview: water, "
         "strobes and lighting calibrated from surface points seen in several images (needs "
         "sfm/ and a mesh).")]
ExposureOpt = Annotated[Literal[EXPOSURE_SOURCES], typer.Option(
    "--exposure", help="Per-image exposure normalisation: auto (EXIF exposure time, "
                       "f-number and ISO when every image has them, else fitted to the SfM "
                       "tracks), exif, tracks or off.")]
OutputEncoding = Annotated[Literal[OUTPUT_ENCODINGS], typer.Option(
    "--output-encoding", help="auto (as the input images; JPEG outputs are sRGB), srgb or "
                              "linear.")]
Robust = Annotated[bool, typer.Option(
    help="Attenuation fit robust to coloured material at biased ranges (range-stratified, "
         "Huber-weighted; beyond the paper).")]
RejectOutliers = Annotated[bool, typer.Option(
    "--reject-outliers/--keep-outliers",
    help="Robust statistics for the paper's modes: pixels brighter than 3 robust standard "
         "deviations above their image region's log intensity at their range (marine snow, "
         "fish, glints) are left out of the moments; one extra read of up to 50 images.")]
RigOpt = Annotated[Path | None, typer.Option(
    help="Mode multiview: strobe rig JSON (positions and axes in the camera frame); by "
         "default a symmetric pair is fitted.")]
TargetMean = Annotated[float | None, typer.Option(
    "--target-mean", min=0.0, max=1.0, show_default=False,
    help="Desired mean of every channel (linear). Default: the survey's own level, so the "
         "images keep their brightness (the paper uses 0.5).")]
TargetStd = Annotated[float | None, typer.Option(
    "--target-std", max=0.5, show_default=False,
    help="Desired standard deviation of every channel (linear; beyond 0.5 most pixels would "
         "clip). Default: the survey's own contrast (the paper uses 0.16).")]
# Upper bounds keep the statistics in memory: at 1360x1024, 256 bins take 1.6 GB at grid 4.
Bins = Annotated[int, typer.Option(min=1, max=256,
                                   help="Range bins of the attenuation statistics.")]
Grid = Annotated[int, typer.Option(min=1, max=64,
                                   help="Pixel stride of the attenuation statistics; "
                                        "parameter maps are interpolated back to full "
                                        "resolution.")]
Sample = Annotated[int, typer.Option(min=0, help="Statistics from a seeded random subsample "
                                     "of at most this many images (0: all images).")]
Format = Annotated[Literal[OUTPUT_FORMATS], typer.Option(
    "--format", help="auto (the input's container: JPEG in, JPEG out; TIFF -> 16-bit TIFF; "
                     "PNG -> 16-bit PNG), png16, tif16 or jpg8.")]
Overwrite = Annotated[bool, typer.Option(help="Replace existing outputs.")]
# An enum, so that a bad value is a usage error (exit code 2) listed in --help.
LightingChoice = enum.Enum("LightingChoice", {v: v for v in LIGHTINGS}, type=str)
Lighting = Annotated[LightingChoice, typer.Option(
    help="Mode multiview: the light in the images: strobes (camera strobes), sun (ambient "
         "sunlight, no strobes), both, or auto (fit both and drop a term whose share of the "
         "light is negligible, or ambient light that does not make the SfM tracks agree "
         "3% better; the numbers are recorded in the model).")]


@app.command()
@handle_errors
def fit(
    survey: Annotated[Path, typer.Argument(help="Survey folder.")],
    mode: Mode = "auto",
    robust: Robust = False,
    reject_outliers: RejectOutliers = True,
    rig: RigOpt = None,
    lighting: Lighting = LightingChoice.auto,
    out: Annotated[Path | None, typer.Option(help="Model file (default: "
                                             "SURVEY/seacolour/model.npz).")] = None,
    target_mean: TargetMean = None,
    target_std: TargetStd = None,
    bins: Bins = DEFAULT_BINS,
    grid: Grid = DEFAULT_GRID,
    sample: Sample = DEFAULT_SAMPLE,
    seed: Annotated[int, typer.Option(help="Seed of the image subsample.")] = 0,
    scheduler: SchedulerOpt = "local",
    workers: Workers = None,
    strict: Strict = False,
    overwrite: Overwrite = False,
    bit_depth: BitDepth = None,
    bayer: Bayer = None,
    srgb: Srgb = None,
    max_pixels: MaxPixels = None,
    exposure: ExposureOpt = "auto",
) -> None:
    """Fit the survey's correction model: one streaming statistics pass, then the fit."""

    fitting = FitOptions(target_mean=target_mean, target_std=target_std, bins=bins, grid=grid,
                         sample=sample or None, seed=seed, robust=robust, exposure=exposure,
                         reject_outliers=reject_outliers, lighting=lighting.value, rig=rig)
    image = image_options(bit_depth, bayer, srgb, max_pixels)
    with progress_bar("fit") as bar:
        execution = ExecOptions(scheduler=scheduler, workers=workers, strict=strict,
                                image=image, progress=bar)
        path = pipeline.fit_survey(survey, mode=mode, out=out, overwrite=overwrite,
                                   **fitting.keywords(), **execution.keywords())
    log.info("model written to %s (inspect it with `seacolour inspect %s`)", path, path)


@app.command()
@handle_errors
def correct(
    survey: Annotated[Path, typer.Argument(help="Survey folder.")],
    model: Annotated[Path, typer.Option(help="Model file from `seacolour fit`.")],
    out: Annotated[Path, typer.Option(help="Folder for the corrected images.")],
    fmt: Format = "auto",
    output_encoding: OutputEncoding = "auto",
    scheduler: SchedulerOpt = "local",
    workers: Workers = None,
    strict: Strict = False,
    overwrite: Overwrite = False,
    bit_depth: BitDepth = None,
    bayer: Bayer = None,
    srgb: Srgb = None,
    max_pixels: MaxPixels = None,
) -> None:
    """Correct every survey image with a model; one output per input stem.

    Rerun with the same arguments after an interruption, it keeps the images already
    written and makes the rest.
    """

    image = image_options(bit_depth, bayer, srgb, max_pixels)
    with progress_bar("correct") as bar:
        execution = ExecOptions(scheduler=scheduler, workers=workers, strict=strict,
                                image=image, progress=bar)
        result = pipeline.correct_survey(survey, model, out, fmt=fmt,
                                         output_encoding=output_encoding,
                                         overwrite=overwrite, **execution.keywords())
    log.info("%d corrected images in %s%s", len(result.written), out,
             f" ({len(result.skipped)} unreadable images skipped)" if result.skipped else "")


@app.command()
@handle_errors
def run(
    survey: Annotated[Path, typer.Argument(help="Survey folder.")],
    out: Annotated[Path, typer.Option(help="Run folder: model, corrected images, metrics.")],
    mode: Mode = "auto",
    robust: Robust = False,
    reject_outliers: RejectOutliers = True,
    rig: RigOpt = None,
    lighting: Lighting = LightingChoice.auto,
    compare: Annotated[bool, typer.Option(help="Also correct with the other modes (into "
                                          "OUT/compare/) and compare all in the metrics.")
                       ] = False,
    truth: Annotated[Path | None, typer.Option(help="Ground truth (from `simulate`) for "
                                               "albedo R².")] = None,
    make_report: Annotated[bool, typer.Option(
        "--report/--no-report", help="Also write the plots, consistency maps, textured model "
                                     "and the HTML report (needs the survey's sfm/).")] = True,
    fmt: Format = "auto",
    output_encoding: OutputEncoding = "auto",
    target_mean: TargetMean = None,
    target_std: TargetStd = None,
    bins: Bins = DEFAULT_BINS,
    grid: Grid = DEFAULT_GRID,
    sample: Sample = DEFAULT_SAMPLE,
    seed: Annotated[int, typer.Option(help="Seed of the image and point subsamples.")] = 0,
    scheduler: SchedulerOpt = "local",
    workers: Workers = None,
    strict: Strict = False,
    overwrite: Overwrite = False,
    bit_depth: BitDepth = None,
    bayer: Bayer = None,
    srgb: Srgb = None,
    max_pixels: MaxPixels = None,
    exposure: ExposureOpt = "auto",
) -> None:
    """Fit, correct, evaluate and report in one go; metrics.json lands beside the images.

    Every input is checked before anything is written. Rerun with the same arguments after
    an interruption (Ctrl-C, a kill), it keeps the stages finished (and the corrected
    images written) and does the rest.
    """

    fitting = FitOptions(target_mean=target_mean, target_std=target_std, bins=bins, grid=grid,
                         sample=sample or None, seed=seed, robust=robust, exposure=exposure,
                         reject_outliers=reject_outliers, lighting=lighting.value, rig=rig)
    image = image_options(bit_depth, bayer, srgb, max_pixels)
    with staged_progress() as stage:
        # run's progress: a stage name -> that stage's callback
        execution = ExecOptions(scheduler=scheduler, workers=workers, strict=strict,
                                image=image, progress=stage)
        result = pipeline.run_survey(survey, out, mode=mode, compare=compare, fmt=fmt,
                                     output_encoding=output_encoding, truth=truth,
                                     report=make_report,
                                     command=shlex.join(["seacolour", *sys.argv[1:]]),
                                     overwrite=overwrite, **fitting.keywords(),
                                     **execution.keywords())
    if result.metrics:
        _print_metrics(result.metrics)
    typer.echo(f"corrected images: {result.images}")
    typer.echo(f"model: {result.model}")
    if result.metrics_file:
        typer.echo(f"metrics: {result.metrics_file}")
    if result.texture:
        typer.echo(f"textured model: {result.texture}")
    if result.report:
        typer.echo(f"report: {result.report}")


@app.command()
@handle_errors
def texture(
    survey: Annotated[Path, typer.Argument(help="Survey folder (needs sfm/, ranges/, mesh).")],
    images: Annotated[Path, typer.Option(help="Images to project: raw images/ or a "
                                         "corrected set.")],
    out: Annotated[Path, typer.Option(help="FILE.ply (vertex colours), FILE.obj (+ .mtl and "
                                      "texture PNG) or FILE.glb (texture atlas).")],
    mesh: Annotated[Path | None, typer.Option(help="Mesh (default: SURVEY/mesh.ply|obj).")
                    ] = None,
    max_views: Annotated[int, typer.Option("--max-views", min=1,
                                           help="Best views kept per surface point.")] = 8,
    scheduler: SchedulerOpt = "local",
    workers: Workers = None,
    strict: Strict = False,
    overwrite: Overwrite = False,
    bit_depth: BitDepth = None,
    bayer: Bayer = None,
    srgb: Srgb = None,
    max_pixels: MaxPixels = None,
) -> None:
    """Project an image set onto the survey mesh: a colour-consistent textured model."""

    with progress_bar("texture") as bar:
        result = texture_model(survey, images, out, mesh=mesh, max_views=max_views,
                               options=image_options(bit_depth, bayer, srgb, max_pixels),
                               progress=bar,
                               scheduler=scheduler, workers=workers, strict=strict,
                               overwrite=overwrite)
    if result.unseen:
        log.warning("%d of %d surface points are seen by no image (coloured black)",
                    result.unseen, result.points)
    typer.echo(f"textured model ({result.kind}): {result.path}")


@app.command()
@handle_errors
def consistency(
    survey: Annotated[Path, typer.Argument(help="Survey folder (needs sfm/, ranges/, mesh).")],
    images: Annotated[list[str], typer.Option(
        help="Image set to compare, as NAME=DIR or DIR (named after the folder); repeat it, "
             "e.g. --images raw=SURVEY/images --images attenuation=RUN/images.")],
    out: Annotated[Path, typer.Option(help="Folder for the maps, meshes and JSON.")],
    min_views: Annotated[int, typer.Option("--min-views", min=2,
                                           help="Views a vertex needs to count.")] = 3,
    overwrite: Overwrite = False,
    bit_depth: BitDepth = None,
    bayer: Bayer = None,
    srgb: Srgb = None,
    max_pixels: MaxPixels = None,
) -> None:
    """Per-vertex variance across overlapping views (paper Sec. IV), side by side per set.

    Also compares the sets region by region, from one map cell to half the
    survey, by the variance and by the relative variance (its share of the
    region's texture variance): the fraction of regions where each is lower.
    """

    sets = _image_sets(images)
    with progress_bar("consistency") as bar:
        result = consistency_survey(survey, sets, out, min_views=min_views,
                                    options=image_options(bit_depth, bayer, srgb, max_pixels),
                                    overwrite=overwrite, progress=bar)
    _print_regions(result.summary["regions"], list(result.sets))
    for name, path in result.files.items():
        typer.echo(f"{name}: {path}")


def _image_sets(texts: list[str]) -> dict[str, Path]:
    """``--images NAME=DIR`` (or ``DIR``, named after the folder) values, in order.

    A name given twice is refused: a dict would keep only the last folder, silently.
    """
    sets: dict[str, Path] = {}
    for text in texts:
        name, sep, folder = text.rpartition("=")
        if not folder:
            raise _Exit(f"--images {text!r}: no folder after '='")
        path = Path(folder)
        if sep and not name:
            raise _Exit(f"--images {text!r}: no set name before '='")
        name = name or path.name
        if name in sets:
            raise _Exit(f"--images: image set name {name!r} given twice ({sets[name]} and "
                        f"{path}); name each set once, e.g. --images raw={sets[name]}")
        sets[name] = path
    return sets


def _print_regions(regions: list[dict], names: list[str]) -> None:
    from rich.console import Console
    from rich.table import Table


    pairs = later_pairs(names)
    if not pairs:
        return
    table = Table(title="fraction of regions where a set is lower: variance / relative "
                        "variance")
    table.add_column("region side", justify="right")
    table.add_column("regions", justify="right")
    for a, b in pairs:
        table.add_column(f"{a} < {b}", justify="right")

    def fraction(value: float | None) -> str:
        return "-" if value is None else f"{value:.2f}"

    for row in regions:
        table.add_row(f"{row['size']:.3g}", str(row["regions"]),
                      *(f"{fraction(row['lower_than'][a][b])} / "
                        f"{fraction(row['relative_lower_than'][a][b])}" for a, b in pairs))
    Console().print(table)


@app.command()
@handle_errors
def report(
    run_dir: Annotated[Path, typer.Argument(help="A `seacolour run` folder (metrics.json, "
                                            "model.npz, images/, plots/, ...).")],
    out: Annotated[Path | None, typer.Option(help="Report folder (default: RUN_DIR/report).")
                   ] = None,
    survey: Annotated[Path | None, typer.Option(help="The survey (default: the one recorded "
                                                "in the model).")] = None,
    overwrite: Overwrite = False,
    bit_depth: BitDepth = None,
    bayer: Bayer = None,
    srgb: Srgb = None,
    max_pixels: MaxPixels = None,
) -> None:
    """One static HTML page (works from file://, no server): metrics, plots, 3D view."""

    index = write_report(run_dir, out, survey=survey, overwrite=overwrite,
                         options=image_options(bit_depth, bayer, srgb, max_pixels))
    typer.echo(f"report: {index}")


def _track_b_text(tracks: dict) -> str:
    """The tracks' b per channel with its error and weight, grey world's, and the b used."""
    def values(key: str) -> str:
        return " / ".join("n/a" if v is None or v != v else f"{v:.3g}"
                          for v in tracks.get(key) or [None] * 3)

    parts = []
    for channel, b, error, weight in zip("RGB", tracks["b"], tracks["error"],
                                         tracks.get("weight") or [0.0] * 3, strict=True):
        value = "n/a" if b is None or b != b else f"{b:.3g} +/- {error:.2g}"
        parts.append(f"{channel} {value} (weight {100 * weight:.0f}%)")
    return (f"{', '.join(parts)}; per-range grey world's {values('grey_world_b')} "
            f"(+/- {values('grey_world_error')}); used {values('used')}")


@app.command()
@handle_errors
def inspect(
    model: Annotated[Path, typer.Argument(help="Model file.")],
    json_out: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")
                        ] = False,
) -> None:
    """A readable summary of a model: mode, target, sizes, samples, fallbacks, parameters."""

    summary = model_summary(load_model(model))
    if json_out:
        typer.echo(json.dumps(summary, indent=2))
        return
    size = summary["image_size"]
    lines = [f"model: {model}",
             f"mode: {summary['mode']}   target mean {summary['target']['mean']:g}, "
             f"std {summary['target']['std']:g}",
             f"image size: {size['width']}x{size['height']}   grid stride: {summary['grid']}"]
    samples = summary["samples"]
    if samples:
        px = samples.get("pixel_samples", {})
        lines.append(f"images: {samples.get('images')} ({samples.get('images_with_range')} "
                     f"with range maps); samples per pixel: min {px.get('min')}, median "
                     f"{px.get('median')}, max {px.get('max')}")
    if "bins" in summary:
        lo, hi = summary["range"]
        units = summary["survey"].get("range_units", "range-map units")
        lines.append(f"range bins: {summary['bins']} over {lo:.3g} to {hi:.3g} {units}"
                     + ("" if units == "metres" else " (b is per model unit)"))
        total = sum(summary["fallbacks"].values())
        parts = ", ".join(f"{name} {count} ({100 * count / max(total, 1):.1f}%)"
                          for name, count in summary["fallbacks"].items())
        lines.append(f"fits per cell and channel: {parts}")
        tracks = summary.get("b_tracks")
        if tracks:
            lines.append(f"attenuation b on {max(tracks['observations'])} SfM track "
                         f"observations: {_track_b_text(tracks)}")
    mv = summary.get("multiview")
    if mv:
        units = "1/m" if (summary["survey"] or {}).get("range_units", "metres") == "metres" \
            else "1/model unit"
        b = mv["attenuation"]
        lines.append(f"multiview: water attenuation b R {b['R']:.4g}, G {b['G']:.4g}, "
                     f"B {b['B']:.4g} {units}; backscatter "
                     + ", ".join(f"{k} {v:.3g}" for k, v in mv["backscatter"].items()))
        strobes = "; ".join("(" + ", ".join(f"{v:+.3f}" for v in st["position"]) + ")"
                            for st in mv["rig"]["strobes"])
        lighting = mv.get("lighting", "strobes")
        lines.append(f"  lighting: {lighting}"
                     + (f" ({mv['notes']['lighting']})" if (mv.get("notes") or {}).get(
                         "lighting") else ""))
        lines.append("  normals: " + ((mv.get("notes") or {}).get("normals") or (
            f"smoothed over {mv.get('normal_smoothing', 0.01):.0%} of the image's side")))
        if lighting != "sun":
            beam = mv.get("beam_profile")
            shape = (f"beam cos^{mv['rig']['beam_exponent']:g}" if beam is None else
                     "beam (G) " + ", ".join(f"{a:g} deg {v:.2f}" for a, v in
                                             zip(beam["degrees"], beam["G"], strict=True)))
            lines.append(f"  strobes ({'fitted' if mv['rig_fitted'] else 'given'}, camera "
                         f"frame): {strobes}; {shape}")
            powers = mv.get("strobe_power")
            if powers:
                lines.append("  strobe power (relative to the first) R/G/B: " + "; ".join(
                    "/".join(f"{p[c]:.2f}" for c in "RGB") for p in powers))
        if mv.get("ambient"):
            lines.append("  ambient light (median per image) R/G/B: "
                         + "/".join(f"{mv['ambient'][c]:.3g}" for c in "RGB"))
        if mv.get("view_gain_spread"):
            lines.append(f"  per-image exposure gains fitted: brightest/darkest "
                         f"{mv['view_gain_spread']:.2f}x")
        lines.append("  residual disagreement across views (log, robust): "
                     + ", ".join(f"{k} {v:.3f}" for k, v in mv["residual"].items())
                     + f"; {mv['points']} points, {mv['observations']} observations")
    lines += _selection_lines(summary.get("selection"))
    exposure = summary.get("exposure")
    if exposure:
        gains = exposure["gains"]
        lines.append(f"exposure ({exposure['source']}): {len(gains)} images, brightest/darkest "
                     f"{exposure['spread']:.2f}x"
                     + (f", residual {exposure['residual']:.3f} (log); brightness falls "
                        f"with range as {exposure.get('fall_off', '?')}"
                        + _EVIDENCE_WORDS.get(exposure.get("lighting_evidence", ""), "")
                        if exposure["source"] == "correspondences" else ""))
        free = exposure.get("free_gains") or {}
        if free:
            lines.append(f"  exposure only (none, greyworld): brightest/darkest "
                         f"{max(free.values()) / min(free.values()):.2f}x; the other modes "
                         "use gains uncorrelated with the frames' range")
    survey = summary["survey"]
    if survey:
        lines.append(f"survey: {survey.get('root')} ({survey.get('images')} images, "
                     f"{survey.get('images_used')} used for the statistics)")
        for message in survey.get("skipped") or []:
            lines.append(f"  skipped (unreadable): {message}")
        for message in survey.get("assumptions") or []:
            lines.append(f"  assumption not met: {message}")
    lines.append("parameters per channel (min / median / max):")
    for name, per_channel in summary["parameters"].items():
        cells = []
        for channel, values in per_channel.items():
            cells.append(f"{channel} " + ("-" if values is None else
                                          " / ".join(f"{v:.4g}" for v in values)))
        lines.append(f"  {name:10s} " + "   ".join(cells))
    typer.echo("\n".join(lines))


# Lines C libraries print straight to file descriptor 2, past Python's sys.stderr: libpng
# and libjpeg (through OpenCV) on files that decode all the same, OpenCV's own log, and
# COLMAP's glog lines. The one-line contract leaves no room for them: -v logs them.
_NATIVE_NOISE = re.compile(
    rb"(libpng (warning|error): |Corrupt JPEG data|Premature end of JPEG file|"
    rb"Warning: unknown JFIF|\[ WARN:\d+@|\[ERROR:\d+@|"
    rb"[IWEF](?:\d{4})?\d{4} \d\d:\d\d:\d\d\.\d+ )")  # glog: [IWEF][YYYY]MMDD hh:mm:ss.us
_NOISE_STARTS = (b"libpng", b"Corrupt", b"Premature", b"Warning: unk", b"[ WARN", b"[ERROR")


def _maybe_noise(pending: bytes) -> bool:
    """Whether a partial line could still turn out to be native noise (then hold it)."""
    if _NATIVE_NOISE.match(pending):
        return True
    head = pending[:12]
    if head[:1] in (b"I", b"W", b"E", b"F") and head[1:5].isdigit():
        return True  # glog's "W1217 11:30:00.123456 ..." (newer: "W20261217 ...")
    return any(start.startswith(head) or head.startswith(start) for start in _NOISE_STARTS)


@contextmanager
def native_stderr_filtered() -> Iterator[None]:
    """Filter :data:`_NATIVE_NOISE` lines out of file descriptor 2 for the duration.

    fd 2 becomes a pipe; a thread relays everything else (Python's own stderr, the progress
    bars) to the real stderr as it arrives, and logs the noise at debug level. Used by
    :func:`main` only: in-process callers (tests) keep their file descriptors.
    """
    try:
        sys.stderr.flush()
        saved = os.dup(2)
        read, write = os.pipe()
        os.dup2(write, 2)
        os.close(write)
    except (OSError, ValueError, AttributeError):  # no usable fd 2: nothing to filter
        yield
        return

    def relay() -> None:
        pending = b""
        while True:
            try:
                chunk = os.read(read, 65536)
            except OSError:
                break
            if not chunk:
                break
            pending += chunk
            *lines, pending = pending.split(b"\n")
            out = []
            for line in lines:
                if _NATIVE_NOISE.match(line):
                    # Straight to the real stderr, not through the logger: its handler
                    # writes to fd 2, this very pipe, which would block this reader.
                    if log.isEnabledFor(logging.DEBUG):
                        out.append(b"debug: native stderr: " + line + b"\n")
                else:
                    out.append(line + b"\n")
            if pending and not _maybe_noise(pending):
                out.append(pending)
                pending = b""
            if out:
                try:
                    os.write(saved, b"".join(out))
                except OSError:
                    break
        if pending and not _NATIVE_NOISE.match(pending):
            try:
                os.write(saved, pending)
            except OSError:
                pass

    thread = threading.Thread(target=relay, name="seacolour-stderr", daemon=True)
    thread.start()
    _TERMINAL[0] = os.isatty(saved)
    try:
        yield
    finally:
        _TERMINAL[0] = None
        try:
            sys.stderr.flush()
        except (OSError, ValueError):
            pass
        os.dup2(saved, 2)  # closes the pipe's last write end: the relay sees EOF
        thread.join(timeout=5.0)  # worker processes may still hold the pipe: do not hang
        if not thread.is_alive():
            os.close(read)
            os.close(saved)


def main() -> None:
    """Console-script entry point."""
    with native_stderr_filtered():
        try:
            app(standalone_mode=True)
        except SystemExit as done:
            code = done.code
        else:
            code = 0
    sys.exit(code)
