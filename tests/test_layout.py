"""The package's layout, checked with ``ast``: no module imports a private name, or a private
module, of another package (the shared compiled core, :mod:`rehab_ilc.core`, has public names
for what simulation and the real-time loop both use)."""

import ast
from pathlib import Path

import rehab_ilc

SRC = Path(rehab_ilc.__file__).parent


def _imports(path: Path):
    """``(module the import names, names imported)`` of each ``from ... import`` in ``path``,
    relative imports resolved."""
    package = ".".join(("rehab_ilc", *path.relative_to(SRC).parent.parts)).rstrip(".")
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            yield package, target, [a.name for a in node.names]


def _package_of(module: str) -> str:
    return module if (SRC.parent / module.replace(".", "/")).is_dir() else module.rsplit(".", 1)[0]


def test_no_module_imports_a_private_name_of_another_package():
    bad = []
    for path in sorted(SRC.rglob("*.py")):
        for package, target, names in _imports(path):
            if not target.startswith("rehab_ilc") or _package_of(target) == package:
                continue
            private_module = any(part.startswith("_") for part in target.split(".")[1:])
            private = [n for n in names if n.startswith("_")]
            imported_modules = [n for n in names if (SRC.parent / target.replace(".", "/") / f"{n}.py").is_file()]
            private += [n for n in imported_modules if n.startswith("_")]
            if private_module or private:
                bad.append(f"{path.relative_to(SRC)}: from {target} import {', '.join(names)}")
    assert not bad, "\n".join(bad)


def test_the_check_sees_a_private_import():
    """The test above is not blind: a module that imports a private name across packages is found."""
    found = list(_imports(SRC / "realtime" / "loop.py"))
    assert any(t == "rehab_ilc.realtime._kernels" for _, t, _ in found)  # its own package's: allowed
    assert ("rehab_ilc.realtime", "rehab_ilc.core.cycle") in {(p, t) for p, t, _ in found}


def _parameter_counts(path: Path):
    """``(function name, line, parameter count)`` of every function and lambda in ``path``."""
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            a = node.args
            count = len(a.posonlyargs) + len(a.args) + len(a.kwonlyargs) + bool(a.vararg) + bool(a.kwarg)
            yield getattr(node, "name", "<lambda>"), node.lineno, count


def test_no_function_takes_more_than_ten_parameters():
    """Kernels take a few named things (parameter tuples, named tuples of arrays), not dozens of
    positional arrays."""
    bad = [
        f"{path.relative_to(SRC)}:{line} {name} takes {count}"
        for path in sorted(SRC.rglob("*.py"))
        for name, line, count in _parameter_counts(path)
        if count > 10
    ]
    assert not bad, "\n".join(bad)


def test_the_parameter_count_sees_a_long_signature(tmp_path):
    """The test above is not blind: eleven parameters, keyword-only and starred ones included."""
    src = tmp_path / "m.py"
    src.write_text("def f(a, b, c, d, e, f, g, h, *i, j, k=1, **kw):\n    pass\nlam = lambda x, y: x\n")
    assert [(n, c) for n, _, c in _parameter_counts(src)] == [("f", 12), ("<lambda>", 2)]


MAX_LINES = 80
ONE_PIECE = "# one piece:"


def _long_functions(path: Path, limit: int = MAX_LINES):
    """``(name, line, length)`` of every function of ``path`` whose code is longer than
    ``limit`` lines (its docstring not counted: a numpydoc Parameters section is what the API
    reference asks for) that does not say, in a ``# one piece: <why>`` comment right above it
    (its decorators included), why it must be one piece."""
    lines = path.read_text().splitlines()
    for node in ast.walk(ast.parse("\n".join(lines))):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            length = node.end_lineno - node.lineno + 1
            doc = node.body[0]
            if isinstance(doc, ast.Expr) and isinstance(doc.value, ast.Constant) and isinstance(doc.value.value, str):
                length -= doc.end_lineno - doc.lineno + 1
            first = min([node.lineno, *(d.lineno for d in node.decorator_list)])
            above = lines[first - 2].strip() if first >= 2 else ""
            if length > limit and not (above.startswith(ONE_PIECE) and len(above) > len(ONE_PIECE) + 10):
                yield node.name, node.lineno, length


def test_no_function_is_longer_than_80_lines_without_saying_why():
    """Long functions are cut at their seams; one that must stay whole (a compiled loop, whose
    calls would cost a compile each and reference counting per period) says why."""
    bad = [
        f"{path.relative_to(SRC)}:{line} {name} is {length} lines"
        for path in sorted(SRC.rglob("*.py"))
        for name, line, length in _long_functions(path)
    ]
    assert not bad, "\n".join(bad)


def test_the_length_check_sees_a_long_function_and_reads_its_reason(tmp_path):
    body = '    """A docstring\n    of lines that do not count."""\n' + "".join(
        f"    x{i} = {i}\n" for i in range(MAX_LINES)
    )
    src = tmp_path / "m.py"
    src.write_text(f"def long():\n{body}\n\n# one piece: the steps of one compiled loop\n@dec\ndef kept():\n{body}")
    assert [(n, length) for n, _, length in _long_functions(src)] == [("long", MAX_LINES + 1)]
    src.write_text(f"# one piece:\ndef bare():\n{body}")  # a reason must say something
    assert [n for n, _, _ in _long_functions(src)] == ["bare"]
