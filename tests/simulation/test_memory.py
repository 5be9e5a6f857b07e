"""The memory budget: estimated from the settings, refused before anything is allocated."""

import numpy as np
import pytest

from rehab_ilc.io.config import ConfigError, load_config
from rehab_ilc.simulation import memory
from rehab_ilc.simulation.batch import simulate_batch
from rehab_ilc.simulation.member import Member
from rehab_ilc.simulation.memory import check_memory, kept_trials, memory_budget, session_memory
from rehab_ilc.simulation.result import keep_trial
from rehab_ilc.simulation.session import simulate


@pytest.mark.parametrize("keep", ["all", "none", "ends", 1, 2, 3, 7, 10, 40, 41])
@pytest.mark.parametrize("iterations", [1, 2, 3, 10, 40, 41])
def test_kept_trials_counts_what_keep_trial_keeps(keep, iterations):
    assert kept_trials(keep, iterations) == sum(keep_trial(keep, k, iterations) for k in range(1, iterations + 1))


@pytest.mark.parametrize(
    "preset, overrides",
    [
        ("robust", ["simulation.keep_trials='all'"]),
        ("impedance-pam", ["simulation.keep_trials='ends'"]),
        ("paper", []),
    ],
)
def test_the_estimate_is_at_least_what_the_kept_trials_hold(preset, overrides):
    cfg = load_config(preset=preset, overrides=["simulation.iterations=3", *overrides])
    result = simulate(cfg)
    held = sum(a.nbytes for t in result.trials for a in vars(t).values() if isinstance(a, np.ndarray))
    assert held > 0
    # the kept trials, and results.nc's copy of them when it is written, within the estimate
    assert 2 * held <= session_memory(cfg) <= 4 * held + 2e7


def test_the_estimate_grows_with_the_settings_that_set_it():
    base = load_config(preset="robust", overrides=["simulation.iterations=20"])  # every 10th kept
    est = session_memory(base)
    for override in (
        "simulation.dt=5e-4",
        "trajectory.duration=2.0",
        "simulation.iterations=50",
        "simulation.keep_trials='all'",
    ):
        assert session_memory(load_config(preset="robust", overrides=["simulation.iterations=20", override])) > est, (
            override
        )
    assert session_memory(base, sessions=10) == 10 * est


def test_the_default_budget_is_half_the_ram_and_max_memory_sets_it():
    ram = memory.ram_bytes()
    assert ram is None or memory_budget(load_config()) == int(memory.RAM_FRACTION * ram)
    assert memory.RAM_FRACTION == 0.5
    assert memory_budget(load_config(overrides=["simulation.max_memory=123456789"])) == 123456789
    assert load_config(overrides=["simulation.max_memory=8e9"]).simulation.max_memory == 8_000_000_000
    with pytest.raises(ConfigError, match="simulation.max_memory"):
        load_config(overrides=["simulation.max_memory=0"])


def test_a_session_beyond_the_budget_is_refused_before_it_allocates(monkeypatch):
    """dt = 1 ns over a 1e6 s exercise: 1e15 samples a trial. Nothing of its size may be asked
    for: the trajectory is never built."""
    import rehab_ilc.simulation.member as member

    monkeypatch.setattr(member, "build_trajectory", lambda *a: pytest.fail("allocated"))
    cfg = load_config(overrides=["simulation.dt=1e-9", "trajectory.duration=1e6"])
    with pytest.raises(ConfigError) as info:
        simulate(cfg)
    msg = str(info.value)
    assert msg.startswith("simulation.max_memory: ") and "\n" not in msg
    for what in (
        "estimate of",
        "0.5 of this machine's RAM",
        "simulation.dt",
        "trajectory.duration",
        "simulation.iterations",
        "simulation.keep_trials",
    ):
        assert what in msg, what
    with pytest.raises(ConfigError, match="simulation.max_memory"):
        Member(cfg)


def test_a_batch_is_refused_when_its_chunk_does_not_fit():
    cfg = load_config(preset="robust", overrides=["simulation.iterations=2"])
    one = session_memory(
        cfg.model_copy(update={"simulation": cfg.simulation.model_copy(update={"keep_trials": "none"})})
    )
    tight = cfg.model_copy(update={"simulation": cfg.simulation.model_copy(update={"max_memory": 3 * one})})
    check_memory(tight)  # one session fits
    with pytest.raises(ConfigError, match=r"simulation.max_memory: 8 sessions held at once .*smaller chunk"):
        simulate_batch([tight] * 8, chunk=8)
    assert len(simulate_batch([tight] * 8, chunk=2).sessions) == 8


def test_the_real_time_session_is_checked_too():
    from rehab_ilc.realtime.device import SimulatedDevice
    from rehab_ilc.realtime.loop import RealtimeSession

    cfg = load_config(preset="impedance", overrides=["simulation.max_memory=1000"])
    with pytest.raises(ConfigError, match="simulation.max_memory"):
        RealtimeSession(cfg, SimulatedDevice(cfg), realtime=False, home=False)
