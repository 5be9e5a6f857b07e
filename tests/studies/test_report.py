"""The HTML report of a study and of a gain tuning: self-contained, and its numbers are the
store's (failure counts, convergence bands, Spearman correlations, the validation's ratio)."""

import base64
import json
import re

import numpy as np
import pytest
import xarray as xr
from scipy.stats import spearmanr

from rehab_ilc.studies.chunk import run_chunk
from rehab_ilc.studies.report import (
    convergence_bands,
    failure_table,
    open_results,
    optimisation_history,
    primary_metric,
    render_report,
    sensitivity,
    study_summary,
    validation_table,
    varied_parameters,
    write_report,
)
from rehab_ilc.studies.run import _attrs, prepare_study
from rehab_ilc.studies.spec import parse_study
from rehab_ilc.studies.store import RunStore

DEG = 180 / np.pi
MASSES = {"arm.masses": {"dist": "uniform", "low": [0.8, 0.8], "high": [1.2, 1.2]}}


def _run(study: dict, out, chunks: int | None = None) -> None:
    """A study run in this process, chunk by chunk (the first ``chunks`` of them), into a real
    run store (no Dask)."""
    spec = parse_study(study)
    prep = prepare_study(spec)
    store = RunStore.open(out, prep.resolved, prep.plan.size, spec.chunk)
    for c in range(store.n_chunks if chunks is None else chunks):
        m = store.chunk_members(c)
        res = run_chunk(prep.base, prep.chunk_overrides(m), c, m.start)
        if not store.exists():
            store.create(prep.plan, res, _attrs(prep))
        store.write(res)


@pytest.fixture(scope="module")
def study_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("study") / "run"
    _run(
        {
            "base": {"preset": "robust", "set": {"simulation.iterations": 3}},
            "population": {"size": 6, "seed": 1, "vary": MASSES},
            # kd = 400 is beyond what a 1 ms loop carries: every member of grid point 1 is refused
            "grid": {"controller.kd": [[8.0, 8.0], [400.0, 400.0]]},
            "chunk": 4,
        },
        out,
    )
    return out


def _p90_worse_joint(ds, k):
    v = ds["rms_error"].sel(k=k).values.max(axis=1)
    return float(np.percentile(v[np.isfinite(v)], 90))


@pytest.fixture(scope="module")
def tuning_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("tuning")
    for name, kp in (("tuned", [20.0, 20.0]), ("base", [8.0, 8.0])):
        _run(
            {
                "base": {"preset": "robust", "set": {"simulation.iterations": 3, "controller.kp": kp}},
                "population": {"size": 4, "seed": 99, "vary": MASSES},
                "chunk": 4,
            },
            out / "validation" / name,
        )
    tuned = _p90_worse_joint(open_results(out / "validation" / "tuned"), 3)
    base = _p90_worse_joint(open_results(out / "validation" / "base"), 3)
    rng = np.random.default_rng(3)
    trials = []
    for n in range(10):
        kp0, kp1 = (float(x) for x in rng.uniform(2.0, 40.0, 2))
        value = 1.0 / kp0 + 0.01 / kp1
        trials.append(
            {
                "number": n,
                "state": "FAIL" if n == 4 else "COMPLETE",
                "value": None if n == 4 else value,
                "feasible": n != 7,
                "params": {"controller.kp[0]": kp0, "controller.kp[1]": kp1},
                "constraints": [-1.0 if n != 7 else 1.0],
            }
        )
    best = min((t for t in trials if t["value"] is not None and t["feasible"]), key=lambda t: t["value"])
    tune = {
        "objective": {"metric": "rms_error", "trial": 3, "statistic": "p90", "joints": "max"},
        "best": {
            "number": best["number"],
            "value": best["value"],
            "params": {"controller.kp[0]": 20.0, "controller.kp[1]": 20.0},
            "gains": {"controller.kp": [20.0, 20.0]},
        },
        "base_value": 0.2,
        "validation": {
            "size": 4,
            "seed": 99,
            "tuned": tuned,
            "base": base,
            "ratio": base / tuned,
            "tuned_dir": "validation/tuned",
            "base_dir": "validation/base",
            "force_limit": 40.0,
            "tuned_max_force": None,
            "base_max_force": None,
            "tuned_counts": {"ok": 4, "diverged": 0, "force_stop": 0, "refused": 0},
            "base_counts": {"ok": 4, "diverged": 0, "force_stop": 0, "refused": 0},
        },
        "trials": trials,
        "sampler": "tpe",
        "units": "rad",
    }
    (out / "tune.json").write_text(json.dumps(tune))
    import optuna
    from optuna.distributions import FloatDistribution

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    storage = optuna.create_study(study_name="rehab_ilc", storage=f"sqlite:///{out / 'optuna.sqlite3'}")
    dists = {name: FloatDistribution(2.0, 40.0) for name in ("controller.kp[0]", "controller.kp[1]")}
    for t in trials:
        if t["value"] is not None:
            storage.add_trial(optuna.trial.create_trial(params=t["params"], distributions=dists, value=t["value"]))
    return out, tune


