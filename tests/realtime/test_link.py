"""The link's security, in process: key files, the handshake done by hand from its description,
what the two sides compare, and fuzzing of both receivers with random, mutated, forged and
replayed packets; then the link under load against the rig in its own process: a flood of
HELLOs from another user, a lost WELCOME or ACK, a slow link."""

import os
import socket
import stat
import threading
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rehab_ilc.io.config import load_config
from rehab_ilc.realtime import link, packets
from rehab_ilc.realtime.device import Command, DeviceError, UdpDevice


# ---- key files ----------------------------------------------------------------------------------
def test_a_new_key_is_private_and_reads_back(tmp_path):
    path = tmp_path / "k.key"
    key = link.create_key(path)
    assert len(key) == 32 and stat.S_IMODE(path.stat().st_mode) == 0o600
    assert link.load_key(path) == key
    assert link.create_key(path) != key  # a new secret each time


def test_a_key_others_can_read_or_of_the_wrong_size_is_refused(tmp_path):
    path = tmp_path / "k.key"
    link.create_key(path)
    os.chmod(path, 0o644)
    with pytest.raises(link.KeyFileError, match="mode 0600"):
        link.load_key(path)
    short = tmp_path / "short.key"
    short.write_bytes(b"x" * 16)
    os.chmod(short, 0o600)
    with pytest.raises(link.KeyFileError, match="32 bytes"):
        link.load_key(short)
    key_link = tmp_path / "link.key"
    os.symlink(short, key_link)
    with pytest.raises(link.KeyFileError):
        link.load_key(key_link)
    with pytest.raises(link.KeyFileError, match="rig serve"):
        link.load_key(tmp_path / "missing.key")


