"""The conformance suite every device passes: the simulated arm in process, the project's rig
over UDP, the NI-DAQmx backend through NI's client on the DAQ twin, and the CANopen backend on
the CANopen twin's drives. A new backend is
accepted when it passes these with a harness of its own (how to start its twin, how the twin
sees the actuators, how to let its clock run).

What each device must do: leave the arm vented when it opens; count samples its clock took,
not reads; vent within its watchdog time when the controller stops (a device with a process
or hardware of its own); take ``safe_state()`` twice, and after ``close()``, without raising;
and in a session, each fault (a sensor stuck, samples dropped, latency added, a measurement
past its channel's range, an output saturated at its rail) ends in a protective stop whose
reason is recorded."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from rehab_ilc.io.config import load_config
from rehab_ilc.realtime import packets
from rehab_ilc.realtime.device import Command, Device, Measurement, SimulatedDevice
from rehab_ilc.realtime.loop import RealtimeSession

# wide enough limits that a pause of this shared machine does not stop a session before the
# fault does; the watchdog long enough for the suite's load
BASE = [
    "simulation.iterations=2",
    "realtime.preflight=0",
    "realtime.home_time=0.3",
    "realtime.rest=0.3",
    "realtime.run_up=0.3",
    "realtime.run_down=0",
    "safety.stale_cycles=20",
    "safety.max_skipped_samples=50",
    # the force limit wider, the controller's yield where the preset has it (36 N)
    "safety.max_contact_force=60",
    "safety.yield_fraction=0.6",
]
WATCHDOG = 0.3
HOLD = np.array([1.5, 1.5, 1.0, 1.0])  # bar: antagonists alike, the arm stays near its posture


class SimulatedHarness:
    """The simulation in process: no twin, its clock steps on each write, no watchdog (the
    controller's process is the device's)."""

    name = "simulated"
    watchdog = None
    realtime = False  # its sessions run back to back

    def __init__(self):
        self.cfg = load_config(preset="impedance-pam", overrides=BASE)

    def device(self) -> Device:
        return SimulatedDevice(self.cfg, reset_each_trial=False)

    def vented(self, dev) -> bool:
        return dev.vented

    def let_samples_pass(self, dev, n: int) -> None:
        for _ in range(n):  # the device's clock is its writes
            dev.write(Command(packets.M_VENT, np.zeros(4)))

    def session_device(self, fault: str) -> Device:
        return self.device()

    def vented_at_the_end(self, dev) -> bool:
        return dev.vented

    def close(self) -> None:
        pass


class UdpHarness:
    """The project's rig in its own process (``rig serve``), over the authenticated UDP link."""

    name = "udp"
    watchdog = WATCHDOG
    realtime = True

    def __init__(self):
        from rehab_ilc.testing.rig import Rig

        self.rig = Rig(*BASE, f"realtime.watchdog={WATCHDOG}", preset="impedance-pam")
        self.cfg = load_config(preset="impedance-pam", overrides=BASE)

    def device(self) -> Device:
        from rehab_ilc.realtime.device import UdpDevice

        return UdpDevice(self.rig.url, self.cfg)

    def vented(self, dev) -> bool:
        m = _newest(dev)  # the rig's own word, in its sensor packet
        return bool(m.flags & packets.F_VENTED)

    def let_samples_pass(self, dev, n: int) -> None:
        time.sleep(n * self.cfg.simulation.dt)

    def session_device(self, fault: str) -> Device:
        return self.device()

    def vented_at_the_end(self, dev) -> bool:
        # the session closed its link: the rig's own word, to the next controller that asks
        probe = self.device()
        probe.open()
        try:
            return self.vented(probe)
        finally:
            probe.close()

    def close(self) -> None:
        self.rig.kill()


class DaqHarness:
    """NidaqmxDevice through NI's client library on the DAQ twin (in process, its sample clock
    on the wall clock as a real card's)."""

    name = "daq"
    watchdog = WATCHDOG
    realtime = True

    def __init__(self):
        pytest.importorskip("nidaqmx")
        from rehab_ilc.realtime.daq_twin import DaqTwin

        self.cfg = load_config(preset="impedance-pam", overrides=[*BASE, f"device.daq.watchdog={WATCHDOG}"])
        self.twin = DaqTwin(self.cfg, port=0, log=lambda *_: None, pacing="wall")
        self.twin.server.start()
        self.stepped: DaqTwin | None = None
        self.card = self.twin.card

    def device(self) -> Device:
        from rehab_ilc.realtime.daq import NidaqmxDevice

        return NidaqmxDevice(self.cfg, address=f"127.0.0.1:{self.twin.port}")

    def session_device(self, fault: str) -> Device:
        """A session's device: on a twin whose clock steps with the reads (a session at 1 kHz
        through gRPC calls of a few ms keeps the card's time only so: docs/daq.md), but for
        added latency, which is a fault only of a clock that runs on: the wall clock's."""
        from rehab_ilc.realtime.daq import NidaqmxDevice
        from rehab_ilc.realtime.daq_twin import DaqTwin

        if fault == "latency":
            return self.device()
        self.stepped = DaqTwin(self.cfg, port=0, log=lambda *_: None, pacing="stepped")
        self.stepped.server.start()
        self.card = self.stepped.card
        return NidaqmxDevice(self.cfg, address=f"127.0.0.1:{self.stepped.port}")

    def vented(self, dev) -> bool:
        card = self.card
        with card.lock:  # the card's outputs themselves
            return all(card.ao[n] == self.cfg.device.daq.valves.vent for n in card.valve_ao)

    def let_samples_pass(self, dev, n: int) -> None:
        time.sleep(n * self.cfg.simulation.dt)

    def vented_at_the_end(self, dev) -> bool:
        return self.vented(dev)

    def close(self) -> None:
        self.twin.close()
        if self.stepped is not None:
            self.stepped.close()


