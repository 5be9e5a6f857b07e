"""Study and tuning files: what a study runs, validated before any work starts.

A study (``STUDY.toml``) is a base config, a population sampled around it, a grid of values
and optionally a list of noise seeds; its members are the product ``grid point x population
member x seed``, in that order (the seed varies fastest). Every member is one session of the
base config with its own values of the varied keys::

    [base]
    preset = "robust"                 # and/or config = "my_arm.toml" (relative to the study file)
    [base.set]
    "simulation.iterations" = 20
    [population]
    size = 200
    seed = 7
    [population.vary]
    "arm.masses" = {dist = "uniform", low = [0.8, 0.8], high = [1.2, 1.2]}
    "patient.stiffness" = {dist = "lognormal", mean = [5.0, 4.0], sigma = 0.3}
    "noise.seed" = {dist = "choice", values = [1, 2, 3]}
    [grid]
    "controller.forgetting" = [0.0, 0.002]

The distributions (a vector key takes vector parameters, or scalars broadcast to it):

- ``uniform`` {low, high}: uniform on [low, high);
- ``normal`` {mean, std, low?, high?}: normal, truncated to [low, high] when given;
- ``lognormal`` {mean, sigma, low?, high?}: ``mean`` is the mean of the values (not of their
  logarithm) and ``sigma`` the standard deviation of the logarithm, truncated when bounds are given;
- ``choice`` {values}: one of the values, equally likely;
- ``integers`` {low, high}: an integer in [low, high], both included.

Each varied key draws from its own stream, seeded by ``population.seed`` and the key's name:
adding a key to ``vary`` leaves the values of the others as they were.

A tuning file (``TUNE.toml``) has ``[base]`` and ``[population]`` as a study, plus
``[search]`` (a range ``{low, high, log?}`` or ``{choice = [...]}`` per controller key),
``[objective]``, ``[budget]`` and ``[validate]`` (:class:`TuneSpec`).
"""

from __future__ import annotations

import itertools
import math
import sys
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from ..io import tomlfile
from ..io.config import ConfigError, deep_merge, join_errors, preset_dict, validate

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

if TYPE_CHECKING:
    from ..io.config import Config


class StudyError(ConfigError):
    """A study or tuning file that cannot run: one line naming the field."""


Number = Annotated[float, Field(allow_inf_nan=False)]
Vec = Number | list[Number]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _shape(*values) -> tuple[int, ...]:
    try:
        return np.broadcast_shapes(*(np.shape(v) for v in values if v is not None))
    except ValueError:
        raise ValueError(
            f"the parameters must have the same length, got {[v for v in values if v is not None]}"
        ) from None


def _check_bounds(low, high, strict: bool = True) -> None:
    if low is None or high is None:
        return
    lo, hi = np.asarray(low, float), np.asarray(high, float)
    if np.any(hi < lo) or (strict and np.any(hi == lo)):
        raise ValueError(f"high must be {'>' if strict else '>='} low in every entry, got low {low}, high {high}")


class Uniform(_Strict):
    """Uniform on [low, high)."""

    dist: Literal["uniform"]
    low: Vec
    high: Vec

    @model_validator(mode="after")
    def _check(self):
        _shape(self.low, self.high)
        _check_bounds(self.low, self.high)
        return self

    def sample(self, rng: np.random.Generator, size: int, shape: tuple[int, ...] = ()) -> np.ndarray:
        shape = _shape(self.low, self.high) or shape
        return rng.uniform(np.asarray(self.low, float), np.asarray(self.high, float), (size, *shape))


def _truncated(rng, size, shape, draw, low, high) -> np.ndarray:
    """``draw(n)`` (n, *shape) values, redrawn where they fall outside [low, high]."""
    out = draw(size)
    lo = -np.inf if low is None else np.broadcast_to(np.asarray(low, float), shape)
    hi = np.inf if high is None else np.broadcast_to(np.asarray(high, float), shape)
    for _ in range(1000):
        bad = (out < lo) | (out > hi)
        if not bad.any():
            return out
        out = np.where(bad, draw(size), out)
    raise StudyError(f"population.vary: fewer than 1 in 1000 draws fall inside [{low}, {high}]")


