"""A simulated course of a protocol into a patient record: the phases in order, every
repetition assessed and kept, the calibration against the simulated patient, learning carried
from session to session, an interrupted session keeping what it finished, the running session's
lease kept while it runs."""

import threading
import time
from datetime import timedelta

import numpy as np
import pytest

from rehab_ilc.therapy.protocol import parse_protocol
from rehab_ilc.therapy.record import Record, SessionRunning
from rehab_ilc.therapy.runner import LeaseLost, RigStopped, SimulatedPatient, SimulationBackend, TherapyRunner

pytestmark = pytest.mark.slow

SHORT = {
    "name": "short",
    "preset": "impedance",
    "set": {"patient.variation": "none"},
    "limits": {"max_contact_force": 35.0, "joint_min": [-1.0, -0.2], "joint_max": [1.2, 1.9]},
    "progression": {"window": 3, "max_rms_error": 0.03},
    "phases": [
        {"kind": "zero_force_sensor", "duration": 0.3},
        {"kind": "prom_check", "speed": 0.5, "force_threshold": 15.0},
        {"kind": "stretch_test", "speed": 4.0, "range": 0.6},
        {"kind": "warm_up", "repetitions": 1, "range": 0.4},
        {"kind": "exercise", "name": "block 1", "repetitions": 6, "range": 0.6, "frequency": 1.0},
        {"kind": "exercise", "name": "block 2", "repetitions": 6, "range": 0.6, "frequency": 1.0},
        {"kind": "cool_down", "repetitions": 1, "range": 0.4},
    ],
}


def _runner(db, data=SHORT, patient_id="P1", device=None):
    protocol = parse_protocol(data)
    record = Record(db)
    runner = TherapyRunner(
        protocol,
        "name = 'short'",
        record,
        patient_id,
        device or SimulationBackend(),
        SimulatedPatient.for_patient(patient_id),
    )
    return runner, record


@pytest.fixture(scope="module")
def course(tmp_path_factory):
    db = tmp_path_factory.mktemp("record") / "record.sqlite"
    runner, record = _runner(db)
    outcomes = [runner.run_session() for _ in range(3)]
    yield outcomes, record, db
    record.close()


def test_the_phases_and_repetitions_are_in_the_record(course):
    outcomes, record, _ = course
    sessions = record.sessions("P1")
    assert [s["number"] for s in sessions] == [1, 2, 3] and all(s["status"] == "completed" for s in sessions)
    phases = record.phases(sessions[0]["id"])
    assert [p["kind"] for p in phases] == [
        "zero_force_sensor",
        "prom_check",
        "stretch_test",
        "warm_up",
        "exercise",
        "exercise",
        "cool_down",
    ]
    reps = record.repetitions(sessions[0]["id"])
    # four range-of-motion moves, four fast stretches, then every repetition of the exercise phases
    assert len(reps) == 4 + 4 + 1 + 6 + 6 + 1
    exercise = [r for r in reps if r["metrics"].get("rms_impedance_residual") is not None]
    assert len(exercise) == 14
    for r in exercise:
        m = r["metrics"]
        assert m["sparc"] < 0 and np.isfinite(m["ldlj"]) and len(m["rom"]) == 2 and m["peak_force"] > 0


def test_the_calibration_finds_the_simulated_patient(course):
    outcomes, record, _ = course
    for s in record.sessions("P1"):
        est, true = np.array(s["summary"]["stiffness"]), np.array(s["summary"]["simulated_stiffness"])
        assert np.all(np.abs(est - true) <= 0.15 * true), (est, true)
        # the fast stretches find the simulated catch (the same gain at both joints)
        gain, true_gain = np.array(s["summary"]["spasticity_gain"]), s["summary"]["simulated_spasticity_gain"]
        assert np.all(np.abs(gain - true_gain) <= 0.4 * true_gain), (gain, true_gain)
    # the simulated patient's stiffness falls from session to session, and so does the estimate
    est = np.array([s["summary"]["stiffness"] for s in record.sessions("P1")])
    assert np.all(np.diff(est, axis=0) < 0)


def test_learning_is_carried_from_session_to_session(course, tmp_path):
    outcomes, record, _ = course
    assert outcomes[0].starts[0] == "cold" and outcomes[1].starts[0] == "warm (last session)"
    warm = outcomes[1].first_residual / outcomes[0].last_residual
    assert warm <= 2.0
    # the same course without carrying: the next one starts cold
    cold_runner, cold_record = _runner(tmp_path / "cold.sqlite", {**SHORT, "carry": {"learning": False}})
    first = cold_runner.run_session()
    second = cold_runner.run_session()
    cold_record.close()
    assert second.starts[0] == "cold"
    assert second.first_residual / first.last_residual > 5 * warm


