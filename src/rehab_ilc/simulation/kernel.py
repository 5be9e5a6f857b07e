"""The compiled trial loop: sample, control, hold, integrate.

At each sample ``t_i`` (docs/decisions.md, discrete-time conventions) the kernel

1. checks the true state for divergence (non-finite, or ``|q_d - q|`` above the bound),
2. forms the measurements: ``q_m = quant(q + n_q)``, ``q_m' = quant(q' + n_qd)`` and the
   contact force ``F_m`` (offset, noise, first-order low-pass),
3. calls :func:`rehab_ilc.control.laws.control_step` once,
4. turns the torque command into what the actuator receives (the torque itself, or valve
   pressure commands by the inverse of eq. 3, delayed by the valve's dead time),
5. holds that input (zero-order hold) over ``[t_i, t_{i+1})`` while the plant is integrated
   with ``substeps`` fixed RK4 steps of ``dt / substeps``.

With a patient, a contact force above the limit, measured or read before the sensor's
low-pass (:func:`~rehab_ilc.core.plant.raw_force_norm`), cuts the trial at that sample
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

from ..analysis.metric_kernels import SummaryLogs, trial_summary
from ..control.laws import N_CONTROLLER_STATE, S_YIELD, LawOut, Learned, Measured, Reference
from ..control.learning_kernels import (
    LEARN_NONE,
    LEARN_PID_ILC,
    LEARN_THETA,
    TrialSignals,
    learning_update,
    q_filter_into,
)
from ..core.cycle import (
    W_CSTATE,
    W_E,
    W_ED,
    W_FFILT,
    W_FM,
    W_FORCE,
    W_LEAD,
    W_PCMD,
    W_PDES,
    W_QDM,
    W_QM,
    W_TAU,
    W_U,
    WORK_SIZE,
    controller_cycle,
)
from ..core.plant import (
    N_STATE,
    T_ANGLES,
    TRIG_SIZE,
    Plant,
    plant_derivative,
    raw_force_norm,
    rk4_step,
    sense,
    valves_apply,
)
from ..models.actuator import PAM, pam_torque
from ..numerics.buffers import copy_1d, copy_2d, fill_1d, fill_2d
from ..numerics.jit import kernel, kernel_inline, leaf
from ..numerics.random import standard_normals_into

OK, NONFINITE_STATE, ERROR_BOUND, NONFINITE_TORQUE, FORCE_STOP = 0, 1, 2, 3, 4
STATUS_TEXT = {
    OK: "ok",
    NONFINITE_STATE: "non-finite state",
    ERROR_BOUND: "position error above simulation.max_error",
    NONFINITE_TORQUE: "non-finite controller torque",
    FORCE_STOP: "contact force (measured or unfiltered) above safety.max_contact_force",
}
# What a trial runs on and writes, by name (the model: the plant, sensors and controller
# parameters are frozen tuples; the data: these arrays, passed in and out)
Stepping = namedtuple(
    "Stepping",
    [
        "dt",  # s, the control period
        "substeps",  # RK4 steps per period
        "max_error",  # rad, |q_d - q| beyond which the trial diverged
    ],
)
ExerciseSignals = namedtuple(
    "ExerciseSignals",
    [
        "q_des",
        "qd_des",  # (N+1, 2) desired trajectory, rad, rad/s
        "f_des",  # (N+1, 2) desired contact force, N
        "tau_dist",  # (N+1, 2) disturbance torque, N m
        "tau_vol",  # (N+1, 2) the patient's voluntary torque, N m
    ],
)
TrialNoise = namedtuple("TrialNoise", ["q", "qd", "f"])  # (N+1, 2) additive sensor noise per sample
# the logs a trial fills (N+1 rows each; TrialLog's buffers, in this order)
TrialOut = namedtuple(
    "TrialOut",
    [
        "x",
        "qdd",
        "tau_cmd",
        "tau",
        "force",
        "force_meas",
        "pressure_cmd",
        "theta",
        "q_meas",
        "qd_meas",
        "e_meas",
        "ed_meas",
        "yielded",
    ],
)
# the trial loop's own scratch: the state and RK4's copy, the small vectors (core.cycle's
# layout), the regressor, the valves' ring, RK4's stages, the carried sines and cosines
TrialScratch = namedtuple("TrialScratch", ["x", "xt", "work", "phi", "delay", "k", "trig"])


@kernel
def run_trial(plant, sensors, ctrl, stepping, x0, exercise, noise, learned, out):
    """Simulate one trial; fill the logs ``out`` and return ``(status, i, joint)``.

    Parameters
    ----------
    plant : Plant
        The compiled plant's parameters (:func:`~rehab_ilc.simulation.build.plant_params`).
    sensors : Sensors
        The sensors' parameters (:func:`~rehab_ilc.simulation.build.sensor_params`).
    ctrl : ControllerParams
        The law's parameters (:func:`~rehab_ilc.simulation.build.controller_params`).
    stepping : Stepping
        A :data:`Stepping`: the control period (s), the RK4 steps per period and the bound on
        ``|q_d - q|`` (rad) beyond which the trial diverged.
    x0 : numpy.ndarray
        (12,) initial plant state (pressures are overwritten by the first command: the valves
        start settled, as after the rest between trials in which the arm was held).
    exercise : ExerciseSignals
        An :data:`ExerciseSignals`: the (N+1, 2) desired trajectory (rad, rad/s), desired
        contact force (N), disturbance torque and the patient's voluntary torque (N m).
    noise : TrialNoise
        A :data:`TrialNoise`: the (N+1, 2) additive angle (rad), velocity (rad/s) and force (N)
        sensor noise of each sample.
    learned : Learned
        What earlier trials taught (:data:`Learned`): the feedforward ``u_ff`` (N+1, 2) (N m)
        and theta_{k-1} ``theta_prev`` (N+1, m); read only.
    out : TrialOut
        The logs, filled in place (a :data:`TrialOut`, N+1 rows each): ``x`` true state,
        ``qdd`` true q'' after the input of the sample, ``tau_cmd`` the law's torque, ``tau``
        the torque the actuator delivers at the sample, ``force`` true and ``force_meas``
        measured contact force, ``pressure_cmd`` valve commands as sent, ``theta`` theta_k,
        ``q_meas``, ``qd_meas`` the measured angles and velocities, ``e_meas``, ``ed_meas`` the
        errors the law saw, ``yielded`` 1 where the controller yielded. On a stop, rows from
        ``i`` on stay as the caller set them (NaN) except the offending one.

    Returns
    -------
    tuple of int
        ``(status, i, joint)``: :data:`OK`, or why the trial stopped (``NONFINITE_STATE``,
        ``ERROR_BOUND``, ``NONFINITE_TORQUE``, ``FORCE_STOP``); the sample it ended at (N for
        a trial that ran to its end); the joint (0-based) that diverged, -1 for none.
    """
    m = learned.theta_prev.shape[1]
    # all the trial's scratch is allocated here; the loop itself runs in a leaf function
    # without reference counting (each array passed to a call in a counted function costs
    # an increment and a decrement, every period)
    scratch = TrialScratch(
        x0.copy(),
        x0.copy(),
        np.zeros(WORK_SIZE),
        np.zeros((2, m)),
        np.zeros((plant.dead_steps + 1, 4)),
        np.empty((4, N_STATE)),
        np.empty(TRIG_SIZE),
    )
    return _trial_loop(plant, sensors, ctrl, stepping, exercise, noise, learned, out, scratch)


# one piece: the compiled per-period loop, without reference counting; its callees are inlined
@leaf
def _trial_loop(plant, sensors, ctrl, stepping, exercise, noise, learned, out, scratch):
    """The body of :func:`run_trial` (``scratch.xt`` is RK4's; states beyond the active ones are
    read, never stepped; ``scratch.trig`` (TRIG_SIZE,) :func:`plant_trig`'s, started afresh)."""
    dt, substeps, max_error = stepping
    q_des, qd_des, f_des, tau_dist, tau_vol = exercise
    noise_q, noise_qd, noise_f = noise
    u_ff, theta_prev = learned
    (
        out_x,
        out_qdd,
        out_tau_cmd,
        out_tau,
        out_force,
        out_force_meas,
        out_pressure_cmd,
        out_theta,
        out_q_meas,
        out_qd_meas,
        out_e_meas,
        out_ed_meas,
        out_yield,
    ) = out
    x, xt, work, phi, delay, k, trig = scratch
    n = q_des.shape[0]
    q_m = work[W_QM : W_QM + 2]
    qd_m = work[W_QDM : W_QDM + 2]
    f_m = work[W_FM : W_FM + 2]
    f_filt = work[W_FFILT : W_FFILT + 2]
    e = work[W_E : W_E + 2]
    ed = work[W_ED : W_ED + 2]
    tau = work[W_TAU : W_TAU + 2]
    cstate = work[W_CSTATE : W_CSTATE + N_CONTROLLER_STATE]
    u = work[W_U : W_U + 4]
    p_des = work[W_PDES : W_PDES + 4]
    p_cmd = work[W_PCMD : W_PCMD + 4]
    lead_state = work[W_LEAD : W_LEAD + 4]
    force = work[W_FORCE : W_FORCE + 2]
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
        sense(
            plant,
            sensors,
            x,
            trig,
            i == 0,
            (noise_q[i, 0], noise_q[i, 1], noise_qd[i, 0], noise_qd[i, 1], noise_f[i, 0], noise_f[i, 1]),
            force,
            f_filt,
            (q_m, qd_m, f_m),
        )
        for a in range(2):
            out_force[i, a] = force[a]
            out_force_meas[i, a] = f_m[a]
        if plant.has_patient and (
            math.sqrt(f_m[0] * f_m[0] + f_m[1] * f_m[1]) > ctrl.f_max
            or raw_force_norm(sensors, force, noise_f[i, 0], noise_f[i, 1]) > ctrl.f_max
        ):
            # yielding did not keep the force under the limit: cut the trial here. The check
            # reads the sensor before its low-pass too (the law acts on the filtered force):
            # a slow filter would otherwise let the true force far past the limit unseen
            return FORCE_STOP, i, -1
        for j in range(2):
            out_q_meas[i, j] = q_m[j]
            out_qd_meas[i, j] = qd_m[j]
        controller_cycle(
            ctrl,
            plant,
            dt,
            i,
            Reference(q_des, qd_des, f_des),
            Measured(q_m, qd_m, f_m),
            cstate,
            learned,
            LawOut(out_theta, phi, e, ed, tau),
            (p_des, lead_state, p_cmd),
        )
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
            plant_derivative(
                plant, x, u, (tau_dist[i, 0], tau_dist[i, 1], tau_vol[i, 0], tau_vol[i, 1]), k, 0, force, trig
            )
            out_qdd[i, 0] = k[0, 2]
            out_qdd[i, 1] = k[0, 3]
            break
        for sub in range(substeps):
            rk4_step(plant, x, u, (tau_dist[i, 0], tau_dist[i, 1], tau_vol[i, 0], tau_vol[i, 1]), h, k, xt, force, trig)
            if sub == 0:
                # the first stage is the derivative at t_i with the input held: the true q''
                out_qdd[i, 0] = k[0, 2]
                out_qdd[i, 1] = k[0, 3]
    return OK, n - 1, -1


@leaf
def valid_samples(status, i_stop):
    """Samples a trial's metrics run over: all that were recorded, or up to a force cut.

    Parameters
    ----------
    status : int
        The trial's status (:data:`OK`, :data:`FORCE_STOP`, ...).
    i_stop : int
        The sample the trial ended at.

    Returns
    -------
    int
        ``i_stop + 1``; for a force cut the samples before the cut (at least one).
    """
    return i_stop + 1 if status != FORCE_STOP else max(i_stop, 1)


@leaf
def colored_noise_into(w, a, std0, std1):
    """White noise turned in place into the non-repeating disturbance: a first-order low-pass
    ``y_i = a y_{i-1} + sqrt(1 - a^2) w_i`` (kept at unit variance), times the standard
    deviation of each joint.

    Parameters
    ----------
    w : numpy.ndarray
        (n, 2) unit white noise in, the disturbance torque (N m) out.
    a : float
        The low-pass pole (:func:`~rehab_ilc.simulation.build.nonrepeating_pole`); no filter
        when ``a < 0``.
    std0 : float
        Joint 1's standard deviation (N m).
    std1 : float
        Joint 2's standard deviation (N m).
    """
    if a >= 0.0:
        s = math.sqrt(1.0 - a * a)
        for i in range(1, w.shape[0]):
            for j in range(2):
                w[i, j] = a * w[i - 1, j] + s * w[i, j]
    for i in range(w.shape[0]):
        w[i, 0] *= std0
        w[i, 1] *= std1


# The random inputs of a trial, as a plan (the model: which channels are on and their scale)
# and the arrays they are drawn into (the data)
NoisePlan = namedtuple(
    "NoisePlan",
    [
        "use",  # (4,) bool: angle, velocity, non-repeating disturbance, force-sensor noise on
        "scale",  # (4,) their standard deviations (the disturbance's in nonrep_std)
        "nonrep_a",  # the disturbance's low-pass pole (-1: white)
        "nonrep_std",  # (2,) the disturbance's standard deviation per joint, N m
    ],
)
TrialDraws = namedtuple("TrialDraws", ["q", "qd", "nonrep", "f"])  # (N+1, 2) each


@kernel_inline
def draw_inputs(g, plan, draws):
    """A trial's random inputs from the member's generator state ``g`` (a
    :func:`~rehab_ilc.numerics.random.pcg64_state`, advanced in place), in one fixed order: angle
    noise, velocity noise, the non-repeating disturbance (white, then
    :func:`colored_noise_into`), the force sensor's noise; a channel that is off draws nothing
    and is zero. The one place a session's random inputs are drawn.

    Parameters
    ----------
    g : numpy.ndarray
        (N_RNG_STATE,) uint64 generator state, advanced in place.
    plan : NoisePlan
        A :data:`NoisePlan`: which channels are on, their standard deviations, the
        disturbance's low-pass pole and its standard deviation per joint (N m).
    draws : TrialDraws
        A :data:`TrialDraws` of (N+1, 2) arrays, filled in place: ``q`` angle noise (rad),
        ``qd`` velocity noise (rad/s), ``nonrep`` the non-repeating disturbance (N m), ``f``
        the force sensor's noise (N).
    """
    if plan.use[0]:
        standard_normals_into(g, plan.scale[0], draws.q)
    else:
        fill_2d(draws.q, 0.0)
    if plan.use[1]:
        standard_normals_into(g, plan.scale[1], draws.qd)
    else:
        fill_2d(draws.qd, 0.0)
    if plan.use[2]:
        standard_normals_into(g, 1.0, draws.nonrep)
        colored_noise_into(draws.nonrep, plan.nonrep_a, plan.nonrep_std[0], plan.nonrep_std[1])
    else:
        fill_2d(draws.nonrep, 0.0)
    if plan.use[3]:
        standard_normals_into(g, plan.scale[3], draws.f)
    else:
        fill_2d(draws.f, 0.0)


@kernel_inline
def trial_end(summary_constants, lc, ctrl, logs, stop, learned, mask, summary, nxt):
    """What follows a trial: its metrics, then what it teaches the next one. The between-trial
    half of :func:`session_trials`, and what the real-time loop runs in its rests.

    Parameters
    ----------
    summary_constants : SummaryConstants
        What :func:`~rehab_ilc.analysis.metric_kernels.trial_summary` needs besides the logs
        (a :data:`~rehab_ilc.analysis.metric_kernels.SummaryConstants`).
    lc : Learning
        The learning constants (a :data:`~rehab_ilc.control.learning_kernels.Learning`); its
        ``learn`` LEARN_NONE learns nothing.
    ctrl : ControllerParams
        The law's parameters, as the trial ran on them.
    logs : TrialOut
        The trial's logs (a :data:`TrialOut`).
    stop : tuple of int
        The trial's ``(status, i_stop)``, as :func:`run_trial` returned them.
    learned : Learned
        What the trial ran on (a :data:`Learned`); read only.
    mask : numpy.ndarray
        (N+1,) bool, or an empty array: learn at every sample; as in
        :func:`~rehab_ilc.control.learning_kernels.learning_update`.
    summary : numpy.ndarray
        (N_SUMMARY,) receives the metrics (NaN for a diverged trial).
    nxt : Learned
        Receives the next trial's (Q-filtered) ``u_ff`` or theta (a :data:`Learned`).

    Returns
    -------
    int
        What was learned: LEARN_NONE (a diverged or cut trial teaches nothing), LEARN_PID_ILC
        (into ``nxt.u_ff``) or LEARN_THETA (into ``nxt.theta_prev``).
    """
    status, i_stop = stop
    if status != OK and status != FORCE_STOP:
        fill_1d(summary, np.nan)
        return LEARN_NONE
    trial_summary(
        SummaryLogs(logs.x, logs.qdd, logs.force, logs.force_meas, logs.theta, logs.yielded),
        summary_constants,
        valid_samples(status, i_stop),
        i_stop,
        summary,
    )
    if status != OK or lc.learn == LEARN_NONE:
        return LEARN_NONE
    # the learning step: the update, then the Q-filter (called here directly, not through a
    # function of their own: each level of calls between compiled functions optimizes its
    # callees' code once more when first compiled)
    raw = learning_update(
        lc,
        ctrl,
        summary_constants.dt,
        learned.u_ff,
        learned.theta_prev,
        TrialSignals(logs.theta, logs.q_meas, logs.qd_meas, logs.e_meas, logs.ed_meas),
        mask,
    )
    q_filter_into(lc.q_filter, raw, nxt.u_ff if lc.learn == LEARN_PID_ILC else nxt.theta_prev)
    return lc.learn


# One member's session as the compiled session step takes it, by name: its models (frozen
# parameter tuples), its inputs, the block of trials to run, and where the results go
MemberModels = namedtuple(
    "MemberModels",
    [
        "plant",
        "sensors",
        "ctrl",
        "summary",  # the SummaryConstants of its metrics
        "learning",  # its Learning constants
    ],
)
MemberInputs = namedtuple(
    "MemberInputs",
    [
        "stepping",  # a Stepping
        "x0",  # (12,) initial state of every trial
        "exercise",  # an ExerciseSignals whose tau_dist is the repeating disturbance only
        "rng",  # its generator state (N_RNG_STATE,) uint64, rehab_ilc.numerics.random
        "plan",  # its NoisePlan
    ],
)
TrialBlock = namedtuple(
    "TrialBlock",
    [
        "k_first",  # the block's first trial (1-based)
        "iterations",  # the session's last trial
        "patients",  # (K, 8) each trial's patient impedance (per_trial_patient), else unused
        "per_trial_patient",  # bool: the patient changes from trial to trial
        "keep_slot",  # (K,) int: the slot of kept that receives a trial's logs, -1: not kept
    ],
)
MemberOut = namedtuple(
    "MemberOut",
    [
        "summary",  # (K, N_SUMMARY) each trial's metrics
        "status",  # (K, 3) each trial's (status, i, joint); rows of trials not run left as they were
        "noise",  # (4, N+1, 2) a diverged trial's draws (TrialDraws' order), for its rerun
        "kept",  # a TrialOut of (S, N+1, .) arrays: the logs of kept trials
        "kept_u_ff",  # (S, N+1, 2) the feedforward each kept trial ran on
    ],
)


# one piece: the compiled session step; each call level is optimised again in its caller (docs/benchmarks.md)
@kernel
def session_trials(models, inputs, block, learned, out):
    """The compiled session step, for trials ``block.k_first ..`` of one session: the trial's
    random inputs (:func:`draw_inputs`), the trial (:func:`run_trial`'s loop), its metrics and
    learning step (:func:`trial_end`), one trial after the other. What ``simulate`` runs for its
    session, what :func:`run_sessions` runs for each member of a batch, on its own thread.

    Parameters
    ----------
    models : MemberModels
        A :data:`MemberModels`: the member's plant, sensors, law, summary and learning constants.
    inputs : MemberInputs
        A :data:`MemberInputs`: its :data:`Stepping`, the (12,) initial state of every trial,
        its :data:`ExerciseSignals` (``tau_dist`` the repeating disturbance only), its generator
        state (advanced in place) and its :data:`NoisePlan`.
    block : TrialBlock
        A :data:`TrialBlock`: the first trial of the block (1-based), the session's last, each
        trial's patient impedance (K, 8) when the patient changes from trial to trial, and each
        trial's ``keep_slot`` (K,) in ``out.kept`` (-1: not kept).
    learned : Learned
        The learning state (a :data:`Learned`), updated in place after each trial.
    out : MemberOut
        A :data:`MemberOut` with one row per trial of the block (K = ``out.status.shape[0]``):
        ``summary`` (K, N_SUMMARY) receives each trial's metrics, ``status`` (K, 3) each
        ``(status, i, joint)`` (rows of trials not run left as they were), ``noise`` (4, N+1, 2)
        a diverged trial's draws when it had no slot, so the caller can run it again to record
        it; ``kept`` and ``kept_u_ff`` receive a kept trial's logs and the feedforward it ran
        on at its ``keep_slot``. The logs of the other trials go to buffers of this call that
        stay in cache.

    Returns
    -------
    bool
        True while the session goes on; False after its last trial or a divergence (its
        learning state is then that of the trial that diverged).
    """
    plant0, sens, ctrl, summ, lc = models
    stepping, x0, ex, g, plan = inputs
    n = ex.q_des.shape[0]
    m = learned.theta_prev.shape[1]
    nk = out.status.shape[0]
    local = TrialOut(
        np.empty((n, N_STATE)),
        np.empty((n, 2)),
        np.empty((n, 2)),
        np.empty((n, 2)),
        np.empty((n, 2)),
        np.empty((n, 2)),
        np.full((n, 4), np.nan),
        np.empty((n, m)),
        np.empty((n, 2)),
        np.empty((n, 2)),
        np.empty((n, 2)),
        np.empty((n, 2)),
        np.empty(n),
    )
    scratch = TrialScratch(
        np.empty(N_STATE),
        np.empty(N_STATE),
        np.empty(WORK_SIZE),
        np.empty((2, m)),
        np.empty((plant0.dead_steps + 1, 4)),
        np.empty((4, N_STATE)),
        np.empty(TRIG_SIZE),
    )
    draws = TrialDraws(np.empty((n, 2)), np.empty((n, 2)), np.empty((n, 2)), np.empty((n, 2)))
    td = np.empty((n, 2))
    nxt = Learned(np.empty((n, 2)), np.empty((n, m)))
    no_mask = np.ones(
        0, dtype=np.bool_
    )  # learn at every sample (an argument: a global would be read-only, another type)
    for kk in range(nk):
        k = block.k_first + kk
        plant = plant0
        if block.per_trial_patient:
            p = block.patients[kk]
            plant = Plant(
                plant0.arm,
                plant0.limb,
                (p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7]),
                plant0.cuff,
                plant0.has_patient,
                plant0.actuator,
                plant0.pam,
                plant0.tl_gain,
                plant0.dead_steps,
                plant0.arm_dyn,
                plant0.limb_dyn,
            )
        draw_inputs(g, plan, draws)
        for i in range(n):
            for j in range(2):
                td[i, j] = ex.tau_dist[i, j] + draws.nonrep[i, j]
        logs = local
        slot = block.keep_slot[kk]
        if slot >= 0:
            # a kept trial's logs as a fresh run_trial leaves them (blank where not written)
            _blank(logs)
            copy_2d(learned.u_ff, out.kept_u_ff[slot])
        else:
            # only the rows a trial may leave unwritten blank: what its metrics read
            fill_1d(logs.yielded, 0.0)
            fill_1d(logs.qdd[0], np.nan)
            fill_1d(logs.theta[0], np.nan)
        # as a fresh run_trial: zeroed scratch
        fill_1d(scratch.work, 0.0)
        fill_2d(scratch.phi, 0.0)
        fill_2d(scratch.delay, 0.0)
        copy_1d(x0, scratch.x)
        copy_1d(x0, scratch.xt)
        st, i_stop, j_stop = _trial_loop(
            plant,
            sens,
            ctrl,
            stepping,
            ExerciseSignals(ex.q_des, ex.qd_des, ex.f_des, td, ex.tau_vol),
            TrialNoise(draws.q, draws.qd, draws.f),
            learned,
            logs,
            scratch,
        )
        out.status[kk, 0] = st
        out.status[kk, 1] = i_stop
        out.status[kk, 2] = j_stop
        if slot >= 0:
            _keep(logs, out.kept, slot)
        if st != OK and st != FORCE_STOP:
            if slot < 0:  # diverged: the caller records it, with these inputs
                copy_2d(draws.q, out.noise[0])
                copy_2d(draws.qd, out.noise[1])
                copy_2d(draws.nonrep, out.noise[2])
                copy_2d(draws.f, out.noise[3])
            return False
        learned_what = trial_end(summ, lc, ctrl, logs, (st, i_stop), learned, no_mask, out.summary[kk], nxt)
        if learned_what == LEARN_PID_ILC:
            copy_2d(nxt.u_ff, learned.u_ff)
        elif learned_what == LEARN_THETA:
            copy_2d(nxt.theta_prev, learned.theta_prev)
        if k == block.iterations:
            return False
    return True


