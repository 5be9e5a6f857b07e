"""Compiled per-trial metrics: the one implementation that sessions, batches and the
real-time loop use (the readable numpy versions in :mod:`rehab_ilc.analysis.metrics` are
pinned to it by the tests). Definitions in :mod:`rehab_ilc.analysis.metrics`.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np

from ..numerics.buffers import fill_1d
from ..numerics.jit import kernel

# layout of the summary vector of one trial
(
    S_RMS_E,
    S_MAX_E,
    S_RMS_ED,
    S_ENERGY,
    S_RMS_F,
    S_MAX_F,
    S_MAX_F_NORM,
    S_RMS_RES,
    S_MAX_P,
    S_YIELD_N,
    S_YIELD_FIRST,
    S_YIELD_MAX,
    S_F_STOP,
) = (0, 2, 4, 6, 7, 9, 11, 12, 14, 15, 16, 17, 18)
N_SUMMARY = 19


# what a trial's metrics are computed from: the trial's logs (the data) ...
SummaryLogs = namedtuple(
    "SummaryLogs",
    [
        "x",  # (N+1, 12) true state
        "qdd",  # (N+1, 2) true q''
        "force",
        "force_meas",  # (N+1, 2) true and measured contact force (N)
        "theta",  # (N+1, m) the trial's estimate
        "yielded",  # (N+1,) how much the controller yielded
    ],
)
# ... and what is the same for every trial of a session (the model)
SummaryConstants = namedtuple(
    "SummaryConstants",
    [
        "q_des",
        "qd_des",
        "qdd_des",
        "f_des",  # (N+1, 2) the exercise and the desired force
        "theta_ref",  # (N+1, m) the reference theta of the energy's integral
        "gamma_inv",  # (m, m) Gamma^-1
        "arm_dyn",  # the arm's dynamic constants (models.arm.dynamic_constants)
        "kp",
        "lengths",
        "m_d",
        "c_d",
        "s_d",  # per joint: K_P, link lengths, the target impedance
        "has_theta",
        "has_patient",
        "has_pressure",  # bool: which metrics exist
        "dt",  # s
    ],
)


# one piece: one compiled pass over the samples; each call level is compiled again inside its caller
@kernel
def trial_summary(logs, constants, n_valid, i_stop, out):
    """The metrics of one trial over its first ``n_valid`` samples, into ``out`` (N_SUMMARY,),
    from its :data:`SummaryLogs` and the session's :data:`SummaryConstants`. Entries not
    computed are NaN.

    Parameters
    ----------
    logs : SummaryLogs
        The trial's logs (:data:`SummaryLogs`): true state, q'', true and measured contact force,
        theta and the yield, N+1 rows each.
    constants : SummaryConstants
        What every trial of the session shares (:data:`SummaryConstants`): the exercise, the
        desired force, theta_ref and Gamma^-1, the arm, K_P, the target impedance, which metrics
        exist, ``dt``.
    n_valid : int
        The number of samples counted, from the first (>= 1).
    i_stop : int
        The sample where the trial ended (the measured force at it is reported, with a patient).
    out : numpy.ndarray
        (N_SUMMARY,), receives the metrics at the ``S_*`` offsets (SI units, rad).

    Returns
    -------
    numpy.ndarray
        ``out``.
    """
    x, qdd, force, force_meas, theta, yielded = logs
    (
        q_des,
        qd_des,
        qdd_des,
        f_des,
        theta_ref,
        gamma_inv,
        arm_dyn,
        kp,
        lengths,
        m_d,
        c_d,
        s_d,
        has_theta,
        has_patient,
        has_pressure,
        dt,
    ) = constants
    fill_1d(out, np.nan)
    n = n_valid
    for j in range(2):
        se = 0.0
        sed = 0.0
        mx = 0.0
        for i in range(n):
            e = q_des[i, j] - x[i, j]
            ed = qd_des[i, j] - x[i, 2 + j]
            se += e * e
            sed += ed * ed
            if abs(e) > mx or i == 0:
                mx = abs(e)
        out[S_RMS_E + j] = math.sqrt(se / n)
        out[S_MAX_E + j] = mx
        out[S_RMS_ED + j] = math.sqrt(sed / n)
    # W_k = 1/2 e'^T M(q) e' + 1/2 e^T K_P e at the end, + 1/2 int theta~^T Gamma^-1 theta~ dt
    last = n - 1
    m11c, m22, m2l1lc2, _, _ = arm_dyn
    c2 = math.cos(x[last, 1])
    m11 = m11c + 2.0 * m2l1lc2 * c2
    m12 = m22 + m2l1lc2 * c2
    e0, e1 = q_des[last, 0] - x[last, 0], q_des[last, 1] - x[last, 1]
    v0, v1 = qd_des[last, 0] - x[last, 2], qd_des[last, 1] - x[last, 3]
    w = 0.5 * ((v0 * m11 + v1 * m12) * v0 + (v0 * m12 + v1 * m22) * v1) + 0.5 * (e0 * (kp[0] * e0) + e1 * (kp[1] * e1))
    if has_theta:
        m = theta.shape[1]
        diagonal = True
        for r in range(m):
            for c in range(m):
                if r != c and gamma_inv[r, c] != 0.0:
                    diagonal = False
        integral = 0.0
        prev = 0.0
        for i in range(n):
            quad = 0.0
            for r in range(m):
                err = theta_ref[i, r] - theta[i, r]
                if diagonal:  # the same sum without its zero terms
                    acc = err * gamma_inv[r, r]
                else:
                    acc = 0.0
                    for c in range(m):
                        acc += (theta_ref[i, c] - theta[i, c]) * gamma_inv[c, r]
                quad += acc * err
            if i > 0:
                integral += dt * (quad + prev) / 2.0
            prev = quad
        w += 0.5 * integral
    out[S_ENERGY] = w
    if has_patient:
        l1, l2 = lengths[0], lengths[1]
        fmax_norm = 0.0
        for a in range(2):
            sf = 0.0
            mf = 0.0
            for i in range(n):
                sf += force[i, a] * force[i, a]
                mf = max(mf, abs(force[i, a]))
            out[S_RMS_F + a] = math.sqrt(sf / n)
            out[S_MAX_F + a] = mf
        r0 = 0.0
        r1 = 0.0
        for i in range(n):
            fmax_norm = max(fmax_norm, math.hypot(force[i, 0], force[i, 1]))
            # M_d e'' + C_d e' + S_d e - J(q)^T (F_d - F), eq. 4 in joint space
            q0, q1 = x[i, 0], x[i, 1]
            s1, c1 = math.sin(q0), math.cos(q0)
            s12, c12 = math.sin(q0 + q1), math.cos(q0 + q1)
            df0, df1 = f_des[i, 0] - force[i, 0], f_des[i, 1] - force[i, 1]
            jtf0 = (-l1 * s1 - l2 * s12) * df0 + (l1 * c1 + l2 * c12) * df1
            jtf1 = -l2 * s12 * df0 + l2 * c12 * df1
            res0 = (
                m_d[0] * (qdd_des[i, 0] - qdd[i, 0])
                + c_d[0] * (qd_des[i, 0] - x[i, 2])
                + s_d[0] * (q_des[i, 0] - x[i, 0])
                - jtf0
            )
            res1 = (
                m_d[1] * (qdd_des[i, 1] - qdd[i, 1])
                + c_d[1] * (qd_des[i, 1] - x[i, 3])
                + s_d[1] * (q_des[i, 1] - x[i, 1])
                - jtf1
            )
            r0 += res0 * res0
            r1 += res1 * res1
        out[S_MAX_F_NORM] = fmax_norm
        out[S_RMS_RES] = math.sqrt(r0 / n)
        out[S_RMS_RES + 1] = math.sqrt(r1 / n)
        out[S_F_STOP] = math.hypot(force_meas[i_stop, 0], force_meas[i_stop, 1])
    if has_pressure:
        mp = -np.inf
        for i in range(n):
            for c in range(4):
                mp = max(mp, x[i, 8 + c])
        out[S_MAX_P] = mp
    # yielding, over every sample the trial reached
    count = 0
    first = -1
    ymax = 0.0
    for i in range(yielded.shape[0]):
        if yielded[i] > 0:
            count += 1
            if first < 0:
                first = i
            ymax = max(ymax, yielded[i])
    out[S_YIELD_N] = count
    out[S_YIELD_FIRST] = first
    out[S_YIELD_MAX] = ymax
    return out
