"""Configuration, fuzzed: whatever the overrides or the file hold, ``load_config`` returns a
valid :class:`Config` or raises a :class:`ConfigError` that names the field (or the file),
never another exception; and every configuration that validates is written by
``config_toml`` and read back by ``load_config`` to an equal one.

The keys are the model's own (walked from :class:`Config`, so a new section is fuzzed as soon
as it exists); the values either respect the field's declared type and bounds (so that the
cross-field checks are reached) or are garbage: NaN, infinities, huge and subnormal numbers,
negative values, strings, lists of the wrong length, nested tables. Runs are derandomised (the
same examples every run, on CI as here) and sized to keep the file to a few seconds.
"""

from __future__ import annotations

import math
import re
import types
import typing

import annotated_types as at
import pytest
import tomli_w
from hypothesis import HealthCheck, event, example, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel
from pydantic.fields import FieldInfo

from rehab_ilc.io.config import (
    Config,
    ConfigError,
    available_presets,
    deep_merge,
    load_config,
    preset_dict,
    toml_key,
    tomllib,
    validate,
)
from rehab_ilc.io.results import config_toml

FUZZ = settings(
    max_examples=400,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)


# ---- the model's keys and a strategy per field ------------------------------------------------
def _fields(model: type[BaseModel], prefix: str = "") -> dict[str, tuple]:
    """``{dotted.key: (annotation, metadata)}`` of every leaf field of ``model``."""
    out = {}
    for name, f in model.model_fields.items():
        # a section, or an optional one (``device.daq``): its keys
        sub = next(
            (
                a
                for a in (f.annotation, *typing.get_args(f.annotation))
                if isinstance(a, type) and issubclass(a, BaseModel)
            ),
            None,
        )
        if sub is not None:
            out.update(_fields(sub, f"{prefix}{name}."))
        else:
            out[prefix + name] = (f.annotation, list(f.metadata))
    return out


FIELDS = _fields(Config)
KEYS = sorted(FIELDS)
SECTIONS = sorted(Config.model_fields)  # the top-level names (sections and ``preset``)
PRESETS = [None, *available_presets()]


def _bounds(metadata) -> dict:
    """The annotated-types constraints of a field (``Gt``, ``Le``, ``MinLen`` ...) by name."""
    out = {}
    for m in metadata:
        if isinstance(m, FieldInfo):
            out.update(_bounds(m.metadata))
        for kind, name in (
            (at.Gt, "gt"),
            (at.Ge, "ge"),
            (at.Lt, "lt"),
            (at.Le, "le"),
            (at.MinLen, "min_length"),
            (at.MaxLen, "max_length"),
        ):
            if isinstance(m, kind):
                out[name] = getattr(m, name)
    return out


