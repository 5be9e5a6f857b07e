"""Compiled entry points of the real-time loop: one call per control period on each side,
each running the same leaf functions as the simulation kernel (:mod:`rehab_ilc.core`),
so a law or a sensor model exists once."""

from __future__ import annotations

from ..control.laws import N_CONTROLLER_STATE, LawOut, Learned, Measured, Reference
from ..core.cycle import W_CSTATE, W_E, W_ED, W_FM, W_LEAD, W_PCMD, W_PDES, W_QDM, W_QM, W_TAU, controller_cycle
from ..core.plant import rk4_step, sense, sense_raw, valves_apply
from ..models.actuator import PAM, lead_compensate, pam_command_into
from ..models.arm import L1, L2, chain_kinematics, inverse_dynamics_series
from ..numerics.jit import kernel


def loop_context(ctrl, plant, dt, ref, phi, work, hold_gains, integ, lead):
    """What the loop's compiled calls share for a whole session, boxed once: a typed list of one
    tuple. Why: numba unboxes a tuple argument field by field on every call, and the law's and
    the plant's parameters are some 120 of them (about 6 us a call, more than the law itself);
    a typed list crosses as one pointer. The arrays are shared, not copied: the loop fills
    ``work`` (measurements in, commands out) and resets ``phi``, ``integ``, ``lead`` in place.

    Parameters
    ----------
    ctrl : ControllerParams
        The law's parameters (:func:`~rehab_ilc.simulation.build.controller_params`).
    plant : Plant
        The plant's parameters (:func:`~rehab_ilc.simulation.build.plant_params`): the arm, the
        actuator (and, for muscles, the valves), the patient.
    dt : float
        The control period (s).
    ref : tuple of numpy.ndarray
        ``(q_des, qd_des, f_des)``, (N+1, 2) each: the trial's desired angles (rad), velocities
        (rad/s) and contact force (N).
    phi : numpy.ndarray
        (2, m) the law's regressor scratch.
    work : numpy.ndarray
        (WORK_SIZE,) the work array (layout ``rehab_ilc.core.cycle.W_*``): measurements in,
        the law's state, errors and commands out.
    hold_gains : tuple of numpy.ndarray
        ``(kp, kd, ki)`` of the hold law, (2,) each: N m/rad, N m s/rad, N m/(rad s).
    integ : numpy.ndarray
        (2,) the hold law's integral of the error (rad s).
    lead : numpy.ndarray
        (4,) the state of the hold law's lead compensation of the valves (muscles).

    Returns
    -------
    numba.typed.List
        One tuple ``(ctrl, plant, dt, q_des, qd_des, f_des, phi, work, kp, kd, ki, integ, lead)``:
        the ``ctx`` of :func:`controller_period` and :func:`hold_period`.
    """
    from ..numerics.lists import typed_list

    q_des, qd_des, f_des = ref
    kp, kd, ki = hold_gains
    return typed_list([(ctrl, plant, float(dt), q_des, qd_des, f_des, phi, work, kp, kd, ki, integ, lead)])


@kernel
def controller_period(ctx, i, u_ff, theta_prev, theta):
    """The controller's period ``i``: measurements in ``work`` (W_QM, W_QDM, W_FM slots), the law
    and the valve commands out (W_TAU torque, W_PCMD pressures), the law's state in W_CSTATE.

    Parameters
    ----------
    ctx : numba.typed.List
        The session's context, from :func:`loop_context` (holds ``work``).
    i : int
        The trial's sample (row of the reference and of the learned arrays).
    u_ff : numpy.ndarray
        (N+1, 2) the PID-ILC feedforward of this trial (N m).
    theta_prev : numpy.ndarray
        (N+1, m) theta_{k-1}, the previous trial's parameter estimate (AILC).
    theta : numpy.ndarray
        (N+1, m) this trial's log of theta_k: row ``i`` is written.
    """
    ctrl, plant, dt, q_des, qd_des, f_des, phi, work, _, _, _, _, _ = ctx[0]
    controller_cycle(
        ctrl,
        plant,
        dt,
        i,
        Reference(q_des, qd_des, f_des),
        Measured(work[W_QM : W_QM + 2], work[W_QDM : W_QDM + 2], work[W_FM : W_FM + 2]),
        work[W_CSTATE : W_CSTATE + N_CONTROLLER_STATE],
        Learned(u_ff, theta_prev),
        LawOut(theta, phi, work[W_E : W_E + 2], work[W_ED : W_ED + 2], work[W_TAU : W_TAU + 2]),
        (work[W_PDES : W_PDES + 4], work[W_LEAD : W_LEAD + 4], work[W_PCMD : W_PCMD + 4]),
    )


