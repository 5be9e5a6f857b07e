"""A study's members in chunks on a Dask cluster, into a run store that survives.

``run_study("STUDY.toml", "DIR")`` resolves the study (:mod:`~rehab_ilc.studies.spec`),
validates every member's config before any work starts, opens the run store in ``DIR``
(:mod:`~rehab_ilc.studies.store`: a new one, or the same study's to resume), and sends the
chunks not yet done to a Dask distributed cluster: by default a ``LocalCluster`` of one
single-threaded worker process per core started here and stopped at the end, or the
scheduler at ``scheduler="tcp://HOST:PORT"`` (``dask scheduler`` and ``dask worker``, or
any dask-jobqueue / dask-kubernetes cluster's address). Each worker first compiles (or loads
from numba's cache) the batch kernels once; every member is then stability-checked up front, on
the workers (:func:`~rehab_ilc.studies.chunk.check_chunk`: a refused member is recorded as
refused and not run); each chunk then runs on one worker through the compiled batch path
(:func:`~rehab_ilc.studies.chunk.run_chunk`, with its members' checks) and is written to the
store by this process as it completes.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from .chunk import INVARIANT, check_chunk, run_chunk, warm
from .spec import MemberPlan, StudyError, StudySpec, check_members, parse_study, plan_members, read_toml, resolve_base
from .store import RunStore, Verification

if TYPE_CHECKING:
    from distributed import Client


# how long a study waits for the first worker of a scheduler given by address (s)
WORKER_WAIT = 120.0


class Progress(Protocol):
    """What a study tells its caller while it runs (the CLI shows it on the terminal)."""

    def start(self, total: int, done: int, dashboard: str | None, workers: int) -> None: ...

    def checked(self, members: int, refused: int, first: str | None) -> None: ...

    def advance(self, members: int) -> None: ...

    def damaged(self, lines: list[str]) -> None: ...


@dataclass
class StudyOutcome:
    """What :func:`run_study` did: the members in all, the chunks it ran and those it found
    done (resumed), its wall time (s), the control periods it simulated, the dashboard's address,
    the chunks it recomputed because the store did not hold what their markers recorded, and
    what it said of the store's damage (one line each)."""

    out: Path
    members: int
    chunks: int
    chunks_run: int
    chunks_skipped: int
    seconds: float
    steps: int
    dashboard: str | None
    recomputed: list[int] = field(default_factory=list)
    damage: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class PreparedStudy:
    """A study resolved and checked: its spec, the base config's plain data (metrics only:
    ``simulation.keep_trials = "none"``), the members' plan and the resolved form ``study.toml`` holds."""

    spec: StudySpec
    base: dict
    plan: MemberPlan
    resolved: dict

    @property
    def trials(self) -> int:
        """Trials per member (``simulation.iterations``).

        Returns
        -------
        int
            The base config's ``simulation.iterations``.
        """
        return int(self.base["simulation"]["iterations"])

    def chunk_overrides(self, members: range) -> list[dict[str, Any]]:
        """The varied keys' values of ``members``.

        Parameters
        ----------
        members : range
            Member indices (a chunk's).

        Returns
        -------
        list of dict
            Per member, dotted key -> its value, as plain Python (lists for vectors).
        """
        return [self.plan.overrides(i) for i in members]


def prepare_study(spec: StudySpec, root: str | os.PathLike[str] = ".", progress=None) -> PreparedStudy:
    """Resolve ``spec`` and validate every member's config, before any work starts.

    Parameters
    ----------
    spec : StudySpec
        The parsed study file.
    root : path-like, optional
        The directory the spec's paths are relative to (default: the working directory).
    progress : callable, optional
        ``progress(done, total)``, told how many members are checked
        (:func:`~rehab_ilc.studies.spec.check_members`).

    Returns
    -------
    PreparedStudy
        The study resolved: its base config (``simulation.keep_trials = "none"``), the members'
        plan and the resolved form.

    Raises
    ------
    StudyError
        :class:`~rehab_ilc.studies.spec.StudyError` naming the member and the field on the first
        member's config that is not valid (or the base config's field).
    """
    base = resolve_base(spec.base, Path(root))
    base["simulation"]["keep_trials"] = "none"  # a study keeps metrics, not time series
    plan = plan_members(spec.grid, spec.population, spec.seeds, base=base)
    check_members(base, plan, INVARIANT, progress)
    resolved = {"study": spec.model_dump(mode="json", by_alias=True, exclude_none=True), "base_config": base}
    return PreparedStudy(spec, base, plan, resolved)


def load_study(path: str | os.PathLike[str], progress=None) -> PreparedStudy:
    """:func:`prepare_study` of the study file at ``path``.

    Parameters
    ----------
    path : path-like
        The study file (TOML); its paths are relative to its directory.
    progress : callable, optional
        ``progress(done, total)``, told how many members are checked.

    Returns
    -------
    PreparedStudy
        The study resolved and checked.

    Raises
    ------
    StudyError
        The file is missing or not valid TOML, or the study it holds is not valid.
    """
    path = Path(path)
    return prepare_study(parse_study(read_toml(path, "STUDY")), path.parent, progress)


