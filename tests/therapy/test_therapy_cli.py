"""rehab-ilc therapy: a simulated course from one command into SQLite and into PostgreSQL, the
progress report, the patients, the shipped protocols; a run ended by SIGTERM, Ctrl-C or a kill,
a second run at once; and one-line errors for patient IDs, read-only, locked records and report
directories."""

import ctypes
import os
import re
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
import sqlalchemy as sa

from rehab_ilc.therapy.record import LOCK_WAIT, Record, open_engine

pytestmark = pytest.mark.slow


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "rehab_ilc.cli", "therapy", *args], capture_output=True, text=True)


def _cli_here(*args):
    """The command in this process (typer's runner): for the commands that only read a record
    or refuse before any work, without a new interpreter's start for each."""
    from types import SimpleNamespace

    from typer.testing import CliRunner

    from rehab_ilc.cli import app

    res = CliRunner().invoke(app, ["therapy", *args])
    return SimpleNamespace(returncode=res.exit_code, stdout=res.stdout, stderr=res.stderr)


def _course(db, tmp_path):
    run = _cli("run", "passive-standard", "--patient", "P9", "--db", db, "--sessions", "2", "--quiet")
    assert run.returncode == 0, run.stderr
    assert "session 2 done: 35 repetitions, starts warm (last session)" in " ".join(run.stdout.split())
    report = tmp_path / "report.html"
    rep = _cli_here("report", "--patient", "P9", "--db", db, "--out", str(report))
    assert rep.returncode == 0, rep.stderr
    assert report.stat().st_size > 20_000 and "P9" in report.read_text()
    pdf = tmp_path / "report.pdf"
    rep = _cli_here("report", "--patient", "P9", "--db", db, "--out", str(pdf))
    assert rep.returncode == 0 and rep.stdout.strip() == f"wrote {pdf}", rep.stderr
    assert pdf.read_bytes().startswith(b"%PDF-") and b"/Title (Progress report: patient P9)" in pdf.read_bytes()
    patients = _cli_here("patients", "--db", db)
    assert patients.stdout.startswith("P9: 2 session(s), last ")
    record = Record(db)
    sessions = record.sessions("P9")
    record.close()
    return [s["summary"] for s in sessions]


def test_a_course_into_sqlite_and_into_postgresql(tmp_path, postgres_server):
    lite = _course(str(tmp_path / "record.sqlite"), tmp_path)
    pg = _course(postgres_server.url(postgres_server.new_database()), tmp_path)
    # the same simulated patient and protocol: the same numbers in both databases
    assert lite == pg
    assert lite[1]["first_residual"] <= 2 * lite[0]["last_residual"]
    for s in lite:  # the calibration finds the simulated patient's stiffness, session by session
        est, true = np.array(s["stiffness"]), np.array(s["simulated_stiffness"])
        assert np.all(np.abs(est - true) <= 0.15 * true)
    assert np.all(np.diff([s["simulated_stiffness"] for s in lite], axis=0) < 0)


def test_protocols_and_errors(tmp_path):
    listed = _cli_here("protocols")
    assert listed.returncode == 0 and listed.stdout.startswith("passive-standard: Calibration, range-of-motion check")
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[[phases]]\nkind = "prom_check"\nspeed = -1\n')
    res = _cli_here("run", str(bad), "--patient", "P", "--db", str(tmp_path / "r.sqlite"))
    assert res.returncode == 2 and not (tmp_path / "r.sqlite").exists()
    assert res.stderr.strip() == "error: phases.0.speed: Input should be greater than 0, got -1"
    gains = tmp_path / "gains.toml"
    gains.write_text('name = "x"\n[set]\n"controller.kp" = [-1, 1]\n[[phases]]\nkind = "prom_check"\n')
    res = _cli_here("run", str(gains), "--patient", "P", "--db", str(tmp_path / "g.sqlite"))
    assert res.returncode == 2 and not (tmp_path / "g.sqlite").exists()
    assert res.stderr.strip() == "error: PROTOCOL: controller.kp.0: Input should be greater than 0, got -1"
    # the muscle arm with the torque arms' calibration gains: refused before the record is made
    pam = tmp_path / "pam.toml"
    pam.write_text(
        'name = "x"\npreset = "impedance-pam"\n[set]\n"calibration.kp" = [80, 80]\n"calibration.kd" = [12, 12]\n'
        '"calibration.ki" = [400, 400]\n[[phases]]\nkind = "prom_check"\n'
    )
    res = _cli_here("run", str(pam), "--patient", "P", "--db", str(tmp_path / "p.sqlite"))
    assert res.returncode == 2 and not (tmp_path / "p.sqlite").exists()
    assert res.stderr.startswith(
        "error: PROTOCOL: calibration.kp / ki / kd: the position loop of the calibration phases"
    )
    assert len(res.stderr.strip().splitlines()) == 1
    res = _cli_here("run", "passive-standard", "--patient", "P", "--db", str(tmp_path / "no" / "such" / "r.sqlite"))
    assert res.returncode == 2 and res.stderr.startswith("error: --db ") and len(res.stderr.strip().splitlines()) == 1
    Record(tmp_path / "e.sqlite").close()
    res = _cli_here(
        "report", "--patient", "nobody", "--db", str(tmp_path / "e.sqlite"), "--out", str(tmp_path / "x.html")
    )
    assert res.returncode == 2 and res.stderr.startswith("error: --patient:")


