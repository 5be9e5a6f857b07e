"""rehab-ilc therapy: a simulated course from one command into SQLite and into PostgreSQL, the
progress report, the patients, the shipped protocols, and one-line errors."""

import subprocess
import sys

import numpy as np
import pytest

from rehab_ilc.therapy.record import Record

pytestmark = pytest.mark.slow


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "rehab_ilc.cli", "therapy", *args], capture_output=True, text=True)


def _course(db, tmp_path):
    run = _cli("run", "passive-standard", "--patient", "P9", "--db", db, "--sessions", "5", "--quiet")
    assert run.returncode == 0, run.stderr
    assert "session 2 done: 35 repetitions, starts warm (last session)" in " ".join(run.stdout.split())
    report = tmp_path / "report.html"
    rep = _cli("report", "--patient", "P9", "--db", db, "--out", str(report))
    assert rep.returncode == 0, rep.stderr
    assert report.stat().st_size > 20_000 and "P9" in report.read_text()
    pdf = tmp_path / "report.pdf"
    rep = _cli("report", "--patient", "P9", "--db", db, "--out", str(pdf))
    assert rep.returncode == 0 and rep.stdout.strip() == f"wrote {pdf}", rep.stderr
    assert pdf.read_bytes().startswith(b"%PDF-") and b"/Title (Progress report: patient P9)" in pdf.read_bytes()
    patients = _cli("patients", "--db", db)
    assert patients.stdout.startswith("P9: 5 session(s), last ")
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
    listed = _cli("protocols")
    assert listed.returncode == 0 and listed.stdout.startswith("passive-standard: Calibration, range-of-motion check")
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[[phases]]\nkind = "prom_check"\nspeed = -1\n')
    res = _cli("run", str(bad), "--patient", "P", "--db", str(tmp_path / "r.sqlite"))
    assert res.returncode == 2 and not (tmp_path / "r.sqlite").exists()
    assert res.stderr.strip() == "error: phases.0.speed: Input should be greater than 0, got -1"
    gains = tmp_path / "gains.toml"
    gains.write_text('name = "x"\n[set]\n"controller.kp" = [-1, 1]\n[[phases]]\nkind = "prom_check"\n')
    res = _cli("run", str(gains), "--patient", "P", "--db", str(tmp_path / "g.sqlite"))
    assert res.returncode == 2 and not (tmp_path / "g.sqlite").exists()
    assert res.stderr.strip() == "error: PROTOCOL: controller.kp.0: Input should be greater than 0, got -1"
    res = _cli("run", "passive-standard", "--patient", "P", "--db", str(tmp_path / "no" / "such" / "r.sqlite"))
    assert res.returncode == 2 and res.stderr.startswith("error: --db ") and len(res.stderr.strip().splitlines()) == 1
    res = _cli("report", "--patient", "nobody", "--db", str(tmp_path / "e.sqlite"), "--out", str(tmp_path / "x.html"))
    assert res.returncode == 2 and res.stderr.startswith("error: --patient:")
