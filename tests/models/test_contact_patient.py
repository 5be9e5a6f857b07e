"""The cuff, the sensor and the patient's limb."""

import numpy as np
import pytest

from rehab_ilc.io.config import load_config
from rehab_ilc.models.contact import cuff_force_into, lowpass_coefficient
from rehab_ilc.models.patient import patient_torque_into, stiffness_multipliers, voluntary_torque
from rehab_ilc.simulation.kernel import N_STATE, fresh_trig, plant_derivative
from rehab_ilc.simulation.session import patient_params, plant_params


def test_static_cuff_deflection_gives_the_spring_force():
    """Limb displaced from the arm, both at rest: F = K_c (p_h - p_r), and J^T F reaches the joints."""
    cfg = load_config(overrides=["patient.enabled=true", "patient.stiffness=[0,0]", "contact.stiffness=1500",
                                 "contact.strap_stiffness=0", "arm.gravity=0"])
    plant = plant_params(cfg)
    arm = cfg.arm_model()
    x = np.zeros(N_STATE)
    x[0:2] = [0.3, 0.8]
    x[4:6] = [0.32, 0.77]
    k, force = np.zeros((1, N_STATE)), np.zeros(2)
    plant_derivative(plant, x, np.zeros(4), 0.0, 0.0, 0.0, 0.0, k, 0, force, fresh_trig())
    dx = k[0]
    expected = 1500 * (arm.forward_kinematics(x[4:6]) - arm.forward_kinematics(x[0:2]))
    np.testing.assert_allclose(force, expected, rtol=1e-12)
    # the arm accelerates under J^T F alone (no torque, no gravity, at rest)
    np.testing.assert_allclose(dx[2:4], np.linalg.solve(arm.mass_matrix(x[0:2]), arm.jacobian(x[0:2]).T @ force), rtol=1e-10)


def test_cuff_damping_and_strap():
    out = np.zeros(2)
    cuff_force_into(np.array([100.0, 7.0, 0, 0]), np.zeros(2), np.array([0.1, 0.0]), np.array([0.01, 0.0]), np.zeros(2), out)
    np.testing.assert_allclose(out, [100 * 0.01 - 7 * 0.1, 0.0])
    cfg = load_config(overrides=["patient.enabled=true", "patient.stiffness=[0,0]", "contact.strap_stiffness=300",
                                 "contact.stiffness=1e-9", "contact.damping=0", "arm.gravity=0", "contact.strap_damping=0"])
    plant = plant_params(cfg)
    x = np.zeros(N_STATE)
    x[0:2] = [0.3, 0.8]
    x[4:6] = [0.35, 0.8]
    k, force = np.zeros((1, N_STATE)), np.zeros(2)
    plant_derivative(plant, x, np.zeros(4), 0.0, 0.0, 0.0, 0.0, k, 0, force, fresh_trig())
    dx = k[0]
    arm = cfg.arm_model()
    np.testing.assert_allclose(dx[2:4], np.linalg.solve(arm.mass_matrix(x[0:2]), [300 * 0.05, 0.0]), rtol=1e-6)


def test_patient_torque_stiffness_damping_spasticity():
    cfg = load_config(overrides=["patient.enabled=true", "patient.stiffness=[5,4]", "patient.rest_posture=[0.1,0.5]",
                                 "patient.spasticity_gain=2.0", "patient.spasticity_threshold=3.0"])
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
    cfg = load_config(overrides=["patient.enabled=true", "patient.pulse_start=0.2", "patient.pulse_duration=0.1",
                                 "patient.pulse_torque=[3,-1]"]).patient
    t = np.arange(1001) * 1e-3
    tau = voluntary_torque(cfg, t)
    assert np.all(tau[200:300] == [3, -1]) and np.all(tau[:200] == 0) and np.all(tau[300:] == 0)


def test_sensor_lowpass_coefficient():
    assert lowpass_coefficient(None, 1e-3) == 0.0
    assert lowpass_coefficient(100.0, 1e-3) == pytest.approx(np.exp(-2 * np.pi * 0.1))
