"""The wire format: round trips, tags, and every corruption is a reason, never an exception."""

import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rehab_ilc.realtime import packets

KEY = bytes(range(32))
DESC = packets.Description(1, 1, 1e-3, b"a" * 8, b"b" * 8, b"c" * 8, b"d" * 8)
LIMITS = packets.SessionLimits((-0.6, 0.0), (0.6, 1.2), 3.5, 25.0)


def _open(data, key=KEY):
    """header -> tag -> payload, as both receivers do: ``(packet, None)`` or ``(None, reason)``."""
    h, why = packets.header(data)
    if h is None:
        return None, why
    if not packets.authentic(data, key, h.length):
        return None, "bad tag"
    return packets.decode(h, data)


def test_sensor_round_trip_with_and_without_truth():
    values = tuple(np.linspace(-1, 1, 10))
    truth = tuple(np.arange(20.0))
    raw = tuple(np.linspace(2, 3, 6))
    for t in (truth, None):
        data = packets.encode_sensor(KEY, 77, 2**40 + 7, 1.25, values, raw, packets.F_VENTED, (2**33 + 41, 40, 2), t)
        h, _ = packets.header(data)
        assert (h.kind, h.session, h.seq) == (packets.SENSOR, 77, 2**40 + 7)
        pkt, reason = _open(data)
        assert reason is None and pkt.seq == 2**40 + 7 and pkt.stamp == 1.25 and pkt.values == values
        assert pkt.command_seq == 2**33 + 41 and pkt.accepted == 40 and pkt.dropped == 2
        assert pkt.truth == t and bool(pkt.flags & packets.F_TRUTH) == (t is not None) and pkt.flags & packets.F_VENTED
        assert pkt.raw == raw  # the fast channel the limit checks read, beside the measurement


def test_a_sensor_packet_without_the_raw_channel_is_refused():
    """The layout without the fast channel (16 values short of 48 bytes) is a bad length, not a
    measurement whose limits cannot be checked."""
    good = packets.encode_sensor(KEY, 1, 0, 0.0, tuple(range(10)), tuple(range(6)), 0, (0, 0, 0), None)
    h, _ = packets.header(good)
    cut = 6 * 8
    body = bytearray(good[: packets.HEADER_SIZE + h.length - cut])
    body[6:8] = (h.length - cut).to_bytes(2, "little")
    short = bytes(body) + packets.tag(KEY, bytes(body))
    assert packets.header(short) == (None, "bad kind or length")


def test_every_kind_round_trips():
    n1, n2 = os.urandom(16), os.urandom(16)
    pkt, _ = _open(packets.encode_command(KEY, 5, 3, 0.5, packets.M_PRESSURE, 2, 999, (1.0, 2.0, 3.0, 4.0)))
    assert (pkt.mode, pkt.trial, pkt.sample, pkt.values) == (packets.M_PRESSURE, 2, 999, (1.0, 2.0, 3.0, 4.0))
    ctl, _ = _open(packets.encode_control(KEY, 5, 4, 0.0, packets.C_RESET, n1))
    assert isinstance(ctl, packets.ControlPacket) and ctl.action == packets.C_RESET and ctl.nonce == n1
    hello, _ = _open(packets.encode_hello(KEY, 3.5, packets.H_SESSION, n1, DESC, LIMITS))
    assert hello.purpose == packets.H_SESSION and hello.nonce == n1 and hello.description == DESC
    assert hello.limits == LIMITS
    admin, _ = _open(packets.encode_hello(KEY, 3.5, packets.H_ADMIN, n1, DESC))
    assert admin.limits == packets.NO_LIMITS
    welcome, _ = _open(packets.encode_welcome(KEY, 9, 3.5, n1, n2, DESC, LIMITS))
    assert (welcome.session, welcome.client_nonce, welcome.rig_nonce, welcome.description) == (9, n1, n2, DESC)
    assert welcome.limits == LIMITS
    refuse, _ = _open(packets.encode_refuse(KEY, 1.0, n1, packets.R_BUSY, "busy: ünïcode"))
    assert refuse.reason == "busy: ünïcode" and refuse.code == packets.R_BUSY
    long, _ = _open(packets.encode_refuse(KEY, 1.0, n1, packets.R_BUSY, "x" * 5000))
    assert len(long.reason) == packets.MAX_REASON
    ack, _ = _open(packets.encode_ack(KEY, 1.0, n2, packets.C_ESTOP, packets.F_ESTOP | packets.F_VENTED))
    assert ack.nonce == n2 and ack.flags == packets.F_ESTOP | packets.F_VENTED