def test_a_key_directory_others_can_enter_is_refused(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    (tmp_path / "rehab_ilc").mkdir(mode=0o777)
    os.chmod(tmp_path / "rehab_ilc", 0o777)
    with pytest.raises(link.KeyFileError, match="mode 0700"):
        link.runtime_dir()
    os.chmod(tmp_path / "rehab_ilc", 0o700)
    assert link.default_key_path(47800) == tmp_path / "rehab_ilc" / "rig-47800.key"


def test_the_key_is_found_by_option_then_environment_then_port(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    monkeypatch.delenv(link.KEY_ENV, raising=False)
    assert link.key_path(5) == tmp_path / "rehab_ilc" / "rig-5.key"
    monkeypatch.setenv(link.KEY_ENV, str(tmp_path / "env.key"))
    assert link.key_path(5) == tmp_path / "env.key"
    assert link.key_path(5, tmp_path / "given.key") == tmp_path / "given.key"


# ---- descriptions ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    "other, overrides, names",
    [
        ("impedance", [], []),
        ("robust", [], ["patient.enabled"]),
        ("impedance-pam", [], ["actuator.kind"]),
        ("impedance", ["simulation.dt=2e-3"], ["simulation.dt"]),
        ("impedance", ["arm.masses=[1.5,1.0]"], ["[arm] parameters"]),
        ("impedance", ["patient.stiffness=[9,4]"], ["[patient] parameters"]),
        ("impedance", ["controller.kp=[9,9]", "realtime.rest=2"], []),  # the controller's own choices
    ],
)
def test_descriptions_differ_in_exactly_the_fields_that_make_another_arm(other, overrides, names):
    a = link.describe(load_config(preset="impedance"))
    b = link.describe(load_config(preset=other, overrides=overrides))
    diff = link.differences(a, b)
    assert len(diff) == len(names) and all(n in d for n, d in zip(names, diff, strict=False)), diff


# ---- the rig's receiver, in process ---------------------------------------------------------
@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    from rehab_ilc.realtime.rig import RigServer

    cfg = load_config(preset="impedance", overrides=["realtime.watchdog=1.0"])
    r = RigServer(cfg, 0, log=None, key_file=tmp_path_factory.mktemp("key") / "rig.key")
    yield r
    r.close()


def _sock():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


def _exchange(rig, s, data, port=None):
    """``data`` to the rig's handshake port (or ``port``), one period's reads, the answers."""
    s.sendto(data, ("127.0.0.1", rig.port if port is None else port))
    time.sleep(0.0005)
    rig._drain(time.monotonic())
    time.sleep(0.0005)
    return [d for d, _ in packets.datagrams(s)]


def _session(rig, s, data):
    """``data`` to the rig's session port: where a session's commands and controls go."""
    return _exchange(rig, s, data, link.session_port(rig.port))


def _handshake_by_hand(rig, s, purpose=packets.H_SESSION, limits=packets.NO_LIMITS, welcome=None):
    """The handshake from the link's documentation, done without the library's client."""
    nonce = os.urandom(16)
    replies = _exchange(
        rig, s, packets.encode_hello(rig.key, time.monotonic(), purpose, nonce, link.describe(rig.cfg), limits)
    )
    h, _ = packets.header(replies[-1])
    assert h.kind == packets.WELCOME and packets.authentic(replies[-1], rig.key, h.length)
    w, _ = packets.decode(h, replies[-1])
    assert w.client_nonce == nonce
    if welcome is not None:
        welcome.append(w)
    return w.session, link.session_key(rig.key, nonce, w.rig_nonce, w.session)


def test_a_session_opens_by_hand_binds_on_its_first_command_and_ends_with_bye(rig):
    s = _sock()
    try:
        sid, ks = _handshake_by_hand(rig, s)
        assert rig.session.id == sid and not rig.session.bound
        _session(rig, s, packets.encode_command(ks, sid, 0, 0.0, packets.M_TORQUE, 0, 0, (1.0, 2.0, 0.0, 0.0)))
        assert rig.session.bound and rig.session.addr == s.getsockname() and list(rig.cmd[:2]) == [1.0, 2.0]
        replies = _session(rig, s, packets.encode_control(ks, sid, 1, 0.0, packets.C_BYE, b"n" * 16))
        ack = packets.decode(packets.header(replies[-1])[0], replies[-1])[0]
        assert ack.action == packets.C_BYE and ack.nonce == b"n" * 16 and rig.session is None and not rig.active
    finally:
        s.close()


def _bound_session(rig):
    """A session bound to a fresh socket (the controller), the rig vented and idle again."""
    rig.state_flags, rig.active, rig.mode = packets.F_VENTED, False, packets.M_VENT
    rig.session = None
    ctl = _sock()
    sid, ks = _handshake_by_hand(rig, ctl)
    _session(rig, ctl, packets.encode_command(ks, sid, 0, 0.0, packets.M_VENT, 0, 0, (0.0,) * 4))
    rig.cmd[:] = 0.0
    return ctl, sid, ks


_STRANGER = _sock()
_WRONG = os.urandom(32)


def _hostile(kind, sid, ks, captured, noise, seq):
    """One hostile packet: random bytes; a forged command under a wrong key in the real session;
    a command in a guessed session; an untagged reset; a HELLO under a wrong key; a replay of a
    valid captured command; a valid command of the real session sent from another address."""
    if kind == 0:
        return noise
    if kind == 1:
        return packets.encode_command(_WRONG, sid, seq, 0.0, packets.M_TORQUE, 1, 1, (500.0, 500.0, 0.0, 0.0))
    if kind == 2:
        return packets.encode_command(
            _WRONG, seq & 0xFFFFFFFF, seq, 0.0, packets.M_TORQUE, 1, 1, (500.0, 0.0, 0.0, 0.0)
        )
    if kind == 3:
        return packets.encode_control(None, 0, seq, 0.0, packets.C_RESET)
    if kind == 4:
        return packets.encode_hello(
            _WRONG,
            time.monotonic(),
            packets.H_SESSION,
            noise[:16].ljust(16, b"\0"),
            packets.Description(0, 1, 1e-3, *(bytes(8),) * 4),
        )
    if kind == 5:
        return captured
    return packets.encode_command(ks, sid, seq, 0.0, packets.M_TORQUE, 1, 1, (500.0, 500.0, 0.0, 0.0))


@settings(
    max_examples=400,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(
    st.lists(
        st.tuples(st.integers(0, 6), st.binary(min_size=1, max_size=300), st.integers(0, 2**64 - 1)),
        min_size=1,
        max_size=5,
    )
)
def test_no_hostile_packet_moves_the_rig_or_changes_its_peer(rig, attacks):
    ctl, sid, ks = _bound_session(rig)
    try:
        captured = packets.encode_command(
            ks, sid, 0, 0.0, packets.M_TORQUE, 1, 1, (99.0, 99.0, 0.0, 0.0)
        )  # seq 0: used already
        peer, accepted, dropped = rig.session.addr, rig.link.accepted, rig.link.n_dropped
        for kind, noise, seq in attacks:
            packet = _hostile(kind, sid, ks, captured, noise, seq)
            heard = _exchange(rig, _STRANGER, packet)
            # the same at the session port: connected to the controller, it is not even delivered
            heard += _session(rig, _STRANGER, packet)
            assert all(packets.header(d)[0].kind != packets.SENSOR for d in heard)
        assert rig.session is not None and rig.session.id == sid and rig.session.addr == peer
        assert rig.link.accepted == accepted and rig.link.n_dropped == dropped + len(attacks)
        assert not rig.active and not rig.cmd.any() and rig.state_flags == packets.F_VENTED
        # the controller's own next command still works
        _session(rig, ctl, packets.encode_command(ks, sid, 1, 0.0, packets.M_TORQUE, 0, 0, (1.0, 0.0, 0.0, 0.0)))
        assert rig.active and rig.cmd[0] == 1.0
    finally:
        ctl.close()


def test_a_replayed_hello_gets_nothing_and_a_stale_one_is_dropped(rig):
    rig.session = None
    s, other = _sock(), _sock()
    try:
        nonce = os.urandom(16)
        hello = packets.encode_hello(rig.key, time.monotonic(), packets.H_SESSION, nonce, link.describe(rig.cfg))
        welcome = _exchange(rig, s, hello)
        assert packets.header(welcome[-1])[0].kind == packets.WELCOME
        sid = rig.session.id
        dropped = rig.link.n_dropped
        assert _exchange(rig, other, hello) == []  # replayed from elsewhere: its nonce was seen
        old = packets.encode_hello(
            rig.key, time.monotonic() - 60, packets.H_SESSION, os.urandom(16), link.describe(rig.cfg)
        )
        assert _exchange(rig, other, old) == []
        assert rig.link.n_dropped == dropped + 2 and rig.link.dropped["stale or replayed hello"] >= 2
        # the same client asking again (its WELCOME lost; resent with a new stamp, the same
        # nonce) gets the same WELCOME, and no other session opened
        again = packets.encode_hello(rig.key, time.monotonic(), packets.H_SESSION, nonce, link.describe(rig.cfg))
        assert _exchange(rig, s, again) == welcome and rig.session.id == sid
        assert _exchange(rig, other, again) == []  # still not from elsewhere
        # once its session has started (bound by a command), the same HELLO gets nothing
        ks = link.session_key(
            rig.key, nonce, packets.decode(packets.header(welcome[-1])[0], welcome[-1])[0].rig_nonce, sid
        )
        _session(rig, s, packets.encode_command(ks, sid, 0, 0.0, packets.M_VENT, 0, 0, (0.0,) * 4))
        assert rig.session.bound
        assert _exchange(rig, s, again) == [] and rig.session.id == sid
    finally:
        rig.session = None
        s.close()
        other.close()


def test_an_untagged_estop_from_anyone_vents_and_latches_and_is_acknowledged(rig):
    ctl, sid, ks = _bound_session(rig)
    s = _sock()
    try:
        _session(rig, ctl, packets.encode_command(ks, sid, 1, 0.0, packets.M_TORQUE, 0, 0, (1.0, 0.0, 0.0, 0.0)))
        assert rig.active
        nonce = os.urandom(16)
        replies = _exchange(rig, s, packets.encode_control(None, 0, 0, 0.0, packets.C_ESTOP, nonce))
        h, _ = packets.header(replies[-1])
        ack = packets.decode(h, replies[-1])[0]
        assert packets.authentic(replies[-1], rig.key, h.length) and ack.nonce == nonce
        assert ack.flags & packets.F_ESTOP and ack.flags & packets.F_VENTED and not rig.active
        # latched: the controller's commands move nothing; only an authenticated reset clears it
        _session(rig, ctl, packets.encode_command(ks, sid, 2, 0.0, packets.M_TORQUE, 0, 0, (1.0, 0.0, 0.0, 0.0)))
        assert not rig.active
        _exchange(rig, s, packets.encode_control(None, 0, 1, 0.0, packets.C_RESET))
        assert rig.state_flags & packets.F_ESTOP
        asid, aks = _handshake_by_hand(rig, s, packets.H_ADMIN)
        # the exchange's own request from another address: dropped unanswered and counted, nothing done
        other = _sock()
        try:
            n = rig.link.dropped.get("from another address", 0)
            assert _exchange(rig, other, packets.encode_control(aks, asid, 0, 0.0, packets.C_RESET, nonce)) == []
            assert rig.link.dropped["from another address"] == n + 1 and rig.state_flags & packets.F_ESTOP
        finally:
            other.close()
        replies = _exchange(rig, s, packets.encode_control(aks, asid, 0, 0.0, packets.C_RESET, nonce))
        assert not rig.state_flags & packets.F_LATCHED and rig.session.id == sid  # the session stays
        first = packets.decode(packets.header(replies[-1])[0], replies[-1])[0]
        assert first.action == packets.C_RESET and not first.flags & packets.F_LATCHED
        # the same reset again (its ACK lost, or replayed) is no exchange any more: its ACK goes
        # back to the same address (same nonce and action, the rig's flags now: the new e-stop's
        # latch shows, so the sender does not read it cleared), and nothing is done again (the
        # new e-stop stays latched); from another address it is dropped unanswered
        _exchange(rig, s, packets.encode_control(None, 0, 2, 0.0, packets.C_ESTOP, os.urandom(16)))
        assert rig.state_flags & packets.F_ESTOP
        dropped = rig.link.n_dropped
        again = _exchange(rig, s, packets.encode_control(aks, asid, 0, 0.0, packets.C_RESET, nonce))
        h, _ = packets.header(again[-1])
        ack = packets.decode(h, again[-1])[0]
        assert len(again) == 1 and packets.authentic(again[-1], rig.key, h.length)
        assert ack.nonce == nonce and ack.action == packets.C_RESET
        assert ack.flags & packets.F_ESTOP and ack.flags & packets.F_LATCHED
        assert rig.state_flags & packets.F_ESTOP and rig.link.n_dropped == dropped + 1
        other = _sock()
        try:
            assert _exchange(rig, other, packets.encode_control(aks, asid, 0, 0.0, packets.C_RESET, nonce)) == []
        finally:
            other.close()
        assert rig.state_flags & packets.F_ESTOP and rig.link.n_dropped == dropped + 2
        rig._safe_state(0)
    finally:
        ctl.close()
        s.close()


def test_the_session_port_hears_its_controller_alone(rig):
    """A stranger who knows the session port and holds a valid command of the session (seq
    newer than any) gets nothing delivered: the port is connected to the controller."""
    ctl, sid, ks = _bound_session(rig)
    stranger = _sock()
    try:
        accepted, dropped = rig.link.accepted, rig.link.n_dropped
        _session(
            rig, stranger, packets.encode_command(ks, sid, 10**6, 0.0, packets.M_TORQUE, 0, 0, (5.0, 0.0, 0.0, 0.0))
        )
        assert (rig.link.accepted, rig.link.n_dropped) == (accepted, dropped) and not rig.active
        _session(rig, ctl, packets.encode_command(ks, sid, 1, 0.0, packets.M_TORQUE, 0, 0, (1.0, 0.0, 0.0, 0.0)))
        assert rig.active and rig.cmd[0] == 1.0 and rig.link.accepted == accepted + 1
    finally:
        ctl.close()
        stranger.close()
        rig.session = None
        rig._safe_state(0)


def test_what_waits_at_the_session_port_before_the_hello_is_dropped_unread(tmp_path):
    """100 datagrams a stranger queued at the session port while no session held it (more than
    a period's read budget of the port): the HELLO that opens the session drops what is left of
    them unread, counted, so the controller's first command is acted on in the next period."""
    from rehab_ilc.realtime import rig as rig_server

    cfg = load_config(preset="impedance", overrides=["realtime.watchdog=1.0"])
    r = rig_server.RigServer(cfg, 0, log=None, key_file=tmp_path / "rig.key")
    stranger, ctl = _sock(), _sock()
    try:
        junk = packets.encode_command(_WRONG, 1, 0, 0.0, packets.M_TORQUE, 0, 0, (5.0, 0.0, 0.0, 0.0))
        n = 2 * rig_server._SESSION_BUDGET + 36
        for _ in range(n):
            stranger.sendto(junk, ("127.0.0.1", link.session_port(r.port)))
        time.sleep(0.01)
        dropped = r.link.n_dropped
        sid, ks = _handshake_by_hand(r, ctl)
        # the HELLO's period read the port's budget of them first (no session yet), the HELLO the rest
        assert r.link.dropped["at the session port before its session"] == n - rig_server._SESSION_BUDGET
        assert r.link.n_dropped - dropped == n
        assert list(packets.datagrams(r.session_sock)) == []
        _session(r, ctl, packets.encode_command(ks, sid, 0, 0.0, packets.M_TORQUE, 0, 0, (1.0, 0.0, 0.0, 0.0)))
        assert r.session.bound and r.active and r.cmd[0] == 1.0 and r.link.n_dropped - dropped == n
    finally:
        stranger.close()
        ctl.close()
        r.close()


def test_a_flood_at_the_handshake_port_costs_one_bounded_read_per_period_and_is_reported(rig):
    """500 wrong-key HELLOs from one sender: one period reads the handshake port's budget of
    datagrams, checks the tags of the sender's budget alone, acts on the controller's command at
    the session port all the same, and logs the flood naming the sender."""
    from rehab_ilc.realtime import rig as rig_server

    ctl, sid, ks = _bound_session(rig)
    flood = _sock()
    try:
        hello = packets.encode_hello(
            _WRONG, time.monotonic(), packets.H_SESSION, os.urandom(16), link.describe(rig.cfg)
        )
        for _ in range(500):
            try:
                flood.sendto(hello, ("127.0.0.1", rig.port))
            except OSError:  # the rig's short queue is full: the kernel drops the rest
                pass
        ctl.sendto(
            packets.encode_command(ks, sid, 1, 0.0, packets.M_TORQUE, 0, 0, (1.0, 0.0, 0.0, 0.0)),
            ("127.0.0.1", link.session_port(rig.port)),
        )
        time.sleep(0.01)
        dropped, tags = rig.link.n_dropped, rig.link.dropped.get("bad tag", 0)
        rig.flood_since = time.monotonic() - 2 * rig_server._REPORT_EVERY  # a report is due
        rig._drain(time.monotonic())
        assert rig.active and rig.cmd[0] == 1.0
        assert rig.link.n_dropped - dropped == rig_server._PUBLIC_BUDGET
        assert rig.link.dropped["bad tag"] - tags == rig_server._SOURCE_BUDGET
        e = rig.events[-1]
        port = flood.getsockname()[1]
        assert (
            e["event"] == "flood"
            and f"{rig_server._PUBLIC_BUDGET - rig_server._SOURCE_BUDGET} of them from 127.0.0.1:{port}" in e["detail"]
        ), e
    finally:
        for _ in packets.datagrams(rig.sock):  # what is left of the flood, out of the next tests' way
            pass
        ctl.close()
        flood.close()
        rig.session = None
        rig._safe_state(0)


# ---- the session's limits, enforced by the rig -----------------------------------------------
THERAPIST = packets.SessionLimits((-0.6, 0.0), (0.6, 1.2), 3.5, 25.0)


def test_a_session_narrows_the_rigs_limits_by_its_own_and_never_widens_them(rig):
    # the impedance preset's rig: +-3 rad, 20 rad/s, 150 N; margins 0.1 rad, 2 rad/s, 5 N
    own = rig.own_limits
    assert own == packets.SessionLimits((-3.0, -3.0), (3.0, 3.0), 20.0, 150.0)
    narrowed = rig.session_limits(THERAPIST)
    assert np.allclose(narrowed.joint_min, (-0.7, -0.1)) and np.allclose(narrowed.joint_max, (0.7, 1.3))
    assert narrowed.max_velocity == 5.5 and narrowed.max_contact_force == 30.0
    wide = packets.SessionLimits((-10.0, -1.0), (10.0, 9.0), 100.0, 1000.0)
    assert rig.session_limits(wide) == packets.SessionLimits((-3.0, -1.1), (3.0, 3.0), 20.0, 150.0)
    assert rig.session_limits(packets.NO_LIMITS) == own
    # the WELCOME says what the rig enforces for the session
    ctl = _sock()
    try:
        rig.session = None
        got = []
        _handshake_by_hand(rig, ctl, limits=THERAPIST, welcome=got)
        assert got[0].limits == narrowed == rig.session.limits
    finally:
        ctl.close()
        rig.session = None


def test_a_bound_session_vents_at_its_limits_and_the_rig_alone_at_its_own(rig):
    """On the rig's fast channel (arm.meas[6:12]: angles, velocities, force unquantised and
    unfiltered), which its checks read."""
    ctl = _sock()
    try:
        rig.state_flags, rig.active, rig.mode, rig.session = packets.F_VENTED, False, packets.M_VENT, None
        sid, ks = _handshake_by_hand(rig, ctl, limits=THERAPIST)
        rig.arm.meas[6:10] = [0.75, 0.5, 0.0, 0.0]  # past the therapist's 0.6 rad and its margin
        rig._check_limits()
        assert not rig.state_flags & packets.F_LIMIT  # not bound yet: the rig's own +-3 rad hold
        _session(rig, ctl, packets.encode_command(ks, sid, 0, 0.0, packets.M_TORQUE, 0, 0, (1.0, 0.0, 0.0, 0.0)))
        assert rig.session.bound and rig.active
        rig.arm.meas[6:10] = [0.65, 0.5, 0.0, 0.0]  # within the margin: the supervisor's to stop
        rig._check_limits()
        assert rig.active and not rig.state_flags & packets.F_LIMIT
        rig.arm.meas[6:10] = [0.75, 0.5, 0.0, 0.0]
        rig._check_limits()
        assert rig.state_flags & packets.F_LIMIT and rig.state_flags & packets.F_VENTED and not rig.active
        detail = rig.events[-1]["detail"]
        assert "joint 1 angle 0.75 rad outside the session's" in detail and "[-0.7, 0.7]" in detail, detail
        # the velocity: the session's 3.5 rad/s + 2
        rig._safe_state(0)
        _session(rig, ctl, packets.encode_command(ks, sid, 1, 0.0, packets.M_TORQUE, 0, 0, (1.0, 0.0, 0.0, 0.0)))
        rig.arm.meas[6:10] = [0.1, 0.5, 0.0, -6.0]
        rig._check_limits()
        assert rig.state_flags & packets.F_LIMIT
        assert "joint 2 velocity -6 rad/s above the session's safety.max_velocity" in rig.events[-1]["detail"]
        # the contact force's magnitude: the session's 25 N + 5; within the margin, the supervisor's
        rig._safe_state(0)
        _session(rig, ctl, packets.encode_command(ks, sid, 3, 0.0, packets.M_TORQUE, 0, 0, (1.0, 0.0, 0.0, 0.0)))
        rig.arm.meas[6:12] = [0.1, 0.5, 0.0, 0.0, 18.0, -24.0]  # |F| = 30 N: at the limit, not past it
        rig._check_limits()
        assert rig.active and not rig.state_flags & packets.F_LIMIT
        rig.arm.meas[6:12] = [0.1, 0.5, 0.0, 0.0, 18.0, -24.5]
        rig._check_limits()
        assert rig.state_flags & packets.F_LIMIT and not rig.active
        detail = rig.events[-1]["detail"]
        assert "contact force 30.4 N above the session's safety.max_contact_force + rig.force_margin = 30" in detail
        rig._safe_state(0)
        _session(rig, ctl, packets.encode_command(ks, sid, 4, 0.0, packets.M_TORQUE, 0, 0, (1.0, 0.0, 0.0, 0.0)))
        rig.arm.meas[10:12] = [float("nan"), 0.0]
        rig._check_limits()
        assert rig.state_flags & packets.F_LIMIT and "non-finite force" in rig.events[-1]["detail"]
        rig.arm.meas[10:12] = 0.0
        # the session ended: the rig's own limits again
        _session(rig, ctl, packets.encode_control(ks, sid, 5, 0.0, packets.C_BYE, b"b" * 16))
        rig._safe_state(0)
        rig.arm.meas[6:12] = [2.9, 0.5, 0.0, 19.0, 140.0, 0.0]
        rig._check_limits()
        assert not rig.state_flags & packets.F_LIMIT
        rig.arm.meas[10] = 151.0
        rig._check_limits()
        assert rig.state_flags & packets.F_LIMIT and "the rig's rig.max_contact_force = 150" in rig.events[-1]["detail"]
    finally:
        ctl.close()
        rig.session = None
        rig._safe_state(0)
        rig.arm.meas[6:12] = 0.0


@pytest.mark.parametrize(
    "limits, reason",
    [
        (
            packets.SessionLimits((-0.6, 1.2), (0.6, 1.2), 3.5, 25.0),
            "safety.joint_min[1] must be below safety.joint_max[1]",
        ),
        (packets.SessionLimits((-0.6, 0.0), (0.6, 1.2), 0.0, 25.0), "safety.max_velocity must be above 0"),
        (packets.SessionLimits((-0.6, 0.0), (0.6, 1.2), 3.5, -1.0), "safety.max_contact_force must be above 0 N"),
        (packets.SessionLimits((float("nan"), 0.0), (0.6, 1.2), 3.5, 25.0), "must be numbers"),
        (packets.SessionLimits((-0.6, 0.0), (0.6, 1.2), 3.5, float("nan")), "must be numbers"),
        (packets.SessionLimits((3.5, 0.0), (4.0, 1.2), 3.5, 25.0), "lies outside the rig's"),
    ],
)
def test_a_session_whose_limits_are_no_range_is_refused_naming_the_field(rig, limits, reason):
    s = _sock()
    try:
        rig.session = None
        nonce = os.urandom(16)
        replies = _exchange(
            rig,
            s,
            packets.encode_hello(rig.key, time.monotonic(), packets.H_SESSION, nonce, link.describe(rig.cfg), limits),
        )
        h, _ = packets.header(replies[-1])
        refuse = packets.decode(h, replies[-1])[0]
        assert h.kind == packets.REFUSE and refuse.code == packets.R_LIMITS and refuse.nonce == nonce
        assert reason in refuse.reason, refuse.reason
        assert rig.session is None
    finally:
        s.close()


# ---- the controller's receiver, against a rig played by hand ---------------------------------
class HandRig:
    """Plays the rig's side of the handshake on a socket of its own, then sends what it is told."""

    def __init__(self, cfg, key_file):
        self.key = link.create_key(key_file)
        self.sock, self.session_sock = link.bind_ports(0)
        for sock in (self.sock, self.session_sock):
            sock.setblocking(True)
        self.port = self.sock.getsockname()[1]
        self.desc = link.describe(cfg)
        self.sid = self.ks = self.peer = None
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self):
        try:
            self._handshake()
        except OSError:  # the test closed the socket (a controller that refused this rig)
            pass

    def _handshake(self):
        self.sock.settimeout(5)
        data, addr = self.sock.recvfrom(2048)
        hello = packets.decode(packets.header(data)[0], data)[0]
        rn = os.urandom(16)
        self.sid = 1234
        self.ks = link.session_key(self.key, hello.nonce, rn, self.sid)
        self.sock.sendto(
            packets.encode_welcome(self.key, self.sid, time.monotonic(), hello.nonce, rn, self.desc, hello.limits), addr
        )
        self.session_sock.settimeout(5)
        while True:  # the first command binds (at the session port); answer with sensor packet 0
            data, addr = self.session_sock.recvfrom(2048)
            if packets.header(data)[0].kind == packets.COMMAND:
                break
        self.peer = addr
        self.send(0)

    def send(self, seq, values=(0.1,) * 10, key=None):
        self.session_sock.sendto(
            packets.encode_sensor(key or self.ks, self.sid, seq, 0.0, values, (0.1,) * 6, 0, (0, 0, 0), None), self.peer
        )

    def close(self):
        self.sock.close()
        self.session_sock.close()


@settings(
    max_examples=150, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    st.lists(
        st.tuples(st.integers(0, 3), st.binary(min_size=1, max_size=200), st.integers(0, 2**64 - 1)),
        min_size=1,
        max_size=4,
    )
)
def test_the_controller_drops_forged_and_replayed_sensor_packets_from_the_rigs_own_address(hand_rig, attacks):
    dev, rig = hand_rig
    dev.stats.last_seq = 1000  # where the session stands
    last = dev.last
    before = dev.stats.n_dropped
    for kind, noise, seq in attacks:
        if kind == 0:
            data = noise
        elif kind == 1:  # a forged sensor packet, any seq (up to 2^64 - 1)
            data = packets.encode_sensor(_WRONG, rig.sid, seq, 0.0, (9.0,) * 10, (9.0,) * 6, 0, (0, 0, 0), None)
        elif kind == 2:  # a valid one replayed (not newer than the last accepted)
            data = packets.encode_sensor(rig.ks, rig.sid, seq % 1001, 0.0, (9.0,) * 10, (9.0,) * 6, 0, (0, 0, 0), None)
        else:  # valid, of another session
            data = packets.encode_sensor(rig.ks, rig.sid + 1, seq, 0.0, (9.0,) * 10, (9.0,) * 6, 0, (0, 0, 0), None)
        rig.session_sock.sendto(data, rig.peer)  # from the rig's own session address
    time.sleep(0.002)
    assert dev.read() is last and dev.stats.n_dropped == before + len(attacks)
    assert dev.stats.last_seq == 1000
    rig.send(1001)
    time.sleep(0.002)
    assert dev.read().seq == 1001


@pytest.fixture(scope="module")
def hand_rig(tmp_path_factory):
    cfg = load_config(preset="impedance")
    key = tmp_path_factory.mktemp("hand") / "rig.key"
    rig = HandRig(cfg, key)
    dev = UdpDevice(f"udp://127.0.0.1:{rig.port}", cfg, key_file=key)
    dev.open()
    yield dev, rig
    dev.sock.close()
    rig.close()


def test_the_controller_checks_the_rigs_description_on_its_side_too(tmp_path):
    """A rig that welcomes any controller (not this project's) is still refused by the controller."""
    rig = HandRig(load_config(preset="robust"), tmp_path / "rig.key")
    dev = UdpDevice(
        f"udp://127.0.0.1:{rig.port}",
        load_config(preset="impedance"),
        key_file=tmp_path / "rig.key",
        connect_timeout=1.0,
    )
    with pytest.raises(DeviceError, match="patient.enabled"):
        dev.open()
    rig.close()


def test_without_the_rigs_key_a_controller_does_not_get_in(tmp_path):
    from rehab_ilc.realtime.rig import RigServer

    cfg = load_config(preset="impedance")
    rig = RigServer(cfg, 0, log=None, key_file=tmp_path / "rig.key")
    stop = threading.Event()
    t = threading.Thread(target=lambda: rig.serve(duration=3.0), daemon=True)
    t.start()
    try:
        link.create_key(tmp_path / "wrong.key")
        dev = UdpDevice(f"udp://127.0.0.1:{rig.port}", cfg, key_file=tmp_path / "wrong.key", connect_timeout=0.5)
        with pytest.raises(DeviceError, match="no rig answers"):
            dev.open()
        dev = UdpDevice(f"udp://127.0.0.1:{rig.port}", cfg, key_file=tmp_path / "missing.key")
        with pytest.raises(DeviceError, match="--key-file"):
            dev.open()
        good = UdpDevice(f"udp://127.0.0.1:{rig.port}", cfg, key_file=tmp_path / "rig.key")
        good.open()
        good.write(Command(packets.M_VENT, np.zeros(4)))
        good.close()
    finally:
        stop.set()
        rig.running = False
        t.join(5)
    assert rig.link.dropped.get("bad tag", 0) >= 1 and rig.sessions == 1


# ---- under load: against the rig in its own process ------------------------------------------
# wide supervisor limits except the link's own (as in test_rig.py: a pause of this shared
# machine must not end a session these tests are not about); the round trip keeps its default
# where it is what is tested
SESSION = [
    "simulation.iterations=2",
    "realtime.rest=0.4",
    "realtime.run_up=0.4",
    "realtime.run_down=0",
    "realtime.preflight=0",
    "realtime.home_time=0.3",
    "safety.stale_cycles=300",
    "safety.max_round_trip=0.3",
    "safety.max_skipped_samples=300",
    "safety.max_contact_force=1000",
    "safety.max_velocity=100",
    "safety.joint_min=[-6,-6]",
    "safety.joint_max=[6,6]",
]


def _session_in_thread(cfg, device, out, start=None):
    """A real-time session in a thread, its compiled pieces loaded first (slow on a loaded
    machine: not inside what the test measures); ``start()`` runs just before it starts."""
    from rehab_ilc.realtime.loop import RealtimeSession

    holder = {}
    session = RealtimeSession(cfg, device, out_dir=out)
    session.warm_up()
    if start is not None:
        start()

    def target():
        try:
            holder["r"] = session.run()
        except BaseException as err:  # the test's assertion says what
            holder["r"] = err

    t = threading.Thread(target=target, daemon=True)
    t.start()
    return t, holder


@pytest.mark.realtime
@pytest.mark.slow
def test_a_session_under_a_flood_of_hellos_from_another_user_completes_without_a_stop(tmp_path):
    """A local user (nobody) floods the rig with up to 100 k wrong-key HELLOs per second at its
    handshake port (and 10 k at its session port) through a whole session: the session
    completes, no stale-data stop, no watchdog, no vent, and the rig logs the flood. (At
    niceness 19: a sender that takes the CPU is load, not an attack on the link; see
    rehab_ilc.testing.flood.)"""
    from rehab_ilc.testing import unprivileged
    from rehab_ilc.testing.flood import Flood
    from rehab_ilc.testing.rig import Rig

    why = unprivileged.reason_unavailable()
    if why:
        pytest.skip(why)
    rig = Rig("realtime.watchdog=0.3")
    floods = []
    try:
        cfg = load_config(preset="impedance", overrides=SESSION)

        def start():
            floods.append(Flood(rig.port, link.describe(cfg), rate=100_000, nice=19))
            time.sleep(0.5)  # under way before the session starts

        t, holder = _session_in_thread(cfg, UdpDevice(rig.url, cfg), tmp_path, start)
        t.join(600)
        sent, seconds = floods[0].stop()
    finally:
        if floods and floods[0].proc.poll() is None:
            floods[0].proc.kill()
        rig.kill()
    assert floods[0].as_nobody
    r = holder.get("r")
    assert hasattr(r, "realtime"), (r, sent, seconds, rig.lines[-5:])
    rt = r.realtime
    assert rt["supervisor"] == "running", rt["stop_reason"]
    assert [it["k"] for it in r.iterations] == [1, 2]
    assert not [e for e in r.events if e["event"] == "protective_stop"]
    assert not [line for line in rig.lines if line.startswith(("rig: watchdog", "rig: limit", "rig: estop"))]
    assert any("the controller ended its session" in line for line in rig.lines)
    flooded = [line for line in rig.lines if line.startswith("rig: flood:")]
    assert flooded and sent > 0, (sent, seconds, rig.lines[-5:])


@pytest.mark.realtime
@pytest.mark.slow
def test_rig_run_and_rig_reset_succeed_when_the_first_welcome_or_ack_is_lost(tmp_path):
    """Through a relay that drops exactly the rig's first WELCOME, `rig run` opens its session
    (the resent HELLO gets the same WELCOME) and completes; through one that drops the first
    ACK, `rig reset` reports the reset the rig made (the resent request gets the same ACK), and
    the rig resets once; through one that drops the first WELCOME of a reset's own handshake,
    the reset is made all the same."""
    import json
    import subprocess
    import sys

    from rehab_ilc.realtime.device import estop
    from rehab_ilc.testing.relay import Relay, drop_first
    from rehab_ilc.testing.rig import Rig

    rig = Rig("realtime.watchdog=0.3")
    key = str(link.default_key_path(rig.port))

    def through_relay(kind, *args):
        """The CLI's ``rig ARGS`` through a relay that drops the rig's first packet of ``kind``."""
        relay = Relay(rig.port, drop=drop_first(kind))
        try:
            done = subprocess.run(
                [sys.executable, "-m", "rehab_ilc.cli", "rig", *args, "--rig", relay.url, "--key-file", key],
                capture_output=True,
                text=True,
                timeout=600,
            )
            assert relay.dropped == [kind]
            return done
        finally:
            relay.close()

    try:
        out = tmp_path / "run"
        overrides = SESSION + ["simulation.iterations=1", "safety.max_round_trip=1"]
        done = through_relay(
            packets.WELCOME,
            *("run", "--preset", "impedance", "--out", str(out), "--no-figures", "-q"),
            *sum((["--set", o] for o in overrides), []),
        )
        assert done.returncode == 0, done.stderr
        summary = json.loads((out / "summary.json").read_text())
        assert summary["realtime"]["supervisor"] == "running" and len(summary["iterations"]) == 1
        estop(rig.url)
        rig.wait_for(r"rig: estop")
        done = through_relay(packets.ACK, "reset")
        assert done.returncode == 0 and "reset confirmed" in done.stdout, done.stderr
        rig.wait_for(r"rig: reset")
        assert len([line for line in rig.lines if line.startswith("rig: reset")]) == 1
        # a reset's own handshake: its first WELCOME lost, the resent HELLO gets it again
        estop(rig.url)
        rig.wait_for(r"rig: estop", nth=2)
        done = through_relay(packets.WELCOME, "reset")
        assert done.returncode == 0 and "reset confirmed" in done.stdout, done.stderr
        rig.wait_for(r"rig: reset", nth=2)
    finally:
        rig.kill()


@pytest.mark.realtime
@pytest.mark.slow
def test_a_slow_link_stops_the_session_on_its_round_trip_before_the_rig_vents(tmp_path):
    """50 ms each way (a relay delaying every datagram): the supervisor stops the session on
    the round trip it measures from the command each sample echoes, above the default
    safety.max_round_trip (20 ms), in homing, before the loop could swing the arm to the rig's
    limits."""
    from rehab_ilc.testing.relay import RelayProcess
    from rehab_ilc.testing.rig import Rig

    rig = Rig("realtime.watchdog=0.3")
    relay = RelayProcess(rig.port, delay=0.05)  # its own process: the session's thread here spins
    try:
        # SESSION allows 0.3 s; the last override wins: the default bound again
        cfg = load_config(preset="impedance", overrides=SESSION + ["safety.max_round_trip=0.02"])
        dev = UdpDevice(relay.url, cfg, key_file=link.default_key_path(rig.port), connect_timeout=5.0)
        t, holder = _session_in_thread(cfg, dev, tmp_path)
        t.join(600)
    finally:
        relay.close()
        rig.kill()
    rt = holder["r"].realtime
    assert rt["supervisor"] == "stopped" and "safety.max_round_trip = 20 ms" in rt["stop_reason"], rt["stop_reason"]
    stop = next(e for e in holder["r"].events if e["event"] == "protective_stop")
    assert stop["trial"] == 0 and stop["round_trip"] >= 0.1, stop  # in homing; 2 x 50 ms at least
    assert not [line for line in rig.lines if line.startswith("rig: limit")]


def test_the_session_key_binds_the_secret_both_nonces_and_the_session():
    """``Ks = HMAC-SHA256(K, "rehab_ilc session" | Nc | Nr | id)``, checked against hmac itself,
    and changed by each of its inputs: a HELLO captured and replayed gets a new rig nonce, so
    the session key of the session it came from is never derived again."""
    import hashlib
    import hmac as reference

    key, nc, nr, sid = os.urandom(32), os.urandom(16), os.urandom(16), 0x01020304
    expect = reference.new(key, b"rehab_ilc session" + nc + nr + sid.to_bytes(4, "little"), hashlib.sha256).digest()
    assert link.session_key(key, nc, nr, sid) == expect
    others = {
        "secret": link.session_key(os.urandom(32), nc, nr, sid),
        "client nonce": link.session_key(key, os.urandom(16), nr, sid),
        "rig nonce": link.session_key(key, nc, os.urandom(16), sid),
        "session": link.session_key(key, nc, nr, sid + 1),
        "nonces swapped": link.session_key(key, nr, nc, sid),
    }
    assert all(k != expect for k in others.values()), [name for name, k in others.items() if k == expect]
