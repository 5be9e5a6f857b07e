"""Mutation testing of the safety-, storage- and assessment-critical modules: does the suite
notice when one line of them is wrong?

Each mutant is one small change to one module's syntax tree (a comparison turned the other way,
a boundary moved, ``and`` for ``or``, a ``not`` dropped, a constant changed, a call statement
such as an ``fsync`` removed, a returned value replaced by ``None``). The mutated module is
written into a copy of the tree (``src`` and ``tests``, nothing else), and that module's tests
(:data:`TESTS`) run against it with ``pytest -x``: a failing test kills the mutant; a mutant that
every test lets through survives and is listed. The working tree is never modified.

Run from the repository root, on demand (it is not part of CI)::

    python tools/mutation.py                         # every module, every mutant
    python tools/mutation.py --module realtime/link.py --module io/outdir.py
    python tools/mutation.py --sample 40 --seed 1    # 40 mutants drawn per module
    python tools/mutation.py --rerun mutation.json   # only what survived that run, after new tests
    python tools/mutation.py --list                  # the mutants, without running them
    python tools/mutation.py --named                 # the hand-written mutants (NAMED)

It prints one line per mutant and writes ``mutation.json`` (``--out``): every mutant with its
module, line, operator, the original and the mutated source line, the outcome (``killed``,
``survived``, ``timeout``: killed by a hang, counted as killed) and the test that killed it.
``docs/mutation.md`` holds the last run's survivors with the reason each is accepted.

The compiled kernels do not change between mutants (none of the modules mutated defines one),
so every run shares one numba cache, filled by the first (``REHAB_ILC_NUMBA_CACHE_DIR``, which
the suite's conftest honours in place of a fresh cache).
"""

from __future__ import annotations

import argparse
import ast
import copy
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "src" / "rehab_ilc"

# module (relative to src/rehab_ilc) -> the tests that guard it: run with -x, realtime included
TESTS: dict[str, list[str]] = {
    "realtime/link.py": ["tests/realtime/test_link.py"],
    "realtime/packets.py": ["tests/realtime/test_packets.py", "tests/realtime/test_link.py"],
    "realtime/rig.py": ["tests/realtime/test_link.py", "tests/realtime/test_rig.py"],
    "realtime/supervisor.py": ["tests/realtime/test_supervisor.py", "tests/realtime/test_loop.py"],
    "io/outdir.py": ["tests/io/test_outdir.py", "tests/studies/test_store_directory.py"],
    "studies/store.py": [
        "tests/studies/test_store.py",
        "tests/studies/test_store_directory.py",
        "tests/studies/test_run.py",
    ],
    "studies/run.py": ["tests/studies/test_run.py"],
    "studies/chunk.py": ["tests/studies/test_run.py", "tests/studies/test_store.py"],
    "studies/spec.py": ["tests/studies/test_spec.py"],
    "studies/tune.py": ["tests/studies/test_tune.py"],
    "studies/compare.py": ["tests/studies/test_compare.py", "tests/studies/test_report.py"],
    "studies/report.py": ["tests/studies/test_report.py"],
    "therapy/record.py": ["tests/therapy/test_record.py", "tests/therapy/test_runner.py"],
    "analysis/assessment.py": ["tests/analysis/test_assessment.py"],
}

# modules whose tests run the module's code in the test process (or in processes that end
# normally, which coverage follows): one run of the tests under coverage, recorded per test
# function, says which tests execute each line, and a mutant of a line runs those tests only. A
# line no test executes, or one executed outside a test function (at import, in a fixture, in a
# process of its own), runs all the module's tests as before. The other modules' tests kill the
# processes that run the module (a rig, a study's workers), whose coverage is then lost: they
# always run all their tests.
NARROWED = {
    "analysis/assessment.py",
    "realtime/supervisor.py",
    "studies/compare.py",
    "studies/report.py",
    "studies/spec.py",
    "therapy/record.py",
}
# tests that run the module in a process they kill: added to every narrowed selection
ALWAYS = {
    "therapy/record.py": [
        "tests/therapy/test_record.py::test_a_session_left_running_by_a_killed_process_is_marked_interrupted_on_opening"
    ],
}

