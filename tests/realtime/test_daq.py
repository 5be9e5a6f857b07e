"""The NI-DAQmx backend through NI's own client library against the twin: NI's ``nidaqmx``
opens its tasks on the twin's PCI-6289 over NI's gRPC protocol; the channel map is refused
before anything is energised when it is wrong; the card's watchdog vents the valves when the
controller stops; inputs at their rail stop the read by name."""

import time

import numpy as np
import pytest

from rehab_ilc.io.config import ConfigError, load_config

pytest.importorskip("nidaqmx")
pytest.importorskip("grpc")

from rehab_ilc.realtime.daq import NidaqmxDevice  # noqa: E402
from rehab_ilc.realtime.daq_twin import Card, DaqmxError, DaqTwin, expand_channels  # noqa: E402
from rehab_ilc.realtime.device import Command, DeviceError  # noqa: E402
from rehab_ilc.realtime.packets import M_PRESSURE, M_TORQUE, M_VENT  # noqa: E402

DAQ = ["device.daq.device='Dev1'"]  # a [device.daq] section with the default wiring
# the card's watchdog: long enough for this process's reads through the twin in the same
# process (calls of a few ms, the GIL shared with the card's clock) under the suite's load
WATCHDOG = "device.daq.watchdog=0.3"


def _cfg(*extra):
    return load_config(preset="impedance-pam", overrides=[*DAQ, "simulation.iterations=1", *extra])


@pytest.fixture
def twin():
    server = DaqTwin(_cfg(WATCHDOG), port=0, log=lambda *_: None, pacing="wall")
    server.server.start()
    yield server
    server.close()


def _open(twin, **kw):
    dev = NidaqmxDevice(twin.card.cfg, address=f"127.0.0.1:{twin.port}", **kw)
    dev.open()
    return dev


def test_the_card_names_its_channels_as_a_pci_6289():
    assert expand_channels("Dev1/ai0:3", "Dev1") == ["Dev1/ai0", "Dev1/ai1", "Dev1/ai2", "Dev1/ai3"]
    assert expand_channels("Dev1/ao3, Dev1/ai31", "Dev1") == ["Dev1/ao3", "Dev1/ai31"]
    for bad in ("Dev1/ai32", "Dev1/ao4", "Dev2/ai0", "ai0"):
        with pytest.raises(DaqmxError):
            expand_channels(bad, "Dev1")


@pytest.mark.parametrize(
    ("override", "named"),
    [
        ("device.daq.valves.channels=['Dev1/ao0', 'Dev1/ao1', 'Dev1/ao2']", "device.daq.valves.channels"),
        ("device.daq.valves.channels=['Dev1/ao0', 'Dev1/ao1', 'Dev1/ao2', 'Dev1/ao4']", "valves.channels[3]"),
        (
            "device.daq.pressure.channels=['Dev1/ai0', 'Dev1/ai1', 'Dev1/ai2', 'Dev1/ai8']",
            "angles.channels[0]: 'Dev1/ai8' is also device.daq.pressure.channels[3]",
        ),
        ("device.daq.angles.channels=['Dev1/ao0', 'Dev1/ai9']", "angles.channels[0]"),
        ("device.daq.valves.vent=-1.0", "device.daq.valves.vent"),
        ("device.daq.force.range=[1.0, -1.0]", "range"),
        ("device.daq.valves.range=[0.0, 12.0]", "device.daq.valves.range"),
        ("device.daq.angles.per_volt=[0.1, 0.5]", "device.daq.angles.range: joint 1"),
        ("device.daq.pressure.bar_per_volt=0.5", "device.daq.pressure.range"),
        ("device.daq.force.calibration=[[200.0, 0.0, 0.0], [0.0, 1.0, 0.0]]", "device.daq.force.range"),
    ],
)
def test_a_wrong_channel_map_is_refused_naming_the_key(override, named):
    with pytest.raises(ConfigError, match=named.replace("[", r"\[").replace("]", r"\]")):
        _cfg(override)


def test_open_leaves_the_valves_vented_and_the_watchdog_armed(twin):
    card = twin.card
    dev = _open(twin)
    try:
        vent = card.cfg.device.daq.valves.vent
        assert [card.ao[n] for n in card.valve_ao] == [vent] * 4
        names = set(card.tasks)
        assert {"rehab_ilc-valves", "rehab_ilc-sensors", "rehab_ilc-watchdog"} <= names
        wd = card.tasks["rehab_ilc-watchdog"]
        assert sorted(wd.expiration) == sorted(card.cfg.device.daq.valves.channels)
        assert set(wd.expiration.values()) == {vent}
        assert not wd.started  # armed by the loop's first read: the session's set-up does not trip it
        m = dev.read()
        assert wd.started
        assert m.q.shape == m.qd.shape == m.force.shape == (2,) and m.pressure.shape == (4,)
    finally:
        dev.close()
    assert not card.tasks  # every task cleared


