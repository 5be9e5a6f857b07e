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

The plant state is ``x = [q (2), q' (2), q_h (2), q_h' (2), P (4)]``: the arm, the patient's
limb (when there is one) and the four muscle-group pressures (with muscles). The disturbance
``tau_d(t_i)`` and the patient's voluntary torque are held like the input.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np
from numba import njit, prange

from .._jit import kernel, leaf, leaf_inline
from .._kernels_learning import LEARN_PID_ILC, LEARN_THETA, learning_step
from ..analysis._kernels_metrics import trial_summary

from ..control.laws import N_CONTROLLER_STATE, S_YIELD, control_step
from ..models.actuator import PAM, A_TLAG, lead_compensate, pam_command_into, pam_torque
from ..models.arm import (L1, L2, chain_kinematics_trig, chain_trig, chain_trig_rotated,
                          forward_dynamics_trig)
from ..models.contact import C_BS, C_KS, cuff_force
from ..models.patient import patient_torque

OK, NONFINITE_STATE, ERROR_BOUND, NONFINITE_TORQUE, FORCE_STOP = 0, 1, 2, 3, 4
STATUS_TEXT = {
    OK: "ok",
    NONFINITE_STATE: "non-finite state",
    ERROR_BOUND: "position error above simulation.max_error",
    NONFINITE_TORQUE: "non-finite controller torque",
    FORCE_STOP: "measured contact force above safety.max_contact_force",
}
N_STATE = 12

Plant = namedtuple(
    "Plant",
    [
        "arm",          # (9,) arm parameters
        "limb",         # (9,) patient limb inertial parameters (same layout)
        "patient",      # (8,) patient impedance (models.patient), this trial's
        "cuff",         # (4,) cuff stiffness N/m, damping N s/m; upper-arm strap N m/rad, N m s/rad
        "has_patient",  # bool
        "actuator",     # int, IDEAL or PAM
        "pam",          # (12,) actuator parameters (models.actuator)
        "tl_gain",      # float, Tondu-Lopez gain (N/bar)
        "dead_steps",   # int, valve dead time in control periods
        "arm_dyn",      # (5,) models.arm.dynamic_constants of the arm
        "limb_dyn",     # (5,) and of the limb
    ],
)

Sensors = namedtuple(
    "Sensors",
    [
        "quantum_q",    # rad, 0 = none
        "quantum_qd",   # rad/s
        "force_offset", # (2,) N
        "force_alpha",  # low-pass coefficient a of y_i = a y_{i-1} + (1 - a) x_i
    ],
)


# The plant's sines and cosines, carried from step to step in an array of TRIG_SIZE: the arm's
# chain_trig (T_ARM), the limb's (T_LIMB), and the angles (q1, q2, q_h1, q_h2) they are of
# (T_ANGLES). Each RK4 step rotates them by its own increments (models.arm.rotate) instead of
# calling libm six times per chain and sample; a state changed from outside (a trial's reset,
# the brakes) no longer matches the angles and is recomputed from libm.
T_ARM, T_LIMB, T_ANGLES = 0, 6, 12
TRIG_SIZE = 16


@leaf
def _trig_of(trig, at, q0, q1):
    """The chain_trig of angles ``q0, q1`` stored at ``at`` in ``trig`` if it is theirs, else
    from libm (and stored)."""
    a = T_ANGLES + (0 if at == T_ARM else 2)
    if not (trig[a] == q0 and trig[a + 1] == q1):
        t = chain_trig(q0, q1)
        for c in range(6):
            trig[at + c] = t[c]
        trig[a] = q0
        trig[a + 1] = q1
    return trig[at], trig[at + 1], trig[at + 2], trig[at + 3], trig[at + 4], trig[at + 5]


@leaf
def plant_trig(plant, x, trig):
    """The arm's and the limb's chain_trig at state ``x`` (the arm's twice without a patient),
    carried in ``trig`` or from libm."""
    ta = _trig_of(trig, T_ARM, x[0], x[1])
    return ta, _trig_of(trig, T_LIMB, x[4], x[5]) if plant.has_patient else ta


