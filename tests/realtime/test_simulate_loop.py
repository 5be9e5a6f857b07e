"""``simulate_loop``: a session through the real-time loop against the simulated arm, cycles
back to back with no clock (so not a ``realtime`` test): the way to simulate what runs in
Python at every sample, IMU angles."""

import numpy as np
import pytest

from rehab_ilc.io.config import load_config

ENCODERS_OFF = [f"noise.{k}=0" for k in ("position_std", "position_quantum", "velocity_std", "velocity_quantum")]


def test_imu_angles_run_through_the_loop_and_learn():
    """IMU angles (fused by imufusion at every sample) through the loop against the simulated
    arm: the law sees the IMUs' angles, not the true ones; the learning still cuts the true
    error trial by trial; a stop before a trial ends it there."""
    pytest.importorskip("imufusion")
    from rehab_ilc.realtime.loop import simulate_loop

    cfg = load_config(preset="robust", overrides=["simulation.iterations=3", "imu.enabled=true", *ENCODERS_OFF])
    a = simulate_loop(cfg)
    rms = [it["rms_error"][0] for it in a.iterations]
    assert len(rms) == 3 and rms[0] > rms[1] > rms[2]
    last = a.trials[-1]
    imu_error = np.sqrt(np.mean((last.q_meas - last.x[:, 0:2]) ** 2))
    assert 1e-4 < imu_error < np.radians(1.0)  # the IMUs' own error: there, and small
    asked = []
    cut = simulate_loop(cfg, stop=lambda: asked.append(1) or len(asked) > 1)
    assert [it["k"] for it in cut.iterations] == [1]
