"""Gain tuning over a population of arms and patients, with Optuna, on Dask.

``tune("TUNE.toml", "DIR")`` searches the controller keys of ``[search]`` for the gains that
minimise ``[objective]`` (default: the 90th percentile over the training population of each
member's worse joint's ``rms_error`` at the last trial; ``rms_impedance_residual`` for a law
that controls the impedance), subject to constraints that every member must meet: its gains
pass the stability check, it does not diverge, and its contact force stays under
``safety.max_contact_force``. A gain set that breaks a constraint is infeasible: Optuna's
TPE sampler (the default) is told so through its constraints; under CMA-ES (``sampler =
"cmaes"``) it scores :data:`PENALTY` plus its violations.

The first trial evaluates the base config's own gains (when they lie inside the search
ranges), so the history starts from them. Each trial runs the whole training population as
Dask tasks, ``budget.parallel`` trials at once (default: one per worker), told to the sampler
in rounds in trial order (``budget.order = "fixed"``: reproducible) or as they finish
(``"completion"``); Optuna's storage is SQLite in ``DIR/optuna.sqlite3``, so a killed tuning
resumes where it stopped (trials that were running are evaluated again under their numbers).
At the end it writes ``DIR/best.toml`` (a
complete config: ``rehab-ilc simulate DIR/best.toml`` runs it), validates the best gains
against the base's on a held-out population (``[validate]``: the training population's
distributions with another seed) as two studies in ``DIR/validation/{tuned,base}``, and
writes ``DIR/tune.json``.
"""

from __future__ import annotations

import contextlib
import copy
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .chunk import INVARIANT, ChunkResult, run_chunk
from .spec import (
    MemberPlan,
    PopulationSpec,
    StudyError,
    StudySpec,
    TuneSpec,
    check_members,
    check_members_memory,
    get_dotted,
    member_config,
    parse_tune,
    plan_members,
    read_toml,
    resolve_base,
    with_values,
)

if TYPE_CHECKING:
    from distributed import Client

STUDY_NAME = "rehab_ilc"
STORAGE = "optuna.sqlite3"
TUNE_FILE = "tune.toml"
# what every member must meet, each <= 0 when met (Evaluation.constraints, in this order)
CONSTRAINTS = ("members_refused", "members_diverged", "force_over_limit_N", "trials_cut_at_force_limit")
# the score of an infeasible gain set under a sampler without constraints (CMA-ES), plus its violations
PENALTY = 1e3


@dataclass(frozen=True)
class Param:
    """One searched parameter: ``name`` (``controller.kp[0]``, or the key itself for a scalar
    or a categorical), the config ``key``, its entry ``index`` (None for the whole key) and
    its Optuna distribution."""

    name: str
    key: str
    index: int | None
    distribution: Any
    json_choices: bool = False  # categorical values that are lists, given to Optuna as their JSON


@dataclass(frozen=True)
class PreparedTune:
    """A tuning resolved and checked: its spec, the base config's plain data as the user gave
    it and as the trials run it (metrics only), the training population's plan, the searched
    parameters and the resolved form ``tune.toml`` holds."""

    spec: TuneSpec
    user_base: dict
    base: dict
    plan: MemberPlan
    params: list[Param]
    resolved: dict
    metric: str
    trial: int

    def gains(self, values: dict[str, Any]) -> dict[str, Any]:
        """The config keys (dotted) of a trial's parameter values.

        Parameters
        ----------
        values : dict
            Parameter name (:attr:`Param.name`: ``controller.kp[0]``, or the key) -> the trial's
            value, as Optuna holds it (a categorical value that is a list as its JSON).

        Returns
        -------
        dict
            Dotted config key -> value, for a key searched entry by entry its whole list.
        """
        out: dict[str, Any] = {}
        for p in self.params:
            v = values[p.name]
            if p.index is None:
                out[p.key] = json.loads(v) if p.json_choices else v
            else:
                out.setdefault(p.key, list(_as_list(get_dotted(self.base, p.key), len(self._entries(p.key)))))
                out[p.key][p.index] = v
        return out

    def _entries(self, key: str) -> list[Param]:
        return [p for p in self.params if p.key == key and p.index is not None]

    def base_values(self) -> dict[str, Any] | None:
        """The base config's gains as parameter values, or None when one lies outside its range.

        Returns
        -------
        dict or None
            Parameter name -> the base's value (a categorical value that is a list as its JSON),
            to enqueue as the first trial; None when a value lies outside its range or choices.
        """
        out = {}
        for p in self.params:
            v = get_dotted(self.base, p.key)
            if p.index is not None:
                v = _as_list(v, len(self._entries(p.key)))[p.index]
            d = p.distribution
            if hasattr(d, "choices"):
                v = json.dumps(v) if isinstance(v, (list, dict)) else v
                if v not in d.choices:
                    return None
            elif not (d.low <= v <= d.high):
                return None
            out[p.name] = v
        return out


