"""A study's run store: ``DIR/study.toml``, ``DIR/results.zarr`` and the chunks done.

``results.zarr`` (xarray over Zarr, format 2) is laid out in full when a study starts: every
per-trial metric on ``member`` x ``k`` (x ``joint`` or ``axis``), NaN until its chunk lands;
``status`` per member (``pending`` until then; ``ok``, ``diverged``, ``force_stop`` or
``refused``), ``diverged_at``, ``force_stops``, ``yield_trials``, ``refusal`` (the stability
check's reason); every varied key as a coordinate on ``member`` (dotted names: ``arm.masses``,
with ``joint`` for a pair), and ``grid_point``, ``replicate`` and ``seed_index`` saying where
each member comes from. Its Zarr chunks are the study's chunks: each chunk of members is
written to files of its own.

A chunk counts as done when ``DIR/chunks/NNNNNN.json`` exists: written (by a rename) after its
metrics and status are in ``results.zarr``. A study killed at any moment therefore loses at
most the chunks in flight; rerunning it recomputes exactly the chunks without that file (a
member's result does not depend on its chunk or worker, so a chunk half-written when the
process died is overwritten with the same numbers). ``study.toml`` holds the resolved study
(the study file, and the base config it resolved to); a directory holding another study is
refused.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..io.outdir import MARKER, OutputDirError, mark_output_dir, refuse_link, write_text_atomic
from .chunk import REFUSAL_CHARS, ChunkResult
from .spec import MemberPlan, StudyError, canonical

if TYPE_CHECKING:
    import xarray as xr

STUDY_FILE = "study.toml"
RESULTS = "results.zarr"
CHUNKS = "chunks"


def _toml(data: dict) -> str:
    import tomli_w

    return tomli_w.dumps(canonical(data))


def _read(path: Path) -> dict:
    import tomllib

    with path.open("rb") as f:
        return tomllib.load(f)


def _first_difference(a: Any, b: Any, path: str = "") -> str:
    if isinstance(a, dict) and isinstance(b, dict):
        for key in list(a) + [k for k in b if k not in a]:
            if a.get(key) != b.get(key):
                return _first_difference(a.get(key), b.get(key), f"{path}.{key}" if path else str(key))
    return path or "(the whole file)"


def claim_directory(out: Path, filename: str, resolved: dict, what: str) -> None:
    """``out`` for the resolved ``what`` (a study, a tuning), which ``out/filename`` holds: made
    (and the file written) when ``out`` is new or empty, kept when the file holds the same;
    :class:`StudyError` when it holds another one (naming the first key that differs) or
    ``out`` holds something else. A directory is never shared by two runs."""
    path = out / filename
    text = _toml(resolved)
    try:
        refuse_link(out)
    except OutputDirError as err:
        raise StudyError(str(err)) from None
    if path.exists():
        held, new = canonical(_read(path)), canonical(_read_text(text))
        if held != new:
            raise StudyError(
                f"--out: {out} holds another {what} (its {filename} differs at {_first_difference(held, new)}); "
                f"give another --out, or rerun the {what} that is there"
            )
        return
    if out.exists() and any(e.name != MARKER for e in out.iterdir()):
        raise StudyError(f"--out: {out} is not empty and holds no {filename}: give a new or empty directory")
    mark_output_dir(out, what)
    write_text_atomic(path, text)


class RunStore:
    """The run store in ``out``; :meth:`open` makes or reopens it for a resolved study."""

    def __init__(self, out: Path, n_members: int, chunk: int):
        self.out = Path(out)
        self.n_members = n_members
        self.chunk = chunk
        self.n_chunks = -(-n_members // chunk)

    @property
    def results(self) -> Path:
        """``DIR/results.zarr``."""
        return self.out / RESULTS

    @classmethod
    def open(cls, out: str | os.PathLike[str], resolved: dict, n_members: int, chunk: int) -> RunStore:
        """The store of the study ``resolved`` in ``out``: made when ``out`` is new or empty,
        reopened when it holds the same study; :class:`StudyError` when it holds another one
        or something that is not a study."""
        out = Path(out)
        claim_directory(out, STUDY_FILE, resolved, "study")
        (out / CHUNKS).mkdir(exist_ok=True)
        return cls(out, n_members, chunk)

    def done(self) -> set[int]:
        """The chunks whose results are in the store."""
        out = set()
        for p in (self.out / CHUNKS).glob("*.json"):
            try:
                out.add(int(p.stem))
            except ValueError:
                continue
        return out

    def chunk_members(self, c: int) -> range:
        """The members of chunk ``c``."""
        return range(c * self.chunk, min((c + 1) * self.chunk, self.n_members))

    def exists(self) -> bool:
        """Whether ``results.zarr`` has been laid out."""
        return (self.results / ".zgroup").exists()

    def create(self, plan: MemberPlan, first: ChunkResult, attrs: dict) -> None:
        """Lay ``results.zarr`` out for every member, with the metrics ``first`` has."""
        import xarray as xr

        N, K = plan.size, int(attrs["trials"])
        data: dict[str, Any] = {}
        for name, arr in first.metrics.items():
            dims = ("member", "k", first.pairs[name]) if arr.ndim == 3 else ("member", "k")
            data[name] = (dims, np.full((N, *arr.shape[1:]), np.nan))
        data["status"] = (("member",), np.full(N, "pending", dtype="<U10"))
        data["diverged_at"] = (("member",), np.zeros(N, dtype=np.int64))
        data["force_stops"] = (("member",), np.zeros(N, dtype=np.int64))
        data["yield_trials"] = (("member",), np.zeros(N, dtype=np.int64))
        data["refusal"] = (("member",), np.full(N, "", dtype=f"<U{REFUSAL_CHARS}"))
        coords: dict[str, Any] = {
            "member": np.arange(N),
            "k": np.arange(1, K + 1),
            "joint": [1, 2],
            "axis": ["x", "y"],
            "grid_point": (("member",), plan.grid_point),
            "replicate": (("member",), plan.replicate),
            "seed_index": (("member",), plan.seed_index),
        }
        for key, values in plan.values.items():
            coords[key] = _coordinate(key, values)
        ds = xr.Dataset(data, coords=coords, attrs={k: json.dumps(v) for k, v in attrs.items()})
        from ..io.results import METRIC_UNITS

        for name in first.metrics:
            if name in METRIC_UNITS:
                ds[name].attrs["units"] = METRIC_UNITS[name]
        ds["status"].attrs["flag_meanings"] = "pending ok diverged force_stop refused"
        ds["diverged_at"].attrs["long_name"] = "the trial the member diverged in (0: it did not)"
        ds["force_stops"].attrs["long_name"] = "trials cut at safety.max_contact_force"
        ds["yield_trials"].attrs["long_name"] = "trials in which the controller yielded to the force limit"
        encoding = {
            name: {"chunks": (self.chunk, *ds[name].shape[1:])} for name in ds.data_vars if "member" in ds[name].dims
        }
        # laid out beside, then renamed: a store that exists is whole
        tmp = self.results.with_name(RESULTS + ".tmp")
        if tmp.exists():
            import shutil

            shutil.rmtree(tmp)
        ds.to_zarr(tmp, mode="w", zarr_format=2, encoding=encoding, consolidated=True)
        os.replace(tmp, self.results)

    def write(self, res: ChunkResult) -> None:
        """Chunk ``res`` into ``results.zarr``, then marked done (in that order: a chunk is
        done only once its numbers are on disk)."""
        import zarr

        group = zarr.open_group(str(self.results), mode="r+", zarr_format=2)
        missing = {name: arr for name, arr in res.metrics.items() if name not in group}
        if missing:  # the chunks before had no member with this metric (all refused, say)
            self._add(missing, res.pairs)
            group = zarr.open_group(str(self.results), mode="r+", zarr_format=2)
        sl = slice(res.start, res.start + res.size)

        def put(name: str, values: np.ndarray) -> None:
            array = group[name]
            assert isinstance(array, zarr.Array)  # laid out by create: every name is an array
            array[sl] = values

        for name, arr in res.metrics.items():
            put(name, arr)
        put("diverged_at", res.diverged_at)
        put("force_stops", res.force_stops)
        put("yield_trials", res.yield_trials)
        put("refusal", np.array(res.refusal, dtype=f"<U{REFUSAL_CHARS}"))
        put("status", np.array(res.status, dtype="<U10"))  # last: a member is pending until here
        mark = {
            "chunk": res.index,
            "members": [res.start, res.start + res.size],
            "steps": res.steps,
            "seconds": res.seconds,
            "worker": res.worker,
        }
        write_text_atomic(self.out / CHUNKS / f"{res.index:06d}.json", json.dumps(mark))

    def _add(self, metrics: dict[str, np.ndarray], pairs: dict[str, str]) -> None:
        import xarray as xr

        from ..io.results import METRIC_UNITS

        data = {}
        for name, arr in metrics.items():
            dims = ("member", "k", pairs[name]) if arr.ndim == 3 else ("member", "k")
            data[name] = (dims, np.full((self.n_members, *arr.shape[1:]), np.nan))
        ds = xr.Dataset(data)
        for name in metrics:
            if name in METRIC_UNITS:
                ds[name].attrs["units"] = METRIC_UNITS[name]
        encoding = {str(name): {"chunks": (self.chunk, *ds[name].shape[1:])} for name in ds.data_vars}
        ds.to_zarr(self.results, mode="a", zarr_format=2, encoding=encoding, consolidated=True)

    def chunk_log(self) -> list[dict]:
        """What each chunk done recorded: its members, control steps, seconds and worker."""
        rows = []
        for p in sorted((self.out / CHUNKS).glob("*.json")):
            rows.append(json.loads(p.read_text()))
        return rows


def _read_text(text: str) -> dict:
    import tomllib

    return tomllib.loads(text)


def _coordinate(key: str, values: np.ndarray):
    """A varied key's values as a coordinate on ``member`` (a pair on ``joint``; a vector of
    another length on ``<key>.index``; values that are not numbers as their JSON)."""
    if values.dtype == object:
        return ("member",), np.array([json.dumps(v) for v in values.tolist()])
    if values.ndim == 1:
        return ("member",), values
    if values.ndim == 2 and values.shape[1] == 2:
        return ("member", "joint"), values
    return ("member", f"{key}.index"), values.reshape(len(values), -1)


def open_study(out: str | os.PathLike[str]) -> xr.Dataset:
    """``DIR/results.zarr`` of a study as an xarray Dataset (lazily, with dask)."""
    import xarray as xr

    path = Path(out) / RESULTS
    if not path.exists():
        raise StudyError(f"DIR: {out} holds no results.zarr (no chunk of a study has finished there)")
    return xr.open_zarr(path)
