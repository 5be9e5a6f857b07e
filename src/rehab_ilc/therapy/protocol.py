"""Therapy protocols: a session as phases a state machine runs, validated before any work.

A protocol (``PROTOCOL.toml``) names the device and controller it runs with (a preset and
``set`` overrides, as a config), the therapist's limits (hard limits: they go into the safety
supervisor, and in simulation into the session's safety section), what is carried from one
session to the next, the progression rules, and the phases in order::

    name = "passive-standard"
    preset = "impedance"
    [limits]
    max_contact_force = 35.0          # N
    joint_min = [-1.2, -0.3]          # rad
    joint_max = [1.2, 2.0]
    [carry]
    learning = true                   # start from the learned state of the last session
    stiffness_tolerance = 0.3         # ... when the calibration finds the patient this close
    [progression]
    window = 5                        # the last 5 repetitions of a block decide
    max_rms_error = 0.05              # rad: all under it (and the force under max_force): widen
    max_force = 30.0                  # N
    widen = 0.1                       # of the passive range of motion, per block
    back_off = 0.1                    # after a block in which the controller yielded to the force limit
    max_range = 0.9
    [[phases]]
    kind = "zero_force_sensor"
    duration = 0.5
    [[phases]]
    kind = "prom_check"
    speed = 0.4                       # rad/s, the moves' peak speed
    force_threshold = 15.0            # N: a move stops there; its angle bounds the range
    [[phases]]
    kind = "stretch_test"
    speed = 4.0                       # rad/s: fast, to find a velocity-dependent catch
    range = 0.6                       # of the passive range of motion
    [[phases]]
    kind = "warm_up"
    repetitions = 3
    range = 0.4                       # of the passive range of motion
    frequency = 0.5                   # Hz: one period of the exercise per repetition
    [[phases]]
    kind = "exercise"
    repetitions = 15
    range = 0.6
    frequency = 1.0
    rest = 2.0                        # s between repetitions
    rest_after = 20.0                 # s after the block
    [[phases]]
    kind = "cool_down"
    repetitions = 2
    range = 0.4
    frequency = 0.5

The exercise is the paper's two-joint pattern (``q_j = c_j + a_j sin(2 pi f t + phase_j)``,
one period per repetition), centred in the patient's passive range of motion as the
``prom_check`` measured it and scaled to ``range`` of it.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from ..io import tomlfile
from ..io.config import ConfigError, join_errors

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

PROTOCOL_DIR = Path(__file__).resolve().parent / "protocols"

Pos = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Fraction = Annotated[float, Field(gt=0, le=1)]
Pair = Annotated[list[Annotated[float, Field(allow_inf_nan=False)]], Field(min_length=2, max_length=2)]


class ProtocolError(ConfigError):
    """A protocol that cannot run: one line naming the field."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class TherapistLimits(_Strict):
    """``[limits]``: the therapist's hard limits (the supervisor enforces them; None: the
    config's own)."""

    max_contact_force: Pos | None = None
    joint_min: Pair | None = None
    joint_max: Pair | None = None
    max_velocity: Pos | None = None

    @model_validator(mode="after")
    def _order(self):
        if self.joint_min is not None and self.joint_max is not None:
            for j, (lo, hi) in enumerate(zip(self.joint_min, self.joint_max, strict=True)):
                if lo >= hi:
                    raise ValueError(f"joint_min[{j}] must be below joint_max[{j}], got {lo} >= {hi}")
        return self


class Carry(_Strict):
    """``[carry]``: whether a session starts from the learned state (theta, u_ff) stored for
    the patient and exercise, and how close the calibration must find the patient's passive
    stiffness (relative, per joint) to do so; outside it the session starts cold."""

    learning: bool = True
    stiffness_tolerance: Annotated[float, Field(gt=0, le=10)] = 0.3


class Progression(_Strict):
    """``[progression]``: after each block (and from session to session), widen the range by
    ``widen`` when the last ``window`` repetitions all stayed under ``max_rms_error`` and
    ``max_force``; narrow it by ``back_off`` after a block in which the controller yielded to
    the force limit or a repetition was cut at it; within [``min_range``, ``max_range``]."""

    window: Annotated[int, Field(ge=1, le=1000)] = 5
    max_rms_error: Pos = 0.05
    max_force: Pos = 30.0
    widen: NonNeg = 0.1
    back_off: NonNeg = 0.1
    min_range: Fraction = 0.2
    max_range: Fraction = 0.9


