"""The command line, end to end: files written, table printed, errors named, exit codes."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from rehab_ilc.cli import app
from rehab_ilc.io.outdir import MARKER, write_marker
from rehab_ilc.io.results import open_results

runner = CliRunner()


def test_simulate_paper_writes_everything(tmp_path):
    out = tmp_path / "paper"
    res = runner.invoke(app, ["simulate", "--preset", "paper", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "per-trial errors" in res.output and "4.2323" in res.output
    for name in (
        "config.toml",
        "results.nc",
        "summary.json",
        "fig5_angles.png",
        "fig6_position_convergence.png",
        "fig7_velocity_errors.png",
        "fig8_velocity_convergence.png",
    ):
        assert (out / name).is_file(), name
    s = json.loads((out / "summary.json").read_text())
    assert s["preset"] == "paper" and s["diverged"] is False and s["diverged_at"] is None
    assert [it["k"] for it in s["iterations"]] == [1, 2, 3, 4, 5]
    it = s["iterations"][0]
    assert set(it) >= {"k", "rms_error", "max_error", "rms_velocity_error", "energy"}
    assert len(it["rms_error"]) == 2 and np.degrees(it["max_error"][0]) == pytest.approx(4.23, abs=0.01)
    ds = open_results(out / "results.nc")
    assert dict(ds.sizes) == {"trial": 5, "k": 5, "time": 10001, "joint": 2, "param": 5}
    np.testing.assert_allclose(ds["max_error"].values[:, 0], [it["max_error"][0] for it in s["iterations"]])
    assert ds["q"].attrs["units"] == "rad"
    # the written config reproduces the run
    res2 = runner.invoke(
        app, ["simulate", str(out / "config.toml"), "--out", str(tmp_path / "again"), "--no-figures", "-q"]
    )
    assert res2.exit_code == 0, res2.output
    s2 = json.loads((tmp_path / "again" / "summary.json").read_text())
    assert s2["iterations"] == s["iterations"]


def test_set_overrides_and_config_file(tmp_path):
    cfg = tmp_path / "my_arm.toml"
    cfg.write_text(
        '[arm]\nmasses = [1.6, 1.2]\n[controller]\nkind = "pid_ilc"\n[simulation]\ndt = 1e-3\niterations = 3\n'
    )
    out = tmp_path / "o"
    res = runner.invoke(
        app, ["simulate", str(cfg), "--set", "controller.l_p=[10,10]", "--out", str(out), "--no-figures", "-q"]
    )
    assert res.exit_code == 0, res.output
    s = json.loads((out / "summary.json").read_text())
    assert s["config"]["arm"]["masses"] == [1.6, 1.2]
    assert s["config"]["controller"]["l_p"] == [10.0, 10.0]
    assert len(s["iterations"]) == 3


@pytest.mark.parametrize(
    "args, field",
    [
        (["--set", "arm.masses=[-1,1]"], "arm.masses.0"),
        (["--set", "controller.kp=[0,8]"], "controller.kp.0"),
        (["--set", "simulation.dt=0"], "simulation.dt"),
        (["--set", "simulation.bogus=1"], "simulation.bogus: unknown key"),
        (["--preset", "nope"], "unknown preset"),
        (["--preset", "paper", "--set", "simulation.dt=1e-3"], "cannot carry"),
    ],
)
def test_bad_configs_exit_nonzero_naming_the_field(tmp_path, args, field):
    res = runner.invoke(app, ["simulate", *args, "--out", str(tmp_path / "x")])
    assert res.exit_code == 2
    assert field in res.output
    assert not (tmp_path / "x").exists()


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_divergence_exits_3_and_keeps_results(tmp_path):
    out = tmp_path / "d"
    res = runner.invoke(
        app,
        [
            "simulate",
            "--preset",
            "paper",
            "--set",
            "simulation.dt=1e-3",
            "--set",
            "simulation.stability_check='warn'",
            "--out",
            str(out),
            "-q",
        ],
    )
    assert res.exit_code == 3
    assert "diverged in trial 1" in res.output
    s = json.loads((out / "summary.json").read_text())
    assert s["diverged"] is True and s["diverged_at"]["trial"] == 1
    assert (out / "results.nc").is_file()


def test_presets_listed():
    res = runner.invoke(app, ["presets"])
    assert res.exit_code == 0 and "paper" in res.output and "robust" in res.output


def test_compare_writes_table_and_figure(tmp_path):
    out = tmp_path / "cmp"
    res = runner.invoke(
        app,
        [
            "compare",
            "--preset",
            "impedance",
            "--controllers",
            "pd,combined",
            "--set",
            "simulation.iterations=3",
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    rows = json.loads((out / "compare.json").read_text())
    assert [r["controller"] for r in rows] == ["pd", "combined"]
    assert all(len(r["iterations"]) == 3 for r in rows)
    assert (out / "compare.png").is_file() and "| combined |" in (out / "compare.md").read_text()


def test_sensors_compares_encoders_with_imus(tmp_path):
    """The same session with encoders and with IMUs: both measured on the true state, the
    IMUs' own angle error beside, and ``simulate --set imu.enabled=true`` runs through the loop."""
    pytest.importorskip("imufusion")
    out = tmp_path / "sensors"
    over = ["--set", "simulation.iterations=2"]
    res = runner.invoke(app, ["sensors", "--preset", "robust", *over, "--out", str(out)])
    assert res.exit_code == 0, res.output
    enc, imu = json.loads((out / "sensors.json").read_text())
    assert (enc["sensors"], imu["sensors"]) == ("encoders", "IMUs")
    assert enc["trials_completed"] == imu["trials_completed"] == 2 and enc["stops"] == imu["stops"] == 0
    assert max(imu["rms_angle_error_deg_last"]) > 10 * max(enc["rms_angle_error_deg_last"])
    assert (out / "sensors.png").is_file() and "| IMUs |" in (out / "sensors.md").read_text()
    noise = [f"noise.{k}=0" for k in ("position_quantum", "velocity_std")]  # robust's encoders
    over += ["--set", "imu.enabled=true", *[a for k in noise for a in ("--set", k)]]
    res = runner.invoke(app, ["simulate", "--preset", "robust", *over, "--out", str(tmp_path / "sim"), "-q"])
    assert res.exit_code == 0, res.output
    s = json.loads((tmp_path / "sim" / "summary.json").read_text())
    rms = [it["rms_error"][0] for it in s["iterations"]]
    # the same session as the comparison's IMU run, sample for sample
    assert rms == pytest.approx(np.radians([imu["rms_error_deg_first"][0], imu["rms_error_deg_last"][0]]), rel=1e-4)


