"""Against the rig server in its own process, over UDP on loopback: faults of the rig, the
controller and the link.

Timing on a shared machine is not something a test may depend on: these tests use generous
watchdog and staleness settings except where those are what is tested, and assert on events,
counters and saved data, never on how long a cycle took."""

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from rehab_ilc.io.config import load_config
from rehab_ilc.realtime import packets
from rehab_ilc.realtime.device import Command, UdpDevice, admin
from rehab_ilc.realtime.loop import RealtimeSession
from rehab_ilc.testing.rig import Rig, recovered_trials

# wide supervisor limits: a pause of this shared machine mid-trial (tens of ms happen) can swing
# the arm past the defaults (once seen: 106.6 N against a limit of 100); these tests are about
# the link, the faults and what is saved, the limits have their own (tests/realtime/test_supervisor.py)
SESSION = [
    "simulation.iterations=3",
    "realtime.rest=0.4",
    "realtime.run_up=0.4",
    "realtime.run_down=0",
    "realtime.preflight=0",
    "realtime.home_time=0.3",
    "safety.stale_cycles=300",
    "safety.max_round_trip=0.3",
    "safety.max_skipped_samples=300",
    "safety.max_contact_force=1000",
    "safety.max_velocity=100",
    "safety.joint_min=[-6,-6]",
    "safety.joint_max=[6,6]",
]


@pytest.fixture
def rig():
    r = Rig("realtime.watchdog=0.3")
    yield r
    r.kill()


def session_in_thread(cfg, device, out_dir, on_trial=None):
    """A real-time session in a thread; returns (thread, holder) with holder["result"] at the end."""
    holder = {}
    session = RealtimeSession(cfg, device, out_dir=out_dir)
    session.progress = on_trial

    def target():
        holder["result"] = session.run()

    t = threading.Thread(target=target, daemon=True)
    t.start()
    return t, holder, session


def test_a_session_against_the_rig_learns_and_reports_its_timing(rig, tmp_path):
    cfg = load_config(
        preset="impedance", overrides=SESSION + ["simulation.iterations=4", "realtime.rest=1.0", "realtime.run_up=0.6"]
    )
    t, holder, _ = session_in_thread(cfg, UdpDevice(rig.url, cfg), tmp_path)
    t.join(60)
    r = holder["result"]
    assert r.realtime["supervisor"] == "running", (r.realtime["stop_reason"], r.iterations)
    assert [it["k"] for it in r.iterations] == [1, 2, 3, 4]
    res = [it["rms_impedance_residual"][0] for it in r.iterations]
    # learning works through the link (simulation: 28.5 -> 14.2 -> 8.4 -> 5.7; a pause of the machine
    # mid-trial can spoil one trial, hence the best of the later ones)
    assert min(res[1:]) < 0.7 * res[0], res
    rt = r.realtime
    assert rt["metrics_from"].startswith("true state")
    for key in ("compute_us", "jitter_us", "missed_deadlines", "link"):
        assert key in rt
    # every deadline without an on-time command counts: the late ones and those a late wake-up passed
    assert rt["missed_deadlines"] == rt["late_commands"] + rt["deadlines_passed"]
    assert rt["missed_fraction"] == pytest.approx(rt["missed_deadlines"] / rt["cycles"])
    assert rt["link"]["sensor_received"] > 0 and rt["link"]["commands_sent"] > 0
    assert (tmp_path / "cycles.bin").stat().st_size > 0 and len(list((tmp_path / "trials").glob("*.npz"))) == 4


class StallingUdp(UdpDevice):
    """The controller stalls ``stall`` s once, at trial 1's sample ``at``, while the rig runs on."""

    def __init__(self, url, cfg, at=300, stall=0.2):
        super().__init__(url, cfg)
        self.at, self.stall, self.done, self.sample = at, stall, False, -1

    def write(self, command):
        super().write(command)
        self.sample = command.sample if command.trial == 1 else -1

    def read(self):
        if not self.done and self.sample >= self.at:
            self.done = True
            time.sleep(self.stall)
        return super().read()


@pytest.fixture
def roomy_rig():
    """A rig whose own limits are the session's: the arm runs on under the command held
    through a stall (longer than asked when the machine is loaded) without reaching them."""
    r = Rig("realtime.watchdog=0.3", "rig.joint_min=[-6,-6]", "rig.joint_max=[6,6]", "rig.max_velocity=100")
    yield r
    r.kill()