def test_a_tag_under_another_key_or_an_untagged_packet_is_not_authentic():
    data = packets.encode_command(KEY, 5, 3, 0.5, packets.M_TORQUE, 1, 5, (1.0, 2.0, 0.0, 0.0))
    assert _open(data)[0] is not None
    assert _open(data, key=os.urandom(32)) == (None, "bad tag")
    assert _open(packets.encode_command(None, 5, 3, 0.5, packets.M_TORQUE, 1, 5, (1.0, 2.0, 0.0, 0.0))) == (
        None,
        "bad tag",
    )
    # any one bit of header, payload or tag changed: not authentic
    for i in range(len(data)):
        b = bytearray(data)
        b[i] ^= 0x10
        pkt, reason = _open(bytes(b))
        assert pkt is None, i


def _corruptions(good: bytes):
    yield "truncated", good[:-1]
    yield "truncated", good[:10]
    yield "bad magic", b"XXXX" + good[4:]
    yield "protocol version", good[:4] + bytes([packets.PROTOCOL_VERSION + 1]) + good[5:]
    flipped = bytearray(good)
    flipped[30] ^= 0x01
    yield "bad tag", bytes(flipped)
    yield "bad length", good + b"\0"


def test_every_corruption_is_named():
    good = packets.encode_command(KEY, 1, 3, 0.5, packets.M_TORQUE, 1, 5, (1.0, 2.0, 0.0, 0.0))
    for want, data in _corruptions(good):
        pkt, reason = _open(data)
        assert pkt is None and reason.startswith(want), (want, reason)


_GOOD = [
    packets.encode_sensor(KEY, 1, 0, 0.0, tuple(range(10)), tuple(range(6)), 0, (0, 0, 0), tuple(range(20))),
    packets.encode_sensor(KEY, 1, 0, 0.0, tuple(range(10)), tuple(range(6)), 0, (0, 0, 0), None),
    packets.encode_command(KEY, 1, 0, 0.0, packets.M_TORQUE, 1, 2, (1.0, 2.0, 0.0, 0.0)),
    packets.encode_control(KEY, 1, 0, 0.0, packets.C_BYE),
    packets.encode_hello(KEY, 0.0, packets.H_ADMIN, bytes(16), DESC),
    packets.encode_welcome(KEY, 3, 0.0, bytes(16), bytes(16), DESC, LIMITS),
    packets.encode_refuse(KEY, 0.0, bytes(16), 1, "no"),
    packets.encode_ack(KEY, 0.0, bytes(16), 1, 5),
]


@settings(max_examples=1500, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.one_of(
        st.binary(max_size=600),
        # valid packets of each kind with bytes changed, cut or appended
        st.tuples(
            st.sampled_from(_GOOD),
            st.lists(st.tuples(st.integers(0, 700), st.integers(0, 255)), max_size=6),
            st.integers(-40, 40),
        ).map(lambda t: _mutate(*t)),
    )
)
def test_random_and_mutated_bytes_never_raise_and_never_pass_without_the_key(data):
    h, why = packets.header(data)
    assert (h is None) != (why is None)
    if h is not None:
        pkt, reason = packets.decode(h, data)
        assert (pkt is None) != (reason is None)
    pkt, reason = _open(data)
    assert (pkt is None) != (reason is None)
    if pkt is not None:  # only an unchanged valid packet opens under the key
        assert data in _GOOD


def _mutate(good, edits, cut):
    b = bytearray(good)
    for pos, val in edits:
        if b:
            b[pos % len(b)] = val
    if cut < 0:
        b = b[:cut]
    elif cut > 0:
        b += bytes(cut)
    return bytes(b)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(
    st.integers(0, 2**32 - 1),
    st.integers(0, 2**64 - 1),
    st.floats(allow_nan=True),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=4, max_size=4),
    st.sampled_from([packets.M_TORQUE, packets.M_PRESSURE, packets.M_VENT, packets.M_HOLD]),
)
def test_any_command_round_trips_bit_for_bit(session, seq, stamp, values, mode):
    data = packets.encode_command(KEY, session, seq, stamp, mode, 1, 2, values)
    pkt, _ = _open(data)
    assert pkt.seq == seq and pkt.mode == mode
    assert np.array(pkt.values).tobytes() == np.array(values, float).tobytes()


def test_link_stats_refuse_old_and_repeated_sequence_numbers():
    s = packets.LinkStats()
    assert s.accept(0) and s.accept(1) and s.accept(5)
    assert not s.accept(5) and not s.accept(3)
    assert s.accepted == 3 and s.dropped == {"out of order or replayed": 2}


@pytest.mark.parametrize("url", ["tcp://127.0.0.1:5", "udp://10.0.0.1:5", "udp://127.0.0.1:x", "udp://127.0.0.1:70000"])
def test_rig_url_errors_name_the_option(url):
    from rehab_ilc.realtime.device import parse_rig_url

    with pytest.raises(ValueError, match="--rig"):
        parse_rig_url(url)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(st.binary(min_size=0, max_size=100), st.binary(max_size=300))
def test_the_precomputed_key_tags_as_hmac_sha256_does(secret, body):
    import hashlib
    import hmac

    assert (
        packets.MacKey(secret).tag(body)
        == hmac.new(secret, body, hashlib.sha256).digest()[:16]
        == packets.tag(secret, body)
    )
