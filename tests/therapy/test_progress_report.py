"""The patient's progress report: one self-contained HTML page, and the numbers behind it
equal to those computed straight from the record."""

import base64
import html
import re

import numpy as np
import pytest

from rehab_ilc.therapy.protocol import parse_protocol
from rehab_ilc.therapy.record import Record
from rehab_ilc.therapy.report import progress_table, render_progress_report, write_progress_report
from rehab_ilc.therapy.runner import SimulatedPatient, SimulationBackend, TherapyRunner

pytestmark = pytest.mark.slow

# characters HTML gives a meaning to: the report must show them, not obey them
PATIENT = "P<7> & co"

SHORT = {
    "name": "short",
    "preset": "impedance",
    "set": {"patient.variation": "none"},
    "limits": {"max_contact_force": 35.0, "joint_min": [-1.0, -0.2], "joint_max": [1.2, 1.9]},
    "progression": {"window": 3, "max_rms_error": 0.03},
    "phases": [
        {"kind": "zero_force_sensor", "duration": 0.3},
        {"kind": "prom_check", "speed": 0.5, "force_threshold": 15.0},
        {"kind": "warm_up", "repetitions": 1, "range": 0.4},
        {"kind": "exercise", "name": "block 1", "repetitions": 4, "range": 0.6, "frequency": 1.0},
        {"kind": "exercise", "name": "block 2", "repetitions": 4, "range": 0.6, "frequency": 1.0},
        {"kind": "cool_down", "repetitions": 1, "range": 0.4},
    ],
}