def _self_contained(text: str) -> None:
    assert not re.search(r"""(?:src|href)\s*=\s*["']?\s*(?:https?:)?//""", text, re.I)
    assert "<script" not in text.lower() and "<link" not in text.lower() and "@import" not in text
    images = re.findall(r'<img src="data:image/png;base64,([A-Za-z0-9+/=]+)"', text)
    assert images and all(base64.b64decode(b)[:8] == b"\x89PNG\r\n\x1a\n" for b in images)


def test_the_study_report_is_one_self_contained_file(study_dir):
    path = write_report(study_dir)
    assert path == study_dir / "report.html" and path.is_file()
    text = path.read_text(encoding="utf-8")
    _self_contained(text)
    assert text.count("<img ") == 3  # bands, failures, sensitivity
    for heading in ("The study", "Status", "Convergence", "Failure rates by grid point", "Sensitivity", "Chunks"):
        assert f">{heading}" in text
    assert "RMS position error (deg)" in text and "controller.kd = [400, 400]" in text
    assert "robust" in text and "arm.masses[0]" in text
    # the set-up says how many trials each member ran: the store's own count
    trials = xr.open_zarr(study_dir / "results.zarr").sizes["k"]
    assert f"<tr><td>trials per member</td><td>{trials}</td></tr>" in text


def test_the_failure_chart_labels_every_grid_point_by_its_values():
    """A long label is wrapped over lines, not swapped for a point number beside labels by value."""
    from rehab_ilc.studies.report import STATUS_ORDER, _failure_figure

    labels = ["controller.kd = [8, 8]", "controller.kd = [400, 400], controller.forgetting = 0.002"]
    rows = [
        {"grid_point": g, "label": lab, "members": 6, **dict.fromkeys(STATUS_ORDER, 0), "ok": 6}
        for g, lab in enumerate(labels)
    ]
    fig = _failure_figure(rows)
    shown = [t.get_text() for t in fig.axes[0].get_xticklabels()]
    assert [" ".join(t.split()) for t in shown] == labels and not any(t.startswith("point") for t in shown)
    assert all(len(line) <= 28 for t in shown for line in t.splitlines())


def test_the_failure_table_counts_the_stores_statuses(study_dir):
    ds = open_results(study_dir)
    rows = failure_table(ds)
    status, gp = ds["status"].values.astype(str), ds["grid_point"].values
    assert [r["grid_point"] for r in rows] == [0, 1]
    for r in rows:
        sel = gp == r["grid_point"]
        assert r["members"] == sel.sum() == 6
        for s in ("ok", "force_stop", "diverged", "refused", "pending"):
            assert r[s] == np.sum(status[sel] == s)
    assert rows[1]["refused"] == 6 and rows[1]["ok"] == 0
    assert "controller gains" in rows[1]["refusal"] and rows[0]["refusal"] == ""