def test_through_a_pause_of_the_controller_alone_the_trial_keeps_the_rigs_time(roomy_rig, tmp_path):
    """late_policy "device": the rig's clock ran on through the controller's 200 ms stall, so the
    trial skips the samples the rig took meanwhile (it does not fall behind the arm). (Less than
    all 200: a pause of this machine inside the stall may freeze the rig too.)"""
    cfg = load_config(preset="impedance", overrides=SESSION + ["simulation.iterations=1"])
    t, holder, _ = session_in_thread(cfg, StallingUdp(roomy_rig.url, cfg), tmp_path)
    t.join(60)
    rt = holder["result"].realtime
    assert rt["supervisor"] == "running", rt["stop_reason"]
    assert rt["skipped_samples"] >= 80, rt


def test_killing_the_rig_mid_trial_stops_cleanly_and_keeps_the_trials(rig, tmp_path):
    # a staleness limit of 1 s, not 0.3: a pause of this machine's kind must not stop trial 1
    # before the kill (a full-suite run failed here once, after about the 30 s of the wait
    # below, its message lost; the assertion now says why trial 1 did not end)
    cfg = load_config(
        preset="impedance",
        overrides=SESSION + ["safety.stale_cycles=1000", "safety.max_skipped_samples=1000", "safety.max_round_trip=1"],
    )
    first_done = threading.Event()
    t, holder, _ = session_in_thread(cfg, UdpDevice(rig.url, cfg), tmp_path, lambda k, m: first_done.set())
    assert first_done.wait(30), "result" in holder and holder["result"].realtime.get("stop_reason")
    time.sleep(0.5)  # into trial 2
    rig.proc.send_signal(signal.SIGKILL)
    t.join(30)
    r = holder["result"]
    assert r.realtime["supervisor"] == "stopped" and "stale" in r.realtime["stop_reason"], r.realtime["stop_reason"]
    stop = [e for e in r.events if e["event"] == "protective_stop"][0]
    assert stop["trial"] == 2 and "sensor data lost or stale for 1000 cycles" in stop["detail"]
    assert [it["k"] for it in r.iterations] == [1]
    assert (tmp_path / "trials" / "trial_0001.npz").is_file()
    assert r.trials[-1].k == 2 and not r.trials[-1].completed
    assert any('"protective_stop"' in line for line in (tmp_path / "events.jsonl").read_text().splitlines())


def test_killing_the_controller_makes_the_rig_vent_within_its_watchdog(tmp_path):
    """`rehab-ilc rig run` killed mid-trial (SIGKILL: no clean-up at all): the rig vents once
    its watchdog time of its own periods passes without a command, and what the controller saved
    reopens. (100 ms here rather than the default 20 ms: this machine's kind pauses processes for
    tens of milliseconds now and then, which trips a 20 ms watchdog before the kill.)"""
    rig = Rig("realtime.watchdog=0.1")
    try:
        out = tmp_path / "run"
        ctl = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "rehab_ilc.cli",
                "rig",
                "run",
                "--preset",
                "impedance",
                "--rig",
                rig.url,
                "--out",
                str(out),
                "--no-figures",
                "-q",
                *sum((["--set", s] for s in SESSION[1:] + ["simulation.iterations=20"]), []),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        end = time.monotonic() + 60
        while not (out / "trials" / "trial_0001.npz").is_file() and time.monotonic() < end:
            assert ctl.poll() is None, (out / "events.jsonl").read_text()
            time.sleep(0.02)
        time.sleep(0.4)
        assert ctl.poll() is None and not any(line.startswith("rig: watchdog") for line in rig.lines)
        ctl.send_signal(signal.SIGKILL)
        ctl.wait(10)
        line = rig.wait_for(r"rig: watchdog")
        ms = float(re.search(r"no command for (\d+) ms of the rig's periods", line).group(1))
        assert 100 < ms <= 101
        # the controller was killed: rebuild its results from what it saved as it went
        assert recovered_trials(out) >= 1
    finally:
        rig.kill()


def _raw_socket():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


def _received(sock) -> list[bytes]:
    return [data for data, _ in packets.datagrams(sock)]