def _refused_at_once(scheduler: str) -> None:
    """A TCP address where nothing listens is refused at once, where Dask's client would retry
    the connection for its whole timeout (20 s) before saying so."""
    import socket

    from distributed.comm.addressing import parse_address, parse_host_port

    protocol, location = parse_address(scheduler)
    if protocol != "tcp":
        return
    try:
        socket.create_connection(parse_host_port(location), timeout=5.0).close()
    except OSError as err:
        raise StudyError(f"--scheduler: no Dask scheduler answers at {scheduler} ({err})") from None


@contextlib.contextmanager
def _interrupts_ignored() -> Iterator[None]:
    """SIGINT ignored while the block starts processes, which keep ignoring it (an ignored
    signal stays ignored across ``exec``, and Python then installs no handler of its own): a
    Ctrl-C at the terminal reaches the whole process group, and the ``LocalCluster``'s
    workers would each die of it with a traceback, while the client stops them itself. Off
    the main thread (where no handler can be set) nothing changes."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


@contextlib.contextmanager
def dask_client(scheduler: str | None = None, workers: int | None = None) -> Iterator[Client]:
    """A Dask client: of a scheduler given by address, or of a ``LocalCluster`` started here
    of single-threaded worker processes, each with numba on one thread, stopped on exit.

    Parameters
    ----------
    scheduler : str, optional
        The scheduler's address (``tcp://HOST:PORT``); default a ``LocalCluster``. The client
        waits up to :data:`WORKER_WAIT` s for its first worker.
    workers : int, optional
        The ``LocalCluster``'s worker processes (default: one per core); unused with ``scheduler``.

    Yields
    ------
    distributed.Client
        The client, closed (and a local cluster stopped) when the block exits.

    Raises
    ------
    StudyError
        No scheduler answers at ``scheduler``, or no worker joins it in time.
    """
    from distributed import Client, LocalCluster

    if scheduler is not None:
        _refused_at_once(scheduler)
        try:
            client = Client(scheduler, timeout="20s")
        except OSError as err:
            raise StudyError(f"--scheduler: no Dask scheduler answers at {scheduler} ({err})") from None
        try:
            try:  # its workers may still be joining
                client.wait_for_workers(1, timeout=WORKER_WAIT)
            except TimeoutError:
                raise StudyError(
                    f"--scheduler: no worker joined the scheduler at {scheduler} within {WORKER_WAIT:g} s "
                    "(start one: dask worker ADDRESS)"
                ) from None
            yield client
        finally:
            client.close()
        return
    n = workers or os.cpu_count() or 1
    with _interrupts_ignored():  # by the workers it starts: a Ctrl-C is the client's to handle
        cluster = LocalCluster(
            n_workers=n,
            threads_per_worker=1,
            processes=True,
            dashboard_address="127.0.0.1:0",
            host="127.0.0.1",
            # the workers' own logs: at a Ctrl-C or the end, a worker whose scheduler closed
            # first logs its failed heartbeat as an error; what a chunk raises reaches the
            # client (and the command) as the chunk's error
            silence_logs=logging.CRITICAL,
            # a chunk runs on its worker's one thread: numba's prange would only oversubscribe
            env={"NUMBA_NUM_THREADS": "1"},
        )
    with cluster, Client(cluster) as client:
        yield client


def _warm_workers(client: Client, prepared: PreparedStudy, members: list[range]) -> None:
    """Every worker compiles (or loads) the kernels before its first chunk: one first, so that
    the others load what it wrote to numba's cache instead of all compiling at once."""
    addresses = list(client.scheduler_info()["workers"])
    sizes = sorted({len(m) for m in members})
    overrides = {s: prepared.chunk_overrides(range(s)) for s in sizes if s <= 2}
    if any(s >= 2 for s in sizes):
        overrides[2] = prepared.chunk_overrides(range(min(2, prepared.plan.size)))
    for batch in (addresses[:1], addresses[1:]):
        futures = [
            client.submit(warm, prepared.base, ov, workers=[a], allow_other_workers=False, pure=False)
            for a in batch
            for ov in overrides.values()
        ]
        client.gather(futures)


