"""The impedance presets, the target impedance of eq. 4 with a desired force, and the force
limit, measured."""

import math

import numpy as np
import pytest

from rehab_ilc.io.config import load_config
from rehab_ilc.simulation.session import simulate


@pytest.fixture(scope="module")
def impedance():
    return simulate(load_config(preset="impedance"))


@pytest.fixture(scope="module")
def impedance_pam():
    return simulate(load_config(preset="impedance-pam"))


def residual(result):
    return np.array([it["rms_impedance_residual"] for it in result.iterations])


def test_impedance_residual_falls_10x_by_trial_20(impedance):
    res = residual(impedance)
    assert len(res) == 50 and not impedance.diverged
    assert np.all(res[19] <= res[0] / 10), (res[0], res[19])
    assert np.all(res[19:].max(axis=0) <= res[0] / 10)  # and stays there


@pytest.mark.parametrize("seed", [2, 3, 4])
def test_impedance_bar_holds_for_other_seeds(seed):
    r = simulate(load_config(preset="impedance", overrides=[f"noise.seed={seed}", "simulation.iterations=20"]))
    res = residual(r)
    assert np.all(res[19] <= res[0] / 10)
    assert max(it["max_contact_force_norm"] for it in r.iterations) < 40


def test_impedance_force_never_above_the_limit(impedance):
    limit = impedance.config.safety.max_contact_force
    for tr in impedance.trials:
        assert np.nanmax(np.hypot(tr.force[:, 0], tr.force[:, 1])) < limit
    assert not any(e["event"] == "force_limit_stop" for e in impedance.events)


def test_impedance_patient_really_varies_and_spasticity_acts(impedance):
    f = [it["patient_stiffness_factor"] for it in impedance.iterations]
    assert min(f) < 0.8 and max(f) > 1.2
    v = np.abs(np.concatenate([tr.x[:, 6:8] for tr in impedance.trials]))
    assert (v > impedance.config.patient.spasticity_threshold).mean() > 0.05  # the catch is reached


def test_impedance_metrics_from_the_logs(impedance):
    """rms_impedance_residual is M_d e'' + C_d e' + S_d e - J^T (F_d - F), recomputed here."""
    tr, it, traj = impedance.trials[7], impedance.iterations[7], impedance.trajectory
    arm = impedance.config.arm_model()
    im = impedance.config.impedance
    e, ed, edd = traj.q - tr.q, traj.qd - tr.qd, traj.qdd - tr.qdd
    jtf = np.array([arm.jacobian(q).T @ (-f) for q, f in zip(tr.q, tr.force, strict=False)])  # F_d = 0
    r = np.asarray(im.m_d) * edd + np.asarray(im.c_d) * ed + np.asarray(im.s_d) * e - jtf
    np.testing.assert_allclose(it["rms_impedance_residual"], np.sqrt(np.mean(r**2, axis=0)), rtol=1e-10)
    np.testing.assert_allclose(it["max_contact_force"], np.abs(tr.force).max(axis=0))
    # the measurement is the true force with noise and a low-pass: close, not equal
    assert 0 < np.abs(tr.force_meas - tr.force).mean() < 0.5


def test_combined_beats_stiff_tracking_on_the_impedance_target():
    """Same scenario: position-only learning tracks q_d better but does not realise eq. 4."""
    over = ["simulation.iterations=20"]
    combined = simulate(load_config(preset="impedance", overrides=over))
    stiff = simulate(load_config(preset="impedance", overrides=over + ["controller.kind=ailc"]))
    assert np.all(residual(combined)[-1] < residual(stiff)[-1] / 4)


def test_impedance_pam_converges(impedance_pam):
    res = residual(impedance_pam)
    assert len(res) == 50 and not impedance_pam.diverged
    assert np.all(res[19] <= res[0] / 10)
    assert np.all(res[19:].max(axis=0) <= res[0] / 8)  # the lag leaves it wandering near 10x
    p = [it["max_pressure"] for it in impedance_pam.iterations]
    assert 0 < max(p) <= 6.0
    limit = impedance_pam.config.safety.max_contact_force
    assert max(it["max_contact_force_norm"] for it in impedance_pam.iterations) < limit


def test_pam_with_vented_antagonists_is_worse():
    """What the preset's precharge buys: venting puts a dead band behind the lag, and the
    learning makes no headway against it (it also hits the force limit)."""
    over = ["simulation.iterations=10"]
    vent = simulate(load_config(preset="impedance-pam", overrides=over + ["actuator.antagonist=vent"]))
    pre = simulate(load_config(preset="impedance-pam", overrides=over))
    assert residual(vent)[-1].sum() > 3 * residual(pre)[-1].sum()
    assert residual(vent)[-1].sum() > residual(vent)[0].sum()
    assert len(vent.events) > 0 and len(pre.events) == 0