def _as_list(v, n: int) -> list:
    if isinstance(v, list):
        if len(v) != n:
            raise StudyError(f"search: the base's value has {len(v)} entries, the range {n}")
        return list(v)
    return [v] * n


def _params(spec: TuneSpec, base: dict) -> list[Param]:
    import optuna.distributions as od

    out = []
    for key, rng in spec.search.items():
        value = get_dotted(base, key)
        if value is None and rng.choice is None:
            raise StudyError(f'search."{key}": the base config has no value there to search around')
        if rng.choice is not None:
            encoded = [json.dumps(c) if isinstance(c, (list, dict)) else c for c in rng.choice]
            d = od.CategoricalDistribution(encoded)
            out.append(Param(key, key, None, d, any(isinstance(c, (list, dict)) for c in rng.choice)))
            continue
        low, high = np.asarray(rng.low, float), np.asarray(rng.high, float)
        shape = np.broadcast_shapes(low.shape, high.shape)
        if shape == () and isinstance(value, list):
            shape = (len(value),)
        if shape == ():
            out.append(Param(key, key, None, _dist(od, float(low), float(high), rng)))
            continue
        if not isinstance(value, list) or len(value) != shape[0]:
            n = len(value) if isinstance(value, list) else 1
            raise StudyError(f'search."{key}": the range has {shape[0]} entries, the base value {n}')
        lo, hi = np.broadcast_to(low, shape), np.broadcast_to(high, shape)
        for i in range(shape[0]):
            out.append(Param(f"{key}[{i}]", key, i, _dist(od, float(lo[i]), float(hi[i]), rng)))
    return out


def _dist(od, low, high, rng):
    if rng.integer:
        return od.IntDistribution(int(low), int(high), log=rng.log)
    return od.FloatDistribution(low, high, log=rng.log)


def prepare_tune(spec: TuneSpec, root: str | os.PathLike[str] = ".", progress=None) -> PreparedTune:
    """Resolve ``spec``, validate the training population's configs and the search space
    (:class:`StudyError` naming the field) before any work. The held-out population must fit
    the memory budget too (it runs at the end).

    Parameters
    ----------
    spec : TuneSpec
        The parsed tuning file.
    root : path-like, optional
        The directory the spec's paths are relative to (default: the working directory).
    progress : callable, optional
        ``progress(done, total)``, told how many members are checked.

    Returns
    -------
    PreparedTune
        The tuning resolved: base config, training plan, searched parameters, objective's
        metric and trial.

    Raises
    ------
    StudyError
        A member's config, the search space or ``objective.trial`` is not valid.
    """
    user_base = resolve_base(spec.base, Path(root))
    base = copy.deepcopy(user_base)
    base["simulation"]["keep_trials"] = "none"
    check_members_memory({}, _validation_population(spec), None, int(base["simulation"]["iterations"]))
    plan = plan_members({}, spec.population, base=base)
    for key in spec.search:
        if key in plan.values:
            raise StudyError(f'search."{key}": also varied by population.vary')
        if key in INVARIANT:
            raise StudyError(f'search."{key}": fixes the shape of a batch and cannot be searched')
    check_members(base, plan, INVARIANT, progress)
    params = _params(spec, base)
    obj = spec.objective
    from ..control.registry import get as get_law

    law = get_law(base["controller"]["kind"])
    metric = obj.metric or ("rms_impedance_residual" if law.reference is not None else "rms_error")
    K = int(base["simulation"]["iterations"])
    trial = obj.trial or K
    if trial > K:
        raise StudyError(f"objective.trial: at most simulation.iterations = {K}, got {trial}")
    resolved = {"tune": spec.model_dump(mode="json", by_alias=True, exclude_none=True), "base_config": user_base}
    prepared = PreparedTune(spec, user_base, base, plan, params, resolved, metric, trial)
    # a corner of the space, checked as a member config: a key the search cannot set is found now
    corner = {
        p.name: (p.distribution.choices[0] if hasattr(p.distribution, "choices") else p.distribution.low)
        for p in params
    }
    try:
        member_config(base, {**plan.overrides(0), **prepared.gains(corner)})
    except Exception as err:
        raise StudyError(f"search: {err}") from None
    return prepared


