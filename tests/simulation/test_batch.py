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
    for b, a in zip(batch.sessions, alone):
        assert b.iterations == a.iterations
        assert b.diverged == a.diverged and b.diverged_at == a.diverged_at
        assert b.events == a.events
    assert alone[4].diverged and not alone[0].diverged


def test_batch_logs_equal_simulate(pair):
    _, batch, alone = pair
    for b, a in zip(batch.sessions, alone):
        assert [t.k for t in b.trials] == [t.k for t in a.trials]
        for tb, ta in zip(b.trials, a.trials):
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
