"""The rules of the rooms (docs/design.md, the developers' guide), read from the source with `ast`.

Imports point one way: tools -> firmware_py -> {gains, hal, vision}; sim_hal -> {gains, hal,
vision}. gains imports none of the others; firmware_py, hal and vision never import sim_hal
(the loop cannot tell a simulated robot from a real one); nothing but tools (and the tests)
imports tools; and no two modules import each other, however indirectly. Every import
counts: at module level, inside functions and `if` blocks, relative ones (resolved against
the importing package) and `importlib.import_module("...")` / `__import__("...")` with a
literal name.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
ROOMS = ("gains", "firmware_py", "hal", "vision", "sim_hal", "tools")

#: room -> the rooms it must never import
FORBIDDEN: dict[str, frozenset[str]] = {
    "gains": frozenset({"firmware_py", "hal", "vision", "sim_hal", "tools"}),
    "firmware_py": frozenset({"sim_hal", "tools"}),
    "hal": frozenset({"firmware_py", "sim_hal", "tools"}),
    "vision": frozenset({"firmware_py", "sim_hal", "tools"}),
    "sim_hal": frozenset({"firmware_py", "tools"}),
    "tools": frozenset(),
}


def _package_of(module: str, is_package: bool) -> list[str]:
    parts = module.split(".")
    return parts if is_package else parts[:-1]


def imported_modules(source: str, module: str, is_package: bool = False) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in `source`, the module `module`.

    Relative imports are resolved against the module's package; `from X import Y` yields
    X (and X.Y, which may be a submodule); `importlib.import_module("X")` and
    `__import__("X")` with a string literal yield X.
    """
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                pkg = _package_of(module, is_package)
                base = pkg[:len(pkg) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            if name:
                found.append((node.lineno, name))
            found += [(node.lineno, f"{name}.{a.name}".lstrip(".")) for a in node.names
                      if a.name != "*"]
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str):
            f = node.func
            fname = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", None)
            if fname in ("import_module", "__import__"):
                found.append((node.lineno, node.args[0].value))
    return found


def violations(room: str, rel_path: str, source: str) -> list[str]:
    """The forbidden imports of one file of `room` (messages naming file, line and module)."""
    module = ".".join(Path(rel_path).with_suffix("").parts)
    is_package = rel_path.endswith("__init__.py")
    if is_package:
        module = module.rsplit(".", 1)[0]
    first: dict[int, str] = {}   # line -> the shortest forbidden name imported there
    for line, name in imported_modules(source, module, is_package):
        if name.split(".")[0] in FORBIDDEN[room] and len(name) < len(first.get(line, name + ".")):
            first[line] = name
    return [f"{rel_path}:{line}: {room} imports {name} "
            f"({room} must not import {name.split('.')[0]})" for line, name in sorted(first.items())]


def _room_files(room: str) -> list[Path]:
    return sorted(p for p in (ROOT / room).rglob("*.py") if ".venv" not in p.parts)


@pytest.mark.parametrize("room", ROOMS)
def test_room_imports_follow_the_rules(room):
    files = _room_files(room)
    assert files, f"no Python files found in {room}/"
    bad: list[str] = []
    for path in files:
        rel = path.relative_to(ROOT).as_posix()
        bad += violations(room, rel, path.read_text(encoding="utf-8"))
    assert not bad, "forbidden imports:\n" + "\n".join(bad)


def _product_modules() -> dict[str, tuple[Path, bool]]:
    mods = {}
    for room in ROOMS:
        for path in _room_files(room):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            is_package = path.name == "__init__.py"
            mods[name.rsplit(".", 1)[0] if is_package else name] = (path, is_package)
    return mods


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def test_no_import_cycles_between_modules():
    """No circle of imports (lazy ones inside functions included) between product modules:
    a module that needs another's function and is needed by it holds a shared part that
    belongs in a third."""
    mods = _product_modules()
    graph = {m: {n for _, n in imported_modules(p.read_text(encoding="utf-8"), m, pkg)
                 if n in mods and n != m}
             for m, (p, pkg) in mods.items()}
    assert import_cycles(graph) == []


def test_the_cycle_finder_finds_cycles():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": {"e"}}
    assert import_cycles(graph) == [["a", "b", "c"]]


def test_every_python_package_is_a_known_room():
    """A new top-level package must be given its rules here first."""
    packages = {p.parent.name for p in ROOT.glob("*/__init__.py")}
    assert packages <= set(ROOMS), f"packages without import rules: {sorted(packages - set(ROOMS))}"


# the checker itself ---------------------------------------------------------------------
@pytest.mark.parametrize("src", [
    "import sim_hal.camera\n",
    "def f():\n    from sim_hal.camera import SimCameraSensor\n",
    "if True:\n    import tools.cli as c\n",
    "from ..sim_hal import plant\n",
    "import importlib\nm = importlib.import_module('sim_hal.direct_drive')\n",
    "class A:\n    def g(self):\n        from tools import cli\n",
])
def test_checker_finds_hidden_forbidden_imports(src):
    assert violations("firmware_py", "firmware_py/x.py", src)


@pytest.mark.parametrize("src", [
    "from .telemetry import TelemetryWriter\n",
    "from . import safety\n",
    "import numpy as np\nfrom gains.orbit import Orbit\nfrom hal.interfaces import Clock\n",
    "s = 'sim_hal.camera'\n",
])
def test_checker_allows_permitted_imports(src):
    assert violations("firmware_py", "firmware_py/x.py", src) == []


def test_relative_imports_resolve_against_the_package():
    assert (1, "vision.capture") in imported_modules("from .capture import X\n", "vision.cli")
    assert (1, "sim_hal") in imported_modules("from .. import sim_hal\n", "firmware_py.mod")
    assert (1, "firmware_py.sim_hal") in imported_modules("from .. import sim_hal\n",
                                                          "firmware_py.sub.mod")
    assert (1, "firmware_py.loop") in imported_modules("from .loop import A\n", "firmware_py",
                                                        is_package=True)


MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 60


def _sizes():
    """(module line counts over the limit, function bodies over the limit) in the rooms."""
    big, long_ = [], []
    for room in ROOMS:
        for path in sorted((ROOT / room).rglob("*.py")):
            src = path.read_text()
            rel = path.relative_to(ROOT).as_posix()
            if src.count("\n") > MAX_MODULE_LINES:
                big.append((rel, src.count("\n")))
            for node in ast.walk(ast.parse(src)):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    n = node.end_lineno - node.lineno + 1
                    if n > MAX_FUNCTION_LINES:
                        long_.append((f"{rel}:{node.lineno} {node.name}", n))
    return big, long_


def test_rooms_stay_split_by_concern():
    """No module over 500 lines, no function over 60 (issue 15): a room that grows past them
    is split, not waived."""
    big, long_ = _sizes()
    assert not big, f"modules over {MAX_MODULE_LINES} lines: {big}"
    assert not long_, f"functions over {MAX_FUNCTION_LINES} lines: {long_}"
