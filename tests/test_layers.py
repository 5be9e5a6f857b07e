"""The package's floors, checked with ``ast`` (docs/architecture.md): every module is on a floor,
no import goes to a higher floor, and the imports have no circle.

Every import counts: at module level and inside functions. An import only for annotations
(under ``if TYPE_CHECKING:``, never executed) may name a type of the configuration from any
floor, since functions on every floor take a configuration section as their argument; it may
name nothing else above its own floor.
"""

from __future__ import annotations

import ast
import graphlib
from pathlib import Path

import pytest

import rehab_ilc

SRC = Path(rehab_ilc.__file__).parent

# bottom to top: a module may import from its own floor and the floors below it
FLOORS = [
    ("numerics", ["numerics"]),  # how kernels compile, array fills, the random stream
    ("models", ["models", "trajectories"]),  # the arm, the patient, the cuff, the muscles; the exercise
    ("control", ["control"]),  # the laws, their registry, the learning between trials
    ("core", ["core"]),  # the plant and the controller's period every path steps
    # the validated configuration, and the stability check that reads one
    ("config", ["io", "io.config", "io.config_reference", "io.tomlfile", "control.stability"]),
    ("analysis", ["analysis"]),  # metrics and figures, of arrays and results by what they hold
    ("simulation", ["simulation"]),
    ("outputs", ["io.results", "io.outdir", "io.html"]),
    ("realtime", ["realtime"]),
    ("applications", ["studies", "therapy", "testing"]),
    ("commands", ["cli", "bench", ""]),  # "": the package's own __init__ (its lazy names)
]
CONFIG_FLOOR = "config"


def module_name(path: Path, root: Path = SRC) -> str:
    parts = [root.name, *path.relative_to(root).with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def floor_of(module: str, floors=FLOORS, package: str = "rehab_ilc") -> int | None:
    """The index in ``floors`` of ``module``: the floor of its longest matching prefix."""
    rel = module[len(package) + 1 :] if module != package else ""
    best: tuple[int, int] | None = None
    for i, (_, prefixes) in enumerate(floors):
        for p in prefixes:
            if rel == p or (p and rel.startswith(p + ".")):
                if best is None or len(p) > best[1]:
                    best = (i, len(p))
    return None if best is None else best[0]


def _type_checking_nodes(tree: ast.Module) -> set[int]:
    """ids of the import nodes inside ``if TYPE_CHECKING:`` blocks."""
    found: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and (
            (isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING")
            or (isinstance(node.test, ast.Attribute) and node.test.attr == "TYPE_CHECKING")
        ):
            for inner in node.body:
                for sub in ast.walk(inner):
                    if isinstance(sub, (ast.Import, ast.ImportFrom)):
                        found.add(id(sub))
    return found


def imports(path: Path, root: Path = SRC) -> list[tuple[str, bool]]:
    """``(module imported, for annotations only)`` of every import of the package's own modules
    in ``path``, relative imports resolved; ``from a import b`` counts as ``a.b`` when that is a
    module."""
    tree = ast.parse(path.read_text())
    me = module_name(path, root)
    package = me if path.name == "__init__.py" else me.rsplit(".", 1)[0]
    typing_only = _type_checking_nodes(tree)
    modules = {module_name(p, root) for p in root.rglob("*.py")}
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if not target.startswith(root.name):
                continue
            for alias in node.names:
                full = f"{target}.{alias.name}"
                out.append((full if full in modules else target, id(node) in typing_only))
        elif isinstance(node, ast.Import):
            out += [(a.name, id(node) in typing_only) for a in node.names if a.name.startswith(root.name)]
    return [(t, only) for t, only in out if t != me]


def violations(root: Path = SRC, floors=FLOORS, config_floor: str = CONFIG_FLOOR) -> list[str]:
    """Every module off the floors, every import against the order, and an import circle if any."""
    bad = []
    names = [n for n, _ in floors]
    graph: dict[str, set[str]] = {}
    for path in sorted(root.rglob("*.py")):
        me = module_name(path, root)
        mine = floor_of(me, floors, root.name)
        if mine is None:
            bad.append(f"{me}: on no floor")
            continue
        graph.setdefault(me, set())
        for target, annotation_only in imports(path, root):
            theirs = floor_of(target, floors, root.name)
            if theirs is None:
                continue  # reported as its own module
            if annotation_only:
                if theirs > mine and names[theirs] != config_floor:
                    bad.append(f"{me} [{names[mine]}] names a type of {target} [{names[theirs]}]")
                continue
            graph[me].add(target)
            if theirs > mine:
                bad.append(f"{me} [{names[mine]}] imports {target} [{names[theirs]}], a floor above")
    try:
        tuple(graphlib.TopologicalSorter(graph).static_order())
    except graphlib.CycleError as err:
        bad.append("import circle: " + " -> ".join(err.args[1]))
    return bad


def test_every_module_is_on_a_floor_and_imports_only_from_its_own_or_below_without_a_circle():
    bad = violations()
    assert not bad, "\n".join(bad)


def _package(tmp_path: Path, files: dict[str, str]) -> Path:
    root = tmp_path / "pkg"
    for name, text in {"__init__.py": "", **files}.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)
    return root


TOY_FLOORS = [("low", ["low"]), ("cfg", ["cfg"]), ("high", ["high", "top", ""])]


@pytest.mark.parametrize(
    ("files", "expected"),
    [
        ({"low.py": "from .high import x\n", "high.py": ""}, "pkg.low [low] imports pkg.high [high], a floor above"),
        ({"low.py": "def f():\n    from . import high\n", "high.py": ""}, "imports pkg.high [high]"),
        (
            {"low.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .high import T\n", "high.py": ""},
            "pkg.low [low] names a type of pkg.high [high]",
        ),
        ({"high.py": "from .top import y\n", "top.py": "def f():\n    from .high import x\n"}, "import circle"),
        ({"stray/mod.py": ""}, "pkg.stray.mod: on no floor"),
    ],
)
def test_the_check_sees_an_upward_import_an_annotation_a_circle_and_a_stray_module(tmp_path, files, expected):
    found = violations(_package(tmp_path, files), TOY_FLOORS, "cfg")
    assert any(expected in line for line in found), found


def test_the_check_lets_an_annotation_name_the_configuration_and_a_lower_floor(tmp_path):
    files = {
        "low.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .cfg import Config\n",
        "cfg.py": "from .low import thing\n",
        "high.py": "from .cfg import Config\nfrom .low import thing\n",
    }
    assert violations(_package(tmp_path, files), TOY_FLOORS, "cfg") == []