class CanopenHarness:
    """CanopenDevice through canopen and python-can, on the virtual bus with the twin's CiA 402
    drives (in process: python-can's virtual bus is the process's)."""

    name = "canopen"
    watchdog = None  # set below: the drives' heartbeat consumer
    realtime = True

    def __init__(self):
        pytest.importorskip("canopen")
        from rehab_ilc.realtime.canopen_twin import DriveTwin

        self.cfg = load_config(preset="robust", overrides=[*BASE[:-2], "device.canopen.heartbeat_timeout=0.5"])
        self.watchdog = self.cfg.device.canopen.heartbeat_timeout
        self.channel = f"conformance-{id(self)}"
        self.twin = DriveTwin(self.cfg, self.channel)

    def device(self) -> Device:
        from rehab_ilc.realtime.canopen import CanopenDevice

        return CanopenDevice(self.cfg, "virtual", self.channel)

    def session_device(self, fault: str) -> Device:
        return self.device()

    def vented(self, dev) -> bool:
        return self.twin.torque_off()  # the drives' own state: no torque

    def let_samples_pass(self, dev, n: int) -> None:
        for _ in range(n):  # the bus's clock is the controller's SYNC
            dev.write(Command(packets.M_VENT, np.zeros(4)))
        time.sleep(0.05)

    def stop_controller(self, dev) -> None:
        dev.heartbeat_task.stop()  # a process that stops, stops its heartbeat too

    def vented_at_the_end(self, dev) -> bool:
        return self.twin.torque_off()

    def close(self) -> None:
        self.twin.close()


HARNESSES = {"simulated": SimulatedHarness, "udp": UdpHarness, "daq": DaqHarness, "canopen": CanopenHarness}


@pytest.fixture(params=list(HARNESSES))
def harness(request):
    """A fresh device's twin for each test: a stop latches the rig, an expired watchdog the card."""
    h = HARNESSES[request.param]()
    yield h
    h.close()


def _driving(harness) -> Command:
    """A command that drives the arm, not a vent: set-points for muscles, small torques for motors."""
    if harness.cfg.actuator.kind == "pam":
        return Command(packets.M_PRESSURE, HOLD)
    return Command(packets.M_TORQUE, np.array([0.5, 0.2, 0.0, 0.0]))


def _newest(dev) -> Measurement:
    end = time.monotonic() + 2.0
    while time.monotonic() < end:
        m = dev.read()
        if m is not None:
            return m
        time.sleep(0.001)
    raise AssertionError("no sample within 2 s")


def test_open_leaves_the_arm_vented(harness):
    dev = harness.device()
    dev.open()
    try:
        _newest(dev)
        assert harness.vented(dev)
    finally:
        dev.close()


def test_the_counter_rises_by_samples_not_reads(harness):
    dev = harness.device()
    dev.open()
    try:
        first = _newest(dev)
        n = 100
        harness.let_samples_pass(dev, n)
        m = dev.read()
        # by what the clock took meanwhile, not by the one read (+1): on a wall clock, within what
        # a loaded machine's sleep gives and a rig or a twin that fell behind took (87 of 100 seen)
        assert n // 2 <= m.seq - first.seq <= 3 * n + 5, (first.seq, m.seq)
        again = dev.read() if harness.name in ("simulated", "canopen") else None
        if again is not None:  # a device whose clock is the controller's: a read takes no sample
            assert again.seq == m.seq
    finally:
        dev.close()


def test_a_stopped_controller_leaves_the_arm_vented_within_the_watchdog(harness):
    if harness.watchdog is None:
        pytest.skip("in process: the controller's stop is the device's own (no watchdog to trip)")
    dev = harness.device()
    dev.open()
    try:
        for _ in range(30):  # the controller runs the muscles
            _newest(dev)
            dev.write(_driving(harness))
            time.sleep(harness.cfg.simulation.dt)
        assert not harness.vented(dev)
        stopped = time.monotonic()  # ... and stops: no read, no write, no reset
        getattr(harness, "stop_controller", lambda d: None)(dev)
        while not harness.vented(dev) and time.monotonic() - stopped < 3.0:
            time.sleep(0.005)
        took = time.monotonic() - stopped
        assert harness.vented(dev), "not vented 3 s after the controller stopped"
        assert took < harness.watchdog + 0.15, took  # the watchdog's time, and a margin for this machine
    finally:
        dev.close()