@kernel_inline
def _blank(logs):
    """Every log as TrialLog.empty leaves it: NaN, ``yielded`` zero."""
    for a in (
        logs.x,
        logs.qdd,
        logs.tau_cmd,
        logs.tau,
        logs.force,
        logs.force_meas,
        logs.pressure_cmd,
        logs.theta,
        logs.q_meas,
        logs.qd_meas,
        logs.e_meas,
        logs.ed_meas,
    ):
        fill_2d(a, np.nan)
    fill_1d(logs.yielded, 0.0)


@kernel_inline
def _keep(logs, kept, slot):
    """A kept trial's logs (:func:`_blank` before it ran) into ``kept`` at ``slot``."""
    copy_2d(logs.x, kept.x[slot])
    copy_2d(logs.qdd, kept.qdd[slot])
    copy_2d(logs.tau_cmd, kept.tau_cmd[slot])
    copy_2d(logs.tau, kept.tau[slot])
    copy_2d(logs.force, kept.force[slot])
    copy_2d(logs.force_meas, kept.force_meas[slot])
    copy_2d(logs.pressure_cmd, kept.pressure_cmd[slot])
    copy_2d(logs.theta, kept.theta[slot])
    copy_2d(logs.q_meas, kept.q_meas[slot])
    copy_2d(logs.qd_meas, kept.qd_meas[slot])
    copy_2d(logs.e_meas, kept.e_meas[slot])
    copy_2d(logs.ed_meas, kept.ed_meas[slot])
    copy_1d(logs.yielded, kept.yielded[slot])


