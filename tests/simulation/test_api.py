"""The Python API a notebook uses: configs changed in Python with validation, results as
named xarray data and matplotlib figures."""

import numpy as np
import pytest

from rehab_ilc.io.config import ConfigError, load_config
from rehab_ilc.simulation.batch import simulate_batch
from rehab_ilc.simulation.session import simulate


@pytest.fixture(scope="module")
def pam():
    return simulate(load_config(preset="impedance-pam").replace(**{"simulation.iterations": 3}))


def test_replace_returns_a_new_validated_config_and_names_a_bad_field():
    cfg = load_config(preset="robust")
    new = cfg.replace(**{"simulation.dt": 2e-3, "controller.kp": [10, 10]}, noise={"seed": 4})
    assert new.simulation.dt == 2e-3 and new.controller.kp == [10.0, 10.0] and new.noise.seed == 4
    assert new.noise.position_quantum == cfg.noise.position_quantum  # the rest of the section kept
    assert cfg.simulation.dt == 1e-3 and cfg.controller.kp == [8.0, 8.0]  # the original unchanged
    with pytest.raises(ConfigError, match=r"^controller\.kp\.1: Input should be greater than 0, got -1"):
        cfg.replace(**{"controller.kp": [1, -1]})
    with pytest.raises(ConfigError, match=r"^controller\.bogus: unknown key"):
        cfg.replace(**{"controller.bogus": 1})
    with pytest.raises(ConfigError, match="controller.kind"):
        cfg.replace(**{"controller.kind": "combined"})  # a cross-field check: needs a patient
    assert cfg.replace(**{"controller.q_filter_cutoff": None}).controller.q_filter_cutoff is None


def test_metrics_hold_every_per_trial_metric_by_trial_and_joint(pam):
    m = pam.metrics
    assert list(m.k.values) == [1, 2, 3]
    for it in pam.iterations:
        for name, v in it.items():
            if name != "k":
                np.testing.assert_array_equal(m[name].sel(k=it["k"]).values, v)
    assert m.rms_error.dims == ("k", "joint") and m.rms_contact_force.dims == ("k", "axis")
    assert m.rms_error.attrs["units"] == "rad" and m.max_pressure.attrs["units"] == "bar"


def test_trial_k_is_that_trials_time_series_named(pam):
    tr = pam.trial(2)
    log = pam.trials[1]
    assert tr.attrs["trial"] == 2 and log.k == 2
    np.testing.assert_array_equal(tr.q.values, log.q)
    np.testing.assert_array_equal(tr.e.values, pam.trajectory.q - log.q)
    np.testing.assert_array_equal(tr.pressure.values, log.pressure)
    assert tr.q.attrs["units"] == "rad" and tr.tau.attrs["units"] == "N m" and tr.time.values[-1] == pytest.approx(1.0)
    with pytest.raises(KeyError, match="ran trials 1 to 3"):
        pam.trial(9)
    kept = simulate(load_config(preset="robust", overrides=["simulation.iterations=4", "simulation.keep_trials=ends"]))
    with pytest.raises(KeyError, match=r"not kept \(simulation.keep_trials = 'ends'\); kept: \[1, 4\]"):
        kept.trial(2)


