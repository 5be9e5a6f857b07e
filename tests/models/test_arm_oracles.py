"""The arm model against two codebases nobody here wrote: MuJoCo and Pinocchio."""

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
pin = pytest.importorskip("pinocchio")

from rehab_ilc.testing.oracles import mujoco_model, pinocchio_model  # noqa: E402

N_STATES = 200
TOL = 1e-9


def random_states(rng, n=N_STATES):
    q = rng.uniform(-np.pi, np.pi, (n, 2))
    qd = rng.uniform(-8, 8, (n, 2))
    tau = rng.uniform(-20, 20, (n, 2))
    return q, qd, tau


def test_against_mujoco(arm, rng):
    model, data = mujoco_model(arm)
    M_mj = np.zeros((2, 2))
    for q, qd, tau in zip(*random_states(rng), strict=False):
        data.qpos[:] = q
        data.qvel[:] = qd
        data.qfrc_applied[:] = tau
        mujoco.mj_forward(model, data)
        mujoco.mj_fullM(model, data, M_mj)
        np.testing.assert_allclose(arm.mass_matrix(q), M_mj, rtol=0, atol=TOL)
        bias = data.qfrc_bias.copy()  # C q' + G
        np.testing.assert_allclose(
            arm.coriolis_matrix(q, qd) @ qd + arm.gravity_torque(q), bias, rtol=0, atol=TOL * 100
        )
        np.testing.assert_allclose(arm.forward_dynamics(q, qd, tau), data.qacc, rtol=1e-9, atol=TOL * 100)
        np.testing.assert_allclose(arm.forward_kinematics(q), data.site_xpos[0][:2], rtol=0, atol=TOL)
        jacp = np.zeros((3, 2))
        mujoco.mj_jacSite(model, data, jacp, None, 0)
        np.testing.assert_allclose(arm.jacobian(q), jacp[:2], rtol=0, atol=TOL)
    # gravity alone (q' = 0)
    for q in rng.uniform(-np.pi, np.pi, (50, 2)):
        data.qpos[:] = q
        data.qvel[:] = 0
        mujoco.mj_forward(model, data)
        np.testing.assert_allclose(arm.gravity_torque(q), data.qfrc_bias, rtol=0, atol=TOL)


def test_against_pinocchio(arm, rng):
    model, data = pinocchio_model(arm)
    for q, qd, tau in zip(*random_states(rng), strict=False):
        M = pin.crba(model, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        np.testing.assert_allclose(arm.mass_matrix(q), M, rtol=0, atol=TOL)
        # Pinocchio's Coriolis matrix is the Christoffel one: compare C itself, not just C q'
        np.testing.assert_allclose(
            arm.coriolis_matrix(q, qd), pin.computeCoriolisMatrix(model, data, q, qd), rtol=0, atol=TOL
        )
        np.testing.assert_allclose(
            arm.gravity_torque(q), pin.computeGeneralizedGravity(model, data, q), rtol=0, atol=TOL
        )
        np.testing.assert_allclose(
            arm.forward_dynamics(q, qd, tau), pin.aba(model, data, q, qd, tau), rtol=1e-9, atol=TOL * 100
        )
        np.testing.assert_allclose(
            arm.inverse_dynamics(q, qd, arm.forward_dynamics(q, qd, tau)), tau, rtol=0, atol=1e-9
        )
