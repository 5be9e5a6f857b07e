"""Many independent sessions in one call, on every core.

``simulate_batch(configs)`` runs each config's session exactly as
:func:`rehab_ilc.simulation.session.simulate` would — the same :class:`Member` sets it up and
the same compiled session step (:func:`rehab_ilc.simulation.kernel.session_trials`: random
inputs, trial, metrics, learning) runs it — but the members run side by side, each whole
session on one thread (:func:`rehab_ilc.simulation.kernel.run_sessions`), in chunks so that
memory stays bounded. Members may differ in everything (arm, patient, gains, controller,
seed) except the time grid, the number of trials and the regressor, which fix the shape of
the buffers; a member that diverges stops, the others go on. By default no time series is
kept (``simulation.keep_trials = "none"`` for every member unless ``keep`` says otherwise);
per-trial metrics are kept for every member.

``simulate_batch(base, vary={key: values})`` takes one config and the values that vary: each
distinct combination of the non-seed values is validated and set up once, for all the members
that share it, so that a batch's Python stays a small share of its time.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ..analysis.metric_kernels import N_SUMMARY
from ..control.learning_kernels import QF_NONE, QFilter
from ..io.config import ConfigError
from ..numerics.lists import typed_list
from ..numerics.random import N_RNG_STATE, pcg64_states
from .build import patient_params
from .kernel import (
    FORCE_STOP,
    OK,
    BatchBlock,
    BatchInputs,
    BatchOut,
    Learned,
    MemberInputs,
    MemberModels,
    MemberOut,
    SessionTables,
    Stepping,
    TrialBlock,
    TrialOut,
    run_sessions,
    session_trials,
)
from .member import Member, Setup
from .result import SessionResult, TrialLog, keep_trial

if TYPE_CHECKING:
    import xarray as xr

    from ..io.config import Config


@dataclass
class BatchResult:
    """One :class:`SessionResult` per member, in the order of the configs."""

    sessions: list[SessionResult]
    control_steps: int  # control periods simulated, over all members and trials

    @property
    def metrics(self) -> xr.Dataset:
        """Every per-trial metric of every member as an xarray Dataset.

        Returns
        -------
        xarray.Dataset
            The metrics on ``member`` x ``k`` (x ``joint`` or ``axis``), NaN where a member has
            no such trial (it diverged or stopped); the parameters that differ between members
            are coordinates on ``member``, named by their dotted keys (``arm.masses``,
            ``noise.seed``, ...), with ``status`` the reason each ended.
        """
        from .datasets import batch_metrics_dataset

        ds = batch_metrics_dataset(self.sessions)
        for key, values in _varied(self.sessions).items():
            ds = ds.assign_coords({key: ("member", values)})
        ds = ds.assign_coords(status=("member", [("diverged" if s.diverged else "ok") for s in self.sessions]))
        return ds

    def metric(self, name: str, k: int = -1) -> np.ndarray:
        """``name`` of trial ``k`` for every member.

        Parameters
        ----------
        name : str
            The metric, a key of :attr:`SessionResult.iterations` (``rms_error``, ...).
        k : int, optional
            The trial, 1-based; -1: each member's last completed.

        Returns
        -------
        numpy.ndarray
            One row per member, in order: the metric's value (per joint for a metric of two
            values), NaN (2,) for a member without that trial.
        """
        rows = []
        for s in self.sessions:
            its = s.iterations
            it = (its[-1] if its else None) if k == -1 else next((i for i in its if i["k"] == k), None)
            rows.append(np.full(2, np.nan) if it is None else np.asarray(it[name], float))
        return np.array(rows)


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for key, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = v
    return out


def _varied(sessions) -> dict:
    """The dotted config keys whose values differ between the sessions, with each session's
    value (a list of two is shown as an object array of lists)."""
    # section by section, each distinct section object once (a batch given one config and
    # vary= shares every section but the varied ones between its members)
    memo: dict[int, tuple[Any, dict]] = {}

    def flat(cfg) -> dict:
        out: dict = {}
        for name in type(cfg).model_fields:
            section = getattr(cfg, name)
            hit = memo.get(id(section))
            if hit is None:
                dump = section.model_dump(mode="json") if hasattr(section, "model_dump") else section
                hit = memo[id(section)] = (section, _flat(dump, f"{name}.") if isinstance(dump, dict) else {name: dump})
            out.update(hit[1])
        return out

    flats = [flat(s.config) for s in sessions]
    out = {}
    for key in flats[0] if flats else ():
        values = [f.get(key) for f in flats]
        if any(v != values[0] for v in values):
            arr = np.empty(len(values), dtype=object) if isinstance(values[0], list) else None
            if arr is not None:
                arr[:] = [tuple(v) if isinstance(v, list) else v for v in values]
            out[key] = arr if arr is not None else np.array(values)
    return out


def _same(configs, path: str):
    from ..io.config import ConfigError

    section, key = path.split(".")
    values = {getattr(getattr(c, section), key) for c in configs}
    if len(values) > 1:
        raise ConfigError(
            f"{path}: every member of a batch needs the same value (it fixes the shape of the batch's buffers), "
            f"got {sorted(values)}: run one batch per value"
        )


# the keys that fix the shape of a batch's buffers: equal for every member
_SHAPE_KEYS = ("simulation.dt", "simulation.iterations", "trajectory.duration", "controller.regressor")
# at most this many members' buffers at once by default (fewer when the memory budget says so)
_CHUNK = 1024


def simulate_batch(
    configs: Iterable[Config] | Config,
    keep: str | int | None = None,
    chunk: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    *,
    vary: Mapping[str, Sequence[Any]] | None = None,
) -> BatchResult:
    """Run many sessions in parallel: one per config, or one base config with ``vary``.

    Parameters
    ----------
    configs : iterable of Config, or Config
        The members' validated :class:`~rehab_ilc.io.config.Config`; with ``vary``, the one
        base config every member starts from.
    keep : str or int, optional
        ``simulation.keep_trials`` for every member (default ``"none"``: metrics only).
    chunk : int, optional
        Members whose buffers are in memory at once (default: up to 1024, as many as a
        quarter of the memory budget holds).
    progress : callable, optional
        ``progress(done, total)`` after each chunk.
    vary : mapping of str to sequence, optional
        Dotted config keys, each with one value per member (all of one length B): member
        ``i`` runs ``configs.replace(**{key: values[i] for key, values in vary.items()})``.
        Each distinct combination of values besides ``noise.seed`` is validated once, and the
        members that share it share their set-up, so thousands of members cost little Python:
        ``simulate_batch(cfg, vary={"noise.seed": range(1000)})``.

    Returns
    -------
    BatchResult
        One :class:`SessionResult` per member, in order.
    """
    keep = _keep_value(keep)
    kept_sim: dict[bytes, Any] = {}  # one copy of each distinct simulation section
    if vary is not None:
        from ..io.config import Config as ConfigType

        if not isinstance(configs, ConfigType):
            raise TypeError("simulate_batch: with vary, pass one base Config (not a list of configs)")
        fixed = [key for key in vary if key in _SHAPE_KEYS]
        if fixed:
            from ..io.config import ConfigError

            raise ConfigError(
                f"vary: {fixed[0]}: cannot vary within a batch (it fixes the shape of the batch's buffers, as "
                f"{', '.join(k for k in _SHAPE_KEYS if k != fixed[0])} do): run one batch per value"
            )
        groups, group_of, seeds = _resolve_vary(configs, vary)
        groups = [_keeping(c, keep, kept_sim) for c in groups]
        count = len(group_of)
    else:
        groups = [_keeping(c, keep, kept_sim) for c in configs]  # type: ignore[union-attr]
        group_of, seeds, count = None, None, len(groups)
    if not count:
        return BatchResult([], 0)
    for cfg in groups:  # before any member is built
        refuse_imu(cfg)
    for path in _SHAPE_KEYS:
        _same(groups, path)
    chunk = _chunk_size(groups, count, chunk)
    _check_chunk_memory(groups, chunk)
    return _simulate_batch(groups, group_of, seeds, chunk, progress)


def _keep_value(keep):
    from ..io.config import ConfigError, SimulationConfig

    keep = "none" if keep is None else keep
    try:  # validated as the config key it stands for (model_copy alone would not)
        return SimulationConfig.model_validate({"keep_trials": keep}).keep_trials
    except ValueError:
        raise ConfigError(
            f"keep: one of 'all', 'none', 'ends' or an integer >= 1 (simulation.keep_trials), got {keep!r}"
        ) from None


def _keeping(c, keep, kept_sim: dict):
    """``c`` with ``simulation.keep_trials = keep`` (the new simulation section shared
    through ``kept_sim`` by configs whose sections are equal)."""
    if c.simulation.keep_trials == keep:
        return c
    sim = c.simulation
    key = sim.__pydantic_serializer__.to_json(sim)
    new = kept_sim.get(key)
    if new is None:
        new = kept_sim[key] = sim.model_copy(update={"keep_trials": keep})
    return c.model_copy(update={"simulation": new})


def _plain(value):
    """A value as plain Python data (numpy arrays and scalars to lists and numbers)."""
    if isinstance(value, (np.ndarray, np.generic)):
        return value.tolist()
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def _hashable(value):
    return tuple(_hashable(v) for v in value) if isinstance(value, list) else value


def _column(values: list) -> tuple[list, list]:
    """One varied key's values as plain data and as hashable keys (numbers and vectors of
    numbers through numpy at once, anything else value by value)."""
    try:
        arr = np.asarray(values)
    except ValueError:  # ragged
        arr = None
    if arr is not None and arr.dtype.kind in "biuf" and arr.ndim in (1, 2):
        plain = arr.tolist()
        return plain, plain if arr.ndim == 1 else [tuple(row) for row in plain]
    plain = _plain(values)
    return plain, [_hashable(v) for v in plain]


def _resolve_vary(base: Config, vary: Mapping[str, Sequence[Any]]) -> tuple[list[Config], np.ndarray, list[int] | None]:
    """``vary`` resolved: the distinct configs (``base`` with each distinct combination of the
    values besides ``noise.seed``, validated once each), each member's row among them, and
    each member's seed (None when ``noise.seed`` does not vary)."""
    from pydantic import TypeAdapter, ValidationError

    from ..io.config import ConfigError, NoiseConfig

    columns = {key: list(values) for key, values in vary.items()}
    lengths = {key: len(values) for key, values in columns.items()}
    if len(set(lengths.values())) > 1:
        raise ConfigError(f"vary: every key needs one value per member, the same number, got {lengths}")
    count = next(iter(lengths.values()), 0)
    seeds = None
    if "noise.seed" in columns:
        raw = _plain(columns.pop("noise.seed"))
        seed_of = TypeAdapter(NoiseConfig.model_fields["seed"].rebuild_annotation())  # the field's constraints
        seeds = []
        for at, value in enumerate(raw):
            try:
                seeds.append(seed_of.validate_python(value))
            except ValidationError as err:
                msg = err.errors()[0]["msg"].lower()
                raise ConfigError(f"noise.seed: {msg} (member {at}), got {value!r}") from None
    keys = list(columns)
    plain, hashed = {}, []
    for key, values in columns.items():
        plain[key], h = _column(values)
        hashed.append(h)
    rows: dict[tuple, int] = {}
    groups: list[Config] = []
    group_of = np.empty(count, dtype=np.int64)
    for i, combo in enumerate(zip(*hashed, strict=True) if hashed else [()] * count):
        g = rows.get(combo)
        if g is None:
            g = rows[combo] = len(groups)
            try:
                groups.append(base.replace(**{key: plain[key][i] for key in keys}) if keys else base)
            except ConfigError as err:
                raise ConfigError(f"{err} (vary, member {i})") from None
        group_of[i] = g
    return groups, group_of, seeds


