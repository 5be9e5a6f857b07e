"""The CANopen backend through ``canopen`` and ``python-can`` against the twin's CiA 402 drives
(``canopen`` local nodes) on python-can's virtual bus: a session learns as the loop on the
in-process arm does; a drive that stops its heartbeat stops the session within the configured
time; the drives quick-stop when the controller's heartbeat stops; the map is refused by name."""

import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from rehab_ilc.io.config import ConfigError, load_config

pytest.importorskip("canopen")
pytest.importorskip("can")

from rehab_ilc.realtime.canopen import CanopenDevice  # noqa: E402
from rehab_ilc.realtime.canopen_twin import DriveTwin  # noqa: E402
from rehab_ilc.realtime.device import Command, DeviceError  # noqa: E402
from rehab_ilc.realtime.packets import M_PRESSURE, M_TORQUE  # noqa: E402

CANOPEN = ["device.canopen.master=127"]  # a [device.canopen] section with the default map
# a heartbeat timeout that a pause of this shared machine's threads does not reach (tenths of a
# second happen under the suite's load); the timing tests measure against it
SHORT = [
    *CANOPEN,
    "device.canopen.heartbeat_timeout=0.5",
    "simulation.iterations=2",
    "realtime.preflight=0",
    "realtime.home_time=0.5",
]


def _until(condition, timeout=1.0) -> bool:
    """Whether ``condition()`` holds within ``timeout`` s (the twin's drives take the bus's frames
    in its own thread)."""
    end = time.monotonic() + timeout
    while not condition() and time.monotonic() < end:
        time.sleep(0.001)
    return condition()


def _cfg(*extra):
    return load_config(preset="robust", overrides=[*SHORT, *extra])


@pytest.mark.parametrize(
    ("override", "named"),
    [
        ("device.canopen.nodes=[3, 3]", "device.canopen.nodes: two drives and the controller need three node ids"),
        ("device.canopen.master=1", "device.canopen.nodes"),
        ("device.canopen.nodes=[0, 2]", "device.canopen.nodes"),
        ("device.canopen.heartbeat_timeout=0.03", "device.canopen.heartbeat_timeout: at least two heartbeats"),
        ("device.canopen.rated_torque=[0, 10]", "device.canopen.rated_torque"),
    ],
)
def test_a_wrong_drive_map_is_refused_naming_the_key(override, named):
    with pytest.raises(ConfigError, match=named.replace("[", r"\[").replace("]", r"\]")):
        _cfg(override)


def test_the_backend_drives_torques_and_refuses_what_the_drives_cannot_hold():
    cfg = _cfg()
    with pytest.raises(DeviceError, match="actuator.kind"):
        CanopenDevice(load_config(preset="impedance-pam", overrides=CANOPEN), "virtual", "x")
    # no force sensor on the bus: a patient in the cuff (the impedance preset) is refused
    with pytest.raises(DeviceError, match=r"^patient\.enabled: the CANopen backend measures no contact force"):
        CanopenDevice(load_config(preset="impedance", overrides=CANOPEN), "virtual", "x")
    twin = DriveTwin(cfg, "refuse")
    dev = CanopenDevice(cfg, "virtual", "refuse")
    dev.open()
    try:
        assert twin.torque_off()  # switched on, torque off: the arm on its brakes
        dev.read()
        dev.write(Command(M_TORQUE, np.array([1.0, -0.5, 0.0, 0.0])))
        dev.read()  # waits for the drives' answer to the SYNC that applied it
        np.testing.assert_allclose(twin.applied[:2], [1.0, -0.5], atol=0.02)  # thousandths of 20 N m
        with pytest.raises(DeviceError, match=r"joint 2: torque 900 N m beyond the drive's target torque"):
            dev.write(Command(M_TORQUE, np.array([1.0, 900.0, 0.0, 0.0])))
        assert _until(twin.torque_off)  # quick-stopped on the way
        dev.write(Command(M_TORQUE, np.array([1.0, -0.5, 0.0, 0.0])))
        assert _until(lambda: not twin.torque_off())
        dev.write(Command(M_PRESSURE, np.ones(4)))  # anything but a torque: a quick stop
        assert _until(twin.torque_off)
        dev.safe_state()
        dev.safe_state()
    finally:
        dev.close()
        twin.close()


def test_the_drives_quick_stop_when_the_controllers_heartbeat_stops():
    cfg = _cfg()
    twin = DriveTwin(cfg, "master-heartbeat")
    dev = CanopenDevice(cfg, "virtual", "master-heartbeat")
    dev.open()
    try:
        for _ in range(20):
            dev.read()
            dev.write(Command(M_TORQUE, np.array([0.5, 0.2, 0.0, 0.0])))
        assert not twin.torque_off()
        dev.heartbeat_task.stop()  # the controller's process hangs (its commands stop too)
        stopped = time.monotonic()
        while not twin.torque_off() and time.monotonic() - stopped < 2.0:
            time.sleep(0.002)
        took = time.monotonic() - stopped
        assert twin.torque_off() and took < cfg.device.canopen.heartbeat_timeout + 0.15, took
        assert any("no heartbeat of the controller" in e for e in twin.events)
    finally:
        dev.close()
        twin.close()


