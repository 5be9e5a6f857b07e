"""Configuration: precedence, --set parsing, and errors that name the field."""

import pytest

from rehab_ilc.io.config import ConfigError, load_config, parse_set, validate


def test_defaults_are_the_paper():
    cfg = validate({})
    p = load_config(preset="paper")
    assert cfg.arm == p.arm and cfg.controller == p.controller and cfg.simulation == p.simulation


def test_precedence_preset_file_set(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[arm]\nmasses = [2.0, 3.0]\n[simulation]\niterations = 7\n")
    cfg = load_config(f, "robust", ["simulation.iterations=9"])
    assert cfg.arm.masses == [2.0, 3.0]
    assert cfg.simulation.iterations == 9
    assert cfg.simulation.dt == 1e-3  # from the preset
    assert cfg.preset == "robust"


def test_parse_set_takes_toml_values():
    assert parse_set("arm.masses=[1.6,1.2]") == {"arm": {"masses": [1.6, 1.2]}}
    assert parse_set("controller.kind=pd") == {"controller": {"kind": "pd"}}
    assert parse_set("controller.projection=true") == {"controller": {"projection": True}}
    # none is a word like any other: TOML has no null
    assert parse_set("controller.q_filter_cutoff=none") == {"controller": {"q_filter_cutoff": "none"}}
    assert parse_set("simulation.keep_trials=None") == {"simulation": {"keep_trials": "None"}}
    with pytest.raises(ConfigError, match="--set"):
        parse_set("arm.masses")


def test_set_none_is_the_word_none():
    assert load_config(preset="robust", overrides=["simulation.keep_trials=none"]).simulation.keep_trials == "none"
    assert load_config(overrides=["patient.variation=none"]).patient.variation == "none"


def test_set_none_on_an_optional_key_says_to_unset_it():
    with pytest.raises(ConfigError) as info:
        load_config(preset="robust", overrides=["controller.q_filter_cutoff=none"])
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith("controller.q_filter_cutoff: ")
    assert "got 'none'" in msg and "--unset controller.q_filter_cutoff" in msg


def test_unset_turns_an_optional_feature_off_and_resets_others(tmp_path):
    assert load_config(preset="robust").controller.q_filter_cutoff == 15.0
    assert load_config(preset="robust", unset=["controller.q_filter_cutoff"]).controller.q_filter_cutoff is None
    assert load_config(preset="robust", unset=["simulation.dt"]).simulation.dt == 1e-4
    # what a file sets too, and a whole section
    f = tmp_path / "c.toml"
    f.write_text("[simulation]\niterations = 7\nkeep_trials = 2\n")
    cfg = load_config(f, "robust", unset=["simulation.iterations"])
    assert cfg.simulation.iterations == 5 and cfg.simulation.keep_trials == 2
    assert load_config(f, "robust", unset=["simulation"]).simulation == validate({}).simulation


@pytest.mark.parametrize(
    "key, shown",
    [
        ("simulation.bogus", "must name a key of simulation (dt, "),
        ("colour", "must name a key of the configuration (preset, arm, "),
        ("arm.masses.0", "must name a key of arm.masses (no keys below it)"),
    ],
)
def test_unset_refuses_unknown_keys(key, shown):
    with pytest.raises(ConfigError) as info:
        load_config(unset=[key])
    assert str(info.value).startswith(f"--unset: {shown}") and str(info.value).endswith(f"got {key!r}")


def test_unset_and_set_of_one_key_are_refused():
    with pytest.raises(ConfigError, match=r"--unset: must not name a key that --set also gives, got 'arm.masses'"):
        load_config(overrides=["arm.masses=[1,1]"], unset=["arm.masses"])


@pytest.mark.parametrize(
    "override, field",
    [
        ("arm.masses=[-1.0,1.0]", "arm.masses.0"),
        ("arm.lengths=[0.5]", "arm.lengths"),
        ("controller.kp=[8,0]", "controller.kp.1"),
        ("controller.kd=[-8,8]", "controller.kd.0"),
        ("simulation.dt=0", "simulation.dt"),
        ("simulation.dt=-1e-3", "simulation.dt"),
        ("simulation.substeps=0", "simulation.substeps"),
        ("noise.position_std=-0.1", "noise.position_std"),
        ("controller.switching='tanh'", "controller.switching"),
        ("controller.kind='mpc'", "controller.kind"),
        ("controller.forgetting=1.0", "controller.forgetting"),
        ("controller.gamma=[1,2,3]", "controller.gamma"),
        ("controller.gamma=[[1,2],[2,1]]", "controller.gamma"),
        ("controller.q_filter_cutoff=600", "controller.q_filter_cutoff"),
        ("arm.mass=[1,1]", "arm.mass"),
        ("colour.red=1", "colour"),
        ("trajectory.kind='periodic_spline'", "trajectory.via_points"),
    ],
)
def test_bad_values_name_the_field(override, field):
    with pytest.raises(ConfigError) as info:
        load_config(preset="robust" if "q_filter" in override else None, overrides=[override])
    assert field in str(info.value)


def test_unknown_key_message():
    with pytest.raises(ConfigError, match=r"simulation\.iteration: unknown key"):
        load_config(overrides=["simulation.iteration=5"])


def test_bad_ranges_are_stated():
    with pytest.raises(ConfigError, match="greater than 0"):
        load_config(overrides=["simulation.dt=0"])


def test_unknown_preset_lists_the_available_ones():
    with pytest.raises(ConfigError, match="paper, robust"):
        load_config(preset="nope")
    # named as the parameter (no command-line flag in a Python error), with the near miss
    with pytest.raises(ConfigError, match=r"^preset: unknown preset 'Paper' \(did you mean 'paper'\?\); available: "):
        load_config(preset="Paper")


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[arm\nmasses = 1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_config_is_frozen():
    from pydantic import ValidationError

    cfg = validate({})
    with pytest.raises(ValidationError, match="frozen"):
        cfg.simulation.dt = 1.0
    assert cfg.simulation.dt == 1e-4


def test_resolved_config_round_trips_through_toml(tmp_path):
    from rehab_ilc.io.results import config_toml

    cfg = load_config(preset="robust", overrides=["arm.masses=[1.6,1.2]"])
    f = tmp_path / "config.toml"
    f.write_text(config_toml(cfg))
    again = load_config(f)
    assert again == cfg


def test_thousands_of_bad_entries_are_one_short_line():
    with pytest.raises(ConfigError) as err:
        load_config(overrides=["controller.gamma=[" + ",".join(["-1"] * 5000) + "]"])
    msg = str(err.value)
    assert msg.startswith("controller.gamma") and msg.endswith(" more") and len(msg) < 1000, msg[:1000]


@pytest.mark.parametrize(
    "overrides, message",
    [
        # a 1 Hz force filter lags a force rising at the exercise's pace by 160 ms
        (
            ["contact.sensor_cutoff=1"],
            "contact.sensor_cutoff: must be 0 (the raw sensor) or at least 10 Hz (the larger of 10 Hz and 10 x the "
            "exercise's highest frequency 1 Hz",
        ),
        (["contact.sensor_cutoff=0.01"], "contact.sensor_cutoff: must be 0 (the raw sensor) or at least 10 Hz"),
        # an exercise at 3 Hz needs 30 Hz
        (["trajectory.frequency=3", "contact.sensor_cutoff=20"], "or at least 30 Hz"),
        (
            ["patient.voluntary_amplitude=[1,0]", "patient.voluntary_frequency=4", "contact.sensor_cutoff=20"],
            "or at least 40 Hz",
        ),
        (
            ["noise.position_quantum=4"],
            "noise.position_quantum: must be at most 0.1 rad (2% of the narrowest joint range of "
            "safety.joint_min/joint_max, 5 rad), got 4",
        ),
        (
            ["noise.velocity_quantum=30", "safety.max_velocity=4"],
            "noise.velocity_quantum: must be at most 0.08 rad/s (2% of safety.max_velocity = 4 rad/s), got 30",
        ),
    ],
)
def test_sensor_settings_that_would_hide_a_limit_are_refused(overrides, message):
    with pytest.raises(ConfigError) as err:
        load_config(preset="impedance", overrides=overrides)
    text = str(err.value)
    assert message in text and "\n" not in text


@pytest.mark.parametrize(
    "overrides",
    [
        ["contact.sensor_cutoff=0"],  # the raw sensor
        ["contact.sensor_cutoff=10"],
        ["noise.position_quantum=0.1"],
        ["noise.velocity_quantum=0.24"],
    ],
)
def test_sensor_settings_at_their_bounds_are_accepted(overrides):
    load_config(preset="impedance", overrides=overrides)


def test_every_preset_and_protocol_keeps_its_sensors_within_the_bounds():
    from rehab_ilc.io.config import available_presets
    from rehab_ilc.therapy.protocol import available_protocols, load_protocol
    from rehab_ilc.therapy.runner import protocol_config

    for name in available_presets():
        load_config(preset=name)
    for name in available_protocols():
        protocol_config(load_protocol(name)[0])


@pytest.mark.parametrize(
    "items, field",
    [
        (["controller.gamma=1.7e308"], "controller.gamma: entries must be at most"),
        (["controller.gamma=[[1e13, 0], [0, 1]]"], "controller.gamma: entries must be at most"),
        (["trajectory.amplitude=[1.7e308, 1]"], "trajectory.amplitude: must be within"),
        (["trajectory.offset=[0, -1e4]"], "trajectory.offset: must be within"),
        (["patient.masses=[1.7e308, 1.7e308]"], "patient.masses: the limb's inertia overflows"),
        (["patient.enabled=true", "patient.com=[1e300, 1e300]"], "patient.com: the limb's inertia overflows"),
    ],
)
def test_values_whose_exercise_or_model_overflows_are_refused_naming_the_key(items, field):
    # each passed validation and then failed inside the session's set-up (an SVD that did not
    # converge, a ValueError naming arm.masses for the patient's limb)
    with pytest.raises(ConfigError) as err:
        load_config(overrides=items)
    assert str(err.value).startswith(field), str(err.value)