@pytest.fixture(scope="module")
def course(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    record = Record(out / "record.sqlite")
    runner = TherapyRunner(
        parse_protocol(SHORT),
        "name = 'short'",
        record,
        PATIENT,
        SimulationBackend(),
        SimulatedPatient.for_patient(PATIENT),
    )
    for _ in range(3):
        runner.run_session()
    path = write_progress_report(record, PATIENT, out / "report.html")
    yield record, path
    record.close()


def _exercise(record, session):
    return [r["metrics"] for r in record.repetitions(session["id"]) if r["phase_kind"] == "exercise"]


def test_the_report_is_one_self_contained_file(course):
    _, path = course
    assert path.is_file()
    text = path.read_text(encoding="utf-8")
    assert text.startswith("<!DOCTYPE html>") and text.rstrip().endswith("</html>")
    assert "<script" not in text.lower()
    links = re.findall(r"""(?:src|href)\s*=\s*["']([^"']*)["']""", text, flags=re.IGNORECASE)
    assert links, "the figures are images"
    assert not [u for u in links if re.match(r"\s*(https?:)?//", u, flags=re.IGNORECASE)]
    assert "@import" not in text and "url(" not in text
    images = re.findall(r'<img src="data:image/png;base64,([A-Za-z0-9+/=]+)"', text)
    assert len(images) >= 10 and len(images) == len(links)
    for data in images:
        assert base64.b64decode(data, validate=True).startswith(b"\x89PNG\r\n\x1a\n")


def test_the_table_has_the_numbers_of_the_record(course):
    record, _ = course
    sessions = record.sessions(PATIENT)
    table = progress_table(record, PATIENT)
    assert [r["number"] for r in table] == [1, 2, 3] == [s["number"] for s in sessions]
    for row, s in zip(table, sessions, strict=True):
        summary, metrics = s["summary"], _exercise(record, s)
        assert len(metrics) == 8 == row["exercise_repetitions"]
        assert row["repetitions"] == summary["repetitions"] == 1 + 8 + 1
        assert row["sparc_median"] == pytest.approx(np.median([m["sparc"] for m in metrics]), rel=1e-12)
        assert row["ldlj_median"] == pytest.approx(np.median([m["ldlj"] for m in metrics]), rel=1e-12)
        rms = np.median([m["rms_error"] for m in metrics], axis=0)
        assert row["rms_error_median_deg"] == pytest.approx(np.degrees(rms.max()), rel=1e-12)
        peak = [m["peak_force"] for m in metrics]
        assert row["peak_force_median"] == pytest.approx(np.median(peak), rel=1e-12)
        assert row["peak_force_max"] == pytest.approx(np.max(peak), rel=1e-12)
        est, true = np.array(summary["stiffness"]), np.array(summary["simulated_stiffness"])
        np.testing.assert_allclose(row["stiffness"], est, rtol=1e-12)
        np.testing.assert_allclose(row["stiffness_simulated"], true, rtol=1e-12)
        np.testing.assert_allclose(row["stiffness_rel_error"], (est - true) / true, rtol=1e-12)
        np.testing.assert_allclose(row["prom_min_deg"], np.degrees(summary["prom_min"]), rtol=1e-12)
        np.testing.assert_allclose(row["prom_max_deg"], np.degrees(summary["prom_max"]), rtol=1e-12)
        # the runner's own first and last residual: the worse joint of the first and last exercise repetition
        assert row["first_residual"] == pytest.approx(summary["first_residual"], rel=1e-12)
        assert row["last_residual"] == pytest.approx(summary["last_residual"], rel=1e-12)
        assert row["first_residual"] == pytest.approx(max(metrics[0]["rms_impedance_residual"]), rel=1e-12)
        assert row["spasticity_gain_simulated"] == pytest.approx(summary["simulated_spasticity_gain"], rel=1e-12)
        events = record.events(s["id"])
        assert row["events"] == len(events) == sum(row["events_by_kind"].values())
        assert [b["start"] for b in row["blocks"]] == summary["starts"]
    for before, after in zip(table[:-1], table[1:], strict=True):
        assert after["carry_ratio"] == pytest.approx(after["first_residual"] / before["last_residual"], rel=1e-12)
    assert table[0]["carry_ratio"] is None


def test_the_simulated_stiffness_falls_from_session_to_session(course):
    record, _ = course
    simulated = np.array([r["stiffness_simulated"] for r in progress_table(record, PATIENT)])
    assert simulated.shape == (3, 2) and np.all(np.diff(simulated, axis=0) < 0)


def test_the_learning_carried_is_reported(course):
    record, _ = course
    table = progress_table(record, PATIENT)
    assert table[0]["blocks"][0]["warm"] is False and "nothing learned" in table[0]["blocks"][0]["why"]
    assert table[1]["blocks"][0]["warm"] is True and "last session" in table[1]["blocks"][0]["why"]


def test_the_report_shows_every_session_and_the_patient_escaped(course):
    record, path = course
    text = path.read_text(encoding="utf-8")
    assert text == render_progress_report(record, PATIENT)
    assert html.escape(PATIENT) in text and PATIENT not in text
    for n in (1, 2, 3):
        assert f"<summary>Session {n}:" in text
    for heading in ("1. The patient", "2. Across sessions", "3. Each session", "4. The learning carried"):
        assert f"<h2>{heading}</h2>" in text


def test_an_unknown_patient_is_refused(course):
    record, _ = course
    with pytest.raises(ValueError, match="not in the record"):
        render_progress_report(record, "nobody")


def _pdf_pages(data: bytes) -> int:
    return int(re.search(rb"/Type /Pages\s*/Kids \[[^\]]*\]\s*/Count (\d+)", data).group(1))


def test_the_pdf_has_the_pages_tables_and_every_figure_of_the_html(course, tmp_path):
    record, html_path = course
    out = tmp_path / "report.pdf"
    out.write_bytes(b"an older report")
    assert write_progress_report(record, PATIENT, out) == out  # by its name: a PDF
    data = out.read_bytes()
    assert data.startswith(b"%PDF-") and data.rstrip().endswith(b"%%EOF")
    assert f"/Title (Progress report: patient {PATIENT})".encode() in data
    figures = html_path.read_text(encoding="utf-8").count("<img ")
    # the facts, the overview and the stiffness table (3 sessions: a page each), then the figures
    assert _pdf_pages(data) == 3 + figures
    assert [p.name for p in tmp_path.iterdir()] == ["report.pdf"]  # written beside, renamed in
    with pytest.raises(ValueError, match="not in the record"):
        write_progress_report(record, "nobody", out)
    assert out.read_bytes() == data and [p.name for p in tmp_path.iterdir()] == ["report.pdf"]


def test_a_rig_session_cut_short_is_reported(tmp_path):
    # written by hand: a session on the rig (no simulated values) that stopped in its first exercise block
    with Record(tmp_path / "rig.sqlite") as record:
        record.add_patient("R1", {"ward": "B <2>"})
        sid = record.start_session("R1", "rig-protocol", "name = 'rig'", simulated=False, config={})
        pid = record.start_phase(sid, 0, "passive range of motion", "prom_check")
        record.end_phase(pid, {"prom_min": [-1.0, -0.2], "prom_max": [1.0, 1.5], "stiffness": [5.0, 4.0]})
        pid = record.start_phase(sid, 1, "block 1", "exercise")
        record.add_repetition(pid, 0, 0, {"rms_error": [0.02, 0.01], "sparc": -2.0, "peak_force": 10.0})
        record.add_repetition(pid, 1, 0, {"rms_error": [float("nan"), 0.05], "sparc": None}, completed=False)
        record.interrupted(sid, "link lost")
        [row] = progress_table(record, "R1")
        assert row["status"] == "interrupted" and row["stiffness_simulated"] is None
        assert row["stiffness_rel_error"] is None and row["spasticity_gain_simulated"] is None
        assert row["sparc_median"] == -2.0 and row["first_residual"] is None
        assert row["rms_error_median_deg"] == pytest.approx(np.degrees(0.03))
        assert row["events_by_kind"] == {"interrupted": 1}
        np.testing.assert_allclose(row["prom_max_deg"], np.degrees([1.0, 1.5]))
        text = write_progress_report(record, "R1", tmp_path / "rig.html").read_text(encoding="utf-8")
        assert "the rehabilitation robot (rig)" in text and "B &lt;2&gt;" in text
        assert "(not finished)" in text and "<script" not in text
        # the PDF of a record with figures missing (no residual, no simulated values) has the page's own
        data = write_progress_report(record, "R1", tmp_path / "rig.pdf").read_bytes()
        assert _pdf_pages(data) == 3 + text.count("<img ")