# run_sessions' arguments, by name: per distinct set of sections a table and each member's
# row in it (a batch's members share their arm, exercise and gains, so these are few), and per
# member its own arrays (a leading member axis)
SessionTables = namedtuple(
    "SessionTables",
    [
        "plants",
        "plant_of",
        "sensors",
        "sensors_of",
        "ctrls",
        "ctrl_of",
        "summaries",
        "summary_of",  # SummaryConstants, typed list
        "learnings",
        "learning_of",  # Learning constants, typed list
        "exercises",
        "exercise_of",  # ExerciseSignals (tau_dist the repeating disturbance), typed list
    ],
)
BatchInputs = namedtuple(
    "BatchInputs",
    [
        "dt",
        "substeps",
        "max_error",
        "x0",  # (B,) each, x0 (B, 12)
        "rngs",  # (B, N_RNG_STATE) uint64: each member's generator state
        "use",
        "scale",
        "nonrep_a",
        "nonrep_std",  # (B, .) each member's NoisePlan
    ],
)
BatchBlock = namedtuple(
    "BatchBlock",
    [
        "active",  # (B,) bool, cleared as members end
        "k_first",
        "iterations",
        "patients",  # (B, K or 1, 8)
        "per_trial_patient",  # (B,) bool
        "keep_slot",  # (B, K) int
    ],
)
BatchOut = namedtuple("BatchOut", ["summary", "status", "noise", "kept", "kept_u_ff"])  # MemberOut's, per member