class Recording(UdpDevice):
    """A controller that keeps a copy of every packet it sends: what an eavesdropper would hold."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.sent_packets: list[bytes] = []

    def _send(self, mode, trial, sample, values):
        seq = self.seq
        super()._send(mode, trial, sample, values)
        self.sent_packets.append(packets.encode_command(self.key, self.session, seq, 0.0, mode, trial, sample, values))


def _attacks(sock, rig_port, session, captured, rng, n):
    """``n`` hostile packets to the rig from ``sock``: garbage, forged commands of 500 N m (a
    guessed and the real session id, random tags), forged resets, untagged controls, and replays
    of the controller's own captured packets."""
    addr = ("127.0.0.1", rig_port)
    for i in range(n):
        kind = i % 6
        if kind == 0:
            data = os.urandom(int(rng.integers(1, 200)))
        elif kind == 1:
            data = packets.encode_command(
                os.urandom(32), session, 10**9 + i, 0.0, packets.M_TORQUE, 1, 5, (500.0, 500.0, 0.0, 0.0)
            )
        elif kind == 2:
            data = packets.encode_command(
                os.urandom(32), int(rng.integers(1, 2**32)), i, 0.0, packets.M_TORQUE, 1, 5, (500.0, -500.0, 0.0, 0.0)
            )
        elif kind == 3:
            data = packets.encode_control(None, 0, i, 0.0, packets.C_RESET)
        elif kind == 4:
            data = packets.encode_control(os.urandom(32), session, 10**9 + i, 0.0, packets.C_RESET)
        else:
            data = captured[int(rng.integers(0, len(captured)))] if captured else b"x"
        try:
            sock.sendto(data, addr)
        except OSError:
            pass


def test_a_stranger_without_the_key_moves_nothing_and_cannot_clear_the_latch(rig):
    """No controller running: a stranger e-stops the rig (anyone may), then tries to reset it and
    to drive it with 20 N m for 0.4 s from its own socket. The latch holds, the arm does not move,
    and the stranger never hears a sensor packet."""
    cfg = load_config(preset="impedance")
    dev = UdpDevice(rig.url, cfg)
    dev.open()
    q0 = dev.read().truth[0:2].copy()  # where the vented arm rests on its brakes
    dev.close()
    s = _raw_socket()
    try:
        addr = ("127.0.0.1", rig.port)
        s.sendto(packets.encode_control(None, 0, 0, 0.0, packets.C_ESTOP, os.urandom(16)), addr)
        rig.wait_for(r"rig: estop")
        rng = np.random.default_rng(3)
        end = time.monotonic() + 0.4
        i = 0
        while time.monotonic() < end:
            s.sendto(packets.encode_control(None, 0, i, 0.0, packets.C_RESET), addr)
            s.sendto(
                packets.encode_command(
                    os.urandom(32), int(rng.integers(1, 2**32)), i, 0.0, packets.M_TORQUE, 1, i, (20.0, 20.0, 0.0, 0.0)
                ),
                addr,
            )
            # a HELLO under a wrong key, and a command in session 0
            s.sendto(
                packets.encode_hello(
                    os.urandom(32),
                    time.monotonic(),
                    packets.H_SESSION,
                    os.urandom(16),
                    packets.Description(0, 1, 1e-3, *(bytes(8),) * 4),
                ),
                addr,
            )
            s.sendto(packets.encode_command(None, 0, i, 0.0, packets.M_TORQUE, 1, i, (20.0, 20.0, 0.0, 0.0)), addr)
            i += 1
            time.sleep(0.002)
        heard = _received(s)
        # what the stranger heard: only the e-stop's acknowledgements, no sensor packet
        assert heard and all(packets.header(d)[0].kind == packets.ACK for d in heard)
        dev = UdpDevice(rig.url, cfg)
        dev.open()
        try:
            m = dev.read()
            assert m.flags & packets.F_ESTOP and m.flags & packets.F_VENTED  # the latch held
            np.testing.assert_array_equal(m.truth[0:2], q0)  # not moved at all
            assert np.all(m.truth[16:20] == 0.0)  # and carries no torque
        finally:
            dev.close()
        port = s.getsockname()[1]
        assert not any(re.search(rf"rig: (reset|session: .*:{port})", line) for line in rig.lines)
    finally:
        s.close()


