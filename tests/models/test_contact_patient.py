"""The cuff, the sensor and the patient's limb."""

import numpy as np
import pytest

from rehab_ilc.core.plant import N_STATE, fresh_trig, plant_derivative
from rehab_ilc.io.config import load_config
from rehab_ilc.models.contact import cuff_force_into, lowpass_coefficient
from rehab_ilc.models.patient import patient_torque_into, stiffness_multipliers, voluntary_torque
from rehab_ilc.simulation.build import patient_params, plant_params


def test_static_cuff_deflection_gives_the_spring_force():
    """Limb displaced from the arm, both at rest: F = K_c (p_h - p_r), and J^T F reaches the joints."""
    cfg = load_config(
        overrides=[
            "patient.enabled=true",
            "patient.stiffness=[0,0]",
            "contact.stiffness=1500",
            "contact.strap_stiffness=0",
            "arm.gravity=0",
        ]
    )
    plant = plant_params(cfg)
    arm = cfg.arm_model()
    x = np.zeros(N_STATE)
    x[0:2] = [0.3, 0.8]
    x[4:6] = [0.32, 0.77]
    k, force = np.zeros((1, N_STATE)), np.zeros(2)
    plant_derivative(plant, x, np.zeros(4), (0.0, 0.0, 0.0, 0.0), k, 0, force, fresh_trig())
    dx = k[0]
    expected = 1500 * (arm.forward_kinematics(x[4:6]) - arm.forward_kinematics(x[0:2]))
    np.testing.assert_allclose(force, expected, rtol=1e-12)
    # the arm accelerates under J^T F alone (no torque, no gravity, at rest)
    np.testing.assert_allclose(
        dx[2:4], np.linalg.solve(arm.mass_matrix(x[0:2]), arm.jacobian(x[0:2]).T @ force), rtol=1e-10
    )


def test_cuff_damping_and_strap():
    out = np.zeros(2)
    cuff_force_into(
        np.array([100.0, 7.0, 0, 0]), np.zeros(2), np.array([0.1, 0.0]), np.array([0.01, 0.0]), np.zeros(2), out
    )
    np.testing.assert_allclose(out, [100 * 0.01 - 7 * 0.1, 0.0])
    cfg = load_config(
        overrides=[
            "patient.enabled=true",
            "patient.stiffness=[0,0]",
            "contact.strap_stiffness=300",
            "contact.stiffness=1e-9",
            "contact.damping=0",
            "arm.gravity=0",
            "contact.strap_damping=0",
        ]
    )
    plant = plant_params(cfg)
    x = np.zeros(N_STATE)
    x[0:2] = [0.3, 0.8]
    x[4:6] = [0.35, 0.8]
    k, force = np.zeros((1, N_STATE)), np.zeros(2)
    plant_derivative(plant, x, np.zeros(4), (0.0, 0.0, 0.0, 0.0), k, 0, force, fresh_trig())
    dx = k[0]
    arm = cfg.arm_model()
    np.testing.assert_allclose(dx[2:4], np.linalg.solve(arm.mass_matrix(x[0:2]), [300 * 0.05, 0.0]), rtol=1e-6)


def _limb(cfg):
    """The patient's limb as a chain of its own: the robot's link lengths, the limb's inertia."""
    from rehab_ilc.models.arm import TwoLinkArm

    p = cfg.patient
    return TwoLinkArm(masses=p.masses, lengths=cfg.arm.lengths, com=p.com, inertias=p.inertias, gravity=p.gravity)


def _derivative(cfg, x, vol=(0.0, 0.0)):
    k, force = np.zeros((1, N_STATE)), np.zeros(2)
    plant_derivative(plant_params(cfg), x, np.zeros(4), (0.0, 0.0, vol[0], vol[1]), k, 0, force, fresh_trig())
    return k[0], force


def test_the_cuff_pulls_the_limb_with_the_opposite_force():
    """Newton's third law at the cuff: F acts on the robot at its end-effector and -F on the
    limb at its hand. Both at rest, the limb's hand displaced from the end-effector, nothing else
    acting (no patient stiffness, no strap, no gravity): each body's acceleration, mapped back
    to the force at its end point (``J^-T M q''``), is +F = K_c (p_h - p_r) on the robot and -F
    on the limb."""
    cfg = load_config(
        overrides=[
            "patient.enabled=true",
            "patient.stiffness=[0,0]",
            "contact.stiffness=1500",
            "contact.strap_stiffness=0",
            "arm.gravity=0",
        ]
    )
    arm, limb = cfg.arm_model(), _limb(cfg)
    x = np.zeros(N_STATE)
    x[0:2] = [0.3, 0.8]
    x[4:6] = [0.32, 0.77]
    dx, force = _derivative(cfg, x)
    f = 1500 * (limb.forward_kinematics(x[4:6]) - arm.forward_kinematics(x[0:2]))
    np.testing.assert_allclose(force, f, rtol=1e-12)
    on_robot = np.linalg.solve(arm.jacobian(x[0:2]).T, arm.mass_matrix(x[0:2]) @ dx[2:4])
    on_limb = np.linalg.solve(limb.jacobian(x[4:6]).T, limb.mass_matrix(x[4:6]) @ dx[6:8])
    np.testing.assert_allclose(on_robot, f, rtol=1e-9)
    np.testing.assert_allclose(on_limb, -f, rtol=1e-9)
    # the limb's hand is pulled towards the end-effector: its acceleration at the hand opposes p_h - p_r
    assert (limb.jacobian(x[4:6]) @ dx[6:8]) @ f < 0