def load_tune(path: str | os.PathLike[str], progress=None) -> PreparedTune:
    """:func:`prepare_tune` of the tuning file at ``path``.

    Parameters
    ----------
    path : path-like
        The tuning file (TOML); its paths are relative to its directory.
    progress : callable, optional
        ``progress(done, total)``, told how many members are checked.

    Returns
    -------
    PreparedTune
        The tuning resolved and checked.

    Raises
    ------
    StudyError
        The file is missing or not valid TOML, or the tuning it holds is not valid.
    """
    path = Path(path)
    return prepare_tune(parse_tune(read_toml(path, "TUNE")), path.parent, progress)


def _validation_population(spec: TuneSpec) -> PopulationSpec:
    """The held-out population: the training population's distributions and memory budget,
    ``validate``'s size and seed."""
    v, p = spec.validate_, spec.population
    return PopulationSpec(size=v.size, seed=v.seed, vary=p.vary, max_memory=p.max_memory)


@dataclass
class Evaluation:
    """A gain set on a population: the objective's ``value`` (NaN if no member completed the
    trial), the ``constraints`` (each <= 0 when met: members refused, members diverged, the
    largest contact force over its limit in N) and what was counted."""

    value: float
    constraints: list[float]
    counts: dict[str, int] = field(default_factory=dict)
    max_force: float | None = None

    @property
    def feasible(self) -> bool:
        """Whether every constraint is met.

        Returns
        -------
        bool
            True when each of :attr:`constraints` is <= 0.
        """
        return all(c <= 0 for c in self.constraints)


def statistic(values: np.ndarray, name: str) -> float:
    """``p50``, ``p90``, ``mean`` or ``max`` of ``values``, NaN members counted as infinitely
    bad (a member without the trial cannot be better than one with it).

    Parameters
    ----------
    values : numpy.ndarray
        (N,) one value per member, NaN for a member without it.
    name : str
        The statistic: ``"p50"``, ``"p90"``, ``"mean"`` or ``"max"``.

    Returns
    -------
    float
        The statistic (inf when a NaN member weighs in it), NaN when ``values`` is empty.
    """
    v = np.where(np.isfinite(values), values, np.inf)
    if v.size == 0:
        return float("nan")
    if name == "mean":
        return float(np.mean(v))
    if name == "max":
        return float(np.max(v))
    q = {"p50": 50, "p90": 90}[name]
    return float(np.percentile(v, q, method="higher" if np.isinf(v).any() else "linear"))