def test_a_mistyped_record_is_refused_and_never_made(tmp_path, postgres_server):
    """Only `therapy run` makes a record: `patients` and `report` refuse a file that does not
    exist, or a database without the record's tables, in one line, and leave nothing behind."""
    typo = tmp_path / "typo.sqlite"
    name = postgres_server.new_database()
    try:
        for db, why in (
            (str(typo), "the file does not exist"),
            (postgres_server.url(name), "no patient record's schema"),
        ):
            for args in (("patients",), ("report", "--patient", "P1", "--out", str(tmp_path / "r.html"))):
                res = _cli_here(*args, "--db", db)
                assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
                assert "no record there" in res.stderr and why in res.stderr
                assert "therapy run` makes one" in res.stderr and postgres_server.password not in res.stderr
        assert not typo.exists() and not (tmp_path / "r.html").exists()
        engine = open_engine(postgres_server.url(name))
        assert sa.inspect(engine).get_table_names() == []
        engine.dispose()
    finally:
        postgres_server.drop_database(name)


def test_a_report_of_an_unknown_kind_is_refused_before_the_record_is_read(tmp_path):
    db = tmp_path / "r.sqlite"
    with Record(db) as record:
        record.add_patient("P1")
    for name in ("P1.docx", "P1"):
        res = _cli("report", "--patient", "P1", "--db", str(db), "--out", str(tmp_path / name))
        assert res.returncode == 2 and res.stderr.startswith(
            f"error: --out {tmp_path / name}: give FILE.html or FILE.pdf"
        )
        assert not (tmp_path / name).exists()
    from rehab_ilc.therapy.report import write_progress_report

    with Record(db) as record, pytest.raises(ValueError, match="a report is FILE.html or FILE.pdf, not .docx"):
        write_progress_report(record, "P1", tmp_path / "P1.docx")


# --- a run ended by a signal or a kill; a second run at once ------------------------------------