def test_the_strap_twists_the_limb_against_the_robot():
    """The strap torque K_s (q_h1 - q_1) acts on the robot's joint 1 and, reversed, on the
    limb's shoulder (a cuff too soft to count)."""
    cfg = load_config(
        overrides=[
            "patient.enabled=true",
            "patient.stiffness=[0,0]",
            "contact.strap_stiffness=300",
            "contact.stiffness=1e-9",
            "contact.damping=0",
            "arm.gravity=0",
            "contact.strap_damping=0",
        ]
    )
    x = np.zeros(N_STATE)
    x[0:2] = [0.3, 0.8]
    x[4:6] = [0.35, 0.8]
    dx, _ = _derivative(cfg, x)
    np.testing.assert_allclose(cfg.arm_model().mass_matrix(x[0:2]) @ dx[2:4], [300 * 0.05, 0.0], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(_limb(cfg).mass_matrix(x[4:6]) @ dx[6:8], [-300 * 0.05, 0.0], rtol=1e-6, atol=1e-9)


def test_the_limb_moves_under_its_own_impedance_and_voluntary_torque():
    """With the limb where the arm is and moving with it (cuff and strap relaxed) only the
    patient's own torque acts on it: ``M_h q_h'' + C_h q_h' = -K (q_h - q_rest) - B q_h' + tau_vol``;
    on the robot nothing at all."""
    cfg = load_config(
        overrides=["patient.enabled=true", "patient.stiffness=[5,4]", "patient.rest_posture=[0.1,0.5]", "arm.gravity=0"]
    )
    x = np.zeros(N_STATE)
    x[0:2] = x[4:6] = [0.3, 0.2]
    x[2:4] = x[6:8] = [1.0, -2.0]
    vol = (0.7, -0.4)
    dx, force = _derivative(cfg, x, vol)
    np.testing.assert_array_equal(force, [0.0, 0.0])
    tau_h = np.array([-5 * 0.2 - 0.25 * 1.0 + 0.7, -4 * -0.3 - 0.2 * -2.0 - 0.4])  # damping 0.05 K
    np.testing.assert_allclose(dx[6:8], _limb(cfg).forward_dynamics(x[4:6], x[6:8], tau_h), rtol=1e-10)
    np.testing.assert_allclose(
        dx[2:4], cfg.arm_model().forward_dynamics(x[0:2], x[2:4], np.zeros(2)), rtol=1e-10, atol=1e-12
    )


def test_patient_torque_stiffness_damping_spasticity():
    cfg = load_config(
        overrides=[
            "patient.enabled=true",
            "patient.stiffness=[5,4]",
            "patient.rest_posture=[0.1,0.5]",
            "patient.spasticity_gain=2.0",
            "patient.spasticity_threshold=3.0",
        ]
    )
    pp = patient_params(cfg)
    out = np.zeros(2)
    patient_torque_into(pp, np.array([0.3, 0.2]), np.array([1.0, -2.0]), np.zeros(2), out)
    np.testing.assert_allclose(out, [-5 * 0.2 - 0.25 * 1.0, -4 * -0.3 - 0.2 * -2.0])  # damping 0.05 K
    # above the stretch-velocity threshold the resistance rises with the excess speed
    patient_torque_into(pp, np.array([0.1, 0.5]), np.array([4.0, -5.0]), np.zeros(2), out)
    np.testing.assert_allclose(out, [-0.25 * 4.0 - 2.0 * 1.0, -0.2 * -5.0 + 2.0 * 2.0])


def test_stiffness_variation_modes():
    rng = np.random.default_rng(0)
    jump = stiffness_multipliers("jump", 0.3, 500, rng)
    assert jump[0] == 1.0 and jump.min() >= 0.7 and jump.max() <= 1.3 and jump.std() > 0.1
    drift = stiffness_multipliers("drift", 0.3, 500, np.random.default_rng(0))
    assert drift.min() >= 0.7 and drift.max() <= 1.3
    assert np.abs(np.diff(drift)).mean() < np.abs(np.diff(jump)).mean() / 2  # a drift moves less per trial
    assert np.all(stiffness_multipliers("none", 0.3, 10, rng) == 1.0)


def test_voluntary_pulse():
    cfg = load_config(
        overrides=[
            "patient.enabled=true",
            "patient.pulse_start=0.2",
            "patient.pulse_duration=0.1",
            "patient.pulse_torque=[3,-1]",
        ]
    ).patient
    t = np.arange(1001) * 1e-3
    tau = voluntary_torque(cfg, t)
    assert np.all(tau[200:300] == [3, -1]) and np.all(tau[:200] == 0) and np.all(tau[300:] == 0)


def test_sensor_lowpass_coefficient():
    assert lowpass_coefficient(None, 1e-3) == 0.0
    assert lowpass_coefficient(100.0, 1e-3) == pytest.approx(np.exp(-2 * np.pi * 0.1))
