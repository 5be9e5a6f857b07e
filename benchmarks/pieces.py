"""What one control period costs, piece by piece (ns), on the robust preset's scenario:
the arm's forward dynamics, the plant derivative, one RK4 step (4 derivatives), the control
law, a standard normal as a trial draws them (and, as its anchor, the same normal through a
numpy Generator in numba), and a libm cosine for scale. Run: ``python benchmarks/pieces.py``."""

import math
import time

import numba
import numpy as np

from rehab_ilc.control.laws import LawOut, Learned, Measured, Reference, control_step
from rehab_ilc.core.plant import N_STATE, fresh_trig, plant_derivative, rk4_step
from rehab_ilc.io.config import load_config
from rehab_ilc.models.arm import forward_dynamics
from rehab_ilc.numerics.jit import leaf as njit  # as the package compiles them: no reference counting
from rehab_ilc.numerics.random import pcg64_state, standard_normals_into
from rehab_ilc.simulation import session as S


@njit
def _cos(n):
    s = 0.0
    for i in range(n):
        s += math.cos(i * 1e-6)
    return s


@njit
def _fd(p, n):
    s = 0.0
    for i in range(n):
        a, b = forward_dynamics(p, 0.1 + i * 1e-9, 0.5, 0.3, -0.2, 1.0, 2.0)
        s += a
    return s


@njit
def _deriv(plant, n, x, u, k, f, trig):
    s = 0.0
    for i in range(n):
        x[0] = 0.1 + i * 1e-9
        plant_derivative(plant, x, u, (0.0, 0.0, 0.0, 0.0), k, 1, f, trig)
        s += k[1, 2]
    return s


@njit
def _rk4(plant, n, x, u, k, xt, f, trig):
    for _ in range(n):
        rk4_step(plant, x, u, (0.0, 0.0, 0.0, 0.0), 1e-6, k, xt, f, trig)
    return x[0]


@njit
def _ctrl(ctrl, n, qd_, v, qm, vm, fm, fd, st, u, th_p, th, phi, e, ed, tau):
    s = 0.0
    for i in range(n):
        qm[0] = 0.1 + i * 1e-9
        control_step(
            ctrl,
            1e-3,
            0,
            Reference(qd_, v, fd),
            Measured(qm, vm, fm),
            st,
            Learned(u, th_p),
            LawOut(th, phi, e, ed, tau),
        )
        s += tau[0]
    return s


@njit
def _normals(s, n, out):
    for _ in range(n // out.size):  # blocks of a trial's (N+1, 2) channel, as draw_inputs draws them
        standard_normals_into(s, 1.0, out)


@numba.njit  # a Generator argument needs numba's reference counting
def _generator_normals(g, n, out):
    for _ in range(n // out.size):
        for i in range(out.shape[0]):
            for j in range(2):
                out[i, j] = g.standard_normal()


def measure(n: int = 2_000_000) -> dict:
    cfg = load_config(preset="robust")
    plant, ctrl = S.plant_params(cfg), S.controller_params(cfg)
    x = np.zeros(N_STATE)
    x[1] = 0.5
    u = np.array([1.0, 2.0, 0.0, 0.0])
    k, f = np.empty((4, N_STATE)), np.zeros(2)
    block = np.empty((1001, 2))
    ctrl_args = (
        np.array([[0.1, 0.5]]),
        np.array([[0.2, 0.3]]),
        np.array([0.1, 0.49]),
        np.array([0.21, 0.3]),
        np.zeros(2),
        np.zeros((1, 2)),
        np.zeros(7),
        np.zeros((1, 2)),
        np.ones((1, 5)),
        np.zeros((1, 5)),
        np.zeros((2, 5)),
        np.zeros(2),
        np.zeros(2),
        np.zeros(2),
    )
    cases = (
        ("libm cos", lambda m: _cos(m)),
        ("forward dynamics", lambda m: _fd(plant.arm_dyn, m)),
        ("plant derivative", lambda m: _deriv(plant, m, x, u, k, f, fresh_trig())),
        ("RK4 step", lambda m: _rk4(plant, m, x, u, k, x.copy(), f, fresh_trig())),
        ("adaptive law (control_step)", lambda m: _ctrl(ctrl, m, *ctrl_args)),
        ("standard normal (numerics.random)", lambda m: _normals(pcg64_state(1), m, block)),
        ("standard normal (Generator)", lambda m: _generator_normals(np.random.default_rng(1), m, block)),
    )
    out = {}
    for name, call in cases:
        call(10)
        t = time.perf_counter()
        call(n)
        out[name] = (time.perf_counter() - t) / n * 1e9
    return out


def between_trials(repeat: int = 300) -> dict:
    """What a robust member-trial costs besides the trial itself (us, median): the compiled
    metrics, and the learning step with and without its Q-filter (theta, 5 columns)."""
    from rehab_ilc.analysis.metric_kernels import N_SUMMARY, SummaryLogs, trial_summary
    from rehab_ilc.control.learning_kernels import NO_MASK, TrialSignals, learning_update, q_filter_into
    from rehab_ilc.simulation.kernel import ExerciseSignals, Learned, Stepping, TrialNoise, run_trial

    mem = S.Member(load_config(preset="robust"))
    plant, nq, nqd, td, nf = mem.trial_inputs(1)
    log = S.TrialLog.empty(mem.n, mem.m, mem.u_ff, 1.0, 1)
    run_trial(
        plant,
        mem.sensors,
        mem.ctrl,
        Stepping(mem.dt, 1, 1.0),
        mem.x0,
        ExerciseSignals(mem.q_des, mem.qd_des, mem.f_des, td, mem.tau_vol),
        TrialNoise(nq, nqd, nf),
        Learned(mem.u_ff, mem.theta_prev),
        log.buffers(),
    )
    out = np.empty(N_SUMMARY)
    lc = mem.learning_constants()
    signals = TrialSignals(log.theta, log.q_meas, log.qd_meas, log.e_meas, log.ed_meas)

    def step(qf):
        raw = learning_update(lc, mem.ctrl, mem.dt, mem.u_ff, mem.theta_prev, signals, NO_MASK)
        q_filter_into(qf, raw, np.empty_like(raw))

    logs = SummaryLogs(log.x, log.qdd, log.force, log.force_meas, log.theta, log.yielded)
    cases = (
        ("trial metrics (trial_summary)", lambda: trial_summary(logs, mem.summary_constants, mem.n, mem.n - 1, out)),
        ("learning step with Q-filter", lambda: step(lc.q_filter)),
        ("learning step without Q-filter", lambda: step(None)),
    )
    res = {}
    for name, call in cases:
        call()
        ts = []
        for _ in range(repeat):
            t = time.perf_counter()
            call()
            ts.append(time.perf_counter() - t)
        res[name] = float(np.median(ts)) * 1e6
    return res


def report():
    for name, ns in measure().items():
        print(f"  {name:30s} {ns:7.1f} ns")
    for name, us in between_trials().items():
        print(f"  {name:30s} {us:7.1f} us")


if __name__ == "__main__":
    report()
