"""The supervisor: each check stops with its reason and the configured action; staged restart."""

import math

import numpy as np
import pytest

from rehab_ilc.io.config import load_config
from rehab_ilc.realtime import packets
from rehab_ilc.realtime.device import M_TORQUE, M_VENT, Measurement, SimulatedDevice
from rehab_ilc.realtime.loop import RealtimeSession
from rehab_ilc.realtime.supervisor import ARMED, HOLD, RUNNING, STOPPED, VENT, Supervisor


def meas(seq=1, q=(0.1, 0.2), qd=(0.0, 0.0), p=(1.0, 1.0, 1.0, 1.0), f=(0.0, 0.0), flags=0):
    return Measurement(0.0, seq, np.array(q), np.array(qd), np.array(p), np.array(f), flags)


def sup(**safety):
    cfg = load_config(preset="impedance", overrides=[f"safety.{k}={v}" for k, v in safety.items()])
    return Supervisor(cfg.safety)


@pytest.mark.parametrize(
    "m, reason, action",
    [
        (meas(q=(2.6, 0.0)), "joint 1 angle", HOLD),
        (meas(q=(0.0, math.nan)), "joint 2 angle", VENT),
        (meas(qd=(0.0, -13.0)), "joint 2 velocity", VENT),
        (meas(p=(1.0, 7.0, 1.0, 1.0)), "pressure 7 bar of muscle group 2", VENT),
        (meas(f=(30.0, 30.0)), "contact force 42.43 N above safety.max_contact_force = 40", HOLD),
        (meas(flags=packets.F_ESTOP), "emergency stop", VENT),
        (meas(flags=packets.F_WATCHDOG), "watchdog", VENT),
        (meas(flags=packets.F_LIMIT | packets.F_VENTED), "vented on the limits it enforces", VENT),
    ],
)
def test_each_limit_stops_with_its_reason(m, reason, action):
    s = sup()
    assert s.check_measurement(0, 1, 0, meas(seq=0))
    assert not s.check_measurement(7, 2, 11, m)
    assert s.state == STOPPED and reason in s.reason and s.action == action
    e = s.events[-1]
    assert (e["event"], e["cycle"], e["trial"], e["sample"]) == ("protective_stop", 7, 2, 11)


# every measured reading: (Measurement field, its length, how the reason names entry i)
READINGS = {
    "q": (2, lambda i: f"joint {i + 1} angle"),
    "qd": (2, lambda i: f"joint {i + 1} velocity"),
    "pressure": (4, lambda i: f"muscle group {i + 1} pressure"),
    "force": (2, lambda i: f"contact force axis {'xy'[i]}"),
}
UNITS = {"q": "rad", "qd": "rad/s", "pressure": "bar", "force": "N"}
NON_FINITE = {"nan": (math.nan, "not a number"), "inf": (math.inf, "infinite"), "-inf": (-math.inf, "infinite")}


@pytest.mark.parametrize("value", list(NON_FINITE))
@pytest.mark.parametrize("field, index", [(f, i) for f, (n, _) in READINGS.items() for i in range(n)])
def test_a_non_finite_reading_vents_in_the_cycle_it_arrives(field, index, value):
    """NaN, +inf or -inf in any angle, velocity, pressure or force: the very cycle it is read
    in stops, venting (a posture held from an untrusted sensor is no safe state), and the
    reason names the reading, its index and its value."""
    x, what = NON_FINITE[value]
    m = meas(seq=2)
    getattr(m, field)[index] = x
    s = sup()  # force_stop "hold": a non-finite force vents all the same
    assert s.check_measurement(6, 2, 10, meas(seq=1))
    assert not s.check_measurement(7, 2, 11, m)
    assert s.state == STOPPED and s.action == VENT
    assert s.reason == f"{READINGS[field][1](index)} {value} {UNITS[field]} is {what}: sensor fault"
    e = s.events[-1]
    assert (e["event"], e["cycle"], e["trial"], e["sample"], e["action"]) == ("protective_stop", 7, 2, 11, VENT)
    assert e["value"] == value and len(s.events) == 1
    # the event names the reading by its number too, as the reason does (joint 1-2, muscle group 1-4, axis x/y)
    key, number = {"q": "joint", "qd": "joint", "pressure": "muscle_group", "force": "axis"}[field], index + 1
    assert e[key] == (number if field != "force" else "xy"[index])


def test_readings_at_their_limits_are_within_them():
    """A joint exactly at safety.joint_min or joint_max, a speed exactly at max_velocity and a
    force exactly at max_contact_force pass: the limits are the last allowed values."""
    s = sup()
    lo, hi = s.q_lo, s.q_hi
    assert s.check_measurement(0, 1, 0, meas(seq=1, q=(lo[0], lo[1])))
    assert s.check_measurement(1, 1, 1, meas(seq=2, q=(hi[0], hi[1])))
    assert s.check_measurement(2, 1, 2, meas(seq=3, qd=(s.safety.max_velocity, -s.safety.max_velocity)))
    assert s.check_measurement(3, 1, 3, meas(seq=4, f=(s.safety.max_contact_force, 0.0)))
    assert s.state == RUNNING and not s.events


