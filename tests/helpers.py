"""Helpers shared by the tests that drive the CLI with malformed or hostile input.

The one-line error contract, checked one way everywhere: a refused run exits with code 1
(2 for a flag value typer refuses), prints no traceback and exactly one ``error: ...`` line
naming the input and the problem, and writes or changes nothing (:func:`snapshot` before and
after). ``tests/`` is on ``sys.path`` (pyproject's ``pythonpath``), so a test file imports
these as ``from helpers import ...``; the small simulated survey they run on is the
``small_sim`` fixture of ``conftest.py`` (``survey`` and ``model`` are private copies of it
and of its pixel-mode model).
"""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import time
from collections.abc import Callable, Iterable
from pathlib import Path

from typer.testing import CliRunner, Result

from seacolour.cli import app

runner = CliRunner()

#: The small survey of ``conftest.small_sim``: here, so a test file can name its size.
SMALL_N_IMAGES = 6
SMALL_SIZE = (64, 48)  # width, height

_BLOCK = 1 << 20  # files are hashed in 1 MiB blocks: a multi-GB sparse file costs no memory


def invoke(args: Iterable[object], *, quiet: bool = True) -> Result:
    """The CLI in process on ``args`` (``-q`` by default: progress bars would be output too)."""
    return runner.invoke(app, ["-q"] * quiet + [str(a) for a in args])


def _digest(path: Path, max_bytes: int | None) -> str:
    digest = hashlib.sha256()
    left = max_bytes
    with open(path, "rb") as f:
        while left is None or left > 0:
            block = f.read(_BLOCK if left is None else min(_BLOCK, left))
            if not block:
                break
            digest.update(block)
            if left is not None:
                left -= len(block)
    return digest.hexdigest()


def snapshot(folder: Path, *, max_bytes: int | None = None) -> dict[str, tuple]:
    """Every path under ``folder``, to compare before and after a run.

    Files by size, mtime and a SHA-256 of their content (of the first ``max_bytes`` only
    when given: the multi-GB files of the resource tests), folders by name, symbolic links
    by their target (and, when it is a file, by that file too; a broken link is no error).
    Links to folders are not followed.
    """
    out: dict[str, tuple] = {}
    for path in sorted(folder.rglob("*")):
        rel = str(path.relative_to(folder))
        if path.is_symlink():
            target = ("link", os.readlink(path))
            out[rel] = target + (_file(path, max_bytes) if path.is_file() else ())
        elif path.is_dir():
            out[rel] = ("dir",)
        else:
            out[rel] = _file(path, max_bytes)
    return out


def _file(path: Path, max_bytes: int | None) -> tuple:
    st = path.stat()
    return (st.st_size, st.st_mtime_ns, _digest(path, max_bytes))


def one_line(result: Result, *expected: str, code: int = 1) -> str:
    """A refused run: exit ``code``, no traceback, and every ``expected`` text in its output.

    With code 1 the output must be one ``error: ...`` line (returned) holding every
    ``expected``; with code 2 (a usage error) it is typer's usage box, several lines by
    design, and the whole output is returned.
    """
    output = result.output
    assert "Traceback" not in output, output
    assert result.exit_code == code, (result.exit_code, output, result.exception)
    if code == 2:
        for text in expected:
            assert text in output, output
        return output
    lines = [line for line in output.splitlines() if line.strip()]
    assert len(lines) == 1, output
    assert lines[0].startswith("error: "), output
    for text in expected:
        assert text in lines[0], (text, lines[0])
    return lines[0]


def refused(folder: Path, args: Iterable[object], *expected: str, code: int = 1) -> str:
    """``args`` is refused (:func:`one_line`) and leaves everything under ``folder`` as it
    was: no input touched, nothing written there. Returns the error line."""
    before = snapshot(folder)
    line = one_line(invoke(args), *expected, code=code)
    assert snapshot(folder) == before, [str(a) for a in args]
    return line


def kill_when(command: list[str], ready: Callable[[], bool], *, cwd: Path | None = None,
              timeout: float = 120.0) -> None:
    """Start ``command`` and SIGKILL it as soon as ``ready()`` holds (polled every 5 ms);
    fail if it ends first or ``timeout`` seconds pass."""
    process = subprocess.Popen(command, cwd=cwd, stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE)
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline and process.poll() is None:
            if ready():
                process.send_signal(signal.SIGKILL)
                break
            time.sleep(0.005)
        process.wait(timeout=timeout)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
        stderr = process.stderr.read().decode()
        process.stderr.close()
    assert process.returncode == -signal.SIGKILL, \
        f"the stage finished before it could be killed: {stderr}"


def mesh_as_obj(survey: Path) -> Path:
    """Replace a survey's ``mesh.ply`` by the same mesh as ``mesh.obj``; its path."""
    import trimesh

    from seacolour.sfm.mesh import read_mesh

    vertices, faces = read_mesh(survey / "mesh.ply")
    (survey / "mesh.ply").unlink()
    trimesh.Trimesh(vertices, faces, process=False).export(survey / "mesh.obj")
    return survey / "mesh.obj"
