"""The public functions and methods document, numpydoc style, every parameter in signature
order and what they return, as the API reference renders them (numpydoc's own validator,
configured in pyproject.toml's ``[tool.numpydoc_validation]``)."""

import subprocess
import sys

try:
    import tomllib
except ImportError:  # Python 3.10
    import tomli as tomllib
from pathlib import Path

import tomli_w

ROOT = Path(__file__).resolve().parent.parent


def _lint(files):
    return subprocess.run(
        [sys.executable, "-m", "numpydoc", "lint", *map(str, files)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_every_public_function_documents_its_parameters_and_returns():
    files = sorted((ROOT / "src" / "rehab_ilc").rglob("*.py"))
    res = _lint(files)
    findings = [line for line in res.stdout.splitlines() + res.stderr.splitlines() if line.strip()]
    assert res.returncode == 0 and not findings, "\n".join(findings[:40])


def test_the_check_sees_an_undocumented_parameter_and_skips_private_ones(tmp_path):
    # the project's configuration, beside a module of its own in this test's directory
    config = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["numpydoc_validation"]
    (tmp_path / "pyproject.toml").write_text(tomli_w.dumps({"tool": {"numpydoc_validation": config}}), encoding="utf-8")
    body = (
        '"""Speed.\n\n    Parameters\n    ----------\n    q : float\n        Angle (rad).\n\n'
        '    Returns\n    -------\n    float\n        rad/s.\n    """\n    return q / dt\n'
    )
    probe = tmp_path / "probe.py"
    probe.write_text(f"def speed(q, dt):\n    {body}\n\ndef _private(q, dt):\n    {body}", encoding="utf-8")
    res = _lint([probe])
    out = res.stdout + res.stderr
    assert res.returncode != 0 and "probe.py:1: PR01" in out and "'dt'" in out
    assert out.count("PR01") == 1  # not the private one
