"""The compiled trial loop: sample, control, hold, integrate.

At each sample ``t_i`` (READING.md, discrete-time conventions) the kernel

1. checks the true state for divergence (non-finite, or ``|q_d - q|`` above the bound),
2. forms the measurements: ``q_m = quant(q + n_q)``, ``q_m' = quant(q' + n_qd)`` and the
   contact force ``F_m`` (offset, noise, first-order low-pass),
3. calls :func:`rehab_ilc.control.laws.control_step` once,
4. turns the torque command into what the actuator receives (the torque itself, or valve
   pressure commands by the inverse of eq. 3, delayed by the valve's dead time),
5. holds that input (zero-order hold) over ``[t_i, t_{i+1})`` while the plant is integrated
   with ``substeps`` fixed RK4 steps of ``dt / substeps``.

With a patient, a measured contact force above the limit cuts the trial at that sample
(``FORCE_STOP``): the controller yields on the way up (:mod:`rehab_ilc.control.laws`), and a
force that still reaches the limit ends the trial, as a protective stop would.

The plant (:mod:`rehab_ilc.core.plant`) and the controller's period (:mod:`rehab_ilc.core.cycle`)
are the shared core's; this module is the loop over a trial's samples and over sessions. The
disturbance ``tau_d(t_i)`` and the patient's voluntary torque are held like the input.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np
from numba import njit, prange

from ..analysis.metric_kernels import SummaryConstants, SummaryLogs, trial_summary
from ..control.laws import N_CONTROLLER_STATE, S_YIELD
from ..control.learning_kernels import LEARN_PID_ILC, LEARN_THETA, Learning, TrialSignals, learning_step
from ..core.cycle import (W_CSTATE, W_E, W_ED, W_FFILT, W_FM, W_FORCE, W_LEAD, W_PCMD, W_PDES, W_QDM, W_QM, W_TAU,
                          W_U, WORK_SIZE, controller_cycle)
from ..core.jit import kernel, leaf
from ..core.plant import N_STATE, T_ANGLES, TRIG_SIZE, Plant, plant_derivative, rk4_step, sense, valves_apply
from ..models.actuator import PAM, pam_torque

OK, NONFINITE_STATE, ERROR_BOUND, NONFINITE_TORQUE, FORCE_STOP = 0, 1, 2, 3, 4
STATUS_TEXT = {
    OK: "ok",
    NONFINITE_STATE: "non-finite state",
    ERROR_BOUND: "position error above simulation.max_error",
    NONFINITE_TORQUE: "non-finite controller torque",
    FORCE_STOP: "measured contact force above safety.max_contact_force",
}
# What a trial runs on and writes, by name (the model: the plant, sensors and controller
# parameters are frozen tuples; the data: these arrays, passed in and out)
Stepping = namedtuple("Stepping", [
    "dt",          # s, the control period
    "substeps",    # RK4 steps per period
    "max_error",   # rad, |q_d - q| beyond which the trial diverged
])
Exercise = namedtuple("Exercise", [
    "q_des", "qd_des",  # (N+1, 2) desired trajectory, rad, rad/s
    "f_des",       # (N+1, 2) desired contact force, N
    "tau_dist",    # (N+1, 2) disturbance torque, N m
    "tau_vol",     # (N+1, 2) the patient's voluntary torque, N m
])
TrialNoise = namedtuple("TrialNoise", ["q", "qd", "f"])  # (N+1, 2) additive sensor noise per sample
Learned = namedtuple("Learned", [
    "u_ff",        # (N+1, 2) learned feedforward (PID-ILC), N m
    "theta_prev",  # (N+1, m) theta_{k-1} (AILC)
])
# the logs a trial fills (N+1 rows each; TrialLog's buffers, in this order)
TrialOut = namedtuple("TrialOut", ["x", "qdd", "tau_cmd", "tau", "force", "force_meas", "pressure_cmd", "theta",
                                   "q_meas", "qd_meas", "e_meas", "ed_meas", "yielded"])
# the trial loop's own scratch: the state and RK4's copy, the small vectors (core.cycle's
# layout), the regressor, the valves' ring, RK4's stages, the carried sines and cosines
TrialScratch = namedtuple("TrialScratch", ["x", "xt", "work", "phi", "delay", "k", "trig"])


@kernel
def run_trial(plant, sensors, ctrl, stepping, x0, exercise, noise, learned, out):
    """Simulate one trial; fill the logs ``out`` (a :data:`TrialOut`, N+1 rows) and return
    ``(status, i, joint)``.

    ``x0`` (12,) initial plant state (pressures are overwritten by the first command: the
    valves start settled, as after the rest between trials in which the arm was held).
    ``stepping`` a :data:`Stepping`, ``exercise`` an :data:`Exercise`, ``noise`` a
    :data:`TrialNoise`, ``learned`` what earlier trials taught (:data:`Learned`). Logs: ``x``
    true state, ``qdd`` true q'' after the input of the sample, ``tau_cmd`` the law's torque,
    ``tau`` the torque the actuator delivers at the sample, ``force`` true and ``force_meas``
    measured contact force, ``pressure_cmd`` valve commands as sent, ``q_meas``, ``qd_meas``
    the measured angles and velocities, ``e_meas``, ``ed_meas`` the errors the law saw,
    ``yielded`` 1 where the controller yielded. On a stop, rows from ``i`` on stay as the caller
    set them (NaN) except the offending one.
    """
    m = learned.theta_prev.shape[1]
    # all the trial's scratch is allocated here; the loop itself runs in a leaf function
    # without reference counting (each array passed to a call in a counted function costs
    # an increment and a decrement, every period)
    scratch = TrialScratch(x0.copy(), x0.copy(), np.zeros(WORK_SIZE), np.zeros((2, m)),
                           np.zeros((plant.dead_steps + 1, 4)), np.empty((4, N_STATE)), np.empty(TRIG_SIZE))
    return _trial_loop(plant, sensors, ctrl, stepping, exercise, noise, learned, out, scratch)


@leaf
def _trial_loop(plant, sensors, ctrl, stepping, exercise, noise, learned, out, scratch):
    """The body of :func:`run_trial` (``scratch.xt`` is RK4's; states beyond the active ones are
    read, never stepped; ``scratch.trig`` (TRIG_SIZE,) :func:`plant_trig`'s, started afresh)."""
    dt, substeps, max_error = stepping
    q_des, qd_des, f_des, tau_dist, tau_vol = exercise
    noise_q, noise_qd, noise_f = noise
    u_ff, theta_prev = learned
    (out_x, out_qdd, out_tau_cmd, out_tau, out_force, out_force_meas, out_pressure_cmd, out_theta, out_q_meas,
     out_qd_meas, out_e_meas, out_ed_meas, out_yield) = out
    x, xt, work, phi, delay, k, trig = scratch
    n = q_des.shape[0]
    q_m = work[W_QM:W_QM + 2]
    qd_m = work[W_QDM:W_QDM + 2]
    f_m = work[W_FM:W_FM + 2]
    f_filt = work[W_FFILT:W_FFILT + 2]
    e = work[W_E:W_E + 2]
    ed = work[W_ED:W_ED + 2]
    tau = work[W_TAU:W_TAU + 2]
    cstate = work[W_CSTATE:W_CSTATE + N_CONTROLLER_STATE]
    u = work[W_U:W_U + 4]
    p_des = work[W_PDES:W_PDES + 4]
    p_cmd = work[W_PCMD:W_PCMD + 4]
    lead_state = work[W_LEAD:W_LEAD + 4]
    force = work[W_FORCE:W_FORCE + 2]
    h = dt / substeps
    for c in range(T_ANGLES, TRIG_SIZE):
        trig[c] = np.nan  # matches no state: the trial's first sample takes libm's values
    for i in range(n):
        for c in range(N_STATE):
            out_x[i, c] = x[c]
        for j in range(8 if plant.has_patient else 4):
            if not math.isfinite(x[j]):
                return NONFINITE_STATE, i, j % 2
        for j in range(2):
            if abs(q_des[i, j] - x[j]) > max_error:
                return ERROR_BOUND, i, j
        sense(plant, sensors, x, trig, i == 0, noise_q[i, 0], noise_q[i, 1], noise_qd[i, 0], noise_qd[i, 1],
              noise_f[i, 0], noise_f[i, 1], force, f_filt, q_m, qd_m, f_m)
        for a in range(2):
            out_force[i, a] = force[a]
            out_force_meas[i, a] = f_m[a]
        if plant.has_patient and math.sqrt(f_m[0] * f_m[0] + f_m[1] * f_m[1]) > ctrl.f_max:
            # yielding did not keep the force under the limit: cut the trial here
            return FORCE_STOP, i, -1
        for j in range(2):
            out_q_meas[i, j] = q_m[j]
            out_qd_meas[i, j] = qd_m[j]
        controller_cycle(ctrl, plant, dt, i, q_des, qd_des, q_m, qd_m, f_m, f_des, cstate, u_ff, theta_prev,
                         out_theta, phi, e, ed, tau, p_des, lead_state, p_cmd)
        out_yield[i] = cstate[S_YIELD]
        for j in range(2):
            out_e_meas[i, j] = e[j]
            out_ed_meas[i, j] = ed[j]
            out_tau_cmd[i, j] = tau[j]
            if not math.isfinite(tau[j]):
                return NONFINITE_TORQUE, i, j
        if plant.actuator == PAM:
            if i == 0:
                # the valves start settled, as after the rest between trials in which the arm was held
                for r in range(plant.dead_steps + 1):
                    for c in range(4):
                        delay[r, c] = p_cmd[c]
                for c in range(4):
                    x[8 + c] = p_des[c]
                    out_x[0, 8 + c] = p_des[c]
            valves_apply(plant, i, p_cmd, delay, u)
            for c in range(4):
                out_pressure_cmd[i, c] = p_cmd[c]
            out_tau[i, 0], out_tau[i, 1] = pam_torque(plant.pam, plant.tl_gain, x[8], x[9], x[10], x[11], x[0], x[1])
        else:
            u[0] = tau[0]
            u[1] = tau[1]
            out_tau[i, 0] = tau[0]
            out_tau[i, 1] = tau[1]
        if i == n - 1:
            # the true acceleration with the last input held (no step follows to compute it)
            plant_derivative(plant, x, u, tau_dist[i, 0], tau_dist[i, 1], tau_vol[i, 0], tau_vol[i, 1], k, 0, force,
                             trig)
            out_qdd[i, 0] = k[0, 2]
            out_qdd[i, 1] = k[0, 3]
            break
        for sub in range(substeps):
            rk4_step(plant, x, u, tau_dist[i, 0], tau_dist[i, 1], tau_vol[i, 0], tau_vol[i, 1], h, k, xt, force,
                      trig)
            if sub == 0:
                # the first stage is the derivative at t_i with the input held: the true q''
                out_qdd[i, 0] = k[0, 2]
                out_qdd[i, 1] = k[0, 3]
    return OK, n - 1, -1


@njit(cache=True, parallel=True)
def run_trials(models, active, stepping, x0, exercise, noise, learned, out, status):
    """:func:`run_trial` for many sessions at once, one per thread (``numba.prange``).

    ``models`` = ``(plants, sensors, ctrls)``, typed lists of each member's; every array of
    :func:`run_trial`'s named arguments gains a leading member axis (``stepping``'s
    ``substeps`` and ``max_error`` too; its ``dt`` is shared); members with ``active[b] =
    False`` are skipped. ``status`` (B, 3) receives each member's ``(status, i, joint)``.
    """
    plants, sensors, ctrls = models
    for ub in prange(len(plants)):
        b = np.int64(ub)  # prange counts unsigned; typed lists index signed
        if not active[b]:
            continue
        ex, nz, ln, o = exercise, noise, learned, out
        st, i, j = run_trial(plants[b], sensors[b], ctrls[b], Stepping(stepping.dt, stepping.substeps[b],
                                                                      stepping.max_error[b]), x0[b],
                             Exercise(ex.q_des[b], ex.qd_des[b], ex.f_des[b], ex.tau_dist[b], ex.tau_vol[b]),
                             TrialNoise(nz.q[b], nz.qd[b], nz.f[b]), Learned(ln.u_ff[b], ln.theta_prev[b]),
                             TrialOut(o.x[b], o.qdd[b], o.tau_cmd[b], o.tau[b], o.force[b], o.force_meas[b],
                                      o.pressure_cmd[b], o.theta[b], o.q_meas[b], o.qd_meas[b], o.e_meas[b],
                                      o.ed_meas[b], o.yielded[b]))
        status[b, 0] = st
        status[b, 1] = i
        status[b, 2] = j


@leaf
def valid_samples(status, i_stop):
    """Samples a trial's metrics run over: all that were recorded, or up to a force cut."""
    return i_stop + 1 if status != FORCE_STOP else max(i_stop, 1)


@kernel
def _normals_into(g, scale, out):
    """Standard normals from the generator ``g`` (numba draws numpy's own stream) times
    ``scale``, into ``out`` (n, 2) row by row: ``g.standard_normal((n, 2)) * scale``."""
    for i in range(out.shape[0]):
        for j in range(2):
            out[i, j] = g.standard_normal() * scale


@leaf
def colored_noise_into(w, a, std0, std1):
    """White noise ``w`` (n, 2) turned in place into the non-repeating disturbance (N m): a
    first-order low-pass ``y_i = a y_{i-1} + sqrt(1 - a^2) w_i`` (kept at unit variance; no
    filter when ``a < 0``), times the standard deviation of each joint."""
    if a >= 0.0:
        s = math.sqrt(1.0 - a * a)
        for i in range(1, w.shape[0]):
            for j in range(2):
                w[i, j] = a * w[i - 1, j] + s * w[i, j]
    for i in range(w.shape[0]):
        w[i, 0] *= std0
        w[i, 1] *= std1


# run_sessions' arguments, by name: per distinct set of sections a table and each member's
# row in it (a batch's members share their arm, exercise and gains, so these are few), and per
# member its own arrays (a leading member axis)
SessionTables = namedtuple("SessionTables", ["plants", "plant_of", "sensors", "sensors_of", "ctrls", "ctrl_of"])
TrialBlock = namedtuple("TrialBlock", [
    "active",      # (B,) bool, cleared as members end
    "k_first",     # the block's first trial (1-based)
    "iterations",  # the session's last trial
    "patients",    # (B, K or 1, 8) each trial's patient impedance
    "per_trial_patient",  # (B,) bool: the patient changes from trial to trial
])
SessionInputs = namedtuple("SessionInputs", [
    "dt", "substeps", "x0",
    "ex",          # (B,) each member's row of the exercise tables that follow
    "q_des", "qd_des", "qdd_des", "f_des", "tau_rep", "tau_vol",
    "rngs", "noise_use", "noise_scale", "nonrep_a", "nonrep_std",  # the random inputs' plan
    "max_error",
])
SummaryTables = namedtuple("SummaryTables", ["th", "theta_ref", "gamma_inv", "kp", "lengths", "m_d", "c_d", "s_d",
                                             "flags"])
LearningTables = namedtuple("LearningTables", ["lrn_of", "learn", "l_p", "l_i", "l_d", "lookahead", "shift",
                                               "q_edges", "q_b", "q_a", "q_zi"])
SessionOut = namedtuple("SessionOut", ["summary", "status", "noise"])


@njit(cache=True, parallel=True)
def run_sessions(tables, block, inputs, learned, summaries, learning, out):
    """Trials ``block.k_first .. k_first + K - 1`` of many sessions, each whole on one thread:
    trial (:func:`run_trial`'s loop), metrics (:func:`~rehab_ilc.analysis.metric_kernels.trial_summary`)
    and the learning step (:func:`~rehab_ilc.control.learning_kernels.learning_step`) one after the
    other, with the logs in the thread's own buffers (they stay in its cache; nothing is kept).

    Per member ``b`` (leading axis; ``rngs`` a typed list): its constants, the patient of each
    trial (``patients[b, kk]`` when ``per_trial_patient[b]``, else its plant's), and its
    learning state ``u_ff[b]``, ``theta_prev[b]``, updated in place. What members share is
    stored once, in tables with each member's row: its plant ``plants[plant_of[b]]``, sensors
    ``sensors[sensors_of[b]]`` and controller ``ctrls[ctrl_of[b]]`` (typed lists), the exercise's
    arrays (``q_des``, ``qd_des``, ``qdd_des``, ``f_des``, ``tau_rep``, ``tau_vol``) at row
    ``ex[b]``, ``theta_ref`` and ``gamma_inv`` at row ``th[b]``, the learning constants (``learn``,
    ``l_p``, ``l_i``, ``l_d``, ``lookahead``, ``shift``, ``q_edges``; ``q_b``, ``q_a``, ``q_zi``
    typed lists) at row ``lrn_of[b]``. The random
    inputs of each trial are drawn here, from the member's own generator ``rngs[b]``, in the
    order :meth:`~rehab_ilc.simulation.session.Member.trial_inputs` draws them (the numbers
    are ``simulate``'s): the channels ``noise_use[b]`` = (angle, velocity, non-repeating
    disturbance, force), scaled by ``noise_scale[b]`` (angle, velocity, -, force std), the
    disturbance low-passed by :func:`colored_noise_into` (``nonrep_a[b]``, ``nonrep_std[b]``).
    ``flags[b]`` = (has_theta, has_patient, has_pressure). Out: ``out_summary[b, kk]`` and
    ``out_status[b, kk]`` = (status, i, joint) of each trial run (rows of trials not run are
    left as they were). A member stops (``active[b] = False``) after its last trial or a
    divergence; its learning state is then that of the trial that diverged and
    ``out_noise[b]`` holds that trial's random inputs (the four channels), so the caller can
    run it again to record it.
    """
    plants, plant_of, sensors, sensors_of, ctrls, ctrl_of = tables
    active, k_first, iterations, patients, per_trial_patient = block
    (dt, substeps, x0, ex, q_des, qd_des, qdd_des, f_des, tau_rep, tau_vol, rngs, noise_use, noise_scale, nonrep_a,
     nonrep_std, max_error) = inputs
    u_ff, theta_prev = learned
    th, theta_ref, gamma_inv, kp, lengths, m_d, c_d, s_d, flags = summaries
    lrn_of, learn, l_p, l_i, l_d, lookahead, shift, q_edges, q_b, q_a, q_zi = learning
    out_summary, out_status, out_noise = out
    n = q_des.shape[1]
    m = theta_prev.shape[2]
    nk = out_status.shape[1]
    for ub in prange(active.shape[0]):
        b = np.int64(ub)  # prange counts unsigned; typed lists index signed
        if not active[b]:
            continue
        plant0 = plants[plant_of[b]]
        sens = sensors[sensors_of[b]]
        ctrl = ctrls[ctrl_of[b]]
        r = lrn_of[b]
        lx = np.empty((n, N_STATE))
        lqdd = np.empty((n, 2))
        ltau_cmd = np.empty((n, 2))
        ltau = np.empty((n, 2))
        lforce = np.empty((n, 2))
        lforce_meas = np.empty((n, 2))
        lpressure_cmd = np.full((n, 4), np.nan)
        ltheta = np.empty((n, m))
        lq_meas = np.empty((n, 2))
        lqd_meas = np.empty((n, 2))
        le_meas = np.empty((n, 2))
        led_meas = np.empty((n, 2))
        lyield = np.empty(n)
        work = np.empty(WORK_SIZE)
        phi = np.empty((2, m))
        delay = np.empty((plant0.dead_steps + 1, 4))
        kbuf = np.empty((4, N_STATE))
        trig = np.empty(TRIG_SIZE)
        xs = np.empty(N_STATE)
        xt = np.empty(N_STATE)
        td = np.empty((n, 2))
        nq = np.zeros((n, 2))
        nqd = np.zeros((n, 2))
        nrep = np.zeros((n, 2))
        nf = np.zeros((n, 2))
        g = rngs[b]
        e = ex[b]
        u_next = np.empty((n, 2))
        th_next = np.empty((n, m))
        no_mask = np.ones(0, dtype=np.bool_)  # a batch learns at every sample
        for kk in range(nk):
            k = k_first + kk
            plant = plant0
            if per_trial_patient[b]:
                p = patients[b, kk]
                plant = Plant(plant0.arm, plant0.limb, (p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7]), plant0.cuff,
                              plant0.has_patient, plant0.actuator, plant0.pam, plant0.tl_gain, plant0.dead_steps,
                              plant0.arm_dyn, plant0.limb_dyn)
            # this trial's random inputs, in Member.trial_inputs' order
            if noise_use[b, 0]:
                _normals_into(g, noise_scale[b, 0], nq)
            if noise_use[b, 1]:
                _normals_into(g, noise_scale[b, 1], nqd)
            if noise_use[b, 2]:
                _normals_into(g, 1.0, nrep)
                colored_noise_into(nrep, nonrep_a[b], nonrep_std[b, 0], nonrep_std[b, 1])
                for i in range(n):
                    for j in range(2):
                        td[i, j] = tau_rep[e, i, j] + nrep[i, j]
            else:
                td[:] = tau_rep[e]
            if noise_use[b, 3]:
                _normals_into(g, noise_scale[b, 3], nf)
            # as a fresh run_trial: zeroed scratch, the rows a trial may leave unwritten blank
            work[:] = 0.0
            phi[:] = 0.0
            delay[:] = 0.0
            lyield[:] = 0.0
            lqdd[0, :] = np.nan
            ltheta[0, :] = np.nan
            xs[:] = x0[b]
            xt[:] = x0[b]
            st, i_stop, j_stop = _trial_loop(
                plant, sens, ctrl, Stepping(dt, substeps[b], max_error[b]),
                Exercise(q_des[e], qd_des[e], f_des[e], td, tau_vol[e]), TrialNoise(nq, nqd, nf),
                Learned(u_ff[b], theta_prev[b]),
                TrialOut(lx, lqdd, ltau_cmd, ltau, lforce, lforce_meas, lpressure_cmd, ltheta, lq_meas, lqd_meas,
                         le_meas, led_meas, lyield),
                TrialScratch(xs, xt, work, phi, delay, kbuf, trig))
            out_status[b, kk, 0] = st
            out_status[b, kk, 1] = i_stop
            out_status[b, kk, 2] = j_stop
            if st != OK and st != FORCE_STOP:
                active[b] = False  # diverged: the caller records it, with these inputs
                out_noise[b, 0] = nq
                out_noise[b, 1] = nqd
                out_noise[b, 2] = nrep
                out_noise[b, 3] = nf
                break
            n_valid = valid_samples(st, i_stop)
            constants = SummaryConstants(q_des[e], qd_des[e], qdd_des[e], f_des[e], theta_ref[th[b]], gamma_inv[th[b]],
                                         plant.arm_dyn, kp[b], lengths[b], m_d[b], c_d[b], s_d[b], flags[b, 0],
                                         flags[b, 1], flags[b, 2], dt)
            trial_summary(SummaryLogs(lx, lqdd, lforce, lforce_meas, ltheta, lyield), constants, n_valid, i_stop,
                          out_summary[b, kk])
            if st == OK:  # a cut trial teaches nothing
                lc = Learning(learn[r], l_p[r], l_i[r], l_d[r], lookahead[r], shift[r], q_edges[r], q_b[r], q_a[r],
                              q_zi[r])
                learning_step(lc, ctrl, dt, u_ff[b], theta_prev[b], TrialSignals(ltheta, lq_meas, lqd_meas, le_meas,
                                                                                led_meas), no_mask, u_next, th_next)
                if learn[r] == LEARN_PID_ILC:
                    u_ff[b][:] = u_next
                elif learn[r] == LEARN_THETA:
                    theta_prev[b][:] = th_next
            if k == iterations:
                active[b] = False
                break