@kernel
def plant_sense(plant, sensors, x, trig, first, noise, force, f_filt, meas):
    """The device's sensors at state ``x``: the measurement the law acts on, then the fast
    channel beside it the limit checks read, in one array.

    Parameters
    ----------
    plant : Plant
        The plant's parameters.
    sensors : Sensors
        The sensor model: quanta, force offset, the force low-pass.
    x : numpy.ndarray
        (12,) the plant's true state.
    trig : numpy.ndarray
        (16,) the sines and cosines carried with the state (core.plant.plant_trig), updated in place.
    first : bool
        Start the force low-pass at this sample itself.
    noise : tuple of float
        ``(nq0, nq1, nqd0, nqd1, nf0, nf1)`` this sample's noise (rad, rad/s, N), as
        :func:`~rehab_ilc.core.plant.sense` takes it.
    force : numpy.ndarray
        (2,) out: the true contact force (N; zero without a patient).
    f_filt : numpy.ndarray
        (2,) the force low-pass's state (N), updated in place.
    meas : numpy.ndarray
        (12,) out: (q_m (2), qd_m (2), f_m (2)), the measurement, then the fast channel (angles
        and velocities not quantised, the force before its low-pass: core.plant.sense_raw).
    """
    sense(plant, sensors, x, trig, first, noise, force, f_filt, (meas[0:2], meas[2:4], meas[4:6]))
    sense_raw(plant, sensors, x, force, noise, meas[6:12])


@kernel
def plant_period(plant, dt, substeps, state, u, ext, force, qdd):
    """One control period of the plant with the input ``u`` and the external torques ``ext``
    held (core.plant.plant_derivative): ``substeps`` RK4 steps of ``state``.

    Parameters
    ----------
    plant : Plant
        The plant's parameters.
    dt : float
        The control period (s).
    substeps : int
        RK4 steps per period.
    state : tuple of numpy.ndarray
        ``(x, xt, k, trig)``: the state (12,), advanced in place; RK4's copy (12,) and stages
        (4, 12); the carried sines and cosines (16,).
    u : numpy.ndarray
        (4,) the input: torques (N m, the first two), or valve pressures after their dead time (bar).
    ext : tuple of float
        The disturbance torque on the arm (2), then the patient's voluntary torque (2), N m.
    force : numpy.ndarray
        (2,) out: the cuff force on the robot (N).
    qdd : numpy.ndarray
        (2,) out: the true q'' at the start of the period (rad/s^2).
    """
    x, xt, k, trig = state
    h = dt / substeps
    for sub in range(substeps):
        rk4_step(plant, x, u, ext, h, k, xt, force, trig)
        if sub == 0:
            qdd[0] = k[0, 2]
            qdd[1] = k[0, 3]


@kernel
def valves_period(plant, i, p_cmd, delay, u):
    """The valves' dead time over one period.

    Parameters
    ----------
    plant : Plant
        The plant's parameters (``dead_steps``, the dead time in periods).
    i : int
        The period's index: its slot in the ring ``delay``.
    p_cmd : numpy.ndarray
        (4,) this period's valve commands (bar).
    delay : numpy.ndarray
        (dead_steps + 1, 4) the ring buffer of the commands sent, updated in place.
    u : numpy.ndarray
        (4,) out: the pressures that act now (bar), the command sent ``dead_steps`` periods ago.
    """
    valves_apply(plant, i, p_cmd, delay, u)


