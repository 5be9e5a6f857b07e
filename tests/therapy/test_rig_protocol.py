"""A protocol on the rig over UDP, through the same runner as in simulation: the phases, the
calibration and the repetitions go into the record, behind the supervisor."""

import warnings

import numpy as np
import pytest

from rehab_ilc.testing.rig import Rig
from rehab_ilc.therapy.protocol import parse_protocol
from rehab_ilc.therapy.record import Record
from rehab_ilc.therapy.runner import RigBackend, RigStopped, TherapyRunner

pytestmark = [pytest.mark.realtime, pytest.mark.slow, pytest.mark.usefixtures("realtime_priority_for_the_module")]

# the rig and the controller run the same arm and patient (the handshake compares them);
# generous staleness and round-trip limits: a pause of this shared machine must not end the session
SHARED = ["patient.variation=none"]
LOOP = {
    "realtime.rest": 0.3,
    "realtime.run_up": 0.3,
    "realtime.run_down": 0.0,
    "realtime.preflight": 0.0,
    "realtime.home_time": 0.3,
    "safety.stale_cycles": 300,
    "safety.max_skipped_samples": 300,
    "safety.max_round_trip": 0.3,
}
PROTOCOL = {
    "name": "rig-short",
    "preset": "impedance",
    "set": {"patient.variation": "none", **LOOP},
    "limits": {"max_contact_force": 60.0, "joint_min": [-0.6, 0.0], "joint_max": [0.6, 1.2]},
    "phases": [
        {"kind": "zero_force_sensor", "duration": 0.3},
        {"kind": "prom_check", "speed": 1.0, "force_threshold": 8.0},
        {"kind": "exercise", "name": "block 1", "repetitions": 3, "range": 0.5, "frequency": 1.0},
    ],
}


def _session_on_a_new_rig(path):
    rig = Rig("realtime.watchdog=0.3", *SHARED)
    try:
        record = Record(path)
        runner = TherapyRunner(parse_protocol(PROTOCOL), "rig-short", record, "RIG1", RigBackend(rig.url))
        try:
            return record, runner.run_session()
        except RigStopped:
            record.close()
            raise
        finally:
            # every block's session, the range-of-motion moves' included (which stop themselves
            # at 8 N), asked the rig to hold the session's own force limit (40 N, plus the rig's
            # 5 N margin), never the moves' threshold
            held = [line for line in rig.lines if "holds the rig" in line]
            assert len(held) >= 7 and all(line.endswith(", 45 N") for line in held), held
    finally:
        rig.kill()


def test_a_protocol_runs_on_the_rig_through_the_runner(tmp_path):
    try:
        record, outcome = _session_on_a_new_rig(tmp_path / "record.sqlite")
    except RigStopped as err:
        # the rig and the controller are two processes on a shared VM: when the hypervisor holds
        # the controller's CPU for a large part of the rig's 0.3 s watchdog, the rig goes on
        # applying the last command until it vents at the session's joint limits (plus its
        # margin), and the supervisor stops. Once, with a new rig and record, the session must
        # then run whole (a fault of the code fails both times)
        warnings.warn(f"the rig session stopped ({err}); ran it once more", RuntimeWarning, stacklevel=1)
        record, outcome = _session_on_a_new_rig(tmp_path / "record-again.sqlite")
    [session] = record.sessions("RIG1")
    assert session["status"] == "completed" and session["simulated"] is False
    assert [p["kind"] for p in record.phases(session["id"])] == ["zero_force_sensor", "prom_check", "exercise"]
    reps = record.repetitions(session["id"])
    exercise = [r for r in reps if "rms_impedance_residual" in r["metrics"]]
    assert len(reps) == 4 + 3 and len(exercise) == 3
    # the rig simulates the preset's patient (5 / 4 N m/rad): the calibration through the link finds it
    assert outcome.stiffness[0] == pytest.approx(5.0, rel=0.15) and outcome.stiffness[1] == pytest.approx(4.0, rel=0.15)
    assert all(r["metrics"]["sparc"] < 0 for r in exercise)
    record.close()


# the muscle arm on the DAQ twin: the calibration's PID loop with the preset's calibration
# gains (a 30 ms valve dead time), slow range-of-motion moves (its overshoot stays inside the
# limits' last 15 %), a slow exercise
DAQ_SET = {"patient.variation": "none", "device.daq.device": "Dev1", "device.daq.watchdog": 0.3, **LOOP}
DAQ_PROTOCOL = {
    "name": "daq-short",
    "preset": "impedance-pam",
    "set": DAQ_SET,
    "limits": {"max_contact_force": 60.0, "joint_min": [-0.8, -0.2], "joint_max": [0.8, 1.2]},
    "phases": [
        {"kind": "zero_force_sensor", "duration": 0.3},
        {"kind": "prom_check", "speed": 0.4, "force_threshold": 6.0},
        {"kind": "exercise", "name": "block 1", "repetitions": 1, "range": 0.5, "frequency": 0.5},
    ],
}


def test_a_protocol_runs_on_the_daq_twin_through_nis_client(tmp_path):
    """``therapy run --rig daq://``: the same runner through NidaqmxDevice and NI's client library
    on the card twin (``rig serve --as daq``, its own process): the range of motion and the
    limb's stiffness from the card's pressures, angles and force axes alone (a real arm's
    measurements: no true state crosses the card), every phase in the record."""
    pytest.importorskip("nidaqmx")
    pytest.importorskip("grpc")
    twin = Rig(*[f"{k}={v!r}" for k, v in DAQ_SET.items()], preset="impedance-pam", as_="daq")
    record = Record(tmp_path / "record.sqlite")
    try:
        runner = TherapyRunner(parse_protocol(DAQ_PROTOCOL), "daq-short", record, "DAQ1", RigBackend(twin.url))
        outcome = runner.run_session()
    finally:
        twin.kill()
    [session] = record.sessions("DAQ1")
    assert session["status"] == "completed" and session["simulated"] is False
    assert [p["kind"] for p in record.phases(session["id"])] == ["zero_force_sensor", "prom_check", "exercise"]
    reps = record.repetitions(session["id"])
    assert len(reps) == 4 + 1
    # the twin simulates the preset's patient (5 / 4 N m/rad): found through the card within 15 %
    assert outcome.stiffness[0] == pytest.approx(5.0, rel=0.15) and outcome.stiffness[1] == pytest.approx(4.0, rel=0.15)
    (lo, hi) = outcome.prom
    assert all(-0.8 < a < 0.0 for a in lo[:1]) and 0.0 < hi[0] < 0.8 and -0.2 < lo[1] < 0.5 < hi[1] < 1.2
    assert all(np.isfinite(r["metrics"]["rms_error"]).all() for r in reps[4:])
    record.close()