class Normal(_Strict):
    """Normal with ``mean`` and ``std``, truncated to [low, high] when given."""

    dist: Literal["normal"]
    mean: Vec
    std: Annotated[float, Field(gt=0, allow_inf_nan=False)] | list[Annotated[float, Field(gt=0, allow_inf_nan=False)]]
    low: Vec | None = None
    high: Vec | None = None

    @model_validator(mode="after")
    def _check(self):
        _shape(self.mean, self.std, self.low, self.high)
        _check_bounds(self.low, self.high)
        return self

    def sample(self, rng: np.random.Generator, size: int, shape: tuple[int, ...] = ()) -> np.ndarray:
        shape = _shape(self.mean, self.std, self.low, self.high) or shape
        mean, std = np.asarray(self.mean, float), np.asarray(self.std, float)
        return _truncated(rng, size, shape, lambda n: rng.normal(mean, std, (n, *shape)), self.low, self.high)


class LogNormal(_Strict):
    """Log-normal with mean ``mean`` (of the values) and ``sigma`` (of their logarithm)."""

    dist: Literal["lognormal"]
    mean: Annotated[float, Field(gt=0, allow_inf_nan=False)] | list[Annotated[float, Field(gt=0, allow_inf_nan=False)]]
    sigma: Annotated[float, Field(gt=0, allow_inf_nan=False)] | list[Annotated[float, Field(gt=0, allow_inf_nan=False)]]
    low: Vec | None = None
    high: Vec | None = None

    @model_validator(mode="after")
    def _check(self):
        _shape(self.mean, self.sigma, self.low, self.high)
        _check_bounds(self.low, self.high)
        return self

    def sample(self, rng: np.random.Generator, size: int, shape: tuple[int, ...] = ()) -> np.ndarray:
        shape = _shape(self.mean, self.sigma, self.low, self.high) or shape
        sigma = np.asarray(self.sigma, float)
        mu = np.log(np.asarray(self.mean, float)) - sigma**2 / 2  # E[exp(N(mu, sigma))] = mean
        return _truncated(rng, size, shape, lambda n: rng.lognormal(mu, sigma, (n, *shape)), self.low, self.high)


class Choice(_Strict):
    """One of ``values``, equally likely."""

    dist: Literal["choice"]
    values: Annotated[list[Any], Field(min_length=1)]

    def sample(self, rng: np.random.Generator, size: int, shape: tuple[int, ...] = ()) -> np.ndarray:
        idx = rng.integers(0, len(self.values), size)
        out = np.empty(size, dtype=object)
        out[:] = [self.values[i] for i in idx]
        return out


class Integers(_Strict):
    """An integer in [low, high], both included."""

    dist: Literal["integers"]
    low: int
    high: int

    @model_validator(mode="after")
    def _check(self):
        _check_bounds(self.low, self.high, strict=False)
        return self

    def sample(self, rng: np.random.Generator, size: int, shape: tuple[int, ...] = ()) -> np.ndarray:
        return rng.integers(self.low, self.high + 1, (size, *shape))


Distribution = Annotated[Uniform | Normal | LogNormal | Choice | Integers, Field(discriminator="dist")]


class BaseSpec(_Strict):
    """``[base]``: the config every member starts from: a preset, a config file (relative to
    the study file) and ``set``, a table of dotted keys, applied in that order."""

    preset: str | None = None
    config: str | None = None
    set: dict[str, Any] = {}


class PopulationSpec(_Strict):
    """``[population]``: ``size`` members, sampled with ``seed``, each key of ``vary`` drawn
    from its distribution; ``max_memory``: the bytes the process that plans and stores the
    members may hold for them (:func:`members_memory`; default half of this machine's RAM)."""

    size: Annotated[int, Field(ge=1, le=10_000_000)] = 1
    seed: Annotated[int, Field(ge=0)] = 0
    vary: dict[str, Distribution] = {}
    max_memory: Annotated[int, Field(ge=1)] | None = None


