"""The supervisor: each check stops with its reason and the configured action; staged restart."""

import math

import numpy as np
import pytest

from rehab_ilc.io.config import load_config
from rehab_ilc.realtime import packets as P
from rehab_ilc.realtime.device import Measurement
from rehab_ilc.realtime.supervisor import ARMED, HOLD, RUNNING, STOPPED, VENT, Supervisor


def meas(seq=1, q=(0.1, 0.2), qd=(0.0, 0.0), p=(1.0, 1.0, 1.0, 1.0), f=(0.0, 0.0), flags=0):
    return Measurement(0.0, seq, np.array(q), np.array(qd), np.array(p), np.array(f), flags)


def sup(**safety):
    cfg = load_config(preset="impedance", overrides=[f"safety.{k}={v}" for k, v in safety.items()])
    return Supervisor(cfg.safety)


@pytest.mark.parametrize("m, reason, action", [
    (meas(q=(2.6, 0.0)), "joint 1 angle", HOLD),
    (meas(q=(0.0, math.nan)), "joint 2 angle", VENT),
    (meas(qd=(0.0, -13.0)), "joint 2 velocity", VENT),
    (meas(p=(1.0, 7.0, 1.0, 1.0)), "pressure 7 bar of muscle group 2", VENT),
    (meas(f=(30.0, 30.0)), "contact force 42.43 N above safety.max_contact_force = 40", HOLD),
    (meas(flags=P.F_ESTOP), "emergency stop", VENT),
    (meas(flags=P.F_WATCHDOG), "watchdog", VENT),
])
def test_each_limit_stops_with_its_reason(m, reason, action):
    s = sup()
    assert s.check_measurement(0, 1, 0, meas(seq=0))
    assert not s.check_measurement(7, 2, 11, m)
    assert s.state == STOPPED and reason in s.reason and s.action == action
    e = s.events[-1]
    assert (e["event"], e["cycle"], e["trial"], e["sample"]) == ("protective_stop", 7, 2, 11)


def test_skipping_more_samples_than_allowed_stops():
    s = sup(max_skipped_samples=5)
    assert s.check_measurement(0, 1, 0, meas(seq=1), skipped=5)
    assert not s.check_measurement(1, 1, 12, meas(seq=8), skipped=6)
    assert "fell 6 samples behind" in s.reason and "safety.max_skipped_samples = 5" in s.reason
    assert s.action == VENT and s.events[-1]["skipped"] == 6


def test_force_stop_can_vent():
    s = sup(force_stop='"vent"')
    s.check_measurement(0, 1, 0, meas(f=(0.0, 41.0)))
    assert s.action == VENT


def test_stale_data_stops_after_the_configured_cycles():
    s = sup(stale_cycles=3)
    assert s.check_measurement(0, 1, 0, meas(seq=4))
    assert s.check_measurement(1, 1, 1, meas(seq=4))   # same sample again: stale 1
    assert s.check_measurement(2, 1, 2, None)          # nothing: stale 2
    assert not s.check_measurement(3, 1, 3, meas(seq=4))
    assert "stale for 3 cycles" in s.reason


def test_fresh_data_resets_the_stale_count():
    s = sup(stale_cycles=2)
    for c in range(10):
        assert s.check_measurement(2 * c, 1, 0, meas(seq=c))
        assert s.check_measurement(2 * c + 1, 1, 0, None)
    assert s.state == RUNNING


def test_non_finite_command_stops():
    s = sup()
    assert s.check_command(0, 1, 0, (1.0, 2.0, 0.0, 0.0))
    assert not s.check_command(1, 1, 1, (1.0, math.inf, 0.0, 0.0))
    assert s.reason == "non-finite controller output" and s.action == VENT


def test_estop_request_and_staged_restart():
    s = sup()
    s.request_estop("Ctrl-C")
    assert not s.check_measurement(5, 1, 5, meas())
    assert "Ctrl-C" in s.reason
    # nothing moves until an explicit, staged restart: resume before acknowledge is refused
    with pytest.raises(RuntimeError, match="acknowledge"):
        s.resume()
    assert not s.check_measurement(6, 1, 6, meas(seq=2))
    s.acknowledge(7)
    assert s.state == ARMED and not s.check_measurement(8, 1, 7, meas(seq=3))
    s.resume(9)
    assert s.state == RUNNING and s.check_measurement(10, 1, 8, meas(seq=4))
    assert [e["event"] for e in s.events] == ["protective_stop", "acknowledged", "resumed"]


def test_a_second_failure_while_stopped_keeps_the_first_reason():
    s = sup()
    s.check_measurement(0, 1, 0, meas(qd=(20.0, 0.0)))
    s.check_measurement(1, 1, 1, meas(seq=2, f=(100.0, 0.0)))
    assert "velocity" in s.reason and len(s.events) == 1


def test_safety_config_errors_name_the_field():
    from rehab_ilc.io.config import ConfigError

    with pytest.raises(ConfigError, match="safety.joint_min.1"):
        load_config(overrides=["safety.joint_min=[-1, 2]", "safety.joint_max=[1, 1]"])
    with pytest.raises(ConfigError, match="safety.stale_cycles"):
        load_config(overrides=["safety.stale_cycles=0"])
    with pytest.raises(ConfigError, match="realtime.watchdog"):
        load_config(overrides=["realtime.watchdog=0.0001"])