def member_values(res: ChunkResult, metric: str, trial: int, joints: str = "max") -> np.ndarray:
    """Each member's ``metric`` at ``trial``, its joints reduced by ``joints``.

    Parameters
    ----------
    res : ChunkResult
        The members' results (one chunk, or a whole population's merged).
    metric : str
        The metric's name (``rms_error``, ``rms_impedance_residual``, ...).
    trial : int
        The trial, 1-based.
    joints : str, optional
        ``"max"`` (the worse joint, the default) or ``"mean"`` of the joints, for a per-joint metric.

    Returns
    -------
    numpy.ndarray
        (N,) one value per member; NaN for a member without the trial, all NaN when ``res``
        has no such metric.
    """
    arr = res.metrics.get(metric)
    if arr is None:
        return np.full(res.size, np.nan)
    col = arr[:, trial - 1]
    if col.ndim == 2:
        with np.errstate(all="ignore"):
            col = np.max(col, axis=1) if joints == "max" else np.mean(col, axis=1)
    return col


def evaluate(res: ChunkResult, prepared: PreparedTune) -> Evaluation:
    """The objective and the constraints of one gain set's population run.

    Parameters
    ----------
    res : ChunkResult
        The population's results for the gain set (its chunks merged).
    prepared : PreparedTune
        The tuning: its objective, metric, trial and ``safety.max_contact_force``.

    Returns
    -------
    Evaluation
        The objective's value, the constraints (in the order of :data:`CONSTRAINTS`), the
        members counted by status and the largest contact force (N).
    """
    obj = prepared.spec.objective
    values = member_values(res, prepared.metric, prepared.trial, obj.joints)
    value = statistic(values, obj.statistic)
    counts = {s: res.status.count(s) for s in ("ok", "diverged", "force_stop", "refused")}
    limit = float(prepared.base["safety"]["max_contact_force"])
    force = res.metrics.get("max_contact_force_norm")
    max_force = float(np.nanmax(force)) if force is not None and np.isfinite(force).any() else None
    constraints = [
        float(counts["refused"]),
        float(counts["diverged"]),
        (max_force - limit) if max_force is not None else -limit,
        float(counts["force_stop"]),
    ]
    return Evaluation(value, constraints, counts, max_force)


def _merge(results: list[ChunkResult]) -> ChunkResult:
    results = sorted(results, key=lambda r: r.start)
    names = {n for r in results for n in r.metrics}
    metrics, pairs = {}, {}
    for name in names:
        parts = []
        for r in results:
            arr = r.metrics.get(name)
            if arr is None:
                shape = next(x.metrics[name].shape[1:] for x in results if name in x.metrics)
                arr = np.full((r.size, *shape), np.nan)
            parts.append(arr)
        metrics[name] = np.concatenate(parts)
        pairs.update({k: v for r in results for k, v in r.pairs.items()})
    cat = lambda attr: np.concatenate([getattr(r, attr) for r in results])
    return ChunkResult(
        0,
        0,
        metrics,
        pairs,
        [s for r in results for s in r.status],
        cat("diverged_at"),
        cat("force_stops"),
        cat("yield_trials"),
        [s for r in results for s in r.refusal],
        sum(r.steps for r in results),
        sum(r.seconds for r in results),
    )


def _claim(out: Path, resolved: dict) -> None:
    from .store import claim_directory

    claim_directory(out, TUNE_FILE, resolved, "tuning")


@dataclass
class TuneOutcome:
    """What :func:`tune` produced: the best trial's number (Optuna's, from 0), value and gains
    (config keys), the base's value on the training population (None when its gains lie outside
    the ranges), the validation on the held-out population, the wall time (s), the trials this
    run evaluated and the best trial's number as shown (from 1, :func:`trial_numbers`)."""

    out: Path
    best_number: int
    best_value: float
    best_gains: dict[str, Any]
    base_value: float | None
    validation: dict
    seconds: float
    trials_run: int
    best_trial: int = 0


def check_storage(out: Path) -> None:
    """:class:`StudyError` in one line when ``out``'s Optuna storage exists but is not a sound
    SQLite database (truncated, overwritten): the tuning's history cannot be resumed from it,
    and a new one is not started over it.

    Parameters
    ----------
    out : pathlib.Path
        The tuning's directory (its storage is ``out / "optuna.sqlite3"``).

    Raises
    ------
    StudyError
        The storage exists and fails SQLite's ``quick_check`` or cannot be opened.
    """
    import sqlite3

    path = out / STORAGE
    if not path.exists() and not path.is_symlink():
        return
    why = None
    try:
        with contextlib.closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True)) as db:
            rows = db.execute("PRAGMA quick_check").fetchall()
        if rows != [("ok",)]:
            why = "; ".join(str(r[0]) for r in rows[:2])
    except sqlite3.Error as err:
        why = str(err)
    if why is not None:
        raise StudyError(
            f"--out: {path} is damaged ({' '.join(why.split())[:160]}); it holds the tuning's trials, so nothing "
            f"is resumed: restore it, or remove {out} or choose another --out"
        )