class StudySpec(_Strict):
    """A study file: ``base``, ``population``, ``grid`` (dotted key -> list of values),
    ``seeds`` (``noise.seed`` values: each member runs once per seed) and ``chunk`` (members
    per task: what a crash can lose, and what a worker holds at once)."""

    base: BaseSpec = BaseSpec()
    population: PopulationSpec = PopulationSpec()
    grid: dict[str, Annotated[list[Any], Field(min_length=1)]] = {}
    seeds: Annotated[list[Annotated[int, Field(ge=0)]], Field(min_length=1)] | None = None
    chunk: Annotated[int, Field(ge=1, le=100_000)] = 64

    @model_validator(mode="after")
    def _disjoint(self):
        both = set(self.grid) & set(self.population.vary)
        if both:
            raise ValueError(f"a key is either in grid or in population.vary, got {sorted(both)} in both")
        if self.seeds is not None and ("noise.seed" in self.grid or "noise.seed" in self.population.vary):
            raise ValueError("seeds: noise.seed is also in grid or population.vary; give it in one place")
        return self


class SearchRange(_Strict):
    """A range of a searched key: ``{low, high, log?}`` (vectors give one parameter per entry),
    or ``{choice = [...]}``; ``integer = true`` searches integers."""

    low: Vec | None = None
    high: Vec | None = None
    log: bool = False
    integer: bool = False
    choice: Annotated[list[Any], Field(min_length=1)] | None = None

    @model_validator(mode="after")
    def _check(self):
        if self.choice is not None:
            if self.low is not None or self.high is not None:
                raise ValueError("either choice or low/high, not both")
            return self
        if self.low is None or self.high is None:
            raise ValueError("needs low and high (or choice)")
        _shape(self.low, self.high)
        _check_bounds(self.low, self.high)
        if self.log and np.any(np.asarray(self.low, float) <= 0):
            raise ValueError(f"log = true needs low > 0, got {self.low}")
        return self


Statistic = Literal["p50", "p90", "mean", "max"]


class ObjectiveSpec(_Strict):
    """``[objective]``: ``statistic`` over the members of ``metric`` at trial ``trial`` (default
    the last), each member's value its worse joint (``joints = "max"``) or their mean.
    ``metric`` defaults to ``rms_error``, or ``rms_impedance_residual`` for a law that
    controls the impedance."""

    metric: str | None = None
    trial: Annotated[int, Field(ge=1)] | None = None
    statistic: Statistic = "p90"
    joints: Literal["max", "mean"] = "max"


class BudgetSpec(_Strict):
    """``[budget]``: ``trials`` evaluated gain sets, ``parallel`` of them at once (default: one
    per worker), in the ``order`` the sampler learns them: ``"fixed"`` (rounds of ``parallel``
    trials, each round told in trial order once all of it has run: the same file, seed and
    ``parallel`` give the same result run after run, whatever the workers) or
    ``"completion"`` (each trial told as it finishes and the next asked at once: no worker
    waits for a round's slowest trial, and the result depends on which trial finished first)."""

    trials: Annotated[int, Field(ge=1, le=100_000)] = 60
    parallel: Annotated[int, Field(ge=1, le=1024)] | None = None
    order: Literal["fixed", "completion"] = "fixed"


class ValidateSpec(_Strict):
    """``[validate]``: the held-out population the best gains and the base's are compared on
    (the training population's distributions with another seed)."""

    size: Annotated[int, Field(ge=1, le=10_000_000)] = 50
    seed: Annotated[int, Field(ge=0)] = 99