@leaf
def _carry_trig(trig, at, t, q0_before, q1_before, q0, q1):
    """Store the chain_trig ``t`` of the angles ``q*_before`` rotated to the step's end ``q0, q1``."""
    a = T_ANGLES + (0 if at == T_ARM else 2)
    r = chain_trig_rotated(t, q0 - q0_before, q1 - q1_before, q0, q1)
    for c in range(6):
        trig[at + c] = r[c]
    trig[a] = q0
    trig[a + 1] = q1


def fresh_trig() -> np.ndarray:
    """A ``trig`` array that matches no state: the first use computes it from libm."""
    return np.full(TRIG_SIZE, np.nan)


@leaf
def _chain_point(p, t, v0, v1):
    """End point of a 2-link chain and its velocity, with the Jacobian: (x, y, vx, vy, j00, j01,
    j10, j11); ``t`` the chain's :func:`~rehab_ilc.models.arm.chain_trig`."""
    x, y, j00, j01, j10, j11 = chain_kinematics_trig(p[L1], p[L2], t[0], t[1], t[4], t[5])
    return x, y, j00 * v0 + j01 * v1, j10 * v0 + j11 * v1, j00, j01, j10, j11


@leaf_inline
def plant_derivative(plant, x, u, td0, td1, vol0, vol1, k, s, force, trig):
    """dx/dt of the plant into row ``s`` of ``k``, for the held input ``u`` (torque (2,) or
    pressure commands (4,)), disturbance torque ``td`` and the patient's voluntary torque;
    ``trig`` the sines and cosines carried with the state (:func:`plant_trig`).

    Writes the cuff force on the robot into ``force``. Scalars and whole arrays with an index
    on purpose: creating array views in this hot path costs more than the physics.
    """
    ta, th = plant_trig(plant, x, trig)
    if not plant.has_patient and plant.actuator != PAM:
        # the arm alone with a torque actuator: the only states that move are q and q'
        k[s, 0] = x[2]
        k[s, 1] = x[3]
        k[s, 2], k[s, 3] = forward_dynamics_trig(plant.arm_dyn, ta[0], ta[2], ta[3], ta[4], x[2], x[3], u[0] - td0,
                                                 u[1] - td1)
        force[0] = 0.0
        force[1] = 0.0
        return
    plant_derivative_trig(plant, x, u, td0, td1, vol0, vol1, k, s, force, ta, th)


@leaf_inline
def plant_derivative_trig(plant, x, u, td0, td1, vol0, vol1, k, s, force, ta, th):
    """:func:`plant_derivative` with the sines and cosines of the arm's (``ta``) and the
    limb's (``th``) angles given (:func:`~rehab_ilc.models.arm.chain_trig`): RK4 rotates them
    from stage to stage instead of calling libm a dozen times per stage."""
    if plant.actuator == PAM:
        t0, t1 = pam_torque(plant.pam, plant.tl_gain, x[8], x[9], x[10], x[11], x[0], x[1])
        for c in range(4):
            k[s, 8 + c] = (u[c] - x[8 + c]) / plant.pam[A_TLAG]
    else:
        t0 = u[0]
        t1 = u[1]
        for c in range(4):
            k[s, 8 + c] = 0.0
    t0 -= td0
    t1 -= td1
    k[s, 0] = x[2]
    k[s, 1] = x[3]
    k[s, 4] = x[6]
    k[s, 5] = x[7]
    if plant.has_patient:
        pr0, pr1, vr0, vr1, r00, r01, r10, r11 = _chain_point(plant.arm, ta, x[2], x[3])
        ph0, ph1, vh0, vh1, h00, h01, h10, h11 = _chain_point(plant.limb, th, x[6], x[7])
        f0, f1 = cuff_force(plant.cuff, pr0, pr1, vr0, vr1, ph0, ph1, vh0, vh1)
        force[0] = f0
        force[1] = f1
        th0, th1 = patient_torque(plant.patient, x[4], x[5], x[6], x[7], vol0, vol1)
        strap = plant.cuff[C_KS] * (x[4] - x[0]) + plant.cuff[C_BS] * (x[6] - x[2])
        t0 += r00 * f0 + r10 * f1 + strap
        t1 += r01 * f0 + r11 * f1
        th0 -= h00 * f0 + h10 * f1 + strap
        th1 -= h01 * f0 + h11 * f1
        k[s, 6], k[s, 7] = forward_dynamics_trig(plant.limb_dyn, th[0], th[2], th[3], th[4], x[6], x[7], th0, th1)
    else:
        force[0] = 0.0
        force[1] = 0.0
        k[s, 6] = 0.0
        k[s, 7] = 0.0
    k[s, 2], k[s, 3] = forward_dynamics_trig(plant.arm_dyn, ta[0], ta[2], ta[3], ta[4], x[2], x[3], t0, t1)