def test_a_push_beyond_the_limit_is_yielded_to_then_cut():
    """The patient fights back with a torque pulse the cuff cannot pass under 40 N: the
    controller yields first, then the trial is cut at the limit; the session goes on. The force
    sensor is read unfiltered here, so that the law's yield and the cut see the same force (behind
    the preset's 100 Hz filter the law sees this push only after the cut, which reads the raw
    sensor, has already ended the trial)."""
    cfg = load_config(
        preset="impedance",
        overrides=[
            "contact.sensor_cutoff=0",
            "simulation.iterations=3",
            "patient.pulse_start=0.4",
            "patient.pulse_duration=0.3",
            "patient.pulse_torque=[40,20]",
            "controller.theta_update=between_trials",
        ],
    )  # so that the log shows the theta each trial applied
    r = simulate(cfg)
    assert not r.diverged and len(r.iterations) == 3
    stops = [e for e in r.events if e["event"] == "force_limit_stop"]
    assert len(stops) == 3 and all(0.4 <= e["time"] < 0.42 for e in stops)
    assert any(e["event"] == "force_limit_yield" for e in r.events)
    for tr, it in zip(r.trials, r.iterations, strict=False):
        assert not tr.completed and it["cut_at"] == pytest.approx(0.40, abs=0.02)
        assert np.nanmax(np.hypot(tr.force[:, 0], tr.force[:, 1])) < 50  # within a period of the limit
        cut = int(round(it["cut_at"] / 1e-3))
        assert np.isnan(tr.x[cut + 1 :, 0]).all()  # nothing after the stop
        assert np.isfinite(tr.x[: cut + 1, 0]).all()  # everything before it kept
    # a cut trial teaches nothing: every trial applies theta_{-1} = 0
    for tr in r.trials:
        assert np.all(tr.theta[np.isfinite(tr.theta[:, 0])] == 0)


def test_yield_lowers_the_force_of_a_push():
    over = [
        "simulation.iterations=1",
        "patient.pulse_start=0.4",
        "patient.pulse_duration=0.3",
        "patient.pulse_torque=[20,10]",
    ]
    stiff = simulate(load_config(preset="impedance", overrides=over + ["safety.yield_scale=1.0"]))
    soft = simulate(load_config(preset="impedance", overrides=over + ["safety.yield_fraction=0.5"]))
    assert soft.iterations[0]["max_contact_force_norm"] < stiff.iterations[0]["max_contact_force_norm"] - 2


# ---- a desired force F_d != 0, held on a still posture ------------------------------------------
# The exercise holds q_d still at the patient's rest posture, so that with F_d = 0 nothing
# pushes anywhere and every newton of contact force comes from F_d. The arm's gravity is off
# (the first trial's theta has learned nothing to hold it up with) and so is the sensor noise
# (F_m is then the true force, once the sensor's low-pass has settled).
POSTURE = (0.2, 1.0)
HOLD_STILL = [
    "trajectory.amplitude=[0,0]",
    f"trajectory.offset={list(POSTURE)}",
    f"patient.rest_posture={list(POSTURE)}",
    "trajectory.duration=12.0",
    "simulation.iterations=1",
    "arm.gravity=0",
    "noise.velocity_std=0",
    "noise.position_quantum=0",
    "contact.sensor_std=0",
]


def _tip(lengths, q):
    l1, l2 = lengths
    return np.array(
        [l1 * math.cos(q[0]) + l2 * math.cos(q[0] + q[1]), l1 * math.sin(q[0]) + l2 * math.sin(q[0] + q[1])]
    )


def _jac(lengths, q):
    l1, l2 = lengths
    s1, c1, s12, c12 = math.sin(q[0]), math.cos(q[0]), math.sin(q[0] + q[1]), math.cos(q[0] + q[1])
    return np.array([[-l1 * s1 - l2 * s12, -l2 * s12], [l1 * c1 + l2 * c12, l2 * c12]])


