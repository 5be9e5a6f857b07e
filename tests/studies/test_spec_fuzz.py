"""Study and tuning files, fuzzed: whatever a STUDY.toml or TUNE.toml holds, reading and
parsing it (and planning a small study's members) gives a valid spec or a :class:`StudyError`
naming the field or the file, never another exception.

Documents are built from the specs' own keys with values that are valid, garbage (NaN,
infinities, huge and subnormal numbers, strings, nested tables and arrays), or hostile TOML
(arrays nested thousands deep, integers of thousands of digits); random text and bytes too.
Derandomised: the same examples every run.
"""

from __future__ import annotations

import math

import tomli_w
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from rehab_ilc.studies.spec import StudyError, StudySpec, TuneSpec, parse_study, parse_tune, plan_members, read_toml

FUZZ = settings(
    max_examples=250,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.function_scoped_fixture],
)

NASTY = [math.nan, math.inf, -math.inf, 0.0, -0.0, 5e-324, 1e300, -1, 2**63, 10**30, 10_000_000, 10**7 + 1]
scalars = st.one_of(
    st.floats(),
    st.integers(),
    st.sampled_from(NASTY),
    st.booleans(),
    st.text(max_size=8),
    st.sampled_from(["uniform", "normal", "lognormal", "choice", "integers", "beta", "p90", "tpe", "cmaes"]),
)
garbage = st.recursive(
    scalars,
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=3)),
    max_leaves=8,
)
CONFIG_KEYS = [
    "controller.kp",
    "controller.kd",
    "arm.masses",
    "noise.seed",
    "simulation.iterations",
    "bogus.key",
    "arm",
]
dist = st.fixed_dictionaries(
    {"dist": st.sampled_from(["uniform", "normal", "lognormal", "choice", "integers", "x"])},
    optional={
        k: st.one_of(garbage, st.floats(0.1, 10), st.lists(st.floats(0.1, 10), min_size=1, max_size=3))
        for k in ("low", "high", "mean", "std", "sigma", "values")
    },
)
key_tables = st.dictionaries(st.sampled_from(CONFIG_KEYS), st.one_of(garbage, dist), max_size=3)
sections = {
    "base": st.fixed_dictionaries(
        {}, optional={"preset": st.sampled_from(["robust", "paper", "nope"]), "set": key_tables}
    ),
    "population": st.fixed_dictionaries(
        {},
        optional={
            "size": st.one_of(st.integers(-2, 20), garbage),
            "seed": st.one_of(st.integers(0, 5), garbage),
            "vary": st.dictionaries(st.sampled_from(CONFIG_KEYS), st.one_of(dist, garbage), max_size=3),
            "max_memory": st.one_of(st.integers(-1, 10**9), garbage),
        },
    ),
    "grid": st.dictionaries(
        st.sampled_from(CONFIG_KEYS), st.one_of(st.lists(scalars, max_size=3), garbage), max_size=2
    ),
    "seeds": st.one_of(st.lists(st.integers(-1, 5), max_size=3), garbage),
    "chunk": st.one_of(st.integers(-1, 100), garbage),
    "search": st.dictionaries(
        st.sampled_from(CONFIG_KEYS),
        st.one_of(
            st.fixed_dictionaries({}, optional={"low": garbage, "high": garbage, "log": garbage, "choice": garbage}),
            garbage,
        ),
        max_size=3,
    ),
    "objective": st.dictionaries(st.sampled_from(["metric", "trial", "statistic", "joints", "x"]), garbage, max_size=3),
    "budget": st.dictionaries(st.sampled_from(["trials", "parallel", "x"]), garbage, max_size=2),
    "validate": st.dictionaries(st.sampled_from(["size", "seed", "x"]), garbage, max_size=2),
    "sampler": garbage,
    "seed": garbage,
    "unknown": garbage,
}
documents = st.lists(st.sampled_from(sorted(sections)), unique=True, max_size=6).flatmap(
    lambda names: st.fixed_dictionaries({n: sections[n] for n in names})
)
HOSTILE = [
    "[population]\nsize = " + "9" * 4400,
    '[grid]\n"controller.kp" = ' + "[" * 5000 + "]" * 5000,
    '[search]\n"controller.kp" = {low = ' + "{a = " * 3000 + "1" + "}" * 3000 + ", high = 1}",
    "[" + "a." * 3000 + "b]\nx = 1",
    "[population]\nsize = 1e400",
    "[base]\nconfig = '/dev/null'",
    "[base]\nconfig = 'missing.toml'",
    "[population\nsize = 1",
]
texts = st.one_of(
    documents.map(lambda d: _dumps(d)).filter(lambda s: s is not None),
    st.sampled_from(HOSTILE),
    st.lists(
        st.sampled_from(HOSTILE + ["[base]", "[population]", "size = 3", "seed = -1", "= 1", '"']), max_size=4
    ).map("\n".join),
    st.text(max_size=40),
)


def _dumps(d: dict) -> str | None:
    try:
        return tomli_w.dumps(d)
    except (TypeError, ValueError):  # what TOML cannot hold: not a document
        return None


def _read_and_parse(tmp_path, data: bytes, what: str):
    f = tmp_path / "spec.toml"
    f.write_bytes(data)
    try:
        raw = read_toml(f, what)
        spec = parse_study(raw) if what == "STUDY" else parse_tune(raw)
        if isinstance(spec, StudySpec):
            members = spec.population.size * (len(spec.seeds) if spec.seeds else 1)
            for values in spec.grid.values():
                members *= len(values)
            if members <= 2000:
                plan_members(spec.grid, spec.population, spec.seeds)
        return spec
    except StudyError as err:
        msg = str(err)
        assert "\n" not in msg and len(msg) < 5000, msg[:5000]
        return None


@FUZZ
@given(text=texts)
@example(text=HOSTILE[0])
@example(text=HOSTILE[1])
def test_study_files_give_a_spec_or_a_study_error(tmp_path, text):
    spec = _read_and_parse(tmp_path, text.encode("utf-8"), "STUDY")
    assert spec is None or isinstance(spec, StudySpec)


@FUZZ
@given(text=texts)
@example(text=HOSTILE[2])
def test_tuning_files_give_a_spec_or_a_study_error(tmp_path, text):
    spec = _read_and_parse(tmp_path, text.encode("utf-8"), "TUNE")
    assert spec is None or isinstance(spec, TuneSpec)


@FUZZ
@given(data=st.binary(max_size=80))
@example(data=b"\xff\xfe[population]")
def test_random_bytes_give_a_spec_or_a_study_error(tmp_path, data):
    _read_and_parse(tmp_path, data, "STUDY")