def run_study(
    study: PreparedStudy | str | os.PathLike[str],
    out: str | os.PathLike[str],
    scheduler: str | None = None,
    workers: int | None = None,
    progress: Progress | None = None,
    client: Client | None = None,
) -> StudyOutcome:
    """Run (or resume) a study into ``out``; returns a :class:`StudyOutcome`.

    A resume first verifies the store against the chunks' markers
    (:meth:`~rehab_ilc.studies.store.RunStore.verify`): the chunks it finds damaged are
    recomputed, and ``progress.damaged`` is told what it found, one line each.

    Parameters
    ----------
    study : PreparedStudy or path
        A study file's path, or :func:`prepare_study`'s result.
    out : path
        The run store's directory (``DIR``): new, empty, or holding this same study.
    scheduler : str, optional
        A Dask scheduler's address; default a ``LocalCluster`` started here.
    workers : int, optional
        The ``LocalCluster``'s worker processes (default: one per core).
    progress : Progress, optional
        Told the total, the store's damage and each chunk's members as they complete.
    client : distributed.Client, optional
        A client to use instead of starting one (``scheduler`` and ``workers`` are then unused).

    Returns
    -------
    StudyOutcome
        The members, the chunks run and skipped, the wall time (s), the control periods
        simulated, the dashboard's address and the chunks recomputed.

    Raises
    ------
    StudyError
        The study file or a member's config is not valid, or ``out`` holds another study or
        something that is not a study.
    """
    prepared = study if isinstance(study, PreparedStudy) else load_study(study)
    spec, plan = prepared.spec, prepared.plan
    store = RunStore.open(out, prepared.resolved, plan.size, spec.chunk)
    found = store.verify(plan, _attrs(prepared))  # before a marker is trusted
    done = found.done
    todo = [c for c in range(store.n_chunks) if c not in done]
    damage = _damage_lines(store, found)
    if damage and progress is not None:
        progress.damaged(damage)
    t0 = time.perf_counter()
    steps = 0
    dashboard = None
    if todo:
        ctx = contextlib.nullcontext(client) if client is not None else dask_client(scheduler, workers)
        with ctx as cl:
            dashboard = _dashboard(cl)
            n_workers = len(cl.scheduler_info()["workers"])
            if progress is not None:
                progress.start(plan.size, sum(len(store.chunk_members(c)) for c in done), dashboard, n_workers)
            steps = _run_chunks(cl, prepared, store, todo, progress)
    elif progress is not None:
        progress.start(plan.size, plan.size, None, 0)
    return StudyOutcome(
        Path(out),
        plan.size,
        store.n_chunks,
        len(todo),
        len(done),
        time.perf_counter() - t0,
        steps,
        dashboard,
        sorted(found.damaged),
        damage,
    )


def _damage_lines(store: RunStore, found: Verification) -> list[str]:
    """What :meth:`RunStore.verify` found, one line each: its repairs, then the damaged chunks
    (one line per chunk, or one for all the chunks of one reason when there are more than 3)."""
    lines = list(found.repaired)
    reasons: dict[str, list[int]] = {}
    for c, why in sorted(found.damaged.items()):
        reasons.setdefault(why, []).append(c)
    for why, chunks in reasons.items():
        if len(chunks) <= 3:
            for c in chunks:
                m = store.chunk_members(c)
                lines.append(f"chunk {c} (members {m.start}-{m.stop - 1}): {why}; recomputing it")
        else:
            lines.append(f"{len(chunks)} chunks ({_spans(chunks)}): {why}; recomputing them")
    return lines


def _spans(values: list[int]) -> str:
    """Sorted integers as spans: ``0-3, 7, 9-10``."""
    out: list[str] = []
    start = prev = values[0]
    for v in [*values[1:], None]:
        if v is not None and v == prev + 1:
            prev = v
            continue
        out.append(f"{start}-{prev}" if prev > start else str(start))
        if v is not None:
            start = prev = v
    return ", ".join(out)


def _dashboard(client: Client) -> str | None:
    """The dashboard's address, when the scheduler serves one."""
    if "dashboard" not in client.scheduler_info().get("services", {}):
        return None
    try:
        return str(client.dashboard_link)
    except (AttributeError, KeyError):
        return None


def _run_chunks(client: Client, prepared: PreparedStudy, store: RunStore, todo: list[int], progress) -> int:
    from distributed import as_completed

    members = [store.chunk_members(c) for c in todo]
    _warm_workers(client, prepared, members)
    # the base config (a few kB) goes in every task rather than scattered once: the scheduler
    # counts scattered data as lost, and fails the tasks needing it, when a worker holding it dies
    base = prepared.base
    overrides = [prepared.chunk_overrides(m) for m in members]
    # every member stability-checked up front, on the workers, before any member runs
    checked = client.gather([client.submit(check_chunk, base, ov, pure=False) for ov in overrides])
    refused = [
        (m.start + i, r) for m, rs in zip(members, checked, strict=True) for i, r in enumerate(rs) if isinstance(r, str)
    ]
    if progress is not None:
        first = f"member {refused[0][0]}: {refused[0][1]}" if refused else None
        progress.checked(sum(len(m) for m in members), len(refused), first)
    futures = [
        client.submit(run_chunk, base, ov, c, m.start, ch, pure=False)
        for c, m, ov, ch in zip(todo, members, overrides, checked, strict=True)
    ]
    steps = 0
    try:
        for future in as_completed(futures):
            res = future.result()
            if not store.exists():
                store.create(prepared.plan, res, _attrs(prepared))
            store.write(res)
            steps += res.steps
            future.release()
            if progress is not None:
                progress.advance(res.size)
    except BaseException:
        client.cancel(futures)
        raise
    return steps


def _attrs(prepared: PreparedStudy) -> dict:
    import importlib.metadata as md

    return {
        "trials": prepared.trials,
        "study": prepared.resolved["study"],
        "base_config": prepared.base,
        "varied": {key: origin for key, origin in prepared.plan.keys_from.items()},
        "grid": prepared.spec.grid,
        "rehab_ilc": md.version("rehab_ilc"),
        "python": sys.version.split()[0],
    }
