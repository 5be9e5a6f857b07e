"""The patient record on SQLite and PostgreSQL: the schema the migrations make, a session's round
trip, learned state bit for bit, commits per call, interrupted sessions, and one-line errors."""

import math
import os
import subprocess
import sys
import textwrap
import threading
import uuid
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np
import pytest
import sqlalchemy as sa
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import orm

from rehab_ilc.therapy.record import (
    MIGRATIONS,
    Base,
    Record,
    RecordError,
    SessionRunning,
    TherapySession,
    alembic_config,
    check_patient_id,
    open_engine,
)

TABLES = {"patients", "sessions", "phases", "repetitions", "events", "learned_states"}
TOML = 'name = "passive-standard"\npreset = "impedance"\n'


def _head() -> str:
    head = ScriptDirectory.from_config(alembic_config("sqlite://")).get_current_head()
    assert head is not None
    return head


def _version(url: str) -> list[str]:
    engine = open_engine(url)
    try:
        with engine.connect() as connection:
            return list(connection.scalars(sa.text("SELECT version_num FROM alembic_version")))
    finally:
        engine.dispose()


def _tables(url: str) -> set[str]:
    engine = open_engine(url)
    try:
        return set(sa.inspect(engine).get_table_names())
    finally:
        engine.dispose()


def _one_line_error(err: RecordError, *absent: str) -> str:
    message = str(err)
    assert "\n" not in message and "Traceback" not in message, message
    assert message.startswith("--db "), message
    assert err.__cause__ is None and (err.__context__ is None or err.__suppress_context__), "no chain is shown"
    for text in absent:
        assert text not in message, message
    return message


# --- the schema -------------------------------------------------------------------------------


def test_the_migration_creates_every_table_at_head(db_url):
    with Record(db_url):
        pass
    assert TABLES | {"alembic_version"} <= _tables(db_url)
    assert _version(db_url) == [_head()]


def test_the_migrations_create_the_schema_of_the_models(db_url):
    """Autogenerate finds nothing to do: the revision and the ORM models describe one schema."""
    with Record(db_url):
        pass
    engine = open_engine(db_url)
    try:
        with engine.connect() as connection:
            assert compare_metadata(MigrationContext.configure(connection), Base.metadata) == []
    finally:
        engine.dispose()


def test_upgrading_to_head_again_changes_nothing(db_url):
    with Record(db_url) as record:
        record.add_patient("P-1", {"k": 2.0})
    config = alembic_config(db_url)
    command.upgrade(config, "head")
    command.upgrade(config, "head")
    with Record(db_url) as record:  # and opening migrates once more
        assert record.patient("P-1")["notes"] == {"k": 2.0}
    assert _version(db_url) == [_head()]


def test_a_downgrade_to_base_and_an_upgrade_again_work(db_url):
    with Record(db_url) as record:
        record.add_patient("P-1")
    config = alembic_config(db_url)
    command.downgrade(config, "base")
    assert not (TABLES & _tables(db_url))
    assert _version(db_url) == []
    with Record(db_url) as record:  # opening upgrades it again
        assert record.patients() == []
        record.add_patient("P-2")
    assert _version(db_url) == [_head()]
    command.downgrade(config, "base")
    command.upgrade(config, "head")  # and so does alembic
    with Record(db_url) as record:
        assert record.patients() == []
        record.add_patient("P-3")
        assert [p["id"] for p in record.patients()] == ["P-3"]


def test_the_migrations_are_shipped_in_the_package():
    assert (MIGRATIONS / "env.py").is_file()
    assert (MIGRATIONS / "script.py.mako").is_file()
    assert list((MIGRATIONS / "versions").glob("*.py"))


# --- a session's round trip -------------------------------------------------------------------


