"""The compiled trial loop's force cut: it reads the force sensor before its low-pass, so a slow
filter on the law's measurement cannot hide the limit."""

import numpy as np

from rehab_ilc.io.config import load_config
from rehab_ilc.simulation.session import simulate


def test_a_slow_force_filter_does_not_hide_the_limit_from_the_cut():
    """A 1 Hz force filter (which the config refuses; built here past validation) reads a third
    of the true force: the trial is still cut where the unfiltered sensor passes the 20 N limit,
    and the true force (its log) stays at most 1 N above it (0.2 N sensor noise, one sample's
    rise), while the filtered force the law saw stays below 10 N."""
    cfg = load_config(
        preset="impedance",
        overrides=["simulation.iterations=3", "safety.max_contact_force=20", "simulation.keep_trials='all'"],
    )
    cfg = cfg.model_copy(update={"contact": cfg.contact.model_copy(update={"sensor_cutoff": 1.0})})
    result = simulate(cfg)
    assert [e["event"] for e in result.events].count("force_limit_stop") == 3
    for trial in result.trials:
        true = np.hypot(trial.force[:, 0], trial.force[:, 1])
        measured = np.hypot(trial.force_meas[:, 0], trial.force_meas[:, 1])
        assert np.nanmax(true) <= 20.0 + 1.0
        assert np.nanmax(measured) < 10.0  # what the law saw: the filter hid most of it
