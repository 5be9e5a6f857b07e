"""Many independent sessions in one call, on every core.

``simulate_batch(configs)`` runs each config's session exactly as
:func:`rehab_ilc.simulation.session.simulate` would — the same :class:`Member` sets it up and
the same compiled session step (:func:`rehab_ilc.simulation.kernel.session_trials`: random
inputs, trial, metrics, learning) runs it — but the members run side by side, each whole
session on one thread (:func:`rehab_ilc.simulation.kernel.run_sessions`), in chunks so that
memory stays bounded. Members may differ in everything (arm, patient, gains, controller,
seed) except the time grid, the number of trials and the regressor, which fix the shape of
the buffers; a member that diverges stops, the others go on. By default no time series is
kept (``simulation.keep_trials = "none"`` for every member unless ``keep`` says otherwise);
per-trial metrics are kept for every member.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ..core.random import N_RNG_STATE, pcg64_states
from .kernel import FORCE_STOP, OK, Learned, TrialOut
from .session import Member, SessionResult, Setup, TrialLog

if TYPE_CHECKING:
    import xarray as xr

    from ..io.config import Config


@dataclass
class BatchResult:
    """One :class:`SessionResult` per member, in the order of the configs."""

    sessions: list[SessionResult]
    control_steps: int  # control periods simulated, over all members and trials

    @property
    def metrics(self) -> xr.Dataset:
        """Every per-trial metric of every member as an xarray Dataset on ``member`` x ``k``
        (x ``joint`` or ``axis``), NaN where a member has no such trial (it diverged or
        stopped); the parameters that differ between members are coordinates on ``member``,
        named by their dotted keys (``arm.masses``, ``noise.seed``, ...), with ``status`` the
        reason each ended."""
        import xarray as xr

        from ..io.results import metrics_dataset

        per = [metrics_dataset(s).expand_dims(member=[i]) for i, s in enumerate(self.sessions)]
        ds = xr.concat(
            per,
            dim="member",
            join="outer",
            combine_attrs="drop_conflicts",
            data_vars="all",
            coords="different",
            compat="equals",
        )
        for key, values in _varied(self.sessions).items():
            ds = ds.assign_coords({key: ("member", values)})
        ds = ds.assign_coords(status=("member", [("diverged" if s.diverged else "ok") for s in self.sessions]))
        return ds

    def metric(self, name: str, k: int = -1) -> np.ndarray:
        """``name`` of trial ``k`` (1-based; -1 = each member's last completed) for every member."""
        rows = []
        for s in self.sessions:
            its = s.iterations
            it = (its[-1] if its else None) if k == -1 else next((i for i in its if i["k"] == k), None)
            rows.append(np.full(2, np.nan) if it is None else np.asarray(it[name], float))
        return np.array(rows)


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for key, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = v
    return out


def _varied(sessions) -> dict:
    """The dotted config keys whose values differ between the sessions, with each session's
    value (a list of two is shown as an object array of lists)."""
    flats = [_flat(s.config.to_dict()) for s in sessions]
    out = {}
    for key in flats[0] if flats else ():
        values = [f.get(key) for f in flats]
        if any(v != values[0] for v in values):
            arr = np.empty(len(values), dtype=object) if isinstance(values[0], list) else None
            if arr is not None:
                arr[:] = [tuple(v) if isinstance(v, list) else v for v in values]
            out[key] = arr if arr is not None else np.array(values)
    return out


def _same(configs, path: str):
    section, key = path.split(".")
    values = {getattr(getattr(c, section), key) for c in configs}
    if len(values) > 1:
        raise ValueError(f"{path}: every member of a batch needs the same value, got {sorted(values)}")


def simulate_batch(
    configs: Iterable[Config],
    keep: str | int | None = None,
    chunk: int = 256,
    progress: Callable[[int, int], None] | None = None,
) -> BatchResult:
    """Run one session per config (validated :class:`~rehab_ilc.io.config.Config`) in parallel.

    ``keep``: ``simulation.keep_trials`` for every member (default ``"none"``: metrics only).
    ``chunk``: members whose buffers are in memory at once. ``progress(done, total)`` after
    each chunk.
    """
    configs = list(configs)
    if not configs:
        return BatchResult([], 0)
    for path in ("simulation.dt", "simulation.iterations", "trajectory.duration", "controller.regressor"):
        _same(configs, path)
    keep = "none" if keep is None else keep
    from ..io.config import ConfigError, SimulationConfig

    try:  # validated as the config key it stands for (model_copy alone would not)
        keep = SimulationConfig.model_validate({"keep_trials": keep}).keep_trials
    except ValueError:
        raise ConfigError(
            f"keep: one of 'all', 'none', 'ends' or an integer >= 1 (simulation.keep_trials), got {keep!r}"
        ) from None
    configs = [
        c
        if c.simulation.keep_trials == keep
        else c.model_copy(update={"simulation": c.simulation.model_copy(update={"keep_trials": keep})})
        for c in configs
    ]
    _check_chunk_memory(configs, chunk)
    return _simulate_batch(configs, chunk, progress)


def _check_chunk_memory(configs, chunk: int) -> None:
    """Refuse (:class:`~rehab_ilc.io.config.ConfigError`) a batch whose chunk of members,
    held at once, would need more than the memory budget; checked on the member that needs
    the most (they share the time grid and the number of trials, not patient or muscles)."""
    from .memory import check_memory, session_memory

    largest: dict[tuple[bool, str], Any] = {}
    for c in configs:  # one estimate per kind of member: what sets the columns besides the grid
        largest.setdefault((c.patient.enabled, c.actuator.kind), c)
    worst = max(largest.values(), key=session_memory)
    check_memory(worst, sessions=min(chunk, len(configs)))


def _simulate_batch(configs, chunk, progress) -> BatchResult:
    sessions: list[SessionResult] = []
    steps = 0
    setup = Setup()  # what members with equal sections share, for this batch
    for start in range(0, len(configs), chunk):
        members = [Member(c, setup) for c in configs[start : start + chunk]]
        steps += run_members(members)
        sessions.extend(m.result for m in members)
        if progress:
            progress(len(sessions), len(configs))
    return BatchResult(sessions, steps)


def _distinct(members, get):
    """The distinct objects ``get(member)`` of the members (members built from equal config
    sections hold the very same ones: their Setup), and each member's row among them."""
    rows, table, index = {}, [], np.empty(len(members), dtype=np.int64)
    for b, mem in enumerate(members):
        a = get(mem)
        r = rows.get(id(a))
        if r is None:
            r = rows[id(a)] = len(table)
            table.append(a)
        index[b] = r
    return table, index


def _stack(arrays):
    return np.ascontiguousarray(np.stack(arrays))


# per-trial patients and kept logs are made for at most this many bytes of a block of trials
# (the rest of a session's trials come in further blocks)
_BLOCK_BYTES = 64 * 2**20


def run_members(members: list[Member], progress: Callable[[int, dict | None], None] | None = None) -> int:
    """Every member's session (the rest of it, from the trial after its last) through the
    compiled session step, :func:`~rehab_ilc.simulation.kernel.session_trials`: one member
    directly, several side by side in :func:`~rehab_ilc.simulation.kernel.run_sessions`. The
    members' results receive each trial's metrics and the logs their ``keep_trials`` keeps;
    ``progress(k, metrics)`` after each trial of a single member. Returns the control periods
    simulated. Members share the time grid, the number of trials and the regressor."""
    from numba import typed

    from ..analysis.metric_kernels import N_SUMMARY
    from .kernel import (
        BatchBlock,
        BatchInputs,
        BatchOut,
        MemberInputs,
        MemberModels,
        MemberOut,
        SessionTables,
        Stepping,
        TrialBlock,
        run_sessions,
        session_trials,
    )
    from .session import keep_trial, patient_params

    B, n, m = len(members), members[0].n, members[0].m
    first = members[0]
    iterations, dt = first.cfg.simulation.iterations, first.dt
    k_next = np.array([len(mem.result.iterations) + 1 for mem in members])
    if np.any(k_next != k_next[0]):
        raise ValueError("run_members: the members must have run the same number of trials")
    k_start = int(k_next[0])
    if all(mem.fresh for mem in members):  # as they come from a new batch: zeros, in one block
        u_ff, theta_prev = np.zeros((B, n, 2)), np.zeros((B, n, m))
    else:
        u_ff = _stack([mem.u_ff for mem in members])
        theta_prev = _stack([mem.theta_prev for mem in members])
    keeps = [mem.cfg.simulation.keep_trials for mem in members]
    per_trial_patient = np.array([mem.cfg.patient.enabled for mem in members])
    row_bytes = 8 * n * (40 + m)  # a kept trial's logs
    if progress is not None and B == 1:
        block = 1  # progress after each trial
    else:
        kept_share = max(
            sum(keep_trial(kp, k, iterations) for k in range(1, iterations + 1)) / iterations for kp in set(keeps)
        )
        per_trial = B * (64 + kept_share * row_bytes)
        block = max(1, min(iterations, int(_BLOCK_BYTES // per_trial)))
    inputs: MemberInputs | BatchInputs
    if B == 1:
        mem = first
        models = MemberModels(mem.plant, mem.sensors, mem.ctrl, mem.summary_constants, mem.learning_constants())
        inputs = MemberInputs(
            Stepping(dt, mem.cfg.simulation.substeps, mem.cfg.simulation.max_error),
            mem.x0,
            mem.compiled_exercise(),
            mem.rng,
            mem.noise_plan(),
        )
    else:
        plants, plant_of = _distinct(members, lambda mm: mm.plant)
        sensors, sensors_of = _distinct(members, lambda mm: mm.sensors)
        ctrls, ctrl_of = _distinct(members, lambda mm: mm.ctrl)
        summaries, summary_of = _distinct(members, lambda mm: mm.summary_constants)
        learnings, learning_of = _distinct(members, lambda mm: mm.learning_constants())
        if any(lc.q_filter is None for lc in learnings) and any(lc.q_filter is not None for lc in learnings):
            # one type for the typed list: a filter that passes everything for those without
            from ..control.learning_kernels import QF_NONE, QFilter

            z, e = np.zeros(1), np.zeros((0, 0))
            learnings = [
                lc if lc.q_filter is not None else lc._replace(q_filter=QFilter(QF_NONE, z, z, z, 0, e, e))
                for lc in learnings
            ]
        exercises, exercise_of = _distinct(members, lambda mm: mm.compiled_exercise())
        # what members share is passed once, with each member's row: typed lists cost ~10 us an
        # item to fill from Python
        tables = SessionTables(
            typed.List(plants),
            plant_of,
            typed.List(sensors),
            sensors_of,
            typed.List(ctrls),
            ctrl_of,
            typed.List(summaries),
            summary_of,
            typed.List(learnings),
            learning_of,
            typed.List(exercises),
            exercise_of,
        )
        plans = [mem.noise_plan() for mem in members]
        # the members' random streams as one array (numba unboxes a numpy Generator object
        # through ctypes, tens of microseconds each); fresh ones seeded at once
        rngs = np.empty((B, N_RNG_STATE), dtype=np.uint64)
        fresh = [b for b, mem in enumerate(members) if not mem.rng_started]
        if fresh:
            rngs[fresh] = pcg64_states([members[b].cfg.noise.seed for b in fresh])
        for b, mem in enumerate(members):
            if mem.rng_started:
                rngs[b] = mem.rng
        column = lambda get, dtype=float: np.array([get(mem) for mem in members], dtype=dtype)
        inputs = BatchInputs(
            dt,
            column(lambda mm: mm.cfg.simulation.substeps, np.int64),
            column(lambda mm: mm.cfg.simulation.max_error),
            _stack([mem.x0 for mem in members]),
            rngs,
            _stack([p.use for p in plans]),
            _stack([p.scale for p in plans]),
            np.array([p.nonrep_a for p in plans]),
            _stack([p.nonrep_std for p in plans]),
        )
    active = np.array([not mem.done for mem in members])
    out_noise = np.empty((B, 4, n, 2))  # written (and its pages touched) only for a member that diverges
    steps = 0
    for k_first in range(k_start, iterations + 1, block):
        nk = min(block, iterations - k_first + 1)
        if not active.any():
            break
        patients = np.zeros((B, nk if per_trial_patient.any() else 1, 8))
        for b, mem in enumerate(members):
            if active[b] and per_trial_patient[b]:
                for kk in range(nk):
                    patients[b, kk] = patient_params(mem.cfg, mem.factors[k_first + kk - 1])
        keep_slot = np.full((B, nk), -1, dtype=np.int64)
        slots = 0
        kept_ks = {kp: [kk for kk in range(nk) if keep_trial(kp, k_first + kk, iterations)] for kp in set(keeps)}
        for b in range(B):
            if active[b]:
                for kk in kept_ks[keeps[b]]:
                    keep_slot[b, kk] = slots
                    slots += 1
        kept_logs = TrialLog.empty(0, m, np.zeros((0, 2)), 1.0)  # the shapes of a trial's logs
        kept = TrialOut(*(np.empty((slots, n, *getattr(kept_logs, name).shape[1:])) for name in TrialLog._BUFFERS))
        kept_u_ff = np.empty((slots, n, 2))
        was_active = active.copy()
        summary = np.full((B, nk, N_SUMMARY), np.nan)
        status = np.full((B, nk, 3), -1, dtype=np.int64)
        if B == 1:
            active[0] = session_trials(
                models,
                inputs,
                TrialBlock(k_first, iterations, patients[0], bool(per_trial_patient[0]), keep_slot[0]),
                Learned(u_ff[0], theta_prev[0]),
                MemberOut(summary[0], status[0], out_noise[0], kept, kept_u_ff),
            )
        else:
            run_sessions(
                tables,
                inputs,
                BatchBlock(active, k_first, iterations, patients, per_trial_patient, keep_slot),
                Learned(u_ff, theta_prev),
                BatchOut(summary, status, out_noise, kept, kept_u_ff),
            )
        # as plain ints and floats at once: read element by element, numpy scalars cost more
        status_rows, summary_rows, slot_rows = status.tolist(), summary.tolist(), keep_slot.tolist()
        for b, mem in enumerate(members):
            if not was_active[b]:
                continue
            for kk in range(nk):
                st, i_stop, j_stop = status_rows[b][kk]
                if st < 0:
                    break
                k = k_first + kk
                steps += i_stop + 1
                slot = slot_rows[b][kk]
                if slot >= 0:
                    mem.result.trials.append(
                        TrialLog(
                            **{name: arr[slot] for name, arr in zip(TrialLog._BUFFERS, kept, strict=False)},
                            u_ff=kept_u_ff[slot],
                            stiffness_factor=float(mem.factors[k - 1]),
                            k=k,
                        )
                    )
                elif st not in (OK, FORCE_STOP):
                    # diverged: run that trial again, with the same inputs, to record its log
                    names = ("q", "qd", "nonrep", "f")
                    mem.result.trials.append(
                        _rerun(
                            mem,
                            k,
                            {names[c]: out_noise[b, c] for c in range(4)},
                            patients[b, kk] if per_trial_patient[b] else None,
                            Learned(u_ff[b], theta_prev[b]),
                        )
                    )
                metrics = mem.record(k, st, i_stop, j_stop, summary_rows[b][kk])
                if progress is not None:
                    progress(k, metrics)
    for b, mem in enumerate(members):
        if not mem.has_theta:
            for log in mem.result.trials:
                log.theta = np.zeros((n, 0))
        # views: the members are dropped with the chunk, the batch's arrays with them
        mem.u_ff, mem.theta_prev = u_ff[b], theta_prev[b]
        if B > 1:
            mem.rng = rngs[b]
    return steps


def _rerun(mem, k, noise, patient, learned):
    """Trial ``k`` of ``mem``, which diverged, through :func:`run_trial` with the random inputs
    and learning state it had, for its log."""
    from .kernel import Exercise, Stepping, TrialNoise, run_trial
    from .session import float_tuple

    plant = mem.plant if patient is None else mem.plant._replace(patient=float_tuple(patient))
    log = TrialLog.empty(mem.n, mem.m, learned.u_ff, float(mem.factors[k - 1]), k)
    sim = mem.cfg.simulation
    status = run_trial(
        plant,
        mem.sensors,
        mem.ctrl,
        Stepping(mem.dt, sim.substeps, sim.max_error),
        mem.x0,
        Exercise(mem.q_des, mem.qd_des, mem.f_des, mem.tau_rep + noise["nonrep"], mem.tau_vol),
        TrialNoise(noise["q"], noise["qd"], noise["f"]),
        learned,
        log.buffers(),
    )
    assert status[0] not in (OK, FORCE_STOP)
    return log
