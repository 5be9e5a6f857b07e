"""The compiled laws, checked one sample at a time against their equations."""

import numpy as np
import pytest

from rehab_ilc.control.laws import (
    AILC,
    COMBINED,
    KIND_CODES,
    N_CONTROLLER_STATE,
    PD,
    PID,
    PID_ILC,
    REG_PAPER,
    S_EC,
    S_EDC,
    S_INTEG,
    S_YIELD,
    SWITCH_SAT,
    SWITCH_SIGN,
    ControllerParams,
    LawOut,
    Learned,
    Measured,
    Reference,
    control_step,
    phi_into,
    switching_value,
)

LENGTHS = np.array([0.5, 0.4])


def params(
    kind,
    switching=SWITCH_SIGN,
    forgetting=0.0,
    project=False,
    bound=100.0,
    gamma=15.0,
    f_yield=np.inf,
    force_feedforward=True,
):
    m = 5
    return ControllerParams(
        kind,
        (8.0, 9.0),
        (2.0, 3.0),
        (4.0, 5.0),
        tuple((gamma * np.eye(m)).ravel()),
        True,
        switching,
        0.1,
        forgetting,
        project,
        tuple(-bound * np.ones(m)),
        tuple(bound * np.ones(m)),
        REG_PAPER,
        (0.5, 0.4),
        (20.0, 10.0),
        (100.0, 50.0),
        tuple(LENGTHS),
        force_feedforward,
        f_yield,
        2 * f_yield,
        0.1,
        True,
        False,
        tuple(KIND_CODES.values()),
    )


def step(
    ctrl,
    e,
    ed,
    q,
    qd,
    integ=np.zeros(2),
    u=np.zeros(2),
    theta_prev=np.zeros(5),
    f_m=np.zeros(2),
    f_d=np.zeros(2),
    state=None,
    dt=1.0,
):
    """One control_step with measurements q, qd and a desired state q + e, qd + ed."""
    q, qd, e, ed = (np.asarray(v, float) for v in (q, qd, e, ed))
    if state is None:
        state = np.zeros(N_CONTROLLER_STATE)
        state[S_INTEG : S_INTEG + 2] = np.asarray(integ, float) - e * dt  # the step adds e dt
    theta = np.zeros((1, 5))
    tau = np.zeros(2)
    e_used, ed_used = np.zeros(2), np.zeros(2)
    row = lambda v: np.asarray(v, float).reshape(1, -1)
    control_step(
        ctrl,
        dt,
        0,
        Reference(row(q + e), row(qd + ed), row(f_d)),
        Measured(q, qd, np.asarray(f_m, float)),
        state,
        Learned(row(u), row(theta_prev)),
        LawOut(theta, np.zeros((2, 5)), e_used, ed_used, tau),
    )
    return tau, theta[0]


def test_sign_convention():
    assert switching_value(SWITCH_SIGN, 0.0, 0.1) == 0.0
    assert switching_value(SWITCH_SIGN, -3.0, 0.1) == -1.0
    assert switching_value(SWITCH_SAT, 0.05, 0.1) == pytest.approx(0.5)
    assert switching_value(SWITCH_SAT, -7.0, 0.1) == -1.0


def test_pd_pid_pid_ilc():
    e, ed = [0.1, -0.2], [0.3, 0.4]
    tau, _ = step(params(PD), e, ed, [0, 0], [0, 0])
    np.testing.assert_allclose(tau, [8 * 0.1 + 4 * 0.3, -9 * 0.2 + 5 * 0.4])
    tau_i, _ = step(params(PID), e, ed, [0, 0], [0, 0], integ=[1.0, 2.0])
    np.testing.assert_allclose(tau_i - tau, [2.0, 6.0])
    tau_u, _ = step(params(PID_ILC), e, ed, [0, 0], [0, 0], u=[0.7, -0.3])
    np.testing.assert_allclose(tau_u - tau, [0.7, -0.3])