def test_packets_of_strangers_and_replays_are_dropped_and_counted_on_both_sides(rig):
    cfg = load_config(preset="impedance")
    dev = Recording(rig.url, cfg)
    dev.open()
    s = _raw_socket()
    try:
        for i in range(20):
            dev.write(Command(packets.M_TORQUE, np.zeros(4), 0, i))
            time.sleep(0.002)
        time.sleep(0.02)  # the rig's newest packet then counts every command sent so far
        dev.read()
        dropped0 = dev.rig_dropped
        # to the rig: a replay of the controller's own command from another port, and from its own
        s.sendto(dev.sent_packets[3], dev.address)
        dev.sock.sendto(dev.sent_packets[3], dev.address)
        # a forged 99 N m command in the right session with a wrong tag, from the controller's port
        dev.sock.sendto(
            packets.encode_command(
                os.urandom(32), dev.session, dev.seq + 5, 0.0, packets.M_TORQUE, 1, 5, (99.0, 99.0, 0.0, 0.0)
            ),
            dev.address,
        )
        for i in range(10):
            dev.write(Command(packets.M_VENT, np.zeros(4), 0, i))
            time.sleep(0.003)
        time.sleep(0.02)
        m = dev.read()
        assert dev.rig_dropped - dropped0 == 3, (dropped0, dev.rig_dropped)
        assert dev.rig_accepted == dev.sent  # the controller's own commands, every one, and nothing else
        assert np.all(m.truth[16:20] == 0.0) and np.all(m.truth[2:4] == 0.0)  # the 99 N m moved nothing
        assert _received(s) == []  # the replaying stranger is not the rig's peer
        # to the controller: garbage, a forged sensor packet (seq 2^64 - 1) from another port, the
        # rig's own packet replayed, a packet of another kind: its socket is connected to the
        # rig's session port, so the kernel delivers none of them
        me = ("127.0.0.1", dev.port)
        forged = packets.encode_sensor(
            os.urandom(32), dev.session, 2**64 - 1, 0.0, (9.0,) * 10, (9.0,) * 6, 0, (0, 0, 0), None
        )
        for data in (b"\x00" * 7, forged, packets.encode_control(None, 0, 0, 0.0, packets.C_RESET), os.urandom(120)):
            s.sendto(data, me)
        time.sleep(0.02)
        m = dev.read()
        assert m.q[0] != 9.0
        d = dev.stats.dropped
        assert d == {}, d
        # the session goes on: newer sensor packets still accepted after the forged huge seq
        seq = m.seq
        time.sleep(0.02)
        assert dev.read().seq > seq
    finally:
        s.close()
        dev.close()


def test_a_session_under_a_flood_of_hostile_packets_completes_and_learns(rig, tmp_path):
    """Forged, replayed and 500 N m packets at about 2 kHz through a whole session: it completes,
    learns as without them, the rig counts them dropped, and the stranger receives no sensor packet."""
    cfg = load_config(
        preset="impedance", overrides=SESSION + ["simulation.iterations=4", "realtime.rest=1.0", "realtime.run_up=0.6"]
    )
    dev = Recording(rig.url, cfg)
    t, holder, _ = session_in_thread(cfg, dev, tmp_path)
    s = _raw_socket()
    rng = np.random.default_rng(11)
    sent = 0
    heard = []
    try:
        forged_sensor = False
        while t.is_alive():
            if dev.session:
                _attacks(s, rig.port, dev.session, dev.sent_packets[-50:], rng, 4)
                sent += 4
                if not forged_sensor and len(dev.sent_packets) > 2000:  # mid-session, to the controller
                    s.sendto(
                        packets.encode_sensor(
                            os.urandom(32), dev.session, 2**64 - 1, 0.0, (9.0,) * 10, (9.0,) * 6, 0, (0, 0, 0), None
                        ),
                        ("127.0.0.1", dev.port),
                    )
                    forged_sensor = True
            heard += _received(s)
            time.sleep(0.002)
        t.join(60)
    finally:
        heard += _received(s)
        s.close()
    r = holder["result"]
    assert r.realtime["supervisor"] == "running", r.realtime["stop_reason"]
    assert [it["k"] for it in r.iterations] == [1, 2, 3, 4]
    res = [it["rms_impedance_residual"][0] for it in r.iterations]
    assert min(res[1:]) < 0.7 * res[0], res
    assert sent > 1000
    assert all(packets.header(d)[0].kind != packets.SENSOR for d in heard)
    link = r.realtime["link"]
    assert link["packets_dropped_by_rig"] >= 0.9 * sent - 100, (link, sent)
    # the forged sensor packet never reached the controller (its socket is connected to the rig)
    assert forged_sensor and link["sensor_dropped"] == {}, link


