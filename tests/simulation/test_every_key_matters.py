"""A config key that is silently ignored is a bug: each of these must change the outcome."""

import pytest

from rehab_ilc.io.config import load_config
from rehab_ilc.simulation.session import simulate

BASE = ["simulation.iterations=2", "simulation.dt=1e-3"]

CASES = [
    ("robust", "arm.masses=[1.2,1.0]"), ("robust", "arm.lengths=[0.55,0.5]"), ("robust", "arm.com=[0.2,0.25]"),
    ("robust", "arm.inertias=[0.12,0.1]"), ("robust", "arm.gravity=9.81"),
    ("robust", "trajectory.amplitude=[0.9,1.0]"), ("robust", "trajectory.frequency=0.5", "trajectory.duration=2.0"),
    ("robust", "trajectory.offset=[0.1,0.0]"), ("robust", "trajectory.phase=[0.1,1.5707963267948966]"),
    ("robust", "trajectory.duration=2.0"),
    ("robust", "controller.kp=[9,8]"), ("robust", "controller.kd=[8,9]"), ("robust", "controller.gamma=[9,10,0.5,0.5,1]"),
    ("robust", "controller.eps=0.06"), ("robust", "controller.forgetting=0.01"), ("robust", "controller.theta_bound=[60,60,40,10,0.5]"),
    ("robust", "controller.q_filter_cutoff=10.0"), ("robust", "controller.q_filter_order=3"),
    ("robust", "controller.q_filter_edges='gust'"), ("robust", "controller.regressor='gravity'", "controller.gamma=5.0", "controller.theta_bound=1.0"),
    ("robust", "simulation.substeps=2"), ("robust", "simulation.initial_error=[0.01,0]"),
    ("robust", "simulation.initial_velocity_error=[0,0.1]"),
    ("robust", "noise.position_quantum=1e-3"), ("robust", "noise.velocity_std=0.01"), ("robust", "noise.seed=5"),
    ("robust", "noise.position_std=1e-3"), ("robust", "noise.velocity_quantum=1e-2"),
    ("robust", "disturbance.repeating_amplitude=[0.3,0.1]"), ("robust", "disturbance.repeating_offset=[0.3,0.1]"),
    ("robust", "disturbance.nonrepeating_std=[0.1,0.1]"),
    ("pidilc", "controller.l_p=[10,10]"), ("pidilc", "controller.l_i=[5,5]"), ("pidilc", "controller.l_d=[3,3]"),
    ("pidilc", "controller.lookahead=false"), ("pid", "controller.ki=[1,1]"),
]

SCENARIOS = {
    "robust": ("robust", []),
    "pidilc": ("paper", ["controller.kind='pid_ilc'"]),
    "pid": ("paper", ["controller.kind='pid'", "controller.kp=[300,300]", "controller.kd=[10,10]"]),
}


@pytest.mark.parametrize("scenario, override", [(c[0], c[1:]) for c in CASES], ids=[c[1].split("=")[0] for c in CASES])
def test_key_changes_the_result(scenario, override):
    preset, extra = SCENARIOS[scenario]
    base = BASE + extra
    a = simulate(load_config(preset=preset, overrides=base))
    b = simulate(load_config(preset=preset, overrides=base + list(override)))
    assert a.iterations[-1]["rms_error"] != b.iterations[-1]["rms_error"], override


def test_dependent_keys_matter_in_their_context():
    base = BASE + ["disturbance.nonrepeating_std=[0.3,0.3]"]
    a = simulate(load_config(preset="robust", overrides=base))
    b = simulate(load_config(preset="robust", overrides=base + ["disturbance.nonrepeating_cutoff=5.0"]))
    assert a.iterations[-1]["rms_error"] != b.iterations[-1]["rms_error"]
    base = BASE + ["disturbance.repeating_amplitude=[0.3,0.3]"]
    for key in ("disturbance.repeating_frequency=2.0", "disturbance.repeating_phase=[1.0,0.0]"):
        a = simulate(load_config(preset="robust", overrides=base))
        b = simulate(load_config(preset="robust", overrides=base + [key]))
        assert a.iterations[-1]["rms_error"] != b.iterations[-1]["rms_error"], key
    # switching and projection change the law
    for key in ("controller.switching='sign'", "controller.projection=false"):
        a = simulate(load_config(preset="robust", overrides=["simulation.iterations=30"]))
        b = simulate(load_config(preset="robust", overrides=["simulation.iterations=30", key]))
        assert a.iterations[-1]["rms_error"] != b.iterations[-1]["rms_error"], key


def test_minimum_jerk_and_spline_sessions_run_and_learn():
    for extra in (["trajectory.kind='minimum_jerk'", "trajectory.start=[0.0,0.5]", "trajectory.goal=[0.8,1.2]"],
                  ["trajectory.kind='periodic_spline'", "trajectory.via_points=[[0,0.5],[0.6,1.0],[0.2,1.4],[-0.3,0.9]]",
                   "trajectory.duration=2.0"]):
        r = simulate(load_config(preset="robust", overrides=["simulation.iterations=20", "controller.q_filter_edges='gust'", *extra]))
        rms = [it["rms_error"][0] for it in r.iterations]
        assert not r.diverged and rms[-1] < rms[0] / 5, extra