def test_ailc_is_eq5():
    q, qd, e, ed = np.array([0.3, 0.8]), np.array([1.5, -0.4]), np.array([0.01, 0.02]), np.array([0.2, -0.1])
    theta_prev = np.array([1.0, -2.0, 0.5, 0.3, 0.7])
    tau, theta = step(params(AILC), e, ed, q, qd, theta_prev=theta_prev)
    phi = np.array(
        [[np.cos(q[0]), np.cos(q.sum()), qd[0], 0, np.sign(ed[0])], [0, np.cos(q.sum()), 0, qd[1], np.sign(ed[1])]]
    )
    np.testing.assert_allclose(theta, theta_prev + 15 * phi.T @ ed, rtol=1e-14)
    np.testing.assert_allclose(tau, np.diag([8, 9]) @ e + np.diag([4, 5]) @ ed + phi @ theta, rtol=1e-14)


def test_ailc_forgetting_and_projection():
    q, qd, ed = np.zeros(2), np.zeros(2), np.array([0.5, 0.5])
    theta_prev = np.array([10.0, 0, 0, 0, 0])
    _, th = step(params(AILC, forgetting=0.1, gamma=1e-12), [0, 0], ed, q, qd, theta_prev=theta_prev)
    assert th[0] == pytest.approx(9.0)
    _, th = step(params(AILC, project=True, bound=2.0), [0, 0], ed, q, qd, theta_prev=theta_prev)
    assert np.all(np.abs(th) <= 2.0) and th[0] == 2.0