def test_a_drive_that_stops_its_heartbeat_stops_the_session_within_the_configured_time(tmp_path):
    from rehab_ilc.realtime.loop import RealtimeSession

    cfg = _cfg("simulation.iterations=1")
    twin = DriveTwin(cfg, "drive-heartbeat")
    session = RealtimeSession(cfg, CanopenDevice(cfg, "virtual", "drive-heartbeat"), out_dir=tmp_path)
    silenced: dict[str, float] = {}

    def pull_the_plug():  # the elbow's drive loses power in the homing
        while twin.samples < 300:
            time.sleep(0.005)
        silenced["at"] = time.monotonic()
        twin.silence(cfg.device.canopen.nodes[1])

    stopped: dict[str, float] = {}
    stop = session.supervisor.stop

    def timed_stop(*args, **kw):
        stopped.setdefault("at", time.monotonic())
        stop(*args, **kw)

    session.supervisor.stop = timed_stop
    threading.Thread(target=pull_the_plug, daemon=True).start()
    try:
        result = session.run()
    finally:
        twin.close()
    reason = result.realtime["stop_reason"]
    assert reason.startswith("the device failed: CANopen drive of joint 2 (node 2): heartbeat silent for"), reason
    took = stopped["at"] - silenced["at"]
    timeout = cfg.device.canopen.heartbeat_timeout
    # the drive's last heartbeat came up to one producer period before it was silenced
    assert timeout - cfg.device.canopen.heartbeat < took < timeout + 0.15, took
    events = [json.loads(line) for line in (tmp_path / "events.jsonl").read_text().splitlines()]
    assert any(e["event"] == "protective_stop" and "node 2" in e["detail"] for e in events)


def test_rig_run_on_the_virtual_bus_learns_as_the_loop_on_the_simulated_arm(tmp_path):
    """``rig run --rig canopen://virtual/NAME``: the twin's drives in the command's own process,
    the session through CanopenDevice on the bus's (SYNC) clock; its trials are those of the same
    loop on the in-process simulated arm (trials not reset) within 5 % (the encoders' counts, the
    twin's own noise stream: docs/canopen.md), and summary.json names the bus and the drives."""
    from rehab_ilc.realtime.device import SimulatedDevice
    from rehab_ilc.realtime.loop import RealtimeSession

    out = tmp_path / "run"
    args = ["rig", "run", "--preset", "robust", "--rig", "canopen://virtual/arm", "--out", str(out), "--no-figures"]
    proc = subprocess.run(
        [sys.executable, "-m", "rehab_ilc.cli", *args, *sum((["--set", s] for s in SHORT), [])],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    s = json.loads((out / "summary.json").read_text())
    rt = s["realtime"]
    assert rt["device"] == {
        "backend": "canopen",
        "interface": "virtual",
        "channel": "arm",
        "nodes": [1, 2],
        "paced_by": "device",
    }
    assert rt["supervisor"] == "running"
    cfg = _cfg()
    here = RealtimeSession(cfg, SimulatedDevice(cfg, reset_each_trial=False), realtime=False).run()
    bus = np.array([it["rms_error"] for it in s["iterations"]])
    sim = np.array([it["rms_error"] for it in here.iterations])
    assert bus.shape == sim.shape == (2, 2)
    np.testing.assert_allclose(bus, sim, rtol=0.05)
    assert np.all(bus[1] < 0.7 * bus[0])  # and it learns


def test_killing_rig_run_on_the_bus_and_recover_keeps_the_trials(tmp_path):
    """``rig run --rig canopen://virtual/NAME`` killed mid-session (SIGKILL: no clean-up; the
    twin's drives are in that process and go with it): ``rig recover`` rebuilds the results from
    what the session saved, as on every backend."""
    import signal

    from rehab_ilc.testing.rig import recovered_trials

    session = [*SHORT, "simulation.iterations=20", "trajectory.duration=0.3", "realtime.home_time=0.2"]
    session += ["realtime.rest=0.3", "realtime.run_up=0.1", "realtime.run_down=0"]
    out = tmp_path / "run"
    args = ["rig", "run", "--preset", "robust", "--rig", "canopen://virtual/kill", "--out", str(out), "--no-figures"]
    ctl = subprocess.Popen(
        [sys.executable, "-m", "rehab_ilc.cli", *args, "-q", *sum((["--set", s] for s in session), [])],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        end = time.monotonic() + 120
        while not (out / "trials" / "trial_0001.npz").is_file() and time.monotonic() < end:
            assert ctl.poll() is None, "rig run ended before its first trial was saved"
            time.sleep(0.02)
    finally:
        ctl.send_signal(signal.SIGKILL)
        ctl.wait(10)
    assert recovered_trials(out) >= 1