def test_a_second_controller_is_refused_while_one_holds_the_rig(rig):
    from rehab_ilc.realtime.device import DeviceError

    cfg = load_config(preset="impedance")
    first = UdpDevice(rig.url, cfg)
    first.open()
    try:
        second = UdpDevice(rig.url, cfg, connect_timeout=1.0)
        with pytest.raises(DeviceError, match="serving another controller"):
            second.open()
        first.write(Command(packets.M_VENT, np.zeros(4)))
    finally:
        first.close()
    # released: the next controller gets the rig at once
    third = UdpDevice(rig.url, cfg)
    third.open()
    third.close()


@pytest.mark.parametrize("rig_preset, fields", [("robust", ["patient.enabled"]), ("impedance-pam", ["actuator.kind"])])
def test_a_controller_configured_for_another_arm_is_refused_naming_the_fields(rig_preset, fields):
    from rehab_ilc.realtime.device import DeviceError

    other = Rig("realtime.watchdog=0.3", preset=rig_preset)
    try:
        dev = UdpDevice(other.url, load_config(preset="impedance"))
        with pytest.raises(DeviceError, match="different arms") as err:
            dev.open()
        for f in fields:
            assert f in str(err.value)
        other.wait_for(r"rig: refused: .*configured differently")
        assert not any("rig: session:" in line for line in other.lines)
    finally:
        other.kill()


def _until(dev, done, command, timeout=5.0):
    """Send ``command`` every 2 ms until a measurement satisfies ``done`` (the rig acts on the
    commands at its own ticks, and a loaded machine may delay them); returns that measurement."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        dev.write(command)
        time.sleep(0.002)
        m = dev.read()
        if done(m):
            return m
    raise AssertionError(f"no such measurement within {timeout} s: {m}")


def test_the_rig_clamps_commands_and_vents_on_its_own_limits():
    """Whatever the controller commands: torques beyond rig.max_torque are clamped, a velocity
    beyond rig.max_velocity vents and latches the rig (the arm stops and carries no torque)."""
    rig = Rig("realtime.watchdog=0.3", "rig.max_torque=[5,5]", "rig.max_velocity=1.5")
    cfg = load_config(preset="impedance", overrides=["rig.max_torque=[5,5]", "rig.max_velocity=1.5"])
    dev = UdpDevice(rig.url, cfg)
    dev.open()
    try:
        m = _until(dev, lambda m: m.truth[16] != 0.0, Command(packets.M_TORQUE, np.array([500.0, -500.0, 0.0, 0.0])))
        assert m.truth[16] == 5.0 and m.truth[17] == -5.0  # clamped, not applied
        end = time.monotonic() + 5
        while not dev.read().flags & packets.F_LIMIT and time.monotonic() < end:
            dev.write(Command(packets.M_TORQUE, np.array([500.0, -500.0, 0.0, 0.0]), 0, 0))
            time.sleep(0.002)
        rig.wait_for(r"rig: limit: joint \d velocity .* above the rig's rig.max_velocity")
        for _ in range(20):
            dev.write(Command(packets.M_TORQUE, np.array([5.0, 5.0, 0.0, 0.0]), 0, 0))
            time.sleep(0.002)
        m = dev.read()
        assert m.flags & packets.F_LIMIT and m.flags & packets.F_VENTED
        assert np.all(m.truth[16:20] == 0.0) and np.all(m.truth[2:4] == 0.0)
    finally:
        dev.close()
        rig.kill()


def _stall_until_vented(dev, reading, within=0.9):
    """The controller stalls: no command from here on. Reads the rig until it vents on a limit
    (or ``within`` s pass, short of a 1 s watchdog); returns the last measurement and the
    largest ``reading(m)`` seen."""
    t0, peak, m = time.monotonic(), 0.0, None
    while time.monotonic() - t0 < within:
        m = dev.read()
        peak = max(peak, reading(m))
        if m.flags & packets.F_LIMIT:
            break
        time.sleep(0.001)
    return m, peak


def test_a_stalled_controller_cannot_take_the_arm_past_its_sessions_limits():
    """The session's own limits (the controller's safety.joint_min/joint_max, a therapist's)
    hold on the rig's side: a controller that commands a large torque and then stalls, within
    a long watchdog, finds the arm vented at its joint limit plus rig.limit_margin, not at the
    rig's own +-3 rad."""
    rig = Rig("realtime.watchdog=1.0", preset="robust")
    limits = ["safety.joint_min=[-0.6,-3]", "safety.joint_max=[0.6,3]", "safety.max_velocity=18"]
    cfg = load_config(preset="robust", overrides=limits)
    dev = UdpDevice(rig.url, cfg)
    dev.open()
    try:
        assert np.allclose(dev.rig_limits.joint_min, (-0.7, -3.0)) and np.allclose(dev.rig_limits.joint_max, (0.7, 3.0))
        assert dev.link_report()["rig_limits"]["joint_max"] == list(dev.rig_limits.joint_max)
        push = Command(packets.M_TORQUE, np.array([20.0, 0.0, 0.0, 0.0]))
        _until(dev, lambda m: m.truth is not None and m.truth[16] == 20.0, push)
        # the rig's watchdog (1 s) would vent only after the arm had passed its own 3 rad
        m, q_max = _stall_until_vented(dev, lambda m: abs(float(m.truth[0])))
        assert m.flags & packets.F_LIMIT and m.flags & packets.F_VENTED and not m.flags & packets.F_WATCHDOG, m.flags
        line = rig.wait_for(r"rig: limit: joint 1 angle .* outside the session's")
        assert "[-0.7, 0.7]" in line, line
        # vented within a period of crossing 0.7 rad: the arm went no further than a period's travel
        time.sleep(0.05)
        q_max = max(q_max, abs(float(dev.read().truth[0])))
        assert 0.7 < q_max < 0.75, q_max
    finally:
        dev.close()
        rig.kill()