def _optuna_study(prepared: PreparedTune, out: Path):
    import optuna
    import sqlalchemy.exc

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    spec = prepared.spec
    sampler: optuna.samplers.BaseSampler
    if spec.sampler == "cmaes":
        sampler = optuna.samplers.CmaEsSampler(seed=spec.seed, warn_independent_sampling=False)
    else:
        sampler = optuna.samplers.TPESampler(seed=spec.seed)  # reads the constraints each trial sets
    try:
        return optuna.create_study(
            study_name=STUDY_NAME,
            storage=f"sqlite:///{out / STORAGE}",
            sampler=sampler,
            direction="minimize",
            load_if_exists=True,
        )
    except sqlalchemy.exc.SQLAlchemyError as err:  # sound SQLite, but not the storage Optuna wrote
        why = " ".join(str(getattr(err, "orig", None) or err).split())[:160]
        raise StudyError(
            f"--out: {out / STORAGE} cannot be read as the tuning's trials ({why}): restore it, or remove {out} "
            "or choose another --out"
        ) from None


def tune(
    tuning: PreparedTune | str | os.PathLike[str],
    out: str | os.PathLike[str],
    scheduler: str | None = None,
    workers: int | None = None,
    progress: Any = None,
    client: Client | None = None,
) -> TuneOutcome:
    """Run (or resume) a gain tuning into ``out``; returns a :class:`TuneOutcome`.

    Parameters
    ----------
    tuning : PreparedTune or path
        A tuning file's path, or :func:`prepare_tune`'s result.
    out : path
        New, empty, or holding this same tuning (resumed).
    scheduler : str, optional
        A Dask scheduler's address, as for :func:`~rehab_ilc.studies.run.run_study`; default a
        ``LocalCluster`` started here.
    workers : int, optional
        The ``LocalCluster``'s worker processes (default: one per core).
    progress : callable, optional
        ``progress(done, total, best)`` after each trial (``best`` the best feasible value so
        far, None before there is one).
    client : distributed.Client, optional
        A client to use instead of starting one (``scheduler`` and ``workers`` are then unused).

    Returns
    -------
    TuneOutcome
        The best trial, its gains, the base's value, the validation and the wall time.

    Raises
    ------
    StudyError
        ``out`` holds another tuning or a damaged storage, or no trial met every constraint.
    """
    from .run import dask_client

    prepared = tuning if isinstance(tuning, PreparedTune) else load_tune(tuning)
    out = Path(out)
    _claim(out, prepared.resolved)
    check_storage(out)  # before any work starts
    t0 = time.perf_counter()
    ctx = contextlib.nullcontext(client) if client is not None else dask_client(scheduler, workers)
    with ctx as cl:
        study = _optuna_study(prepared, out)
        ran = _search(cl, prepared, study, progress)
        best = _best(study)
        if best is None:
            raise StudyError(_nothing_feasible(study, prepared))
        gains = prepared.gains(best.params)
        _write_best(prepared, gains, out)
        validation = _validate(cl, prepared, gains, out)
    base_value = _base_value(study)
    summary = _summary(prepared, study, best, base_value, validation)
    from ..io.outdir import write_text_atomic

    write_text_atomic(out / "tune.json", json.dumps(summary, indent=1))
    return TuneOutcome(
        out,
        best.number,
        float(best.value),
        gains,
        base_value,
        validation,
        time.perf_counter() - t0,
        ran,
        summary["best"]["trial"],
    )


