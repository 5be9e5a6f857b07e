"""Issue 3's presets and the force limit, measured."""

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
    jtf = np.array([arm.jacobian(q).T @ (-f) for q, f in zip(tr.q, tr.force)])  # F_d = 0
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
    controller yields first, then the trial is cut at the limit; the session goes on."""
    cfg = load_config(preset="impedance", overrides=[
        "simulation.iterations=3", "patient.pulse_start=0.4", "patient.pulse_duration=0.3", "patient.pulse_torque=[40,20]",
        "controller.theta_update=between_trials"])  # so that the log shows the theta each trial applied
    r = simulate(cfg)
    assert not r.diverged and len(r.iterations) == 3
    stops = [e for e in r.events if e["event"] == "force_limit_stop"]
    assert len(stops) == 3 and all(0.4 <= e["time"] < 0.42 for e in stops)
    assert any(e["event"] == "force_limit_yield" for e in r.events)
    for tr, it in zip(r.trials, r.iterations):
        assert not tr.completed and it["cut_at"] == pytest.approx(0.40, abs=0.02)
        assert np.nanmax(np.hypot(tr.force[:, 0], tr.force[:, 1])) < 50  # within a period of the limit
        cut = int(round(it["cut_at"] / 1e-3))
        assert np.isnan(tr.x[cut + 1:, 0]).all()  # nothing after the stop
        assert np.isfinite(tr.x[:cut + 1, 0]).all()  # everything before it kept
    # a cut trial teaches nothing: every trial applies theta_{-1} = 0
    for tr in r.trials:
        assert np.all(tr.theta[np.isfinite(tr.theta[:, 0])] == 0)


def test_yield_lowers_the_force_of_a_push():
    over = ["simulation.iterations=1", "patient.pulse_start=0.4", "patient.pulse_duration=0.3",
            "patient.pulse_torque=[20,10]"]
    stiff = simulate(load_config(preset="impedance", overrides=over + ["safety.yield_scale=1.0"]))
    soft = simulate(load_config(preset="impedance", overrides=over + ["safety.yield_fraction=0.5"]))
    assert soft.iterations[0]["max_contact_force_norm"] < stiff.iterations[0]["max_contact_force_norm"] - 2