class TuneSpec(_Strict):
    """A tuning file: ``base`` and ``population`` (the training population) as a study, the
    ``search`` space over the controller's keys (``controller.*``, and the target impedance
    ``impedance.*`` of the impedance laws), the ``objective``, the ``budget``, the
    ``validate`` population, the ``sampler`` (``tpe`` or ``cmaes``) and its ``seed``."""

    base: BaseSpec = BaseSpec()
    population: PopulationSpec = PopulationSpec()
    search: Annotated[dict[str, SearchRange], Field(min_length=1)]
    objective: ObjectiveSpec = ObjectiveSpec()
    budget: BudgetSpec = BudgetSpec()
    validate_: ValidateSpec = Field(ValidateSpec(), alias="validate")
    sampler: Literal["tpe", "cmaes"] = "tpe"
    seed: Annotated[int, Field(ge=0)] = 0
    chunk: Annotated[int, Field(ge=1, le=100_000)] = 64

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    @field_validator("search")
    @classmethod
    def _controller_keys(cls, v):
        for key in v:
            if not key.startswith(("controller.", "impedance.")):
                raise ValueError(f"searches the controller's keys only (controller.*, impedance.*), got {key!r}")
        return v


# ---------------------------------------------------------------- reading the files


def _error_path(loc) -> str:
    """The dotted field of an error in a study file: dict keys kept (quoted when they hold a
    dot, as TOML writes them), the discriminator's branch name dropped."""
    parts: list[str] = []
    for p in loc:
        if isinstance(p, int):
            parts.append(str(p))
        elif p in ("uniform", "normal", "lognormal", "choice", "integers") and parts and "." in parts[-1]:
            continue
        elif "." in str(p):
            parts.append(f'"{p}"')
        else:
            parts.append("validate" if p == "validate_" else str(p))
    return ".".join(parts)


def shown(value, limit: int = 60) -> str:
    """``repr(value)``, cut to ``limit`` characters (a value can be a list of thousands).

    Parameters
    ----------
    value : object
        The value to show (an error message's ``got ...``).
    limit : int, optional
        The most characters of the text.

    Returns
    -------
    str
        The repr, its end replaced by ``...`` when it is longer than ``limit``.
    """
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _format(err: ValidationError) -> str:
    lines = []
    for e in err.errors():
        msg = e["msg"].removeprefix("Value error, ")
        path = _error_path(e["loc"])
        if e["type"] == "extra_forbidden":
            msg = "unknown key"
        elif e["type"] == "union_tag_invalid":
            msg = "dist must be one of uniform, normal, lognormal, choice, integers"
        elif e["type"] == "union_tag_not_found":
            msg = "needs dist = one of uniform, normal, lognormal, choice, integers"
        value = e.get("input")
        line = f"{path}: {msg}" if path else msg
        if "got" not in msg and not isinstance(value, dict) and e["type"] != "missing":
            line += f", got {shown(value)}"
        if line not in lines:
            lines.append(line)
    return join_errors(lines)


def read_toml(path: Path, what: str) -> dict:
    """The TOML file at ``path`` (:func:`rehab_ilc.io.tomlfile.read`).

    Parameters
    ----------
    path : pathlib.Path
        The file.
    what : str
        The argument or key that gave the path (``STUDY``, ``base.config``), named in the error.

    Returns
    -------
    dict
        The file's tables.

    Raises
    ------
    StudyError
        Naming ``what`` and the file: no such file, too large or nested too deep, not valid
        TOML, not UTF-8 text, or not readable.
    """
    if not path.is_file():
        raise StudyError(f"{what}: no such file {str(path)!r}")
    try:
        return tomlfile.read(path)
    except tomlfile.TomlLimitError as err:  # too large, nested too deep, an integer past 4300 digits
        raise StudyError(f"{what}: {path}: {err}") from None
    except tomllib.TOMLDecodeError as err:
        raise StudyError(f"{what}: {path} is not valid TOML: {' '.join(str(err).split())}") from None
    except UnicodeDecodeError:
        raise StudyError(f"{what}: {path} must be UTF-8 text (TOML)") from None
    except OSError as err:
        raise StudyError(f"{what}: {path} must be a readable file ({err.strerror or err})") from None