def valid_value(annotation, metadata=()) -> st.SearchStrategy:
    """Values of the field's declared type within its declared bounds (the cross-field checks
    may still refuse them: joint_min < joint_max, gamma's shape, the run-up within the rest)."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is typing.Annotated:
        return valid_value(args[0], [*metadata, *args[1:]])
    b = _bounds(metadata)
    if origin in (typing.Union, types.UnionType):
        return st.one_of([valid_value(a) for a in args if a is not type(None)])
    if origin is typing.Literal:
        return st.sampled_from(args)
    if origin is list:
        return st.lists(valid_value(args[0]), min_size=b.get("min_length", 0), max_size=b.get("max_length", 4))
    if annotation is bool:
        return st.booleans()
    if annotation is int:
        return st.integers(
            min_value=b.get("ge", b["gt"] + 1 if "gt" in b else None),
            max_value=b.get("le", b["lt"] - 1 if "lt" in b else None),
        )
    if annotation is float:
        lo, hi = b.get("ge", b.get("gt")), b.get("le", b.get("lt"))
        wide = st.floats(
            min_value=lo,
            max_value=hi,
            exclude_min="gt" in b,
            exclude_max="lt" in b,
            allow_nan=False,
            allow_infinity=False,
        )
        # values of a plausible size too, not only the edges of the float range
        lo_n, hi_n = max(-1e3 if lo is None else lo, -1e3), min(1e3 if hi is None else hi, 1e3)
        narrow = st.floats(
            min_value=lo_n, max_value=hi_n, exclude_min="gt" in b and lo_n == lo, exclude_max="lt" in b and hi_n == hi
        )
        return st.one_of(narrow, wide)
    if annotation is str:
        return st.text(min_size=b.get("min_length", 0), max_size=b.get("max_length", 16))
    raise TypeError(f"no strategy for {annotation!r}")


VALID = {k: valid_value(a, m) for k, (a, m) in FIELDS.items()}

names = st.text(max_size=8)  # unknown keys and table names

NASTY_NUMBERS = [
    math.nan,
    math.inf,
    -math.inf,
    0.0,
    -0.0,
    5e-324,
    -5e-324,
    1e-300,
    1e300,
    -1e300,
    1.7976931348623157e308,
    -1,
    2**63,
    -(2**63) - 1,
    2**64,
    10**30,
]
scalars = st.one_of(
    st.floats(),
    st.integers(),
    st.sampled_from(NASTY_NUMBERS),
    st.booleans(),
    st.text(max_size=12),
    st.sampled_from(["pd", "ailc", "hold", "vent", "none", "all", "paper", "", " "]),
)
# nested garbage: lists (of any length and mixed types) and tables of it
garbage = st.recursive(
    scalars,
    lambda inner: st.one_of(st.lists(inner, max_size=5), st.dictionaries(names, inner, max_size=3)),
    max_leaves=10,
)


def toml_string(s: str) -> str:
    """A TOML basic string: control characters (and DEL, which TOML refuses raw) as \\u escapes."""
    body = "".join(f"\\u{ord(c):04x}" if ord(c) < 0x20 or ord(c) == 0x7F or c in '"\\' else c for c in s)
    return f'"{body}"'


def toml_inline(v) -> str:
    """``v`` as a TOML inline value, as one writes it after ``--set key=``."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return toml_string(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_inline(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{toml_string(k)} = {toml_inline(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


# tokens that are TOML of other kinds (dates, hex, tables), half of it, or none of it
RAW_TOKENS = [
    "none",
    "None",
    "",
    "[",
    "]",
    "{",
    "}",
    "nan",
    "+inf",
    "-nan",
    "1e400",
    "-1e400",
    "0x1F",
    "0o17",
    "1_000",
    "TRUE",
    "'a'",
    '"a',
    "[1,",
    "[[1, 2], [3]]",
    "{a = 1",
    "1979-05-27",
    "1979-05-27T07:32:00Z",
    "07:32:00",
    "1 # comment",
    "1\nx = 2",
    '"\\u0000"',
    "9" * 4301,  # an integer past Python's limit on the digits it converts (4300)
    "[" * 5000 + "]" * 5000,  # nested past what Python's TOML parser recurses through
    "{a = " * 3000 + "1" + "}" * 3000,
    "[" * 33 + "]" * 33,  # one level past the limit
]


@st.composite
def override(draw) -> str:
    """One ``dotted.key=value``: mostly an existing key, with a valid value, garbage, or a raw
    token (not TOML: it is taken as a bare word); sometimes an element path, an unknown key or
    a malformed one."""
    key = draw(
        st.one_of(
            st.sampled_from(KEYS),
            st.sampled_from(KEYS),
            st.sampled_from(KEYS),
            st.builds(lambda k, i: f"{k}.{i}", st.sampled_from(KEYS), st.integers(0, 3)),
            st.builds(
                lambda s, w: f"{s}.{w}", st.sampled_from(SECTIONS), st.from_regex(r"[a-z_]{1,8}", fullmatch=True)
            ),
            st.sampled_from(SECTIONS),
            names,
        )
    )
    raw = draw(
        st.one_of(
            VALID[key].map(toml_inline) if key in VALID else st.nothing(),
            VALID[key].map(toml_inline) if key in VALID else st.nothing(),
            garbage.map(toml_inline),
            st.text(max_size=12),
            st.sampled_from(RAW_TOKENS),
        )
    )
    return f"{key}={raw}"