def _search(client: Client, prepared: PreparedTune, study, progress) -> int:
    import optuna
    from distributed import wait

    from .chunk import warm

    spec = prepared.spec
    TrialState = optuna.trial.TrialState
    distributions = {p.name: p.distribution for p in prepared.params}
    # the trials a killed or interrupted run left running are evaluated again first, under their
    # own numbers and gains; one stopped while it was being asked (some of its gains not yet
    # drawn) is failed, not counted, and another asked in its place
    resumed = []
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        if set(t.params) == set(distributions):
            resumed.append(optuna.trial.Trial(study, t._trial_id))
        else:
            study.tell(t.number, state=TrialState.FAIL)

    def finished() -> int:
        return _counted(study)

    if finished() == 0 and not study.get_trials(deepcopy=False):
        start = prepared.base_values()
        if start is not None:
            study.enqueue_trial(start, user_attrs={"base": True})
    n_workers = max(1, len(client.scheduler_info()["workers"]))
    parallel = spec.budget.parallel or n_workers
    chunks = [range(a, min(a + spec.chunk, prepared.plan.size)) for a in range(0, prepared.plan.size, spec.chunk)]
    population = [prepared.plan.overrides(i) for i in range(prepared.plan.size)]
    if finished() < spec.budget.trials:
        client.gather(
            [
                client.submit(warm, prepared.base, population[:2], pure=False, workers=[a], allow_other_workers=False)
                for a in client.scheduler_info()["workers"]
            ]
        )
    base = prepared.base  # in every task, not scattered: see studies.run._run_chunks
    fixed = spec.budget.order == "fixed"
    pending: dict[int, tuple[Any, list]] = {}
    ran = 0
    while finished() + len(pending) < spec.budget.trials or pending:
        # in a fixed order a new round is asked only when the last one has been told
        asking = not fixed or not pending
        while asking and len(pending) < parallel and finished() + len(pending) < spec.budget.trials:
            trial = resumed.pop(0) if resumed else study.ask(distributions)
            gains = prepared.gains(trial.params)
            try:
                member_config(prepared.base, {**population[0], **gains})
            except Exception as err:  # a point of the space the config refuses (a malformed Gamma, say)
                trial.set_user_attr("error", str(err)[:400])
                study.tell(trial, state=TrialState.FAIL)
                continue
            futures = [
                client.submit(run_chunk, base, [{**population[i], **gains} for i in m], c, m.start, pure=False)
                for c, m in enumerate(chunks)
            ]
            pending[trial.number] = (trial, futures)
        if not pending:
            break
        wait([f for _, fs in pending.values() for f in fs], return_when="ALL_COMPLETED" if fixed else "FIRST_COMPLETED")
        for number in sorted(n for n, (_, fs) in pending.items() if all(f.done() for f in fs)):
            trial, futures = pending.pop(number)
            ev = evaluate(_merge(client.gather(futures)), prepared)
            if spec.sampler == "tpe":  # CMA-ES takes no constraints: it gets the penalty below
                for name, c in zip(CONSTRAINTS, ev.constraints, strict=True):
                    trial.set_constraint(name, c)
            trial.set_user_attr("constraints", ev.constraints)
            trial.set_user_attr("counts", ev.counts)
            trial.set_user_attr("max_force", ev.max_force)
            trial.set_user_attr("feasible", ev.feasible)
            value = ev.value if np.isfinite(ev.value) else PENALTY
            if spec.sampler == "cmaes" and not ev.feasible:
                value = PENALTY + sum(max(c, 0.0) for c in ev.constraints)
            study.tell(trial, value)
            ran += 1
            if progress is not None:
                best = _best(study)
                progress(finished(), spec.budget.trials, None if best is None else best.value)
    return ran


def _counted(study) -> int:
    """The trials the budget counts: evaluated gain sets, and those the config refused (a trial
    failed by a kill, as older runs marked them, is not counted: it was asked again)."""
    return len(trial_numbers(study))