def _first_residual(record, phase):
    reps = [r for r in record.repetitions(phase["session_id"]) if r["phase_id"] == phase["id"]]
    return max(reps[0]["metrics"]["rms_impedance_residual"]), max(reps[-1]["metrics"]["rms_impedance_residual"])


def test_the_cool_down_and_the_next_warm_up_start_from_what_the_blocks_learned(course, tmp_path):
    """A cool-down starts from this session's blocks, the next session's warm-up from the last
    session's, each on its own smaller range of the same exercise (1 Hz, as the blocks); a phase
    at another frequency starts cold."""
    _, record, _ = course
    one, two = (record.phases(s["id"]) for s in record.sessions("P1")[:2])
    by = lambda phases, kind: next(p for p in phases if p["kind"] == kind)  # noqa: E731
    cool, warm1, warm2 = by(one, "cool_down"), by(one, "warm_up"), by(two, "warm_up")
    assert cool["summary"]["start"] == "warm (this session's exercise, at this phase's range)"
    assert warm1["summary"]["start"] == "cold"
    assert warm2["summary"]["start"] == "warm (last session's exercise, at this phase's range)"
    blocks_last = _first_residual(record, [p for p in one if p["kind"] == "exercise"][-1])[1]
    cold_first = _first_residual(record, warm1)[0]
    # cold, the first repetition is far off; from the blocks' state at less than half that, though
    # above where the blocks ended: what was learned on a wider range fits a narrower one in part
    for warm in (cool, warm2):
        assert blocks_last < _first_residual(record, warm)[0] < 0.5 * cold_first
    slow = {**SHORT, "phases": [dict(p, frequency=0.5) if p["kind"] == "cool_down" else p for p in SHORT["phases"]]}
    runner, other = _runner(tmp_path / "r.sqlite", slow)
    runner.run_session()
    (session,) = other.sessions("P1")
    assert by(other.phases(session["id"]), "cool_down")["summary"]["start"] == "cold"
    other.close()


def test_therapist_limits_are_the_sessions_hard_limits(course):
    _, record, _ = course
    cfg = record.sessions("P1")[0]["config"]
    assert cfg["safety"]["max_contact_force"] == 35.0
    assert cfg["safety"]["joint_min"] == [-1.0, -0.2] and cfg["safety"]["joint_max"] == [1.2, 1.9]


class _Crash(SimulationBackend):
    """A device that fails after a number of trials, as a rig link lost mid-session."""

    def __init__(self, after):
        self.left = after

    def run(self, cfg, learned, on_trial=None, limits=None):
        def counting(k, log, metrics):
            if on_trial is not None:
                on_trial(k, log, metrics)
            self.left -= 1
            if self.left <= 0:
                raise ConnectionError("link lost")

        return super().run(cfg, learned, counting)


def test_an_interrupted_session_keeps_every_finished_repetition(tmp_path):
    # the sensor's zeroing, the four range-of-motion moves, the four stretches, the warm-up, then two repetitions
    runner, record = _runner(tmp_path / "r.sqlite", device=_Crash(after=1 + 4 + 4 + 1 + 2))
    with pytest.raises(ConnectionError):
        runner.run_session()
    [session] = record.sessions("P1")
    assert session["status"] == "interrupted"
    reps = record.repetitions(session["id"])
    assert sum(r["metrics"].get("rms_impedance_residual") is not None for r in reps) == 1 + 2
    assert any(e["kind"] == "interrupted" for e in record.events(session["id"]))
    record.close()


class _Quiet(SimulationBackend):
    """A device whose first phase writes nothing to the record until ``done`` is set (a kernel
    compiling, a long hold), then loses its link."""

    def __init__(self):
        self.started, self.done = threading.Event(), threading.Event()

    def run(self, cfg, learned, on_trial=None, limits=None):
        self.started.set()
        self.done.wait(120)
        raise ConnectionError("link lost")