@leaf
def contact_force(plant, x, ta, th):
    """The cuff force on the robot (N) in state ``x``, as a pair (zero without a patient);
    ``ta``, ``th`` the arm's and the limb's chain_trig at ``x`` (:func:`plant_trig`)."""
    if not plant.has_patient:
        return 0.0, 0.0
    pr0, pr1, vr0, vr1, _, _, _, _ = _chain_point(plant.arm, ta, x[2], x[3])
    ph0, ph1, vh0, vh1, _, _, _, _ = _chain_point(plant.limb, th, x[6], x[7])
    return cuff_force(plant.cuff, pr0, pr1, vr0, vr1, ph0, ph1, vh0, vh1)


@leaf_inline
def _rk4_step(plant, x, u, td0, td1, vol0, vol1, h, k, xt, force, trig):
    """One RK4 step of ``h`` seconds; ``k[0]`` keeps the derivative at the start (q'' to log).
    ``trig`` carries the sines and cosines of the angles (:func:`plant_trig`) from step to step.

    Only the states in use are stepped: the arm's four alone for an ideal actuator without a
    patient (the others stay exactly as they are, their derivative being zero)."""
    ta0, th0 = plant_trig(plant, x, trig)
    if not plant.has_patient and plant.actuator != PAM:
        _rk4_arm(plant.arm_dyn, x, u[0] - td0, u[1] - td1, h, k, ta0, trig)
        return
    q0, q1, qh0, qh1 = x[0], x[1], x[4], x[5]
    for s in range(4):
        if s == 0:
            for c in range(N_STATE):
                xt[c] = x[c]
            ta, th = ta0, th0
        else:
            w = 0.5 * h if s < 3 else h
            for c in range(N_STATE):
                xt[c] = x[c] + w * k[s - 1, c]
            # the stage's angles are the step's start moved by w k: rotate the start's trig
            ta = chain_trig_rotated(ta0, w * k[s - 1, 0], w * k[s - 1, 1], xt[0], xt[1])
            th = chain_trig_rotated(th0, w * k[s - 1, 4], w * k[s - 1, 5], xt[4], xt[5]) if plant.has_patient else ta
        plant_derivative_trig(plant, xt, u, td0, td1, vol0, vol1, k, s, force, ta, th)
    for c in range(N_STATE):
        x[c] += h / 6.0 * (k[0, c] + 2.0 * k[1, c] + 2.0 * k[2, c] + k[3, c])
    _carry_trig(trig, T_ARM, ta0, q0, q1, x[0], x[1])
    if plant.has_patient:
        _carry_trig(trig, T_LIMB, th0, qh0, qh1, x[4], x[5])


@leaf_inline
def _rk4_arm(d, x, t0, t1, h, k, t, trig):
    """:func:`_rk4_step` for the arm alone with a torque actuator (net torque ``t0, t1`` held):
    the four states in scalars, the stages' sines and cosines rotated from the step's start
    ``t`` (:func:`~rehab_ilc.models.arm.rotate`) instead of four libm calls per stage, and on
    to the step's end into ``trig``."""
    q0, q1, v0, v1 = x[0], x[1], x[2], x[3]
    a0, a1 = forward_dynamics_trig(d, t[0], t[2], t[3], t[4], v0, v1, t0, t1)
    k[0, 2] = a0
    k[0, 3] = a1
    w = 0.5 * h
    d0, d1 = w * v0, w * v1
    tb = chain_trig_rotated(t, d0, d1, q0 + d0, q1 + d1)
    v0b, v1b = v0 + w * a0, v1 + w * a1
    b0, b1 = forward_dynamics_trig(d, tb[0], tb[2], tb[3], tb[4], v0b, v1b, t0, t1)
    d0, d1 = w * v0b, w * v1b
    tc = chain_trig_rotated(t, d0, d1, q0 + d0, q1 + d1)
    v0c, v1c = v0 + w * b0, v1 + w * b1
    e0, e1 = forward_dynamics_trig(d, tc[0], tc[2], tc[3], tc[4], v0c, v1c, t0, t1)
    d0, d1 = h * v0c, h * v1c
    td = chain_trig_rotated(t, d0, d1, q0 + d0, q1 + d1)
    v0d, v1d = v0 + h * e0, v1 + h * e1
    f0, f1 = forward_dynamics_trig(d, td[0], td[2], td[3], td[4], v0d, v1d, t0, t1)
    g = h / 6.0
    x[0] = q0 + g * (v0 + 2.0 * v0b + 2.0 * v0c + v0d)
    x[1] = q1 + g * (v1 + 2.0 * v1b + 2.0 * v1c + v1d)
    x[2] = v0 + g * (a0 + 2.0 * b0 + 2.0 * e0 + f0)
    x[3] = v1 + g * (a1 + 2.0 * b1 + 2.0 * e1 + f1)
    _carry_trig(trig, T_ARM, t, q0, q1, x[0], x[1])