def test_the_convergence_band_is_the_median_and_percentiles_over_the_finished_members(study_dir):
    ds = open_results(study_dir)
    assert primary_metric(ds) == "rms_error"
    bands = convergence_bands(ds)
    assert bands["unit"] == "deg" and list(bands["k"]) == [1, 2, 3]
    raw = ds["rms_error"].values
    status, gp = ds["status"].values.astype(str), ds["grid_point"].values
    sel = (gp == 0) & np.isin(status, ["ok", "force_stop"])
    p0 = bands["points"][0]
    assert p0["n"] == 6
    for i in range(3):
        for j in range(2):
            assert p0["median"][i, j] == pytest.approx(np.nanmedian(raw[sel, i, j]) * DEG, rel=1e-12)
            assert p0["p10"][i, j] == pytest.approx(np.nanpercentile(raw[sel, i, j], 10) * DEG, rel=1e-12)
            assert p0["p90"][i, j] == pytest.approx(np.nanpercentile(raw[sel, i, j], 90) * DEG, rel=1e-12)
    # the errors fall over the trials: the band describes learning, not noise
    assert np.all(np.diff(p0["median"], axis=0) < 0)
    p1 = bands["points"][1]
    assert p1["n"] == 0 and np.isnan(p1["median"]).all()
    pooled = convergence_bands(ds, pooled=True)["points"]
    assert len(pooled) == 1 and np.allclose(pooled[0]["median"], p0["median"])


def test_the_sensitivity_is_spearmans_rho_against_the_final_worse_joint(study_dir):
    ds = open_results(study_dir)
    rows = {r["parameter"]: r for r in sensitivity(ds)}
    # kd takes one value over the members that ran (the other grid point was refused): left out
    assert set(rows) == {"arm.masses[0]", "arm.masses[1]"}
    final = ds["rms_error"].values[:, -1, :].max(axis=1)
    ok = np.isfinite(final)
    for j in range(2):
        expected = spearmanr(ds["arm.masses"].values[ok, j], final[ok])
        r = rows[f"arm.masses[{j}]"]
        assert r["n"] == ok.sum() == 6
        assert r["rho"] == pytest.approx(expected.statistic, abs=1e-12)
        assert r["p"] == pytest.approx(expected.pvalue, abs=1e-12)


def test_the_summary_counts_members_and_the_chunks_log(study_dir):
    ds = open_results(study_dir)
    s = study_summary(ds, study_dir)
    assert s["members"] == 12 and s["completed"] == 12
    assert s["statuses"] == {"ok": 6, "force_stop": 0, "diverged": 0, "refused": 6, "pending": 0}
    final = ds["rms_error"].values[:, -1, :].max(axis=1) * DEG
    assert s["final_n"] == 6 and s["final_median"] == pytest.approx(np.median(final[np.isfinite(final)]))
    logs = [json.loads(p.read_text()) for p in sorted((study_dir / "chunks").glob("*.json"))]
    assert s["chunks"] == 3 and s["steps"] == sum(r["steps"] for r in logs) > 0
    assert s["seconds"] == pytest.approx(sum(r["seconds"] for r in logs))


def test_a_study_with_no_trial_run_yet_still_reports(tmp_path):
    """Every member run so far refused, one chunk still pending: no metric exists in the store;
    the report shows the statuses and the refusal, and no band."""
    out = tmp_path / "refused"
    study = {
        "base": {"preset": "robust", "set": {"simulation.iterations": 3, "controller.kd": [400.0, 400.0]}},
        "population": {"size": 3, "seed": 1, "vary": MASSES},
        "chunk": 2,
    }
    _run(study, out, chunks=1)
    ds = open_results(out)
    assert primary_metric(ds) is None
    s = study_summary(ds, out)
    assert s["statuses"]["refused"] == 2 and s["statuses"]["pending"] == 1 and s["completed"] == 2
    assert s["steps"] == 0 and s["final_n"] == 0
    text = write_report(out).read_text(encoding="utf-8")
    _self_contained(text)
    assert text.count("<img ") == 1  # the failure rates only
    assert "Pending members: 1 of 3" in text and "No member has run a trial" in text
    assert "sampled-loop spectral radius" in text  # the stability check's reason, escaped and shown