# ---- the contract ------------------------------------------------------------------------------
def assert_names_the_field(err: ConfigError, roots, path=None) -> None:
    """The message names where the problem is: the file (``path``), the ``--set``, ``--unset``
    or ``--preset`` token at fault, or a field path from a top-level key (``section.key.index``;
    ``roots``: the model's top-level names and any unknown ones the input had)."""
    msg = str(err)
    if path is not None and str(path) in msg:
        return
    if msg.startswith(("--set: ", "--unset: ", "preset: ")):
        return
    body = msg.removeprefix("invalid configuration:").lstrip()
    shown = [toml_key(r) for r in roots]  # a key named as TOML spells it: "" or "\\r" quoted
    assert any(body.startswith(r) and body[len(r) : len(r) + 1] in (".", ":") for r in shown), (
        f"no field path (nor the file) in {msg!r}"
    )


def assert_round_trips(cfg: Config, tmp) -> None:
    f = tmp / "round_trip.toml"
    f.write_text(config_toml(cfg), encoding="utf-8")
    assert load_config(f) == cfg, f.read_text()


def load_or_config_error(roots, tmp, path=None, **kw) -> Config | None:
    """``load_config(path, **kw)`` under the contract (any exception but a ConfigError fails the
    test as it is); a Config it returns must round-trip."""
    try:
        cfg = load_config(path, **kw)
    except ConfigError as err:
        assert_names_the_field(err, roots, path)
        return None
    assert isinstance(cfg, Config)
    assert_round_trips(cfg, tmp)
    return cfg


@pytest.fixture(scope="module")
def tmp(tmp_path_factory):
    # one folder for every example (hypothesis runs many examples per test call)
    return tmp_path_factory.mktemp("fuzz")


def _roots(keys) -> set:
    """The top-level names an error may start its field path with: the model's, and those of
    the input (an unknown key is named as given, or stripped as ``--set`` reads it)."""
    keys = list(keys)
    return set(SECTIONS) | set(keys) | {k.strip().split(".")[0] for k in keys} | {k.split(".")[0] for k in keys}


# ---- properties: overrides ---------------------------------------------------------------------
@FUZZ
@given(preset=st.sampled_from(PRESETS), items=st.lists(override(), min_size=1, max_size=5))
@example(preset=None, items=["simulation.dt=nan"])
@example(preset=None, items=["safety.max_velocity=-inf", "arm.masses=[1.0]"])
@example(preset="impedance", items=["controller.gamma={a = [1, {b = 2}]}"])
@example(preset=None, items=["controller.kp=" + "[" * 5000 + "]" * 5000])
@example(preset=None, items=["arm." + "x." * 5000 + "y=1"])
@example(preset="robust", items=["controller.eps=5e-324"])
def test_overrides_give_a_config_or_a_config_error_naming_the_field(tmp, preset, items):
    keys = [i.split("=", 1)[0] for i in items]
    load_or_config_error(_roots(keys), tmp, preset=preset, overrides=items)


def _nest(items) -> dict:
    out: dict = {}
    for key, value in items:
        *parents, leaf = key.split(".")
        node = out
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return out


def _optional(key: str) -> bool:
    return type(None) in typing.get_args(FIELDS[key][0])