@leaf
def _quantize(x, quantum):
    if quantum > 0.0:
        return quantum * math.floor(x / quantum + 0.5)
    return x


@kernel
def run_trial(plant, sensors, ctrl, dt, substeps, x0, q_des, qd_des, f_des, tau_dist, tau_vol,
              noise_q, noise_qd, noise_f, u_ff, theta_prev, max_error,
              out_x, out_qdd, out_tau_cmd, out_tau, out_force, out_force_meas, out_pressure_cmd,
              out_theta, out_q_meas, out_qd_meas, out_e_meas, out_ed_meas, out_yield):
    """Simulate one trial; fill the ``out_*`` logs (N+1 rows) and return ``(status, i, joint)``.

    ``x0`` (12,) initial plant state (pressures are overwritten by the first command: the
    valves start settled, as after the rest between trials in which the arm was held).
    ``q_des``/``qd_des`` (N+1, 2) desired trajectory, ``f_des`` (N+1, 2) desired contact
    force, ``tau_dist`` (N+1, 2) disturbance torque, ``tau_vol`` (N+1, 2) the patient's
    voluntary torque, ``noise_*`` additive sensor noise per sample. ``u_ff`` (N+1, 2) learned
    feedforward (PID-ILC), ``theta_prev`` (N+1, m) theta_{k-1} (AILC). Logs: ``out_x`` true
    state, ``out_qdd`` true q'' after the input of the sample, ``out_tau_cmd`` the law's
    torque, ``out_tau`` the torque the actuator delivers at the sample, ``out_force`` true and
    ``out_force_meas`` measured contact force, ``out_pressure_cmd`` valve commands as sent,
    ``out_q_meas``, ``out_qd_meas`` the measured angles and velocities,
    ``out_yield`` 1 where the controller yielded. On a stop, rows from ``i`` on stay as the
    caller set them (NaN) except the offending one.
    """
    m = theta_prev.shape[1]
    # all the trial's scratch is allocated here; the loop itself runs in a leaf function
    # without reference counting (each array passed to a call in a counted function costs
    # an increment and a decrement, every period)
    work = np.zeros(WORK_SIZE)
    phi = np.zeros((2, m))
    delay = np.zeros((plant.dead_steps + 1, 4))
    k = np.empty((4, N_STATE))
    trig = np.empty(TRIG_SIZE)
    return _trial_loop(plant, sensors, ctrl, dt, substeps, x0.copy(), x0.copy(), q_des, qd_des, f_des, tau_dist,
                       tau_vol, noise_q, noise_qd, noise_f, u_ff, theta_prev, max_error, out_x, out_qdd, out_tau_cmd,
                       out_tau, out_force, out_force_meas, out_pressure_cmd, out_theta, out_q_meas, out_qd_meas,
                       out_e_meas, out_ed_meas, out_yield, work, phi, delay, k, trig)


# layout of the trial loop's small scratch vectors in one array
(W_QM, W_QDM, W_FM, W_FFILT, W_E, W_ED, W_TAU, W_CSTATE, W_U, W_PDES, W_PCMD, W_LEAD, W_FORCE) = (
    0, 2, 4, 6, 8, 10, 12, 14, 14 + N_CONTROLLER_STATE, 18 + N_CONTROLLER_STATE, 22 + N_CONTROLLER_STATE,
    26 + N_CONTROLLER_STATE, 30 + N_CONTROLLER_STATE)
