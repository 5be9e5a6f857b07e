"""The command line, end to end: files written, table printed, errors named, exit codes."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from rehab_ilc.cli import app
from rehab_ilc.io.results import open_results

runner = CliRunner()


def test_simulate_paper_writes_everything(tmp_path):
    out = tmp_path / "paper"
    res = runner.invoke(app, ["simulate", "--preset", "paper", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "per-trial errors" in res.output and "4.2323" in res.output
    for name in ("config.toml", "results.nc", "summary.json", "fig5_angles.png", "fig6_position_convergence.png",
                 "fig7_velocity_errors.png", "fig8_velocity_convergence.png"):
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
    res2 = runner.invoke(app, ["simulate", str(out / "config.toml"), "--out", str(tmp_path / "again"), "--no-figures", "-q"])
    assert res2.exit_code == 0, res2.output
    s2 = json.loads((tmp_path / "again" / "summary.json").read_text())
    assert s2["iterations"] == s["iterations"]


def test_set_overrides_and_config_file(tmp_path):
    cfg = tmp_path / "my_arm.toml"
    cfg.write_text('[arm]\nmasses = [1.6, 1.2]\n[controller]\nkind = "pid_ilc"\n[simulation]\ndt = 1e-3\niterations = 3\n')
    out = tmp_path / "o"
    res = runner.invoke(app, ["simulate", str(cfg), "--set", "controller.l_p=[10,10]", "--out", str(out), "--no-figures", "-q"])
    assert res.exit_code == 0, res.output
    s = json.loads((out / "summary.json").read_text())
    assert s["config"]["arm"]["masses"] == [1.6, 1.2]
    assert s["config"]["controller"]["l_p"] == [10.0, 10.0]
    assert len(s["iterations"]) == 3


@pytest.mark.parametrize("args, field", [
    (["--set", "arm.masses=[-1,1]"], "arm.masses.0"),
    (["--set", "controller.kp=[0,8]"], "controller.kp.0"),
    (["--set", "simulation.dt=0"], "simulation.dt"),
    (["--set", "simulation.bogus=1"], "simulation.bogus: unknown key"),
    (["--preset", "nope"], "unknown preset"),
    (["--preset", "paper", "--set", "simulation.dt=1e-3"], "cannot carry"),
])
def test_bad_configs_exit_nonzero_naming_the_field(tmp_path, args, field):
    res = runner.invoke(app, ["simulate", *args, "--out", str(tmp_path / "x")])
    assert res.exit_code == 2
    assert field in res.output
    assert not (tmp_path / "x").exists()


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_divergence_exits_3_and_keeps_results(tmp_path):
    out = tmp_path / "d"
    res = runner.invoke(app, ["simulate", "--preset", "paper", "--set", "simulation.dt=1e-3", "--set",
                              "simulation.stability_check='warn'", "--out", str(out), "-q"])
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
    res = runner.invoke(app, ["compare", "--preset", "impedance", "--controllers", "pd,combined",
                              "--set", "simulation.iterations=3", "--out", str(out)])
    assert res.exit_code == 0, res.output
    rows = json.loads((out / "compare.json").read_text())
    assert [r["controller"] for r in rows] == ["pd", "combined"]
    assert all(len(r["iterations"]) == 3 for r in rows)
    assert (out / "compare.png").is_file() and "| combined |" in (out / "compare.md").read_text()


def test_compare_refuses_unknown_controllers(tmp_path):
    res = runner.invoke(app, ["compare", "--preset", "impedance", "--controllers", "pd,mpc", "--out", str(tmp_path / "x")])
    assert res.exit_code == 2 and "mpc" in res.output


def test_impedance_preset_writes_figure_11_and_force_metrics(tmp_path):
    out = tmp_path / "imp"
    res = runner.invoke(app, ["simulate", "--preset", "impedance-pam", "--set", "simulation.iterations=2", "--out", str(out), "-q"])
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
