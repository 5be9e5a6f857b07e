"""Gain tuning on a real Dask LocalCluster: the objective is what the population's sessions
give, best.toml is a config that runs, a tuning resumes and refuses another's directory."""

import json

import numpy as np
import pytest
import xarray as xr

from rehab_ilc.io.config import load_config
from rehab_ilc.simulation.batch import simulate_batch
from rehab_ilc.studies.spec import PopulationSpec, StudyError, member_configs, parse_tune, plan_members
from rehab_ilc.studies.tune import prepare_tune, tune

pytestmark = pytest.mark.slow

TUNE = {
    "base": {"preset": "robust", "set": {"simulation.iterations": 3}},
    "population": {
        "size": 5,
        "seed": 3,
        "vary": {"arm.masses": {"dist": "uniform", "low": [0.8, 0.8], "high": [1.2, 1.2]}},
    },
    "search": {
        "controller.kp": {"low": 4, "high": 40, "log": True},
        "controller.gamma": {"low": [5, 5, 0.2, 0.2, 0.5], "high": [40, 40, 1, 1, 1.5], "log": True},
        "controller.switching": {"choice": ["sat", "sign"]},
    },
    "objective": {"statistic": "p90"},
    "budget": {"trials": 5},
    "validate": {"size": 4, "seed": 42},
    "chunk": 3,
    "seed": 1,
}


@pytest.fixture(scope="module")
def client():
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False) as cluster, Client(cluster) as c:
        yield c


def _p90_worse_joint(metrics, k):
    per_member = metrics.rms_error.sel(k=k).max("joint").values
    return float(np.percentile(per_member, 90))


def test_tuning_objective_best_toml_validation_and_resume(tmp_path, client):
    prepared = prepare_tune(parse_tune(TUNE))
    out = tmp_path / "t"
    outcome = tune(prepared, out, client=client)
    summary = json.loads((out / "tune.json").read_text())
    assert outcome.trials_run == 5 and len(summary["trials"]) == 5
    # the first trial is the base's own gains, so the best is never worse than them
    assert summary["trials"][0]["base"] and summary["trials"][0]["params"]["controller.kp[0]"] == 8.0
    assert outcome.best_value <= outcome.base_value
    # the objective is the p90 over the population of each member's worse joint at the last trial:
    # recomputed here with simulate_batch from best.toml's gains
    best = load_config(out / "best.toml")
    assert best.controller.kp == outcome.best_gains["controller.kp"]
    assert best.simulation.keep_trials == load_config(preset="robust").simulation.keep_trials  # the user's own
    configs = [c.replace(**outcome.best_gains) for c in member_configs(prepared.base, prepared.plan)]
    assert _p90_worse_joint(simulate_batch(configs).metrics, 3) == pytest.approx(outcome.best_value, rel=1e-12)
    # the held-out validation is what its two studies hold
    v = summary["validation"]
    for name in ("tuned", "base"):
        ds = xr.open_zarr(out / "validation" / name / "results.zarr").load()
        assert ds.sizes["member"] == 4 and (ds.status.values == "ok").all()
        assert v[name] == pytest.approx(_p90_worse_joint(ds, 3), rel=1e-12)
    assert v["ratio"] == pytest.approx(v["base"] / v["tuned"])
    # held out: the members are [validate]'s own draw of the training distributions (its seed and
    # size), none of them a training member, and the same for the tuned and the base gains
    vary = TUNE["population"]["vary"]
    held_out = plan_members({}, PopulationSpec(size=4, seed=42, vary=vary)).values["arm.masses"]
    training = plan_members({}, PopulationSpec(size=5, seed=3, vary=vary)).values["arm.masses"]
    assert np.array_equal(np.asarray(prepared.plan.values["arm.masses"], float), np.asarray(training, float))
    for name in ("tuned", "base"):
        ds = xr.open_zarr(out / "validation" / name / "results.zarr")
        np.testing.assert_array_equal(np.asarray(ds["arm.masses"].values, float), np.asarray(held_out, float))
    assert not {tuple(m) for m in np.asarray(held_out, float)} & {tuple(m) for m in np.asarray(training, float)}
    # resumed: nothing more to run, the same best
    again = tune(prepared, out, client=client)
    assert again.trials_run == 0 and again.best_number == outcome.best_number
    other = prepare_tune(parse_tune({**TUNE, "budget": {"trials": 6}}))
    with pytest.raises(StudyError, match=r"holds another tuning \(its tune.toml differs at tune.budget.trials\)"):
        tune(other, out, client=client)