@FUZZ
@given(
    preset=st.sampled_from(PRESETS),
    values=st.lists(
        st.sampled_from(KEYS).flatmap(
            lambda k: st.tuples(st.just(k), st.one_of(VALID[k], st.none()) if _optional(k) else VALID[k])
        ),
        min_size=1,
        max_size=6,
    ),
)
@example(preset=None, values=[("contact.sensor_cutoff", None)])
@example(preset=None, values=[("arm.com", [1e155, 0.25])])
def test_configs_that_validate_round_trip_through_config_toml(tmp, preset, values):
    """Values within each field's type and bounds (None too, for an optional one), on a
    preset, so that most sets validate: each Config that does is written by config_toml and
    read back by load_config equal; those refused name the field."""
    data = deep_merge(preset_dict(preset) if preset else {}, _nest(values))
    try:
        cfg = validate(data)
    except ConfigError as err:
        assert_names_the_field(err, _roots(k for k, _ in values))
        event("refused")
        return
    event("validated")
    assert_round_trips(cfg, tmp)


def test_every_preset_round_trips(tmp):
    for name in available_presets():
        assert_round_trips(load_config(preset=name), tmp)


# ---- properties: files -------------------------------------------------------------------------
def _table(section: str) -> st.SearchStrategy:
    """A section's table: some of its keys (valid values or garbage) and unknown ones."""
    own = [k for k in KEYS if k.startswith(section + ".")]
    entry = (
        st.sampled_from(own).flatmap(lambda k: st.tuples(st.just(k.split(".", 1)[1]), st.one_of(VALID[k], garbage)))
        if own
        else st.nothing()
    )
    return st.lists(st.one_of(entry, entry, st.tuples(names, garbage)), max_size=5).map(dict)


documents = st.dictionaries(st.one_of(st.sampled_from(SECTIONS), names), garbage, max_size=2).flatmap(
    lambda extra: st.lists(
        st.sampled_from(SECTIONS).flatmap(lambda s: st.tuples(st.just(s), _table(s))), max_size=5
    ).map(lambda tables: {**extra, **dict(tables)})
)


TOML_PIECES = [
    "[arm]",
    "[[arm]]",
    "[simulation]",
    "[controller]",
    "[arm.masses]",
    "masses = [1.0, 2.0]",
    "dt = 1e-300",
    "dt = 5e-324",
    "iterations = 9" + "9" * 4300,
    "kp = " + "[" * 5000 + "]" * 5000,
    "a." * 3000 + "b = 1",
    "[" + "a." * 3000 + "b]",
    "kind = 'pd'",
    "gamma = [[1, 2], [2, 1]]",
    "x = ",
    "= 1",
    '"',
    "'''",
    "kp = [8, nan]",
    "arm.masses = [inf, 1]",
    "a.b.c = 1",
    "\t",
    "#",
    "\\",
    "\r\n",
]
toml_like = st.lists(st.one_of(st.sampled_from(TOML_PIECES), st.text(max_size=10)), max_size=8).map("\n".join)


def _doc_roots(data: bytes) -> set:
    try:
        return _roots(tomllib.loads(data.decode("utf-8")))
    except Exception:  # noqa: BLE001  (not TOML: the message must then name the file)
        return set(SECTIONS)


@FUZZ
@given(
    preset=st.sampled_from(PRESETS),
    doc=st.one_of(
        documents.map(lambda d: _tomli_w_or_none(d)).filter(lambda s: s is not None), toml_like, st.text(max_size=60)
    ),
)
@example(preset=None, doc="[simulation]\ndt = nan\n")
@example(preset=None, doc="[arm\nmasses = 1")
@example(preset=None, doc="[controller]\nkp = " + "[" * 5000 + "]" * 5000)
def test_utf8_documents_give_a_config_or_a_config_error(tmp, preset, doc):
    data = doc.encode("utf-8")
    f = tmp / "doc.toml"
    f.write_bytes(data)
    load_or_config_error(_doc_roots(data), tmp, path=f, preset=preset)


def _tomli_w_or_none(d: dict) -> str | None:
    try:
        return tomli_w.dumps(d)
    except (TypeError, ValueError):  # what TOML cannot hold (tomli_w refuses it): not a document
        return None


