"""The plant as every path steps it: the simulation's trials, batches, the real-time loop's
simulated device and the rig server. The arm, the patient's limb through the cuff and the
muscles' pressures: their derivative, one fixed RK4 step, the sensors, the valves' dead time.

The plant state is ``x = [q (2), q' (2), q_h (2), q_h' (2), P (4)]``: the arm, the patient's
limb (when there is one) and the four muscle-group pressures (with muscles). Its parameters are
a :data:`Plant` (frozen tuples: the model); what changes as it runs (the state, RK4's stages,
the carried sines and cosines) is passed in and out (the data).
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np

from ..models.actuator import A_TLAG, PAM, pam_torque
from ..models.arm import L1, L2, chain_kinematics_trig, chain_trig, chain_trig_rotated, forward_dynamics_trig
from ..models.contact import C_BS, C_KS, cuff_force
from ..models.patient import patient_torque
from ..numerics.jit import leaf, leaf_inline

N_STATE = 12

Plant = namedtuple(
    "Plant",
    [
        "arm",  # (9,) arm parameters
        "limb",  # (9,) patient limb inertial parameters (same layout)
        "patient",  # (8,) patient impedance (models.patient), this trial's
        "cuff",  # (4,) cuff stiffness N/m, damping N s/m; upper-arm strap N m/rad, N m s/rad
        "has_patient",  # bool
        "actuator",  # int, IDEAL or PAM
        "pam",  # (12,) actuator parameters (models.actuator)
        "tl_gain",  # float, Tondu-Lopez gain (N/bar)
        "dead_steps",  # int, valve dead time in control periods
        "arm_dyn",  # (5,) models.arm.dynamic_constants of the arm
        "limb_dyn",  # (5,) and of the limb
    ],
)

Sensors = namedtuple(
    "Sensors",
    [
        "quantum_q",  # rad, 0 = none
        "quantum_qd",  # rad/s
        "force_offset",  # (2,) N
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
    carried in ``trig`` or from libm.

    Parameters
    ----------
    plant : Plant
        The plant's parameters (:data:`Plant`).
    x : numpy.ndarray
        (N_STATE,) plant state ``[q, q', q_h, q_h', P]`` (rad, rad/s, rad, rad/s, bar).
    trig : numpy.ndarray
        (TRIG_SIZE,) the carried sines and cosines and the angles they are of; recomputed from
        libm (and stored) where they are not of ``x``'s angles.

    Returns
    -------
    tuple of tuple of float
        ``(ta, th)``: :func:`~rehab_ilc.models.arm.chain_trig` of the arm's angles and of the
        limb's (the arm's again without a patient).
    """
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
    """A ``trig`` array that matches no state: the first use computes it from libm.

    Returns
    -------
    numpy.ndarray
        (TRIG_SIZE,) array of NaN.
    """
    return np.full(TRIG_SIZE, np.nan)


@leaf
def _chain_point(p, t, v0, v1):
    """End point of a 2-link chain and its velocity, with the Jacobian: (x, y, vx, vy, j00, j01,
    j10, j11); ``t`` the chain's :func:`~rehab_ilc.models.arm.chain_trig`."""
    x, y, j00, j01, j10, j11 = chain_kinematics_trig(p[L1], p[L2], t[0], t[1], t[4], t[5])
    return x, y, j00 * v0 + j01 * v1, j10 * v0 + j11 * v1, j00, j01, j10, j11


