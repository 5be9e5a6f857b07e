"""Structural properties the convergence proof relies on."""

import math

import numpy as np
import pytest

from rehab_ilc.models.arm import TwoLinkArm


def test_mass_matrix_symmetric_positive_definite(arm, rng):
    for q in rng.uniform(-np.pi, np.pi, (300, 2)):
        M = arm.mass_matrix(q)
        assert np.array_equal(M, M.T)
        assert np.linalg.eigvalsh(M)[0] > 0


def test_mdot_minus_2c_is_skew_symmetric(arm, rng):
    h = 1e-6
    for q, qd in zip(rng.uniform(-np.pi, np.pi, (200, 2)), rng.uniform(-6, 6, (200, 2)), strict=False):
        Mdot = (arm.mass_matrix(q + h * qd) - arm.mass_matrix(q - h * qd)) / (2 * h)
        S = Mdot - 2 * arm.coriolis_matrix(q, qd)
        np.testing.assert_allclose(S, -S.T, atol=1e-7)
        # and for a skew matrix x^T S x = 0 for every x
        x = np.array([0.3, -1.7])
        assert abs(x @ S @ x) < 1e-7


def test_paper_printed_c11_would_break_skew_symmetry():
    """docs/decisions.md decision 1: the printed C11 = -2 m2 d1 c2 q2' sin q2 is a typo."""
    arm = TwoLinkArm()
    q, qd = np.array([0.3, 0.9]), np.array([1.1, -2.0])
    C = arm.coriolis_matrix(q, qd)
    C_typo = C.copy()
    C_typo[0, 0] = -2 * arm.masses[1] * arm.lengths[0] * arm.com[1] * qd[1] * np.sin(q[1])
    h = 1e-6
    Mdot = (arm.mass_matrix(q + h * qd) - arm.mass_matrix(q - h * qd)) / (2 * h)
    S = Mdot - 2 * C_typo
    assert np.abs(S + S.T).max() > 1e-2


def test_energy_conserved_without_torque_or_gravity():
    """RK4 of the free arm conserves kinetic energy: a check of M, C and the integrator together."""
    from rehab_ilc.core.plant import N_STATE, fresh_trig, rk4_step
    from rehab_ilc.io.config import validate
    from rehab_ilc.simulation.build import plant_params

    arm = TwoLinkArm(gravity=0.0)
    plant = plant_params(validate({"arm": {"gravity": 0.0}}))
    x = np.zeros(N_STATE)
    x[0:4] = [0.2, 1.0, 3.0, -2.0]
    ke = lambda x: 0.5 * x[2:4] @ arm.mass_matrix(x[0:2]) @ x[2:4]
    ke0 = ke(x)
    trig = fresh_trig()
    scratch = (np.empty((4, N_STATE)), np.empty(N_STATE), np.empty(2), trig)
    for _ in range(10000):
        rk4_step(plant, x, np.zeros(4), (0.0, 0.0, 0.0, 0.0), 1e-4, *scratch)
    assert abs(ke(x) - ke0) / ke0 < 1e-9
    # the sines and cosines carried by rotation from step to step are still libm's to rounding
    # (the angles have turned by 2 and 1 rad, the elbow through 0.1 rad steps of 3e-4 rad)
    q0, q1 = x[0], x[1]
    libm = [np.cos(q0), np.sin(q0), np.cos(q1), np.sin(q1), np.cos(q0 + q1), np.sin(q0 + q1)]
    assert trig[12] == q0 and trig[13] == q1
    assert np.max(np.abs(trig[0:6] - libm)) < 1e-13


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"masses": (-1.0, 1.0)}, "arm.masses"),
        ({"lengths": (0.5, 0.0)}, "arm.lengths"),
        ({"inertias": (0.1, float("nan"))}, "arm.inertias"),
        ({"gravity": -9.8}, "arm.gravity"),
        ({"com": (0.1,)}, "arm.com"),
        ({"com": (0.2, 0.0), "inertias": (0.1, 0.0)}, "arm.inertias"),
    ],
)
def test_bad_parameters_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        TwoLinkArm(**kwargs)


def test_frozen():
    from dataclasses import FrozenInstanceError

    arm = TwoLinkArm()
    with pytest.raises(FrozenInstanceError):
        arm.masses = (2.0, 2.0)
    assert arm.masses == (1.0, 1.0)


def test_rotate_matches_libm_to_an_ulp_or_two():
    """The RK4 stages' sines and cosines come from rotating the step's start by the small
    stage increment (models.arm.rotate); they must be libm's to rounding, on both sides of
    the series' range."""
    from rehab_ilc.models.arm import ROTATE_MAX, rotate

    rng = np.random.default_rng(4)
    a = rng.uniform(-4.0, 4.0, 2000)
    d = np.concatenate([rng.uniform(-ROTATE_MAX, ROTATE_MAX, 1800), rng.uniform(-0.5, 0.5, 200)])
    worst = 0.0
    for ai, di in zip(a, d, strict=False):
        c, s = rotate(math.cos(ai), math.sin(ai), di, ai + di)
        worst = max(worst, abs(c - math.cos(ai + di)), abs(s - math.sin(ai + di)))
    assert worst < 4 * np.finfo(float).eps


def test_forward_dynamics_from_sines_is_forward_dynamics():
    from rehab_ilc.models.arm import dynamic_constants, forward_dynamics, forward_dynamics_trig

    d = dynamic_constants(TwoLinkArm().params)
    q0, q1, v0, v1, t0, t1 = 0.3, -1.1, 0.7, -2.0, 1.5, -0.4
    assert forward_dynamics(d, q0, q1, v0, v1, t0, t1) == forward_dynamics_trig(
        d, math.cos(q0), math.cos(q1), math.sin(q1), math.cos(q0 + q1), v0, v1, t0, t1
    )
