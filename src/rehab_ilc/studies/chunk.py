"""One chunk of a study's members, run where it lands (a Dask worker, or this process).

:func:`run_chunk` is the task a study sends to its workers: it rebuilds and validates the
members' configs from the base and their values (a worker trusts nothing it is sent),
stability-checks each (a refused member is recorded as refused, not run), runs the others
through the compiled batch path (:func:`rehab_ilc.simulation.batch.run_members`, the same
session step as ``simulate``) and returns every per-trial metric as arrays.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

# the reasons a member ended, as results.zarr's ``status`` holds them
STATUSES = ("pending", "ok", "diverged", "force_stop", "refused")
# what a refusal's text keeps (the whole message is one line naming the gains)
REFUSAL_CHARS = 1200
# one batch kernel at a time in a process: numba's default threading layer (workqueue) cannot
# take parallel kernels launched from two threads at once (a Dask worker with --nthreads > 1);
# the kernel's own threads use the cores
_KERNEL_LOCK = threading.Lock()
# the keys that fix the shape of a batch's buffers: the same for every member
INVARIANT = ("simulation.dt", "simulation.iterations", "trajectory.duration", "controller.regressor")


@dataclass
class ChunkResult:
    """What one chunk of members produced.

    ``metrics``: metric name -> array (members, trials) or (members, trials, 2), NaN where a
    member has no such trial; ``pairs``: the names of those on ``joint`` or ``axis``;
    ``status``: each member's reason it ended (:data:`STATUSES`); ``diverged_at``: the trial
    it diverged in (0: it did not); ``force_stops``: trials cut at the force limit;
    ``yield_trials``: trials in which the controller yielded to the force limit.
    """

    index: int
    start: int
    metrics: dict[str, np.ndarray]
    pairs: dict[str, str]
    status: list[str]
    diverged_at: np.ndarray
    force_stops: np.ndarray
    yield_trials: np.ndarray
    refusal: list[str]
    steps: int = 0
    seconds: float = 0.0
    worker: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def size(self) -> int:
        """The number of members.

        Returns
        -------
        int
            The members of the chunk.
        """
        return len(self.status)


def _worker_name() -> str:
    try:
        from distributed import get_worker

        return str(get_worker().address)
    except (ImportError, ValueError):
        return "local"


def check_chunk(base: dict, overrides: list[dict[str, Any]]) -> list[Any]:
    """The stability check of each member ``base`` + ``overrides[i]``, as
    :func:`~rehab_ilc.simulation.session.simulate` makes it.

    Parameters
    ----------
    base : dict
        The plain data of the base config.
    overrides : list of dict
        Each member's values of the varied keys (dotted key -> value).

    Returns
    -------
    list
        Per member: its :class:`~rehab_ilc.control.stability.StabilityReport` when the member
        may run, or the refusal's text (str, at most :data:`REFUSAL_CHARS` characters) when the
        check refuses it.

    Raises
    ------
    ~rehab_ilc.io.config.ConfigError
        A member's config does not validate.
    """
    import warnings

    from ..control.stability import StabilityError, check_stability, enforce_stability
    from ..trajectories import build_trajectory
    from .spec import member_config

    out: list[Any] = []
    trajectories: dict[str, Any] = {}
    for values in overrides:
        cfg = member_config(base, values)
        tkey = cfg.trajectory.model_dump_json() + repr(cfg.simulation.dt)
        traj = trajectories.get(tkey)
        if traj is None:
            traj = trajectories[tkey] = build_trajectory(cfg.trajectory, cfg.simulation.dt)
        report = check_stability(cfg, traj, cfg.arm_model(), mode="off")
        try:
            with warnings.catch_warnings():  # a member set to "warn" warns when it runs
                warnings.simplefilter("ignore", RuntimeWarning)
                enforce_stability(report, cfg)
        except StabilityError as err:
            out.append(str(err)[:REFUSAL_CHARS])
            continue
        out.append(report)
    return out


def run_chunk(
    base: dict, overrides: list[dict[str, Any]], index: int = 0, start: int = 0, checked: list[Any] | None = None
) -> ChunkResult:
    """Run the members ``base`` + ``overrides[i]`` (dotted keys) and return their metrics.

    Parameters
    ----------
    base : dict
        The plain data of the base config (``simulation.keep_trials = "none"`` for a study:
        metrics only).
    overrides : list of dict
        Each member's values of the varied keys.
    index, start : int
        The chunk's number and its first member's index in the study (carried into the result).
    checked : list, optional
        :func:`check_chunk` of these members, made before: a refusal is recorded without
        checking again, a report is the member's; without it each member is checked here.

    Returns
    -------
    ChunkResult
        The members' per-trial metrics and how each ended, with the control periods simulated,
        the chunk's wall time and the worker's address.
    """
    from ..control.stability import StabilityError
    from ..simulation.batch import run_members
    from ..simulation.datasets import METRIC_AXIS
    from ..simulation.member import Member, Setup
    from .spec import member_config

    t0 = time.perf_counter()
    n = len(overrides)
    K = int(base.get("simulation", {}).get("iterations", 5))
    setup = Setup()
    members, rows = [], []
    status = ["pending"] * n
    refusal = [""] * n
    for i, values in enumerate(overrides):
        done = checked[i] if checked is not None else None
        if isinstance(done, str):
            status[i], refusal[i] = "refused", done
            continue
        cfg = member_config(base, values)
        try:
            mem = Member(cfg, setup, stability=done)
        except StabilityError as err:
            status[i], refusal[i] = "refused", str(err)[:REFUSAL_CHARS]
            continue
        members.append(mem)
        rows.append(i)
    with _KERNEL_LOCK:
        steps = run_members(members) if members else 0
    metrics: dict[str, np.ndarray] = {}
    pairs: dict[str, str] = {}
    diverged_at = np.zeros(n, dtype=np.int64)
    force_stops = np.zeros(n, dtype=np.int64)
    yield_trials = np.zeros(n, dtype=np.int64)
    for i, mem in zip(rows, members, strict=True):
        res = mem.result
        for it in res.iterations:
            k = it["k"]
            for name, v in it.items():
                if name == "k" or v is None:
                    continue
                arr = metrics.get(name)
                if arr is None:
                    width = len(v) if isinstance(v, (list, tuple)) else 0
                    arr = metrics[name] = np.full((n, K, width) if width else (n, K), np.nan)
                    if width:
                        pairs[name] = METRIC_AXIS.get(name, "joint")
                arr[i, k - 1] = v
        stops = {e["trial"] for e in res.events if e["event"] == "force_limit_stop"}
        yields = {e["trial"] for e in res.events if e["event"] == "force_limit_yield"}
        force_stops[i], yield_trials[i] = len(stops), len(yields)
        if res.diverged:
            status[i] = "diverged"
            diverged_at[i] = res.diverged_at["trial"] if res.diverged_at else 0
        else:
            status[i] = "force_stop" if stops else "ok"
    return ChunkResult(
        index,
        start,
        metrics,
        pairs,
        status,
        diverged_at,
        force_stops,
        yield_trials,
        refusal,
        steps,
        time.perf_counter() - t0,
        _worker_name(),
    )


def warm(base: dict, overrides: list[dict[str, Any]]) -> None:
    """Compile (or load from numba's cache) the batch kernels for these members, on one trial:
    run once per worker before its first chunk.

    Parameters
    ----------
    base : dict
        The plain data of the base config (its ``simulation.iterations`` is set to 1 here).
    overrides : list of dict
        The members' values of the varied keys (dotted key -> value).
    """
    short = {**base, "simulation": {**base.get("simulation", {}), "iterations": 1}}
    run_chunk(short, overrides)
