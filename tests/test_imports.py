"""The import graph: every module imports on its own, and a ratchet on hidden imports.

Two kinds of import hide the package's real structure (issue #15):

- a *function-level import* of a ``seacolour`` module (``def f(): from seacolour.x import y``)
  keeps a dependency, and sometimes a cycle, out of sight of anyone reading the module's head;
- a *cross-stage private import*: one stage (a top-level module or subpackage of
  ``seacolour``, such as ``texture`` or ``sfm``) using another stage's ``_private`` name.

Both are counted by walking the AST of the source, so the counts need no import. Today there
are many of both; the tests assert the counts do not grow. Lower the constants as imports are
moved or made public; the goal is zero. ``python tests/test_imports.py`` lists them.
"""

from __future__ import annotations

import ast
import functools
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

import seacolour

PACKAGE = Path(seacolour.__file__).resolve().parent

# The counts on 2026-12-17, before the refactoring of issue #15 began (import statements, not
# names: ``from x import a, b`` counts once). They may only go down; the goal is zero.
FUNCTION_LEVEL_IMPORTS = 0
CROSS_STAGE_PRIVATE_IMPORTS = 0
# Cycles that only function-level imports keep from failing: none left (pipeline <-> report
# went with seacolour.layout; correspondence <-> evaluate, survey.encoding <-> survey.io with
# the moves of #15).
HIDDEN_IMPORT_CYCLES = 0

# ``python -m seacolour`` runs the CLI when imported: it is not a library module.
NOT_IMPORTABLE = {"seacolour.__main__"}


@dataclass(frozen=True)
class Finding:
    """One import the checker flags: where it is and what it imports."""

    module: str
    line: int
    target: str

    def __str__(self) -> str:
        return f"{self.module}:{self.line}: {self.target}"


def module_files(package: Path = PACKAGE) -> dict[str, Path]:
    """Every module of the package by its dotted name (``seacolour.sfm.mesh``), sorted."""
    root = package.parent
    names = {}
    for path in sorted(package.rglob("*.py")):
        parts = path.relative_to(root).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        names[".".join(parts)] = path
    return names


def _is_package(path: Path) -> bool:
    return path.name == "__init__.py"