WORK_SIZE = 32 + N_CONTROLLER_STATE


@leaf_inline
def sense(plant, sensors, x, trig, first, nq0, nq1, nqd0, nqd1, nf0, nf1, force, f_filt, q_m, qd_m, f_m):
    """The sensors at one instant of the plant state ``x``: the true contact force into
    ``force``, its measurement ``f_m`` (offset, noise ``nf``, first-order low-pass with state
    ``f_filt``, started at the sample itself when ``first``), the measured angles ``q_m`` and
    velocities ``qd_m`` (noise ``nq``, ``nqd``, then quantised). The simulated device of the
    real-time loop and the rig measure with this same function. ``trig``: :func:`plant_trig`'s."""
    if plant.has_patient:
        # the true contact force at this instant (it does not depend on the input)
        ta, th = plant_trig(plant, x, trig)
        force[0], force[1] = contact_force(plant, x, ta, th)
        for a in range(2):
            raw = force[a] + sensors.force_offset[a] + (nf0 if a == 0 else nf1)
            f_filt[a] = raw if first else sensors.force_alpha * f_filt[a] + (1.0 - sensors.force_alpha) * raw
            f_m[a] = f_filt[a]
    else:
        for a in range(2):
            force[a] = 0.0
            f_m[a] = 0.0
    q_m[0] = _quantize(x[0] + nq0, sensors.quantum_q)
    q_m[1] = _quantize(x[1] + nq1, sensors.quantum_q)
    qd_m[0] = _quantize(x[2] + nqd0, sensors.quantum_qd)
    qd_m[1] = _quantize(x[3] + nqd1, sensors.quantum_qd)


@leaf_inline
def controller_cycle(ctrl, plant, dt, i, q_des, qd_des, q_m, qd_m, f_m, f_des, cstate, u_ff, theta_prev, theta,
                     phi, e, ed, tau, p_des, lead_state, p_cmd):
    """One period of the controller: the law (:func:`~rehab_ilc.control.laws.control_step`)
    from the measurements, then, for muscles, the valve commands ``p_cmd`` (bar) that should
    produce its torque (the inverse of eq. 3 into ``p_des``, then the lead compensation of the
    valves' lag). What the simulation kernel and the real-time loop both run, once per period."""
    control_step(ctrl, dt, i, q_des, qd_des, q_m, qd_m, f_m, f_des, cstate, u_ff, theta_prev, theta, phi, e, ed, tau)
    if plant.actuator == PAM:
        pam_command_into(plant.pam, plant.tl_gain, tau, q_m, p_des)
        lead_compensate(plant.pam, p_des, lead_state, i == 0, p_cmd)


@leaf_inline
def valves_apply(plant, i, p_cmd, delay, u):
    """The valves' dead time: this period's command enters the ring buffer ``delay``, and the
    one sent ``dead_steps`` periods ago comes out into ``u`` (bar)."""
    ring = plant.dead_steps + 1
    for c in range(4):
        delay[i % ring, c] = p_cmd[c]
    for c in range(4):
        u[c] = delay[(i + 1) % ring, c] if plant.dead_steps > 0 else p_cmd[c]


@leaf
def _trial_loop(plant, sensors, ctrl, dt, substeps, x, xt, q_des, qd_des, f_des, tau_dist, tau_vol,
                noise_q, noise_qd, noise_f, u_ff, theta_prev, max_error, out_x, out_qdd, out_tau_cmd,
                out_tau, out_force, out_force_meas, out_pressure_cmd, out_theta, out_q_meas, out_qd_meas,
                out_e_meas, out_ed_meas, out_yield, work, phi, delay, k, trig):
    """The body of :func:`run_trial` (``xt`` is RK4 scratch; states beyond the active ones are
    read, never stepped; ``trig`` (TRIG_SIZE,) scratch, :func:`plant_trig`'s, started afresh)."""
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
            _rk4_step(plant, x, u, tau_dist[i, 0], tau_dist[i, 1], tau_vol[i, 0], tau_vol[i, 1], h, k, xt, force,
                      trig)
            if sub == 0:
                # the first stage is the derivative at t_i with the input held: the true q''
                out_qdd[i, 0] = k[0, 2]
                out_qdd[i, 1] = k[0, 3]
    return OK, n - 1, -1