def _run_session(record: Record, patient: str, reps: int = 3) -> int:
    sid = record.start_session(patient, "passive-standard", TOML, simulated=True, config={"dt": 0.001})
    zero = record.start_phase(sid, 0, "zero the force sensor", "zero_force_sensor")
    record.end_phase(zero, {"offset": [0.1, -0.2]})
    exercise = record.start_phase(sid, 1, "exercise", "exercise")
    for i in range(reps):
        record.add_repetition(exercise, i, block=i // 2, metrics={"rom": [0.5 + i, 0.4], "rms_error": 0.01 * (i + 1)})
    record.add_event(sid, "progression", 12.5, {"range": 0.7}, phase_id=exercise)
    record.add_event(sid, "force_limit_yield", 3.25, {"force": 31.0})
    record.end_phase(exercise, {"repetitions": reps})
    record.end_session(sid, "completed", {"repetitions": reps})
    return sid


def test_a_full_session_round_trips(db_url):
    with Record(db_url) as record:
        assert record.add_patient("P-0042", {"stiffness": [2.0, 1.5]}) is True
        first = _run_session(record, "P-0042")
        later = _run_session(record, "P-0042", reps=2)

    with Record(db_url) as record:  # read back by a fresh connection
        (patient,) = record.patients()
        assert patient["id"] == "P-0042" and patient["notes"] == {"stiffness": [2.0, 1.5]}
        assert patient["sessions"] == 2
        sessions = record.sessions("P-0042")
        assert [s["number"] for s in sessions] == [1, 2]
        assert [s["id"] for s in sessions] == [first, later]
        assert patient["last_session_at"] == sessions[1]["started_at"]
        s = sessions[0]
        assert (s["protocol"], s["protocol_toml"], s["status"], s["simulated"]) == (
            "passive-standard",
            TOML,
            "completed",
            True,
        )
        assert s["config"] == {"dt": 0.001} and s["summary"] == {"repetitions": 3}
        assert s["started_at"] <= s["ended_at"]

        phases = record.phases(first)
        assert [(p["index"], p["name"], p["kind"]) for p in phases] == [
            (0, "zero the force sensor", "zero_force_sensor"),
            (1, "exercise", "exercise"),
        ]
        assert phases[0]["summary"] == {"offset": [0.1, -0.2]} and phases[1]["summary"] == {"repetitions": 3}
        assert all(p["ended_at"] is not None for p in phases)

        reps = record.repetitions(first)
        assert [(r["phase_name"], r["phase_kind"], r["phase_index"], r["index"], r["block"]) for r in reps] == [
            ("exercise", "exercise", 1, 0, 0),
            ("exercise", "exercise", 1, 1, 0),
            ("exercise", "exercise", 1, 2, 1),
        ]
        assert reps[2]["metrics"] == {"rom": [2.5, 0.4], "rms_error": 0.03}
        assert all(r["completed"] for r in reps)
        assert len(record.repetitions(later)) == 2

        events = record.events(first)
        assert [(e["kind"], e["time"], e["detail"]) for e in events] == [
            ("force_limit_yield", 3.25, {"force": 31.0}),  # by time, not by writing order
            ("progression", 12.5, {"range": 0.7}),
        ]
        assert events[0]["phase_id"] is None and events[1]["phase_id"] == phases[1]["id"]


def test_session_numbers_count_per_patient(db_url):
    with Record(db_url) as record:
        for patient in ("A", "B"):
            record.add_patient(patient)
        record.end_session(record.start_session("A", "p", TOML, False, {}), "completed", {})
        record.start_session("A", "p", TOML, False, {})
        record.start_session("B", "p", TOML, False, {})  # another patient's runs beside it
        assert [s["number"] for s in record.sessions("A")] == [1, 2]
        assert [s["number"] for s in record.sessions("B")] == [1]
        assert [(p["id"], p["sessions"]) for p in record.patients()] == [("A", 2), ("B", 1)]


def test_adding_a_patient_again_gets_them_and_changes_nothing(db_url):
    with Record(db_url) as record:
        assert record.add_patient("P-1", {"mass": 70.0})
        created = record.patient("P-1")
        assert record.add_patient("P-1", {"mass": 99.0}) is False
        assert record.patient("P-1") == created
        assert record.patient("nobody") is None
        with pytest.raises(ValueError, match="patient ID"):
            record.add_patient(" P-1")


@pytest.mark.parametrize(
    ("patient_id", "why"),
    [
        ("P" * 129, "129 characters, longer than 128"),
        ("", "empty"),
        (" P-1", "character 1 is a space at its end"),
        ("P-1\t", "character 4 is U+0009 (Cc), not printable"),
        ("P-1 ", "character 4 is a space at its end"),
        ("P-1\nP-2: 9 session(s)", "character 4 is U+000A (Cc), not printable"),
        ("P-\u202e1-P", "character 3 is U+202E (RIGHT-TO-LEFT OVERRIDE), not printable"),
        ("\u2066P-1", "character 1 is U+2066 (LEFT-TO-RIGHT ISOLATE), not printable"),
        ("P\u200b1", "character 2 is U+200B (ZERO WIDTH SPACE), not printable"),
        ("P\x00", "character 2 is U+0000 (Cc), not printable"),
        ("P\u00a01", "character 2 is U+00A0 (NO-BREAK SPACE), not printable"),
    ],
)
def test_a_patient_id_is_printable_and_bounded(tmp_path, patient_id, why):
    with Record(tmp_path / "record.sqlite") as record:
        with pytest.raises(ValueError) as refused:
            record.add_patient(patient_id)
        message = str(refused.value)
        assert message == f"patient ID: {why}; give 1 to 128 printable characters, no spaces at either end"
        assert record.patients() == []


def test_printable_ids_of_any_script_are_patient_ids(tmp_path):
    ids = ["P" * 128, "Müller-Łukasz 7", "患者-0042", "P 1 (left arm)"]
    with Record(tmp_path / "record.sqlite") as record:
        for patient_id in ids:
            assert check_patient_id(patient_id) == patient_id
            assert record.add_patient(patient_id)
        assert sorted(p["id"] for p in record.patients()) == sorted(ids)


def test_timestamps_are_utc_and_aware(db_url):
    before = datetime.now(timezone.utc)
    with Record(db_url) as record:
        record.add_patient("P-1")
        sid = record.start_session("P-1", "p", TOML, True, {})
        phase = record.start_phase(sid, 0, "w", "warm_up")
        given = datetime(2030, 5, 6, 7, 8, 9, 123456, tzinfo=timezone(timedelta(hours=2)))
        record.add_repetition(phase, 0, 0, {}, started_at=given)
        record.add_event(sid, "progression", 0.0, {})
        stamps = [
            record.patient("P-1")["created_at"],
            record.sessions("P-1")[0]["started_at"],
            record.phases(sid)[0]["started_at"],
            record.events(sid)[0]["at"],
        ]
        rep_started = record.repetitions(sid)[0]["started_at"]
    after = datetime.now(timezone.utc)
    for stamp in stamps:
        assert stamp.tzinfo is not None and stamp.utcoffset() == timedelta(0)
        assert before <= stamp <= after
    assert rep_started == given and rep_started.utcoffset() == timedelta(0)


# --- values -----------------------------------------------------------------------------------


def test_metrics_are_made_plain_and_nan_is_stored_as_null(db_url):
    with Record(db_url) as record:
        record.add_patient("P-1")
        sid = record.start_session("P-1", "p", TOML, True, {"gains": np.array([1.0, 2.0])})
        phase = record.start_phase(sid, 0, "ex", "exercise")
        metrics = {
            "rom": np.array([0.5, np.nan]),
            "sparc": np.float64(-1.5),
            "ldlj": float("inf"),
            "count": np.int64(3),
            "ok": np.bool_(True),
            "nested": {"a": (1, 2.0)},
        }
        record.add_repetition(phase, 0, 0, metrics)
        stored = record.repetitions(sid)[0]["metrics"]
        assert stored == {
            "rom": [0.5, None],
            "sparc": -1.5,
            "ldlj": None,
            "count": 3,
            "ok": True,
            "nested": {"a": [1, 2.0]},
        }
        assert type(stored["count"]) is int and type(stored["ok"]) is bool
        assert np.isnan(np.asarray(stored["rom"], dtype=float)[1])
        assert record.sessions("P-1")[0]["config"] == {"gains": [1.0, 2.0]}

        with pytest.raises(TypeError, match=r"metrics\['when'\].*datetime"):
            record.add_repetition(phase, 1, 0, {"when": datetime.now(timezone.utc)})
        with pytest.raises(TypeError, match="key 1 is not a string"):
            record.add_event(sid, "progression", 1.0, {1: "one"})
        with pytest.raises(TypeError, match="mapping"):
            record.add_repetition(phase, 1, 0, [1.0])  # type: ignore[arg-type]
        assert len(record.repetitions(sid)) == 1  # the refused ones wrote nothing


def test_the_life_cycle_is_enforced(db_url):
    with Record(db_url) as record:
        with pytest.raises(RecordError, match="no patient 'ghost'"):
            record.start_session("ghost", "p", TOML, True, {})
        record.add_patient("P-1")
        sid = record.start_session("P-1", "p", TOML, True, {})
        with pytest.raises(ValueError, match="kind"):
            record.start_phase(sid, 0, "x", "juggling")
        phase = record.start_phase(sid, 0, "ex", "exercise")
        with pytest.raises(RecordError, match="phase 0 already"):
            record.start_phase(sid, 0, "again", "exercise")
        record.add_repetition(phase, 0, 0, {})
        with pytest.raises(RecordError, match="repetition 0 already"):
            record.add_repetition(phase, 0, 0, {})
        record.end_phase(phase, {})
        with pytest.raises(RecordError, match="has ended"):
            record.add_repetition(phase, 1, 0, {})
        with pytest.raises(ValueError, match="ends as one of"):
            record.end_session(sid, "running", {})
        record.end_session(sid, "stopped", {"why": "therapist"})
        with pytest.raises(RecordError, match="has ended"):
            record.end_session(sid, "completed", {})
        with pytest.raises(RecordError, match="has ended"):
            record.add_event(sid, "progression", 1.0, {})
        with pytest.raises(RecordError, match="has ended"):
            record.interrupted(sid, "late")
        assert record.sessions("P-1")[0]["status"] == "stopped"


# --- learned state ----------------------------------------------------------------------------


def test_learned_state_round_trips_bit_for_bit(db_url):
    rng = np.random.default_rng(7)
    theta = rng.standard_normal((1001, 5))
    theta[0, :3] = [np.nan, -0.0, 5e-324]  # a NaN, a negative zero, a subnormal
    u_ff = rng.standard_normal((1001, 2))
    with Record(db_url) as record:
        record.add_patient("P-1")
        s1 = record.start_session("P-1", "p", TOML, True, {})
        record.save_learned("P-1", "sine:a=0.5,f=1", s1, theta, u_ff, {"stiffness": [2.0, 1.5]})
        record.end_session(s1, "completed", {})
        s2 = record.start_session("P-1", "p", TOML, True, {})
        record.save_learned("P-1", "sine:a=0.5,f=1", s2, theta * 2, None, {"stiffness": [2.2, 1.4]})
        record.save_learned("P-1", "sine:a=0.8,f=1", s1, theta[:10], u_ff[:10], {})

    with Record(db_url) as record:
        latest = record.load_learned("P-1", "sine:a=0.5,f=1")
        assert latest is not None
        assert (latest.session_id, latest.calibration, latest.u_ff) == (s2, {"stiffness": [2.2, 1.4]}, None)
        assert latest.theta.tobytes() == (theta * 2).tobytes()
        other = record.load_learned("P-1", "sine:a=0.8,f=1")
        assert other.theta.shape == (10, 5) and other.session_id == s1
        assert record.load_learned("P-1", "sine:a=0.5,f=2") is None
        assert record.load_learned("P-2", "sine:a=0.5,f=1") is None
        assert latest.saved_at.utcoffset() == timedelta(0)

    # the earlier state is still there, exactly: read it through the same call on a record
    # in which it is the latest
    with Record(db_url) as record:
        record.add_patient("P-3")
        s3 = record.start_session("P-3", "p", TOML, True, {})
        record.save_learned("P-3", "x", s3, theta, u_ff, {})
        state = record.load_learned("P-3", "x")
    assert state.theta.dtype == theta.dtype and state.theta.shape == (1001, 5)
    assert state.u_ff.dtype == u_ff.dtype and state.u_ff.shape == (1001, 2)
    assert state.theta.tobytes() == theta.tobytes() and state.u_ff.tobytes() == u_ff.tobytes()
    assert math.copysign(1.0, state.theta[0, 1]) == -1.0


def test_learned_state_belongs_to_the_patient_and_their_session(db_url):
    with Record(db_url) as record:
        record.add_patient("P-1")
        record.add_patient("P-2")
        s1 = record.start_session("P-1", "p", TOML, True, {})
        with pytest.raises(RecordError, match="not a session of patient P-2"):
            record.save_learned("P-2", "x", s1, np.zeros(3), None, {})
        with pytest.raises(TypeError, match="Python objects"):
            record.save_learned("P-1", "x", s1, np.array([object()]), None, {})
        assert record.load_learned("P-1", "x") is None


# --- commits and crashes ----------------------------------------------------------------------


def test_a_repetition_is_visible_to_another_record_while_the_session_runs(db_url):
    with Record(db_url) as writer, Record(db_url) as reader:
        writer.add_patient("P-1")
        sid = writer.start_session("P-1", "p", TOML, True, {})
        phase = writer.start_phase(sid, 0, "ex", "exercise")
        writer.add_repetition(phase, 0, 0, {"rom": 0.5})
        assert [r["metrics"] for r in reader.repetitions(sid)] == [{"rom": 0.5}]
        writer.add_repetition(phase, 1, 0, {"rom": 0.6})
        assert len(reader.repetitions(sid)) == 2
        assert reader.sessions("P-1")[0]["status"] == "running"


KILLED = textwrap.dedent(
    """
    import os, signal, sys
    from rehab_ilc.therapy.record import Record

    record = Record(sys.argv[1])
    record.add_patient("P-1")
    sid = record.start_session("P-1", "p", "", True, {})
    phase = record.start_phase(sid, 0, "ex", "exercise")
    for i in range(3):
        record.add_repetition(phase, i, 0, {"rom": 0.1 * i})
    print(sid, flush=True)
    os.kill(os.getpid(), signal.SIGKILL)  # no end_session, no close, no exit handlers
    """
)


def test_a_session_left_running_by_a_killed_process_is_marked_interrupted_on_opening(db_url):
    """SIGKILL: no handler runs. Its lease still holds (30 s), but its process is gone from this
    machine: the next opening finds it at once and marks it, keeping what it recorded."""
    done = subprocess.run([sys.executable, "-c", KILLED, db_url], capture_output=True, text=True, timeout=120)
    assert done.returncode == -9, done.stderr
    sid = int(done.stdout)
    with Record(db_url) as record:
        (found,) = record.reaped
        assert (found["id"], found["patient_id"], found["number"]) == (sid, "P-1", 1)
        (session,) = record.sessions("P-1")
        assert session["status"] == "interrupted" and session["ended_at"] is not None
        assert session["lease_expires"] > session["ended_at"]  # found by the process check, not the lease
        assert [r["metrics"]["rom"] for r in record.repetitions(sid)] == pytest.approx([0.0, 0.1, 0.2])
        (event,) = record.events(sid)
        assert event["kind"] == "interrupted" and event["time"] >= 0.0
        assert event["detail"]["reason"].startswith("its process, pid ")
        assert event["detail"]["reason"].endswith(", has ended; found when the record was opened")
        assert record.phases(sid)[0]["ended_at"] is None  # the phase never ended
        # the patient's next session starts: the dead one no longer holds them
        assert record.start_session("P-1", "p", TOML, True, {}) > sid
    with Record(db_url) as record:
        assert record.reaped == []  # found once


def test_an_interrupted_session_can_be_marked_by_hand(db_url):
    with Record(db_url) as record:
        record.add_patient("P-1")
        sid = record.start_session("P-1", "p", TOML, True, {})
        record.interrupted(sid, "the therapist stopped it")
        (event,) = record.events(sid)
        assert event["detail"] == {"reason": "the therapist stopped it"}
        assert record.sessions("P-1")[0]["status"] == "interrupted"


def _elsewhere(db_url: str, sid: int) -> None:
    """Make a session's holder a process of another machine, whose liveness only the lease tells."""
    engine = open_engine(db_url)
    holder = {"host": "ward-3", "pid": 4242, "start": "77", "boot": "another-boot", "pid_ns": "pid:[1]"}
    try:
        with engine.begin() as connection:
            table = sa.table("sessions", sa.column("id"), sa.column("holder", sa.JSON()))
            connection.execute(table.update().where(table.c.id == sid).values(holder=holder))
    finally:
        engine.dispose()


def _lease_expires(db_url: str, sid: int, when: datetime | None = None) -> datetime | None:
    """A session's lease expiry, set to ``when`` first when given (as a clock that has moved on
    would find it)."""
    engine = open_engine(db_url)
    try:
        with orm.Session(engine) as session, session.begin():
            row = session.get(TherapySession, sid)
            assert row is not None
            if when is not None:
                row.lease_expires = when
            return row.lease_expires
    finally:
        engine.dispose()


def test_a_lease_that_holds_refuses_the_patients_next_session_and_an_expired_one_is_found(db_url):
    with Record(db_url) as record:
        record.add_patient("P-1")
        record.add_patient("P-2")
        sid = record.start_session("P-1", "p", TOML, True, {}, lease=30.0)
        other = record.start_session("P-2", "p", TOML, True, {})  # another patient is not held
    _elsewhere(db_url, sid)
    with Record(db_url) as record:
        assert record.reaped == []  # a process elsewhere: its lease says it lives
        with pytest.raises(SessionRunning) as refused:
            record.start_session("P-1", "p", TOML, True, {})
        message = _one_line_error(refused.value)
        assert "patient P-1 has session 1 running (pid 4242 on ward-3, its lease renewed until" in message
        assert [s["status"] for s in record.sessions("P-1")] == ["running"]  # the refusal wrote nothing
    _lease_expires(db_url, sid, datetime.now(timezone.utc) - timedelta(seconds=1))  # 30 s later, unrenewed
    with Record(db_url) as record:
        (found,) = record.reaped
        assert found["id"] == sid and "its lease expired at" in found["reason"] and "ward-3" in found["reason"]
        assert [s["status"] for s in record.sessions("P-1")] == ["interrupted"]
        assert [s["status"] for s in record.sessions("P-2")] == ["running"]  # its own process lives: here
        record.end_session(other, "completed", {})


def test_renewing_keeps_the_lease_and_says_when_the_session_is_no_longer_running(db_url):
    with Record(db_url) as record:
        record.add_patient("P-1")
        sid = record.start_session("P-1", "p", TOML, True, {}, lease=30.0)
        _elsewhere(db_url, sid)
        # the lease has run out (as 30 s without a renewal would leave it), but no one has reaped it yet
        expired = _lease_expires(db_url, sid, datetime.now(timezone.utc) - timedelta(seconds=1))
        assert record.renew(sid, lease=30.0)
        renewed = _lease_expires(db_url, sid)
        assert expired is not None and renewed is not None
        assert renewed > datetime.now(timezone.utc) + timedelta(seconds=20)  # 30 s from the renewal
        with Record(db_url) as other:
            assert other.reaped == []
        record.end_session(sid, "completed", {})
        assert record.renew(sid) is False
        assert record.renew(10**6) is False
        with pytest.raises(ValueError, match="lease: a positive"):
            record.renew(sid, lease=float("nan"))


def test_a_renewal_waits_for_a_concurrent_marking_and_then_says_the_session_ended(postgres_server):
    """PostgreSQL, where two processes write at once: another connection marks the session
    interrupted in a transaction still open; a renewal meanwhile waits for it (it locks the
    session's row before reading it) and, once the marking commits, answers False. It never
    extends the lease of a session another process has just ended."""
    import psycopg

    name = postgres_server.new_database()
    url = postgres_server.url(name)
    try:
        with Record(url) as record:
            record.add_patient("P-1")
            sid = record.start_session("P-1", "p", TOML, True, {}, lease=30.0)
            answer: list[bool] = []
            with psycopg.connect(url) as other:
                other.execute("UPDATE sessions SET status = 'interrupted' WHERE id = %s", (sid,))
                renewal = threading.Thread(target=lambda: answer.append(record.renew(sid)))
                renewal.start()
                renewal.join(1.0)
                assert renewal.is_alive() and answer == []  # waiting on the row
                other.commit()
                renewal.join(30.0)
            assert answer == [False]
            assert [s["status"] for s in record.sessions("P-1")] == ["interrupted"]
    finally:
        postgres_server.drop_database(name)


def test_a_process_is_told_from_a_later_one_by_its_start_time_since_boot():
    """What a session records of its process, beside its number: its start time in clock ticks
    since boot, from ``/proc``; of a process started now, within 2 s of the machine's uptime."""
    from rehab_ilc.therapy.record import _proc_stat

    child = subprocess.Popen(["sleep", "30"])
    try:
        state, start = _proc_stat(child.pid)
        uptime = float(Path("/proc/uptime").read_text().split()[0])
        assert state in "RSD" and abs(int(start) / os.sysconf("SC_CLK_TCK") - uptime) < 2.0, (start, uptime)
    finally:
        child.kill()
        child.wait()


def test_a_live_holder_whose_process_cannot_be_read_is_not_taken_for_dead(tmp_path, monkeypatch):
    """``/proc`` mounted ``hidepid`` or another user's process: its stat unreadable is no evidence
    that it ended. The lease decides: the session is not reaped and the patient's next is refused."""
    import rehab_ilc.therapy.record as record_module

    db = tmp_path / "record.sqlite"
    with Record(db) as holder:  # this process holds the session: alive
        holder.add_patient("P-1")
        sid = holder.start_session("P-1", "p", TOML, True, {})
        stat = f"/proc/{os.getpid()}/stat"

        def unreadable(path, *args, **kwargs):
            if str(path) == stat:
                raise PermissionError(13, "Permission denied", path)
            return open(path, *args, **kwargs)

        monkeypatch.setattr(record_module, "open", unreadable, raising=False)
        with Record(db) as other:
            assert other.reaped == []
            with pytest.raises(SessionRunning):
                other.start_session("P-1", "p", TOML, True, {})
            assert [s["status"] for s in other.sessions("P-1")] == ["running"]
        holder.end_session(sid, "completed", {})


def test_a_role_that_may_only_read_opens_the_record_read_only_without_reaping(postgres_server):
    """A PostgreSQL role with ``SELECT`` only: reaping (which locks rows to update them) is skipped
    and the record opens read-only, its running session read as it is."""
    import psycopg

    database = postgres_server.new_database()
    role, password = f"reader_{uuid.uuid4().hex[:8]}", "reader-pw"
    url = postgres_server.url(database)
    try:
        with Record(url) as record:
            record.add_patient("P-1")
            sid = record.start_session("P-1", "p", TOML, True, {})
        _elsewhere(url, sid)
        _lease_expires(url, sid, datetime.now(timezone.utc) - timedelta(seconds=1))  # one that a writer reaps
        with psycopg.connect(url, autocommit=True) as admin:
            admin.execute(f"CREATE ROLE {role} LOGIN PASSWORD '{password}'")
            admin.execute(f"GRANT USAGE ON SCHEMA public TO {role}")
            admin.execute(f"GRANT SELECT ON ALL TABLES IN SCHEMA public TO {role}")
        reader_url = url.replace(f"postgres:{postgres_server.password}@", f"{role}:{password}@")
        with Record(reader_url) as reader:
            assert reader.read_only and reader.reaped == []
            [session] = reader.sessions("P-1")
            assert session["id"] == sid and session["status"] == "running"
            assert reader.events(sid) == []
        with Record(url) as writer:  # a role that may write reaps it
            assert [found["id"] for found in writer.reaped] == [sid]
    finally:
        postgres_server.drop_database(database)
        with psycopg.connect(postgres_server.url(), autocommit=True) as admin:
            admin.execute(f"DROP ROLE IF EXISTS {role}")


def _start_at_once(db_url: str, patient: str, n: int) -> list[str]:
    """``n`` records (each its own engine and connections, as processes have) start a session of
    ``patient`` at the same moment: what each got."""
    barrier = threading.Barrier(n)
    outcomes: list[str] = []

    def start() -> None:
        with Record(db_url) as record:
            barrier.wait()
            try:
                record.start_session(patient, "p", TOML, True, {})
                outcomes.append("started")
            except SessionRunning:
                outcomes.append("refused")

    threads = [threading.Thread(target=start) for _ in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    return outcomes


def test_of_sessions_started_at_the_same_moment_one_runs_and_the_others_are_refused(db_url):
    with Record(db_url) as record:
        for i in range(4):
            record.add_patient(f"P-{i}")
    for i in range(4):
        outcomes = _start_at_once(db_url, f"P-{i}", 4)
        assert sorted(outcomes) == ["refused", "refused", "refused", "started"], outcomes
    with Record(db_url) as record:
        for i in range(4):
            assert [s["status"] for s in record.sessions(f"P-{i}")] == ["running"]


def test_the_database_itself_refuses_a_second_running_session_of_a_patient(db_url):
    """The unique index, not the check before it, is what makes two at once impossible."""
    with Record(db_url) as record:
        record.add_patient("P-1")
        record.start_session("P-1", "p", TOML, True, {})
    engine = open_engine(db_url)
    row = (
        "INSERT INTO sessions (patient_id, number, protocol, protocol_toml, started_at, status, simulated, config) "
        "VALUES ('P-1', {}, 'p', '', '2030-01-01 00:00:00', '{}', true, '{{}}')"
    )
    try:
        with pytest.raises(sa.exc.IntegrityError, match="uq_sessions_running_patient_id|UNIQUE"):
            with engine.begin() as connection:
                connection.execute(sa.text(row.format(2, "running")))
        with engine.begin() as connection:  # an ended one is no hold
            connection.execute(sa.text(row.format(3, "completed")))
    finally:
        engine.dispose()


def test_a_record_written_before_leases_is_upgraded_and_its_running_sessions_marked(db_url):
    """A record at the revision before leases, with two sessions of one patient left running (which
    that schema allowed): the upgrade marks both interrupted and keeps what they recorded."""
    command.upgrade(alembic_config(db_url), "0002")
    engine = open_engine(db_url)
    t = "'2030-01-01 00:00:00'"
    rows = [
        f"INSERT INTO patients (id, created_at, notes) VALUES ('P-1', {t}, '{{}}')",
        *(
            "INSERT INTO sessions (patient_id, number, protocol, protocol_toml, started_at, status, simulated, "
            f"config) VALUES ('P-1', {n}, 'p', '', {t}, '{status}', true, '{{}}')"
            for n, status in ((1, "running"), (2, "completed"), (3, "running"))
        ),
        f"""INSERT INTO phases (session_id, "index", name, kind, started_at)
            VALUES ((SELECT id FROM sessions WHERE number = 3), 0, 'ex', 'exercise', {t})""",
        f"""INSERT INTO repetitions (phase_id, "index", block, started_at, metrics, completed)
            VALUES ((SELECT id FROM phases), 0, 0, {t}, '{{"rom": 0.5}}', true)""",
    ]
    try:
        with engine.begin() as connection:
            for sql in rows:
                connection.execute(sa.text(sql))
    finally:
        engine.dispose()
    with Record(db_url) as record:
        sessions = record.sessions("P-1")
        assert [(s["number"], s["status"]) for s in sessions] == [
            (1, "interrupted"),
            (2, "completed"),
            (3, "interrupted"),
        ]
        for s in (sessions[0], sessions[2]):
            (event,) = record.events(s["id"])
            assert event["kind"] == "interrupted" and "holds no lease" in event["detail"]["reason"]
        assert [r["metrics"] for r in record.repetitions(sessions[2]["id"])] == [{"rom": 0.5}]
        record.start_session("P-1", "p", TOML, True, {})
        assert [s["number"] for s in record.sessions("P-1")] == [1, 2, 3, 4]
    assert _version(db_url) == [_head()]


# --- opening: paths, URLs and one-line errors -------------------------------------------------


def test_a_path_is_made_absolute(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with Record("record.sqlite") as record:
        assert record.url == f"sqlite:///{tmp_path / 'record.sqlite'}"
        record.add_patient("P-1")
    with Record(tmp_path / "record.sqlite") as record, Record(f"sqlite:///{tmp_path}/record.sqlite") as same:
        assert [p["id"] for p in record.patients()] == [p["id"] for p in same.patients()] == ["P-1"]


def test_a_directory_that_does_not_exist_is_one_line(tmp_path):
    with pytest.raises(RecordError) as caught:
        Record(tmp_path / "missing" / "record.sqlite")
    assert "does not exist" in _one_line_error(caught.value)
    with pytest.raises(RecordError) as caught:
        Record(tmp_path)
    assert "is a directory" in _one_line_error(caught.value)


def test_a_file_that_is_not_a_record_is_one_line(tmp_path):
    text = tmp_path / "notes.txt"
    text.write_text("not a database\n" * 20)
    with pytest.raises(RecordError) as caught:
        Record(text)
    assert "not a patient record" in _one_line_error(caught.value)
    assert text.read_text() == "not a database\n" * 20  # left alone

    import sqlite3

    other = tmp_path / "other.sqlite"
    with sqlite3.connect(other) as connection:
        connection.execute("CREATE TABLE accounts (id INTEGER)")
    connection.close()
    with pytest.raises(RecordError) as caught:
        Record(other)
    assert "not a patient record" in _one_line_error(caught.value) and "accounts" in str(caught.value)


def test_an_empty_file_becomes_a_record(tmp_path):
    empty = tmp_path / "record.sqlite"
    empty.touch()
    with Record(empty) as record:
        record.add_patient("P-1")


def test_reading_a_record_that_is_not_there_makes_none(db_url, tmp_path):
    """``create=False`` (what reading commands ask): a file that does not exist, or a database
    without the record's schema, is refused in one line and left as it was; a record is found."""
    sqlite = "://" not in db_url
    with pytest.raises(RecordError) as caught:
        Record(db_url, create=False)
    assert "no record there" in _one_line_error(caught.value) and "therapy run` makes one" in str(caught.value)
    if sqlite:
        assert not Path(db_url).exists()  # nothing made
    else:
        assert _tables(db_url) == set()
    empty = tmp_path / "empty.sqlite"
    empty.touch()
    with pytest.raises(RecordError, match="no patient record's schema"):
        Record(empty, create=False)
    assert empty.stat().st_size == 0
    with Record(db_url) as record:  # the default: a record is made here
        record.add_patient("P-1")
    with Record(db_url, create=False) as record:
        assert [p["id"] for p in record.patients()] == ["P-1"]


def test_a_password_is_masked_where_it_is_quoted_and_nowhere_else():
    """A short password is masked in a URL or a DSN the driver quotes, not where its letters happen
    to occur in the message ("port" stays "port" for the password "p")."""
    import sqlalchemy.exc

    from rehab_ilc.therapy.record import _PASSWORD_IN_DSN, _mask

    record = object.__new__(Record)
    record._url = sa.engine.make_url("postgresql+psycopg://clinic:p@127.0.0.1:1/record")
    record.url = record._url.render_as_string(hide_password=True)
    orig = Exception(
        'connection to server at "127.0.0.1", port 1 failed: password=p host=x dsn postgresql://clinic:p@h/d'
    )
    err = sqlalchemy.exc.OperationalError("connect", {}, orig)
    message = str(record._db_error(err))
    assert "port 1 failed" in message
    assert "password=***" in message and "postgresql://clinic:***@h/d" in message
    assert _PASSWORD_IN_DSN.sub(r"\1***", _mask("password = 'a b'")) == "password = ***"


def test_a_record_from_a_newer_version_is_one_line(db_url):
    with Record(db_url):
        pass
    engine = open_engine(db_url)
    with engine.begin() as connection:
        connection.execute(sa.text("UPDATE alembic_version SET version_num = 'ffff9999'"))
    engine.dispose()
    with pytest.raises(RecordError) as caught:
        Record(db_url)
    assert "(ffff9999) is newer than this rehab_ilc knows" in _one_line_error(caught.value)


def test_a_server_where_nothing_listens_is_one_line_without_the_password():
    url = "postgresql://clinic:hunter2@127.0.0.1:9/record"
    with pytest.raises(RecordError) as caught:
        Record(url)
    message = _one_line_error(caught.value, "hunter2")
    assert "cannot use the database server" in message and "clinic:***@127.0.0.1:9" in message


def test_an_unsupported_url_is_one_line_without_the_password():
    with pytest.raises(RecordError) as caught:
        Record("mysql://clinic:hunter2@localhost/record")
    assert "not supported" in _one_line_error(caught.value, "hunter2")


def test_postgresql_urls_mean_psycopg_and_mask_the_password(postgres_server):
    name = postgres_server.new_database()
    try:
        for url in (postgres_server.url(name), postgres_server.url(name).replace("postgresql:", "postgresql+psycopg:")):
            with Record(url) as record:
                assert record.url.startswith("postgresql+psycopg://postgres:***@")
                assert postgres_server.password not in repr(record) and postgres_server.password not in record.url
                record.add_patient("P-1")
        with pytest.raises(RecordError) as caught:
            Record(postgres_server.url(name, password="wrong-password"))
        message = _one_line_error(caught.value, "wrong-password", postgres_server.password)
        assert "password authentication failed" in message
    finally:
        postgres_server.drop_database(name)


def test_a_closed_record_says_so(tmp_path):
    record = Record(tmp_path / "record.sqlite")
    record.close()
    record.close()
    with pytest.raises(RecordError, match="closed"):
        record.patients()


def test_a_stop_signal_during_a_transaction_is_raised_when_it_is_over(tmp_path):
    """A signal's exception raised from its handler in the middle of a database call would leave
    the driver's connection mid-query: inside a transaction it waits for the commit."""
    import signal

    from rehab_ilc.therapy.record import defer_or_raise, signals_deferred

    class Stop(BaseException):
        pass

    with pytest.raises(Stop):
        defer_or_raise(Stop())  # no transaction: at once
    done = []
    with pytest.raises(Stop), signals_deferred():
        defer_or_raise(Stop())
        done.append("the rest of the transaction")
    assert done == ["the rest of the transaction"]
    # through the record itself: a SIGINT in a write comes out after the write is committed
    record = Record(tmp_path / "r.sqlite")
    try:

        def handler(signum, frame):
            defer_or_raise(Stop())

        old = signal.signal(signal.SIGINT, handler)
        try:
            with pytest.raises(Stop):
                with record._tx() as session:
                    signal.raise_signal(signal.SIGINT)
                    session.execute(sa.text("CREATE TABLE probe (x INTEGER)"))
                    session.execute(sa.text("INSERT INTO probe VALUES (1)"))
        finally:
            signal.signal(signal.SIGINT, old)
        with record._tx() as session:
            assert session.execute(sa.text("SELECT x FROM probe")).scalar() == 1
    finally:
        record.close()