@FUZZ
@given(data=st.binary(max_size=80))
@example(data=b"")
@example(data=b"[arm]\nmasses = [1.0, 2.0]\n")
@example(data=b"\xff\xfe[arm]")
def test_random_bytes_give_a_config_or_a_config_error(tmp, data):
    """Random bytes, UTF-8 or not."""
    f = tmp / "bytes.toml"
    f.write_bytes(data)
    load_or_config_error(_doc_roots(data), tmp, path=f)


@st.composite
def non_utf8(draw) -> bytes:
    """A document with a byte that is no UTF-8 where it stands: in a comment, a string, a key."""
    base = draw(st.sampled_from([b"", b"[arm]\nmasses = [1.0, 2.0]\n", b'[controller]\nkind = "pd"\n', b"# c\n"]))
    bad = draw(st.sampled_from([b"\xff", b"\xfe", b"\xc3", b"\x80", b"\xed\xa0\x80", b"\xf8\x88\x80\x80\x80"]))
    where = draw(st.sampled_from([b"# %s\n", b'a = "%s"\n', b"%s = 1\n", b"%s"]))
    at_ = draw(st.integers(0, len(base)))
    return base[:at_] + where.replace(b"%s", bad) + base[at_:]


@FUZZ
@given(data=non_utf8())
@example(data=b'a = "\xff"\n')
def test_non_utf8_files_are_a_config_error_naming_the_file(tmp, data):
    with pytest.raises(UnicodeDecodeError):
        data.decode("utf-8")
    f = tmp / "latin.toml"
    f.write_bytes(data)
    with pytest.raises(ConfigError) as err:
        load_config(f)
    assert str(f) in str(err.value)


# ---- what the fuzzing found: fixed ones kept as examples, open ones pinned ---------------------
def test_a_control_period_too_small_to_count_is_a_config_error():
    with pytest.raises(ConfigError, match=r"^simulation\.dt: .*finite number of control periods"):
        load_config(overrides=["simulation.dt=5e-324"])


@pytest.mark.parametrize("where", ["override", "file"])
def test_an_integer_past_the_digit_limit_is_a_config_error(tmp, where):
    huge = "9" * 4301
    f = tmp / "huge.toml"
    f.write_text(f"[simulation]\niterations = {huge}\n")
    if where == "override":
        with pytest.raises(ConfigError, match=r"^--set: simulation\.iterations: "):
            load_config(overrides=[f"simulation.iterations={huge}"])
    else:
        with pytest.raises(ConfigError, match=f"^CONFIG: .*{re.escape(str(f))}"):
            load_config(f)


@pytest.mark.parametrize(
    "item, field",
    [("0=1", "0"), ("bool=1", "bool"), ("arm.1x=2", "arm.1x"), ("arm.a b=2", "arm.a b"), ("arm.list=2", "arm.list")],
)
def test_an_unknown_key_is_named_whatever_its_characters(item, field):
    with pytest.raises(ConfigError) as err:
        load_config(overrides=[item])
    assert str(err.value).startswith(f"{field}: unknown key"), str(err.value)


def test_a_centre_of_mass_whose_square_overflows_is_no_crash():
    with pytest.raises(ConfigError) as err:
        load_config(overrides=["arm.com=[1e155, 0.25]"])
    assert "arm.com" in str(err.value)


def test_the_empty_key_of_a_file_is_named(tmp):
    f = tmp / "empty_key.toml"
    f.write_text('"" = 1\n')
    with pytest.raises(ConfigError) as err:
        load_config(f)
    assert str(err.value).startswith('"": unknown key'), str(err.value)


def test_an_optional_field_at_none_round_trips(tmp):
    cfg = validate({"contact": {"sensor_cutoff": None}})
    assert_round_trips(cfg, tmp)


def test_a_key_of_whitespace_is_named_quoted():
    """A key no one can see in a message (a carriage return, a space) is named as TOML quotes it."""
    for key, shown in (("\r", '"\\r"'), (" ", '" "'), ("", '""')):
        with pytest.raises(ConfigError) as err:
            validate({key: 1})
        assert str(err.value).startswith(f"{shown}: unknown key"), str(err.value)