def _absolute(module: str, path: Path, node: ast.ImportFrom) -> str:
    """The absolute module name of a ``from ... import`` (relative ones resolved)."""
    if not node.level:
        return node.module or ""
    # ``from . import x`` in a package's __init__ is relative to the package itself.
    parts = module.split(".")
    base = parts if _is_package(path) else parts[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imported_modules(module: str, path: Path, node: ast.Import | ast.ImportFrom,
                      known: dict[str, Path]) -> list[str]:
    """The ``seacolour`` modules one import statement loads (the most specific name of each)."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names if alias.name.split(".")[0] == "seacolour"]
    source = _absolute(module, path, node)
    if source.split(".")[0] != "seacolour":
        return []
    # ``from seacolour.sfm import model`` loads the submodule; ``from seacolour.sfm import
    # run_sfm`` only the package.
    return sorted({f"{source}.{a.name}" if f"{source}.{a.name}" in known else source
                   for a in node.names})


def _stage(name: str) -> str:
    """The top-level part of the package a module belongs to: ``seacolour.sfm.mesh`` -> sfm."""
    parts = name.split(".")
    return parts[1] if len(parts) > 1 else ""


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _imports(tree: ast.Module) -> tuple[list[ast.Import | ast.ImportFrom],
                                        list[ast.Import | ast.ImportFrom]]:
    """The import statements run when the module is imported, and those inside a function
    (methods and nested functions too), in one walk."""
    outside: list[ast.Import | ast.ImportFrom] = []
    inside: list[ast.Import | ast.ImportFrom] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import | ast.ImportFrom):
                (inside if in_function else outside).append(child)
            else:
                visit(child, in_function or isinstance(child, ast.FunctionDef
                                                       | ast.AsyncFunctionDef | ast.Lambda))

    visit(tree, False)
    return outside, inside


@functools.cache
def _parse_text(text: str, filename: str) -> ast.Module:
    return ast.parse(text, filename=filename)


def _parse(path: Path) -> ast.Module:
    # Keyed on the text: each test walks the same files, and one rewritten is parsed again.
    return _parse_text(path.read_text(encoding="utf-8"), str(path))


def function_level_imports(known: dict[str, Path] | None = None) -> list[Finding]:
    """Every import of a ``seacolour`` module made inside a function, one per statement."""
    known = module_files() if known is None else known
    findings = []
    for module, path in known.items():
        for node in _imports(_parse(path))[1]:
            targets = _imported_modules(module, path, node, known)
            if targets:
                findings.append(Finding(module, node.lineno, ", ".join(targets)))
    return findings


def _module_aliases(module: str, path: Path, tree: ast.Module,
                    known: dict[str, Path]) -> dict[str, str]:
    """Local names bound to a ``seacolour`` module anywhere in the file -> the module."""
    aliases = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name in known:
                    # ``import seacolour.x`` binds ``seacolour``; ``import seacolour.x as y``
                    # binds ``y`` to seacolour.x.
                    if alias.asname:
                        aliases[alias.asname] = alias.name
                    else:
                        aliases[alias.name.split(".")[0]] = alias.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom):
            source = _absolute(module, path, node)
            for alias in node.names:
                if f"{source}.{alias.name}" in known:
                    aliases[alias.asname or alias.name] = f"{source}.{alias.name}"
    return aliases


def _dotted(node: ast.expr) -> list[str] | None:
    """``a.b.c`` -> ["a", "b", "c"]; None for anything but a chain of names."""
    if isinstance(node, ast.Name):
        return [node.id]
    if isinstance(node, ast.Attribute):
        head = _dotted(node.value)
        return None if head is None else [*head, node.attr]
    return None


def cross_stage_private_imports(known: dict[str, Path] | None = None) -> list[Finding]:
    """Every use of another stage's private name or module, by import or by attribute.

    Flags ``from seacolour.texture import _clean`` and ``texture._clean`` (``texture`` a
    module alias) in a module outside ``texture``, and imports of a private module
    (``seacolour.simulate._kernels``) from outside ``simulate``. Within one stage private
    names are shared freely.
    """
    known = module_files() if known is None else known
    findings = []
    for module, path in known.items():
        tree = _parse(path)
        stage = _stage(module)

        def flag(target: str, line: int, *, module=module, stage=stage) -> None:
            parts = target.split(".")
            if _stage(target) != stage and any(_private(p) for p in parts[1:]):
                findings.append(Finding(module, line, target))

        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name.split(".")[0] == "seacolour":
                        flag(alias.name, node.lineno)
            elif isinstance(node, ast.ImportFrom):
                source = _absolute(module, path, node)
                if source.split(".")[0] == "seacolour":
                    for alias in node.names:
                        flag(f"{source}.{alias.name}", node.lineno)
        aliases = _module_aliases(module, path, tree, known)
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and _private(node.attr):
                chain = _dotted(node.value)
                if chain and chain[0] in aliases:
                    owner = ".".join([aliases[chain[0]], *chain[1:]])
                    if owner in known:
                        flag(f"{owner}.{node.attr}", node.lineno)
    return sorted(set(findings), key=lambda f: (f.module, f.line, f.target))


def import_cycles(known: dict[str, Path] | None = None, *,
                  in_functions: bool = False) -> list[list[str]]:
    """The import cycles (strongly connected components) among module-level imports, or
    with ``in_functions`` among all imports, function-level ones included.

    A module's own parent packages are left out of its edges: Python imports them first, and
    a submodule using its partly initialised parent is not a cycle.
    """
    known = module_files() if known is None else known
    graph: dict[str, set[str]] = {}
    for module, path in known.items():
        tree = _parse(path)
        outside, inside = _imports(tree)
        nodes = outside + inside if in_functions else outside
        parents = {".".join(module.split(".")[:k]) for k in range(1, module.count(".") + 1)}
        graph[module] = {target for node in nodes
                         for target in _imported_modules(module, path, node, known)
                         if target in known and target not in parents and target != module}
    return _cycles(graph)


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components of more than one node, each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for succ in sorted(graph.get(node, ())):
            if succ not in index:
                visit(succ)
                low[node] = min(low[node], low[succ])
            elif succ in on_stack:
                low[node] = min(low[node], index[succ])
        if low[node] == index[node]:
            component = []
            while True:
                top = stack.pop()
                on_stack.discard(top)
                component.append(top)
                if top == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return sorted(found)


# Imports each named module as the first seacolour module of the process: the seacolour
# modules a previous one loaded are dropped first (third-party ones are kept, which keeps
# the run to one interpreter start). An import cycle fails from at least one of its entries.
_IMPORT_EACH = """
import importlib, sys, traceback
failed = []
for name in sys.argv[1:]:
    for key in [k for k in sys.modules if k == "seacolour" or k.startswith("seacolour.")]:
        del sys.modules[key]
    try:
        importlib.import_module(name)
    except BaseException:
        failed.append(name + ":\\n" + traceback.format_exc())
sys.stdout.write("\\n".join(failed))
sys.exit(1 if failed else 0)
"""


@pytest.mark.slow  # every module imported in a fresh state: about 9 s of CPU
def test_every_module_imports_on_its_own():
    names = sorted(set(module_files()) - NOT_IMPORTABLE)
    assert "seacolour.pipeline" in names and "seacolour.sfm.mesh" in names
    # -W error: importing a module must not warn either.
    run = subprocess.run([sys.executable, "-W", "error", "-c", _IMPORT_EACH, *names],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr


def test_the_isolated_import_check_catches_a_cycle(tmp_path):
    # Two modules that import a name from each other at module level: importing either first
    # fails, so the check above can fail.
    pkg = tmp_path / "cyc"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from cyc.b import B\nA = 1\n")
    (pkg / "b.py").write_text("from cyc.a import A\nB = 2\n")
    script = _IMPORT_EACH.replace('"seacolour"', '"cyc"').replace('"seacolour."', '"cyc."')
    run = subprocess.run([sys.executable, "-c", script, "cyc.a", "cyc.b"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 1
    assert "cyc.a:" in run.stdout and "cyc.b:" in run.stdout and "ImportError" in run.stdout


def test_no_module_level_import_cycle():
    assert import_cycles() == []


def test_cycles_hidden_in_functions_do_not_grow():
    found = import_cycles(in_functions=True)
    assert len(found) <= HIDDEN_IMPORT_CYCLES, (
        f"{len(found)} import cycles through function-level imports (at most "
        f"{HIDDEN_IMPORT_CYCLES}): {found}")


def test_function_level_imports_do_not_grow():
    found = function_level_imports()
    assert len(found) <= FUNCTION_LEVEL_IMPORTS, (
        f"{len(found)} function-level imports of seacolour modules (at most "
        f"{FUNCTION_LEVEL_IMPORTS}); import at module level instead:\n"
        + "\n".join(map(str, found)))


def test_cross_stage_private_imports_do_not_grow():
    found = cross_stage_private_imports()
    assert len(found) <= CROSS_STAGE_PRIVATE_IMPORTS, (
        f"{len(found)} uses of another stage's private names (at most "
        f"{CROSS_STAGE_PRIVATE_IMPORTS}); make the name public or move it to a shared "
        "module:\n" + "\n".join(map(str, found)))


_FIXTURE = {
    "__init__.py": "",
    "texture.py": "def _clean():\n    pass\n\ndef public():\n    from . import evaluate\n",
    "multiview.py": ("import seacolour.texture\nfrom seacolour import texture as tx\n"
                     "from seacolour.texture import _clean, public\n\n"
                     "def f():\n    from seacolour.texture import public\n"
                     "    import numpy\n    def g():\n        import seacolour.evaluate\n"
                     "    return tx._clean, tx.__name__\n\n"
                     "CLEAN = seacolour.texture._clean\n"),
    "evaluate.py": "from .texture import public\nfrom seacolour.sim._kernels import y\n",
    "sim/__init__.py": "from . import _kernels\n",
    "sim/_kernels.py": "import numpy\n",
    "sim/render.py": ("from seacolour.sim._kernels import x\nfrom seacolour.sim import _kernels\n"
                      "\n\ndef h():\n    from ..texture import public\n"),
}


def _fixture_package(tmp_path: Path) -> dict[str, Path]:
    for name, text in _FIXTURE.items():
        path = tmp_path / "seacolour" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return module_files(tmp_path / "seacolour")


def test_the_checker_finds_function_level_imports(tmp_path):
    found = function_level_imports(_fixture_package(tmp_path))
    assert [str(f) for f in found] == [
        "seacolour.multiview:6: seacolour.texture",
        "seacolour.multiview:9: seacolour.evaluate",  # nested, counted once; numpy is not
        "seacolour.sim.render:6: seacolour.texture",  # relative, two levels up
        "seacolour.texture:5: seacolour.evaluate",  # relative
    ]


def test_the_checker_finds_cross_stage_private_names(tmp_path):
    found = cross_stage_private_imports(_fixture_package(tmp_path))
    # Within the sim stage, _kernels is shared freely; dunders are not private.
    assert [str(f) for f in found] == [
        "seacolour.evaluate:2: seacolour.sim._kernels.y",  # a private module
        "seacolour.multiview:3: seacolour.texture._clean",
        "seacolour.multiview:10: seacolour.texture._clean",  # by a module alias
        "seacolour.multiview:12: seacolour.texture._clean",  # by its full name
    ]


def test_the_checker_finds_a_module_level_cycle(tmp_path):
    known = _fixture_package(tmp_path)
    assert import_cycles(known) == []
    # texture -> evaluate inside a function, evaluate -> texture at module level.
    assert import_cycles(known, in_functions=True) == [["seacolour.evaluate",
                                                        "seacolour.texture"]]
    (tmp_path / "seacolour" / "texture.py").write_text("from seacolour.multiview import f\n")
    assert import_cycles(known) == [["seacolour.multiview", "seacolour.texture"]]


if __name__ == "__main__":
    for title, found in [("function-level imports", function_level_imports()),
                         ("cross-stage private names", cross_stage_private_imports())]:
        print(f"{len(found)} {title}:")
        print("\n".join(f"  {f}" for f in found))
    print(f"module-level cycles: {import_cycles()}")
    print(f"cycles through function-level imports: {import_cycles(in_functions=True)}")
