"""simulate_batch gives every member the numbers simulate gives it alone."""

import numpy as np
import pytest

from rehab_ilc.io.config import load_config
from rehab_ilc.simulation.batch import simulate_batch
from rehab_ilc.simulation.session import simulate


def configs():
    base = ["simulation.iterations=6", "simulation.dt=1e-3", "simulation.keep_trials='all'"]
    return [
        load_config(preset="robust", overrides=base + ["noise.seed=3"]),
        load_config(preset="robust", overrides=base + ["arm.masses=[1.3,0.8]", "controller.kp=[10,9]"]),
        load_config(preset="paper", overrides=base + ["controller.kind=pid_ilc", "controller.gamma=[1,1,0.1,0.1,0.1]"]),
        load_config(preset="paper", overrides=base + ["controller.kind=pd", "controller.gamma=[1,1,0.1,0.1,0.1]"]),
        # diverges in trial 1: stopped, the others go on
        load_config(preset="paper", overrides=base + ["simulation.stability_check=off"]),
        load_config(preset="impedance", overrides=base),
        load_config(preset="impedance-pam", overrides=base),
    ]


@pytest.fixture(scope="module")
def pair():
    cfgs = configs()
    return cfgs, simulate_batch(cfgs, keep="all", chunk=3), [simulate(c) for c in cfgs]


def test_batch_metrics_equal_simulate(pair):
    cfgs, batch, alone = pair
    assert len(batch.sessions) == len(cfgs)
    for b, a in zip(batch.sessions, alone, strict=False):
        assert b.iterations == a.iterations
        assert b.diverged == a.diverged and b.diverged_at == a.diverged_at
        assert b.events == a.events
    assert alone[4].diverged and not alone[0].diverged


def test_batch_logs_equal_simulate(pair):
    _, batch, alone = pair
    for b, a in zip(batch.sessions, alone, strict=False):
        assert [t.k for t in b.trials] == [t.k for t in a.trials]
        for tb, ta in zip(b.trials, a.trials, strict=False):
            for name in ("x", "tau", "theta", "force", "e_meas"):
                np.testing.assert_array_equal(getattr(tb, name), getattr(ta, name), err_msg=name)


def test_batch_keeps_no_time_series_by_default_and_counts_steps():
    cfgs = configs()[:2]
    r = simulate_batch(cfgs)
    assert all(s.trials == [] for s in r.sessions)
    assert all(len(s.iterations) == 6 for s in r.sessions)
    assert r.control_steps == 2 * 6 * 1001
    assert r.metric("rms_error").shape == (2, 2)


def test_batch_refuses_mismatched_grids():
    a = load_config(preset="robust")
    b = load_config(preset="robust", overrides=["simulation.dt=5e-4"])
    with pytest.raises(ValueError, match="simulation.dt"):
        simulate_batch([a, b])


def compiled_configs():
    """Members for the compiled whole-session path (nothing kept, compiled Q-filters): every
    random input and stop the session knows."""
    base = ["simulation.iterations=5"]
    return [
        load_config(preset="robust", overrides=base + ["noise.seed=3", "noise.position_std=0.001"]),
        load_config(
            preset="robust",
            overrides=base
            + [
                "arm.masses=[1.3,0.8]",
                "controller.q_filter_edges=odd",
                "disturbance.nonrepeating_std=[0.2,0.1]",
                "disturbance.nonrepeating_cutoff=20",
            ],
        ),
        load_config(
            preset="paper",
            overrides=base + ["controller.kind=pid_ilc", "controller.gamma=[1,1,0.1,0.1,0.1]", "simulation.dt=1e-3"],
        ),
        load_config(
            preset="paper",
            overrides=base + ["simulation.stability_check=off", "simulation.dt=1e-3", "noise.position_std=1e-5"],
        ),  # diverges, with noise to replay
        load_config(preset="impedance", overrides=base + ["noise.seed=7"]),
        load_config(
            preset="impedance",
            overrides=base + ["patient.pulse_start=0.4", "patient.pulse_duration=0.3", "patient.pulse_torque=[40,20]"],
        ),
        load_config(preset="impedance-pam", overrides=base),
    ]


@pytest.mark.parametrize("block_bytes", [None, 1])
def test_compiled_sessions_equal_simulate(monkeypatch, block_bytes):
    """The whole-session compiled path (one call per block of trials; block_bytes=1 forces one
    trial per block) gives every member simulate's metrics, events and divergence, and keeps the
    log of a trial that diverged, as simulate does."""
    from rehab_ilc.simulation import batch as batch_mod

    if block_bytes is not None:
        monkeypatch.setattr(batch_mod, "_BLOCK_BYTES", block_bytes)
    cfgs = compiled_configs()
    batch = simulate_batch(cfgs, chunk=4)
    alone = [
        simulate(c.model_copy(update={"simulation": c.simulation.model_copy(update={"keep_trials": "none"})}))
        for c in cfgs
    ]
    assert any(e["event"] == "force_limit_stop" for e in alone[5].events)
    assert alone[3].diverged and alone[3].trials
    for b, a in zip(batch.sessions, alone, strict=False):
        assert b.iterations == a.iterations
        assert b.events == a.events
        assert b.diverged == a.diverged and b.diverged_at == a.diverged_at
        assert [t.k for t in b.trials] == [t.k for t in a.trials]
        for tb, ta in zip(b.trials, a.trials, strict=False):
            for name in ("x", "tau", "theta", "e_meas"):
                np.testing.assert_array_equal(getattr(tb, name), getattr(ta, name), err_msg=name)


def test_colored_noise_is_the_first_order_low_pass():
    """The non-repeating disturbance (one compiled function for simulate and the batch
    kernel) against the filter written out: y_0 = w_0, y_i = a y_{i-1} + sqrt(1 - a^2) w_i."""
    import math

    from rehab_ilc.simulation.kernel import colored_noise_into

    w = np.random.default_rng(2).standard_normal((500, 2))
    a, std = 0.9, (0.2, 0.05)
    y = w.copy()
    for i in range(1, 500):
        y[i] = a * y[i - 1] + math.sqrt(1 - a * a) * w[i]
    got = w.copy()
    colored_noise_into(got, a, *std)
    np.testing.assert_array_equal(got, y * np.array(std))
    white = w.copy()
    colored_noise_into(white, -1.0, *std)
    np.testing.assert_array_equal(white, w * np.array(std))
