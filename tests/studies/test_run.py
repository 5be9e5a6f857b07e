"""Studies on a real Dask LocalCluster: the results equal simulate_batch's, a study killed
(its client, or one of its workers) resumes without recomputing finished chunks, and a run
store never mixes two studies."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import xarray as xr

from rehab_ilc.simulation.batch import simulate_batch
from rehab_ilc.studies.run import load_study, prepare_study, run_study
from rehab_ilc.studies.spec import StudyError, member_configs, parse_study
from rehab_ilc.studies.store import RunStore

pytestmark = pytest.mark.slow

STUDY = """
chunk = 2
[base]
preset = "robust"
[base.set]
"simulation.iterations" = 12
"simulation.dt" = 2e-4
"patient.enabled" = true
[population]
size = 20
seed = 7
[population.vary]
"arm.masses" = {dist = "uniform", low = [0.8, 0.8], high = [1.2, 1.2]}
"noise.seed" = {dist = "integers", low = 0, high = 1000}
"patient.stiffness" = {dist = "lognormal", mean = [5.0, 4.0], sigma = 0.3}
[grid]
"controller.kd" = [[8.0, 8.0], [2000.0, 2000.0]]
"""


def _cli(*args, **kw):
    return subprocess.Popen(
        [sys.executable, "-m", "rehab_ilc.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # the client and its LocalCluster's workers: one group to kill
        **kw,
    )


def _marks(out):
    d = out / "chunks"
    return sorted(d.glob("*.json")) if d.exists() else []


def _workers(pid):
    import psutil

    return [
        p
        for p in psutil.Process(pid).children(recursive=True)
        if any("spawn_main" in part or "forkserver" in part for part in p.cmdline())
    ]


def _study_with_a_chunk_done(tmp_path):
    """``rehab-ilc study`` of STUDY on two workers, once its first chunk's marker is written:
    ``(study file, --out, the process)``, the process still running (killed if it is not)."""
    study = tmp_path / "study.toml"
    study.write_text(STUDY)
    out = tmp_path / "run"
    proc = _cli("study", str(study), "--out", str(out), "--workers", "2", "--no-report")
    deadline = time.monotonic() + 600
    while not _marks(out) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    if proc.poll() is not None:
        pytest.fail(f"the study ended before its first chunk could be seen: {proc.communicate()}")
    if not _marks(out):
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail("no chunk within 600 s")
    return study, out, proc


def test_a_study_killed_twice_resumes_to_simulate_batchs_numbers(tmp_path):
    study, out, proc = _study_with_a_chunk_done(tmp_path)
    prepared = load_study(study)
    store_chunks = -(-prepared.plan.size // 2)
    try:
        # a worker dies mid-study: Dask runs its chunks elsewhere
        workers = _workers(proc.pid)
        assert len(workers) == 2
        workers[0].kill()
        seen = len(_marks(out))
        while len(_marks(out)) < seen + 3 and proc.poll() is None:
            time.sleep(0.005)
        assert proc.poll() is None, f"the study ended before it could be killed: {proc.communicate()}"
        os.killpg(proc.pid, signal.SIGKILL)  # then the client, and everything it started
        proc.wait()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    before = {p.name: p.read_bytes() for p in _marks(out)}
    assert 0 < len(before) < store_chunks
    again = _cli("study", str(study), "--out", str(out), "--workers", "2")
    stdout, stderr = again.communicate(timeout=600)
    assert again.returncode == 0, stderr
    done = len(before) * 2
    assert f"resuming: {done} of {prepared.plan.size} members already in the store" in stdout
    assert f"{store_chunks - len(before)} run, {len(before)} already done" in " ".join(stdout.split())
    assert "report.html" in stdout and (out / "report.html").stat().st_size > 10_000
    after = {p.name: p.read_bytes() for p in _marks(out)}
    assert len(after) == store_chunks
    assert all(after[name] == data for name, data in before.items())  # finished chunks not rerun

    ds = xr.open_zarr(out / "results.zarr").load()
    status = ds.status.values
    # kd = 2000 is past what a 0.2 ms loop carries: the second grid point is refused, not run
    assert set(status[ds.grid_point.values == 1]) == {"refused"}
    assert all("controller.kd" in r for r in ds.refusal.values[ds.grid_point.values == 1])
    assert set(status[ds.grid_point.values == 0]) == {"ok"}
    assert np.isnan(ds.rms_error.values[ds.grid_point.values == 1]).all()
    # the study's numbers are simulate_batch's, bit for bit, whatever chunk or worker ran them
    ok = np.flatnonzero(ds.grid_point.values == 0)
    configs = list(member_configs(prepared.base, prepared.plan, list(ok)))
    batch = simulate_batch(configs)
    for name in ("rms_error", "max_error", "energy", "max_contact_force", "rms_impedance_residual"):
        expect = batch.metrics[name].values
        assert np.array_equal(ds[name].values[ok], expect), name
    assert np.array_equal(ds["arm.masses"].values, prepared.plan.values["arm.masses"])
    assert ds.rms_error.attrs["units"] == "rad"
    assert json.loads(ds.attrs["varied"]) == {
        "arm.masses": "population",
        "noise.seed": "population",
        "patient.stiffness": "population",
        "controller.kd": "grid",
    }


def test_ctrl_c_ends_a_study_with_one_line_and_it_resumes(tmp_path):
    """Ctrl-C at the terminal reaches the whole process group, the LocalCluster's workers too:
    the command says in one line what the store kept and how to resume, with no worker's
    traceback, exits 130, and the command it names finishes the study."""
    study, out, proc = _study_with_a_chunk_done(tmp_path)
    try:
        os.killpg(proc.pid, signal.SIGINT)  # what the terminal does on Ctrl-C
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    kept, chunks = len(_marks(out)), -(-load_study(study).plan.size // 2)
    assert proc.returncode == 130
    assert stderr.strip().splitlines() == [
        f"interrupted (SIGINT): {kept} of {chunks} chunks kept in {out}/results.zarr; "
        f"resume with: rehab-ilc study {study} --out {out}"
    ], stderr
    again = _cli("study", str(study), "--out", str(out), "--workers", "2", "--no-report")
    stdout, stderr = again.communicate(timeout=600)
    assert again.returncode == 0, stderr
    assert f"{chunks - kept} run, {kept} already done" in " ".join(stdout.split())


def test_a_run_store_holds_one_study(tmp_path):
    data = parse_study({"base": {"preset": "robust"}, "population": {"size": 3, "seed": 1}})
    prepared = prepare_study(data)
    RunStore.open(tmp_path / "a", prepared.resolved, 3, 64)
    RunStore.open(tmp_path / "a", prepared.resolved, 3, 64)  # the same study: reopened
    other = prepare_study(parse_study({"base": {"preset": "robust"}, "population": {"size": 4, "seed": 1}}))
    with pytest.raises(StudyError, match=r"holds another study \(its study.toml differs at study.population.size\)"):
        RunStore.open(tmp_path / "a", other.resolved, 4, 64)
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "notes.txt").write_text("mine")
    with pytest.raises(StudyError, match="is not empty and holds no study.toml"):
        RunStore.open(tmp_path / "b", prepared.resolved, 3, 64)
    assert (tmp_path / "b" / "notes.txt").read_text() == "mine"


def test_a_different_study_file_for_a_dir_is_refused_by_the_command(tmp_path):
    study = tmp_path / "study.toml"
    study.write_text(STUDY.replace("size = 20", "size = 2").replace('"controller.kd"', '"controller.kp"'))
    out = tmp_path / "run"
    RunStore.open(out, load_study(study).resolved, 4, 2)
    study.write_text(STUDY.replace("size = 20", "size = 3"))
    proc = _cli("study", str(study), "--out", str(out))
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 2
    assert "holds another study" in stderr and len(stderr.strip().splitlines()) == 1


def test_bad_study_file_is_one_line_before_any_work(tmp_path):
    study = tmp_path / "study.toml"
    study.write_text(STUDY.replace('dist = "uniform"', 'dist = "unifrom"'))
    proc = _cli("study", str(study), "--out", str(tmp_path / "run"))
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 2 and not (tmp_path / "run").exists()
    assert len(stderr.strip().splitlines()) == 1
    assert stderr.startswith('error: population.vary."arm.masses": dist must be one of uniform, normal, lognormal')


def test_run_study_in_process_with_a_given_client(tmp_path):
    from distributed import Client, LocalCluster

    spec = parse_study(
        {
            "base": {"preset": "robust", "set": {"simulation.iterations": 2}},
            "population": {"size": 3, "seed": 2},
            "seeds": [1, 2],
            "chunk": 4,
        }
    )
    prepared = prepare_study(spec)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False) as cluster, Client(cluster) as client:
        outcome = run_study(prepared, tmp_path / "s", client=client)
    assert (outcome.members, outcome.chunks, outcome.chunks_run) == (6, 2, 2)
    ds = xr.open_zarr(tmp_path / "s" / "results.zarr")
    assert ds["noise.seed"].values.tolist() == [1, 2, 1, 2, 1, 2]
    assert (ds.status.values == "ok").all()


def test_a_study_on_a_scheduler_started_apart(tmp_path):
    """``dask scheduler`` and ``dask worker`` as the docs start them, the study given --scheduler."""
    bin_dir = os.path.dirname(sys.executable)
    sched_file = tmp_path / "scheduler.json"
    env = dict(os.environ, NUMBA_NUM_THREADS="1")
    procs = [
        subprocess.Popen(
            [
                os.path.join(bin_dir, "dask"),
                "scheduler",
                "--host",
                "127.0.0.1",
                "--port",
                "0",
                "--no-dashboard",
                "--scheduler-file",
                str(sched_file),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
            env=env,
        )
    ]
    try:
        deadline = time.monotonic() + 60
        while not sched_file.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        procs.append(
            subprocess.Popen(
                [
                    os.path.join(bin_dir, "dask"),
                    "worker",
                    address,
                    "--nworkers",
                    "1",
                    "--nthreads",
                    "1",
                    "--no-dashboard",
                ],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                start_new_session=True,
                env=env,
            )
        )
        study = tmp_path / "study.toml"
        study.write_text(STUDY.replace("size = 20", "size = 3").replace('"simulation.dt" = 2e-4', ""))
        proc = _cli("study", str(study), "--out", str(tmp_path / "run"), "--scheduler", address, "--no-report")
        stdout, stderr = proc.communicate(timeout=600)
        assert proc.returncode == 0, stderr
        assert "1 Dask worker(s)" in stdout
        ds = xr.open_zarr(tmp_path / "run" / "results.zarr")
        assert ds.sizes["member"] == 6 and set(ds.status.values[:3]) == {"ok"}
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            p.wait(timeout=30)


def test_no_scheduler_at_the_address_is_one_line(tmp_path):
    study = tmp_path / "study.toml"
    study.write_text(STUDY.replace("size = 20", "size = 2"))
    proc = _cli("study", str(study), "--out", str(tmp_path / "run"), "--scheduler", "tcp://127.0.0.1:9")
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 2
    assert stderr.startswith("error: --scheduler: no Dask scheduler answers at tcp://127.0.0.1:9")
    assert len(stderr.strip().splitlines()) == 1
    # refused at once by the OS, not after the Dask client's 20 s of retries
    assert "Connection refused" in stderr and "Timed out" not in stderr, stderr


def test_members_checked_up_front_as_simulate_checks_them(tmp_path):
    from rehab_ilc.control.stability import StabilityError
    from rehab_ilc.simulation.member import Member
    from rehab_ilc.studies.chunk import check_chunk, run_chunk

    study = tmp_path / "study.toml"
    study.write_text(
        STUDY.replace("size = 20", "size = 2").replace('"simulation.iterations" = 12', '"simulation.iterations" = 2')
    )
    prepared = load_study(study)
    overrides = prepared.chunk_overrides(range(prepared.plan.size))
    checked = check_chunk(prepared.base, overrides)
    assert [isinstance(r, str) for r in checked] == [False, False, True, True]  # kd = 2000 refused
    for values, r in zip(overrides, checked, strict=True):
        cfg = next(member_configs(prepared.base, prepared.plan, [overrides.index(values)]))
        if isinstance(r, str):
            with pytest.raises(StabilityError) as err:
                Member(cfg)
            assert str(err.value).startswith(r) and "controller.kd" in r
        else:
            assert Member(cfg).report == r
    up_front, here = run_chunk(prepared.base, overrides, checked=checked), run_chunk(prepared.base, overrides)
    assert up_front.status == here.status == ["ok", "ok", "refused", "refused"]
    assert up_front.refusal == here.refusal
    assert np.array_equal(up_front.metrics["rms_error"], here.metrics["rms_error"], equal_nan=True)


def test_a_chunk_counts_the_trials_each_member_yielded_or_stopped_at_the_force_limit_as_simulate(tmp_path):
    """A 6 N force limit: one member's arm yields in every trial before its stop, the others stop
    without yielding; the chunk's ``yield_trials`` and ``force_stops`` count, per member, the
    trials with that event in ``simulate``'s run of the member."""
    from rehab_ilc.simulation.session import simulate
    from rehab_ilc.studies.chunk import run_chunk

    study = tmp_path / "study.toml"
    study.write_text(
        STUDY.replace("size = 20", "size = 3")
        .replace('"simulation.iterations" = 12', '"simulation.iterations" = 3\n"safety.max_contact_force" = 6.0')
        .replace('"controller.kd" = [[8.0, 8.0], [2000.0, 2000.0]]', '"controller.kd" = [[8.0, 8.0]]')
    )
    prepared = load_study(study)
    chunk = run_chunk(prepared.base, prepared.chunk_overrides(range(prepared.plan.size)))
    expect = {"force_limit_yield": [], "force_limit_stop": []}
    for cfg in member_configs(prepared.base, prepared.plan):
        events = simulate(cfg).events
        for kind, counts in expect.items():
            counts.append(len({e["trial"] for e in events if e["event"] == kind}))
    assert chunk.yield_trials.tolist() == expect["force_limit_yield"] and 0 < sum(expect["force_limit_yield"]) < 9
    assert chunk.force_stops.tolist() == expect["force_limit_stop"] and chunk.status == ["force_stop"] * 3