def test_plot_returns_the_figures_the_cli_writes(pam, tmp_path):
    from matplotlib.figure import Figure

    from rehab_ilc.analysis.figures import figure_names, interaction_figures, session_figures

    names = figure_names(pam)
    assert names == [
        "fig5_angles",
        "fig6_position_convergence",
        "fig7_velocity_errors",
        "fig8_velocity_convergence",
        "energy",
        "fig11_contact_force",
        "impedance_residual",
        "pressures",
    ]
    written = sorted(p.stem for p in session_figures(pam, tmp_path) + interaction_figures(pam, tmp_path))
    assert written == sorted(names)
    fig = pam.plot("fig6_position_convergence")
    assert isinstance(fig, Figure) and len(fig.axes) == 2
    assert fig.axes[0].get_title().startswith("joint 1") and fig._suptitle.get_text().startswith("Figure 6")
    line = fig.axes[0].get_lines()[1]  # RMS per trial, in degrees
    np.testing.assert_allclose(line.get_ydata(), np.degrees(pam.metrics.rms_error.sel(joint=1).values))
    with pytest.raises(ValueError, match="available: fig5_angles"):
        pam.plot("fig99")
    robust = simulate(load_config(preset="robust", overrides=["simulation.iterations=2"]))
    with pytest.raises(ValueError, match="pressures"):
        robust.plot("pressures")  # no muscles


def test_batch_metrics_have_members_with_their_parameters():
    base = load_config(preset="robust").replace(**{"simulation.iterations": 3})
    cfgs = [base.replace(**{"noise.seed": s, "arm.masses": [1.0 + 0.1 * s, 1.0]}) for s in range(3)]
    b = simulate_batch(cfgs)
    m = b.metrics
    assert m.rms_error.dims == ("member", "k", "joint") and m.sizes["member"] == 3
    assert list(m["noise.seed"].values) == [0, 1, 2] and tuple(m["arm.masses"].values[2]) == (1.2, 1.0)
    assert "simulation.iterations" not in m.coords  # the same for every member
    for i, s in enumerate(b.sessions):
        np.testing.assert_array_equal(m.rms_error.sel(member=i).values, s.metrics.rms_error.values)
    assert list(m.status.values) == ["ok"] * 3


@pytest.mark.parametrize("keep", ["bogus", 0, -3, 1.5])
def test_a_batch_refuses_a_keep_that_is_no_keep_trials(keep):
    with pytest.raises(ConfigError, match=r"^keep: one of 'all', 'none', 'ends' or an integer >= 1"):
        simulate_batch([load_config(preset="robust")], keep=keep)


def test_batch_metrics_are_the_members_datasets_stacked():
    """``BatchResult.metrics``, filled array by array, is what xarray gives when it stacks each
    member's own ``metrics`` along ``member``: members that diverged early, were cut by the
    force limit or have a patient and muscles, with units and NaN where a trial is missing."""
    import xarray as xr

    from rehab_ilc.simulation.datasets import batch_metrics_dataset

    base = ["simulation.iterations=4"]
    cfgs = [
        load_config(preset="impedance", overrides=base + ["noise.seed=7"]),
        load_config(
            preset="impedance",
            overrides=base + ["patient.pulse_start=0.4", "patient.pulse_duration=0.3", "patient.pulse_torque=[40,20]"],
        ),
        load_config(preset="impedance-pam", overrides=base),
    ]
    runs = [simulate_batch(cfgs).sessions]
    paper = load_config(preset="paper", overrides=["simulation.iterations=4", "simulation.dt=1e-3"])
    ok = paper.replace(**{"controller.kind": "pid_ilc", "controller.gamma": [1, 1, 0.1, 0.1, 0.1]})
    runs.append(simulate_batch([ok, paper.replace(**{"simulation.stability_check": "off"})]).sessions)
    assert runs[1][1].diverged and len(runs[1][1].iterations) < 4
    assert any("cut_at" in it for it in runs[0][1].iterations)
    for sessions in runs:
        per = [s.metrics.expand_dims(member=[i]) for i, s in enumerate(sessions)]
        ref = xr.concat(per, dim="member", join="outer", combine_attrs="drop_conflicts", data_vars="all")
        got = batch_metrics_dataset(sessions)
        xr.testing.assert_identical(got, ref.transpose(*got.dims).astype({n: got[n].dtype for n in got.data_vars}))
        assert got.energy.dtype == float and got.rms_error.attrs["units"] == "rad"
    assert batch_metrics_dataset(runs[0]).energy_non_increasing.dtype == bool