@njit(cache=True, parallel=True)
def run_trials(plants, sensors, ctrls, active, dt, substeps, x0, q_des, qd_des, f_des, tau_dist, tau_vol,
               noise_q, noise_qd, noise_f, u_ff, theta_prev, max_error,
               out_x, out_qdd, out_tau_cmd, out_tau, out_force, out_force_meas, out_pressure_cmd,
               out_theta, out_q_meas, out_qd_meas, out_e_meas, out_ed_meas, out_yield, status):
    """:func:`run_trial` for many sessions at once, one per thread (``numba.prange``).

    Every argument of :func:`run_trial` gains a leading member axis (``plants``, ``sensors``,
    ``ctrls`` are typed lists); members with ``active[b] = False`` are skipped. ``status``
    (B, 3) receives each member's ``(status, i, joint)``.
    """
    for ub in prange(len(plants)):
        b = np.int64(ub)  # prange counts unsigned; typed lists index signed
        if not active[b]:
            continue
        st, i, j = run_trial(plants[b], sensors[b], ctrls[b], dt, substeps[b], x0[b], q_des[b], qd_des[b], f_des[b],
                             tau_dist[b], tau_vol[b], noise_q[b], noise_qd[b], noise_f[b], u_ff[b], theta_prev[b],
                             max_error[b], out_x[b], out_qdd[b], out_tau_cmd[b], out_tau[b], out_force[b],
                             out_force_meas[b], out_pressure_cmd[b], out_theta[b], out_q_meas[b], out_qd_meas[b],
                             out_e_meas[b], out_ed_meas[b], out_yield[b])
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


@njit(cache=True, parallel=True)
def run_sessions(plants, plant_of, sensors, sensors_of, ctrls, ctrl_of, active, k_first, iterations, patients,
                 per_trial_patient, dt, substeps, x0, ex, q_des, qd_des, qdd_des, f_des, tau_rep, tau_vol, rngs,
                 noise_use, noise_scale, nonrep_a, nonrep_std, max_error, u_ff, theta_prev, th, theta_ref, gamma_inv,
                 kp, lengths, m_d, c_d, s_d, flags, lrn_of, learn, l_p, l_i, l_d, lookahead, shift, q_edges, q_b, q_a,
                 q_zi, out_summary, out_status, out_noise):
    """Trials ``k_first .. k_first + K - 1`` of many sessions, each whole on one thread:
    trial (:func:`run_trial`'s loop), metrics (:func:`~rehab_ilc.analysis._kernels_metrics.trial_summary`)
    and the learning step (:func:`~rehab_ilc._kernels_learning.learning_step`) one after the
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
                plant, sens, ctrl, dt, substeps[b], xs, xt, q_des[e], qd_des[e], f_des[e], td, tau_vol[e],
                nq, nqd, nf, u_ff[b], theta_prev[b], max_error[b], lx, lqdd, ltau_cmd, ltau, lforce, lforce_meas,
                lpressure_cmd, ltheta, lq_meas, lqd_meas, le_meas, led_meas, lyield, work, phi, delay, kbuf, trig)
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
            trial_summary(lx, lqdd, lforce, lforce_meas, ltheta, lyield, q_des[e], qd_des[e], qdd_des[e], f_des[e],
                          theta_ref[th[b]], gamma_inv[th[b]], plant.arm_dyn, kp[b], lengths[b], m_d[b], c_d[b], s_d[b],
                          flags[b, 0], flags[b, 1], flags[b, 2], dt, n_valid, i_stop, out_summary[b, kk])
            if st == OK:  # a cut trial teaches nothing
                learning_step(learn[r], ctrl, u_ff[b], ltheta, lq_meas, lqd_meas, le_meas, led_meas, dt, l_p[r],
                              l_i[r], l_d[r], lookahead[r], shift[r], q_edges[r], q_b[r], q_a[r], q_zi[r], u_next,
                              th_next)
                if learn[r] == LEARN_PID_ILC:
                    u_ff[b][:] = u_next
                elif learn[r] == LEARN_THETA:
                    theta_prev[b][:] = th_next
            if k == iterations:
                active[b] = False
                break
