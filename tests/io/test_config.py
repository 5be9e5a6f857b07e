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
    assert parse_set("controller.q_filter_cutoff=none") == {"controller": {"q_filter_cutoff": None}}
    with pytest.raises(ConfigError, match="--set"):
        parse_set("arm.masses")


def test_set_none_turns_an_optional_feature_off_and_resets_others():
    assert load_config(preset="robust").controller.q_filter_cutoff == 15.0
    assert load_config(preset="robust", overrides=["controller.q_filter_cutoff=none"]).controller.q_filter_cutoff is None
    assert load_config(preset="robust", overrides=["simulation.dt=none"]).simulation.dt == 1e-4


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


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[arm\nmasses = 1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_config_is_frozen():
    cfg = validate({})
    with pytest.raises(Exception):
        cfg.simulation.dt = 1.0


def test_resolved_config_round_trips_through_toml(tmp_path):
    from rehab_ilc.io.results import config_toml

    cfg = load_config(preset="robust", overrides=["arm.masses=[1.6,1.2]"])
    f = tmp_path / "config.toml"
    f.write_text(config_toml(cfg))
    again = load_config(f)
    assert again == cfg
