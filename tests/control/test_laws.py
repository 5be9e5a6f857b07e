"""The compiled laws, checked one sample at a time against their equations."""

import numpy as np
import pytest

from rehab_ilc.control.laws import (
    AILC, PD, PID, PID_ILC, REG_PAPER, SWITCH_SAT, SWITCH_SIGN, ControllerParams, control_step, phi_into, switching_value,
)


def params(kind, switching=SWITCH_SIGN, forgetting=0.0, project=False, bound=100.0, gamma=15.0):
    m = 5
    return ControllerParams(kind, np.array([8.0, 9.0]), np.array([2.0, 3.0]), np.array([4.0, 5.0]), gamma * np.eye(m),
                            switching, 0.1, forgetting, project, -bound * np.ones(m), bound * np.ones(m), REG_PAPER)


def step(ctrl, e, ed, q, qd, integ=np.zeros(2), u=np.zeros(2), theta_prev=np.zeros(5)):
    theta = np.zeros(5)
    tau = np.zeros(2)
    control_step(ctrl, np.asarray(e, float), np.asarray(ed, float), np.asarray(q, float), np.asarray(qd, float),
                 np.asarray(integ, float), np.asarray(u, float), np.asarray(theta_prev, float), theta, np.zeros((2, 5)), tau)
    return tau, theta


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
    phi = np.array([[np.cos(q[0]), np.cos(q.sum()), qd[0], 0, np.sign(ed[0])],
                    [0, np.cos(q.sum()), 0, qd[1], np.sign(ed[1])]])
    np.testing.assert_allclose(theta, theta_prev + 15 * phi.T @ ed, rtol=1e-14)
    np.testing.assert_allclose(tau, np.diag([8, 9]) @ e + np.diag([4, 5]) @ ed + phi @ theta, rtol=1e-14)


def test_ailc_forgetting_and_projection():
    q, qd, ed = np.zeros(2), np.zeros(2), np.array([0.5, 0.5])
    theta_prev = np.array([10.0, 0, 0, 0, 0])
    _, th = step(params(AILC, forgetting=0.1, gamma=1e-12), [0, 0], ed, q, qd, theta_prev=theta_prev)
    assert th[0] == pytest.approx(9.0)
    _, th = step(params(AILC, project=True, bound=2.0), [0, 0], ed, q, qd, theta_prev=theta_prev)
    assert np.all(np.abs(th) <= 2.0) and th[0] == 2.0


def test_phi_shape_and_regressor():
    out = np.zeros((2, 5))
    phi_into(REG_PAPER, SWITCH_SAT, 0.1, np.array([0.0, 0.0]), np.array([2.0, 3.0]), np.array([0.05, -1.0]), out)
    np.testing.assert_allclose(out, [[1, 1, 2, 0, 0.5], [0, 1, 0, 3, -1]])