def test_compare_refuses_unknown_controllers(tmp_path):
    res = runner.invoke(
        app, ["compare", "--preset", "impedance", "--controllers", "pd,mpc", "--out", str(tmp_path / "x")]
    )
    assert res.exit_code == 2 and "mpc" in res.output


def test_impedance_preset_writes_figure_11_and_force_metrics(tmp_path):
    out = tmp_path / "imp"
    res = runner.invoke(
        app, ["simulate", "--preset", "impedance-pam", "--set", "simulation.iterations=2", "--out", str(out), "-q"]
    )
    assert res.exit_code == 0, res.output
    for name in ("fig11_contact_force.png", "impedance_residual.png", "pressures.png"):
        assert (out / name).is_file()
    s = json.loads((out / "summary.json").read_text())
    it = s["iterations"][0]
    for key in ("rms_contact_force", "max_contact_force", "rms_impedance_residual", "max_pressure"):
        assert key in it
    assert len(it["rms_contact_force"]) == 2 and len(it["rms_impedance_residual"]) == 2
    ds = open_results(out / "results.nc")
    assert {"force", "force_meas", "pressure", "pressure_cmd", "q_h"} <= set(ds.data_vars)
    assert ds["pressure"].dims == ("trial", "time", "muscle")
    assert float(ds["pressure"][0, 0, 0]) > 1.0  # valves start settled, not at 0


# ---- outputs: complete or as they were ---------------------------------------------------------
FAST = ["--preset", "robust", "--set", "simulation.iterations=2"]
DIVERGES = ["--preset", "paper", "--set", "simulation.dt=1e-3", "--set", "simulation.stability_check='warn'"]


