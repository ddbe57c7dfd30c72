"""The house's rules, checked from the source: which floor may import which (ARCHITECTURE.md), and imports at the top
of a module unless a comment says why."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = SRC / "vhcap"

#: What each room may import of vhcap, beside itself and the package's own face (``vhcap``: the names, console).
#: The floors from the bottom: the vocabulary; calib and formats; stages; clients, server and fitter; viz beside them;
#: synth; tools.
ALLOWED = {
    "calib": {"formats"},
    "formats": {"calib"},
    "stages": {"calib", "formats"},
    "clients": {"calib", "formats", "stages"},
    "server": {"calib", "formats", "stages", "fitter", "viz"},
    "fitter": {"calib", "formats", "stages", "viz"},
    "viz": {"calib", "formats"},
    "synth": {"calib", "formats", "stages"},
    "tools": {"calib", "formats", "stages", "clients", "server", "fitter", "viz", "synth"},
}
#: Modules of the package's face, importable from everywhere.
FACE = {"vhcap", "vhcap.console"}


def _room(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _modules() -> list[tuple[str, Path]]:
    out = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(SRC).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out.append((".".join(parts), path))
    return out


def _imports(path: Path) -> list[tuple[str, int, bool]]:
    """(imported vhcap module, line, inside a function) for every import of vhcap in ``path``."""
    tree = ast.parse(path.read_text())
    found = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.ImportFrom) and child.level == 0 and child.module \
                    and (child.module == "vhcap" or child.module.startswith("vhcap.")):
                if child.module == "vhcap":  # from vhcap import formats / PART_NAMES
                    for alias in child.names:
                        sub = f"vhcap.{alias.name}"
                        found.append((sub if (PACKAGE / alias.name).exists() or
                                      (PACKAGE / f"{alias.name}.py").exists() else "vhcap", child.lineno, inner))
                else:
                    found.append((child.module, child.lineno, inner))
            elif isinstance(child, ast.Import):
                for alias in child.names:
                    if alias.name.startswith("vhcap"):
                        found.append((alias.name, child.lineno, inner))
            visit(child, inner)

    visit(tree, False)
    return found


MODULES = _modules()


def test_the_house_has_its_rooms():
    rooms = {_room(m) for m, _ in MODULES}
    assert {"calib", "formats", "stages", "clients", "server", "fitter", "viz", "synth", "tools"} <= rooms, rooms
    # The face of the package holds only the vocabulary and the console: every other module has a room.
    loose = sorted(m for m, p in MODULES if p.parent == PACKAGE and m not in FACE | {"vhcap.viz"})
    assert not loose, f"modules outside the rooms: {loose}"


@pytest.mark.parametrize("module,path", MODULES, ids=[m for m, _ in MODULES])
def test_imports_go_down_the_floors(module, path):
    room = _room(module)
    if module in FACE:
        allowed: set[str] = set()
    else:
        allowed = ALLOWED[room] | {room}
    bad = []
    for imported, line, _ in _imports(path):
        if imported in FACE or imported == module:
            continue
        if _room(imported) not in allowed:
            bad.append(f"{path.relative_to(SRC)}:{line} imports {imported}")
    assert not bad, "\n".join(bad)


def test_clients_and_server_meet_only_through_formats():
    crossings = [f"{m} imports {i}" for m, p in MODULES for i, _, _ in _imports(p)
                 if {_room(m), _room(i)} == {"clients", "server"}]
    assert not crossings, crossings


def test_only_the_tools_import_the_synthetic_studio():
    users = sorted({m for m, p in MODULES for i, _, _ in _imports(p)
                    if _room(i) == "synth" and _room(m) not in ("synth", "tools")})
    assert not users, users


def test_imports_inside_functions_say_why():
    """An import of vhcap inside a function hides a dependency: it needs a comment on its line or on the line above
    its block (an optional dependency, a measured start-up cost)."""
    bad = []
    for module, path in MODULES:
        lines = path.read_text().split("\n")
        for imported, line, inner in _imports(path):
            if not inner:
                continue
            i = line - 1
            while i > 0 and lines[i - 1].strip().startswith(("from ", "import ")):
                i -= 1  # up through the block of imports this one stands in
            block = lines[i - 1: line]
            if not any("#" in text for text in block):
                bad.append(f"{path.relative_to(SRC)}:{line} imports {imported} inside a function, without a comment")
    assert not bad, "\n".join(bad)


def test_no_private_names_cross_modules():
    """A name with a leading underscore is its module's own: another module imports public names only."""
    bad = []
    for module, path in MODULES:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("vhcap"):
                for alias in node.names:
                    if alias.name.startswith("_") and not alias.name.startswith("__") and node.module != module:
                        bad.append(f"{path.relative_to(SRC)}:{node.lineno} imports {node.module}.{alias.name}")
    assert not bad, "\n".join(bad)
