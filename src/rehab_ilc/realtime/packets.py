"""The rig's wire format: versioned, checksummed binary packets over UDP.

Every packet is ``header | payload | crc32`` (little endian)::

    magic   4s   b"RILC"
    version B    PROTOCOL_VERSION
    kind    B    SENSOR (rig -> controller), COMMAND (controller -> rig), CONTROL (e-stop, reset)
    length  H    payload bytes
    seq     I    sender's sequence number, +1 per packet of that kind
    stamp   d    sender's monotonic clock (s)
    payload      fixed layout per kind (below)
    crc     I    zlib.crc32 of header and payload

Payloads (float64 unless noted):

* SENSOR: ``q (2) rad, q' (2) rad/s, P (4) bar, F (2) N, flags (u32), command seq echoed
  (u32: the last command the rig applied), commands accepted, commands dropped (u32 each)``,
  then, from a simulated rig only (flag ``F_TRUTH``), its true state for the metrics:
  ``x (12), q'' (2), F_true (2)``.
* COMMAND: ``mode (u8: M_TORQUE, M_PRESSURE, M_VENT, M_HOLD), trial (u32), sample (u32),
  values (4)``: joint torques N m (2, rest 0) or valve pressures bar (4).
* CONTROL: ``action (u8: C_ESTOP, C_RESET, C_SHUTDOWN)``.

:func:`decode` never raises on what arrives from the network: it returns ``(None, reason)``
for a packet that is truncated, of another protocol or version, of the wrong length or with
a bad checksum; the receiver counts and drops it (:class:`LinkStats`). Out-of-order and
replayed packets (a ``seq`` not above the last accepted one) are the receiver's to drop.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field
from typing import NamedTuple

MAGIC = b"RILC"
PROTOCOL_VERSION = 1
SENSOR, COMMAND, CONTROL = 1, 2, 3
M_TORQUE, M_PRESSURE, M_VENT, M_HOLD = 0, 1, 2, 3
C_ESTOP, C_RESET, C_SHUTDOWN = 1, 2, 3
# sensor flags
F_VENTED = 1 << 0      # the rig's safe state: every muscle vented, no torque
F_WATCHDOG = 1 << 1    # vented because commands stopped for longer than the watchdog time
F_ESTOP = 1 << 2       # vented by an emergency stop; latched until a reset
F_TRUTH = 1 << 3       # the packet carries the simulated true state

_HEADER = struct.Struct("<4sBBHId")
_CRC = struct.Struct("<I")
_SENSOR = struct.Struct("<10dIIII")
_TRUTH = struct.Struct("<16d")
_COMMAND = struct.Struct("<BII4d")
_CONTROL = struct.Struct("<B")
_PAYLOAD = {SENSOR: (_SENSOR.size, _SENSOR.size + _TRUTH.size), COMMAND: (_COMMAND.size,), CONTROL: (_CONTROL.size,)}
MAX_PACKET = _HEADER.size + _SENSOR.size + _TRUTH.size + _CRC.size


class SensorPacket(NamedTuple):
    # named tuples, not dataclasses: one is built per packet, every cycle on both sides, and a
    # frozen dataclass's __init__ costs several times as much
    seq: int
    stamp: float
    values: tuple        # q0, q1, qd0, qd1, P0..P3, F0, F1
    flags: int
    command_seq: int
    accepted: int
    dropped: int
    truth: tuple | None  # x (12), qdd (2), F_true (2) from a simulated rig


class CommandPacket(NamedTuple):
    seq: int
    stamp: float
    mode: int
    trial: int
    sample: int
    values: tuple        # 4 floats


class ControlPacket(NamedTuple):
    seq: int
    stamp: float
    action: int


def _frame(kind: int, seq: int, stamp: float, payload: bytes) -> bytes:
    head = _HEADER.pack(MAGIC, PROTOCOL_VERSION, kind, len(payload), seq & 0xFFFFFFFF, stamp)
    return head + payload + _CRC.pack(zlib.crc32(head + payload))


def encode_sensor(seq, stamp, values, flags, command_seq, accepted, dropped, truth=None) -> bytes:
    payload = _SENSOR.pack(*values, flags | (F_TRUTH if truth is not None else 0), command_seq & 0xFFFFFFFF,
                           accepted & 0xFFFFFFFF, dropped & 0xFFFFFFFF)
    if truth is not None:
        payload += _TRUTH.pack(*truth)
    return _frame(SENSOR, seq, stamp, payload)


def encode_command(seq, stamp, mode, trial, sample, values) -> bytes:
    return _frame(COMMAND, seq, stamp, _COMMAND.pack(mode, trial, sample, *values))


def encode_control(seq, stamp, action) -> bytes:
    return _frame(CONTROL, seq, stamp, _CONTROL.pack(action))


def decode(data: bytes):
    """``(packet, None)`` or ``(None, reason)``; never raises."""
    if len(data) < _HEADER.size + _CRC.size:
        return None, "truncated"
    magic, version, kind, length, seq, stamp = _HEADER.unpack_from(data)
    if magic != MAGIC:
        return None, "bad magic"
    if version != PROTOCOL_VERSION:
        return None, f"protocol version {version}"
    if kind not in _PAYLOAD or length not in _PAYLOAD[kind]:
        return None, "bad kind or length"
    if len(data) != _HEADER.size + length + _CRC.size:
        return None, "truncated" if len(data) < _HEADER.size + length + _CRC.size else "bad length"
    if _CRC.unpack_from(data, _HEADER.size + length)[0] != zlib.crc32(memoryview(data)[:_HEADER.size + length]):
        return None, "bad checksum"
    p = _HEADER.size
    if kind == SENSOR:
        fields = _SENSOR.unpack_from(data, p)
        truth = _TRUTH.unpack_from(data, p + _SENSOR.size) if length > _SENSOR.size else None
        return SensorPacket(seq, stamp, fields[:10], *fields[10:], truth), None
    if kind == COMMAND:
        mode, trial, sample, *values = _COMMAND.unpack_from(data, p)
        if mode not in (M_TORQUE, M_PRESSURE, M_VENT, M_HOLD):
            return None, "bad command mode"
        return CommandPacket(seq, stamp, mode, trial, sample, tuple(values)), None
    (action,) = _CONTROL.unpack_from(data, p)
    if action not in (C_ESTOP, C_RESET, C_SHUTDOWN):
        return None, "bad control action"
    return ControlPacket(seq, stamp, action), None


def receive(sock, stats):
    """Every datagram waiting on the non-blocking ``sock``, decoded: yields ``(packet, address)``;
    malformed ones are counted in ``stats`` (:class:`LinkStats`) and skipped. Never raises:
    nothing more to read, an interrupted call or a refused port end the iteration."""
    while True:
        try:
            data, addr = sock.recvfrom(MAX_PACKET + 64)
        except OSError:  # BlockingIOError, InterruptedError and the rest
            return
        pkt, reason = decode(data)
        if pkt is None:
            stats.drop(reason)
            continue
        yield pkt, addr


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
        """True for a packet newer than every one accepted before; an older or repeated
        ``seq`` (out of order, or replayed) is counted and refused."""
        if seq <= self.last_seq:
            self.drop("out of order or replayed")
            return False
        self.last_seq = seq
        self.accepted += 1
        return True

    def to_dict(self) -> dict:
        return {"accepted": self.accepted, "dropped": dict(self.dropped), "dropped_total": self.n_dropped}