@njit(cache=True, parallel=True)
def run_sessions(tables, inputs, block, learned, out):
    """:func:`session_trials` for many sessions at once, each whole on one thread
    (``numba.prange``): the members ``b`` with ``block.active[b]``, each cleared when its
    session ends. What members share is stored once, in tables with each member's row
    (``plants[plant_of[b]]``, ...); what is each member's own has a leading member axis
    (``learned.u_ff[b]``, ``out.summary[b]``, ...; ``out.kept`` is indexed by the slots in
    ``block.keep_slot[b]``).

    Parameters
    ----------
    tables : SessionTables
        A :data:`SessionTables`: the distinct plants, sensors, laws, summary and learning
        constants and exercises, each with each member's row in it.
    inputs : BatchInputs
        A :data:`BatchInputs`: the control period (s), and per member (leading axis B) its RK4
        steps per period, divergence bound (rad), (12,) initial state, (N_RNG_STATE,) uint64
        generator state (advanced in place) and its :data:`NoisePlan`'s fields.
    block : BatchBlock
        A :data:`BatchBlock`: ``active`` (B,) bool, cleared as members end; the block's first
        trial and the session's last; per member its patients (B, K or 1, 8),
        ``per_trial_patient`` (B,) and ``keep_slot`` (B, K).
    learned : Learned
        The members' learning state, ``u_ff`` (B, N+1, 2) and ``theta_prev`` (B, N+1, m),
        updated in place.
    out : BatchOut
        A :data:`BatchOut`: :data:`MemberOut`'s fields, ``summary``, ``status`` and ``noise`` per
        member (leading axis B), ``kept`` and ``kept_u_ff`` shared, indexed by the slots.
    """
    # parfor passes plain arrays and typed lists into its loop body, not tuples holding arrays:
    # unpacked here, the member's named things rebuilt inside
    (
        plants,
        plant_of,
        sensors,
        sensors_of,
        ctrls,
        ctrl_of,
        summaries,
        summary_of,
        learnings,
        learning_of,
        exercises,
        exercise_of,
    ) = tables
    dt, substeps, max_error, x0, rngs, use, scale, nonrep_a, nonrep_std = inputs
    active, k_first, iterations, patients, per_trial_patient, keep_slot = block
    u_ff, theta_prev = learned
    summary, status, noise, kept_u_ff = out.summary, out.status, out.noise, out.kept_u_ff
    (
        kx,
        kqdd,
        ktau_cmd,
        ktau,
        kforce,
        kforce_meas,
        kpressure_cmd,
        ktheta,
        kq_meas,
        kqd_meas,
        ke_meas,
        ked_meas,
        kyielded,
    ) = out.kept
    for ub in prange(active.shape[0]):
        b = np.int64(ub)  # prange counts unsigned; typed lists index signed
        if not active[b]:
            continue
        models = MemberModels(
            plants[plant_of[b]],
            sensors[sensors_of[b]],
            ctrls[ctrl_of[b]],
            summaries[summary_of[b]],
            learnings[learning_of[b]],
        )
        member = MemberInputs(
            Stepping(dt, substeps[b], max_error[b]),
            x0[b],
            exercises[exercise_of[b]],
            rngs[b],
            NoisePlan(use[b], scale[b], nonrep_a[b], nonrep_std[b]),
        )
        mb = TrialBlock(k_first, iterations, patients[b], per_trial_patient[b], keep_slot[b])
        kept = TrialOut(
            kx,
            kqdd,
            ktau_cmd,
            ktau,
            kforce,
            kforce_meas,
            kpressure_cmd,
            ktheta,
            kq_meas,
            kqd_meas,
            ke_meas,
            ked_meas,
            kyielded,
        )
        active[b] = session_trials(
            models,
            member,
            mb,
            Learned(u_ff[b], theta_prev[b]),
            MemberOut(summary[b], status[b], noise[b], kept, kept_u_ff),
        )