def trial_numbers(study) -> dict[int, int]:
    """Optuna's trial number (from 0) -> the trial's number as shown (from 1), for the trials the
    budget counts, in the order they were asked: the progress's ``trial k/N``, the summary's and
    the report's numbers (a trial failed by an interruption has none).

    Parameters
    ----------
    study : optuna.study.Study
        The tuning's Optuna study.

    Returns
    -------
    dict of int to int
        Optuna's number -> the number shown, for the counted trials only.
    """
    import optuna

    TrialState = optuna.trial.TrialState
    counted = [
        t.number
        for t in study.get_trials(deepcopy=False)
        if t.state == TrialState.COMPLETE or (t.state == TrialState.FAIL and "error" in t.user_attrs)
    ]
    return {number: i + 1 for i, number in enumerate(sorted(counted))}


def trials_done(out: str | os.PathLike[str]) -> int:
    """How many of a tuning's trials ``out``'s storage holds finished, as :func:`_counted` counts
    them (0 when it has none yet). Read from the SQLite file opened read-only, with Optuna's
    schema's two tables: opening it through Optuna would create or stamp its tables, and a
    tuning may be creating them this instant.

    Parameters
    ----------
    out : path-like
        The tuning's directory.

    Returns
    -------
    int
        The finished trials, 0 when the storage is missing, has no tables yet or stays locked.
    """
    import sqlite3

    path = Path(out) / STORAGE
    if not path.is_file():
        return 0
    query = (
        "SELECT count(*) FROM trials WHERE state = 'COMPLETE' OR (state = 'FAIL' AND trial_id IN "
        "(SELECT trial_id FROM trial_user_attributes WHERE key = 'error'))"
    )
    try:
        with contextlib.closing(sqlite3.connect(f"{path.absolute().as_uri()}?mode=ro", uri=True, timeout=5)) as db:
            return int(db.execute(query).fetchone()[0])
    except sqlite3.Error:  # not made yet (no tables), or held locked for longer than the timeout
        return 0


def _best(study):
    """The feasible complete trial with the lowest value."""
    import optuna

    ok = [
        t
        for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
        if t.user_attrs.get("feasible") and t.value is not None and np.isfinite(t.value)
    ]
    return min(ok, key=lambda t: (t.value, t.number)) if ok else None


# why a constraint that every gain set broke cannot be met by searching the same way
_WHY = {
    "members_refused": "the stability check refuses these gains for the sampled loop: search gains it carries",
    "members_diverged": "their trials diverge under every gain set: search smaller gains or learning rates",
    "force_over_limit_N": "no gains tried keep the force under safety.max_contact_force = {limit:g} N: the cap, "
    "the target impedance or the exercise may be what must change",
    "trials_cut_at_force_limit": "their trials are cut at safety.max_contact_force = {limit:g} N under every gain "
    "set: the cap, the target impedance or the exercise may be what must change",
}


def _nothing_feasible(study, prepared: PreparedTune) -> str:
    """One line for a tuning none of whose gain sets met every constraint: the constraints that
    every evaluated gain set broke (the binding ones), by how much at least, and what could
    change them; else how often each was broken."""
    import optuna

    evaluated = [
        t
        for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
        if t.user_attrs.get("constraints") is not None
    ]
    if not evaluated:
        return "tune: no trial ran to its evaluation (tune.json lists each trial's error)"
    cons = np.array([t.user_attrs["constraints"] for t in evaluated], dtype=float)  # trial x constraint
    n, members = len(evaluated), prepared.plan.size
    limit = float(prepared.base["safety"]["max_contact_force"])
    head = f"tune: none of the {n} gain sets tried met every constraint"
    binding = [i for i in range(len(CONSTRAINTS)) if (cons[:, i] > 0).all()]
    if not binding:
        broken = ", ".join(
            f"{name} by {int((cons[:, i] > 0).sum())}" for i, name in enumerate(CONSTRAINTS) if (cons[:, i] > 0).any()
        )
        return f"{head}; each broke one: {broken}: widen the search ranges"
    parts = []
    for i in binding:
        name, least = CONSTRAINTS[i], cons[:, i].min()
        if name == "force_over_limit_N":
            what = f"the force at least {least:.1f} N over its limit"
        else:
            what = f"at least {int(least)} of {members} members under each"
        parts.append(f"{name} ({what}; {_WHY[name].format(limit=limit)})")
    return f"{head}; every one broke " + "; and ".join(parts)


