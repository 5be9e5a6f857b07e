"""Many independent sessions in one call, on every core.

``simulate_batch(configs)`` runs each config's session exactly as
:func:`rehab_ilc.simulation.session.simulate` would — the same :class:`Member` sets it up,
draws its random inputs and learns between its trials — but the trials of all members run
side by side in the compiled :func:`rehab_ilc.simulation.kernel.run_trials` (one member per
thread), in chunks so that memory stays bounded. Members may differ in everything (arm,
patient, gains, controller, seed) except the time grid, the number of trials and the
regressor, which fix the shape of the buffers; a member that diverges stops, the others go
on. By default no time series is kept (``simulation.keep_trials = "none"`` for every member
unless ``keep`` says otherwise); per-trial metrics are kept for every member.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from .kernel import ERROR_BOUND, FORCE_STOP, NONFINITE_STATE, NONFINITE_TORQUE, OK, run_trials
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
        steps += _run_chunk(members)
        sessions.extend(m.result for m in members)
        if progress:
            progress(len(sessions), len(configs))
    return BatchResult(sessions, steps)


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


