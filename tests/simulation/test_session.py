"""Sessions: the paper's numbers, the robust preset's bar, divergence handling, determinism."""

import numpy as np
import pytest

from rehab_ilc.control.stability import StabilityError
from rehab_ilc.io.config import load_config
from rehab_ilc.simulation.session import simulate


@pytest.fixture(scope="module")
def paper():
    return simulate(load_config(preset="paper"))


@pytest.fixture(scope="module")
def robust():
    return simulate(load_config(preset="robust"))


def deg(x):
    return np.degrees(np.asarray(x))


def test_paper_reproduces_reading_md_peak_errors(paper):
    """docs/decisions.md: joint-1 peak errors about 4.23, 1.08, 0.41, 0.17, 0.15 deg."""
    peaks = deg([it["max_error"][0] for it in paper.iterations])
    np.testing.assert_allclose(peaks, [4.23, 1.08, 0.41, 0.17, 0.15], atol=0.006)
    assert peaks[0] / peaks[-1] > 25  # "falls about 25x in 5 trials"
    assert not paper.diverged


def test_paper_errors_decrease_every_trial(paper):
    rms = np.array([it["rms_error"] for it in paper.iterations])
    assert np.all(np.diff(rms[:, 0]) < 0)
    rmsv = np.array([it["rms_velocity_error"] for it in paper.iterations])
    assert rmsv[-1, 0] < rmsv[0, 0] / 10


def test_paper_first_trial_starts_on_the_desired_state(paper):
    tr = paper.trials[0]
    np.testing.assert_array_equal(tr.q[0], paper.trajectory.q[0])
    np.testing.assert_array_equal(tr.qd[0], paper.trajectory.qd[0])
    assert tr.q.shape == (10001, 2)


def test_paper_faithful_sign_estimate_only_grows(paper):
    """docs/decisions.md: the sgn column estimate beta(t) only ever grows from trial to trial (its update is Gamma |e'| >= 0)."""
    beta = np.array([tr.theta[:, -1] for tr in paper.trials])
    assert np.all(np.diff(beta, axis=0) >= -1e-12)


def test_theta_update_is_eq5(paper):
    """theta_k(t) - theta_{k-1}(t) = Gamma phi^T e'_k(t), recomputed here from the logs."""
    from rehab_ilc.control.laws import REGRESSORS, regressor_series

    tr0, tr1 = paper.trials[0], paper.trials[1]
    n = tr1.q.shape[0]
    psi = np.zeros((n, 2, 4))
    regressor_series(REGRESSORS["paper"][0], tr1.q, tr1.qd, psi)
    phi = np.concatenate([psi, np.sign(tr1.ed_meas)[:, :, None]], axis=2)
    expected = tr0.theta + 15.0 * np.einsum("tja,tj->ta", phi, tr1.ed_meas)
    np.testing.assert_allclose(tr1.theta, expected, rtol=1e-12, atol=1e-12)
    tau = 8 * tr1.e_meas + 8 * tr1.ed_meas + np.einsum("tja,ta->tj", phi, tr1.theta)
    np.testing.assert_allclose(tr1.tau, tau, rtol=1e-12, atol=1e-10)


def test_robust_meets_its_bar(robust):
    rms = deg([it["rms_error"] for it in robust.iterations])
    assert len(rms) == 200 and not robust.diverged
    assert rms[49:].max() <= 0.2, rms[49:].max(axis=0)
    best = np.minimum.accumulate(rms, axis=0)
    assert (rms / best).max() <= 1.5
    # and with margin: what the README states
    assert rms[49:, 0].max() < 0.1


@pytest.mark.parametrize("seed", [2, 3])
def test_robust_meets_its_bar_for_other_noise_seeds(seed):
    r = simulate(load_config(preset="robust", overrides=[f"noise.seed={seed}"]))
    rms = deg([it["rms_error"] for it in r.iterations])
    assert rms[49:].max() <= 0.2
    assert (rms / np.minimum.accumulate(rms, axis=0)).max() <= 1.5


def test_faithful_law_refused_at_1ms():
    with pytest.raises(StabilityError, match=r"simulation\.dt = 0\.001"):
        simulate(load_config(preset="paper", overrides=["simulation.dt=1e-3"]))


def test_divergence_stops_cleanly_and_keeps_completed_trials():
    """Faithful law at 1 ms with the check turned into a warning: it blows up inside trial 1."""
    cfg = load_config(preset="paper", overrides=["simulation.dt=1e-3", "simulation.stability_check='warn'"])
    with pytest.warns(RuntimeWarning, match="cannot carry"):
        r = simulate(cfg)
    assert r.diverged
    d = r.diverged_at
    assert d["trial"] == 1 and 0 < d["time"] < 1.0 and d["joint"] in (1, 2)
    assert r.iterations == []
    partial = r.trials[0]
    assert not partial.completed
    assert np.isfinite(partial.q[: d["sample"]]).all()