@kernel
def hold_period(ctx, ref, ff_ref, first, force_comp):
    """The hold law of the rest, the homing and the run-up into a trial (and of a protective
    stop "hold"): the arm's inverse dynamics along the reference ``ff_ref``, plus PID on the
    measured error, ``tau = M q*'' + C q*' + G(q*) + K_P e + K_D e' + K_I int e``,
    ``e = q* - q_m``; ``integ`` (2,) the integral, advanced here. For muscles, valve commands by
    the inverse of eq. 3 (into W_PDES) through the same lead compensation of the valves' lag as
    the trial's law (state ``lead`` (4,)): without it the lag and the dead time leave a hold no
    stable gains worth having (``check_realtime_config`` checks the hold gains as the session
    check does the law's). The model feedforward keeps the run-up's tracking error small and
    the integral removes what the model does not know, so every trial starts from the same state.

    Parameters
    ----------
    ctx : numba.typed.List
        The session's context, from :func:`loop_context` (gains, ``integ``, ``lead``, ``work``):
        the measurement is read from ``work`` and the torque written to its W_TAU slots (for
        muscles the valve commands to W_PDES and W_PCMD).
    ref : numpy.ndarray
        (3, 2) the reference (q*, q*', q*''): rad, rad/s, rad/s^2.
    ff_ref : numpy.ndarray
        (3, 2) the reference the feedforward is taken from
        (:func:`~rehab_ilc.realtime.loop.hold_preview` ahead of ``ref`` for muscles, ``ref``
        itself otherwise).
    first : bool
        The hold starts here: the lead compensation starts at the desired pressures.
    force_comp : bool
        With a patient, subtract ``J^T F_m``, the measured cuff load at the joints, so that the
        patient's weight, stiffness and resistance do not drag the run-up off the trial's
        initial state (without it the impedance preset's trials started 0.022 rad and 0.08 rad/s
        off, and varying, which the learning cannot remove).
    """
    _, plant, dt, _, _, _, _, work, kp, kd, ki, integ, lead = ctx[0]
    q_m = work[W_QM : W_QM + 2]
    qd_m = work[W_QDM : W_QDM + 2]
    tau = work[W_TAU : W_TAU + 2]
    inverse_dynamics_series(plant.arm, ff_ref[0:1], ff_ref[1:2], ff_ref[2:3], work[W_TAU : W_TAU + 2].reshape((1, 2)))
    # the integral learns only while the reference stands still: what it is for is the static
    # load the model does not know, and the errors of a run-down from a trial's violent end
    # would otherwise wind it up into the run-up
    still = ref[1, 0] == 0.0 and ref[1, 1] == 0.0
    for j in range(2):
        e = ref[0, j] - q_m[j]
        if still:
            integ[j] += e * dt
        tau[j] += kp[j] * e + kd[j] * (ref[1, j] - qd_m[j]) + ki[j] * integ[j]
    if plant.has_patient and force_comp:
        # the measured cuff load cancelled: tau -= J^T F_m (F_m the force on the robot)
        _, _, j00, j01, j10, j11 = chain_kinematics(plant.arm[L1], plant.arm[L2], q_m[0], q_m[1])
        f0, f1 = work[W_FM], work[W_FM + 1]
        tau[0] -= j00 * f0 + j10 * f1
        tau[1] -= j01 * f0 + j11 * f1
    if plant.actuator == PAM:
        pam_command_into(plant.pam, plant.tl_gain, tau, q_m, work[W_PDES : W_PDES + 4])
        lead_compensate(plant.pam, work[W_PDES : W_PDES + 4], lead, first, work[W_PCMD : W_PCMD + 4])
