"""A study's run store checks itself before a resume trusts it: on a real study directory, each
kind of damage (a Zarr chunk file deleted, truncated or overwritten, its metadata or a marker
damaged, the whole store gone) is found, the damaged chunks are recomputed and named, and the
resumed store holds the numbers of a clean run; what cannot be read is refused in one line and
nothing a study did not write is removed."""

import json
import os
import shutil

import numpy as np
import pytest
import xarray as xr

from rehab_ilc.studies.run import _attrs, prepare_study, run_study
from rehab_ilc.studies.spec import StudyError, parse_study
from rehab_ilc.studies.store import RunStore, digest

pytestmark = pytest.mark.slow

# 5 members in chunks of 2: three chunks, the last of one member
STUDY = {
    "base": {"preset": "robust", "set": {"simulation.iterations": 2}},
    "population": {
        "size": 5,
        "seed": 7,
        "vary": {"arm.masses": {"dist": "uniform", "low": [0.8, 0.8], "high": [1.2, 1.2]}},
    },
    "chunk": 2,
}


class _Shown:
    """A study's progress as the command would show it: here, only what it says of damage."""

    def __init__(self):
        self.damage: list[str] = []

    def start(self, total, done, dashboard, workers):
        pass

    def checked(self, members, refused, first):
        pass

    def advance(self, members):
        pass

    def damaged(self, lines):
        self.damage.extend(lines)


@pytest.fixture(scope="module")
def client():
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False) as cluster, Client(cluster) as c:
        yield c


@pytest.fixture(scope="module")
def prepared():
    return prepare_study(parse_study(STUDY))


@pytest.fixture(scope="module")
def clean(tmp_path_factory, client, prepared):
    """A study run whole, undamaged: what every resumed store must equal."""
    out = tmp_path_factory.mktemp("clean") / "run"
    outcome = run_study(prepared, out, client=client)
    assert outcome.chunks_run == 3
    (out.parent / "seconds").write_text(repr(outcome.seconds))  # the run's wall time, for its markers
    return out


def _load(out) -> xr.Dataset:
    return xr.open_zarr(out / "results.zarr").load()


def _rm(rel):
    return lambda out: os.remove(out / rel)


