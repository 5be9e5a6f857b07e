"""Where a first run's time goes: ``rehab-ilc simulate --preset paper``'s session compiled into
an empty numba cache, with numba's own compile events per function (inclusive: a function's
time holds the compiles of the kernels it calls that were not compiled yet), then the same
session warm in a fresh process, and the whole command warm with and without its figures.

With ``--opt N`` the cold compile runs at LLVM optimisation level N (``NUMBA_OPT``, numba's
default 3), to tell numba's own typing and lowering from LLVM's share of it; the session
step's pipeline passes (numba's ``pipeline_times``) are printed for either.

Run: ``python benchmarks/start.py [--opt N]`` (a few minutes; nothing else running on the machine).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time

COLD = """
import collections, json, time
from numba.core import event
rec = event.RecordingListener()
event.register("numba:compile", rec)
t0 = time.perf_counter()
from rehab_ilc.io.config import load_config
from rehab_ilc.simulation.session import simulate
t1 = time.perf_counter()
simulate(load_config(preset="paper"))
t2 = time.perf_counter()
open_, spent = {}, collections.Counter()
for ts, e in rec.buffer:
    key = (id(e.data["dispatcher"]), str(e.data.get("args")))
    if e.is_start:
        open_[key] = ts
    else:
        spent[e.data["dispatcher"].py_func.__qualname__] += ts - open_.pop(key, ts)
from rehab_ilc.simulation.kernel import session_trials
passes = collections.Counter()
for cres in session_trials.overloads.values():
    for times in (cres.metadata or {}).get("pipeline_times", {}).values():  # none when loaded
        for name, t in times.items():
            passes[name.split("_", 1)[1]] += t.run
print(json.dumps({"import_s": t1 - t0, "session_s": t2 - t1, "compiles": sum(not e.is_start for _, e in rec.buffer),
                  "by_function": spent.most_common(12), "passes": passes.most_common(3)}))
"""


def _timed(cmd: list[str], env: dict) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, capture_output=True)
    return time.perf_counter() - t0


def main() -> None:
    import argparse
    import json

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--opt", type=int, choices=range(4), help="LLVM optimisation level of the cold compile")
    opt = parser.parse_args().opt
    with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as out:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        cold_env = env if opt is None else dict(env, NUMBA_OPT=str(opt))
        cold = json.loads(
            subprocess.run(
                [sys.executable, "-c", COLD], env=cold_env, check=True, capture_output=True, text=True
            ).stdout
        )
        warm = json.loads(
            subprocess.run([sys.executable, "-c", COLD], env=env, check=True, capture_output=True, text=True).stdout
        )
        cli = [sys.executable, "-m", "rehab_ilc.cli", "simulate", "--preset", "paper", "--quiet", "--overwrite"]
        with_figures = min(_timed(cli + ["--out", out], env) for _ in range(2))
        without = min(_timed(cli + ["--out", out, "--no-figures"], env) for _ in range(2))
    level = "numba's default" if opt is None else f"NUMBA_OPT={opt}"
    print(
        f"cold ({level}): import {cold['import_s']:.2f} s, session with compilation {cold['session_s']:.1f} s "
        f"({cold['compiles']} compiles)"
    )
    for name, seconds in cold["by_function"]:
        print(f"  {seconds:7.2f} s  {name}")
    steps = ", ".join(f"{name} {seconds:.1f} s" for name, seconds in cold["passes"])
    print(f"  session_trials by numba pass (its callees' compiles within type inference): {steps}")
    print(
        f"warm: import {warm['import_s']:.2f} s, session {warm['session_s']:.2f} s (the kernels loaded from the cache)"
    )
    print(f"warm command: {with_figures:.2f} s with figures, {without:.2f} s with --no-figures")


if __name__ == "__main__":
    main()