class ZeroForceSensor(_Strict):
    """The arm held still, the force sensor's offset measured over ``duration`` s."""

    kind: Literal["zero_force_sensor"]
    name: str = "zero force sensor"
    duration: Annotated[float, Field(gt=0, le=60)] = 0.5


class PromCheck(_Strict):
    """Each joint moved slowly from the rest posture towards each of its limits (the other
    held) until the contact force reaches ``force_threshold`` (or the limit is reached): the
    passive range of motion, and the passive stiffness and damping fitted to the moves."""

    kind: Literal["prom_check"]
    name: str = "passive range of motion"
    speed: Annotated[float, Field(gt=0, le=3)] = 0.4
    force_threshold: Pos = 15.0


class StretchTest(_Strict):
    """Each joint stretched fast (a minimum-jerk move at ``speed`` peak, the other held) across
    ``range`` of its passive range of motion, both ways: the torque the limb exerts, less the
    calibration's passive model, is fitted to a velocity-dependent catch (the Tardieu scale's
    fast stretch): the spasticity gain and threshold speed per joint."""

    kind: Literal["stretch_test"]
    name: str = "fast stretch"
    speed: Annotated[float, Field(gt=0, le=8)] = 4.0
    range: Fraction = 0.6


class Exercise(_Strict):
    """Repetitions of the exercise: ``range`` of the passive range of motion, ``frequency``
    (Hz: one period per repetition), rests in s. ``kind`` ``warm_up``, ``exercise`` or
    ``cool_down`` (only exercise blocks progress and learn for the next session)."""

    kind: Literal["warm_up", "exercise", "cool_down"]
    name: str | None = None
    repetitions: Annotated[int, Field(ge=1, le=10000)] = 10
    range: Fraction = 0.6
    frequency: Annotated[float, Field(gt=0, le=5)] = 1.0
    rest: NonNeg = 0.0
    rest_after: NonNeg = 0.0


Phase = Annotated[ZeroForceSensor | PromCheck | StretchTest | Exercise, Field(discriminator="kind")]


class Protocol(_Strict):
    """A therapy protocol (``PROTOCOL.toml``): ``name``, the device and controller (``preset``
    and ``set``: dotted config keys), ``limits``, ``carry``, ``progression`` and ``phases``."""

    name: str
    description: str = ""
    preset: str = "impedance"
    set: dict[str, Any] = {}
    limits: TherapistLimits = TherapistLimits()
    carry: Carry = Carry()
    progression: Progression = Progression()
    phases: Annotated[list[Phase], Field(min_length=1)]

    @model_validator(mode="after")
    def _shape(self):
        kinds = [p.kind for p in self.phases]
        scaled = ("warm_up", "exercise", "cool_down", "stretch_test")
        if any(k in scaled for k in kinds) and "prom_check" not in kinds:
            raise ValueError("phases: the exercise is scaled to the passive range of motion: add a prom_check phase")
        if "prom_check" in kinds and any(k in scaled for k in kinds[: kinds.index("prom_check")]):
            raise ValueError("phases: the prom_check must come before the first repetitions and stretches")
        if self.progression.min_range > self.progression.max_range:
            raise ValueError("progression.min_range must not exceed progression.max_range")
        return self

    def phase_names(self) -> list[str]:
        """Each phase's name (its own, or its kind and number).

        Returns
        -------
        list of str
            One name per phase, in order; a phase without a name is its kind and its number
            among the phases of that kind (``exercise 2``).
        """
        out: list[str] = []
        seen: dict[str, int] = {}
        for p in self.phases:
            seen[p.kind] = seen.get(p.kind, 0) + 1
            out.append(p.name or f"{p.kind.replace('_', ' ')} {seen[p.kind]}")
        return out


def _path(loc) -> str:
    parts: list[str] = []
    for p in loc:
        if p in ("zero_force_sensor", "prom_check", "stretch_test", "warm_up", "exercise", "cool_down") and parts:
            continue
        if p.__class__ is str and p.startswith("function-"):
            continue
        parts.append(str(p))
    return ".".join(parts)