def test_the_lease_is_kept_while_a_phase_writes_nothing(tmp_path):
    """A lease renewed every 0.2 s: while a phase writes nothing, its expiry moves on, so another
    process neither takes the session for dead nor starts the patient's next one; once the
    session has ended, nothing renews it."""
    db = tmp_path / "r.sqlite"
    record = Record(db)
    device = _Quiet()
    runner = TherapyRunner(
        parse_protocol(SHORT), "name = 'short'", record, "P1", device, None, lease=20.0, renew_every=0.2
    )
    failed: list[BaseException] = []

    def run():
        try:
            runner.run_session()
        except BaseException as err:
            failed.append(err)

    thread = threading.Thread(target=run)
    thread.start()
    try:
        assert device.started.wait(60)
        with Record(db) as other:
            [session] = other.sessions("P1")
            first = session["lease_expires"]
            deadline = time.monotonic() + 60
            while session["lease_expires"] < first + timedelta(seconds=1):  # renewed, nothing written
                assert time.monotonic() < deadline, "the lease was not renewed in 60 s"
                time.sleep(0.1)
                [session] = other.sessions("P1")
            assert session["status"] == "running" and other.repetitions(session["id"]) == []
        with Record(db) as other:
            assert other.reaped == []
            with pytest.raises(SessionRunning, match="patient P1 has session 1 running"):
                other.start_session("P1", "p", "", True, {})
    finally:
        device.done.set()
        thread.join(timeout=60)
    assert [type(e) for e in failed] == [ConnectionError]
    assert not any(t.name.startswith("lease of session") for t in threading.enumerate())
    [session] = record.sessions("P1")
    assert session["status"] == "interrupted"
    [event] = record.events(session["id"])
    assert event["detail"]["reason"] == "ConnectionError: link lost"
    record.close()


class _Stranded(SimulationBackend):
    """A device whose first trial is under way when another process marks the session interrupted
    (it found the lease expired). As the simulation, it reports trials until one is refused; as
    the rig (``rig=True``), it runs until the runner asks it to stop (the supervisor's e-stop),
    then reports the stop as the rig does."""

    def __init__(self, db, rig=False):
        self.db, self.rig = db, rig
        self.runs, self.trials_after = 0, 0
        self.stop_reason = None
        self.stopped = threading.Event()
        if rig:
            self.request_stop = self._request_stop

    def _request_stop(self, reason):
        self.stop_reason = reason
        self.stopped.set()

    def run(self, cfg, learned, on_trial=None, limits=None):
        self.runs += 1
        with Record(self.db) as other:
            [session] = other.sessions("P1")
            other.interrupted(session["id"], "its lease expired (found by another process)")
        if self.rig:
            assert self.stopped.wait(60), "the runner did not stop the arm"
            raise RigStopped(f"the supervisor stopped the arm: emergency stop ({self.stop_reason})")
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # trials of a few milliseconds each
            on_trial(1, None, None)
            self.trials_after += 1
            time.sleep(0.005)
        raise AssertionError("the runner went on with the session for 60 s")


@pytest.mark.parametrize("rig", [False, True], ids=["simulation", "rig"])
def test_a_session_another_process_marked_interrupted_stops_at_once(tmp_path, rig):
    """The lease thread's renewal finds the session no longer running: the rig is stopped at its
    next cycle (simulation: at the next trial), nothing more is run or written, and the session
    ends in one line, keeping the reason the other process wrote."""
    db = tmp_path / "r.sqlite"
    record = Record(db)
    device = _Stranded(db, rig=rig)
    runner = TherapyRunner(
        parse_protocol(SHORT), "name = 'short'", record, "P1", device, None, lease=20.0, renew_every=0.05
    )
    with pytest.raises(LeaseLost) as lost:
        runner.run_session()
    message = str(lost.value)
    assert "\n" not in message and "session 1 of patient P1 was marked interrupted by another process" in message
    assert device.runs == 1  # no block after
    if rig:
        assert "its lease was lost" in device.stop_reason
    [session] = record.sessions("P1")
    assert session["status"] == "interrupted"
    [event] = record.events(session["id"])
    assert event["detail"]["reason"] == "its lease expired (found by another process)"
    assert record.repetitions(session["id"]) == []
    assert not any(t.name.startswith("lease of session") for t in threading.enumerate())
    record.close()


