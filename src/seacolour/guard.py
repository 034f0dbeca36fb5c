"""Guards against data loss: output-folder locks and "never write into the inputs".

Two rules every stage that writes follows:

* :func:`check_output` (and :func:`check_outputs`) before anything is written: an output
  path must not be, or lie inside, a survey input (``images/``, ``ranges/``, ``sfm/``, the
  mesh) or another input the stage reads (an ``--images`` set, a ``--truth`` folder).
  Paths are compared after resolving symlinks, so a link to ``images/`` is caught too.
* :func:`output_lock` around the writing: an exclusive ``flock`` on
  ``FOLDER/.seacolour.lock``, so that two jobs writing into one folder cannot interleave
  their outputs. The second job fails at once naming the holder (pid, job, start time); the
  kernel releases the lock when the holder exits, however it exits, and a holder that exits
  normally also removes the file, so it never stays among the outputs.
"""

from __future__ import annotations

import datetime
import errno
import json
import os
import sys
import threading
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from seacolour.errors import SeacolourError
from seacolour.layout import IMAGES_DIR, LOCK_NAME, MESH_NAMES, RANGES_DIR, SFM_DIR
from seacolour.survey.contract import Survey
from seacolour.survey.io import WriteError, missing_folders, remove_empty_folders

__all__ = ["LOCK_NAME", "FolderBusyError", "OutputPathError", "check_not_in_use", "check_output",
           "check_output_folder", "check_outputs", "output_lock", "survey_inputs"]

# Folders this process holds, so that a stage inside another (``run`` calls ``correct``)
# can take the lock of the folder its caller already holds: flock would refuse a second
# open file description of the same file, even in the same process.
_HELD: dict[str, tuple[int, int]] = {}  # resolved folder -> (thread id, depth)
_HELD_LOCK = threading.Lock()


class OutputPathError(SeacolourError):
    """An output path that would replace or add to an input, or that cannot be a folder."""


class FolderBusyError(OSError):
    """An output folder locked by another seacolour job; the message names the holder."""


def _resolved(path: Path) -> list[Path]:
    """The places a write to ``path`` may land: through its folder, and through itself.

    A write replaces ``path``'s last component (atomic rename), so only its folder's
    symlinks matter; a file link that points at an input is refused as well, being the
    safer reading.
    """
    path = Path(os.path.abspath(path))
    places = {path.parent.resolve() / path.name, path.resolve()}
    return sorted(places)


