"""Many independent sessions in one call, on every core.

``simulate_batch(configs)`` runs each config's session exactly as
:func:`rehab_ilc.simulation.session.simulate` would — the same :class:`Member` sets it up,
draws its random inputs and learns between its trials — but the members run side by side on
every core, in chunks so that memory stays bounded. When nothing is kept (the default) and
the Q-filter is compiled (not "gust"), each member's whole session runs on one thread in
:func:`rehab_ilc.simulation.kernel.run_sessions` (trial, metrics and learning step compiled,
the random inputs drawn there from the member's own generator in ``simulate``'s order);
otherwise the trials of all
members run in :func:`rehab_ilc.simulation.kernel.run_trials` and each learns in Python
between them. Members may differ in everything (arm,
patient, gains, controller, seed) except the time grid, the number of trials and the
regressor, which fix the shape of the buffers; a member that diverges stops, the others go
on. By default no time series is kept (``simulation.keep_trials = "none"`` for every member
unless ``keep`` says otherwise); per-trial metrics are kept for every member.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from .kernel import (ERROR_BOUND, FORCE_STOP, NONFINITE_STATE, NONFINITE_TORQUE, OK, Exercise, Learned, LearningTables,
                     SessionInputs, SessionOut, SessionTables, Stepping, SummaryTables, TrialBlock, TrialNoise,
                     TrialOut, run_sessions, run_trials)
from .session import Member, SessionResult, Setup, TrialLog, nonrepeating_pole


@dataclass
class BatchResult:
    """One :class:`SessionResult` per member, in the order of the configs."""

    sessions: list[SessionResult]
    control_steps: int  # control periods simulated, over all members and trials

    @property
    def metrics(self):
        """Every per-trial metric of every member as an xarray Dataset on ``member`` x ``k``
        (x ``joint`` or ``axis``), NaN where a member has no such trial (it diverged or
        stopped); the parameters that differ between members are coordinates on ``member``,
        named by their dotted keys (``arm.masses``, ``noise.seed``, ...), with ``status`` the
        reason each ended."""
        import xarray as xr

        from ..io.results import metrics_dataset

        per = [metrics_dataset(s).expand_dims(member=[i]) for i, s in enumerate(self.sessions)]
        ds = xr.concat(per, dim="member", join="outer", combine_attrs="drop_conflicts",
                       data_vars="all", coords="different", compat="equals")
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


# what run_trial has written in the row of a stop, by status (the rest of that row is blank)
_WRITTEN_AT_STOP = {
    NONFINITE_STATE: ("x",),
    ERROR_BOUND: ("x",),
    FORCE_STOP: ("x", "force", "force_meas"),
    NONFINITE_TORQUE: ("x", "force", "force_meas", "q_meas", "qd_meas", "theta", "yielded", "e_meas", "ed_meas"),
}


def _same(configs, path: str):
    section, key = path.split(".")
    values = {getattr(getattr(c, section), key) for c in configs}
    if len(values) > 1:
        raise ValueError(f"{path}: every member of a batch needs the same value, got {sorted(values)}")


def simulate_batch(configs, keep=None, chunk: int = 256,
                   progress: Callable[[int, int], None] | None = None) -> BatchResult:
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
        raise ConfigError(f"keep: one of 'all', 'none', 'ends' or an integer >= 1 (simulation.keep_trials), "
                          f"got {keep!r}") from None
    configs = [c.model_copy(update={"simulation": c.simulation.model_copy(update={"keep_trials": keep})})
               for c in configs]
    _check_chunk_memory(configs, chunk)
    # the collector off while the batch runs: the members' metrics are thousands of small
    # dicts and lists, whose allocations would trigger full collections over everything the
    # batch holds (measured: 0.08 s of 0.9 s for 1000 robust members x 5 trials); what they
    # leave is collected when it is back on
    import gc

    was_enabled = gc.isenabled()
    gc.disable()
    try:
        return _simulate_batch(configs, chunk, progress)
    finally:
        if was_enabled:
            gc.enable()


def _check_chunk_memory(configs, chunk: int) -> None:
    """Refuse (:class:`~rehab_ilc.io.config.ConfigError`) a batch whose chunk of members,
    held at once, would need more than the memory budget; checked on the member that needs
    the most (they share the time grid and the number of trials, not patient or muscles)."""
    from .memory import check_memory, session_memory

    largest = {}
    for c in configs:  # one estimate per kind of member: what sets the columns besides the grid
        largest.setdefault((c.patient.enabled, c.actuator.kind), c)
    worst = max(largest.values(), key=session_memory)
    check_memory(worst, sessions=min(chunk, len(configs)))


def _simulate_batch(configs, chunk, progress) -> BatchResult:
    sessions, steps = [], 0
    setup = Setup()  # what members with equal sections share, for this batch
    for start in range(0, len(configs), chunk):
        members = [Member(c, setup) for c in configs[start:start + chunk]]
        # whole sessions in the compiled loop when nothing is kept and the Q-filter is compiled;
        # the rest trial by trial, with the learning step between trials in Python
        whole = [m for m in members if _compiled_session(m)]
        if whole:
            steps += _run_sessions(whole)
        rest = [m for m in members if not _compiled_session(m)]
        if rest:
            steps += _run_chunk(rest)
        sessions.extend(m.result for m in members)
        if progress:
            progress(len(sessions), len(configs))
    return BatchResult(sessions, steps)


def _compiled_session(mem) -> bool:
    qf = mem.q_filter
    return mem.cfg.simulation.keep_trials == "none" and (qf.cutoff_hz is None or qf.edges != "gust")


def _noise_plan(cfg):
    """The random inputs of a trial, as :meth:`Member.trial_inputs` draws them (in this
    order): ``(use, scale, a, std)`` with ``use`` = (angle, velocity, non-repeating
    disturbance, force) noise on, ``scale`` their standard deviations (the disturbance's in
    ``std``, per joint), ``a`` the disturbance's low-pass pole (-1: white)."""
    nz, d, c = cfg.noise, cfg.disturbance, cfg.contact
    std = tuple(float(v) for v in d.nonrepeating_std)  # plain floats: numpy's calls cost more here
    use = (nz.position_std > 0, nz.velocity_std > 0, any(v > 0 for v in std),
           cfg.patient.enabled and c.sensor_std > 0)
    scale = (float(nz.position_std), float(nz.velocity_std), 0.0, float(c.sensor_std))
    return use, scale, nonrepeating_pole(cfg, cfg.simulation.dt), std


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