def test_a_stop_asked_of_the_rig_vents_the_arm_at_the_next_cycle():
    """What the runner asks of the rig when the lease is lost, on the real-time loop against a
    simulated arm (cycles back to back): the supervisor's e-stop, from the next cycle on nothing
    but vent commands, and the block ends as the supervisor's stop; a block started after the
    request stops at its first cycle."""
    from rehab_ilc.io.config import load_config
    from rehab_ilc.realtime.device import M_VENT
    from rehab_ilc.realtime.device import SimulatedDevice as SimulatedArm
    from rehab_ilc.therapy.runner import RigBackend

    cfg = load_config(
        preset="impedance", overrides=["patient.variation='none'", "simulation.iterations=3", "realtime.preflight=0"]
    )
    modes: list[int] = []
    asked: list[int] = []

    class Arm(SimulatedArm):
        def write(self, command):
            modes.append(command.mode)
            if len(modes) == 300:  # within the first trial or the homing before it
                asked.append(len(modes))
                rig.request_stop("its lease was lost")
            super().write(command)

    rig = RigBackend(device=Arm, realtime=False)
    with pytest.raises(RigStopped, match=r"emergency stop \(its lease was lost\)"):
        rig.run(cfg, None)
    assert asked == [300] and 300 < len(modes) < 300 + 2000  # the stop's short vented hold, then the end
    assert set(modes[301:]) == {M_VENT}
    modes.clear()
    with pytest.raises(RigStopped, match="its lease was lost"):
        rig.run(cfg, None)
    assert set(modes) <= {M_VENT} and len(modes) < 2000


class _Capturing(SimulationBackend):
    """The simulated arm, keeping every trial log of each block that reports its trials."""

    def __init__(self):
        self.blocks: list[list] = []

    def run(self, cfg, learned, on_trial=None, limits=None):
        if on_trial is None:
            return super().run(cfg, learned, on_trial)
        logs: list = []
        self.blocks.append(logs)

        def keeping(k, log, metrics):
            logs.append((k, log))
            on_trial(k, log, metrics)

        return super().run(cfg, learned, keeping)


def test_each_stored_repetition_holds_the_metrics_of_its_own_samples(tmp_path):
    """Every repetition of the exercise phases is stored under its own index (0, 1, ... in the
    order performed), and its range of motion is the one its own trial's samples give: a
    repetition's metrics stored under another's index cannot pass."""
    device = _Capturing()
    runner, record = _runner(tmp_path / "r.sqlite", device=device)
    runner.run_session()
    reps = [r for r in record.repetitions(record.sessions("P1")[0]["id"]) if "rms_impedance_residual" in r["metrics"]]
    phases = [p for p in SHORT["phases"] if p["kind"] in ("warm_up", "exercise", "cool_down")]
    blocks = device.blocks[-len(phases) :]  # the protocol's exercise phases come last, after the measurements
    assert [len(b) for b in blocks] == [p["repetitions"] for p in phases]
    by_phase: dict[int, list] = {}
    for r in reps:
        by_phase.setdefault(r["phase_index"], []).append(r)
    assert len(by_phase) == len(phases)
    for stored, block in zip([by_phase[i] for i in sorted(by_phase)], blocks, strict=True):
        assert [r["index"] for r in stored] == list(range(len(block)))
        for r, (k, log) in zip(stored, block, strict=True):
            assert k == r["index"] + 1
            q = log.q[np.isfinite(log.q).all(axis=1)]
            np.testing.assert_allclose(r["metrics"]["rom"], q.max(axis=0) - q.min(axis=0), rtol=1e-12)
    record.close()


def test_the_calibration_loop_is_checked_before_a_session_starts(tmp_path):
    """The calibration phases run a PID position loop with the arm's ``calibration.*`` gains: on
    the muscle arm the torque arms' default gains are refused before anything is recorded or
    driven, naming the keys; the gains the ``impedance-pam`` preset sets pass, and the blocks the
    calibration phases hand the device run those gains."""
    from rehab_ilc.io.config import ConfigError

    pam = {**SHORT, "preset": "impedance-pam", "phases": SHORT["phases"][:2]}
    defaults = {**pam, "set": {**pam["set"], "calibration.kp": [80.0, 80.0], "calibration.ki": [400.0, 400.0]}}
    defaults["set"]["calibration.kd"] = [12.0, 12.0]
    with pytest.raises(
        ConfigError, match=r"calibration\.kp / ki / kd: .* \[80\.0, 80\.0\] / \[400\.0, 400\.0\] / \[12\.0, 12\.0\]"
    ):
        _runner(tmp_path / "refused.sqlite", defaults)
    assert not (tmp_path / "refused.sqlite").exists() or not Record(tmp_path / "refused.sqlite").patients()

    class Spy(SimulationBackend):
        def __init__(self):
            self.gains = []

        def run(self, cfg, learned, on_trial=None, limits=None):
            self.gains.append((cfg.controller.kind, list(cfg.controller.kp), list(cfg.controller.ki)))
            raise RigStopped("spied")  # the gains are what is looked at, not the trials

    spy = Spy()
    runner, record = _runner(tmp_path / "pam.sqlite", pam, device=spy)
    with pytest.raises(RigStopped):
        runner.run_session()
    record.close()
    assert spy.gains == [("pid", [50.0, 10.0], [30.0, 8.0])]