def _truncate(rel):
    def damage(out):
        data = (out / rel).read_bytes()
        (out / rel).write_bytes(data[: len(data) // 2])

    return damage


def _garbage(rel):
    return lambda out: (out / rel).write_bytes(os.urandom(48))


def _both(*damages):
    def damage(out):
        for d in damages:
            d(out)

    return damage


Z = "results.zarr"
CASES = {
    # (the damage, the chunks found damaged, the chunks run, what the resume says)
    "a chunk file of rms_error deleted": (
        _rm(f"{Z}/rms_error/1.0.0"),
        [1],
        1,
        "chunk 1 (members 2-3): rms_error is not what the chunk wrote; recomputing it",
    ),
    "a chunk file of energy truncated": (
        _truncate(f"{Z}/energy/0.0"),
        [0],
        1,
        "chunk 0 (members 0-1): energy is not what the chunk wrote; recomputing it",
    ),
    "a chunk file of status overwritten": (
        _garbage(f"{Z}/status/2"),
        [2],
        1,
        "chunk 2 (members 4-4): status cannot be read",
    ),
    "a marker truncated": (
        _truncate("chunks/000001.json"),
        [1],
        1,
        "chunk 1 (members 2-3): its marker cannot be read; recomputing it",
    ),
    "results.zarr deleted": (
        lambda out: shutil.rmtree(out / Z),
        [0, 1, 2],
        3,
        "chunk 2 (members 4-4): results.zarr is missing; recomputing it",
    ),
    "an array's .zarray overwritten": (
        _garbage(f"{Z}/max_error/.zarray"),
        [0, 1, 2],
        3,
        "results.zarr could not be read (its arrays' metadata cannot be read",
    ),
    "a metric's directory deleted": (
        lambda out: shutil.rmtree(out / Z / "rms_velocity_error"),
        [0, 1, 2],
        3,
        "chunk 0 (members 0-1): rms_velocity_error is missing from results.zarr; recomputing it",
    ),
    ".zgroup deleted, a chunk not done": (
        _both(_rm(f"{Z}/.zgroup"), _rm("chunks/000002.json")),
        [],
        1,
        "results.zarr/.zgroup was missing or unreadable: rewritten",
    ),
    "a coordinate's chunk file deleted": (
        _rm(f"{Z}/arm.masses/0.0"),
        [],
        0,
        "results.zarr: the coordinate arm.masses was not the study's: rewritten",
    ),
    ".zmetadata and .zattrs overwritten": (
        _both(_garbage(f"{Z}/.zmetadata"), _garbage(f"{Z}/.zattrs")),
        [],
        0,
        "results.zarr/.zattrs was missing or unreadable: rewritten",
    ),
}


@pytest.mark.parametrize("case", list(CASES))
def test_a_damaged_store_resumes_to_a_clean_runs_numbers(case, tmp_path, client, prepared, clean):
    damage, damaged, run, said = CASES[case]
    out = tmp_path / "run"
    shutil.copytree(clean, out)
    damage(out)
    shown = _Shown()
    outcome = run_study(prepared, out, client=client, progress=shown)
    assert outcome.recomputed == damaged
    assert outcome.chunks_run == run and outcome.chunks_skipped == 3 - run
    assert any(said in line for line in shown.damage), shown.damage
    # the resumed store: the clean run's numbers, read through its consolidated metadata (as
    # xarray.open_zarr does) and through each array's own
    expect, got = _load(clean), _load(out)
    assert set(got.data_vars) == set(expect.data_vars) and got.attrs == expect.attrs
    for name in expect.variables:
        assert np.array_equal(got[name].values, expect[name].values, equal_nan=got[name].dtype.kind == "f"), name
    assert (got.status.values == "ok").all()
    import zarr

    own = zarr.open_group(str(out / Z), mode="r", zarr_format=2, use_consolidated=False)
    for name in expect.variables:
        values = np.asarray(own[str(name)][...])
        assert np.array_equal(values, expect[name].values, equal_nan=values.dtype.kind == "f"), name
    # every chunk has a marker that reads, naming its members
    marks = [json.loads(p.read_text()) for p in sorted((out / "chunks").glob("*.json"))]
    assert [m["members"] for m in marks] == [[0, 2], [2, 4], [4, 5]]
    # and it checks out now: a second resume runs nothing and finds nothing to say
    again = _Shown()
    assert run_study(prepared, out, client=client, progress=again).chunks_run == 0 and again.damage == []


def test_each_marker_records_its_members_and_the_digest_of_every_value_written(clean, prepared, client):
    import zarr

    group = zarr.open_group(str(clean / Z), mode="r", zarr_format=2)
    for c, members in enumerate([(0, 2), (2, 4), (4, 5)]):
        mark = json.loads((clean / "chunks" / f"{c:06d}.json").read_text())
        assert mark["members"] == list(members)
        assert {"rms_error", "energy", "status", "refusal", "diverged_at"} <= set(mark["digests"])
        for name, d in mark["digests"].items():
            assert d == digest(group[name][slice(*members)]), name
        # and how it ran: on which of the cluster's workers, in how much of the run's wall time
        assert mark["worker"] in client.scheduler_info()["workers"], mark["worker"]
        assert 0 < mark["seconds"] <= float((clean.parent / "seconds").read_text())


def test_open_study_reads_the_stores_numbers_and_refuses_a_directory_without_one(tmp_path, clean):
    from rehab_ilc.studies.store import open_study

    ds = open_study(clean)
    assert ds.sizes["member"] == 5
    np.testing.assert_array_equal(ds.rms_error.values, _load(clean).rms_error.values)
    with pytest.raises(StudyError, match=r"holds no results\.zarr"):
        open_study(tmp_path)


def test_a_store_that_cannot_be_read_and_holds_a_file_of_the_users_is_refused_and_kept(tmp_path, prepared, clean):
    out = tmp_path / "run"
    shutil.copytree(clean, out)
    (out / Z / "max_error" / ".zarray").write_text("{")
    (out / Z / "notes.txt").write_text("mine")
    store = RunStore.open(out, prepared.resolved, prepared.plan.size, 2)
    with pytest.raises(StudyError) as err:
        store.verify(prepared.plan, _attrs(prepared))
    message = str(err.value)
    assert len(message.splitlines()) == 1
    assert "holds results.zarr/notes.txt, which a study does not write" in message and "choose another --out" in message
    assert (out / Z / "notes.txt").read_text() == "mine"  # nothing removed
    assert (out / Z / "rms_error" / "0.0.0").exists() and len(list((out / "chunks").glob("*.json"))) == 3


@pytest.mark.parametrize(
    "damage, why",
    [
        (lambda text: text[: len(text) // 3], "not valid TOML"),
        (lambda text: b"\xff\xfe garbage", "not UTF-8 text"),
        (lambda text: text.split(b"[base_config")[0], "it has no [base_config]"),
    ],
)
def test_a_damaged_study_toml_is_refused_in_one_line(tmp_path, prepared, damage, why):
    out = tmp_path / "run"
    RunStore.open(out, prepared.resolved, prepared.plan.size, 2)
    path = out / "study.toml"
    path.write_bytes(damage(path.read_bytes()))
    held = path.read_bytes()
    with pytest.raises(StudyError) as err:
        RunStore.open(out, prepared.resolved, prepared.plan.size, 2)
    assert str(err.value).startswith(f"--out: {path} is damaged ({why}")
    assert "choose another --out" in str(err.value) and len(str(err.value).splitlines()) == 1
    assert path.read_bytes() == held