def parse_study(data: dict) -> StudySpec:
    """A :class:`StudySpec` from the plain data of a study file.

    Parameters
    ----------
    data : dict
        The study file's tables (:func:`read_toml`).

    Returns
    -------
    StudySpec
        The validated study.

    Raises
    ------
    StudyError
        A field is missing, unknown or invalid; one line per field, naming it.
    """
    try:
        return StudySpec.model_validate(data)
    except ValidationError as err:
        raise StudyError(_format(err)) from None


def parse_tune(data: dict) -> TuneSpec:
    """A :class:`TuneSpec` from the plain data of a tuning file.

    Parameters
    ----------
    data : dict
        The tuning file's tables (:func:`read_toml`).

    Returns
    -------
    TuneSpec
        The validated tuning.

    Raises
    ------
    StudyError
        A field is missing, unknown or invalid; one line per field, naming it.
    """
    try:
        return TuneSpec.model_validate(data)
    except ValidationError as err:
        raise StudyError(_format(err)) from None


# ---------------------------------------------------------------- the members


def _set_dotted(data: dict, key: str, value) -> None:
    node = data
    parts = key.split(".")
    for part in parts[:-1]:
        child = node.get(part)
        if not isinstance(child, dict):
            child = node[part] = {}
        node = child
    node[parts[-1]] = value


def get_dotted(data: dict, key: str) -> Any:
    """The value of a dotted key in plain data.

    Parameters
    ----------
    data : dict
        Nested plain data (a config's ``to_dict()``).
    key : str
        A dotted key (``controller.kp``).

    Returns
    -------
    object
        The value at ``key``; None where ``data`` has none.
    """
    node: Any = data
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


def _check_key(key: str, where: str) -> None:
    """``key`` must name a field of a config section (``controller.kp``)."""
    from pydantic import BaseModel as _BM

    from ..io.config import Config

    model: Any = Config
    parts = key.split(".")
    for i, part in enumerate(parts):
        fields = model.model_fields if isinstance(model, type) and issubclass(model, _BM) else {}
        if part not in fields:
            at = ".".join(parts[:i]) or "the configuration"
            raise StudyError(f'{where}."{key}": not a config key ({at} has {", ".join(fields) or "no keys"})')
        model = fields[part].annotation
    if isinstance(model, type) and issubclass(model, _BM):
        raise StudyError(f'{where}."{key}": names a section, not a key (give one of {", ".join(model.model_fields)})')


def resolve_base(base: BaseSpec, root: Path, what: str = "base") -> dict:
    """The plain data of the base config: ``preset``, then ``config`` (relative to ``root``),
    then ``set``; validated.

    Parameters
    ----------
    base : BaseSpec
        The study's or tuning's ``[base]``.
    root : pathlib.Path
        The directory a relative ``base.config`` is read from (the study file's).
    what : str, optional
        The prefix of an error's field.

    Returns
    -------
    dict
        The validated base config's plain data (``Config.to_dict()``).

    Raises
    ------
    StudyError
        Naming the field, prefixed by ``what``: an unknown preset, an unreadable config file, a
        ``set`` key that is no config key, or a config that does not validate.
    """
    data: dict = {}
    try:
        if base.preset:
            data = preset_dict(base.preset)
        if base.config:
            path = Path(base.config)
            path = path if path.is_absolute() else root / path
            data = deep_merge(data, read_toml(path, f"{what}.config"))
    except ConfigError as err:
        raise StudyError(f"{what}: {err}") from None
    for key, value in base.set.items():
        _check_key(key, f"{what}.set")
        _set_dotted(data, key, value)
    try:
        cfg = validate(data)
    except ConfigError as err:
        raise StudyError(f"{what}: {err}") from None
    return cfg.to_dict()


