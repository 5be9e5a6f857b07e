"""The controller's period as every path runs it (the simulation kernel, batches, the real-time
loop): the law, then for muscles the valve commands; and the layout of the small scratch
vectors the trial loop and the real-time loop keep in one work array."""

from __future__ import annotations

from ..control.laws import N_CONTROLLER_STATE, control_step
from ..models.actuator import PAM, lead_compensate, pam_command_into
from ..numerics.jit import leaf_inline

# layout of the trial loop's small scratch vectors in one array
(W_QM, W_QDM, W_FM, W_FFILT, W_E, W_ED, W_TAU, W_CSTATE, W_U, W_PDES, W_PCMD, W_LEAD, W_FORCE) = (
    0,
    2,
    4,
    6,
    8,
    10,
    12,
    14,
    14 + N_CONTROLLER_STATE,
    18 + N_CONTROLLER_STATE,
    22 + N_CONTROLLER_STATE,
    26 + N_CONTROLLER_STATE,
    30 + N_CONTROLLER_STATE,
)
WORK_SIZE = 32 + N_CONTROLLER_STATE


@leaf_inline
def controller_cycle(ctrl, plant, dt, i, ref, meas, cstate, learned, out, valves):
    """One period of the controller: the law (:func:`~rehab_ilc.control.laws.control_step`,
    whose arguments these are) from the measurements, then, for muscles, the valve commands
    ``p_cmd`` (bar) that should produce its torque (the inverse of eq. 3 into ``p_des``, then
    the lead compensation of the valves' lag, state ``lead_state``). What the simulation
    kernel and the real-time loop both run, once per period.

    Parameters
    ----------
    ctrl : ControllerParams
        The compiled law's parameters (:func:`~rehab_ilc.simulation.build.controller_params`).
    plant : Plant
        The plant's parameters (:data:`~rehab_ilc.core.plant.Plant`): its actuator kind, and
        with muscles their parameters ``pam`` and ``tl_gain``.
    dt : float
        The control period (s).
    i : int
        The sample index in the trial (0 at its start, which also restarts the lead compensation).
    ref : Reference
        The desired angles (rad), velocities (rad/s) and contact force (N), (N+1, 2) each, read at row ``i``.
    meas : Measured
        This sample's measured angles ``q`` (rad), velocities ``qd`` (rad/s) and contact force
        ``f`` (N), (2,) each.
    cstate : numpy.ndarray
        (N_CONTROLLER_STATE,) the controller's own state, updated in place.
    learned : Learned
        The learned feedforward ``u_ff`` (N m) and theta_{k-1} of the previous trial.
    out : LawOut
        Receives theta_k(t_i), the tracking errors the law used and the torque ``tau`` (2,) (N m).
    valves : tuple of numpy.ndarray
        ``(p_des, lead_state, p_cmd)``, (4,) each (bar): receives the desired pressures, keeps
        the lead-lag's state, receives the valve commands. Read and written only for muscles.
    """
    control_step(ctrl, dt, i, ref, meas, cstate, learned, out)
    if plant.actuator == PAM:
        p_des, lead_state, p_cmd = valves
        pam_command_into(plant.pam, plant.tl_gain, out.tau, meas.q, p_des)
        lead_compensate(plant.pam, p_des, lead_state, i == 0, p_cmd)
