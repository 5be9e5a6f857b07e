"""Protocol files, fuzzed: whatever a PROTOCOL.toml holds, :func:`load_protocol` returns a
valid :class:`Protocol` or raises a :class:`ProtocolError` of one line, never another exception.

Documents are built from the protocol's own keys and phases with valid values, garbage (NaN,
infinities, huge and subnormal numbers, strings, nested tables) or hostile TOML (arrays nested
thousands deep, integers of thousands of digits); random text and bytes too. Derandomised.
"""

from __future__ import annotations

import math

import tomli_w
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from rehab_ilc.therapy.protocol import Protocol, ProtocolError, load_protocol

FUZZ = settings(
    max_examples=250,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)

NASTY = [math.nan, math.inf, -math.inf, 0.0, 5e-324, 1e300, -1, 2**63, 10**30]
scalars = st.one_of(st.floats(), st.integers(), st.sampled_from(NASTY), st.booleans(), st.text(max_size=8))
garbage = st.recursive(
    scalars,
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=3)),
    max_leaves=8,
)
KINDS = ["zero_force_sensor", "prom_check", "stretch_test", "warm_up", "exercise", "cool_down", "jump"]
PHASE_KEYS = ["name", "duration", "speed", "force_threshold", "range", "repetitions", "frequency", "rest", "rest_after"]
phase = st.fixed_dictionaries(
    {"kind": st.sampled_from(KINDS)},
    optional={k: st.one_of(st.floats(0.01, 10), st.integers(1, 20), garbage) for k in PHASE_KEYS},
)
small = st.one_of(st.floats(0.01, 50), garbage)
sections = {
    "name": st.one_of(st.text(max_size=10), garbage),
    "description": st.one_of(st.text(max_size=10), garbage),
    "preset": st.sampled_from(["impedance", "robust", "nope", ""]),
    "set": st.dictionaries(st.sampled_from(["controller.kp", "simulation.iterations", "bogus"]), garbage, max_size=2),
    "limits": st.dictionaries(
        st.sampled_from(["max_contact_force", "joint_min", "joint_max", "max_velocity", "x"]),
        st.one_of(small, st.lists(st.floats(-3, 3), min_size=2, max_size=2)),
        max_size=3,
    ),
    "carry": st.dictionaries(st.sampled_from(["learning", "stiffness_tolerance", "x"]), small, max_size=2),
    "progression": st.dictionaries(
        st.sampled_from(["window", "max_rms_error", "max_force", "widen", "back_off", "min_range", "max_range"]),
        small,
        max_size=3,
    ),
    "phases": st.one_of(st.lists(phase, max_size=5), garbage),
    "unknown": garbage,
}
documents = st.lists(st.sampled_from(sorted(sections)), unique=True, max_size=8).flatmap(
    lambda names: st.fixed_dictionaries({n: sections[n] for n in names})
)
HOSTILE = [
    'name = "p"\n[[phases]]\nkind = "prom_check"\n[limits]\nmax_velocity = ' + "9" * 4400,
    'name = "p"\n[set]\n"controller.kp" = ' + "[" * 5000 + "]" * 5000,
    'name = "p"\nx = ' + "{a = " * 3000 + "1" + "}" * 3000,
    "[" + "a." * 3000 + "b]\nx = 1",
    'name = "p"\n[[phases]]\nkind = "exercise"\nfrequency = 1e400',
]
texts = st.one_of(
    documents.map(lambda d: _dumps(d)).filter(lambda s: s is not None),
    st.sampled_from(HOSTILE),
    st.lists(
        st.sampled_from([*HOSTILE, "[[phases]]", "kind = 'prom_check'", 'name = "p"', "= 1", '"']), max_size=4
    ).map("\n".join),
    st.text(max_size=40),
)


def _dumps(d: dict) -> str | None:
    try:
        return tomli_w.dumps(d)
    except (TypeError, ValueError):  # what TOML cannot hold: not a document
        return None


def _load(tmp_path, data: bytes):
    f = tmp_path / "protocol.toml"
    f.write_bytes(data)
    try:
        protocol, _ = load_protocol(f)
    except ProtocolError as err:
        msg = str(err)
        assert "\n" not in msg and len(msg) < 5000, msg[:5000]
        return None
    assert isinstance(protocol, Protocol)
    return protocol


@FUZZ
@given(text=texts)
@example(text=HOSTILE[0])
@example(text=HOSTILE[1])
@example(text=HOSTILE[3])
@example(text="[" + ".".join(["a"] * 3000) + "]\nx = " + "{a = " * 40 + "1" + "}" * 40)  # a long key, too deep
def test_protocol_files_give_a_protocol_or_a_protocol_error(tmp_path, text):
    _load(tmp_path, text.encode("utf-8"))


@FUZZ
@given(data=st.binary(max_size=80))
@example(data=b"\xff\xfename = 'p'")
def test_random_bytes_give_a_protocol_or_a_protocol_error(tmp_path, data):
    _load(tmp_path, data)