def _tree(root):
    """``{relative path: bytes}`` of every file under ``root``."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _error_lines(res):
    return [line for line in res.output.splitlines() if line.strip()]


def _good_run(out):
    res = runner.invoke(app, ["simulate", *FAST, "--out", str(out), "-q"])
    assert res.exit_code == 0, res.output
    assert any(p.suffix == ".png" for p in out.iterdir())
    return _tree(out)


@pytest.mark.parametrize(
    "command",
    [
        ["simulate", *FAST, "--no-figures", "-q"],
        ["compare", "--preset", "impedance", "--controllers", "pd", "--set", "simulation.iterations=2"],
        ["ablation", "--iterations", "1"],
    ],
)
def test_a_non_empty_out_is_refused_before_any_work(tmp_path, command):
    out = tmp_path / "o"
    out.mkdir()
    (out / "precious.txt").write_text("mine")
    res = runner.invoke(app, [*command, "--out", str(out)])
    assert res.exit_code == 2, res.output
    lines = _error_lines(res)
    assert len(lines) == 1 and lines[0].startswith("error: --out: ") and "--overwrite" in lines[0]
    assert _tree(out) == {"precious.txt": b"mine"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o"]


def test_overwrite_replaces_the_old_result_whole(tmp_path):
    out = tmp_path / "run"
    before = _good_run(out)
    res = runner.invoke(
        app, ["simulate", *FAST, "--set", "noise.seed=3", "--no-figures", "-q", "--overwrite", "--out", str(out)]
    )
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "config.toml", "results.nc", "summary.json"]  # no figures
    assert _tree(out)["summary.json"] != before["summary.json"]
    assert json.loads((out / "summary.json").read_text())["config"]["noise"]["seed"] == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # no temporary left


def test_compare_overwrite_replaces_the_old_result_whole(tmp_path):
    out = tmp_path / "cmp"
    out.mkdir()
    write_marker(out)  # an earlier result of rehab-ilc's
    (out / "stale.png").write_bytes(b"old")
    res = runner.invoke(
        app,
        [
            "compare",
            "--preset",
            "impedance",
            "--controllers",
            "pd",
            "--set",
            "simulation.iterations=2",
            "--overwrite",
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "compare.json", "compare.md", "compare.png"]


@pytest.mark.parametrize("link", [False, True], ids=["directory", "link"])
@pytest.mark.parametrize(
    "command",
    [
        ["simulate", *FAST, "--no-figures", "-q"],
        ["compare", "--preset", "impedance", "--controllers", "pd", "--set", "simulation.iterations=2"],
        ["ablation", "--iterations", "1"],
    ],
)
def test_overwrite_refuses_what_rehab_ilc_did_not_write_before_any_work(tmp_path, command, link):
    """``--out DIR --overwrite`` where DIR (or the link DIR's target) is somebody else's: one line,
    exit 2, the directory and the link as they were (the suite runs as root in CI)."""
    theirs = tmp_path / "disk"
    theirs.mkdir()
    (theirs / "precious.txt").write_text("mine")
    out = theirs
    if link:
        out = tmp_path / "runs"
        out.symlink_to(theirs)
    res = runner.invoke(app, [*command, "--overwrite", "--out", str(out)])
    assert res.exit_code == 2, res.output
    lines = _error_lines(res)
    assert len(lines) == 1 and lines[0].startswith("error: --out: ")
    assert ("symbolic link" if link else "only a directory rehab-ilc wrote") in lines[0]
    assert _tree(theirs) == {"precious.txt": b"mine"}
    assert sorted(p.name for p in tmp_path.iterdir()) == (["disk", "runs"] if link else ["disk"])


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_a_diverged_run_is_refused_over_a_good_result_and_replaces_it_whole_with_overwrite(tmp_path):
    out = tmp_path / "run"
    before = _good_run(out)
    res = runner.invoke(app, ["simulate", *DIVERGES, "--no-figures", "-q", "--out", str(out)])
    assert res.exit_code == 2 and "--overwrite" in res.output
    assert _tree(out) == before
    res = runner.invoke(app, ["simulate", *DIVERGES, "--no-figures", "-q", "--overwrite", "--out", str(out)])
    assert res.exit_code == 3, res.output
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "config.toml", "results.nc", "summary.json"]
    s = json.loads((out / "summary.json").read_text())
    assert s["diverged"] is True and s["preset"] == "paper"
    assert open_results(out / "results.nc").attrs["diverged"] == 1


@pytest.mark.parametrize("where", ["proc", "under_a_file"])
def test_an_unusable_out_fails_at_once(tmp_path, where):
    import time

    (tmp_path / "f").write_text("f")
    out = "/proc/rehab_ilc_out" if where == "proc" else str(tmp_path / "f" / "run")
    t0 = time.perf_counter()
    # a session of minutes, refused before its first trial
    res = runner.invoke(app, ["simulate", "--preset", "paper", "--set", "simulation.iterations=5000", "--out", out])
    elapsed = time.perf_counter() - t0
    assert res.exit_code == 2, res.output
    lines = _error_lines(res)
    assert len(lines) == 1 and lines[0].startswith("error: --out: ") and out in lines[0]
    assert elapsed < 1.0


_KILL_MID_WRITE = """
import sys, time
from pathlib import Path

import rehab_ilc.io.results as results

marker = Path(sys.argv[1])


def slow_netcdf(result, path):
    # results.nc half written, then the process hangs in the middle of it until it is killed
    with open(path, "wb") as f:
        f.write(b"CDF\\x02 half a file")
    marker.write_text(str(path))
    time.sleep(120)


results.write_netcdf = slow_netcdf
from rehab_ilc.cli import app

app(sys.argv[2:])
"""


def test_sigkill_while_writing_leaves_the_old_result_intact(tmp_path):
    import subprocess
    import sys
    import time
    from pathlib import Path

    out = tmp_path / "run"
    before = _good_run(out)
    marker = tmp_path / "writing"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-c",
            _KILL_MID_WRITE,
            str(marker),
            "simulate",
            *FAST,
            "--set",
            "noise.seed=3",
            "-q",
            "--overwrite",
            "--out",
            str(out),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 120
        while not marker.is_file():
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < deadline, "the writer never started"
            time.sleep(0.05)
        partial = Path(marker.read_text())
        # the new summary.json is written by now, next to the half results.nc: both in the temporary
        assert partial.parent != out and partial.parent.parent == tmp_path
        assert (partial.parent / "summary.json").is_file()
        proc.kill()  # SIGKILL: no cleanup runs
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
    assert _tree(out) == before
    assert json.loads((out / "summary.json").read_text())["config"]["noise"]["seed"] != 3  # the old run's
    assert open_results(out / "results.nc").sizes["k"] == 2


# ---- bad input: one line naming the field, before any work --------------------------------------
@pytest.mark.parametrize(
    "args",
    [
        ["--set", "simulation.dt=1e-9", "--set", "trajectory.duration=1e6"],
        ["--preset", "robust", "--set", "simulation.max_memory=1000000"],
    ],
)
def test_a_session_beyond_the_memory_budget_is_refused_at_once(tmp_path, args):
    import time

    t0 = time.perf_counter()
    res = runner.invoke(app, ["simulate", *args, "--out", str(tmp_path / "x"), "-q"])
    assert res.exit_code == 2, res.output
    lines = _error_lines(res)
    assert len(lines) == 1 and lines[0].startswith("error: simulation.max_memory: "), lines
    for what in ("estimate of", "budget", "simulation.dt", "trajectory.duration", "simulation.keep_trials"):
        assert what in lines[0], what
    assert time.perf_counter() - t0 < 5.0
    assert not (tmp_path / "x").exists()


def test_compare_checks_the_memory_budget_before_the_first_controller(tmp_path, monkeypatch):
    import rehab_ilc.simulation.session as session

    ran = []
    monkeypatch.setattr(session, "simulate", lambda cfg, *a, **k: ran.append(cfg) or pytest.fail("ran"))
    res = runner.invoke(
        app,
        [
            "compare",
            "--preset",
            "impedance",
            "--controllers",
            "pd,combined",
            "--set",
            "simulation.max_memory=1000",
            "--out",
            str(tmp_path / "x"),
        ],
    )
    assert res.exit_code == 2 and "error: simulation.max_memory: a session must fit in the memory budget" in res.output
    assert not ran


def test_a_non_utf8_config_is_one_line_naming_the_file(tmp_path):
    f = tmp_path / "latin1.toml"
    f.write_bytes('[controller]\nkind = "pd"  # réglage\n'.encode("latin-1"))
    res = runner.invoke(app, ["simulate", str(f), "--out", str(tmp_path / "x")])
    assert res.exit_code == 2
    lines = _error_lines(res)
    assert len(lines) == 1 and lines[0].startswith("error: CONFIG: ") and str(f) in lines[0] and "UTF-8" in lines[0]


def test_set_none_keeps_no_trial_and_unset_turns_a_feature_off(tmp_path):
    out = tmp_path / "o"
    res = runner.invoke(
        app,
        [
            "simulate",
            *FAST,
            "--set",
            "simulation.keep_trials=none",
            "--unset",
            "controller.q_filter_cutoff",
            "--no-figures",
            "-q",
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    s = json.loads((out / "summary.json").read_text())
    assert s["config"]["simulation"]["keep_trials"] == "none" and s["config"]["controller"]["q_filter_cutoff"] is None
    assert open_results(out / "results.nc").sizes["trial"] == 0 and len(s["iterations"]) == 2


def test_set_none_on_an_optional_number_says_to_unset_it(tmp_path):
    res = runner.invoke(
        app,
        ["simulate", "--preset", "robust", "--set", "controller.q_filter_cutoff=none", "--out", str(tmp_path / "x")],
    )
    assert res.exit_code == 2
    lines = _error_lines(res)
    assert len(lines) == 1 and lines[0].startswith("error: controller.q_filter_cutoff: ")
    assert "--unset controller.q_filter_cutoff" in lines[0]


def test_compare_takes_unset(tmp_path):
    out = tmp_path / "cmp"
    res = runner.invoke(
        app,
        [
            "compare",
            "--preset",
            "robust",
            "--controllers",
            "ailc",
            "--set",
            "simulation.iterations=2",
            "--unset",
            "controller.q_filter_cutoff",
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    rows = json.loads((out / "compare.json").read_text())
    assert [r["controller"] for r in rows] == ["ailc"] and len(rows[0]["iterations"]) == 2


@pytest.mark.parametrize("command", [["rig", "serve", "--duration", "1"], ["rig", "run", "--out", "unused"]])
def test_rig_commands_take_unset(command):
    res = runner.invoke(app, [*command, "--preset", "impedance", "--unset", "simulation.bogus"])
    assert res.exit_code == 2
    assert "--unset: must name a key of simulation" in res.output


def test_the_help_names_the_allowed_values_from_what_validates_them():
    """``--preset`` lists the presets on disk, ``--controllers`` the law registry, the config
    argument the configuration's sections: the same sources the validation uses."""
    from typer.testing import CliRunner

    from rehab_ilc.cli import app
    from rehab_ilc.control.registry import LAWS
    from rehab_ilc.io.config import available_presets
    from rehab_ilc.io.config_reference import sections

    runner = CliRunner()
    for command in (["simulate"], ["compare"], ["rig", "serve"], ["rig", "run"]):
        text = " ".join(runner.invoke(app, [*command, "--help"], terminal_width=400).output.split())
        for preset in available_presets():
            assert preset in text, (command, preset)
    compare = " ".join(runner.invoke(app, ["compare", "--help"], terminal_width=400).output.split())
    assert all(law in compare for law in LAWS)
    simulate = " ".join(runner.invoke(app, ["simulate", "--help"], terminal_width=400).output.split())
    assert all(name in simulate for name, _ in sections())


# ---- hostile input: one line naming the key, exit 2, before any work ----------------------------
_DEEP = "[" * 5000 + "]" * 5000
_DIGITS = "9" * 4400


def _refused(args, *expect):
    res = runner.invoke(app, args)
    assert res.exit_code == 2 and isinstance(res.exception, SystemExit), (res.exit_code, res.exception, res.output)
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.output[-2000:]
    assert all(e in lines[0] for e in expect), lines[0]
    return lines[0]


def test_nesting_and_digits_python_cannot_read_are_one_line(tmp_path):
    cfg = tmp_path / "deep.toml"
    cfg.write_text(f"[controller]\nkp = {_DEEP}\n")
    out = str(tmp_path / "out")
    _refused(["simulate", str(cfg), "--out", out], str(cfg), "controller.kp", "at most 32 levels")
    _refused(["simulate", "--set", f"controller.kp={_DEEP}", "--out", out], "--set: controller.kp")
    _refused(["compare", "--set", f"controller.kp={_DEEP}", "--out", out], "--set: controller.kp")
    _refused(["rig", "serve", "--set", f"simulation.iterations={_DIGITS}"], "at most 4300 digits")
    study = tmp_path / "study.toml"
    study.write_text(f"[population]\nsize = {_DIGITS}\n")
    _refused(["study", str(study), "--out", out], "population.size", "at most 4300 digits")
    tune = tmp_path / "tune.toml"
    tune.write_text(f'[search]\n"controller.kp" = {{low = {_DEEP}, high = 1}}\n')
    _refused(["tune", str(tune), "--out", out], 'search."controller.kp"', "at most 32 levels")
    protocol = tmp_path / "protocol.toml"
    protocol.write_text(f'name = "p"\n[[phases]]\nkind = "prom_check"\n[limits]\nmax_velocity = {_DIGITS}\n')
    db = tmp_path / "record.sqlite"
    _refused(["therapy", "run", str(protocol), "--patient", "P1", "--db", str(db)], "limits.max_velocity")
    assert not (tmp_path / "out").exists() and not db.exists()


def test_a_boundary_layer_too_thin_to_compute_is_refused_naming_its_range(tmp_path):
    _refused(
        ["simulate", "--preset", "robust", "--set", "controller.eps=5e-324", "--out", str(tmp_path / "o")],
        "controller.eps",
        "greater than or equal to 0.000001",
    )


@pytest.mark.parametrize("command", ["study", "tune"])
def test_a_study_or_tuning_out_that_is_a_file_is_refused_before_any_work(tmp_path, command):
    spec = tmp_path / "spec.toml"
    spec.write_text(
        "[population]\nsize = 1\n" + ('[search]\n"controller.kp" = {low = 1, high = 2}\n' * (command == "tune"))
    )
    a_file = tmp_path / "results"
    a_file.write_text("mine\n")
    _refused([command, str(spec), "--out", str(a_file)], f"--out: {a_file} is a file, not a directory")
    _refused([command, str(spec), "--out", str(a_file / "sub")], f"cannot create {a_file / 'sub'}", "is a file")
    assert a_file.read_text() == "mine\n"


def test_a_controller_named_twice_is_refused_before_any_session(tmp_path):
    _refused(["compare", "--controllers", "pd," * 10000, "--out", str(tmp_path / "c")], "pd 10000 times")
    assert not (tmp_path / "c").exists()


# ---- what a new user meets ----------------------------------------------------------------------
def test_version_is_the_installed_packages():
    from importlib.metadata import version

    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0 and res.output == f"rehab-ilc {version('rehab_ilc')}\n"


def test_the_impedance_table_shows_what_the_law_is_judged_by(tmp_path):
    out = tmp_path / "imp"
    res = runner.invoke(
        app, ["simulate", "--preset", "impedance", "--set", "simulation.iterations=2", "--out", str(out)]
    )
    assert res.exit_code == 0, res.output
    assert "impedance residual (N m) and contact force (N)" in res.output and "resid 1" in res.output
    it = json.loads((out / "summary.json").read_text())["iterations"][-1]
    row = next(line for line in res.output.splitlines() if line.strip("│ ").startswith("2 "))
    for value in (*it["rms_impedance_residual"], it["max_contact_force_norm"]):
        assert f"{value:.3f}"[:-2] in row  # the residuals to 3 decimals, the force to 1
    paper = runner.invoke(app, ["simulate", *FAST, "--no-figures", "--out", str(tmp_path / "r")])
    assert "resid 1" not in paper.output and "W_k" in paper.output  # no patient: no residual


def test_piped_output_never_splits_a_path(tmp_path):
    out = tmp_path / ("a-directory-with-a-long-name-" * 5) / "run"
    out.parent.mkdir()
    res = runner.invoke(app, ["simulate", *FAST, "--no-figures", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert f"wrote {out}/config.toml, results.nc, summary.json" in res.output.splitlines()


def test_a_first_run_says_it_is_compiling_and_a_warm_one_does_not(tmp_path, monkeypatch):
    import rehab_ilc.numerics.jit as jit
    from rehab_ilc.cli import COMPILE_NOTICE

    res = runner.invoke(app, ["simulate", *FAST, "--no-figures", "--out", str(tmp_path / "warm")])
    assert res.exit_code == 0 and "compiling" not in res.output  # this run's kernels are cached
    monkeypatch.setattr(jit, "is_cached", lambda dispatcher: False)
    res = runner.invoke(app, ["simulate", *FAST, "--no-figures", "--out", str(tmp_path / "cold")])
    assert res.exit_code == 0 and COMPILE_NOTICE in res.output
    quiet = runner.invoke(app, ["simulate", *FAST, "--no-figures", "-q", "--out", str(tmp_path / "q")])
    assert quiet.exit_code == 0 and quiet.output == ""


def test_ctrl_c_ends_simulate_after_the_running_trial_keeping_the_completed_ones(tmp_path):
    """Piped, the session prints a line every tenth of its trials; Ctrl-C then ends it after the
    trial that is running: the completed trials are written (summary.json says interrupted), one
    line says so, exit 130."""
    import signal
    import subprocess
    import sys

    out = tmp_path / "run"
    sets = ["simulation.iterations=20000", "simulation.keep_trials=none"]
    cmd = [sys.executable, "-m", "rehab_ilc.cli", "simulate", "--preset", "robust", "--no-figures", "--out", str(out)]
    proc = subprocess.Popen(
        cmd + sum((["--set", s] for s in sets), []), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        from rehab_ilc.cli import COMPILE_NOTICE

        first = proc.stderr.readline()
        if first.strip() == COMPILE_NOTICE:  # this test run's cache may not hold these kernels yet
            first = proc.stderr.readline()
        assert first.startswith("trial 1/20000: RMS e1 "), first
        second = proc.stderr.readline()
        assert second.startswith("trial 2000/20000: "), second
        proc.send_signal(signal.SIGINT)
        _, rest = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, rest
    s = json.loads((out / "summary.json").read_text())
    n = len(s["iterations"])
    assert 2000 <= n < 20000 and [it["k"] for it in s["iterations"]] == list(range(1, n + 1))
    assert s["interrupted"] is True and s["interrupted_reason"] == f"SIGINT: stopped after trial {n} of 20000"
    lines = [line for line in rest.splitlines() if not line.startswith(("trial ", "compiling"))]
    assert lines == [
        f"interrupted (SIGINT) after trial {n} of 20000: the completed trials are written to {out} "
        "(summary.json: interrupted); a session does not resume, rerun it whole"
    ]


def test_a_stop_asked_of_simulate_ends_the_session_between_trials():
    from rehab_ilc.io.config import load_config
    from rehab_ilc.simulation.session import simulate

    cfg = load_config(preset="robust", overrides=["simulation.iterations=20"])
    seen = []
    result = simulate(cfg, lambda k, m: seen.append(k), stop=lambda: len(seen) >= 7)
    whole = simulate(cfg)
    assert [it["k"] for it in result.iterations] == list(range(1, 8))
    assert result.iterations == whole.iterations[:7]  # the same trials, cut: nothing else changed


def test_the_bench_extras_missing_is_one_line_naming_the_checkout_install(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "control", None)  # import control -> ImportError
    res = runner.invoke(app, ["bench"])
    assert res.exit_code == 2
    assert 'in the repository\'s checkout, pip install ".[bench]"' in res.output
    assert "rehab_ilc[bench]" not in res.output
