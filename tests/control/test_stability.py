"""The sampled-loop check: refuse what a loop at dt cannot carry, pass what it can."""

import pytest

from rehab_ilc.control.stability import StabilityError, check_stability, sampled_pid_radius
from rehab_ilc.io.config import load_config
from rehab_ilc.trajectories import build_trajectory


def report(overrides, preset="paper", mode="off"):
    cfg = load_config(preset=preset, overrides=overrides)
    return check_stability(cfg, build_trajectory(cfg.trajectory, cfg.simulation.dt), cfg.arm_model(), mode)


def test_sampled_radius_matches_the_textbook_bound():
    """A sampled D loop on a pure inertia is stable iff kd dt / m < 2 (kp -> 0)."""
    m, dt = 0.2, 1e-3
    assert sampled_pid_radius(1e-9, 0.99 * 2 * m / dt, 0, m, dt) < 1
    assert sampled_pid_radius(1e-9, 1.01 * 2 * m / dt, 0, m, dt) > 1


def test_radius_agrees_with_simulating_the_loop():
    """Iterate the sampled loop itself: growth or decay must match the computed radius."""
    for kd in (50.0, 150.0):
        m, dt, kp = 0.1, 1e-3, 8.0
        x, v = 1.0, 0.0
        for _ in range(3000):
            u = -kp * x - kd * v
            x, v = x + dt * v + dt * dt / (2 * m) * u, v + dt / m * u
        rho = sampled_pid_radius(kp, kd, 0.0, m, dt)
        assert (abs(x) > 1.0) == (rho > 1.0)


def test_paper_preset_passes_and_1ms_is_refused():
    assert report([]).stable
    r = report(["simulation.dt=1e-3"])
    assert not r.stable and r.kd_eff > 600
    with pytest.raises(StabilityError, match="cannot carry"):
        report(["simulation.dt=1e-3"], mode="error")
    with pytest.warns(RuntimeWarning):
        report(["simulation.dt=1e-3"], mode="warn")


def test_robust_preset_passes():
    assert report([], preset="robust").stable


def test_boundary_layer_gain_counts():
    """beta_max / eps is a derivative gain: a large beta bound with a thin layer is refused."""
    assert report([], preset="robust").stable
    assert not report(["controller.theta_bound=[60,60,40,10,20]"], preset="robust").stable


def test_large_pd_gain_refused():
    assert not report(["controller.kind='pd'", "controller.kd=[200,200]", "simulation.dt=1e-3"]).stable


def test_pid_ilc_learning_gain_checked():
    assert report(["controller.kind='pid_ilc'", "simulation.dt=1e-3"]).stable
    r = report(["controller.kind='pid_ilc'", "controller.l_d=[150,150]", "simulation.dt=1e-3"])
    assert r.ilc_radius > 1 and not r.stable