# Hand-written mutants: mistakes a line-level operator cannot make (an input left out of a key,
# every fsync dropped at once, a seed or an index off by one place), each with the tests that
# must catch it. (module, what, [(text, replacement, count)], tests); ``--named`` runs them.
NAMED: list[tuple[str, str, list[tuple[str, str, int]], list[str]]] = [
    (
        "realtime/link.py",
        "the session key derived without the rig's nonce",
        [("client_nonce + rig_nonce + session", "client_nonce + session", 1)],
        ["tests/realtime/test_link.py::test_the_session_key_binds_the_secret_both_nonces_and_the_session"],
    ),
    (
        "io/outdir.py",
        "no fsync at all, of the files or of the directories",
        [("os.fsync(fd)", "None", 1), ("os.fsync(f.fileno())", "None", 1)],
        ["tests/io/test_outdir.py"],
    ),
    (
        "studies/run.py",
        "a resume skips the first chunk that has no marker",
        [
            (
                "todo = [c for c in range(store.n_chunks) if c not in done]",
                "todo = [c for c in range(store.n_chunks) if c not in done][1 if done else 0:]",
                1,
            )
        ],
        ["tests/studies/test_run.py"],
    ),
    (
        "studies/tune.py",
        "the held-out validation drawn with the training population's seed",
        [("PopulationSpec(size=v.size, seed=v.seed,", "PopulationSpec(size=v.size, seed=p.seed,", 1)],
        ["tests/studies/test_tune.py::test_tuning_objective_best_toml_validation_and_resume"],
    ),
    (
        "therapy/runner.py",
        "a repetition's metrics stored under the next repetition's index",
        [("self.record.add_repetition(phase_id, k - 1,", "self.record.add_repetition(phase_id, k,", 1)],
        ["tests/therapy/test_runner.py"],
    ),
    (
        "analysis/assessment.py",
        "the per-repetition SPARC cut-off 20 Hz for 10",
        [("sparc(speed, rate, fc=min(10.0, rate / 2))", "sparc(speed, rate, fc=min(20.0, rate / 2))", 1)],
        ["tests/analysis/test_assessment.py"],
    ),
]


def _apply_named(source: str, changes: list[tuple[str, str, int]]) -> str:
    """``source`` with each ``(text, replacement, count)`` made; ``text`` must occur ``count``
    times, so that a hand-written mutant that no longer matches its module fails loudly."""
    for text, new, count in changes:
        if source.count(text) != count:
            raise SystemExit(f"named mutant: {text!r} occurs {source.count(text)} times, expected {count}")
        source = source.replace(text, new)
    return source


def run_named(out: Path) -> int:
    """Run every mutant of :data:`NAMED` against its tests, in a copy of the tree; print a line
    each and write them to ``out``. Returns 1 if one survived."""
    work = Path(tempfile.mkdtemp(prefix="rehab_ilc-mutation-"))
    results = []
    try:
        tree = work / "tree"
        _copy_tree(tree)
        env = {**os.environ, "PYTHONPATH": str(tree / "src"), "REHAB_ILC_NUMBA_CACHE_DIR": str(work / "numba-cache")}
        for module, what, changes, tests in NAMED:
            target = tree / "src" / "rehab_ilc" / module
            original = target.read_text()
            try:
                target.write_text(_apply_named(original, changes))
                outcome, failed, seconds = _run_tests(tree, tests, env, timeout=3600)
            finally:
                target.write_text(original)
            results.append({"module": module, "what": what, "outcome": outcome, "killed_by": failed})
            print(f"{outcome:8s} {module}: {what}" + (f" ({failed}, {seconds:.0f} s)" if failed else ""))
            out.write_text(json.dumps(results, indent=1))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return int(any(r["outcome"] == "survived" for r in results))


_COMPARE_SWAP = {
    ast.Lt: ast.LtE,
    ast.LtE: ast.Lt,
    ast.Gt: ast.GtE,
    ast.GtE: ast.Gt,
    ast.Eq: ast.NotEq,
    ast.NotEq: ast.Eq,
    ast.In: ast.NotIn,
    ast.NotIn: ast.In,
    ast.Is: ast.IsNot,
    ast.IsNot: ast.Is,
}
_BINOP_SWAP = {ast.Add: ast.Sub, ast.Sub: ast.Add, ast.Mult: ast.Div, ast.Div: ast.Mult}


