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
    the lead compensation of the valves' lag, state ``lead_state``); ``valves`` = ``(p_des,
    lead_state, p_cmd)``, (4,) each. What the simulation kernel and the real-time loop both
    run, once per period."""
    control_step(ctrl, dt, i, ref, meas, cstate, learned, out)
    if plant.actuator == PAM:
        p_des, lead_state, p_cmd = valves
        pam_command_into(plant.pam, plant.tl_gain, out.tau, meas.q, p_des)
        lead_compensate(plant.pam, p_des, lead_state, i == 0, p_cmd)