def test_divergence_after_some_trials_keeps_them():
    # PID-ILC with a learning gain far too large for the weak PD loop diverges in trial 2
    cfg = load_config(
        preset="paper",
        overrides=[
            "controller.kind='pid_ilc'",
            "controller.l_p=[100,100]",
            "controller.l_d=[20,20]",
            "simulation.dt=1e-3",
            "simulation.iterations=10",
        ],
    )
    r = simulate(cfg)
    assert r.diverged and r.diverged_at["trial"] >= 2
    assert len(r.iterations) == r.diverged_at["trial"] - 1
    assert all(t.completed for t in r.trials[:-1]) and not r.trials[-1].completed
    ds = r.to_dataset()
    assert ds.sizes["trial"] == r.diverged_at["trial"]
    assert ds["completed"].values.tolist()[-1] == 0


def test_pid_ilc_converges():
    cfg = load_config(
        preset="paper", overrides=["controller.kind='pid_ilc'", "simulation.dt=1e-3", "simulation.iterations=30"]
    )
    r = simulate(cfg)
    rms = deg([it["rms_error"][0] for it in r.iterations])
    assert rms[-1] < rms[0] / 50
    assert np.all(np.diff(rms) < 0)


def test_pid_ilc_update_law_from_logs():
    from rehab_ilc.control.learning import cumulative_integral

    cfg = load_config(
        preset="paper",
        overrides=[
            "controller.kind='pid_ilc'",
            "controller.l_i=[3,4]",
            "simulation.dt=1e-3",
            "simulation.iterations=2",
        ],
    )
    r = simulate(cfg)
    tr0, tr1 = r.trials
    de = 20 * tr0.e_meas + np.array([3, 4]) * cumulative_integral(tr0.e_meas, 1e-3) + 5 * tr0.ed_meas
    expected = np.concatenate([de[1:], de[-1:]])  # one-sample look-ahead
    np.testing.assert_allclose(tr1.u_ff, expected, rtol=1e-12)


def test_pd_is_not_learning():
    r = simulate(
        load_config(preset="paper", overrides=["controller.kind='pd'", "simulation.dt=1e-3", "simulation.iterations=3"])
    )
    e = [it["rms_error"] for it in r.iterations]
    assert e[0] == e[1] == e[2]


def test_seeded_noise_is_reproducible_and_seed_matters():
    over = ["simulation.iterations=3"]
    a = simulate(load_config(preset="robust", overrides=over))
    b = simulate(load_config(preset="robust", overrides=over))
    c = simulate(load_config(preset="robust", overrides=over + ["noise.seed=7"]))
    assert a.iterations == b.iterations
    assert a.iterations != c.iterations


def test_metrics_use_true_not_measured_errors(robust):
    tr = robust.trials[-1]
    e_true = robust.trajectory.q - tr.q
    assert not np.allclose(e_true, tr.e_meas)  # quantisation is visible in the measurement
    np.testing.assert_allclose(robust.iterations[-1]["rms_error"], np.sqrt(np.mean(e_true**2, axis=0)))


def test_initial_state_error_and_disturbances_are_applied():
    cfg = load_config(
        preset="paper",
        overrides=[
            "simulation.initial_error=[0.01,-0.02]",
            "simulation.iterations=2",
            "disturbance.repeating_amplitude=[0.5,0.2]",
            "disturbance.nonrepeating_std=[0.1,0.1]",
        ],
    )
    r = simulate(cfg)
    np.testing.assert_allclose(r.trials[0].q[0] - r.trajectory.q[0], [0.01, -0.02])
    np.testing.assert_allclose(r.trials[1].q[0] - r.trajectory.q[0], [0.01, -0.02])
    clean = simulate(
        load_config(preset="paper", overrides=["simulation.initial_error=[0.01,-0.02]", "simulation.iterations=2"])
    )
    assert r.iterations[0]["rms_error"] != clean.iterations[0]["rms_error"]


def test_substeps_converge_to_the_same_trajectory():
    """Fixed-step RK4 with the torque held: more substeps change the answer only at RK4's error level."""
    base = [
        "simulation.iterations=1",
        "simulation.dt=1e-3",
        "controller.kind='pd'",
        "controller.kp=[300,300]",
        "controller.kd=[10,10]",
    ]
    r1 = simulate(load_config(preset="paper", overrides=base + ["simulation.substeps=1"]))
    r8 = simulate(load_config(preset="paper", overrides=base + ["simulation.substeps=8"]))
    assert not r1.diverged and not r8.diverged
    assert np.abs(r1.trials[0].q - r8.trials[0].q).max() < 1e-8