def _start(db, sessions=20):
    """``therapy run`` of a long course as a process of its own, its output kept."""
    return subprocess.Popen(
        [sys.executable, "-m", "rehab_ilc.cli", "therapy", "run", "passive-standard", "--patient", "P1"]
        + ["--db", db, "--sessions", str(sessions), "--quiet"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _count(db, sql):
    engine = open_engine(db)
    try:
        with engine.connect() as connection:
            return connection.execute(sa.text(sql)).scalar()
    except sa.exc.DBAPIError:  # no tables yet
        return 0
    finally:
        engine.dispose()


def _wait_for_repetitions(db, proc, n, timeout=600):
    """Until ``n`` repetitions are in the record (the run well into a session)."""
    deadline = time.monotonic() + timeout
    while _count(db, "SELECT count(*) FROM repetitions") < n:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the run recorded too few repetitions in time"
        time.sleep(0.2)


_REFUSED = re.compile(
    r"error: --db \S+: patient P1 has session (\d+) running \(pid (\d+) on \S+, its lease renewed until "
    r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ\): one session per patient at a time; wait for it to end, or stop it"
)


def _refused_while_running(db, first):
    second = _cli("run", "passive-standard", "--patient", "P1", "--db", db, "--quiet")
    assert second.returncode == 2 and second.stdout == "", second
    [line] = second.stderr.splitlines()
    match = _REFUSED.fullmatch(line)
    assert match and int(match[2]) == first.pid, line


@pytest.mark.parametrize(
    ("signame", "backend"), [("SIGTERM", "sqlite"), ("SIGINT", "postgresql")], indirect=["backend"]
)
def test_a_signal_ends_the_session_as_interrupted_with_one_line(signame, db_url):
    signum = getattr(signal, signame)
    first = _start(db_url)
    try:
        _wait_for_repetitions(db_url, first, 20)
        _refused_while_running(db_url, first)  # and the first one goes on
        kept_before = _count(db_url, "SELECT count(*) FROM repetitions")
        first.send_signal(signum)
        out, err = first.communicate(timeout=120)
    finally:
        if first.poll() is None:
            first.kill()
            first.communicate()
    assert first.returncode == 128 + signum, err
    [line] = err.splitlines()
    match = re.fullmatch(
        rf"interrupted \({signame}\): session (\d+) of patient P1 is recorded as interrupted with its (\d+) finished "
        r"repetition\(s\) and (\d+) completed phase\(s\); to continue, run the same command again with --sessions "
        r"(\d+) \(session (\d+) starts from what was learned\)",
        line,
    )
    assert match, line
    number, kept, phases, left = (int(match[i]) for i in range(1, 5))
    assert left == 20 - (number - 1) and int(match[5]) == number + 1
    with Record(db_url) as record:
        assert record.reaped == []
        sessions = record.sessions("P1")
        assert [s["status"] for s in sessions] == ["completed"] * (number - 1) + ["interrupted"]
        sid = sessions[-1]["id"]
        assert (
            len(record.repetitions(sid)) == kept
            and sum(p["ended_at"] is not None for p in record.phases(sid)) == phases
        )
        assert _count(db_url, "SELECT count(*) FROM repetitions") >= kept_before  # nothing recorded was lost
        [event] = [e for e in record.events(sid) if e["kind"] == "interrupted"]
        assert event["detail"]["reason"] == f"Terminated: {signame}: the process was asked to stop"
    # and the next run continues with the next session
    again = _cli("run", "passive-standard", "--patient", "P1", "--db", db_url, "--quiet")
    assert again.returncode == 0 and f"session {number + 1} done" in again.stdout, again.stderr


@pytest.mark.parametrize("backend", ["postgresql"], indirect=True)
def test_a_killed_run_is_found_by_the_next_and_marked_interrupted(db_url):
    """SIGKILL: no handler runs, the session stays running; the next run's opening finds its
    process gone, marks it, says so, and runs the next session."""
    first = _start(db_url)
    try:
        _wait_for_repetitions(db_url, first, 10)
        _refused_while_running(db_url, first)
        first.kill()
        first.communicate(timeout=60)
    finally:
        if first.poll() is None:
            first.kill()
    assert first.returncode == -signal.SIGKILL
    assert _count(db_url, "SELECT count(*) FROM sessions WHERE status = 'running'") == 1  # nothing marked it
    number = _count(db_url, "SELECT max(number) FROM sessions")
    kept = _count(
        db_url,
        "SELECT count(*) FROM repetitions r JOIN phases p ON r.phase_id = p.id "
        f"JOIN sessions s ON p.session_id = s.id WHERE s.number = {number}",
    )
    again = _cli("run", "passive-standard", "--patient", "P1", "--db", db_url, "--quiet")
    assert again.returncode == 0, again.stderr
    assert again.stderr.splitlines()[0] == (
        f"session {number} of patient P1 was left running (its process, pid {first.pid} on {socket.gethostname()}, "
        "has ended; found when the record was opened): marked interrupted, everything it recorded kept"
    )
    assert f"session {number + 1} done" in again.stdout
    with Record(db_url) as record:
        sessions = record.sessions("P1")
        assert [s["status"] for s in sessions] == ["completed"] * (number - 1) + ["interrupted", "completed"]
        assert len(record.repetitions(sessions[number - 1]["id"])) == kept


# --- one line for what a user gives that cannot be ------------------------------------------------

_RULE = "give 1 to 128 printable characters, no spaces at either end"


@pytest.mark.parametrize(
    ("patient", "why"),
    [
        ("P" * 129, "129 characters, longer than 128"),
        ("", "empty"),
        (" P1", "character 1 is a space at its end"),
        ("P1\nP2: 3 session(s)", "character 3 is U+000A (Cc), not printable"),
        ("\u202eP1", "character 1 is U+202E (RIGHT-TO-LEFT OVERRIDE), not printable"),
    ],
)
def test_a_patient_id_that_cannot_be_is_refused_in_one_line_before_anything_starts(tmp_path, patient, why):
    db = tmp_path / "r.sqlite"
    for command in (["run", "passive-standard"], ["report", "--out", str(tmp_path / "r.html")]):
        res = _cli_here(*command, "--patient", patient, "--db", str(db))
        assert (res.returncode, res.stderr) == (2, f"error: --patient: {why}; {_RULE}\n"), res.stderr
    assert not db.exists() and not (tmp_path / "r.html").exists()


def test_the_patients_listing_cannot_be_spoofed_by_an_id(tmp_path):
    """IDs an older version let in: each patient is still one line, shown escaped."""
    db = tmp_path / "r.sqlite"
    with Record(db) as record:
        record.add_patient("P-1")
    forged = ["P-2\nP-9: 99 session(s)", "\u202eP-3", "P-4 ", "P-5\x1b[2J"]
    engine = open_engine(db)
    try:
        with engine.begin() as connection:
            for patient in forged:
                connection.execute(
                    sa.text("INSERT INTO patients (id, created_at, notes) VALUES (:id, '2030-01-01 00:00:00', '{}')"),
                    {"id": patient},
                )
    finally:
        engine.dispose()
    res = _cli("patients", "--db", str(db))
    assert res.returncode == 0, res.stderr
    assert sorted(res.stdout.splitlines()) == sorted(
        ["P-1: 0 session(s)"] + [f"{ascii(p)}: 0 session(s)" for p in forged]
    )
    assert res.stdout.isascii()


def _no_file_override():
    """In the child, before it runs: a root process loses the capabilities that let it write any
    file whatever its mode, so a read-only file is read-only to it as to any user."""
    if os.geteuid() != 0:
        return
    libc = ctypes.CDLL(None, use_errno=True)
    for cap in (1, 2, 3):  # CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH, CAP_FOWNER
        if libc.prctl(24, cap, 0, 0, 0) != 0:  # PR_CAPBSET_DROP
            raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP)")