def static_equilibrium(cfg, f_d):
    """The state the combined controller and the patient come to rest in under a constant F_d:
    ``(F, q, q_h)``, the cuff force on the robot (N) and both chains' angles (rad).

    At rest (q' = q_h' = e_c' = e_c'' = 0, F_m = F) the equations of the model reduce to:

    * the target impedance (eq. 4 as the admittance of control.laws, in joint space):
      ``S_d e_c = J(q)^T (F_d - F)``;
    * the inner loop tracking q_c = q_d - e_c, its torque ``K_P (q_c - q) + phi theta - J^T F_m``
      holding the arm against the cuff (``+J^T F``) and the strap (``+tau_s`` on joint 1):
      ``K_P (q_d - e_c - q) + tau_s e_1 = 0``. In the first trial ``theta_0(t) = Gamma phi^T e'(t)``
      (theta_{-1} = 0), so phi theta vanishes with e' at rest; no gravity, no disturbance;
    * the limb (models.patient, no gravity): ``-K (q_h - q_rest) - J(q_h)^T F - tau_s e_1 = 0``;
    * the cuff and the strap (models.contact): ``F = K_c (p(q_h) - p(q))``,
      ``tau_s = K_s (q_h1 - q1)``.

    Six equations in q, q_h, e_c, solved numerically (the kinematics are not linearised).
    With ``S_d = 0`` the first alone gives ``F = F_d``, whatever the patient: eq. 4 as a force
    regulator. With ``S_d > 0`` the target spring takes part of F_d: the stiffer the target
    against the patient's own (about K in series with the cuff), the smaller the force.
    """
    from scipy.optimize import fsolve

    lengths = cfg.arm.lengths
    q_d, q_rest = np.asarray(cfg.trajectory.offset, float), np.asarray(cfg.patient.rest_posture, float)
    k, s_d, kp = (np.asarray(v, float) for v in (cfg.patient.stiffness, cfg.impedance.s_d, cfg.controller.kp))
    k_c, k_s = cfg.contact.stiffness, cfg.contact.strap_stiffness

    def residual(z):
        q, q_h, e_c = z[0:2], z[2:4], z[4:6]
        f = k_c * (_tip(lengths, q_h) - _tip(lengths, q))
        strap = np.array([k_s * (q_h[0] - q[0]), 0.0])
        return np.concatenate(
            [
                s_d * e_c - _jac(lengths, q).T @ (f_d - f),
                kp * (q_d - e_c - q) + strap,
                -k * (q_h - q_rest) - _jac(lengths, q_h).T @ f - strap,
            ]
        )

    z, info, ok, msg = fsolve(residual, np.concatenate([q_d, q_d, [0.0, 0.0]]), full_output=True, xtol=1e-13)
    assert ok == 1 and np.abs(residual(z)).max() < 1e-9, msg
    q, q_h = z[0:2], z[2:4]
    return k_c * (_tip(lengths, q_h) - _tip(lengths, q)), q, q_h


@pytest.mark.parametrize(
    "target, f_d",
    [
        # S_d = 0: eq. 4 integrates the force error until F = F_d
        (["impedance.s_d=[0,0]", "impedance.c_d=[2,2]", "impedance.f_d_offset=[3.0,-2.0]"], [3.0, -2.0]),
        # a soft target spring: part of F_d is taken by it, the rest reaches the patient
        (["impedance.s_d=[10,10]", "impedance.c_d=[2,2]", "impedance.f_d_offset=[3.0,-2.0]"], [3.0, -2.0]),
        # the preset's target (S_d = 100 N m/rad, far stiffer than the patient): a small force
        (["impedance.f_d_offset=[3.0,-2.0]"], [3.0, -2.0]),
        # the same F_d as offset + amplitude sin(phase), at frequency 0: [1 + 2, -3 + 2 * 0.5]
        (
            [
                "impedance.s_d=[10,10]",
                "impedance.c_d=[2,2]",
                "impedance.f_d_offset=[1.0,-3.0]",
                "impedance.f_d_amplitude=[2.0,2.0]",
                "impedance.f_d_frequency=0",
                f"impedance.f_d_phase=[{math.pi / 2!r},{math.pi / 6!r}]",
            ],
            [3.0, -2.0],
        ),
    ],
    ids=["force_regulator", "soft_target", "preset_target", "zero_frequency_sinusoid"],
)
def test_a_desired_force_on_a_still_posture_gives_the_force_eq4_predicts(target, f_d):
    """F_d (task space, the force the cuff is to exert on the robot, as the sensor measures
    it) enters the simulation: on a posture held still, the contact force settles where the
    target impedance of eq. 4 and the patient's stiffness balance (:func:`static_equilibrium`),
    within 1 % of it, and the arm has moved to where that balance puts it. With F_d = 0 the
    force would be 0; with F_d's sign flipped it would be the opposite."""
    r = simulate(load_config(preset="impedance", overrides=HOLD_STILL + target))
    assert not r.diverged and not r.events
    tr = r.trials[0]
    f_pred, q_pred, q_h_pred = static_equilibrium(r.config, np.asarray(f_d))
    scale = np.abs(f_pred).max()
    np.testing.assert_allclose(tr.force[-1], f_pred, rtol=0, atol=0.01 * scale)
    np.testing.assert_allclose(tr.force_meas[-1], f_pred, rtol=0, atol=0.01 * scale)
    np.testing.assert_allclose(tr.q[-1], q_pred, rtol=0, atol=1e-3)
    np.testing.assert_allclose(tr.q_h[-1], q_h_pred, rtol=0, atol=1e-3)
    # the arm was pushed off the posture it was told to hold, by F_d alone
    assert np.abs(q_pred - POSTURE).max() > 0.01
    if r.config.impedance.s_d == [0.0, 0.0]:
        np.testing.assert_allclose(tr.force[-1], f_d, rtol=0, atol=0.01 * np.abs(f_d).max())
    # and F_d(t) is what the result reports
    np.testing.assert_allclose(r.desired_force, np.broadcast_to(f_d, r.desired_force.shape), rtol=1e-12, atol=1e-12)
