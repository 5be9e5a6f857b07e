"""Therapy protocols: the shipped ones load, bad ones are one line naming the field."""

import pytest

from rehab_ilc.therapy.protocol import (
    ProtocolError,
    available_protocols,
    exercise_trajectory,
    load_protocol,
    parse_protocol,
)


def _ok(**over):
    data = {
        "name": "p",
        "phases": [
            {"kind": "prom_check"},
            {"kind": "exercise", "repetitions": 3},
        ],
    }
    data.update(over)
    return data


def test_shipped_protocols_load():
    assert "passive-standard" in available_protocols()
    protocol, text = load_protocol("passive-standard")
    assert protocol.preset == "impedance" and "prom_check" in text
    assert [p.kind for p in protocol.phases][:3] == ["zero_force_sensor", "prom_check", "stretch_test"]
    assert protocol.phase_names()[4] == "block 1"


@pytest.mark.parametrize(
    "data, expect",
    [
        (_ok(phases=[]), "phases: List should have at least 1 item"),
        (
            _ok(phases=[{"kind": "stretch"}]),
            "phases.0: kind must be one of zero_force_sensor, prom_check, stretch_test",
        ),
        (_ok(phases=[{"kind": "prom_check", "speed": 0}]), "phases.0.speed: Input should be greater than 0"),
        (_ok(phases=[{"kind": "exercise"}]), "add a prom_check phase"),
        (
            _ok(phases=[{"kind": "exercise"}, {"kind": "prom_check"}]),
            "the prom_check must come before the first repetitions",
        ),
        (_ok(phases=[{"kind": "prom_check"}, {"kind": "exercise", "range": 1.5}]), "phases.1.range: Input should be"),
        (_ok(limits={"joint_min": [0, 0], "joint_max": [1, -1]}), "limits: joint_min[1] must be below"),
        (_ok(limits={"max_contact_force": -1}), "limits.max_contact_force: Input should be greater than 0"),
        (_ok(bogus=1), "bogus: unknown key"),
        ({"phases": [{"kind": "prom_check"}]}, "name: Field required"),
    ],
)
def test_bad_protocols_are_one_line_naming_the_field(data, expect):
    with pytest.raises(ProtocolError) as err:
        parse_protocol(data)
    msg = str(err.value)
    assert expect in msg and "\n" not in msg, msg


def test_a_missing_protocol_names_the_shipped_ones(tmp_path):
    with pytest.raises(ProtocolError, match="no such file or shipped protocol 'nope'; shipped: passive-standard"):
        load_protocol("nope")
    bad = tmp_path / "p.toml"
    bad.write_text("name = ")
    with pytest.raises(ProtocolError, match="is not valid TOML"):
        load_protocol(bad)


def test_the_exercise_is_centred_and_scaled():
    t = exercise_trajectory([0.1, 0.8], [0.3, 0.5], 0.5)
    assert t["kind"] == "paper_sinusoid" and t["duration"] == 2.0
    assert t["offset"] == [0.1, 0.8] and t["amplitude"] == [0.3, 0.5]


@pytest.mark.parametrize(
    "line, expect",
    [
        (
            '"controller.kp" = ' + "[" * 5000 + "]" * 5000,
            r'\(set\."controller\.kp"\): arrays and tables may nest at most',
        ),
        (
            '"simulation.iterations" = ' + "9" * 4400,
            r'\(set\."simulation\.iterations"\): integers may have at most 4300',
        ),
    ],
    ids=["nested 5000 deep", "4400 digits"],
)
def test_a_protocol_python_cannot_read_is_one_line_naming_the_file_and_the_key(tmp_path, line, expect):
    f = tmp_path / "p.toml"
    f.write_text(f'name = "p"\n[[phases]]\nkind = "prom_check"\n[set]\n{line}\n')
    with pytest.raises(ProtocolError, match=rf"^PROTOCOL: {f}: line 5 {expect}") as err:
        load_protocol(f)
    assert "\n" not in str(err.value)


def test_a_long_value_in_a_protocol_error_is_cut():
    with pytest.raises(ProtocolError) as err:
        parse_protocol(_ok(name=list(range(10000))))
    assert len(str(err.value)) < 200, str(err.value)[:600]


def test_imu_angles_on_the_simulated_patient_are_refused_before_a_record_is_made(tmp_path):
    """The simulated backend runs compiled trials: a protocol whose angles come from IMUs is
    refused in one line, naming the key, and no record is made."""
    import subprocess
    import sys

    protocol = tmp_path / "imu.toml"
    protocol.write_text(
        'name = "imu"\npreset = "impedance"\n[set]\n"imu.enabled" = true\n"noise.position_quantum" = 0.0\n'
        '"noise.velocity_std" = 0.0\n[[phases]]\nkind = "zero_force_sensor"\n'
    )
    db = tmp_path / "r.sqlite"
    args = [sys.executable, "-m", "rehab_ilc.cli", "therapy", "run", str(protocol), "--patient", "P", "--db", str(db)]
    res = subprocess.run(args, capture_output=True, text=True)
    assert res.returncode == 2 and not db.exists()
    assert res.stderr.startswith("error: PROTOCOL: imu.enabled: ") and len(res.stderr.strip().splitlines()) == 1