@dataclass
class Mutant:
    module: str
    index: int  # among the module's candidates, in the order the tree is walked
    line: int
    operator: str
    original: str  # the source line before
    mutated: str  # the line as unparsed after the change (whitespace normalised)
    outcome: str = "pending"
    killed_by: str = ""
    seconds: float = 0.0
    tests: int = 0  # the test functions run when narrowed by coverage; 0: all the module's tests


def _docstring_nodes(tree: ast.AST) -> set[int]:
    """ids of the string constants that are docstrings: never mutated."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                out.add(id(first.value))
    return out


def _message_nodes(tree: ast.AST) -> set[int]:
    """ids of the nodes inside f-strings (messages: their wording is not what the tests pin) and
    of the length arguments of random names (``secrets.token_hex(4)``): never mutated."""
    out = set()
    for node in ast.walk(tree):
        random_name = (
            isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "token_hex"
        )
        if isinstance(node, ast.JoinedStr) or random_name:
            out |= {id(n) for n in ast.walk(node)} - ({id(node)} if random_name else set())
    return out


def _candidates(tree: ast.AST) -> list[tuple[ast.AST, str, object]]:
    """(node, operator name, payload) for every change this tool makes, in walk order."""
    docs = _docstring_nodes(tree)
    skip = _message_nodes(tree)
    found: list[tuple[ast.AST, str, object]] = []
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Compare):
            for i, op in enumerate(node.ops):
                if type(op) in _COMPARE_SWAP:
                    found.append((node, f"compare {type(op).__name__} -> {_COMPARE_SWAP[type(op)].__name__}", i))
        elif isinstance(node, ast.BoolOp):
            found.append((node, "and <-> or", None))
        elif isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.Not):
            found.append((node, "drop not", None))
        elif isinstance(node, ast.BinOp) and type(node.op) in _BINOP_SWAP:
            found.append((node, f"{type(node.op).__name__} -> {_BINOP_SWAP[type(node.op)].__name__}", None))
        elif isinstance(node, ast.Constant) and id(node) not in docs:
            v = node.value
            if isinstance(v, bool):
                found.append((node, f"{v} -> {not v}", None))
            elif isinstance(v, int):
                found.append((node, f"{v} -> {v + 1}", None))
            elif isinstance(v, float):
                found.append((node, f"{v!r} -> {v * 2 if v else 1.0!r}", None))
        elif isinstance(node, ast.Expr) and isinstance(node.value, ast.Call):
            found.append((node, "remove call", None))
        elif isinstance(node, ast.Return) and node.value is not None:
            if not (isinstance(node.value, ast.Constant) and node.value.value is None):
                found.append((node, "return None", None))
    return found


def _apply(node: ast.AST, operator: str, payload: object) -> None:
    if isinstance(node, ast.Compare):
        i = int(payload)  # type: ignore[call-overload]
        node.ops[i] = _COMPARE_SWAP[type(node.ops[i])]()
    elif isinstance(node, ast.BoolOp):
        node.op = ast.Or() if isinstance(node.op, ast.And) else ast.And()
    elif isinstance(node, ast.UnaryOp):  # `not x` -> `(x)`: the parent's field is replaced below
        raise AssertionError("handled by _mutated")
    elif isinstance(node, ast.BinOp):
        node.op = _BINOP_SWAP[type(node.op)]()
    elif isinstance(node, ast.Constant):
        v: Any = node.value  # only bool, int and float constants are candidates
        node.value = (not v) if isinstance(v, bool) else (v + 1 if isinstance(v, int) else (v * 2 if v else 1.0))
    elif isinstance(node, ast.Return):
        node.value = ast.Constant(None)
    else:
        raise AssertionError(operator)


class _Replace(ast.NodeTransformer):
    """Replace one node (by identity) with another."""

    def __init__(self, target: ast.AST, replacement: ast.AST):
        self.target, self.replacement = target, replacement

    def visit(self, node):
        if node is self.target:
            return self.replacement
        return super().visit(node)


def _mutated(source: str, index: int) -> tuple[str, ast.AST, str]:
    """The module's source with candidate ``index`` changed, the node, and its operator."""
    tree = ast.parse(source)
    node, operator, payload = _candidates(tree)[index]
    if isinstance(node, ast.UnaryOp):
        tree = _Replace(node, node.operand).visit(tree)
    elif isinstance(node, ast.Expr):
        tree = _Replace(node, ast.Pass()).visit(tree)
    else:
        _apply(node, operator, payload)
    ast.fix_missing_locations(tree)
    return ast.unparse(tree), node, operator