@leaf
def plant_derivative(plant, x, u, ext, k, s, force, trig):
    """dx/dt of the plant into row ``s`` of ``k``, for the held input ``u`` and the external
    torques ``ext``.

    Writes the cuff force on the robot into ``force``. Scalars and whole arrays with an index
    on purpose: creating array views in this hot path costs more than the physics. Not inlined
    into its callers: the trial loop calls it once a trial (RK4 has its own stages), and
    inlining the whole derivative a second time there cost a cold start about a second.

    Parameters
    ----------
    plant : Plant
        The plant's parameters (:data:`Plant`).
    x : numpy.ndarray
        (N_STATE,) plant state ``[q, q', q_h, q_h', P]`` (rad, rad/s, rad, rad/s, bar).
    u : numpy.ndarray
        The held input: torque (2,) (N m) for an ideal actuator, or pressure commands (4,) (bar)
        for muscles.
    ext : tuple of float
        The external torques ``(td0, td1, vol0, vol1)`` (N m): the disturbance torque tau_d on
        the arm (2) and the patient's voluntary torque (2).
    k : numpy.ndarray
        (4, N_STATE) RK4's stage derivatives.
    s : int
        The row (stage) of ``k`` that receives dx/dt.
    force : numpy.ndarray
        (2,) output: receives the cuff force on the robot (N), zero without a patient.
    trig : numpy.ndarray
        (TRIG_SIZE,) the sines and cosines carried with the state (:func:`plant_trig`), updated
        in place.
    """
    ta, th = plant_trig(plant, x, trig)
    if not plant.has_patient and plant.actuator != PAM:
        # the arm alone with a torque actuator: the only states that move are q and q'
        td0, td1 = ext[0], ext[1]
        k[s, 0] = x[2]
        k[s, 1] = x[3]
        k[s, 2], k[s, 3] = forward_dynamics_trig(
            plant.arm_dyn, ta[0], ta[2], ta[3], ta[4], x[2], x[3], u[0] - td0, u[1] - td1
        )
        force[0] = 0.0
        force[1] = 0.0
        return
    plant_derivative_trig(plant, x, u, ext, k, s, force, ta, th)


@leaf_inline
def plant_derivative_trig(plant, x, u, ext, k, s, force, ta, th):
    """:func:`plant_derivative` with the sines and cosines of the arm's and the limb's angles
    given: RK4 rotates them from stage to stage instead of calling libm a dozen times per stage.

    Parameters
    ----------
    plant : Plant
        The plant's parameters (:data:`Plant`).
    x : numpy.ndarray
        (N_STATE,) plant state ``[q, q', q_h, q_h', P]`` (rad, rad/s, rad, rad/s, bar).
    u : numpy.ndarray
        The held input: torque (2,) (N m) for an ideal actuator, or pressure commands (4,) (bar)
        for muscles.
    ext : tuple of float
        The external torques ``(td0, td1, vol0, vol1)`` (N m): the disturbance torque tau_d on
        the arm (2) and the patient's voluntary torque (2).
    k : numpy.ndarray
        (4, N_STATE) RK4's stage derivatives.
    s : int
        The row (stage) of ``k`` that receives dx/dt.
    force : numpy.ndarray
        (2,) output: receives the cuff force on the robot (N), zero without a patient.
    ta : tuple of float
        (6,) :func:`~rehab_ilc.models.arm.chain_trig` of the arm's angles in ``x``.
    th : tuple of float
        (6,) :func:`~rehab_ilc.models.arm.chain_trig` of the limb's angles in ``x`` (not read
        without a patient).
    """
    td0, td1, vol0, vol1 = ext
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
    """The cuff force on the robot (N) in state ``x``, as a pair (zero without a patient).

    Parameters
    ----------
    plant : Plant
        The plant's parameters (:data:`Plant`).
    x : numpy.ndarray
        (N_STATE,) plant state ``[q, q', q_h, q_h', P]`` (rad, rad/s, rad, rad/s, bar).
    ta : tuple of float
        (6,) the arm's chain_trig at ``x`` (:func:`plant_trig`).
    th : tuple of float
        (6,) the limb's chain_trig at ``x`` (:func:`plant_trig`).

    Returns
    -------
    tuple of float
        The force ``F`` (N), x and y: :func:`~rehab_ilc.models.contact.cuff_force`.
    """
    if not plant.has_patient:
        return 0.0, 0.0
    pr0, pr1, vr0, vr1, _, _, _, _ = _chain_point(plant.arm, ta, x[2], x[3])
    ph0, ph1, vh0, vh1, _, _, _, _ = _chain_point(plant.limb, th, x[6], x[7])
    return cuff_force(plant.cuff, pr0, pr1, vr0, vr1, ph0, ph1, vh0, vh1)