def test_a_nan_force_is_caught_as_not_a_number_not_by_the_force_limit():
    """The force limit, as a comparison, says nothing of a NaN (``nan > limit`` is False): the
    NaN is stopped on by its own check, which says so, and vents although force_stop holds."""
    s = sup(force_stop='"hold"')
    assert not s.check_measurement(0, 1, 0, meas(f=(0.0, math.nan)))
    assert "contact force axis y nan N is not a number" in s.reason and "max_contact_force" not in s.reason
    assert s.action == VENT


def test_finite_readings_keep_the_range_checks_and_their_messages():
    """Finite but huge readings are out of range, not sensor faults: the limit's message and
    action."""
    s = sup()
    assert not s.check_measurement(0, 1, 0, meas(f=(1e308, 1e308)))
    assert s.reason == "contact force 1.414e+308 N above safety.max_contact_force = 40" and s.action == HOLD
    s = sup()
    assert not s.check_measurement(0, 1, 0, meas(q=(-1e300, 0.0)))
    assert s.reason.startswith("joint 1 angle -1e+300 rad outside") and s.action == HOLD


class NanVelocityDevice(SimulatedDevice):
    """Reads NaN for joint 2's velocity once, at sample ``at`` of trial ``trial``; records every
    command written to it with the trial sample it was applied at."""

    def __init__(self, cfg, trial, at):
        super().__init__(cfg)
        self.trial, self.at, self.k = trial, at, 0
        self.written: list[tuple[int, int, int, np.ndarray]] = []  # (trial, sample, mode, values)

    def start_trial(self, k):
        self.k = k
        super().start_trial(k)

    def read(self):
        m = super().read()
        if self.k == self.trial and self.i == self.at:
            m.qd = np.array([m.qd[0], math.nan])
        return m

    def write(self, command):
        self.written.append((self.k, self.i, command.mode, np.array(command.values, float)))
        super().write(command)


def test_a_nan_velocity_in_a_session_vents_the_arm_from_that_cycle_on():
    """Through the real-time loop: the command written in the cycle that read the NaN already
    vents every muscle, and so does every command after it; the trial ends there."""
    cfg = load_config(
        preset="impedance",
        overrides=["simulation.iterations=2", "realtime.rest=0.005", "realtime.run_up=0", "realtime.run_down=0"],
    )
    dev = NanVelocityDevice(cfg, trial=1, at=400)
    result = RealtimeSession(cfg, dev, realtime=False, home=False, stop_hold=0.02).run()
    stops = [e for e in result.events if e["event"] == "protective_stop"]
    assert len(stops) == 1 and (stops[0]["trial"], stops[0]["sample"], stops[0]["action"]) == (1, 400, VENT)
    assert stops[0]["detail"] == "joint 2 velocity nan rad/s is not a number: sensor fault"
    at = next(n for n, (k, i, _, _) in enumerate(dev.written) if (k, i) == (1, 400))
    assert stops[0]["cycle"] == at  # one write per cycle (no homing): that write is the stop's cycle's
    modes = [mode for _, _, mode, _ in dev.written]
    assert set(modes[:at]) == {M_TORQUE}  # the law ran up to the NaN
    assert modes[at] == M_VENT and not dev.written[at][3].any()
    assert all(mode == M_VENT for mode in modes[at:]) and len(modes) > at + 10
    assert all(not v.any() for _, _, _, v in dev.written[at:])
    assert dev.vented and result.realtime["supervisor"] == "stopped"
    assert not result.trials[-1].completed and len(result.iterations) == 0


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
    assert s.check_measurement(1, 1, 1, meas(seq=4))  # same sample again: stale 1
    assert s.check_measurement(2, 1, 2, None)  # nothing: stale 2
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


def raw_meas(raw, seq=1, **kw):
    """A measurement whose fast channel (q (2), qd (2), F (2), unfiltered) is ``raw``."""
    m = meas(seq=seq, **kw)
    m.raw = np.array(raw, float)
    return m