def test_robust_energy_decreases_while_learning(robust):
    """Eq. 13: W_k <= W_{k-1}. With projection and forgetting the proof no longer applies exactly,
    but while the error is far above the noise floor the energy must still fall every trial."""
    w = [it["energy"] for it in robust.iterations[:15]]
    assert all(b < a for a, b in zip(w, w[1:], strict=False)), w
    assert all(it["energy_non_increasing"] for it in robust.iterations[1:15])


def test_paper_energy_parts(paper):
    """Faithful law: the xi part of theta~ (the first three regressor columns) shrinks every trial,
    while the beta part grows (its estimate only grows): why W_k is not monotone in the paper."""
    from rehab_ilc.analysis.metrics import reference_theta

    theta_ref = reference_theta(paper.config.arm_model(), paper.trajectory, "paper", 15.0 * np.eye(5))
    parts = np.array(
        [[np.trapezoid((theta_ref[:, a] - tr.theta[:, a]) ** 2, dx=1e-4) / 30 for a in range(5)] for tr in paper.trials]
    )
    assert np.all(np.diff(parts[:, :3], axis=0) < 0)
    assert np.all(np.diff(parts[:, 4]) > 0)
    assert paper.iterations[1]["energy"] < paper.iterations[0]["energy"]


@pytest.mark.parametrize("keep, logged", [("ends", [1, 40]), (10, [1, 10, 20, 30, 40]), ("none", [])])
def test_keep_trials_keeps_logs_only_where_asked_and_metrics_everywhere(keep, logged):
    over = ["simulation.iterations=40"]
    full = simulate(load_config(preset="robust", overrides=over + ["simulation.keep_trials='all'"]))
    some = simulate(
        load_config(
            preset="robust",
            overrides=over
            + [f"simulation.keep_trials={keep!r}" if isinstance(keep, str) else f"simulation.keep_trials={keep}"],
        )
    )
    assert [t.k for t in some.trials] == logged
    assert some.iterations == full.iterations
    for t in some.trials:
        np.testing.assert_array_equal(t.x, full.trials[t.k - 1].x)
    ds = some.to_dataset()
    assert ds.sizes["k"] == 40 and ds.sizes.get("trial", 0) == len(logged)


def test_an_unstable_config_warns_every_session_that_runs_it():
    """The stability report is computed once per distinct config sections (the members of a
    batch share it through their Setup), but the warning (or the error) is given to every
    session, not just the first."""
    import warnings

    from rehab_ilc.simulation.member import Member, Setup

    cfg = load_config(
        preset="paper", overrides=["simulation.dt=1e-3", "simulation.stability_check='warn'", "simulation.iterations=1"]
    )
    shared = Setup()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        members = [Member(cfg, shared) for _ in range(3)]
    assert members[0].report is members[2].report  # computed once
    assert sum("cannot carry" in str(w.message) for w in caught) == 3


def test_summary_says_whether_the_session_was_interrupted():
    result = simulate(load_config(preset="robust", overrides=["simulation.iterations=1"]))
    assert result.interrupted is None
    s = result.summary()
    assert s["interrupted"] is False and s["interrupted_reason"] is None
    result.interrupted = "SIGTERM: the arm was vented and the session ended"
    s = result.summary()
    assert s["interrupted"] is True and s["interrupted_reason"] == "SIGTERM: the arm was vented and the session ended"


def test_the_q_filter_edges_follow_the_exercise_so_a_preset_carries_to_a_reach():
    """``q_filter_edges = "auto"``: periodic edges for the presets' closed exercise (their
    numbers are the golden ones), Gustafsson's for a minimum-jerk reach, which then runs and
    learns with the preset as it is; an explicit "periodic" on a reach is still refused."""
    from rehab_ilc.io.config import ConfigError
    from rehab_ilc.simulation.member import Member

    assert Member(load_config(preset="robust")).q_filter.edges == "periodic"
    reach = ["trajectory.kind='minimum_jerk'", "simulation.iterations=20"]
    cfg = load_config(preset="robust", overrides=reach)
    assert Member(cfg).q_filter.edges == "gust"
    r = simulate(cfg)
    rms = [it["rms_error"][0] for it in r.iterations]
    assert not r.diverged and rms[-1] < rms[0] / 5, rms
    with pytest.raises(ConfigError, match='controller.q_filter_edges: "periodic" needs a trajectory that ends where'):
        simulate(load_config(preset="robust", overrides=reach + ["controller.q_filter_edges=periodic"]))
    # a sinusoid of 1.5 periods ends where it did not start: gust
    assert Member(load_config(preset="robust", overrides=["trajectory.duration=1.5"])).q_filter.edges == "gust"
