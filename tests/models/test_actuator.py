"""Pneumatic muscles: eq. 3 and its inverse, Tondu-Lopez, the valve's lag and dead time."""

import numpy as np
import pytest

from rehab_ilc.io.config import load_config
from rehab_ilc.models.actuator import (
    lag_step_response,
    lead_compensate,
    muscle_force,
    pam_command_into,
    pam_torque_into,
    pressure_for_force,
)
from rehab_ilc.simulation.build import plant_params
from rehab_ilc.simulation.session import simulate


def pam(*overrides):
    return plant_params(load_config(overrides=["actuator.kind=pam", *overrides]))


def test_eq3_at_its_fit_point():
    pl = pam()
    # F = -296 + 2000 P zeta, zeta = 0.08: 344 N at 4 bar; no push below 1.85 bar
    assert muscle_force(pl.pam, pl.tl_gain, 4.0, 0.08) == pytest.approx(344.0)
    assert muscle_force(pl.pam, pl.tl_gain, 1.0, 0.08) == 0.0
    assert pressure_for_force(pl.pam, pl.tl_gain, 344.0, 0.08) == pytest.approx(4.0)


def test_tondu_lopez_falls_with_contraction_and_matches_eq3_at_the_fit():
    pl = pam("actuator.muscle=tondu_lopez")
    assert muscle_force(pl.pam, pl.tl_gain, 4.0, 0.08) == pytest.approx(344.0)
    f = [muscle_force(pl.pam, pl.tl_gain, 4.0, e) for e in (0.0, 0.08, 0.16, 0.24, 0.25, 0.3)]
    assert all(a > b for a, b in zip(f[:4], f[1:5], strict=False))
    assert f[4] == pytest.approx(0.0, abs=1e-9) and f[5] == 0.0  # zero at 25 %, never negative


@pytest.mark.parametrize("muscle", ["linear", "tondu_lopez"])
@pytest.mark.parametrize("antagonist", ["vent", "precharge"])
def test_torque_command_round_trips(muscle, antagonist):
    pl = pam(f"actuator.muscle={muscle}", f"actuator.antagonist={antagonist}")
    rng = np.random.default_rng(3)
    P, tau_out = np.zeros(4), np.zeros(2)
    for _ in range(200):
        tau = rng.uniform(-80, 80, 2)
        q = rng.uniform(-0.8, 0.8, 2)
        pam_command_into(pl.pam, pl.tl_gain, tau, q, P)
        assert np.all((P >= 0) & (P <= 6.0))
        pam_torque_into(pl.pam, pl.tl_gain, P, q, tau_out)
        np.testing.assert_allclose(tau_out, tau, rtol=1e-9, atol=1e-9)
        # one muscle group per joint pulls; the antagonist carries no force: vented (0 bar), or
        # precharged to where it just carries none (eq. 3: 296 / (2000 zeta0) = 1.85 bar;
        # Tondu-Lopez has no offset, so that is 0 bar)
        precharge = 296.0 / (2000.0 * 0.08) if antagonist == "precharge" and muscle == "linear" else 0.0
        for j in range(2):
            idle = 2 * j + (1 if tau[j] >= 0 else 0)
            assert P[idle] == pytest.approx(precharge, abs=1e-12)
            assert muscle_force(pl.pam, pl.tl_gain, P[idle], 0.08) == pytest.approx(0.0, abs=1e-9)


def test_command_saturates_at_the_valve_range():
    pl = pam()
    P, tau_out = np.zeros(4), np.zeros(2)
    pam_command_into(pl.pam, pl.tl_gain, np.array([5000.0, -5000.0]), np.zeros(2), P)
    assert P[0] == 6.0 and P[3] == 6.0
    pam_torque_into(pl.pam, pl.tl_gain, P, np.zeros(2), tau_out)
    assert 0 < tau_out[0] < 5000 and -5000 < tau_out[1] < 0


def test_pressure_lag_step_response_has_the_configured_time_constant():
    """Through the real kernel: a constant torque, so a constant command; the pressure state
    follows P_cmd(t - T_dead) with the first-order lag: P[i+1] = a P[i] + (1 - a) P_cmd[i - D]."""
    lag, dead, dt = 0.09, 0.03, 1e-3
    cfg = load_config(
        preset="paper",
        overrides=[
            "actuator.kind=pam",
            f"actuator.lag={lag}",
            f"actuator.dead_time={dead}",
            "actuator.lag_compensation=false",
            "controller.kind=pd",
            "controller.kp=[1e-6,1e-6]",
            "controller.kd=[1e-6,1e-6]",
            "simulation.dt=1e-3",
            "simulation.iterations=1",
            "simulation.max_error=10",
            "simulation.stability_check=off",
        ],
    )
    r = simulate(cfg)
    tr = r.trials[0]
    P, cmd = tr.pressure, tr.pressure_cmd
    n = np.isfinite(P[:, 0]).sum()
    D = int(round(dead / dt))
    a = np.exp(-dt / lag)
    i = np.arange(D + 1, n - 1)
    np.testing.assert_allclose(P[i + 1], a * P[i] + (1 - a) * cmd[i - D], atol=1e-8)
    # and not with a dead time one period off
    assert np.abs(P[i + 1] - (a * P[i] + (1 - a) * cmd[i - D + 1])).max() > 1e-5


def test_lag_step_response_helper():
    t = np.array([0.0, 0.02, 0.03, 0.12, 1.0])
    y = lag_step_response(t, 0.09, 0.03)
    np.testing.assert_allclose(y, [0, 0, 0, 1 - np.exp(-1), 1 - np.exp(-0.97 / 0.09)])


def test_lead_compensation_turns_the_valve_lag_into_the_short_one():
    """lead-lag (T s + 1)/(T_f s + 1) then the lag 1/(T s + 1): a step of desired pressure
    shows as 1 - exp(-t/T_f), where the range allows."""
    pl = pam("actuator.compensation_filter=0.01", "actuator.max_pressure=100", "simulation.dt=1e-3")
    dt, lag, tf = 1e-3, 0.09, 0.01
    y, cmd = np.zeros(4), np.zeros(4)
    p = 0.0
    out = []
    for i in range(600):
        lead_compensate(pl.pam, np.full(4, 0.0 if i == 0 else 1.0), y, i == 0, cmd)
        p = p + (cmd[0] - p) * (1 - np.exp(-dt / lag))  # exact ZOH step of the lag
        out.append(p)
    t = (np.arange(600) + 1) * dt
    # 63 % in about T_f instead of the valve's 90 ms, then settled
    np.testing.assert_allclose(out[20:200], 1 - np.exp(-t[20:200] / tf), atol=0.06)
    assert abs(out[-1] - 1.0) < 1e-3
    assert out[int(tf / dt)] > 0.5