def test_a_stalled_controller_cannot_press_on_the_patient_past_its_sessions_force_limit():
    """The session's force cap (the controller's safety.max_contact_force, a therapist's) holds
    on the rig's side: a controller that pushes the arm against the patient and then stalls,
    within a long watchdog, finds the rig vented at the cap plus rig.force_margin (5 N), the
    force no further than a period's rise past it."""
    rig = Rig("realtime.watchdog=1.0")
    cfg = load_config(preset="impedance", overrides=["safety.max_contact_force=8"])
    dev = UdpDevice(rig.url, cfg)
    dev.open()
    try:
        assert dev.rig_limits.max_contact_force == 13.0
        assert dev.link_report()["rig_limits"]["max_contact_force"] == 13.0
        push = Command(packets.M_TORQUE, np.array([0.0, 6.0, 0.0, 0.0]))
        _until(dev, lambda m: m.truth is not None and m.truth[17] == 6.0, push)
        m, f_max = _stall_until_vented(dev, lambda m: float(np.hypot(*m.force)))
        assert m.flags & packets.F_LIMIT and m.flags & packets.F_VENTED and not m.flags & packets.F_WATCHDOG, (
            m.flags,
            f_max,
        )
        line = rig.wait_for(r"rig: limit: contact force .* above the session's")
        assert "safety.max_contact_force + rig.force_margin = 13" in line, line
        # vented on the first reading past 13 N (which this side may not have read), and the
        # force this side read stayed within a period's rise of it
        assert 13.0 < float(re.search(r"contact force ([\d.]+) N", line).group(1)) < 14.0, line
        time.sleep(0.05)
        for _ in range(20):
            f_max = max(f_max, float(np.hypot(*dev.read().force)))
            time.sleep(0.002)
        assert f_max < 14.0, f_max
    finally:
        dev.close()
        rig.kill()


def test_after_the_watchdog_the_rig_is_vented_and_carries_no_torque(rig):
    cfg = load_config(preset="impedance")
    dev = UdpDevice(rig.url, cfg)
    dev.open()
    try:
        assert (
            _until(dev, lambda m: m.truth[16] != 0.0, Command(packets.M_TORQUE, np.array([3.0, 3.0, 0.0, 0.0]))).truth[
                16
            ]
            == 3.0
        )
        rig.wait_for(r"rig: watchdog", timeout=5)
        time.sleep(0.05)
        m = dev.read()
        assert m.flags & packets.F_WATCHDOG and m.flags & packets.F_VENTED
        assert np.all(m.truth[16:20] == 0.0) and np.all(m.truth[2:4] == 0.0)
    finally:
        dev.close()