@dataclass(frozen=True)
class MemberPlan:
    """Where each member of a study comes from: its grid point, population member and seed
    (indices), and the values of every key that it sets (dotted key -> value)."""

    grid_point: np.ndarray  # (N,) index into the grid's product
    replicate: np.ndarray  # (N,) index of the population member
    seed_index: np.ndarray  # (N,) index into the seeds (0 without seeds)
    values: dict[str, np.ndarray]  # dotted key -> (N, ...) or an object array of lists
    keys_from: dict[str, str]  # dotted key -> "grid", "population" or "seeds"

    @property
    def size(self) -> int:
        """The number of members.

        Returns
        -------
        int
            The members in the plan (``grid points x population x seeds``).
        """
        return len(self.grid_point)

    def overrides(self, i: int) -> dict[str, Any]:
        """Member ``i``'s values, as plain Python (lists for vectors).

        Parameters
        ----------
        i : int
            The member's index in the plan.

        Returns
        -------
        dict
            Dotted key -> value, for every key the plan sets.
        """
        out = {}
        for key, arr in self.values.items():
            v = arr[i]
            out[key] = v.tolist() if isinstance(v, np.ndarray) else (v.item() if isinstance(v, np.generic) else v)
        return out

    def describe(self, i: int) -> str:
        """A short text of member ``i``: its index and values.

        Parameters
        ----------
        i : int
            The member's index in the plan.

        Returns
        -------
        str
            ``member i (key=value, ...)``.
        """
        vals = ", ".join(f"{k}={v}" for k, v in self.overrides(i).items())
        return f"member {i}" + (f" ({vals})" if vals else "")


def sample_population(pop: PopulationSpec, seed: int | None = None, base: dict | None = None) -> dict[str, np.ndarray]:
    """``pop.size`` draws of every key of ``pop.vary``.

    Each key draws from its own stream, seeded by the seed and the key's name.

    Parameters
    ----------
    pop : PopulationSpec
        The population: its ``size``, ``seed`` and ``vary``.
    seed : int, optional
        Replaces ``pop.seed`` (a held-out population).
    base : dict, optional
        A config's plain data: with it, scalar parameters of a key whose value is a list draw
        each of its entries.

    Returns
    -------
    dict of str to numpy.ndarray
        Dotted key -> array (size, ...); an object array (size,) for ``choice``.
    """
    seed = pop.seed if seed is None else seed
    out = {}
    for key, dist in pop.vary.items():
        rng = np.random.default_rng([seed, zlib.crc32(key.encode())])
        value = get_dotted(base, key) if base is not None else None
        shape = (len(value),) if isinstance(value, list) and not isinstance(dist, Choice) else ()
        out[key] = dist.sample(rng, pop.size, shape)
    return out


# What the process that plans a study (or a tuning) and keeps its store holds per member, from
# above: the store's layout of results.zarr (the status and the 1200-character refusal text,
# with the copies encoding them makes: 11-14 kB per member at 20 trials measured with tracemalloc
# and the peak RSS of RunStore.create, 30 metric values per trial), the member's stability report
# (about 200 B) and its values as sent to the workers (about 150 B per key).
MEMBER_BYTES = 12_000
KEY_BYTES = 1_000  # per varied key: its column in the plan, the values sent, the store's coordinate
TRIAL_BYTES = 48 * 8  # per trial: its metrics (at most 48 float64 values) in the store's layout


def members_memory(members: int, trials: int, keys: int) -> int:
    """The memory that members take in the process that plans them and keeps their store.

    Parameters
    ----------
    members : int
        The number of members.
    trials : int
        Trials per member.
    keys : int
        The number of varied keys.

    Returns
    -------
    int
        Bytes, an estimate from above.
    """
    return int(members) * (MEMBER_BYTES + KEY_BYTES * int(keys) + TRIAL_BYTES * int(trials))


