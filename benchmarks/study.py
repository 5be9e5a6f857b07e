"""A study on a Dask LocalCluster against simulate_batch on the same members, in one run.

    python benchmarks/study.py [--members 400] [--trials 20] [--workers 2] [--big 10000] [--json]

1. The anchor: ``simulate_batch`` of the study's members in this process (numba on every
   core), after a warm-up that compiles the kernels.
2. The same members as a study (``run_study``) on a ``LocalCluster`` of ``--workers``
   single-threaded workers, the cluster started beforehand (its start is timed apart), the
   run store written as chunks complete: the throughput ratio is anchor time / study time.
3. The up-front stability check of every member (on the workers, before any member runs), and
   the overhead per chunk: the rest of the study's wall time x workers, less the seconds the
   chunks spent in ``run_chunk`` on their workers, over the number of chunks.
4. ``--big N``: a study of N members of the ``robust`` preset (``--trials`` trials), end to end
   with its cluster, and its wall time.

Members: the ``robust`` preset with arm masses +-20 % and their own noise seeds (every member
has its own arm, so nothing of the set-up is shared between them).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path


def _study(members: int, trials: int, chunk: int) -> dict:
    return {
        "base": {"preset": "robust", "set": {"simulation.iterations": trials}},
        "population": {
            "size": members,
            "seed": 7,
            "vary": {
                "arm.masses": {"dist": "uniform", "low": [0.8, 0.8], "high": [1.2, 1.2]},
                "noise.seed": {"dist": "integers", "low": 0, "high": 10**6},
            },
        },
        "chunk": chunk,
    }


class _Marks:
    """When the study started its chunks and when its up-front stability check ended."""

    started_at = checked_at = 0.0

    def start(self, total, done, dashboard, workers):
        self.started_at = time.perf_counter()

    def checked(self, members, refused, first):
        self.checked_at = time.perf_counter()

    def advance(self, members):
        pass


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--members", type=int, default=400)
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--chunk", type=int, default=64)
    ap.add_argument("--big", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    import numba
    from distributed import Client

    from rehab_ilc.simulation.batch import simulate_batch
    from rehab_ilc.studies.run import dask_client, prepare_study, run_study
    from rehab_ilc.studies.spec import member_configs, parse_study
    from rehab_ilc.studies.store import RunStore

    res: dict = {
        "python": platform.python_version(),
        "numba": numba.__version__,
        "cores": os.cpu_count(),
        "machine": platform.machine(),
        "members": args.members,
        "trials": args.trials,
        "workers": args.workers,
        "chunk": args.chunk,
    }
    prepared = prepare_study(parse_study(_study(args.members, args.trials, args.chunk)))
    configs = list(member_configs(prepared.base, prepared.plan))
    simulate_batch(configs[:2])  # compile
    t0 = time.perf_counter()
    batch = simulate_batch(configs)
    res["batch_s"] = time.perf_counter() - t0
    res["batch_steps_per_s"] = batch.control_steps / res["batch_s"]

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        with dask_client(workers=args.workers) as client:
            res["cluster_start_s"] = time.perf_counter() - t0
            assert isinstance(client, Client)
            # the workers load the kernels from numba's cache once, untimed (a study does it
            # once per worker, whatever its size): a study of two members
            warm = prepare_study(parse_study(_study(2, 1, 2)))
            run_study(warm, Path(tmp) / "warm", client=client)
            marks = _Marks()
            t0 = time.perf_counter()
            outcome = run_study(prepared, Path(tmp) / "study", client=client, progress=marks)
            res["study_s"] = time.perf_counter() - t0
            res["check_s"] = marks.checked_at - marks.started_at  # the members' stability checks, up front
        store = RunStore(Path(tmp) / "study", prepared.plan.size, args.chunk)
        log = store.chunk_log()
        busy = sum(c["seconds"] for c in log)
        res["study_steps_per_s"] = outcome.steps / res["study_s"]
        res["study_vs_batch"] = res["batch_s"] / res["study_s"]
        res["chunks"] = len(log)
        res["chunk_busy_s"] = busy
        # what is neither the up-front check nor a chunk's own work, per chunk
        res["overhead_per_chunk_ms"] = ((res["study_s"] - res["check_s"]) * args.workers - busy) / len(log) * 1e3
        assert outcome.steps == batch.control_steps

        if args.big:
            big = prepare_study(parse_study(_study(args.big, args.trials, args.chunk)))
            t0 = time.perf_counter()
            out = run_study(big, Path(tmp) / "big", workers=args.workers)
            res["big_members"] = args.big
            res["big_s"] = time.perf_counter() - t0
            res["big_steps_per_s"] = out.steps / res["big_s"]

    if args.json:
        print(json.dumps(res, indent=1))
        return
    print(f"{args.members} robust members x {args.trials} trials, {args.workers} workers, chunks of {args.chunk}")
    print(
        f"  simulate_batch (numba on {res['cores']} cores): {res['batch_s']:.2f} s, "
        f"{res['batch_steps_per_s'] / 1e6:.2f} M steps/s"
    )
    print(
        f"  study on a LocalCluster (started in {res['cluster_start_s']:.1f} s): {res['study_s']:.2f} s, "
        f"{res['study_steps_per_s'] / 1e6:.2f} M steps/s: {res['study_vs_batch']:.2f}x simulate_batch (target >= 0.8)"
    )
    print(f"  of which the stability check of every member, up front: {res['check_s']:.2f} s")
    print(
        f"  overhead per chunk: {res['overhead_per_chunk_ms']:.1f} ms ({res['chunks']} chunks, "
        f"{res['chunk_busy_s']:.2f} s inside run_chunk)"
    )
    if args.big:
        print(
            f"  {args.big}-member study, end to end with its cluster: {res['big_s']:.1f} s "
            f"({res['big_steps_per_s'] / 1e6:.2f} M steps/s)"
        )


if __name__ == "__main__":
    sys.exit(main())
