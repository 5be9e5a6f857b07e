"""The code examples of the README and the docs run, as written, so that they cannot rot.

Every ``python`` block of a page runs, in the page's order and in one namespace, in a fresh
process whose working directory is a temporary directory (what an example writes stays there).
An HTML comment before a block, invisible on the rendered page, says what the example
presupposes:

- ``<!-- example: file NAME -->``: the next block is a file the examples use (``mylaw.py``,
  ``STUDY.toml``), written as NAME instead of run;
- ``<!-- example: excerpt PATH -->``: the next block quotes the package's source: it must be
  found in PATH (compared as syntax trees, not as text);
- ``<!-- example: setup COMMAND -->``: a ``rehab-ilc`` command run before the page's blocks
  (a record or a study the examples read).
"""

from __future__ import annotations

import ast
import os
import re
import shlex
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.spread]  # each page a process of its own, minutes in all

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
_FENCE = re.compile(r"^```(\w*)\s*$")
_DIRECTIVE = re.compile(r"^<!-- example: (file|excerpt|setup) (.+?) -->\s*$")


def blocks(page: Path) -> tuple[list[tuple[str, str, int, str | None, str | None]], list[str]]:
    """The fenced blocks of ``page`` as ``(language, text, first line, directive, its argument)``,
    and the page's setup commands."""
    out, setups = [], []
    lines = page.read_text().splitlines()
    pending: tuple[str, str] | None = None
    i = 0
    while i < len(lines):
        d = _DIRECTIVE.match(lines[i])
        if d:
            if d.group(1) == "setup":
                setups.append(d.group(2))
            else:
                pending = (d.group(1), d.group(2))
            i += 1
            continue
        m = _FENCE.match(lines[i])
        if m and m.group(1):
            start = i + 1
            j = start
            while not lines[j].startswith("```"):
                j += 1
            kind, arg = pending or (None, None)
            out.append((m.group(1), "\n".join(lines[start:j]) + "\n", start + 1, kind, arg))
            pending = None
            i = j + 1
            continue
        if lines[i].strip():
            pending = None  # a directive applies to the block right after it only
        i += 1
    return out, setups


def _pages_with_examples() -> list[Path]:
    return [p for p in PAGES if any(b[0] == "python" or b[3] for b in blocks(p)[0])]


_RUNNER = """
import sys, os
sys.path.insert(0, os.getcwd())  # the example's own modules (mylaw.py) beside it
namespace = {"__name__": "__main__"}
for path, first, text in BLOCKS:
    code = compile("\\n" * (first - 1) + text, path, "exec")
    exec(code, namespace)
print("examples ran:", len(BLOCKS))
"""


def _run(cmd: list[str], cwd: Path, env: dict, what: str, timeout: float) -> None:
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"{what} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"


def _excerpt_found(text: str, source: Path) -> bool:
    """Whether every statement of ``text`` is a statement of ``source`` (ast.dump, no positions)."""
    want = [ast.dump(s) for s in ast.parse(textwrap.dedent(text)).body]
    have = {ast.dump(n) for n in ast.walk(ast.parse(source.read_text())) if isinstance(n, ast.stmt)}
    return bool(want) and all(w in have for w in want)


@pytest.mark.parametrize("page", _pages_with_examples(), ids=lambda p: str(p.relative_to(ROOT)))
def test_page_examples_run(page, tmp_path):
    found, setups = blocks(page)
    rel = str(page.relative_to(ROOT))
    code = []
    for lang, text, first, kind, arg in found:
        if kind == "file":
            (tmp_path / arg).write_text(text)
        elif kind == "excerpt":
            assert _excerpt_found(text, ROOT / arg), f"{rel}:{first}: the excerpt is not in {arg}"
        elif lang == "python":
            code.append((rel, first, text))
    # the package the tests import (installed, or editable), whose kernels this run has cached
    env = {**os.environ, "MPLBACKEND": "Agg"}
    for command in setups:
        argv = shlex.split(command)
        assert argv[0] == "rehab-ilc", f"{rel}: a setup is a rehab-ilc command, got {command!r}"
        _run([sys.executable, "-m", "rehab_ilc.cli", *argv[1:]], tmp_path, env, f"{rel}: setup {command!r}", 900)
    if not code:
        return
    script = f"BLOCKS = {code!r}\n{_RUNNER}"
    _run([sys.executable, "-c", script], tmp_path, env, f"{rel}: its examples", 1800)


def test_the_readme_example_is_among_them():
    readme, _ = blocks(ROOT / "README.md")
    assert ROOT / "README.md" in _pages_with_examples()
    assert any(lang == "python" and kind is None for lang, _, _, kind, _ in readme)


def test_directives_apply_to_the_next_block_only(tmp_path):
    page = tmp_path / "page.md"
    page.write_text(
        "<!-- example: file a.py -->\n```python\nx = 1\n```\n\ntext\n\n```python\ny = 2\n```\n"
        "<!-- example: setup rehab-ilc presets -->\n<!-- example: excerpt src/x.py -->\n\nprose\n```python\nz\n```\n"
    )
    found, setups = blocks(page)
    assert [(b[3], b[4]) for b in found] == [("file", "a.py"), (None, None), (None, None)]
    assert setups == ["rehab-ilc presets"]
    assert found[1][2] == 9  # the block's first line in the page, for the traceback


def test_an_excerpt_must_match_the_source(tmp_path):
    src = tmp_path / "m.py"
    src.write_text("register(\n    Law('a', ('x',), 'doc', learns='theta'),\n)\n")
    assert _excerpt_found("register(Law('a', ('x',),\n  'doc', learns='theta'))", src)
    assert not _excerpt_found("register(Law('a', ('x',), 'doc', learns='feedforward'))", src)