@leaf_inline
def rk4_step(plant, x, u, ext, h, k, xt, force, trig):
    """One RK4 step of ``h`` seconds, the input ``u`` and the external torques ``ext`` held
    (:func:`plant_derivative`).

    Only the states in use are stepped: the arm's four alone for an ideal actuator without a
    patient (the others stay exactly as they are, their derivative being zero).

    Parameters
    ----------
    plant : Plant
        The plant's parameters (:data:`Plant`).
    x : numpy.ndarray
        (N_STATE,) plant state ``[q, q', q_h, q_h', P]`` (rad, rad/s, rad, rad/s, bar), advanced
        in place.
    u : numpy.ndarray
        The held input: torque (2,) (N m) for an ideal actuator, or pressure commands (4,) (bar)
        for muscles.
    ext : tuple of float
        The external torques ``(td0, td1, vol0, vol1)`` (N m): the disturbance torque tau_d on
        the arm (2) and the patient's voluntary torque (2).
    h : float
        The step (s).
    k : numpy.ndarray
        (4, N_STATE) the stages' derivatives; ``k[0]`` keeps the derivative at the start (q'' to log).
    xt : numpy.ndarray
        (N_STATE,) scratch for a stage's state.
    force : numpy.ndarray
        (2,) scratch for the stages' cuff force on the robot (N): left at the last stage's (zero
        without a patient), not written for the arm alone with a torque actuator.
    trig : numpy.ndarray
        (TRIG_SIZE,) carries the sines and cosines of the angles (:func:`plant_trig`) from step
        to step: read at the start, left at the step's end.
    """
    ta0, th0 = plant_trig(plant, x, trig)
    if not plant.has_patient and plant.actuator != PAM:
        _rk4_arm(plant.arm_dyn, x, u[0] - ext[0], u[1] - ext[1], h, k, ta0, trig)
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
        plant_derivative_trig(plant, xt, u, ext, k, s, force, ta, th)
    for c in range(N_STATE):
        x[c] += h / 6.0 * (k[0, c] + 2.0 * k[1, c] + 2.0 * k[2, c] + k[3, c])
    _carry_trig(trig, T_ARM, ta0, q0, q1, x[0], x[1])
    if plant.has_patient:
        _carry_trig(trig, T_LIMB, th0, qh0, qh1, x[4], x[5])