def test_gains_that_break_a_constraint_are_never_best(tmp_path, client):
    """Gains the stability check refuses for every member: no best, and the refusal says which
    constraint every gain set broke and what could change it, not only to widen the search."""
    data = {**TUNE, "search": {"controller.kd": {"low": 3000, "high": 4000}}, "budget": {"trials": 2}}
    with pytest.raises(StudyError) as err:
        tune(prepare_tune(parse_tune(data)), tmp_path / "t", client=client)
    msg = str(err.value)
    assert msg == (
        "tune: none of the 2 gain sets tried met every constraint; every one broke members_refused (at least 5 "
        "of 5 members under each; the stability check refuses these gains for the sampled loop: search gains "
        "it carries)"
    ), msg  # as docs/studies.md shows it
    trials = (
        json.loads((tmp_path / "t" / "tune.json").read_text())["trials"]
        if (tmp_path / "t" / "tune.json").exists()
        else None
    )
    assert trials is None  # nothing feasible: no best.toml, no summary claiming one
    assert not (tmp_path / "t" / "best.toml").exists()


def test_when_nothing_is_feasible_the_message_names_what_bound_every_gain_set():
    """The refusal's line from the trials' constraints (members refused, diverged, the force over
    its limit in N, members cut at the limit): one every gain set broke is named with its least
    violation and what could change it; none broken by all, each with how many broke it."""
    from types import SimpleNamespace

    import optuna

    from rehab_ilc.studies.tune import _nothing_feasible

    def study(*constraints):
        st = optuna.create_study()
        for c in constraints:
            st.add_trial(optuna.trial.create_trial(value=1.0, user_attrs={"constraints": list(c)}))
        return st

    prepared = SimpleNamespace(plan=SimpleNamespace(size=10), base={"safety": {"max_contact_force": 40.0}})
    capped = _nothing_feasible(study([0, 0, 3.5, 6], [0, 0, 9.0, 8], [0, 0, 1.25, 7]), prepared)
    assert capped.startswith("tune: none of the 3 gain sets tried met every constraint; every one broke ")
    assert "force_over_limit_N (the force at least 1.2 N over its limit; no gains tried keep the force" in capped
    assert "trials_cut_at_force_limit (at least 6 of 10 members under each; their trials are cut at " in capped
    assert "safety.max_contact_force = 40 N" in capped and "target impedance" in capped
    assert "members_refused" not in capped and "\n" not in capped
    mixed = _nothing_feasible(study([2, 0, -1, 0], [0, 1, -1, 0]), prepared)
    assert mixed.endswith("each broke one: members_refused by 1, members_diverged by 1: widen the search ranges")
    assert "no trial ran to its evaluation" in _nothing_feasible(study(), prepared)


def test_search_errors_name_the_key():
    with pytest.raises(StudyError, match=r'search."controller.kp": the range has 3 entries, the base value 2'):
        prepare_tune(parse_tune({**TUNE, "search": {"controller.kp": {"low": [1, 1, 1], "high": 5}}}))
    with pytest.raises(StudyError, match=r'search."controller.forgetting": the range has 2 entries, the base value 1$'):
        prepare_tune(parse_tune({**TUNE, "search": {"controller.forgetting": {"low": [0, 0], "high": 0.5}}}))
    with pytest.raises(StudyError, match=r"objective.trial: at most simulation.iterations = 3, got 9"):
        prepare_tune(parse_tune({**TUNE, "objective": {"trial": 9}}))
    with pytest.raises(StudyError, match=r'search."controller.kp": also varied by population.vary'):
        pop = {**TUNE["population"], "vary": {"controller.kp": {"dist": "uniform", "low": 5, "high": 6}}}
        prepare_tune(parse_tune({**TUNE, "population": pop}))


def test_a_population_member_out_of_range_is_refused_before_the_tuning_starts():
    """Every member of the training population is validated up front, as a study's are: one
    line naming the member and the field, before a worker runs anything."""
    pop = {**TUNE["population"], "vary": {"controller.forgetting": {"dist": "uniform", "low": 0.5, "high": 1.5}}}
    with pytest.raises(StudyError, match=r"^member \d+ \(controller.forgetting=1\.\d+\): controller.forgetting: "):
        prepare_tune(parse_tune({**TUNE, "population": pop, "search": {"controller.kp": {"low": 4, "high": 40}}}))


def test_a_trial_a_kill_interrupted_is_run_again_under_its_own_number(tmp_path, client):
    """A trial left running by a killed or interrupted tuning is evaluated on resuming, with the
    gains it was asked with, under its own number: the numbers stay within the budget."""
    import optuna

    from rehab_ilc.studies.tune import STORAGE, STUDY_NAME, _claim, _optuna_study

    prepared = prepare_tune(parse_tune({**TUNE, "budget": {"trials": 3}}))
    out = tmp_path / "t"
    _claim(out, prepared.resolved)
    study = _optuna_study(prepared, out)
    asked = study.ask({p.name: p.distribution for p in prepared.params})  # running when the process died
    outcome = tune(prepared, out, client=client)
    trials = optuna.load_study(study_name=STUDY_NAME, storage=f"sqlite:///{out / STORAGE}").trials
    assert [t.state for t in trials] == [optuna.trial.TrialState.COMPLETE] * 3 and outcome.trials_run == 3
    assert trials[0].params == asked.params and trials[0].value is not None
    assert max(t.number for t in trials) == 2 and outcome.best_number <= 2


