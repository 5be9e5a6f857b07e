"""``rig recover``: rebuilds what an interrupted recording lacks, only adds, and refuses what
is not an interrupted recording, in one line, without touching it."""

import json
import shutil

import pytest
from typer.testing import CliRunner

from rehab_ilc.cli import app
from rehab_ilc.io.config import load_config
from rehab_ilc.io.results import config_toml, open_results, write_outputs
from rehab_ilc.realtime.device import SimulatedDevice
from rehab_ilc.realtime.loop import RealtimeSession
from rehab_ilc.realtime.recording import RECOVERED_REASON, RecoveryError, recover

runner = CliRunner()
FAST = ["simulation.iterations=3", "realtime.rest=0.005", "realtime.run_up=0", "realtime.run_down=0"]


def _tree(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A whole recording of 3 trials, with the summary and results the command writes at the end."""
    out = tmp_path_factory.mktemp("rec") / "run"
    out.mkdir()
    cfg = load_config(preset="impedance", overrides=FAST)
    (out / "config.toml").write_text(config_toml(cfg))
    result = RealtimeSession(cfg, SimulatedDevice(cfg), realtime=False, home=False, out_dir=out).run()
    write_outputs(result, out, figures=False)
    return out, result


@pytest.fixture
def interrupted(finished, tmp_path):
    """The recording as a killed controller leaves it: no summary.json, no results.nc."""
    out = tmp_path / "run"
    shutil.copytree(finished[0], out)
    (out / "summary.json").unlink()
    (out / "results.nc").unlink()
    return out


def test_recover_rebuilds_and_marks_the_summary_interrupted(interrupted, finished):
    res = runner.invoke(app, ["rig", "recover", str(interrupted)])
    assert res.exit_code == 0, res.output
    assert res.output.startswith("recovered 3 trial(s)")
    s = json.loads((interrupted / "summary.json").read_text())
    assert s["interrupted"] is True and s["interrupted_reason"] == RECOVERED_REASON
    assert s["iterations"] == json.loads(json.dumps(finished[1].iterations))
    assert open_results(interrupted / "results.nc").sizes["k"] == 3
    # done: a second recover has nothing to add and changes nothing
    before = _tree(interrupted)
    res = runner.invoke(app, ["rig", "recover", str(interrupted)])
    assert res.exit_code == 0 and res.output.startswith("nothing to recover: ")
    assert _tree(interrupted) == before


def test_a_finished_recording_is_left_as_it_is(finished, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(finished[0], out)
    before = _tree(out)
    rec = recover(out)
    assert rec.written == [] and rec.message.startswith("nothing to recover: summary.json holds 3 completed trial(s)")
    assert _tree(out) == before
    assert "realtime" in json.loads((out / "summary.json").read_text())


def test_recover_never_reduces_a_file_that_holds_more_trials(interrupted, finished):
    shutil.copy(finished[0] / "results.nc", interrupted / "results.nc")
    results = (interrupted / "results.nc").read_bytes()
    (interrupted / "trials" / "trial_0003.npz").unlink()  # trials/ now holds 2, results.nc 3
    rec = recover(interrupted)
    assert rec.written == ["summary.json"] and "results.nc holds 3" in rec.message
    assert (interrupted / "results.nc").read_bytes() == results
    assert len(json.loads((interrupted / "summary.json").read_text())["iterations"]) == 2


def test_a_shorter_summary_is_rebuilt_keeping_its_realtime_block(interrupted, finished):
    s = json.loads(json.dumps(finished[1].summary()))
    s["iterations"] = s["iterations"][:1]
    s["realtime"] = {"cycles": 1234, "supervisor": "running", "note": "from the run itself"}
    (interrupted / "summary.json").write_text(json.dumps(s))
    rec = recover(interrupted)
    assert rec.written == ["summary.json", "results.nc"]
    new = json.loads((interrupted / "summary.json").read_text())
    assert len(new["iterations"]) == 3 and new["realtime"] == s["realtime"]
    assert new["interrupted"] is True and "held 1 of the 3 completed trials" in new["interrupted_reason"]


def test_an_unreadable_summary_is_set_aside_not_written_over(interrupted):
    (interrupted / "summary.json").write_text('{"iterations": [{"k": 1')  # cut by a crash
    recover(interrupted)
    assert (interrupted / "summary.json.unreadable").read_text() == '{"iterations": [{"k": 1'
    assert len(json.loads((interrupted / "summary.json").read_text())["iterations"]) == 3


def test_a_simulate_result_is_refused_without_changing_a_byte(tmp_path):
    out = tmp_path / "sim"
    res = runner.invoke(
        app,
        ["simulate", "--preset", "robust", "--set", "simulation.iterations=2", "--no-figures", "-q", "--out", str(out)],
    )
    assert res.exit_code == 0, res.output
    before = _tree(out)
    res = runner.invoke(app, ["rig", "recover", str(out)])
    assert res.exit_code == 2
    lines = [line for line in res.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: DIR: ")
    assert "no cycles.bin, events.jsonl, trials/" in lines[0]
    assert _tree(out) == before


@pytest.mark.parametrize(
    "config, why",
    [
        (b"[arm\nmasses = 1", "not valid TOML"),
        ('[controller]\nkind = "pd"  # réglage\n'.encode("latin-1"), "UTF-8"),
        (b"[simulation]\ndt = -1.0\n", "simulation.dt: "),
        (None, "config.toml"),
    ],
)
def test_a_recording_whose_config_does_not_load_is_refused_in_one_line(interrupted, config, why):
    if config is None:
        (interrupted / "config.toml").unlink()
    else:
        (interrupted / "config.toml").write_bytes(config)
    before = _tree(interrupted)
    res = runner.invoke(app, ["rig", "recover", str(interrupted)])
    assert res.exit_code == 2
    lines = [line for line in res.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: DIR: ") and why in lines[0], lines
    assert _tree(interrupted) == before


def test_recover_refuses_what_is_not_a_directory(tmp_path):
    with pytest.raises(RecoveryError, match="not a directory"):
        recover(tmp_path / "missing")