def mutants_of(module: str) -> list[Mutant]:
    """Every mutant of ``module`` (relative to src/rehab_ilc)."""
    source = (PACKAGE / module).read_text()
    lines = source.splitlines()
    out = []
    for i, (node, operator, payload) in enumerate(_candidates(ast.parse(source))):
        clone = copy.deepcopy(node)
        if isinstance(clone, ast.UnaryOp):
            after = ast.unparse(clone.operand)
        elif isinstance(clone, ast.Expr):
            after = "pass"
        else:
            _apply(clone, operator, payload)
            after = ast.unparse(clone)
        line = getattr(node, "lineno", 0)
        out.append(Mutant(module, i, line, operator, lines[line - 1].strip() if line else "", after[:200]))
    return out


def _copy_tree(dest: Path) -> None:
    for name in ("src", "tests"):
        shutil.copytree(ROOT / name, dest / name, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    shutil.copy2(ROOT / "pyproject.toml", dest / "pyproject.toml")


def _coverage_by_line(tree: Path, module: str, env: dict, work: Path) -> dict[int, list[str]] | None:
    """line -> the tests (pytest node ids of test functions) that execute it, from one run of
    the module's tests under coverage with per-test contexts; a line also executed outside a
    test function maps to ``[]`` (run everything). None if the run fails."""
    from coverage import CoverageData

    target = tree / "src" / "rehab_ilc" / module
    cov_dir = work / "coverage"
    shutil.rmtree(cov_dir, ignore_errors=True)
    cov_dir.mkdir()
    rc = cov_dir / "coveragerc"
    rc.write_text(
        "[run]\n"
        f"data_file = {cov_dir / 'data'}\n"
        "parallel = true\n"
        "dynamic_context = test_function\n"
        "patch = subprocess\n"
        "sigterm = true\n"
        f"include = {target}\n"
    )
    py = [sys.executable, "-m", "coverage"]
    run = [*py, "run", f"--rcfile={rc}", "-m", "pytest", "-q", "-n", "0", "-p", "no:cacheprovider", *TESTS[module]]
    if subprocess.run(run, cwd=tree, env=env, capture_output=True, text=True).returncode != 0:
        return None
    subprocess.run([*py, "combine", f"--rcfile={rc}"], cwd=tree, env=env, capture_output=True, check=True)
    data = CoverageData(basename=str(cov_dir / "data"))
    data.read()
    # a test function's context is "<test module>.<function>" or "<test module>.<Class>.<method>"
    files = {Path(t).stem: t for t in TESTS[module]}
    out: dict[int, list[str]] = {}
    for line, contexts in data.contexts_by_lineno(str(target)).items():
        ids: list[str] = []
        for ctx in contexts:
            head, _, rest = ctx.partition(".")
            if not ctx or head not in files or not rest:
                ids = []  # outside a test function: no narrowing for this line
                break
            ids.append(files[head] + "::" + rest.replace(".", "::"))
        out[line] = sorted(set(ids))
    return out


def _selection(mu: Mutant, by_line: dict[int, list[str]] | None) -> list[str]:
    """The tests a mutant runs: those that execute its line when the module is narrowed and
    they are known, else all the module's tests."""
    if by_line is None or not by_line.get(mu.line):
        return TESTS[mu.module]
    return by_line[mu.line] + [t for t in ALWAYS.get(mu.module, []) if t not in by_line[mu.line]]


def _run_tests(tree: Path, tests: list[str], env: dict, timeout: float) -> tuple[str, str, float]:
    """Run ``tests`` in ``tree``; (outcome, the first failing test, seconds)."""
    # -n 0: in one process (the suite's addopts run it on two workers), so that -x stops at once
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-n", "0", "-p", "no:cacheprovider", "-p", "no:randomly", *tests]
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return "timeout", "", time.perf_counter() - t0
    seconds = time.perf_counter() - t0
    if proc.returncode == 0:
        return "survived", "", seconds
    failed = [ln.split(" ", 2)[1] for ln in proc.stdout.splitlines() if ln.startswith(("FAILED ", "ERROR "))]
    return "killed", (failed[0] if failed else f"exit {proc.returncode}"), seconds


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--module", action="append", choices=sorted(TESTS), help="a module to mutate (repeatable)")
    ap.add_argument("--sample", type=int, default=0, help="mutants drawn per module (0: all)")
    ap.add_argument("--seed", type=int, default=0, help="the draw's seed")
    ap.add_argument("--rerun", type=Path, help="only the mutants that survived in this earlier mutation.json")
    ap.add_argument("--list", action="store_true", help="list the mutants and stop")
    ap.add_argument("--named", action="store_true", help="run the hand-written mutants (NAMED) instead")
    ap.add_argument("--out", type=Path, default=Path("mutation.json"), help="where the results go")
    ap.add_argument("--no-narrow", action="store_true", help="run all of a module's tests for every mutant")
    ap.add_argument("--timeout-factor", type=float, default=3.0, help="a run longer than this x the clean run hangs")
    args = ap.parse_args(argv)
    # SIGTERM ends a run as Ctrl-C does: through the `finally` that removes its copy of the tree
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    if args.named:
        return run_named(args.out)

    modules = args.module or sorted(TESTS)
    survivors = None
    if args.rerun:  # the same mutant: the same module, candidate, operator and source line
        earlier = json.loads(args.rerun.read_text())
        survivors = {
            (m["module"], m["index"], m["operator"], m["original"]) for m in earlier if m["outcome"] == "survived"
        }
        modules = [m for m in modules if any(s[0] == m for s in survivors)]
    plan: list[Mutant] = []
    for m in modules:
        ms = mutants_of(m)
        if survivors is not None:
            ms = [x for x in ms if (x.module, x.index, x.operator, x.original) in survivors]
        if args.sample and len(ms) > args.sample:
            ms = sorted(random.Random(f"{args.seed}:{m}").sample(ms, args.sample), key=lambda x: x.index)
        plan += ms
    if args.list:
        for mu in plan:
            print(f"{mu.module}:{mu.line}: {mu.operator}: {mu.original}  ->  {mu.mutated}")
        print(f"{len(plan)} mutants")
        return 0

    work = Path(tempfile.mkdtemp(prefix="rehab_ilc-mutation-"))
    cache = work / "numba-cache"
    try:
        _copy_tree(work / "tree")
        tree = work / "tree"
        env = {**os.environ, "PYTHONPATH": str(tree / "src"), "REHAB_ILC_NUMBA_CACHE_DIR": str(cache)}
        clean: dict[str, float] = {}
        narrowed: dict[str, dict[int, list[str]] | None] = {}
        for m in modules:  # the unmutated tests must pass, and time them (which fills the cache)
            outcome, failed, seconds = _run_tests(tree, TESTS[m], env, timeout=3600)
            if outcome != "survived":
                print(f"{m}: its tests fail on the unmutated tree ({failed}); fix that first", file=sys.stderr)
                return 2
            clean[m] = seconds
            narrowed[m] = None
            if m in NARROWED and not args.no_narrow and any(mu.module == m for mu in plan):
                narrowed[m] = _coverage_by_line(tree, m, env, work)
                if narrowed[m] is None:
                    print(f"{m}: its tests fail under coverage; running all of them for every mutant", file=sys.stderr)
            print(f"{m}: tests pass unmutated in {seconds:.0f} s" + ("; narrowed by coverage" if narrowed[m] else ""))
        for n, mu in enumerate(plan, 1):
            target = tree / "src" / "rehab_ilc" / mu.module
            original = target.read_text()
            try:
                target.write_text(_mutated(original, mu.index)[0])
                timeout = max(60.0, args.timeout_factor * clean[mu.module])
                tests = _selection(mu, narrowed[mu.module])
                mu.tests = len(tests) if tests is not TESTS[mu.module] else 0
                mu.outcome, mu.killed_by, mu.seconds = _run_tests(tree, tests, env, timeout)
            finally:
                target.write_text(original)
            print(f"[{n}/{len(plan)}] {mu.outcome:8s} {mu.module}:{mu.line} {mu.operator}: {mu.original}")
            args.out.write_text(json.dumps([asdict(x) for x in plan], indent=1))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    done = [m for m in plan if m.outcome != "pending"]
    alive = [m for m in done if m.outcome == "survived"]
    print(f"{len(done)} mutants: {len(done) - len(alive)} killed, {len(alive)} survived; wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
