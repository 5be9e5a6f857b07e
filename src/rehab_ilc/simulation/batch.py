"""Many independent sessions in one call, on every core.

``simulate_batch(configs)`` runs each config's session exactly as
:func:`rehab_ilc.simulation.session.simulate` would — the same :class:`Member` sets it up,
draws its random inputs and learns between its trials — but the members run side by side on
every core, in chunks so that memory stays bounded. When nothing is kept (the default) and
the Q-filter is compiled (not "gust"), each member's whole session runs on one thread in
:func:`rehab_ilc.simulation.kernel.run_sessions` (trial, metrics and learning step compiled,
the random inputs drawn beforehand in ``simulate``'s order); otherwise the trials of all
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

from .kernel import ERROR_BOUND, FORCE_STOP, NONFINITE_STATE, NONFINITE_TORQUE, OK, run_sessions, run_trials
from .session import Member, SessionResult, TrialLog


@dataclass
class BatchResult:
    """One :class:`SessionResult` per member, in the order of the configs."""

    sessions: list[SessionResult]
    control_steps: int  # control periods simulated, over all members and trials

    def metric(self, name: str, k: int = -1) -> np.ndarray:
        """``name`` of trial ``k`` (1-based; -1 = each member's last completed) for every member."""
        rows = []
        for s in self.sessions:
            its = s.iterations
            it = (its[-1] if its else None) if k == -1 else next((i for i in its if i["k"] == k), None)
            rows.append(np.full(2, np.nan) if it is None else np.asarray(it[name], float))
        return np.array(rows)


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
    configs = [c.model_copy(update={"simulation": c.simulation.model_copy(update={"keep_trials": keep})})
               for c in configs]
    sessions, steps = [], 0
    for start in range(0, len(configs), chunk):
        members = [Member(c) for c in configs[start:start + chunk]]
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


def _noise_channels(cfg) -> list:
    """The random inputs of a trial, in the order :meth:`Member.trial_inputs` draws them:
    ``(name, scale)`` of each (n, 2) block of standard normals."""
    nz, d, c = cfg.noise, cfg.disturbance, cfg.contact
    out = []
    if nz.position_std > 0:
        out.append(("q", nz.position_std))
    if nz.velocity_std > 0:
        out.append(("qd", nz.velocity_std))
    if np.any(np.asarray(d.nonrepeating_std) > 0):
        out.append(("nonrep", None))
    if cfg.patient.enabled and c.sensor_std > 0:
        out.append(("f", c.sensor_std))
    return out


# trial inputs drawn for at most this many bytes at a time (the rest of a session's trials
# come in further blocks)
_BLOCK_BYTES = 64 * 2**20


def _run_sessions(members) -> int:
    """Every member's session in :func:`~rehab_ilc.simulation.kernel.run_sessions`, in blocks of
    trials whose random inputs are drawn beforehand, member by member, in the order and from the
    generator that :func:`~rehab_ilc.simulation.session.simulate` uses (so the numbers are the same)."""
    from numba import typed

    from ..analysis._kernels_metrics import N_SUMMARY
    from .session import nonrepeating_disturbance, patient_params

    B, n = len(members), members[0].n
    iterations = members[0].cfg.simulation.iterations
    dt = members[0].dt
    stack = lambda get, dtype=float: np.ascontiguousarray(np.array([get(mem) for mem in members], dtype=dtype))
    channels = [_noise_channels(mem.cfg) for mem in members]
    summ = [mem.summary_constants for mem in members]
    lrn = [mem.learning_constants() for mem in members]
    args_const = dict(
        x0=stack(lambda mm: mm.x0), q_des=stack(lambda mm: mm.q_des), qd_des=stack(lambda mm: mm.qd_des),
        qdd_des=stack(lambda mm: mm.qdd_des), f_des=stack(lambda mm: mm.f_des), tau_rep=stack(lambda mm: mm.tau_rep),
        tau_vol=stack(lambda mm: mm.tau_vol),
    )
    u_ff = stack(lambda mm: mm.u_ff)
    theta_prev = stack(lambda mm: mm.theta_prev)
    use = {name: np.array([any(ch == name for ch, _ in chs) for chs in channels]) for name in ("q", "qd", "nonrep", "f")}
    per_trial_patient = np.array([mem.cfg.patient.enabled for mem in members])
    n_blocks_max = max(1, sum(len(chs) for chs in channels)) * n * 2 * 8
    block = max(1, min(iterations, _BLOCK_BYTES // n_blocks_max))
    plants = typed.List([mem.plant for mem in members])
    sensors = typed.List([mem.sensors for mem in members])
    ctrls = typed.List([mem.ctrl for mem in members])
    active = np.array([not mem.done for mem in members])
    zeros = np.zeros((n, 2))
    steps = 0
    for k_first in range(1, iterations + 1, block):
        nk = min(block, iterations - k_first + 1)
        if not active.any():
            break
        arrays = {name: np.zeros((B, nk, n, 2)) if use[name].any() else np.zeros((1, 1, n, 2))
                  for name in ("q", "qd", "nonrep", "f")}
        patients = np.zeros((B, nk, 8))
        for b, mem in enumerate(members):
            if not active[b]:
                continue
            chs = channels[b]
            if chs:
                z = mem.rng.standard_normal((nk, len(chs), n, 2))  # = the per-trial draws, in sequence
                for c, (name, scale) in enumerate(chs):
                    if name == "nonrep":
                        for kk in range(nk):
                            arrays[name][b, kk] = nonrepeating_disturbance(mem.cfg, n, dt, _Replay(z[kk, c]))
                    else:
                        arrays[name][b] = z[:, c] * scale
            if per_trial_patient[b]:
                for kk in range(nk):
                    patients[b, kk] = patient_params(mem.cfg, mem.factors[k_first + kk - 1])
        was_active = active.copy()
        summary = np.full((B, nk, N_SUMMARY), np.nan)
        status = np.full((B, nk, 3), -1, dtype=np.int64)
        run_sessions(
            plants, sensors, ctrls, active, k_first, iterations, patients, per_trial_patient, dt,
            stack(lambda mm: mm.cfg.simulation.substeps, np.int64), args_const["x0"], args_const["q_des"],
            args_const["qd_des"], args_const["qdd_des"], args_const["f_des"], args_const["tau_rep"], arrays["nonrep"],
            use["nonrep"], args_const["tau_vol"], arrays["q"], use["q"], arrays["qd"], use["qd"], arrays["f"], use["f"],
            zeros, stack(lambda mm: mm.cfg.simulation.max_error), u_ff, theta_prev,
            np.ascontiguousarray(np.stack([s[4] for s in summ])), np.ascontiguousarray(np.stack([s[5] for s in summ])),
            *(np.array([s[i] for s in summ]) for i in (7, 8, 9, 10, 11)),
            np.array([s[12:15] for s in summ], dtype=np.bool_),
            np.array([l[0] for l in lrn], dtype=np.int64), *(np.array([l[i] for l in lrn]) for i in (1, 2, 3)),
            np.array([l[4] for l in lrn], dtype=np.bool_), np.array([l[5] for l in lrn], dtype=np.int64),
            np.array([l[6] for l in lrn], dtype=np.int64), typed.List([l[7] for l in lrn]),
            typed.List([l[8] for l in lrn]), typed.List([l[9] for l in lrn]), summary, status)
        for b, mem in enumerate(members):
            if not was_active[b]:
                continue
            for kk in range(nk):
                st, i_stop, j_stop = (int(v) for v in status[b, kk])
                if st < 0:
                    break
                k = k_first + kk
                steps += i_stop + 1
                if st not in (OK, FORCE_STOP):
                    # diverged: run that trial again, with the same inputs, to record its log
                    mem.u_ff, mem.theta_prev = u_ff[b].copy(), theta_prev[b].copy()
                    log = _rerun(mem, k, {name: arrays[name][b, kk] for name in arrays if use[name][b]},
                                 patients[b, kk] if per_trial_patient[b] else None)
                    mem.finish_trial(k, log, st, i_stop, j_stop, owned=True)
                else:
                    mem.record(k, st, i_stop, j_stop, summary[b, kk])
    for b, mem in enumerate(members):
        mem.u_ff, mem.theta_prev = u_ff[b].copy(), theta_prev[b].copy()
    return steps


class _Replay:
    """Stands in for a generator whose next ``standard_normal`` draw was already made."""

    def __init__(self, z):
        self.z = z

    def standard_normal(self, shape):
        assert self.z.shape == tuple(shape)
        return self.z


def _rerun(mem, k, noise, patient):
    """Trial ``k`` of ``mem`` through :func:`run_trial`, with the random inputs it had."""
    from .kernel import run_trial
    from .session import _tup

    n = mem.n
    zeros = np.zeros((n, 2))
    plant = mem.plant if patient is None else mem.plant._replace(patient=_tup(patient))
    tau_d = mem.tau_rep + noise["nonrep"] if "nonrep" in noise else mem.tau_rep + zeros
    log = TrialLog.empty(n, mem.m, mem.u_ff, float(mem.factors[k - 1]), k)
    sim = mem.cfg.simulation
    status = run_trial(plant, mem.sensors, mem.ctrl, mem.dt, sim.substeps, mem.x0, mem.q_des, mem.qd_des, mem.f_des,
                       tau_d, mem.tau_vol, noise.get("q", zeros), noise.get("qd", zeros), noise.get("f", zeros),
                       mem.u_ff, mem.theta_prev, sim.max_error, *log.buffers())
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
        run_trials(plants, sensors, ctrls, active, dt, substeps, x0, q_des, qd_des, f_des, tau_d, tau_vol,
                   noise_q, noise_qd, noise_f, u_ff, theta_prev, max_error,
                   *(out[name] for name in TrialLog._BUFFERS), status)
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