def test_varied_parameters_skip_text_few_seeds_and_split_vectors():
    n = 6
    ds = xr.Dataset(
        {
            "status": ("member", np.full(n, "ok")),
            "rms_impedance_residual": (("member", "k", "joint"), np.ones((n, 2, 2))),
        },
        coords={
            "member": np.arange(n),
            "k": [1, 2],
            "joint": [1, 2],
            "grid_point": ("member", np.zeros(n, int)),
            "noise.seed": ("member", [1, 2, 1, 2, 1, 2]),
            "patient.stiffness": (("member", "joint"), np.arange(2 * n, dtype=float).reshape(n, 2)),
            "controller.switching": ("member", [json.dumps(v) for v in ["sat", "sign"] * 3]),
        },
        attrs={
            "varied": json.dumps(
                {"noise.seed": "population", "patient.stiffness": "population", "controller.switching": "grid"}
            ),
            "base_config": json.dumps({"controller": {"kind": "combined"}}),
        },
    )
    ds["rms_impedance_residual"].attrs["units"] = "N m"
    assert primary_metric(ds) == "rms_impedance_residual"
    # a tracking law carrying a patient has the residual too, but is judged by its tracking
    tracking = ds.assign(rms_error=ds.rms_impedance_residual.copy()).assign_attrs(
        base_config=json.dumps({"controller": {"kind": "ailc"}})
    )
    assert primary_metric(tracking) == "rms_error"
    assert primary_metric(tracking.drop_vars("rms_error")) is None
    assert [label for label, _, _ in varied_parameters(ds)] == ["patient.stiffness[0]", "patient.stiffness[1]"]
    ds = ds.assign_coords({"noise.seed": ("member", [1, 2, 3, 1, 2, 3])})
    assert [label for label, _, _ in varied_parameters(ds)][0] == "noise.seed"
    assert convergence_bands(ds)["unit"] == "N m"
    # a constant final metric has no rank correlation: rho NaN, not an error
    assert all(np.isnan(r["rho"]) for r in sensitivity(ds))


def test_the_tuning_report_has_the_history_the_validation_and_the_tuned_study(tuning_dir):
    out, tune = tuning_dir
    hist = optimisation_history(tune)
    assert list(hist["number"]) == list(range(1, 11)) and np.isnan(hist["value"][4])
    feasible = [t["value"] if t["feasible"] and t["value"] is not None else np.inf for t in tune["trials"]]
    assert np.allclose(hist["best"], np.minimum.accumulate(feasible))

    rows = validation_table(tune, out)
    assert rows[0]["ratio"] == tune["validation"]["ratio"]
    assert {r["quantity"]: r["tuned"] for r in rows}["members ok"] == 4
    recomputed = rows[-1]
    assert "recomputed" in recomputed["quantity"]
    assert recomputed["tuned"] == pytest.approx(tune["validation"]["tuned"])
    assert recomputed["ratio"] == pytest.approx(tune["validation"]["ratio"])

    path = write_report(out)
    text = path.read_text(encoding="utf-8")
    _self_contained(text)
    assert text.startswith("<!DOCTYPE html>") and "Gain tuning report" in text
    for heading in (
        "Optimisation history",
        "Parameter importances",
        "Best parameters",
        "Validation on the held-out population",
    ):
        assert f">{heading}<" in text
    assert f">{tune['validation']['ratio']:.4g}<" in text
    assert "Not enough trials" not in text  # the Optuna storage has 9 complete trials
    assert "<h3>Failure rates by grid point</h3>" in text  # the tuned population's study sections
    # history, importances, validation bands, then the tuned study's three
    assert text.count("<img ") == 6
    # the best table names the base's gain beside the tuned one
    assert re.search(r"<td>controller\.kp\[0\]</td><td class=\"num\">20</td><td class=\"num\">8</td>", text)
    assert "<td>controller.kp</td><td>[20, 20]</td><td>[8, 8]</td>" in text
    assert render_report(out) == text