def test_estop_stops_the_arm_and_latches_until_reset(rig, tmp_path):
    # the e-stop lands in the long rest after trial 1 (each trial follows a rest), the arm held
    # still: a controller starved of CPU while `rig stop` starts cannot then make the reference
    # jump and drive the arm into the rig's own limits first, a stop for another reason
    cfg = load_config(preset="impedance", overrides=SESSION + ["realtime.rest=10"])
    first_done = threading.Event()
    t, holder, _ = session_in_thread(cfg, UdpDevice(rig.url, cfg), tmp_path, lambda k, m: first_done.set())
    assert first_done.wait(60)
    time.sleep(0.5)
    done = subprocess.run(
        [sys.executable, "-m", "rehab_ilc.cli", "rig", "stop", "--rig", rig.url],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0
    t.join(30)
    r = holder["result"]
    assert "emergency stop" in r.realtime["stop_reason"]
    rig.wait_for(r"rig: estop")
    # the arm stops (the vented arm rests on its brakes) and commands no longer move it
    dev = UdpDevice(rig.url, cfg)
    dev.open()
    try:
        for i in range(30):
            dev.write(Command(packets.M_TORQUE, np.array([5.0, 5.0, 0.0, 0.0]), 0, i))
            time.sleep(0.002)
        m = dev.read()
        assert m.flags & packets.F_ESTOP and np.all(m.truth[2:4] == 0.0)  # true velocities: the arm is still
    finally:
        dev.close()
    # a session on the latched rig is refused, saying why and what clears it, and records nothing
    out = tmp_path / "latched"
    sets = sum((["--set", s] for s in SESSION), [])
    done = _cli("rig", "run", "--preset", "impedance", "--rig", rig.url, "--out", str(out), "-q", *sets)
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert "the rig is latched (vented by an emergency stop) since before this session" in done.stderr
    assert f"rehab-ilc rig reset --rig {rig.url}" in done.stderr and "watchdog" not in done.stderr
    assert not out.exists()
    dev = UdpDevice(rig.url, cfg)
    dev.open()
    try:
        admin(rig.url, packets.C_RESET)  # stage 1 of the restart
        rig.wait_for(r"rig: reset")
        for i in range(30):
            dev.write(Command(packets.M_TORQUE, np.array([5.0, 5.0, 0.0, 0.0]), 0, i))
            time.sleep(0.002)
        m = dev.read()
        assert not m.flags & packets.F_ESTOP and np.any(m.truth[2:4] != 0.0)  # it moves again
    finally:
        dev.close()


# ---- the rig commands ---------------------------------------------------------------------------
def _free_port():
    s = _raw_socket()
    port = s.getsockname()[1]
    s.close()
    return port


def _cli(*args, timeout=120):
    return subprocess.run(
        [sys.executable, "-m", "rehab_ilc.cli", *args], capture_output=True, text=True, timeout=timeout
    )


def test_stop_and_reset_say_so_only_when_the_rig_confirmed(rig, tmp_path):
    nobody = f"udp://127.0.0.1:{_free_port()}"
    done = _cli("rig", "stop", "--rig", nobody, "--timeout", "0.3")
    assert done.returncode == 1 and "no rig confirmed the e-stop" in done.stderr, done.stderr
    done = _cli("rig", "reset", "--rig", nobody)
    assert done.returncode == 1 and "--key-file" in done.stderr
    # the stop needs no key: run it with a key path that does not exist
    env = {**os.environ, "REHAB_ILC_RIG_KEY_FILE": str(tmp_path / "none.key")}
    done = subprocess.run(
        [sys.executable, "-m", "rehab_ilc.cli", "rig", "stop", "--rig", rig.url],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert done.returncode == 0 and "e-stop confirmed" in done.stdout, done.stderr
    # a reset with another key is not one
    from rehab_ilc.realtime.link import create_key

    create_key(tmp_path / "wrong.key")
    done = _cli("rig", "reset", "--rig", rig.url, "--key-file", str(tmp_path / "wrong.key"))
    assert done.returncode == 1 and "no rig answers" in done.stderr
    assert not any("rig: reset" in line for line in rig.lines)
    done = _cli("rig", "reset", "--rig", rig.url)
    assert done.returncode == 0 and "reset confirmed" in done.stdout, done.stderr
    rig.wait_for(r"rig: reset")
    done = _cli("rig", "shutdown", "--rig", rig.url)
    assert done.returncode == 0 and "shutdown confirmed" in done.stdout, done.stderr
    assert rig.proc.wait(10) == 0


def test_rig_run_refuses_a_used_directory_and_leaves_none_when_no_rig_answers(tmp_path):
    used = tmp_path / "used"
    used.mkdir()
    (used / "cycles.bin").write_bytes(b"\0" * 8)
    done = _cli("rig", "run", "--preset", "impedance", "--out", str(used))
    assert done.returncode == 2 and "--out" in done.stderr and "not empty" in done.stderr
    assert sorted(p.name for p in used.iterdir()) == ["cycles.bin"]
    out = tmp_path / "new"
    port = _free_port()
    # a key for that port, so that it is the rig that is missing, not the key
    from rehab_ilc.realtime.link import create_key

    create_key(tmp_path / "k.key")
    done = _cli(
        "rig",
        "run",
        "--preset",
        "impedance",
        "--rig",
        f"udp://127.0.0.1:{port}",
        "--key-file",
        str(tmp_path / "k.key"),
        "--out",
        str(out),
        "--set",
        "realtime.preflight=0",
    )
    assert done.returncode == 2 and "no rig answers" in done.stderr, done.stderr
    assert f"rig serve --preset impedance --port {port}" in done.stderr
    assert not out.exists()
    done = _cli("rig", "serve", "--preset", "impedance", "--duration", "nan")
    assert done.returncode == 2 and "--duration" in done.stderr and "Traceback" not in done.stderr


def test_sigterm_to_rig_run_vents_the_arm_and_saves_the_completed_trials(tmp_path):
    import json

    # the rig's longest watchdog: a pause of this shared machine (the rig itself ran 133-215 ms
    # late under the suite's load) must not vent the arm before the controller's own stop does
    rig = Rig("realtime.watchdog=1.0")
    try:
        out = tmp_path / "run"
        ctl = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "rehab_ilc.cli",
                "rig",
                "run",
                "--preset",
                "impedance",
                "--rig",
                rig.url,
                "--out",
                str(out),
                "--no-figures",
                "-q",
                *sum((["--set", s] for s in SESSION[1:] + ["simulation.iterations=20"]), []),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        end = time.monotonic() + 60
        while not (out / "trials" / "trial_0001.npz").is_file() and time.monotonic() < end:
            assert ctl.poll() is None, ctl.stderr.read()
            time.sleep(0.02)
        time.sleep(0.3)
        ctl.send_signal(signal.SIGTERM)
        assert ctl.wait(60) == 128 + signal.SIGTERM, ctl.stderr.read()
        rig.wait_for(r"rig: vent: the controller commanded the safe state")
        rig.wait_for(r"rig: session_end")
        s = json.loads((out / "summary.json").read_text())
        assert s["interrupted"] is True and "SIGTERM" in s["interrupted_reason"]
        assert len(s["iterations"]) >= 1 and "emergency stop (SIGTERM)" in s["realtime"]["stop_reason"]
        assert not any(line.startswith("rig: watchdog") for line in rig.lines)  # vented by the controller, in time
    finally:
        rig.kill()


def test_the_rigs_force_check_reads_its_unfiltered_sensor(tmp_path):
    """A rig whose force filter is at 0.01 Hz (a setting the config refuses, built here past
    validation) reads the controller's force at a tenth of the true one; its own check reads the
    sensor before that filter, so the elbow pushing the patient with 6 N m vents the rig where
    the true force passes its 25 N (at most 1 N above: the 0.2 N sensor noise, one period's
    rise), while the filtered force stays below 5 N. In process, period by period."""
    import math

    from rehab_ilc.realtime.rig import RigServer

    cfg = load_config(preset="impedance", overrides=["rig.max_contact_force=25"])
    cfg = cfg.model_copy(update={"contact": cfg.contact.model_copy(update={"sensor_cutoff": 0.01})})
    rig = RigServer(cfg, 0, log=None, key_file=tmp_path / "rig.key")
    try:
        rig.state_flags, rig.active, rig.mode = 0, True, packets.M_TORQUE
        rig.cmd[:] = [0.0, -6.0, 0.0, 0.0]
        true_peak = filtered_peak = 0.0
        for _ in range(3000):
            rig.tick += 1
            rig._step()
            rig._sense_and_send(0.0)
            true_peak = max(true_peak, math.hypot(*rig.arm.force))
            filtered_peak = max(filtered_peak, math.hypot(*rig.arm.meas[4:6]))
            if rig.state_flags & packets.F_LIMIT:
                break
        assert rig.state_flags & packets.F_LIMIT and rig.state_flags & packets.F_VENTED
        assert "above the rig's rig.max_contact_force = 25" in rig.events[-1]["detail"]
        assert true_peak <= 25.0 + 1.0 and filtered_peak < 5.0
    finally:
        rig.close()