def check_members_memory(grid: dict[str, list], population: PopulationSpec, seeds, trials: int) -> int:
    """Refuse a plan of ``grid x population x seeds`` members that would take more than
    ``population.max_memory`` (default half of the RAM), before anything of it is allocated.

    Without ``population.max_memory`` on a machine whose RAM cannot be read, nothing is refused.

    Parameters
    ----------
    grid : dict
        Dotted key -> list of values.
    population : PopulationSpec
        The population: its ``size``, ``vary`` and ``max_memory``.
    seeds : list of int or None
        The ``noise.seed`` values (one run per member without them).
    trials : int
        Trials per member.

    Returns
    -------
    int
        The number of members.

    Raises
    ------
    StudyError
        The estimate (:func:`members_memory`) exceeds the budget; one line: the estimate, the
        budget and the key that sets it.
    """
    from ..simulation.memory import RAM_FRACTION, ram_bytes

    G = math.prod(len(v) for v in grid.values())
    S = len(seeds) if seeds else 1
    members = G * population.size * S
    keys = len(grid) + len(population.vary) + (1 if seeds else 0)
    need = members_memory(members, trials, keys)
    ram = ram_bytes()
    budget = population.max_memory if population.max_memory is not None else None if ram is None else ram // 2
    if budget is None or need <= budget:
        return members
    of = (
        "population.max_memory"
        if population.max_memory is not None
        else f"{RAM_FRACTION:g} of this machine's RAM; set population.max_memory in bytes to change it"
    )
    per = need / members
    raise StudyError(
        f"population.size: {members} members ({G} grid points x population.size = {population.size} x {S} seeds) "
        f"need about {_bytes(need)} to plan and store ({_bytes(per)} each at {trials} trials), more than the memory "
        f"budget of {_bytes(budget)} ({of}): at most {budget // max(int(per), 1)} members fit; reduce "
        "population.size, the grid or the seeds"
    )


