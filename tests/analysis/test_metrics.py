"""The compiled per-trial metrics against their readable numpy definitions."""

import numpy as np
import pytest


def test_compiled_trial_summary_matches_the_readable_metrics():
    """The compiled metrics every path uses (trial_summary) and the numpy definitions in
    analysis.metrics give the same numbers (1e-12), on a trial with a patient and theta."""
    from rehab_ilc.analysis import metric_kernels
    from rehab_ilc.analysis.metrics import composite_energy, interaction_metrics, trial_metrics
    from rehab_ilc.io.config import load_config
    from rehab_ilc.simulation.member import Member
    from rehab_ilc.simulation.session import simulate

    cfg = load_config(preset="impedance", overrides=["simulation.iterations=2", "controller.gamma=[3,4,0.5,0.7,1]"])
    res = simulate(cfg)
    mem = Member(cfg)
    log = res.trials[-1]
    out = np.empty(metric_kernels.N_SUMMARY)
    logs = metric_kernels.SummaryLogs(log.x, log.qdd, log.force, log.force_meas, log.theta, log.yielded)
    metric_kernels.trial_summary(logs, mem.summary_constants, mem.n, mem.n - 1, out)
    e, ed = mem.traj.q - log.q, mem.traj.qd - log.qd
    ref = trial_metrics(e, ed)
    np.testing.assert_allclose(out[metric_kernels.S_RMS_E : metric_kernels.S_RMS_E + 2], ref["rms_error"], rtol=1e-12)
    np.testing.assert_allclose(out[metric_kernels.S_MAX_E : metric_kernels.S_MAX_E + 2], ref["max_error"], rtol=1e-12)
    np.testing.assert_allclose(
        out[metric_kernels.S_RMS_ED : metric_kernels.S_RMS_ED + 2], ref["rms_velocity_error"], rtol=1e-12
    )
    w = composite_energy(
        mem.arm,
        cfg.controller.kp,
        log.q[-1],
        e[-1],
        ed[-1],
        theta=log.theta,
        theta_ref=mem.theta_ref,
        gamma=mem.gamma,
        dt=mem.dt,
    )
    assert out[metric_kernels.S_ENERGY] == pytest.approx(w, rel=1e-12)
    inter = interaction_metrics(mem.traj, log, mem.f_des, cfg.arm.lengths, mem.residual_gains)
    np.testing.assert_allclose(
        out[metric_kernels.S_RMS_F : metric_kernels.S_RMS_F + 2], inter["rms_contact_force"], rtol=1e-12
    )
    np.testing.assert_allclose(
        out[metric_kernels.S_MAX_F : metric_kernels.S_MAX_F + 2], inter["max_contact_force"], rtol=1e-12
    )
    assert out[metric_kernels.S_MAX_F_NORM] == pytest.approx(inter["max_contact_force_norm"], rel=1e-12)
    np.testing.assert_allclose(
        out[metric_kernels.S_RMS_RES : metric_kernels.S_RMS_RES + 2], inter["rms_impedance_residual"], rtol=1e-12
    )
    # and a full (non-diagonal) Gamma^-1 takes the general branch of the energy integral
    g = mem.gamma.copy()
    g[0, 1] = g[1, 0] = 0.5
    consts = mem.summary_constants._replace(gamma_inv=np.ascontiguousarray(np.linalg.inv(g)))
    metric_kernels.trial_summary(logs, consts, mem.n, mem.n - 1, out)
    w = composite_energy(
        mem.arm,
        cfg.controller.kp,
        log.q[-1],
        e[-1],
        ed[-1],
        theta=log.theta,
        theta_ref=mem.theta_ref,
        gamma=g,
        dt=mem.dt,
    )
    assert out[metric_kernels.S_ENERGY] == pytest.approx(w, rel=1e-12)