def test_a_damaged_store_is_recomputed_where_damaged_and_the_command_says_where(tmp_path):
    """A chunk file of rms_error deleted: the resume recomputes that chunk (not the others), names
    it, and ends with the first run's numbers (every kind of damage: test_store)."""
    study = tmp_path / "study.toml"
    study.write_text(
        STUDY.replace("size = 20", "size = 3").replace('"simulation.iterations" = 12', '"simulation.iterations" = 2')
    )
    out = tmp_path / "run"
    args = ("study", str(study), "--out", str(out), "--workers", "1", "--no-report")
    first = _cli(*args)
    _, stderr = first.communicate(timeout=900)
    assert first.returncode == 0, stderr
    clean = xr.open_zarr(out / "results.zarr").load()
    # 3 members at 2 grid points in chunks of 2: chunk 1 holds members 2 (ok) and 3 (refused)
    (out / "results.zarr" / "rms_error" / "1.0.0").unlink()
    again = _cli(*args)
    stdout, stderr = again.communicate(timeout=900)
    assert again.returncode == 0, stderr
    said = " ".join(stdout.split())
    assert "store: chunk 1 (members 2-3): rms_error is not what the chunk wrote; recomputing it" in said
    assert "6 members in 3 chunks: 1 run, 2 already done" in said
    ds = xr.open_zarr(out / "results.zarr").load()
    for name in clean.data_vars:
        assert np.array_equal(ds[name].values, clean[name].values, equal_nan=ds[name].dtype.kind == "f"), name
    assert not np.isnan(ds.rms_error.values[ds.status.values == "ok"]).any()


def test_a_damaged_study_toml_is_one_line_from_the_command(tmp_path):
    study = tmp_path / "study.toml"
    study.write_text(STUDY.replace("size = 20", "size = 2"))
    out = tmp_path / "run"
    RunStore.open(out, load_study(study).resolved, 4, 2)
    text = (out / "study.toml").read_text()
    (out / "study.toml").write_text(text[: len(text) // 2])
    proc = _cli("study", str(study), "--out", str(out))
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 2 and len(stderr.strip().splitlines()) == 1, stderr
    assert stderr.startswith(f"error: --out: {out / 'study.toml'} is damaged (not valid TOML")
    assert "restore it, or remove" in stderr and (out / "study.toml").read_text() == text[: len(text) // 2]


def test_damaged_chunks_are_named_as_spans():
    """What a resume says of more than three damaged chunks: their numbers as sorted spans."""
    from rehab_ilc.studies.run import _spans

    assert _spans([0, 1, 2, 3, 7, 9, 10]) == "0-3, 7, 9-10"
    assert _spans([5]) == "5" and _spans([1, 2]) == "1-2" and _spans([2, 4, 6]) == "2, 4, 6"