def _bytes(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000:
            return f"{n:.3g} {unit}"
        n /= 1000
    return f"{n:.3g} TB"


def plan_members(
    grid: dict[str, list],
    population: PopulationSpec,
    seeds: list[int] | None = None,
    seed: int | None = None,
    base: dict | None = None,
) -> MemberPlan:
    """The members of ``grid x population x seeds`` (seeds fastest), each with its values.

    A plan beyond the memory budget is refused before it is drawn (:func:`check_members_memory`).

    Parameters
    ----------
    grid : dict
        Dotted key -> list of values.
    population : PopulationSpec
        The population sampled at every grid point.
    seeds : list of int, optional
        ``noise.seed`` values: each member runs once per seed.
    seed : int, optional
        Replaces the population's seed (a held-out population).
    base : dict, optional
        The base config's plain data: gives the vector keys' lengths and the trials
        (``simulation.iterations``, for the memory estimate).

    Returns
    -------
    MemberPlan
        Every member's grid point, population member, seed index and values.

    Raises
    ------
    StudyError
        A grid or ``population.vary`` key is not a config key, or the plan exceeds the memory
        budget.
    """
    for key in grid:
        _check_key(key, "grid")
    for key in population.vary:
        _check_key(key, "population.vary")
    trials = get_dotted(base, "simulation.iterations") if base is not None else None
    check_members_memory(grid, population, seeds, int(trials) if isinstance(trials, int) else 1)
    points = list(itertools.product(*grid.values())) if grid else [()]
    G, P, S = len(points), population.size, len(seeds) if seeds else 1
    idx = np.arange(G * P * S)
    g, p, s = idx // (P * S), (idx // S) % P, idx % S
    values: dict[str, np.ndarray] = {}
    keys_from: dict[str, str] = {}
    for j, key in enumerate(grid):
        col = np.empty(G, dtype=object)
        col[:] = [pt[j] for pt in points]
        values[key], keys_from[key] = _column(col[g]), "grid"
    for key, draws in sample_population(population, seed, base).items():
        values[key], keys_from[key] = _column(draws[p]), "population"
    if seeds:
        values["noise.seed"], keys_from["noise.seed"] = np.asarray(seeds, dtype=np.int64)[s], "seeds"
    return MemberPlan(g, p, s, values, keys_from)


def _column(arr: np.ndarray) -> np.ndarray:
    """An object column as a numeric array where its entries allow (numbers or equal-length lists)."""
    if arr.dtype != object:
        return arr
    try:
        out = np.array(arr.tolist())
    except ValueError:
        return arr
    return out if out.dtype.kind in "biuf" else arr


def with_values(base: dict, overrides: dict[str, Any]) -> dict:
    """``base`` with ``overrides`` set.

    Parameters
    ----------
    base : dict
        A config's plain data, left as it is.
    overrides : dict
        Dotted key -> value.

    Returns
    -------
    dict
        A new dict that copies only the sections an override reaches and shares the rest with
        ``base`` (so neither is to be written afterwards).
    """
    data = dict(base)
    copied: set[tuple[str, ...]] = set()
    for key, value in overrides.items():
        parts = key.split(".")
        node = data
        for depth, part in enumerate(parts[:-1]):
            path = tuple(parts[: depth + 1])
            child = node.get(part)
            if not isinstance(child, dict):
                child = {}
            elif path not in copied:
                child = dict(child)
            copied.add(path)
            node[part] = child
            node = child
        node[parts[-1]] = value
    return data


def member_config(base: dict, overrides: dict[str, Any]) -> Config:
    """The validated config of a member.

    Parameters
    ----------
    base : dict
        The base config's plain data, left as it is.
    overrides : dict
        The member's values, dotted key -> value (:func:`with_values`).

    Returns
    -------
    Config
        The validated config.

    Raises
    ------
    ConfigError
        The member's config does not validate.
    """
    # validation reads the data and builds its own models: nothing of it is written or kept
    return validate(with_values(base, overrides))


def member_configs(base: dict, plan: MemberPlan, members: range | list[int] | None = None) -> Iterator[Config]:
    """Every member's validated config.

    Parameters
    ----------
    base : dict
        The base config's plain data.
    plan : MemberPlan
        The members' values.
    members : range or list of int, optional
        The members' indices; default every member of ``plan``.

    Yields
    ------
    Config
        Each member's validated config, in the order of ``members``.

    Raises
    ------
    StudyError
        A member's config does not validate; names the member, its values and the field.
    """
    for i in members if members is not None else range(plan.size):
        try:
            yield member_config(base, plan.overrides(i))
        except ConfigError as err:
            raise StudyError(f"{plan.describe(i)}: {err}") from None


def check_members(
    base: dict,
    plan: MemberPlan,
    invariant: tuple[str, ...] = (),
    progress: Callable[[int, int], None] | None = None,
) -> None:
    """Validate every member's config before any work starts.

    Parameters
    ----------
    base : dict
        The base config's plain data.
    plan : MemberPlan
        The members' values.
    invariant : tuple of str, optional
        Dotted keys that must not be varied (those that fix a batch's shape).
    progress : callable, optional
        ``progress(done, total)`` is told how far it is, every 1000 members and at the end (a
        large population takes minutes).

    Raises
    ------
    StudyError
        On the first bad member (naming it), an ``invariant`` key that the plan varies, or IMU
        angles (``imu.enabled``), which a compiled batch cannot run.
    """
    for key in invariant:
        if key in plan.values:
            raise StudyError(f'{plan.keys_from[key]}."{key}": fixes the shape of a batch: the same for every member')
    for i, cfg in enumerate(member_configs(base, plan), 1):
        if cfg.imu.enabled:  # the batches are compiled; Fusion runs in Python at every sample
            raise StudyError(
                "imu.enabled: a study's members run as compiled batches, and IMU angles are fused in Python "
                "at every sample: compare a scenario's encoders with IMUs with rehab-ilc sensors"
            )
        if progress is not None and (i % 1000 == 0 or i == plan.size):
            progress(i, plan.size)


def canonical(data: Any) -> Any:
    """``data`` as TOML round-trips it: a stable form to compare two resolved studies by.

    Parameters
    ----------
    data : object
        Plain data: dicts, lists, tuples, scalars.

    Returns
    -------
    object
        The same data with string keys, tuples as lists and None values of dicts dropped.
    """
    if isinstance(data, dict):
        return {str(k): canonical(v) for k, v in data.items() if v is not None}
    if isinstance(data, (list, tuple)):
        return [canonical(v) for v in data]
    if isinstance(data, float) and math.isfinite(data) and data == int(data) and abs(data) < 2**53:
        return float(data)
    return data