def _base_value(study) -> float | None:
    for t in study.get_trials(deepcopy=False):
        if t.user_attrs.get("base") and t.value is not None:
            return float(t.value)
    return None


def _write_best(prepared: PreparedTune, gains: dict[str, Any], out: Path) -> None:
    from ..io.outdir import write_text_atomic
    from ..io.results import config_toml

    cfg = member_config(prepared.user_base, gains)
    write_text_atomic(out / "best.toml", config_toml(cfg))


def _validate(client: Client, prepared: PreparedTune, gains: dict[str, Any], out: Path) -> dict:
    """The best gains and the base's on the held-out population, as two studies."""
    from .run import PreparedStudy, run_study
    from .store import open_study

    v = prepared.spec.validate_
    pop = _validation_population(prepared.spec)
    plan = plan_members({}, pop, base=prepared.base)
    result: dict[str, Any] = {"size": v.size, "seed": v.seed}
    for name, base in (("tuned", with_values(prepared.base, gains)), ("base", prepared.base)):
        check_members(base, plan, INVARIANT)
        spec = StudySpec(population=pop, chunk=prepared.spec.chunk)
        resolved = {"study": spec.model_dump(mode="json", exclude_none=True), "base_config": base}
        run_study(PreparedStudy(spec, base, plan, resolved), out / "validation" / name, client=client)
        ds = open_study(out / "validation" / name).load()
        res = _from_dataset(ds)
        ev = evaluate(res, prepared)
        result[name] = ev.value
        result[f"{name}_max_force"] = ev.max_force
        result[f"{name}_counts"] = ev.counts
        result[f"{name}_dir"] = f"validation/{name}"
    result["ratio"] = result["base"] / result["tuned"] if result["tuned"] > 0 else float("inf")
    result["force_limit"] = float(prepared.base["safety"]["max_contact_force"])
    return result


def _from_dataset(ds) -> ChunkResult:
    """A study's results.zarr (loaded) as one ChunkResult, for :func:`evaluate`."""
    metrics = {name: ds[name].values for name in ds.data_vars if ds[name].dims[:2] == ("member", "k")}
    pairs = {name: ds[name].dims[2] for name in metrics if ds[name].ndim == 3}
    n = ds.sizes["member"]
    return ChunkResult(
        0,
        0,
        metrics,
        pairs,
        [str(s) for s in ds["status"].values],
        ds["diverged_at"].values,
        ds["force_stops"].values,
        ds["yield_trials"].values,
        [""] * n,
    )


def _summary(prepared: PreparedTune, study, best, base_value, validation) -> dict:
    obj = prepared.spec.objective
    from ..simulation.datasets import METRIC_UNITS

    shown = trial_numbers(study)
    trials = []
    for t in study.get_trials(deepcopy=False):
        trials.append(
            {
                "number": t.number,  # Optuna's, from 0
                "trial": shown.get(t.number),  # as shown, from 1 (None: not counted)
                "state": t.state.name,
                "value": t.value,
                "feasible": bool(t.user_attrs.get("feasible", False)),
                "params": t.params,
                "constraints": t.user_attrs.get("constraints"),
                "base": bool(t.user_attrs.get("base", False)),
            }
        )
    return {
        "objective": {
            "metric": prepared.metric,
            "trial": prepared.trial,
            "statistic": obj.statistic,
            "joints": obj.joints,
        },
        "units": METRIC_UNITS.get(prepared.metric, ""),
        "best": {
            "number": best.number,
            "trial": shown[best.number],
            "value": best.value,
            "params": best.params,
            "gains": prepared.gains(best.params),
        },
        "base_value": base_value,
        "validation": validation,
        "trials": trials,
        "sampler": prepared.spec.sampler,
        "order": prepared.spec.budget.order,
    }