@pytest.mark.parametrize(
    "raw, reason, action",
    [
        ((2.6, 0.2, 0.0, 0.0, 0.0, 0.0), "joint 1 angle 2.6 rad (raw channel) outside", HOLD),
        ((0.1, 0.2, 0.0, 13.0, 0.0, 0.0), "joint 2 velocity 13 rad/s (raw channel) above", VENT),
        ((0.1, 0.2, 0.0, 0.0, 30.0, 30.0), "contact force 42.43 N (raw channel) above", HOLD),
        ((0.1, 0.2, 0.0, 0.0, math.nan, 0.0), "contact force axis x nan N (raw channel) is not a number", VENT),
    ],
)
def test_a_limit_the_measurement_hides_is_stopped_on_the_raw_channel(raw, reason, action):
    """The measurement within every limit (a slow filter, a coarse quantum), the device's raw
    channel past one: the supervisor stops on it, naming the channel."""
    s = sup()
    assert s.check_measurement(0, 1, 0, raw_meas((0.1, 0.2, 0.0, 0.0, 0.0, 0.0), seq=0))
    assert not s.check_measurement(1, 1, 1, raw_meas(raw))
    assert s.state == STOPPED and reason in s.reason and s.action == action


def test_a_hold_vents_once_the_force_passes_the_limit_plus_its_margin():
    """force_stop "hold" at 40 N, safety.hold_force_margin 3 N: a force that keeps rising while
    the posture is held turns the hold into a vent above 43 N (measured or raw), with an event."""
    s = sup(force_stop='"hold"', hold_force_margin=3)
    assert not s.check_measurement(1, 1, 5, raw_meas((0.1, 0.2, 0, 0, 40.5, 0), seq=1))
    assert s.action == HOLD
    for seq, f in enumerate((41.0, 42.0, 43.0), start=2):
        s.check_measurement(seq, 1, 5 + seq, raw_meas((0.1, 0.2, 0, 0, f, 0), seq=seq, f=(f - 5, 0.0)))
        assert s.action == HOLD  # within the margin: the hold stands
    s.check_measurement(5, 1, 10, raw_meas((0.1, 0.2, 0, 0, 43.2, 0), seq=5, f=(38.0, 0.0)))
    assert s.state == STOPPED and s.action == VENT and "contact force 40.5 N" in s.reason
    e = s.events[-1]
    assert e["event"] == "hold_vented" and e["action"] == VENT and e["cycle"] == 5
    assert "43.2 N above safety.max_contact_force + safety.hold_force_margin = 43" in e["detail"]


def test_a_hold_vents_on_a_force_the_sensor_cannot_read():
    s = sup(force_stop='"hold"')
    s.check_measurement(1, 1, 1, meas(q=(2.6, 0.0)))  # a joint stop: hold
    assert s.action == HOLD
    s.check_measurement(2, 1, 2, meas(seq=2, f=(math.nan, 0.0)))
    assert s.action == VENT and s.events[-1]["event"] == "hold_vented"


def test_a_hold_vents_on_a_raw_force_the_sensor_cannot_read():
    """The measured force finite and within the limit, the raw channel's force NaN while the
    posture is held: each channel is checked on its own, so the hold turns into a vent."""
    s = sup(force_stop='"hold"')
    s.check_measurement(1, 1, 1, meas(q=(2.6, 0.0)))  # a joint stop: hold
    assert s.action == HOLD
    s.check_measurement(2, 1, 2, raw_meas((0.1, 0.2, 0, 0, math.nan, 0), seq=2, f=(15.0, 0.0)))
    e = s.events[-1]
    assert s.action == VENT and e["event"] == "hold_vented" and e["force"] == "nan"
    assert "(raw channel)" in e["detail"]


def test_hold_force_margin_is_range_checked():
    from rehab_ilc.io.config import ConfigError

    with pytest.raises(ConfigError, match=r"safety.hold_force_margin: .*50"):
        sup(hold_force_margin=60)


def test_a_slow_link_stops_on_its_round_trip_and_one_late_sample_does_not():
    """safety.max_round_trip (20 ms): one sample 0.5 s late (a pause of the machine) between fast
    ones passes; 10 new samples in a row above it stop (vent), naming the round trip; a round
    trip not known (NaN) and a repeated sample are not counted."""
    s = sup()
    seq = 0
    for rt in [0.001] * 5 + [0.5] + [0.002] * 5 + [math.nan] * 3:
        m = meas(seq=seq)
        m.round_trip = rt
        assert s.check_measurement(seq, 1, seq, m)
        seq += 1
    for _ in range(9):
        m = meas(seq=seq)
        m.round_trip = 0.03
        assert s.check_measurement(seq, 1, seq, m)
        assert s.check_measurement(seq, 1, seq, m)  # the same sample again: stale, not slower
        seq += 1
    m = meas(seq=seq)
    m.round_trip = 0.03
    assert not s.check_measurement(seq, 1, seq, m)
    assert s.state == STOPPED and s.action == VENT
    assert "round trip 30.0 ms above safety.max_round_trip = 20 ms on 10 samples in a row" in s.reason
    assert s.events[-1]["round_trip"] == 0.03