def _cli_as_user(*args):
    try:
        return subprocess.run(
            [sys.executable, "-m", "rehab_ilc.cli", "therapy", *args],
            capture_output=True,
            text=True,
            preexec_fn=_no_file_override,
        )
    except subprocess.SubprocessError as err:
        pytest.skip(f"cannot drop root's file capabilities here ({err})")


def test_a_read_only_record_is_refused_by_run_and_read_by_the_others(tmp_path):
    db = tmp_path / "r.sqlite"
    with Record(db) as record:
        record.add_patient("P1")
    db.chmod(0o444)
    before = db.read_bytes()
    res = _cli_as_user("run", "passive-standard", "--patient", "P1", "--db", str(db))
    assert (res.returncode, res.stderr) == (
        2,
        f"error: --db sqlite:///{db}: the record is read-only for this user; a session writes to it (give a writable "
        "one)\n",
    )
    res = _cli_as_user("patients", "--db", str(db))
    assert (res.returncode, res.stdout) == (0, "P1: 0 session(s)\n"), res.stderr
    assert db.read_bytes() == before


LOCKER = "import sqlite3, sys, time\nc = sqlite3.connect(sys.argv[1], isolation_level=None)\n" + (
    "c.execute('BEGIN EXCLUSIVE')\nprint('locked', flush=True)\ntime.sleep(300)\n"
)


def test_a_record_locked_by_another_process_is_one_line_after_a_bounded_wait(tmp_path):
    db = tmp_path / "r.sqlite"
    with Record(db) as record:
        record.add_patient("P1")
    locker = subprocess.Popen([sys.executable, "-c", LOCKER, str(db)], stdout=subprocess.PIPE, text=True)
    try:
        assert locker.stdout.readline() == "locked\n"
        start = time.monotonic()
        commands = [["patients", "--db", str(db)], ["run", "passive-standard", "--patient", "P1", "--db", str(db)]]
        procs = [
            subprocess.Popen(
                [sys.executable, "-m", "rehab_ilc.cli", "therapy", *c], stdout=subprocess.PIPE, stderr=subprocess.PIPE
            )
            for c in commands
        ]
        results = [p.communicate(timeout=120) for p in procs]
        elapsed = time.monotonic() - start
    finally:
        locker.kill()
        locker.communicate()
    for proc, (_, err) in zip(procs, results, strict=True):
        assert proc.returncode == 2
        assert err.decode() == (
            f"error: --db sqlite:///{db}: another process holds the record locked (waited {LOCK_WAIT:g} s): try again "
            "when it has finished\n"
        )
    # bounded: the wait plus two interpreters' start-up and imports, however loaded the machine
    assert LOCK_WAIT <= elapsed < LOCK_WAIT + 60


def test_a_report_into_a_missing_or_read_only_directory_is_one_line(tmp_path):
    db = tmp_path / "r.sqlite"
    with Record(db) as record:
        record.add_patient("P1")
    missing = tmp_path / "no" / "such" / "r.html"
    res = _cli("report", "--patient", "P1", "--db", str(db), "--out", str(missing))
    assert (res.returncode, res.stderr) == (
        2,
        f"error: --out {missing}: the directory {missing.parent} does not exist\n",
    )
    res = _cli("report", "--patient", "P1", "--db", str(db), "--out", str(tmp_path))
    assert (res.returncode, res.stderr) == (2, f"error: --out {tmp_path}: is a directory; give FILE.html or FILE.pdf\n")
    locked = tmp_path / "ro"
    locked.mkdir()
    locked.chmod(0o555)
    out = locked / "r.pdf"
    res = _cli_as_user("report", "--patient", "P1", "--db", str(db), "--out", str(out))
    assert (res.returncode, res.stderr) == (
        2,
        f"error: --out {out}: this user cannot write in {locked} (its permissions)\n",
    )
    assert list(locked.iterdir()) == []
