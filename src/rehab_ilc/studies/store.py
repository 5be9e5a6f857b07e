"""A study's run store: ``DIR/study.toml``, ``DIR/results.zarr`` and the chunks done.

``results.zarr`` (xarray over Zarr, format 2) is laid out in full when a study starts: every
per-trial metric on ``member`` x ``k`` (x ``joint`` or ``axis``), NaN until its chunk lands;
``status`` per member (``pending`` until then; ``ok``, ``diverged``, ``force_stop`` or
``refused``), ``diverged_at``, ``force_stops``, ``yield_trials``, ``refusal`` (the stability
check's reason); every varied key as a coordinate on ``member`` (dotted names: ``arm.masses``,
with ``joint`` for a pair), and ``grid_point``, ``replicate`` and ``seed_index`` saying where
each member comes from. Its Zarr chunks are the study's chunks: each chunk of members is
written to files of its own.

A chunk's marker ``DIR/chunks/NNNNNN.json`` is written (by a rename) after its metrics and
status are in ``results.zarr``; it records the chunk's members and, per variable, a SHA-256
digest of the values written. A study killed at any moment therefore loses at most the chunks
in flight. Before a rerun trusts a marker, :meth:`RunStore.verify` reads the chunk back from
``results.zarr`` and compares digests: a chunk whose marker is missing, unreadable or whose
values differ (a deleted, truncated or overwritten Zarr chunk file) is recomputed (a member's
result does not depend on its chunk or worker, so it is rewritten with the same numbers). A
missing ``.zgroup``, group attributes or consolidated metadata are rewritten; a store whose
arrays cannot be read at all is laid out again and every chunk recomputed (only when it holds
nothing but what a study writes). ``study.toml`` holds the resolved study (the study file, and
the base config it resolved to); a directory holding another study is refused, and so is one
whose ``study.toml`` cannot be read.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
from dataclasses import dataclass, field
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
    """``out`` for the resolved ``what``, which ``out/filename`` holds: made (and the file
    written) when ``out`` is new or empty, kept when the file holds the same. A directory is
    never shared by two runs.

    Parameters
    ----------
    out : pathlib.Path
        The run's directory.
    filename : str
        The file in ``out`` that holds the resolved run (``study.toml``, ``tune.toml``).
    resolved : dict
        The resolved run's plain data, written as TOML and compared with what the file holds.
    what : str
        What the run is (``"study"``, ``"tuning"``), for the directory's marker and the messages.

    Raises
    ------
    StudyError
        ``out`` is a symbolic link, its file holds another run (naming the first key that
        differs) or cannot be read, or ``out`` holds something else.
    """
    path = out / filename
    text = _toml(resolved)
    try:
        refuse_link(out)
    except OutputDirError as err:
        raise StudyError(str(err)) from None
    if path.exists() or path.is_symlink():
        new = canonical(_read_text(text))
        held = canonical(_read_held(path, out))
        if not set(new) <= set(held):
            missing = ", ".join(f"[{k}]" for k in new if k not in held)
            raise StudyError(_damaged(path, out, f"it has no {missing}"))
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


def _damaged(path: Path, out: Path, why: str) -> str:
    return (
        f"--out: {path} is damaged ({why}); it says what {out} holds, so nothing is resumed: "
        f"restore it, or remove {out} or choose another --out"
    )


def _read_held(path: Path, out: Path) -> dict:
    """The TOML at ``path`` (a run directory's own file); :class:`StudyError` in one line when
    it cannot be read."""
    import tomllib

    try:
        return _read(path)
    except tomllib.TOMLDecodeError as err:
        raise StudyError(_damaged(path, out, f"not valid TOML: {' '.join(str(err).split())}")) from None
    except UnicodeDecodeError:
        raise StudyError(_damaged(path, out, "not UTF-8 text")) from None
    except RecursionError:
        raise StudyError(_damaged(path, out, "nested too deep")) from None
    except OSError as err:
        raise StudyError(_damaged(path, out, f"cannot be read: {err.strerror or err}")) from None


def digest(values: np.ndarray) -> str:
    """A SHA-256 digest of an array's values, dtype and shape (every NaN counted as one: a
    chunk of NaN is read back as Zarr's fill value, whatever NaN was written).

    Parameters
    ----------
    values : numpy.ndarray
        The array (or anything :func:`numpy.asarray` takes).

    Returns
    -------
    str
        The digest, 64 hexadecimal digits.
    """
    a = np.asarray(values)
    if a.dtype.kind == "f":
        a = np.where(np.isnan(a), np.nan, a)
    a = np.ascontiguousarray(a)
    h = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.tobytes())
    return h.hexdigest()


# the variables every chunk writes (the metrics besides)
CORE = ("diverged_at", "force_stops", "yield_trials", "refusal", "status")
# what a study's results.zarr holds: its metadata files, and arrays of metadata and chunk keys
_ZARR_FILES = (".zgroup", ".zattrs", ".zmetadata")
_ARRAY_FILES = (".zarray", ".zattrs")
_CHUNK_KEY = re.compile(r"\d+(\.\d+)*")


@dataclass
class Verification:
    """What :meth:`RunStore.verify` found: the chunks ``done`` (verified), the chunks
    ``damaged`` (chunk -> why; their markers removed, to be recomputed) and what it
    ``repaired`` in the store's metadata, one line each."""

    done: set[int] = field(default_factory=set)
    damaged: dict[int, str] = field(default_factory=dict)
    repaired: list[str] = field(default_factory=list)


class _Unreadable(Exception):
    """results.zarr's arrays cannot be read: it is laid out again."""


class RunStore:
    """The run store in ``out``; :meth:`open` makes or reopens it for a resolved study.

    Parameters
    ----------
    out : path-like
        The study's directory (``DIR``).
    n_members : int
        The study's members in all.
    chunk : int
        Members per chunk (the last chunk may hold fewer).
    """

    def __init__(self, out: Path, n_members: int, chunk: int):
        self.out = Path(out)
        self.n_members = n_members
        self.chunk = chunk
        self.n_chunks = -(-n_members // chunk)

    @property
    def results(self) -> Path:
        """``DIR/results.zarr``.

        Returns
        -------
        pathlib.Path
            The path of the study's Zarr store (which may not exist yet).
        """
        return self.out / RESULTS

    @classmethod
    def open(cls, out: str | os.PathLike[str], resolved: dict, n_members: int, chunk: int) -> RunStore:
        """The store of the study ``resolved`` in ``out``: made when ``out`` is new or empty,
        reopened when it holds the same study.

        Parameters
        ----------
        out : path-like
            The study's directory (``DIR``).
        resolved : dict
            The resolved study (``study.toml``'s plain data).
        n_members : int
            The study's members in all.
        chunk : int
            Members per chunk.

        Returns
        -------
        RunStore
            The store, with ``DIR/study.toml`` written and ``DIR/chunks`` made.

        Raises
        ------
        StudyError
            ``out`` holds another study or something that is not a study.
        """
        out = Path(out)
        claim_directory(out, STUDY_FILE, resolved, "study")
        (out / CHUNKS).mkdir(exist_ok=True)
        return cls(out, n_members, chunk)

    def marker(self, c: int) -> Path:
        """``DIR/chunks/NNNNNN.json``: chunk ``c``'s marker.

        Parameters
        ----------
        c : int
            The chunk's index, from 0.

        Returns
        -------
        pathlib.Path
            The marker's path (which may not exist).
        """
        return self.out / CHUNKS / f"{c:06d}.json"

    def done(self) -> set[int]:
        """The chunks with a marker (not verified: see :meth:`verify`).

        Returns
        -------
        set of int
            The indices of the chunks whose marker exists.
        """
        return {c for c in range(self.n_chunks) if self.marker(c).exists()}

    def verify(self, plan: MemberPlan, attrs: dict) -> Verification:
        """Check ``results.zarr`` against the chunks' markers before a resume trusts them.

        Each chunk with a marker is read back and its values' digests compared with what the
        marker recorded; every other variable of the chunk must read back as unwritten (NaN).
        A chunk that fails (or whose marker cannot be read) is damaged: its marker is removed
        so that it is recomputed. ``.zgroup``, the group's attributes (``attrs``) and the
        consolidated metadata are rewritten when missing or unreadable. A store whose arrays
        cannot be read, or whose coordinates are not the study's, is removed to be laid out
        again, every chunk damaged.

        Parameters
        ----------
        plan : MemberPlan
            The study's members: the coordinates the store must hold.
        attrs : dict
            The group's attributes the study writes (``trials`` among them).

        Returns
        -------
        Verification
            The chunks verified done, those damaged (their markers removed) and what was repaired.

        Raises
        ------
        StudyError
            The store must be laid out again but holds something a study does not write (it is
            then left as it is).
        """
        found = Verification()
        marks = sorted(self.done())
        if not self.results.exists() and not self.results.is_symlink():
            found.damaged = {c: f"{RESULTS} is missing" for c in marks}
        else:
            try:
                arrays = self._open_checked(plan, attrs, found.repaired)
            except _Unreadable as err:
                self._remove_results(str(err))
                found.repaired.append(f"{RESULTS} could not be read ({err}): laid out again")
                found.damaged = {c: f"{RESULTS} was laid out again" for c in marks}
            else:
                coords = set(_coordinates(plan)) | {"k", "joint", "axis"}
                whole = _read_whole(arrays, coords)
                for c in marks:
                    why = self._check_chunk(arrays, c, coords, whole)
                    if why is None:
                        found.done.add(c)
                    else:
                        found.damaged[c] = why
                if found.repaired or found.damaged:  # the consolidated listing: what is on disk now
                    self._consolidate()
        for c in found.damaged:
            self.marker(c).unlink(missing_ok=True)
        return found

    def _open_checked(self, plan: MemberPlan, attrs: dict, repaired: list[str]) -> dict[str, Any]:
        """``results.zarr``'s arrays by name, read from their own metadata (not the consolidated
        copy), after rewriting a missing or unreadable ``.zgroup`` or ``.zattrs``;
        :class:`_Unreadable` when an array cannot be read or a coordinate is not the study's."""
        import zarr

        root = self.results
        if not root.is_dir() or root.is_symlink():
            raise _Unreadable("it is not a directory")
        if _json_file(root / ".zgroup") != {"zarr_format": 2}:
            write_text_atomic(root / ".zgroup", json.dumps({"zarr_format": 2}))
            repaired.append(f"{RESULTS}/.zgroup was missing or unreadable: rewritten")
        held = _json_file(root / ".zattrs")
        expect = {k: json.dumps(v) for k, v in attrs.items()}
        if not isinstance(held, dict) or set(held) != set(expect):
            write_text_atomic(root / ".zattrs", json.dumps(expect))
            repaired.append(f"{RESULTS}/.zattrs was missing or unreadable: rewritten")
        if not isinstance(_json_file(root / ".zmetadata"), dict):
            repaired.append(f"{RESULTS}/.zmetadata was missing or unreadable: rewritten")
        try:
            group = zarr.open_group(str(root), mode="r+", zarr_format=2, use_consolidated=False)
            # listed from the directory: zarr's own listing trips on a file it does not know
            arrays: dict[str, Any] = {e.name: group[e.name] for e in root.iterdir() if (e / ".zarray").is_file()}
        except Exception as err:  # a damaged .zarray/.zattrs: whatever zarr or json raises
            raise _Unreadable(f"its arrays' metadata cannot be read: {_short(err)}") from None
        K = int(attrs["trials"])
        expected = {"k": np.arange(1, K + 1), "joint": np.array([1, 2]), "axis": np.array(["x", "y"])}
        expected.update({name: values for name, (_, values) in _coordinates(plan).items()})
        for name, values in expected.items():
            if name not in arrays or arrays[name].shape != values.shape:
                raise _Unreadable(f"the coordinate {name} is missing")
            try:
                same = np.array_equal(np.asarray(arrays[name][...]), values)
            except Exception:  # a damaged chunk file of it: rewritten below
                same = False
            if not same:  # the study's plan says what it holds
                try:
                    arrays[name][...] = values
                except Exception as err:
                    raise _Unreadable(f"the coordinate {name} cannot be rewritten: {_short(err)}") from None
                repaired.append(f"{RESULTS}: the coordinate {name} was not the study's: rewritten")
        for name in CORE:
            if name not in arrays or arrays[name].shape != (self.n_members,):
                raise _Unreadable(f"the variable {name} is missing")
        return arrays

    def _check_chunk(self, arrays: dict, c: int, coords: set[str], whole: dict[str, np.ndarray]) -> str | None:
        """Why chunk ``c`` is not what its marker says was written (None when it is);
        ``coords``: the store's coordinates (checked with the store, not per chunk); ``whole``:
        the variables read whole (the others are read chunk by chunk)."""
        mark = _json_file(self.marker(c))
        members = self.chunk_members(c)
        if not isinstance(mark, dict):
            return "its marker cannot be read"
        if mark.get("members") != [members.start, members.stop]:
            return "its marker names other members"
        digests = mark.get("digests")
        if not isinstance(digests, dict) or not all(name in digests for name in CORE):
            return "its marker records no digests of the values written"
        sl = slice(members.start, members.stop)
        for name in sorted(set(digests) | set(arrays)):
            if name not in arrays:
                return f"{name} is missing from {RESULTS}"
            array = arrays[name]
            if name in coords or array.attrs.get("_ARRAY_DIMENSIONS", [None])[0] != "member":
                continue  # a coordinate, checked with the store
            try:
                values = whole[name][sl] if name in whole else np.asarray(array[sl])
            except Exception as err:  # a truncated or garbage chunk file: whatever its codec raises
                return f"{name} cannot be read: {_short(err)}"
            if name in digests:
                if digest(values) != digests[name]:
                    return f"{name} is not what the chunk wrote"
            elif values.dtype.kind != "f" or not np.isnan(values).all():
                return f"{name} holds values the chunk did not write"
        return None

    def _consolidate(self) -> None:
        import zarr

        zarr.consolidate_metadata(str(self.results), zarr_format=2)

    def _remove_results(self, why: str) -> None:
        """Remove ``results.zarr`` to lay it out again: only when it holds nothing but what a
        study writes (its metadata, and arrays of metadata and chunk files)."""
        root = self.results
        foreign = None
        if root.is_symlink() or not root.is_dir():
            foreign = root.name
        else:
            for entry in root.iterdir():
                if entry.name in _ZARR_FILES and entry.is_file() and not entry.is_symlink():
                    continue
                if entry.is_dir() and not entry.is_symlink():
                    inner = [
                        e
                        for e in entry.iterdir()
                        if e.is_symlink()
                        or not e.is_file()
                        or not (e.name in _ARRAY_FILES or _CHUNK_KEY.fullmatch(e.name))
                    ]
                    if not inner:
                        continue
                    entry = inner[0]
                foreign = str(entry.relative_to(self.out))
                break
        if foreign is not None:
            raise StudyError(
                f"--out: {root} cannot be read ({why}) and holds {foreign}, which a study does not write: "
                f"move it out of {self.out}, or choose another --out"
            )
        shutil.rmtree(root)

    def chunk_members(self, c: int) -> range:
        """The members of chunk ``c``.

        Parameters
        ----------
        c : int
            The chunk's index, from 0.

        Returns
        -------
        range
            The member indices of the chunk.
        """
        return range(c * self.chunk, min((c + 1) * self.chunk, self.n_members))

    def exists(self) -> bool:
        """Whether ``results.zarr`` has been laid out.

        Returns
        -------
        bool
            True when ``results.zarr/.zgroup`` exists.
        """
        return (self.results / ".zgroup").exists()

    def create(self, plan: MemberPlan, first: ChunkResult, attrs: dict) -> None:
        """Lay ``results.zarr`` out for every member, with the metrics ``first`` has.

        Parameters
        ----------
        plan : MemberPlan
            The study's members: their number and coordinates.
        first : ChunkResult
            The first chunk to complete: its metrics' names and shapes (not its values: they are
            written by :meth:`write`).
        attrs : dict
            The group's attributes (``trials`` among them), each stored as its JSON.
        """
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
        coords: dict[str, Any] = {"k": np.arange(1, K + 1), "joint": [1, 2], "axis": ["x", "y"], **_coordinates(plan)}
        ds = xr.Dataset(data, coords=coords, attrs={k: json.dumps(v) for k, v in attrs.items()})
        from ..simulation.datasets import METRIC_UNITS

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
        done only once its numbers are on disk).

        Parameters
        ----------
        res : ChunkResult
            The chunk's results; a metric the store does not hold yet is added for every member.
        """
        import zarr

        group = zarr.open_group(str(self.results), mode="r+", zarr_format=2)
        missing = {name: arr for name, arr in res.metrics.items() if name not in group}
        if missing:  # the chunks before had no member with this metric (all refused, say)
            self._add(missing, res.pairs)
            group = zarr.open_group(str(self.results), mode="r+", zarr_format=2)
        sl = slice(res.start, res.start + res.size)

        written: dict[str, str] = {}

        def put(name: str, values: np.ndarray) -> None:
            array = group[name]
            assert isinstance(array, zarr.Array)  # laid out by create: every name is an array
            array[sl] = values
            written[name] = digest(np.asarray(values).astype(array.dtype, copy=False))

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
            "digests": written,
            "steps": res.steps,
            "seconds": res.seconds,
            "worker": res.worker,
        }
        write_text_atomic(self.marker(res.index), json.dumps(mark))

    def _add(self, metrics: dict[str, np.ndarray], pairs: dict[str, str]) -> None:
        import xarray as xr

        from ..simulation.datasets import METRIC_UNITS

        data = {}
        for name, arr in metrics.items():
            dims = ("member", "k", pairs[name]) if arr.ndim == 3 else ("member", "k")
            data[name] = (dims, np.full((self.n_members, *arr.shape[1:]), np.nan))
        import zarr

        # appending sets the group's attributes to the dataset's: the study's are carried over
        held = dict(zarr.open_group(str(self.results), mode="r", zarr_format=2).attrs)
        ds = xr.Dataset(data, attrs=held)
        for name in metrics:
            if name in METRIC_UNITS:
                ds[name].attrs["units"] = METRIC_UNITS[name]
        encoding = {str(name): {"chunks": (self.chunk, *ds[name].shape[1:])} for name in ds.data_vars}
        ds.to_zarr(self.results, mode="a", zarr_format=2, encoding=encoding, consolidated=True)

    def chunk_log(self) -> list[dict]:
        """What each chunk done recorded: its members, control steps, seconds and worker.

        Returns
        -------
        list of dict
            The chunks' markers, by chunk: ``chunk``, ``members`` (start, stop), ``digests``,
            ``steps``, ``seconds``, ``worker``.
        """
        rows = []
        for p in sorted((self.out / CHUNKS).glob("*.json")):
            rows.append(json.loads(p.read_text()))
        return rows


def _read_text(text: str) -> dict:
    import tomllib

    return tomllib.loads(text)


def _json_file(path: Path) -> Any:
    """The JSON in ``path``, or None when it is missing or cannot be read."""
    try:
        return json.loads(path.read_bytes())
    except (OSError, ValueError, RecursionError):
        return None


def _read_whole(arrays: dict[str, Any], coords: set[str]) -> dict[str, np.ndarray]:
    """Each data variable on ``member`` read at once (Zarr reads its chunks concurrently: one
    read per chunk is much slower); one with a chunk that cannot be read is left out, to be
    read chunk by chunk."""
    out = {}
    for name, array in arrays.items():
        if name in coords or array.attrs.get("_ARRAY_DIMENSIONS", [None])[0] != "member":
            continue
        try:
            out[name] = np.asarray(array[...])
        except Exception:  # a damaged chunk: found when its chunk is checked
            continue
    return out


def _short(err: BaseException) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) <= 160 else text[:157] + "..."


def _coordinates(plan: MemberPlan) -> dict[str, tuple]:
    """The coordinates on ``member`` a study's store holds: (dims, values) by name."""
    coords: dict[str, tuple] = {
        "member": (("member",), np.arange(plan.size)),
        "grid_point": (("member",), plan.grid_point),
        "replicate": (("member",), plan.replicate),
        "seed_index": (("member",), plan.seed_index),
    }
    for key, values in plan.values.items():
        coords[key] = _coordinate(key, values)
    return coords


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
    """``DIR/results.zarr`` of a study as an xarray Dataset (lazily, with dask).

    Parameters
    ----------
    out : path-like
        The study's directory (``DIR``).

    Returns
    -------
    xarray.Dataset
        The study's results, read lazily.

    Raises
    ------
    StudyError
        ``out`` holds no ``results.zarr``.
    """
    import xarray as xr

    path = Path(out) / RESULTS
    if not path.exists():
        raise StudyError(f"DIR: {out} holds no results.zarr (no chunk of a study has finished there)")
    return xr.open_zarr(path)
