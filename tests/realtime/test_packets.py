"""The wire format: round trips, and every corruption is a reason, never an exception."""

import numpy as np
import pytest

from rehab_ilc.realtime import packets as P


def test_sensor_round_trip_with_and_without_truth():
    values = tuple(np.linspace(-1, 1, 10))
    truth = tuple(np.arange(16.0))
    for t in (truth, None):
        pkt, reason = P.decode(P.encode_sensor(7, 1.25, values, P.F_VENTED, 41, 40, 2, t))
        assert reason is None and pkt.seq == 7 and pkt.stamp == 1.25 and pkt.values == values
        assert pkt.command_seq == 41 and pkt.accepted == 40 and pkt.dropped == 2
        assert pkt.truth == t and bool(pkt.flags & P.F_TRUTH) == (t is not None) and pkt.flags & P.F_VENTED


def test_command_and_control_round_trip():
    pkt, _ = P.decode(P.encode_command(3, 0.5, P.M_PRESSURE, 2, 999, (1.0, 2.0, 3.0, 4.0)))
    assert (pkt.mode, pkt.trial, pkt.sample, pkt.values) == (P.M_PRESSURE, 2, 999, (1.0, 2.0, 3.0, 4.0))
    ctl, _ = P.decode(P.encode_control(1, 0.0, P.C_ESTOP))
    assert isinstance(ctl, P.ControlPacket) and ctl.action == P.C_ESTOP


def _corruptions(good: bytes):
    yield "truncated", good[:-1]
    yield "truncated", good[:10]
    yield "bad magic", b"XXXX" + good[4:]
    yield "protocol version", good[:4] + bytes([P.PROTOCOL_VERSION + 1]) + good[5:]
    flipped = bytearray(good)
    flipped[30] ^= 0x01
    yield "bad checksum", bytes(flipped)
    yield "bad length", good + b"\0"


def test_every_corruption_is_named():
    good = P.encode_command(3, 0.5, P.M_TORQUE, 1, 5, (1.0, 2.0, 0.0, 0.0))
    for want, data in _corruptions(good):
        pkt, reason = P.decode(data)
        assert pkt is None and reason.startswith(want), (want, reason)


def test_random_bytes_never_raise():
    rng = np.random.default_rng(5)
    good = P.encode_sensor(1, 0.0, tuple(range(10)), 0, 0, 0, 0, tuple(range(16)))
    for _ in range(3000):
        n = int(rng.integers(0, len(good) + 8))
        data = bytes(rng.integers(0, 256, n, dtype=np.uint8))
        if rng.random() < 0.5:  # mostly-valid packets with a few bytes changed
            b = bytearray(good)
            for j in rng.integers(0, len(b), 3):
                b[j] = int(rng.integers(0, 256))
            data = bytes(b)
        pkt, reason = P.decode(data)
        assert (pkt is None) != (reason is None)


def test_link_stats_refuse_old_and_repeated_sequence_numbers():
    s = P.LinkStats()
    assert s.accept(0) and s.accept(1) and s.accept(5)
    assert not s.accept(5) and not s.accept(3)
    assert s.accepted == 3 and s.dropped == {"out of order or replayed": 2}


@pytest.mark.parametrize("url", ["tcp://127.0.0.1:5", "udp://10.0.0.1:5", "udp://127.0.0.1:x", "udp://127.0.0.1:70000"])
def test_rig_url_errors_name_the_option(url):
    from rehab_ilc.realtime.device import parse_rig_url

    with pytest.raises(ValueError, match="--rig"):
        parse_rig_url(url)
