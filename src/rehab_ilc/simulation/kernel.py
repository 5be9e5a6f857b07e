"""The compiled trial loop: sample, control, hold, integrate.

At each sample ``t_i`` (READING.md, discrete-time conventions) the kernel

1. checks the true state for divergence (non-finite, or ``|q_d - q|`` above the bound),
2. forms the measurement ``q_m = quant(q + n_q)``, ``q_m' = quant(q' + n_qd)``,
3. calls :func:`rehab_ilc.control.laws.control_step` once,
4. holds that torque (zero-order hold) over ``[t_i, t_{i+1})`` while the arm is integrated
   with ``substeps`` fixed RK4 steps of ``dt / substeps``.

The disturbance ``tau_d(t_i)`` is held in the same way and enters eq. 1 as ``tau - tau_d``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..control.laws import control_step
from ..models.arm import forward_dynamics_into

OK, NONFINITE_STATE, ERROR_BOUND, NONFINITE_TORQUE = 0, 1, 2, 3
STATUS_TEXT = {
    OK: "ok",
    NONFINITE_STATE: "non-finite state",
    ERROR_BOUND: "position error above simulation.max_error",
    NONFINITE_TORQUE: "non-finite controller torque",
}


@njit(cache=True)
def _rk4_step(p, q, qd, tau_net, h, acc, kq, kv, qt, vt):
    # kq[s], kv[s]: stage derivatives of q and q'
    for s in range(4):
        if s == 0:
            for j in range(2):
                qt[j] = q[j]
                vt[j] = qd[j]
        else:
            c = 0.5 * h if s < 3 else h
            for j in range(2):
                qt[j] = q[j] + c * kq[s - 1, j]
                vt[j] = qd[j] + c * kv[s - 1, j]
        forward_dynamics_into(p, qt, vt, tau_net, acc)
        for j in range(2):
            kq[s, j] = vt[j]
            kv[s, j] = acc[j]
    for j in range(2):
        q[j] += h / 6.0 * (kq[0, j] + 2.0 * kq[1, j] + 2.0 * kq[2, j] + kq[3, j])
        qd[j] += h / 6.0 * (kv[0, j] + 2.0 * kv[1, j] + 2.0 * kv[2, j] + kv[3, j])


@njit(cache=True)
def _quantize(x, quantum):
    if quantum > 0.0:
        return quantum * math.floor(x / quantum + 0.5)
    return x


@njit(cache=True)
def run_trial(p, q_des, qd_des, dt, substeps, x0, tau_dist, noise_q, noise_qd, quantum_q, quantum_qd,
              ctrl, u_ff, theta_prev, max_error,
              out_q, out_qd, out_tau, out_theta, out_e_meas, out_ed_meas):
    """Simulate one trial; fill the ``out_*`` logs (N+1 rows) and return ``(status, i, joint)``.

    ``p`` arm parameters, ``q_des``/``qd_des`` (N+1, 2) desired trajectory, ``x0`` initial
    ``[q1, q2, q1', q2']``, ``tau_dist`` (N+1, 2) disturbance torque, ``noise_*`` additive
    sensor noise, ``quantum_*`` quantisation steps (0 = none). ``u_ff`` (N+1, 2) learned
    feedforward (PID-ILC), ``theta_prev`` (N+1, m) theta_{k-1} (AILC). On a stop, rows from
    ``i`` on are left as they were (NaN from the caller) except the offending one.
    """
    n = q_des.shape[0]
    m = theta_prev.shape[1]
    q = np.empty(2)
    qd = np.empty(2)
    q[0] = x0[0]
    q[1] = x0[1]
    qd[0] = x0[2]
    qd[1] = x0[3]
    q_m = np.empty(2)
    qd_m = np.empty(2)
    e = np.empty(2)
    ed = np.empty(2)
    integral_e = np.zeros(2)
    tau = np.zeros(2)
    tau_net = np.empty(2)
    phi = np.zeros((2, m))
    acc = np.empty(2)
    kq = np.empty((4, 2))
    kv = np.empty((4, 2))
    qt = np.empty(2)
    vt = np.empty(2)
    h = dt / substeps
    for i in range(n):
        for j in range(2):
            out_q[i, j] = q[j]
            out_qd[i, j] = qd[j]
        for j in range(2):
            if not (math.isfinite(q[j]) and math.isfinite(qd[j])):
                return NONFINITE_STATE, i, j
        for j in range(2):
            if abs(q_des[i, j] - q[j]) > max_error:
                return ERROR_BOUND, i, j
        for j in range(2):
            q_m[j] = _quantize(q[j] + noise_q[i, j], quantum_q)
            qd_m[j] = _quantize(qd[j] + noise_qd[i, j], quantum_qd)
            e[j] = q_des[i, j] - q_m[j]
            ed[j] = qd_des[i, j] - qd_m[j]
            integral_e[j] += e[j] * dt
            out_e_meas[i, j] = e[j]
            out_ed_meas[i, j] = ed[j]
        control_step(ctrl, e, ed, q_m, qd_m, integral_e, u_ff[i], theta_prev[i], out_theta[i], phi, tau)
        for j in range(2):
            out_tau[i, j] = tau[j]
            if not math.isfinite(tau[j]):
                return NONFINITE_TORQUE, i, j
        if i == n - 1:
            break
        for j in range(2):
            tau_net[j] = tau[j] - tau_dist[i, j]
        for _ in range(substeps):
            _rk4_step(p, q, qd, tau_net, h, acc, kq, kv, qt, vt)
    return OK, n - 1, -1