def test_a_read_gives_the_arm_through_the_channel_map_and_seq_counts_samples(twin):
    card = twin.card
    dev = _open(twin)
    try:
        first = dev.read()
        time.sleep(0.05)  # the card goes on sampling while nobody reads
        m = dev.read()
        dt = card.cfg.simulation.dt
        assert m.seq - first.seq >= int(0.8 * 0.05 / dt)  # by samples the card took, not by reads
        with card.lock:
            truth_q = card.arm.meas[0:2].copy()
        # the arm rests on its brakes (vented): the sample read is the sensors' reading through
        # 18 bits over 20 V at 0.5 rad/V, a few converter steps from the twin's own
        step = 20.0 / (2**18 - 1) * 0.5
        np.testing.assert_allclose(m.q, truth_q, atol=3 * step)
        assert np.all(np.abs(m.pressure) < 0.01)
    finally:
        dev.close()


def test_with_imu_angles_the_card_reads_the_imus_fusion():
    """``[imu]`` on the twin: its angle inputs carry the IMUs' fused angles (imufusion), a
    fraction of a degree from the true ones of the arm resting on its brakes."""
    pytest.importorskip("imufusion")
    imu = ["imu.enabled=true", "noise.position_quantum=0", "noise.velocity_std=0"]
    server = DaqTwin(_cfg(WATCHDOG, *imu), port=0, log=lambda *_: None, pacing="wall")
    server.server.start()
    try:
        dev = _open(server)
        try:
            dev.read()
            time.sleep(0.05)
            m = dev.read()
            card = server.card
            with card.lock:
                assert card.arm.imu is not None
                true_q = card.arm.x[0:2].copy()
        finally:
            dev.close()
    finally:
        server.close()
    off = np.abs(m.q - true_q)
    assert np.all(off > 0) and np.all(off < np.radians(0.5))


def test_set_points_reach_the_valves_and_the_muscles_fill(twin):
    card = twin.card
    dev = _open(twin)
    try:
        v = card.cfg.device.daq.valves
        target = np.array([1.5, 1.5, 1.0, 1.0])  # antagonists alike: the arm stays near its posture
        for _ in range(300):
            dev.read()
            dev.write(Command(M_PRESSURE, target))
        with card.lock:
            volts = np.array([card.ao[n] for n in card.valve_ao])
        np.testing.assert_allclose(volts, v.offset + target / v.bar_per_volt)
        m = dev.read()
        assert np.all(m.pressure > 0.5 * target)  # through the valves' lag and dead time
    finally:
        dev.close()


def test_the_cards_watchdog_vents_the_valves_when_the_controller_stops(twin):
    card = twin.card
    dev = _open(twin)
    vent = card.cfg.device.daq.valves.vent
    timeout = card.cfg.device.daq.watchdog
    try:
        for _ in range(20):
            dev.read()
            dev.write(Command(M_PRESSURE, np.full(4, 3.0)))
        assert not card.expired and all(card.ao[n] != vent for n in card.valve_ao)
        stopped = time.monotonic()
        while not card.expired and time.monotonic() - stopped < 2.0:  # the controller hangs
            time.sleep(0.002)
        took = time.monotonic() - stopped
        assert card.expired and [card.ao[n] for n in card.valve_ao] == [vent] * 4
        assert took < timeout + 0.05
        with pytest.raises(DeviceError, match="NI-DAQmx write"):
            dev.write(Command(M_PRESSURE, np.full(4, 3.0)))  # refused until the expiration is cleared
    finally:
        dev.close()


def test_an_input_at_its_rail_stops_the_read_naming_the_channel_and_vents(twin):
    card = twin.card
    dev = _open(twin)
    try:
        dev.write(Command(M_PRESSURE, np.full(4, 1.0)))
        dev.read()
        with card.lock:  # the elbow's angle sensor's wire breaks: its input sits at the rail
            card.stuck["Dev1/ai9"] = 10.0
        with pytest.raises(DeviceError, match=r"device\.daq\.angles\.channels\[1\] \(Dev1/ai9\)"):
            for _ in range(5):
                dev.read()
        time.sleep(0.01)
        assert [card.ao[n] for n in card.valve_ao] == [card.cfg.device.daq.valves.vent] * 4
    finally:
        dev.close()