def _chunk_size(configs, count: int, chunk: int | None) -> int:
    """``chunk``, or by default as many members as a quarter of the memory budget holds (each
    kind of member against its own budget; at least one, at most :data:`_CHUNK`), never more
    than the batch."""
    if chunk is not None:
        return min(int(chunk), count)
    from .memory import memory_budget, session_memory

    kinds: dict[tuple, Any] = {}
    for c in configs:  # one per kind of member: what sets the columns besides the grid, and the budget
        kinds.setdefault((c.patient.enabled, c.actuator.kind, c.simulation.max_memory), c)
    fits = _CHUNK
    for c in kinds.values():
        budget = memory_budget(c)
        if budget is not None:
            fits = min(fits, max(1, budget // (4 * session_memory(c))))
    return int(min(fits, count))


def _check_chunk_memory(configs, chunk: int) -> None:
    """Refuse (:class:`~rehab_ilc.io.config.ConfigError`) a batch whose chunk of members,
    held at once, would need more than the memory budget; checked on the member that needs
    the most (they share the time grid and the number of trials, not patient or muscles)."""
    from .memory import check_memory, session_memory

    largest: dict[tuple[bool, str], Any] = {}
    for c in configs:  # one estimate per kind of member: what sets the columns besides the grid
        largest.setdefault((c.patient.enabled, c.actuator.kind), c)
    worst = max(largest.values(), key=session_memory)
    check_memory(worst, sessions=min(chunk, len(configs)))


def _simulate_batch(groups, group_of, seeds, chunk, progress) -> BatchResult:
    """The batch's members chunk by chunk: one per config of ``groups``, or (``group_of``)
    member ``i`` from ``groups[group_of[i]]`` with the seed ``seeds[i]``, set up as the first
    member of its group was (:class:`Member`'s ``derived``)."""
    sessions: list[SessionResult] = []
    steps = 0
    setup = Setup()  # what members with equal sections share, for this batch
    count = len(groups) if group_of is None else len(group_of)
    shared: list[dict | None] = [None] * len(groups)
    for start in range(0, count, chunk):
        stop = min(count, start + chunk)
        if group_of is None:
            members = [Member(c, setup) for c in groups[start:stop]]
        else:
            members = []
            for i in range(start, stop):
                g = int(group_of[i])
                cfg = groups[g] if seeds is None else _with_seed(groups[g], seeds[i])
                mem = Member(cfg, setup, derived=shared[g])
                shared[g] = mem.derived
                members.append(mem)
        steps += run_members(members)
        sessions.extend(m.result for m in members)
        if progress:
            progress(len(sessions), count)
    return BatchResult(sessions, steps)


def _with_seed(cfg, seed: int):
    """``cfg`` with ``noise.seed = seed``, an int already validated as that key."""
    return cfg.model_copy(update={"noise": cfg.noise.model_copy(update={"seed": seed})})


def _groups(members):
    """The members set up alike (one shared ``derived``), as the first member of each group and
    each member's group."""
    rows: dict[int, int] = {}
    protos, index = [], np.empty(len(members), dtype=np.int64)
    for b, mem in enumerate(members):
        r = rows.get(id(mem.derived))
        if r is None:
            r = rows[id(mem.derived)] = len(protos)
            protos.append(mem)
        index[b] = r
    return protos, index


def _distinct(protos, get, group_of):
    """The distinct objects ``get(proto)`` of the groups' first members (members built from
    equal config sections hold the very same ones: their Setup), and each member's row among
    them (through its group, ``group_of``)."""
    rows, table, index = {}, [], np.empty(len(protos), dtype=np.int64)
    for g, mem in enumerate(protos):
        a = get(mem)
        r = rows.get(id(a))
        if r is None:
            r = rows[id(a)] = len(table)
            table.append(a)
        index[g] = r
    return table, index[group_of]


def _stack(arrays):
    return np.ascontiguousarray(np.stack(arrays))


# per-trial patients and kept logs are made for at most this many bytes of a block of trials
# (the rest of a session's trials come in further blocks)
_BLOCK_BYTES = 64 * 2**20


@dataclass
class _Run:
    """What :func:`run_members` packs once for all its blocks of trials: the members, the
    shapes (N+1 samples, m theta entries, the trials of a session), the learning state of
    every member (updated in place by the session step), the session step's arguments
    (``(models, inputs)`` of one member, ``(tables, inputs)`` of several), the members'
    generator states (several only) and where a diverging member's draws are written."""

    members: list[Member]
    n: int
    m: int
    iterations: int
    k_start: int
    u_ff: np.ndarray  # (B, N+1, 2)
    theta_prev: np.ndarray  # (B, N+1, m)
    keeps: list  # each member's simulation.keep_trials
    per_trial_patient: np.ndarray  # (B,) bool
    args: tuple
    rngs: np.ndarray | None  # (B, N_RNG_STATE), several members only
    out_noise: np.ndarray  # (B, 4, N+1, 2), written only for a member that diverges


@dataclass
class _Block:
    """One block of trials ``k_first .. k_first + nk - 1`` of every member: its per-trial
    patients, the slots of the trials it keeps and their logs, and what the session step
    returns (per member and trial, the summary vector and ``(status, i, joint)``, -1: not run)."""

    k_first: int
    nk: int
    patients: np.ndarray  # (B, nk or 1, 8)
    keep_slot: np.ndarray  # (B, nk) int, -1: not kept
    kept: TrialOut
    kept_u_ff: np.ndarray
    summary: np.ndarray  # (B, nk, N_SUMMARY)
    status: np.ndarray  # (B, nk, 3)
    was_active: np.ndarray  # (B,) bool, the members that ran the block


def refuse_imu(cfg) -> None:
    """Refuse a configuration whose angles come from IMUs: their fusion (``imufusion``) runs in
    Python at every sample, outside the compiled trials of a session, a batch or a study.

    Parameters
    ----------
    cfg : Config
        The configuration.

    Raises
    ------
    ConfigError
        ``imu.enabled`` is true, with where such a session runs.
    """
    if cfg.imu.enabled:
        raise ConfigError(
            "imu.enabled: IMU angles are fused by imufusion in Python at every sample, outside the compiled "
            "trials of simulate, batches and studies: run the session through the real-time loop "
            "(rehab-ilc simulate does; in Python, rehab_ilc.realtime.loop.simulate_loop(cfg))"
        )


def run_members(
    members: list[Member],
    progress: Callable[[int, dict | None], None] | None = None,
    stop: Callable[[], bool] | None = None,
) -> int:
    """Every member's session (the rest of it, from the trial after its last) through the
    compiled session step, :func:`~rehab_ilc.simulation.kernel.session_trials`: one member
    directly, several side by side in :func:`~rehab_ilc.simulation.kernel.run_sessions`. The
    members' results receive each trial's metrics and the logs their ``keep_trials`` keeps;
    a ``stop`` leaves the members the trials they completed. Members share the time grid, the
    number of trials and the regressor.

    Packed once (:func:`_pack`), then block by block of trials (:func:`_block_size`): the
    block's arrays (:func:`_block`), the session step (:func:`_run_block`), the members'
    records (:func:`_unpack`); at the end each member keeps its learning state (:func:`_finish`).

    Parameters
    ----------
    members : list of Member
        The sessions to run (or to go on with), each at the same trial.
    progress : callable, optional
        ``progress(k, metrics)`` after each trial of a single member (metrics None for a
        diverged trial); with several members, after each block of trials, for each member's
        trial of it in turn.
    stop : callable, optional
        ``stop()``, asked before each trial of a single member (before each block of trials of
        several); True ends the sessions there.

    Returns
    -------
    int
        The control periods simulated, over all members and trials.

    Raises
    ------
    ValueError
        The members have not run the same number of trials.
    ConfigError
        A member measures its angles with IMUs (:func:`refuse_imu`).
    """
    for mem in members:
        refuse_imu(mem.cfg)
    run = _pack(members)
    block = _block_size(run, one_by_one=(progress is not None or stop is not None) and len(members) == 1)
    active = np.array([not mem.done for mem in members])
    steps = 0
    for k_first in range(run.k_start, run.iterations + 1, block):
        if not active.any() or (stop is not None and stop()):
            break
        blk = _block(run, active, k_first, min(block, run.iterations - k_first + 1))
        _run_block(run, blk, active)
        st = blk.status[..., 0]
        steps += int(np.sum(blk.status[..., 1] + 1, where=st >= 0))
        _unpack(run, blk, progress)
    _finish(run)
    return steps


def _pack(members: list[Member]) -> _Run:
    """The members' learning state as one array each and the session step's arguments."""
    B, n, m = len(members), members[0].n, members[0].m
    k_next = np.array([len(mem.result.iterations) + 1 for mem in members])
    if np.any(k_next != k_next[0]):
        raise ValueError("run_members: the members must have run the same number of trials")
    if all(mem.fresh for mem in members):  # as they come from a new batch: zeros, in one block
        u_ff, theta_prev = np.zeros((B, n, 2)), np.zeros((B, n, m))
    else:
        u_ff = _stack([mem.u_ff for mem in members])
        theta_prev = _stack([mem.theta_prev for mem in members])
    args: tuple
    if B == 1:
        args, rngs = _pack_one(members[0]), None
    else:
        tables, inputs, rngs = _pack_many(members)
        args = (tables, inputs)
    return _Run(
        members,
        n,
        m,
        members[0].cfg.simulation.iterations,
        int(k_next[0]),
        u_ff,
        theta_prev,
        [mem.cfg.simulation.keep_trials for mem in members],
        np.array([mem.cfg.patient.enabled for mem in members]),
        args,
        rngs,
        np.empty((B, 4, n, 2)),  # its pages touched only for a member that diverges
    )


def _pack_one(mem: Member) -> tuple[MemberModels, MemberInputs]:
    """A single member's models and inputs, as :func:`session_trials` takes them."""
    sim = mem.cfg.simulation
    models = MemberModels(mem.plant, mem.sensors, mem.ctrl, mem.summary_constants, mem.learning_constants())
    inputs = MemberInputs(
        Stepping(mem.dt, sim.substeps, sim.max_error), mem.x0, mem.compiled_exercise(), mem.rng, mem.noise_plan()
    )
    return models, inputs


def _pack_many(members: list[Member]) -> tuple[SessionTables, BatchInputs, np.ndarray]:
    """Several members' tables, inputs and generator states, as :func:`run_sessions` takes them.

    Members set up alike (one ``derived``: equal configs but for the seed) share every row,
    made once per such group; what members share is passed once, with each member's row
    (typed lists cost ~10 us an item to fill from Python)."""
    protos, group_of = _groups(members)
    plants, plant_of = _distinct(protos, lambda mm: mm.plant, group_of)
    sensors, sensors_of = _distinct(protos, lambda mm: mm.sensors, group_of)
    ctrls, ctrl_of = _distinct(protos, lambda mm: mm.ctrl, group_of)
    summaries, summary_of = _distinct(protos, lambda mm: mm.summary_constants, group_of)
    learnings, learning_of = _distinct(protos, lambda mm: mm.learning_constants(), group_of)
    if any(lc.q_filter is None for lc in learnings) and any(lc.q_filter is not None for lc in learnings):
        # one type for the typed list: a filter that passes everything for those without
        z, e = np.zeros(1), np.zeros((0, 0))
        learnings = [
            lc if lc.q_filter is not None else lc._replace(q_filter=QFilter(QF_NONE, z, z, z, 0, e, e))
            for lc in learnings
        ]
    exercises, exercise_of = _distinct(protos, lambda mm: mm.compiled_exercise(), group_of)
    tables = SessionTables(
        typed_list(plants),
        plant_of,
        typed_list(sensors),
        sensors_of,
        typed_list(ctrls),
        ctrl_of,
        typed_list(summaries),
        summary_of,
        typed_list(learnings),
        learning_of,
        typed_list(exercises),
        exercise_of,
    )
    plans = [mem.noise_plan() for mem in protos]
    # the members' random streams as one array (numba unboxes a numpy Generator object
    # through ctypes, tens of microseconds each); fresh ones seeded at once
    B = len(members)
    rngs = np.empty((B, N_RNG_STATE), dtype=np.uint64)
    fresh = [b for b, mem in enumerate(members) if not mem.rng_started]
    if fresh:
        rngs[fresh] = pcg64_states([members[b].cfg.noise.seed for b in fresh])
    if len(fresh) < B:
        for b, mem in enumerate(members):
            if mem.rng_started:
                rngs[b] = mem.rng

    def per_group(get, dtype=float):
        return np.array([get(mem) for mem in protos], dtype=dtype)[group_of]

    inputs = BatchInputs(
        members[0].dt,
        per_group(lambda mm: mm.cfg.simulation.substeps, np.int64),
        per_group(lambda mm: mm.cfg.simulation.max_error),
        _stack([mem.x0 for mem in protos])[group_of],
        rngs,
        _stack([p.use for p in plans])[group_of],
        _stack([p.scale for p in plans])[group_of],
        np.array([p.nonrep_a for p in plans])[group_of],
        _stack([p.nonrep_std for p in plans])[group_of],
    )
    return tables, inputs, rngs


def _block_size(run: _Run, one_by_one: bool) -> int:
    """Trials per block: one when each trial is reported or may be the last (a progress or a
    stop of a single member), else as many as :data:`_BLOCK_BYTES` of per-trial patients and
    kept logs hold."""
    if one_by_one:
        return 1
    iterations = run.iterations
    kept_share = max(
        sum(keep_trial(kp, k, iterations) for k in range(1, iterations + 1)) / iterations for kp in set(run.keeps)
    )
    per_trial = len(run.members) * (64 + kept_share * 8 * run.n * (40 + run.m))  # a kept trial's logs
    return max(1, min(iterations, int(_BLOCK_BYTES // per_trial)))


def _block(run: _Run, active: np.ndarray, k_first: int, nk: int) -> _Block:
    """The arrays of a block of ``nk`` trials from ``k_first``: each active member's patient of
    each trial, the slots of the trials kept and the buffers they are written to."""
    B, n = len(run.members), run.n
    patients = np.zeros((B, nk if run.per_trial_patient.any() else 1, 8))
    for b, mem in enumerate(run.members):
        if active[b] and run.per_trial_patient[b]:
            for kk in range(nk):
                patients[b, kk] = patient_params(mem.cfg, mem.factors[k_first + kk - 1])
    keep_slot = np.full((B, nk), -1, dtype=np.int64)
    slots = 0
    kept_ks = {kp: [kk for kk in range(nk) if keep_trial(kp, k_first + kk, run.iterations)] for kp in set(run.keeps)}
    for b in range(B):
        if active[b]:
            for kk in kept_ks[run.keeps[b]]:
                keep_slot[b, kk] = slots
                slots += 1
    shapes = TrialLog.empty(0, run.m, np.zeros((0, 2)), 1.0)  # the shapes of a trial's logs
    kept = TrialOut(*(np.empty((slots, n, *getattr(shapes, name).shape[1:])) for name in TrialLog._BUFFERS))
    return _Block(
        k_first,
        nk,
        patients,
        keep_slot,
        kept,
        np.empty((slots, n, 2)),
        np.full((B, nk, N_SUMMARY), np.nan),
        np.full((B, nk, 3), -1, dtype=np.int64),
        active.copy(),
    )


def _run_block(run: _Run, blk: _Block, active: np.ndarray) -> None:
    """The block through the session step; ``active`` cleared for the members that ended."""
    if len(run.members) == 1:
        models, inputs = run.args
        active[0] = session_trials(
            models,
            inputs,
            TrialBlock(blk.k_first, run.iterations, blk.patients[0], bool(run.per_trial_patient[0]), blk.keep_slot[0]),
            Learned(run.u_ff[0], run.theta_prev[0]),
            MemberOut(blk.summary[0], blk.status[0], run.out_noise[0], blk.kept, blk.kept_u_ff),
        )
    else:
        tables, inputs = run.args
        run_sessions(
            tables,
            inputs,
            BatchBlock(active, blk.k_first, run.iterations, blk.patients, run.per_trial_patient, blk.keep_slot),
            Learned(run.u_ff, run.theta_prev),
            BatchOut(blk.summary, blk.status, run.out_noise, blk.kept, blk.kept_u_ff),
        )


def _unpack(run: _Run, blk: _Block, progress: Callable[[int, dict | None], None] | None) -> None:
    """The block's trials into the members' results. The members with a trial to log (kept, or
    diverged: run again for its log) or a progress to report go trial by trial
    (:func:`_record_one_by_one`); the others' summaries go in at once."""
    st = blk.status[..., 0]
    by_trial = (
        np.ones(len(run.members), dtype=bool)
        if progress is not None
        else ((blk.keep_slot >= 0) | ((st >= 0) & (st != OK) & (st != FORCE_STOP))).any(axis=1)
    )
    ran = (st >= 0).sum(axis=1).tolist()
    for b, mem in enumerate(run.members):
        if not blk.was_active[b]:
            continue
        if by_trial[b]:
            _record_one_by_one(run, blk, b, progress)
        else:
            mem.record_trials(blk.k_first, ran[b], blk.status[b], blk.summary[b])


def _record_one_by_one(run: _Run, blk: _Block, b: int, progress: Callable[[int, dict | None], None] | None) -> None:
    """Member ``b``'s trials of the block, one by one: the log of a kept trial, the log of a
    diverged one (run again with the same inputs), the metrics, the progress."""
    mem = run.members[b]
    # as plain ints and floats: read element by element, numpy scalars cost more
    statuses, summaries, slots = blk.status[b].tolist(), blk.summary[b].tolist(), blk.keep_slot[b].tolist()
    for kk in range(blk.nk):
        st_k, i_stop, j_stop = statuses[kk]
        if st_k < 0:
            break
        k = blk.k_first + kk
        slot = slots[kk]
        if slot >= 0:
            mem.result.trials.append(
                TrialLog(
                    **{name: arr[slot] for name, arr in zip(TrialLog._BUFFERS, blk.kept, strict=False)},
                    u_ff=blk.kept_u_ff[slot],
                    stiffness_factor=float(mem.factors[k - 1]),
                    k=k,
                )
            )
        elif st_k not in (OK, FORCE_STOP):
            names = ("q", "qd", "nonrep", "f")
            mem.result.trials.append(
                _rerun(
                    mem,
                    k,
                    {names[c]: run.out_noise[b, c] for c in range(4)},
                    blk.patients[b, kk] if run.per_trial_patient[b] else None,
                    Learned(run.u_ff[b], run.theta_prev[b]),
                )
            )
        metrics = mem.record(k, st_k, i_stop, j_stop, summaries[kk], defer=progress is None)
        if progress is not None:
            progress(k, metrics)


def _finish(run: _Run) -> None:
    """Each member keeps its learning state (views: the members are dropped with the chunk, the
    batch's arrays with them) and its generator state."""
    for b, mem in enumerate(run.members):
        if not mem.has_theta:
            for log in mem.result.trials:
                log.theta = np.zeros((run.n, 0))
        mem.u_ff, mem.theta_prev = run.u_ff[b], run.theta_prev[b]
        if run.rngs is not None:
            mem.rng = run.rngs[b]


def _rerun(mem, k, noise, patient, learned):
    """Trial ``k`` of ``mem``, which diverged, through :func:`run_trial` with the random inputs
    and learning state it had, for its log."""
    from .build import float_tuple
    from .kernel import ExerciseSignals, Stepping, TrialNoise, run_trial

    plant = mem.plant if patient is None else mem.plant._replace(patient=float_tuple(patient))
    log = TrialLog.empty(mem.n, mem.m, learned.u_ff, float(mem.factors[k - 1]), k)
    sim = mem.cfg.simulation
    status = run_trial(
        plant,
        mem.sensors,
        mem.ctrl,
        Stepping(mem.dt, sim.substeps, sim.max_error),
        mem.x0,
        ExerciseSignals(mem.q_des, mem.qd_des, mem.f_des, mem.tau_rep + noise["nonrep"], mem.tau_vol),
        TrialNoise(noise["q"], noise["qd"], noise["f"]),
        learned,
        log.buffers(),
    )
    assert status[0] not in (OK, FORCE_STOP)
    return log