def _inside(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


def survey_inputs(survey: object, *, writes_ranges: bool = False) -> list[tuple[Path, str]]:
    """The input paths of a survey folder no stage may write into, with their names.

    Parameters
    ----------
    survey : path-like or seacolour.survey.Survey
        The survey folder (or a discovered one).
    writes_ranges : bool
        The stage makes the range maps (``ranges``): ``ranges/`` is then its output.

    Returns
    -------
    list of (Path, str)
        ``images/``, ``ranges/`` (unless ``writes_ranges``), ``sfm/``, ``mesh.ply`` and
        ``mesh.obj`` (and the discovered mesh), whether or not they exist.
    """
    # (not getattr(survey, "root"): every Path has a .root too, "/")
    root = survey.root if isinstance(survey, Survey) else Path(survey)
    names = [IMAGES_DIR, SFM_DIR, *MESH_NAMES]
    if not writes_ranges:
        names.insert(1, RANGES_DIR)
    found = [(root / name, name) for name in names]
    mesh = survey.mesh if isinstance(survey, Survey) else None
    if mesh is not None:
        found.append((Path(mesh), Path(mesh).name))
    return found


def check_output(path: str | os.PathLike, survey: object = None, *,
                 inputs: Iterable[str | os.PathLike | None] = (), what: str = "outputs",
                 writes_ranges: bool = False) -> Path:
    """Refuse an output path that is, or lies inside, an input.

    Parameters
    ----------
    path : path-like
        An output file or folder the stage is about to write (or write into).
    survey : path-like or Survey, optional
        The survey the stage reads: its ``images/``, ``ranges/``, ``sfm/`` and mesh are
        inputs (:func:`survey_inputs`).
    inputs : iterable of path-like
        Other inputs of the stage (an image set, a truth folder, a mesh file); None entries
        are skipped.
    what : str
        What the stage writes there, for the message (``"corrected images"``).
    writes_ranges : bool
        The stage is ``ranges``: ``ranges/`` is its output, not an input.

    Returns
    -------
    pathlib.Path
        ``path`` as given.

    Raises
    ------
    OutputPathError
        ``PATH: refusing to write WHAT into an input folder (INPUT)`` or ``PATH: refusing
        to replace an input file (INPUT)``.
    """
    path = Path(path)
    protected: list[tuple[Path, str]] = []
    if survey is not None:
        protected += survey_inputs(survey, writes_ranges=writes_ranges)
    protected += [(Path(p), str(p)) for p in inputs if p is not None]
    places = _resolved(path)
    for source, _ in protected:
        target = Path(os.path.abspath(source)).resolve()
        for place in places:
            if not _inside(place, target):
                continue
            if place == target and not target.is_dir():
                raise OutputPathError(f"{path}: refusing to replace an input file ({source})")
            raise OutputPathError(f"{path}: refusing to write {what} into an input folder "
                                  f"({source})")
    if path.exists() and not path.is_symlink() and not (path.is_file() or path.is_dir()):
        # a device (/dev/full) or a FIFO: the atomic rename would replace it by a file
        raise OutputPathError(f"{path}: exists and is not a regular file; refusing to replace "
                              "it")
    return path


def check_outputs(paths: Iterable[str | os.PathLike], survey: object = None, *,
                  inputs: Iterable[str | os.PathLike | None] = (), what: str = "outputs",
                  writes_ranges: bool = False) -> None:
    """:func:`check_output` for each of ``paths`` (the inputs resolved once per path)."""
    inputs = list(inputs)
    for path in paths:
        check_output(path, survey, inputs=inputs, what=what, writes_ranges=writes_ranges)


def check_output_folder(folder: str | os.PathLike) -> Path:
    """Refuse an output folder path that names an existing file (or lies below one).

    Raises
    ------
    OutputPathError
        ``FOLDER: exists and is not a folder``.
    """
    folder = Path(folder)
    for part in (folder, *folder.parents):
        if part.exists() and not part.is_dir():
            raise OutputPathError(f"{part}: exists and is not a folder")
        if part.is_dir():
            break
    return folder


def _holder(fd: int) -> str:
    """The holder's description from an open lock file, as the message shows it."""
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        record = json.loads(os.read(fd, 65536).decode("utf-8", "replace") or "{}")
        return (f"pid {record.get('pid', '?')}, {record.get('job', '?')}, "
                f"started {record.get('started', '?')}")
    except (OSError, ValueError, AttributeError):
        return "holder unknown"  # it has the lock but has not yet written who it is


def check_not_in_use(folder: str | os.PathLike, depth: int = 2) -> None:
    """Refuse a folder that a running job holds, or any folder below it to ``depth`` levels.

    For a job that deletes a whole folder (``simulate --overwrite``): a ``fit`` holding
    ``SURVEY/seacolour`` reads the images that would go.

    Raises
    ------
    FolderBusyError
        ``FOLDER: in use by another seacolour job (pid N, JOB, started TIME)``.
    """
    try:
        import fcntl
    except ImportError:  # not POSIX: no flock, nothing can be held
        return
    folder = Path(folder)
    if not folder.is_dir():
        return
    patterns = [LOCK_NAME, *("/".join(["*"] * k + [LOCK_NAME]) for k in range(1, depth + 1))]
    for pattern in patterns:
        for lock in sorted(folder.glob(pattern)):
            try:
                fd = os.open(lock, os.O_RDONLY)
            except OSError:
                continue  # gone since (its job ended)
            try:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError as exc:
                    if exc.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                        raise FolderBusyError(f"{lock.parent}: in use by another seacolour "
                                              f"job ({_holder(fd)})") from None
                    raise
                fcntl.flock(fd, fcntl.LOCK_UN)
            finally:
                os.close(fd)


@contextmanager
def output_lock(folder: str | os.PathLike, job: str) -> Iterator[Path]:
    """Hold an exclusive lock on an output folder while a job writes into it.

    The lock is ``flock`` on ``FOLDER/.seacolour.lock``, which records the holder (pid,
    job, start time, command line). The kernel drops the lock when the holder's process
    ends, killed or not; on a normal exit (or an exception) the file is removed too. The
    same thread may take a lock it already holds (``run`` holds its folder while
    ``correct`` writes into it). A folder the lock had to create is removed again if the
    job left nothing in it, so a job that fails early writes nothing.

    Parameters
    ----------
    folder : path-like
        The output folder (created if missing).
    job : str
        The job's name for the message other jobs get (``"correct"``).

    Yields
    ------
    pathlib.Path
        The lock file.

    Raises
    ------
    FolderBusyError
        ``FOLDER: in use by another seacolour job (pid N, JOB, started TIME)``.
    OutputPathError
        ``FOLDER`` is (or lies below) an existing file.
    OSError
        The folder or the lock file cannot be made; the message names it.
    """
    try:
        import fcntl
    except ImportError:  # not POSIX (Windows): no flock; the job runs unlocked
        fcntl = None
    folder = check_output_folder(folder)
    key = str(Path(os.path.abspath(folder)).resolve())
    me = threading.get_ident()
    with _HELD_LOCK:
        owner = _HELD.get(key)
        if owner is not None and owner[0] == me:
            _HELD[key] = (me, owner[1] + 1)
            nested = True
        else:
            nested = False
    lock = folder / LOCK_NAME
    if nested or fcntl is None:
        try:
            yield lock
        finally:
            if nested:
                with _HELD_LOCK:
                    _HELD[key] = (me, _HELD[key][1] - 1)
        return
    # the folders the lock makes (the output folder and missing parents): removed again when
    # the job wrote nothing
    created = missing_folders(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise WriteError(exc.errno, f"{folder}: cannot create the output folder "
                                    f"({exc.strerror or exc})") from None
    try:
        fd = _acquire(lock, folder, fcntl)
    except OSError:
        remove_empty_folders(created)
        raise
    with _HELD_LOCK:
        _HELD[key] = (me, 1)
    try:
        record = {"pid": os.getpid(), "job": job,
                  "started": datetime.datetime.now(datetime.timezone.utc).isoformat(
                      timespec="seconds"),
                  "command": " ".join(sys.argv)}
        os.ftruncate(fd, 0)
        os.write(fd, (json.dumps(record) + "\n").encode())
        yield lock
    finally:
        with _HELD_LOCK:
            _HELD.pop(key, None)
        # Unlink while still holding it: a job waiting on this file then sees that it is
        # no longer the one at the path and takes the new one (see _acquire).
        try:
            lock.unlink(missing_ok=True)
        finally:
            os.close(fd)
        remove_empty_folders(created)


def _acquire(lock: Path, folder: Path, fcntl) -> int:
    """Open and flock ``lock``; the descriptor, or FolderBusyError naming the holder."""
    while True:
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise WriteError(exc.errno, f"{folder}: cannot create the lock file {LOCK_NAME} "
                                        f"({exc.strerror or exc})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = _holder(fd)
            os.close(fd)
            if exc.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise FolderBusyError(
                    f"{folder}: in use by another seacolour job ({holder})") from None
            raise WriteError(exc.errno, f"{lock}: cannot lock ({exc.strerror or exc})"
                             ) from None
        # The previous holder may have removed the file between our open and our flock:
        # then we locked a file nobody else will ever look at; retry on the current one.
        try:
            same = os.path.samestat(os.fstat(fd), os.stat(lock))
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(fd)