def test_commands_outside_the_valves_reach_are_refused_and_safe_state_never_raises(twin):
    dev = _open(twin)
    try:
        with pytest.raises(DeviceError, match=r"valve 2 \(Dev1/ao2\).*outside device\.daq\.valves\.range"):
            dev.write(Command(M_PRESSURE, np.array([1.0, 1.0, 99.0, 1.0])))
        with pytest.raises(DeviceError, match="torque command is refused"):
            dev.write(Command(M_TORQUE, np.zeros(4)))
        dev.write(Command(M_VENT, np.zeros(4)))
        dev.safe_state()
        dev.safe_state()
    finally:
        dev.close()
    dev.safe_state()  # closed: nothing to reach, still no error


def test_a_channel_the_card_does_not_have_is_refused_by_the_card_itself(twin):
    """NI's client opening a task by a name the PCI-6289 does not have gets the driver's error."""
    import grpc
    import nidaqmx

    ch = grpc.insecure_channel(f"127.0.0.1:{twin.port}")
    with (
        nidaqmx.Task("probe", grpc_options=nidaqmx.GrpcSessionOptions(ch, "probe")) as t,
        pytest.raises(nidaqmx.errors.DaqError) as err,
    ):
        t.ai_channels.add_ai_voltage_chan("Dev1/ai40")
    assert err.value.error_code == -200170
    ch.close()


def test_the_twin_needs_a_channel_map():
    with pytest.raises(ValueError, match=r"device\.daq"):
        Card(load_config(preset="impedance-pam"))


def test_the_twin_in_its_own_process_serves_nis_client_and_its_death_stops_the_read(tmp_path):
    """``rehab-ilc rig serve --as daq``: NI's client library talks to the twin's process over
    NI's protocol; when that process dies, the next read fails (the session stops) instead of
    returning a stale sample."""
    import subprocess
    import sys

    args = [sys.executable, "-m", "rehab_ilc.cli", "rig", "serve", "--as", "daq", "--preset", "impedance-pam"]
    args += ["--set", DAQ[0], "--set", "simulation.iterations=1", "--port", "0"]
    proc = subprocess.Popen(args, stderr=subprocess.PIPE, text=True)
    try:
        port = None
        for line in proc.stderr:
            if "on grpc 127.0.0.1:" in line:
                port = int(line.rsplit(":", 1)[1])
                break
        assert port, "the twin did not say where it serves"
        dev = NidaqmxDevice(_cfg(), address=f"127.0.0.1:{port}", read_timeout=0.5)
        dev.open()
        seqs = [dev.read().seq for _ in range(20)]
        assert seqs == sorted(seqs) and seqs[-1] > seqs[0]
        proc.kill()
        proc.wait(10)
        with pytest.raises(DeviceError, match="NI-DAQmx read"):
            dev.read()
        dev.close()
    finally:
        proc.kill()
        proc.wait(10)


# a short session: two trials, a shorter homing, the force limit wider (its controller yields
# at yield_fraction x max_contact_force: 36 N as the preset's; the limits have their own tests).
# The rests and run-ups stay: cut short, they leave the arm swinging into the next trial
SHORT = [
    "simulation.iterations=2",
    "realtime.preflight=0",
    "realtime.home_time=0.5",
    "safety.max_contact_force=60",
    "safety.yield_fraction=0.6",
    WATCHDOG,
]


def test_rig_run_through_nis_client_and_the_twin_learns_as_the_loop_on_the_simulated_arm(tmp_path):
    """``rig serve --as daq`` and ``rig run --rig daq://``: a session through NidaqmxDevice and NI's
    client library, on the card's (stepped) clock; its trials are those of the same loop on the
    in-process simulated arm run back to back (trials not reset: a rig's start where the run-up
    left the arm) within 5 % (the card's 18-bit converters, its own noise stream, its patient
    the first trial's: docs/daq.md), and summary.json names the card."""
    import json
    import subprocess
    import sys

    from rehab_ilc.realtime.device import SimulatedDevice
    from rehab_ilc.realtime.loop import RealtimeSession
    from rehab_ilc.testing.rig import Rig

    twin = Rig(*SHORT, preset="impedance-pam", as_="daq")
    out = tmp_path / "run"
    try:
        args = ["rig", "run", "--preset", "impedance-pam", "--rig", twin.url, "--out", str(out), "--no-figures"]
        proc = subprocess.run(
            [sys.executable, "-m", "rehab_ilc.cli", *args, *sum((["--set", s] for s in SHORT), [])],
            capture_output=True,
            text=True,
            timeout=300,
        )
    finally:
        twin.kill()
    assert proc.returncode == 0, proc.stderr
    s = json.loads((out / "summary.json").read_text())
    rt = s["realtime"]
    assert rt["device"] == {
        "backend": "nidaqmx",
        "server": twin.url.removeprefix("daq://"),
        "device": "Dev1",
        "product": "PCI-6289",
        "paced_by": "device",
    }
    assert rt["supervisor"] == "running" and rt["metrics_from"].startswith("measurements")
    # the recording's config holds the wiring the session ran on (the defaults: SHORT has none)
    assert "[device.daq]" in (out / "config.toml").read_text()
    cfg = load_config(preset="impedance-pam", overrides=SHORT)
    here = RealtimeSession(cfg, SimulatedDevice(cfg, reset_each_trial=False), realtime=False).run()
    daq = np.array([it["rms_error"] for it in s["iterations"]])
    sim = np.array([it["rms_error"] for it in here.iterations])
    assert daq.shape == sim.shape == (2, 2)
    np.testing.assert_allclose(daq, sim, rtol=0.05)
    assert np.all(daq[1] < 0.85 * daq[0])  # and it learns
    assert np.isfinite([it["rms_impedance_residual"] for it in s["iterations"]]).all()  # q'' from the rates


