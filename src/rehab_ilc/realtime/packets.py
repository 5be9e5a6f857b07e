"""The rig's wire format: versioned binary packets over UDP, each authenticated by an HMAC.

Every packet is ``header | payload | tag`` (little endian)::

    magic    4s   b"RILC"
    version  B    PROTOCOL_VERSION
    kind     B    SENSOR, COMMAND, CONTROL, HELLO, WELCOME, REFUSE, ACK
    length   H    payload bytes
    session  I    the session the packet belongs to (0 outside a session)
    seq      Q    sender's sequence number in that session, +1 per packet
    stamp    d    sender's monotonic clock (s)
    payload       fixed layout per kind (below)
    tag      16s  HMAC-SHA256 of header and payload under the packet's key, first 16 bytes

Keys (:mod:`rehab_ilc.realtime.link`): HELLO, WELCOME, REFUSE and ACK are tagged with the
rig's secret; SENSOR, COMMAND and the CONTROL packets of a session with the session key the
handshake derived from the secret and both sides' nonces. The one packet whose tag is not
checked is the e-stop (CONTROL ``C_ESTOP`` in session 0): any local process may stop the arm.

Payloads (float64 unless noted):

* SENSOR (rig -> controller): ``q (2) rad, q' (2) rad/s, P (4) bar, F (2) N`` (the measurement
  the law acts on: quantised angles and velocities, the filtered force), ``raw q (2) rad, raw q'
  (2) rad/s, raw F (2) N`` (the fast channel the limit checks read: the same sensors before
  quantisation and filter), ``flags (u32), command seq echoed (u64: the last command the rig
  applied), commands accepted, packets dropped (u32 each)``, then, from a simulated rig only
  (flag ``F_TRUTH``), its true state for the metrics: ``x (12), F_true (2), q'' (2), u (4)``
  (``u``: the torques, N m, or the muscle pressures after the valves' dead time, bar, that the
  arm carried over the last period).
* COMMAND (controller -> rig): ``mode (u8: M_TORQUE, M_PRESSURE, M_VENT, M_HOLD), trial
  (u32), sample (u32), values (4)``: joint torques N m (2, rest 0) or valve pressures bar (4).
* CONTROL: ``action (u8: C_ESTOP, C_RESET, C_SHUTDOWN, C_BYE), nonce (16 bytes)``.
* HELLO (a client -> rig): ``purpose (u8: H_SESSION, H_ADMIN), nonce (16), description,
  limits``: the session's joint, velocity and contact force limits (:class:`SessionLimits`: ``joint_min
  (2) rad, joint_max (2) rad, max_velocity rad/s, max_contact_force N``), which the rig enforces
  too while the session holds it, as far as they are within its own (an admin exchange's are
  unused).
* WELCOME (rig -> client): ``the client's nonce (16), the rig's nonce (16), description,
  limits``: the limits the rig enforces for the new session; the header's ``session`` is its id.
* REFUSE (rig -> client): ``the client's nonce (16), code (u8), reason (UTF-8, variable)``.
* ACK (rig -> client): ``the request's nonce (16), action (u8), the rig's flags (u32)``.

A description (:class:`Description`): ``actuator (u8: 0 ideal, 1 pam), patient (u8), control
period (f64, s), hashes of the arm, actuator, patient and contact parameters (8 bytes each)``.

:func:`header` and :func:`decode` never raise on what arrives from the network: they return
``(None, reason)`` for a packet that is truncated, of another protocol or version, of the
wrong kind or length; :func:`authentic` tells whether its tag is right under a key. The
receiver counts and drops what fails (:class:`LinkStats`). Out-of-order and replayed packets
(a ``seq`` not above the last accepted one of the session) are the receiver's to drop.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import struct
from dataclasses import dataclass, field
from typing import NamedTuple

MAGIC = b"RILC"
PROTOCOL_VERSION = 3
SENSOR, COMMAND, CONTROL, HELLO, WELCOME, REFUSE, ACK = 1, 2, 3, 4, 5, 6, 7
M_TORQUE, M_PRESSURE, M_VENT, M_HOLD = 0, 1, 2, 3
C_ESTOP, C_RESET, C_SHUTDOWN, C_BYE = 1, 2, 3, 4
H_SESSION, H_ADMIN = 1, 2
# refusal codes
R_BUSY, R_MISMATCH, R_STALE, R_LIMITS = 1, 2, 3, 4
# sensor flags
F_VENTED = 1 << 0  # the rig's safe state: every muscle vented, no torque
F_WATCHDOG = 1 << 1  # vented because commands stopped for longer than the watchdog time
F_ESTOP = 1 << 2  # vented by an emergency stop; latched until a reset
F_TRUTH = 1 << 3  # the packet carries the simulated true state
F_LIMIT = 1 << 4  # vented on the joint, velocity or contact force limits the rig enforces; latched until a reset
F_CLAMPED = 1 << 5  # the command applied in the last period was clamped to the rig's limits
F_LATCHED = F_WATCHDOG | F_ESTOP | F_LIMIT

TAG_SIZE = 16
NONCE_SIZE = 16
MAX_REASON = 400  # bytes of a refusal's reason

_HEADER = struct.Struct("<4sBBHIQd")
_SENSOR = struct.Struct("<16dIQII")
_TRUTH = struct.Struct("<20d")
_COMMAND = struct.Struct("<BII4d")
_CONTROL = struct.Struct(f"<B{NONCE_SIZE}s")
_DESC = struct.Struct("<BBd8s8s8s8s")
_HELLO = struct.Struct(f"<B{NONCE_SIZE}s")
_LIMITS = struct.Struct("<6d")
_WELCOME = struct.Struct(f"<{NONCE_SIZE}s{NONCE_SIZE}s")
_REFUSE = struct.Struct(f"<{NONCE_SIZE}sB")
_ACK = struct.Struct(f"<{NONCE_SIZE}sBI")
HEADER_SIZE = _HEADER.size
# allowed payload lengths per kind: a set, or a (min, max) range for the variable REFUSE
_PAYLOAD = {
    SENSOR: {_SENSOR.size, _SENSOR.size + _TRUTH.size},
    COMMAND: {_COMMAND.size},
    CONTROL: {_CONTROL.size},
    HELLO: {_HELLO.size + _DESC.size + _LIMITS.size},
    WELCOME: {_WELCOME.size + _DESC.size + _LIMITS.size},
    ACK: {_ACK.size},
}
_REFUSE_RANGE = (_REFUSE.size, _REFUSE.size + MAX_REASON)
MAX_PACKET = _HEADER.size + _SENSOR.size + _TRUTH.size + TAG_SIZE
_RECV_SIZE = max(MAX_PACKET, _HEADER.size + _REFUSE_RANGE[1] + TAG_SIZE) + 64
_ZERO_TAG = bytes(TAG_SIZE)
ACTUATORS = ("ideal", "pam")


class Header(NamedTuple):
    kind: int
    length: int
    session: int
    seq: int
    stamp: float


class Description(NamedTuple):
    """What one side of the link is configured as (the handshake compares the two)."""

    actuator: int  # index into ACTUATORS
    patient: int  # 1: a patient is strapped in (contact force is measured)
    dt: float  # control period (s)
    arm: bytes  # 8-byte hashes of the parameter sections
    actuator_params: bytes
    patient_params: bytes
    contact_params: bytes


class SessionLimits(NamedTuple):
    """A session's joint, velocity and contact force limits, as the supervisor enforces them
    (``safety.*``)."""

    joint_min: tuple  # (2,) rad
    joint_max: tuple  # (2,) rad
    max_velocity: float  # rad/s, per joint
    max_contact_force: float  # N, on the magnitude of the measured contact force

    @classmethod
    def of(cls, safety) -> SessionLimits:
        """The limits of a config's ``[safety]`` section (or of ``[rig]``, the rig's own: the
        same keys).

        Parameters
        ----------
        safety : object
            The section: its ``joint_min``, ``joint_max`` (rad), ``max_velocity`` (rad/s) and
            ``max_contact_force`` (N) are read.

        Returns
        -------
        SessionLimits
            Those limits, as floats.
        """
        return cls(
            (float(safety.joint_min[0]), float(safety.joint_min[1])),
            (float(safety.joint_max[0]), float(safety.joint_max[1])),
            float(safety.max_velocity),
            float(safety.max_contact_force),
        )

    def problem(self) -> str | None:
        """Why these cannot be a session's limits (NaN, an empty range, a speed or a force not
        above 0), naming the field.

        Returns
        -------
        str or None
            The first problem found; None when they can be (an infinite bound leaves the rig's own).
        """
        values = (*self.joint_min, *self.joint_max, self.max_velocity, self.max_contact_force)
        if any(math.isnan(v) for v in values):
            return (
                "the session's limits (safety.joint_min, joint_max, max_velocity, max_contact_force) "
                f"must be numbers, got {self}"
            )
        for j in range(2):
            if not self.joint_min[j] < self.joint_max[j]:
                return (
                    f"safety.joint_min[{j}] must be below safety.joint_max[{j}], "
                    f"got {self.joint_min[j]:g} >= {self.joint_max[j]:g}"
                )
        if not self.max_velocity > 0:
            return f"safety.max_velocity must be above 0 rad/s, got {self.max_velocity:g}"
        if not self.max_contact_force > 0:
            return f"safety.max_contact_force must be above 0 N, got {self.max_contact_force:g}"
        return None


# no limits of the session's own (the rig's apply); what an admin exchange, which moves
# nothing, sends
NO_LIMITS = SessionLimits((-math.inf, -math.inf), (math.inf, math.inf), math.inf, math.inf)


def _pack_limits(limits: SessionLimits) -> bytes:
    return _LIMITS.pack(*limits.joint_min, *limits.joint_max, limits.max_velocity, limits.max_contact_force)


def _unpack_limits(data, offset: int) -> SessionLimits:
    a, b, c, d, v, f = _LIMITS.unpack_from(data, offset)
    return SessionLimits((a, b), (c, d), v, f)


class SensorPacket(NamedTuple):
    # named tuples, not dataclasses: one is built per packet, every cycle on both sides, and a
    # frozen dataclass's __init__ costs several times as much
    seq: int
    stamp: float
    values: tuple  # q0, q1, qd0, qd1, P0..P3, F0, F1
    raw: tuple  # the fast channel for the limit checks: q0, q1, qd0, qd1, F0, F1 unquantised, unfiltered
    flags: int
    command_seq: int
    accepted: int
    dropped: int
    truth: tuple | None  # x (12), F_true (2), qdd (2), u (4) from a simulated rig


class CommandPacket(NamedTuple):
    seq: int
    stamp: float
    mode: int
    trial: int
    sample: int
    values: tuple  # 4 floats


class ControlPacket(NamedTuple):
    seq: int
    stamp: float
    action: int
    nonce: bytes


class HelloPacket(NamedTuple):
    seq: int
    stamp: float
    purpose: int
    nonce: bytes
    description: Description
    limits: SessionLimits


class WelcomePacket(NamedTuple):
    session: int
    stamp: float
    client_nonce: bytes
    rig_nonce: bytes
    description: Description
    limits: SessionLimits  # what the rig enforces for the session


class RefusePacket(NamedTuple):
    stamp: float
    nonce: bytes
    code: int
    reason: str


class AckPacket(NamedTuple):
    stamp: float
    nonce: bytes
    action: int
    flags: int


class MacKey:
    """A key ready to tag: HMAC-SHA256 (RFC 2104) with its inner and outer SHA-256 states
    computed once, so that each packet costs two hash continuations instead of four (about half
    the time of :func:`hmac.digest`; the same tags, tested).

    Parameters
    ----------
    secret : bytes
        The key (a secret longer than 64 bytes is hashed first, as HMAC does).
    """

    __slots__ = ("inner", "outer")

    def __init__(self, secret: bytes):
        if len(secret) > 64:
            secret = hashlib.sha256(secret).digest()
        secret = secret.ljust(64, b"\0")
        self.inner = hashlib.sha256(bytes(b ^ 0x36 for b in secret))
        self.outer = hashlib.sha256(bytes(b ^ 0x5C for b in secret))

    def tag(self, body) -> bytes:
        i = self.inner.copy()
        i.update(body)
        o = self.outer.copy()
        o.update(i.digest())
        return o.digest()[:TAG_SIZE]


def tag(key, body) -> bytes:
    """The first 16 bytes of HMAC-SHA256 of ``body`` under ``key``.

    Parameters
    ----------
    key : MacKey or bytes
        A :class:`MacKey`, or the secret's bytes.
    body : bytes-like
        What is tagged: a packet's header and payload.

    Returns
    -------
    bytes
        The tag, :data:`TAG_SIZE` bytes.
    """
    if isinstance(key, MacKey):
        return key.tag(body)
    return hmac.digest(key, body, "sha256")[:TAG_SIZE]


def _frame(key: bytes | MacKey | None, kind: int, session: int, seq: int, stamp: float, payload: bytes) -> bytes:
    body = (
        _HEADER.pack(MAGIC, PROTOCOL_VERSION, kind, len(payload), session & 0xFFFFFFFF, seq & 0xFFFFFFFFFFFFFFFF, stamp)
        + payload
    )
    return body + (_ZERO_TAG if key is None else tag(key, body))


def encode_sensor(key, session, seq, stamp, values, raw, flags, counters, truth=None) -> bytes:
    """A sensor packet (the module's layout).

    Parameters
    ----------
    key : MacKey or bytes or None
        The session key (None: an untagged packet, its tag zero).
    session : int
        The session id.
    seq : int
        The sender's sequence number in the session.
    stamp : float
        The sender's monotonic clock (s).
    values : sequence of float
        (10) the measurement: q (2) rad, q' (2) rad/s, P (4) bar, F (2) N.
    raw : sequence of float
        (6) the fast channel: q (2) rad, q' (2) rad/s, F (2) N, unquantised and unfiltered.
    flags : int
        The rig's flags (``F_*``); ``F_TRUTH`` is added when ``truth`` is given.
    counters : tuple of int
        The link's ``(command_seq, accepted, dropped)``: the last command applied, commands
        accepted, packets dropped.
    truth : sequence of float, optional
        (20) a simulated rig's true state: x (12), F_true (2), q'' (2), u (4).

    Returns
    -------
    bytes
        The packet, tagged.
    """
    command_seq, accepted, dropped = counters
    payload = _SENSOR.pack(
        *values,
        *raw,
        flags | (F_TRUTH if truth is not None else 0),
        command_seq & 0xFFFFFFFFFFFFFFFF,
        accepted & 0xFFFFFFFF,
        dropped & 0xFFFFFFFF,
    )
    if truth is not None:
        payload += _TRUTH.pack(*truth)
    return _frame(key, SENSOR, session, seq, stamp, payload)


def encode_command(key, session, seq, stamp, mode, trial, sample, values) -> bytes:
    return _frame(key, COMMAND, session, seq, stamp, _COMMAND.pack(mode, trial, sample, *values))


def encode_control(key, session, seq, stamp, action, nonce: bytes = _ZERO_TAG) -> bytes:
    """A control packet.

    Parameters
    ----------
    key : MacKey or bytes or None
        The session key (or the secret); None (an untagged e-stop) only for ``C_ESTOP`` in session 0.
    session : int
        The session id (0 outside a session).
    seq : int
        The sender's sequence number.
    stamp : float
        The sender's monotonic clock (s).
    action : int
        ``C_ESTOP``, ``C_RESET``, ``C_SHUTDOWN`` or ``C_BYE``.
    nonce : bytes, optional
        The request's nonce (:data:`NONCE_SIZE` bytes), which the acknowledgement echoes.

    Returns
    -------
    bytes
        The packet.
    """
    return _frame(key, CONTROL, session, seq, stamp, _CONTROL.pack(action, nonce))


def encode_hello(key, stamp, purpose, nonce, description: Description, limits: SessionLimits = NO_LIMITS) -> bytes:
    payload = _HELLO.pack(purpose, nonce) + _DESC.pack(*description) + _pack_limits(limits)
    return _frame(key, HELLO, 0, 0, stamp, payload)


def encode_welcome(
    key, session, stamp, client_nonce, rig_nonce, description: Description, limits: SessionLimits
) -> bytes:
    payload = _WELCOME.pack(client_nonce, rig_nonce) + _DESC.pack(*description) + _pack_limits(limits)
    return _frame(key, WELCOME, session, 0, stamp, payload)


def encode_refuse(key, stamp, nonce, code, reason: str) -> bytes:
    text = reason.encode("utf-8")[:MAX_REASON]
    return _frame(key, REFUSE, 0, 0, stamp, _REFUSE.pack(nonce, code) + text)


def encode_ack(key, stamp, nonce, action, flags) -> bytes:
    return _frame(key, ACK, 0, 0, stamp, _ACK.pack(nonce, action, flags))


def header(data: bytes):
    """``(Header, None)`` for a well-formed packet of this protocol, else ``(None, reason)``.
    Checks structure only, not the tag (:func:`authentic`); never raises.

    Parameters
    ----------
    data : bytes
        A datagram as it arrived.

    Returns
    -------
    tuple
        ``(Header, None)``, or ``(None, reason)`` with ``reason`` a str ("truncated", "bad
        magic", "protocol version V", "bad kind or length", "bad length").
    """
    if len(data) < _HEADER.size + TAG_SIZE:
        return None, "truncated"
    magic, version, kind, length, session, seq, stamp = _HEADER.unpack_from(data)
    if magic != MAGIC:
        return None, "bad magic"
    if version != PROTOCOL_VERSION:
        return None, f"protocol version {version}"
    if kind == REFUSE:
        if not _REFUSE_RANGE[0] <= length <= _REFUSE_RANGE[1]:
            return None, "bad kind or length"
    elif kind not in _PAYLOAD or length not in _PAYLOAD[kind]:
        return None, "bad kind or length"
    size = _HEADER.size + length + TAG_SIZE
    if len(data) != size:
        return None, "truncated" if len(data) < size else "bad length"
    return Header(kind, length, session, seq, stamp), None


def authentic(data: bytes, key: bytes | MacKey, length: int) -> bool:
    """Whether the tag of ``data`` is right under ``key``, compared in constant time.

    Parameters
    ----------
    data : bytes
        The packet.
    key : bytes or MacKey
        The key it should be tagged with.
    length : int
        Its payload's length (bytes, from its :func:`header`).

    Returns
    -------
    bool
        True when the tag is right.
    """
    end = _HEADER.size + length
    return hmac.compare_digest(data[end : end + TAG_SIZE], tag(key, memoryview(data)[:end]))


def decode(h: Header, data: bytes):
    """The packet of ``data``: ``(packet, None)`` or ``(None, reason)``; never raises.

    Parameters
    ----------
    h : Header
        The :func:`header` of ``data``.
    data : bytes
        The packet.

    Returns
    -------
    tuple
        ``(packet, None)``, the packet a named tuple of its kind (:class:`SensorPacket`,
        :class:`CommandPacket`, ...), or ``(None, reason)`` for a command mode, control action
        or hello purpose this protocol does not have.
    """
    p = _HEADER.size
    kind = h.kind
    if kind == SENSOR:
        fields = _SENSOR.unpack_from(data, p)
        truth = _TRUTH.unpack_from(data, p + _SENSOR.size) if h.length > _SENSOR.size else None
        # _SENSOR's 20 fields: the 10 values, the 6 raw ones, then flags, command_seq, accepted, dropped
        return (
            SensorPacket(
                h.seq, h.stamp, fields[:10], fields[10:16], fields[16], fields[17], fields[18], fields[19], truth
            ),
            None,
        )
    if kind == COMMAND:
        mode, trial, sample, *values = _COMMAND.unpack_from(data, p)
        if mode not in (M_TORQUE, M_PRESSURE, M_VENT, M_HOLD):
            return None, "bad command mode"
        return CommandPacket(h.seq, h.stamp, mode, trial, sample, tuple(values)), None
    if kind == CONTROL:
        action, nonce = _CONTROL.unpack_from(data, p)
        if action not in (C_ESTOP, C_RESET, C_SHUTDOWN, C_BYE):
            return None, "bad control action"
        return ControlPacket(h.seq, h.stamp, action, nonce), None
    if kind == HELLO:
        purpose, nonce = _HELLO.unpack_from(data, p)
        if purpose not in (H_SESSION, H_ADMIN):
            return None, "bad hello purpose"
        q = p + _HELLO.size
        desc = Description(*_DESC.unpack_from(data, q))
        return HelloPacket(h.seq, h.stamp, purpose, nonce, desc, _unpack_limits(data, q + _DESC.size)), None
    if kind == WELCOME:
        cn, rn = _WELCOME.unpack_from(data, p)
        q = p + _WELCOME.size
        desc = Description(*_DESC.unpack_from(data, q))
        return WelcomePacket(h.session, h.stamp, cn, rn, desc, _unpack_limits(data, q + _DESC.size)), None
    if kind == REFUSE:
        nonce, code = _REFUSE.unpack_from(data, p)
        text = bytes(data[p + _REFUSE.size : p + h.length]).decode("utf-8", "replace")
        return RefusePacket(h.stamp, nonce, code, text), None
    nonce, action, flags = _ACK.unpack_from(data, p)
    return AckPacket(h.stamp, nonce, action, flags), None


def datagrams(sock, limit: int | None = None):
    """The datagrams waiting on the non-blocking ``sock``, at most ``limit``. Never raises:
    nothing more to read, an interrupted call or a refused port end the iteration.

    Parameters
    ----------
    sock : socket.socket
        A non-blocking UDP socket.
    limit : int, optional
        The most datagrams to read (None: every one waiting).

    Yields
    ------
    tuple
        ``(data, address)``, as ``socket.recvfrom`` returns them.
    """
    n = 0
    while limit is None or n < limit:
        try:
            yield sock.recvfrom(_RECV_SIZE)
        except OSError:  # BlockingIOError, InterruptedError and the rest
            return
        n += 1


@dataclass
class LinkStats:
    """What one side of the link received: accepted packets, and the dropped ones by reason."""

    accepted: int = 0
    dropped: dict = field(default_factory=dict)
    last_seq: int = -1

    def drop(self, reason: str) -> None:
        self.dropped[reason] = self.dropped.get(reason, 0) + 1

    @property
    def n_dropped(self) -> int:
        return sum(self.dropped.values())

    def accept(self, seq: int) -> bool:
        """True for a packet newer than every one accepted before in this session; an older or
        repeated ``seq`` (out of order, or replayed) is counted and refused.

        Parameters
        ----------
        seq : int
            The packet's sequence number.

        Returns
        -------
        bool
            Whether it is accepted (and counted so).
        """
        if seq <= self.last_seq:
            self.drop("out of order or replayed")
            return False
        self.last_seq = seq
        self.accepted += 1
        return True

    def to_dict(self) -> dict:
        return {"accepted": self.accepted, "dropped": dict(self.dropped), "dropped_total": self.n_dropped}