def parse_protocol(data: dict) -> Protocol:
    """A :class:`Protocol` from plain data.

    Parameters
    ----------
    data : dict
        A protocol's plain data (its TOML file parsed).

    Returns
    -------
    Protocol
        The validated protocol.

    Raises
    ------
    ProtocolError
        The data is not a valid protocol: one line per problem, each naming the field.
    """
    try:
        return Protocol.model_validate(data)
    except ValidationError as err:
        lines = []
        for e in err.errors():
            msg = e["msg"].removeprefix("Value error, ")
            if e["type"] == "extra_forbidden":
                msg = "unknown key"
            elif e["type"] == "union_tag_invalid":
                msg = "kind must be one of zero_force_sensor, prom_check, stretch_test, warm_up, exercise, cool_down"
            path = _path(e["loc"])
            line = f"{path}: {msg}" if path else msg
            if "got" not in msg and e["type"] != "missing" and not isinstance(e.get("input"), dict):
                text = repr(e.get("input"))
                line += f", got {text if len(text) <= 60 else text[:57] + '...'}"
            if line not in lines:
                lines.append(line)
        raise ProtocolError(join_errors(lines)) from None


def available_protocols() -> list[str]:
    """The names of the shipped protocols.

    Returns
    -------
    list of str
        The shipped protocol files' names without ``.toml``, sorted.
    """
    return sorted(p.stem for p in PROTOCOL_DIR.glob("*.toml"))


def load_protocol(name_or_path: str | Path) -> tuple[Protocol, str]:
    """A protocol by shipped name or path, with its TOML text.

    Parameters
    ----------
    name_or_path : str or pathlib.Path
        A protocol file's path or, when no such file exists, a shipped protocol's name
        (:func:`available_protocols`).

    Returns
    -------
    tuple of (Protocol, str)
        The validated protocol and the file's TOML text.

    Raises
    ------
    ProtocolError
        Naming the field (or the file): no such file or shipped protocol, a file too large,
        unreadable or not valid TOML, or a protocol that is not valid.
    """
    path = Path(name_or_path)
    if not path.is_file():
        shipped = PROTOCOL_DIR / f"{name_or_path}.toml"
        if not shipped.is_file():
            raise ProtocolError(
                f"PROTOCOL: no such file or shipped protocol {str(name_or_path)!r}; "
                f"shipped: {', '.join(available_protocols())}"
            )
        path = shipped
    try:
        with path.open("rb") as f:
            raw = f.read(tomlfile.MAX_BYTES + 1)
        if len(raw) > tomlfile.MAX_BYTES:
            raise tomlfile.TomlLimitError(f"a protocol may hold at most {tomlfile.MAX_BYTES // 2**20} MiB")
        text = raw.decode("utf-8")
        data = tomlfile.loads(text)
    except tomlfile.TomlLimitError as err:  # too large, nested too deep, an integer past 4300 digits
        raise ProtocolError(f"PROTOCOL: {path}: {err}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ProtocolError(f"PROTOCOL: {path} is not valid TOML: {' '.join(str(err).split())}") from None
    except OSError as err:
        raise ProtocolError(f"PROTOCOL: {path} must be a readable file ({err.strerror or err})") from None
    return parse_protocol(data), text


def exercise_trajectory(center: list[float], half_range: list[float], frequency: float) -> dict:
    """The trajectory section of one repetition: the paper's two-joint pattern, one period.

    Parameters
    ----------
    center : list of float
        (2,) the pattern's centre per joint (rad), ``c_j``.
    half_range : list of float
        (2,) the amplitude per joint (rad), ``a_j``.
    frequency : float
        The pattern's frequency (Hz); the repetition lasts one period, ``1 / frequency`` s.

    Returns
    -------
    dict
        A config's ``trajectory`` section: ``kind = "paper_sinusoid"``, ``duration``,
        ``frequency``, ``amplitude``, ``offset`` and ``phase`` (0 and pi/2 rad).
    """
    return {
        "kind": "paper_sinusoid",
        "duration": 1.0 / frequency,
        "frequency": frequency,
        "amplitude": [float(a) for a in half_range],
        "offset": [float(c) for c in center],
        "phase": [0.0, math.pi / 2],
    }