@leaf_inline
def _rk4_arm(d, x, t0, t1, h, k, t, trig):
    """:func:`rk4_step` for the arm alone with a torque actuator (net torque ``t0, t1`` held):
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
def quantize(x, quantum):
    """``x`` rounded to the nearest multiple of ``quantum`` (a sensor's resolution).

    Parameters
    ----------
    x : float
        The value (rad or rad/s).
    quantum : float
        The resolution, in the units of ``x``; 0 or less is none.

    Returns
    -------
    float
        ``quantum * floor(x/quantum + 0.5)``, or ``x`` itself without a quantum.
    """
    if quantum > 0.0:
        return quantum * math.floor(x / quantum + 0.5)
    return x


@leaf_inline
def sense(plant, sensors, x, trig, first, noise, force, f_filt, meas):
    """The sensors at one instant of the plant state ``x``: the true contact force into
    ``force``, its measurement ``f_m`` (offset, noise, first-order low-pass), the measured
    angles ``q_m`` and velocities ``qd_m`` (noise, then quantised). The simulated device of
    the real-time loop and the rig measure with this same function.

    Parameters
    ----------
    plant : Plant
        The plant's parameters (:data:`Plant`).
    sensors : Sensors
        The sensors' parameters (:data:`Sensors`).
    x : numpy.ndarray
        (N_STATE,) plant state ``[q, q', q_h, q_h', P]`` (rad, rad/s, rad, rad/s, bar).
    trig : numpy.ndarray
        (TRIG_SIZE,) the carried sines and cosines, :func:`plant_trig`'s.
    first : bool
        The first sample: the force's low-pass starts at the sample itself.
    noise : tuple of float
        ``(nq0, nq1, nqd0, nqd1, nf0, nf1)``: this sample's noise on the angles (rad), the
        velocities (rad/s) and the force (N).
    force : numpy.ndarray
        (2,) output: receives the true contact force (N), zero without a patient.
    f_filt : numpy.ndarray
        (2,) the force low-pass's state (N), updated in place.
    meas : tuple of numpy.ndarray
        ``(q_m, qd_m, f_m)``, (2,) each: receive the measured angles (rad), velocities (rad/s)
        and contact force (N, zero without a patient).
    """
    nq0, nq1, nqd0, nqd1, nf0, nf1 = noise
    q_m, qd_m, f_m = meas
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
    q_m[0] = quantize(x[0] + nq0, sensors.quantum_q)
    q_m[1] = quantize(x[1] + nq1, sensors.quantum_q)
    qd_m[0] = quantize(x[2] + nqd0, sensors.quantum_qd)
    qd_m[1] = quantize(x[3] + nqd1, sensors.quantum_qd)


@leaf
def raw_force_norm(sensors, force, nf0, nf1):
    """The magnitude (N) of the force sensor's unfiltered reading: the true contact force
    plus the sensor's offset and this sample's noise, before the low-pass of :func:`sense`.
    What the limit checks read: the filter slows the force the law acts on, and a check
    behind it would see a rising force late, or never.

    Parameters
    ----------
    sensors : Sensors
        The sensors' parameters (:data:`Sensors`).
    force : numpy.ndarray
        (2,) the true contact force (N).
    nf0, nf1 : float
        This sample's force noise (N), x and y.

    Returns
    -------
    float
        The norm of the raw reading (N).
    """
    r0 = force[0] + sensors.force_offset[0] + nf0
    r1 = force[1] + sensors.force_offset[1] + nf1
    return math.sqrt(r0 * r0 + r1 * r1)


@leaf
def sense_raw(plant, sensors, x, force, noise, raw):
    """The fast channel beside :func:`sense`'s measurement, into ``raw`` (6,): the angles and
    velocities with their noise but not quantised, and the force sensor's reading before its
    low-pass. What a redundant sensor gives the limit checks (the supervisor's and the rig's):
    a quantum or a filter that the law's measurement goes through cannot hide a limit from them.

    Parameters
    ----------
    plant : Plant
        The plant's parameters (:data:`Plant`).
    sensors : Sensors
        The sensors' parameters (:data:`Sensors`).
    x : numpy.ndarray
        (N_STATE,) the true plant state.
    force : numpy.ndarray
        (2,) the true contact force (N) :func:`sense` left.
    noise : tuple of float
        ``(nq0, nq1, nqd0, nqd1, nf0, nf1)``, as :func:`sense` takes it: this sample's noise on
        the angles (rad), the velocities (rad/s) and the force (N).
    raw : numpy.ndarray
        (6,) output: receives ``[q1, q2, q1', q2', F_x, F_y]`` (rad, rad/s, N; the force zero
        without a patient).
    """
    nq0, nq1, nqd0, nqd1, nf0, nf1 = noise
    raw[0] = x[0] + nq0
    raw[1] = x[1] + nq1
    raw[2] = x[2] + nqd0
    raw[3] = x[3] + nqd1
    if plant.has_patient:
        raw[4] = force[0] + sensors.force_offset[0] + nf0
        raw[5] = force[1] + sensors.force_offset[1] + nf1
    else:
        raw[4] = 0.0
        raw[5] = 0.0


@leaf_inline
def valves_apply(plant, i, p_cmd, delay, u):
    """The valves' dead time: this period's command enters the ring buffer ``delay``, and the
    one sent ``dead_steps`` periods ago comes out into ``u`` (bar).

    Parameters
    ----------
    plant : Plant
        The plant's parameters (:data:`Plant`): its ``dead_steps``.
    i : int
        The period's index (the ring buffer's position).
    p_cmd : numpy.ndarray
        (4,) this period's valve commands (bar).
    delay : numpy.ndarray
        (dead_steps + 1, 4) the ring buffer of the commands sent (bar), updated in place.
    u : numpy.ndarray
        (4,) output: receives the commands that reach the valves this period (bar).
    """
    ring = plant.dead_steps + 1
    for c in range(4):
        delay[i % ring, c] = p_cmd[c]
    for c in range(4):
        u[c] = delay[(i + 1) % ring, c] if plant.dead_steps > 0 else p_cmd[c]
