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


def _vary_members():
    """Six members from one impedance config: seeds, two patients' pulses (force cuts in one)
    and a trial-to-trial stiffness change, so that each member's own stream and factors matter."""
    base = load_config(
        preset="impedance",
        overrides=["simulation.iterations=4", "patient.variation='jump'", "patient.variation_fraction=0.2"],
    )
    vary = {
        "noise.seed": [5, 6, 7, 5, 8, 9],
        "patient.pulse_torque": [[0, 0], [0, 0], [40, 20], [40, 20], [0, 0], [40, 20]],
        "patient.pulse_start": [0.4] * 6,
        "patient.pulse_duration": [0.3] * 6,
    }
    return base, vary


@pytest.mark.parametrize("key", ["simulation.dt", "simulation.iterations", "trajectory.duration"])
def test_a_key_that_fixes_the_batchs_shape_cannot_vary(key):
    from rehab_ilc.io.config import ConfigError

    base = load_config(preset="robust")
    values = {"simulation.dt": [1e-3, 5e-4], "simulation.iterations": [2, 3], "trajectory.duration": [1.0, 2.0]}[key]
    with pytest.raises(ConfigError, match=rf"^vary: {key}: cannot vary within a batch .*run one batch per value$"):
        simulate_batch(base, vary={key: values})
    with pytest.raises(ConfigError, match=rf"^{key}: every member of a batch needs the same value"):
        simulate_batch([base.replace(**{key: v}) for v in values])


def test_vary_gives_the_numbers_of_a_config_per_member():
    """One config and the values that vary: every member's config, metrics, events and logs are
    those of the same member given as its own validated config (and so simulate's)."""
    base, vary = _vary_members()
    listed = [base.replace(**{key: values[i] for key, values in vary.items()}) for i in range(6)]
    by_vary = simulate_batch(base, vary=vary, keep="ends")
    by_list = simulate_batch(listed, keep="ends")
    assert any(e["event"] == "force_limit_stop" for s in by_list.sessions for e in s.events)
    assert len({tuple(s.iterations[-1]["rms_error"]) for s in by_list.sessions}) == 6  # all differ
    for v, c in zip(by_vary.sessions, by_list.sessions, strict=True):
        assert v.config == c.config
        assert v.iterations == c.iterations and v.events == c.events
        assert [t.k for t in v.trials] == [t.k for t in c.trials] == [1, 4]
        for tv, tc in zip(v.trials, c.trials, strict=True):
            np.testing.assert_array_equal(tv.x, tc.x)
    assert by_vary.control_steps == by_list.control_steps
    # members alike but for the seed share their set-up: one stability check per pulse
    reports = {id(s.stability) for s in by_vary.sessions}
    assert len(reports) == 2
    alone = simulate(listed[2].replace(**{"simulation.keep_trials": "ends"}))
    assert alone.iterations == by_vary.sessions[2].iterations


def test_vary_refuses_bad_values_naming_the_key_and_the_member():
    from rehab_ilc.io.config import ConfigError

    base = load_config(preset="paper")
    with pytest.raises(ConfigError, match=r"noise\.seed: input should be greater than or equal to 0 \(member 1\)"):
        simulate_batch(base, vary={"noise.seed": [1, -2]})
    with pytest.raises(ConfigError, match=r"noise\.seed: .*integer.*\(member 2\), got 2\.5"):
        simulate_batch(base, vary={"noise.seed": [1, 2, 2.5]})
    with pytest.raises(ConfigError, match=r"vary: every key needs one value per member"):
        simulate_batch(base, vary={"noise.seed": [1, 2], "arm.masses": [[1, 1]]})
    with pytest.raises(ConfigError, match=r"arm\.masses.*greater than 0.*\(vary, member 1\)"):
        simulate_batch(base, vary={"arm.masses": [[1, 1], [1, -1]]})
    with pytest.raises(ConfigError, match=r"arm\.bogus: unknown key"):
        simulate_batch(base, vary={"arm.bogus": [1]})
    with pytest.raises(ConfigError, match=r"vary: simulation\.dt: cannot vary within a batch"):
        simulate_batch(base, vary={"simulation.dt": [1e-3, 5e-4]})
    with pytest.raises(TypeError, match="one base Config"):
        simulate_batch([base], vary={"noise.seed": [1]})


def test_vary_takes_numpy_values():
    base = load_config(preset="paper", overrides=["simulation.iterations=2"])
    a = simulate_batch(base, vary={"noise.seed": np.arange(3), "controller.kp": np.array([[8.0, 8.0]] * 3)})
    b = simulate_batch(base, vary={"noise.seed": [0, 1, 2]})
    assert [s.config for s in a.sessions] == [s.config for s in b.sessions]
    assert [s.iterations for s in a.sessions] == [s.iterations for s in b.sessions]


def test_the_default_chunk_fits_a_quarter_of_the_memory_budget():
    from rehab_ilc.simulation.batch import _chunk_size
    from rehab_ilc.simulation.memory import session_memory

    cfg = load_config(preset="paper")
    need = session_memory(cfg)
    tight = cfg.replace(**{"simulation.max_memory": 4 * 3 * need + 1})
    roomy = cfg.replace(**{"simulation.max_memory": 10**15})
    assert _chunk_size([tight], 100, None) == 3
    assert _chunk_size([roomy, tight], 100, None) == 3  # the member that needs the most
    assert _chunk_size([roomy], 100, None) == 100
    assert _chunk_size([roomy], 5000, None) == 1024
    assert _chunk_size([tight], 100, 7) == 7


def test_metrics_are_built_once_when_first_read_and_in_order_with_later_events():
    """A batch's per-trial metrics and events wait in the summary arrays until read; reading them
    again gives the same lists, and an event added afterwards comes after them."""
    cfgs = compiled_configs()[4:6]
    batch = simulate_batch(cfgs)
    s = batch.sessions[1]
    assert s._pending and not s._iterations
    first = s.iterations
    assert not s._pending and s.iterations is first and len(first) == 5
    assert [it["k"] for it in first] == [1, 2, 3, 4, 5]
    n = len(s.events)
    s.events.append({"trial": 6, "event": "later"})
    assert s.events[n]["event"] == "later" and len(s.events) == n + 1