# per-trial patients are drawn beforehand for at most this many bytes at a time (the rest of
# a session's trials come in further blocks)
_BLOCK_BYTES = 64 * 2**20


def _run_sessions(members) -> int:
    """Every member's session in :func:`~rehab_ilc.simulation.kernel.run_sessions`, which draws
    each trial's random inputs from the member's own generator in the order
    :func:`~rehab_ilc.simulation.session.simulate` does (so the numbers are the same)."""
    from numba import typed

    from ..analysis.metric_kernels import N_SUMMARY
    from .session import patient_params

    B, n = len(members), members[0].n
    iterations = members[0].cfg.simulation.iterations
    dt = members[0].dt
    column = lambda get, dtype=float: np.array([get(mem) for mem in members], dtype=dtype)
    summ = [mem.summary_constants for mem in members]
    # what members share (built from equal config sections, they hold the very same objects)
    # is passed once, with each member's row: typed lists cost ~10 us an item to fill from Python
    exercises, ex = _distinct(members, lambda mm: mm.exercise)
    summaries, th = _distinct(members, lambda mm: mm.summary_constants)
    plants, plant_of = _distinct(members, lambda mm: mm.plant)
    sensors, sensors_of = _distinct(members, lambda mm: mm.sensors)
    ctrls, ctrl_of = _distinct(members, lambda mm: mm.ctrl)
    lrn, lrn_of = _distinct(members, lambda mm: mm.learning_constants())
    plans = [_noise_plan(mem.cfg) for mem in members]
    noise_use = np.array([p[0] for p in plans], dtype=np.bool_)
    noise_scale = np.array([p[1] for p in plans])
    nonrep_a = np.array([p[2] for p in plans])
    nonrep_std = np.array([p[3] for p in plans])
    if all(mem.fresh for mem in members):  # as they come from _simulate_batch: zeros, in one block
        u_ff, theta_prev = np.zeros((B, n, 2)), np.zeros((B, n, members[0].m))
    else:
        u_ff = _stack([mem.u_ff for mem in members])
        theta_prev = _stack([mem.theta_prev for mem in members])
    per_trial_patient = np.array([mem.cfg.patient.enabled for mem in members])
    block = max(1, min(iterations, _BLOCK_BYTES // (B * 8 * 8)))
    tables = SessionTables(typed.List(plants), plant_of, typed.List(sensors), sensors_of, typed.List(ctrls), ctrl_of)
    rngs = typed.List([mem.rng for mem in members])
    active = np.array([not mem.done for mem in members])
    consts = (
        column(lambda mm: mm.cfg.simulation.substeps, np.int64), _stack([mem.x0 for mem in members]), ex,
        *(_stack([e[i] for e in exercises]) for i in range(1, 7)), rngs, noise_use, noise_scale, nonrep_a, nonrep_std,
        column(lambda mm: mm.cfg.simulation.max_error), u_ff, theta_prev, th, _stack([s[4] for s in summaries]),
        _stack([s[5] for s in summaries]),
        *(np.array([s[i] for s in summ]) for i in (7, 8, 9, 10, 11)),
        np.array([s[12:15] for s in summ], dtype=np.bool_),
        lrn_of, np.array([l[0] for l in lrn], dtype=np.int64), *(_stack([l[i] for l in lrn]) for i in (1, 2, 3)),
        np.array([l[4] for l in lrn], dtype=np.bool_), np.array([l[5] for l in lrn], dtype=np.int64),
        np.array([l[6] for l in lrn], dtype=np.int64), typed.List([l[7] for l in lrn]),
        typed.List([l[8] for l in lrn]), typed.List([l[9] for l in lrn]))
    out_noise = np.empty((B, 4, n, 2))  # written (and its pages touched) only for a member that diverges
    steps = 0
    for k_first in range(1, iterations + 1, block):
        nk = min(block, iterations - k_first + 1)
        if not active.any():
            break
        patients = np.zeros((B, nk if per_trial_patient.any() else 1, 8))
        for b, mem in enumerate(members):
            if active[b] and per_trial_patient[b]:
                for kk in range(nk):
                    patients[b, kk] = patient_params(mem.cfg, mem.factors[k_first + kk - 1])
        was_active = active.copy()
        summary = np.full((B, nk, N_SUMMARY), np.nan)
        status = np.full((B, nk, 3), -1, dtype=np.int64)
        run_sessions(tables, TrialBlock(active, k_first, iterations, patients, per_trial_patient),
                     SessionInputs(dt, *consts[0:15]), Learned(*consts[15:17]), SummaryTables(*consts[17:26]),
                     LearningTables(*consts[26:37]), SessionOut(summary, status, out_noise))
        # as plain ints and floats at once: read element by element, numpy scalars cost more
        status_rows, summary_rows = status.tolist(), summary.tolist()
        for b, mem in enumerate(members):
            if not was_active[b]:
                continue
            for kk in range(nk):
                st, i_stop, j_stop = status_rows[b][kk]
                if st < 0:
                    break
                k = k_first + kk
                steps += i_stop + 1
                if st not in (OK, FORCE_STOP):
                    # diverged: run that trial again, with the same inputs, to record its log
                    mem.u_ff, mem.theta_prev = u_ff[b].copy(), theta_prev[b].copy()
                    names = ("q", "qd", "nonrep", "f")
                    log = _rerun(mem, k, {names[c]: out_noise[b, c] for c in range(4) if noise_use[b, c]},
                                 patients[b, kk] if per_trial_patient[b] else None)
                    mem.finish_trial(k, log, st, i_stop, j_stop, owned=True)
                else:
                    mem.record(k, st, i_stop, j_stop, summary_rows[b][kk])
    for b, mem in enumerate(members):
        # views: the members are dropped with the chunk, the batch's arrays with them
        mem.u_ff, mem.theta_prev = u_ff[b], theta_prev[b]
    return steps


def _rerun(mem, k, noise, patient):
    """Trial ``k`` of ``mem`` through :func:`run_trial`, with the random inputs it had."""
    from .kernel import run_trial
    from .session import float_tuple

    n = mem.n
    zeros = np.zeros((n, 2))
    plant = mem.plant if patient is None else mem.plant._replace(patient=float_tuple(patient))
    tau_d = mem.tau_rep + noise["nonrep"] if "nonrep" in noise else mem.tau_rep + zeros
    log = TrialLog.empty(n, mem.m, mem.u_ff, float(mem.factors[k - 1]), k)
    sim = mem.cfg.simulation
    status = run_trial(plant, mem.sensors, mem.ctrl, Stepping(mem.dt, sim.substeps, sim.max_error), mem.x0,
                       Exercise(mem.q_des, mem.qd_des, mem.f_des, tau_d, mem.tau_vol),
                       TrialNoise(noise.get("q", zeros), noise.get("qd", zeros), noise.get("f", zeros)),
                       Learned(mem.u_ff, mem.theta_prev), log.buffers())
    assert status[0] not in (OK, FORCE_STOP)
    return log


def _run_chunk(members) -> int:
    from numba import typed

    B, n, m = len(members), members[0].n, members[0].m
    iterations = members[0].cfg.simulation.iterations
    dt = members[0].dt
    ctrls = typed.List([mem.ctrl for mem in members])
    sensors = typed.List([mem.sensors for mem in members])
    stack = lambda name: np.ascontiguousarray(np.stack([getattr(mem, name) for mem in members]))
    x0, q_des, qd_des, f_des, tau_vol = (stack(a) for a in ("x0", "q_des", "qd_des", "f_des", "tau_vol"))
    substeps = np.array([mem.cfg.simulation.substeps for mem in members], dtype=np.int64)
    max_error = np.array([mem.cfg.simulation.max_error for mem in members])
    buf = TrialLog.empty(n, m, np.zeros((n, 2)), 1.0)
    out = {name: np.empty((B, *getattr(buf, name).shape)) for name in TrialLog._BUFFERS}
    status = np.zeros((B, 3), dtype=np.int64)
    steps = 0
    for k in range(1, iterations + 1):
        active = np.array([not mem.done for mem in members])
        if not active.any():
            break
        inputs = [mem.trial_inputs(k) for mem in members]
        plants = typed.List([inp[0] for inp in inputs])
        noise_q, noise_qd, tau_d, noise_f = (np.ascontiguousarray(np.stack([inp[j] for inp in inputs])) for j in (1, 2, 3, 4))
        u_ff = stack("u_ff")
        theta_prev = stack("theta_prev")
        run_trials((plants, sensors, ctrls), active, Stepping(dt, substeps, max_error), x0,
                   Exercise(q_des, qd_des, f_des, tau_d, tau_vol), TrialNoise(noise_q, noise_qd, noise_f),
                   Learned(u_ff, theta_prev), TrialOut(*(out[name] for name in TrialLog._BUFFERS)), status)
        for b, mem in enumerate(members):
            if not active[b]:
                continue
            if status[b, 0] != OK:  # a stopped trial: blank what the kernel did not write this time
                i_stop = status[b, 1]
                for name in TrialLog._BUFFERS:
                    first = i_stop if name not in _WRITTEN_AT_STOP.get(int(status[b, 0]), ()) else i_stop + 1
                    out[name][b, first:] = 0.0 if name == "yielded" else np.nan
            log = TrialLog(**{name: out[name][b] for name in TrialLog._BUFFERS}, u_ff=u_ff[b],
                           stiffness_factor=float(mem.factors[k - 1]), k=k)
            st, i_stop, j_stop = (int(v) for v in status[b])
            steps += i_stop + 1
            mem.finish_trial(k, log, st, i_stop, j_stop)
    return steps