def test_a_sensor_at_its_rail_mid_session_is_a_protective_stop_naming_the_channel(tmp_path):
    """The elbow's angle sensor's wire breaks in trial 1: the session stops the arm (vented) with
    the channel's name as its reason, and keeps its record."""
    import json
    import threading

    from rehab_ilc.realtime.loop import RealtimeSession

    cfg = load_config(preset="impedance-pam", overrides=[*SHORT, "simulation.iterations=1"])
    server = DaqTwin(cfg, port=0, log=lambda *_: None)  # stepped: the session on the card's clock
    server.server.start()
    card = server.card
    try:
        dev = NidaqmxDevice(cfg, address=f"127.0.0.1:{server.port}")
        session = RealtimeSession(cfg, dev, out_dir=tmp_path)

        def pull_the_wire():
            while card.samples < 1200 and session.supervisor.running:
                time.sleep(0.01)
            with card.lock:
                card.stuck["Dev1/ai9"] = 10.0

        threading.Thread(target=pull_the_wire, daemon=True).start()
        result = session.run()
    finally:
        server.close()
    reason = result.realtime["stop_reason"]
    assert result.realtime["supervisor"] == "stopped"
    assert reason.startswith("the device failed: device.daq.angles.channels[1] (Dev1/ai9) reads 10 V"), reason
    assert [card.ao[n] for n in card.valve_ao] == [cfg.device.daq.valves.vent] * 4
    events = [json.loads(line) for line in (tmp_path / "events.jsonl").read_text().splitlines()]
    assert any(e["event"] == "protective_stop" and "Dev1/ai9" in e["detail"] for e in events)


def test_killing_rig_run_on_the_card_vents_it_by_its_watchdog_and_recover_keeps_the_trials(tmp_path):
    """``rig run --rig daq://`` killed mid-session (SIGKILL: no clean-up at all): the card's
    watchdog, not the controller, puts the valves at their vent values once its time passes
    without a reset, and ``rig recover`` rebuilds the results from what the session saved."""
    import re
    import signal
    import subprocess
    import sys

    from rehab_ilc.testing.rig import Rig, recovered_trials

    # short phases: the first trial is saved within seconds of cycles through gRPC
    session = [*SHORT, "simulation.iterations=20", "trajectory.duration=0.3", "realtime.home_time=0.2"]
    session += ["realtime.rest=0.3", "realtime.run_up=0.1", "realtime.run_down=0"]
    twin = Rig(*session, preset="impedance-pam", as_="daq")
    out = tmp_path / "run"
    try:
        args = ["rig", "run", "--preset", "impedance-pam", "--rig", twin.url, "--out", str(out), "--no-figures", "-q"]
        ctl = subprocess.Popen(
            [sys.executable, "-m", "rehab_ilc.cli", *args, *sum((["--set", s] for s in session), [])],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        end = time.monotonic() + 120
        while not (out / "trials" / "trial_0001.npz").is_file() and time.monotonic() < end:
            assert ctl.poll() is None, "rig run ended before its first trial was saved"
            time.sleep(0.02)
        assert not any("watchdog expired" in line for line in twin.lines)
        ctl.send_signal(signal.SIGKILL)
        ctl.wait(10)
        line = twin.wait_for(r"watchdog expired after", timeout=5.0)
        waited = float(re.search(r"after ([0-9.]+) s", line).group(1))
        assert 0.3 <= waited < 0.4  # device.daq.watchdog = 0.3 s, checked by the card every few ms
        assert recovered_trials(out) >= 1
    finally:
        twin.kill()