def test_safe_state_twice_and_after_close_does_not_raise(harness):
    dev = harness.device()
    dev.open()
    _newest(dev)
    dev.write(_driving(harness))
    dev.safe_state()
    dev.safe_state()
    dev.close()
    dev.safe_state()


class Faulty(Device):
    """Another device with a fault from its ``at``-th read on (early in the homing, while the
    arm still rests on its brakes, so that on a clock the loop cannot follow, the DAQ twin's
    wall clock through gRPC, the fault's stop comes before the arm's own): its sensor stuck (the same sample
    again and again), samples dropped (its counter jumps), latency added, or an angle past the
    sensor's range (a reading the arm cannot be at), or its output saturated (every command
    driven to its rail, whatever the controller asks: a valve stuck open and its antagonist
    shut, a drive at its peak torque). The fault is the device's; the stop is the session's
    supervisor's."""

    def __init__(self, inner: Device, fault: str, cfg, at: int = 20):
        self.inner, self.fault, self.at, self.reads = inner, fault, at, 0
        if cfg.actuator.kind == "pam":  # each joint's agonist at its maximum, its antagonist vented
            p = cfg.actuator.max_pressure
            self.rail = np.array([p, 0.0, p, 0.0])
        else:  # both joints at a drive's rated torque (the CANopen map's default, 20 N m)
            self.rail = np.array([20.0, 20.0, 0.0, 0.0])
        self.paced = inner.paced
        self.held: Measurement | None = None

    def open(self):
        self.inner.open()

    def warm_up(self):
        self.inner.warm_up()

    def start_trial(self, k):
        self.inner.start_trial(k)

    def read(self):
        m = self.inner.read()
        if m is None:
            return m
        self.reads += 1
        if self.reads < self.at:
            return m
        if self.fault == "stuck":
            self.held = self.held or m
            return self.held
        if self.fault == "dropped":
            m.seq += 100 * (self.reads - self.at + 1)  # a hundred samples lost a read
        elif self.fault == "latency":
            time.sleep(0.06)  # 60 control periods a read: past safety.max_skipped_samples at once
        elif self.fault == "range":
            m.q = m.q + np.array([0.0, 10.0])  # the elbow 10 rad away
            if m.raw is not None:
                m.raw[1] += 10.0
        return m

    def write(self, command):
        if (
            self.fault == "saturated"
            and self.reads >= self.at
            and command.mode in (packets.M_TORQUE, packets.M_PRESSURE)
        ):
            command = Command(command.mode, self.rail.copy(), command.trial, command.sample)
        self.inner.write(command)

    def safe_state(self):
        self.inner.safe_state()

    def close(self):
        self.inner.close()

    def describe(self):
        return self.inner.describe()


# each fault and the words of the stops it may end in: the controller's supervisor's, or (a
# device with limits of its own, the rig) the device's own protective stop, which it reports
FAULTS = {
    "stuck": ("stale",),
    "dropped": ("samples behind the device",),
    # one late cycle too many samples behind (or, on a link that reports it, a slow round trip)
    "latency": ("samples behind the device", "the loop would act on the arm too late"),
    "range": ("joint 2 angle",),
    # the arm driven off its path by the rail: whichever of its limits it reaches first
    "saturated": ("angle", "velocity", "contact force", "the device vented on the limits it enforces"),
}


@pytest.mark.parametrize("fault", list(FAULTS))
def test_each_fault_ends_in_a_protective_stop_with_its_reason_recorded(harness, fault, tmp_path):
    if fault == "latency" and harness.name in ("simulated", "canopen"):
        # the in-process arm and the CANopen twin's drives step with the controller's commands
        # (SYNCs): a latency delays the arm's time with the controller's
        pytest.skip("a device whose clock is the controller's: a latency is no later than the loop")
    dev = Faulty(harness.session_device(fault), fault, harness.cfg)
    # a short hold after the stop: under added latency each of its cycles takes the latency too
    session = RealtimeSession(harness.cfg, dev, out_dir=tmp_path, realtime=harness.realtime, stop_hold=0.05)
    result = session.run()
    rt = result.realtime
    assert rt["supervisor"] == "stopped", (fault, rt["stop_reason"])
    assert any(words in rt["stop_reason"] for words in FAULTS[fault]), rt["stop_reason"]
    recorded = [json.loads(line) for line in (tmp_path / "events.jsonl").read_text().splitlines()]
    stops = [e for e in recorded if e["event"] == "protective_stop"]
    assert stops and stops[0]["detail"] == rt["stop_reason"]  # the reason, in the session's record
    assert harness.vented_at_the_end(dev.inner)