def test_a_fixed_order_gives_the_same_tuning_twice_with_trials_in_parallel(tmp_path, client):
    """budget.order = "fixed" (the default): rounds of `parallel` trials told in trial order, so
    the same file gives the same trials, values and best, whichever trial finishes first."""
    data = {**TUNE, "budget": {"trials": 6, "parallel": 3}}
    runs = []
    for name in ("a", "b"):
        tune(prepare_tune(parse_tune(data)), tmp_path / name, client=client)
        summary = json.loads((tmp_path / name / "tune.json").read_text())
        runs.append(summary)
    assert runs[0]["order"] == "fixed"
    assert [(t["params"], t["value"]) for t in runs[0]["trials"]] == [
        (t["params"], t["value"]) for t in runs[1]["trials"]
    ]
    assert runs[0]["best"] == runs[1]["best"] and runs[0]["best"]["trial"] == runs[0]["best"]["number"] + 1
    with pytest.raises(StudyError, match="budget.order"):
        parse_tune({**TUNE, "budget": {"trials": 6, "order": "random"}})


def test_ctrl_c_ends_a_tuning_with_one_line_and_it_resumes_within_its_budget(tmp_path):
    """Ctrl-C (SIGINT to the process group, the workers too) mid-search: one line with the trials
    kept and the command that resumes, exit 130; the resumed tuning finishes its budget, the
    trials it found running evaluated under their own numbers, so no trial number passes the
    budget; the objective is printed in the report's unit."""
    import os
    import signal
    import subprocess
    import sys
    import time

    import tomli_w

    from rehab_ilc.studies.tune import trials_done

    data = {
        **TUNE,
        "base": {"preset": "robust", "set": {"simulation.iterations": 50}},
        "population": {**TUNE["population"], "size": 6},
        "budget": {"trials": 12, "parallel": 2},
    }
    path, out = tmp_path / "tune.toml", tmp_path / "t"
    path.write_text(tomli_w.dumps(data))
    cmd = [sys.executable, "-m", "rehab_ilc.cli", "tune", str(path), "--out", str(out), "--workers", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 600
        while trials_done(out) < 2 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert proc.poll() is None, proc.communicate()
        os.killpg(proc.pid, signal.SIGINT)
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    kept = trials_done(out)
    assert proc.returncode == 130 and 2 <= kept < 12
    assert stderr.strip().splitlines() == [
        f"interrupted (SIGINT): {kept} of 12 trials kept in {out}; the ones running are run again on resuming, "
        f"with: rehab-ilc tune {path} --out {out}"
    ], stderr
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr
    summary = json.loads((out / "tune.json").read_text())
    counted = [t for t in summary["trials"] if t["trial"] is not None]
    assert [t["trial"] for t in counted] == list(range(1, 13)) and {t["state"] for t in counted} == {"COMPLETE"}
    # at most the one trial the signal caught while it was being asked is failed, and not counted
    assert len(summary["trials"]) - len(counted) <= 1
    assert all(t["state"] == "FAIL" for t in summary["trials"] if t["trial"] is None)
    best = summary["best"]
    last = again.stdout.strip().splitlines()[-1]
    shown = f"{best['value'] * 180 / np.pi:.4g} deg"
    assert last.startswith(f"best: trial {best['trial']}, p90 rms_error at session trial 50 = {shown}"), last
    assert 1 <= best["trial"] <= 12


@pytest.mark.parametrize("damage", ["truncated", "overwritten"])
def test_a_damaged_optuna_storage_is_refused_in_one_line_before_any_work(tmp_path, damage):
    """A tuning's trials live in its SQLite storage: one that is truncated or overwritten is
    refused (no traceback, no cluster started, nothing removed) rather than resumed."""
    import os
    import subprocess
    import sys

    import tomli_w

    from rehab_ilc.studies.tune import STORAGE, _claim, _optuna_study

    spec = tmp_path / "tune.toml"
    spec.write_text(tomli_w.dumps(TUNE))
    prepared = prepare_tune(parse_tune(TUNE), tmp_path)
    out = tmp_path / "t"
    _claim(out, prepared.resolved)
    study = _optuna_study(prepared, out)
    for _ in range(3):  # a history, as a killed tuning leaves it
        trial = study.ask({p.name: p.distribution for p in prepared.params})
        study.tell(trial, 1.0)
    path = out / STORAGE
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2] if damage == "truncated" else os.urandom(len(data)))
    held, files = path.read_bytes(), sorted(p.name for p in out.iterdir())
    with pytest.raises(StudyError) as err:
        tune(prepared, out, scheduler="tcp://127.0.0.1:9")  # refused before it looks for a cluster
    assert str(err.value).startswith(f"--out: {path} is damaged (")
    assert "choose another --out" in str(err.value)
    proc = subprocess.run(
        [sys.executable, "-m", "rehab_ilc.cli", "tune", str(spec), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert proc.stderr.startswith(f"error: --out: {path} is damaged (")
    assert path.read_bytes() == held and sorted(p.name for p in out.iterdir()) == files