def test_projection_clamps_theta_from_below_as_from_above():
    """P[.] is the box [theta_min, theta_max] entry by entry, both sides: an update that drives
    an entry under its lower bound leaves it at that bound exactly, one already under it is
    brought back to it, one inside is left alone. Asymmetric bounds, so that each entry is
    seen to take its own. The in-trial update of eq. 5 and the between-trial one share it."""
    from rehab_ilc.control.laws import theta_update_between_trials

    lo, hi = (-1.0, -2.0, -3.0, -4.0, -5.0), (5.0, 4.0, 3.0, 2.0, 1.0)
    ctrl = params(AILC, project=True)._replace(theta_min=lo, theta_max=hi)
    # at q = q' = 0, phi = [[1, 1, 0, 0, sgn e1'], [0, 1, 0, 0, sgn e2']]; Gamma = 15
    ed = np.array([-0.5, -0.5])
    theta_prev = np.array([-0.9, 0.0, -7.0, -3.5, 0.0])
    unprojected = theta_prev + 15 * np.array([-0.5, -1.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(unprojected, [-8.4, -15.0, -7.0, -3.5, 15.0])
    want = [-1.0, -2.0, -3.0, -3.5, 1.0]  # driven under, driven under, was under, inside, over
    _, th = step(ctrl, [0, 0], ed, [0, 0], [0, 0], theta_prev=theta_prev)
    np.testing.assert_array_equal(th, want)
    n = 3
    out = np.full((n, 5), np.nan)
    theta_update_between_trials(
        ctrl, np.zeros((n, 2)), np.zeros((n, 2)), np.tile(ed, (n, 1)), np.tile(theta_prev, (n, 1)), 0, out
    )
    np.testing.assert_array_equal(out, np.tile(want, (n, 1)))
    # without projection the same update goes through the box
    _, th = step(params(AILC, project=False), [0, 0], ed, [0, 0], [0, 0], theta_prev=theta_prev)
    np.testing.assert_allclose(th, unprojected, rtol=1e-15)


def test_phi_shape_and_regressor():
    out = np.zeros((2, 5))
    phi_into(REG_PAPER, SWITCH_SAT, 0.1, 0.0, 0.0, 2.0, 3.0, 0.05, -1.0, out)
    np.testing.assert_allclose(out, [[1, 1, 2, 0, 0.5], [0, 1, 0, 3, -1]])


def jacobian(q):
    l1, l2 = LENGTHS
    s1, c1, s12, c12 = np.sin(q[0]), np.cos(q[0]), np.sin(q.sum()), np.cos(q.sum())
    return np.array([[-l1 * s1 - l2 * s12, -l2 * s12], [l1 * c1 + l2 * c12, l2 * c12]])


def test_combined_outer_loop_is_eq4_and_cancels_the_measured_force():
    """One period: e_c'' = M_d^-1 (J^T (F_d - F_m) - C_d e_c' - S_d e_c); the inner law tracks q_d - e_c."""
    q, qd = np.array([0.3, 0.7]), np.array([0.5, -0.2])
    f_m, f_d = np.array([3.0, -2.0]), np.array([1.0, 0.5])
    state = np.zeros(N_CONTROLLER_STATE)
    state[S_EC : S_EC + 2] = [0.01, -0.02]
    state[S_EDC : S_EDC + 2] = [0.1, 0.05]
    ec0, edc0 = state[S_EC : S_EC + 2].copy(), state[S_EDC : S_EDC + 2].copy()
    dt = 1e-3
    ctrl = params(COMBINED, gamma=1e-300)
    tau, _ = step(ctrl, [0, 0], [0, 0], q, qd, f_m=f_m, f_d=f_d, state=state, dt=dt)
    J = jacobian(q)
    edd = (J.T @ (f_d - f_m) - np.array([20.0, 10.0]) * edc0 - np.array([100.0, 50.0]) * ec0) / np.array([0.5, 0.4])
    np.testing.assert_allclose(state[S_EDC : S_EDC + 2], edc0 + dt * edd, rtol=1e-12)
    np.testing.assert_allclose(state[S_EC : S_EC + 2], ec0 + dt * state[S_EDC : S_EDC + 2], rtol=1e-12)
    # desired = measured here, so the inner errors are -e_c and -e_c'
    e_in, ed_in = -state[S_EC : S_EC + 2], -state[S_EDC : S_EDC + 2]
    phi = np.array(
        [
            [np.cos(q[0]), np.cos(q.sum()), qd[0], 0, np.sign(ed_in[0])],
            [0, np.cos(q.sum()), 0, qd[1], np.sign(ed_in[1])],
        ]
    )
    expected = np.diag([8, 9]) @ e_in + np.diag([4, 5]) @ ed_in - J.T @ f_m + phi @ np.zeros(5)
    np.testing.assert_allclose(tau, expected, rtol=1e-9, atol=1e-12)


def test_admittance_yields_in_the_direction_of_the_force():
    """Steady state of eq. 4 with F_d = 0: S_d e = -J^T F, so q = q_d + S_d^-1 J^T F moves with the push."""
    q = np.array([0.2, 0.9])
    ctrl = params(COMBINED, gamma=1e-300)
    state = np.zeros(N_CONTROLLER_STATE)
    f = np.array([5.0, 0.0])
    for _ in range(20000):
        step(ctrl, [0, 0], [0, 0], q, np.zeros(2), f_m=f, state=state, dt=1e-3)
    ec = state[S_EC : S_EC + 2]
    np.testing.assert_allclose(ec, -(jacobian(q).T @ f) / np.array([100.0, 50.0]), rtol=1e-6)


def test_yield_scales_the_push_continuously():
    """Below f_yield nothing changes; from f_yield to f_max the push falls linearly to yield_scale."""
    ctrl = params(PD, f_yield=10.0)  # f_max = 20, yield_scale = 0.1
    tau_free, _ = step(params(PD), [0.1, 0.1], [0, 0], [0, 0], [0, 0])
    for fx, s_expected in ((9.0, 1.0), (15.0, 1 - 0.9 * 0.5), (20.0, 0.1), (35.0, 0.1)):
        state = np.zeros(N_CONTROLLER_STATE)
        tau, _ = step(ctrl, [0.1, 0.1], [0, 0], [0, 0], [0, 0], f_m=[fx, 0.0], state=state)
        np.testing.assert_allclose(tau, s_expected * tau_free, rtol=1e-12)
        assert state[S_YIELD] == pytest.approx(1 - s_expected)
